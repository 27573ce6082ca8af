"""The pipelined schedule: one solver exchange per tick, never a round trip inside a tick.

In the lockstep schedule (:class:`~cbfmix.team.DistributedController`'s default for the
iterative methods) a tick runs ``begin``, K iterations of message rounds and the closing
exchanges before any robot may move: 2K + 3 sequential message hops per tick, which a real
network (or nine processes on two cores) cannot fit into a 20 ms period. Here a robot's
command for tick k depends only on its own pose of tick k, its neighbours' positions of the
same frame, and the solver messages its neighbours sent at ticks <= k - 1. After its command
it sends one message per neighbour, which the neighbour uses at tick k + 1. Pose-to-command
latency is local compute only; one solver iteration runs per tick, warm-started, so the
iterate tracks the time-varying QP (Chen, Santillo, Jankovic, Ames: online ADMM with warm
starts).

One call per tick: :meth:`PipelinedAdmm.step` ``(obs, inbox) -> (result, messages)``; the
inbox holds whatever solver messages arrived since the previous call (any earlier tick).

**ADMM, one iteration per tick** (edge copies w_e, scaled duals s_e, as in :mod:`.admm`).
At tick k robot i

1. as the owner of edge e = (i, j): projects ``(v_i, v_j)`` onto the edge's CM + OA slab *at
   frame k*, with ``v_i = u_i^(k-1) + s_e^i`` and ``v_j`` the newest ``u_j + s_e^j`` j sent;
   sets ``s_e^i = v_i - w_e^i`` and will send ``w_e^j`` with the tick of the ``v_j`` it used;
2. as the partner: takes the newest ``w_e^i`` its owner sent and sets ``s_e^i = v_i(t) - w_e^i``
   with ``v_i(t)`` the value it sent at the tick the owner used;
3. u-step: ``m = (w_i u_ref + (rho/2) sum_e (w_e^i - s_e^i)) / (w_i + rho deg / 2)``, projected
   onto its individual rows and the speed box: the iterate u_i^k (uncertified, as the lockstep
   rounds' iterates: an iterate constrained by budgets split around its own previous value
   can only ratchet, and on S6 the team locked into a common drift 0.25 m/s off at p50);
4. applies the certified command below (without certification: the iterate);
5. sends up ``v = u_i^k + s_e^i``, ``u_i^k`` and the acknowledgement ``a`` to its owners, down
   ``w_e^j``, the tick ``t`` of the up value used, and the proposal ``p`` to its partners.

**Certification without closing rounds.** Every row ``g_i.u_i + g_j.u_j + b >= 0`` of edge e
is split into budgets ``g_i.u_i + c_i >= 0`` and ``g_j.u_j + c_j >= 0``. The split is a
deterministic function of data both endpoints hold at tick k: the row evaluated at frame k
(bit-identical at both ends: canonical orientation, the same frame), and a *proposal*
``P^t`` that the owner sent at tick t: the two iterates of tick t - 1 (the owner's own, and
the partner's from its up message of tick t - 1; so a robot's half is the same point on all
its edges), with both endpoints' stiffness per row (the partner's from its up message, ``k``),
then ``budgets.repair`` (stiffness-weighted) and ``budgets.split`` exactly as in the lockstep
closing. The proposal is numbered by its tick. Measured on the shipped scenarios (admm, 30 s):
pairing the owner's *current* iterate with the partner's older one left the 21-robot tree's
line robots budgets they could meet only at the far apex of two nearly antiparallel rows
(command jumps of metres per second a tick); the stiffness repair took S4 from 5 violating
ticks to 0.

The applied command solves ``min w_i |u - u_ref|^2`` over the robot's individual rows, the
box and its budget rows (the lockstep closing's certified QP): at a split around the optimum
the optimum solves it, so near convergence certification costs nothing.

- The partner uses the newest proposal it holds of tick k - 1 or k - 2, else the half split
  ``c = b/2`` (status DEGRADED). It acknowledges the newest proposal it holds in every up
  message (``a``).
- The owner cannot know which of these the partner holds (the message of tick k - 1 is in
  flight while both compute tick k), so it takes the smallest own share over every choice the
  partner can make: ``c_own = min over candidates of (b - c_partner)``, the candidates being
  the proposals of ticks k - 1 and k - 2 it sent, plus the half split unless the partner
  acknowledged the proposal of tick k - 2 (which it then still holds).

Whatever was lost or late, ``c_own + c_partner <= b`` for every row: if every robot's
certified u-step is feasible, every row of the centralized problem holds at tick k
(tests/core/test_pipelined.py checks the sum on random teams under random loss and delay).
In steady state the two newest proposals agree to within one tick's change of the iterate, so
the hedge costs little. At tick 0 there is no proposal: both endpoints take the half split, so
the first tick is as safe as :class:`~.half.HalfSolver` (rows that start at h = 0 included).

A robot whose certified command is infeasible applies the L1-priced relaxation of its budget
rows (its individual rows kept whenever they can be, and no row in its safe set given up
beyond what keeps it at its margin for the next tick, :meth:`PipelinedEdge._room_rows`, wherever
that can be) and reports UNCERTIFIED: never silent.
There is no settle step inside the tick (it would be a round trip); instead it reports its
shortfall per row (``d``) in its message, and its partner takes that much less of the row at
the next tick (unilateral, so always sound). S11, where a moving extra agent boxes robots in
for several ticks in a row: 5 violating ticks (min h -0.0146) without it, 0 (-0.0033) with it.
``certify=False`` projects onto the individual rows and the box
only (the raw iterate, for study).

**Staleness and loss.** The owner projects with the newest up value it has, even one several
ticks old; the partner's dual step looks up the value it sent at that tick (kept for
``HISTORY`` ticks). An edge silent for more than ``RESET_TICKS`` ticks has its ADMM state reset
(w = the last command, s = 0); proposals are never dropped early, since the hedge relies on
what each side sent and holds (an edge that leaves and re-enters the active set, which both
ends see at the same frame, forgets them at both ends at once). Over-relaxation
is off by default here (``relax = 1``): with one-tick-old partners' values the extrapolation
drove the copies apart.
"""

