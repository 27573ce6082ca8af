"""Scenario schema v1: load a YAML experiment file, validate it whole, explain every error.

A scenario is validated once, at load, into frozen objects that every command receives
explicitly. Nothing runs on a half-valid file: :func:`load_scenario` either returns a complete
:class:`Scenario` or raises :class:`ScenarioError` listing every problem as
``file: field.path: what is wrong``. Robots are numbered 1..N in files and records and indexed
0..N-1 in code. Units: [m], [m/s], [rad], [Hz], [s].

Validation reads each top-level section with its own parser (``_parse_robots``,
``_parse_safety``, ...; a long one through sub-parsers), and ``_parse`` runs them in file order
and then ``_check_across_sections``. The method options of ``control`` are checked by the
method registry (:mod:`cbfmix.core.distributed.registry`), where their types and bounds live.
"""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cbfmix.core.distributed import registry
from cbfmix.errors import CbfmixError

SCHEMA_VERSION = 1
SAMPLED_DATA = ("exact", "off")  # safety.sampled_data
SAME_SPOT_M = 1e-6
METHODS = ("centralized", *registry.names())
SCHEDULES = registry.SCHEDULES  # distributed methods: one exchange per tick, or K rounds

# What the loader accepts at all (a scenario is a small hand-written file; these are far above
# any real one and stop a file from costing minutes or a traceback before it is validated)
MAX_FILE_BYTES = 1 << 20  # 1 MiB
MAX_DEPTH = 32  # nesting of mappings and lists
MAX_NODES = 200_000  # YAML nodes, aliases expanded
# What is physically meaningful
MAX_ROBOTS = 1000
MAX_CONTROL_HZ = 1000.0
MAX_SIM_HZ = 20_000.0
MAX_DURATION_S = 24 * 3600.0
MAX_SEED = 2**63 - 1
TOLERANCE_SHARE = 0.1  # safety.tolerance <= this x the smallest barrier scale


class ScenarioError(CbfmixError):
    """A scenario file is unreadable or invalid; ``problems`` lists ``(field_path, message)``."""

    def __init__(self, source: str, problems: list[tuple[str, str]]):
        self.source = source
        self.problems = list(problems)
        lines = [
            f"{source}: {path}: {msg}" if path else f"{source}: {msg}" for path, msg in problems
        ]
        super().__init__("\n".join(lines))


# --------------------------------------------------------------------------- frozen objects


def _frozen(a: Any, dtype: Any = float) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class VelocityScript:
    """Piecewise-constant velocity legs: the velocity of the last leg whose ``t`` has passed.

    Before the first leg the velocity is zero. A leg applies from its time on (``t >= leg.t``).
    """

    times: np.ndarray  # (K,) [s], strictly increasing
    velocities: np.ndarray  # (K, 2) [m/s]

    @staticmethod
    def empty() -> VelocityScript:
        return VelocityScript(_frozen(np.zeros(0)), _frozen(np.zeros((0, 2))))

    def at(self, t: float) -> np.ndarray:
        """Velocity [m/s] commanded at time ``t`` [s] (a fresh array)."""
        k = int(np.searchsorted(self.times, t + 1e-12, side="right")) - 1
        if k < 0:
            return np.zeros(2)
        return self.velocities[k].copy()

    @property
    def max_abs(self) -> np.ndarray:
        """Largest |v_x| and |v_y| over all legs [m/s]."""
        if len(self.times) == 0:
            return np.zeros(2)
        return np.abs(self.velocities).max(axis=0)


@dataclass(frozen=True)
class Keyboard:
    """Terminal teleop rates, as the thesis's key_teleop: arrows/WASD give +-rates [m/s]."""

    forward: float = 0.5
    backward: float = 0.5
    lateral: float = 0.5
    hold_s: float = 0.4
    rate_hz: float = 50.0


@dataclass(frozen=True)
class Gamepad:
    """A gamepad read through Linux evdev: two axes to (vx, vy), nothing unless the deadman
    button is held. Axis and button names are evdev codes (``ABS_Y``, ``BTN_TL``) or numbers."""

    device: str  # /dev/input/eventN, or the device's name as evdev reports it
    axis_x: str | int = "ABS_Y"  # the axis that gives vx (world x)
    axis_y: str | int = "ABS_X"  # the axis that gives vy
    invert_x: bool = True  # stick up reads negative on most pads: up = +x
    invert_y: bool = True  # stick left reads negative: left = +y
    deadman_button: str | int = "BTN_TL"
    max_speed: float = 0.5  # [m/s] full deflection (clipped to safety.max_speed)
    dead_zone: float = 0.1  # fraction of the half range around the centre that reads zero
    rate_hz: float = 50.0
    lost_s: float = 0.2  # [s] bound on the time to zero after the device disappears


GAMEPAD_KEYS = {"device", "axis_x", "axis_y", "invert_x", "invert_y", "deadman_button",
                "max_speed", "dead_zone", "rate_hz", "lost_s"}  # fmt: skip


@dataclass(frozen=True)
class Human:
    """The human-driven robot: u_ref = gain * u_human + nominal_gain * u_nom."""

    robot: int  # 0-based index
    gain: float = 1.0
    nominal_gain: float = 1.0
    priority: float = 1.0
    script: VelocityScript = field(default_factory=VelocityScript.empty)
    keyboard: Keyboard | None = None
    gamepad: Gamepad | None = None


@dataclass(frozen=True)
class Obstacle:
    center: np.ndarray  # (2,) [m]
    radius: float  # [m]


@dataclass(frozen=True)
class ExtraAgent:
    """A human-controlled agent the team must avoid; it is not in the QP."""

    start: np.ndarray  # (2,) [m]
    radius: float  # [m]
    max_speed: np.ndarray  # (2,) bound on |v_x|, |v_y| [m/s]
    script: VelocityScript


@dataclass(frozen=True)
class Arena:
    x_min: float
    x_max: float
    y_min: float
    y_max: float


@dataclass(frozen=True)
class Wedge:
    slope: float  # k
    offset: float  # c


@dataclass(frozen=True)
class Safety:
    alpha: float
    cm_radius: float | None = None
    oa_radius: float | None = None
    oa_pairs: str = "edges"  # "edges" | "all"
    arena: Arena | None = None
    wedge: Wedge | None = None
    obstacles: tuple[Obstacle, ...] = ()
    max_speed: float | None = None
    tolerance: float = 0.01
    margin: float = 0.0
    sampled_data: str = "exact"  # "exact": rows exact under the hold; "off": continuous
    # [s] how late in its period a command may start and the extra-agent rows still hold
    reaction_time: float = 0.0


@dataclass(frozen=True)
class Actuator:
    """Optional plant model beyond p' = u (opt-in): acceleration limit and velocity noise."""

    accel_limit: float | None = None  # [m/s^2]
    noise_std: float = 0.0  # [m/s], white noise on the achieved velocity per sim step


