"""What one robot may know, what it observes each tick, and the messages it exchanges.

A per-robot solver is built from a :class:`RobotView` only: its own number, its coupling
neighbours (robots it shares a CM or OA row with), their desired-formation offsets and the
common safety parameters. It never sees the whole :class:`~cbfmix.scenario.Scenario`. Each
tick it gets an :class:`Observation` (its own position and the positions its neighbours
published for this tick, so both endpoints of an edge use the same sample) and exchanges
:class:`Message` objects addressed to single neighbours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.core.mixer import sanitize_human
from cbfmix.scenario import Arena, Obstacle, Scenario, Wedge


@dataclass(frozen=True)
class ExtraInfo:
    radius: float
    max_speed: np.ndarray  # (2,)
    reaction_c: float = 0.0  # barriers.extra_reaction_term of the scenario's reaction time


@dataclass(frozen=True)
class RobotView:
    """One robot's share of the scenario (robots 0-based here, 1-based in names)."""

    id: int
    rate_hz: float
    # formation
    formation_neighbours: tuple[int, ...]
    shape: dict[int, np.ndarray]  # desired positions of self and formation neighbours
    formation_gain: float
    # safety (common parameters every robot knows from the scenario file)
    alpha: float
    margin: float
    max_speed: float | None
    cm_radius: float | None
    oa_radius: float | None
    cm_partners: tuple[int, ...]
    oa_partners: tuple[int, ...]
    arena: Arena | None
    wedge: Wedge | None
    obstacles: tuple[Obstacle, ...]
    extras: tuple[ExtraInfo, ...]
    weight: float  # own QP weight (priority for the human robot)
    # human blend, if this robot is the human-driven one
    human_gain: float | None = None
    human_nominal_gain: float = 1.0
    # global constants the composite (consensus) method needs; see docs/distributed.md
    global_rows: int = 0
    options: dict = field(default_factory=dict)
    sampled_data: str = "exact"  # safety.sampled_data (row constants: see row_constant)
    reaction_time: float = 0.0  # safety.reaction_time, for the extra-agent rows [s]

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Coupling neighbours: robots sharing a CM or OA row with this one."""
        return tuple(sorted(set(self.cm_partners) | set(self.oa_partners)))

    @property
    def is_human(self) -> bool:
        return self.human_gain is not None

    def owns(self, j: int) -> bool:
        """The edge with ``j`` is owned by its lower-numbered endpoint."""
        return self.id < j


def robot_view(scenario: Scenario, i: int, **options: object) -> RobotView:
    """Cut robot ``i``'s view out of a scenario (the only place a solver's data comes from)."""
    s = scenario.safety
    fnb = tuple(scenario.neighbours(i))
    cm = fnb if s.cm_radius is not None else ()
    if s.oa_radius is None:
        oa: tuple[int, ...] = ()
    elif s.oa_pairs == "all":
        oa = tuple(j for j in range(scenario.n) if j != i)
    else:
        oa = fnb
    from cbfmix.core.rows import RowBuilder

    h = scenario.human
    reaction = float(s.reaction_time) if scenario.extras else 0.0
    return RobotView(
        id=i,
        rate_hz=scenario.control.rate_hz,
        formation_neighbours=fnb,
        shape={j: np.array(scenario.shape[j], dtype=float) for j in (i, *fnb)},
        formation_gain=scenario.formation_gain,
        alpha=s.alpha,
        margin=s.margin,
        max_speed=s.max_speed,
        cm_radius=s.cm_radius,
        oa_radius=s.oa_radius,
        cm_partners=cm,
        oa_partners=oa,
        arena=s.arena,
        wedge=s.wedge,
        obstacles=s.obstacles,
        extras=tuple(
            ExtraInfo(
                e.radius,
                np.array(e.max_speed, dtype=float),
                bar.extra_reaction_term(s.max_speed or 0.0, e.max_speed, reaction),
            )
            for e in scenario.extras
        ),
        weight=float(scenario.weights()[i]),
        human_gain=None if h is None or h.robot != i else h.gain,
        human_nominal_gain=1.0 if h is None or h.robot != i else h.nominal_gain,
        global_rows=RowBuilder(scenario).m,
        options=dict(options),
        sampled_data=s.sampled_data,
        reaction_time=reaction,
    )


@dataclass
class Observation:
    """Robot i's inputs for one control tick."""

    tick: int
    t: float
    p: np.ndarray  # (2,) own position [m]
    neighbours: dict[int, np.ndarray]  # positions of coupling neighbours for this tick
    u_human: np.ndarray | None = None  # raw human command, if this is the human robot
    extra_p: np.ndarray | None = None  # (E, 2) extra-agent positions


