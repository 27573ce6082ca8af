"""meta.json numbers robots from 1 (meta_version 2); records written before (0-based, no
version field) still load and plot the same."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbfmix.errors import CbfmixError
from cbfmix.record import JOURNAL, META_VERSION, RecordWriter, geometry, load_record, read_meta
from cbfmix.scenario import load_scenario
from cbfmix.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config/scenarios/k5_huil.yaml"


@pytest.fixture(scope="module")
def k5():
    scn = load_scenario(K5)
    return scn, simulate(scn, duration=1.0, progress=False)


def _old_style(meta: dict) -> dict:
    """meta.json as cbfmix wrote it before meta_version 2: robots from 0, no version field."""
    g = dict(meta["geometry"])
    g["edges"] = [[i - 1, j - 1] for i, j in g["edges"]]
    if g.get("human_robot") is not None:
        g["human_robot"] -= 1
    return {"rate_hz": meta["rate_hz"], "geometry": g}


def test_meta_json_numbers_robots_from_1(k5, tmp_path: Path):
    scn, rec = k5
    assert scn.human is not None and scn.human.robot == 4  # robot 5 of the file, index 4
    rec.write(tmp_path / "write")
    simulate(scn, duration=0.2, progress=False, record_dir=tmp_path / "run")
    for d in ("write", "run"):
        meta = json.loads((tmp_path / d / "meta.json").read_text())
        assert meta["meta_version"] == META_VERSION == 2
        assert meta["geometry"]["edges"] == (np.asarray(scn.edges) + 1).tolist()
        assert meta["geometry"]["edges"] == [[1, 2], [2, 3], [2, 4], [2, 5]]  # k5_huil.yaml's
        assert meta["geometry"]["human_robot"] == 5
        assert load_record(tmp_path / d).meta == meta  # the current version reads as it is
    assert geometry(scn) == meta["geometry"]


def test_the_meta_written_at_the_start_of_a_run_is_the_new_one(k5, tmp_path: Path):
    scn, rec = k5
    w = RecordWriter(tmp_path, rec.header(), geometry(scn))
    try:
        meta = json.loads((tmp_path / "meta.json").read_text())
        assert meta["meta_version"] == 2 and meta["geometry"]["edges"][0] == [1, 2]
    finally:
        w.close()


def test_an_old_meta_reads_as_the_new_one(k5, tmp_path: Path):
    scn, rec = k5
    rec.write(tmp_path)
    new = json.loads((tmp_path / "meta.json").read_text())
    old = _old_style(new)
    assert old["geometry"]["edges"] == scn.edges.tolist()  # the old file's own numbering
    (tmp_path / "meta.json").write_text(json.dumps(old))
    got = load_record(tmp_path).meta
    assert got == new
    assert json.loads((tmp_path / "meta.json").read_text()) == old  # the file is left alone


def test_an_old_partial_record_reads_as_the_new_one(k5, tmp_path: Path):
    scn, rec = k5
    w = RecordWriter(tmp_path, rec.header(), geometry(scn))
    w.append({k: v[:10] for k, v in rec.arrays().items()})
    w.flush(rec.summary())
    new = json.loads((tmp_path / "meta.json").read_text())
    (tmp_path / "meta.json").write_text(json.dumps(_old_style(new)))
    got = load_record(tmp_path)
    w.close()
    assert got.partial and (tmp_path / JOURNAL).exists()
    assert got.meta["meta_version"] == 2 and got.meta["geometry"] == new["geometry"]


def test_read_meta_renumbers_only_version_1():
    old = {"rate_hz": 10.0, "geometry": {"edges": [[0, 1], [1, 2]], "human_robot": 0}}
    assert read_meta(old) == {
        "meta_version": 2, "rate_hz": 10.0,
        "geometry": {"edges": [[1, 2], [2, 3]], "human_robot": 1},
    }  # fmt: skip
    assert read_meta({**old, "meta_version": 1}) == read_meta(old)
    new = read_meta(old)
    assert read_meta(new) == new
    assert read_meta({}) == {"meta_version": 2}  # a partial record without meta.json
    no_human = {"geometry": {"edges": [], "human_robot": None}}
    assert read_meta(no_human)["geometry"] == {"edges": [], "human_robot": None}


@pytest.mark.parametrize(
    ("meta", "says"),
    [
        ({"meta_version": 3, "geometry": {}}, "meta_version 3 is not one this cbfmix reads"),
        ({"meta_version": "2", "geometry": {}}, "meta_version '2' is not one"),
        ({"geometry": {"edges": [[0, 1, 2]]}}, "geometry.edges must be a list of robot pairs"),
        ({"geometry": {"edges": "0-1"}}, "geometry.edges must be a list of robot pairs"),
        ({"geometry": {"edges": [[0, "x"]]}}, "geometry.edges: must be a robot number"),
        ({"meta_version": 2, "geometry": {"edges": [[0, 1]]}}, "robot number (from 1), got 0"),
        ({"geometry": {"human_robot": -1}}, "geometry.human_robot: must be a robot number"),
    ],
)
def test_a_bad_meta_is_a_one_line_error_naming_the_file(meta, says, tmp_path: Path):
    with pytest.raises(CbfmixError, match="meta.json") as exc:
        read_meta(meta, tmp_path / "meta.json")
    assert says in str(exc.value) and "\n" not in str(exc.value)


def _edge_lines(fig) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The final formation edges drawn in the trajectories figure, as endpoint pairs."""
    ax = fig.axes[0]
    out = []
    for ln in ax.get_lines():
        if ln.get_color() == "dimgray" and ln.get_linewidth() == 1.8 and len(ln.get_xdata()) == 2:
            x, y = ln.get_xdata(), ln.get_ydata()
            out.append(((float(x[0]), float(y[0])), (float(x[1]), float(y[1]))))
    return out


@pytest.mark.parametrize("style", ["new", "old"])
def test_plot_draws_the_same_edges_and_human_robot_from_either_meta(k5, tmp_path: Path, style):
    pytest.importorskip("matplotlib")
    from cbfmix import plot

    scn, rec = k5
    rec.write(tmp_path)
    if style == "old":
        new = json.loads((tmp_path / "meta.json").read_text())
        (tmp_path / "meta.json").write_text(json.dumps(_old_style(new)))
    run = plot._load(tmp_path)
    assert run.edges == [tuple(e) for e in scn.edges.tolist()]
    assert run.human_robot == scn.human.robot == 4
    want = [(tuple(rec.p[-1, i]), tuple(rec.p[-1, j])) for i, j in scn.edges.tolist()]
    assert _edge_lines(plot._trajectories_figure(run)) == want
    paths = plot.plot_record(tmp_path)
    assert [p.name for p in paths] == ["barriers.png", "deviation.png", "trajectories.png"]
    labels = [t.get_text() for t in plot._trajectories_figure(run).legends[0].get_texts()]
    assert any(t.startswith("robot 5 (human") for t in labels), labels
