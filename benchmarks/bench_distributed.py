"""Distributed methods against the centralized QP: one table, one command.

    python benchmarks/bench_distributed.py            # the thesis scenarios + the 21-robot tree
    python benchmarks/bench_distributed.py --quick    # SML K5 HuIL only, 10 s

For every scenario and method x schedule (pipelined: one exchange per tick; lockstep: K
rounds per tick): the gap |u - u_central| (max and p50 over ticks of the
largest per-robot gap; the centralized QP is solved at the same state on the side, never
applied), iterations per tick, messages and bytes each robot sends per tick, violations,
fallback robot-ticks, and compute time per robot per tick (the solver's own calls, timed per
robot; the in-memory bus is not counted). Runs are closed loop, seeded, lossless unless
--drop is given.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cbfmix.scenario import load_scenario  # noqa: E402
from cbfmix.simulate import simulate  # noqa: E402

SCENARIOS = {
    "s6_sml_k5_huil": "SML K5 HuIL (S6)",
    "k5_huil": "K5 HuIL (S3)",
    "s7_sml_k5_wedge": "SML K5 wedge (S7)",
    "s8_sml_k5_extra": "SML K5 extra human (S8)",
    "s9_k3_huil": "K3 HuIL (S9)",
    "s13b_k21_tree": "21-robot tree (S13b)",
}
# (method, schedule, K): the pipelined schedule (one exchange per tick) next to lockstep K rounds
# (and "pipelined, standstill off": shares that may count on a partner making room, sound here
# because simulate applies every command at once; docs/distributed.md, "Command latency")
RUNS = [("half", "lockstep", None)] + [
    (m, "pipelined", None) for m in ("consensus", "dual", "admm")
] + [(m, "pipelined off", None) for m in ("dual", "admm")] + [
    ("consensus", "lockstep", None)
] + [
    (m, "lockstep", k) for m in ("dual", "admm") for k in (1, 3, 10)
]  # fmt: skip


def run_one(
    path: Path, method: str, schedule: str, k: int | None, duration: float, drop: float
) -> dict:
    scn = load_scenario(path)
    opts = {"compare_centralized": True, "drop": drop, "schedule": schedule.split()[0]}
    if schedule.endswith(" off"):
        opts["standstill"] = False
    if k is not None:
        opts["iterations"] = k
    t0 = time.perf_counter()
    rec = simulate(scn, method=method, duration=duration, progress=False, **opts)
    wall = time.perf_counter() - t0
    s = rec.summary()
    gap = np.linalg.norm(rec.u - rec.extra_arrays["u_central"], axis=2).max(axis=1)
    return {
        "gap_max": float(gap.max()),
        "gap_p50": float(np.median(gap)),
        "gap_p90": float(np.percentile(gap, 90)),
        "iters": s["iterations"]["p50"],
        "msgs": s["messages_per_tick"],
        "bytes": s["bytes_per_tick"],
        "violations": s["violations"],
        "fallbacks": s["fallbacks"],
        "compute": s["compute_us_per_robot"],
        "wall": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="SML K5 HuIL only, 10 s")
    ap.add_argument(
        "--duration", type=float, default=None, help="sim seconds per run (default 30, quick 10)"
    )
    ap.add_argument("--drop", type=float, default=0.0, help="message loss probability")
    ap.add_argument("--scenario", action="append", default=None, help="scenario stem (repeatable)")
    args = ap.parse_args(argv)
    names = args.scenario or (["s6_sml_k5_huil"] if args.quick else list(SCENARIOS))
    duration = args.duration or (10.0 if args.quick else 30.0)
    from importlib.metadata import version

    import numpy
    import piqp  # noqa: F401

    print(
        f"# distributed methods vs centralized ({platform.processor() or platform.machine()}, "
        f"{__import__('os').cpu_count()} cores, python {platform.python_version()}, "
        f"numpy {numpy.__version__}, piqp {version('piqp')})"
    )
    print(
        f"# closed loop, {duration:g} s per run, drop {args.drop:g}; "
        "gap = max_i |u_i - u_central_i| per tick"
    )
    print()
    print(
        "| scenario | method | schedule | K | gap max | gap p50 | gap p90 | iters p50 "
        "| msgs/robot/tick p50 (max) | bytes/robot/tick p50 (max) | violations | fallbacks "
        "| compute/robot/tick p50 (p99) [us] |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        path = ROOT / "config" / "scenarios" / f"{name}.yaml"
        label = SCENARIOS.get(name, name)
        for method, schedule, k in RUNS:
            r = run_one(path, method, schedule, k, duration, args.drop)
            print(
                f"| {label} | {method} | {schedule} | {k if k is not None else '-'} "
                f"| {r['gap_max']:.2e} | {r['gap_p50']:.1e} | {r['gap_p90']:.1e} "
                f"| {r['iters']:.0f} | {r['msgs']['p50']:.0f} ({r['msgs']['max']:.0f}) "
                f"| {r['bytes']['p50']:.0f} ({r['bytes']['max']:.0f}) "
                f"| {r['violations']} | {r['fallbacks']} "
                f"| {r['compute']['p50']:.0f} ({r['compute']['p99']:.0f}) |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
