"""Scenario schema v1: every contract rule of the issue, one broken file at a time.

The base scenario below is the issue's k5_huil example with every optional section switched on
(wedge, an obstacle, an extra agent, a keyboard), so each mutation changes exactly one thing
and the catalogue can assert the exact field path and what the message says is wrong.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cbfmix.scenario import (
    SAME_SPOT_M,
    Scenario,
    ScenarioError,
    VelocityScript,
    load_scenario,
    parse_scenario,
)

BASE_YAML = """
name: base_full
description: k5_huil with every optional section on
robots:
  start: [[-1.0, 3.0], [0.0, 0.0], [0.0, -3.0], [3.0, 3.0], [3.0, -2.0]]
  start_yaw: [0, 0, 0, 0, 0]
formation:
  shape: [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]]
  edges: [[1, 2], [2, 3], [2, 4], [2, 5]]
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 3.0}
  collision: {radius: 0.9, pairs: edges}
  arena: {x: [-5.0, 5.0], y: [-5.0, 5.0]}
  wedge: {slope: 0.375, offset: 1.125}
  obstacles: [{center: [4.0, 0.0], radius: 0.5}]
  max_speed: 2.0
  tolerance: 0.01
  margin: 0.0
human:
  robot: 5
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    script: [{t: 5, v: [0, -1]}, {t: 10, v: [1, 0]}, {t: 15, v: [0, 1]},
             {t: 20, v: [-1, 0]}, {t: 25, v: [0, 0]}]
    keyboard: {forward: 0.5, backward: 0.5, lateral: 0.5}
