"""``cbfmix sim``: the NEXUS stand-in process. Robots integrate their latest command; truth out.

Subscribes ``Keys.cmd(i)`` for every robot (one wildcard subscription, validated with
:func:`cbfmix.protocol.decode`; bad payloads are dropped and counted), integrates every robot
with :class:`cbfmix.sim.plant.Plant` at ``sim.rate_hz`` paced by the wall clock (times
``--realtime-factor``), holds each robot's latest command and applies zero to a robot whose
latest command is older than ``--cmd-timeout`` seconds of wall time (a real robot's watchdog).
Extra agents follow their scripts (the plant moves them). Every sim step it publishes ground
truth on ``Keys.truth()``:

    {"v": 1, "id": 0, "seq", "stamp": sim time [s], "step": sim steps taken,
     "p": [x1, y1, x2, y2, ...] [m], "yaw": [yaw1, ...] [rad], "extra": [x1, y1, ...] [m],
     "wall": time.time() [s]}

Sim time stays at 0 (truth is published, nothing moves) until a ``Keys.control()`` message
with ``command: "start"`` arrives, or from the first step with ``--autostart``; ``"stop"``
ends the process (exit 0), as do SIGTERM and SIGINT. Liveliness token ``Keys.alive("sim", 0)``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from cbfmix.sim.plant import Plant

from cbfmix.protocol import DropCounter, Keys, ProtocolError, decode, encode
from cbfmix.scenario import Scenario, load_scenario
from cbfmix.signals import stop_on_signals

DEFAULT_CMD_TIMEOUT = 0.25  # [s] wall
MAX_LAG = 0.2  # [s] wall: further behind than this, the pacer rebases instead of bursting steps


class SimNode:
    """The simulator without I/O: command bookkeeping, watchdog, plant, truth payload fields.

    Times passed in (``now``) are monotonic wall-clock seconds.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        cmd_timeout: float = DEFAULT_CMD_TIMEOUT,
        keys: Keys | None = None,
        seed: int | None = None,
    ):
        self.scenario = scenario
        self.keys = keys or Keys()
        self.cmd_timeout = float(cmd_timeout)
        self.plant = Plant(scenario, seed=seed)
        self.n = scenario.n
        self.valid_ids = range(1, self.n + 1)
        self.u_latest = np.zeros((self.n, 2))
        self.t_latest = np.full(self.n, -np.inf)  # monotonic receipt time of the latest command
        self.drops = DropCounter()
        self.started = False
        self.stop_requested = False
        self.received = 0

    # ---- inputs
    def on_cmd(self, key: str, payload: bytes, now: float) -> bool:
        """Store a command if it validates; count and drop it otherwise."""
        try:
            kind, ids = self.keys.parse(key)
            if kind != "cmd":
                raise ProtocolError("bad key", key)
            msg = decode("cmd", payload, key_ids=ids, valid_ids=self.valid_ids)
        except ProtocolError as exc:
            self.drops.drop(exc.reason)
            return False
        i = msg["id"] - 1
        self.u_latest[i] = (float(msg["vx"]), float(msg["vy"]))
        self.t_latest[i] = now
        self.received += 1
        return True

    def on_control(self, payload: bytes) -> str | None:
        """Apply a control message; returns its command, or None if it was dropped."""
        try:
            msg = decode("control", payload)
        except ProtocolError as exc:
            self.drops.drop("control " + exc.reason)
            return None
        cmd = msg["command"]
        if cmd == "start":
            self.started = True
        elif cmd == "stop":
            self.stop_requested = True
        else:
            self.drops.drop("control unknown command")
            return None
        return cmd

    # ---- step
    def commands(self, now: float) -> np.ndarray:
        """(N, 2) command applied now: the latest one, zero where it is older than the timeout."""
        fresh = (now - self.t_latest) <= self.cmd_timeout
        return np.where(fresh[:, None], self.u_latest, 0.0)

    def stale(self, now: float) -> np.ndarray:
        return (now - self.t_latest) > self.cmd_timeout

    def step(self, now: float) -> None:
        """One sim step of 1/sim.rate_hz if started (sim time stands still before)."""
        if self.started:
            self.plant.step(self.commands(now))

    def truth_fields(self) -> dict:
        pl = self.plant
        return {
            "id": 0,
            "stamp": float(pl.t),
            "step": int(pl.k),
            "p": [float(x) for x in pl.p.ravel()],
            "yaw": [float(x) for x in pl.yaw.ravel()],
            "extra": [float(x) for x in pl.extra_p.ravel()],
        }


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.transport import add_common_arguments

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--cmd-timeout",
        type=float,
        default=DEFAULT_CMD_TIMEOUT,
        metavar="S",
        help="a robot whose latest command is older than S seconds (wall) gets zero"
        f" (default {DEFAULT_CMD_TIMEOUT})",
    )
    p.add_argument(
        "--autostart",
        action="store_true",
        help="start sim time at once instead of waiting for a 'start' control message",
    )
    p.add_argument(
        "--realtime-factor",
        type=float,
        default=1.0,
        metavar="F",
        help="sim seconds per wall second (default 1)",
    )
    p.add_argument("--seed", type=int, default=None, help="actuator noise seed (default sim.seed)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop (exit 0) once sim time reaches S seconds (default: run until stopped)",
    )
    add_common_arguments(p)


