"""Gamepad teleop with a deadman (cbfmix.operator.gamepad), fed with evdev's own event objects
(``evdev.InputEvent``) through a stand-in device, never a real one; the uinput test creates a
virtual kernel device where /dev/uinput exists (it does not on every machine: then it skips).
"""

from __future__ import annotations

import errno
import os
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

evdev = pytest.importorskip("evdev")
from cbfmix.operator.gamepad import (  # noqa: E402
    GamepadError,
    GamepadReader,
    GamepadState,
    normalise,
)
from evdev import AbsInfo, InputEvent, ecodes  # noqa: E402

from cbfmix.scenario import Gamepad, ScenarioError, parse_scenario  # noqa: E402
from tests.helpers import base_dict  # noqa: E402

LO, HI = 0, 255  # an 8-bit stick, centre 127.5
RANGES = {ecodes.ABS_X: (LO, HI), ecodes.ABS_Y: (LO, HI)}


def ev(etype, code, value, t=0.0):
    return InputEvent(int(t), int((t % 1) * 1e6), etype, code, value)


def stick(x=None, y=None):
    out = []
    if x is not None:
        out.append(ev(ecodes.EV_ABS, ecodes.ABS_X, x))
    if y is not None:
        out.append(ev(ecodes.EV_ABS, ecodes.ABS_Y, y))
    return out + [ev(ecodes.EV_SYN, ecodes.SYN_REPORT, 0)]


def deadman(pressed: bool):
    return [ev(ecodes.EV_KEY, ecodes.BTN_TL, int(pressed)), ev(ecodes.EV_SYN, 0, 0)]


def pad(**kw) -> Gamepad:
    return Gamepad(device="/dev/input/event-test", **{"max_speed": 0.4, **kw})


# ------------------------------------------------------------------ pure parts


def test_normalise_centre_extremes_and_dead_zone():
    assert normalise(127.5, LO, HI, 0.1) == 0.0
    assert normalise(LO, LO, HI, 0.1) == -1.0 and normalise(HI, LO, HI, 0.1) == 1.0
    assert normalise(127.5 + 0.1 * 127.5, LO, HI, 0.1) == pytest.approx(0.0, abs=1e-12)
    assert normalise(127.5 + 0.55 * 127.5, LO, HI, 0.1) == pytest.approx(0.5)
    assert normalise(1e9, LO, HI, 0.0) == 1.0  # out of range reads clipped
    assert normalise(5, 3, 3, 0.1) == 0.0  # a broken range reads zero


@given(st.floats(-10, 300), st.floats(-10, 300), st.floats(0, 0.9))
def test_normalise_is_monotone_bounded_and_odd(a, b, dz):
    na, nb = normalise(a, LO, HI, dz), normalise(b, LO, HI, dz)
    assert -1 <= na <= 1
    if a <= b:
        assert na <= nb
    assert normalise(255 - a, LO, HI, dz) == pytest.approx(-na, abs=1e-12)


def test_zero_unless_the_deadman_is_held():
    s = GamepadState(pad(), RANGES)
    for e in stick(x=LO, y=LO):  # full up-left: +x, +y with the default inversions
        s.handle(e)
    assert s.command() == (0.0, 0.0)
    for e in deadman(True):
        s.handle(e)
    assert s.command() == pytest.approx((0.4, 0.4))
    for e in stick(x=HI, y=127):  # right, centred vertically
        s.handle(e)
    assert s.command() == pytest.approx((0.0, -0.4))
    s.handle(ev(ecodes.EV_KEY, ecodes.BTN_TL, 2))  # auto-repeat: still held
    assert s.command() != (0.0, 0.0)
    for e in deadman(False):
        s.handle(e)
    assert s.command() == (0.0, 0.0)


def test_inversion_axis_choice_speed_limit_and_dropped_events():
    s = GamepadState(
        pad(axis_x="ABS_X", axis_y="ABS_Y", invert_x=False, invert_y=False, max_speed=2.0),
        RANGES,
        speed_limit=0.5,
    )
    for e in deadman(True) + stick(x=HI, y=LO):
        s.handle(e)
    assert s.command() == pytest.approx((0.5, -0.5))  # clipped to safety.max_speed
    s.handle(ev(ecodes.EV_SYN, ecodes.SYN_DROPPED, 0))
    assert s.command() == (0.0, 0.0)  # state unknown until read back
    s.resync({ecodes.ABS_X: 127.5, ecodes.ABS_Y: 127.5}, [ecodes.BTN_TL])
    assert s.command() == (0.0, 0.0)  # centred
    s.resync({ecodes.ABS_X: HI}, [])
    assert s.command() == (0.0, 0.0)  # deadman no longer down
    with pytest.raises(GamepadError, match=r"human\.input\.gamepad\.deadman_button: 'BTN_NOPE'"):
        GamepadState(pad(deadman_button="BTN_NOPE"), RANGES)


def test_scenario_gamepad_section():
    d = base_dict(2)
    d["human"] = {"robot": 2, "input": {"gamepad": {"device": "Logitech Gamepad F710"}}}
    g = parse_scenario(d).human.gamepad
    assert g == Gamepad(device="Logitech Gamepad F710")
    bad = [
        ({}, "human.input.gamepad.device: is required"),
        ({"device": "/dev/x", "axis_x": "ABS_X"}, "human.input.gamepad.axis_y: must differ"),
        ({"device": "/dev/x", "axis_x": "KEY_A"}, "axis_x: must be an evdev code name"),
        ({"device": "/dev/x", "deadman_button": True}, "deadman_button: must be an evdev"),
        ({"device": "/dev/x", "invert_x": "yes"}, "invert_x: must be true or false"),
        ({"device": "/dev/x", "max_speed": 0}, "max_speed: must be > 0"),
        ({"device": "/dev/x", "dead_zone": 1.0}, "dead_zone: must be below 1"),
        ({"device": "/dev/x", "deadzone": 0.1}, "did you mean 'dead_zone'"),
    ]
    for g, msg in bad:
        d["human"]["input"] = {"gamepad": g}
        with pytest.raises(ScenarioError, match=msg.replace(".", r"\.")):
            parse_scenario(d)