@dataclass
class Message:
    """A solver message: plain data (floats, lists), addressed to one neighbour."""

    kind: str
    tick: int
    round: int
    src: int
    dst: int
    data: dict

    def to_wire(self) -> dict:
        return {
            "k": self.kind,
            "t": self.tick,
            "r": self.round,
            "s": self.src,
            "d": self.dst,
            **self.data,
        }


@dataclass
class LocalResult:
    u: np.ndarray  # (2,) command
    u_ref: np.ndarray
    u_nom: np.ndarray
    status: int
    iterations: int = 0
    residual: float = 0.0
    info: dict = field(default_factory=dict)


# ------------------------------------------------------------------ local rows


@dataclass
class EdgeRow:
    """A CM or OA row of the edge with ``partner`` in >= form:
    g_self.u_self + g_other.u_other + b >= 0."""

    family: int
    partner: int
    g_self: np.ndarray
    g_other: np.ndarray
    h: float
    b: float
    # the most either endpoint alone may use of the row: a larger share is not safe when the
    # partner stands still (row_constant_alone)
    b_alone: float = math.inf
    # g_self and g_other as float pairs (the budget split's plain-float arithmetic)
    gs: tuple[float, float] = field(init=False, repr=False, compare=False)
    go: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.gs = (float(self.g_self[0]), float(self.g_self[1]))
        self.go = (float(self.g_other[0]), float(self.g_other[1]))


@dataclass
class LocalRows:
    edge: list[EdgeRow]
    ind_g: np.ndarray  # (k, 2) individual rows: ind_g . u_i + ind_b >= 0
    ind_b: np.ndarray  # (k,)
    ind_h: np.ndarray
    ind_family: np.ndarray
    # with safety.reaction_time > 0: ind_b with the plain extra-agent rows (no late-command
    # margin), the robot's first fallback when its own rows leave it no command
    # (docs/safety-filter.md, "Late commands and the extra agent"); None otherwise
    ind_b_plain: np.ndarray | None = None

    def edges_with(self, j: int) -> list[EdgeRow]:
        return [r for r in self.edge if r.partner == j]


def row_rate(view: RobotView) -> float:
    """The rows' decay rate a: alpha, capped at the control rate with ``sampled_data: exact``
    (a faster decay is not reachable in one hold)."""
    return min(view.alpha, view.rate_hz) if view.sampled_data == "exact" else view.alpha


def row_constant(view: RobotView, family: int, h, movers: int = 2):
    """The row constant b of a row of ``family`` at barrier value ``h``, robust term excluded.

    The same numbers as :class:`cbfmix.core.rows.RowBuilder`: alpha (h - margin) with
    ``sampled_data: off``; with ``exact``, alpha capped at the control rate and the CM rows
    tightened near their boundary (:func:`barriers.sampled_data_b`). Monotone in ``h``, and a
    function of data both endpoints of an edge hold, so both compute the same bits.
    ``movers=1``: the CM hold term of one robot moving (``2 max_speed²``, a quarter of the
    pair's), for :func:`row_constant_alone`.
    """
    x = h - view.margin
    if view.sampled_data != "exact":
        return view.alpha * x
    b = row_rate(view) * x
    if family == bar.CM and view.max_speed is not None:
        q = bar.cm_hold_bound(view.max_speed) * (1.0 if movers == 2 else 0.25)
        b = bar.sampled_data_b(b, x, view.rate_hz, q)
    return b


