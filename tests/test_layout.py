"""Package layout: process folders map to cbfmix subpackages; the core stays pure."""

import subprocess
import sys


def test_cbfmix_operator_and_stdlib_operator_side_by_side():
    import operator

    import cbfmix.operator

    assert operator.add(2, 3) == 5, "the standard library's operator is untouched"
    assert cbfmix.operator.__name__ == "cbfmix.operator"
    assert cbfmix.operator.__file__ != operator.__file__ if hasattr(operator, "__file__") else True
    assert hasattr(cbfmix.operator, "ScriptSource")


def test_process_folders_are_subpackages():
    import cbfmix.agent
    import cbfmix.mocap_bridge
    import cbfmix.sim

    for mod, folder in (
        (cbfmix.agent, "agent"),
        (cbfmix.mocap_bridge, "mocap_bridge"),
        (cbfmix.sim, "sim"),
    ):
        assert mod.__file__.replace("\\", "/").endswith(f"{folder}/__init__.py")


def test_core_imports_no_transport_or_viewer():
    code = (
        "import sys, cbfmix.core.centralized, cbfmix.core.rows, cbfmix.core.mixer, cbfmix.simulate;"
        "bad = [m for m in ('zenoh', 'rerun', 'matplotlib') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_plain_import_operator_from_the_checkout_is_the_standard_library():
    """In a clean venv nothing imports the stdlib operator before the repo root is on sys.path;
    then ``import operator`` finds operator/ and must still behave as the standard library."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = (
        "import sys; assert 'operator' not in sys.modules;"
        "import collections, operator;"
        "assert operator.add(2, 3) == 5 and operator.itemgetter(1)([5, 6]) == 6;"
        "assert not hasattr(operator, 'ScriptSource')"
    )
    r = subprocess.run(
        [sys.executable, "-S", "-c", code], cwd=root, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr


def test_every_package_folder_is_listed_for_the_wheel():
    """pyproject lists packages by hand (discovery cannot map agent/ to cbfmix.agent): a new
    package folder missing from the list would be left out of every non-editable install."""
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    conf = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(conf["packages"])
    mapped = {folder: name for name, folder in conf["package-dir"].items()}
    found = set()
    for init in root.glob("*/**/__init__.py"):
        rel = init.parent.relative_to(root)
        top = rel.parts[0]
        if top not in mapped:
            continue
        found.add(".".join([mapped[top], *rel.parts[1:]]))
    assert found, "no package folders found"
    assert found <= listed, f"missing from pyproject's packages: {sorted(found - listed)}"
    assert listed <= found, f"listed but not a package folder: {sorted(listed - found)}"


def test_no_file_cites_a_team_document_the_repository_lacks():
    """Docs, comments and scenario files cite only what is in the repository."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        ["git", "ls-files"], cwd=root, capture_output=True, text=True, timeout=60
    ).stdout.split()
    if not out:  # not a git checkout (an sdist): scan the usual folders
        out = [str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()]
    # the repository's own docs/algorithms.md may be cited (tests/test_docs_links.py checks
    # that every docs/... mention resolves); the team's documents may not
    bad = re.compile(r"stack-notes|\.\./shared|shared/docs|/work/")
    hits = []
    for rel in out:
        if not rel.endswith((".py", ".md", ".yaml", ".yml", ".json5", ".toml")):
            continue
        if rel == "tests/test_layout.py":
            continue
        text = (root / rel).read_text(errors="replace")
        hits += [f"{rel}: {m.group(0)}" for m in bad.finditer(text)]
    assert not hits, hits


TEAM_WITHOUT_SIMULATE = """
import sys

import cbfmix.team as team
from cbfmix.scenario import parse_scenario

scn = parse_scenario({
    "name": "t", "robots": {"start": [[0, 0], [1, 0]]},
    "formation": {"shape": [[0, 0], [1, 0]], "edges": [[1, 2]]},
    "safety": {"alpha": 1.0, "collision": {"radius": 0.5}},
    "control": {"rate_hz": 10}, "sim": {"rate_hz": 10, "duration_s": 1},
})
for schedule in ("pipelined", "lockstep"):
    ctl = team.make_controller(scn, "half", schedule=schedule)
    out = ctl.tick(0, 0.0, scn.start.copy(), None, None, scn.start * 0)
    assert out.u.shape == (2, 2), out.u
assert type(team.make_controller(scn, "centralized")).__name__ == "CentralizedController"
loaded = sorted(m for m in ("cbfmix.simulate", "cbfmix.team") if m in sys.modules)
print(loaded)
sys.exit(0 if loaded == ["cbfmix.team"] else 1)
"""

SIMULATE_WITH_TEAM = """
import sys

import cbfmix.controller as c
import cbfmix.simulate as s

assert "cbfmix.team" in sys.modules
assert s.TickOutput is c.TickOutput and s.CentralizedController is c.CentralizedController
assert s.make_controller is sys.modules["cbfmix.team"].make_controller
"""


def test_the_team_does_not_import_the_simulation():
    """cbfmix.team (the in-process distributed team) and cbfmix.simulate (the closed loop that
    runs a team) do not import each other in a loop: importing the team and running its ticks
    on both schedules leaves cbfmix.simulate unimported; the simulation imports the team and
    still offers the names it had (TickOutput, CentralizedController, make_controller)."""
    for code in (TEAM_WITHOUT_SIMULATE, SIMULATE_WITH_TEAM):
        r = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
        )
        assert r.returncode == 0, r.stdout + r.stderr
