"""The boundary-cell table of an isosurface ``F = c``.

:func:`isosurface` finds every cell of a :class:`~isojax.Volume` whose corner
range straddles the level and stores it as flat arrays: ``origin (M, 3)`` and
``size (M, 3)`` of the box in world units and its 8 corner values ``(M, 8)``
(corner index ``dx + 2 dy + 4 dz``). The same representation serves any
axis-aligned trilinear box: voxels here, and later Poisson-disk grid pieces and
gap-filling fragments.

Two paths build it:

- eagerly (concrete values and level): a slab-by-slab numpy pass, so temporary
  memory is bounded by a slab and the table is proportional to the boundary
  cells, not the volume;
- under ``jit``/``vmap`` (traced values or level): a dense pass with a fixed
  ``capacity``; cells beyond it are dropped and ``overflow`` is set, so that one
  compiled function serves many levels or many volumes of one shape.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._kernels import to_device, to_numpy
from .volume import Volume

__all__ = ["Isosurface", "isosurface", "EmptySurfaceError"]

_SLAB_CELLS = 1 << 22  # cells per numpy slab when scanning a volume
_COMPILED_SCAN = 1 << 23  # voxels from which the scan is compiled (isojax._scan)


class EmptySurfaceError(ValueError):
    """Raised when a sampler is asked for points on an isosurface with no cells."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Isosurface:
    """Boundary cells of ``F = level``; a pytree (arrays are leaves).

    Attributes
    ----------
    origin : (M, 3) float32, world position of each cell's corner 0
    size : (M, 3) float32, each cell's edge lengths (world units)
    corners : (M, 8) float32, the field at the corners, index ``dx + 2 dy + 4 dz``
    level : () float32, the level ``c`` (possibly nudged, see ``level_shift``)
    valid : (M,) bool, False for padding slots of a fixed-capacity table
    overflow : () bool, True if a fixed capacity dropped boundary cells
    scale : float (static), world length of the normalised unit (longest box edge)
    level_shift : float (static), how far ``level`` was moved off the data values
    frame : tuple or None (static), the volume's orientation (``isojax._frame``):
        cells are stored axis-aligned, results are mapped to scanner coordinates
    inside : "below", "above" or None (static), which side of the level the
        volume's border suggests is inside (:func:`border_inside`); what
        ``inside="auto"`` means for meshes and normals (None: no guess, traced)
    """

    origin: jax.Array
    size: jax.Array
    corners: jax.Array
    level: jax.Array
    valid: jax.Array
    overflow: jax.Array
    scale: float = dataclasses.field(default=1.0, metadata=dict(static=True))
    level_shift: float = dataclasses.field(default=0.0, metadata=dict(static=True))
    frame: tuple | None = dataclasses.field(default=None, metadata=dict(static=True))
    inside: str | None = dataclasses.field(default=None, metadata=dict(static=True))

    @property
    def num_slots(self) -> int:
        """Number of table rows ``M``, padding slots (``valid`` False) included."""
        return int(self.corners.shape[0])

    @property
    def num_cells(self) -> int:
        """The table's rows ``M``, padding included: an alias of :attr:`num_slots`
        (kept for compatibility); the real boundary cells are :attr:`num_boundary_cells`."""
        return self.num_slots

    @property
    def num_boundary_cells(self) -> int:
        """Number of real boundary cells (``valid`` rows); concrete tables only."""
        return int(np.count_nonzero(np.asarray(self.valid)))

    def count(self):
        """Number of real boundary cells (an array under jit)."""
        return jnp.sum(self.valid)

    @property
    def is_empty(self) -> bool:
        return not bool(np.any(np.asarray(self.valid)))

    def __repr__(self) -> str:
        try:
            lvl = f"{float(self.level):g}"
            cnt = int(np.sum(np.asarray(self.valid)))
        except (TypeError, jax.errors.ConcretizationTypeError):
            lvl, cnt = "<traced>", "<traced>"
        return f"Isosurface(level={lvl}, cells={cnt}, slots={self.num_slots})"


