"""The agent: node logic with scripted inputs (no Zenoh), then the Zenoh-wired agent in-process
and as a real process.

What must hold: per clock tick one command that equals what the same per-robot solver computes
in-process (cbfmix.team.DistributedController on the same positions); malformed payloads are
dropped, counted in telemetry and change nothing; a stale own pose commands zero (STALE); a
coupling neighbour whose state is missing makes the robot sit the rounds out and command the
robust half split around that neighbour's newest state, or zero without one (DEGRADED); SIGTERM
stops the process within 2 s with exit code 0, after a zero command.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from cbfmix.agent.node import SKIP_ROUND, AgentNode

from cbfmix.core.distributed import registry
from cbfmix.core.distributed.view import Observation
from cbfmix.core.status import Status
from cbfmix.errors import CbfmixError
from cbfmix.protocol import Keys, decode, encode
from cbfmix.scenario import load_scenario, parse_scenario
from cbfmix.team import DistributedController

ROOT = Path(__file__).resolve().parents[2]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"
KEYS = Keys()
RATE = 50.0
METHODS = list(registry.names())
ITER = 3


@pytest.fixture(scope="module")
def k5():
    return load_scenario(K5)


def team_positions(scn, k: int) -> np.ndarray:
    """Scripted positions: the start, drifting a little so the active rows change."""
    p = scn.start.astype(float).copy()
    p[:, 0] += 0.05 * k * np.cos(np.arange(scn.n))
    p[:, 1] += 0.04 * k * np.sin(np.arange(scn.n) + 1.0)
    return p


def U_HUMAN(k: int) -> np.ndarray:
    return np.array([0.3 * math.cos(0.5 * k), -0.8])


# ------------------------------------------------------------------ pure-node helpers


def pose_msg(
    rid: int, k: int, x: float, y: float, yaw: float = 0.1, stamp: float | None = None, **extra
):
    t = k / RATE if stamp is None else stamp
    return KEYS.pose(rid), encode(
        "pose", id=rid, seq=k, stamp=t, x=float(x), y=float(y), yaw=yaw, **extra
    )


def clock_msg(k: int, stamp: float | None = None):
    return KEYS.clock(), encode(
        "clock", id=0, seq=k, stamp=k / RATE if stamp is None else stamp, tick=k
    )


def frame_msg(k: int, p, *, yaw: float = 0.1, ids=None, pose_stamp: float | None = None):
    """The mocap bridge's per-tick frame (pipelined agents): every pose, then the tick."""
    ids = list(range(1, len(p) + 1)) if ids is None else list(ids)
    ps = k / RATE if pose_stamp is None else pose_stamp
    return KEYS.frame(), encode(
        "frame", id=0, seq=k, stamp=k / RATE, tick=k, pose_stamp=ps, robots=ids,
        x=[float(p[i - 1][0]) for i in ids], y=[float(p[i - 1][1]) for i in ids],
        yaw=[yaw] * len(ids), extra=[],
    )  # fmt: skip


def state_msg(rid: int, k: int, x: float, y: float):
    return KEYS.state(rid), encode(
        "state", id=rid, seq=k, stamp=k / RATE, tick=k, x=float(x), y=float(y)
    )


def human_msg(rid: int, k: int, u):
    return KEYS.human(rid), encode(
        "human", id=rid, seq=k, stamp=k / RATE, vx=float(u[0]), vy=float(u[1])
    )


class FakeNet:
    """Routes every output of every node to the nodes subscribed to its key (no Zenoh)."""

    def __init__(self, nodes: list[AgentNode]):
        import zenoh

        self.nodes = nodes
        self.subs = {n.rid: [zenoh.KeyExpr(e) for e in n.subscriptions()] for n in nodes}
        self._ke = zenoh.KeyExpr
        self.seen: list[tuple[str, dict]] = []

    def send(self, key: str, payload: bytes, now: float) -> None:
        ke = self._ke(key)
        for n in self.nodes:
            if any(e.intersects(ke) for e in self.subs[n.rid]):
                n.ingest(key, payload, now)

    def run(self, now: float, until, step: float = 1e-4, max_time: float = 1.0) -> float:
        """Poll every node until ``until()``; fake time advances only when nobody can progress."""
        end = now + max_time
        while now < end:
            progressed = False
            for n in self.nodes:
                out = n.poll(now)
                if out is None:
                    continue
                progressed = True
                for key, payload in out:
                    kind, _ = KEYS.parse(key)
                    self.seen.append((key, decode(kind, payload)))
                    self.send(key, payload, now)
            if not progressed:
                if until():
                    return now
                now += step
        raise AssertionError("fake network: condition not reached")

    def cmds(self, tick: int) -> dict[int, dict]:
        return {
            int(m["id"]): m for k, m in self.seen if k.endswith("/cmd") and m.get("tick") == tick
        }


def drain(node: AgentNode, now: float) -> list[tuple[str, dict]]:
    out = []
    while (o := node.poll(now)) is not None:
        for key, payload in o:
            kind, _ = KEYS.parse(key)
            out.append((key, decode(kind, payload)))
    return out


def of(out, kind_suffix: str) -> list[dict]:
    return [m for k, m in out if k.endswith(kind_suffix)]


# ---------------------------------------------------------- node: the whole team without Zenoh


@pytest.mark.parametrize("method", METHODS)
def test_pipelined_nodes_over_a_fake_network_equal_the_in_process_controller(k5, method):
    """The pipelined schedule: every position from the mocap frame message (no state messages),
    one solver call and one message per neighbour per tick, used at the next tick; the agents
    compute exactly what the in-memory team computes, bit for bit."""
    nodes = [AgentNode(k5, i + 1, method=method, schedule="pipelined") for i in range(k5.n)]
    assert all(n.schedule == "pipelined" for n in nodes)
    assert not any("/state" in e for n in nodes for e in n.subscriptions() + n.publications())
    net = FakeNet(nodes)
    ctl = DistributedController(k5, method, schedule="pipelined")
    now = 0.0
    for k in range(12):
        p = team_positions(k5, k)
        net.send(*human_msg(5, k, U_HUMAN(k)), now)
        net.send(*frame_msg(k, p), now)
        now = net.run(now, lambda k=k: len(net.cmds(k)) == k5.n)
        cmds = net.cmds(k)
        ref = ctl.tick(k, k / RATE, p, None, U_HUMAN(k), None)
        u = np.array([[cmds[i]["vx"], cmds[i]["vy"]] for i in range(1, k5.n + 1)])
        np.testing.assert_array_equal(u, ref.u)
        assert [cmds[i]["status"] for i in range(1, k5.n + 1)] == ref.status.tolist()
        trusting = [cmds[i].get("trusting", False) for i in range(1, k5.n + 1)]
        assert trusting == ref.extras["trusting"].tolist()
    assert not [key for key, _ in net.seen if key.endswith("/solver")], "one bundle a tick"
    bundles = [(key, m) for key, m in net.seen if key.endswith("/solvers")]
    per_tick = {(m["src"], m["parts"][0]["tick"]) for _, m in bundles}
    assert len(per_tick) == len(bundles), "at most one publication per robot and tick"
    solver_msgs = [p for _, m in bundles for p in m["parts"]]
    ticks = {m["tick"] for m in solver_msgs}
    assert all(m["round"] == 0 for m in solver_msgs), "no rounds inside a tick"
    if method != "half":
        assert ticks == set(range(12))


