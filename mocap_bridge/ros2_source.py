"""Pose source ``ros2``: ``geometry_msgs/msg/PoseStamped`` samples, one Zenoh key per body, as
a ROS 2 motion-capture driver publishes them through ``zenoh-bridge-ros2dds``.

Keys come from the scenario's ``mocap.ros2`` (``poses: {robot id: key}``, ``extras: {extra
id: key}``). Each sample is decoded with :func:`cbfmix.ros2.decode_pose_stamped` (position x,
y; yaw of the quaternion; ``header.stamp`` as the source time); one that does not decode is
dropped and counted.

Bodies arrive one sample at a time, so the source groups them into frames: a frame is emitted
once every body has a sample newer than the previous frame, or once the newest sample is a
mocap period (``1 / mocap.rate_hz``) ahead of the oldest pending one, or once a pending sample
has waited a mocap period of wall time (a body that stopped reporting does not hold the others
back). The frame's stamp is the newest pending stamp; a body is in it (``valid``) when it has
a sample since the previous frame and that sample is less than one mocap period older than the
frame's stamp, so a position is at most one period older than its label (a body with no new
sample is left out: it is never republished as if it were fresh). Drivers that stamp every
body of a mocap frame alike (the usual case) give frames whose samples all share the stamp.

Source time is ``header.stamp - t0``, where ``t0`` is the first stamp seen rounded down to a
whole second: ROS stamps are Unix times, and small stamps keep every tick computation exact.
"""

from __future__ import annotations

import math
import queue
import time

import numpy as np
from cbfmix.mocap_bridge.source import PoseFrame

from cbfmix import ros2
from cbfmix.protocol import DropCounter, ProtocolError
from cbfmix.scenario import Scenario

DEFAULT_RATE_HZ = 100.0


class Ros2PoseSource:
    name = "ros2"

    def __init__(self, session, scenario: Scenario, maxsize: int = 4096):
        cfg = (scenario.mocap or {}).get("ros2")
        if not isinstance(cfg, dict):
            from cbfmix.errors import CbfmixError

            raise CbfmixError(f"{scenario.source}: mocap.ros2: is required for --source ros2")
        self.n, self.m = scenario.n, len(scenario.extras)
        self.period = 1.0 / float((scenario.mocap or {}).get("rate_hz", DEFAULT_RATE_HZ))
        poses, extras = cfg["poses"], cfg.get("extras") or {}
        # body index: robots 0..n-1, extras n..n+m-1
        self.keys = [str(poses[i]) for i in range(1, self.n + 1)]
        self.keys += [str(extras[k]) for k in range(1, self.m + 1)]
        self.drops = DropCounter()
        self.samples = 0
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self._t0: float | None = None
        self._latest: list[tuple[float, float, float, float] | None] = [None] * len(self.keys)
        self._pending: dict[int, float] = {}  # body -> monotonic arrival of its pending sample
        self._subs = [
            session.declare_subscriber(k, self._listener(b)) for b, k in enumerate(self.keys)
        ]

    def _listener(self, body: int):
        def on_sample(sample) -> None:  # Zenoh thread: queue only
            try:
                self._q.put_nowait((body, sample.payload.to_bytes(), time.monotonic()))
            except queue.Full:
                self.drops.drop("queue full")

        return on_sample

    def summary(self) -> str:
        return f"PoseStamped samples {self.samples}"

    def add(self, body: int, payload: bytes, received: float) -> None:
        """One sample (the queue's consumer; tests call it directly)."""
        try:
            pose = ros2.decode_pose_stamped(payload)
        except ProtocolError as exc:
            self.drops.drop(exc.reason)
            return
        if self._t0 is None:
            self._t0 = float(math.floor(pose.stamp))
        stamp = pose.stamp - self._t0
        old = self._latest[body]
        if old is not None and stamp <= old[0]:
            self.drops.drop("old sample")
            return
        self.samples += 1
        self._latest[body] = (stamp, pose.x, pose.y, pose.yaw)
        self._pending.setdefault(body, received)

    def ready(self, now: float) -> bool:
        """Whether the pending samples make a frame now."""
        if not self._pending:
            return False
        if len(self._pending) == len(self.keys):
            return True
        stamps = [self._latest[b][0] for b in self._pending]  # type: ignore[index]
        if max(stamps) - min(stamps) >= self.period - 1e-9:
            return True
        return now - min(self._pending.values()) >= self.period

    def frame(self, received: float) -> PoseFrame:
        """The frame of the pending samples (call when :meth:`ready`)."""
        top = max(self._latest[b][0] for b in self._pending)  # type: ignore[index]
        n, m = self.n, self.m
        p, yaw, valid = np.zeros((n, 2)), np.zeros(n), np.zeros(n, dtype=bool)
        ex, ex_valid = np.zeros((m, 2)), np.zeros(m, dtype=bool)
        for b, s in enumerate(self._latest):
            if s is None or b not in self._pending or top - s[0] >= self.period - 1e-9:
                continue
            if b < n:
                p[b], yaw[b], valid[b] = (s[1], s[2]), s[3], True
            else:
                ex[b - n], ex_valid[b - n] = (s[1], s[2]), True
        self._pending.clear()
        return PoseFrame(top, p, yaw, ex, valid, ex_valid, received)

    def next_frame(self, timeout: float) -> PoseFrame | None:
        deadline = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            if self.ready(now):
                return self.frame(now)
            wait = deadline - now
            if self._pending:
                wait = min(wait, min(self._pending.values()) + self.period - now)
            try:
                body, payload, received = self._q.get(timeout=max(wait, 0.0))
            except queue.Empty:
                if time.monotonic() >= deadline and not self.ready(time.monotonic()):
                    return None
                continue
            self.add(body, payload, received)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - session already closing
                pass
