"""Benchmark of the centralized safety filter: step time (build + solve) p50/p99 per case.

    python benchmarks/bench_filter.py                      # both tables (formations, crowded)
    python benchmarks/bench_filter.py --family formations  # the formation table only
    python benchmarks/bench_filter.py --family crowded     # the crowded table only
    python benchmarks/bench_filter.py --quick              # smoke run (few states, one repeat)

Cases (every state set is seeded, so runs are comparable):

- ``k5``: config/scenarios/k5_huil.yaml, states sampled along a closed-loop run of it;
- ``tree21``: the 21-robot tree (K21 formation, E21 edges, as s13b_k21_tree.yaml) with
  CM 2, OA 1.1, arena +-15, max_speed 2, a human on robot 21 driving a rectangle; states
  along a closed-loop run from a shrunken, jittered formation;
- ``grid100`` / ``grid1000`` / ``grid10000``: a 4-neighbour grid (degree <= 4), CM + OA on the
  edges, arena, max_speed; jittered formations with u_ref = nominal + a random push;
- ``allpairs50`` / ``allpairs100`` / ``allpairs1000``: OA between all pairs, robots on a
  jittered grid, references pointing at the centre at full speed, max_speed set.

Crowded family (``--family crowded``; ``crowded5`` ... ``crowded1000``), the case a safety
filter exists for: N = 5, 21, 50, 100, 200, 1000 robots thrown like darts (every pair at least
1.02 r apart) into a box of side 1.5 r sqrt(N), r = 0.5 m, a collision row for every pair,
alpha = 1, max_speed 0.5 m/s, references uniform in +-1.5 max_speed and clipped to the speed
box (a third of the coordinates lie exactly on a face). Every state is independent (no warm
start from the previous tick). Each state is solved by the filter and by an exact dense
active-set QP on every row (``daqp``, all rows, no pruning, primal tolerance 1e-12), timed
in turns in the same run (build plus solve for both), so the ratio is immune to the machine's
load drifting between cases. Reported: p50/p90 of both, the ratio of the p50s, max
abs(u - u_exact), the worst row violation, and a least-squares fit of log(p50) against log(N).
At N = 1000 the dense QP needs 8 GB (499,500 rows x 2000 columns) and is not run; accuracy
there is measured against the filter's other back end (``sparse=True``: sparse PIQP on the
whole working set, then the KKT polish). At every N the first three states also get a
solver-independent KKT bound on max abs(u - u*) (NNLS multipliers on the active rows and faces
of each component; see ``kkt_bound``; loose at rounding level, ~1e-8 to 1e-7).

Why the filter has two solvers (see ``cbfmix/core/centralized.py``): daqp (dense, exact active
set, no interior-point overhead) for small teams and small components, PIQP (sparse) for big
components such as the degree-4 grid's; PIQP answers are polished on their active set.

For k5 and tree21 the same QP (all rows, box bounds) is also solved the way the thesis code
does it: ``scipy.optimize.minimize`` with a callable objective, no gradient and a
``LinearConstraint`` (SLSQP with finite differences), timed the same way (build + solve).
The step time never includes building the reference; it is what ``CentralizedFilter.step``
costs. Timings are wall-clock (``time.perf_counter``) on whatever else the machine is doing,
so compare medians over several runs.
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy loads (unless the caller chose): the filter is single-
# threaded, and OpenBLAS's threads on a busy 2-core machine made SLSQP up to 10x slower.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import cbfmix.scenario as scenario_mod  # noqa: E402
from cbfmix.core.mixer import Mixer  # noqa: E402
from cbfmix.core.rows import RowBuilder  # noqa: E402
from cbfmix.scenario import Scenario, load_scenario, parse_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
K5_FILE = ROOT / "config" / "scenarios" / "k5_huil.yaml"

# --------------------------------------------------------------------------- scenarios


def k21_shape() -> np.ndarray:
    """K21 (config/scenarios/s13b_k21_tree.yaml): x = 0 for y = 10..-10, then two diagonal arms."""
    path = [(0.0, float(y)) for y in range(10, -11, -2)]  # robots 1-11
    up = [(float(v), float(v)) for v in (10, 8, 6, 4, 2)]  # robots 12-16
    down = [(float(v), -float(v)) for v in (2, 4, 6, 8, 10)]  # robots 17-21
    return np.array(path + up + down)


def e21_edges() -> list[list[int]]:
    """E21: path 1-...-11; arm 12-13-14-15-16-6; arm 6-17-18-19-20-21 (1-based, 20 edges)."""
    e = [[k, k + 1] for k in range(1, 11)]
    e += [[12, 13], [13, 14], [14, 15], [15, 16], [16, 6]]
    e += [[6, 17], [17, 18], [18, 19], [19, 20], [20, 21]]
    return e


def tree21_scenario(seed: int = 0) -> Scenario:
    shape = k21_shape()
    rng = np.random.default_rng(seed)
    # Start inside the CM radius (the formation's arm edges, 2.83 m, exceed CM 2 m on purpose:
    # the filter keeps holding them, as in the thesis's scaling test).
    start = 0.7 * shape + rng.normal(0.0, 0.05, shape.shape)
    rect = [
        {"t": 5, "v": [0, 1]}, {"t": 10, "v": [-1, 0]}, {"t": 15, "v": [0, -1]},
        {"t": 20, "v": [1, 0]}, {"t": 25, "v": [0, 0]},
    ]  # fmt: skip
    return parse_scenario(
        {
            "name": "bench_tree21",
            "robots": {"start": start.tolist()},
            "formation": {"shape": shape.tolist(), "edges": e21_edges(), "gain": 1.0},
            "safety": {
                "alpha": 1.0,
                "communication": {"radius": 2.0},
                "collision": {"radius": 1.1, "pairs": "edges"},
                "arena": {"x": [-15.0, 15.0], "y": [-15.0, 15.0]},
                "max_speed": 2.0,
            },
            "human": {"robot": 21, "input": {"script": rect}},
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 50, "duration_s": 30},
        },
        source="bench:tree21",
    )


def grid_points(n: int, spacing: float) -> tuple[np.ndarray, int, int]:
    """n points on a near-square grid (row-major), its columns and rows."""
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    k = np.arange(n)
    pts = np.stack([k % cols, k // cols], axis=1).astype(float) * spacing
    return pts, cols, rows


def grid_edges(n: int, cols: int) -> list[list[int]]:
    """4-neighbour grid edges (degree <= 4), 1-based."""
    e = []
    for k in range(n):
        if (k + 1) % cols and k + 1 < n:
            e.append([k + 1, k + 2])
        if k + cols < n:
            e.append([k + 1, k + cols + 1])
    return e


GRID_SPACING = 1.0  # [m]
GRID_CM, GRID_OA, GRID_VMAX = 1.5, 0.5, 1.0  # [m], [m], [m/s]
ALLPAIRS_SPACING, ALLPAIRS_OA, ALLPAIRS_VMAX = 1.0, 0.5, 0.5  # [m], [m], [m/s]


def grid_scenario(n: int) -> Scenario:
    pts, cols, rows = grid_points(n, GRID_SPACING)
    lo = -1.0
    if n > scenario_mod.MAX_ROBOTS:
        # The loader caps hand-written files at MAX_ROBOTS; the filter itself has no such limit
        # and the N = 10 000 grid is a scaling case: raise the cap for this build only.
        cap, scenario_mod.MAX_ROBOTS = scenario_mod.MAX_ROBOTS, n
        try:
            return grid_scenario(n)
        finally:
            scenario_mod.MAX_ROBOTS = cap
    return parse_scenario(
        {
            "name": f"bench_grid{n}",
            "robots": {"start": pts.tolist()},
            "formation": {"shape": pts.tolist(), "edges": grid_edges(n, cols)},
            "safety": {
                "alpha": 1.0,
                "communication": {"radius": GRID_CM},
                "collision": {"radius": GRID_OA},
                "arena": {
                    "x": [lo, (cols - 1) * GRID_SPACING + 1.0],
                    "y": [lo, (rows - 1) * GRID_SPACING + 1.0],
                },
                "max_speed": GRID_VMAX,
            },
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 50, "duration_s": 1},
        },
        source=f"bench:grid{n}",
    )


def allpairs_scenario(n: int) -> Scenario:
    pts, cols, rows = grid_points(n, ALLPAIRS_SPACING)
    return parse_scenario(
        {
            "name": f"bench_allpairs{n}",
            "robots": {"start": pts.tolist()},
            "formation": {"shape": pts.tolist(), "edges": grid_edges(n, cols)},
            "safety": {
                "alpha": 1.0,
                "collision": {"radius": ALLPAIRS_OA, "pairs": "all"},
                "arena": {
                    "x": [-1.0, (cols - 1) * ALLPAIRS_SPACING + 1.0],
                    "y": [-1.0, (rows - 1) * ALLPAIRS_SPACING + 1.0],
                },
                "max_speed": ALLPAIRS_VMAX,
            },
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 50, "duration_s": 1},
        },
        source=f"bench:allpairs{n}",
    )


CROWDED_R, CROWDED_VMAX, CROWDED_GAP = 0.5, 0.5, 1.02  # [m], [m/s], min pair distance / r
CROWDED_SIZES = (5, 21, 50, 100, 200, 1000)
EXACT_MAX_ROBOTS = 200  # the dense all-rows QP of N = 1000 would need 8 GB


def crowded_scenario(n: int) -> Scenario:
    """All-pairs collision avoidance only (no arena, no edges), alpha 1, the speed box."""
    pts = [[CROWDED_GAP * CROWDED_R * k, 0.0] for k in range(n)]  # placeholder start
    return parse_scenario(
        {
            "name": f"bench_crowded{n}",
            "robots": {"start": pts},
            "formation": {"shape": pts, "edges": []},
            "safety": {
                "alpha": 1.0,
                "collision": {"radius": CROWDED_R, "pairs": "all"},
                "max_speed": CROWDED_VMAX,
            },
            "control": {"rate_hz": 50},
            "sim": {"rate_hz": 50, "duration_s": 1},
        },
        source=f"bench:crowded{n}",
    )


def dart_positions(n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in a box of side 1.5 r sqrt(n), each at least 1.02 r from the others
    (a candidate too close to an accepted point is thrown again)."""
    side = 1.5 * CROWDED_R * np.sqrt(n)
    d2 = (CROWDED_GAP * CROWDED_R) ** 2
    p = np.empty((n, 2))
    k = 0
    while k < n:
        c = rng.uniform(0.0, side, 2)
        if k == 0 or ((p[:k] - c) ** 2).sum(axis=1).min() >= d2:
            p[k] = c
            k += 1
    return p


