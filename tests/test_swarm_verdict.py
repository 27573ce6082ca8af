"""The launcher's verdict without processes: truth checks (UNTRUSTED), applied speeds from the
truth (violations), missing commands (STALLED) and the journal slices of the swarm record.

Payloads are fed to :class:`cbfmix.swarm.Collector` as its Zenoh callbacks would queue them.
"""

import math
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from cbfmix.protocol import Keys, encode
from cbfmix.record import Record, exit_code
from cbfmix.scenario import load_scenario
from cbfmix.swarm import Collector, Command, TruthCheck, build_record

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"
NONCE = "0123abcd"
FAR = "wall stamp far from the launcher's clock"


@pytest.fixture(scope="module")
def scn():
    return load_scenario(K5)


def truth(scn, seq: int, step: int, *, nonce=NONCE, applied=None, **over) -> bytes:
    n = scn.n
    fields = {
        "id": 0, "seq": seq, "stamp": step / scn.sim.rate_hz, "step": step,
        "p": [float(x) for x in np.asarray(scn.start).ravel()], "yaw": [0.0] * n, "extra": [],
        "applied": [0.0] * (2 * n) if applied is None else applied,
        "refused": {}, "wall": time.time(), "nonce": nonce,
    }  # fmt: skip
    fields.update(over)
    return encode("truth", **fields)


def feed(col: Collector, payload: bytes, source: str | None = "sim-zid", recv=None) -> None:
    col.q.append((col.keys.truth(), payload, time.time() if recv is None else recv, source))
    col.drain()


def test_the_simulators_truth_is_accepted_in_order(scn):
    col = Collector(Keys(), scn, nonce=NONCE)
    for seq in range(3):
        feed(col, truth(scn, seq, 0))  # before start: sim time stands at step 0
    for seq, step in ((3, 1), (4, 2), (6, 4)):  # seq 5 lost on the way: a gap is fine
        feed(col, truth(scn, seq, step))
    assert not col.data.untrusted and col.data.last_truth[0] == 4
    assert col.truth_check.source == "sim-zid"


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda s: truth(s, 9, 5, nonce="ffff"), "foreign nonce"),
        (lambda s: truth(s, 9, 5, nonce=None), "foreign nonce"),
        (lambda s: truth(s, 9, 5, id=3), "wrong sender id"),
        (lambda s: truth(s, 9, 5, stamp=math.nan), "malformed (bad field)"),
        (lambda s: truth(s, 9, 5, stamp=math.inf), "malformed (bad field)"),
        (lambda s: truth(s, 9, 5, stamp=7.3), "stamp mismatch"),
        (lambda s: truth(s, 9, -1, stamp=-1 / s.sim.rate_hz), "bad step"),
        (lambda s: truth(s, 9, 5, wall=math.nan), "bad wall stamp"),
        (
            lambda s: truth(s, 9, 5, wall=time.time() + 60),
            "wall stamp far from the launcher's clock",
        ),
        (
            lambda s: truth(s, 9, 5, wall=time.time() - 3600),
            "wall stamp far from the launcher's clock",
        ),
        (lambda s: truth(s, 2, 5), "sequence regress"),  # seq 2 again: a duplicate
        (lambda s: truth(s, 1, 5), "sequence regress"),
        (lambda s: truth(s, 9, 1), "step regress"),
        (lambda s: truth(s, 3, 10**12, stamp=10**12 / s.sim.rate_hz), "step jump"),
        (lambda s: truth(s, 9, 5, p=[0.0, 0.0]), "bad shape"),
        (lambda s: truth(s, 9, 5, applied=[0.0]), "bad applied"),
        (lambda s: msgpack.packb({"v": 1, "id": 0}), "malformed (missing field)"),
        (lambda s: b"\xc1garbage", "malformed (undecodable)"),
    ],
)
def test_truth_with_an_invalid_stamp_or_from_anyone_else_is_refused_and_untrusted(
    scn, mutate, reason
):
    col = Collector(Keys(), scn, nonce=NONCE)
    feed(col, truth(scn, 2, 2))
    before = col.data.last_truth
    feed(col, mutate(scn))
    assert dict(col.data.untrusted) == {reason: 1}
    assert col.data.last_truth is before  # refused: never used
    assert col.data.untrusted_first[0]["reason"] == reason
    feed(col, truth(scn, 10, 3))  # the simulator's next message is still accepted
    assert col.data.last_truth[0] == 3


