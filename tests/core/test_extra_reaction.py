"""The extra-agent row robust to a late command (``safety.reaction_time``).

A command that lands ``tau'`` after its pose's instant applies from then to the end of its
period; until then the robot stands still while the extra agent keeps moving. The row of
:func:`barriers.extra_reaction_b` must keep the barrier at or above its margin at every instant
of the period, for every start delay up to the reaction time, every command in the box that
satisfies it and every motion of the agent within its speed bound. The oracle here is the exact
trajectory: piecewise-linear motion of both, and on each piece the exact minimum of the
quadratic ``|d(theta)|^2``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.core import barriers as bar
from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.distributed import planar
from cbfmix.core.distributed.view import Observation, local_rows, robot_view
from cbfmix.core.rows import RowBuilder
from cbfmix.core.status import Status
from cbfmix.scenario import ScenarioError, parse_scenario
from cbfmix.team import DistributedController


def _min_h_over(d0, pieces, r):
    """min over the period of |d|^2 - r^2, d(0) = d0, each piece (duration, velocity of d)."""
    d = np.array(d0, float)
    best = float(d @ d)
    for L, w in pieces:
        ww = float(w @ w)
        th = 0.0 if ww == 0.0 else min(max(-float(d @ w) / ww, 0.0), L)
        e = d + th * w
        best = min(best, float(e @ e))
        d = d + L * w
        best = min(best, float(d @ d))
    return best - r * r, d


def _period(d, u, tau_start, dt, agent_v):
    """The pieces of one period: the robot still until ``tau_start`` then at ``u``; the agent's
    velocity ``agent_v[k]`` on the k-th of len(agent_v) equal parts. d = p - p_e, so its
    velocity is u_robot - v_agent."""
    cuts = sorted({0.0, tau_start, dt, *(dt * k / len(agent_v) for k in range(len(agent_v)))})
    pieces = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        if b - a <= 0.0:
            continue
        mid = 0.5 * (a + b)
        ve = agent_v[min(int(mid / dt * len(agent_v)), len(agent_v) - 1)]
        ur = u if mid >= tau_start else np.zeros(2)
        pieces.append((b - a, ur - ve))
    return pieces


def _case(draw_or_rng, vals):
    """The geometry of one case from a dict of drawn values."""
    rate = vals["rate"]
    dt = 1.0 / rate
    tau = vals["tau_frac"] * dt
    a = vals["a_frac"] * rate
    v = np.array(vals["v"])
    umax, r, m = vals["umax"], vals["r"], vals["margin"]
    ang = vals["angle"]
    n = np.array([math.cos(ang), math.sin(ang)])
    # |d| such that x~ = |d|^2 - r^2 - m - tau rho(d) lands at the drawn level
    rho_n = 2.0 * float(np.abs(n) @ v)
    # solve s^2 - tau rho_n s - (r^2 + m + level) = 0 for s = |d| > 0
    level = vals["level"]
    c0 = r * r + m + level
    s = 0.5 * (tau * rho_n + math.sqrt((tau * rho_n) ** 2 + 4.0 * max(c0, 0.0)))
    d = s * n
    return rate, dt, tau, a, v, umax, r, m, d


def _row(d, v, umax, r, m, a, rate, tau):
    h = float(d @ d) - r * r
    rob = 2.0 * float(np.abs(d) @ v)
    c = bar.extra_reaction_term(umax, v, tau)
    b = bar.extra_reaction_b(h - m, rob, a, rate, tau, c)
    return 2.0 * d, float(b), h, rob, c


def _command_on_the_row(g, b, umax, u0):
    """A command in the box on or above the row g.u + b >= 0: u0 if it satisfies it, else the
    point of the segment from u0 to the box corner that maximises g.u where the row is tight
    (None when even that corner cannot satisfy it: the row is infeasible)."""
    corner = umax * np.sign(g)
    if g @ corner + b < 0:
        return None
    if g @ u0 + b >= 0:
        return u0
    lam = -(g @ u0 + b) / (g @ (corner - u0))
    return u0 + min(1.0, lam) * (corner - u0)


def _agent_motion(kind, d, v, rng, parts=8):
    if kind == "towards":  # p_e heads for the robot: the worst case of the linear bound
        return [np.sign(d) * v] * parts
    if kind == "corners":
        return [rng.choice([-1.0, 1.0], 2) * v for _ in range(parts)]
    return [rng.uniform(-1.0, 1.0, 2) * v for _ in range(parts)]


@settings(max_examples=400, deadline=None)
@given(
    rate=st.sampled_from([20.0, 50.0, 100.0]),
    tau_frac=st.one_of(st.just(0.0), st.just(0.5), st.floats(0.0, 0.9)),
    a_frac=st.floats(0.05, 1.0),
    v=st.tuples(*[st.one_of(st.just(0.0), st.floats(0.0, 1.5))] * 2),
    umax=st.floats(0.2, 3.0),
    r=st.floats(0.2, 2.0),
    margin=st.sampled_from([0.0, 0.001, 0.05]),
    angle=st.one_of(st.sampled_from([0.0, 0.5 * math.pi]), st.floats(0.0, 2 * math.pi)),
    level=st.one_of(st.just(0.0), st.floats(0.0, 0.2), st.floats(0.2, 4.0)),
    start_frac=st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0)),
    agent=st.sampled_from(["towards", "corners", "uniform"]),
    seed=st.integers(0, 2**31 - 1),
)
def test_a_late_command_keeps_the_row_at_every_instant(
    rate, tau_frac, a_frac, v, umax, r, margin, angle, level, start_frac, agent, seed
):
    """From x~ >= 0, a command in the box satisfying the row and starting anywhere in
    [0, reaction_time] keeps h - margin >= 0 at every instant of the period and gives
    x~ >= (1 - a dt) x~ at the next sample, whatever the agent does within its bound."""
    vals = dict(
        rate=rate, tau_frac=tau_frac, a_frac=a_frac, v=v, umax=umax, r=r, margin=margin,
        angle=angle, level=level,
    )  # fmt: skip
    rate, dt, tau, a, v, umax, r, m, d = _case(None, vals)
    rng = np.random.default_rng(seed)
    g, b, h, rob, c = _row(d, v, umax, r, m, a, rate, tau)
    x_t = h - m - tau * rob
    assert x_t >= -1e-9 * (1.0 + h)
    u = _command_on_the_row(g, b, umax, rng.uniform(-umax, umax, 2))
    if u is None:
        return  # no command in the box holds the row: nothing is promised
    assert g @ u + b >= -1e-12 * (1.0 + abs(b))
    start = start_frac * tau
    low, d1 = _min_h_over(d, _period(d, u, start, dt, _agent_motion(agent, d, v, rng)), r)
    tol = 1e-9 * (1.0 + float(d @ d))
    assert low - m >= -tol
    x_next = float(d1 @ d1) - r * r - m - tau * 2.0 * float(np.abs(d1) @ v)
    assert x_next >= (1.0 - a * dt) * x_t - tol


def _search_for_a_break(row_b, n=4000, seed=7):
    """A seeded search with the agent heading for the robot and the latest start: the first
    case where a command satisfying the row ``row_b`` (a mutation) still goes below the margin
    within the period, or None."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        rate = float(rng.choice([20.0, 50.0, 100.0]))
        dt = 1.0 / rate
        tau = float(rng.uniform(0.2, 0.9)) * dt
        a = float(rng.uniform(0.05, 1.0)) * rate
        v = rng.uniform(0.0, 1.5, 2)
        umax, r, m = float(rng.uniform(0.2, 3.0)), float(rng.uniform(0.2, 2.0)), 0.0
        ang = float(rng.uniform(0, 2 * math.pi))
        n_ = np.array([math.cos(ang), math.sin(ang)])
        rho_n = 2.0 * float(np.abs(n_) @ v)
        s = 0.5 * (tau * rho_n + math.sqrt((tau * rho_n) ** 2 + 4.0 * r * r))
        s *= 1.0 + float(rng.uniform(0.0, 0.02))
        d = s * n_
        h = float(d @ d) - r * r
        rob = 2.0 * float(np.abs(d) @ v)
        b = row_b(h - m, rob, a, rate, tau, bar.extra_reaction_term(umax, v, tau))
        u = _command_on_the_row(2.0 * d, b, umax, np.zeros(2))
        if u is None:
            continue
        low, d1 = _min_h_over(d, _period(d, u, tau, dt, [np.sign(d) * v]), r)
        x_next = float(d1 @ d1) - r * r - tau * 2.0 * float(np.abs(d1) @ v)
        if low < -1e-9 or x_next < -1e-9:
            return low, x_next
    return None


