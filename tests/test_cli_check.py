"""`cbfmix check FILE...`: exit 0 when every file is valid, else exit 2 with one stderr line per
problem, ``file: field.path: message``, for every bad file given."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cbfmix.cli import main

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "config" / "scenarios"

VALID = """\
name: two
robots:
  start: [[0.0, 0.0], [2.0, 0.0]]
formation:
  shape: [[0, 0], [1, 0]]
  edges: [[1, 2]]
safety:
  alpha: 1.0
  communication: {radius: 3.0}
  collision: {radius: 0.5}
control: {rate_hz: 50}
sim: {rate_hz: 200, duration_s: 2}
"""

# radius <= 0 and an edge to a robot that does not exist: two problems, two lines
BROKEN_RADIUS = VALID.replace("collision: {radius: 0.5}", "collision: {radius: -0.5}").replace(
    "edges: [[1, 2]]", "edges: [[1, 2], [2, 3]]"
)
BROKEN_UNKNOWN = VALID.replace("sim: {rate_hz: 200,", "sim: {rate_hz: 200, dt: 0.005,")
BROKEN_SYNTAX = "name: [oops\n"


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_valid_file_exits_0(tmp_path, capsys):
    f = write(tmp_path, "ok.yaml", VALID)
    assert main(["check", str(f)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.strip() == f"{f}: ok (two: 2 robots, 1 edges)"


def test_valid_file_quiet_prints_nothing(tmp_path, capsys):
    f = write(tmp_path, "ok.yaml", VALID)
    assert main(["check", "--quiet", str(f)]) == 0
    assert capsys.readouterr() == ("", "")


def test_broken_file_exits_2_naming_file_and_field(tmp_path, capsys):
    f = write(tmp_path, "bad.yaml", BROKEN_RADIUS)
    assert main(["check", str(f)]) == 2
    out, err = capsys.readouterr()
    assert "ok" not in out
    lines = err.splitlines()
    assert f"{f}: safety.collision.radius: must be > 0, got -0.5" in lines
    assert f"{f}: formation.edges[1][1]: robot 3 does not exist (robots are 1..2)" in lines
    assert len(lines) == 2, err  # one line per problem, nothing else


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        pytest.param(BROKEN_UNKNOWN, "sim.dt: unknown key", id="unknown-key"),
        pytest.param(BROKEN_SYNTAX, "YAML syntax error at line 2", id="yaml-syntax"),
        pytest.param("", "the scenario must be a mapping", id="empty-file"),
        pytest.param(
            VALID.replace("alpha: 1.0", "alpha: .nan"), "safety.alpha: must be finite", id="nan"
        ),
        pytest.param(
            VALID.replace("[2.0, 0.0]]", "[0.0, 0.0]]"),
            "robots.start[1]: robots 1 and 2 start in the same spot",
            id="same-spot",
        ),
        pytest.param(
            VALID.replace("radius: 3.0", "radius: 0.5"),
            "safety.communication.radius: must be strictly above",
            id="cm-not-above-oa",
        ),
        pytest.param(
            VALID.replace("rate_hz: 200", "rate_hz: 75"),
            "sim.rate_hz: must be an integer multiple",
            id="rates",
        ),
    ],
)
def test_broken_file_messages(tmp_path, capsys, text, expected):
    f = write(tmp_path, "bad.yaml", text)
    assert main(["check", str(f)]) == 2
    out, err = capsys.readouterr()
    assert f"{f}: {expected}" in err, err
    assert all(line.startswith(f"{f}: ") for line in err.splitlines()), err


def test_missing_file_exits_2(tmp_path, capsys):
    f = tmp_path / "absent.yaml"
    assert main(["check", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{f}: cannot read file")


def test_several_files_report_each_broken_one(tmp_path, capsys):
    good = write(tmp_path, "good.yaml", VALID)
    bad1 = write(tmp_path, "bad1.yaml", BROKEN_RADIUS)
    bad2 = write(tmp_path, "bad2.yaml", BROKEN_UNKNOWN)
    assert main(["check", str(bad1), str(good), str(bad2)]) == 2
    out, err = capsys.readouterr()
    assert f"{good}: ok" in out  # the valid file is still checked and reported
    assert f"{bad1}: safety.collision.radius:" in err
    assert f"{bad1}: formation.edges[1][1]:" in err
    assert f"{bad2}: sim.dt: unknown key" in err
    assert str(good) not in err
    assert len(err.splitlines()) == 3, err


def test_check_via_subprocess(tmp_path):
    """The real entry point (`python -m cbfmix`), as a user runs it."""
    good = write(tmp_path, "good.yaml", VALID)
    bad1 = write(tmp_path, "bad1.yaml", BROKEN_RADIUS)
    bad2 = write(tmp_path, "bad2.yaml", BROKEN_SYNTAX)
    cmd = [sys.executable, "-m", "cbfmix", "check"]
    ok = subprocess.run(
        [*cmd, str(good)], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith(f"{good}: ok") and ok.stderr == ""
    res = subprocess.run(
        [*cmd, str(good), str(bad1), str(bad2)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert f"{bad1}: safety.collision.radius: must be > 0" in res.stderr
    assert f"{bad2}: YAML syntax error" in res.stderr
    assert "Traceback" not in res.stderr
    assert f"{good}: ok" in res.stdout


def _shipped() -> list[Path]:
    return sorted(SCENARIOS.glob("*.yaml"))


def test_scenarios_are_shipped():
    assert _shipped(), f"no scenario files in {SCENARIOS}"


@pytest.mark.parametrize("path", _shipped(), ids=lambda p: p.name)
def test_every_shipped_scenario_passes_check(path, capsys):
    rc = main(["check", str(path)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert err == ""


def test_all_shipped_scenarios_at_once(capsys):
    files = [str(p) for p in sorted(SCENARIOS.glob("*.yaml"))]  # globbed now: others add files
    rc = main(["check", "--quiet", *files])
    err = capsys.readouterr().err
    assert rc == 0, err
