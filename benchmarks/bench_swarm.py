"""Benchmark of the swarm on this machine: N agent processes at 50 Hz over Zenoh.

    python benchmarks/bench_swarm.py               # N = 5, 21, 50 x (admm, consensus pipelined;
                                                   #   admm lockstep K = 5)
    python benchmarks/bench_swarm.py --quick       # N = 5 only, shorter runs
    python benchmarks/bench_swarm.py --cases k5 tree21 --methods admm --duration 10
    python benchmarks/bench_swarm.py --json out.json   # also keep the raw summaries
    python benchmarks/bench_swarm.py --zenoh-mode peer # the processes' Zenoh topology
    python benchmarks/bench_swarm.py --security both   # secured and --insecure side by side
    python benchmarks/bench_swarm.py --cases tree21 --hosting 1 auto  # agents per process
    python benchmarks/bench_swarm.py --cases k5 --methods admm --against ../old --rounds 3

Each row is one ``cbfmix swarm SCENARIO --method M [--iterations 5] --duration D --record
TMP`` run as a subprocess (router, simulator, mocap bridge, operator, N agents, all separate
processes on 127.0.0.1), read back from its ``summary.json``. ``--security`` picks the runs:
``secured`` (the swarm's default: mutual TLS, router access control, every process a client of
the router), ``insecure`` (``--insecure``: plain TCP, ``--zenoh-mode`` as given, by default
agents linked to their graph neighbours) or ``both`` (the default: each case twice, secured
row first). ``--hosting`` runs each case with the given ``--agents-per-process`` values side by
side (one process per robot, ``1``, against the default packing, ``auto``):

- ``rate``: commanded ticks per second of wall time per agent (min / median over agents);
  50 Hz nominal. An agent that falls behind jumps to the newest clock, so its rate drops.
- ``tick``: the agent's own tick time (clock received -> command ready, telemetry
  ``step_us``): median over agents of the per-agent p50, and the largest per-agent p99.
- ``pose->cmd at agents``: the command's publication minus the pose's publication (the mocap
  bridge's ``wall`` stamp; telemetry ``pose_age_us``), p50 / p99 over all commands: the mocap
  -> agent hop and the tick. ``at the launcher``: the command's receipt by the launcher, which
  adds the agent -> launcher hop and the launcher's own receive lag.
- ``OK``: robot-ticks with status OK; ``CPU/agent/tick``: mean CPU share / commanded ticks
  per second, next to the solver's own time (telemetry ``compute_us``, p50): the rest is
  transport, decoding and the agent's loop.
- ``CPU/agent``: mean (max) over agents of CPU time / wall time during the run phase;
  ``RSS / PSS``: mean per agent at the end of the run (PSS shares the libraries' pages).
- ``DEGRADED``, ``missing``: fraction of robot-ticks whose command was DEGRADED (a
  neighbour's state or solver message came too late) or never arrived (the agent skipped the
  tick); ``viol``: ticks with a violated barrier row (summary ``violations``).

``--against DIR`` runs every configuration with another checkout of this repository too,
alternating with this one (``--rounds R`` pairs: this, DIR, this, DIR, ...), each with its
own scenario files, and ends with a table of the medians over the rounds and their ratios.
This machine's speed drifts by up to 2x within minutes, so only alternated runs compare. The
other checkout runs through a directory of links that lays it out as the installed package
(``cbfmix/`` with ``agent/``, ``sim/``, ``mocap_bridge/``, ``operator/`` inside it) on
``PYTHONPATH``, so it needs no install of its own, only the same dependencies.

Cases: ``k5`` = config/scenarios/k5_huil.yaml (star graph, 4 edges), ``tree21`` =
config/scenarios/s13b_k21_tree.yaml (20-edge tree), ``comb50`` = a generated 50-robot comb
tree (a spine of 10 robots, each with a 4-robot column; 49 edges, CM 2.6 / OA 1.0 on the
edges, max_speed 2, a human on robot 50), written to a temporary file with cbfmix's schema
and checked with ``cbfmix check``. The machine header (CPU, cores, load average) matters:
everything shares 2 cores, so other jobs change every number.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCEN = ROOT / "config" / "scenarios"
CASES = {"k5": SCEN / "k5_huil.yaml", "tree21": SCEN / "s13b_k21_tree.yaml", "comb50": None}
# one row per run configuration: the pipelined schedule (the default) next to lockstep K = 5
METHODS = {
    "admm": ["--method", "admm", "--schedule", "pipelined"],
    "consensus": ["--method", "consensus", "--schedule", "pipelined"],
    "admm-lockstep": ["--method", "admm", "--schedule", "lockstep", "--iterations", "5"],
}
LABELS = {"admm": "admm pipelined", "consensus": "consensus pipelined",
          "admm-lockstep": "admm lockstep K=5"}  # fmt: skip


def comb50_yaml(seed: int = 50) -> str:
    """A 50-robot scenario: comb tree (spine along y = 0, columns going down), 2 m spacing."""
    cols, rows, sp = 10, 5, 2.0
    shape = [(sp * c, -sp * r) for c in range(cols) for r in range(rows)]  # robot = c*rows + r
    edges = []
    for c in range(cols):
        base = c * rows
        if c + 1 < cols:
            edges.append((base, base + rows))  # spine
        for r in range(rows - 1):
            edges.append((base + r, base + r + 1))  # column
    rng = np.random.default_rng(seed)
    shape_a = np.array(shape)
    while True:  # start: the formation plus noise, no two robots within the OA radius
        start = np.round(shape_a * 0.9 + rng.normal(0.0, 0.25, size=shape_a.shape), 2)
        d = np.linalg.norm(start[:, None] - start[None], axis=2) + np.eye(len(start)) * 99
        e = np.array(edges)
        if d.min() >= 1.2 and np.linalg.norm(start[e[:, 0]] - start[e[:, 1]], axis=1).max() < 2.5:
            break

    def fl(a):
        return "[" + ", ".join(f"[{x:g}, {y:g}]" for x, y in a) + "]"

    return f"""# Generated by benchmarks/bench_swarm.py: 50 robots on a comb tree (scaling test).
