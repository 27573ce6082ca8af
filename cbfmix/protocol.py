"""The wire protocol: every Zenoh key expression and msgpack payload schema lives here.

Processes never format a key string themselves; they ask :class:`Keys`. Payloads are msgpack
maps with a schema version ``v``, the sender ``id`` (or ``src``), a per-sender sequence number
``seq`` and a ``stamp`` [s]. :func:`decode` validates a payload against its key: anything that
does not decode or validate (wrong version, missing field, wrong type, NaN, a robot id that is
not in the scenario, a sender publishing for another robot's id) raises :class:`ProtocolError`,
and the receiver drops it and counts it (:class:`DropCounter`). See docs/protocol.md.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack

from cbfmix.errors import CbfmixError

VERSION = 1
DEFAULT_NAMESPACE = "cbfmix"
MAX_PAYLOAD = 1 << 16  # bytes; every message we send is far smaller


CMD_WINDOW_PERIODS = 1.0  # a command applies for this many control periods from its stamp
STAMP_EPS = 1e-9  # [s] stamps and sim times are sums of k / rate: equal up to rounding


def command_applies(age, window: float):
    """Whether a command whose pose stamp is ``age`` seconds old (source time) may be applied:
    ``0 <= age < window``, up to :data:`STAMP_EPS` (scalars or numpy arrays; NaN: no).

    The window is the command's own control period by default (``CMD_WINDOW_PERIODS``): within
    a period every robot applies either zero (its command not there yet) or its command of that
    period, never one of an earlier tick, which the certificate does not cover
    (docs/distributed.md, "Command latency")."""
    return (age >= -STAMP_EPS) & (age < window - STAMP_EPS)


class ProtocolError(CbfmixError):
    """A payload or key that does not validate; ``reason`` is a short counter label."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


# ------------------------------------------------------------------ keys


