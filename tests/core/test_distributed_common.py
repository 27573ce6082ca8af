"""Properties every distributed method must have: locality, replayability, budget algebra."""

import dataclasses
import importlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbfmix.bus import InMemoryBus
from cbfmix.core.distributed import budgets, registry
from cbfmix.core.distributed.view import Message, robot_view
from cbfmix.core.rows import RowBuilder
from cbfmix.scenario import Scenario, load_scenario, parse_scenario
from cbfmix.team import DistributedController
from tests.helpers import random_team

K5 = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "k5_huil.yaml"
METHODS = ("half", "consensus", "dual", "admm")
MODULES = {"consensus": "consensus", "dual": "dual", "admm": "admm"}


def need(method):
    if method in MODULES:
        try:
            importlib.import_module(f"cbfmix.core.distributed.{MODULES[method]}")
        except ModuleNotFoundError:
            pytest.fail(f"method {method} is not implemented")


def _reachable(obj, seen=None, depth=0):
    """Objects reachable from obj through attributes and containers.

    Not through modules or classes.
    """
    if seen is None:
        seen = {}
    if id(obj) in seen or depth > 12:
        return seen
    if isinstance(obj, (str, bytes, int, float, bool, type(None), np.ndarray, np.generic, type)):
        return seen
    if callable(obj) and not hasattr(obj, "__dict__"):
        return seen
    seen[id(obj)] = obj
    children = []
    if isinstance(obj, dict):
        children = list(obj.keys()) + list(obj.values())
    elif isinstance(obj, (list, tuple, set, frozenset)):
        children = list(obj)
    else:
        if hasattr(obj, "__dict__"):
            children += list(vars(obj).values())
        for slot in getattr(type(obj), "__slots__", ()):
            if hasattr(obj, slot):
                children.append(getattr(obj, slot))
    for c in children:
        if type(c).__module__.startswith(("piqp", "builtins")) and not isinstance(
            c, (dict, list, tuple, set)
        ):
            continue
        _reachable(c, seen, depth + 1)
    return seen


def _team(method, scn, **kw):
    need(method)
    return DistributedController(scn, method, **kw)


def _run(ctl, scn, ticks, p=None, extra=None):
    p = np.array(scn.start if p is None else p, dtype=float)
    outs = []
    for k in range(ticks):
        uh = np.array([0.0, -1.0]) if scn.human is not None else None
        outs.append(ctl.tick(k, k / 50, p, extra, uh, None))
    return outs


@pytest.mark.parametrize("method", METHODS)
def test_solvers_reach_no_scenario_and_no_other_solver(method):
    scn = load_scenario(K5)
    ctl = _team(method, scn, iterations=3)
    _run(ctl, scn, 3)
    for i, s in enumerate(ctl.solvers):
        objs = _reachable(s)
        for o in objs.values():
            assert not isinstance(o, Scenario), f"robot {i + 1}'s solver reaches the whole scenario"
            assert not isinstance(o, RowBuilder), (
                f"robot {i + 1}'s solver holds a team-wide row builder"
            )
            assert not isinstance(o, DistributedController), (
                f"robot {i + 1}'s solver reaches the team"
            )
            if o is not s and type(o) is type(s):
                pytest.fail(f"robot {i + 1}'s solver reaches another robot's solver")


def test_a_view_holds_nothing_about_non_neighbours():
    scn = load_scenario(K5)  # star: robot 1's only neighbour is robot 2
    v = robot_view(scn, 0)
    assert v.neighbours == (1,) and set(v.shape) == {0, 1}
    # changing a non-neighbour's desired position or start does not change robot 1's view
    d = {
        "name": "x", "robots": {"start": scn.start.tolist()},
        "formation": {"shape": scn.shape.tolist(), "edges": (scn.edges + 1).tolist()},
        "safety": {"alpha": 1.0, "communication": {"radius": 3.0}, "collision": {"radius": 0.9}},
        "control": {"rate_hz": 50}, "sim": {"rate_hz": 200, "duration_s": 1},
    }  # fmt: skip
    d2 = {
        **d,
        "formation": {
            **d["formation"],
            "shape": [*d["formation"]["shape"][:3], [7.0, 7.0], [2, -2]],
        },
    }
    a, b = robot_view(parse_scenario(d), 0), robot_view(parse_scenario(d2), 0)
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, dict):
            assert va.keys() == vb.keys() and all(np.array_equal(va[k], vb[k]) for k in va)
        elif f.name != "global_rows":
            assert va == vb or np.array_equal(va, vb), f.name


class RecordingBus(InMemoryBus):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.log: list[list[list[Message]]] = []

    def deliver(self, outgoing):
        inb = super().deliver(outgoing)
        self.log.append([list(x) for x in inb])
        return inb


