"""The machinery shared by the edge-coupled iterative methods (dual ascent, ADMM).

:class:`EdgeSolver` keeps one robot's side of every edge it shares a CM or OA row with:
message bookkeeping (inbox filtering by tick, round and neighbour), the pruning of rows the
speed box makes vacuous, the robot's local projection (exact when its set is a box, else its
LocalQP on PIQP, with the exact 2-D enumeration :func:`exact_2d` as the arbiter), and the
loss-safe certification: numbered proposals and their acknowledgements, the owner's budget
split and hedge, the partner's fallbacks, the closing split around the final iterates with
the stiffness-weighted repair, and the settle rounds that hand a shortfall over
(docs/distributed.md, "Certification"). :mod:`.dual` and :mod:`.admm` add their iterations.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.core.centralized import FEASIBILITY_TOL
from cbfmix.core.distributed import budgets, planar
from cbfmix.core.distributed.localqp import LocalQP
from cbfmix.core.distributed.view import (
    EdgeRow,
    LocalResult,
    LocalRows,
    Message,
    Observation,
    RobotView,
    local_rows,
    reference,
)
from cbfmix.core.status import Status

# settle step: price per unit of budget shortfall per |g| (individual rows: 1e8)
HANDOVER_PRICE = 1e3
H_PRICE_FLOOR = 1e-2  # a budget row's relaxation costs HANDOVER_PRICE / max(|h|, this) per |g|


def handover_price(h) -> np.ndarray:
    """The pipelined schedule's L1 price (per unit |g|) of falling short of a budget row whose
    barrier value is h (its shortfall is made up by the partner a tick later, or never).

    A shortfall of d lowers h by about d dt: a row with room (large h) absorbs it for a while,
    one at h = 0 goes negative at once, and a row far outside its safe set (h << 0, still being
    pulled in, not yet counted) is the cheapest to slow down. Priced by 1 / max(h, floor), a
    row at h = -86 cost as much as one at h = floor: on the 21-robot tree under 30 % message
    loss (pipelined admm) robot 4 gave up cm:4-5 at h = 0.21 to keep pulling cm:3-4 in
    (6 violating ticks; none with |h|, ``tests/core/test_pipelined.py``)."""
    return HANDOVER_PRICE / np.maximum(np.abs(np.asarray(h, dtype=float)), H_PRICE_FLOOR)


EXACT_TOL = planar.EXACT_TOL  # exact_2d: absolute tolerance of a candidate (+1e-12 relative)
INF = float("inf")


def _pair(data: dict, key: str) -> tuple[float, float] | None:
    """A 2-float entry of a message, or None when it is missing or malformed."""
    try:
        x, y = data[key]
        x, y = float(x), float(y)
    except (KeyError, TypeError, ValueError):
        return None
    return (x, y) if math.isfinite(x) and math.isfinite(y) else None


def _floats(data: dict, key: str, n: int) -> list[float] | None:
    """An n-float list entry of a message, or None."""
    v = data.get(key)
    if not isinstance(v, list) or len(v) != n:
        return None
    try:
        out = [float(x) for x in v]
    except (TypeError, ValueError):
        return None
    return out if all(math.isfinite(x) for x in out) else None


@functools.lru_cache(maxsize=64)
def _pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(m, k=1)``, made once per size (a quarter of :func:`exact_2d`'s time on
    the 21-robot tree under message loss went to building them)."""
    ii, jj = np.triu_indices(m, k=1)
    ii.setflags(write=False)
    jj.setflags(write=False)
    return ii, jj


def exact_2d(q: np.ndarray, G: np.ndarray, b: np.ndarray, vmax: float | None) -> np.ndarray | None:
    """LOCAL HELPER (exact): argmin |u - q|^2 s.t. G u + b >= 0 and |u_x|, |u_y| <= vmax.

    The minimiser is q, the projection of q onto one row's line, or a vertex of two rows, so
    the closest feasible candidate is the answer; None when the set is empty. Used when
    LocalQP (PIQP) does not return OK: its interior point stalls at degenerate vertices (three
    or more rows through the optimum, which certification produces at convergence) and then
    reports max-iter although the problem is feasible. Candidates must satisfy every row
    to within ``EXACT_TOL + 1e-12 (|b_r| + |g_r| |u|)`` (budget rows split around slightly
    different points can miss a common vertex by round-off).
    """
    q = np.asarray(q, dtype=float)
    if vmax is not None:
        v = float(vmax)
        G = np.vstack([G, [[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]])
        b = np.concatenate([b, [v, v, v, v]])
    if not (np.isfinite(G).all() and np.isfinite(b).all() and np.isfinite(q).all()):
        return None
    gn = np.hypot(G[:, 0], G[:, 1])
    keep = gn > 0.0
    if (b[~keep] < 0.0).any():
        return None  # a zero row that does not hold
    G, b, gn = G[keep], b[keep], gn[keep]
    if len(b) == 0:
        return q.copy()

    def feasible(X: np.ndarray) -> np.ndarray:
        val = X @ G.T + b
        tol = EXACT_TOL + 1e-12 * (
            np.abs(b)[None, :] + gn[None, :] * np.linalg.norm(X, axis=1)[:, None]
        )
        return (val >= -tol).all(axis=1)

    if feasible(q[None])[0]:
        return q.copy()
    viol = G @ q + b
    X1 = q[None, :] - (viol / (gn * gn))[:, None] * G
    X1 = X1[viol < 0.0]
    cand = X1[feasible(X1)] if len(X1) else X1
    if len(cand) == 0:
        ii, jj = _pairs(len(b))
        a, c = G[ii], G[jj]
        det = a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]
        ok = np.abs(det) > 1e-12 * gn[ii] * gn[jj]
        a, c, det, bi, bj = a[ok], c[ok], det[ok], b[ii[ok]], b[jj[ok]]
        # a.x = -bi, c.x = -bj
        X2 = np.stack(
            [(-bi * c[:, 1] + bj * a[:, 1]) / det, (-bj * a[:, 0] + bi * c[:, 0]) / det], axis=1
        )
        cand = X2[feasible(X2)] if len(X2) else X2
    if len(cand) == 0:
        return None
    return cand[np.argmin(np.sum((cand - q[None, :]) ** 2, axis=1))].copy()