class Keys:
    """Key expressions under one namespace. Robot ids on the wire are 1-based, as in files."""

    KINDS = ("pose", "cmd", "human", "extra", "state", "solver", "solvers", "telemetry",
             "truth", "clock", "frame", "control", "alive")  # fmt: skip

    def __init__(self, namespace: str = DEFAULT_NAMESPACE):
        if not namespace or any(c in namespace for c in "*$?#") or namespace.endswith("/"):
            raise ProtocolError("bad namespace", repr(namespace))
        self.ns = namespace

    def pose(self, rid: int | str) -> str:
        return f"{self.ns}/robot/{rid}/pose"

    def cmd(self, rid: int | str) -> str:
        return f"{self.ns}/robot/{rid}/cmd"

    def human(self, rid: int | str) -> str:
        return f"{self.ns}/human/{rid}/cmd"

    def extra(self, k: int | str) -> str:
        return f"{self.ns}/extra/{k}/pose"

    def state(self, rid: int | str) -> str:
        """Agent -> neighbours: the position sample it uses for a tick."""
        return f"{self.ns}/agent/{rid}/state"

    def solver(self, src: int | str, dst: int | str) -> str:
        """Per-round solver message from agent ``src`` to its neighbour ``dst``."""
        return f"{self.ns}/agent/{src}/to/{dst}/solver"

    def solvers(self, src: int | str, dsts) -> str:
        """One tick's solver messages of agent ``src`` to several neighbours in one
        publication (the pipelined schedule): ``agent/{src}/to/{d1}/.../{dk}/solvers`` with the
        destinations ascending; each destination's inbox matches it."""
        return f"{self.ns}/agent/{src}/to/{'/'.join(str(d) for d in dsts)}/solvers"

    def telemetry(self, rid: int | str) -> str:
        return f"{self.ns}/agent/{rid}/telemetry"

    def inbox(self, rid: int | str) -> str:
        """Everything addressed to agent ``rid`` under ``agent/*/to/``: its solver messages
        (``solver(*, rid)``), a message for several destinations ``agent/{src}/to/{d1}/.../{dk}/
        {kind}`` that lists ``rid``, and its own :meth:`wake` and :meth:`forward` keys."""
        return f"{self.ns}/agent/*/to/**/{rid}/**"

    def host_inbox(self) -> str:
        """Everything under ``agent/*/to/``: the inbox of a process that hosts several agents
        (it routes each message to the hosted destinations: cbfmix.agent.main.ZenohAgent)."""
        return f"{self.ns}/agent/*/to/**"

    def wake(self, rid: int | str) -> str:
        """Session-local only: agent ``rid``'s timer wakes its own loop (empty payload; on the
        pipelined schedule the timer puts on :meth:`frame` instead, which that loop blocks on)."""
        return f"{self.ns}/agent/{rid}/to/{rid}/wake"

    def forward(self, rid: int | str) -> str:
        """Session-local only, lockstep: agent ``rid`` moves a sample of another key into its
        inbox (the original key in the attachment)."""
        return f"{self.ns}/agent/{rid}/to/{rid}/forward"

    def truth(self) -> str:
        """Simulator ground truth (all robots and extra agents in one message)."""
        return f"{self.ns}/sim/truth"

    def clock(self) -> str:
        """Control-tick clock published by the mocap bridge: every agent starts tick k on it."""
        return f"{self.ns}/clock"

    def frame(self) -> str:
        """Mocap bridge -> agents on the pipelined schedule: one message per control tick with
        every pose of the frame the tick uses (and the extra agents): one delivery per agent
        and tick instead of one per neighbour plus the clock."""
        return f"{self.ns}/mocap/frame"

    def control(self) -> str:
        """Launcher -> processes: run control (start, stop)."""
        return f"{self.ns}/control"

    def alive(self, kind: str, pid: int | str) -> str:
        return f"{self.ns}/alive/{kind}/{pid}"

    def parse(self, key: str) -> tuple[str, tuple[int, ...]]:
        """(kind, ids) of a key of this namespace; ProtocolError for anything else."""
        prefix = self.ns + "/"
        if not key.startswith(prefix):
            raise ProtocolError("foreign key", key)
        parts = key[len(prefix) :].split("/")
        try:
            match parts:
                case ["robot", rid, "pose"]:
                    return "pose", (int(rid),)
                case ["robot", rid, "cmd"]:
                    return "cmd", (int(rid),)
                case ["human", rid, "cmd"]:
                    return "human", (int(rid),)
                case ["extra", k, "pose"]:
                    return "extra", (int(k),)
                case ["agent", rid, "state"]:
                    return "state", (int(rid),)
                case ["agent", src, "to", dst, "solver"]:
                    return "solver", (int(src), int(dst))
                case ["agent", src, "to", *dsts, "solvers"] if 0 < len(dsts) <= MAX_PARTS:
                    ids = tuple(int(d) for d in dsts)
                    if list(ids) != sorted(set(ids)):
                        raise ProtocolError("bad key", key)
                    return "solvers", (int(src), *ids)
                case ["agent", rid, "telemetry"]:
                    return "telemetry", (int(rid),)
                case ["sim", "truth"]:
                    return "truth", ()
                case ["clock"]:
                    return "clock", ()
                case ["mocap", "frame"]:
                    return "frame", ()
                case ["control"]:
                    return "control", ()
        except ValueError:
            raise ProtocolError("bad key", key) from None
        raise ProtocolError("bad key", key)


# ------------------------------------------------------------------ payload schemas

