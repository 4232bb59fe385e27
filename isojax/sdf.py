"""Signed-distance volumes of closed triangle meshes.

:func:`mesh_sdf` samples the signed Euclidean distance to a watertight
``trimesh.Trimesh`` on a regular grid of cubic voxels and returns it as a
:class:`~isojax.Volume` whose level 0 (``inside="below"``) is the mesh's
surface, ready for :func:`isojax.isosurface`.

Two numba passes do the work:

* **Sign by ray parity along z.** Each ``(i, j)`` column of nodes is a vertical
  line; it is intersected with every triangle whose xy bounding box holds it,
  the hits are sorted, and a node is inside iff an odd number of hits lie below
  it. A line through an edge or a vertex of the projected triangles is decided
  by *symbolic perturbation*: the column's xy is read as ``(x + ε, y + ε²)``
  with ``ε → 0+``, so it never lies on a projected edge; each edge's side test
  is evaluated once with its end points in a canonical (lexicographic) order,
  so the two triangles sharing an edge always get opposite answers and such a
  line is counted in exactly one of them. Triangles seen edge-on (zero projected
  area) are never hit. No random jitter is involved and the result is
  deterministic; only a column whose hit count still comes out odd (which a
  closed surface rules out, so only float rounding in a near-degenerate side
  test could cause it; none occurs on the test meshes) is cast again along a line
  shifted by a fixed ``1e-6 h``.
* **Exact distance in a narrow band.** Each triangle visits the nodes of its
  bounding box dilated by ``band * h`` that lie within ``band * h`` of its plane
  and lowers their magnitude to its exact distance (float64, by the closest-point
  routine of :func:`isojax.point_mesh_distance`) where that is smaller. Scattering
  from the triangles costs a few thousand point-triangle tests per triangle, far
  less than a nearest-triangle search from each of the millions of band nodes.

The stored value at every node is ``sign * min(distance, band * h)``: exact where
the node is within ``band * h`` of the mesh, ``±band * h`` (correct sign) beyond.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ._jit import numba
from ._validate import ram_bytes
from .quality import _check_mesh, _degenerate, _tri_sq
from .volume import Volume

__all__ = ["mesh_sdf"]


# --------------------------------------------------------------------------- validation


def _load_mesh(mesh):
    import trimesh

    if isinstance(mesh, str | os.PathLike):
        path = os.fspath(mesh)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no such mesh file: {path!r}")
        try:
            loaded = trimesh.load(path, force="mesh")
        except Exception as e:  # trimesh raises many kinds for unreadable files
            raise ValueError(f"could not read a triangle mesh from {path!r}: {e}") from e
        if not isinstance(loaded, trimesh.Trimesh):
            raise ValueError(
                f"{path!r} holds a {type(loaded).__name__}, not a triangle mesh (trimesh.Trimesh)"
            )
        mesh = loaded
    elif not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(
            f"mesh must be a trimesh.Trimesh or a path to a mesh file, got {type(mesh).__name__}"
        )
    return _check_mesh(mesh)


def _check_closed(v, f):
    """Raise unless every edge (vertices welded by exact position) has an even face count."""
    _, inv = np.unique(v, axis=0, return_inverse=True)
    g = inv.reshape(-1)[f]
    g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 2] != g[:, 0])]
    if g.shape[0] == 0:
        raise ValueError("mesh has only degenerate triangles (repeated vertices); nothing to sign")
    e = np.sort(np.concatenate([g[:, [0, 1]], g[:, [1, 2]], g[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    boundary = int(np.sum(counts == 1))
    odd = int(np.sum((counts % 2 == 1) & (counts > 1)))
    if boundary or odd:
        extra = f" and {odd} non-manifold edges shared by an odd number of triangles" if odd else ""
        raise ValueError(
            f"mesh is not watertight: it has {boundary} boundary edges (edges of only one "
            f"triangle){extra}; the inside/outside sign comes from ray parity, which needs a "
            "closed surface (try trimesh.repair.fill_holes or a watertight remesher first)"
        )


def _check_number(name, x, *, strict):
    if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x) or (x <= 0 if strict else x < 0):
        raise ValueError(
            f"{name} must be a {'positive' if strict else 'non-negative'} finite number, got {x}"
        )
    return x


def _grid(v, n, padding):
    """origin (3,), spacing h, node counts (3,) of the grid around the vertices."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    ext = hi - lo
    longest = float(ext.max())
    if not longest > 0:
        raise ValueError("mesh has an empty bounding box (all vertices coincide)")
    pad = padding * longest
    h = (longest + 2 * pad) / n
    # Python ints: an absurd n must reach the memory check, not overflow int64
    cells = [max(1, math.ceil((float(ext[a]) + 2 * pad) / h * (1 - 1e-12))) for a in range(3)]
    # (the hair of slack keeps float rounding from adding a cell to a side)
    cells[int(np.argmax(ext))] = n
    origin = 0.5 * (lo + hi) - 0.5 * np.asarray(cells, np.float64) * h
    return origin, h, tuple(c + 1 for c in cells)


