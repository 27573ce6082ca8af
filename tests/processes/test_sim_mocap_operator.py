"""The sim, mocap, operator and router processes, each run as a real subprocess over Zenoh.

The hub is conftest's ``zenoh_hub`` (an in-process peer session listening on a fresh 127.0.0.1
port; the processes connect to it and gossip meshes them), except in the router test, where a
``cbfmix router`` subprocess is the hub between two client sessions. Waits are on received
samples, matching status and liveliness, never bare sleeps. Every process is stopped with
SIGTERM and must exit 0 within 2 s with no child processes.
"""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml

zenoh = pytest.importorskip("zenoh")

from cbfmix.mocap_bridge.bridge import MocapModel, PoseBridge  # noqa: E402
from cbfmix.mocap_bridge.source import PoseFrame  # noqa: E402
from cbfmix.operator.keyboard import KeyDecoder, KeyTeleop  # noqa: E402

from cbfmix.protocol import Keys, encode  # noqa: E402
from cbfmix.transport import free_port, make_config, open_session  # noqa: E402

K = Keys()
TIMEOUT = 15.0  # generous: a loaded 2-core machine starts a Python process in 1-3 s
STOP_WITHIN = 2.0  # [s] every process exits this soon after SIGTERM


# ------------------------------------------------------------------ fixtures and helpers


def scenario(tmp_path: Path, name: str = "t2", **extra) -> Path:
    """Two robots, robot 2 human-driven (scripted legs), one scripted extra agent."""
    d = {
        "name": name,
        "robots": {"start": [[0.0, 0.0], [2.0, 0.0]], "start_yaw": [0.0, 0.5]},
        "formation": {"shape": [[0, 0], [2, 0]], "edges": [[1, 2]]},
        "safety": {"alpha": 1.0},
        "human": {
            "robot": 2,
            "input": {"script": [{"t": 0.2, "v": [0.5, 0]}, {"t": 0.6, "v": [0, -0.3]}]},
        },
        "extra_agents": [
            {
                "start": [5.0, 5.0],
                "radius": 0.5,
                "max_speed": [0.5, 0.5],
                "script": [{"t": 0, "v": [0.1, 0]}],
            }
        ],
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 200, "duration_s": 10},
    }
    for k, v in extra.items():
        if v is None:
            d.pop(k, None)
        else:
            d[k] = v
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


class Collector:
    """Every decodable sample of a key expression, per key, with its monotonic receipt time.

    The callback only appends; waits re-check cheap predicates (``count``, ``last``), so the
    zenoh callback thread is never held up by a test scanning thousands of samples.
    """

    def __init__(self, session, keyexpr: str):
        self.by_key: dict[str, list[dict]] = {}
        self.received: dict[str, list[float]] = {}
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(keyexpr, self._on)

    def _on(self, s) -> None:
        try:
            msg = msgpack.unpackb(s.payload.to_bytes())
        except Exception:  # noqa: BLE001
            return
        key = str(s.key_expr)
        with self.cond:
            self.by_key.setdefault(key, []).append(msg)
            self.received.setdefault(key, []).append(time.monotonic())
            self.cond.notify_all()

    def of(self, key: str) -> list[dict]:
        with self.cond:
            return list(self.by_key.get(key, ()))

    def count(self, key: str) -> int:
        return len(self.by_key.get(key, ()))

    def last(self, key: str, field: str, default=None):
        msgs = self.by_key.get(key)
        return msgs[-1][field] if msgs else default

    def wait(self, pred: Callable[[], bool], timeout: float = TIMEOUT, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for {what or pred}")
                self.cond.wait(left)


class Hub:
    """The test's listening peer session plus the processes it started."""

    def __init__(self, session, endpoint: str, tmp_path: Path):
        self.session, self.endpoint, self.tmp = session, endpoint, tmp_path
        self.procs: list[subprocess.Popen] = []
        self.seen = Collector(session, "cbfmix/**")
        self.alive = None  # conftest's LivelinessWatch on every cbfmix/alive token

    def spawn(self, *args: str, stdin=None, connect: bool = True) -> subprocess.Popen:
        log = self.tmp / f"proc{len(self.procs)}.err"
        cmd = [sys.executable, "-m", "cbfmix", *args]
        if connect:
            cmd += ["--connect", self.endpoint]
        p = subprocess.Popen(
            cmd,
            stdin=stdin if stdin is not None else subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=open(log, "wb"),
        )
        p.log = log  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    def publisher(self, key: str):
        """A publisher whose remote subscriber is already matched (puts are not lost); remote
        only, or the hub's own catch-all collector would count as the match."""
        pub = self.session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE)
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        if not pub.matching_status.matching:
            assert matched.wait(TIMEOUT), f"no subscriber for {key}"
        listener.undeclare()
        return pub


