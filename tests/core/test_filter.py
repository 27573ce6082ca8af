"""The centralized filter: contract per family, closed-form and exact-QP oracles, KKT, fallbacks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from cbfmix.core import barriers as bar
from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.rows import RowBuilder
from cbfmix.core.status import Status
from cbfmix.scenario import parse_scenario
from tests.helpers import base_dict, exact_qp, random_team

# ----------------------------------------------------------------- contract, one family at a time

# (safety section, start positions, extra agents, a command that violates, description)
FAMILY_CASES = {
    "cm": ({"communication": {"radius": 3.0}}, [[0, 0], [2, 0]], None, [[-2, 0], [2, 0]]),
    "oa": ({"collision": {"radius": 1.0}}, [[0, 0], [1.5, 0]], None, [[2, 0], [-2, 0]]),
    "arena": (
        {"arena": {"x": [-1, 1], "y": [-1, 1]}},
        [[0.9, 0], [0, 0.9]],
        None,
        [[3, 0], [0, 3]],
    ),
    "wedge": (
        {"wedge": {"slope": 0.5, "offset": 1.0}},
        [[0, 0.9], [0, -0.9]],
        None,
        [[0, 3], [0, -3]],
    ),
    "obstacle": (
        {"obstacles": [{"center": [1.0, 1.0], "radius": 0.5}]},
        [[0.2, 1.0], [1.0, 0.2]],
        None,
        [[3, 0], [0, 3]],
    ),
    "extra": ({}, [[0.0, 0.0], [3.0, 3.0]], [[1.2, 0.0]], [[2, 0], [0, 0]]),
}


def family_scenario(name):
    safety, start, extras, _ = FAMILY_CASES[name]
    d = base_dict(2, **safety)
    d["robots"]["start"] = start
    d["formation"]["shape"] = start
    if extras:
        d["extra_agents"] = [{"start": e, "radius": 0.8, "max_speed": [0.5, 0.5]} for e in extras]
    return parse_scenario(d)


@pytest.mark.parametrize("family", list(FAMILY_CASES))
def test_family_contract_safe_command_passes_unchanged(family):
    scn = family_scenario(family)
    f = CentralizedFilter(scn)
    p = np.array(scn.start, dtype=float)
    extra = np.array([e.start for e in scn.extras]) if scn.extras else None
    rows = f.builder.build(p, extra)
    assert (rows.family == bar.FAMILY_NAMES.index(family)).all()
    assert (rows.h > 0).all(), "the contract state is inside the safe set"
    u_safe = np.zeros((2, 2)) if family != "extra" else np.array([[-1.0, 0.0], [0.0, 0.0]])
    assert (rows.lhs(u_safe) >= 0).all()
    res = f.step(p, extra, u_safe)
    np.testing.assert_allclose(res.u, u_safe, atol=1e-7)
    assert (res.status == Status.OK).all()


@pytest.mark.parametrize("family", list(FAMILY_CASES))
def test_family_contract_violating_command_is_corrected(family):
    scn = family_scenario(family)
    f = CentralizedFilter(scn)
    p = np.array(scn.start, dtype=float)
    extra = np.array([e.start for e in scn.extras]) if scn.extras else None
    u_bad = np.array(FAMILY_CASES[family][3], dtype=float)
    rows = f.builder.build(p, extra)
    assert (rows.lhs(u_bad) < -1e-3).any(), "the test command must violate a row"
    res = f.step(p, extra, u_bad)
    assert (rows.lhs(res.u) >= -1e-7).all()
    assert np.abs(res.u - u_bad).max() > 1e-3
    assert (res.status == Status.OK).all()


def test_row_names_follow_the_record_contract():
    d = base_dict(
        3,
        communication={"radius": 5.0},
        collision={"radius": 0.5, "pairs": "all"},
        arena={"x": [-9, 9], "y": [-9, 9]},
        wedge={"slope": 0.1, "offset": 8},
        obstacles=[{"center": [1, 1], "radius": 0.3}],
    )
    d["extra_agents"] = [{"start": [5, 5], "radius": 0.5, "max_speed": [0.1, 0.1]}]
    b = RowBuilder(parse_scenario(d))
    names = b.names
    assert names[:2] == ["cm:1-2", "cm:2-3"]
    assert names[2:5] == ["oa:1-2", "oa:1-3", "oa:2-3"]
    assert names[5:9] == ["arena:1:x_max", "arena:1:x_min", "arena:1:y_max", "arena:1:y_min"]
    assert "wedge:3:lower" in names and "obstacle:1:2" in names and names[-1] == "extra:1:3"
    assert (
        len(names)
        == b.m
        == len(b.build(np.array(d["robots"]["start"], float), np.array([[5.0, 5.0]])))
    )


def test_extra_row_uses_the_robust_term_and_margin_shifts_every_row():
    d = base_dict(1)
    d["formation"]["edges"] = []
    d["extra_agents"] = [{"start": [2.0, 1.0], "radius": 0.5, "max_speed": [0.8, 0.4]}]
    d["safety"]["margin"] = 0.1
    d["safety"]["alpha"] = 2.0
    b = RowBuilder(parse_scenario(d))
    rows = b.build(np.array([[0.0, 0.0]]), np.array([[2.0, 1.0]]))
    h = 4 + 1 - 0.25
    assert rows.h[0] == pytest.approx(h)
    assert rows.b[0] == pytest.approx(2.0 * (h - 0.1) - 2 * (2 * 0.8 + 1 * 0.4))


# ----------------------------------------------------------------- oracles


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=60, deadline=None)
def test_single_row_matches_the_closed_form(seed):
    """One obstacle row, no box: u* = u_ref + max(0, -(a.u_ref + b)/|a|^2) a (thesis eq. 2.10)."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-2, 2, 2)
    p = c + rng.uniform(0.6, 3.0) * np.array([np.cos(t := rng.uniform(0, 6.3)), np.sin(t)])
    d = base_dict(1, obstacles=[{"center": c.tolist(), "radius": 0.5}])
    d["robots"]["start"] = [p.tolist()]
    d["formation"] = {"shape": [[0, 0]], "edges": []}
    d["safety"]["alpha"] = float(rng.uniform(0.1, 5))
    scn = parse_scenario(d)
    f = CentralizedFilter(scn)
    u_ref = rng.normal(0, 3, size=(1, 2))
    rows = f.builder.build(p[None], None)
    a, b = rows.gi[0], rows.b[0]
    expect = u_ref[0] + max(0.0, -(a @ u_ref[0] + b) / (a @ a)) * a
    res = f.step(p[None], None, u_ref)
    np.testing.assert_allclose(res.u[0], expect, atol=1e-6)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=80, deadline=None)
