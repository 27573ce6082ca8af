"""What an in-process team controller is: its tick, what a tick returns, and the reference one.

:func:`cbfmix.simulate.simulate` calls ``controller.tick(...)`` once per control tick and
records the :class:`TickOutput`. Two controllers exist: :class:`CentralizedController` here
(one QP over the whole team) and :class:`cbfmix.team.DistributedController` (per-robot solvers
over the in-memory bus); :func:`cbfmix.team.make_controller` picks one for a method. This
module imports neither the simulation nor the team, so both can import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cbfmix.core.centralized import CentralizedFilter
from cbfmix.scenario import Scenario


@dataclass
class TickOutput:
    u: np.ndarray  # (N, 2) applied command
    status: np.ndarray  # (N,)
    solve_time_s: float
    extras: dict = field(default_factory=dict)  # per-method metrics (iterations, messages...)


class TeamController(Protocol):
    """The team's command for one control tick from the true positions and the references."""

    def tick(self, k: int, t: float, p, extra_p, u_human, u_ref) -> TickOutput: ...


class CentralizedController:
    """The reference method: one QP over the whole team."""

    name = "centralized"

    def __init__(self, scenario: Scenario, **_: object):
        self.filter = CentralizedFilter(scenario)

    def tick(self, k: int, t: float, p, extra_p, u_human, u_ref) -> TickOutput:
        res = self.filter.step(p, extra_p, u_ref)
        extras: dict = {"qp_iterations": res.iterations}
        if self.filter.builder.reaction:  # rows with a late-command margin: who gave it up
            none = np.zeros(len(res.u), dtype=bool)
            extras["reaction_dropped"] = res.info.get("reaction_dropped", none)
        return TickOutput(res.u, res.status, res.solve_time_s, extras)
