"""In-process simulation: controller and plant in one process, one record out.

Every control tick (at ``control.rate_hz``): read the true positions, compute u_nom and the
human blend, filter with the chosen method, log, then hold the command for ``substeps`` sim
steps while extra agents follow their scripts. The first tick is at t = 0 before any motion.

With ``record_dir`` the record is written as the run goes (:class:`cbfmix.record.RecordWriter`:
the ticks so far flushed to an append-only journal at least every
:data:`cbfmix.record.FLUSH_INTERVAL_S` of wall time, with the verdict so far), and the usual
trace.npz / summary.json at the end; a killed run leaves a partial record.

The controller is any :class:`cbfmix.controller.TeamController`; by default the one
:func:`cbfmix.team.make_controller` builds for the method. ``TickOutput``,
``CentralizedController`` and ``make_controller`` are importable from here as before.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from cbfmix.controller import CentralizedController, TeamController, TickOutput
from cbfmix.core.mixer import Mixer
from cbfmix.core.rows import RowBuilder
from cbfmix.protocol import CMD_WINDOW_PERIODS, STAMP_EPS, command_applies
from cbfmix.record import Record, RecordWriter, geometry  # geometry: swarm imports it here
from cbfmix.scenario import Scenario
from cbfmix.sim.plant import Plant
from cbfmix.team import make_controller

__all__ = [
    "RECORDED_SERIES", "CentralizedController", "TickOutput", "geometry", "make_controller",
    "simulate",
]  # fmt: skip


def simulate(
    scenario: Scenario,
    *,
    method: str | None = None,
    duration: float | None = None,
    seed: int | None = None,
    progress: bool | None = None,
    controller: TeamController | None = None,
    record_dir: str | None = None,
    cmd_latency: float = 0.0,
    **options: object,
) -> Record:
    """Run ``scenario`` closed-loop in this process and return its :class:`Record`.

    ``record_dir``: write the record there as the run goes, and finished at the end.
    ``cmd_latency`` [s]: the swarm's timing, in process: each robot's command of tick k reaches
    the plant a uniform random time in [0, cmd_latency] after the tick (seeded, per robot and
    tick; at the plant's step resolution), and it applies a command only within its own
    control period (by the stamp of the tick it was computed at), zero before it arrives and
    after: as the simulator process does (``--cmd-max-age``,
    :func:`cbfmix.protocol.command_applies`)."""
    method = method or scenario.control.method
    ctl = controller or make_controller(scenario, method, **options)
    late = _LateCommands(scenario, cmd_latency, seed) if cmd_latency > 0 else None
    mixer = Mixer(scenario)
    plant = Plant(scenario, seed=seed)
    builder = RowBuilder(scenario)
    rate = scenario.control.rate_hz
    T = int(round((duration if duration is not None else scenario.sim.duration_s) * rate))
    N, E, M = scenario.n, len(scenario.extras), builder.m
    rec = {
        "t": np.zeros(T), "p": np.zeros((T, N, 2)), "yaw": np.zeros((T, N)),
        "u": np.zeros((T, N, 2)), "u_ref": np.zeros((T, N, 2)), "u_nom": np.zeros((T, N, 2)),
        "human": np.zeros((T, 2)), "extra_p": np.zeros((T, E, 2)), "h": np.zeros((T, M)),
        "status": np.zeros((T, N), dtype=np.int64), "solve": np.zeros(T),
    }  # fmt: skip
    extra_series: dict[str, list] = {}
    show = sys.stderr.isatty() if progress is None else progress
    human = scenario.human
    t_wall = time.perf_counter()
    names = list(builder.names)
    writer = None
    if record_dir is not None:
        head = _record(scenario, method, rec, names, 0)
        writer = RecordWriter(record_dir, head.header(), geometry(scenario))
    written = 0  # ticks handed to the writer
    for k in range(T):
        t = k / rate
        p = plant.p.copy()
        ep = plant.extra_p.copy()
        u_h = human.script.at(t) if human is not None else np.zeros(2)
        u_nom = mixer.nominal(p)
        u_ref = mixer.reference(u_nom, u_h if human is not None else None)
        out = ctl.tick(k, t, p, ep if E else None, u_h if human is not None else None, u_ref)
        rec["t"][k] = t
        rec["p"][k] = p
        rec["yaw"][k] = plant.yaw
        rec["u"][k] = out.u
        rec["u_ref"][k] = u_ref
        rec["u_nom"][k] = u_nom
        rec["human"][k] = u_h
        rec["extra_p"][k] = ep
        rec["h"][k] = builder.values(p, ep if E else None)
        rec["status"][k] = out.status
        rec["solve"][k] = out.solve_time_s
        for key, val in out.extras.items():
            extra_series.setdefault(key, []).append(val)
        if late is None:
            for _ in range(scenario.substeps):
                plant.step(out.u)
        else:
            late.send(t, out.u)
            for s in range(scenario.substeps):
                plant.step(late.applied(t + s / scenario.sim.rate_hz))
        if writer is not None and (writer.due() or k == T - 1):
            part = _record(scenario, method, rec, names, k + 1)
            chunk = {key: val[written : k + 1] for key, val in part.arrays().items()}
            for key in RECORDED_SERIES:
                if key in extra_series:
                    chunk[key] = np.asarray(extra_series[key][written : k + 1])
            writer.append(chunk)
            written = k + 1
            writer.flush(part.summary())
        if show and (k % 25 == 0 or k == T - 1):
            _progress(k + 1, T, t, time.perf_counter() - t_wall)
    if show:
        sys.stderr.write("\n")
    extra_arrays, extra_summary = _distributed_metrics(extra_series, rec["u"])
    if getattr(ctl, "schedule", None) is not None:
        extra_summary["schedule"] = ctl.schedule
        if ctl.schedule == "lockstep":
            extra_summary["iterations_k"] = int(ctl.iterations)
    out = _record(scenario, method, rec, names, T)
    out.extra_arrays, out.extra_summary = extra_arrays, extra_summary
    if writer is not None:
        writer.finish(out)
    return out


class _LateCommands:
    """Commands reaching the plant late (``simulate(cmd_latency=...)``), held as the simulator
    process holds them."""

    WINDOW_PERIODS = CMD_WINDOW_PERIODS  # the simulator process's --cmd-max-age default

    def __init__(self, scenario: Scenario, latency: float, seed: int | None):
        n = scenario.n
        self.latency = float(latency)
        self.window = self.WINDOW_PERIODS / scenario.control.rate_hz
        self.rng = np.random.default_rng(np.random.SeedSequence([0 if seed is None else seed, 7]))
        self.pending: list[list[tuple[float, float, np.ndarray]]] = [[] for _ in range(n)]
        self.held = np.zeros((n, 2))
        self.stamp = np.full(n, -np.inf)

    def send(self, t: float, u: np.ndarray) -> None:
        for i, a in enumerate(self.rng.uniform(0.0, self.latency, len(self.pending))):
            self.pending[i].append((t + a, t, np.array(u[i], dtype=float)))

    def applied(self, now: float) -> np.ndarray:
        for i, box in enumerate(self.pending):
            arrived = [m for m in box if m[0] <= now + STAMP_EPS]
            if arrived:
                _, stamp, u = max(arrived, key=lambda m: m[1])  # the newest stamp, as the simulator
                if stamp >= self.stamp[i]:
                    self.stamp[i], self.held[i] = stamp, u
                self.pending[i] = [m for m in box if m[0] > now + STAMP_EPS]
        ok = command_applies(now - self.stamp, self.window)
        return np.where(ok[:, None], self.held, 0.0)


def _record(scenario: Scenario, method: str, rec: dict, names: list[str], k: int) -> Record:
    """The record of the first ``k`` ticks of the preallocated arrays ``rec`` (views)."""
    return Record(
        scenario=scenario.name,
        method=method,
        rate_hz=scenario.control.rate_hz,
        tolerance=scenario.safety.tolerance,
        t=rec["t"][:k], p=rec["p"][:k], yaw=rec["yaw"][:k], u=rec["u"][:k],
        u_ref=rec["u_ref"][:k], u_nom=rec["u_nom"][:k], human=rec["human"][:k],
        extra_p=rec["extra_p"][:k], h=rec["h"][:k], h_names=names, status=rec["status"][:k],
        solve_time_s=rec["solve"][:k],
        geometry=geometry(scenario),
        max_speed=scenario.safety.max_speed,
    )  # fmt: skip


RECORDED_SERIES = (
    "iterations", "messages", "message_bytes", "u_central", "trusting", "reaction_dropped",
)  # fmt: skip


def _distributed_metrics(series: dict[str, list], u: np.ndarray) -> tuple[dict, dict]:
    """Record arrays and summary entries of the distributed methods (absent for centralized)."""
    arrays = {k: np.asarray(series[k]) for k in RECORDED_SERIES if k in series}
    summary: dict = {}
    if "u_central" in arrays:
        gap = np.linalg.norm(u - arrays["u_central"], axis=2)
        summary["max_gap_to_centralized"] = float(gap.max()) if gap.size else 0.0
        summary["p50_gap_to_centralized"] = float(np.median(gap.max(axis=1))) if gap.size else 0.0
    for key, name in (
        ("messages_per_robot", "messages_per_tick"),
        ("bytes_per_robot", "bytes_per_tick"),
    ):
        if key in series:
            per = np.asarray(series[key]).ravel()
            summary[name] = (
                {"p50": float(np.median(per)), "max": float(per.max())} if per.size else {}
            )
    if "compute_s" in series:
        c = np.asarray(series["compute_s"]).ravel() * 1e6
        summary["compute_us_per_robot"] = {
            "p50": float(np.median(c)),
            "p99": float(np.percentile(c, 99)),
        }
    if "iterations" in series:
        it = np.asarray(series["iterations"]).ravel()
        summary["iterations"] = {"p50": float(np.median(it)), "max": int(it.max())}
    return arrays, summary


def _progress(k: int, total: int, t: float, wall: float) -> None:
    width = 30
    fill = int(width * k / max(total, 1))
    sys.stderr.write(
        f"\r[{'#' * fill}{'.' * (width - fill)}] {100 * k / max(total, 1):5.1f} %  t = {t:6.2f} s"
        f"  ({wall:5.1f} s wall)"
    )
    sys.stderr.flush()