def test_random_teams_match_the_exact_qp_and_satisfy_kkt(seed):
    scn, p, u_ref, extra = random_team(seed)
    f = CentralizedFilter(scn)
    res = f.step(p, extra, u_ref)
    rows = f.builder.build(p, extra)  # every row, not only the ones sent to the solver
    A = rows.dense_A(scn.n)
    w = scn.weights()
    u_star, feasible = exact_qp(A, rows.b, u_ref, w, scn.safety.max_speed)
    if not feasible:
        assert res.relaxed and (res.status != Status.OK).any()
        return
    assert (res.status == Status.OK).all()
    np.testing.assert_allclose(res.u, u_star, atol=1e-6)
    # every row holds, and the box
    assert (rows.lhs(res.u) >= -1e-6).all()
    if scn.safety.max_speed is not None:
        assert np.abs(res.u).max() <= scn.safety.max_speed + 1e-9
    # KKT certificate independent of any solver's duals: the cost gradient is a nonnegative
    # combination of the active rows (and active box faces).
    u = res.u.ravel()
    grad = 2 * np.repeat(w, 2) * (u - u_ref.ravel())
    act = np.flatnonzero(np.abs(rows.lhs(res.u)) < 1e-6)
    cols = [A[r] for r in act]
    if scn.safety.max_speed is not None:
        vm = scn.safety.max_speed
        for k in range(u.size):
            if abs(u[k] - vm) < 1e-7:
                e = np.zeros(u.size)
                e[k] = -1.0
                cols.append(e)
            if abs(u[k] + vm) < 1e-7:
                e = np.zeros(u.size)
                e[k] = 1.0
                cols.append(e)
    if not cols:
        np.testing.assert_allclose(grad, 0, atol=1e-5)
        return
    M = np.array(cols).T
    lam, resid = nnls(M, grad)
    assert resid < 1e-4 * max(1.0, np.linalg.norm(grad))


def test_sparse_and_dense_back_ends_agree():
    for seed in range(15):
        scn, p, u_ref, extra = random_team(seed, 4, 10)
        a = CentralizedFilter(scn, sparse=False).step(p, extra, u_ref)
        b = CentralizedFilter(scn, sparse=True).step(p, extra, u_ref)
        if a.relaxed or b.relaxed:
            assert a.relaxed == b.relaxed
            continue
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)


def test_pruning_is_exact():
    for seed in range(30):
        scn, p, u_ref, extra = random_team(seed, 3, 10)
        if scn.safety.max_speed is None:
            continue
        a = CentralizedFilter(scn, prune=True).step(p, extra, u_ref)
        b = CentralizedFilter(scn, prune=False).step(p, extra, u_ref)
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        np.testing.assert_array_equal(a.status, b.status)


def test_solver_kept_alive_gives_the_same_answers_as_fresh_ones():
    scn, p, _, extra = random_team(7, 5, 5)
    rng = np.random.default_rng(0)
    f = CentralizedFilter(scn)
    for _ in range(20):
        u_ref = rng.normal(0, 2, size=(scn.n, 2))
        q = p + rng.normal(0, 0.05, size=p.shape)
        np.testing.assert_allclose(
            f.step(q, extra, u_ref).u, CentralizedFilter(scn).step(q, extra, u_ref).u, atol=1e-7
        )


