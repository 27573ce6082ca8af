"""Figures of a run record: barrier values, filter deviation and trajectories (thesis style).

PNG by default, PDF or SVG for papers (``cbfmix plot DIR --format pdf``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cbfmix.core.barriers import FAMILY_NAMES
from cbfmix.errors import CbfmixError
from cbfmix.record import ACTIVE_EPS, counted, family_of

# matplotlib is imported lazily, inside the functions: it is an optional extra, and
# ``import cbfmix`` (and ``import cbfmix.plot``) must stay light.
if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

DPI = 120
FORMATS = ("png", "pdf", "svg")
TRACE_NEEDED = ("t", "p", "u", "u_ref", "u_nom", "human", "extra_p", "h", "h_names")
LABELLED_ROWS = 8  # a family with at most this many rows gets one labelled line per row
LINE_ROWS = 200  # above this, a min-max band replaces the individual thin lines
FAMILY_TITLES = {
    "cm": "communication maintenance (CM)",
    "oa": "collision avoidance (OA)",
    "arena": "arena walls",
    "wedge": "wedge",
    "obstacle": "static obstacles",
    "extra": "extra agents (robust)",
}
FAMILY_UNITS = {"cm": "m²", "oa": "m²", "arena": "m", "wedge": "m", "obstacle": "m²", "extra": "m²"}
FAMILY_COLORS = {
    "cm": "tab:blue", "oa": "tab:orange", "arena": "tab:green",
    "wedge": "tab:purple", "obstacle": "tab:brown", "extra": "tab:red",
}  # fmt: skip
HUMAN_SPAN_COLOR = "gold"
VIOLATION_COLOR = "crimson"


@dataclass
class _Run:
    """A loaded record directory: what the figures need, checked for consistency."""

    path: Path
    scenario: str
    method: str
    tolerance: float
    geometry: dict[str, Any]
    t: np.ndarray  # (T,)
    p: np.ndarray  # (T, N, 2)
    u: np.ndarray
    u_ref: np.ndarray
    u_nom: np.ndarray
    human: np.ndarray  # (T, 2)
    extra_p: np.ndarray  # (T, E, 2)
    h: np.ndarray  # (T, M)
    h_names: list[str]
    status: np.ndarray | None  # (T, N)

    @property
    def n(self) -> int:
        return int(self.p.shape[1])

    @property
    def human_robot(self) -> int | None:
        """The human robot's index (from 0); meta.json numbers robots from 1."""
        r = self.geometry.get("human_robot")
        return int(r) - 1 if r is not None and 1 <= int(r) <= self.n else None

    @property
    def edges(self) -> list[tuple[int, int]]:
        """The formation edges as index pairs (from 0); meta.json numbers robots from 1."""
        pairs = [(int(i), int(j)) for i, j in self.geometry.get("edges") or []]
        return [(i - 1, j - 1) for i, j in pairs if 1 <= min(i, j) and max(i, j) <= self.n]

    @property
    def subtitle(self) -> str:
        dt = float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0
        dur = float(self.t[-1] - self.t[0]) + dt
        return f"method {self.method}, {len(self.t)} ticks ({dur:.1f} s)"