@dataclass(frozen=True)
class Control:
    rate_hz: float
    method: str = "centralized"
    options: dict = field(default_factory=dict)  # method-specific parameters, validated later
    schedule: str | None = None  # None: cbfmix.team.resolve_schedule decides


@dataclass(frozen=True)
class Sim:
    rate_hz: float
    duration_s: float
    seed: int = 0
    actuator: Actuator = field(default_factory=Actuator)


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str
    start: np.ndarray  # (N, 2)
    start_yaw: np.ndarray  # (N,)
    shape: np.ndarray  # (N, 2) desired formation p_d
    edges: np.ndarray  # (E, 2) 0-based, each row i < j, sorted
    formation_gain: float
    safety: Safety
    human: Human | None
    extras: tuple[ExtraAgent, ...]
    control: Control
    sim: Sim
    description: str = ""
    mocap: dict = field(default_factory=dict)  # optional mocap model (noise, latency, dropouts)

    @property
    def n(self) -> int:
        return int(self.start.shape[0])

    @property
    def substeps(self) -> int:
        """Sim steps per control tick."""
        return int(round(self.sim.rate_hz / self.control.rate_hz))

    @property
    def steps(self) -> int:
        """Control ticks in a run of ``sim.duration_s``."""
        return int(round(self.sim.duration_s * self.control.rate_hz))

    def neighbours(self, i: int) -> list[int]:
        out = [int(b) for a, b in self.edges if a == i] + [int(a) for a, b in self.edges if b == i]
        return sorted(out)

    def weights(self) -> np.ndarray:
        """QP weight per robot: the human robot's priority, 1 for the others."""
        w = np.ones(self.n)
        if self.human is not None:
            w[self.human.robot] = self.human.priority
        return w


# --------------------------------------------------------------------------- validation


class _Checker:
    """Collects problems with their field paths; helpers return None on failure."""

    def __init__(self) -> None:
        self.problems: list[tuple[str, str]] = []

    def err(self, path: str, msg: str) -> None:
        self.problems.append((path, msg))

    def mapping(
        self, v: Any, path: str, allowed: set[str], required: set[str] = frozenset()
    ) -> dict | None:
        if not isinstance(v, dict):
            self.err(path, f"must be a mapping, got {_kind(v)}")
            return None
        for k in v:
            if k not in allowed:
                self.err(_join(path, str(k)), _unknown_key(k, allowed))
        for k in sorted(required):
            if k not in v:
                self.err(_join(path, k), "is required")
        return v

    def number(
        self,
        v: Any,
        path: str,
        *,
        positive: bool = False,
        nonneg: bool = False,
        integer: bool = False,
        at_most: float | None = None,
    ) -> float | None:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
            self.err(path, f"must be a number, got {_kind(v)}{_number_hint(v)}")
            return None
        try:
            x = float(v)
        except OverflowError:
            self.err(path, f"must be finite, got an integer with {len(str(v))} digits")
            return None
        if not math.isfinite(x):
            self.err(path, f"must be finite, got {v}")
            return None
        if integer and (not float(x).is_integer()):
            self.err(path, f"must be an integer, got {v}")
            return None
        if positive and x <= 0:
            self.err(path, f"must be > 0, got {v}")
            return None
        if nonneg and x < 0:
            self.err(path, f"must be >= 0, got {v}")
            return None
        if at_most is not None and x > at_most:
            self.err(path, f"must be at most {at_most:g}, got {v:g}")
            return None
        return x

    def vector(self, v: Any, path: str, length: int = 2) -> np.ndarray | None:
        if not isinstance(v, (list, tuple)) or len(v) != length:
            self.err(path, f"must be a list of {length} numbers, got {_kind(v)}")
            return None
        vals = [self.number(x, f"{path}[{k}]") for k, x in enumerate(v)]
        if any(x is None for x in vals):
            return None
        return np.array(vals, dtype=float)

    def points(self, v: Any, path: str, n: int | None = None) -> np.ndarray | None:
        if not isinstance(v, (list, tuple)) or len(v) == 0:
            self.err(path, f"must be a non-empty list of [x, y] points, got {_kind(v)}")
            return None
        if n is not None and len(v) != n:
            self.err(path, f"must have {n} points (one per robot), got {len(v)}")
            return None
        rows = [self.vector(p, f"{path}[{k}]") for k, p in enumerate(v)]
        if any(r is None for r in rows):
            return None
        return np.array(rows, dtype=float)

    def script(self, v: Any, path: str) -> VelocityScript | None:
        if v is None:
            return VelocityScript.empty()
        if not isinstance(v, list):
            self.err(path, f"must be a list of {{t, v}} legs, got {_kind(v)}")
            return None
        times: list[float] = []
        vels: list[np.ndarray] = []
        ok = True
        for k, leg in enumerate(v):
            p = f"{path}[{k}]"
            leg = self.mapping(leg, p, {"t", "v"}, {"t", "v"})
            if leg is None or "t" not in leg or "v" not in leg:
                ok = False
                continue
            t = self.number(leg["t"], f"{p}.t", nonneg=True)
            vel = self.vector(leg["v"], f"{p}.v")
            if t is None or vel is None:
                ok = False
                continue
            if times and t <= times[-1]:
                self.err(
                    f"{p}.t", f"script times must be strictly increasing ({t} after {times[-1]})"
                )
                ok = False
            times.append(t)
            vels.append(vel)
        if not ok:
            return None
        return VelocityScript(_frozen(times), _frozen(np.reshape(vels, (-1, 2))))


def _unknown_key(k: Any, allowed: set[str]) -> str:
    close = difflib.get_close_matches(str(k), sorted(allowed), n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"unknown key ({hint}allowed: {', '.join(sorted(allowed))})"


def _number_hint(v: Any) -> str:
    """Why a string that looks like a number is one anyway (YAML 1.1 reads ``1e3`` as text)."""
    if isinstance(v, str):
        try:
            float(v)
        except ValueError:
            return ""
        return " (quoted, or YAML 1.1 read it as text: write exponents like 1.0e+3)"
    return ""


def _kind(v: Any) -> str:
    if v is None:
        return "nothing"
    if isinstance(v, (bool, np.bool_)):
        return f"boolean {v}"
    if isinstance(v, numbers.Real):
        return f"number {v}"
    if isinstance(v, str):
        return f"string {v!r}"
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, (list, tuple)):
        return f"a list of {len(v)}"
    return type(v).__name__


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


