"""Gamepad teleop with a deadman button, read through Linux evdev (the ``evdev`` package).

Pure part (tested with evdev's own event objects): :class:`GamepadState` takes input events
and gives the world-frame command. Each axis is normalised to [-1, 1] from its ``absinfo``
range, a dead zone around the centre reads 0 and the rest is rescaled to reach 1 at full
deflection (no jump at the dead zone's edge), inverted if asked, and scaled by
``max_speed`` (clipped to the scenario's ``safety.max_speed``). The command is zero unless the
deadman button is held; releasing it gives zero at once. A ``SYN_DROPPED`` (the kernel's
buffer overflowed) makes the state unknown: zero until the device is read back
(:meth:`GamepadState.resync`).

I/O part: :class:`GamepadReader` opens the device (a path, or a name matched against evdev's
device list), reads events without blocking the operator's loop, and when the device
disappears (unplugged, out of radio range: reads fail) zeroes the command at once and reopens
it every ``lost_s``; the bound on the time to zero is one read of the loop, at most
``lost_s``. A pad that goes silent while still connected keeps its state, as it should: a
held stick sends no events.
"""

from __future__ import annotations

import errno
import math
import select
import time
from collections.abc import Callable, Iterable

from cbfmix.scenario import Gamepad

EV_SYN, EV_KEY, EV_ABS = 0x00, 0x01, 0x03
SYN_DROPPED = 3


class GamepadError(Exception):
    """A configuration problem (unknown code name, device without the axis); names the field."""


def code_of(name: str | int, field: str) -> int:
    """An evdev code from its name (``ABS_Y``) or number; GamepadError naming the field."""
    if isinstance(name, int):
        return name
    from evdev import ecodes

    code = ecodes.ecodes.get(name)
    if code is None:
        raise GamepadError(f"human.input.gamepad.{field}: {name!r} is not an evdev code name")
    return int(code)


def normalise(value: float, lo: float, hi: float, dead_zone: float) -> float:
    """An axis reading in [lo, hi] -> [-1, 1], with the dead zone and rescaling."""
    if not hi > lo:
        return 0.0
    n = 2.0 * (float(value) - lo) / (hi - lo) - 1.0
    n = max(-1.0, min(1.0, n))
    a = abs(n)
    if a <= dead_zone:
        return 0.0
    return math.copysign((a - dead_zone) / (1.0 - dead_zone), n)


class GamepadState:
    """Events in, command out. ``ranges``: code -> (min, max) of each used axis."""

    def __init__(
        self,
        cfg: Gamepad,
        ranges: dict[int, tuple[float, float]],
        speed_limit: float | None = None,
    ):
        self.cfg = cfg
        self.ax = code_of(cfg.axis_x, "axis_x")
        self.ay = code_of(cfg.axis_y, "axis_y")
        self.deadman = code_of(cfg.deadman_button, "deadman_button")
        self.ranges = dict(ranges)
        self.speed = float(cfg.max_speed)
        if speed_limit is not None:
            self.speed = min(self.speed, float(speed_limit))
        self.raw: dict[int, float] = {}
        self.held = False
        self.synced = True  # False after SYN_DROPPED until resync
        self.connected = True
        self.events = 0

    def handle(self, ev) -> None:
        """One evdev event (anything with ``type``, ``code``, ``value``)."""
        self.events += 1
        if ev.type == EV_SYN and ev.code == SYN_DROPPED:
            self.synced = False
        elif ev.type == EV_ABS and ev.code in (self.ax, self.ay):
            self.raw[ev.code] = float(ev.value)
        elif ev.type == EV_KEY and ev.code == self.deadman:
            self.held = ev.value != 0  # 1 pressed, 2 auto-repeat, 0 released

    def resync(self, axes: dict[int, float], keys_down: Iterable[int]) -> None:
        """State read back from the device (after opening it, or after SYN_DROPPED)."""
        self.raw.update(axes)
        self.held = self.deadman in set(keys_down)
        self.synced = True
        self.connected = True

    def lost(self) -> None:
        self.connected = False
        self.held = False
        self.raw.clear()

    def axis(self, code: int, invert: bool) -> float:
        if code not in self.raw or code not in self.ranges:
            return 0.0
        lo, hi = self.ranges[code]
        n = normalise(self.raw[code], lo, hi, self.cfg.dead_zone)
        return -n if invert else n

    def command(self) -> tuple[float, float]:
        """(vx, vy) [m/s], world frame; zero unless connected, in sync and the deadman held."""
        if not (self.connected and self.synced and self.held):
            return 0.0, 0.0
        vx = self.speed * self.axis(self.ax, self.cfg.invert_x)
        vy = self.speed * self.axis(self.ay, self.cfg.invert_y)
        return vx + 0.0, vy + 0.0  # no -0.0 on the wire


