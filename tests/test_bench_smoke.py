"""Smoke tests of the benchmarks: bench_filter.py's smallest case runs and agrees with the oracles;
bench_transport_floor.py's smallest case runs.

A correctness check only; timings are never asserted (the test machine is shared and noisy).
"""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_filter.py"


def _load():
    name = "cbfmix_bench_filter"  # benchmarks/ is not a package; dataclasses need sys.modules
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, BENCH)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def test_smallest_case_runs_and_agrees_with_slsqp_and_the_exact_qp():
    bf = _load()
    specs = bf.cases(True, bf.load_filter_cls("cbfmix.core.centralized"))
    k5 = next(s for s in specs if s.name == "k5")
    results = bf.run_case(k5, repeats=1, max_states=8, slsqp_states=4, exact_states=8)
    assert [r.backend for r in results] == list(k5.backends)
    for r in results:
        assert r.states == 8 and r.rows_total == 28
        assert 0 < r.rows_sent_max <= r.rows_total
        assert r.nonzero_status == 0
        assert np.isfinite([r.p50_us, r.p99_us, r.mean_us]).all()
        assert r.exact_max_du is not None and r.exact_max_du < 1e-6
        assert r.slsqp_max_du is not None and r.slsqp_max_du < 1e-3  # SLSQP: default tolerances
    lines = bf.table(results)
    assert lines[0].startswith("| case |") and len(lines) == 2 + len(results)


def test_benchmark_scenarios_are_valid_and_sized_as_documented():
    bf = _load()
    tree = bf.tree21_scenario()
    assert tree.n == 21 and len(tree.edges) == 20
    grid = bf.grid_scenario(100)
    degree = np.bincount(grid.edges.ravel(), minlength=grid.n)
    assert grid.n == 100 and degree.max() <= 4
    allp = bf.allpairs_scenario(50)
    assert allp.safety.oa_pairs == "all" and allp.safety.max_speed is not None


@pytest.mark.parametrize(
    "variant", ["new-nbrs", "new-nbrs-tls", "pipe-quiet", "pipe-quiet-qos-tls"]
)
def test_transport_floor_benchmark_runs_its_smallest_case(variant):
    """bench_transport_floor.py: five processes really exchange their messages, also over
    mutual TLS with the access policy, and in the pipelined pattern, where the router publishes
    the frames (secured too, on Zenoh's default transport: the policy must grant the frames; no
    timings asserted: the machine is shared; under load the processes can start
    after the first deadlines and deliver nothing, so neither is the delivered count)."""
    spec = importlib.util.spec_from_file_location(
        "cbfmix_bench_floor", BENCH.with_name("bench_transport_floor.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    edges = mod.graphs()["k5"]
    assert sorted(edges) == [(1, 2), (2, 3), (2, 4), (2, 5)]
    e = 1 if variant.startswith("pipe") else 2
    r = mod.run_case("k5", edges, exchanges=e, seconds=1.0, variant=variant)
    assert r["n"] == 5 and r["exchanges"] == e and r["variant"] == variant and r["stuck"] == 0
    assert np.isfinite([r["tick_p50"], r["tick_p99"], r["ex_p50"], r["cpu"]]).all()
    assert 0.0 <= r["missed"] <= 1.0 and r["tick_p50"] > 0.0


def test_the_latency_benchmark_runs_and_its_on_time_baseline_is_safe(capsys):
    path = BENCH.parent / "bench_latency.py"
    spec = importlib.util.spec_from_file_location("cbfmix_bench_latency", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    argv = ["--cases", "k5_huil", "--methods", "admm", "--latencies", "0", "0.015"]
    argv += ["--seeds", "1", "--duration", "3", "--standstill", "on"]
    assert mod.main([*argv, "--reaction-time", "0.01"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| k5_huil")]
    assert len(rows) == 2
    assert rows[0].split("|")[3].strip() == "on", rows[0]
    assert rows[0].split("|")[4].strip() == "10", rows[0]
    assert rows[0].split("|")[6].strip() == "0", rows[0]  # on time: no violating tick
    with pytest.raises(SystemExit, match="must be in"):
        mod.main([*argv, "--reaction-time", "0.02"])  # one period at 50 Hz


def test_the_node_benchmark_runs_the_real_node(capsys):
    """bench_node.py: every robot's AgentNode, fed over its in-memory router, commands exactly
    what the in-process run does (the benchmark times the real thing), and both parts of the
    time are positive; a directory that is not a checkout is a one-line usage error."""
    spec = importlib.util.spec_from_file_location(
        "cbfmix_bench_node", BENCH.parent / "bench_node.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    r = mod.measure(BENCH.parents[1], "k5_huil", 15)
    assert r["n"] == 5 and r["max_du"] == 0.0
    assert r["node_ms"] > r["solver_ms"] > 0.0
    with pytest.raises(SystemExit):
        mod.main(["--against", str(BENCH.parent)])
    assert "not a checkout" in capsys.readouterr().err


def test_the_swarm_benchmark_runs_another_checkout_from_its_own_files(tmp_path):
    """bench_swarm.py --against DIR: the processes it starts import cbfmix and its process
    packages (cbfmix.agent, ...) from DIR, not from the installed checkout; a directory that
    is not a checkout is a one-line usage error."""
    import os
    import subprocess
    import sys

    spec = importlib.util.spec_from_file_location(
        "cbfmix_bench_swarm", BENCH.parent / "bench_swarm.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    other = tmp_path / "other"
    (other / "cbfmix").mkdir(parents=True)
    (other / "cbfmix" / "__init__.py").write_text("MARK = 'other cbfmix'\n")
    for name in mod.PROCESS_PACKAGES:
        (other / name).mkdir()
        (other / name / "__init__.py").write_text("")
        (other / name / "main.py").write_text(f"MARK = 'other {name}'\n")
    env = mod.checkout_env(other, tmp_path / "farm", dict(os.environ))
    code = (
        "import cbfmix, cbfmix.agent.main as a, cbfmix.sim.main as s;"
        " print(cbfmix.MARK, a.MARK, s.MARK)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         cwd=tmp_path, check=True)  # fmt: skip
    assert out.stdout.split() == ["other", "cbfmix", "other", "agent", "other", "sim"]
    with pytest.raises(SystemExit, match="not a checkout"):
        mod.checkout_env(tmp_path, tmp_path / "farm2", {})