def stderr_of(p: subprocess.Popen) -> str:
    log = getattr(p, "log", None)
    return Path(log).read_text(errors="replace") if log else ""


def terminate(p: subprocess.Popen) -> float:
    """SIGTERM; assert exit 0 within STOP_WITHIN seconds and no child processes; the time taken."""
    psutil = pytest.importorskip("psutil")
    assert p.poll() is None, f"process already exited ({p.returncode}): {stderr_of(p)}"
    assert psutil.Process(p.pid).children(recursive=True) == []
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    try:
        rc = p.wait(STOP_WITHIN)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        raise AssertionError(f"no exit within {STOP_WITHIN} s of SIGTERM: {stderr_of(p)}") from None
    dt = time.monotonic() - t0
    assert rc == 0, stderr_of(p)
    return dt


@pytest.fixture
def hub(process_hub):
    return process_hub


def truth_at(msgs: list[dict], stamp: float) -> dict:
    hits = [m for m in msgs if abs(m["stamp"] - stamp) < 1e-9]
    assert hits, f"no truth at t = {stamp}"
    return hits[0]


def _cmd(rid: int, seq: int, vx: float, vy: float, **over) -> bytes:
    fields = {
        "id": rid,
        "seq": seq,
        "stamp": 0.0,
        "vx": vx,
        "vy": vy,
        "wz": 0.0,
        "status": 0,
        **over,
    }
    return encode("cmd", **fields)


# ------------------------------------------------------------------ sim


def test_sim_waits_for_start_then_integrates_a_constant_command_and_stops_on_request(hub, tmp_path):
    # every command here is stamped 0: the source-time rule is off (tested on its own below)
    p = hub.spawn("sim", str(scenario(tmp_path)), "--cmd-timeout", "2.0", "--cmd-max-age", "1e6")
    assert hub.alive.wait(K.alive("sim", 0), timeout=TIMEOUT), stderr_of(p)
    truth = K.truth()
    hub.seen.wait(lambda: hub.seen.count(truth) >= 20, what="truth before start")
    before = hub.seen.of(truth)
    assert all(m["stamp"] == 0.0 and m["p"] == [0.0, 0.0, 2.0, 0.0] for m in before)
    assert before[0]["yaw"] == [0.0, 0.5] and before[0]["extra"] == [5.0, 5.0]

    pub = hub.publisher(K.cmd(1))
    stop, first = threading.Event(), threading.Event()

    def commands():  # robot 1: constant (0.5, -0.25) m/s at 100 Hz; robot 2 gets nothing
        k = 0
        while not stop.is_set():
            pub.put(_cmd(1, k, 0.5, -0.25))
            first.set()
            k += 1
            stop.wait(0.01)

    th = threading.Thread(target=commands, daemon=True)
    control = hub.publisher(K.control())
    th.start()
    try:
        # a command is on its way before the start (same session and link: delivered in order)
        assert first.wait(TIMEOUT)
        control.put(encode("control", id=0, seq=0, stamp=0.0, command="start"))
        hub.seen.wait(lambda: hub.seen.last(truth, "stamp", 0) >= 1.0, what="sim t = 1 s")
    finally:
        stop.set()
        th.join()
    msgs = hub.seen.of(truth)
    at1 = truth_at(msgs, 1.0)
    assert at1["step"] == 200
    np.testing.assert_allclose(at1["p"], [0.5, -0.25, 2.0, 0.0], atol=1e-9)  # p' = u, exactly
    np.testing.assert_allclose(at1["extra"], [5.1, 5.0], atol=1e-9)  # extra agent on its script
    # one truth message per sim step, paced by the wall clock
    stamps = [m["stamp"] for m in msgs if m["stamp"] > 0]
    assert np.allclose(np.diff(stamps), 0.005)
    wall = truth_at(msgs, 1.0)["wall"] - truth_at(msgs, 0.5)["wall"]
    assert 0.4 < wall < 0.65, wall

    control.put(encode("control", id=0, seq=1, stamp=0.0, command="stop"))
    assert p.wait(TIMEOUT) == 0
    assert "stopped at t =" in stderr_of(p)
    assert hub.alive.wait(K.alive("sim", 0), alive=False)


