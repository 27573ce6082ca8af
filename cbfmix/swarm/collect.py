"""Collection of a run's Zenoh traffic into typed records (the launcher's and the monitor's).

:class:`Collector` subscribes to the truth, the commands, the telemetry, the human commands,
the clock and the liveliness tokens. The truth and the commands wait in ring channels (a
command's receipt time is the timestamp Zenoh gives it as it arrives: the agents publish
unstamped); the other callbacks only queue what arrives (with the receipt time).
:meth:`Collector.drain` decodes all of it on the main thread into
:class:`Collected`: one :class:`Truth` per control tick's sim step, one :class:`Command` and
one :class:`Telemetry` per (robot, tick), the :class:`HumanCommand` list and the counts of
what was refused. Truth is checked before it is used (:class:`TruthCheck`); refused truth is
counted as untrusted and never stored. Nothing here builds the record: that is
:mod:`cbfmix.swarm.summary`, from these records alone.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from cbfmix.protocol import Keys, ProtocolError, decode
from cbfmix.swarm.config import (
    CLOCK_AHEAD_S,
    CMD_RING,
    STAMP_EPS,
    TRUTH_RING,
    TRUTH_WALL_FUTURE,
    TRUTH_WALL_LATE,
)

UNTRUSTED_DETAILS = 10  # refused truth messages described in the summary (the rest counted)


class Truth(NamedTuple):
    """The positions at sim step ``step``: an accepted truth message (or a mocap frame, in the
    monitor)."""

    step: int
    p: np.ndarray  # (N, 2) robot positions [m]
    yaw: np.ndarray  # (N,) [rad]
    extra: np.ndarray  # (E, 2) the extra agents' positions [m]
    wall: float  # its publication time (the publisher's wall clock) [s]
    recv: float  # its receipt time at the launcher [s]


class Command(NamedTuple):
    """A robot's first command of a tick, as received."""

    vx: float
    vy: float
    status: int
    recv: float  # receipt time at the launcher [s]
    pose_wall: float | None = None  # the ``wall`` stamp of the pose it was computed from [s]

    @property
    def latency_ms(self) -> float | None:
        """Pose-to-command latency at the launcher (receipt minus the pose's stamp) [ms]."""
        return None if self.pose_wall is None else 1e3 * (self.recv - self.pose_wall)


class Telemetry(NamedTuple):
    """A robot's report of a tick: its telemetry message, or the report its command carries."""

    status: int
    iterations: int
    step_us: float  # the agent's tick time [us]
    u: list[float]  # the command [m/s]
    u_ref: list[float]  # the reference it filtered [m/s]
    compute_us: float | None = None  # solver compute time [us]
    missing: list | None = None  # neighbours whose state for the tick was missing
    pose_age_us: float | None = None  # at the agent: pose publication -> command publication
    pose_lag_us: float | None = None  # at the agent: pose publication -> its receipt there
    trusting: bool = False  # OK only if every partner is on time (a pipelined fallback)
    reaction_dropped: bool = False  # plain extra-agent rows: no late-command margin
    recv: float = 0.0  # receipt time at the launcher [s]


class HumanCommand(NamedTuple):
    """One command of the human operator, as received."""

    stamp: float  # [s] sim time
    vx: float
    vy: float


class AliveEvent(NamedTuple):
    """A liveliness token appearing (``up``) or going away."""

    t: float  # time.monotonic() at receipt
    name: str  # "agent/3", "sim/0", ...
    up: bool


@dataclass
class Collected:
    """Everything received, as typed records (filled by :meth:`Collector.drain`)."""

    truth: dict[int, Truth] = field(default_factory=dict)  # sim step (a tick's) -> truth
    cmd: dict[tuple[int, int], Command] = field(default_factory=dict)  # (rid, tick) -> command
    tel: dict[tuple[int, int], Telemetry] = field(default_factory=dict)  # (rid, tick) -> report
    human: list[HumanCommand] = field(default_factory=list)
    dropped: dict[int, dict] = field(default_factory=dict)  # rid -> newest cumulative counts
    clock_tick: int = -1
    last_truth: Truth | None = None  # the newest accepted truth (any sim step)
    refused: collections.Counter = field(default_factory=collections.Counter)
    # tick -> (N,) largest applied box-norm speed over the tick's sim steps (from the truth)
    speed: dict[int, np.ndarray] = field(default_factory=dict)
    # tick -> (sim steps seen, (N,) of them integrating a nonzero command) (from the truth)
    moving: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)
    untrusted: collections.Counter = field(default_factory=collections.Counter)  # by reason
    untrusted_first: list[dict] = field(default_factory=list)  # the first few, with details
    cmd_unstamped: int = 0  # commands without a receipt timestamp, timed at the drain


