"""The distributed methods, one entry each, and the one place a run's method is resolved.

Every consumer reads this module: the CLI's ``--method`` choices, the scenario's
``control.method`` and ``control.options`` validation (``cbfmix check``), the in-process team
(:class:`cbfmix.team.DistributedController`), the agent process and the swarm launcher. An
entry (:class:`MethodSpec`) names the method's solver class for each schedule it supports and
its options as a typed dataclass with defaults and bounds, so a junk or absurd option is a
one-line error naming the option before anything runs.

:func:`resolve` turns (scenario, method, overrides) into a :class:`TickPlan`: the schedule, the
lockstep rounds per tick, the typed options and the sequence of solver calls one control tick
makes. ``DistributedController`` (over the in-memory bus) and ``AgentNode`` (over Zenoh) both
execute that plan, so the tick protocol is written once.
"""

from __future__ import annotations

import importlib
import math
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:  # the registry is read by the scenario schema: no solver imports at load
    from cbfmix.core.distributed.view import LocalResult, Message, Observation, RobotView

SCHEDULES = ("pipelined", "lockstep")
MAX_ITERATIONS = 1000  # lockstep rounds per tick: far beyond any useful K at a control rate
DEFAULT_ITERATIONS = 10


class OptionError(ValueError):
    """A bad method option: ``name`` is the option, ``message`` what is wrong."""

    def __init__(self, name: str, message: str):
        super().__init__(f"{name}: {message}")
        self.name = name
        self.message = message


class UsageConflict(ValueError):
    """A valid option that does not fit the schedule or method (for example K with pipelined)."""


@runtime_checkable
class DistributedSolver(Protocol):
    """What a lockstep solver offers (see :mod:`cbfmix.core.distributed`)."""

    phases: int

    def begin(self, obs: Observation) -> list[Message]: ...
    def round(self, inbox: list[Message]) -> list[Message]: ...
    def residual(self) -> float: ...
    def closing(self, inbox: list[Message]) -> list[Message]: ...
    def finish(self, inbox: list[Message]) -> LocalResult: ...


@runtime_checkable
class PipelinedSolver(Protocol):
    """What a pipelined solver offers: one call per tick, messages for the next tick."""

    def step(self, obs: Observation, inbox: list[Message]) -> tuple[LocalResult, list[Message]]: ...


# --- typed options --------------------------------------------------------------------------


