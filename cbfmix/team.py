"""Run per-robot distributed solvers as a team inside one process, over the in-memory bus.

This is how ``cbfmix simulate --method half|consensus|dual|admm`` works: every robot gets its
own solver built from its own :class:`RobotView`, observations are cut per robot (own pose,
neighbour poses, the human command for the human robot, extra agents), and messages go
through :class:`~cbfmix.bus.InMemoryBus` round by round. :func:`make_controller` is the one
factory of a run's team controller: this one, or the centralized reference
(:class:`cbfmix.controller.CentralizedController`).
"""

from __future__ import annotations

import time

import numpy as np

from cbfmix.bus import InMemoryBus
from cbfmix.controller import CentralizedController, TeamController, TickOutput
from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.distributed import registry
from cbfmix.core.distributed.registry import TickPlan
from cbfmix.core.distributed.view import Observation, robot_view
from cbfmix.errors import CbfmixError, UsageError
from cbfmix.scenario import Scenario


def plan_for(
    scenario: Scenario, method: str, *, schedule: str | None = None, iterations: object = None,
    tol: object = None, **options: object,
) -> TickPlan:  # fmt: skip
    """The run's tick plan (:func:`cbfmix.core.distributed.registry.resolve`) from the
    scenario's ``control`` section and the command line's overrides; a combination that
    cannot run or a bad option is a usage error (exit 2) that names it."""
    try:
        return registry.resolve(
            method,
            scenario_schedule=scenario.control.schedule,
            scenario_options=scenario.control.options,
            schedule=schedule,
            iterations=iterations,
            tol=tol,
            **options,
        )
    except registry.OptionError as exc:
        raise UsageError(f"{method} option {exc}") from None
    except registry.UsageConflict as exc:
        raise UsageError(str(exc)) from None


def resolve_schedule(
    scenario: Scenario, method: str, requested: str | None = None, *, iterations: object = None
) -> str:
    """The schedule :func:`plan_for` picks (the rule is in ``registry.resolve``)."""
    return plan_for(scenario, method, schedule=requested, iterations=iterations).schedule


def make_controller(scenario: Scenario, method: str, **options: object) -> TeamController:
    """The team controller for ``method``: centralized, or per-robot solvers over a bus."""
    if method == "centralized":
        return CentralizedController(scenario)
    return DistributedController(scenario, method, **options)


