"""How ``cbfmix swarm`` wires its children's Zenoh sessions (no process is started here)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

pytest.importorskip("zenoh")

from cbfmix import swarm  # noqa: E402
from cbfmix.transport import APP_RUNTIME, RUNTIME_ENV  # noqa: E402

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
    assert env[RUNTIME_ENV] == APP_RUNTIME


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


# ------------------------------------------------------------------ agents sharing processes

from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cbfmix.swarm.plan import agent_blocks  # noqa: E402

TREE21 = ROOT / "config" / "scenarios" / "s13b_k21_tree.yaml"


@given(
    st.integers(1, 300),
    st.one_of(st.just("auto"), st.integers(1, 300)),
    st.integers(1, 16),
)
def test_agent_blocks_partition_the_robots_in_order(n, per, cores):
    blocks = agent_blocks(n, per, cores)
    ids = [i for a, b in blocks for i in range(a, b + 1)]
    assert ids == list(range(1, n + 1))
    assert all(a <= b for a, b in blocks)
    if per == "auto":
        if n <= 8:  # one process per robot, as on a lab's robots
            assert len(blocks) == n
        else:
            assert len(blocks) <= 2 * cores
    else:
        assert all(b - a + 1 <= per for a, b in blocks)


def test_hosted_agents_link_process_to_process_along_the_graph(tmp_path):
    p = argparse.ArgumentParser()
    swarm.add_arguments(p)
    args = p.parse_args([str(TREE21), "--log-dir", str(tmp_path), "--agents-per-process", "6"])
    la = swarm.Launcher(args)
    assert la.hosts == [(1, 6), (7, 12), (13, 18), (19, 21)]
    la._make_secrets()
    try:
        kids = {c.name: c for c in la._plan()}
        hosts = [kids[n] for n in ("agents-1-6", "agents-7-12", "agents-13-18", "agents-19-21")]
        assert [c.argv[c.argv.index("--id") + 1] for c in hosts] == ["1-6", "7-12", "13-18",
                                                                       "19-21"]  # fmt: skip
        assert [c.tokens for c in hosts][3] == ("agent/19", "agent/20", "agent/21")
        assert not any(n.startswith("agent-") for n in kids)
        # the processes' own identities: one per process, named by its robots
        for c in hosts:
            assert (la.secrets.directory / c.name / "key.pem").is_file()
        # one link per pair of processes whose robots share a graph edge, from the later one
        port = {h: la.agent_ports[a] for h, (a, _) in enumerate(la.hosts)}
        edges = {
            tuple(sorted((la.host_of[i], la.host_of[j])))
            for i in range(1, 22)
            for j in la._graph_neighbours(i)
            if la.host_of[i] != la.host_of[j]
        }
        for h, c in enumerate(hosts):
            links = {int(e.rsplit(":", 1)[1]) for e in _values(c.argv, "--connect")}
            want = {port[g] for g, k in edges if k == h}
            assert want <= links and not ({port[g] for g in port} - want - {port[h]}) & links
            assert _values(c.argv, "--listen") == [f"tls/127.0.0.1:{port[h]}"]
        mocap = {int(e.rsplit(":", 1)[1]) for e in _values(kids["mocap"].argv, "--connect")}
        assert set(port.values()) <= mocap
    finally:
        la._remove_secrets()


def test_a_host_identity_publishes_as_its_robots_only():
    from cbfmix import security
    from cbfmix.protocol import Keys

    k = Keys("cbfmix")
    roles = security.roles_for(5, hosts=[(1, 1), (2, 4), (5, 5)])
    assert roles[-3:] == ["agent-1", "agents-2-4", "agent-5"]
    g = security.grants(roles, k)["agents-2-4"]
    assert set(g.publish) == {k.cmd(i) for i in (2, 3, 4)} | {f"cbfmix/agent/{i}/**" for i in
                                                              (2, 3, 4)}  # fmt: skip
    assert set(g.tokens) == {k.alive("agent", i) for i in (2, 3, 4)}
    assert k.host_inbox() in g.subscribe and k.human(5) not in g.subscribe
    assert security.hosted_robots("agents-2-4") == (2, 3, 4)
    assert security.grants(roles, k)["agent-5"].publish == (k.cmd(5), "cbfmix/agent/5/**")
    with pytest.raises(security.SecurityError, match="agents-4-2"):
        security.create_identities("/nonexistent/never-made", ["agents-4-2"])


def test_the_agent_command_takes_one_robot_or_a_range():
    from cbfmix.cli import build_parser

    p = build_parser("agent")
    k5 = str(ROOT / "config" / "scenarios" / "k5_huil.yaml")
    assert p.parse_args(["agent", k5, "--id", "3"]).robots == (3,)
    assert p.parse_args(["agent", k5, "--id", "2-4"]).robots == (2, 3, 4)
    for bad in ("4-2", "0-3", "a-b", "2-", "3-3"):
        with pytest.raises(SystemExit):
            p.parse_args(["agent", k5, "--id", bad])


def test_the_swarm_takes_agents_per_process_as_a_count_or_auto():
    p = argparse.ArgumentParser()
    swarm.add_arguments(p)
    k5 = str(ROOT / "config" / "scenarios" / "k5_huil.yaml")
    assert p.parse_args([k5]).agents_per_process == "auto", "packed big teams by default"
    assert p.parse_args([k5, "--agents-per-process", "1"]).agents_per_process == 1
    assert p.parse_args([k5, "--agents-per-process", "auto"]).agents_per_process == "auto"
    assert p.parse_args([k5, "--agents-per-process", "3"]).agents_per_process == 3
    for bad in ("0", "-1", "many", "1.5"):
        with pytest.raises(SystemExit):
            p.parse_args([k5, "--agents-per-process", bad])
