"""Stack barrier families into CBF rows ``A u + b >= 0`` (the >= form), without solving.

A row involves one robot (individual: arena, wedge, obstacle, extra agent) or two (edge: CM,
OA). It is stored in agent-block form: robot ``i`` with its 1x2 block ``gi`` and robot ``j``
(``-1`` for individual rows) with ``gj``, so ``A_r u = gi . u_i + gj . u_j`` and
``b_r = alpha (h_r - margin) - robust_r``. The robust term is nonzero for extra agents only.
With ``safety.sampled_data: exact`` (the default) the constants are those of the sampled-data
condition (:func:`barriers.sampled_data_b`, docs/safety-filter.md): alpha is capped at the
control rate, and the CM rows, the only family concave in the positions, are tightened in a
thin layer near their boundary so that every row holds after one held period; ``off`` gives
the continuous-time constants above. The gradient blocks are the same in both modes.

Row order (the index into ``names``) is fixed per scenario: CM per edge, OA per pair, arena
(4 per robot), wedge (2 per robot), obstacle k x robot, extra agent k x robot.

Implementation note (speed): the builder runs every control tick, at 50 Hz and more, so
everything that does not depend on the positions (index arrays, families, robot numbers, the
constant gradients of arena and wedge rows, per-row constants) is computed once in the
constructor, and a build fills preallocated output arrays slice by slice instead of
concatenating many small arrays. The values are the same formulas as :mod:`barriers`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.scenario import Safety, Scenario

KDTREE_MIN_ROBOTS = 400  # all-pairs OA above this many robots: candidate pairs from a KD-tree


@dataclass
class Rows:
    """A set of CBF rows (all of them, or the ones that may be active)."""

    index: np.ndarray  # (m,) position in the scenario's full row list
    family: np.ndarray  # (m,) family code (barriers.CM ...)
    i: np.ndarray  # (m,) first robot
    gi: np.ndarray  # (m, 2) its gradient block
    j: np.ndarray  # (m,) second robot, -1 for individual rows
    gj: np.ndarray  # (m, 2)
    h: np.ndarray  # (m,) plain barrier value
    b: np.ndarray  # (m,) alpha (h - margin) - robust

    @staticmethod
    def empty() -> Rows:
        e0 = np.zeros(0, dtype=np.int64)
        z2 = np.zeros((0, 2))
        return Rows(e0, e0, e0, z2, e0, z2, np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def take(self, sel: np.ndarray) -> Rows:
        """The rows selected by ``sel`` (a boolean mask or integer positions), as fresh arrays."""
        if isinstance(sel, slice):
            sel = np.arange(len(self))[sel]
        sel = np.asarray(sel)
        if sel.dtype == bool:
            sel = sel.nonzero()[0]
        elif sel.size == 0:
            sel = sel.astype(np.intp)
        return Rows(
            self.index.take(sel), self.family.take(sel), self.i.take(sel),
            self.gi.take(sel, axis=0), self.j.take(sel), self.gj.take(sel, axis=0),
            self.h.take(sel), self.b.take(sel),
        )  # fmt: skip

    def lhs(self, u: np.ndarray) -> np.ndarray:
        """A u + b for a command ``u`` (N, 2): >= 0 means the row holds."""
        ui = u.take(self.i, axis=0)
        val = ui[:, 0] * self.gi[:, 0]
        val += ui[:, 1] * self.gi[:, 1]
        val += self.b
        two = (self.j >= 0).nonzero()[0]
        if len(two):
            uj = u.take(self.j.take(two), axis=0)
            gj = self.gj.take(two, axis=0)
            val[two] += uj[:, 0] * gj[:, 0] + uj[:, 1] * gj[:, 1]
        return val

    def dense_A(self, n: int) -> np.ndarray:
        """The (m, 2n) matrix A, agent-major with x and y interleaved."""
        m = len(self)
        A = np.zeros((m, 2 * n))
        r = np.arange(m)
        A[r, 2 * self.i] = self.gi[:, 0]
        A[r, 2 * self.i + 1] = self.gi[:, 1]
        two = self.j >= 0
        A[r[two], 2 * self.j[two]] = self.gj[two, 0]
        A[r[two], 2 * self.j[two] + 1] = self.gj[two, 1]
        return A


def all_pairs(n: int) -> np.ndarray:
    iu, ju = np.triu_indices(n, k=1)
    return np.stack([iu, ju], axis=1).astype(np.int64)


class RowBuilder:
    """Builds the CBF rows of one scenario from positions; pure and reusable across ticks."""

    def __init__(
        self, scenario: Scenario, *, margin: float | None = None, reaction: float | None = None
    ):
        self.n = scenario.n
        self.safety: Safety = scenario.safety
        self.alpha = float(self.safety.alpha)
        self.margin = float(self.safety.margin if margin is None else margin)
        s = self.safety
        # Sampled-data rows (docs/safety-filter.md): alpha capped at the control rate, and the
        # bound of the CM rows' hold term (zero without a speed box: nothing to bound with).
        self.sampled_data = s.sampled_data == "exact"
        self.rate_hz = float(scenario.control.rate_hz)
        if self.sampled_data:
            self.alpha = min(self.alpha, self.rate_hz)
        self._cm_q = bar.cm_hold_bound(s.max_speed) if self.sampled_data else 0.0
        n = self.n
        self.cm_pairs = scenario.edges.copy() if s.cm_radius is not None else np.zeros((0, 2), int)
        self.cm_pairs = self.cm_pairs.astype(np.int64).reshape(-1, 2)
        if s.oa_radius is None:
            self.oa_pairs = np.zeros((0, 2), dtype=np.int64)
        elif s.oa_pairs == "all":
            self.oa_pairs = all_pairs(n)
        else:
            self.oa_pairs = scenario.edges.copy().astype(np.int64).reshape(-1, 2)
        self.extras = scenario.extras
        self.extra_speed = (
            np.array([e.max_speed for e in self.extras], dtype=float)
            if self.extras
            else np.zeros((0, 2))
        )
        # Extra-agent rows robust to a command starting up to reaction_time into its period
        # (barriers.extra_reaction_b); 0: the plain rows. ``reaction``: instead of the
        # scenario's (the centralized filter's plain rows, its first fallback).
        t = s.reaction_time if reaction is None else reaction
        self.reaction = float(t) if self.extras else 0.0
        self._extra_c = [
            bar.extra_reaction_term(s.max_speed or 0.0, v, self.reaction) for v in self.extra_speed
        ]
        self.n_arena = 4 * n if s.arena is not None else 0
        self.n_wedge = 2 * n if s.wedge is not None else 0
        counts = [
            len(self.cm_pairs), len(self.oa_pairs), self.n_arena, self.n_wedge,
            n * len(s.obstacles), n * len(self.extras),
        ]  # fmt: skip
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.m = int(self.offsets[-1])
        self._names: list[str] | None = None
        self._families = np.repeat(np.arange(6), counts).astype(np.int64)
        self._robots = np.arange(n)
        # For pruning: only possible with a speed bound.
        self.max_speed = s.max_speed
        self._use_kdtree = s.oa_pairs == "all" and len(self.oa_pairs) > 0 and n > KDTREE_MIN_ROBOTS
        self._precompute()

    def _precompute(self) -> None:
        """Everything that does not depend on the positions."""
        s, n, o = self.safety, self.n, self.offsets
        ncm = len(self.cm_pairs)
        # CM rows: h = r^2 - |d|^2, gi = -2 d ; OA rows: h = |d|^2 - r^2, gi = 2 d ; gj = -gi.
        self._cm_i, self._cm_j = self.cm_pairs[:, 0].copy(), self.cm_pairs[:, 1].copy()
        r_cm2 = 0.0 if s.cm_radius is None else s.cm_radius * s.cm_radius
        r_oa2 = 0.0 if s.oa_radius is None else s.oa_radius * s.oa_radius
        self._r_cm2, self._r_oa2 = r_cm2, r_oa2
        self._cm_sign = np.full(ncm, -1.0)
        self._cm_k = np.full(ncm, r_cm2)
        self._cm_s2 = np.full((ncm, 1), -2.0)
        pi = np.concatenate([self.cm_pairs[:, 0], self.oa_pairs[:, 0]])
        pj = np.concatenate([self.cm_pairs[:, 1], self.oa_pairs[:, 1]])
        npair = len(pi)
        self._npair = npair
        self._pair_i, self._pair_j = pi, pj
        noa = len(self.oa_pairs)
        self._pair_sign = np.concatenate([self._cm_sign, np.ones(noa)])  # h = sign |d|^2 + k
        self._pair_k = np.concatenate([self._cm_k, np.full(noa, -r_oa2)])
        self._pair_s2 = np.concatenate([self._cm_s2, np.full((noa, 1), 2.0)])  # gi = s2 d
        self._pair_s2 = np.ascontiguousarray(np.broadcast_to(self._pair_s2, (npair, 2)))
        # Linear individual rows (arena): h = c0 + g . p_i, g constant.
        robots = self._robots
        if s.arena is not None:
            A = s.arena
            self._arena_i = np.repeat(robots, 4)
            walls = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
            self._arena_g = np.tile(walls, (n, 1))
            # h (N, 4) = p[:, (x, x, y, y)] * (-1, 1, -1, 1) + (x_max, -x_min, y_max, -y_min),
            # i.e. exactly x_max - x, x - x_min, y_max - y, y - y_min.
            self._arena_cols = np.array([0, 0, 1, 1])
            self._arena_sign = np.array([-1.0, 1.0, -1.0, 1.0])
            self._arena_c0 = np.array([A.x_max, -A.x_min, A.y_max, -A.y_min])
        if s.wedge is not None:
            k = s.wedge.slope
            self._wedge_i = np.repeat(robots, 2)
            self._wedge_g = np.tile(np.array([[-k, -1.0], [-k, 1.0]]), (n, 1))
        # Fixed layout of the individual rows (everything after the pair rows).
        nind = self.m - int(o[bar.ARENA])
        self._nind = nind
        ind_i = [np.zeros(0, dtype=np.int64)]
        if s.arena is not None:
            ind_i.append(self._arena_i)
        if s.wedge is not None:
            ind_i.append(self._wedge_i)
        ind_i += [robots] * (len(s.obstacles) + len(self.extras))
        self._ind_i = np.concatenate(ind_i).astype(np.int64)
        self._ind_index = np.arange(int(o[bar.ARENA]), self.m, dtype=np.int64)
        self._ind_family = self._families[int(o[bar.ARENA]) :].copy()
        # Constant part of gi of the individual rows (arena, wedge); obstacle/extra: per call.
        self._ind_gconst = np.zeros((nind, 2))
        a0 = 0
        if s.arena is not None:
            self._ind_gconst[a0 : a0 + 4 * n] = self._arena_g
            a0 += 4 * n
        if s.wedge is not None:
            self._ind_gconst[a0 : a0 + 2 * n] = self._wedge_g
        # Full-layout constants (every row, in order).
        self._all_index = np.arange(self.m, dtype=np.int64)
        self._all_i = np.concatenate([pi, self._ind_i]).astype(np.int64)
        self._all_j = np.concatenate([pj, np.full(nind, -1, dtype=np.int64)]).astype(np.int64)
        # Pruning bound of the individual rows when all of them have constant gradients.
        self._bound_const = None
        if self.max_speed is not None and not s.obstacles and not self.extras:
            g = np.abs(self._ind_gconst)
            self._bound_const = (g[:, 0] + g[:, 1]) * self.max_speed
        self._all_ints = np.stack([self._all_index, self._families, self._all_i, self._all_j])
        self._pair_ij = np.concatenate([pi, pj]).astype(np.int64)
        # For the KD-tree path: the CM part alone.
        self._cm_index = np.arange(ncm, dtype=np.int64)

    # ------------------------------------------------------------------ naming

    @property
    def families(self) -> np.ndarray:
        return self._families

    @property
    def names(self) -> list[str]:
        if self._names is None:
            s = self.safety
            nm: list[str] = []
            nm += [f"cm:{a + 1}-{b + 1}" for a, b in self.cm_pairs]
            nm += [f"oa:{a + 1}-{b + 1}" for a, b in self.oa_pairs]
            if s.arena is not None:
                nm += [f"arena:{i + 1}:{w}" for i in range(self.n) for w in bar.ARENA_WALLS]
            if s.wedge is not None:
                nm += [f"wedge:{i + 1}:{w}" for i in range(self.n) for w in bar.WEDGE_SIDES]
            nm += [
                f"obstacle:{k + 1}:{i + 1}" for k in range(len(s.obstacles)) for i in range(self.n)
            ]
            nm += [f"extra:{k + 1}:{i + 1}" for k in range(len(self.extras)) for i in range(self.n)]
            self._names = nm
        return self._names

    # ------------------------------------------------------------------ building

    def build(self, p: np.ndarray, extra_p: np.ndarray | None = None) -> Rows:
        """Every row of the scenario at positions ``p`` (N, 2), extra agents ``extra_p`` (E, 2)."""
        p = np.asarray(p, dtype=float)
        if self.m == 0:
            self._check_extra(extra_p)
            return Rows.empty()
        gi, hb = self._values(p, extra_p, self._pair_i, self._pair_j, None)
        gj = np.zeros((len(gi), 2))
        np.negative(gi[: self._npair], out=gj[: self._npair])
        return Rows(
            self._all_index.copy(), self._families.copy(), self._all_i.copy(), gi,
            self._all_j.copy(), gj, hb[0], hb[1],
        )  # fmt: skip

    def values(self, p: np.ndarray, extra_p: np.ndarray | None = None) -> np.ndarray:
        """Plain barrier values h (M,) in row order (the same numbers as ``build(...).h``)."""
        p = np.asarray(p, dtype=float)
        if self.m == 0:
            self._check_extra(extra_p)
            return np.zeros(0)
        return self._values(p, extra_p, self._pair_i, self._pair_j, None)[1][0]

    def build_active(self, p: np.ndarray, extra_p: np.ndarray | None = None) -> Rows:
        """Only the rows that some command within the speed bound could make active.

        A row with ``b_r >= max_speed * (|gi|_1 + |gj|_1)`` holds for every command in the box
        ``|u_x|, |u_y| <= max_speed``, so it cannot be active and dropping it is exact. Without
        ``safety.max_speed`` every row is returned. For all-pairs collision avoidance above
        ``KDTREE_MIN_ROBOTS`` robots a KD-tree finds the candidate pairs, so far-apart pairs are
        never even evaluated (below, building every pair's row in one vectorised pass is faster:
        41 us against 218 us at N = 100). The rows keep the scenario's order."""
        return self._active(p, extra_p)[0]

    def _active(self, p: np.ndarray, extra_p: np.ndarray | None) -> tuple[Rows, int]:
        """:meth:`build_active` and the number of two-robot rows, which come first."""
        if self.max_speed is None:
            return self.build(p, extra_p), self._npair
        p = np.asarray(p, dtype=float)
        if self.m == 0:
            self._check_extra(extra_p)
            return Rows.empty(), 0
        if self._use_kdtree:
            pairs, idx = self._candidate_pairs(p)
            ncm = len(self.cm_pairs)
            npair = ncm + len(pairs)
            pi = np.concatenate([self._cm_i, pairs[:, 0]])
            pj = np.concatenate([self._cm_j, pairs[:, 1]])
            gi, hb = self._values(p, extra_p, pi, pj, len(pairs))
            ints = np.empty((4, npair + self._nind), dtype=np.int64)
            ints[:, npair:] = self._all_ints[:, self._npair :]
            ints[0, :ncm] = self._cm_index
            ints[0, ncm:npair] = self.offsets[bar.OA] + idx
            ints[1, :ncm] = bar.CM
            ints[1, ncm:npair] = bar.OA
            ints[2, :npair] = pi
            ints[3, :npair] = pj
        else:
            gi, hb = self._values(p, extra_p, self._pair_i, self._pair_j, None)
            npair = self._npair
            ints = self._all_ints
        # bound = max_speed * (|gi|_1 + |gj|_1); |gj|_1 = |gi|_1 on pair rows, 0 on the others.
        if self._bound_const is None:
            ag = np.abs(gi)
            l1 = ag[:, 0] + ag[:, 1]
            l1[:npair] *= 2.0
            l1 *= self.max_speed
        else:  # individual rows with constant gradients only: their bound is a constant
            l1 = np.empty(len(gi))
            ag = np.abs(gi[:npair])
            np.add(ag[:, 0], ag[:, 1], out=l1[:npair])
            l1[:npair] *= 2.0 * self.max_speed  # exact: scaling by 2 commutes
            l1[npair:] = self._bound_const
        keep = hb[1] < l1
        sel = keep.nonzero()[0]
        kp = int(np.count_nonzero(keep[:npair]))
        isel = ints.take(sel, axis=1)
        hbs = hb.take(sel, axis=1)
        gis = gi.take(sel, axis=0)
        gjs = np.zeros((len(sel), 2))
        np.negative(gis[:kp], out=gjs[:kp])
        return Rows(isel[0], isel[1], isel[2], gis, isel[3], gjs, hbs[0], hbs[1]), kp

    def _candidate_pairs(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from scipy.spatial import cKDTree

        # alpha (d^2 - r^2 - margin) >= 4 sqrt(2) vmax d  =>  row inactive; solve for d.
        a, v = self.alpha, float(self.max_speed)
        r2 = self.safety.oa_radius**2 + self.margin
        k = 4.0 * np.sqrt(2.0) * v
        d_prune = (k + np.sqrt(k * k + 4.0 * a * a * r2)) / (2.0 * a) * (1 + 1e-9) + 1e-9
        pairs = cKDTree(p).query_pairs(d_prune, output_type="ndarray").astype(np.int64)
        if len(pairs) == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
        pairs.sort(axis=1)
        n = self.n
        i, j = pairs[:, 0], pairs[:, 1]
        idx = i * n - (i * (i + 1)) // 2 + (j - i - 1)
        # Keep the rows in the scenario's order (sorted by row index), as the full build does.
        order = np.argsort(idx, kind="stable")
        return pairs[order], idx[order]

    def _check_extra(self, extra_p) -> None:
        if self.extras and (extra_p is None or len(extra_p) != len(self.extras)):
            raise ValueError(f"need {len(self.extras)} extra-agent positions")

    def _values(
        self,
        p: np.ndarray,
        extra_p: np.ndarray | None,
        pi: np.ndarray,
        pj: np.ndarray,
        n_oa_sel: int | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """gi (m, 2) and [h, b] (2, m) for the pair rows (pi, pj), then every individual row.

        On the pair rows gj = -gi (the callers fill it); on the others gj = 0.

        ``n_oa_sel`` None means the pair rows are the scenario's CM and OA rows; otherwise the
        CM rows followed by ``n_oa_sel`` OA rows (candidate pairs).
        """
        s = self.safety
        n = self.n
        self._check_extra(extra_p)
        npair = len(pi)
        m = npair + self._nind
        gi = np.empty((m, 2))
        hb = np.empty((2, m))
        h = hb[0]
        if npair:
            if n_oa_sel is None:
                sign, k, s2 = self._pair_sign, self._pair_k, self._pair_s2
            else:
                sign = np.concatenate([self._cm_sign, np.ones(n_oa_sel)])
                k = np.concatenate([self._cm_k, np.full(n_oa_sel, -self._r_oa2)])
                s2 = np.concatenate([self._cm_s2, np.full((n_oa_sel, 1), 2.0)])
            if n_oa_sel is None:
                pp = p.take(self._pair_ij, axis=0)
                d = pp[:npair]
                d -= pp[npair:]
            else:
                d = p.take(pi, axis=0)
                d -= p.take(pj, axis=0)
            hp = h[:npair]
            sq = d * d
            np.add(sq[:, 0], sq[:, 1], out=hp)  # |d|^2 (bitwise what the einsum in barriers gives)
            hp *= sign  # exact: -|d|^2 for CM, |d|^2 for OA
            hp += k  # r^2 - |d|^2 (CM), |d|^2 - r^2 (OA)
            np.multiply(d, s2, out=gi[:npair])
        if self._nind:
            hi = h[npair:]
            gii = gi[npair:]
            gii[:] = self._ind_gconst
            a0 = 0
            if s.arena is not None:
                na = 4 * n
                ha = hi[:na].reshape(n, 4)
                np.multiply(p.take(self._arena_cols, axis=1), self._arena_sign, out=ha)
                ha += self._arena_c0
                a0 = na
            if s.wedge is not None:
                hw, _ = bar.wedge(p, s.wedge.slope, s.wedge.offset)
                hi[a0 : a0 + 2 * n] = hw.ravel()
                a0 += 2 * n
            for ob in s.obstacles:
                hv, g = bar.disk(p, ob.center, ob.radius)
                hi[a0 : a0 + n] = hv
                gii[a0 : a0 + n] = g
                a0 += n
            e0 = a0
            if self.extras:
                ep = np.asarray(extra_p, dtype=float)
                for kx, ex in enumerate(self.extras):
                    hv, g = bar.disk(p, ep[kx], ex.radius)
                    hi[a0 : a0 + n] = hv
                    gii[a0 : a0 + n] = g
                    a0 += n
        b = hb[1]
        if self.margin:
            np.subtract(h, self.margin, out=b)
            b *= self.alpha
        elif self.alpha == 1.0:
            b[:] = h  # the same as 1 * (h - 0)
        else:
            np.multiply(h, self.alpha, out=b)  # the same as alpha * (h - 0)
        ncm = len(self.cm_pairs)  # the CM rows are the first pair rows on every path
        if self._cm_q and ncm:
            x = h[:ncm] - self.margin if self.margin else h[:ncm]
            b[:ncm] = bar.sampled_data_b(b[:ncm], x, self.rate_hz, self._cm_q)
        if self._nind and self.extras:
            off = npair + e0
            for kx in range(len(self.extras)):
                rob = bar.extra_robust_term(p, ep[kx], self.extra_speed[kx])
                if self.reaction:
                    b[off : off + n] = bar.extra_reaction_b(
                        h[off : off + n] - self.margin, rob, self.alpha, self.rate_hz,
                        self.reaction, self._extra_c[kx],
                    )  # fmt: skip
                else:
                    b[off : off + n] -= rob
                off += n
        return gi, hb
