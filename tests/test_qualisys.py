"""The Qualisys pose source against an in-process fake QTM RT server (tests/fake_qtm.py).

Five bodies move on known closed-form paths; the test checks the decoded frames against them
(mm -> m, rotation -> yaw, QTM frame number and time), one body untracked for 1 s (absent, then
back), a QTM restart (reconnect, source time keeps increasing), and malformed packets (dropped
and counted; a broken stream reconnects).
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("qtm_rt")

from cbfmix.mocap_bridge.bridge import MocapModel, PoseBridge  # noqa: E402
from cbfmix.mocap_bridge.qualisys import (  # noqa: E402
    QualisysConfig,
    QualisysError,
    QualisysSource,
    body_names,
    resolve,
    yaw_from_matrix,
)

from cbfmix.scenario import ScenarioError, parse_scenario  # noqa: E402
from tests import fake_qtm  # noqa: E402
from tests.helpers import base_dict  # noqa: E402

NAMES = ["nexus1", "nexus2", "nexus3", "nexus4", "human_box"]  # QTM's order
ROBOTS = ("nexus2", "nexus1", "nexus3", "nexus4")  # robot 1 is QTM's second body
WAIT = 15.0


def motion(name: str, t: float) -> tuple[float, float, float]:
    """Body k: x = 1000 k + 100 t mm, y = -500 + 50 k mm, yaw = 0.3 k - 1.4 + 0.1 t (wrapped)."""
    k = NAMES.index(name)
    yaw = math.remainder(0.3 * k - 1.4 + 0.1 * t, 2 * math.pi)
    return 1000.0 * k + 100.0 * t, -500.0 + 50.0 * k, yaw


def expect(name: str, t: float) -> tuple[float, float, float]:
    x, y, yaw = motion(name, t)
    return x / 1000.0, y / 1000.0, yaw


@pytest.fixture
def qtm():
    with fake_qtm.FakeQTM(NAMES, motion, rate_hz=100.0) as q:
        yield q


def config(port: int, **kw) -> QualisysConfig:
    return QualisysConfig(
        host="127.0.0.1", bodies=ROBOTS, extras=("human_box",), port=port, timeout_s=2.0, **kw
    )


def frames_until(src: QualisysSource, pred, timeout: float = WAIT) -> list:
    """Frames read from ``src`` until ``pred(frames)`` holds (AssertionError after timeout)."""
    out: list = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        f = src.next_frame(0.05)
        if f is not None:
            out.append(f)
            if pred(out):
                return out
        elif src.fatal is not None:
            raise AssertionError(str(src.fatal))
    raise AssertionError(f"condition not met after {len(out)} frames; drops {src.drops.as_dict()}")


# ------------------------------------------------------------------ pure parts


@given(st.floats(-math.pi + 1e-6, math.pi - 1e-6), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_yaw_of_a_column_major_rotation_is_the_heading_of_the_body_x_axis(yaw, roll, pitch):
    # R = Rz(yaw) Ry(pitch) Rx(roll): the x axis (first column) projects onto heading yaw
    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    R = rz(yaw) @ ry(pitch) @ rx(roll)
    col_major = R.T.ravel()  # QTM sends the columns one after the other
    assert abs(math.remainder(yaw_from_matrix(col_major) - yaw, 2 * math.pi)) < 1e-9
    assert yaw_from_matrix(fake_qtm.rotation_z(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_body_names_come_in_frame_order_and_a_missing_one_names_its_field():
    xml = fake_qtm.parameters_xml(NAMES).encode()
    assert body_names(xml) == NAMES
    r, e = resolve(config(1), NAMES)
    assert r.tolist() == [1, 0, 2, 3] and e.tolist() == [4]
    bad = QualisysConfig(host="h", bodies=("nexus1", "nexus9"), port=5)
    with pytest.raises(QualisysError, match=r"mocap\.qualisys\.bodies\.2: body 'nexus9' is not"):
        resolve(bad, NAMES)
    with pytest.raises(QualisysError, match="not XML"):
        body_names(b"<oops")
    with pytest.raises(QualisysError, match="The_6D"):
        body_names(b"<QTM_Parameters_Ver_1.25/>")


def _qualisys_scenario(**q) -> dict:
    d = base_dict(2)
    d["extra_agents"] = [{"start": [9.0, 9.0], "radius": 0.3, "max_speed": [0.5, 0.5]}]
    d["mocap"] = {"source": "qualisys", "qualisys": q}
    return d


def test_scenario_qualisys_section_is_validated_with_field_paths():
    ok = parse_scenario(
        _qualisys_scenario(host="qtm.lab", bodies={1: "a", 2: "b"}, extras={1: "c"}, port=22224)
    )
    cfg = QualisysConfig.from_scenario(ok)
    assert cfg.bodies == ("a", "b") and cfg.extras == ("c",) and cfg.port == 22224
    assert cfg.version == "1.25" and cfg.timeout_s == 5.0
    cases = [
        ({"bodies": {1: "a", 2: "b"}, "extras": {1: "c"}}, "mocap.qualisys.host: is required"),
        ({"host": "h", "bodies": {1: "a"}, "extras": {1: "c"}}, "mocap.qualisys.bodies: every"),
        (
            {"host": "h", "bodies": {1: "a", 2: "b", 3: "x"}, "extras": {1: "c"}},
            "bodies.3: robot 3",
        ),
        ({"host": "h", "bodies": {1: "a", 2: "a"}, "extras": {1: "c"}}, "bodies.2: 6DOF body name"),
        ({"host": "h", "bodies": {1: "a", 2: "b"}}, "mocap.qualisys.extras: every extra agent"),
        ({"host": "h", "bodies": {1: "a", 2: "b"}, "extras": {1: "c"}, "port": 0}, "port: must"),
        ({"host": "h", "bodies": {1: "a", 2: "b"}, "extras": {1: "c"}, "prot": 1}, "did you mean"),
        ({"host": "h", "bodies": {1: "a", 2: 7}, "extras": {1: "c"}}, "bodies.2: must be a non"),
        ({"host": "h", "bodies": {1: "a", 2: "b"}, "extras": {1: "c"}, "timeout_s": 0}, "timeout"),
    ]
    for q, msg in cases:
        with pytest.raises(ScenarioError, match=msg.replace(".", r"\.")):
            parse_scenario(_qualisys_scenario(**q))
    d = _qualisys_scenario(host="h", bodies={1: "a", 2: "b"}, extras={1: "c"})
    d["mocap"]["source"] = "vicon"
    with pytest.raises(ScenarioError, match="mocap.source: must be one of sim, qualisys, ros2"):
        parse_scenario(d)
    del d["mocap"]["qualisys"]
    d["mocap"]["source"] = "qualisys"
    with pytest.raises(ScenarioError, match="mocap.qualisys: is required when"):
        parse_scenario(d)


# ------------------------------------------------------------------ against the fake server


def test_frames_are_decoded_to_metres_yaw_and_qtm_time(qtm):
    src = QualisysSource(config(qtm.port), log=lambda s: None).start()
    try:
        frames = frames_until(src, lambda fs: len(fs) >= 30)
    finally:
        src.close()
    assert src.connections == 1 and src.guarded and src.drops.total == 0
    numbers = [f.source_frame for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    for f in frames:
        assert f.valid.all() and f.extra_valid.all()
        for i, name in enumerate(ROBOTS):
            x, y, yaw = expect(name, f.stamp)  # the stamp is QTM's time in seconds
            assert f.p[i] == pytest.approx((x, y), abs=1e-4)  # float32 mm
            assert abs(math.remainder(f.yaw[i] - yaw, 2 * math.pi)) < 1e-5
        assert f.extra[0] == pytest.approx(expect("human_box", f.stamp)[:2], abs=1e-4)
    # the fake's first frame is 1 s after its origin: QTM time, not a local clock
    assert 1.0 <= frames[0].stamp < 1.0 + WAIT


def test_untracked_body_is_not_published_then_comes_back(qtm):
    src = QualisysSource(config(qtm.port), log=lambda s: None).start()
    bridge = PoseBridge(MocapModel(rate_hz=100.0), control_rate_hz=50.0)
    poses: list[tuple[float, int]] = []  # (stamp, robot id) of every published pose
    try:
        frames_until(src, lambda fs: len(fs) >= 5)
        qtm.untrack("nexus3", 1.0)  # robot 3
        seen_gone = [False]

        def back(fs):
            f = fs[-1]
            for o in bridge.process(f, f.received):
                if o.kind == "pose":
                    poses.append((o.stamp, o.index))
            if not f.valid[2]:
                seen_gone[0] = True
            return seen_gone[0] and f.valid[2]

        frames = frames_until(src, back)
    finally:
        src.close()
    gone = [f for f in frames if not f.valid[2]]
    # about 1 s of frames without robot 3 (100 Hz), every other body tracked all along
    assert len(gone) >= 50 and all(f.valid[[0, 1, 3]].all() for f in frames)
    assert src.untracked >= len(gone)
    stamps_gone = {f.stamp for f in gone}
    published3 = {s for s, rid in poses if rid == 3}
    assert not (published3 & stamps_gone), "an untracked body was published"
    assert {s for s, rid in poses if rid == 1} & stamps_gone, "the others kept coming"


def test_qtm_restart_reconnects_and_source_time_keeps_increasing(qtm):
    logs: list[str] = []
    src = QualisysSource(config(qtm.port), log=logs.append).start()
    try:
        before = frames_until(src, lambda fs: len(fs) >= 20)
        qtm.restart(down_s=0.5)
        after = frames_until(src, lambda fs: src.connections >= 2 and len(fs) >= 20)
    finally:
        src.close()
    frames = before + after
    stamps = [f.stamp for f in frames]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert src.restarts == 1 and qtm.connections >= 2
    assert any("connection lost" in s or "no connection" in s for s in logs)
    # after the restart QTM counts frames from 1 again, and positions follow QTM's new time
    new = [f for f in after if f.source_frame is not None and f.source_frame < 15]
    assert new
    raw_t = (new[0].source_frame - 1) / qtm.rate_hz + 1.0  # approx QTM time of that frame
    assert new[0].p[1][0] == pytest.approx(expect("nexus1", raw_t)[0], abs=0.05)


def test_malformed_packets_are_dropped_and_counted_and_a_broken_stream_reconnects(qtm):
    src = QualisysSource(config(qtm.port), log=lambda s: None).start()
    try:
        frames_until(src, lambda fs: len(fs) >= 5)
        good = fake_qtm.data_packet(5_000_000, 7, [(0.0, 0.0, 0.0, 0.0)] * 5)
        # 6D component claiming five bodies but carrying two: the packet parses, get_6d fails
        body = bytearray(good[8:])
        trunc = bytes(body[: 16 + 8 + 8 + 2 * 48])
        trunc = trunc[:16] + struct.pack("<II", 8 + 8 + 2 * 48, 5) + trunc[24:]
        qtm.inject(fake_qtm.packet(fake_qtm.DATA, trunc))
        qtm.inject(fake_qtm.packet(99, b"junk"))  # unknown packet type
        qtm.inject(fake_qtm.packet(fake_qtm.DATA, b"\1\2"))  # a data header cut short
        frames_until(src, lambda fs: src.drops.counts["malformed 6d"] >= 1 and len(fs) >= 10)
        frames_until(src, lambda fs: src.drops.counts["malformed packet"] >= 2 and len(fs) >= 10)
        assert src.connections == 1  # framing intact: the same connection goes on
        qtm.inject(struct.pack("<II", 3, 3))  # size below the header: cannot be framed
        frames_until(src, lambda fs: src.connections >= 2 and len(fs) >= 10)
    finally:
        src.close()
    assert src.drops.counts["malformed stream"] == 1


def test_a_body_name_qtm_does_not_have_stops_the_source_with_the_field(qtm):
    cfg = QualisysConfig(host="127.0.0.1", bodies=("nexus1", "ghost"), port=qtm.port)
    src = QualisysSource(cfg, log=lambda s: None).start()
    try:
        end = time.monotonic() + WAIT
        while src.fatal is None and time.monotonic() < end:
            src.next_frame(0.05)
    finally:
        src.close()
    assert "mocap.qualisys.bodies.2: body 'ghost' is not in QTM's 6D parameters" in str(src.fatal)


def test_no_server_is_retried_with_backoff_and_logged():
    from cbfmix.transport import free_port

    logs: list[str] = []
    src = QualisysSource(config(free_port()), log=logs.append).start()
    try:
        end = time.monotonic() + WAIT
        while src.attempts < 3 and time.monotonic() < end:
            src.next_frame(0.05)
    finally:
        src.close()
    assert src.attempts >= 3 and src.connections == 0 and src.fatal is None
    delays = [float(s.split("retrying in ")[1].split(" s")[0]) for s in logs if "retrying" in s]
    assert delays[:3] == [0.2, 0.4, 0.8]
