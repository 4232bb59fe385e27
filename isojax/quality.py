"""Reference meshes and mesh-quality metrics (the paper's Table 2).

- :func:`marching_cubes`: a reference mesh of the *same* trilinear interpolant
  as an :class:`~isojax.Isosurface` table, extracted on a grid refined
  ``refine`` times per cell edge, brick by brick (memory bounded by a brick,
  never by the volume), and welded into one watertight mesh.
- :func:`triangle_quality`: per-triangle Q1, Q2, angles and areas.
- :func:`mesh_quality`: the paper's statistics (Q1, Q2, angles, % of angles
  below 30°, valences 5–7) plus topology counts, and, against a reference
  mesh, Hausdorff and RMS distances in % of the reference's bounding-box
  diagonal, both directions, with exact point-to-triangle distances
  (:func:`point_mesh_distance`, a numba grid search).

All coordinates are world units, ``float64``.
"""

from __future__ import annotations

import math

import numpy as np

from . import _frame, _mc33
from ._embed import _grid_build
from ._jit import numba
from .surface import EmptySurfaceError, Isosurface

__all__ = [
    "marching_cubes",
    "mesh_quality",
    "point_mesh_distance",
    "triangle_quality",
]

# distance queries use at most this many of a mesh's vertices (a random subset beyond)
_MAX_VERTEX_POINTS = 500_000
# fine cells along a brick's edge: a brick holds (_BRICK_FINE_CELLS + 1)^3 fine nodes at most,
# and skimage's float32 vertex coordinates (local to the brick, < 2^7) keep ~1e-5 of a fine cell
_BRICK_FINE_CELLS = 64
# refuse a refinement whose mesh would exceed this many vertices (~ 2 per fine boundary cell)
_MAX_VERTICES = 60_000_000
# fine-node values within this fraction of the largest cell range of the level are moved to
# +-that distance, so that every mesh vertex lies at least this fraction of a fine edge away from
# both ends of its edge: it keeps the edge identifiable from skimage's float32 coordinates
# (2 ulps below 64, a brick's extent: _BRICK_FINE_CELLS); 2^-14 changed the topology near
# pinches on finer grids (docs/design.md §7)
_NUDGE = 2.0**-17


# --------------------------------------------------------------------------- marching cubes


def _corner_weights(refine: int) -> np.ndarray:
    """(8, r+1, r+1, r+1) trilinear weights of the 8 corners at the fine nodes of one cell.

    ``(r - j) / r`` and ``j / r`` are exact at the cell's faces (0 and 1), so a node on a face
    shared by two cells gets the same nonzero terms, in the same order, from either cell.
    """
    j = np.arange(refine + 1, dtype=np.float64)
    w = np.stack([(refine - j) / refine, j / refine])  # (2, r+1): weight of the 0 and 1 corner
    out = np.empty((8,) + (refine + 1,) * 3)
    for n in range(8):
        dx, dy, dz = n & 1, (n >> 1) & 1, (n >> 2) & 1
        out[n] = (w[dx][:, None, None] * w[dy][None, :, None]) * w[dz][None, None, :]
    return out


def _check_refine(refine) -> int:
    if isinstance(refine, bool) or not isinstance(refine, int | np.integer):
        raise TypeError(
            f"refine must be a positive integer (fine cells per cell edge), got {refine!r}"
        )
    refine = int(refine)
    if refine < 1:
        raise ValueError(
            f"refine must be a positive integer (fine cells per cell edge), got {refine}"
        )
    return refine


def _cell_grid(surf: Isosurface):
    """Valid rows as float64 arrays, their common cell size and integer cell indices."""
    valid = np.asarray(surf.valid, dtype=bool)
    if not valid.any():
        raise EmptySurfaceError("the isosurface has no boundary cells: there is nothing to mesh")
    origin = np.asarray(surf.origin, dtype=np.float64)[valid]
    size = np.asarray(surf.size, dtype=np.float64)[valid]
    corners = np.asarray(surf.corners, dtype=np.float64)[valid]
    if not (np.isfinite(origin).all() and np.isfinite(size).all() and np.isfinite(corners).all()):
        raise ValueError("the isosurface table holds non-finite origins, sizes or corner values")
    h = size[0]
    if np.any(h <= 0) or np.any(np.abs(size - h) > 1e-6 * h):
        raise ValueError(
            "marching_cubes needs cells of one size (a voxel table from isojax.isosurface); "
            "this table mixes cell sizes"
        )
    o = origin.min(axis=0)
    fijk = (origin - o) / h
    ijk = np.rint(fijk)
    if np.any(np.abs(fijk - ijk) > 1e-3):
        raise ValueError("marching_cubes needs cells on one grid; these cells are not aligned")
    ijk = ijk.astype(np.int64)
    ijk, first = np.unique(ijk, axis=0, return_index=True)  # a repeated row adds nothing
    return ijk, corners[first], o, h


