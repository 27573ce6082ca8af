"""Run per-robot distributed solvers as a team inside one process, over the in-memory bus.

This is how ``cbfmix simulate --method half|consensus|dual|admm`` works: every robot gets its
own solver built from its own :class:`RobotView`, observations are cut per robot (own pose,
neighbour poses, the human command for the human robot, extra agents), and messages go
through :class:`~cbfmix.bus.InMemoryBus` round by round.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cbfmix.bus import InMemoryBus
from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.distributed.half import HalfSolver
from cbfmix.core.distributed.view import Observation, robot_view
from cbfmix.errors import CbfmixError, UsageError
from cbfmix.scenario import SCHEDULES, Scenario, ScenarioError

SOLVERS: dict[str, Callable[..., object]] = {"half": HalfSolver}


def register(name: str, factory: Callable[..., object]) -> None:
    SOLVERS[name] = factory


def build_solver(scenario: Scenario, method: str, view, opts: dict):
    """One robot's solver; a bad method parameter (from the scenario's ``control`` section or
    its ``options``) is a scenario error that names the file and the parameter."""
    try:
        return SOLVERS[method](view, **opts)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(scenario.source, [("control", f"{method}: {exc}")]) from None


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
        _load_methods()
        if method not in SOLVERS:
            raise CbfmixError(
                f"unknown distributed method {method!r} (available: {', '.join(sorted(SOLVERS))})"
            )
        self.scenario = scenario
        self.name = method
        opts = {**scenario.control.options, **{k: v for k, v in options.items() if v is not None}}
        rounds = (iterations, opts.get("iterations"), tol, opts.get("tol"))
        asked = next((v for v in rounds if v is not None), None)
        self.schedule = resolve_schedule(scenario, method, schedule, iterations=asked)
        self.iterations = int(iterations if iterations is not None else opts.pop("iterations", 10))
        opts.pop("iterations", None)
        self.tol = tol if tol is not None else opts.pop("tol", None)
        opts.pop("tol", None)
        self.views = [robot_view(scenario, i, **opts) for i in range(scenario.n)]
        if self.schedule == "pipelined":
            self.iterations = 1
            self.solvers = [build_pipelined(scenario, method, v, opts) for v in self.views]
        else:
            self.solvers = [build_solver(scenario, method, v, opts) for v in self.views]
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
        from cbfmix.simulate import TickOutput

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
        }
        if self.central is not None:
            extras["u_central"] = self.central.step(p, extra_p, u_ref).u
        return u, status, float(compute.max()) if len(res) else 0.0, extras

    def _tick_lockstep(self, k: int, t: float, p, extra_p, u_human, u_ref):
        from cbfmix.simulate import TickOutput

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
        phases = getattr(self.solvers[0], "phases", 0)
        done = 0
        if phases:
            for _ in range(self.iterations):
                for _ in range(phases):
                    inb = bus.deliver([m for o in outs for m in o])
                    outs = each(lambda i, s, inb=inb: s.round(inb[i]))
                done += 1
                if self.tol is not None and max(s.residual() for s in self.solvers) < self.tol:
                    break
        for _ in range(int(getattr(self.solvers[0], "closings", 1))):
            inb = bus.deliver([m for o in outs for m in o])
            outs = each(lambda i, s, inb=inb: s.closing(inb[i]))
        inb = bus.deliver([m for o in outs for m in o])
        res = each(lambda i, s, inb=inb: s.finish(inb[i]))
        wall = time.perf_counter() - t0
        u, status, solve, extras = self._output(res, compute, p, extra_p, u_ref)
        return TickOutput(u, status, solve if n else wall, extras)


PIPELINED: dict[str, Callable[..., object]] = {}
# methods whose pipelined form is the default (all of them; tests/core/test_pipelined.py runs
# each certified one on every shipped scenario and lists the known failures)
PIPELINED_BY_DEFAULT = ("half", "consensus", "dual", "admm")


def resolve_schedule(
    scenario: Scenario, method: str, requested: str | None = None, *, iterations: object = None
) -> str:
    """The one rule for a distributed method's schedule: the request (``--schedule``), else
    the scenario's ``control.schedule``, else lockstep when K iterations were asked for (they
    are the lockstep schedule's rounds per tick), else pipelined for the methods in
    ``PIPELINED_BY_DEFAULT``, else lockstep."""
    _load_methods()
    schedule = requested or scenario.control.schedule
    if schedule is not None and schedule not in SCHEDULES:
        raise UsageError(f"unknown schedule {schedule!r} (available: {', '.join(SCHEDULES)})")
    if schedule is None:
        by_default = method in PIPELINED_BY_DEFAULT and iterations is None
        schedule = "pipelined" if by_default else "lockstep"
    if schedule == "pipelined":
        if method not in PIPELINED:
            raise UsageError(
                f"method {method!r} has no pipelined schedule (pipelined: "
                f"{', '.join(sorted(PIPELINED))}); use --schedule lockstep"
            )
        if iterations is not None:
            raise UsageError(
                "--iterations/--tol (control.iterations, control.tol) bound the lockstep"
                " schedule's rounds per tick; the pipelined schedule runs one iteration per"
                " tick (use --schedule lockstep)"
            )
    return schedule


class RoundFree:
    """A method without solver messages (half) on the pipelined schedule: begin, then finish."""

    schedule = "pipelined"

    def __init__(self, solver):
        self.solver = solver

    def step(self, obs, inbox):
        self.solver.begin(obs)
        return self.solver.finish([]), []


def build_pipelined(scenario: Scenario, method: str, view, opts: dict):
    """One robot's solver on the pipelined schedule (a scenario error for a bad parameter)."""
    try:
        return PIPELINED[method](view, **opts)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(scenario.source, [("control", f"{method}: {exc}")]) from None


def _load_methods() -> None:
    """Register the iterative methods (imported lazily: each lives in its own module)."""
    import importlib

    for name, mod, cls in (
        ("consensus", "cbfmix.core.distributed.consensus", "ConsensusSolver"),
        ("dual", "cbfmix.core.distributed.dual", "DualSolver"),
        ("admm", "cbfmix.core.distributed.admm", "AdmmSolver"),
    ):
        if name in SOLVERS:
            continue
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
            continue
        SOLVERS[name] = getattr(module, cls)
    if not PIPELINED:
        from cbfmix.core.distributed.pipelined import PipelinedAdmm

        PIPELINED["half"] = lambda view, **o: RoundFree(HalfSolver(view, **o))
        PIPELINED["admm"] = PipelinedAdmm
        from cbfmix.core.distributed.pipelined_dual import PipelinedDual

        PIPELINED["dual"] = PipelinedDual
        PIPELINED["consensus"] = SOLVERS["consensus"]  # step(): one update per tick by nature
