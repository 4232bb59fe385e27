"""Scalar volumes on a regular grid and the paper's normalised unit.

A :class:`Volume` is a 3-D array of samples ``values[i, j, k]`` at the world
positions ``origin + direction @ ((i, j, k) * spacing)`` (x first, as NRRD and
NIfTI store them); ``direction`` is a rotation or flips (orthonormal, identity
by default), so ``vol.affine`` is the scan's voxel-to-scanner matrix. Between
samples the field is the trilinear interpolant. The kernels work in the
*aligned* frame ``origin + (i, j, k) * spacing`` and every result is mapped
through the isometry (:mod:`isojax._frame`); :meth:`Volume.aligned` drops the
orientation for work in voxel-aligned coordinates.

The paper quotes every radius in a *normalised* unit in which the longest edge
of the volume's bounding box is 1. :meth:`Volume.to_unit` and
:meth:`Volume.to_world` convert points both ways, and :meth:`Volume.normalized`
returns the same field re-expressed in that unit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from . import _frame

__all__ = ["Volume"]


def _as_triple(name: str, x, *, positive: bool) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be 3 numbers, got {x!r}") from e
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 entries (x, y, z), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive in every axis, got {arr.tolist()}")
    return arr


def _check_values(values):
    if isinstance(values, jax.core.Tracer):
        # traced under jit/vmap: shape and dtype can be checked, values cannot
        if values.ndim != 3 or min(values.shape) < 2:
            raise ValueError(
                f"volume values must be a 3-D array with >= 2 samples per axis, "
                f"got shape {values.shape}"
            )
        if not (
            jnp.issubdtype(values.dtype, jnp.integer) or jnp.issubdtype(values.dtype, jnp.floating)
        ):
            raise TypeError(f"volume values must be real numbers, got dtype {values.dtype}")
        return values
    arr = np.asarray(values)
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise TypeError(
            f"volume values must be a real integer or floating-point array, got dtype {arr.dtype}"
        )
    if arr.ndim != 3:
        raise ValueError(f"volume values must be a 3-D array, got {arr.ndim}-D shape {arr.shape}")
    if min(arr.shape) < 2:
        raise ValueError(
            f"volume needs at least 2 samples along every axis to have cells, got shape {arr.shape}"
        )
    if np.issubdtype(arr.dtype, np.floating):
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"volume values contain {int(bad.sum())} NaN/inf entries (first at index {idx}); "
                "replace them (e.g. np.nan_to_num) before extracting an isosurface"
            )
    return arr


class _Grid:
    """Geometry of a regular grid with ``shape``, ``spacing`` and ``origin`` (shared by
    :class:`Volume` and :class:`isojax.scale.ChunkedVolume`)."""

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.values.shape)

    @property
    def extent(self) -> np.ndarray:
        """Edge lengths ``(shape - 1) * spacing`` of the bounding box, world units."""
        return (np.asarray(self.shape) - 1) * self.spacing

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` array: min and max corners of the box around the grid, world units
        (for an oriented volume, the axis-aligned box around its 8 corners)."""
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        pts = self._world(self.origin + corners * self.extent)
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    @property
    def scale(self) -> float:
        """Longest bounding-box edge in world units: one normalised unit."""
        return float(self.extent.max())

    @property
    def frame(self) -> tuple | None:
        """The orientation as stored on an Isosurface (``None``: axis-aligned)."""
        return _frame.make(getattr(self, "direction", None), self.origin)

    def _world(self, aligned) -> np.ndarray:
        return _frame.to_world(self.frame, np.asarray(aligned, np.float64))

    def to_unit(self, points) -> np.ndarray:
        """World points ``(..., 3)`` to the normalised unit (grid's box at 0, along its
        axes, longest edge 1)."""
        return (_frame.from_world(self.frame, points) - self.origin) / self.scale

    def to_world(self, points) -> np.ndarray:
        """Normalised points ``(..., 3)`` back to world coordinates."""
        return self._world(np.asarray(points, dtype=np.float64) * self.scale + self.origin)