def _check_level(level) -> float:
    try:
        c = float(level)
    except (TypeError, ValueError) as e:
        raise TypeError(f"level must be a real number, got {level!r}") from e
    if not np.isfinite(c):
        raise ValueError(f"level must be finite, got {c}")
    return c


def _slabs(nx: int, ny: int, nz: int):
    per_slab = max(1, _SLAB_CELLS // ((ny - 1) * (nz - 1)))
    for i0 in range(0, nx - 1, per_slab):
        yield i0, min(nx - 1, i0 + per_slab)


def _has_value(values: np.ndarray, c: np.float32) -> bool:
    """Whether any grid value equals c (slab by slab, to bound temporaries)."""
    return any(bool(np.any(values[i0 : i1 + 1] == c)) for i0, i1 in _slabs(*values.shape))


def _scan(values: np.ndarray, c: np.float32) -> np.ndarray:
    """Flat indices of the cells whose corner range contains c (not all equal to it)."""
    nx, ny, nz = values.shape
    if nx * ny * nz >= _COMPILED_SCAN and type(values) is np.ndarray and values.dtype.isnative:
        from ._scan import scan_cells  # numba: its import and start pay off only here

        return scan_cells(values, c)
    found = []
    for i0, i1 in _slabs(nx, ny, nz):
        block = np.asarray(values[i0 : i1 + 1], dtype=np.float32)
        # min and max over the 8 corners, one axis at a time
        lo = np.minimum(block[:-1], block[1:])
        hi = np.maximum(block[:-1], block[1:])
        lo = np.minimum(lo[:, :-1], lo[:, 1:])
        hi = np.maximum(hi[:, :-1], hi[:, 1:])
        lo = np.minimum(lo[:, :, :-1], lo[:, :, 1:])
        hi = np.maximum(hi[:, :, :-1], hi[:, :, 1:])
        mask = (lo <= c) & (hi >= c) & ~((lo == c) & (hi == c))
        idx = np.flatnonzero(mask)
        if idx.size:
            found.append(idx + i0 * (ny - 1) * (nz - 1))
    return np.concatenate(found) if found else np.zeros(0, np.int64)


def _gather(values, idx, cell_shape, spacing, origin):
    i, j, k = np.unravel_index(idx, cell_shape)
    corners = np.empty((idx.size, 8), np.float32)
    for n, (dx, dy, dz) in enumerate(
        (dx, dy, dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)
    ):
        corners[:, n] = values[i + dx, j + dy, k + dz]
    ijk = np.stack([i, j, k], axis=1).astype(np.float64)
    org = (origin + ijk * spacing).astype(np.float32)
    size = np.broadcast_to(spacing.astype(np.float32), (idx.size, 3)).copy()
    return org, size, corners


def _pad(arr: np.ndarray, capacity: int, fill=0):
    out = np.full((capacity,) + arr.shape[1:], fill, dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out


def border_inside(values, level) -> str:
    """``"above"`` if most samples on the volume's border are below ``level`` (an object
    brighter than its background, e.g. CT), else ``"below"`` (e.g. signed distances)."""
    v = values
    border = np.concatenate(
        [np.ravel(x) for x in (v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1])]
    )
    return "above" if np.mean(border < float(level)) >= 0.5 else "below"


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def isosurface(vol: Volume, level, *, capacity: int | None = None) -> Isosurface:
    """Boundary-cell table of the isosurface ``F = level`` of ``vol``.

    Parameters
    ----------
    vol : Volume
    level : float (or a traced scalar under ``jit``/``vmap``)
    capacity : int, optional
        Fixed number of table slots. Required when ``level`` or the volume's
        values are traced; otherwise the table is padded to it (and a
        ``ValueError`` is raised if there are more boundary cells).

    Returns
    -------
    Isosurface
        Cells whose corner range contains the level, excluding cells whose 8
        values all equal it (no surface there, the paper's degenerate case).
        An empty table (``surf.is_empty``) is a valid result: its area is 0 and
        samplers raise :class:`EmptySurfaceError`.

    Notes
    -----
    If a grid value equals the level exactly (common with integer CT data and
    integer levels), a whole cell face can lie in the surface and be shared by
    two cells. The eager path then moves the level by a relative ``2**-20``
    (about 1e-6; ``surf.level_shift`` records it) so that no grid value equals
    it; the surface moves by about that much over the gradient.

    >>> import isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    >>> surf.num_cells > 0
    True
    """
    if not isinstance(vol, Volume):
        raise TypeError(f"isosurface expects an isojax.Volume, got {type(vol).__name__}")
    if capacity is not None:
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity}")
    cell_shape = tuple(s - 1 for s in vol.shape)
    if _is_traced(level) or _is_traced(vol.values):
        if capacity is None:
            raise ValueError(
                "isosurface() under jit/vmap needs a fixed capacity=... (number of table "
                "slots), since the number of boundary cells depends on traced data"
            )
        return _isosurface_traced(vol, level, capacity, cell_shape)

    c = _check_level(level)
    values = vol.values
    c32 = np.float32(c)
    shift = 0.0
    if _has_value(values, c32):
        lo, hi = vol.value_range()
        delta = max(abs(c), 1e-3 * (hi - lo), 1e-30) * 2.0**-20
        for _ in range(60):
            c32 = np.float32(c + delta)
            if c32 != np.float32(c) and not _has_value(values, c32):
                break
            delta *= 2.0
        shift = float(c32) - c
    idx = _scan(values, c32)
    org, size, corners = _gather(values, idx, cell_shape, vol.spacing, vol.origin)
    m = idx.size
    if capacity is not None and m > capacity:
        raise ValueError(f"the isosurface has {m} boundary cells, more than capacity={capacity}")
    surf = Isosurface(
        origin=to_device(org, np.float32),
        size=to_device(size, np.float32),
        corners=to_device(corners, np.float32),
        level=to_device(c32, np.float32),
        valid=to_device(np.ones(m, bool)),
        overflow=to_device(False),
        scale=vol.scale,
        level_shift=shift,
        frame=vol.frame,
        inside=border_inside(values, c),
    )
    return surf if capacity is None else padded(surf, capacity)


