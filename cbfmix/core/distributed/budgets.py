"""Certification: split each edge row's budget between its endpoints so the local QPs add up.

An edge row ``g_i.u_i + g_j.u_j + b >= 0`` holds whenever robot i enforces ``g_i.u_i + c_i >= 0``
and robot j enforces ``g_j.u_j + c_j >= 0`` with ``c_i + c_j <= b``. The edge's owner splits
``b`` around a proposal (w_i, w_j) (ADMM: its last edge projection; dual ascent: the latest
primal iterates): with slack ``sigma = g_i.w_i + g_j.w_j + b`` each side gets its proposal's
share plus half the slack, ``c_i = -g_i.w_i + sigma/2`` and ``c_j = b - c_i``. Near
convergence the proposal is the optimum and the split does not bind. A proposal that violates
a row of its edge is first repaired onto that row (:func:`repair`), so every row of an edge is
split around the same feasible proposal and each endpoint's own interval is never empty.

With a speed box a robot's contribution is bounded, ``|g.u| <= B = max_speed * |g|_1``, so
budgets are clamped to ``c_i <= B_i`` and ``c_j <= B_j`` (beyond that a row is vacuous; the
clamp costs nothing). That makes loss safe: a robot that did not receive its budget for this
tick uses ``b - B_owner``, which is at most any budget the owner can have left it. It never
assumes its neighbour is at rest; it assumes the neighbour may use its whole speed box.
"""

from __future__ import annotations

import math

import numpy as np

from cbfmix.core.barriers import CM, OA

INF = float("inf")
PINNED = 1e9  # a stiffness this large (or inf) means the robot cannot move that way


def contribution_bound(g, max_speed: float | None) -> float:
    """Largest |g . u| over the speed box (inf without one)."""
    if max_speed is None:
        return float("inf")
    return float(max_speed * (abs(g[0]) + abs(g[1])))


def split(
    b: float,
    g_own,
    g_other,
    w_own,
    w_other,
    max_speed: float | None,
    clamp: bool = False,
) -> tuple[float, float]:
    """(c_own, c_other) with c_own + c_other == b, computed by the edge's owner.

    Gradients and proposals are 2-vectors (float pairs or arrays), in plain-float arithmetic
    in a fixed order, so both endpoints get the same bits from the same data.
    ``clamp``: with ``b >= 0`` both budgets in [0, b], so standing still meets them (neither
    robot is asked to make room for the other)."""
    d_own = float(g_own[0]) * float(w_own[0]) + float(g_own[1]) * float(w_own[1])
    d_other = float(g_other[0]) * float(w_other[0]) + float(g_other[1]) * float(w_other[1])
    sigma = d_own + d_other + b
    c_own = -d_own + 0.5 * sigma
    b_own = contribution_bound(g_own, max_speed)
    b_other = contribution_bound(g_other, max_speed)
    lo, hi = b - b_other, b_own
    # lo > hi means b > B_own + B_other: the row holds for every command in the box, and
    # c_own = hi keeps both local rows vacuous. Either way c_own <= B_own, which is what makes
    # missing_budget() safe.
    c_own = min(max(c_own, lo), hi) if lo <= hi else hi
    if clamp and b >= 0.0:
        c_own = min(max(c_own, 0.0), b)
    return float(c_own), float(b - c_own)


def standstill(rows, cs: list[float]) -> list[float]:
    """Budgets cut to what each robot alone may use of its rows (``EdgeRow.b_alone``).

    With every share at most ``b_alone`` a row holds over the period whether each endpoint
    applies its certified command or zero for any part of it (a command that arrives late, an
    agent that stopped): the row is concave in how much of the period each robot moves (CM;
    OA rows are convex and bounded below by their linearisation), so it is enough that it
    holds with both moving (the budgets add up to at most ``b``), with one moving (its budget
    at most ``b_alone``) and with neither (h itself, inside the safe set). Unilateral: a
    smaller share is always sound."""
    return [min(c, r.b_alone) for r, c in zip(rows, cs, strict=True)]


def absorb(rows, cs: list[float], d: list[float], recovering: bool = False) -> list[float]:
    """Budgets ``cs`` less a partner's reported shortfalls ``d`` (one per row): this robot takes
    that much less of each row (always sound: a share only shrinks), except where that would
    take away the room the edge leaves it while its CM row is ``recovering`` (still being
    pulled in from outside its safe set, never yet in it: not a row the verdict counts).

    An edge's CM and OA rows are parallel and opposite (grad h_cm = -grad h_oa), so they leave
    this robot the interval ``-c_cm <= g_cm . u <= c_oa``, empty once c_cm + c_oa < 0. Emptied
    by the absorption, the robot is uncertified and falls short in turn: on the 21-robot
    tree's pull-in a partner that approached too fast (short on OA) emptied the interval of
    the robot pulling it in, whose relaxation then fell short too, and the shortfall went back
    and forth (admm, lossless: 2110 of the 2135 uncertified robot-ticks of the first 6 s had an
    empty interval; the absorption had emptied 94 % of the empty intervals). So
    there the absorption stops where the interval closes: the recovering CM row absorbs last,
    then both rows in proportion to what they absorbed. Absorbing less never breaks the split
    (the shares still add up to at most each row's b) nor the certificate of a partner whose
    command was certified: a shortfall is what a robot that was not certified reports."""
    out = [c - max(0.0, x) for c, x in zip(cs, d, strict=True)]
    if not (recovering and len(rows) == 2 and rows[0].family == CM and rows[1].family == OA):
        return out
    need = -(out[0] + out[1])  # how far the absorption empties the interval
    if need <= 0.0 or cs[0] + cs[1] < 0.0:  # not emptied by it (or empty before)
        return out
    took = [cs[0] - out[0], cs[1] - out[1]]  # what each row absorbed (>= 0)
    back0 = min(took[0], need)  # the recovering CM row gives back first
    need -= back0
    back1 = 0.0
    rest = (took[0] - back0) + took[1]
    if need > 0.0 and rest > 0.0:
        back0 += need * (took[0] - back0) / rest
        back1 = need * took[1] / rest
    return [out[0] + back0, out[1] + back1]


