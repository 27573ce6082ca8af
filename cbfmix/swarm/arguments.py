"""``cbfmix swarm``'s command-line arguments (:func:`add_arguments`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cbfmix import cliargs
from cbfmix.core.distributed.registry import MAX_ITERATIONS, names
from cbfmix.scenario import MAX_ROBOTS
from cbfmix.swarm.config import CMD_TIMEOUT_PERIODS, DEFAULT_STARTUP_TIMEOUT


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cbfmix.viz import DEFAULT_HZ, SINK_HELP

    p.add_argument("scenario", type=Path)
    p.add_argument(
        "--method",
        choices=names(),
        default=None,
        help="distributed method of the agents (default: the scenario's if distributed, else admm)",
    )
    p.add_argument(
        "--schedule",
        choices=("pipelined", "lockstep"),
        default=None,
        help="agents' schedule: pipelined (one solver exchange per tick) or lockstep (K rounds"
        " per tick); default: the scenario's, else lockstep with --iterations, else pipelined",
    )
    p.add_argument(
        "--iterations",
        type=cliargs.count(1, MAX_ITERATIONS),
        default=None,
        help="dual/admm, lockstep: rounds per tick (K)",
    )
    p.add_argument(
        "--duration",
        type=cliargs.seconds(),
        default=None,
        help="[s] sim time (default sim.duration_s)",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="write summary.json, trace.npz, meta.json (and logs/) here",
    )
    p.add_argument(
        "--rerun", default="off", metavar="SINK", help=f"Rerun sink: {SINK_HELP} (default off)"
    )
    p.add_argument(
        "--rerun-hz",
        type=cliargs.rate(),
        default=DEFAULT_HZ,
        metavar="HZ",
        help=f"world-view frames per second of wall time (default {DEFAULT_HZ:g})",
    )
    p.add_argument("--recording-id", default=None, help="Rerun recording id (default: a new one)")
    p.add_argument(
        "--zenoh-port",
        type=cliargs.count(1, 65535),
        default=None,
        metavar="P",
        help="router port on 127.0.0.1 (default: a free port)",
    )
    p.add_argument("--namespace", default="cbfmix", help="key prefix (default: cbfmix)")
    from cbfmix.security import add_security_arguments

    # secured by default: per-run identities, every process a mutual-TLS client of the router
    add_security_arguments(p, default_secure=True)
    p.add_argument(
        "--zenoh-mode",
        choices=("auto", "neighbours", "client", "peer"),
        default="auto",
        help="neighbours (auto, the default): agents, simulator, mocap bridge and launcher are"
        " peers linked where messages flow (agent-agent along the graph, agent-sim, mocap-sim,"
        " mocap-agent, launcher-all), gossip off, the operator a client of the router"
        " (low-latency transport everywhere); client: every process talks through the router"
        " only; peer:"
        " the processes mesh through gossip (N^2 links, Zenoh's default transport)",
    )
    p.add_argument(
        "--agents-per-process",
        type=_agents_per_process,
        default="auto",
        metavar="M|auto",
        help="robots whose agents share one process (one Zenoh session and loop; each robot"
        " keeps its own agent node, keys and fail-safe); auto (the default): one process per"
        " robot up to 8 robots, as on the robots of a lab, else two agent processes per core"
        " (README, 'Swarm scale': the 21-robot tree at 32-50 Hz instead of 27); 1: one process"
        " per robot whatever the team",
    )
    p.add_argument(
        "--startup-timeout",
        type=cliargs.seconds(3600.0),
        default=DEFAULT_STARTUP_TIMEOUT,
        metavar="S",
        help=f"[s] wall for the processes to come up once the router listens"
        f" (default {DEFAULT_STARTUP_TIMEOUT:g})",
    )
    p.add_argument(
        "--round-timeout",
        type=cliargs.seconds(60.0, zero=True),
        default=None,
        metavar="S",
        help="passed to every agent (solver step slot)",
    )
    p.add_argument(
        "--state-timeout",
        type=cliargs.seconds(60.0, zero=True),
        default=None,
        metavar="S",
        help="passed to every agent (neighbours' state wait)",
    )
    p.add_argument(
        "--cmd-timeout",
        type=cliargs.seconds(60.0),
        default=None,
        metavar="S",
        help="[s] wall: the simulator stops a robot whose latest command is older"
        f" (default {CMD_TIMEOUT_PERIODS:g} control periods)",
    )
    p.add_argument(
        "--after-failure",
        type=cliargs.seconds(3600.0, zero=True),
        default=0.0,
        metavar="S",
        help="[s] wall: keep the others running (and recording) this long after a"
        " process died, then shut down (default 0)",
    )
    p.add_argument(
        "--log-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="child logs (default: DIR/logs with --record, else a temporary directory"
        " that is removed after a clean run)",
    )
    p.add_argument(
        "--pids-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the child pids as JSON here once they are started",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines, no summary")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def _agents_per_process(text: str) -> int | str:
    if text == "auto":
        return text
    return cliargs.count(1, MAX_ROBOTS)(text)