def crowded_states(n: int, count: int, seed: int) -> StateSet:
    """Independent crowded states; references uniform in +-1.5 vmax, clipped to the box."""
    rng = np.random.default_rng(seed)
    out = StateSet([], [], [])
    v = CROWDED_VMAX
    for _ in range(count):
        out.p.append(dart_positions(n, rng))
        out.extra_p.append(None)
        out.u_ref.append(rng.uniform(-1.5 * v, 1.5 * v, (n, 2)).clip(-v, v))
    return out


# --------------------------------------------------------------------------- states


@dataclass
class StateSet:
    """Inputs to ``CentralizedFilter.step``: positions, extra-agent positions, references."""

    p: list[np.ndarray]
    extra_p: list[np.ndarray | None]
    u_ref: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.p)


def closed_loop_states(scenario: Scenario, ticks: int, filter_cls) -> StateSet:
    """States along a closed-loop run (p' = u, command held for one control period)."""
    mixer = Mixer(scenario)
    filt = filter_cls(scenario)
    dt = 1.0 / scenario.control.rate_hz
    p = np.array(scenario.start, dtype=float)
    ep = np.array([e.start for e in scenario.extras], dtype=float).reshape(-1, 2)
    human = scenario.human
    out = StateSet([], [], [])
    for k in range(ticks):
        t = k * dt
        u_nom = mixer.nominal(p)
        u_ref = mixer.reference(u_nom, human.script.at(t) if human is not None else None)
        e = ep.copy() if len(ep) else None
        out.p.append(p.copy())
        out.extra_p.append(e)
        out.u_ref.append(u_ref)
        u = filt.step(p, e, u_ref).u
        p = p + dt * u
        if len(ep):
            ep = ep + dt * np.array([x.script.at(t) for x in scenario.extras]).reshape(-1, 2)
    return out


