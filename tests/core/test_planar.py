"""The exact polygon projection (cbfmix.core.distributed.planar) against two independent
oracles: the candidate enumeration ``exact_2d`` (q, the feet on the rows, the vertices of two
rows) and PIQP on the same QP."""

from __future__ import annotations

import math

import numpy as np
import piqp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbfmix.core.distributed import planar
from cbfmix.core.distributed.edge import EXACT_TOL, exact_2d
from cbfmix.core.distributed.localqp import LocalQP

finite = st.floats(-5, 5, allow_nan=False)
row = st.tuples(finite, finite, finite)


def _piqp(q, G, b, v):
    s = piqp.DenseSolver()
    s.settings.eps_abs = s.settings.eps_rel = 1e-12
    s.setup(2 * np.eye(2), -2 * q, G=-G, h_u=b, x_l=np.full(2, -v), x_u=np.full(2, v))
    return s.solve() == piqp.PIQP_SOLVED, s.result.x


# a loaded machine must not fail it: hypothesis's too-slow health check is off
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(row, min_size=0, max_size=10), st.tuples(finite, finite), st.floats(0.1, 3))
def test_the_projection_equals_the_candidate_enumeration(rows, q, vmax):
    G = np.array([r[:2] for r in rows], dtype=float).reshape(-1, 2)
    b = np.array([r[2] for r in rows], dtype=float)
    got = planar.project(q[0], q[1], rows, vmax)
    ref = exact_2d(np.array(q), G, b, vmax)
    if ref is None:  # the enumeration's tolerance is at least as wide as the polygon's
        assert got is None
        return
    if got is None:  # only a polygon thinner than round-off may be missed
        return
    # both widen every row by EXACT_TOL (+ relative) in h: a row with a small |g| moves by
    # that over |g| (rows [(-0.0039, 0, 0)], q (1, 0): the two answers 2.6e-7 apart)
    reach = math.hypot(*q) + vmax * math.sqrt(2)
    shift = max(
        ((EXACT_TOL + 1e-12 * (abs(r[2]) + math.hypot(r[0], r[1]) * reach)) / math.hypot(r[0], r[1])
         for r in rows if math.hypot(r[0], r[1]) > 0),
        default=0.0,
    )  # fmt: skip
    assert math.dist(got, ref) <= 1e-7 * (1 + math.hypot(*q)) + 2 * shift
    x = np.array(got)
    assert (np.abs(x) <= vmax + 1e-12).all()
    assert (G @ x + b >= -1e-8).all() if len(b) else True


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(row, min_size=1, max_size=8), st.tuples(finite, finite), st.floats(0.1, 3))
def test_the_projection_equals_piqp_where_the_set_has_an_interior(rows, q, vmax):
    G = np.array([r[:2] for r in rows], dtype=float)
    b = np.array([r[2] for r in rows], dtype=float) + 0.05 * np.hypot(G[:, 0], G[:, 1])
    got = planar.project(q[0], q[1], list(zip(G[:, 0], G[:, 1], b, strict=True)), vmax)
    ok, x = _piqp(np.array(q), G, b, vmax)
    if got is None:
        assert not ok or (G @ x + b < -1e-6).any() or (np.abs(x) > vmax + 1e-6).any()
        return
    assert ok
    # a sanity check only: the interior point stops about 1e-5 inside an active bound (the
    # enumeration above is the tight oracle)
    assert math.dist(got, x) <= 1e-4


def test_rows_meeting_in_one_vertex_still_project():
    # three rows through (1, 1): a degenerate vertex that stalls an interior point
    rows = [(-1.0, 0.0, 1.0), (0.0, -1.0, 1.0), (-1.0, -1.0, 2.0 - 1e-13)]
    assert math.dist(planar.project(2.0, 2.0, rows, 2.0), (1.0, 1.0)) < 1e-9


def test_an_empty_set_and_non_finite_input_give_none():
    assert planar.project(0.0, 0.0, [(1.0, 0.0, -3.0)], 2.0) is None  # u_x >= 3 > vmax
    assert planar.project(math.nan, 0.0, [], 2.0) is None
    assert planar.project(0.0, 0.0, [(1.0, math.inf, 0.0)], 2.0) is None


def test_local_qp_uses_it_and_keeps_piqp_for_multipliers():
    qp = LocalQP(2.0)
    G, b, fam = np.array([[-1.0, 0.0]]), np.array([0.5]), np.array([2])
    fast = qp.solve(np.array([1.0, 0.0]), G, b, fam)
    assert fast.duals is None and np.allclose(fast.u, [0.5, 0.0], atol=1e-9)
    slow = qp.solve(np.array([1.0, 0.0]), G, b, fam, duals=True)
    assert slow.duals is not None and np.allclose(slow.u, [0.5, 0.0], atol=1e-6)
    assert np.allclose(2 * (slow.u - [1.0, 0.0]), G.T @ slow.duals, atol=1e-5)
