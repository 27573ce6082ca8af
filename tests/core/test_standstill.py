"""Standstill-safe shares: a row holds over the period whichever part of it each robot moves.

The oracle is the exact trajectory: both robots move on straight lines (single integrators,
commands held), robot i for a fraction theta_i of the period (its command arrived late, or it
stood still for all of it), and the barrier is evaluated there in closed form; drawing every
pair of fractions covers every instant of the period.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.core import barriers as bar
from cbfmix.core.distributed import budgets
from cbfmix.core.distributed.view import (
    EdgeRow,
    relaxation_bound,
    robot_view,
    row_constant,
    row_constant_alone,
    shortfall_room,
)
from cbfmix.scenario import load_scenario
from cbfmix.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
K5 = load_scenario(SCENARIOS / "k5_huil.yaml")  # alpha 1, 50 Hz, 2 m/s box, CM 3 m, OA 0.9 m
VIEW = robot_view(K5, 0)
# the tree: 4 m/s box, CM 2 m, OA 1.1 m, margin 0.1 (a row may be counted below its margin)
TREE = robot_view(load_scenario(SCENARIOS / "s13b_k21_tree.yaml"), 0)
V = float(K5.safety.max_speed)
T = 1.0 / K5.control.rate_hz

speed = st.floats(-V, V, allow_nan=False)
frac = st.floats(0.0, 1.0)


def _command(g, c, u, v=V):
    """u moved onto ``g . u + c >= 0`` (if it is off it), then clipped to the box: None if the
    clipped point misses the row (the local QP would be infeasible there)."""
    s, gg = float(g @ u + c), float(g @ g)
    if s < 0.0 and gg > 0.0:
        u = u - (s / gg) * g
    u = np.clip(u, -v, v)
    return u if float(g @ u + c) >= -1e-12 else None


def _pair(fam, angle, gap, radii=(3.0, 0.9)):
    """Two robots ``gap`` inside the row's boundary (the regime where shares matter)."""
    r = radii[0] if fam == bar.CM else radii[1]
    rho = r - gap if fam == bar.CM else r + gap
    pi = np.array([0.3, -0.2])
    return pi, pi + rho * np.array([np.cos(angle), np.sin(angle)]), r


def _desired(g, worst, u, v=V):
    """The robot's wish: the box corner that lowers the row fastest, or a random command."""
    return -v * np.sign(g) if worst else v / V * np.array(u)


@settings(max_examples=600, deadline=None)
@given(
    fam=st.sampled_from([bar.CM, bar.OA]), angle=st.floats(0.0, 6.3),
    gap=st.floats(0.0, 0.2), ui=st.tuples(speed, speed), uj=st.tuples(speed, speed),
    wi=st.booleans(), wj=st.booleans(), split=st.floats(-3.0, 3.0), ti=frac, tj=frac,
)  # fmt: skip
def test_a_row_inside_holds_whatever_part_of_the_period_each_robot_moves(
    fam, angle, gap, ui, uj, wi, wj, split, ti, tj
):
    pi, pj, r = _pair(fam, angle, gap)
    fn = bar.communication if fam == bar.CM else bar.collision
    h, gi, gj = fn(pi, pj, r)
    h = float(h)
    b = float(row_constant(VIEW, fam, h))
    row = EdgeRow(fam, 1, gi, gj, h, b, row_constant_alone(VIEW, fam, h))
    # any split of b (the owner's proposal: one robot may be asked to make room), then each
    # robot's cut
    own = split * max(abs(b), 1.0) + 0.5 * b
    ci = budgets.standstill([row], [own])[0]
    cj = budgets.standstill([row], [b - own])[0]
    assert ci + cj <= b + 1e-12
    u_i = _command(gi, ci, _desired(gi, wi, ui))
    u_j = _command(gj, cj, _desired(gj, wj, uj))
    if u_i is None or u_j is None:
        return  # a local QP infeasible: outside the claim
    # by any time of the period robot i has moved for some fraction ti of it (zero until its
    # command arrived, or all along), robot j for tj: every such pair of fractions is drawn
    h_t = float(fn(pi + ti * T * u_i, pj + tj * T * u_j, r)[0])
    assert h_t >= -1e-9 * (1.0 + abs(h)), (h, h_t, ti, tj)


