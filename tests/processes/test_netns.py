"""Robots on separate computers, for real: Linux network namespaces made by this test.

Topology (addresses exist only inside the namespaces the test creates, and are removed with
them): a router namespace holding a bridge (10.77.0.1/24) and ``cbfmix router``; one namespace
per agent (10.77.0.11..13), each linked to the bridge by its own veth pair; one namespace for
the simulator, the mocap bridge and ``cbfmix monitor`` (10.77.0.20). Every process is a Zenoh
client of the router, as on a lab network.

Mid-run the test cuts agent 3's link (its veth end at the bridge goes down). Then: the
neighbours stay safe (no violated row in the monitor's verdict, robust rules for the missing
neighbour), robot 3 stops within the pose timeout of its last command (the simulator's
watchdog stands in for the robot's), and the monitor's verdict says what happened (STALLED,
robot 3 uncommanded, its agent's token lost). Skips with the reason where namespaces cannot be
made (not root, no ``ip``, no permission in a container).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytestmark = pytest.mark.netns

SUBNET = "10.77.0"
ROUTER_IP = f"{SUBNET}.1"
PORT = 7447
AGENTS = (1, 2, 3)
WAIT = 40.0  # [s] generous: seven Python processes start on a loaded 2-core machine
RUN_S = 7.0  # [s] of sim time the monitor records
CUT_AFTER_S = 2.5  # [s] of wall time after the monitor started recording
POSE_TIMEOUT = 0.2  # [s] the agents' default (agent/node.py)
CMD_TIMEOUT = 0.25  # [s] the simulator's default watchdog
TCP_RETRIES2 = 2  # in the router's namespace only (the kernel default is 15)


def _ip(*args: str, ns: str | None = None) -> subprocess.CompletedProcess:
    cmd = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=20)


def _must(r: subprocess.CompletedProcess) -> None:
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(r.args)}: {r.stderr.strip()}")


class Net:
    def __init__(self, tag: str):
        self.tag = tag
        self.ns: dict[str, str] = {}
        self.cut_link: dict[str, str] = {}  # ns name -> its veth end at the bridge

    def create(self) -> None:
        r = self.tag + "r"
        self._netns(r)
        _must(_ip("link", "set", "lo", "up", ns=r))
        _must(_ip("link", "add", "br0", "type", "bridge", ns=r))
        _must(_ip("addr", "add", f"{ROUTER_IP}/24", "dev", "br0", ns=r))
        _must(_ip("link", "set", "br0", "up", ns=r))
        self.ns["router"] = r
        # the runbook's router-host setting (docs/lab.md, "Known problem"): a TCP write to a
        # peer that vanished fails after a few retransmissions instead of ~15 minutes
        setting = f"net.ipv4.tcp_retries2={TCP_RETRIES2}"
        _must(subprocess.run(["ip", "netns", "exec", r, "sysctl", "-q", "-w", setting],
                             capture_output=True, text=True, timeout=20))  # fmt: skip
        hosts = {f"a{i}": f"{SUBNET}.{10 + i}" for i in AGENTS} | {"s": f"{SUBNET}.20"}
        for name, addr in hosts.items():
            ns = self.tag + name
            self._netns(ns)
            inner, outer = f"{self.tag}{name}i", f"{self.tag}{name}o"
            _must(_ip("link", "add", inner, "type", "veth", "peer", "name", outer))
            _must(_ip("link", "set", inner, "netns", ns))
            _must(_ip("link", "set", outer, "netns", r))
            _must(_ip("link", "set", "lo", "up", ns=ns))
            _must(_ip("addr", "add", f"{addr}/24", "dev", inner, ns=ns))
            _must(_ip("link", "set", inner, "up", ns=ns))
            _must(_ip("link", "set", outer, "master", "br0", ns=r))
            _must(_ip("link", "set", outer, "up", ns=r))
            self.ns[name] = ns
            self.cut_link[name] = outer

    def _netns(self, ns: str) -> None:
        _must(_ip("netns", "add", ns))
        self.ns.setdefault(ns, ns)

    def cut(self, name: str) -> None:
        _must(_ip("link", "set", self.cut_link[name], "down", ns=self.ns["router"]))

    def destroy(self) -> None:
        for ns in set(self.ns.values()):
            _ip("netns", "del", ns)


@pytest.fixture
def net():
    if sys.platform != "linux":
        pytest.skip("network namespaces are Linux only")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    if shutil.which("ip") is None:
        pytest.skip("no 'ip' command (iproute2) on this machine")
    n = Net(f"cx{os.getpid() % 100000}")
    try:
        n.create()
    except RuntimeError as exc:
        n.destroy()
        pytest.skip(f"cannot create network namespaces here: {exc}")
    try:
        yield n
    finally:
        n.destroy()


class Procs:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, ns: str, *args: str) -> subprocess.Popen:
        out = open(self.tmp / f"{name}.out", "wb")
        err = open(self.tmp / f"{name}.err", "wb")
        p = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", "cbfmix", *args],
            stdin=subprocess.DEVNULL, stdout=out, stderr=err,
        )  # fmt: skip
        self.procs[name] = p
        return p

    def text(self, name: str, stream: str = "err") -> str:
        return (self.tmp / f"{name}.{stream}").read_text(errors="replace")

    def wait_for(self, name: str, needle: str, timeout: float = WAIT, stream: str = "err") -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if needle in self.text(name, stream):
                return
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{name}: no {needle!r}: {self.text(name, stream)[-2000:]}")

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _longest_run(mask: np.ndarray) -> int:
    """The longest run of True in a 1-D boolean array."""
    best = run = 0
    for x in mask:
        run = run + 1 if x else 0
        best = max(best, run)
    return best


def scenario(tmp: Path) -> Path:
    d = {
        "name": "netns3",
        "robots": {"start": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]},
        "formation": {"shape": [[0.0, 0.0], [1.0, 0.8], [2.0, 0.0]], "edges": [[1, 2], [2, 3]]},
        "safety": {
            "alpha": 1.0,
            "max_speed": 0.4,
            "collision": {"radius": 0.3, "pairs": "all"},
            "communication": {"radius": 2.5},
        },
        "control": {"rate_hz": 50, "method": "admm"},
        "sim": {"rate_hz": 100, "duration_s": RUN_S},
    }
    path = tmp / "netns3.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def test_router_agents_and_sim_in_separate_namespaces_survive_a_cut_link(net, tmp_path):
    from cbfmix.record import load_trace

    scn = str(scenario(tmp_path))
    hub = f"tcp/{ROUTER_IP}:{PORT}"
    # every process a client of the router, as on a lab network: Zenoh routers do not forward
    # between two peers (the launcher's client config, with the lab router's address)
    from cbfmix.swarm import CLIENT_JSON5, LEASE_MS

    client = tmp_path / "client.json5"
    client.write_text(CLIENT_JSON5.format(endpoint=hub, lease=LEASE_MS))
    common = ["--zenoh-config", str(client), "--insecure"]
    pr = Procs(tmp_path)
    rec = tmp_path / "rec"
    try:
        pr.start("router", net.ns["router"], "router", "--listen", hub, "--insecure")
        pr.wait_for("router", "listening on")
        pr.start("sim", net.ns["s"], "sim", scn, "--autostart", *common)
        for i in AGENTS:
            pr.start(f"agent{i}", net.ns[f"a{i}"], "agent", scn, "--id", str(i), *common)
        pr.start("monitor", net.ns["s"], "monitor", scn, "--record", str(rec),
                 "--wait", str(3 * WAIT), *common)  # fmt: skip
        pr.start("mocap", net.ns["s"], "mocap", scn, *common)
        # the runbook's liveness check, from an agent's computer
        live = subprocess.run(
            ["ip", "netns", "exec", net.ns["a1"], sys.executable, "-m", "cbfmix", "monitor", scn,
             "--live", "--wait", str(WAIT), *common],
            capture_output=True, text=True, timeout=WAIT + 30,
        )  # fmt: skip
        first = live.stdout.splitlines()[0] if live.stdout else ""
        names = set(first.removeprefix("live:").replace(",", " ").split())
        assert live.returncode == 0, live.stdout + live.stderr
        assert {"agent/1", "agent/2", "agent/3", "sim/0", "mocap/0", "router/0"} <= names
        pr.wait_for("monitor", "recording from tick")
        time.sleep(CUT_AFTER_S)  # let the team move before the cut
        net.cut("a3")
        mon = pr.procs["monitor"]
        mon.wait(WAIT + RUN_S)
    finally:
        pr.stop_all()
    out = pr.text("monitor", "out")
    # what must hold whatever the network did: nobody unsafe, the verdict is not SAFE
    assert mon.returncode == 4, out + pr.text("monitor")  # STALLED
    assert "violations: 0 ticks" in out, out  # the neighbours stayed safe
    tr = load_trace(rec)
    got = tr["cmd_received"][:, 2]
    assert got.any(), "robot 3 was never commanded"
    last = int(np.flatnonzero(got)[-1])  # robot 3's last command to reach the simulator
    assert last < len(got) - 25, "robot 3's commands did not stop"
    # robot 3 stands still within the pose timeout (and the sim's watchdog) of its last command
    settle = last + int(np.ceil((POSE_TIMEOUT + CMD_TIMEOUT) * 50)) + 1
    p3 = tr["p"][settle:, 2]
    assert len(p3) and np.abs(p3 - p3[0]).max() < 1e-9, np.abs(p3 - p3[0]).max()
    known = (
        "Known problem (docs/lab.md; eclipse-zenoh/zenoh#1876): after a client's link died"
        " silently the Zenoh router stopped forwarding to everyone"
    )
    if "the clock was silent" in pr.text("monitor"):
        rc = pr.procs["router"].returncode
        pytest.xfail(f"{known} for good (router exit {rc})")
    # the verdict names the cut robot and its lost agent
    assert "process lost: agent/3" in out, out
    over = out.split("robots [")[1].split("]")[0] if "robots [" in out else ""
    robots_over = [int(x) for x in over.split(",") if x.strip()]
    assert 3 in robots_over, out
    if robots_over != [3]:
        gap = out.split("longest gap ")[1].split(" s")[0]
        pytest.xfail(f"{known} for {gap} s: robots {robots_over} uncommanded for over 1 s")
    for name in ("router", "sim", "mocap", "agent1", "agent2"):
        assert pr.procs[name].returncode == 0, (name, pr.text(name)[-1000:])
    assert "agent/1" not in out.split("not live at the end:")[-1], out
    after = tr["cmd_received"][last:, :2]
    if after.mean() <= 0.8:  # robots 1 and 2 not controlled: was it the router, all at once?
        joint = _longest_run(~after.any(axis=1)) / 50.0  # [s] neither commanded (50 Hz)
        seen = f"robots 1, 2 commanded at {after.mean(0)} of {len(after)} ticks after the cut"
        if joint >= 0.5:
            pytest.xfail(f"{known} for {joint:.2f} s (from the trace: {seen})")
        raise AssertionError(f"{seen}; longest joint gap {joint:.2f} s\n{out}")
    moved = np.abs(tr["p"][last:, :2] - tr["p"][last, :2]).max()
    assert moved > 1e-3  # and moving
