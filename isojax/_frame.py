"""Scanner orientation: the isometry between the sampler's frame and the scan's.

The kernels work on axis-aligned boxes: voxel ``(i, j, k)`` sits at
``origin + (i, j, k) * spacing`` (the *aligned* frame). A scan's affine adds a
rotation or flips ``R`` (orthonormal, the direction of each voxel axis in the
scanner's coordinates): the scanner position is ``origin + R @ ((i, j, k) * spacing)``.
Since ``R`` is an isometry about ``origin``, sampling stays exact: sample in the
aligned frame and map through ``p -> origin + R (p - origin)``; normals map by
``R``, distances, radii and areas do not change, and a reflection (``det R < 0``)
reverses the winding of triangles, which is undone so faces stay outward.

An :class:`~isojax.Isosurface` carries the frame as a static tuple (``frame``,
``None`` for the identity), so kernel shapes and compiled code do not change.
"""

from __future__ import annotations

import numpy as np

#: Largest |R^T R - I| entry accepted as orthonormal (float32 headers round to ~1e-7).
ORTHO_TOL = 1e-4


def as_direction(direction) -> np.ndarray | None:
    """A checked 3x3 orthonormal matrix, or ``None`` for the identity."""
    if direction is None:
        return None
    try:
        d = np.asarray(direction, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"direction must be a 3x3 matrix, got {direction!r}") from e
    if d.shape != (3, 3) or not np.all(np.isfinite(d)):
        raise ValueError(f"direction must be a finite 3x3 matrix, got shape {d.shape}")
    err = np.abs(d.T @ d - np.eye(3)).max()
    if err > ORTHO_TOL:
        raise ValueError(
            "direction must be orthonormal (a rotation, possibly with flips): its columns "
            f"deviate from unit and mutually perpendicular vectors by {err:.3g}. A grid with "
            "shear (e.g. a CT gantry tilt) cannot be sampled as axis-aligned voxels; resample "
            "it onto an orthogonal grid first"
        )
    if np.array_equal(d, np.eye(3)):
        return None
    return d


def split_affine(affine, where: str = "affine"):
    """``(spacing, direction, origin)`` of a 4x4 (or 3x4) voxel-to-world affine.

    Columns of the 3x3 part are ``direction[:, i] * spacing[i]``; shear is refused.
    """
    a = np.asarray(affine, dtype=np.float64)
    if a.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: expected a finite 4x4 voxel-to-world matrix, got {a.shape}")
    m = a[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    if np.any(spacing <= 0):
        raise ValueError(f"{where}: a voxel axis has zero length in the affine {m.tolist()}")
    direction = m / spacing
    try:
        direction = as_direction(direction)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    return spacing, direction, a[:3, 3].copy()


def make(direction: np.ndarray | None, origin) -> tuple | None:
    """The static tuple stored on an Isosurface: 9 entries of R, then the pivot."""
    if direction is None:
        return None
    return tuple(float(x) for x in np.asarray(direction).ravel()) + tuple(
        float(x) for x in np.asarray(origin).ravel()
    )


def _parts(frame):
    r = np.asarray(frame[:9], np.float64).reshape(3, 3)
    return r, np.asarray(frame[9:], np.float64)


def to_world(frame, points, dtype=None):
    """Aligned-frame points ``(..., 3)`` to scanner coordinates (``frame=None``: unchanged)."""
    if frame is None:
        return points
    r, o = _parts(frame)
    p = np.asarray(points, np.float64)
    out = (p - o) @ r.T + o
    return out.astype(dtype if dtype is not None else np.asarray(points).dtype)


def from_world(frame, points):
    """Scanner points back to the aligned frame (float64)."""
    if frame is None:
        return np.asarray(points, np.float64)
    r, o = _parts(frame)
    return (np.asarray(points, np.float64) - o) @ r + o


def rotate(frame, vectors):
    """Normals or directions ``(..., 3)`` to scanner axes."""
    if frame is None:
        return vectors
    r, _ = _parts(frame)
    return (np.asarray(vectors, np.float64) @ r.T).astype(np.asarray(vectors).dtype)


def flips(frame) -> bool:
    """Whether the frame is a reflection (triangles must be rewound)."""
    return frame is not None and np.linalg.det(_parts(frame)[0]) < 0


def world_fn(frame, fn, *, normals: bool = False):
    """Wrap a user function of scanner points so that the kernels can call it with
    aligned points (jax.numpy, traceable): ``fn(p)`` or ``fn(p, normal, *rest)``."""
    if frame is None or fn is None:
        return fn
    import jax.numpy as jnp

    r, o = _parts(frame)
    rj, oj = jnp.asarray(r, jnp.float32), jnp.asarray(o, jnp.float32)

    def p_world(p):
        return (p - oj) @ rj.T + oj

    if normals:

        def wrapped(p, normal, *rest):
            return fn(p_world(p), normal @ rj.T, *rest)

    else:

        def wrapped(p, *rest):
            return fn(p_world(p), *rest)

    return wrapped


def mesh_to_world(frame, mesh, vertices=None):
    """A trimesh built in the aligned frame, moved to scanner coordinates in place.

    ``vertices``: the scanner-frame vertices if known exactly (the samples of a
    restricted Delaunay mesh), else they are mapped. A reflection rewinds the
    faces, so they stay outward; ``metadata["crossings"]`` is mapped too.
    """
    if frame is None:
        return mesh
    if vertices is None:
        vertices = to_world(frame, np.asarray(mesh.vertices, np.float64), np.float64)
    mesh.vertices = np.asarray(vertices, np.float64)
    if flips(frame):
        mesh.faces = np.asarray(mesh.faces)[:, ::-1].copy()
    xs = mesh.metadata.get("crossings")
    if xs is not None:
        mesh.metadata["crossings"] = to_world(frame, np.asarray(xs, np.float64), np.float64)
    return mesh


def of(surf) -> tuple | None:
    """The frame of an Isosurface (``None`` for anything without one)."""
    return getattr(surf, "frame", None)


def result_to_world(frame, pd, info):
    """``(PoissonDisk, info)`` with the samples moved to scanner coordinates."""
    if frame is None:
        return pd, info
    import dataclasses

    return dataclasses.replace(pd, points=to_world(frame, pd.points, np.float64)), info
