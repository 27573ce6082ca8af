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
from cbfmix.record import Record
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
    rec = synthetic_record(n, oa + arena, geometry={"human_robot": n - 1})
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
