"""Tan & Dimarogonas consensus on one composite barrier (the thesis's "developed" method, fixed).

Every CBF row of the scenario (CM and OA per pair, 4 walls and 2 wedge sides per robot, each
obstacle and extra agent per robot: M rows in all) is folded into one composite barrier,

    H = sum_k (1/M - phi(hn_k)),   phi(z) = e^{-p z},   hn_k = (h_k - margin) / scale_k,

and the single coupled CBF condition  dH/dt + alpha H >= 0  is split between the robots with an
auxiliary variable y (docs/distributed.md, `consensus`). H >= 0 is an inner approximation of
the safe set:
it means sum_k phi(hn_k) <= 1, so every phi(hn_k) <= 1, every hn_k >= 0 and every h_k >= margin.
It is conservative by up to (log M)/p in hn units.

**Weights 1/M over all rows.** M is ``view.global_rows``, the scenario's total row count. It is
global knowledge: every robot reads it from the same scenario file, like alpha, p and k0 (P16);
a robot that disagrees breaks the exact split. Robot i holds its individual rows fully and half of
each pair row, so its row share m_i sums to M over the team (checked in tests).

**Normalisation** (one p for every family). Distance-squared barriers are divided by their
radius squared (CM r_cm^2, OA r_oa^2, obstacle r_o^2, extra agent r_e^2), so hn ~ 2 (relative
distance margin) near the boundary and hn = 1 at zero separation for CM. Walls (signed distances)
are divided by the arena's half-size, min(width, height)/2, so hn = 1 at the centre of a square
arena; wedge sides are first turned into signed distances (divided by sqrt(1 + k^2)). Without an
arena the wedge uses its offset c (hn = 1 at its axis at x = 0). ``wall_scale`` overrides it.

**Exponent clipping.** For -p hn > ``clip`` (default 20) phi is continued by its tangent line:
phi = e^clip (1 + (-p hn - clip)), dphi/dhn = -p e^clip. This is C^1, convex and still > 1 there,
so H >= 0 still implies every h_k >= margin, nothing overflows for any state (robots 100 m apart)
and no nan_to_num is needed. Inside the safe set (all hn >= 0) it never acts.

**Per-robot terms** (<= form, sum_i (a_i.u_i + b_i) <= 0 is the CBF condition for H), with
psi_k = -dphi/dhn_k = p e^{-p hn_k} (clipped):

    a_i = - sum_{k in K_i} psi_k grad_i hn_k
    b_i = - alpha sum_{k in K_i} share_k (1/M - phi_k) + sum_{extra k of i} psi_k rob_k / scale_k

with share 1/2 for pair rows, 1 for individual rows, and the robust extra-agent term
rob = 2(|dx| v_x + |dy| v_y) (worst case over the agent's speed box, not the thesis's signed
form). Both endpoints evaluate a pair row from the same position sample (``local_rows``).

**Local step.** Robot i solves  min w_i |u - u_ref|^2  s.t.  a_i.u + (Ly)_i + b_i <= 0  and the
speed box |u_x|, |u_y| <= vmax, in closed form: u = clip(u_ref - nu a_i / w_i) with the smallest
nu >= 0 that meets the budget beta_i = -((Ly)_i + b_i) (exact piecewise-linear root; no QP
solver). vmax is ``safety.max_speed``, or ``vcap`` (default 10 m/s, the thesis simulators'
u_max) when the scenario sets none: without any bound a robot whose |a_i| shrinks while it holds
a share is commanded ~share/|a_i| (it diverged in S12-R). With the box, the local step can be
infeasible (budget below min_box a_i.u) where the unboxed one never is (unless a_i = 0): the
guarantee below then needs every *boxed* local step to be feasible.

**Consensus variable.** c_i is the multiplier the robot would need for its budget, continued
where that is not unique: beta(nu) = a_i.clip(u_ref - nu a_i/w_i) is inverted after flooring
its slope at rho = (eps + 1e-9 |a_i|^2)/w_i (flats of the box; a_i ~ 0), and extended by the
unboxed slope |a_i|^2/w_i for slack budgets (c < 0). Without a box this is exactly the thesis's
c_i = ((Ly)_i + a_i.u_ref_i + b_i) w_i / |a_i|^2. If all c_i are equal to c, the commands are
the composite-centralized optimum (:func:`composite_centralized`), and c is its multiplier.
``reserve`` (default 0.01, units of b) reports c as if the budget were smaller by that much, so
at the fixed point every robot keeps that slack (0 gives the exact optimum; see below).

**y-law.** Once per tick, y_i <- y_i - k0 dt / deg_i * phi_w(sum_j sigma_ij (c_i - c_j)) with the
real saturated sign filter phi_w(z) = clip(z/w, -1, 1) (P4 fixed). sigma_ij = min(s_i, s_j), s
the slope of the robot's budget map at c_i, so each term is a budget mismatch: a robot with a
hypersensitive c (|a_i| tiny, or in a flat of its box) no longer makes its neighbours chatter,
and the linearised iteration is well conditioned (``laplacian="plain"``: sigma = 1, the thesis's
(L c)_i). A robot whose step is infeasible reports s = 1e100 (urgent: its neighbours weigh its
deficit at their own slope). Any positive weights and the 1/deg_i normalisation
(``normalise``) keep the fixed point (L_sigma c = 0 iff all c_i are equal, on a connected graph)
and change nothing in the safety argument, which holds for *any* y. ``guard`` (default 1): a
robot takes budget from its peers only up to each peer's allowance (guard x the peer's margin
above its least feasible budget, shared by its deg+1 possible movers), and gives only up to its
own, so in a frozen state no y step makes a feasible robot infeasible. |dy| <= k0 dt per tick
always holds (the missing-message rule relies on it).

**Messages per tick** (two rounds, ``phases = 0``): ``begin`` sends ``y`` {y} to each consensus
peer; ``closing`` sends ``c`` {c, s, m} (m: the allowance). 2 deg_i messages of 1 and 3 floats.
Peers are the coupling neighbours and the formation neighbours (``peers_of``). If that graph is
disconnected each component allocates separately: still safe, not optimal.

**Error region** (P5). |a_i|^2 < eps + (1e-6 g_i)^2, g_i = sum_k psi_k |grad hn_k| (an absolute
floor, or cancellation relative to the robot's own terms), counts as a_i = 0: the robot cannot
move H. If (Ly)_i + b_i + a_i.clip(u_ref_i) <= 0 its share holds with u = clip(u_ref_i): status
OK. Otherwise its share cannot be met: status RELAXED. If its terms cancel (g_i^2 >= eps: some
are large, e.g. a robot pulled equally by two neighbours) it stops, u = 0: its first-order effect
on H is nil and motion can only lower H to second order. If they are all negligible or have no
gradient (underflow far from everything; robots on one spot, S12-R), its motion does not matter
to H and it keeps the capped relaxation below (~u_ref). Its c is then large and positive and its
s urgent, so the consensus moves its share to its peers. Never NaN: no division by |a_i|^2.

**Infeasible boxed step** (status RELAXED): the L1-relaxed step u = clip(u_ref - price a_i/w_i),
i.e. the robot pays at most ``price`` (default 10, ~100x the K5 multipliers) per unit of
violation of its share: robots with a real influence go to the least-violation corner of their
box, robots with a tiny |a_i| do not dash across the arena for a negligible gain.

**Missing messages** (status DEGRADED). y_j not received this tick: the robot uses the lowest
value y_j can have now, y_j(last heard) - k0 dt (ticks since), because every robot's y moves by at
most k0 dt per tick (all robots start at y = 0 on their first tick, never reset y, and share k0 and
the control rate). So its edge term y_i - y_j is an upper bound of the true one, the local
constraints still sum to at least the global one (sum_i (Ly)_i >= 0 instead of = 0), and the
safety argument is kept; the robot is just more conservative. c_j not received: that peer is left
out of this tick's y step (no effect on safety), and its allowance is taken as 0.

**Guarantee.** If every robot's boxed local step is feasible (status OK or DEGRADED), the applied
commands satisfy the CBF condition of H (continuous time, p' = u), hence keep H >= 0 and every
h_k >= margin; for any y. It is lost on ticks with a RELAXED robot, by that robot's deficit, and
by sampled-data effects (alpha dt, p |dhn| per tick). Optimality: with equal c_i the command is
the composite-centralized optimum, never the multi-row centralized QP (H >= 0 is stricter).

**Known limitations** (measured; see tests/core/test_consensus.py). The linearised y-iteration
is fast where every robot's budget map is smooth at the optimum; a robot in a flat of its box at
the optimum (both axes saturated) makes a 2-cycle (error ~1e-3), and a robot with a tiny |a_i|
relaying between others is a weak link (slow). After a step in u_ref (a human leg switch) the
allocation needs 5-15 ticks, during which the command is off the composite optimum (up to 1 m/s
on K5), while staying safe. The composite is conservative: on K5 its optimum is up to 0.19 m/s
(p90 0.07) from the multi-row centralized QP after the start transient.

**Defaults** (measured on config/scenarios/k5_huil.yaml, 50 Hz, alpha = 1, box 2 m/s): p = 15
(p = 10 nearly forbids the K formation, whose 2.83 m edges sit at hn = 0.11 of CM 3 m; p = 20 is
stiffer and relaxes more), k0 = 5, w = 0.5 (linear-band gain k0 dt / w = 0.2; the linearised
iteration's eigenvalues stay <= 4.5 on K5 and <= 16 on dense random teams, so it is stable on
K5; lower k0/w on dense graphs), clip = 20, eps = 1e-10, reserve = 0.01 (without it tiny-|a|
robots sit exactly at zero slack and every state change makes them deviate: p90 gap 1.1 m/s
instead of 0.016), price = 10, guard = 1, vcap = 10 m/s. Unknown options are ignored.
With these: 0 violations, 22 RELAXED robot-ticks, all during the first 2 s (the start is outside
the safe set), composite-optimum gap after 2 s p50 ~0, p90 0.016, max 1.04 m/s (leg switches).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.core.distributed.view import (
    LocalResult,
    Message,
    Observation,
    RobotView,
    local_rows,
    reference,
    robot_view,
)
from cbfmix.core.status import Status

RHO_REL = 1e-9  # slope floor of the budget map, relative to |a|^2/w (flats of the box)
EPS_REL = 1e-6  # error region: |a| below this fraction of sum_k psi_k |grad hn_k| (cancellation)
URGENT_SLOPE = 1e100  # reported by a robot whose step is infeasible (see module docstring)
FEASIBILITY_TOL = 1e-12  # relative: a share missed by rounding only counts as met


# ------------------------------------------------------------------ parameters


@dataclass(frozen=True)
class Params:
    """Method parameters (``control.options`` of the scenario, or keyword options)."""

    p: float = 15.0  # exponent of the composite barrier (applies to normalised barriers)
    k0: float = 5.0  # y rate: |dy| <= k0 dt per tick
    w: float = 0.5  # width of the saturated sign filter (units of b)
    clip: float = 20.0  # exponent argument beyond which phi is continued linearly
    eps: float = 1e-10  # error-region floor on |a|^2
    reserve: float = 0.01  # slack each robot keeps at the consensus fixed point (units of b)
    price: float = 10.0  # largest multiplier paid when the local step is infeasible
    guard: float = 1.0  # fraction of a robot's margin its peers (and itself) may take per tick
    vcap: float = 10.0  # speed box used when the scenario sets no max_speed [m/s]
    wall_scale: float | None = None  # override the wall normalisation length [m]
    laplacian: str = "min"  # "min": sigma_ij = min(s_i, s_j); "plain": the thesis's L c
    normalise: bool = True  # divide the y step by deg_i

    @staticmethod
    def from_options(options: dict) -> Params:
        kw: dict = {}
        floats = ("p", "k0", "w", "clip", "eps", "reserve", "price", "guard", "vcap", "wall_scale")
        for name in floats:
            if options.get(name) is not None:
                kw[name] = float(options[name])
        if options.get("laplacian") is not None:
            kw["laplacian"] = str(options["laplacian"])
        if options.get("normalise") is not None:
            kw["normalise"] = bool(options["normalise"])
        prm = Params(**kw)
        ok = (
            prm.p > 0 and prm.k0 >= 0 and prm.w > 0 and prm.clip >= 0 and prm.eps > 0
            and prm.reserve >= 0 and prm.price >= 0 and 0 <= prm.guard <= 1 and prm.vcap > 0
            and (prm.wall_scale is None or prm.wall_scale > 0) and prm.laplacian in ("min", "plain")
        )  # fmt: skip
        if not ok:
            raise ValueError(f"consensus: invalid parameters {prm}")
        return prm


def speed_bound(max_speed: float | None, prm: Params) -> float:
    """The box of the local step: the scenario's max_speed, else ``vcap``."""
    return float(max_speed) if max_speed is not None else prm.vcap