@settings(max_examples=300, deadline=None)
@given(
    fam=st.sampled_from([bar.CM, bar.OA]), angle=st.floats(0.0, 6.3),
    gap=st.floats(0.001, 0.5), ui=st.tuples(speed, speed), worst=st.booleans(),
    c=st.floats(-50.0, 50.0), ti=frac,
)  # fmt: skip
def test_outside_a_row_gets_no_lower_with_one_robot_moving(fam, angle, gap, ui, worst, c, ti):
    pi, pj, r = _pair(fam, angle, -gap)  # -gap: just outside
    fn = bar.communication if fam == bar.CM else bar.collision
    h, gi, _ = fn(pi, pj, r)
    h = float(h)
    u = _command(gi, min(c, row_constant_alone(VIEW, fam, h)), _desired(gi, worst, ui))
    if u is None:
        return
    assert float(fn(pi + ti * T * u, pj, r)[0]) >= h - 1e-9 * (1.0 + abs(h))


@settings(max_examples=800, deadline=None)
@given(
    fam=st.sampled_from([bar.CM, bar.OA]), angle=st.floats(0.0, 6.3),
    gap=st.floats(0.0, 0.3), ui=st.tuples(speed, speed), uj=st.tuples(speed, speed),
    wi=st.booleans(), wj=st.booleans(), split=st.floats(-3.0, 3.0), ti=frac, tj=frac,
    ri=st.booleans(), rj=st.booleans(), tree=st.booleans(),
)  # fmt: skip
def test_a_row_relaxed_within_its_bound_stays_at_its_margin_whatever_part_each_robot_moves(
    fam, angle, gap, ui, uj, wi, wj, split, ti, tj, ri, rj, tree
):
    """The relaxation's cap (``relaxation_bound``): either endpoint, or both, may fall short of
    its share by all the bound allows, and the row is still at or above its margin after the
    period (in its safe set, if it starts below its margin), for every pair of moved fractions.
    Rows from h = 0 (the boundary) to a few tenths inside, on K5 HuIL's rows (margin 0) and the
    tree's (margin 0.1); robots relaxing towards the corner that lowers the row fastest or
    towards a random command."""
    view = TREE if tree else VIEW
    v = float(view.max_speed)
    pi, pj, r = _pair(fam, angle, gap, (view.cm_radius, view.oa_radius))
    fn = bar.communication if fam == bar.CM else bar.collision
    h, gi, gj = fn(pi, pj, r)
    h = float(h)
    b = float(row_constant(view, fam, h))
    alone = row_constant_alone(view, fam, h)
    row_i = EdgeRow(fam, 1, gi, gj, h, b, alone)
    row_j = EdgeRow(fam, 0, gj, gi, h, b, alone)
    own = split * max(abs(b), 1.0) + 0.5 * b
    ci, cj = (budgets.standstill([row], [c])[0] for row, c in ((row_i, own), (row_j, b - own)))
    if ri:  # relaxed: as far below the cut share as the bound allows
        ci = max(ci, relaxation_bound(view, row_i, own, True))
    if rj:
        cj = max(cj, relaxation_bound(view, row_j, b - own, True))
    u_i = _command(gi, ci, _desired(gi, wi, ui, v), v)
    u_j = _command(gj, cj, _desired(gj, wj, uj, v), v)
    if u_i is None or u_j is None:
        return  # not even the relaxed row can be met in the box: outside the claim
    level = view.margin if h >= view.margin else 0.0
    dt = 1.0 / view.rate_hz
    h_t = float(fn(pi + ti * dt * u_i, pj + tj * dt * u_j, r)[0])
    assert h_t >= level - 1e-9 * (1.0 + abs(h)), (h, h_t, level, ti, tj)


