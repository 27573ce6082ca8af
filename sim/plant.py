"""A team of NEXUS-like mecanum robots and scripted extra agents, integrated at the sim rate.

By default the plant is exactly p' = u with u the world-frame velocity command held between
control ticks (zero-order hold) and yaw held: the model the barriers assume. An actuator
model (acceleration limit, velocity noise) is an explicit opt-in in ``sim.actuator``.
Extra (human-controlled) agents follow their velocity scripts at the sim rate.
"""

from __future__ import annotations

import numpy as np

from cbfmix.scenario import Scenario


class Plant:
    """Ground truth of one run. ``step(u)`` advances one sim step of 1/sim.rate_hz seconds."""

    def __init__(self, scenario: Scenario, seed: int | None = None):
        self.scenario = scenario
        self.dt = 1.0 / scenario.sim.rate_hz
        self.p = np.array(scenario.start, dtype=float)
        self.yaw = np.array(scenario.start_yaw, dtype=float)
        self.v = np.zeros_like(
            self.p
        )  # achieved velocity (differs from u only with an actuator model)
        self.extra_p = np.array([e.start for e in scenario.extras], dtype=float).reshape(-1, 2)
        self.t = 0.0
        self.k = 0  # sim steps taken
        self.rng = np.random.default_rng(scenario.sim.seed if seed is None else seed)
        self.actuator = scenario.sim.actuator

    def extra_velocity(self, t: float) -> np.ndarray:
        return np.array([e.script.at(t) for e in self.scenario.extras]).reshape(-1, 2)

    def step(self, u: np.ndarray) -> None:
        """Advance one sim step with world-frame velocity command ``u`` (N, 2) [m/s]."""
        u = np.asarray(u, dtype=float)
        act = self.actuator
        if act.accel_limit is not None:
            dv = np.clip(u - self.v, -act.accel_limit * self.dt, act.accel_limit * self.dt)
            self.v = self.v + dv
        else:
            self.v = u.copy()
        v = self.v
        if act.noise_std > 0:
            v = v + self.rng.normal(0.0, act.noise_std, size=v.shape)
        self.p = self.p + self.dt * v
        if len(self.extra_p):
            self.extra_p = self.extra_p + self.dt * self.extra_velocity(self.t)
        self.k += 1
        self.t = self.k / self.scenario.sim.rate_hz  # exact for integer rates, unlike k * dt
