"""``cbfmix monitor``: the launcher's view of a run whose processes it did not start.

On a lab run the processes are spread over computers and started by hand (docs/lab.md), so no
``cbfmix swarm`` is there to collect the traffic and judge the run. The monitor joins the run as
one more Zenoh session (``--connect tcp/HOST:7447``) and uses the launcher's own machinery from
:mod:`cbfmix.swarm` (its :class:`~cbfmix.swarm.Collector`, :func:`~cbfmix.swarm.build_record`,
:func:`~cbfmix.swarm.timing_summary`, :func:`~cbfmix.swarm.format_swarm`) and the record's
verdict (:mod:`cbfmix.record`), so it prints the same summary and verdict and writes the same
record (``--record DIR``) as a launcher would.

Two modes:

- ``--live``: wait up to ``--wait`` seconds for the liveliness tokens of the run (every agent,
  the mocap bridge, the simulator or the driver, the operator if the scenario has a human),
  print who is live, exit 0 if everyone expected is, 1 otherwise (the runbook's check);
- default: record from the first control tick seen for ``--duration`` seconds of source time
  (default: the scenario's ``sim.duration_s``), or until SIGINT/SIGTERM, or until the clock has
  been silent for ``--idle`` seconds; then print the summary, the verdict and what happened to
  the processes (tokens that went away, and when), and exit with the verdict's code (0 SAFE,
  1 VIOLATED, 4 STALLED, 5 UNTRUSTED).

Positions: the simulator's truth when the run has a simulator, else the mocap bridge's frame
messages (``--positions mocap``; the default ``auto`` takes truth once it has seen any). Mocap
positions are what the agents were given, not ground truth, and carry no applied speeds, so the
speed-box check has nothing to judge on a mocap-only run (the summary says which was used).
The monitor publishes nothing: it neither starts nor stops the run.
"""

from __future__ import annotations

import argparse
import bisect
import json
import sys
import time
from pathlib import Path

import numpy as np

from cbfmix import cliargs
from cbfmix.protocol import Keys, ProtocolError, decode
from cbfmix.scenario import load_scenario
from cbfmix.signals import stop_on_signals

DEFAULT_WAIT_S = 10.0
DEFAULT_IDLE_S = 5.0
POLL_S = 0.02
AUTO_WAIT_S = 0.5  # [s] after the first frame, how long truth may take to show up


def expected_tokens(scn, driver: bool | None = None) -> tuple[set[str], list[set[str]]]:
    """(tokens that must all be live, groups of which at least one must be): agents and the
    mocap bridge; the simulator or the driver (whatever consumes the commands); the operator
    when the scenario has a human."""
    must = {f"agent/{i}" for i in range(1, scn.n + 1)} | {"mocap/0"}
    if scn.human is not None:
        must.add("operator/0")
    return must, [{"sim/0", "driver/0"}]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.transport import add_common_arguments

    p.add_argument("scenario", type=Path)
    p.add_argument("--live", action="store_true", help="check that the run's processes are live")
    p.add_argument(
        "--wait", type=cliargs.seconds(3600.0), default=DEFAULT_WAIT_S, metavar="S",
        help=f"--live: wait this long for the tokens (default {DEFAULT_WAIT_S:g})",
    )  # fmt: skip
    p.add_argument(
        "--duration", type=cliargs.seconds(), default=None, metavar="S",
        help="source time to record from the first tick seen (default sim.duration_s)",
    )  # fmt: skip
    p.add_argument(
        "--idle", type=cliargs.seconds(3600.0), default=DEFAULT_IDLE_S, metavar="S",
        help=f"end once the clock was silent this long (default {DEFAULT_IDLE_S:g})",
    )  # fmt: skip
    p.add_argument(
        "--positions", choices=("auto", "truth", "mocap"), default="auto",
        help="where positions come from (default auto: truth if there is a simulator)",
    )  # fmt: skip
    p.add_argument("--method", default=None, help="method label for the record (default: the"
                   " scenario's)")  # fmt: skip
    p.add_argument("--record", type=Path, default=None, metavar="DIR", help="write the record")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_common_arguments(p)


