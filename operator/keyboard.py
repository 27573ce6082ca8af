"""Terminal teleop, as the thesis's key_teleop: keys held for a moment give +-rates [m/s].

Pure parts (tested without a terminal): :class:`KeyDecoder` turns terminal bytes into key
names, :class:`KeyTeleop` turns timed key presses into a world-frame command. A key counts as
held for ``hold_s`` after its last press (terminal auto-repeat re-presses it); the command is
the sum of the held keys' directions: up/W = +x at the forward rate, down/S = -x at the
backward rate, left/A = +y and right/D = -y at the lateral rate (opposite keys cancel, an arrow
and its letter count once). Space releases every key (stop); q and Ctrl-C quit. Without input
the command returns to zero ``hold_s`` after the last press.

:func:`raw_terminal` puts a terminal in raw key mode (no line buffering, no echo, Ctrl-C as a
byte) and restores it on every exit path.
"""

from __future__ import annotations

import os
import termios
import tty
from collections.abc import Iterator
from contextlib import contextmanager

# key -> (x direction, y direction)
DIRECTIONS = {
    "up": (1, 0),
    "w": (1, 0),
    "down": (-1, 0),
    "s": (-1, 0),
    "left": (0, 1),
    "a": (0, 1),
    "right": (0, -1),
    "d": (0, -1),
}
QUIT_KEYS = ("q", "ctrl-c")
STOP_KEY = "space"
HELP = (
    "keys: arrows or WASD drive (up/w +x, down/s -x, left/a +y, right/d -y; held for {hold:g} s"
    " after a press), space = stop, q or Ctrl-C = quit"
)

_ESC_SEQ = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}


class KeyDecoder:
    """Bytes from a terminal -> key names ("up", "w", "space", "q", "ctrl-c", ...).

    Understands ``ESC [ A``..``D`` and ``ESC O A``..``D`` (arrows in normal and application
    mode); a sequence split across reads is completed by the next :meth:`feed`. Other escape
    sequences (``ESC [ 1 ; 5 A`` and the like) are consumed and ignored.
    """

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[str]:
        buf = self._buf + data
        keys: list[str] = []
        i = 0
        while i < len(buf):
            c = buf[i : i + 1]
            if c == b"\x1b":
                if i + 1 >= len(buf):
                    break  # maybe the start of a sequence: wait for more
                nxt = buf[i + 1 : i + 2]
                if nxt not in (b"[", b"O"):
                    i += 1  # lone ESC: ignored
                    continue
                # CSI / SS3: parameters (digits, ';') then one final byte in 0x40..0x7e
                j = i + 2
                while j < len(buf) and buf[j : j + 1] in b"0123456789;":
                    j += 1
                if j >= len(buf):
                    break  # incomplete
                final = buf[j : j + 1]
                if j == i + 2 and final in _ESC_SEQ:
                    keys.append(_ESC_SEQ[final])
                i = j + 1
                continue
            if c == b" ":
                keys.append("space")
            elif c == b"\x03":
                keys.append("ctrl-c")
            elif c.isalpha():
                keys.append(c.decode().lower())
            i += 1
        self._buf = buf[i:]
        if len(self._buf) > 16:  # garbage that never completes
            self._buf = b""
        return keys

    def flush(self) -> list[str]:
        """Give up on a pending incomplete sequence (call after a quiet period)."""
        self._buf = b""
        return []


class KeyTeleop:
    """Timed key presses -> command (vx, vy) [m/s]. Times are seconds on any monotonic clock."""

    def __init__(
        self, forward: float = 0.5, backward: float = 0.5, lateral: float = 0.5, hold_s: float = 0.4
    ):
        if min(forward, backward, lateral, hold_s) <= 0:
            raise ValueError("keyboard rates and hold_s must be > 0")
        self.forward, self.backward, self.lateral, self.hold_s = forward, backward, lateral, hold_s
        self._pressed: dict[
            str, float
        ] = {}  # direction key (arrows folded to letters) -> last press
        self.quit = False

    _FOLD = {"up": "w", "down": "s", "left": "a", "right": "d"}

    def press(self, key: str, t: float) -> None:
        """Register a key press at time ``t``; unknown keys are ignored."""
        if key in QUIT_KEYS:
            self.quit = True
        elif key == STOP_KEY:
            self._pressed.clear()
        elif key in DIRECTIONS:
            self._pressed[self._FOLD.get(key, key)] = t

    def held(self, t: float) -> list[str]:
        return sorted(k for k, t0 in self._pressed.items() if 0.0 <= t - t0 < self.hold_s)

    def command(self, t: float) -> tuple[float, float]:
        """World-frame command at time ``t`` [m/s]."""
        dx = dy = 0
        for k in self.held(t):
            ex, ey = DIRECTIONS[k]
            dx, dy = dx + ex, dy + ey
        vx = dx * (self.forward if dx > 0 else self.backward)
        vy = dy * self.lateral
        return float(vx), float(vy)


@contextmanager
def raw_terminal(fd: int) -> Iterator[None]:
    """Raw key input on terminal ``fd``, always restored: no line buffering, no echo, and no
    signal keys (Ctrl-C, Ctrl-Z arrive as bytes: Ctrl-C quits even when ``fd`` is not the
    controlling terminal, and Ctrl-Z cannot suspend the process with the terminal still raw).
    Output processing stays on, so printed newlines still work."""
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd, termios.TCSANOW)
        mode = termios.tcgetattr(fd)
        mode[tty.LFLAG] &= ~termios.ISIG
        mode[tty.IFLAG] &= ~termios.IXON  # Ctrl-S would freeze the output
        termios.tcsetattr(fd, termios.TCSANOW, mode)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSAFLUSH, old)


def read_keys(fd: int, decoder: KeyDecoder, timeout: float) -> list[str] | None:
    """Keys typed within ``timeout`` seconds ([] if none); None at end of input."""
    import select

    r, _, _ = select.select([fd], [], [], max(timeout, 0.0))
    if not r:
        return decoder.flush() if decoder._buf else []
    data = os.read(fd, 256)
    if not data:
        return None
    return decoder.feed(data)


def is_terminal(fd: int) -> bool:
    try:
        return os.isatty(fd)
    except OSError:
        return False


__all__ = ["HELP", "KeyDecoder", "KeyTeleop", "is_terminal", "raw_terminal", "read_keys"]
