"""Barrier families: each a small vectorised pure function giving value and gradient.

Every function returns ``h`` (the plain barrier value) and the gradient blocks with respect to
the positions it depends on. The CBF condition for single integrators p' = u is
``grad(h)^T u >= -alpha h``; the row builder (:mod:`cbfmix.core.rows`) turns these into rows
``A u + b >= 0``, by default with the sampled-data constants of :func:`sampled_data_b`, which
hold under the zero-order hold at the control rate. Positions in [m]; h in [m^2] for distance
barriers and [m] for walls.
"""

from __future__ import annotations

import numpy as np

# Family codes, in the order rows are stacked.
CM, OA, ARENA, WEDGE, OBSTACLE, EXTRA = range(6)
FAMILY_NAMES = ("cm", "oa", "arena", "wedge", "obstacle", "extra")
ARENA_WALLS = ("x_max", "x_min", "y_max", "y_min")
WEDGE_SIDES = ("upper", "lower")


def communication(pi: np.ndarray, pj: np.ndarray, radius: float):
    """CM: h = r^2 - |p_i - p_j|^2; returns (h, dh/dp_i, dh/dp_j). Arrays (..., 2)."""
    d = pi - pj
    h = radius * radius - np.einsum("...k,...k->...", d, d)
    return h, -2.0 * d, 2.0 * d


def collision(pi: np.ndarray, pj: np.ndarray, radius: float):
    """OA: h = |p_i - p_j|^2 - r^2; returns (h, dh/dp_i, dh/dp_j)."""
    d = pi - pj
    h = np.einsum("...k,...k->...", d, d) - radius * radius
    return h, 2.0 * d, -2.0 * d


def pair(family: int, dx: float, dy: float, radius: float) -> tuple[float, float, float]:
    """One CM or OA row in plain floats: :func:`communication` / :func:`collision` of a single
    pair with ``d = p_i - p_j = (dx, dy)``; returns (h, dh/dp_i) (dh/dp_j is its negative)."""
    dd = dx * dx + dy * dy
    if family == CM:
        return radius * radius - dd, -2.0 * dx, -2.0 * dy
    return dd - radius * radius, 2.0 * dx, 2.0 * dy


def arena(p: np.ndarray, x_min: float, x_max: float, y_min: float, y_max: float):
    """Walls on the robot centre: h = (x_max - x, x - x_min, y_max - y, y - y_min).

    Returns h (N, 4) and the constant gradients (4, 2).
    """
    h = np.stack([x_max - p[:, 0], p[:, 0] - x_min, y_max - p[:, 1], p[:, 1] - y_min], axis=1)
    g = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
    return h, g


def wedge(p: np.ndarray, slope: float, offset: float):
    """Wedge: h_upper = c - k x - y, h_lower = y - k x + c. Returns h (N, 2), gradients (2, 2)."""
    k, c = slope, offset
    h = np.stack([c - k * p[:, 0] - p[:, 1], p[:, 1] - k * p[:, 0] + c], axis=1)
    g = np.array([[-k, -1.0], [-k, 1.0]])
    return h, g


def disk(p: np.ndarray, center: np.ndarray, radius: float):
    """Static obstacle or extra agent: h = |p - c|^2 - r^2; returns (h (N,), dh/dp (N, 2))."""
    d = p - center
    return np.einsum("...k,...k->...", d, d) - radius * radius, 2.0 * d


def cm_hold_bound(max_speed: float | None) -> float:
    """Bound Q of the CM hold term over the speed box: |u_i - u_j|^2 <= 8 max_speed^2.

    Zero without a speed box: the term cannot be bounded and the CM rows keep the
    continuous-time constant (docs/safety-filter.md, "Sampled-data rows").
    """
    return 0.0 if max_speed is None else 8.0 * float(max_speed) * float(max_speed)


