"""How ``cbfmix swarm`` wires its children's Zenoh sessions (no process is started here)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

pytest.importorskip("zenoh")

from cbfmix import swarm  # noqa: E402
from cbfmix.transport import RUNTIME_ENV, SINGLE_WORKER  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def make_launcher(tmp_path, *extra: str) -> swarm.Launcher:
    p = argparse.ArgumentParser()
    swarm.add_arguments(p)
    args = p.parse_args(
        [str(ROOT / "config" / "scenarios" / "k5_huil.yaml"), "--log-dir", str(tmp_path), *extra]
    )
    return swarm.Launcher(args)


def _values(argv: list[str], flag: str) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv) if a == flag]


def test_insecure_default_links_agents_along_the_graph_and_to_sim_mocap_and_launcher(
    tmp_path, monkeypatch
):
    monkeypatch.delenv(RUNTIME_ENV, raising=False)
    la = make_launcher(tmp_path, "--insecure")
    assert la.zenoh_mode == "neighbours"
    kids = {c.name: c for c in la._plan()}
    ports = la.agent_ports
    assert len(set(ports.values())) == 5
    # k5_huil: robot 2 is the star's centre; one link per edge, from the larger id
    for i in range(1, 6):
        argv = kids[f"agent-{i}"].argv
        assert "--no-gossip" in argv and "--zenoh-config" not in argv
        assert _values(argv, "--listen") == [f"tcp/127.0.0.1:{ports[i]}"]
        launcher = f"tcp/127.0.0.1:{la.hub_ports['launcher']}"
        want = [la.endpoint, launcher] + ([f"tcp/127.0.0.1:{ports[2]}"] if i > 2 else [])
        if i == 2:
            want.append(f"tcp/127.0.0.1:{ports[1]}")
        want.append(f"tcp/127.0.0.1:{la.hub_ports['sim']}")
        assert _values(argv, "--connect") == want
    for name in ("sim", "mocap"):  # peers every agent links to, also on the router
        argv = kids[name].argv
        assert "--no-gossip" in argv and "--zenoh-config" not in argv
        assert _values(argv, "--listen") == [f"tcp/127.0.0.1:{la.hub_ports[name]}"]
    launcher = f"tcp/127.0.0.1:{la.hub_ports['launcher']}"
    assert _values(kids["sim"].argv, "--connect") == [la.endpoint, launcher]
    # the mocap bridge (started last) links to the simulator (its truth) and to every agent
    sim = f"tcp/127.0.0.1:{la.hub_ports['sim']}"
    mocap = _values(kids["mocap"].argv, "--connect")
    agents = [f"tcp/127.0.0.1:{ports[i]}" for i in range(1, 6)]
    assert mocap == [la.endpoint, launcher, sim, *agents]
    assert _values(kids["operator"].argv, "--connect") == [la.endpoint]
    (conf,) = _values(kids["operator"].argv, "--zenoh-config")
    text = Path(conf).read_text()
    assert 'mode: "client"' in text and "lowlatency: true" in text
    env = la._env()
    assert env[RUNTIME_ENV] == SINGLE_WORKER


def test_peer_mode_keeps_the_gossip_mesh_and_an_explicit_runtime_wins(tmp_path, monkeypatch):
    monkeypatch.setenv(RUNTIME_ENV, "(app: (worker_threads: 2))")
    la = make_launcher(tmp_path, "--zenoh-mode", "peer", "--insecure")
    kids = {c.name: c for c in la._plan()}
    argv = kids["agent-3"].argv
    assert "--no-gossip" not in argv and "--zenoh-config" not in argv
    assert _values(argv, "--connect") == [la.endpoint]
    assert la._env()[RUNTIME_ENV] == "(app: (worker_threads: 2))"


@pytest.mark.parametrize("mode", ["auto", "client", "peer"])
def test_the_default_is_secured_every_link_is_tls_and_every_process_holds_the_policy(
    tmp_path, mode
):
    la = make_launcher(tmp_path, "--zenoh-mode", mode)
    assert la.secured and la.endpoint.startswith("tls/")
    assert la.zenoh_mode == ("neighbours" if mode == "auto" else mode)
    la._make_secrets()
    try:
        secrets = la.secrets.directory
        kids = {c.name: c for c in la._plan()}
        for name, c in kids.items():
            assert _values(c.argv, "--security") == [str(secrets)], name
            assert "--insecure" not in c.argv
            ends = _values(c.argv, "--connect") + _values(c.argv, "--listen")
            assert ends and all(e.startswith("tls/127.0.0.1:") for e in ends), (name, ends)
            role = "router" if name == "router" else name
            assert (secrets / role / "acl.json").is_file() and (
                secrets / role / "key.pem"
            ).is_file()
        if la.zenoh_mode == "client":  # behind the router: no listener but the router's
            assert [n for n, c in kids.items() if "--listen" in c.argv] == ["router"]
        assert not any(secrets.is_relative_to(p) for p in (tmp_path, la.log_dir))
    finally:
        la._remove_secrets()
    assert not secrets.exists()


def test_a_labs_identities_are_used_as_they_are_and_kept(tmp_path):
    from cbfmix import security
    from cbfmix.protocol import Keys

    lab = tmp_path / "lab"
    roles = security.roles_for(5)
    security.create_identities(lab, roles, acl=security.acl_config(roles, Keys()))
    la = make_launcher(tmp_path, "--security", str(lab))
    la._make_secrets()
    assert la.secrets is None and la.launcher_identity.directory == lab / "launcher"
    for c in la._plan():
        assert _values(c.argv, "--security") == [str(lab)], c.name
    la._remove_secrets()
    assert sorted(p.name for p in lab.iterdir()) == sorted(roles)
