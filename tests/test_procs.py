"""The process helpers shared by the launcher and the viewer (:mod:`cbfmix.procs`) and the
one signal-handler helper (:func:`cbfmix.signals.on_signals`)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

from cbfmix.procs import free_port, signal_group, stop_groups
from cbfmix.signals import on_signals, pid_alive

IGNORES_TERM = (
    "import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
    " print('ready', flush=True); time.sleep(60)"
)


def _start(code: str) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    assert p.stdout.readline().strip() == b"ready"
    return p


def test_a_free_port_can_be_bound_on_loopback():
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", port))


def test_stop_groups_terms_then_kills_the_ones_that_stay_and_reaps_all():
    polite = _start("import time; print('ready', flush=True); time.sleep(60)")
    stubborn = _start(IGNORES_TERM)
    try:
        late = stop_groups([polite, stubborn], grace=0.5)
        assert late == [stubborn]
        assert polite.returncode == -signal.SIGTERM and stubborn.returncode == -signal.SIGKILL
        assert stop_groups([polite, stubborn], grace=0.5) == [], "stopped ones: nothing to do"
        signal_group(polite, signal.SIGKILL)  # an exited process: no error
    finally:
        for p in (polite, stubborn):
            p.kill()
            p.wait()
            p.stdout.close()


def test_the_sweep_kills_what_is_left_in_the_group_after_its_leader():
    code = (
        "import subprocess, sys;"
        f" c = subprocess.Popen([sys.executable, '-c', {IGNORES_TERM!r}], stdout=subprocess.PIPE);"
        " c.stdout.readline(); print(c.pid, flush=True); print('ready', flush=True)"
    )  # the leader exits at once; its child (same group) ignores SIGTERM
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, start_new_session=True
    )
    child = int(p.stdout.readline())
    assert p.stdout.readline().strip() == b"ready"
    p.stdout.close()
    try:
        stop_groups([p], grace=0.5, sweep=True)
        end = time.monotonic() + 5.0
        while pid_alive(child):  # (a zombie counts as gone: init reaps it, or not)
            assert time.monotonic() < end, f"the group's process {child} survived the sweep"
            time.sleep(0.05)
    finally:
        try:
            os.kill(child, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_on_signals_calls_the_handler_and_restores_the_old_one():
    calls = []
    before = signal.getsignal(signal.SIGTERM)
    with on_signals(lambda: calls.append(1)) as installed:
        assert installed
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs between bytecodes of the main thread
    assert calls == [1]
    assert signal.getsignal(signal.SIGTERM) is before


def test_on_signals_off_the_main_thread_installs_nothing():
    seen = []

    def body():
        with on_signals(lambda: None) as installed:
            seen.append((installed, signal.getsignal(signal.SIGINT)))

    before = signal.getsignal(signal.SIGINT)
    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen == [(False, before)]
