"""Chunked volumes: 3-D dask arrays with a voxel grid, from zarr, arrays or fields.

A :class:`ChunkedVolume` is a 3-D ``dask.array`` (from zarr, from any array, or
an analytic field evaluated chunk by chunk, never materialised) with a voxel
spacing and origin. It is the input of :mod:`isojax.scale`, which works on one
chunk at a time; :func:`isojax.load` of a ``.zarr`` store returns one.
Dask and zarr are optional (``pip install 'isojax[dask]'``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from .volume import Volume, _as_triple, _Grid

__all__ = [
    "ChunkedVolume",
    "chunked",
    "field_volume",
    "sphere",
    "torus",
    "open_zarr",
    "save_zarr",
]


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
