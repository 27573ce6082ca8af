"""The crash-safe record (journal writer and reader) and the verdict words.

The journal is checked against an independent oracle: the arrays that went in. Truncating
the file at every byte offset must give a prefix of the chunks, never an error or garbage.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.errors import CbfmixError
from cbfmix.record import (
    JOURNAL,
    STALL_FRACTION,
    STALL_MAX_S,
    Record,
    RecordWriter,
    exit_code,
    finalize,
    load_record,
    load_trace,
    read_journal,
    stall_check,
    verdict_word,
)
from cbfmix.scenario import load_scenario
from cbfmix.simulate import geometry, simulate

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"


def _record(T: int, N: int = 3, M: int = 2, seed: int = 0, **kw) -> Record:
    rng = np.random.default_rng(seed)
    return Record(
        scenario="toy", method="centralized", rate_hz=10.0, tolerance=0.01,
        t=np.arange(T) / 10.0, p=rng.normal(size=(T, N, 2)), yaw=np.zeros((T, N)),
        u=rng.uniform(-1, 1, size=(T, N, 2)), u_ref=np.zeros((T, N, 2)),
        u_nom=np.zeros((T, N, 2)), human=np.zeros((T, 2)), extra_p=np.zeros((T, 0, 2)),
        h=rng.uniform(0.1, 1.0, size=(T, M)), h_names=[f"cm:{i}-{i + 1}" for i in range(1, M + 1)],
        status=np.zeros((T, N), dtype=np.int64), solve_time_s=np.full(T, 1e-4),
        max_speed=kw.pop("max_speed", 2.0), **kw,
    )  # fmt: skip


def _slice(rec: Record, a: int, b: int) -> dict:
    return {k: v[a:b] for k, v in rec.arrays().items()}


def _write_chunks(d: Path, rec: Record, cuts: list[int]) -> RecordWriter:
    w = RecordWriter(d, rec.header(), {"arena": [-5, 5, -5, 5]})
    prev = 0
    for c in cuts:
        w.append(_slice(rec, prev, c))
        w.flush(rec.summary())
        prev = c
    return w


def test_journal_reads_back_every_flushed_tick_and_is_marked_partial(tmp_path):
    rec = _record(30)
    w = _write_chunks(tmp_path, rec, [7, 8, 20, 30])
    assert w.ticks == 30
    got = load_record(tmp_path)  # the writer is still open: a run in progress reads the same
    assert got.partial and got.summary["partial"] is True
    assert got.summary["journal"] == {"chunks": 4, "ignored_bytes": 0}
    for k, v in rec.arrays().items():
        np.testing.assert_array_equal(got.trace[k], v, err_msg=k)
        assert got.trace[k].dtype == v.dtype
    assert list(got.trace["h_names"]) == rec.h_names
    assert got.meta["geometry"] == {"arena": [-5, 5, -5, 5]} and got.meta["rate_hz"] == 10.0
    assert got.summary["steps"] == 30 and got.summary["verdict"] == "SAFE"
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["partial"] is True and on_disk["steps"] == 30


def test_a_truncated_last_chunk_is_tolerated_at_every_byte(tmp_path):
    """Cut the journal at every offset (a writer killed mid-write): the reader returns the
    whole chunks before the cut, counts the torn bytes, and never raises past the header."""
    rec = _record(12, N=2, M=1)
    src = tmp_path / "src"
    _write_chunks(src, rec, [3, 5, 12]).close()
    data = (src / JOURNAL).read_bytes()
    ends, pos = [], 0  # frame ends, from the frame headers
    while pos < len(data):
        pos += 12 + int.from_bytes(data[pos + 4 : pos + 8], "little")
        ends.append(pos)
    assert len(ends) == 4 and ends[-1] == len(data)  # header + 3 chunks
    ticks_after = [0, 3, 5, 12]
    cut_file = tmp_path / "cut.journal"
    for cut in range(ends[0], len(data) + 1):
        cut_file.write_bytes(data[:cut])
        j = read_journal(cut_file)
        whole = max(i for i, e in enumerate(ends) if e <= cut)
        T = ticks_after[whole]
        assert j.chunks == whole and j.ignored_bytes == cut - ends[whole], cut
        if T:
            np.testing.assert_array_equal(j.arrays["p"], rec.p[:T])
        else:
            assert j.arrays == {}
    for cut in range(ends[0]):  # not even the header
        cut_file.write_bytes(data[:cut])
        with pytest.raises(CbfmixError, match="not a cbfmix journal"):
            read_journal(cut_file)


def test_a_corrupt_chunk_ends_the_readable_record_there(tmp_path):
    rec = _record(10, N=2, M=1)
    _write_chunks(tmp_path, rec, [4, 10]).close()
    raw = bytearray((tmp_path / JOURNAL).read_bytes())
    raw[-5] ^= 0xFF  # a flipped byte in the last chunk: its CRC fails
    (tmp_path / JOURNAL).write_bytes(bytes(raw))
    got = load_record(tmp_path)
    assert got.summary["steps"] == 4 and got.summary["journal"]["ignored_bytes"] > 0
    np.testing.assert_array_equal(got.trace["u"], rec.u[:4])


@settings(max_examples=30, deadline=None)
@given(cuts=st.lists(st.integers(1, 40), min_size=1, max_size=6))
def test_journal_round_trip_for_any_chunking(tmp_path_factory, cuts):
    rec = _record(41, seed=len(cuts))
    points = sorted(set(cuts))
    d = tmp_path_factory.mktemp("j")
    _write_chunks(d, rec, points).close()
    got = load_record(d)
    T = points[-1]
    assert got.summary["steps"] == T
    for k, v in rec.arrays().items():
        np.testing.assert_array_equal(got.trace[k], v[:T])
    # the partial verdict equals the verdict of the same ticks computed in memory
    ref = Record.from_arrays(rec.header(), _slice(rec, 0, T))
    for key in ("violations", "min_h", "first_violation_t", "stall", "verdict"):
        assert got.summary[key] == ref.summary()[key], key


def test_finish_writes_the_unchanged_contract_and_removes_the_journal(tmp_path):
    rec = _record(20)
    w = _write_chunks(tmp_path, rec, [10])
    w.finish(rec)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["meta.json", "summary.json", "trace.npz"]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["partial"] is False and s["steps"] == 20
    with np.load(tmp_path / "trace.npz") as z:
        np.testing.assert_array_equal(z["p"], rec.p)
    assert not load_record(tmp_path).partial


def test_finalize_turns_a_partial_record_into_trace_npz_marked_partial(tmp_path):
    rec = _record(15)
    _write_chunks(tmp_path, rec, [6, 11])  # killed: never closed, never finished
    got = finalize(tmp_path)
    assert not (tmp_path / JOURNAL).exists() and (tmp_path / "trace.npz").exists()
    assert got.partial and got.summary["partial"] is True and got.summary["steps"] == 11
    np.testing.assert_array_equal(load_trace(tmp_path)["u"], rec.u[:11])
    assert finalize(tmp_path).summary == got.summary  # a finished record is left alone


def test_a_new_writer_replaces_an_earlier_finished_record(tmp_path):
    _record(5).write(tmp_path)
    w = RecordWriter(tmp_path, _record(1).header(), {})
    assert not (tmp_path / "trace.npz").exists()
    with pytest.raises(CbfmixError, match="no tick written yet"):
        load_record(tmp_path)
    w.close()


def test_writer_refuses_inconsistent_chunks(tmp_path):
    rec = _record(6)
    w = RecordWriter(tmp_path, rec.header(), {})
    w.append(_slice(rec, 0, 3))
    bad = _slice(rec, 3, 6)
    bad.pop("yaw")
    with pytest.raises(CbfmixError, match="differ"):
        w.append(bad)
    ragged = _slice(rec, 3, 6)
    ragged["t"] = ragged["t"][:2]
    with pytest.raises(CbfmixError, match="different lengths"):
        w.append(ragged)
    w.close()


# ------------------------------------------------------------------ the verdict


def test_a_speed_above_max_speed_is_a_violation_even_with_every_row_safe():
    rec = _record(10, max_speed=2.0)
    rec.u[:] = 0.5
    assert rec.summary()["verdict"] == "SAFE"
    rec.u[6, 1] = [0.0, -2.5]  # robot 2, tick 6: |vy| above the box
    s = rec.summary()
    assert s["violations"] == 1 and s["speed_violations"] == 1
    assert s["speed_violated_robots"] == [2] and s["first_violation_t"] == pytest.approx(0.6)
    assert s["max_applied_speed"] == 2.5 and s["verdict"] == "VIOLATED" and exit_code(s) == 1
    rec.u[6, 1] = [np.nan, 0.0]  # nothing bounds a non-finite speed
    assert rec.summary()["speed_violations"] == 1
    # exactly at the bound is inside the box
    rec.u[6, 1] = [2.0, -2.0]
    assert rec.summary()["speed_violations"] == 0
    # a swarm record judges the applied speed from the truth, not the agents' commands
    rec.extra_arrays["speed"] = np.full((10, 3), 0.1)
    rec.extra_arrays["speed"][3, 0] = 3.0
    s = rec.summary()
    assert s["speed_violated_robots"] == [1] and s["violations"] == 1


def test_stall_bounds_fraction_and_longest_gap():
    rate = 10.0
    T, N = 100, 4
    ok = np.ones((T, N), dtype=bool)
    status = np.zeros((T, N), dtype=np.int64)
    assert not stall_check(ok, status, rate)["stalled"]
    gap = ok.copy()
    n_gap = int(STALL_MAX_S * rate)  # exactly the bound: not stalled
    gap[10 : 10 + n_gap, 2] = False
    s = stall_check(gap, status, rate)
    assert not s["stalled"] and s["longest_gap_s"] == pytest.approx(STALL_MAX_S)
    gap[10 + n_gap, 2] = False  # one tick more
    s = stall_check(gap, status, rate)
    assert s["stalled"] and s["robots_over_gap"] == [3]
    # many short gaps: the share bound
    spread = ok.copy()
    k = int(STALL_FRACTION * T * N) + 1
    spread.ravel()[:: (T * N) // k][:k] = False
    s = stall_check(spread, status, rate)
    assert s["longest_gap_s"] < STALL_MAX_S and s["stalled"], s
    # a STALE status (the agent's own pose stale: zero command) is not a fresh command
    stale = status.copy()
    stale[:, 0] = 3
    assert stall_check(ok, stale, rate)["stalled"]
    # no cmd_received (in-process runs): only STALE counts
    assert not stall_check(None, status, rate)["stalled"]


def test_verdict_words_their_precedence_and_exit_codes():
    base = {"violations": 0, "stall": {"stalled": False}, "untrusted_truth": {}}
    assert verdict_word(base) == "SAFE" and exit_code(base) == 0
    assert verdict_word({**base, "stall": {"stalled": True}}) == "STALLED"
    assert exit_code({**base, "stall": {"stalled": True}}) == 4
    assert verdict_word({**base, "violations": 3, "stall": {"stalled": True}}) == "VIOLATED"
    bad = {**base, "violations": 3, "untrusted_truth": {"foreign nonce": 1}}
    assert verdict_word(bad) == "UNTRUSTED" and exit_code(bad) == 5
    assert verdict_word({**base, "untrusted_truth": {"foreign nonce": 0}}) == "SAFE"
    assert 2 not in {exit_code(s) for s in (base, bad)}  # 2 stays the usage error


def test_a_partial_verdict_keeps_what_only_the_writer_knew(tmp_path):
    rec = _record(8)
    w = _write_chunks(tmp_path, rec, [8])
    w.flush({**rec.summary(), "untrusted_truth": {"sequence regress": 2}})
    got = load_record(tmp_path)
    assert got.summary["verdict"] == "UNTRUSTED" and got.summary["partial"]


# ------------------------------------------------------------------ simulate


def test_simulate_record_dir_gives_the_same_record_as_write(tmp_path):
    scn = load_scenario(K5)
    rec = simulate(scn, duration=1.0, progress=False, record_dir=tmp_path / "a")
    rec.write(tmp_path / "b")
    a, b = load_record(tmp_path / "a"), load_record(tmp_path / "b")
    assert not a.partial and not (tmp_path / "a" / JOURNAL).exists()
    assert a.summary == b.summary
    assert a.meta == b.meta == {"meta_version": 2, "rate_hz": 50.0, "geometry": geometry(scn)}
    assert a.trace.keys() == b.trace.keys()
    for k in a.trace:
        np.testing.assert_array_equal(a.trace[k], b.trace[k])


def test_a_sigkilled_simulate_leaves_a_plottable_partial_record(tmp_path):
    """SIGKILL ``cbfmix simulate`` of a long run once its record has ticks: the directory loads,
    is partial, its ticks are monotone from t = 0, and ``cbfmix plot`` draws it."""
    pytest.importorskip("matplotlib")
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "cbfmix", "simulate", str(K5), "--duration", "20000",
           "--record", str(rec), "--quiet"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end and proc.poll() is None:
            try:
                if json.loads((rec / "summary.json").read_text()).get("steps", 0) > 100:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.6)  # at least one more flush interval: the kill lands mid-run
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    got = load_record(rec)
    s = got.summary
    assert got.partial and s["partial"] is True and s["verdict"] == "SAFE"
    t = got.trace["t"]
    assert len(t) > 100 and t[0] == 0.0 and (np.diff(t) > 0).all()
    assert got.trace["p"].shape == (len(t), 5, 2) and s["steps"] == len(t)
    np.testing.assert_allclose(got.trace["p"][0], load_scenario(K5).start)
    r = subprocess.run(
        [sys.executable, "-m", "cbfmix", "plot", str(rec)], capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (rec / "barriers.png").stat().st_size > 0


def test_cbfmix_finalize_converts_a_partial_record_in_one_command(tmp_path, capsys):
    from cbfmix.cli import main

    rec = _record(9)
    _write_chunks(tmp_path, rec, [4, 9])
    assert main(["finalize", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "PARTIAL record" in out and "9 ticks" in out
    with np.load(tmp_path / "trace.npz") as z:
        np.testing.assert_array_equal(z["h"], rec.h)
    assert json.loads((tmp_path / "summary.json").read_text())["partial"] is True
    assert main(["finalize", str(tmp_path / "missing")]) == 1  # a one-line error, no traceback
    assert "no record here" in capsys.readouterr().err


def test_the_summary_never_prints_minus_zero_for_a_value_within_the_tolerance():
    from cbfmix.record import format_min_h

    assert format_min_h(-3.1e-6, 0.01) == "-3.1e-06 (within the tolerance 0.01)"
    assert format_min_h(2e-7, 0.01) == "+2.0e-07"
    assert format_min_h(0.0, 0.01) == "+0.0000"
    assert format_min_h(-0.02, 0.01) == "-0.0200", "a violation reads as one"
    assert format_min_h(1.23456, 0.01) == "+1.2346"
    assert format_min_h(None, 0.01) == "never safe"


def test_the_summary_says_when_a_method_is_not_covered_by_the_sampled_data_rows():
    from cbfmix.core.distributed import registry
    from cbfmix.record import format_summary
    from cbfmix.scenario import load_scenario
    from cbfmix.simulate import simulate

    scn = load_scenario(Path(__file__).resolve().parents[1] / "config/scenarios/k5_huil.yaml")
    assert [m for m, s in registry.METHODS.items() if not s.certifies] == ["consensus"]
    text = format_summary(simulate(scn, method="consensus", duration=0.1, progress=False).summary())
    assert "continuous-time condition only" in text
    text = format_summary(simulate(scn, method="admm", duration=0.1, progress=False).summary())
    assert "continuous-time" not in text
