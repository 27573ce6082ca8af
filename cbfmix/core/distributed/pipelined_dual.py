"""Edge-local dual ascent on the pipelined schedule: one projected-gradient step per tick.

The method is :mod:`.dual`'s (multipliers of the edge rows at the edge owner, primal
``u(lambda) = Proj_U(u_ref + sum_r lambda_r g_r / (2 w))``, a per-row step ``1 / L_r`` from the
weighted Gershgorin bound), run as :mod:`.pipelined` runs ADMM: a robot's command for tick k
depends only on its own pose and its neighbours' positions of frame k and on solver messages
sent at ticks <= k - 1, and it sends one message per neighbour per tick. The multipliers are
warm-started across ticks, so one step per tick tracks the time-varying dual optimum.

At tick k robot i

1. as the owner of edge e = (i, j), i < j: steps every row r of e with the rows at frame k, its
   own iterate of tick k - 1 and the newest iterate ``u_j`` its partner sent (any earlier tick),
   ``lambda_r <- clip(lambda_r - eta_r (g_i.u_i + g_j.u_j + b_r), 0, LAMBDA_MAX)``,
   ``eta_r = 1 / L_r``, ``L_r = |g_r| (|g_r,i| T_i + |g_r,j| T_j) / 2`` with the partner's
   ``T_j`` (``S`` in its up message); no step without an up message (the multipliers stay);
2. as the partner: takes the newest multipliers its owner sent (``l``, with the rows' families
   ``f`` so a row that appeared or went away between the two frames does not shift the others);
3. primal step: ``self.u = Proj_U(u_ref + sum_r lambda_r g_r,i / (2 w_i))`` over its individual
   rows and the speed box only (the iterate; uncertified, as in :mod:`.pipelined`);
4. :class:`~.pipelined.PipelinedEdge` then certifies the applied command (the hedged split of
   every edge row around the owner's proposals ``(u_owner, u_partner)``) and sends: up ``u``
   (added by the base), ``S`` and the acknowledgement ``a``; down ``l``, ``f`` and the proposal.

Missing or late messages: the newest available is used, whatever its tick. An edge silent for
more than ``RESET_TICKS`` ticks has its multipliers reset to 0 (and its held messages dropped).
Rows are keyed by (partner, family): a row that appears starts at 0, a row that disappears is
forgotten (the topology changes of :mod:`.dual`). Malformed fields (wrong types, lengths,
non-finite numbers) are ignored.

Momentum (``nesterov=True``): FISTA per edge with the adaptive gradient restart of :mod:`.dual`,
its sequence kept across ticks (the iterate tracks a moving optimum, so there is no per-tick
restart). Measured against the plain step in the report of the commit that added this module.
"""

from __future__ import annotations

import math

from cbfmix.core.distributed.dual import LAMBDA_MAX, DualSolver, up_fields
from cbfmix.core.distributed.edge import INF, _floats
from cbfmix.core.distributed.pipelined import RESET_TICKS, PipelinedEdge
from cbfmix.core.distributed.view import Message, RobotView


