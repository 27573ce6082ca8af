"""The agent node's own CPU per robot and tick, in process: no Zenoh, no other process.

    python benchmarks/bench_node.py                          # k5_huil and the 21-robot tree
    python benchmarks/bench_node.py --against ../old-checkout # the same, side by side with it

Every robot's :class:`agent.node.AgentNode` (pipelined ADMM, the swarm's default) is fed the
frames and human commands of a seeded ``cbfmix simulate`` run and the other nodes' messages
through an in-memory router, exactly the payloads it would get over Zenoh (its commands must
equal the simulated run's: ``max |du|``, 0 when nothing is late); the thread CPU
time of its ``ingest`` (decode, validate, store) and ``poll`` (the tick: solver, outbox,
telemetry) calls is summed. ``solver`` is the part inside the solver's own step. What this
leaves out, and ``bench_swarm.py``'s CPU column has, is the transport: Zenoh's puts, receive
threads and wake-ups.

``--against DIR`` measures another checkout of the repository the same way, alternating
rounds with this one (this machine's speed drifts by up to 2x within an hour, so only
alternated numbers compare); the table gives both and their ratio. Each cell is the median
over ``--rounds`` rounds of ``--ticks`` ticks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {"k5_huil": "K5 HuIL", "s13b_k21_tree": "21-robot tree (S13b)"}


def measure(root: Path, scenario: str, ticks: int) -> dict:
    """One round, in this process, of the checkout at ``root`` (already first on sys.path)."""
    import numpy as np
    import zenoh

    from agent.node import AgentNode
    from cbfmix.protocol import Keys, decode, encode
    from cbfmix.scenario import load_scenario
    from cbfmix.simulate import simulate

    scn = load_scenario(root / "config" / "scenarios" / f"{scenario}.yaml")
    rate = scn.control.rate_hz
    ref = simulate(scn, method="admm", duration=ticks / rate, schedule="pipelined", progress=False)
    nodes = [AgentNode(scn, i + 1, method="admm", schedule="pipelined") for i in range(scn.n)]
    keys = Keys()
    subs = [[zenoh.KeyExpr(e) for e in n.subscriptions()] for n in nodes]
    spent = {"node": 0.0, "solver": 0.0}
    worst = 0.0  # largest |command - simulate's| (the harness's check: it runs the real thing)
    clock = time.thread_time

    for n in nodes:  # time the solver's own step inside the node's poll
        step = n.solver.step

        def timed(*a, _step=step, **k):
            t = clock()
            try:
                return _step(*a, **k)
            finally:
                spent["solver"] += clock() - t

        n.solver.step = timed

    def send(key: str, payload: bytes, now: float) -> None:
        ke = zenoh.KeyExpr(key)
        for n, ss in zip(nodes, subs, strict=True):
            if any(e.intersects(ke) for e in ss):
                t = clock()
                n.ingest(key, payload, now)
                spent["node"] += clock() - t

    human = next((n.rid for n in nodes if n.view.is_human), None)
    now = 0.0
    for k in range(ticks):
        p = ref.p[k]
        if human is not None:
            uh = ref.human[k] if ref.human is not None else np.zeros(2)
            payload = encode("human", id=human, seq=k, stamp=k / rate, vx=float(uh[0]),
                             vy=float(uh[1]))  # fmt: skip
            send(keys.human(human), payload, now)
        frame = encode(
            "frame", id=0, seq=k, stamp=k / rate, tick=k, pose_stamp=k / rate,
            robots=list(range(1, scn.n + 1)), x=[float(x) for x in p[:, 0]],
            y=[float(y) for y in p[:, 1]], yaw=[0.0] * scn.n, extra=[],
        )  # fmt: skip
        send(keys.frame(), frame, now)
        done: set[int] = set()
        for _ in range(10_000):  # poll until every robot has its command of tick k
            progressed = False
            for n in nodes:
                t = clock()
                out = n.poll(now)
                spent["node"] += clock() - t
                if out is None:
                    continue
                progressed = True
                for key, payload in out:
                    if key.endswith("/cmd"):
                        done.add(n.rid)
                        c, u = decode("cmd", payload), ref.u[k][n.rid - 1]
                        worst = max(worst, abs(c["vx"] - u[0]), abs(c["vy"] - u[1]))
                    send(key, payload, now)
            if len(done) == scn.n:
                break
            if not progressed:
                now += 1e-4
        else:
            raise RuntimeError(f"{scenario}: tick {k} never completed")
        now = (k + 1) / rate
    per = ticks * scn.n
    return {
        "n": scn.n,
        "node_ms": 1e3 * spent["node"] / per,
        "solver_ms": 1e3 * spent["solver"] / per,
        "max_du": worst,
    }


def _child(root: Path, scenario: str, ticks: int) -> dict:
    """A round in a fresh interpreter with ``root`` first on sys.path."""
    code = (
        "import json,sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]);"
        "sys.path.insert(0, sys.argv[4]); import bench_node as b;"
        "print(json.dumps(b.measure(Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]))))"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", code, str(root), scenario, str(ticks), str(ROOT / "benchmarks")],
        capture_output=True, text=True, check=True, cwd=str(root), env=env,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--scenarios", nargs="+", choices=list(SCENARIOS), default=list(SCENARIOS))
    ap.add_argument("--against", type=Path, default=None, help="another checkout, alternated")
    args = ap.parse_args(argv)
    if args.ticks < 1 or args.rounds < 1:
        ap.error("--ticks and --rounds must be at least 1")
    if args.against is not None and not (args.against / "agent" / "node.py").is_file():
        ap.error(f"--against {args.against}: not a checkout of this repository")
    roots = {"this": ROOT} | ({"against": args.against.resolve()} if args.against else {})
    print(f"# node CPU per robot-tick ({platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}, load {os.getloadavg()[0]:.1f}); {args.rounds} rounds x "
          f"{args.ticks} ticks, median; pipelined ADMM, lossless, no Zenoh")  # fmt: skip
    head = "| scenario | N | node [ms] | of which solver [ms] | max abs du [m/s] |"
    if args.against:
        head += " against: node [ms] | of which solver [ms] | node ratio |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for scn in args.scenarios:
        got: dict[str, list[dict]] = {k: [] for k in roots}
        for r in range(args.rounds):
            for name, root in roots.items():
                got[name].append(_child(root, scn, args.ticks))
                ms = got[name][-1]["node_ms"]
                print(f"  {scn} round {r + 1}/{args.rounds} {name}: node {ms:.3f} ms",
                      file=sys.stderr, flush=True)  # fmt: skip
        med = {k: {f: statistics.median(x[f] for x in v) for f in ("node_ms", "solver_ms")}
               for k, v in got.items()}  # fmt: skip
        du = max(x["max_du"] for x in got["this"])
        line = (f"| {SCENARIOS[scn]} | {got['this'][0]['n']} | {med['this']['node_ms']:.3f} | "
                f"{med['this']['solver_ms']:.3f} | {du:.1e} |")  # fmt: skip
        if args.against:
            a = med["against"]
            line += (f" {a['node_ms']:.3f} | {a['solver_ms']:.3f} | "
                     f"{med['this']['node_ms'] / a['node_ms']:.2f} |")  # fmt: skip
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