TOP_KEYS = {
    "name", "description", "robots", "formation", "safety", "human", "extra_agents",
    "control", "sim", "mocap",
}  # fmt: skip


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raise :class:`ScenarioError` naming every problem."""
    source = str(path)
    try:
        size = Path(path).stat().st_size
        if size > MAX_FILE_BYTES:
            msg = f"file is {size} bytes; a scenario file may be at most {MAX_FILE_BYTES} bytes"
            raise ScenarioError(source, [("", msg)])
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(source, [("", f"cannot read file: {exc.strerror or exc}")]) from None
    except UnicodeDecodeError as exc:
        msg = f"cannot read file: not UTF-8 text ({exc.reason})"
        raise ScenarioError(source, [("", msg)]) from None
    try:
        data, duplicates = _load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ScenarioError(source, [("", f"YAML syntax error{where}: {problem}")]) from None
    except _TooBig as exc:
        raise ScenarioError(source, [("", str(exc))]) from None
    except RecursionError:
        msg = f"nested too deeply (a scenario nests at most {MAX_DEPTH} levels)"
        raise ScenarioError(source, [("", msg)]) from None
    except ValueError as exc:  # an integer of more digits than Python converts
        msg = "a number has more digits than Python reads" if "digits" in str(exc) else str(exc)
        raise ScenarioError(source, [("", f"unreadable value: {msg[:120]}")]) from None
    try:
        scn = parse_scenario(data, source)
    except ScenarioError as exc:
        raise ScenarioError(source, duplicates + exc.problems) from None
    if duplicates:
        raise ScenarioError(source, duplicates)
    return scn


class _TooBig(ValueError):
    """The YAML document nests too deeply or has too many nodes."""


def _load_yaml(text: str) -> tuple[Any, list[tuple[str, str]]]:
    """``yaml.safe_load`` that also reports keys given twice in one mapping (PyYAML keeps the last
    silently, so a second ``collision:`` would quietly replace the first), and refuses documents
    deeper than ``MAX_DEPTH`` or with more than ``MAX_NODES`` nodes before constructing them."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        dups: list[tuple[str, str]] = []
        if node is not None:
            _walk(node, dups)
        data = loader.construct_document(node) if node is not None else None
    finally:
        loader.dispose()
    return data, dups


def _walk(root: yaml.Node, dups: list[tuple[str, str]]) -> None:
    """One iterative pass over the node graph: depth and size limits, and duplicate keys."""
    stack: list[tuple[yaml.Node, str, int]] = [(root, "", 0)]
    seen: set[int] = set()
    count = 0
    while stack:
        node, path, depth = stack.pop()
        count += 1
        if count > MAX_NODES:
            raise _TooBig(f"too large: more than {MAX_NODES} YAML nodes (aliases expanded)")
        if depth > MAX_DEPTH:
            raise _TooBig(f"nested too deeply at {path or 'the top'} (at most {MAX_DEPTH} levels)")
        children: list[tuple[yaml.Node, str, int]] = []
        if isinstance(node, yaml.MappingNode):
            first: dict[str, int] = {}
            for knode, vnode in node.value:
                if knode.tag == "tag:yaml.org,2002:merge":
                    children.append((vnode, path, depth + 1))
                    continue
                key = str(knode.value)[:40] if isinstance(knode, yaml.ScalarNode) else "?"
                if isinstance(knode, yaml.ScalarNode) and id(node) not in seen:
                    line = knode.start_mark.line + 1
                    if key in first:
                        msg = f"duplicate key (line {line}; first given on line {first[key]})"
                        dups.append((_join(path, key), msg))
                    else:
                        first[key] = line
                children.append((vnode, _join(path, key), depth + 1))
        elif isinstance(node, yaml.SequenceNode):
            children = [(item, f"{path}[{k}]", depth + 1) for k, item in enumerate(node.value)]
        seen.add(id(node))
        stack.extend(reversed(children))  # depth first, in file order


def parse_scenario(data: Any, source: str = "<scenario>") -> Scenario:
    """Validate an already-parsed mapping (for example from YAML) into a :class:`Scenario`."""
    c = _Checker()
    scn = _parse(c, data, source)
    if c.problems or scn is None:
        raise ScenarioError(source, c.problems or [("", "invalid scenario")])
    return scn


def _parse(c: _Checker, data: Any, source: str) -> Scenario | None:
    """The whole document: each section by its own parser (in file order, so that the problems
    read top to bottom), then the checks across sections. A section parser reports its own
    problems and returns what it could read; the robot count N of ``robots.start`` is an
    input of the sections that number robots."""
    top = _parse_top(c, data)
    if top is None:
        return None
    name = _parse_name(c, top)
    description = _parse_description(c, top)
    # a required section left empty (``robots:`` with nothing below) goes to its parser and is
    # reported there, never skipped
    robots = _parse_robots(c, top["robots"]) if "robots" in top else _RobotsSection()
    n = robots.n
    formation = (
        _parse_formation(c, top["formation"], n) if "formation" in top else _FormationSection()
    )
    safety = _parse_safety(c, top["safety"]) if "safety" in top else None
    human = _parse_human(c, top["human"], n) if top.get("human") is not None else None
    extras = _parse_extra_agents(c, top.get("extra_agents"))
    control = _parse_control(c, top["control"]) if "control" in top else _ControlSection()
    sim = _parse_sim(c, top["sim"]) if "sim" in top else _SimSection()
    mocap = _parse_mocap(c, top.get("mocap"), n, len(extras))
    _check_across_sections(c, robots, formation, safety, human, extras, control, sim)

    if c.problems:
        return None
    start, yaw, shape, edges = robots.start, robots.start_yaw, formation.shape, formation.edges
    if (
        name is None or start is None or yaw is None or shape is None or edges is None
        or safety is None or control.control is None or sim.sim is None
    ):  # fmt: skip
        # defensive: every path above reports before this
        c.err("", "invalid scenario (a section could not be read)")
        return None
    return Scenario(
        name=name,
        source=source,
        start=_frozen(start),
        start_yaw=_frozen(yaw),
        shape=_frozen(shape),
        edges=_frozen(edges, dtype=np.int64).reshape(-1, 2),
        formation_gain=float(formation.gain),
        safety=safety,
        human=human,
        extras=extras,
        control=control.control,
        sim=sim.sim,
        description=description,
        mocap=mocap,
    )


# --- the sections as read: what a later section or a check across sections needs, even when
# another field of the same section is invalid (None: invalid or absent, already reported)


@dataclass(frozen=True)
class _RobotsSection:
    start: np.ndarray | None = None  # (N, 2)
    start_yaw: np.ndarray | None = None  # (N,)

    @property
    def n(self) -> int | None:
        """The robot count, known once ``robots.start`` is valid (whatever ``start_yaw`` is)."""
        return None if self.start is None else int(self.start.shape[0])


@dataclass(frozen=True)
class _FormationSection:
    shape: np.ndarray | None = None  # (N, 2)
    edges: np.ndarray | None = None  # (E, 2) 0-based
    gain: float = 1.0


@dataclass(frozen=True)
class _ControlSection:
    control: Control | None = None
    rate_hz: float | None = None  # on its own: a bad method must not hide a sim rate mismatch


@dataclass(frozen=True)
class _SimSection:
    sim: Sim | None = None
    rate_hz: float | None = None  # on their own, for the checks against control.rate_hz
    duration_s: float | None = None


# --- top level: name, description


REQUIRED_TOP = {"name", "robots", "formation", "safety", "control", "sim"}


