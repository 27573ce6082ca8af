"""Authenticated sessions and per-role access control (cbfmix.security).

A lab's identities are made by ``cbfmix identities`` and a ``cbfmix router --security`` runs as
a subprocess; the sessions of the test (an attacker's and the processes' own) are opened here.
Refusals are checked against a sentinel: a message the policy allows, sent after the refused
ones over the same link, so "nothing arrived" means the router dropped it, not that it was
still on its way.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from cbfmix import security  # noqa: E402
from cbfmix.protocol import Keys  # noqa: E402
from cbfmix.transport import close, free_port, make_config, track  # noqa: E402
from tests.processes.conftest import WAIT, wait_until  # noqa: E402
from tests.processes.test_router import _stop as stop_router  # noqa: E402

K = Keys("cbfmix")
N_ROBOTS = 3
STARTUP = 120.0  # [s] wall: processes starting on a loaded 2-core machine


class Seen:
    """Keys received by one session's subscribers (inline callbacks), with a condition."""

    def __init__(self):
        self.keys: list[str] = []
        self.cv = threading.Condition()

    def handler(self):
        def on(sample):
            with self.cv:
                self.keys.append(str(sample.key_expr))
                self.cv.notify_all()

        return zenoh.handlers.Callback(on, indirect=False)

    def count(self, key: str) -> int:
        with self.cv:
            return self.keys.count(key)

    def wait(self, key: str, n: int = 1, timeout: float = WAIT) -> None:
        with self.cv:
            ok = self.cv.wait_for(lambda: self.keys.count(key) >= n, timeout)
            assert ok, (key, sorted(set(self.keys)))


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("lab") / "ids"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "cbfmix",
            "identities",
            str(d),
            "--robots",
            str(N_ROBOTS),
            "--ros2-bridges",
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    return d