def project_small(
    qx: float, qy: float, rows: list[tuple[float, float, float]], vmax: float | None
) -> tuple[float, float] | None:
    """:func:`exact_2d` in plain floats for a handful of rows (the u-steps' projection onto a
    robot's individual rows and box, K times a tick): the same candidates (q, the feet on the
    violated rows' lines, then the vertices of two rows) and the same tolerance, without
    numpy's per-call overhead (PIQP took about 50 us per u-step on S8). None when the set is
    empty or a row is zero."""
    rs = list(rows)
    if vmax is not None:
        v = float(vmax)
        rs += [(-1.0, 0.0, v), (1.0, 0.0, v), (0.0, -1.0, v), (0.0, 1.0, v)]
    norms = []
    for gx, gy, b in rs:
        n = math.hypot(gx, gy)
        if not n > 0.0 or not math.isfinite(b):
            return None
        norms.append(n)

    def feasible(x: float, y: float) -> bool:
        size = math.hypot(x, y)
        return all(
            gx * x + gy * y + b >= -(EXACT_TOL + 1e-12 * (abs(b) + n * size))
            for (gx, gy, b), n in zip(rs, norms, strict=True)
        )

    if feasible(qx, qy):
        return qx, qy
    best, best_d = None, INF
    for (gx, gy, b), n in zip(rs, norms, strict=True):
        viol = gx * qx + gy * qy + b
        if viol < 0.0:
            t = viol / (n * n)
            x, y = qx - t * gx, qy - t * gy
            d = (x - qx) ** 2 + (y - qy) ** 2
            if d < best_d and feasible(x, y):
                best, best_d = (x, y), d
    if best is not None:
        return best
    for i in range(len(rs)):
        ax, ay, bi = rs[i]
        for j in range(i + 1, len(rs)):
            cx, cy, bj = rs[j]
            det = ax * cy - ay * cx
            if abs(det) <= 1e-12 * norms[i] * norms[j]:
                continue
            x, y = (-bi * cy + bj * ay) / det, (-bj * ax + bi * cx) / det
            d = (x - qx) ** 2 + (y - qy) ** 2
            if d < best_d and feasible(x, y):
                best, best_d = (x, y), d
    return best


def least_violation(
    q: np.ndarray, G: np.ndarray, b: np.ndarray, fam: np.ndarray, vmax: float | None
) -> tuple[np.ndarray | None, float]:
    """LOCAL HELPER: the point closest to ``q`` with the smallest uniform relaxation of the rows.

    Rows of the pairwise families (CM, OA: the certification budgets) are relaxed by
    ``delta |g_r|`` first, the individual rows only if they are infeasible on their own;
    ``delta`` is found by bisection with :func:`exact_2d`. The speed box is never relaxed.
    Returns (point, delta) or (None, inf).
    """
    gn = np.hypot(G[:, 0], G[:, 1])
    soft = np.isin(fam, (bar.CM, bar.OA))
    if exact_2d(q, G[~soft], b[~soft], vmax) is None:
        soft = np.ones(len(b), dtype=bool)
    scale = np.where(soft, np.maximum(gn, 1e-12), 0.0)
    hi = 1e-9
    while exact_2d(q, G, b + hi * scale, vmax) is None:
        hi *= 4.0
        if hi > 1e12:
            return None, INF
    lo = 0.0
    for _ in range(40):
        if hi - lo <= 1e-9 * max(1.0, hi):
            break
        mid = 0.5 * (lo + hi)
        if exact_2d(q, G, b + mid * scale, vmax) is None:
            lo = mid
        else:
            hi = mid
    return exact_2d(q, G, b + hi * scale, vmax), float(hi * scale.max(initial=0.0))


SMALL_ROWS = 6  # the u-step projects exactly in plain floats up to this many individual rows
SETTLE_KINDS = ("sd", "s2", "s3")  # message kind of each settle round
SETTLE_ROUNDS = 1  # settle rounds per tick with certification (closings = 1 + this)
CLAMP_MOVE = 0.01  # [m/s] a proposal moving more than this between rounds is split clamped
STIFF_TOL = 1e-3  # a row within this of its bound binds, for the stiffness report
STIFF_CAP = budgets.PINNED  # a pinned robot's stiffness on the wire (finite numbers only)