# --------------------------------------------------------------------------- band


@numba.njit(cache=True, nogil=True)
def _band_distance(tri, deg, origin, h, shape, bh, values):
    """values = sign * min(|values|, d) at the nodes near each triangle (values start at ±bh).

    The nodes visited are those of the triangle's bounding box dilated by bh that lie within
    bh of its plane (a superset of the nodes within bh of the triangle); d is the exact
    distance by the closest-point routine of :func:`isojax.point_mesh_distance`.
    """
    nt = tri.shape[0]
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    p = np.empty(3)
    bh2 = bh * bh
    for t in range(nt):
        a = tri[t, 0]
        for ax in range(3):
            mn = min(tri[t, 0, ax], tri[t, 1, ax], tri[t, 2, ax]) - bh
            mx = max(tri[t, 0, ax], tri[t, 1, ax], tri[t, 2, ax]) + bh
            lo[ax] = max(0, int(math.ceil((mn - origin[ax]) / h)) - 1)
            hi[ax] = min(shape[ax] - 1, int(math.floor((mx - origin[ax]) / h)) + 1)
        ux, uy, uz = tri[t, 1, 0] - a[0], tri[t, 1, 1] - a[1], tri[t, 1, 2] - a[2]
        wx, wy, wz = tri[t, 2, 0] - a[0], tri[t, 2, 1] - a[1], tri[t, 2, 2] - a[2]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn > 0 and not deg[t]:
            nx, ny, nz = nx / nn, ny / nn, nz / nn
            # the plane test only prunes; a little slack keeps boundary nodes in
            lim = bh * (1 + 1e-9) + 1e-12 * h
        else:
            nx, ny, nz, lim = 0.0, 0.0, 0.0, 1.0
        for i in range(lo[0], hi[0] + 1):
            p[0] = origin[0] + i * h
            dx = p[0] - a[0]
            for j in range(lo[1], hi[1] + 1):
                p[1] = origin[1] + j * h
                s = nx * dx + ny * (p[1] - a[1])
                k0, k1 = lo[2], hi[2]
                if abs(nz) > 1e-3:
                    # the nodes of this column within lim of the plane: |s + nz (z - a_z)| <= lim
                    z0 = a[2] + (-lim - s) / nz
                    z1 = a[2] + (lim - s) / nz
                    if z0 > z1:
                        z0, z1 = z1, z0
                    k0 = max(k0, int(math.floor((z0 - origin[2]) / h)) - 1)
                    k1 = min(k1, int(math.ceil((z1 - origin[2]) / h)) + 1)
                for k in range(k0, k1 + 1):
                    p[2] = origin[2] + k * h
                    if abs(s + nz * (p[2] - a[2])) > lim:
                        continue
                    d2 = _tri_sq(p, tri[t], deg[t])
                    if d2 < bh2:
                        d = np.float32(math.sqrt(d2))
                        cur = values[i, j, k]
                        if d < abs(cur):
                            values[i, j, k] = d if cur > 0 else -d


# --------------------------------------------------------------------------- sign


