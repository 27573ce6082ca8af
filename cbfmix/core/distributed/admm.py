"""Edge-consensus ADMM (docs/distributed.md, `admm`), warm-started across ticks, with certification.

Robot i owns u_i; every active edge e = (i, j), i < j, has copies w_e = (w_e^i, w_e^j) and scaled
duals s_e^i, s_e^j. Each endpoint keeps *its own* half (w_e^self, s_e^self); nothing is
duplicated, so a lost message only perturbs the ADMM state and never corrupts a shared copy.
One iteration, with over-relaxation ``u_hat = a u + (1 - a) w_e`` (Boyd et al. 3.4.3,
``relax`` a = 1.8; 1.0 is plain ADMM):

1. u-step (every robot): the local QP over its individual rows and the speed box
   ``min w_i |u - u_ref|^2 + (rho/2) sum_e |u - w_e^i + s_e^i|^2``, i.e. the projection of
   ``m = (w_i u_ref + (rho/2) sum_e (w_e^i - s_e^i)) / (w_i + rho deg_i / 2)`` onto U_i (exact
   clip when U_i is a box, else the robot's LocalQP on PIQP with weight w_i + rho deg_i / 2).
   ``lazy``: an edge whose last w-projection did not bind has s_e = 0 exactly and w_e = u_hat;
   it is left out of this sum (it would only damp the u-step with weight rho/2 per edge, which
   makes a robot with many slack edges creep towards its reference); at a fixed point such an
   edge has w = u inside its slab, so the fixed points are those of plain ADMM;
2. w-step (edge owner): the Euclidean projection of ``(u_hat_i + s_e^i, u_hat_j + s_e^j)`` onto
   the edge's CM + OA slab (its rows are parallel: closed form; any two half-spaces are handled
   exactly by :func:`project_halfspaces`);
3. dual step at each endpoint: ``s_e^self += u_hat_self - w_e^self``.

Messages per iteration and edge (one round trip): *up* (partner -> owner) ``v`` = u_hat_j +
s_e^j (2 floats) and ``a``, the newest proposal number held (certification; an int); *down*
(owner -> partner) ``w_e^j``: with certification as the numbered proposal ``q``/``p`` =
(w_e^i, w_e^j) (4 floats, see :class:`~cbfmix.core.distributed.edge.EdgeSolver`), else ``w``
(2 floats). ``begin`` does the u-step with the warm-started (w, s) and sends the first up.
``closing`` (owner -> partner) is one more w-step on the final up messages (``w``, 2 floats:
it continues the ADMM state into the next tick) and the partner's budgets ``c``, split around
the proposals of the down rounds (the last one, when the partner's final acknowledgement
arrived).

Packet loss: the owner projects with the latest ``u_hat_j + s_e^j`` received this tick (else
the previous tick's); a partner whose down message did not arrive keeps its (w, s) and skips
its dual step. An endpoint that heard nothing from its partner for a whole tick resets that
edge's (w, s) (w = its last u, s = 0). A new edge starts cold at w = the robot's own optimum.

Residual (Boyd et al.): per own edge half, ``max(|u - w_e|, rho |w_e - w_e_prev|)``; the
robot's residual is the max over its edges (infinite for an edge without fresh information).
"""

from __future__ import annotations

import math

import numpy as np

from cbfmix.core.distributed.edge import INF, SETTLE_ROUNDS, EdgeSolver, _pair
from cbfmix.core.distributed.view import Message, Observation, RobotView
from cbfmix.core.status import Status

RELAX = 1.8  # over-relaxation (Boyd et al. 3.4.3); 1.0 is plain ADMM


