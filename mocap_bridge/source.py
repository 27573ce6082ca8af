"""The pose-source interface of the mocap bridge: frames of tracked bodies, whatever the source.

A source delivers :class:`PoseFrame` objects through ``next_frame(timeout)``; the bridge turns
them into pose, extra-agent and clock messages (:mod:`cbfmix.mocap_bridge.bridge`). The
simulator source (:mod:`cbfmix.mocap_bridge.sim_source`) decodes the sim's ground truth from
Zenoh; the Qualisys source (:mod:`cbfmix.mocap_bridge.qualisys`) runs ``qtm_rt`` in an asyncio
loop on a thread and queues QTM's 6D packets; the ROS 2 source
(:mod:`cbfmix.mocap_bridge.ros2_source`) decodes ``geometry_msgs/msg/PoseStamped`` samples.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cbfmix.protocol import DropCounter


@dataclass(frozen=True)
class PoseFrame:
    """One instant of the tracked world. Positions [m], yaw [rad], stamp [s] in source time."""

    stamp: float  # source time: sim time for the sim source, QTM time for Qualisys
    p: np.ndarray  # (N, 2) robots, row i = robot i + 1
    yaw: np.ndarray  # (N,)
    extra: np.ndarray  # (M, 2) extra agents
    valid: np.ndarray  # (N,) bool: False = not tracked in this frame (published as a dropout)
    extra_valid: np.ndarray  # (M,) bool
    received: float  # time.monotonic() when the frame arrived
    source_frame: int | None = None  # the source's own frame number (QTM's), if it has one


class PoseSource(Protocol):
    """What the bridge needs from a source."""

    name: str
    drops: DropCounter

    def next_frame(self, timeout: float) -> PoseFrame | None:
        """The next frame, or None if none arrived within ``timeout`` seconds."""
        ...

    def close(self) -> None: ...


class QueuedSource:
    """Base for sources fed from another thread (a Zenoh callback, an asyncio loop).

    The producer calls :meth:`push` with a raw item (cheap: no decoding); :meth:`next_frame`,
    called by the bridge's loop, turns items into frames with :meth:`parse` (override), which
    raises :class:`cbfmix.protocol.ProtocolError` for anything malformed (counted, skipped).
    """

    name = "queued"

    def __init__(self, maxsize: int = 4096):
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.drops = DropCounter()

    def push(self, item: object) -> None:
        """Producer side; never blocks (a full queue drops the item and counts it)."""
        try:
            self._q.put_nowait((item, time.monotonic()))
        except queue.Full:
            self.drops.drop("queue full")

    def parse(self, item: object, received: float) -> PoseFrame:  # pragma: no cover - abstract
        raise NotImplementedError

    def next_frame(self, timeout: float) -> PoseFrame | None:
        from cbfmix.protocol import ProtocolError

        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            try:
                item, received = (
                    self._q.get(timeout=max(remaining, 0.0))
                    if remaining > 0
                    else self._q.get_nowait()
                )
            except queue.Empty:
                return None
            try:
                return self.parse(item, received)
            except ProtocolError as exc:
                self.drops.drop(exc.reason)

    def close(self) -> None:
        pass
