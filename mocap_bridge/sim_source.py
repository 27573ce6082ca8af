"""Pose source ``sim``: the simulator's ground truth (``Keys.truth()``) over Zenoh."""

from __future__ import annotations

import numpy as np
from cbfmix.mocap_bridge.source import PoseFrame, QueuedSource

from cbfmix.protocol import Keys, ProtocolError, decode
from cbfmix.scenario import Scenario


class SimSource(QueuedSource):
    """Frames from the sim's truth messages; the callback only queues the raw payload."""

    name = "sim"

    def __init__(self, session, keys: Keys, scenario: Scenario, maxsize: int = 4096):
        super().__init__(maxsize)
        self.n = scenario.n
        self.m = len(scenario.extras)
        self._all = np.ones(self.n, dtype=bool)
        self._all_extra = np.ones(self.m, dtype=bool)
        self._last_seq: int | None = None
        self.gaps = 0  # truth messages missed (sequence gaps)
        self._sub = session.declare_subscriber(keys.truth(), self._on_sample)

    def _on_sample(self, sample) -> None:
        self.push(sample.payload.to_bytes())

    def summary(self) -> str:
        return f"truth gaps {self.gaps}"

    def parse(self, item: object, received: float) -> PoseFrame:
        msg = decode("truth", item)  # type: ignore[arg-type]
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
