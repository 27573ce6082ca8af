"""Centralized CBF safety filter (daqp and PIQP): the reference every distributed method is
checked against.

Solves, every control tick,

    min_u  sum_i w_i |u_i - u_ref_i|^2   s.t.  A u + b >= 0,  |u_x|, |u_y| <= max_speed

with w_i = priority for the human robot and 1 otherwise. Rows that no command inside the speed
box can make active are dropped first (exact; see :meth:`RowBuilder.build_active`) and robots
left without rows get ``clip(u_ref)``, which is their exact optimum.

Small teams (at most ``SMALL_TEAM`` robots, default back end): every row goes to daqp, a dense
dual active-set solver, in one QP: no pruning, no rounds, a dense matrix whose nonzero
positions are fixed per scenario. At this size the whole QP costs less than the bookkeeping of
a working set (benchmarks/bench_filter.py, crowded family: N = 5 and 21).

Working set (exact, and what keeps large teams cheap): of the rows that survive pruning only a
few are active at the optimum (for 1000 robots with all-pairs collision avoidance, about ten
of ten thousand in a formation, one per robot in a crowd). The filter first checks
``clip(u_ref)``, the optimum without rows: if it satisfies every row it is the answer.
Otherwise it solves the QP on a working set of rows, checks every row at that solution, adds
the violated ones (by more than ``ADD_TOL`` = 1e-10) and solves again, until nothing is
violated. The last QP is a relaxation of the full one whose solution satisfies every row, so
it is the full QP's solution (the QP is strictly convex, so that solution is unique). Each
round adds at least one violated row, and it may drop working-set rows that are slack at the
round's solution x (``A x + b >= BINDING_TOL``): x still solves the QP on the rows kept, so the
next QP's optimal value is strictly higher (it adds a row x violates), no working set comes
back and the rounds end (for an interior-point x, slack only up to PIQP's accuracy: the
answer is still checked against every row). After ``MAX_ROUNDS`` the full row set is solved
at once.
``CentralizedFilter.working_set = False`` sends every candidate row in one QP instead (for
comparisons). Two ways of choosing the rows, both exact:

- full rounds: the rows violated at clip(u_ref) plus the previous tick's binding rows first;
  later rounds add the violated rows together with the nearly violated ones (within
  ``NEAR_FRAC`` of the most a box command can move them: they tend to be violated next) and
  drop none. Few rounds: what the PIQP back ends do, and the default back end when that first
  working set has no component of more than ``LEAN_ROBOTS`` robots (tested before solving);
- lean rounds (default back end otherwise): the first working set is each robot's worst
  violated row (relative to ``|gi|_1 + |gj|_1``) plus the rows binding at the previous tick;
  later rounds add only the violated rows and drop the slack ones (robots left without rows
  go back to clip(u_ref), their exact optimum). More rounds, on small components: in a crowd
  of 100 the rows violated at clip(u_ref) link most robots into one component, and on the
  degree-4 grid they link thousands, while the active set splits into components of at most
  ~170 robots at N = 10 000. Every lean round tests its components before solving: one bigger
  than ``DAQP_MAX_ROBOTS`` cuts the rows just added (or the first working set: first without
  the last tick's rows) to each robot's worst violated row; if that is still too big, PIQP
  takes it, and the rounds stay lean while no PIQP component has more than
  ``LEAN_PIQP_ROBOTS`` robots (a PIQP round on a giant QP costs as much as many daqp rounds).

Components (default back end): the cost is separable by robot, so the working-set QP splits
into the connected components of its rows' robot graph, each an independent QP. A component
of at most ``DAQP_MAX_ROBOTS`` robots goes to daqp (small ones batched, ``BATCH_ROBOTS`` robots
per call), warm-started with the previous round's multipliers; a bigger one goes to sparse
PIQP, whose interior-point answer is then polished (:meth:`CentralizedFilter._polish`): the
equality-constrained QP on its active rows and box faces is solved exactly and kept when it
passes the KKT check. Components the round did not change keep their solution (and a PIQP
answer kept that way is polished with the others at the end). Why two
solvers: daqp is exact (active set) and has no interior-point overhead, which made it 2-5x
faster than PIQP up to 100 robots in a crowd, but it is dense (its cost per iteration grows
with the square of the component's size), while PIQP's sparse factorization scales to
thousands of robots in one component (the degree-4 grid). Accuracy: daqp's answer is exact up
to rounding; PIQP's alone was 2e-7 to 1.3e-6 off on crowded teams whose references lie exactly
on a face of the speed box (a tight bound that carries no force; the interior point converges
slowly there); with the polish, 1e-15.

Fallback chain (never the nominal command silently):
1. exact QP solved -> status OK; daqp stopping without an answer (cycling, iteration limit;
   not infeasibility) hands the same QP to PIQP first;
2. exact QP infeasible (an infeasible working set means the full QP is infeasible too), or the
   solvers fail or return a point that violates a row -> the *relaxed* QP over every
   candidate row with one L1-penalised slack per row, priced by family (CM 1e2 < arena, wedge,
   obstacle 1e4 < OA, extra agent 1e6), so communication gives way first and collision rows
   last; it is always feasible. The L1 penalty is exact: when the exact QP is feasible and the
   prices exceed its multipliers, the relaxed QP returns the same command. Robots touching a
   relaxed row get status RELAXED;
3. relaxed QP fails too, or an input is not finite -> every robot commands zero: STOPPED.

Back ends: ``sparse=None`` (default) is the above; ``sparse=True/False`` forces PIQP on the
whole working-set QP, sparse (scipy CSC, built directly) or dense, polished the same way. Dense
PIQP solvers are kept alive across ticks, one per number of robots in the QP, with rows padded
(``0 <= 1``) up to a capacity that only grows, and are ``update``d with c, G and h only (P
changes only with unequal weights, the box never). Only the robots in the working set's rows
are variables; every other robot gets ``clip(u_ref)``, its exact optimum.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import daqp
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
SMALL_TEAM = 24  # default back end: a team this small sends every candidate row in one QP
COMPONENT_MIN_ROBOTS = 16  # a working set on at most this many robots is one QP, not split
DAQP_MAX_ROBOTS = 120  # default back end: components up to this many robots go to daqp
LEAN_PIQP_ROBOTS = 1000  # rounds stay lean while no component solved by PIQP is bigger
LEAN_ROBOTS = 70  # default back end: a first working set with a bigger component goes lean
BATCH_ROBOTS = 16  # small components are solved together, up to this many robots per QP
DAQP_INF = 1e30  # daqp's "no upper bound"
DAQP_INFEASIBLE = -1  # daqp exit flag: primal infeasible
# Tight primal tolerance: a row counts as violated (and joins daqp's active set) above 1e-12.
DAQP_SETTINGS = {"primal_tol": 1e-12}
POLISH_ACTIVE = 1e-6  # polish: rows with A x + b below this, box faces closer than this, active
POLISH_DUAL_TOL = 1e-9  # polish: multipliers above -this count as nonnegative
MAX_ROUNDS = 25  # working-set rounds before the full row set is solved at once
ADD_TOL = 1e-10  # a row outside the working set violated by more than this joins it
# ... and, when one does and the rounds are not lean, so do the rows with A u + b below NEAR_FRAC
# times the most a command in the speed box can move them, max_speed (|gi|_1 + |gj|_1) (NEAR_TOL
# without a speed box)
NEAR_FRAC = 0.2
NEAR_TOL = 0.3
# Rows with A u + b below this at the solution seed the next tick's working set; a lean round
# keeps them (and drops the other working-set rows, slack at its solution).
BINDING_TOL = 1e-7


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


def _components(n: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the graph on ``n`` nodes with edges (a, b): (count, labels).

    Vectorized label propagation: every node points at a node of its component with a smaller
    or equal index; each sweep points the labels at both ends of every edge at the smaller of
    the two, then jumps pointers twice. At a sweep that changes nothing every label is a root
    (it points at itself) and both ends of every edge have the same one. Components are
    numbered by their smallest node. (scipy's connected_components is as exact, but its matrix
    checks cost ~0.2 ms a call.)
    """
    lab = np.arange(n)
    while True:
        la, lb = lab.take(a), lab.take(b)
        low = np.minimum(la, lb)
        new = lab.copy()
        np.minimum.at(new, la, low)
        np.minimum.at(new, lb, low)
        new = new.take(new)
        new = new.take(new)
        if (new == lab).all():
            break
        lab = new
    root = lab == np.arange(n)
    ids = np.cumsum(root) - 1
    return int(ids[-1]) + 1 if n else 0, ids.take(lab)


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
        # the plain extra-agent rows, when the scenario's have a late-command margin: the
        # first fallback when the rows with it have no exact solution (_drop_reaction_margin)
        self._plain = RowBuilder(scenario, reaction=0.0) if self.builder.reaction else None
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
        self._binding_lam: np.ndarray | None = None  # their daqp multipliers (0: from PIQP)
        self._cols = np.arange(2 * n).reshape(n, 2)  # robot -> its two variables
        self._ar = np.arange(n)
        self._boxes: dict[int, tuple] = {}
        self._lam_row = self._lam_box = None  # daqp multipliers of this tick's last round
        self._H_cache: dict[int, np.ndarray] = {}  # daqp's Hessian per size (uniform weights)
        self._unpolished: list = []  # (rows, two-robot rows, robots) to polish, PIQP answers
        self._ip = np.zeros(n, dtype=bool)  # components path: robots with an unpolished answer
        self._piqp_max = 0  # robots in this round's biggest component solved by PIQP
        self._cc: tuple | None = None  # (rows, count, labels): the last components computed
        # Small-team path (daqp, dense, every candidate row): buffers sized for every row.
        # A small team's QP goes to daqp whole: pruning its rows costs more than it saves.
        self._small = sparse is None and n <= SMALL_TEAM
        if n <= SMALL_TEAM:
            self._small_H = np.diag(self._P_diag)
            self._small_bounds(self.builder.m)
            bld = self.builder
            self._small_A = np.zeros((bld.m, 2 * n))
            ix = self._row_base[: bld.m] + 2 * bld._all_i
            self._small_ix = np.stack([ix, ix + 1], axis=1).reshape(-1)
            npair = bld._npair
            jx = self._row_base[:npair] + 2 * bld._all_j[:npair]
            self._small_jx = np.stack([jx, jx + 1], axis=1).reshape(-1)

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
        full = not self.prune or self._small
        if full:
            rows, kp = self.builder.build(p, extra_p), self.builder._npair
        else:
            rows, kp = self.builder._active(p, extra_p)
        # The builder's rows: two-robot rows first (kp of them), with gj = -gi.
        res = self._solve(rows, kp, True, u_ref, rows, full)
        if res.relaxed and self._plain is not None and self._margin_costs_more(res):
            res = self._drop_reaction_margin(p, extra_p, u_ref, rows, kp, full, res)
        res.solve_time_s = time.perf_counter() - t0
        return res

    def _margin_costs_more(self, res: FilterResult) -> bool:
        """Whether the relaxed command, which keeps the extra-agent rows' late-command margin
        where it can, pays for it with more than CM rows: it gave way on an extra-agent row, or
        on a wall, obstacle or OA row beyond its room for the period (so far that the row's h
        may be below its margin, or below 0 if it is there now, at the next sample: these rows
        are linear or convex in the positions, so h + dt grad(h).u bounds that from below), or
        the relaxation failed."""
        if res.status.max(initial=0) == Status.STOPPED or "gave_way" not in res.info:
            return True
        if bar.EXTRA in res.info["gave_way"]:
            return True
        rows = res.rows
        sel = ((rows.family != bar.CM) & (rows.family != bar.EXTRA)).nonzero()[0]
        if not len(sel):
            return False
        r = rows.take(sel)
        m = self.builder.margin
        level = np.where(r.h >= m, m, 0.0)
        grad_u = r.lhs(res.u) - r.b
        return bool((grad_u + (r.h - level) * self.builder.rate_hz < -FEASIBILITY_TOL).any())

    def _drop_reaction_margin(
        self, p, extra_p, u_ref, rows_t: Rows, kp: int, full: bool, relaxed: FilterResult
    ) -> FilterResult:
        """The filter again with the plain extra-agent rows for the robots the relaxation
        gave way for, when the rows with the late-command margin (``safety.reaction_time``)
        have no exact solution and their relaxation pays for the margin with more than CM
        rows (:meth:`_margin_costs_more`): the margin gives way after the CM rows, and before
        a wall, obstacle or OA row is given up beyond its room. Every other robot keeps it.
        Relaxing the rows with the margin kept it at the price of the arena wall (S11 at a
        reaction time of 19.9 ms left through x_min). ``info["reaction_dropped"]`` (N,) marks
        the robots whose command misses a row with the margin: safe only if their command
        applies at once."""
        robots = relaxed.status != Status.OK
        if not robots.any():  # the relaxation failed: every robot
            robots[:] = True
        swap = ((rows_t.family == bar.EXTRA) & robots[rows_t.i]).nonzero()[0]
        b = rows_t.b.copy()
        b[swap] = self._plain.build(p, extra_p).b[rows_t.index[swap]]
        rows = dataclasses.replace(rows_t, b=b)
        res = self._solve(rows, kp, True, u_ref, rows, full)
        miss = (rows_t.family == bar.EXTRA) & (rows_t.lhs(res.u) < -FEASIBILITY_TOL)
        dropped = np.zeros(self.n, dtype=bool)
        dropped[rows_t.i[miss]] = True
        res.info["reaction_dropped"] = dropped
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
        self,
        rows: Rows,
        kp: int,
        antisym: bool,
        u_ref: np.ndarray,
        out_rows: Rows,
        full: bool = False,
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
        use_sparse = self.sparse  # None: daqp or sparse PIQP per component of the working set
        iters = rounds = 0
        ok = False
        sub = None
        x = u
        if use_sparse is None and n <= SMALL_TEAM and self.working_set:
            res = self._solve_small(rows, kp, u, u_ref, out_rows, full)
            if res is not None:
                return res
            use_sparse = True  # daqp did not finish (not infeasibility): PIQP on the same QP
        if self.working_set:
            lhs = self._lhs(rows, kp, antisym, u)
            if lhs.min() >= -ADD_TOL:  # clip(u_ref), the optimum without rows, satisfies them all
                if len(self._binding):
                    self._binding = self._binding[:0]
                return FilterResult(u, status, out_rows, info={"qp_rows": 0, "rounds": 0})
            c = self._c_scale * u_ref.reshape(-1)
            viol = lhs < -ADD_TOL
            # daqp's multipliers: warm starts for the next round, seeded with the last tick's
            self._lam_row = np.zeros(m)
            box = self._lam_box
            self._lam_box = np.zeros(2 * n)
            warm = None
            if len(self._binding):
                warm = self._warm(rows)
                if self._binding_lam is not None and warm.any():
                    at = warm.nonzero()[0]
                    k = np.searchsorted(self._binding, rows.index.take(at))
                    k = np.minimum(k, len(self._binding) - 1)
                    hit = self._binding.take(k) == rows.index.take(at)
                    self._lam_row[at[hit]] = self._binding_lam.take(k[hit])
                    if hit.any() and box is not None:  # the rows carried over: their faces too
                        self._lam_box = box
            # The first working sets to try, in turn, as (rows, lean, component limit): each is
            # tested before solving and the next one taken if a component to solve has more
            # robots than the limit (None: no limit, PIQP takes what daqp cannot).
            tries = self._first_sets(rows, kp, lhs, viol, warm, use_sparse is None)
            near = kept = None
            self._ip = np.zeros(n, dtype=bool)  # robots holding an unpolished PIQP answer
            while rounds < MAX_ROUNDS:
                for work, lean, limit in tries:  # noqa: B007 (the try taken sets lean)
                    sub = work.nonzero()[0]
                    kw = int(np.count_nonzero(work[:kp]))  # sub's two-robot rows come first
                    self._unpolished = []
                    self._piqp_max = 0
                    if kept is not None:  # robots left without rows: back to clip(u_ref)
                        x = self._reset_free(rows, kp, work, x, u)
                    fresh = work if kept is None else work & ~kept  # components to solve again
                    x1, ok, it = self._solve_exact(
                        rows, sub, kw, x, c, use_sparse, fresh.take(sub), limit
                    )
                    if x1 is not None:
                        break
                x = x1
                iters += it
                rounds += 1
                if not ok:
                    break
                lean = lean and self._piqp_max <= LEAN_PIQP_ROBOTS
                lhs = self._lhs(rows, kp, antisym, x)
                if lhs.min() >= -ADD_TOL and self._unpolished:
                    # Polish once the working set looks complete; the polished point is checked
                    # against every row again (it moved by up to ~1e-6).
                    x = self._polish_all(rows, x, c)
                    lhs = self._lhs(rows, kp, antisym, x)
                if lhs.min() >= -ADD_TOL:
                    break
                if lean:
                    new = lhs < -ADD_TOL
                else:
                    if near is None:
                        near = self._near(rows, kp)
                    new = lhs < near  # the violated rows, and the nearly violated ones, which
                new &= ~work  # the next solution tends to violate (fewer rounds; still exact)
                if not (new & (lhs < -ADD_TOL)).any():
                    break  # only working-set rows below -ADD_TOL: judged by the check below
                if lean:  # rows slack at x leave: x still solves the QP on the rows kept
                    kept = work & (lhs < BINDING_TOL)
                    tries = self._next_sets(rows, kp, lhs, kept, new)
                else:
                    kept = work
                    tries = [(work | new, False, None)]
            else:
                sub = None  # too many rounds: solve with every row at once
        if sub is None:
            c = self._c_scale * u_ref.reshape(-1)
            sub = np.arange(m)
            self._lam_row, self._lam_box = np.zeros(m), np.zeros(2 * n)  # no warm start
            self._unpolished = []
            x, ok, it = self._solve_exact(rows, sub, kp, u, c, use_sparse, None)
            iters += it
            rounds += 1
            if ok:
                x = self._polish_all(rows, x, c)
                lhs = self._lhs(rows, kp, antisym, x)
        if ok and lhs.min() >= -FEASIBILITY_TOL:
            bind = sub[lhs.take(sub) < BINDING_TOL]
            self._binding = rows.index.take(bind)  # sorted: rows keep the scenario's order
            self._binding_lam = self._lam_row.take(bind) if self._lam_row is not None else None
            return FilterResult(
                x, status, out_rows, iterations=iters, info={"qp_rows": len(sub), "rounds": rounds}
            )
        return self._fallback(rows, u, u_ref, status, out_rows, use_sparse, iters, rounds)

    def _fallback(self, rows, u, u_ref, status, out_rows, use_sparse, iters, rounds):
        """The relaxed QP with priced slacks over every candidate row (exact QP infeasible or
        failed); every robot stops if that fails too."""
        n, m = self.n, len(rows)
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
            info["gave_way"] = sorted({int(f) for f in rows.family[gave]})  # families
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

    def _solve_small(
        self, rows: Rows, kp: int, u: np.ndarray, u_ref: np.ndarray, out_rows: Rows, full: bool
    ) -> FilterResult | None:
        """A small team: one daqp QP on every candidate row, dense, no working-set rounds.

        ``u`` is clip(u_ref); ``full``: ``rows`` are the builder's full layout (``build``). Returns
        None when daqp stops for another reason than an optimum
        or infeasibility (cycling, iteration limit), so that PIQP is tried on the same QP.
        """
        n, m = self.n, len(rows)
        nv = 2 * n
        if full:  # the scenario's full row layout: A's nonzero positions never change
            A = self._small_A
            A.reshape(-1).put(self._small_ix, rows.gi)
            if kp:
                A.reshape(-1).put(self._small_jx, rows.gj[:kp])
        else:
            if m > len(self._row_base):  # hand-made rows can outnumber the scenario's
                self._small_bounds(m)
            A = np.zeros((m, nv))
            Af = A.reshape(-1)
            ix = self._row_base[:m] + 2 * rows.i
            Af[ix] = rows.gi[:, 0]
            Af[ix + 1] = rows.gi[:, 1]
            if kp:
                jx = ix[:kp] - 2 * rows.i[:kp] + 2 * rows.j[:kp]
                Af[jx] = rows.gj[:kp, 0]
                Af[jx + 1] = rows.gj[:kp, 1]
        b = rows.b
        status = np.zeros(n, dtype=np.int64)
        ur = u.reshape(-1)
        lhs = A @ ur
        lhs += b
        if lhs.min() >= -ADD_TOL:  # clip(u_ref), the optimum without rows, satisfies them all
            return FilterResult(u, status, out_rows, info={"qp_rows": 0, "rounds": 0})
        f = self._c_scale * u_ref.reshape(-1)
        if self.vmax is None:
            bu, bl = self._small_bu[:m], -b
        else:
            bu = self._small_bu[: nv + m]
            bl = self._small_bl[: nv + m]
            np.negative(b, out=bl[nv:])
        x, _, flag, info = daqp.solve(self._small_H, f, A, bu, bl, **DAQP_SETTINGS)
        iters = int(info["iterations"])
        if flag == DAQP_INFEASIBLE:
            return self._fallback(rows, u, u_ref, status, out_rows, None, iters, 1)
        if flag != 1:
            return None
        x = np.asarray(x)
        if self.vmax is not None:  # daqp may overshoot a face by an ulp
            np.clip(x, -self.vmax, self.vmax, out=x)
        lhs = A @ x
        lhs += b
        if not math.isfinite(x.dot(x)) or lhs.min() < -FEASIBILITY_TOL:
            return None
        return FilterResult(
            x.reshape(n, 2), status, out_rows, iterations=iters, info={"qp_rows": m, "rounds": 1}
        )

    def _reset_free(self, rows: Rows, kp: int, work: np.ndarray, x: np.ndarray, u: np.ndarray):
        """``x`` with every robot outside the rows ``work`` set to ``u`` (clip(u_ref))."""
        sub = work.nonzero()[0]
        held = np.zeros(self.n, dtype=bool)
        held[rows.i.take(sub)] = True
        held[rows.j.take(sub[sub < kp])] = True
        if held.all():
            return x
        free = ~held
        self._ip[free] = False
        x = x.copy()
        x[free] = u[free]
        return x

    def _first_sets(self, rows, kp, lhs, viol, warm, lean):
        """The first working sets to try, in turn: (rows, lean rounds, component limit).

        Without lean rounds (PIQP back ends): the violated rows and the last tick's binding ones.
        With them: those same rows while no component has more than ``LEAN_ROBOTS`` robots (the
        rounds are then not lean: few rounds on small components); else each robot's worst
        violated row with the last tick's rows, then without them, while no component has more
        than ``DAQP_MAX_ROBOTS``; else the worst rows with no limit (PIQP on what is too big).
        """
        full = viol if warm is None else viol | warm
        if not lean:
            yield full, False, None
            return
        yield full, False, LEAN_ROBOTS
        top = self._seed(rows, kp, lhs, viol)
        if warm is not None:
            yield top | warm, True, DAQP_MAX_ROBOTS
        yield top, True, DAQP_MAX_ROBOTS
        yield top, True, None

    def _next_sets(self, rows, kp, lhs, kept, new):
        """A lean round's working sets to try: the rows kept and every violated row ``new``;
        else (a component too big for daqp) only each robot's worst row of ``new``; else that
        with no limit."""
        yield kept | new, True, DAQP_MAX_ROBOTS
        cut = kept | self._seed(rows, kp, lhs, new)
        yield cut, True, DAQP_MAX_ROBOTS
        yield cut, True, None

    def _seed(self, rows: Rows, kp: int, lhs: np.ndarray, viol: np.ndarray) -> np.ndarray:
        """Of the violated rows ``viol``, each robot's most violated one (a lean first working
        set, or the cut of a lean round's new rows).

        Violation is measured relative to ``|gi|_1 + |gj|_1`` (how far a unit command moves the
        row). Any subset of the rows is a valid working set (the rounds add what it misses);
        this one keeps the QP's components small: in a crowd the rows violated at clip(u_ref)
        link most robots into one component, while each robot's worst row alone links few, and
        is mostly active at the optimum.
        """
        vi = viol.nonzero()[0]
        ag = np.abs(rows.gi.take(vi, axis=0))
        l1 = ag[:, 0] + ag[:, 1]
        two = vi < kp
        l1[two] *= 2.0  # |gj|_1 = |gi|_1 on the builder's pair rows (a guess on hand-made rows)
        rel = lhs.take(vi) / np.maximum(l1, 1e-300)
        worst = np.full(self.n, np.inf)
        ri = rows.i.take(vi)
        np.minimum.at(worst, ri, rel)
        vt = vi[two]
        rj = rows.j.take(vt)
        rt = rel[two]
        np.minimum.at(worst, rj, rt)
        pick = rel <= worst.take(ri)
        pick[two] |= rt <= worst.take(rj)
        work = np.zeros(len(rows), dtype=bool)
        work[vi[pick]] = True
        return work

    def _near(self, rows: Rows, kp: int) -> np.ndarray | float:
        """The "nearly violated" threshold per row (see NEAR_FRAC)."""
        if self.vmax is None:
            return NEAR_TOL
        ag = np.abs(rows.gi)
        t = ag[:, 0] + ag[:, 1]
        t[:kp] *= 2.0  # |gj|_1 = |gi|_1 on the builder's pair rows; a bound, so a guess is fine
        t *= NEAR_FRAC * self.vmax
        return t

    def _small_bounds(self, mx: int) -> None:
        """daqp's bounds for up to ``mx`` rows (box first, then rows: -b <= A u <= inf)."""
        nv = 2 * self.n
        self._row_base = np.arange(0, mx * nv, nv, dtype=np.int64)
        self._small_bu = np.full(nv + mx, DAQP_INF)
        self._small_bl = np.full(nv + mx, -DAQP_INF)
        if self.vmax is not None:
            self._small_bu[:nv] = self.vmax
            self._small_bl[:nv] = -self.vmax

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
        fresh: np.ndarray | None,
        limit: int | None = None,
    ) -> tuple[np.ndarray | None, bool, int]:
        """Solve the QP on rows ``sub`` (sorted, the first ``kw`` two-robot rows).

        Returns the team's command (N, 2), ok, iterations; with a ``limit`` (default back end
        only), ``(None, False, 0)`` before anything is solved if a component to solve has more
        than ``limit`` robots. Only the robots in these rows are
        variables; the others keep ``u0``, which is clip(u_ref) (their exact optimum, since the
        cost is separable and their box is then their only constraint) or, for robots of a
        component without ``fresh`` rows, the previous round's solution of that same component.
        """
        ri = rows.i.take(sub)
        rj = rows.j.take(sub[:kw])
        flags = np.zeros(self.n, dtype=bool)
        flags[ri] = True
        flags[rj] = True
        involved = flags.nonzero()[0]
        ni = len(involved)
        pos = np.empty(self.n, dtype=np.int64)
        pos[involved] = self._ar[:ni]
        li, lj = pos.take(ri), pos.take(rj)
        if sparse is None:
            return self._solve_components(rows, sub, kw, involved, li, lj, u0, c, fresh, limit)
        cols = self._cols.take(involved, axis=0).reshape(-1)
        c_loc = c.take(cols)
        if sparse:
            rs = rows.take(sub)
            xl, xu = self._box(2 * ni)
            solver = piqp.SparseSolver()
            configure(solver.settings)
            P = sp.diags(self._P_diag.take(cols), format="csc")
            solver.setup(P, c_loc, G=self._G(rs, involved, True), h_u=rs.b, x_l=xl, x_u=xu)
        else:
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
        if ok:
            self._unpolished.append((sub, kw, involved))
        u = u0.copy()
        u[involved] = x.reshape(-1, 2)
        return u, ok, iters

    def _solve_components(
        self,
        rows: Rows,
        sub: np.ndarray,
        kw: int,
        involved: np.ndarray,
        li: np.ndarray,
        lj: np.ndarray,
        u0: np.ndarray,
        c: np.ndarray,
        fresh: np.ndarray | None,
        limit: int | None = None,
    ) -> tuple[np.ndarray | None, bool, int]:
        """The working-set QP split into its connected components, each solved exactly.

        The cost is separable by robot, so robots linked by no chain of rows are independent
        QPs. A component of at most ``DAQP_MAX_ROBOTS`` robots goes to daqp (a dense dual
        active-set solver: its answer is exact up to rounding); a bigger one to sparse PIQP,
        whose answer is then polished on its active set (:meth:`_polish`). Components without
        a ``fresh`` row are the previous round's, unchanged, and keep its solution in ``u0``.
        """
        ni = len(involved)
        k = len(sub)
        if ni <= COMPONENT_MIN_ROBOTS:
            nc, lab = 1, np.zeros(ni, dtype=np.int64)
        elif kw == 0:  # one-robot rows only: every robot is a component
            nc, lab = ni, self._ar[:ni]
        elif self._cc is not None and self._cc[0] is sub:  # the same rows as the dry run
            nc, lab = self._cc[1], self._cc[2]
        else:
            nc, lab = _components(ni, li[:kw], lj)
            self._cc = (sub, nc, lab)
        u = u0.copy()
        gi = rows.gi.take(sub, axis=0)
        gj = rows.gj.take(sub[:kw], axis=0)
        b = rows.b.take(sub)
        iters = 0
        if nc == 1:
            if limit is not None and ni > limit:
                return None, False, 0
            groups = [(self._ar[:ni], np.arange(k), np.arange(ni))]
        else:
            rl = lab.take(li)
            dirty = np.zeros(nc, dtype=bool)
            dirty[rl if fresh is None else rl[fresh]] = True
            # Groups to solve: each big dirty component alone; small ones batched into QPs of
            # up to BATCH_ROBOTS robots (one daqp call instead of many tiny ones); clean
            # components get group -1 and are not solved again.
            size = np.bincount(lab, minlength=nc)
            dq = dirty.nonzero()[0]
            if limit is not None and size.take(dq).max(initial=0) > limit:
                return None, False, 0
            small = size.take(dq) <= BATCH_ROBOTS
            sq, bq = dq[small], dq[~small]
            gid = np.full(nc, -1, dtype=np.int64)
            gid[sq] = np.cumsum(size.take(sq)) // BATCH_ROBOTS
            ng = int(gid[sq[-1]]) + 1 if len(sq) else 0
            gid[bq] = ng + np.arange(len(bq))
            ng += len(bq)
            glab = gid.take(lab)
            grl = glab.take(li)
            rorder = np.argsort(glab, kind="stable")
            rbound = np.searchsorted(glab.take(rorder), np.arange(ng + 1))
            order = np.argsort(grl, kind="stable")  # within a group, positions ascend
            bound = np.searchsorted(grl.take(order), np.arange(ng + 1))
            loc = np.empty(ni, dtype=np.int64)
            loc[rorder] = self._ar[:ni] - rbound.take(glab.take(rorder))
            groups = [
                (rorder[rbound[q] : rbound[q + 1]], order[bound[q] : bound[q + 1]], loc)
                for q in range(ng)
                if rbound[q + 1] > rbound[q]
            ]
        for robots, rq, loc in groups:
            nq = len(robots)
            glob = involved.take(robots)
            cols = self._cols.take(glob, axis=0).reshape(-1)
            kt = int(np.searchsorted(rq, kw))  # the component's two-robot rows come first
            a_i = loc.take(li.take(rq))
            a_j = loc.take(lj.take(rq[:kt]))
            if nq <= DAQP_MAX_ROBOTS:
                x, flag, it = self._daqp(
                    nq, a_i, a_j, gi.take(rq, axis=0), gj.take(rq[:kt], axis=0), b.take(rq),
                    cols, c, sub.take(rq),
                )  # fmt: skip
                iters += it
                if flag == 1:
                    u[glob] = x.reshape(-1, 2)
                    self._ip[glob] = False
                    continue
                if flag == DAQP_INFEASIBLE:
                    return u, False, iters  # a component infeasible: the whole QP is
            # A big component, or daqp did not finish: sparse PIQP on it, polished.
            x, ok, it = self._piqp_component(rows, sub.take(rq), kt, glob, c)
            iters += it
            if not ok:
                return u, False, iters
            u[glob] = x.reshape(-1, 2)
            self._ip[glob] = True
            self._piqp_max = max(self._piqp_max, len(glob))
        # Every component whose robots hold an interior-point answer, solved in this round or
        # an earlier one (a clean component keeps its answer), is polished once the working set
        # looks complete: with the rows it has now (a subset of those it was solved with, all
        # rows dropped since being slack, so the QP's optimum is the same).
        ipi = self._ip.take(involved)
        if ipi.any():
            rl = lab.take(li)
            for q in np.unique(lab[ipi]):
                rq = (rl == q).nonzero()[0]
                kt = int(np.searchsorted(rq, kw))
                self._unpolished.append((sub.take(rq), kt, involved[lab == q]))
        return u, True, iters

    def _daqp(self, nq, a_i, a_j, gi, gj, b, cols, c, pos) -> tuple[np.ndarray, int, int]:
        """min sum w |u - u_ref|^2 s.t. rows (local robots a_i, a_j) and the box, by daqp.

        ``pos``: the rows' positions in this tick's rows. The multipliers of the previous round
        (``_lam_box``, ``_lam_row``) warm-start daqp: its active set is then nearly right.
        """
        kq = len(b)
        nv = 2 * nq
        A = np.zeros((kq, nv))
        Af = A.reshape(-1)
        base = np.arange(0, kq * nv, nv)
        ix = base + 2 * a_i
        Af[ix] = gi[:, 0]
        Af[ix + 1] = gi[:, 1]
        kt = len(a_j)
        if kt:
            jx = base[:kt] + 2 * a_j
            Af[jx] = gj[:, 0]
            Af[jx + 1] = gj[:, 1]
        if self._uniform_w:  # H = 2 w I whichever robots: one per size, kept (daqp copies it)
            H = self._H_cache.get(nv)
            if H is None:
                H = self._H_cache[nv] = np.diag(self._P_diag[:nv])
        else:
            H = np.diag(self._P_diag.take(cols))
        f = c.take(cols)
        if self.vmax is None:
            bu, bl = np.full(kq, DAQP_INF), -b
        else:
            bu = np.full(nv + kq, DAQP_INF)
            bu[:nv] = self.vmax
            bl = np.empty(nv + kq)
            bl[:nv] = -self.vmax
            np.negative(b, out=bl[nv:])
        lr, lb = self._lam_row, self._lam_box
        warm = {}
        if lr is not None:
            lam0 = lr.take(pos)
            if self.vmax is not None:
                lam0 = np.concatenate([lb.take(cols), lam0])
            if lam0.any():
                warm["dual_start"] = lam0
        x, _, flag, info = daqp.solve(H, f, A, bu, bl, **DAQP_SETTINGS, **warm)
        if warm and flag != 1 and flag != DAQP_INFEASIBLE:  # a bad warm start: start cold
            x, _, flag, info = daqp.solve(H, f, A, bu, bl, **DAQP_SETTINGS)
        x = np.asarray(x)
        if self.vmax is not None:  # daqp may overshoot a face by an ulp (two ufuncs: np.clip's
            np.minimum(x, self.vmax, out=x)  # wrappers cost more than the clipping here)
            np.maximum(x, -self.vmax, out=x)
        if flag == 1:
            if not math.isfinite(x.dot(x)):
                flag = 0
            elif lr is not None:
                lam = np.asarray(info["lam"])
                if self.vmax is None:
                    lr.put(pos, lam)
                else:
                    lb.put(cols, lam[:nv])
                    lr.put(pos, lam[nv:])
        return x, int(flag), int(info["iterations"])

    def _piqp_component(
        self, rows: Rows, sub: np.ndarray, kw: int, glob: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, bool, int]:
        """Sparse PIQP on one component (rows ``sub``, robots ``glob``), to be polished."""
        ni = len(glob)
        cols = self._cols.take(glob, axis=0).reshape(-1)
        c_loc = c.take(cols)
        rs = rows.take(sub)
        xl, xu = self._box(2 * ni)
        solver = piqp.SparseSolver()
        configure(solver.settings)
        P = sp.diags(self._P_diag.take(cols), format="csc")
        solver.setup(P, c_loc, G=self._G(rs, glob, True), h_u=rs.b, x_l=xl, x_u=xu)
        st = solver.solve()
        x = solver.result.x.copy()
        iters = int(solver.result.info.iter)
        ok = st == piqp.PIQP_SOLVED and math.isfinite(x.dot(x))
        return x, ok, iters

    def _polish_all(self, rows: Rows, u: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Polish every interior-point answer of the last round (see :meth:`_polish`)."""
        u = u.copy()
        for sub, kw, glob in self._unpolished:
            ni = len(glob)
            pos = np.empty(self.n, dtype=np.int64)
            pos[glob] = self._ar[:ni]
            li, lj = pos.take(rows.i.take(sub)), pos.take(rows.j.take(sub[:kw]))
            cols = self._cols.take(glob, axis=0).reshape(-1)
            x = u[glob].reshape(-1)
            u[glob] = self._polish(rows, sub, kw, li, lj, ni, cols, c.take(cols), x).reshape(-1, 2)
        self._unpolished = []
        return u

    def _polish(self, rows, sub, kw, li, lj, ni, cols, c_loc, x) -> np.ndarray:
        """The exact solution on the active set of an interior-point answer ``x``, if it checks.

        An interior-point answer is within ~1e-6 of the exact one when a bound is tight but
        carries no force (a reference exactly on a face of the speed box). Rows with
        ``A x + b <= POLISH_ACTIVE`` and box faces within ``POLISH_ACTIVE`` of ``x`` are taken as
        active, and the equality-constrained QP on them is solved exactly: x_F = x_ref_F +
        D A_F^T lam with (A_F D A_F^T) lam = -b - A_B x_B - A_F x_ref_F, D = (2 w)^-1. The
        result replaces ``x`` only if it is a KKT point of the QP (every row and the box hold,
        lam >= 0, box multipliers >= 0), which for a convex QP makes it the optimum;
        otherwise ``x`` is kept as it is.
        """
        from scipy.sparse.linalg import splu

        nv = 2 * ni
        gi = rows.gi.take(sub, axis=0)
        gj = rows.gj.take(sub[:kw], axis=0)
        b = rows.b.take(sub)
        X = x.reshape(-1, 2)

        def lhs_of(X):  # A x + b of the QP's rows, without forming A
            v = (X.take(li, axis=0) * gi).sum(axis=1)
            v[:kw] += (X.take(lj, axis=0) * gj).sum(axis=1)
            return v + b

        w2 = 0.5 * self._P_diag.take(cols)
        xr = -c_loc / (2.0 * w2)
        act = (lhs_of(X) <= POLISH_ACTIVE).nonzero()[0]
        vmax = self.vmax
        xn = xr.copy()  # free coordinates start at the reference, fixed ones on their face
        d = 1.0 / (2.0 * w2)
        if vmax is not None:
            up = x >= vmax - POLISH_ACTIVE
            lo = x <= -vmax + POLISH_ACTIVE
            xn[up] = vmax
            xn[lo] = -vmax
            d[up | lo] = 0.0  # a fixed coordinate does not move with lam
        else:
            up = lo = np.zeros(nv, dtype=bool)
        # The active rows as a CSR matrix (2 entries per individual row, 4 per pair row).
        ka = len(act)
        two = act < kw
        at = act[two]
        ci = (2 * li.take(act)[:, None] + np.arange(2)).reshape(-1)
        cj = (2 * lj.take(at)[:, None] + np.arange(2)).reshape(-1)
        rr = np.concatenate([np.repeat(np.arange(ka), 2), np.repeat(two.nonzero()[0], 2)])
        As = sp.csr_matrix(
            (np.concatenate([gi.take(act, axis=0).reshape(-1), gj.take(at, axis=0).reshape(-1)]),
             (rr, np.concatenate([ci, cj]))),
            shape=(ka, nv),
        )  # fmt: skip
        lam = np.zeros(ka)
        if ka:
            M = (As @ sp.diags(d) @ As.T).tocsc()
            rhs = -b.take(act) - As @ xn
            try:
                lam = splu(M).solve(rhs)
            except RuntimeError:  # singular: dependent active rows; keep the interior answer
                return x
            xn += d * (As.T @ lam)
        if not np.isfinite(lam).all() or (ka and lam.min() < -POLISH_DUAL_TOL):
            return x
        grad = 2.0 * w2 * (xn - xr) - As.T @ lam  # = box multipliers: mu_lo - mu_up
        if (grad[up] > POLISH_DUAL_TOL).any() or (grad[lo] < -POLISH_DUAL_TOL).any():
            return x
        if vmax is not None and np.abs(xn).max(initial=0.0) > vmax:
            return x
        if lhs_of(xn.reshape(-1, 2)).min(initial=0.0) < -ADD_TOL:
            return x
        return xn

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