@pytest.fixture(scope="module")
def router(lab):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    p = subprocess.Popen(
        [sys.executable, "-m", "cbfmix", "router", "--security", str(lab), "--listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    lines = []
    try:
        while not any("listening on" in ln for ln in lines):
            ready, _, _ = select.select([p.stderr], [], [], 30.0)
            assert ready and p.poll() is None, f"router did not start: {lines}"
            lines.append(p.stderr.readline().decode())
        yield {"endpoint": endpoint, "lines": lines}
    finally:
        stop_router(p)


@pytest.fixture
def sessions(lab, router):
    """``open(role=None, lab=lab)``: a client of the router, as ``role`` (None: no identity)."""
    opened = []

    def open_(role: str | None, where: Path | None = None):
        conf = make_config(mode="client", connect=[router["endpoint"]])
        if role is None:  # a TLS client that trusts the CA but has no certificate of its own
            ca = (where or lab) / "router" / "ca.pem"
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
        else:
            security.apply(conf, security.load_identity(where or lab, role))
        s = track(zenoh.open(conf))
        opened.append(s)
        return s

    yield open_
    for s in opened:
        close(s)


# ------------------------------------------------------------------ identities


def test_identities_are_private_files_one_directory_per_role(lab):
    roles = security.roles_for(N_ROBOTS) + ["driver", "monitor"]
    roles += [f"bridge-{i}" for i in range(1, N_ROBOTS + 1)]
    assert sorted(p.name for p in lab.iterdir()) == sorted(roles)
    for role in roles:
        d = lab / role
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        for f in d.iterdir():
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        assert security.common_name(d / "cert.pem") == role
        assert security.load_policy(security.Identity(role, d))["default_permission"] == "deny"
    assert not list(lab.rglob("*ca*key*")), "the CA's private key must not be kept"
    acl = json.loads((lab / "router" / "acl.json").read_text())
    assert acl["default_permission"] == "deny"


def test_the_identities_command_refuses_a_used_directory_and_changes_nothing(lab):
    before = sorted((p, p.stat().st_mtime_ns) for p in lab.rglob("*"))
    p = subprocess.run(
        [sys.executable, "-m", "cbfmix", "identities", str(lab), "--robots", "2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2 and str(lab) in p.stderr and len(p.stderr.splitlines()) == 1
    assert sorted((p, p.stat().st_mtime_ns) for p in lab.rglob("*")) == before


def test_a_process_refuses_another_roles_identity_and_a_readable_key(lab, tmp_path):
    with pytest.raises(security.SecurityError, match="identity of 'agent-2'"):
        security.load_identity(lab / "agent-2", "agent-3")
    d = tmp_path / "copy"
    d.mkdir()
    for f in (lab / "sim").iterdir():
        (d / f.name).write_bytes(f.read_bytes())
    (d / "key.pem").chmod(0o644)
    with pytest.raises(security.SecurityError, match="readable by others"):
        security.load_identity(d, "sim")
    (d / "key.pem").chmod(0o600)
    (d / "cert.pem").write_text("not a certificate")
    with pytest.raises(security.SecurityError, match="cannot read the certificate"):
        security.load_identity(d, "sim")


def test_run_secrets_are_private_and_removed():
    roles = security.roles_for(2, operator=False)
    with security.RunSecrets(roles, acl=security.acl_config(roles, K)) as sec:
        d = sec.directory
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        assert security.load_identity(d, "agent-2").role == "agent-2"
        assert (d / "router" / "acl.json").is_file() and not (d / "operator").exists()
    assert not d.exists()


# ------------------------------------------------------------------ the router


def test_the_router_says_it_is_secured_and_listens_on_tls_only(router):
    text = "".join(router["lines"])
    assert "secured: mutual TLS as 'router'" in text and "INSECURE" not in text
    assert f"listening on {router['endpoint']}" in text
    assert "PRIVATE KEY" not in text


def test_sessions_without_the_labs_identity_are_refused(router, sessions, lab, tmp_path):
    port = router["endpoint"].rsplit(":", 1)[1]
    plain = make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
        track(zenoh.open(plain))
    with pytest.raises(zenoh.ZError):  # TLS without a client certificate
        sessions(None)
    other = tmp_path / "other"  # a certificate for "agent-2", but from another CA
    security.create_identities(other, ["agent-2"])
    with pytest.raises(zenoh.ZError):
        sessions("agent-2", where=other)


def test_robot_2s_identity_publishes_only_within_its_grant(sessions):
    sim, mocap, a3, launcher = Seen(), Seen(), Seen(), Seen()
    s_sim = sessions("sim")
    s_sim.declare_subscriber(K.cmd("*"), sim.handler())
    s_sim.declare_subscriber(K.control(), sim.handler())
    s_mocap = sessions("mocap")
    s_mocap.declare_subscriber(K.truth(), mocap.handler())
    s_a3 = sessions("agent-3")
    for key in (K.clock(), K.state("*"), K.inbox(3), K.control()):
        s_a3.declare_subscriber(key, a3.handler())
    s_launcher = sessions("launcher")
    s_launcher.declare_subscriber(f"{K.ns}/**", launcher.handler())
    attacker = sessions("agent-2")
    cmd2 = attacker.declare_publisher(K.cmd(2))
    assert wait_until(lambda: cmd2.matching_status.matching)
    state2 = attacker.declare_publisher(K.state(2))
    assert wait_until(lambda: state2.matching_status.matching)

    forbidden = (K.cmd(3), K.truth(), K.clock(), K.control(), K.pose(3), K.state(3),
                 K.solver(3, 1), K.human(2))  # fmt: skip
    for _ in range(5):
        for key in forbidden:
            attacker.put(key, b"\x80")
    cmd2.put(b"\x80")  # the sentinels, after the forbidden puts on the same link
    state2.put(b"\x80")
    sim.wait(K.cmd(2))
    a3.wait(K.state(2))
    launcher.wait(K.state(2))
    s_sim.put(K.truth(), b"\x80")  # the simulator's own truth reaches the mocap bridge
    mocap.wait(K.truth())
    launcher.wait(K.truth())

    assert sim.count(K.cmd(3)) == 0 and sim.count(K.control()) == 0
    assert mocap.count(K.truth()) == 1
    assert a3.count(K.clock()) == 0 and a3.count(K.control()) == 0
    assert a3.count(K.solver(3, 1)) == 0
    for key in forbidden:  # the launcher hears everything: only the simulator's truth
        assert launcher.count(key) == (1 if key == K.truth() else 0), key


def test_session_local_wakes_reach_their_own_loop_on_keys_outside_the_grant(sessions):
    """The pipelined agent's timer wakes its loop with a session-local put on the frame key,
    the mocap bridge's with one on the truth key: neither role may publish there, and access
    control, which checks what crosses a link, leaves a put that never leaves the session
    alone. Nothing of it reaches anyone else (the launcher hears everything granted)."""
    launcher = Seen()
    s_launcher = sessions("launcher")
    s_launcher.declare_subscriber(f"{K.ns}/**", launcher.handler())
    local = zenoh.Locality.SESSION_LOCAL
    for role, key in (("agent-2", K.frame()), ("mocap", K.truth())):
        s = sessions(role)
        ch = s.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
        s.declare_publisher(key, allowed_destination=local).put(b"", attachment=b"wake")
        got = None
        end = time.monotonic() + WAIT
        while got is None and time.monotonic() < end:
            got = ch.try_recv()
            time.sleep(0.01)
        assert got is not None, f"{role}'s wake on {key} did not reach its own subscriber"
        assert got.attachment is not None and got.attachment.to_bytes() == b"wake"
    time.sleep(0.3)
    assert launcher.count(K.frame()) == 0 and launcher.count(K.truth()) == 0


def test_robot_2s_identity_cannot_declare_another_process_liveliness(sessions):
    seen: list[tuple[str, bool]] = []
    cv = threading.Condition()

    def on(sample):
        with cv:
            seen.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
            cv.notify_all()

    watcher = sessions("launcher")
    watcher.liveliness().declare_subscriber(
        K.alive("*", "*"), zenoh.handlers.Callback(on, indirect=False), history=True
    )
    attacker = sessions("agent-2")
    fakes = [attacker.liveliness().declare_token(k)
             for k in (K.alive("agent", 3), K.alive("sim", 0), K.alive("mocap", 0),
                       K.alive("router", 1))]  # fmt: skip
    own = attacker.liveliness().declare_token(K.alive("agent", 2))
    with cv:
        assert cv.wait_for(lambda: (K.alive("agent", 2), True) in seen, WAIT), seen
    # a late watcher gets the tokens present now (history): the real ones, none of the fakes
    late: list[tuple[str, bool]] = []

    def on_late(sample):
        with cv:
            late.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
            cv.notify_all()

    sessions("launcher").liveliness().declare_subscriber(
        K.alive("*", "*"), zenoh.handlers.Callback(on_late, indirect=False), history=True
    )
    with cv:
        want = [(K.alive("agent", 2), True), (K.alive("router", 0), True)]
        assert cv.wait_for(lambda: all(w in late for w in want), WAIT), late
    for k in (K.alive("agent", 3), K.alive("sim", 0), K.alive("mocap", 0), K.alive("router", 1)):
        assert (k, True) not in seen and (k, True) not in late, k
    for t in [*fakes, own]:
        t.undeclare()


# ------------------------------------------------------------------ direct peer links


def test_a_direct_peer_link_is_checked_by_the_receiving_process(lab):
    """Peers link directly (the swarm's neighbours mode): the receiving end enforces the
    run's policy itself; an attacker's node enforcing nothing gains nothing by skipping the
    router."""
    port = free_port()
    ident = security.load_identity(lab, "sim")
    conf = make_config(mode="peer", listen=[f"tls/127.0.0.1:{port}"], gossip=False)
    security.apply(conf, ident, acl=security.load_policy(ident))
    opened = []
    try:
        sim = track(zenoh.open(conf))
        opened.append(sim)
        seen = Seen()
        sim.declare_subscriber(K.cmd("*"), seen.handler())
        sim.declare_subscriber(K.control(), seen.handler())
        for plain in (f"tcp/127.0.0.1:{port}", f"tls/127.0.0.1:{port}"):
            c = make_config(mode="client", connect=[plain])  # no identity at all
            if plain.startswith("tls/"):
                c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ident.ca)))
            with pytest.raises(zenoh.ZError):
                track(zenoh.open(c))
        # robot 2's identity, but a node that enforces no policy of its own
        c = make_config(mode="peer", listen=[], connect=[f"tls/127.0.0.1:{port}"], gossip=False)
        security.apply(c, security.load_identity(lab, "agent-2"))
        attacker = track(zenoh.open(c))
        opened.append(attacker)
        assert wait_until(lambda: bool(attacker.info.peers_zid()))
        cmd2 = attacker.declare_publisher(K.cmd(2))
        assert wait_until(lambda: cmd2.matching_status.matching)
        for _ in range(5):
            attacker.put(K.cmd(3), b"\x80")
            attacker.put(K.control(), b"\x80")
        cmd2.put(b"\x80")
        seen.wait(K.cmd(2))
        assert seen.count(K.cmd(3)) == 0 and seen.count(K.control()) == 0
    finally:
        for s in opened:
            close(s)


# ------------------------------------------------------------------ a secured swarm run

ROOT = Path(__file__).resolve().parents[2]
SWARM_TIMEOUT = 180.0  # [s] wall: start-up on a loaded 2-core machine is the slow part


def test_a_default_swarm_run_is_secured_safe_refuses_outsiders_and_leaves_no_secret(tmp_path):
    logs = tmp_path / "logs"
    err = tmp_path / "launcher.err"
    scn = str(ROOT / "config/scenarios/k5_huil.yaml")
    cmd = [sys.executable, "-m", "cbfmix", "swarm", scn, "--duration", "3",
           "--log-dir", str(logs), "--record", str(tmp_path / "rec")]  # fmt: skip
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path), "XDG_DATA_HOME": str(tmp_path)}
    with open(err, "wb") as e:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=e, env=env,
                             start_new_session=True)  # fmt: skip
    try:
        end = time.monotonic() + SWARM_TIMEOUT
        while "running" not in err.read_text() and p.poll() is None and time.monotonic() < end:
            time.sleep(0.1)
        text = err.read_text()
        assert "running" in text, text
        assert "secured: mutual TLS" in text and "INSECURE" not in text
        endpoint = re.search(r"processes on (tls/127\.0\.0\.1:\d+)", text).group(1)
        port = endpoint.rsplit(":", 1)[1]
        for outsider in (f"tcp/127.0.0.1:{port}", endpoint):  # mid-run, without an identity
            with pytest.raises(zenoh.ZError):
                track(zenoh.open(make_config(mode="client", connect=[outsider])))
        out, _ = p.communicate(timeout=SWARM_TIMEOUT)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    text = err.read_text()
    # SAFE from the first tick (the pipelined default: no start-up allowance)
    summary = json.loads((tmp_path / "rec" / "summary.json").read_text())
    assert summary["violations"] == 0 and summary["verdict"] == "SAFE", text
    assert p.returncode == 0, text
    child_logs = sorted(logs.glob("*.log"))
    assert len(child_logs) >= 8
    secrets = set()
    for f in child_logs:
        first = f.read_text().splitlines()[0]
        assert "secured: mutual TLS as" in first, (f.name, first)
        secrets |= set(re.findall(r"(/\S*cbfmix-secrets-[^/\s]+)/", first))
    assert len(secrets) == 1
    assert not Path(secrets.pop()).exists(), "the run's identities outlived the run"
    assert summary["zenoh"]["security"] == "mtls" and summary["zenoh"]["router"] == endpoint
    for f in [*logs.rglob("*"), *(tmp_path / "rec").rglob("*")]:
        if f.is_file():
            assert b"PRIVATE KEY" not in f.read_bytes(), f