def _open_evdev(device: str):
    """An evdev InputDevice by path, or by name among the readable devices; None if absent."""
    import evdev

    if device.startswith("/"):
        try:
            return evdev.InputDevice(device)
        except OSError:
            return None
    for path in evdev.list_devices():
        try:
            d = evdev.InputDevice(path)
        except OSError:
            continue
        if d.name == device:
            return d
        d.close()
    return None


class GamepadReader:
    """Keeps a :class:`GamepadState` up to date from a device; survives the device going away.

    ``opener(device) -> device object or None``; the object needs ``fileno()``, ``read()``
    (an iterable of events; BlockingIOError when there is none), ``absinfo(code)`` (with
    ``min`` and ``max``), ``active_keys()`` and ``close()``: evdev's InputDevice, or a test
    double.
    """

    def __init__(
        self,
        cfg: Gamepad,
        speed_limit: float | None = None,
        opener: Callable[[str], object | None] = _open_evdev,
        log: Callable[[str], None] = lambda s: None,
    ):
        self.cfg = cfg
        self.opener = opener
        self.log = log
        self.speed_limit = speed_limit
        self.dev = None
        self.state: GamepadState | None = None
        self.losses = 0
        self.opens = 0
        self._next_open = 0.0
        self._check = GamepadState(cfg, {}, speed_limit)  # resolves the code names now

    def command(self) -> tuple[float, float]:
        return (0.0, 0.0) if self.state is None else self.state.command()

    def _try_open(self, now: float) -> None:
        if now < self._next_open:
            return
        self._next_open = now + self.cfg.lost_s
        dev = self.opener(self.cfg.device)
        if dev is None:
            return
        try:
            ranges = {}
            for field, code in (("axis_x", self._check.ax), ("axis_y", self._check.ay)):
                info = dev.absinfo(code)
                if info is None:
                    raise GamepadError(
                        f"human.input.gamepad.{field}: the device has no axis {code}"
                    )
                ranges[code] = (float(info.min), float(info.max))
            state = GamepadState(self.cfg, ranges, self.speed_limit)
            state.resync({c: float(dev.absinfo(c).value) for c in ranges}, dev.active_keys() or ())
        except OSError:
            dev.close()
            return
        except GamepadError:
            dev.close()
            raise
        self.dev, self.state = dev, state
        self.opens += 1
        self.log(f"gamepad {self.cfg.device}: open (deadman {self.cfg.deadman_button})")

    def _drop(self, why: str) -> None:
        if self.dev is not None:
            try:
                self.dev.close()
            except OSError:
                pass
        self.dev = None
        if self.state is not None:
            self.state.lost()
        self.losses += 1
        self.log(f"gamepad {self.cfg.device}: lost ({why}); the command is zero")

    def poll(self, timeout: float, now: Callable[[], float] = time.monotonic) -> None:
        """Read what the device has (waiting at most ``timeout`` s for it), or try to open it."""
        if self.dev is None:
            self._try_open(now())
            if self.dev is None:
                time.sleep(max(0.0, min(timeout, self._next_open - now())))
                return
        try:
            ready, _, _ = select.select([self.dev.fileno()], [], [], max(timeout, 0.0))
            if not ready:
                return
            for ev in self.dev.read():
                self.state.handle(ev)
            if not self.state.synced:
                codes = list(self.state.ranges)
                self.state.resync(
                    {c: float(self.dev.absinfo(c).value) for c in codes},
                    self.dev.active_keys() or (),
                )
        except BlockingIOError:
            return
        except (OSError, ValueError) as exc:  # ENODEV: unplugged; EBADF/ValueError: fd closed
            name = errno.errorcode.get(getattr(exc, "errno", 0) or 0, type(exc).__name__)
            self._drop(name)

    def close(self) -> None:
        if self.dev is not None:
            try:
                self.dev.close()
            except OSError:
                pass
            self.dev = None
