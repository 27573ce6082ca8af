"""Run records: the trace arrays of a run, its safety verdict, and their files on disk.

A record directory holds ``summary.json`` (the verdict a person reads) and ``trace.npz`` (T
control ticks, the first at t = 0 before any motion; N robots, E extra agents, M rows). The
array names and summary keys are a contract other tools read; see docs/records.md.

A *violation* is a tick where some row has h < -tolerance after that row was once >= 0 (robots
may start outside the safe set; a CBF only pulls them back at rate alpha). ``min_h`` per
family is taken over the same counted ticks. A robot whose applied speed leaves the speed box
(``safety.max_speed``) at a tick is a violation of that tick too.

The verdict word (:func:`verdict_word`) is SAFE only when the team was controlled: VIOLATED
(exit 1), STALLED (exit 4: agents stopped commanding beyond :data:`STALL_FRACTION` /
:data:`STALL_MAX_S`), UNTRUSTED (exit 5: ground truth that failed the launcher's checks). A run
is recorded as it goes (:class:`RecordWriter`: an append-only journal of CRC-framed msgpack
chunks, flushed at least every :data:`FLUSH_INTERVAL_S`); after a crash :func:`load_record`
reads everything up to the last flush and marks the verdict ``partial``.

``meta.json`` holds the geometry the plots draw (:func:`geometry`), robots numbered from 1 as in
the rest of the record (:data:`META_VERSION`; :func:`read_meta` reads older files). The text
summary (:func:`format_summary`) opens with one result line (:func:`result_line`). See
docs/records.md.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from cbfmix.core.barriers import FAMILY_NAMES
from cbfmix.core.status import Status
from cbfmix.errors import CbfmixError

TRACE_ARRAYS = (
    "t", "p", "yaw", "u", "u_ref", "u_nom", "human", "extra_p", "h", "h_names", "status",
)  # fmt: skip
ACTIVE_EPS = 1e-6  # |u - u_ref| above this counts as "the filter changed the command"
SPEED_RTOL = 1e-9  # relative tolerance of the speed-box check (as the simulator's)
# A run is STALLED when more than this share of its robot-ticks had no fresh command (no
# command received for the tick, or the agent's own pose was STALE), or when one robot went
# without a fresh command for longer than STALL_MAX_S of sim time in a row.
STALL_FRACTION = 0.10
STALL_MAX_S = 1.0  # [s] sim time
VERDICTS = ("SAFE", "VIOLATED", "STALLED", "UNTRUSTED")
EXIT_SAFE, EXIT_VIOLATED, EXIT_STALLED, EXIT_UNTRUSTED = 0, 1, 4, 5  # 2 is a usage error
EXIT_CODES = {"SAFE": EXIT_SAFE, "VIOLATED": EXIT_VIOLATED, "STALLED": EXIT_STALLED,
              "UNTRUSTED": EXIT_UNTRUSTED}  # fmt: skip


def family_of(name: str) -> str:
    return name.split(":", 1)[0]


@dataclass
class Verdict:
    min_h: dict[str, float | None]
    violations: int  # ticks with at least one violated (counted) row
    violated_rows: list[str]
    never_safe: list[str]  # rows that never reached h >= 0 (not counted; listed, not hidden)
    first_violation_t: float | None


def counted(h: np.ndarray) -> np.ndarray:
    """(T, M) mask of the ticks where each row counts: from the first tick it was >= 0 on."""
    return np.maximum.accumulate(h >= 0.0, axis=0) if len(h) else np.zeros(h.shape, bool)


def verdict(h: np.ndarray, names: list[str], t: np.ndarray, tolerance: float) -> Verdict:
    """Safety verdict of barrier values ``h`` (T, M)."""
    T, M = h.shape
    fams = np.array([family_of(n) for n in names]) if M else np.zeros(0, dtype=str)
    armed = counted(h)
    h_counted = np.where(armed, h, np.inf)
    bad = armed & (h < -tolerance)
    bad_ticks = bad.any(axis=1)
    min_h: dict[str, float | None] = {}
    for f in FAMILY_NAMES:
        sel = fams == f
        if not sel.any():
            continue
        v = float(h_counted[:, sel].min()) if T else np.inf
        min_h[f] = None if not np.isfinite(v) else v
    violated = [names[k] for k in np.flatnonzero(bad.any(axis=0))]
    never = [names[k] for k in np.flatnonzero(~armed[-1])] if T else []
    first = float(t[np.argmax(bad_ticks)]) if bad_ticks.any() else None
    return Verdict(min_h, int(bad_ticks.sum()), violated, never, first)


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else 0.0


def box_speed(u: np.ndarray) -> np.ndarray:
    """(T, N) speed in the speed box's norm, max(|vx|, |vy|), of (T, N, 2) velocities."""
    u = np.asarray(u, dtype=float)
    return np.abs(u).max(axis=-1) if u.size else np.zeros(u.shape[:-1])