# ------------------------------------------------------------------ a lab started by hand


def test_a_lab_started_by_hand_with_its_identities_runs_secured(lab, router, sessions, tmp_path):
    """``cbfmix identities`` + ``--security DIR/<role>`` on processes started one by one (as on
    a lab's machines): every agent's commands flow, every process says it is secured."""
    scn = str(ROOT / "config/scenarios/s9_k3_huil.yaml")  # 3 robots, a human: the lab's roles
    ep = router["endpoint"]
    watch = Seen()
    sessions("launcher").declare_subscriber(f"{K.ns}/**", watch.handler())
    argvs = {
        "sim": ["sim", scn, "--autostart"],
        "operator": ["operator", scn, "--input", "script"],
        **{f"agent-{i}": ["agent", scn, "--id", str(i)] for i in range(1, N_ROBOTS + 1)},
        "mocap": ["mocap", scn, "--source", "sim"],
    }
    procs = {}
    try:
        for role, argv in argvs.items():
            log = open(tmp_path / f"{role}.log", "wb")  # closed below
            cmd = [sys.executable, "-m", "cbfmix", *argv, "--security", str(lab / role),
                   "--connect", ep]  # fmt: skip
            procs[role] = (subprocess.Popen(cmd, stdout=log, stderr=log), log)
        for i in range(1, N_ROBOTS + 1):  # start-up: six processes import numpy, piqp, zenoh
            watch.wait(K.cmd(i), n=20, timeout=STARTUP)
        watch.wait(K.truth(), n=20)
        watch.wait(K.human(3))
    finally:
        for p, _ in procs.values():
            p.terminate()
        for p, log in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            log.close()
    for role in argvs:
        first = (tmp_path / f"{role}.log").read_text().splitlines()[0]
        assert (
            first == f"cbfmix {role}: secured: mutual TLS as {role!r} (CA {lab / role / 'ca.pem'})"
        )


