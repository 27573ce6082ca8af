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


def test_lowlatency_is_the_default_except_for_a_gossiping_peer():
    def ll(c):
        return json.loads(c.get_json("transport/unicast/lowlatency")), json.loads(
            c.get_json("transport/unicast/qos/enabled")
        )

    assert ll(make_config(mode="client", connect=["tcp/127.0.0.1:7447"])) == (True, False)
    assert ll(make_config(mode="router")) == (True, False)
    assert ll(make_config(gossip=False)) == (True, False)
    assert ll(make_config()) == (False, True)  # peer + gossip: Zenoh's default transport
    assert ll(make_config(mode="client", lowlatency=False)) == (False, True)
    assert json.loads(make_config(gossip=False).get_json("scouting/gossip/enabled")) is False


def test_lowlatency_sessions_exchange_through_a_router_and_over_a_direct_link():
    port, direct = free_port(), free_port()
    got = []
    ev = threading.Event()
    hub = f"tcp/127.0.0.1:{port}"
    with (
        open_session(make_config(mode="router", listen=[hub])),
        open_session(make_config(mode="client", connect=[hub])) as a,
        open_session(make_config(gossip=False, listen=[f"tcp/127.0.0.1:{direct}"])) as b,
        open_session(
            make_config(gossip=False, connect=[hub, f"tcp/127.0.0.1:{direct}"], listen=[])
        ) as c,
    ):
        subs = [
            s.declare_subscriber(
                f"cbfmix/test/{n}", lambda smp: (got.append(str(smp.key_expr)), ev.set())
            )
            for n, s in (("a", a), ("b", b))
        ]
        pubs = [c.declare_publisher("cbfmix/test/a"), c.declare_publisher("cbfmix/test/b")]
        for pub in pubs:
            matched = threading.Event()
            lst = pub.declare_matching_listener(
                lambda st, m=matched: m.set() if st.matching else None
            )
            assert matched.is_set() or matched.wait(5.0)
            lst.undeclare()
            pub.put(b"x")
        end = threading.Event()
        while len(got) < 2 and not end.wait(0.01):
            if not ev.wait(5.0):
                break
            ev.clear()
        del subs
    assert sorted(got) == ["cbfmix/test/a", "cbfmix/test/b"]


def test_the_app_runtime_is_set_unless_the_environment_has_one():
    from cbfmix.transport import APP_RUNTIME, RUNTIME_ENV, use_app_runtime

    env = {}
    assert use_app_runtime(env) == APP_RUNTIME and env[RUNTIME_ENV] == APP_RUNTIME
    # two workers: with one, a declaration deadlocked now and then (cbfmix.transport)
    assert "(app: (worker_threads: 2)," in APP_RUNTIME
    env = {RUNTIME_ENV: "(app: (worker_threads: 3))"}
    assert use_app_runtime(env) == "(app: (worker_threads: 3))"


_HANG = """
import sys, time
from cbfmix import transport
with transport.declaring("cbfmix test", seconds=float(sys.argv[1]),
                         on_hang=lambda: print("cleaned up", flush=True)):
    time.sleep(float(sys.argv[2]))
print("declared", flush=True)
time.sleep(float(sys.argv[1]) * 2)  # past the bound: the cancelled watchdog stays quiet
"""


@pytest.mark.parametrize("hang", [True, False])
def test_declarations_that_hang_end_the_process_with_exit_75_and_one_line(hang):
    """A declaration stuck past its bound (a Zenoh deadlock at start-up) ends the process with
    EX_TEMPFAIL and says why; declarations in time cancel the watchdog."""
    import subprocess
    import sys

    from cbfmix.transport import EXIT_ZENOH_HUNG

    bound, work = ("0.3", "3") if hang else ("0.6", "0.05")
    p = subprocess.run([sys.executable, "-c", _HANG, bound, work], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    if hang:
        assert p.returncode == EXIT_ZENOH_HUNG == 75, p.stderr
        assert p.stdout == "cleaned up\n", "on_hang ran, and nothing after the stuck block"
        (line,) = p.stderr.splitlines()
        assert line.startswith("cbfmix test: Zenoh's declarations hung for 0.3 s"), line
        assert "exiting with code 75" in line
    else:
        assert p.returncode == 0 and p.stdout == "declared\n" and p.stderr == "", p
