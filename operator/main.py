"""``cbfmix operator``: publish the human's command for the scenario's human robot at a fixed rate.

Message on ``Keys.human(robot)`` (robot id 1-based), every 1 / rate seconds of wall time:

    {"v": 1, "id": robot, "seq", "stamp": sim time [s], "vx", "vy" [m/s, world frame],
     "input": "script" | "keyboard", "wall": time.time()}

``stamp`` is the newest ``Keys.clock()`` stamp seen (0 before the first clock). ``--input
script`` plays ``human.input.script`` at that sim time; ``--input keyboard`` is a terminal teleop
(:mod:`cbfmix.operator.keyboard`); ``--input gamepad`` reads ``human.input.gamepad`` through
evdev, zero unless its deadman button is held and zero as soon as the device is gone
(:mod:`cbfmix.operator.gamepad`). A final zero command is published on exit. Liveliness token
``Keys.alive("operator", 0)``.
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import nullcontext
from pathlib import Path

from cbfmix import cliargs
from cbfmix.protocol import DropCounter, Keys, ProtocolError, decode, encode
from cbfmix.scenario import Keyboard, load_scenario
from cbfmix.signals import stop_on_signals

DEFAULT_RATE_HZ = 50.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.transport import add_common_arguments

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--input",
        choices=("script", "keyboard", "gamepad"),
        default="script",
        help="script: play human.input.script on the sim clock (default);"
        " keyboard: terminal teleop; gamepad: human.input.gamepad with its deadman button",
    )
    p.add_argument(
        "--rate",
        type=cliargs.rate(),
        default=None,
        metavar="HZ",
        help=f"publication rate (default human.input.keyboard.rate_hz, else {DEFAULT_RATE_HZ:g})",
    )
    p.add_argument(
        "--forward",
        type=cliargs.number(0.0, 100.0),
        default=None,
        metavar="F",
        help="keyboard: +x rate [m/s]",
    )
    p.add_argument(
        "--backward",
        type=cliargs.number(0.0, 100.0),
        default=None,
        metavar="B",
        help="keyboard: -x rate [m/s]",
    )
    p.add_argument(
        "--lateral",
        type=cliargs.number(0.0, 100.0),
        default=None,
        metavar="L",
        help="keyboard: +-y rate [m/s]",
    )
    p.add_argument(
        "--hold",
        type=cliargs.seconds(60.0),
        default=None,
        metavar="S",
        help="keyboard: a key counts as held S seconds after its last press",
    )
    add_common_arguments(p)


class _Clock:
    """The newest valid sim time from ``Keys.clock()`` (0 before the first)."""

    def __init__(self, sub):
        self.sub, self.t, self.tick, self.drops = sub, 0.0, -1, DropCounter()

    def poll(self) -> float:
        while (s := self.sub.try_recv()) is not None:
            try:
                msg = decode("clock", s.payload.to_bytes())
            except ProtocolError as exc:
                self.drops.drop(exc.reason)
                continue
            self.t, self.tick = float(msg["stamp"]), int(msg["tick"])
        return self.t


def run(args: argparse.Namespace) -> int:
    scn = load_scenario(args.scenario)  # ScenarioError -> exit 2 via the CLI
    if scn.human is None:
        print(
            f"cbfmix operator: {scn.source} has no human (no 'human:' section), so there is no"
            " robot to drive",
            file=sys.stderr,
        )
        return 2
    kb = scn.human.keyboard or Keyboard()
    rate = args.rate if args.rate is not None else kb.rate_hz
    gamepad = None
    if args.input == "gamepad":
        if scn.human.gamepad is None:
            print(
                f"cbfmix operator: {scn.source}: human.input.gamepad: is required for"
                " --input gamepad",
                file=sys.stderr,
            )
            return 2
        from cbfmix.operator.gamepad import GamepadError, GamepadReader

        try:
            gamepad = GamepadReader(
                scn.human.gamepad,
                speed_limit=scn.safety.max_speed,
                log=lambda s: print(f"cbfmix operator: {s}", file=sys.stderr, flush=True),
            )
        except (GamepadError, ImportError) as exc:
            print(f"cbfmix operator: {scn.source}: {exc}", file=sys.stderr)
            return 2
        if args.rate is None:
            rate = scn.human.gamepad.rate_hz
    rates = {
        "forward": args.forward if args.forward is not None else kb.forward,
        "backward": args.backward if args.backward is not None else kb.backward,
        "lateral": args.lateral if args.lateral is not None else kb.lateral,
        "hold_s": args.hold if args.hold is not None else kb.hold_s,
    }
    bad = [k for k, v in {"rate": rate, **rates}.items() if not v > 0]
    if bad:
        print(f"cbfmix operator: {', '.join(bad)} must be > 0", file=sys.stderr)
        return 2
    fd = sys.stdin.fileno() if args.input == "keyboard" else -1
    if args.input == "keyboard":
        from cbfmix.operator.keyboard import is_terminal

        if not is_terminal(fd):
            print("cbfmix operator: --input keyboard needs a terminal on stdin", file=sys.stderr)
            return 2

    import zenoh
    from cbfmix.operator.keyboard import HELP, KeyDecoder, KeyTeleop, raw_terminal, read_keys
    from cbfmix.operator.sources import ScriptSource

    from cbfmix import transport

    keys = Keys(args.namespace)
    rid = scn.human.robot + 1
    period = 1.0 / rate
    script = ScriptSource.from_scenario(scn)
    teleop = KeyTeleop(**rates)
    decoder = KeyDecoder()
    keyboard = args.input == "keyboard"
    tty_out = sys.stderr.isatty()
    seq = 0
    with (
        stop_on_signals(args.parent_pid, name="cbfmix operator") as stop,
        transport.open_session(transport.session_config(args)) as session,
    ):
        with transport.declaring("cbfmix operator"):
            pub = session.declare_publisher(keys.human(rid))
            clock = _Clock(session.declare_subscriber(keys.clock(), zenoh.handlers.RingChannel(8)))
            token = session.liveliness().declare_token(keys.alive("operator", 0))

        def publish(t: float, vx: float, vy: float) -> None:
            nonlocal seq
            pub.put(
                encode(
                    "human",
                    id=rid,
                    seq=seq,
                    stamp=t,
                    vx=vx,
                    vy=vy,
                    input=args.input,
                    wall=time.time(),
                )
            )
            seq += 1

        if keyboard:
            print(
                f"cbfmix operator: driving robot {rid}; " + HELP.format(hold=rates["hold_s"]),
                file=sys.stderr,
                flush=True,
            )
        last_shown = None
        try:
            with raw_terminal(fd) if keyboard else nullcontext():
                t_next = time.monotonic()
                while not stop.is_set() and not teleop.quit:
                    t_sim = clock.poll()
                    if gamepad is not None:
                        vx, vy = gamepad.command()
                    elif keyboard:
                        vx, vy = teleop.command(time.monotonic())
                    else:
                        vx, vy = (float(v) for v in script.command(t_sim))
                    publish(t_sim, vx, vy)
                    if keyboard and tty_out and (vx, vy) != last_shown:
                        print(
                            f"\r  vx {vx:+.2f}  vy {vy:+.2f} m/s   ",
                            end="",
                            file=sys.stderr,
                            flush=True,
                        )
                        last_shown = (vx, vy)
                    t_next += period
                    now = time.monotonic()
                    if now - t_next > 0.2:
                        t_next = now  # stalled: rebase rather than burst
                    # wait for the next period; the keyboard reads keys meanwhile
                    while not stop.is_set() and (now := time.monotonic()) < t_next:
                        if gamepad is not None:
                            gamepad.poll(t_next - now)
                            if gamepad.command() == (0.0, 0.0) and (vx, vy) != (0.0, 0.0):
                                break  # released or lost: publish the zero now, not next period
                            continue
                        if not keyboard:
                            stop.wait(t_next - now)
                            continue
                        got = read_keys(fd, decoder, t_next - now)
                        if got is None:  # end of input: behave as quit
                            teleop.quit = True
                            break
                        for k in got:
                            teleop.press(k, time.monotonic())
                        if teleop.quit:
                            break
        finally:
            try:
                publish(clock.t, 0.0, 0.0)  # leave the human command at zero
            except Exception:  # noqa: BLE001 - the session may already be failing
                pass
            token.undeclare()
            if gamepad is not None:
                gamepad.close()
            if keyboard and tty_out:
                print(file=sys.stderr)
            print(
                f"cbfmix operator: {seq} commands published, clock drops"
                f" {clock.drops.as_dict() or 0}",
                file=sys.stderr,
            )
    return 0
