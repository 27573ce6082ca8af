"""``cbfmix --help`` reads as plain text, every job command explains itself, and the progress
bar of ``simulate`` shows on a terminal only."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cbfmix.cli import PROCESSES, build_parser, main

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"
MARKUP = re.compile(r"``|:(class|func|mod|meth|attr):|\*\*|^\.\. ", re.MULTILINE)
JOBS = ("check", "simulate", "plot", "finalize")


def _help(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    return capsys.readouterr().out


def _subparser(name: str) -> argparse.ArgumentParser:
    ap = build_parser(name)
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_top_level_help_is_plain_text_with_examples(capsys):
    out = _help(["--help"], capsys)
    assert not MARKUP.search(out), MARKUP.search(out).group(0)
    assert "control barrier functions" in out
    assert "examples:" in out and "cbfmix simulate config/scenarios/k5_huil.yaml" in out
    for name in (*JOBS, *(p[0] for p in PROCESSES)):
        assert re.search(rf"^\s+{name}\s+\S", out, re.MULTILINE), f"{name} has no help line"


@pytest.mark.parametrize("name", JOBS)
def test_job_commands_have_a_description_and_positional_help(name, capsys):
    p = _subparser(name)
    assert p.description and len(p.description) > 60, name
    positionals = [a for a in p._actions if not a.option_strings]
    assert positionals, name
    for a in positionals:
        assert a.help and a.metavar, f"{name}: positional {a.dest} has no help or metavar"
    out = _help([name, "--help"], capsys)
    assert not MARKUP.search(out)
    assert p.description.split()[0] in out
    for a in positionals:
        assert a.help.split()[0] in out


@pytest.mark.parametrize("name", [p[0] for p in PROCESSES])
def test_process_command_help_has_no_markup(name, capsys):
    out = _help([name, "--help"], capsys)
    assert not MARKUP.search(out), (name, MARKUP.search(out).group(0))


# ------------------------------------------------------------------ the progress bar

BAR = re.compile(r"\[[#.]{30}\]\s+\d+\.\d %")


def _simulate_stderr(extra: list[str], *, tty: bool, tmp_path: Path) -> str:
    """stderr of a short ``cbfmix simulate`` run, on a pseudo-terminal or a pipe."""
    cmd = [sys.executable, "-m", "cbfmix", "simulate", str(K5), "--duration", "1", *extra]
    env = {**os.environ, "COLUMNS": "100"}
    if not tty:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
        assert res.returncode == 0, res.stderr
        return res.stderr
    import pty

    master, slave = pty.openpty()
    try:
        res = subprocess.run(
            cmd, stdout=subprocess.PIPE, stderr=slave, timeout=120, env=env, cwd=tmp_path
        )
        os.close(slave)
        slave = -1
        chunks = []
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # EIO once the terminal's other end is closed and drained
                break
            if not data:
                break
            chunks.append(data)
    finally:
        if slave >= 0:
            os.close(slave)
        os.close(master)
    assert res.returncode == 0
    return b"".join(chunks).decode(errors="replace")


@pytest.mark.skipif(sys.platform == "win32", reason="needs a pseudo-terminal")
def test_the_progress_bar_shows_on_a_terminal_only(tmp_path):
    on_tty = _simulate_stderr([], tty=True, tmp_path=tmp_path)
    assert BAR.search(on_tty), on_tty[-300:]
    assert "100.0 %" in on_tty
    assert not BAR.search(_simulate_stderr([], tty=False, tmp_path=tmp_path))
    quiet = _simulate_stderr(["--quiet"], tty=True, tmp_path=tmp_path)
    assert not BAR.search(quiet) and quiet.strip() == "", quiet