from __future__ import annotations

import math

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.core.distributed import budgets, planar
from cbfmix.core.distributed.admm import AdmmSolver
from cbfmix.core.distributed.edge import (
    FEASIBILITY_TOL,
    STIFF_CAP,
    STIFF_TOL,
    _floats,
    _pair,
    handover_price,
    project_small,
)
from cbfmix.core.distributed.view import (
    EdgeRow,
    LocalResult,
    Message,
    Observation,
    RobotView,
    relaxation_bound,
)
from cbfmix.core.status import Status

KIND = "pl"  # the one message kind of the pipelined schedule
HISTORY = 8  # ticks of sent values / proposals kept
RESET_TICKS = 5  # an edge silent for longer is reset
SMALL = 10  # the certified u-step is solved in plain floats up to this many rows
LEAST_TRUST_PRICE = 1e4  # per unit of a share used beyond b_alone (per unit |g|): above tracking
ROOM_PRICE = 1e3  # a shortfall beyond a row's room costs this many times its handover price
ROOM_PRICE_CAP = 1e7  # (per unit |g|) below the individual rows' 1e8


def _uncertified(status: int) -> int:
    """A local solver's status as the certified command's: RELAXED is UNCERTIFIED."""
    return int(Status.UNCERTIFIED) if status == Status.RELAXED else int(status)


def _stiff_pair(v: object) -> tuple[list[float], list[float]] | None:
    """A proposal's stiffness ``[[owner per row], [partner per row]]``, or None if malformed."""
    if not (isinstance(v, list) and len(v) == 2):
        return None
    out = []
    for side in v:
        if not isinstance(side, list):
            return None
        try:
            vals = [float(x) for x in side]
        except (TypeError, ValueError):
            return None
        if not all(math.isfinite(x) and x >= 0.0 for x in vals):
            return None
        out.append(vals)
    return out[0], out[1]


