"""The lab path as real processes: ``cbfmix driver`` (commands out as ROS 2 Twist bytes),
``cbfmix mocap --source ros2`` (PoseStamped in), and the whole chain fake QTM -> ``cbfmix mocap``
-> ``cbfmix agent`` x3 -> ``cbfmix driver`` -> Twist bytes, read back here with ``struct`` (an
independent CDR decoder, see tests/test_ros2.py).
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rosbags")
zenoh = pytest.importorskip("zenoh")

from cbfmix import ros2  # noqa: E402
from cbfmix.protocol import Keys, encode  # noqa: E402
from tests import fake_qtm  # noqa: E402
from tests.processes.test_sim_mocap_operator import (  # noqa: E402
    TIMEOUT,
    stderr_of,
    terminate,
)
from tests.test_ros2 import read_twist  # noqa: E402

K = Keys()


@pytest.fixture
def lab(process_hub):
    return process_hub


class Raw:
    """Every payload of a key expression, per key, as bytes."""

    def __init__(self, session, keyexpr: str):
        self.by_key: dict[str, list[bytes]] = {}
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(keyexpr, self._on)

    def _on(self, s) -> None:
        with self.cond:
            self.by_key.setdefault(str(s.key_expr), []).append(s.payload.to_bytes())
            self.cond.notify_all()

    def of(self, key: str) -> list[bytes]:
        with self.cond:
            return list(self.by_key.get(key, ()))

    def wait(self, pred, what: str, timeout: float = TIMEOUT) -> None:
        with self.cond:
            assert self.cond.wait_for(pred, timeout), f"timed out waiting for {what}"


def write(tmp_path: Path, d: dict, name: str) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def two_robots(tmp_path: Path, **mocap) -> Path:
    start = [[0.0, 0.0], [2.0, 0.0]]
    d = {
        "name": "drv",
        "robots": {"start": start},
        "formation": {"shape": start, "edges": [[1, 2]]},
        "safety": {"alpha": 1.0, "max_speed": 1.0},
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 10},
    }
    if mocap:
        d["mocap"] = mocap
    return write(tmp_path, d, "drv")


def test_driver_publishes_body_frame_twists_then_zero_when_stale_and_on_stop(lab, tmp_path):
    twists = Raw(lab.session, "**/cmd_vel")
    p = lab.spawn("driver", str(two_robots(tmp_path)), "--cmd-vel-key", "2=lab/b/cmd_vel")
    assert lab.alive.wait(K.alive("driver", 0), timeout=TIMEOUT), stderr_of(p)
    k1, k2 = "nexus1/cmd_vel", "lab/b/cmd_vel"
    # nothing commanded yet: both robots get zero Twists every period
    twists.wait(lambda: len(twists.of(k1)) >= 3 and len(twists.of(k2)) >= 3, "zeros")
    assert set(twists.of(k1) + twists.of(k2)) == {ros2.zero_twist()}
    pose_pub, cmd_pub = lab.publisher(K.pose(1)), lab.publisher(K.cmd(1))
    stop = threading.Event()

    def feed():  # robot 1 faces +y (yaw pi/2) and is commanded (0.5, 0.25) world, wz -0.1
        k = 0
        while not stop.is_set():
            stamp = k / 50
            pose_pub.put(encode("pose", id=1, seq=k, stamp=stamp, x=0.0, y=0.0, yaw=math.pi / 2))
            cmd_pub.put(encode("cmd", id=1, seq=k, stamp=stamp, vx=0.5, vy=0.25, wz=-0.1,
                               status=0))  # fmt: skip
            k += 1
            stop.wait(0.02)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        want = (0.25, -0.5, 0.0, 0.0, 0.0, -0.1)
        twists.wait(
            lambda: any(read_twist(b) == pytest.approx(want) for b in twists.of(k1)), "twist"
        )
    finally:
        stop.set()
        th.join()
    n = len(twists.of(k1))
    twists.wait(lambda: len(twists.of(k1)) >= n + 20, "after the commands stopped")
    assert twists.of(k1)[-1] == ros2.zero_twist()  # stale -> zero
    assert all(b == ros2.zero_twist() for b in twists.of(k2))  # robot 2 never had one
    counts = (len(twists.of(k1)), len(twists.of(k2)))
    terminate(p)
    twists.wait(lambda: len(twists.of(k1)) > counts[0] and len(twists.of(k2)) > counts[1], "stop")
    assert twists.of(k1)[-1] == twists.of(k2)[-1] == ros2.zero_twist()
    assert "Twists" in stderr_of(p)


def test_mocap_ros2_source_republishes_pose_stamped(lab, tmp_path):
    path = two_robots(
        tmp_path, source="ros2", ros2={"poses": {1: "mocap/nexus1/pose", 2: "mocap/nexus2/pose"}}
    )
    p = lab.spawn("mocap", str(path))
    assert lab.alive.wait(K.alive("mocap", 0), timeout=TIMEOUT), stderr_of(p)
    pubs = [lab.publisher(f"mocap/nexus{i}/pose") for i in (1, 2)]
    t0 = 1_734_000_000.0
    stop = threading.Event()

    def feed():  # 100 Hz, both bodies stamped alike per mocap frame
        k = 0
        while not stop.is_set():
            t = t0 + k / 100
            pubs[0].put(ros2.encode_pose_stamped(t, 1.0 + 0.01 * k, 0.5, 0.3))
            pubs[1].put(ros2.encode_pose_stamped(t, -1.0, 2.0, -0.7))
            k += 1
            stop.wait(0.01)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    seen = lab.seen
    try:
        seen.wait(lambda: seen.count(K.frame()) >= 20, what="frames")
    finally:
        stop.set()
        th.join()
    f = seen.of(K.frame())[-1]
    assert f["robots"] == [1, 2] and f["yaw"] == pytest.approx([0.3, -0.7])
    k = round(f["pose_stamp"] * 100)  # source time = stamp - floor(first stamp)
    assert f["x"] == pytest.approx([1.0 + 0.01 * k, -1.0]) and f["y"] == pytest.approx([0.5, 2])
    m = seen.of(K.pose(2))[-1]
    assert (m["x"], m["y"], m["yaw"]) == pytest.approx((-1.0, 2.0, -0.7))
    terminate(p)


def test_fake_qtm_to_agents_to_driver_end_to_end(lab, tmp_path):
    """Three robots in a line that must spread into a triangle: the agents' world commands come
    out of the driver as body-frame Twists; an untracked robot's Twists go to zero."""
    names = ["r1", "r2", "r3"]
    start = {"r1": (0.0, 0.0, 0.0), "r2": (1000.0, 0.0, math.pi / 2), "r3": (2000.0, 0.0, -2.5)}

    def motion(name, t):  # static bodies (the test checks the command path, not the plant)
        return start[name]

    with fake_qtm.FakeQTM(names, motion, rate_hz=100.0) as qtm:
        d = {
            "name": "e2e3",
            "robots": {"start": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]},
            "formation": {"shape": [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]], "edges": [[1, 2], [2, 3]]},
            "safety": {"alpha": 1.0, "max_speed": 0.5, "collision": {"radius": 0.2}},
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 100, "duration_s": 10},
            "mocap": {
                "source": "qualisys",
                "qualisys": {
                    "host": "127.0.0.1",
                    "port": qtm.port,
                    "bodies": {1: "r1", 2: "r2", 3: "r3"},
                    "timeout_s": 2.0,
                },
            },  # fmt: skip
        }
        path = write(tmp_path, d, "e2e3")
        twists = Raw(lab.session, "**/cmd_vel")
        procs = [lab.spawn("driver", str(path))]
        procs += [lab.spawn("agent", str(path), "--id", str(i)) for i in (1, 2, 3)]
        procs.append(lab.spawn("mocap", str(path)))
        seen = lab.seen

        def moving(i):
            return [b for b in twists.of(f"nexus{i}/cmd_vel") if b != ros2.zero_twist()]

        twists.wait(lambda: all(moving(i) for i in (1, 2, 3)), "non-zero twists", 3 * TIMEOUT)

        # every non-zero Twist is an agent's world command rotated by -yaw of its QTM body
        def commanded(i, world):
            return any(
                abs(world[0] - m["vx"]) < 1e-6
                and abs(world[1] - m["vy"]) < 1e-6
                and world[2] == round(m["wz"], 9)
                for m in seen.of(K.cmd(i))
            )

        for i, name in enumerate(names, start=1):
            yaw = start[name][2]
            worlds = []
            for b in moving(i)[:20]:
                lx, ly, lz, ax, ay, az = read_twist(b)
                assert lz == ax == ay == 0.0
                c, s = math.cos(yaw), math.sin(yaw)
                worlds.append((c * lx - s * ly, s * lx + c * ly, round(az, 9)))
            # the test's command recorder runs on its own callback thread: a command may land
            # there after the Twist made of it (measured once in CI); give it time, then check
            try:
                seen.wait(
                    lambda i=i, ws=worlds: all(commanded(i, w) for w in ws), TIMEOUT, "commands"
                )
            except AssertionError:
                pass
            for w in worlds:
                assert commanded(i, w), (i, w)
        # robot 2 (pulled up by the formation) moves along +y in the world: forward in its body
        lx, ly = read_twist(moving(2)[-1])[:2]
        assert lx > 0.05 and abs(ly) < lx
        # QTM loses robot 2 for a while: its Twists go to zero (driver's pose timeout, and the
        # agent stops it), the others keep moving
        qtm.untrack("r2", 3.0)
        n2 = len(twists.of("nexus2/cmd_vel"))
        twists.wait(
            lambda: twists.of("nexus2/cmd_vel")[n2:].count(ros2.zero_twist()) >= 10, "zeros of 2"
        )
        assert moving(1) and moving(3)
        for p in procs:
            terminate(p)
    for i in (1, 2, 3):
        assert twists.of(f"nexus{i}/cmd_vel")[-1] == ros2.zero_twist()


