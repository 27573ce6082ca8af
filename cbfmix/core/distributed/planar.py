"""Exact projection onto a robot's feasible command set, in plain floats.

A robot's local QP has two variables: ``min w |u - q|^2`` s.t. ``g_r . u + b_r >= 0`` and the
speed box ``|u_x|, |u_y| <= vmax``. The feasible set is a convex polygon; :func:`clip`
builds it by cutting the box with each row (Sutherland-Hodgman, O(rows x vertices)), and
:func:`project` returns ``q`` when it is inside, else the closest point of the polygon's
boundary. That is the QP's unique minimiser, exact up to round-off, with no iteration and no
per-call allocation: on the pipelined ADMM agent of ``k5_huil`` it replaced PIQP solves that
stalled at degenerate vertices (three or more rows through the optimum, which certification
produces at convergence) and the relaxed re-solves and enumerations that followed them.

An empty polygon (within round-off) returns None: the caller's PIQP path then decides, with
its tolerance and its relaxation. A polygon thinner than round-off may come out empty here
and feasible there; that only costs the slower path.
"""

from __future__ import annotations

import math

Row = tuple[float, float, float]  # (g_x, g_y, b): g . u + b >= 0
EXACT_TOL = 1e-9  # a row holds within this (plus 1e-12 relative to |b| + |g| |u|)


def clip(rows: list[Row], vmax: float) -> list[tuple[float, float]]:
    """The polygon {|u_x|, |u_y| <= vmax, every row} as its vertices (counter-clockwise);
    empty when the set is empty."""
    v = float(vmax)
    poly = [(-v, -v), (v, -v), (v, v), (-v, v)]
    for gx, gy, b in rows:
        if not poly:
            return poly
        out = []
        px, py = poly[-1]
        fp = gx * px + gy * py + b
        for cx, cy in poly:
            fc = gx * cx + gy * cy + b
            if fc >= 0.0:
                if fp < 0.0:
                    t = fp / (fp - fc)
                    out.append((px + t * (cx - px), py + t * (cy - py)))
                out.append((cx, cy))
            elif fp >= 0.0:
                t = fp / (fp - fc)
                out.append((px + t * (cx - px), py + t * (cy - py)))
            px, py, fp = cx, cy, fc
        poly = out
    return poly


def project(qx: float, qy: float, rows: list[Row], vmax: float) -> tuple[float, float] | None:
    """argmin |u - q|^2 over the polygon of ``rows`` and the speed box; None when it is empty
    or an input is not finite.

    Every row is widened by ``EXACT_TOL + 1e-12 (|b| + |g| |u|max)`` first: rows that meet in
    one vertex (certified budgets at convergence) would otherwise leave an empty polygon by
    round-off. The answer satisfies every row to within that widening."""
    if not (math.isfinite(qx) and math.isfinite(qy) and math.isfinite(vmax) and vmax >= 0.0):
        return None
    reach = math.sqrt(2.0) * vmax
    wide = []
    for gx, gy, b in rows:
        if not (math.isfinite(gx) and math.isfinite(gy) and math.isfinite(b)):
            return None
        wide.append((gx, gy, b + EXACT_TOL + 1e-12 * (abs(b) + math.hypot(gx, gy) * reach)))
    rows = wide
    poly = clip(rows, vmax)
    if not poly:
        return None
    if abs(qx) <= vmax and abs(qy) <= vmax and all(gx * qx + gy * qy + b >= 0.0
                                                    for gx, gy, b in rows):  # fmt: skip
        return qx, qy
    best, best_d = poly[0], math.inf
    ax, ay = poly[-1]
    for bx, by in poly:
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        t = 0.0 if ee == 0.0 else min(1.0, max(0.0, ((qx - ax) * ex + (qy - ay) * ey) / ee))
        x, y = ax + t * ex, ay + t * ey
        d = (x - qx) ** 2 + (y - qy) ** 2
        if d < best_d:
            best, best_d = (x, y), d
        ax, ay = bx, by
    return best