def _parse_top(c: _Checker, data: Any) -> dict | None:
    """The document itself: a mapping of known sections with the required ones present."""
    if not isinstance(data, dict):
        empty = " (the file is empty)" if data is None else ""
        c.err(
            "",
            "the scenario must be a mapping with the sections name, robots, formation, safety,"
            f" control, sim; got {_kind(data)}{empty}",
        )
        return None
    return c.mapping(data, "", TOP_KEYS, REQUIRED_TOP)


def _parse_name(c: _Checker, top: dict) -> str | None:
    name = top.get("name")
    if "name" in top and (not isinstance(name, str) or not name.strip()):
        c.err("name", f"must be a non-empty string, got {_kind(name)}")
        return None
    return name.strip() if isinstance(name, str) else None


def _parse_description(c: _Checker, top: dict) -> str:
    description = top.get("description", "")
    if not isinstance(description, str):
        c.err("description", f"must be a string, got {_kind(description)}")
        return ""
    return description.strip()


# --- robots


def _parse_robots(c: _Checker, v: Any) -> _RobotsSection:
    d = c.mapping(v, "robots", {"start", "start_yaw"}, {"start"})
    if d is None:
        return _RobotsSection()
    start = _parse_start(c, d["start"]) if "start" in d else None
    n = None if start is None else start.shape[0]
    if "start_yaw" in d:
        yaw = _parse_start_yaw(c, d["start_yaw"], n)
    else:
        yaw = None if n is None else np.zeros(n)
    return _RobotsSection(start, yaw)


def _parse_start(c: _Checker, v: Any) -> np.ndarray | None:
    if isinstance(v, (list, tuple)) and len(v) > MAX_ROBOTS:
        c.err("robots.start", f"has {len(v)} robots; at most {MAX_ROBOTS} are supported")
        return None
    return c.points(v, "robots.start")


def _parse_start_yaw(c: _Checker, v: Any, n: int | None) -> np.ndarray | None:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        want = f"{n} angles (one per robot)" if n is not None else "angles (one per robot)"
        c.err("robots.start_yaw", f"must be a list of {want}, got {_kind(v)}")
        return None
    vals = [c.number(x, f"robots.start_yaw[{k}]") for k, x in enumerate(v)]
    if any(x is None for x in vals):
        return None
    return np.array(vals, dtype=float).reshape(-1)


# --- formation


def _parse_formation(c: _Checker, v: Any, n: int | None) -> _FormationSection:
    d = c.mapping(v, "formation", {"shape", "edges", "gain"}, {"shape", "edges"})
    if d is None:
        return _FormationSection()
    shape = c.points(d["shape"], "formation.shape", n) if "shape" in d else None
    gain = 1.0
    if "gain" in d:
        g = c.number(d["gain"], "formation.gain", nonneg=True)
        gain = g if g is not None else gain
    edges = _parse_edges(c, d["edges"], "formation.edges", n) if "edges" in d else None
    return _FormationSection(shape, edges, gain)


def _parse_edges(c: _Checker, v: Any, path: str, n: int | None) -> np.ndarray | None:
    if not isinstance(v, list):
        c.err(path, f"must be a list of [i, j] robot pairs, got {_kind(v)}")
        return None
    out: list[tuple[int, int]] = []
    seen: dict[tuple[int, int], int] = {}
    ok = True
    for k, e in enumerate(v):
        p = f"{path}[{k}]"
        if not isinstance(e, (list, tuple)) or len(e) != 2:
            c.err(p, f"must be a pair [i, j] of robot numbers, got {_kind(e)}")
            ok = False
            continue
        ij = []
        for q, x in enumerate(e):
            num = c.number(x, f"{p}[{q}]", integer=True)
            if num is None:
                ok = False
                continue
            if n is not None and not (1 <= num <= n):
                c.err(f"{p}[{q}]", f"robot {int(num)} does not exist (robots are 1..{n})")
                ok = False
                continue
            ij.append(int(num) - 1)
        if len(ij) != 2:
            continue
        i, j = ij
        if i == j:
            c.err(p, f"self-loop: robot {i + 1} connected to itself")
            ok = False
            continue
        key = (min(i, j), max(i, j))
        if key in seen:
            c.err(p, f"duplicate edge {key[0] + 1}-{key[1] + 1} (already {path}[{seen[key]}])")
            ok = False
            continue
        seen[key] = k
        out.append(key)
    if not ok:
        return None
    return np.array(sorted(out), dtype=np.int64).reshape(-1, 2)


# --- safety


SAFETY_KEYS = {
    "alpha", "communication", "collision", "arena", "wedge", "obstacles", "max_speed",
    "tolerance", "margin", "sampled_data", "reaction_time",
}  # fmt: skip


def _parse_safety(c: _Checker, v: Any) -> Safety | None:
    """``safety``: every constraint family by its sub-parser; ``None`` when anything in the
    section is invalid (every problem reported)."""
    d = c.mapping(v, "safety", SAFETY_KEYS, {"alpha"})
    if d is None:
        return None
    n_before = len(c.problems)
    alpha = c.number(d["alpha"], "safety.alpha", positive=True) if "alpha" in d else None
    cm = None
    if d.get("communication") is not None:
        cm = _parse_communication(c, d["communication"])
    oa, pairs = None, "edges"
    if d.get("collision") is not None:
        oa, pairs = _parse_collision(c, d["collision"])
    if cm is not None and oa is not None and cm <= oa:
        c.err(
            "safety.communication.radius",
            f"must be strictly above the collision radius ({oa}), got {cm}",
        )
    arena = _parse_arena(c, d["arena"]) if d.get("arena") is not None else None
    wedge = _parse_wedge(c, d["wedge"]) if d.get("wedge") is not None else None
    obstacles = _parse_obstacles(c, d["obstacles"]) if d.get("obstacles") is not None else ()
    max_speed = None
    if d.get("max_speed") is not None:
        max_speed = c.number(d["max_speed"], "safety.max_speed", positive=True)
    margin = 0.0
    if "margin" in d:
        m = c.number(d["margin"], "safety.margin", nonneg=True)
        margin = m if m is not None else margin
    sampled = _parse_sampled_data(c, d["sampled_data"]) if "sampled_data" in d else "exact"
    reaction = 0.0
    if "reaction_time" in d:
        r = c.number(d["reaction_time"], "safety.reaction_time", nonneg=True)
        reaction = r if r is not None else reaction
    tol = _parse_tolerance(c, d, _barrier_scales(oa, cm, obstacles, arena, wedge))
    if alpha is None or len(c.problems) > n_before:
        return None
    return Safety(
        alpha=alpha,
        cm_radius=cm,
        oa_radius=oa,
        oa_pairs=pairs,
        arena=arena,
        wedge=wedge,
        obstacles=obstacles,
        max_speed=max_speed,
        tolerance=tol,
        margin=margin,
        sampled_data=sampled,
        reaction_time=reaction,
    )


def _radius_section(c: _Checker, v: Any, path: str, extra_keys: set[str]) -> dict | None:
    d = c.mapping(v, path, {"radius"} | extra_keys, {"radius"})
    if d is None or "radius" not in d:
        return None
    r = c.number(d["radius"], f"{path}.radius", positive=True)
    if r is None:
        return None
    return {**d, "radius": r}