def test_sim_watchdog_stops_a_robot_and_malformed_commands_are_ignored(hub, tmp_path):
    # default wall watchdog 0.25 s; the commands are stamped 0, so the source-time rule is off
    p = hub.spawn("sim", str(scenario(tmp_path)), "--autostart", "--cmd-max-age", "1e6")
    truth = K.truth()
    pub1, pub2 = hub.publisher(K.cmd(1)), hub.publisher(K.cmd(2))
    # robot 2 only ever receives garbage: it must not move
    bad = [
        b"\xc1\xff not msgpack",
        msgpack.packb([1, 2, 3]),
        msgpack.packb(
            {"v": 2, "id": 2, "seq": 0, "stamp": 0.0, "vx": 1.0, "vy": 0.0, "wz": 0.0, "status": 0}
        ),
        _cmd(2, 0, math.nan, 0.0),
        _cmd(2, 0, math.inf, 0.0),
        _cmd(2, 0, 1.0, 0.0, status=True),
        _cmd(1, 0, 1.0, 0.0),  # robot 1 speaking on robot 2's key
        msgpack.packb({"v": 1, "id": 2, "seq": 0, "stamp": 0.0, "vx": 1.0}),  # missing fields
    ]
    for b in bad:
        pub2.put(b)
    hub.publisher(K.cmd(7)).put(_cmd(7, 0, 1.0, 1.0))  # a robot the scenario does not have
    t_send_end = None
    for k in range(40):  # robot 1: 0.4 m/s, one command per 2 sim steps (about 0.4 s)
        pub1.put(_cmd(1, k, 0.4, 0.0))
        n = hub.seen.count(truth)
        hub.seen.wait(lambda n=n: hub.seen.count(truth) > n + 1, what="truth")
        t_send_end = time.time()
    for b in bad:
        pub2.put(b)
    # watchdog: within cmd-timeout (+ slack for a loaded machine) robot 1 stands still
    hub.seen.wait(lambda: hub.seen.last(truth, "wall", 0) > t_send_end + 1.0, what="1 s later")
    msgs = hub.seen.of(truth)
    x_last_cmd = max((m for m in msgs if m["wall"] <= t_send_end), key=lambda m: m["stamp"])["p"][0]
    later = [m for m in msgs if m["wall"] > t_send_end + 0.6]
    assert later and len({m["p"][0] for m in later}) == 1, "robot 1 still moving after the watchdog"
    assert x_last_cmd > 0.05  # it did move while commanded
    assert later[0]["p"][0] - x_last_cmd <= 0.4 * (0.25 + 0.25)  # at most timeout + slack of motion
    assert all(m["p"][2:] == [2.0, 0.0] for m in msgs), "robot 2 moved on a malformed command"
    terminate(p)
    err = stderr_of(p)
    for reason in (
        "undecodable",
        "not a map",
        "wrong version",
        "bad field",
        "sender mismatch",
        "missing field",
        "unknown robot",
    ):
        assert reason in err, err


def _sim_node(tmp_path: Path, **scenario_extra):
    from cbfmix.sim.main import SimNode

    from cbfmix.scenario import load_scenario

    node = SimNode(load_scenario(scenario(tmp_path, **scenario_extra)), cmd_timeout=10.0)
    node.started = True
    return node


