"""``cbfmix driver``: every robot's command out as a ROS 2 ``geometry_msgs/msg/Twist`` on Zenoh.

The driver stands where the simulator stands in a simulated run: it subscribes to the agents'
commands (``Keys.cmd(i)``, world frame) and to the mocap poses (``Keys.pose(i)``), and
publishes each robot's command as a Twist in the robot's body frame on a key that
``zenoh-bridge-ros2dds`` on the robot maps to its ``cmd_vel`` topic (default
``nexus{id}/cmd_vel``, so robot 1's bridge publishes ``/nexus1/cmd_vel``). The robot needs no
cbfmix code: its bridge and its ROS 2 base driver are enough.

Per command: linear (x, y) is the world velocity rotated by ``-yaw`` of the robot's newest
mocap pose (:func:`cbfmix.ros2.world_to_body`), angular z is the command's ``wz`` (the agent's
heading hold). The payload is CDR, little endian, with its 4-byte encapsulation header
(:mod:`cbfmix.ros2`).

A zero Twist is published instead, for that robot:

- every control period while its command is stale: none received for ``--cmd-timeout``
  seconds (wall), or the robot's newest pose stamp not within ``[stamp, stamp +
  --cmd-max-age)`` (source time; by default one control period, so a newer frame ends a
  command), or no pose of the robot for ``--pose-timeout`` seconds (its heading is unknown,
  so the command cannot be rotated);
- at once for a command that is not finite or is outside ``safety.max_speed`` (counted);
- to every robot on every stop path: SIGTERM/SIGINT, the parent gone (``--parent-pid``), a
  ``stop`` on ``Keys.control()``, and an error leaving the loop.

Liveliness token ``Keys.alive("driver", 0)``. Security (authenticated sessions) comes with the
common Zenoh arguments, as for every other process.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from cbfmix import cliargs, ros2
from cbfmix.protocol import (
    CMD_WINDOW_PERIODS,
    DropCounter,
    Keys,
    ProtocolError,
    command_applies,
    decode,
)
from cbfmix.scenario import Scenario, load_scenario
from cbfmix.signals import stop_on_signals

DEFAULT_TEMPLATE = "nexus{id}/cmd_vel"
DEFAULT_CMD_TIMEOUT = 0.25  # [s] wall, as the simulator's watchdog
DEFAULT_POSE_TIMEOUT = 0.5  # [s] wall
SPEED_RTOL = 1e-9


def twist_keys(n: int, template: str, overrides: dict[int, str]) -> dict[int, str]:
    """Robot id -> Zenoh key of its cmd_vel; ValueError naming the flag for a bad key."""
    out = {}
    for i in range(1, n + 1):
        key = overrides.get(i, template.replace("{id}", str(i)))
        if not key or any(c in key for c in "*$?# ") or key.startswith("/") or key.endswith("/"):
            raise ValueError(f"--cmd-vel-key/--cmd-vel-template: robot {i}: bad key {key!r}")
        out[i] = key
    if len(set(out.values())) != n:
        raise ValueError("--cmd-vel-key/--cmd-vel-template: two robots share a key")
    return out


class DriverNode:
    """The driver without I/O. Times passed in (``now``) are monotonic wall-clock seconds;
    methods return ``[(robot id, Twist payload), ...]`` to publish."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        keys: Keys | None = None,
        cmd_timeout: float = DEFAULT_CMD_TIMEOUT,
        pose_timeout: float = DEFAULT_POSE_TIMEOUT,
        cmd_max_age: float | None = None,
    ):
        self.n = scenario.n
        self.keys = keys or Keys()
        self.valid_ids = range(1, self.n + 1)
        self.max_speed = scenario.safety.max_speed
        self.cmd_timeout = float(cmd_timeout)
        self.pose_timeout = float(pose_timeout)
        self.cmd_max_age = float(
            cmd_max_age
            if cmd_max_age is not None
            else CMD_WINDOW_PERIODS / scenario.control.rate_hz
        )
        self.yaw = np.full(self.n, np.nan)
        self.pose_stamp = np.full(self.n, np.nan)
        self.pose_wall = np.full(self.n, -np.inf)
        self.cmd_wall = np.full(self.n, -np.inf)
        self.cmd_stamp = np.full(self.n, np.nan)
        self.live = np.zeros(self.n, dtype=bool)  # the last Twist sent was a real command
        self.drops = DropCounter()
        self.refused: Counter = Counter()
        self.sent = 0
        self.zeros = 0
        self.stop_requested = False

    # ---- inputs
    def on_pose(self, key: str, payload: bytes, now: float) -> None:
        try:
            kind, ids = self.keys.parse(key)
            if kind != "pose":
                raise ProtocolError("bad key", key)
            msg = decode("pose", payload, key_ids=ids, valid_ids=self.valid_ids)
        except ProtocolError as exc:
            self.drops.drop("pose " + exc.reason)
            return
        i = msg["id"] - 1
        if not msg["stamp"] >= np.nan_to_num(self.pose_stamp[i], nan=-np.inf):
            return  # an older sample arriving late
        self.yaw[i] = float(msg["yaw"])
        self.pose_stamp[i] = float(msg["stamp"])
        self.pose_wall[i] = now

    def on_cmd(self, key: str, payload: bytes, now: float) -> list[tuple[int, bytes]]:
        try:
            kind, ids = self.keys.parse(key)
            if kind != "cmd":
                raise ProtocolError("bad key", key)
            msg = decode("cmd", payload, key_ids=ids, valid_ids=self.valid_ids)
        except ProtocolError as exc:
            self.drops.drop("cmd " + exc.reason)
            rid = _rid_of(key, self.keys)
            if exc.reason == "bad field" and rid in self.valid_ids:  # non-finite: stop it
                self.refused["not finite"] += 1
                return self._zero(rid - 1)
            return []
        i = msg["id"] - 1
        vx, vy, wz = float(msg["vx"]), float(msg["vy"]), float(msg["wz"])
        ms = self.max_speed
        if ms is not None and max(abs(vx), abs(vy)) > ms * (1.0 + SPEED_RTOL):
            self.refused["out of range"] += 1
            self.cmd_wall[i] = -np.inf
            return self._zero(i)
        self.cmd_wall[i] = now
        self.cmd_stamp[i] = float(msg["stamp"])
        if self._stale(i, now):
            return self._zero(i)
        bx, by = ros2.world_to_body(vx, vy, float(self.yaw[i]))
        self.live[i] = True
        self.sent += 1
        return [(i + 1, ros2.encode_twist(bx, by, wz))]

    def on_control(self, payload: bytes) -> None:
        try:
            msg = decode("control", payload)
        except ProtocolError as exc:
            self.drops.drop("control " + exc.reason)
            return
        if msg["command"] == "stop":
            self.stop_requested = True

    # ---- timers and stops
    def _stale(self, i: int, now: float) -> bool:
        if now - self.cmd_wall[i] > self.cmd_timeout:
            return True
        if now - self.pose_wall[i] > self.pose_timeout or not math.isfinite(self.yaw[i]):
            return True
        return not command_applies(self.pose_stamp[i] - self.cmd_stamp[i], self.cmd_max_age)

    def _zero(self, i: int) -> list[tuple[int, bytes]]:
        self.live[i] = False
        self.zeros += 1
        return [(i + 1, ros2.zero_twist())]

    def tick(self, now: float) -> list[tuple[int, bytes]]:
        """Once per control period: a zero Twist for every robot whose command is stale."""
        out: list[tuple[int, bytes]] = []
        for i in range(self.n):
            if self._stale(i, now):
                out += self._zero(i)
        return out

    def stop_all(self) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = []
        for i in range(self.n):
            out += self._zero(i)
        return out


