"""The transport floor: what the swarm's message rounds cost on this machine with no solver at all.

    python benchmarks/bench_transport_floor.py          # k5 star and 21-robot tree, E = 1 and 14
    python benchmarks/bench_transport_floor.py --quick  # k5 only, shorter runs

N processes, one per robot, run E *exchanges* every 20 ms (50 Hz): each publishes its data for
every graph neighbour and waits until it holds the data of each neighbour (deadline: the end of
the period), then starts the next exchange. No solver, no msgpack schema, no validation. E = 14
is one tick of ``cbfmix swarm --method admm --iterations 5`` with certification (the state,
begin, 10 rounds, 2 closings); E = 1 is a state exchange alone.

Variants, side by side in one run (every session on 127.0.0.1, multicast scouting off):

- ``old-floor``: the previous floor: ``session.put`` on a fresh key per neighbour and message,
  inline Python callbacks + a ``threading.Condition``, default transport, peers meshed by gossip
  through a router hub.
- ``old-agent``: what ``agent/main.py`` did before: one declared publisher per neighbour
  (express, BLOCK, INTERACTIVE_HIGH), inline callbacks + Condition, default transport, gossip mesh.
- ``new-mesh``: (a) one declared publisher per process carrying every neighbour's data in one
  publication (key ``floor/{i}/to/{d1}/.../{dk}``), (b) one ``FifoChannel`` subscriber
  (``floor/*/to/**/{i}/**``) drained by blocking ``recv()`` on the loop thread, woken at the
  deadline by a timer thread's session-local put on a key the channel matches, (c)
  ``transport/unicast/lowlatency`` true, QoS off, the processes' ``ZENOH_RUNTIME``; gossip mesh
  (with the low-latency transport, gossip sometimes leaves a pair of peers badly linked for good:
  their messages are lost, or a BLOCK put hangs; the ``delivered`` column and "stuck" show it;
  ``cbfmix.transport`` therefore never combines the two).
- ``new-nbrs``: the same, gossip off, each peer linked to its graph neighbours (and the router).
- ``new-client``: the same, every process a client of the router (router also lowlatency).
- ``new-nbrs-tls``, ``new-client-tls``: ``new-nbrs`` and ``new-client`` secured as
  ``cbfmix swarm`` secures them (cbfmix.security): ``tls/`` links with mutual TLS (a per-run
  CA, one certificate per process) and, in every process and the router, Zenoh's access
  control, default deny, each process granted its own publication and its inbox.

The ``pipe-*`` variants run the pattern of the pipelined schedule (``cbfmix swarm``'s default), on
``new-nbrs``'s transport: the router also plays the mocap bridge and publishes one frame per
tick; each process waits for the frame, publishes one message to its graph neighbours at once
and waits for nothing else (a tick uses the messages of earlier ticks). Its ``tick`` is the
frame's publication to the process's own publication, the floor of the agents'
pose-to-command latency. ``pipe-wake`` forwards the frame into the one inbox channel, so the
neighbours' messages wake the loop as they come (``agent/main.py`` before the quiet inbox);
``pipe-quiet`` blocks on a channel of the frames only (an inline callback forwards each frame
into it) and reads the messages from a second one when the frame comes; ``pipe-direct`` is the
same with the channel subscribed to the frame key itself, nothing forwarded, as the pipelined
agents do (``ZenohAgent.quiet_inbox``).
``pipe-quiet-tls`` is ``pipe-quiet`` secured as ``new-nbrs-tls``; ``pipe-quiet-qos`` and
``pipe-quiet-qos-tls`` the same on Zenoh's default unicast transport (QoS on, no low-latency
mode: a put hands its message to Zenoh's transmit task instead of writing it on the caller's
thread).

Per row: ``tick`` (first publication to the last message of the last exchange, p50 / p99 over all
processes' ticks), ``exchange`` p50, the share of ticks that missed their 20 ms, CPU per process
(CPU time / wall time, mean and max) and CPU per delivered message (all processes' and the
router's CPU time divided by the neighbour messages delivered). A tick of the real agents cannot
be shorter than the floor of their transport for the same graph and E.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.02
DATA = b"x" * 64  # one neighbour's data per exchange
HEAD = struct.Struct("<iii")  # tick, exchange, source (new variants' payload header)
VARIANTS = ("old-floor", "old-agent", "new-mesh", "new-nbrs", "new-nbrs-tls", "new-client",
            "new-client-tls")  # fmt: skip
# the pipelined pattern (one frame a tick); "-qos": Zenoh's default transport (QoS on, no
# low-latency mode), "-tls": secured as cbfmix swarm secures its links
PIPE_VARIANTS = ("pipe-wake", "pipe-quiet", "pipe-direct", "pipe-inline", "pipe-quiet-qos",
                 "pipe-quiet-tls", "pipe-quiet-qos-tls")  # fmt: skip
FRAME = struct.Struct("<id")  # tick, the frame's publication time (CLOCK_MONOTONIC)


def graphs() -> dict[str, list[tuple[int, int]]]:
    sys.path.insert(0, str(ROOT))
    from cbfmix.scenario import load_scenario

    out = {}
    for name, f in (("k5", "k5_huil.yaml"), ("tree21", "s13b_k21_tree.yaml")):
        scn = load_scenario(ROOT / "config" / "scenarios" / f)
        out[name] = [(int(a) + 1, int(b) + 1) for a, b in scn.edges]  # 1-based ids
    return out


def config(variant: str, *, mode: str, listen: list[str], connect: list[str], a=None, role=""):
    import zenoh

    qos = variant.startswith("pipe") and "-qos" in variant
    if variant.startswith("pipe"):  # the pipelined pattern runs on new-nbrs's transport
        variant = "new-nbrs-tls" if variant.endswith("-tls") else "new-nbrs"

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    if mode != "client":
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", json.dumps(not variant.startswith("new-nbrs")))
    c.insert_json5("transport/link/tx/lease", "1000")
    if variant.startswith("new") and not qos:
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    if variant.endswith("-tls"):  # the run's identities and, at the router, its policy
        from cbfmix import security

        ident = security.Identity(role, Path(a["secdir"]) / role)
        security.apply(c, ident, acl=_floor_acl(a))  # every process enforces it
    return c


def _scheme(variant: str) -> str:
    return "tls" if variant.endswith("-tls") else "tcp"


def _floor_acl(a: dict) -> dict:
    """Default deny; process i publishes ``floor/{i}/**`` and reads its inbox; the router
    forwards (as in cbfmix.security.grants)."""
    from cbfmix.security import Grant, acl_from_grants

    grants = {  # the inbox, and the frames of the pipelined pattern
        f"agent-{i}": Grant(publish=(f"floor/{i}/**",),
                            subscribe=(f"floor/*/to/**/{i}/**", "floor/frame"))
        for i in map(int, a["ports"])
    }  # fmt: skip
    grants["router"] = Grant(publish=("floor/**",), subscribe=("floor/**",))
    return acl_from_grants(grants, "floor")


def _wait_tick(t_due: float) -> None:
    while True:
        rem = t_due - time.time()
        if rem <= 0:
            return
        time.sleep(min(rem, 0.002) if rem > 0.0005 else 0.0001)


def child(a: dict) -> None:
    import faulthandler

    import zenoh

    # a stuck child says where (stderr) and exits instead of holding the run
    limit = a["t_start"] - time.time() + a["ticks"] * PERIOD + 10
    faulthandler.dump_traceback_later(limit, exit=True)

    sys.setswitchinterval(0.0005)
    i, nbrs, variant = a["i"], a["nbrs"], a["variant"]
    router = f"{_scheme(variant)}/127.0.0.1:{a['router']}"
    if variant.startswith("pipe"):
        return pipe_child(a)
    if variant.startswith("new-client"):
        cfg = config(variant, mode="client", listen=[], connect=[router], a=a, role=f"agent-{i}")
    elif variant.startswith("new-nbrs"):  # one link per edge: the larger id connects to the smaller
        sch = _scheme(variant)
        conn = [router] + [f"{sch}/127.0.0.1:{a['ports'][str(j)]}" for j in nbrs if j < i]
        cfg = config(variant, mode="peer", listen=[f"{sch}/127.0.0.1:{a['ports'][str(i)]}"],
                     connect=conn, a=a, role=f"agent-{i}")  # fmt: skip
    else:
        cfg = config(variant, mode="peer", listen=["tcp/127.0.0.1:0"], connect=[router])
    ticks, exchanges, t_start = a["ticks"], a["exchanges"], a["t_start"]
    deg = len(nbrs)
    got: dict[tuple[int, int], int] = {}
    ticks_ms, ex_ms, missed, delivered, dup = [], [], 0, 0, 0
    with zenoh.open(cfg) as s:
        if variant.startswith("old"):
            cond = threading.Condition()

            def cb(sample) -> None:
                parts = str(sample.key_expr).split("/")
                key = (int(parts[-2]), int(parts[-1])) if variant == "old-floor" else None
                if key is None:
                    k, e, _ = HEAD.unpack_from(sample.payload.to_bytes())
                    key = (k, e)
                with cond:
                    got[key] = got.get(key, 0) + 1
                    cond.notify()

            if variant == "old-floor":
                s.declare_subscriber(
                    f"floor/to/{i}/**", zenoh.handlers.Callback(cb, indirect=False)
                )
            else:
                s.declare_subscriber(f"floor/*/to/{i}", zenoh.handlers.Callback(cb, indirect=False))
                pubs = [
                    s.declare_publisher(
                        f"floor/{i}/to/{j}",
                        express=True,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.INTERACTIVE_HIGH,
                    )  # fmt: skip
                    for j in nbrs
                ]
        else:
            sub = s.declare_subscriber(f"floor/*/to/**/{i}/**", zenoh.handlers.FifoChannel(4096))
            pub = s.declare_publisher(
                f"floor/{i}/to/" + "/".join(map(str, sorted(nbrs))), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )  # fmt: skip
            wake = s.declare_publisher(
                f"floor/{i}/to/{i}/wake", allowed_destination=zenoh.Locality.SESSION_LOCAL
            )

            def timer() -> None:  # wakes the loop at each tick's deadline (recv has no timeout)
                for k in range(ticks):
                    _wait_tick(t_start + (k + 1) * PERIOD)
                    wake.put(HEAD.pack(k, -1, i))

        _wait_tick(t_start - 0.5)
        if variant.startswith("new"):
            threading.Thread(target=timer, daemon=True).start()
        cpu0, w0 = time.process_time(), time.monotonic()
        woken = -1  # newest tick whose deadline wake the loop has seen
        for k in range(ticks):
            _wait_tick(t_start + k * PERIOD)
            t0 = time.monotonic()
            dl = t0 + PERIOD
            late = False
            for e in range(exchanges):
                te = time.monotonic()
                if variant == "old-floor":
                    for j in nbrs:
                        s.put(
                            f"floor/to/{j}/{i}/{k}/{e}", DATA, express=True,
                            congestion_control=zenoh.CongestionControl.BLOCK,
                            priority=zenoh.Priority.INTERACTIVE_HIGH,
                        )  # fmt: skip
                elif variant == "old-agent":
                    for p in pubs:
                        p.put(HEAD.pack(k, e, i) + DATA)
                else:
                    pub.put(HEAD.pack(k, e, i) + DATA * deg)
                if variant.startswith("old"):
                    with cond:
                        while got.get((k, e), 0) < deg:
                            rem = dl - time.monotonic()
                            if rem <= 0:
                                late = True
                                break
                            cond.wait(rem)
                else:
                    while got.get((k, e), 0) < deg:
                        if woken >= k:  # this tick's deadline has passed
                            late = True
                            break
                        smp = sub.recv()
                        kk, ee, src = HEAD.unpack_from(smp.payload.to_bytes())
                        if ee < 0:  # the timer's wake for tick kk
                            woken = max(woken, kk)
                            continue
                        got[(kk, ee)] = got.get((kk, ee), 0) + 1
                ex_ms.append(1e3 * (time.monotonic() - te))
                if late:
                    break
            ticks_ms.append(1e3 * (time.monotonic() - t0))
            missed += int(late)
            if variant.startswith("old"):
                cond.acquire()
            for key in [key for key in got if key[0] <= k]:
                c = got.pop(key)
                delivered += min(c, deg)
                dup += max(0, c - deg)
            if variant.startswith("old"):
                cond.release()
        cpu_s = time.process_time() - cpu0
        wall_s = time.monotonic() - w0
        time.sleep(0.3)  # let the others finish their last exchange
    print(json.dumps({"ticks_ms": ticks_ms, "ex_ms": ex_ms, "missed": missed, "cpu_s": cpu_s,
                      "wall_s": wall_s, "delivered": delivered, "dup": dup}))  # fmt: skip