def plot_record(
    record_dir: str | os.PathLike, out: str | os.PathLike | None = None, fmt: str = "png"
) -> list[Path]:
    """Write barriers, deviation and trajectories figures for a record; return their paths.

    ``out`` is the directory for the figures (created if missing; default: the record directory).
    ``fmt`` is the file format: ``png`` (default), ``pdf`` or ``svg`` (vector, for papers).
    Raises :class:`CbfmixError` naming the path when the record is missing or incomplete.
    """
    if fmt not in FORMATS:
        raise CbfmixError(f"--format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    run = _load(Path(record_dir))
    out_dir = Path(out) if out is not None else run.path
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CbfmixError(
            f"{out_dir}: cannot create the output directory: {exc.strerror or exc}"
        ) from None
    figures = {
        "barriers": _barriers_figure,
        "deviation": _deviation_figure,
        "trajectories": _trajectories_figure,
    }
    return [_save(draw(run), out_dir / f"{name}.{fmt}", fmt) for name, draw in figures.items()]


# --------------------------------------------------------------------------- loading


def _load(path: Path) -> _Run:
    from cbfmix.record import load_record  # a finished record, or a partial one (journal)

    loaded = load_record(path)
    summary, meta, trace = loaded.summary, loaded.meta, loaded.trace
    absent = [k for k in ("scenario", "tolerance") if k not in summary]
    if absent:
        raise CbfmixError(
            f"{path / 'summary.json'}: incomplete summary: missing {', '.join(absent)}"
        )
    geometry = meta.get("geometry") or {}
    if not isinstance(geometry, dict):
        raise CbfmixError(f"{path / 'meta.json'}: 'geometry' must be a mapping")
    absent = [k for k in TRACE_NEEDED if k not in trace]
    if absent:
        raise CbfmixError(
            f"{path / 'trace.npz'}: incomplete trace: missing arrays {', '.join(absent)}"
        )
    run = _Run(
        path=path,
        scenario=str(summary["scenario"]),
        method=str(summary.get("method", "?")),
        tolerance=float(summary["tolerance"]),
        geometry=geometry,
        t=np.asarray(trace["t"], dtype=float),
        p=np.asarray(trace["p"], dtype=float),
        u=np.asarray(trace["u"], dtype=float),
        u_ref=np.asarray(trace["u_ref"], dtype=float),
        u_nom=np.asarray(trace["u_nom"], dtype=float),
        human=np.asarray(trace["human"], dtype=float),
        extra_p=np.asarray(trace["extra_p"], dtype=float),
        h=np.asarray(trace["h"], dtype=float),
        h_names=[str(s) for s in trace["h_names"]],
        status=trace.get("status"),
    )
    _check_shapes(run)
    return run


def _check_shapes(run: _Run) -> None:
    T = run.t.shape[0] if run.t.ndim == 1 else -1
    problems = []
    if T < 1:
        problems.append(f"t must be a non-empty (T,) array, got shape {run.t.shape}")
    else:
        N = run.p.shape[1] if run.p.ndim == 3 else -1
        M = len(run.h_names)
        E = run.extra_p.shape[1] if run.extra_p.ndim == 3 else -1
        expected = {
            "p": (T, N, 2), "u": (T, N, 2), "u_ref": (T, N, 2), "u_nom": (T, N, 2),
            "human": (T, 2), "extra_p": (T, E, 2), "h": (T, M),
        }  # fmt: skip
        if run.status is not None:
            expected["status"] = (T, N)
        for name, shape in expected.items():
            got = getattr(run, name).shape
            if got != shape or min(shape) < 0:
                problems.append(f"{name} has shape {got}, expected {shape}")
    if problems:
        raise CbfmixError(f"{run.path / 'trace.npz'}: inconsistent trace: " + "; ".join(problems))


# --------------------------------------------------------------------------- matplotlib


def _new_figure(width: float, height: float) -> Figure:
    """A figure on the non-interactive Agg canvas (no pyplot: no global state, no display)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise CbfmixError(
            "plots need matplotlib: python -m pip install -e '.[plot]' (or pip install matplotlib)"
        ) from None
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, file: Path, fmt: str = "png") -> Path:
    tmp = file.with_name(f"{file.stem}.tmp.{fmt}")
    fig.savefig(tmp, dpi=DPI, format=fmt)
    os.replace(tmp, file)
    return file


def _robot_colors(n: int) -> list[Any]:
    from matplotlib import colormaps

    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    return [colormaps["turbo"](x) for x in np.linspace(0.05, 0.95, n)]


def _time_limits(run: _Run) -> tuple[float, float]:
    t0, t1 = float(run.t[0]), float(run.t[-1])
    return (t0, t1) if t1 > t0 else (t0, t0 + 1.0)


def _title(fig: Figure, run: _Run, what: str) -> None:
    fig.suptitle(f"{run.scenario}: {what}\n{run.subtitle}", fontsize=12)


# --------------------------------------------------------------------------- barriers.png


def _barriers_figure(run: _Run) -> Figure:
    fams = np.array([family_of(n) for n in run.h_names], dtype=str)
    present = [f for f in FAMILY_NAMES if (fams == f).any()]
    present += sorted({f for f in fams if f not in FAMILY_NAMES})  # rows of a future family
    fig = _new_figure(10.0, max(4.0, 1.0 + 3.0 * len(present)))
    _title(fig, run, "barrier values h(t) per family")
    if not present:
        ax = fig.subplots()
        ax.text(
            0.5,
            0.5,
            "no barrier rows in this run",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
        ax.set_axis_off()
        return fig
    # per family: the whole range, and under it a zoom on h = 0 where the tolerance band shows
    axes = fig.subplots(
        2 * len(present), 1, sharex=True, squeeze=False, height_ratios=[3, 1] * len(present)
    )[:, 0]
    armed = counted(run.h)
    bad = armed & (run.h < -run.tolerance)  # the record's violation rule (cbfmix.record.verdict)
    for k, fam in enumerate(present):
        idx = np.flatnonzero(fams == fam)
        _barrier_panel(axes[2 * k], run, fam, idx, armed, bad)
        _barrier_zoom(axes[2 * k + 1], run, fam, idx, armed)
    axes[-1].set_xlabel("time t [s]")
    return fig


UNCOUNTED_COLOR = "0.62"
UNCOUNTED_LABEL = "uncounted: before the row first reaches h ≥ 0 (not in the verdict)"
BAND_COLOR = "lightcoral"


def _split_counted(h: np.ndarray, armed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(counted, uncounted) copies of ``h`` (T, k) with NaN gaps; the uncounted part runs one
    tick into the counted one, so the two pieces of a row join."""
    before = ~armed
    joined = before | np.vstack([np.zeros((1, h.shape[1]), bool), before[:-1]])
    return np.where(armed, h, np.nan), np.where(joined, h, np.nan)


def _rows_drawing(
    ax: Axes, run: _Run, fam: str, idx: np.ndarray, armed: np.ndarray, *, labels: bool
) -> None:
    """The rows of one family: counted parts in colour, uncounted parts thick and grey."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    t, h = run.t, run.h[:, idx]
    color = FAMILY_COLORS.get(fam, "tab:gray")
    on, off = _split_counted(h, armed[:, idx])
    unc = bool(np.isfinite(off).any())
    if len(idx) <= LABELLED_ROWS:
        colors = _row_colors(color, len(idx))
        styles = _line_styles(len(idx))
        for k, row in enumerate(idx):
            ax.plot(
                t, on[:, k], lw=1.1, color=colors[k], ls=styles[k],
                label=run.h_names[row] if labels else None,
            )  # fmt: skip
            if np.isfinite(off[:, k]).any():
                ax.plot(t, off[:, k], lw=2.2, color=UNCOUNTED_COLOR, alpha=0.7)
    else:
        hmin_on = _nanmin_rows(on)
        hmin_off = _nanmin_rows(off)
        if len(idx) <= LINE_ROWS:
            for part, col, alpha, lab in (
                (on, color, 0.35, f"{len(idx)} rows"),
                (off, UNCOUNTED_COLOR, 0.5, None),
            ):
                if not np.isfinite(part).any():
                    continue
                segs = np.stack([np.broadcast_to(t[:, None], h.shape), part], axis=-1)
                ax.add_collection(
                    LineCollection(
                        segs.transpose(1, 0, 2), colors=col, linewidths=0.6, alpha=alpha,
                        label=lab if labels else None,
                    )
                )  # fmt: skip
        else:
            hmax_on = -_nanmin_rows(-on)
            hmax_off = -_nanmin_rows(-off)
            ax.fill_between(
                t, hmin_on, hmax_on, color=color, alpha=0.3, lw=0,
                label=f"range of {len(idx)} rows" if labels else None,
            )  # fmt: skip
            if unc:
                ax.fill_between(t, hmin_off, hmax_off, color=UNCOUNTED_COLOR, alpha=0.3, lw=0)
        ax.plot(t, hmin_on, lw=2.0, color="black", label="minimum over rows" if labels else None)
        if unc:
            ax.plot(t, hmin_off, lw=2.2, color=UNCOUNTED_COLOR, alpha=0.7)
    if unc and labels:
        ax.add_line(Line2D([], [], color=UNCOUNTED_COLOR, lw=2.2, alpha=0.7, label=UNCOUNTED_LABEL))


def _nanmin_rows(a: np.ndarray) -> np.ndarray:
    """Row-wise minimum over the finite entries, NaN where a row has none (no warning)."""
    m = np.where(np.isfinite(a), a, np.inf).min(axis=1) if a.shape[1] else np.full(len(a), np.inf)
    return np.where(np.isfinite(m), m, np.nan)


def _tolerance_band(ax: Axes, tol: float, *, labels: bool) -> None:
    ax.axhline(0.0, color="black", lw=0.9, ls="-", zorder=1)
    if tol > 0:
        ax.axhspan(
            -tol, 0.0, color=BAND_COLOR, alpha=0.3, lw=0, zorder=0.5,
            label=f"tolerance band −{tol:g} ≤ h < 0 (allowed)" if labels else None,
        )  # fmt: skip
    ax.axhline(
        -tol, color=VIOLATION_COLOR, lw=0.9, ls="--", zorder=1,
        label=f"−tolerance ({tol:g}): below is a violation" if labels else None,
    )  # fmt: skip


def _barrier_panel(
    ax: Axes, run: _Run, fam: str, idx: np.ndarray, armed: np.ndarray, bad: np.ndarray
) -> None:
    """One family's rows; ``armed`` (T, M) marks ticks after a row was once >= 0."""
    t, h = run.t, run.h[:, idx]
    _shade_human(ax, run)
    _rows_drawing(ax, run, fam, idx, armed, labels=True)
    _tolerance_band(ax, run.tolerance, labels=True)
    hmin = h.min(axis=1)
    ticks = bad[:, idx].any(axis=1)
    n_bad = int(ticks.sum())
    if n_bad:
        ax.plot(
            t[ticks],
            hmin[ticks],
            ls="none",
            marker="|",
            ms=9,
            mew=1.5,
            color=VIOLATION_COLOR,
            label=f"violation ({n_bad} ticks)",
        )
    counted_h = np.where(armed[:, idx], h, np.inf)  # as summary.json's min_h
    counted = float(counted_h.min())
    if np.isfinite(counted):
        k = int(np.argmin(counted_h.min(axis=1)))
        ax.plot(
            t[k],
            counted,
            ls="none",
            marker="v",
            ms=7,
            color="black",
            zorder=5,
            clip_on=False,
            label=f"min h (counted) at t = {t[k]:.2f} s",
        )
    ax.autoscale_view()
    unit = FAMILY_UNITS.get(fam, "")
    low = f"min h = {counted:+.4g} {unit}" if np.isfinite(counted) else "never entered the safe set"
    verdict = f"{n_bad} violation ticks" if n_bad else "no violations"
    never = int((~armed[:, idx]).all(axis=0).sum())
    note = f", {never} rows never counted" if never else ""
    ax.set_title(
        f"{FAMILY_TITLES.get(fam, fam)}: {len(idx)} rows, {low}, {verdict}{note}",
        fontsize=10,
        loc="left",
    )
    ax.set_ylabel(f"h [{FAMILY_UNITS.get(fam, '-')}]")
    ax.grid(True, alpha=0.3)
    ax.set_xlim(*_time_limits(run))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def _zoom_half_height(tol: float) -> float:
    return 3.0 * tol if tol > 0 else 1e-3


def _barrier_zoom(ax: Axes, run: _Run, fam: str, idx: np.ndarray, armed: np.ndarray) -> None:
    """The same rows near h = 0, where the tolerance band is visible."""
    z = _zoom_half_height(run.tolerance)
    _shade_human(ax, run, label=False)
    _rows_drawing(ax, run, fam, idx, armed, labels=False)
    _tolerance_band(ax, run.tolerance, labels=False)
    ax.set_ylim(-z, z)
    ax.set_ylabel("zoom", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.3)
    ax.set_xlim(*_time_limits(run))
    ax.text(
        1.01, 0.5, f"zoom on h = 0 (±{z:g}): shaded band = tolerance",
        transform=ax.transAxes, fontsize=7.5, va="center", ha="left",
    )  # fmt: skip


LINE_STYLES = ("-", "--", "-.", ":", (0, (5, 1.5)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 2)))
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">")