class TruthCheck:
    """Whether a truth message comes from this run's simulator, with a valid stamp.

    The simulator gets a per-run ``nonce`` on its command line and puts it in every truth
    message, with a strictly increasing ``seq`` and ``step`` (sim steps taken, one per message
    at most) and ``stamp = step / sim.rate_hz``. A message is refused (the reason returned) if
    it does not decode, carries another nonce or sender id, has a non-finite or inconsistent
    stamp, a sequence number that does not increase, a step that goes back or jumps further
    than its sequence number, a ``wall`` stamp far from the launcher's clock, arrays of the
    wrong size, or comes from a second Zenoh session (the HLC id of its timestamp) after the
    first accepted one. Without authentication a forger who copies the nonce and outpaces the
    sequence is still caught: the real simulator's next messages then regress.
    """

    def __init__(self, scenario, nonce: str | None):
        self.nonce = nonce
        self.n = scenario.n
        self.n_extra = len(scenario.extras)
        self.sim_rate = float(scenario.sim.rate_hz)
        self.seq = -1
        self.step = -1
        self.source: str | None = None

    def check(self, m: dict, recv: float, source: str | None) -> str | None:
        if self.nonce is not None and m.get("nonce") != self.nonce:
            return "foreign nonce"
        if m["id"] != 0:
            return "wrong sender id"
        step = m.get("step")
        if not isinstance(step, int) or isinstance(step, bool) or step < 0:
            return "bad step"
        if abs(float(m["stamp"]) - step / self.sim_rate) > STAMP_EPS:
            return "stamp mismatch"
        wall = m.get("wall")
        if not isinstance(wall, (int, float)) or isinstance(wall, bool) or not math.isfinite(wall):
            return "bad wall stamp"
        if wall - recv > TRUTH_WALL_FUTURE or recv - wall > TRUTH_WALL_LATE:
            return "wall stamp far from the launcher's clock"
        if len(m["p"]) != 2 * self.n or len(m["yaw"]) != self.n:
            return "bad shape"
        if len(m["extra"]) != 2 * self.n_extra:
            return "bad shape"
        ap = m.get("applied")
        if ap is not None and (
            not isinstance(ap, list)
            or len(ap) != 2 * self.n
            or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in ap)
        ):
            return "bad applied"
        if m["seq"] <= self.seq:
            return "sequence regress"
        if step < self.step:
            return "step regress"
        if self.step >= 0 and step - self.step > m["seq"] - self.seq:
            return "step jump"
        if source is not None:
            if self.source is None:
                self.source = source
            elif source != self.source:
                return "second source"
        self.seq, self.step = int(m["seq"]), step
        return None