def _links(a: dict, role: str = ""):
    """new-nbrs's links: the router, and one link per edge (the larger id connects)."""
    i, nbrs, sch = a["i"], a["nbrs"], _scheme(a["variant"])
    conn = [f"{sch}/127.0.0.1:{a['router']}"] + [
        f"{sch}/127.0.0.1:{a['ports'][str(j)]}" for j in nbrs if j < i
    ]
    listen = [f"{sch}/127.0.0.1:{a['ports'][str(i)]}"]
    return config(a["variant"], mode="peer", listen=listen, connect=conn, a=a, role=role)


def pipe_child(a: dict) -> None:
    """The pipelined pattern: on each frame, publish once to the neighbours; wait for nothing."""
    import zenoh

    i, nbrs, variant, ticks = a["i"], a["nbrs"], a["variant"], a["ticks"]
    quiet = variant.startswith(("pipe-quiet", "pipe-inline", "pipe-direct"))
    direct = variant == "pipe-direct"  # the loop's channel subscribes to the frames themselves
    lat_ms: list[float] = []
    missed = wakes = 0
    got: dict[int, int] = {}
    fifo = zenoh.handlers.FifoChannel
    with zenoh.open(_links(a, role=f"agent-{i}")) as s:
        inbox = s.declare_subscriber(f"floor/*/to/**/{i}/**", fifo(4096))
        loop_key = "floor/frame" if direct else f"floor/{i}/loop/*" if quiet else None
        wakeups = s.declare_subscriber(loop_key, fifo(4096)) if quiet else inbox
        # where the loop finds a frame: the frame key itself (direct), or its forwarded copies
        fwd_key = f"floor/{i}/loop/frame" if quiet else f"floor/{i}/to/{i}/frame"
        fwd_key = "floor/frame" if direct else fwd_key
        fwd = s.declare_publisher(fwd_key, allowed_destination=zenoh.Locality.SESSION_LOCAL)

        def forward(sample) -> None:  # as agent/main.py: inline, a session-local put
            fwd.put(sample.payload, attachment=str(sample.key_expr))

        def publish(k: int, t_pub: float) -> None:
            """This process's one publication for frame k, and the frame's latency to it."""
            nonlocal missed
            pub.put(HEAD.pack(k, 0, i) + DATA * len(nbrs))
            lat = time.monotonic() - t_pub
            lat_ms.append(1e3 * lat)
            missed += int(lat > PERIOD)

        def on_frame(sample) -> None:  # pipe-inline: the tick on Zenoh's receive thread
            k, t_pub = FRAME.unpack_from(sample.payload.to_bytes())
            if k >= 0:
                while (smp := inbox.try_recv()) is not None:
                    take(smp)
                publish(k, t_pub)
            else:
                fwd.put(sample.payload, attachment=str(sample.key_expr))  # the end: wake the loop

        pub = s.declare_publisher(
            f"floor/{i}/to/" + "/".join(map(str, sorted(nbrs))), express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )  # fmt: skip
        cb = on_frame if variant == "pipe-inline" else forward
        if not direct:
            s.declare_subscriber("floor/frame", zenoh.handlers.Callback(cb, indirect=False))

        def take(smp):
            """Count a neighbour's message (None); a frame's (tick, publication time), or -1."""
            b = smp.payload.to_bytes()
            if str(smp.key_expr) == fwd_key:
                k, t_pub = FRAME.unpack_from(b)
                return k if k < 0 else (k, t_pub)
            k, _, _ = HEAD.unpack_from(b)
            got[k] = got.get(k, 0) + 1
            return None

        cpu0, w0 = time.process_time(), time.monotonic()
        done = False
        while not done:
            first = wakeups.recv()
            wakes += 1
            frames = []
            if quiet:
                while (smp := inbox.try_recv()) is not None:
                    take(smp)
            for smp in [first] + list(iter(wakeups.try_recv, None)):
                f = take(smp)
                if f is not None:
                    frames.append(f)
            for f in frames:
                if f == -1:  # the router's end of run
                    done = True
                    continue
                publish(*f)
        cpu_s, wall_s = time.process_time() - cpu0, time.monotonic() - w0
    delivered = sum(min(c, len(nbrs)) for c in got.values())
    dup = sum(max(0, c - len(nbrs)) for c in got.values())
    print(json.dumps({"ticks_ms": lat_ms, "ex_ms": lat_ms, "missed": missed, "cpu_s": cpu_s,
                      "wall_s": wall_s, "delivered": delivered, "dup": dup,
                      "wakes": wakes, "frames": len(lat_ms), "ticks": ticks}))  # fmt: skip


