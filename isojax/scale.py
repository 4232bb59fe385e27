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

Multi-core on one machine: :func:`use_all_cores` asks XLA for one CPU device
per core (before JAX starts its backend), and :func:`sample_sharded` spreads a
batch's proposals over those devices. Proposal ``j`` depends only on the key
and ``j``, so the points are bit-identical for any device count.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _kernels as K
from . import surface as _surface
from .integrate import Estimate
from .integrate import integrate as _integrate_cells
from .sampling import (
    DEFAULT_REGIONS,
    DEFAULT_TILES,
    _check_density,
    _check_key,
    _check_n,
    _check_options,
    _check_phi,
    _rng_from_key,
    _sample,
    region_table,
)
from .surface import EmptySurfaceError, Isosurface
from .volume import Volume, _as_triple, _Grid

__all__ = [
    "ChunkedVolume",
    "ChunkedIsosurface",
    "ChunkedSampleInfo",
    "chunked",
    "field_volume",
    "sphere",
    "torus",
    "open_zarr",
    "save_zarr",
    "isosurface",
    "sample",
    "integrate",
    "poisson_disk",
    "use_all_cores",
    "sample_sharded",
]

_PILOT = 1 << 16  # proposals per chunk for its pilot area (one kernel batch)
_BATCH = 1 << 20  # proposals per kernel call inside a chunk (or _PILOT for small counts)
_MIN_CELLS = 1 << 14  # per-chunk cell tables are padded to a power of two >= this
_INT_BLOCK = 1 << 12  # cells per integrate() call (one compiled shape for every chunk)
_SALT_PILOT, _SALT_SAMPLE, _SALT_PICK, _SALT_MPS = 0x5CA1, 0x5CA2, 0x5CA3, 0x5CA4


def _dask():
    try:
        import dask
        import dask.array as da
    except ImportError as e:  # pragma: no cover - dask is an optional dependency
        raise ImportError(
            "chunked volumes need dask: pip install 'isojax[dask]' (dask[array], distributed, zarr)"
        ) from e
    return dask, da


# ----------------------------------------------------------------------------- volumes


@dataclasses.dataclass(frozen=True, eq=False)
class ChunkedVolume(_Grid):
    """A volume stored in chunks: a 3-D ``dask.array`` plus spacing and origin.

    ``values[i, j, k]`` is the field at ``origin + (i, j, k) * spacing`` (as in
    :class:`isojax.Volume`). Nothing is read until a function needs a chunk.
    ``field`` (set by :func:`field_volume`) lets chunks with their halo be
    evaluated directly from the analytic function, with no neighbour reads.

    >>> import isojax
    >>> cv = isojax.scale.torus(64, chunks=32)
    >>> cv.shape, cv.num_chunks
    ((64, 64, 64), 8)
    """

    values: Any
    spacing: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(3))
    origin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    field: Callable | None = None

    def __post_init__(self):
        _, da = _dask()
        if not isinstance(self.values, da.Array):
            raise TypeError(
                f"ChunkedVolume values must be a dask array, got {type(self.values).__name__}; "
                "use isojax.scale.chunked(array, chunks=...)"
            )
        if self.values.ndim != 3 or min(self.values.shape) < 2:
            raise ValueError(
                f"volume values must be 3-D with >= 2 samples per axis, got {self.values.shape}"
            )
        dt = np.dtype(self.values.dtype)
        if not (np.issubdtype(dt, np.integer) or np.issubdtype(dt, np.floating)):
            raise TypeError(f"volume values must be real numbers, got dtype {dt}")
        object.__setattr__(self, "spacing", _as_triple("spacing", self.spacing, positive=True))
        object.__setattr__(self, "origin", _as_triple("origin", self.origin, positive=False))

    @property
    def chunks(self) -> tuple:
        """Chunk sizes per axis, as in ``dask.array.Array.chunks``."""
        return self.values.chunks

    @property
    def grid(self) -> tuple[int, int, int]:
        """Number of chunks along each axis."""
        return tuple(len(c) for c in self.chunks)

    @property
    def num_chunks(self) -> int:
        return int(np.prod(self.grid))

    def to_volume(self) -> Volume:
        """Read the whole volume into memory (only for volumes that fit)."""
        return Volume(np.asarray(self.values.compute()), spacing=self.spacing, origin=self.origin)

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:g}" for s in self.spacing)
        return (
            f"ChunkedVolume(shape={self.shape}, dtype={self.values.dtype}, "
            f"chunks={self.grid}, spacing=({sp}))"
        )


