"""Bounded inputs: the method registry's typed options, the scenario schema's bounds, the
loader's size and depth limits, the command line's argument types, and fuzz tests asserting
that no command ever ends in a traceback (exit 0, 1 or 2 only)."""

from __future__ import annotations

import contextlib
import io
from dataclasses import fields
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbfmix import cli
from cbfmix.core.distributed import registry
from cbfmix.core.distributed.view import robot_view
from cbfmix.errors import UsageError
from cbfmix.scenario import (
    MAX_DEPTH,
    MAX_FILE_BYTES,
    MAX_ROBOTS,
    ScenarioError,
    load_scenario,
)
from cbfmix.team import plan_for

ROOT = Path(__file__).resolve().parents[1]
K5 = ROOT / "config" / "scenarios" / "k5_huil.yaml"
BASE = K5.read_text()
CTL = "control: {rate_hz: 50, method: centralized}"


# --- the registry ---------------------------------------------------------------------------


def test_every_method_builds_on_every_schedule_it_lists_with_its_default_options():
    scn = load_scenario(K5)
    view = robot_view(scn, 1)
    for name, spec in registry.METHODS.items():
        for schedule in spec.schedules:
            plan = registry.resolve(name, schedule=schedule)
            solver = plan.build(view)
            proto = registry.PipelinedSolver if plan.pipelined else registry.DistributedSolver
            assert isinstance(solver, proto), (name, schedule)
            assert plan.calls(solver)[-1] in ("finish", "step")


def test_options_of_the_same_name_have_the_same_type_in_every_method():
    # check_options(None, ...) validates a centralized scenario's options against the union
    seen: dict[str, object] = {}
    for spec in registry.METHODS.values():
        for f in fields(spec.options):
            assert seen.setdefault(f.name, f.type) == f.type, f.name


def test_every_numeric_option_is_bounded():
    for spec in registry.METHODS.values():
        for f in fields(spec.options):
            t = f.type if not isinstance(f.type, str) else f.type
            if "float" in str(t) or "int" in str(t):
                assert f.metadata["lo"] is not None and f.metadata["hi"] is not None, f.name


@pytest.mark.parametrize(
    ("method", "options", "match"),
    [
        ("admm", {"junk": 3}, "junk: is not an option of method 'admm'"),
        ("admm", {"rho": -1}, "rho: must be > 0"),
        ("admm", {"rho": 1e308}, "rho: must be <= 1e"),
        ("admm", {"rho": float("nan")}, "rho: must be a finite number"),
        ("admm", {"rho": "2"}, "rho: must be a number"),
        ("admm", {"rho": True}, "rho: must be a number"),
        ("admm", {"relax": 2.0}, "relax: must be < 2"),
        ("dual", {"certify": "yes"}, "certify: must be true or false"),
        ("dual", {"settle_rounds": 1.5}, "settle_rounds: must be an integer"),
        ("dual", {"settle_rounds": 9}, "settle_rounds: must be <= 3"),
        ("consensus", {"laplacian": "fancy"}, "laplacian: must be one of min, plain"),
        ("consensus", {"p": 10**400}, "p: is out of range"),
        ("half", {"rho": 2.0}, "rho: is not an option of method 'half'"),
    ],
)
def test_a_bad_option_is_refused_with_its_name(method, options, match):
    with pytest.raises(registry.OptionError, match=match):
        registry.check_options(method, options)


@pytest.mark.parametrize("k", [0, -3, 1e9, 2.5, float("inf"), "5"])
def test_lockstep_rounds_are_bounded(k):
    with pytest.raises(registry.OptionError, match="iterations"):
        registry.lockstep_rounds(k, None)


