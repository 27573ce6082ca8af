"""Rerun logging (optional at run time, rate-limited): sinks, the web-viewer server, the world view.

Nothing here imports :mod:`rerun` until a sink other than ``off`` is opened (the import alone
costs about 0.5 s), and a disabled logger never builds an archetype: callers check
:attr:`WorldLogger.enabled` (or :meth:`WorldLogger.due`) first, which costs a comparison.

Sinks (``--rerun``):

- ``off``: nothing (the default).
- ``save:FILE``: write an ``.rrd`` file (read it back with ``rerun.chunk.RrdReader`` or open it
  with ``rerun FILE`` where there is a display).
- ``serve``: start the ``rerun`` CLI as a child process serving the web viewer and its gRPC
  proxy bound to 127.0.0.1 (``--serve-web --bind 127.0.0.1``), connect to it, print the
  address. The Python ``rr.serve_grpc`` / ``rr.serve_web_viewer`` bind 0.0.0.0 and take no
  host argument (checked with rerun-sdk 0.41), so they are not used. The server is the real
  binary in the
  ``rerun_cli`` package, not the ``rerun`` wrapper script (killing the wrapper would orphan the
  server); it runs in its own process group, which :meth:`RerunServer.stop` ends.
- ``connect:URL``: connect to a running viewer or server over gRPC
  (e.g. ``rerun+http://127.0.0.1:9876/proxy``).

The launcher's stream also sends a blueprint (:func:`blueprint`), so a viewer opens the
recording on a layout: the world view beside the barrier plots and |u - u_ref|, and tabs with
the run's timing series, its log and each agent's own series. With ``save:FILE`` it is stored
in the file (a blueprint store of the same application id, ``RrdReader.blueprints()``).

The native viewer is never spawned (there is no display here, and ``rr.spawn`` blocks for
seconds before failing). Every process of a run logs with the same recording id (the swarm
launcher passes one), so the viewer merges them into one recording.

Entities of the world view (:class:`WorldLogger`), all 2-D:

- static: ``world/arena`` (rectangle), ``world/wedge`` (its two sides), ``world/obstacles``
  (circles), ``series/h/<family>`` series names;
- per frame: ``world/robots`` (points with labels ``1..N``), ``world/heading`` (arrows),
  ``world/edges`` (formation edges coloured by the smaller normalised CM/OA barrier: red at
  zero, yellow at a quarter of its range, green beyond half), ``world/extra`` (extra agents)
  and ``world/extra/radius`` (their avoidance circles), ``world/human`` (the human command as
  an arrow at its robot), ``world/trails`` (recent positions per robot);
- time series (timelines ``sim_time`` and ``tick``): ``series/h/<family>`` (one series per row
  of the family: ``cm``, ``oa``, ``arena``, ...), ``series/u_dev`` (|u - u_ref| per robot),
  ``series/iterations`` and ``series/step_ms`` (per robot, from telemetry),
  ``series/age_ms/pose_to_cmd`` (per robot) and ``series/age_ms/truth`` (truth message age).
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbfmix.procs import free_port, stop_groups

DEFAULT_HZ = 10.0  # frames per second of wall time a process logs at most
APP_ID = "cbfmix"
TRAIL_POINTS = 60  # per robot (6 s at 10 Hz)
SINK_HELP = "off | save:FILE | serve | connect:URL"


class VizError(ValueError):
    """A bad ``--rerun`` sink or a Rerun server that would not start."""


@dataclass(frozen=True)
class Sink:
    kind: str  # "off" | "save" | "serve" | "connect"
    target: str = ""  # the file for save, the URL for connect

    @property
    def enabled(self) -> bool:
        return self.kind != "off"

    def __str__(self) -> str:
        return self.kind if not self.target else f"{self.kind}:{self.target}"


def parse_sink(spec: str | None) -> Sink:
    """``off``, ``save:FILE``, ``serve`` or ``connect:URL``; VizError otherwise."""
    spec = (spec or "off").strip()
    if spec in ("off", "", "none"):
        return Sink("off")
    if spec == "serve":
        return Sink("serve")
    kind, _, target = spec.partition(":")
    if kind == "save" and target:
        return Sink("save", target)
    if kind == "connect" and target:
        return Sink("connect", target)
    raise VizError(f"--rerun {spec!r}: expected {SINK_HELP}")


def child_sink(sink: Sink, name: str, grpc_url: str | None = None) -> str:
    """The ``--rerun`` value a child process of a run gets for the run's ``sink``.

    ``connect`` and ``serve`` become ``connect:`` the same gRPC URL (one server merges every
    process's data by recording id). ``save:FILE`` becomes ``save:`` a sibling file per process
    (``run.rrd`` -> ``run.agent-3.rrd``): processes cannot share one file, and the viewer merges
    files of the same recording id when they are opened together.
    """
    if sink.kind == "off":
        return "off"
    if sink.kind == "serve":
        return f"connect:{grpc_url}" if grpc_url else "off"
    if sink.kind == "connect":
        return str(sink)
    p = Path(sink.target)
    suffix = p.suffix or ".rrd"
    return f"save:{p.with_name(f'{p.stem}.{name}{suffix}')}"


# ------------------------------------------------------------------ the web-viewer server


def rerun_binary() -> str:
    """The real ``rerun`` executable of the installed SDK (not the Python wrapper script)."""
    try:
        import rerun_cli  # tiny package; does not import the SDK

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    import shutil

    found = shutil.which("rerun")
    if not found:
        raise VizError("--rerun serve: the rerun CLI is not installed (pip install rerun-sdk)")
    return found


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


class RerunServer:
    """``rerun --serve-web --bind 127.0.0.1`` as a child process (own process group)."""

    def __init__(
        self,
        *,
        grpc_port: int | None = None,
        web_port: int | None = None,
        log_file: str | os.PathLike | None = None,
        memory_limit: str = "25%",
    ):
        self.grpc_port = grpc_port or free_port()
        self.web_port = web_port or free_port()
        self.log_file = Path(log_file) if log_file else None
        self.memory_limit = memory_limit
        self.proc: subprocess.Popen | None = None

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        from urllib.parse import quote

        return f"http://127.0.0.1:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self, timeout: float = 20.0) -> RerunServer:
        cmd = [
            rerun_binary(),
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--port",
            str(self.grpc_port),
            "--web-viewer-port",
            str(self.web_port),
            "--server-memory-limit",
            self.memory_limit,
        ]
        out = open(self.log_file, "wb") if self.log_file else subprocess.DEVNULL  # noqa: SIM115
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        finally:
            if out is not subprocess.DEVNULL:
                out.close()
        end = time.monotonic() + timeout
        while not (_port_open(self.grpc_port) and _port_open(self.web_port)):
            if self.proc.poll() is not None:
                raise VizError(
                    f"rerun server exited with code {self.proc.returncode} before serving"
                    + (f" (log: {self.log_file})" if self.log_file else "")
                )
            if time.monotonic() > end:
                self.stop()
                raise VizError(f"rerun server did not serve on 127.0.0.1 within {timeout:g} s")
            time.sleep(0.05)
        return self

    def stop(self, grace: float = 1.0) -> None:
        """SIGTERM to the server's process group, SIGKILL after ``grace``, then reap."""
        if self.proc is None:
            return
        # and SIGKILL to anything left in its group (there should be nothing)
        stop_groups([self.proc], grace, sweep=True)
        self.proc = None


# ------------------------------------------------------------------ recording streams


def open_stream(
    sink: Sink, recording_id: str, *, app_id: str = APP_ID, grpc_url: str | None = None
):
    """A ``rerun.RecordingStream`` on ``sink`` (imports rerun), or None for ``off``.

    For ``serve`` pass the started server's ``grpc_url``.
    """
    if not sink.enabled:
        return None
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    if sink.kind == "save":
        Path(sink.target).parent.mkdir(parents=True, exist_ok=True)
        rec.save(sink.target)
    elif sink.kind == "connect":
        rec.connect_grpc(sink.target)
    elif sink.kind == "serve":
        if not grpc_url:
            raise VizError("--rerun serve: no server URL")
        rec.connect_grpc(grpc_url)
    return rec


class RateLimiter:
    """True at most ``hz`` times per second of (monotonic) wall time."""

    def __init__(self, hz: float = DEFAULT_HZ):
        self.period = 1.0 / hz if hz > 0 else math.inf
        self._next = -math.inf

    def due(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now < self._next:
            return False
        # schedule from now, not from the missed slot: a slow frame never causes a burst
        self._next = now + self.period
        return True


def _circle(c, r: float, n: int = 48) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], axis=1)