def chunked(values, chunks=128, *, spacing=None, origin=None) -> ChunkedVolume:
    """A :class:`ChunkedVolume` from a Volume, a numpy/zarr array or a dask array.

    ``chunks``: voxels per chunk (one number or one per axis; dask's rules);
    ignored for a dask array that is already chunked (rechunk it yourself).
    A Volume's spacing and origin are kept unless given.

    >>> import isojax
    >>> cv = isojax.scale.chunked(isojax.examples.sphere(32), chunks=16)
    >>> cv.grid
    (2, 2, 2)
    """
    _, da = _dask()
    if isinstance(values, Volume):
        if values.direction is not None:
            raise ValueError(
                "isojax.scale works on axis-aligned volumes; this one has a scanner "
                "orientation: pass vol.aligned() and map results with isojax._frame"
            )
        spacing = values.spacing if spacing is None else spacing
        origin = values.origin if origin is None else origin
        values = values.values
    if not isinstance(values, da.Array):
        values = da.from_array(values, chunks=chunks)
    return ChunkedVolume(
        values,
        spacing=np.ones(3) if spacing is None else spacing,
        origin=np.zeros(3) if origin is None else origin,
    )


def _axes(origin, spacing, lo, hi):
    """World coordinates of voxels lo..hi-1 per axis, broadcastable as np.ogrid."""
    ax = [origin[a] + np.arange(lo[a], hi[a], dtype=np.float64) * spacing[a] for a in range(3)]
    return ax[0][:, None, None], ax[1][None, :, None], ax[2][None, None, :]


def _eval_field(f, origin, spacing, lo, hi, dtype):
    out = np.asarray(f(*_axes(origin, spacing, lo, hi)))
    shape = tuple(int(b - a) for a, b in zip(lo, hi, strict=True))
    return np.ascontiguousarray(np.broadcast_to(out, shape), dtype=dtype)


def field_volume(
    f: Callable, shape, *, chunks=128, spacing=None, origin=None, dtype=np.float32
) -> ChunkedVolume:
    """A lazily generated volume: ``f(x, y, z)`` evaluated chunk by chunk.

    ``f`` takes world coordinates as broadcastable numpy arrays (``(nx, 1, 1)``,
    ``(1, ny, 1)``, ``(1, 1, nz)``) and returns the field on their grid. Without
    ``spacing``/``origin`` the grid is the examples' one: centred on 0, longest
    box edge 1. Nothing is evaluated until a chunk is needed, so a 2048³ field
    (32 GiB as float32) costs no memory. ``f`` must be picklable (a module-level
    function, or anything cloudpickle handles) to run on a distributed cluster.

    >>> import numpy as np, isojax
    >>> cv = isojax.scale.field_volume(lambda x, y, z: x + y + z, (33, 33, 33), chunks=16)
    >>> cv.values[:2, 0, 0].compute().tolist()
    [-1.5, -1.46875]
    """
    _, da = _dask()
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"shape must be 3 sizes >= 2, got {shape}")
    if not callable(f):
        raise TypeError("f must be a function f(x, y, z) -> values")
    if spacing is None:
        spacing = 1.0 / (max(shape) - 1)
    spacing = _as_triple("spacing", spacing, positive=True)
    if origin is None:
        origin = -(np.asarray(shape, np.float64) - 1.0) * spacing / 2.0
    origin = _as_triple("origin", origin, positive=False)
    dtype = np.dtype(dtype)

    def block(block_info=None):
        loc = block_info[None]["array-location"]
        lo, hi = [a for a, _ in loc], [b for _, b in loc]
        return _eval_field(f, origin, spacing, lo, hi, dtype)

    values = da.map_blocks(block, chunks=da.core.normalize_chunks(chunks, shape), dtype=dtype)
    return ChunkedVolume(values, spacing=spacing, origin=origin, field=f)