def _line_styles(k: int) -> list[Any]:
    return [LINE_STYLES[i % len(LINE_STYLES)] for i in range(k)]


def _row_colors(color: str, k: int) -> list[Any]:
    """``k`` distinguishable colours for one family's rows (the family colour when k == 1)."""
    from matplotlib import colormaps

    if k == 1:
        return [color]
    cmap = colormaps["tab10"] if k <= 10 else colormaps["tab20"]
    return [cmap(i) for i in range(k)]


# --------------------------------------------------------------------------- deviation.png


def _deviation_figure(run: _Run) -> Figure:
    fig = _new_figure(10.0, 6.5)
    _title(fig, run, "filter deviation per robot")
    ax_nom, ax_ref = fig.subplots(2, 1, sharex=True)
    colors = _robot_colors(run.n)
    hr = run.human_robot
    d_nom = np.linalg.norm(run.u - run.u_nom, axis=2)
    d_ref = np.linalg.norm(run.u - run.u_ref, axis=2)
    label_each = run.n <= 10
    styles = _line_styles(run.n)
    every = max(1, len(run.t) // 12)
    for ax, d in ((ax_nom, d_nom), (ax_ref, d_ref)):
        _shade_human(ax, run)
        for i in range(run.n):
            human = i == hr
            label = f"robot {i + 1}" + (" (human)" if human else "")
            # the human's line is thick and underneath: thin lines on it stay visible; each
            # robot has its own line style and markers at staggered ticks, so curves that
            # coincide (robots that move together) stay distinguishable
            marks = {}
            if label_each:
                marks = {
                    "marker": MARKERS[i % len(MARKERS)],
                    "markevery": ((i * every) // max(run.n, 1), every),
                    "ms": 5,
                    "mfc": "white",
                    "mew": 1.2,
                }
            ax.plot(
                run.t,
                d[:, i],
                color=colors[i],
                lw=2.6 if human else 1.1,
                ls="-" if human else styles[i],
                label=label if label_each or human else None,
                zorder=2 if human else 3,
                **marks,
            )
        ax.grid(True, alpha=0.3)
        ax.set_ylim(bottom=0.0)
    if run.status is not None and (run.status != 0).any():
        k, i = np.nonzero(run.status != 0)
        ax_ref.plot(
            run.t[k],
            d_ref[k, i],
            ls="none",
            marker="x",
            ms=5,
            color=VIOLATION_COLOR,
            label=f"fallback ({len(k)} robot-ticks)",
            zorder=4,
        )
    active = float((d_ref > ACTIVE_EPS).mean())
    ax_nom.set_title(
        "|u − u_nom|: applied command vs. the pure formation nominal (includes the human's input)",
        fontsize=10,
        loc="left",
    )
    ax_ref.set_title(
        f"|u − u_ref|: what the safety filter changed (active on {100 * active:.1f} % "
        "of robot-ticks)",
        fontsize=10,
        loc="left",
    )
    ax_nom.set_ylabel("|u − u_nom| [m/s]")
    ax_ref.set_ylabel("|u − u_ref| [m/s]")
    ax_ref.set_xlabel("time t [s]")
    ax_ref.set_xlim(*_time_limits(run))
    for ax in (ax_nom, ax_ref):
        if not ax.get_legend_handles_labels()[0]:
            continue
        if label_each:
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
        else:
            ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    if not label_each:  # too many robots for a legend: a colour bar of robot numbers instead
        _robot_colorbar(fig, [ax_nom, ax_ref], colors)
    return fig


def _robot_colorbar(fig: Figure, axes: list[Axes], colors: list[Any]) -> None:
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm, ListedColormap

    n = len(colors)
    norm = BoundaryNorm(np.arange(0.5, n + 1.5), n)
    bar = fig.colorbar(
        ScalarMappable(norm=norm, cmap=ListedColormap(colors)),
        ax=axes,
        location="right",
        fraction=0.04,
        pad=0.01,
    )
    bar.set_label("robot number (colours as in trajectories.png)")
    step = max(1, int(np.ceil(n / 12)))
    bar.set_ticks(np.arange(1, n + 1, step))


def _shade_human(ax: Axes, run: _Run, *, label: bool = True) -> None:
    """Shade the time spans where the raw human command is nonzero (held until the next tick)."""
    on = np.linalg.norm(run.human, axis=1) > 0.0
    if not on.any():
        return
    dt = float(run.t[1] - run.t[0]) if len(run.t) > 1 else 0.0
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    for k, (a, b) in enumerate(zip(starts, stops, strict=True)):
        ax.axvspan(
            run.t[a],
            min(run.t[b] + dt, run.t[-1]),
            color=HUMAN_SPAN_COLOR,
            alpha=0.18,
            lw=0,
            label="human command ≠ 0" if k == 0 and label else None,
            zorder=0,
        )


# --------------------------------------------------------------------------- trajectories.png


def _trajectories_figure(run: _Run) -> Figure:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.patheffects import withStroke

    fig = _new_figure(9.5, 7.5)
    _title(fig, run, "trajectories")
    ax = fig.subplots()
    ax.set_aspect("equal", adjustable="datalim")
    g = run.geometry
    colors = _robot_colors(run.n)
    hr = run.human_robot
    handles: list[Any] = []
    halo = [withStroke(linewidth=3, foreground="white")]  # labels stay readable over lines

    pts = [run.p.reshape(-1, 2), run.extra_p.reshape(-1, 2)]
    arena = g.get("arena")
    if arena is not None:
        x0, x1, y0, y1 = (float(v) for v in arena)
        ax.add_patch(
            Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="black", lw=1.5, zorder=1)
        )
        handles.append(Line2D([], [], color="black", lw=1.5, label="arena"))
        pts.append(np.array([[x0, y0], [x1, y1]]))
    for k, (cx, cy, r) in enumerate(g.get("obstacles") or []):
        ax.add_patch(Circle((cx, cy), r, fc="dimgray", ec="black", alpha=0.45, zorder=1))
        ax.annotate(f"O{k + 1}", (cx, cy), ha="center", va="center", fontsize=8, color="white")
        pts.append(np.array([[cx - r, cy - r], [cx + r, cy + r]]))
    if g.get("obstacles"):
        handles.append(Circle((0, 0), 1, fc="dimgray", ec="black", alpha=0.45, label="obstacle"))

    edges = run.edges
    for i, j in edges:
        a, b = run.p[0, [i, j]], run.p[-1, [i, j]]
        ax.plot(a[:, 0], a[:, 1], color="gray", lw=1.0, ls=":", alpha=0.6, zorder=2)
        ax.plot(b[:, 0], b[:, 1], color="dimgray", lw=1.8, alpha=0.9, zorder=2)
    if edges:
        handles.append(Line2D([], [], color="dimgray", lw=1.8, label="edges (final)"))
        handles.append(Line2D([], [], color="gray", lw=1.0, ls=":", label="edges (initial)"))

    step = _arrow_step(run)
    timed = hr if hr is not None else 0  # the robot whose arrows carry their times
    human_on = np.linalg.norm(run.human, axis=1) > 0.0
    for i in range(run.n):
        human = i == hr
        path = run.p[:, i]
        if human and human_on.any():  # where the human was pushing, under the path
            ax.plot(
                *np.where(human_on[:, None], path, np.nan).T,
                color=HUMAN_SPAN_COLOR, lw=7.0, alpha=0.55, solid_capstyle="round", zorder=2.5,
            )  # fmt: skip
        ax.plot(path[:, 0], path[:, 1], color=colors[i], lw=2.2 if human else 1.3, zorder=3)
        _direction_arrows(ax, run, path, colors[i], step, times=i == timed, halo=halo)
        ax.plot(*path[0], marker="o", ms=7, mfc="white", mec=colors[i], mew=1.8, zorder=4)
        ax.plot(*path[-1], marker="o", ms=8, color=colors[i], mec="black", mew=0.8, zorder=5)
        ax.annotate(
            f"{i + 1}" + ("H" if human else ""),
            path[-1],
            xytext=(6, 6),
            textcoords="offset points",
            fontsize=10,
            fontweight="bold",
            color=colors[i],
            zorder=6,
            path_effects=halo,
        )
    handles.append(
        Line2D([], [], ls="none", marker="o", ms=7, mfc="white", mec="black", label="start")
    )
    handles.append(
        Line2D([], [], ls="none", marker="o", ms=8, color="gray", mec="black", label="end")
    )
    if hr is not None:
        handles.append(
            Line2D([], [], color=colors[hr], lw=2.2, label=f"robot {hr + 1} (human, 'H')")
        )
        if human_on.any():
            handles.append(
                Line2D(
                    [], [], color=HUMAN_SPAN_COLOR, lw=7.0, alpha=0.55, label="human command ≠ 0"
                )
            )
    if step is not None:
        handles.append(
            Line2D(
                [], [], ls="none", marker=">", ms=7, color="gray",
                label=f"direction of travel, one arrow every {step:g} s\n"
                f"(times on robot {timed + 1}'s path)",
            )
        )  # fmt: skip

    radii = list(g.get("extra_radius") or [])
    for e in range(run.extra_p.shape[1]):
        path = run.extra_p[:, e]
        ax.plot(path[:, 0], path[:, 1], color="black", lw=1.3, ls="--", zorder=3)
        ax.plot(*path[0], marker="s", ms=7, mfc="white", mec="black", zorder=4)
        ax.plot(*path[-1], marker="s", ms=7, color="black", zorder=5)
        ax.annotate(
            f"E{e + 1}",
            path[-1],
            xytext=(6, -12),
            textcoords="offset points",
            fontsize=10,
            fontweight="bold",
            zorder=6,
            path_effects=halo,
        )
        if e < len(radii):
            r = float(radii[e])
            ax.add_patch(Circle(path[-1], r, fill=True, fc=VIOLATION_COLOR, alpha=0.08, ec="none"))
            ax.add_patch(Circle(path[-1], r, fill=False, ec=VIOLATION_COLOR, ls="--", lw=1.2))
            pts.append(path[-1] + np.array([[-r, -r], [r, r]]))
    if run.extra_p.shape[1]:
        handles.append(
            Line2D(
                [],
                [],
                color="black",
                lw=1.3,
                ls="--",
                marker="s",
                ms=6,
                mfc="white",
                label="extra agent (radius at end)",
            )
        )

    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.05 * max(float((hi - lo).max()), 1.0)
    ax.update_datalim(np.array([lo - pad, hi + pad]))  # limits follow the data and the aspect
    ax.autoscale_view(tight=True)
    wedge = g.get("wedge")
    if wedge is not None:
        _draw_wedge(ax, float(wedge[0]), float(wedge[1]), lo, hi)
        handles.append(Line2D([], [], color="tab:purple", lw=1.5, ls="-.", label="wedge"))

    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    fig.legend(handles=handles, loc="outside right upper", fontsize=9, frameon=False)
    return fig


def _arrow_step(run: _Run) -> float | None:
    """A round time step [s] giving about six arrows over the run (None: too short)."""
    t0, t1 = _time_limits(run)
    span = t1 - t0
    if len(run.t) < 3 or span <= 0:
        return None
    for step in (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0):
        if span / step <= 7.0:
            return step
    return float(np.ceil(span / 7.0))


def _direction_arrows(
    ax: Axes, run: _Run, path: np.ndarray, color: Any, step: float | None, *, times: bool, halo
) -> None:
    """Arrow heads along ``path`` at t = step, 2 step, ... pointing the way the robot moved."""
    from matplotlib.patches import FancyArrowPatch

    if step is None:
        return
    t = run.t
    scale = max(float(np.ptp(run.p.reshape(-1, 2), axis=0).max()), 1e-9)
    k = 1
    while t[0] + k * step < t[-1]:
        a = int(np.searchsorted(t, t[0] + k * step))
        k += 1
        # the direction over the next few ticks, skipped where the robot stands still
        b = min(a + max(2, len(t) // 200), len(t) - 1)
        a0 = max(a - 1, 0)
        d = path[b] - path[a0]
        if np.hypot(*d) < 1e-4 * scale:
            continue
        tip = path[a] + 0.5 * d / np.hypot(*d) * 1e-3 * scale
        ax.add_patch(
            FancyArrowPatch(
                path[a], tip, arrowstyle="-|>", mutation_scale=14, color=color, lw=0,
                shrinkA=0, shrinkB=0, zorder=4.5,
            )
        )  # fmt: skip
        if times:
            ax.annotate(
                f"{t[a] - t[0]:g} s", path[a], xytext=(-4, -11), textcoords="offset points",
                fontsize=7, color=color, zorder=6, path_effects=halo,
            )  # fmt: skip


def _draw_wedge(ax: Axes, slope: float, offset: float, lo: np.ndarray, hi: np.ndarray) -> None:
    """The lines y = offset - slope*x (upper) and y = slope*x - offset (lower), outside shaded.

    Drawn as unbounded artists (axline, add_artist) so they never widen the view.
    """
    from matplotlib.patches import Polygon

    kw = {"color": "tab:purple", "lw": 1.5, "ls": "-.", "zorder": 1}
    ax.axline((0.0, offset), slope=-slope, **kw)
    ax.axline((0.0, -offset), slope=slope, **kw)
    big = 100.0 * (float((hi - lo).max()) + abs(offset) + 1.0)
    x0, x1 = float(lo[0]) - big, float(hi[0]) + big
    for sign in (1.0, -1.0):  # above the upper line, below the lower line
        y0, y1 = sign * (offset - slope * x0), sign * (offset - slope * x1)
        far = sign * (big + abs(y0) + abs(y1))
        poly = Polygon(
            [(x0, y0), (x1, y1), (x1, far), (x0, far)],
            closed=True,
            fc="tab:purple",
            alpha=0.07,
            lw=0,
            zorder=0,
        )
        ax.add_artist(poly)
