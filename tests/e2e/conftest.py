"""Fixtures of the end-to-end swarm tests."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="module")
def scratch_env(tmp_path_factory) -> dict:
    """The environment for launched swarms: private XDG directories, unbuffered output."""
    d = tmp_path_factory.mktemp("xdg")
    env = dict(os.environ)
    env.update(
        XDG_CONFIG_HOME=str(d / "config"), XDG_DATA_HOME=str(d / "data"), PYTHONUNBUFFERED="1"
    )
    return env


@pytest.fixture
def launches():
    """Launches a test starts (``tests.e2e.test_swarm.Launch``); every child killed after."""
    started: list = []
    yield started
    for la in started:
        la.kill_all()
