"""The consensus method (Tan & Dimarogonas on one composite barrier): terms, local step, steady
state against the composite-centralized reference, the thesis's failure cases, message loss."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.core import barriers as bar
from cbfmix.core.distributed.consensus import (
    ConsensusSolver,
    Params,
    composite_centralized,
    exp_terms,
    local_step,
    sat,
)
from cbfmix.core.distributed.view import Message, Observation, robot_view
from cbfmix.core.mixer import Mixer
from cbfmix.core.rows import RowBuilder
from cbfmix.core.status import Status
from cbfmix.errors import UsageError
from cbfmix.scenario import load_scenario, parse_scenario
from cbfmix.simulate import simulate
from cbfmix.team import DistributedController
from tests.helpers import exact_qp, random_team

K5 = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "k5_huil.yaml"
K5A = [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]]
STAR = [[1, 2], [2, 3], [2, 4], [2, 5]]
UH = np.array([1.0, -0.5])  # human command used in frozen states


# ----------------------------------------------------------------- helpers


def k5a_scenario(start, safety, *, human=True, options=None, duration=10.0):
    """The thesis's S12 family: K5a on the star graph, robot 5 driven around a rectangle."""
    d = {
        "name": "s12",
        "robots": {"start": start},
        "formation": {"shape": K5A, "edges": STAR},
        "safety": {"alpha": 1.0, **safety},
        "control": {"rate_hz": 50, "options": options or {}},
        "sim": {"rate_hz": 200, "duration_s": duration},
    }
    if human:
        legs = [[0, -2], [2, 0], [0, 2], [-2, 0], [0, 0]]
        d["human"] = {
            "robot": 5,
            "input": {"script": [{"t": 2 * (k + 1), "v": v} for k, v in enumerate(legs)]},
        }
    return parse_scenario(d)


def with_options(scn, **options):
    return dataclasses.replace(scn, control=dataclasses.replace(scn.control, options=options))


def active_state(seed):
    """A random team moved next to its limits so the composite constraint binds.

    Positions are scaled about their centroid so the longest CM edge is at 0.95 r_cm (the
    formation then pulls outwards) or, without CM, the closest OA pair at 1.08 r_oa (the formation
    pulls inwards). Returns (scenario, positions, extra positions).
    """
    scn, p, _, ep = random_team(seed, 3, 6)
    s = scn.safety
    c = p.mean(axis=0)
    pairs = RowBuilder(scn).oa_pairs
    if s.cm_radius is not None:
        d = np.linalg.norm(p[scn.edges[:, 0]] - p[scn.edges[:, 1]], axis=1).max()
        pos, grow = c + (p - c) * (0.95 * s.cm_radius / d), 1.3
    elif len(pairs) == 0:
        return None
    else:
        d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1).min()
        pos, grow = c + (p - c) * (1.08 * s.oa_radius / d), 0.7
    if ep is not None:
        ep = c + (ep - c) * 0.3
    return dataclasses.replace(scn, shape=(pos - c) * grow), pos, ep


def run_frozen(scn, pos, ep, uh, ticks, tol=1e-4, **options):
    """Repeat ticks at a frozen state until the command matches the composite reference."""
    ref = composite_centralized(scn, pos, ep, None, u_human=uh, **options)
    ctl = DistributedController(scn, "consensus", schedule="lockstep", **options)
    sum_ly = []
    for k in range(ticks):
        out = ctl.tick(k, k / scn.control.rate_hz, pos, ep, uh, None)
        sum_ly.append(sum(s.Ly for s in ctl.solvers))
        err = float(np.abs(out.u - ref.u).max())
        if err < tol and k >= 3:
            break
    return ref, out, err, np.array(sum_ly), ctl