def run(args: argparse.Namespace) -> int:
    scn = load_scenario(args.scenario)  # ScenarioError -> exit 2 via the CLI
    if not args.cmd_timeout > 0 or not args.realtime_factor > 0:
        print("cbfmix sim: --cmd-timeout and --realtime-factor must be > 0", file=sys.stderr)
        return 2
    import zenoh

    from cbfmix import transport

    keys = Keys(args.namespace)
    node = SimNode(scn, cmd_timeout=args.cmd_timeout, keys=keys, seed=args.seed)
    node.started = bool(args.autostart)
    period = 1.0 / (scn.sim.rate_hz * args.realtime_factor)
    end_step = None
    if args.duration is not None:
        end_step = int(round(args.duration * scn.sim.rate_hz))
    rebased = 0
    with (
        stop_on_signals(args.parent_pid, name="cbfmix sim") as stop,
        transport.open_session(transport.session_config(args)) as session,
    ):
        # channel handlers: no Python callback threads; the paced loop drains them every step
        cmd_sub = session.declare_subscriber(keys.cmd("*"), zenoh.handlers.RingChannel(4096))
        ctl_sub = session.declare_subscriber(keys.control(), zenoh.handlers.RingChannel(64))
        pub = session.declare_publisher(keys.truth())
        token = session.liveliness().declare_token(keys.alive("sim", 0))
        seq = 0
        t_next = time.monotonic()
        try:
            while not stop.is_set():
                now = time.monotonic()
                while (s := cmd_sub.try_recv()) is not None:
                    node.on_cmd(str(s.key_expr), s.payload.to_bytes(), now)
                while (s := ctl_sub.try_recv()) is not None:
                    if node.on_control(s.payload.to_bytes()) == "start":
                        t_next = max(t_next, now)
                if node.stop_requested:
                    break
                node.step(now)
                pub.put(encode("truth", seq=seq, **node.truth_fields(), wall=time.time()))
                seq += 1
                if end_step is not None and node.plant.k >= end_step:
                    break
                t_next += period
                now = time.monotonic()
                if now - t_next > MAX_LAG:  # stalled (suspended, overloaded): do not burst
                    rebased += 1
                    t_next = now
                elif t_next > now:
                    stop.wait(t_next - now)
        finally:
            token.undeclare()
            print(
                f"cbfmix sim: stopped at t = {node.plant.t:.3f} s ({node.plant.k} steps),"
                f" {node.received} commands, dropped {node.drops.as_dict() or 0},"
                f" rebased {rebased}",
                file=sys.stderr,
            )
    return 0