def missing_budget(b: float, g_owner: np.ndarray, max_speed: float | None) -> float | None:
    """Budget for a robot whose owner's split did not arrive: safe against any owner choice.

    None without a speed box: no bound exists, and the caller must stop the robot.
    """
    if max_speed is None:
        return None
    return b - contribution_bound(g_owner, max_speed)


def repair(rows: list[tuple], w_own, w_other, stiff: tuple[list[float], list[float]] | None = None):
    """Move a proposal that violates a row of its edge onto that row.

    ``rows`` are the edge's rows as ``(b, g_own, g_other)`` (CM and OA: parallel, opposite),
    gradients and proposals 2-vectors; a moved proposal comes back as a float pair, one that
    needs no repair as it was given.
    The deficit of the most violated row goes to the endpoint(s) whose proposal takes more
    than half of that row's ``b``, in proportion to the excess, by moving along the row's
    gradient: an endpoint within its half keeps its proposal (halving the deficit would ask a
    neighbour hemmed in by its other rows to make room for a robot that is running away).
    After the repair the violated row holds with equality and the parallel row keeps slack
    ``b_cm + b_oa >= 0``. Both endpoints compute the same repair from the same data.

    ``stiff`` = (own, other), per row: how far each endpoint must move per unit of that row
    (:func:`stiffness`). With it the deficit is shared in proportion to ``1 / stiffness^2``,
    which minimises the summed squared moves: a robot pinned at a vertex of nearly parallel
    rows, where a small budget change moves the vertex far, takes little of it, and a free
    robot takes most. (A pinned robot is also one hemmed in, so this keeps the reason for the
    rule above.) If both are pinned, the rule above decides.
    """
    wo0, wo1 = float(w_own[0]), float(w_own[1])
    wt0, wt1 = float(w_other[0]), float(w_other[1])
    sig = [
        float(go[0]) * wo0 + float(go[1]) * wo1 + (float(gt[0]) * wt0 + float(gt[1]) * wt1) + b
        for b, go, gt in rows
    ]
    k = min(range(len(sig)), key=sig.__getitem__) if sig else 0  # the first smallest
    if not sig or sig[k] >= 0.0:
        return w_own, w_other
    b, go, gt = rows[k]
    go0, go1, gt0, gt1 = float(go[0]), float(go[1]), float(gt[0]), float(gt[1])
    d_own, d_other = go0 * wo0 + go1 * wo1, gt0 * wt0 + gt1 * wt1
    e_own = max(0.0, -d_own - 0.5 * b)
    e_other = max(0.0, -d_other - 0.5 * b)
    tot = e_own + e_other
    deficit = -sig[k]
    share_own = deficit * (e_own / tot) if tot > 0.0 else 0.5 * deficit
    if stiff is not None:
        wo, wt = (1.0 / (x * x) if 0.0 < x < PINNED else 0.0 for x in (stiff[0][k], stiff[1][k]))
        if wo + wt > 0.0:
            share_own = deficit * wo / (wo + wt)
    n_own, n_other = go0 * go0 + go1 * go1, gt0 * gt0 + gt1 * gt1
    if n_own <= 0.0 or n_other <= 0.0:  # a degenerate row: whoever can move takes it all
        share_own = deficit if n_own > 0.0 else 0.0
    if n_own > 0.0:
        s = share_own / n_own
        w_own = (wo0 + s * go0, wo1 + s * go1)
    rest = deficit - share_own
    if n_other > 0.0 and rest:
        s = rest / n_other
        w_other = (wt0 + s * gt0, wt1 + s * gt1)
    return w_own, w_other


def stiffness(d: tuple[float, float], active: list[tuple[float, float]]) -> float:
    """How far a robot must move per unit increase of ``d . u`` while its active rows hold.

    ``min |du| s.t. d . du >= 1, a . du >= 0 for every a in active`` (the rows that bind at the
    robot's iterate, as normals). In 2-D the minimiser is ``d / |d|^2`` or lies on a ray of the
    cone's boundary (perpendicular to one active normal), so the candidates are enumerated.
    Inf when no move increases ``d . u`` (the robot is pinned in that direction).
    """
    dx, dy = d
    dd = dx * dx + dy * dy
    if not dd > 0.0:
        return INF
    if all(ax * dx + ay * dy >= 0.0 for ax, ay in active):
        return 1.0 / math.sqrt(dd)  # moving along d itself keeps every active row
    cands = []
    for ax, ay in active:
        for rx, ry in ((-ay, ax), (ay, -ax)):
            t = dx * rx + dy * ry
            if t > 0.0:
                cands.append((rx / t, ry / t))
    best = INF
    for cx, cy in cands:
        size = math.hypot(cx, cy)
        if size < best and all(
            ax * cx + ay * cy >= -1e-12 * (abs(ax) + abs(ay)) * size for ax, ay in active
        ):
            best = size
    return best