name: comb50
description: "50 robots, comb tree (49 edges), CM 2.6 / OA 1.0 on the edges, human on robot 50"
robots:
  start: {fl(start)}
formation:
  shape: {fl(shape)}
  edges: [{", ".join(f"[{a + 1}, {b + 1}]" for a, b in edges)}]
  gain: 1.0
safety:
  alpha: 1.0
  communication: {{radius: 2.6}}
  collision: {{radius: 1.0, pairs: edges}}
  max_speed: 2.0
  tolerance: 0.01
  margin: 0.01
human:
  robot: 50
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    script: [{{t: 2, v: [0, -0.5]}}, {{t: 6, v: [0.5, 0]}}, {{t: 10, v: [0, 0]}}]
control: {{rate_hz: 50, method: centralized}}
sim: {{rate_hz: 200, duration_s: 30, seed: 0}}
"""


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    la = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    import importlib.metadata as md

    vers = []
    for pkg in ("eclipse-zenoh", "piqp", "numpy", "msgpack"):
        try:
            vers.append(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            pass
    return (
        f"machine: {cpu}, {os.cpu_count()} cores, load average {la}; Python "
        f"{platform.python_version()}; {', '.join(vers)}"
    )


PROCESS_PACKAGES = ("agent", "sim", "mocap_bridge", "operator")  # cbfmix.<name> = <name>/


def checkout_env(checkout: Path, farm: Path, env: dict) -> dict:
    """The environment that runs ``python -m cbfmix`` from ``checkout``: ``farm/cbfmix`` holds a
    link to each entry of ``checkout/cbfmix`` and to each process folder, the layout the
    installed package has (pyproject.toml's package-dir), and ``farm`` goes first on
    ``PYTHONPATH``."""
    checkout = checkout.resolve()
    if not (checkout / "cbfmix" / "__init__.py").is_file() or not all(
        (checkout / name / "main.py").is_file() for name in PROCESS_PACKAGES
    ):
        raise SystemExit(f"bench_swarm.py: --against {checkout}: not a checkout of cbfmix")
    pkg = farm / "cbfmix"
    pkg.mkdir(parents=True, exist_ok=True)
    for entry in (checkout / "cbfmix").iterdir():
        if entry.name != "__pycache__":
            (pkg / entry.name).symlink_to(entry)
    for name in PROCESS_PACKAGES:
        (pkg / name).symlink_to(checkout / name)
    old = env.get("PYTHONPATH")
    return {**env, "PYTHONPATH": str(farm) + (os.pathsep + old if old else "")}


def figures(s: dict) -> dict:
    """One run's shares of robot-ticks [%] (OK, DEGRADED, missing), median rate, agents'
    pose-to-command p50, CPU per agent per tick [ms] and violations (None where missing: a run
    cut short may lack the rate and latency figures)."""
    pa = s.get("per_agent", [])
    st = s.get("statuses", {})
    robot_ticks = max(1, s.get("steps", 0) * len(pa))
    cpu = [a["cpu_percent"] for a in pa if a.get("cpu_percent") is not None]
    rate = (s.get("control_rate_hz") or {}).get("median")
    share = (lambda x: 100.0 * x / robot_ticks) if s.get("steps") else (lambda x: None)
    return {
        "ok": share(st.get("OK", 0)),
        "deg": share(st.get("DEGRADED", 0)),
        "miss": share(s.get("missing_commands", 0)),
        "rate": rate,
        "lat": ((s.get("latency_ms") or {}).get("pose_to_cmd_at_agent") or {}).get("p50"),
        # CPU share x wall time / commanded ticks; the solver's own part is telemetry
        # compute_us, the rest is transport, decoding and the loop
        "cpu": np.mean(cpu) / 100.0 / rate * 1e3 if cpu and rate else None,
        "viol": s.get("violations"),
    }


def medians(rows: list[dict]) -> dict:
    """Medians over rounds of the figures the comparison table shows (None where missing)."""
    got = [figures(s) for s in rows]
    out = {}
    for k in ("ok", "rate", "lat", "cpu", "viol"):
        vals = [g[k] for g in got if g[k] is not None]
        out[k] = float(np.median(vals)) if vals else None
    return out


def run_case(
    scen: Path,
    method: str,
    duration: float,
    tmp: Path,
    env: dict,
    timeout: float,
    zenoh_mode: str = "auto",
    secured: bool = True,
    per_process: str = "auto",
) -> dict:
    if secured and zenoh_mode != "client":
        zenoh_mode = "auto"  # a secured swarm runs in client mode (direct links are refused)
    rec = tmp / f"{scen.stem}-{method}-{zenoh_mode}-{'tls' if secured else 'tcp'}-{per_process}"
    cmd = [
        sys.executable,
        "-m",
        "cbfmix",
        "swarm",
        str(scen),
        *METHODS[method],
        "--duration",
        str(duration),
        "--record",
        str(rec),
        "--quiet",
        "--startup-timeout",
        str(timeout),
        "--zenoh-mode",
        zenoh_mode,
        "--agents-per-process",
        per_process,
        *([] if secured else ["--insecure"]),
    ]
    t0 = time.monotonic()
    load0 = os.getloadavg()[0]
    with open(tmp / f"{rec.name}.err", "wb") as err:
        p = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
            start_new_session=True,
        )
        try:
            rc = p.wait(timeout + duration * 4 + 60)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, 9)
            p.wait()
            rc = None
    wall = time.monotonic() - t0
    try:
        s = json.loads((rec / "summary.json").read_text())
    except (OSError, ValueError):
        s = {}
    s["_rc"], s["_wall_s"], s["_load_before"] = rc, wall, load0
    s["_load_after"] = os.getloadavg()[0]
    if not s.get("steps"):
        s["_error"] = (tmp / f"{rec.name}.err").read_text(errors="replace")[-2000:]
    return s


def _f(v, d: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{d}f}"


def row(case: str, method: str, s: dict) -> str:
    if not s.get("steps"):
        return f"| {case} | {method} | failed (rc {s.get('_rc')}) | | | | | | | |"
    pa = s.get("per_agent", [])
    n = len(pa)
    p50s = [a["tick_ms"]["p50"] for a in pa if a["tick_ms"]["p50"] is not None]
    p99s = [a["tick_ms"]["p99"] for a in pa if a["tick_ms"]["p99"] is not None]
    cpu = [a["cpu_percent"] for a in pa if a.get("cpu_percent") is not None]
    rss = [a["rss_mb"] for a in pa if a.get("rss_mb") is not None]
    pss = [a["pss_mb"] for a in pa if a.get("pss_mb") is not None]
    # a run cut short (a partial record) may lack the rate and latency figures
    r = s.get("control_rate_hz") or {"min": None, "median": None}
    lat = (s.get("latency_ms") or {}).get("pose_to_cmd") or {"p50": None, "p99": None}
    ag = (s.get("latency_ms") or {}).get("pose_to_cmd_at_agent", {})
    fig = figures(s)
    solver = (s.get("compute_us_per_robot") or {}).get("p50")
    return (
        f"| {n} ({case}) | {LABELS.get(method, method)} | {_f(r['min'])} / {_f(r['median'])} |"
        f" {_f(fig['ok'], 1)} % | {_f(fig['miss'], 1)} % / {_f(fig['deg'], 0)} % |"
        f" {_f(ag.get('p50'), 2)} / {_f(ag.get('p99'))} |"
        f" {_f(lat['p50'], 2)} / {_f(lat['p99'])} |"
        f" {_f(np.median(p50s) if p50s else None, 2)} / {_f(max(p99s) if p99s else None)} |"
        f" {_f(fig['cpu'], 2)} ({_f(None if solver is None else solver / 1e3, 2)}) |"
        f" {_f(np.mean(cpu) if cpu else None, 0)} ({_f(max(cpu) if cpu else None, 0)}) |"
        f" {_f(np.mean(rss) if rss else None, 0)} / {_f(np.mean(pss) if pss else None, 0)} |"
        f" {s.get('violations', '-')} | {_f(s['_load_before'])} |"
    )


def hosting_label(m: str, s: dict) -> str:
    """``, 4 agent processes (auto)``: how the run packed its agents."""
    blocks = s.get("agent_processes") or []
    if not blocks:
        return f", --agents-per-process {m}"
    return f", {len(blocks)} agent processes ({m})"


def config_label(method: str, secured: bool) -> str:
    return f"{LABELS.get(method, method)}, {'secured' if secured else 'insecure'}"


def print_comparison(compared: list, rounds: int, against: Path) -> None:
    """The medians over the alternated rounds, this checkout / the other, and their ratio."""
    print(f"\nmedians over {rounds} alternated round(s), this checkout / {against}:\n")
    print("| N agents | run | OK [%] | rate median [Hz] | pose->cmd at agents p50 [ms] |"
          " CPU/agent/tick [ms] | viol |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for case, method, secured, m, runs in compared:
        a, b = medians(runs["this"]), medians(runs["against"])

        def cell(k, d=1, a=a, b=b):
            x, y = a[k], b[k]
            if x is None or y is None:
                return f"{_f(x, d)} / {_f(y, d)}"
            return f"{x:.{d}f} / {y:.{d}f}" + (f" ({x / y:.2f}x)" if y else "")

        label = f"{config_label(method, secured)}, --agents-per-process {m}"
        print(f"| {case} | {label} | {cell('ok')} | {cell('rate')} | {cell('lat', 2)}"
              f" | {cell('cpu', 2)} | {_f(a['viol'], 0)} / {_f(b['viol'], 0)} |")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 5 only, 5 s runs")
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=None)
    ap.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    ap.add_argument(
        "--duration", type=float, default=None, help="[s] sim time per run (default 10, quick 5)"
    )
    ap.add_argument("--startup-timeout", type=float, default=300.0)
    ap.add_argument("--json", type=Path, default=None, help="also write the raw summaries here")
    ap.add_argument(
        "--zenoh-mode",
        choices=("auto", "neighbours", "client", "peer"),
        default="auto",
        help="passed to cbfmix swarm's insecure runs (default auto: agents linked to their"
        " graph neighbours); secured runs are client mode",
    )
    ap.add_argument(
        "--security",
        choices=("both", "secured", "insecure"),
        default="both",
        help="secured runs (the default of cbfmix swarm), --insecure runs, or both side by side",
    )
    ap.add_argument(
        "--hosting",
        nargs="+",
        default=["auto"],
        metavar="M",
        help="cbfmix swarm --agents-per-process values to run side by side (default: auto;"
        " e.g. --hosting 1 auto: one process per robot next to the default packing)",
    )
    ap.add_argument(
        "--against", type=Path, default=None, metavar="DIR",
        help="another checkout of this repository, run alternately with this one",
    )  # fmt: skip
    ap.add_argument(
        "--rounds", type=int, default=1, metavar="R", help="runs of each configuration (default 1)"
    )
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    modes = {"both": (True, False), "secured": (True,), "insecure": (False,)}[args.security]
    cases = args.cases or (["k5"] if args.quick else list(CASES))
    duration = args.duration or (5.0 if args.quick else 10.0)
    env = dict(os.environ)
    results = []
    with tempfile.TemporaryDirectory(prefix="cbfmix-bench-swarm-") as td:
        tmp = Path(td)
        env.setdefault("XDG_CONFIG_HOME", str(tmp / "xdg-config"))
        env.setdefault("XDG_DATA_HOME", str(tmp / "xdg-data"))
        paths = dict(CASES)
        sides = [("this", env, paths)]
        if args.against is not None:
            other = checkout_env(args.against, tmp / "against", env)
            theirs = {
                k: None if v is None else args.against / v.relative_to(ROOT)
                for k, v in paths.items()
            }
            sides.append(("against", other, theirs))
        if "comb50" in cases:
            paths["comb50"] = tmp / "comb50.yaml"
            paths["comb50"].write_text(comb50_yaml())
            for _, _, ps in sides[1:]:
                ps["comb50"] = paths["comb50"]
            subprocess.run(
                [sys.executable, "-m", "cbfmix", "check", "-q", str(paths["comb50"])], check=True
            )
        print(machine())
        print(
            f"runs: {duration:g} s of sim time each, 50 Hz control, 200 Hz sim, all processes on"
            " this machine\n"
        )
        print(
            "| N agents | run | rate min / median [Hz] | OK | missing / DEGRADED |"
            " pose->cmd at agents p50 / p99 [ms] | at the launcher p50 / p99 [ms] |"
            " tick p50 / p99 [ms] | CPU/agent/tick [ms] (solver p50) | CPU/agent mean (max) [%] |"
            " RSS / PSS per agent [MB] | viol | load |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        configs = [(c, me, se, m) for c in cases for me in args.methods for se in modes
                   for m in args.hosting]  # fmt: skip
        compared = []
        for case, method, secured, m in configs:
            runs: dict[str, list[dict]] = {side: [] for side, _, _ in sides}
            for rnd in range(args.rounds):
                for side, side_env, side_paths in sides:
                    s = run_case(side_paths[case], method, duration, tmp, side_env,
                                 args.startup_timeout, args.zenoh_mode, secured, m)  # fmt: skip
                    runs[side].append(s)
                    label = config_label(method, secured) + hosting_label(m, s)
                    if len(sides) > 1 or args.rounds > 1:
                        label += f" [{side}, round {rnd + 1}]"
                    print(row(case, label, s), flush=True)
                    if s.get("_error"):
                        print(f"<!-- {case} {method} failed: {s['_error'][-400:]!r} -->")
                    results.append({"case": case, "method": method, "secured": secured,
                                    "agents_per_process": m, "side": side, "round": rnd + 1,
                                    "summary": s})  # fmt: skip
            compared.append((case, method, secured, m, runs))
        if len(sides) > 1:
            print_comparison(compared, args.rounds, args.against)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
