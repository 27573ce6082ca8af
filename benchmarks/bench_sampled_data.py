"""What the sampled-data rows cost and buy: shipped scenarios with ``safety.sampled_data`` off and
exact, side by side (docs/safety-filter.md, "Sampled-data rows").

    python benchmarks/bench_sampled_data.py                      # centralized, the default cases
    python benchmarks/bench_sampled_data.py --methods centralized admm dual
    python benchmarks/bench_sampled_data.py --cases k5_max_speed s6_sml_k5_huil --duration 10

Per case, method and mode: violating ticks, min h of the CM rows (counted ticks), robot-ticks
with a fallback status, the mean over robot-ticks of |u - u_ref| (how far the filter moves the
reference: the conservativeness of the rows), and for distributed methods the p50 of the
largest per-tick gap to the centralized command. ``k5_max_speed`` is ``k5_huil`` with every leg
of the scripted human scaled to ``max_speed`` (2 m/s); ``s13b_vmax10`` is ``s13b_k21_tree``
with the 10 m/s box it had before (not run by default). Deterministic: no timings.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import yaml

from cbfmix.scenario import parse_scenario
from cbfmix.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
CASES = ("k5_max_speed", "k5_huil", "s6_sml_k5_huil", "s13b_k21_tree", "s13b_vmax10")
DEFAULT_CASES = CASES[:4]


def scenario_dict(case: str) -> dict:
    base = {"k5_max_speed": "k5_huil", "s13b_vmax10": "s13b_k21_tree"}.get(case, case)
    d = yaml.safe_load((SCENARIOS / f"{base}.yaml").read_text())
    if case == "s13b_vmax10":  # the box S13b shipped with before the sampled-data rows
        d["safety"]["max_speed"] = 10.0
        d["name"] = case
    if case == "k5_max_speed":
        vmax = float(d["safety"]["max_speed"])
        for leg in d["human"]["input"]["script"]:
            v = np.asarray(leg["v"], dtype=float)
            n = float(np.abs(v).max())
            leg["v"] = (v / n * vmax).tolist() if n > 0 else [0.0, 0.0]
        d["name"] = case
    return d


def run(case: str, method: str, mode: str, duration: float | None) -> dict:
    d = scenario_dict(case)
    d["safety"]["sampled_data"] = mode
    scn = parse_scenario(d, case)
    opts = {} if method == "centralized" else {"compare_centralized": True}
    rec = simulate(scn, method=method, duration=duration, progress=False, **opts)
    s = rec.summary()
    dev = np.linalg.norm(rec.u - rec.u_ref, axis=2)
    return {
        "violations": s["violations"],
        "min_h_cm": s["min_h"].get("cm"),
        "fallbacks": s["fallbacks"],
        "mean_du": float(dev.mean()),
        "gap_p50": s.get("p50_gap_to_centralized"),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES), choices=CASES)
    ap.add_argument("--methods", nargs="+", default=["centralized"])
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the file's)")
    a = ap.parse_args(argv)
    print("| case | method | sampled_data | violations | min h cm | fallbacks"
          " | mean abs(u - u_ref) [m/s] | gap p50 [m/s] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for case in a.cases:
        for method in a.methods:
            for mode in ("off", "exact"):
                r = run(case, method, mode, a.duration)
                cm = "" if r["min_h_cm"] is None else f"{r['min_h_cm']:.4f}"
                gap = "" if r["gap_p50"] is None else f"{r['gap_p50']:.4f}"
                print(f"| {case} | {method} | {mode} | {r['violations']} | {cm} | {r['fallbacks']}"
                      f" | {r['mean_du']:.5f} | {gap} |")  # fmt: skip


if __name__ == "__main__":
    main()