def _edge_colors(score: np.ndarray) -> np.ndarray:
    """RGB per edge from a normalised barrier score: 0 red, 0.25 yellow, >= 0.5 green."""
    s = np.clip(np.nan_to_num(score, nan=1.0) / 0.5, 0.0, 1.0)
    r = np.where(s < 0.5, 1.0, 2.0 * (1.0 - s))
    g = np.where(s < 0.5, 2.0 * s, 1.0)
    rgb = np.stack([r, g, np.zeros_like(s)], axis=1)
    return (rgb * 230 + 20).astype(np.uint8)


AGENT_TIMING = ("step_ms", "compute_ms", "state_wait_ms")
AGENT_SOLVER = ("iterations", "status", "late_rounds")


def _view_bounds(scenario) -> tuple[list[float], list[float]]:
    """x and y ranges of the world view: the arena with a margin, else the start and shape."""
    a = scenario.safety.arena
    if a is not None:
        pad = 0.05 * max(a.x_max - a.x_min, a.y_max - a.y_min)
        return [a.x_min - pad, a.x_max + pad], [a.y_min - pad, a.y_max + pad]
    pts = np.asarray(scenario.start, dtype=float).reshape(-1, 2)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.2 * max(float((hi - lo).max()), 1.0)
    return [float(lo[0] - pad), float(hi[0] + pad)], [float(lo[1] - pad), float(hi[1] + pad)]


