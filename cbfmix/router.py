"""``cbfmix router``: a Zenoh router-mode session (zenohd stand-in) for hub and multi-machine use.

Routes peers and clients (pub/sub and liveliness) between its listen endpoints (default
``tcp/127.0.0.1:7447``; multicast scouting off). It declares ``Keys.alive("router", 0)``, prints
``cbfmix router: listening on ...`` once the session is open, runs until SIGINT or SIGTERM
(or, with ``--parent-pid PID``, until that process is gone), closes its session and exits 0.
"""

from __future__ import annotations

import argparse
import sys

from cbfmix.protocol import Keys
from cbfmix.signals import stop_on_signals

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN})",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="other routers to connect to (repeatable; default none)",
    )
    p.add_argument("--namespace", default="cbfmix", help="key prefix of the liveliness token")
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="a Zenoh JSON5 config file (overrides the flags)",
    )
    from cbfmix.transport import add_parent_pid_argument

    add_parent_pid_argument(p)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from cbfmix import transport

    listen = args.listen or [DEFAULT_LISTEN]
    transport.use_single_worker_runtime()  # before the session: the runtimes read it once
    conf = transport.make_config(
        mode="router", listen=listen, connect=args.connect or [], config_file=args.zenoh_config
    )
    try:
        with (
            stop_on_signals(args.parent_pid, name="cbfmix router") as stop,
            transport.open_session(conf) as session,
        ):
            token = session.liveliness().declare_token(Keys(args.namespace).alive("router", 0))
            print(f"cbfmix router: listening on {', '.join(listen)}", file=sys.stderr, flush=True)
            try:
                while not stop.wait(0.5):
                    pass
            finally:
                token.undeclare()
    except zenoh.ZError as exc:
        print(
            f"cbfmix router: cannot open the router session on {', '.join(listen)}: {exc}",
            file=sys.stderr,
        )
        return 1
    print("cbfmix router: stopped", file=sys.stderr, flush=True)
    return 0