def _parse_communication(c: _Checker, v: Any) -> float | None:
    """``safety.communication``: its radius [m]."""
    s = _radius_section(c, v, "safety.communication", set())
    return s["radius"] if s else None


def _parse_collision(c: _Checker, v: Any) -> tuple[float | None, str]:
    """``safety.collision``: its radius [m] (None if invalid) and the pairs it covers."""
    s = _radius_section(c, v, "safety.collision", {"pairs"})
    oa = s["radius"] if s else None
    pairs = "edges"
    if isinstance(v, dict) and "pairs" in v:
        if isinstance(v["pairs"], str) and v["pairs"] in ("edges", "all"):
            pairs = v["pairs"]
        else:
            c.err("safety.collision.pairs", f"must be 'edges' or 'all', got {_kind(v['pairs'])}")
    return oa, pairs


def _parse_arena(c: _Checker, v: Any) -> Arena | None:
    a = c.mapping(v, "safety.arena", {"x", "y"}, {"x", "y"})
    if a is None or "x" not in a or "y" not in a:
        return None
    xs = c.vector(a["x"], "safety.arena.x")
    ys = c.vector(a["y"], "safety.arena.y")
    for nm, lim in (("x", xs), ("y", ys)):
        if lim is not None and lim[0] >= lim[1]:
            c.err(f"safety.arena.{nm}", f"min must be below max, got [{lim[0]}, {lim[1]}]")
    if xs is None or ys is None or xs[0] >= xs[1] or ys[0] >= ys[1]:
        return None
    return Arena(float(xs[0]), float(xs[1]), float(ys[0]), float(ys[1]))


def _parse_wedge(c: _Checker, v: Any) -> Wedge | None:
    w = c.mapping(v, "safety.wedge", {"slope", "offset"}, {"slope", "offset"})
    if w is None or "slope" not in w or "offset" not in w:
        return None
    k = c.number(w["slope"], "safety.wedge.slope")
    off = c.number(w["offset"], "safety.wedge.offset", positive=True)
    if k is None or off is None:
        return None
    return Wedge(k, off)


def _parse_obstacles(c: _Checker, v: Any) -> tuple[Obstacle, ...]:
    if not isinstance(v, list):
        c.err("safety.obstacles", f"must be a list of {{center, radius}}, got {_kind(v)}")
        return ()
    obstacles = (_parse_obstacle(c, o, f"safety.obstacles[{k}]") for k, o in enumerate(v))
    return tuple(o for o in obstacles if o is not None)


def _parse_obstacle(c: _Checker, v: Any, path: str) -> Obstacle | None:
    s = _radius_section(c, v, path, {"center"})
    if not isinstance(v, dict):
        return None
    if "center" not in v:
        c.err(f"{path}.center", "is required")
        return None
    cen = c.vector(v["center"], f"{path}.center")
    if cen is None or s is None:
        return None
    return Obstacle(_frozen(cen), s["radius"])


def _parse_sampled_data(c: _Checker, v: Any) -> str:
    if v is False:  # YAML 1.1 reads a bare `off` as the boolean false
        v = "off"
    if isinstance(v, str) and v in SAMPLED_DATA:
        return v
    c.err("safety.sampled_data", f"must be 'exact' or 'off', got {_kind(v)}")
    return "exact"


def _barrier_scales(
    oa: float | None,
    cm: float | None,
    obstacles: tuple[Obstacle, ...],
    arena: Arena | None,
    wedge: Wedge | None,
) -> list[tuple[float, str]]:
    """Each barrier's natural size in its h units, with what it is (for the tolerance bound)."""
    scales = [(r * r, f"{name} radius^2") for r, name in ((oa, "collision"), (cm, "communication"))
              if r is not None]  # fmt: skip
    scales += [(o.radius * o.radius, "obstacle radius^2") for o in obstacles]
    if arena is not None:
        half = 0.5 * min(arena.x_max - arena.x_min, arena.y_max - arena.y_min)
        scales.append((half, "arena half-width"))
    if wedge is not None:
        scales.append((wedge.offset, "wedge offset"))
    return scales


def _parse_tolerance(c: _Checker, d: dict, scales: list[tuple[float, str]]) -> float:
    """``safety.tolerance`` (``d`` is the safety section): at most TOLERANCE_SHARE x the
    smallest barrier scale, so that it cannot hide a violation; the default is cut to that."""
    tol = 0.01
    if "tolerance" in d:
        t = c.number(d["tolerance"], "safety.tolerance", nonneg=True)
        tol = t if t is not None else tol
    if scales:
        scale, what = min(scales)
        if "tolerance" not in d:  # the default, never more than the bound allows
            tol = min(tol, TOLERANCE_SHARE * scale)
        elif tol > TOLERANCE_SHARE * scale:
            c.err(
                "safety.tolerance",
                f"must be at most {TOLERANCE_SHARE:g} x the smallest barrier scale ({what} ="
                f" {scale:g}), so that it cannot hide a violation; got {tol:g}",
            )
    return tol


# --- human


HUMAN_KEYS = {"robot", "gain", "nominal_gain", "priority", "input"}
KEYBOARD_KEYS = {"forward", "backward", "lateral", "hold_s", "rate_hz"}


def _parse_human(c: _Checker, v: Any, n: int | None) -> Human | None:
    d = c.mapping(v, "human", HUMAN_KEYS, {"robot"})
    if d is None or "robot" not in d:
        return None
    n_before = len(c.problems)
    robot = c.number(d["robot"], "human.robot", integer=True)
    if robot is not None and n is not None and not (1 <= robot <= n):
        c.err("human.robot", f"robot {int(robot)} does not exist (robots are 1..{n})")
    gain = c.number(d.get("gain", 1.0), "human.gain")
    ngain = c.number(d.get("nominal_gain", 1.0), "human.nominal_gain")
    prio = c.number(d.get("priority", 1.0), "human.priority", positive=True)
    script, keyboard, gamepad = _parse_human_input(c, d.get("input"))
    if len(c.problems) > n_before or robot is None:
        return None
    return Human(int(robot) - 1, gain, ngain, prio, script, keyboard, gamepad)


def _parse_human_input(
    c: _Checker, v: Any
) -> tuple[VelocityScript, Keyboard | None, Gamepad | None]:
    """``human.input``: the script (empty when none), the keyboard and the gamepad, if given."""
    script, keyboard, gamepad = VelocityScript.empty(), None, None
    if v is None or c.mapping(v, "human.input", {"script", "keyboard", "gamepad"}) is None:
        return script, keyboard, gamepad
    if "gamepad" in v:
        gamepad = _parse_gamepad(c, v["gamepad"], "human.input.gamepad")
    if "script" in v:
        script = c.script(v["script"], "human.input.script") or script
    if "keyboard" in v:
        keyboard = _parse_keyboard(c, v["keyboard"])
    return script, keyboard, gamepad


