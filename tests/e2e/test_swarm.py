"""End to end: ``cbfmix swarm`` as a real process tree (router, sim, mocap, operator, agents).

Every launcher runs as a subprocess with a timeout, its stdout/stderr in files, in its own
process group; teardown always SIGKILLs whatever is left (the launcher's group and every pid
in its ``--pids-file``), so a failing test cannot leave processes behind. Rerun's analytics
files go to a scratch directory (XDG_CONFIG_HOME / XDG_DATA_HOME). Durations are a few
seconds of sim time and timeouts generous: CI is a loaded 2-core machine.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

psutil = pytest.importorskip("psutil")

ROOT = Path(__file__).resolve().parents[2]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"
RUN_TIMEOUT = 150.0  # [s] wall for one launcher (start-up on a loaded machine is the slow part)
SHUTDOWN_WITHIN = 2.0  # [s] the launcher's own promise
STARTUP_S = 1.0  # [s] the lockstep schedule's known K5 start-up transient (docs/distributed.md)


class Launch:
    """One ``cbfmix swarm`` subprocess; ``kill_all`` is safe to call any number of times."""

    def __init__(self, tmp: Path, *args: str, env: dict):
        self.tmp = tmp
        self.pids_file = tmp / "pids.json"
        self.out = tmp / "launcher.out"
        self.err = tmp / "launcher.err"
        cmd = [sys.executable, "-m", "cbfmix", "swarm", *args, "--pids-file", str(self.pids_file)]
        if "--record" not in args:  # child logs in the test's directory, not a kept temp dir
            cmd += ["--log-dir", str(tmp / "logs")]
        with open(self.out, "wb") as o, open(self.err, "wb") as e:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=o,
                stderr=e,
                env=env,
                cwd=tmp,
                start_new_session=True,
            )
        self.t0 = time.monotonic()

    def stderr(self) -> str:
        return self.err.read_text(errors="replace") if self.err.exists() else ""

    def stdout(self) -> str:
        return self.out.read_text(errors="replace") if self.out.exists() else ""

    def pids(self) -> dict:
        try:
            return json.loads(self.pids_file.read_text())
        except (OSError, ValueError):
            return {}

    def all_pids(self) -> list[int]:
        p = self.pids()
        return [v for k, v in p.items() if k != "agent" and v] + list(p.get("agent", []))

    def wait_for(self, text: str, timeout: float = RUN_TIMEOUT) -> None:
        end = time.monotonic() + timeout
        while text not in self.stderr():
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"launcher exited ({self.proc.returncode}) before {text!r}:\n{self.stderr()}"
                )
            if time.monotonic() > end:
                raise AssertionError(f"no {text!r} within {timeout} s:\n{self.stderr()}")
            time.sleep(0.05)

    def wait(self, timeout: float = RUN_TIMEOUT) -> int:
        left = max(1.0, timeout - (time.monotonic() - self.t0))
        try:
            return self.proc.wait(left)
        except subprocess.TimeoutExpired:
            self.kill_all()
            raise AssertionError(
                f"launcher still running after {timeout} s:\n{self.stderr()}"
            ) from None

    def kill_all(self) -> None:
        """SIGKILL the launcher's group and every child pid it reported that is still ours."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(10)
        for pid in self.all_pids():
            try:
                pr = psutil.Process(pid)
                if "cbfmix" in " ".join(pr.cmdline()) or pr.name() == "rerun":
                    os.killpg(pid, signal.SIGKILL)
            except (psutil.Error, ProcessLookupError, PermissionError):
                pass


def survivors(launch: Launch) -> list[str]:
    """Processes of the run still alive: by pid, and anything carrying the run's recording id."""
    out = []
    for pid in launch.all_pids():
        try:
            pr = psutil.Process(pid)
            if pr.status() != psutil.STATUS_ZOMBIE:
                out.append(f"{pid} {' '.join(pr.cmdline())[:120]}")
        except psutil.NoSuchProcess:
            pass
    rid = re.search(r"recording id ([^\s);]+)", launch.stderr())
    if rid:
        for pr in psutil.process_iter(["pid", "cmdline"]):
            if rid.group(1) in " ".join(pr.info["cmdline"] or []):
                out.append(f"{pr.info['pid']} (carries the recording id)")
    return out