# field -> type tag: f float (finite), i int, s str, F list of finite floats, d dict, b bool
SCHEMAS: dict[str, dict[str, str]] = {
    "pose": {"id": "i", "seq": "i", "stamp": "f", "x": "f", "y": "f", "yaw": "f"},
    "cmd": {"id": "i", "seq": "i", "stamp": "f", "vx": "f", "vy": "f", "wz": "f", "status": "i"},
    "human": {"id": "i", "seq": "i", "stamp": "f", "vx": "f", "vy": "f"},
    "extra": {"id": "i", "seq": "i", "stamp": "f", "x": "f", "y": "f"},
    "state": {"id": "i", "seq": "i", "stamp": "f", "tick": "i", "x": "f", "y": "f"},
    "solver": {
        "src": "i",
        "dst": "i",
        "seq": "i",
        "stamp": "f",
        "tick": "i",
        "round": "i",
        "kind": "s",
        "data": "d",
    },  # fmt: skip
    # parts: one {dst, tick, round, kind, data} per destination of the key, in its order
    "solvers": {"src": "i", "seq": "i", "stamp": "f", "parts": "L"},
    "telemetry": {
        "id": "i",
        "seq": "i",
        "stamp": "f",
        "tick": "i",
        "status": "i",
        "iterations": "i",
        "step_us": "f",
        "u": "F",
        "u_ref": "F",
        "h": "d",
        "dropped": "d",
    },  # fmt: skip
    "truth": {"id": "i", "seq": "i", "stamp": "f", "p": "F", "yaw": "F", "extra": "F"},
    "clock": {"id": "i", "seq": "i", "stamp": "f", "tick": "i"},
    # robots: the 1-based ids present (untracked bodies are absent), x/y/yaw in that order;
    # extra: flat [k, x, y] per extra agent present; pose_stamp: the frame's source time
    "frame": {
        "id": "i",
        "seq": "i",
        "stamp": "f",
        "tick": "i",
        "pose_stamp": "f",
        "robots": "F",
        "x": "F",
        "y": "F",
        "yaw": "F",
        "extra": "F",
    },  # fmt: skip
    "control": {"id": "i", "seq": "i", "stamp": "f", "command": "s"},
}
# the field that must match the key's id (a sender may only publish for itself)
ID_FIELD = {"pose": "id", "cmd": "id", "human": "id", "extra": "id", "state": "id",
            "solver": "src", "solvers": "src", "telemetry": "id"}  # fmt: skip
PART = {"dst": "i", "tick": "i", "round": "i", "kind": "s", "data": "d"}  # a "solvers" part
MAX_PARTS = 64  # destinations of one "solvers" message


# Validation runs on every received message (a fifth of an agent's CPU per tick before these
# fast paths): type() identity instead of isinstance chains, and lists of numbers checked by
# C-level map() calls. msgpack decodes to exact int/float/str/bool/list/dict, never subclasses.
_NUMBERS = frozenset((int, float))
_isfinite = math.isfinite


def _numbers(value: Any) -> bool:
    """A list of finite numbers (no bools)."""
    return type(value) is list and set(map(type, value)) <= _NUMBERS and all(map(_isfinite, value))


def _check(tag: str, value: Any) -> bool:
    t = type(value)
    if tag == "f":
        return (t is float and _isfinite(value)) or t is int
    if tag == "i":
        return t is int
    if tag == "s":
        return t is str
    if tag == "b":
        return t is bool
    if tag == "d":
        return t is dict and _finite_tree(value)
    if tag == "F":
        return _numbers(value)
    if tag == "L":
        return t is list and 0 < len(value) <= MAX_PARTS and all(map(_part, value))
    return False


def _part(p: Any) -> bool:
    """One part of a "solvers" message: :data:`PART`'s fields, as ``_check`` would check them
    one by one (a missing field is None, which no check accepts)."""
    return (
        type(p) is dict
        and type(p.get("dst")) is int
        and type(p.get("tick")) is int
        and type(p.get("round")) is int
        and type(p.get("kind")) is str
        and type(data := p.get("data")) is dict
        and _finite_tree(data)
    )


