"""The transport floor: what the swarm's message rounds cost on this machine with no solver at all.

    python benchmarks/bench_transport_floor.py          # k5 star and 21-robot tree, E = 1 and 14
    python benchmarks/bench_transport_floor.py --quick  # k5 only, shorter

N processes, one per robot, talk over Zenoh exactly as the agents do (``cbfmix.transport``
peer sessions on 127.0.0.1 with a router hub, gossip on, multicast off; publishers as in
``cbfmix.agent.main``: express, BLOCK, INTERACTIVE_HIGH; inline callbacks; GIL switch interval
0.5 ms). Every 20 ms (50 Hz) each process runs E *exchanges*: it publishes one 64-byte message
to each graph neighbour and waits until it has one from each of them (deadline: the rest of
the period), then starts the next exchange. No solver, no msgpack schema, no validation.

E = 14 is what one tick of ``cbfmix swarm --method admm --iterations 5`` with certification
exchanges (the state, begin, 10 rounds, 2 closings); E = 1 is a state exchange alone.
Per row: ``tick`` (first publication to the last message of the last exchange, p50 / p99 over
all processes' ticks), ``exchange`` p50, the share of ticks that missed their 20 ms, and CPU
per process (CPU time / wall time). This is the baseline the swarm table is compared to: a
tick of the real agents cannot be shorter than the floor for the same graph and E.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.02
PAYLOAD = b"x" * 64


def graphs() -> dict[str, list[tuple[int, int]]]:
    sys.path.insert(0, str(ROOT))
    from cbfmix.scenario import load_scenario

    out = {}
    for name, f in (("k5", "k5_huil.yaml"), ("tree21", "s13b_k21_tree.yaml")):
        scn = load_scenario(ROOT / "config" / "scenarios" / f)
        out[name] = [(int(a) + 1, int(b) + 1) for a, b in scn.edges]  # 1-based ids
    return out


def child(i: int, nbrs: list[int], port: int, exchanges: int, ticks: int, t_start: float) -> None:
    import zenoh

    from cbfmix import transport

    sys.setswitchinterval(0.0005)
    cfg = transport.make_config(
        mode="peer", listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]
    )
    cond = threading.Condition()
    got: dict[tuple[int, int], int] = {}

    def cb(sample) -> None:
        parts = str(sample.key_expr).split("/")
        key = (int(parts[3]), int(parts[4]))
        with cond:
            got[key] = got.get(key, 0) + 1
            cond.notify()

    with zenoh.open(cfg) as s:
        s.declare_subscriber(f"floor/to/{i}/**", zenoh.handlers.Callback(cb, indirect=False))
        time.sleep(max(0.0, t_start - time.time() - 0.5))
        ticks_ms, ex_ms, missed = [], [], 0
        cpu0, w0 = time.process_time(), time.monotonic()
        for k in range(ticks):
            t_due = t_start + k * PERIOD
            while time.time() < t_due:
                time.sleep(0.0002)
            t0 = time.monotonic()
            dl = t0 + PERIOD
            late = False
            for e in range(exchanges):
                te = time.monotonic()
                for j in nbrs:
                    s.put(
                        f"floor/to/{j}/{k}/{e}/{i}", PAYLOAD, express=True,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.INTERACTIVE_HIGH,
                    )  # fmt: skip
                with cond:
                    while got.get((k, e), 0) < len(nbrs):
                        rem = dl - time.monotonic()
                        if rem <= 0:
                            late = True
                            break
                        cond.wait(rem)
                ex_ms.append(1e3 * (time.monotonic() - te))
                if late:
                    break
            ticks_ms.append(1e3 * (time.monotonic() - t0))
            missed += int(late)
            with cond:
                for key in [key for key in got if key[0] < k]:
                    del got[key]
        cpu = 100.0 * (time.process_time() - cpu0) / (time.monotonic() - w0)
        time.sleep(0.3)  # let the others finish their last exchange
    print(json.dumps({"ticks_ms": ticks_ms, "ex_ms": ex_ms, "missed": missed, "cpu": cpu}))


def run_case(name: str, edges, exchanges: int, seconds: float) -> dict:
    import zenoh

    from cbfmix import transport

    n = max(max(e) for e in edges)
    nbrs = {i: [] for i in range(1, n + 1)}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    so = socket.socket()
    so.bind(("127.0.0.1", 0))
    port = so.getsockname()[1]
    so.close()
    ticks = int(seconds / PERIOD)
    with zenoh.open(
        transport.make_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    ):
        t_start = time.time() + 2.0 + 0.05 * n
        procs = [
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--child",
                    str(i),
                    ",".join(map(str, nbrs[i])),
                    str(port),
                    str(exchanges),
                    str(ticks),
                    repr(t_start),
                ],
                stdout=subprocess.PIPE,
                text=True,
                cwd=ROOT,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
            )  # fmt: skip
            for i in range(1, n + 1)
        ]
        outs = [json.loads(p.communicate(timeout=120)[0].strip().splitlines()[-1]) for p in procs]
    import numpy as np

    tk = np.concatenate([o["ticks_ms"] for o in outs])
    ex = np.concatenate([o["ex_ms"] for o in outs])
    return {
        "case": name, "n": n, "exchanges": exchanges,
        "tick_p50": float(np.percentile(tk, 50)), "tick_p99": float(np.percentile(tk, 99)),
        "ex_p50": float(np.percentile(ex, 50)),
        "missed": sum(o["missed"] for o in outs) / (n * ticks),
        "cpu": float(np.mean([o["cpu"] for o in outs])), "cpu_max": max(o["cpu"] for o in outs),
    }  # fmt: skip


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        a = sys.argv[2:]
        child(int(a[0]), [int(x) for x in a[1].split(",") if x], int(a[2]), int(a[3]),
              int(a[4]), float(a[5]))  # fmt: skip
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="k5 only, 4 s per run")
    p.add_argument("--seconds", type=float, default=None, help="wall seconds per run (default 8)")
    args = p.parse_args(argv)
    seconds = args.seconds or (4.0 if args.quick else 8.0)
    g = graphs()
    cases = ["k5"] if args.quick else ["k5", "tree21"]
    load = os.getloadavg()
    print(
        f"# transport floor ({platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, load {load[0]:.2f}); {seconds:.0f} s per run, 50 Hz"
    )
    print(
        "| graph | N | exchanges | tick p50 / p99 [ms] | exchange p50 [ms] | ticks over 20 ms "
        "| CPU per process mean (max) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in cases:
        for e in (1, 14):
            r = run_case(name, g[name], e, seconds)
            print(
                f"| {name} | {r['n']} | {e} | {r['tick_p50']:.2f} / {r['tick_p99']:.1f} | "
                f"{r['ex_p50']:.2f} | {100 * r['missed']:.0f} % | "
                f"{r['cpu']:.0f} % ({r['cpu_max']:.0f} %) |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