class DistributedController:
    """Drives N per-robot solvers through the tick protocol of :mod:`cbfmix.core.distributed`."""

    def __init__(
        self,
        scenario: Scenario,
        method: str,
        *,
        iterations: int | None = None,
        tol: float | None = None,
        drop: float = 0.0,
        delay: float = 0.0,
        bus_seed: int | None = None,
        compare_centralized: bool = False,
        schedule: str | None = None,
        **options: object,
    ):
        if method not in registry.METHODS:
            raise CbfmixError(
                f"unknown distributed method {method!r} (available: {', '.join(registry.METHODS)})"
            )
        self.scenario = scenario
        self.name = method
        self.plan = plan_for(
            scenario, method, schedule=schedule, iterations=iterations, tol=tol, **options
        )
        self.schedule = self.plan.schedule
        self.iterations = self.plan.iterations
        self.tol = self.plan.tol
        self.views = [robot_view(scenario, i) for i in range(scenario.n)]
        self.solvers = [self.plan.build(v) for v in self.views]
        seed = scenario.sim.seed if bus_seed is None else bus_seed
        self.bus = InMemoryBus(scenario.n, drop=drop, delay=delay, seed=seed)
        self._inbox: list[list] = [[] for _ in range(scenario.n)]  # pipelined: for the next tick
        self.central = CentralizedFilter(scenario) if compare_centralized else None
        self.human = scenario.human

    def observations(self, k: int, t: float, p, extra_p, u_human) -> list[Observation]:
        obs = []
        for v in self.views:
            i = v.id
            obs.append(
                Observation(
                    tick=k,
                    t=t,
                    p=p[i].copy(),
                    neighbours={j: p[j].copy() for j in v.neighbours + v.formation_neighbours},
                    u_human=None if not v.is_human else np.asarray(u_human, dtype=float).copy(),
                    extra_p=None if extra_p is None else np.array(extra_p, dtype=float),
                )
            )
        return obs

    def tick(self, k: int, t: float, p, extra_p, u_human, u_ref):
        if self.schedule == "pipelined":
            return self._tick_pipelined(k, t, p, extra_p, u_human, u_ref)
        return self._tick_lockstep(k, t, p, extra_p, u_human, u_ref)

    def _tick_pipelined(self, k: int, t: float, p, extra_p, u_human, u_ref):
        """One call per robot: this tick's command from the messages of earlier ticks; what it
        sends goes through the bus (drop, delay: one tick later) to the next tick."""
        n = self.scenario.n
        self.bus.new_tick()
        obs = self.observations(k, t, p, extra_p, u_human)
        compute = np.zeros(n)
        res, outs = [], []
        for i, s in enumerate(self.solvers):
            c0 = time.perf_counter()
            r, out = s.step(obs[i], self._inbox[i])
            compute[i] = time.perf_counter() - c0
            res.append(r)
            outs.extend(out)
        self._inbox = self.bus.deliver(outs)
        return TickOutput(*self._output(res, compute, p, extra_p, u_ref))

    def _output(self, res, compute, p, extra_p, u_ref):
        bus = self.bus
        u = np.array([r.u for r in res])
        status = np.array([r.status for r in res], dtype=np.int64)
        extras = {
            "iterations": np.array([r.iterations for r in res], dtype=np.int64),
            "messages": int(bus.sent.sum()),
            "message_bytes": int(bus.sent_bytes.sum()),
            "messages_per_robot": bus.sent.copy(),
            "bytes_per_robot": bus.sent_bytes.copy(),
            "compute_s": compute.copy(),
            "local_u_ref": np.array([r.u_ref for r in res]),
            # the command counts on every partner being on time (pipelined fallbacks)
            "trusting": np.array([bool(r.info.get("trusting", False)) for r in res], dtype=bool),
        }
        if self.views and self.views[0].reaction_time:  # who gave up the late-command margin
            extras["reaction_dropped"] = np.array(
                [bool(r.info.get("reaction_dropped", False)) for r in res], dtype=bool
            )
        if self.central is not None:
            extras["u_central"] = self.central.step(p, extra_p, u_ref).u
        return u, status, float(compute.max()) if len(res) else 0.0, extras

    def _tick_lockstep(self, k: int, t: float, p, extra_p, u_human, u_ref):
        n = self.scenario.n
        bus = self.bus
        bus.new_tick()
        obs = self.observations(k, t, p, extra_p, u_human)
        t0 = time.perf_counter()
        compute = np.zeros(n)

        def each(fn):
            out = []
            for i, s in enumerate(self.solvers):
                c0 = time.perf_counter()
                out.append(fn(i, s))
                compute[i] += time.perf_counter() - c0
            return out

        outs = each(lambda i, s: s.begin(obs[i]))
        calls = self.plan.calls(self.solvers[0])
        phases = max(int(getattr(self.solvers[0], "phases", 0)), 1)
        rounds = calls.count("round")
        for r in range(rounds):
            inb = bus.deliver([m for o in outs for m in o])
            outs = each(lambda i, s, inb=inb: s.round(inb[i]))
            # the team-wide residual test (in-process only: it needs every robot's residual)
            if self.tol is not None and (r + 1) % phases == 0 and r + 1 < rounds:
                if max(s.residual() for s in self.solvers) < self.tol:
                    break
        res = []
        for call in calls[rounds:]:
            inb = bus.deliver([m for o in outs for m in o])
            if call == "finish":
                res = each(lambda i, s, inb=inb: s.finish(inb[i]))
            else:
                outs = each(lambda i, s, inb=inb: s.closing(inb[i]))
        wall = time.perf_counter() - t0
        u, status, solve, extras = self._output(res, compute, p, extra_p, u_ref)
        return TickOutput(u, status, solve if n else wall, extras)