def sat(z, w: float):
    """The saturated sign filter phi(z) = clip(z / w, -1, 1): linear for |z| <= w, +-1 outside."""
    return np.clip(np.asarray(z, dtype=float) / w, -1.0, 1.0)


def exp_terms(hn, p: float, clip: float) -> tuple[np.ndarray, np.ndarray]:
    """(phi, psi) of normalised barriers: phi = e^{-p hn}, psi = -dphi/dhn = p e^{-p hn}.

    For -p hn > clip the exponential is continued by its tangent line (C^1, convex, > 1 there).
    """
    z = -p * np.asarray(hn, dtype=float)
    zc = np.minimum(z, clip)
    ez = np.exp(zc)
    return np.where(z > clip, ez * (1.0 + (z - zc)), ez), p * ez


def wall_length(view: RobotView, prm: Params) -> float:
    """Normalisation length of walls [m] (see the module docstring)."""
    if prm.wall_scale is not None:
        return prm.wall_scale
    if view.arena is not None:
        A = view.arena
        return 0.5 * min(A.x_max - A.x_min, A.y_max - A.y_min)
    if view.wedge is not None:
        return float(view.wedge.offset)
    return 1.0


# ------------------------------------------------------------------ per-robot composite terms


@dataclass
class Terms:
    """Robot i's share of the composite CBF condition, <= form: a.u_i + b (summed over robots)."""

    a: np.ndarray  # (2,)
    b: float
    share: float  # rows it holds (pair rows count 1/2); sums to M over the team
    h_part: float  # its share of H = sum_k (1/M - phi_k)
    g_abs: float  # sum_k psi_k |grad hn_k| (the size of a before cancellation)
    min_hn: float
    missing_edges: int = 0  # pair rows whose partner position was not in the observation