def test_sim_node_applies_a_command_only_within_its_own_control_period(tmp_path):
    node = _sim_node(tmp_path)  # control at 50 Hz: the window is one period, 0.02 s
    assert node.cmd_max_age == pytest.approx(0.02)
    assert node.on_cmd(K.cmd(1), _cmd(1, 0, 0.3, 0.1, stamp=0.0), 0.0)
    assert node.on_cmd(K.cmd(2), _cmd(2, 0, 0.2, 0.0, stamp=0.5), 0.0)  # from the future
    applied = []
    for k in range(12):  # sim steps of 5 ms; the wall clock stays fresh (timeout 10 s)
        node.step(0.001 * k)
        applied.append(node.u_applied.copy())
    applied = np.array(applied)
    # robot 1: applied at sim times 0 .. 0.015 (4 steps), zero from 0.02 (the next period)
    assert (applied[:4, 0] == [0.3, 0.1]).all() and (applied[4:, 0] == 0.0).all()
    # robot 2: its stamp is 0.5 s ahead of sim time: never applied
    assert (applied[:, 1] == 0.0).all()
    assert node.refused["expired"] == 2
    np.testing.assert_allclose(node.plant.p[0], [0.3 * 0.02, 0.1 * 0.02], atol=1e-12)
    assert node.truth_fields()["refused"] == {"expired": 2, "out of range": 0}
    # a fresh command (stamp = sim time) is applied again, and is not counted
    t = node.plant.t
    assert node.on_cmd(K.cmd(1), _cmd(1, 1, -0.1, 0.0, stamp=t), 1.0)
    node.step(1.0)
    assert node.truth_fields()["applied"][:2] == [-0.1, 0.0]
    assert node.refused["expired"] == 2
    # an older command arriving after it (out of order) is dropped and changes nothing
    assert not node.on_cmd(K.cmd(1), _cmd(1, 2, 0.9, 0.0, stamp=t - 0.01), 1.0)
    node.step(1.0)
    assert node.truth_fields()["applied"][:2] == [-0.1, 0.0]
    assert node.drops.as_dict() == {"older than the held command": 1}


def test_sim_node_refuses_non_finite_and_too_fast_commands_with_a_zero(tmp_path):
    node = _sim_node(tmp_path, safety={"alpha": 1.0, "max_speed": 0.5})
    assert node.on_cmd(K.cmd(1), _cmd(1, 0, 0.4, 0.0), 0.0)
    node.step(0.0)
    assert node.u_applied[0].tolist() == [0.4, 0.0]
    # faster than the speed box: refused, the held command becomes zero (not the previous one)
    assert not node.on_cmd(K.cmd(1), _cmd(1, 1, 0.0, -0.5000001), 0.0)
    node.step(0.0)
    assert node.u_applied[0].tolist() == [0.0, 0.0]
    # on the box (and within the 1e-9 relative tolerance): applied
    assert node.on_cmd(K.cmd(1), _cmd(1, 2, 0.5 * (1 + 1e-10), -0.5), 0.0)
    node.step(0.0)
    assert node.u_applied[0].tolist() == [0.5 * (1 + 1e-10), -0.5]
    # not finite: refused with a zero as well, counted out of range (not a plain drop)
    bad = msgpack.packb(
        {"v": 1, "id": 1, "seq": 3, "stamp": 0.0, "vx": math.nan, "vy": 0.0, "wz": 0.0,
         "status": 0}
    )  # fmt: skip
    assert not node.on_cmd(K.cmd(1), bad, 0.0)
    node.step(0.0)
    assert node.u_applied[0].tolist() == [0.0, 0.0]
    assert node.refused["out of range"] == 2 and node.refused["expired"] == 0
    assert node.drops.total == 0
    # a non-finite command on another robot's key is a sender mismatch, not a refusal
    assert not node.on_cmd(K.cmd(2), bad, 0.0)
    assert node.refused["out of range"] == 2 and node.drops.counts["bad field"] == 1
    # without a speed box any finite speed is applied
    free = _sim_node(tmp_path)
    assert free.scenario.safety.max_speed is None
    assert free.on_cmd(K.cmd(1), _cmd(1, 0, 7.0, 0.0), 0.0)


def test_sim_process_applies_fresh_commands_refuses_old_and_too_fast_ones(hub, tmp_path):
    scn = scenario(tmp_path, safety={"alpha": 1.0, "max_speed": 0.5})
    p = hub.spawn("sim", str(scn), "--autostart", "--cmd-timeout", "100", "--cmd-max-age", "0.2")
    truth = K.truth()
    pub1, pub2 = hub.publisher(K.cmd(1)), hub.publisher(K.cmd(2))
    hub.seen.wait(lambda: hub.seen.last(truth, "stamp", 0) >= 0.5, what="sim t = 0.5 s")
    pub1.put(_cmd(1, 0, 0.3, 0.0, stamp=0.0))  # computed from a pose 0.5 s old: expired
    pub2.put(_cmd(2, 0, 0.6, 0.0, stamp=hub.seen.last(truth, "stamp")))  # too fast
    hub.seen.wait(
        lambda: (
            hub.seen.last(truth, "refused", {}).get("expired", 0) >= 1
            and hub.seen.last(truth, "refused", {}).get("out of range", 0) >= 1
        ),
        what="both refusals in the truth",
    )
    # a fresh command (stamped with the newest sim time) is applied: it shows in the truth
    t = hub.seen.last(truth, "stamp")
    pub1.put(_cmd(1, 1, 0.25, -0.1, stamp=t))
    hub.seen.wait(
        lambda: hub.seen.last(truth, "applied", [0.0])[:2] == [0.25, -0.1],
        what="the fresh command applied",
    )
    msgs = hub.seen.of(truth)
    assert all(m["applied"][2:] == [0.0, 0.0] for m in msgs), "robot 2's command was applied"
    assert all(m["p"][2:] == [2.0, 0.0] for m in msgs)
    first = next(i for i, m in enumerate(msgs) if m["applied"][:2] != [0.0, 0.0])
    assert msgs[first - 1]["p"][:2] == [0.0, 0.0]  # robot 1 never moved on its expired command
    terminate(p)
    err = stderr_of(p)
    assert "1 expired" in err and "1 out of range" in err, err


