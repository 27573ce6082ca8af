"""The Rerun world view ships its layout: a blueprint in the .rrd next to the recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbfmix.core.rows import RowBuilder
from cbfmix.scenario import load_scenario

pytest.importorskip("rerun")

ROOT = Path(__file__).resolve().parents[1]


def _blueprint_views(rd, store) -> tuple[dict[str, str], list[str]]:
    """{view name: origin} and the container names of a blueprint store."""
    views, containers = {}, []
    for ch in rd.stream(store=store).to_chunks():
        rb = ch.to_record_batch()
        cols = rb.schema.names
        if "ViewBlueprint:display_name" in cols:
            name = rb.column("ViewBlueprint:display_name").to_pylist()[-1][0]
            views[name] = rb.column("ViewBlueprint:space_origin").to_pylist()[-1][0]
        if "ContainerBlueprint:display_name" in cols:
            containers.append(rb.column("ContainerBlueprint:display_name").to_pylist()[-1][0])
    return views, containers


@pytest.mark.parametrize("name", ["k5_huil", "s6b_sml_k5_obstacle"])
def test_the_saved_recording_carries_a_blueprint_of_world_barriers_and_agents(
    name, tmp_path, monkeypatch
):
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME"):  # rerun's analytics files, if any
        monkeypatch.setenv(var, str(tmp_path / "xdg"))
    from rerun.chunk import RrdReader

    from cbfmix.viz import Sink, WorldLogger

    scn = load_scenario(ROOT / "config" / "scenarios" / f"{name}.yaml")
    rows = RowBuilder(scn)
    names = list(rows.names)
    rrd = tmp_path / "run.rrd"
    viz = WorldLogger(scn, Sink("save", str(rrd)), "rid-test", row_names=names)
    p = np.array(scn.start, dtype=float)
    for k in range(3):
        viz.frame(tick=k, t=0.02 * k, p=p, yaw=np.zeros(scn.n), h=rows.values(p), human=[0, 0],
                  u=np.zeros((scn.n, 2)), u_ref=np.zeros((scn.n, 2)))  # fmt: skip
    viz.close()

    rd = RrdReader(str(rrd))
    (recording,) = rd.recordings()
    (bp,) = rd.blueprints()
    assert bp.application_id == recording.application_id == "cbfmix"
    views, containers = _blueprint_views(rd, bp)
    assert views["world"] == "/world"
    families = list(dict.fromkeys(n.split(":", 1)[0] for n in names))
    assert ("obstacle" in families) == (name == "s6b_sml_k5_obstacle")
    for fam in families:
        assert views[f"h: {fam}"] == f"/series/h/{fam}"
    assert views["|u - u_ref| per robot"] == "/series/u_dev"
    for i in range(1, scn.n + 1):
        assert views[f"robot {i}: h"] == f"/agents/{i}/h"
        assert views[f"robot {i}: |u - u_ref|"] == f"/agents/{i}/u_dev"
        assert f"agent {i}" in containers
    assert "barriers and deviation" in containers and "per-agent series" in containers
    # the views the launcher fills point at entities that are in the recording
    logged = {str(ch.entity_path) for ch in rd.stream().to_chunks()}
    for view, origin in views.items():
        if origin.startswith(("/world", "/series/h", "/series/u_dev")):
            assert any(e == origin or e.startswith(origin + "/") for e in logged), (view, origin)