def reference_terms(scn, pos, ep, prm):
    """Independent composite: H, dH/dp and the robust drift from the team-wide rows."""
    rows = RowBuilder(scn).build(pos, ep)
    s = scn.safety
    if s.arena is not None:
        A = s.arena
        L = prm.wall_scale or 0.5 * min(A.x_max - A.x_min, A.y_max - A.y_min)
    else:
        L = prm.wall_scale or (s.wedge.offset if s.wedge is not None else 1.0)
    scale = np.empty(len(rows))
    for r, f in enumerate(rows.family):
        if f == bar.CM:
            scale[r] = s.cm_radius**2
        elif f == bar.OA:
            scale[r] = s.oa_radius**2
        elif f == bar.ARENA:
            scale[r] = L
        elif f == bar.WEDGE:
            scale[r] = (
                L * math.hypot(s.wedge.slope, 1.0) if (s.arena is not None or prm.wall_scale) else L
            )
        elif f == bar.OBSTACLE:
            k = (rows.index[r] - RowBuilder(scn).offsets[bar.OBSTACLE]) // scn.n
            scale[r] = s.obstacles[k].radius ** 2
        else:
            k = (rows.index[r] - RowBuilder(scn).offsets[bar.EXTRA]) // scn.n
            scale[r] = scn.extras[k].radius ** 2
    hn = (rows.h - s.margin) / scale
    phi, psi = exp_terms(hn, prm.p, prm.clip)
    H = float((1.0 / len(rows) - phi).sum())
    robust = s.alpha * (rows.h - s.margin) - rows.b  # the rows' robust extra-agent term
    drift = float((psi * robust / scale).sum())
    return H, drift, rows, hn


# ----------------------------------------------------------------- pure pieces


def test_sat_filter_is_linear_in_its_band_and_saturates_outside():
    w = 0.5
    z = np.linspace(-w, w, 21)
    np.testing.assert_allclose(sat(z, w), z / w)
    assert sat(0.3, w) + sat(-0.1, w) == pytest.approx(sat(0.2, w))  # linear inside the band
    np.testing.assert_array_equal(
        sat([-1e9, -w * 1.01, w * 1.01, 7.0, np.inf], w), [-1, -1, 1, 1, 1]
    )
    # the thesis's bug (P4) was one-sided: +1 for z >= w and -1 otherwise; a real filter is odd
    assert sat(0.1, w) == -sat(-0.1, w) and sat(0.1, w) > 0


def test_exponential_is_clipped_by_its_tangent_no_overflow():
    p, clip = 10.0, 20.0
    hn = np.array([-1e8, -1e3, -2.0 - 1e-9, -2.0, -2.0 + 1e-9, -0.5, 0.0, 3.0, 1e6])
    phi, psi = exp_terms(hn, p, clip)
    assert np.isfinite(phi).all() and np.isfinite(psi).all()
    # C^1 at the clip point -p hn = clip, and above 1 wherever hn < 0
    e = math.exp(clip)
    assert phi[2] == pytest.approx(e, rel=1e-6) and phi[4] == pytest.approx(e, rel=1e-6)
    assert psi[2] == pytest.approx(p * e) and psi[4] == pytest.approx(p * e, rel=1e-6)
    assert (phi[hn < 0] > 1).all() and (phi[hn >= 0] <= 1).all()
    # exact exponential inside the safe set
    np.testing.assert_allclose(phi[5:8], np.exp(-p * hn[5:8]))


@given(
    hn=st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=60),
    p=st.floats(0.05, 60.0),
    clip=st.floats(0.0, 40.0),
)
@settings(max_examples=400, deadline=None)
def test_composite_nonnegative_implies_every_barrier_nonnegative(hn, p, clip):
    """Inner approximation, on the scalar composite: H >= 0 => every hn_k >= 0 (up to rounding:
    e^{-p hn} rounds to 1 for |p hn| below an ulp)."""
    hn = np.asarray(hn)
    phi, _ = exp_terms(hn, p, clip)
    H = (1.0 / len(hn) - phi).sum()
    assert np.isfinite(H)
    if H >= 0:
        assert (hn >= -4e-16 * len(hn) / p).all()