def test_the_search_finds_nothing_against_the_robust_row():
    assert _search_for_a_break(bar.extra_reaction_b) is None


def test_the_plain_row_breaks_under_a_late_start():
    """The row before this change (b = a x - rho, no reaction time) is broken by the same
    search: the robot stands still while the agent comes on."""

    def plain(x, rob, a, rate, tau, c):
        return a * x - rob

    assert _search_for_a_break(plain) is not None


def test_moving_away_faster_is_needed():
    """Without the factor 1 / (1 - reaction rate) on a row that makes the robot move away, a
    command starting late falls short."""

    def no_factor(x, rob, a, rate, tau, c):
        return a * (x - tau * rob) - rob - c

    assert _search_for_a_break(no_factor) is not None


def test_the_tightening_grows_and_c_pays_for_it():
    """The tightening reaction * rho(d) grows when the agent moves across d: an agent passing
    at 1 m/s beside a robot on the robust boundary (x~ = 0, rho = 0) leaves x~ < 0 after a
    period of standstill unless the row asks for the growth c. The worked numbers: d = (1.2,
    0), r = 1.2, v = (0, 1), box 1 m/s, 50 Hz, reaction 15 ms (3/4 of the period)."""
    d, v, r, rate, tau, umax = np.array([1.2, 0.0]), np.array([0.0, 1.0]), 1.2, 50.0, 0.015, 1.0
    dt = 1.0 / rate
    agent = [np.array([0.0, 1.0])]

    def x_next(b):
        u = _command_on_the_row(2.0 * d, b, umax, np.zeros(2))
        _, d1 = _min_h_over(d, _period(d, u, tau, dt, agent), r)
        return float(d1 @ d1) - r * r - tau * 2.0 * float(np.abs(d1) @ v)

    c = bar.extra_reaction_term(umax, v, tau)
    assert c == pytest.approx(0.06)
    assert x_next(bar.extra_reaction_b(0.0, 0.0, 1.0, rate, tau, 0.0)) < -1e-4  # without c
    assert x_next(bar.extra_reaction_b(0.0, 0.0, 1.0, rate, tau, c)) >= 0.0