def test_one_option_is_checked_by_the_same_rules_as_resolve_uses():
    """registry.check_option (what the scenario's control section calls, one option at a time)
    gives the rounds to lockstep_rounds and everything else to check_options."""
    assert registry.check_option("admm", "iterations", 7) == 7
    assert registry.check_option(None, "tol", 1e-3) == 1e-3
    assert registry.check_option("admm", "rho", 3) == 3.0
    assert registry.check_option(None, "laplacian", "plain") == "plain"  # any method's
    for method, name, value, match in [
        ("admm", "iterations", 0, "iterations: must be >= 1"),
        ("dual", "tol", -1.0, "tol: must be > 0"),
        ("half", "rho", 2.0, "rho: is not an option of method 'half'"),
        (None, "junk", 1, "junk: is not an option of any distributed method"),
    ]:
        with pytest.raises(registry.OptionError, match=match):
            registry.check_option(method, name, value)


def test_the_schedule_rule():
    assert registry.resolve("admm").schedule == "pipelined"
    assert registry.resolve("admm", iterations=5).schedule == "lockstep"
    assert registry.resolve("admm", scenario_options={"tol": 1e-3}).schedule == "lockstep"
    assert registry.resolve("admm", scenario_schedule="lockstep").iterations == 10
    assert registry.resolve("admm").options.relax == 1.0  # the schedule's default
    assert registry.resolve("admm", schedule="lockstep").options.relax == 1.8
    assert registry.resolve("admm", schedule="lockstep", relax=1.2).options.relax == 1.2
    with pytest.raises(registry.UsageConflict, match="lockstep schedule's rounds"):
        registry.resolve("admm", schedule="pipelined", iterations=3)
    with pytest.raises(registry.UsageConflict, match="unknown schedule"):
        registry.resolve("admm", schedule="sideways")


def test_options_of_another_method_in_the_scenario_are_left_to_that_method():
    text = BASE.replace(CTL, "control: {rate_hz: 50, options: {rho: 3.0, p: 9}}")
    scn = _load(text)
    assert plan_for(scn, "admm").options.rho == 3.0
    assert plan_for(scn, "consensus").options.p == 9.0
    with pytest.raises(UsageError, match="rho: must be > 0"):
        plan_for(scn, "admm", rho=-2.0)


# --- the scenario schema and loader -----------------------------------------------------------


def _load(text: str, tmp: Path | None = None):
    import tempfile

    d = Path(tmp or tempfile.mkdtemp())
    f = d / "s.yaml"
    f.write_text(text)
    return load_scenario(f)


HOSTILE = [
    (BASE.replace("tolerance: 0.01", "tolerance: 1.0e+308"), "safety.tolerance"),
    (BASE.replace("tolerance: 0.01", "tolerance: 0.2"), "safety.tolerance"),
    (BASE.replace(CTL, "control: {rate_hz: 50, method: admm, options: {iterations: 1.0e+9}}"),
     "control.options.iterations"),
    (BASE.replace(CTL, "control: {rate_hz: 50, method: admm, iterations: 1000000000}"),
     "control.iterations"),
    (BASE.replace(CTL, "control: {rate_hz: 50, method: admm, options: {junk: 3}}"),
     "control.options.junk"),
    (BASE.replace(CTL, "control: {rate_hz: 50, options: {junk: 3}}"), "control.options.junk"),
    (BASE.replace(CTL, "control: {rate_hz: 50, method: dual, certify: 1}"), "control.certify"),
    (BASE.replace("duration_s: 30", "duration_s: 1.0e+308"), "sim.duration_s"),
    (BASE.replace(CTL, "control: {rate_hz: 1.0e+300, method: centralized}"), "control.rate_hz"),
    (BASE.replace("rate_hz: 200", "rate_hz: 1.0e+300"), "sim.rate_hz"),
    (BASE.replace("seed: 0}", "seed: " + "7" * 5000 + "}"), "more digits"),
    (BASE.replace("seed: 0}", "seed: 99999999999999999999}"), "sim.seed"),
    (BASE + "\nextra: " + "[" * 600 + "]" * 600 + "\n", "nested too deeply"),
    (BASE + "\nextra: " + "[" * (MAX_DEPTH + 2) + "]" * (MAX_DEPTH + 2) + "\n",
     "nested too deeply"),
    ("a: &a [1,1,1,1,1,1,1,1,1,1]\n"
     + "".join(f"{c}: &{c} [{', '.join(['*' + p] * 10)}]\n"
               for p, c in zip("abcde", "bcdef", strict=True)),
     "too large"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "field"), HOSTILE)
