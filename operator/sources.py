"""Human command sources. A source maps time [s] to a world-frame velocity command [m/s]."""

from __future__ import annotations

import numpy as np

from cbfmix.scenario import Scenario, VelocityScript


class ScriptSource:
    """Plays ``human.input.script``: the last leg whose time has passed, zero before the first."""

    def __init__(self, script: VelocityScript):
        self.script = script

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> ScriptSource:
        if scenario.human is None:
            return cls(VelocityScript.empty())
        return cls(scenario.human.script)

    def command(self, t: float) -> np.ndarray:
        return self.script.at(t)