def row_constant_alone(view: RobotView, family: int, h) -> float:
    """The largest budget either endpoint of an edge row may take so that the row holds over
    the period when its partner stands still (applies zero) for any part of it.

    With the partner at rest only this robot's hold term counts: ``|u_i|^2 <= 2 max_speed^2``,
    a quarter of the pair's bound (:func:`barriers.cm_hold_bound`), so for CM rows it is
    :func:`barriers.sampled_data_b` with that bound and for OA rows (convex: no hold term) the
    row constant itself. Outside the safe set (``h - margin < 0``) it is what keeps the row
    from getting worse with one robot moving (0, less the hold term for CM): bringing the row
    back in is the two robots' joint obligation, which the split keeps. docs/distributed.md,
    "Command latency", has the argument (CM rows are concave in how much of the period each
    robot moves, so the corners "both move, one moves, none moves" cover every arrival time).
    """
    if h - view.margin >= 0.0:
        return float(row_constant(view, family, h, movers=1))
    if view.sampled_data == "exact" and family == bar.CM and view.max_speed is not None:
        return -0.25 * bar.cm_hold_bound(view.max_speed) / view.rate_hz
    return 0.0


def shortfall_room(view: RobotView, family: int, h: float, b: float, movers: int = 2) -> float:
    """How far a row at barrier value ``h >= 0`` may fall short of its constant ``b`` (in units
    of ``grad h . u``) and still be, at the next sample, at or above its margin if it is now,
    else still in its safe set (h >= 0).

    The zero-order hold's bound ``h(t + dt) >= h + dt grad(h).u - dt^2 q`` (the one behind
    :func:`barriers.sampled_data_b`) gives ``(h - level) / dt - dt q - b`` with ``level`` the
    margin or 0, q the CM hold term of ``movers`` moving robots (0 for OA rows, convex in the
    positions; a CM row without a speed box has no bound and no room). Recomputed from the row
    at every tick, a shortfall within it keeps the row at or above that level tick after tick:
    the relaxation's cap (docs/distributed.md, "Certification without closing rounds")."""
    q = 0.0
    if family == bar.CM:
        if view.max_speed is None:
            return 0.0
        q = bar.cm_hold_bound(view.max_speed) * (1.0 if movers == 2 else 0.25)
    x = h - view.margin if h >= view.margin else h
    return max(0.0, bar.sampled_data_b(math.inf, x, view.rate_hz, q) - b)


def relaxation_bound(view: RobotView, row: EdgeRow, share: float, standstill: bool) -> float:
    """The constant a relaxation may loosen this robot's budget row on ``row`` (h >= 0) to,
    ``g_self . u + bound >= 0``, given its share as split (``share``, the partner's at most
    ``row.b - share``): the row is then at or above its margin at the next sample (in its safe
    set if it is below its margin now) whatever part of the period each endpoint moves for, as
    long as the partner keeps within the same bound of its own share. ``share = inf`` leaves
    only the corner "one moves alone" (the caps' fallback when they conflict).

    The row is concave in how much of the period each robot moves (CM; OA rows are convex
    with no hold term), so three corners decide: neither moves (h itself), both move (each may
    fall short of its share by half the row's room, :func:`shortfall_room`) and, with
    ``standstill``, one moves alone (short of ``b_alone`` by its own room, with one robot's
    hold term)."""
    bound = share + 0.5 * shortfall_room(view, row.family, row.h, row.b)
    if standstill:
        alone = shortfall_room(view, row.family, row.h, row.b_alone, movers=1)
        bound = min(bound, row.b_alone + alone)
    return bound