def test_truth_from_a_second_zenoh_session_is_untrusted_even_with_the_right_nonce(scn):
    col = Collector(Keys(), scn, nonce=NONCE)
    feed(col, truth(scn, 0, 0), source="sim-zid")
    feed(col, truth(scn, 1, 1), source="forger-zid")
    assert dict(col.data.untrusted) == {"second source": 1}


def test_a_forger_that_outpaces_the_sequence_makes_the_real_truth_regress(scn):
    """With the nonce copied off the wire and a sequence number ahead of the simulator's, the
    forged message is accepted once, and every real message after it is refused."""
    col = Collector(Keys(), scn, nonce=NONCE)
    feed(col, truth(scn, 0, 0), source=None)
    feed(col, truth(scn, 1000, 1), source=None)  # forged: far ahead
    feed(col, truth(scn, 1, 1), source=None)  # the simulator's
    assert col.data.untrusted["sequence regress"] == 1


def test_a_clock_jump_is_not_taken_as_the_launchers_clock(scn):
    col = Collector(Keys(), scn, nonce=NONCE)
    feed(col, truth(scn, 0, 0))
    col.q.append((col.keys.clock(), encode("clock", id=0, seq=0, stamp=0.0, tick=10**12), 0.0))
    col.q.append((col.keys.clock(), encode("clock", id=0, seq=1, stamp=0.0, tick=0), 0.0))
    col.drain()
    assert col.data.clock_tick == 0 and col.data.refused["clock jump"] == 1


def _collect_run(scn, ticks: int, *, applied=None, skip=()) -> Collector:
    """A well-behaved run of ``ticks`` control ticks as the launcher would receive it."""
    col = Collector(Keys(), scn, nonce=NONCE)
    sub, n = scn.substeps, scn.n
    for step in range(ticks * sub):
        ap = applied(step) if applied is not None else None
        feed(col, truth(scn, step, step, applied=ap))
    for k in range(ticks):
        for rid in range(1, n + 1):
            if (rid, k) in skip:
                continue
            col.data.cmd[(rid, k)] = Command(0.0, 0.0, 0, 0.0, None)
    return col


def test_a_truth_speed_above_max_speed_is_a_violation(scn):
    ms = scn.safety.max_speed
    assert ms is not None
    sub, n = scn.substeps, scn.n

    def applied(step):
        a = [0.0] * (2 * n)
        if step == 3 * sub + 1:  # the step 3 * sub -> 3 * sub + 1: inside tick 3
            a[2 * 2 + 1] = -1.5 * ms  # robot 3, vy
        return a

    col = _collect_run(scn, 6, applied=applied)
    rec = build_record(scn, "admm", col.data, 6)
    s = rec.summary()
    assert s["speed_violations"] == 1 and s["speed_violated_robots"] == [3]
    assert s["violations"] == 1 and s["verdict"] == "VIOLATED" and exit_code(s) == 1
    assert rec.extra_arrays["speed"][3, 2] == pytest.approx(1.5 * ms)
    mf = rec.extra_arrays["moving_fraction"]  # robot 3 moved in one of tick 3's sim steps
    assert mf[3, 2] == pytest.approx(1 / sub) and mf[3, [0, 1, 3, 4]].tolist() == [0.0] * 4
    ok = build_record(scn, "admm", _collect_run(scn, 6).data, 6).summary()
    assert ok["verdict"] == "SAFE" and exit_code(ok) == 0


