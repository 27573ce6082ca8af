"""Nominal formation control and the human-in-the-loop blend (the reference the filter sees).

u_nom = -gain (L (x) I2)(p - p_d): a Laplacian consensus on relative positions, so any
translation of the desired shape p_d is an equilibrium. For the human-driven robot h,
u_ref_h = gain_H * u_human + gain_N * u_nom_h; every other robot's reference is its nominal.
The blend happens *before* the filter, so the human's command is filtered like any other.

The human command is sanitized first (:func:`sanitize_human`, the one entry point used by the
centralized mixer and by every per-robot solver's :func:`~cbfmix.core.distributed.view.reference`):
clipped to the speed box, and refused (treated as no input, and counted) when it is not two
finite numbers, so no solver ever sees a non-finite or out-of-box human command.
"""

from __future__ import annotations

import numpy as np

from cbfmix.scenario import Scenario


def laplacian(n: int, edges: np.ndarray) -> np.ndarray:
    """Graph Laplacian L = D - Adj of an undirected graph, edges 0-based (E, 2)."""
    L = np.zeros((n, n))
    for a, b in edges:
        L[a, b] -= 1.0
        L[b, a] -= 1.0
        L[a, a] += 1.0
        L[b, b] += 1.0
    return L


NO_BOX_LIMIT = 1e3  # [m/s] a human command is clipped to this without a speed box


def sanitize_human(u_human, max_speed: float | None) -> tuple[np.ndarray | None, bool]:
    """The human command the blend may use, and whether it was refused.

    ``None`` stays ``None`` (no input, not refused). Anything that is not two finite numbers is
    refused: ``(None, True)``, the blend then uses no human input. A finite command is clipped
    to the speed box ``|u_x|, |u_y| <= max_speed`` when the scenario has one, else to
    ``NO_BOX_LIMIT`` (no ground robot's speed, and far from where squares of the command
    overflow: at 1e308 the solvers' arithmetic did, and a linear arena row was crossed).
    """
    if u_human is None:
        return None, False
    try:
        u = np.array(u_human, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None, True
    if u.shape != (2,) or not np.isfinite(u).all():
        return None, True
    lim = NO_BOX_LIMIT if max_speed is None else max_speed
    np.clip(u, -lim, lim, out=u)
    return u, False


class Mixer:
    """Computes u_nom and u_ref for the whole team (fresh arrays, never aliased)."""

    def __init__(self, scenario: Scenario):
        self.gain = float(scenario.formation_gain)
        self.shape = np.asarray(scenario.shape, dtype=float)
        self.L = laplacian(scenario.n, scenario.edges)
        self.human = scenario.human
        self.max_speed = scenario.safety.max_speed
        self.human_refused = 0  # human commands refused (not finite or malformed): no input

    def nominal(self, p: np.ndarray) -> np.ndarray:
        """u_nom (N, 2) [m/s] at positions p (N, 2)."""
        return -self.gain * (self.L @ (p - self.shape))

    def reference(self, u_nom: np.ndarray, u_human: np.ndarray | None) -> np.ndarray:
        """u_ref (N, 2): the nominal with the human blend on the human robot."""
        u_ref = np.array(u_nom, dtype=float, copy=True)
        if self.human is not None:
            h = self.human.robot
            uh, refused = sanitize_human(u_human, self.max_speed)
            self.human_refused += refused
            uh = np.zeros(2) if uh is None else uh
            u_ref[h] = self.human.gain * uh + self.human.nominal_gain * u_nom[h]
        return u_ref


def nominal_for_robot(
    i: int, p_i: np.ndarray, neighbours: dict[int, np.ndarray], shape: np.ndarray, gain: float
) -> np.ndarray:
    """One robot's nominal from its own and its neighbours' positions (for per-robot solvers)."""
    u = np.zeros(2)
    for j, p_j in neighbours.items():
        u += (p_j - p_i) - (shape[j] - shape[i])
    return gain * u
