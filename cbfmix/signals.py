"""Signal handling shared by the process commands: SIGTERM and SIGINT end the loop cleanly."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGTERM or SIGINT (handlers restored on exit); main thread only."""
    ev = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: ev.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield ev
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
