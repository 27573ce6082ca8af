"""The robust half split: what a robot commands when a coupling neighbour's state is missing.

Oracle: the exact half rows, evaluated at positions of the silent neighbour sampled inside the
uncertainty disc (and on its rim, where the worst case lives); the bound must hold at all.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbfmix.core.distributed.half import robust_half_command
from cbfmix.core.distributed.view import Observation, local_rows, robot_view
from cbfmix.core.status import Status
from cbfmix.scenario import parse_scenario
from tests.helpers import base_dict


def _pair(d: float, vmax: float | None, margin: float = 0.0):
    sd = base_dict(3, communication={"radius": 2.0}, collision={"radius": 0.8})
    if vmax is not None:
        sd["safety"]["max_speed"] = vmax
    sd["safety"]["margin"] = margin
    sd["robots"]["start"] = [[0.0, 0.0], [d, 0.0], [d, 1.5]]
    sd["formation"]["shape"] = [[0.0, 0.0], [3.0, 0.0], [3.0, 1.5]]  # pulls 1 and 2 apart
    sd["formation"]["edges"] = [[1, 2], [2, 3]]
    return parse_scenario(sd)


@pytest.mark.parametrize("seed", range(40))
def test_the_robust_half_rows_hold_wherever_the_silent_neighbour_can_be(seed):
    rng = np.random.default_rng(seed)
    vmax = float(rng.uniform(0.3, 2.0))
    d = float(rng.uniform(0.95, 1.95))  # inside both safe sets: 0.8 < d < 2
    scn = _pair(d, vmax, margin=float(rng.choice([0.0, 0.01])))
    view = robot_view(scn, 0)
    p = np.array(scn.start, dtype=float)
    p[1] += rng.normal(0, 0.02, 2)
    delta = float(rng.uniform(0.0, 0.08))
    obs = Observation(tick=1, t=0.02, p=p[0], neighbours={}, u_human=None, extra_p=None)
    res = robust_half_command(view, obs, {1: (p[1], delta)})
    assert res.status == Status.DEGRADED
    u = res.u
    assert np.all(np.abs(u) <= vmax + 1e-9)
    # samples inside the disc and on its rim
    ang = rng.uniform(0, 2 * np.pi, 300)
    rad = delta * np.concatenate([np.sqrt(rng.uniform(size=200)), np.ones(100)])
    for a, r in zip(ang, rad, strict=True):
        q = p[1] + r * np.array([np.cos(a), np.sin(a)])
        o = Observation(tick=1, t=0.02, p=p[0], neighbours={1: q}, u_human=None, extra_p=None)
        for row in local_rows(view, o).edges_with(1):
            assert row.g_self @ u + 0.5 * row.b >= -1e-9, (seed, row.family)


def test_with_no_uncertainty_it_is_the_plain_half_split():
    scn = _pair(1.6, 1.0)
    view = robot_view(scn, 0)
    p = np.array(scn.start, dtype=float)
    obs = Observation(tick=1, t=0.02, p=p[0], neighbours={}, u_human=None, extra_p=None)
    res = robust_half_command(view, obs, {1: (p[1], 0.0)})
    from cbfmix.core.distributed.half import HalfSolver

    hs = HalfSolver(view)
    hs.begin(Observation(tick=1, t=0.02, p=p[0], neighbours={1: p[1]}, u_human=None, extra_p=None))
    ref = hs.finish([])
    np.testing.assert_allclose(res.u, ref.u, atol=1e-9)
    assert np.abs(res.u).max() > 0.1, "the formation pulls: the command is not zero"


def test_without_a_speed_box_or_with_an_infeasible_bound_it_commands_zero():
    p = np.array([[0.0, 0.0], [1.6, 0.0]])
    obs = Observation(tick=1, t=0.02, p=p[0], neighbours={}, u_human=None, extra_p=None)
    # no speed box: no bound on where the neighbour is
    res = robust_half_command(robot_view(_pair(1.6, None), 0), obs, {1: (p[1], 0.01)})
    assert res.status == Status.DEGRADED and not res.u.any()
    # an uncertainty the half row cannot absorb (the disc reaches past the CM radius)
    res = robust_half_command(robot_view(_pair(1.6, 1.0), 0), obs, {1: (p[1], 0.5)})
    assert res.status == Status.DEGRADED and not res.u.any()
