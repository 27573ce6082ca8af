"""Centralized CBF safety filter on PIQP: the reference every distributed method is checked against.

Solves, every control tick,

    min_u  sum_i w_i |u_i - u_ref_i|^2   s.t.  A u + b >= 0,  |u_x|, |u_y| <= max_speed

with w_i = priority for the human robot and 1 otherwise. Rows that no command inside the speed
box can make active are dropped first (exact; see :meth:`RowBuilder.build_active`) and robots
left without rows get ``clip(u_ref)``, which is their exact optimum.

Working set (exact, and what keeps large teams cheap): of the rows that survive pruning only a
few are active at the optimum (for 1000 robots with all-pairs collision avoidance, about ten
of ten thousand). The filter first checks ``clip(u_ref)``, the optimum without rows: if it
satisfies every row it is the answer. Otherwise it solves the QP on a working set (the rows
``clip(u_ref)`` violates, plus the rows that were binding at the previous tick), checks every
row at that solution, adds the violated ones (by more than ``ADD_TOL`` = 1e-10) and solves
again, until nothing is violated. The last QP is a relaxation of the full one whose solution
satisfies every row, so it is the full QP's solution (the QP is strictly convex, so that
solution is unique). Each round adds at least one row; after ``MAX_ROUNDS`` the full row set is
solved at once. Fewer rows also make PIQP's answer more accurate: an interior-point answer's
distance to the exact one grows with the duality gap, which the inactive rows feed (sent whole,
the benchmark's 10,000-row all-pairs QPs came out 5e-6 to 2e-5 away from the exact solution;
with the working set, 1e-8). ``CentralizedFilter.working_set = False`` sends every candidate
row in one QP instead (for comparisons).

Fallback chain (never the nominal command silently):
1. exact QP solved -> status OK;
2. exact QP infeasible (an infeasible working set means the full QP is infeasible too), or the
   solver fails or returns a point that violates a row -> the *relaxed* QP over every
   candidate row with one L1-penalised slack per row, priced by family (CM 1e2 < arena, wedge,
   obstacle 1e4 < OA, extra agent 1e6), so communication gives way first and collision rows
   last; it is always feasible. The L1 penalty is exact: when the exact QP is feasible and the
   prices exceed its multipliers, the relaxed QP returns the same command. Robots touching a
   relaxed row get status RELAXED;
3. relaxed QP fails too, or an input is not finite -> every robot commands zero: STOPPED.

Back ends: a QP with at most ``DENSE_MAX_ROBOTS`` robots in it goes to a dense PIQP solver,
a bigger one to the sparse solver (scipy CSC, built directly); ``sparse=True/False`` forces one.
Dense solvers are kept alive across ticks, one per number of robots in the QP, with rows padded
(``0 <= 1``) up to a capacity that only grows, and are ``update``d with c, G and h only (P changes
only with unequal weights, the box never). Only the robots in the working set's rows are
variables; every other robot gets ``clip(u_ref)``, its exact optimum.
"""

from __future__ import annotations

import math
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
_PRICE = np.array([SLACK_PRICE[f] for f in range(len(SLACK_PRICE))])
FEASIBILITY_TOL = 1e-6  # a returned command may violate a row by at most this much
DENSE_MAX_ROBOTS = 40  # above this many robots in the QP the sparse back end is used
MAX_ROUNDS = 25  # working-set rounds before the full row set is solved at once
ADD_TOL = 1e-10  # a row outside the working set violated by more than this joins it
BINDING_TOL = 1e-7  # rows with A u + b below this at the solution seed the next working set


def configure(settings) -> None:
    """Tight PIQP tolerances so its answer is within ~1e-8 of the exact QP solution.

    The duality gap is what limits the accuracy: at termination the primal and dual residuals
    are ~1e-15, and the distance to the exact solution scales with the gap (a gap tolerance of
    1e-10 left answers up to 1.2e-6 away on degenerate random teams; 1e-12 costs about one
    interior-point iteration and brings the worst case seen to ~1e-8).
    """
    settings.verbose = False
    settings.compute_timings = False
    settings.eps_abs = 1e-10
    settings.eps_rel = 1e-11
    settings.check_duality_gap = True
    settings.eps_duality_gap_abs = 1e-12
    settings.eps_duality_gap_rel = 1e-13
    settings.max_iter = 200


