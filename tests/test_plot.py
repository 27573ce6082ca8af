"""cbfmix.plot: a record directory becomes barriers.png, deviation.png and trajectories.png."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cbfmix.cli import main
from cbfmix.errors import CbfmixError
from cbfmix.plot import plot_record
from cbfmix.record import Record, counted
from cbfmix.scenario import load_scenario, parse_scenario
from cbfmix.simulate import simulate

image = pytest.importorskip("matplotlib.image")

ROOT = Path(__file__).parents[1]
K5 = ROOT / "config/scenarios/k5_huil.yaml"
FIGURES = ("barriers.png", "deviation.png", "trajectories.png")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Every drawing path of the plane plot: wedge, obstacle, extra agent, arena, a human robot.
GEOMETRY_SCENARIO = {
    "name": "plot_geometry",
    "robots": {"start": [[-3.0, 0.0], [-2.2, 1.0], [-2.2, -1.0], [-3.8, 0.6]]},
    "formation": {
        "shape": [[0, 0], [0.75, 0.75], [0.75, -0.75], [-0.75, 0.75]],
        "edges": [[1, 2], [1, 3], [1, 4]],
    },
    "safety": {
        "alpha": 1.0,
        "communication": {"radius": 2.0},
        "collision": {"radius": 0.5},
        "arena": {"x": [-6.0, 3.0], "y": [-4.0, 4.0]},
        "wedge": {"slope": 0.375, "offset": 1.125},
        "obstacles": [{"center": [-1.0, 0.0], "radius": 0.3}],
        "max_speed": 1.0,
    },
    "human": {
        "robot": 1,
        "input": {"script": [{"t": 0.5, "v": [0.6, 0.0]}, {"t": 1.5, "v": [0, 0]}]},
    },
    "extra_agents": [
        {
            "start": [0.5, 2.5],
            "radius": 0.6,
            "max_speed": [0.5, 0.5],
            "script": [{"t": 0.0, "v": [-0.4, -0.4]}],
        },
    ],  # fmt: skip
    "control": {"rate_hz": 50},
    "sim": {"rate_hz": 100, "duration_s": 2.0},
}


def assert_pngs(paths: list[Path], directory: Path) -> None:
    assert [p.name for p in paths] == list(FIGURES)
    for p in paths:
        assert p.parent == directory
        assert p.read_bytes()[:8] == PNG_SIGNATURE, p
        img = image.imread(p)
        h, w = img.shape[:2]
        assert img.ndim == 3 and img.shape[2] in (3, 4), (p, img.shape)
        assert 500 <= w <= 3000 and 400 <= h <= 3000, (p, img.shape)
        assert img[..., :3].std() > 0.01, f"{p} is blank"
    assert not list(directory.glob("*.tmp.png"))


@pytest.fixture(scope="module")
def k5_record() -> Record:
    return simulate(load_scenario(K5), duration=3.0, progress=False)


def test_k5_record_gives_three_figures_in_the_record_dir(k5_record: Record, tmp_path: Path):
    k5_record.write(tmp_path)
    paths = plot_record(tmp_path)
    assert_pngs(paths, tmp_path)
    # the barrier figure has one panel per family present (cm, oa, arena): taller than wide-ish
    h, w = image.imread(tmp_path / "barriers.png").shape[:2]
    assert h > 0.7 * w


def test_out_directory_is_created_and_record_left_alone(k5_record: Record, tmp_path: Path):
    rec_dir, out = tmp_path / "rec", tmp_path / "figs" / "nested"
    k5_record.write(rec_dir)
    before = sorted(p.name for p in rec_dir.iterdir())
    paths = plot_record(str(rec_dir), out=str(out))
    assert_pngs(paths, out)
    assert sorted(p.name for p in rec_dir.iterdir()) == before
    # plotting again replaces the files
    assert plot_record(rec_dir, out=out) == paths


def test_wedge_obstacles_and_extra_agents(tmp_path: Path):
    rec = simulate(parse_scenario(GEOMETRY_SCENARIO), progress=False)
    families = {n.split(":")[0] for n in rec.h_names}
    assert families == {"cm", "oa", "arena", "wedge", "obstacle", "extra"}
    rec.write(tmp_path)
    meta = json.loads((tmp_path / "meta.json").read_text())["geometry"]
    assert meta["wedge"] and meta["obstacles"] and meta["extra_radius"]
    assert_pngs(plot_record(tmp_path), tmp_path)
    h, w = image.imread(tmp_path / "barriers.png").shape[:2]
    assert h > w  # six family panels stacked


def test_violations_and_fallbacks_are_drawn(tmp_path: Path):
    rec = simulate(load_scenario(K5), duration=1.0, progress=False)
    k = rec.h_names.index("oa:2-5")
    rec.h[20:30, k] = -0.3  # a row that was safe dips below -tolerance
    rec.status[20:25, 4] = 2
    assert rec.summary()["violations"] == 10
    rec.write(tmp_path)
    assert_pngs(plot_record(tmp_path), tmp_path)


def synthetic_record(n: int, names: list[str], T: int = 40, geometry: dict | None = None) -> Record:
    """A record built by hand (no solver): random walks, any rows, optional geometry."""
    rng = np.random.default_rng(0)
    t = np.arange(T) / 20.0
    p = np.cumsum(rng.normal(0, 0.05, (T, n, 2)), axis=0) + 3.0 * rng.normal(size=(1, n, 2))
    u = rng.normal(0, 0.3, (T, n, 2))
    h = np.abs(rng.normal(1.0, 0.5, (T, len(names)))) + np.linspace(0, 1, T)[:, None]
    return Record(
        scenario="synthetic", method="centralized", rate_hz=20.0, tolerance=0.01, t=t, p=p,
        yaw=np.zeros((T, n)), u=u, u_ref=u + 0.01, u_nom=u + 0.1, human=np.zeros((T, 2)),
        extra_p=np.zeros((T, 0, 2)), h=h, h_names=names, status=np.zeros((T, n), np.int64),
        solve_time_s=np.full(T, 1e-4), geometry=geometry or {},
    )  # fmt: skip


def test_large_team_many_rows_and_no_geometry(tmp_path: Path):
    """21 robots: colour bar instead of a legend; 210 OA rows as a band, 42 arena rows as lines."""
    n = 21
    oa = [f"oa:{i + 1}-{j + 1}" for i in range(n) for j in range(i + 1, n)]
    arena = [f"arena:{i + 1}:{w}" for i in range(n) for w in ("x_max", "x_min")]
    rec = synthetic_record(n, oa + arena, geometry={"human_robot": n})  # robots from 1
    rec.human[10:20] = [1.0, 0.0]
    rec.write(tmp_path)
    assert_pngs(plot_record(tmp_path), tmp_path)


def test_record_without_barrier_rows(tmp_path: Path):
    synthetic_record(3, []).write(tmp_path)
    assert_pngs(plot_record(tmp_path), tmp_path)


def test_cli_plot(k5_record: Record, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    k5_record.write(tmp_path / "rec")
    assert main(["plot", str(tmp_path / "rec"), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(p).name for p in printed] == list(FIGURES)
    assert main(["plot", str(tmp_path / "nothing")]) != 0
    assert "nothing" in capsys.readouterr().err


# --------------------------------------------------------------------------- bad records


def test_missing_directory(tmp_path: Path):
    with pytest.raises(CbfmixError, match=r"nope.*does not exist"):
        plot_record(tmp_path / "nope")


def test_path_is_a_file(tmp_path: Path):
    f = tmp_path / "trace.npz"
    f.write_bytes(b"")
    with pytest.raises(CbfmixError, match="not a directory"):
        plot_record(f)


def test_empty_directory_names_every_missing_file(tmp_path: Path):
    with pytest.raises(CbfmixError) as exc:
        plot_record(tmp_path)
    msg = str(exc.value)
    assert str(tmp_path) in msg
    for name in ("summary.json", "meta.json", "trace.npz"):
        assert name in msg


def test_missing_file(k5_record: Record, tmp_path: Path):
    k5_record.write(tmp_path)
    (tmp_path / "meta.json").unlink()
    with pytest.raises(CbfmixError, match=r"incomplete record: missing meta\.json"):
        plot_record(tmp_path)


def test_missing_array(k5_record: Record, tmp_path: Path):
    k5_record.write(tmp_path)
    with np.load(tmp_path / "trace.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "u_nom"}
    np.savez(tmp_path / "trace.npz", **arrays)
    with pytest.raises(CbfmixError, match=r"trace\.npz.*missing arrays u_nom"):
        plot_record(tmp_path)


def test_inconsistent_shapes(k5_record: Record, tmp_path: Path):
    k5_record.write(tmp_path)
    with np.load(tmp_path / "trace.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["h"] = arrays["h"][:, :-1]
    np.savez(tmp_path / "trace.npz", **arrays)
    with pytest.raises(CbfmixError, match=r"inconsistent trace: h has shape"):
        plot_record(tmp_path)


def test_unreadable_files(k5_record: Record, tmp_path: Path):
    k5_record.write(tmp_path)
    (tmp_path / "summary.json").write_text("{not json")
    with pytest.raises(CbfmixError, match=r"summary\.json: unreadable JSON"):
        plot_record(tmp_path)
    k5_record.write(tmp_path)
    (tmp_path / "trace.npz").write_bytes(b"garbage")
    with pytest.raises(CbfmixError, match=r"trace\.npz: unreadable trace"):
        plot_record(tmp_path)
    k5_record.write(tmp_path)
    (tmp_path / "summary.json").write_text(json.dumps({"scenario": "x"}))
    with pytest.raises(CbfmixError, match="missing tolerance"):
        plot_record(tmp_path)


def test_matplotlib_is_imported_lazily():
    code = "import sys, cbfmix, cbfmix.plot; assert 'matplotlib' not in sys.modules, 'eager'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------- what the figures say


def _figures(record: Record, directory: Path):
    from cbfmix import plot

    record.write(directory)
    run = plot._load(directory)
    return plot, run


def _legend_texts(ax) -> list[str]:
    legend = ax.get_legend()
    return [t.get_text() for t in legend.get_texts()] if legend is not None else []


@pytest.mark.parametrize(
    "fmt, magic", [("pdf", b"%PDF"), ("svg", b"<?xml"), ("png", PNG_SIGNATURE)]
)
def test_each_format_gives_three_files(k5_record: Record, tmp_path: Path, fmt: str, magic: bytes):
    k5_record.write(tmp_path / "rec")
    paths = plot_record(tmp_path / "rec", out=tmp_path / "out", fmt=fmt)
    assert [p.name for p in paths] == [
        f"{n}.{fmt}" for n in ("barriers", "deviation", "trajectories")
    ]
    for p in paths:
        assert p.read_bytes().startswith(magic), p
        assert p.stat().st_size > 5000
    if fmt == "svg":
        assert "<svg" in paths[0].read_text()
    assert sorted(f.name for f in (tmp_path / "out").iterdir()) == sorted(p.name for p in paths)


def test_cli_plot_format_and_a_bad_format(k5_record: Record, tmp_path: Path, capsys):
    k5_record.write(tmp_path / "rec")
    assert main(["plot", str(tmp_path / "rec"), "--format", "pdf"]) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(p).name for p in printed] == ["barriers.pdf", "deviation.pdf", "trajectories.pdf"]
    with pytest.raises(SystemExit) as exc:
        main(["plot", str(tmp_path / "rec"), "--format", "jpeg"])
    assert exc.value.code == 2 and "--format" in capsys.readouterr().err
    with pytest.raises(CbfmixError, match="--format"):
        plot_record(tmp_path / "rec", fmt="gif")


def test_uncounted_ticks_are_grey_and_the_legend_says_so(k5_record: Record, tmp_path: Path):
    """K5 starts with CM rows below zero: their first ticks are not counted by the verdict."""
    plot, run = _figures(k5_record, tmp_path)
    fig = plot._barriers_figure(run)
    main_axes = fig.axes[0::2]
    cm = main_axes[0]
    assert cm.get_title(loc="left").startswith("communication maintenance")
    texts = _legend_texts(cm)
    assert any("uncounted" in t and "not in the verdict" in t for t in texts), texts
    armed = counted(run.h)
    for row in [k for k, n in enumerate(run.h_names) if n.startswith("cm:")]:
        if armed[:, row].all():
            continue  # starts inside its safe set: no grey part
        first = int(np.argmax(armed[:, row]))  # the first counted tick
        grey = [
            ln
            for ln in cm.get_lines()
            if ln.get_color() == plot.UNCOUNTED_COLOR
            and len(ln.get_ydata()) == len(run.t)
            and np.allclose(np.asarray(ln.get_ydata())[:first], run.h[:first, row])
        ]
        assert len(grey) == 1, run.h_names[row]
        y = np.asarray(grey[0].get_ydata(), dtype=float)
        assert np.isfinite(y[: first + 1]).all() and np.isnan(y[first + 1 :]).all()
        coloured = [ln for ln in cm.get_lines() if ln.get_label() == run.h_names[row]]
        yc = np.asarray(coloured[0].get_ydata(), dtype=float)
        assert np.isnan(yc[:first]).all() and np.isfinite(yc[first:]).all()
    # OA starts inside its safe set: nothing uncounted, no such legend entry
    oa = main_axes[1]
    assert oa.get_title(loc="left").startswith("collision avoidance")
    assert not any("uncounted" in t for t in _legend_texts(oa))


def test_the_tolerance_band_fills_a_visible_share_of_each_zoom(k5_record: Record, tmp_path: Path):
    from matplotlib.patches import Rectangle

    plot, run = _figures(k5_record, tmp_path)
    fig = plot._barriers_figure(run)
    for zoom in fig.axes[1::2]:
        lo, hi = zoom.get_ylim()
        assert np.isclose(lo, -3 * run.tolerance) and np.isclose(hi, 3 * run.tolerance)
        bands = [
            p
            for p in zoom.patches
            if isinstance(p, Rectangle) and np.isclose(p.get_height(), run.tolerance)
        ]
        assert bands, "no patch spans -tolerance..0"
        assert any("tolerance" in t.get_text() for t in zoom.texts)
    assert any("tolerance band" in t for t in _legend_texts(fig.axes[0]))


def _human_spans(ax, plot) -> list:
    from matplotlib.colors import to_rgba

    gold = to_rgba(plot.HUMAN_SPAN_COLOR)[:3]
    return [p for p in ax.patches if tuple(p.get_facecolor()[:3]) == gold]


def test_the_human_periods_are_shaded_on_every_time_panel(tmp_path: Path):
    rec = simulate(load_scenario(K5), duration=7.0, progress=False)  # the human starts at 5 s
    plot, run = _figures(rec, tmp_path)
    on = np.linalg.norm(run.human, axis=1) > 0
    assert on.any() and not on.all()
    for fig in (plot._barriers_figure(run), plot._deviation_figure(run)):
        for ax in fig.axes:
            spans = _human_spans(ax, plot)
            assert spans, ax.get_title(loc="left")
            x0 = min(s.get_x() for s in spans)
            assert np.isclose(x0, run.t[np.argmax(on)])


def test_coinciding_deviation_curves_have_distinct_styles(tmp_path: Path):
    """Five robots with exactly the same deviation: every line still has its own look."""
    rec = synthetic_record(5, ["cm:1-2"])
    rec.u_ref[:] = rec.u + 0.2  # every robot's |u - u_ref| is the same curve
    plot, run = _figures(rec, tmp_path)
    fig = plot._deviation_figure(run)
    for ax in fig.axes:
        lines = [ln for ln in ax.get_lines() if ln.get_label().startswith("robot")]
        assert len(lines) == 5
        looks = {(ln.get_linestyle(), ln.get_marker(), str(ln.get_markevery())) for ln in lines}
        assert len(looks) == 5, looks
        ys = [np.asarray(ln.get_ydata()) for ln in lines]
        assert all(np.allclose(ys[0], y) for y in ys)  # they do coincide


def test_trajectory_arrows_point_the_way_the_robots_moved(tmp_path: Path):
    from matplotlib.patches import FancyArrowPatch

    rec = synthetic_record(2, ["cm:1-2"], T=200)
    rec.p[:, 0] = np.stack([np.linspace(0, 5, 200), np.zeros(200)], axis=1)  # +x
    rec.p[:, 1] = np.stack([np.zeros(200), np.linspace(3, -3, 200)], axis=1)  # -y
    plot, run = _figures(rec, tmp_path)
    fig = plot._trajectories_figure(run)
    ax = fig.axes[0]
    arrows = [p for p in ax.patches if isinstance(p, FancyArrowPatch)]
    step = plot._arrow_step(run)
    per_robot = int(np.ceil((run.t[-1] - run.t[0]) / step)) - 1
    assert len(arrows) >= 2 * per_robot >= 8
    for a in arrows:
        (x0, y0), (x1, y1) = a._posA_posB  # tail and tip in data coordinates
        assert (x1 > x0 and abs(y1 - y0) < 1e-12) or (y1 < y0 and abs(x1 - x0) < 1e-12)
    times = [t.get_text() for t in ax.texts if t.get_text().endswith(" s")]
    assert len(times) == per_robot  # the times ride on one robot's arrows
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("direction of travel" in t and f"{step:g} s" in t for t in labels)
