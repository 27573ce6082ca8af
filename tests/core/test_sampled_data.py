"""Sampled-data rows (``safety.sampled_data``) and the sanitized human command.

Oracles: the exact one-step value of every barrier under a zero-order hold, evaluated directly
at the moved positions (each family is a polynomial of degree <= 2, so the prediction
h + dt grad(h).u + dt^2 q(u) must match to round-off), the row constants written out from
their definition, and closed-loop runs through :func:`cbfmix.simulate.simulate` with an
adversarial human.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.core import barriers as bar
from cbfmix.core.centralized import CentralizedFilter
from cbfmix.core.distributed.view import Observation, local_rows, reference, robot_view
from cbfmix.core.mixer import Mixer, sanitize_human
from cbfmix.core.rows import RowBuilder
from cbfmix.record import counted
from cbfmix.scenario import ScenarioError, parse_scenario
from cbfmix.simulate import make_controller, simulate
from tests.helpers import base_dict

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"


# ------------------------------------------------------------------ scenarios


def team_dict(seed: int, n: int, *, sampled: str = "exact", all_families: bool = False) -> dict:
    """A random team that starts strictly inside its safe set: CM and OA on a random spanning
    tree, an arena, and (``all_families``) a wedge, an obstacle and an extra agent too."""
    rng = np.random.default_rng(seed)
    while True:
        p = rng.uniform(-1.5, 1.5, size=(n, 2)) * (1 + 0.3 * n)
        dist = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(n) * 1e9
        if dist.min() > 0.6:
            break
    edges = [(int(rng.integers(0, k)), k) for k in range(1, n)]
    longest = max(dist[a, b] for a, b in edges)
    vmax = float(rng.uniform(0.5, 3.0))
    half = float(np.abs(p).max() + rng.uniform(0.3, 1.0))
    safety = {
        "alpha": float(rng.uniform(0.3, 3.0)),
        "communication": {"radius": float(longest * rng.uniform(1.01, 1.3))},
        "collision": {"radius": float(dist.min() * rng.uniform(0.3, 0.9)), "pairs": "edges"},
        "arena": {"x": [-half, half], "y": [-half, half]},
        "max_speed": vmax,
        "tolerance": 1e-6,
        "sampled_data": sampled,
    }
    d = {
        "name": f"team{seed}",
        "robots": {"start": p.tolist()},
        "formation": {
            "shape": (p + rng.normal(0, 1.0, size=p.shape)).tolist(),
            "edges": [[a + 1, b + 1] for a, b in edges],
        },
        "safety": safety,
        "human": {"robot": int(rng.integers(1, n + 1))},
        "control": {"rate_hz": float(rng.choice([10.0, 20.0, 50.0]))},
        "sim": {"rate_hz": 200.0, "duration_s": 1.0},
    }
    d["sim"]["rate_hz"] = 4 * d["control"]["rate_hz"]
    if all_families:
        safety["wedge"] = {"slope": float(rng.uniform(-0.2, 0.2)), "offset": 3 * half + 3}
        far = np.array([3 * half, 3 * half])
        safety["obstacles"] = [{"center": far.tolist(), "radius": 0.5}]
        d["extra_agents"] = [
            {
                "start": (-far).tolist(),
                "radius": 0.4,
                "max_speed": rng.uniform(0.1, 1.0, 2).tolist(),
                "script": [{"t": 0, "v": [0.0, 0.0]}],
            }
        ]
        safety["arena"] = {"x": [-4 * half, 4 * half], "y": [-4 * half, 4 * half]}
    return d


def team(seed: int, n: int, **kw):
    return parse_scenario(team_dict(seed, n, **kw), f"team{seed}")


def hold_q(builder: RowBuilder, u: np.ndarray, dt: float) -> np.ndarray:
    """dt^2 q(u) per row, written out per family (the oracle of the second-order term)."""
    fam = builder.families
    i = np.concatenate([builder.cm_pairs[:, 0], builder.oa_pairs[:, 0]])
    j = np.concatenate([builder.cm_pairs[:, 1], builder.oa_pairs[:, 1]])
    v = (u[i] - u[j]) * dt
    out = np.zeros(builder.m)
    npair = len(i)
    out[:npair] = np.where(fam[:npair] == bar.CM, -1.0, 1.0) * (v * v).sum(axis=1)
    o = int(builder.offsets[bar.OBSTACLE])
    for k in range(len(builder.safety.obstacles)):
        out[o + k * builder.n : o + (k + 1) * builder.n] = dt * dt * (u * u).sum(axis=1)
    return out


# ------------------------------------------------------------------ the one-step prediction


@pytest.mark.parametrize("seed", range(12))
def test_one_step_prediction_is_exact_for_every_family(seed):
    """h(p + dt u, p_e + de) = h + dt grad(h).u + dt^2 q(u) (+ the extra agent's terms),
    evaluated at the moved positions: the second-order model of every family is exact."""
    scn = team(seed, 2 + seed % 5, all_families=True)
    b = RowBuilder(scn)
    rng = np.random.default_rng(100 + seed)
    p = np.array(scn.start, float)
    ep = np.array([e.start for e in scn.extras], float)
    vmax = scn.safety.max_speed
    dt = 1.0 / scn.control.rate_hz
    for _ in range(20):
        u = rng.uniform(-vmax, vmax, size=p.shape)
        de = rng.uniform(-1, 1, size=ep.shape) * np.array([e.max_speed for e in scn.extras]) * dt
        rows = b.build(p, ep)
        after = b.values(p + dt * u, ep + de)
        pred = rows.h + dt * (rows.lhs(u) - rows.b) + hold_q(b, u, dt)
        e0 = int(b.offsets[bar.EXTRA])
        for k in range(len(scn.extras)):  # |d + dt u - de|^2: the cross and square terms of de
            sl = slice(e0 + k * b.n, e0 + (k + 1) * b.n)
            d = p - ep[k]
            w = dt * u - de[k]
            pred[sl] = rows.h[sl] + 2 * (d * w).sum(axis=1) + (w * w).sum(axis=1)
        np.testing.assert_allclose(after, pred, rtol=1e-10, atol=1e-10)


def _row_bound(x, a, dt, q):
    """What the sampled-data rows promise for h(t + dt) - margin (docs/safety-filter.md)."""
    return np.maximum(np.minimum(x, 0.0), (1 - a * dt) * x - dt * dt * q)


def _check_guarantee(scn, p, ep, u, de, taus=(1.0,)):
    b = RowBuilder(scn)
    s = scn.safety
    dt = 1.0 / scn.control.rate_hz
    a = min(s.alpha, scn.control.rate_hz)
    rows = b.build(p, ep)
    q = np.where(rows.family == bar.CM, 8.0 * s.max_speed**2, 0.0)
    held = rows.lhs(u) >= 0.0
    x = rows.h - s.margin
    for tau in taus:  # the end of the period, and (non-CM) points inside it
        after = b.values(p + tau * dt * u, None if ep is None else ep + tau * de) - s.margin
        want = _row_bound(x, a, dt, q) if tau == 1.0 else np.where(x >= 0, 0.0, -np.inf)
        if tau != 1.0:
            want = np.where(rows.family == bar.CM, -np.inf, want)
        slack = 1e-9 * (1.0 + np.abs(rows.h))
        bad = held & (after < want - slack)
        assert not bad.any(), [
            (b.names[r], float(x[r]), float(after[r]), float(want[r])) for r in np.flatnonzero(bad)
        ]
    return held


@settings(max_examples=60)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 6), corner=st.booleans())
def test_every_row_that_holds_keeps_its_promise_after_one_hold(seed, n, corner):
    """For any command in the box, each sampled-data row that holds at t gives
    h(t + dt) - m >= max(min(x, 0), (1 - a dt) x - dt^2 Q) (x = h - m): never below zero from
    inside, never lower from outside, with the extra agent moving anywhere inside its speed
    bound (here towards the robot)."""
    scn = team(seed, n, all_families=True)
    rng = np.random.default_rng(seed)
    dt = 1.0 / scn.control.rate_hz
    p = np.array(scn.start, float)
    ep = np.array([e.start for e in scn.extras], float)
    vmax = scn.safety.max_speed
    ve = np.array([e.max_speed for e in scn.extras], float)
    # drift the team so that rows sit anywhere, also outside their safe set
    p = p + rng.normal(0, 0.5, size=p.shape)
    for _ in range(30):
        u = rng.choice([-vmax, vmax], size=p.shape) if corner else rng.uniform(-vmax, vmax, p.shape)
        de = np.sign(p.mean(axis=0) - ep) * ve * dt  # the extra agent heads for the team
        _check_guarantee(scn, p, ep, u, de, taus=(1.0, 0.25, 0.5, 0.75))


@pytest.mark.parametrize("x_frac", [-0.5, -1e-3, 0.0, 1e-4, 0.3, 0.9, 1.1, 5.0])
def test_cm_boundary_layer_all_corner_commands(x_frac):
    """A CM pair at and around its boundary (x in units of the layer width dt^2 Q / (1 - a dt)),
    every pair of box-corner commands (those maximise |u_i - u_j|): a command that satisfies the
    tightened row never takes h below the promise, and some corner command satisfies it."""
    d = base_dict(2, communication={"radius": 2.0}, max_speed=2.0, sampled_data="exact")
    scn = parse_scenario(d, "t")
    dt, q = 1 / 50, 32.0
    layer = dt * dt * q / (1 - dt)
    dist = math.sqrt(4.0 - x_frac * layer)
    p = np.array([[0.0, 0.0], [dist, 0.0]])
    corners = [np.array([sx, sy]) * 2.0 for sx in (-1, 1) for sy in (-1, 1)]
    corners.append(np.zeros(2))
    some = False
    for ui in corners:
        for uj in corners:
            held = _check_guarantee(scn, p, None, np.array([ui, uj]), None)
            some |= bool(held.all())
    assert some


def test_tightening_is_only_where_the_hold_can_break_a_row():
    """exact vs off: the same gradients; b differs only on CM rows in the layer
    -dt Q / a < x < dt^2 Q / (1 - a dt) around their boundary; every other family is unchanged."""
    hit = 0  # seeds with a CM row in the layer
    for seed in range(20):
        ex = team(seed, 2 + seed % 5, all_families=True)
        off = team(seed, 2 + seed % 5, all_families=True, sampled="off")
        rng = np.random.default_rng(seed)
        p = np.array(ex.start, float) + rng.normal(0, 0.7, size=(ex.n, 2))
        ep = np.array([e.start for e in ex.extras], float)
        re, ro = RowBuilder(ex).build(p, ep), RowBuilder(off).build(p, ep)
        np.testing.assert_array_equal(re.gi, ro.gi)
        np.testing.assert_array_equal(re.gj, ro.gj)
        s, rate = ex.safety, ex.control.rate_hz
        cm = re.family == bar.CM
        if s.alpha <= rate:
            np.testing.assert_array_equal(re.b[~cm], ro.b[~cm])
        a, q = min(s.alpha, rate), 8 * s.max_speed**2
        x = re.h - s.margin
        same = cm & ((x >= q / rate**2 / (1 - a / rate) * (1 + 1e-9)) | (x <= -q / rate / a))
        hit += int((cm & ~same).any())
        np.testing.assert_allclose(re.b[same], ro.b[same], rtol=1e-12, atol=1e-12)
        assert (re.b[cm] <= ro.b[cm] + 1e-12).all()  # the tightening only ever tightens
    assert hit


# ------------------------------------------------------------------ off is today's rows


@pytest.mark.parametrize("seed", range(10))
def test_off_gives_the_continuous_time_constants_bit_for_bit(seed):
    """sampled_data: off -> b = alpha (h - margin) - robust exactly, centrally and per robot."""
    d = team_dict(seed, 2 + seed % 5, sampled="off", all_families=True)
    d["safety"]["margin"] = [0.0, 0.001][seed % 2]
    d["safety"]["alpha"] = [1.0, 0.7, 80.0][seed % 3]  # 80 > rate: off never caps alpha
    scn = parse_scenario(d, "t")
    s = scn.safety
    rng = np.random.default_rng(seed)
    p = np.array(scn.start, float) + rng.normal(0, 0.5, size=(scn.n, 2))
    ep = np.array([e.start for e in scn.extras], float)
    rows = RowBuilder(scn).build(p, ep)
    want = (
        s.alpha * (rows.h - s.margin)
        if s.margin
        else (rows.h if s.alpha == 1 else rows.h * s.alpha)
    )
    e0 = int(RowBuilder(scn).offsets[bar.EXTRA])
    for k, e in enumerate(scn.extras):
        sl = slice(e0 + k * scn.n, e0 + (k + 1) * scn.n)
        want[sl] = want[sl] - bar.extra_robust_term(p, ep[k], np.array(e.max_speed))
    np.testing.assert_array_equal(rows.b, want)
    for i in range(scn.n):
        v = robot_view(scn, i)
        obs = Observation(0, 0.0, p[i], {j: p[j] for j in v.neighbours}, None, ep)
        lr = local_rows(v, obs)
        for r in lr.edge:
            assert r.b == float(s.alpha * (r.h - s.margin))


def test_off_runs_the_shipped_k5_exactly_as_the_continuous_filter():
    """A closed-loop run with ``off`` against one whose filter is handed the continuous rows
    built by hand (alpha (h - m), no cap, no tightening): the same commands to round-off."""
    d = yaml.safe_load((SCENARIOS / "k5_huil.yaml").read_text())
    d["safety"]["sampled_data"] = "off"
    scn = parse_scenario(d, "k5")
    rec = simulate(scn, duration=6.0, progress=False)
    f = CentralizedFilter(scn)
    b = RowBuilder(scn)
    for k in range(0, rec.steps, 7):
        rows = b.build(rec.p[k])
        rows.b = scn.safety.alpha * (rows.h - scn.safety.margin)
        u = f.solve_rows(rows, rec.u_ref[k]).u
        np.testing.assert_allclose(rec.u[k], u, atol=1e-6)


def test_both_endpoints_of_an_edge_compute_the_same_constant():
    """Per-robot rows: the shared row's b is bit-identical at both endpoints (canonical
    orientation, data both hold) and equals the centralized builder's to round-off."""
    for seed in range(15):
        scn = team(seed, 2 + seed % 5)
        rng = np.random.default_rng(seed)
        p = np.array(scn.start, float) + rng.normal(0, 0.4, size=(scn.n, 2))
        central = RowBuilder(scn)
        rows = central.build(p)
        by_name = dict(zip(central.names, rows.b, strict=True))
        seen: dict[tuple, float] = {}
        for i in range(scn.n):
            v = robot_view(scn, i)
            obs = Observation(0, 0.0, p[i], {j: p[j] for j in v.neighbours}, None, None)
            for r in local_rows(v, obs).edge:
                lo, hi = sorted((i, r.partner))
                key = (int(r.family), lo, hi)
                if key in seen:
                    assert seen[key] == r.b
                else:
                    seen[key] = r.b
                name = f"{bar.FAMILY_NAMES[r.family]}:{lo + 1}-{hi + 1}"
                assert math.isclose(r.b, by_name[name], rel_tol=1e-12, abs_tol=1e-12)