def blueprint(scenario, row_names: list[str] | None = None):
    """The layout a viewer opens a recording with (``rerun.blueprint``; imports rerun).

    Left, the world view (arena, robots, edges coloured by their barriers, the human command);
    right, the barrier values (one plot per family present) and |u - u_ref| per robot; below,
    the launcher's timing series and log, and one tab per agent with that agent's own series
    (``agents/<id>/...``, written by ``cbfmix agent --rerun``).
    """
    import rerun.blueprint as rrb

    fams = list(dict.fromkeys(nm.split(":", 1)[0] for nm in (row_names or [])))
    x, y = _view_bounds(scenario)
    world = rrb.Spatial2DView(
        origin="/world", name="world", visual_bounds=rrb.VisualBounds2D(x_range=x, y_range=y)
    )
    barriers = [rrb.TimeSeriesView(origin=f"/series/h/{f}", name=f"h: {f}") for f in fams]
    deviation = rrb.TimeSeriesView(origin="/series/u_dev", name="|u - u_ref| per robot")
    right = rrb.Vertical(*barriers, deviation, name="barriers and deviation")
    launcher = rrb.Grid(
        rrb.TimeSeriesView(origin="/series/iterations", name="iterations per robot"),
        rrb.TimeSeriesView(origin="/series/step_ms", name="agent step [ms]"),
        rrb.TimeSeriesView(origin="/series/age_ms", name="ages [ms]"),
        rrb.TextLogView(origin="/log", name="launcher log"),
        name="run",
    )
    agents = []
    for i in range(1, scenario.n + 1):
        base = f"/agents/{i}"
        agents.append(
            rrb.Grid(
                rrb.TimeSeriesView(origin=f"{base}/h", name=f"robot {i}: h"),
                rrb.TimeSeriesView(origin=f"{base}/u_dev", name=f"robot {i}: |u - u_ref|"),
                rrb.TimeSeriesView(
                    origin=base,
                    contents=[f"{base}/{k}" for k in AGENT_TIMING],
                    name=f"robot {i}: timing [ms]",
                ),
                rrb.TimeSeriesView(
                    origin=base,
                    contents=[f"{base}/{k}" for k in AGENT_SOLVER],
                    name=f"robot {i}: solver",
                ),
                name=f"agent {i}",
            )
        )
    bottom = rrb.Tabs(launcher, *agents, name="per-agent series")
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(world, right, column_shares=[3, 2]),
            bottom,
            row_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class WorldLogger:
    """The world view and series of one run, logged to a sink at most ``hz`` frames per second.

    ``WorldLogger(scenario, Sink("off"), ...)`` is disabled: it imports nothing and
    :meth:`due` is always False, so a caller writes ``if viz.due(): viz.frame(...)``.
    """

    def __init__(
        self,
        scenario,
        sink: Sink,
        recording_id: str,
        *,
        hz: float = DEFAULT_HZ,
        grpc_url: str | None = None,
        row_names: list[str] | None = None,
    ):
        self.scenario = scenario
        self.sink = sink
        self.enabled = sink.enabled
        self.limiter = RateLimiter(hz)
        self.frames = 0
        self.log_time_s = 0.0  # wall time spent logging (for the run's report)
        self.rec = None
        if not self.enabled:
            return
        self.rr = __import__("rerun")
        self.rec = open_stream(sink, recording_id, grpc_url=grpc_url)
        n = scenario.n
        self.labels = [str(i + 1) for i in range(n)]
        self.trail: list[np.ndarray] = []
        self.row_names = list(row_names or [])
        fam = [nm.split(":", 1)[0] for nm in self.row_names]
        self.families: dict[str, np.ndarray] = {}
        for f in dict.fromkeys(fam):
            self.families[f] = np.array([k for k, x in enumerate(fam) if x == f], dtype=np.int64)
        self._edge_rows = self._edge_row_index()
        # the layout travels with the data: a viewer (or a saved file) opens on it
        self.rec.send_blueprint(blueprint(scenario, self.row_names))
        self._static()

    # ---- helpers
    def due(self, now: float | None = None) -> bool:
        return self.enabled and self.limiter.due(now)

    def _edge_row_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Per formation edge: its CM row and OA row in the row list (-1 if absent)."""
        idx = {nm: k for k, nm in enumerate(self.row_names)}
        cm, oa = [], []
        for a, b in np.asarray(self.scenario.edges, dtype=int).reshape(-1, 2):
            cm.append(idx.get(f"cm:{a + 1}-{b + 1}", -1))
            oa.append(idx.get(f"oa:{a + 1}-{b + 1}", -1))
        return np.array(cm, dtype=np.int64), np.array(oa, dtype=np.int64)

    def _static(self) -> None:
        rr, rec, scn = self.rr, self.rec, self.scenario
        s = scn.safety
        if s.arena is not None:
            a = s.arena
            box = [
                [a.x_min, a.y_min],
                [a.x_max, a.y_min],
                [a.x_max, a.y_max],
                [a.x_min, a.y_max],
                [a.x_min, a.y_min],
            ]
            rec.log("world/arena", rr.LineStrips2D([box], colors=[[120, 120, 120]]), static=True)
        if s.wedge is not None:
            k, c = s.wedge.slope, s.wedge.offset
            x0, x1 = (s.arena.x_min, s.arena.x_max) if s.arena is not None else (-10.0, 10.0)
            xs = np.array([x0, x1])
            upper = np.stack([xs, c - k * xs], axis=1)
            lower = np.stack([xs, k * xs - c], axis=1)
            rec.log(
                "world/wedge", rr.LineStrips2D([upper, lower], colors=[[200, 120, 40]]), static=True
            )
        if s.obstacles:
            rec.log(
                "world/obstacles",
                rr.LineStrips2D(
                    [_circle(o.center, o.radius) for o in s.obstacles], colors=[[90, 90, 200]]
                ),
                static=True,
            )
        for f, rows in self.families.items():
            names = [self.row_names[k].split(":", 1)[1] for k in rows]
            rec.log(f"series/h/{f}", rr.SeriesLines(names=names), static=True)
        rec.log("series/u_dev", rr.SeriesLines(names=self.labels), static=True)
        rec.log("series/iterations", rr.SeriesLines(names=self.labels), static=True)
        rec.log("series/step_ms", rr.SeriesLines(names=self.labels), static=True)
        rec.log("series/age_ms/pose_to_cmd", rr.SeriesLines(names=self.labels), static=True)

    # ---- a frame
    def frame(
        self,
        *,
        tick: int,
        t: float,
        p: np.ndarray,
        yaw: np.ndarray,
        extra_p: np.ndarray | None = None,
        h: np.ndarray | None = None,
        human: np.ndarray | None = None,
        u: np.ndarray | None = None,
        u_ref: np.ndarray | None = None,
        iterations: np.ndarray | None = None,
        step_ms: np.ndarray | None = None,
        pose_to_cmd_ms: np.ndarray | None = None,
        truth_age_ms: float | None = None,
    ) -> None:
        """Log one frame (call only when :meth:`due`). Arrays: p (N, 2), yaw (N,), h (M,),
        u and u_ref (N, 2), iterations, step_ms, pose_to_cmd_ms (N,) (NaN = unknown)."""
        if not self.enabled:
            return
        t0 = time.perf_counter()
        rr, rec, scn = self.rr, self.rec, self.scenario
        rec.set_time("sim_time", duration=float(t))
        rec.set_time("tick", sequence=int(tick))
        p = np.asarray(p, dtype=float)
        rec.log(
            "world/robots",
            rr.Points2D(p, radii=0.12, labels=self.labels, class_ids=np.arange(len(p))),
        )
        yaw = np.asarray(yaw, dtype=float)
        rec.log(
            "world/heading",
            rr.Arrows2D(origins=p, vectors=0.4 * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)),
        )
        edges = np.asarray(scn.edges, dtype=int).reshape(-1, 2)
        if len(edges):
            strips = np.stack([p[edges[:, 0]], p[edges[:, 1]]], axis=1)
            score = np.full(len(edges), np.inf)
            if h is not None:
                s = scn.safety
                cm, oa = self._edge_rows
                if s.cm_radius:
                    v = np.where(cm >= 0, h[np.maximum(cm, 0)] / s.cm_radius**2, np.inf)
                    score = np.minimum(score, v)
                if s.oa_radius:
                    v = np.where(oa >= 0, h[np.maximum(oa, 0)] / s.oa_radius**2, np.inf)
                    score = np.minimum(score, v)
            rec.log("world/edges", rr.LineStrips2D(list(strips), colors=_edge_colors(score)))
        if extra_p is not None and len(extra_p):
            ep = np.asarray(extra_p, dtype=float)
            rec.log(
                "world/extra",
                rr.Points2D(
                    ep,
                    radii=0.15,
                    colors=[[220, 60, 200]],
                    labels=[f"extra {k + 1}" for k in range(len(ep))],
                ),
            )
            rec.log(
                "world/extra/radius",
                rr.LineStrips2D(
                    [_circle(ep[k], e.radius) for k, e in enumerate(scn.extras)],
                    colors=[[220, 60, 200]],
                ),
            )
        if scn.human is not None and human is not None:
            hr = scn.human.robot
            rec.log(
                "world/human",
                rr.Arrows2D(
                    origins=[p[hr]],
                    vectors=[np.asarray(human)],
                    colors=[[40, 140, 255]],
                    labels=["human"],
                ),
            )
        self.trail.append(p.copy())
        if len(self.trail) > TRAIL_POINTS:
            del self.trail[0]
        if len(self.trail) > 1:
            tr = np.stack(self.trail, axis=1)  # (N, L, 2)
            rec.log("world/trails", rr.LineStrips2D(list(tr), colors=[[150, 150, 150]], radii=0.02))
        if h is not None and len(h):
            h = np.asarray(h, dtype=float)
            for f, rows in self.families.items():
                rec.log(f"series/h/{f}", rr.Scalars(h[rows]))
        if u is not None and u_ref is not None:
            dev = np.linalg.norm(np.asarray(u) - np.asarray(u_ref), axis=1)
            rec.log("series/u_dev", rr.Scalars(np.nan_to_num(dev)))
        for path, arr in (
            ("series/iterations", iterations),
            ("series/step_ms", step_ms),
            ("series/age_ms/pose_to_cmd", pose_to_cmd_ms),
        ):
            if arr is not None:
                rec.log(path, rr.Scalars(np.nan_to_num(np.asarray(arr, dtype=float))))
        if truth_age_ms is not None and math.isfinite(truth_age_ms):
            rec.log("series/age_ms/truth", rr.Scalars(float(truth_age_ms)))
        self.frames += 1
        self.log_time_s += time.perf_counter() - t0

    def text(self, message: str, level: str = "INFO") -> None:
        """A line in ``log/launcher`` (start, failures, shutdown)."""
        if self.enabled:
            self.rec.log("log/launcher", self.rr.TextLog(message, level=level))

    def close(self) -> None:
        """Flush and disconnect (the .rrd file is complete afterwards)."""
        if self.rec is None:
            return
        try:
            self.rec.flush()
        except Exception:  # noqa: BLE001
            pass
        try:
            self.rec.disconnect()
        except Exception as exc:  # noqa: BLE001
            print(f"cbfmix: rerun disconnect failed: {exc}", file=sys.stderr)
        self.rec = None
        self.enabled = False


class AgentLogger:
    """One agent's own series, logged from its process (``cbfmix agent --rerun SINK``).

    Entities, under ``agents/<id>/`` (timelines ``sim_time`` and ``tick``): ``h/<family>``, one
    plot per barrier family with a line per row of this robot (named as in records without the
    family: ``2-3``, ``2:x_max``, ...), ``u_dev`` (|u - u_ref|), ``status``, ``iterations``,
    ``step_ms`` (clock to command), ``compute_ms`` (solver calls), ``state_wait_ms`` (waiting
    for the neighbours' states) and ``late_rounds`` (solver steps that started at their
    deadline). The launcher's world view shares the recording id, so a viewer shows both.

    Logging never runs on the control path: :meth:`submit` appends the tick's telemetry dict to
    a list (at most ``hz`` per second of wall time), and a daemon thread sends what has
    gathered once per ``batch_s`` as columns (``send_columns``: one call per entity per batch
    instead of one per value). Measured on the 2-core K5 swarm, 8 s runs: logging every value
    with its own call cost about 70 more missed commands in 2000 (232 and 201 without agent
    logging, 284 and 292 with it); with batches the difference is inside the run-to-run spread
    (129-220 without, 227-230 with) and the agent files are 4x smaller.
    """

    def __init__(
        self, sink: Sink, recording_id: str, rid: int | tuple[int, ...], *, hz: float = DEFAULT_HZ,
        batch_s: float = 1.0,
    ):  # fmt: skip
        import threading

        self.sink = sink
        self.enabled = sink.enabled
        # one logger (one stream, one file) for every robot a process hosts, each robot under
        # its own entities and with its own rate limit
        self.rids = tuple(int(r) for r in rid) if isinstance(rid, (tuple, list)) else (int(rid),)
        self.rid = self.rids[0]
        self.logged = 0
        self.errors = 0
        self.rec = None
        if not self.enabled:
            return
        self.rr = __import__("rerun")
        self.rec = open_stream(sink, recording_id)
        self.limiters = {r: RateLimiter(hz) for r in self.rids}
        self.batch_s = float(batch_s)
        self._lock = threading.Lock()
        self._pending: list[dict] = []
        self._stop = threading.Event()
        self._series: dict[tuple[int, str], tuple[str, ...]] = {}
        self._thread = threading.Thread(
            target=self._run, name=f"rerun-agent-{self.rid}", daemon=True
        )
        self._thread.start()

    def submit(self, report: dict) -> None:
        """Keep one tick's telemetry fields (a plain dict); never blocks on Rerun."""
        lim = self.limiters.get(report.get("id", self.rid)) if self.enabled else None
        if lim is not None and lim.due():
            with self._lock:
                self._pending.append(report)

    def _run(self) -> None:
        while not self._stop.wait(self.batch_s):
            self._send()
        self._send()

    def _send(self) -> None:
        with self._lock:
            batch, self._pending = self._pending, []
        if not batch:
            return
        try:
            self._columns(batch)
            self.logged += len(batch)
        except Exception as exc:  # noqa: BLE001 - a viewer problem must not stop the robot
            self.errors += 1
            if self.errors <= 3:
                print(f"cbfmix agent {self.rid}: rerun logging failed: {exc}", file=sys.stderr)

    def _columns(self, batch: list[dict]) -> None:
        by_robot: dict[int, list[dict]] = {}
        for r in batch:
            by_robot.setdefault(int(r.get("id", self.rid)), []).append(r)
        for rid, reports in by_robot.items():
            self._robot_columns(rid, reports)

    def _robot_columns(self, rid: int, batch: list[dict]) -> None:
        rr, rec, base = self.rr, self.rec, f"agents/{rid}"
        ticks = np.array([int(r.get("tick", 0)) for r in batch], dtype=np.int64)
        stamps = np.array([float(r.get("stamp", 0.0)) for r in batch])

        def send(path: str, values: np.ndarray, keep: np.ndarray) -> None:
            if not keep.any():
                return
            idx = [
                rr.TimeColumn("tick", sequence=ticks[keep]),
                rr.TimeColumn("sim_time", duration=stamps[keep]),
            ]
            v = values[keep]
            col = rr.Scalars.columns(scalars=v.ravel())
            if v.ndim == 2:
                col = col.partition([v.shape[1]] * v.shape[0])
            rec.send_columns(path, indexes=idx, columns=col)

        # barrier rows: one entity per family; the row set of a robot is fixed by its view
        names = [tuple((r.get("h") or {}).keys()) for r in batch]
        for key in dict.fromkeys(names):
            if not key:
                continue
            keep = np.array([n == key for n in names])
            fams: dict[str, list[int]] = {}
            for c, name in enumerate(key):
                fams.setdefault(name.partition(":")[0], []).append(c)
            vals = np.array(
                [
                    [float(v) for v in r["h"].values()] if n == key else [0.0] * len(key)
                    for r, n in zip(batch, names, strict=True)
                ]
            )
            for fam, cols in fams.items():
                labels = tuple(key[c].partition(":")[2] for c in cols)
                if self._series.get((rid, fam)) != labels:
                    rec.log(f"{base}/h/{fam}", rr.SeriesLines(names=list(labels)), static=True)
                    self._series[(rid, fam)] = labels
                send(f"{base}/h/{fam}", vals[:, cols], keep)

        def scalar(fn) -> tuple[np.ndarray, np.ndarray]:
            out = []
            for r in batch:
                try:
                    out.append(float(fn(r)))
                except (KeyError, TypeError, ValueError, IndexError):
                    out.append(math.nan)
            a = np.array(out)
            return a, np.isfinite(a)

        for path, fn in (
            ("u_dev", lambda r: math.hypot(r["u"][0] - r["u_ref"][0], r["u"][1] - r["u_ref"][1])),
            ("status", lambda r: r["status"]),
            ("iterations", lambda r: r["iterations"]),
            ("step_ms", lambda r: 1e-3 * r["step_us"]),
            ("compute_ms", lambda r: 1e-3 * r["compute_us"]),
            ("state_wait_ms", lambda r: 1e-3 * r["waits_us"][0]),
            ("late_rounds", lambda r: r["timeouts"]),
        ):
            send(f"{base}/{path}", *scalar(fn))

    def close(self) -> None:
        """Send what is pending, stop the thread, flush and disconnect."""
        if not self.enabled:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as exc:  # noqa: BLE001
            print(f"cbfmix agent {self.rid}: rerun disconnect failed: {exc}", file=sys.stderr)
        self.rec = None
        self.enabled = False
