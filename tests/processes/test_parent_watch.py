"""``--parent-pid`` and the parent watch (:mod:`cbfmix.signals`): a process stops cleanly once
the process that started it is gone, however that one died; without the flag nothing changes.

Every subprocess here is killed and reaped in teardown (the ``procs`` fixture), including the
orphans of a killed intermediate (they are listed in a pid file before the kill). Waits poll
with a deadline; deadlines are a few seconds because CI is a loaded 2-core machine.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from cbfmix import signals
from cbfmix.signals import pid_alive, watch_parent

from .conftest import wait_until

GONE_WITHIN = 5.0  # [s] the watch polls every 0.2 s; the rest is slack for a loaded machine
ROOT = Path(__file__).resolve().parents[2]
SLEEPER = [sys.executable, "-c", "import time; time.sleep(120)"]


class Procs:
    """Subprocesses (and loose pids) of one test, all SIGKILLed and reaped in teardown."""

    def __init__(self):
        self.popens: list[subprocess.Popen] = []
        self.pids: list[int] = []

    def start(self, argv, **kw) -> subprocess.Popen:
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, start_new_session=True, **kw)
        self.popens.append(p)
        return p

    def cleanup(self) -> None:
        for pid in self.pids:  # grandchildren (orphans of a killed intermediate)
            if pid_alive(pid):
                try:
                    os.killpg(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        for p in self.popens:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    p.kill()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass


@pytest.fixture
def procs():
    pr = Procs()
    try:
        yield pr
    finally:
        pr.cleanup()


def test_watch_fires_the_callback_once_the_watched_process_is_killed(procs):
    sleeper = procs.start(SLEEPER)
    calls: list[int] = []
    fired = threading.Event()
    watch = watch_parent(sleeper.pid, lambda: (calls.append(1), fired.set()))
    try:
        assert watch is not None and not watch._direct  # not our parent: pid_alive is used
        assert not fired.wait(0.6), "fired while the process was alive"
        os.kill(sleeper.pid, signal.SIGKILL)  # not reaped yet: a zombie counts as gone
        assert fired.wait(GONE_WITHIN), "no callback within the deadline"
        assert watch.fired.is_set() and len(calls) == 1
        sleeper.wait(10)
        assert wait_until(lambda: not watch._thread.is_alive(), 5.0)  # done: fires only once
        assert len(calls) == 1
    finally:
        watch.cancel()


def test_a_cancelled_watch_never_fires_and_no_pid_means_no_watch(procs):
    sleeper = procs.start(SLEEPER)
    fired = threading.Event()
    watch = watch_parent(sleeper.pid, fired.set, interval=0.05)
    watch.cancel()
    assert wait_until(lambda: not watch._thread.is_alive(), 5.0)
    sleeper.kill()
    sleeper.wait(10)
    assert not fired.is_set()
    assert watch_parent(None, fired.set) is None  # standalone processes: nothing started
    with pytest.raises(ValueError):
        signals.ParentWatch(0, fired.set)


def test_a_pid_that_is_already_gone_fires_at_once(procs):
    p = procs.start(SLEEPER)
    p.kill()
    p.wait(10)
    fired = threading.Event()
    watch_parent(p.pid, fired.set)
    assert fired.wait(GONE_WITHIN)


def test_a_stop_that_hangs_ends_in_a_hard_exit_after_the_grace_period(procs, tmp_path):
    sleeper = procs.start(SLEEPER)
    code = (
        "import sys, time; from cbfmix.signals import watch_parent; "
        "watch_parent(int(sys.argv[1]), lambda: None, exit_after=0.5, name='t'); "
        "print('watching', flush=True); time.sleep(120)"
    )
    err = tmp_path / "err"
    with open(err, "wb") as e:
        child = procs.start(
            [sys.executable, "-c", code, str(sleeper.pid)],
            stdout=subprocess.PIPE,
            stderr=e,
            cwd=ROOT,
        )
    assert child.stdout.readline().strip() == b"watching"
    os.kill(sleeper.pid, signal.SIGKILL)
    assert child.wait(GONE_WITHIN + 10) == signals.EXIT_PARENT_GONE
    text = err.read_text()
    assert f"parent process {sleeper.pid} is gone: stopping" in text
    assert "still running 0.5 s after the parent's exit: exiting" in text


@pytest.mark.parametrize("command", ["agent", "sim", "mocap", "operator", "router"])
def test_every_process_command_takes_parent_pid_and_defaults_to_none(command):
    from cbfmix.cli import build_parser

    scn = [str(ROOT / "config" / "scenarios" / "k5_huil.yaml")]
    pos = {"agent": [*scn, "--id", "1"], "router": []}.get(command, scn)
    ap = build_parser(command)
    assert ap.parse_args([command, *pos]).parent_pid is None
    assert ap.parse_args([command, *pos, "--parent-pid", "4321"]).parent_pid == 4321
    for bad in ("0", "-3", "x"):
        with pytest.raises(SystemExit):
            ap.parse_args([command, *pos, "--parent-pid", bad])


def test_router_stops_cleanly_once_its_parent_is_killed(procs, tmp_path):
    """The real direct-parent case: a router started by a process that is then SIGKILLed."""
    from cbfmix import transport

    port = transport.free_port()
    log, pid_file = tmp_path / "router.log", tmp_path / "router.pid"
    # the intermediate starts the router with --parent-pid (its own pid), writes the router's
    # pid, then waits; the router is its child, so the watch uses getppid()
    code = (
        "import os, subprocess, sys, time\n"
        "with open(sys.argv[2], 'wb') as log:\n"
        "    p = subprocess.Popen([sys.executable, '-m', 'cbfmix', 'router', '--listen',\n"
        "        sys.argv[1], '--parent-pid', str(os.getpid())], stdout=log, stderr=log,\n"
        "        stdin=subprocess.DEVNULL, start_new_session=True)\n"
        "open(sys.argv[3], 'w').write(str(p.pid))\n"
        "time.sleep(120)\n"
    )
    mid = procs.start(
        [sys.executable, "-c", code, f"tcp/127.0.0.1:{port}", str(log), str(pid_file)], cwd=ROOT
    )
    assert wait_until(lambda: pid_file.exists() and pid_file.read_text().strip(), 30.0)
    router = int(pid_file.read_text())
    procs.pids.append(router)
    assert wait_until(lambda: "listening on" in log.read_text(errors="replace"), 60.0), (
        log.read_text(errors="replace")
    )
    os.kill(mid.pid, signal.SIGKILL)
    mid.wait(10)
    assert wait_until(lambda: not pid_alive(router), GONE_WITHIN, 0.05), log.read_text()
    text = log.read_text(errors="replace")
    assert f"parent process {mid.pid} is gone: stopping" in text, text
    assert "cbfmix router: stopped" in text, text  # the normal exit path: session closed
    assert "after the parent's exit: exiting" not in text, text  # ... not the hard exit
