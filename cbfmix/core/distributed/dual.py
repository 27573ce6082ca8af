"""Edge-local dual ascent (docs/distributed.md, `dual`), with certification.

Only the edge rows (CM, OA) are dualised. Row r of the edge (i, j), i < j, in >= form
``g_i.u_i + g_j.u_j + b >= 0`` has one multiplier ``lambda_r >= 0`` that lives at the owner i.
Given the multipliers, every robot's primal step is its own small QP over its individual rows
(arena, wedge, obstacles, extra agents) and the speed box,

    u_k(lambda) = argmin_{u in U_k} w_k |u - u_ref,k|^2 - sum_r lambda_r g_r,k . u
                = Proj_{U_k}(u_ref,k + sum_r lambda_r g_r,k / (2 w_k)),

an exact clip when U_k is a box (arena + speed box), else the robot's LocalQP (PIQP). The owner
ascends the dual, ``lambda_r <- max(0, y_r - eta_r (g_i.u_i + g_j.u_j + b))`` with FISTA momentum
(per edge, restarted every tick and adaptively when the momentum opposes the step;
``nesterov=False``: plain projected gradient) and a per-row step ``eta_r = 1 / L_r`` from a
weighted Gershgorin bound of the dual Hessian ``H = A (2W)^-1 A^T``:

    L_r = |g_r| (|g_r,i| T_i + |g_r,j| T_j) / 2,   T_k = sum_{s touching k} (|g_s,k| / |g_s|) / w_k

(Gershgorin on the row-normalised rows: "normalising each row by |G_r| first
improves conditioning a lot"; ``diag(L)`` dominates ``H``, so the step is safe.
``normalise=False`` gives the plain bound with ``S_k = sum |g_s,k|``.) Multipliers are
warm-started across ticks, kept per edge row (partner, family); a row that appears starts at 0,
a row that disappears is forgotten (topology change).

Messages per iteration and edge (one round trip):

- *up* (partner -> owner): ``u`` = u_j (2 floats), ``S`` = T_j (1 float), ``a`` = the newest
  proposal number it holds (certification; an int);
- *down* (owner -> partner): ``l`` = the multipliers at which the partner evaluates its primal
  (1 float per row, 2 for CM + OA) and, with certification, ``q``/``p``: a numbered proposal,
  the owner's (u_i, u_j) of that step (4 floats);
- *closing* (owner -> partner): ``l`` = one more projected-gradient step (the next tick's warm
  start, the same at both endpoints) and ``c`` = the partner's budgets.

Rows that no command inside the speed box can make active are dropped at both endpoints (exact:
their optimal multiplier is 0; both endpoints evaluate edge rows bit-identically, so they agree).
An edge with no row left sends nothing.

The shared tick machinery (inbox filtering, row pruning, the local projection and the
loss-safe certification) is :class:`~cbfmix.core.distributed.edge.EdgeSolver`, also used by
:mod:`.admm`.
"""

from __future__ import annotations

import math

from cbfmix.core.distributed.edge import INF, SETTLE_ROUNDS, EdgeSolver, _floats, _pair
from cbfmix.core.distributed.view import Message, Observation, RobotView

LAMBDA_MAX = 1e9  # multipliers are capped: an infeasible QP makes them diverge


def up_fields(data: dict) -> tuple[float, float, float] | None:
    """(u_jx, u_jy, T_j) of an up message, or None when malformed (T_j finite and >= 0)."""
    u = _pair(data, "u")
    try:
        tw = float(data["S"])
    except (KeyError, TypeError, ValueError):
        return None
    if u is None or not (math.isfinite(tw) and tw >= 0.0):
        return None
    return u[0], u[1], tw


