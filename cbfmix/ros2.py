"""ROS 2 messages on Zenoh: ``geometry_msgs/msg/Twist`` out, ``geometry_msgs/msg/PoseStamped`` in.

A robot running ROS 2 with ``zenoh-bridge-ros2dds`` sees a Zenoh key as the topic of the same
name: the key ``nexus1/cmd_vel`` is the topic ``/nexus1/cmd_vel``, and the payload is the DDS
sample as it travels on the wire, CDR with its 4-byte encapsulation header (``00 01 00 00``:
CDR, little endian). Encoding and decoding use ``rosbags``' type store, which implements the
ROS 2 message definitions (Humble), so no byte layout is written by hand here.

Frames: the robot's ``cmd_vel`` is in its body frame (x forward, y left, REP 103), while
cbfmix commands are world-frame velocities. :func:`world_to_body` rotates a world command by
``-yaw``; the angular rate ``wz`` is the agent's heading hold and is the same in both frames
(rotation about the vertical axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from cbfmix.protocol import ProtocolError

TWIST = "geometry_msgs/msg/Twist"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
CDR_LE_HEADER = b"\x00\x01\x00\x00"
MAX_POSE_BYTES = 4096  # a PoseStamped is ~100 bytes plus its frame_id


@lru_cache(maxsize=1)
def _store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def world_to_body(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    """A world-frame planar velocity in the frame of a body with heading ``yaw`` [rad]."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx + s * vy, -s * vx + c * vy


def encode_twist(vx: float, vy: float, wz: float) -> bytes:
    """CDR (little endian, with encapsulation header) of a Twist with linear (vx, vy, 0) and
    angular (0, 0, wz)."""
    st = _store()
    v3 = st.types["geometry_msgs/msg/Vector3"]
    msg = st.types[TWIST](
        linear=v3(x=float(vx), y=float(vy), z=0.0), angular=v3(x=0.0, y=0.0, z=float(wz))
    )
    return bytes(st.serialize_cdr(msg, TWIST))


@lru_cache(maxsize=1)
def zero_twist() -> bytes:
    """The all-zero Twist (the stop command)."""
    return encode_twist(0.0, 0.0, 0.0)


def decode_twist(payload: bytes) -> tuple[float, float, float, float, float, float]:
    """(linear x, y, z, angular x, y, z) of a Twist; ProtocolError if it does not decode."""
    m = _deserialize(payload, TWIST, 256)
    a, b = m.linear, m.angular
    return (a.x, a.y, a.z, b.x, b.y, b.z)


@dataclass(frozen=True)
class Pose2D:
    stamp: float  # header.stamp [s]
    frame_id: str
    x: float
    y: float
    yaw: float


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading of the body's x axis in the world x-y plane (ZYX yaw)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def decode_pose_stamped(payload: bytes) -> Pose2D:
    """Planar pose of a PoseStamped; ProtocolError if it does not decode, is not finite, or its
    quaternion is far from unit length."""
    m = _deserialize(payload, POSE_STAMPED, MAX_POSE_BYTES)
    p, q = m.pose.position, m.pose.orientation
    stamp = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
    vals = (p.x, p.y, q.x, q.y, q.z, q.w, stamp)
    if not all(math.isfinite(v) for v in vals):
        raise ProtocolError("bad field", "not finite")
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if abs(norm - 1.0) > 1e-3:
        raise ProtocolError("bad field", f"quaternion norm {norm:g}")
    return Pose2D(float(stamp), str(m.header.frame_id), float(p.x), float(p.y),
                  yaw_of_quaternion(q.x, q.y, q.z, q.w))  # fmt: skip


def encode_pose_stamped(
    stamp: float, x: float, y: float, yaw: float, frame_id: str = "world", z: float = 0.0
) -> bytes:
    """CDR of a PoseStamped at a planar pose (what a ROS 2 mocap driver publishes)."""
    st = _store()
    T = st.types
    sec = math.floor(stamp)
    nsec = min(int(round((stamp - sec) * 1e9)), 999_999_999)
    msg = T[POSE_STAMPED](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nsec), frame_id=frame_id
        ),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
            ),
        ),
    )
    return bytes(st.serialize_cdr(msg, POSE_STAMPED))


def _deserialize(payload: bytes, typename: str, limit: int):
    if len(payload) > limit:
        raise ProtocolError("too large", f"{len(payload)} bytes")
    if len(payload) < 4 or payload[:4] != CDR_LE_HEADER:
        raise ProtocolError("undecodable", "not little-endian CDR")
    try:
        return _store().deserialize_cdr(payload, typename)
    except Exception:  # noqa: BLE001 - any decoding failure is a malformed payload
        raise ProtocolError("undecodable", typename) from None
