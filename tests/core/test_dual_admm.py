"""Edge dual ascent and edge ADMM: exactness, certification, loss, protocol hygiene.

States come from ``tests.helpers.random_team`` (seeded; N from 3 to 30). The distributed
solvers compute their own references from the formation (u_human = 0), so the centralized
comparator is given the same reference (``Mixer``), not the helper's random u_ref.
"""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.distributed.admm import AdmmSolver, project_halfspaces
from cbfmix.core.distributed.dual import DualSolver
from cbfmix.core.distributed.edge import exact_2d
from cbfmix.core.distributed.view import Message, robot_view
from cbfmix.core.mixer import Mixer
from cbfmix.core.rows import RowBuilder
from cbfmix.core.status import Status
from cbfmix.scenario import load_scenario, parse_scenario
from cbfmix.simulate import simulate
from cbfmix.team import DistributedController
from tests.helpers import base_dict, exact_qp, random_team

K5 = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "k5_huil.yaml"
METHODS = ("admm", "dual")
FALLBACK = {int(Status.UNCERTIFIED), int(Status.RELAXED), int(Status.STOPPED)}


def _state(seed):
    scn, p, _, extra = random_team(seed, 3, 30)
    mix = Mixer(scn)
    uh = np.zeros(2) if scn.human is not None else None
    return scn, p, extra, uh, mix.reference(mix.nominal(p), uh)


# ----------------------------------------------------------------- local exact solvers


def test_exact_2d_matches_an_active_set_oracle():
    rng = np.random.default_rng(7)
    for _ in range(400):
        m = int(rng.integers(1, 9))
        G, b = rng.normal(size=(m, 2)), rng.normal(size=m) + 0.5
        q = rng.normal(size=2) * 3
        vmax = None if rng.random() < 0.5 else 2.0
        x = exact_2d(q, G, b, vmax)
        y, ok = exact_qp(G, b, q[None], np.ones(1), vmax)
        assert (x is None) == (not ok)
        if ok:
            np.testing.assert_allclose(x, y.ravel(), atol=1e-6)


def test_the_plain_float_projection_is_exact_2d():
    """project_small (the u-step's projection) gives exact_2d's answer, to round-off, on random
    small problems with and without a speed box, feasible or empty."""
    from cbfmix.core.distributed.edge import project_small

    rng = np.random.default_rng(11)
    empty = 0
    for _ in range(3000):
        n = int(rng.integers(0, 7))
        G, b = rng.normal(size=(n, 2)), rng.uniform(-0.5, 1.0, n)
        q = rng.normal(size=2) * 2
        vmax = None if rng.random() < 0.3 else float(rng.uniform(0.2, 2.0))
        want = exact_2d(q, G, b, vmax)
        rows = [(float(g[0]), float(g[1]), float(c)) for g, c in zip(G, b, strict=True)]
        got = project_small(float(q[0]), float(q[1]), rows, vmax)
        assert (want is None) == (got is None)
        if want is None:
            empty += 1
        else:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert 0 < empty < 3000


