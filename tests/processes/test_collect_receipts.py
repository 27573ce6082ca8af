"""The launcher's command receipts: Zenoh's timestamp at the command's arrival, not the time
its loop drains the ring (up to a loop later), and a count of the commands it had to time so."""

import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from cbfmix import transport  # noqa: E402
from cbfmix.protocol import Keys, encode  # noqa: E402
from cbfmix.scenario import load_scenario  # noqa: E402
from cbfmix.swarm import Collector  # noqa: E402
from tests.processes.conftest import WAIT, connect_cfg, wait_until  # noqa: E402

K5 = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "k5_huil.yaml"
HOLD = 0.2  # [s] the commands wait in the ring this long before the drain


def _cmd(rid: int, tick: int) -> bytes:
    return encode("cmd", id=rid, seq=tick, stamp=tick / 50, tick=tick, vx=0.0, vy=0.0, wz=0.0,
                  status=0, pose_wall=time.time())  # fmt: skip


@pytest.mark.parametrize("stamps", [False, True], ids=["agent-unstamped", "agent-stamps"])
def test_a_command_is_timed_at_its_arrival_unless_its_publisher_stamped_it(zenoh_hub, stamps):
    scn = load_scenario(K5)
    col = Collector(Keys(), scn)
    col.subscribe(zenoh_hub.session)
    cfg = connect_cfg(zenoh_hub.endpoint)
    cfg.insert_json5("timestamping/enabled", "true" if stamps else "false")  # agent/main.py: off
    agent = transport.track(zenoh.open(cfg))
    try:
        pub = agent.declare_publisher(Keys().cmd(2))
        assert wait_until(lambda: pub.matching_status.matching, WAIT)
        sent = []
        for tick in range(5):
            sent.append(time.time())
            pub.put(_cmd(2, tick))
        time.sleep(HOLD)
        drained = time.time()
        col.drain()
        got = [col.data.cmd.get((2, t)) for t in range(5)]
        assert all(c is not None for c in got), "a command did not arrive"
        recv = [c.recv for c in got]
        if stamps:  # stamped by its publisher: timed at the drain instead, and counted
            assert col.data.cmd_unstamped == 5 and min(recv) >= drained
        else:  # stamped by the launcher's session as it arrived
            assert col.data.cmd_unstamped == 0
            assert all(t0 <= r < t0 + HOLD / 2 for t0, r in zip(sent, recv, strict=True)), (
                recv,
                sent,
            )
    finally:
        for sub in col.subs:
            sub.undeclare()
        transport.close(agent)
