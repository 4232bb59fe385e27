"""Scale out: volumes larger than memory on Dask, and every CPU core.

A :class:`ChunkedVolume` is a 3-D ``dask.array`` (from zarr, from any array, or
an analytic field evaluated chunk by chunk, never materialised) with a voxel
spacing and origin. :func:`isosurface` scans it chunk by chunk; every function
here then works on one chunk at a time, so memory is bounded by a few chunks
and the surface, never the volume:

- **Ownership.** A chunk owns the cells whose lowest corner is one of its
  voxels; it reads its voxels plus a one-voxel halo on the high side of each
  axis, so every cell of the volume belongs to exactly one chunk (no double
  counting, no gaps), and a chunk's cell table is exactly the in-memory table's
  rows for those cells.
- **Exact i.i.d. sampling across chunks** (:func:`sample`). Proposals of the
  in-memory sampler fall in chunk ``c`` with probability ``W_c / W`` (its
  proposal mass over the total), and accepted proposals are i.i.d. uniform in
  area. So: draw the number of proposals per chunk by one multinomial of ``N``
  on ``W_c / W``, run those proposals in every chunk in parallel (each chunk's
  stream derived by ``fold_in`` from the key and the chunk's index), and keep a
  uniformly random subset of size ``n`` of all accepted points, in random
  order. ``N`` is set from a pilot area so that about ``n + 6 sqrt(n)``
  points are accepted; if fewer are, another round of fresh proposals is
  added. Given the count, accepted points are i.i.d., so the random subset is
  ``n`` i.i.d. uniform points: the same distribution as :func:`isojax.sample`.
  Splitting ``n`` *points* on the proposal masses would be biased (acceptance
  differs between chunks); a test shows that it fails the chi-square test that
  this passes.
- **Area by chunk** (:func:`integrate`): the stratified estimator of
  :func:`isojax.integrate` on every chunk, values and variances summed.
- **Poisson-disk sampling by phases** (:func:`poisson_disk`): chunks wider than
  ``2 r`` are coloured by the parity of their chunk index (8 colours); chunks of
  one colour are at least one chunk apart, so they never conflict and run
  concurrently, each made maximal against the samples of earlier phases within
  ``r`` of it. Later phases only add samples, so the union is globally maximal
  with minimum distance ``r``.

Execution is ``dask.compute`` on the scheduler in effect: a
``dask.distributed.Client`` if one is active (``Client("tcp://host:8786")``),
else threads. Nothing here depends on the scheduler or the order in which
chunks run; results depend on the key and on the chunk grid (see
``docs/scale.md``).

The chunked volumes themselves (:class:`ChunkedVolume`, zarr I/O, analytic
fields) live in :mod:`isojax.chunked`; the multi-core sampler on one machine
(:func:`use_all_cores`, :func:`sample_sharded`) in :mod:`isojax.sampling`. Both
are re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _pipeline as pipe
from . import chunked as _chunked
from . import surface as _surface
from ._info import Fractions
from ._streams import Salt, derive, numpy_rng, seeds_from_key
from ._validate import (
    check_density,
    check_integrate_options,
    check_key,
    check_n,
    check_radius,
)
from .chunked import (  # noqa: F401 - the chunked volumes are re-exported (__all__)
    ChunkedVolume,
    _dask,
    _eval_field,
    chunked,
    field_volume,
    open_zarr,
    save_zarr,
    sphere,
    torus,
)
from .integrate import Estimate
from .integrate import integrate as _integrate_cells
from .poisson import PoissonDisk, PoissonDiskInfo, _poisson
from .sampling import (
    DEFAULT_REGIONS,
    DEFAULT_TILES,
    TableOptions,
    _SampleCounts,
    sample_sharded,
    table_for,
    use_all_cores,
)
from .surface import EmptySurfaceError
from .volume import Volume

__all__ = [
    *_chunked.__all__,  # re-exported
    "ChunkedIsosurface",
    "ChunkedSampleInfo",
    "isosurface",
    "sample",
    "sample_with_normals",
    "integrate",
    "poisson_disk",
    "use_all_cores",
    "sample_sharded",
]

_PILOT = 1 << 16  # proposals per chunk for its pilot area (one kernel batch)
_BATCH = 1 << 20  # proposals per kernel call inside a chunk (or _PILOT for small counts)
_MIN_CELLS = 1 << 14  # per-chunk cell tables are padded to a power of two >= this
_INT_BLOCK = 1 << 12  # cells per integrate() call (one compiled shape for every chunk)


# ----------------------------------------------------------------------------- chunk tasks


def _starts(chunks) -> list[np.ndarray]:
    return [np.concatenate([[0], np.cumsum(c)[:-1]]).astype(np.int64) for c in chunks]


def _halo_blocks(cv: ChunkedVolume):
    """Per chunk (C order): (index, voxel offset, block with its high-side halo)."""
    dask, da = _dask()
    starts = _starts(cv.chunks)
    grid = cv.grid
    if cv.field is not None:
        ev = dask.delayed(_eval_field, pure=True)
        out = []
        for idx in np.ndindex(*grid):
            lo = [int(starts[a][idx[a]]) for a in range(3)]
            hi = [min(cv.shape[a], lo[a] + cv.chunks[a][idx[a]] + 1) for a in range(3)]
            out.append(
                (idx, np.array(lo), ev(cv.field, cv.origin, cv.spacing, lo, hi, cv.values.dtype))
            )
        return out
    ov = da.overlap.overlap(cv.values, depth={0: (0, 1), 1: (0, 1), 2: (0, 1)}, boundary="none")
    blocks = ov.to_delayed()
    return [
        (idx, np.array([starts[a][idx[a]] for a in range(3)]), blocks[idx])
        for idx in np.ndindex(*grid)
    ]


def _key_of(key_data, salt: Salt, *indices):
    """``derive`` of the caller's key, passed to tasks as its raw data (picklable)."""
    return derive(jax.random.wrap_key_data(jnp.asarray(key_data, jnp.uint32)), salt, *indices)


