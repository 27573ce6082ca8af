"""The pipelined schedule: certification without closing rounds, start-up, loss and delay.

The certification argument (cbfmix/core/distributed/pipelined.py, docs/distributed.md): the two
budgets of every edge row sum to at most the row's b whatever was lost or late, so wherever
every robot's certified command is feasible (status not UNCERTIFIED/RELAXED/STOPPED) every row
of the centralized problem holds. The oracle is the team-wide row builder, not the solvers.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbfmix.core import barriers as bar
from cbfmix.core.mixer import Mixer
from cbfmix.core.rows import RowBuilder
from cbfmix.core.status import Status
from cbfmix.errors import UsageError
from cbfmix.scenario import load_scenario
from cbfmix.simulate import simulate
from cbfmix.team import DistributedController, resolve_schedule
from tests.helpers import random_team

FAILED = (Status.UNCERTIFIED, Status.RELAXED, Status.STOPPED)
SCENARIOS = "config/scenarios"


def _run_ticks(scn, p, extra, ticks, *, drop=0.0, delay=0.0, seed=0, method="admm"):
    """Closed loop on a random team (Euler steps of one period), checking every tick."""
    ctl = DistributedController(
        scn, method, schedule="pipelined", drop=drop, delay=delay, bus_seed=seed
    )
    mix = Mixer(scn)
    rows_of = RowBuilder(scn)
    uh = np.zeros(2) if scn.human is not None else None
    dt = 1.0 / scn.control.rate_hz
    p = p.copy()
    for k in range(ticks):
        u_ref = mix.reference(mix.nominal(p), uh)
        out = ctl.tick(k, k * dt, p, extra, uh, u_ref)
        yield k, ctl, p.copy(), out, rows_of.build(p, extra)
        p = p + dt * out.u


def _budget_excess(ctl) -> float:
    """Largest c_owner + c_partner - b over the edge rows of this tick (<= 0: sound)."""
    worst = -np.inf
    for s in ctl.solvers:
        for j, rows in s.edges.items():
            if not s.view.owns(j):
                continue
            other = ctl.solvers[j]
            assert s.id in other.edges, "both endpoints see the same active rows"
            for r, c_own, c_other in zip(rows, s._last_cs[j], other._last_cs[s.id], strict=True):
                worst = max(worst, c_own + c_other - r.b)
    return worst


@settings(
    max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
@given(
    seed=st.integers(0, 10_000),
    drop=st.sampled_from([0.0, 0.1, 0.3, 0.6]),
    delay=st.sampled_from([0.0, 0.2, 0.5]),
)
def test_budgets_never_exceed_the_row_and_feasible_robots_keep_every_row(seed, drop, delay):
    scn, p, _, extra = random_team(seed, 2, 10)
    for _k, ctl, _p, out, rows in _run_ticks(scn, p, extra, 6, drop=drop, delay=delay, seed=seed):
        assert _budget_excess(ctl) <= 1e-9 * (1.0 + np.abs(rows.b).max(initial=0.0))
        lhs = rows.lhs(out.u)
        pair = (rows.family == bar.CM) | (rows.family == bar.OA)
        ok = ~np.isin(out.status, FAILED)
        both_ok = ok[rows.i] & np.where(rows.j >= 0, ok[np.maximum(rows.j, 0)], True)
        # every row of robots whose certified command was feasible holds (continuous time)
        sel = pair & both_ok
        scale = 1.0 + np.abs(rows.b[sel])
        assert (lhs[sel] >= -1e-6 * scale).all(), f"min row {lhs[sel].min(initial=0):.2e}"


def test_the_first_tick_is_the_half_split_and_safe_on_every_shipped_scenario():
    """No messages at tick 0: both endpoints take b/2, so every pair row holds at once (also
    the rows that start at h = 0)."""
    from pathlib import Path

    for path in sorted(Path(SCENARIOS).glob("*.yaml")):
        scn = load_scenario(path)
        ctl = DistributedController(scn, "admm", schedule="pipelined")
        mix = Mixer(scn)
        p = np.array(scn.start, dtype=float)
        ep = None
        if scn.extras:
            ep = np.array([e.start for e in scn.extras], dtype=float)
        uh = scn.human.script.at(0.0) if scn.human is not None else None
        u_ref = mix.reference(mix.nominal(p), uh)
        out = ctl.tick(0, 0.0, p, ep, uh, u_ref)
        rows = RowBuilder(scn).build(p, ep)
        lhs = rows.lhs(out.u)
        pair = (rows.family == bar.CM) | (rows.family == bar.OA)
        inside = rows.h >= 0.0
        ok = ~np.isin(out.status, FAILED)
        both = ok[rows.i] & ok[np.maximum(rows.j, 0)]
        sel = pair & inside & both
        assert (lhs[sel] >= -1e-7 * (1 + np.abs(rows.b[sel]))).all(), path.name
        for s in ctl.solvers:
            for j, rows_j in s.edges.items():
                np.testing.assert_allclose(s._last_cs[j], [0.5 * r.b for r in rows_j])


def test_a_lost_proposal_makes_the_partner_take_the_half_split_and_the_owner_hedge():
    """Drop everything after tick 2: the partner falls back to b/2 two ticks later (DEGRADED),
    while the owner, whose acknowledgement is old, includes the half split in its hedge."""
    scn = load_scenario(f"{SCENARIOS}/k5_huil.yaml")
    ctl = DistributedController(scn, "admm", schedule="pipelined")
    mix = Mixer(scn)
    p = np.array(scn.start, dtype=float)
    uh = scn.human.script.at(0.0)
    statuses = []
    for k in range(8):
        if k == 3:
            ctl.bus.drop = 0.999999  # (the bus wants a probability below 1)
        out = ctl.tick(k, k / 50, p, None, uh, mix.reference(mix.nominal(p), uh))
        assert _budget_excess(ctl) <= 1e-12
        statuses.append(out.status.copy())
        p = p + out.u / 50
        if k == 7:
            partners = [s for s in ctl.solvers if s._others]
            assert partners
            for s in partners:  # the newest proposal held is of tick 2 (k - 5): half split
                assert s._last_halves == sorted(s._others)
            owners = [s for s in ctl.solvers if s._owned]
            for s in owners:  # the last acknowledgement is old: the hedge includes b/2
                assert all(s._ackd.get(j, -1) < k - 2 for j in s._owned)
    assert not (statuses[2] == Status.DEGRADED).any(), "nothing lost yet"
    fallen = statuses[7][[s.id for s in partners]]
    assert np.isin(fallen, (Status.DEGRADED, Status.UNCERTIFIED)).all(), "never silent"


def test_a_delayed_message_is_used_a_tick_later_and_the_split_stays_sound():
    scn, p, _, extra = random_team(11, 6, 10)
    seen_degraded = False
    for _k, ctl, _p, out, _rows in _run_ticks(scn, p, extra, 30, delay=0.5, seed=3):
        assert _budget_excess(ctl) <= 1e-9
        seen_degraded |= bool((out.status == Status.DEGRADED).any())
    assert seen_degraded, "late messages are reported"


@pytest.mark.parametrize(
    "name", ["k5_huil", "s6_sml_k5_huil", "s7_sml_k5_wedge", "s8_sml_k5_extra", "s9_k3_huil"]
)
def test_pipelined_admm_closed_loop_is_safe_and_tracks_the_centralized_qp(name):
    """With ``standstill`` off (sound here: simulate applies every command at once) the one
    iteration per tick tracks the centralized QP; the default cut's price on the same runs is
    in docs/distributed.md, "Command latency" (tests/core/test_standstill.py for its safety)."""
    scn = load_scenario(f"{SCENARIOS}/{name}.yaml")
    rec = simulate(
        scn, method="admm", schedule="pipelined", compare_centralized=True, progress=False,
        standstill=False,
    )  # fmt: skip
    assert rec.verdict().violations == 0
    gap = np.linalg.norm(rec.u - rec.extra_arrays["u_central"], axis=2).max(axis=1)
    assert np.median(gap) <= 0.01, "the issue's aim: p50 gap <= 0.01 m/s"
    assert (rec.extra_arrays["iterations"] == 1).all(), "one iteration per tick"
    per_tick = rec.extra_arrays["messages"]
    assert per_tick.max() <= 2 * len(scn.edges), "one message per edge end per tick"


def test_pipelined_consensus_keeps_the_composite_split():
    """The y a peer sends after its step is the y_j it uses next tick: sum_i (Ly)_i = 0 when
    nothing is lost, and >= 0 (conservative) under loss."""
    scn = load_scenario(f"{SCENARIOS}/k5_huil.yaml")
    for drop in (0.0, 0.3):
        ctl = DistributedController(scn, "consensus", schedule="pipelined", drop=drop, bus_seed=1)
        mix = Mixer(scn)
        p = np.array(scn.start, dtype=float)
        for k in range(60):
            uh = scn.human.script.at(k / 50)
            out = ctl.tick(k, k / 50, p, None, uh, mix.reference(mix.nominal(p), uh))
            total = sum(s.Ly for s in ctl.solvers)
            if drop == 0.0:
                assert abs(total) <= 1e-9
            else:
                assert total >= -1e-9
            p = p + out.u / 50


def test_the_schedule_rule():
    scn = load_scenario(f"{SCENARIOS}/k5_huil.yaml")
    assert resolve_schedule(scn, "admm") == "pipelined"
    assert resolve_schedule(scn, "consensus") == "pipelined"
    assert resolve_schedule(scn, "dual") == "pipelined"
    assert resolve_schedule(scn, "dual", "lockstep") == "lockstep"
    assert resolve_schedule(scn, "admm", iterations=5) == "lockstep", "K rounds mean lockstep"
    assert resolve_schedule(scn, "admm", "lockstep") == "lockstep"
    with pytest.raises(UsageError, match="lockstep"):
        resolve_schedule(scn, "admm", "pipelined", iterations=5)
    with pytest.raises(UsageError, match="schedule"):
        resolve_schedule(scn, "admm", "sideways")


def _shipped():
    from pathlib import Path

    return sorted(Path(SCENARIOS).glob("*.yaml"))


# Known failures: none since the sampled-data rows (the 21-robot tree used to dip under the
# zero-order hold with admm and dual; docs/distributed.md, 'Schedules').
KNOWN: dict[tuple[str, str], str] = {}


@pytest.mark.parametrize(
    "path, method",
    [
        pytest.param(p, m, marks=pytest.mark.xfail(strict=True, reason=KNOWN[(p.stem, m)]))
        if (p.stem, m) in KNOWN
        else (p, m)
        for p in _shipped()
        for m in ("admm", "dual")
    ],
    ids=lambda v: getattr(v, "stem", v),
)
def test_every_shipped_scenario_runs_violation_free_on_the_pipelined_schedule(path, method):
    """Every failure that is known is listed (strict: the test fails the day it passes)."""
    rec = simulate(load_scenario(path), method=method, schedule="pipelined", progress=False)
    assert rec.verdict().violations == 0


def test_a_row_far_outside_is_the_cheapest_to_fall_short_of():
    """The relaxation's price per row: highest at the boundary (either side), lowest far away
    on either side; a row still being pulled in from h = -86 is cheaper to slow down than a
    counted one at h = 0.21 (the tree's case below)."""
    from cbfmix.core.distributed.edge import H_PRICE_FLOOR, HANDOVER_PRICE, handover_price

    p = handover_price([-86.0, -1.0, -1e-3, 0.0, 1e-3, 0.21, 5.0])
    assert p[0] < p[5] < p[3] and p[1] < p[5]
    assert p[2] == p[3] == p[4] == HANDOVER_PRICE / H_PRICE_FLOOR
    np.testing.assert_allclose(p[[0, 6]], HANDOVER_PRICE / np.array([86.0, 5.0]))


@pytest.mark.parametrize("method", ["admm", "dual"])
@pytest.mark.parametrize(("drop", "delay"), [(0.3, 0.0), (0.0, 0.5)])
def test_the_tree_pulled_in_under_lossy_links_keeps_its_counted_rows(method, drop, delay):
    """S13b's pull-in (CM rows from h = -193; each counted once it reaches h >= 0) under 30 %
    message loss or half the messages a tick late: robots in the line between a row far
    outside and a counted one are boxed in (UNCERTIFIED). Priced by 1 / max(h, floor) the
    relaxation gave up the counted row (admm, loss: 6 violating ticks, cm:4-5 to -0.088 at
    t = 1.1 s); priced by 1 / |h| it slows the pull-in instead."""
    scn = load_scenario(f"{SCENARIOS}/s13b_k21_tree.yaml")
    rec = simulate(
        scn, method=method, schedule="pipelined", duration=4.0, progress=False,
        drop=drop, delay=delay,
    )  # fmt: skip
    assert rec.verdict().violations == 0
    assert (rec.status == Status.UNCERTIFIED).sum() > 0, "the test no longer boxes anyone in"


def test_an_empty_certified_polygon_is_empty_for_piqp_and_the_enumeration_too(monkeypatch):
    """With a speed box the certified QP's feasibility is decided by the exact polygon alone
    (PipelinedEdge._exact): on the sets it found empty in a seeded run of S8 (a robot pushed
    by the extra agent: many capped QPs infeasible) PIQP at its tolerance and the 2-D
    enumeration, which the chain used to ask next, find no point either."""
    from cbfmix.core.distributed.edge import exact_2d
    from cbfmix.core.distributed.localqp import LocalQP
    from cbfmix.core.distributed.pipelined import PipelinedEdge

    empty = []
    exact = PipelinedEdge._exact

    def spy(self, q, rows, fams):
        got = exact(self, q, rows, fams)
        if got[0] is None:
            empty.append((np.array(q), list(rows), list(fams), self.vmax))
        return got

    monkeypatch.setattr(PipelinedEdge, "_exact", spy)
    scn = load_scenario(f"{SCENARIOS}/s8_sml_k5_extra.yaml")
    simulate(scn, method="admm", duration=3.0, seed=2, progress=False)
    assert len(empty) > 50  # the run exercises the path
    for q, rows, fams, vmax in empty:
        G = np.array([r[:2] for r in rows], dtype=float)
        b = np.array([r[2] for r in rows], dtype=float)
        assert exact_2d(q, G, b, vmax) is None
        sol = LocalQP(vmax).solve(q, G, b, np.array(fams), duals=True)  # PIQP itself
        assert sol.status != Status.OK


# --- shortfalls absorbed while a CM row is pulled in -----------------------------------------


class _Row:
    def __init__(self, family, h):
        self.family, self.h = family, h


@settings(max_examples=300, deadline=None)
@given(
    cs=st.lists(st.floats(-50, 50), min_size=2, max_size=2),
    d=st.lists(st.floats(-5, 60), min_size=2, max_size=2),
    recovering=st.booleans(),
)
def test_absorbing_a_shortfall_only_ever_shrinks_a_share_and_keeps_a_recovering_interval(
    cs, d, recovering
):
    from cbfmix.core.distributed.budgets import absorb

    rows = [_Row(bar.CM, -30.0), _Row(bar.OA, 40.0)]
    out = absorb(rows, cs, d, recovering=recovering)
    for c, x, o in zip(cs, d, out, strict=True):
        assert o <= c + 1e-12  # never more than the split gave: the shares still add up
        assert o >= c - max(0.0, x) - 1e-12  # never more absorbed than reported
    if not recovering or cs[0] + cs[1] < 0.0:
        assert out == [c - max(0.0, x) for c, x in zip(cs, d, strict=True)]
    else:
        assert out[0] + out[1] >= -1e-9 * (1 + abs(cs[0]) + abs(cs[1]))  # the interval stays


def test_a_recovering_cm_row_gives_back_first():
    from cbfmix.core.distributed.budgets import absorb

    rows = [_Row(bar.CM, -30.0), _Row(bar.OA, 40.0)]
    # interval -c_cm <= g.u <= c_oa: [4, 6] before; the partner fell short by 5 on OA, 1 on CM
    assert absorb(rows, [-4.0, 6.0], [1.0, 5.0]) == [-5.0, 1.0]  # not recovering: all of it
    got = absorb(rows, [-4.0, 6.0], [1.0, 5.0], recovering=True)
    assert got == pytest.approx([-4.0, 4.0])  # CM gives its 1 back, OA keeps 2 of its 5
    assert absorb(rows, [-4.0, 6.0], [0.0, 1.0], recovering=True) == [-4.0, 5.0]  # fits


@pytest.mark.parametrize("method", ["admm", "dual"])
def test_the_tree_pull_in_is_certified_on_most_robot_ticks(method, monkeypatch):
    """S13b's first 7 s, lossless: every CM row starts far outside its safe set (h down to
    -193) and its OA row on the same edge caps how fast the pair may close, so each robot's
    share of the two leaves it a narrow interval. Absorbing a partner's shortfall in full
    emptied it, the robot fell short in turn, and the shortfall went back and forth: 66 % /
    59 % OK robot-ticks (admm / dual), 2160 / 2752 uncertified. Stopping where the interval
    closes while the CM row is still being pulled in (budgets.absorb): 91 % OK."""
    from cbfmix.core.distributed import budgets

    scn = load_scenario(f"{SCENARIOS}/s13b_k21_tree.yaml")
    rec = simulate(scn, method=method, duration=7, progress=False)
    assert rec.summary()["violations"] == 0
    assert (rec.status == Status.OK).mean() >= 0.85
    assert (rec.status == Status.UNCERTIFIED).sum() <= 800
    monkeypatch.setattr(
        budgets, "absorb", lambda rows, cs, d, recovering=False: [
            c - max(0.0, x) for c, x in zip(cs, d, strict=True)
        ],
    )  # fmt: skip
    before = simulate(scn, method=method, duration=7, progress=False)
    assert (before.status == Status.UNCERTIFIED).sum() >= 1500