def jittered_states(
    scenario: Scenario, count: int, seed: int, jitter: float, push: float
) -> StateSet:
    """Formation plus N(0, jitter) on every coordinate; u_ref = nominal + N(0, push)."""
    rng = np.random.default_rng(seed)
    mixer = Mixer(scenario)
    shape = np.asarray(scenario.shape, dtype=float)
    out = StateSet([], [], [])
    for _ in range(count):
        p = shape + rng.normal(0.0, jitter, shape.shape)
        out.p.append(p)
        out.extra_p.append(None)
        out.u_ref.append(mixer.nominal(p) + rng.normal(0.0, push, shape.shape))
    return out


def converging_states(scenario: Scenario, count: int, seed: int, jitter: float) -> StateSet:
    """Jittered grid; every reference points at the team's centre at full speed."""
    rng = np.random.default_rng(seed)
    shape = np.asarray(scenario.shape, dtype=float)
    vmax = float(scenario.safety.max_speed)
    out = StateSet([], [], [])
    for _ in range(count):
        p = shape + rng.normal(0.0, jitter, shape.shape)
        d = p.mean(axis=0) - p
        nrm = np.linalg.norm(d, axis=1, keepdims=True)
        out.p.append(p)
        out.extra_p.append(None)
        out.u_ref.append(vmax * d / np.maximum(nrm, 1e-9))
    return out


# --------------------------------------------------------------------------- reference solvers


