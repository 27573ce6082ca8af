"""Zenoh sessions for cbfmix processes: loopback defaults, multicast off, always closed.

Every config made here binds 127.0.0.1 and disables multicast scouting (multicast leaves the
machine) unless the caller passes endpoints explicitly. :func:`open_session` is a context
manager; sessions opened through it are also tracked so tests (and ``atexit``) can close any
leaked one, because a process with an open session and a callback subscriber hangs at exit.

Transport defaults (measured, ``benchmarks/bench_transport_floor.py``; docs/protocol.md 3.6):
``transport/unicast/lowlatency`` on with QoS off (both ends must agree, else the link falls back
to the default transport), and every process command runs Zenoh's runtimes on two worker
threads of one runtime (:data:`APP_RUNTIME` in ``ZENOH_RUNTIME``, set by
:func:`use_app_runtime` before the first session unless the environment already names a
runtime). :func:`declaring` bounds a process's declarations after open (a Zenoh deadlock).
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import zenoh

from cbfmix.procs import free_port  # noqa: F401 - here too (tests and tools import it)

_open: list[zenoh.Session] = []
_lock = threading.Lock()


RUNTIME_ENV = "ZENOH_RUNTIME"
# Every Zenoh runtime (rx, tx, acceptor, net) handed over to one "app" runtime of two worker
# threads: on 2 cores the default 4-5 runtime threads per process only compete with the Python
# thread. Not one worker: Zenoh 1.10 then deadlocks a declaration now and then (the caller holds
# the routing lock while the low-latency link's send waits on the runtime, whose only worker is
# blocked on that lock delivering a peer's declaration; gdb stacks in docs/protocol.md 3.6):
# 3 hung k5 start-ups in about 140 next to CPU hogs, 0 in 200 with two workers, which cost no
# measurable latency (k5, 20 s, 3 runs each: p50 at the agents 1.33-1.87 ms with one worker,
# 1.54-1.75 ms with two).
APP_RUNTIME = (
    "(app: (worker_threads: 2), acc: (handover: app), tx: (handover: app),"
    " rx: (handover: app), net: (handover: app))"
)
# A process whose declarations hung (:func:`declaring`) exits with this code (EX_TEMPFAIL: try
# again); ``cbfmix swarm`` restarts such a child during start-up.
EXIT_ZENOH_HUNG = 75
DECLARE_HANG_S = 20.0  # [s] wall: declarations take milliseconds, a second or two under load


def use_app_runtime(env: dict | None = None) -> str:
    """Set ``ZENOH_RUNTIME`` to :data:`APP_RUNTIME` unless it is already set; returns it.

    With ``env`` (a child's environment) that mapping is changed; without, this process's
    environment, which only takes effect before the process opens its first Zenoh session
    (the runtimes read it once, when they start).
    """
    target = os.environ if env is None else env
    return target.setdefault(RUNTIME_ENV, APP_RUNTIME)


def inline(fn: Callable):
    """A subscriber handler that runs ``fn`` on Zenoh's receive thread (for tiny callbacks that
    only queue the sample or forward it).

    With the default handler every subscriber has its own Python thread: each sample then costs
    a thread hop and the GIL twice (the mocap bridge's truth callback thread took 200-500 us of
    CPU per control tick in a k5 swarm, per-thread schedstat), and samples of different
    subscribers can be delivered out of wire order (a clock published right after the poses of
    the same instant overtook its own pose in about a quarter of the ticks on a busy 2-core
    machine, measured). Inline callbacks also do not keep the process alive at exit (an open
    session with a Python callback subscriber hangs interpreter exit). ``fn`` must never block:
    it holds Zenoh's receive thread.
    """
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:  # a binding without the (unstable) flag: the threaded default
        return fn


# A loop that blocks on a channel (``recv()`` has no timeout) is woken by an empty
# session-local sample carrying this attachment on a key the channel subscribes to (the
# agents' timer on the frame key, the mocap bridge's on the truth key). No publisher of those
# keys sends one: a sample of that shape from elsewhere can only cause a wake-up.
WAKE = b"wake"


def is_wake(sample) -> bool:
    """Whether ``sample`` has the shape of a wake (:data:`WAKE`): an attachment, no payload."""
    return sample.attachment is not None and not sample.payload.to_bytes()


def make_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] | None = ("tcp/127.0.0.1:0",),
    connect: Sequence[str] = (),
    lease_ms: int = 1000,
    config_file: str | Path | None = None,
    gossip: bool = True,
    lowlatency: bool | None = None,
) -> zenoh.Config:
    """A session config; with no config file: loopback only, multicast scouting off.

    ``gossip`` (on by default) lets peers that connect to one hub mesh; off, a peer talks to
    the sessions it links to itself (and, through a router, to the router's other sessions).
    ``lowlatency`` sets ``transport/unicast/lowlatency`` and turns QoS off (the low-latency
    transport has no priorities); a link whose two ends disagree uses the default transport.
    By default (None) it is on except for a peer with gossip: peers that meshed through gossip
    with the low-latency transport sometimes left one pair unlinked for good (measured: 1 run
    in 3 with 6 peers; that pair then cannot talk, since peers do not forward for each other),
    which never happened with the default transport. A config file is used as it is.
    """
    if config_file is not None:
        return zenoh.Config.from_file(str(config_file))
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    if mode != "client":
        c.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    c.insert_json5("timestamping/enabled", "true")
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if lowlatency is None:
        lowlatency = not (mode == "peer" and gossip)
    if lowlatency:
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    return c


def track(session: zenoh.Session) -> zenoh.Session:
    with _lock:
        _open.append(session)
    return session


def close(session: zenoh.Session) -> None:
    """Close a session once, whatever state it is in."""
    with _lock:
        if session in _open:
            _open.remove(session)
    try:
        session.close()
    except Exception:  # noqa: BLE001 - closing twice or after a fault must not raise
        pass


def close_all() -> int:
    """Close every tracked session (tests' teardown, atexit); returns how many were open."""
    with _lock:
        pending = list(_open)
        _open.clear()
    for s in pending:
        try:
            s.close()
        except Exception:  # noqa: BLE001
            pass
    return len(pending)


atexit.register(close_all)


@contextmanager
def declaring(
    name: str, seconds: float = DECLARE_HANG_S, on_hang: Callable[[], None] | None = None
) -> Iterator[None]:
    """Bound the declarations a process makes after opening its session.

    ``with declaring("cbfmix sim"):`` around the publishers, subscribers and liveliness tokens
    a process declares before its loop: if they have not returned within ``seconds`` (a Zenoh
    deadlock, see :data:`APP_RUNTIME`), the process prints one line saying so and exits at
    once with :data:`EXIT_ZENOH_HUNG`, without closing the session (closing would hang on the
    same lock). Nothing was published yet, so no robot was ever commanded by it; a supervisor
    (the swarm launcher, systemd's ``Restart=on-failure``) starts it again. ``on_hang`` runs
    first (best effort: the launcher stops the processes it started).
    """

    def hung() -> None:
        if on_hang is not None:
            try:
                on_hang()
            except Exception:  # noqa: BLE001 - the exit must happen
                pass
        print(
            f"{name}: Zenoh's declarations hung for {seconds:g} s (a known Zenoh deadlock at"
            f" start-up); exiting with code {EXIT_ZENOH_HUNG} so that it can be started again",
            file=sys.stderr,
            flush=True,
        )
        os._exit(EXIT_ZENOH_HUNG)

    timer = threading.Timer(seconds, hung)
    timer.daemon = True
    timer.name = "cbfmix-declare-watchdog"
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


@contextmanager
def open_session(config: zenoh.Config | None = None) -> Iterator[zenoh.Session]:
    """``with open_session(make_config(...)) as s:``; closed on every exit path."""
    s = track(zenoh.open(config if config is not None else make_config()))
    try:
        yield s
    finally:
        close(s)


DEFAULT_HUB = "tcp/127.0.0.1:7447"


def add_common_arguments(p) -> None:
    """Flags every process command shares (argparse parser)."""
    p.add_argument("--namespace", default="cbfmix", help="key prefix (default: cbfmix)")
    p.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_HUB})",
    )  # fmt: skip
    p.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0)",
    )  # fmt: skip
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 config file (overrides the flags)",
    )
    p.add_argument(
        "--no-gossip",
        action="store_true",
        help="peers do not mesh: talk only over the links in --connect/--listen (and a router)",
    )
    p.add_argument(
        "--no-lowlatency",
        action="store_true",
        help="Zenoh's default transport (batching, QoS) instead of the low-latency one",
    )
    p.add_argument(
        "--rerun",
        default="off",
        metavar="off|save:FILE|connect:URL",
        help="log to Rerun (default off)",
    )
    p.add_argument(
        "--recording-id", default=None, help="Rerun recording id shared by a run's processes"
    )
    add_parent_pid_argument(p)
    from cbfmix.security import add_security_arguments  # --security DIR / --insecure

    add_security_arguments(p)