class DualSolver(EdgeSolver):
    """Edge-local dual ascent on one robot (see the module docstring)."""

    def __init__(
        self, view: RobotView, *, certify: bool = True, nesterov: bool = True, restart: bool = True,
        normalise: bool = True, settle_rounds: int = SETTLE_ROUNDS, clamp: bool = False,
        standstill: bool = True, **_: object,
    ):  # fmt: skip
        super().__init__(
            view, certify=certify, settle_rounds=settle_rounds, clamp=clamp, standstill=standstill
        )
        self.nesterov = bool(nesterov)
        self.restart = bool(restart)
        self.normalise = bool(normalise)
        # warm start per edge row (partner, family): the owner's multipliers / the partner's copy
        self.lam: dict[tuple[int, int], float] = {}
        self.y: dict[tuple[int, int], float] = {}  # owner: FISTA evaluation point
        self._te: dict[int, float] = {}  # owner: FISTA sequence per edge
        self._prev_up: dict[int, dict] = {}  # owner: last up message of the previous tick
        self._res: dict[tuple[int, int], float] = {}
        self._rows: dict[int, list[tuple]] = {}
        self._own_set: set[int] = set()
        self.tw = 0.0

    # ------------------------------------------------------------------ local pieces

    def _primal(self) -> tuple[float, float]:
        mx, my = self.ur
        k = 0.5 / self.w
        for j, rows in self._rows.items():
            src = self.y if j in self._own_set else self.lam
            for key, gx, gy, *_ in rows:
                lam = src.get(key, 0.0)
                if lam:
                    mx += k * lam * gx
                    my += k * lam * gy
        return self.project(mx, my, self.w)

    def _up(self) -> list[Message]:
        u = [float(self.u[0]), float(self.u[1])]
        return [self._msg(self.UP, j, self._ack(j, {"u": u, "S": self.tw})) for j in self._others]

    def _partner(self, j: int) -> tuple[float, float, float, bool] | None:
        """(u_jx, u_jy, T_j, fresh): this tick's latest up message, else the previous tick's."""
        data, fresh = self._latest(self.UP, j)
        if data is None:
            data, fresh = self._prev_up.get(j), False
        got = None if data is None else up_fields(data)
        return None if got is None else (*got, fresh)

    def _ascend(self, j: int, t: float | None) -> tuple[list[float], tuple[float, float]] | None:
        """One projected-gradient step on edge j's multipliers: (values to send, u_j used).

        ``t``: the edge's FISTA sequence value (None: a plain step, no momentum).
        """
        got = self._partner(j)
        rows = self._rows[j]
        if got is None:
            for key, *_ in rows:
                self._res[key] = INF
            return None
        ujx, ujy, tw_j, fresh = got
        beta, t_next = 0.0, 1.0
        if t is not None:
            t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            beta = (t - 1.0) / t_next
        ux, uy = self.u
        new, old, dot = [], [], 0.0
        for key, gx, gy, ox, oy, b, ns, no, nr in rows:
            y = self.y.get(key, 0.0)
            g = gx * ux + gy * uy + ox * ujx + oy * ujy + b
            L = 0.5 * (ns * self.tw + no * tw_j) * (nr if self.normalise else 1.0)
            if L > 1e-12 and math.isfinite(L):
                lam_new = min(max(0.0, y - g / L), LAMBDA_MAX)
            else:
                lam_new = 0.0  # the row does not depend on u: there is nothing to price
            self._res[key] = max(-g, abs(y * g), -y, 0.0) if fresh else INF
            lam_old = self.lam.get(key, 0.0)
            new.append(lam_new)
            old.append(lam_old)
            dot += (lam_new - y) * (lam_new - lam_old)
        # adaptive restart (O'Donoghue & Candes, gradient scheme), per edge: the momentum
        # points against the step
        restarted = self.restart and dot < 0.0
        if restarted:
            beta = 0.0
        self._te[j] = 1.0 if restarted else t_next
        out = []
        for (key, *_), lam_new, lam_old in zip(rows, new, old, strict=True):
            self.lam[key] = lam_new
            self.y[key] = lam_new + beta * (lam_new - lam_old) if beta else lam_new
            out.append(self.y[key])
        return out, (ujx, ujy)

    def _take(self, j: int, kind: str) -> None:
        """Partner: store the multipliers of the latest message of ``kind`` from the owner j."""
        data, _ = self._latest(kind, j)
        vals = None if data is None else _floats(data, "l", len(self._rows[j]))
        if vals is not None:
            for (key, *_), v in zip(self._rows[j], vals, strict=True):
                self.lam[key] = v

    # ------------------------------------------------------------------ protocol

    def _edge_rows(self) -> set:
        """This frame's edge rows per partner (key, g_self, g_other, b and their norms) and the
        Gershgorin weight T_i this robot reports (``S``); returns the rows' keys."""
        self._rows = {
            j: [
                ((j, r.family), float(r.g_self[0]), float(r.g_self[1]), float(r.g_other[0]),
                 float(r.g_other[1]), float(r.b), math.hypot(*r.g_self), math.hypot(*r.g_other),
                 math.hypot(math.hypot(*r.g_self), math.hypot(*r.g_other)))
                for r in rows
            ]
            for j, rows in self.edges.items()
        }  # fmt: skip
        self._own_set = set(self._owned)
        if self.normalise:
            self.tw = (
                sum(row[6] / row[8] for rows in self._rows.values() for row in rows if row[8] > 0)
                / self.w
            )
        else:
            self.tw = sum(row[6] for rows in self._rows.values() for row in rows) / self.w
        return {row[0] for rows in self._rows.values() for row in rows}

    def begin(self, obs: Observation) -> list[Message]:
        self._start(obs)
        keys = self._edge_rows()
        # warm start: keep the multipliers of rows that still exist (a topology change resets)
        self.lam = {k: v for k, v in self.lam.items() if k in keys}
        self.y = {k: v for k, v in self.lam.items() if k[0] in self._own_set}
        self._prev_up = {j: d for j, d in self._prev_up.items() if j in self.edges}
        self._res = {k: 0.0 for k in keys if k[0] in self._own_set}
        self._te = {}
        self.u = self._primal()
        return self._up()

    def round(self, inbox: list[Message]) -> list[Message]:
        self._accept(inbox)
        self.r += 1
        if self.r % 2 == 1:  # down: owners ascend and send the multipliers
            out = []
            for j in self._owned:
                u_i = self.u
                got = self._ascend(j, self._te.get(j, 1.0) if self.nesterov else None)
                if got is not None:
                    data = {"l": got[0]}
                    self._propose(j, u_i, got[1], data)
                    out.append(self._msg(self.DOWN, j, data))
            return out
        for j in self._others:  # up: partners take the multipliers; everyone re-solves
            self._take(j, self.DOWN)
        self.u = self._primal()
        self.iters += 1
        return self._up()

    def _close(self, inbox: list[Message]) -> list[Message]:
        self._accept(inbox)
        self.r += 1
        out = []
        for j in self._owned:
            data: dict = {}
            if self.certify:
                data["c"] = self._certify_edge(j)
            # one more plain step at the point the primal was evaluated: the next tick's warm
            # start, the same at both endpoints (the momentum restarts every tick)
            got = self._ascend(j, None)
            if got is not None:
                data["l"] = got[0]
            latest, _ = self._latest(self.UP, j)
            if latest is not None:
                self._prev_up[j] = latest
            if data:
                out.append(self._msg(self.CERT, j, data))
        return out

    def _closing_data(self) -> None:
        for j in self._others:
            self._take(j, self.CERT)