class PipelinedEdge:
    """The pipelined schedule's bookkeeping and certification, for an EdgeSolver subclass.

    A method supplies :meth:`_iterate` (one iteration from the newest messages; returns its
    payload per neighbour, sets ``self.u`` to the iterate) and may extend
    :meth:`_forget_gone_edges`. Up messages (partner -> owner) always carry the iterate ``u``
    and, with certification, the acknowledgement ``a``; down messages the proposal ``p``.
    """

    schedule = "pipelined"

    def _pipe_init(self) -> None:
        self.u = (0.0, 0.0)
        self.cmd = (0.0, 0.0)  # the command applied this tick (certified)
        self._started = False
        self._up_in: dict[int, tuple[int, dict]] = {}  # owner: newest up message (tick, data)
        self._dn_in: dict[int, tuple[int, dict]] = {}  # partner: newest down message
        self._props: dict[int, dict[int, tuple]] = {}  # owner: sent / partner: held, per tick
        self._ackd: dict[int, int] = {}  # owner: newest proposal tick the partner holds
        self._heard_at: dict[int, int] = {}  # last tick a message of the neighbour arrived
        self._last_cs: dict[int, list[float]] = {}  # this tick's budgets (tests, telemetry)
        self._last_halves: list[int] = []
        self._short: dict[int, list[float]] = {}  # this tick's shortfall per edge row
        self._trusting = False  # this tick's command counts on partners being on time
        self._stopped = False  # this tick's command is the standstill fallback (zero)
        self._as_split: dict[int, list[float]] = {}  # this tick's shares before any cut
        self._counted: set[int] = set()  # partners whose CM row has been in its safe set

    def step(self, obs: Observation, inbox: list[Message]) -> tuple[LocalResult, list[Message]]:
        """Tick ``obs.tick``: the command and the messages for the neighbours' next tick."""
        self._start(obs)
        k = self.tick
        self._counted.update(
            r.partner for r in self.rows.edge if r.family == bar.CM and r.h >= 0.0
        )  # a CM row is counted from the frame it first reaches h >= 0 (as the verdict counts)
        self._forget_gone_edges()
        self._take(inbox, k)
        self._started_prev = self._started
        self._u_prev = self.u  # the iterate of the previous tick (proposals: see _messages)
        payload, raw_status = self._iterate(k)
        self.iters = 1
        slack = self.max_slack
        if self.certify:
            cs, halves = self._certified_budgets(k)
            self._as_split = dict(cs)  # the lists are replaced below, never changed in place
            self._absorb_shortfalls(cs, k)
            self._late_robust(cs, k)
            u, status, slack = self._certified_command(cs)
            self._short = (
                {
                    j: [
                        max(0.0, -float(r.g_self @ u + c)) for r, c in zip(rows, cs[j], strict=True)
                    ]
                    for j, rows in self.edges.items()
                }
                if status != Status.OK and not self._stopped
                else {}
            )  # (standing still needs nothing of a partner: each one's share is within b_alone)
        else:
            cs, halves = {}, []
            u, status = np.array(self.u), raw_status
        self._last_cs, self._last_halves = cs, halves
        self.cmd = (float(u[0]), float(u[1]))
        out = self._messages(k, payload)
        late = sorted(j for j in self.edges if self._heard_at.get(j, -1) < k - 1 and k > 0)
        if status == Status.OK and (halves or late):
            status = int(Status.DEGRADED)
        info = {
            "missing": sorted(set(halves) | set(late)),
            "trusting": self._trusting,  # certified only if every partner is on time
            "stopped": self._stopped,  # zero: the standstill-safe fallback
            "half_split": sorted(halves),
            "max_slack": slack,
            "budgets": {j: list(c) for j, c in cs.items()},
        }
        if self._reaction_dropped:
            info["reaction_dropped"] = True  # the plain extra-agent rows: see _drop_reaction_margin
        res = LocalResult(
            u, u_ref=self.u_ref, u_nom=self.u_nom, status=int(status),
            iterations=1, residual=self.residual(), info=info,
        )  # fmt: skip
        return res, out

    def _iterate(self, k: int) -> tuple[dict[int, dict], int]:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------ inbox

    def _forget_gone_edges(self) -> None:
        for d in (self._up_in, self._dn_in, self._props, self._ackd):
            for j in [j for j in d if j not in self.edges]:
                del d[j]  # topology change: the edge is gone (or has become vacuous)

    def _take(self, inbox: list[Message], k: int) -> None:
        """Keep the newest message of each neighbour (by tick); proposals and acknowledgements."""
        for m in inbox:
            if m.kind != KIND or m.dst != self.id or m.src not in self.edges or m.tick >= k:
                continue
            if not isinstance(m.data, dict) or m.tick < 0:
                continue
            j, t, data = m.src, m.tick, m.data
            self._heard_at[j] = max(self._heard_at.get(j, -1), t)
            if self.view.owns(j):
                if t > self._up_in.get(j, (-1, None))[0]:
                    self._up_in[j] = (t, data)
                a = data.get("a")
                if isinstance(a, int) and a in self._props.get(j, {}):
                    self._ackd[j] = max(self._ackd.get(j, -1), a)
            else:
                if t > self._dn_in.get(j, (-1, None))[0]:
                    self._dn_in[j] = (t, data)
                p = _floats(data, "p", 4)
                if p is not None:
                    self._props.setdefault(j, {})[t] = (tuple(p), _stiff_pair(data.get("ks")))
        for props in self._props.values():
            for t in [t for t in props if t < k - HISTORY]:
                del props[t]

    def _partner_u(self, j: int) -> tuple[float, float] | None:
        """Owner: the partner's newest iterate (its up message's ``u``)."""
        got = self._up_in.get(j)
        return None if got is None else _pair(got[1], "u")

    def _estimate(self, j: int) -> tuple[float, float] | None:
        """The newest iterate this robot knows of neighbour j (owner: the up message's ``u``;
        partner: the owner's half of the newest proposal held)."""
        if self.view.owns(j):
            return self._partner_u(j)
        held = self._props.get(j)
        if not held:
            return None
        p = held[max(held)][0]
        return p[0], p[1]

    def _stiffness_of(self, j: int) -> list[float]:
        """Per row of edge j: how far this robot must move per unit of the row while its other
        binding rows hold (:func:`budgets.stiffness`), at its iterate: individual rows and box
        sides within STIFF_TOL of their bound, and the rows of its other edges at the newest
        partner iterates. A robot in a line of neighbours, whose two edges' rows are nearly
        antiparallel, is stiff and takes little of a repaired deficit."""
        ux, uy = self.u
        act = [(gx, gy) for gx, gy, b in self._ind if gx * ux + gy * uy + b <= STIFF_TOL]
        if self.vmax is not None:
            v = float(self.vmax)
            act += [(-1.0, 0.0)] if ux >= v - STIFF_TOL else []
            act += [(1.0, 0.0)] if ux <= -v + STIFF_TOL else []
            act += [(0.0, -1.0)] if uy >= v - STIFF_TOL else []
            act += [(0.0, 1.0)] if uy <= -v + STIFF_TOL else []
        for e, rows in self.edges.items():
            if e == j:
                continue
            ue = self._estimate(e)
            if ue is None:
                continue
            for r in rows:
                gs, go = r.gs, r.go
                if gs[0] * ux + gs[1] * uy + go[0] * ue[0] + go[1] * ue[1] + r.b <= STIFF_TOL:
                    act.append(gs)
        return [min(budgets.stiffness(r.gs, act), STIFF_CAP) for r in self.edges[j]]

    # ------------------------------------------------------------------ certification

    def _certified_budgets(self, k: int) -> tuple[dict[int, list[float]], list[int]]:
        """This robot's budget per incident edge row at tick k, and the partners it took the
        half split for (no proposal of tick k - 1 or k - 2 held)."""
        cs: dict[int, list[float]] = {}
        halves: list[int] = []
        for j, rows in self.edges.items():
            half = [0.5 * r.b for r in rows]
            props = self._props.get(j, {})
            if self.view.owns(j):
                cands = [props[t] for t in (k - 1, k - 2) if t in props]
                shares = [[c for c, _ in self._split(j, p)] for p in cands]
                acked = self._ackd.get(j)  # (None: nothing acknowledged yet, even at tick 1)
                if acked is None or acked < k - 2 or not shares:
                    shares.append(half)
                cs[j] = [min(col) for col in zip(*shares, strict=True)]
            else:
                t = max((t for t in (k - 1, k - 2) if t in props), default=None)
                if t is None:
                    cs[j] = half
                    if k > 0:
                        halves.append(j)
                else:
                    cs[j] = [c for _, c in self._split(j, props[t])]
        return cs, halves

    def _split(self, j: int, p: tuple) -> list[tuple[float, float]]:
        """(c_owner, c_partner) per row of edge j around proposal p, computed identically at
        both endpoints (owner orientation, rows at this frame): the lockstep repair and split.

        The proposal is the two iterates (ADMM's allocation of the row). Tried and dropped:
        splitting around the applied commands (they satisfied their budgets, so they need no
        repair; but they carry no allocation, and on S6 the gap to centralized went from
        0.0012 to 0.30 m/s at p50), around a point between the commands and the iterates
        (S6: 225 violating ticks, from budgets a robot's edges could not meet together),
        around the owner's edge copies w_e (S13b: 182 violating ticks instead of 23)."""
        own = self.view.owns(j)
        rows = [(r.b, *((r.gs, r.go) if own else (r.go, r.gs))) for r in self.edges[j]]
        p, stiff = p
        if stiff is not None and not (len(stiff[0]) == len(stiff[1]) == len(rows)):
            stiff = None  # the edge's rows changed since the proposal (both ends see it alike)
        po, pt = budgets.repair(rows, p[:2], p[2:], stiff)
        return [budgets.split(b, go, gt, po, pt, self.vmax) for b, go, gt in rows]

    def _absorb_shortfalls(self, cs: dict[int, list[float]], k: int) -> None:
        """A partner that fell short of its budget at tick k - 1 says so (``d``, per row); this
        robot takes that much less of the row now. Unilateral and always sound (the two shares
        only shrink): the lockstep settle step, one tick late, so that a shortfall that persists
        (a robot boxed in by a moving extra agent) is made up by its partner from the next tick
        on instead of eroding the row tick after tick."""
        for j, rows in self.edges.items():
            got = (self._up_in if self.view.owns(j) else self._dn_in).get(j)
            if got is None or got[0] != k - 1:
                continue
            d = _floats(got[1], "d", len(rows))
            if d is None:
                continue
            cs[j] = budgets.absorb(rows, cs[j], d, recovering=self._recovering(j, rows))

    def _recovering(self, j: int, rows: list[EdgeRow]) -> bool:
        """Whether the CM row of edge j is still being pulled in (:func:`budgets.absorb`): never
        in its safe set yet, so not a row the verdict counts, and unable to reach it at the next
        sample whatever both robots do. h = R^2 - |d|^2 is concave in the positions, so over a
        period it grows by at most dt |dh/dt| <= dt |g| 2 sqrt(2) max_speed (g = -2d; each
        robot moves at most sqrt(2) max_speed in its box)."""
        r = rows[0]
        if j in self._counted or r.family != bar.CM or self.vmax is None:
            return False  # (a row at h >= 0 now is counted: step adds it first)
        reach = math.hypot(*r.gs) * 2.0 * math.sqrt(2.0) * float(self.vmax) / self.view.rate_hz
        return r.h + reach < 0.0

    def _late_robust(self, cs: dict[int, list[float]], k: int) -> None:
        """Robust to a partner that is late: its message of tick k - 1 has not arrived when this
        robot starts tick k. Its robot then applies zero for all or part of the period (a
        command applies only within its own period, :func:`cbfmix.protocol.command_applies`),
        so this robot keeps every share of that edge within ``b_alone``, the room the row
        leaves it with the partner at rest (:func:`budgets.standstill`). Only shrinks a share,
        so the split stays sound."""
        if k == 0:
            return
        for j, rows in self.edges.items():
            got = (self._up_in if self.view.owns(j) else self._dn_in).get(j)
            if got is None or got[0] != k - 1:
                cs[j] = budgets.standstill(rows, cs[j])

    def _certified_command(self, cs: dict[int, list[float]]) -> tuple[np.ndarray, int, float]:
        """The certified command, standstill-safe where it can be: first with every share cut
        to ``b_alone`` (:func:`budgets.standstill`; then the command is safe whether or not
        each partner's command reaches its robot in time); if that is infeasible, zero where
        standing still is safe whatever the partners do; else the least trust in partners
        making room (a robot pushed by an extra agent towards a neighbour: S8), reported in
        ``info["trusting"]`` (as is an OK command with the shares as split); else the
        relaxation of the cut shares (UNCERTIFIED). The option
        ``standstill: false`` skips the first step (closer to centralized, but a late partner
        may then break a row)."""
        self._trusting = self._stopped = False
        capped = (
            {j: budgets.standstill(self.edges[j], c) for j, c in cs.items()}
            if self.standstill
            else cs
        )
        if capped != cs:
            first = self._certified_qp(capped, relax=False)
            if first is not None:
                return first
            if self._standing_is_safe():
                self._stopped = True
                return np.zeros(2), int(Status.DEGRADED), 0.0
            # the shares as split are least trust's hard rows: where they cannot all hold
            # (on the 21-robot tree half the time) its PIQP solve would only say so
            split = self._certified_qp(cs, relax=False)
            if split is not None:
                self._trusting = True
                least = self._least_trust(cs, capped)
                if least is not None:
                    return least, int(Status.OK), 0.0
                return split  # the split's shares: certified if every partner is on time
            # uncertifiable: the relaxation of the cut shares, which counts on no partner
            # (relaxing the split's shares chased partners whose commands did not land: the
            # tree at 39 ms broke cm:20-21 in 22 ticks; 0 since, benchmarks/bench_latency.py)
            return self._certified_qp(capped, empty=True, split=cs)
        return self._certified_qp(cs)

    def _least_trust(
        self, cs: dict[int, list[float]], capped: dict[int, list[float]]
    ) -> np.ndarray | None:
        """The certified command that uses as little room beyond ``b_alone`` as it can: the
        shares as split and the individual rows hard, the cut shares soft with an L1 price
        that dominates tracking. A robot hemmed in (S6's hub between a wall and tight OA rows)
        then counts on its partners for the least it must, so a partner standing still costs
        the row at most that excess for a period. None if the hard rows cannot all hold."""
        hard = list(self._ind)
        soft: list[tuple[float, float, float]] = []
        for j, rows in self.edges.items():
            for r, c, cap in zip(rows, cs[j], capped[j], strict=True):
                g = r.gs
                if c >= budgets.contribution_bound(r.gs, self.vmax):
                    continue  # vacuous in the box, cut or not
                hard.append((*g, float(c)))
                if cap < c:
                    soft.append((*g, float(cap)))
        q = np.array(self.ur)
        if not soft or not np.isfinite(q).all():
            return None
        G = np.array([r[:2] for r in hard + soft], dtype=float).reshape(-1, 2)
        b = np.array([r[2] for r in hard + soft], dtype=float)
        u = self._priced(q, G, b, len(hard), LEAST_TRUST_PRICE)
        if u is None or not (G[: len(hard)] @ u + b[: len(hard)] >= -FEASIBILITY_TOL).all():
            return None
        return u

    def _priced(
        self, q: np.ndarray, G: np.ndarray, b: np.ndarray, n_hard: int, price
    ) -> np.ndarray | None:
        """The relaxation ``min w |u - q|^2 + sum price_r s_r`` over the box, the first
        ``n_hard`` rows priced 1e8 (kept whenever they can be), the others ``price`` (scalar or
        per row), both per unit |g|; None if the solver gave nothing."""
        gn = np.maximum(np.hypot(G[:, 0], G[:, 1]), 1e-9)
        p = np.full(len(b), 1e8)
        p[n_hard:] = price
        sol = self.qp.relaxed(q, G, b, p / gn, self.w)
        return None if sol.status == Status.STOPPED else np.asarray(sol.u, dtype=float)

    def _standing_is_safe(self) -> bool:
        """Whether zero is safe for this robot whatever its partners apply: every share a
        partner can hold is within ``b_alone`` (the corner "the partner moves, this robot does
        not" of :func:`budgets.standstill`) and zero meets its individual rows. A hub whose
        rows start in the CM rows' thin layer (K5 HuIL: cm:2-3 at h = 0), where each robot
        alone would have to move, stops for a tick or two instead of counting on partners."""
        if any(b < 0.0 for _, _, b in self._ind):
            return False
        # the most a partner's share can be: b less this robot's share as split (the hedge and
        # every cut only lower this robot's share, so only raise what is left to the partner)
        return all(
            r.b - c <= r.b_alone
            for j, rows in self.edges.items()
            for r, c in zip(rows, self._as_split[j], strict=True)
        )

    def _certified_qp(
        self,
        cs: dict[int, list[float]],
        relax: bool = True,
        empty: bool = False,
        split: dict[int, list[float]] | None = None,
    ) -> tuple[np.ndarray, int, float] | None:
        """The applied command: ``argmin w |u - u_ref|^2`` over the individual rows, the box and
        the budget rows (as the lockstep closing's certified QP), as ``(u, status, slack)``.
        Budget rows that hold for every command in the box are left out (exact).

        With a speed box the set is a polygon and :func:`planar.project` decides, exactly (a
        polygon thinner than round-off counts as empty). The chain used to ask PIQP and the
        2-D enumeration next; they never found a point in a polygon it found empty
        (``tests/core/test_pipelined.py``), and asking them was about a quarter of an agent's
        time on the 21-robot tree. Empty (or ``empty``, already known): None with
        ``relax=False``, else the L1-priced relaxation of the budget rows, individual rows kept
        where they can be and no row given up beyond its room (:meth:`_room_rows`; ``split``:
        the shares before the cut to ``b_alone``, default ``cs``) where it can be
        (UNCERTIFIED), and only if that fails the family-priced relaxation of every row."""
        rows, fams, hs = self._budget_rows(cs)
        n_ind = len(self._ind)
        q = np.array(self.ur)
        failed = None
        if not empty:
            x, failed = self._exact(q, rows, fams)
            if x is not None:
                return x
            if not relax:
                return None
        G = np.array([r[:2] for r in rows], dtype=float).reshape(-1, 2)
        b = np.array([r[2] for r in rows], dtype=float)
        if np.isfinite(q).all() and len(b) > n_ind:
            # a shortfall of d on a row lowers its h by about d dt (K5 HuIL starts with cm:2-3
            # exactly at h = 0 and the hub's first certified QP infeasible): priced by 1 / |h|
            # (edge.handover_price)
            hp = handover_price(hs)
            room = self._room_rows(cs, cs if split is None else split)
            x = self._within_room(q, G, b, hp, room, 2) if room else None
            if x is None and room and self.standstill:
                x = self._within_room(q, G, b, hp, room, 3)
            if x is None:
                x = self._priced(q, G, b, n_ind, hp)
            if x is not None and self._individual_ok(x):
                slack = float(np.max(np.maximum(0.0, -(G @ x + b)), initial=0.0))
                return x, int(Status.UNCERTIFIED), slack
        if failed is None:
            u, st = self._solve(q, G, b, np.array(fams, dtype=int), self.w)
            failed = (np.asarray(u, dtype=float), _uncertified(st), self.max_slack)
        return failed

    def _budget_rows(
        self, cs: dict[int, list[float]]
    ) -> tuple[list[tuple[float, float, float]], list[int], list[float]]:
        """The certified QP's rows ``(g_x, g_y, c)``: the individual rows, then the budget row of
        every edge row its share does not make vacuous in the box; their families; the budget
        rows' barrier values (their relaxation's price)."""
        rows = list(self._ind)
        fams = list(self.f_ind)
        hs: list[float] = []
        vmax = self.vmax
        for j, edge_rows in self.edges.items():
            for r, c in zip(edge_rows, cs[j], strict=True):
                if c >= budgets.contribution_bound(r.gs, vmax):
                    continue  # vacuous in the box
                rows.append((*r.gs, float(c)))
                fams.append(int(r.family))
                hs.append(float(r.h))
        return rows, fams, hs

    def _within_room(
        self,
        q: np.ndarray,
        G: np.ndarray,
        b: np.ndarray,
        hp: np.ndarray,
        room: list[tuple[float, float, float, float, float]],
        col: int,
    ) -> np.ndarray | None:
        """The relaxation (budget rows priced ``hp``) with every row in its safe set kept
        within its room, a stiffer copy of each row at the cap in column ``col`` of ``room``
        (:meth:`_room_rows`), or None when the copies cannot all hold together (or the solver
        gave nothing).

        Column 2: the caps of both corners (the partner moving within its share, or standing
        still). Where the split asks more of this robot on one row than the box leaves with
        its other rows, no command keeps every such cap, and keeping the demanding row's cap
        gave up a neighbour row for certain (the tree, dual, ``standstill: false``, lossless:
        cm:1-2 from h = 0.35 to -0.01 in one tick, 26 violating ticks). So the caller tries
        next, with the standstill cut, column 3: the caps of the corner "the partner stands
        still" alone (free of the split, and met by zero on every row more than one robot's
        hold term above its level; the corner "both move" is then not covered), and only then
        the plain relaxation."""
        Gr = np.array([r[:2] for r in room], dtype=float)
        br = np.array([r[col] for r in room], dtype=float)
        stiff = np.minimum(ROOM_PRICE * handover_price([r[4] for r in room]), ROOM_PRICE_CAP)
        price = np.concatenate([hp, stiff])
        n_ind = len(self._ind)
        x = self._priced(q, np.vstack([G, Gr]), np.concatenate([b, br]), n_ind, price)
        if x is None or (Gr @ x + br < -FEASIBILITY_TOL).any():
            return None
        return x

    def _room_rows(
        self, cs: dict[int, list[float]], split: dict[int, list[float]]
    ) -> list[tuple[float, float, float, float, float]]:
        """The relaxation's caps, one per budget row of :meth:`_budget_rows` in its safe set
        (h >= 0): ``(g_x, g_y, B, B_alone, h)``, B the largest constant this robot's row may be
        relaxed to and the row still be at or above its margin at the next tick (in its safe
        set, if it is not above its margin now), whatever part of the period each endpoint
        moves for; ``B_alone`` the bound of the corner "this robot moves alone" only
        (:func:`relaxation_bound` with no split share). A row outside (still being pulled in,
        not yet counted) has no cap: it stays the cheapest to slow down
        (:func:`edge.handover_price`).

        An uncapped relaxation acts like an LP (its L1 prices dwarf tracking): it lands on the
        speed box's corners and gave up rows with room faster than a period absorbs (the
        21-robot tree at 39 ms: cm:13-14 from h = 0.24 to -0.09 in one tick). The bound per
        row is :func:`relaxation_bound`."""
        out = []
        view, vmax = self.view, self.vmax
        for j, edge_rows in self.edges.items():
            for r, c, c2 in zip(edge_rows, cs[j], split[j], strict=True):
                if r.h < 0.0 or c >= budgets.contribution_bound(r.gs, vmax):
                    continue  # outside, or vacuous in the box (as in _budget_rows)
                cap = relaxation_bound(view, r, c2, self.standstill)
                alone = relaxation_bound(view, r, math.inf, True)
                out.append((*r.gs, max(float(c), cap), max(float(c), alone), float(r.h)))
        return out

    def _exact(self, q: np.ndarray, rows: list, fams: list) -> tuple[tuple | None, tuple | None]:
        """``((u, OK, slack), None)`` when the certified set is not empty, else ``(None,
        failed)``, where ``failed`` is the relaxed answer when it was computed on the way
        (without a speed box: PIQP decides), or None."""
        if self.vmax is not None:
            x = planar.project(float(q[0]), float(q[1]), rows, float(self.vmax))
            return ((np.array(x), int(Status.OK), 0.0), None) if x is not None else (None, None)
        if len(rows) <= SMALL:
            x = project_small(q[0], q[1], rows, self.vmax)
            if x is not None:
                return (np.array(x), int(Status.OK), 0.0), None
        G = np.array([r[:2] for r in rows], dtype=float).reshape(-1, 2)
        b = np.array([r[2] for r in rows], dtype=float)
        u, st = self._solve(q, G, b, np.array(fams, dtype=int), self.w)
        found = (np.asarray(u, dtype=float), _uncertified(st), self.max_slack)
        return (found, None) if st == Status.OK else (None, found)

    # ------------------------------------------------------------------ outbox

    def _messages(self, k: int, payload: dict[int, dict]) -> list[Message]:
        out = []
        ux, uy = self.u
        for j in self.edges:
            data = dict(payload.get(j, {}))
            if self.certify:
                data["x"] = [self.cmd[0], self.cmd[1]]  # the command applied this tick
            short = self._short.get(j)
            if short is not None and any(x > 0.0 for x in short):
                data["d"] = list(short)
            if self.view.owns(j):
                if self.certify:
                    uj = self._partner_u(j) or self._partner_fallback(j)
                    # the owner's iterate of the previous tick, like the partner's it pairs with:
                    # a robot's half is then the same point on all its edges, as owner and as
                    # partner (a newer own half next to an older one made a robot in a line
                    # of neighbours get budgets it could meet only metres away; S13b)
                    ox, oy = self._u_prev if self._started_prev else (ux, uy)
                    p = (ox, oy, float(uj[0]), float(uj[1]))
                    up = self._up_in.get(j)
                    k_other = None if up is None else _floats(up[1], "k", len(self.edges[j]))
                    stiff = None
                    if k_other is not None and min(k_other) >= 0.0:
                        stiff = (self._stiffness_of(j), k_other)
                        data["ks"] = [list(stiff[0]), list(stiff[1])]
                    props = self._props.setdefault(j, {})
                    props[k] = (p, stiff)
                    for t in [t for t in props if t < k - HISTORY]:
                        del props[t]
                    data["p"] = list(p)
            else:
                data["u"] = [ux, uy]
                held = self._props.get(j)
                if self.certify and held:
                    data["a"] = max(held)
                if self.certify:
                    data["k"] = self._stiffness_of(j)
            out.append(Message(KIND, k, 0, self.id, j, data))
        return out

    def _partner_fallback(self, j: int) -> tuple[float, float]:
        """Owner: the partner's half of a proposal before any up message (its own command)."""
        return self.u

    def begin(self, obs: Observation) -> list[Message]:  # pragma: no cover - guard
        raise TypeError(f"{type(self).__name__} runs on the pipelined schedule only: call step()")