# ------------------------------------------------------------------ reader and device loss


class FakePad:
    """A stand-in for evdev.InputDevice: a pipe makes it selectable, events are evdev's own
    InputEvent objects; ``unplug()`` makes reads fail as the kernel does (ENODEV)."""

    def __init__(self):
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        self.queue: list = []
        self.axes = {ecodes.ABS_X: 127, ecodes.ABS_Y: 127}
        self.keys: list[int] = []
        self.gone = False
        self.closed = False

    def push(self, events) -> None:
        for e in events:
            self.queue.append(e)
            if e.type == ecodes.EV_ABS:
                self.axes[e.code] = e.value
            if e.type == ecodes.EV_KEY:
                (self.keys.append if e.value else self.keys.remove)(e.code)
        os.write(self.w, b"x")

    def unplug(self) -> None:
        self.gone = True
        os.write(self.w, b"x")

    def fileno(self):
        return self.r

    def read(self):
        if self.gone:
            raise OSError(errno.ENODEV, "No such device")
        try:
            os.read(self.r, 4096)
        except BlockingIOError:
            pass
        if not self.queue:
            raise BlockingIOError
        out, self.queue = self.queue, []
        return out

    def absinfo(self, code):
        if self.gone:
            raise OSError(errno.ENODEV, "No such device")
        return AbsInfo(self.axes.get(code, 0), LO, HI, 0, 0, 0)

    def active_keys(self):
        return list(self.keys)

    def close(self):
        self.closed = True
        for fd in (self.r, self.w):
            try:
                os.close(fd)
            except OSError:
                pass


def test_reader_zeroes_at_once_when_the_device_disappears_and_reopens_it():
    devices: list = []
    current: list = [None]

    def opener(name):
        return current[0]

    logs: list[str] = []
    rd = GamepadReader(pad(lost_s=0.05), opener=opener, log=logs.append)
    rd.poll(0.01)
    assert rd.dev is None and rd.command() == (0.0, 0.0)  # no device yet: zero
    current[0] = FakePad()
    devices.append(current[0])
    rd.poll(0.0)  # within lost_s of the last attempt: not retried yet
    time.sleep(0.06)
    rd.poll(0.01)
    assert rd.dev is devices[0] and rd.opens == 1
    devices[0].push(deadman(True) + stick(y=LO))
    rd.poll(0.5)
    assert rd.command() == pytest.approx((0.4, 0.0))
    devices[0].unplug()
    current[0] = None
    rd.poll(0.5)  # the one read that fails
    assert rd.command() == (0.0, 0.0) and rd.losses == 1 and devices[0].closed
    assert any("lost (ENODEV)" in s for s in logs)
    # plugged back in with the stick still up and the deadman released: still zero
    current[0] = FakePad()
    current[0].push(stick(y=LO))
    time.sleep(0.06)
    rd.poll(0.01)
    assert rd.opens == 2 and rd.command() == (0.0, 0.0)
    current[0].push(deadman(True))
    rd.poll(0.5)
    assert rd.command() == pytest.approx((0.4, 0.0))
    rd.close()


def test_reader_names_a_missing_axis():
    class NoAxis(FakePad):
        def absinfo(self, code):
            return None

    rd = GamepadReader(pad(), opener=lambda name: NoAxis())
    with pytest.raises(GamepadError, match=r"human\.input\.gamepad\.axis_x: the device has no"):
        rd.poll(0.0)


@pytest.mark.skipif(
    not os.access("/dev/uinput", os.W_OK),
    reason="no writable /dev/uinput here: a virtual input device cannot be created",
)
def test_uinput_virtual_gamepad_end_to_end():
    caps = {
        ecodes.EV_KEY: [ecodes.BTN_TL, ecodes.BTN_SOUTH],
        ecodes.EV_ABS: [
            (ecodes.ABS_X, AbsInfo(0, -32768, 32767, 16, 128, 0)),
            (ecodes.ABS_Y, AbsInfo(0, -32768, 32767, 16, 128, 0)),
        ],
    }
    ui = evdev.UInput(caps, name="cbfmix-test-pad")
    try:
        rd = GamepadReader(Gamepad(device=ui.device.path, max_speed=0.4))
        end = time.monotonic() + 5
        while rd.dev is None and time.monotonic() < end:
            rd.poll(0.05)
        assert rd.dev is not None
        ui.write(ecodes.EV_ABS, ecodes.ABS_Y, -32768)
        ui.write(ecodes.EV_KEY, ecodes.BTN_TL, 1)
        ui.syn()
        while rd.command()[0] < 0.39 and time.monotonic() < end:
            rd.poll(0.05)
        assert rd.command() == pytest.approx((0.4, 0.0), abs=1e-3)
    finally:
        ui.close()
    end = time.monotonic() + 5
    while rd.losses == 0 and time.monotonic() < end:
        rd.poll(0.05)
    assert rd.command() == (0.0, 0.0) and rd.losses == 1
    rd.close()