def test_scenario_field_values_and_error():
    base = base_dict(2, communication={"radius": 3.0})
    assert parse_scenario(base, "t").safety.sampled_data == "exact"
    for given_, want in (("exact", "exact"), ("off", "off"), (False, "off")):
        d = copy.deepcopy(base)
        d["safety"]["sampled_data"] = given_
        assert parse_scenario(d, "t").safety.sampled_data == want
    d = yaml.safe_load("safety: {sampled_data: off}")  # YAML 1.1 reads a bare off as false
    assert d["safety"]["sampled_data"] is False
    for bad in ("continuous", True, 1, None, ["exact"]):
        d = copy.deepcopy(base)
        d["safety"]["sampled_data"] = bad
        with pytest.raises(ScenarioError, match=r"safety\.sampled_data: must be 'exact' or 'off'"):
            parse_scenario(d, "t")


# ------------------------------------------------------------------ sanitized human command


def test_sanitize_human():
    assert sanitize_human(None, 2.0) == (None, False)
    u, bad = sanitize_human([1e308, -3.0], 2.0)
    assert not bad and u.tolist() == [2.0, -2.0]
    u, bad = sanitize_human(np.array([0.5, -0.25]), 2.0)
    assert not bad and u.tolist() == [0.5, -0.25]
    u, bad = sanitize_human([1e300, 1.0], None)  # no box: clipped to NO_BOX_LIMIT only
    assert not bad and u.tolist() == [1e3, 1.0]
    for junk in ([math.nan, 0.0], [0.0, math.inf], [-math.inf, 1.0], [1.0], [1, 2, 3], "up"):
        assert sanitize_human(junk, 2.0) == (None, True)