def test_reaction_zero_is_the_plain_row_bit_for_bit():
    rng = np.random.default_rng(3)
    x, rob = rng.normal(0, 2, 50), rng.uniform(0, 3, 50)
    np.testing.assert_array_equal(bar.extra_reaction_b(x, rob, 0.7, 50.0, 0.0, 0.0), 0.7 * x - rob)
    assert bar.extra_reaction_term(1.0, np.array([0.5, 0.5]), 0.0) == 0.0


SCN = {
    "name": "t",
    "robots": {"start": [[0.0, 0.0], [1.0, 0.0]]},
    "formation": {"shape": [[0, 0], [1, 0]], "edges": [[1, 2]]},
    "safety": {"alpha": 1.0, "collision": {"radius": 0.3}, "max_speed": 1.0},
    "extra_agents": [{"start": [3.0, 3.0], "radius": 0.5, "max_speed": [0.5, 0.4]}],
    "control": {"rate_hz": 50},
    "sim": {"rate_hz": 100, "duration_s": 1},
}


def _scn(**safety):
    d = {**SCN, "safety": {**SCN["safety"], **safety}}
    d = {k: v for k, v in d.items()}
    for k, v in list(d["safety"].items()):
        if v is None:
            del d["safety"][k]
    return parse_scenario(d, "t.yaml")


def test_the_default_is_zero_and_a_given_time_is_kept():
    assert _scn().safety.reaction_time == 0.0
    assert _scn(reaction_time=0).safety.reaction_time == 0.0
    assert _scn(reaction_time=0.015).safety.reaction_time == 0.015
    assert _scn(reaction_time=0, max_speed=None).safety.reaction_time == 0.0