def router(a: dict) -> None:
    """The hub: a router-mode session; CPU time measured over the run's ticks. In the pipelined
    pattern it also publishes the frames (tick, publication time), then a last frame -1."""
    import zenoh

    listen = [f"{_scheme(a['variant'])}/127.0.0.1:{a['router']}"]
    cfg = config(a["variant"], mode="router", listen=listen, connect=[], a=a, role="router")
    with zenoh.open(cfg) as s:
        frames = None
        if a["variant"].startswith("pipe"):
            frames = s.declare_publisher(
                "floor/frame", express=True, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pad = b"p" * (24 * len(a["ports"]))  # one pose per robot, as a mocap frame
        print("ready", flush=True)
        _wait_tick(a["t_start"])
        c0 = time.process_time()
        if frames is not None:
            for k in range(a["ticks"]):
                _wait_tick(a["t_start"] + k * PERIOD)
                frames.put(FRAME.pack(k, time.monotonic()) + pad)
        _wait_tick(a["t_start"] + a["ticks"] * PERIOD)
        c1 = time.process_time()
        if frames is not None:
            time.sleep(0.1)
            frames.put(FRAME.pack(-1, 0.0))
        sys.stdin.read()  # until the parent closes it
    print(json.dumps({"cpu_s": c1 - c0}), flush=True)


def _free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        so = socket.socket()
        so.bind(("127.0.0.1", 0))
        socks.append(so)
    ports = [so.getsockname()[1] for so in socks]
    for so in socks:
        so.close()
    return ports


def run_case(name: str, edges, exchanges: int, seconds: float, variant: str = "new-nbrs") -> dict:
    import numpy as np

    n = max(max(e) for e in edges)
    nbrs = {i: [] for i in range(1, n + 1)}
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    ports = _free_ports(n + 1)
    ticks = int(seconds / PERIOD)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("ZENOH_RUNTIME", None)
    if variant.startswith(("new", "pipe")):
        from cbfmix.transport import APP_RUNTIME

        env["ZENOH_RUNTIME"] = APP_RUNTIME  # the processes' runtime (cbfmix.transport)
    base = {"variant": variant, "router": ports[0], "ticks": ticks, "exchanges": exchanges,
            "ports": {str(i): ports[i] for i in range(1, n + 1)}}  # fmt: skip
    # the processes start after the router is up; tick 0 once all had time to link and declare
    t_start = time.time() + 2.5 + 0.12 * n
    base["t_start"] = t_start
    secrets = None
    if variant.endswith("-tls"):
        sys.path.insert(0, str(ROOT))
        from cbfmix.security import RunSecrets

        secrets = RunSecrets(["router"] + [f"agent-{i}" for i in range(1, n + 1)])
        base["secdir"] = str(secrets.directory)
    r = subprocess.Popen(
        [sys.executable, __file__, "--router", json.dumps(base)], stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env,
    )  # fmt: skip
    assert r.stdout.readline().strip() == "ready"
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--child", json.dumps({**base, "i": i, "nbrs": nbrs[i]})],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=env,
        )  # fmt: skip
        for i in range(1, n + 1)
    ]
    outs, stuck = [], 0
    try:
        for p in procs:  # a stuck child exits through its faulthandler timeout, with no row
            lines = p.communicate(timeout=ticks * PERIOD + 60)[0].strip().splitlines()
            if lines and lines[-1].startswith("{"):
                outs.append(json.loads(lines[-1]))
            else:
                stuck += 1
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        r_out = json.loads(r.communicate("", timeout=30)[0].strip().splitlines()[-1])
        if secrets is not None:
            secrets.remove()
    if not outs:
        raise RuntimeError(f"{name} {variant}: every process was stuck")
    tk = np.concatenate([o["ticks_ms"] for o in outs])
    ex = np.concatenate([o["ex_ms"] for o in outs])
    cpu = [100.0 * o["cpu_s"] / o["wall_s"] for o in outs]
    delivered = sum(o["delivered"] for o in outs)
    cpu_all = sum(o["cpu_s"] for o in outs) + r_out["cpu_s"]
    return {
        "case": name, "variant": variant, "n": n, "exchanges": exchanges,
        "tick_p50": float(np.percentile(tk, 50)), "tick_p99": float(np.percentile(tk, 99)),
        "ex_p50": float(np.percentile(ex, 50)),
        "missed": sum(o["missed"] for o in outs) / (n * ticks),
        "cpu": float(np.mean(cpu)), "cpu_max": float(max(cpu)),
        "router_cpu": 100.0 * r_out["cpu_s"] / (ticks * PERIOD),
        "us_per_msg": 1e6 * cpu_all / max(delivered, 1),
        "delivered": delivered, "expected": ticks * exchanges * sum(len(v) for v in nbrs.values()),
        "dup": sum(o["dup"] for o in outs), "stuck": stuck,
    }  # fmt: skip


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 2 and sys.argv[1] in ("--child", "--router"):
        (child if sys.argv[1] == "--child" else router)(json.loads(sys.argv[2]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="k5 only, 3 s per run")
    p.add_argument("--seconds", type=float, default=None, help="wall seconds per run (default 5)")
    p.add_argument(
        "--variants", default=",".join(VARIANTS + PIPE_VARIANTS), help="comma-separated subset"
    )
    p.add_argument("--graphs", default=None, help="comma-separated subset of k5,tree21")
    p.add_argument("--exchanges", default="1,14", help="comma-separated exchanges per tick")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)
    seconds = args.seconds or (3.0 if args.quick else 5.0)
    g = graphs()
    cases = (args.graphs or ("k5" if args.quick else "k5,tree21")).split(",")
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS + PIPE_VARIANTS]
    bad += [c for c in cases if c not in g]
    if bad:
        p.error(f"unknown variant or graph: {', '.join(bad)}")
    load = os.getloadavg()
    print(
        f"# transport floor ({platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, load {load[0]:.2f}); {seconds:g} s per run, 50 Hz"
    )
    print(
        "| graph | N | E | variant | tick p50 / p99 [ms] | exchange p50 [ms] | ticks over 20 ms "
        "| CPU per process mean (max) | router CPU | CPU per delivered msg | delivered |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for name in cases:
        runs = [(int(x), v) for x in args.exchanges.split(",") for v in variants if v in VARIANTS]
        runs += [(1, v) for v in variants if v in PIPE_VARIANTS]  # one frame a tick
        for e, v in runs:
            r = run_case(name, g[name], e, seconds, variant=v)
            rows.append(r)
            print(
                f"| {name} | {r['n']} | {e} | {v} | {r['tick_p50']:.2f} / {r['tick_p99']:.1f}"
                f" | {r['ex_p50']:.2f} | {100 * r['missed']:.1f} % | {r['cpu']:.0f} %"
                f" ({r['cpu_max']:.0f} %) | {r['router_cpu']:.0f} % | {r['us_per_msg']:.0f} us"
                f" | {100 * r['delivered'] / r['expected']:.1f} %"
                + (f" (+{r['dup']} dup)" if r["dup"] else "")
                + (f" ({r['stuck']} of {r['n']} processes stuck)" if r["stuck"] else "")
                + " |",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
