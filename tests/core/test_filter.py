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


def test_kdtree_candidate_pairs_give_the_full_builds_pruned_rows(monkeypatch):
    """Above KDTREE_MIN_ROBOTS robots the all-pairs rows come from a KD-tree's candidate pairs;
    below, from one pass over every pair: the same pruned rows, bitwise, in the same order."""
    import cbfmix.core.rows as rows_mod

    _, p, _ = crowded_team(80, seed=5)
    d = base_dict(80, communication={"radius": 3.0}, collision={"radius": CROWD_R, "pairs": "all"},
                  arena={"x": [-1.0, 12.0], "y": [-1.0, 12.0]}, max_speed=CROWD_VMAX)  # fmt: skip
    d["robots"]["start"] = p.tolist()
    d["formation"] = {"shape": p.tolist(), "edges": [[k, k + 1] for k in range(1, 80)]}
    scn = parse_scenario(d)
    full = RowBuilder(scn)
    monkeypatch.setattr(rows_mod, "KDTREE_MIN_ROBOTS", 10)
    tree = RowBuilder(scn)
    assert tree._use_kdtree and not full._use_kdtree
    a, b = full.build_active(p), tree.build_active(p)
    assert len(a) == len(b) > 0
    for name in ("index", "family", "i", "j", "gi", "gj", "h", "b"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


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


# ----------------------------------------------------------------- crowded, saturated references

CROWD_R, CROWD_VMAX = 0.5, 0.5


def crowded_team(n, seed, r=CROWD_R, vmax=CROWD_VMAX):
    """Crowded all-pairs team as in benchmarks/bench_filter.py's crowded family: dart-throwing
    positions with every pair at least 1.02 r apart in a box of side 1.5 r sqrt(n), references
    uniform in +-1.5 vmax clipped to the speed box (a third of them exactly on a face)."""
    rng = np.random.default_rng(seed)
    side = 1.5 * r * np.sqrt(n)
    p = np.empty((n, 2))
    k = 0
    while k < n:
        c = rng.uniform(0.0, side, 2)
        if k == 0 or ((p[:k] - c) ** 2).sum(axis=1).min() >= (1.02 * r) ** 2:
            p[k] = c
            k += 1
    u_ref = rng.uniform(-1.5 * vmax, 1.5 * vmax, (n, 2)).clip(-vmax, vmax)
    d = base_dict(n, collision={"radius": r, "pairs": "all"}, max_speed=vmax)
    d["robots"]["start"] = p.tolist()
    d["formation"] = {"shape": p.tolist(), "edges": []}
    return parse_scenario(d), p, u_ref


def brute_force_qp(A, b, u_ref, vmax):
    """min |u - u_ref|^2 s.t. A u + b >= 0, |u| <= vmax by enumerating every active set.

    Each row is active or not, each coordinate at its lower face, upper face or free; the
    equality-constrained QP of every combination is solved by least squares and the feasible
    KKT point is the answer (the QP is strictly convex: exactly one). Tiny problems only.
    """
    import itertools

    m, nv = A.shape
    xr = u_ref.ravel()
    best = None
    for rows in itertools.product((False, True), repeat=m):
        S = np.flatnonzero(rows)
        for faces in itertools.product((-1, 0, 1), repeat=nv):
            fz = np.array(faces)
            fixed = fz != 0
            x = np.where(fixed, fz * vmax, xr)
            free = ~fixed
            AF = A[S][:, free]
            rhs = -b[S] - A[S][:, fixed] @ x[fixed] - AF @ xr[free]
            if len(S):
                M = AF @ AF.T / 2.0
                if np.linalg.matrix_rank(M) < len(S):
                    continue
                lam = np.linalg.solve(M, rhs)
                x[free] = xr[free] + AF.T @ lam / 2.0
            else:
                lam = np.zeros(0)
            if (A @ x + b).min(initial=0.0) < -1e-12 or np.abs(x).max() > vmax + 1e-12:
                continue
            if len(lam) and lam.min() < -1e-12:
                continue
            mu = 2.0 * (x - xr) - A[S].T @ lam  # box multipliers: mu_lo - mu_up
            if (mu[fz > 0] > 1e-12).any() or (mu[fz < 0] < -1e-12).any():
                continue
            best = x
            break
        if best is not None:
            break
    return best.reshape(-1, 2)


def kkt_error_bound(A, b, u, u_ref, w, vmax, tol=1e-9):
    """A bound on |u - u*| from u alone (no solver's duals): nonnegative multipliers of the
    rows and box faces within ``tol`` of active, fitted by NNLS, leave a stationarity residual
    g; for a feasible u, |u - u*| <= (|g| + sqrt(|g|^2 + 4 mu lam.eps)) / (2 mu), mu = 2 min w,
    eps the slacks of the rows and faces taken as active."""
    x = u.ravel()
    W = np.repeat(w, 2)
    lhs = A @ x + b
    act = lhs <= tol
    up, lo = x >= vmax - tol, x <= -vmax + tol
    eye = np.eye(len(x))
    M = np.hstack([A[act].T, -eye[:, up], eye[:, lo]])
    eps = np.concatenate([lhs[act], vmax - x[up], x[lo] + vmax])
    grad = 2.0 * W * (x - u_ref.ravel())
    if M.shape[1]:
        lam, res = nnls(M, grad)
    else:
        lam, res = np.zeros(0), float(np.linalg.norm(grad))
    mu = 2.0 * W.min()
    return (res + np.sqrt(res * res + 4.0 * mu * float(lam @ np.maximum(eps, 0.0)))) / (2 * mu)


def test_tiny_crowded_teams_on_the_box_faces_match_a_brute_force_kkt_enumeration():
    """3 robots (3 rows, 6 coordinates): every active set enumerated, references on the faces.
    An interior-point answer was 1e-6 off on such states; the filter must be within 1e-9."""
    worst = 0.0
    saturated = 0
    for seed in range(12):
        scn, p, u_ref = crowded_team(3, seed)
        saturated += int((np.abs(u_ref) == CROWD_VMAX).sum())
        f = CentralizedFilter(scn)
        rows = f.builder.build(p, None)
        res = f.step(p, None, u_ref)
        assert (res.status == Status.OK).all()
        u_bf = brute_force_qp(rows.dense_A(3), rows.b, u_ref, CROWD_VMAX)
        worst = max(worst, float(np.abs(res.u - u_bf).max()))
    assert saturated > 0
    assert worst <= 1e-9, worst


def _daqp_all_rows(rows, n, u_ref, vmax):
    import daqp

    big = np.full(len(rows), 1e30)
    bu = np.concatenate([np.full(2 * n, vmax), big])
    bl = np.concatenate([np.full(2 * n, -vmax), -rows.b])
    x, _, flag, _ = daqp.solve(
        np.eye(2 * n) * 2.0, -2.0 * u_ref.ravel(), np.ascontiguousarray(rows.dense_A(n)), bu, bl,
        primal_tol=1e-12,
    )  # fmt: skip
    return np.asarray(x).reshape(n, 2), flag


@pytest.mark.parametrize("sparse", [None, True, False])  # daqp components; PIQP sparse, dense
@pytest.mark.parametrize("n", [30, 60])
def test_crowded_teams_on_the_box_faces_are_exact_to_1e_8(n, sparse):
    """Working set, components and (for PIQP) the active-set polish, against daqp on every row
    of the full QP and a solver-independent KKT bound."""
    for seed in range(3):
        scn, p, u_ref = crowded_team(n, 100 + seed)
        assert (np.abs(u_ref) == CROWD_VMAX).any()
        f = CentralizedFilter(scn, sparse=sparse)
        res = f.step(p, None, u_ref)
        assert (res.status == Status.OK).all() and not res.relaxed
        rows = f.builder.build(p, None)
        A = rows.dense_A(n)
        x, flag = _daqp_all_rows(rows, n, u_ref, CROWD_VMAX)
        assert flag == 1
        assert np.abs(res.u - x).max() <= 1e-8
        assert rows.lhs(res.u).min() >= -1e-12
        assert np.abs(res.u).max() <= CROWD_VMAX
        # The bound is loose at rounding level: slacks of 1e-16 on the active rows alone allow
        # sqrt(1e-16) = 1e-8 in it; an answer 1e-6 off (as before the polish) fails it.
        assert kkt_error_bound(A, rows.b, res.u, u_ref, scn.weights(), CROWD_VMAX) <= 5e-8


@given(n=st.integers(2, 45), seed=st.integers(0, 2**31 - 1), sparse=st.sampled_from([None, True]))
@settings(max_examples=40, deadline=None)
def test_any_crowded_team_on_the_box_faces_is_exact_to_1e_8(n, seed, sparse):
    """Property: whatever the crowd (small-team path, components, PIQP + polish), the command
    is the exact QP solution to 1e-8 and lies in the box."""
    scn, p, u_ref = crowded_team(n, seed)
    f = CentralizedFilter(scn, sparse=sparse)
    res = f.step(p, None, u_ref)
    rows = f.builder.build(p, None)
    x, flag = _daqp_all_rows(rows, n, u_ref, CROWD_VMAX)
    assert flag == 1 and (res.status == Status.OK).all()
    assert np.abs(res.u - x).max() <= 1e-8
    assert np.abs(res.u).max() <= CROWD_VMAX and rows.lhs(res.u).min() >= -1e-12


def test_rounds_that_drop_slack_rows_stay_exact_with_piqp_components(monkeypatch):
    """The working-set rounds drop the rows slack at a round's solution and re-solve only the
    components that gained rows. With every component of more than 3 robots on PIQP (whose
    answers are then polished to rounding level), a component left clean in the last round
    must be polished all the same, and a robot whose rows were all dropped must go back to
    clip(u_ref): either slip leaves an interior-point answer, 1e-10 to 1e-6 off."""
    import cbfmix.core.centralized as cen

    monkeypatch.setattr(cen, "DAQP_MAX_ROBOTS", 3)
    monkeypatch.setattr(cen, "BATCH_ROBOTS", 3)
    monkeypatch.setattr(cen, "COMPONENT_MIN_ROBOTS", 3)
    monkeypatch.setattr(cen, "LEAN_ROBOTS", 3)  # lean rounds: they drop rows
    n = 60
    for seed in range(8):
        scn, p, u_ref = crowded_team(n, 300 + seed)
        f = CentralizedFilter(scn)
        res = f.step(p, None, u_ref)
        assert (res.status == Status.OK).all() and not res.relaxed
        assert res.info["rounds"] >= 2
        rows = f.builder.build(p, None)
        x, flag = _daqp_all_rows(rows, n, u_ref, CROWD_VMAX)
        assert flag == 1
        assert np.abs(res.u - x).max() <= 1e-11, seed
        assert rows.lhs(res.u).min() >= -1e-12


def grid_team(side: int, spacing: float = 1.0):
    """A side x side 4-neighbour grid, CM 1.5 / OA 0.5 on its edges, an arena, max_speed 1 (as
    benchmarks/bench_filter.py's grid cases)."""
    k = np.arange(side * side)
    pts = np.stack([k % side, k // side], axis=1) * spacing
    edges = [[a + 1, a + 2] for a in k if (a + 1) % side] + [
        [a + 1, a + side + 1] for a in k[:-side]
    ]
    box = {"x": [-1.0, side * spacing], "y": [-1.0, side * spacing]}
    d = base_dict(side * side, communication={"radius": 1.5}, collision={"radius": 0.5},
                  arena=box, max_speed=1.0)  # fmt: skip
    d["robots"]["start"] = pts.tolist()
    d["formation"] = {"shape": pts.tolist(), "edges": edges}
    return parse_scenario(d), pts.astype(float)


@pytest.mark.parametrize(
    ("daqp_max", "lean_robots"), [(120, 70), (120, 200), (6, 70), (2, 70), (6, 6)]
)
def test_grid_rounds_that_cut_their_rows_stay_exact(monkeypatch, daqp_max, lean_robots):
    """The first working set and every lean round are tested before solving: a component above
    LEAN_ROBOTS makes the rounds lean, one too big for daqp cuts the rows just added (or the
    first working set with the last tick's binding rows, here from another state) to each
    robot's worst violated row, then lets PIQP take what is still too big. With these limits
    every branch runs (full rounds on daqp, lean rounds, cuts, PIQP in either); the answers
    must stay the exact QP solution."""
    import cbfmix.core.centralized as cen

    monkeypatch.setattr(cen, "DAQP_MAX_ROBOTS", daqp_max)
    monkeypatch.setattr(cen, "LEAN_ROBOTS", lean_robots)
    monkeypatch.setattr(cen, "BATCH_ROBOTS", min(16, daqp_max))
    monkeypatch.setattr(cen, "COMPONENT_MIN_ROBOTS", min(16, daqp_max))
    scn, shape = grid_team(10)
    n = scn.n
    f = CentralizedFilter(scn)
    rng = np.random.default_rng(daqp_max)
    for _ in range(4):  # independent states: the carried-over rows are a poor guess
        p = shape + rng.normal(0.0, 0.1, shape.shape)
        u_ref = rng.normal(0.0, 0.6, shape.shape)
        res = f.step(p, None, u_ref)
        assert (res.status == Status.OK).all() and not res.relaxed
        rows = f.builder.build(p, None)
        x, flag = _daqp_all_rows(rows, n, u_ref, 1.0)
        assert flag == 1
        assert np.abs(res.u - x).max() <= 1e-8
        assert rows.lhs(res.u).min() >= -1e-12 and np.abs(res.u).max() <= 1.0


def test_warm_starts_across_ticks_change_no_answer_in_a_crowd():
    """The working set and daqp's multipliers carried from tick to tick are only guesses: a
    filter kept alive over correlated ticks answers exactly as a fresh one at every tick."""
    scn, p, u_ref = crowded_team(40, seed=9)
    rng = np.random.default_rng(1)
    f = CentralizedFilter(scn)
    for _ in range(8):
        kept, fresh = f.step(p, None, u_ref), CentralizedFilter(scn).step(p, None, u_ref)
        np.testing.assert_allclose(kept.u, fresh.u, atol=1e-12)
        assert (kept.status == Status.OK).all()
        p = p + 0.02 * kept.u
        u_ref = (u_ref + rng.normal(0.0, 0.05, u_ref.shape)).clip(-CROWD_VMAX, CROWD_VMAX)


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


class _BrokenDaqp:
    """Stands in for daqp when it stops at its iteration limit (exit flag -4)."""

    @staticmethod
    def solve(H, f, A, bu, bl=None, **kw):
        return np.full(len(f), np.nan), 0.0, -4, {"iterations": 10000, "lam": np.zeros(len(bu))}


def test_solver_failure_never_applies_the_nominal(monkeypatch):
    import cbfmix.core.centralized as cen

    class FakePiqp:
        DenseSolver = _BrokenSolver
        SparseSolver = _BrokenSolver
        PIQP_SOLVED = __import__("piqp").PIQP_SOLVED

    monkeypatch.setattr(cen, "piqp", FakePiqp)
    monkeypatch.setattr(cen, "daqp", _BrokenDaqp)
    scn = family_scenario("oa")
    p = np.array(scn.start, float)
    u_bad = np.array(FAMILY_CASES["oa"][3], float)
    res = CentralizedFilter(scn).step(p, None, u_bad)
    np.testing.assert_array_equal(res.u, 0.0)
    assert (res.status == Status.STOPPED).all()


@pytest.mark.parametrize("n", [3, 30])  # the small-team path and the component path
def test_daqp_failure_falls_back_to_piqp_on_the_same_qp(monkeypatch, n):
    """daqp stopping without an answer (not infeasibility) hands the QP to PIQP: same optimum."""
    import cbfmix.core.centralized as cen

    scn, p, u_ref = crowded_team(n, seed=5)
    want = CentralizedFilter(scn).step(p, None, u_ref)
    monkeypatch.setattr(cen, "daqp", _BrokenDaqp)
    got = CentralizedFilter(scn).step(p, None, u_ref)
    assert (got.status == Status.OK).all() and not got.relaxed
    np.testing.assert_allclose(got.u, want.u, atol=1e-8)


@given(n=st.integers(1, 60), seed=st.integers(0, 2**31 - 1), density=st.floats(0.0, 3.0))
@settings(max_examples=60, deadline=None)
def test_component_labels_match_scipy(n, seed, density):
    """The filter's vectorized connected components: the same partition as scipy's, numbered by
    each component's smallest node."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from cbfmix.core.centralized import _components

    rng = np.random.default_rng(seed)
    m = int(density * n)
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    count, lab = _components(n, a, b)
    ref_count, ref = connected_components(
        sp.coo_matrix((np.ones(m), (a, b)), shape=(n, n)), directed=False
    )
    assert count == ref_count
    assert (lab.take(a) == lab.take(b)).all()
    # the same partition: labels map one to one
    pairs = set(zip(lab.tolist(), ref.tolist(), strict=True))
    assert len(pairs) == count
    first = np.array([np.flatnonzero(lab == q)[0] for q in range(count)])
    assert (np.diff(first) > 0).all()