def composite_terms(view: RobotView, obs: Observation, prm: Params) -> Terms:
    """a_i, b_i from this robot's own rows (the code every robot and the reference run)."""
    M = view.global_rows
    rows = local_rows(view, obs)
    hs: list[float] = []
    gs: list[np.ndarray] = []
    sc: list[float] = []
    share: list[float] = []
    rob: list[float] = []
    for r in rows.edge:
        radius = view.cm_radius if r.family == bar.CM else view.oa_radius
        hs.append(r.h)
        gs.append(r.g_self)
        sc.append(radius * radius)
        share.append(0.5)
        rob.append(0.0)
    L = wall_length(view, prm)
    wedge_scale = L if view.arena is None and prm.wall_scale is None else None
    k_ob = k_ex = 0
    for g, h, f in zip(rows.ind_g, rows.ind_h, rows.ind_family, strict=True):
        f = int(f)
        rb = 0.0
        if f == bar.ARENA:
            s = L
        elif f == bar.WEDGE:
            s = wedge_scale if wedge_scale is not None else L * math.hypot(view.wedge.slope, 1.0)
        elif f == bar.OBSTACLE:
            s = view.obstacles[k_ob].radius ** 2
            k_ob += 1
        elif f == bar.EXTRA:
            ex = view.extras[k_ex]
            s = ex.radius**2
            rb = float(bar.extra_robust_term(obs.p, obs.extra_p[k_ex], ex.max_speed))
            k_ex += 1
        else:  # pragma: no cover - the families are fixed
            raise ValueError(f"unknown barrier family {f}")
        hs.append(float(h))
        gs.append(g)
        sc.append(s)
        share.append(1.0)
        rob.append(rb)
    missing = len(view.cm_partners) + len(view.oa_partners) - len(rows.edge)
    if not hs:
        return Terms(np.zeros(2), 0.0, 0.0, 0.0, 0.0, math.inf, missing)
    s_arr = np.asarray(sc)
    hn = (np.asarray(hs) - view.margin) / s_arr
    phi, psi = exp_terms(hn, prm.p, prm.clip)
    Gn = np.asarray(gs, dtype=float).reshape(-1, 2) / s_arr[:, None]
    sh = np.asarray(share)
    h_part = float((sh * ((1.0 / M if M else 0.0) - phi)).sum())
    a = -(psi[:, None] * Gn).sum(axis=0)
    b = -view.alpha * h_part + float((psi * np.asarray(rob) / s_arr).sum())
    g_abs = float((psi * np.linalg.norm(Gn, axis=1)).sum())
    return Terms(a, b, float(sh.sum()), h_part, g_abs, float(hn.min()), missing)