# ------------------------------------------------------------------ mocap


def test_mocap_rate_dropout_latency_and_clock(hub, tmp_path):
    scn = scenario(tmp_path, mocap={"rate_hz": 100, "dropout": 0.2, "latency_s": 0.03})
    sim = hub.spawn("sim", str(scn))
    mocap = hub.spawn("mocap", str(scn), "--source", "sim", "--seed", "3")
    assert hub.alive.wait(K.alive("mocap", 0), timeout=TIMEOUT), stderr_of(mocap)
    # the mocap keeps publishing the frozen world before start; start once it is there
    hub.seen.wait(lambda: hub.seen.count(K.pose(1)) >= 3, what="poses before start")
    assert {m["stamp"] for m in hub.seen.of(K.pose(1))} == {0.0}
    hub.publisher(K.control()).put(encode("control", id=0, seq=0, stamp=0.0, command="start"))
    hub.seen.wait(lambda: hub.seen.last(K.clock(), "stamp", 0) >= 2.0, what="clock at 2 s")
    assert terminate(mocap) < STOP_WITHIN
    assert terminate(sim) < STOP_WITHIN
    assert hub.alive.wait(K.alive("mocap", 0), alive=False)

    truth = {round(m["stamp"] * 200): m for m in hub.seen.of(K.truth())}
    expected = received = 0
    lat = []
    for rid, key in ((1, K.pose(1)), (2, K.pose(2)), (3, K.extra(1))):
        moving = [m for m in hub.seen.of(key) if 0 < m["stamp"] <= 1.8]
        frames = [m["frame"] for m in moving]
        assert frames == sorted(set(frames)), "frames out of order or repeated"
        off = [
            (m["stamp"], f)
            for m, f in zip(moving, frames, strict=True)
            if abs(m["stamp"] - f / 100) > 1e-9
        ]
        assert not off, (off[:5], stderr_of(mocap))
        expected += frames[-1] - frames[0] + 1
        received += len(frames)
        for m in moving:
            t = truth[round(m["stamp"] * 200)]
            released = truth[round((m["stamp"] + 0.03) * 200)]
            if rid <= 2:
                assert (m["x"], m["y"], m["yaw"]) == (
                    t["p"][2 * rid - 2],
                    t["p"][2 * rid - 1],
                    t["yaw"][rid - 1],
                )
            else:
                assert (m["x"], m["y"]) == tuple(t["extra"])
            assert m["wall"] >= released["wall"]  # held until sim time stamp + latency
            lat.append(m["wall"] - t["wall"])
    frac = 1 - received / expected
    sigma = math.sqrt(0.2 * 0.8 / expected)
    assert abs(frac - 0.2) < 4 * sigma, (frac, expected)
    # (the wall-clock latency itself, about 30 ms here, is a benchmark's business: a loaded
    # machine measured 0.15 s once; the order above, released only after the truth of sim time
    # stamp + latency, is the behaviour)
    assert float(np.median(lat)) > 0.0

    # clock: every tick once, in order, at 50 Hz, after the poses of its instant
    clock = hub.seen.of(K.clock())
    ticks = [m["tick"] for m in clock]
    assert ticks == list(range(ticks[0], ticks[-1] + 1)) and ticks[0] <= 1
    assert all(abs(m["stamp"] - m["tick"] / 50) < 1e-12 for m in clock)
    running = [m for m in clock if m["tick"] >= 1]
    # one clock per 1/50 s of *source* time (the wall-clock rate depends on the machine's load)
    gaps = [b["stamp"] - a["stamp"] for a, b in zip(running[:-1], running[1:], strict=True)]
    assert gaps and all(abs(g - 0.02) < 1e-9 for g in gaps), gaps[:5]
    poses = hub.seen.of(K.pose(1)) + hub.seen.of(K.pose(2))
    for c in running[:80]:
        due = [m for m in poses if abs(m["stamp"] + 0.03 - c["stamp"]) < 1e-9]
        assert all(m["wall"] <= c["wall"] for m in due)
    # (frames per wall second, about 100 here, is a benchmark's business; the stamps above are
    # frame / 100 exactly: 100 Hz of source time)


