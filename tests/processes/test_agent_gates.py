"""The agent's plausibility gates: a forged clock tick or a teleported pose is refused and
counted, one packet never freezes the team, and a real jump is re-acquired by the stated rule
(``cbfmix.agent.gate``)."""

from __future__ import annotations

import math

import numpy as np
from cbfmix.agent.gate import REACQUIRE, ClockGate, JumpGate
from cbfmix.agent.node import AgentNode
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.core.status import Status
from cbfmix.scenario import load_scenario
from tests.processes.test_agent import K5, drain, frame_msg, of, team_positions


def test_a_plausible_track_is_accepted_and_a_teleport_refused_until_re_acquired():
    g = JumpGate(2.0)  # v bound 1.5 * sqrt(2) * 2 = 4.24 m/s, slack 0.05 m
    assert g.admit(0, 0.0, 0.0, 0.0)
    assert g.admit(0, 0.08, 0.0, 0.02)  # 4 m/s
    assert not g.admit(0, 5.0, 5.0, 0.04), "7 m in 20 ms"
    assert g.admit(0, 0.16, 0.0, 0.06), "the real track goes on"
    for k in range(REACQUIRE - 1):  # the robot really was moved: agreeing poses far away
        assert not g.admit(0, 5.0 + 0.01 * k, 5.0, 0.08 + 0.02 * k)
    assert g.admit(0, 5.0 + 0.01 * REACQUIRE, 5.0, 0.08 + 0.02 * REACQUIRE)
    assert (g.refused, g.reacquired) == (REACQUIRE, 1)
    assert not g.admit(0, math.nan, 0.0, 1.0)
    assert JumpGate(None).admit(0, 1e3, 1e3, 0.0), "no speed box: no bound to check against"


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=2, max_size=30),
    st.floats(0.5, 3.0),
)
def test_any_track_within_the_speed_box_is_never_refused(steps, vmax):
    g = JumpGate(vmax)
    x = y = 0.0
    for k, (a, b) in enumerate(steps):
        x, y = x + a * vmax * 0.02, y + b * vmax * 0.02  # |vx|, |vy| <= vmax, 20 ms apart
        assert g.admit(3, x, y, 0.02 * (k + 1))
    assert g.refused == 0


def test_the_clock_gate_refuses_a_far_tick_and_re_acquires_a_restarted_clock():
    c = ClockGate(50)
    assert c.admit(10)
    assert not c.admit(10**12)
    assert c.admit(11) and c.last == 11
    assert c.refused == 1
    c2 = ClockGate(50)  # a restarted source far behind the last accepted tick
    assert c2.admit(1000)
    assert [c2.admit(t) for t in range(3, 3 + REACQUIRE)] == [False] * (REACQUIRE - 1) + [True]
    assert c2.last == 2 + REACQUIRE


def _node(**kw) -> AgentNode:
    return AgentNode(load_scenario(K5), 2, method="admm", **kw)


def test_one_forged_clock_tick_does_not_freeze_an_agent():
    node = _node()
    cmds = []
    for k in range(12):
        p = team_positions(node.scenario, k)
        node.ingest(*frame_msg(k, p), k / 50)
        if k == 4:  # a forged frame for tick 1e12 between two real ones
            node.ingest(*frame_msg(10**12, p * 100), k / 50)
        cmds += of(drain(node, k / 50), "/cmd")
    assert [c["tick"] for c in cmds] == list(range(12)), "a command for every real tick"
    assert node.drops.counts.get("clock jump", 0) == 1
    assert all(c["status"] != Status.STALE for c in cmds)


def test_an_agent_whose_first_clock_is_forged_re_acquires_the_real_one():
    node = _node()
    p = team_positions(node.scenario, 0)
    node.ingest(*frame_msg(10**12, p), 0.0)
    drain(node, 0.0)
    ticks = []
    for k in range(1, 12):
        node.ingest(*frame_msg(k, team_positions(node.scenario, k)), k / 50)
        ticks += [c["tick"] for c in of(drain(node, k / 50), "/cmd")]
    assert ticks == list(range(REACQUIRE, 12)), f"re-acquired after {REACQUIRE} agreeing ticks"


def test_a_teleported_own_pose_is_refused_and_never_acted_on():
    node = _node()
    out = []
    for k in range(8):
        p = team_positions(node.scenario, k).copy()
        if k == 5:
            p[1] = [40.0, -40.0]  # robot 2 "is" 40 m away for one frame
        node.ingest(*frame_msg(k, p), k / 50)
        out.append(of(drain(node, k / 50), "/cmd"))
    assert node.drops.counts.get("pose jump", 0) == 1
    (c5,) = out[5]
    assert c5["status"] == Status.STALE, "the frame without a usable own pose: stop"
    assert (c5["vx"], c5["vy"]) == (0.0, 0.0)
    assert all(c[0]["status"] != Status.STALE for k, c in enumerate(out) if k != 5)
    assert np.isfinite([c[0]["vx"] for c in out]).all()


def test_decimated_telemetry_still_leaves_every_ticks_report_on_its_command():
    from cbfmix.protocol import Keys
    from cbfmix.swarm import Collector

    node = _node()
    node.telemetry_every = 5
    col = Collector(Keys(), node.scenario)
    tel_ticks, cmds = [], 0
    for k in range(12):
        node.ingest(*frame_msg(k, team_positions(node.scenario, k)), k / 50)
        while (o := node.poll(k / 50)) is not None:
            for key, payload in o:
                tel_ticks += [k] if key.endswith("/telemetry") else []
                cmds += key.endswith("/cmd")
                col.q.append((key, payload, 0.0))
    col.drain()
    assert tel_ticks == [0, 5, 10] and cmds == 12
    assert sorted(t for _, t in col.data.tel) == list(range(12)), "a report for every tick"
    rep = col.data.tel[(2, 7)]
    assert rep.iterations == 1 and rep.compute_us > 0 and len(rep.u_ref) == 2


def test_a_human_command_outside_the_speed_box_is_clipped_and_counted():
    from tests.processes.test_agent import human_msg

    node = AgentNode(load_scenario(K5), 5, method="admm")  # robot 5 is the human robot
    node.ingest(*human_msg(5, 0, [1e300, -3.0]), 0.0)
    node.ingest(*frame_msg(0, team_positions(node.scenario, 0)), 0.0)
    out = drain(node, 0.0)
    (cmd,) = of(out, "/cmd")
    vmax = node.scenario.safety.max_speed
    assert max(abs(cmd["vx"]), abs(cmd["vy"])) <= vmax
    assert of(out, "/telemetry")[0]["human_clipped"] == 1


def test_an_agent_says_where_it_connects_and_what_it_waits_for():
    import socket
    import subprocess
    import sys

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.Popen(
        [sys.executable, "-m", "cbfmix", "agent", str(K5), "--id", "2", "--insecure",
         "--connect", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        lines = [p.stderr.readline() for _ in range(2)]
    finally:
        p.kill()
        p.wait()
        p.stderr.close()
    said = " ".join(lines)
    assert f"connecting to tcp/127.0.0.1:{port}" in said and "waiting for the mocap bridge" in said