def _flag(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    return value


class PipelinedDual(PipelinedEdge, DualSolver):
    """Edge-local dual ascent on the pipelined schedule (see the module docstring)."""

    def __init__(
        self, view: RobotView, *, certify: bool = True, normalise: bool = True,
        nesterov: bool = True, settle_rounds: int = 1, clamp: bool = False,
        standstill: bool = True, **_: object,
    ):  # fmt: skip
        certify = _flag("certify", certify)
        normalise = _flag("normalise", normalise)
        nesterov = _flag("nesterov", nesterov)
        # settle_rounds and clamp belong to the lockstep closing: validated, not used here
        DualSolver.__init__(
            self, view, certify=certify, nesterov=nesterov, normalise=normalise,
            settle_rounds=settle_rounds, clamp=clamp, standstill=standstill,
        )  # fmt: skip
        self._pipe_init()
        self._dn_used: dict[int, int] = {}  # partner: tick of the down message last taken

    # ------------------------------------------------------------------ inbox

    def _take(self, inbox: list[Message], k: int) -> None:
        ok = [
            m
            for m in inbox
            if isinstance(m, Message)
            and isinstance(m.tick, int)
            and not isinstance(m.tick, bool)
            and isinstance(m.src, int)
            and isinstance(m.kind, str)
        ]
        super()._take(ok, k)

    def _forget_gone_edges(self) -> None:
        super()._forget_gone_edges()
        for d in (self._te, self._dn_used):
            for j in [j for j in d if j not in self.edges]:
                del d[j]

    def _reset_edge(self, j: int) -> None:
        """Edge j has been silent too long: its multipliers restart at 0. Proposals stay (the
        hedge relies on what each side sent and holds)."""
        for key in [key for key in self.lam if key[0] == j]:
            del self.lam[key]
        for key in [key for key in self.y if key[0] == j]:
            del self.y[key]
        for d in (self._up_in, self._dn_in, self._te, self._dn_used):
            d.pop(j, None)

    # ------------------------------------------------------------------ one step

    def _frame_rows(self) -> None:
        """This frame's edge rows and T_i (:meth:`DualSolver._edge_rows`); a row that is gone
        takes its multiplier and momentum point with it (the momentum is kept across ticks)."""
        keys = self._edge_rows()
        self.lam = {key: v for key, v in self.lam.items() if key in keys}
        self.y = {key: v for key, v in self.y.items() if key in keys and key[0] in self._own_set}

    def _iterate(self, k: int) -> tuple[dict[int, dict], int]:
        self._frame_rows()
        for j in self.edges:
            if k - self._heard_at.get(j, k) > RESET_TICKS:
                self._reset_edge(j)
        if not self._started:
            self.u = self.project(self.ur[0], self.ur[1], self.w)  # u(0): no tick k - 1 yet
        self._started = True
        self._res = {}
        payload: dict[int, dict] = {}
        for j in self._owned:
            vals = self._owner_step(j)
            if vals is not None:
                payload[j] = {"l": vals, "f": [row[0][1] for row in self._rows[j]]}
        for j in self._others:
            self._partner_take(j)
            payload[j] = {"S": self.tw}
        self.u = self._primal()
        return payload, int(self.inner_status)

    def _partner_data(self, j: int) -> tuple[float, float, float, bool] | None:
        """Owner: (u_jx, u_jy, T_j, fresh) from the newest well-formed up message of j."""
        got = self._up_in.get(j)
        if got is None:
            return None
        t, data = got
        fields = up_fields(data)
        return None if fields is None else (*fields, t == self.tick - 1)

    def _owner_step(self, j: int) -> list[float] | None:
        """Owner: one projected-gradient step on edge j's rows; the values the partner uses."""
        rows = self._rows[j]
        got = self._partner_data(j)
        if got is None:
            for key, *_ in rows:
                self._res[key] = INF
            vals = [self.y.get(key, self.lam.get(key, 0.0)) for key, *_ in rows]
            return vals if any(vals) else None
        ujx, ujy, tw_j, fresh = got
        beta, t_next = 0.0, 1.0
        if self.nesterov:
            t = self._te.get(j, 1.0)
            t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            beta = (t - 1.0) / t_next
        ux, uy = self.u
        new, old, dot = [], [], 0.0
        for key, gx, gy, ox, oy, b, ns, no, nr in rows:
            lam_old = self.lam.get(key, 0.0)
            y = self.y.get(key, lam_old)
            g = gx * ux + gy * uy + ox * ujx + oy * ujy + b
            L = 0.5 * (ns * self.tw + no * tw_j) * (nr if self.normalise else 1.0)
            if L > 1e-12 and math.isfinite(L) and math.isfinite(g):
                lam_new = min(max(0.0, y - g / L), LAMBDA_MAX)
            else:
                lam_new = 0.0  # the row does not depend on u: there is nothing to price
            self._res[key] = max(-g, abs(y * g), -y, 0.0) if fresh else INF
            new.append(lam_new)
            old.append(lam_old)
            dot += (lam_new - y) * (lam_new - lam_old)
        if self.nesterov and self.restart and dot < 0.0:
            beta, t_next = 0.0, 1.0
        self._te[j] = t_next
        out = []
        for (key, *_), lam_new, lam_old in zip(rows, new, old, strict=True):
            self.lam[key] = lam_new
            self.y[key] = lam_new + beta * (lam_new - lam_old) if beta else lam_new
            out.append(self.y[key])
        return out

    def _partner_take(self, j: int) -> None:
        """Partner: the newest multipliers the owner j sent, matched to this frame's rows by
        family (positionally when the message has no well-formed ``f``)."""
        got = self._dn_in.get(j)
        if got is None or got[0] <= self._dn_used.get(j, -1):
            return
        self._dn_used[j] = got[0]
        data = got[1]
        v = data.get("l")
        if not isinstance(v, list) or not v or len(v) > 8:
            return
        vals = _floats(data, "l", len(v))
        if vals is None or min(vals) < 0.0:
            return
        fams = data.get("f")
        rows = self._rows[j]
        if (
            isinstance(fams, list)
            and len(fams) == len(vals)
            and all(isinstance(f, int) and not isinstance(f, bool) for f in fams)
        ):
            by_family = dict(zip(fams, vals, strict=True))
            for key, *_ in rows:
                if key[1] in by_family:
                    self.lam[key] = min(by_family[key[1]], LAMBDA_MAX)
        elif len(vals) == len(rows):
            for (key, *_), x in zip(rows, vals, strict=True):
                self.lam[key] = min(x, LAMBDA_MAX)