# ------------------------------------------------------------------ the 2-variable local step


def _u_of(nu: float, a: np.ndarray, ur: np.ndarray, wt: float, vmax: float) -> np.ndarray:
    """clip(ur - nu a / wt) to the box; nu = inf gives the least-violation corner."""
    if math.isinf(nu):
        u = np.clip(ur, -vmax, vmax)
        u[a > 0] = -vmax
        u[a < 0] = vmax
        return u
    # a knot far out (tiny |a_k|, up to 1e308) overflows nu a_k to +-inf in the other
    # component: that component saturates, which the clip gives exactly (no nan: a_k = 0
    # times a finite nu is 0)
    with np.errstate(over="ignore"):
        return np.clip(ur - (nu / wt) * a, -vmax, vmax)


def _knots(a: np.ndarray, ur: np.ndarray, wt: float, vmax: float) -> np.ndarray:
    """0 and the positive multipliers where a component of clip(ur - nu a / wt) saturates."""
    ts = [0.0]
    for k in range(2):
        if a[k] != 0.0:
            for bound in (-vmax, vmax):
                with np.errstate(over="ignore"):
                    t = (ur[k] - bound) * wt / a[k]
                if 0.0 < t < math.inf:  # a knot beyond float range is never reached
                    ts.append(float(t))
    return np.unique(np.asarray(ts))


@dataclass
class Step:
    u: np.ndarray  # (2,) the command
    nu: float  # local multiplier (inf: infeasible)
    c: float  # consensus variable
    s: float  # slope of the (regularised) budget map at c: budget per unit c
    feasible: bool  # the share a.u <= budget is met inside the box
    region: bool  # error region: a treated as 0
    margin: float  # budget above the least one the robot can meet (< 0: infeasible)