def test_a_cornered_node_says_it_kept_only_the_plain_extra_agent_row():
    """A robot the extra agent corners at its wall (tests/core/test_extra_reaction.py) keeps
    the wall and the plain extra-agent row; its command says so (``reaction_dropped``) and is
    the in-process team's, bit for bit; its partner's command carries no such field."""
    from tests.core.test_extra_reaction import CORNER, E_CORNER, P_CORNER

    scn = parse_scenario(CORNER, "corner.yaml")
    nodes = [AgentNode(scn, i + 1, method="admm", schedule="pipelined") for i in range(scn.n)]
    net = FakeNet(nodes)
    ctl = DistributedController(scn, "admm", schedule="pipelined")
    now = 0.0
    for k in range(3):
        _, frame = frame_msg(k, P_CORNER)
        m = decode("frame", frame)
        m["extra"] = [1.0, float(E_CORNER[0, 0]), float(E_CORNER[0, 1])]
        net.send(KEYS.frame(), encode("frame", **m), now)
        now = net.run(now, lambda k=k: len(net.cmds(k)) == scn.n)
        cmds = net.cmds(k)
        ref = ctl.tick(k, k / RATE, P_CORNER, E_CORNER, None, None)
        u = np.array([[cmds[i]["vx"], cmds[i]["vy"]] for i in (1, 2)])
        np.testing.assert_array_equal(u, ref.u)
        assert [cmds[i].get("reaction_dropped", False) for i in (1, 2)] == [True, False]
        assert ref.extras["reaction_dropped"].tolist() == [True, False]


def test_a_pipelined_node_reads_one_frame_and_refuses_a_frame_without_its_own_pose(k5):
    """The frame carries every pose of the tick: no waiting for neighbour poses; a frame
    without the robot's own pose is a stale pose (an older frame would give rows its
    neighbours do not evaluate), and a malformed frame is dropped and counted."""
    node = AgentNode(k5, 2, method="admm", schedule="pipelined", state_timeout=0.0)
    p = team_positions(k5, 0)
    node.ingest(*frame_msg(0, p), 0.0)
    out = drain(node, 0.0)
    assert node.obs is not None and np.array_equal(node.obs.p, p[1])
    assert all(np.array_equal(node.obs.neighbours[j], p[j]) for j in node.peers)
    assert of(out, "/cmd")[0]["status"] not in (Status.STALE, Status.DEGRADED), "all found"
    node.ingest(*frame_msg(1, team_positions(k5, 1), ids=[1, 3, 4, 5]), 0.02)
    out = drain(node, 0.02)
    assert of(out, "/cmd")[0]["status"] == Status.STALE
    key, bad = KEYS.frame(), encode(
        "frame", id=0, seq=2, stamp=0.04, tick=2, pose_stamp=0.04, robots=[1, 2],
        x=[0.0], y=[0.0, 1.0], yaw=[0.0, 0.0], extra=[],
    )  # fmt: skip
    node.ingest(key, bad, 0.04)
    assert node.drops.as_dict().get("bad field") == 1 and drain(node, 0.04) == []


@pytest.mark.parametrize("method", METHODS)
def test_node_team_over_a_fake_network_equals_the_in_process_controller(k5, method):
    nodes = [AgentNode(k5, i + 1, method=method, iterations=ITER) for i in range(k5.n)]
    net = FakeNet(nodes)
    ctl = DistributedController(k5, method, iterations=ITER)
    now = 0.0
    for k in range(8):
        p = team_positions(k5, k)
        for n in nodes:
            net.send(*pose_msg(n.rid, k, *p[n.i]), now)
        net.send(*human_msg(5, k, U_HUMAN(k)), now)
        net.send(*clock_msg(k), now)
        now = net.run(now, lambda k=k: len(net.cmds(k)) == k5.n)
        cmds = net.cmds(k)
        ref = ctl.tick(k, k / RATE, p, None, U_HUMAN(k), None)
        u = np.array([[cmds[i]["vx"], cmds[i]["vy"]] for i in range(1, k5.n + 1)])
        np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-12)
        assert [cmds[i]["status"] for i in range(1, k5.n + 1)] == ref.status.tolist()
        assert all(cmds[i]["wz"] == pytest.approx(-0.1) or not (u[i - 1].any()) for i in cmds)


def test_node_with_scripted_neighbours_equals_the_in_process_half_split(k5):
    node = AgentNode(k5, 2, method="half", schedule="lockstep")
    ctl = DistributedController(k5, "half")
    assert node.peers == (0, 2, 3, 4) and node.coupling == {0, 2, 3, 4}
    for k in range(5):
        p = team_positions(k5, k)
        now = k / RATE
        node.ingest(*pose_msg(2, k, *p[1], wall=1234.5), now)
        node.ingest(*clock_msg(k), now)
        out = drain(node, now)
        assert of(out, "/state") == [
            {"v": 1, "id": 2, "seq": k, "stamp": k / RATE, "tick": k, "x": p[1, 0], "y": p[1, 1]}
        ]
        assert of(out, "/cmd") == [], "waits for the neighbours' states"
        for j in (1, 3, 4, 5):
            node.ingest(*state_msg(j, k, *p[j - 1]), now)
        out = drain(node, now)
        (cmd,) = of(out, "/cmd")
        (tel,) = of(out, "/telemetry")
        ref = ctl.tick(k, k / RATE, p, None, np.zeros(2), None)
        assert (cmd["vx"], cmd["vy"]) == (ref.u[1, 0], ref.u[1, 1])
        assert cmd["status"] == ref.status[1] and cmd["tick"] == k and cmd["pose_wall"] == 1234.5
        assert cmd["wz"] == -0.1
        assert tel["tick"] == k and tel["u"] == [cmd["vx"], cmd["vy"]] and tel["dropped"] == {}
        assert set(tel["h"]) == {
            "cm:1-2",
            "cm:2-3",
            "cm:2-4",
            "cm:2-5",
            "oa:1-2",
            "oa:2-3",
            "oa:2-4",
            "oa:2-5",
            "arena:2:x_max",
            "arena:2:x_min",
            "arena:2:y_max",
            "arena:2:y_min",
        }
        assert tel["h"]["cm:1-2"] == pytest.approx(9.0 - float(np.sum((p[0] - p[1]) ** 2)))


