"""``cbfmix agent SCENARIO --id I``: one robot's agent process on Zenoh (wiring, loop, shutdown).

The control logic is :class:`cbfmix.agent.node.AgentNode`; this module only moves bytes.
Zenoh callbacks store: each appends ``(key, payload, receive time)`` to one queue under a
lock and notifies a condition (stack-notes 1.5, gotchas 7-9: callbacks stay tiny, the loop
does the work). They run inline on Zenoh's receive thread (see :func:`_inline`), so samples
reach the queue in the order they arrived. The loop drains the queue into the node,
publishes what ``poll`` returns, and sleeps on the condition until new input or the node's
next deadline.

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
import signal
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
)

from cbfmix import signals, transport
from cbfmix.protocol import Keys
from cbfmix.scenario import load_scenario

IDLE_WAIT = 0.1  # [s] the loop re-checks its stop flag at least this often
QUEUE_MAX = 100_000  # samples waiting for the loop; beyond this they are dropped ("overflow")
METHOD_CHOICES = ("half", "consensus", "dual", "admm")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--id", type=int, required=True, dest="robot", metavar="I", help="robot number, 1..N"
    )
    p.add_argument(
        "--method",
        choices=METHOD_CHOICES,
        default=None,
        help="distributed method (default: the scenario's if distributed, else admm)",
    )
    p.add_argument("--iterations", type=int, default=None, help="dual/admm: rounds per tick (K)")
    p.add_argument(
        "--round-timeout",
        type=float,
        default=None,
        metavar="S",
        help="[s] slot per solver step; step s is due s slots after the rounds start "
        "(default: 60%% of a period over all steps)",
    )
    p.add_argument(
        "--pose-timeout",
        type=float,
        default=DEFAULT_POSE_TIMEOUT,
        metavar="S",
        help=f"[s] own pose older than this (clock stamp - pose stamp) means stop "
        f"(default {DEFAULT_POSE_TIMEOUT})",
    )
    p.add_argument(
        "--state-timeout",
        type=float,
        default=None,
        metavar="S",
        help="[s] wait for the neighbours' states of a tick (default: 25%% of a period)",
    )
    p.add_argument(
        "--human-timeout",
        type=float,
        default=DEFAULT_HUMAN_TIMEOUT,
        metavar="S",
        help=f"[s] an older human command counts as zero (default {DEFAULT_HUMAN_TIMEOUT})",
    )
    p.add_argument(
        "--no-certify", action="store_true", help="dual/admm: apply the raw iterate (for study)"
    )
    p.add_argument(
        "--rerun-hz", type=float, default=10.0, metavar="HZ",
        help="with --rerun: at most this many tick reports per second (default 10)",
    )  # fmt: skip
    transport.add_common_arguments(p)


def build_node(args: argparse.Namespace, scenario=None) -> AgentNode:
    scn = scenario if scenario is not None else load_scenario(args.scenario)
    opts = {"certify": False} if getattr(args, "no_certify", False) else {}
    return AgentNode(
        scn,
        args.robot,
        method=args.method,
        iterations=args.iterations,
        round_timeout=args.round_timeout,
        pose_timeout=args.pose_timeout,
        state_timeout=args.state_timeout,
        human_timeout=args.human_timeout,
        keys=Keys(args.namespace),
        **opts,
    )


class ZenohAgent:
    """An :class:`AgentNode` on a Zenoh session: ``serve()`` blocks until ``stop()``."""

    def __init__(self, node: AgentNode, config: zenoh.Config):
        self.node = node
        self.config = config
        self._cond = threading.Condition()  # an RLock: stop() is safe inside a signal handler
        self._queue: list[tuple[str, bytes, float]] = []
        self._overflow = 0
        self._stop = False
        self.ready = threading.Event()  # set once subscribed and the token is declared
        self.session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.put_errors = 0

    # ------------------------------------------------------------------ callbacks (tiny)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
        except Exception:  # noqa: BLE001 - never raise into Zenoh
            return
        with self._cond:
            if len(self._queue) >= QUEUE_MAX:
                self._overflow += 1
                return
            self._queue.append(item)
            self._cond.notify()

    def matched(self) -> bool:
        """Every declared publisher has a matching subscriber (tests wait on this before tick 0)."""
        try:
            return bool(self._pubs) and all(
                p.matching_status.matching for p in list(self._pubs.values())
            )
        except Exception:  # noqa: BLE001 - session closed
            return False

    def stop(self) -> None:
        self._stop = True
        with self._cond:
            self._cond.notify_all()

    # ------------------------------------------------------------------ run

    def serve(self) -> int:
        """Open the session, run until stopped, fail safe and close on every path."""
        with transport.open_session(self.config) as s:
            self.session = s
            token = None
            try:
                for key in self.node.publications():
                    self._publisher(key)
                for key in self.node.subscriptions():
                    s.declare_subscriber(key, _inline(self._on_sample))
                token = s.liveliness().declare_token(self.node.keys.alive("agent", self.node.rid))
                self.ready.set()
                self._loop()
            finally:
                self._fail_safe()
                if token is not None:
                    try:
                        token.undeclare()
                    except Exception:  # noqa: BLE001
                        pass
                self.ready.set()
        return 0

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            # Control traffic (state, solver rounds, command) blocks rather than drops: with the
            # default DROP a put waits only 1 ms for one of the 2 queued batches of its priority,
            # so a burst of express messages on a loaded 2-core machine lost samples (measured in
            # the tests). Telemetry may drop; its own priority queue never delays control.
            telemetry = key == self.node.keys.telemetry(self.node.rid)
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

    def _loop(self) -> None:
        node = self.node
        while not self._stop:
            with self._cond:
                if not self._queue and not self._stop:
                    dl = node.deadline()
                    wait = IDLE_WAIT if dl is None else min(IDLE_WAIT, dl - time.monotonic())
                    if wait > 0.0:
                        self._cond.wait(wait)
                batch, self._queue = self._queue, []
                overflow, self._overflow = self._overflow, 0
            if self._stop:
                break
            for _ in range(overflow):
                node.drops.drop("overflow")
            for key, payload, t in batch:
                node.ingest(key, payload, t)
            while not self._stop:
                out = node.poll(time.monotonic())
                if out is None:
                    break
                for key, payload in out:
                    self._put(key, payload)

    def _fail_safe(self) -> None:
        """Zero command before anything is torn down."""
        try:
            for key, payload in self.node.shutdown():
                self._put(key, payload)
        except Exception:  # noqa: BLE001
            traceback.print_exc()


def _inline(fn):
    """Run the (tiny) callback on Zenoh's receive thread: samples reach the queue in wire order.

    With the default handler every subscriber has its own Python thread, and a clock published
    right after the poses of the same instant overtook its own pose in about a quarter of the
    ticks on a busy 2-core machine (measured); inline, the mocap bridge's pose-then-clock order
    holds. Inline callbacks also do not keep the process alive at exit (stack-notes gotcha 1).
    """
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:  # a binding without the (unstable) flag: the threaded default
        return fn


def run(args: argparse.Namespace) -> int:
    node = build_node(args)
    from cbfmix import viz

    try:
        sink = viz.parse_sink(args.rerun)
    except viz.VizError as exc:
        print(f"cbfmix agent {args.robot}: {exc}", file=sys.stderr)
        return 2
    logger = None
    if sink.enabled:
        if sink.kind == "serve":
            print(
                f"cbfmix agent {args.robot}: --rerun serve: an agent logs with connect:URL",
                file=sys.stderr,
            )
            return 2
        rid = args.recording_id or f"cbfmix-agent-{args.robot}"
        logger = viz.AgentLogger(sink, rid, args.robot, hz=args.rerun_hz)
        node.on_telemetry = logger.submit
    sys.setswitchinterval(0.0005)  # stack-notes gotcha 8: callbacks wait less for the GIL
    agent = ZenohAgent(node, transport.session_config(args))
    old: dict[int, object] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: agent.stop())
    # --parent-pid: the parent's exit stops the agent as SIGTERM does (cbfmix.signals)
    watch = signals.watch_parent(
        args.parent_pid,
        agent.stop,
        exit_after=signals.PARENT_GRACE,
        name=f"cbfmix agent {args.robot}",
    )
    try:
        return agent.serve()
    except Exception:  # noqa: BLE001 - report, but the session is already closed
        traceback.print_exc()
        return 1
    finally:
        if logger is not None:
            logger.close()
        if watch is not None:
            watch.cancel()
        for sig, h in old.items():
            signal.signal(sig, h)
