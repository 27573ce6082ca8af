"""Certification under stress: the congested random teams of the tests, one tick at a time.

    python benchmarks/survey_certification.py [--seeds 40] [--method admm --method dual] [--clamp]

Seeded random teams (``tests.helpers.random_team``, N from 3 to 30, crowded, mostly inside
their safe set but often without a speed box and with references of tens of m/s), each
certified from a cold start for two ticks at the same state, for K in (1, 3, 10) and message
loss in (0, 0.2). Prints per method: states (seed, K, tick) with a violated row of the
centralized problem, how many of them have a violated row next to no robot reporting a
fallback (must be 0: never silent), and fallback robot-ticks. This is the survey the test
seeds and docs/distributed.md quote.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cbfmix.core.mixer import Mixer  # noqa: E402
from cbfmix.core.rows import RowBuilder  # noqa: E402
from cbfmix.core.status import Status  # noqa: E402
from cbfmix.team import DistributedController  # noqa: E402
from tests.helpers import random_team  # noqa: E402

EXTRA = {}
FALLBACK = [int(Status.UNCERTIFIED), int(Status.RELAXED), int(Status.STOPPED)]


def survey(method: str, seeds: int) -> dict:
    out = {"violating": {0.0: 0, 0.2: 0}, "seeds": {0.0: set(), 0.2: set()}, "silent": 0,
           "fallbacks": 0, "states": 0}  # fmt: skip
    for seed in range(seeds):
        scn, p, _, extra = random_team(seed, 3, 30)
        mix = Mixer(scn)
        uh = np.zeros(2) if scn.human is not None else None
        u_ref = mix.reference(mix.nominal(p), uh)
        rows = RowBuilder(scn).build(p, extra)
        for K in (1, 3, 10):
            for drop in (0.0, 0.2):
                ctl = DistributedController(
                    scn, method, iterations=K, drop=drop, bus_seed=seed, **EXTRA
                )
                for k in range(2):
                    res = ctl.tick(k, 0.0, p, extra, uh, u_ref)
                    lhs = rows.lhs(res.u)
                    out["states"] += 1
                    out["fallbacks"] += int(np.isin(res.status, FALLBACK).sum())
                    bad = np.flatnonzero(lhs < -1e-6)
                    if len(bad):
                        out["violating"][drop] += 1
                        out["seeds"][drop].add(seed)
                    for r in bad:
                        ends = {int(rows.i[r]), int(rows.j[r])} - {-1}
                        if not any(int(res.status[e]) in FALLBACK for e in ends):
                            out["silent"] += 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--method", action="append", choices=("dual", "admm"), default=None)
    ap.add_argument("--clamp", action="store_true", help="the solvers' option clamp")
    ap.add_argument("--settle-rounds", type=int, default=None, help="the solvers' option")
    args = ap.parse_args()
    if args.clamp:
        EXTRA["clamp"] = True
    if args.settle_rounds is not None:
        EXTRA["settle_rounds"] = args.settle_rounds
    print(f"# certification on congested random teams: {args.seeds} seeds x K (1, 3, 10) x "
          f"drop (0, 0.2) x 2 ticks; options {EXTRA or 'default'}")  # fmt: skip
    print("| method | states | violating, lossless | violating, 20 % loss | silent | "
          "fallback robot-ticks |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for method in args.method or ["dual", "admm"]:
        s = survey(method, args.seeds)
        half = s["states"] // 2
        print(
            f"| {method} | {s['states']} | {s['violating'][0.0]} of {half} (seeds "
            f"{sorted(s['seeds'][0.0])}) | {s['violating'][0.2]} of {half} | {s['silent']} | "
            f"{s['fallbacks']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
