"""Unbiased random points on trilinear isosurfaces (the paper's Algorithms 1–2).

A proposal picks a region (a rectangle of one cell's chart domain) with
probability proportional to ``area x bound``, a uniform point ``(u, v)`` in it,
solves the chart ``t = -alpha/beta`` and keeps the point if it lies in the cell
and a uniform ``U`` satisfies ``U bound < phi_t / |n_t| * density``. Each
accepted point then has density ``density(p) / W`` with respect to area, where
``W = sum(area x bound)`` over all regions, whichever cell or chart produced it:
the weights ``phi_t`` of the three charts sum to one at every point. See
docs/design.md §2 and the module docstring of :mod:`isojax._kernels`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import weakref
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _frame
from . import _kernels as K
from . import _pipeline as pipe
from ._alias import alias_table
from ._info import Fractions
from ._streams import Salt, numpy_rng, seeds_from_key
from ._validate import (
    check_density,
    check_density_values,
    check_inside,
    check_key,
    check_n,
    check_options,
    check_surface,
)
from .surface import EmptySurfaceError, Isosurface

__all__ = [
    "sample",
    "sample_with_normals",
    "sample_sharded",
    "use_all_cores",
    "SampleInfo",
    "region_table",
    "RegionTable",
    "TableOptions",
    "SampleOptions",
]

DEFAULT_REGIONS = "bbox"
DEFAULT_TILES = 3
_CHUNK_CELLS = 1 << 14
_MAX_BATCH = 1 << 24


class _SampleCounts(NamedTuple):
    proposals: int
    out_of_cell: int
    rejected: int
    accepted: int
    regions: int
    proposal_mass: float


class SampleInfo(Fractions, _SampleCounts):
    """Counts of one sampling run (the paper's Table 1 columns).

    ``proposals = out_of_cell + rejected + accepted``. In i.i.d. mode the counts
    stop at the proposal that produced the n-th point, so they do not depend on
    the batch size. ``proposal_mass`` is ``W``: the area estimate is
    ``W * accepted / proposals`` (density 1).
    """

    __slots__ = ()


@dataclasses.dataclass(frozen=True)
class TableOptions:
    """How proposal regions are made (see :func:`region_table`); hashable, checked."""

    weights: str = "continuous"
    regions: str = DEFAULT_REGIONS
    tiles: int = DEFAULT_TILES

    def __post_init__(self):
        # tiles only matter for regions="tiles": normalise, so equal tables share a cache slot
        object.__setattr__(self, "tiles", check_options(self.weights, self.regions, self.tiles))


@dataclasses.dataclass(frozen=True)
class SampleOptions:
    """The options of one :func:`sample` call (checked), as one object."""

    table: TableOptions = TableOptions()
    density: Callable | None = None
    mode: str = "iid"
    batch_size: int = 1 << 20

    def __post_init__(self):
        check_density(self.density)
        if self.mode not in ("iid", "stratified"):
            raise ValueError(f"mode must be 'iid' or 'stratified', got {self.mode!r}")
        b = self.batch_size
        if isinstance(b, bool) or not isinstance(b, int | np.integer) or b < 1:
            raise ValueError(f"batch_size must be a positive integer, got {b!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class RegionTable:
    """Proposal regions of one isosurface for one choice of weights and regions."""

    cols: tuple  # 16 arrays (R,) float32: the columns of the region rows
    weight: np.ndarray  # (R,) area x bound, world units^2
    cell: np.ndarray  # (R,) int64, the row of the cell (box) each region belongs to
    prob: jax.Array  # (2**log2_slots,) float32
    alias: jax.Array  # (2**log2_slots,) int32
    log2_slots: int
    weights: str
    regions: str
    tiles: int

    @property
    def size(self) -> int:
        """Number of regions (the columns are padded beyond it with never-drawn rows)."""
        return int(self.weight.shape[0])

    @property
    def mass(self) -> float:
        return float(self.weight.sum())


_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def region_table(
    surf: Isosurface,
    *,
    weights: str = "continuous",
    regions: str = DEFAULT_REGIONS,
    tiles: int = DEFAULT_TILES,
) -> RegionTable:
    """Proposal regions of ``surf`` (cached per surface and options).

    ``regions="face"`` proposes on whole cell faces with the global bound (the
    paper's configuration), ``"bbox"`` on the exact bounding box of each chart's
    domain and ``"tiles"`` on the ``tiles x tiles`` sub-rectangles of that box
    that can meet the surface (corner test); the last two use a per-region
    bound of the rejection density from the gradient's range over the region.
    """
    return table_for(surf, TableOptions(weights, regions, tiles))


def table_for(surf: Isosurface, opts: TableOptions) -> RegionTable:
    """:func:`region_table` with the options as one object."""
    check_surface(surf)
    cache = _TABLES.setdefault(surf, {})
    if opts not in cache:
        cache[opts] = build_table(
            K.to_numpy(surf.corners),
            K.to_numpy(surf.origin),
            K.to_numpy(surf.size),
            float(surf.level),
            K.to_numpy(surf.valid),
            opts,
        )
    return cache[opts]


def build_table(corners, origin, size, level, valid, opts: TableOptions) -> RegionTable:
    """Region table of any list of trilinear boxes (numpy arrays, as in an Isosurface).

    ``valid=None``: all rows.
    Raises :class:`EmptySurfaceError` if no region has positive mass.
    """
    m = corners.shape[0]
    if valid is None:
        valid = np.ones(m, bool)
    per_cell = 3 * opts.tiles * opts.tiles
    chunk = min(_CHUNK_CELLS, 1 << max(0, math.ceil(math.log2(max(m, 1)))))

    def take(x, fill, i0, i1):
        out = np.full((chunk,) + x.shape[1:], fill, np.float32 if x.dtype != bool else bool)
        out[: i1 - i0] = x[i0:i1]
        return K.to_device(out)

    # dispatch every chunk first (JAX runs them asynchronously), then collect
    launched = []
    for i0 in range(0, m, chunk):
        i1 = min(m, i0 + chunk)
        rows, weight, _ = K.cell_regions(
            take(corners, 0.0, i0, i1),
            take(origin, 0.0, i0, i1),
            take(size, 1.0, i0, i1),
            jnp.float32(level),
            take(valid, False, i0, i1),
            regions=opts.regions,
            tiles=opts.tiles,
            weights=opts.weights,
        )
        launched.append((i0, rows, weight))
    keep_l, weight_l = [], []
    for _, _, weight in launched:
        weight = K.to_numpy(weight).ravel()
        keep = np.flatnonzero(weight > 0)
        keep_l.append(keep)
        weight_l.append(weight[keep].astype(np.float64))
    weight = np.concatenate(weight_l) if weight_l else np.zeros(0)
    if weight.size == 0:
        raise EmptySurfaceError("no proposal region of the isosurface has positive area")
    log2 = max(1, math.ceil(math.log2(weight.size)))
    prob, alias = alias_table(weight, log2)
    # columns padded to the slot count (tables of similar size share one compiled
    # kernel), filled chunk by chunk: no full-size row array, no full-size transpose
    cols = np.zeros((K.ROW, 1 << log2), np.float32)
    at = 0
    for (_, rows, _), keep in zip(launched, keep_l, strict=True):
        cols[:, at : at + keep.size] = K.to_numpy(rows).reshape(-1, K.ROW)[keep].T
        at += keep.size
    cell = [keep // per_cell + i0 for (i0, _, _), keep in zip(launched, keep_l, strict=True)]
    return RegionTable(
        cols=tuple(K.to_device(c) for c in cols),
        weight=weight,
        cell=np.concatenate(cell).astype(np.int64),
        prob=K.to_device(prob, np.float32),
        alias=K.to_device(alias, np.int32),
        log2_slots=log2,
        weights=opts.weights,
        regions=opts.regions,
        tiles=opts.tiles,
    )


def _options(density, mode, weights, regions, tiles, batch_size) -> SampleOptions:
    return SampleOptions(TableOptions(weights, regions, tiles), density, mode, batch_size)


def sample_with_normals(
    key: jax.Array,
    surf: Isosurface,
    n: int,
    *,
    density: Callable | None = None,
    mode: str = "iid",
    weights: str = "continuous",
    regions: str = DEFAULT_REGIONS,
    tiles: int = DEFAULT_TILES,
    batch_size: int = 1 << 20,
    progress: Callable[[int], None] | None = None,
    inside: str = "auto",
):
    """Like :func:`sample`, also returning unit normals ``(n, 3)``, pointing outward.

    Outward is away from the ``inside`` side, as the faces of
    :func:`isojax.restricted_delaunay` with the same ``inside``: ``"below"``
    (``F < level`` inside, signed distances) gives the gradient direction
    ``grad F / |grad F|``, ``"above"`` (CT: the solid is bright) its opposite,
    and ``"auto"`` (default) takes the guess from the volume's border
    (``surf.inside``, :func:`isojax.inside_of`).
    """
    check_surface(surf)
    side = check_inside(inside, surf)
    frame = _frame.of(surf)
    density = _frame.world_fn(frame, density)  # user functions see scanner points
    opts = _options(density, mode, weights, regions, tiles, batch_size)
    pts, nrm, info = _sample(key, surf, n, opts, normals=True, progress=progress)
    if side == "above":  # the gradient points into the solid
        nrm = -nrm
    return _frame.to_world(frame, pts), _frame.rotate(frame, nrm), info


def sample(
    key: jax.Array,
    surf: Isosurface,
    n: int,
    *,
    density: Callable | None = None,
    mode: str = "iid",
    weights: str = "continuous",
    regions: str = DEFAULT_REGIONS,
    tiles: int = DEFAULT_TILES,
    batch_size: int = 1 << 20,
    progress: Callable[[int], None] | None = None,
):
    """Random points on the isosurface, uniform in area or following a density.

    Parameters
    ----------
    key : jax.Array
        A PRNG key, ``jax.random.key(seed)``.
    surf : Isosurface
        From :func:`isojax.isosurface`.
    n : int
        ``mode="iid"``: exactly ``n`` independent points. ``mode="stratified"``:
        ``n`` proposals spread over the regions in proportion to their proposal
        mass (randomised rounding), as in the paper's sphere experiment (with
        ``regions="face"`` and cubic voxels: the same number per cell and chart);
        about ``n * acceptance`` points come back, grouped by region. Stratified
        points are unbiased in expectation but *not* independent.
    density : callable, optional
        ``density(p) -> float in [0, 1]`` of one world point ``p`` of shape (3,),
        written with ``jax.numpy`` (it is vmapped and jitted). Points are then
        distributed with density proportional to it. Values outside [0, 1] raise
        ``ValueError``. Static, like ``weights``, ``regions`` and ``tiles``: a new
        function object compiles anew (define it once, outside a loop).
    weights : {"continuous", "step"}
        The partition of unity over the three charts. ``"continuous"`` (default)
        is ``phi_i = |n_i| / sum_j |n_j|``: the same proof as the paper's
        (Algorithm 1 only needs ``sum phi_i = 1`` and a bound on ``phi_i/|n_i|``)
        gives the bound 1 instead of sqrt(3) and weights without jumps, so more
        proposals are accepted. ``"step"`` is the paper's gamma (threshold
        1/sqrt(3)), kept to reproduce its Table 1. Both are exactly unbiased.
    regions : {"bbox", "tiles", "face"}
        Where proposals are drawn: ``"face"`` is the paper's whole cell faces,
        ``"bbox"`` (default, the fastest) the exact bounding box of each chart's
        domain (from the edge crossings), ``"tiles"`` the ``tiles x tiles``
        pieces of that box that can meet the surface (a few % more accepted,
        but 3-5x more regions to gather from). All are supersets of the
        support, so all are exact.
    tiles : int
        Tiles per side for ``regions="tiles"``.
    batch_size : int
        Proposals per kernel call; results do not depend on it.
    progress : callable, optional
        Called with the number of points so far after each batch.

    Returns
    -------
    points : (n, 3) float32 numpy array, world coordinates
    info : SampleInfo

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    >>> pts, info = isojax.sample(jax.random.key(0), surf, 1000)
    >>> pts.shape, info.accepted
    ((1000, 3), 1000)
    """
    frame = _frame.of(surf)
    density = _frame.world_fn(frame, density)  # user functions see scanner points
    opts = _options(density, mode, weights, regions, tiles, batch_size)
    pts, _, info = _sample(key, surf, n, opts, normals=False, progress=progress)
    return _frame.to_world(frame, pts), info


def _sample(key, surf, n, opts: SampleOptions, *, normals, progress=None, sharding=None):
    """Sampling after argument checks: ``(points, normals or None, info)``.

    ``sharding``: ``(lanes, replicated)`` shardings (:func:`sample_sharded`).
    """
    key = check_key(key)
    n = check_n(n)
    table = table_for(surf, opts.table)
    seeds = seeds_from_key(key)
    if opts.mode == "stratified":
        return _stratified(key, table, seeds, n, opts, progress, normals)
    batch = min(_pow2_batch(opts.batch_size), _pow2_batch(2 * n + 1024))
    draw, rows = K.draw_uniforms, pipe.TableRows.of(table)
    if sharding is not None:
        draw = _sharded_draw(sharding[0])
        rows = pipe.TableRows.of(table, sharding[1])
        seeds = jax.device_put(seeds, sharding[1])
    prop = pipe.Proposals(rows, seeds, batch, table.weights, opts.density, normals, draw)
    out = np.empty((n, 3), np.float32)
    out_n = np.empty((n, 3), np.float32) if normals else None
    counts = np.zeros(3, np.int64)
    got = 0

    def ahead() -> bool:
        # dispatch ahead unless this batch alone will very likely finish the job
        rate = max(counts[2] / max(counts.sum(), 1), 1e-3) if counts.sum() else 0.25
        return (n - got) > 0.8 * rate * batch

    for b in pipe.batches(prop, 0, ahead=ahead):
        idx, c = pipe.tally(b.codes, limit=n - got)
        pipe.take(b.points, idx, out[got : got + idx.size])
        if normals:
            pipe.take(b.normals, idx, out_n[got : got + idx.size])
        counts += c
        got += idx.size
        if progress is not None:
            progress(got)
        if got == n:
            break
        if got == 0 and b.start + batch >= 64 * batch:
            raise ValueError(
                f"no point was accepted in {b.start + batch} proposals: the density is "
                "(almost) zero on the whole surface"
            )
    return out, out_n, _info(counts, table)


def _stratified(key, table, seeds, n, opts, progress, normals):
    rng = numpy_rng(key, Salt.STRATIFIED_ROUNDING)
    q = n * table.weight / table.weight.sum()
    counts_r = np.floor(q).astype(np.int64)
    counts_r += rng.random(q.shape[0]) < (q - counts_r)
    region = np.repeat(np.arange(table.size, dtype=np.int32), counts_r)
    total = region.size
    chunk = _pow2_batch(opts.batch_size)
    pts_l, nrm_l = [], []
    counts = np.zeros(3, np.int64)
    for s in range(0, total, chunk):
        part = region[s : s + chunk]
        if part.size < chunk:
            part = np.concatenate([part, np.full(chunk - part.size, -1, np.int32)])
        xi, eta, u = K.draw_given(seeds, jnp.uint32(s & 0xFFFFFFFF), batch=chunk)
        part = K.to_device(part)
        point, normal, codes, phi = K.evaluate_batch(
            K.gather_rows(table.cols, part),
            part,
            xi,
            eta,
            u,
            weights=table.weights,
            density=opts.density,
            normals=normals,
        )
        b = pipe.Batch(s, K.to_numpy(codes), point, normal, part)
        check_density_values(phi, b.codes)
        idx, c = pipe.tally(b.codes, lanes=min(chunk, total - s))
        pts_l.append(pipe.take(b.points, idx))
        if normals:
            nrm_l.append(pipe.take(b.normals, idx))
        counts += c
        if progress is not None:
            progress(int(counts[2]))
    pts = np.concatenate(pts_l) if pts_l else np.zeros((0, 3), np.float32)
    nrm = (np.concatenate(nrm_l) if nrm_l else np.zeros((0, 3), np.float32)) if normals else None
    return pts, nrm, _info(counts, table)


def _pow2_batch(size: int) -> int:
    """The power of two >= size, clipped to [2**10, _MAX_BATCH] (few compiled shapes)."""
    return 1 << min(int(math.log2(_MAX_BATCH)), max(10, math.ceil(math.log2(size))))


def _info(counts, table) -> SampleInfo:
    return SampleInfo(
        proposals=int(counts.sum()),
        out_of_cell=int(counts[0]),
        rejected=int(counts[1]),
        accepted=int(counts[2]),
        regions=table.size,
        proposal_mass=table.mass,
    )


# ----------------------------------------------------------------------------- multi-core


def use_all_cores(count: int | None = None) -> int:
    """Ask XLA for ``count`` CPU devices (default: the cores this process may use).

    Must run before JAX initialises its backend (before the first array is
    made); raises ``RuntimeError`` afterwards. Returns the device count asked
    for. Equivalent to ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
    or ``jax.config.update("jax_num_cpu_devices", N)``. Needed only for
    :func:`sample_sharded`; XLA's own threads already use every core for one
    device (see ``docs/scale.md`` for when sharding helps).
    """
    from jax._src import xla_bridge

    if count is None:
        count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    count = int(count)
    if count < 1:
        raise ValueError(f"count must be a positive integer, got {count}")
    if xla_bridge.backends_are_initialized():
        if len(jax.devices("cpu")) == count:
            return count
        raise RuntimeError(
            "JAX has already started its CPU backend with "
            f"{len(jax.devices('cpu'))} device(s); call isojax.scale.use_all_cores() "
            "before any JAX computation (or set XLA_FLAGS="
            f"--xla_force_host_platform_device_count={count} before starting Python)"
        )
    jax.config.update("jax_num_cpu_devices", count)
    return count


def sample_sharded(
    key: jax.Array,
    surf: Isosurface,
    n: int,
    *,
    devices=None,
    density: Callable | None = None,
    weights: str = "continuous",
    regions: str = DEFAULT_REGIONS,
    tiles: int = DEFAULT_TILES,
    batch_size: int = 1 << 20,
    progress: Callable[[int], None] | None = None,
):
    """:func:`sample` (i.i.d.) with every batch's proposals split over several devices.

    ``devices`` defaults to all CPU devices (see :func:`use_all_cores`). The
    points are bit-identical to ``isojax.sample(key, surf, n, ...)`` for any
    number of devices: proposal ``j`` depends only on the key and ``j``.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.devices("cpu") if devices is None else devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    # batches are powers of two: use the largest power-of-two number of devices
    devices = devices[: 1 << (len(devices).bit_length() - 1)]
    mesh = Mesh(np.array(devices), ("lanes",))
    sharding = (NamedSharding(mesh, PartitionSpec("lanes")), NamedSharding(mesh, PartitionSpec()))
    opts = _options(density, "iid", weights, regions, tiles, batch_size)
    pts, _, info = _sample(key, surf, n, opts, normals=False, progress=progress, sharding=sharding)
    return pts, info


@functools.lru_cache(maxsize=8)
def _sharded_draw(lanes):
    """:func:`K.draw_uniforms` with its outputs split over devices (lane i: the same bits)."""
    return jax.jit(K.draw_uniforms.__wrapped__, static_argnames=("batch",), out_shardings=lanes)
