"""``cbfmix mocap`` with a ``mocap.qualisys`` scenario, as a subprocess, against the fake QTM RT
server (tests/fake_qtm.py) started in this test process on 127.0.0.1.

Five QTM bodies (four robots and one extra agent): poses, extra poses, frame and clock
messages on Zenoh carry metres, yaw and QTM's frame number and time; a body untracked for 1 s
is absent from every message of that second; a QTM restart and malformed packets are survived.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest
import yaml

pytest.importorskip("qtm_rt")
zenoh = pytest.importorskip("zenoh")

from cbfmix.protocol import Keys  # noqa: E402
from tests import fake_qtm  # noqa: E402
from tests.processes.test_sim_mocap_operator import (  # noqa: E402
    TIMEOUT,
    stderr_of,
    terminate,
)
from tests.test_qualisys import NAMES, ROBOTS, expect, motion  # noqa: E402

K = Keys()


@pytest.fixture
def lab(process_hub):
    return process_hub


def qualisys_scenario(tmp_path: Path, port: int, bodies=ROBOTS) -> Path:
    start = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]
    d = {
        "name": "lab4",
        "robots": {"start": start},
        "formation": {"shape": start, "edges": [[1, 2], [2, 3], [3, 4]]},
        "safety": {"alpha": 1.0},
        "extra_agents": [{"start": [5.0, 5.0], "radius": 0.3, "max_speed": [0.5, 0.5]}],
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 10},
        "mocap": {
            "source": "qualisys",
            "rate_hz": 100,
            "qualisys": {
                "host": "127.0.0.1",
                "port": port,
                "bodies": {i + 1: b for i, b in enumerate(bodies)},
                "extras": {1: "human_box"},
                "timeout_s": 2.0,
            },
        },
    }
    path = tmp_path / "lab4.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def test_mocap_process_streams_qualisys_survives_untracked_restart_and_malformed(lab, tmp_path):
    with fake_qtm.FakeQTM(NAMES, motion, rate_hz=100.0) as qtm:
        p = lab.spawn("mocap", str(qualisys_scenario(tmp_path, qtm.port)))
        seen = lab.seen
        pose3, frame_key, clock = K.pose(3), K.frame(), K.clock()
        seen.wait(lambda: seen.count(frame_key) >= 20, what="frames")
        for i, name in enumerate(ROBOTS, start=1):
            m = seen.of(K.pose(i))[-1]
            x, y, yaw = expect(name, m["stamp"])
            assert (m["x"], m["y"]) == pytest.approx((x, y), abs=1e-4)
            assert abs(math.remainder(m["yaw"] - yaw, 2 * math.pi)) < 1e-5
            assert m["source_frame"] >= 1
        e = seen.of(K.extra(1))[-1]
        assert (e["x"], e["y"]) == pytest.approx(expect("human_box", e["stamp"])[:2], abs=1e-4)

        # untracked for 1 s: robot 3 is absent from its key and from the frame messages
        n3 = seen.count(pose3)
        qtm.untrack("nexus3", 1.0)
        nf = seen.count(frame_key)
        seen.wait(lambda: any(3 not in m["robots"] for m in seen.of(frame_key)[nf:]), what="gap")
        seen.wait(lambda: 3 in seen.of(frame_key)[-1]["robots"], what="robot 3 back")
        gap = [m for m in seen.of(frame_key)[nf:] if 3 not in m["robots"]]
        assert len(gap) >= 40  # 50 control ticks in the second (a few at its edges may differ)
        lo, hi = min(m["pose_stamp"] for m in gap), max(m["pose_stamp"] for m in gap)
        assert not [m for m in seen.of(pose3)[n3:] if lo <= m["stamp"] <= hi]
        assert all({1, 2, 4} <= set(m["robots"]) for m in gap)

        # the clock: one tick per control period of QTM time, consecutive, stamp = tick / 50
        ticks = [m["tick"] for m in seen.of(clock)]
        assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))
        assert all(m["stamp"] == pytest.approx(m["tick"] / 50) for m in seen.of(clock))

        # QTM restarts; a malformed packet; the bridge goes on
        qtm.restart(down_s=0.5)
        nf = seen.count(frame_key)
        seen.wait(lambda: seen.count(frame_key) >= nf + 20, what="frames after restart")
        good = fake_qtm.data_packet(5_000_000, 7, [(0.0, 0.0, 0.0, 0.0)] * 5)
        bad = good[8:24] + struct.pack("<II", 8 + 8 + 48, 5) + good[32 : 32 + 8 + 48]
        qtm.inject(fake_qtm.packet(fake_qtm.DATA, bad))
        nf = seen.count(frame_key)
        seen.wait(lambda: seen.count(frame_key) >= nf + 20, what="frames after the bad packet")
        stamps = [m["stamp"] for m in seen.of(frame_key)]
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
        terminate(p)
    err = stderr_of(p)
    assert "QTM connections 2" in err and "restarts 1" in err and "malformed 6d" in err, err


def test_mocap_process_exits_2_naming_the_body_qtm_lacks(lab, tmp_path):
    with fake_qtm.FakeQTM(NAMES, motion) as qtm:
        path = qualisys_scenario(tmp_path, qtm.port, bodies=("nexus1", "nexus2", "ghost", "nexus4"))
        p = lab.spawn("mocap", str(path))
        rc = p.wait(TIMEOUT)
    assert rc == 2
    assert "mocap.qualisys.bodies.3: body 'ghost' is not in QTM's 6D parameters" in stderr_of(p)