def _rid_of(key: str, keys: Keys) -> int:
    try:
        kind, ids = keys.parse(key)
    except ProtocolError:
        return 0
    return ids[0] if kind == "cmd" and ids else 0


# ------------------------------------------------------------------ process


def _override(text: str) -> tuple[int, str]:
    rid, sep, key = text.partition("=")
    if not sep or not rid.strip().isdigit() or not key.strip():
        raise argparse.ArgumentTypeError(
            f"must be ID=KEY (for example 2=nexus2/cmd_vel), got {text!r}"
        )
    return int(rid), key.strip()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.transport import add_common_arguments

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--cmd-vel-template",
        default=DEFAULT_TEMPLATE,
        metavar="KEY",
        help="Zenoh key of robot {id}'s cmd_vel topic (default nexus{id}/cmd_vel)",
    )
    p.add_argument(
        "--cmd-vel-key", action="append", type=_override, default=[], metavar="ID=KEY",
        help="one robot's cmd_vel key, overriding the template (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--cmd-timeout", type=cliargs.seconds(3600.0), default=DEFAULT_CMD_TIMEOUT, metavar="S",
        help=f"zero Twist once no command came for S s (default {DEFAULT_CMD_TIMEOUT})",
    )  # fmt: skip
    p.add_argument(
        "--pose-timeout", type=cliargs.seconds(3600.0), default=DEFAULT_POSE_TIMEOUT, metavar="S",
        help=f"zero Twist once no pose came for S s (default {DEFAULT_POSE_TIMEOUT})",
    )  # fmt: skip
    p.add_argument(
        "--cmd-max-age", type=cliargs.seconds(1e6), default=None, metavar="S",
        help="a command applies while the robot's newest pose stamp is within S after the"
        " command's (default one control period: a newer frame ends it)",
    )  # fmt: skip
    add_common_arguments(p)


