"""In-process simulation and run records: the trace/summary contract and the verdict rules."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from cbfmix.sim.plant import Plant

from cbfmix.cli import main
from cbfmix.core.mixer import Mixer
from cbfmix.record import format_summary, load_trace, verdict
from cbfmix.scenario import load_scenario, parse_scenario
from cbfmix.simulate import simulate
from tests.helpers import base_dict

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"


@pytest.fixture(scope="module")
def k5_record():
    return simulate(load_scenario(K5), duration=8.0, progress=False)


def test_trace_arrays_have_the_contract_shapes(k5_record):
    r = k5_record
    T, N, M = 400, 5, len(r.h_names)
    assert r.t.shape == (T,) and r.t[0] == 0.0
    assert r.p.shape == (T, N, 2) and r.yaw.shape == (T, N)
    for a in (r.u, r.u_ref, r.u_nom):
        assert a.shape == (T, N, 2)
    assert r.human.shape == (T, 2) and r.extra_p.shape == (T, 0, 2)
    assert r.h.shape == (T, M) and r.status.shape == (T, N)
    np.testing.assert_allclose(r.p[0], load_scenario(K5).start)
    np.testing.assert_allclose(np.diff(r.t), 1 / 50)


def test_human_blend_and_pure_nominal_are_logged_separately(k5_record):
    r = k5_record
    scn = load_scenario(K5)
    mix = Mixer(scn)
    k = 300  # t = 6 s: the human pushes (0, -1)
    np.testing.assert_allclose(r.human[k], [0, -1])
    np.testing.assert_allclose(r.u_nom[k], mix.nominal(r.p[k]))
    np.testing.assert_allclose(r.u_ref[k, 4], r.u_nom[k, 4] + r.human[k])
    np.testing.assert_allclose(r.u_ref[k, :4], r.u_nom[k, :4])


def test_applied_command_moves_the_plant_exactly(k5_record):
    r = k5_record
    # p' = u with the command held for one control period
    np.testing.assert_allclose(r.p[1:], r.p[:-1] + r.u[:-1] / 50, atol=1e-12)


def test_extra_agents_follow_their_scripts_at_the_sim_rate():
    d = base_dict(1)
    d["formation"] = {"shape": [[0, 0]], "edges": []}
    d["extra_agents"] = [
        {
            "start": [5, 5],
            "radius": 0.5,
            "max_speed": [1, 1],
            "script": [{"t": 0.0125, "v": [1, 0]}],
        }
    ]
    d["sim"]["rate_hz"] = 400  # 8 sim steps per control tick
    scn = parse_scenario(d)
    plant = Plant(scn)
    for _ in range(8):
        plant.step(np.zeros((1, 2)))
    # the leg applies from t = 0.0125 on: steps at 0.0125, ..., 0.0175 (3 of 8)
    assert plant.extra_p[0, 0] == pytest.approx(5 + 3 / 400)


def test_record_files_round_trip_and_are_replaced(tmp_path, k5_record):
    d = tmp_path / "rec"
    k5_record.write(d)
    (d / "trace.npz").write_bytes(b"junk")
    k5_record.write(d)
    tr = load_trace(d)
    for key in (
        "t",
        "p",
        "yaw",
        "u",
        "u_ref",
        "u_nom",
        "human",
        "extra_p",
        "h",
        "h_names",
        "status",
    ):
        assert key in tr
    assert list(tr["h_names"]) == k5_record.h_names
    s = json.loads((d / "summary.json").read_text())
    for key in ("scenario", "method", "steps", "duration_s", "min_h", "violations",
                "filter_active_fraction", "solve_time_us", "fallbacks"):  # fmt: skip
        assert key in s
    assert s["scenario"] == "k5_huil" and s["method"] == "centralized" and s["steps"] == 400
    assert set(s["min_h"]) == {"cm", "oa", "arena"}
    assert set(s["solve_time_us"]) == {"p50", "p99"}


def test_violation_counts_only_after_a_row_was_once_safe():
    t = np.arange(6) * 0.1
    h = np.array(
        [
            [-1.0, 0.5],  # row 0 starts unsafe: not counted
            [-0.5, 0.2],
            [0.0, -0.005],  # row 1 dips within tolerance
            [0.1, -0.02],  # row 1 violated
            [-0.02, 0.3],  # row 0 now armed -> violated
            [0.2, 0.3],
        ]
    )
    v = verdict(h, ["cm:1-2", "oa:1-2"], t, 0.01)
    assert v.violations == 2
    assert v.first_violation_t == pytest.approx(0.3)
    assert v.min_h["cm"] == pytest.approx(-0.02) and v.min_h["oa"] == pytest.approx(-0.02)
    assert sorted(v.violated_rows) == ["cm:1-2", "oa:1-2"]
    never = verdict(np.array([[-1.0], [-0.5]]), ["arena:1:x_max"], t[:2], 0.01)
    assert (
        never.violations == 0
        and never.never_safe == ["arena:1:x_max"]
        and never.min_h["arena"] is None
    )


def test_simulate_cli_writes_record_and_exit_code(tmp_path, capsys):
    rc = main(["simulate", str(K5), "--duration", "2", "--record", str(tmp_path / "r"), "--quiet"])
    assert rc == 0
    assert (tmp_path / "r" / "summary.json").exists() and (tmp_path / "r" / "trace.npz").exists()


def test_simulate_cli_rejects_a_broken_scenario_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(K5.read_text().replace("alpha: 1.0", "alpha: -1.0"))
    rc = main(["simulate", str(bad), "--record", str(tmp_path / "r")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "safety.alpha" in err
    assert not (tmp_path / "r").exists()


def test_a_reader_that_leaves_early_gets_no_traceback():
    """`cbfmix simulate ... | head -1`: the summary is written into a closed pipe. The run
    ends with the shell's SIGPIPE code and no BrokenPipeError traceback."""
    import subprocess
    import sys

    p = subprocess.Popen(
        [sys.executable, "-m", "cbfmix", "simulate", "config/scenarios/k5_huil.yaml",
         "--duration", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    p.stdout.close()  # the reader is gone before the summary is printed
    err = p.stderr.read().decode(errors="replace")
    assert p.wait(120) == 141, err
    assert "Traceback" not in err, err


# ---- commands that reach the robots late (the swarm's timing, in process)

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"


def test_a_late_command_applies_from_its_arrival_to_the_end_of_its_own_period():
    from cbfmix.sim.main import SimNode

    from cbfmix.protocol import CMD_WINDOW_PERIODS
    from cbfmix.simulate import _LateCommands

    scn = load_scenario(SCENARIOS / "k5_huil.yaml")
    assert _LateCommands.WINDOW_PERIODS == CMD_WINDOW_PERIODS == 1.0
    assert SimNode(scn).cmd_max_age == pytest.approx(0.02), "the simulator process's window"
    late = _LateCommands(scn, 0.015, seed=3)
    u0, u1 = np.full((scn.n, 2), 0.1), np.full((scn.n, 2), 0.2)
    late.send(0.0, u0)
    arrive = np.array([m[0] for box in late.pending for m in box])
    assert ((arrive >= 0.0) & (arrive <= 0.015)).all()
    got = late.applied(0.0)
    np.testing.assert_array_equal(got, np.where((arrive <= 1e-9)[:, None], u0, 0.0))
    np.testing.assert_array_equal(late.applied(0.016), u0)  # every one has arrived
    np.testing.assert_array_equal(late.applied(0.0199), u0)  # still its own period
    np.testing.assert_array_equal(late.applied(0.02), 0.0)  # the next period: not an old tick's
    late.send(0.02, u1)
    np.testing.assert_array_equal(late.applied(0.036), u1)
    np.testing.assert_array_equal(late.applied(0.04), 0.0)
    again = _LateCommands(scn, 0.015, seed=3)
    again.send(0.0, u0)
    assert [m[0] for box in again.pending for m in box] == arrive.tolist(), "seeded"


def test_an_older_command_arriving_after_a_newer_one_is_ignored():
    from cbfmix.simulate import _LateCommands

    scn = load_scenario(SCENARIOS / "k5_huil.yaml")
    late = _LateCommands(scn, 0.0, seed=0)
    late.pending = [[(0.025, 0.02, np.array([0.2, 0.0]))] for _ in range(scn.n)]
    late.applied(0.025)
    late.pending = [[(0.03, 0.0, np.array([0.9, 0.0]))] for _ in range(scn.n)]
    np.testing.assert_array_equal(late.applied(0.03)[:, 0], 0.2)


@pytest.mark.parametrize("name", ["k5_huil", "s6_sml_k5_huil", "s8_sml_k5_extra"])
def test_commands_applied_within_a_period_of_their_pose_keep_the_team_safe(name):
    """Latency up to 15 ms (of a 20 ms period; the k5 swarm's p99 is about 10 ms): every
    robot applies zero until its command lands, and no counted row breaks."""
    scn = load_scenario(SCENARIOS / f"{name}.yaml")
    s = simulate(scn, method="admm", duration=10, cmd_latency=0.015, seed=1, progress=False)
    assert s.summary()["violations"] == 0, s.summary()["violated_rows"]


@pytest.mark.parametrize("name", ["s6_sml_k5_huil", "s8_sml_k5_extra", "s13b_k21_tree"])
def test_commands_up_to_five_periods_late_keep_the_team_safe(name):
    """Most commands miss their period altogether (zero for it): no counted row breaks, as
    the swarm must not when it cannot keep up (benchmarks/bench_latency.py up to 100 ms)."""
    scn = load_scenario(SCENARIOS / f"{name}.yaml")
    s = simulate(scn, method="admm", duration=10, cmd_latency=0.1, seed=1, progress=False)
    assert s.summary()["violations"] == 0, s.summary()["violated_rows"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_reaction_time_keeps_the_extra_agent_off_robots_whose_commands_are_late(seed):
    """S11 (centralized): with commands landing up to 20 ms late, the plain extra-agent rows
    break (the robot stands still while the agent comes on); with safety.reaction_time 10 ms
    they hold, and at up to 10 ms (the time the rows are built for) the agent keeps well away.
    The CM rows are not what this covers: the centralized filter has no standstill-safe
    shares, and at 20 ms cm:2-3 breaks either way (docs/safety-filter.md, "Late commands and
    the extra agent")."""
    scn0 = load_scenario(SCENARIOS / "s11_k3_extra.yaml")

    def run(reaction, latency):
        safety = dataclasses.replace(scn0.safety, reaction_time=reaction)
        scn = dataclasses.replace(scn0, safety=safety)
        rec = simulate(scn, method="centralized", duration=20, cmd_latency=latency, seed=seed,
                       progress=False)  # fmt: skip
        return rec.summary()

    plain = run(0.0, 0.02)
    assert "extra:1:2" in plain["violated_rows"] and plain["min_h"]["extra"] < -0.1
    robust = run(0.01, 0.02)
    assert not any(r.startswith("extra:") for r in robust["violated_rows"])
    assert robust["min_h"]["extra"] > 0.0
    within = run(0.01, 0.01)
    assert within["violations"] == 0 and within["min_h"]["extra"] > 0.5


def test_the_shipped_s11_keeps_its_rows_with_commands_up_to_15_ms_late():
    """S11 ships with safety.reaction_time 0.01: pipelined admm with commands landing up to
    15 ms late breaks no row (its standstill-safe shares cover the partners, the margin the
    agent). With the plain rows the same run breaks extra:1:2 (docs/safety-filter.md's table:
    66 ticks over seeds 0-2 at 15 ms)."""
    scn = load_scenario(SCENARIOS / "s11_k3_extra.yaml")
    assert scn.safety.reaction_time == 0.01
    s = simulate(scn, method="admm", duration=20, cmd_latency=0.015, seed=1, progress=False)
    assert s.summary()["violations"] == 0, s.summary()["violated_rows"]
    plain = dataclasses.replace(scn, safety=dataclasses.replace(scn.safety, reaction_time=0.0))
    s = simulate(plain, method="admm", duration=20, cmd_latency=0.015, seed=1, progress=False)
    assert any(r.startswith("extra:") for r in s.summary()["violated_rows"])


@pytest.mark.parametrize("method", ["admm", "dual"])
def test_cornered_robots_give_up_the_reaction_margin_before_the_wall(method):
    """S11, pipelined, reaction time 10 ms, commands up to 10 ms late (seed 1): robots the
    agent corners at the x_min wall have no command that keeps the margin. They keep the wall
    and the plain extra-agent row instead (``reaction_dropped``); giving up anything else
    first drove them through the wall and away from their partners (612 / 628 violating ticks
    over seeds 0-2, arena:2:x_min and cm:2-3, before the fallback)."""
    scn0 = load_scenario(SCENARIOS / "s11_k3_extra.yaml")
    scn = dataclasses.replace(scn0, safety=dataclasses.replace(scn0.safety, reaction_time=0.01))
    s = simulate(scn, method=method, duration=20, cmd_latency=0.01, seed=1, progress=False)
    summary = s.summary()
    assert summary["violations"] == 0, summary["violated_rows"]
    assert summary["reaction_dropped_robot_ticks"] > 0  # the fallback is what made it safe
    assert "reaction margin dropped" in format_summary(summary)


def test_the_team_filter_gives_up_the_reaction_margin_before_the_wall():
    """S11, centralized, a reaction time just below one period (19.9 ms: a 200x faster
    escape): relaxing the rows with the margin kept it by leaving through the x_min wall (185
    violating ticks); the margin now gives way first, for the robots that need it."""
    scn0 = load_scenario(SCENARIOS / "s11_k3_extra.yaml")
    scn = dataclasses.replace(scn0, safety=dataclasses.replace(scn0.safety, reaction_time=0.0199))
    summary = simulate(scn, method="centralized", duration=20, seed=0, progress=False).summary()
    assert summary["violations"] == 0, summary["violated_rows"]
    assert 0 < summary["reaction_dropped_robot_ticks"] < 3 * 1000


def test_commands_landing_up_to_two_periods_late_keep_the_team_safe():
    """K5 HuIL at 39 ms (the hosted tree swarm's pose-to-command): its hub starts on cm:2-3's
    boundary with far neighbours to pull in and has no standstill-safe command; it counts on
    robot 3 for the least room it must. With the two-period hold and whole-share trust this
    run had 13 violating ticks, with the cut and whole-share trust 18."""
    scn = load_scenario(SCENARIOS / "k5_huil.yaml")
    s = simulate(scn, method="admm", duration=20, cmd_latency=0.039, seed=1, progress=False)
    assert s.summary()["violations"] == 0, s.summary()["violated_rows"]


def test_the_tree_with_commands_up_to_two_periods_late_breaks_no_row_by_much():
    """The 21-robot tree at 39 ms while the human drags its arm: about half the commands miss
    their period, and robots count on partners whose commands do not land (the known limit,
    docs/distributed.md, "Command latency"). Relaxing the shares as split, line robots chased
    such partners (cm:20-21, 22 violating ticks over seeds 1 and 2); relaxing the cut shares,
    capped by each row's room, seeds 0-2 had one tick left. Since a shortfall is no longer
    absorbed past the interval a pulled-in edge leaves (budgets.absorb: 4x fewer uncertified
    robot-ticks here), seed 0 has 6 ticks on cm:20-21 at t = 14.1 s (min h -0.027) and
    seeds 1-2 none; over seeds 3-12 the same code has 16 ticks (worst -0.087) where the code
    before had 24 (worst -0.25): which seed breaks moved, not how much."""
    scn = load_scenario(SCENARIOS / "s13b_k21_tree.yaml")
    kw = dict(method="admm", duration=20, cmd_latency=0.039, progress=False)
    got = [simulate(scn, seed=s, **kw).summary() for s in (0, 1, 2)]
    assert sum(s["violations"] for s in got) <= 6, [s["violated_rows"] for s in got]
    assert min(s["min_h"]["cm"] for s in got) >= -0.03


def test_the_tree_without_the_standstill_cut_keeps_its_rows_when_caps_conflict():
    """Dual on the lossless tree with ``standstill: false``: where the split asks a line robot
    for more of one row than the box leaves with its neighbour row, the relaxation's caps
    cannot all hold. Keeping the demanding row's cap gave up the neighbour row (cm:1-2 from
    h = 0.35 to -0.01 in one tick, 26 violating ticks); falling back to the plain relaxation
    there keeps both."""
    scn = load_scenario(SCENARIOS / "s13b_k21_tree.yaml")
    s = simulate(scn, method="dual", duration=20, standstill=False, progress=False).summary()
    assert s["violations"] == 0, s["violated_rows"]


@pytest.mark.xfail(
    strict=True,
    reason="known limit (docs/distributed.md, 'Command latency'): K5 HuIL's hub starts with no"
    " standstill-safe command and counts on robot 3, whose commands miss most periods at 100 ms",
)
def test_commands_landing_up_to_five_periods_late_keep_k5_safe():
    scn = load_scenario(SCENARIOS / "k5_huil.yaml")
    s = simulate(scn, method="admm", duration=20, cmd_latency=0.1, seed=1, progress=False)
    assert s.summary()["violations"] == 0


def test_simulate_says_when_its_command_latency_is_beyond_the_reaction_time(tmp_path, capsys):
    """A careless --cmd-latency beyond safety.reaction_time runs (the latency benchmark does it
    on purpose) but says, in one line, that the extra-agent rows no longer cover it; within the
    time, or with no extra agent, nothing is said."""
    import yaml

    s11 = ROOT / "config" / "scenarios" / "s11_k3_extra.yaml"  # reaction_time 0.01
    plain = yaml.safe_load(s11.read_text())
    plain["safety"]["reaction_time"] = 0.0
    (tmp_path / "plain.yaml").write_text(yaml.safe_dump(plain))
    run = ["simulate", "--duration", "0.1", "--quiet"]
    for path, latency, noted in [
        (tmp_path / "plain.yaml", "0.005", True),
        (s11, "0.01", False),
        (s11, "0.015", True),
        (K5, "0.015", False),
    ]:
        assert main([*run, str(path), "--cmd-latency", latency]) == 0
        err = capsys.readouterr().err
        notes = [ln for ln in err.splitlines() if "note: --cmd-latency" in ln]
        assert len(notes) == int(noted), (path.name, latency, err)
        if noted:
            assert "beyond safety.reaction_time" in notes[0]