def padded(surf: Isosurface, capacity: int) -> Isosurface:
    """A concrete table with ``capacity`` slots: its rows, then invalid padding rows."""
    m = surf.num_slots
    if capacity < m:
        raise ValueError(f"capacity {capacity} is below the table's {m} slots")
    if capacity == m:
        return surf
    return dataclasses.replace(
        surf,
        origin=to_device(_pad(to_numpy(surf.origin), capacity)),
        size=to_device(_pad(to_numpy(surf.size), capacity, 1)),
        corners=to_device(_pad(to_numpy(surf.corners), capacity)),
        valid=to_device(_pad(to_numpy(surf.valid), capacity, False)),
    )


def _isosurface_traced(vol: Volume, level, capacity: int, cell_shape) -> Isosurface:
    v = jnp.asarray(vol.values, jnp.float32)
    c = jnp.asarray(level, jnp.float32)
    nx, ny, nz = vol.shape
    views = [
        v[dx : nx - 1 + dx, dy : ny - 1 + dy, dz : nz - 1 + dz]
        for dz in (0, 1)
        for dy in (0, 1)
        for dx in (0, 1)
    ]
    vmin = functools.reduce(jnp.minimum, views)
    vmax = functools.reduce(jnp.maximum, views)
    mask = ((vmin <= c) & (vmax >= c) & ~((vmin == c) & (vmax == c))).ravel()
    count = jnp.sum(mask)
    (idx,) = jnp.nonzero(mask, size=capacity, fill_value=0)
    valid = jnp.arange(capacity) < count
    corners = jnp.stack([view.ravel()[idx] for view in views], axis=1)
    i, j, k = jnp.unravel_index(idx, cell_shape)
    ijk = jnp.stack([i, j, k], axis=1).astype(jnp.float32)
    sp = jnp.asarray(vol.spacing, jnp.float32)
    org = jnp.asarray(vol.origin, jnp.float32)[None, :] + ijk * sp[None, :]
    size = jnp.broadcast_to(sp, (capacity, 3))
    return Isosurface(
        origin=org,
        size=size,
        corners=corners,
        level=c,
        valid=valid,
        overflow=count > capacity,
        scale=vol.scale,
        level_shift=0.0,
        frame=vol.frame,
    )