def test_security_makes_a_process_a_client_unless_it_is_given_a_listener(lab):
    from cbfmix import transport
    from cbfmix.cli import build_parser

    scn = str(ROOT / "config/scenarios/s9_k3_huil.yaml")

    def conf(*extra):
        args = build_parser("sim").parse_args(["sim", scn, "--security", str(lab), *extra])
        c = transport.session_config(args)
        ends = {f: json.loads(c.get_json(f"{f}/endpoints")) for f in ("connect", "listen")}
        acl = json.loads(c.get_json("access_control"))
        return json.loads(c.get_json("mode")), ends, acl

    mode, ends, acl = conf()  # a lab process: a client of the router, nothing listening
    assert mode == "client" and ends == {"connect": ["tls/127.0.0.1:7447"], "listen": []}
    assert acl["enabled"] and acl["default_permission"] == "deny"
    mode, ends, _ = conf("--listen", "tls/127.0.0.1:0", "--connect", "tls/10.0.0.1:7447")
    assert mode == "peer" and ends == {
        "connect": ["tls/10.0.0.1:7447"],
        "listen": ["tls/127.0.0.1:0"],
    }
    for bad in (["--listen", "tcp/127.0.0.1:0"], ["--connect", "tcp/127.0.0.1:7447"]):
        with pytest.raises(security.SecurityError, match="tls/ endpoints only"):
            conf(*bad)