def test_agents_that_stop_commanding_make_the_run_stalled(scn):
    rate = scn.control.rate_hz
    T = int(3 * rate)
    frozen = {(2, k) for k in range(int(0.5 * rate), int(2.0 * rate))}  # 1.5 s, robot 2
    s = build_record(scn, "admm", _collect_run(scn, T, skip=frozen).data, T).summary()
    assert s["stall"]["stalled"] and s["stall"]["robots_over_gap"] == [2]
    assert s["verdict"] == "STALLED" and exit_code(s) == 4
    short = {(2, k) for k in range(10, 15)}  # a few missed ticks: reported, not a stall
    s = build_record(scn, "admm", _collect_run(scn, T, skip=short).data, T).summary()
    assert s["stall"]["uncommanded_robot_ticks"] == 5 and s["verdict"] == "SAFE"


def test_the_journal_slices_of_the_swarm_record_join_to_the_whole(scn):
    T = 12
    col = _collect_run(scn, T, skip={(1, 4)})
    whole = build_record(scn, "admm", col.data, T)
    parts = [build_record(scn, "admm", col.data, hi, start=lo) for lo, hi in ((0, 5), (5, 12))]
    joined = {k: np.concatenate([p.arrays()[k] for p in parts]) for k in whole.arrays()}
    for k, v in whole.arrays().items():
        np.testing.assert_array_equal(joined[k], v, err_msg=k)
    again = Record.from_arrays(whole.header(), joined).summary()
    assert again["stall"] == whole.summary()["stall"]


def test_truth_check_without_a_nonce_still_checks_order(scn):
    tc = TruthCheck(scn, None)
    m = msgpack.unpackb(truth(scn, 5, 5, nonce="anything"))
    assert tc.check(m, time.time(), None) is None
    assert tc.check(m, time.time(), None) == "sequence regress"


def test_the_swarm_summary_reports_a_human_who_left():
    from cbfmix.swarm import format_swarm

    base = {"processes": {"router": 1, "agent": [2]}, "steps": 10}
    assert "left" not in format_swarm({**base, "human": {"left": False}})
    out = format_swarm({**base, "human": {"left": True, "left_after_s": 1.25, "last_t": 1.2}})
    assert "human operator left after 1.2 s (last command at t = 1.20 s); not a failure" in out


def test_drain_returns_while_messages_keep_arriving(scn):
    """Traffic faster than the decoding: drain decodes what was queued when it was called and
    returns, so the launcher's loop gets back to its stall and end-of-run checks (it used to
    drain until the queue was empty, and sat there for 400 s on the overloaded 21-robot tree)."""
    col = Collector(Keys(), scn, nonce=NONCE)
    parse = col.keys.parse
    arrivals = iter(range(1, 10**6))

    def parse_and_receive(key):  # every decode, another truth message arrives
        col.q.append((col.keys.truth(), truth(scn, next(arrivals), 0), time.time(), "sim-zid"))
        return parse(key)

    col.keys.parse = parse_and_receive
    for k in range(5):
        col.q.append((col.keys.truth(), truth(scn, 0, 0) if k == 0 else b"junk", time.time(), "s"))
    assert col.drain() == 5
    assert len(col.q) == 5  # the ones that came in meanwhile wait for the next call


def test_a_reports_garbled_optional_numbers_are_ignored_not_recorded(scn):
    """A telemetry message valid in its required fields but with absurd optional ones (an
    infinite delivery time, a string compute time, a non-bool trusting): the record is built,
    those fields are ignored, nothing else changes."""
    col = _collect_run(scn, 3)
    bad = encode(
        "telemetry", id=2, seq=99, stamp=1 / scn.control.rate_hz, tick=1, status=0,
        iterations=1, step_us=150.0, u=[0.1, 0.0], u_ref=[0.1, 0.0], h={}, dropped={},
        pose_lag_us=float("inf"), pose_age_us=True, compute_us="slow", trusting="yes",
    )  # fmt: skip
    col.q.append((col.keys.telemetry(2), bad, time.time()))
    col.drain()
    tel = col.data.tel[(2, 1)]
    assert (tel.pose_lag_us, tel.pose_age_us, tel.compute_us, tel.trusting) == (
        None, None, None, False
    )  # fmt: skip
    rec = build_record(scn, "admm", col.data, 3)
    assert not rec.extra_arrays["trusting"].any() and np.isnan(rec.extra_arrays["compute_us"][1, 1])
    assert rec.summary()["verdict"] == "SAFE"