@dataclasses.dataclass(frozen=True)
class _SphereField:
    radius: float

    def __call__(self, x, y, z):
        return np.sqrt(x**2 + y**2 + z**2) - self.radius


@dataclasses.dataclass(frozen=True)
class _TorusField:
    R: float
    r: float

    def __call__(self, x, y, z):
        q = np.sqrt(x**2 + y**2) - self.R
        return np.sqrt(q**2 + z**2) - self.r


def sphere(n: int = 64, radius: float = 0.4, *, chunks=128) -> ChunkedVolume:
    """:func:`isojax.examples.sphere` as a lazily generated chunked volume (same values)."""
    return field_volume(_SphereField(float(radius)), (n, n, n), chunks=chunks)


def torus(n: int = 128, R: float = 0.3, r: float = 0.1, *, chunks=128) -> ChunkedVolume:
    """:func:`isojax.examples.torus` as a lazily generated chunked volume (same values)."""
    return field_volume(_TorusField(float(R), float(r)), (n, n, n), chunks=chunks)


# ----------------------------------------------------------------------------- zarr


def open_zarr(path, *, spacing=None, key: str | None = None) -> ChunkedVolume:
    """A zarr array (or the array ``key``/``"values"`` of a zarr group) as a ChunkedVolume.

    Spacing and origin come from the array's attributes ``spacing`` and
    ``origin`` (as :func:`save_zarr` writes them), else 1 and 0; ``spacing``
    overrides. The dask chunks are the zarr chunks.
    """
    _, da = _dask()
    import zarr

    node = zarr.open(str(path), mode="r")
    if isinstance(node, zarr.Group):
        names = sorted(node.array_keys())
        name = key if key is not None else ("values" if "values" in names else None)
        if name is None and len(names) == 1:
            name = names[0]
        if key is not None and key not in names:
            raise ValueError(f"{path}: no array named {key!r}; the group holds {names}")
        if name is None:
            raise ValueError(f"{path}: name the array with key=...; the group holds {names}")
        node = node[name]
    elif key is not None:
        raise ValueError(f"{path}: key={key!r} given, but the store is a single array")
    if node.ndim != 3:
        raise ValueError(f"{path}: expected a 3-D array, got shape {node.shape}")
    attrs = dict(node.attrs)
    sp = attrs.get("spacing", 1.0) if spacing is None else spacing
    values = da.from_array(node, chunks=node.chunks)
    try:
        return ChunkedVolume(values, spacing=sp, origin=attrs.get("origin", 0.0))
    except (TypeError, ValueError) as e:
        raise type(e)(f"{path}: {e}") from e


def save_zarr(path, vol, chunks=128, *, compressors="auto"):
    """Write a Volume or ChunkedVolume as a zarr array with ``spacing``/``origin`` attributes.

    A ChunkedVolume is written chunk by chunk (its own chunks), never held whole.
    Returns the path. ``compressors=None`` stores chunks uncompressed.
    """
    _, da = _dask()
    import zarr

    if isinstance(vol, Volume):
        vol = chunked(vol, chunks)
    if not isinstance(vol, ChunkedVolume):
        raise TypeError(f"expected a Volume or ChunkedVolume, got {type(vol).__name__}")
    values = vol.values
    if not all(len(set(c[:-1])) <= 1 and c[-1] <= c[0] for c in values.chunks):
        values = values.rechunk(chunks)  # zarr needs regular chunks
    z = zarr.create_array(
        store=str(path),
        shape=vol.shape,
        chunks=tuple(int(c[0]) for c in values.chunks),
        dtype=values.dtype,
        compressors=compressors,
        overwrite=True,
    )
    z.attrs.update({"spacing": vol.spacing.tolist(), "origin": vol.origin.tolist()})
    da.store(values, z, lock=False)
    return path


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