def marching_cubes(surf: Isosurface, refine: int = 4, *, inside: str = "below"):
    """Reference mesh of the trilinear isosurface on a grid refined ``refine`` times per edge.

    The fine-node values are the trilinear interpolant of each boundary cell's 8 corners
    (float64), so the mesh approximates the *same* surface the samplers see, with an
    O((h / refine)^2) error; ``refine=1`` is ordinary marching cubes (Lewiner, skimage) of the
    voxels, except where skimage decides a cube's interior wrongly (false tunnels in case 4,
    missed ones at ambiguous faces: corrected by :mod:`isojax._mc33`; a cube no local fix
    corrects is meshed again 4, 8 or 16 times finer and stitched in, and one that still is not
    right is counted in ``metadata["unembedded_tunnels"]``). Only boundary cells hold a
    surface, and only they are processed: the cells are
    grouped in bricks of about ``64 / refine`` cells per edge, each brick is meshed by
    :func:`skimage.measure.marching_cubes` with a mask of its boundary cells, and the vertices
    are welded across bricks by the fine-grid edge they lie on (positions recomputed in float64
    from that edge's two values, so shared vertices are bit-identical).

    Parameters
    ----------
    surf : Isosurface
        Boundary cells of one size on one grid (e.g. from :func:`isojax.isosurface`).
    refine : int
        Fine cells per cell edge (1 = the voxels themselves).
    inside : {"below", "above"}
        Which side is the solid: ``"below"`` (signed distances, ``F < c`` inside; outward
        normals along +grad F) or ``"above"`` (CT: bone is bright; outward along -grad F).
        Faces are wound counter-clockwise seen from outside.

    Returns
    -------
    trimesh.Trimesh
        World coordinates (float64), welded, not post-processed (``process=False``). Closed
        surfaces give a watertight mesh; a surface cut by the volume's box has boundary edges.

    Notes
    -----
    Fine-node values closer to the level than ``2^-17`` of the largest cell range are moved to
    that distance (moving the surface by at most about that fraction of a fine cell times the
    ratio of the largest to the local gradient), so that no vertex sits on a grid node: each
    lies at least 2 float32 ulps (of skimage's brick coordinates, below 64) from its edge's
    ends. Near a pinch the move can change a face's decision (docs/design.md §7).

    >>> import isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(24, 0.3), 0.0)
    >>> mesh = isojax.marching_cubes(surf, refine=2)
    >>> bool(mesh.is_watertight), round(float(mesh.volume), 2)
    (True, 0.11)
    """
    import trimesh

    if not isinstance(surf, Isosurface):
        raise TypeError(f"marching_cubes expects an isojax.Isosurface, got {type(surf).__name__}")
    r = _check_refine(refine)
    if inside not in ("below", "above"):
        raise ValueError(f'inside must be "below" or "above", got {inside!r}')
    try:
        c = float(np.asarray(surf.level))
    except Exception as e:  # a traced table (inside jit) has no values to mesh
        raise TypeError("marching_cubes needs a concrete Isosurface, not one traced by jit") from e

    ijk, corners, o, h = _cell_grid(surf)
    m = ijk.shape[0]
    est = 2 * m * r * r
    if est > _MAX_VERTICES:
        raise ValueError(
            f"refine={r} on {m} boundary cells would make about {est:.3g} vertices, more than "
            f"{_MAX_VERTICES:.3g}; use a smaller refine"
        )
    cell_range = corners.max(axis=1) - corners.min(axis=1)
    tol = max(float(cell_range.max()) * _NUDGE, 1e-300)
    hf = h / r
    weights = _corner_weights(r)
    n_fine = (ijk.max(axis=0) + 1) * r + 1  # fine nodes along each axis (global grid)
    if float(np.prod(n_fine.astype(np.float64))) * 4 >= 2.0**62:
        raise ValueError(f"refine={r} makes a fine grid too large to index; use a smaller refine")
    bc = max(1, _BRICK_FINE_CELLS // r)  # cells along a brick edge
    direction = "descent" if inside == "below" else "ascent"

    brick = ijk // bc
    order = np.lexsort((brick[:, 2], brick[:, 1], brick[:, 0]))
    bkey = (brick[order, 0] * (brick[:, 1].max() + 1) + brick[order, 1]) * (
        brick[:, 2].max() + 1
    ) + brick[order, 2]
    starts = np.flatnonzero(np.r_[True, bkey[1:] != bkey[:-1]])
    ends = np.r_[starts[1:], m]

    keys, positions, faces = [], [], []
    n_vert = 0
    n_interior = 0
    wrong = []  # fine cubes _mc33 leaves wrong
    for s, e in zip(starts, ends, strict=True):
        rows = order[s:e]
        vals = _brick_values(corners[rows], weights, c, tol)
        out = _mesh_brick(ijk[rows], vals, r, c, direction)
        if out is None:
            continue
        g, f, lo_fine, arr, w = out
        if len(w):
            wrong.append(w + lo_fine)
        k, p, n_interior = _weld_keys(g, lo_fine, arr, c, n_fine, n_interior)
        keys.append(k)
        positions.append(p)
        faces.append(f + n_vert)
        n_vert += k.size
    if not faces:
        raise EmptySurfaceError("marching cubes found no surface in the boundary cells")
    keys = np.concatenate(keys)
    positions = np.concatenate(positions)
    faces = np.concatenate(faces)
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    positions, faces = positions[first], faces[keep]
    left = 0
    if wrong:  # meshed again, finer, and stitched in (isojax._mc33.refine_cubes)

        def edge_vertex(node, axis):
            key = int(np.ravel_multi_index(tuple(node), tuple(n_fine))) * 4 + axis
            i = int(np.searchsorted(uniq, key))
            return i if i < uniq.size and uniq[i] == key else -1

        cell_dims = tuple(ijk.max(axis=0) + 1)
        cell_key = np.ravel_multi_index(tuple(ijk.T), cell_dims)  # sorted: ijk is unique'd
        corner_at = np.array([(n & 1, (n >> 1) & 1, n >> 2) for n in range(8)])

        def corners_of(q):  # the fine cube's node values, bit for bit as its brick had them
            row = np.searchsorted(cell_key, np.ravel_multi_index(tuple(q // r), cell_dims))
            vals = _brick_values(corners[row][None], weights, c, tol)[0]
            return vals[tuple((q % r + corner_at).T)]

        positions, faces, left = _mc33.refine_cubes(
            positions,
            faces,
            np.concatenate(wrong),
            corners_of,
            lambda f8, k: _submesh(f8, k, c, tol, direction),
            edge_vertex,
        )
    used = np.bincount(faces.ravel(), minlength=len(positions)) > 0
    if not used.all():  # Lewiner's vertex inside a cube meshed again finer (pelvis 200.3: one)
        positions, faces = positions[used], (np.cumsum(used) - 1)[faces]
    vertices = o + positions * hf
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
    mesh.metadata["unembedded_tunnels"] = left  # cubes left as skimage made them (_mc33)
    return _frame.mesh_to_world(_frame.of(surf), mesh)  # scanner coordinates, faces outward


def _brick_values(corners, weights, c, tol):
    """(m, r+1, r+1, r+1) float64 fine-node values of m cells, nudged off the level."""
    vals = corners[:, 0, None, None, None] * weights[0]
    for n in range(1, 8):  # a fixed order: shared nodes get bit-identical sums
        vals = vals + corners[:, n, None, None, None] * weights[n]
    d = vals - c
    near = np.abs(d) < tol
    vals[near] = c + np.where(d[near] >= 0, tol, -tol)
    return vals


def _mesh_brick(ijk, vals, r, c, direction):
    from skimage.measure import marching_cubes as _skimage_mc

    lo = ijk.min(axis=0)
    local = ijk - lo
    shape = tuple((local.max(axis=0) + 1) * r + 1)
    arr = np.full(shape, c + 1.0)  # nodes outside boundary cells: never read (masked out)
    base = local * r
    j = np.arange(r + 1)
    nodes = np.ravel_multi_index(
        (
            base[:, 0, None, None, None] + j[:, None, None],
            base[:, 1, None, None, None] + j[None, :, None],
            base[:, 2, None, None, None] + j[None, None, :],
        ),
        shape,
    )
    arr.reshape(-1)[nodes.reshape(-1)] = vals.reshape(-1)
    # skimage enables the cube whose *upper* corner is the mask entry: cube (a, b, c) <-> mask[a+1,
    # b+1, c+1] (checked against the compiled Lewiner code: mask[0, ...] enables nothing)
    mask = np.zeros(shape, bool)
    jc = np.arange(1, r + 1)
    mask.reshape(-1)[
        np.ravel_multi_index(
            (
                base[:, 0, None, None, None] + jc[:, None, None],
                base[:, 1, None, None, None] + jc[None, :, None],
                base[:, 2, None, None, None] + jc[None, None, :],
            ),
            shape,
        ).reshape(-1)
    ] = True
    try:
        # relative to the level, float32 keeps the precision of the differences, not of c
        verts, faces, _, _ = _skimage_mc(
            (arr - c).astype(np.float32),
            level=0.0,
            mask=mask,
            gradient_direction=direction,
            allow_degenerate=True,
        )
    except RuntimeError:  # no vertex in this brick
        return None
    verts, faces = verts.astype(np.float64), faces.astype(np.int64)
    # the cube interiors skimage decides wrongly, made the interpolant's (isojax._mc33)
    faces, _, wrong = _mc33.fix(arr - c, np.argwhere(mask[1:, 1:, 1:]), verts, faces)
    return verts, faces, lo * r, arr, wrong


def _submesh(corners, k, c, tol, direction):
    """Marching cubes of one fine cube (``corners``: its 8 node values, ``_corner_weights``
    order) refined ``k`` times per edge: (vertices in ``[0, k]^3``, faces), or None where
    :mod:`isojax._mc33` leaves one of its cubes wrong (for ``_mc33.refine_cubes``)."""
    vals = _brick_values(corners[None], _corner_weights(k), c, tol)
    out = _mesh_brick(np.zeros((1, 3), np.int64), vals, k, c, direction)
    if out is None or len(out[4]):
        return None
    return out[0], out[1]


def _weld_keys(g, lo_fine, arr, c, n_fine, n_interior):
    """Global keys and float64 fine-grid positions of a brick's vertices.

    ``g``: skimage's vertex coordinates, local fine-grid units (exact float32 values). A vertex on
    a fine edge has exactly one non-integer coordinate (the nudge keeps it off the nodes); its key
    is (lower node, axis) in the global fine grid and its position is recomputed from the edge's
    two float64 values, the same in every brick. A vertex with several non-integer coordinates is
    a Lewiner interior vertex of one cube and gets a key of its own.
    """
    fl = np.floor(g)
    frac = g != fl
    nnon = frac.sum(axis=1)
    li = fl.astype(np.int64)
    gi = li + lo_fine
    lin = np.ravel_multi_index(tuple(np.minimum(gi, n_fine - 1).T), tuple(n_fine))
    keys = lin * 4 + 3  # a vertex exactly on a node (none expected after the nudge)
    pos = gi.astype(np.float64)  # global integers first, then + t: the same sum in every brick
    edge = nnon == 1
    if edge.any():
        ax = np.argmax(frac[edge], axis=1)
        l0 = li[edge]
        l1 = l0.copy()
        l1[np.arange(l1.shape[0]), ax] += 1
        v0 = arr[tuple(l0.T)]
        v1 = arr[tuple(l1.T)]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip((c - v0) / (v1 - v0), 0.0, 1.0)
        t = np.where(np.isfinite(t), t, 0.5)
        p = pos[edge]
        p[np.arange(p.shape[0]), ax] += t
        pos[edge] = p
        keys[edge] = lin[edge] * 4 + ax
    inner = nnon > 1
    if inner.any():
        ni = int(inner.sum())
        keys[inner] = -1 - (n_interior + np.arange(ni))
        pos[inner] = g[inner] + lo_fine  # exact: float32 values plus integers
        n_interior += ni
    return keys, pos, n_interior


# --------------------------------------------------------------------------- triangle metrics


def _check_mesh(mesh, what="mesh"):
    """(vertices float64 (n, 3), faces int64 (F, 3)) of a trimesh, validated."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"{what} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    return _check_arrays(v, f, what)


def _check_arrays(v, f, what="mesh"):
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{what}: vertices must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and f.dtype.kind not in "iu"):
        raise ValueError(f"{what}: faces must be integer triangles of shape (F, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise ValueError(f"{what} has no faces")
    if not np.isfinite(v).all():
        raise ValueError(f"{what} has non-finite (NaN or inf) vertex coordinates")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(
            f"{what}: face indices must lie in [0, {v.shape[0]}), got [{f.min()}, {f.max()}]"
        )
    return v, f


def _degenerate(cross_norm, longest):
    return cross_norm <= 1e-12 * longest**2


def triangle_quality(vertices, faces) -> dict:
    """Per-triangle quality measures.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (F, 3) int

    Returns
    -------
    dict of (F,) float64 arrays
        ``q1``: ``6/sqrt(3) * A / (p h)`` (A area, p half-perimeter, h longest edge);
        ``q2``: ``2 * inradius / circumradius``; both are 1 for an equilateral triangle and 0
        for a degenerate one. ``min_angle``, ``max_angle``: degrees. ``area``: world units^2.
        ``degenerate``: bool, zero area (``2A <= 1e-12 h^2``).

    >>> import numpy as np
    >>> q = triangle_quality([[0, 0, 0], [1, 0, 0], [0.5, 3**0.5 / 2, 0]], [[0, 1, 2]])
    >>> round(float(q["q1"][0]), 6), round(float(q["q2"][0]), 6), round(float(q["min_angle"][0]), 6)
    (1.0, 1.0, 60.0)
    """
    v, f = _check_arrays(vertices, faces, "triangles")
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e0, e1, e2 = p2 - p1, p0 - p2, p1 - p0  # edge opposite vertex 0, 1, 2
    a = np.linalg.norm(e0, axis=1)
    b = np.linalg.norm(e1, axis=1)
    cl = np.linalg.norm(e2, axis=1)
    cross = np.linalg.norm(np.cross(e2, -e1), axis=1)  # 2 A
    area = 0.5 * cross
    half = 0.5 * (a + b + cl)
    longest = np.maximum(np.maximum(a, b), cl)
    deg = _degenerate(cross, longest)
    ok = ~deg
    q1 = np.zeros_like(area)
    q2 = np.zeros_like(area)
    q1[ok] = 6.0 / math.sqrt(3.0) * area[ok] / (half[ok] * longest[ok])
    # r_in = A / p, R = abc / (4 A): 2 r_in / R = 8 A^2 / (p a b c)
    q2[ok] = 8.0 * area[ok] ** 2 / (half[ok] * a[ok] * b[ok] * cl[ok])

    def angle(u, w):
        return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.sum(u * w, axis=1)))

    ang = np.stack([angle(e2, -e1), angle(e0, -e2), angle(e1, -e0)], axis=1)
    return {
        "q1": q1,
        "q2": q2,
        "min_angle": ang.min(axis=1),
        "max_angle": ang.max(axis=1),
        "area": area,
        "degenerate": deg,
    }


def _edges(f):
    """Unique undirected edges (E, 2) and the number of faces on each."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


# --------------------------------------------------------------------------- distances


@numba.njit(cache=True, nogil=True)
def _seg_sq(px, py, pz, ax, ay, az, bx, by, bz):
    ux, uy, uz = bx - ax, by - ay, bz - az
    den = ux * ux + uy * uy + uz * uz
    t = 0.0
    if den > 0.0:
        t = ((px - ax) * ux + (py - ay) * uy + (pz - az) * uz) / den
        t = min(1.0, max(0.0, t))
    dx, dy, dz = px - (ax + t * ux), py - (ay + t * uy), pz - (az + t * uz)
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, nogil=True)
def _tri_sq(p, t, degenerate):
    """Squared distance from p (3,) to the triangle t (3, 3): Ericson, Real-Time Collision
    Detection 5.1.5 (closest point by Voronoi region); a degenerate triangle is its 3 segments."""
    px, py, pz = p[0], p[1], p[2]
    ax, ay, az = t[0, 0], t[0, 1], t[0, 2]
    bx, by, bz = t[1, 0], t[1, 1], t[1, 2]
    cx, cy, cz = t[2, 0], t[2, 1], t[2, 2]
    if degenerate:
        return min(
            _seg_sq(px, py, pz, ax, ay, az, bx, by, bz),
            _seg_sq(px, py, pz, bx, by, bz, cx, cy, cz),
            _seg_sq(px, py, pz, cx, cy, cz, ax, ay, az),
        )
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:  # vertex a
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - bx, py - by, pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - cx, py - cy, pz - cz
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:  # vertex b
            qx, qy, qz = bx, by, bz
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:  # edge ab
            v = d1 / (d1 - d3)
            qx, qy, qz = ax + v * abx, ay + v * aby, az + v * abz
        elif d6 >= 0.0 and d5 <= d6:  # vertex c
            qx, qy, qz = cx, cy, cz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:  # edge ac
            w = d2 / (d2 - d6)
            qx, qy, qz = ax + w * acx, ay + w * acy, az + w * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:  # edge bc
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            qx, qy, qz = bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz)
        else:  # the face
            den = 1.0 / (va + vb + vc)
            v = vb * den
            w = vc * den
            qx = ax + abx * v + acx * w
            qy = ay + aby * v + acy * w
            qz = az + abz * v + acz * w
    dx, dy, dz = px - qx, py - qy, pz - qz
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, nogil=True)
def _visit(p, tri, deg, start, items, c, best):
    for s in range(start[c], start[c + 1]):
        t = items[s]
        best = min(best, _tri_sq(p, tri[t], deg[t]))
    return best


@numba.njit(cache=True, nogil=True, parallel=True)
def _grid_query(points, tri, deg, lo, g, dims, start, items):
    """Exact nearest-triangle distance: rings of cells around each point's (clamped) cell.

    After the rings 0..r, every unseen triangle lies in cells at least r + 1 cells away (in
    each index) from the point's cell, hence at least r g away from the point's projection on
    the grid box, hence from the point (projection on a convex set does not increase
    distances): stop when the best squared distance is <= (r g)^2 or the grid is covered.
    """
    n = points.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    out = np.empty(n)
    for i in numba.prange(n):
        p = points[i]
        c0 = np.empty(3, np.int64)
        for a in range(3):
            c0[a] = min(dims[a] - 1, max(0, int(np.floor((p[a] - lo[a]) / g))))
        cover = max(c0[0], nx - 1 - c0[0], c0[1], ny - 1 - c0[1], c0[2], nz - 1 - c0[2])
        best = np.inf
        for r in range(cover + 1):
            for ix in range(max(0, c0[0] - r), min(nx - 1, c0[0] + r) + 1):
                for iy in range(max(0, c0[1] - r), min(ny - 1, c0[1] + r) + 1):
                    if abs(ix - c0[0]) == r or abs(iy - c0[1]) == r:
                        for iz in range(max(0, c0[2] - r), min(nz - 1, c0[2] + r) + 1):
                            best = _visit(p, tri, deg, start, items, (ix * ny + iy) * nz + iz, best)
                    else:
                        iz = c0[2] - r
                        if iz >= 0:
                            best = _visit(p, tri, deg, start, items, (ix * ny + iy) * nz + iz, best)
                        iz = c0[2] + r
                        if iz < nz:
                            best = _visit(p, tri, deg, start, items, (ix * ny + iy) * nz + iz, best)
            if best <= (r * g) ** 2:
                break
        out[i] = np.sqrt(best)
    return out


class _TriangleGrid:
    """Triangles binned in a uniform grid of cubes, for exact nearest-triangle queries."""

    def __init__(self, v, f, cell: float | None = None):
        self.tri = np.ascontiguousarray(v[f])  # (F, 3, 3)
        e = self.tri - np.roll(self.tri, 1, axis=1)
        longest = np.linalg.norm(e, axis=2).max(axis=1)
        cross = np.linalg.norm(np.cross(e[:, 1], e[:, 2]), axis=1)
        self.degenerate = _degenerate(cross, longest)
        self.lo = v[f.reshape(-1)].min(axis=0)
        ext = np.maximum(v[f.reshape(-1)].max(axis=0) - self.lo, 0.0)
        nt = f.shape[0]
        if cell is None:
            cell = 1.5 * float(np.mean(longest))
        # at most ~4 cells per triangle (and a few for tiny meshes)
        vol = float(np.prod(np.maximum(ext, 1e-9 * max(float(ext.max()), 1e-300))))
        cell = max(float(cell), (vol / (4.0 * nt + 64)) ** (1 / 3), float(ext.max()) * 2.0**-20)
        if not cell > 0:
            cell = 1.0  # all vertices in one point
        self.g = cell
        self.dims = np.maximum(np.floor(ext / cell).astype(np.int64) + 1, 1)
        self.start, self.items = _grid_build(self.tri, self.lo, self.g, self.dims)

    def distance(self, points):
        return _grid_query(
            np.ascontiguousarray(points, dtype=np.float64),
            self.tri,
            self.degenerate,
            self.lo,
            self.g,
            self.dims,
            self.start,
            self.items,
        )


def point_mesh_distance(points, mesh, *, cell: float | None = None) -> np.ndarray:
    """Exact Euclidean distance from each point to the nearest triangle of ``mesh``.

    The triangles are binned (by bounding box) in a uniform grid of cubes; each point visits
    rings of cells around its own until the best distance found (Ericson's closest point on a
    triangle) is no more than the distance to any unvisited cell, so the result is exact, not
    an approximation. Compiled with numba, parallel over points.

    Parameters
    ----------
    points : (n, 3) float
    mesh : trimesh.Trimesh
    cell : float, optional
        Grid cell edge (world units; default 1.5 x the mean longest edge, enlarged so that the
        grid has at most about 4 cells per triangle). Only the speed depends on it.

    Returns
    -------
    (n,) float64, world units.

    >>> import numpy as np, trimesh
    >>> box = trimesh.creation.box()
    >>> point_mesh_distance(np.array([[0.0, 0, 2]]), box).round(6)
    array([1.5])
    """
    v, f = _check_mesh(mesh)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    if cell is not None:
        cell = float(cell)
        if not (math.isfinite(cell) and cell > 0):
            raise ValueError(f"cell must be a positive number, got {cell}")
    return _TriangleGrid(v, f, cell).distance(p)


def _surface_points(v, f, n, rng):
    """The vertices (a random ``_MAX_VERTEX_POINTS`` of them if there are more) plus n
    area-uniform random points on the triangles."""
    verts = v
    if v.shape[0] > _MAX_VERTEX_POINTS:
        verts = v[rng.choice(v.shape[0], _MAX_VERTEX_POINTS, replace=False)]
    if n == 0:
        return verts
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cum = np.cumsum(area)
    if cum[-1] <= 0:
        return verts
    pick = np.minimum(np.searchsorted(cum, rng.random(n) * cum[-1], side="right"), f.shape[0] - 1)
    u, w = rng.random(n), rng.random(n)
    su = np.sqrt(u)
    b0, b1, b2 = 1 - su, su * (1 - w), su * w
    t = tri[pick]
    pts = b0[:, None] * t[:, 0] + b1[:, None] * t[:, 1] + b2[:, None] * t[:, 2]
    return np.concatenate([verts, pts])


def _rng(seed):
    if isinstance(seed, bool):
        raise TypeError(f"seed must be an integer or a jax.random key, got {seed!r}")
    if isinstance(seed, int | np.integer):
        return np.random.default_rng(int(seed))
    try:
        import jax

        data = np.asarray(jax.random.key_data(seed)).reshape(-1)
    except Exception as e:
        raise TypeError(f"seed must be an integer or a jax.random key, got {seed!r}") from e
    return np.random.default_rng(data.astype(np.uint64))


# --------------------------------------------------------------------------- the table


def _components(edges: np.ndarray, n: int, used: np.ndarray) -> int:
    """Connected components of the vertices that faces use."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(edges.shape[0]), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return int(np.unique(lab[used]).size)


def mesh_quality(mesh, reference=None, *, samples: int = 200_000, seed=0) -> dict:
    """The paper's mesh statistics (Table 2), topology counts and distances to a reference.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    reference : trimesh.Trimesh, optional
        E.g. :func:`marching_cubes` of the same isosurface at ``refine=4``.
    samples : int
        Area-uniform random points drawn on *each* mesh, besides its vertices (a random
        500,000 of them on larger meshes, e.g. a fine reference), for the distances.
    seed : int or jax.random key
        Seeds the numpy Generator of those points.

    Returns
    -------
    dict (flat; floats and ints)
        ``vertices``, ``faces``: counts (``vertices`` includes unreferenced ones);
        ``unreferenced_vertices``; ``edges``: unique edges; ``boundary_edges``: edges with 1
        face; ``non_manifold_edges``: edges with more than 2 faces; ``euler``: V - E + F with V
        the referenced vertices (2 for a sphere, 0 for a torus); ``components``: connected
        pieces of the referenced vertices; ``degenerate_faces``: zero-area
        triangles (``2A <= 1e-12 h^2``), counted here and left out of every per-triangle
        statistic below;
        ``q1_min``, ``q1_avg``, ``q2_min``, ``q2_avg`` (see :func:`triangle_quality`);
        ``angle_min``, ``angle_max``: degrees over all triangles; ``pct_angle_below_30``: % of
        triangles with an angle below 30°; ``v567``: % of referenced vertices with valence 5, 6
        or 7;
        ``hausdorff``, ``rms``: symmetric distances in % of the reference's bounding-box
        diagonal (``hausdorff = max(hausdorff_ab, hausdorff_ba)``, ``rms = sqrt((ms_ab +
        ms_ba) / 2)``), ``hausdorff_ab``, ``rms_ab``: mesh -> reference (points on the mesh,
        distance to the reference's triangles), ``hausdorff_ba``, ``rms_ba``: reference ->
        mesh; ``diagonal``: that diagonal (world units); NaN without a reference.

    >>> import trimesh
    >>> q = mesh_quality(trimesh.creation.icosphere(2))
    >>> q["v567"], q["euler"], q["boundary_edges"]
    (100.0, 2, 0)
    """
    v, f = _check_mesh(mesh)
    if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples < 0:
        raise ValueError(f"samples must be a non-negative integer, got {samples!r}")
    if reference is not None:
        rv, rf = _check_mesh(reference, "reference")
    rng = _rng(seed)

    tq = triangle_quality(v, f)
    ok = ~tq["degenerate"]
    nan = float("nan")

    def stat(fn, x):
        return float(fn(x[ok])) if ok.any() else nan

    edges, count = _edges(f)
    used = np.zeros(v.shape[0], bool)
    used[f.reshape(-1)] = True
    valence = np.bincount(edges.reshape(-1), minlength=v.shape[0])[used]
    below = np.minimum(tq["min_angle"], 180.0)[ok] < 30.0
    out = {
        "vertices": int(v.shape[0]),
        "faces": int(f.shape[0]),
        "unreferenced_vertices": int(v.shape[0] - used.sum()),
        "edges": int(edges.shape[0]),
        "boundary_edges": int(np.sum(count == 1)),
        "non_manifold_edges": int(np.sum(count > 2)),
        "euler": int(used.sum() - edges.shape[0] + f.shape[0]),
        "components": _components(edges, v.shape[0], used),
        "degenerate_faces": int(np.sum(~ok)),
        "q1_min": stat(np.min, tq["q1"]),
        "q1_avg": stat(np.mean, tq["q1"]),
        "q2_min": stat(np.min, tq["q2"]),
        "q2_avg": stat(np.mean, tq["q2"]),
        "angle_min": stat(np.min, tq["min_angle"]),
        "angle_max": stat(np.max, tq["max_angle"]),
        "pct_angle_below_30": float(100.0 * below.mean()) if ok.any() else nan,
        "v567": float(100.0 * np.mean((valence >= 5) & (valence <= 7))),
    }
    dist = dict.fromkeys(
        ("hausdorff", "rms", "hausdorff_ab", "hausdorff_ba", "rms_ab", "rms_ba", "diagonal"), nan
    )
    if reference is not None:
        diag = float(np.linalg.norm(rv.max(axis=0) - rv.min(axis=0)))
        if diag <= 0:
            raise ValueError("the reference mesh has a zero-size bounding box")
        d_ab = _TriangleGrid(rv, rf).distance(_surface_points(v, f, int(samples), rng))
        d_ba = _TriangleGrid(v, f).distance(_surface_points(rv, rf, int(samples), rng))
        ms_ab, ms_ba = float(np.mean(d_ab**2)), float(np.mean(d_ba**2))
        pct = 100.0 / diag
        dist = {
            "hausdorff": pct * max(float(d_ab.max()), float(d_ba.max())),
            "rms": pct * math.sqrt(0.5 * (ms_ab + ms_ba)),
            "hausdorff_ab": pct * float(d_ab.max()),
            "hausdorff_ba": pct * float(d_ba.max()),
            "rms_ab": pct * math.sqrt(ms_ab),
            "rms_ba": pct * math.sqrt(ms_ba),
            "diagonal": diag,
        }
    out.update(dist)
    return out
