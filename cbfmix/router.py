"""``cbfmix router``: a Zenoh router-mode session (zenohd stand-in) for hub and multi-machine use.

Routes peers and clients (pub/sub and liveliness) between its listen endpoints (default
``tcp/127.0.0.1:7447``; multicast scouting off). It declares ``Keys.alive("router", 0)``, prints
``cbfmix router: listening on ...`` once the session is open (the locators it actually listens
on, read from its own admin space, so a ``--zenoh-config`` file's endpoints and a port 0 show
as they are), runs until SIGINT or SIGTERM
(or, with ``--parent-pid PID``, until that process is gone), closes its session and exits 0.
"""

from __future__ import annotations

import argparse
import json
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
    from cbfmix.security import add_security_arguments
    from cbfmix.transport import add_parent_pid_argument

    add_parent_pid_argument(p)
    add_security_arguments(p)


def configured_endpoints(conf) -> list[str]:
    """The listen endpoints a config asks for (``[]`` if it names none)."""
    try:
        value = json.loads(conf.get_json("listen/endpoints"))
    except Exception:  # noqa: BLE001 - an absent or odd field: nothing configured
        return []
    if isinstance(value, dict):  # per-mode form: {router: [...], peer: [...], client: [...]}
        value = value.get("router", [])
    return [str(e) for e in value] if isinstance(value, list) else []


def listening_on(session, timeout: float = 2.0) -> list[str]:
    """The locators the router session actually listens on, from its own admin space
    (``@/<zid>/router``; a port 0 in the config shows as the port it got); ``[]`` if the
    admin space does not answer."""
    try:
        for reply in session.get(f"@/{session.zid()}/router", timeout=timeout):
            if reply.ok is not None:
                info = json.loads(reply.ok.payload.to_bytes())
                return [str(x) for x in info.get("locators", [])]
    except Exception:  # noqa: BLE001 - no admin space: the caller falls back to the config
        pass
    return []


def run(args: argparse.Namespace) -> int:
    import zenoh

    from cbfmix import transport

    listen = args.listen or [DEFAULT_LISTEN]
    transport.use_app_runtime()  # before the session: the runtimes read it once
    try:
        conf = transport.make_config(
            mode="router", listen=listen, connect=args.connect or [], config_file=args.zenoh_config
        )
    except zenoh.ZError as exc:
        detail = " ".join(str(exc).split())  # the JSON5 parser's message spans lines
        print(f"cbfmix router: cannot read --zenoh-config {args.zenoh_config}: {detail}",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.zenoh_config is not None:
        listen = configured_endpoints(conf)
    from cbfmix.security import SecurityError, secure_router

    try:
        listen, identity = secure_router(conf, args, listen)
    except SecurityError as exc:
        print(f"cbfmix router: {exc}", file=sys.stderr)
        return 2
    # the router reads its own admin space once, locally, to say where it listens
    conf.insert_json5("adminspace/enabled", "true")
    try:
        return _serve(args, conf, listen, identity)
    finally:  # the launcher killed: nobody else removes the run's identities
        from cbfmix.security import remove_orphaned_run_secrets

        if remove_orphaned_run_secrets(args.security, args.parent_pid):
            print("cbfmix router: removed the run's identities (its launcher is gone)",
                  file=sys.stderr, flush=True)  # fmt: skip


def _serve(args, conf, listen: list[str], identity) -> int:
    import zenoh

    from cbfmix import transport
    from cbfmix.security import mode_line

    try:
        with (
            stop_on_signals(args.parent_pid, name="cbfmix router") as stop,
            transport.open_session(conf) as session,
        ):
            token = session.liveliness().declare_token(Keys(args.namespace).alive("router", 0))
            actual = listening_on(session) or listen
            print(
                f"cbfmix router: listening on {', '.join(actual)}; {mode_line(identity)}",
                file=sys.stderr,
                flush=True,
            )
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