def test_both_endpoints_taking_the_whole_room_break_a_row_their_bounds_keep():
    """The cap is not vacuous, and halving the room is needed: on a tree CM row 0.39 inside
    (h = 0.39, margin 0.1), both robots moving apart as far as their bounds allow keep it above
    the margin; each taking the whole room takes it below 0."""
    pi, pj, r = _pair(bar.CM, 0.0, 0.1, (TREE.cm_radius, TREE.oa_radius))
    h, gi, gj = bar.communication(pi, pj, r)
    h = float(h)
    b = float(row_constant(TREE, bar.CM, h))
    alone = row_constant_alone(TREE, bar.CM, h)
    rows = EdgeRow(bar.CM, 1, gi, gj, h, b, alone), EdgeRow(bar.CM, 0, gj, gi, h, b, alone)
    room = shortfall_room(TREE, bar.CM, h, b)
    v, dt = float(TREE.max_speed), 1.0 / TREE.rate_hz

    def after(ci, cj):
        ui = _command(gi, ci, -v * np.sign(gi), v)
        uj = _command(gj, cj, -v * np.sign(gj), v)
        return float(bar.communication(pi + dt * ui, pj + dt * uj, r)[0])

    bi, bj = (relaxation_bound(TREE, row, 0.5 * b, True) for row in rows)
    assert bi > budgets.standstill(rows[:1], [0.5 * b])[0]  # the bound does relax the share
    assert after(bi, bj) >= TREE.margin
    assert after(0.5 * b + room, 0.5 * b + room) < 0.0


def test_without_the_cut_a_partner_standing_still_breaks_a_row():
    """The claim is not vacuous: the split's own shares (one robot making room for the other)
    break the row when the robot asked to make room stands still."""
    pi, pj = np.array([0.0, 0.0]), np.array([2.99, 0.0])  # CM 3 m: h just inside
    h, gi, gj = bar.communication(pi, pj, 3.0)
    b = float(row_constant(VIEW, bar.CM, float(h)))
    ci = b + 20.0  # i may move away at full speed, j must follow (its share b - ci)
    u_i = _command(gi, ci, np.array([-V, 0.0]))
    assert u_i is not None and float(gi @ u_i) < -b  # i uses more than the row alone allows
    assert float(bar.communication(pi + T * u_i, pj, 3.0)[0]) < 0.0  # j did not follow
    assert (
        budgets.standstill(
            [EdgeRow(bar.CM, 1, gi, gj, float(h), b, row_constant_alone(VIEW, bar.CM, float(h)))],
            [ci],
        )[0]
        < ci
    )


def test_late_commands_break_rows_only_when_robots_count_on_partners():
    """Commands landing up to a period late (zero until they arrive): with the default cut no
    row breaks on K5 HuIL, and counting on partners to make room (standstill off) breaks
    some. Measured with benchmarks/bench_latency.py (20 s, seeds 1 and 2: 0 against 19 ticks)."""
    kw = dict(method="admm", duration=20, cmd_latency=0.02, progress=False)
    on = [simulate(K5, seed=s, **kw).summary()["violations"] for s in (1, 2)]
    off = [simulate(K5, seed=s, standstill=False, **kw).summary()["violations"] for s in (1, 2)]
    assert on == [0, 0]
    assert sum(off) > 0


def test_commands_that_count_on_partners_are_counted_and_only_ok_ones():
    """S8's robot pushed by the extra agent towards a neighbour has no standstill-safe
    command: its least-trust commands are OK, flagged ``trusting`` per robot and tick, and
    counted in the summary and its printout. Without the cut no command is flagged (every
    share is the split's). Lockstep has no least-trust step, but a command that takes more
    than its alone-room is flagged there too (it used to count as plain OK)."""
    from cbfmix.record import format_summary

    s8 = load_scenario(SCENARIOS / "s8_sml_k5_extra.yaml")
    rec = simulate(s8, method="admm", duration=6, schedule="pipelined", progress=False)
    tr = rec.extra_arrays["trusting"]
    assert tr.shape == rec.status.shape and tr.dtype == bool
    s = rec.summary()
    assert s["trusting_robot_ticks"] == int(tr.sum()) > 0
    assert s["trusting_fraction"] == tr.mean()
    assert (rec.status[tr] == 0).all(), "a relaxed (UNCERTIFIED) command is not 'trusting'"
    assert f"trusting: {int(tr.sum())} robot-ticks" in format_summary(s)
    off = simulate(s8, method="admm", duration=2, standstill=False, progress=False)
    assert not off.extra_arrays["trusting"].any()
    assert "trusting:" not in format_summary(off.summary())
    lock = simulate(s8, method="admm", duration=1, schedule="lockstep", progress=False)
    lt = lock.extra_arrays["trusting"]
    assert lt.any() and (lock.status[lt] == 0).all()
    assert lock.summary()["trusting_robot_ticks"] == int(lt.sum())
    off = simulate(s8, method="admm", duration=1, schedule="lockstep", standstill=False,
                   progress=False)  # fmt: skip
    assert not off.extra_arrays["trusting"].any()
