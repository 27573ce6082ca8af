"""``cbfmix mocap``: republish a pose source as robot poses, extra-agent poses and the clock.

Messages (ids 1-based; ``wall`` is time.time() at publication):

- ``Keys.pose(i)``: ``{"v": 1, "id": i, "seq", "stamp", "x", "y", "yaw", "frame", "wall"}``;
  ``stamp`` is the source time of the sample (the truth's sim time), ``seq`` counts this key's
  messages, ``frame`` is the mocap sample number (gaps are dropouts).
- ``Keys.extra(k)``: ``{"v": 1, "id": k, "seq", "stamp", "x", "y", "frame", "wall"}``.
- ``Keys.clock()``: ``{"v": 1, "id": 0, "seq", "stamp": tick / control.rate_hz, "tick", "wall"}``,
  published after the poses of the same instant.

The mocap model (rate, noise, latency, dropout) is :mod:`cbfmix.mocap_bridge.bridge`; sources
are in :mod:`cbfmix.mocap_bridge.source`. Liveliness token ``Keys.alive("mocap", 0)``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from cbfmix import cliargs
from cbfmix.protocol import Keys, encode
from cbfmix.scenario import load_scenario
from cbfmix.signals import stop_on_signals

SOURCES = ("sim", "qualisys", "ros2")  # see mocap_bridge/source.py and the source modules


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.transport import add_common_arguments

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--source",
        choices=SOURCES,
        default=None,
        help="pose source (default: mocap.source of the scenario, else sim)",
    )
    p.add_argument(
        "--rate",
        type=cliargs.rate(10_000.0),
        default=None,
        metavar="HZ",
        help="mocap rate (default: mocap.rate_hz, else 100)",
    )
    p.add_argument(
        "--seed", type=cliargs.seed, default=None, help="noise/dropout seed (default sim.seed)"
    )
    add_common_arguments(p)


def run(args: argparse.Namespace) -> int:
    scn = load_scenario(args.scenario)  # ScenarioError -> exit 2 via the CLI
    if args.rate is not None and not args.rate > 0:
        print("cbfmix mocap: --rate must be > 0", file=sys.stderr)
        return 2
    from cbfmix.mocap_bridge.bridge import MocapModel, PoseBridge

    from cbfmix import transport

    keys = Keys(args.namespace)
    source_name = args.source or (scn.mocap or {}).get("source", "sim")
    model = MocapModel.from_scenario(scn, args.rate)
    if source_name == "sim" and model.rate_hz > scn.sim.rate_hz:
        print(
            f"cbfmix mocap: rate {model.rate_hz:g} Hz is above sim.rate_hz {scn.sim.rate_hz:g}:"
            " poses come once per sim step",
            file=sys.stderr,
        )
    bridge = PoseBridge(
        model, scn.control.rate_hz, seed=scn.sim.seed if args.seed is None else args.seed
    )
    published = 0
    with (
        stop_on_signals(args.parent_pid, name="cbfmix mocap") as stop,
        transport.open_session(transport.session_config(args)) as session,
    ):
        with transport.declaring("cbfmix mocap"):
            source = _open_source(source_name, session, keys, scn)
            # not express: express sends every message as its own batch, and a burst of N poses
            # then overflows the 2-batch transmit queue (measured: 28 % lost at N = 50 on a
            # loaded machine, none with batching, and no worse latency)
            pubs = {
                ("pose", i): session.declare_publisher(keys.pose(i)) for i in range(1, scn.n + 1)
            }
            pubs.update(
                {
                    ("extra", k): session.declare_publisher(keys.extra(k))
                    for k in range(1, len(scn.extras) + 1)
                }
            )
            pubs[("clock", 0)] = session.declare_publisher(keys.clock())
            pubs[("frame", 0)] = session.declare_publisher(keys.frame())
            token = session.liveliness().declare_token(keys.alive("mocap", 0))
        newest: dict[tuple[str, int], tuple[float, float, float, float]] = {}
        seqs = dict.fromkeys(pubs, 0)
        try:
            while not stop.is_set():
                frame = source.next_frame(0.1)
                if getattr(source, "fatal", None) is not None:
                    print(f"cbfmix mocap: {args.scenario}: {source.fatal}", file=sys.stderr)
                    return 2
                if frame is None:
                    continue
                for o in bridge.process(frame, time.monotonic()):
                    if o.kind in ("pose", "extra"):
                        newest[(o.kind, o.index)] = (o.stamp, o.x, o.y, o.yaw)
                    if o.kind == "clock" and o.pose_stamp is not None:
                        # the frame message first (agents on the pipelined schedule start
                        # their tick on it), then the clock (everyone else)
                        fk = ("frame", 0)
                        ps = o.pose_stamp
                        rob = sorted(
                            i for (kd, i), v in newest.items() if kd == "pose" and v[0] == ps
                        )
                        ext = sorted(
                            i for (kd, i), v in newest.items() if kd == "extra" and v[0] == ps
                        )
                        pubs[fk].put(
                            encode(
                                "frame",
                                id=0,
                                seq=seqs[fk],
                                stamp=o.stamp,
                                tick=o.index,
                                pose_stamp=ps,
                                robots=rob,
                                x=[newest[("pose", i)][1] for i in rob],
                                y=[newest[("pose", i)][2] for i in rob],
                                yaw=[newest[("pose", i)][3] for i in rob],
                                extra=[
                                    v for k in ext for v in (float(k), *newest[("extra", k)][1:3])
                                ],
                                wall=time.time(),
                                **_source_frame(o),
                            )
                        )
                        seqs[fk] += 1
                        published += 1
                    if o.kind == "clock":
                        key = ("clock", 0)
                        payload = encode(
                            "clock",
                            id=0,
                            seq=seqs[key],
                            stamp=o.stamp,
                            tick=o.index,
                            wall=time.time(),
                            # the frame this tick's poses come from: agents on the pipelined
                            # schedule evaluate shared rows at it, both ends alike
                            **({} if o.pose_stamp is None else {"pose_stamp": o.pose_stamp}),
                        )
                    elif o.kind == "pose":
                        key = ("pose", o.index)
                        payload = encode(
                            "pose",
                            id=o.index,
                            seq=seqs[key],
                            stamp=o.stamp,
                            x=o.x,
                            y=o.y,
                            yaw=o.yaw,
                            frame=o.frame,
                            wall=time.time(),
                            **_source_frame(o),
                        )
                    else:
                        key = ("extra", o.index)
                        payload = encode(
                            "extra",
                            id=o.index,
                            seq=seqs[key],
                            stamp=o.stamp,
                            x=o.x,
                            y=o.y,
                            frame=o.frame,
                            wall=time.time(),
                            **_source_frame(o),
                        )
                    pubs[key].put(payload)
                    seqs[key] += 1
                    published += 1
        finally:
            token.undeclare()
            source.close()
            print(
                f"cbfmix mocap: {bridge.samples} samples, {published} messages, last tick"
                f" {bridge.last_tick}, skipped ticks {bridge.skipped_ticks}, dropout"
                f" {bridge.dropped_bodies} body samples, resets {bridge.resets},"
                f" {source.summary()}, source drops {source.drops.as_dict() or 0}",
                file=sys.stderr,
            )
    return 0


def _source_frame(o) -> dict:
    """The source's own frame number (QTM's) as ``source_frame``, when the source has one."""
    return {} if o.source_frame is None else {"source_frame": int(o.source_frame)}


def _open_source(name: str, session, keys: Keys, scn):
    """The pose source ``name``, started (a configuration error raises a CbfmixError: exit 2)."""
    if name == "qualisys":
        from cbfmix.mocap_bridge.qualisys import QualisysConfig, QualisysSource

        return QualisysSource(QualisysConfig.from_scenario(scn)).start()
    if name == "ros2":
        from cbfmix.mocap_bridge.ros2_source import Ros2PoseSource

        return Ros2PoseSource(session, scn)
    from cbfmix.mocap_bridge.sim_source import SimSource

    return SimSource(session, keys, scn)