def _parse_keyboard(c: _Checker, v: Any) -> Keyboard | None:
    kb = c.mapping(v, "human.input.keyboard", KEYBOARD_KEYS)
    if kb is None:
        return None
    vals = {
        k: c.number(kb[k], f"human.input.keyboard.{k}", positive=True)
        for k in kb
        if k in KEYBOARD_KEYS
    }
    if any(x is None for x in vals.values()):
        return None
    return Keyboard(**vals)


def _parse_gamepad(c: _Checker, v: Any, path: str) -> Gamepad | None:
    d = c.mapping(v, path, GAMEPAD_KEYS, {"device"})
    if d is None:
        return None
    n_before = len(c.problems)
    dev = d.get("device")
    if "device" in d and (not isinstance(dev, str) or not dev.strip()):
        c.err(f"{path}.device", f"must be a device path or name, got {_kind(dev)}")
    out: dict[str, Any] = {}
    for k, prefixes in (("axis_x", ("ABS_",)), ("axis_y", ("ABS_",)),
                        ("deadman_button", ("BTN_", "KEY_"))):  # fmt: skip
        if k not in d:
            continue
        x = d[k]
        if isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 0x300:
            out[k] = int(x)
        elif isinstance(x, str) and x.startswith(prefixes) and x[len(x.split("_")[0]) + 1 :]:
            out[k] = x
        else:
            c.err(
                f"{path}.{k}",
                f"must be an evdev code name ({' or '.join(p + '...' for p in prefixes)}) or"
                f" number, got {_kind(x)}",
            )
    for k in ("invert_x", "invert_y"):
        if k in d:
            if isinstance(d[k], bool):
                out[k] = d[k]
            else:
                c.err(f"{path}.{k}", f"must be true or false, got {_kind(d[k])}")
    for k in ("max_speed", "rate_hz", "lost_s"):
        if k in d:
            out[k] = c.number(d[k], f"{path}.{k}", positive=True)
    if "dead_zone" in d:
        dz = c.number(d["dead_zone"], f"{path}.dead_zone", nonneg=True)
        if dz is not None and dz >= 1:
            c.err(f"{path}.dead_zone", f"must be below 1 (a fraction of the half range), got {dz}")
        out["dead_zone"] = dz
    if out.get("axis_x", "ABS_Y") == out.get("axis_y", "ABS_X"):
        c.err(f"{path}.axis_y", "must differ from axis_x")
    if len(c.problems) > n_before or not isinstance(dev, str):
        return None
    return Gamepad(device=dev.strip(), **out)


# --- extra agents


def _parse_extra_agents(c: _Checker, v: Any) -> tuple[ExtraAgent, ...]:
    """``extra_agents``: the valid agents (each invalid one is reported)."""
    if v is None:
        return ()
    if not isinstance(v, list):
        c.err("extra_agents", f"must be a list of agents, got {_kind(v)}")
        return ()
    agents = (_parse_extra(c, e, f"extra_agents[{k}]") for k, e in enumerate(v))
    return tuple(a for a in agents if a is not None)


def _parse_extra(c: _Checker, v: Any, path: str) -> ExtraAgent | None:
    d = c.mapping(
        v, path, {"start", "radius", "max_speed", "script"}, {"start", "radius", "max_speed"}
    )
    if d is None:
        return None
    n_before = len(c.problems)
    start = c.vector(d["start"], f"{path}.start") if "start" in d else None
    r = c.number(d["radius"], f"{path}.radius", positive=True) if "radius" in d else None
    ms = None
    if "max_speed" in d:
        ms = c.vector(d["max_speed"], f"{path}.max_speed")
        if ms is not None and (ms < 0).any():
            c.err(f"{path}.max_speed", f"bounds must be >= 0, got {ms.tolist()}")
    script = c.script(d.get("script"), f"{path}.script")
    if script is not None and ms is not None and (script.max_abs > ms + 1e-12).any():
        c.err(
            f"{path}.script",
            f"moves faster ({script.max_abs.tolist()}) than its max_speed bound {ms.tolist()}:"
            " the robust barrier term would not hold",
        )
    if len(c.problems) > n_before or start is None or r is None or ms is None or script is None:
        return None
    return ExtraAgent(_frozen(start), r, _frozen(ms), script)


# --- control


CONTROL_KEYS = {"rate_hz", "method", "schedule", "iterations", "tol", "rho", "certify", "options"}


def _parse_control(c: _Checker, v: Any) -> _ControlSection:
    d = c.mapping(v, "control", CONTROL_KEYS, {"rate_hz"})
    if d is None:
        return _ControlSection()
    rate = (
        c.number(d.get("rate_hz"), "control.rate_hz", positive=True, at_most=MAX_CONTROL_HZ)
        if "rate_hz" in d
        else None
    )
    method = d.get("method", "centralized")
    if not isinstance(method, str) or method not in METHODS:
        c.err("control.method", f"must be one of {', '.join(METHODS)}, got {_kind(method)}")
        method = None
    schedule = d.get("schedule")
    if "schedule" in d and schedule not in SCHEDULES:
        c.err("control.schedule", f"must be one of {', '.join(SCHEDULES)}, got {_kind(schedule)}")
        schedule = None
    opts = _control_options(c, d, method)
    if rate is None or method is None:
        return _ControlSection(rate_hz=rate)
    if schedule == "pipelined" and "iterations" in opts:
        c.err(
            "control.iterations",
            "is the lockstep schedule's rounds per tick; the pipelined schedule runs one"
            " iteration per tick (drop it, or set control.schedule: lockstep)",
        )
    control = Control(rate_hz=rate, method=method, options=opts, schedule=schedule)
    return _ControlSection(control, rate)


def _control_options(c: _Checker, ctl: dict, method: str | None) -> dict:
    """``control``'s method parameters (``iterations``, ``tol``, ``rho``, ``certify`` and the
    ``options`` mapping), each checked by the method registry
    (:func:`cbfmix.core.distributed.registry.check_option`, where every option's type and
    bounds live): for a distributed ``control.method`` its own options, for ``centralized``
    any distributed method's (they apply to whichever method a run selects)."""
    opts: dict = {}
    given: list[tuple[str, str, Any]] = [
        (k, f"control.{k}", ctl[k]) for k in ("iterations", "tol", "rho", "certify") if k in ctl
    ]
    if "options" in ctl:
        if not isinstance(ctl["options"], dict):
            c.err("control.options", f"must be a mapping, got {_kind(ctl['options'])}")
        else:
            given += [(k, f"control.options.{k}", v) for k, v in ctl["options"].items()]
    target = method if method in registry.METHODS else None
    for key, path, value in given:
        try:
            opts[key] = registry.check_option(target, key, value)
        except registry.OptionError as exc:
            c.err(path if exc.name == key else f"control.options.{exc.name}", exc.message)
    return opts


# --- sim