def local_step(
    a: np.ndarray,
    ur: np.ndarray,
    wt: float,
    budget: float,
    vmax: float,
    *,
    eps: float = Params.eps,
    g_abs: float = 0.0,
    reserve: float = 0.0,
    price: float = Params.price,
) -> Step:
    """min wt |u - ur|^2 s.t. a.u <= budget and |u_x|, |u_y| <= vmax, in closed form, with the
    consensus variable c, its slope s and the margin (see the module docstring)."""
    a = np.asarray(a, dtype=float)
    ur = np.asarray(ur, dtype=float)
    e = float(a @ a)
    rho = (eps + RHO_REL * e) / wt
    region = e < eps + (EPS_REL * g_abs) ** 2
    if region:
        # a ~ 0 (possibly subnormal, where the knots below would overflow to inf and nan):
        # the budget map is flat; c follows from the regularising slope alone
        u0 = np.clip(ur, -vmax, vmax)
        beta0 = float(a @ u0)
        c = -((budget - reserve) - beta0) / rho
        margin = budget - beta0
        if beta0 <= budget + FEASIBILITY_TOL * (1.0 + abs(budget) + abs(beta0)):
            return Step(u0, 0.0, c, rho, True, True, margin)
        u = np.zeros(2) if g_abs * g_abs >= eps else _u_of(price, a, ur, wt, vmax)
        return Step(u, math.inf, c, URGENT_SLOPE, False, True, margin)
    knots = _knots(a, ur, wt, vmax)
    beta = np.array([float(a @ _u_of(t, a, ur, wt, vmax)) for t in knots])
    # --- c: invert the regularised budget map (strictly decreasing, slopes >= rho)
    dk = np.diff(knots)
    slopes = np.maximum(-np.diff(beta) / dk, rho)
    bt = np.concatenate([[beta[0]], beta[0] - np.cumsum(slopes * dk)])
    cb = budget - reserve
    if cb >= bt[0]:  # slack: the unboxed slope
        s = max(e / wt, rho)
        c = -(cb - bt[0]) / s
    else:
        idx = int(np.searchsorted(-bt, -cb))  # first knot with bt <= cb
        if idx < len(knots):
            s = float(slopes[idx - 1])
            c = float(knots[idx - 1] + (bt[idx - 1] - cb) / s)
        else:  # below the least budget the box allows
            s = rho
            c = float(knots[-1] + (bt[-1] - cb) / rho)
    margin = budget - (beta[0] if region else beta[-1])
    tol = FEASIBILITY_TOL * (1.0 + abs(budget) + abs(beta[0]))
    # --- the command
    if beta[0] <= budget + tol:
        return Step(_u_of(0.0, a, ur, wt, vmax), 0.0, c, s, True, region, margin)
    if region:
        # a ~ 0 and the share is not met. Terms that cancel: stop (second order can only hurt).
        # All terms negligible (nothing near): its motion does not matter, keep the relaxation.
        u = np.zeros(2) if g_abs * g_abs >= eps else _u_of(price, a, ur, wt, vmax)
        return Step(u, math.inf, c, URGENT_SLOPE, False, True, margin)
    idx = int(np.searchsorted(-beta, -budget))  # first knot with beta <= budget
    if idx < len(knots):
        slope = (beta[idx - 1] - beta[idx]) / (knots[idx] - knots[idx - 1])
        nu = float(knots[idx - 1] + (beta[idx - 1] - budget) / slope)
        return Step(_u_of(nu, a, ur, wt, vmax), nu, c, s, True, False, margin)
    if margin >= -tol:  # met at the corner, up to rounding
        return Step(_u_of(math.inf, a, ur, wt, vmax), float(knots[-1]), c, s, True, False, margin)
    # infeasible in the box: L1-relaxed step, at most `price` per unit of violation
    return Step(_u_of(price, a, ur, wt, vmax), math.inf, c, URGENT_SLOPE, False, False, margin)


# ------------------------------------------------------------------ composite-centralized reference


@dataclass
class CompositeSolution:
    u: np.ndarray  # (N, 2) composite-centralized command
    mu: float  # the common multiplier (inf: infeasible in the box)
    feasible: bool
    a: np.ndarray  # (N, 2)
    b: np.ndarray  # (N,)
    H: float  # composite barrier value sum_k (1/M - phi_k)
    share: np.ndarray  # (N,) rows held per robot (sums to M)
    u_ref: np.ndarray  # (N, 2) the references used
    vmax: float  # the box used
    # with y: each robot's local step at that y (the consensus command, without messages)
    Ly: np.ndarray | None = None
    c: np.ndarray | None = None
    u_local: np.ndarray | None = None
    local_feasible: np.ndarray | None = None


