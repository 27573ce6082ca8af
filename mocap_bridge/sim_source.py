"""Pose source ``sim``: the simulator's ground truth (``Keys.truth()``) over Zenoh.

The truth messages wait in a ring channel that the bridge's loop reads itself: no Python runs
on Zenoh's receive thread for them and no other thread stands between the receipt and the
bridge (the callback thread and queue this replaced cost the bridge 0.3-0.5 ms of CPU per k5
control tick). ``recv()`` has no timeout, so a small thread wakes the loop every
:data:`WAKE_EVERY` seconds with a session-local empty sample on the same key: the bridge still
sees its stop flag within that time when no truth comes (the sim stopped or not started).
"""

from __future__ import annotations

import threading
import time

import numpy as np
from cbfmix.mocap_bridge.source import PoseFrame

from cbfmix import transport
from cbfmix.protocol import DropCounter, Keys, ProtocolError, decode
from cbfmix.scenario import Scenario

WAKE_EVERY = 0.1  # [s] the loop's longest wait for a truth message before it looks up


class SimSource:
    """Frames from the sim's truth messages, read on the bridge's thread."""

    name = "sim"

    def __init__(self, session, keys: Keys, scenario: Scenario, maxsize: int = 4096):
        import zenoh

        self.n = scenario.n
        self.m = len(scenario.extras)
        self.drops = DropCounter()
        self._all = np.ones(self.n, dtype=bool)
        self._all_extra = np.ones(self.m, dtype=bool)
        self._last_seq: int | None = None
        self.gaps = 0  # truth messages missed (sequence gaps)
        self.wakes = 0  # wake samples read
        # a ring drops its oldest message when full (counted as gaps): never blocks Zenoh
        self._sub = session.declare_subscriber(keys.truth(), zenoh.handlers.RingChannel(maxsize))
        self._wake = session.declare_publisher(
            keys.truth(), allowed_destination=zenoh.Locality.SESSION_LOCAL
        )
        self._closed = threading.Event()
        self._waker = threading.Thread(target=self._wake_loop, name="cbfmix-mocap-waker",
                                       daemon=True)  # fmt: skip
        self._waker.start()

    def _wake_loop(self) -> None:
        while not self._closed.wait(WAKE_EVERY):
            try:
                self._wake.put(b"", attachment=transport.WAKE)
            except Exception:  # noqa: BLE001 - the session is closing
                return

    def next_frame(self, timeout: float) -> PoseFrame | None:
        """The next truth as a frame, or None once ``timeout`` has passed (to within a wake)
        with none, or the session is closed. A malformed message is dropped and counted."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                smp = self._sub.recv()
            except Exception:  # noqa: BLE001 - the session is closed
                return None
            if transport.is_wake(smp):  # the loop may look up
                self.wakes += 1
                if time.monotonic() >= deadline:
                    return None
                continue
            try:
                return self.parse(smp.payload.to_bytes(), time.monotonic())
            except ProtocolError as exc:
                self.drops.drop(exc.reason)

    def close(self) -> None:
        self._closed.set()
        self._waker.join(1.0)

    def summary(self) -> str:
        return f"truth gaps {self.gaps}"

    def parse(self, item: bytes, received: float) -> PoseFrame:
        msg = decode("truth", item)
        p, yaw, extra = msg["p"], msg["yaw"], msg["extra"]
        if len(p) != 2 * self.n or len(yaw) != self.n or len(extra) != 2 * self.m:
            raise ProtocolError("truth shape", f"p {len(p)}, yaw {len(yaw)}, extra {len(extra)}")
        if msg["stamp"] < 0:
            raise ProtocolError("bad field", "stamp")
        if self._last_seq is not None and msg["seq"] > self._last_seq + 1:
            self.gaps += msg["seq"] - self._last_seq - 1
        self._last_seq = msg["seq"]
        return PoseFrame(
            stamp=float(msg["stamp"]),
            p=np.asarray(p, dtype=float).reshape(self.n, 2),
            yaw=np.asarray(yaw, dtype=float),
            extra=np.asarray(extra, dtype=float).reshape(self.m, 2),
            valid=self._all,
            extra_valid=self._all_extra,
            received=received,
        )