def test_node_human_robot_uses_the_fresh_human_command_and_zero_once_it_is_old(k5):
    node = AgentNode(k5, 5, method="half", schedule="lockstep", human_timeout=0.5)
    ctl = DistributedController(k5, "half")
    p = team_positions(k5, 0)
    for k, (recv, expect_h) in enumerate([(0.0, U_HUMAN(0)), (None, np.zeros(2))]):
        now = 0.0 if k == 0 else 2.0
        if recv is not None:
            node.ingest(*human_msg(5, k, U_HUMAN(0)), recv)
        node.ingest(*pose_msg(5, k, *p[4]), now)
        node.ingest(*state_msg(2, k, *p[1]), now)
        node.ingest(*clock_msg(k), now)
        (cmd,) = of(drain(node, now), "/cmd")
        ref = ctl.tick(k, k / RATE, p, None, expect_h, None)
        assert (cmd["vx"], cmd["vy"]) == (ref.u[4, 0], ref.u[4, 1])


# ------------------------------------------------------------------ node: fail-safe rules


def test_node_stale_or_missing_own_pose_commands_zero_with_status_stale(k5):
    node = AgentNode(k5, 2, method="half", schedule="lockstep", pose_timeout=0.2)
    node.ingest(*clock_msg(0), 0.0)
    out = drain(node, 0.0)
    assert of(out, "/state") == [], "no state is published from no pose"
    (cmd,) = of(out, "/cmd")
    assert (cmd["vx"], cmd["vy"], cmd["wz"], cmd["status"]) == (0.0, 0.0, 0.0, Status.STALE)
    assert "pose_wall" not in cmd
    (tel,) = of(out, "/telemetry")
    assert tel["status"] == Status.STALE and tel["u"] == [0.0, 0.0]
    # a pose 0.3 s older than the clock: stale
    node.ingest(*pose_msg(2, 1, 0.0, 0.0, stamp=1.0), 1.3)
    node.ingest(*clock_msg(45, stamp=1.3), 1.3)  # (45 ticks on: within the clock gate)
    (cmd,) = of(drain(node, 1.3), "/cmd")
    assert cmd["status"] == Status.STALE and cmd["vx"] == cmd["vy"] == 0.0
    # 0.1 s old: fresh again, the tick runs
    node.ingest(*pose_msg(2, 2, 0.0, 0.0, stamp=1.3), 1.4)
    node.ingest(*clock_msg(50, stamp=1.4), 1.4)
    assert of(drain(node, 1.4), "/state")


def test_node_missing_coupling_neighbour_state_commands_zero_degraded_and_sends_no_solver_messages(
    k5,
):
    node = AgentNode(k5, 2, method="admm", iterations=2, state_timeout=0.004)
    p = team_positions(k5, 0)
    node.ingest(*pose_msg(2, 0, *p[1]), 0.0)
    node.ingest(*clock_msg(0), 0.0)
    for j in (1, 4, 5):  # robot 3 is silent
        node.ingest(*state_msg(j, 0, *p[j - 1]), 0.0)
    assert of(drain(node, 0.0), "/cmd") == []
    assert node.deadline() == pytest.approx(0.004)
    assert drain(node, 0.0039) == [], "waits until the state deadline"
    out = drain(node, 0.0041)
    notices = [(k, m) for k, m in out if "/solver" in k]
    assert [k for k, _ in notices] == [KEYS.solver(2, j) for j in (1, 3, 4, 5)], (
        "a skip notice to each peer"
    )
    assert all(
        m["kind"] == "skip" and m["round"] == SKIP_ROUND and m["tick"] == 0 for _, m in notices
    )
    (cmd,) = of(out, "/cmd")
    (tel,) = of(out, "/telemetry")
    assert (cmd["vx"], cmd["vy"], cmd["wz"], cmd["status"]) == (0.0, 0.0, 0.0, Status.DEGRADED)
    assert tel["missing"] == [3] and tel["status"] == Status.DEGRADED
    assert tel["u_ref"] != [0.0, 0.0], "the reference is still reported"


@pytest.mark.parametrize("method", ["half", "admm"])
def test_node_missing_state_after_a_known_one_moves_with_the_robust_half_split(k5, method):
    """Robot 3's state of tick 1 is missing but its state of tick 0 is known: robot 2 sits the
    rounds out (skip notices) and commands the robust half split, which keeps its half of both
    rows of edge 2-3 wherever robot 3 can be after a tick at its speed bound."""
    from cbfmix.core.distributed.view import local_rows

    node = AgentNode(k5, 2, method=method, iterations=1, state_timeout=0.004)
    # robots close enough to each other that CM 2-3 is tight-ish and the reference pulls
    p0 = np.array(k5.start, dtype=float)
    p0[2] = p0[1] + 0.92 * node.view.cm_radius * np.array([1.0, 0.0])
    p1 = p0.copy()
    node.ingest(*pose_msg(2, 0, *p0[1]), 0.0)
    node.ingest(*clock_msg(0), 0.0)
    for j in (1, 3, 4, 5):
        node.ingest(*state_msg(j, 0, *p0[j - 1]), 0.0)
    t = 0.0
    while not of(drain(node, t), "/cmd"):  # tick 0: its rounds end at their deadlines
        t += 1e-3
        assert t < 0.05, "tick 0 did not end"
    node.ingest(*pose_msg(2, 1, *p1[1]), 0.05)
    node.ingest(*clock_msg(1), 0.05)
    for j in (1, 4, 5):  # robot 3 is silent this tick
        node.ingest(*state_msg(j, 1, *p1[j - 1]), 0.05)
    drain(node, 0.05)
    out = drain(node, 0.0541)
    notices = [m for k, m in out if "/solver" in k]
    assert notices and all(m["kind"] == "skip" and m["tick"] == 1 for m in notices)
    (cmd,) = of(out, "/cmd")
    (tel,) = of(out, "/telemetry")
    assert cmd["status"] == Status.DEGRADED and tel["missing"] == [3]
    u = np.array([cmd["vx"], cmd["vy"]])
    assert np.abs(u).max() > 1e-3, "the robot keeps moving"
    assert np.abs(u).max() <= node.view.max_speed + 1e-9
    # robot 3 may be anywhere within max_speed * (1/RATE) of its last state
    view, rng = node.view, np.random.default_rng(0)
    delta = node.view.max_speed / RATE
    for _ in range(200):
        ang, rad = rng.uniform(0, 2 * np.pi), delta * np.sqrt(rng.uniform())
        q = p1.copy()
        q[2] = p0[2] + rad * np.array([np.cos(ang), np.sin(ang)])
        obs = Observation(tick=1, t=1 / RATE, p=q[1], neighbours={j: q[j] for j in (0, 2, 3, 4)},
                          u_human=None, extra_p=None)  # fmt: skip
        for r in local_rows(view, obs).edges_with(2):
            assert r.g_self @ u + 0.5 * r.b >= -1e-9, (r.family, r.g_self @ u + 0.5 * r.b)