def test_mixer_and_robot_reference_sanitize_and_count():
    scn = parse_scenario(team_dict(3, 4), "t")
    h = scn.human.robot
    m = Mixer(scn)
    p = np.array(scn.start, float)
    un = m.nominal(p)
    vmax = scn.safety.max_speed
    r = m.reference(un, np.array([1e308, -1e308]))
    np.testing.assert_array_equal(r[h], np.array([vmax, -vmax]) + un[h])
    r = m.reference(un, np.array([math.nan, 1.0]))
    np.testing.assert_array_equal(r[h], un[h])  # refused: no human input
    assert m.human_refused == 1
    v = robot_view(scn, h)
    obs = Observation(0, 0.0, p[h], {j: p[j] for j in v.neighbours + v.formation_neighbours},
                      np.array([-math.inf, 0.0]), None)  # fmt: skip
    u_nom, u_ref = reference(v, obs)
    np.testing.assert_array_equal(u_ref, u_nom)
    obs.u_human = np.array([5e200, 0.0])
    u_nom, u_ref = reference(v, obs)
    np.testing.assert_allclose(u_ref, u_nom + [vmax, 0.0])


METHODS = [
    ("centralized", None), ("half", "lockstep"), ("half", "pipelined"),
    ("consensus", "lockstep"), ("dual", "lockstep"), ("dual", "pipelined"),
    ("admm", "lockstep"), ("admm", "pipelined"),
]  # fmt: skip
HUGE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e308, -1e308, 1e154, -1e155, 1e20, math.nan, math.inf, -math.inf]),
)


