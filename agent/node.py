"""One robot's agent logic without I/O: payloads in, payloads out, time passed in explicitly.

:class:`AgentNode` is the whole control behaviour of ``cbfmix agent`` (docs/protocol.md,
"Agent tick"): it validates every received payload (:func:`cbfmix.protocol.decode`; refused
ones are counted by reason), keeps the newest own pose, clock, human command and extra-agent
poses, and per tick the neighbours' states and solver messages. :meth:`AgentNode.poll` advances
the tick state machine as far as the inputs allow and returns what to publish; the driver
(:mod:`cbfmix.agent.main` over Zenoh, or a test) calls :meth:`ingest` for each received sample,
:meth:`poll` until it returns None, and waits for new input or :meth:`deadline`.

One tick k, started when clock k arrives (older or repeated clocks are ignored; a node that
fell behind jumps to the newest clock):

1. own pose stale (clock stamp - pose stamp > pose_timeout, or none) or an extra agent's pose
   stale: zero command, status STALE, no solver;
2. publish its state (the position sample it uses), wait for the states of tick k of every
   neighbour (coupling and formation) until ``state_timeout``;
3. a coupling neighbour (a CM or OA partner) whose state did not arrive: no solver rounds
   (skip notices only, see docs/protocol.md for why) and the robust half split around its
   newest state (a zero command without one), status DEGRADED; a formation-only neighbour
   missing only loses its formation term (status DEGRADED if otherwise OK);
4. the solver's tick protocol exactly as :class:`cbfmix.team.DistributedController` runs it:
   ``begin``, ``phases`` x K ``round``, ``closings`` x ``closing``, ``finish``; the inbox of
   step s holds the messages of this tick with round <= s - 1 not delivered yet; a step
   starts as soon as every expected sender is known to be past round s - 1 (or at tick > k),
   else at its deadline;
5. publish the command (world frame, ``wz = -yaw``) and then the telemetry.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from cbfmix.agent.gate import ClockGate, JumpGate

from cbfmix.core import barriers as bar
from cbfmix.core.distributed.half import robust_half_command
from cbfmix.core.distributed.localqp import LocalQP
from cbfmix.core.distributed.view import Message, Observation, local_rows, reference, robot_view
from cbfmix.core.status import Status
from cbfmix.errors import CbfmixError
from cbfmix.protocol import DropCounter, Keys, ProtocolError, decode, encode
from cbfmix.scenario import Scenario

DEFAULT_POSE_TIMEOUT = 0.2  # [s] clock stamp - pose stamp beyond which the own pose is stale
DEFAULT_STATE_FRACTION = 0.25  # neighbours' states are awaited this fraction of a period
DEFAULT_ROUNDS_FRACTION = 0.6  # all solver steps together fit in this fraction of a period
DEFAULT_HUMAN_TIMEOUT = 0.5  # [s] (receive time) a human command older than this counts as zero
MIN_SLOT = 0.25  # a solver step always gets at least this fraction of --round-timeout
MAX_SLOTS = 2.0  # ... and at most this many
EARLY_TICKS = 50  # messages for ticks further ahead of the newest clock are refused ("early")
CLOCK_JUMP_S = 1.0  # a clock tick more than this (or EARLY_TICKS) from the last one is refused
FRAMES_KEPT = 8  # pipelined: poses kept per robot, by stamp
PIPE_KEEP = 8  # pipelined: solver messages of ticks older than k - PIPE_KEEP are "late"
SKIP = "skip"  # solver-key notice "I run no (more) rounds this tick", sent with round SKIP_ROUND
SKIP_ROUND = 2**31 - 1
OUTPUT = list[tuple[str, bytes]]

IDLE, STATES, STEPS = "idle", "states", "steps"


def default_method(scenario: Scenario) -> str:
    """The scenario's method if it is a distributed one, else ADMM."""
    m = scenario.control.method
    return m if m != "centralized" else "admm"


@dataclass
class TickReport:
    """What one tick did (kept for tests and telemetry)."""

    tick: int
    status: int
    u: np.ndarray
    u_ref: np.ndarray
    iterations: int = 0
    p: np.ndarray | None = None
    missing: list[int] = field(default_factory=list)  # neighbours (1-based) without a state
    timeouts: int = 0  # solver steps that started at their deadline
    late: list[int] = field(default_factory=list)  # expected senders (1-based) a step gave up on
    waits_us: list[float] = field(default_factory=list)  # state wait, then each solver step's wait
    step_us: float = 0.0  # clock received -> command ready [us]
    compute_us: float = 0.0  # time inside the solver's calls [us]
    error: str | None = None
    pose_age_us: float | None = None  # the pose's mocap publication -> this command [us] (wall)
    pose_lag_us: float | None = None  # the pose's mocap publication -> its receipt here [us]
    trusting: bool = False  # OK only if every partner is on time (a pipelined fallback)
    reaction_dropped: bool = False  # plain extra-agent rows: no late-command margin this tick


_PLAIN_SCALARS = frozenset((float, int, str, bool, type(None)))


def _plain(v):
    """msgpack-safe plain data (numpy scalars and arrays converted)."""
    t = type(v)  # the common cases first, by identity (this runs on every solver message)
    if t in _PLAIN_SCALARS:
        return v
    if t is np.ndarray and v.dtype != object:
        return v.tolist()  # nested lists of Python scalars already
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if v is None or isinstance(v, str):
        return v
    raise TypeError(f"not plain data: {type(v).__name__}")


