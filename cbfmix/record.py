"""Run records: the trace arrays of a run, its safety verdict, and their files on disk.

A record directory holds ``summary.json`` (the verdict a person reads) and ``trace.npz`` (T
control ticks, the first at t = 0 before any motion; N robots, E extra agents, M rows). The
array names and summary keys are a contract other tools read; see docs/records.md.

A *violation* is a tick where some row has h < -tolerance after that row was once >= 0 (robots
may start outside the safe set; a CBF only pulls them back at rate alpha). ``min_h`` per
family is taken over the same counted ticks.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cbfmix.core.barriers import FAMILY_NAMES

TRACE_ARRAYS = (
    "t", "p", "yaw", "u", "u_ref", "u_nom", "human", "extra_p", "h", "h_names", "status",
)  # fmt: skip
ACTIVE_EPS = 1e-6  # |u - u_ref| above this counts as "the filter changed the command"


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
    geometry: dict = field(
        default_factory=dict
    )  # arena, wedge, obstacles, edges, radii (for plots)

    @property
    def steps(self) -> int:
        return int(self.t.shape[0])

    def verdict(self) -> Verdict:
        return verdict(self.h, self.h_names, self.t, self.tolerance)

    def summary(self) -> dict:
        v = self.verdict()
        dev = np.linalg.norm(self.u - self.u_ref, axis=2)
        us = self.solve_time_s * 1e6
        out = {
            "scenario": self.scenario,
            "method": self.method,
            "steps": self.steps,
            "duration_s": self.steps / self.rate_hz,
            "min_h": v.min_h,
            "violations": v.violations,
            "filter_active_fraction": float((dev > ACTIVE_EPS).mean()) if dev.size else 0.0,
            "solve_time_us": {"p50": _pct(us, 50), "p99": _pct(us, 99)},
            "fallbacks": int((self.status != 0).sum()),
            "violated_rows": v.violated_rows,
            "rows_never_safe": v.never_safe,
            "first_violation_t": v.first_violation_t,
            "tolerance": self.tolerance,
        }
        out.update(self.extra_summary)
        return out

    def write(self, directory: str | os.PathLike) -> Path:
        """Write summary.json and trace.npz into ``directory`` (created; files replaced)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        arrays = {
            "t": self.t, "p": self.p, "yaw": self.yaw, "u": self.u, "u_ref": self.u_ref,
            "u_nom": self.u_nom, "human": self.human, "extra_p": self.extra_p, "h": self.h,
            "h_names": np.array(self.h_names, dtype=str), "status": self.status,
            "solve_time_us": self.solve_time_s * 1e6,
        }  # fmt: skip
        arrays.update(self.extra_arrays)
        tmp = d / "trace.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, d / "trace.npz")
        meta = {"rate_hz": self.rate_hz, "geometry": self.geometry}
        (d / "summary.json").write_text(json.dumps(self.summary(), indent=2) + "\n")
        (d / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        return d


def load_trace(directory: str | os.PathLike) -> dict[str, np.ndarray]:
    with np.load(Path(directory) / "trace.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def format_summary(s: dict) -> str:
    """The verdict a person reads at the end of a run."""
    method = s["method"]
    if s.get("schedule") == "pipelined":
        method += " (pipelined: one exchange per tick)"
    elif s.get("schedule") == "lockstep":
        method += f" (lockstep, K = {s.get('iterations_k', '?')})"
    lines = [
        f"scenario {s['scenario']}  method {method}  {s['steps']} ticks ({s['duration_s']:.1f} s)"
    ]
    lines.append("  min h per family (counted ticks):")
    for f, v in s["min_h"].items():
        lines.append(f"    {f:<9} {'never safe' if v is None else f'{v:+.4f}'}")
    verdict_word = "SAFE" if s["violations"] == 0 else "VIOLATED"
    lines.append(f"  violations: {s['violations']} ticks  -> {verdict_word}")
    if s.get("violated_rows"):
        lines.append(f"    rows: {', '.join(s['violated_rows'][:10])}")
    if s.get("rows_never_safe"):
        lines.append(
            f"  rows that never entered the safe set: {', '.join(s['rows_never_safe'][:10])}"
        )
    lines.append(f"  fallbacks: {s['fallbacks']} robot-ticks with a nonzero status")
    lines.append(f"  filter active: {100 * s['filter_active_fraction']:.1f} % of robot-ticks")
    st = s["solve_time_us"]
    lines.append(f"  filter step time: p50 {st['p50']:.0f} us, p99 {st['p99']:.0f} us")
    return "\n".join(lines)