def violation_report(s: dict) -> str:
    """What a failed safety assertion should say (the verdict, how degraded the run was)."""
    keys = (
        "violations",
        "violated_rows",
        "first_violation_t",
        "min_h",
        "statuses",
        "missing_commands",
        "control_rate_hz",
        "latency_ms",
    )
    la = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return f"unsafe swarm run (load average {la}): " + json.dumps({k: s.get(k) for k in keys})


def shutdown_seconds(stderr: str) -> float:
    m = re.search(r"all processes stopped in ([0-9.]+) s", stderr)
    assert m, stderr
    return float(m.group(1))


# ------------------------------------------------------------------ the main run


@pytest.fixture(scope="module")
def k5_run(tmp_path_factory, scratch_env):
    """``cbfmix swarm k5_huil.yaml --method admm --duration 4`` (the default, pipelined
    schedule) with a record and an .rrd; shared by the tests that read its results."""
    tmp = tmp_path_factory.mktemp("k5run")
    rec, rrd = tmp / "rec", tmp / "run.rrd"
    la = Launch(
        tmp,
        str(K5),
        "--method",
        "admm",
        "--duration",
        "4",
        "--record",
        str(rec),
        "--rerun",
        f"save:{rrd}",
        env=scratch_env,
    )
    try:
        rc = la.wait()
    finally:
        la.kill_all()
    return {"rc": rc, "launch": la, "rec": rec, "rrd": rrd}


def test_swarm_k5_run_is_safe_with_at_least_six_processes_and_exits_0(k5_run):
    la: Launch = k5_run["launch"]
    s = json.loads((k5_run["rec"] / "summary.json").read_text())
    # No start-up allowance: cm:2-3 starts exactly at h = 0, and the pipelined schedule's
    # tick 0 (no solver message yet) is the half split at both ends of every edge.
    assert s["violations"] == 0, violation_report(s)
    assert k5_run["rc"] == 0, f"{la.stdout()}\n{la.stderr()}"
    assert s["steps"] == 200 and s["method"] == "admm" and s["schedule"] == "pipelined"
    pr = s["processes"]
    assert len(pr["agent"]) == 5
    pids = [pr[k] for k in ("router", "sim", "mocap", "operator")] + pr["agent"]
    assert all(isinstance(p, int) and p > 0 for p in pids) and len(set(pids)) == 9 >= 6
    lat = s["latency_ms"]["pose_to_cmd"]
    assert lat["p50"] is not None and 0 < lat["p50"] <= lat["p99"]
    # every command was timed at its arrival: the agents publish without Zenoh timestamps
    assert lat["unstamped"] == 0
    assert s["control_rate_hz"]["median"] > 10  # the loop ran (50 Hz nominal; load lowers it)
    assert (k5_run["rec"] / "trace.npz").exists() and (k5_run["rec"] / "logs" / "sim.log").exists()
    # the printed summary is simulate's plus the swarm lines
    out = la.stdout()
    for line in ("violations: ", "control rate:", "pose-to-command latency:"):
        assert line in out, out
    assert shutdown_seconds(la.stderr()) < SHUTDOWN_WITHIN
    assert survivors(la) == []


def _edge_error(p: np.ndarray, scn) -> np.ndarray:
    """|edge length - desired length| per formation edge [m]."""
    e = scn.edges
    d = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
    return np.abs(d - np.linalg.norm(scn.shape[e[:, 0]] - scn.shape[e[:, 1]], axis=1))


