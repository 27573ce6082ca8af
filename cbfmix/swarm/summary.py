"""The swarm's record, summary and verdict text: pure functions of the collected records.

:func:`build_record` turns :class:`~cbfmix.swarm.collect.Collected` into the foundation record
(:class:`cbfmix.record.Record`) at control ticks: ``p``/``yaw``/``extra_p`` from the truth at
the tick's sim step (a missing one held from the previous tick and counted as a truth gap),
``u`` and ``status`` from the agents' commands (a missing command is STOPPED, and counted),
``u_ref`` and ``iterations`` from their telemetry, ``u_nom`` zeros (agents do not publish it),
``h`` from the true positions with :class:`cbfmix.core.rows.RowBuilder`.
:func:`command_summary`, :func:`timing_summary`, :func:`human_summary` and
:func:`trust_summary` are the summary entries only the swarm has; :func:`format_swarm` the
lines it adds to :func:`cbfmix.record.format_summary`; :func:`exit_status` the launcher's exit
code. Nothing here touches a process, a clock or Zenoh.
"""

from __future__ import annotations

import collections

import numpy as np

from cbfmix.core.status import Status
from cbfmix.swarm.collect import Collected, HumanCommand
from cbfmix.swarm.config import EXIT_INTERRUPTED, EXIT_PROCESS

DEGRADED_HINT = 0.5  # above this share of DEGRADED robot-ticks the summary says why


