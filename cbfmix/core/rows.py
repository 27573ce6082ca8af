"""Stack barrier families into CBF rows ``A u + b >= 0`` (the >= form), without solving.

A row involves one robot (individual: arena, wedge, obstacle, extra agent) or two (edge: CM,
OA). It is stored in agent-block form: robot ``i`` with its 1x2 block ``gi`` and robot ``j``
(``-1`` for individual rows) with ``gj``, so ``A_r u = gi . u_i + gj . u_j`` and
``b_r = alpha (h_r - margin) - robust_r``. The robust term is nonzero for extra agents only.

Row order (the index into ``names``) is fixed per scenario: CM per edge, OA per pair, arena
(4 per robot), wedge (2 per robot), obstacle k x robot, extra agent k x robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbfmix.core import barriers as bar
from cbfmix.scenario import Scenario, Safety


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
        return Rows(
            self.index[sel], self.family[sel], self.i[sel], self.gi[sel], self.j[sel],
            self.gj[sel], self.h[sel], self.b[sel],
        )  # fmt: skip

    def lhs(self, u: np.ndarray) -> np.ndarray:
        """A u + b for a command ``u`` (N, 2): >= 0 means the row holds."""
        val = np.einsum("rk,rk->r", self.gi, u[self.i]) + self.b
        two = self.j >= 0
        if two.any():
            val[two] += np.einsum("rk,rk->r", self.gj[two], u[self.j[two]])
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

    def __init__(self, scenario: Scenario, *, margin: float | None = None):
        self.n = scenario.n
        self.safety: Safety = scenario.safety
        self.alpha = float(self.safety.alpha)
        self.margin = float(self.safety.margin if margin is None else margin)
        s = self.safety
        n = self.n
        self.cm_pairs = scenario.edges.copy() if s.cm_radius is not None else np.zeros((0, 2), int)
        if s.oa_radius is None:
            self.oa_pairs = np.zeros((0, 2), dtype=np.int64)
        elif s.oa_pairs == "all":
            self.oa_pairs = all_pairs(n)
        else:
            self.oa_pairs = scenario.edges.copy()
        self.extras = scenario.extras
        self.extra_speed = (
            np.array([e.max_speed for e in self.extras]) if self.extras else np.zeros((0, 2))
        )
        self.n_arena = 4 * n if s.arena is not None else 0
        self.n_wedge = 2 * n if s.wedge is not None else 0
        counts = [
            len(self.cm_pairs), len(self.oa_pairs), self.n_arena, self.n_wedge,
            n * len(s.obstacles), n * len(self.extras),
        ]  # fmt: skip
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.m = int(self.offsets[-1])
        self._names: list[str] | None = None
        self._families = np.repeat(np.arange(6), counts)
        self._robots = np.arange(n)
        # For pruning: only possible with a speed bound.
        self.max_speed = s.max_speed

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
            nm += [f"obstacle:{k + 1}:{i + 1}" for k in range(len(s.obstacles)) for i in range(self.n)]
            nm += [f"extra:{k + 1}:{i + 1}" for k in range(len(self.extras)) for i in range(self.n)]
            self._names = nm
        return self._names

    # ------------------------------------------------------------------ building

    def build(self, p: np.ndarray, extra_p: np.ndarray | None = None) -> Rows:
        """Every row of the scenario at positions ``p`` (N, 2) and extra agents ``extra_p`` (E, 2)."""
        return self._build(p, extra_p, self.oa_pairs, np.arange(len(self.oa_pairs)))

    def values(self, p: np.ndarray, extra_p: np.ndarray | None = None) -> np.ndarray:
        """Plain barrier values h (M,) in row order."""
        return self.build(p, extra_p).h

    def build_active(self, p: np.ndarray, extra_p: np.ndarray | None = None) -> Rows:
        """Only the rows that some command within the speed bound could make active.

        A row with ``b_r >= max_speed * (|gi|_1 + |gj|_1)`` holds for every command in the box
        ``|u_x|, |u_y| <= max_speed``, so it cannot be active and dropping it is exact. Without
        ``safety.max_speed`` every row is returned. For all-pairs collision avoidance a KD-tree
        finds the candidate pairs, so far-apart pairs are never even evaluated.
        """
        if self.max_speed is None:
            return self.build(p, extra_p)
        if self.safety.oa_pairs == "all" and len(self.oa_pairs) > 0 and self.n > 40:
            pairs, idx = self._candidate_pairs(p)
            rows = self._build(p, extra_p, pairs, idx)
        else:
            rows = self.build(p, extra_p)
        bound = self.max_speed * (np.abs(rows.gi).sum(axis=1) + np.abs(rows.gj).sum(axis=1))
        return rows.take(rows.b < bound)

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
        return pairs, idx

    def _build(
        self,
        p: np.ndarray,
        extra_p: np.ndarray | None,
        oa_pairs: np.ndarray,
        oa_idx: np.ndarray,
    ) -> Rows:
        s = self.safety
        n = self.n
        a = self.alpha
        fam, ri, gi, rj, gj, h, rob, idx = [], [], [], [], [], [], [], []

        def add(f, i, g_i, j, g_j, hv, robust, index):
            fam.append(np.full(len(hv), f, dtype=np.int64))
            ri.append(i)
            gi.append(g_i)
            rj.append(j)
            gj.append(g_j)
            h.append(hv)
            rob.append(robust)
            idx.append(index)

        if len(self.cm_pairs):
            e = self.cm_pairs
            hv, g1, g2 = bar.communication(p[e[:, 0]], p[e[:, 1]], s.cm_radius)
            add(bar.CM, e[:, 0], g1, e[:, 1], g2, hv, 0.0, self.offsets[bar.CM] + np.arange(len(e)))
        if len(oa_pairs):
            e = oa_pairs
            hv, g1, g2 = bar.collision(p[e[:, 0]], p[e[:, 1]], s.oa_radius)
            add(bar.OA, e[:, 0], g1, e[:, 1], g2, hv, 0.0, self.offsets[bar.OA] + oa_idx)
        none = np.full(n, -1, dtype=np.int64)
        zeros = np.zeros((n, 2))
        if s.arena is not None:
            A = s.arena
            hv, g = bar.arena(p, A.x_min, A.x_max, A.y_min, A.y_max)
            add(
                bar.ARENA, np.repeat(self._robots, 4), np.tile(g, (n, 1)), np.repeat(none, 4),
                np.repeat(zeros, 4, axis=0), hv.ravel(), 0.0,
                self.offsets[bar.ARENA] + np.arange(4 * n),
            )  # fmt: skip
        if s.wedge is not None:
            hv, g = bar.wedge(p, s.wedge.slope, s.wedge.offset)
            add(
                bar.WEDGE, np.repeat(self._robots, 2), np.tile(g, (n, 1)), np.repeat(none, 2),
                np.repeat(zeros, 2, axis=0), hv.ravel(), 0.0,
                self.offsets[bar.WEDGE] + np.arange(2 * n),
            )  # fmt: skip
        for k, ob in enumerate(s.obstacles):
            hv, g = bar.disk(p, ob.center, ob.radius)
            add(bar.OBSTACLE, self._robots, g, none, zeros, hv, 0.0,
                self.offsets[bar.OBSTACLE] + k * n + self._robots)  # fmt: skip
        if self.extras:
            if extra_p is None or len(extra_p) != len(self.extras):
                raise ValueError(f"need {len(self.extras)} extra-agent positions")
            for k, ex in enumerate(self.extras):
                hv, g = bar.disk(p, extra_p[k], ex.radius)
                robust = bar.extra_robust_term(p, extra_p[k], self.extra_speed[k])
                add(bar.EXTRA, self._robots, g, none, zeros, hv, robust,
                    self.offsets[bar.EXTRA] + k * n + self._robots)  # fmt: skip
        if not fam:
            return Rows.empty()
        hcat = np.concatenate(h)
        robust = np.concatenate([np.broadcast_to(r, hh.shape) for r, hh in zip(rob, h)])
        return Rows(
            index=np.concatenate(idx),
            family=np.concatenate(fam),
            i=np.concatenate(ri),
            gi=np.concatenate(gi),
            j=np.concatenate(rj),
            gj=np.concatenate(gj),
            h=hcat,
            b=a * (hcat - self.margin) - robust,
        )