def sampled_data_b(b, x, rate_hz: float, q_bound: float):
    """Row constant of the sampled-data condition, from the continuous one ``b = a x``.

    ``x = h - margin`` and ``a = min(alpha, rate_hz)``; ``q_bound`` bounds the loss of the
    zero-order hold's second-order term over one period, h(t + dt) >= h + dt grad(h).u -
    dt^2 q_bound (0 for barriers convex or linear in the positions, which need no change).
    Returns ``min(b, max(x, 0) / dt - dt q_bound)`` elementwise (scalars or arrays): the same
    as ``b`` wherever ``x >= dt^2 q_bound / (1 - a dt)`` or ``x <= -dt q_bound / a``. Under any
    held command in the box satisfying the row,
    h(t + dt) - margin >= max(min(x, 0), (1 - a dt) x - dt^2 q_bound): never below zero from
    inside, never lower than before from outside (derivation in docs/safety-filter.md). Pure
    floating-point operations in a fixed order: both endpoints of an edge get the same bits
    from the same h.
    """
    if type(b) is float and type(x) is float:  # one row (an agent's): no numpy scalars
        return min(b, max(x, 0.0) * rate_hz - q_bound / rate_hz)
    return np.minimum(b, np.maximum(x, 0.0) * rate_hz - q_bound / rate_hz)


def extra_robust_term(p: np.ndarray, pe: np.ndarray, max_speed: np.ndarray) -> np.ndarray:
    """Worst case of -dh/dp_e^T v_e over |v_x| <= v_x_max, |v_y| <= v_y_max: 2(|dx| vx + |dy| vy).

    This is subtracted from alpha*h. It is NOT the thesis's signed form (which lets a human
    moving towards the lower left hit a robot).
    """
    d = np.abs(p - pe)
    return 2.0 * (d @ np.asarray(max_speed, dtype=float))


def extra_reaction_term(robot_speed: float, max_speed: np.ndarray, reaction: float) -> float:
    """The per-period growth bound ``c`` of an extra-agent row's reaction tightening.

    The tightening ``reaction * rho(d)`` (``rho`` the robust term, :func:`extra_robust_term`)
    changes over one period by at most ``dt * c``, with
    ``c = 2 reaction ((robot_speed + v_x) v_x + (robot_speed + v_y) v_y)``: each component of
    ``d = p - p_e`` moves by at most dt (``robot_speed`` + the agent's bound) under the speed
    box. Zero without a reaction time.
    """
    vx, vy = float(max_speed[0]), float(max_speed[1])
    u = float(robot_speed)
    return 2.0 * reaction * ((u + vx) * vx + (u + vy) * vy)


def extra_reaction_b(x, rob, a: float, rate_hz: float, reaction: float, c: float):
    """Constant of an extra-agent row that holds when the command starts up to ``reaction``
    seconds into its period (the robot stands still until then, as a late command makes it).

    ``x = h - margin``, ``rob`` the robust term, ``a`` the row's rate (alpha, capped at the
    control rate), ``c`` from :func:`extra_reaction_term`. With ``x~ = x - reaction * rob``
    and ``beta = a x~ - rob - c`` the constant is ``beta`` where ``beta >= 0`` and
    ``beta / (1 - reaction * rate_hz)`` where the row makes the robot move away (``beta < 0``):
    moving for only part of the period, it must move faster. Under any command in the box
    satisfying the row, any start delay in ``[0, reaction]`` and any motion of the agent within
    its bound, ``x~`` at the next sample is at least ``(1 - a dt) x~``, and while ``x~ >= 0``
    the row stays at or above its margin at every instant of the period (the derivation is in
    docs/safety-filter.md, "Late commands and the extra agent"). Needs
    ``0 <= reaction < 1 / rate_hz``; ``reaction = 0`` gives ``a x - rob``, the plain row.
    Scalars or arrays.
    """
    beta = a * (x - reaction * rob) - rob - c
    scale = 1.0 / (1.0 - reaction * rate_hz)
    if type(beta) is float:
        return beta if beta >= 0.0 else beta * scale
    return np.where(beta >= 0.0, beta, beta * scale)