def run(args: argparse.Namespace) -> int:
    scn = load_scenario(args.scenario)
    for name in ("cmd_timeout", "pose_timeout", "cmd_max_age"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            print(f"cbfmix driver: --{name.replace('_', '-')} must be > 0", file=sys.stderr)
            return 2
    bad = [rid for rid, _ in args.cmd_vel_key if not 1 <= rid <= scn.n]
    if bad:
        print(f"cbfmix driver: --cmd-vel-key: robot {bad[0]} is not in the scenario (1..{scn.n})",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        targets = twist_keys(scn.n, args.cmd_vel_template, dict(args.cmd_vel_key))
    except ValueError as exc:
        print(f"cbfmix driver: {exc}", file=sys.stderr)
        return 2
    from cbfmix import transport

    keys = Keys(args.namespace)
    node = DriverNode(
        scn,
        keys=keys,
        cmd_timeout=args.cmd_timeout,
        pose_timeout=args.pose_timeout,
        cmd_max_age=args.cmd_max_age,
    )
    period = 1.0 / scn.control.rate_hz
    with (
        stop_on_signals(args.parent_pid, name="cbfmix driver") as stop,
        transport.open_session(transport.session_config(args)) as session,
    ):
        inbox: queue.SimpleQueue = queue.SimpleQueue()

        def listener(kind: str):
            def on_sample(sample) -> None:  # Zenoh thread: queue only
                inbox.put((kind, str(sample.key_expr), sample.payload.to_bytes()))

            return on_sample

        subs = [
            session.declare_subscriber(keys.pose("*"), listener("pose")),
            session.declare_subscriber(keys.cmd("*"), listener("cmd")),
            session.declare_subscriber(keys.control(), listener("control")),
        ]
        pubs = {i: session.declare_publisher(k) for i, k in targets.items()}

        def put(out: list[tuple[int, bytes]]) -> None:
            for rid, payload in out:
                pubs[rid].put(payload)

        token = session.liveliness().declare_token(keys.alive("driver", 0))
        t_next = time.monotonic()
        try:
            while not stop.is_set() and not node.stop_requested:
                try:
                    kind, key, payload = inbox.get(timeout=max(t_next - time.monotonic(), 0.0))
                except queue.Empty:
                    kind = None
                now = time.monotonic()
                if kind == "pose":
                    node.on_pose(key, payload, now)
                elif kind == "cmd":
                    put(node.on_cmd(key, payload, now))
                elif kind == "control":
                    node.on_control(payload)
                if now >= t_next:
                    put(node.tick(now))
                    t_next = max(t_next + period, now)
        finally:
            put(node.stop_all())
            token.undeclare()
            for sub in subs:
                sub.undeclare()
            print(
                f"cbfmix driver: {node.sent} Twists, {node.zeros} zero Twists, refused"
                f" {dict(node.refused) or 0}, drops {node.drops.as_dict() or 0}",
                file=sys.stderr,
            )
    return 0