def _frame(t: float, p, extra=((0.0, 0.0),)) -> PoseFrame:
    p = np.asarray(p, float)
    e = np.asarray(extra, float)
    return PoseFrame(t, p, np.zeros(len(p)), e, np.ones(len(p), bool), np.ones(len(e), bool), 0.0)


def test_pose_bridge_noise_is_seeded_and_has_the_configured_spread():
    def run(seed):
        b = PoseBridge(MocapModel(rate_hz=200, noise_std=0.02), control_rate_hz=50, seed=seed)
        out = []
        for k in range(2000):
            out += [
                o
                for o in b.process(_frame(k / 200, [[1.0, 2.0]]), wall=k / 200)
                if o.kind == "pose"
            ]
        return np.array([[o.x, o.y] for o in out])

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    err = a - [1.0, 2.0]
    assert len(a) == 2000 and np.all(np.abs(err.mean(axis=0)) < 0.002)
    assert np.all(np.abs(err.std(axis=0) - 0.02) < 0.002)


def test_pose_bridge_clock_skips_no_tick_and_never_replays_one():
    b = PoseBridge(MocapModel(rate_hz=100), control_rate_hz=50)
    kinds = []
    for k in [0, 0, 0, 1, 2, 3, 4, 13, 14, 16]:  # sim steps at 200 Hz; 5..12 lost
        kinds.append(
            [(o.kind, o.index) for o in b.process(_frame(k / 200, [[0, 0]]), wall=k / 200)]
        )
    clock = [i for step in kinds for kind, i in step if kind == "clock"]
    assert clock == [0, 1, 3, 4]  # tick 2 (t = 0.04) was never reached: not replayed late
    assert b.skipped_ticks == 1
    assert kinds[6] == [("pose", 1), ("extra", 1), ("clock", 1)]  # poses first, then the tick
    assert kinds[1] == kinds[2] == []  # frozen time, same wall instant: no re-sample yet
    # a restarted source (time goes back) starts over
    out = [(o.kind, o.index) for o in b.process(_frame(0.0, [[0, 0]]), wall=100)]
    assert ("clock", 0) in out and b.resets == 1


# ------------------------------------------------------------------ operator


def test_operator_plays_the_script_on_the_published_clock(hub, tmp_path):
    p = hub.spawn("operator", str(scenario(tmp_path)), "--input", "script")
    assert hub.alive.wait(K.alive("operator", 0), timeout=TIMEOUT), stderr_of(p)
    key = K.human(2)
    hub.seen.wait(lambda: hub.seen.count(key) >= 5, what="human commands")
    first = hub.seen.of(key)
    assert all((m["id"], m["stamp"], m["vx"], m["vy"]) == (2, 0.0, 0.0, 0.0) for m in first)
    clock = hub.publisher(K.clock())
    clock.put(b"garbage")  # dropped
    clock.put(encode("clock", id=0, seq=0, stamp=math.nan, tick=3))  # dropped
    for seq, (tick, want) in enumerate([(5, (0.0, 0.0)), (15, (0.5, 0.0)), (50, (0.0, -0.3))]):
        stamp = tick / 50
        clock.put(encode("clock", id=0, seq=seq, stamp=stamp, tick=tick))
        hub.seen.wait(lambda s=stamp: hub.seen.last(key, "stamp") == s, what=f"t={stamp}")
        got = [m for m in hub.seen.of(key) if m["stamp"] == stamp]
        assert all((m["vx"], m["vy"]) == want for m in got), (stamp, got[:2])
    n = 30  # rate over n messages
    c = hub.seen.count(key)
    hub.seen.wait(lambda: hub.seen.count(key) >= c + n, what=f"{n} more")
    msgs = hub.seen.of(key)
    assert all(math.isfinite(m["stamp"]) for m in msgs)
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs)
    rate = (n - 1) / (msgs[-1]["wall"] - msgs[-n]["wall"])
    assert 40 < rate < 60, rate
    terminate(p)
    last = hub.seen.of(key)[-1]
    assert (last["vx"], last["vy"]) == (0.0, 0.0)  # a final zero on exit
    assert "clock drops {'undecodable': 1, 'bad field': 1}" in stderr_of(p)