def speed_check(speed: np.ndarray, max_speed: float | None) -> dict:
    """Speed-box violations of (T, N) applied speeds: ticks, robots (1-based), largest speed.

    A non-finite speed is a violation (nothing bounds it)."""
    T = speed.shape[0]
    if max_speed is None or speed.size == 0:
        return {"ticks": np.zeros(T, dtype=bool), "robots": [], "max": _finite_max(speed)}
    with np.errstate(invalid="ignore"):
        over = ~(speed <= max_speed * (1.0 + SPEED_RTOL))
    return {
        "ticks": over.any(axis=1),
        "robots": [int(i) + 1 for i in np.flatnonzero(over.any(axis=0))],
        "max": _finite_max(speed),
    }


def _finite_max(x: np.ndarray) -> float | None:
    x = np.asarray(x, dtype=float)
    if not x.size:
        return None
    return float("inf") if not np.isfinite(x).all() else float(x.max())


def stall_check(cmd_received: np.ndarray | None, status: np.ndarray, rate_hz: float) -> dict:
    """Whether the team was controlled: robot-ticks without a fresh command (none received for
    the tick, or the agent reported its own pose STALE), their share, and the longest run of
    them per robot; ``stalled`` against :data:`STALL_FRACTION` and :data:`STALL_MAX_S`."""
    T, N = status.shape
    fresh = status != int(Status.STALE)
    if cmd_received is not None:
        fresh = fresh & np.asarray(cmd_received, dtype=bool)
    missing = ~fresh
    edges = np.diff(
        np.vstack([np.zeros((1, N)), missing, np.zeros((1, N))]).astype(np.int8), axis=0
    )
    longest = np.zeros(N, dtype=np.int64)
    for i in range(N):  # runs of missing ticks: from each rising edge to the next falling one
        starts, ends = np.flatnonzero(edges[:, i] == 1), np.flatnonzero(edges[:, i] == -1)
        longest[i] = int((ends - starts).max()) if starts.size else 0
    frac = float(missing.mean()) if missing.size else 0.0
    longest_s = longest / rate_hz
    over = [int(i) + 1 for i in np.flatnonzero(longest_s > STALL_MAX_S)]
    return {
        "stalled": bool(frac > STALL_FRACTION or over),
        "uncommanded_robot_ticks": int(missing.sum()),
        "uncommanded_fraction": frac,
        "longest_gap_s": float(longest_s.max()) if N else 0.0,
        "robots_over_gap": over,
        "bound": {"fraction": STALL_FRACTION, "gap_s": STALL_MAX_S},
    }


def verdict_word(s: dict) -> str:
    """SAFE, VIOLATED, STALLED or UNTRUSTED from a summary (the first that applies of
    UNTRUSTED, VIOLATED, STALLED: untrusted truth makes every other judgement void)."""
    if any(int(v) for v in (s.get("untrusted_truth") or {}).values()):
        return "UNTRUSTED"
    if s.get("violations"):
        return "VIOLATED"
    if (s.get("stall") or {}).get("stalled"):
        return "STALLED"
    return "SAFE"


def exit_code(s: dict) -> int:
    """The process exit code of a summary's verdict (0 SAFE, 1 VIOLATED, 4 STALLED,
    5 UNTRUSTED)."""
    return EXIT_CODES[verdict_word(s)]


# ------------------------------------------------------------------ meta.json

# meta.json's format. 2: robots numbered from 1 (``edges``, ``human_robot``), as in h_names and
# every summary; 1 (records without ``meta_version``): numbered from 0. Readers go through
# :func:`read_meta`, which turns a version 1 file into version 2.
META_VERSION = 2


def geometry(scenario) -> dict:
    """What the plots draw (plain JSON types): arena, wedge, obstacles, the formation edges and
    the human robot (robots numbered from 1), radii and the formation shape (one row per robot,
    in robot order)."""
    s = scenario.safety
    return {
        "arena": None
        if s.arena is None
        else [s.arena.x_min, s.arena.x_max, s.arena.y_min, s.arena.y_max],
        "wedge": None if s.wedge is None else [s.wedge.slope, s.wedge.offset],
        "obstacles": [[float(o.center[0]), float(o.center[1]), o.radius] for o in s.obstacles],
        "edges": [[int(i) + 1, int(j) + 1] for i, j in np.asarray(scenario.edges).reshape(-1, 2)],
        "cm_radius": s.cm_radius,
        "oa_radius": s.oa_radius,
        "extra_radius": [e.radius for e in scenario.extras],
        "human_robot": None if scenario.human is None else int(scenario.human.robot) + 1,
        "shape": scenario.shape.tolist(),
    }