def local_rows(view: RobotView, obs: Observation) -> LocalRows:
    """Robot i's rows from its own and its neighbours' positions.

    Edge rows are evaluated in the canonical orientation (lower-numbered robot first), so both
    endpoints compute bit-identical values from the same samples.
    """
    i = view.id
    edge: list[EdgeRow] = []
    px, py = float(obs.p[0]), float(obs.p[1])
    for fam, partners, r in (
        (bar.CM, view.cm_partners, view.cm_radius),
        (bar.OA, view.oa_partners, view.oa_radius),
    ):
        for j in partners:
            q = obs.neighbours.get(j)
            if q is None:
                continue
            qx, qy = float(q[0]), float(q[1])  # lower-numbered robot first
            dx, dy = (px - qx, py - qy) if i < j else (qx - px, qy - py)
            h, gx, gy = bar.pair(fam, dx, dy, r)
            g_lo, g_hi = np.array((gx, gy)), np.array((-gx, -gy))
            g_self, g_other = (g_lo, g_hi) if i < j else (g_hi, g_lo)
            b = float(row_constant(view, fam, h))
            edge.append(EdgeRow(fam, j, g_self, g_other, h, b, row_constant_alone(view, fam, h)))
    gs, bs, hs, fs = [], [], [], []
    plain = []  # with a reaction time: the extra-agent rows' plain constants (the last rows)
    p = obs.p[None, :]
    if view.arena is not None:
        A = view.arena
        h, g = bar.arena(p, A.x_min, A.x_max, A.y_min, A.y_max)
        gs.append(g)
        hs.append(h[0])
        bs.append(row_constant(view, bar.ARENA, h[0]))
        fs.append(np.full(4, bar.ARENA))
    if view.wedge is not None:
        h, g = bar.wedge(p, view.wedge.slope, view.wedge.offset)
        gs.append(g)
        hs.append(h[0])
        bs.append(row_constant(view, bar.WEDGE, h[0]))
        fs.append(np.full(2, bar.WEDGE))
    for ob in view.obstacles:
        h, g = bar.disk(p, ob.center, ob.radius)
        gs.append(g)
        hs.append(h)
        bs.append(row_constant(view, bar.OBSTACLE, h))
        fs.append(np.array([bar.OBSTACLE]))
    for k, ex in enumerate(view.extras):
        if obs.extra_p is None:
            raise ValueError("extra-agent positions missing from the observation")
        h, g = bar.disk(p, obs.extra_p[k], ex.radius)
        rob = bar.extra_robust_term(p, obs.extra_p[k], ex.max_speed)
        gs.append(g)
        hs.append(h)
        b_plain = row_constant(view, bar.EXTRA, h) - rob
        if view.reaction_time:
            x, a = h - view.margin, row_rate(view)
            bs.append(
                bar.extra_reaction_b(x, rob, a, view.rate_hz, view.reaction_time, ex.reaction_c)
            )
            plain.append(b_plain)
        else:
            bs.append(b_plain)
        fs.append(np.array([bar.EXTRA]))
    if gs:
        b_all = np.concatenate(bs)
        b_plain_all = None
        if plain:
            b_plain_all = b_all.copy()
            b_plain_all[len(b_all) - len(plain) :] = np.concatenate(plain)
        return LocalRows(
            edge, np.concatenate(gs), b_all, np.concatenate(hs), np.concatenate(fs), b_plain_all
        )
    return LocalRows(edge, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=int))


def reference(view: RobotView, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
    """(u_nom, u_ref) of this robot from local data only."""
    ux = uy = 0.0  # the same sums as numpy's elementwise ones, in plain floats
    sx, sy = float(view.shape[view.id][0]), float(view.shape[view.id][1])
    px, py = float(obs.p[0]), float(obs.p[1])
    for j in view.formation_neighbours:
        q = obs.neighbours.get(j)
        if q is not None:
            sj = view.shape[j]
            ux += (float(q[0]) - px) - (float(sj[0]) - sx)
            uy += (float(q[1]) - py) - (float(sj[1]) - sy)
    u_nom = view.formation_gain * np.array((ux, uy))
    if view.is_human:
        uh, _ = sanitize_human(obs.u_human, view.max_speed)  # clipped to the box; bad: none
        uh = np.zeros(2) if uh is None else uh
        return u_nom, view.human_gain * uh + view.human_nominal_gain * u_nom
    return u_nom, u_nom.copy()
