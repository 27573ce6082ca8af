"""``cbfmix swarm``'s start-up progress: one line on a terminal that says who is up.

Bringing up the router, the simulator, the operator, N agents and the mocap bridge takes
seconds to a minute at N = 21..50 (every agent imports numpy, scipy and PIQP on a shared
machine). On a terminal the launcher keeps one line up to date while it waits for their
liveliness tokens::

    cbfmix swarm [ 12.3 s]: up 14/25: waiting for agent/3, agent/9, agent/12, ...

redrawn in place (``\\r``), cleared before any other line is printed and when start-up is
over. It is off when stderr is not a terminal (a script, CI, a log file: their output is the
same as without it) and with ``--quiet`` (:func:`progress_enabled`). :func:`startup_line` is
the pure formatting, :class:`StatusLine` the terminal side. (``cbfmix simulate``'s progress
bar is a bar over a known number of ticks; start-up has no such measure, so it is a line.)
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from typing import TextIO

ERASE = "\x1b[K"  # erase to the end of the line (ECMA-48, every terminal)


def progress_enabled(stream: TextIO, quiet: bool) -> bool:
    """Whether to show the progress line: ``stream`` is a terminal and not ``--quiet``."""
    if quiet:
        return False
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def startup_line(
    up: int, total: int, waiting: Sequence[str], elapsed: float, width: int = 80
) -> str:
    """``cbfmix swarm [ 12.3 s]: up 14/25: waiting for agent/3, agent/9, ...`` in at most
    ``width - 1`` characters (a longer line would wrap, and ``\r`` only returns to the start
    of its last row): the names that fit, in order, then ``...`` for the rest; at least one
    name, cut at the width if need be."""
    width = max(width - 1, 1)
    head = f"cbfmix swarm [{elapsed:5.1f} s]: up {up}/{total}"
    if not waiting:
        return head[:width]
    head += ": waiting for "
    room = width - len(head)
    names: list[str] = []
    for i, name in enumerate(waiting):
        rest = len(waiting) - i - 1
        tail = ", ..." if rest else ""
        text = ", ".join([*names, name]) + tail
        if names and len(text) > room:
            break
        names.append(name)
    more = len(waiting) > len(names)
    line = head + ", ".join(names) + (", ..." if more else "")
    return line[:width]


class StatusLine:
    """One line of ``stream`` rewritten in place; does nothing unless ``enabled``."""

    def __init__(self, stream: TextIO, enabled: bool):
        self.stream = stream
        self.enabled = enabled
        self.shown = ""  # the text on the line now ("" when clear)

    def width(self) -> int:
        return shutil.get_terminal_size((80, 24)).columns

    def show(self, text: str) -> None:
        if not self.enabled or text == self.shown:
            return
        self._write(f"\r{text}{ERASE}")
        self.shown = text

    def clear(self) -> None:
        """Erase the line (before another line is printed, and at the end)."""
        if self.shown:
            self._write(f"\r{ERASE}")
            self.shown = ""

    def _write(self, s: str) -> None:
        try:
            self.stream.write(s)
            self.stream.flush()
        except (OSError, ValueError):  # a closed terminal must not end the run
            self.enabled = False
