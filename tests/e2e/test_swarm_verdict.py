"""End to end: the swarm's verdict can be trusted, and its record survives a killed launcher.

Three short runs of ``cbfmix swarm`` (the process tree of tests/e2e/test_swarm.py, same
teardown): a SIGKILLed launcher leaves a partial record that loads and plots; forged truth
makes the run UNTRUSTED (exit 5); a frozen agent makes it STALLED (exit 4) while the operator
leaving is reported, not a failure. Assertions are about behaviour, never about timing.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.e2e.test_swarm import K5, Launch, survivors

pytest.importorskip("psutil")


def _summary_steps(rec) -> int:
    try:
        return int(json.loads((rec / "summary.json").read_text()).get("steps", 0))
    except (OSError, ValueError):
        return 0


def test_a_sigkilled_swarm_launcher_leaves_a_plottable_partial_record(
    tmp_path, scratch_env, launches
):
    from cbfmix.record import load_record

    rec = tmp_path / "rec"
    la = Launch(
        tmp_path, str(K5), "--duration", "30", "--record", str(rec),
        "--log-dir", str(tmp_path / "logs"), env=scratch_env,
    )  # fmt: skip
    launches.append(la)
    la.wait_for("running")
    end = time.monotonic() + 120
    while _summary_steps(rec) < 25:  # the journal holds half a second of ticks
        assert la.proc.poll() is None and time.monotonic() < end, la.stderr()
        time.sleep(0.05)
    steps_seen = _summary_steps(rec)
    os.kill(la.proc.pid, signal.SIGKILL)
    la.proc.wait(10)
    got = load_record(rec)
    s = got.summary
    assert got.partial and s["partial"] is True and s["verdict"] in ("SAFE", "VIOLATED"), s
    assert s["untrusted_truth"] == {} and s["stopped"] == "running"
    t = got.trace["t"]
    assert len(t) >= steps_seen >= 25 and t[0] == 0.0 and (np.diff(t) > 0).all()
    assert got.trace["cmd_received"].shape == (len(t), 5)
    assert got.trace["cmd_received"].mean() > 0.5  # the agents were commanding
    r = subprocess.run(
        [sys.executable, "-m", "cbfmix", "plot", str(rec)], capture_output=True, text=True,
        timeout=120, env=scratch_env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (rec / "trajectories.png").stat().st_size > 0
    la.kill_all()  # the children stop by themselves (test_swarm.py); make sure of it


def test_forged_truth_makes_the_swarm_untrusted_with_exit_5(tmp_path, scratch_env, launches):
    """Without authentication (--insecure) anyone can publish on sim/truth: a message with
    another nonce and one with a NaN stamp must be refused, and the verdict UNTRUSTED."""
    import zenoh

    from cbfmix import transport
    from cbfmix.protocol import Keys, encode

    rec = tmp_path / "rec"
    la = Launch(
        tmp_path, str(K5), "--insecure", "--duration", "4", "--record", str(rec),
        env=scratch_env,
    )  # fmt: skip
    launches.append(la)
    la.wait_for("running")
    m = re.search(r"started \d+ processes on (tcp/127\.0\.0\.1:\d+)", la.stderr())
    assert m, la.stderr()
    conf = transport.make_config(mode="client", connect=[m.group(1)])
    forged = {
        "id": 0, "seq": 10**9, "stamp": 0.5, "step": 25, "p": [7.3, 0.0] * 5, "yaw": [0.0] * 5,
        "extra": [], "applied": [0.0] * 10, "refused": {}, "wall": time.time(),
    }  # fmt: skip
    with transport.open_session(conf) as session:
        pub = session.declare_publisher(
            Keys().truth(), congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(0.5)  # the declaration reaches the launcher
        pub.put(encode("truth", **{**forged, "nonce": "not-the-run-nonce"}))
        pub.put(encode("truth", **{**forged, "stamp": math.nan, "nonce": ""}))
        time.sleep(0.5)
    rc = la.wait()
    s = json.loads((rec / "summary.json").read_text())
    assert s["verdict"] == "UNTRUSTED" and rc == 5, (rc, la.stderr(), s.get("untrusted_truth"))
    ut = s["untrusted_truth"]
    assert ut.get("foreign nonce", 0) >= 1 and ut.get("malformed (bad field)", 0) >= 1, ut
    assert "UNTRUSTED truth" in la.stdout()
    assert survivors(la) == []


def test_a_frozen_agent_makes_the_run_stalled_and_the_operator_leaving_is_only_reported(
    tmp_path, scratch_env, launches
):
    rec = tmp_path / "rec"
    la = Launch(tmp_path, str(K5), "--duration", "5", "--record", str(rec), env=scratch_env)
    launches.append(la)
    la.wait_for("running")
    time.sleep(0.5)
    pids = la.pids()
    os.kill(pids["operator"], signal.SIGTERM)  # the human leaves
    victim = pids["agent"][3]  # robot 4: frozen (alive, never commands again)
    os.kill(victim, signal.SIGSTOP)
    try:
        rc = la.wait()
    finally:
        try:
            os.kill(victim, signal.SIGCONT)
        except ProcessLookupError:
            pass
    s = json.loads((rec / "summary.json").read_text())
    assert s["failure"] is None, s["failure"]  # neither is a process failure
    assert s["human"]["left"] is True, s["human"]
    st = s["stall"]
    assert st["stalled"] and 4 in st["robots_over_gap"], st
    assert s["verdict"] in ("STALLED", "VIOLATED"), s["verdict"]
    assert rc == (4 if s["verdict"] == "STALLED" else 1), la.stderr()
    assert "STALLED" in la.stdout() and "the operator left" in la.stderr()
    assert survivors(la) == []