@dataclasses.dataclass(frozen=True, eq=False)
class Volume(_Grid):
    """Samples of a scalar field on a regular, axis-aligned grid.

    Parameters
    ----------
    values : (nx, ny, nz) array of integers or floats
        ``values[i, j, k]`` is the field at ``origin + (i, j, k) * spacing``.
        NaN or inf are rejected.
    spacing : 3 positive floats, or one
        Voxel size along x, y, z in world units (e.g. mm). Anisotropic spacing is
        handled exactly.
    origin : 3 floats
        World position of sample ``(0, 0, 0)``.
    direction : 3x3 orthonormal matrix, optional
        Column ``i`` is the world direction of voxel axis ``i`` (a rotation,
        possibly with flips; the scan's orientation). Default: the identity.
        Sample ``(i, j, k)`` is at ``origin + direction @ ((i, j, k) * spacing)``.
        Results (points, normals, meshes) come out in these coordinates; shear
        is refused. :meth:`from_affine` builds a volume from a 4x4 affine.

    >>> import numpy as np, isojax
    >>> vol = isojax.Volume(np.zeros((5, 4, 3)), spacing=(1.0, 2.0, 0.5))
    >>> vol.extent.tolist(), vol.scale
    ([4.0, 6.0, 1.0], 6.0)
    """

    values: np.ndarray
    spacing: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(3))
    origin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "values", _check_values(self.values))
        object.__setattr__(self, "spacing", _as_triple("spacing", self.spacing, positive=True))
        object.__setattr__(self, "origin", _as_triple("origin", self.origin, positive=False))
        object.__setattr__(self, "direction", _frame.as_direction(self.direction))

    @classmethod
    def from_affine(cls, values, affine) -> Volume:
        """A volume whose sample ``(i, j, k)`` is at ``affine @ (i, j, k, 1)``.

        The 3x3 part must be a rotation/flips times per-axis spacing (no shear).

        >>> import numpy as np, isojax
        >>> vol = isojax.Volume.from_affine(np.zeros((3, 3, 3)), np.diag([-2.0, 3.0, 1.5, 1.0]))
        >>> vol.spacing.tolist(), vol.bounds.tolist()
        ([2.0, 3.0, 1.5], [[-4.0, 0.0, 0.0], [0.0, 6.0, 3.0]])
        """
        spacing, direction, origin = _frame.split_affine(affine)
        return cls(values, spacing=spacing, origin=origin, direction=direction)

    @classmethod
    def from_pyvista(cls, image, name: str | None = None) -> Volume:
        """A volume from a ``pyvista.ImageData`` (needs pyvista >= 0.45, the ``pyvista``
        extra): its point array ``name`` (default: the active scalars, or the only
        point array), origin, spacing and ``direction_matrix``; the inverse of
        :func:`isojax.to_pyvista`. VTK's x-fastest point order becomes
        ``values[i, j, k]``. Cell data, arrays of several components and grids
        other than ImageData are refused with the reason (examples in
        :mod:`isojax._pyvista`, run by ``tests/test_pyvista.py``).
        """
        from ._pyvista import volume_arrays

        values, affine = volume_arrays(image, name)
        return cls.from_affine(values, affine)

    def to_pyvista(self, name: str = "values"):
        """This volume as a ``pyvista.ImageData`` (see :func:`isojax.to_pyvista`): shape,
        spacing, origin, ``direction_matrix``, and the values as point data ``name``."""
        from ._pyvista import image

        return image(self.values, self.spacing, self.origin, self.direction, name)

    @property
    def affine(self) -> np.ndarray:
        """The 4x4 voxel-index-to-world matrix ``[[direction * spacing, origin], [0, 1]]``."""
        a = np.eye(4)
        d = np.eye(3) if self.direction is None else self.direction
        a[:3, :3] = d * self.spacing
        a[:3, 3] = self.origin
        return a

    def aligned(self) -> Volume:
        """The same grid without its orientation: voxel ``(i, j, k)`` at
        ``origin + (i, j, k) * spacing`` (voxel-aligned coordinates)."""
        return Volume(self.values, spacing=self.spacing, origin=self.origin)

    def normalized(self) -> Volume:
        """The same field with origin 0, axis-aligned, and the longest bounding-box edge 1."""
        return Volume(self.values, spacing=self.spacing / self.scale, origin=np.zeros(3))

    def value_range(self) -> tuple[float, float]:
        return float(self.values.min()), float(self.values.max())

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:g}" for s in self.spacing)
        oriented = "" if self.direction is None else ", oriented"
        return f"Volume(shape={self.shape}, dtype={self.values.dtype}, spacing=({sp}){oriented})"