@pytest.mark.parametrize(
    "safety, says",
    [
        ({"reaction_time": 0.02}, "below one control period (0.02 s"),
        ({"reaction_time": 1e9}, "below one control period"),
        ({"reaction_time": -0.001}, "must be >= 0"),
        ({"reaction_time": "10ms"}, "must be a number"),
        ({"reaction_time": float("nan")}, "must be finite"),
        ({"reaction_time": 0.005, "max_speed": None}, "needs safety.max_speed"),
        ({"reaction_time": 0.005, "sampled_data": "off"}, "needs safety.max_speed"),
    ],
)
def test_a_bad_reaction_time_is_one_clear_error(safety, says):
    with pytest.raises(ScenarioError) as e:
        _scn(**safety)
    text = str(e.value)
    assert "t.yaml" in text and "safety.reaction_time" in text and says in text


def test_a_reaction_time_without_extra_agents_is_refused_as_having_no_effect():
    """It bounds the extra-agent rows only: a reader could take it for a margin on every row."""
    d = {**SCN, "safety": {**SCN["safety"], "reaction_time": 0.01}}
    del d["extra_agents"]
    with pytest.raises(ScenarioError) as e:
        parse_scenario(d, "t.yaml")
    text = str(e.value)
    assert "t.yaml: safety.reaction_time: has no effect without extra_agents" in text
    assert len(text.strip().splitlines()) == 1, text
    assert parse_scenario({**d, "safety": SCN["safety"]}, "t.yaml").safety.reaction_time == 0.0
    # broken extra agents say so themselves; the reaction time adds no second message
    bad = {**d, "extra_agents": [{"start": "here"}]}
    with pytest.raises(ScenarioError) as e:
        parse_scenario(bad, "t.yaml")
    assert "extra_agents[0]" in str(e.value) and "no effect" not in str(e.value)


def test_the_team_filter_and_the_robot_build_the_same_extra_rows():
    """RowBuilder (centralized) and local_rows (one robot's) give the same robust constant."""
    scn = _scn(reaction_time=0.012)
    rng = np.random.default_rng(5)
    rb = RowBuilder(scn)
    ex = [i for i, nm in enumerate(rb.names) if nm.startswith("extra:")]
    for _ in range(50):
        p = rng.uniform(-2, 2, (2, 2))
        ep = rng.uniform(-2, 2, (1, 2))
        rows = rb.build(p, ep)
        for i in range(2):
            view = robot_view(scn, i)
            obs = Observation(0, 0.0, p[i], {1 - i: p[1 - i]}, extra_p=ep)
            lr = local_rows(view, obs)
            k = ex[i]
            got = float(lr.ind_b[lr.ind_family == bar.EXTRA][0])
            assert got == pytest.approx(float(rows.b[k]), rel=1e-12, abs=1e-12)


# --- the first fallback: the margin gives way before a wall -------------------------------

CORNER = {
    **SCN,
    "robots": {"start": [[-0.998, 0.0], [2.5, 2.5]]},
    "formation": {"shape": [[0, 0], [0, 1.5]], "edges": [[1, 2]]},
    "safety": {
        **SCN["safety"],
        "reaction_time": 0.015,
        "arena": {"x": [-1.0, 5.0], "y": [-5.0, 5.0]},
    },  # fmt: skip
    "extra_agents": [{"start": [3.0, 3.0], "radius": 0.5, "max_speed": [1.0, 1.0]}],
}
P_CORNER = np.array([[-0.998, 0.0], [2.5, 2.5]])
E_CORNER = np.array([[-0.998 + 2.13, 0.0]])  # the agent 2.13 m in front of robot 1


def _corner_rows():
    """Robot 1, 2 mm from its x_min wall with the agent coming on: the wall keeps u_x >= -0.002
    (and it has room for u_x >= -0.1 in one period), the plain extra-agent row asks u_x <=
    +0.006, the row with a 15 ms margin u_x <= -0.147."""
    scn = parse_scenario(CORNER, "corner.yaml")
    view = robot_view(scn, 0)
    obs = Observation(0, 0.0, P_CORNER[0], {1: P_CORNER[1]}, extra_p=E_CORNER)
    return scn, local_rows(view, obs)