def test_operator_gamepad_publishes_zero_while_the_device_is_missing(lab, tmp_path):
    pytest.importorskip("evdev")
    start = [[0.0, 0.0], [2.0, 0.0]]
    d = {
        "name": "pad",
        "robots": {"start": start},
        "formation": {"shape": start, "edges": [[1, 2]]},
        "safety": {"alpha": 1.0, "max_speed": 1.0},
        "human": {"robot": 2, "input": {"gamepad": {"device": str(tmp_path / "no-such-pad")}}},
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 10},
    }
    path = write(tmp_path, d, "pad")
    p = lab.spawn("operator", str(path), "--input", "gamepad")
    key = K.human(2)
    lab.seen.wait(lambda: lab.seen.count(key) >= 10, what="human commands")
    msgs = lab.seen.of(key)
    assert all((m["vx"], m["vy"]) == (0.0, 0.0) and m["input"] == "gamepad" for m in msgs)
    terminate(p)
    # a scenario without the section: exit 2 naming it
    del d["human"]["input"]
    q = lab.spawn("operator", str(write(tmp_path, d, "nopad")), "--input", "gamepad")
    assert q.wait(TIMEOUT) == 2
    assert "human.input.gamepad: is required for --input gamepad" in stderr_of(q)


def test_monitor_judges_a_run_it_did_not_start_and_reports_a_lost_agent(lab, tmp_path):
    """sim, mocap and two agents started here (as by hand in a lab); the monitor joins,
    records, and its verdict says robot 2 went uncommanded and its agent was lost."""
    start = [[0.0, 0.0], [1.5, 0.0]]
    d = {
        "name": "mon2",
        "robots": {"start": start},
        "formation": {"shape": [[0.0, 0.0], [1.0, 0.5]], "edges": [[1, 2]]},
        "safety": {"alpha": 1.0, "max_speed": 0.4, "collision": {"radius": 0.3}},
        "control": {"rate_hz": 50, "method": "admm"},
        "sim": {"rate_hz": 100, "duration_s": 4},
    }
    path = str(write(tmp_path, d, "mon2"))
    rec = tmp_path / "rec"
    lab.spawn("sim", path, "--autostart")
    agents = [lab.spawn("agent", path, "--id", str(i)) for i in (1, 2)]
    for i in (1, 2):
        assert lab.alive.wait(K.alive("agent", i), timeout=TIMEOUT)
    mon = lab.spawn("monitor", path, "--record", str(rec), "--wait", str(2 * TIMEOUT))
    assert lab.alive.wait(K.alive("monitor", 0), timeout=TIMEOUT), stderr_of(mon)
    lab.spawn("mocap", path)
    lab.seen.wait(lambda: lab.seen.count(K.cmd(2)) >= 50, what="commands of robot 2")
    agents[1].kill()  # agent 2 dies mid-run
    rc = mon.wait(3 * TIMEOUT)
    err = stderr_of(mon)
    summary = json.loads((rec / "summary.json").read_text())
    assert rc == 4, err  # STALLED
    assert summary["violations"] == 0 and summary["stall"]["robots_over_gap"] == [2], summary
    assert summary["monitor"]["positions"] == "truth"
    assert summary["monitor"]["lost_processes"] == ["agent/2"], summary["monitor"]
    assert "agent/1" in summary["monitor"]["alive_at_end"]
