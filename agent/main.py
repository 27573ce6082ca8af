"""``cbfmix agent SCENARIO --id I``: one robot's agent process on Zenoh (wiring, loop, shutdown).

The control logic is :class:`cbfmix.agent.node.AgentNode`; this module only moves bytes.
Everything the agent receives arrives in **one** ``FifoChannel`` subscriber, its *inbox*
(``Keys.inbox(I)`` = ``{ns}/agent/*/to/**/{I}/**``, which covers the solver messages
``solver(*, I)``), drained by blocking ``recv()`` on the loop thread: no Python runs on Zenoh's
receive thread for that traffic, and the loop wakes as soon as a sample is in (measured:
about half the per-exchange cost of Python callbacks + a condition,
``benchmarks/bench_transport_floor.py``). The node's other subscriptions (clock, own pose,
neighbour states, human, extra agents) are forwarded into the inbox by a tiny inline callback
(a session-local put with the original key in the attachment), so they keep their wire order
(pose before the clock of the same instant). ``recv()`` has no timeout: a small timer thread
wakes the loop at the node's next deadline (and on stop) with a session-local put on
``Keys.wake(I)``, which the inbox matches. The loop drains the inbox into the node, publishes
what ``poll`` returns (one publisher per key, declared once at start) and blocks again.

On the pipelined schedule the inbox is *quiet*: a tick uses only the solver messages of earlier
ticks, so the loop blocks on the frames' own channel (a ``FifoChannel`` subscriber on
``Keys.frame()``: nothing is forwarded, no Python runs on Zenoh's thread for any of the agent's
traffic), where the timer wakes it with a session-local empty sample that carries an
attachment (no mocap frame has one). The inbox and the human commands wait in channels of
their own, read with ``try_recv()`` when the loop wakes, at least every ``QUIET_DRAIN``, and
once more after the tick's publications (so that the next frame finds the messages that are
already in decoded). A neighbour's message or a human command never wakes it
(docs/protocol.md 3.6).

Start-up: publishers, then subscribers, then the liveliness token ``{ns}/alive/agent/{id}``,
so a process that sees the token knows the agent is subscribed. Shutdown (SIGINT, SIGTERM,
the ``--parent-pid`` process gone, an exception, or :meth:`ZenohAgent.stop` from a test): the
zero command first (the process that owns the actuators owns the fail-safe), then the token
is undeclared and the session closed. A clean signal stop exits 0.

``--rerun save:FILE|connect:URL`` logs this agent's own series (barrier values, status,
iterations, step and compute times, state waits) with :class:`cbfmix.viz.AgentLogger`, on a
thread of its own and rate-limited (``--rerun-hz``), so the control loop never waits for it;
``cbfmix swarm`` gives every agent the run's recording id and a sibling file or the server.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import traceback
from pathlib import Path

import zenoh
from cbfmix.agent.node import (
    DEFAULT_HUMAN_TIMEOUT,
    DEFAULT_POSE_TIMEOUT,
    AgentNode,
    decode_sample,
)

from cbfmix import cliargs, realtime, signals, transport
from cbfmix.core.distributed.registry import MAX_ITERATIONS, names
from cbfmix.errors import CbfmixError
from cbfmix.protocol import Keys
from cbfmix.scenario import MAX_ROBOTS, load_scenario

IDLE_WAIT = 0.1  # [s] the timer thread re-checks the stop flag at least this often
ROUTES_MAX = 4096  # hosted: keys whose recipients are remembered
QUEUE_MAX = 100_000  # inbox capacity; when full, Zenoh's receive thread waits (nothing is lost)
# The timer thread fires this long before a deadline, and the loop spins out what is left: on
# this VM a timed wait wakes 60-120 us late (timer slack 50 us) and the wake put -> recv() hop
# costs about 80 us more (measured: the loop woke 210 us p50 after its deadline without this)
WAKE_EARLY = 0.00015  # [s]
# Pipelined: the solver inbox is drained when the loop wakes for a frame, a human command or a
# deadline, and at least this often, so that it never fills while the robot stands idle
QUIET_DRAIN = 0.1  # [s]
PR_SET_TIMERSLACK = 29


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--id",
        type=cliargs.robot_range(MAX_ROBOTS),
        required=True,
        dest="robots",
        metavar="I|A-B",
        help="robot number, 1..N; A-B hosts robots A to B in this process (one session, one"
        " loop, each robot its own agent node, keys and fail-safe)",
    )
    p.add_argument(
        "--method",
        choices=names(),
        default=None,
        help="distributed method (default: the scenario's if distributed, else admm)",
    )
    p.add_argument(
        "--schedule",
        choices=("pipelined", "lockstep"),
        default=None,
        help="pipelined: one solver exchange per tick, never waiting for a message of this tick;"
        " lockstep: K rounds per tick (default: the scenario's control.schedule, else lockstep"
        " with --iterations, else pipelined)",
    )
    p.add_argument(
        "--iterations",
        type=cliargs.count(1, MAX_ITERATIONS),
        default=None,
        help="dual/admm, lockstep: rounds per tick (K)",
    )
    p.add_argument(
        "--round-timeout",
        type=cliargs.seconds(60.0, zero=True),
        default=None,
        metavar="S",
        help="[s] slot per solver step; step s is due s slots after the rounds start "
        "(default: 60%% of a period over all steps)",
    )
    p.add_argument(
        "--pose-timeout",
        type=cliargs.seconds(60.0),
        default=DEFAULT_POSE_TIMEOUT,
        metavar="S",
        help=f"[s] own pose older than this (clock stamp - pose stamp) means stop "
        f"(default {DEFAULT_POSE_TIMEOUT})",
    )
    p.add_argument(
        "--state-timeout",
        type=cliargs.seconds(60.0, zero=True),
        default=None,
        metavar="S",
        help="[s] wait for the neighbours' states of a tick (default: 25%% of a period)",
    )
    p.add_argument(
        "--human-timeout",
        type=cliargs.seconds(3600.0),
        default=DEFAULT_HUMAN_TIMEOUT,
        metavar="S",
        help=f"[s] an older human command counts as zero (default {DEFAULT_HUMAN_TIMEOUT})",
    )
    p.add_argument(
        "--no-certify", action="store_true", help="dual/admm: apply the raw iterate (for study)"
    )
    p.add_argument(
        "--telemetry-every",
        type=cliargs.count(1, 1000),
        default=1,
        metavar="N",
        help="publish the full telemetry every N ticks (default 1); each command carries its"
        " tick's status, iterations, times and u_ref in any case",
    )
    p.add_argument(
        "--telemetry-h",
        action="store_true",
        help="send this robot's barrier values in every telemetry message (default: only when"
        " logging to Rerun; the launcher computes them from the simulator's truth)",
    )
    p.add_argument(
        "--rerun-hz", type=cliargs.rate(), default=10.0, metavar="HZ",
        help="with --rerun: at most this many tick reports per second (default 10)",
    )  # fmt: skip
    transport.add_common_arguments(p)


def robot_ids(args: argparse.Namespace) -> tuple[int, ...]:
    """The robots this process hosts (``--id I`` or ``--id A-B``)."""
    return tuple(args.robots)


def build_nodes(args: argparse.Namespace, scenario=None) -> list[AgentNode]:
    """One node per hosted robot (an id beyond the scenario's robots is a one-line error)."""
    scn = scenario if scenario is not None else load_scenario(args.scenario)
    ids = robot_ids(args)
    if len(ids) > 1 and ids[-1] > scn.n:
        raise CbfmixError(f"--id {ids[0]}-{ids[-1]}: scenario {scn.name!r} has robots 1..{scn.n}")
    return [build_node(args, scn, rid) for rid in ids]


def build_node(args: argparse.Namespace, scn, rid: int) -> AgentNode:
    opts = {"certify": False} if getattr(args, "no_certify", False) else {}
    return AgentNode(
        scn,
        rid,
        method=args.method,
        iterations=args.iterations,
        schedule=getattr(args, "schedule", None),
        round_timeout=args.round_timeout,
        pose_timeout=args.pose_timeout,
        state_timeout=args.state_timeout,
        human_timeout=args.human_timeout,
        keys=Keys(args.namespace),
        **opts,
    )


class _Waker:
    """A thread that wakes the loop (a session-local put on the wake key) at a deadline.

    ``due(t)`` arms it for monotonic time ``t`` (None: disarmed); ``kick()`` fires it now.
    """

    def __init__(self, publisher, stopped):
        self._pub = publisher
        self._stopped = stopped  # callable: the agent is stopping (fire, keep firing)
        self._cond = threading.Condition()  # an RLock: kick() is safe inside a signal handler
        self._due: float | None = None
        self._kicked = False
        self._done = False
        self.fired = 0
        self._thread = threading.Thread(target=self._run, name="cbfmix-agent-waker", daemon=True)
        self._thread.start()

    def due(self, t: float | None) -> None:
        with self._cond:
            if t == self._due:
                return
            earlier = t is not None and (self._due is None or t < self._due)
            self._due = t
            if earlier:
                self._cond.notify()

    def kick(self) -> None:
        with self._cond:
            self._kicked = True
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._done = True
            self._cond.notify()
        self._thread.join(1.0)

    def _run(self) -> None:
        _fine_timer_slack()
        while True:
            with self._cond:
                while True:
                    if self._done:
                        return
                    now = time.monotonic()
                    if self._kicked or self._stopped():
                        self._kicked = False
                        break
                    if self._due is not None and now >= self._due - WAKE_EARLY:
                        self._due = None
                        break
                    wait = IDLE_WAIT if self._due is None else self._due - WAKE_EARLY - now
                    self._cond.wait(min(wait, IDLE_WAIT))
            try:
                self._pub.put(b"", attachment=transport.WAKE)
                self.fired += 1
            except Exception:  # noqa: BLE001 - the session is closing
                return


class ZenohAgent:
    """One or several :class:`AgentNode` on one Zenoh session: ``serve()`` blocks until ``stop()``.

    Several nodes (``cbfmix agent --id A-B``, the swarm's ``--agents-per-process``) share the
    session, one inbox (:meth:`Keys.host_inbox`, every solver message of the run, so that the
    co-hosted nodes' messages to each other are delivered inside the process), one timer and
    one loop: a sample goes to every node that subscribes to its key (decoded once), and each
    node is polled in turn. A key no hosted node subscribes to (a message for a robot hosted
    elsewhere) is dropped and counted in ``unrouted``. Each node keeps its own publishers,
    liveliness token and fail-safe zero command.
    """

    def __init__(
        self,
        node: AgentNode | list[AgentNode],
        config: zenoh.Config,
        *,
        quiet_drain: float = QUIET_DRAIN,
    ):
        self.nodes = list(node) if isinstance(node, (list, tuple)) else [node]
        if not self.nodes or len({n.rid for n in self.nodes}) != len(self.nodes):
            raise ValueError("a host needs at least one node and distinct robot ids")
        self.node = self.nodes[0]
        self.config = config
        self._stop = False
        self.ready = threading.Event()  # set once subscribed and the tokens are declared
        self.session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._waker: _Waker | None = None
        self._local: set[str] = set()  # session-local publishers (wake, forward)
        self.put_errors = 0
        keys = self.node.keys
        self.hosted = len(self.nodes) > 1
        self.inbox_key = keys.host_inbox() if self.hosted else keys.inbox(self.node.rid)
        # pipelined: solver messages are only read at the next tick, so they wait in a channel
        # of their own that never wakes the loop; frames, human commands and the timer do
        self.quiet_inbox = all(n.pipelined for n in self.nodes)
        self.quiet_drain = quiet_drain
        self.wakeups = 0  # the loop's returns from its blocking recv()
        self.timer_wakes = 0  # of which the timer's (or a sample shaped like its wake)
        if self.quiet_inbox:  # the loop blocks on the frames themselves; the timer puts there
            self.wakeup_key = self.wake_key = keys.frame()
            self.forward_key = None  # the other keys wait in channels of their own (quiet)
        else:
            self.wakeup_key = self.inbox_key
            self.wake_key = keys.wake(self.node.rid)
            self.forward_key = keys.forward(self.node.rid)
        self.forwarded = 0  # samples that came through the inline forwarding callback (lockstep)
        self.unrouted = 0  # hosted: samples for no hosted node (not malformed: not ours)
        self._routes: dict[str, tuple[AgentNode, ...]] = {}
        self._subs = [(n, [zenoh.KeyExpr(k) for k in n.subscriptions()]) for n in self.nodes]
        self._telemetry_keys = {keys.telemetry(n.rid) for n in self.nodes}

    @property
    def name(self) -> str:
        return f"cbfmix {_who([n.rid for n in self.nodes])}"

    # ------------------------------------------------------------------ forwarding (tiny)

    def _forwarder(self, pub: zenoh.Publisher):
        def forward(sample: zenoh.Sample) -> None:
            try:  # the payload is passed on as it is (no copy into Python bytes)
                pub.put(sample.payload, attachment=str(sample.key_expr))
            except Exception:  # noqa: BLE001 - never raise into Zenoh
                pass

        return forward

    def matched(self) -> bool:
        """Every remote publisher has a matching subscriber (tests wait on this before tick 0)."""
        try:
            pubs = [p for k, p in list(self._pubs.items()) if k not in self._local]
            return bool(pubs) and all(p.matching_status.matching for p in pubs)
        except Exception:  # noqa: BLE001 - session closed
            return False

    def stop(self) -> None:
        self._stop = True
        w = self._waker
        if w is not None:
            w.kick()

    # ------------------------------------------------------------------ run

    def serve(self) -> int:
        """Open the session, run until stopped, fail safe and close on every path."""
        with transport.open_session(self.config) as s:
            self.session = s
            tokens: list = []
            try:
                with transport.declaring(self.name):
                    wakeups, quiet = self._declare(s, tokens)
                realtime.freeze_heap()  # no full collection walks the imported modules mid-run
                self.ready.set()
                self._loop(wakeups, quiet)
            finally:
                if self._waker is not None:
                    self._waker.close()
                self._fail_safe()
                for token in tokens:
                    try:
                        token.undeclare()
                    except Exception:  # noqa: BLE001
                        pass
                self.ready.set()
        return 0

    def _declare(self, s: zenoh.Session, tokens: list) -> tuple:
        """Every publisher and subscriber, the waker, then one liveliness token per node.

        Returns the channel the loop blocks on and, pipelined, the quiet solver inbox."""
        for node in self.nodes:
            for key in node.publications():
                self._publisher(key)
        local = zenoh.Locality.SESSION_LOCAL
        fifo = zenoh.handlers.FifoChannel
        wake = s.declare_publisher(self.wake_key, allowed_destination=local)
        self._local.add(self.wake_key)
        inbox = s.declare_subscriber(self.inbox_key, fifo(QUEUE_MAX))
        covers = zenoh.KeyExpr(self.inbox_key)
        wanted = dict.fromkeys(k for n in self.nodes for k in n.subscriptions())
        others = [k for k in wanted if not covers.includes(zenoh.KeyExpr(k))]
        if self.quiet_inbox:
            # pipelined: the loop blocks on the frames' own channel (no Python on Zenoh's
            # thread, no local put between a frame and the loop); the solver messages and the
            # human commands wait in channels the loop reads when a frame (or the timer) wakes it
            wakeups = s.declare_subscriber(self.wakeup_key, fifo(QUEUE_MAX))
            quiet = [inbox] + [
                s.declare_subscriber(k, fifo(QUEUE_MAX)) for k in others if k != self.wakeup_key
            ]
        else:
            wakeups, quiet = inbox, None
            fwd = s.declare_publisher(self.forward_key, allowed_destination=local)
            self._local.add(self.forward_key)
            forward = self._forwarder(fwd)
            for key in others:  # once each: a sample is forwarded once for every node
                s.declare_subscriber(key, transport.inline(forward))
        self._waker = _Waker(wake, lambda: self._stop)
        for node in self.nodes:
            tokens.append(s.liveliness().declare_token(node.keys.alive("agent", node.rid)))
        return wakeups, quiet

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            # Control traffic (state, solver rounds, command) blocks rather than drops: with the
            # default DROP a put waits only 1 ms for queue space, and a burst of express messages
            # on a loaded 2-core machine lost samples (measured in the tests). Telemetry may
            # drop. Priorities only matter on links that use QoS (not the low-latency default).
            telemetry = key in self._telemetry_keys
            pub = self.session.declare_publisher(
                key,
                express=True,
                priority=zenoh.Priority.DATA if telemetry else zenoh.Priority.INTERACTIVE_HIGH,
                congestion_control=zenoh.CongestionControl.DROP
                if telemetry
                else zenoh.CongestionControl.BLOCK,
            )
            self._pubs[key] = pub
        return pub

    def _put(self, key: str, payload: bytes) -> None:
        try:
            self._publisher(key).put(payload)
        except Exception as exc:  # noqa: BLE001 - a failed put must not end the loop
            self.put_errors += 1
            if self.put_errors <= 3:
                print(f"cbfmix agent {self.node.rid}: put on {key} failed: {exc}", file=sys.stderr)

    def _take(self, sample, batch: list) -> None:
        key = str(sample.key_expr)
        if key == self.wake_key and (not self.quiet_inbox or transport.is_wake(sample)):
            # the timer's wake (pipelined: on the frame key, transport.WAKE; one of that shape
            # from elsewhere only wakes the loop, as the timer's)
            self.timer_wakes += 1
            return
        if key == self.forward_key:
            att = sample.attachment
            if att is None:
                return
            key = att.to_string()
            self.forwarded += 1
        batch.append((key, sample.payload.to_bytes()))

    def _route(self, key: str) -> tuple[AgentNode, ...]:
        """The hosted nodes that subscribe to ``key`` (cached; the cache is bounded, since any
        process may publish keys of its own under the inbox)."""
        if not self.hosted:
            return (self.node,)  # the node itself refuses (and counts) what is not for it
        nodes = self._routes.get(key)
        if nodes is None:
            try:
                ke = zenoh.KeyExpr(key)
                nodes = tuple(n for n, subs in self._subs if any(ke.intersects(s) for s in subs))
            except Exception:  # noqa: BLE001 - not a key expression: nobody's
                nodes = ()
            if len(self._routes) < ROUTES_MAX:
                self._routes[key] = nodes
        return nodes

    def _deliver(self, key: str, payload: bytes, now: float) -> None:
        nodes = self._route(key)
        if len(nodes) == 1:
            nodes[0].ingest(key, payload, now)
        elif nodes:  # decoded once, validated once, handed to each node
            node = nodes[0]
            sample = decode_sample(node.keys, key, payload, node.valid_ids)
            for n in nodes:
                n.accept(sample, now)
        else:
            self.unrouted += 1

    def _deadline(self) -> float | None:
        dls = [d for n in self.nodes if (d := n.deadline()) is not None]
        return min(dls) if dls else None

    def _loop(self, wakeups, quiet=None) -> None:
        """Block on ``wakeups`` (everything, or pipelined: all but the solver messages, which
        ``quiet`` holds until the loop wakes), deliver what came, publish what the nodes say.
        Within a batch the quiet inbox goes first: the messages a tick consumes were sent at
        earlier ticks, before the frame that starts it."""
        waker, nodes = self._waker, self.nodes
        while not self._stop:
            batch: list[tuple[str, bytes]] = []
            dl = self._deadline()
            wake_at = dl
            if quiet is not None:
                drain = time.monotonic() + self.quiet_drain
                wake_at = drain if dl is None else min(dl, drain)
            first = None
            if wake_at is None or wake_at > time.monotonic():
                waker.due(wake_at)
                try:
                    first = wakeups.recv()  # blocks: a sample, a wake or the stop
                    self.wakeups += 1
                except zenoh.ZError:  # the session was closed under us
                    break
            if quiet is not None:
                self._take_quiet(quiet, batch)
            woke = len(batch)
            if first is not None:
                self._take(first, batch)
            while (smp := wakeups.try_recv()) is not None:
                self._take(smp, batch)
            if self._stop:
                break
            if len(batch) == woke and dl is not None:  # the timer's wake, early: spin it out
                while 0.0 < dl - time.monotonic() <= 2 * WAKE_EARLY:
                    pass
            now = time.monotonic()
            for key, payload in batch:
                self._deliver(key, payload, now)
            for node in nodes:
                while not self._stop:
                    out = node.poll(time.monotonic())
                    if out is None:
                        break
                    for key, payload in out:
                        self._put(key, payload)
            if quiet is not None:
                self._pre_drain(quiet)

    def _take_quiet(self, quiet, batch: list) -> None:
        """Pipelined: everything waiting in the quiet channels (the inbox first)."""
        for ch in quiet:
            while (smp := ch.try_recv()) is not None:
                self._take(smp, batch)

    def _pre_drain(self, quiet) -> None:
        """Pipelined, after the tick's publications: ingest the neighbours' messages that are
        already in, so that the next frame finds them decoded and stored (they are used only
        from the next tick on, and would otherwise be decoded between that frame and its
        command). Those that come later wait in the quiet inbox as before."""
        batch: list[tuple[str, bytes]] = []
        self._take_quiet(quiet, batch)
        if batch:
            now = time.monotonic()
            for key, payload in batch:
                self._deliver(key, payload, now)

    def _fail_safe(self) -> None:
        """Zero command before anything is torn down."""
        for node in self.nodes:
            try:
                for key, payload in node.shutdown():
                    self._put(key, payload)
            except Exception:  # noqa: BLE001 - the next node's zero command still goes out
                traceback.print_exc()


def _who(ids: list[int]) -> str:
    """``agent 3`` or ``agents 1-6``: the process's robots, for its messages."""
    return f"agent {ids[0]}" if len(ids) == 1 else f"agents {ids[0]}-{ids[-1]}"


def _say_what_it_waits_for(agent: ZenohAgent, config) -> None:
    """One line at start-up: where it connects and what it waits for (an agent is silent
    until its first tick, which may be long when the router or the mocap bridge is not up)."""
    import json

    try:
        eps = json.loads(config.get_json("connect/endpoints") or "[]")
    except Exception:  # noqa: BLE001 - a config without the field
        eps = []
    if isinstance(eps, dict):
        eps = [e for v in eps.values() for e in v]
    node = agent.node
    first = "frames" if node.pipelined else "clock and pose"
    where = ", ".join(map(str, eps)) or "no endpoint (listening only)"
    ids = [n.rid for n in agent.nodes]
    who = _who(ids)
    robots = f"robot {ids[0]} stays" if len(ids) == 1 else f"robots {ids[0]}-{ids[-1]} stay"
    print(
        f"cbfmix {who}: connecting to {where}; waiting for the mocap bridge's"
        f" {first} on {node.keys.ns}/ ({robots} at zero until then)",
        file=sys.stderr,
        flush=True,
    )


def _fine_timer_slack() -> None:
    """This thread's timed waits end within microseconds of their timeout (Linux; else no-op)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(PR_SET_TIMERSLACK, 1000, 0, 0, 0)  # 1 us instead of 50 us
    except Exception:  # noqa: BLE001 - not Linux: the default slack
        pass


def run(args: argparse.Namespace) -> int:
    nodes = build_nodes(args)
    ids = robot_ids(args)
    name = f"cbfmix {_who(ids)}"
    from cbfmix import viz

    try:
        sink = viz.parse_sink(args.rerun)
    except viz.VizError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    logger = None
    if sink.enabled:
        if sink.kind == "serve":
            print(f"{name}: --rerun serve: an agent logs with connect:URL", file=sys.stderr)
            return 2
        rec_id = args.recording_id or f"cbfmix-agent-{ids[0]}"
        logger = viz.AgentLogger(sink, rec_id, ids, hz=args.rerun_hz)
    for node in nodes:
        if logger is not None:
            node.on_telemetry = logger.submit
        node.telemetry_h = logger is not None or bool(getattr(args, "telemetry_h", False))
        node.telemetry_every = int(getattr(args, "telemetry_every", 1))
    sys.setswitchinterval(0.0005)  # callbacks wait less for the GIL (5 ms by default)
    config = transport.session_config(args)
    # nothing reads an agent's own timestamps: without them, whoever receives its commands
    # stamps each on arrival (the launcher's pose-to-command latency, cbfmix.swarm.collect)
    config.insert_json5("timestamping/enabled", "false")
    agent = ZenohAgent(nodes, config)
    _say_what_it_waits_for(agent, agent.config)
    # --parent-pid: the parent's exit stops the agent as SIGTERM does (cbfmix.signals)
    watch = signals.watch_parent(
        args.parent_pid, agent.stop, exit_after=signals.PARENT_GRACE, name=name
    )
    try:
        with signals.on_signals(agent.stop):
            return agent.serve()
    except Exception:  # noqa: BLE001 - report, but the session is already closed
        traceback.print_exc()
        return 1
    finally:
        if logger is not None:
            logger.close()
        if watch is not None:
            watch.cancel()
