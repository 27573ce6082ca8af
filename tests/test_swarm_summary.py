"""The swarm's record, summary and verdict text from collected records built by hand.

No process, no Zenoh: :class:`cbfmix.swarm.Collected` is filled with the typed records the
collector makes (:class:`~cbfmix.swarm.Truth`, :class:`~cbfmix.swarm.Command`,
:class:`~cbfmix.swarm.Telemetry`, :class:`~cbfmix.swarm.HumanCommand`), and the pure functions
of :mod:`cbfmix.swarm.summary` are checked on them: missing commands, truth gaps, stalls,
violations, latency, the human operator, the exit code and the text.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from cbfmix.core.status import Status
from cbfmix.record import exit_code
from cbfmix.scenario import load_scenario
from cbfmix.swarm import (
    Collected,
    Command,
    HumanCommand,
    Telemetry,
    Truth,
    build_record,
    cpu_per_tick,
    exit_status,
    format_swarm,
    human_summary,
    timing_summary,
    trust_summary,
)
from cbfmix.swarm.progress import StatusLine, progress_enabled, startup_line

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"


@pytest.fixture(scope="module")
def scn():
    return load_scenario(K5)


def collected(scn, ticks: int, *, skip=(), no_truth=(), moved=None) -> Collected:
    """A run of ``ticks`` control ticks: truth at every tick's sim step (not at ticks in
    ``no_truth``; ``moved(k, p)`` changes the positions), a command and its report from every
    robot (not for the (robot, tick) pairs in ``skip``), received 5 ms after the pose."""
    d = Collected()
    sub, n = scn.substeps, scn.n
    for k in range(ticks):
        if k in no_truth:
            continue
        p = np.array(scn.start, dtype=float) + 0.001 * k
        if moved is not None:
            p = moved(k, p)
        wall = 100.0 + k / scn.control.rate_hz
        d.truth[k * sub] = Truth(k * sub, p, np.zeros(n), np.zeros((0, 2)), wall, wall + 0.001)
        for rid in range(1, n + 1):
            if (rid, k) in skip:
                continue
            d.cmd[(rid, k)] = Command(0.01 * rid, -0.01 * rid, 0, wall + 0.005, wall)
            d.tel[(rid, k)] = Telemetry(
                status=0,
                iterations=3,
                step_us=1500.0,
                u=[0.01 * rid, -0.01 * rid],
                u_ref=[0.02, 0.0],
                compute_us=80.0 + rid,
                missing=[],
                pose_age_us=400.0,
                pose_lag_us=250.0,
                recv=wall + 0.005,
            )
    return d


def test_a_complete_run_is_safe_with_every_array_filled(scn):
    d = collected(scn, 6)
    rec = build_record(scn, "admm", d, 6)
    assert rec.steps == 6 and rec.p.shape == (6, scn.n, 2)
    np.testing.assert_allclose(rec.p[3], np.array(scn.start) + 0.003)
    np.testing.assert_allclose(rec.u[2, 1], [0.02, -0.02])
    np.testing.assert_allclose(rec.u_ref[0, 0], [0.02, 0.0])
    assert rec.extra_arrays["cmd_received"].all() and not rec.extra_arrays["truth_gap"].any()
    np.testing.assert_allclose(rec.extra_arrays["pose_to_cmd_ms"], 5.0, atol=1e-6)
    np.testing.assert_allclose(rec.extra_arrays["truth_wall"][1], 100.0 + 1 / 50)
    np.testing.assert_allclose(rec.solve_time_s, (80.0 + scn.n) * 1e-6)  # the slowest robot
    s = rec.summary()
    assert s["missing_commands"] == 0 and s["truth_gaps"] == 0
    assert s["iterations"] == {"p50": 3.0, "max": 3}
    assert s["statuses"] == {"OK": 6 * scn.n}
    assert s["verdict"] == "SAFE" and exit_code(s) == 0


def test_a_missing_command_is_stopped_and_counted_and_its_report_still_used(scn):
    d = collected(scn, 4, skip={(2, 1), (3, 2)})
    d.tel[(3, 2)] = Telemetry(status=int(Status.DEGRADED), iterations=2, step_us=900.0,
                              u=[0.5, 0.25], u_ref=[0.1, 0.1])  # fmt: skip
    rec = build_record(scn, "admm", d, 4)
    have = rec.extra_arrays["cmd_received"]
    assert not have[1, 1] and not have[2, 2] and have.sum() == 4 * scn.n - 2
    assert rec.status[1, 1] == int(Status.STOPPED) and rec.u[1, 1].tolist() == [0.0, 0.0]
    # only the report came: its command and status are the robot's, still not "received"
    assert rec.status[2, 2] == int(Status.DEGRADED) and rec.u[2, 2].tolist() == [0.5, 0.25]
    assert rec.extra_arrays["iterations"][2, 2] == 2
    assert np.isnan(rec.extra_arrays["pose_to_cmd_ms"][1, 1])
    s = rec.summary()
    assert s["missing_commands"] == 2 and s["stall"]["uncommanded_robot_ticks"] == 2
    assert s["verdict"] == "SAFE"
    text = format_swarm({**s, "processes": {"router": 1, "agent": list(range(scn.n))}})
    assert "missing commands: 2 (10.0 %, counted as STOPPED)" in text


def test_a_dropped_truth_holds_the_previous_positions_and_the_record_ends_at_the_last(scn):
    d = collected(scn, 6, no_truth={2, 5})
    rec = build_record(scn, "admm", d, 10)
    assert rec.steps == 5, "tick 5 has no truth: the record ends after tick 4"
    gap = rec.extra_arrays["truth_gap"]
    assert gap.tolist() == [False, False, True, False, False]
    np.testing.assert_array_equal(rec.p[2], rec.p[1])
    assert np.isnan(rec.extra_arrays["truth_wall"][2])
    assert rec.summary()["truth_gaps"] == 1
    assert build_record(scn, "admm", d, 3).steps == 2, "ticks caps the record"


def test_a_slice_starting_on_a_gap_holds_the_truth_before_it(scn):
    d = collected(scn, 6, no_truth={3})
    part = build_record(scn, "admm", d, 6, start=3)
    assert part.steps == 3 and part.t[0] == pytest.approx(3 / 50)
    np.testing.assert_array_equal(part.p[0], d.truth[2 * scn.substeps].p)
    assert part.extra_arrays["truth_gap"].tolist() == [True, False, False]


def test_a_robot_without_commands_for_seconds_makes_the_run_stalled(scn):
    rate = int(scn.control.rate_hz)
    T = 3 * rate
    quiet = {(4, k) for k in range(rate // 2, 2 * rate)}  # 1.5 s without robot 4's commands
    s = build_record(scn, "admm", collected(scn, T, skip=quiet), T).summary()
    assert s["stall"]["stalled"] and s["stall"]["robots_over_gap"] == [4]
    assert s["verdict"] == "STALLED"
    assert exit_status(s, stop_reason="done", failure=None) == 4


def test_two_robots_on_top_of_each_other_are_a_violation_from_that_tick(scn):
    def moved(k, p):
        if k >= 4:
            p[1] = p[0]  # robot 2 onto robot 1 from tick 4 on
        return p

    T = 8
    rec = build_record(scn, "admm", collected(scn, T, moved=moved), T)
    s = rec.summary()
    assert s["violations"] == T - 4 and s["first_violation_t"] == pytest.approx(4 / 50)
    assert "oa:1-2" in s["violated_rows"]
    assert s["verdict"] == "VIOLATED" and exit_status(s, stop_reason="done", failure=None) == 1
    oa = rec.h_names.index("oa:1-2")
    assert rec.h[4, oa] < -scn.safety.tolerance < 0 < rec.h[3, oa]


def test_the_exit_status_puts_an_interruption_and_a_failure_before_the_verdict(scn):
    s = build_record(scn, "admm", collected(scn, 3), 3).summary()
    assert exit_status(s, stop_reason="done", failure=None) == 0
    assert exit_status(s, stop_reason="failure", failure={"message": "x"}) == 3
    assert exit_status(s, stop_reason="interrupted", failure={"message": "x"}) == 130


def test_moving_fraction_is_the_share_of_a_ticks_sim_steps_with_a_nonzero_command(scn):
    d = collected(scn, 3)
    d.moving[1] = (4, np.array([4, 3, 0, 4, 1]))  # robot 2's command came one step late, ...
    rec = build_record(scn, "admm", d, 3)
    mf = rec.extra_arrays["moving_fraction"]
    np.testing.assert_allclose(mf[1], [1.0, 0.75, 0.0, 1.0, 0.25])
    assert np.isnan(mf[0]).all() and np.isnan(mf[2]).all()  # no truth with applied speeds


def test_commands_that_count_on_partners_are_counted_from_the_reports(scn):
    d = collected(scn, 4)
    for key in ((2, 1), (2, 2), (4, 3)):
        d.tel[key] = d.tel[key]._replace(trusting=True)
    rec = build_record(scn, "admm", d, 4)
    assert np.argwhere(rec.extra_arrays["trusting"]).tolist() == [[1, 1], [2, 1], [3, 3]]
    s = rec.summary()
    assert s["trusting_robot_ticks"] == 3 and s["trusting_fraction"] == 3 / (4 * scn.n)
    assert build_record(scn, "admm", collected(scn, 4), 4).summary()["trusting_robot_ticks"] == 0
    from cbfmix.swarm.collect import report_of

    m = {"status": 0, "iterations": 1, "vx": 0.1, "vy": 0.0, "u_ref": [0.1, 0.0]}
    assert report_of({**m, "trusting": True, "pose_lag_us": 250.0}, 1.0).trusting
    assert report_of({**m, "pose_lag_us": 250.0}, 1.0).pose_lag_us == 250.0
    assert not report_of({**m, "trusting": 1}, 1.0).trusting  # only a msgpack true counts


def test_commands_without_the_reaction_margin_are_counted_from_the_reports(scn):
    """With safety.reaction_time set, the reports' ``reaction_dropped`` (a robot kept only the
    plain extra-agent rows) become the record's array and the summary's count; only a msgpack
    true counts, and without a reaction time there is no such array."""
    from cbfmix.swarm.collect import report_of

    timed = dataclasses.replace(scn, safety=dataclasses.replace(scn.safety, reaction_time=0.01))
    d = collected(timed, 4)
    for key in ((1, 2), (3, 2)):  # (robot, tick): robots 1 and 3 at tick 2
        d.tel[key] = d.tel[key]._replace(reaction_dropped=True)
    rec = build_record(timed, "admm", d, 4)
    assert np.argwhere(rec.extra_arrays["reaction_dropped"]).tolist() == [[2, 0], [2, 2]]
    assert rec.summary()["reaction_dropped_robot_ticks"] == 2
    assert "reaction_dropped" not in build_record(scn, "admm", collected(scn, 4), 4).extra_arrays
    m = {"status": 0, "iterations": 1, "vx": 0.1, "vy": 0.0, "u_ref": [0.1, 0.0]}
    assert report_of({**m, "reaction_dropped": True}, 1.0).reaction_dropped
    assert not report_of({**m, "reaction_dropped": "yes"}, 1.0).reaction_dropped


def test_timing_counts_the_commands_received_inside_the_wall_window(scn):
    d = collected(scn, 10)
    wall0, wall1 = 100.0, 100.0 + 4.5 / 50  # ticks 0..4 received inside (at wall + 5 ms)
    t = timing_summary(scn, d, 10, wall0, wall1)
    assert t["control_rate_hz"]["min"] == pytest.approx(5 / (wall1 - wall0))
    assert t["latency_ms"]["pose_to_cmd"]["samples"] == 10 * scn.n
    assert t["latency_ms"]["pose_to_cmd"]["p50"] == pytest.approx(5.0)
    assert t["latency_ms"]["pose_to_cmd_at_agent"]["p50"] == pytest.approx(0.4)
    assert t["latency_ms"]["pose_delivery"]["p50"] == pytest.approx(0.25)
    text = format_swarm({**t, "processes": {"router": 1, "agent": list(range(scn.n))}})
    assert "of which the pose's delivery (published -> received): p50 0.25 ms" in text
    assert t["tick_time_ms"]["p99"] == pytest.approx(1.5)
    assert [a["id"] for a in t["per_agent"]] == list(range(1, scn.n + 1))
    assert timing_summary(scn, d, 10, None, None)["control_rate_hz"]["min"] is None


def test_commands_later_than_one_period_are_counted_and_the_summary_says_so(scn):
    d = collected(scn, 10)
    for k in (3, 4):  # robot 2's commands of two ticks arrive 25 ms after their pose (> 20 ms)
        c = d.cmd[(2, k)]
        d.cmd[(2, k)] = Command(c.vx, c.vy, c.status, c.pose_wall + 0.025, c.pose_wall)
    t = timing_summary(scn, d, 10, 100.0, 100.2)
    assert t["latency_ms"]["pose_to_cmd"]["over_one_period"] == 2
    text = format_swarm({**t, "processes": {"agent": [1]}, "steps": 10})
    assert "2 commands (4.0 %) arrived more than one control period after their pose" in text
    on_time = timing_summary(scn, collected(scn, 10), 10, 100.0, 100.2)
    assert on_time["latency_ms"]["pose_to_cmd"]["over_one_period"] == 0
    assert "control period" not in format_swarm({**on_time, "processes": {"agent": [1]}})


def test_the_summary_says_where_the_machines_cpu_went_per_tick():
    """Each process's CPU share over the run times one tick's wall time: 50 % of a core over
    ticks of 20 ms is 10 ms a tick; agent processes are summed and shared by their robots
    (one process may host several), the others listed largest first."""
    res = {"agent-1": {"cpu_percent": 10.0}, "agents-2-3": {"cpu_percent": 20.0},
           "sim": {"cpu_percent": 5.0}, "launcher": {"cpu_percent": 50.0},
           "router": {"cpu_percent": None}}  # fmt: skip
    cpu = cpu_per_tick(res, steps=500, wall_s=10.0, robots=3, cores=2)
    assert cpu["tick_ms"] == pytest.approx(20.0)
    assert cpu["agents"] == pytest.approx(6.0) and cpu["agent_per_robot"] == pytest.approx(2.0)
    assert list(cpu["others"]) == ["launcher", "sim"]  # no figure, no entry
    assert cpu["others"]["launcher"] == pytest.approx(10.0) and cpu["total"] == pytest.approx(17.0)
    text = format_swarm({"cpu_ms_per_tick": cpu, "processes": {"agent": [1]}})
    assert "CPU per control tick: agents 2.00 ms per robot (6.0 ms)" in text
    assert "(launcher 10.00, sim 1.00); together 17.0 ms of the 40 ms 2 cores give a tick" in text
    for bad in ({}, {"sim": {}}):
        assert cpu_per_tick(bad, steps=500, wall_s=10.0, robots=3, cores=2) is None
    assert cpu_per_tick(res, steps=0, wall_s=10.0, robots=3, cores=2) is None
    assert cpu_per_tick(res, steps=500, wall_s=None, robots=3, cores=2) is None
    assert "CPU per control tick" not in format_swarm({"processes": {"agent": [1]}})


def test_the_human_commands_are_held_until_the_next_and_summarised(scn):
    d = collected(scn, 6)
    d.human = [HumanCommand(0.05, 0.3, 0.0), HumanCommand(0.0, 0.1, 0.2)]  # out of order
    rec = build_record(scn, "admm", d, 6)
    np.testing.assert_allclose(rec.human[:, 0], [0.1, 0.1, 0.1, 0.3, 0.3, 0.3])
    h = human_summary(d.human, left=None, alive_at_end={"operator/0"})
    assert h == {"commands": 2, "first_t": 0.0, "last_t": 0.05, "longest_gap_s": 0.05,
                 "left": False, "left_after_s": None}  # fmt: skip
    assert human_summary([], left=None, alive_at_end={"sim/0"})["left"], "its token was gone"
    gone = human_summary(d.human, left={"after_s": 2.5}, alive_at_end=set())
    assert gone["left"] and gone["left_after_s"] == 2.5
    trust = trust_summary(d, "zid", gone)
    assert trust["human"] is gone and trust["truth_source"] == "zid"
    assert trust["untrusted_truth"] == {} and trust["launcher_refused"] == {}


def test_a_command_knows_its_latency():
    assert Command(0.0, 0.0, 0, 10.25, 10.0).latency_ms == pytest.approx(250.0)
    assert Command(0.0, 0.0, 0, 10.25).latency_ms is None


def test_every_name_the_old_module_had_is_still_importable_from_cbfmix_swarm():
    import cbfmix.swarm as swarm

    old = """EXIT_OK EXIT_UNSAFE EXIT_USAGE EXIT_PROCESS EXIT_INTERRUPTED EXIT_STALLED
    EXIT_UNTRUSTED DEFAULT_STARTUP_TIMEOUT ROUTER_TIMEOUT TERM_GRACE ROUTER_GRACE TICK0_WAIT
    TICK0_AFTER_CLOCK STALL_TIMEOUT FINAL_WAIT LOG_TAIL PEER_MAX_AGENTS LEASE_MS CLIENT_JSON5
    LOOP_SLEEP TRUTH_WALL_FUTURE TRUTH_WALL_LATE STAMP_EPS CLOCK_AHEAD_S JOURNAL_LAG_S
    CMD_TIMEOUT_PERIODS TELEMETRY_EVERY UNTRUSTED_DETAILS DEGRADED_HINT add_arguments Child
    Collected TruthCheck Collector build_record command_summary timing_summary format_swarm
    SwarmError Launcher run""".split()
    assert [n for n in old if not hasattr(swarm, n)] == []
    assert sorted(swarm.__all__) == sorted(set(swarm.__all__))
    assert all(hasattr(swarm, n) for n in swarm.__all__)


# ------------------------------------------------------------------ start-up progress


def test_the_startup_line_names_who_is_awaited_and_fits_the_terminal():
    line = startup_line(14, 25, ["agent/3", "agent/9"], 12.34, width=80)
    assert line == "cbfmix swarm [ 12.3 s]: up 14/25: waiting for agent/3, agent/9"
    many = [f"agent/{i}" for i in range(1, 40)]
    line = startup_line(2, 43, many, 1.0, width=80)
    assert len(line) <= 79 and line.endswith(", ...")
    assert line.startswith("cbfmix swarm [  1.0 s]: up 2/43: waiting for agent/1, agent/2, ")
    names = line.split("waiting for ")[1].removesuffix(", ...").split(", ")
    assert names == many[: len(names)] and len(names) < len(many)
    assert startup_line(25, 25, [], 3.0) == "cbfmix swarm [  3.0 s]: up 25/25"
    tiny = startup_line(0, 25, ["router/0", "sim/0"], 0.0, width=10)
    assert tiny == "cbfmix sw", "never longer than the terminal: it would wrap"


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_line_is_only_on_a_terminal_and_never_with_quiet():
    assert progress_enabled(FakeTty(), quiet=False)
    assert not progress_enabled(FakeTty(), quiet=True)
    assert not progress_enabled(io.StringIO(), quiet=False)
    closed = io.StringIO()
    closed.close()
    assert not progress_enabled(closed, quiet=False)
    assert not progress_enabled(object(), quiet=False)


def test_a_status_line_redraws_in_place_and_clears():
    out = FakeTty()
    line = StatusLine(out, enabled=True)
    line.show("up 1/3")
    line.show("up 1/3")  # unchanged: not written again
    line.show("up 2/3")
    line.clear()
    line.clear()
    assert out.getvalue() == "\rup 1/3\x1b[K\rup 2/3\x1b[K\r\x1b[K"
    off = io.StringIO()
    StatusLine(off, enabled=False).show("up 1/3")
    assert off.getvalue() == ""


class GrowingAlive:
    """A collector whose liveliness tokens come up one per look."""

    def __init__(self, tokens: list[str]):
        self.tokens, self.looks = tokens, 0

    def ever_alive(self) -> set[str]:
        self.looks += 1
        return set(self.tokens[: self.looks - 1])


def _launcher(tmp_path, monkeypatch, stderr, *extra: str):
    import argparse

    from cbfmix import swarm

    monkeypatch.setattr("sys.stderr", stderr)
    p = argparse.ArgumentParser()
    swarm.add_arguments(p)
    args = p.parse_args([str(K5), "--log-dir", str(tmp_path), "--insecure", *extra])
    la = swarm.Launcher(args)
    la.children = [
        swarm.Child(n, k, i, [], tmp_path / f"{n}.log")
        for n, k, i in (("router", "router", 0), ("sim", "sim", 0), ("agent-1", "agent", 1))
    ]
    return la


def test_on_a_terminal_the_launcher_shows_who_is_up_while_it_waits(tmp_path, monkeypatch):
    tty = FakeTty()
    la = _launcher(tmp_path, monkeypatch, tty)
    assert la.progress.enabled
    la._wait_alive(GrowingAlive(["router/0", "sim/0", "agent/1"]), la.children, 30.0)
    out = tty.getvalue()
    for want in (
        "up 0/3: waiting for router/0, sim/0, agent/1",
        "up 1/3: waiting for sim/0, agent/1",
        "up 2/3: waiting for agent/1",
    ):
        assert want in out, out
    la.say("all 3 processes live")
    assert "\r\x1b[Kcbfmix swarm [" in tty.getvalue(), "the line is cleared before a message"


@pytest.mark.parametrize("extra", [(), ("--quiet",)])
def test_off_a_terminal_or_quiet_the_wait_prints_nothing_new(tmp_path, monkeypatch, extra):
    out = FakeTty() if extra else io.StringIO()
    la = _launcher(tmp_path, monkeypatch, out, *extra)
    assert not la.progress.enabled
    la._wait_alive(GrowingAlive(["router/0", "sim/0", "agent/1"]), la.children, 30.0)
    assert out.getvalue() == ""


_HUNG_ONCE = """
import os, sys, time
marker, left = sys.argv[1], int(sys.argv[2])
n = int(open(marker).read()) if os.path.exists(marker) else 0
open(marker, "w").write(str(n + 1))
print(f"attempt {n + 1}", flush=True)
if n < left:
    sys.exit(75)  # as cbfmix.transport.declaring exits when the declarations hung