def _pct(x, q: float) -> float | None:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def build_record(scn, method: str, data: Collected, ticks: int, *, builder=None, start: int = 0):
    """The foundation record of the ticks ``start``..T-1, T <= ``ticks`` the tick after the last
    one with a truth sample (``start > 0``: a slice, for the journal; its ``extra_summary``
    covers the slice only)."""
    from cbfmix.core.rows import RowBuilder
    from cbfmix.record import Record
    from cbfmix.simulate import geometry

    builder = builder or RowBuilder(scn)
    rate = scn.control.rate_hz
    sub = scn.substeps
    have = sorted(s // sub for s in data.truth if s // sub < ticks)
    T = (have[-1] + 1) if have else 0
    ks = range(start, max(T, start))
    L = len(ks)
    N, E, M = scn.n, len(scn.extras), builder.m
    t = np.arange(start, start + L) / rate
    p = np.zeros((L, N, 2))
    yaw = np.zeros((L, N))
    extra_p = np.zeros((L, E, 2))
    truth_gap = np.zeros(L, dtype=bool)
    truth_wall = np.full(L, np.nan)  # the sim's publication time of the tick's truth [s]
    speed = np.zeros((L, N))  # the largest applied box-norm speed over the tick's sim steps
    # the share of the tick's sim steps that integrated a nonzero command (NaN: none seen);
    # below 1 where a command arrived after its period began or expired before it ended
    moving = np.full((L, N), np.nan)
    before = [s for s in data.truth if s < start * sub]
    last = data.truth[max(before)] if before else None
    for j, k in enumerate(ks):
        got = data.truth.get(k * sub)
        if got is None:  # a dropped truth sample: hold the previous one (counted)
            truth_gap[j] = True
            got = last
        if got is None:
            got = next(data.truth[s] for s in sorted(data.truth))
        last = got
        p[j], yaw[j], extra_p[j] = got.p, got.yaw, got.extra
        if not truth_gap[j]:
            truth_wall[j] = got.wall
        sp = data.speed.get(k)
        if sp is not None:
            speed[j] = sp
        mv = data.moving.get(k)
        if mv is not None:
            moving[j] = mv[1] / mv[0]
    u = np.zeros((L, N, 2))
    u_ref = np.zeros((L, N, 2))
    status = np.full((L, N), int(Status.STOPPED), dtype=np.int64)
    have_cmd = np.zeros((L, N), dtype=bool)
    iterations = np.zeros((L, N), dtype=np.int64)
    trusting = np.zeros((L, N), dtype=bool)  # OK only if every partner is on time
    dropped = np.zeros((L, N), dtype=bool)  # plain extra-agent rows (no late-command margin)
    step_us = np.full((L, N), np.nan)
    compute_us = np.full((L, N), np.nan)
    latency_ms = np.full((L, N), np.nan)
    missing_state = np.zeros((L, N), dtype=bool)  # a neighbour's state for the tick was missing
    for j, k in enumerate(ks):
        for i in range(N):
            c = data.cmd.get((i + 1, k))
            tel = data.tel.get((i + 1, k))
            if c is not None:
                u[j, i] = c.vx, c.vy
                status[j, i] = c.status
                have_cmd[j, i] = True
                if c.pose_wall is not None:
                    latency_ms[j, i] = c.latency_ms
            elif tel is not None:
                u[j, i] = tel.u
                status[j, i] = tel.status
            if tel is not None:
                u_ref[j, i] = tel.u_ref
                iterations[j, i] = tel.iterations
                step_us[j, i] = tel.step_us
                if tel.compute_us is not None:
                    compute_us[j, i] = tel.compute_us
                missing_state[j, i] = bool(tel.missing)
                trusting[j, i] = tel.trusting
                dropped[j, i] = tel.reaction_dropped
    human = np.zeros((L, 2))
    if data.human:
        hs = sorted(data.human)
        stamps = np.array([x.stamp for x in hs])
        for j in range(L):
            i = int(np.searchsorted(stamps, t[j] + 1e-9, side="right")) - 1
            if i >= 0:
                human[j] = hs[i].vx, hs[i].vy
    h = np.zeros((L, M))
    for j in range(L):
        h[j] = builder.values(p[j], extra_p[j] if E else None)
    solve = (
        np.nan_to_num(
            np.nanmax(np.where(np.isnan(compute_us), -np.inf, compute_us), axis=1)
            if L
            else np.zeros(0),
            neginf=0.0,
        )
        * 1e-6
    )
    rec = Record(
        scenario=scn.name,
        method=method,
        rate_hz=rate,
        tolerance=scn.safety.tolerance,
        t=t,
        p=p,
        yaw=yaw,
        u=u,
        u_ref=u_ref,
        u_nom=np.zeros((L, N, 2)),
        human=human,
        extra_p=extra_p,
        h=h,
        h_names=list(builder.names),
        status=status,
        solve_time_s=solve,
        extra_arrays={
            "iterations": iterations,
            "step_us": step_us,
            "compute_us": compute_us,
            "pose_to_cmd_ms": latency_ms,
            "cmd_received": have_cmd,
            "truth_gap": truth_gap,
            "truth_wall": truth_wall,
            "missing_state": missing_state,
            "speed": speed,
            "moving_fraction": moving,
            "trusting": trusting,
            **({"reaction_dropped": dropped} if scn.safety.reaction_time else {}),
        },
        geometry=geometry(scn),
        max_speed=scn.safety.max_speed,
    )
    rec.extra_summary = command_summary(rec.extra_arrays, status)
    return rec


def command_summary(arrays: dict, status: np.ndarray) -> dict:
    """Missing commands, truth gaps, iterations, compute time and statuses of swarm arrays."""
    have_cmd, iterations = arrays["cmd_received"], arrays["iterations"]
    compute_us = arrays["compute_us"]
    it = iterations[have_cmd]
    comp = compute_us[np.isfinite(compute_us)]
    return {
        "missing_commands": int((~have_cmd).sum()),
        "truth_gaps": int(arrays["truth_gap"].sum()),
        "iterations": {"p50": float(np.median(it)), "max": int(it.max())} if it.size else {},
        "compute_us_per_robot": {"p50": _pct(comp, 50), "p99": _pct(comp, 99)} if comp.size else {},
        "statuses": {
            Status(s).name if s in Status._value2member_map_ else str(s): int(c)
            for s, c in zip(*np.unique(status[have_cmd], return_counts=True), strict=True)
        },
    }


def timing_summary(
    scn, data: Collected, ticks: int, wall0: float | None, wall1: float | None
) -> dict:
    """Achieved control rate, tick time and pose-to-command latency from the received traffic."""
    N = scn.n
    period_ms = 1e3 / scn.control.rate_hz
    rates, tick_ms, lat_all, per_agent, at_agent, lag = [], [], [], [], [], []
    span = (wall1 - wall0) if (wall0 is not None and wall1 is not None) else None
    for i in range(1, N + 1):
        recv = [c.recv for (rid, k), c in data.cmd.items() if rid == i and k < ticks]
        lat = [
            c.latency_ms
            for (rid, k), c in data.cmd.items()
            if rid == i and k < ticks and c.pose_wall is not None
        ]
        tel = [v for (rid, k), v in data.tel.items() if rid == i and k < ticks]
        st = [v.step_us / 1e3 for v in tel]
        at_agent += [v.pose_age_us / 1e3 for v in tel if isinstance(v.pose_age_us, (int, float))]
        lag_i = [v.pose_lag_us / 1e3 for v in tel if isinstance(v.pose_lag_us, (int, float))]
        lag += lag_i
        if span and span > 0:
            inside = sum(1 for r in recv if wall0 <= r <= wall1)
            rates.append(inside / span)
        lat_all += lat
        tick_ms += st
        per_agent.append(
            {
                "id": i,
                "rate_hz": rates[-1] if rates else None,
                "tick_ms": {"p50": _pct(st, 50), "p99": _pct(st, 99)},
                "pose_to_cmd_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99)},
                "pose_delivery_ms": {"p50": _pct(lag_i, 50), "p99": _pct(lag_i, 99)},
            }
        )
    return {
        "control_rate_hz": {
            "nominal": float(scn.control.rate_hz),
            "min": float(min(rates)) if rates else None,
            "median": float(np.median(rates)) if rates else None,
            "wall_s": span,
        },
        "tick_time_ms": {"p50": _pct(tick_ms, 50), "p99": _pct(tick_ms, 99)},
        "latency_ms": {
            "pose_to_cmd": {
                "p50": _pct(lat_all, 50),
                "p99": _pct(lat_all, 99),
                "max": _pct(lat_all, 100),
                "samples": len(lat_all),
                # commands received more than one control period after their pose: never
                # applied (a command applies only within its own period; docs/distributed.md,
                # "Command latency")
                "over_one_period": int(sum(1 for x in lat_all if x > period_ms)),
                # timed at the launcher's drain (up to a loop late): no receipt timestamp
                "unstamped": int(data.cmd_unstamped),
            },
            # at the agent: the pose's publication -> the command's (no observer in the path)
            "pose_to_cmd_at_agent": {
                "p50": _pct(at_agent, 50),
                "p99": _pct(at_agent, 99),
                "samples": len(at_agent),
            },
            # of which the pose's delivery: its publication -> its receipt at the agent
            "pose_delivery": {"p50": _pct(lag, 50), "p99": _pct(lag, 99), "samples": len(lag)},
        },
        "per_agent": per_agent,
    }


def cpu_per_tick(resources: dict, *, steps: int, wall_s: float | None, robots: int,
                 cores: int | None) -> dict | None:  # fmt: skip
    """Where the machine's CPU went, per control tick [ms]: each process's CPU share over the
    run (``resources``, :func:`cbfmix.swarm.children.resources`) times the wall time of one
    tick (the run's wall span over its ticks). Agents per robot (a process hosting k robots
    counts k times), everything else per process; None without the figures."""
    if not resources or not steps or not wall_s or wall_s <= 0 or robots < 1:
        return None
    tick_ms = 1e3 * wall_s / steps
    ms = {
        name: v["cpu_percent"] / 100.0 * tick_ms
        for name, v in resources.items()
        if isinstance(v.get("cpu_percent"), (int, float))
    }
    if not ms:
        return None
    agents = sum(v for k, v in ms.items() if k.startswith("agent"))
    others = {
        k: v for k, v in sorted(ms.items(), key=lambda kv: -kv[1]) if not k.startswith("agent")
    }
    return {
        "agents": agents,
        "agent_per_robot": agents / robots,
        "others": others,
        "total": agents + sum(others.values()),
        "tick_ms": tick_ms,
        "cores": cores,
    }


def _fmt(v, unit: str, digits: int = 1) -> str:
    return "n/a" if v is None else f"{v:.{digits}f} {unit}"


def format_swarm(s: dict) -> str:
    """The lines the swarm adds to :func:`cbfmix.record.format_summary`."""
    pr = s.get("processes", {})
    agents = pr.get("agent", [])
    names = [f"{k} {v}" for k, v in pr.items() if k not in ("agent", "rerun") and v is not None]
    blocks = s.get("agent_processes") or []
    hosting = ""
    if any(a != b for a, b in blocks):  # several robots' agents per process
        hosting = " hosting robots " + ", ".join(
            f"{a}-{b}" if a != b else f"{a}" for a, b in blocks
        )
    lines = [
        f"  processes: {len(names) + len(agents)} ({', '.join(names)}, agents {agents}{hosting})"
    ]
    r = s.get("control_rate_hz", {})
    lines.append(
        f"  control rate: min {_fmt(r.get('min'), 'Hz')}, median {_fmt(r.get('median'), 'Hz')}"
        f" per agent (nominal {r.get('nominal', 0):g} Hz, over {_fmt(r.get('wall_s'), 's')} wall)"
    )
    tt = s.get("tick_time_ms", {})
    lines.append(
        f"  agent tick time: p50 {_fmt(tt.get('p50'), 'ms', 2)}, p99 {_fmt(tt.get('p99'), 'ms', 2)}"
    )
    lat = s.get("latency_ms", {}).get("pose_to_cmd", {})
    lines.append(
        f"  pose-to-command latency: p50 {_fmt(lat.get('p50'), 'ms', 2)},"
        f" p99 {_fmt(lat.get('p99'), 'ms', 2)} ({lat.get('samples', 0)} commands, at the launcher)"
    )
    if lat.get("unstamped"):
        lines.append(
            f"    of which {lat['unstamped']} without a receipt timestamp, timed up to one"
            " launcher loop late (an agent session that timestamps its publications)"
        )
    ag = s.get("latency_ms", {}).get("pose_to_cmd_at_agent", {})
    if ag.get("samples"):
        lines.append(
            f"    at the agents (pose published -> command published): p50"
            f" {_fmt(ag.get('p50'), 'ms', 2)}, p99 {_fmt(ag.get('p99'), 'ms', 2)}"
        )
    dl = s.get("latency_ms", {}).get("pose_delivery", {})
    if dl.get("samples"):
        lines.append(
            f"      of which the pose's delivery (published -> received): p50"
            f" {_fmt(dl.get('p50'), 'ms', 2)}, p99 {_fmt(dl.get('p99'), 'ms', 2)}"
        )
    late = lat.get("over_one_period") or 0
    if late:
        share = 100.0 * late / max(1, lat.get("samples") or 1)
        lines.append(
            f"  note: {late} commands ({share:.1f} %) arrived more than one control period after"
            " their pose:\n        a command applies only within its own period, so those"
            " robots stood still\n        for it (safe, not responsive; docs/distributed.md,"
            " 'Command latency')"
        )
    cpu = s.get("cpu_ms_per_tick")
    if cpu:  # where the machine's CPU went (what a slow stretch has to share)
        others = ", ".join(f"{k} {v:.2f}" for k, v in cpu["others"].items())
        cores = cpu.get("cores")
        room = f" of the {cores * cpu['tick_ms']:.0f} ms {cores} cores give a tick" if cores else ""
        lines.append(
            f"  CPU per control tick: agents {cpu['agent_per_robot']:.2f} ms per robot"
            f" ({cpu['agents']:.1f} ms), the other processes {sum(cpu['others'].values()):.1f}"
            f" ms\n        ({others}); together {cpu['total']:.1f} ms{room}"
        )
    st, steps = s.get("statuses") or {}, s.get("steps") or 0
    n = len(s.get("per_agent") or []) or len(agents)  # robots (a process may host several)
    if steps and n:
        total = steps * n
        miss = s.get("missing_commands") or 0
        lines.append(
            f"  robot-ticks OK: {100 * st.get('OK', 0) / total:.1f} %,"
            f" missing commands: {miss} ({100 * miss / total:.1f} %, counted as STOPPED)"
        )
    degraded = st.get("DEGRADED", 0) / (steps * n) if steps and n else 0.0
    if degraded > DEGRADED_HINT:
        lines.append(
            f"  note: {100 * degraded:.0f} % of robot-ticks DEGRADED: neighbour messages missed"
            " their deadlines\n        and the conservative rules ran (safe, not optimal); this"
            " machine is too slow for\n        this many message rounds per tick: fewer"
            " --iterations or more cores help\n        (README, 'Swarm scale')"
        )
    hu = s.get("human") or {}
    if hu.get("left"):
        after = hu.get("left_after_s")
        when = f" after {after:.1f} s" if after is not None else ""
        last = hu.get("last_t")
        lines.append(
            f"  human operator left{when} (last command at t = "
            f"{'n/a' if last is None else f'{last:.2f} s'}); not a failure: its input decays"
            " to zero and the robot holds formation"
        )
    if s.get("failure"):
        lines.append(f"  FAILURE: {s['failure']['message']}")
    return "\n".join(lines)


def human_summary(human: list[HumanCommand], *, left: dict | None, alive_at_end: set[str]) -> dict:
    """The operator's commands as received: how many, when the last came, the longest gap,
    and whether the operator left (``left``: its process exited during the run, with
    ``after_s``; or its token was not live at the end: ``alive_at_end``, empty if unknown)."""
    stamps = np.sort(np.array([x.stamp for x in human], dtype=float))
    present = "operator/0" in (alive_at_end or {"operator/0"})
    return {
        "commands": int(stamps.size),
        "first_t": float(stamps[0]) if stamps.size else None,
        "last_t": float(stamps[-1]) if stamps.size else None,
        "longest_gap_s": float(np.diff(stamps).max()) if stamps.size > 1 else None,
        "left": left is not None or not present,
        "left_after_s": None if left is None else left["after_s"],
    }


def trust_summary(data: Collected, truth_source: str | None, human: dict | None) -> dict:
    """Untrusted truth, refusals and the human operator: what only the launcher saw."""
    return {
        "untrusted_truth": dict(data.untrusted),
        "untrusted_truth_first": list(data.untrusted_first),
        "truth_source": truth_source,
        "launcher_refused": dict(data.refused),
        "human": human,
    }


def dropped_total(data: Collected) -> dict:
    """The agents' dropped-message counts (their newest cumulative ones), summed by kind."""
    drops: collections.Counter = collections.Counter()
    for dct in data.dropped.values():
        drops.update({k: int(v) for k, v in dct.items()})
    return dict(drops)


def exit_status(summary: dict, *, stop_reason: str, failure: dict | None) -> int:
    """The launcher's exit code: 130 interrupted, 3 a process failed, else the verdict's
    (0 SAFE, 1 VIOLATED, 4 STALLED, 5 UNTRUSTED: :func:`cbfmix.record.exit_code`)."""
    if stop_reason == "interrupted":
        return EXIT_INTERRUPTED
    if failure is not None:
        return EXIT_PROCESS
    from cbfmix.record import exit_code

    return exit_code(summary)
