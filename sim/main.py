"""``cbfmix sim``: the NEXUS stand-in process. Robots integrate their latest command; truth out.

Subscribes ``Keys.cmd(i)`` for every robot (one wildcard subscription, validated with
:func:`cbfmix.protocol.decode`; bad payloads are dropped and counted), integrates every robot
with :class:`cbfmix.sim.plant.Plant` at ``sim.rate_hz`` paced by the wall clock (times
``--realtime-factor``) and holds each robot's latest command. A held command is applied only
while both of these hold, and zero is applied otherwise:

- **source time**: the sim's own time is within ``[stamp, stamp + --cmd-max-age)``, ``stamp``
  being the source time of the pose it was computed from (the clock stamp of its tick) and the
  window one control period by default: a command applies only within its own period, never
  in a later one, where the distributed certificate does not cover it (docs/distributed.md,
  "Command latency"). A command whose window ends before a newer one arrives is counted once
  as ``expired``; one older than the held command is dropped (counted);
- **wall clock**: it was received less than ``--cmd-timeout`` seconds ago (a real robot's
  watchdog).

A command that is not finite, or faster than the scenario's speed box (``|vx|`` or ``|vy|``
above ``safety.max_speed``, relative tolerance 1e-9), is refused: the robot's held command
becomes zero, counted as ``out of range``. Extra agents follow their scripts (the plant moves
them). Every sim step it publishes ground truth on ``Keys.truth()``:

    {"v": 1, "id": 0, "seq", "stamp": sim time [s], "step": sim steps taken,
     "p": [x1, y1, x2, y2, ...] [m], "yaw": [yaw1, ...] [rad], "extra": [x1, y1, ...] [m],
     "applied": [vx1, vy1, ...] [m/s] (the commands the step just taken integrated),
     "refused": {"expired": n, "out of range": m} (cumulative), "wall": time.time() [s],
     "nonce": the --run-nonce string (empty without one)}

``seq`` increases by one per message and ``step`` by at most one; the launcher refuses truth
that breaks this or carries another nonce (the run is then UNTRUSTED, ``cbfmix.swarm``).

Sim time stays at 0 (truth is published, nothing moves) until a ``Keys.control()`` message
with ``command: "start"`` arrives, or from the first step with ``--autostart``; ``"stop"``
ends the process (exit 0), as do SIGTERM and SIGINT. Liveliness token ``Keys.alive("sim", 0)``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from cbfmix.sim.plant import Plant

from cbfmix import cliargs, realtime
from cbfmix.protocol import (
    CMD_WINDOW_PERIODS,
    DropCounter,
    Keys,
    ProtocolError,
    command_applies,
    decode,
    encode,
)
from cbfmix.scenario import Scenario, load_scenario
from cbfmix.signals import stop_on_signals

DEFAULT_CMD_TIMEOUT = 0.25  # [s] wall
SPEED_RTOL = 1e-9  # relative tolerance of the speed-box check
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
        cmd_max_age: float | None = None,
        keys: Keys | None = None,
        seed: int | None = None,
    ):
        self.scenario = scenario
        self.keys = keys or Keys()
        self.cmd_timeout = float(cmd_timeout)
        self.cmd_max_age = float(
            cmd_max_age
            if cmd_max_age is not None
            else CMD_WINDOW_PERIODS / scenario.control.rate_hz
        )
        self.max_speed = scenario.safety.max_speed  # None: no speed box
        self.plant = Plant(scenario, seed=seed)
        self.n = scenario.n
        self.valid_ids = range(1, self.n + 1)
        self.u_latest = np.zeros((self.n, 2))
        self.t_latest = np.full(self.n, -np.inf)  # monotonic receipt time of the latest command
        self.stamp_latest = np.full(self.n, np.nan)  # its source time stamp [s]
        self._expired = np.zeros(self.n, dtype=bool)  # the held command was counted expired
        self.u_applied = np.zeros((self.n, 2))  # what the last step integrated
        self.refused: Counter = Counter()  # "expired", "out of range"
        self.drops = DropCounter()
        self.started = False
        self.stop_requested = False
        self.received = 0

    # ---- inputs
    def on_cmd(self, key: str, payload: bytes, now: float) -> bool:
        """Hold a command if it validates (True); refuse an out-of-range one (its robot's held
        command becomes zero, counted); drop and count anything else."""
        try:
            kind, ids = self.keys.parse(key)
            if kind != "cmd":
                raise ProtocolError("bad key", key)
            msg = decode("cmd", payload, key_ids=ids, valid_ids=self.valid_ids)
        except ProtocolError as exc:
            if exc.reason == "bad field" and self._non_finite(key, payload, now):
                return False
            self.drops.drop(exc.reason)
            return False
        i = msg["id"] - 1
        vx, vy = float(msg["vx"]), float(msg["vy"])
        ms = self.max_speed
        if ms is not None and max(abs(vx), abs(vy)) > ms * (1.0 + SPEED_RTOL):
            self._refuse(i, now, float(msg["stamp"]))
            return False
        if float(msg["stamp"]) < self.stamp_latest[i]:
            self.drops.drop("older than the held command")  # out of order: keep the newer one
            return False
        self.u_latest[i] = (vx, vy)
        self.t_latest[i] = now
        self.stamp_latest[i] = float(msg["stamp"])
        self._expired[i] = False
        self.received += 1
        return True

    def _refuse(self, i: int, now: float, stamp: float) -> None:
        self.refused["out of range"] += 1
        self.u_latest[i] = 0.0
        self.t_latest[i] = now
        self.stamp_latest[i] = stamp
        self._expired[i] = True  # zero already: never counted as expired on top

    def _non_finite(self, key: str, payload: bytes, now: float) -> bool:
        """A command that is well formed except for a non-finite velocity: refused (zero), not
        merely dropped, so the robot does not keep its previous command."""
        import msgpack

        try:
            _, ids = self.keys.parse(key)
            msg = msgpack.unpackb(payload, raw=False)
        except Exception:  # noqa: BLE001
            return False
        if not isinstance(msg, dict) or msg.get("v") != 1 or not ids:
            return False
        rid = msg.get("id")
        if rid != ids[0] or rid not in self.valid_ids:
            return False
        vel = [msg.get(f) for f in ("vx", "vy", "wz")]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vel):
            return False
        if all(math.isfinite(v) for v in vel):
            return False  # the bad field is another one: an ordinary drop
        stamp = msg.get("stamp")
        ok = isinstance(stamp, float) and math.isfinite(stamp)
        self._refuse(rid - 1, now, stamp if ok else math.nan)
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
        """(N, 2) command applied now: the held one, zero where it is too old (wall clock) or
        sim time is outside ``[stamp, stamp + cmd_max_age)`` (source time; one control period
        by default: :func:`cbfmix.protocol.command_applies`)."""
        return np.where(self.applicable(now)[:, None], self.u_latest, 0.0)

    def applicable(self, now: float) -> np.ndarray:
        """(N,) whether each robot's held command may be applied now."""
        return ~self.stale(now) & self._in_window()

    def _in_window(self) -> np.ndarray:
        """(N,) whether sim time is within each held command's window (source time)."""
        with np.errstate(invalid="ignore"):
            return command_applies(self.plant.t - self.stamp_latest, self.cmd_max_age)

    def stale(self, now: float) -> np.ndarray:
        return (now - self.t_latest) > self.cmd_timeout

    def step(self, now: float) -> None:
        """One sim step of 1/sim.rate_hz if started (sim time stands still before)."""
        if not self.started:
            self.u_applied = np.zeros((self.n, 2))
            return
        recent = self._in_window()
        ok = ~self.stale(now) & recent
        newly = ~recent & np.isfinite(self.t_latest) & ~self._expired
        self.refused["expired"] += int(newly.sum())
        self._expired |= newly
        self.u_applied = np.where(ok[:, None], self.u_latest, 0.0)
        self.plant.step(self.u_applied)

    def truth_fields(self) -> dict:
        pl = self.plant
        return {
            "id": 0,
            "stamp": float(pl.t),
            "step": int(pl.k),
            "p": [float(x) for x in pl.p.ravel()],
            "yaw": [float(x) for x in pl.yaw.ravel()],
            "extra": [float(x) for x in pl.extra_p.ravel()],
            "applied": [float(x) for x in self.u_applied.ravel()],
            "refused": {k: int(self.refused[k]) for k in ("expired", "out of range")},
        }


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.transport import add_common_arguments

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--cmd-timeout",
        type=cliargs.seconds(3600.0),
        default=DEFAULT_CMD_TIMEOUT,
        metavar="S",
        help="a robot whose latest command is older than S seconds (wall) gets zero"
        f" (default {DEFAULT_CMD_TIMEOUT})",
    )
    p.add_argument(
        "--cmd-max-age",
        type=cliargs.seconds(1e6),
        default=None,
        metavar="S",
        help="[s] source time: a command applies from its stamp for S of sim time, zero"
        f" otherwise (counted expired; default {CMD_WINDOW_PERIODS:g} control period: longer"
        " lets robots mix ticks, which the certificate does not cover)",
    )
    p.add_argument(
        "--autostart",
        action="store_true",
        help="start sim time at once instead of waiting for a 'start' control message",
    )
    p.add_argument(
        "--realtime-factor",
        type=cliargs.number(0.0, 1000.0, open_lo=True),
        default=1.0,
        metavar="F",
        help="sim seconds per wall second (default 1)",
    )
    p.add_argument(
        "--seed", type=cliargs.seed, default=None, help="actuator noise seed (default sim.seed)"
    )
    p.add_argument(
        "--run-nonce",
        default="",
        metavar="HEX",
        help="put this string in every truth message (the launcher's per-run nonce)",
    )
    p.add_argument(
        "--duration",
        type=cliargs.seconds(),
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
    if args.cmd_max_age is not None and not args.cmd_max_age > 0:
        print("cbfmix sim: --cmd-max-age must be > 0", file=sys.stderr)
        return 2
    import zenoh

    from cbfmix import transport

    keys = Keys(args.namespace)
    node = SimNode(
        scn, cmd_timeout=args.cmd_timeout, cmd_max_age=args.cmd_max_age, keys=keys, seed=args.seed
    )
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
        with transport.declaring("cbfmix sim"):
            cmd_sub = session.declare_subscriber(keys.cmd("*"), zenoh.handlers.RingChannel(4096))
            ctl_sub = session.declare_subscriber(keys.control(), zenoh.handlers.RingChannel(64))
            pub = session.declare_publisher(keys.truth())
            token = session.liveliness().declare_token(keys.alive("sim", 0))
        seq = 0
        realtime.freeze_heap()  # no full collection of the imported modules mid-run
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
                fields = node.truth_fields()
                pub.put(encode("truth", seq=seq, **fields, wall=time.time(), nonce=args.run_nonce))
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
                f" refused {node.refused.get('expired', 0)} expired,"
                f" {node.refused.get('out of range', 0)} out of range,"
                f" rebased {rebased}",
                file=sys.stderr,
            )
    return 0
