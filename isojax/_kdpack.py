"""Poisson-disk packing with k-d trees: the fallback for boxes too large for the grid.

:class:`isojax._grid.GridPacking` covers every box whose cell indices fit its
keys; beyond that, :func:`isojax.poisson_disk` keeps its samples here, one k-d
tree per radius class, and resolves a batch of darts without a Python loop over
darts (:func:`greedy`). The arithmetic (margins ``eps``, order of operations) is
the grid's, so both give the same sets.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["TreePacking", "greedy", "flatten"]


def flatten(lists) -> tuple[np.ndarray, np.ndarray]:
    """The lengths of ``lists`` and their items in one array (k-d tree ball queries)."""
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    return counts, np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))


def greedy(n: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sequential acceptance in index order on the conflict graph ``(lo < hi)`` pairs.

    Node ``j`` is accepted iff every conflicting ``i < j`` is rejected. Each round
    accepts the undecided nodes whose earlier neighbours are all rejected (at
    least the first undecided one) and rejects their later neighbours; the
    outcome is the sequential one.
    """
    state = np.zeros(n, np.int8)  # 0 undecided, 1 accepted, -1 rejected
    while lo.size:
        blocked = np.zeros(n, bool)
        blocked[hi[state[lo] != -1]] = True
        state[(state == 0) & ~blocked] = 1
        hit = hi[state[lo] == 1]
        state[hit] = -1  # hit nodes were blocked, hence undecided
        keep = (state[hi] == 0) & (state[lo] != -1)
        lo, hi = lo[keep], hi[keep]
    state[state == 0] = 1
    return state == 1


class TreePacking:
    """Accepted samples with exact conflict checks (uniform or the paper's adaptive rule).

    Radii are grouped into classes ``[r 2^c, r 2^(c+1))`` with one k-d tree per
    class: samples of one class are at least ``r 2^c`` apart, so every range
    query returns few points.
    """

    def __init__(self, r: float, lam: float, eps: float):
        self.r = r
        self.lam = lam
        self.eps = eps
        self.nclass = max(1, math.ceil(math.log2(lam) - 1e-12)) if lam > 1 else 1
        self.points = np.zeros((0, 3))
        self.radii = np.zeros(0)
        self._trees = None

    def _cls(self, radii):
        if self.nclass == 1:
            return np.zeros(radii.shape, np.int64)
        c = np.floor(np.log2(np.maximum(radii / self.r, 1.0))).astype(np.int64)
        return np.minimum(c, self.nclass - 1)

    def _upper(self, c: int) -> float:
        return self.r * self.lam if c == self.nclass - 1 else self.r * 2.0 ** (c + 1)

    def trees(self):
        """Per class: (indices into points, tree or None)."""
        if self._trees is None:
            cls = self._cls(self.radii)
            self._trees = []
            for c in range(self.nclass):
                idx = np.flatnonzero(cls == c)
                self._trees.append((idx, cKDTree(self.points[idx]) if idx.size else None))
        return self._trees

    def _pairs(self, pa, ra, pb, rb, same: bool):
        """All conflicting pairs (a, b) between point sets a and b, as index arrays."""
        out_a, out_b = [], []
        ca, cb = self._cls(ra), self._cls(rb)
        for c1 in range(self.nclass):
            i1 = np.flatnonzero(ca == c1)
            if not i1.size:
                continue
            t1 = cKDTree(pa[i1])
            for c2 in range(self.nclass):
                if same and c2 < c1:
                    continue
                i2 = np.flatnonzero(cb == c2)
                if not i2.size:
                    continue
                reach = max(self._upper(c1), self._upper(c2)) * (1 + self.eps)
                if same and c1 == c2:
                    pr = t1.query_pairs(reach, output_type="ndarray")
                    a, b = i1[pr[:, 0]], i1[pr[:, 1]]
                else:
                    m = t1.sparse_distance_matrix(cKDTree(pb[i2]), reach, output_type="ndarray")
                    a, b = i1[m["i"]], i2[m["j"]]
                d2 = np.sum((pa[a] - pb[b]) ** 2, axis=1)
                lim = np.maximum(ra[a], rb[b])
                hit = d2 < lim * lim * (1 + self.eps)
                out_a.append(a[hit])
                out_b.append(b[hit])
        if not out_a:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(out_a), np.concatenate(out_b)

    def add(self, cand: np.ndarray, crad: np.ndarray, chunk: int = 1 << 16) -> int:
        """Process darts ``cand`` (in order) as sequential dart throwing; return accepted.

        Darts are taken ``chunk`` at a time, so that the pairs among one chunk's
        darts stay few (about ``chunk**2 pi r**2 / area``) even where the disks
        are large compared with the surface.
        """
        got = 0
        for i in range(0, cand.shape[0], chunk):
            got += self._add(cand[i : i + chunk], crad[i : i + chunk])
        return got

    def _add(self, cand: np.ndarray, crad: np.ndarray) -> int:
        if not cand.shape[0]:
            return 0
        keep = np.ones(cand.shape[0], bool)
        if self.points.shape[0]:
            if self.lam == 1.0:
                # uniform: the nearest existing sample decides
                tree = self.trees()[0][1]
                reach = self.r * (1 + self.eps)
                _, j = tree.query(cand, k=1, distance_upper_bound=reach, workers=-1)
                near = j < self.points.shape[0]
                d2 = np.sum((cand[near] - self.points[j[near]]) ** 2, axis=1)
                keep[np.flatnonzero(near)[d2 < self.r * self.r * (1 + self.eps)]] = False
            else:
                a, _ = self._pairs(cand, crad, self.points, self.radii, same=False)
                keep[a] = False
        cand, crad = cand[keep], crad[keep]
        a, b = self._pairs(cand, crad, cand, crad, same=True)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        ok = greedy(cand.shape[0], lo[lo != hi], hi[lo != hi])
        if np.any(ok):
            self.points = np.concatenate([self.points, cand[ok]])
            self.radii = np.concatenate([self.radii, crad[ok]])
            self._trees = None
        return int(np.count_nonzero(ok))

    def covered_all(self, org, size, rlo) -> np.ndarray:
        """Boxes ``[org, org + size]`` that one sample covers: a sample whose farthest
        box corner is within ``max(r_q, rlo)`` (``rlo`` the box's smallest radius);
        then every point of the box conflicts with it.

        Every sample within reach is tried (with varying radii the covering one
        need not be among the nearest: a larger disk farther away may cover the
        box), grouped by radius class to bound the pairs.
        """
        out = np.zeros(org.shape[0], bool)
        if not org.shape[0] or not self.points.shape[0]:
            return out
        half = 0.5 * size * (1 + 1e-7)
        centre = org + 0.5 * size
        hd = float(np.sqrt(np.sum(half * half, axis=1)).max())
        cf = self._cls(rlo)
        for c1 in range(self.nclass):
            i1 = np.flatnonzero(cf == c1)
            if not i1.size:
                continue
            t1 = cKDTree(centre[i1])
            for c2, (idx, tree) in enumerate(self.trees()):
                if tree is None:
                    continue
                reach = max(self._upper(c1), self._upper(c2)) * (1 + self.eps) + hd
                m = t1.sparse_distance_matrix(tree, reach, output_type="ndarray")
                a, q = i1[m["i"]], idx[m["j"]]
                far = np.abs(self.points[q] - centre[a]) + half[a]
                d2 = np.einsum("ij,ij->i", far, far)
                lim = np.maximum(self.radii[q], rlo[a])
                out[a[d2 <= lim * lim * (1 - self.eps)]] = True
        return out