class FrameFeed:
    """Mocap frame messages as the launcher's truth records (positions per control tick)."""

    def __init__(self, scn, keys: Keys):
        self.keys = keys
        self.n, self.m = scn.n, len(scn.extras)
        self.sub = scn.substeps
        self.valid = range(1, scn.n + 1)
        self.p = np.array(scn.start, dtype=float)
        self.yaw = np.array(scn.start_yaw, dtype=float)
        self.ex = np.array([e.start for e in scn.extras], dtype=float).reshape(self.m, 2)
        self.q: list = []
        self.frames = 0
        self.refused = 0

    def on_sample(self, sample) -> None:  # Zenoh thread: queue only
        self.q.append((sample.payload.to_bytes(), time.time()))

    def drain(self, data) -> None:
        from cbfmix.swarm import Truth

        q, self.q = self.q, []
        for payload, recv in q:
            try:
                m = decode("frame", payload, valid_ids=self.valid)
            except ProtocolError:
                self.refused += 1
                continue
            for r, x, y, yaw in zip(m["robots"], m["x"], m["y"], m["yaw"], strict=True):
                self.p[int(r) - 1] = (x, y)
                self.yaw[int(r) - 1] = yaw
            ex = m["extra"]
            for j in range(0, len(ex), 3):
                k = int(ex[j]) - 1
                if 0 <= k < self.m:
                    self.ex[k] = (ex[j + 1], ex[j + 2])
            step = int(m["tick"]) * self.sub
            entry = Truth(step, self.p.copy(), self.yaw.copy(), self.ex.copy(),
                          float(m.get("wall", recv)), recv)  # fmt: skip
            if step not in data.truth:
                data.truth[step] = entry
            data.last_truth = entry
            self.frames += 1


def _live(col, scn, wait: float) -> int:
    must, any_of = expected_tokens(scn)
    end = time.monotonic() + wait
    while time.monotonic() < end:
        alive = col.alive_now()
        if must <= alive and all(g & alive for g in any_of):
            break
        time.sleep(0.05)
    alive = col.alive_now()
    missing = sorted(must - alive) + [" or ".join(sorted(g)) for g in any_of if not g & alive]
    print(f"live: {', '.join(sorted(alive)) or 'nothing'}")
    if missing:
        print(f"NOT live: {', '.join(missing)}")
        return 1
    print(f"all expected processes live ({len(alive)} tokens)")
    return 0


