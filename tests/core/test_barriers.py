"""Barrier values and gradients: finite differences, closed forms, and the robust extra term."""

import numpy as np
import pytest

from cbfmix.core import barriers as bar

RNG = np.random.default_rng(12345)
EPS = 1e-6


def fd_grad(f, x):
    g = np.zeros_like(x)
    for k in range(x.size):
        d = np.zeros_like(x)
        d.flat[k] = EPS
        g.flat[k] = (f(x + d) - f(x - d)) / (2 * EPS)
    return g


@pytest.mark.parametrize("fn", [bar.communication, bar.collision], ids=["cm", "oa"])
def test_pair_barrier_gradients_match_finite_differences(fn):
    for _ in range(20):
        pi, pj = RNG.normal(size=2), RNG.normal(size=2)
        r = RNG.uniform(0.1, 3)
        h, gi, gj = fn(pi, pj, r)
        np.testing.assert_allclose(
            gi, fd_grad(lambda x, pj=pj, r=r: fn(x, pj, r)[0], pi), atol=1e-6
        )
        np.testing.assert_allclose(
            gj, fd_grad(lambda x, pi=pi, r=r: fn(pi, x, r)[0], pj), atol=1e-6
        )


def test_pair_barrier_values_closed_form():
    h, _, _ = bar.communication(np.array([0.0, 0.0]), np.array([3.0, 4.0]), 6.0)
    assert h == pytest.approx(36 - 25)
    h, _, _ = bar.collision(np.array([0.0, 0.0]), np.array([3.0, 4.0]), 1.0)
    assert h == pytest.approx(25 - 1)


def test_arena_values_and_gradients():
    p = RNG.uniform(-1, 1, size=(5, 2))
    h, g = bar.arena(p, -2.0, 3.0, -4.0, 5.0)
    np.testing.assert_allclose(h[:, 0], 3.0 - p[:, 0])
    np.testing.assert_allclose(h[:, 1], p[:, 0] + 2.0)
    np.testing.assert_allclose(h[:, 2], 5.0 - p[:, 1])
    np.testing.assert_allclose(h[:, 3], p[:, 1] + 4.0)
    for w in range(4):
        np.testing.assert_allclose(
            g[w],
            fd_grad(lambda x, w=w: bar.arena(x[None], -2.0, 3.0, -4.0, 5.0)[0][0, w], p[0]),
            atol=1e-6,
        )


def test_wedge_values_and_gradients():
    k, c = 0.625, 1.25
    p = RNG.uniform(-1, 1, size=(4, 2))
    h, g = bar.wedge(p, k, c)
    np.testing.assert_allclose(h[:, 0], c - k * p[:, 0] - p[:, 1])
    np.testing.assert_allclose(h[:, 1], p[:, 1] - k * p[:, 0] + c)
    for s in range(2):
        np.testing.assert_allclose(
            g[s], fd_grad(lambda x, s=s: bar.wedge(x[None], k, c)[0][0, s], p[0]), atol=1e-6
        )
    # the apex (c/k, 0) is on both lines
    h_apex, _ = bar.wedge(np.array([[c / k, 0.0]]), k, c)
    np.testing.assert_allclose(h_apex, 0.0, atol=1e-12)


def test_disk_gradient():
    c = np.array([0.3, -0.2])
    p = RNG.normal(size=(6, 2))
    h, g = bar.disk(p, c, 0.5)
    for i in range(6):
        np.testing.assert_allclose(
            g[i], fd_grad(lambda x: bar.disk(x[None], c, 0.5)[0][0], p[i]), atol=1e-6
        )


def test_extra_robust_term_is_the_worst_case_over_the_speed_box():
    # worst case of -dh/dp_e . v_e = 2 d . v_e over |v_x| <= vx, |v_y| <= vy is at a box corner
    vmax = np.array([0.8, 0.5])
    corners = np.array([[sx * vmax[0], sy * vmax[1]] for sx in (-1, 1) for sy in (-1, 1)])
    for _ in range(50):
        p, pe = RNG.normal(size=(1, 2)), RNG.normal(size=2)
        term = bar.extra_robust_term(p, pe, vmax)[0]
        d = p[0] - pe
        worst = max(2 * d @ v for v in corners)
        assert term == pytest.approx(worst)
        # every admissible velocity is covered
        for v in RNG.uniform(-1, 1, size=(20, 2)) * vmax:
            assert 2 * d @ v <= term + 1e-12


def test_signed_thesis_term_is_weaker_than_robust_when_robot_is_lower_left():
    # the thesis's signed form 2 (dx vx + dy vy) underestimates the threat from the lower left
    p, pe, vmax = np.array([[-1.0, -1.0]]), np.array([0.0, 0.0]), np.array([0.8, 0.8])
    d = p[0] - pe
    signed = 2 * (d @ vmax)
    robust = bar.extra_robust_term(p, pe, vmax)[0]
    assert signed < 0 < robust


def test_the_one_pair_form_is_the_vectorised_one():
    """barriers.pair (the agents' rows, in floats) against communication / collision."""
    rng = np.random.default_rng(7)
    for _ in range(500):
        pi, pj = rng.normal(0, 3, size=2), rng.normal(0, 3, size=2)
        r = float(rng.uniform(0.1, 4))
        for fam, fn in ((bar.CM, bar.communication), (bar.OA, bar.collision)):
            h, gi, gj = fn(pi, pj, r)
            dx, dy = pi - pj
            ph, gx, gy = bar.pair(fam, float(dx), float(dy), r)
            assert ph == pytest.approx(float(h), rel=1e-15, abs=1e-15)
            assert (gx, gy) == (float(gi[0]), float(gi[1]))
            assert (-gx, -gy) == (float(gj[0]), float(gj[1]))
