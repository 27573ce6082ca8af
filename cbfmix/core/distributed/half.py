"""Half-responsibility split (Wang, Ames, Egerstedt 2017): no iterations, positions only.

Each endpoint of a pairwise row enforces half of its margin, ``g_self.u_self + b/2 >= 0``;
the two halves add up to the full row, so the team is safe whenever every robot complies and
every local QP is feasible. Suboptimal (a robot cannot ask its neighbour to make room), and it
needs no messages beyond the positions in the observation.
"""

from __future__ import annotations

import math

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.core.distributed.localqp import LocalQP
from cbfmix.core.distributed.view import (
    LocalResult,
    Message,
    Observation,
    RobotView,
    local_rows,
    reference,
    row_constant,
)
from cbfmix.core.status import Status


class HalfSolver:
    phases = 0

    def __init__(self, view: RobotView, **_: object):
        self.view = view
        self.qp = LocalQP(view.max_speed)
        self.obs: Observation | None = None

    def begin(self, obs: Observation) -> list[Message]:
        self.obs = obs
        return []

    def round(self, inbox: list[Message]) -> list[Message]:
        return []

    def residual(self) -> float:
        return 0.0

    def expected_senders(self) -> set[int]:
        return set()

    def closing(self, inbox: list[Message]) -> list[Message]:
        return []

    def finish(self, inbox: list[Message]) -> LocalResult:
        assert self.obs is not None, "begin() first"
        obs, view = self.obs, self.view
        u_nom, u_ref = reference(view, obs)
        rows = local_rows(view, obs)
        G = (
            np.vstack([rows.ind_g] + [r.g_self[None] for r in rows.edge])
            if rows.edge
            else rows.ind_g
        )
        b = np.concatenate([rows.ind_b, [0.5 * r.b for r in rows.edge]])
        fam = np.concatenate([rows.ind_family, [r.family for r in rows.edge]]).astype(int)
        sol = self.qp.solve(u_ref, G, b, fam, view.weight)
        return LocalResult(sol.u, u_ref=u_ref, u_nom=u_nom, status=sol.status)


class RoundFree:
    """Half on the pipelined schedule: no solver messages, so one step is begin then finish."""

    schedule = "pipelined"

    def __init__(self, view: RobotView, **options: object):
        self.solver = HalfSolver(view, **options)

    def step(self, obs: Observation, inbox: list[Message]) -> tuple[LocalResult, list[Message]]:
        self.solver.begin(obs)
        return self.solver.finish([]), []


def robust_half_command(
    view: RobotView,
    obs: Observation,
    stale: dict[int, tuple[np.ndarray, float]],
    qp: LocalQP | None = None,
) -> LocalResult:
    """A robot's command when it sits a tick out of the rounds because neighbour states are
    missing: the half split, robust to where the silent neighbours may be now.

    ``obs`` holds this tick's own pose and the neighbour states that arrived; ``stale`` maps a
    coupling neighbour whose state is missing to ``(p_hat, delta)``: its newest known position
    and a bound on how far the position it uses this tick can be from it (its speed bound times
    the age, plus the pose noise allowance). The robot's partners see it skip the rounds and
    fall back to at most half of every shared row (the half split); this robot enforces its half
    exactly for the neighbours it has, and for a stale one the worst case over the disc
    ``|p_j - p_hat| <= delta``. With d = p_i - p_j and |u| <= sqrt(2) v_max (the speed box):

        CM (h = R^2 - |d|^2, g = -2 d):
            g(p_hat).u + a (h(p_hat) - 2|d_hat| delta - delta^2 - m)/2 - 2 sqrt(2) v_max delta >= 0
        OA (h = |d|^2 - r^2, g = 2 d):
            g(p_hat).u + a (h(p_hat) - 2|d_hat| delta - m)/2 - 2 sqrt(2) v_max delta >= 0

    each of which implies the exact half row at every p_j in the disc. Individual rows (walls,
    obstacles, extra agents) are exact. Without a speed box no such bound exists and the
    command is zero, as it is when the QP is infeasible (the zero command satisfies every exact
    half row while h >= margin). Status DEGRADED either way: the conservative rule applied.
    """
    full = Observation(
        tick=obs.tick,
        t=obs.t,
        p=obs.p,
        neighbours={
            **obs.neighbours,
            **{j: np.asarray(q, dtype=float) for j, (q, _) in stale.items()},
        },
        u_human=obs.u_human,
        extra_p=obs.extra_p,
    )
    u_nom, u_ref = reference(view, full)  # a silent neighbour's newest state is the best guess
    zero = LocalResult(np.zeros(2), u_ref=u_ref, u_nom=u_nom, status=int(Status.DEGRADED))
    vmax = view.max_speed
    if stale and vmax is None:
        return zero
    rows = local_rows(view, full)
    a = view.alpha
    G = [rows.ind_g]
    b = [rows.ind_b]
    fam = [rows.ind_family]
    for r in rows.edge:
        half = 0.5 * r.b
        if r.partner in stale:
            delta = float(stale[r.partner][1])
            dn = 0.5 * float(np.hypot(*r.g_self))  # |d_hat|: |g| = 2 |d| for both families
            shrink = 2.0 * dn * delta + (delta * delta if r.family == bar.CM else 0.0)
            if view.sampled_data == "exact":  # b at the lowest h in the disc (b is monotone
                lo = float(row_constant(view, r.family, r.h - shrink))  # in h, slope <= rate)
            else:
                lo = r.b - a * shrink
            half = 0.5 * lo - 2.0 * math.sqrt(2.0) * float(vmax) * delta
        G.append(r.g_self[None, :])
        b.append(np.array([half]))
        fam.append(np.array([r.family]))
    qp = qp or LocalQP(vmax)
    G_, b_ = np.vstack(G), np.concatenate(b)
    sol = qp.solve(u_ref, G_, b_, np.concatenate(fam).astype(int), view.weight)
    if sol.status != Status.OK:
        return zero
    return LocalResult(sol.u, u_ref=u_ref, u_nom=u_nom, status=int(Status.DEGRADED))
