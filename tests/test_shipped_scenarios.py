"""Every shipped scenario runs to the end safely, and the thesis outcomes it claims hold."""

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from cbfmix.record import counted
from cbfmix.scenario import load_scenario
from cbfmix.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
FILES = sorted(SCENARIOS.glob("*.yaml"))


@cache
def run(name: str):
    return simulate(load_scenario(SCENARIOS / f"{name}.yaml"), progress=False)


def rows(rec, family):
    sel = np.array([n.startswith(family + ":") for n in rec.h_names])
    return rec.h[:, sel], [n for n, s in zip(rec.h_names, sel, strict=True) if s]


def test_the_thesis_catalogue_is_shipped():
    names = {f.stem for f in FILES}
    for stem in ("k5_huil", "s1_k_wide", "s2_k_constrained", "s3_k_huil", "s4_k_constrained_huil",
                 "s6_sml_k5_huil", "s7_sml_k5_wedge", "s8_sml_k5_extra", "s9_k3_huil",
                 "s10_k3_wedge", "s11_k3_extra", "s13_k21_allpairs", "s13b_k21_tree"):  # fmt: skip
        assert stem in names


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_shipped_scenario_runs_safely_to_the_end(path):
    rec = run(path.stem)
    s = rec.summary()
    assert rec.steps == load_scenario(path).steps
    assert np.isfinite(rec.u).all() and np.isfinite(rec.h).all()
    assert s["violations"] == 0, s["violated_rows"]
    assert s["fallbacks"] == 0
    assert not s["rows_never_safe"], "every row must be checked by the verdict at some point"
    # independent of the verdict code: once a row was >= 0 it never goes below -tolerance
    armed = counted(rec.h)
    assert (rec.h[armed] >= -rec.tolerance).all()


def deviation(rec):
    return np.linalg.norm(rec.u - rec.u_nom, axis=2)


def test_wide_k_filter_goes_inactive():
    rec = run("s1_k_wide")
    assert deviation(rec)[-100:].max() < 1e-6  # thesis Fig. 5.1: |u - u_nom| -> 0


def test_constrained_k_keeps_the_filter_active():
    rec = run("s2_k_constrained")
    assert deviation(rec)[-250:].sum(axis=1).min() > 0.1  # Fig. 5.2: persistent |u - u_nom| > 0


@pytest.mark.parametrize("name", ["s3_k_huil", "k5_huil", "s6_sml_k5_huil"])
def test_huil_barriers_dip_but_never_cross(name):
    rec = run(name)
    human_on = np.linalg.norm(rec.human, axis=1) > 0
    h, _ = rows(rec, "cm")
    hh = np.where(counted(rec.h)[:, [n.startswith("cm:") for n in rec.h_names]], h, np.inf)[
        human_on
    ]
    low = hh.min()
    assert -rec.tolerance <= low < 0.1, f"the human pushes a CM barrier to zero ({low})"


def test_k3_communication_is_always_active():
    rec = run("s9_k3_huil")
    h, _ = rows(rec, "cm")
    after = rec.t >= 5.0
    assert (h[after].min(axis=1) < 0.02).all()


@pytest.mark.parametrize("name", ["s7_sml_k5_wedge", "s10_k3_wedge"])
def test_wedge_runs_stay_in_the_wedge(name):
    rec = run(name)
    h, _ = rows(rec, "wedge")
    armed = counted(h)
    assert armed[-1].all() and (h[armed] >= -rec.tolerance).all()


def test_the_team_yields_to_the_extra_human():
    rec = run("s8_sml_k5_extra")
    h, _ = rows(rec, "extra")
    assert h.min() > 0
    # the extra agent moves and the team moves out of its way: the filter is active
    assert np.linalg.norm(np.diff(rec.extra_p, axis=0), axis=2).sum() > 1.0
    assert deviation(rec).max() > 0.1


@pytest.mark.parametrize("method", ["half", "consensus", "dual", "admm"])
@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_every_distributed_method_runs_on_every_shipped_scenario(path, method):
    """The done-when of the distributed methods: a short run of each method on each file
    (with the centralized comparison), finite throughout, and a verdict and gap recorded."""
    scn = load_scenario(path)
    rec = simulate(scn, method=method, iterations=3, duration=0.2, compare_centralized=True,
                   progress=False)  # fmt: skip
    s = rec.summary()
    assert rec.steps == round(0.2 * scn.control.rate_hz)
    assert np.isfinite(rec.u).all() and np.isfinite(rec.h).all()
    assert np.isfinite(s["max_gap_to_centralized"])
    assert set(s["min_h"]) and "violations" in s


def test_the_obstacle_scenario_reaches_the_obstacle_and_never_enters_it():
    """s6b: the human's legs push robots 1 and 4 onto the obstacle's rim, and no robot centre
    gets inside it (independent of the row code: distances from the trace)."""
    rec = run("s6b_sml_k5_obstacle")
    scn = load_scenario(SCENARIOS / "s6b_sml_k5_obstacle.yaml")
    (obstacle,) = scn.safety.obstacles
    dist = np.linalg.norm(rec.p - np.asarray(obstacle.center), axis=2)  # (T, N)
    r = obstacle.radius
    assert dist.min() >= r - 1e-3
    touching = (dist < r + 0.01).any(axis=0)
    assert touching[0] and touching[3], "robots 1 and 4 slide along the rim"
    h, names = rows(rec, "obstacle")
    assert h.min() < 0.01 and names == [f"obstacle:1:{i}" for i in range(1, 6)]
