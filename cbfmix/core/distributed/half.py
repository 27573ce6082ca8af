"""Half-responsibility split (Wang, Ames, Egerstedt 2017): no iterations, positions only.

Each endpoint of a pairwise row enforces half of its margin, ``g_self.u_self + b/2 >= 0``;
the two halves add up to the full row, so the team is safe whenever every robot complies and
every local QP is feasible. Suboptimal (a robot cannot ask its neighbour to make room), and it
needs no messages beyond the positions in the observation.
"""

from __future__ import annotations

import numpy as np

from cbfmix.core.distributed.localqp import LocalQP
from cbfmix.core.distributed.view import (
    LocalResult,
    Message,
    Observation,
    RobotView,
    local_rows,
    reference,
)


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
        G = np.vstack([rows.ind_g] + [r.g_self[None] for r in rows.edge]) if rows.edge else rows.ind_g
        b = np.concatenate([rows.ind_b, [0.5 * r.b for r in rows.edge]])
        fam = np.concatenate([rows.ind_family, [r.family for r in rows.edge]]).astype(int)
        sol = self.qp.solve(u_ref, G, b, fam, view.weight)
        return LocalResult(sol.u, u_ref=u_ref, u_nom=u_nom, status=sol.status)
