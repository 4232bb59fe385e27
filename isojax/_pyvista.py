"""pyvista interop: isojax results as pyvista datasets, pyvista images as Volumes.

pyvista (with VTK; the ``pyvista`` extra) is optional and imported only inside these
functions: ``import isojax`` never loads it.

Index order: a :class:`~isojax.Volume` stores ``values[i, j, k]`` with x first;
VTK numbers the points of an image with x fastest, point ``i + nx * (j + ny * k)``,
which is the Fortran-order ravel of ``values``. Geometry: VTK's
``index_to_physical_matrix`` (``direction_matrix @ diag(spacing)``, then the
origin; pyvista >= 0.45) is the volume's :attr:`~isojax.Volume.affine`, so an
oriented scan overlays in world coordinates.
"""

from __future__ import annotations

import sys

import numpy as np

__all__ = ["image", "to_pyvista", "volume_arrays"]


def _pv():
    try:
        import pyvista as pv
    except ImportError as e:
        raise ImportError(
            "isojax's pyvista interop needs pyvista, which is not installed: "
            "pip install 'isojax[pyvista]' (or pip install pyvista)"
        ) from e
    if not hasattr(pv.ImageData, "direction_matrix"):
        raise ImportError(
            f"isojax's pyvista interop needs pyvista >= 0.45 (ImageData.direction_matrix), "
            f"found {pv.__version__}: pip install -U pyvista"
        )
    return pv


def _points(name: str, a, n: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a numeric (n, 3) array, got {type(a).__name__}") from e
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} rows, the points {n}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _add_point_data(poly, n: int, normals, arrays: dict) -> None:
    for key, values in arrays.items():
        arr = np.asarray(values)
        if arr.ndim == 0 or arr.shape[0] != n:
            raise ValueError(f"point data {key!r} needs one entry per point ({n}), got {arr.shape}")
        poly.point_data[key] = arr
    if normals is not None:
        poly.point_data["Normals"] = _points("normals", normals, n)
        poly.point_data.active_normals_name = "Normals"


def to_pyvista(obj, normals=None, *, name: str = "values", **point_data):
    """An isojax object as a pyvista dataset, in the same world coordinates.

    Parameters
    ----------
    obj : Volume, trimesh.Trimesh, PoissonDisk, or (n, 3) points
        * :class:`~isojax.Volume` -> ``pyvista.ImageData`` with its shape,
          spacing, origin and ``direction_matrix`` (:meth:`Volume.to_pyvista`);
          the values are the point data ``name`` (active scalars), so
          ``image.points`` are the voxels' world positions
          ``vol.affine @ (i, j, k, 1)``.
        * a mesh (:func:`~isojax.restricted_delaunay`, ``isojax mesh``) ->
          ``pyvista.PolyData`` of its triangles (winding kept), with its
          ``vertex_attributes`` as point data.
        * :class:`~isojax.PoissonDisk` -> a point cloud with point data ``radius``
          (world units).
        * points ``(n, 3)`` (e.g. from :func:`~isojax.sample_with_normals`) -> a
          point cloud (one vertex cell per point).
    normals : (n, 3) array, optional
        For meshes and points: unit normals, stored as the active point normals
        ``"Normals"`` (trimesh computes vertex normals on demand; pass
        ``mesh.vertex_normals`` to carry them).
    name : str
        For a Volume: the name of the values array.
    **point_data : (n,) or (n, c) arrays
        For meshes and points: more arrays, one row per point.

    >>> import numpy as np, isojax
    >>> vol = isojax.Volume.from_affine(np.zeros((4, 3, 2)), np.diag([-2.0, 1.0, 1.0, 1.0]))
    >>> image = isojax.to_pyvista(vol)
    >>> image.dimensions, image.active_scalars_name, image.points[1].tolist()
    ((4, 3, 2), 'values', [-2.0, 0.0, 0.0])
    >>> back = isojax.Volume.from_pyvista(image)
    >>> np.array_equal(back.affine, vol.affine)
    True
    """
    pv = _pv()
    # Types are told apart without importing their modules (isojax.volume imports this
    # one; trimesh and isojax.poisson are heavy): an object of a module not yet
    # imported cannot be an instance of its classes.
    if callable(getattr(obj, "to_pyvista", None)):  # a Volume
        if normals is not None or point_data:
            raise ValueError("a Volume takes no normals or point data (only name=)")
        return obj.to_pyvista(name=name)
    if callable(getattr(obj, "to_volume", None)):  # a ChunkedVolume
        raise TypeError("to_pyvista needs a Volume in memory: call .to_volume() first")
    trimesh = sys.modules.get("trimesh")
    if trimesh is not None and isinstance(obj, trimesh.Trimesh):
        vertices = _points("mesh vertices", obj.vertices)
        faces = np.asarray(obj.faces, dtype=np.int64).reshape(-1, 3)
        poly = pv.PolyData.from_regular_faces(vertices, faces)
        arrays = {k: v for k, v in obj.vertex_attributes.items() if k not in point_data}
        _add_point_data(poly, len(vertices), normals, {**arrays, **point_data})
        return poly
    poisson = sys.modules.get("isojax.poisson")
    if poisson is not None and isinstance(obj, poisson.PoissonDisk):
        if "radius" in point_data:
            raise ValueError("a PoissonDisk brings its own 'radius' point data")
        point_data = {"radius": np.asarray(obj.radii, np.float64), **point_data}
        obj = obj.points
    if isinstance(obj, np.ndarray | list | tuple) or hasattr(obj, "__array__"):
        pts = _points("points", obj)
        poly = pv.PolyData(pts)
        _add_point_data(poly, len(pts), normals, point_data)
        return poly
    raise TypeError(
        "to_pyvista takes a Volume, a trimesh.Trimesh, a PoissonDisk or (n, 3) points, "
        f"got {type(obj).__name__}"
    )


