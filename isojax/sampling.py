"""Unbiased random points on trilinear isosurfaces (the paper's Algorithms 1–2).

A proposal picks a region (a rectangle of one cell's chart domain) with
probability proportional to ``area x bound``, a uniform point ``(u, v)`` in it,
solves the chart ``t = -alpha/beta`` and keeps the point if it lies in the cell
and a uniform ``U`` satisfies ``U bound < phi_t / |n_t| * density``. Each
accepted point then has density ``density(p) / W`` with respect to area, where
``W = sum(area x bound)`` over all regions, whichever cell or chart produced it:
the weights ``phi_t`` of the three charts sum to one at every point. See
DESIGN §2 and the module docstring of :mod:`isojax._kernels`.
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
from ._alias import alias_table
from .surface import EmptySurfaceError, Isosurface

__all__ = ["sample", "sample_with_normals", "SampleInfo", "region_table", "RegionTable"]

DEFAULT_REGIONS = "bbox"
DEFAULT_TILES = 3
_CHUNK_CELLS = 1 << 14
_MAX_BATCH = 1 << 24


class SampleInfo(NamedTuple):
    """Counts of one sampling run (the paper's Table 1 columns).

    ``proposals = out_of_cell + rejected + accepted``. In i.i.d. mode the counts
    stop at the proposal that produced the n-th point, so they do not depend on
    the batch size. ``proposal_mass`` is ``W``: the area estimate is
    ``W * accepted / proposals`` (density 1).
    """

    proposals: int
    out_of_cell: int
    rejected: int
    accepted: int
    regions: int
    proposal_mass: float

    @property
    def acceptance(self) -> float:
        return self.accepted / max(self.proposals, 1)

    @property
    def out_of_cell_fraction(self) -> float:
        return self.out_of_cell / max(self.proposals, 1)

    @property
    def rejected_fraction(self) -> float:
        return self.rejected / max(self.proposals, 1)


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


def _check_options(weights: str, regions: str, tiles: int) -> int:
    if weights not in K.WEIGHTS:
        raise ValueError(f"weights must be one of {K.WEIGHTS}, got {weights!r}")
    if regions not in K.REGIONS:
        raise ValueError(f"regions must be one of {K.REGIONS}, got {regions!r}")
    if isinstance(tiles, bool) or not isinstance(tiles, int | np.integer) or not 1 <= tiles <= 16:
        raise ValueError(f"tiles must be an integer in [1, 16], got {tiles!r}")
    return int(tiles) if regions == "tiles" else 1


def _check_surface(surf) -> None:
    if not isinstance(surf, Isosurface):
        raise TypeError(f"expected an isojax.Isosurface, got {type(surf).__name__}")
    if isinstance(surf.corners, jax.core.Tracer):
        raise TypeError(
            "sample() draws a data-dependent number of proposals and cannot run under "
            "jit/vmap; use isojax.integrate for traced surfaces"
        )
    if bool(surf.overflow):
        raise ValueError("the isosurface table overflowed its capacity: rebuild it larger")
    if surf.is_empty:
        raise EmptySurfaceError(
            f"the isosurface F = {float(surf.level):g} has no boundary cells (the level is "
            "outside the volume's value range, or the volume is constant): nothing to sample"
        )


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
    _check_surface(surf)
    tiles = _check_options(weights, regions, tiles)
    key = (weights, regions, tiles)
    cache = _TABLES.setdefault(surf, {})
    if key in cache:
        return cache[key]

    table = build_table(
        K.to_numpy(surf.corners),
        K.to_numpy(surf.origin),
        K.to_numpy(surf.size),
        float(surf.level),
        K.to_numpy(surf.valid),
        weights=weights,
        regions=regions,
        tiles=tiles,
    )
    cache[key] = table
    return table


def build_table(
    corners, origin, size, level, valid=None, *, weights, regions, tiles
) -> RegionTable:
    """Region table of any list of trilinear boxes (numpy arrays, as in an Isosurface).

    ``valid=None``: all rows.
    Raises :class:`EmptySurfaceError` if no region has positive mass.
    """
    m = corners.shape[0]
    if valid is None:
        valid = np.ones(m, bool)
    per_cell = 3 * (tiles * tiles if regions == "tiles" else 1)
    chunk = min(_CHUNK_CELLS, 1 << max(0, math.ceil(math.log2(max(m, 1)))))

    def take(x, fill, i0, i1):
        out = np.full((chunk,) + x.shape[1:], fill, np.float32 if x.dtype != bool else bool)
        out[: i1 - i0] = x[i0:i1]
        return jnp.asarray(out)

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
            regions=regions,
            tiles=tiles,
            weights=weights,
        )
        launched.append((i0, rows, weight))
    rows_l, weight_l, cell_l = [], [], []
    for i0, rows, weight in launched:
        rows = K.to_numpy(rows).reshape(-1, K.ROW)
        weight = K.to_numpy(weight).ravel()
        keep = np.flatnonzero(weight > 0)
        rows_l.append(rows[keep])
        weight_l.append(weight[keep].astype(np.float64))
        cell_l.append((keep // per_cell + i0).astype(np.int64))
    rows = np.concatenate(rows_l) if rows_l else np.zeros((0, K.ROW), np.float32)
    weight = np.concatenate(weight_l) if weight_l else np.zeros(0)
    if weight.size == 0:
        raise EmptySurfaceError("no proposal region of the isosurface has positive area")
    log2 = max(1, math.ceil(math.log2(weight.size)))
    prob, alias = alias_table(weight, log2)
    # pad to the slot count: tables of similar size share one compiled kernel
    cols = np.zeros((K.ROW, 1 << log2), np.float32)
    cols[:, : rows.shape[0]] = rows.T
    return RegionTable(
        cols=tuple(jnp.asarray(c) for c in cols),
        weight=weight,
        cell=np.concatenate(cell_l),
        prob=jnp.asarray(prob),
        alias=jnp.asarray(alias),
        log2_slots=log2,
        weights=weights,
        regions=regions,
        tiles=tiles,
    )


def _check_key(key) -> jax.Array:
    if not isinstance(key, jax.Array):
        raise TypeError(
            f"key must be a JAX PRNG key (jax.random.key(seed)), got {type(key).__name__}"
        )
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"expected a single key, got a key array of shape {key.shape}")
        return key
    if key.dtype == jnp.uint32 and key.shape == (2,):  # legacy jax.random.PRNGKey
        return jax.random.wrap_key_data(key)
    raise TypeError("key must be a JAX PRNG key, e.g. jax.random.key(0)")


def ram_bytes() -> int:
    """Physical memory of this machine (1 TiB if the OS will not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 40


def _check_n(n, what="n") -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise TypeError(f"{what} must be a positive integer, got {n!r}")
    n = int(n)
    if n <= 0:
        raise ValueError(f"{what} must be a positive integer, got {n}")
    need = n * 3 * 4 * 2
    ram = ram_bytes()
    if need > 0.5 * ram:
        raise ValueError(
            f"{what}={n} points need about {need / 2**30:.1f} GiB, more than half of this "
            f"machine's {ram / 2**30:.1f} GiB: ask for fewer or sample in pieces"
        )
    return n


def _check_density(density):
    if density is not None and not callable(density):
        raise TypeError("density must be a function p -> value in [0, 1] of a point p (3,)")
    return density


def _check_phi(phi, codes) -> None:
    """Raise if the density left [0, 1] at a point on the surface."""
    if isinstance(phi, tuple):
        return
    v = K.to_numpy(phi)[codes > 0]
    if not np.all((v >= 0) & (v <= 1)):
        bad = v[~((v >= 0) & (v <= 1))][0]
        raise ValueError(
            f"density returned {float(bad):g} on the surface, outside [0, 1]: scale it into "
            "[0, 1], e.g. density=lambda p: f(p) / f_max"
        )


def _rng_from_key(key, salt: int) -> np.random.Generator:
    data = np.asarray(jax.random.key_data(jax.random.fold_in(key, salt)), dtype=np.uint32)
    return np.random.default_rng(data.tolist())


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
):
    """Like :func:`sample`, also returning unit normals ``(n, 3)`` (gradient direction)."""
    density = _frame.world_fn(_frame.of(surf), density)  # user functions see scanner points
    pts, nrm, info = _sample(
        key, surf, n, density, mode, weights, regions, tiles, batch_size, progress, True
    )
    return _frame.to_world(_frame.of(surf), pts), _frame.rotate(_frame.of(surf), nrm), info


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
        ``ValueError``.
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
    density = _frame.world_fn(_frame.of(surf), density)  # user functions see scanner points
    pts, _, info = _sample(
        key, surf, n, density, mode, weights, regions, tiles, batch_size, progress, False
    )
    return _frame.to_world(_frame.of(surf), pts), info


def _sample(
    key,
    surf,
    n,
    density,
    mode,
    weights,
    regions,
    tiles,
    batch_size,
    progress,
    normals,
    *,
    sharding=None,
):
    key = _check_key(key)
    n = _check_n(n)
    density = _check_density(density)
    if mode not in ("iid", "stratified"):
        raise ValueError(f"mode must be 'iid' or 'stratified', got {mode!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    table = region_table(surf, weights=weights, regions=regions, tiles=tiles)
    seeds = K.seeds_from_key(key)
    if mode == "stratified":
        return _stratified(key, table, seeds, n, density, batch_size, progress, normals)
    batch = min(_pow2_batch(batch_size), _pow2_batch(2 * n + 1024))
    draw, prob, alias, cols = K.draw_uniforms, table.prob, table.alias, table.cols
    if sharding is not None:  # (lanes, replicated): isojax.scale.sample_sharded
        draw = _sharded_draw(sharding[0])
        prob, alias, cols, seeds = jax.device_put((prob, alias, cols, seeds), sharding[1])
    out = np.empty((n, 3), np.float32)
    out_n = np.empty((n, 3), np.float32) if normals else None
    counts = np.zeros(3, np.int64)
    got, start = 0, 0

    def launch(start):
        slot, coin, xi, eta, u = draw(
            seeds, jnp.uint32(start & 0xFFFFFFFF), jnp.uint32(start >> 32), batch=batch
        )
        region = K.pick_regions(prob, alias, slot, coin, log2_slots=table.log2_slots)
        row = K.gather_rows(cols, region)
        return K.evaluate_batch(
            row, region, xi, eta, u, weights=weights, density=density, normals=normals
        )

    rate = 0.25  # running acceptance estimate, for deciding whether to dispatch ahead
    pending = launch(start)
    while got < n:
        # dispatch the next batch before the host work on this one (JAX runs it
        # asynchronously), unless this batch alone will very likely finish the job
        ahead = launch(start + batch) if (n - got) > 0.8 * rate * batch else None
        pts, nrm, codes, phi = pending
        codes = K.to_numpy(codes)
        _check_phi(phi, codes)
        idx = np.flatnonzero(codes == 2)
        take = min(idx.size, n - got)
        if take < idx.size or got + take == n:
            # count only up to the proposal that gave the n-th point
            codes = codes[: int(idx[take - 1]) + 1]
            idx = idx[:take]
        _take_rows(out, got, pts, idx)
        if normals:
            _take_rows(out_n, got, nrm, idx)
        counts += np.bincount(codes, minlength=3)
        got += take
        start += batch
        rate = max(counts[2] / max(counts.sum(), 1), 1e-3)
        if progress is not None:
            progress(got)
        if got == 0 and start >= 64 * batch:
            raise ValueError(
                f"no point was accepted in {start} proposals: the density is (almost) "
                "zero on the whole surface"
            )
        pending = ahead if ahead is not None else (launch(start) if got < n else None)
    info = _info(counts, table)
    return out, out_n, info


@functools.lru_cache(maxsize=8)
def _sharded_draw(lanes):
    """:func:`K.draw_uniforms` with its outputs split over devices (lane i: the same bits)."""
    return jax.jit(K.draw_uniforms.__wrapped__, static_argnames=("batch",), out_shardings=lanes)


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


def _take_rows(out, at, rows, idx):
    np.take(K.to_numpy(rows), idx, axis=0, out=out[at : at + idx.size])


def _stratified(key, table, seeds, n, density, batch_size, progress, normals):
    rng = _rng_from_key(key, 0x5747)
    q = n * table.weight / table.weight.sum()
    counts_r = np.floor(q).astype(np.int64)
    counts_r += rng.random(q.shape[0]) < (q - counts_r)
    region = np.repeat(np.arange(table.size, dtype=np.int32), counts_r)
    total = region.size
    chunk = _pow2_batch(batch_size)
    pts_l, nrm_l = [], []
    counts = np.zeros(3, np.int64)
    for s in range(0, total, chunk):
        part = region[s : s + chunk]
        if part.size < chunk:
            part = np.concatenate([part, np.full(chunk - part.size, -1, np.int32)])
        xi, eta, u = K.draw_given(seeds, jnp.uint32(s & 0xFFFFFFFF), batch=chunk)
        part = jnp.asarray(part)
        point, normal, codes, phi = K.evaluate_batch(
            K.gather_rows(table.cols, part),
            part,
            xi,
            eta,
            u,
            weights=table.weights,
            density=density,
            normals=normals,
        )
        codes = K.to_numpy(codes)
        _check_phi(phi, codes)
        codes = codes[: min(chunk, total - s)]
        idx = np.flatnonzero(codes == 2)
        pts_l.append(K.to_numpy(point)[idx])
        if normals:
            nrm_l.append(K.to_numpy(normal)[idx])
        counts += np.bincount(codes, minlength=3)
        if progress is not None:
            progress(int(counts[2]))
    pts = np.concatenate(pts_l) if pts_l else np.zeros((0, 3), np.float32)
    nrm = (np.concatenate(nrm_l) if nrm_l else np.zeros((0, 3), np.float32)) if normals else None
    info = _info(counts, table)
    return pts, nrm, info