def _key_of(key_data, *salts):
    key = jax.random.wrap_key_data(jnp.asarray(key_data, jnp.uint32))
    for s in salts:
        key = jax.random.fold_in(key, int(s))
    return key


def _chunk_surface(block, offset, spacing, origin, level32, scale, multiple=None):
    """The boundary cells a chunk owns, from its block with halo (None: no cells).

    The table is padded to a power of two >= ``_MIN_CELLS`` (or to a multiple of
    ``multiple``): chunks then share a few compiled shapes instead of one each
    (a compile of the table kernel costs seconds).
    """
    block = np.asarray(block)
    if min(block.shape) < 2:
        return None
    vol = Volume(block, spacing=spacing, origin=origin + offset * spacing)
    surf = _surface.isosurface(vol, float(np.float32(level32)))
    if surf.level_shift != 0.0:  # the level was chosen off every grid value, globally
        raise RuntimeError("a chunk holds a grid value equal to the level")
    m = surf.num_cells
    if m == 0:
        return None
    if multiple is None:
        cap = max(_MIN_CELLS, 1 << (m - 1).bit_length())
    else:
        cap = -(-m // multiple) * multiple
    pad = _surface._pad
    return dataclasses.replace(
        surf,
        origin=jnp.asarray(pad(K.to_numpy(surf.origin), cap)),
        size=jnp.asarray(pad(K.to_numpy(surf.size), cap, 1)),
        corners=jnp.asarray(pad(K.to_numpy(surf.corners), cap)),
        valid=jnp.asarray(pad(K.to_numpy(surf.valid), cap, False)),
        scale=scale,
    )


def _summary_task(block, offset, spacing, origin, level32, scale, opts, key_data, cid, keep):
    """Value range, exact-level flag, cells, proposal mass and a pilot area of one chunk
    (``keep``: and its region table, or None)."""
    out, table = _summary(block, offset, spacing, origin, level32, scale, opts, key_data, cid)
    return (out, table) if keep else out


def _summary(block, offset, spacing, origin, level32, scale, opts, key_data, cid):
    block = np.asarray(block)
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
    surf = _chunk_surface(block, offset, spacing, origin, level32, scale)
    if surf is None:
        return out, None
    out["cells"] = int(np.count_nonzero(K.to_numpy(surf.valid)))
    try:
        table = region_table(surf, **opts)
    except EmptySurfaceError:
        return out, None
    out["regions"], out["mass"] = table.size, table.mass
    # pilot area W_c * accepted / proposals (binomial variance): sets proposal counts
    _, _, counts = _proposals(
        table, K.seeds_from_key(_key_of(key_data, _SALT_PILOT, cid)), _PILOT, False
    )
    p = counts[2] / _PILOT
    out["area"], out["var"] = table.mass * p, table.mass**2 * p * (1 - p) / _PILOT
    return out, table


def _integrate_task(block, offset, spacing, origin, level32, scale, key_data, cid, per_region, kw):
    """:func:`isojax.integrate` over a chunk's cells, in blocks of one compiled shape."""
    surf = _chunk_surface(block, offset, spacing, origin, level32, scale, multiple=_INT_BLOCK)
    if surf is None:
        return 0.0, 0.0, 0
    value = var = 0.0
    used = 0
    for b, i in enumerate(range(0, surf.num_cells, _INT_BLOCK)):
        part = dataclasses.replace(
            surf,
            origin=surf.origin[i : i + _INT_BLOCK],
            size=surf.size[i : i + _INT_BLOCK],
            corners=surf.corners[i : i + _INT_BLOCK],
            valid=surf.valid[i : i + _INT_BLOCK],
        )
        est = _integrate_cells(_key_of(key_data, cid, b), part, 3 * _INT_BLOCK * per_region, **kw)
        value += float(est.value)
        var += float(est.stderr) ** 2
        used += int(est.n)
    return value, var, used


def _proposals(table, seeds, count: int, normals: bool, density=None):
    """Exactly ``count`` proposals 0..count-1 of a region table: accepted points, counts."""
    batch = _PILOT if count <= _BATCH else _BATCH  # two compiled shapes for all chunks
    pts_l, nrm_l = [], []
    counts = np.zeros(3, np.int64)
    for start in range(0, count, batch):
        slot, coin, xi, eta, u = K.draw_uniforms(
            seeds, jnp.uint32(start & 0xFFFFFFFF), jnp.uint32(start >> 32), batch=batch
        )
        region = K.pick_regions(table.prob, table.alias, slot, coin, log2_slots=table.log2_slots)
        row = K.gather_rows(table.cols, region)
        pts, nrm, codes, phi = K.evaluate_batch(
            row, region, xi, eta, u, weights=table.weights, density=density, normals=normals
        )
        codes = K.to_numpy(codes)
        _check_phi(phi, codes)
        codes = codes[: min(batch, count - start)]
        idx = np.flatnonzero(codes == 2)
        counts += np.bincount(codes, minlength=3)
        pts_l.append(K.to_numpy(pts)[idx])
        if normals:
            nrm_l.append(K.to_numpy(nrm)[idx])
    pts = np.concatenate(pts_l) if pts_l else np.zeros((0, 3), np.float32)
    nrm = np.concatenate(nrm_l) if normals and nrm_l else None
    return pts, nrm, counts


def _sample_task(
    block, offset, spacing, origin, level32, scale, opts, key_data, salts, count, nrm, density
):
    surf = _chunk_surface(block, offset, spacing, origin, level32, scale)
    return _sample_kept(region_table(surf, **opts), key_data, salts, count, nrm, density)


def _sample_kept(table, key_data, salts, count, nrm, density=None):
    seeds = K.seeds_from_key(_key_of(key_data, *salts))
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
    options : dict, the sampler options the masses belong to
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
    options: dict
    tables: tuple | None = None

    @property
    def num_cells(self) -> int:
        return int(self.cells.sum())

    @property
    def is_empty(self) -> bool:
        return self.num_cells == 0

    @property
    def scale(self) -> float:
        return self.volume.scale

    def __repr__(self) -> str:
        return (
            f"ChunkedIsosurface(level={self.level:g}, cells={self.num_cells}, "
            f"chunks={int(np.count_nonzero(self.cells))}/{self.cells.size})"
        )


def _compute(tasks):
    dask, _ = _dask()
    return list(dask.compute(*tasks)) if tasks else []


def _summaries(cv, level32, opts, key_data, keep=False):
    """Per-chunk summaries (and, with ``keep``, the persisted per-chunk region tables)."""
    dask, _ = _dask()
    task = dask.delayed(_summary_task, pure=True)
    tasks = [
        task(b, off, cv.spacing, cv.origin, float(level32), cv.scale, opts, key_data, cid, keep)
        for cid, (_, off, b) in enumerate(_halo_blocks(cv))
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
    tiles = _check_options(weights, regions, tiles)
    opts = {"weights": weights, "regions": regions, "tiles": tiles}
    # pilot areas need a key of their own; a fixed one: the table is not random
    key_data = np.asarray(jax.random.key_data(jax.random.key(0x150)), np.uint32)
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


class ChunkedSampleInfo(NamedTuple):
    """Counts of one chunked sampling run.

    ``proposals = out_of_cell + rejected + accepted`` over all chunks and rounds;
    ``accepted >= n`` points were accepted, of which a uniformly random ``n``
    are returned. ``chunk_counts`` (C,) is how many returned points came from
    each chunk (C order over the chunk grid), ``rounds`` how many rounds of
    proposals were needed (1 unless the pilot area was low).
    """

    proposals: int
    out_of_cell: int
    rejected: int
    accepted: int
    regions: int
    proposal_mass: float
    rounds: int
    chunk_counts: np.ndarray

    @property
    def acceptance(self) -> float:
        return self.accepted / max(self.proposals, 1)


def sample(
    key: jax.Array,
    cs: ChunkedIsosurface,
    n: int,
    *,
    density: Callable | None = None,
    normals: bool = False,
    _split: str = "proposals",
):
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
    normals : (n, 3) float32 unit normals, only with ``normals=True``
    info : ChunkedSampleInfo

    >>> import jax, isojax
    >>> cs = isojax.scale.isosurface(isojax.scale.sphere(32, chunks=16), 0.0)
    >>> pts, info = isojax.scale.sample(jax.random.key(0), cs, 1000)
    >>> pts.shape, int(info.chunk_counts.sum())
    ((1000, 3), 1000)
    """
    dask, _ = _dask()
    key = _check_key(key)
    _check_csurf(cs)
    n = _check_n(n)
    density = _check_density(density)
    if cs.is_empty or cs.mass.sum() <= 0:
        raise EmptySurfaceError(
            f"the isosurface F = {cs.level:g} has no boundary cells: nothing to sample"
        )
    key_data = np.asarray(jax.random.key_data(key), np.uint32)
    rng = _rng_from_key(key, _SALT_PICK)
    cv = cs.volume
    blocks = _halo_blocks(cv)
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
    if _split == "points":  # negative control only: n split on the proposal masses (biased)
        need = rng.multinomial(n, prob)
    while got < n:
        if _split == "points":
            per = [
                math.ceil((need[c] + 6 * math.sqrt(need[c]) + 16) / accept)
                for c in range(prob.size)
            ]
            per = np.where(need > 0, per, 0)
        else:
            left = n - got
            total = math.ceil((left + 6.0 * math.sqrt(left) + 64) / accept)
            per = rng.multinomial(total, prob)
        todo = [
            kept(cs.tables[c], key_data, (_SALT_SAMPLE, rounds, c), int(per[c]), normals, density)
            if cs.tables is not None
            else task(
                blocks[c][2],
                blocks[c][1],
                cv.spacing,
                cv.origin,
                cs.level,
                cv.scale,
                cs.options,
                key_data,
                (_SALT_SAMPLE, rounds, c),
                int(per[c]),
                normals,
                density,
            )
            for c in np.flatnonzero(per)
        ]
        out = _compute(todo)
        for c, (p, nr, cnt) in zip(np.flatnonzero(per), out, strict=True):
            if _split == "points":
                p = p[: need[c]]
                nr = None if nr is None else nr[: need[c]]
            pts_l.append(p)
            cid_l.append(np.full(p.shape[0], c, np.int32))
            if normals:
                nrm_l.append(nr)
            counts += cnt
        got = sum(p.shape[0] for p in pts_l)
        rounds += 1
        accept = float(np.clip(counts[2] / max(counts.sum(), 1), 1e-3, 1.0))
        if _split == "points":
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
    if normals:
        return pts[pick], np.concatenate(nrm_l)[pick], info
    return pts[pick], info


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
    (each chunk's estimator is the in-memory one; its key is ``fold_in(key,
    chunk)``). Returns an :class:`isojax.Estimate` (``value ± stderr``, floats)
    and the per-chunk values (C,).

    >>> import jax, isojax
    >>> cs = isojax.scale.isosurface(isojax.scale.sphere(32, radius=0.4, chunks=16), 0.0)
    >>> est, per_chunk = isojax.scale.integrate(jax.random.key(0), cs, 100_000)
    >>> bool(abs(est.value - 4 * 3.14159 * 0.4**2) < 0.01), per_chunk.shape
    (True, (8,))
    """
    dask, _ = _dask()
    key = _check_key(key)
    _check_csurf(cs)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if weights not in K.WEIGHTS:
        raise ValueError(f"weights must be one of {K.WEIGHTS}, got {weights!r}")
    if regions not in ("bbox", "face"):
        raise ValueError(f"integrate supports regions 'bbox' or 'face', got {regions!r}")
    per_region = max(2, -(-int(n) // (3 * max(cs.num_cells, 1))))
    key_data = np.asarray(jax.random.key_data(key), np.uint32)
    cv = cs.volume
    task = dask.delayed(_integrate_task, pure=True)
    blocks = _halo_blocks(cv)
    live = np.flatnonzero(cs.cells)
    kw = {"weights": weights, "regions": regions}
    out = _compute(
        [
            task(
                blocks[c][2],
                blocks[c][1],
                cv.spacing,
                cv.origin,
                cs.level,
                cv.scale,
                key_data,
                int(c),
                per_region,
                kw,
            )
            for c in live
        ]
    )
    values = np.zeros(cv.num_chunks)
    var = 0.0
    used = 0
    for c, (v, s2, m) in zip(live, out, strict=True):
        values[c] = v
        var += s2
        used += m
    est = Estimate(float(values.sum()), math.sqrt(var), used)
    return est, values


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


def sample_sharded(key: jax.Array, surf: Isosurface, n: int, *, devices=None, **kwargs):
    """:func:`isojax.sample` with every batch's proposals split over several devices.

    ``devices`` defaults to all CPU devices (see :func:`use_all_cores`). The
    points are bit-identical to ``isojax.sample(key, surf, n, **kwargs)`` for
    any number of devices: proposal ``j`` depends only on the key and ``j``.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.devices("cpu") if devices is None else devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    if kwargs.get("mode", "iid") != "iid":
        raise ValueError("sample_sharded draws i.i.d. points only (mode='iid')")
    # batches are powers of two: use the largest power-of-two number of devices
    devices = devices[: 1 << (len(devices).bit_length() - 1)]
    mesh = Mesh(np.array(devices), ("lanes",))
    return _sample_with(
        key,
        surf,
        n,
        kwargs,
        (NamedSharding(mesh, PartitionSpec("lanes")), NamedSharding(mesh, PartitionSpec())),
    )


def _sample_with(key, surf, n, kwargs, sharding):
    opts = {
        "density": None,
        "mode": "iid",
        "weights": "continuous",
        "regions": DEFAULT_REGIONS,
        "tiles": DEFAULT_TILES,
        "batch_size": 1 << 20,
        "progress": None,
    }
    normals = kwargs.pop("normals", False)
    unknown = set(kwargs) - set(opts)
    if unknown:
        raise TypeError(f"unexpected keyword arguments {sorted(unknown)}")
    opts.update(kwargs)
    pts, nrm, info = _sample(key, surf, n, *opts.values(), normals, sharding=sharding)
    return (pts, nrm, info) if normals else (pts, info)


# ----------------------------------------------------------------------------- Poisson disk


def _mps_task(block, offset, spacing, origin, level32, scale, opts, key_data, cid, r, fixed):
    from . import poisson as P

    surf = _chunk_surface(block, offset, spacing, origin, level32, scale)
    if surf is None:
        return np.zeros((0, 3)), None
    pd, info = P._poisson(
        _key_of(key_data, _SALT_MPS, cid),
        surf,
        r,
        None,
        1.0,
        opts["weights"],
        opts["regions"],
        opts["tiles"],
        None,
        fixed=fixed,
    )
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
    import time

    from . import poisson as P

    dask, _ = _dask()
    t0 = time.perf_counter()
    key = _check_key(key)
    _check_csurf(cs)
    r = P._check_radius(radius)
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
    for phase in range(8):
        todo, ids = [], []
        for c in np.flatnonzero((colour == phase) & (cs.cells > 0)):
            lo, hi = boxes[c][0] - reach, boxes[c][1] + reach
            near = points[np.all((points >= lo) & (points <= hi), axis=1)]
            todo.append(
                task(
                    blocks[c][2],
                    blocks[c][1],
                    cv.spacing,
                    cv.origin,
                    cs.level,
                    cv.scale,
                    cs.options,
                    key_data,
                    int(c),
                    r,
                    near,
                )
            )
            ids.append(c)
        out = _compute(todo)
        new = [p for p, _ in out]
        infos += [i for _, i in out if i is not None]
        added.append(int(sum(p.shape[0] for p in new)))
        if new:
            points = np.concatenate([points, *new])
    n = points.shape[0]
    total = lambda f: int(sum(getattr(i, f) for i in infos))  # noqa: E731
    info = P.PoissonDiskInfo(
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
    return P.PoissonDisk(points, np.full(n, r_w), r, 1.0, cv.scale), info
