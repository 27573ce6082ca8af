"""Child processes on this machine: a free port on 127.0.0.1 and stopping process groups.

The launcher (:mod:`cbfmix.swarm`) and the Rerun web viewer (:class:`cbfmix.viz.RerunServer`)
start their children with ``start_new_session=True``, so each child leads a process group of
its own (it and anything it starts). :func:`stop_groups` stops such children the one way they
are stopped everywhere: SIGTERM to every group, SIGKILL to the groups still running after a
grace period, every child reaped. Standard library only (no Zenoh, no numpy): the viewer and
the launcher both import it cheaply.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from collections.abc import Sequence

KILL_WAIT = 2.0  # [s] after SIGKILL, how long to wait for a child to be reaped


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def signal_group(proc: subprocess.Popen | None, sig: int) -> None:
    """``sig`` to the process group ``proc`` leads (to ``proc`` alone if the group cannot be
    signalled); nothing if ``proc`` is None or has exited."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)  # its own group: it and anything it started
    except (ProcessLookupError, PermissionError):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            pass


def stop_groups(
    procs: Sequence[subprocess.Popen],
    grace: float,
    *,
    kill_wait: float = KILL_WAIT,
    sweep: bool = False,
) -> list[subprocess.Popen]:
    """SIGTERM every running process's group, SIGKILL after ``grace`` seconds, reap them all.

    Returns the processes that were still running after the grace period (they got SIGKILL).
    ``sweep``: SIGKILL every group once more at the end, for anything left in it after its
    leader exited.
    """
    for p in procs:
        signal_group(p, signal.SIGTERM)
    end = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    late = [p for p in procs if p.poll() is None]
    for p in late:
        signal_group(p, signal.SIGKILL)
    for p in late:
        try:
            p.wait(kill_wait)
        except subprocess.TimeoutExpired:
            pass
    if sweep:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    return late