INPUT_KINDS = ("pose", "clock", "state", "solver", "solvers", "human", "extra", "frame")
Decoded = tuple  # (kind, ids, msg): a validated sample, as :func:`decode_sample` returns it


def decode_sample(
    keys: Keys, key: str, payload: bytes, valid_ids: range
) -> Decoded | ProtocolError:
    """(kind, ids, msg) of one received sample, or the ProtocolError that refuses it (returned,
    not raised: a process hosting several nodes decodes a sample once and hands the result,
    either one, to each node it is for). Any failure of the decoder counts as "invalid"."""
    try:
        kind, ids = keys.parse(key)
        if kind not in INPUT_KINDS:
            raise ProtocolError("unexpected key", key)
        return kind, ids, decode(kind, payload, key_ids=ids, valid_ids=valid_ids)
    except ProtocolError as exc:
        return exc
    except Exception:  # noqa: BLE001 - a payload must never take the process down
        return ProtocolError("invalid")


class AgentNode:
    """Robot ``robot`` (1-based, as on the wire and in files) of ``scenario``; see module doc."""

    def __init__(
        self,
        scenario: Scenario,
        robot: int,
        *,
        method: str | None = None,
        iterations: int | None = None,
        round_timeout: float | None = None,
        pose_timeout: float = DEFAULT_POSE_TIMEOUT,
        state_timeout: float | None = None,
        human_timeout: float = DEFAULT_HUMAN_TIMEOUT,
        schedule: str | None = None,
        keys: Keys | None = None,
        clock: Callable[[], float] = time.perf_counter,
        **options: object,
    ):
        from cbfmix.core.distributed import registry
        from cbfmix.team import plan_for

        if not 1 <= robot <= scenario.n:
            raise CbfmixError(
                f"--id {robot}: scenario {scenario.name!r} has robots 1..{scenario.n}"
            )
        method = method or default_method(scenario)
        if method not in registry.METHODS:
            raise CbfmixError(
                f"agent: unknown distributed method {method!r} "
                f"(available: {', '.join(registry.METHODS)})"
            )
        self.scenario = scenario
        self.rid = int(robot)
        self.i = self.rid - 1
        self.method = method
        self.keys = keys or Keys()
        self.valid_ids = range(1, scenario.n + 1)
        self.period = 1.0 / float(scenario.control.rate_hz)
        # the same tick plan as DistributedController's; a residual tolerance needs the whole
        # team's residuals, so an agent ignores it (its K bounds the rounds)
        options.pop("tol", None)
        plan = plan_for(scenario, method, schedule=schedule, iterations=iterations, **options)
        self.tick_plan = plan
        self.schedule = plan.schedule
        self.pipelined = plan.pipelined
        self.iterations = plan.iterations
        self.view = robot_view(scenario, self.i)
        self.solver = plan.build(self.view)
        self.plan = plan.calls(self.solver)
        self._expected_fn = getattr(self.solver, "expected_senders", None)
        # a solver that declares it handles a missing coupling neighbour conservatively itself
        # gets the observation without it; every other one makes the robot stop (DEGRADED)
        self.partial_ok = bool(getattr(self.solver, "partial_observations", False))
        self.coupling = frozenset(self.view.neighbours)
        self.peers = tuple(sorted(set(self.view.neighbours) | set(self.view.formation_neighbours)))
        self._peer_set = frozenset(self.peers)
        self.pose_timeout = float(pose_timeout)
        self.state_timeout = float(
            state_timeout if state_timeout is not None else DEFAULT_STATE_FRACTION * self.period
        )
        self.round_timeout = float(
            round_timeout
            if round_timeout is not None
            else DEFAULT_ROUNDS_FRACTION * self.period / len(self.plan)
        )
        self.human_timeout = float(human_timeout)
        self.clock_timeout = self.pose_timeout
        for name in ("pose_timeout", "state_timeout", "round_timeout", "human_timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise CbfmixError(f"agent: {name.replace('_', '-')} must be a number >= 0, got {v}")
        self._perf = clock
        self.n_extra = len(scenario.extras)
        self.drops = DropCounter()
        # newest inputs
        self.pose: dict | None = None
        self.clock: dict | None = None
        # plausibility (cbfmix.agent.gate): a pose that jumps, a clock far from the last one
        self.pose_gate = JumpGate(
            scenario.safety.max_speed,
            noise_std=float(scenario.mocap.get("noise_std", 0.0) or 0.0),
            actuator_noise=float(scenario.sim.actuator.noise_std),
        )
        self.clock_gate = ClockGate(max(EARLY_TICKS, int(round(CLOCK_JUMP_S / self.period))))
        self.clock_recv: float | None = None
        self.human: tuple[float, float, float] | None = None  # (vx, vy, receive time)
        self.extra: dict[int, tuple[float, float, float]] = {}  # 0-based k -> (x, y, stamp)
        # per-tick stores (tick -> ...)
        self.states: dict[int, dict[int, tuple[float, float]]] = {}
        # newest state per neighbour, whatever its tick: (tick, x, y, pose stamp), for the
        # robust half split when a coupling neighbour's state of this tick is missing
        self.last_state: dict[int, tuple[int, float, float, float]] = {}
        # pipelined: the last FRAMES_KEPT poses per stamp, own and neighbours'
        self.own_poses: dict[float, dict] = {}
        self.nb_pose: dict[int, dict[float, tuple[float, float]]] = {}
        # two mocap samples may each be off by 4 standard deviations
        self.pos_allowance = 8.0 * float(scenario.mocap.get("noise_std", 0.0) or 0.0)
        self._half_qp = LocalQP(self.view.max_speed)
        self.on_telemetry: Callable[[dict], None] | None = None
        # this robot's barrier values in telemetry (``h``): a tenth of an agent's CPU per tick
        # on K5; the launcher computes every barrier from the simulator's truth, so the agent
        # process sends them only when it logs to Rerun itself (or with --telemetry-h)
        self.telemetry_h = True
        # publish the full telemetry every this many ticks (every tick's status, u, u_ref,
        # iterations and times ride on its command; the Rerun logger still sees every tick)
        self.telemetry_every = 1
        self.human_clipped = 0  # human commands outside the speed box (clipped, not refused)
        self.msgs: dict[int, list[Message]] = {}
        self.progress: dict[int, tuple[int, int]] = {}  # sender -> newest (tick, round) seen
        self.msg_cap = 16 * (len(self.peers) + 1) * (len(self.plan) + 1)
        # tick in progress
        self.phase = IDLE
        self.last_tick = -1
        self.k = -1
        self.skipped = 0
        self.errors = 0
        self.late_steps = 0
        self._seq: dict[str, int] = {}
        self._deadline: float | None = None
        self._moving = False
        self._telemetry: TickReport | None = None
        self._bundle_next: list | None = None  # pipelined: the tick's solver messages, sent next
        self.stamp = 0.0
        self.t0 = 0.0
        self.compute = 0.0
        self.timeouts = 0
        self.waits = []
        self.late_senders = set()
        self._wait_from = 0.0
        self.missing: list[int] = []
        self.obs: Observation | None = None
        self.pose_used: dict | None = None
        self.p = np.zeros(2)
        self.extra_p: np.ndarray | None = None
        self.step_no = 0
        self._rounds_t0 = 0.0
        self._state_sent = False
        self.expect: set[int] = set()
        self._error = ""
        self.reports: deque[TickReport] = deque(maxlen=256)
        self._k_pose = self.keys.pose(self.rid)
        self._k_cmd = self.keys.cmd(self.rid)
        self._k_state = self.keys.state(self.rid)
        self._k_tel = self.keys.telemetry(self.rid)

    # ------------------------------------------------------------------ wiring facts

    def subscriptions(self, *, wildcard_states: bool | None = None) -> list[str]:
        """Key expressions to subscribe to (states per neighbour, or one wildcard for many)."""
        k = self.keys
        if self.pipelined:  # one message a tick: every pose of the frame, extras, the tick
            subs = [k.frame(), k.inbox(self.rid)]  # the inbox: single and bundled messages
            if self.view.is_human:
                subs.append(k.human(self.rid))
            return subs
        subs = [k.clock(), k.pose(self.rid), k.solver("*", self.rid)]
        if wildcard_states is None:
            wildcard_states = len(self.peers) > max(8, self.scenario.n // 2)
        if wildcard_states:
            subs.append(k.state("*"))
        else:
            subs += [k.state(j + 1) for j in self.peers]
        if self.view.is_human:
            subs.append(k.human(self.rid))
        if self.n_extra:
            subs.append(k.extra("*"))
        return subs

    def publications(self) -> list[str]:
        k = self.keys
        own = [self._k_cmd, self._k_tel] + ([] if self.pipelined else [self._k_state])
        if self.pipelined:  # the usual bundle: every coupling neighbour (others on first use)
            peers = sorted(j + 1 for j in self.coupling)
            return own + ([k.solvers(self.rid, peers)] if peers else [])
        return own + [k.solver(self.rid, j + 1) for j in self.peers]

    # ------------------------------------------------------------------ inputs

    def ingest(self, key: str, payload: bytes, now: float) -> None:
        """Validate and store one received sample; anything refused is counted, never raised."""
        self.accept(decode_sample(self.keys, key, payload, self.valid_ids), now)

    def accept(self, sample: Decoded | ProtocolError, now: float) -> None:
        """Store one sample :func:`decode_sample` made (the same decoded sample may go to
        several nodes of one process: it is never modified); a refused one is counted."""
        if isinstance(sample, ProtocolError):
            self.drops.drop(sample.reason)
            return
        try:
            kind, ids, msg = sample
            getattr(self, "_on_" + kind)(msg, ids, now)
        except ProtocolError as exc:
            self.drops.drop(exc.reason)
        except Exception:  # noqa: BLE001 - a payload must never take the process down
            self.drops.drop("invalid")

    def _on_pose(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        if ids[0] != self.rid:
            j = ids[0] - 1
            if not self.pipelined:
                raise ProtocolError("not mine", f"pose of robot {ids[0]}")
            if j not in self._peer_set:
                return  # a wildcard subscription sees every robot: not an error, not ours
            stamp = float(msg["stamp"])
            if not self.pose_gate.admit(j, float(msg["x"]), float(msg["y"]), stamp):
                raise ProtocolError("pose jump")
            old = self.last_state.get(j)
            if old is None or stamp > old[3]:
                self.last_state[j] = (-1, float(msg["x"]), float(msg["y"]), stamp)
            hist = self.nb_pose.setdefault(j, {})
            hist[stamp] = (float(msg["x"]), float(msg["y"]))
            while len(hist) > FRAMES_KEPT:
                del hist[min(hist)]
            return
        if not self.pose_gate.admit(self.i, float(msg["x"]), float(msg["y"]), float(msg["stamp"])):
            raise ProtocolError("pose jump")
        wall = msg.get("wall")
        ok_wall = (
            isinstance(wall, (int, float)) and not isinstance(wall, bool) and math.isfinite(wall)
        )
        self.pose = {
            "x": float(msg["x"]),
            "y": float(msg["y"]),
            "yaw": float(msg["yaw"]),
            "stamp": float(msg["stamp"]),
            "wall": float(wall) if ok_wall else None,
            "lag_us": 1e6 * (time.time() - float(wall)) if ok_wall else None,
        }
        if self.pipelined:
            self.own_poses[self.pose["stamp"]] = self.pose
            while len(self.own_poses) > FRAMES_KEPT:
                del self.own_poses[min(self.own_poses)]

    def _on_frame(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        """Pipelined: a mocap frame (every pose of it, the extras) and the tick that uses it."""
        if not self.pipelined:
            raise ProtocolError("unexpected key", "frame")
        ps = float(msg["pose_stamp"])
        self._admit_tick(int(msg["tick"]))  # a refused tick refuses the whole frame
        wall = msg.get("wall")
        ok_wall = (
            isinstance(wall, (int, float)) and not isinstance(wall, bool) and math.isfinite(wall)
        )
        for r, x, y, yaw in zip(msg["robots"], msg["x"], msg["y"], msg["yaw"], strict=True):
            r = int(r)
            if (r == self.rid or r - 1 in self._peer_set) and not self.pose_gate.admit(
                r - 1, float(x), float(y), ps
            ):
                self.drops.drop("pose jump")  # this robot's pose only; the frame goes on
                continue
            if r == self.rid:
                self.pose = {
                    "x": float(x), "y": float(y), "yaw": float(yaw), "stamp": ps,
                    "wall": float(wall) if ok_wall else None,
                    "lag_us": 1e6 * (time.time() - float(wall)) if ok_wall else None,
                }  # fmt: skip
                self.own_poses[ps] = self.pose
                while len(self.own_poses) > FRAMES_KEPT:
                    del self.own_poses[min(self.own_poses)]
            elif r - 1 in self._peer_set:
                j = r - 1
                old = self.last_state.get(j)
                if old is None or ps > old[3]:
                    self.last_state[j] = (-1, float(x), float(y), ps)
                hist = self.nb_pose.setdefault(j, {})
                hist[ps] = (float(x), float(y))
                while len(hist) > FRAMES_KEPT:
                    del hist[min(hist)]
        ex = msg["extra"]
        for n in range(0, len(ex), 3):
            k = int(ex[n]) - 1
            if 0 <= k < self.n_extra and float(ex[n]) == k + 1:
                self.extra[k] = (float(ex[n + 1]), float(ex[n + 2]), ps)
        self._on_clock(msg, ids, now)

    def _admit_tick(self, tick: int) -> None:
        """The clock gate; a re-acquired clock behind the current one restarts the count."""
        if tick < 0:
            raise ProtocolError("bad field", "tick")
        if not self.clock_gate.admit(tick):
            raise ProtocolError("clock jump")
        if self.clock is not None and tick < self.clock["tick"] - self.clock_gate.jump:
            self.clock = None  # re-acquired behind a refused-then-accepted jump: start over
            self.k = self.last_tick = tick - 1
            for store in (self.states, self.msgs):
                for t in [t for t in store if t >= tick]:
                    del store[t]

    def _on_clock(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        if msg.get("robots") is None:  # a frame has been through the gate already
            self._admit_tick(int(msg["tick"]))
        if self.clock is None or msg["tick"] > self.clock["tick"]:
            ps = msg.get("pose_stamp")  # the frame of this tick (extra field, mocap bridge)
            ok = isinstance(ps, (int, float)) and not isinstance(ps, bool) and math.isfinite(ps)
            self.clock = {
                "tick": int(msg["tick"]),
                "stamp": float(msg["stamp"]),
                "pose_stamp": float(ps) if ok else None,
            }
            self.clock_recv = now

    def _on_human(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        if ids[0] != self.rid or not self.view.is_human:
            raise ProtocolError("not mine", f"human command for robot {ids[0]}")
        vx, vy = float(msg["vx"]), float(msg["vy"])  # finite: decode refuses anything else
        vmax = self.view.max_speed
        if vmax is not None and max(abs(vx), abs(vy)) > vmax:
            self.human_clipped += 1  # the solvers clip it to the speed box (sanitize_human)
        self.human = (vx, vy, now)

    def _on_extra(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        k = ids[0] - 1
        if not 0 <= k < self.n_extra:
            raise ProtocolError("unknown extra", str(ids[0]))
        self.extra[k] = (float(msg["x"]), float(msg["y"]), float(msg["stamp"]))

    def _tick_window(self, tick: int, closed: bool) -> None:
        """Refuse ticks already done (``closed``: tick k's data is no longer used) or far ahead."""
        if tick < self.k or (tick == self.k and closed):
            raise ProtocolError("late")
        newest = self.clock["tick"] if self.clock is not None else self.last_tick
        if tick > max(newest, self.last_tick) + EARLY_TICKS:
            raise ProtocolError("early")

    def _on_state(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        j = ids[0] - 1
        if j not in self._peer_set:
            return  # a wildcard subscription sees every robot (and itself): not an error, not ours
        tick = int(msg["tick"])
        if not self.pose_gate.admit(j, float(msg["x"]), float(msg["y"]), float(msg["stamp"])):
            raise ProtocolError("state jump")
        old = self.last_state.get(j)
        if old is None or tick > old[0]:
            self.last_state[j] = (tick, float(msg["x"]), float(msg["y"]), float(msg["stamp"]))
        self._tick_window(tick, closed=self.phase != STATES)
        slot = self.states.setdefault(tick, {})
        if j in slot:
            raise ProtocolError("duplicate")
        slot[j] = (float(msg["x"]), float(msg["y"]))

    def _on_solvers(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        """A neighbour's bundle: the part addressed to this robot goes the way of a single
        solver message (the parts for the sender's other neighbours are not ours)."""
        for part in msg["parts"]:
            if part["dst"] == self.rid:
                whole = {**part, "src": msg["src"], "seq": msg["seq"], "stamp": msg["stamp"]}
                self._on_solver(whole, ids[:1] + (self.rid,), now)

    def _on_solver(self, msg: dict, ids: tuple[int, ...], now: float) -> None:
        j = ids[0] - 1
        if msg["dst"] != self.rid:
            raise ProtocolError("not mine", f"solver message for robot {msg['dst']}")
        if j not in self._peer_set:
            raise ProtocolError("not a neighbour", str(ids[0]))
        tick, rnd = int(msg["tick"]), int(msg["round"])
        if rnd < 0:
            raise ProtocolError("bad field", "round")
        if self.pipelined:  # messages of earlier ticks are what a pipelined step consumes
            if tick < self.k - PIPE_KEEP:
                raise ProtocolError("late")
            self._tick_window(max(tick, self.k), closed=False)
        else:
            self._tick_window(tick, closed=(tick == self.k and self.phase == IDLE))
        if msg["kind"] == SKIP:  # the sender is out of this tick's rounds: do not wait for it
            self.progress[j] = max(self.progress.get(j, (-1, -1)), (tick, SKIP_ROUND))
            return
        # FIFO per sender: a message of (tick, round) means its earlier ones have been sent
        if (tick, rnd) > self.progress.get(j, (-1, -1)):
            self.progress[j] = (tick, rnd)
        box = self.msgs.setdefault(tick, [])
        if len(box) >= self.msg_cap:
            raise ProtocolError("flood")
        box.append(Message(msg["kind"], tick, rnd, j, self.i, msg["data"]))

    # ------------------------------------------------------------------ the tick state machine

    def deadline(self) -> float | None:
        """When :meth:`poll` must run even if nothing arrives (None: only on input)."""
        if self.phase != IDLE:
            return self._deadline
        if self._moving and self.clock_recv is not None:
            return self.clock_recv + self.clock_timeout
        return None

    def poll(self, now: float) -> OUTPUT | None:
        """Advance by one transition; returns what to publish, or None when it must wait.

        Never raises: an unexpected error ends the tick with a zero command (status STOPPED).
        """
        try:
            return self._poll(now)
        except Exception as exc:  # noqa: BLE001 - the process must keep failing safe
            self.errors += 1
            self._error = f"agent error {type(exc).__name__}: {exc}"
            if self.errors <= 3:
                print(f"cbfmix agent {self.rid}: tick {self.k}: {self._error}", file=sys.stderr)
            self._telemetry = self._bundle_next = None
            if (
                self.phase == IDLE
                and self.last_tick == self.k
                and self.reports
                and self.reports[-1].tick == self.k
            ):
                return None  # the tick had already ended; nothing to undo
            self.obs = None
            return self._finish(now, Status.STOPPED, None, why=self._error)

    def _poll(self, now: float) -> OUTPUT | None:
        if self._bundle_next is not None:
            msgs, self._bundle_next = self._bundle_next, None
            return self._bundle(msgs)
        if self._telemetry is not None:
            rep, self._telemetry = self._telemetry, None
            return [self._telemetry_out(rep)]
        if self.phase == IDLE:
            c = self.clock
            if c is not None and c["tick"] > self.last_tick:
                return self._start(c, now)
            if (
                self._moving
                and self.clock_recv is not None
                and now - self.clock_recv > self.clock_timeout
            ):
                self._moving = False  # the clock stopped: stop the robot (once)
                stamp = self.clock["stamp"] if self.clock else 0.0
                return [self._cmd_out(self.last_tick, stamp, 0.0, 0.0, 0.0, Status.STALE, None)]
            return None
        if self.phase == STATES:
            if now < self._deadline and not self._states_complete():
                return None
            return self._after_states(now)
        if now < self._deadline and not self._step_complete():
            return None
        return self._step(now)

    def _start(self, c: dict, now: float) -> OUTPUT:
        k = c["tick"]
        if self.last_tick >= 0:
            self.skipped += max(0, k - self.last_tick - 1)
        self.k = self.last_tick = k
        self.stamp = c["stamp"]
        self.t0 = self.clock_recv if self.clock_recv is not None else now
        self.compute = 0.0
        self.timeouts = 0
        self.waits: list[float] = []
        self.late_senders: set[int] = set()
        self.missing = []
        self.obs = None
        for store in (self.states,) if self.pipelined else (self.states, self.msgs):
            for t in [t for t in store if t < k]:
                del store[t]
        for t in [t for t in self.msgs if t < k - PIPE_KEEP]:
            del self.msgs[t]
        pose = self.pose
        if self.pipelined and c.get("pose_stamp") is not None:
            # the tick's frame, as every neighbour; the own pose missing from it is a stale pose
            # (an older frame would give rows the neighbours do not evaluate)
            pose = self.own_poses.get(c["pose_stamp"])
        if pose is None or self.stamp - pose["stamp"] > self.pose_timeout:
            return self._finish(now, Status.STALE, None, why="own pose stale")
        self.extra_p = None
        if self.n_extra:
            ex = [self.extra.get(e) for e in range(self.n_extra)]
            if any(x is None or self.stamp - x[2] > self.pose_timeout for x in ex):
                return self._finish(now, Status.STALE, None, why="extra-agent pose stale")
            self.extra_p = np.array([[x[0], x[1]] for x in ex])
        self.p = np.array([pose["x"], pose["y"]])
        self.pose_used = pose
        self.phase = STATES
        self._deadline = now + self.state_timeout
        self._wait_from = now
        if self.pipelined:
            self._state_sent = False
            return self._after_states(now) if self._states_complete() else []
        self._state_sent = True
        return [
            (
                self._k_state,
                encode(
                    "state",
                    id=self.rid,
                    seq=self._next(self._k_state),
                    stamp=pose["stamp"],
                    tick=k,
                    x=pose["x"],
                    y=pose["y"],
                ),
            )
        ]

    def _states_complete(self) -> bool:
        if self.pipelined:
            return all(j in self._frame() for j in self.peers)
        got = self.states.get(self.k)
        return len(self.peers) == 0 or (got is not None and len(got) == len(self.peers))

    def _frame(self) -> dict[int, tuple[float, float]]:
        """Pipelined: the neighbours' positions of the own pose's frame (the same stamp)."""
        if self.pose_used is None:
            return {}
        t = self.pose_used["stamp"]
        return {j: hist[t] for j, hist in self.nb_pose.items() if t in hist}

    def _after_states(self, now: float) -> OUTPUT:
        self.waits.append(now - self._wait_from)
        got = self._frame() if self.pipelined else self.states.get(self.k, {})
        self.missing = [j for j in self.peers if j not in got]
        u_h = None
        if self.view.is_human:
            h = self.human
            fresh = h is not None and now - h[2] <= self.human_timeout
            u_h = np.array([h[0], h[1]]) if fresh else np.zeros(2)
        self.obs = Observation(
            tick=self.k,
            t=self.stamp,
            p=self.p.copy(),
            neighbours={j: np.array(got[j]) for j in self.peers if j in got},
            u_human=u_h,
            extra_p=None if self.extra_p is None else self.extra_p.copy(),
        )
        if any(j in self.coupling for j in self.missing) and not self.partial_ok:
            return self._sit_out(now)
        if self.pipelined:
            return self._pipelined_step(now)
        self.step_no = 0
        self._rounds_t0 = now
        out = self._solver_call(now, lambda: self.solver.begin(self.obs))
        if out is None:
            return self._finish(now, Status.STOPPED, None, why=self._error)
        self.phase = STEPS
        self._enter_step(now)
        return self._messages(out)

    def _pipelined_step(self, now: float) -> OUTPUT:
        """One solver call on the messages of earlier ticks; the command, and on the next poll
        one message per neighbour for its next tick (so that the command is published before
        the bundle is even encoded: only the command is on the pose-to-command path)."""
        inbox: list[Message] = []
        for t in sorted(t for t in self.msgs if t < self.k):
            inbox += self.msgs.pop(t)
        got = self._solver_call(now, lambda: self.solver.step(self.obs, inbox))
        if got is None:
            return self._finish(now, Status.STOPPED, None, why=self._error)
        res, out = got
        cmd = self._finish(now, int(res.status), res)
        self._bundle_next = list(out) if out else None
        return cmd

    def _enter_step(self, now: float) -> None:
        exp = None
        if self._expected_fn is not None:
            try:
                exp = set(self._expected_fn())
            except Exception:  # noqa: BLE001 - fall back to waiting for every coupling neighbour
                exp = None
        self.expect = (self.coupling if exp is None else exp) & self._peer_set
        # cumulative schedule: step s is due s round-timeouts after the rounds began, so a step
        # that completes early leaves its slack to the later ones; a step waits at least
        # MIN_SLOT and at most MAX_SLOTS slots (a sender that never comes costs 2 slots, not
        # the rest of the tick)
        due = self._rounds_t0 + (self.step_no + 1) * self.round_timeout
        rt = self.round_timeout
        self._deadline = min(max(due, now + MIN_SLOT * rt), now + MAX_SLOTS * rt)
        self._wait_from = now

    def _step_complete(self) -> bool:
        need = (self.k, self.step_no)  # senders past round s - 1 = step_no
        return all(self.progress.get(j, (-1, -1)) >= need for j in self.expect)

    def _step(self, now: float) -> OUTPUT:
        self.waits.append(now - self._wait_from)
        if not self._step_complete():
            self.timeouts += 1
            need = (self.k, self.step_no)
            self.late_senders.update(
                j + 1 for j in self.expect if self.progress.get(j, (-1, -1)) < need
            )
        s = self.step_no + 1
        box = self.msgs.get(self.k, [])
        inbox = [m for m in box if m.round <= s - 1]
        if inbox:
            self.msgs[self.k] = [m for m in box if m.round > s - 1]
        what = self.plan[s - 1]
        self.step_no = s
        if what == "finish":
            res = self._solver_call(now, lambda: self.solver.finish(inbox))
            if res is None:
                return self._finish(now, Status.STOPPED, None, why=self._error)
            return self._finish(now, int(res.status), res)
        fn = self.solver.round if what == "round" else self.solver.closing
        out = self._solver_call(now, lambda: fn(inbox))
        if out is None:
            return self._finish(now, Status.STOPPED, None, why=self._error)
        self._enter_step(now)
        return self._messages(out)

    def _solver_call(self, now: float, fn):
        c0 = self._perf()
        try:
            return fn()
        except Exception as exc:  # noqa: BLE001 - a solver bug stops this robot, not the process
            self.errors += 1
            self._error = f"{self.method} solver raised {type(exc).__name__}: {exc}"
            if self.errors <= 3:
                print(f"cbfmix agent {self.rid}: tick {self.k}: {self._error}", file=sys.stderr)
            return None
        finally:
            self.compute += self._perf() - c0

    def _bundle(self, msgs) -> OUTPUT:
        """Pipelined: this tick's solver messages as one publication (``solvers``), one part
        per destination, destinations ascending: one encode and one put instead of one per
        neighbour."""
        if not msgs:
            return []
        parts = sorted(
            (
                {"dst": int(m.dst) + 1, "tick": int(m.tick), "round": int(m.round),
                 "kind": str(m.kind), "data": _plain(m.data)}
                for m in msgs
            ),
            key=lambda p: p["dst"],
        )  # fmt: skip
        if len({p["dst"] for p in parts}) != len(parts):  # two messages for one neighbour
            return self._messages(msgs)
        key = self.keys.solvers(self.rid, [p["dst"] for p in parts])
        payload = encode("solvers", src=self.rid, seq=self._next(key), stamp=self.stamp,
                         parts=parts)  # fmt: skip
        return [(key, payload)]

    def _messages(self, msgs) -> OUTPUT:
        out = []
        for m in msgs:
            dst = int(m.dst) + 1
            key = self.keys.solver(self.rid, dst)
            out.append(
                (
                    key,
                    encode(
                        "solver",
                        src=self.rid,
                        dst=dst,
                        seq=self._next(key),
                        stamp=self.stamp,
                        tick=int(m.tick),
                        round=int(m.round),
                        kind=str(m.kind),
                        data=_plain(m.data),
                    ),
                )
            )
        return out

    def _sit_out(self, now: float) -> OUTPUT:
        """A coupling neighbour's state of this tick is missing: no solver rounds this tick
        (the partners see the skip notices and keep at most half of every shared row), and the
        robust half split (:func:`~cbfmix.core.distributed.half.robust_half_command`) around
        the newest state of each missing neighbour, within its speed bound times the age plus
        the pose-noise allowance. Without a usable state (none, older than the pose timeout, or
        no speed box) the command is zero. Status DEGRADED."""
        stale: dict[int, tuple[np.ndarray, float]] = {}
        vmax = self.view.max_speed
        for j in self.missing:
            if j not in self.coupling:
                continue
            last = self.last_state.get(j)
            age = None if last is None else self.stamp - last[3]
            if vmax is None or age is None or not (0.0 <= age <= self.pose_timeout):
                return self._finish(
                    now, Status.DEGRADED, None, why="coupling neighbour state missing"
                )
            stale[j] = (np.array([last[1], last[2]]), float(vmax) * age + self.pos_allowance)
        res = self._solver_call(
            now, lambda: robust_half_command(self.view, self.obs, stale, self._half_qp)
        )
        if res is None:
            return self._finish(now, Status.STOPPED, None, why=self._error, skip_rounds=True)
        return self._finish(
            now, int(res.status), res, why="coupling neighbour state missing: robust half split",
            skip_rounds=True,
        )  # fmt: skip

    def _finish(
        self, now: float, status: int, res, why: str | None = None, skip_rounds: bool = False
    ) -> OUTPUT:
        """End tick k: the command now, telemetry on the next poll."""
        status = int(status)
        u = np.zeros(2)
        u_ref = np.zeros(2)
        iters = 0
        if res is not None:
            u = np.asarray(res.u, dtype=float).reshape(2)
            u_ref = np.asarray(res.u_ref, dtype=float).reshape(2)
            iters = int(res.iterations)
            if not np.isfinite(u).all():
                u, status, why = np.zeros(2), int(Status.STOPPED), "non-finite command"
            if not np.isfinite(u_ref).all():
                u_ref = np.zeros(2)
        elif self.obs is not None:
            try:
                u_ref = np.asarray(reference(self.view, self.obs)[1], dtype=float)
            except Exception:  # noqa: BLE001
                u_ref = np.zeros(2)
        if status == Status.OK and self.missing:
            status = int(Status.DEGRADED)  # a neighbour's state (and term) is missing
        acting = res is not None and status != Status.STOPPED  # the solver's command is applied
        wz = -self.pose_used["yaw"] if acting else 0.0  # NEXUS heading hold; zero commands are 0
        moving = acting and (bool(u.any()) or wz != 0.0)
        wall = self.pose_used.get("wall") if self.obs is not None else None
        skip = self._skip_notices() if ((res is None or skip_rounds) and self._state_sent) else []
        self._state_sent = False
        self.phase = IDLE
        self._deadline = None
        rep = TickReport(
            tick=self.k,
            status=status,
            u=u,
            u_ref=u_ref,
            iterations=iters,
            p=None if self.obs is None else self.p.copy(),
            missing=[j + 1 for j in self.missing],
            timeouts=self.timeouts,
            late=sorted(self.late_senders),
            waits_us=[round(1e6 * w, 1) for w in self.waits],
            step_us=1e6 * (now - self.t0),
            compute_us=1e6 * self.compute,
            error=why,
            pose_age_us=None if wall is None else 1e6 * (time.time() - wall),
            pose_lag_us=self.pose_used.get("lag_us") if self.obs is not None else None,
            trusting=acting and res is not None and bool(res.info.get("trusting", False)),
            reaction_dropped=acting
            and res is not None
            and bool(res.info.get("reaction_dropped", False)),
        )
        self.late_steps += self.timeouts
        self.reports.append(rep)
        every = max(int(self.telemetry_every), 1)
        if every == 1 or self.k % every == 0 or why is not None:
            self._telemetry = rep
        elif self.on_telemetry is not None:
            self._telemetry_fields(rep)  # the local logger sees every tick; nothing is sent
        self._moving = moving
        return [
            self._cmd_out(self.k, self.stamp, float(u[0]), float(u[1]), wz, status, wall, rep)
        ] + skip

    def _skip_notices(self) -> OUTPUT:
        """Tell every neighbour this robot runs no (more) solver rounds in tick k (it published
        its state, so they would otherwise wait for its messages until their deadlines)."""
        out = []
        for j in self.peers:
            key = self.keys.solver(self.rid, j + 1)
            out.append(
                (
                    key,
                    encode(
                        "solver",
                        src=self.rid,
                        dst=j + 1,
                        seq=self._next(key),
                        stamp=self.stamp,
                        tick=self.k,
                        round=SKIP_ROUND,
                        kind=SKIP,
                        data={},
                    ),
                )
            )
        return out

    def _cmd_out(
        self, tick: int, stamp: float, vx: float, vy: float, wz: float, status: int, wall,
        rep: TickReport | None = None,
    ) -> tuple:  # fmt: skip
        extra: dict = {} if wall is None else {"pose_wall": wall}
        if rep is not None:  # the tick's report for the record (the simulator ignores it)
            extra.update(
                iterations=int(rep.iterations), step_us=float(rep.step_us),
                compute_us=float(rep.compute_us), u_ref=[float(x) for x in rep.u_ref],
            )  # fmt: skip
            if rep.missing:
                extra["missing"] = list(rep.missing)
            if rep.pose_age_us is not None:
                extra["pose_age_us"] = float(rep.pose_age_us)
            if rep.pose_lag_us is not None:
                extra["pose_lag_us"] = float(rep.pose_lag_us)
            if rep.trusting:
                extra["trusting"] = True
            if rep.reaction_dropped:
                extra["reaction_dropped"] = True
        return (
            self._k_cmd,
            encode(
                "cmd",
                id=self.rid,
                seq=self._next(self._k_cmd),
                stamp=float(stamp),
                vx=vx,
                vy=vy,
                wz=float(wz),
                status=int(status),
                tick=int(tick),
                **extra,
            ),
        )

    def _telemetry_out(self, rep: TickReport) -> tuple:
        return (self._k_tel, encode("telemetry", **self._telemetry_fields(rep)))

    def _telemetry_fields(self, rep: TickReport) -> dict:
        h = self.h_values() if rep.p is not None and self.telemetry_h else {}
        fields = dict(
            id=self.rid,
            seq=self._next(self._k_tel),
            stamp=float(self.stamp),
            tick=rep.tick,
            status=rep.status,
            iterations=rep.iterations,
            step_us=float(rep.step_us),
            **({} if rep.pose_age_us is None else {"pose_age_us": float(rep.pose_age_us)}),
            **({} if rep.pose_lag_us is None else {"pose_lag_us": float(rep.pose_lag_us)}),
            **({"trusting": True} if rep.trusting else {}),
            **({"reaction_dropped": True} if rep.reaction_dropped else {}),
            u=[float(x) for x in rep.u],
            u_ref=[float(x) for x in rep.u_ref],
            h=h,
            dropped=self.drops.as_dict(),
            missing=rep.missing,
            timeouts=rep.timeouts,
            late=rep.late,
            waits_us=rep.waits_us,
            compute_us=float(rep.compute_us),
            skipped=self.skipped,
            errors=self.errors,
            human_clipped=self.human_clipped,
            method=self.method,
            schedule=self.schedule,
        )
        if self.on_telemetry is not None:
            self.on_telemetry(fields)  # e.g. the agent's Rerun logger (it only takes the dict)
        return fields

    def h_values(self) -> dict[str, float]:
        """This robot's barrier values at the tick's observation, named as in records (h_names)."""
        obs = self.obs
        if obs is None:
            return {}
        rows = getattr(self.solver, "rows", None)
        if getattr(self.solver, "obs", None) is not obs or rows is None:
            try:  # the solver's rows at this observation, else computed again
                rows = local_rows(self.view, obs)
            except Exception:  # noqa: BLE001
                return {}
        out: dict[str, float] = {}
        r = self.rid
        for e in rows.edge:
            lo, hi = sorted((r, e.partner + 1))
            out[f"{bar.FAMILY_NAMES[e.family]}:{lo}-{hi}"] = float(e.h)
        walls = iter(bar.ARENA_WALLS)
        sides = iter(bar.WEDGE_SIDES)
        n_ob = n_ex = 0
        for f, h in zip(rows.ind_family, rows.ind_h, strict=True):
            f = int(f)
            if f == bar.ARENA:
                name = f"arena:{r}:{next(walls)}"
            elif f == bar.WEDGE:
                name = f"wedge:{r}:{next(sides)}"
            elif f == bar.OBSTACLE:
                n_ob += 1
                name = f"obstacle:{n_ob}:{r}"
            else:
                n_ex += 1
                name = f"extra:{n_ex}:{r}"
            if math.isfinite(float(h)):
                out[name] = float(h)
        return out

    def shutdown(self) -> OUTPUT:
        """The fail-safe on exit: a zero command (status STOPPED)."""
        self._moving = False
        stamp = self.clock["stamp"] if self.clock is not None else 0.0
        return [self._cmd_out(max(self.last_tick, 0), stamp, 0.0, 0.0, 0.0, Status.STOPPED, None)]

    def _next(self, key: str) -> int:
        n = self._seq.get(key, 0)
        self._seq[key] = n + 1
        return n
