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
   the disk's radius), or, for uniform radii, two disks together (exact:
   :func:`isojax._grid._pair_covers`). The rest get darts, one proposal per
   pick: the fragments of one iteration all have the same size, so a uniform
   fragment, a chart chosen in proportion to its face area and a uniform point
   on that face make an exact proposal without any region table
   (:func:`isojax._kernels.box_rows`).
   Then every fragment is split into 8 and tested again, until none is left, a
   fragment is as small as float64 can still place points in, or the fragments
   would exhaust memory (the rest is reported in ``info.remaining``, never
   hidden).

**Exactness.** Every dart is a uniform surface point restricted to a superset
of the still-uncovered area, and a dart is accepted iff it conflicts with no
earlier accepted sample. A batch of darts processed in proposal order is
therefore *exactly* sequential dart throwing, and the result has the
distribution of random sequential adsorption run to saturation. A batch is
resolved in a compiled loop over darts (the grid), or, in the k-d tree
fallback, without a Python loop over darts: conflicts with existing samples
first, then a greedy independent set in proposal order among the survivors (a
dart is accepted iff all its earlier conflicting darts are rejected; rounds of
this rule decide the whole batch, and the result equals the sequential one).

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

Host stages: the samples live on a background grid (:mod:`isojax._grid`,
numba; one grid per radius class under the adaptive rule): darts are thrown one
by one, and the covering tests and the split run in compiled loops. Once few
fragments are left they are split on without darts while their number does not
grow (tiny gaps, each inside a few fragments), sparing dart launches. A radius too
small for the grid's 20-bit cell indices falls back to k-d trees per radius class
(:mod:`isojax._kdpack`, scipy) and the batch resolver above.
"""

from __future__ import annotations

import dataclasses
import math
import time
import weakref
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from . import _frame
from . import _kernels as K
from . import _pipeline as pipe
from ._gapfill import LANES, Fragments, box_darts, split, trilinear
from ._grid import GridPacking, radii_at, voxel_blocks
from ._info import Fractions
from ._streams import Salt, derive, seeds_from_key
from ._validate import check_key, check_lam, check_radius, check_surface, ram_bytes
from .sampling import DEFAULT_REGIONS, TableOptions, table_for
from .sizing import curvature_radius, radius_field
from .surface import Isosurface

__all__ = [
    "poisson_disk",
    "coverage",
    "curvature_radius",
    "expected_count",
    "radius_for_count",
    "PoissonDisk",
    "PoissonDiskInfo",
]

# Random sequential adsorption of disks with exclusion distance r saturates at
# a coverage of 0.547 of disks of radius r/2: 0.547 * 4 / pi = 0.70 points per r^2.
RSA_DENSITY = 0.70
_INITIAL_DARTS = 2.0  # initial surface darts per expected final point
_DARTS_PER_FRAGMENT = 2.0  # gap-filling proposals per fragment and iteration
_TAIL = 2048  # at most this many fragments: split on without darts while they do not multiply
_MAX_DEPTH = 34  # fragment edge >= voxel * 2**-34: float64 still resolves it 2**18 times
_BYTES_PER_POINT = 4096  # host memory per expected point (points, trees, fragments)
_EPS = 1e-9  # relative margin: conflicts at d < r (1 + eps/2); cover tests d <= r (1 - eps)


class _PoissonCounts(NamedTuple):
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


class PoissonDiskInfo(Fractions, _PoissonCounts):
    """Counts of one Poisson-disk run (the paper's Table 1 columns, Fig. 8).

    Every dart is one of: out of its cell (``out_of_cell``, the paper's *oob*),
    rejected by the surface sampler (``rejected``, *rej1*), rejected by a
    conflict (``conflicts``, *rej2*) or accepted (``accepted``, *acc*).
    ``fragments[i]`` is the number of uncovered fragments after gap-filling
    iteration ``i`` (``fragments[0]``: after the initial darts). ``remaining``
    fragments were left at the depth cap: the set is ``maximal`` iff it is 0.
    """

    __slots__ = ()

    @property
    def conflict_fraction(self) -> float:
        return self._fraction(self.conflicts)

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

    @property
    def radius_world(self) -> float:
        """The base radius ``r`` in world units."""
        return self.radius * self.scale

    def __len__(self) -> int:
        return int(self.points.shape[0])


# ----------------------------------------------------------------------------- fragments


def _table_darts(table, seeds, start: int, total: float):
    """Proposals ``start .. start + L - 1`` of a region table, ``L >= total`` a multiple
    of :data:`LANES` (one compiled shape).

    Returns the code counts (3,), the accepted points (k, 3) float32 in world
    coordinates, their region indices (k,), and L.
    """
    lanes = max(1, -(-int(total) // LANES)) * LANES
    prop = pipe.Proposals(pipe.TableRows.of(table), seeds, LANES, table.weights)
    pts, _, reg, counts = pipe.collect(prop, start, lanes)
    return counts, pts, reg, lanes


def _area_estimate(table, seeds):
    """Area from a pilot batch of the voxel table; its darts are returned to be kept."""
    counts, pts, reg, lanes = _table_darts(table, seeds, 0, 1)
    return table.mass * pts.shape[0] / lanes, (counts, pts, reg, lanes)


def poisson_disk(
    key: jax.Array,
    surf: Isosurface,
    radius: float | None = None,
    *,
    radius_world: float | None = None,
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
    radius_world : float, optional
        Instead of ``radius``: ``r`` in world units (the volume's, e.g. mm),
        ``radius = radius_world / surf.scale``. :func:`expected_count` and
        :func:`radius_for_count` help to choose it.
    count : int, optional
        Instead of ``radius``: search the radius whose maximal sampling has
        ``count`` points within 1 % (at least 1 point); ``info.radius`` reports it.
    adaptive : optional
        Adaptive sampling with ``r(x)`` in ``[radius, lam * radius]``: an
        ``(M, 8)`` array of radii at the corners of the surface table's cells
        (e.g. :func:`curvature_radius`) or a function of world points
        ``(n, 3) -> (n,)`` radii (normalised unit, also with ``radius_world``),
        evaluated at those corners.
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
    key = check_key(key)
    check_surface(surf)
    opts = TableOptions(weights, regions)
    if not _host_cells(surf).one_size:
        raise ValueError(
            "poisson_disk needs cells of one size (a table from isojax.isosurface of a Volume); "
            "this table's cells differ in size"
        )
    if sum(x is not None for x in (radius, radius_world, count)) != 1:
        raise TypeError(
            "give exactly one of radius=... (normalised unit), radius_world=... (world units) "
            "or count=..."
        )
    if radius_world is not None:
        radius = check_radius(radius_world, "radius_world", "world units") / surf.scale
    lam = check_lam(lam) if adaptive is not None and adaptive is not False else 1.0
    if count is not None:
        if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
            raise ValueError(f"count must be a positive integer, got {count!r}")
        out = _count_mode(key, surf, int(count), adaptive, lam, opts, progress)
        return _frame.result_to_world(_frame.of(surf), *out)
    r = check_radius(radius)
    out = _poisson(key, surf, r, adaptive, lam, opts, progress)
    return _frame.result_to_world(_frame.of(surf), *out)  # samples in scanner coordinates


class _Run:
    """The state of one Poisson-disk run: the packing, the counts, the radius field."""

    def __init__(self, surf, r, field, lam, seeds, progress, fixed):
        self.surf, self.r_w, self.field, self.seeds, self.progress = (
            surf,
            r * surf.scale,
            field,
            seeds,
            progress,
        )
        self.host = _host_cells(surf)
        self.lam = lam if field is not None else 1.0
        fixed = np.zeros((0, 3)) if fixed is None or field is not None else fixed
        fixed = np.asarray(fixed, np.float64).reshape(-1, 3)
        self.pack = _packing(self.r_w, self.lam, self.host, fixed)
        if fixed.shape[0]:
            self.pack.points = fixed
            self.pack.radii = np.full(fixed.shape[0], self.r_w)
        self.nfixed = self.pack.points.shape[0]
        self.counts = np.zeros(3, np.int64)  # out of cell, rejected, accepted by the sampler
        self.conflicts = 0
        self.start = 0  # next proposal number
        self.chunk = 1 << 16  # darts resolved at a time (set from the expected count)

    def add(self, pts: np.ndarray, rad: np.ndarray) -> None:
        """Throw darts ``pts`` (world, in proposal order) with radii ``rad``."""
        got = self.pack.add(pts, rad, self.chunk)
        self.conflicts += pts.shape[0] - got
        if self.progress is not None:
            self.progress(self.pack.points.shape[0])

    def cell_radii(self, pts: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Radii of darts in rows ``rows`` of the valid cells (world points)."""
        if self.field is None:
            return np.full(pts.shape[0], self.r_w)
        host = self.host
        return radii_at(self.field, rows, host.org, host.size, pts, self.r_w, self.lam * self.r_w)

    def fragment_radii(self, local: np.ndarray, frag: np.ndarray, fr: Fragments) -> np.ndarray:
        """Radii of darts at fragment-local points ``local`` of fragments ``frag``."""
        if fr.rad is None:
            return np.full(local.shape[0], self.r_w)
        return radii_at(fr.rad, frag, None, fr.size, local, self.r_w, self.lam * self.r_w)


class _HostCells(NamedTuple):
    """The valid cells of a surface on the host, float64 (cached per surface: read only)."""

    index: np.ndarray  # (m,) their indices in the surface's table
    org: np.ndarray  # (m, 3) world
    size: np.ndarray  # (m, 3)
    vals: np.ndarray  # (m, 8) corner values minus the level
    lo: np.ndarray | None  # (3,) the box of the cells (None without cells)
    hi: np.ndarray | None
    regions: dict  # region table -> row of the valid cells of each region
    blocks: dict  # b -> the voxels in blocks of b^3 (_grid.voxel_blocks)
    one_size: bool  # all cells have one size


_HOST: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _host_cells(surf: Isosurface) -> _HostCells:
    """The surface's valid cells as host arrays, copied from the device once per surface."""
    got = _HOST.get(surf)
    if got is None:
        index = np.flatnonzero(K.to_numpy(surf.valid))
        org = K.to_numpy(surf.origin)[index].astype(np.float64)
        size = K.to_numpy(surf.size)[index].astype(np.float64)
        vals = K.to_numpy(surf.corners)[index].astype(np.float64) - float(surf.level)
        lo = org.min(axis=0) if index.size else None
        hi = (org + size).max(axis=0) if index.size else None
        one = not index.size or bool(np.all(size == size[0]))
        got = _HOST[surf] = _HostCells(index, org, size, vals, lo, hi, {}, {}, one)
    return got


def _region_rows(host: _HostCells, table) -> np.ndarray:
    """Row of the valid cells of each region of ``table`` (tables hash by identity)."""
    if table not in host.regions:
        host.regions[table] = np.searchsorted(host.index, table.cell)
    return host.regions[table]


def _packing(r_w, lam, host: _HostCells, fixed):
    """The background grid, or (a box too large for its keys) radius-class k-d trees."""
    boxes = [] if host.lo is None else [host.lo[None], host.hi[None]]
    if boxes or fixed.shape[0]:
        pts = np.concatenate([*boxes, fixed])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if GridPacking.fits(r_w, lo, hi, lam):
            return GridPacking(r_w, _EPS, lo, hi, lam)
    from ._kdpack import TreePacking  # scipy.spatial: 0.4 s to import, rarely needed

    return TreePacking(r_w, lam, _EPS)


def _poisson(key, surf, r, adaptive, lam, opts, progress, fixed=None):
    """Poisson-disk sampling after argument checks.

    ``fixed`` (k, 3) world points, uniform only: existing samples (of neighbouring
    chunks, :func:`isojax.scale.poisson_disk`) that darts must not conflict with
    and that cover fragments; they are not returned.
    """
    t0 = time.perf_counter()
    r_w = r * surf.scale
    cells = _host_cells(surf).index
    field = radius_field(adaptive, surf, r_w, lam, cells)
    run = _Run(surf, r, field, lam, seeds_from_key(derive(key, Salt.POISSON)), progress, fixed)
    table = table_for(surf, opts)
    area, pilot = _area_estimate(table, run.seeds)
    # in the flat limit the adaptive count is at most the uniform one (the memory bound)
    expect = RSA_DENSITY * area / (r_w * r_w)
    if expect * _BYTES_PER_POINT > 0.5 * ram_bytes():
        raise ValueError(
            f"radius={r:g} would give about {expect:.3g} points on this surface (area "
            f"{area / surf.scale**2:.3g} in normalised units), needing about "
            f"{expect * _BYTES_PER_POINT / 2**30:.1f} GiB: choose a larger radius"
        )
    cell_of_region = _region_rows(run.host, table)  # region -> row of the valid cells
    _, pts, reg, _ = pilot
    pilot_rad = run.cell_radii(pts.astype(np.float64), cell_of_region[reg])
    if field is not None and pilot_rad.size:
        # the adaptive count: the same density against the local radius, the mean
        # of r(p)^-2 over the pilot's (uniform, unbiased) darts
        expect = RSA_DENSITY * area * float(np.mean(pilot_rad**-2.0))
    run.chunk = int(min(1 << 16, max(64, 2 * expect)))
    _initial_darts(run, table, cell_of_region, pilot, pilot_rad, expect)
    fr, history, iterations = _gap_fill(run, opts.weights, expect)
    n = run.pack.points.shape[0] - run.nfixed
    counts = run.counts
    info = PoissonDiskInfo(
        count=n,
        proposals=int(counts.sum()),
        out_of_cell=int(counts[0]),
        rejected=int(counts[1]),
        conflicts=int(run.conflicts),
        accepted=n,
        iterations=iterations,
        fragments=tuple(history),
        remaining=int(fr.n),
        maximal=fr.n == 0,
        radius=r,
        seconds=time.perf_counter() - t0,
    )
    full_field = field
    if field is not None and cells.size != surf.num_cells:
        full_field = np.zeros((surf.num_cells, 8))
        full_field[cells] = field
    pack = run.pack
    pd = PoissonDisk(
        pack.points[run.nfixed :], pack.radii[run.nfixed :], r, run.lam, surf.scale, full_field
    )
    return pd, info


def _initial_darts(run: _Run, table, cell_of_region, pilot, pilot_rad, expect: float) -> None:
    """Unbiased surface points from the voxel table, in proposal order, as darts
    (first the pilot's, with their radii ``pilot_rad``)."""
    target = max(64.0, _INITIAL_DARTS * expect)
    counts, pts, _, run.start = pilot
    run.counts += counts
    acc_rate = max(pts.shape[0], 1) / run.start
    darts = pts.shape[0]
    run.add(pts.astype(np.float64), pilot_rad)
    while darts < target:
        c, pts, reg, lanes = _table_darts(
            table, run.seeds, run.start, min(expect, target - darts) / acc_rate
        )
        run.counts += c
        run.start += lanes
        darts += pts.shape[0]
        pts = pts.astype(np.float64)
        run.add(pts, run.cell_radii(pts, cell_of_region[reg]))


_MAX_BLOCK = 16  # voxels per block edge at most (the voxel prune's first test)
_BLOCK_VOXELS = 1 << 16  # fewer voxels: tested one by one (blocks were no faster on headsq)
_BLOCK_ADAPTIVE = 1.5  # block edge / voxel diagonal <= this many median radii (adaptive)
_BLOCK_UNIFORM = 1.0  # ... uniform: the block's half-diagonal <= r / 2 (torus r = 0.02: -10 %)


def _prune_voxels(run: _Run, fr: Fragments) -> Fragments:
    """:func:`_prune` of the voxels; on many voxels, blocks of ``b^3`` voxels first (a
    covered block drops all its voxels at once; the same voxels are left), ``b`` the
    largest power of 2 up to ``f`` median radii of the samples so far over the voxel
    diagonal, where that is 2 or more (``f``: :data:`_BLOCK_ADAPTIVE` (timed best on
    the CT bunny: b = 4) or :data:`_BLOCK_UNIFORM`)."""
    pack = run.pack
    if not isinstance(pack, GridPacking) or fr.n < _BLOCK_VOXELS or not pack.n:
        return _prune(run, fr)
    if fr.rad is None:
        ratio = _BLOCK_UNIFORM * run.r_w  # every radius is r
    else:
        ratio = _BLOCK_ADAPTIVE * float(np.median(pack.radii))
    ratio /= float(np.sqrt(np.sum(fr.size[0] ** 2)))
    b = min(1 << max(0, math.floor(math.log2(ratio))), _MAX_BLOCK)
    if b < 2:
        return _prune(run, fr)
    if b not in run.host.blocks:
        run.host.blocks[b] = voxel_blocks(fr.org, fr.size, b)
    return pack.prune_blocks(fr, run.host.blocks[b])


def _prune(run: _Run, fr: Fragments) -> Fragments:
    """Drop the fragments one disk covers."""
    if isinstance(run.pack, GridPacking):
        return run.pack.prune(fr)
    rlo = np.full(fr.n, run.r_w) if fr.rad is None else fr.rlo()
    return fr.take(~run.pack.covered_all(fr.org, fr.size, rlo))


def _split_live(run: _Run, fr: Fragments) -> Fragments:
    """Children that meet the surface and are not covered."""
    if isinstance(run.pack, GridPacking):
        return run.pack.split(fr)
    return _prune(run, split(fr))


def _split_bare(run: _Run, fr: Fragments) -> Fragments:
    """Children that meet the surface (the corner test alone: no covering test)."""
    if isinstance(run.pack, GridPacking):
        return run.pack.split(fr)  # fragments no prune has listed
    return split(fr)


def _reprune(run: _Run, fr: Fragments) -> Fragments:
    """:func:`_prune` of children from :func:`_split_live`, where it tried only some
    samples: uniform radii on the grid, whose split tries those :meth:`GridPacking.prune`
    listed (and the prune lists them for the next split). Otherwise every sample was
    tried, and no fragment would be dropped."""
    if isinstance(run.pack, GridPacking) and fr.rad is None:
        return _prune(run, fr)
    return fr


def _gap_fill(run: _Run, weights: str, expect: float):
    """Darts into the uncovered fragments, then split them, until none is left.

    Returns the fragments left (none when maximal), the fragment counts per
    iteration (Fig. 8) and the number of iterations.
    """
    host = run.host
    fr = Fragments(host.org, host.size, host.vals, run.field, 0)
    # start at the depth where one disk can cover a fragment
    diag = float(np.sqrt(np.sum(host.size[0] ** 2))) if host.index.size else 0.0
    depth0 = max(0, math.ceil(math.log2(max(diag / run.r_w, 1.0))))
    if fr.rad is None:
        # uniform: no disk covers a fragment wider than 2 r, so split on the corner
        # test alone to depth0 - 1; there one prune lists the samples with which the
        # split tests the children at depth0 (the first depth that one disk covers
        # often), and the darts follow without a second prune
        while fr.n and fr.depth < depth0 - 1:
            fr = _split_bare(run, fr)
        fr = _prune_voxels(run, fr) if fr.depth == 0 else _prune(run, fr)
        if fr.n and fr.depth < depth0:
            fr = _split_live(run, fr)
    else:
        fr = _prune_voxels(run, fr)  # large disks cover large fragments
        while fr.n and fr.depth < depth0:
            fr = _split_live(run, fr)
    history = [fr.n]
    iterations = 0
    max_fragments = max(1 << 22, int(256 * expect))  # bounds host memory: report, don't thrash
    while fr.n and fr.depth < _MAX_DEPTH and fr.n <= max_fragments:
        iterations += 1
        bounds = pipe.box_bounds(fr.size[0], weights)
        counts, pts, frag, run.start = box_darts(
            fr, bounds, weights, run.seeds, run.start, _DARTS_PER_FRAGMENT * fr.n
        )
        run.counts += counts
        local = pts.astype(np.float64)
        run.add(fr.org[frag] + local, run.fragment_radii(local, frag, fr))
        fr = _prune(run, fr)
        if not fr.n:
            history.append(0)
            break
        fr = _split_live(run, fr)
        # Few fragments left: mostly tiny gaps, each inside a few fragments, so
        # splitting on (without darts) keeps their number about the same while
        # they shrink onto the gaps, and spares one dart launch per level.
        while 0 < fr.n <= _TAIL and fr.depth < _MAX_DEPTH:
            finer = _split_live(run, _reprune(run, fr))
            if finer.n > 2 * fr.n + 16:
                break
            fr = finer
        history.append(fr.n)
    return fr, history, iterations


def _count_mode(key, surf, count, adaptive, lam, opts, progress):
    """Search the radius whose maximal sampling has ``count`` points within 1 %."""
    t0 = time.perf_counter()
    tol = max(1, math.ceil(0.01 * count))
    table = table_for(surf, opts)
    area, _ = _area_estimate(table, seeds_from_key(derive(key, Salt.POISSON_COUNT)))
    r = math.sqrt(RSA_DENSITY * area / count) / surf.scale
    lo = hi = None  # radii known to give too many / too few points
    best = None
    for _ in range(16):
        pd, info = _poisson(key, surf, r, adaptive, lam, opts, progress)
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


def expected_count(key: jax.Array, surf: Isosurface, radius: float) -> float:
    """About how many samples a maximal uniform sampling with ``radius`` (normalised
    unit) has: the jamming density of random sequential adsorption times the area
    (from one pilot batch of unbiased darts) over ``r^2``; within a few per cent for
    radii well below the surface's feature size.

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32), 0.0)
    >>> n = isojax.expected_count(jax.random.key(0), surf, 0.05)
    >>> pd, _ = isojax.poisson_disk(jax.random.key(1), surf, radius=0.05)
    >>> 0.9 < len(pd) / n < 1.1
    True
    """
    key = check_key(key)
    check_surface(surf)
    r_w = check_radius(radius) * surf.scale
    seeds = seeds_from_key(derive(key, Salt.POISSON))
    area, _ = _area_estimate(table_for(surf, TableOptions("continuous", DEFAULT_REGIONS)), seeds)
    return RSA_DENSITY * area / (r_w * r_w)


def radius_for_count(key: jax.Array, surf: Isosurface, count: int = 10_000) -> float:
    """The radius (normalised unit) whose maximal uniform sampling has about ``count``
    samples (:func:`expected_count` inverted; ``poisson_disk(count=...)`` hits a count
    within 1 % by search). Multiply by ``surf.scale`` for world units."""
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    return math.sqrt(expected_count(key, surf, 1.0) / count)


def coverage(key: jax.Array, pd: PoissonDisk, surf: Isosurface, n: int = 1_000_000):
    """How well ``pd`` covers the surface, from ``n`` unbiased surface points.

    Returns a :class:`Coverage`: ``distance``, the largest distance (world units)
    from a test point to its nearest sample, and ``ratio``, the largest
    ``min_q |x - q| / max(r(x), r(q))`` (uniform: ``distance / r``; adaptive: the
    16 nearest samples bound it from above, and where that bound exceeds 1 every
    sample that could cover ``x`` is tried, so ``ratio <= 1`` exactly when every
    test point is covered). A maximal sampling has ``ratio <= 1``: no test point
    could be added without a conflict.
    ``ratio_own`` is the largest ``distance / r(x)`` (equal to ``ratio`` for
    uniform sampling; for adaptive sampling under the paper's rule a point may be
    covered by a larger neighbouring disk, so it can exceed 1 where ``r`` varies).

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32), 0.0)
    >>> pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)
    >>> isojax.coverage(jax.random.key(1), pd, surf, n=100_000).ratio <= 1.0
    True
    """
    key = check_key(key)
    check_surface(surf)
    if not isinstance(pd, PoissonDisk):
        raise TypeError(f"expected a PoissonDisk from isojax.poisson_disk, got {type(pd).__name__}")
    if not len(pd):
        raise ValueError("the Poisson-disk set is empty")
    table = table_for(surf, TableOptions())
    seeds = seeds_from_key(key)
    pts_l, reg_l, got, start = [], [], 0, 0
    while got < n:
        _, pts, reg, lanes = _table_darts(table, seeds, start, min(1.5 * (n - got), 1 << 21))
        start += lanes
        pts_l.append(pts.astype(np.float64))
        reg_l.append(reg)
        got += pts.shape[0]
    x = np.concatenate(pts_l)[:n]
    reg = np.concatenate(reg_l)[:n]
    from scipy.spatial import cKDTree

    from ._kdpack import flatten

    aligned = _frame.from_world(_frame.of(surf), pd.points)  # x is in the aligned frame
    tree = cKDTree(aligned)
    d, j = tree.query(x, k=1, workers=-1)
    if pd.field is None:
        rx = np.full(n, pd.radius * pd.scale)
        ratio = d / rx
    else:
        c = table.cell[reg]
        org = K.to_numpy(surf.origin)[c].astype(np.float64)
        size = K.to_numpy(surf.size)[c].astype(np.float64)
        rx = trilinear(pd.field[c], (x - org) / size)
        # the conflict rule: covered by q iff |x - q| < max(r(x), r(q)); try the
        # nearest few samples of each radius class (an upper bound of the ratio)
        ratio = d / np.maximum(rx, pd.radii[j])
        k = min(16, len(pd))
        dk, jk = tree.query(x, k=k, workers=-1)
        dk, jk = dk.reshape(n, k), jk.reshape(n, k)
        ratio = np.minimum(ratio, np.min(dk / np.maximum(rx[:, None], pd.radii[jk]), axis=1))
        # where that bound exceeds 1: every sample that could cover x, exactly (a
        # large disk may cover x from farther than the k nearest samples); worst
        # bound first, until the largest exact ratio bounds the rest
        bad = np.flatnonzero(ratio > 1)
        bad = bad[np.argsort(-ratio[bad], kind="stable")]
        rmax, top = float(pd.radii.max()), 0.0
        for at in range(0, bad.size, 4096):
            i = bad[at : at + 4096]
            if ratio[i[0]] <= top:
                break
            counts, q = flatten(tree.query_ball_point(x[i], np.maximum(rx[i], rmax), workers=-1))
            owner = np.repeat(np.arange(i.size), counts)
            dq = np.linalg.norm(aligned[q] - x[i][owner], axis=1)
            exact = np.full(i.size, np.inf)
            np.minimum.at(exact, owner, dq / np.maximum(rx[i][owner], pd.radii[q]))
            ratio[i] = np.minimum(ratio[i], exact)
            top = max(top, float(ratio[i].max()))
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