class PipelinedAdmm(PipelinedEdge, AdmmSolver):
    """Edge-consensus ADMM on the pipelined schedule (see the module docstring)."""

    def __init__(
        self, view: RobotView, *, certify: bool = True, rho: float = 2.0, relax: float = 1.0,
        lazy: bool = True, settle_rounds: int = 1, clamp: bool = False,
        standstill: bool = True, **_: object,
    ):  # fmt: skip
        # settle_rounds and clamp belong to the lockstep closing: validated, not used here
        AdmmSolver.__init__(
            self, view, certify=certify, rho=rho, relax=relax, lazy=lazy,
            settle_rounds=settle_rounds, clamp=clamp, standstill=standstill,
        )  # fmt: skip
        self._pipe_init()
        self._a = self.relax
        self._dn_done: dict[int, int] = {}  # partner: tick of the down message last used
        self._vsent: dict[int, dict[int, tuple[float, float]]] = {}  # partner: v sent per tick

    def _forget_gone_edges(self) -> None:
        super()._forget_gone_edges()
        for d in (self.wv, self.sv, self._dn_done, self._vsent):
            for j in [j for j in d if j not in self.edges]:
                del d[j]

    def _iterate(self, k: int) -> tuple[dict[int, dict], int]:
        cold = [j for j in self.edges if j not in self.wv]
        for j in cold:
            self.wv[j], self.sv[j] = self.ur, (0.0, 0.0)
        for j in self.edges:
            if j not in cold and k - self._heard_at.get(j, k) > RESET_TICKS:
                self._reset_edge(j)
        self._prepare_slabs()
        self._res = {j: 0.0 for j in self.edges}
        if cold and len(cold) == len(self.edges) and not self._started:
            self._half_start()  # (w, s) where the half split is a fixed point of the u-step
        self._started = True
        payload: dict[int, dict] = {}
        for j in self._owned:
            got = self._owner_wstep(j)
            if got is not None:
                (wx, wy), t = got
                payload[j] = {"w": [wx, wy], "t": t}
        for j in self._others:
            self._partner_dual(j)
        mx, my, W = self._target()
        self.u = self.project(mx, my, W)  # the ADMM iterate: individual rows and box only
        for j in self._others:
            sx, sy = self.sv[j]
            v = (self.u[0] + sx, self.u[1] + sy)
            sent = self._vsent.setdefault(j, {})
            sent[k] = v
            for t in [t for t in sent if t < k - HISTORY]:
                del sent[t]
            payload[j] = {"v": [v[0], v[1]]}
        return payload, int(self.inner_status)

    def _partner_fallback(self, j: int) -> tuple[float, float]:
        return self.wv[j]

    def _reset_edge(self, j: int) -> None:
        """Restart edge j's ADMM state. Its proposals stay: the partner's choice of split
        depends only on what it holds, and the owner's hedge on what it sent."""
        self.wv[j], self.sv[j] = self.u, (0.0, 0.0)
        for d in (self._up_in, self._dn_in, self._dn_done, self._vsent):
            d.pop(j, None)

    def _owner_wstep(self, j: int) -> tuple[tuple[float, float], int] | None:
        """Owner: the w-step of edge j with the newest up value; (w_j to send, its up tick)."""
        got = self._up_in.get(j)
        vj = None if got is None else _pair(got[1], "v")
        if vj is None:
            self._res[j] = math.inf
            return None
        ux, uy = self.u
        sx, sy = self.sv[j]
        w = self._project_edge(j, (ux + sx, uy + sy, vj[0], vj[1]))
        wi = (w[0], w[1])
        fresh = got[0] == self.tick - 1
        self._res[j] = self._edge_residual(j, wi) if fresh else math.inf
        self.sv[j] = (ux + sx - wi[0], uy + sy - wi[1])
        self.wv[j] = wi
        return (w[2], w[3]), got[0]

    def _partner_dual(self, j: int) -> bool:
        """Partner: the dual step with the newest w the owner sent (False: none new)."""
        got = self._dn_in.get(j)
        if got is None or got[0] <= self._dn_done.get(j, -1):
            self._res[j] = math.inf
            return False
        self._dn_done[j] = got[0]
        wj = _pair(got[1], "w")
        t = got[1].get("t")
        v = self._vsent.get(j, {}).get(t) if isinstance(t, int) else None
        if wj is None or v is None:
            self._res[j] = math.inf
            return False
        self._res[j] = self._edge_residual(j, wj)
        self.sv[j] = (v[0] - wj[0], v[1] - wj[1])
        self.wv[j] = wj
        return True
