"""tests/conftest.py marks tests by folder: ``processes`` and ``e2e`` (registered in pyproject)."""

from __future__ import annotations

import tomllib
from pathlib import Path

from tests import conftest

ROOT = Path(__file__).resolve().parents[1]


class _Item:
    def __init__(self, path: Path):
        self.path = path
        self.markers: list[str] = []

    def add_marker(self, mark) -> None:
        self.markers.append(mark.name)


def test_tests_are_marked_by_their_folder():
    tests = ROOT / "tests"
    items = {
        "processes": _Item(tests / "processes" / "test_agent.py"),
        "e2e": _Item(tests / "e2e" / "test_swarm.py"),
        "core": _Item(tests / "core" / "test_pipelined.py"),
        "top": _Item(tests / "test_plot.py"),
        "elsewhere": _Item(ROOT / "benchmarks" / "bench_filter.py"),
    }
    conftest.pytest_collection_modifyitems(None, list(items.values()))
    assert items["processes"].markers == ["processes"]
    assert items["e2e"].markers == ["e2e"]
    assert items["core"].markers == items["top"].markers == items["elsewhere"].markers == []


def test_the_markers_are_registered_and_the_folders_exist():
    ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    names = {m.split(":", 1)[0].strip() for m in ini["markers"]}
    assert {"processes", "e2e"} <= names
    assert ini["testpaths"] == ["tests"]  # plain `python -m pytest` still runs every folder
    for folder in ("processes", "e2e"):
        assert list((ROOT / "tests" / folder).glob("test_*.py")), folder