def _num(v) -> float | None:
    """A report's optional number: a finite int or float (not a bool), else None (ignored)."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    return float(v) if ok else None


def report_of(m: dict, recv: float) -> Telemetry:
    """The per-tick report a command carries (agent ``_cmd_out``), as a telemetry record."""
    num = _num
    u_ref = m.get("u_ref")
    ok_ref = isinstance(u_ref, list) and len(u_ref) == 2 and all(num(x) is not None for x in u_ref)
    missing = m.get("missing")
    return Telemetry(
        status=m["status"],
        iterations=m["iterations"] if isinstance(m["iterations"], int) else 0,
        step_us=num(m.get("step_us")) or 0.0,
        u=[float(m["vx"]), float(m["vy"])],
        u_ref=[float(x) for x in u_ref] if ok_ref else [0.0, 0.0],
        compute_us=num(m.get("compute_us")),
        missing=missing if isinstance(missing, list) else [],
        pose_age_us=num(m.get("pose_age_us")),
        pose_lag_us=num(m.get("pose_lag_us")),
        trusting=m.get("trusting") is True,
        reaction_dropped=m.get("reaction_dropped") is True,
        recv=recv,
    )


class Collector:
    """Zenoh callbacks (inline, tiny: append to a deque), the truth's ring, and the decoding of
    what they stored (:meth:`drain`, on the caller's thread)."""

    def __init__(self, keys: Keys, scenario, nonce: str | None = None):
        self.keys = keys
        self.truth_check = TruthCheck(scenario, nonce)
        self.rate = float(scenario.control.rate_hz)
        self.n = scenario.n
        self.n_extra = len(scenario.extras)
        self.substeps = scenario.substeps
        self.sim_rate = float(scenario.sim.rate_hz)
        self.valid = range(1, scenario.n + 1)
        self.q: collections.deque = collections.deque()
        self.data = Collected()
        self.alive: set[str] = set()
        self.alive_events: list[AliveEvent] = []
        self._alive_lock = threading.Lock()
        self.subs: list = []
        self._truth_ch = None  # subscribe(): the truth's ring, emptied by drain()
        self._cmd_ch = None  # subscribe(): the commands' ring, emptied by drain()
        self._stampers: set[str] = set()  # whose Zenoh timestamps are receipt times here

    # ---- callbacks (run on Zenoh's receive thread; keep them tiny)
    def on_sample(self, sample) -> None:
        try:
            self.q.append((str(sample.key_expr), sample.payload.to_bytes(), time.time()))
        except Exception:  # noqa: BLE001 - never raise into Zenoh
            pass

    def on_truth(self, sample) -> None:
        """As :meth:`on_sample`, with the publishing session's id (its timestamp's HLC id)."""
        try:
            ts = sample.timestamp
            src = str(ts.get_id()) if ts is not None else None
            self.q.append((str(sample.key_expr), sample.payload.to_bytes(), time.time(), src))
        except Exception:  # noqa: BLE001 - never raise into Zenoh
            pass

    def on_alive(self, sample) -> None:
        import zenoh

        try:
            key = str(sample.key_expr)
            prefix = f"{self.keys.ns}/alive/"
            name = key[len(prefix) :] if key.startswith(prefix) else key
            up = sample.kind == zenoh.SampleKind.PUT
            with self._alive_lock:
                (self.alive.add if up else self.alive.discard)(name)
                self.alive_events.append(AliveEvent(time.monotonic(), name, up))
        except Exception:  # noqa: BLE001
            pass

    def alive_now(self) -> set[str]:
        with self._alive_lock:
            return set(self.alive)

    def ever_alive(self) -> set[str]:
        """Tokens seen at least once (a token can flap while a loaded machine misses leases)."""
        with self._alive_lock:
            return {e.name for e in self.alive_events if e.up}

    def lost(self) -> int:
        """Token disappearances seen so far."""
        with self._alive_lock:
            return sum(1 for e in self.alive_events if not e.up)

    def subscribe(self, session) -> None:
        import zenoh

        from cbfmix.transport import inline

        k = self.keys
        # the 200 Hz truth waits in a ring that drain() empties (no Python on Zenoh's thread
        # for it: 7-16 % less of the launcher's CPU in three alternated k5 pairs); its receipt
        # time is the drain's, which only the wall-stamp check (seconds) uses
        self._truth_ch = session.declare_subscriber(
            k.truth(), zenoh.handlers.RingChannel(TRUTH_RING)
        )
        self.subs.append(self._truth_ch)
        # the commands too. Their receipt times are the latency at the launcher: the agents'
        # sessions do not timestamp what they publish, so Zenoh stamps each command as it
        # arrives here, on its receive thread (or at the router that forwarded it, one hop
        # earlier); a command stamped by anyone else is timed at the drain instead (counted)
        self._stampers = {str(session.info.zid())} | {str(z) for z in session.info.routers_zid()}
        self._cmd_ch = session.declare_subscriber(k.cmd("*"), zenoh.handlers.RingChannel(CMD_RING))
        self.subs.append(self._cmd_ch)
        for key in (k.telemetry("*"), k.human("*"), k.clock()):
            self.subs.append(session.declare_subscriber(key, inline(self.on_sample)))
        self.subs.append(
            session.liveliness().declare_subscriber(
                k.alive("*", "*"), inline(self.on_alive), history=True
            )
        )

    # ---- decoding (main thread)
    def drain(self) -> int:
        """Decode the messages that were queued when called, not the ones arriving meanwhile:
        "until the queue is empty" never returned once the traffic outpaced the decoding (the
        21-robot tree under overload: the launcher's loop sat in here for 400 s, past its own
        stall and end-of-run checks)."""
        d = self.data
        self._ring("_truth_ch", self.on_truth)  # queued for the loop below (counted there)
        n = self._ring("_cmd_ch", self._command_sample)
        for _ in range(len(self.q)):
            try:
                key, payload, recv, *src = self.q.popleft()
            except IndexError:
                return n
            n += 1
            try:
                kind, ids = self.keys.parse(key)
                if kind == "truth":
                    self._truth(payload, recv, src[0] if src else None)
                elif kind == "cmd":
                    self._command(ids, payload, recv)
                elif kind == "telemetry":
                    m = decode("telemetry", payload, key_ids=ids, valid_ids=self.valid)
                    key2 = (m["id"], m["tick"])
                    if key2 not in d.tel:
                        d.tel[key2] = Telemetry(
                            status=m["status"],
                            iterations=m["iterations"],
                            step_us=m["step_us"],
                            u=m["u"],
                            u_ref=m["u_ref"],
                            compute_us=_num(m.get("compute_us")),
                            missing=m.get("missing"),
                            pose_age_us=_num(m.get("pose_age_us")),
                            pose_lag_us=_num(m.get("pose_lag_us")),
                            trusting=m.get("trusting") is True,
                            reaction_dropped=m.get("reaction_dropped") is True,
                            recv=recv,
                        )
                    d.dropped[m["id"]] = m["dropped"]
                elif kind == "human":
                    m = decode("human", payload, key_ids=ids, valid_ids=self.valid)
                    d.human.append(HumanCommand(float(m["stamp"]), float(m["vx"]), float(m["vy"])))
                elif kind == "clock":
                    m = decode("clock", payload)
                    truth_tick = max(d.last_truth.step // self.substeps if d.last_truth else 0, 0)
                    if m["tick"] < 0 or m["tick"] > truth_tick + max(1, CLOCK_AHEAD_S * self.rate):
                        d.refused["clock jump"] += 1  # a jump cannot freeze the launcher's view
                    else:
                        d.clock_tick = max(d.clock_tick, int(m["tick"]))
            except (ProtocolError, ValueError, TypeError) as exc:
                d.refused[getattr(exc, "reason", type(exc).__name__)] += 1
        return n

    def _ring(self, attr: str, take) -> int:
        """Hand everything waiting in the ring channel ``self.<attr>`` to ``take``; once the
        session is closed the ring raises, and is read no more. Returns how many it took."""
        ch, n = getattr(self, attr), 0
        if ch is not None:
            try:
                while (smp := ch.try_recv()) is not None:
                    n += 1
                    take(smp)
            except Exception:  # noqa: BLE001 - the session is closed: nothing more comes
                setattr(self, attr, None)
        return n

    def _command_sample(self, sample) -> None:
        """A command from the ring, at its receipt time (:meth:`subscribe`)."""
        ts = sample.timestamp
        if ts is not None and str(ts.get_id()) in self._stampers:
            recv = ts.get_time().timestamp()
        else:
            recv = time.time()
            self.data.cmd_unstamped += 1
        try:
            kind, ids = self.keys.parse(str(sample.key_expr))
            if kind != "cmd":
                raise ProtocolError("bad key", str(sample.key_expr))
            self._command(ids, sample.payload.to_bytes(), recv)
        except (ProtocolError, ValueError, TypeError) as exc:
            self.data.refused[getattr(exc, "reason", type(exc).__name__)] += 1

    def _command(self, ids, payload: bytes, recv: float) -> None:
        """Store a robot's first command of a tick (and the report it carries)."""
        d = self.data
        m = decode("cmd", payload, key_ids=ids, valid_ids=self.valid)
        tick = m.get("tick")
        if isinstance(tick, int) and (m["id"], tick) not in d.cmd:
            pw = m.get("pose_wall")
            pw = float(pw) if isinstance(pw, (int, float)) else None
            d.cmd[(m["id"], tick)] = Command(m["vx"], m["vy"], m["status"], recv, pw)
            if "iterations" in m and (m["id"], tick) not in d.tel:
                d.tel[(m["id"], tick)] = report_of(m, recv)

    def _truth(self, payload: bytes, recv: float, source: str | None) -> None:
        """Check a truth message (:class:`TruthCheck`); store it, or count it as untrusted."""
        d = self.data
        try:
            m = decode("truth", payload)
            why = self.truth_check.check(m, recv, source)
        except ProtocolError as exc:
            m, why = None, f"malformed ({exc.reason})"
        if why is not None:
            d.untrusted[why] += 1
            if len(d.untrusted_first) < UNTRUSTED_DETAILS:
                info = {"reason": why, "recv": recv, "source": source}
                if m is not None:
                    info.update({k: m.get(k) for k in ("seq", "step", "stamp", "wall")})
                d.untrusted_first.append(info)
            return
        p = np.asarray(m["p"], dtype=float).reshape(self.n, 2)
        yaw = np.asarray(m["yaw"], dtype=float)
        ex = np.asarray(m["extra"], dtype=float).reshape(self.n_extra, 2)
        step = m["step"]
        wall = float(m["wall"])
        t = Truth(step, p, yaw, ex, wall, recv)
        if step % self.substeps == 0 and step not in d.truth:
            d.truth[step] = t
        d.last_truth = t
        ap = m.get("applied")
        if ap is not None and step > 0:  # the command the step (step - 1 -> step) integrated
            sp = np.abs(np.asarray(ap, dtype=float).reshape(self.n, 2)).max(axis=1)
            tick = (step - 1) // self.substeps
            old = d.speed.get(tick)
            d.speed[tick] = sp if old is None else np.maximum(old, sp)
            moved = (sp > 0).astype(np.int64)
            mv = d.moving.get(tick)
            d.moving[tick] = (1, moved) if mv is None else (mv[0] + 1, mv[1] + moved)