@pytest.mark.parametrize("method", METHODS)
def test_a_solver_is_a_function_of_its_view_observation_and_inbox(method):
    """Replay robot i alone from what it received: it must produce exactly the same outputs."""
    scn = load_scenario(K5)
    ctl = _team(method, scn, iterations=4, drop=0.1)
    rec = RecordingBus(scn.n, drop=0.1, seed=3)
    ctl.bus = rec
    p = np.array(scn.start, dtype=float)
    logs, outs = [], []
    for k in range(4):
        rec.log.clear()
        obs = ctl.observations(k, k / 50, p, None, np.array([0.0, -1.0]))
        out = ctl.tick(k, k / 50, p, None, np.array([0.0, -1.0]), None)
        logs.append((obs, [list(r) for r in rec.log]))
        outs.append(out)
        p = p + out.u / 50
    for i in (0, 1, 4):
        solo = registry.spec(method).solver_class("lockstep")(robot_view(scn, i))
        for k, (obs, rounds) in enumerate(logs):
            solo.begin(obs[i])
            nc = int(getattr(solo, "closings", 1))
            for r in rounds[: -1 - nc]:
                solo.round(r[i])
            for r in rounds[-1 - nc : -1]:
                solo.closing(r[i])
            res = solo.finish(rounds[-1][i])
            np.testing.assert_array_equal(res.u, outs[k].u[i])


# ----------------------------------------------------------------- budgets


vec = st.tuples(st.floats(-5, 5), st.floats(-5, 5)).map(np.array)


@given(
    b=st.floats(-20, 20),
    gi=vec,
    gj=vec,
    wi=vec,
    wj=vec,
    vmax=st.one_of(st.none(), st.floats(0.1, 3)),
    clamp=st.booleans(),
)
@settings(max_examples=300)
def test_budget_split_adds_up_and_a_missing_budget_is_never_larger(b, gi, gj, wi, wj, vmax, clamp):
    ci, cj = budgets.split(b, gi, gj, wi, wj, vmax, clamp=clamp)
    assert ci + cj == pytest.approx(b, abs=1e-9)
    if clamp and b >= 0:  # standing still meets both budgets
        assert ci >= 0 and cj >= -1e-9
    if vmax is not None:
        assert ci <= budgets.contribution_bound(gi, vmax) + 1e-9
        miss = budgets.missing_budget(b, gi, vmax)
        assert miss <= cj + 1e-9, "the fallback must be at most any budget the owner can leave"
    else:
        assert budgets.missing_budget(b, gi, vmax) is None
    # a proposal that satisfies the row also satisfies both local halves (the split does not bind)
    if gi @ wi + gj @ wj + b >= 0 and vmax is None and not clamp:
        assert gi @ wi + ci >= -1e-9 and gj @ wj + cj >= -1e-9


unit = st.floats(0.0, 2 * np.pi).map(lambda a: (float(np.cos(a)), float(np.sin(a))))


@given(d=unit, scale=st.floats(0.1, 10), active=st.lists(unit, max_size=4))
@settings(max_examples=300)
def test_stiffness_is_the_shortest_move_that_raises_the_row(d, scale, active):
    """Oracle: the exact 2-D QP min |du|^2 s.t. d.du >= 1, a.du >= 0 (edge.exact_2d)."""
    from cbfmix.core.distributed.edge import exact_2d

    dd = (scale * d[0], scale * d[1])
    got = budgets.stiffness(dd, active)
    G = np.array([dd] + active, dtype=float)
    b = np.array([-1.0] + [0.0] * len(active))
    x = exact_2d(np.zeros(2), G, b, None)
    if x is None:  # no move raises the row: pinned
        assert got == float("inf")
    else:
        assert got == pytest.approx(float(np.hypot(*x)), rel=1e-6, abs=1e-9)
    if not active:
        assert got == pytest.approx(1.0 / scale)


@given(
    b=st.floats(-5, 5),
    g=vec.filter(lambda g: np.hypot(*g) > 0.1),
    wi=vec,
    wj=vec,
    si=st.floats(0.01, 1e3),
    sj=st.floats(0.01, 1e3),
)
@settings(max_examples=300)
def test_the_stiffness_weighted_repair_moves_the_stiffer_endpoint_less(b, g, wi, wj, si, sj):
    rows = [(b, g, -g)]  # a CM/OA-like row: the endpoints' gradients are opposite
    ri, rj = budgets.repair(rows, wi, wj, ([si], [sj]))
    assert g @ ri - g @ rj + b == pytest.approx(0.0, abs=1e-7) or g @ wi - g @ wj + b >= 0
    if g @ wi - g @ wj + b < -1e-6:  # (smaller deficits are lost in the rounding of w)
        # shares of the deficit go as 1 / stiffness^2
        di, dj = g @ (ri - wi), -g @ (rj - wj)
        assert di / (di + dj) == pytest.approx(sj**2 / (si**2 + sj**2), abs=1e-6)
    elif g @ wi - g @ wj + b >= 0:
        np.testing.assert_array_equal(ri, wi)


def test_half_split_has_no_messages_and_holds_every_row_on_random_teams():
    for seed in range(20):
        scn, p, u_ref, extra = random_team(seed, 3, 12)
        ctl = DistributedController(scn, "half")
        out = ctl.tick(0, 0.0, p, extra, np.zeros(2), u_ref)
        assert out.extras["messages"] == 0
        rows = RowBuilder(scn).build(p, extra)
        if (out.status == 0).all():
            assert (rows.lhs(out.u) >= -1e-6).all()