def test_the_driver_sends_each_robots_twist_to_that_robots_bridge_only(sessions):
    """The keys that move a ROS 2 robot (outside the namespace): only the driver publishes
    them, and robot i's bridge receives robot i's alone."""
    b2, b3 = Seen(), Seen()
    twist = security.CMD_VEL_TEMPLATE.replace("{id}", "{}")
    sessions("bridge-2").declare_subscriber(twist.format(2), b2.handler())
    s3 = sessions("bridge-3")
    s3.declare_subscriber(twist.format(3), b3.handler())
    s3.declare_subscriber(twist.format(2), b3.handler())  # another robot's: not granted
    sim = Seen()
    sessions("sim").declare_subscriber(K.cmd("*"), sim.handler())
    driver = sessions("driver")
    pub = driver.declare_publisher(twist.format(3))
    assert wait_until(lambda: pub.matching_status.matching)
    attacker = sessions("agent-2")
    for _ in range(5):
        attacker.put(twist.format(2), b"\x80")  # an agent cannot move a robot past its driver
        driver.put(twist.format(2), b"\x80")  # the driver can
        driver.put(K.cmd(2), b"\x80")  # the driver cannot command through the agents' keys
    pub.put(b"\x80")
    b3.wait(twist.format(3))
    b2.wait(twist.format(2), n=5)
    attacker.put(K.cmd(2), b"\x80")  # a sentinel on the sim's side
    sim.wait(K.cmd(2))
    assert b2.count(twist.format(2)) == 5 and b2.count(twist.format(3)) == 0
    assert b3.count(twist.format(2)) == 0 and sim.count(K.cmd(2)) == 1