def test_a_hostile_scenario_is_a_one_line_error_naming_the_field(tmp_path, text, field):
    with pytest.raises(ScenarioError) as info:
        _load(text, tmp_path)
    msg = str(info.value)
    assert field in msg
    assert "Traceback" not in msg and len(msg.splitlines()) <= 2


def test_too_many_robots_and_too_big_a_file_are_refused(tmp_path):
    starts = ", ".join(f"[{i % 40 * 2.0}, {i // 40 * 2.0}]" for i in range(MAX_ROBOTS + 1))
    text = BASE.replace(
        "start: [[-1.0, 3.0], [0.0, 0.0], [0.0, -3.0], [3.0, 3.0], [3.0, -2.0]]",
        f"start: [{starts}]",
    )
    with pytest.raises(ScenarioError, match=f"at most {MAX_ROBOTS} are supported"):
        _load(text, tmp_path)
    big = tmp_path / "big.yaml"
    big.write_text(BASE + "#" + "x" * MAX_FILE_BYTES)
    with pytest.raises(ScenarioError, match="may be at most"):
        load_scenario(big)


def test_the_default_tolerance_never_exceeds_the_bound(tmp_path):
    text = BASE.replace("  tolerance: 0.01\n", "").replace(
        "collision: {radius: 0.9, pairs: edges}", "collision: {radius: 0.2, pairs: edges}"
    )
    assert _load(text, tmp_path).safety.tolerance == pytest.approx(0.1 * 0.2**2)


# --- the command line -------------------------------------------------------------------------


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``cbfmix`` in this process: (exit code, stderr). An exception escaping is a traceback."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 2
    return rc, err.getvalue()


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", str(K5), "--drop", "1.5"],
        ["simulate", str(K5), "--delay", "-0.1"],
        ["simulate", str(K5), "--seed", "-1"],
        ["simulate", str(K5), "--seed", "9" * 5000],
        ["simulate", str(K5), "--method", "admm", "--iterations", "0"],
        ["simulate", str(K5), "--method", "admm", "--iterations", "-3"],
        ["simulate", str(K5), "--method", "admm", "--iterations", "100000"],
        ["simulate", str(K5), "--method", "admm", "--tol", "-1"],
        ["simulate", str(K5), "--duration", "nan"],
        ["simulate", str(K5), "--duration", "1e308"],
        ["simulate", str(K5), "--method", "admm", "--schedule", "pipelined", "--iterations", "3"],
        ["simulate", str(K5), "--iterations", "3"],  # centralized
        ["simulate", "/nonexistent.yaml"],
        ["check", "/nonexistent.yaml"],
    ],
)
def test_every_bad_argument_is_a_one_line_error_with_exit_2(argv):
    rc, err = run_cli(argv)
    assert rc == 2, err
    assert "Traceback" not in err
    assert err.strip(), "the error says what is wrong"


FLAGS = {
    "--method": ["centralized", "half", "consensus", "dual", "admm", "bogus", ""],
    "--schedule": ["pipelined", "lockstep", "x"],
    "--iterations": ["1", "2", "0", "-1", "1e3", "abc", "99999999999999999999"],
    "--tol": ["1e-3", "0", "-1", "nan", "inf"],
    "--drop": ["0", "0.3", "1", "1.5", "-0", "nan"],
    "--delay": ["0", "0.5", "2"],
    "--seed": ["0", "7", "-1", "1.5", "18446744073709551616"],
    "--duration": ["0.06", "0.1", "0", "-2", "nan", "1e308", "x"],
    "--no-certify": None,
    "--compare-centralized": None,
    "--quiet": None,
}