def _pid(text: str) -> int:
    try:
        pid = int(text)
    except ValueError:
        pid = 0
    if pid <= 0:
        raise argparse.ArgumentTypeError(f"must be a process id (an integer > 0), got {text!r}")
    return pid


def add_parent_pid_argument(p) -> None:
    """``--parent-pid PID``: stop cleanly once that process is gone (see :mod:`cbfmix.signals`).

    Every process command takes it (through :func:`add_common_arguments`, the router directly);
    ``cbfmix swarm`` passes its own pid so that no child outlives a killed launcher.
    """
    p.add_argument(
        "--parent-pid", type=_pid, default=None, metavar="PID",
        help="stop cleanly (as on SIGTERM) once process PID is gone (default: never)",
    )  # fmt: skip


def session_config(args, *, mode: str = "peer") -> zenoh.Config:
    """The session config for parsed common arguments: loopback defaults, multicast off.

    Called by every process command before it opens its session, so it also selects the
    Zenoh runtime of :data:`APP_RUNTIME` (:func:`use_app_runtime`; an explicit
    ``ZENOH_RUNTIME`` in the environment wins).
    """
    use_app_runtime()
    conf = make_config(
        mode=mode,
        listen=args.listen if args.listen else ["tcp/127.0.0.1:0"],
        connect=args.connect if args.connect else [DEFAULT_HUB],
        config_file=args.zenoh_config,
        gossip=not getattr(args, "no_gossip", False),
        lowlatency=False if getattr(args, "no_lowlatency", False) else None,
    )
    if getattr(args, "module", None) is None:  # not a process command (tests, scripts)
        return conf
    from cbfmix.security import secure_session  # mutual TLS and its mode line (security.py)

    return secure_session(conf, args)