def meta_json(rate_hz: float, geometry: dict) -> dict:
    """The content of meta.json (``geometry`` as :func:`geometry` builds it)."""
    return {"meta_version": META_VERSION, "rate_hz": rate_hz, "geometry": geometry}


def _robot_number(v, where: str, first: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < first:
        raise CbfmixError(f"{where}: must be a robot number (from {first}), got {v!r}")
    return int(v)


def read_meta(meta: dict, source: str | os.PathLike = "meta.json") -> dict:
    """meta.json as this version reads it (:data:`META_VERSION`): a file without
    ``meta_version`` (written before robots were numbered from 1 in it) gets its ``edges`` and
    ``human_robot`` renumbered from 1. A version this cbfmix does not know, or edges that are
    not pairs of robot numbers, is an error naming ``source``."""
    version = meta.get("meta_version", 1)
    if isinstance(version, bool) or version not in (1, META_VERSION):
        raise CbfmixError(
            f"{source}: meta_version {version!r} is not one this cbfmix reads"
            f" (1 or {META_VERSION}; a newer cbfmix wrote it?)"
        )
    out = {**meta, "meta_version": META_VERSION}
    g = meta.get("geometry")
    if not isinstance(g, dict):
        return out
    first = 0 if version == 1 else 1  # how the file numbers robots
    shift = 1 - first
    g = dict(g)
    edges = g.get("edges")
    if edges is not None:
        if not isinstance(edges, list) or any(
            not isinstance(e, (list, tuple)) or len(e) != 2 for e in edges
        ):
            raise CbfmixError(f"{source}: geometry.edges must be a list of robot pairs")
        where = f"{source}: geometry.edges"
        g["edges"] = [[_robot_number(v, where, first) + shift for v in e] for e in edges]
    if g.get("human_robot") is not None:
        where = f"{source}: geometry.human_robot"
        g["human_robot"] = _robot_number(g["human_robot"], where, first) + shift
    out["geometry"] = g
    return out


CORE_ARRAYS = ("t", "p", "yaw", "u", "u_ref", "u_nom", "human", "extra_p", "h", "status",
               "solve_time_us")  # fmt: skip


@dataclass
class Record:
    """Everything a run produced. Arrays are (T, ...) with T control ticks."""

    scenario: str
    method: str
    rate_hz: float
    tolerance: float
    t: np.ndarray
    p: np.ndarray
    yaw: np.ndarray
    u: np.ndarray
    u_ref: np.ndarray
    u_nom: np.ndarray
    human: np.ndarray
    extra_p: np.ndarray
    h: np.ndarray
    h_names: list[str]
    status: np.ndarray
    solve_time_s: np.ndarray  # (T,) filter step time (build + solve) per tick
    extra_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    extra_summary: dict = field(default_factory=dict)
    # arena, wedge, obstacles, edges, radii (for plots): as :func:`geometry` builds it
    geometry: dict = field(default_factory=dict)
    max_speed: float | None = None  # safety.max_speed: the speed box of the applied commands
    partial: bool = False  # the run did not end (a record read back from its journal)

    @property
    def steps(self) -> int:
        return int(self.t.shape[0])

    def verdict(self) -> Verdict:
        return verdict(self.h, self.h_names, self.t, self.tolerance)

    def applied_speed(self) -> np.ndarray:
        """(T, N) box-norm speed actually applied: the ``speed`` array if the record has one
        (swarm: the largest over the tick's sim steps, from the simulator's truth), else |u|."""
        sp = self.extra_arrays.get("speed")
        return np.asarray(sp, dtype=float) if sp is not None else box_speed(self.u)

    def header(self) -> dict:
        """What a journal needs besides the arrays (plain JSON types)."""
        return {
            "scenario": self.scenario, "method": self.method, "rate_hz": self.rate_hz,
            "tolerance": self.tolerance, "h_names": list(self.h_names),
            "max_speed": self.max_speed,
        }  # fmt: skip

    def arrays(self) -> dict[str, np.ndarray]:
        """The trace arrays under their trace.npz names (without ``h_names``)."""
        out = {
            "t": self.t, "p": self.p, "yaw": self.yaw, "u": self.u, "u_ref": self.u_ref,
            "u_nom": self.u_nom, "human": self.human, "extra_p": self.extra_p, "h": self.h,
            "status": self.status, "solve_time_us": self.solve_time_s * 1e6,
        }  # fmt: skip
        out.update(self.extra_arrays)
        return out

    @classmethod
    def from_arrays(
        cls, header: dict, arrays: dict[str, np.ndarray], geometry: dict | None = None
    ) -> Record:
        """A record from a journal header and trace arrays (as :meth:`arrays` names them)."""
        missing = [k for k in CORE_ARRAYS if k not in arrays]
        if missing:
            raise CbfmixError(f"record arrays missing: {', '.join(missing)}")
        a = arrays
        return cls(
            scenario=str(header["scenario"]), method=str(header["method"]),
            rate_hz=float(header["rate_hz"]), tolerance=float(header["tolerance"]),
            t=a["t"], p=a["p"], yaw=a["yaw"], u=a["u"], u_ref=a["u_ref"], u_nom=a["u_nom"],
            human=a["human"], extra_p=a["extra_p"], h=a["h"],
            h_names=[str(n) for n in header["h_names"]], status=a["status"],
            solve_time_s=np.asarray(a["solve_time_us"], dtype=float) * 1e-6,
            extra_arrays={k: v for k, v in a.items() if k not in CORE_ARRAYS},
            geometry=geometry or {}, max_speed=header.get("max_speed"),
        )  # fmt: skip

    def summary(self) -> dict:
        v = self.verdict()
        dev = np.linalg.norm(self.u - self.u_ref, axis=2)
        us = self.solve_time_s * 1e6
        sp = speed_check(self.applied_speed(), self.max_speed)
        row_bad = np.zeros(self.steps, dtype=bool)
        if v.violations:
            row_bad = (counted(self.h) & (self.h < -self.tolerance)).any(axis=1)
        bad = row_bad | sp["ticks"]
        first = float(self.t[np.argmax(bad)]) if bad.any() else None
        cmd = self.extra_arrays.get("cmd_received")
        out = {
            "scenario": self.scenario,
            "method": self.method,
            "steps": self.steps,
            "duration_s": self.steps / self.rate_hz,
            "min_h": v.min_h,
            "violations": int(bad.sum()),
            "filter_active_fraction": float((dev > ACTIVE_EPS).mean()) if dev.size else 0.0,
            "solve_time_us": {"p50": _pct(us, 50), "p99": _pct(us, 99)},
            "fallbacks": int((self.status != 0).sum()),
            "violated_rows": v.violated_rows,
            "rows_never_safe": v.never_safe,
            "first_violation_t": first,
            "tolerance": self.tolerance,
            "max_speed": self.max_speed,
            "speed_violations": int(sp["ticks"].sum()),
            "speed_violated_robots": sp["robots"],
            "max_applied_speed": sp["max"],
            "stall": stall_check(cmd, self.status, self.rate_hz),
            "untrusted_truth": {},
        }
        for key in ("trusting", "reaction_dropped"):  # (T, N) flags of a fallback
            flags = self.extra_arrays.get(key)
            if flags is not None:
                out[f"{key}_robot_ticks"] = int(np.count_nonzero(flags))
                out[f"{key}_fraction"] = float(np.mean(flags)) if flags.size else 0.0
        out.update(self.extra_summary)
        out["partial"] = bool(self.partial)
        out["verdict"] = verdict_word(out)
        return out

    def write(self, directory: str | os.PathLike) -> Path:
        """Write summary.json and trace.npz into ``directory`` (created; files replaced)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        arrays = self.arrays()
        arrays["h_names"] = np.array(self.h_names, dtype=str)
        tmp = d / "trace.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, d / "trace.npz")
        _write_json(d / "summary.json", self.summary())
        _write_json(d / "meta.json", meta_json(self.rate_hz, self.geometry))
        return d


def _write_json(path: Path, data: dict) -> None:
    """Atomically (a reader sees the old file or the new one, never half of one)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def load_trace(directory: str | os.PathLike) -> dict[str, np.ndarray]:
    """The trace arrays of a record: trace.npz, or for a run that did not end its journal."""
    d = Path(directory)
    if (d / JOURNAL).exists() or not (d / "trace.npz").exists():
        return load_record(d).trace
    with np.load(d / "trace.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# ------------------------------------------------------------------ the journal

JOURNAL = "trace.journal"
FLUSH_INTERVAL_S = 0.5  # [s] wall: the writer flushes (and fsyncs) at least this often
_MAGIC = b"CBFJ"
_FRAME = struct.Struct("<4sII")  # magic, payload length, crc32 of the payload
MAX_FRAME = 1 << 30


def _pack_arrays(arrays: dict[str, np.ndarray]) -> dict:
    out = {}
    for k, v in arrays.items():
        a = np.ascontiguousarray(v)
        if a.dtype.kind not in "biuf":
            raise CbfmixError(f"journal: array {k!r} has dtype {a.dtype} (numbers only)")
        out[k] = [a.dtype.str, list(a.shape), a.tobytes()]
    return out


def _unpack_arrays(packed: dict) -> dict[str, np.ndarray]:
    out = {}
    for k, (dt, shape, raw) in packed.items():
        out[str(k)] = np.frombuffer(raw, dtype=np.dtype(dt)).reshape(shape).copy()
    return out


def _frame(obj: dict) -> bytes:
    payload = msgpack.packb(obj, use_bin_type=True)
    return _FRAME.pack(_MAGIC, len(payload), zlib.crc32(payload)) + payload


class RecordWriter:
    """Writes a record as the run goes, so that a killed writer leaves a readable record.

    At start: ``meta.json`` (atomic), ``summary.json`` (``partial: true``) and the journal
    ``trace.journal`` with one header frame; stale ``trace.npz``/``summary.json`` of an earlier
    run in the directory are removed first. :meth:`append` buffers ticks; :meth:`flush` writes
    the buffered ticks as one frame (``write``, ``flush``, ``fsync``) and then the summary so
    far (atomic replace). :meth:`finish` writes the final ``trace.npz``/``summary.json``
    (the unchanged contract) and only then removes the journal.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        header: dict,
        geometry: dict,
        *,
        flush_interval: float = FLUSH_INTERVAL_S,
        fsync: bool = True,
    ):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        for stale in ("trace.npz", "summary.json", JOURNAL):
            (self.dir / stale).unlink(missing_ok=True)
        self.header = dict(header)
        self.flush_interval = float(flush_interval)
        self.fsync = fsync
        self.ticks = 0  # ticks written to the journal
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_n = 0
        self._names: tuple[str, ...] | None = None
        _write_json(self.dir / "meta.json", meta_json(header["rate_hz"], geometry))
        self._f = open(self.dir / JOURNAL, "wb")  # noqa: SIM115 - held for the run
        self._write(_frame({"header": self.header}))
        self.write_summary({**_empty_summary(self.header), "partial": True})
        self._t_flush = time.monotonic()

    @property
    def path(self) -> Path:
        return self.dir / JOURNAL

    def append(self, arrays: dict[str, np.ndarray]) -> None:
        """Buffer n new ticks: every array (n, ...), the same names in every call."""
        names = tuple(sorted(arrays))
        if self._names is None:
            self._names = names
        elif names != self._names:
            raise CbfmixError(f"journal: arrays {names} differ from the first chunk's")
        ns = {int(np.shape(v)[0]) for v in arrays.values()}
        if len(ns) != 1:
            raise CbfmixError(f"journal: arrays of different lengths {sorted(ns)}")
        n = ns.pop()
        if n:
            self._pending.append({k: np.asarray(v) for k, v in arrays.items()})
            self._pending_n += n

    def due(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return now - self._t_flush >= self.flush_interval

    def flush(self, summary: dict | None = None) -> None:
        """The buffered ticks as one frame on disk, then ``summary`` (marked partial)."""
        if self._pending_n:
            chunk = {k: np.concatenate([c[k] for c in self._pending]) for k in self._pending[0]}
            self._write(_frame({"k0": self.ticks, "n": self._pending_n,
                                "arrays": _pack_arrays(chunk)}))  # fmt: skip
            self.ticks += self._pending_n
            self._pending, self._pending_n = [], 0
        if summary is not None:
            self.write_summary({**summary, "partial": True})
        self._t_flush = time.monotonic()

    def write_summary(self, summary: dict) -> None:
        _write_json(self.dir / "summary.json", summary)

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def finish(self, record: Record) -> Path:
        """The final record (trace.npz, summary.json, meta.json as ever); the journal goes."""
        self.close()
        record.write(self.dir)
        self.path.unlink(missing_ok=True)
        return self.dir

    def close(self) -> None:
        """Flush what is buffered and close the journal (it stays: the record is partial)."""
        if not self._f.closed:
            self.flush()
            self._f.close()


def _empty_summary(header: dict) -> dict:
    return {
        "scenario": header["scenario"], "method": header["method"], "steps": 0,
        "duration_s": 0.0, "min_h": {}, "violations": 0, "tolerance": header["tolerance"],
        "verdict": "SAFE",
    }  # fmt: skip


@dataclass
class JournalRead:
    header: dict
    arrays: dict[str, np.ndarray]
    chunks: int
    ignored_bytes: int  # a torn or corrupt tail after the last whole frame (not an error)


def read_journal(path: str | os.PathLike) -> JournalRead:
    """Every whole frame of a journal up to the first torn, corrupt or inconsistent one."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CbfmixError(f"{path}: unreadable journal: {exc.strerror or exc}") from None
    pos, header, chunks = 0, None, []
    names = None
    ticks = 0
    while pos + _FRAME.size <= len(data):
        magic, length, crc = _FRAME.unpack_from(data, pos)
        end = pos + _FRAME.size + length
        if magic != _MAGIC or length > MAX_FRAME or end > len(data):
            break
        payload = data[pos + _FRAME.size : end]
        if zlib.crc32(payload) != crc:
            break
        try:
            obj = msgpack.unpackb(payload, raw=False)
            if header is None:
                header = dict(obj["header"])
            else:
                if int(obj["k0"]) != ticks:
                    break
                arrays = _unpack_arrays(obj["arrays"])
                n = int(obj["n"])
                if names is None:
                    names = set(arrays)
                if set(arrays) != names or any(a.shape[0] != n for a in arrays.values()):
                    break
                chunks.append(arrays)
                ticks += n
        except (KeyError, TypeError, ValueError, msgpack.UnpackException):
            break
        pos = end
    if header is None:
        raise CbfmixError(f"{path}: not a cbfmix journal (no readable header frame)")
    joined = {k: np.concatenate([c[k] for c in chunks]) for k in names} if chunks else {}
    return JournalRead(header, joined, len(chunks), len(data) - pos)


@dataclass
class Loaded:
    """A record directory as read back: a finished record, or a partial one from its journal."""

    path: Path
    summary: dict
    meta: dict  # as :func:`read_meta` reads it: the current META_VERSION, robots from 1
    trace: dict[str, np.ndarray]  # trace.npz's names, with h_names
    partial: bool


def _read_json(file: Path) -> dict:
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CbfmixError(f"{file}: unreadable JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CbfmixError(f"{file}: must hold a JSON object")
    return data


def load_record(directory: str | os.PathLike) -> Loaded:
    """Read a record directory. If it holds a journal (the run did not finish: killed, or still
    running) the trace is everything up to the journal's last whole frame and the summary's
    verdict keys are recomputed from it, ``partial: true``; the summary's other keys (those only
    the writer knew, such as untrusted truth) are kept from the last summary.json written."""
    d = Path(directory)
    if not d.is_dir():
        what = "is not a directory" if d.exists() else "does not exist"
        raise CbfmixError(
            f"{d}: no record here (the path {what}); write one with "
            f"`cbfmix simulate SCENARIO --record {d}`"
        )
    if (d / JOURNAL).exists():
        j = read_journal(d / JOURNAL)
        meta = _read_json(d / "meta.json") if (d / "meta.json").is_file() else {}
        meta = read_meta(meta, d / "meta.json")
        old = {}
        if (d / "summary.json").is_file():
            try:
                old = _read_json(d / "summary.json")
            except CbfmixError:
                old = {}  # the summary is rewritten as the run goes; the journal is the source
        if not j.arrays:
            raise CbfmixError(f"{d / JOURNAL}: partial record with no tick written yet")
        rec = Record.from_arrays(j.header, j.arrays, meta.get("geometry"))
        rec.partial = True
        summary = {**old, **rec.summary()}
        for key in ("untrusted_truth",):
            if key in old:
                summary[key] = old[key]
        summary["journal"] = {"chunks": j.chunks, "ignored_bytes": j.ignored_bytes}
        summary["verdict"] = verdict_word(summary)
        trace = dict(j.arrays)
        trace["h_names"] = np.array(rec.h_names, dtype=str)
        meta.setdefault("rate_hz", rec.rate_hz)
        return Loaded(d, summary, meta, trace, True)
    missing = [f for f in ("summary.json", "meta.json", "trace.npz") if not (d / f).is_file()]
    if missing:
        raise CbfmixError(f"{d}: incomplete record: missing {', '.join(missing)}")
    summary = _read_json(d / "summary.json")
    meta = read_meta(_read_json(d / "meta.json"), d / "meta.json")
    try:
        with np.load(d / "trace.npz", allow_pickle=False) as z:
            trace = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise CbfmixError(f"{d / 'trace.npz'}: unreadable trace: {exc}") from None
    return Loaded(d, summary, meta, trace, bool(summary.get("partial", False)))


def finalize(directory: str | os.PathLike) -> Loaded:
    """Turn a partial record (a journal) into trace.npz + summary.json (``partial: true``), the
    files other tools read; the journal is removed once they are written. A finished record is
    left as it is."""
    rec = load_record(directory)
    d = rec.path
    if not (d / JOURNAL).exists():
        return rec
    arrays = dict(rec.trace)
    tmp = d / "trace.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, d / "trace.npz")
    _write_json(d / "summary.json", rec.summary)
    if not (d / "meta.json").exists():
        _write_json(d / "meta.json", rec.meta)
    (d / JOURNAL).unlink()
    return load_record(d)


def format_min_h(v: float | None, tol: float | None, *, short: bool = False) -> str:
    """A family's min h for the text summary: four decimals, except that a value which rounds
    to zero keeps its digits (``-3.1e-06``), and one below zero but within the tolerance says
    so, so that ``-0.0000`` never reads as a violation (``short``: ``(within tol 0.01)``, for
    :func:`result_line`)."""
    if v is None:
        return "never safe"
    text = f"{v:+.4f}" if abs(v) >= 5e-5 or v == 0.0 else f"{v:+.1e}"
    if v < 0.0 and tol is not None and v >= -tol:
        text += f" (within tol {tol:g})" if short else f" (within the tolerance {tol:g})"
    return text


def _num(v: float) -> str:
    """A non-negative value as :func:`format_min_h` prints it, without the sign."""
    return format_min_h(v, None).lstrip("+")


def _ms(us: float) -> str:
    """Microseconds as milliseconds, with the digits that matter."""
    x = us / 1e3
    return f"{x:.0f} ms" if x >= 10 else f"{x:.2f} ms" if x >= 0.1 else f"{x:.3f} ms"


def _field(s: dict, key: str) -> float | None:
    """``s[key]`` as a finite number, or None when the summary lacks it (or it is no number)."""
    v = s.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        return None
    return float(v)


def _stat(s: dict, key: str, q: str) -> float | None:
    """``s[key][q]`` (a percentile of a summary entry) as :func:`_field` reads it."""
    d = s.get(key)
    return _field(d, q) if isinstance(d, dict) else None


def _rounds(method: str) -> bool:
    """Whether K (lockstep rounds per tick) means something for ``method``."""
    from cbfmix.core.distributed import registry

    spec = registry.METHODS.get(method)
    return spec is None or spec.rounds


def result_line(summary: dict) -> str:
    """One line that states a run as a paper's result line: method, schedule, K, the gap to
    centralized (p50 over ticks of the largest robot's, and the max), messages and bytes per
    robot per tick (p50), compute p50 per robot (centralized: the team QP's step time), min h
    per family, violations and the verdict. Fields the summary lacks are left out, never
    printed as zeros. Takes the dict ``cbfmix simulate`` and ``cbfmix swarm`` write to
    summary.json."""
    s = summary
    method = str(s.get("method", "?"))
    head = [method]
    schedule = s.get("schedule")
    if schedule:
        head.append(str(schedule))
    k = s.get("iterations_k")
    rounds = _rounds(method)  # a round-free method (half, consensus) has no K to state
    if rounds and schedule == "pipelined":
        head.append("K=1/tick")
    elif rounds and isinstance(k, int) and not isinstance(k, bool):
        used = _stat(s, "iterations", "p50")
        head.append(f"K={k}" + (f" (p50 {used:g})" if used is not None and used < k else ""))
    parts = [" ".join(head)]
    p50, mx = _field(s, "p50_gap_to_centralized"), _field(s, "max_gap_to_centralized")
    if p50 is not None or mx is not None:
        gap = ["gap"]
        if p50 is not None:
            gap.append(f"p50 {_num(p50)}")
        if mx is not None:
            gap.append(f"max {_num(mx)}")
        parts.append(" ".join(gap) + " m/s")
    msg, nbytes = _stat(s, "messages_per_tick", "p50"), _stat(s, "bytes_per_tick", "p50")
    if msg is not None or nbytes is not None:
        traffic = [f"{msg:.1f} msg"] if msg is not None else []
        traffic += [f"{nbytes:.0f} B"] if nbytes is not None else []
        parts.append(" ".join(traffic) + " /robot/tick")
    compute = _stat(s, "compute_us_per_robot", "p50")
    if compute is not None:
        parts.append(f"compute p50 {_ms(compute)}")
    elif method == "centralized" and _stat(s, "solve_time_us", "p50") is not None:
        parts.append(f"solve p50 {_ms(_stat(s, 'solve_time_us', 'p50'))} (team QP)")
    min_h = s.get("min_h")
    if isinstance(min_h, dict) and min_h:
        tol = _field(s, "tolerance")
        parts.append(
            "min h " + " ".join(f"{f} {format_min_h(v, tol, short=True)}" for f, v in min_h.items())
        )
    v = s.get("violations")
    if isinstance(v, int) and not isinstance(v, bool):
        parts.append(f"{v} violation{'' if v == 1 else 's'}")
    word = s.get("verdict") or verdict_word(s)
    parts.append(f"{word} (partial)" if s.get("partial") else str(word))
    return "result: " + " | ".join(parts)


def _uncertified(method: str) -> bool:
    """A distributed method whose commands are not certified for the sampled-data rows."""
    from cbfmix.core.distributed import registry

    spec = registry.METHODS.get(method)
    return spec is not None and not spec.certifies


def format_summary(s: dict) -> str:
    """The verdict a person reads at the end of a run."""
    method = s["method"]
    if s.get("schedule") == "pipelined":
        method += " (pipelined: one exchange per tick)"
    elif s.get("schedule") == "lockstep" and not _rounds(method):
        method += " (lockstep)"  # a round-free method: no K
    elif s.get("schedule") == "lockstep":
        method += f" (lockstep, K = {s.get('iterations_k', '?')})"
    lines = [
        result_line(s),
        f"scenario {s['scenario']}  method {method}  {s['steps']} ticks ({s['duration_s']:.1f} s)",
    ]
    if s.get("partial"):
        lines.append("  PARTIAL record: the run did not end; the verdict is the verdict so far")
    if _uncertified(s["method"]):
        lines.append(
            f"  note: {s['method']} keeps a continuous-time condition only; under the zero-order"
            " hold it can cross a row with OK commands (docs/safety-filter.md)"
        )
    lines.append("  min h per family (counted ticks):")
    tol = s.get("tolerance")
    for f, v in s["min_h"].items():
        lines.append(f"    {f:<9} {format_min_h(v, tol)}")
    word = s.get("verdict") or verdict_word(s)
    lines.append(f"  violations: {s['violations']} ticks  -> {word}")
    if s.get("violated_rows"):
        lines.append(f"    rows: {', '.join(s['violated_rows'][:10])}")
    if s.get("speed_violations"):
        lines.append(
            f"    speed above max_speed {s.get('max_speed')} m/s: {s['speed_violations']} ticks,"
            f" robots {s.get('speed_violated_robots')} (largest {s.get('max_applied_speed')})"
        )
    if s.get("rows_never_safe"):
        lines.append(
            f"  rows that never entered the safe set: {', '.join(s['rows_never_safe'][:10])}"
        )
    st = s.get("stall") or {}
    if st.get("uncommanded_robot_ticks") or st.get("stalled"):
        lines.append(
            f"  {'STALLED' if st.get('stalled') else 'uncommanded'}:"
            f" {st.get('uncommanded_robot_ticks', 0)} robot-ticks without a fresh command"
            f" ({100 * st.get('uncommanded_fraction', 0.0):.1f} %, bound"
            f" {100 * STALL_FRACTION:g} %), longest gap {st.get('longest_gap_s', 0.0):.2f} s"
            f" (bound {STALL_MAX_S:g} s)"
            + (f", robots {st['robots_over_gap']}" if st.get("robots_over_gap") else "")
        )
    ut = {k: v for k, v in (s.get("untrusted_truth") or {}).items() if v}
    if ut:
        lines.append(
            "  UNTRUSTED truth (refused, the verdict cannot be trusted): "
            + ", ".join(f"{k} {v}" for k, v in ut.items())
        )
    lines.append(f"  fallbacks: {s['fallbacks']} robot-ticks with a nonzero status")
    if s.get("trusting_robot_ticks"):
        n, share = s["trusting_robot_ticks"], 100.0 * s.get("trusting_fraction", 0.0)
        lines.append(
            f"  trusting: {n} robot-ticks ({share:.1f} %) OK only if every partner's command"
            " lands on time (no standstill-safe command existed)"
        )
    if s.get("reaction_dropped_robot_ticks"):
        n = s["reaction_dropped_robot_ticks"]
        share = 100.0 * s.get("reaction_dropped_fraction", 0.0)
        lines.append(
            f"  reaction margin dropped: {n} robot-ticks ({share:.1f} %) kept only the plain"
            " extra-agent rows (safe if the command applies at once)"
        )
    lines.append(f"  filter active: {100 * s['filter_active_fraction']:.1f} % of robot-ticks")
    st = s["solve_time_us"]
    lines.append(f"  filter step time: p50 {st['p50']:.0f} us, p99 {st['p99']:.0f} us")
    lines += _distributed_lines(s)
    return "\n".join(lines)


def _distributed_lines(s: dict) -> list[str]:
    """The gap to centralized (``--compare-centralized``) and the per-robot traffic, compute
    and iterations of a distributed run, where the summary has them."""
    lines = []
    p50, mx = _field(s, "p50_gap_to_centralized"), _field(s, "max_gap_to_centralized")
    if p50 is not None or mx is not None:
        got = [f"p50 {_num(p50)} m/s"] if p50 is not None else []
        got += [f"max {_num(mx)} m/s"] if mx is not None else []
        lines.append(
            f"  gap to centralized (|u - u_central| of the worst robot per tick): {', '.join(got)}"
        )
        lines.append(
            "    u_central: the centralized QP at the same state, computed on the side, never"
            " applied"
        )
    per = []
    for key, what, fmt in (
        ("messages_per_tick", "messages", "{:.1f}"),
        ("bytes_per_tick", "bytes", "{:.0f}"),
        ("iterations", "iterations", "{:g}"),
    ):
        a, b = _stat(s, key, "p50"), _stat(s, key, "max")
        if a is not None:
            per.append(
                f"{what} p50 {fmt.format(a)}" + (f" (max {fmt.format(b)})" if b is not None else "")
            )
    a, b = _stat(s, "compute_us_per_robot", "p50"), _stat(s, "compute_us_per_robot", "p99")
    if a is not None:
        per.append(f"compute p50 {_ms(a)}" + (f" (p99 {_ms(b)})" if b is not None else ""))
    if per:
        lines.append(f"  per robot per tick: {', '.join(per)}")
    return lines