def _controller(scn, method, schedule):
    if method == "centralized":
        return make_controller(scn, method)
    return make_controller(scn, method, schedule=schedule)


@pytest.mark.parametrize(("method", "schedule"), METHODS, ids=[f"{m}-{s}" for m, s in METHODS])
@settings(max_examples=15)
@given(cmds=st.lists(st.tuples(HUGE, HUGE), min_size=3, max_size=6))
def test_any_human_magnitude_gives_finite_in_box_commands(method, schedule, cmds):
    """Human commands of any magnitude up to 1e308, NaN and inf: every method returns finite
    commands inside the speed box and never raises (before sanitizing, 1e154 went straight
    through admm and dual and overflowed)."""
    scn = parse_scenario(
        {**yaml.safe_load((SCENARIOS / "k5_huil.yaml").read_text()), "name": "k5"}, "k5"
    )
    ctl = _controller(scn, method, schedule)
    mixer = Mixer(scn)
    p = np.array(scn.start, float)
    vmax = scn.safety.max_speed
    dt = 1.0 / scn.control.rate_hz
    for k, c in enumerate(cmds):
        uh = np.array(c, dtype=float)
        u_ref = mixer.reference(mixer.nominal(p), uh)
        out = ctl.tick(k, k * dt, p, None, uh, u_ref)
        assert np.isfinite(out.u).all(), (method, c, out.u)
        assert (np.abs(out.u) <= vmax * (1 + 1e-12)).all(), (method, c, out.u)
        p = p + dt * out.u


