"""In-process Zenoh fixtures for process tests: loopback only, multicast off, a fresh port per
test, every session closed in teardown (and any leaked one at the end of the session).

- ``zenoh_hub``: a peer session listening on ``tcp/127.0.0.1:<free port>``; ``.session``,
  ``.endpoint``, ``.port``, and ``.open()`` for more sessions connected to it (closed in teardown).
- ``connect_cfg(endpoint)``: a config that listens on an ephemeral loopback port and connects
  to ``endpoint`` (gossip then meshes every peer of the test).
- ``wait_until(pred, timeout)``: poll a condition (for state the test cannot wait on as an event).
- ``liveliness_watch``: a helper on the hub that records liveliness tokens under a key expression.
- ``process_hub``: the hub session with a catch-all collector and the processes a test starts
  (``tests.processes.test_sim_mocap_operator.Hub``), every one killed in teardown.

Waits are on events, matching status and liveliness, never bare sleeps; timeouts are generous
because CI runs on a loaded 2-core machine.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import pytest

zenoh = pytest.importorskip("zenoh")

from cbfmix import transport  # noqa: E402

WAIT = 10.0  # [s] generous default for anything that should take milliseconds


def connect_cfg(endpoint: str, **kw) -> zenoh.Config:
    """Peer config: listens on an ephemeral 127.0.0.1 port, connects to ``endpoint``."""
    return transport.make_config(listen=["tcp/127.0.0.1:0"], connect=[endpoint], **kw)


def wait_until(pred, timeout: float = WAIT, interval: float = 0.005) -> bool:
    """True as soon as ``pred()`` holds, False after ``timeout`` [s]."""
    end = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(interval)


def wait_matching(pub, timeout: float = WAIT) -> bool:
    """Wait until a publisher has a matching subscriber (a put right after a remote subscriber
    appears can be lost)."""
    ev = threading.Event()
    listener = pub.declare_matching_listener(lambda st: ev.set() if st.matching else None)
    try:
        return ev.is_set() or pub.matching_status.matching or ev.wait(timeout)
    finally:
        try:
            listener.undeclare()
        except Exception:  # noqa: BLE001
            pass


@dataclass
class Hub:
    session: zenoh.Session
    endpoint: str
    port: int
    _extra: list = field(default_factory=list)

    def open(self) -> zenoh.Session:
        """Another session connected to the hub; closed in the fixture's teardown."""
        s = transport.track(zenoh.open(connect_cfg(self.endpoint)))
        self._extra.append(s)
        return s


class LivelinessWatch:
    """Records alive tokens under ``keyexpr`` (history replayed); wait for one to come or go."""

    def __init__(self, session, keyexpr: str):
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.events: list[tuple[str, bool]] = []
        self._sub = session.liveliness().declare_subscriber(keyexpr, self._on, history=True)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        up = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            (self.alive.add if up else self.alive.discard)(key)
            self.events.append((key, up))
            self._cond.notify_all()

    def wait(self, key: str, alive: bool = True, timeout: float = WAIT) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: (key in self.alive) == alive, timeout)


@pytest.fixture
def zenoh_hub():
    port = transport.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    s = transport.track(zenoh.open(transport.make_config(listen=[endpoint])))
    hub = Hub(s, endpoint, port)
    try:
        yield hub
    finally:
        for x in reversed(hub._extra):
            transport.close(x)
        transport.close(s)


@pytest.fixture
def liveliness_watch(zenoh_hub):
    def make(keyexpr: str) -> LivelinessWatch:
        return LivelinessWatch(zenoh_hub.session, keyexpr)

    return make


def pytest_sessionfinish(session, exitstatus):
    transport.close_all()


@pytest.fixture
def process_hub(zenoh_hub, liveliness_watch, tmp_path):
    """The hub session with a catch-all collector, and the processes it starts (killed after)."""
    from cbfmix.protocol import Keys
    from tests.processes.test_sim_mocap_operator import Hub

    h = Hub(zenoh_hub.session, zenoh_hub.endpoint, tmp_path)
    h.alive = liveliness_watch(Keys().alive("*", "*"))
    try:
        yield h
    finally:
        for p in h.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