def image(values, spacing, origin, direction, name: str):
    """A ``pyvista.ImageData`` of ``values[i, j, k]`` (x fastest in VTK's order)."""
    pv = _pv()
    grid = pv.ImageData(
        dimensions=np.shape(values),
        spacing=tuple(float(s) for s in spacing),
        origin=tuple(float(o) for o in origin),
        direction_matrix=np.eye(3) if direction is None else direction,
    )
    grid.point_data[name] = np.asarray(values).ravel(order="F")
    grid.set_active_scalars(name)
    return grid


def volume_arrays(image, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(values[i, j, k], affine)`` of a ``pyvista.ImageData`` (or ``vtkImageData``):
    the backend of :meth:`isojax.Volume.from_pyvista`."""
    pv = _pv()
    from vtkmodules.vtkCommonDataModel import vtkImageData

    if not isinstance(image, pv.ImageData):
        if not isinstance(image, vtkImageData):
            raise ValueError(
                f"Volume.from_pyvista needs a pyvista.ImageData (a regular grid), got "
                f"{type(image).__name__}; resample it onto one first (e.g. "
                "pyvista.ImageData(...).sample(dataset))"
            )
        image = pv.wrap(image)
    points = list(image.point_data.keys())
    cells = list(image.cell_data.keys())
    if name is None:
        name = image.point_data.active_scalars_name
        if name is None and len(points) == 1:
            name = points[0]
        if name is None:
            if not points and cells:
                raise ValueError(
                    f"the image has cell data only ({', '.join(cells)}); a Volume's samples "
                    "sit at the grid's points: convert with image.cell_data_to_point_data() "
                    "(it averages) or build the image with the values as point data"
                )
            if not points:
                raise ValueError("the image has no point data: nothing to make a Volume of")
            raise ValueError(
                f"the image has several point arrays ({', '.join(points)}) and none is "
                "active: choose one with name="
            )
    if name not in points:
        if name in cells:
            raise ValueError(
                f"{name!r} is cell data (one value per voxel cell); a Volume's samples sit "
                "at the grid's points: convert with image.cell_data_to_point_data()"
            )
        raise ValueError(f"no point array {name!r} in the image; it has: {points or 'none'}")
    arr = np.asarray(image.point_data[name])
    if arr.ndim != 1:
        raise ValueError(
            f"point array {name!r} has {arr.shape[1]} components per point; a Volume holds "
            f"one: pass one component, e.g. image.point_data[{name!r}][:, 0]"
        )
    dims = tuple(int(d) for d in image.dimensions)
    values = np.array(arr.reshape(dims, order="F"))  # a copy: independent of VTK's memory
    affine = np.array(image.index_to_physical_matrix, dtype=np.float64)
    # the first point has the structured index `offset` (extent minimum), not 0
    affine[:3, 3] = (affine @ np.append(np.asarray(image.offset, np.float64), 1.0))[:3]
    return values, affine