@pytest.mark.parametrize(("method", "schedule"), METHODS, ids=[f"{m}-{s}" for m, s in METHODS])
@settings(max_examples=10)
@given(cmds=st.lists(st.tuples(HUGE, HUGE), min_size=3, max_size=6))
def test_without_a_speed_box_any_human_magnitude_keeps_the_linear_rows(method, schedule, cmds):
    """No box (``sampled_data: off``, as a box-less scenario with a human must be): the human
    is clipped to NO_BOX_LIMIT, so the arena rows (linear: exact under the hold even with
    continuous-time constants) hold at every tick and no command is non-finite (at 1e308
    unclipped the solvers' squares overflowed and robot 5 left the arena by 1e306 m)."""
    from cbfmix.core.mixer import NO_BOX_LIMIT

    d = {**yaml.safe_load((SCENARIOS / "k5_huil.yaml").read_text()), "name": "k5"}
    d["safety"] = {**d["safety"], "sampled_data": "off"}
    del d["safety"]["max_speed"]
    scn = parse_scenario(d, "k5")
    ctl = _controller(scn, method, schedule)
    mixer, builder = Mixer(scn), RowBuilder(scn)
    p = np.array(scn.start, float)
    dt = 1.0 / scn.control.rate_hz
    for k, c in enumerate(cmds):
        uh = np.array(c, dtype=float)
        u_ref = mixer.reference(mixer.nominal(p), uh)
        out = ctl.tick(k, k * dt, p, None, uh, u_ref)
        assert np.isfinite(out.u).all(), (method, c, out.u)
        assert (np.abs(out.u) <= 10 * NO_BOX_LIMIT).all(), (method, c, out.u)
        p = p + dt * out.u
        rows = builder.build(p)
        walls = rows.family == bar.ARENA
        assert (rows.h[walls] >= -1e-6).all(), (method, k, rows.h[walls].min())


