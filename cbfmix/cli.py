"""The ``cbfmix`` command: one subcommand per job (check, simulate, plot; processes come later)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cbfmix.errors import CbfmixError
from cbfmix.scenario import METHODS, ScenarioError, load_scenario

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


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
    from cbfmix.record import format_summary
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
        }
        if args.no_certify:
            options["certify"] = False
    elif args.compare_centralized or args.iterations or args.tol or args.drop or args.no_certify:
        print("cbfmix: --iterations/--tol/--drop/--no-certify/--compare-centralized need a distributed --method",
              file=sys.stderr)
        return EXIT_USAGE
    rec = simulate(
        scn,
        method=method,
        duration=args.duration,
        seed=args.seed,
        progress=None if not args.quiet else False,
        **options,
    )
    summary = rec.summary()
    if args.record:
        rec.write(args.record)
    if not args.quiet:
        print(format_summary(summary))
        if args.record:
            print(f"record written to {args.record}/ (summary.json, trace.npz, meta.json); plot with: cbfmix plot {args.record}")
    elif args.json:
        print(json.dumps(summary))
    return EXIT_OK if summary["violations"] == 0 else EXIT_FAIL


def _cmd_plot(args: argparse.Namespace) -> int:
    from cbfmix.plot import plot_record

    paths = plot_record(args.record, out=args.out)
    for p in paths:
        print(p)
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cbfmix", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check", help="validate scenario files (exit 2 on any error)")
    p.add_argument("files", nargs="+", type=Path)
    p.add_argument("--quiet", "-q", action="store_true", help="print nothing for valid files")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("simulate", help="run controller and plant in this process")
    p.add_argument("scenario", type=Path)
    p.add_argument("--method", choices=METHODS, default=None, help="default: the scenario's")
    p.add_argument("--duration", type=float, default=None, help="[s], default: sim.duration_s")
    p.add_argument("--seed", type=int, default=None, help="default: sim.seed")
    p.add_argument("--record", type=Path, default=None, help="write summary.json and trace.npz here")
    p.add_argument("--iterations", type=int, default=None, help="dual/admm: rounds per tick at most (K)")
    p.add_argument("--tol", type=float, default=None,
                   help="dual/admm: end a tick's rounds once the largest residual is below EPS")
    p.add_argument("--no-certify", action="store_true", help="dual/admm: apply the raw iterate (for study)")
    p.add_argument("--compare-centralized", action="store_true",
                   help="also solve the centralized QP at every state (not applied) and record the gap")
    p.add_argument("--drop", type=float, default=0.0, help="bus: probability a solver message is lost")
    p.add_argument("--delay", type=float, default=0.0, help="bus: probability a message is one round late")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.add_argument("--json", action="store_true", help="with --quiet: print the summary as JSON")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("plot", help="turn a record directory into PNG figures")
    p.add_argument("record", type=Path)
    p.add_argument("--out", type=Path, default=None, help="default: the record directory")
    p.set_defaults(func=_cmd_plot)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "duration", None) is not None and args.duration <= 0:
        print("cbfmix: --duration must be > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except ScenarioError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except CbfmixError as exc:
        print(f"cbfmix: {exc}", file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt:
        print("cbfmix: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