def slsqp_step(builder: RowBuilder, weights: np.ndarray, vmax: float | None, p, extra_p, u_ref):
    """The thesis's way: scipy ``minimize`` with a callable objective, no gradient, all rows."""
    from scipy.optimize import LinearConstraint, minimize

    rows = builder.build(p, extra_p)
    n = builder.n
    A = rows.dense_A(n)
    ur = np.asarray(u_ref, dtype=float).ravel()
    w = np.repeat(weights, 2)

    def cost(u):
        d = u - ur
        return float(np.sum(w * d * d))

    bounds = None if vmax is None else [(-vmax, vmax)] * (2 * n)
    x0 = ur  # the reference, as the thesis code starts from u_nom (SLSQP clips it into the bounds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = minimize(cost, x0, constraints=[LinearConstraint(A, -rows.b, np.inf)], bounds=bounds)
    return res.x.reshape(n, 2)


def exact_step(
    builder: RowBuilder, weights: np.ndarray, vmax: float | None, p, extra_p, u_ref, **settings
):
    """The exact QP solution (daqp, an active-set solver) over all rows; None if unavailable.

    ``settings`` go to ``daqp.solve`` (the crowded family uses ``primal_tol=1e-12``)."""
    try:
        import daqp
    except ImportError:  # pragma: no cover - daqp is a dev dependency
        return None
    rows = builder.build(p, extra_p)
    n = builder.n
    A = np.ascontiguousarray(rows.dense_A(n))
    w = np.repeat(weights, 2)
    H = np.diag(2.0 * w)
    f = -2.0 * w * np.asarray(u_ref, dtype=float).ravel()
    big = np.full(len(rows), 1e30)
    if vmax is not None:  # daqp: the first len(bupper) - len(A) entries are simple bounds
        bu = np.concatenate([np.full(2 * n, vmax), big])
        bl = np.concatenate([np.full(2 * n, -vmax), -rows.b])
    else:
        bu, bl = big, -rows.b
    x, _, flag, _ = daqp.solve(H, f, A, bu, bl, **settings)
    if flag < 1:
        return None
    return np.asarray(x).reshape(n, 2)