# ------------------------------------------------------------------ adversarial human, closed loop


class Adversary:
    """Wraps a team controller: the human command is chosen every tick from the state, to
    push the human robot's lowest row down (towards it, along it, or at a box corner), at a
    magnitude drawn by hypothesis (up to 1e308, NaN)."""

    def __init__(self, scn, method, schedule, plan):
        self.inner = _controller(scn, method, schedule)
        self.schedule = getattr(self.inner, "schedule", None)
        self.iterations = getattr(self.inner, "iterations", None)
        self.mixer = Mixer(scn)
        self.builder = RowBuilder(scn)
        self.h = scn.human.robot
        self.plan = plan

    def command(self, k: int, p: np.ndarray) -> np.ndarray:
        mode, mag = self.plan[k % len(self.plan)]
        rows = self.builder.build(p)
        mine = (rows.i == self.h) | (rows.j == self.h)
        if not mine.any():
            return np.array([mag, -mag])
        r = np.flatnonzero(mine)[np.argmin(rows.h[mine])]
        g = rows.gi[r] if rows.i[r] == self.h else rows.gj[r]
        g = g / max(float(np.hypot(*g)), 1e-300)
        t = np.array([-g[1], g[0]])
        with np.errstate(over="ignore", invalid="ignore"):
            dirs = {"toward": -g, "along": t, "against": -t, "corner": -np.sign(g) - 0.5 * t}
            return dirs[mode] * mag

    def tick(self, k, t, p, extra_p, u_human, u_ref):
        uh = self.command(k, p)
        u_ref = self.mixer.reference(self.mixer.nominal(p), uh)
        return self.inner.tick(k, t, p, extra_p, uh, u_ref)


def _assert_safe_or_reported(rec, scn):
    """Every tick with a counted row below -tolerance follows a tick at which a robot of that
    row had an explicit fallback status (which the verdict counts as fallbacks), and every
    command is finite and in the box."""
    tol = scn.safety.tolerance
    assert np.isfinite(rec.u).all()
    assert (np.abs(rec.u) <= scn.safety.max_speed * (1 + 1e-12)).all()
    builder = RowBuilder(scn)
    low = counted(rec.h) & (rec.h < -tol)
    bad = np.flatnonzero(low.any(axis=1))
    for k in bad:
        rows = builder.build(rec.p[k])
        for r in np.flatnonzero(low[k]):
            robots = [rows.i[r]] + ([rows.j[r]] if rows.j[r] >= 0 else [])
            assert k > 0 and (rec.status[k - 1, robots] != 0).any(), (
                f"tick {k}: {rec.h_names[r]} = {rec.h[k, r]:.3g} < -{tol} after OK commands"
            )
    if len(bad):
        assert rec.summary()["fallbacks"] > 0


MODES = st.sampled_from(["toward", "along", "against", "corner"])
MAGS = st.sampled_from([0.3, 1.0, 2.0, 3.0, 10.0, 1e3, 1e154, 1e308, math.nan])
PLAN = st.lists(st.tuples(MODES, MAGS), min_size=1, max_size=60)


