"""Plausibility gates on what an agent hears: no single packet can teleport a robot or freeze
the team.

:class:`JumpGate` refuses a position that moved farther than physics allows since the last
accepted one of the same robot: ``|p - p_last| <= v_bound * (stamp - stamp_last) + slack``,
where ``v_bound`` is the speed box's diagonal (``sqrt(2) * max_speed``, each axis is bounded)
with a 50 % allowance plus the actuator noise, and ``slack`` covers the motion-capture noise.
:class:`ClockGate` refuses a control tick more than ``jump`` ticks away from the last accepted
one, ahead or behind.

**Re-acquire rule** (both gates): a refused value starts a candidate track; ``REACQUIRE``
refused values in a row that agree with each other (each plausible from the previous one by
the same rule) are accepted: the robot really was moved (picked up in the lab, a mocap body
re-identified) or the clock really restarted. One forged packet therefore costs nothing, and
a forger must out-publish the real source persistently, which the authenticated transport
(docs/security.md) rules out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

REACQUIRE = 5  # agreeing refused values in a row that re-acquire a track
SPEED_ALLOWANCE = 1.5  # x the speed box's diagonal
POSE_SLACK_M = 0.05  # [m] plus NOISE_SIGMAS x the mocap noise
NOISE_SIGMAS = 10.0


@dataclass
class _Track:
    x: float
    y: float
    stamp: float


class JumpGate:
    """Per-robot position plausibility; ``admit`` says whether a new pose may be used."""

    def __init__(self, max_speed: float | None, *, noise_std: float = 0.0,
                 actuator_noise: float = 0.0):  # fmt: skip
        self.v = (
            None
            if max_speed is None
            else SPEED_ALLOWANCE * math.sqrt(2.0) * float(max_speed)
            + NOISE_SIGMAS * float(actuator_noise)
        )
        self.slack = POSE_SLACK_M + NOISE_SIGMAS * float(noise_std)
        self._last: dict[int, _Track] = {}
        self._cand: dict[int, tuple[_Track, int]] = {}
        self.refused = 0
        self.reacquired = 0

    def _plausible(self, a: _Track, x: float, y: float, stamp: float) -> bool:
        dt = stamp - a.stamp
        if dt <= 0:
            return math.hypot(x - a.x, y - a.y) <= self.slack
        return math.hypot(x - a.x, y - a.y) <= self.v * dt + self.slack

    def admit(self, robot: int, x: float, y: float, stamp: float) -> bool:
        if self.v is None or not (math.isfinite(x) and math.isfinite(y) and math.isfinite(stamp)):
            return self.v is None and math.isfinite(x) and math.isfinite(y)
        last = self._last.get(robot)
        if last is None or stamp < last.stamp or self._plausible(last, x, y, stamp):
            # an older stamp is the caller's to order; it does not move the track
            if last is None or stamp >= last.stamp:
                self._last[robot] = _Track(x, y, stamp)
                self._cand.pop(robot, None)
            return True
        cand = self._cand.get(robot)
        n = cand[1] + 1 if cand is not None and self._plausible(cand[0], x, y, stamp) else 1
        if n >= REACQUIRE:
            self._last[robot] = _Track(x, y, stamp)
            self._cand.pop(robot, None)
            self.reacquired += 1
            return True
        self._cand[robot] = (_Track(x, y, stamp), n)
        self.refused += 1
        return False


class ClockGate:
    """Control ticks: the first is accepted; later ones within ``jump`` of the last accepted
    one (an older tick is the caller's to ignore), or re-acquired by the rule above."""

    def __init__(self, jump: int):
        self.jump = int(jump)
        self.last: int | None = None
        self._cand: tuple[int, int] | None = None  # (tick, agreeing count)
        self.refused = 0
        self.reacquired = 0

    def admit(self, tick: int) -> bool:
        if self.last is None or abs(tick - self.last) <= self.jump:
            if self.last is None or tick > self.last:
                self.last = tick
            self._cand = None
            return True
        c = self._cand
        n = c[1] + 1 if c is not None and 0 < tick - c[0] <= self.jump else 1
        if n >= REACQUIRE:
            self.last, self._cand = tick, None
            self.reacquired += 1
            return True
        self._cand = (tick, n)
        self.refused += 1
        return False