def test_the_slab_projection_is_the_euclidean_projection():
    """ADMM's w-step: the generic two-half-space projection and the closed form agree with DAQP."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        d = rng.normal(size=2) * 2
        a_cm = np.concatenate([-2 * d, 2 * d])  # CM and OA rows of one edge are parallel
        A = np.stack([a_cm, -a_cm])
        b = np.array([rng.uniform(0, 10), rng.uniform(0, 10)])
        v = rng.normal(size=4) * 3
        w = project_halfspaces(v, A, b)
        y, ok = exact_qp(A, b, v.reshape(2, 2), np.ones(2), None)
        assert ok
        np.testing.assert_allclose(w, y.ravel(), atol=1e-7)
        A2 = rng.normal(size=(2, 4))  # non-parallel rows: the general case
        w2 = project_halfspaces(v, A2, b)
        y2, ok2 = exact_qp(A2, b, v.reshape(2, 2), np.ones(2), None)
        np.testing.assert_allclose(w2, y2.ravel(), atol=1e-7)
    # the solver's closed form (unit normal, interval) on a K5 edge equals the generic one
    scn = load_scenario(K5)
    ctl = DistributedController(scn, "admm", iterations=1)
    ctl.tick(0, 0.0, np.array(scn.start, float), None, np.zeros(2), None)
    s = next(x for x in ctl.solvers if x._owned)
    j = s._owned[0]
    A = np.array([np.concatenate([r.g_self, r.g_other]) for r in s.edges[j]])
    b = np.array([r.b for r in s.edges[j]])
    for _ in range(50):
        v = tuple(rng.normal(size=4) * 4)
        np.testing.assert_allclose(
            s._project_edge(j, v), project_halfspaces(np.array(v), A, b), atol=1e-10
        )


# ----------------------------------------------------------------- exactness

# Seeds of random_team(seed, 3, 30) with active coupling rows, N = 3 .. 27, both OA modes,
# with and without a speed box, one state outside the safe set (16). Surveyed on seeds 0..39:
# the centralized QP is feasible on all; the states 0, 3, 32, 38, 39 (all-pairs OA without a
# speed box, 16-54 active rows, |u_ref| up to 110 m/s) need thousands of iterations for both
# methods and are left out to keep this file fast (see the report); 18 and 21 converge but
# take 3-5 s each.
MATCH_SEEDS = (5, 11, 12, 14, 16, 22, 23, 24, 26, 27, 35, 36, 37)


@pytest.mark.parametrize("method", METHODS)
def test_run_to_a_tight_tolerance_both_methods_match_the_centralized_qp(method):
    sizes = set()
    for seed in MATCH_SEEDS:
        scn, p, extra, uh, u_ref = _state(seed)
        ref = CentralizedFilter(scn).step(p, extra, u_ref)
        if (ref.status != 0).any():  # centralized infeasible: nothing to match
            continue
        sizes.add(scn.n)
        # standstill off: the certified command is the converged optimum (with it on, a robot's
        # share is cut to what it may use alone, which the optimum often exceeds)
        ctl = DistributedController(
            scn, method, iterations=400, tol=1e-9, compare_centralized=True, standstill=False
        )
        its = []
        for k in range(5):  # repeated ticks on the frozen state: the warm start carries on
            out = ctl.tick(k, 0.0, p, extra, uh, u_ref)
            its.append(int(out.extras["iterations"].max()))
            if its[-1] < 400:  # every residual below tol
                break
        gap = np.abs(out.u - out.extras["u_central"]).max()
        assert its[-1] < 400, f"seed {seed} (N={scn.n}): not converged after {its} iterations"
        assert gap < 1e-4, f"seed {seed} (N={scn.n}): gap {gap:.1e} after {its} iterations"
        assert (out.status == 0).all(), f"seed {seed}: status {out.status}"
        again = ctl.tick(len(its), 0.0, p, extra, uh, u_ref)  # the warm start is the solution
        assert int(again.extras["iterations"].max()) <= 3, (
            f"seed {seed}: {again.extras['iterations']}"
        )
        assert np.abs(again.u - again.extras["u_central"]).max() < 1e-4
    assert min(sizes) <= 4 and max(sizes) >= 24


# ----------------------------------------------------------------- certification

# Surveyed on random_team seeds 0..39, K in (1, 3, 10), drop in (0, 0.2), two ticks each.
# Before the settle step (one closing exchange only), 14 states had violated rows, always
# next to a robot that reported UNCERTIFIED (congested teams with many active OA rows, robots
# pinned against the speed box or outside the safe set, where an unconverged proposal asks a
# robot for contradictory moves). With the settle step (the deficit is handed to the partner)
# 5 states still violate lossless (0, 3, 32, 38, 39: both endpoints of an edge short) and 8
# with 20 % loss, never silently (benchmarks/survey_certification.py, states of 240 per
# method: dual 28 / 33, admm 18 / 22). With the option clamp (unsettled proposals split in
# [0, b]) there are none on these seeds (survey: dual 0 / 1, admm 0 / 0). SAFE_SEEDS certify
# without any fallback.
SAFE_SEEDS = (1, 6, 7, 14, 17, 20, 23, 24, 27, 35)
OTHER_SEEDS = (5, 11, 12, 21, 36, 37)


@pytest.mark.parametrize("clamp", (False, True))
@pytest.mark.parametrize("method", METHODS)
def test_certified_commands_satisfy_every_row_at_any_k_and_under_loss(method, clamp):
    for seed in SAFE_SEEDS + OTHER_SEEDS:
        scn, p, extra, uh, u_ref = _state(seed)
        rows = RowBuilder(scn).build(p, extra)
        for K in (1, 3, 10):
            for drop in (0.0, 0.2):
                ctl = DistributedController(
                    scn, method, iterations=K, drop=drop, bus_seed=seed, clamp=clamp
                )
                for k in range(2):
                    out = ctl.tick(k, 0.0, p, extra, uh, u_ref)
                    lhs = rows.lhs(out.u)
                    where = f"seed {seed} K={K} drop={drop} tick {k}"
                    if clamp or seed in SAFE_SEEDS:
                        assert (lhs >= -1e-6).all(), f"{where}: min row {lhs.min():.2e}"
                    if seed in SAFE_SEEDS:
                        assert not set(out.status.tolist()) & FALLBACK, f"{where}: {out.status}"
                    # never a silent violation: a violated row touches a robot that reports it
                    for r in np.flatnonzero(lhs < -1e-6):
                        ends = {int(rows.i[r]), int(rows.j[r])} - {-1}
                        assert any(int(out.status[e]) in FALLBACK for e in ends), (
                            f"{where}: row {RowBuilder(scn).names[rows.index[r]]} violated by "
                            f"{lhs[r]:.2e} with statuses {[int(out.status[e]) for e in ends]}"
                        )
                    if drop == 0.0:
                        assert int(Status.DEGRADED) not in out.status


# one unconverged step per tick leaves a hub's certified QP infeasible on the second tick
# (surveyed on seeds 0..39; ADMM's first tick starts from the half split)
HANDOVER_SEEDS = {"admm": (16, 37), "dual": (16, 18, 22)}


@pytest.mark.parametrize("method", METHODS)
def test_the_settle_step_hands_a_budget_deficit_to_the_partner(method, monkeypatch):
    """A robot whose certified QP is infeasible hands its shortfall over and the partner
    absorbs it: every row holds. Without the settle exchange the same states violate rows."""
    from cbfmix.core.distributed.edge import EdgeSolver

    def run(seed):
        scn, p, extra, uh, u_ref = _state(seed)
        rows = RowBuilder(scn).build(p, extra)
        ctl = DistributedController(scn, method, iterations=1, bus_seed=seed)
        for k in range(2):
            out = ctl.tick(k, 0.0, p, extra, uh, u_ref)
        handed = [s.id for s in ctl.solvers if s._stage1 is not None and s._stage1[1] != 0]
        return rows.lhs(out.u), out.status, handed

    for seed in HANDOVER_SEEDS[method]:
        lhs, status, handed = run(seed)
        assert handed, f"seed {seed}: no robot handed a deficit over"
        assert (lhs >= -1e-6).all(), f"seed {seed}: min row {lhs.min():.2e}"
        assert all(int(status[i]) == Status.UNCERTIFIED for i in handed)
    monkeypatch.setattr(EdgeSolver, "closings", property(lambda self: 1))
    worse = [seed for seed in HANDOVER_SEEDS[method] if (run(seed)[0] < -1e-6).any()]
    assert worse == list(HANDOVER_SEEDS[method]), "without the settle step these states violate"


@pytest.mark.parametrize("method", METHODS)
def test_a_second_settle_round_passes_a_shortfall_on_and_is_never_silent(method):
    """settle_rounds = 2: every robot sends one more message per edge (kind "s2"), a partner
    that could not absorb a shortfall hands its own on, and a violated row still always
    touches a robot that reports it. On the handover states it leaves no row violated."""
    for seed in HANDOVER_SEEDS[method] + OTHER_SEEDS:
        scn, p, extra, uh, u_ref = _state(seed)
        rows = RowBuilder(scn).build(p, extra)
        ctl = DistributedController(scn, method, iterations=1, bus_seed=seed, settle_rounds=2)
        assert all(s.closings == 3 for s in ctl.solvers)
        for k in range(2):
            out = ctl.tick(k, 0.0, p, extra, uh, u_ref)
        for sv in ctl.solvers:  # every partner's second-round message arrived
            assert set(sv._got["s2"]) == set(sv.edges), f"seed {seed} robot {sv.id}"
        lhs = rows.lhs(out.u)
        for r in np.flatnonzero(lhs < -1e-6):
            ends = {int(rows.i[r]), int(rows.j[r])} - {-1}
            assert any(int(out.status[e]) in FALLBACK for e in ends), f"seed {seed}: silent"
        if seed in HANDOVER_SEEDS[method]:
            assert (lhs >= -1e-6).all(), f"seed {seed}: min row {lhs.min():.2e}"
    with pytest.raises(ValueError, match="settle_rounds"):
        (AdmmSolver if method == "admm" else DualSolver)(robot_view(scn, 0), settle_rounds=0)


@pytest.mark.parametrize(
    "method, options, says",
    [(m, o, w) for m in METHODS for o, w in [({"settle_rounds": 0}, "settle_rounds"),
                                             ({"settle_rounds": 1.5}, "settle_rounds"),
                                             ({"clamp": "yes"}, "clamp")]]
    + [("admm", {"rho": -1.0}, "rho")],
)  # fmt: skip
def test_a_bad_method_option_names_the_file_and_the_parameter(method, options, says):
    from cbfmix.scenario import ScenarioError

    d = base_dict(3)
    d["control"]["method"] = method
    d["control"]["options"] = options
    with pytest.raises(ScenarioError) as err:  # refused at load, before anything runs
        parse_scenario(d, source="bad.yaml")
    assert str(err.value).startswith(f"bad.yaml: control.options.{says}: ")


def _pair_scenario():
    """Two robots on one CM + OA edge, both rows close to active, a speed box."""
    d = base_dict(2, communication={"radius": 3.0}, collision={"radius": 0.9}, max_speed=1.0)
    d["robots"]["start"] = [[0.0, 0.0], [2.8, 0.3]]
    d["formation"]["shape"] = [[0.0, 0.0], [5.0, 0.0]]  # the nominal pulls them apart
    return parse_scenario(d)


@pytest.mark.parametrize("method", METHODS)
def test_a_lost_budget_falls_back_to_the_newest_proposal_safely(method):
    scn = _pair_scenario()
    p = np.array(scn.start, dtype=float)
    rows = RowBuilder(scn).build(p, None)
    degraded = 0
    for seed in range(40):
        ctl = DistributedController(scn, method, iterations=3, drop=0.2, bus_seed=seed)
        for k in range(3):
            out = ctl.tick(k, 0.0, p, None, None, None)
            assert (rows.lhs(out.u) >= -1e-6).all()
            assert not set(out.status.tolist()) & FALLBACK, out.status
            degraded += int((out.status == Status.DEGRADED).sum())
    assert degraded > 0  # the closing message was lost at times and the fallback was used
    # the budgets module's conservative rule would have been infeasible here: with both rows
    # of the edge the partner must assume the owner uses its whole box on each of them
    from cbfmix.core.distributed import budgets

    cm, oa = rows.b[0], rows.b[1]
    g_owner = rows.gi[0]
    c_cm = budgets.missing_budget(cm, g_owner, 1.0)
    c_oa = budgets.missing_budget(oa, -g_owner, 1.0)
    assert c_cm + c_oa < 0  # g.u >= -c_cm and -g.u >= -c_oa cannot both hold


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("lost", [None, "ct", "sd-up", "sd-down"])
def test_the_owner_drops_its_hedge_only_when_the_partner_confirms(method, lost):
    """One edge, one message kind lost on purpose: the closing (budgets), the partner's settle
    message (confirmation 'g') or the owner's. The two final budgets of each row add up to at
    most b in every case, to exactly b only when the partner confirmed the budgets sent."""
    scn = _pair_scenario()
    p = np.array(scn.start, dtype=float)
    ctl = DistributedController(scn, method, iterations=3)
    orig = ctl.bus.deliver

    def deliver(msgs):
        def keep(m):
            if lost == "ct":
                return m.kind != "ct"
            if lost == "sd-up":  # partner (1) -> owner (0)
                return not (m.kind == "sd" and m.src == 1)
            if lost == "sd-down":
                return not (m.kind == "sd" and m.src == 0)
            return True

        return orig([m for m in msgs if keep(m)])

    ctl.bus.deliver = deliver
    rows = RowBuilder(scn).build(p, None)
    for k in range(3):
        out = ctl.tick(k, 0.0, p, None, None, None)
        owner, partner = ctl.solvers
        assert owner.view.owns(1) and not partner.view.owns(0)
        total = np.add(owner._cs[1], partner._cs[0])
        b = np.array([r.b for r in owner.edges[1]])
        assert (total <= b + 1e-9).all(), (lost, total - b)
        confirmed = 1 in owner._confirmed
        assert confirmed == (lost not in ("ct", "sd-up"))
        if confirmed and not owner._handed and not partner._handed:
            np.testing.assert_allclose(total, b, rtol=0, atol=1e-9)
        assert (rows.lhs(out.u) >= -1e-6).all()
        assert (out.status == Status.OK).all() == (lost is None)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("K", (1, 3, 10))
def test_k5_huil_closed_loop_with_loss_has_no_violation(method, K):
    scn = load_scenario(K5)
    rec = simulate(scn, method=method, iterations=K, drop=0.2, duration=10.0, progress=False)
    s = rec.summary()
    assert s["violations"] == 0
    assert int(Status.DEGRADED) in rec.status  # losses happened and were handled


def test_admm_k10_warm_started_stays_within_1e_3_of_centralized_on_k5_huil():
    scn = load_scenario(K5)
    rec = simulate(
        scn, method="admm", iterations=10, compare_centralized=True, progress=False,
        standstill=False,  # the solver's tracking (the default's cut: tests/core/test_pipelined)
    )  # fmt: skip
    gap = np.linalg.norm(rec.u - rec.extra_arrays["u_central"], axis=2)
    assert gap.max() < 1e-3, (
        f"max gap {gap.max():.2e} at t = {rec.t[gap.max(axis=1).argmax()]:.2f} s"
    )
    assert rec.summary()["violations"] == 0


def test_admm_k10_certified_stays_within_1e_3_of_centralized_on_sml_k5_huil():
    """The benchmark target on S6 (the filter active on 96 % of robot-ticks, robots pinned
    at vertices of nearly parallel rows): the half-split cold start fixes tick 0, the closing
    split around the final iterates with the stiffness-weighted repair fixes the ticks where
    certification used to move a pinned robot up to 1.9e-3 off."""
    scn = load_scenario(K5.parent / "s6_sml_k5_huil.yaml")
    rec = simulate(
        scn, method="admm", iterations=10, compare_centralized=True, progress=False,
        standstill=False,  # the solver's tracking (the default's cut: tests/core/test_pipelined)
    )  # fmt: skip
    gap = np.abs(rec.u - rec.extra_arrays["u_central"]).max(axis=(1, 2))
    assert gap.max() < 1e-3, f"max gap {gap.max():.2e} at t = {rec.t[gap.argmax()]:.2f} s"
    s = rec.summary()
    assert s["violations"] == 0 and s["fallbacks"] == 0


def test_a_cold_admm_robot_starts_at_its_half_split_command():
    """Oracle: HalfSolver. After the cold start (w, s from the half-split QP's multipliers)
    the first u-step returns the half-split command."""
    from cbfmix.core.distributed.half import HalfSolver

    checked = 0
    for seed in range(12):
        scn, p, extra, uh, u_ref = _state(seed)
        ctl = DistributedController(scn, "admm", iterations=1)
        for obs, solver, view in zip(
            ctl.observations(0, 0.0, p, extra, uh), ctl.solvers, ctl.views, strict=True
        ):
            solver.begin(obs)
            half = HalfSolver(view)
            half.begin(obs)
            ref = half.finish([])
            if ref.status != Status.OK or not solver.edges:
                continue
            np.testing.assert_allclose(solver.u, ref.u, atol=1e-6, err_msg=f"seed {seed}")
            checked += 1
    assert checked > 50


# ----------------------------------------------------------------- protocol hygiene


@pytest.mark.parametrize("method", METHODS)
def test_without_certification_the_raw_iterate_is_applied(method):
    scn, p, extra, uh, u_ref = _state(12)
    ctl = DistributedController(scn, method, iterations=5, certify=False)
    out = ctl.tick(0, 0.0, p, extra, uh, u_ref)
    np.testing.assert_array_equal(out.u, np.array([s.u for s in ctl.solvers]))
    assert (out.status == 0).all()
    assert all(not s._budget for s in ctl.solvers)  # no budgets were computed


@pytest.mark.parametrize("cls", (DualSolver, AdmmSolver))
def test_stale_foreign_and_non_neighbour_messages_change_nothing(cls):
    scn = load_scenario(K5)  # star: robot 2 (index 1) owns its edges to robots 3, 4, 5
    p = np.array(scn.start, dtype=float)
    ctl = DistributedController(scn, "dual" if cls is DualSolver else "admm", iterations=2)
    obs = ctl.observations(0, 0.0, p, None, np.zeros(2))
    genuine = [m for i in (2, 3, 4) for m in cls(robot_view(scn, i)).begin(obs[i]) if m.dst == 1]
    assert {m.src for m in genuine} == {2, 3, 4}

    def run(inbox):
        s = cls(robot_view(scn, 1))
        s.begin(obs[1])
        out = s.round(inbox)
        return sorted((m.dst, repr(m.data)) for m in out)

    base = run(genuine)
    assert len(base) == 3
    bad = {"u": [9.0, 9.0], "S": 1.0, "v": [9.0, 9.0]}
    junk = [
        Message("up", 5, 0, 2, 1, bad),  # another tick (stale or early)
        Message("up", 0, 0, 2, 3, bad),  # addressed to another robot
        Message("up", 0, 0, 0, 1, bad),  # robot 1 is a neighbour but robot 2 does not own that edge
        Message("up", 0, 0, 7, 1, bad),  # not a neighbour at all
        Message("zz", 0, 0, 2, 1, bad),  # unknown kind
    ]
    assert run(junk + genuine) == base
    assert run(genuine + junk) == base
    # a malformed message from a partner counts as no message: that edge is skipped
    mangled = [
        m if m.src != 3 else Message("up", 0, 0, 3, 1, {"u": "x", "S": None, "v": [1.0]})
        for m in genuine
    ]
    out = run(mangled)
    assert [d for d in out if d[0] == 3] == [] and len(out) == 2


@pytest.mark.parametrize("method", METHODS)
def test_messages_are_plain_msgpack_data_of_a_few_floats(method):
    scn = load_scenario(K5)
    ctl = DistributedController(scn, method, iterations=3)
    sent = []
    orig = ctl.bus.deliver

    def deliver(msgs):
        sent.extend(msgs)
        return orig(msgs)

    ctl.bus.deliver = deliver
    p = np.array(scn.start, dtype=float)
    for k in range(3):
        ctl.tick(k, k / 50, p, None, np.zeros(2), None)
    assert sent
    for m in sent:
        wire = msgpack.unpackb(msgpack.packb(m.to_wire()))
        assert wire == m.to_wire()  # plain data only: survives the wire unchanged
        floats = sum(len(v) if isinstance(v, list) else 1 for k, v in m.data.items())
        assert floats <= 8, (m.kind, m.data)
        assert len(msgpack.packb(m.to_wire())) <= 110