def test_swarm_k5_formation_converges_and_agrees_with_simulate_within_its_timing_loss(k5_run):
    """The formation converges, and its shape agrees with ``cbfmix simulate`` (same scenario,
    method, K, duration) within a tolerance set by the run's own timing loss.

    The swarm runs in wall time: a robot whose agent misses a tick (it fell behind, or a
    neighbour's state or solver message came late: DEGRADED, often a zero command) pauses for
    that tick, and every command acts late by the pose-to-command latency. The formation law
    fixes relative positions only, so unequal pauses mostly *translate* the team (measured:
    centroid 1-16 cm off simulate's at 4 s) while the shape relative to the centroid stays
    close (0.2-4 cm typically, 12 cm at worst when the hub lost 78 % of its ticks on a machine
    at load average 5-8). Hence two checks, with f_i the share of robot i's time without a
    moving command (whole ticks without one, and the sim steps of a tick before its command
    arrived) and L_i robot i's path length in the simulate run:

    - shape (centroid removed): within 3 cm + 20 cm x max f_i; ``max f_i`` near 0 on an idle
      machine gives a few cm, which is the claim "the same result";
    - centroid: within 5 cm + max f_i L_i, the displacement bound of a robot that pauses
      f_i of the time along the same path.
    """
    from cbfmix.record import load_trace
    from cbfmix.scenario import load_scenario
    from cbfmix.simulate import simulate

    assert k5_run["rc"] in (0, 1), k5_run["launch"].stderr()  # 1: unsafe, tested above
    scn = load_scenario(K5)
    tr = load_trace(k5_run["rec"])
    p = tr["p"]
    T = len(p)
    ref = simulate(scn, method="admm", duration=4.0, schedule="pipelined", progress=False)
    assert ref.p.shape == p.shape
    np.testing.assert_allclose(p[0], ref.p[0], atol=1e-9)  # both start from the scenario
    # converges: every edge much closer to its desired length than at the start
    e0, e1 = _edge_error(p[0], scn), _edge_error(p[-1], scn)
    # (simulate: 0.01-0.03 m at 4 s from 0.8-1.4 m; the swarm is slower when ticks degrade)
    assert e1.max() <= 0.4 and (e1 <= 0.35 * e0 + 0.02).all(), (e0, e1)
    # ... and steadily: the worst edge error at 2 s is below the start's
    assert _edge_error(p[T // 2], scn).max() < e0.max()
    # agreement with simulate, within the timing loss
    # the share of each tick lost: all of it without a moving command, else the sim steps
    # that ran before the command arrived (the window rule applies zero until then)
    paused = ~tr["cmd_received"] | (np.linalg.norm(tr["u"], axis=2) < 1e-12)
    moved = np.nan_to_num(tr["moving_fraction"], nan=1.0)
    f = np.where(paused, 1.0, 1.0 - moved).mean(axis=0)
    path = np.linalg.norm(np.diff(ref.p, axis=0), axis=2).sum(axis=0)
    shape_gap = np.linalg.norm(
        (p[-1] - p[-1].mean(0)) - (ref.p[-1] - ref.p[-1].mean(0)), axis=1
    ).max()
    shape_tol = 0.03 + 0.2 * f.max()
    centroid_gap = float(np.linalg.norm(p[-1].mean(0) - ref.p[-1].mean(0)))
    centroid_tol = 0.05 + float((f * path).max())
    info = f"paused fraction per robot {np.round(f, 2)}, path lengths {np.round(path, 2)} m"
    assert shape_gap <= shape_tol, f"shape {shape_gap:.3f} m > {shape_tol:.3f} m; {info}"
    assert centroid_gap <= centroid_tol, f"centroid {centroid_gap:.3f} > {centroid_tol:.3f}; {info}"
    # both runs evaluate the same barrier families
    s = json.loads((k5_run["rec"] / "summary.json").read_text())
    assert s["min_h"].keys() == ref.summary()["min_h"].keys()


def test_swarm_rrd_is_readable_and_holds_robots_edges_and_barrier_series(
    k5_run, scratch_env, monkeypatch
):
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME"):  # rerun's analytics files, if any
        monkeypatch.setenv(var, scratch_env[var])
    from rerun.chunk import RrdReader

    rrd = k5_run["rrd"]
    assert rrd.exists() and rrd.stat().st_size > 0
    s = json.loads((k5_run["rec"] / "summary.json").read_text())
    rd = RrdReader(str(rrd))
    recs = rd.recordings()
    assert [r.recording_id for r in recs] == [s["recording_id"]]
    # the launcher's file carries the layout (world view, barrier plots, per-agent tabs)
    assert [b.application_id for b in rd.blueprints()] == [recs[0].application_id]
    rows: dict[str, int] = {}
    for ch in rd.stream().to_chunks():
        rows[str(ch.entity_path)] = rows.get(str(ch.entity_path), 0) + ch.num_rows
    for ent in (
        "/world/robots",
        "/world/heading",
        "/world/edges",
        "/world/arena",
        "/world/human",
        "/world/trails",
        "/series/h/cm",
        "/series/h/oa",
        "/series/u_dev",
        "/series/iterations",
        "/series/step_ms",
        "/series/age_ms/pose_to_cmd",
    ):
        assert ent in rows, f"{ent} missing: {sorted(rows)}"
    # rate-limited (10 Hz of wall time over about 4-8 s), but more than a handful of frames
    assert 10 <= rows["/world/robots"] <= 200, rows["/world/robots"]
    # every agent logged its own series to a sibling file of the same recording
    for i in range(1, 6):
        f = rrd.with_name(f"run.agent-{i}.rrd")
        assert f.exists() and f.stat().st_size > 0, f"{f.name} missing"
        rd = RrdReader(str(f))
        assert [r.recording_id for r in rd.recordings()] == [s["recording_id"]]
        ents: dict[str, int] = {}
        for ch in rd.stream().to_chunks():
            ents[str(ch.entity_path)] = ents.get(str(ch.entity_path), 0) + ch.num_rows
        for leaf in ("step_ms", "status", "iterations", "u_dev", "compute_ms"):
            assert f"/agents/{i}/{leaf}" in ents, f"agent {i}: {leaf} missing: {sorted(ents)}"
        assert f"/agents/{i}/h/cm" in ents and f"/agents/{i}/h/oa" in ents, sorted(ents)
        assert 5 <= ents[f"/agents/{i}/step_ms"] <= 200, ents[f"/agents/{i}/step_ms"]


# ------------------------------------------------------------------ failures


def test_killing_an_agent_mid_run_is_reported_the_others_stay_safe_and_nothing_survives(
    tmp_path, scratch_env, launches
):
    rec = tmp_path / "rec"
    la = Launch(
        tmp_path,
        str(K5),
        "--method",
        "admm",
        "--iterations",
        "5",
        "--duration",
        "10",
        "--record",
        str(rec),
        "--after-failure",
        "1.5",
        env=scratch_env,
    )
    launches.append(la)
    la.wait_for("running")
    time.sleep(1.5)  # about 1.5 s of sim time
    victim = la.pids()["agent"][3]  # robot 4: a leaf of the star, not the human's robot
    os.kill(victim, signal.SIGKILL)
    rc = la.wait()
    err = la.stderr()
    assert rc == 3, err
    assert f"agent-4 (pid {victim}) exited early: killed by signal 9 (SIGKILL)" in err, err
    s = json.loads((rec / "summary.json").read_text())
    assert s["failure"]["name"] == "agent-4" and s["failure"]["returncode"] == -9
    tr = np.load(rec / "trace.npz")
    got = tr["cmd_received"]
    # the tick robot 4 went silent for good, and what the others did after it
    k_kill = int(np.flatnonzero(got[:, 3])[-1]) + 1
    # the others stay safe until shutdown: no violated row from the kill on. (The start of
    # k5_huil is tested by the main run: cm:2-3 starts exactly at h = 0, see the report there.)
    from cbfmix.record import counted

    bad = counted(tr["h"]) & (tr["h"] < -s["tolerance"])
    assert not bad[k_kill:].any(), violation_report(s)
    after = got[k_kill:]
    assert len(after) >= 40, "the others ran at least ~1 s (the --after-failure time) after"
    others = [0, 1, 2, 4]
    assert after[:, others].mean() > 0.5, "the other agents kept commanding"
    # the simulator's command watchdog stopped the orphaned robot: within 0.3 s of sim time
    # (the watchdog is 2 periods of wall time, but a starved simulator catches up on sim time
    # in bursts of up to 0.2 s, during which a command looks fresh for longer)
    p4 = tr["p"][k_kill + 15 :, 3]
    assert np.abs(p4 - p4[0]).max() < 1e-9, "robot 4 kept moving without its agent"
    assert shutdown_seconds(err) < SHUTDOWN_WITHIN
    assert survivors(la) == []


def test_startup_timeout_names_the_processes_that_did_not_come_up(tmp_path, scratch_env, launches):
    la = Launch(tmp_path, str(K5), "--duration", "2", "--startup-timeout", "0.3", env=scratch_env)
    launches.append(la)
    rc = la.wait(60)
    err = la.stderr()
    assert rc == 3, err
    m = re.search(r"start-up timeout after 0.3 s: no liveliness token from (.*)", err)
    assert m, err
    assert "agent-" in m.group(1) and "log " in m.group(1)
    assert survivors(la) == []


def test_sigint_stops_the_swarm_within_2_s_exits_130_and_leaves_no_process(
    tmp_path, scratch_env, launches
):
    la = Launch(tmp_path, str(K5), "--method", "half", "--duration", "30", env=scratch_env)
    launches.append(la)
    la.wait_for("running")
    time.sleep(0.5)
    la.proc.send_signal(signal.SIGINT)
    rc = la.wait(60)
    err = la.stderr()
    assert rc == 130, err
    assert "interrupted" in err
    assert shutdown_seconds(err) < SHUTDOWN_WITHIN
    assert survivors(la) == []
    assert "scenario k5_huil  method half" in la.stdout()  # the partial run is summarised


def zenoh_runtimes(pid: int) -> set[str]:
    """The Zenoh runtimes a process's threads belong to (thread names ``app-0``, ``rx-1`` ...)."""
    names = set()
    for comm in Path(f"/proc/{pid}/task").glob("*/comm"):
        try:
            name = comm.read_text().strip()
        except OSError:  # the thread ended
            continue
        base, _, num = name.rpartition("-")
        if base in ("app", "rx", "tx", "acc", "net") and num.isdigit():
            names.add(base)
    return names


def test_every_process_of_a_swarm_runs_zenoh_on_the_one_two_worker_runtime(
    tmp_path, scratch_env, launches
):
    """The launcher too (it ran Zenoh's default runtimes, threads of their own for receive,
    transmit, acceptor and net: a fifth more of its CPU on the tree); every child gets
    ``transport.APP_RUNTIME`` in its environment. Launched without ``ZENOH_RUNTIME`` (the test
    process may have set it: ``transport.use_app_runtime``)."""
    env = {k: v for k, v in scratch_env.items() if k != "ZENOH_RUNTIME"}
    la = Launch(tmp_path, str(K5), "--method", "half", "--duration", "30", env=env)
    launches.append(la)
    la.wait_for("running")
    got = {pid: zenoh_runtimes(pid) for pid in [la.proc.pid, *la.all_pids()]}
    la.proc.send_signal(signal.SIGINT)
    assert la.wait(60) == 130, la.stderr()
    assert len(got) >= 6 and all(rt == {"app"} for rt in got.values()), got


ORPHAN_GONE_WITHIN = 5.0  # [s] each child polls its parent every 0.2 s, then stops cleanly


def test_sigkilled_launcher_leaves_no_process_every_child_stops_cleanly_by_itself(
    tmp_path, scratch_env, launches
):
    """SIGKILL cannot be caught: the children notice the launcher is gone (``--parent-pid``)
    and stop on their own normal path (no hard exit), all within a few seconds."""
    la = Launch(tmp_path, str(K5), "--method", "half", "--duration", "30", env=scratch_env)
    launches.append(la)
    la.wait_for("running")
    pids = la.all_pids()
    assert len(pids) == 9, la.pids()  # router, sim, mocap, operator, 5 agents
    os.kill(la.proc.pid, signal.SIGKILL)  # the launcher only: every child has its own group
    la.proc.wait(10)
    t_kill = time.monotonic()

    def alive() -> list[int]:
        out = []
        for pid in pids:
            try:
                if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                    out.append(pid)
            except psutil.NoSuchProcess:
                pass
        return out

    while alive() and time.monotonic() - t_kill < ORPHAN_GONE_WITHIN:
        time.sleep(0.05)
    assert alive() == [], f"still running {time.monotonic() - t_kill:.1f} s after the kill"
    assert survivors(la) == []
    for log in sorted((tmp_path / "logs").glob("*.log")):
        text = log.read_text(errors="replace")
        assert f"parent process {la.proc.pid} is gone: stopping" in text, (log.name, text[-2000:])
        assert "after the parent's exit: exiting" not in text, (log.name, text[-2000:])
    logs = {f.name: f.read_text(errors="replace") for f in (tmp_path / "logs").glob("*.log")}
    assert "cbfmix router: stopped" in logs["router.log"]
    assert "cbfmix sim: stopped at" in logs["sim.log"]


# ------------------------------------------------------------------ pieces without processes


def test_the_launcher_gives_every_child_its_pid_as_parent_pid(tmp_path):
    from cbfmix.cli import build_parser
    from cbfmix.swarm import Launcher

    args = build_parser("swarm").parse_args(["swarm", str(K5), "--log-dir", str(tmp_path)])
    kids = Launcher(args)._plan()
    assert {c.kind for c in kids} == {"router", "sim", "operator", "agent", "mocap"}
    for c in kids:
        i = c.argv.index("--parent-pid")
        assert c.argv[i + 1] == str(os.getpid()), c.argv


def test_rerun_sinks_parse_and_children_get_their_own_sink():
    from cbfmix.viz import Sink, VizError, child_sink, parse_sink

    assert parse_sink("off") == Sink("off") and not parse_sink(None).enabled
    assert parse_sink("save:a/run.rrd") == Sink("save", "a/run.rrd")
    assert parse_sink("connect:rerun+http://127.0.0.1:9876/proxy").target.endswith("/proxy")
    assert parse_sink("serve").kind == "serve"
    for bad in ("save:", "spawn", "connect"):
        with pytest.raises(VizError):
            parse_sink(bad)
    assert child_sink(Sink("save", "out/run.rrd"), "agent-3") == "save:out/run.agent-3.rrd"
    assert child_sink(Sink("serve"), "sim", "rerun+http://127.0.0.1:1/proxy").startswith("connect:")
    assert child_sink(Sink("off"), "sim") == "off"


def test_a_disabled_world_logger_imports_nothing_and_is_never_due():
    code = (
        "import sys; from cbfmix.scenario import load_scenario; from cbfmix.viz import "
        "WorldLogger, Sink; w = WorldLogger(load_scenario(sys.argv[1]), Sink('off'), 'x'); "
        "assert not w.due() and not w.enabled; w.frame(tick=0, t=0, p=None, yaw=None); "
        "assert 'rerun' not in sys.modules, 'rerun imported'"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(K5)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr


def test_record_from_traffic_uses_truth_at_tick_steps_and_counts_missing_commands():
    from cbfmix.scenario import load_scenario
    from cbfmix.swarm import Collected, Command, Telemetry, Truth, build_record

    scn = load_scenario(K5)
    sub, N = scn.substeps, scn.n
    d = Collected()
    for step in range(0, 3 * sub + 1, sub):
        p = scn.start + 0.01 * step
        d.truth[step] = Truth(step, p, np.zeros(N), np.zeros((0, 2)), 0.0, 0.0)
    for k in range(3):
        for rid in range(1, N + 1):
            if (rid, k) == (2, 1):
                continue  # one missing command
            d.cmd[(rid, k)] = Command(0.1 * rid, 0.0, 0, 10.0 + k, 10.0 + k - 0.004)
            d.tel[(rid, k)] = Telemetry(
                status=0,
                iterations=5,
                step_us=3000.0,
                u=[0.1 * rid, 0.0],
                u_ref=[0.2, 0.0],
                compute_us=100.0,
                missing=[],
            )
    rec = build_record(scn, "admm", d, ticks=10)
    assert rec.steps == 4  # truth up to step 3 * substeps: ticks 0..3
    np.testing.assert_allclose(rec.p[2], scn.start + 0.01 * 2 * sub)
    assert rec.status[1, 1] == 2 and rec.status[0, 1] == 0  # missing -> STOPPED (counted)
    assert rec.extra_summary["missing_commands"] == 1 + N  # tick 3 has no commands at all
    np.testing.assert_allclose(rec.extra_arrays["pose_to_cmd_ms"][0], 4.0, atol=1e-6)
    from cbfmix.core.rows import RowBuilder

    np.testing.assert_allclose(rec.h[1], RowBuilder(scn).values(rec.p[1]))
    assert rec.summary()["violations"] == 0


def test_the_swarm_summary_explains_a_mostly_degraded_run():
    from cbfmix.swarm import format_swarm

    base = {"processes": {"router": 1, "agent": [2, 3]}, "steps": 100}
    calm = format_swarm({**base, "statuses": {"OK": 150, "DEGRADED": 50}})
    busy = format_swarm({**base, "statuses": {"OK": 40, "DEGRADED": 160}})
    assert "DEGRADED" not in calm
    assert "note: 80 % of robot-ticks DEGRADED" in busy and "--iterations" in busy


# ------------------------------------------------------------------ the pipelined schedule


class CpuHog:
    """Busy-loop processes that keep both cores loaded (stopped on exit, whatever happens)."""

    def __init__(self, n: int = 2):
        code = "import time\nend = time.time() + 120\nwhile time.time() < end:\n    pass\n"
        self.procs = [
            subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL)
            for _ in range(n)
        ]

    def __enter__(self) -> CpuHog:
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()


def _run(tmp: Path, env: dict, *args: str) -> tuple[int, dict, Launch]:
    rec = tmp / "rec"
    la = Launch(tmp, str(K5), "--duration", "4", "--record", str(rec), *args, env=env)
    try:
        rc = la.wait()
    finally:
        la.kill_all()
    return rc, json.loads((rec / "summary.json").read_text()), la


def test_pipelined_swarm_is_the_default_and_safe_from_its_first_tick(tmp_path, scratch_env):
    """No start-up allowance: cm:2-3 starts at h = 0, and tick 0 (no solver message yet) is the
    half split at both ends of every edge."""
    rc, s, la = _run(tmp_path, scratch_env, "--method", "admm")
    assert s["violations"] == 0, violation_report(s)
    assert rc == 0, la.stderr()
    assert s["schedule"] == "pipelined" and s["iterations_k"] is None
    out = la.stdout()
    assert "pipelined" in la.stderr() and "robot-ticks OK:" in out, out
    assert s["latency_ms"]["pose_to_cmd_at_agent"]["samples"] > 0
    assert survivors(la) == []


def test_agents_sharing_processes_run_secured_and_safe(tmp_path, scratch_env):
    """--agents-per-process 2 on k5: processes for robots 1-2, 3-4 and 5, each with its own
    identity (agents-1-2 may command robots 1 and 2 only); every robot is commanded, and the
    run is SAFE from its first tick."""
    rc, s, la = _run(tmp_path, scratch_env, "--method", "admm", "--agents-per-process", "2")
    assert s["violations"] == 0, violation_report(s)
    assert rc == 0, la.stderr()
    assert s["agent_processes"] == [[1, 2], [3, 4], [5, 5]]
    assert len(s["processes"]["agent"]) == 3
    assert [a["process"] for a in s["per_agent"]] == ["agents-1-2"] * 2 + ["agents-3-4"] * 2 + [
        "agent-5"
    ]
    tr = np.load(tmp_path / "rec" / "trace.npz")
    assert tr["cmd_received"][10:].mean(axis=0).min() > 0.9, "every robot commanded"
    assert "hosting robots 1-2, 3-4, 5" in la.stdout()
    assert s["agents_dropped"] == {}, s["agents_dropped"]
    assert survivors(la) == []


@pytest.mark.parametrize("schedule", ["pipelined", "lockstep"])
def test_a_swarm_that_cannot_keep_up_degrades_but_never_violates(tmp_path, scratch_env, schedule):
    """Two busy loops on this 2-core machine next to the nine processes: late states, late
    solver messages, late and missing commands. Whatever is late, no row may be violated:
    pipelined from the first tick on; lockstep after its known start-up issue (cm:2-3 starts
    at h = 0 and the hub's first certified QP is infeasible; its relaxation is not priced by h
    as the pipelined one is), and never silently: a robot near it is in a fallback or flagged
    trusting (its command counted on a partner being on time)."""
    extra = ("--iterations", "5") if schedule == "lockstep" else ()
    with CpuHog(2):
        rc, s, la = _run(tmp_path, scratch_env, "--method", "admm", "--schedule", schedule, *extra)
    assert s["schedule"] == schedule
    if schedule == "pipelined":
        assert s["violations"] == 0, violation_report(s)
        assert rc == 0, la.stderr()
    else:
        from cbfmix.record import counted, load_trace

        tr = load_trace(tmp_path / "rec")
        bad = (counted(tr["h"]) & (tr["h"] < -s["tolerance"])).any(axis=1)
        assert not bad[tr["t"] > STARTUP_S].any(), violation_report(s)
        for k in np.flatnonzero(bad):
            near = slice(max(k - 5, 0), k + 1)
            flagged = (tr["status"][near] != 0).any() or tr["trusting"][near].any()
            assert flagged, f"silent at tick {k}"
    assert survivors(la) == []


TREE21 = ROOT / "config" / "scenarios" / "s13b_k21_tree.yaml"


@pytest.mark.parametrize("hosting", [None, "1"])
def test_the_21_robot_tree_degrades_but_never_violates(tmp_path, scratch_env, hosting):
    """The default (robots packed into two agent processes per core) and one agent process per
    robot, next to the simulator, mocap bridge, operator, router and launcher on 2 cores,
    while the tree is pulled in (CM rows from h = -193) and the human drags its lower arm (from
    t = 5 s). One process per robot runs at a fraction of 50 Hz; packed, a block's last robot
    gets its commands late under load. Either may degrade, reported (STALLED, exit 4), and
    violates no counted row: before the shortfall price of the pipelined budget rows was
    1 / |h|, robots in the line gave up counted rows to pull uncounted ones in (12 to 66
    violating ticks per 20 s run, cm:4-5 down to -0.61); before a robot with no certifiable
    command relaxed its cut shares, the packed tree broke cm rows next to CPU hogs."""
    rec = tmp_path / "rec"
    extra = () if hosting is None else ("--agents-per-process", hosting)
    la = Launch(tmp_path, str(TREE21), "--method", "admm", "--duration", "10", "--record", str(rec),
                *extra, env=scratch_env)  # fmt: skip
    try:
        rc = la.wait(timeout=420.0)  # one per robot: 10 s of sim time ran at a quarter speed
    finally:
        la.kill_all()
    s = json.loads((rec / "summary.json").read_text())
    assert s["violations"] == 0, violation_report(s)
    assert s["schedule"] == "pipelined" and s["steps"] == 500
    from cbfmix.swarm.plan import agent_blocks

    want = agent_blocks(21, 1 if hosting == "1" else "auto")  # auto: 2 processes per core
    assert [tuple(b) for b in s["agent_processes"]] == want
    assert len(s["processes"]["agent"]) == len(want)
    if hosting is None and (os.cpu_count() or 1) <= 4:
        assert len(want) < 21, "packed by default on a small machine"
    assert rc in (0, 4), la.stderr()[-2000:]  # SAFE, or STALLED if it could not keep up
    assert survivors(la) == []


def test_killing_an_agent_of_a_pipelined_swarm_leaves_the_others_safe(
    tmp_path, scratch_env, launches
):
    rec = tmp_path / "rec"
    la = Launch(
        tmp_path, str(K5), "--method", "admm", "--duration", "8", "--record", str(rec),
        "--after-failure", "1.5", env=scratch_env,
    )  # fmt: skip
    launches.append(la)
    la.wait_for("running")
    time.sleep(1.5)
    victim = la.pids()["agent"][3]  # robot 4, a leaf of the star
    os.kill(victim, signal.SIGKILL)
    rc = la.wait()
    assert rc == 3, la.stderr()
    s = json.loads((rec / "summary.json").read_text())
    assert s["violations"] == 0, violation_report(s)
    tr = np.load(rec / "trace.npz")
    got = tr["cmd_received"]
    k_kill = int(np.flatnonzero(got[:, 3])[-1]) + 1
    assert got[k_kill:, [0, 1, 2, 4]].mean() > 0.5, "the other agents kept commanding"
    p4 = tr["p"][k_kill + 15 :, 3]
    assert np.abs(p4 - p4[0]).max() < 1e-9, "robot 4 kept moving without its agent"
    assert survivors(la) == []
