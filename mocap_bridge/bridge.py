"""The mocap model and control clock without I/O: source frames in, messages to publish out.

Sampling: a frame is captured when its stamp enters a new mocap period (sample index
``floor(stamp * rate_hz)`` increased), so poses come at ``rate_hz`` in source time (at most
one per frame: a mocap faster than the sim gives one sample per sim step). A captured sample
gets seeded Gaussian noise on x and y (``noise_std`` [m], yaw untouched), each body is dropped
with probability ``dropout``, and the sample is held until the source time reaches
``stamp + latency_s``; its messages keep the capture stamp. While source time stands still
(the sim before "start") the newest frame is re-sampled every ``1 / rate_hz`` seconds of wall
time and published at once (nothing moves, so a delayed sample would be the same).

Clock: whenever the source time reaches tick k / control_rate_hz (``k`` larger than the last
tick published), tick k is emitted after the poses released at that instant, so an agent that
starts tick k on the clock finds the poses of that instant already delivered. Ticks are never
replayed: if the source skips a tick boundary, only the newest tick is emitted (counted in
``skipped_ticks``). A source time that goes backwards resets the bridge (a restarted sim).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from cbfmix.mocap_bridge.source import PoseFrame

from cbfmix.scenario import Scenario

EPS = 1e-9  # [s] stamps are k / rate sums; compare with a little slack
DEFAULT_RATE_HZ = 100.0


@dataclass(frozen=True)
class MocapModel:
    rate_hz: float = DEFAULT_RATE_HZ
    noise_std: float = 0.0  # [m]
    latency_s: float = 0.0  # [s] in source time
    dropout: float = 0.0  # probability a body's sample is not published

    @classmethod
    def from_scenario(cls, scenario: Scenario, rate_hz: float | None = None) -> MocapModel:
        m = scenario.mocap or {}
        return cls(
            rate_hz=float(rate_hz if rate_hz is not None else m.get("rate_hz", DEFAULT_RATE_HZ)),
            noise_std=float(m.get("noise_std", 0.0)),
            latency_s=float(m.get("latency_s", 0.0)),
            dropout=float(m.get("dropout", 0.0)),
        )


@dataclass(frozen=True)
class Out:
    """One message to publish. kind "pose" (index = robot id, 1-based), "extra" (index = extra
    agent number, 1-based) or "clock" (index = tick)."""

    kind: str
    index: int
    stamp: float
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    frame: int = 0  # mocap sample number (gaps = dropouts); for clock messages the tick
    pose_stamp: float | None = None  # clock: stamp of the newest frame published before it
    source_frame: int | None = None  # the source's frame number (QTM's); clock: of pose_stamp


def _index(t: float, rate: float) -> int:
    """floor(t * rate), robust to t = k / rate being a hair below the boundary."""
    return int(math.floor(t * rate + 1e-6))


class PoseBridge:
    """Turns source frames into pose, extra and clock messages (call :meth:`process` per frame)."""

    def __init__(self, model: MocapModel, control_rate_hz: float, seed: int = 0):
        if not model.rate_hz > 0 or not control_rate_hz > 0:
            raise ValueError("mocap and control rates must be > 0")
        self.model = model
        self.control_rate = float(control_rate_hz)
        self.rng = np.random.default_rng(seed)
        self.skipped_ticks = 0
        self.resets = 0
        self.samples = 0  # captured samples
        self.dropped_bodies = 0  # body samples removed by the dropout model
        self._reset()

    def _reset(self) -> None:
        self._last_stamp: float | None = None
        self._last_sample = -1  # mocap sample index of the last capture
        self._last_capture_wall = -math.inf
        self._last_tick = -1
        self._held: deque[tuple[float, list[Out]]] = deque()  # (release stamp, messages)
        self._pose_stamp: float | None = None  # stamp of the newest frame published
        self._pose_source_frame: int | None = None  # its source frame number

    @property
    def last_tick(self) -> int:
        return self._last_tick

    def _capture(self, f: PoseFrame, index: int) -> list[Out]:
        m = self.model
        out: list[Out] = []
        self.samples += 1
        n, k = len(f.p), len(f.extra)
        noise = self.rng.normal(0.0, m.noise_std, size=(n + k, 2)) if m.noise_std > 0 else None
        drop = self.rng.random(n + k) < m.dropout if m.dropout > 0 else np.zeros(n + k, bool)
        for i in range(n):
            if not f.valid[i] or drop[i]:
                self.dropped_bodies += int(bool(drop[i]))
                continue
            x, y = f.p[i]
            if noise is not None:
                x, y = x + noise[i, 0], y + noise[i, 1]
            out.append(
                Out("pose", i + 1, f.stamp, float(x), float(y), float(f.yaw[i]), index,
                    source_frame=f.source_frame)
            )  # fmt: skip
        for j in range(k):
            if not f.extra_valid[j] or drop[n + j]:
                self.dropped_bodies += int(bool(drop[n + j]))
                continue
            x, y = f.extra[j]
            if noise is not None:
                x, y = x + noise[n + j, 0], y + noise[n + j, 1]
            out.append(
                Out("extra", j + 1, f.stamp, float(x), float(y), 0.0, index,
                    source_frame=f.source_frame)
            )  # fmt: skip
        return out

    def process(self, f: PoseFrame, wall: float) -> list[Out]:
        """Messages to publish now, in order, for frame ``f`` received at monotonic ``wall``."""
        t = f.stamp
        if self._last_stamp is not None and t < self._last_stamp - EPS:
            self.resets += 1
            self._reset()
        frozen = self._last_stamp is not None and abs(t - self._last_stamp) <= EPS
        self._last_stamp = t
        out: list[Out] = []
        idx = _index(t, self.model.rate_hz)
        if not frozen:
            if idx > self._last_sample:
                self._last_sample = idx
                self._last_capture_wall = wall
                self._held.append((t + self.model.latency_s, self._capture(f, idx)))
        elif wall - self._last_capture_wall >= 1.0 / self.model.rate_hz - 1e-4:
            # source time stands still: keep publishing the frozen world at the mocap rate
            self._last_capture_wall = wall
            out.extend(self._capture(f, idx))
        while self._held and self._held[0][0] <= t + EPS:
            out.extend(self._held.popleft()[1])
        for o in out:
            self._pose_stamp = o.stamp
            self._pose_source_frame = o.source_frame
        tick = _index(t, self.control_rate)
        if tick > self._last_tick:
            if self._last_tick >= 0:
                self.skipped_ticks += tick - self._last_tick - 1
            self._last_tick = tick
            out.append(
                Out(
                    "clock",
                    tick,
                    tick / self.control_rate,
                    frame=tick,
                    pose_stamp=self._pose_stamp,
                    source_frame=self._pose_source_frame,
                )
            )
        return out