def kkt_bound(builder: RowBuilder, weights: np.ndarray, vmax: float, p, u, u_ref, tol=1e-9):
    """A bound on max abs(u - u*) from u alone, independent of any QP solver.

    For a feasible u, nonnegative multipliers lam of the rows and box faces within ``tol`` of
    active (slacks eps), fitted to the cost gradient by NNLS, leave a residual g, and
    |u - u*| <= (|g| + sqrt(|g|^2 + 4 mu lam.eps)) / (2 mu) with mu = 2 min w (the cost's
    strong convexity). The fit separates into the components of the active rows' robot graph
    (the cost is separable), which keeps it small at N = 1000. The bound is loose at rounding
    level: slacks of 1e-16 alone allow ~1e-8.
    """
    import scipy.sparse as sp
    from scipy.optimize import nnls
    from scipy.sparse.csgraph import connected_components

    rows = builder.build_active(p, None)
    n = builder.n
    lhs = rows.lhs(u)
    act = lhs <= tol
    two = act & (rows.j >= 0)
    g = sp.coo_matrix((np.ones(int(two.sum())), (rows.i[two], rows.j[two])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    x = u.reshape(-1)
    w2 = np.repeat(weights, 2)
    grad = 2.0 * w2 * (x - np.asarray(u_ref, dtype=float).reshape(-1))
    res2 = lam_eps = 0.0
    A_act = rows.take(act.nonzero()[0])
    rlab = lab[A_act.i]
    for q in np.unique(lab):
        robots = (lab == q).nonzero()[0]
        cols = np.stack([2 * robots, 2 * robots + 1], axis=1).reshape(-1)
        sel = (rlab == q).nonzero()[0]
        sub = A_act.take(sel)
        M = sub.dense_A(n)[:, cols].T  # (vars, rows)
        xq = x[cols]
        up, lo = xq >= vmax - tol, xq <= -vmax + tol
        eye = np.eye(len(cols))
        M = np.hstack([M, -eye[:, up], eye[:, lo]])
        eps = np.concatenate([lhs[act][sel], vmax - xq[up], xq[lo] + vmax])
        if M.shape[1]:
            lam, r = nnls(M, grad[cols])
        else:
            lam, r = np.zeros(0), float(np.linalg.norm(grad[cols]))
        res2 += r * r
        lam_eps += float(lam @ np.maximum(eps, 0.0))
    mu = 2.0 * float(np.min(weights))
    res = np.sqrt(res2)
    return (res + np.sqrt(res * res + 4.0 * mu * lam_eps)) / (2.0 * mu)


# --------------------------------------------------------------------------- runner


@dataclass
class CaseSpec:
    name: str
    n: int
    make: object  # () -> (Scenario, StateSet)
    backends: tuple[str, ...]
    slsqp: bool = False
    exact_check: bool = True


@dataclass
class Result:
    case: str
    n: int
    backend: str
    rows_total: int
    rows_sent_mean: float
    rows_sent_max: int
    qp_rows_mean: float | None
    p50_us: float
    p99_us: float
    mean_us: float
    iters_mean: float
    nonzero_status: int
    states: int
    slsqp_p50_us: float | None = None
    slsqp_ratio: float | None = None
    slsqp_mean_ratio: float | None = None
    slsqp_max_du: float | None = None
    exact_max_du: float | None = None
    extra: dict = field(default_factory=dict)


def load_filter_cls(module: str):
    return importlib.import_module(module).CentralizedFilter


def cases(quick: bool, filter_cls) -> list[CaseSpec]:
    ticks = 150 if quick else 1500
    jit = 40 if quick else 200

    def k5():
        sc = load_scenario(K5_FILE)
        return sc, closed_loop_states(sc, ticks, filter_cls)

    def tree21():
        sc = tree21_scenario()
        return sc, closed_loop_states(sc, ticks, filter_cls)

    def grid(n, count):
        def make():
            sc = grid_scenario(n)
            return sc, jittered_states(sc, count, seed=n, jitter=0.1, push=0.3)

        return make

    def allpairs(n, count):
        def make():
            sc = allpairs_scenario(n)
            return sc, converging_states(sc, count, seed=n, jitter=0.1)

        return make

    big = 10 if quick else 50
    # "auto" is the default (sparse=None): dense when at most DENSE_MAX_ROBOTS robots are in
    # the QP, so for N <= 40 it is the dense back end.
    return [
        CaseSpec("k5", 5, k5, ("auto", "sparse"), slsqp=True),
        CaseSpec("tree21", 21, tree21, ("auto", "sparse"), slsqp=True),
        CaseSpec("grid100", 100, grid(100, jit), ("auto", "dense", "sparse")),
        CaseSpec("grid1000", 1000, grid(1000, big), ("auto", "sparse"), exact_check=False),
        CaseSpec("grid10000", 10000, grid(10000, 4 if quick else 12), ("auto",), exact_check=False),
        CaseSpec("allpairs50", 50, allpairs(50, jit), ("auto", "dense", "sparse")),
        CaseSpec("allpairs100", 100, allpairs(100, jit), ("auto", "dense", "sparse")),
        CaseSpec("allpairs1000", 1000, allpairs(1000, big), ("auto", "sparse"), exact_check=False),
    ]


def time_filter(filt, states: StateSet, repeats: int):
    """Per-call wall time of ``filt.step`` over the states, ``repeats`` passes, after a warm-up."""
    for k in range(min(5, len(states))):
        filt.step(states.p[k], states.extra_p[k], states.u_ref[k])
    times, sent, qp, iters, nonzero, us = [], [], [], [], 0, []
    for r in range(repeats):
        for k in range(len(states)):
            p, e, ur = states.p[k], states.extra_p[k], states.u_ref[k]
            t0 = time.perf_counter()
            res = filt.step(p, e, ur)
            times.append(time.perf_counter() - t0)
            if r == 0:
                sent.append(len(res.rows))
                qp.append(res.info.get("qp_rows", len(res.rows)))
                iters.append(res.iterations)
                nonzero += int(np.count_nonzero(res.status))
                us.append(res.u.copy())
    return np.array(times) * 1e6, np.array(sent), np.array(qp), np.array(iters), nonzero, us


def run_case(
    spec: CaseSpec,
    *,
    repeats: int = 3,
    filter_cls=None,
    slsqp_states: int = 300,
    exact_states: int = 100,
    max_states: int | None = None,
    built: tuple | None = None,
) -> list[Result]:
    """Time every back end of one case; returns one Result per back end."""
    filter_cls = filter_cls or load_filter_cls("cbfmix.core.centralized")
    sc, states = built if built is not None else spec.make()
    if max_states is not None:
        k = max_states
        states = StateSet(states.p[:k], states.extra_p[:k], states.u_ref[:k])
    builder = RowBuilder(sc)
    weights = sc.weights()
    vmax = sc.safety.max_speed
    out: list[Result] = []
    for backend in spec.backends:
        filt = filter_cls(sc, sparse={"auto": None, "dense": False, "sparse": True}[backend])
        t, sent, qp, iters, nonzero, us = time_filter(filt, states, repeats)
        res = Result(
            case=spec.name, n=sc.n, backend=backend, rows_total=builder.m,
            rows_sent_mean=float(sent.mean()), rows_sent_max=int(sent.max()),
            qp_rows_mean=float(qp.mean()),
            p50_us=float(np.percentile(t, 50)), p99_us=float(np.percentile(t, 99)),
            mean_us=float(t.mean()),
            iters_mean=float(iters.mean()), nonzero_status=nonzero, states=len(states),
        )  # fmt: skip
        if spec.exact_check:
            idx = _spread(len(states), exact_states)
            du = []
            for k in idx:
                x = exact_step(
                    builder, weights, vmax, states.p[k], states.extra_p[k], states.u_ref[k]
                )
                if x is not None:
                    du.append(float(np.abs(x - us[k]).max()))
            res.exact_max_du = max(du) if du else None
        out.append(res)
    if spec.slsqp:
        idx = _spread(len(states), slsqp_states)
        ts, xs = [], []
        for k in idx:
            t0 = time.perf_counter()
            x = slsqp_step(builder, weights, vmax, states.p[k], states.extra_p[k], states.u_ref[k])
            ts.append(time.perf_counter() - t0)
            xs.append(x)
        ts = np.array(ts) * 1e6
        filt = filter_cls(sc)  # agreement with the default back end on the same states
        gap = max(
            float(np.abs(filt.step(states.p[k], states.extra_p[k], states.u_ref[k]).u - x).max())
            for k, x in zip(idx, xs, strict=True)
        )
        for r in out:
            r.slsqp_p50_us = float(np.percentile(ts, 50))
            r.slsqp_ratio = r.slsqp_p50_us / r.p50_us
            r.slsqp_mean_ratio = float(ts.mean()) / r.mean_us
            r.slsqp_max_du = gap
    return out


@dataclass
class CrowdedResult:
    n: int
    states: int
    rows_total: int
    rows_pruned_mean: float
    qp_rows_mean: float
    rounds_mean: float
    p50_us: float
    p90_us: float
    exact_p50_us: float | None
    exact_p90_us: float | None
    ratio: float | None  # filter p50 / exact p50, over the same passes
    max_du: float  # max abs(u - u_exact) (N <= EXACT_MAX_ROBOTS), else vs sparse PIQP + polish
    du_kind: str  # "exact" or "PIQP+polish"
    kkt_bound: float  # max over the first kkt_states states of the solver-independent bound
    worst_violation: float  # max over states of -min(A u + b), 0 when every row holds
    nonzero_status: int


def crowded_counts(quick: bool) -> dict[int, int]:
    """States per N (the exact dense QP takes ~2 s a state at N = 200)."""
    if quick:
        return {5: 20, 21: 10, 50: 6, 100: 4, 200: 2, 1000: 2}
    return {5: 300, 21: 200, 50: 100, 100: 50, 200: 12, 1000: 12}


def run_crowded(
    n: int, count: int, *, repeats: int = 3, filter_cls=None, kkt_states: int = 3
) -> CrowdedResult:
    """The filter and the exact dense QP on the same states, timed in turns (filter first on
    even states, the exact QP first on odd ones), ``repeats`` passes over the states (the
    exact QP in the first pass only above N = 100, where it takes seconds). The ratio divides
    the p50 of the filter's calls made in the passes where the exact QP was timed too by the
    exact QP's p50, so both come from the same stretch of machine load. Passes, not repeated
    calls: the filter seeds each working set with the rows binding at its previous call, which
    must be another state, as at a real tick."""
    filter_cls = filter_cls or load_filter_cls("cbfmix.core.centralized")
    sc = crowded_scenario(n)
    states = crowded_states(n, count, seed=1000 + n)
    builder = RowBuilder(sc)
    weights = sc.weights()
    vmax = float(sc.safety.max_speed)
    filt = filter_cls(sc)
    exact = n <= EXACT_MAX_ROBOTS
    for k in range(min(3, len(states))):  # warm-up (imports, first solver set-up)
        filt.step(states.p[k], None, states.u_ref[k])
        if exact and n < 100:
            exact_step(builder, weights, vmax, states.p[k], None, states.u_ref[k], **EXACT_TOL)
    tf, te, du, viol, pruned, qp, rounds, nonzero, kkt = [], [], [], [], [], [], [], 0, []
    other = None if exact else filter_cls(sc, sparse=True)
    paired = []  # the filter's times in the passes where the exact QP was timed too

    def timed(fn, out):
        t0 = time.perf_counter()
        r = fn()
        out.append(time.perf_counter() - t0)
        return r

    for rep in range(repeats):  # whole passes: consecutive calls never see the same state
        for k in range(len(states)):
            p, ur = states.p[k], states.u_ref[k]

            def run_filter(p=p, ur=ur):
                return timed(lambda: filt.step(p, None, ur), tf)

            def run_exact(p=p, ur=ur):
                return timed(
                    lambda: exact_step(builder, weights, vmax, p, None, ur, **EXACT_TOL), te
                )

            with_exact = exact and (rep == 0 or n <= 100)
            if k % 2 == 0 or not with_exact:
                res = run_filter()
                x = run_exact() if with_exact else None
            else:
                x = run_exact()
                res = run_filter()
            if with_exact:
                paired.append(tf[-1])
            if rep:
                continue
            nonzero += int(np.count_nonzero(res.status))
            pruned.append(len(res.rows))
            qp.append(res.info.get("qp_rows", 0))
            rounds.append(res.info.get("rounds", 0))
            lhs = builder.build_active(p, None).lhs(res.u)  # pruned rows hold in the whole box
            viol.append(max(0.0, -float(lhs.min(initial=0.0))))
            viol.append(max(0.0, float(np.abs(res.u).max()) - vmax))
            if exact:
                if x is None:
                    raise RuntimeError(f"crowded{n}: the exact QP failed on state {k}")
                du.append(float(np.abs(res.u - x).max()))
            elif k < kkt_states:  # N = 1000: against the other back end (sparse PIQP, polished)
                du.append(float(np.abs(res.u - other.step(p, None, ur).u).max()))
            if k < kkt_states:
                kkt.append(kkt_bound(builder, weights, vmax, p, res.u, ur))
    tf = np.array(tf) * 1e6
    te = np.array(te) * 1e6 if te else None
    p50 = float(np.percentile(tf, 50))
    e50 = None if te is None else float(np.percentile(te, 50))
    return CrowdedResult(
        n=n, states=len(states), rows_total=builder.m, rows_pruned_mean=float(np.mean(pruned)),
        qp_rows_mean=float(np.mean(qp)), rounds_mean=float(np.mean(rounds)),
        p50_us=p50, p90_us=float(np.percentile(tf, 90)),
        exact_p50_us=e50, exact_p90_us=None if te is None else float(np.percentile(te, 90)),
        ratio=None if e50 is None else float(np.percentile(paired, 50)) * 1e6 / e50,
        max_du=max(du),
        du_kind="exact" if exact else "PIQP+polish", kkt_bound=max(kkt), worst_violation=max(viol),
        nonzero_status=nonzero,
    )  # fmt: skip


EXACT_TOL = {"primal_tol": 1e-12}


def loglog_fit(ns, ts) -> float:
    """Slope k of the least-squares fit log t = a + k log N."""
    return float(np.polyfit(np.log(np.asarray(ns, float)), np.log(np.asarray(ts, float)), 1)[0])


def crowded_table(results: list[CrowdedResult]) -> list[str]:
    head = (
        "| N | rows (all pairs) | after pruning (mean) | in the last QP (mean) | rounds (mean) "
        "| cbfmix p50 [us] | cbfmix p90 [us] | exact dense p50 [us] | exact dense p90 [us] "
        "| cbfmix / exact (p50) | max abs(u - u_exact) | KKT bound | worst row violation "
        "| status != 0 |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        du = f"{r.max_du:.1e}" + (f" (vs {r.du_kind})" if r.du_kind != "exact" else "")
        lines.append(
            f"| {r.n} | {r.rows_total} | {r.rows_pruned_mean:.0f} | {r.qp_rows_mean:.0f} "
            f"| {r.rounds_mean:.2f} | {r.p50_us:.0f} | {r.p90_us:.0f} | {fmt(r.exact_p50_us)} "
            f"| {fmt(r.exact_p90_us)} | {fmt(r.ratio, '.3f')} | {du} | {r.kkt_bound:.0e} "
            f"| {r.worst_violation:.1e} | {r.nonzero_status} |"
        )
    ours = [(r.n, r.p50_us) for r in results]
    theirs = [(r.n, r.exact_p50_us) for r in results if r.exact_p50_us is not None]
    lines.append("")
    fit = []
    if len(ours) >= 2:
        fit.append(
            f"cbfmix p50 ~ N^{loglog_fit(*zip(*ours, strict=True)):.2f} "
            f"(N = {ours[0][0]}..{ours[-1][0]})"
        )
    if len(theirs) >= 2:
        fit.append(
            f"exact dense p50 ~ N^{loglog_fit(*zip(*theirs, strict=True)):.2f} "
            f"(N = {theirs[0][0]}..{theirs[-1][0]})"
        )
    if fit:
        lines.append("Log-log fit of cost against N: " + "; ".join(fit) + ".")
    return lines


def _spread(total: int, count: int) -> np.ndarray:
    if total <= count:
        return np.arange(total)
    return np.unique(np.linspace(0, total - 1, count).round().astype(int))


# --------------------------------------------------------------------------- report


def machine_info() -> list[str]:
    import piqp
    import scipy

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from importlib.metadata import version

        import daqp  # noqa: F401

        daqp_v = version("daqp")
    except Exception:  # pragma: no cover
        daqp_v = "not installed"
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return [
        f"- CPU: {cpu}, {os.cpu_count()} logical cores; load average at start: {load}",
        f"- Python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"piqp {piqp.__version__}, daqp {daqp_v}",
        f"- BLAS threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}",
    ]


def fmt(x, spec: str = ".0f") -> str:
    return "-" if x is None else format(x, spec)


def table(results: list[Result]) -> list[str]:
    head = (
        "| case | N | back end | rows total | after pruning (mean / max) | in the QP (mean) "
        "| p50 [us] | p99 [us] | mean [us] | solver iters | status != 0 | max abs(u - u_exact) "
        "| SLSQP p50 [us] | SLSQP / cbfmix p50 (mean) | max abs(u_slsqp - u) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        ratio = "-" if r.slsqp_ratio is None else f"{r.slsqp_ratio:.0f} ({r.slsqp_mean_ratio:.0f})"
        lines.append(
            f"| {r.case} | {r.n} | {r.backend} | {r.rows_total} "
            f"| {r.rows_sent_mean:.1f} / {r.rows_sent_max} | {fmt(r.qp_rows_mean, '.1f')} "
            f"| {r.p50_us:.0f} | {r.p99_us:.0f} | {r.mean_us:.0f} | {r.iters_mean:.1f} "
            f"| {r.nonzero_status} | {fmt(r.exact_max_du, '.1e')} | {fmt(r.slsqp_p50_us)} "
            f"| {ratio} "
            f"| {fmt(r.slsqp_max_du, '.1e')} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few states and one repeat (a smoke run)")
    ap.add_argument(
        "--repeats", type=int, default=None,
        help="timed passes over the states (default 3; 1 with --quick)",
    )  # fmt: skip
    ap.add_argument(
        "--cases", nargs="*", default=None, help="only these cases (k5 tree21 grid100 ...)"
    )
    ap.add_argument(
        "--impl", default="cbfmix.core.centralized",
        help="module to import CentralizedFilter from (to compare against another copy)",
    )  # fmt: skip
    ap.add_argument(
        "--family", choices=("all", "formations", "crowded"), default="all",
        help="which table: the formation cases, the crowded all-pairs family, or both",
    )  # fmt: skip
    ap.add_argument(
        "--sizes", nargs="*", type=int, default=None,
        help=f"crowded family: only these N (of {' '.join(map(str, CROWDED_SIZES))})",
    )  # fmt: skip
    ap.add_argument("--json", metavar="FILE", help="also write the raw results to FILE (JSON)")
    args = ap.parse_args(argv)
    if args.sizes and set(args.sizes) - set(CROWDED_SIZES):
        ap.error(f"--sizes: N must be among {' '.join(map(str, CROWDED_SIZES))}")
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    filter_cls = load_filter_cls(args.impl)
    specs = cases(args.quick, filter_cls)
    if args.cases:
        unknown = set(args.cases) - {s.name for s in specs}
        if unknown:
            ap.error(f"unknown case(s): {', '.join(sorted(unknown))}")
        specs = [s for s in specs if s.name in args.cases]
    print("# cbfmix filter benchmark" + (" (--quick)" if args.quick else ""))
    print()
    for line in machine_info():
        print(line)
    print(f"- filter: {args.impl}.CentralizedFilter; repeats: {repeats}")
    print()
    results: list[Result] = []
    crowded: list[CrowdedResult] = []
    if args.family in ("all", "formations"):
        for spec in specs:
            print(f"running {spec.name} ...", file=sys.stderr, flush=True)
            results += run_case(
                spec, repeats=repeats, filter_cls=filter_cls,
                slsqp_states=60 if args.quick else 300, exact_states=20 if args.quick else 100,
            )  # fmt: skip
        print("## Formations")
        print()
        for line in table(results):
            print(line)
        print()
    if args.family in ("all", "crowded"):
        counts = crowded_counts(args.quick)
        for n in args.sizes or CROWDED_SIZES:
            print(f"running crowded{n} ...", file=sys.stderr, flush=True)
            crowded.append(run_crowded(n, counts[n], repeats=repeats, filter_cls=filter_cls))
        print("## Crowded all-pairs teams (filter and exact dense QP timed in turns)")
        print()
        print(f"- load average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
        print()
        for line in crowded_table(crowded):
            print(line)
    if args.json:
        import dataclasses
        import json

        raw = {
            "machine": machine_info(), "impl": args.impl, "quick": args.quick,
            "repeats": repeats, "results": [dataclasses.asdict(r) for r in results],
            "crowded": [dataclasses.asdict(r) for r in crowded],
        }  # fmt: skip
        with open(args.json, "w") as fh:
            json.dump(raw, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
