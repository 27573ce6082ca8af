"""ROS 2 messages (cbfmix.ros2), the driver's command logic (cbfmix.driver.DriverNode) and the
PoseStamped pose source, checked against CDR written and read here with ``struct`` from the
message definitions (an independent codec: no rosbags on the checking side).

CDR (XCDR1, little endian): a 4-byte encapsulation header ``00 01 00 00``, then the fields in
order, each aligned to its size relative to the end of the header. Twist = two Vector3 =
six float64. PoseStamped = Header {Time {int32 sec, uint32 nanosec}, string frame_id (uint32
length including the NUL, the bytes, NUL)} then Pose {Point 3 float64, Quaternion 4 float64}.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("rosbags")

from cbfmix.mocap_bridge.ros2_source import Ros2PoseSource  # noqa: E402

from cbfmix import ros2  # noqa: E402
from cbfmix.driver import DriverNode, twist_keys  # noqa: E402
from cbfmix.protocol import Keys, ProtocolError, encode  # noqa: E402
from cbfmix.scenario import ScenarioError, parse_scenario  # noqa: E402
from tests.helpers import base_dict  # noqa: E402

HEADER = b"\x00\x01\x00\x00"
finite = st.floats(-1e6, 1e6, allow_nan=False)


def twist_bytes(lx, ly, lz, ax, ay, az) -> bytes:
    return HEADER + struct.pack("<6d", lx, ly, lz, ax, ay, az)


def read_twist(b: bytes) -> tuple[float, ...]:
    assert b[:4] == HEADER and len(b) == 4 + 48
    return struct.unpack("<6d", b[4:])


def pose_stamped_bytes(sec, nsec, frame_id: str, pos, quat) -> bytes:
    fid = frame_id.encode() + b"\0"
    body = struct.pack("<iI", sec, nsec) + struct.pack("<I", len(fid)) + fid
    body += b"\0" * (-len(body) % 8)  # align the float64s to 8
    return HEADER + body + struct.pack("<7d", *pos, *quat)


def read_pose_stamped(b: bytes):
    assert b[:4] == HEADER
    body = b[4:]
    sec, nsec, n = struct.unpack_from("<iII", body, 0)
    fid = body[12 : 12 + n]
    assert fid.endswith(b"\0")
    off = 12 + n + (-(12 + n) % 8)
    vals = struct.unpack_from("<7d", body, off)
    assert off + 56 == len(body)
    return sec, nsec, fid[:-1].decode(), vals[:3], vals[3:]


# ------------------------------------------------------------------ codec


def test_twist_bytes_are_the_known_encoding():
    assert ros2.encode_twist(1.0, 2.0, 3.0) == bytes.fromhex(
        "00010000" + "000000000000f03f" + "0000000000000040" + "00" * 8 + "00" * 16
        + "0000000000000840"
    )  # fmt: skip
    assert ros2.zero_twist() == HEADER + bytes(48)


@given(finite, finite, finite)
def test_twist_round_trips_and_matches_the_independent_codec(vx, vy, wz):
    b = ros2.encode_twist(vx, vy, wz)
    assert b == twist_bytes(vx, vy, 0.0, 0.0, 0.0, wz)
    assert read_twist(b) == (vx, vy, 0.0, 0.0, 0.0, wz)
    assert ros2.decode_twist(b) == (vx, vy, 0.0, 0.0, 0.0, wz)


@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 999_999_999),
    st.text(st.characters(min_codepoint=97, max_codepoint=122), max_size=12),
    finite,
    finite,
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
)
def test_pose_stamped_decodes_the_independent_encoding(sec, nsec, fid, x, y, yaw):
    quat = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    pose = ros2.decode_pose_stamped(pose_stamped_bytes(sec, nsec, fid, (x, y, 0.25), quat))
    assert pose.stamp == pytest.approx(sec + nsec * 1e-9, abs=1e-9 * max(1, sec))
    assert (pose.x, pose.y, pose.frame_id) == (x, y, fid)
    assert abs(math.remainder(pose.yaw - yaw, 2 * math.pi)) < 1e-9


def test_pose_stamped_encoder_writes_what_the_independent_decoder_reads():
    b = ros2.encode_pose_stamped(12.25, 1.5, -2.0, math.pi / 3, frame_id="mocap")
    sec, nsec, fid, pos, quat = read_pose_stamped(b)
    assert (sec, nsec, fid, pos) == (12, 250_000_000, "mocap", (1.5, -2.0, 0.0))
    assert quat == pytest.approx((0, 0, math.sin(math.pi / 6), math.cos(math.pi / 6)))


def test_yaw_of_a_tilted_quaternion_is_the_heading():
    # yaw 0.8 then pitch 0.2 (ZYX): the heading stays 0.8
    cy, sy, cp, sp = math.cos(0.4), math.sin(0.4), math.cos(0.1), math.sin(0.1)
    w, x, y, z = cy * cp, -sy * sp, cy * sp, sy * cp
    assert ros2.yaw_of_quaternion(x, y, z, w) == pytest.approx(0.8)


def test_malformed_payloads_raise_protocol_errors():
    good = ros2.encode_pose_stamped(1.0, 0.0, 0.0, 0.0)
    for bad in (b"", b"\x00\x00\x00\x00" + good[4:], good[:-3], good + b"\0" * 8,
                b"\x00\x01\x00\x00" + b"\xff" * 40):  # fmt: skip
        with pytest.raises(ProtocolError):
            ros2.decode_pose_stamped(bad)
    nan = pose_stamped_bytes(1, 0, "w", (float("nan"), 0, 0), (0, 0, 0, 1))
    with pytest.raises(ProtocolError, match="not finite"):
        ros2.decode_pose_stamped(nan)
    with pytest.raises(ProtocolError, match="quaternion"):
        ros2.decode_pose_stamped(pose_stamped_bytes(1, 0, "w", (0, 0, 0), (0, 0, 0, 2)))


@given(finite, finite, st.floats(-10, 10))
def test_world_to_body_is_the_inverse_rotation(vx, vy, yaw):
    bx, by = ros2.world_to_body(vx, vy, yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    # the body velocity rotated by +yaw is the world velocity again
    assert c * bx - s * by == pytest.approx(vx, abs=1e-6 * (1 + abs(vx) + abs(vy)))
    assert s * bx + c * by == pytest.approx(vy, abs=1e-6 * (1 + abs(vx) + abs(vy)))


def test_world_to_body_examples():
    assert ros2.world_to_body(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, -1.0))  # facing +y
    assert ros2.world_to_body(0.0, 1.0, math.pi / 2) == pytest.approx((1.0, 0.0))  # forward
    assert ros2.world_to_body(1.0, 1.0, math.pi) == pytest.approx((-1.0, -1.0))


# ------------------------------------------------------------------ driver logic

K = Keys()


def driver_scenario(max_speed=1.0):
    d = base_dict(2)
    d["safety"]["max_speed"] = max_speed
    return parse_scenario(d)


def pose(rid, stamp, yaw, seq=0):
    return encode("pose", id=rid, seq=seq, stamp=stamp, x=0.0, y=0.0, yaw=yaw)


def cmd(rid, stamp, vx, vy, wz=0.0, seq=0):
    return encode("cmd", id=rid, seq=seq, stamp=stamp, vx=vx, vy=vy, wz=wz, status=0)


def test_driver_rotates_world_commands_into_the_body_frame_and_keeps_wz():
    node = DriverNode(driver_scenario(), cmd_timeout=0.25, pose_timeout=0.5)
    node.on_pose(K.pose(1), pose(1, 1.0, math.pi / 2), now=10.0)
    out = node.on_cmd(K.cmd(1), cmd(1, 1.0, 0.5, 0.0, wz=-0.3), now=10.01)
    assert [rid for rid, _ in out] == [1]
    lx, ly, lz, ax, ay, az = read_twist(out[0][1])
    assert (lx, ly, lz, ax, ay, az) == pytest.approx((0.0, -0.5, 0, 0, 0, -0.3))
    assert node.tick(10.02) == [(2, ros2.zero_twist())]  # robot 2 never had a command


def test_driver_zero_twist_when_stale_out_of_range_non_finite_or_stopped():
    z = ros2.zero_twist()
    node = DriverNode(driver_scenario(), cmd_timeout=0.25, pose_timeout=0.5)
    # no pose yet: heading unknown -> zero
    assert node.on_cmd(K.cmd(1), cmd(1, 0.0, 0.5, 0.0), now=0.0) == [(1, z)]
    node.on_pose(K.pose(1), pose(1, 1.0, 0.0), now=1.0)
    node.on_pose(K.pose(2), pose(2, 1.0, 0.0), now=1.0)
    assert read_twist(node.on_cmd(K.cmd(1), cmd(1, 1.0, 0.5, 0.2), now=1.0)[0][1])[:2] == (0.5, 0.2)
    assert node.tick(1.1) == [(2, z)]  # robot 1 fresh, robot 2 has no command
    assert (1, z) in node.tick(1.26)  # robot 1: no command for more than 0.25 s
    # a command computed from a pose a period or more older than the robot's newest (0.02 s)
    assert node.on_cmd(K.cmd(1), cmd(1, 0.9, 0.5, 0.0), now=1.27) == [(1, z)]
    # a newer frame ends a command: its own period is over (docs/distributed.md)
    node.on_pose(K.pose(2), pose(2, 1.0, 0.0), now=1.27)
    assert read_twist(node.on_cmd(K.cmd(2), cmd(2, 1.0, 0.3, 0.0), now=1.27)[0][1])[:2] == (
        0.3,
        0.0,
    )
    node.on_pose(K.pose(2), pose(2, 1.02, 0.0), now=1.28)
    assert (2, z) in node.tick(1.28)
    # faster than safety.max_speed: refused with a zero, counted
    node.on_pose(K.pose(1), pose(1, 1.3, 0.0), now=1.3)
    assert node.on_cmd(K.cmd(1), cmd(1, 1.3, 1.5, 0.0), now=1.3) == [(1, z)]
    assert node.refused["out of range"] == 1
    # not finite: the payload does not validate, the robot gets a zero
    import msgpack

    m = msgpack.unpackb(cmd(1, 1.3, 0.1, 0.0))
    m["vx"] = float("nan")
    assert node.on_cmd(K.cmd(1), msgpack.packb(m), now=1.31) == [(1, z)]
    assert node.refused["not finite"] == 1
    # the pose goes stale: zero even for a fresh command
    assert node.on_cmd(K.cmd(1), cmd(1, 1.3, 0.1, 0.0), now=1.9) == [(1, z)]
    # a sender publishing for another robot is dropped, nothing is sent
    assert node.on_cmd(K.cmd(2), cmd(1, 1.3, 0.1, 0.0), now=1.3) == []
    assert node.drops.counts["cmd sender mismatch"] == 1
    assert node.stop_all() == [(1, z), (2, z)]


def test_driver_stop_control_and_keys():
    node = DriverNode(driver_scenario())
    node.on_control(encode("control", id=0, seq=0, stamp=0.0, command="stop"))
    assert node.stop_requested
    assert twist_keys(3, "nexus{id}/cmd_vel", {2: "lab/robot_b/cmd_vel"}) == {
        1: "nexus1/cmd_vel", 2: "lab/robot_b/cmd_vel", 3: "nexus3/cmd_vel"
    }  # fmt: skip
    for bad in ({1: "/abs/cmd_vel"}, {1: "a/*"}, {1: "nexus2/cmd_vel"}):
        with pytest.raises(ValueError, match="--cmd-vel"):
            twist_keys(2, "nexus{id}/cmd_vel", bad)


# ------------------------------------------------------------------ PoseStamped source


class _NoSession:
    def declare_subscriber(self, key, cb):
        class S:
            def undeclare(self):
                pass

        return S()


def ros2_scenario():
    d = base_dict(3)
    d["extra_agents"] = [{"start": [9.0, 9.0], "radius": 0.3, "max_speed": [0.5, 0.5]}]
    d["mocap"] = {
        "source": "ros2",
        "rate_hz": 100,
        "ros2": {"poses": {1: "m/a", 2: "m/b", 3: "m/c"}, "extras": {1: "m/h"}},
    }
    return parse_scenario(d)


def test_ros2_scenario_section_is_validated():
    ros2_scenario()
    d = base_dict(2)
    d["mocap"] = {"source": "ros2", "ros2": {"poses": {1: "m/a", 2: "m/*"}}}
    with pytest.raises(ScenarioError, match=r"mocap\.ros2\.poses\.2: must be a plain Zenoh key"):
        parse_scenario(d)
    d["mocap"] = {"source": "ros2", "ros2": {"poses": {1: "m/a"}}}
    with pytest.raises(ScenarioError, match=r"mocap\.ros2\.poses: every robot needs one"):
        parse_scenario(d)


def test_pose_source_groups_samples_of_one_stamp_into_a_frame():
    src = Ros2PoseSource(_NoSession(), ros2_scenario())
    t0 = 1_734_000_000.0
    yaws = [0.1, -2.0, 3.0, 0.0]
    for b in range(4):
        assert not src.ready(0.0)
        src.add(b, ros2.encode_pose_stamped(t0 + 0.5, b, -b, yaws[b]), received=0.0)
    assert src.ready(0.0)
    f = src.frame(0.0)
    assert f.stamp == pytest.approx(0.5) and f.valid.all() and f.extra_valid.all()
    assert f.p.tolist() == [[0, 0], [1, -1], [2, -2]] and f.extra.tolist() == [[3, -3]]
    assert f.yaw == pytest.approx(yaws[:3])
    # body 2 stops reporting: a mocap period (10 ms) of wall time later the others go without it
    for b in (0, 1, 3):
        src.add(b, ros2.encode_pose_stamped(t0 + 0.51, b, 0, 0), received=1.0)
    assert not src.ready(1.005) and src.ready(1.0101)
    f = src.frame(1.011)
    assert f.valid.tolist() == [True, True, False] and f.extra_valid.all()
    # an old or repeated sample is dropped; a bad payload is counted
    src.add(0, ros2.encode_pose_stamped(t0 + 0.51, 0, 0, 0), received=2.0)
    src.add(0, b"junk", received=2.0)
    assert src.drops.counts["old sample"] == 1 and src.drops.counts["undecodable"] == 1
    # samples a period apart split frames: the newer one does not carry the stale ones
    src.add(0, ros2.encode_pose_stamped(t0 + 0.52, 0, 0, 0), received=3.0)
    src.add(1, ros2.encode_pose_stamped(t0 + 0.54, 1, 0, 0), received=3.0)
    assert src.ready(3.0)
    f = src.frame(3.0)
    assert f.stamp == pytest.approx(0.54) and f.valid.tolist() == [False, True, False]
    assert np.isfinite(f.p).all()