def _opt(default: Any, doc: str, lo: float | None = None, hi: float | None = None,
         open_lo: bool = False, open_hi: bool = False, choices: tuple = ()):  # fmt: skip
    """A dataclass field with its bounds: ``lo``/``hi`` (inclusive unless ``open_*``)."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "open_lo": open_lo, "open_hi": open_hi}
    meta["choices"] = choices
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class NoOptions:
    """The method takes no options."""


@dataclass(frozen=True)
class EdgeOptions:
    """Options shared by the edge-split methods (dual ascent and ADMM)."""

    certify: bool = _opt(True, "apply the certified command (false: the raw iterate, for study)")
    settle_rounds: int = _opt(1, "lockstep: settle rounds after the certification", 1, 3)
    clamp: bool = _opt(False, "lockstep: clamp every share to its half-budget band")
    standstill: bool = _opt(
        True, "shares within what a robot alone may use of a row, wherever that is feasible:"
        " safe when a partner's command is late (false: count on partners making room)"
    )  # fmt: skip


@dataclass(frozen=True)
class DualOptions(EdgeOptions):
    nesterov: bool = _opt(True, "FISTA momentum on the multipliers")
    restart: bool = _opt(True, "lockstep: adaptive momentum restart")
    normalise: bool = _opt(True, "scale each row to a unit gradient")


@dataclass(frozen=True)
class AdmmOptions(EdgeOptions):
    rho: float = _opt(2.0, "penalty parameter", 0.0, 1e6, open_lo=True)
    relax: float | None = _opt(
        None, "over-relaxation in (0, 2); default 1.8 lockstep, 1.0 pipelined", 0.0, 2.0,
        open_lo=True, open_hi=True,
    )  # fmt: skip
    lazy: bool = _opt(True, "leave out rows no command in the box can violate")


@dataclass(frozen=True)
class ConsensusOptions:
    """Tan-Dimarogonas consensus on y (see :mod:`cbfmix.core.distributed.consensus`)."""

    p: float = _opt(15.0, "exponent of the composite barrier", 0.0, 1e3, open_lo=True)
    k0: float = _opt(5.0, "y rate: |dy| <= k0 dt per tick", 0.0, 1e6)
    w: float = _opt(0.5, "width of the saturated sign filter (units of b)", 0.0, 1e6, True)
    clip: float = _opt(20.0, "exponent argument beyond which phi is linear", 0.0, 700.0)
    eps: float = _opt(1e-10, "error-region floor on |a|^2", 0.0, 1.0, open_lo=True)
    reserve: float = _opt(0.01, "slack kept at the fixed point (units of b)", 0.0, 1.0)
    price: float = _opt(10.0, "largest multiplier paid when infeasible", 0.0, 1e9)
    guard: float = _opt(1.0, "fraction of a margin peers may take per tick", 0.0, 1.0)
    vcap: float = _opt(10.0, "speed box without a max_speed [m/s]", 0.0, 1e3, open_lo=True)
    wall_scale: float | None = _opt(None, "wall normalisation length [m]", 0.0, 1e6, True)
    laplacian: str = _opt(
        "min", "min: sigma_ij = min(s_i, s_j); plain: the thesis's L c", choices=("min", "plain")
    )
    normalise: bool = _opt(True, "divide the y step by the degree")


# --- the registry -------------------------------------------------------------------------


@dataclass(frozen=True)
class MethodSpec:
    """One distributed method: its solver class per schedule ("module:Class") and options."""

    name: str
    about: str
    options: type
    lockstep: str | type  # "module:Class" (imported when used) or the class
    pipelined: str | type | None = None
    # its command satisfies every sampled-data row whenever its local QPs are feasible
    certifies: bool = True
    rounds: bool = True  # lockstep: K rounds per tick (--iterations) make sense
    defaults: dict = field(default_factory=dict)  # per-schedule option defaults

    @property
    def schedules(self) -> tuple[str, ...]:
        return tuple(s for s in SCHEDULES if s == "lockstep" or self.pipelined)

    def solver_class(self, schedule: str) -> type:
        target = self.pipelined if schedule == "pipelined" else self.lockstep
        if target is None:
            raise UsageConflict(f"method {self.name!r} has no {schedule} schedule")
        if isinstance(target, type):
            return target
        module, _, cls = target.partition(":")
        return getattr(importlib.import_module(module), cls)


_D = "cbfmix.core.distributed"
METHODS: dict[str, MethodSpec] = {
    spec.name: spec
    for spec in (
        MethodSpec(
            "half", "each robot enforces its half of every shared row (no messages)", NoOptions,
            f"{_D}.half:HalfSolver", f"{_D}.half:RoundFree", rounds=False,
        ),
        MethodSpec(
            "consensus", "Tan-Dimarogonas consensus on an auxiliary variable per robot",
            ConsensusOptions, f"{_D}.consensus:ConsensusSolver", f"{_D}.consensus:ConsensusSolver",
            rounds=False, certifies=False,  # its composite condition is continuous-time only
        ),
        MethodSpec(
            "dual", "dual ascent on the shared rows, certified budgets", DualOptions,
            f"{_D}.dual:DualSolver", f"{_D}.pipelined_dual:PipelinedDual",
        ),
        MethodSpec(
            "admm", "edge-consensus ADMM on the shared rows, certified budgets", AdmmOptions,
            f"{_D}.admm:AdmmSolver", f"{_D}.pipelined:PipelinedAdmm",
            defaults={"lockstep": {"relax": 1.8}, "pipelined": {"relax": 1.0}},
        ),
    )
}  # fmt: skip


def names() -> tuple[str, ...]:
    return tuple(METHODS)


def spec(method: str) -> MethodSpec:
    try:
        return METHODS[method]
    except KeyError:
        raise UsageConflict(
            f"unknown distributed method {method!r} (available: {', '.join(METHODS)})"
        ) from None


def option_fields(method: str | None = None) -> dict[str, Any]:
    """The options ``method`` takes (None: every distributed method's), name -> field."""
    specs = [spec(method)] if method is not None else list(METHODS.values())
    out: dict[str, Any] = {}
    for s in specs:
        for f in fields(s.options):
            out.setdefault(f.name, f)
    return out


def _check_value(name: str, f, value: Any) -> Any:
    """``value`` checked against field ``f``'s type and bounds (the checked value)."""
    tp = f.type if not isinstance(f.type, str) else _resolve_type(f.type)
    optional = type(None) in typing.get_args(tp)
    base = next((a for a in typing.get_args(tp) if a is not type(None)), tp)
    m = f.metadata
    if value is None:
        if optional:
            return None
        raise OptionError(name, "must be set (null is not allowed)")
    if base is bool:
        if not isinstance(value, bool):
            raise OptionError(name, f"must be true or false, got {_kind(value)}")
        return value
    if base is str:
        if not isinstance(value, str) or (m["choices"] and value not in m["choices"]):
            raise OptionError(name, f"must be one of {', '.join(m['choices'])}, got {_kind(value)}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise OptionError(name, f"must be a number, got {_kind(value)}")
    if base is int and (isinstance(value, float) and not value.is_integer()):
        raise OptionError(name, f"must be an integer, got {value!r}")
    try:
        x = float(value)
    except OverflowError:
        raise OptionError(name, "is out of range") from None
    if not math.isfinite(x):
        raise OptionError(name, f"must be a finite number, got {x:g}")
    lo, hi = m["lo"], m["hi"]
    if lo is not None and (x < lo or (m["open_lo"] and x == lo)):
        raise OptionError(name, f"must be {'>' if m['open_lo'] else '>='} {lo:g}, got {x:g}")
    if hi is not None and (x > hi or (m["open_hi"] and x == hi)):
        raise OptionError(name, f"must be {'<' if m['open_hi'] else '<='} {hi:g}, got {x:g}")
    return int(x) if base is int else x


def _resolve_type(name: str):
    return {"bool": bool, "int": int, "float": float, "str": str,
            "float | None": float | None, "int | None": int | None}[name]  # fmt: skip


def _kind(v: Any) -> str:
    if isinstance(v, str):
        return repr(v) if len(v) <= 40 else f"a string of {len(v)} characters"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, dict):
        return "a mapping"
    r = repr(v)
    return r if len(r) <= 40 else f"a {type(v).__name__}"


def check_options(method: str | None, options: dict) -> dict:
    """``options`` checked for ``method`` (None: for any distributed method, the union of
    their options). Returns the checked mapping; raises :class:`OptionError` on the first bad
    one (unknown name, wrong type, out of bounds)."""
    known = option_fields(method)
    out = {}
    for name, value in options.items():
        if not isinstance(name, str) or name not in known:
            who = f"method {method!r}" if method else "any distributed method"
            listing = ", ".join(sorted(known)) or "none"
            raise OptionError(str(name)[:40], f"is not an option of {who} (options: {listing})")
        out[name] = _check_value(name, known[name], value)
    return out


def build_options(method: str, schedule: str, options: dict) -> Any:
    """The typed options of ``method`` on ``schedule``: the schedule's defaults, then the
    given ``options`` that this method takes (checked); options of other methods are left."""
    s = spec(method)
    mine = {f.name for f in fields(s.options)}
    check_options(None, options)  # no method takes it: junk
    given = check_options(method, {k: v for k, v in options.items() if k in mine})
    merged = {**s.defaults.get(schedule, {}), **{k: v for k, v in given.items() if v is not None}}
    return s.options(**merged)


def lockstep_rounds(iterations: Any, tol: Any) -> tuple[int | None, float | None]:
    """K and the residual tolerance checked (None: not given)."""
    k = None
    if iterations is not None:
        f = field(metadata={"lo": 1, "hi": MAX_ITERATIONS, "open_lo": False, "open_hi": False,
                            "choices": ()})  # fmt: skip
        f.type = int
        k = _check_value("iterations", f, iterations)
    t = None
    if tol is not None:
        f = field(metadata={"lo": 0.0, "hi": 1e6, "open_lo": True, "open_hi": False,
                            "choices": ()})  # fmt: skip
        f.type = float
        t = _check_value("tol", f, tol)
    return k, t


def check_option(method: str | None, name: Any, value: Any) -> Any:
    """One option as a scenario's ``control`` section gives it, checked: the lockstep rounds
    (``iterations``, ``tol``: any method) or one of ``method``'s options (None: of any
    distributed method). Returns the checked value; raises :class:`OptionError`."""
    if name == "iterations":
        return lockstep_rounds(value, None)[0]
    if name == "tol":
        return lockstep_rounds(None, value)[1]
    return check_options(method, {name: value})[name]


# --- the tick plan ------------------------------------------------------------------------


@dataclass(frozen=True)
class TickPlan:
    """How one robot's solver runs a control tick; the same for every robot of a run.

    ``calls(solver)`` is the sequence after ``begin`` on the lockstep schedule
    (``round`` x phases x K, ``closing`` x closings, ``finish``) or ``["step"]`` pipelined.
    """

    method: str
    schedule: str
    iterations: int  # rounds per tick: K lockstep, 1 pipelined
    tol: float | None  # lockstep: end the rounds once every residual is below it (team only)
    options: Any  # the method's typed options

    @property
    def pipelined(self) -> bool:
        return self.schedule == "pipelined"

    @property
    def spec(self) -> MethodSpec:
        return spec(self.method)

    @property
    def kwargs(self) -> dict:
        return asdict(self.options)

    def build(self, view: RobotView):
        """One robot's solver for this plan."""
        return self.spec.solver_class(self.schedule)(view, **self.kwargs)

    def calls(self, solver) -> list[str]:
        if self.pipelined:
            return ["step"]
        phases = int(getattr(solver, "phases", 0))
        closings = int(getattr(solver, "closings", 1))
        rounds = ["round"] * (phases * self.iterations) if phases else []
        return rounds + ["closing"] * closings + ["finish"]

    def describe(self) -> str:
        if self.pipelined:
            return "pipelined"
        return f"lockstep, K={self.iterations}" if self.spec.rounds else "lockstep"


PIPELINED_BY_DEFAULT = tuple(m for m, s in METHODS.items() if s.pipelined)


def resolve(
    method: str, *, scenario_schedule: str | None = None, scenario_options: dict | None = None,
    schedule: str | None = None, iterations: Any = None, tol: Any = None,
    **options: Any,
) -> TickPlan:  # fmt: skip
    """The one rule for a run's method, schedule, rounds and options.

    Schedule: the request (``--schedule``), else the scenario's ``control.schedule``, else
    lockstep when K iterations or a tolerance were asked for (they are the lockstep schedule's
    rounds per tick), else pipelined where the method has it. Options: the scenario's
    ``control.options`` overridden by keyword ``options`` (None values are not given);
    ``iterations``/``tol`` there count as asked for. Raises :class:`UsageConflict` for a
    combination that cannot run and :class:`OptionError` for a bad option.
    """
    s = spec(method)
    opts = {**(scenario_options or {}), **{k: v for k, v in options.items() if v is not None}}
    k_opt, tol_opt = opts.pop("iterations", None), opts.pop("tol", None)
    k, t = lockstep_rounds(
        iterations if iterations is not None else k_opt, tol if tol is not None else tol_opt
    )
    asked = k is not None or t is not None
    sched = schedule or scenario_schedule
    if sched is not None and sched not in SCHEDULES:
        raise UsageConflict(f"unknown schedule {sched!r} (available: {', '.join(SCHEDULES)})")
    if sched is None:
        sched = "pipelined" if (s.pipelined and not asked) else "lockstep"
    if sched == "pipelined":
        if not s.pipelined:
            raise UsageConflict(
                f"method {method!r} has no pipelined schedule (pipelined: "
                f"{', '.join(PIPELINED_BY_DEFAULT)}); use --schedule lockstep"
            )
        if asked:
            raise UsageConflict(
                "--iterations/--tol (control.iterations, control.tol) bound the lockstep"
                " schedule's rounds per tick; the pipelined schedule runs one iteration per"
                " tick (use --schedule lockstep)"
            )
    typed = build_options(method, sched, opts)
    kk = 1 if sched == "pipelined" else (k if k is not None else DEFAULT_ITERATIONS)
    return TickPlan(method=method, schedule=sched, iterations=kk, tol=t, options=typed)


def defaults_table() -> dict[str, dict[str, Any]]:
    """Every method's options with their defaults (for docs and ``--help``)."""
    out = {}
    for name, s in METHODS.items():
        out[name] = {
            f.name: (f.default if f.default is not MISSING else None) for f in fields(s.options)
        }
    return out