@numba.njit(cache=True, nogil=True)
def _column_lists(tri, origin, h, nx, ny):
    """CSR lists of the triangles whose xy box (grown by one node) holds each (i, j) column."""
    nt = tri.shape[0]
    box = np.empty((nt, 4), np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for t in range(nt):
        for ax in range(2):
            mn = min(tri[t, 0, ax], tri[t, 1, ax], tri[t, 2, ax])
            mx = max(tri[t, 0, ax], tri[t, 1, ax], tri[t, 2, ax])
            m = nx if ax == 0 else ny
            box[t, ax] = max(0, int(math.ceil((mn - origin[ax]) / h)) - 1)
            box[t, 2 + ax] = min(m - 1, int(math.floor((mx - origin[ax]) / h)) + 1)
        for i in range(box[t, 0], box[t, 2] + 1):
            for j in range(box[t, 1], box[t, 3] + 1):
                start[i * ny + j + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for t in range(nt):
        for i in range(box[t, 0], box[t, 2] + 1):
            for j in range(box[t, 1], box[t, 3] + 1):
                c = i * ny + j
                items[fill[c]] = t
                fill[c] += 1
    return start, items


@numba.njit(cache=True, nogil=True)
def _before(p, q):
    """p < q lexicographically in (x, y, z)."""
    if p[0] != q[0]:
        return p[0] < q[0]
    if p[1] != q[1]:
        return p[1] < q[1]
    return p[2] < q[2]


@numba.njit(cache=True, nogil=True)
def _side(p, q, x, y):
    """(sign, value) of orient2d(p, q, column) with the column at (x + ε, y + ε²), ε → 0+.

    The determinant is always evaluated with the lexicographically smaller end point
    first, so the triangles on either side of an edge see exactly opposite signs.
    """
    flip = 1.0
    if _before(q, p):
        p, q, flip = q, p, -1.0
    ex, ey = q[0] - p[0], q[1] - p[1]
    o = ex * (y - p[1]) - ey * (x - p[0])
    if o != 0.0:
        s = 1.0 if o > 0.0 else -1.0
    elif ey != 0.0:  # the ε term: -ey
        s = 1.0 if ey < 0.0 else -1.0
    elif ex != 0.0:  # the ε² term: ex
        s = 1.0 if ex > 0.0 else -1.0
    else:  # the edge is vertical: its triangle is seen edge-on
        s = 0.0
    return s * flip, o * flip


@numba.njit(cache=True, nogil=True, parallel=True)
def _column_signs(tri, origin, h, nz, ny, start, items, cols, jx, jy, values, bh):
    """values[i, j, k] = -bh at inside nodes, by hit parity below; returns odd-count flags."""
    m = cols.shape[0]
    odd = np.zeros(m, np.uint8)
    for c in numba.prange(m):
        i, j = cols[c, 0], cols[c, 1]
        x = origin[0] + i * h + jx
        y = origin[1] + j * h + jy
        cell = i * ny + j
        s0, s1 = start[cell], start[cell + 1]
        zs = np.empty(s1 - s0)
        nh = 0
        for s in range(s0, s1):
            t = items[s]
            a, b, cc = tri[t, 0], tri[t, 1], tri[t, 2]
            sab, oab = _side(a, b, x, y)
            if sab == 0.0:
                continue
            sbc, obc = _side(b, cc, x, y)
            if sbc != sab:
                continue
            sca, oca = _side(cc, a, x, y)
            if sca != sab:
                continue
            tot = oab + obc + oca
            zmin = min(a[2], b[2], cc[2])
            zmax = max(a[2], b[2], cc[2])
            if tot != 0.0:
                # barycentric weights: the sub-triangle opposite each vertex
                z = (obc * a[2] + oca * b[2] + oab * cc[2]) / tot
                z = min(zmax, max(zmin, z))
            else:
                z = (a[2] + b[2] + cc[2]) / 3.0
            zs[nh] = z
            nh += 1
        odd[c] = nh % 2
        hits = np.sort(zs[:nh])
        below = 0
        for k in range(nz):
            zk = origin[2] + k * h
            while below < nh and hits[below] < zk:
                below += 1
            values[i, j, k] = -bh if below % 2 == 1 else bh
    return odd


def _signs(tri, origin, h, shape, values, bh):
    nx, ny, nz = shape
    start, items = _column_lists(tri, origin, h, nx, ny)
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cols = np.stack([ii.reshape(-1), jj.reshape(-1)], axis=1).astype(np.int64)
    odd = _column_signs(tri, origin, h, nz, ny, start, items, cols, 0.0, 0.0, values, bh)
    # A closed surface meets every line an even number of times; an odd count can only
    # come from float rounding in near-degenerate side tests. Re-cast those few columns
    # along slightly shifted lines (a fixed, deterministic offset far below the node spacing).
    for attempt in range(1, 4):
        cols = cols[odd.astype(bool)]
        if cols.shape[0] == 0:
            return 0
        jx, jy = 1e-6 * h * attempt * 0.7548776662, 1e-6 * h * attempt * 0.5698402910
        odd = _column_signs(tri, origin, h, nz, ny, start, items, cols, jx, jy, values, bh)
    return int(odd.sum())


# --------------------------------------------------------------------------- public


def mesh_sdf(mesh, n: int = 512, *, padding: float = 0.05, band: float = 3.0) -> Volume:
    """Signed distance to a closed triangle mesh, sampled on a grid of cubic voxels.

    The grid covers the mesh's bounding box enlarged by ``padding`` times its longest side
    ``L`` on every side. That longest side gets ``n`` cells of edge ``h = (1 + 2 padding) L /
    n`` (``n + 1`` nodes); the
    other sides get as many cells of the same ``h`` as they need (rounded up), centred on
    the mesh.

    Parameters
    ----------
    mesh : trimesh.Trimesh or path
        A closed (watertight) triangle mesh, or a file that ``trimesh.load(path,
        force="mesh")`` reads. Self-intersections are tolerated (parity decides), boundary
        edges are not.
    n : int
        Cells along the longest side, at least 8.
    padding : float
        Margin on every side, as a fraction of the longest side of the bounding box (>= 0).
    band : float
        Half-width of the exact band, in voxels (> 0).

    Returns
    -------
    Volume
        ``values`` float32 of shape ``(nx, ny, nz)`` (``n + 1`` on the longest axis), the
        signed distance in world units, **negative inside**: extract the surface with
        ``isojax.isosurface(vol, 0.0)`` and mesh it with ``inside="below"``. ``spacing`` is
        ``h`` on every axis.

    Notes
    -----
    Every node holds ``sign * min(d, band * h)`` with ``d`` the exact Euclidean distance to
    the nearest triangle (computed in float64, stored in float32): nodes within ``band * h``
    of the mesh are exact, the others are clamped to ``±band * h`` with the correct sign.
    A cell whose corners change sign has an edge that crosses the mesh, so its corners lie
    within ``√3 h`` of it. Hence, for ``band >= √3`` the level-0 surface of the trilinear
    interpolant and every cell it touches are exact; for the default ``band = 3`` so are
    the axis second differences ``f(x ± h) - 2 f(x) + f(x - h)`` at those corners (stencil
    within ``(√3 + 1) h``). Mixed central differences ``f(x ± h, y ± h)`` reach ``(√3 +
    √2) h ≈ 3.15 h`` and a central difference of a central-difference gradient reaches
    ``(√3 + 2) h ≈ 3.73 h``: use ``band=4`` if such Hessians must be exact everywhere on the
    surface's cells.

    The sign is exact in the sense of ray parity along +z, with edge and vertex hits decided
    by a symbolic perturbation of the column (see the module docstring). Far from the
    surface only the sign matters, so the clamp does not change the level-0 surface.

    Memory: the float32 values (4 bytes per node) and per-column triangle lists; a grid whose
    values would take more than half of this machine's RAM is refused.

    >>> import trimesh, isojax
    >>> vol = mesh_sdf(trimesh.creation.box(), 16, padding=0.25)
    >>> vol.shape, float(vol.spacing[0])
    ((17, 17, 17), 0.09375)
    >>> round(float(vol.values[8, 8, 8]), 4), round(float(vol.values[0, 0, 0]), 4)
    (-0.2812, 0.2812)
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise TypeError(f"n must be an integer (cells along the longest side), got {n!r}")
    n = int(n)
    if n < 8:
        raise ValueError(f"n must be at least 8 cells along the longest side, got {n}")
    padding = _check_number("padding", padding, strict=False)
    band = _check_number("band", band, strict=True)
    v, f = _load_mesh(mesh)
    origin, h, shape = _grid(v[f.reshape(-1)], n, padding)  # unreferenced vertices aside
    need = math.prod(shape) * 4
    ram = ram_bytes()
    if need > 0.5 * ram:
        raise ValueError(
            f"n={n} gives a {shape[0]} x {shape[1]} x {shape[2]} grid that needs about "
            f"{need / 2**30:.1f} GiB, more than half of this machine's {ram / 2**30:.1f} GiB: "
            "ask for a smaller n"
        )
    _check_closed(v, f)

    tri = np.ascontiguousarray(v[f])
    e = tri - np.roll(tri, 1, axis=1)
    deg = _degenerate(
        np.linalg.norm(np.cross(e[:, 1], e[:, 2]), axis=1), np.linalg.norm(e, axis=2).max(axis=1)
    )
    bh = np.float32(band * h)
    values = np.empty(shape, np.float32)
    _signs(tri, origin, h, values.shape, values, bh)
    _band_distance(tri, deg, origin, h, np.asarray(values.shape, np.int64), float(bh), values)
    return Volume(values, spacing=h, origin=origin)