def project_halfspaces(v: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean projection of ``v`` onto {x : A x + b >= 0} for at most two rows (exact).

    The minimiser is ``v``, a projection onto one boundary, or onto both boundaries (KKT with
    nonnegative multipliers); the closest feasible candidate wins. An empty set (cannot happen
    for a CM + OA slab with r_cm >= r_oa) or a zero row gives the least-squares compromise.
    """
    k = len(b)

    def feasible(x: np.ndarray) -> bool:
        val = A @ x + b
        scale = 1.0 + np.abs(b) + np.linalg.norm(A, axis=1) * np.linalg.norm(x)
        return bool((val >= -1e-12 * scale).all())

    if k == 0 or feasible(v):
        return v.copy()
    best, best_d = None, INF
    for r in range(k):
        a = A[r]
        aa = float(a @ a)
        if aa <= 0.0:
            continue
        x = v + max(0.0, -(a @ v + b[r])) / aa * a
        d = float(np.sum((x - v) ** 2))
        if d < best_d and feasible(x):
            best, best_d = x, d
    if best is None and k == 2:
        M = A @ A.T
        if abs(np.linalg.det(M)) > 1e-14 * (1.0 + np.abs(M).max()) ** 2:
            mu = np.linalg.solve(M, -(A @ v + b))
            if (mu >= 0).all():
                best = v + A.T @ mu
    if best is None:  # empty or degenerate: least squares on the violated rows
        viol = A @ v + b < 0
        mu = np.linalg.lstsq(A[viol] @ A[viol].T, -(A[viol] @ v + b[viol]), rcond=None)[0]
        best = v + A[viol].T @ mu
    return best


class AdmmSolver(EdgeSolver):
    """Edge-consensus ADMM on one robot (see the module docstring)."""

    def __init__(
        self, view: RobotView, *, certify: bool = True, rho: float = 2.0, relax: float = RELAX,
        lazy: bool = True, settle_rounds: int = SETTLE_ROUNDS, clamp: bool = False,
        standstill: bool = True, **_: object,
    ):  # fmt: skip
        super().__init__(
            view, certify=certify, settle_rounds=settle_rounds, clamp=clamp, standstill=standstill
        )
        self.rho = float(rho)
        self.relax = float(relax)
        self.lazy = bool(lazy)
        if not (self.rho > 0 and math.isfinite(self.rho)):
            raise ValueError(f"admm: rho must be a positive number, got {rho!r}")
        if not 0.0 < self.relax < 2.0:
            raise ValueError(f"admm: relax (over-relaxation) must be in (0, 2), got {relax!r}")
        self.wv: dict[int, tuple[float, float]] = {}  # own half of each edge copy (warm start)
        self.sv: dict[int, tuple[float, float]] = {}  # own scaled dual (warm start)
        self._prev_v: dict[int, dict] = {}  # owner: last up message of the previous tick
        self._res: dict[int, float] = {}
        self._a = self.relax  # over-relaxation in force this tick
        self._lossy = False  # a message of this robot's edges was missing this tick

    # ------------------------------------------------------------------ local pieces

    def _target(self) -> tuple[float, float, float]:
        """The u-step's unconstrained minimiser m and its weight W (module docstring, step 1)."""
        h = 0.5 * self.rho
        W = self.w
        ax, ay = self.w * self.ur[0], self.w * self.ur[1]
        for j in self.edges:
            (wx, wy), (sx, sy) = self.wv[j], self.sv[j]
            if self.lazy and sx == 0.0 and sy == 0.0:
                continue  # slack edge: its last projection did not bind
            W += h
            ax += h * (wx - sx)
            ay += h * (wy - sy)
        return ax / W, ay / W, W

    def _ustep(self) -> tuple[float, float]:
        return self.project(*self._target())

    def _uhat(self, j: int) -> tuple[float, float]:
        """The (over-relaxed) primal this robot contributes to edge j's w-step and dual step."""
        a = self._a
        ux, uy = self.u
        if a == 1.0:
            return ux, uy
        wx, wy = self.wv[j]
        return a * ux + (1.0 - a) * wx, a * uy + (1.0 - a) * wy

    def _up(self) -> list[Message]:
        out = []
        for j in self._others:
            (hx, hy), (sx, sy) = self._uhat(j), self.sv[j]
            data = {"v": [hx + sx, hy + sy]}
            if self.certify:
                data["u"] = [self.u[0], self.u[1]]  # the certification proposal's partner half
            out.append(self._msg(self.UP, j, self._ack(j, data)))
        return out

    def _partner_v(self, j: int) -> tuple[tuple[float, float] | None, bool]:
        """(u_j + s_e^j, fresh) from this tick's latest up message, else the previous tick's."""
        data, fresh = self._latest(self.UP, j)
        if data is None:
            data, fresh = self._prev_v.get(j), False
        v = None if data is None else _pair(data, "v")
        return v, fresh and v is not None

    def _project_edge(self, j: int, v: tuple[float, float, float, float]) -> tuple[float, ...]:
        """Euclidean projection of (v_i, v_j) onto edge j's slab (exact)."""
        slab = self._slabs[j]
        if slab is None:  # rows not parallel or degenerate: the general two-half-space projection
            A, b = self._generic[j]
            return tuple(float(x) for x in project_halfspaces(np.array(v), A, b))
        n, lo, hi = slab
        sig = n[0] * v[0] + n[1] * v[1] + n[2] * v[2] + n[3] * v[3]
        tgt = 0.5 * (lo + hi) if lo > hi else min(max(sig, lo), hi)
        d = tgt - sig
        if d == 0.0:
            return v
        return v[0] + d * n[0], v[1] + d * n[1], v[2] + d * n[2], v[3] + d * n[3]

    def _wstep(
        self, j: int, vj: tuple[float, float], fresh: bool
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Owner: project, update its own half and dual, record the residual; returns (w_i, w_j)."""
        hx, hy = self._uhat(j)
        sx, sy = self.sv[j]
        w = self._project_edge(j, (hx + sx, hy + sy, vj[0], vj[1]))
        wi, wj = (w[0], w[1]), (w[2], w[3])
        self._res[j] = self._edge_residual(j, wi) if fresh else INF
        self._lossy |= not fresh
        self.sv[j] = (sx + hx - wi[0], sy + hy - wi[1])
        self.wv[j] = wi
        return wi, wj

    def _edge_residual(self, j: int, w_new: tuple[float, float]) -> float:
        """Boyd's primal |u - w| and dual rho |w - w_prev| of this robot's half of edge j."""
        ux, uy = self.u
        wx, wy = self.wv[j]
        return max(
            math.hypot(ux - w_new[0], uy - w_new[1]),
            self.rho * math.hypot(w_new[0] - wx, w_new[1] - wy),
        )

    def _take_down(self, j: int, kind: str) -> None:
        """Partner: a fresh w_e^j from the owner: dual step (else keep (w, s), residual inf)."""
        data, fresh = self._latest(kind, j)
        wj = None
        if fresh and data is not None:
            wj = _pair(data, "w")
        if wj is None:
            self._res[j] = INF
            self._lossy = True
            return
        self._res[j] = self._edge_residual(j, wj)
        hx, hy = self._uhat(j)
        sx, sy = self.sv[j]
        self.sv[j] = (sx + hx - wj[0], sy + hy - wj[1])
        self.wv[j] = wj

    def _prepare_slabs(self) -> None:
        """Per edge: unit normal n in R^4 and the interval [lo, hi] of n.(w_i, w_j)."""
        self._slabs: dict[int, tuple | None] = {}
        self._generic: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for j, rows in self.edges.items():
            vecs = [(*r.gs, *r.go) for r in rows]
            a0, a1, a2, a3 = vecs[0]
            nrm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
            slab: tuple | None = None
            if nrm > 0.0 and math.isfinite(nrm):
                n = n0, n1, n2, n3 = a0 / nrm, a1 / nrm, a2 / nrm, a3 / nrm
                lo, hi = -INF, INF
                for (x0, x1, x2, x3), r in zip(vecs, rows, strict=True):  # 4-vectors, unrolled
                    k = x0 * n0 + x1 * n1 + x2 * n2 + x3 * n3
                    off = (
                        (x0 - k * n0) ** 2 + (x1 - k * n1) ** 2 + (x2 - k * n2) ** 2
                        + (x3 - k * n3) ** 2
                    )  # fmt: skip
                    if k == 0.0 or off > 1e-20 * (x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3):
                        break  # not parallel: general projection
                    if k > 0:
                        lo = max(lo, -r.b / k)
                    else:
                        hi = min(hi, -r.b / k)
                else:
                    slab = (n, float(lo), float(hi))
            if slab is None:
                self._generic[j] = (np.array(vecs), np.array([r.b for r in rows]))
            self._slabs[j] = slab

    # ------------------------------------------------------------------ protocol

    def begin(self, obs: Observation) -> list[Message]:
        self._start(obs)
        # Over-relaxation speeds up convergence on a clean link, but with a lost message the
        # extrapolated u_hat drives the edge copies apart (measured: certified local QPs
        # became infeasible on dense all-pairs teams at 20 % loss). After a tick with a loss,
        # run plain ADMM (relax 1) for one tick.
        self._a = 1.0 if self._lossy else self.relax
        self._lossy = False
        for d in (self.wv, self.sv, self._prev_v):
            for j in [j for j in d if j not in self.edges]:
                del d[j]  # topology change: the edge is gone (or has become vacuous)
        cold = [j for j in self.edges if j not in self.wv]
        for j in cold:
            self.wv[j] = self.ur
            self.sv[j] = (0.0, 0.0)
        self._prepare_slabs()
        self._res = {j: 0.0 for j in self.edges}
        if cold and len(cold) == len(self.edges) and self._half_start():
            self.u = self._ustep()
            return self._up()
        self.u = self._ustep()
        for j in cold:  # new edge: cold start at the robot's own optimum
            self.wv[j] = self.u
        return self._up()

    def _half_start(self) -> bool:
        """Cold start of a robot with no ADMM state: (w, s) from its half-split QP.

        The half split (each edge row's margin halved, :class:`HalfSolver`) is a local QP
        whose solution u_h and multipliers z satisfy ``2 w (u_h - u_ref) = sum_r z_r g_r``.
        ADMM's fixed point has ``w_e = u`` and ``rho sum_e s_e = -2 w (u - u_ref)`` (individual
        rows aside), so ``w_e = u_h``, ``s_e = -sum_{r in e} z_r g_r / rho`` starts every edge
        where the half split is a fixed point of this robot's u-step: the first u-step returns
        u_h, and the edges where a half row binds start with the right dual sign and size.
        False (nothing changed) when PIQP did not solve that QP itself.
        """
        if not self.edges:
            return False
        js = list(self.edges)
        G = [self.G_ind] + [np.array([r.g_self for r in self.edges[j]]) for j in js]
        b = [self.b_ind] + [np.array([0.5 * r.b for r in self.edges[j]]) for j in js]
        fam = [self.f_ind] + [np.array([r.family for r in self.edges[j]]) for j in js]
        sol = self.qp.solve(
            self.u_ref, np.vstack(G), np.concatenate(b), np.concatenate(fam).astype(int), self.w,
            duals=True,
        )  # fmt: skip
        if sol.status != Status.OK or sol.duals is None or not np.isfinite(sol.duals).all():
            return False
        uh = (float(sol.u[0]), float(sol.u[1]))
        k = len(self.b_ind)
        for j in js:
            rows = self.edges[j]
            z = np.maximum(sol.duals[k : k + len(rows)], 0.0)
            k += len(rows)
            sx = -sum(float(zr * r.g_self[0]) for zr, r in zip(z, rows, strict=True)) / self.rho
            sy = -sum(float(zr * r.g_self[1]) for zr, r in zip(z, rows, strict=True)) / self.rho
            self.wv[j] = uh
            self.sv[j] = (sx, sy)
        return True

    def round(self, inbox: list[Message]) -> list[Message]:
        self._accept(inbox)
        self.r += 1
        if self.r % 2 == 1:  # down: owners project and send the partner's half
            out = []
            for j in self._owned:
                vj, fresh = self._partner_v(j)
                if vj is None:
                    self._res[j] = INF
                    self._lossy = True
                    continue
                wi, wj = self._wstep(j, vj, fresh)
                data: dict = {"w": [wj[0], wj[1]]}
                if self.certify:
                    # propose the primal iterates (u_i, u_j): the same u_i on every edge of a
                    # robot, so its budgets agree with each other (edge copies w_e^i differ
                    # across edges until consensus, and splitting around them can ask a robot
                    # with many edges for contradictory moves)
                    latest, _ = self._latest(self.UP, j)
                    uj = None if latest is None else _pair(latest, "u")
                    self._propose(j, self.u, uj if uj is not None else wj, data)
                out.append(self._msg(self.DOWN, j, data))
            return out
        for j in self._others:  # up: partners' dual steps, then everyone's u-step
            self._take_down(j, self.DOWN)
        self.u = self._ustep()
        self.iters += 1
        return self._up()

    def _close(self, inbox: list[Message]) -> list[Message]:
        self._accept(inbox)
        self.r += 1
        out = []
        for j in self._owned:
            vj, fresh = self._partner_v(j)
            data: dict = {}
            if vj is not None:  # one more w-step: continues the ADMM state into the next tick
                _, wj = self._wstep(j, vj, fresh)
                data["w"] = [wj[0], wj[1]]
            if self.certify:
                data["c"] = self._certify_edge(j)
            latest, _ = self._latest(self.UP, j)
            if latest is not None:
                self._prev_v[j] = latest
            if data:
                out.append(self._msg(self.CERT, j, data))
        return out

    def _closing_data(self) -> None:
        for j in self._others:
            self._take_down(j, self.CERT)

    def _after_tick(self) -> None:
        for j in self.edges:  # an edge silent for the whole tick: reset its ADMM state
            if j not in self._heard:
                self._lossy = True
                self.wv[j] = self.u
                self.sv[j] = (0.0, 0.0)
                self._prev_v.pop(j, None)