def run(args: argparse.Namespace) -> int:
    from cbfmix import transport
    from cbfmix.record import exit_code, format_summary
    from cbfmix.swarm import Collector, build_record, format_swarm, timing_summary

    scn = load_scenario(args.scenario)
    for name in ("wait", "idle", "duration"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            print(f"cbfmix monitor: --{name} must be > 0", file=sys.stderr)
            return 2
    keys = Keys(args.namespace)
    # the agents' default: the scenario's method if distributed, else admm (cbfmix agent)
    method = args.method or (scn.control.method if scn.control.method != "centralized" else "admm")
    rate = float(scn.control.rate_hz)
    duration = args.duration if args.duration is not None else scn.sim.duration_s
    col = Collector(keys, scn, nonce=None)  # the run's nonce is the launcher's: none here
    feed = FrameFeed(scn, keys)
    with (
        stop_on_signals(args.parent_pid, name="cbfmix monitor") as stop,
        transport.open_session(transport.session_config(args)) as session,
    ):
        col.subscribe(session)
        if args.live:
            return _live(col, scn, args.wait)
        frame_sub = session.declare_subscriber(keys.frame(), feed.on_sample)
        token = session.liveliness().declare_token(keys.alive("monitor", 0))
        print(f"cbfmix monitor: waiting for the clock of {scn.name} ...", file=sys.stderr)
        k0 = None
        positions = args.positions
        t_begin = t_clock = time.monotonic()
        t_first_frame = None
        last_tick = -1
        tick_times: list[tuple[float, int]] = []  # (monotonic, newest clock tick) as it grew
        wall0 = wall1 = None
        try:
            while not stop.is_set():
                now = time.monotonic()
                if positions == "mocap":
                    feed.drain(col.data)  # before the clocks: they are checked against it
                col.drain()
                if positions == "auto":  # truth if the run has a simulator, else mocap frames
                    if col.data.truth or col.data.untrusted:
                        positions = "truth"
                    elif feed.q and t_first_frame is None:
                        t_first_frame = now
                    elif t_first_frame is not None and now - t_first_frame > AUTO_WAIT_S:
                        positions = "mocap"
                if positions == "truth":
                    feed.q.clear()
                tick = col.data.clock_tick
                if tick != last_tick:
                    last_tick, t_clock = tick, now
                    tick_times.append((now, tick))
                    if k0 is None and tick >= 0 and positions != "auto":
                        k0 = tick
                        wall0 = time.time()
                        print(f"cbfmix monitor: recording from tick {k0} ({positions})",
                              file=sys.stderr)  # fmt: skip
                if k0 is not None and tick >= k0 + int(round(duration * rate)):
                    break
                if k0 is None and now - t_begin > args.wait:
                    print(f"cbfmix monitor: no control tick within {args.wait:g} s",
                          file=sys.stderr)  # fmt: skip
                    break
                if k0 is not None and now - t_clock > args.idle:
                    print(f"cbfmix monitor: the clock was silent for {args.idle:g} s",
                          file=sys.stderr)  # fmt: skip
                    break
                time.sleep(POLL_S)
        finally:
            wall1 = time.time()
            if positions == "mocap":
                feed.drain(col.data)
            col.drain()
            frame_sub.undeclare()
            token.undeclare()
    if k0 is None:
        print("cbfmix monitor: no control tick seen: nothing to judge", file=sys.stderr)
        return 1
    ticks = max(col.data.clock_tick, k0) + 1
    rec = build_record(scn, method, col.data, ticks, start=k0)
    timing = timing_summary(scn, col.data, ticks, wall0, wall1)
    timing.pop("per_agent", None)
    alive_end = col.alive_now()
    t_first = col.alive_events[0][0] if col.alive_events else 0.0
    moments = [m for m, _ in tick_times]

    def tick_at(t: float) -> int | None:  # the newest clock tick seen by then
        j = bisect.bisect_right(moments, t) - 1
        return tick_times[j][1] if j >= 0 and tick_times[j][1] >= 0 else None

    events = [
        {"t_wall_s": round(t - t_first, 3), "process": name, "live": up, "tick": tick_at(t)}
        for t, name, up in col.alive_events
        if not name.startswith("monitor/")  # its own token, gone before the last drain
    ]
    lost = sorted({e["process"] for e in events if not e["live"]} - alive_end)
    agents = sorted(int(n.split("/")[1]) for n in col.ever_alive() if n.startswith("agent/"))
    rec.extra_summary.update(timing)
    rec.extra_summary.update(
        {
            "processes": {
                **{
                    n.split("/")[0]: "seen"
                    for n in col.ever_alive()
                    if not n.startswith(("agent/", "monitor/"))
                },
                "agent": agents,
            },
            "monitor": {
                "first_tick": k0,
                "positions": positions,
                "frames": feed.frames,
                "lost_processes": lost,
                "liveliness_events": events,
                "alive_at_end": sorted(alive_end),
            },
            "launcher_refused": dict(col.data.refused),
            "untrusted_truth": dict(col.data.untrusted),
            "failure": None,
        }
    )
    summary = rec.summary()
    if args.record is not None:
        rec.write(args.record)
    if args.json:
        print(json.dumps(summary))
    else:
        if rec.steps:
            print(format_summary(summary))
            print(format_swarm(summary))
        print(f"  monitor: ticks {k0}..{ticks - 1}, positions from {positions}")
        for e in events:
            if not e["live"]:
                when = (
                    ""
                    if e["tick"] is None
                    else f" at tick {e['tick']} (t = {e['tick'] / rate:.2f} s),"
                )
                print(f"  process lost: {e['process']}{when} {e['t_wall_s']:.2f} s after the"
                      " first token")  # fmt: skip
        if lost:
            print(f"  not live at the end: {', '.join(lost)}")
        if args.record is not None:
            print(f"record written to {args.record}/; plot with: cbfmix plot {args.record}")
    return exit_code(summary)
