"""What late commands do to the distributed certificate: ``cbfmix simulate --cmd-latency``
side by side with the on-time run (docs/distributed.md, "Command latency").

    python benchmarks/bench_latency.py                     # admm and dual, the default cases
    python benchmarks/bench_latency.py --methods admm --latencies 0 0.015 0.039
    python benchmarks/bench_latency.py --cases k5_huil --seeds 1 2 3 --duration 10
    python benchmarks/bench_latency.py --cases s11_k3_extra --methods centralized admm \
        --standstill on --latencies 0 0.005 0.01 0.02 --reaction-time 0 0.01

Each run is ``simulate(scenario, method, cmd_latency=L, seed=s)``: every robot's command of
tick k reaches its plant a seeded uniform random time in [0, L] after the tick and applies only
within its own control period (zero before it arrives and after), as the simulator process
does. L = 0 is the on-time baseline. ``--standstill on off`` runs both share rules side by side
(on, the default: every share within what a robot alone may use of its row wherever that is
feasible; off: shares may count on a partner making room). Per row: violating ticks (counted
rows, summed over seeds), the rows that broke, min h per family (over seeds), the robot-ticks
with a fallback status, and the human-driven robot's path length (mean over seeds), the price
of zero while a command is on its way. ``--reaction-time S ...`` sets the scenario's
``safety.reaction_time`` (the extra-agent rows robust to a command starting up to S into its
period; docs/safety-filter.md, "Late commands and the extra agent") and adds a column.
Deterministic: no timings.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from cbfmix.scenario import load_scenario
from cbfmix.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
CASES = ("k5_huil", "s6_sml_k5_huil", "s8_sml_k5_extra", "s11_k3_extra", "s13b_k21_tree")
LATENCIES = (0.0, 0.01, 0.02, 0.03, 0.039, 0.06, 0.1)


def run(
    case: str,
    method: str,
    latency: float,
    seeds,
    duration: float | None,
    standstill: bool,
    reaction: float | None = None,
) -> dict:
    scn = load_scenario(SCENARIOS / f"{case}.yaml")
    if reaction is not None:
        period = 1.0 / scn.control.rate_hz
        if not 0.0 <= reaction < period or (reaction > 0 and scn.safety.max_speed is None):
            raise SystemExit(
                f"--reaction-time {reaction:g}: must be in [0, {period:g}) s and needs"
                f" safety.max_speed ({case})"
            )
        safety = dataclasses.replace(scn.safety, reaction_time=float(reaction))
        scn = dataclasses.replace(scn, safety=safety)
    viol, rows, fallbacks, min_h, path = 0, set(), 0, {}, 0.0
    for seed in seeds:
        rec = simulate(
            scn, method=method, duration=duration, cmd_latency=latency, seed=seed, progress=False,
            standstill=standstill,
        )  # fmt: skip
        s = rec.summary()
        if scn.human is not None:
            steps = np.diff(rec.p[:, scn.human.robot], axis=0)
            path += float(np.linalg.norm(steps, axis=1).sum()) / len(seeds)
        viol += s["violations"]
        rows |= set(s["violated_rows"])
        fallbacks += s["fallbacks"]
        for fam, v in s["min_h"].items():
            if v is not None:  # (None: no row of the family counted in this run)
                min_h[fam] = min(v, min_h.get(fam, v))
    return {
        "violations": viol, "rows": sorted(rows), "fallbacks": fallbacks, "min_h": min_h,
        "path": path if scn.human is not None else None,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--methods", nargs="+", default=["admm", "dual"])
    ap.add_argument("--latencies", nargs="+", type=float, default=list(LATENCIES), metavar="S")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=20.0, help="[s] sim time per run")
    ap.add_argument(
        "--standstill", nargs="+", choices=("on", "off"), default=["on", "off"],
        help="share rules to compare (default both)",
    )  # fmt: skip
    ap.add_argument(
        "--reaction-time", nargs="+", type=float, default=None, metavar="S",
        help="safety.reaction_time values to compare [s] (default: the scenario's)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    reactions = args.reaction_time if args.reaction_time is not None else [None]
    print(
        f"{args.duration:g} s of sim time per run, seeds {args.seeds}, 50 Hz control"
        " (period 20 ms)\n"
    )
    print(
        "| case | method | standstill | reaction time [ms] | latency up to [ms]"
        " | violating ticks | broken rows | min h | fallbacks | human robot's path [m] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        for method in args.methods:
            for rule in args.standstill:
                for rt in reactions:
                    for lat in args.latencies:
                        r = run(case, method, lat, args.seeds, args.duration, rule == "on", rt)
                        mh = ", ".join(f"{k} {v:+.3f}" for k, v in r["min_h"].items())
                        rows = ", ".join(r["rows"][:4]) + (" ..." if len(r["rows"]) > 4 else "")
                        path = "-" if r["path"] is None else f"{r['path']:.2f}"
                        rts = "scenario" if rt is None else f"{1e3 * rt:g}"
                        print(
                            f"| {case} | {method} | {rule} | {rts} | {1e3 * lat:g} |"
                            f" {r['violations']} | {rows or '-'} | {mh} | {r['fallbacks']} |"
                            f" {path} |",
                            flush=True,
                        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
