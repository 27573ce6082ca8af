"""``cbfmix router`` as a subprocess: its start-up line names the endpoints it really listens on."""

from __future__ import annotations

import select
import subprocess
import sys

import pytest

zenoh = pytest.importorskip("zenoh")

from cbfmix.transport import free_port, make_config, open_session  # noqa: E402
from tests.processes.conftest import WAIT  # noqa: E402


def _first_line(p: subprocess.Popen) -> str:
    ready, _, _ = select.select([p.stderr], [], [], 30.0)
    assert ready, "the router printed nothing"
    return p.stderr.readline().decode()


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    p.stderr.close()


def test_router_with_a_config_file_prints_the_file_endpoints_not_the_default(tmp_path):
    port = free_port()
    conf = tmp_path / "router.json5"
    conf.write_text(
        f'{{ mode: "router", listen: {{ endpoints: ["tcp/127.0.0.1:{port}", "tcp/127.0.0.1:0"] }},'
        " scouting: { multicast: { enabled: false } } }"
    )
    p = subprocess.Popen(
        [sys.executable, "-m", "cbfmix", "router", "--zenoh-config", str(conf)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        line = _first_line(p)
        assert line.startswith("cbfmix router: listening on "), line
        where, mode = line.split("listening on ", 1)[1].split("; ", 1)
        assert mode.startswith("INSECURE"), line  # no --security: it says so in the same line
        listed = where.strip().split(", ")
        assert f"tcp/127.0.0.1:{port}" in listed
        assert "tcp/127.0.0.1:7447" not in listed
        # the port-0 endpoint is printed with the port it got, and a client reaches it there
        (other,) = [e for e in listed if e != f"tcp/127.0.0.1:{port}"]
        assert not other.endswith(":0")
        with open_session(make_config(mode="client", connect=[other])) as s:
            assert s.info.routers_zid(), "no router behind the printed endpoint"
    finally:
        _stop(p)


def test_router_with_a_malformed_config_file_says_so_in_one_line(tmp_path):
    conf = tmp_path / "bad.json5"
    conf.write_text('{ mode: "router", listen: ')
    p = subprocess.run(
        [sys.executable, "-m", "cbfmix", "router", "--zenoh-config", str(conf)],
        capture_output=True,
        timeout=WAIT * 3,
    )
    assert p.returncode == 2
    err = p.stderr.decode().strip().splitlines()
    assert len(err) == 1 and str(conf) in err[0], err
