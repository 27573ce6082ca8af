"""Zenoh sessions from cbfmix.transport: loopback only, multicast off, closed on every path."""

import json
import threading

import pytest

zenoh = pytest.importorskip("zenoh")

from cbfmix.transport import close_all, free_port, make_config, open_session  # noqa: E402


def test_default_config_stays_on_loopback_without_multicast():
    c = make_config()
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_two_sessions_exchange_a_sample_over_loopback():
    port = free_port()
    got = threading.Event()
    payload = []
    with (
        open_session(make_config(listen=[f"tcp/127.0.0.1:{port}"])) as a,
        open_session(make_config(connect=[f"tcp/127.0.0.1:{port}"])) as b,
    ):
        sub = a.declare_subscriber(
            "cbfmix/test/x", lambda s: (payload.append(s.payload.to_bytes()), got.set())
        )
        pub = b.declare_publisher("cbfmix/test/x")
        # wait until the publisher sees the subscriber instead of sleeping
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        assert matched.wait(5.0)
        pub.put(b"hello")
        assert got.wait(5.0)
        listener.undeclare()
        sub.undeclare()
    assert payload == [b"hello"]


def test_sessions_are_closed_even_when_the_body_raises():
    with pytest.raises(RuntimeError):
        with open_session(make_config(listen=[])) as s:
            raise RuntimeError("boom")
    assert s.is_closed()
    assert close_all() == 0