SMALL = {
    "name": "all-families",
    "robots": {"start": [[-1.0, 0.0], [0.0, 0.5], [1.0, -0.5]]},
    "formation": {"shape": [[-1, 0], [0, 0.5], [1, -0.5]], "edges": [[1, 2], [2, 3]]},
    "safety": {
        "alpha": 1.0, "communication": {"radius": 2.5},
        "collision": {"radius": 0.4, "pairs": "all"},
        "arena": {"x": [-3, 3], "y": [-2, 2.5]}, "wedge": {"slope": 0.1, "offset": 2.0},
        "obstacles": [{"center": [0.0, -1.5], "radius": 0.3}], "margin": 0.05,
    },
    "extra_agents": [{"start": [2.0, 1.5], "radius": 0.5, "max_speed": [0.4, 0.2]}],
    "control": {"rate_hz": 50}, "sim": {"rate_hz": 100, "duration_s": 1},
}  # fmt: skip


@given(
    xy=st.lists(st.tuples(st.floats(-3.5, 3.5), st.floats(-2.5, 3.0)), min_size=4, max_size=4),
    p=st.floats(0.5, 40.0),
)
@settings(max_examples=200, deadline=None)
def test_composite_inner_approximation_on_a_team_with_every_family(xy, p):
    """H >= 0 (the composite the robots enforce) => every row's h_k >= margin (h_k >= 0)."""
    scn = parse_scenario(SMALL)
    pos, ep = np.array(xy[:3]), np.array(xy[3:])
    sol = composite_centralized(scn, pos, ep, np.zeros((3, 2)), p=p)
    h = RowBuilder(scn).values(pos, ep)
    assert math.isfinite(sol.H)
    if sol.H >= 0:
        assert (h >= scn.safety.margin - 1e-12).all()


def test_weights_are_one_over_all_rows_and_terms_match_an_independent_composite():
    """1/M over ALL rows (P8), the normalisation, the robust term, and the per-robot split:
    sum_i (a_i.u_i + b_i) = -(dH/dt + alpha H) + drift, checked by finite differences."""
    rng = np.random.default_rng(0)
    cases = [(parse_scenario(SMALL), None)] + [
        random_team(s, 2, 7)[:1] + (None,) for s in range(12)
    ]
    for scn, _ in cases:
        pos = np.array(scn.start, dtype=float) + rng.normal(0, 0.05, (scn.n, 2))
        ep = np.array([e.start for e in scn.extras]) if scn.extras else None
        prm = Params(p=4.0)
        sol = composite_centralized(scn, pos, ep, np.zeros((scn.n, 2)), p=4.0)
        M = RowBuilder(scn).m
        assert sol.share.sum() == pytest.approx(M), "row shares must add up to M"
        H, drift, _, _ = reference_terms(scn, pos, ep, prm)
        assert sol.H == pytest.approx(H, rel=1e-9, abs=1e-9)
        u = rng.normal(0, 1, (scn.n, 2))
        d = 1e-6
        Hp = reference_terms(scn, pos + d * u, ep, prm)[0]
        Hm = reference_terms(scn, pos - d * u, ep, prm)[0]
        dH = (Hp - Hm) / (2 * d)
        lhs = float((np.einsum("ik,ik->i", sol.a, u) + sol.b).sum())
        rhs = -(dH + scn.safety.alpha * H) + drift
        assert lhs == pytest.approx(rhs, rel=1e-5, abs=1e-6)


