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
import random
import signal
import socket
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

KILL_WAIT = 2.0  # [s] after SIGKILL, how long to wait for a child to be reaped


PORT_FLOOR = 20000  # free ports come from [PORT_FLOOR, the kernel's ephemeral range)
EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_handed_out: set[int] = set()  # never the same port twice from one process


def _ephemeral_low() -> int:
    """The first port of the kernel's ephemeral range (Linux), else 0."""
    try:
        return int(EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now, and likely to stay free until it is used.

    Below the kernel's ephemeral range where one is known: a port the kernel hands out (bind to
    port 0) can be taken, before its listener binds it, as the local port of any outgoing
    connection on the machine, and a swarm's children make dozens of them while they start
    (measured: an agent's pre-chosen port "already in use" in 1 of about 120 k5 starts next to
    another swarm). Outgoing connections never take a port below that range; the port is
    picked at random (two launchers rarely pick the same) and never twice by one process.
    """
    low = _ephemeral_low()
    if low >= PORT_FLOOR + 1000:
        pick = random.SystemRandom()
        for _ in range(200):
            port = pick.randrange(PORT_FLOOR, low)
            if port not in _handed_out and _bindable(port):
                _handed_out.add(port)
                return port
    for _ in range(200):  # the kernel's choice (no ephemeral range known, or none free below)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise OSError("no free TCP port on 127.0.0.1")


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
