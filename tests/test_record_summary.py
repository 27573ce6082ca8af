"""The text summary: the one-line result (cbfmix.record.result_line) and the comparison lines."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from cbfmix.record import format_summary, result_line

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config/scenarios/k5_huil.yaml"


def base(**over) -> dict:
    """The keys every summary has (Record.summary), a centralized run."""
    s = {
        "scenario": "k5_huil", "method": "centralized", "steps": 100, "duration_s": 2.0,
        "min_h": {"cm": 0.0012, "oa": 0.31}, "violations": 0, "filter_active_fraction": 0.1,
        "solve_time_us": {"p50": 95.0, "p99": 300.0}, "fallbacks": 0, "violated_rows": [],
        "rows_never_safe": [], "first_violation_t": None, "tolerance": 0.01,
        "untrusted_truth": {}, "partial": False, "verdict": "SAFE",
    }  # fmt: skip
    s.update(over)
    return s


def distributed(**over) -> dict:
    """An admm pipelined run with --compare-centralized, as simulate writes it."""
    s = base(
        method="admm", schedule="pipelined",
        p50_gap_to_centralized=0.0012, max_gap_to_centralized=0.03,
        messages_per_tick={"p50": 4.0, "max": 8.0}, bytes_per_tick={"p50": 310.0, "max": 900.0},
        compute_us_per_robot={"p50": 570.0, "p99": 1200.0}, iterations={"p50": 1.0, "max": 1},
    )  # fmt: skip
    s.update(over)
    return s


def test_the_brief_example():
    assert result_line(distributed()) == (
        "result: admm pipelined K=1/tick | gap p50 0.0012 max 0.0300 m/s"
        " | 4.0 msg 310 B /robot/tick | compute p50 0.57 ms | min h cm +0.0012 oa +0.3100"
        " | 0 violations | SAFE"
    )


def test_without_compare_centralized_there_is_no_gap():
    s = distributed()
    del s["p50_gap_to_centralized"], s["max_gap_to_centralized"]
    line = result_line(s)
    assert "gap" not in line
    assert line.startswith("result: admm pipelined K=1/tick | 4.0 msg 310 B /robot/tick |")


def test_centralized_states_the_team_qp_and_nothing_distributed():
    line = result_line(base())
    assert line == (
        "result: centralized | solve p50 0.095 ms (team QP) | min h cm +0.0012 oa +0.3100"
        " | 0 violations | SAFE"
    )
    for absent in ("K=", "gap", "msg", "/robot/tick", "compute"):
        assert absent not in line


def test_lockstep_states_k_and_the_rounds_used_when_fewer():
    s = distributed(schedule="lockstep", iterations_k=20, iterations={"p50": 7.0, "max": 20})
    assert result_line(s).startswith("result: admm lockstep K=20 (p50 7) | gap")
    s["iterations"] = {"p50": 20.0, "max": 20}
    assert result_line(s).startswith("result: admm lockstep K=20 | gap")


def test_round_free_methods_have_no_k():
    for schedule in ("pipelined", "lockstep"):
        s = distributed(method="half", schedule=schedule, iterations_k=10)
        assert "K=" not in result_line(s)
        assert "K =" not in format_summary(s).splitlines()[1]


def test_missing_fields_are_omitted_never_zeros():
    """A swarm summary: no traffic, no gap, empty compute and iterations, no schedule key."""
    s = base(method="admm", compute_us_per_robot={}, iterations={}, iterations_k=None)
    del s["solve_time_us"]
    line = result_line(s)
    assert line == "result: admm | min h cm +0.0012 oa +0.3100 | 0 violations | SAFE"
    # only bytes, only the max gap: each half stands on its own
    s = base(method="dual", bytes_per_tick={"p50": 12.0}, max_gap_to_centralized=0.5)
    line = result_line(s)
    assert "| gap max 0.5000 m/s |" in line and "| 12 B /robot/tick |" in line
    assert "p50 0" not in line and "msg" not in line
    # the bare minimum
    assert result_line({"method": "admm"}) == "result: admm | SAFE"


def test_min_h_never_reads_minus_zero_and_the_verdict_is_the_summarys():
    s = base(min_h={"cm": -3.1e-6, "oa": None, "arena": 1.0}, violations=3, verdict="VIOLATED")
    line = result_line(s)
    assert "-0.0000" not in line
    assert "min h cm -3.1e-06 (within tol 0.01) oa never safe arena +1.0000" in line
    assert line.endswith("| 3 violations | VIOLATED")
    assert result_line(base(violations=1, verdict="VIOLATED")).endswith("| 1 violation | VIOLATED")
    assert result_line(base(partial=True)).endswith("| SAFE (partial)")
    s = base(stall={"stalled": True})
    del s["verdict"]
    assert result_line(s).endswith("| STALLED")  # no verdict key: computed from the summary


def test_it_is_one_line_and_the_first_of_the_text_summary():
    s = distributed()
    lines = format_summary(s).splitlines()
    assert lines[0] == result_line(s) and "\n" not in result_line(s)
    assert lines[1].startswith("scenario k5_huil  method admm (pipelined")


def test_the_text_summary_states_the_comparison_and_the_traffic():
    text = format_summary(distributed())
    assert (
        "gap to centralized (|u - u_central| of the worst robot per tick): p50 0.0012 m/s," in text
    )
    assert "max 0.0300 m/s" in text and "never applied" in text
    assert (
        "per robot per tick: messages p50 4.0 (max 8.0), bytes p50 310 (max 900),"
        " iterations p50 1 (max 1), compute p50 0.57 ms (p99 1.20 ms)"
    ) in text
    text = format_summary(base())
    assert "gap to centralized" not in text and "per robot per tick" not in text


def test_cbfmix_simulate_compare_centralized_prints_the_result_line(tmp_path: Path):
    run = subprocess.run(
        [sys.executable, "-m", "cbfmix", "simulate", str(K5), "--method", "admm",
         "--schedule", "lockstep", "--iterations", "10", "--duration", "0.4",
         "--compare-centralized", "--record", str(tmp_path)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    lines = run.stdout.splitlines()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert lines[0] == result_line(summary)
    first = lines[0]
    assert first.startswith("result: admm lockstep K=10")
    assert "| gap p50 " in first and " m/s |" in first
    assert " msg " in first and " B /robot/tick |" in first and "| compute p50 " in first
    assert "| min h cm " in first and first.endswith("| 0 violations | SAFE")
    assert any(ln.startswith("  gap to centralized") for ln in lines)
    assert lines[1].startswith("scenario k5_huil  method admm (lockstep, K = 10)")