def test_extra_agent_term_is_the_worst_case_over_its_speed_box():
    """The drift term uses |dx| v_x + |dy| v_y: the same whichever side the agent is on."""
    d = {**SMALL, "safety": {"alpha": 1.0}, "robots": {"start": [[0.0, 0.0]]},
         "formation": {"shape": [[0, 0]], "edges": []}}  # fmt: skip
    scn = parse_scenario(d)
    bs = []
    for ep in ([0.6, 0.6], [-0.6, -0.6], [0.6, -0.6], [-0.6, 0.6]):
        bs.append(
            composite_centralized(scn, np.zeros((1, 2)), np.array([ep]), np.zeros((1, 2)), p=2.0).b[
                0
            ]
        )
    np.testing.assert_allclose(bs, bs[0])
    # and larger (more demanding) than with a resting agent, by psi 2(|dx| vx + |dy| vy) / r^2
    still = dataclasses.replace(
        scn, extras=(dataclasses.replace(scn.extras[0], max_speed=np.zeros(2)),)
    )
    b0 = composite_centralized(
        still, np.zeros((1, 2)), np.array([[0.6, 0.6]]), np.zeros((1, 2)), p=2.0
    ).b[0]
    hn = (0.72 - 0.25) / 0.25
    assert bs[0] - b0 == pytest.approx(
        2.0 * math.exp(-2.0 * hn) * 2 * (0.6 * 0.4 + 0.6 * 0.2) / 0.25
    )


# ----------------------------------------------------------------- the local step


@given(
    a=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    ur=st.tuples(st.floats(-4, 4), st.floats(-4, 4)),
    wt=st.floats(0.2, 10.0),
    budget=st.floats(-10, 10),
    vmax=st.floats(0.2, 3.0),
)
@settings(max_examples=300, deadline=None)
def test_local_step_is_the_exact_boxed_qp(a, ur, wt, budget, vmax):
    a, ur = np.array(a), np.array(ur)
    stp = local_step(a, ur, wt, budget, vmax, eps=1e-14)
    assert np.isfinite(stp.u).all() and math.isfinite(stp.c)
    assert (np.abs(stp.u) <= vmax + 1e-12).all()
    # the oracle gets the row scaled to unit norm: DAQP's feasibility tolerance is absolute, so
    # a row of norm 2e-3 would otherwise count as satisfied while violated by 1e-6
    scale = max(float(np.linalg.norm(a)), 1e-300)
    u_ex, feasible = exact_qp(
        -a[None, :] / scale, np.array([budget / scale]), ur[None, :], np.array([wt]), vmax
    )
    if stp.region:
        return
    if feasible and budget - (-vmax * np.abs(a).sum()) > 1e-7:
        assert stp.feasible
        assert a @ stp.u <= budget + 1e-9
        np.testing.assert_allclose(stp.u, u_ex[0], atol=2e-6)
    elif not feasible:
        assert not stp.feasible
        np.testing.assert_allclose(
            stp.u, np.clip(ur - Params.price * a / wt, -vmax, vmax), atol=1e-12
        )


def test_local_step_error_region_and_consensus_variable():
    ur = np.array([0.7, -0.4])
    # a = 0 exactly, share met: u = u_ref, status-feasible
    stp = local_step(np.zeros(2), ur, 1.0, 0.3, 2.0)
    assert stp.region and stp.feasible and np.array_equal(stp.u, ur) and stp.c < 0
    # a ~ 0 with a positive deficit: infeasible, never NaN; cancelling terms -> stop
    stp = local_step(np.array([1e-9, 0.0]), ur, 1.0, -0.2, 2.0, g_abs=50.0)
    assert stp.region and not stp.feasible and np.array_equal(stp.u, np.zeros(2))
    assert math.isfinite(stp.c) and stp.c > 1e6, "a large positive c hands the share to the peers"
    # ... negligible terms (nothing near) -> keep the capped relaxation (~ u_ref)
    stp = local_step(np.array([1e-9, 0.0]), ur, 1.0, -0.2, 2.0, g_abs=1e-9)
    assert not stp.feasible and np.abs(stp.u - ur).max() < 1e-6
    # without a box binding, c is the thesis's closed form ((Ly) + a.u_ref + b) w / |a|^2
    a, wt, budget = np.array([0.6, -0.8]), 2.0, -0.5
    stp = local_step(a, ur, wt, budget, 100.0)
    assert stp.c == pytest.approx((a @ ur - budget) * wt / (a @ a))
    np.testing.assert_allclose(stp.u, ur - stp.c * a / wt)


