"""``cbfmix swarm SCENARIO``: the whole swarm on this machine as separate OS processes.

Starts, each with :mod:`subprocess` (``python -m cbfmix ...``, its own process group, stdout
and stderr into a log file, never a pipe), a router on ``tls/127.0.0.1:P``, the simulator,
the operator (if the scenario has a human), one agent per robot and last the mocap bridge,
all connecting to the router. By default (``--zenoh-mode neighbours``) each agent is a peer
linked directly to its graph neighbours and the simulator, the mocap bridge (started last)
links to the simulator and every agent, the launcher is a peer they all link to, gossip is
off everywhere, and the operator is a client of the router (which routes client to peer,
not peer to peer);
``client`` puts every process behind the router, ``peer`` meshes everything through gossip
(clients get a generated JSON5 config: the processes have no mode flag). Every child gets
the single-worker Zenoh runtime (``ZENOH_RUNTIME``, :mod:`cbfmix.transport`).
A run is secured by default (:mod:`cbfmix.security`, docs/security.md): a fresh CA and one
identity per process in a private temporary directory (outside the logs and the record,
removed at the end), every link mutual TLS, every process and the router enforcing the run's
access policy on their own links; ``--security DIR`` uses a lab's identities instead, and
``--insecure`` runs plain TCP without either (and says so).
It opens its own Zenoh session first (as described), waits on
liveliness tokens until every process has come up (the startup timeout names who is
missing), waits for tick 0's commands (the mocap bridge is started last so that every agent
hears clock 0), sends ``start`` on ``Keys.control()`` and runs until sim time reaches the
duration. Then it shuts everything down: SIGTERM to every process group (the simulator
first, the router last), SIGKILL after a grace period, every child reaped, within 2 s. The
same shutdown runs on Ctrl-C / SIGTERM and when a child exits early (the launcher names it,
its exit code and the last lines of its log, and exits non-zero; ``--after-failure S`` keeps
the others running and recorded S seconds first). The simulator gets ``--cmd-timeout`` of two
control periods (see ``CMD_TIMEOUT_PERIODS``). Every child also gets ``--parent-pid`` (the
launcher's pid): a launcher killed with SIGKILL cannot clean up, so each child watches it and
stops as on SIGTERM (zero command, token undeclared, session closed) within about 0.5 s of
its death, exiting hard 3 s later if that hangs (:mod:`cbfmix.signals`). The ``--rerun
serve`` viewer (the ``rerun`` binary) has no such flag and outlives a SIGKILLed launcher
(``--pids-file`` lists it).

While it runs it collects the run from the Zenoh traffic (truth, commands, telemetry, human
commands) and builds the foundation record (:class:`cbfmix.record.Record`) at control ticks:
``p``/``yaw``/``extra_p`` from the truth at the tick's sim step, ``u`` and ``status`` from the
agents' commands, ``u_ref`` and ``iterations`` from their telemetry, ``u_nom`` zeros (agents
do not publish it), ``h`` from the true positions with :class:`cbfmix.core.rows.RowBuilder`.
It prints the same summary as ``cbfmix simulate`` plus the achieved control rate (commanded
ticks per second of wall time, per agent) and the pose-to-command latency (command receipt
time minus the pose's ``wall`` stamp the agent returns as ``pose_wall``). ``--record DIR``
writes the record; ``summary.json`` adds ``processes`` (pids), ``latency_ms``,
``control_rate_hz``, ``tick_time_ms``, ``resources`` (CPU and memory per process) and
``failure``.

With ``--rerun`` the launcher logs the world view (:mod:`cbfmix.viz`) from the traffic it
receives, at most ``--rerun-hz`` frames per second; every child gets the run's recording id
and its own sink (``save:run.rrd`` -> ``run.agent-3.rrd`` per agent, ``serve`` -> the server's
gRPC URL), and each agent logs its own series under ``agents/<id>/``. The simulator, mocap
bridge and operator do not log: the launcher's world view already shows what they publish.

With ``--record DIR`` the record is written as the run goes (:class:`cbfmix.record.RecordWriter`):
every :data:`cbfmix.record.FLUSH_INTERVAL_S` the ticks that truth has passed by
``JOURNAL_LAG_S`` go to ``DIR/trace.journal`` and the summary so far to ``summary.json``
(``partial: true``); a SIGKILLed launcher leaves that partial record (``cbfmix plot`` reads it).

The simulator's truth is checked before it is used (:class:`TruthCheck`: the run's nonce,
increasing sequence numbers, consistent stamps near the launcher's clock, one Zenoh source);
refused truth makes the run UNTRUSTED. Agents that stop commanding make it STALLED
(:func:`cbfmix.record.stall_check`). The operator exiting is not a failure (reported as
``human.left``).

Exit codes: 0 safe run, 1 a violation, 2 usage, 3 a process failed (exited early, never came
up), 4 STALLED, 5 UNTRUSTED, 130 interrupted.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cbfmix import cliargs
from cbfmix.core.distributed.registry import MAX_ITERATIONS, names
from cbfmix.core.status import Status
from cbfmix.protocol import Keys, ProtocolError, decode, encode
from cbfmix.scenario import load_scenario

EXIT_OK, EXIT_UNSAFE, EXIT_USAGE, EXIT_PROCESS, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
DEFAULT_STARTUP_TIMEOUT = 90.0  # [s] wall: 50 agents importing numpy/scipy/piqp on 2 cores
ROUTER_TIMEOUT = 30.0  # [s] wall: the router alone (it imports little)
TERM_GRACE = 1.2  # [s] SIGTERM -> SIGKILL; with the router's own 0.5 s the total stays < 2 s
ROUTER_GRACE = 0.4
TICK0_WAIT = 5.0  # [s] wall: wait for clock 0 and every agent's tick-0 command before "start"
TICK0_AFTER_CLOCK = 1.0  # [s] wall: ... but at most this long once clock 0 was seen
STALL_TIMEOUT = 10.0  # [s] wall without sim time advancing: the run has failed
FINAL_WAIT = 0.5  # [s] wall: after the last tick, wait this long for its commands
LOG_TAIL = 12
PEER_MAX_AGENTS = 8  # before neighbours mode: --zenoh-mode auto meshed up to this many agents
LEASE_MS = 1000  # as transport.make_config: a hung process is noticed in about 1 s
# Every child in client mode talks to the router only (config/zenoh/swarm-client.json5 is the
# same file with a fixed port). In peer mode, gossip meshes every pair of processes: at N = 50
# that is ~1500 TCP links whose keep-alives and declarations starved 2 cores (load average
# above 100, liveliness tokens flapping for minutes as 1 s leases expired); through the router
# it is one link per process, for about 0.1 ms more per hop.
# The low-latency transport with QoS off (both ends of a link must agree, so the router has it
# too): measured about 1.5-2x cheaper per exchange than the default (bench_transport_floor.py).
CLIENT_JSON5 = """{{
  // cbfmix swarm: a child process in client mode, connected to the launcher's router only
  mode: "client",
  connect: {{ endpoints: ["{endpoint}"] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  timestamping: {{ enabled: true }},
  transport: {{
    link: {{ tx: {{ lease: {lease} }} }},
    unicast: {{ lowlatency: true, qos: {{ enabled: false }} }},
  }},
}}
"""
LOOP_SLEEP = 0.02  # [s] the launcher's loop; receipt times are taken in the callbacks
EXIT_STALLED, EXIT_UNTRUSTED = 4, 5  # the verdict codes (cbfmix.record.exit_code)
# Truth (the simulator's ground truth, the basis of the verdict) is checked before it is used;
# a message that fails a check is refused and makes the run UNTRUSTED. Same machine, same
# clock: a truth published more than TRUTH_WALL_FUTURE ahead of its receipt, or received more
# than TRUTH_WALL_LATE after its publication (STALL_TIMEOUT: later than that the run has failed
# anyway), has an invalid stamp.
TRUTH_WALL_FUTURE = 1.0  # [s]
TRUTH_WALL_LATE = 10.0  # [s]
STAMP_EPS = 1e-6  # [s] truth stamp vs step / sim.rate_hz
CLOCK_AHEAD_S = 1.0  # [s] sim time: a clock tick further ahead of the truth is not used
JOURNAL_LAG_S = 0.5  # [s] sim time: a tick is journaled once truth is this far past it
# The simulator holds a robot's latest command until it is this many control periods old. A
# command is computed for one period (the CBF's sampled-data argument assumes it is applied for
# one tick); the sim's own default (0.25 s, 12 periods at 50 Hz) let a robot whose agent fell
# behind coast on a stale command while its neighbours had stopped, and that broke a CM row
# (measured: k5_huil, admm K = 5, loaded machine, h down to -0.68). Two periods tolerate one
# late command (jitter) and stop the robot after a missed tick.
CMD_TIMEOUT_PERIODS = 2.0


# ------------------------------------------------------------------ arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.viz import DEFAULT_HZ, SINK_HELP

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--method",
        choices=names(),
        default=None,
        help="distributed method of the agents (default: the scenario's if distributed, else admm)",
    )
    p.add_argument(
        "--schedule",
        choices=("pipelined", "lockstep"),
        default=None,
        help="agents' schedule: pipelined (one solver exchange per tick) or lockstep (K rounds"
        " per tick); default: the scenario's, else lockstep with --iterations, else pipelined",
    )
    p.add_argument(
        "--iterations",
        type=cliargs.count(1, MAX_ITERATIONS),
        default=None,
        help="dual/admm, lockstep: rounds per tick (K)",
    )
    p.add_argument(
        "--duration",
        type=cliargs.seconds(),
        default=None,
        help="[s] sim time (default sim.duration_s)",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="write summary.json, trace.npz, meta.json (and logs/) here",
    )
    p.add_argument(
        "--rerun", default="off", metavar="SINK", help=f"Rerun sink: {SINK_HELP} (default off)"
    )
    p.add_argument(
        "--rerun-hz",
        type=cliargs.rate(),
        default=DEFAULT_HZ,
        metavar="HZ",
        help=f"world-view frames per second of wall time (default {DEFAULT_HZ:g})",
    )
    p.add_argument("--recording-id", default=None, help="Rerun recording id (default: a new one)")
    p.add_argument(
        "--zenoh-port",
        type=cliargs.count(1, 65535),
        default=None,
        metavar="P",
        help="router port on 127.0.0.1 (default: a free port)",
    )
    p.add_argument("--namespace", default="cbfmix", help="key prefix (default: cbfmix)")
    from cbfmix.security import add_security_arguments

    # secured by default: per-run identities, every process a mutual-TLS client of the router
    add_security_arguments(p, default_secure=True)
    p.add_argument(
        "--zenoh-mode",
        choices=("auto", "neighbours", "client", "peer"),
        default="auto",
        help="neighbours (auto, the default): agents, simulator, mocap bridge and launcher are"
        " peers linked where messages flow (agent-agent along the graph, agent-sim, mocap-sim,"
        " mocap-agent, launcher-all), gossip off, the operator a client of the router"
        " (low-latency transport everywhere); client: every process talks through the router"
        " only; peer:"
        " the processes mesh through gossip (N^2 links, Zenoh's default transport)",
    )
    p.add_argument(
        "--startup-timeout",
        type=cliargs.seconds(3600.0),
        default=DEFAULT_STARTUP_TIMEOUT,
        metavar="S",
        help=f"[s] wall for the processes to come up once the router listens"
        f" (default {DEFAULT_STARTUP_TIMEOUT:g})",
    )
    p.add_argument(
        "--round-timeout",
        type=cliargs.seconds(60.0, zero=True),
        default=None,
        metavar="S",
        help="passed to every agent (solver step slot)",
    )
    p.add_argument(
        "--state-timeout",
        type=cliargs.seconds(60.0, zero=True),
        default=None,
        metavar="S",
        help="passed to every agent (neighbours' state wait)",
    )
    p.add_argument(
        "--cmd-timeout",
        type=cliargs.seconds(60.0),
        default=None,
        metavar="S",
        help="[s] wall: the simulator stops a robot whose latest command is older"
        f" (default {CMD_TIMEOUT_PERIODS:g} control periods)",
    )
    p.add_argument(
        "--after-failure",
        type=cliargs.seconds(3600.0, zero=True),
        default=0.0,
        metavar="S",
        help="[s] wall: keep the others running (and recording) this long after a"
        " process died, then shut down (default 0)",
    )
    p.add_argument(
        "--log-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="child logs (default: DIR/logs with --record, else a temporary directory"
        " that is removed after a clean run)",
    )
    p.add_argument(
        "--pids-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the child pids as JSON here once they are started",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines, no summary")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


# ------------------------------------------------------------------ children


@dataclass
class Child:
    name: str  # "router", "sim", "mocap", "operator", "agent-3"
    kind: str  # liveliness kind
    ident: int  # liveliness id
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    started: float = 0.0
    killed: bool = False  # we sent SIGKILL

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def token(self) -> str:
        return f"{self.kind}/{self.ident}"

    def start(self, env: dict) -> None:
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "cbfmix", *self.argv],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                env=env,
                close_fds=True,
            )
        self.started = time.monotonic()

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def signal(self, sig: int) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)  # its own group: it and anything it started
        except (ProcessLookupError, PermissionError):
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def tail(self, n: int = LOG_TAIL) -> list[str]:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return []
        return [ln for ln in lines if ln.strip()][-n:]

    def describe_exit(self) -> str:
        rc = self.poll()
        if rc is None:
            return f"{self.name} (pid {self.pid}) is running"
        how = (
            f"killed by signal {-rc} ({signal.Signals(-rc).name})" if rc < 0 else f"exit code {rc}"
        )
        return f"{self.name} (pid {self.pid}) exited early: {how}"


def _kill_all(children: list[Child], grace: float) -> None:
    """SIGTERM every running child's group, SIGKILL after ``grace``, reap them all."""
    for c in children:
        c.signal(signal.SIGTERM)
    end = time.monotonic() + grace
    for c in children:
        if c.proc is None:
            continue
        try:
            c.proc.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    late = [c for c in children if c.proc is not None and c.poll() is None]
    for c in late:
        c.killed = True
        c.signal(signal.SIGKILL)
    for c in late:
        try:
            c.proc.wait(2.0)
        except subprocess.TimeoutExpired:
            pass


# ------------------------------------------------------------------ traffic collection


def _pct(x, q: float) -> float | None:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


@dataclass
class Collected:
    """Everything received, in plain containers (filled by :meth:`Collector.drain`)."""

    truth: dict[int, tuple] = field(default_factory=dict)  # sim step -> (p, yaw, extra, wall, recv)
    cmd: dict[tuple[int, int], tuple] = field(
        default_factory=dict
    )  # (rid, tick) -> (vx, vy, status, recv, pose_wall)
    tel: dict[tuple[int, int], dict] = field(default_factory=dict)  # (rid, tick) -> fields
    human: list[tuple[float, float, float]] = field(default_factory=list)  # (stamp, vx, vy)
    dropped: dict[int, dict] = field(default_factory=dict)  # rid -> newest cumulative counts
    clock_tick: int = -1
    last_truth: tuple | None = None  # (step, p, yaw, extra, wall, recv)
    refused: collections.Counter = field(default_factory=collections.Counter)
    # tick -> (N,) largest applied box-norm speed over the tick's sim steps (from the truth)
    speed: dict[int, np.ndarray] = field(default_factory=dict)
    untrusted: collections.Counter = field(default_factory=collections.Counter)  # by reason
    untrusted_first: list[dict] = field(default_factory=list)  # the first few, with details


UNTRUSTED_DETAILS = 10  # refused truth messages described in the summary (the rest counted)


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



TELEMETRY_EVERY = 10  # agents publish their full telemetry every this many ticks


def _report_of(m: dict, recv: float) -> dict:
    """The per-tick report a command carries (agent ``_cmd_out``), as a telemetry entry."""

    def num(v):
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    u_ref = m.get("u_ref")
    ok_ref = isinstance(u_ref, list) and len(u_ref) == 2 and all(num(x) is not None for x in u_ref)
    missing = m.get("missing")
    return {
        "status": m["status"],
        "iterations": m["iterations"] if isinstance(m["iterations"], int) else 0,
        "step_us": num(m.get("step_us")) or 0.0,
        "u": [float(m["vx"]), float(m["vy"])],
        "u_ref": [float(x) for x in u_ref] if ok_ref else [0.0, 0.0],
        "compute_us": num(m.get("compute_us")),
        "missing": missing if isinstance(missing, list) else [],
        "pose_age_us": num(m.get("pose_age_us")),
        "recv": recv,
    }

class Collector:
    """Zenoh callbacks (inline, tiny: append to a deque) and the decoding of what they stored."""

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
        self.alive_events: list[tuple[float, str, bool]] = []
        self._alive_lock = threading.Lock()
        self.subs: list = []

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
                self.alive_events.append((time.monotonic(), name, up))
        except Exception:  # noqa: BLE001
            pass

    def alive_now(self) -> set[str]:
        with self._alive_lock:
            return set(self.alive)

    def ever_alive(self) -> set[str]:
        """Tokens seen at least once (a token can flap while a loaded machine misses leases)."""
        with self._alive_lock:
            return {name for _, name, up in self.alive_events if up}

    def lost(self) -> int:
        """Token disappearances seen so far."""
        with self._alive_lock:
            return sum(1 for _, _, up in self.alive_events if not up)

    def subscribe(self, session) -> None:
        import zenoh

        def inline(fn):
            try:
                return zenoh.handlers.Callback(fn, indirect=False)
            except TypeError:
                return fn

        k = self.keys
        self.subs.append(session.declare_subscriber(k.truth(), inline(self.on_truth)))
        for key in (k.cmd("*"), k.telemetry("*"), k.human("*"), k.clock()):
            self.subs.append(session.declare_subscriber(key, inline(self.on_sample)))
        self.subs.append(
            session.liveliness().declare_subscriber(
                k.alive("*", "*"), inline(self.on_alive), history=True
            )
        )

    # ---- decoding (main thread)
    def drain(self) -> int:
        n = 0
        d = self.data
        while True:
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
                    m = decode("cmd", payload, key_ids=ids, valid_ids=self.valid)
                    tick = m.get("tick")
                    if isinstance(tick, int) and (m["id"], tick) not in d.cmd:
                        pw = m.get("pose_wall")
                        pw = float(pw) if isinstance(pw, (int, float)) else None
                        d.cmd[(m["id"], tick)] = (m["vx"], m["vy"], m["status"], recv, pw)
                        if "iterations" in m and (m["id"], tick) not in d.tel:
                            d.tel[(m["id"], tick)] = _report_of(m, recv)
                elif kind == "telemetry":
                    m = decode("telemetry", payload, key_ids=ids, valid_ids=self.valid)
                    key2 = (m["id"], m["tick"])
                    if key2 not in d.tel:
                        d.tel[key2] = {
                            "status": m["status"],
                            "iterations": m["iterations"],
                            "step_us": m["step_us"],
                            "u": m["u"],
                            "u_ref": m["u_ref"],
                            "compute_us": m.get("compute_us"),
                            "missing": m.get("missing"),
                            "pose_age_us": m.get("pose_age_us"),
                            "recv": recv,
                        }
                    d.dropped[m["id"]] = m["dropped"]
                elif kind == "human":
                    m = decode("human", payload, key_ids=ids, valid_ids=self.valid)
                    d.human.append((float(m["stamp"]), float(m["vx"]), float(m["vy"])))
                elif kind == "clock":
                    m = decode("clock", payload)
                    truth_tick = max(d.last_truth[0] // self.substeps if d.last_truth else 0, 0)
                    if m["tick"] < 0 or m["tick"] > truth_tick + max(1, CLOCK_AHEAD_S * self.rate):
                        d.refused["clock jump"] += 1  # a jump cannot freeze the launcher's view
                    else:
                        d.clock_tick = max(d.clock_tick, int(m["tick"]))
            except (ProtocolError, ValueError, TypeError) as exc:
                d.refused[getattr(exc, "reason", type(exc).__name__)] += 1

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
        if step % self.substeps == 0 and step not in d.truth:
            d.truth[step] = (p, yaw, ex, wall, recv)
        d.last_truth = (step, p, yaw, ex, wall, recv)
        ap = m.get("applied")
        if ap is not None and step > 0:  # the command the step (step - 1 -> step) integrated
            sp = np.abs(np.asarray(ap, dtype=float).reshape(self.n, 2)).max(axis=1)
            tick = (step - 1) // self.substeps
            old = d.speed.get(tick)
            d.speed[tick] = sp if old is None else np.maximum(old, sp)


# ------------------------------------------------------------------ the record


def build_record(scn, method: str, data: Collected, ticks: int, *, builder=None, start: int = 0):
    """The foundation record of the ticks ``start``..T-1, T <= ``ticks`` the tick after the last
    one with a truth sample (``start > 0``: a slice, for the journal; its ``extra_summary``
    covers the slice only)."""
    from cbfmix.core.rows import RowBuilder
    from cbfmix.record import Record
    from cbfmix.simulate import geometry

    builder = builder or RowBuilder(scn)
    rate = scn.control.rate_hz
    sub = scn.substeps
    have = sorted(s // sub for s in data.truth if s // sub < ticks)
    T = (have[-1] + 1) if have else 0
    ks = range(start, max(T, start))
    L = len(ks)
    N, E, M = scn.n, len(scn.extras), builder.m
    t = np.arange(start, start + L) / rate
    p = np.zeros((L, N, 2))
    yaw = np.zeros((L, N))
    extra_p = np.zeros((L, E, 2))
    truth_gap = np.zeros(L, dtype=bool)
    truth_wall = np.full(L, np.nan)  # the sim's publication time of the tick's truth [s]
    speed = np.zeros((L, N))  # the largest applied box-norm speed over the tick's sim steps
    before = [s for s in data.truth if s < start * sub]
    last = data.truth[max(before)] if before else None
    for j, k in enumerate(ks):
        got = data.truth.get(k * sub)
        if got is None:  # a dropped truth sample: hold the previous one (counted)
            truth_gap[j] = True
            got = last
        if got is None:
            got = next(data.truth[s] for s in sorted(data.truth))
        last = got
        p[j], yaw[j], extra_p[j] = got[0], got[1], got[2]
        if not truth_gap[j]:
            truth_wall[j] = got[3]
        sp = data.speed.get(k)
        if sp is not None:
            speed[j] = sp
    u = np.zeros((L, N, 2))
    u_ref = np.zeros((L, N, 2))
    status = np.full((L, N), int(Status.STOPPED), dtype=np.int64)
    have_cmd = np.zeros((L, N), dtype=bool)
    iterations = np.zeros((L, N), dtype=np.int64)
    step_us = np.full((L, N), np.nan)
    compute_us = np.full((L, N), np.nan)
    latency_ms = np.full((L, N), np.nan)
    missing_state = np.zeros((L, N), dtype=bool)  # a neighbour's state for the tick was missing
    for j, k in enumerate(ks):
        for i in range(N):
            c = data.cmd.get((i + 1, k))
            tel = data.tel.get((i + 1, k))
            if c is not None:
                u[j, i] = c[0], c[1]
                status[j, i] = c[2]
                have_cmd[j, i] = True
                if c[4] is not None:
                    latency_ms[j, i] = 1e3 * (c[3] - c[4])
            elif tel is not None:
                u[j, i] = tel["u"]
                status[j, i] = tel["status"]
            if tel is not None:
                u_ref[j, i] = tel["u_ref"]
                iterations[j, i] = tel["iterations"]
                step_us[j, i] = tel["step_us"]
                if tel["compute_us"] is not None:
                    compute_us[j, i] = tel["compute_us"]
                missing_state[j, i] = bool(tel.get("missing"))
    human = np.zeros((L, 2))
    if data.human:
        hs = sorted(data.human)
        stamps = np.array([x[0] for x in hs])
        for j in range(L):
            i = int(np.searchsorted(stamps, t[j] + 1e-9, side="right")) - 1
            if i >= 0:
                human[j] = hs[i][1], hs[i][2]
    h = np.zeros((L, M))
    for j in range(L):
        h[j] = builder.values(p[j], extra_p[j] if E else None)
    solve = (
        np.nan_to_num(
            np.nanmax(np.where(np.isnan(compute_us), -np.inf, compute_us), axis=1)
            if L
            else np.zeros(0),
            neginf=0.0,
        )
        * 1e-6
    )
    rec = Record(
        scenario=scn.name,
        method=method,
        rate_hz=rate,
        tolerance=scn.safety.tolerance,
        t=t,
        p=p,
        yaw=yaw,
        u=u,
        u_ref=u_ref,
        u_nom=np.zeros((L, N, 2)),
        human=human,
        extra_p=extra_p,
        h=h,
        h_names=list(builder.names),
        status=status,
        solve_time_s=solve,
        extra_arrays={
            "iterations": iterations,
            "step_us": step_us,
            "compute_us": compute_us,
            "pose_to_cmd_ms": latency_ms,
            "cmd_received": have_cmd,
            "truth_gap": truth_gap,
            "truth_wall": truth_wall,
            "missing_state": missing_state,
            "speed": speed,
        },
        geometry=geometry(scn),
        max_speed=scn.safety.max_speed,
    )
    rec.extra_summary = command_summary(rec.extra_arrays, status)
    return rec


def command_summary(arrays: dict, status: np.ndarray) -> dict:
    """Missing commands, truth gaps, iterations, compute time and statuses of swarm arrays."""
    have_cmd, iterations = arrays["cmd_received"], arrays["iterations"]
    compute_us = arrays["compute_us"]
    it = iterations[have_cmd]
    comp = compute_us[np.isfinite(compute_us)]
    return {
        "missing_commands": int((~have_cmd).sum()),
        "truth_gaps": int(arrays["truth_gap"].sum()),
        "iterations": {"p50": float(np.median(it)), "max": int(it.max())} if it.size else {},
        "compute_us_per_robot": {"p50": _pct(comp, 50), "p99": _pct(comp, 99)} if comp.size else {},
        "statuses": {
            Status(s).name if s in Status._value2member_map_ else str(s): int(c)
            for s, c in zip(*np.unique(status[have_cmd], return_counts=True), strict=True)
        },
    }


def timing_summary(
    scn, data: Collected, ticks: int, wall0: float | None, wall1: float | None
) -> dict:
    """Achieved control rate, tick time and pose-to-command latency from the received traffic."""
    N = scn.n
    rates, tick_ms, lat_all, per_agent, at_agent = [], [], [], [], []
    span = (wall1 - wall0) if (wall0 is not None and wall1 is not None) else None
    for i in range(1, N + 1):
        recv = [c[3] for (rid, k), c in data.cmd.items() if rid == i and k < ticks]
        lat = [
            1e3 * (c[3] - c[4])
            for (rid, k), c in data.cmd.items()
            if rid == i and k < ticks and c[4] is not None
        ]
        st = [v["step_us"] / 1e3 for (rid, k), v in data.tel.items() if rid == i and k < ticks]
        at_agent += [
            v["pose_age_us"] / 1e3
            for (rid, k), v in data.tel.items()
            if rid == i and k < ticks and isinstance(v.get("pose_age_us"), (int, float))
        ]
        if span and span > 0:
            inside = sum(1 for r in recv if wall0 <= r <= wall1)
            rates.append(inside / span)
        lat_all += lat
        tick_ms += st
        per_agent.append(
            {
                "id": i,
                "rate_hz": rates[-1] if rates else None,
                "tick_ms": {"p50": _pct(st, 50), "p99": _pct(st, 99)},
                "pose_to_cmd_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99)},
            }
        )
    return {
        "control_rate_hz": {
            "nominal": float(scn.control.rate_hz),
            "min": float(min(rates)) if rates else None,
            "median": float(np.median(rates)) if rates else None,
            "wall_s": span,
        },
        "tick_time_ms": {"p50": _pct(tick_ms, 50), "p99": _pct(tick_ms, 99)},
        "latency_ms": {
            "pose_to_cmd": {
                "p50": _pct(lat_all, 50),
                "p99": _pct(lat_all, 99),
                "max": _pct(lat_all, 100),
                "samples": len(lat_all),
            },
            # at the agent: the pose's publication -> the command's (no observer in the path)
            "pose_to_cmd_at_agent": {
                "p50": _pct(at_agent, 50),
                "p99": _pct(at_agent, 99),
                "samples": len(at_agent),
            },
        },
        "per_agent": per_agent,
    }


DEGRADED_HINT = 0.5  # above this share of DEGRADED robot-ticks the summary says why


def _fmt(v, unit: str, digits: int = 1) -> str:
    return "n/a" if v is None else f"{v:.{digits}f} {unit}"


def format_swarm(s: dict) -> str:
    """The lines the swarm adds to :func:`cbfmix.record.format_summary`."""
    pr = s.get("processes", {})
    agents = pr.get("agent", [])
    names = [f"{k} {v}" for k, v in pr.items() if k not in ("agent", "rerun") and v is not None]
    lines = [f"  processes: {len(names) + len(agents)} ({', '.join(names)}, agents {agents})"]
    r = s.get("control_rate_hz", {})
    lines.append(
        f"  control rate: min {_fmt(r.get('min'), 'Hz')}, median {_fmt(r.get('median'), 'Hz')}"
        f" per agent (nominal {r.get('nominal', 0):g} Hz, over {_fmt(r.get('wall_s'), 's')} wall)"
    )
    tt = s.get("tick_time_ms", {})
    lines.append(
        f"  agent tick time: p50 {_fmt(tt.get('p50'), 'ms', 2)}, p99 {_fmt(tt.get('p99'), 'ms', 2)}"
    )
    lat = s.get("latency_ms", {}).get("pose_to_cmd", {})
    lines.append(
        f"  pose-to-command latency: p50 {_fmt(lat.get('p50'), 'ms', 2)},"
        f" p99 {_fmt(lat.get('p99'), 'ms', 2)} ({lat.get('samples', 0)} commands, at the launcher)"
    )
    ag = s.get("latency_ms", {}).get("pose_to_cmd_at_agent", {})
    if ag.get("samples"):
        lines.append(
            f"    at the agents (pose published -> command published): p50"
            f" {_fmt(ag.get('p50'), 'ms', 2)}, p99 {_fmt(ag.get('p99'), 'ms', 2)}"
        )
    st, steps, n = s.get("statuses") or {}, s.get("steps") or 0, len(agents)
    if steps and n:
        total = steps * n
        miss = s.get("missing_commands") or 0
        lines.append(
            f"  robot-ticks OK: {100 * st.get('OK', 0) / total:.1f} %,"
            f" missing commands: {miss} ({100 * miss / total:.1f} %, counted as STOPPED)"
        )
    degraded = st.get("DEGRADED", 0) / (steps * n) if steps and n else 0.0
    if degraded > DEGRADED_HINT:
        lines.append(
            f"  note: {100 * degraded:.0f} % of robot-ticks DEGRADED: neighbour messages missed"
            " their deadlines\n        and the conservative rules ran (safe, not optimal); this"
            " machine is too slow for\n        this many message rounds per tick: fewer"
            " --iterations or more cores help\n        (README, 'Swarm scale')"
        )
    hu = s.get("human") or {}
    if hu.get("left"):
        after = hu.get("left_after_s")
        when = f" after {after:.1f} s" if after is not None else ""
        last = hu.get("last_t")
        lines.append(
            f"  human operator left{when} (last command at t = "
            f"{'n/a' if last is None else f'{last:.2f} s'}); not a failure: its input decays"
            " to zero and the robot holds formation"
        )
    if s.get("failure"):
        lines.append(f"  FAILURE: {s['failure']['message']}")
    return "\n".join(lines)


# ------------------------------------------------------------------ resources


def _resources(children: list[Child], before: dict | None = None) -> dict:
    """CPU time [s] and memory [MB] per running child (psutil, else /proc)."""
    out = {}
    try:
        import psutil
    except ImportError:  # pragma: no cover - psutil comes with rerun-sdk
        psutil = None
    targets = [(c.name, c.pid) for c in children if c.proc is not None and c.poll() is None]
    targets.append(("launcher", os.getpid()))
    for name, pid in targets:
        try:
            if psutil is not None:
                pr = psutil.Process(pid)
                ct = pr.cpu_times()
                cpu = ct.user + ct.system
                mem = pr.memory_info().rss / 2**20
                try:
                    pss = pr.memory_full_info().pss / 2**20
                except Exception:  # noqa: BLE001
                    pss = None
            else:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
                mem = int(fields[21]) * os.sysconf("SC_PAGE_SIZE") / 2**20
                pss = None
        except Exception:  # noqa: BLE001 - it may have just exited
            continue
        out[name] = {"cpu_s": cpu, "rss_mb": mem, "pss_mb": pss, "t": time.monotonic()}
    if before:
        for name, v in out.items():
            b = before.get(name)
            if b and v["t"] > b["t"]:
                v["cpu_percent"] = 100.0 * (v["cpu_s"] - b["cpu_s"]) / (v["t"] - b["t"])
    return out


# ------------------------------------------------------------------ the launcher


class SwarmError(Exception):
    """A process failed (never came up, exited early, sim stalled): exit 3."""


class Launcher:
    def __init__(self, args: argparse.Namespace):
        from cbfmix.agent.node import default_method
        from cbfmix.viz import parse_sink

        self.t_created = time.monotonic()
        self.args = args
        self.scn_path = Path(args.scenario).resolve()
        self.scn = load_scenario(self.scn_path)
        self.method = args.method or default_method(self.scn)
        self.sink = parse_sink(args.rerun)
        self.keys = Keys(args.namespace)
        self.port = args.zenoh_port or _free_port()
        # secured (the default): mutual TLS through the router only (cbfmix.security)
        self.secured = not getattr(args, "insecure", False)
        self.secrets = None  # the run's identities (RunSecrets), made in run()
        self.scheme = "tls" if self.secured else "tcp"  # of every endpoint of the run
        self.endpoint = f"{self.scheme}/127.0.0.1:{self.port}"
        self.recording_id = args.recording_id or f"cbfmix-{self.scn.name}-{uuid.uuid4().hex[:12]}"
        duration = args.duration if args.duration is not None else self.scn.sim.duration_s
        self.ticks = int(round(duration * self.scn.control.rate_hz))
        self.end_step = self.ticks * self.scn.substeps  # the run ends once truth reaches it
        self.duration = duration
        from cbfmix.team import plan_for

        # the agents resolve the same plan from the same scenario; it is passed explicitly
        plan = plan_for(self.scn, self.method, schedule=args.schedule, iterations=args.iterations)
        self.schedule = plan.schedule
        # K as the agents use it (lockstep methods with rounds only)
        self.iterations = plan.iterations if (not plan.pipelined and plan.spec.rounds) else None
        period = 1.0 / self.scn.control.rate_hz
        self.cmd_timeout = float(
            args.cmd_timeout if args.cmd_timeout is not None else CMD_TIMEOUT_PERIODS * period
        )
        self.quiet = args.quiet
        self.stop = threading.Event()
        self.stop_reason = ""
        self.failure: dict | None = None
        self.children: list[Child] = []
        self.server = None
        self.wall0 = self.wall1 = None
        self.res0: dict | None = None
        self.res1: dict = {}
        self.temp_logs = False
        self.token_losses = 0
        self.nonce = uuid.uuid4().hex  # the simulator stamps its truth with it (TruthCheck)
        self.writer = None  # RecordWriter with --record: the record as the run goes
        self.j_next = 0  # the next tick to journal
        self.j_chunks: list[dict] = []
        self.human_left: dict | None = None  # the operator exited during the run
        self.alive_at_end: set[str] = set()
        if args.log_dir is not None:
            self.log_dir = Path(args.log_dir)
        elif args.record is not None:
            self.log_dir = Path(args.record) / "logs"
        else:
            self.log_dir = Path(tempfile.mkdtemp(prefix="cbfmix-swarm-"))
            self.temp_logs = True
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.zenoh_mode = args.zenoh_mode
        if self.zenoh_mode == "auto":
            self.zenoh_mode = "neighbours"
        self.zenoh_file = self._zenoh_config()
        self.agent_ports: dict[int, int] = {}  # neighbours mode: agent id -> listen port
        self.hub_ports: dict[str, int] = {}  # neighbours mode: sim, mocap -> listen port
        if self.zenoh_mode == "neighbours":
            self.agent_ports = {i: _free_port() for i in range(1, self.scn.n + 1)}
            # the launcher too: it receives the truth, every command and all telemetry
            self.hub_ports = {"sim": _free_port(), "mocap": _free_port(), "launcher": _free_port()}

    def say(self, msg: str) -> None:
        if not self.quiet:
            el = time.monotonic() - self.t_created
            print(f"cbfmix swarm [{el:5.1f} s]: {msg}", file=sys.stderr, flush=True)

    # ---- children
    def _common(self, name: str, agent: int | None = None) -> list[str]:
        from cbfmix.viz import child_sink

        url = self.server.grpc_url if self.server is not None else None
        out = [*self._parent(), "--connect", self.endpoint, *self._security_args()]
        if self.hub_ports and name != "operator":  # the launcher listens before any child
            out += ["--connect", f"{self.scheme}/127.0.0.1:{self.hub_ports['launcher']}"]
        if agent is not None and self.zenoh_mode == "neighbours":
            out += self._agent_links(agent)
        elif name in self.hub_ports:  # sim, mocap: a peer every agent links to
            out += ["--listen", f"{self.scheme}/127.0.0.1:{self.hub_ports[name]}", "--no-gossip"]
            if name == "mocap":  # started last: it links to the simulator (its truth source;
                # the router does not forward peer to peer) and to every agent, all listening
                out += ["--connect", f"{self.scheme}/127.0.0.1:{self.hub_ports['sim']}"]
                for _, port in sorted(self.agent_ports.items()):
                    out += ["--connect", f"{self.scheme}/127.0.0.1:{port}"]
        elif self.zenoh_file is not None:
            out += ["--zenoh-config", str(self.zenoh_file)]
        elif self.secured:  # peer mode: a secured process without --listen is a client
            out += ["--listen", f"{self.scheme}/127.0.0.1:0"]
        out += [
            "--namespace",
            self.keys.ns,
            "--recording-id",
            self.recording_id,
            "--rerun",
            child_sink(self.sink, name, url),
        ]
        return out

    def _agent_links(self, i: int) -> list[str]:
        """Neighbours mode: agent i listens on its port and links to each graph neighbour with
        a smaller id (one link per edge) and to the simulator; gossip off (the mocap bridge
        links to every agent).
        The router does not forward between two peers (measured: a peer mocap bridge got no
        truth from a peer simulator through it), so every pair of peers that exchanges
        messages is linked directly; clients (operator, launcher) reach peers through it."""
        out = ["--listen", f"{self.scheme}/127.0.0.1:{self.agent_ports[i]}", "--no-gossip"]
        for j in sorted(self._graph_neighbours(i)):
            if j < i:
                out += ["--connect", f"{self.scheme}/127.0.0.1:{self.agent_ports[j]}"]
        # the commands go to the simulator (started before the agents) over a direct link;
        # the mocap bridge (started last) links to every agent itself
        out += ["--connect", f"{self.scheme}/127.0.0.1:{self.hub_ports['sim']}"]
        return out

    def _graph_neighbours(self, i: int) -> set[int]:
        """1-based ids of the robots agent i exchanges states and solver messages with."""
        if not hasattr(self, "_nbrs"):
            from cbfmix.core.distributed.view import robot_view

            self._nbrs = {}
            for r in range(self.scn.n):  # the agent's own peers (AgentNode.peers)
                v = robot_view(self.scn, r)
                ids = set(v.neighbours) | set(v.formation_neighbours)
                self._nbrs[r + 1] = {j + 1 for j in ids}
        return self._nbrs[i]

    def _security_args(self) -> list[str]:
        """Every child's ``--security DIR`` (the run's or the lab's identities) or
        ``--insecure``; each child picks its own role's identity from DIR."""
        if not self.secured:
            return ["--insecure"]
        return ["--security", str(self._security_dir())]

    def _security_dir(self) -> Path:
        if self.args.security is not None:  # a lab's identities (cbfmix identities)
            return Path(self.args.security)
        if self.secrets is None:  # a plan made outside run() (its atexit hook removes them)
            self._make_secrets()
        return self.secrets.directory

    def _make_secrets(self) -> None:
        """Secured runs: a fresh CA and one identity per process in a private temporary
        directory (not under the logs or the record), removed at the end (:meth:`run`)."""
        from cbfmix import security

        if not self.secured:
            self.say(
                "INSECURE (--insecure): plain TCP, no authentication, no access control: any"
                " process that reaches these ports can command the robots"
            )
            return
        if self.secrets is not None:  # made already (a plan before the run)
            return
        if self.args.security is None:
            roles = security.roles_for(self.scn.n, operator=self.scn.human is not None)
            self.secrets = security.RunSecrets(roles, acl=security.acl_config(roles, self.keys))
            what = "per-run CA and identities, removed at the end"
        else:
            what = f"the identities in {self.args.security}"
        self.launcher_identity = security.load_identity(self._security_dir(), "launcher")
        self.say(f"secured: mutual TLS ({what}); each process enforces the run's access policy")

    def _remove_secrets(self) -> None:
        if self.secrets is not None:
            self.secrets.remove()
            self.secrets = None

    def _parent(self) -> list[str]:
        """``--parent-pid`` for every child: each stops cleanly once this launcher is gone, even
        killed with SIGKILL (:mod:`cbfmix.signals`); a launcher that can clean up still does."""
        return ["--parent-pid", str(os.getpid())]

    def _zenoh_config(self) -> Path | None:
        """Client and neighbours modes: a JSON5 client config for every child that is not an
        agent in neighbours mode (the processes have no mode flag)."""
        if self.zenoh_mode not in ("client", "neighbours"):
            return None
        f = self.log_dir / "zenoh-client.json5"
        f.write_text(CLIENT_JSON5.format(endpoint=self.endpoint, lease=LEASE_MS))
        return f

    def _plan(self) -> list[Child]:
        scn, s = self.scn, str(self.scn_path)
        d = self.log_dir
        kids = [
            Child(
                "router",
                "router",
                0,
                ["router", "--listen", self.endpoint, "--namespace", self.keys.ns, *self._parent()]
                + self._security_args(),
                d / "router.log",
            )
        ]
        kids.append(
            Child(
                "sim",
                "sim",
                0,
                [
                    "sim",
                    s,
                    "--cmd-timeout",
                    repr(self.cmd_timeout),
                    "--run-nonce",
                    self.nonce,
                    *self._common("sim"),
                ],  # fmt: skip
                d / "sim.log",
            )
        )
        if scn.human is not None:
            kids.append(
                Child(
                    "operator",
                    "operator",
                    0,
                    ["operator", s, "--input", "script", *self._common("operator")],
                    d / "operator.log",
                )
            )
        for i in range(1, scn.n + 1):
            argv = ["agent", s, "--id", str(i), "--method", self.method]
            argv += ["--schedule", self.schedule, "--telemetry-every", str(TELEMETRY_EVERY)]
            if self.args.iterations is not None:
                argv += ["--iterations", str(self.args.iterations)]
            if self.args.round_timeout is not None:
                argv += ["--round-timeout", repr(float(self.args.round_timeout))]
            if self.args.state_timeout is not None:
                argv += ["--state-timeout", repr(float(self.args.state_timeout))]
            kids.append(
                Child(
                    f"agent-{i}",
                    "agent",
                    i,
                    argv + self._common(f"agent-{i}", agent=i),
                    d / f"agent-{i}.log",
                )
            )
        kids.append(
            Child(
                "mocap",
                "mocap",
                0,
                ["mocap", s, "--source", "sim", *self._common("mocap")],
                d / "mocap.log",
            )
        )
        return kids

    def processes(self) -> dict:
        by = {c.name: c.pid for c in self.children}
        out = {
            "router": by.get("router"),
            "sim": by.get("sim"),
            "mocap": by.get("mocap"),
            "operator": by.get("operator"),
            "agent": [c.pid for c in self.children if c.kind == "agent"],
        }
        if self.server is not None and self.server.pid is not None:
            out["rerun"] = self.server.pid
        return out

    def _write_pids(self) -> None:
        if self.args.pids_file is None:
            return
        f = Path(self.args.pids_file)
        tmp = f.with_suffix(f.suffix + ".tmp")
        tmp.write_text(json.dumps(self.processes()) + "\n")
        os.replace(tmp, f)

    def _env(self) -> dict:
        from cbfmix.transport import use_single_worker_runtime

        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        # Zenoh's runtimes on one worker thread per process (an explicit ZENOH_RUNTIME wins)
        use_single_worker_runtime(env)
        # one BLAS thread per process (unless the caller chose): every process here is
        # single-threaded numerics on tiny matrices, and N processes x cores BLAS threads only
        # compete for the same 2 cores
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        return env

    def _check_children(self, *, startup: bool = False) -> None:
        """A child that exited before shutdown is a failure: record it and stop the run."""
        if self.failure is not None:
            return
        for c in self.children:
            rc = c.poll()
            if rc is None:
                continue
            if c.kind == "operator" and not startup and self.wall0 is not None:
                # a human leaving is not a failure: the agents decay the human input to zero
                # and the team holds formation; it is reported in the summary
                if self.human_left is None:
                    self.human_left = {"returncode": rc, "after_s": time.time() - self.wall0}
                    self.say(f"the operator left ({c.describe_exit()}); the run goes on")
                continue
            tail = c.tail()
            msg = c.describe_exit() + (" during start-up" if startup else "")
            self.failure = {
                "message": msg,
                "name": c.name,
                "pid": c.pid,
                "returncode": rc,
                "log": str(c.log),
                "log_tail": tail,
                "t_wall": time.monotonic(),
            }
            print(f"cbfmix swarm: {msg}; last lines of {c.log}:", file=sys.stderr, flush=True)
            for ln in tail or ["(nothing)"]:
                print(f"    {ln}", file=sys.stderr)
            sys.stderr.flush()
            return

    def _start_router(self, env: dict) -> None:
        router = self.children[0]
        router.start(env)
        self._write_pids()
        timeout = max(self.args.startup_timeout, ROUTER_TIMEOUT)
        end = time.monotonic() + timeout
        while True:
            try:
                if "listening on" in router.log.read_text(errors="replace"):
                    return
            except OSError:
                pass
            if router.poll() is not None:
                self._check_children(startup=True)
                raise SwarmError(self.failure["message"])
            if self.stop.is_set():
                raise SwarmError("interrupted")
            if time.monotonic() > end:
                raise SwarmError(
                    f"the router did not start listening on {self.endpoint} within"
                    f" {timeout:g} s (log: {router.log})"
                )
            time.sleep(0.02)

    def _wait_alive(self, col: Collector, wanted: list[Child], timeout: float) -> None:
        end = time.monotonic() + timeout
        need = {c.token: c for c in wanted}
        last_report = time.monotonic()
        while True:
            seen = col.ever_alive()
            missing = [c for tok, c in need.items() if tok not in seen]
            if not missing:
                return
            self._check_children(startup=True)
            if self.failure is not None:
                raise SwarmError(self.failure["message"])
            if self.stop.is_set():
                raise SwarmError("interrupted")
            now = time.monotonic()
            if now > end:
                names = ", ".join(f"{c.name} (pid {c.pid}, log {c.log})" for c in missing[:10])
                more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
                raise SwarmError(
                    f"start-up timeout after {timeout:g} s: no liveliness token from {names}{more}"
                )
            if now - last_report > 5.0:
                last_report = now
                names = ", ".join(c.name for c in missing[:6])
                names += " ..." if len(missing) > 6 else ""
                self.say(f"waiting for {len(missing)} of {len(need)} processes ({names})")
            time.sleep(0.02)

    # ---- the run
    def run(self) -> int:
        import zenoh

        from cbfmix import transport
        from cbfmix.core.rows import RowBuilder
        from cbfmix.viz import RerunServer, WorldLogger

        t_launch = time.monotonic()
        env = self._env()
        builder = RowBuilder(self.scn)
        if self.sink.kind == "serve":
            self.server = RerunServer(log_file=self.log_dir / "rerun-server.log").start()
            self.say(f"Rerun web viewer: {self.server.web_url}  (gRPC {self.server.grpc_url})")
        self._make_secrets()  # before the plan: the children's --security DIR
        self.children = self._plan()
        viz = None
        col = Collector(self.keys, self.scn, nonce=self.nonce)
        if self.args.record is not None:
            from cbfmix.record import RecordWriter
            from cbfmix.simulate import geometry

            header = {
                "scenario": self.scn.name, "method": self.method,
                "rate_hz": float(self.scn.control.rate_hz),
                "tolerance": self.scn.safety.tolerance, "h_names": list(builder.names),
                "max_speed": self.scn.safety.max_speed,
            }  # fmt: skip
            self.writer = RecordWriter(self.args.record, header, geometry(self.scn))
        try:
            self._start_router(env)
            if self.zenoh_mode == "neighbours":  # a peer the simulator, mocap, agents link to
                conf = transport.make_config(
                    listen=[f"{self.scheme}/127.0.0.1:{self.hub_ports['launcher']}"],
                    connect=[self.endpoint],
                    gossip=False,
                )
            elif self.zenoh_mode == "client":
                conf = transport.make_config(mode="client", connect=[self.endpoint])
            else:
                conf = transport.make_config(
                    listen=[f"{self.scheme}/127.0.0.1:0"], connect=[self.endpoint]
                )
            if self.secured:
                from cbfmix import security

                ident = self.launcher_identity
                security.apply(conf, ident, acl=security.load_policy(ident))
            with transport.open_session(conf) as session:
                col.subscribe(session)
                ctl = session.declare_publisher(
                    self.keys.control(), congestion_control=zenoh.CongestionControl.BLOCK
                )
                mocap = self.children[-1]
                first = [c for c in self.children[1:] if c is not mocap]
                for c in first:
                    c.start(env)
                self._write_pids()
                self.say(
                    f"started {len(self.children) - 1} processes on {self.endpoint}"
                    f" (logs in {self.log_dir}, recording id {self.recording_id});"
                    " waiting for them to come up"
                )
                if self.sink.enabled:  # import rerun (0.5 s) while the children start
                    viz = WorldLogger(
                        self.scn,
                        self.sink,
                        self.recording_id,
                        hz=self.args.rerun_hz,
                        grpc_url=self.server.grpc_url if self.server else None,
                        row_names=list(builder.names),
                    )
                self._wait_alive(col, self.children[:-1], self.args.startup_timeout)
                mocap.start(env)
                self._write_pids()
                left = self.args.startup_timeout - (time.monotonic() - t_launch)
                self._wait_alive(col, [mocap], max(left, 10.0))
                self.say(
                    f"all {len(self.children)} processes live after"
                    f" {time.monotonic() - t_launch:.1f} s: "
                    + ", ".join(f"{k} {v}" for k, v in self.processes().items())
                )
                if viz is not None:
                    viz.text(
                        f"swarm {self.scn.name}: {self.method}, {len(self.children)} processes"
                    )
                self._tick0(col)
                self._loop(col, ctl, builder, viz)
        except SwarmError as exc:
            if self.stop.is_set():
                self.stop_reason = "interrupted"
            elif self.failure is None:  # (a child's exit was reported when it was seen)
                self.failure = {"message": str(exc), "name": None, "pid": None, "returncode": None}
                print(f"cbfmix swarm: {exc}", file=sys.stderr, flush=True)
        finally:
            self.token_losses = col.lost()  # before shutdown: every token goes then
            self.alive_at_end = col.alive_now()
            t_down = time.monotonic()
            self.shutdown()
            self._remove_secrets()  # every child has stopped: nobody reads them any more
            self.say(f"all processes stopped in {time.monotonic() - t_down:.2f} s")
            if viz is not None:
                if self.failure:
                    viz.text(self.failure["message"], level="ERROR")
                viz.close()
            if self.server is not None:
                self._serve_hold()
                self.server.stop()
            col.drain()
        return self._report(col, builder)

    def _tick0(self, col: Collector) -> None:
        """Wait (bounded) for every agent's command of tick 0, so the record starts complete."""
        end = time.monotonic() + TICK0_WAIT
        n = self.scn.n
        clock_seen = False
        while time.monotonic() < end and not self.stop.is_set():
            col.drain()
            if all((i, 0) in col.data.cmd for i in range(1, n + 1)):
                return
            if not clock_seen and col.data.clock_tick >= 0:  # clock 0 is out: a short wait
                clock_seen = True
                end = min(end, time.monotonic() + TICK0_AFTER_CLOCK)
            self._check_children()
            if self.failure is not None:
                raise SwarmError(self.failure["message"])
            time.sleep(0.01)
        got = sum((i, 0) in col.data.cmd for i in range(1, n + 1))
        self.say(f"tick 0: {got} of {n} agents commanded before start (going on)")

    def _loop(self, col: Collector, ctl, builder, viz) -> None:
        data = col.data
        seq = 0
        started = False
        t_start_sent = -1e9
        t_last_truth_change = time.monotonic()
        last_step = -1
        fail_end = None
        end_reached_at = None
        t_sent0 = time.monotonic()
        progress_next = time.monotonic() + 2.0
        while True:
            now = time.monotonic()
            col.drain()
            self._journal(col, builder)
            lt = data.last_truth
            step = lt[0] if lt is not None else -1
            if step != last_step:
                last_step = step
                t_last_truth_change = now
            if not started and step > 0:
                started = True
                self.wall0 = time.time()
                self.res0 = _resources(self.children)
                k = self.iterations
                self.say(
                    f"running {self.duration:g} s of sim time ({self.method}, {self.schedule}"
                    f"{'' if k is None else f', K = {k}'})"
                )
            if not started and now - t_start_sent > 0.25:  # resend until sim time moves
                if now - t_sent0 > STALL_TIMEOUT:
                    raise SwarmError(
                        f"the simulator did not start within {STALL_TIMEOUT:g} s of"
                        f" the start command (log: {self.children[1].log})"
                    )
                ctl.put(encode("control", id=0, seq=seq, stamp=0.0, command="start"))
                seq += 1
                t_start_sent = now
            if started and now - t_last_truth_change > STALL_TIMEOUT:
                raise SwarmError(
                    f"sim time stopped advancing for {STALL_TIMEOUT:g} s at step {step}"
                )
            if viz is not None and lt is not None and viz.due(now):
                self._viz_frame(viz, data, builder, lt)
            # end of the run
            if step >= self.end_step and end_reached_at is None:
                end_reached_at = now
                self.wall1 = time.time()
                self.res1 = _resources(self.children, self.res0)
            if end_reached_at is not None:
                k = self.ticks - 1
                done = all(
                    (i, k) in data.cmd for i in range(1, self.scn.n + 1) if self._agent_alive(i)
                )
                if done or now - end_reached_at > FINAL_WAIT:
                    self.stop_reason = "done"
                    return
            if self.stop.is_set():
                self.stop_reason = "interrupted"
                self.say("interrupted: shutting down")
                self.wall1 = self.wall1 or time.time()
                self.res1 = self.res1 or _resources(self.children, self.res0)
                return
            self._check_children()
            if self.failure is not None and fail_end is None:
                fail_end = now + max(0.0, self.args.after_failure)
                if self.args.after_failure > 0:
                    self.say(f"keeping the others running for {self.args.after_failure:g} s")
            if fail_end is not None and now >= fail_end:
                self.stop_reason = "failure"
                self.wall1 = self.wall1 or time.time()
                self.res1 = self.res1 or _resources(self.children, self.res0)
                return
            if started and now > progress_next and not self.quiet and sys.stderr.isatty():
                progress_next = now + 2.0
                self.say(f"t = {step / self.scn.sim.rate_hz:6.2f} s")
            time.sleep(LOOP_SLEEP)

    def _journal(self, col: Collector, builder) -> None:
        """With --record, every FLUSH_INTERVAL_S: the ticks that truth has passed by
        JOURNAL_LAG_S (their commands are in by then) to the journal, and the summary so far."""
        w = self.writer
        if w is None or not w.due():
            return
        from cbfmix.record import Record

        d = col.data
        lt = d.last_truth
        lag = int(math.ceil(JOURNAL_LAG_S * self.scn.control.rate_hz))
        k_hi = min(self.ticks, lt[0] // self.scn.substeps + 1 - lag) if lt is not None else 0
        if k_hi > self.j_next:
            part = build_record(self.scn, self.method, d, k_hi, builder=builder, start=self.j_next)
            if part.steps:
                arrays = part.arrays()
                w.append(arrays)
                self.j_chunks.append(arrays)
                self.j_next += part.steps
        if not self.j_chunks:
            w.flush()
            return
        so_far = {k: np.concatenate([c[k] for c in self.j_chunks]) for k in self.j_chunks[0]}
        rec = Record.from_arrays(w.header, so_far, {})
        rec.partial = True
        rec.extra_summary = command_summary(so_far, so_far["status"])
        rec.extra_summary.update(self._trust_summary(col))
        rec.extra_summary.update(
            {
                "processes": self.processes(),
                "failure": self.failure_public(),
                "stopped": "running",
                "recording_id": self.recording_id,
                "schedule": self.schedule,
                "iterations_k": self.iterations,
            }
        )
        w.flush(rec.summary())

    def _trust_summary(self, col: Collector) -> dict:
        """Untrusted truth, refusals and the human operator: what only the launcher saw."""
        d = col.data
        return {
            "untrusted_truth": dict(d.untrusted),
            "untrusted_truth_first": list(d.untrusted_first),
            "truth_source": col.truth_check.source,
            "launcher_refused": dict(d.refused),
            "human": self._human_summary(d),
        }

    def _human_summary(self, d: Collected) -> dict | None:
        """The operator's commands as received: how many, when the last came, the longest gap,
        and whether the operator left (its process exited, or its token was gone at the end)."""
        if self.scn.human is None:
            return None
        stamps = np.sort(np.array([x[0] for x in d.human], dtype=float))
        present = "operator/0" in (self.alive_at_end or {"operator/0"})
        return {
            "commands": int(stamps.size),
            "first_t": float(stamps[0]) if stamps.size else None,
            "last_t": float(stamps[-1]) if stamps.size else None,
            "longest_gap_s": float(np.diff(stamps).max()) if stamps.size > 1 else None,
            "left": self.human_left is not None or not present,
            "left_after_s": None if self.human_left is None else self.human_left["after_s"],
        }

    def _agent_alive(self, i: int) -> bool:
        c = next((c for c in self.children if c.kind == "agent" and c.ident == i), None)
        return c is not None and c.poll() is None

    def _viz_frame(self, viz, data: Collected, builder, lt) -> None:
        step, p, yaw, ex, wall, recv = lt
        n = self.scn.n
        tick = step // self.scn.substeps
        u = np.zeros((n, 2))
        u_ref = np.zeros((n, 2))
        it = np.full(n, np.nan)
        st = np.full(n, np.nan)
        lat = np.full(n, np.nan)
        for i in range(n):
            for k in (tick, tick - 1, tick - 2):  # the newest tick that has telemetry
                tel = data.tel.get((i + 1, k))
                if tel is not None:
                    u[i], u_ref[i] = tel["u"], tel["u_ref"]
                    it[i], st[i] = tel["iterations"], tel["step_us"] / 1e3
                    c = data.cmd.get((i + 1, k))
                    if c is not None and c[4] is not None:
                        lat[i] = 1e3 * (c[3] - c[4])
                    break
        hum = np.array(data.human[-1][1:]) if data.human else None
        try:
            h = builder.values(p, ex if len(self.scn.extras) else None)
            viz.frame(
                tick=tick,
                t=step / self.scn.sim.rate_hz,
                p=p,
                yaw=yaw,
                extra_p=ex if len(ex) else None,
                h=h,
                human=hum,
                u=u,
                u_ref=u_ref,
                iterations=it,
                step_ms=st,
                pose_to_cmd_ms=lat,
                truth_age_ms=1e3 * (recv - wall),
            )
        except Exception as exc:  # noqa: BLE001 - logging must never end the run
            print(f"cbfmix swarm: rerun logging failed, disabled: {exc}", file=sys.stderr)
            viz.enabled = False

    def _serve_hold(self) -> None:
        """With ``--rerun serve`` on a terminal, keep the viewer up until Ctrl-C."""
        if not (sys.stdin.isatty() and sys.stderr.isatty()) or self.stop_reason == "interrupted":
            return
        print(
            f"cbfmix swarm: run over; the viewer stays at {self.server.web_url} - Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        self.stop.clear()
        self.stop.wait()

    def shutdown(self) -> None:
        """Every child stopped and reaped: router last; SIGKILL after the grace period."""
        others = [c for c in self.children if c.kind != "router"]
        sim = [c for c in others if c.kind == "sim"]
        for c in sim:  # freeze the plant first: nothing moves while the controllers go
            c.signal(signal.SIGTERM)
        _kill_all(others, TERM_GRACE)
        _kill_all([c for c in self.children if c.kind == "router"], ROUTER_GRACE)

    # ---- the report
    def _report(self, col: Collector, builder) -> int:
        data = col.data
        rec = build_record(self.scn, self.method, data, self.ticks, builder=builder)
        timing = timing_summary(self.scn, data, self.ticks, self.wall0, self.wall1)
        per_agent = timing.pop("per_agent")
        res = self.res1 or {}
        for a in per_agent:
            r = res.get(f"agent-{a['id']}", {})
            a["cpu_percent"] = r.get("cpu_percent")
            a["rss_mb"] = r.get("rss_mb")
            a["pss_mb"] = r.get("pss_mb")
        drops: collections.Counter = collections.Counter()
        for dct in data.dropped.values():
            drops.update({k: int(v) for k, v in dct.items()})
        rec.extra_summary.update(timing)
        rec.extra_summary.update(
            {
                "processes": self.processes(),
                "per_agent": per_agent,
                "resources": {
                    k: {kk: vv for kk, vv in v.items() if kk != "t"} for k, v in res.items()
                },
                "agents_dropped": dict(drops),
                "failure": self.failure_public(),
                **self._trust_summary(col),
                "stopped": self.stop_reason or ("failure" if self.failure else "?"),
                "recording_id": self.recording_id,
                "rerun": str(self.sink),
                "zenoh": {
                    "router": self.endpoint,
                    "mode": self.zenoh_mode,
                    # mutual TLS + access policy (cbfmix.security), or --insecure
                    "security": "mtls" if self.secured else "insecure",
                    "liveliness_losses": self.token_losses,
                },
                "iterations_k": self.iterations,
                "schedule": self.schedule,
                "cmd_timeout_s": self.cmd_timeout,
                "logs": str(self.log_dir),
            }
        )
        summary = rec.summary()
        if self.writer is not None:
            self.writer.finish(rec)  # trace.npz, summary.json, meta.json; the journal goes
        if self.args.json:
            print(json.dumps(summary))
        elif not self.quiet:
            from cbfmix.record import format_summary

            if rec.steps:
                print(format_summary(summary))
                print(format_swarm(summary))
            else:
                print("cbfmix swarm: no tick was recorded", file=sys.stderr)
            if self.args.record is not None:
                print(
                    f"record written to {self.args.record}/ (summary.json, trace.npz, meta.json,"
                    f" logs/); plot with: cbfmix plot {self.args.record}"
                )
            if self.sink.kind == "save":
                print(f"rerun recording: {self.sink.target} (recording id {self.recording_id})")
        if self.stop_reason == "interrupted":
            rc = EXIT_INTERRUPTED
        elif self.failure is not None:
            rc = EXIT_PROCESS
        else:
            from cbfmix.record import exit_code

            rc = exit_code(summary)  # 0 SAFE, 1 VIOLATED, 4 STALLED, 5 UNTRUSTED
        if self.temp_logs:
            if rc == EXIT_OK:
                shutil.rmtree(self.log_dir, ignore_errors=True)
            else:
                print(f"cbfmix swarm: child logs kept in {self.log_dir}", file=sys.stderr)
        return rc

    def failure_public(self) -> dict | None:
        if self.failure is None:
            return None
        return {k: v for k, v in self.failure.items() if k != "t_wall"}


def _free_port() -> int:
    from cbfmix.transport import free_port

    return free_port()


def run(args: argparse.Namespace) -> int:
    from cbfmix.viz import VizError

    if args.iterations is not None and args.iterations < 0:
        print("cbfmix swarm: --iterations must be >= 0", file=sys.stderr)
        return EXIT_USAGE
    if not args.startup_timeout > 0:
        print("cbfmix swarm: --startup-timeout must be > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        launcher = Launcher(args)
    except VizError as exc:
        print(f"cbfmix swarm: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ProtocolError as exc:  # a bad --namespace
        print(f"cbfmix swarm: --namespace: {exc}", file=sys.stderr)
        return EXIT_USAGE
    sys.setswitchinterval(0.0005)  # receipt stamps are taken in Zenoh callbacks (gotcha 8)
    old = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum, frame):  # noqa: ARG001
            launcher.stop_reason = launcher.stop_reason or "interrupted"
            launcher.stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    try:
        return launcher.run()
    except VizError as exc:  # the Rerun server would not start (nothing else was started)
        print(f"cbfmix swarm: {exc}", file=sys.stderr)
        return EXIT_PROCESS
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