def _parse_sim(c: _Checker, v: Any) -> _SimSection:
    d = c.mapping(
        v, "sim", {"rate_hz", "duration_s", "seed", "actuator"}, {"rate_hz", "duration_s"}
    )
    if d is None:
        return _SimSection()
    rate = (
        c.number(d.get("rate_hz"), "sim.rate_hz", positive=True, at_most=MAX_SIM_HZ)
        if "rate_hz" in d
        else None
    )
    dur = (
        c.number(d.get("duration_s"), "sim.duration_s", positive=True, at_most=MAX_DURATION_S)
        if "duration_s" in d
        else None
    )
    seed = 0
    if "seed" in d:
        s = c.number(d["seed"], "sim.seed", nonneg=True, integer=True, at_most=MAX_SEED)
        seed = int(s) if s is not None else 0
    act = Actuator()
    if "actuator" in d:
        act = _parse_actuator(c, d["actuator"]) or act
    if rate is None or dur is None:
        return _SimSection(rate_hz=rate, duration_s=dur)
    return _SimSection(Sim(rate_hz=rate, duration_s=dur, seed=seed, actuator=act), rate, dur)


def _parse_actuator(c: _Checker, v: Any) -> Actuator | None:
    d = c.mapping(v, "sim.actuator", {"accel_limit", "noise_std"})
    if d is None:
        return None
    acc = (
        c.number(d["accel_limit"], "sim.actuator.accel_limit", positive=True)
        if "accel_limit" in d
        else None
    )
    noise = c.number(d.get("noise_std", 0.0), "sim.actuator.noise_std", nonneg=True)
    return Actuator(acc, noise or 0.0)


# --- mocap


MOCAP_SOURCES = ("sim", "qualisys", "ros2")
QUALISYS_KEYS = {"host", "port", "version", "bodies", "extras", "timeout_s"}


def _parse_mocap(c: _Checker, v: Any, n: int | None, m: int) -> dict:
    """``mocap`` (checked, kept as a plain mapping: ``cbfmix mocap`` reads it); ``m`` is the
    number of extra agents."""
    if v is None:
        return {}
    if not isinstance(v, dict):
        c.err("mocap", f"must be a mapping, got {_kind(v)}")
        return {}
    _check_mocap(c, v, n, m)
    return dict(v)


def _check_mocap(c: _Checker, d: dict, n: int | None, m: int) -> None:
    allowed: dict[str, Callable[[Any, str], Any]] = {
        "rate_hz": lambda x, p: c.number(x, p, positive=True),
        "noise_std": lambda x, p: c.number(x, p, nonneg=True),
        "latency_s": lambda x, p: c.number(x, p, nonneg=True),
        "dropout": lambda x, p: c.number(x, p, nonneg=True),
        "source": lambda x, p: (
            None
            if isinstance(x, str) and x in MOCAP_SOURCES
            else c.err(p, f"must be one of {', '.join(MOCAP_SOURCES)}, got {_kind(x)}")
        ),
        "qualisys": lambda x, p: _check_qualisys(c, x, p, n, m),
        "ros2": lambda x, p: _check_ros2_poses(c, x, p, n, m),
    }
    for k, val in d.items():
        if k not in allowed:
            c.err(f"mocap.{k}", _unknown_key(k, set(allowed)))
        else:
            allowed[k](val, f"mocap.{k}")
    dropout = d.get("dropout")
    if isinstance(dropout, numbers.Real) and not isinstance(dropout, bool) and dropout >= 1:
        c.err("mocap.dropout", f"must be a probability below 1, got {d['dropout']}")
    src = d.get("source")
    if src in ("qualisys", "ros2") and src not in d:
        c.err(f"mocap.{src}", f"is required when mocap.source is {src}")


def _check_id_map(c: _Checker, v: Any, path: str, count: int | None, what: str, value: str) -> None:
    """A mapping {id: non-empty string} with exactly the ids 1..count (robots or extras)."""
    if not isinstance(v, dict):
        c.err(path, f"must be a mapping {{{what} id: {value}}}, got {_kind(v)}")
        return
    seen: dict[str, Any] = {}
    for k, name in v.items():
        p = f"{path}.{k}"
        if isinstance(k, bool) or not isinstance(k, int):
            c.err(p, f"keys must be {what} ids (integers), got {_kind(k)}")
            continue
        if count is not None and not 1 <= k <= count:
            c.err(p, f"{what} {k} does not exist ({what}s are 1..{count})")
        if not isinstance(name, str) or not name.strip():
            c.err(p, f"must be a non-empty string ({value}), got {_kind(name)}")
            continue
        if name in seen:
            c.err(p, f"{value} {name!r} is already used by {what} {seen[name]}")
        seen[name] = k
    if count is not None:
        missing = [i for i in range(1, count + 1) if i not in v]
        if missing:
            c.err(path, f"every {what} needs one; missing {', '.join(map(str, missing))}")


def _check_qualisys(c: _Checker, v: Any, path: str, n: int | None, m: int) -> None:
    d = c.mapping(v, path, QUALISYS_KEYS, {"host", "bodies"})
    if d is None:
        return
    host = d.get("host")
    if "host" in d and (not isinstance(host, str) or not host.strip()):
        c.err(f"{path}.host", f"must be a host name or address, got {_kind(host)}")
    if "port" in d:
        port = c.number(d["port"], f"{path}.port", integer=True)
        if port is not None and not 1 <= port <= 65535:
            c.err(f"{path}.port", f"must be a TCP port (1..65535), got {d['port']}")
    ver = d.get("version", "1.25")
    if not isinstance(ver, str) or not all(p.isdigit() for p in ver.split(".")):
        c.err(
            f"{path}.version",
            f'must be an RT protocol version string like "1.25", got {_kind(ver)}',
        )
    if "timeout_s" in d:
        c.number(d["timeout_s"], f"{path}.timeout_s", positive=True)
    if "bodies" in d:
        _check_id_map(c, d["bodies"], f"{path}.bodies", n, "robot", "6DOF body name")
    if m or "extras" in d:
        _check_id_map(c, d.get("extras", {}), f"{path}.extras", m, "extra agent", "6DOF body name")


def _check_ros2_poses(c: _Checker, v: Any, path: str, n: int | None, m: int) -> None:
    d = c.mapping(v, path, {"poses", "extras"}, {"poses"})
    if d is None:
        return
    bad = set("*$?#") | {" "}
    for sec, count, what in (("poses", n, "robot"), ("extras", m, "extra agent")):
        if sec not in d and not (sec == "extras" and m):
            continue
        sub = d.get(sec, {})
        _check_id_map(c, sub, f"{path}.{sec}", count, what, "Zenoh key of a PoseStamped topic")
        if isinstance(sub, dict):
            for k, key in sub.items():
                if isinstance(key, str) and (
                    any(ch in bad for ch in key) or key.startswith("/") or key.endswith("/")
                ):
                    c.err(
                        f"{path}.{sec}.{k}",
                        f"must be a plain Zenoh key (no wildcards, no"
                        f" leading or trailing /), got {key!r}",
                    )


# --- across sections