class EdgeSolver:
    """Common tick machinery of the edge-coupled iterative methods (dual ascent, ADMM).

    Message bookkeeping: only messages of the current tick, addressed to this robot, from a
    neighbour with an active edge are kept, the latest (by round) of each kind per neighbour;
    ``fresh`` means it was sent in the previous round.

    **Certification** (``certify=True``), loss-safe. Every down message of an edge carries a
    *proposal* ``p = (w_own, w_other)`` (4 floats; ADMM: the edge projection, dual: the two
    iterates) numbered by a per-edge sequence ``q``. The partner keeps the newest one it holds
    and acknowledges its number in each up message (``a``). If the closing message is lost, the
    partner falls back to the split around the newest proposal it received *this tick*, or to
    the half split ``c = b/2`` if it received none this tick (an old proposal may be far from
    the current optimum). In ``closing`` the owner hedges against every fallback the partner
    may take: the split ``budgets.split(b, g_own, g_other, *p)`` of every proposal of this tick
    numbered at or after the latest acknowledgement, plus the half split unless the
    acknowledged proposal is of this tick; it keeps the smallest own share
    ``c_own = b - max c_other`` and sends the partner that largest ``c_other`` (``c``). In
    ``finish`` the partner uses the received ``c`` or recomputes its fallback from
    bit-identical inputs (exactly one of the owner's candidates): status DEGRADED. Either way
    ``c_own + c_other <= b`` for every edge row, so if every robot's final QP (individual
    rows, speed box, ``g_self.u + c >= 0`` per incident edge row) is feasible, every row of the
    centralized problem holds, whatever K was and whichever messages were lost.

    This replaces ``budgets.missing_budget`` (``b - B_owner`` per row), which is safe but makes
    a CM + OA edge infeasible for the partner whenever ``2 B_owner > b_cm + b_oa`` (it must
    assume the owner pushes both parallel rows to its speed limit at once), i.e. almost always
    (K5 HuIL with 20 % loss: UNCERTIFIED at ~75 % of the ticks), and has no rule without a
    speed box.

    An infeasible final QP (proposals far from converged can ask a robot pinned by several
    rows for contradictory moves) is not the end: in the settle step (:meth:`_settle`) the
    robot hands its shortfall to its partners, which absorb it; it reports UNCERTIFIED. Rows
    dropped as vacuous need no budget: they hold for every command in the box, which the final
    QP enforces.
    """

    phases = 2
    UP, DOWN, CERT = "up", "dn", "ct"

    def __init__(
        self, view: RobotView, *, certify: bool = True, settle_rounds: int = SETTLE_ROUNDS,
        clamp: bool = False, standstill: bool = True, **_: object,
    ):  # fmt: skip
        if not isinstance(standstill, bool):
            raise ValueError(f"standstill must be true or false, got {standstill!r}")
        self.standstill = standstill
        if not (isinstance(settle_rounds, int) and 1 <= settle_rounds <= len(SETTLE_KINDS)):
            raise ValueError(
                f"settle_rounds must be an integer from 1 to {len(SETTLE_KINDS)}, "
                f"got {settle_rounds!r}"
            )
        if not isinstance(clamp, bool):
            raise ValueError(f"clamp must be true or false, got {clamp!r}")
        self.settle_rounds = settle_rounds
        self.clamp = clamp
        self.view = view
        self.id = view.id
        self.w = float(view.weight)
        self.vmax = view.max_speed
        self.certify = bool(certify)
        self.qp = LocalQP(view.max_speed)
        self.tick = -1
        self.r = 0
        self.iters = 0
        self.obs: Observation | None = None
        self.rows: LocalRows | None = None  # the rows at obs (set by _start)
        self.edges: dict[int, list[EdgeRow]] = {}
        self._owned: list[int] = []
        self._others: list[int] = []
        self.u = (0.0, 0.0)
        self.ur = (0.0, 0.0)
        self.u_ref = np.zeros(2)
        self.u_nom = np.zeros(2)
        self.inner_status = int(Status.OK)
        self.max_slack = 0.0
        self._reaction_dropped = False  # plain extra-agent rows this tick (_drop_reaction_margin)
        self._got: dict[str, dict[int, tuple[int, dict]]] = {}
        self._heard: set[int] = set()  # neighbours heard from this tick
        self._budget: dict[int, list[float]] = {}  # owner: own budgets of this tick (hedged)
        self._sent: dict[int, list[float]] = {}  # owner: the partner's budgets it sent
        self._act_round, self._act = -1, []  # binding rows at the iterate (per round)
        self._k_in: dict[int, list[float]] = {}  # owner: the partner's stiffness this tick
        self._est: dict[int, tuple[float, float]] = {}  # newest partner iterates, last tick
        # certification state, kept across ticks (reset with the edge)
        self._seq: dict[int, int] = {}  # owner: next proposal number per edge
        self._hist: dict[int, dict[int, tuple]] = {}  # owner: proposals the partner may hold
        self._acked: dict[int, int] = {}  # owner: newest proposal the partner acknowledged
        self._prop: dict[int, tuple[int, tuple]] = {}  # partner: newest proposal held

    # ------------------------------------------------------------------ bookkeeping

    def _start(self, obs: Observation) -> None:
        self.obs = obs
        self.tick = obs.tick
        self.r = 0
        self.iters = 0
        self._got = {self.UP: {}, self.DOWN: {}, self.CERT: {}}
        self._got.update({k: {} for k in SETTLE_KINDS})
        self._closed = False
        self._stage1 = None
        self._settled_rounds = 0
        self._heard = set()
        self._budget = {}
        self._sent = {}
        self._k_in = {}
        self._act_round = -1
        self.u_nom, self.u_ref = reference(self.view, obs)
        self.ur = (float(self.u_ref[0]), float(self.u_ref[1]))
        rows = local_rows(self.view, obs)
        self.rows = rows  # every row at this observation (the agent's telemetry names them)
        self.edges = self._active_edges(rows)
        self._owned = [j for j in self.edges if self.view.owns(j)]
        self._others = [j for j in self.edges if not self.view.owns(j)]
        self.f_ind = rows.ind_family.astype(int)
        self._set_individual(rows.ind_g, rows.ind_b)
        self._reaction_dropped = self._drop_reaction_margin(rows)
        self._box = self._axis_box()
        for d in (self._seq, self._hist, self._acked, self._prop):
            for j in [j for j in d if j not in self.edges]:
                del d[j]  # the edge is gone (or vacuous): its proposals with it

    def _drop_reaction_margin(self, rows: LocalRows) -> bool:
        """The late-command margin of the extra-agent rows (``safety.reaction_time``) is the
        first thing a robot gives up: when its individual rows with the margin leave no command
        in the speed box, it uses the plain extra-agent rows instead (True; the command is then
        safe only if it applies at once, reported as ``info["reaction_dropped"]``). Giving up
        anything else first sent S11's robots, cornered at the x_min wall by the extra agent,
        through the wall (docs/safety-filter.md, "Late commands and the extra agent")."""
        if rows.ind_b_plain is None or self.vmax is None:
            return False
        if planar.project(0.0, 0.0, self._ind, float(self.vmax)) is not None:
            return False
        self._set_individual(rows.ind_g, rows.ind_b_plain)
        return True

    def _set_individual(self, G: np.ndarray, b: np.ndarray) -> None:
        """This tick's individual rows ``G u + b >= 0``, as arrays and as float triples."""
        self.G_ind, self.b_ind = G, b
        self._ind = [(float(g[0]), float(g[1]), float(c)) for g, c in zip(G, b, strict=True)]

    def _active_edges(self, rows: LocalRows) -> dict[int, list[EdgeRow]]:
        """Edge rows per partner, CM before OA, without rows the speed box makes vacuous."""
        out: dict[int, list[EdgeRow]] = {}
        for r in sorted(rows.edge, key=lambda e: (e.partner, e.family)):
            if self.vmax is not None:
                bound = budgets.contribution_bound(r.gs, self.vmax) + budgets.contribution_bound(
                    r.go, self.vmax
                )
                if r.b >= bound:
                    continue
            out.setdefault(r.partner, []).append(r)
        return out

    def _accept(self, inbox: list[Message]) -> None:
        for m in inbox:
            if m.tick != self.tick or m.dst != self.id or m.src not in self.edges:
                continue
            box = self._got.get(m.kind)
            if box is None or not isinstance(m.data, dict):
                continue
            j = m.src
            self._heard.add(j)
            old = box.get(j)
            if old is None or m.round > old[0]:
                box[j] = (m.round, m.data)
            if m.kind == self.DOWN and not self.view.owns(j):
                self._hold(j, m.data)
            elif m.kind == self.UP and self.view.owns(j):
                kappa = _floats(m.data, "k", len(self.edges[j])) if "k" in m.data else None
                if kappa is not None and min(kappa) >= 0.0:
                    self._k_in[j] = kappa
                a = m.data.get("a")
                if isinstance(a, int) and a in self._hist.get(j, {}) and a > self._acked.get(j, -1):
                    self._acked[j] = a
                    self._hist[j] = {k: p for k, p in self._hist[j].items() if k >= a}

    def residual(self) -> float:
        """This robot's stopping measure (``_res`` is kept by each method)."""
        return max(self._res.values(), default=0.0)

    @property
    def closings(self) -> int:
        """How many closing steps a tick has: budgets, then (with certification) the settle
        rounds' exchanges of deficits."""
        return 1 + self.settle_rounds if self.certify else 1

    def closing(self, inbox: list[Message]) -> list[Message]:
        """The first call ends the iterations (:meth:`_close`, each method's own); with
        certification the others are the settle rounds (:meth:`_settle`)."""
        if self._closed and self.certify:
            return self._settle(inbox, self._settled_rounds + 1)
        self._closed = True
        return self._close(inbox)

    def _close(self, inbox: list[Message]) -> list[Message]:  # pragma: no cover - abstract
        raise NotImplementedError

    def expected_senders(self) -> set[int]:
        """Who the next inbox should hold messages from: after an even step (begin, up rounds)
        the partners of the edges this robot owns send up; after an odd one (down rounds,
        closing) the owners of the other edges send down; after the settle step every
        partner sends its deficits."""
        if self._settled_rounds:
            return set(self.edges)
        return set(self._owned) if self.r % 2 == 0 else set(self._others)

    def _latest(self, kind: str, j: int) -> tuple[dict | None, bool]:
        got = self._got[kind].get(j)
        if got is None:
            return None, False
        return got[1], got[0] == self.r - 1

    def _msg(self, kind: str, j: int, data: dict) -> Message:
        return Message(kind, self.tick, self.r, self.id, j, data)

    # ------------------------------------------------------------------ proposals

    def _propose(self, j: int, w_own, w_other, data: dict) -> None:
        """Owner: number a proposal, remember it, and add it to the down message ``data``."""
        if not self.certify:
            return
        k = self._seq.get(j, 0)
        self._seq[j] = k + 1
        p = (float(w_own[0]), float(w_own[1]), float(w_other[0]), float(w_other[1]))
        clamp = self._unsettled(j, p)
        self._hist.setdefault(j, {})[k] = (p, self.tick, clamp)
        data["q"] = k
        data["p"] = list(p)
        if clamp:
            data["z"] = 1

    def _unsettled(self, j: int, p: tuple) -> bool:
        """With ``clamp`` (option, off by default): whether proposal p is still moving, i.e.
        either endpoint's iterate moved more than CLAMP_MOVE since the previous proposal of
        this tick (or there is none). Such a split is clamped to [0, b] (budgets.split): far
        from convergence a proposal can ask a robot to make room it does not have, while with
        every budget >= 0 standing still meets them. Off by default: in closed loop it held
        robots still at start-up and after jumps (K5 HuIL, K = 1: 22 ticks more than 0.01 m/s
        off centralized instead of 6) and multiplied the fallbacks on S13b (admm K = 1: 474
        robot-ticks instead of 14), for no fewer violations there."""
        if not self.clamp:
            return False
        last = max(
            ((k, v) for k, v in self._hist.get(j, {}).items() if v[1] == self.tick),
            default=None,
        )
        if last is None:
            return True
        q = last[1][0]
        return (
            max(math.hypot(p[0] - q[0], p[1] - q[1]), math.hypot(p[2] - q[2], p[3] - q[3]))
            > CLAMP_MOVE
        )

    def _hold(self, j: int, data: dict) -> None:
        """Partner: keep the newest proposal received from the owner j."""
        k = data.get("q")
        p = _floats(data, "p", 4)
        if isinstance(k, int) and p is not None and k > self._prop.get(j, (-1, None, -1))[0]:
            self._prop[j] = (k, tuple(p), self.tick, data.get("z") == 1)

    def _ack(self, j: int, data: dict) -> dict:
        """Partner: acknowledge the newest proposal held, in the up message ``data``; the first
        up message of a tick also reports this robot's stiffness on the edge (``k``, one float
        per row, for the owner's closing split: active sets change slowly, and computing it
        every round cost a third of the solver's time)."""
        if self.certify:
            if j in self._prop:
                data["a"] = self._prop[j][0]
            if self.r == 0:
                data["k"] = self._stiffness(j)
        return data

    def _splits(self, j: int, p: tuple, stiff=None, clamp=False) -> list[tuple[float, float]]:
        """(c_owner, c_partner) per row of edge j around proposal p, as the owner computes it
        (``stiff``: the endpoints' per-row stiffness for the repair, owner's first; ``clamp``:
        budgets in [0, b], see :meth:`_unsettled`)."""
        own = self.view.owns(j)
        rows = [(r.b, *((r.gs, r.go) if own else (r.go, r.gs))) for r in self.edges[j]]
        po, pt = budgets.repair(rows, p[:2], p[2:], stiff)
        return [budgets.split(b, go, gt, po, pt, self.vmax, clamp=clamp) for b, go, gt in rows]

    # ------------------------------------------------------------------ stiffness

    def _partner_estimate(self, j: int) -> tuple[float, float] | None:
        """The newest iterate this robot knows of neighbour j (up message's ``u`` at the
        owner, the held proposal's owner half at the partner; before any of this tick, the
        previous tick's)."""
        if self.view.owns(j):
            data, _ = self._latest(self.UP, j)
            got = None if data is None else _pair(data, "u")
        else:
            held = self._prop.get(j)
            got = (held[1][0], held[1][1]) if held is not None and held[2] == self.tick else None
        return got if got is not None else self._est.get(j)

    def _active_normals(self) -> list[tuple[int, float, float]]:
        """(edge or -1, g) of the rows that bind at this robot's iterate, within STIFF_TOL:
        individual rows, speed-box sides, and edge rows at the newest known partner iterate."""
        if self._act_round == self.r:
            return self._act
        ux, uy = self.u
        act = [(-1, gx, gy) for gx, gy, b in self._ind if gx * ux + gy * uy + b <= STIFF_TOL]
        if self.vmax is not None:
            v = float(self.vmax)
            act += [(-1, -1.0, 0.0)] if ux >= v - STIFF_TOL else []
            act += [(-1, 1.0, 0.0)] if ux <= -v + STIFF_TOL else []
            act += [(-1, 0.0, -1.0)] if uy >= v - STIFF_TOL else []
            act += [(-1, 0.0, 1.0)] if uy <= -v + STIFF_TOL else []
        for j, rows in self.edges.items():
            uj = self._partner_estimate(j)
            if uj is None:
                continue
            for r in rows:
                gs, go = r.g_self, r.g_other
                if gs[0] * ux + gs[1] * uy + go[0] * uj[0] + go[1] * uj[1] + r.b <= STIFF_TOL:
                    act.append((j, float(gs[0]), float(gs[1])))
        self._act_round, self._act = self.r, act
        return act

    def _stiffness(self, j: int) -> list[float]:
        """Per row of edge j: how far this robot must move per unit of the row, its other
        binding rows held (:func:`budgets.stiffness`; capped at STIFF_CAP to stay finite)."""
        act = [(ax, ay) for e, ax, ay in self._active_normals() if e != j]
        return [min(budgets.stiffness(r.gs, act), STIFF_CAP) for r in self.edges[j]]

    def _fresh_split(self, j: int) -> list[float] | None:
        """Owner, in closing: the partner's shares around both endpoints' *final* iterates
        (the partner's from its last up message, which also carries its stiffness), with the
        stiffness-weighted repair; None if that message is not of the last round."""
        data, fresh = self._latest(self.UP, j)
        if not fresh or data is None:
            return None
        uj = _pair(data, "u")
        if uj is None:
            return None
        p = (float(self.u[0]), float(self.u[1]), uj[0], uj[1])
        k_other = self._k_in.get(j)
        stiff = None if k_other is None else (self._stiffness(j), k_other)
        return [c[1] for c in self._splits(j, p, stiff, self._unsettled(j, p))]

    def _certify_edge(self, j: int) -> list[float]:
        """Owner, in closing: the partner's budgets to send, and own budgets safe against every
        budget the partner may use (the sent one, or its fallback if the message is lost)."""
        hist = self._hist.get(j, {})
        acked = self._acked.get(j, -1)
        # the partner uses a proposal of this tick if it holds one, else the half split
        shares = [
            [c[1] for c in self._splits(j, p, clamp=cl)]
            for k, (p, tk, cl) in hist.items()
            if k >= acked and tk == self.tick
        ]
        if not (acked in hist and hist[acked][1] == self.tick):
            shares.append([0.5 * r.b for r in self.edges[j]])
        fresh = self._fresh_split(j)
        if fresh is not None:
            shares.append(fresh)
        worst = [max(cs) for cs in zip(*shares, strict=True)]
        self._budget[j] = [r.b - c for r, c in zip(self.edges[j], worst, strict=True)]
        self._sent[j] = worst if fresh is None else fresh
        return self._sent[j]

    def _partner_budget(self, j: int) -> tuple[list[float], bool]:
        """Partner, in finish: (budgets, received) for edge j."""
        data, _ = self._latest(self.CERT, j)
        cs = None if data is None else _floats(data, "c", len(self.edges[j]))
        if cs is not None:
            return cs, True
        held = self._prop.get(j)
        if held is not None and held[2] == self.tick:
            return [c[1] for c in self._splits(j, held[1], clamp=held[3])], False
        return [0.5 * r.b for r in self.edges[j]], False  # no proposal of this tick: half split

    # ------------------------------------------------------------------ local projection

    def _axis_box(self) -> tuple[float, float, float, float] | None:
        """Individual rows and speed box as a box (xlo, xhi, ylo, yhi) if all are axis-aligned."""
        v = INF if self.vmax is None else float(self.vmax)
        lo, hi = [-v, -v], [v, v]
        for gx, gy, b in self._ind:
            if gx != 0.0 and gy != 0.0:
                return None
            if gx == 0.0 and gy == 0.0:
                if b < 0.0:
                    return None  # infeasible row: leave it to LocalQP's relaxed fallback
                continue
            k, g = (0, gx) if gx != 0.0 else (1, gy)
            bound = -b / g
            if g > 0.0:
                lo[k] = max(lo[k], bound)
            else:
                hi[k] = min(hi[k], bound)
        if lo[0] > hi[0] or lo[1] > hi[1]:
            return None
        return lo[0], hi[0], lo[1], hi[1]

    def project(self, mx: float, my: float, weight: float) -> tuple[float, float]:
        """argmin_{u in U_i} |u - m|^2, U_i = {individual rows, speed box} of this robot.

        Exact shortcuts: a clip when U_i is a box, ``m`` itself when it is feasible; otherwise
        the robot's LocalQP (PIQP; its relaxed fallback when U_i is empty, which a feasible
        centralized problem excludes). ``weight`` only prices that fallback.
        """
        bx = self._box
        if bx is not None:
            self.inner_status = int(Status.OK)
            return min(max(mx, bx[0]), bx[1]), min(max(my, bx[2]), bx[3])
        if self.vmax is None or (abs(mx) <= self.vmax and abs(my) <= self.vmax):
            if all(gx * mx + gy * my + b >= 0.0 for gx, gy, b in self._ind):
                self.inner_status = int(Status.OK)
                return mx, my
        if self.vmax is not None:
            x = planar.project(mx, my, self._ind, self.vmax)
            if x is not None:
                self.inner_status = int(Status.OK)
                self.max_slack = 0.0
                return x
        elif len(self._ind) <= SMALL_ROWS:
            x = project_small(mx, my, self._ind, self.vmax)
            if x is not None:
                self.inner_status = int(Status.OK)
                self.max_slack = 0.0
                return x
        u, self.inner_status = self._solve(
            np.array([mx, my]), self.G_ind, self.b_ind, self.f_ind, weight
        )
        return float(u[0]), float(u[1])

    def _solve(self, q: np.ndarray, G: np.ndarray, b: np.ndarray, fam: np.ndarray, weight: float):
        """LocalQP (PIQP); if it does not return OK, the exact 2-D enumeration decides."""
        sol = self.qp.solve(q, G, b, fam, weight)
        self.max_slack = sol.max_slack
        if sol.status == Status.OK:
            return sol.u, int(Status.OK)
        x = exact_2d(q, G, b, self.vmax)
        if x is not None:
            self.max_slack = 0.0
            return x, int(Status.OK)
        if sol.status == Status.STOPPED and np.isfinite(q).all():
            # PIQP's relaxed QP failed too: rather than a zero command (unsafe next to
            # neighbours that rely on their budgets), the least uniformly relaxed point
            x, slack = least_violation(q, G, b, fam, self.vmax)
            if x is not None:  # LocalQP's own rule: a slack within FEASIBILITY_TOL counts as solved
                self.max_slack = slack
                return x, int(Status.OK if slack <= FEASIBILITY_TOL else Status.RELAXED)
        return sol.u, int(sol.status)

    # ------------------------------------------------------------------ result

    def _budgets(self) -> tuple[dict[int, list[float]], list[int]]:
        """This robot's budget per incident edge row, and the partners whose budget is missing."""
        out: dict[int, list[float]] = {}
        missing: list[int] = []
        for j in self.edges:
            if self.view.owns(j):
                if j not in self._budget:  # closing() was skipped
                    self._certify_edge(j)
                out[j] = list(self._budget[j])
            else:
                out[j], received = self._partner_budget(j)
                if not received:
                    missing.append(j)
        return out, missing

    def _stack(self, cs: dict[int, list[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of the certified local QP: individual rows, then ``g_self.u + c >= 0`` per
        edge row (the speed box is the QP's bound)."""
        G, b, fam = [self.G_ind], [self.b_ind], [self.f_ind]
        for j, rows in self.edges.items():
            G.append(np.array([r.g_self for r in rows]))
            b.append(np.array(cs[j], dtype=float))
            fam.append(np.array([r.family for r in rows], dtype=int))
        return np.vstack(G), np.concatenate(b), np.concatenate(fam).astype(int)

    def _solve_budgets(self, cs: dict[int, list[float]]) -> tuple[np.ndarray, int]:
        """The certified local QP; if it is infeasible, a command that misses the budgets so
        the shortfall can be handed to the partners: an L1-priced relaxation (per unit |g|) of
        the budget rows, with the individual rows priced 10^5 times higher (kept whenever they
        can be) and the speed box kept. L1 concentrates the shortfall on few edges, which
        leaves the other partners alone; on the congested random teams of the tests it left
        half as many violated rows as the minimax relaxation (:func:`least_violation`). The
        price is flat here, not :func:`handover_price`: the settle exchange hands the shortfall
        over within the tick, and priced by 1 / |h| it went to rows far outside that the
        partners could not absorb (rows violated by up to 180 on those teams).

        First, with ``standstill`` (the default), the same QP with every share cut to what this
        robot alone may use of its row (:func:`budgets.standstill`): its command is then safe
        whether or not each partner's command reaches its robot in time. Only if that is
        infeasible are the shares used as split."""
        if self.standstill:
            capped = {j: budgets.standstill(self.edges[j], c) for j, c in cs.items()}
            if capped != cs:
                G, b, fam = self._stack(capped)
                u, st = self._solve(self.u_ref, G, b, fam, self.w)
                if st == Status.OK:
                    return np.asarray(u, dtype=float), int(st)
        G, b, fam = self._stack(cs)
        u, st = self._solve(self.u_ref, G, b, fam, self.w)
        if st != Status.OK and np.isfinite(self.u_ref).all():
            gn = np.maximum(np.hypot(G[:, 0], G[:, 1]), 1e-9)
            soft = np.zeros(len(b), dtype=bool)
            soft[len(self.b_ind) :] = True  # the budget rows
            sol = self.qp.relaxed(
                self.u_ref, G, b, np.where(soft, HANDOVER_PRICE, 1e8) / gn, self.w
            )
            x = sol.u if sol.status != Status.STOPPED else None
            if x is not None and self._individual_ok(x):
                return np.asarray(x, dtype=float), int(Status.RELAXED)
        return np.asarray(u, dtype=float), int(st)

    def _trusts(self, u: np.ndarray, cs: dict[int, list[float]]) -> bool:
        """The applied command uses more of a row than this robot alone may (``b_alone``): it
        is certified only if every partner's command reaches its robot in time (the
        standstill-capped QP was infeasible). Reported as ``info["trusting"]``, as the
        pipelined schedule reports its own; before, such a lockstep command counted as plain
        OK (K5 HuIL's hub at start-up, on cm:2-3's boundary)."""
        if not self.standstill:
            return False
        return any(
            float(r.g_self @ u) + min(c, r.b_alone) < -FEASIBILITY_TOL
            for j, rows in self.edges.items()
            for r, c in zip(rows, cs[j], strict=True)
        )

    def _deficits(self, u: np.ndarray, cs: dict[int, list[float]]) -> dict[int, list[float]]:
        """Per edge row, how far ``u`` falls short of its budget (0 where it is met)."""
        return {
            j: [max(0.0, -float(r.g_self @ u + c)) for r, c in zip(rows, cs[j], strict=True)]
            for j, rows in self.edges.items()
        }

    def _individual_ok(self, u: np.ndarray) -> bool:
        return bool((self.G_ind @ u + self.b_ind >= -FEASIBILITY_TOL).all())

    def _settle(self, inbox: list[Message], n: int, *, step: bool = True) -> list[Message]:
        """Settle round n (closing step n + 1): solve the certified QP and hand any budget
        deficit over.

        A robot whose certified QP is infeasible applies its relaxed solution and tells each
        partner by how much it misses each shared row's budget (``d``, one float per row; zeros
        when it meets them, so a partner never waits for a message that is not coming). The
        partner tightens its own budget by that amount (:meth:`_absorb`): the two local rows
        still add up to the centralized row, now around the deficient robot's actual command.
        Round 1 also settles the hedge (``s``, ``g``, see the module docs); each later round
        first absorbs the previous round's deficits, so a partner that could not absorb one
        passes its own shortfall on, one hop per round.
        """
        if step:
            self._accept(inbox)
            self.r += 1
        if n == 1:
            out = self._settle_first()
        else:
            if self._absorb(n - 1):
                self._stage = self._solve_budgets(self._cs)
            u, st = self._stage
            d = self._deficits(u, self._cs) if st != Status.OK else self._zeros()
            self._said = (d, None)
            out = [self._msg(SETTLE_KINDS[n - 1], j, {"d": d[j]}) for j in self.edges]
        self._settled_rounds = n
        return out

    def _zeros(self) -> dict[int, list[float]]:
        return {j: [0.0] * len(r) for j, r in self.edges.items()}

    def _settle_first(self) -> list[Message]:
        self._closing_data()
        cs, missing = self._budgets()
        # an owner's budgets are hedged against its partner's fallbacks (its closing message
        # may be lost); ``sent``: its budgets if the partner holds the ones it sent
        sent = {
            j: [r.b - c for r, c in zip(self.edges[j], self._sent[j], strict=True)]
            for j in self._owned
            if j in self._sent
        }
        zeros = self._zeros()
        u, st = self._solve_budgets(cs)
        if st == Status.OK:
            d, ds = zeros, {j: zeros[j] for j in sent}
        else:
            looser = any(any(m > c for m, c in zip(v, cs[j], strict=True)) for j, v in sent.items())
            u2, st2 = self._solve_budgets({**cs, **sent}) if looser else (u, st)
            if st2 == Status.OK:  # feasible once the partners confirm: no shortfall for them
                u, st = u2, int(Status.OK)
                d, ds = self._deficits(u, cs), {j: zeros[j] for j in sent}
            else:
                d, ds = self._deficits(u, cs), self._deficits(u, {**cs, **sent})
        self._stage1 = (u, st)
        self._stage = (u, st)
        self._cs, self._missing, self._said = dict(cs), missing, (d, ds)
        self._confirmed, self._silent, self._handed, self._absorbed = set(), set(), False, set()
        out = []
        for j in self.edges:
            data = {"d": d[j]}
            if j in sent:
                data["s"] = ds[j]  # the shortfall for a partner that holds the sent budgets
            if not self.view.owns(j) and j not in missing:
                data["g"] = 1  # got the owner's budgets: it may drop its hedge
            out.append(self._msg(SETTLE_KINDS[0], j, data))
        return out

    def _absorb(self, n: int) -> bool:
        """Take in settle round n's messages: drop the hedge where a partner confirmed (round
        1), keep this robot's own promises (its share of a row it handed a shortfall over on is
        its budget plus the shortfall), tighten the budgets by the partners' shortfalls.
        True if the command must be solved again."""
        d_out, s_out = self._said
        u = self._stage[0]
        cs = self._cs
        absorbed: dict[int, list[float]] = {}
        loosened = False
        for j, rows in self.edges.items():
            data, _ = self._latest(SETTLE_KINDS[n - 1], j)
            dj = None if data is None else _floats(data, "d", len(rows))
            if dj is None:
                self._silent.add(j)
                continue
            if n == 1:
                sj = _floats(data, "s", len(rows))
                if sj is not None and not self.view.owns(j) and j not in self._missing:
                    dj = sj  # this robot holds the budgets its owner sent
                if self.view.owns(j) and data.get("g") == 1 and j in self._sent:
                    self._confirmed.add(j)
                    # the partner uses exactly the budgets sent: the hedge against its
                    # fallbacks is no longer needed (the command changes only if a loosened
                    # row binds at it)
                    mine = [r.b - c for r, c in zip(rows, self._sent[j], strict=True)]
                    loosened |= any(
                        m > c and float(r.g_self @ u) + c <= FEASIBILITY_TOL
                        for r, m, c in zip(rows, mine, cs[j], strict=True)
                    )
                    cs[j] = mine
            if any(x > 0.0 for x in dj):
                absorbed[j] = dj
        given = {
            j: (s_out[j] if s_out is not None and j in self._confirmed else ds)
            for j, ds in d_out.items()
        }
        handed = any(x > FEASIBILITY_TOL for ds in given.values() for x in ds)
        self._handed |= handed
        self._absorbed |= set(absorbed)
        for j in cs:
            mine = given.get(j) if handed else None
            take = absorbed.get(j)
            cs[j] = [
                c + (max(0.0, mine[k]) if mine else 0.0) - (max(0.0, take[k]) if take else 0.0)
                for k, c in enumerate(cs[j])
            ]
        return bool(absorbed) or (loosened and not handed)

    def _settled(self) -> tuple[np.ndarray, int, dict]:
        """After the last settle round: absorb its deficits and solve once more if needed.

        Status: OK when this robot's certified QP (with the deficits it absorbed) is feasible
        and it never handed a shortfall over; UNCERTIFIED when it handed one over or could not
        absorb one (a row of this robot may then give way: never silent); DEGRADED when a
        budget or a partner's settle message is missing (the conservative rules applied).
        A driver that ran fewer settle rounds gets the same answer with every partner silent.
        """
        done = self._settled_rounds
        if done < self.settle_rounds:
            self.r -= 1  # (the rounds it skipped are of the steps before this one)
            for n in range(done + 1, self.settle_rounds + 1):
                self._settle([], n, step=False)
            self.r += 1
        if self._absorb(self.settle_rounds):
            self._stage = self._solve_budgets(self._cs)
        u, st = self._stage
        if self._handed or st != Status.OK:
            status = int(Status.UNCERTIFIED) if st in (Status.OK, Status.RELAXED) else st
        elif self._missing or self._silent:
            status = int(Status.DEGRADED)
        else:
            status = int(Status.OK)
        info = {
            "missing": self._missing + sorted(self._silent - set(self._missing)),
            "handed": self._handed,
            "absorbed": sorted(self._absorbed),
            "max_slack": self.max_slack,
        }
        if status == Status.OK and self._trusts(np.asarray(u, dtype=float), self._cs):
            info["trusting"] = True
        return u, status, info

    def _closing_data(self) -> None:
        """Partner: take what the owners' closing messages carry (each method's own part)."""

    def finish(self, inbox: list[Message]) -> LocalResult:
        assert self.obs is not None, "begin() first"
        self._accept(inbox)
        self.r += 1
        if not self.certify:
            self._closing_data()
        out = self._result(self.residual())
        if self.certify:
            self._est = {j: e for j in self.edges if (e := self._partner_estimate(j)) is not None}
        self._after_tick()
        return out

    def _after_tick(self) -> None:
        """Each method's bookkeeping once the tick's command is known (ADMM: edge resets)."""

    def _result(self, residual: float) -> LocalResult:
        if self.certify:
            u, status, info = self._settled()
        else:
            u, status, info = np.array(self.u, dtype=float), self.inner_status, {}
        if self._reaction_dropped:
            info = {**info, "reaction_dropped": True}
        return LocalResult(
            u, u_ref=self.u_ref, u_nom=self.u_nom, status=status, iterations=self.iters,
            residual=residual, info=info,
        )  # fmt: skip
