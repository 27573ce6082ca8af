"""Argument types for every ``cbfmix`` command line: a bad value is a one-line error, exit 2.

Each factory returns an ``argparse`` ``type=`` callable that raises
:class:`argparse.ArgumentTypeError` (argparse prints ``cbfmix simulate: error: argument
--drop: must be a probability in [0, 1], got 1.5`` and exits 2), so no absurd number reaches a
run: non-finite values, out-of-range counts, 5000-digit integers.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

MAX_SEED = 2**63 - 1
MAX_TEXT = 64  # longer text for a number is refused before conversion


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    open_lo: bool = False,
    open_hi: bool = False,
    unit: str = "",
) -> Callable[[str], float]:
    """A finite float in [lo, hi] (``open_*``: the bound itself excluded)."""

    def parse(text: str) -> float:
        if len(text) > MAX_TEXT:
            raise argparse.ArgumentTypeError(f"must be a number, got {len(text)} characters")
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(x):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        _bounds(x, lo, hi, open_lo, open_hi, unit, text)
        return x

    parse.__name__ = "number"
    return parse


def count(lo: int = 0, hi: int | None = None) -> Callable[[str], int]:
    """An integer in [lo, hi]."""

    def parse(text: str) -> int:
        if len(text) > MAX_TEXT:
            raise argparse.ArgumentTypeError(f"must be an integer, got {len(text)} characters")
        try:
            x = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        _bounds(x, lo, hi, False, False, "", text)
        return x

    parse.__name__ = "integer"
    return parse


def robot_range(hi: int) -> Callable[[str], tuple[int, ...]]:
    """``I`` or ``A-B`` (A < B): robot ids in [1, hi], as a tuple."""
    one = count(1, hi)

    def parse(text: str) -> tuple[int, ...]:
        if len(text) > MAX_TEXT:
            raise argparse.ArgumentTypeError(f"must be I or A-B, got {len(text)} characters")
        if "-" not in text:
            return (one(text),)
        a, _, b = text.partition("-")
        lo, hi_ = one(a), one(b)
        if lo >= hi_:
            raise argparse.ArgumentTypeError(f"A-B needs A < B, got {text}")
        return tuple(range(lo, hi_ + 1))

    parse.__name__ = "robot ids"
    return parse


def _bounds(x, lo, hi, open_lo, open_hi, unit, text) -> None:
    u = f" {unit}" if unit else ""
    if lo is not None and (x < lo or (open_lo and x == lo)):
        op = ">" if open_lo else ">="
        raise argparse.ArgumentTypeError(f"must be {op} {lo:g}{u}, got {text}")
    if hi is not None and (x > hi or (open_hi and x == hi)):
        op = "<" if open_hi else "<="
        raise argparse.ArgumentTypeError(f"must be {op} {hi:g}{u}, got {text}")


probability = number(0.0, 1.0)
probability.__name__ = "probability"
seed = count(0, MAX_SEED)
positive = number(0.0, open_lo=True)
nonnegative = number(0.0)


def seconds(hi: float = 24 * 3600.0, *, zero: bool = False) -> Callable[[str], float]:
    """A duration in seconds, > 0 (``zero``: >= 0), at most ``hi``."""
    return number(0.0, hi, open_lo=not zero, unit="s")


def rate(hi: float = 1000.0) -> Callable[[str], float]:
    """A rate in Hz, > 0, at most ``hi``."""
    return number(0.0, hi, open_lo=True, unit="Hz")
