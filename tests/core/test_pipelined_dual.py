"""Edge dual ascent on the pipelined schedule: closed loop on shipped scenarios, convergence to
the centralized QP at a frozen state, and malformed messages.


Bounds are the measured values (8 s runs, gap after the first second) with margin.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cbfmix.team as team
from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.distributed.pipelined_dual import PipelinedDual
from cbfmix.core.distributed.view import Message, Observation, robot_view
from cbfmix.core.mixer import Mixer
from cbfmix.errors import UsageError
from cbfmix.scenario import load_scenario
from cbfmix.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
RATE = 50  # control ticks per second of the shipped scenarios


def _scenario(name: str):
    return load_scenario(str(SCENARIOS / f"{name}.yaml"))


# measured (8 s, after 1 s): S6 p50 4.9e-4 p90 0.012; K5 HuIL 2.7e-12 / 0.0035; S9 3.9e-4 / 0.0058
@pytest.mark.parametrize(
    ("name", "p50", "p90"),
    [("s6_sml_k5_huil", 5e-3, 0.06), ("k5_huil", 1e-6, 0.02), ("s9_k3_huil", 5e-3, 0.03)],
)
def test_closed_loop_is_safe_and_tracks_the_centralized_filter(name, p50, p90):
    rec = simulate(
        _scenario(name), method="dual", schedule="pipelined", compare_centralized=True,
        duration=8.0, progress=False, standstill=False,  # the solver's tracking, as for admm
    )  # fmt: skip
    assert rec.verdict().violations == 0
    gap = np.linalg.norm(rec.u - rec.extra_arrays["u_central"], axis=2).max(axis=1)[RATE:]
    assert np.median(gap) < p50
    assert np.percentile(gap, 90) < p90


def _frozen(name: str, t: float, ticks: int):
    """Run the team with the state of the closed loop at time t held fixed; (controller,
    last output, centralized command)."""
    sc = _scenario(name)
    rec = simulate(sc, method="centralized", duration=t + 0.1, progress=False)
    p = rec.p[int(t * RATE)]
    uh = sc.human.script.at(t) if sc.human is not None else None
    mix = Mixer(sc)
    ur = mix.reference(mix.nominal(p), uh)
    uc = CentralizedFilter(sc).step(p, None, ur).u
    ctl = team.DistributedController(sc, "dual", schedule="pipelined")
    gaps = []
    for k in range(ticks):
        out = ctl.tick(k, k / RATE, p, None, uh, ur)
        gaps.append(float(np.abs(out.u - uc).max()))
    return ctl, out, gaps


@pytest.mark.parametrize(("name", "t"), [("s6_sml_k5_huil", 3.0), ("s9_k3_huil", 6.0)])
def test_frozen_state_converges_to_the_centralized_qp(name, t):
    ctl, out, gaps = _frozen(name, t, 200)
    lam = [v for s in ctl.solvers for v in s.lam.values()]
    assert max(lam) > 1e-3  # coupled rows bind: the multipliers carry the answer
    assert gaps[-1] < 1e-6
    assert max(gaps[-20:]) < 1e-6  # settled, not passing through
    assert (out.status == 0).all()


# ----------------------------------------------------------------- malformed messages

BAD = st.one_of(
    st.none(),
    st.just(math.nan),
    st.just(math.inf),
    st.just("x"),
    st.just(True),
    st.just([1.0]),
    st.just([1.0, 2.0, 3.0]),
    st.just([math.nan, 0.0]),
    st.just([0.0, math.inf]),
    st.just(["a", "b"]),
    st.just([[1.0], 2.0]),
    st.just([1.0] * 9),
    st.just({"u": [0.0, 0.0]}),
    st.just(-1.0),
)
FIELDS = ("u", "S", "a", "l", "f", "p", "w", "t")


def _team(name: str = "s6_sml_k5_huil"):
    sc = _scenario(name)
    views = [robot_view(sc, i) for i in range(sc.n)]
    rec = simulate(sc, method="centralized", duration=1.1, progress=False)
    return sc, views, rec.p[RATE]


def _obs(sc, view, k: int, p) -> Observation:
    i = view.id
    return Observation(
        tick=k, t=k / RATE, p=p[i].copy(),
        neighbours={j: p[j].copy() for j in view.neighbours + view.formation_neighbours},
        u_human=np.zeros(2) if view.is_human else None, extra_p=None,
    )  # fmt: skip


SC, VIEWS, P = _team()


@settings(max_examples=40)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(range(SC.n)),
            st.dictionaries(st.sampled_from(FIELDS), BAD, max_size=6),
            st.sampled_from([0, 0, 0, 1, "0", None, -3]),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_malformed_messages_are_ignored(msgs):
    """Garbage from neighbours neither raises nor changes the command: the result equals the
    one with no messages at all (tick 1, after a clean tick 0)."""
    i = 1  # robot 2: owner and partner of edges in S6
    a, b = PipelinedDual(VIEWS[i]), PipelinedDual(VIEWS[i])
    for s in (a, b):
        s.step(_obs(SC, VIEWS[i], 0, P), [])
    inbox = [Message("pl", tick, 0, src, i, data) for src, data, tick in msgs]
    inbox += [Message("pl", 0, 0, 0, i, "not a dict"), Message("pl", 0, 0, [0], i, {})]
    ra, out = a.step(_obs(SC, VIEWS[i], 1, P), inbox)
    rb, _ = b.step(_obs(SC, VIEWS[i], 1, P), [])
    assert np.isfinite(ra.u).all()
    np.testing.assert_array_equal(ra.u, rb.u)
    assert a.u == b.u
    assert all(np.isfinite(v) for v in a.lam.values())
    assert out


@pytest.mark.parametrize(
    ("opts", "name"), [({"certify": "yes"}, "certify"), ({"nesterov": 1}, "nesterov"),
                       ({"normalise": None}, "normalise")],
)  # fmt: skip
def test_bad_options_name_the_option(opts, name):
    with pytest.raises(ValueError, match=name):
        PipelinedDual(VIEWS[0], **opts)
    with pytest.raises(UsageError, match="unknown_option"):  # the registry refuses junk
        team.plan_for(SC, "dual", unknown_option=3)