def _individual(lr, b):
    return [(float(g[0]), float(g[1]), float(c)) for g, c in zip(lr.ind_g, b, strict=True)]


def test_the_corner_has_a_command_only_without_the_margin():
    _, lr = _corner_rows()
    assert lr.ind_b_plain is not None
    assert planar.project(0.0, 0.0, _individual(lr, lr.ind_b), 1.0) is None
    assert planar.project(0.0, 0.0, _individual(lr, lr.ind_b_plain), 1.0) is not None
    ex = lr.ind_family == bar.EXTRA  # the margin only tightens the extra-agent rows
    assert (lr.ind_b[ex] < lr.ind_b_plain[ex]).all()
    np.testing.assert_array_equal(lr.ind_b[~ex], lr.ind_b_plain[~ex])
    assert (
        local_rows(
            robot_view(_scn(), 0),
            Observation(0, 0.0, P_CORNER[0], {1: P_CORNER[1]}, extra_p=E_CORNER),
        ).ind_b_plain
        is None
    )  # no margin, no second set


def _check_corner_command(u, lr):
    """The wall and the plain extra-agent row hold, the row with the margin does not."""
    x = np.asarray(u, dtype=float)
    assert (lr.ind_g @ x + lr.ind_b_plain >= -1e-6).all()
    assert (lr.ind_g @ x + lr.ind_b < -1e-3).any()


@pytest.mark.parametrize("method", ["admm", "dual"])
@pytest.mark.parametrize("schedule", ["pipelined", "lockstep"])
def test_a_cornered_robot_gives_up_the_margin_not_the_wall(method, schedule):
    """With the margin its rows leave no command; it keeps the wall and the plain extra-agent
    row and says so (``reaction_dropped``); its partner, not cornered, keeps the margin. The
    code before kept the extra-agent row by going through the wall (S11: 612 violating ticks
    at 10 ms, admm, T = 10 ms)."""
    scn, lr = _corner_rows()
    ctl = DistributedController(scn, method, schedule=schedule)
    out = ctl.tick(0, 0.0, P_CORNER, E_CORNER, None, np.zeros((2, 2)))
    _check_corner_command(out.u[0], lr)
    assert out.extras["reaction_dropped"].tolist() == [True, False]
    assert out.status[0] != Status.UNCERTIFIED


def test_the_team_filter_gives_up_the_margin_not_the_wall():
    scn, lr = _corner_rows()
    res = CentralizedFilter(scn).step(P_CORNER, E_CORNER, np.zeros((2, 2)))
    _check_corner_command(res.u[0], lr)
    assert res.info["reaction_dropped"].tolist() == [True, False]
    assert not res.relaxed  # the plain rows have an exact solution here


def test_a_team_filter_that_can_keep_the_margin_by_giving_way_on_cm_keeps_it():
    """The margin ranks above the CM rows: a relaxation that only gives way on CM rows (or on a
    wall within its room for the period) is kept (S11 centralized at 20 ms: 253 CM ticks, no
    extra-agent tick, where dropping the margin there broke extra:1:2)."""
    scn, _ = _corner_rows()
    f = CentralizedFilter(scn)
    rows = f.builder.build(P_CORNER, E_CORNER)
    cm_only = type("R", (), {})()
    cm_only.status, cm_only.rows, cm_only.u = np.zeros(2, int), rows, np.zeros((2, 2))
    cm_only.info = {"gave_way": [bar.CM]}
    assert not f._margin_costs_more(cm_only)
    cm_only.info = {"gave_way": [bar.EXTRA]}
    assert f._margin_costs_more(cm_only)
    beyond = type("R", (), {})()
    beyond.status, beyond.rows, beyond.info = np.zeros(2, int), rows, {"gave_way": [bar.ARENA]}
    beyond.u = np.array([[-0.15, 0.0], [0.0, 0.0]])  # 2 mm from the wall: through it in a period
    assert f._margin_costs_more(beyond)
    beyond.u = np.array([[-0.099, 0.0], [0.0, 0.0]])  # within its room (0.1 m/s)
    assert not f._margin_costs_more(beyond)