def test_node_formation_only_neighbour_missing_loses_its_term_but_keeps_moving():
    scn = parse_scenario(
        {
            "name": "noc",
            "robots": {"start": [[0, 0], [2, 0], [4, 0]]},
            "formation": {"shape": [[0, 0], [1, 0], [2, 0]], "edges": [[1, 2], [2, 3]]},
            "safety": {"alpha": 1.0, "arena": {"x": [-9, 9], "y": [-9, 9]}, "max_speed": 2.0},
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 100, "duration_s": 1},
        }
    )
    node = AgentNode(scn, 2, method="half", schedule="lockstep", state_timeout=0.004)
    assert node.coupling == frozenset() and node.peers == (0, 2)
    node.ingest(*pose_msg(2, 0, 2.0, 0.0), 0.0)
    node.ingest(*clock_msg(0), 0.0)
    node.ingest(*state_msg(1, 0, 0.0, 0.0), 0.0)
    drain(node, 0.0)
    out = drain(node, 0.005)
    (cmd,) = of(out, "/cmd")
    # formation term towards robot 1 only: (p1 - p2) - (d1 - d2) = (-2 + 1, 0)
    assert (cmd["vx"], cmd["vy"]) == (pytest.approx(-1.0, abs=1e-6), pytest.approx(0.0, abs=1e-6))
    assert cmd["status"] == Status.DEGRADED
    assert of(out, "/telemetry")[0]["missing"] == [3]


def _run_until_cmd(node: AgentNode, now: float, dt: float = 0.00025, limit: float = 0.05):
    while True:
        assert now < limit, "no command"
        cmds = of(drain(node, now), "/cmd")
        if cmds:
            return cmds[0], now
        now += dt


@pytest.mark.parametrize("neighbours", ["silent", "slow", "skip"])
def test_node_round_waits_for_expected_senders_then_proceeds_at_the_deadline(k5, neighbours):
    """ADMM robot 2 with scripted states and neighbour solvers that send nothing: every step waits
    until its slot ends (step s is due s slots after the rounds start); a neighbour that sent a
    skip notice for the tick is not waited for."""
    slot = 0.001
    node = AgentNode(k5, 2, method="admm", iterations=2, round_timeout=slot)
    p = team_positions(k5, 0)
    node.ingest(*pose_msg(2, 0, *p[1]), 0.0)
    node.ingest(*clock_msg(0), 0.0)
    for j in (1, 3, 4, 5):
        node.ingest(*state_msg(j, 0, *p[j - 1]), 0.0)
        if neighbours == "skip":
            node.ingest(
                KEYS.solver(j, 2),
                encode(
                    "solver",
                    src=j,
                    dst=2,
                    seq=0,
                    stamp=0.0,
                    tick=0,
                    round=SKIP_ROUND,
                    kind="skip",
                    data={},
                ),
                0.0,
            )
    if neighbours == "slow":  # robot 3 sent its round-0 message only
        node.ingest(
            KEYS.solver(3, 2),
            encode(
                "solver",
                src=3,
                dst=2,
                seq=0,
                stamp=0.0,
                tick=0,
                round=0,
                kind="up",
                data={"v": [0.0, 0.0]},
            ),
            0.0,
        )
    cmd, now = _run_until_cmd(node, 0.0)
    rep = node.reports[-1]
    assert math.isfinite(cmd["vx"]) and cmd["status"] != Status.OK, (
        "missing messages: conservative rules"
    )
    if neighbours == "skip":
        assert rep.timeouts == 0 and now == 0.0
    else:
        assert 1 <= rep.timeouts <= len(node.plan) and rep.late
        assert now == pytest.approx(len(node.plan) * slot, abs=5e-4), "the cumulative schedule"
    assert node.phase == "idle" and node.deadline() == pytest.approx(node.clock_timeout), (
        "stall watch"
    )


def test_node_jumps_to_the_newest_clock_and_ignores_older_ones(k5):
    node = AgentNode(k5, 2, method="half", schedule="lockstep", state_timeout=0.0)
    node.ingest(*pose_msg(2, 0, 0.0, 0.0, stamp=0.1), 0.0)
    for k in (3, 4, 5):
        node.ingest(*clock_msg(k, stamp=0.1), 0.0)
    node.ingest(*clock_msg(2, stamp=0.1), 0.0)  # older than the newest: ignored
    out = drain(node, 0.0)
    assert [m["tick"] for m in of(out, "/cmd")] == [5]
    node.ingest(*clock_msg(5, stamp=0.1), 0.0)  # repeated
    node.ingest(*clock_msg(4, stamp=0.1), 0.0)
    assert drain(node, 0.0) == []
    node.ingest(*clock_msg(8, stamp=0.1), 0.0)
    out = drain(node, 0.0)
    assert of(out, "/telemetry")[0]["skipped"] == 2  # ticks 6 and 7


def test_node_stops_the_robot_when_the_clock_stops_and_on_shutdown(k5):
    scn = parse_scenario(
        {
            "name": "solo",
            "robots": {"start": [[0, 0], [5, 0]]},
            "formation": {"shape": [[0, 0], [1, 0]], "edges": [[1, 2]]},
            "safety": {"alpha": 1.0},
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 100, "duration_s": 1},
        }
    )
    node = AgentNode(scn, 1, method="half", schedule="lockstep", pose_timeout=0.2)
    node.ingest(*pose_msg(1, 0, 0.0, 0.0), 0.0)
    node.ingest(*clock_msg(0), 0.0)
    node.ingest(*state_msg(2, 0, 5.0, 0.0), 0.0)
    (cmd,) = of(drain(node, 0.0), "/cmd")
    assert cmd["vx"] == 4.0 and cmd["status"] == Status.OK
    assert node.deadline() == pytest.approx(0.2)
    assert drain(node, 0.19) == []
    (cmd,) = of(drain(node, 0.21), "/cmd")
    assert (cmd["vx"], cmd["vy"], cmd["status"]) == (0.0, 0.0, Status.STALE)
    assert node.deadline() is None and drain(node, 5.0) == [], "once"
    ((key, payload),) = node.shutdown()
    assert key == KEYS.cmd(1)
    m = decode("cmd", payload)
    assert (m["vx"], m["vy"], m["wz"], m["status"]) == (0.0, 0.0, 0.0, Status.STOPPED)


