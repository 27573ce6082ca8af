"""Shared test helpers: seeded random teams as scenario dicts, and an exact QP oracle."""

from __future__ import annotations

import numpy as np

from cbfmix.scenario import Scenario, parse_scenario

BIG = 1e30


def base_dict(n: int = 2, **safety) -> dict:
    """A minimal valid scenario with n robots on a line and the given safety section."""
    start = [[2.0 * i, 0.0] for i in range(n)]
    return {
        "name": "t",
        "robots": {"start": start},
        "formation": {"shape": start, "edges": [[i + 1, i + 2] for i in range(n - 1)]},
        "safety": {"alpha": 1.0, **safety},
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 200, "duration_s": 1},
    }


def random_team(
    seed: int, n_min: int = 2, n_max: int = 8
) -> tuple[Scenario, np.ndarray, np.ndarray, np.ndarray | None]:
    """A random connected team with a random subset of families.

    Returns (scenario, p, u_ref, extra_p).

    Positions are drawn so the state is usually inside the safe set (the filter is also tested
    outside it, where infeasibility is possible).
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(n_min, n_max + 1))
    # random spanning tree plus a few extra edges
    edges = set()
    for k in range(1, n):
        edges.add((int(rng.integers(0, k)), k))
    for _ in range(int(rng.integers(0, n))):
        a, b = sorted(rng.choice(n, 2, replace=False).tolist())
        edges.add((a, b))
    edges = sorted(edges)
    spread = 1.0 + 0.4 * n
    p = rng.uniform(-spread, spread, size=(n, 2))
    safety: dict = {"alpha": float(rng.uniform(0.3, 3.0))}
    fam = rng.random(6) < 0.6
    if fam[0]:
        safety["communication"] = {"radius": float(rng.uniform(2.5, 4.0) * spread)}
    if fam[1]:
        safety["collision"] = {
            "radius": float(rng.uniform(0.1, 0.4)),
            "pairs": "all" if rng.random() < 0.5 else "edges",
        }
    if fam[2]:
        safety["arena"] = {"x": [-spread - 1, spread + 1], "y": [-spread - 1, spread + 1]}
    if fam[3]:
        safety["wedge"] = {"slope": float(rng.uniform(0.0, 0.3)), "offset": float(3 * spread)}
    if fam[4]:
        safety["obstacles"] = [{"center": rng.uniform(-spread, spread, 2).tolist(), "radius": 0.2}]
    if rng.random() < 0.5:
        safety["max_speed"] = float(rng.uniform(0.5, 3.0))
    d = {
        "name": f"rand{seed}",
        "robots": {"start": p.tolist()},
        "formation": {
            "shape": rng.uniform(-1, 1, size=(n, 2)).tolist(),
            "edges": [[a + 1, b + 1] for a, b in edges],
        },
        "safety": safety,
        "control": {"rate_hz": 50},
        "sim": {"rate_hz": 100, "duration_s": 1},
    }
    if rng.random() < 0.5:
        d["human"] = {
            "robot": int(rng.integers(1, n + 1)),
            "priority": float(rng.uniform(1.0, 10.0)),
        }
        if "communication" in safety and "max_speed" not in safety:
            safety["max_speed"] = 3.0  # required with a human (no draw: the stream stays)
    extra_p = None
    if fam[5]:
        ep = p.mean(axis=0) + rng.uniform(-spread, spread, 2) * 1.5
        d["extra_agents"] = [
            {"start": ep.tolist(), "radius": 0.3, "max_speed": rng.uniform(0, 1, 2).tolist()}
        ]
        extra_p = ep[None, :]
    scn = parse_scenario(d)
    u_ref = rng.normal(0, 2.0, size=(n, 2))
    return scn, p, u_ref, extra_p


def exact_qp(A: np.ndarray, b: np.ndarray, u_ref: np.ndarray, w: np.ndarray, vmax: float | None):
    """Exact solution of min sum w|u - u_ref|^2 s.t. A u + b >= 0, box, by DAQP (active set).

    Returns (u (N, 2), feasible: bool).
    """
    import daqp

    n2 = u_ref.size
    W = np.repeat(w, 2)
    H = np.diag(2.0 * W)
    f = -2.0 * W * u_ref.ravel()
    if vmax is not None:
        bu = np.concatenate([np.full(n2, vmax), np.full(len(b), BIG)])
        bl = np.concatenate([np.full(n2, -vmax), -b])
    else:
        bu = np.full(len(b), BIG)
        bl = -b
    x, _, flag, _ = daqp.solve(
        H, f, np.ascontiguousarray(A, dtype=float), bu.astype(float), bl.astype(float)
    )
    return np.asarray(x).reshape(-1, 2), flag >= 1
