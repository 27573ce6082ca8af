"""The ``cbfmix`` command: one subcommand per job (check, simulate, plot, and the processes).

The help text is plain text (``DESCRIPTION``, ``EPILOG``): argparse prints it as it is.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from cbfmix import cliargs
from cbfmix.core.distributed.registry import MAX_ITERATIONS
from cbfmix.errors import CbfmixError, UsageError
from cbfmix.scenario import METHODS, SCHEDULES, ScenarioError, load_scenario

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2

DESCRIPTION = """\
Safe human-in-the-loop control of multi-robot teams with control barrier functions.
A human steers one robot while the team holds its formation; a safety filter (a QP, solved
centrally or by per-robot distributed methods) lets the human's command through whenever it
is safe and otherwise applies the closest safe command."""

EPILOG = """\
examples:
  cbfmix check config/scenarios/*.yaml
  cbfmix simulate config/scenarios/k5_huil.yaml --record runs/k5
  cbfmix simulate config/scenarios/k5_huil.yaml --method admm --compare-centralized
  cbfmix plot runs/k5 --format pdf
  cbfmix swarm config/scenarios/k5_huil.yaml --rerun save:runs/k5/run.rrd

Each command has its own --help. Documentation: README.md and docs/ in the repository."""


def _cmd_check(args: argparse.Namespace) -> int:
    rc = EXIT_OK
    for f in args.files:
        try:
            scn = load_scenario(f)
        except ScenarioError as exc:
            print(str(exc), file=sys.stderr)
            rc = EXIT_USAGE
            continue
        if not args.quiet:
            print(f"{f}: ok ({scn.name}: {scn.n} robots, {len(scn.edges)} edges)")
    return rc


def _cmd_simulate(args: argparse.Namespace) -> int:
    from cbfmix.record import exit_code, format_summary
    from cbfmix.simulate import simulate

    scn = load_scenario(args.scenario)
    method = args.method or scn.control.method
    options: dict = {}
    if method != "centralized":
        options = {
            "iterations": args.iterations,
            "tol": args.tol,
            "drop": args.drop,
            "delay": args.delay,
            "compare_centralized": args.compare_centralized,
            "schedule": args.schedule,
        }
        if args.no_certify:
            options["certify"] = False
    elif (
        args.compare_centralized or args.iterations or args.tol or args.drop or args.no_certify
        or args.schedule
    ):  # fmt: skip
        print(
            "cbfmix: --schedule/--iterations/--tol/--drop/--no-certify/--compare-centralized "
            "need a distributed --method",
            file=sys.stderr,
        )
        return EXIT_USAGE
    allowance = scn.safety.reaction_time if scn.safety is not None else 0.0
    if scn.extras and args.cmd_latency > allowance:
        print(
            f"cbfmix: note: --cmd-latency {args.cmd_latency:g} s is beyond"
            f" safety.reaction_time {allowance:g} s: the extra-agent rows assume a command"
            f" starts within that time of its tick, so later ones may break them"
            f" (docs/safety-filter.md, 'Late commands and the extra agent')",
            file=sys.stderr,
        )
    rec = simulate(
        scn,
        method=method,
        cmd_latency=args.cmd_latency,
        duration=args.duration,
        seed=args.seed,
        progress=None if not args.quiet else False,
        record_dir=args.record,  # written as the run goes, finished at the end
        **options,
    )
    summary = rec.summary()
    if not args.quiet:
        print(format_summary(summary))
        if args.record:
            print(
                f"record written to {args.record}/ (summary.json, trace.npz, meta.json); "
                f"plot with: cbfmix plot {args.record}"
            )
    elif args.json:
        print(json.dumps(summary))
    return exit_code(summary)  # 0 SAFE, 1 VIOLATED, 4 STALLED, 5 UNTRUSTED


def _cmd_plot(args: argparse.Namespace) -> int:
    from cbfmix.plot import plot_record

    paths = plot_record(args.record, out=args.out, fmt=args.format)
    for p in paths:
        print(p)
    return EXIT_OK


def _cmd_finalize(args: argparse.Namespace) -> int:
    from cbfmix.record import finalize, format_summary

    rec = finalize(args.record)
    if not args.quiet:
        print(format_summary(rec.summary))
        print(f"{args.record}/trace.npz and summary.json written (partial: {rec.partial})")
    return EXIT_OK


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; a process command's own arguments are loaded only when it is ``selected``
    (so ``cbfmix check`` never imports Zenoh or Rerun)."""
    ap = argparse.ArgumentParser(
        prog="cbfmix",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "check",
        help="validate scenario files (exit 2 on any error)",
        description="Validate scenario files against the schema (docs/scenarios.md). Exit 0"
        " when every file is valid; otherwise exit 2 and print one line per problem on stderr,"
        " as FILE: field.path: what is wrong. Nothing is run.",
    )
    p.add_argument(
        "files", nargs="+", type=Path, metavar="FILE", help="scenario YAML files to validate"
    )
    p.add_argument("--quiet", "-q", action="store_true", help="print nothing for valid files")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser(
        "simulate",
        help="run controller and plant in this process",
        description="Run a scenario in one process: the mixer and the safety filter"
        " (centralized, or a distributed method over an in-memory message bus) and the"
        " simulated robots, then print the safety verdict. Exit 0 when the run is SAFE, 1 when"
        " a counted barrier row went below -tolerance (docs/records.md). A progress bar shows"
        " on a terminal only (never with --quiet).",
    )
    p.add_argument("scenario", type=Path, metavar="SCENARIO", help="a scenario YAML file")
    p.add_argument("--method", choices=METHODS, default=None, help="default: the scenario's")
    p.add_argument(
        "--duration", type=cliargs.seconds(), default=None, help="[s], default: sim.duration_s"
    )
    p.add_argument("--seed", type=cliargs.seed, default=None, help="default: sim.seed")
    p.add_argument(
        "--record", type=Path, default=None, help="write summary.json and trace.npz here"
    )
    p.add_argument(
        "--schedule",
        choices=SCHEDULES,
        default=None,
        help="distributed methods: pipelined (one exchange per tick, no round trip inside a"
        " tick) or lockstep (K rounds per tick); default: the scenario's control.schedule, else"
        " lockstep with --iterations/--tol, else pipelined",
    )
    p.add_argument(
        "--iterations",
        type=cliargs.count(1, MAX_ITERATIONS),
        default=None,
        help="dual/admm, lockstep schedule: rounds per tick at most (K)",
    )
    p.add_argument(
        "--tol",
        type=cliargs.positive,
        default=None,
        help="dual/admm: end a tick's rounds once the largest residual is below EPS",
    )
    p.add_argument(
        "--no-certify", action="store_true", help="dual/admm: apply the raw iterate (for study)"
    )
    p.add_argument(
        "--compare-centralized",
        action="store_true",
        help="also solve the centralized QP at every state (not applied) and record the gap",
    )
    p.add_argument(
        "--drop",
        type=cliargs.probability,
        default=0.0,
        help="bus: probability a solver message is lost",
    )
    p.add_argument(
        "--delay",
        type=cliargs.probability,
        default=0.0,
        help="bus: probability a message is one round late",
    )
    p.add_argument(
        "--cmd-latency",
        type=cliargs.seconds(1.0, zero=True),
        default=0.0,
        metavar="S",
        help="[s] each command reaches its robot a random time in [0, S] after its tick, as in"
        " a swarm (zero until it arrives; it applies only within its own control period)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.add_argument("--json", action="store_true", help="with --quiet: print the summary as JSON")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser(
        "plot",
        help="turn a record directory into figures (PNG, PDF or SVG)",
        description="Draw a record's figures: barriers (every barrier value over time, with"
        " the tolerance band and the ticks the verdict does not count in grey), deviation"
        " (how much the filter changed each robot's command) and trajectories (paths in the"
        " arena, with direction arrows).",
    )
    p.add_argument(
        "record",
        type=Path,
        metavar="DIR",
        help="a record directory (simulate --record DIR or swarm --record DIR)",
    )
    p.add_argument("--out", type=Path, default=None, help="default: the record directory")
    p.add_argument(
        "--format",
        choices=("png", "pdf", "svg"),
        default="png",
        help="file format of the figures (pdf and svg are vector graphics, for papers)",
    )
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser(
        "finalize",
        help="turn a partial record (a killed run's trace.journal) into trace.npz and"
        " summary.json marked partial, the files other tools read",
        description="A run that was killed leaves its record as trace.journal (written as the"
        " run goes). finalize turns it into trace.npz and summary.json, marked partial, so"
        " cbfmix plot and other tools can read it (docs/records.md).",
    )
    p.add_argument(
        "record", type=Path, metavar="DIR", help="the record directory of an interrupted run"
    )
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=_cmd_finalize)

    for name, module, help_ in PROCESSES:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(func=_process(module), module=module)
        if name == selected:
            _add_process_arguments(p, module)
    return ap


# Process commands: each module exposes add_arguments(parser) and run(args) -> int.
PROCESSES = (
    ("agent", "cbfmix.agent.main", "one robot's agent process (Zenoh)"),
    ("sim", "cbfmix.sim.main", "the NEXUS stand-in simulator process (Zenoh)"),
    ("mocap", "cbfmix.mocap_bridge.main", "the mocap bridge: poses and the control clock (Zenoh)"),
    ("operator", "cbfmix.operator.main", "the human operator's command source (Zenoh)"),
    ("router", "cbfmix.router", "a Zenoh router for multi-machine runs"),
    ("driver", "cbfmix.driver", "robot commands out as ROS 2 Twist messages (Zenoh)"),
    ("monitor", "cbfmix.monitor", "summary and verdict of a run started elsewhere (Zenoh)"),
    ("swarm", "cbfmix.swarm", "the whole swarm on this machine as separate processes"),
    ("identities", "cbfmix.identities", "a lab's identities: a CA and one per process"),
)


def _add_process_arguments(p: argparse.ArgumentParser, module: str) -> None:
    import importlib

    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        p.set_defaults(func=lambda args: _missing(module))
        return
    mod.add_arguments(p)


def _missing(module: str) -> int:
    print(f"cbfmix: {module} is not available in this build", file=sys.stderr)
    return EXIT_FAIL


def _process(module: str):
    def run(args: argparse.Namespace) -> int:
        import importlib

        return int(importlib.import_module(module).run(args))

    return run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(selected).parse_args(argv)
    try:
        return int(args.func(args))
    except ScenarioError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except UsageError as exc:
        print(f"cbfmix: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CbfmixError as exc:
        print(f"cbfmix: {exc}", file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt:
        print("cbfmix: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `cbfmix simulate ... | head`: the reader left, no traceback
        # stdout's buffer would fail again at interpreter exit: point it at /dev/null
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # as if killed by SIGPIPE, the shell's convention


if __name__ == "__main__":
    sys.exit(main())