# ----------------------------------------------------------------- the composite reference


def test_composite_centralized_is_the_exact_single_row_qp():
    for seed in range(15):
        if active_state(seed) is None:
            continue
        scn, pos, ep = active_state(seed)
        sol = composite_centralized(scn, pos, ep, None, u_human=UH, reserve=0)
        w = scn.weights()
        A = -sol.a.reshape(1, -1)
        u_ex, feasible = exact_qp(A, np.array([-sol.b.sum()]), sol.u_ref, w, sol.vmax)
        assert feasible == sol.feasible
        if feasible:
            np.testing.assert_allclose(sol.u, u_ex, atol=1e-6)
            if sol.mu > 0 and np.isfinite(sol.mu):
                # the closed form without the box: u = u_ref - mu a / w, when the box does not bind
                free = sol.u_ref - sol.mu * sol.a / w[:, None]
                if (np.abs(free) < sol.vmax).all():
                    mu = (np.einsum("ik,ik->i", sol.a, sol.u_ref) + sol.b).sum() / (
                        np.einsum("ik,ik->i", sol.a, sol.a) / w
                    ).sum()
                    assert sol.mu == pytest.approx(mu, rel=1e-9)


# ----------------------------------------------------------------- steady state


# Random teams (tests.helpers.random_team) moved next to their limits (active_state), chosen
# among seeds 0..39 where the composite is feasible, active (mu > 0) and H > 0. Excluded, and
# why (documented limitations, see the module docstring): 25 and 32 (a binding speed box puts a
# robot in a flat of its budget map at the optimum: a 2-cycle, error ~1e-3), 39 (a robot with a
# tiny |a_i| relays between the others: converges, but needs more than 1500 ticks).
STEADY_SEEDS = [3, 5, 7, 8, 11, 13, 15, 31]


@pytest.mark.parametrize("seed", STEADY_SEEDS)
def test_steady_state_matches_the_composite_centralized_solution(seed):
    scn, pos, ep = active_state(seed)
    ref, out, err, sum_ly, ctl = run_frozen(scn, pos, ep, UH, 600, reserve=0.0, k0=5.0, w=1.0)
    assert ref.feasible and ref.mu > 0 and ref.H > 0, "the selection criterion"
    assert err < 1e-4
    assert np.abs(sum_ly).max() < 1e-12, "sum_i (L y)_i must be zero to rounding"
    assert (out.status == Status.OK).all()
    # the robot with the largest influence prices the constraint at the common multiplier
    strongest = max(ctl.solvers, key=lambda s: float(s._terms.a @ s._terms.a))
    assert strongest._step.c == pytest.approx(ref.mu, rel=1e-2)


@pytest.fixture(scope="module")
def k5_centralized():
    return simulate(load_scenario(K5), method="centralized", duration=14.0, progress=False)


@pytest.mark.parametrize("t", [6.0, 9.0, 13.5])
def test_steady_state_on_k5_with_the_default_parameters(k5_centralized, t):
    scn = load_scenario(K5)
    k = int(t * scn.control.rate_hz)
    pos, uh = k5_centralized.p[k], scn.human.script.at(t)
    ref, out, err, sum_ly, _ = run_frozen(scn, pos, None, uh, 400, reserve=0.0)
    assert ref.mu > 0, "the composite binds in this state"
    assert err < 1e-4
    assert np.abs(sum_ly).max() < 1e-12