time.sleep(60)
"""


def _exited(c, timeout: float = 30.0) -> int:
    import time

    end = time.monotonic() + timeout
    while c.poll() is None and time.monotonic() < end:
        time.sleep(0.02)
    return c.poll()


@pytest.mark.parametrize("hangs", [1, 2, 3])
def test_a_child_whose_declarations_hung_is_started_again_at_most_twice(
    tmp_path, monkeypatch, hangs
):
    """Exit 75 at start-up (cbfmix.transport.declaring) starts the child again, its log kept
    and appended; a third hang is the run's failure, like any other exit at start-up."""
    import os
    import sys
    import time

    from cbfmix.swarm.config import HUNG_RESTARTS

    la = _launcher(tmp_path, monkeypatch, io.StringIO(), "--quiet")
    la.env = dict(os.environ)
    c = la.children[2]
    c.command = (sys.executable, "-c", _HUNG_ONCE)
    c.argv = [str(tmp_path / "attempts"), str(hangs)]
    try:
        c.start(la.env)
        for attempt in range(1, hangs + 1):
            assert _exited(c) == 75
            la._check_children(startup=True)
            if attempt <= HUNG_RESTARTS:
                assert la.failure is None and c.restarts == attempt
        if hangs <= HUNG_RESTARTS:
            assert c.poll() is None, "the last start keeps running"
            la._check_children(startup=True)
            assert la.failure is None and la.restarted == ["agent-1"] * hangs
            want = [f"attempt {k}" for k in range(1, hangs + 2)]
            end = time.monotonic() + 30.0
            while c.log.read_text().splitlines() != want and time.monotonic() < end:
                time.sleep(0.02)  # the last start prints its line
            assert c.log.read_text().splitlines() == want
        else:
            assert la.failure is not None and la.failure["returncode"] == 75
            assert la.failure["name"] == "agent-1" and c.restarts == HUNG_RESTARTS
    finally:
        if c.poll() is None:
            c.proc.kill()
            c.proc.wait()


def test_exit_75_after_start_up_is_a_failure_not_a_restart(tmp_path, monkeypatch):
    import os
    import sys

    la = _launcher(tmp_path, monkeypatch, io.StringIO(), "--quiet")
    la.env = dict(os.environ)
    c = la.children[2]
    c.command = (sys.executable, "-c", _HUNG_ONCE)
    c.argv = [str(tmp_path / "attempts"), "1"]
    c.start(la.env)
    assert _exited(c) == 75
    la._check_children(startup=False)
    assert la.failure is not None and la.failure["returncode"] == 75 and c.restarts == 0


def test_a_stuck_launcher_loop_prints_every_threads_stack():
    """The launcher re-arms faulthandler's watchdog every second of its loop: a loop stuck for
    LOOP_HUNG_S prints where each thread is (one run sat 400 s after "running", unexplained)."""
    import subprocess
    import sys

    code = (
        "import time\nimport cbfmix.swarm.launcher as L\nL.LOOP_HUNG_S = 0.3\n"
        "L._arm_hang_dump()\ntime.sleep(1.5)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "Timeout" in r.stderr and "most recent call first" in r.stderr