def test_operator_refuses_a_scenario_without_a_human(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "cbfmix", "operator", str(scenario(tmp_path, human=None))],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert r.returncode == 2 and "has no human" in r.stderr
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cbfmix",
            "operator",
            str(scenario(tmp_path)),
            "--input",
            "keyboard",
        ],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert r.returncode == 2 and "needs a terminal" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "cbfmix", "sim", str(tmp_path / "missing.yaml")],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert r.returncode == 2 and "cannot read file" in r.stderr


def test_key_decoder_reads_arrows_letters_and_split_sequences():
    d = KeyDecoder()
    assert d.feed(b"\x1b[A\x1b[B\x1b[C\x1b[D") == ["up", "down", "right", "left"]
    assert d.feed(b"\x1bOA") == ["up"]  # application cursor mode
    assert d.feed(b"wAsd q\x03") == ["w", "a", "s", "d", "space", "q", "ctrl-c"]
    assert d.feed(b"\x1b[") == [] and d.feed(b"A") == ["up"]  # split across reads
    assert d.feed(b"\x1b") == [] and d.feed(b"[1;5C") == []  # ctrl-arrow: consumed, ignored
    assert d.feed(b"\x1bx12\xff") == ["x"]  # lone escape and noise ignored


def test_key_teleop_holds_keys_sums_directions_and_decays_to_zero():
    kt = KeyTeleop(forward=0.6, backward=0.3, lateral=0.4, hold_s=0.4)
    assert kt.command(0.0) == (0.0, 0.0)
    kt.press("up", 1.0)
    assert kt.command(1.0) == (0.6, 0.0) and kt.command(1.39) == (0.6, 0.0)
    assert kt.command(1.41) == (0.0, 0.0)  # not re-pressed: released after hold_s
    kt.press("w", 2.0)
    kt.press("up", 2.1)  # an arrow and its letter count once
    assert kt.command(2.2) == (0.6, 0.0)
    kt.press("left", 2.2)
    assert kt.command(2.3) == (0.6, 0.4)  # diagonal
    kt.press("s", 2.3)
    assert kt.command(2.35) == (0.0, 0.4)  # opposite keys cancel
    kt.press("space", 2.36)
    assert kt.command(2.37) == (0.0, 0.0)  # space stops everything at once
    kt.press("down", 3.0)
    kt.press("d", 3.0)
    assert kt.command(3.1) == (-0.3, -0.4)  # backward and lateral rates
    # auto-repeat keeps a key held
    for k in range(10):
        kt.press("right", 4.0 + 0.1 * k)
    assert kt.command(4.95) == (0.0, -0.4) and kt.command(5.31) == (0.0, 0.0)
    kt.press("x", 6.0)
    assert kt.command(6.0) == (0.0, 0.0) and not kt.quit
    kt.press("q", 6.1)
    assert kt.quit
    with pytest.raises(ValueError):
        KeyTeleop(hold_s=0)


def test_operator_keyboard_teleop_through_a_pty(hub, tmp_path):
    master, slave = os.openpty()  # no fork: a pty as the child's stdin
    try:
        before = termios.tcgetattr(slave)
        p = hub.spawn(
            "operator",
            str(scenario(tmp_path)),
            "--input",
            "keyboard",
            "--forward",
            "0.7",
            "--hold",
            "0.5",
            stdin=slave,
        )
        key = K.human(2)
        hub.seen.wait(lambda: hub.seen.count(key) >= 3, what="keyboard commands")
        assert hub.seen.of(key)[0]["input"] == "keyboard"
        os.write(master, b"\x1b[A")  # up arrow
        hub.seen.wait(lambda: hub.seen.last(key, "vx") == 0.7, what="forward")
        os.write(master, b" ")  # stop
        hub.seen.wait(lambda: hub.seen.last(key, "vx") == 0.0, what="stop")
        os.write(master, b"a")
        hub.seen.wait(lambda: hub.seen.last(key, "vy") == 0.5, what="lateral")
        # without input it decays to zero after hold_s
        hub.seen.wait(lambda: hub.seen.last(key, "vy") == 0.0, what="decay")
        os.write(master, b"\x03")  # Ctrl-C: a byte in raw mode (this pty is no controlling tty)
        assert p.wait(TIMEOUT) == 0, stderr_of(p)
        assert "space = stop" in stderr_of(p)
        after = termios.tcgetattr(slave)
        assert after[3] == before[3] and after[0] == before[0]  # ICANON, ECHO, ISIG, IXON back
    finally:
        os.close(master)
        os.close(slave)