def test_reserve_keeps_slack_and_stays_close_to_the_optimum(k5_centralized):
    scn = load_scenario(K5)
    pos, uh = k5_centralized.p[300], scn.human.script.at(6.0)
    ref = composite_centralized(scn, pos, None, None, u_human=uh)
    ctl = DistributedController(scn, "consensus", schedule="lockstep")
    for k in range(400):
        out = ctl.tick(k, k / 50, pos, None, uh, None)
    assert np.abs(out.u - ref.u).max() < 0.05
    # the reserve leaves every robot less constrained than the common price c
    for s in ctl.solvers:
        assert s._step.nu == 0.0 or s._step.nu < s._step.c


# ----------------------------------------------------------------- closed loop


@pytest.fixture(scope="module")
def k5_consensus():
    return simulate(
        load_scenario(K5),
        method="consensus",
        schedule="lockstep",
        progress=False,
        compare_centralized=True,
    )


def test_k5_huil_closed_loop_has_no_violation(k5_consensus):
    rec = k5_consensus
    s = rec.summary()
    assert s["violations"] == 0
    assert np.isfinite(rec.u).all()
    assert (np.abs(rec.u) <= load_scenario(K5).safety.max_speed + 1e-9).all(), "the box holds"
    # fallbacks only while the robots recover from their unsafe start (edges 1-2, 2-4 too long)
    assert not (rec.status[100:] == Status.RELAXED).any()
    assert not (rec.status == Status.STOPPED).any()


def test_k5_huil_closed_loop_tracks_the_composite_optimum(k5_consensus):
    rec, scn = k5_consensus, load_scenario(K5)
    gap = [
        np.abs(rec.u[k] - composite_centralized(scn, rec.p[k], None, rec.u_ref[k]).u).max()
        for k in range(100, rec.steps, 5)
    ]
    assert np.median(gap) < 1e-3
    assert np.percentile(gap, 90) < 0.05
    assert "max_gap_to_centralized" in rec.summary()  # the multi-row QP, reported not asserted
    # one round of y and one of c: 2 deg_i messages per robot per tick (star: 16 per tick)
    assert (rec.extra_arrays["messages"] == 16).all()


@pytest.mark.parametrize("p", [1.0, 15.0])
def test_all_robots_start_at_one_point_error_region(p):
    """S12-R: a_i = 0 exactly at the start (CM only, as in the thesis): no NaN, no violation."""
    # max_speed 10: consensus's own box without one (vcap), required with a human
    safety = {"communication": {"radius": 2.0}, "max_speed": 10.0}
    scn = k5a_scenario([[0.7, 0.7]] * 5, safety, options={"p": p})
    ctl = DistributedController(scn, "consensus", schedule="lockstep")
    pos = np.array(scn.start, dtype=float)
    u_ref = Mixer(scn).reference(Mixer(scn).nominal(pos), np.zeros(2))
    out = ctl.tick(0, 0.0, pos, None, np.zeros(2), u_ref)
    assert all(np.array_equal(s._terms.a, np.zeros(2)) for s in ctl.solvers), "the error region"
    assert np.isfinite(out.u).all()
    np.testing.assert_allclose(out.u, u_ref, atol=1e-12)
    if p == 15.0:  # b_i < 0: every share holds at u_ref
        assert (out.status == Status.OK).all()
    else:  # p = 1 is so conservative that H < 0 here: with a_i = 0 no robot can meet its share
        assert (out.status == Status.RELAXED).all()
    rec = simulate(scn, method="consensus", schedule="lockstep", progress=False)
    assert rec.summary()["violations"] == 0
    assert np.isfinite(rec.u).all()


def test_robots_far_apart_do_not_overflow():
    """100 m apart with p = 10: -p hn ~ 1e4 would overflow e^x (the thesis's nan_to_num case)."""
    far = (np.array(K5A) * 50.0).tolist()
    scn = k5a_scenario(far, {"communication": {"radius": 3.0}, "collision": {"radius": 0.9}},
                       human=False, options={"p": 10.0}, duration=20.0)  # fmt: skip
    sol = composite_centralized(scn, np.array(far), None, None)
    assert np.isfinite(sol.a).all() and np.isfinite(sol.b).all() and np.isfinite(sol.H)
    rec = simulate(scn, method="consensus", schedule="lockstep", progress=False)
    assert rec.summary()["violations"] == 0
    assert np.isfinite(rec.u).all()
    assert (rec.h[-1] >= 0).all(), "the team has come back inside every barrier"