class _Broken:
    """A solver that misbehaves in a chosen step: raises, or sends data msgpack cannot carry."""

    phases = 0
    how = "raise"

    def __init__(self, view, **_):
        self.view = view

    def begin(self, obs):
        self.tick = obs.tick
        if self.how == "unpackable":
            from cbfmix.core.distributed.view import Message

            return [
                Message("x", obs.tick, 0, self.view.id, j, {"o": object()})
                for j in self.view.neighbours
            ]
        return []

    def expected_senders(self):
        return set()

    def closing(self, inbox):
        return []

    def finish(self, inbox):
        if self.how == "raise":
            raise RuntimeError("boom")
        from cbfmix.core.distributed.view import LocalResult

        return LocalResult(np.array([np.nan, 1.0]), np.zeros(2), np.zeros(2), 0)


@pytest.mark.parametrize("how", ["raise", "unpackable", "nan"])
def test_node_a_misbehaving_solver_stops_the_robot_for_the_tick_and_the_node_goes_on(
    k5, monkeypatch, how
):
    broken = type("B", (_Broken,), {"how": how})
    spec = registry.MethodSpec("broken", "misbehaves", registry.NoOptions, broken, rounds=False)
    monkeypatch.setitem(registry.METHODS, "broken", spec)
    node = AgentNode(k5, 2, method="broken")
    for k in range(2):
        p = team_positions(k5, k)
        node.ingest(*pose_msg(2, k, *p[1]), 0.0)
        node.ingest(*clock_msg(k), 0.0)
        for j in (1, 3, 4, 5):
            node.ingest(*state_msg(j, k, *p[j - 1]), 0.0)
        out = drain(node, 0.0)
        (cmd,) = of(out, "/cmd")
        assert (cmd["vx"], cmd["vy"], cmd["wz"], cmd["status"]) == (0.0, 0.0, 0.0, Status.STOPPED)
        assert all(m["kind"] == "skip" for k, m in out if "/solver" in k)
        assert of(out, "/telemetry")[0]["errors"] == (k + 1 if how != "nan" else 0)


def test_node_refuses_a_robot_id_outside_the_scenario_and_an_unknown_method(k5):
    with pytest.raises(CbfmixError, match="robots 1..5"):
        AgentNode(k5, 6)
    with pytest.raises(CbfmixError, match="robots 1..5"):
        AgentNode(k5, 0)
    with pytest.raises(CbfmixError, match="unknown distributed method"):
        AgentNode(k5, 1, method="centralized")


def malformed(k: int) -> list[tuple[str, bytes, str]]:
    """(key, payload, expected drop reason) for robot 2's subscriptions at tick k."""
    good = {"id": 3, "seq": 99, "stamp": k / RATE, "tick": k, "x": 0.0, "y": 0.0}
    sol = {
        "src": 3,
        "dst": 2,
        "seq": 1,
        "stamp": 0.0,
        "tick": k,
        "round": 0,
        "kind": "up",
        "data": {"u": [9.0, 9.0]},
    }
    return [
        (KEYS.state(3), b"\xc1\xff garbage", "undecodable"),
        (KEYS.state(3), msgpack.packb([1, 2, 3]), "not a map"),
        (KEYS.state(3), msgpack.packb({**good, "v": 2}), "wrong version"),
        (KEYS.state(3), msgpack.packb({"v": 1, **good, "x": float("nan")}), "bad field"),
        (
            KEYS.state(3),
            msgpack.packb({"v": 1, **{f: v for f, v in good.items() if f != "y"}}),
            "missing field",
        ),
        (
            KEYS.state(1),
            encode("state", **good),
            "sender mismatch",
        ),  # robot 3 publishing as robot 1
        (
            KEYS.pose(2),
            encode("pose", id=4, seq=0, stamp=k / RATE, x=9.0, y=9.0, yaw=0.0),
            "sender mismatch",
        ),
        (
            KEYS.pose(2),
            msgpack.packb(
                {
                    "v": 1,
                    "id": 2,
                    "seq": 0,
                    "stamp": k / RATE,
                    "x": float("inf"),
                    "y": 0.0,
                    "yaw": 0.0,
                }
            ),
            "bad field",
        ),
        (KEYS.solver(9, 2), encode("solver", **{**sol, "src": 9}), "unknown robot"),
        (KEYS.solver(3, 2), encode("solver", **{**sol, "data": {"u": [1e400, 0.0]}}), "bad field"),
        (KEYS.solver(1, 2), encode("solver", **sol), "sender mismatch"),
        (KEYS.clock(), encode("clock", id=0, seq=0, stamp=float("nan"), tick=k + 1), "bad field"),
        ("cbfmix/agent/x/to/2/solver", encode("solver", **sol), "bad key"),
    ]


def test_node_drops_and_counts_malformed_payloads_and_its_command_does_not_change(k5):
    clean = AgentNode(k5, 2, method="half", schedule="lockstep")
    dirty = AgentNode(k5, 2, method="half", schedule="lockstep")
    expected: dict[str, int] = {}
    for k in range(3):
        p = team_positions(k5, k)
        cmds = []
        for node in (clean, dirty):
            node.ingest(*pose_msg(2, k, *p[1]), 0.0)
            if node is dirty:
                for key, payload, reason in malformed(k):
                    node.ingest(key, payload, 0.0)
                    expected[reason] = expected.get(reason, 0) + 1
            node.ingest(*clock_msg(k), 0.0)
            for j in (1, 3, 4, 5):
                node.ingest(*state_msg(j, k, *p[j - 1]), 0.0)
            if node is dirty:  # and after the valid ones, too
                for key, payload, reason in malformed(k):
                    node.ingest(key, payload, 0.0)
                    expected[reason] = expected.get(reason, 0) + 1
            out = drain(node, 0.0)
            cmds.append(of(out, "/cmd")[0])
            tel = of(out, "/telemetry")[0]
        assert {f: cmds[0][f] for f in ("vx", "vy", "wz", "status")} == {
            f: cmds[1][f] for f in ("vx", "vy", "wz", "status")
        }
        assert (
            cmds[1]["status"]
            == DistributedController(k5, "half").tick(k, 0.0, p, None, None, None).status[1]
        )
        assert tel["dropped"] == expected
    assert clean.drops.total == 0


# ---------------------------------------------------------- Zenoh-wired agents (in-process threads)

zenoh = pytest.importorskip("zenoh")

from cbfmix.agent.main import ZenohAgent  # noqa: E402

from tests.processes.conftest import WAIT, connect_cfg, wait_matching, wait_until  # noqa: E402