# ------------------------------------------------------------------ router


def test_router_routes_between_two_clients_and_stops_on_sigterm(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    p = subprocess.Popen(
        [sys.executable, "-m", "cbfmix", "router", "--listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        ready, _, _ = select.select([p.stderr], [], [], TIMEOUT)  # the router's "listening" line
        assert ready, "router did not start"
        assert b"listening on " + endpoint.encode() in p.stderr.readline()
        client = make_config(mode="client", connect=[endpoint])
        with open_session(client) as a, open_session(client) as b:
            alive = a.liveliness().get(K.alive("router", "*"), timeout=5.0)
            assert [str(r.ok.key_expr) for r in alive if r.ok] == [K.alive("router", 0)]
            got = Collector(a, "cbfmix/test/**")
            pub = b.declare_publisher("cbfmix/test/x")
            matched = threading.Event()
            listener = pub.declare_matching_listener(
                lambda st: matched.set() if st.matching else None
            )
            assert pub.matching_status.matching or matched.wait(TIMEOUT)
            for k in range(5):
                pub.put(msgpack.packb({"k": k}))
            got.wait(lambda: got.count("cbfmix/test/x") >= 5, what="routed samples")
            assert [m["k"] for m in got.of("cbfmix/test/x")] == list(range(5))
            listener.undeclare()
        assert terminate(p) < STOP_WITHIN
        assert b"stopped" in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()


def test_the_sim_source_reads_truth_on_its_own_thread_and_drops_bad_messages(zenoh_hub):
    """The mocap bridge's sim source: truth from another session comes out as a frame; garbage,
    a wrong shape and an empty payload are dropped and counted (nothing else changes); with no
    truth at all, next_frame returns None within its timeout plus one wake, and close() stops
    the waker."""
    from cbfmix.mocap_bridge.sim_source import WAKE_EVERY, SimSource

    from cbfmix.scenario import load_scenario
    from tests.processes.conftest import wait_matching

    scn = load_scenario(Path(__file__).resolve().parents[2] / "config/scenarios/k5_huil.yaml")
    keys = Keys()
    src = SimSource(zenoh_hub.session, keys, scn)
    other = zenoh_hub.open()
    pub = other.declare_publisher(keys.truth())
    assert wait_matching(pub)
    n = scn.n

    def truth(seq: int, p: list[float]) -> bytes:
        return encode("truth", id=0, seq=seq, stamp=seq / 200, step=seq, p=p, yaw=[0.0] * n,
                      extra=[], applied=[0.0] * (2 * n), refused={})  # fmt: skip

    try:
        for bad in (b"\x93garbage", truth(0, [0.0] * (2 * n - 1)), b""):
            pub.put(bad)
        pub.put(truth(1, [float(i) for i in range(2 * n)]))
        f = src.next_frame(5.0)
        assert f is not None and f.stamp == pytest.approx(1 / 200)
        np.testing.assert_array_equal(f.p, np.arange(2 * n, dtype=float).reshape(n, 2))
        assert sum(src.drops.as_dict().values()) == 3, src.drops.as_dict()
        got: list = []  # nothing comes: a wake ends the wait (a thread: without one it hangs)
        t0 = time.monotonic()
        waiting = threading.Thread(target=lambda: got.append(src.next_frame(0.05)), daemon=True)
        waiting.start()
        waiting.join(0.05 + 10 * WAKE_EVERY)
        assert got == [None] and src.wakes >= 1
        assert time.monotonic() - t0 < 0.05 + 3 * WAKE_EVERY
    finally:
        src.close()
    assert not src._waker.is_alive()
