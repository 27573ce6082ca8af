"""Closed-loop safety of every distributed method on seeded random teams, with and without loss.

Frozen random states can be congested beyond what one certification step can split (those
robots report UNCERTIFIED, tested in test_dual_admm.py); what a user runs is a closed loop from
a safe start, and there every method must keep every row: zero violations for K = 1, 3, 10,
also with 20 % of the messages dropped.
"""

import numpy as np
import pytest

from cbfmix.core.rows import RowBuilder
from cbfmix.scenario import parse_scenario
from cbfmix.simulate import simulate


def random_scenario(seed: int) -> dict:
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(3, 8))
    r_oa, r_cm = 0.4, 2.0
    while True:  # a formation with well-separated robots on a random spanning tree
        shape = rng.uniform(-2.0, 2.0, size=(n, 2))
        d = np.linalg.norm(shape[:, None] - shape[None], axis=2) + np.eye(n) * 9
        if d.min() > 2 * r_oa:
            break
    edges = []
    for k in range(1, n):
        near = np.argsort(d[k, :k])[0]
        edges.append([int(near) + 1, k + 1])
    start = shape + rng.normal(0, 0.15, size=shape.shape)
    d = {
        "name": f"closed{seed}",
        "robots": {"start": start.tolist()},
        "formation": {"shape": (shape * 0.9).tolist(), "edges": edges},
        "safety": {
            "alpha": 1.0,
            "communication": {
                "radius": float(
                    max(
                        r_cm,
                        1.2
                        * np.max([np.linalg.norm(start[a - 1] - start[b - 1]) for a, b in edges]),
                    )
                )
            },
            "collision": {"radius": r_oa, "pairs": "all" if seed % 2 else "edges"},
            "arena": {"x": [-4, 4], "y": [-4, 4]},
            "max_speed": 1.5,
            "margin": 0.02,
        },
        "human": {
            "robot": n,
            "input": {"script": [{"t": 0.2, "v": [0.8, -0.4]}, {"t": 1.0, "v": [-0.8, 0.6]}]},
        },
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 2.0, "seed": seed},
    }
    if seed % 3 == 0:
        d["extra_agents"] = [{"start": [3.5, 3.5], "radius": 0.5, "max_speed": [0.4, 0.4],
                              "script": [{"t": 0.0, "v": [-0.4, -0.4]}]}]  # fmt: skip
    return d


SEEDS = range(4)


def test_random_scenarios_start_inside_the_safe_set():
    for seed in SEEDS:
        scn = parse_scenario(random_scenario(seed))
        extra = np.array([e.start for e in scn.extras]) if scn.extras else None
        assert (RowBuilder(scn).values(np.array(scn.start), extra) > 0).all()


@pytest.mark.parametrize("method", ["half", "consensus", "dual", "admm"])
@pytest.mark.parametrize("drop", [0.0, 0.2], ids=["lossless", "drop20"])
def test_closed_loop_has_no_violation(method, drop):
    ks = (1,) if method in ("half", "consensus") else (1, 3, 10)
    for seed in SEEDS:
        scn = parse_scenario(random_scenario(seed))
        for k in ks:
            rec = simulate(
                scn, method=method, iterations=k, drop=drop, bus_seed=seed, progress=False
            )
            s = rec.summary()
            assert np.isfinite(rec.u).all()
            assert s["violations"] == 0, (seed, k, s["violated_rows"], s["min_h"])


THESIS_FAILURES = {
    # S12-R: every robot starts at one point (a_i = 0 for the composite), CM only
    "one_point": {
        "robots": {"start": [[0.7, 0.7]] * 5},
        "formation": {
            "shape": [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]],
            "edges": [[1, 2], [2, 3], [2, 4], [2, 5]],
        },
        "safety": {"alpha": 1.0, "communication": {"radius": 2.0}, "max_speed": 10.0},
    },
    # far apart: the thesis's exponentials overflowed and the filter silently switched off
    "far_apart": {
        "robots": {"start": [[-60, 50], [0, 0], [0, -70], [80, 60], [60, -40]]},
        "formation": {
            "shape": [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]],
            "edges": [[1, 2], [2, 3], [2, 4], [2, 5]],
        },
        "safety": {
            "alpha": 1.0,
            "communication": {"radius": 3.0},
            "collision": {"radius": 0.9},
            "arena": {"x": [-100, 100], "y": [-100, 100]},
            "max_speed": 10.0,
        },  # fmt: skip
    },
}


@pytest.mark.parametrize("case", list(THESIS_FAILURES))
@pytest.mark.parametrize("method", ["centralized", "half", "consensus", "dual", "admm"])
def test_thesis_failure_cases_run_without_nan_or_violation(case, method):
    d = {
        "name": case,
        **THESIS_FAILURES[case],
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 3.0},
    }
    scn = parse_scenario(d)
    kw = {} if method == "centralized" else {"iterations": 5}
    if method == "consensus":
        kw["p"] = 10.0  # the thesis's SML exponent, where far-apart starts overflowed
    rec = simulate(scn, method=method, progress=False, **kw)
    assert np.isfinite(rec.u).all() and np.isfinite(rec.h).all()
    assert rec.summary()["violations"] == 0