@dataclass
class FilterResult:
    u: np.ndarray  # (N, 2) command to apply [m/s]
    status: np.ndarray  # (N,) Status codes
    rows: Rows  # the candidate rows (after pruning) the command was solved and checked against
    relaxed: bool = False  # the exact QP was infeasible (or failed) and the relaxed QP was used
    max_slack: float = 0.0
    iterations: int = 0  # PIQP iterations, summed over the working-set rounds
    solve_time_s: float = 0.0  # build + solve
    info: dict = field(default_factory=dict)  # "qp_rows": rows in the last QP, "rounds": QPs solved


def _all_finite(p, u_ref, extra_p) -> bool:
    """Every input finite? (A sum of squares is finite iff every entry is, barring overflow
    beyond ~1e154, which then takes the exact check.)"""
    a = np.asarray(p, dtype=float).reshape(-1)
    b = np.asarray(u_ref, dtype=float).reshape(-1)
    t = a.dot(a) + b.dot(b)
    if extra_p is not None:
        e = np.asarray(extra_p, dtype=float).reshape(-1)
        t += e.dot(e)
    if math.isfinite(t):
        return True
    return bool(
        np.isfinite(a).all() and np.isfinite(b).all()
        and (extra_p is None or np.isfinite(np.asarray(extra_p, dtype=float)).all())
    )  # fmt: skip