@settings(max_examples=40)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 6), plan=PLAN)
def test_adversarial_human_centralized(seed, n, plan):
    d = team_dict(seed, n)
    d["sim"]["duration_s"] = 3.0  # (with sampled_data: off this finds violations in ~1 of 6)
    scn = parse_scenario(d, "t")
    ctl = Adversary(scn, "centralized", None, plan)
    rec = simulate(scn, controller=ctl, progress=False)
    _assert_safe_or_reported(rec, scn)


DIST = [("admm", "lockstep"), ("admm", "pipelined"), ("dual", "lockstep"), ("dual", "pipelined"),
        ("half", "lockstep")]  # fmt: skip


@pytest.mark.parametrize(("method", "schedule"), DIST, ids=[f"{m}-{s}" for m, s in DIST])
@settings(max_examples=8)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 5), plan=PLAN)
def test_adversarial_human_distributed(method, schedule, seed, n, plan):
    d = team_dict(seed, n)
    d["sim"]["duration_s"] = 1.5
    scn = parse_scenario(d, "t")
    ctl = Adversary(scn, method, schedule, plan)
    rec = simulate(scn, method=method, controller=ctl, progress=False)
    _assert_safe_or_reported(rec, scn)


def _k5_at(speed: float, sampled: str):
    d = yaml.safe_load((SCENARIOS / "k5_huil.yaml").read_text())
    d["safety"]["sampled_data"] = sampled
    for leg in d["human"]["input"]["script"]:
        v = np.asarray(leg["v"], float)
        leg["v"] = (v / max(np.abs(v).max(), 1e-300) * speed).tolist()
    return parse_scenario(d, "k5_max_speed")


def test_k5_human_at_max_speed_is_safe_with_sampled_data_rows():
    """The shipped K5 with its human legs at max_speed (2 m/s): VIOLATED with continuous-time
    rows (74 ticks, cm min h -0.020 when this was written), SAFE with the default rows."""
    off = simulate(_k5_at(2.0, "off"), progress=False).summary()
    assert off["violations"] > 0 and off["min_h"]["cm"] < -0.01
    s = simulate(_k5_at(2.0, "exact"), progress=False).summary()
    assert s["violations"] == 0 and s["fallbacks"] == 0
    assert s["min_h"]["cm"] >= -1e-9


@pytest.mark.xfail(
    strict=True,
    reason="consensus keeps its continuous-time composite condition: not covered by the"
    " sampled-data rows (docs/safety-filter.md, 'Distributed methods')",
)
def test_consensus_is_not_covered_by_the_sampled_data_rows():
    """A 2-robot team at 10 Hz: consensus's certified (OK) commands take a CM row to -0.47 at
    the second tick under the adversarial human. Strict: this test fails the day it passes."""
    d = team_dict(8, 2)
    d["sim"]["duration_s"] = 2.0
    scn = parse_scenario(d, "t")
    plan = [("along", 1e308), ("corner", 3.0), ("toward", 2.0), ("against", 1e154)]
    ctl = Adversary(scn, "consensus", "pipelined", plan)
    rec = simulate(scn, method="consensus", controller=ctl, progress=False)
    _assert_safe_or_reported(rec, scn)


def test_a_human_next_to_communication_rows_needs_a_speed_box(tmp_path):
    """Without a box nothing bounds the hold's term of a CM row (concave) nor the human's
    command: such a scenario is refused with the field named; `off` rows, or no human, or no
    CM rows are accepted (nothing is promised there that the box would have to bound)."""
    import subprocess
    import sys

    d = base_dict(2, communication={"radius": 3.0})
    d["human"] = {"robot": 1}
    with pytest.raises(ScenarioError, match=r"safety\.max_speed: is required with a human"):
        parse_scenario(d, "t")
    path = tmp_path / "nobox.yaml"
    path.write_text(yaml.safe_dump(d))
    r = subprocess.run([sys.executable, "-m", "cbfmix", "check", str(path)],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "nobox.yaml: safety.max_speed" in r.stderr
    ok = [copy.deepcopy(d) for _ in range(4)]
    ok[0]["safety"]["sampled_data"] = "off"
    del ok[1]["human"]
    del ok[2]["safety"]["communication"]
    ok[3]["safety"]["max_speed"] = 2.0
    for x in ok:
        parse_scenario(x, "t")