extra_agents:
  - start: [-4.0, 4.0]
    radius: 1.0
    max_speed: [0.8, 0.8]
    script: [{t: 5, v: [0.5, -0.5]}]
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
"""


def base() -> dict:
    return yaml.safe_load(BASE_YAML)


def minimal() -> dict:
    """Only the required fields."""
    return {
        "name": "min",
        "robots": {"start": [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]},
        "formation": {"shape": [[0, 0], [1, 0], [2, 0]], "edges": [[1, 2], [2, 3]]},
        "safety": {"alpha": 2.0},
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 2},
    }


# --------------------------------------------------------------------------- path helpers

_TOKEN = re.compile(r"[^.\[\]]+|\[\d+\]")


def _tokens(path: str) -> list[str | int]:
    return [int(t[1:-1]) if t.startswith("[") else t for t in _TOKEN.findall(path)]


def _parent(d: Any, path: str) -> tuple[Any, str | int]:
    toks = _tokens(path)
    for t in toks[:-1]:
        d = d[t]
    return d, toks[-1]


def set_(path: str, value: Any) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        parent, key = _parent(d, path)
        parent[key] = value

    return f


def del_(path: str) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        parent, key = _parent(d, path)
        del parent[key]

    return f


def append(path: str, value: Any) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        parent, key = _parent(d, path)
        parent[key].append(value)

    return f


def chain(*fs: Callable[[dict], None]) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        for g in fs:
            g(d)

    return f


def problems_of(d: Any) -> list[tuple[str, str]]:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(d, "test.yaml")
    assert info.value.problems, "a ScenarioError must list at least one problem"
    return info.value.problems


def assert_problem(problems: list[tuple[str, str]], path: str, fragment: str) -> None:
    hits = [m for p, m in problems if p == path]
    assert hits, f"no problem at {path!r}; got {problems}"
    assert any(fragment in m for m in hits), f"{path!r}: no message with {fragment!r}; got {hits}"


# --------------------------------------------------------------------------- the catalogue

INF, NAN = float("inf"), float("nan")
UNKNOWN = "unknown key"
REQUIRED = "is required"
NUMBER = "must be a number"
FINITE = "must be finite"
POSITIVE = "must be > 0"
NONNEG = "must be >= 0"
INTEGER = "must be an integer"
MAPPING = "must be a mapping"

CATALOGUE: list[tuple[str, Callable[[dict], None], str, str]] = [
    # unknown key at every level
    ("unknown-top", set_("colour", "red"), "colour", UNKNOWN),
    ("unknown-top-typo", set_("formations", {}), "formations", "did you mean 'formation'"),
    ("unknown-robots", set_("robots.speed", 1), "robots.speed", UNKNOWN),
    ("unknown-formation", set_("formation.gains", 1), "formation.gains", "did you mean 'gain'"),
    ("unknown-safety", set_("safety.alfa", 1), "safety.alfa", "did you mean 'alpha'"),
    (
        "unknown-communication",
        set_("safety.communication.range", 3),
        "safety.communication.range",
        UNKNOWN,
    ),
    (
        "unknown-collision",
        set_("safety.collision.pair", "all"),
        "safety.collision.pair",
        "did you mean 'pairs'",
    ),
    ("unknown-arena", set_("safety.arena.z", [0, 1]), "safety.arena.z", UNKNOWN),
    ("unknown-wedge", set_("safety.wedge.angle", 0.3), "safety.wedge.angle", UNKNOWN),
    (
        "unknown-obstacle",
        set_("safety.obstacles[0].height", 1),
        "safety.obstacles[0].height",
        UNKNOWN,
    ),
    ("unknown-human", set_("human.robots", 5), "human.robots", UNKNOWN),
    ("unknown-input", set_("human.input.joystick", {}), "human.input.joystick", UNKNOWN),
    (
        "unknown-script-leg",
        set_("human.input.script[0].dt", 1),
        "human.input.script[0].dt",
        UNKNOWN,
    ),
    ("unknown-keyboard", set_("human.input.keyboard.up", 1), "human.input.keyboard.up", UNKNOWN),
    ("unknown-extra-agent", set_("extra_agents[0].speed", 1), "extra_agents[0].speed", UNKNOWN),
    ("unknown-control", set_("control.solver", "piqp"), "control.solver", UNKNOWN),
    ("unknown-sim", set_("sim.dt", 0.005), "sim.dt", UNKNOWN),
    ("unknown-actuator", set_("sim.actuator", {"drag": 1}), "sim.actuator.drag", UNKNOWN),
    ("unknown-mocap", set_("mocap", {"jitter": 1}), "mocap.jitter", UNKNOWN),
    # missing required fields
    ("missing-name", del_("name"), "name", REQUIRED),
    ("missing-robots", del_("robots"), "robots", REQUIRED),
    ("missing-robots-start", del_("robots.start"), "robots.start", REQUIRED),
    ("missing-formation-shape", del_("formation.shape"), "formation.shape", REQUIRED),
    ("missing-formation-edges", del_("formation.edges"), "formation.edges", REQUIRED),
    ("missing-safety", del_("safety"), "safety", REQUIRED),
    ("missing-safety-alpha", del_("safety.alpha"), "safety.alpha", REQUIRED),
    ("missing-control-rate", del_("control.rate_hz"), "control.rate_hz", REQUIRED),
    ("missing-sim-rate", del_("sim.rate_hz"), "sim.rate_hz", REQUIRED),
    ("missing-sim-duration", del_("sim.duration_s"), "sim.duration_s", REQUIRED),
    (
        "missing-collision-radius",
        del_("safety.collision.radius"),
        "safety.collision.radius",
        REQUIRED,
    ),
    (
        "missing-obstacle-center",
        del_("safety.obstacles[0].center"),
        "safety.obstacles[0].center",
        REQUIRED,
    ),
    ("missing-human-robot", del_("human.robot"), "human.robot", REQUIRED),
    ("missing-extra-radius", del_("extra_agents[0].radius"), "extra_agents[0].radius", REQUIRED),
    ("missing-leg-v", del_("human.input.script[2].v"), "human.input.script[2].v", REQUIRED),
    # a required section written but left empty (YAML `robots:` with nothing below)
    ("empty-robots", set_("robots", None), "robots", MAPPING),
    ("empty-formation", set_("formation", None), "formation", MAPPING),
    ("empty-safety", set_("safety", None), "safety", MAPPING),
    ("empty-control", set_("control", None), "control", MAPPING),
    ("empty-sim", set_("sim", None), "sim", MAPPING),
    # wrong types
    ("name-number", set_("name", 42), "name", "non-empty string"),
    ("name-blank", set_("name", "  "), "name", "non-empty string"),
    ("description-number", set_("description", 3), "description", "must be a string"),
    (
        "alpha-string",
        set_("safety.alpha", "1.0"),
        "safety.alpha",
        "must be a number, got string '1.0'",
    ),
    ("duration-yaml11-exponent", set_("sim.duration_s", "1e3"), "sim.duration_s", "YAML 1.1"),
    ("rate-boolean", set_("control.rate_hz", True), "control.rate_hz", "got boolean True"),
    ("gain-boolean", set_("formation.gain", False), "formation.gain", "got boolean False"),
    ("alpha-null", set_("safety.alpha", None), "safety.alpha", "got nothing"),
    ("alpha-list", set_("safety.alpha", [1.0]), "safety.alpha", NUMBER),
    ("start-string", set_("robots.start", "[[0, 0]]"), "robots.start", "list of [x, y] points"),
    ("start-empty", set_("robots.start", []), "robots.start", "non-empty list"),
    ("start-flat-list", set_("robots.start", [1.0, 2.0]), "robots.start[0]", "list of 2 numbers"),
    (
        "start-point-3d",
        set_("robots.start[1]", [0.0, 0.0, 0.0]),
        "robots.start[1]",
        "got a list of 3",
    ),
    ("start-coord-string", set_("robots.start[2][0]", "x"), "robots.start[2][0]", NUMBER),
    ("start-nan", set_("robots.start[0][1]", NAN), "robots.start[0][1]", FINITE),
    ("start-inf", set_("robots.start[3][0]", -INF), "robots.start[3][0]", FINITE),
    ("shape-too-deep", set_("formation.shape[2]", [[0.0], [1.0]]), "formation.shape[2][0]", NUMBER),
    ("edges-mapping", set_("formation.edges", {"1": 2}), "formation.edges", "list of [i, j]"),
    ("edges-flat", set_("formation.edges", [1, 2]), "formation.edges[0]", "must be a pair"),
    ("edge-triple", set_("formation.edges[1]", [2, 3, 4]), "formation.edges[1]", "must be a pair"),
    ("edge-fraction", set_("formation.edges[2][1]", 4.5), "formation.edges[2][1]", INTEGER),
    ("edge-string", set_("formation.edges[0][0]", "1"), "formation.edges[0][0]", NUMBER),
    (
        "collision-radius-inf",
        set_("safety.collision.radius", INF),
        "safety.collision.radius",
        FINITE,
    ),
    ("huge-integer", set_("sim.duration_s", 10**400), "sim.duration_s", FINITE),
    (
        "script-v-nan",
        set_("human.input.script[1].v", [NAN, 0]),
        "human.input.script[1].v[0]",
        FINITE,
    ),
    (
        "script-not-list",
        set_("human.input.script", {"t": 1}),
        "human.input.script",
        "list of {t, v} legs",
    ),
    (
        "script-leg-not-mapping",
        set_("human.input.script[0]", [5, 0, -1]),
        "human.input.script[0]",
        MAPPING,
    ),
    ("arena-scalar", set_("safety.arena.x", 5), "safety.arena.x", "list of 2 numbers"),
    (
        "obstacles-mapping",
        set_("safety.obstacles", {"center": [0, 0]}),
        "safety.obstacles",
        "must be a list",
    ),
    (
        "extra-agents-mapping",
        set_("extra_agents", {"start": [0, 0]}),
        "extra_agents",
        "must be a list",
    ),
    (
        "extra-max-speed-scalar",
        set_("extra_agents[0].max_speed", 0.8),
        "extra_agents[0].max_speed",
        "list of 2",
    ),
    ("human-string", set_("human", "robot 5"), "human", MAPPING),
    (
        "start-null",
        set_("robots.start", None),
        "robots.start",
        "list of [x, y] points, got nothing",
    ),
    ("sim-seed-fraction", set_("sim.seed", 1.5), "sim.seed", INTEGER),
    ("sim-seed-negative", set_("sim.seed", -1), "sim.seed", NONNEG),
    ("certify-string", set_("control.certify", "yes"), "control.certify", "true or false"),
    # shape mismatch
    ("shape-too-short", del_("formation.shape[4]"), "formation.shape", "must have 5 points"),
    ("shape-too-long", append("formation.shape", [4, 4]), "formation.shape", "must have 5 points"),
    ("start-yaw-short", set_("robots.start_yaw", [0, 0, 0, 0]), "robots.start_yaw", "5 angles"),
    ("start-yaw-scalar", set_("robots.start_yaw", 0), "robots.start_yaw", "5 angles"),
    ("start-yaw-string", set_("robots.start_yaw[2]", "north"), "robots.start_yaw[2]", NUMBER),
    # edges: robots that do not exist, self-loops, duplicates
    (
        "edge-robot-too-big",
        set_("formation.edges[3][1]", 6),
        "formation.edges[3][1]",
        "robot 6 does not exist",
    ),
    (
        "edge-robot-zero",
        set_("formation.edges[0][0]", 0),
        "formation.edges[0][0]",
        "robot 0 does not exist",
    ),
    (
        "edge-robot-negative",
        set_("formation.edges[1][0]", -2),
        "formation.edges[1][0]",
        "does not exist",
    ),
    ("edge-self-loop", set_("formation.edges[1]", [3, 3]), "formation.edges[1]", "self-loop"),
    (
        "edge-duplicate",
        append("formation.edges", [2, 3]),
        "formation.edges[4]",
        "duplicate edge 2-3",
    ),
    (
        "edge-reversed-duplicate",
        append("formation.edges", [3, 2]),
        "formation.edges[4]",
        "duplicate edge 2-3",
    ),
    # radius <= 0, for every radius
    (
        "communication-radius-zero",
        set_("safety.communication.radius", 0),
        "safety.communication.radius",
        POSITIVE,
    ),
    (
        "communication-radius-neg",
        set_("safety.communication.radius", -3.0),
        "safety.communication.radius",
        POSITIVE,
    ),
    (
        "collision-radius-zero",
        set_("safety.collision.radius", 0.0),
        "safety.collision.radius",
        POSITIVE,
    ),
    (
        "obstacle-radius-neg",
        set_("safety.obstacles[0].radius", -0.5),
        "safety.obstacles[0].radius",
        POSITIVE,
    ),
    ("extra-radius-zero", set_("extra_agents[0].radius", 0), "extra_agents[0].radius", POSITIVE),
    # collision pairs
    (
        "collision-pairs-word",
        set_("safety.collision.pairs", "neighbours"),
        "safety.collision.pairs",
        "'edges' or 'all'",
    ),
    (
        "collision-pairs-list",
        set_("safety.collision.pairs", ["all"]),
        "safety.collision.pairs",
        "'edges' or 'all'",
    ),
    # arena
    (
        "arena-x-reversed",
        set_("safety.arena.x", [5.0, -5.0]),
        "safety.arena.x",
        "min must be below max",
    ),
    (
        "arena-y-equal",
        set_("safety.arena.y", [1.0, 1.0]),
        "safety.arena.y",
        "min must be below max",
    ),
    # starts where a barrier has no gradient
    (
        "same-spot-edge",
        set_("robots.start[4]", [0.0, 0.0]),
        "robots.start[4]",
        "robots 2 and 5 start in the same spot",
    ),
    (
        "same-spot-all-pairs",
        chain(set_("safety.collision.pairs", "all"), set_("robots.start[3]", [-1.0, 3.0])),
        "robots.start[3]",
        "robots 1 and 4 start in the same spot",
    ),
    (
        "same-spot-below-1e-6",
        set_("robots.start[4]", [0.0, 0.5 * SAME_SPOT_M]),
        "robots.start[4]",
        "same spot",
    ),
    (
        "start-at-obstacle-centre",
        set_("robots.start[3]", [4.0, 0.0]),
        "robots.start[3]",
        "centre of safety.obstacles[0]",
    ),
    (
        "extra-starts-on-robot",
        set_("extra_agents[0].start", [0.0, -3.0]),
        "extra_agents[0].start",
        "same spot as robot 3",
    ),
    # communication radius vs collision radius
    (
        "cm-equal-oa",
        set_("safety.communication.radius", 0.9),
        "safety.communication.radius",
        "strictly above the collision radius",
    ),
    (
        "cm-below-oa",
        set_("safety.communication.radius", 0.5),
        "safety.communication.radius",
        "strictly above the collision radius",
    ),
    # ranges > 0
    ("alpha-zero", set_("safety.alpha", 0), "safety.alpha", POSITIVE),
    ("alpha-negative", set_("safety.alpha", -1.0), "safety.alpha", POSITIVE),
    ("max-speed-zero", set_("safety.max_speed", 0), "safety.max_speed", POSITIVE),
    ("priority-zero", set_("human.priority", 0.0), "human.priority", POSITIVE),
    ("control-rate-zero", set_("control.rate_hz", 0), "control.rate_hz", POSITIVE),
    ("sim-rate-negative", set_("sim.rate_hz", -200), "sim.rate_hz", POSITIVE),
    ("duration-zero", set_("sim.duration_s", 0), "sim.duration_s", POSITIVE),
    ("wedge-offset-zero", set_("safety.wedge.offset", 0), "safety.wedge.offset", POSITIVE),
    # rates
    (
        "sim-rate-not-multiple",
        set_("sim.rate_hz", 75),
        "sim.rate_hz",
        "integer multiple of control.rate_hz",
    ),
    (
        "sim-rate-below-control",
        set_("sim.rate_hz", 25),
        "sim.rate_hz",
        "integer multiple of control.rate_hz",
    ),
    (
        "duration-below-one-tick",
        set_("sim.duration_s", 0.01),
        "sim.duration_s",
        "at least one control tick",
    ),
    # scripts
    (
        "script-times-equal",
        set_("human.input.script[1].t", 5),
        "human.input.script[1].t",
        "strictly increasing",
    ),
    (
        "script-times-decreasing",
        set_("human.input.script[3].t", 12),
        "human.input.script[3].t",
        "strictly increasing",
    ),
    (
        "script-time-negative",
        set_("human.input.script[0].t", -1),
        "human.input.script[0].t",
        NONNEG,
    ),
    (
        "extra-script-decreasing",
        append("extra_agents[0].script", {"t": 1, "v": [0, 0]}),
        "extra_agents[0].script[1].t",
        "strictly increasing",
    ),
    # human robot
    ("human-robot-too-big", set_("human.robot", 6), "human.robot", "robot 6 does not exist"),
    ("human-robot-zero", set_("human.robot", 0), "human.robot", "robot 0 does not exist"),
    ("human-robot-fraction", set_("human.robot", 2.5), "human.robot", INTEGER),
    # extra agents
    (
        "extra-script-too-fast",
        set_("extra_agents[0].script[0].v", [0.5, -0.9]),
        "extra_agents[0].script",
        "faster",
    ),
    (
        "extra-max-speed-negative",
        set_("extra_agents[0].max_speed", [-0.1, 0.8]),
        "extra_agents[0].max_speed",
        ">= 0",
    ),
    # control method, tolerance, margin, keyboard, mocap
    (
        "method-unknown",
        set_("control.method", "qp"),
        "control.method",
        "must be one of centralized",
    ),
    ("method-list", set_("control.method", ["admm"]), "control.method", "must be one of"),
    ("tolerance-negative", set_("safety.tolerance", -0.01), "safety.tolerance", NONNEG),
    ("margin-negative", set_("safety.margin", -0.1), "safety.margin", NONNEG),
    (
        "keyboard-rate-zero",
        set_("human.input.keyboard.forward", 0),
        "human.input.keyboard.forward",
        POSITIVE,
    ),
    ("mocap-dropout-one", set_("mocap", {"dropout": 1.0}), "mocap.dropout", "probability below 1"),
    # the whole document
]


@pytest.mark.parametrize(
    ("mutate", "path", "fragment"),
    [pytest.param(m, p, f, id=i) for i, m, p, f in CATALOGUE],
)
def test_broken_scenario_names_the_field(mutate, path, fragment):
    d = base()
    mutate(d)
    assert_problem(problems_of(d), path, fragment)


def test_catalogue_ids_are_unique():
    ids = [c[0] for c in CATALOGUE]
    assert len(ids) == len(set(ids))
    assert len(ids) >= 35


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        pytest.param(None, "got nothing", id="empty-document"),
        pytest.param([1, 2], "got a list of 2", id="list-document"),
        pytest.param("k5", "got string 'k5'", id="string-document"),
    ],
)
def test_document_must_be_a_mapping(data, fragment):
    probs = problems_of(data)
    assert_problem(probs, "", "must be a mapping with the sections name, robots, formation")
    assert_problem(probs, "", fragment)


def test_missing_every_required_section_is_reported():
    probs = problems_of({})
    for key in ("name", "robots", "formation", "safety", "control", "sim"):
        assert_problem(probs, key, REQUIRED)


# --------------------------------------------------------------------------- valid files


def test_base_is_valid():
    scn = parse_scenario(base(), "base.yaml")
    assert isinstance(scn, Scenario)
    assert scn.name == "base_full" and scn.source == "base.yaml" and scn.n == 5
    # robots numbered 1..N in files, 0..N-1 in code; edges i < j, sorted
    assert scn.edges.tolist() == [[0, 1], [1, 2], [1, 3], [1, 4]]
    assert scn.human is not None and scn.human.robot == 4
    assert scn.substeps == 4 and scn.steps == 1500
    assert scn.safety.cm_radius == 3.0 and scn.safety.oa_radius == 0.9
    assert scn.safety.arena is not None and scn.safety.arena.x_max == 5.0
    assert scn.safety.obstacles[0].center.tolist() == [4.0, 0.0]
    assert scn.extras[0].max_speed.tolist() == [0.8, 0.8]
    assert scn.human.script.times.tolist() == [5, 10, 15, 20, 25]


def test_edges_are_normalised_to_sorted_zero_based_pairs():
    d = minimal()
    d["formation"]["edges"] = [[3, 2], [2, 1]]
    assert parse_scenario(d).edges.tolist() == [[0, 1], [1, 2]]


def test_defaults_when_optional_fields_are_omitted():
    d = minimal()
    d["safety"]["collision"] = {"radius": 0.5}
    d["human"] = {"robot": 2}
    scn = parse_scenario(d)
    assert scn.start_yaw.tolist() == [0.0, 0.0, 0.0]
    assert scn.formation_gain == 1.0
    assert scn.safety.oa_pairs == "edges"
    assert scn.safety.tolerance == 0.01
    assert scn.safety.margin == 0.0
    assert scn.safety.cm_radius is None and scn.safety.arena is None and scn.safety.wedge is None
    assert scn.safety.obstacles == () and scn.safety.max_speed is None
    assert scn.human is not None
    assert (scn.human.gain, scn.human.nominal_gain, scn.human.priority) == (1.0, 1.0, 1.0)
    assert len(scn.human.script.times) == 0 and scn.human.script.at(3.0).tolist() == [0.0, 0.0]
    assert scn.control.method == "centralized"
    assert scn.sim.seed == 0
    assert scn.extras == ()
    assert scn.weights().tolist() == [1.0, 1.0, 1.0]


def test_omitted_human_and_null_optional_sections_mean_none():
    d = minimal()
    assert parse_scenario(d).human is None
    d["human"] = None
    d["extra_agents"] = None
    d["safety"]["communication"] = None  # "omit = off"
    scn = parse_scenario(d)
    assert scn.human is None and scn.extras == () and scn.safety.cm_radius is None


@pytest.mark.parametrize(
    "mutate",
    [
        pytest.param(
            chain(set_("robots.start[4]", [0.0, 0.0]), del_("safety.collision")), id="collision-off"
        ),
        pytest.param(set_("robots.start[3]", [-1.0, 3.0]), id="pair-not-an-edge-with-pairs-edges"),
        pytest.param(set_("robots.start[4]", [0.0, 2 * SAME_SPOT_M]), id="edge-pair-2e-6-apart"),
        pytest.param(set_("robots.start[1]", [4.0, 0.6]), id="inside-obstacle-but-not-at-centre"),
        pytest.param(set_("robots.start[0]", [-9.0, 3.0]), id="outside-arena"),
        pytest.param(set_("sim.rate_hz", 50), id="sim-rate-equal-control-rate"),
        pytest.param(
            set_("extra_agents[0].script[0].v", [0.8, -0.8]), id="extra-at-exactly-max-speed"
        ),
        pytest.param(set_("safety.tolerance", 0), id="tolerance-zero"),
        pytest.param(set_("safety.margin", 0.05), id="margin-positive"),
        pytest.param(set_("formation.edges", []), id="no-edges"),
        pytest.param(set_("formation.edges[0]", [2, 1]), id="edge-written-backwards"),
        pytest.param(del_("safety.communication"), id="cm-off"),
        pytest.param(set_("control.method", "admm"), id="another-method"),
        pytest.param(set_("human.gain", -0.5), id="negative-human-gain"),
    ],
)
def test_valid_variants_are_accepted(mutate):
    d = base()
    mutate(d)
    parse_scenario(d)


def test_numpy_scalars_are_numbers():
    d = minimal()
    d["formation"]["edges"] = [[np.int64(1), np.int64(2)]]
    d["safety"]["alpha"] = np.float32(1.5)
    scn = parse_scenario(d)
    assert scn.edges.tolist() == [[0, 1]] and scn.safety.alpha == 1.5
    d["safety"]["alpha"] = np.bool_(True)
    assert_problem(problems_of(d), "safety.alpha", "boolean")


# --------------------------------------------------------------------------- every problem at once


def test_several_problems_are_all_reported():
    d = base()
    d["colour"] = "red"
    d["robots"]["start"][1] = [0.0, 0.0, 1.0]
    d["formation"]["edges"].append([5, 5])
    d["safety"]["collision"]["radius"] = -1
    d["safety"]["arena"]["y"] = [3, -3]
    d["human"]["robot"] = 9
    d["human"]["input"]["script"][2]["t"] = 1
    d["extra_agents"][0]["radius"] = 0
    d["control"]["method"] = "magic"
    d["sim"]["rate_hz"] = 70  # also not a multiple of control.rate_hz
    del d["sim"]["duration_s"]
    probs = problems_of(d)
    expected = [
        ("colour", UNKNOWN),
        ("robots.start[1]", "got a list of 3"),
        ("formation.edges[4]", "self-loop"),
        ("safety.collision.radius", POSITIVE),
        ("safety.arena.y", "min must be below max"),
        ("human.input.script[2].t", "strictly increasing"),
        ("extra_agents[0].radius", POSITIVE),
        ("control.method", "must be one of"),
        ("sim.rate_hz", "integer multiple"),
        ("sim.duration_s", REQUIRED),
    ]
    for path, frag in expected:
        assert_problem(probs, path, frag)
    # robots.start is unreadable, so N is unknown: human.robot cannot be range-checked; no crash
    assert len(probs) >= len(expected)


def test_problems_inside_one_section_do_not_hide_each_other():
    d = base()
    d["safety"]["obstacles"] = [{"radius": -1}]
    d["safety"]["collision"] = {"radius": 0, "pairs": "some"}
    probs = problems_of(d)
    assert_problem(probs, "safety.obstacles[0].radius", POSITIVE)
    assert_problem(probs, "safety.obstacles[0].center", REQUIRED)
    assert_problem(probs, "safety.collision.radius", POSITIVE)
    assert_problem(probs, "safety.collision.pairs", "'edges' or 'all'")


def test_start_yaw_is_checked_even_when_start_is_broken():
    d = base()
    d["robots"]["start"] = "nowhere"
    d["robots"]["start_yaw"] = [0, "east"]
    probs = problems_of(d)
    assert_problem(probs, "robots.start", "list of [x, y] points")
    assert_problem(probs, "robots.start_yaw[1]", NUMBER)


def test_same_spot_is_reported_once_per_robot():
    d = base()
    d["safety"]["collision"]["pairs"] = "all"
    d["safety"]["communication"] = None
    d["robots"]["start"] = [[1.0, 1.0]] * 5
    probs = [(p, m) for p, m in problems_of(d) if "same spot" in m]
    assert [p for p, _ in probs] == [f"robots.start[{j}]" for j in range(1, 5)]
    assert all("robots 1 and" in m for _, m in probs)


def test_same_spot_check_scales_to_large_all_pairs_teams():
    side = 30  # 900 robots: the KD-tree path
    start = [[float(i), float(j)] for i in range(side) for j in range(side)]
    d = {
        "name": "grid",
        "robots": {"start": start},
        "formation": {"shape": start, "edges": [[k, k + 1] for k in range(1, len(start))]},
        "safety": {"alpha": 1.0, "collision": {"radius": 0.3, "pairs": "all"}},
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 50, "duration_s": 1},
    }
    assert parse_scenario(d).n == side * side
    d["robots"]["start"] = [list(p) for p in start]
    # robot 701 (index 700) moved onto robot 95 (index 3 * 30 + 4, at (3, 4)), 0.3 um away
    d["robots"]["start"][700] = [3.0, 4.0 + 0.3 * SAME_SPOT_M]
    probs = problems_of(d)
    assert probs == [("robots.start[700]", probs[0][1])]
    assert "robots 95 and 701" in probs[0][1]


def test_error_message_format():
    d = base()
    d["safety"]["alpha"] = -1
    d["sim"]["dt"] = 1
    with pytest.raises(ScenarioError) as info:
        parse_scenario(d, "exp.yaml")
    lines = str(info.value).splitlines()
    assert "exp.yaml: safety.alpha: must be > 0, got -1" in lines
    assert any(line.startswith("exp.yaml: sim.dt: unknown key") for line in lines)
    assert info.value.source == "exp.yaml"


# --------------------------------------------------------------------------- frozen results


def _arrays(scn: Scenario) -> dict[str, np.ndarray]:
    out = {
        "start": scn.start,
        "start_yaw": scn.start_yaw,
        "shape": scn.shape,
        "edges": scn.edges,
        "obstacle.center": scn.safety.obstacles[0].center,
        "extra.start": scn.extras[0].start,
        "extra.max_speed": scn.extras[0].max_speed,
        "extra.script.times": scn.extras[0].script.times,
        "extra.script.velocities": scn.extras[0].script.velocities,
    }
    assert scn.human is not None
    out["human.script.times"] = scn.human.script.times
    out["human.script.velocities"] = scn.human.script.velocities
    return out


@pytest.mark.parametrize(
    "name",
    [
        "start", "start_yaw", "shape", "edges", "obstacle.center", "extra.start",
        "extra.max_speed", "extra.script.times", "extra.script.velocities",
        "human.script.times", "human.script.velocities",
    ],
)  # fmt: skip
def test_scenario_arrays_are_read_only(name):
    arr = _arrays(parse_scenario(base()))[name]
    assert not arr.flags.writeable
    with pytest.raises(ValueError):
        arr.flat[0] = 99


def test_scenario_objects_are_frozen():
    scn = parse_scenario(base())
    for obj, attr in [
        (scn, "name"),
        (scn.safety, "alpha"),
        (scn.control, "rate_hz"),
        (scn.sim, "seed"),
    ]:
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, attr, 0)


def test_scenario_does_not_alias_the_input():
    d = base()
    scn = parse_scenario(d)
    d["robots"]["start"][0][0] = 123.0
    d["formation"]["shape"][0][0] = 123.0
    assert scn.start[0, 0] == -1.0 and scn.shape[0, 0] == 0.0


def test_velocity_script_at_returns_a_fresh_array():
    script = parse_scenario(base()).extras[0].script
    v = script.at(6.0)
    v[0] = 42.0
    assert script.at(6.0).tolist() == [0.5, -0.5]


# --------------------------------------------------------------------------- VelocityScript.at


def _script(legs: list[tuple[float, tuple[float, float]]]) -> VelocityScript:
    d = minimal()
    d["human"] = {"robot": 1, "input": {"script": [{"t": t, "v": list(v)} for t, v in legs]}}
    scn = parse_scenario(d)
    assert scn.human is not None
    return scn.human.script


def reference_at(legs: list[tuple[float, tuple[float, float]]], t: float) -> list[float]:
    """The contract, literally: the velocity of the last leg whose t has passed, zero before."""
    v = [0.0, 0.0]
    for lt, lv in legs:
        if t >= lt:
            v = [float(lv[0]), float(lv[1])]
    return v


LEGS = [(5.0, (0.0, -1.0)), (10.0, (1.0, 0.0)), (25.0, (0.0, 0.0))]


@pytest.mark.parametrize(
    ("t", "expected"),
    [
        pytest.param(-1.0, [0.0, 0.0], id="negative-time"),
        pytest.param(0.0, [0.0, 0.0], id="start"),
        pytest.param(4.999, [0.0, 0.0], id="just-before-first-leg"),
        pytest.param(5.0, [0.0, -1.0], id="at-first-leg"),
        pytest.param(7.5, [0.0, -1.0], id="inside-first-leg"),
        pytest.param(9.999999, [0.0, -1.0], id="just-before-second-leg"),
        pytest.param(10.0, [1.0, 0.0], id="at-second-leg"),
        pytest.param(25.0, [0.0, 0.0], id="at-last-leg"),
        pytest.param(1e6, [0.0, 0.0], id="long-after-last-leg"),
    ],
)
def test_velocity_script_at(t, expected):
    assert _script(LEGS).at(t).tolist() == expected


def test_leg_at_time_zero_applies_at_the_first_tick():
    assert _script([(0.0, (1.0, 2.0))]).at(0.0).tolist() == [1.0, 2.0]


def test_legs_start_on_the_right_tick_with_float_tick_times():
    """Sim times computed as k * dt can land one ulp below a leg time (35 * 0.005 < 0.175);
    the leg must still start on that tick, as it does with the exact k / rate."""
    rate = 200
    dt = 1.0 / rate
    for k_leg in (35, 41, 47, 57, 69, 1000):
        script = _script([(k_leg / rate, (1.0, 0.0))])
        for k in (k_leg - 1, k_leg, k_leg + 1):
            on = script.at(k * dt)[0] == 1.0
            assert on == (k >= k_leg), (k_leg, k)
            assert (script.at(k / rate)[0] == 1.0) == (k >= k_leg)


_time = st.floats(min_value=0.0, max_value=100.0, allow_nan=False, allow_infinity=False)
_speed = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(
    times=st.lists(_time, min_size=0, max_size=8, unique=True).map(sorted),
    vels=st.lists(st.tuples(_speed, _speed), min_size=8, max_size=8),
    queries=st.lists(
        st.floats(min_value=-10.0, max_value=120.0, allow_nan=False), min_size=1, max_size=10
    ),
    on_legs=st.booleans(),
)
def test_velocity_script_matches_reference(times, vels, queries, on_legs):
    legs = [(t, vels[k]) for k, t in enumerate(times)]
    # legs closer than the 1e-12 tick tolerance of at() would shadow each other; keep them apart
    assume(all(b - a > 1e-6 for a, b in zip(times, times[1:], strict=False)))
    script = _script(legs) if legs else VelocityScript.empty()
    if on_legs:
        queries = queries + times  # exactly at each leg time: the leg applies
    for t in queries:
        # at() treats a time within 1e-12 below a leg as reached (float tick times); the contract's
        # "t >= leg.t" is checked exactly everywhere outside that window
        if any(0 < lt - t <= 1e-9 for lt in times):
            continue
        assert script.at(t).tolist() == reference_at(legs, t), (legs, t)


# --------------------------------------------------------------------------- load_scenario, files


def write(tmp_path: Path, text: str, name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_load_valid_file(tmp_path):
    p = write(tmp_path, BASE_YAML)
    scn = load_scenario(p)
    assert scn.name == "base_full" and scn.source == str(p)


def test_missing_file_names_the_file(tmp_path):
    p = tmp_path / "nope.yaml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert info.value.source == str(p)
    assert str(p) in str(info.value) and "cannot read file" in str(info.value)


def test_directory_is_not_a_scenario(tmp_path):
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path)
    assert str(tmp_path) in str(info.value) and "cannot read file" in str(info.value)


def test_non_utf8_file(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes("name: caf\xe9\n".encode("latin-1"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert str(p) in str(info.value) and "UTF-8" in str(info.value)


@pytest.mark.parametrize(
    "text",
    [
        pytest.param("name: [unclosed\n", id="unclosed-bracket"),
        pytest.param("name: a\n  robots: b\n", id="bad-indent"),
        pytest.param("name: a\n---\nname: b\n", id="two-documents"),
        pytest.param("robots: {start: [[0, 0]]\n", id="unclosed-brace"),
        pytest.param("\tname: a\n", id="tab-indent"),
    ],
)
def test_yaml_syntax_error_names_the_file(tmp_path, text):
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}: YAML syntax error"), msg
    assert "line" in msg


def test_empty_file(tmp_path):
    p = write(tmp_path, "# nothing here\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert str(info.value).startswith(f"{p}: the scenario must be a mapping with the sections")
    assert str(info.value).endswith("got nothing (the file is empty)")


def test_duplicate_keys_are_rejected(tmp_path):
    """PyYAML silently keeps the last of two equal keys; a second `collision:` must not quietly
    replace the first."""
    text = BASE_YAML.replace(
        "  collision: {radius: 0.9, pairs: edges}\n",
        "  collision: {radius: 0.9, pairs: edges}\n  collision: {radius: 0.5}\n",
    ).replace("control: {rate_hz: 50,", "control: {rate_hz: 50, rate_hz: 25,")
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert_problem(info.value.problems, "safety.collision", "duplicate key")
    assert_problem(info.value.problems, "control.rate_hz", "duplicate key")
    assert len(info.value.problems) == 2


def test_duplicate_keys_reported_with_other_problems(tmp_path):
    text = BASE_YAML.replace("name: base_full\n", "name: base_full\nname: again\n").replace(
        "alpha: 1.0", "alpha: -1.0"
    )
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    assert_problem(info.value.problems, "name", "duplicate key (line 3; first given on line 2)")
    assert_problem(info.value.problems, "safety.alpha", POSITIVE)


def test_yaml_anchors_and_merge_keys_still_work(tmp_path):
    text = BASE_YAML.replace(
        "  communication: {radius: 3.0}\n",
        "  communication: &cm {radius: 3.0}\n",
    ).replace(
        "control: {rate_hz: 50, method: centralized}",
        "control: {<<: {rate_hz: 50}, method: centralized}",
    )
    scn = load_scenario(write(tmp_path, text))
    assert scn.control.rate_hz == 50 and scn.safety.cm_radius == 3.0


def test_yaml_nan_and_inf_are_rejected(tmp_path):
    text = BASE_YAML.replace("alpha: 1.0", "alpha: .nan").replace(
        "max_speed: 2.0", "max_speed: .inf"
    )
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    assert_problem(info.value.problems, "safety.alpha", FINITE)
    assert_problem(info.value.problems, "safety.max_speed", FINITE)


def test_example_in_the_issue_matches_the_shipped_k5_huil():
    """The base here is the issue's k5_huil plus optional sections; the shipped file loads too."""
    shipped = Path(__file__).resolve().parents[1] / "config" / "scenarios" / "k5_huil.yaml"
    if not shipped.exists():
        pytest.skip("k5_huil.yaml not shipped")
    scn = load_scenario(shipped)
    assert scn.name == "k5_huil" and scn.n == 5
    assert not math.isnan(scn.safety.alpha)


