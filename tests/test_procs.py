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

import pytest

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


def _ephemeral(tmp_path, text: str | None):
    f = tmp_path / "ip_local_port_range"
    if text is not None:
        f.write_text(text)
    return f


@pytest.mark.parametrize(
    "ephemeral", ["32768\t60999\n", "1024 65535", None], ids=["linux", "no-room", "unknown"]
)
def test_free_ports_are_distinct_and_below_the_ephemeral_range(tmp_path, monkeypatch, ephemeral):
    """Ports an outgoing connection could take (the kernel's ephemeral range) are avoided where
    the range leaves room below it; one process never gets the same port twice."""
    from cbfmix import procs

    monkeypatch.setattr(procs, "EPHEMERAL_RANGE", _ephemeral(tmp_path, ephemeral))
    ports = [free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)
    if ephemeral == "32768\t60999\n":
        assert all(procs.PORT_FLOOR <= p < 32768 for p in ports)
    for port in ports[:20]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", port))


def test_a_port_in_use_is_never_handed_out(monkeypatch, tmp_path):
    """With every port of the range [PORT_FLOOR, PORT_FLOOR + 1001) taken by listeners here,
    the kernel's choice comes out: never a taken port."""
    from cbfmix import procs

    monkeypatch.setattr(procs, "PORT_FLOOR", 20000)
    monkeypatch.setattr(procs, "EPHEMERAL_RANGE", _ephemeral(tmp_path, "21001 60999"))
    held = []
    try:
        for port in range(20000, 21001):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.bind(("127.0.0.1", port))
                s.listen()
                held.append(s)
            except OSError:
                s.close()
        taken = {s.getsockname()[1] for s in held}
        got = [free_port() for _ in range(5)]
        assert not taken & set(got)
    finally:
        for s in held:
            s.close()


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
