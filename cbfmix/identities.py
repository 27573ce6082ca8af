"""``cbfmix identities DIR --robots N``: a lab's identities, created once.

Writes a new certificate authority and one identity (certificate and private key) per process
of the lab: the router, the launcher, the simulator, the mocap bridge, the operator, the
driver, the monitor, one agent per robot (and with ``--ros2-bridges`` one ``bridge-i`` per
robot's ``zenoh-bridge-ros2dds``), each in ``DIR/<role>/`` (``ca.pem``, ``cert.pem``,
``key.pem`` and ``acl.json``, the access policy for these robots that every process enforces;
mode 0600).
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

from cbfmix import cliargs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", metavar="DIR", help="where to write the identities (new or empty)")
    p.add_argument(
        "--robots", type=cliargs.count(1, 1000), required=True, metavar="N", help="number of robots"
    )
    p.add_argument("--namespace", default="cbfmix", help="key prefix the policy covers")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="the router's host name or IP address as robots connect to it (repeatable;"
        " localhost and 127.0.0.1 are always included)",
    )
    p.add_argument(
        "--days", type=cliargs.count(1, 36500), default=365, help="validity in days (default 365)"
    )
    p.add_argument(
        "--ros2-bridges",
        action="store_true",
        help="also bridge-1..N: each robot's zenoh-bridge-ros2dds, allowed to receive only its"
        " robot's cmd_vel key from the driver",
    )
    p.add_argument(
        "--cmd-vel-template",
        default=None,
        metavar="KEY",
        help="the driver's cmd_vel key of robot {id} (as cbfmix driver; default nexus{id}/cmd_vel)",
    )


def run(args: argparse.Namespace) -> int:
    from cbfmix.protocol import Keys, ProtocolError
    from cbfmix.security import (
        CMD_VEL_TEMPLATE,
        LAB_ROLES,
        SecurityError,
        acl_config,
        create_identities,
        roles_for,
    )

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
        template = args.cmd_vel_template or CMD_VEL_TEMPLATE
        if "{id}" not in template or any(c in template for c in "*$?# "):
            raise SecurityError(
                f"--cmd-vel-template: must name {{id}} and no wildcard: {template!r}"
            )
        roles = roles_for(args.robots) + list(LAB_ROLES)
        if args.ros2_bridges:
            roles += [f"bridge-{i}" for i in range(1, args.robots + 1)]
        create_identities(
            d,
            roles,
            ca_name=f"cbfmix lab CA ({args.namespace})",
            days=args.days,
            acl=acl_config(roles, keys, cmd_vel_template=template),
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