class _DenseQP:
    """One dense PIQP solver for ``nr`` robots (2 nr variables), rows padded (0 <= 1) to ``cap``."""

    def __init__(self, cap: int, nr: int):
        nv = 2 * nr
        self.cap = cap
        self.solver = piqp.DenseSolver()
        self.G = np.zeros((cap, nv))
        self.G_flat = self.G.reshape(-1)
        self.h = np.ones(cap)
        # flat[r, l] = positions of (row r, robot l's x and y) in G_flat
        self.flat = (np.arange(cap)[:, None, None] * nv + 2 * np.arange(nr)[None, :, None]
                     + np.arange(2)[None, None, :])  # fmt: skip
        self.ar = np.arange(cap)
        self.used = 0

    def fill(self, rows: Rows, sub: np.ndarray, kw: int, li: np.ndarray, lj: np.ndarray) -> None:
        """G = -A and h = b of rows ``sub`` (local robot indices li, lj) into the buffers."""
        k = len(sub)
        self.G[: self.used] = 0.0
        self.used = k
        Gf = self.G_flat
        Gf[self.flat[self.ar[:k], li]] = -rows.gi.take(sub, axis=0)
        if kw:
            Gf[self.flat[self.ar[:kw], lj]] = -rows.gj.take(sub[:kw], axis=0)
        self.h[:k] = rows.b.take(sub)
        self.h[k:] = 1.0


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
        self.working_set = True  # False: every candidate row in one QP (for comparisons)
        n = self.n
        self._dense_solvers: dict[int, _DenseQP] = {}  # by number of robots in the QP
        self._w2 = np.repeat(np.asarray(self.weights, dtype=float), 2)  # weight per coordinate
        self._P_diag = 2.0 * self._w2
        self._c_scale = -2.0 * self._w2  # c = -2 w u_ref
        self._uniform_w = bool(np.all(self.weights == self.weights[0])) if n else True
        self._mark = np.zeros(max(self.builder.m, 1), dtype=bool)
        self._binding = np.zeros(0, dtype=np.int64)  # row indices binding at the last solution
        self._cols = np.arange(2 * n).reshape(n, 2)  # robot -> its two variables
        self._ar = np.arange(n)
        self._boxes: dict[int, tuple] = {}

    # ------------------------------------------------------------------ public

    def step(self, p: np.ndarray, extra_p: np.ndarray | None, u_ref: np.ndarray) -> FilterResult:
        """Safe command closest to ``u_ref`` at positions ``p`` (N, 2)."""
        t0 = time.perf_counter()
        n = self.n
        if not _all_finite(p, u_ref, extra_p):
            return FilterResult(
                np.zeros((n, 2)), np.full(n, int(Status.STOPPED)), Rows.empty(),
                solve_time_s=time.perf_counter() - t0, info={"reason": "non-finite input"},
            )  # fmt: skip
        if self.prune:
            rows, kp = self.builder._active(p, extra_p)
        else:
            rows, kp = self.builder.build(p, extra_p), self.builder._npair
        # The builder's rows: two-robot rows first (kp of them), with gj = -gi.
        res = self._solve(rows, kp, True, u_ref, rows)
        res.solve_time_s = time.perf_counter() - t0
        return res

    def solve_rows(self, rows: Rows, u_ref: np.ndarray) -> FilterResult:
        """Solve the filter QP for given rows (exposed so tests can pass hand-made rows)."""
        two = (rows.j >= 0).nonzero()[0]
        kp = len(two)
        work = rows
        if kp and two[-1] != kp - 1:  # internally, two-robot rows first
            one = (rows.j < 0).nonzero()[0]
            work = rows.take(np.concatenate([two, one]))
        antisym = bool(np.array_equal(work.gj[:kp], -work.gi[:kp]))
        return self._solve(work, kp, antisym, u_ref, rows)

    # ------------------------------------------------------------------ internals

    def _solve(
        self, rows: Rows, kp: int, antisym: bool, u_ref: np.ndarray, out_rows: Rows
    ) -> FilterResult:
        """The QP on ``rows`` (two-robot rows first, ``kp`` of them); reports ``out_rows``."""
        n = self.n
        u_ref = np.asarray(u_ref, dtype=float)
        vmax = self.vmax
        u = u_ref.clip(-vmax, vmax) if vmax is not None else u_ref.copy()
        status = np.zeros(n, dtype=np.int64)
        m = len(rows)
        if m == 0:
            return FilterResult(u, status, out_rows, info={"qp_rows": 0, "rounds": 0})
        use_sparse = self.sparse  # None: chosen per QP by the number of robots in it
        iters = rounds = 0
        ok = False
        sub = None
        if self.working_set:
            lhs = self._lhs(rows, kp, antisym, u)
            if lhs.min() >= -ADD_TOL:  # clip(u_ref), the optimum without rows, satisfies them all
                if len(self._binding):
                    self._binding = self._binding[:0]
                return FilterResult(u, status, out_rows, info={"qp_rows": 0, "rounds": 0})
            c = self._c_scale * u_ref.reshape(-1)
            work = lhs < -ADD_TOL
            if len(self._binding):
                work |= self._warm(rows)
            while rounds < MAX_ROUNDS:
                sub = work.nonzero()[0]
                kw = int(np.count_nonzero(work[:kp]))  # sub's two-robot rows come first
                x, ok, it = self._solve_exact(rows, sub, kw, u, c, use_sparse)
                iters += it
                rounds += 1
                if not ok:
                    break
                lhs = self._lhs(rows, kp, antisym, x)
                if lhs.min() >= -ADD_TOL:
                    break
                new = lhs < -ADD_TOL
                new &= ~work
                if not new.any():
                    break  # only working-set rows below -ADD_TOL: judged by the check below
                work |= new
            else:
                sub = None  # too many rounds: solve with every row at once
        if sub is None:
            c = self._c_scale * u_ref.reshape(-1)
            sub = np.arange(m)
            x, ok, it = self._solve_exact(rows, sub, kp, u, c, use_sparse)
            iters += it
            rounds += 1
            if ok:
                lhs = self._lhs(rows, kp, antisym, x)
        if ok and lhs.min() >= -FEASIBILITY_TOL:
            self._binding = rows.index.take(sub[lhs.take(sub) < BINDING_TOL])
            return FilterResult(
                x, status, out_rows, iterations=iters, info={"qp_rows": len(sub), "rounds": rounds}
            )
        # Fallback: relaxed QP with priced slacks over every candidate row.
        self._binding = self._binding[:0]
        if use_sparse or (use_sparse is None and n > DENSE_MAX_ROBOTS):
            involved = np.unique(np.concatenate([rows.i, rows.j[rows.j >= 0]]))
        else:
            involved = np.arange(n)
        x, s, ok2, iters2 = self._solve_relaxed(rows, u_ref, involved)
        info = {"qp_rows": m, "rounds": rounds + 1}
        if ok2:
            u[involved] = x.reshape(-1, 2)
            gave = s > FEASIBILITY_TOL
            touched = np.unique(np.concatenate([rows.i[gave], rows.j[gave & (rows.j >= 0)]]))
            status[touched] = int(Status.RELAXED)
            return FilterResult(
                u, status, out_rows, relaxed=True, max_slack=float(s.max(initial=0.0)),
                iterations=iters + iters2, info=info,
            )  # fmt: skip
        info["reason"] = "relaxed QP failed"
        return FilterResult(
            np.zeros((n, 2)), np.full(n, int(Status.STOPPED)), out_rows, relaxed=True,
            iterations=iters + iters2, info=info,
        )  # fmt: skip

    @staticmethod
    def _lhs(rows: Rows, kp: int, antisym: bool, u: np.ndarray) -> np.ndarray:
        """A u + b; two-robot rows are the first ``kp``; ``antisym``: their gj = -gi."""
        ui = u.take(rows.i, axis=0)
        if kp and antisym:
            ui[:kp] -= u.take(rows.j[:kp], axis=0)  # gi . u_i + gj . u_j = gi . (u_i - u_j)
        prod = ui * rows.gi
        val = prod[:, 0] + prod[:, 1]
        if kp and not antisym:
            prod = u.take(rows.j[:kp], axis=0) * rows.gj[:kp]
            val[:kp] += prod[:, 0] + prod[:, 1]
        val += rows.b
        return val

    def _clip(self, u: np.ndarray) -> np.ndarray:
        if self.vmax is not None:
            np.clip(u, -self.vmax, self.vmax, out=u)
        return u

    def _warm(self, rows: Rows) -> np.ndarray:
        """Rows that were binding at the previous solution (a guess that saves rounds).

        Out-of-range indices (hand-made rows) are clipped: a wrong guess only costs time.
        """
        prev, mark = self._binding, self._mark
        mark.put(prev, True, mode="clip")
        warm = mark.take(rows.index, mode="clip")
        mark.put(prev, False, mode="clip")
        return warm

    def _local_index(self, rows: Rows, involved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.full(self.n, -1, dtype=np.int64)
        pos[involved] = np.arange(len(involved))
        li = pos[rows.i]
        lj = np.where(rows.j >= 0, pos[np.maximum(rows.j, 0)], -1)
        return li, lj

    def _G(self, rows: Rows, involved: np.ndarray, sparse: bool, cols: int | None = None):
        """G = -A restricted to the involved robots' columns (CSC built directly when sparse)."""
        m = len(rows)
        nv = 2 * len(involved)
        cols = nv if cols is None else cols
        li, lj = self._local_index(rows, involved)
        if not sparse:
            G = np.zeros((m, cols))
            r = np.arange(m)
            two = lj >= 0
            G[r, 2 * li] = -rows.gi[:, 0]
            G[r, 2 * li + 1] = -rows.gi[:, 1]
            G[r[two], 2 * lj[two]] = -rows.gj[two, 0]
            G[r[two], 2 * lj[two] + 1] = -rows.gj[two, 1]
            return G
        # Row-major (CSR) entries are natural: 2 per individual row, 4 per pair row, in column
        # order within each row; scipy's CSR -> CSC conversion gives sorted indices.
        two = lj >= 0
        nnz_row = np.where(two, 4, 2)
        indptr = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(nnz_row, out=indptr[1:])
        nnz = int(indptr[-1])
        indices = np.empty(nnz, dtype=np.int64)
        data = np.empty(nnz)
        start = indptr[:-1]
        # Put the block with the smaller column first so each row's columns ascend.
        first_i = ~two | (li < lj)
        a_col = np.where(first_i, li, lj)
        b_col = np.where(first_i, lj, li)
        a_val = np.where(first_i[:, None], rows.gi, rows.gj)
        b_val = np.where(first_i[:, None], rows.gj, rows.gi)
        indices[start] = 2 * a_col
        indices[start + 1] = 2 * a_col + 1
        data[start] = -a_val[:, 0]
        data[start + 1] = -a_val[:, 1]
        s2 = start[two]
        indices[s2 + 2] = 2 * b_col[two]
        indices[s2 + 3] = 2 * b_col[two] + 1
        data[s2 + 2] = -b_val[two, 0]
        data[s2 + 3] = -b_val[two, 1]
        return sp.csr_matrix((data, indices, indptr), shape=(m, cols)).tocsc()

    def _box(self, nv: int):
        if self.vmax is None:
            return None, None
        box = self._boxes.get(nv)
        if box is None:
            box = self._boxes[nv] = (np.full(nv, -self.vmax), np.full(nv, self.vmax))
        return box

    def _solve_exact(
        self,
        rows: Rows,
        sub: np.ndarray,
        kw: int,
        u0: np.ndarray,
        c: np.ndarray,
        sparse: bool | None,
    ) -> tuple[np.ndarray, bool, int]:
        """Solve the QP on rows ``sub`` (sorted, the first ``kw`` two-robot rows).

        Returns the team's command (N, 2), ok, iterations. Only the robots in these rows are
        variables; the others keep ``u0`` (= clip(u_ref)), their exact optimum, since the cost
        is separable and their box is then their only constraint.
        """
        ri = rows.i.take(sub)
        rj = rows.j.take(sub[:kw])
        flags = np.zeros(self.n, dtype=bool)
        flags[ri] = True
        flags[rj] = True
        involved = flags.nonzero()[0]
        ni = len(involved)
        cols = self._cols.take(involved, axis=0).reshape(-1)
        c_loc = c.take(cols)
        if sparse is None:
            sparse = ni > DENSE_MAX_ROBOTS
        if sparse:
            rs = rows.take(sub)
            xl, xu = self._box(2 * ni)
            solver = piqp.SparseSolver()
            configure(solver.settings)
            P = sp.diags(self._P_diag.take(cols), format="csc")
            solver.setup(P, c_loc, G=self._G(rs, involved, True), h_u=rs.b, x_l=xl, x_u=xu)
        else:
            pos = np.empty(self.n, dtype=np.int64)
            pos[involved] = self._ar[:ni]
            li, lj = pos.take(ri), pos.take(rj)
            d = self._dense_solvers.get(ni)
            k = len(sub)
            if d is None or k > d.cap:
                d = _DenseQP(max(k, 2 * d.cap if d else 0, 4), ni)
                self._dense_solvers[ni] = d
                d.fill(rows, sub, kw, li, lj)
                xl, xu = self._box(2 * ni)
                configure(d.solver.settings)
                d.solver.setup(
                    np.diag(self._P_diag.take(cols)), c_loc, G=d.G, h_u=d.h, x_l=xl, x_u=xu
                )
            else:
                d.fill(rows, sub, kw, li, lj)
                if self._uniform_w:  # P = 2 I whichever robots are in the QP
                    d.solver.update(c=c_loc, G=d.G, h_u=d.h)
                else:
                    d.solver.update(P=np.diag(self._P_diag.take(cols)), c=c_loc, G=d.G, h_u=d.h)
            solver = d.solver
        st = solver.solve()
        x = solver.result.x.copy()
        iters = int(solver.result.info.iter)
        ok = st == piqp.PIQP_SOLVED and math.isfinite(x.dot(x))
        u = u0.copy()
        u[involved] = x.reshape(-1, 2)
        return u, ok, iters

    def _solve_relaxed(
        self, rows: Rows, u_ref: np.ndarray, involved: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool, int]:
        """min sum w |u - u_ref|^2 + sum price_r s_r  s.t.  A u + b + s >= 0, s >= 0, box."""
        m = len(rows)
        w = np.repeat(self.weights[involved], 2)
        nv = len(w)
        price = _PRICE.take(rows.family)
        c = np.concatenate([-2.0 * w * u_ref[involved].ravel(), price])
        P = sp.diags(np.concatenate([2.0 * w, np.zeros(m)]), format="csc")
        G = sp.hstack([self._G(rows, involved, True), -sp.eye(m)], format="csc")
        v = np.inf if self.vmax is None else self.vmax
        xl = np.concatenate([np.full(nv, -v), np.zeros(m)])
        xu = np.concatenate([np.full(nv, v), np.full(m, np.inf)])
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