def _finite_tree(v: Any, depth: int = 0) -> bool:
    """Plain data only (numbers finite, strings, bools, None, lists, maps), nesting bounded
    (nothing deeper than 4 levels below the top)."""
    if depth > 4:
        return False
    t = type(v)
    if t is float:
        return _isfinite(v)
    if t is int or t is str or t is bool or v is None:
        return True
    if t is list:
        if depth < 4 and set(map(type, v)) <= _NUMBERS:  # the common case: a vector
            return all(map(_isfinite, v))
        return all(_finite_tree(x, depth + 1) for x in v)
    if t is dict:
        d1 = depth + 1
        if d1 > 4:
            return not v  # every entry would be too deep
        for k, x in v.items():  # the common entries inline (a message's fields): same rules
            if type(k) is not str:
                return False
            tx = type(x)
            if tx is float:
                if not _isfinite(x):
                    return False
            elif tx is list and d1 < 4 and set(map(type, x)) <= _NUMBERS:
                if not all(map(_isfinite, x)):
                    return False
            elif not (tx is int or tx is str or tx is bool or x is None or _finite_tree(x, d1)):
                return False
        return True
    return False


_packer = msgpack.Packer()


def encode(msg_kind: str, /, **fields: Any) -> bytes:
    """msgpack payload of ``msg_kind`` with ``v`` added; fields must already be plain Python."""
    schema = SCHEMAS[msg_kind]
    missing = [f for f in schema if f not in fields]
    if missing:
        raise ProtocolError("missing field", f"{msg_kind}: {', '.join(missing)}")
    return _packer.pack({"v": VERSION, **fields})


def decode(
    kind: str, payload: bytes, *, key_ids: tuple[int, ...] = (), valid_ids: range | None = None
) -> dict:
    """Validated payload map. Raises ProtocolError (reason is a counter label) otherwise.

    ``key_ids`` are the ids parsed from the key (the sender must match the first one);
    ``valid_ids`` the robot ids (1-based) of the scenario.
    """
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError("too large", f"{len(payload)} bytes")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - any decoding failure is a malformed payload
        raise ProtocolError("undecodable") from None
    if not isinstance(msg, dict):
        raise ProtocolError("not a map")
    if msg.get("v") != VERSION:
        raise ProtocolError("wrong version", repr(msg.get("v")))
    for name, tag in SCHEMAS[kind].items():
        if name not in msg:
            raise ProtocolError("missing field", name)
        if not _check(tag, msg[name]):
            raise ProtocolError("bad field", name)
    idf = ID_FIELD.get(kind)
    if idf is not None:
        sender = msg[idf]
        if key_ids and sender != key_ids[0]:
            raise ProtocolError("sender mismatch", f"{idf}={sender} on key for {key_ids[0]}")
        if valid_ids is not None and kind != "extra" and sender not in valid_ids:
            raise ProtocolError("unknown robot", str(sender))
    if kind == "frame":
        n = len(msg["robots"])
        if not (len(msg["x"]) == len(msg["y"]) == len(msg["yaw"]) == n) or len(msg["extra"]) % 3:
            raise ProtocolError("bad field", "frame lengths")
        ids = msg["robots"]
        if any(float(r) != int(r) for r in ids) or len(set(ids)) != n:
            raise ProtocolError("bad field", "robots")
        if valid_ids is not None and any(int(r) not in valid_ids for r in ids):
            raise ProtocolError("unknown robot", "frame")
        if msg["tick"] < 0:
            raise ProtocolError("bad field", "tick")
    if kind == "solvers":
        dsts = [p["dst"] for p in msg["parts"]]
        if len(key_ids) > 1 and dsts != list(key_ids[1:]):
            raise ProtocolError("sender mismatch", "parts")
        if valid_ids is not None and any(d not in valid_ids for d in dsts):
            raise ProtocolError("unknown robot", "parts")
    if kind == "solver" and valid_ids is not None and msg["dst"] not in valid_ids:
        raise ProtocolError("unknown robot", str(msg["dst"]))
    if kind == "solver" and len(key_ids) == 2 and msg["dst"] != key_ids[1]:
        raise ProtocolError("sender mismatch", "dst")
    return msg


@dataclass
class DropCounter:
    """Counts dropped messages by reason; reported in telemetry."""

    counts: Counter = field(default_factory=Counter)

    def drop(self, reason: str) -> None:
        self.counts[reason] += 1

    @property
    def total(self) -> int:
        return int(sum(self.counts.values()))

    def as_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.counts.items()}