class Tap:
    """The test's view of the bus: decoded cmd/telemetry/state samples, and matched publishers."""

    def __init__(self, session):
        self.s = session
        self.cond = threading.Condition()
        self.got: dict[str, list[dict]] = {}
        self._pubs: dict[str, object] = {}
        self._subs = [
            session.declare_subscriber(k, self._on)
            for k in (KEYS.cmd("*"), KEYS.telemetry("*"), KEYS.state("*"))
        ]

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            kind, _ = KEYS.parse(key)
            msg = decode(kind, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - the test's own junk comes back through state/*
            return
        with self.cond:
            self.got.setdefault(key, []).append(msg)
            self.cond.notify_all()

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.s.declare_publisher(
                key, express=True, congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert wait_matching(pub), f"nobody subscribed to {key}"
        pub.put(payload)

    def of(self, key: str) -> list[dict]:
        with self.cond:
            return list(self.got.get(key, []))

    def at(self, key: str, tick: int, timeout: float = WAIT) -> dict | None:
        """The sample of ``key`` for ``tick`` (waits for it), or None."""

        def find():
            return next((m for m in self.got.get(key, []) if m.get("tick") == tick), None)

        with self.cond:
            self.cond.wait_for(lambda: find() is not None, timeout)
            return find()


class Agents:
    """Zenoh-wired agents running in threads of this process, each with its own session."""

    def __init__(self, hub):
        self.hub = hub
        self.items: list[tuple[ZenohAgent, threading.Thread]] = []

    def start(self, scn, rid: int, **kw) -> ZenohAgent:
        kw.setdefault("schedule", "lockstep")  # these tests check the lockstep protocol
        agent = ZenohAgent(AgentNode(scn, rid, **kw), connect_cfg(self.hub.endpoint))
        t = threading.Thread(target=agent.serve, name=f"agent-{rid}", daemon=True)
        t.start()
        assert agent.ready.wait(WAIT), "agent did not start"
        self.items.append((agent, t))
        return agent

    def stop(self) -> None:
        for agent, _ in self.items:
            agent.stop()
        for _, t in self.items:
            t.join(WAIT)
            assert not t.is_alive(), "agent thread did not stop"
        self.items.clear()


@pytest.fixture
def agents(zenoh_hub):
    a = Agents(zenoh_hub)
    try:
        yield a
    finally:
        a.stop()


def first_tick(tap: Tap, rid: int, publish, k0: int = 0, tries: int = 20) -> int:
    """Publish ticks from k0 until robot rid's command for one arrives (start-up puts can be
    lost until declarations have propagated); returns that tick."""
    for k in range(k0, k0 + tries):
        publish(k)
        if tap.at(KEYS.cmd(rid), k, timeout=1.0) is not None:
            return k
    raise AssertionError(f"no command from robot {rid}")


def scripted_tick(
    tap: Tap, k: int, p: np.ndarray, rid: int = 2, neighbours=(1, 3, 4, 5), silent=()
) -> None:
    """Robot rid's inputs for tick k: neighbour states, own pose, then the clock."""
    for j in neighbours:
        if j not in silent:
            tap.put(*state_msg(j, k, *p[j - 1]))
    tap.put(*pose_msg(rid, k, *p[rid - 1], wall=time.time()))
    tap.put(*clock_msg(k))


def test_zenoh_agent_with_scripted_neighbours_commands_what_the_in_process_half_split_computes(
    k5, zenoh_hub, agents
):
    tap = Tap(zenoh_hub.session)
    # pose_timeout (= the clock-stall watch) long: a slow test must not see stall commands
    agent = agents.start(k5, 2, method="half", state_timeout=2.0, pose_timeout=30.0)
    k0 = first_tick(tap, 2, lambda k: scripted_tick(tap, k, team_positions(k5, k)))
    skipped = agent.node.skipped  # start-up retries may have overtaken each other
    for k in range(k0 + 1, k0 + 6):
        p = team_positions(k5, k)
        scripted_tick(tap, k, p)
        cmd = tap.at(KEYS.cmd(2), k)
        assert cmd is not None, f"no command for tick {k}"
        state = tap.at(KEYS.state(2), k)
        assert [state["x"], state["y"]] == p[1].tolist(), "the pose of the tick was used"
        ref = DistributedController(k5, "half").tick(k, k / RATE, p, None, np.zeros(2), None)
        assert (cmd["vx"], cmd["vy"], cmd["status"]) == (ref.u[1, 0], ref.u[1, 1], ref.status[1])
        assert cmd["wz"] == -0.1 and cmd["pose_wall"] > 0
    tel = tap.at(KEYS.telemetry(2), k0 + 5)
    assert (
        tel is not None
        and tel["status"] == cmd["status"]
        and tel["dropped"] == {}
        and "cm:2-3" in tel["h"]
    )
    ticks = [m["tick"] for m in tap.of(KEYS.cmd(2)) if m["tick"] > k0]
    assert ticks == list(range(k0 + 1, k0 + 6)), "one command per tick"
    assert agent.node.skipped == skipped


@pytest.mark.parametrize("method", [m for m in ("admm", "dual") if m in METHODS])
def test_zenoh_team_of_agents_commands_what_the_in_process_controller_computes(
    k5, zenoh_hub, agents, method
):
    """Five agents exchange states and solver rounds over Zenoh; the test is the mocap bridge
    and the operator, in lock step (next clock once every command of a tick is in)."""
    tap = Tap(zenoh_hub.session)
    team = [
        agents.start(
            k5, i + 1, method=method, iterations=ITER, state_timeout=2.0, round_timeout=1.0
        )
        for i in range(k5.n)
    ]
    for i in range(k5.n):
        tap.put(*pose_msg(i + 1, 0, *k5.start[i]))  # matches every pose subscriber
    tap.put(*human_msg(5, 0, U_HUMAN(0)))
    assert wait_until(lambda: all(a.matched() for a in team), WAIT), (
        "agents' publishers never matched"
    )
    ctl = DistributedController(k5, method, iterations=ITER)
    for k in range(4):
        p = team_positions(k5, k)
        for i in range(k5.n):
            tap.put(*pose_msg(i + 1, k, *p[i]))
        tap.put(*human_msg(5, k, U_HUMAN(k)))
        tap.put(*clock_msg(k))
        cmds = [tap.at(KEYS.cmd(i + 1), k) for i in range(k5.n)]
        assert all(c is not None for c in cmds), f"tick {k}: missing commands"
        ref = ctl.tick(k, k / RATE, p, None, U_HUMAN(k), None)
        u = np.array([[c["vx"], c["vy"]] for c in cmds])
        assert [c["status"] for c in cmds] == ref.status.tolist()
        np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-9)
    for a in team:
        assert a.node.drops.total == 0 and a.node.skipped == 0


def _heard(node: AgentNode, k: int) -> bool:
    """Every coupling neighbour's message of tick k (or later) has reached the node."""
    return all(node.progress.get(j, (-1, -1))[0] >= k for j in node.coupling)


@pytest.mark.parametrize("method", [m for m in ("admm", "consensus") if m in METHODS])
def test_two_processes_hosting_the_team_command_what_the_in_process_controller_computes(
    k5, zenoh_hub, method
):
    """Robots 1-3 on one session and 4-5 on another (``cbfmix agent --id A-B``), pipelined:
    the co-hosted nodes' messages stay inside their process, the others cross Zenoh, and
    every command equals the in-memory team's bit for bit."""
    tap = Tap(zenoh_hub.session)
    hosts = [
        ZenohAgent(
            [AgentNode(k5, i, method=method, schedule="pipelined") for i in ids],
            connect_cfg(zenoh_hub.endpoint),
        )
        for ids in ((1, 2, 3), (4, 5))
    ]
    threads = [threading.Thread(target=h.serve, daemon=True) for h in hosts]
    for t in threads:
        t.start()
    try:
        assert all(h.ready.wait(WAIT) for h in hosts), "a host did not start"
        assert hosts[0].inbox_key == KEYS.host_inbox()
        tap.put(*human_msg(5, 0, U_HUMAN(0)))
        assert wait_until(lambda: all(h.matched() for h in hosts), WAIT)
        ctl = DistributedController(k5, method, schedule="pipelined")
        for k in range(8):
            p = team_positions(k5, k)
            tap.put(*human_msg(5, k, U_HUMAN(k)))
            tap.put(*frame_msg(k, p))
            cmds = [tap.at(KEYS.cmd(i + 1), k) for i in range(k5.n)]
            assert all(c is not None for c in cmds), f"tick {k}: missing commands"
            ref = ctl.tick(k, k / RATE, p, None, U_HUMAN(k), None)
            np.testing.assert_array_equal(np.array([[c["vx"], c["vy"]] for c in cmds]), ref.u)
            assert [c["status"] for c in cmds] == ref.status.tolist()
            # the next frame only once every bundle of this tick is in (lock step, as the
            # in-memory team runs): a robot's tick-k messages are used at tick k + 1
            assert wait_until(
                lambda k=k: all(_heard(n, k) for h in hosts for n in h.nodes), WAIT
            ), f"tick {k}: a bundle did not arrive"
        # a message for robots no process here hosts, and junk on a hosted robot's key: the
        # first is counted as not ours, the second refused by that robot's node only
        junk = KEYS.solvers(4, [9])
        tap.put(junk, b"\x00")
        tap.put(KEYS.solvers(4, [1]), b"\x00")
        assert wait_until(lambda: hosts[0].unrouted >= 1, WAIT)
        assert wait_until(lambda: hosts[0].nodes[0].drops.total == 1, WAIT)
        assert [n.drops.total for n in hosts[0].nodes[1:] + hosts[1].nodes] == [0, 0, 0, 0]
    finally:
        for h in hosts:
            h.stop()
        for t in threads:
            t.join(WAIT)
    assert not any(t.is_alive() for t in threads)
    for i in range(k5.n):  # every robot's fail-safe zero command went out at the stop
        last = tap.of(KEYS.cmd(i + 1))[-1]
        assert (last["vx"], last["vy"]) == (0.0, 0.0)


def _pipelined_agent(k5, hub, **kw):
    agent = ZenohAgent(
        AgentNode(k5, 2, method="admm", schedule="pipelined", pose_timeout=30.0),
        connect_cfg(hub.endpoint),
        **kw,
    )
    thread = threading.Thread(target=agent.serve, name="agent-2", daemon=True)
    thread.start()
    assert agent.ready.wait(WAIT), "agent did not start"
    return agent, thread


def test_a_pipelined_agent_is_not_woken_by_solver_messages_and_reads_them_at_its_next_frame(
    k5, zenoh_hub
):
    """Solver messages wait in a quiet inbox until the loop wakes for a frame: a tick only
    uses the messages of earlier ticks, and every wake-up costs a 2-core machine CPU that
    the other agents of the tick are waiting for (bench_transport_floor.py, the quiet-inbox
    rows). Junk is used as the messages because the node counts what it refuses."""
    tap = Tap(zenoh_hub.session)
    agent, thread = _pipelined_agent(k5, zenoh_hub, quiet_drain=30.0)
    try:
        assert agent.quiet_inbox and agent.wakeup_key != agent.inbox_key
        k0 = first_tick(tap, 2, lambda k: tap.put(*frame_msg(k, team_positions(k5, k))))
        woken = agent.wakeups
        for _ in range(20):
            tap.put(KEYS.solvers(3, [2]), b"\x00")
        time.sleep(0.3)  # ample time for 20 samples to cross the hub
        assert agent.wakeups == woken and agent.node.drops.total == 0, "a solver message woke it"
        tap.put(*frame_msg(k0 + 1, team_positions(k5, k0 + 1)))
        assert tap.at(KEYS.cmd(2), k0 + 1) is not None
        assert wait_until(lambda: agent.node.drops.total == 20, WAIT)
        assert agent.wakeups == woken + 1, "one wake-up for the frame, none for the messages"
    finally:
        agent.stop()
        thread.join(WAIT)
    assert not thread.is_alive()


def test_a_pipelined_agent_blocks_on_the_frames_own_channel_and_takes_human_commands_at_them(
    k5, zenoh_hub
):
    """The pipelined loop blocks on the frame key's own subscriber: no Python callback moves a
    frame into its channel (``forwarded`` stays 0). Its timer puts an empty sample with an
    attachment there, which no mocap frame has: one shaped like it from elsewhere only wakes
    the loop. The human's commands wait in a channel of their own, wake nothing, and are taken
    at the next frame."""
    tap = Tap(zenoh_hub.session)
    agent = ZenohAgent(
        AgentNode(k5, 5, method="admm", schedule="pipelined", pose_timeout=30.0),
        connect_cfg(zenoh_hub.endpoint),
        quiet_drain=30.0,
    )
    assert agent.node.view.is_human
    thread = threading.Thread(target=agent.serve, name="agent-5", daemon=True)
    thread.start()
    assert agent.ready.wait(WAIT), "agent did not start"
    try:
        assert agent.wakeup_key == KEYS.frame()
        k0 = first_tick(tap, 5, lambda k: tap.put(*frame_msg(k, team_positions(k5, k))))
        woken, timer = agent.wakeups, agent.timer_wakes
        forger = zenoh_hub.session.declare_publisher(KEYS.frame())
        forger.put(b"", attachment=b"wake")  # the timer's shape: a wake-up, nothing else
        assert wait_until(lambda: agent.timer_wakes == timer + 1, WAIT)
        assert agent.wakeups == woken + 1 and agent.node.drops.total == 0
        assert tap.at(KEYS.cmd(5), k0 + 1, timeout=0.2) is None, "a wake is not a tick"
        tap.put(*human_msg(5, k0, (0.05, -0.02)))
        time.sleep(0.3)  # ample time to cross the hub
        assert agent.node.human is None and agent.wakeups == woken + 1, "a human command woke it"
        tap.put(*frame_msg(k0 + 1, team_positions(k5, k0 + 1)))
        assert tap.at(KEYS.cmd(5), k0 + 1) is not None
        assert agent.node.human is not None and agent.node.human[:2] == (0.05, -0.02)
        assert agent.wakeups == woken + 2 and agent.forwarded == 0
        forger.put(b"\x00")  # a frame without an attachment is a frame: refused, counted
        assert wait_until(lambda: agent.node.drops.total == 1, WAIT)
    finally:
        agent.stop()
        thread.join(WAIT)
    assert not thread.is_alive()


def test_a_pipelined_agent_standing_idle_still_drains_its_quiet_inbox(k5, zenoh_hub):
    """No frame comes (the robot is idle): the quiet inbox is still read every
    ``quiet_drain`` seconds, so a flood cannot fill it and stall Zenoh's receive thread."""
    tap = Tap(zenoh_hub.session)
    agent, thread = _pipelined_agent(k5, zenoh_hub, quiet_drain=0.05)
    try:
        for _ in range(20):
            tap.put(KEYS.solvers(3, [2]), b"\x00")
        assert wait_until(lambda: agent.node.drops.total == 20, WAIT)
        assert tap.of(KEYS.cmd(2)) == [], "no frame, no tick: nothing was commanded"
    finally:
        agent.stop()
        thread.join(WAIT)
    assert not thread.is_alive()


def test_zenoh_agent_drops_malformed_payloads_counts_them_and_keeps_its_command(
    k5, zenoh_hub, agents
):
    tap = Tap(zenoh_hub.session)
    agents.start(k5, 2, method="half", state_timeout=2.0)
    k0 = first_tick(tap, 2, lambda k: scripted_tick(tap, k, team_positions(k5, k)))
    expected: dict[str, int] = {}
    for k in range(k0 + 1, k0 + 4):
        p = team_positions(k5, k)
        for key, payload, reason in malformed(k):
            tap.put(key, payload)
            expected[reason] = expected.get(reason, 0) + 1
        scripted_tick(tap, k, p)
        cmd = tap.at(KEYS.cmd(2), k)
        ref = DistributedController(k5, "half").tick(k, k / RATE, p, None, np.zeros(2), None)
        assert (cmd["vx"], cmd["vy"], cmd["status"]) == (ref.u[1, 0], ref.u[1, 1], ref.status[1])
    scripted_tick(tap, k0 + 4, team_positions(k5, k0 + 4))  # a clean tick after the last junk
    tel = tap.at(KEYS.telemetry(2), k0 + 4)
    assert tel["dropped"] == expected


def test_zenoh_agent_with_a_stale_pose_commands_zero_and_a_silent_neighbour_triggers_degraded(
    k5, zenoh_hub, agents
):
    tap = Tap(zenoh_hub.session)
    agents.start(k5, 2, method="half", state_timeout=0.05, pose_timeout=0.2)
    k0 = first_tick(tap, 2, lambda k: scripted_tick(tap, k, team_positions(k5, k)))
    p = team_positions(k5, k0 + 1)
    # the pose is 0.5 s older than the clock: STALE, zero, and no state published for the tick
    tap.put(*pose_msg(2, k0 + 1, *p[1], stamp=(k0 + 1) / RATE - 0.5))
    tap.put(*clock_msg(k0 + 1))
    cmd = tap.at(KEYS.cmd(2), k0 + 1)
    assert (cmd["vx"], cmd["vy"], cmd["wz"], cmd["status"]) == (0.0, 0.0, 0.0, Status.STALE)
    assert tap.at(KEYS.state(2), k0 + 1, timeout=0.0) is None
    # neighbour 3 stops publishing its state: zero command, DEGRADED, and telemetry says who
    for k in (k0 + 2, k0 + 3):
        scripted_tick(tap, k, team_positions(k5, k), silent=(3,))
        cmd = tap.at(KEYS.cmd(2), k)
        assert (cmd["vx"], cmd["vy"], cmd["status"]) == (0.0, 0.0, Status.DEGRADED)
        tel = tap.at(KEYS.telemetry(2), k)
        assert tel["missing"] == [3] and tel["step_us"] >= 50e3 * 0.9
    # it comes back: the robot moves again
    p = team_positions(k5, k0 + 4)
    scripted_tick(tap, k0 + 4, p)
    ref = DistributedController(k5, "half").tick(k0 + 4, 0.0, p, None, np.zeros(2), None)
    cmd = tap.at(KEYS.cmd(2), k0 + 4)
    assert (cmd["vx"], cmd["vy"], cmd["status"]) == (ref.u[1, 0], ref.u[1, 1], ref.status[1])


# ------------------------------------------------------------------ the real process


def test_agent_process_fails_safe_and_exits_0_within_2_s_of_sigterm(
    k5, zenoh_hub, liveliness_watch, tmp_path
):
    alive = KEYS.alive("agent", 2)
    watch = liveliness_watch(KEYS.alive("agent", "*"))
    tap = Tap(zenoh_hub.session)
    err = open(tmp_path / "agent.err", "wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cbfmix",
            "agent",
            str(K5),
            "--id",
            "2",
            "--method",
            "half",
            "--schedule",
            "lockstep",
            "--state-timeout",
            "2",
            "--connect",
            zenoh_hub.endpoint,
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=err,
    )
    try:
        assert watch.wait(alive, True, timeout=60.0), (tmp_path / "agent.err").read_text()
        k0 = first_tick(tap, 2, lambda k: scripted_tick(tap, k, team_positions(k5, k)))
        assert tap.at(KEYS.cmd(2), k0)["status"] not in (Status.STALE, Status.DEGRADED)
        n_before = len(tap.of(KEYS.cmd(2)))
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10.0)
        dt = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
    log = (tmp_path / "agent.err").read_text()
    assert rc == 0, log
    assert dt < 2.0, f"exit took {dt:.2f} s"
    assert watch.wait(alive, False, timeout=5.0), "liveliness token still there"
    assert wait_until(lambda: len(tap.of(KEYS.cmd(2))) > n_before, 5.0), (
        "no zero command on shutdown"
    )
    last = tap.of(KEYS.cmd(2))[-1]
    assert (last["vx"], last["vy"], last["wz"], last["status"]) == (0.0, 0.0, 0.0, Status.STOPPED)