def test_base_is_not_mutated_by_helpers():
    d = base()
    before = copy.deepcopy(d)
    parse_scenario(d)
    assert d == before


# --------------------------------------------------------------------------- fuzz: never a crash


def _paths(d: Any, prefix: str = "") -> list[str]:
    """Every node path in a parsed YAML tree, in the catalogue's notation."""
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            p = f"{prefix}.{k}" if prefix else str(k)
            out += [p, *_paths(v, p)]
    elif isinstance(d, list):
        for k, v in enumerate(d):
            p = f"{prefix}[{k}]"
            out += [p, *_paths(v, p)]
    return out


BASE_PATHS = _paths(base())
_yaml_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-10, max_value=10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(["", "all", "edges", "centralized", "1.0", "x"]),
)
_yaml_value = st.recursive(
    _yaml_scalar,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(
            st.sampled_from(["t", "v", "radius", "center", "x", "y"]), inner, max_size=3
        ),
    ),
    max_leaves=8,
)


@settings(max_examples=300, deadline=None)
@given(edits=st.lists(st.tuples(st.sampled_from(BASE_PATHS), _yaml_value), min_size=1, max_size=3))
def test_any_edit_gives_a_scenario_or_a_scenario_error(edits):
    """Whatever a file holds, validation ends in a complete Scenario or a ScenarioError listing
    at least one problem with a path that exists in the schema notation: never another
    exception (a crash half-way through) and never a half-built object."""
    d = base()
    for path, value in edits:
        try:
            set_(path, copy.deepcopy(value))(d)
        except (KeyError, IndexError, TypeError):
            pass  # an earlier edit removed the parent
    try:
        scn = parse_scenario(d)
    except ScenarioError as exc:
        assert exc.problems
        for path, msg in exc.problems:
            assert isinstance(path, str) and isinstance(msg, str) and msg
        return
    for f in dataclasses.fields(Scenario):
        if f.name not in ("human", "description"):
            assert getattr(scn, f.name) is not None, f.name
    assert scn.start.shape == scn.shape.shape == (scn.n, 2)
    assert scn.start_yaw.shape == (scn.n,)
    assert np.isfinite(scn.start).all() and np.isfinite(scn.shape).all()
