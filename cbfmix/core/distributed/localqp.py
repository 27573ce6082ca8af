"""One robot's small QP on PIQP: min w |u - u_ref|^2 s.t. G u + b >= 0 and the speed box.

The per-robot solvers (half split, ADMM u-step, certification) all end in this 2-variable QP.
One dense PIQP solver is kept alive per robot with rows padded to a growing capacity, so ticks
``update`` instead of re-allocating. Infeasibility is handled as in the centralized filter: a
relaxed QP with L1-priced slacks (CM gives way first, collision and extra-agent rows last),
then a zero command.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp

from cbfmix.core.centralized import FEASIBILITY_TOL, SLACK_PRICE, configure
from cbfmix.core.distributed import planar
from cbfmix.core.status import Status


@dataclass
class LocalSolution:
    u: np.ndarray  # (2,)
    status: int  # Status.OK, RELAXED or STOPPED
    max_slack: float = 0.0
    # multipliers of the rows G u + b >= 0 (2 w (u - u_ref) = G^T duals on the rows, box
    # aside) when PIQP solved the QP itself; None for shortcuts and relaxed solutions
    duals: np.ndarray | None = None


class LocalQP:
    """A 2-variable CBF QP kept alive across ticks."""

    def __init__(self, max_speed: float | None):
        self.vmax = max_speed
        self._solver: piqp.DenseSolver | None = None
        self._cap = 0
        self._G = np.zeros((0, 2))
        self._h = np.zeros(0)

    def _box(self, nv: int = 2):
        if self.vmax is None:
            return None, None
        return np.full(nv, -self.vmax), np.full(nv, self.vmax)

    def solve(
        self,
        u_ref: np.ndarray,
        G: np.ndarray,
        b: np.ndarray,
        family: np.ndarray,
        weight: float = 1.0,
        *,
        duals: bool = False,
    ) -> LocalSolution:
        """Closest command to ``u_ref`` (weighted) satisfying ``G u + b >= 0`` and the box.

        With a speed box and no ``duals`` asked for, the exact polygon projection
        (:mod:`~cbfmix.core.distributed.planar`) answers whenever the set is not empty; PIQP
        solves otherwise (and always when the rows' multipliers are wanted)."""
        u_ref = np.asarray(u_ref, dtype=float)
        m = len(b)
        if not (np.isfinite(u_ref).all() and np.isfinite(G).all() and np.isfinite(b).all()):
            return LocalSolution(np.zeros(2), int(Status.STOPPED))
        if m == 0:
            u = u_ref.copy() if self.vmax is None else np.clip(u_ref, -self.vmax, self.vmax)
            return LocalSolution(u, int(Status.OK))
        if self.vmax is not None and not duals:
            rows = list(zip(G[:, 0].tolist(), G[:, 1].tolist(), np.asarray(b).tolist(),
                            strict=True))  # fmt: skip
            x = planar.project(float(u_ref[0]), float(u_ref[1]), rows, float(self.vmax))
            if x is not None:
                return LocalSolution(np.array(x), int(Status.OK))
        P = np.diag([2.0 * weight, 2.0 * weight])
        c = -2.0 * weight * u_ref
        if self._solver is None or m > self._cap:
            self._cap = max(m, 2 * self._cap, 8)
            self._G = np.zeros((self._cap, 2))
            self._h = np.ones(self._cap)
            self._G[:m] = -G
            self._h[:m] = b
            self._solver = piqp.DenseSolver()
            configure(self._solver.settings)
            xl, xu = self._box()
            self._solver.setup(P, c, G=self._G, h_u=self._h, x_l=xl, x_u=xu)
        else:
            self._G[:] = 0.0
            self._h[:] = 1.0
            self._G[:m] = -G
            self._h[:m] = b
            self._solver.update(P=P, c=c, G=self._G, h_u=self._h)
        st = self._solver.solve()
        x = self._solver.result.x.copy()
        if (
            st == piqp.PIQP_SOLVED
            and np.isfinite(x).all()
            and (G @ x + b >= -FEASIBILITY_TOL).all()
        ):
            return LocalSolution(x, int(Status.OK), duals=self._solver.result.z_u[:m].copy())
        return self._relaxed(u_ref, G, b, family, weight)

    def relaxed(
        self,
        u_ref: np.ndarray,
        G: np.ndarray,
        b: np.ndarray,
        price: np.ndarray,
        weight: float = 1.0,
    ) -> LocalSolution:
        """min w |u - u_ref|^2 + sum_r price_r s_r s.t. G u + b + s >= 0, s >= 0, the box."""
        return self._relaxed(u_ref, G, b, None, weight, price=np.asarray(price, dtype=float))

    def _relaxed(self, u_ref, G, b, family, weight, price=None) -> LocalSolution:
        m = len(b)
        if price is None:
            price = np.array([SLACK_PRICE[int(f)] for f in family])
        P = np.diag(np.concatenate([[2.0 * weight, 2.0 * weight], np.zeros(m)]))
        c = np.concatenate([-2.0 * weight * u_ref, price])
        GG = np.hstack([-G, -np.eye(m)])
        inf = np.inf
        v = inf if self.vmax is None else self.vmax
        xl = np.concatenate([[-v, -v], np.zeros(m)])
        xu = np.concatenate([[v, v], np.full(m, inf)])
        s = piqp.DenseSolver()
        configure(s.settings)
        s.settings.max_iter = 500
        s.setup(P, c, G=GG, h_u=b.copy(), x_l=xl, x_u=xu)
        st = s.solve()
        z = s.result.x.copy()
        if st != piqp.PIQP_SOLVED or not np.isfinite(z).all():
            return LocalSolution(np.zeros(2), int(Status.STOPPED))
        slack = np.maximum(z[2:], 0.0)
        status = Status.RELAXED if slack.max(initial=0.0) > FEASIBILITY_TOL else Status.OK
        return LocalSolution(z[:2], int(status), float(slack.max(initial=0.0)))