# ----------------------------------------------------------------- messages


def test_missing_y_is_replaced_by_a_conservative_bound():
    """With 30 % loss every robot's (L y)_i is an upper bound of the true one, so the local
    shares still add up to at least the global constraint."""
    scn = load_scenario(K5)
    ctl = DistributedController(scn, "consensus", schedule="lockstep", drop=0.3, bus_seed=4)
    pos = np.array(scn.start, dtype=float)
    degraded = 0
    k0dt = Params.k0 / scn.control.rate_hz
    for k in range(150):
        y_before = np.array([s.y for s in ctl.solvers])
        uh = scn.human.script.at(k / 50)
        out = ctl.tick(k, k / 50, pos, None, uh, None)
        y_after = np.array([s.y for s in ctl.solvers])
        assert (np.abs(y_after - y_before) <= k0dt + 1e-15).all(), "|dy| <= k0 dt per tick"
        true_ly = np.array(
            [sum(y_before[i] - y_before[j] for j in s.peers) for i, s in enumerate(ctl.solvers)]
        )
        used = np.array([s.Ly for s in ctl.solvers])
        assert (used >= true_ly - 1e-12).all()
        assert used.sum() >= -1e-12
        degraded += int((out.status == Status.DEGRADED).sum())
        pos = pos + out.u / 50
        assert np.isfinite(out.u).all()
    assert degraded > 0


def test_messages_of_another_tick_are_ignored():
    scn = load_scenario(K5)
    v = robot_view(scn, 0)  # robot 1: its only peer is robot 2
    s = ConsensusSolver(v)
    obs = Observation(tick=7, t=0.14, p=np.array(scn.start[0], float),
                      neighbours={1: np.array(scn.start[1], float)})  # fmt: skip
    s.begin(obs)
    s.closing([Message("y", 6, 0, 1, 0, {"y": 100.0}), Message("y", 7, 0, 2, 0, {"y": 50.0})])
    assert s.Ly == 0.0, "stale tick and non-peer messages are not used (first tick: y_j = 0)"
    res = s.finish([Message("c", 6, 1, 1, 0, {"c": 1e9, "s": 1.0, "m": 1.0})])
    assert res.info["missing_y"] == [1] and res.info["missing_c"] == [1]
    assert res.status == Status.DEGRADED and s.y == 0.0
    # next tick, still nothing from robot 2: its y may have dropped by k0 dt
    obs.tick = 8
    s.begin(obs)
    s.closing([])
    assert s.Ly == pytest.approx(Params.k0 / 50)


def test_message_payloads_are_plain_floats_and_options_are_read():
    scn = with_options(load_scenario(K5), p=12.0, k0=2.0, w=0.25)
    ctl = DistributedController(scn, "consensus", schedule="lockstep")
    junk = with_options(load_scenario(K5), unknown_option=1)
    with pytest.raises(UsageError, match="unknown_option: is not an option"):
        DistributedController(junk, "consensus")
    assert (
        ctl.solvers[0].prm.p == 12.0
        and ctl.solvers[0].prm.k0 == 2.0
        and ctl.solvers[0].prm.w == 0.25
    )
    pos = np.array(scn.start, dtype=float)
    msgs = ctl.solvers[1].begin(ctl.observations(0, 0.0, pos, None, np.zeros(2))[1])
    assert {m.dst for m in msgs} == {0, 2, 3, 4} and all(type(m.data["y"]) is float for m in msgs)
    with pytest.raises(ValueError):
        Params.from_options({"w": 0.0})
