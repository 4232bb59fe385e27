"""Maximal Poisson-disk sampling on trilinear isosurfaces (the paper's §5.2).

Random sequential dart throwing until nothing more fits, on the exact surface:

1. **Initial darts.** Unbiased uniform surface points from the voxel table
   (:mod:`isojax.sampling`), taken in proposal order; each is accepted iff it
   conflicts with no sample accepted before it.
2. **Gap filling** (after Ebeida et al. 2011). Fragments are dyadic sub-boxes of
   boundary voxels (a sub-box of a voxel is again a trilinear cell, with
   interpolated corner values). A fragment is dropped when it does not meet the
   surface (exact corner test: a trilinear box holds a root iff its corner values
   straddle the level) or when one disk covers it (its farthest corner is within
   the disk's radius). The rest get darts, one proposal per pick: the fragments
   of one iteration all have the same size, so a uniform fragment, a chart
   chosen in proportion to its face area and a uniform point on that face make
   an exact proposal without any region table (:func:`isojax._kernels.box_rows`).
   Then every fragment is split into 8 and tested again, until none is left, a
   fragment is as small as float64 can still place points in, or the fragments
   would exhaust memory (the rest is reported in ``info.remaining``, never
   hidden).

**Exactness.** Every dart is a uniform surface point restricted to a superset
of the still-uncovered area, and a dart is accepted iff it conflicts with no
earlier accepted sample. A batch of darts processed in proposal order is
therefore *exactly* sequential dart throwing, and the result has the
distribution of random sequential adsorption run to saturation. A batch is
resolved without a Python loop over darts: conflicts with existing samples
first, then a greedy independent set in proposal order among the survivors
(a dart is accepted iff all its earlier conflicting darts are rejected; rounds
of this rule decide the whole batch, and the result equals the sequential one).

**Conflicts.** Uniform: two samples conflict iff their distance is ``< r``, so the
returned set has minimum distance ``>= r`` and, being maximal, covers the surface
within ``r``. Adaptive (``r(x)`` in ``[r, lam r]``): the paper's rule, ``p`` and
``q`` conflict iff ``|p - q| < max(r(p), r(q))`` (a new sample may neither lie
in an existing disk nor contain an existing sample). The radius field is the
trilinear interpolant of its values at the voxel corners, so that its minimum
over a fragment is exact (a corner value), which the covering test needs.

Coordinates. The JAX proposal kernel runs in each fragment's local frame (its
origin at 0) in float32, and the host adds the origin in float64, so fragments
can shrink far below float32's resolution of world coordinates.

Host stages: conflicts and covering queries use k-d trees (scipy); uniform
gap filling splits fragments in one compiled loop (:mod:`isojax._split`,
numba), bit-identical to the numpy :func:`_split` that adaptive sampling uses.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numba
import numpy as np
from scipy.spatial import cKDTree

from . import _frame
from . import _kernels as K
from ._split import split_uniform
from .sampling import (
    DEFAULT_REGIONS,
    DEFAULT_TILES,
    _check_key,
    _check_options,
    _check_surface,
    ram_bytes,
    region_table,
)
from .surface import Isosurface

__all__ = ["poisson_disk", "coverage", "curvature_radius", "PoissonDisk", "PoissonDiskInfo"]

# Random sequential adsorption of disks with exclusion distance r saturates at
# a coverage of 0.547 of disks of radius r/2: 0.547 * 4 / pi = 0.70 points per r^2.
RSA_DENSITY = 0.70
_INITIAL_DARTS = 2.0  # initial surface darts per expected final point
_DARTS_PER_FRAGMENT = 2.0  # gap-filling proposals per fragment and iteration
_MAX_DEPTH = 34  # fragment edge >= voxel * 2**-34: float64 still resolves it 2**18 times
_BYTES_PER_POINT = 4096  # host memory per expected point (points, trees, fragments)
_EPS = 1e-9  # relative margin: conflicts at d < r (1 + eps/2); cover tests d <= r (1 - eps)
_NEIGHBOURS = 2  # samples tried per fragment by the one-disk covering test
_LANES = 1 << 15  # proposals per kernel launch


class PoissonDiskInfo(NamedTuple):
    """Counts of one Poisson-disk run (the paper's Table 1 columns, Fig. 8).

    Every dart is one of: out of its cell (``out_of_cell``, the paper's *oob*),
    rejected by the surface sampler (``rejected``, *rej1*), rejected by a
    conflict (``conflicts``, *rej2*) or accepted (``accepted``, *acc*).
    ``fragments[i]`` is the number of uncovered fragments after gap-filling
    iteration ``i`` (``fragments[0]``: after the initial darts). ``remaining``
    fragments were left at the depth cap: the set is ``maximal`` iff it is 0.
    """

    count: int
    proposals: int
    out_of_cell: int
    rejected: int
    conflicts: int
    accepted: int
    iterations: int
    fragments: tuple
    remaining: int
    maximal: bool
    radius: float
    seconds: float

    @property
    def out_of_cell_fraction(self) -> float:
        return self.out_of_cell / max(self.proposals, 1)

    @property
    def rejected_fraction(self) -> float:
        return self.rejected / max(self.proposals, 1)

    @property
    def conflict_fraction(self) -> float:
        return self.conflicts / max(self.proposals, 1)

    @property
    def accepted_fraction(self) -> float:
        return self.accepted / max(self.proposals, 1)

    @property
    def points_per_second(self) -> float:
        return self.count / max(self.seconds, 1e-12)


@dataclasses.dataclass(frozen=True, eq=False)
class PoissonDisk:
    """A Poisson-disk sample set.

    Attributes
    ----------
    points : (n, 3) float64, world coordinates
    radii : (n,) float64, each sample's radius ``r(x)`` in world units
    radius : float, the base radius ``r`` in the normalised unit (longest box edge = 1)
    lam : float, radii lie in ``[r, lam r]`` (1 for uniform sampling)
    scale : float, world length of the normalised unit
    field : (M, 8) float64 or None, the radius field (world units) at the corners
        of the surface's cells (adaptive sampling), used by :func:`coverage`
    """

    points: np.ndarray
    radii: np.ndarray
    radius: float
    lam: float
    scale: float
    field: np.ndarray | None = None

    @property
    def adaptive(self) -> bool:
        return self.field is not None

    def __len__(self) -> int:
        return int(self.points.shape[0])


# ----------------------------------------------------------------------------- conflicts


def _greedy(n: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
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


class _Packing:
    """Accepted samples with exact conflict checks (uniform or the paper's adaptive rule).

    Radii are grouped into classes ``[r 2^c, r 2^(c+1))`` with one k-d tree per
    class: samples of one class are at least ``r 2^c`` apart, so every range
    query returns few points.
    """

    def __init__(self, r: float, lam: float):
        self.r = r
        self.lam = lam
        self.nclass = max(1, math.ceil(math.log2(lam) - 1e-12)) if lam > 1 else 1
        self.points = np.zeros((0, 3))
        self.radii = np.zeros(0)
        self._trees = None
        self._ext = None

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
                reach = max(self._upper(c1), self._upper(c2)) * (1 + _EPS)
                if same and c1 == c2:
                    pr = t1.query_pairs(reach, output_type="ndarray")
                    a, b = i1[pr[:, 0]], i1[pr[:, 1]]
                else:
                    m = t1.sparse_distance_matrix(cKDTree(pb[i2]), reach, output_type="ndarray")
                    a, b = i1[m["i"]], i2[m["j"]]
                d2 = np.sum((pa[a] - pb[b]) ** 2, axis=1)
                lim = np.maximum(ra[a], rb[b])
                hit = d2 < lim * lim * (1 + _EPS)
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
                _, j = tree.query(cand, k=1, distance_upper_bound=self.r * (1 + _EPS), workers=-1)
                near = j < self.points.shape[0]
                d2 = np.sum((cand[near] - self.points[j[near]]) ** 2, axis=1)
                keep[np.flatnonzero(near)[d2 < self.r * self.r * (1 + _EPS)]] = False
            else:
                a, _ = self._pairs(cand, crad, self.points, self.radii, same=False)
                keep[a] = False
        cand, crad = cand[keep], crad[keep]
        a, b = self._pairs(cand, crad, cand, crad, same=True)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        ok = _greedy(cand.shape[0], lo[lo != hi], hi[lo != hi])
        if np.any(ok):
            self.points = np.concatenate([self.points, cand[ok]])
            self.radii = np.concatenate([self.radii, crad[ok]])
            self._trees = self._ext = None
        return int(np.count_nonzero(ok))

    def near(self, org: np.ndarray, size: np.ndarray) -> np.ndarray:
        """(F, k) indices of the samples nearest to each box centre, -1 padded (uniform)."""
        idx, tree = self.trees()[0]
        if tree is None:
            return np.full((org.shape[0], 1), -1, np.int64)
        hd = 0.5 * float(np.sqrt(np.sum(size * size, axis=1)).max()) if org.shape[0] else 0.0
        k = min(_NEIGHBOURS, idx.size)
        _, j = tree.query(org + 0.5 * size, k=k, distance_upper_bound=self.r + hd, workers=-1)
        j = j.reshape(org.shape[0], k)
        return np.where(j < idx.size, idx[np.minimum(j, idx.size - 1)], -1)

    @property
    def ext(self) -> np.ndarray:
        """The samples and, as the last row (index -1), a point at infinity."""
        if self._ext is None:
            self._ext = np.concatenate([self.points, np.full((1, 3), np.inf)])
        return self._ext

    def covered(self, org, size, nb) -> np.ndarray:
        """Boxes that one of the samples ``nb`` (F, k) covers (uniform radius).

        Box ``[org, org + size]`` is covered by sample ``q`` if its farthest corner
        from ``q`` is within ``r``: then every point of the box conflicts with
        ``q``. Only the listed samples are tried (a box that another sample would
        cover is kept: conservative, never wrong); the samples nearest to a box's
        centre are the ones to try, and children inherit their parent's list.
        """
        half = 0.5 * size * (1 + 1e-7)
        far = np.abs(self.ext[nb] - (org + 0.5 * size)[:, None, :]) + half[:, None, :]
        d2 = np.einsum("fkj,fkj->fk", far, far)
        return np.any(d2 <= self.r * self.r * (1 - _EPS), axis=1)

    def covered_all(self, org, size, rlo) -> np.ndarray:
        """Like :meth:`covered`, trying every sample within reach (the adaptive rule).

        With varying radii the covering sample need not be among the few nearest
        (a larger disk farther away may cover the box), and a box that is never
        recognised as covered would be split forever; so all pairs within reach
        are tried, grouped by radius class to bound their number.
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
                reach = max(self._upper(c1), self._upper(c2)) * (1 + _EPS) + hd
                m = t1.sparse_distance_matrix(tree, reach, output_type="ndarray")
                a, q = i1[m["i"]], idx[m["j"]]
                far = np.abs(self.points[q] - centre[a]) + half[a]
                d2 = np.einsum("ij,ij->i", far, far)
                lim = np.maximum(self.radii[q], rlo[a])
                out[a[d2 <= lim * lim * (1 - _EPS)]] = True
        return out


# ----------------------------------------------------------------------------- fragments


@dataclasses.dataclass
class _Fragments:
    """Dyadic sub-boxes of boundary voxels, float64, values relative to the level."""

    org: np.ndarray  # (F, 3) world
    size: np.ndarray  # (F, 3) world
    vals: np.ndarray  # (F, 8) F - c at the corners
    rad: np.ndarray | None  # (F, 8) radius field at the corners, or None
    depth: int
    nb: np.ndarray | None = None  # (F, k) samples that may cover it, -1 padded

    @property
    def n(self) -> int:
        return int(self.org.shape[0])

    def take(self, mask) -> _Fragments:
        return _Fragments(
            self.org[mask],
            self.size[mask],
            self.vals[mask],
            None if self.rad is None else self.rad[mask],
            self.depth,
            None if self.nb is None else self.nb[mask],
        )

    def rlo(self):
        return None if self.rad is None else self.rad.min(axis=1)


def _corner_offsets() -> np.ndarray:
    """(8, 3) 0/1 offsets of corner ``dx + 2 dy + 4 dz``."""
    i = np.arange(8)
    return np.stack([i & 1, (i >> 1) & 1, (i >> 2) & 1], axis=1).astype(np.float64)


_OFF = _corner_offsets()


def _grid27(vals: np.ndarray) -> np.ndarray:
    """(F, 8) corner values -> (F, 3, 3, 3) values at the corners of the 8 half-size boxes.

    The trilinear interpolant restricted to a sub-box is trilinear with the
    interpolated corner values; at the midpoints of a 2x2x2 block those are
    averages along each axis in turn. Axes are ``[F, z, y, x]``.
    """
    f = vals.reshape(-1, 2, 2, 2)  # [F, dz, dy, dx]
    g = np.empty((f.shape[0], 3, 3, 3))
    g[:, ::2, ::2, ::2] = f
    g[:, 1, ::2, ::2] = 0.5 * (f[:, 0] + f[:, 1])
    g[:, :, 1, ::2] = 0.5 * (g[:, :, 0, ::2] + g[:, :, 2, ::2])
    g[:, :, :, 1] = 0.5 * (g[:, :, :, 0] + g[:, :, :, 2])
    return g


def _children(g: np.ndarray, parent: np.ndarray, child: np.ndarray) -> np.ndarray:
    """(k, 8) corner values of children ``child`` (0..7) of ``parent`` from the 27-grids."""
    ex, ey, ez = child & 1, (child >> 1) & 1, (child >> 2) & 1
    out = np.empty((parent.size, 8))
    for k in range(8):
        dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
        out[:, k] = g[parent, ez + dz, ey + dy, ex + dx]
    return out


def _window(g, op):
    """op over each 2x2x2 window of the 27-grids: (F, 3, 3, 3) -> (F, 8) by child index."""
    a = op(g[:, :, :, :-1], g[:, :, :, 1:])
    a = op(a[:, :, :-1], a[:, :, 1:])
    a = op(a[:, :-1], a[:, 1:])
    return a.reshape(-1, 8)  # [F, ez, ey, ex] -> child ex + 2 ey + 4 ez


def _split(fr: _Fragments, covered=None) -> _Fragments:
    """The 8 children of every fragment that meet the surface (exact corner test).

    ``covered(org, size, nb) -> mask``, if given, drops covered children before
    their corner values are gathered (children inherit their parent's ``nb``):
    the reference for the compiled :func:`isojax._split.split_uniform`.
    """
    g = _grid27(fr.vals)
    lo, hi = _window(g, np.minimum), _window(g, np.maximum)
    keep = np.flatnonzero(((lo <= 0) & (hi >= 0) & ~((lo == 0) & (hi == 0))).ravel())
    parent, child = keep >> 3, keep & 7
    half = 0.5 * fr.size[parent]
    org = fr.org[parent] + half * _OFF[child]
    nb = None if fr.nb is None else fr.nb[parent]
    if covered is not None:
        live = ~covered(org, half, nb)
        parent, child, half, org = parent[live], child[live], half[live], org[live]
        nb = None if nb is None else nb[live]
    rad = None if fr.rad is None else _children(_grid27(fr.rad), parent, child)
    return _Fragments(org, half, _children(g, parent, child), rad, fr.depth + 1, nb)


def _trilinear(corners: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of (n, 8) corner values at local coordinates t (n, 3)."""
    t = np.clip(t, 0.0, 1.0)
    w = np.where(_OFF[None] > 0, t[:, None, :], 1.0 - t[:, None, :]).prod(axis=2)
    return np.sum(w * corners, axis=1)


# ----------------------------------------------------------------------------- darts


def _launch(table, seeds, start: int):
    slot, coin, xi, eta, u = K.draw_uniforms(
        seeds, jnp.uint32(start & 0xFFFFFFFF), jnp.uint32(start >> 32), batch=_LANES
    )
    region = K.pick_regions(table.prob, table.alias, slot, coin, log2_slots=table.log2_slots)
    row = K.gather_rows(table.cols, region)
    pts, _, codes, _ = K.evaluate_batch(
        row, region, xi, eta, u, weights=table.weights, density=None, normals=False
    )
    return codes, pts, region


def _propose(table, seeds, start: int, total: int):
    """Proposals ``start .. start + L - 1`` of a region table, ``L >= total`` a multiple
    of ``_LANES`` (one compiled shape; the next launch is queued before the host
    reads the last one).

    Returns the lane-code counts (out of cell, rejected, accepted), the accepted
    points (k, 3) float32 in the table's coordinates, their region indices, and L.
    """
    nl = max(1, -(-int(total) // _LANES))
    counts = np.zeros(3, np.int64)
    pts_l, reg_l = [], []
    pending = _launch(table, seeds, start)
    for i in range(nl):
        ahead = _launch(table, seeds, start + (i + 1) * _LANES) if i + 1 < nl else None
        codes, pts, region = pending
        codes = K.to_numpy(codes)
        idx = np.flatnonzero(codes == 2)
        counts += np.bincount(codes, minlength=3)
        pts_l.append(K.to_numpy(pts)[idx])
        reg_l.append(K.to_numpy(region)[idx])
        pending = ahead
    return counts, np.concatenate(pts_l), np.concatenate(reg_l), nl * _LANES


def _propose_boxes(fr: _Fragments, weights: str, seeds, start: int, total: float, bounds=None):
    """Face proposals on equal-size fragments (no region table; see ``K.box_rows``).

    Returns like :func:`_propose`, with region = fragment index; lanes that made
    no proposal are not counted.
    """
    n = fr.n
    log2 = max(8, math.ceil(math.log2(n)))
    cap = 1 << log2
    vals = np.zeros((cap, 8), np.float32)
    vals[:n] = fr.vals
    size = np.ones((cap, 3), np.float32)
    size[:n] = fr.size
    h = fr.size[0]
    area = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
    q = np.floor(np.cumsum(area)[:2] / area.sum() * 2.0**24) * 2.0**-24
    p = np.diff(np.concatenate([[0.0], q, [1.0]]))
    ratio = p / area
    wmax = 1.0 if weights == "continuous" else 1.0 / K._STEP_THRESHOLD
    if bounds is None:  # (tests pass others, as a negative control)
        bounds = wmax * ratio / ratio.min() * (1 + 1e-6)
    bounds = np.asarray(bounds, np.float32)
    args = (jnp.asarray(vals), jnp.asarray(size), jnp.int32(n), jnp.asarray(q, jnp.float32))
    bounds = jnp.asarray(bounds)

    def launch(at):
        slot, coin, xi, eta, u = K.draw_uniforms(
            seeds, jnp.uint32(at & 0xFFFFFFFF), jnp.uint32(at >> 32), batch=_LANES
        )
        row, region = K.box_rows(*args[:3], slot, coin, args[3], bounds, log2_slots=log2)
        pts, _, codes, _ = K.evaluate_batch(
            row, region, xi, eta, u, weights=weights, density=None, normals=False
        )
        return codes, pts, region

    nl = max(1, -(-int(total * cap / n) // _LANES))
    counts = np.zeros(3, np.int64)
    pts_l, reg_l = [], []
    pending = launch(start)
    for i in range(nl):
        ahead = launch(start + (i + 1) * _LANES) if i + 1 < nl else None
        codes, pts, region = pending
        codes, region = K.to_numpy(codes), K.to_numpy(region)
        counts += np.bincount(codes[region >= 0], minlength=3)
        idx = np.flatnonzero(codes == 2)
        pts_l.append(K.to_numpy(pts)[idx])
        reg_l.append(region[idx])
        pending = ahead
    return counts, np.concatenate(pts_l), np.concatenate(reg_l), nl * _LANES


# ----------------------------------------------------------------------------- radius fields


def _radius_field(adaptive, surf: Isosurface, r_w: float, lam: float, cells) -> np.ndarray | None:
    """(M, 8) world radii at the corners of the valid cells, clipped to [r, lam r]."""
    if adaptive is None or adaptive is False:
        return None
    if adaptive is True:
        raise TypeError(
            "adaptive=True needs the volume for curvature: pass "
            "adaptive=isojax.curvature_radius(vol, surf, radius, lam), a radius array "
            "(M, 8) or a function of world points (n, 3) -> radii (normalised unit)"
        )
    org = K.to_numpy(surf.origin)[cells].astype(np.float64)
    size = K.to_numpy(surf.size)[cells].astype(np.float64)
    if callable(adaptive):
        pts = (org[:, None, :] + size[:, None, :] * _OFF[None]).reshape(-1, 3)
        vals = np.asarray(adaptive(_frame.to_world(_frame.of(surf), pts)), dtype=np.float64)
        if vals.shape not in ((pts.shape[0],), (pts.shape[0], 1)):
            raise ValueError(
                f"the radius function returned shape {vals.shape} for {pts.shape[0]} points; "
                "it must return one radius per point"
            )
        vals = vals.reshape(-1, 8)
    else:
        vals = np.asarray(adaptive, dtype=np.float64)
        if vals.shape != (surf.num_cells, 8):
            raise ValueError(
                f"a radius array must have shape (M, 8) = ({surf.num_cells}, 8), one value per "
                f"corner of each cell of the surface table; got {vals.shape}"
            )
        vals = vals[cells]
    if not np.all(np.isfinite(vals)):
        raise ValueError("the radius field has NaN or infinite values on the surface's cells")
    if np.any(vals <= 0):
        raise ValueError("the radius field must be positive")
    return np.clip(vals * surf.scale, r_w, lam * r_w)


def _vertex_curvature(vol, surf: Isosurface):
    """Max |principal curvature| (world units) at the unique grid vertices of the cells.

    Returns ``kappa`` (V,), ``ok`` (V,) (nonzero gradient), ``inv`` (M * 8,)
    mapping each cell corner to its vertex, and the vertices' sorted linear grid indices (V,).
    """
    values = np.asarray(vol.values)
    sp = np.asarray(vol.spacing, np.float64)
    shape = np.array(values.shape)
    org = K.to_numpy(surf.origin).astype(np.float64)
    ijk0 = np.rint((org - np.asarray(vol.origin, np.float64)) / sp).astype(np.int64)
    ijk = (ijk0[:, None, :] + _OFF[None].astype(np.int64)).reshape(-1, 3)
    if np.any(ijk < 0) or np.any(ijk >= shape):
        raise ValueError("the surface table does not belong to this volume (cells outside it)")
    lin = np.ravel_multi_index(ijk.T, values.shape)
    uniq, inv = np.unique(lin, return_inverse=True)
    p = np.stack(np.unravel_index(uniq, values.shape), axis=1)

    def at(d):
        q = np.clip(p + np.asarray(d), 0, shape - 1)
        return values[q[:, 0], q[:, 1], q[:, 2]].astype(np.float64)

    f0 = at((0, 0, 0))
    e = np.eye(3, dtype=np.int64)
    g = np.stack([(at(e[a]) - at(-e[a])) / (2 * sp[a]) for a in range(3)], axis=1)
    h = np.empty((p.shape[0], 3, 3))
    for a in range(3):
        h[:, a, a] = (at(e[a]) - 2 * f0 + at(-e[a])) / sp[a] ** 2
        for b in range(a + 1, 3):
            v = at(e[a] + e[b]) - at(e[a] - e[b]) - at(e[b] - e[a]) + at(-e[a] - e[b])
            h[:, a, b] = h[:, b, a] = v / (4 * sp[a] * sp[b])
    gn = np.linalg.norm(g, axis=1)
    ok = gn > 0
    n = np.where(ok[:, None], g / np.where(ok, gn, 1.0)[:, None], 0.0)
    proj = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    s = proj @ h @ proj
    kappa = np.where(ok, np.abs(np.linalg.eigvalsh(s)).max(axis=1) / np.where(ok, gn, 1.0), 0.0)
    return kappa, ok, inv, uniq


def curvature_radius(
    vol,
    surf: Isosurface,
    radius: float,
    lam: float = 8.0,
    *,
    quantile: float = 0.95,
    grade: float | None = None,
) -> np.ndarray:
    """Curvature-driven radius field for adaptive sampling, (M, 8) in the normalised unit.

    At each grid vertex of the surface's cells the maximal principal curvature
    ``kappa`` of the level set through it is computed from central differences
    of the volume (gradient ``g`` and Hessian ``H``: the eigenvalues of
    ``P H P / |g|`` with ``P = I - n n^T``). The radius is ``r * kappa_q / kappa``
    clipped to ``[r, lam r]``, where ``kappa_q`` is the ``quantile`` of
    ``kappa`` over those vertices: the most curved ``1 - quantile`` get ``r``,
    flatter parts up to ``lam r``. Pass it as ``poisson_disk(..., adaptive=...)``.

    ``grade`` (optional, > 0) limits how fast the radius may grow: the field is
    lowered to the largest one with ``r(x) <= r(y) + grade * |x - y|`` between
    neighbouring grid vertices (a size-field gradation, as in mesh generation).
    Curvature from noisy CT changes abruptly; a graded field keeps neighbouring
    disks of similar size, which is what keeps the restricted Delaunay
    triangles' angles away from 0 (e.g. ``grade=0.2``).

    >>> import isojax
    >>> vol = isojax.examples.torus(32)
    >>> surf = isojax.isosurface(vol, 0.0)
    >>> field = isojax.curvature_radius(vol, surf, 0.05, 4.0)
    >>> field.shape == (surf.num_cells, 8), bool((field >= 0.05 - 1e-9).all())
    (True, True)
    """
    r, lam = _check_radius(radius), _check_lam(lam)
    if not 0 < quantile <= 1:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    kappa, ok, inv, uniq = _vertex_curvature(vol, surf)
    kappa = kappa * vol.scale  # per normalised unit
    kq = float(np.quantile(kappa[ok], quantile)) if np.any(ok) else 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        rad = np.where(kappa > 0, r * kq / kappa, lam * r)
    rad = np.clip(np.nan_to_num(rad, nan=lam * r, posinf=lam * r), r, lam * r)
    if grade is not None:
        grade = float(grade)
        if not (math.isfinite(grade) and grade > 0):
            raise ValueError(
                f"grade must be a positive number (radius growth per unit), got {grade}"
            )
        rad = _graded(rad, uniq, vol, grade)
    return rad[inv].reshape(-1, 8)


def _graded(rad, lin, vol, grade):
    """Lower ``rad`` (at grid vertices ``lin``, sorted) until ``r_i <= r_j + grade d_ij``
    for every pair of 26-neighbours in the set (d in the normalised unit): the largest
    such field below ``rad`` (a shortest-path problem; Gauss-Seidel sweeps, forward and
    backward, in numba, until nothing changes)."""
    shape = np.asarray(vol.values.shape)
    sp = np.asarray(vol.spacing, np.float64) / vol.scale
    ijk = np.stack(np.unravel_index(lin, tuple(shape)), axis=1)
    src, dst, step = [], [], []
    for d in itertools.product((-1, 0, 1), repeat=3):
        if d == (0, 0, 0):
            continue
        q = ijk + np.asarray(d)
        inb = np.all((q >= 0) & (q < shape), axis=1)
        ql = np.ravel_multi_index(tuple(np.clip(q, 0, shape - 1).T), tuple(shape))
        j = np.minimum(np.searchsorted(lin, ql), lin.size - 1)
        hit = inb & (lin[j] == ql)
        src.append(np.flatnonzero(hit))
        dst.append(j[hit])
        step.append(np.full(int(hit.sum()), grade * float(np.linalg.norm(np.asarray(d) * sp))))
    src, dst, step = np.concatenate(src), np.concatenate(dst), np.concatenate(step)
    order = np.argsort(src, kind="stable")
    return _relax(np.array(rad, np.float64), src[order], dst[order], step[order])


@numba.njit(cache=True, nogil=True)
def _relax(rad, src, dst, step):
    n = src.size
    changed = True
    while changed:
        changed = False
        for k in range(n):  # forward
            v = rad[dst[k]] + step[k]
            if v < rad[src[k]]:
                rad[src[k]] = v
                changed = True
        for k in range(n - 1, -1, -1):  # backward
            v = rad[dst[k]] + step[k]
            if v < rad[src[k]]:
                rad[src[k]] = v
                changed = True
    return rad


# ----------------------------------------------------------------------------- public API


def _check_radius(radius) -> float:
    if isinstance(radius, bool):
        raise TypeError(f"radius must be a positive number, got {radius!r}")
    try:
        r = float(radius)
    except (TypeError, ValueError) as e:
        raise TypeError(f"radius must be a positive number, got {radius!r}") from e
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"radius must be a positive finite number (normalised unit), got {r}")
    return r


def _check_lam(lam) -> float:
    try:
        lam = float(lam)
    except (TypeError, ValueError) as e:
        raise TypeError(f"lam must be a number >= 1, got {lam!r}") from e
    if not (math.isfinite(lam) and lam >= 1):
        raise ValueError(f"lam must be a finite number >= 1 (radii lie in [r, lam r]), got {lam}")
    return lam


def _area_estimate(table, seeds, counts):
    """Area from a pilot batch of the voxel table (its darts are kept, in order)."""
    c, pts, reg, lanes = _propose(table, seeds, 0, 1)
    counts += c
    area = table.mass * pts.shape[0] / lanes
    return area, (pts, reg, lanes)


def poisson_disk(
    key: jax.Array,
    surf: Isosurface,
    radius: float | None = None,
    *,
    count: int | None = None,
    adaptive=None,
    lam: float = 8.0,
    weights: str = "continuous",
    regions: str = DEFAULT_REGIONS,
    progress: Callable[[int], None] | None = None,
):
    """Maximal Poisson-disk sampling of the isosurface, uniform or adaptive.

    Parameters
    ----------
    key : jax.Array
        A PRNG key; the result is a deterministic function of it.
    surf : Isosurface
    radius : float
        The disk radius ``r`` in the normalised unit (longest bounding-box edge
        of the volume = 1, as in the paper). Samples are at least ``r`` apart
        and every surface point is within ``r`` of one.
    count : int, optional
        Instead of ``radius``: search the radius whose maximal sampling has
        ``count`` points within 1 % (at least 1 point); ``info.radius`` reports it.
    adaptive : optional
        Adaptive sampling with ``r(x)`` in ``[radius, lam * radius]``: an
        ``(M, 8)`` array of radii at the corners of the surface table's cells
        (e.g. :func:`curvature_radius`) or a function of world points
        ``(n, 3) -> (n,)`` radii (normalised unit), evaluated at those corners.
        Either way ``r(x)`` is the trilinear interpolant of the corner values.
        Conflict rule (the paper's): ``|p - q| >= max(r(p), r(q))``.
    lam : float
        Ratio of the largest to the smallest radius (adaptive only).
    weights, regions : str
        The surface sampler's options (see :func:`isojax.sample`); ``"step"`` and
        ``"face"`` reproduce the paper's Table 1 configuration.
    progress : callable, optional
        Called with the number of samples after each batch of darts.

    Returns
    -------
    pd : PoissonDisk
        ``pd.points`` (n, 3) world coordinates, ``pd.radii`` (n,) world units.
    info : PoissonDiskInfo

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32), 0.0)
    >>> pd, info = isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)
    >>> info.maximal, len(pd) > 50
    (True, True)
    """
    key = _check_key(key)
    _check_surface(surf)
    tiles = _check_options(weights, regions, DEFAULT_TILES)
    sizes = K.to_numpy(surf.size)[K.to_numpy(surf.valid)]
    if sizes.size and np.any(sizes != sizes[0]):
        raise ValueError(
            "poisson_disk needs cells of one size (a table from isojax.isosurface of a Volume); "
            "this table's cells differ in size"
        )
    if (radius is None) == (count is None):
        raise TypeError("give exactly one of radius=... or count=...")
    lam = _check_lam(lam) if adaptive is not None and adaptive is not False else 1.0
    if count is not None:
        if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
            raise ValueError(f"count must be a positive integer, got {count!r}")
        out = _count_mode(key, surf, int(count), adaptive, lam, weights, regions, tiles, progress)
        return _frame.result_to_world(_frame.of(surf), *out)
    r = _check_radius(radius)
    out = _poisson(key, surf, r, adaptive, lam, weights, regions, tiles, progress)
    return _frame.result_to_world(_frame.of(surf), *out)  # samples in scanner coordinates


def _poisson(key, surf, r, adaptive, lam, weights, regions, tiles, progress, fixed=None):
    """``fixed`` (k, 3) world points, uniform only: existing samples (of neighbouring
    chunks, :func:`isojax.scale.poisson_disk`) that darts must not conflict with
    and that cover fragments; they are not returned."""
    t0 = time.perf_counter()
    r_w = r * surf.scale
    valid = K.to_numpy(surf.valid)
    cells = np.flatnonzero(valid)
    field = _radius_field(adaptive, surf, r_w, lam, cells)
    if field is None:
        lam = 1.0
    seeds = K.seeds_from_key(jax.random.fold_in(key, 0x9D5))
    table = region_table(surf, weights=weights, regions=regions, tiles=tiles)
    # region -> row of `cells` (the valid cells, in order)
    cell_of_region = np.searchsorted(cells, table.cell)
    counts = np.zeros(3, np.int64)
    area, pilot = _area_estimate(table, seeds, counts)
    # in the flat limit the adaptive count is at most the uniform one
    expect = RSA_DENSITY * area / (r_w * r_w)
    if expect * _BYTES_PER_POINT > 0.5 * ram_bytes():
        raise ValueError(
            f"radius={r:g} would give about {expect:.3g} points on this surface (area "
            f"{area / surf.scale**2:.3g} in normalised units), needing about "
            f"{expect * _BYTES_PER_POINT / 2**30:.1f} GiB: choose a larger radius"
        )
    pack = _Packing(r_w, lam)
    if fixed is not None and len(fixed) and field is None:
        pack.points = np.asarray(fixed, np.float64).reshape(-1, 3)
        pack.radii = np.full(pack.points.shape[0], r_w)
    nfixed = pack.points.shape[0]
    chunk = int(min(1 << 16, max(64, 2 * expect)))
    ssize = K.to_numpy(surf.size).astype(np.float64)
    sorg = K.to_numpy(surf.origin).astype(np.float64)

    def radii_of(pts, rows, frag_org=None, frag_size=None, frag_rad=None):
        if field is None:
            return np.full(pts.shape[0], r_w)
        if frag_rad is None:
            c = cell_of_region[rows]
            t = (pts - sorg[cells[c]]) / ssize[cells[c]]
            return np.clip(_trilinear(field[c], t), r_w, lam * r_w)
        return np.clip(_trilinear(frag_rad[rows], pts / frag_size[rows]), r_w, lam * r_w)

    conflicts = 0

    def add(pts, rad):
        nonlocal conflicts
        got = pack.add(pts, rad, chunk)
        conflicts += pts.shape[0] - got
        if progress is not None:
            progress(pack.points.shape[0])

    # 1. initial darts: unbiased surface points from the voxel table, in proposal order
    target = max(64.0, _INITIAL_DARTS * expect)
    pts, reg, start = pilot
    acc_rate = max(pts.shape[0], 1) / start
    darts = pts.shape[0]
    add(pts.astype(np.float64), radii_of(pts.astype(np.float64), reg))
    while darts < target:
        c, pts, reg, lanes = _propose(table, seeds, start, min(expect, target - darts) / acc_rate)
        counts += c
        start += lanes
        darts += pts.shape[0]
        pts = pts.astype(np.float64)
        add(pts, radii_of(pts, reg))

    # 2. gap filling on fragments
    fr = _Fragments(
        sorg[cells],
        ssize[cells],
        K.to_numpy(surf.corners)[cells].astype(np.float64) - float(surf.level),
        field,
        0,
    )
    # start at the depth where one disk can cover a fragment
    diag = float(np.sqrt(np.sum(ssize[cells[0]] ** 2))) if cells.size else 0.0
    depth0 = max(0, math.ceil(math.log2(max(diag / r_w, 1.0))))

    def prune(fr):
        """Drop the fragments one disk covers (uniform: look up their samples anew)."""
        if field is not None:
            return fr.take(~pack.covered_all(fr.org, fr.size, fr.rlo()))
        fr = dataclasses.replace(fr, nb=pack.near(fr.org, fr.size))
        return fr.take(~pack.covered(fr.org, fr.size, fr.nb))

    def split(fr):
        """Children that meet the surface and are not covered."""
        if field is not None:
            return prune(_split(fr))
        lim = r_w * r_w * (1 - _EPS)
        vals, org, size, nb, _ = split_uniform(fr.vals, fr.org, fr.size, fr.nb, pack.ext, lim)
        return _Fragments(org, size, vals, None, fr.depth + 1, nb)

    fr = prune(fr)
    while fr.n and fr.depth < depth0:
        # fresh nearest samples per level: a voxel's are poor ones for its far sub-boxes
        fr = prune(split(fr))
    history = [fr.n]
    iterations = 0
    max_fragments = max(1 << 22, int(256 * expect))  # bounds host memory: report, don't thrash
    while fr.n and fr.depth < _MAX_DEPTH and fr.n <= max_fragments:
        iterations += 1
        c, pts, frag, lanes = _propose_boxes(fr, weights, seeds, start, _DARTS_PER_FRAGMENT * fr.n)
        counts += c
        start += lanes
        world = fr.org[frag] + pts.astype(np.float64)
        add(world, radii_of(pts.astype(np.float64), frag, fr.org, fr.size, fr.rad))
        fr = prune(fr)
        if not fr.n:
            history.append(0)
            break
        fr = split(fr)
        history.append(fr.n)
    n = pack.points.shape[0] - nfixed
    info = PoissonDiskInfo(
        count=n,
        proposals=int(counts.sum()),
        out_of_cell=int(counts[0]),
        rejected=int(counts[1]),
        conflicts=int(conflicts),
        accepted=n,
        iterations=iterations,
        fragments=tuple(history),
        remaining=int(fr.n),
        maximal=fr.n == 0,
        radius=r,
        seconds=time.perf_counter() - t0,
    )
    full_field = None
    if field is not None:
        full_field = np.zeros((surf.num_cells, 8))
        full_field[cells] = field
    pd = PoissonDisk(pack.points[nfixed:], pack.radii[nfixed:], r, lam, surf.scale, full_field)
    return pd, info


def _count_mode(key, surf, count, adaptive, lam, weights, regions, tiles, progress):
    """Search the radius whose maximal sampling has ``count`` points within 1 %."""
    t0 = time.perf_counter()
    tol = max(1, math.ceil(0.01 * count))
    table = region_table(surf, weights=weights, regions=regions, tiles=tiles)
    seeds = K.seeds_from_key(jax.random.fold_in(key, 0xC0))
    area, _ = _area_estimate(table, seeds, np.zeros(3, np.int64))
    r = math.sqrt(RSA_DENSITY * area / count) / surf.scale
    lo = hi = None  # radii known to give too many / too few points
    best = None
    for _ in range(16):
        pd, info = _poisson(key, surf, r, adaptive, lam, weights, regions, tiles, progress)
        n = info.count
        if best is None or abs(n - count) < abs(best[1].count - count):
            best = (pd, info)
        if abs(n - count) <= tol:
            break
        if n > count:
            lo = r if lo is None else max(lo, r)
        else:
            hi = r if hi is None else min(hi, r)
        r_new = r * math.sqrt(n / count)  # count ~ r^-2
        if lo is not None and hi is not None and not lo < r_new < hi:
            r_new = math.sqrt(lo * hi)
        r = r_new
    pd, info = best
    return pd, info._replace(seconds=time.perf_counter() - t0)


def coverage(key: jax.Array, pd: PoissonDisk, surf: Isosurface, n: int = 1_000_000):
    """How well ``pd`` covers the surface, from ``n`` unbiased surface points.

    Returns a :class:`Coverage`: ``distance``, the largest distance (world units)
    from a test point to its nearest sample, and ``ratio``, the largest
    ``min_q |x - q| / max(r(x), r(q))`` (uniform: ``distance / r``). A maximal
    sampling has ``ratio <= 1``: no test point could be added without a conflict.
    ``ratio_own`` is the largest ``distance / r(x)`` (equal to ``ratio`` for
    uniform sampling; for adaptive sampling under the paper's rule a point may be
    covered by a larger neighbouring disk, so it can exceed 1 where ``r`` varies).

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32), 0.0)
    >>> pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)
    >>> isojax.coverage(jax.random.key(1), pd, surf, n=100_000).ratio <= 1.0
    True
    """
    key = _check_key(key)
    _check_surface(surf)
    if not isinstance(pd, PoissonDisk):
        raise TypeError(f"expected a PoissonDisk from isojax.poisson_disk, got {type(pd).__name__}")
    if not len(pd):
        raise ValueError("the Poisson-disk set is empty")
    table = region_table(surf)
    seeds = K.seeds_from_key(key)
    pts_l, reg_l, got, start = [], [], 0, 0
    while got < n:
        _, pts, reg, lanes = _propose(table, seeds, start, min(1.5 * (n - got), 1 << 21))
        start += lanes
        pts_l.append(pts.astype(np.float64))
        reg_l.append(reg)
        got += pts.shape[0]
    x = np.concatenate(pts_l)[:n]
    reg = np.concatenate(reg_l)[:n]
    tree = cKDTree(_frame.from_world(_frame.of(surf), pd.points))  # x is in the aligned frame
    d, j = tree.query(x, k=1, workers=-1)
    if pd.field is None:
        rx = np.full(n, pd.radius * pd.scale)
        ratio = d / rx
    else:
        c = table.cell[reg]
        org = K.to_numpy(surf.origin)[c].astype(np.float64)
        size = K.to_numpy(surf.size)[c].astype(np.float64)
        rx = _trilinear(pd.field[c], (x - org) / size)
        # the conflict rule: covered by q iff |x - q| < max(r(x), r(q)); try the
        # nearest few samples of each radius class (an upper bound of the ratio)
        ratio = d / np.maximum(rx, pd.radii[j])
        k = min(16, len(pd))
        dk, jk = tree.query(x, k=k, workers=-1)
        dk, jk = dk.reshape(n, k), jk.reshape(n, k)
        ratio = np.minimum(ratio, np.min(dk / np.maximum(rx[:, None], pd.radii[jk]), axis=1))
        # large disks farther than the k nearest samples
        big = pd.radii > np.median(pd.radii)
        if np.any(big) and np.any(ratio > 1):
            bad = np.flatnonzero(ratio > 1)
            bt = cKDTree(pd.points[big])
            db, jb = bt.query(x[bad], k=min(16, int(big.sum())))
            db, jb = db.reshape(bad.size, -1), jb.reshape(bad.size, -1)
            rb = pd.radii[big][jb]
            ratio[bad] = np.minimum(ratio[bad], np.min(db / np.maximum(rx[bad, None], rb), axis=1))
    worst = int(np.argmax(ratio))
    return Coverage(
        distance=float(d.max()),
        ratio=float(ratio.max()),
        ratio_own=float(np.max(d / rx)),
        points=int(n),
        worst=x[worst],
    )


class Coverage(NamedTuple):
    """Result of :func:`coverage` (see there); ``worst`` is the least covered test point."""

    distance: float
    ratio: float
    ratio_own: float
    points: int
    worst: np.ndarray