@pytest.mark.parametrize("named", [True, False])
def test_a_client_checks_the_routers_name_against_its_certificate(tmp_path, named):
    """``--host``: a router reached at 127.0.0.2 must hold a certificate naming 127.0.0.2 (a
    process that took the address with another of the CA's certificates is not the router)."""
    roles = ["router", "sim"]
    d = security.create_identities(
        tmp_path / "ids", roles, acl=security.acl_config(roles, K),
        hosts=("127.0.0.2",) if named else (),
    )  # fmt: skip
    endpoint = f"tls/127.0.0.2:{free_port()}"
    r = make_config(mode="router", listen=[endpoint])
    ident = security.load_identity(d, "router")
    security.apply(r, ident, acl=security.load_policy(ident))
    opened = [track(zenoh.open(r))]
    try:
        c = make_config(mode="client", connect=[endpoint])
        security.apply(c, security.load_identity(d, "sim"))
        if named:
            opened.append(track(zenoh.open(c)))
            assert opened[-1].info.routers_zid()
        else:
            with pytest.raises(zenoh.ZError):
                track(zenoh.open(c))
    finally:
        for s in opened:
            close(s)


def test_a_sigkilled_launchers_identities_are_removed_by_its_router(tmp_path):
    """The launcher cannot clean up after SIGKILL; its router (which outlives the other
    children by design, and watches the launcher) removes the run's identities as it stops."""
    logs = tmp_path / "logs"
    err = tmp_path / "launcher.err"
    scn = str(ROOT / "config/scenarios/k5_huil.yaml")
    pids = tmp_path / "pids.json"
    cmd = [sys.executable, "-m", "cbfmix", "swarm", scn, "--duration", "60", "--log-dir", str(logs),
           "--pids-file", str(pids)]  # fmt: skip
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path), "XDG_DATA_HOME": str(tmp_path)}
    with open(err, "wb") as e:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=e, env=env,
                             start_new_session=True)  # fmt: skip
    try:
        assert wait_until(lambda: "secured" in err.read_text() or p.poll() is not None, STARTUP)
        assert wait_until(lambda: (logs / "router.log").is_file() and "listening on"
                          in (logs / "router.log").read_text(), STARTUP)  # fmt: skip
        first = (logs / "router.log").read_text().splitlines()[0]
        secrets = Path(re.search(r"CA (/\S*cbfmix-secrets-[^/\s]+)/", first).group(1))
        assert (secrets / security.RUN_MARKER).is_file()
        p.kill()  # the launcher alone; its children watch it
        p.wait()
        assert wait_until(lambda: not secrets.exists(), STARTUP), "the identities outlived the run"
        # (the router says so after the removal: read its log until the line is there)
        assert wait_until(
            lambda: "removed the run's identities" in (logs / "router.log").read_text(), STARTUP
        ), (logs / "router.log").read_text()
        children = json.loads(pids.read_text()) if pids.is_file() else {}
        kids = _pids(children)
        assert wait_until(lambda: not any(_ours(pid) for pid in kids), STARTUP), kids
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)  # whatever is left of the launcher's group
        except ProcessLookupError:
            pass
        children = json.loads(pids.read_text()) if pids.is_file() else {}
        for pid in _pids(children):
            if _ours(pid):
                os.killpg(pid, signal.SIGKILL)


def _pids(children: dict) -> list[int]:
    out = [v for k, v in children.items() if k != "agent"] + list(children.get("agent") or [])
    return [int(v) for v in out if v]


def _ours(pid: int) -> bool:
    """Process ``pid`` is alive (not a zombie) and one of cbfmix's."""
    from cbfmix.signals import pid_alive

    try:
        return pid_alive(pid) and b"cbfmix" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