@st.composite
def simulate_argv(draw):
    argv = ["simulate", str(K5)]
    for flag in draw(st.lists(st.sampled_from(sorted(FLAGS)), max_size=5, unique=True)):
        vals = FLAGS[flag]
        argv += [flag] if vals is None else [flag, draw(st.sampled_from(vals))]
    if "--duration" not in argv:
        argv += ["--duration", "0.06"]
    return argv


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(simulate_argv())
def test_fuzzed_command_lines_exit_0_1_or_2_and_never_trace_back(argv):
    rc, err = run_cli(argv)
    assert rc in (0, 1, 2), (argv, rc, err)
    assert "Traceback" not in err, (argv, err)


NUMBER_SPOTS = ["rate_hz: 50", "rate_hz: 200", "duration_s: 30", "alpha: 1.0", "radius: 3.0",
                "radius: 0.9", "max_speed: 2.0", "gain: 1.0", "seed: 0",
                "tolerance: 0.01"]  # fmt: skip
ABSURD = ["0", "-1", "1.0e+308", "-1.0e+308", ".nan", ".inf", "1e9", "'x'", "[]", "{}", "null",
          "true", "12345678901234567890123", "0.000001"]  # fmt: skip


@st.composite
def mutated_scenario(draw):
    lines = BASE.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["number", "drop", "dup", "garbage"]))
        if how == "number":
            spot = draw(st.sampled_from(NUMBER_SPOTS))
            key = spot.split(":")[0]
            text = "\n".join(lines).replace(spot, f"{key}: {draw(st.sampled_from(ABSURD))}", 1)
            lines = text.splitlines()
        elif how == "drop" and lines:
            del lines[draw(st.integers(0, len(lines) - 1))]
        elif how == "dup" and lines:
            k = draw(st.integers(0, len(lines) - 1))
            lines.insert(k, lines[k])
        else:
            k = draw(st.integers(0, len(lines)))
            lines.insert(k, draw(st.sampled_from(["  - [", "x: {", ": :", "\t", "robots: 3"])))
    return "\n".join(lines) + "\n"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
          HealthCheck.function_scoped_fixture])  # fmt: skip
@given(mutated_scenario())
def test_fuzzed_scenario_files_are_checked_or_refused_and_run_without_traceback(tmp_path, text):
    f = tmp_path / "m.yaml"
    f.write_text(text)
    rc, err = run_cli(["check", str(f)])
    assert rc in (0, 2), err
    assert "Traceback" not in err
    if rc == 0:
        rc, err = run_cli(["simulate", str(f), "--duration", "0.06", "--quiet"])
        assert rc in (0, 1, 2), err
        assert "Traceback" not in err


@pytest.mark.parametrize(
    "argv",
    [
        ["agent", str(K5), "--id", "0"],
        ["agent", str(K5), "--id", "1", "--pose-timeout", "nan"],
        ["agent", str(K5), "--id", "1", "--telemetry-every", "0"],
        ["swarm", str(K5), "--zenoh-port", "70000"],
        ["swarm", str(K5), "--duration", "-1"],
        ["sim", str(K5), "--realtime-factor", "0"],
        ["sim", str(K5), "--seed", "-2"],
        ["mocap", str(K5), "--rate", "-5"],
        ["operator", str(K5), "--forward", "nan"],
        ["driver", str(K5), "--cmd-timeout", "0"],
        ["monitor", str(K5), "--wait", "inf"],
        ["identities", "/nonexistent/x", "--robots", "0"],
    ],
)
def test_every_process_command_refuses_an_absurd_number_before_it_starts(argv):
    rc, err = run_cli(argv)
    assert rc == 2 and "error: argument" in err and "Traceback" not in err, err