def test_human_priority_makes_the_others_yield():
    # two robots about to collide head-on; the human robot (2) has priority 100
    d = base_dict(2, collision={"radius": 1.0})
    d["robots"]["start"] = [[0, 0], [1.2, 0]]
    d["formation"]["shape"] = [[0, 0], [1.2, 0]]
    d["human"] = {"robot": 2, "priority": 100.0}
    scn = parse_scenario(d)
    res = CentralizedFilter(scn).step(
        np.array(scn.start), None, np.array([[0.0, 0.0], [-1.0, 0.0]])
    )
    assert abs(res.u[1, 0] + 1.0) < 0.05, "the human's command nearly passes"
    assert res.u[0, 0] < -0.5, "the other robot gets out of the way"


# ----------------------------------------------------------------- fallbacks


def test_infeasible_qp_is_relaxed_and_reported_cm_gives_way_first():
    # robots 4 m apart with CM radius 1: h = 1 - 16 < 0, the box (0.1 m/s) cannot close the gap
    # at the rate the CBF demands; arena and OA rows must still hold.
    d = base_dict(2, communication={"radius": 1.0}, collision={"radius": 0.3},
                  arena={"x": [-5, 5], "y": [-5, 5]}, max_speed=0.1)  # fmt: skip
    d["robots"]["start"] = [[0, 0], [4, 0]]
    scn = parse_scenario(d)
    f = CentralizedFilter(scn)
    p = np.array(scn.start, float)
    res = f.step(p, None, np.zeros((2, 2)))
    assert res.relaxed
    assert (res.status == Status.RELAXED).all()
    rows = f.builder.build(p, None)
    lhs = rows.lhs(res.u)
    cm = rows.family == bar.CM
    assert (lhs[~cm] >= -1e-6).all(), "only the communication row gives way"
    # and it does the best it can: both robots close the gap at full speed
    np.testing.assert_allclose(res.u, [[0.1, 0.0], [-0.1, 0.0]], atol=1e-5)


def test_extra_agent_wins_over_the_arena_wall():
    # robot pinned against the x_max wall, a human closing in from -x faster than the robot may
    # move: the relaxed QP lets the wall row give way, never the extra-agent row.
    d = base_dict(1, arena={"x": [-5, 1], "y": [-5, 5]}, max_speed=2.0)
    d["robots"]["start"] = [[1.0, 0.0]]
    d["formation"] = {"shape": [[0, 0]], "edges": []}
    d["extra_agents"] = [{"start": [0.2, 0.0], "radius": 0.8, "max_speed": [1.0, 1.0]}]
    scn = parse_scenario(d)
    f = CentralizedFilter(scn)
    p, e = np.array([[1.0, 0.0]]), np.array([[0.2, 0.0]])
    res = f.step(p, e, np.zeros((1, 2)))
    assert res.relaxed and res.status[0] == Status.RELAXED
    rows = f.builder.build(p, e)
    lhs = rows.lhs(res.u)
    assert lhs[rows.family == bar.EXTRA].min() >= -1e-6
    assert lhs[rows.family == bar.ARENA].min() < 0


def test_non_finite_input_stops_every_robot():
    scn, p, u_ref, extra = random_team(3, 3, 3)
    p = p.copy()
    p[1, 0] = np.nan
    res = CentralizedFilter(scn).step(p, extra, u_ref)
    np.testing.assert_array_equal(res.u, 0.0)
    assert (res.status == Status.STOPPED).all()


class _BrokenSolver:
    """Stands in for PIQP solvers that never converge."""

    def __init__(self):
        import types

        self.settings = types.SimpleNamespace()
        self.result = types.SimpleNamespace(
            x=np.full(4, np.nan), info=types.SimpleNamespace(iter=250)
        )

    def setup(self, *a, **k):
        n = a[1].shape[0] if len(a) > 1 else k["c"].shape[0]
        self.result.x = np.full(n, np.nan)

    def update(self, *a, **k):
        pass

    def solve(self):
        import piqp

        return piqp.PIQP_MAX_ITER_REACHED


def test_solver_failure_never_applies_the_nominal(monkeypatch):
    import cbfmix.core.centralized as cen

    class FakePiqp:
        DenseSolver = _BrokenSolver
        SparseSolver = _BrokenSolver
        PIQP_SOLVED = __import__("piqp").PIQP_SOLVED

    monkeypatch.setattr(cen, "piqp", FakePiqp)
    scn = family_scenario("oa")
    p = np.array(scn.start, float)
    u_bad = np.array(FAMILY_CASES["oa"][3], float)
    res = CentralizedFilter(scn).step(p, None, u_bad)
    np.testing.assert_array_equal(res.u, 0.0)
    assert (res.status == Status.STOPPED).all()