class _Where(NamedTuple):
    """What every chunk task needs besides its block: the grid, the level, the options."""

    spacing: np.ndarray
    origin: np.ndarray
    level32: float
    scale: float
    opts: TableOptions | None = None

    @classmethod
    def of(cls, cs: ChunkedIsosurface) -> _Where:
        cv = cs.volume
        return cls(cv.spacing, cv.origin, cs.level, cv.scale, cs.options)


def _chunk_surface(block, offset, where: _Where, multiple=None):
    """The boundary cells a chunk owns, from its block with halo (None: no cells).

    The table is padded to a power of two >= ``_MIN_CELLS`` (or to a multiple of
    ``multiple``): chunks then share a few compiled shapes instead of one each
    (a compile of the table kernel costs seconds).
    """
    block = np.asarray(block)
    if min(block.shape) < 2:
        return None
    sp = where.spacing
    vol = Volume(block, spacing=sp, origin=where.origin + offset * sp)
    surf = _surface.isosurface(vol, float(np.float32(where.level32)))
    if surf.level_shift != 0.0:  # the level was chosen off every grid value, globally
        raise RuntimeError("a chunk holds a grid value equal to the level")
    m = surf.num_slots
    if m == 0:
        return None
    if multiple is None:
        cap = max(_MIN_CELLS, 1 << (m - 1).bit_length())
    else:
        cap = -(-m // multiple) * multiple
    return dataclasses.replace(_surface.padded(surf, cap), scale=where.scale)


def _summary_task(block, offset, where: _Where, key_data, cid, keep):
    """Value range, exact-level flag, cells, proposal mass and a pilot area of one chunk
    (``keep``: and its region table, or None)."""
    out, table = _summary(block, offset, where, key_data, cid)
    return (out, table) if keep else out


def _summary(block, offset, where: _Where, key_data, cid):
    block = np.asarray(block)
    level32 = where.level32
    out = {
        "lo": float(block.min()),
        "hi": float(block.max()),
        # (a last chunk one voxel thick owns no cells, but its values count here)
        "equal": bool(np.any(block == np.float32(level32)))
        if min(block.shape) < 2
        else _surface._has_value(block, np.float32(level32)),
        "cells": 0,
        "regions": 0,
        "mass": 0.0,
        "area": 0.0,
        "var": 0.0,
    }
    if out["equal"]:
        return out, None
    surf = _chunk_surface(block, offset, where)
    if surf is None:
        return out, None
    out["cells"] = surf.num_boundary_cells
    try:
        table = table_for(surf, where.opts)
    except EmptySurfaceError:
        return out, None
    out["regions"], out["mass"] = table.size, table.mass
    # pilot area W_c * accepted / proposals (binomial variance): sets proposal counts
    _, _, counts = _proposals(
        table, seeds_from_key(_key_of(key_data, Salt.CHUNK_PILOT, cid)), _PILOT, False
    )
    p = counts[2] / _PILOT
    out["area"], out["var"] = table.mass * p, table.mass**2 * p * (1 - p) / _PILOT
    return out, table


def _integrate_task(block, offset, where: _Where, key_data, cid, per_region, kw):
    """:func:`isojax.integrate` over a chunk's cells, in blocks of one compiled shape."""
    surf = _chunk_surface(block, offset, where, multiple=_INT_BLOCK)
    if surf is None:
        return 0.0, 0.0, 0
    value = var = 0.0
    used = 0
    for b, i in enumerate(range(0, surf.num_slots, _INT_BLOCK)):
        part = dataclasses.replace(
            surf,
            origin=surf.origin[i : i + _INT_BLOCK],
            size=surf.size[i : i + _INT_BLOCK],
            corners=surf.corners[i : i + _INT_BLOCK],
            valid=surf.valid[i : i + _INT_BLOCK],
        )
        est = _integrate_cells(
            _key_of(key_data, Salt.CHUNK_INTEGRATE, cid, b), part, 3 * _INT_BLOCK * per_region, **kw
        )
        value += float(est.value)
        var += float(est.stderr) ** 2
        used += int(est.n)
    return value, var, used


def _proposals(table, seeds, count: int, normals: bool, density=None):
    """Exactly ``count`` proposals 0..count-1 of a region table: accepted points, counts."""
    batch = _PILOT if count <= _BATCH else _BATCH  # two compiled shapes for all chunks
    prop = pipe.Proposals(pipe.TableRows.of(table), seeds, batch, table.weights, density, normals)
    pts, nrm, _, counts = pipe.collect(prop, 0, count)
    return pts, nrm, counts


def _sample_task(block, offset, where: _Where, key_data, salts, count, nrm, density):
    surf = _chunk_surface(block, offset, where)
    return _sample_kept(table_for(surf, where.opts), key_data, salts, count, nrm, density)


def _sample_kept(table, key_data, salts, count, nrm, density=None):
    seeds = seeds_from_key(_key_of(key_data, *salts))
    return _proposals(table, seeds, int(count), nrm, density)


# ----------------------------------------------------------------------------- isosurface


@dataclasses.dataclass(frozen=True, eq=False)
class ChunkedIsosurface:
    """Per-chunk summaries of the isosurface ``F = level`` of a ChunkedVolume.

    The cell tables themselves are rebuilt chunk by chunk when a function needs
    them (memory stays bounded by a chunk); what is kept, per chunk in C order
    over the chunk grid, is the number of boundary cells it owns, its proposal
    mass ``W_c`` for the options used and a pilot estimate of its area.

    Attributes
    ----------
    volume : ChunkedVolume
    level : float, the level (float32, possibly nudged off the grid values as
        :func:`isojax.isosurface` does it, globally: ``level_shift``)
    cells, regions : (C,) int arrays
    mass, area, area_var : (C,) float arrays, world units²
    options : isojax.sampling.TableOptions, the sampler options the masses belong to
    tables : per chunk, its region table kept in the scheduler's memory (a
        persisted ``dask.delayed``; ``keep=True``; used by :func:`sample`), or None:
        rebuilt per call
    """

    volume: ChunkedVolume
    level: float
    level_shift: float
    cells: np.ndarray
    regions: np.ndarray
    mass: np.ndarray
    area: np.ndarray
    area_var: np.ndarray
    options: TableOptions
    tables: tuple | None = None

    @property
    def num_boundary_cells(self) -> int:
        """Number of boundary cells over all chunks (chunk tables have no padding)."""
        return int(self.cells.sum())

    @property
    def num_cells(self) -> int:
        """An alias of :attr:`num_boundary_cells` (an in-memory table's ``num_cells``
        counts its padding slots too)."""
        return self.num_boundary_cells

    @property
    def is_empty(self) -> bool:
        return self.num_boundary_cells == 0

    @property
    def scale(self) -> float:
        return self.volume.scale

    def __repr__(self) -> str:
        return (
            f"ChunkedIsosurface(level={self.level:g}, cells={self.num_boundary_cells}, "
            f"chunks={int(np.count_nonzero(self.cells))}/{self.cells.size})"
        )


def _compute(tasks):
    dask, _ = _dask()
    return list(dask.compute(*tasks)) if tasks else []


def _summaries(cv, level32, opts, key_data, keep=False):
    """Per-chunk summaries (and, with ``keep``, the persisted per-chunk region tables)."""
    dask, _ = _dask()
    where = _Where(cv.spacing, cv.origin, float(level32), cv.scale, opts)
    task = dask.delayed(_summary_task, pure=True)
    tasks = [
        task(b, off, where, key_data, cid, keep) for cid, (_, off, b) in enumerate(_halo_blocks(cv))
    ]
    if not keep:
        return _compute(tasks), None
    kept = dask.persist(*tasks)  # computed once; stays in the scheduler's (workers') memory
    pick = dask.delayed(operator.getitem, pure=True)
    return _compute([pick(k, 0) for k in kept]), tuple(pick(k, 1) for k in kept)


def isosurface(
    cv: ChunkedVolume,
    level,
    *,
    weights: str = "continuous",
    regions: str = DEFAULT_REGIONS,
    tiles: int = DEFAULT_TILES,
    keep: bool = False,
) -> ChunkedIsosurface:
    """Scan a ChunkedVolume for the isosurface ``F = level``, chunk by chunk.

    One pass over the data (two if a grid value equals the level: the level is
    then nudged exactly as :func:`isojax.isosurface` would nudge it for the
    whole volume in memory). The options are the sampler's (see
    :func:`isojax.sample`); the per-chunk masses are for them.

    ``keep=True`` keeps every chunk's region table in the scheduler's memory
    (threads: this process; a cluster: the workers), about 300 bytes per
    boundary cell, so that :func:`sample` runs proposals only instead of
    reading and scanning the chunks again. The points are the same either way.

    >>> import isojax
    >>> cs = isojax.scale.isosurface(isojax.scale.sphere(32, chunks=16), 0.0)
    >>> cs.num_cells == isojax.isosurface(isojax.examples.sphere(32), 0.0).num_cells
    True
    """
    if not isinstance(cv, ChunkedVolume):
        raise TypeError(f"expected an isojax.scale.ChunkedVolume, got {type(cv).__name__}")
    c = _surface._check_level(level)
    opts = TableOptions(weights, regions, tiles)
    # pilot areas need a key of their own; a fixed one: the table is not random
    key_data = np.asarray(jax.random.key_data(jax.random.key(Salt.CHUNK_TABLE)), np.uint32)
    c32 = np.float32(c)
    res, tables = _summaries(cv, c32, opts, key_data, keep)
    shift = 0.0
    if any(r["equal"] for r in res):
        lo, hi = min(r["lo"] for r in res), max(r["hi"] for r in res)
        delta = max(abs(c), 1e-3 * (hi - lo), 1e-30) * 2.0**-20
        for _ in range(60):
            cand = np.float32(c + delta)
            if cand != np.float32(c):
                res, tables = _summaries(cv, cand, opts, key_data, keep)
                if not any(r["equal"] for r in res):
                    c32 = cand
                    break
            delta *= 2.0
        else:  # pragma: no cover - 60 doublings reach past the value range
            raise ValueError(f"could not move the level {c} off the grid values")
        shift = float(c32) - c
    return ChunkedIsosurface(
        volume=cv,
        level=float(c32),
        level_shift=shift,
        cells=np.array([r["cells"] for r in res], np.int64),
        regions=np.array([r["regions"] for r in res], np.int64),
        mass=np.array([r["mass"] for r in res], np.float64),
        area=np.array([r["area"] for r in res], np.float64),
        area_var=np.array([r["var"] for r in res], np.float64),
        options=opts,
        tables=tables,
    )


def _check_csurf(cs) -> None:
    if not isinstance(cs, ChunkedIsosurface):
        raise TypeError(
            f"expected an isojax.scale.ChunkedIsosurface (isojax.scale.isosurface(cv, level)), "
            f"got {type(cs).__name__}"
        )


# ----------------------------------------------------------------------------- sampling


_ChunkedCounts = NamedTuple(
    "_ChunkedCounts",
    [*_SampleCounts.__annotations__.items(), ("rounds", int), ("chunk_counts", np.ndarray)],
)


class ChunkedSampleInfo(Fractions, _ChunkedCounts):
    """Counts of one chunked sampling run.

    ``proposals = out_of_cell + rejected + accepted`` over all chunks and rounds;
    ``accepted >= n`` points were accepted, of which a uniformly random ``n``
    are returned. ``chunk_counts`` (C,) is how many returned points came from
    each chunk (C order over the chunk grid), ``rounds`` how many rounds of
    proposals were needed (1 unless the pilot area was low).
    """

    __slots__ = ()


def sample(key: jax.Array, cs: ChunkedIsosurface, n: int, *, density: Callable | None = None):
    """``n`` i.i.d. area-uniform points on a chunked isosurface (exact across chunks).

    The same distribution as :func:`isojax.sample` on the volume in memory,
    with the options ``cs`` was built with; chunks run in parallel on the Dask
    scheduler in effect. The result is a deterministic function of the key and
    the chunk grid (not of the scheduler, the number of workers or the order in
    which chunks finish); another chunk grid gives other points from the same
    distribution. ``density(p)`` in [0, 1] of one world point, as in
    :func:`isojax.sample` (jittable; picklable for a cluster), makes the points
    follow it (rejected proposals then cost more rounds, never bias).

    Returns
    -------
    points : (n, 3) float32, world coordinates, in random order
    info : ChunkedSampleInfo

    >>> import jax, isojax
    >>> cs = isojax.scale.isosurface(isojax.scale.sphere(32, chunks=16), 0.0)
    >>> pts, info = isojax.scale.sample(jax.random.key(0), cs, 1000)
    >>> pts.shape, int(info.chunk_counts.sum())
    ((1000, 3), 1000)
    """
    pts, _, info = _sample(key, cs, n, density, normals=False)
    return pts, info


def sample_with_normals(
    key: jax.Array, cs: ChunkedIsosurface, n: int, *, density: Callable | None = None
):
    """Like :func:`sample`, also returning unit normals ``(n, 3)`` (gradient direction)."""
    return _sample(key, cs, n, density, normals=True)


def _multinomial_plan(rng, left: int, prob: np.ndarray, accept: float):
    """Proposals per chunk for the next round: one multinomial of ``N`` on ``W_c / W``.

    ``N`` is sized so that about ``left + 6 sqrt(left)`` points are accepted.
    Returns the counts (C,) and no per-chunk cut (every accepted point is kept).
    """
    total = math.ceil((left + 6.0 * math.sqrt(left) + 64) / accept)
    return rng.multinomial(total, prob), None


def _sample(key, cs, n, density, *, normals, plan=_multinomial_plan):
    """Chunked sampling after argument checks: ``(points, normals or None, info)``.

    ``plan(rng, left, prob, accept) -> (proposals per chunk, cut per chunk or None)``
    decides each round (a cut keeps only the first points of a chunk; the test of
    the biased alternative, n points split on the masses, passes its own plan).
    """
    dask, _ = _dask()
    key = check_key(key)
    _check_csurf(cs)
    n = check_n(n)
    density = check_density(density)
    if cs.is_empty or cs.mass.sum() <= 0:
        raise EmptySurfaceError(
            f"the isosurface F = {cs.level:g} has no boundary cells: nothing to sample"
        )
    key_data = np.asarray(jax.random.key_data(key), np.uint32)
    rng = numpy_rng(key, Salt.CHUNK_PICK)
    cv = cs.volume
    blocks = _halo_blocks(cv)
    where = _Where.of(cs)
    prob = cs.mass / cs.mass.sum()
    # acceptance = area / mass (density 1); the pilot area sets the proposal count
    # (floored: a pilot that saw next to nothing must not ask for 1000 n proposals;
    # the next round uses the acceptance actually seen)
    accept = float(np.clip(cs.area.sum() / cs.mass.sum(), 0.05, 1.0))
    task = dask.delayed(_sample_task, pure=True)
    kept = dask.delayed(_sample_kept, pure=True)
    pts_l, nrm_l, cid_l = [], [], []
    counts = np.zeros(3, np.int64)
    got, rounds = 0, 0
    while got < n:
        per, cut = plan(rng, n - got, prob, accept)
        salts = [(Salt.CHUNK_SAMPLE, rounds, int(c)) for c in range(prob.size)]
        todo = [
            kept(cs.tables[c], key_data, salts[c], int(per[c]), normals, density)
            if cs.tables is not None
            else task(
                blocks[c][2], blocks[c][1], where, key_data, salts[c], int(per[c]), normals, density
            )
            for c in np.flatnonzero(per)
        ]
        out = _compute(todo)
        for c, (p, nr, cnt) in zip(np.flatnonzero(per), out, strict=True):
            if cut is not None:
                p = p[: cut[c]]
                nr = None if nr is None else nr[: cut[c]]
            pts_l.append(p)
            cid_l.append(np.full(p.shape[0], c, np.int32))
            if normals:
                nrm_l.append(nr)
            counts += cnt
        got = sum(p.shape[0] for p in pts_l)
        rounds += 1
        accept = float(np.clip(counts[2] / max(counts.sum(), 1), 1e-3, 1.0))
        if cut is not None:
            break
        if got == 0 and rounds >= 8:
            raise ValueError(
                f"no point was accepted in {int(counts.sum())} proposals: the density is "
                "(almost) zero on the whole surface"
            )
    pts = np.concatenate(pts_l)
    cid = np.concatenate(cid_l)
    # a uniformly random n-subset, in random order: i.i.d. given the accepted count
    pick = rng.choice(pts.shape[0], size=min(n, pts.shape[0]), replace=False)
    info = ChunkedSampleInfo(
        proposals=int(counts.sum()),
        out_of_cell=int(counts[0]),
        rejected=int(counts[1]),
        accepted=int(counts[2]),
        regions=int(cs.regions.sum()),
        proposal_mass=float(cs.mass.sum()),
        rounds=rounds,
        chunk_counts=np.bincount(cid[pick], minlength=cv.num_chunks),
    )
    return pts[pick], (np.concatenate(nrm_l)[pick] if normals else None), info


def integrate(
    key: jax.Array,
    cs: ChunkedIsosurface,
    n: int = 1_000_000,
    *,
    weights: str = "continuous",
    regions: str = "bbox",
):
    """Area of a chunked isosurface: :func:`isojax.integrate` per chunk, summed.

    ``n`` proposals in all, spread over the chunks in proportion to their cells
    (each chunk's estimator is the in-memory one, with a key derived from the
    key and the chunk). Returns an :class:`isojax.Estimate` (``value ± stderr``,
    0-d arrays like :func:`isojax.integrate`'s)
    and the per-chunk values (C,).

    >>> import jax, isojax
    >>> cs = isojax.scale.isosurface(isojax.scale.sphere(32, radius=0.4, chunks=16), 0.0)
    >>> est, per_chunk = isojax.scale.integrate(jax.random.key(0), cs, 100_000)
    >>> bool(abs(est.value - 4 * 3.14159 * 0.4**2) < 0.01), per_chunk.shape
    (True, (8,))
    """
    dask, _ = _dask()
    key = check_key(key)
    _check_csurf(cs)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    check_integrate_options(weights, regions)
    per_region = max(2, -(-int(n) // (3 * max(cs.num_boundary_cells, 1))))
    key_data = np.asarray(jax.random.key_data(key), np.uint32)
    cv = cs.volume
    task = dask.delayed(_integrate_task, pure=True)
    blocks = _halo_blocks(cv)
    live = np.flatnonzero(cs.cells)
    kw = {"weights": weights, "regions": regions}
    where = _Where.of(cs)
    out = _compute(
        [task(blocks[c][2], blocks[c][1], where, key_data, int(c), per_region, kw) for c in live]
    )
    values = np.zeros(cv.num_chunks)
    var = 0.0
    used = 0
    for c, (v, s2, m) in zip(live, out, strict=True):
        values[c] = v
        var += s2
        used += m
    # arrays, as isojax.integrate's (float32 under JAX's default precision)
    est = Estimate(jnp.asarray(values.sum()), jnp.asarray(math.sqrt(var)), jnp.asarray(used))
    return est, values


# ----------------------------------------------------------------------------- Poisson disk


def _mps_task(block, offset, where: _Where, key_data, cid, r, fixed):
    surf = _chunk_surface(block, offset, where)
    if surf is None:
        return np.zeros((0, 3)), None
    key = _key_of(key_data, Salt.CHUNK_MPS, cid)
    pd, info = _poisson(key, surf, r, None, 1.0, where.opts, None, fixed=fixed)
    return pd.points, info


def _chunk_boxes(cv):
    """(C, 2, 3) world boxes of the cells each chunk owns (C order)."""
    starts = _starts(cv.chunks)
    boxes = []
    for idx in np.ndindex(*cv.grid):
        lo = np.array([starts[a][idx[a]] for a in range(3)], np.float64)
        hi = np.minimum(lo + [cv.chunks[a][idx[a]] for a in range(3)], np.asarray(cv.shape) - 1)
        boxes.append(np.stack([cv.origin + lo * cv.spacing, cv.origin + hi * cv.spacing]))
    return np.array(boxes)


def poisson_disk(key: jax.Array, cs: ChunkedIsosurface, radius: float):
    """Maximal Poisson-disk sampling of a chunked isosurface, by phases of chunks.

    Chunks are coloured by the parity of their index along each axis (8
    colours) and processed one colour at a time; chunks of one colour are at
    least one chunk apart, so with chunks at least ``2 radius`` wide (all but
    the last along each axis) no two of them can conflict, and they run
    concurrently on the Dask scheduler. Each chunk is sampled to maximality
    (:func:`isojax.poisson_disk`'s darts and gap filling on its own cells)
    against the samples already placed within ``radius`` of it. Later phases
    only add samples at distance ``>= radius``, so the union is maximal over
    the whole surface with minimum distance ``radius``. Uniform radius only.

    The set is random sequential adsorption within each chunk; across chunk
    borders the phase order decides who goes first, so it is a maximal
    Poisson-disk set but not exactly the distribution of one global run (its
    count statistics agree to within a fraction of a percent, see
    ``benchmarks/scale.py``).

    Returns
    -------
    pd : isojax.PoissonDisk (points (n, 3) float64, world)
    info : isojax.PoissonDiskInfo, counts summed over chunks (``fragments`` per
        phase: the samples it added; ``maximal``: every chunk reached maximality)

    >>> import jax, isojax
    >>> cs = isojax.scale.isosurface(isojax.scale.sphere(32, chunks=16), 0.0)
    >>> pd, info = isojax.scale.poisson_disk(jax.random.key(0), cs, radius=0.1)
    >>> info.maximal, len(pd) > 50
    (True, True)
    """
    dask, _ = _dask()
    t0 = time.perf_counter()
    key = check_key(key)
    _check_csurf(cs)
    r = check_radius(radius)
    cv = cs.volume
    r_w = r * cv.scale
    for a in range(3):
        narrow = [c for c in cv.chunks[a][:-1] if c * cv.spacing[a] < 2 * r_w]
        if narrow:
            raise ValueError(
                f"chunks along axis {a} are {narrow[0]} voxels ({narrow[0] * cv.spacing[a]:g} "
                f"world units) wide, less than 2 * radius = {2 * r_w:g}: rechunk the volume "
                "into larger chunks, or use a larger radius"
            )
    key_data = np.asarray(jax.random.key_data(key), np.uint32)
    blocks = _halo_blocks(cv)
    boxes = _chunk_boxes(cv)
    colour = np.array([(i % 2) + 2 * (j % 2) + 4 * (k % 2) for i, j, k in np.ndindex(*cv.grid)])
    task = dask.delayed(_mps_task, pure=True)
    points = np.zeros((0, 3))
    infos, added = [], []
    reach = r_w * (1 + 1e-6)
    where = _Where.of(cs)
    for phase in range(8):
        todo, ids = [], []
        for c in np.flatnonzero((colour == phase) & (cs.cells > 0)):
            lo, hi = boxes[c][0] - reach, boxes[c][1] + reach
            near = points[np.all((points >= lo) & (points <= hi), axis=1)]
            todo.append(task(blocks[c][2], blocks[c][1], where, key_data, int(c), r, near))
            ids.append(c)
        out = _compute(todo)
        new = [p for p, _ in out]
        infos += [i for _, i in out if i is not None]
        added.append(int(sum(p.shape[0] for p in new)))
        if new:
            points = np.concatenate([points, *new])
    n = points.shape[0]
    total = lambda f: int(sum(getattr(i, f) for i in infos))  # noqa: E731
    info = PoissonDiskInfo(
        count=n,
        proposals=total("proposals"),
        out_of_cell=total("out_of_cell"),
        rejected=total("rejected"),
        conflicts=total("conflicts"),
        accepted=n,
        iterations=max((i.iterations for i in infos), default=0),
        fragments=tuple(added),
        remaining=total("remaining"),
        maximal=all(i.maximal for i in infos),
        radius=r,
        seconds=time.perf_counter() - t0,
    )
    return PoissonDisk(points, np.full(n, r_w), r, 1.0, cv.scale), info