def peers_of(view: RobotView) -> tuple[int, ...]:
    """The consensus graph: coupling neighbours and formation neighbours (symmetric)."""
    return tuple(sorted((set(view.neighbours) | set(view.formation_neighbours)) - {view.id}))


def team_observations(scenario, pos, extra_p, u_human=None, tick: int = 0) -> list[Observation]:
    """Per-robot observations as :class:`cbfmix.team.DistributedController` cuts them."""
    pos = np.asarray(pos, dtype=float)
    out = []
    for i in range(scenario.n):
        v = robot_view(scenario, i)
        uh = None
        if v.is_human:
            uh = np.zeros(2) if u_human is None else np.asarray(u_human, dtype=float).copy()
        out.append(
            Observation(
                tick=tick,
                t=0.0,
                p=pos[i].copy(),
                neighbours={j: pos[j].copy() for j in v.neighbours + v.formation_neighbours},
                u_human=uh,
                extra_p=None if extra_p is None else np.asarray(extra_p, dtype=float),
            )
        )
    return out


def composite_centralized(
    scenario,
    pos: np.ndarray,
    extra_p: np.ndarray | None,
    u_ref: np.ndarray | None,
    y: np.ndarray | None = None,
    *,
    u_human: np.ndarray | None = None,
    **options: object,
) -> CompositeSolution:
    """The composite single-constraint QP solved centrally: the consensus method's reference.

        min sum_i w_i |u_i - u_ref_i|^2  s.t.  sum_i (a_i.u_i + b_i) <= 0,  |u_x|, |u_y| <= vmax

    with a_i, b_i from :func:`composite_terms` (the per-robot code the solvers run) and vmax as in
    :func:`speed_bound`. The solution is u_i = clip(u_ref_i - mu a_i / w_i) with the smallest
    mu >= 0 that meets the constraint (exact piecewise-linear root). When the box does not bind
    this is u_i = u_ref_i - mu a_i / w_i with mu = max(0, sum_i (a_i.u_ref_i + b_i) /
    sum_i |a_i|^2 / w_i) (w_i = 1 except the human robot's priority). If even the box corners
    cannot meet it, ``feasible`` is False and u is the least-violation corner (mu = inf).
    ``u_ref=None`` uses the robots' own references (formation + human blend with ``u_human``).
    With ``y`` (N,) it also returns every robot's local step at that y (Ly, c, u_local), the
    consensus's command without messages. Options as for :class:`ConsensusSolver`.
    """
    prm = Params.from_options(options)
    n = scenario.n
    views = [robot_view(scenario, i) for i in range(n)]
    obs = team_observations(scenario, pos, extra_p, u_human)
    terms = [composite_terms(v, o, prm) for v, o in zip(views, obs, strict=True)]
    if u_ref is None:
        u_ref = np.array([reference(v, o)[1] for v, o in zip(views, obs, strict=True)])
    u_ref = np.asarray(u_ref, dtype=float).reshape(n, 2)
    w = np.array([v.weight for v in views])
    a = np.array([t.a for t in terms]).reshape(n, 2)
    b = np.array([t.b for t in terms])
    vmax = speed_bound(scenario.safety.max_speed, prm)
    B = float(b.sum())
    knots = np.unique(np.concatenate([_knots(a[i], u_ref[i], w[i], vmax) for i in range(n)]))

    def total(mu: float) -> float:
        return sum(float(a[i] @ _u_of(mu, a[i], u_ref[i], w[i], vmax)) for i in range(n)) + B

    vals = np.array([total(t) for t in knots])
    mu, feasible = 0.0, True
    if vals[0] > 0.0:
        idx = int(np.searchsorted(-vals, 0.0))  # first knot where the constraint holds
        if idx < len(knots):
            slope = (vals[idx - 1] - vals[idx]) / (knots[idx] - knots[idx - 1])
            mu = float(knots[idx - 1] + vals[idx - 1] / slope)
        else:
            mu, feasible = math.inf, False
    u = np.array([_u_of(mu, a[i], u_ref[i], w[i], vmax) for i in range(n)])
    sol = CompositeSolution(
        u, mu, feasible, a, b, float(sum(t.h_part for t in terms)),
        np.array([t.share for t in terms]), u_ref, vmax,
    )  # fmt: skip
    if y is not None:
        y = np.asarray(y, dtype=float)
        Ly = np.array([sum(y[i] - y[j] for j in peers_of(views[i])) for i in range(n)])
        steps = [
            local_step(a[i], u_ref[i], w[i], -(b[i] + Ly[i]), vmax, eps=prm.eps,
                       g_abs=terms[i].g_abs, reserve=prm.reserve, price=prm.price)
            for i in range(n)
        ]  # fmt: skip
        sol.Ly = Ly
        sol.c = np.array([s.c for s in steps])
        sol.u_local = np.array([s.u for s in steps])
        sol.local_feasible = np.array([s.feasible for s in steps])
    return sol


