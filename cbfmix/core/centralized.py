"""Centralized CBF safety filter on PIQP: the reference every distributed method is checked against.

Solves, every control tick,

    min_u  sum_i w_i |u_i - u_ref_i|^2   s.t.  A u + b >= 0,  |u_x|, |u_y| <= max_speed

with w_i = priority for the human robot and 1 otherwise. Rows that no command inside the speed
box can make active are dropped first (exact; see :meth:`RowBuilder.build_active`) and robots
left without rows get ``clip(u_ref)``, which is their exact optimum.

Fallback chain (never the nominal command silently):
1. exact QP solved -> status OK;
2. exact QP infeasible, or the solver fails or returns a point that violates a row -> the
   *relaxed* QP with one L1-penalised slack per row, priced by family (CM 1e2 < arena, wedge,
   obstacle 1e4 < OA, extra agent 1e6), so communication gives way first and collision rows
   last; it is always feasible. The L1 penalty is exact: when the exact QP is feasible and the
   prices exceed its multipliers, the relaxed QP returns the same command. Robots touching a
   relaxed row get status RELAXED;
3. relaxed QP fails too, or an input is not finite -> every robot commands zero: STOPPED.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import piqp
import scipy.sparse as sp

from cbfmix.core import barriers as bar
from cbfmix.core.rows import RowBuilder, Rows
from cbfmix.core.status import Status
from cbfmix.scenario import Scenario

# Price of one unit of slack per family in the relaxed QP: lower gives way first.
SLACK_PRICE = {
    bar.CM: 1e2,
    bar.ARENA: 1e4,
    bar.WEDGE: 1e4,
    bar.OBSTACLE: 1e4,
    bar.OA: 1e6,
    bar.EXTRA: 1e6,
}
FEASIBILITY_TOL = 1e-6  # a returned command may violate a row by at most this much
DENSE_MAX_ROBOTS = 40  # above this many robots in the QP the sparse back end is used


def configure(settings) -> None:
    """Tight PIQP tolerances so its answer is within ~1e-7 of the exact QP solution."""
    settings.verbose = False
    settings.compute_timings = False
    settings.eps_abs = 1e-10
    settings.eps_rel = 1e-11
    settings.check_duality_gap = True
    settings.eps_duality_gap_abs = 1e-10
    settings.eps_duality_gap_rel = 1e-11
    settings.max_iter = 200


@dataclass
class FilterResult:
    u: np.ndarray  # (N, 2) command to apply [m/s]
    status: np.ndarray  # (N,) Status codes
    rows: Rows  # the rows that went to the solver
    relaxed: bool = False  # the exact QP was infeasible (or failed) and the relaxed QP was used
    max_slack: float = 0.0
    iterations: int = 0
    solve_time_s: float = 0.0  # build + solve
    info: dict = field(default_factory=dict)


class CentralizedFilter:
    """Keeps PIQP solvers alive across ticks and ``update``s them when the shape allows."""

    def __init__(self, scenario: Scenario, *, sparse: bool | None = None, prune: bool = True):
        self.scenario = scenario
        self.n = scenario.n
        self.builder = RowBuilder(scenario)
        self.weights = scenario.weights()
        self.vmax = scenario.safety.max_speed
        self.sparse = sparse
        self.prune = prune
        self._dense: piqp.DenseSolver | None = None
        self._dense_cap = 0

    # ------------------------------------------------------------------ public

    def step(
        self, p: np.ndarray, extra_p: np.ndarray | None, u_ref: np.ndarray
    ) -> FilterResult:
        """Safe command closest to ``u_ref`` at positions ``p`` (N, 2)."""
        t0 = time.perf_counter()
        n = self.n
        if not (np.isfinite(p).all() and np.isfinite(u_ref).all()) or (
            extra_p is not None and not np.isfinite(extra_p).all()
        ):
            return FilterResult(
                np.zeros((n, 2)), np.full(n, int(Status.STOPPED)), Rows.empty(),
                solve_time_s=time.perf_counter() - t0, info={"reason": "non-finite input"},
            )  # fmt: skip
        rows = self.builder.build_active(p, extra_p) if self.prune else self.builder.build(p, extra_p)
        res = self.solve_rows(rows, u_ref)
        res.solve_time_s = time.perf_counter() - t0
        return res

    def solve_rows(self, rows: Rows, u_ref: np.ndarray) -> FilterResult:
        """Solve the filter QP for given rows (exposed so tests can pass hand-made rows)."""
        n = self.n
        u = self._clip(np.array(u_ref, dtype=float))
        status = np.zeros(n, dtype=np.int64)
        if len(rows) == 0:
            return FilterResult(u, status, rows)
        use_sparse = self.sparse if self.sparse is not None else n > DENSE_MAX_ROBOTS
        if use_sparse:
            involved = np.unique(np.concatenate([rows.i, rows.j[rows.j >= 0]]))
        else:
            involved = np.arange(n)
        x, ok, iters = self._solve_exact(rows, u_ref, involved, use_sparse)
        if ok:
            u[involved] = x.reshape(-1, 2)
            if (rows.lhs(u) >= -FEASIBILITY_TOL).all():
                return FilterResult(u, status, rows, iterations=iters)
        # Fallback: relaxed QP with priced slacks.
        x, s, ok2, iters2 = self._solve_relaxed(rows, u_ref, involved)
        if ok2:
            u[involved] = x.reshape(-1, 2)
            gave = s > FEASIBILITY_TOL
            touched = np.unique(np.concatenate([rows.i[gave], rows.j[gave & (rows.j >= 0)]]))
            status[touched] = int(Status.RELAXED)
            return FilterResult(
                u, status, rows, relaxed=True, max_slack=float(s.max(initial=0.0)),
                iterations=iters + iters2,
            )  # fmt: skip
        return FilterResult(
            np.zeros((n, 2)), np.full(n, int(Status.STOPPED)), rows, relaxed=True,
            iterations=iters + iters2, info={"reason": "relaxed QP failed"},
        )  # fmt: skip

    # ------------------------------------------------------------------ internals

    def _clip(self, u: np.ndarray) -> np.ndarray:
        if self.vmax is not None:
            np.clip(u, -self.vmax, self.vmax, out=u)
        return u

    def _local_index(self, rows: Rows, involved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.full(self.n, -1, dtype=np.int64)
        pos[involved] = np.arange(len(involved))
        li = pos[rows.i]
        lj = np.where(rows.j >= 0, pos[np.maximum(rows.j, 0)], -1)
        return li, lj

    def _G(self, rows: Rows, involved: np.ndarray, sparse: bool, cols: int | None = None):
        """G = -A restricted to the involved robots' columns."""
        m = len(rows)
        nv = 2 * len(involved)
        cols = nv if cols is None else cols
        li, lj = self._local_index(rows, involved)
        r = np.arange(m)
        two = lj >= 0
        rr = np.concatenate([r, r, r[two], r[two]])
        cc = np.concatenate([2 * li, 2 * li + 1, 2 * lj[two], 2 * lj[two] + 1])
        vv = -np.concatenate([rows.gi[:, 0], rows.gi[:, 1], rows.gj[two, 0], rows.gj[two, 1]])
        if sparse:
            return sp.csc_matrix((vv, (rr, cc)), shape=(m, cols))
        G = np.zeros((m, cols))
        G[rr, cc] = vv
        return G

    def _box(self, nv: int):
        if self.vmax is None:
            return None, None
        return np.full(nv, -self.vmax), np.full(nv, self.vmax)

    def _solve_exact(
        self, rows: Rows, u_ref: np.ndarray, involved: np.ndarray, sparse: bool
    ) -> tuple[np.ndarray, bool, int]:
        w = np.repeat(self.weights[involved], 2)
        c = -2.0 * w * u_ref[involved].ravel()
        nv = len(c)
        xl, xu = self._box(nv)
        m = len(rows)
        if sparse:
            solver = piqp.SparseSolver()
            configure(solver.settings)
            P = sp.diags(2.0 * w, format="csc")
            solver.setup(P, c, G=self._G(rows, involved, True), h_u=rows.b.copy(), x_l=xl, x_u=xu)
        else:
            # One dense solver kept alive: rows padded with 0 <= 1 up to a capacity that only grows.
            if self._dense is None or m > self._dense_cap or self._dense_nv != nv:
                self._dense_cap = max(m, 2 * self._dense_cap, 8)
                self._dense_nv = nv
                self._dense = piqp.DenseSolver()
                configure(self._dense.settings)
                self._G_buf = np.zeros((self._dense_cap, nv))
                self._h_buf = np.ones(self._dense_cap)
                self._fill_dense(rows, involved, m)
                self._dense.setup(
                    np.diag(2.0 * w), c, G=self._G_buf, h_u=self._h_buf, x_l=xl, x_u=xu
                )
            else:
                self._fill_dense(rows, involved, m)
                self._dense.update(P=np.diag(2.0 * w), c=c, G=self._G_buf, h_u=self._h_buf)
            solver = self._dense
        st = solver.solve()
        x = solver.result.x.copy()
        iters = int(solver.result.info.iter)
        ok = st == piqp.PIQP_SOLVED and np.isfinite(x).all()
        return x, ok, iters

    def _fill_dense(self, rows: Rows, involved: np.ndarray, m: int) -> None:
        self._G_buf[:] = 0.0
        self._h_buf[:] = 1.0
        self._G_buf[:m] = self._G(rows, involved, False)
        self._h_buf[:m] = rows.b

    def _solve_relaxed(
        self, rows: Rows, u_ref: np.ndarray, involved: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool, int]:
        """min sum w |u - u_ref|^2 + sum price_r s_r  s.t.  A u + b + s >= 0, s >= 0, box."""
        m = len(rows)
        w = np.repeat(self.weights[involved], 2)
        nv = len(w)
        price = np.array([SLACK_PRICE[int(f)] for f in rows.family])
        c = np.concatenate([-2.0 * w * u_ref[involved].ravel(), price])
        P = sp.diags(np.concatenate([2.0 * w, np.zeros(m)]), format="csc")
        G = sp.hstack([self._G(rows, involved, True), -sp.eye(m)], format="csc")
        xl = np.concatenate([np.full(nv, -np.inf if self.vmax is None else -self.vmax), np.zeros(m)])
        xu = np.concatenate([np.full(nv, np.inf if self.vmax is None else self.vmax), np.full(m, np.inf)])
        solver = piqp.SparseSolver()
        configure(solver.settings)
        solver.settings.max_iter = 500
        solver.setup(P, c, G=G, h_u=rows.b.copy(), x_l=xl, x_u=xu)
        st = solver.solve()
        z = solver.result.x.copy()
        iters = int(solver.result.info.iter)
        if st != piqp.PIQP_SOLVED or not np.isfinite(z).all():
            return z[:nv], z[nv:], False, iters
        x, s = z[:nv], np.maximum(z[nv:], 0.0)
        return x, s, True, iters