def _check_across_sections(
    c: _Checker,
    robots: _RobotsSection,
    formation: _FormationSection,
    safety: Safety | None,
    human: Human | None,
    extras: tuple[ExtraAgent, ...],
    control: _ControlSection,
    sim: _SimSection,
) -> None:
    """The checks that need more than one section, on what each section could read: the sim
    rate and duration against the control rate, the speed box a human needs, the reaction time
    against the control period, and the start positions against the barriers. (Counts against
    N, ``robots.start``'s length, are made by the section parsers that number robots:
    formation, human, mocap.)"""
    _check_timing(c, control.rate_hz, sim.rate_hz, sim.duration_s)
    _check_human_speed_box(c, safety, human)
    if safety is not None and control.rate_hz is not None:
        _check_reaction_time(c, safety, control.rate_hz, extras)
    if robots.start is not None and safety is not None:
        _check_start(c, robots.start, formation.edges, safety, extras)


def _check_human_speed_box(c: _Checker, safety: Safety | None, human: Human | None) -> None:
    """A human with communication rows needs a speed box under the sampled-data rows.

    A CM row is concave in the positions: under the zero-order hold a fast enough tangential
    command crosses it whatever the row constant, and the sampled-data rows bound that term
    by the speed box (docs/safety-filter.md, "Sampled-data rows"). Without a box nothing
    bounds what the human may command, so such a scenario is refused rather than run unsafe.
    """
    if human is None or safety is None or safety.cm_radius is None:
        return
    if safety.sampled_data == "exact" and safety.max_speed is None:
        c.err(
            "safety.max_speed",
            "is required with a human and safety.communication: the sampled-data rows bound"
            " the hold's second-order term by the speed box, and nothing else bounds the"
            " human's command; set the robots' top speed, or safety.sampled_data: off for"
            " continuous-time rows",
        )


def _check_reaction_time(
    c: _Checker, safety: Safety, rate_hz: float, extras: tuple[ExtraAgent, ...]
) -> None:
    """``safety.reaction_time`` checked against the control period (default 0).

    With a time above zero the extra-agent rows hold when a command starts up to that long
    into its period (:func:`cbfmix.core.barriers.extra_reaction_b`). A command that lands a
    whole period late never applies, so no row can hold against a moving agent then: the time
    must be below one period. The bound uses the speed box (how far the robot moves in a
    period) and the sampled-data rows, so a time above zero needs both. The default 0 keeps
    the rows that assume a command applies from its pose's instant; a cornered robot that cannot
    keep the margin falls back to them (docs/safety-filter.md, "Late commands and the extra
    agent", has the measurements; S11 ships with 0.01). The time bounds the
    extra-agent rows only: without extra agents it would change nothing, and a reader would
    take it for a margin on every row, so it is refused (unless the extra agents themselves
    failed to parse, which has its own message).
    """
    period = 1.0 / rate_hz
    t = safety.reaction_time
    if t >= period:
        c.err(
            "safety.reaction_time",
            f"must be below one control period ({period:g} s at control.rate_hz {rate_hz:g}):"
            f" a command that lands a period late never applies, got {t:g}",
        )
    elif t > 0.0 and not extras:
        if not any(p == "extra_agents" or p.startswith("extra_agents[") for p, _ in c.problems):
            c.err(
                "safety.reaction_time",
                f"has no effect without extra_agents (it is the extra-agent rows' allowance"
                f" for late commands; every other row assumes commands apply at once), got"
                f" {t:g}; remove it or set 0",
            )
    elif t > 0.0 and not (safety.sampled_data == "exact" and safety.max_speed is not None):
        c.err(
            "safety.reaction_time",
            f"needs safety.max_speed and safety.sampled_data: exact (the bound on a late"
            f" command uses the speed box and the sampled-data rows), got {t:g}; set 0 for"
            f" rows that assume commands apply at once",
        )


def _check_timing(
    c: _Checker, control_rate: float | None, sim_rate: float | None, duration: float | None
) -> None:
    """The plant steps a whole number of times per control tick; a run has at least one."""
    if control_rate is None:
        return
    if sim_rate is not None:
        ratio = sim_rate / control_rate
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            c.err(
                "sim.rate_hz",
                f"must be an integer multiple of control.rate_hz ({control_rate:g}),"
                f" got {sim_rate:g}",
            )
    if duration is not None and duration * control_rate < 1 - 1e-9:
        c.err(
            "sim.duration_s",
            "must cover at least one control tick"
            f" (1/control.rate_hz = {1 / control_rate:g} s), got {duration:g}",
        )


def _check_start(
    c: _Checker,
    start: np.ndarray,
    edges: np.ndarray | None,
    safety: Safety,
    extras: tuple[ExtraAgent, ...],
) -> None:
    """Start positions where a barrier row would have no gradient (same spot: < SAME_SPOT_M)."""
    if safety.oa_radius is not None:
        if safety.oa_pairs == "all":
            pairs = _close_pairs(start)
        else:
            e = np.zeros((0, 2), np.int64) if edges is None else np.asarray(edges).reshape(-1, 2)
            d = np.linalg.norm(start[e[:, 0]] - start[e[:, 1]], axis=1)
            pairs = [(int(a), int(b)) for (a, b), x in zip(e, d, strict=True) if x < SAME_SPOT_M]
        first: dict[int, int] = {}  # report each robot once, against the lowest-numbered partner
        for i, j in sorted(pairs):
            first.setdefault(j, i)
        for j, i in sorted(first.items()):
            c.err(
                f"robots.start[{j}]",
                f"robots {i + 1} and {j + 1} start in the same spot while collision avoidance"
                f" is on for this pair (pairs: {safety.oa_pairs}; the barrier would have no"
                " gradient)",
            )
    for k, ob in enumerate(safety.obstacles):
        d = np.linalg.norm(start - ob.center, axis=1)
        for i in np.flatnonzero(d < SAME_SPOT_M):
            c.err(
                f"robots.start[{i}]",
                f"robot {i + 1} starts at the centre of safety.obstacles[{k}]"
                " (the barrier would have no gradient)",
            )
    for k, ex in enumerate(extras):
        d = np.linalg.norm(start - ex.start, axis=1)
        for i in np.flatnonzero(d < SAME_SPOT_M):
            c.err(
                f"extra_agents[{k}].start",
                f"extra agent {k + 1} starts in the same spot as robot {i + 1}"
                " (the barrier would have no gradient)",
            )


def _close_pairs(p: np.ndarray) -> list[tuple[int, int]]:
    """All pairs i < j closer than SAME_SPOT_M, without an O(N^2) Python loop."""
    n = p.shape[0]
    if n < 2:
        return []
    if n <= 256:
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
        ii, jj = np.nonzero(np.triu(d < SAME_SPOT_M, k=1))
        return list(zip(ii.tolist(), jj.tolist(), strict=True))
    from scipy.spatial import cKDTree

    cand = cKDTree(p).query_pairs(SAME_SPOT_M, output_type="ndarray")
    keep = np.linalg.norm(p[cand[:, 0]] - p[cand[:, 1]], axis=1) < SAME_SPOT_M
    return sorted((int(min(a, b)), int(max(a, b))) for a, b in cand[keep])