# ------------------------------------------------------------------ the per-robot solver


PIPE_KIND = "pc"  # the pipelined schedule's one message kind (y, c, s, m)


class ConsensusSolver:
    """One robot's consensus solver: begin -> y messages, closing -> c messages, finish -> u.

    Built from its :class:`RobotView` only; its state across ticks is its own y and the last y
    heard from each peer (for the missing-message rule). See the module docstring.
    """

    phases = 0

    def __init__(self, view: RobotView, **options: object):
        self.view = view
        self.prm = Params.from_options({**view.options, **options})
        self.peers = peers_of(view)
        self.deg = max(len(self.peers), 1)
        self.dt = 1.0 / float(view.rate_hz)
        self.vmax = speed_bound(view.max_speed, self.prm)
        self.y = 0.0
        self._known: dict[int, tuple[float, int]] = {}  # peer -> (last y heard, its tick)
        self._tick: int | None = None
        self._terms: Terms | None = None
        self._ref: tuple[np.ndarray, np.ndarray] | None = None
        self._step: Step | None = None
        self._Ly = 0.0
        self._missing_y: list[int] = []
        self._res = 0.0

    # ---------------------------------------------------------------- protocol

    def begin(self, obs: Observation) -> list[Message]:
        if self._tick is None:  # the common start: every robot's y is 0 on its first tick
            self._known = {j: (0.0, obs.tick) for j in self.peers}
        self._tick = obs.tick
        self._terms = composite_terms(self.view, obs, self.prm)
        self._ref = reference(self.view, obs)
        self._step = None
        i = self.view.id
        return [Message("y", obs.tick, 0, i, j, {"y": float(self.y)}) for j in self.peers]

    def round(self, inbox: list[Message]) -> list[Message]:
        return []

    def expected_senders(self) -> set[int]:
        """Every peer sends y (after begin) and c (after closing)."""
        return set(self.peers)

    def residual(self) -> float:
        return self._res

    def closing(self, inbox: list[Message]) -> list[Message]:
        assert self._terms is not None and self._ref is not None, "begin() first"
        k = self._tick
        heard = {j: (v[0], k) for j, v in self._received(inbox, "y", ("y",)).items()}
        if not self._local_step(heard):
            return []
        data = {"c": self._step.c, "s": self._step.s, "m": self._allowance()}
        return [Message("c", k, 1, self.view.id, j, dict(data)) for j in self.peers]

    def _local_step(self, heard: dict[int, tuple[float, int]]) -> bool:
        """The local step with ``heard`` = {peer: (y_j, the tick that value is y_j of)}; a peer
        whose value is not of this tick counts at the lowest value it can have now."""
        k = self._tick
        Ly = 0.0
        self._missing_y = []
        for j in self.peers:
            if j in heard and heard[j][1] >= self._known[j][1]:
                self._known[j] = heard[j]
            y_last, k_last = self._known[j]
            # the lowest y_j can be now: |dy| <= k0 dt per tick (y_last itself when current)
            yj = y_last - self.prm.k0 * self.dt * max(k - k_last, 0)
            if not (j in heard and heard[j][1] >= k):
                self._missing_y.append(j)
            Ly += self.y - yj
        self._Ly = Ly
        t, (_, u_ref) = self._terms, self._ref
        if not (np.isfinite(t.a).all() and math.isfinite(t.b) and np.isfinite(u_ref).all()):
            self._step = Step(np.zeros(2), math.inf, math.nan, 0.0, False, False, -math.inf)
            return False
        self._step = local_step(
            t.a, u_ref, self.view.weight, -(t.b + Ly), self.vmax, eps=self.prm.eps,
            g_abs=t.g_abs, reserve=self.prm.reserve, price=self.prm.price,
        )  # fmt: skip
        return True

    def finish(self, inbox: list[Message]) -> LocalResult:
        assert self._step is not None, "closing() first"
        return self._finish(self._received(inbox, "c", ("c", "s", "m")))

    def step(self, obs: Observation, inbox: list[Message]) -> tuple[LocalResult, list[Message]]:
        """The pipelined schedule (:mod:`.pipelined`): one call and one message per peer per
        tick. The message a peer sent at tick k - 1 carries its y *after* its y step, which is
        exactly the y_j it uses at tick k, so the local constraints sum to the global one as in
        lockstep; its c (of tick k - 1) drives this robot's y step, one tick late. A value
        missing or late is taken at the lowest it can be now (the module's missing rule)."""
        self.begin(obs)
        k = obs.tick
        heard_y: dict[int, tuple[float, int]] = {}
        heard_c: dict[int, tuple] = {}
        for j, (t, vals) in self._newest(inbox, k).items():
            heard_y[j] = (vals[0], t + 1)
            if t == k - 1:
                heard_c[j] = vals[1:]
        if self._local_step(heard_y):
            res = self._finish(heard_c)
        else:
            res = self._finish({})
        data = {"y": float(self.y), "c": self._step.c, "s": self._step.s, "m": self._allowance()}
        if not all(math.isfinite(v) for v in data.values()):
            data = {"y": float(self.y)}
        i = self.view.id
        return res, [Message(PIPE_KIND, k, 0, i, j, dict(data)) for j in self.peers]

    def _newest(self, inbox: list[Message], k: int) -> dict[int, tuple[int, tuple]]:
        """Pipelined: each peer's newest message of an earlier tick as {src: (tick, (y, c, s,
        m))}; c, s, m are None when absent or not finite."""
        got: dict[int, tuple[int, tuple]] = {}
        for m in inbox:
            if m.kind != PIPE_KIND or m.dst != self.view.id or m.src not in self.peers:
                continue
            if not (isinstance(m.tick, int) and 0 <= m.tick < k):
                continue
            vals = [m.data.get(key) for key in ("y", "c", "s", "m")]
            ok = [
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in vals
            ]
            if not ok[0] or (m.src in got and got[m.src][0] >= m.tick):
                continue
            rest = tuple(float(v) for v in vals[1:]) if all(ok[1:]) else None
            got[m.src] = (m.tick, (float(vals[0]), *(rest if rest else (None,) * 3)))
        return {j: v for j, v in got.items()}

    def _finish(self, heard: dict[int, tuple]) -> LocalResult:
        st, t = self._step, self._terms
        u_nom, u_ref = self._ref
        y_used = self.y
        heard = {j: v for j, v in heard.items() if v and v[0] is not None}
        Lc = 0.0
        if math.isfinite(st.c):
            Lc = self.weighted_lc(
                st.c, st.s, {j: v[:2] for j, v in heard.items()}, self.prm.laplacian
            )
            gain = self.prm.k0 * self.dt / (self.deg if self.prm.normalise else 1)
            take = gain * float(sat(Lc, self.prm.w))  # > 0: y_i decreases, i takes from its peers
            if self.prm.guard > 0.0:
                if take > 0.0:  # each peer loses `take`: at most its allowance (0 if unheard)
                    take = min([take] + [heard[j][2] if j in heard else 0.0 for j in self.peers])
                elif take < 0.0:  # this robot loses deg * |take|: at most its own allowance
                    take = max(take, -self._allowance() / self.deg)
            self.y -= take
        self._res = abs(Lc)
        if not math.isfinite(st.c):
            status = Status.STOPPED
        elif not st.feasible:
            status = Status.RELAXED
        elif self._missing_y or t.missing_edges:
            status = Status.DEGRADED
        else:
            status = Status.OK
        info = {
            "y": y_used, "Ly": self._Ly, "b": t.b, "a": t.a.copy(), "c": st.c, "s": st.s,
            "nu": st.nu, "Lc": Lc, "margin": st.margin, "error_region": st.region,
            "h_part": t.h_part, "missing_y": list(self._missing_y),
            "missing_c": [j for j in self.peers if j not in heard],
        }  # fmt: skip
        return LocalResult(
            st.u.copy(), u_ref=u_ref, u_nom=u_nom, status=int(status), iterations=1,
            residual=self._res, info=info,
        )  # fmt: skip

    @property
    def Ly(self) -> float:
        """The (L y)_i this robot used in its last step (conservative values for missing y_j)."""
        return self._Ly

    # ---------------------------------------------------------------- helpers

    def _received(self, inbox: list[Message], kind: str, keys: tuple[str, ...]) -> dict[int, tuple]:
        """This tick's ``kind`` messages from peers as {src: values}; stale, malformed: dropped."""
        got: dict[int, tuple] = {}
        for m in inbox:
            if (
                m.kind != kind
                or m.tick != self._tick
                or m.dst != self.view.id
                or m.src not in self.peers
            ):
                continue
            vals = [m.data.get(key) for key in keys]
            if all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in vals
            ):
                got[m.src] = tuple(float(v) for v in vals)
        return got

    def _allowance(self) -> float:
        """Budget each possible mover (this robot or a peer) may take from it this tick."""
        st = self._step
        if st is None or not math.isfinite(st.c):
            return 0.0
        share = max(st.margin, 0.0) * self.prm.guard / (len(self.peers) + 1)
        return float(min(share, self.prm.k0 * self.dt))

    @staticmethod
    def weighted_lc(
        c: float, s: float, heard: dict[int, tuple[float, float]], mode: str = "min"
    ) -> float:
        """sum_j sigma_ij (c_i - c_j) over the peers heard this tick (``mode``: see Params)."""
        if mode == "plain":
            return float(sum(c - cj for cj, _ in heard.values()))
        return float(sum(min(s, sj) * (c - cj) for cj, sj in heard.values()))
