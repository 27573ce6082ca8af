"""``cbfmix identities DIR --robots N``: a lab's identities, created once.

Writes a new certificate authority and one identity (certificate and private key) per process
of the lab: the router, the launcher, the simulator, the mocap bridge, the operator and one
agent per robot, each in ``DIR/<role>/`` (``ca.pem``, ``cert.pem``, ``key.pem`` and
``acl.json``, the access policy for these robots that every process enforces; mode 0600).
Copy ``DIR/<role>`` to the machine that runs that process and start it with
``--security DIR/<role>`` (or ``--security DIR`` on a machine that holds the whole set). The
CA's private key is not kept: to rotate identities, create a new set and replace every
machine's directory (docs/security.md). DIR must not exist yet or be empty: nothing is
overwritten.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", metavar="DIR", help="where to write the identities (new or empty)")
    p.add_argument("--robots", type=int, required=True, metavar="N", help="number of robots")
    p.add_argument("--namespace", default="cbfmix", help="key prefix the policy covers")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="the router's host name or IP address as robots connect to it (repeatable;"
        " localhost and 127.0.0.1 are always included)",
    )
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")


def run(args: argparse.Namespace) -> int:
    from cbfmix.protocol import Keys, ProtocolError
    from cbfmix.security import SecurityError, acl_config, create_identities, roles_for

    d = Path(args.directory)
    if args.robots < 1:
        print(f"cbfmix identities: --robots must be >= 1, got {args.robots}", file=sys.stderr)
        return 2
    if args.days < 1:
        print(f"cbfmix identities: --days must be >= 1, got {args.days}", file=sys.stderr)
        return 2
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        print(f"cbfmix identities: {d} exists and is not an empty directory", file=sys.stderr)
        return 2
    try:
        keys = Keys(args.namespace)
        roles = roles_for(args.robots)
        create_identities(
            d,
            roles,
            ca_name=f"cbfmix lab CA ({args.namespace})",
            days=args.days,
            acl=acl_config(roles, keys),
            hosts=tuple(args.host),
        )
    except (SecurityError, ProtocolError) as exc:
        print(f"cbfmix identities: {exc}", file=sys.stderr)
        return 2
    print(
        f"cbfmix identities: {len(roles)} identities in {d}: {', '.join(roles)}"
        " (each machine gets only its own DIR/<role>; the CA key was not kept)",
        file=sys.stderr,
    )
    return 0
