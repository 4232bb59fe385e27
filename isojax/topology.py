"""Exact topology of the trilinear isosurface, without a mesh (docs/design.md §7).

Marching cubes is the usual reference for an isosurface's topology, but scikit-image's
Lewiner MC33 decides some cube interiors wrongly (false tunnels in case 4, missed and
false ones where a face is ambiguous), so a mesher that is right can look wrong next to
it. :func:`surface_topology` computes the components and the Euler characteristic of
``{F = c}`` of the trilinear interpolant exactly, from the voxel values alone:

- **Inside one cube.** In the slice ``z = t`` the interpolant is bilinear in ``(x, y)``
  with corner values ``A, B, C, D`` at ``(0, 0), (1, 0), (0, 1), (1, 1)``, each linear in
  ``t``. Every component of a bilinear function's positive (or negative) set in a square
  holds a corner, and when ``A, D`` have one sign and ``B, C`` the other, ``A`` and ``D``
  are joined iff ``g = A D - B C > 0`` (``B`` and ``C`` iff ``g < 0``). The slice's
  components therefore change only where a vertical edge changes sign or ``g(t)``, a
  quadratic, changes sign: at most six events. Joining the components of consecutive
  intervals along the vertical edges gives the components of ``{F < c}`` and ``{F > c}``
  in the closed cube, ``R-`` and ``R+``, as sets of its corners.
- **On the cube's boundary** (a sphere), the same rule on each face (its saddle) gives
  the components ``N-``, ``N+`` of the two sign sets, so the surface meets it in
  ``L = N- + N+ - 1`` loops. In the ball, the surface has ``P = R- + R+ - 1`` pieces,
  each a disk or an annulus (``L - P`` annuli), so its open pieces contribute
  ``2 P - L`` disks to the compactly supported Euler characteristic.
- **Glued.** ``chi(S) = sum over cubes of (2 P - L) - (sum over faces of their arcs) +
  (crossed edges) = sum (2 P - L) - E``, with ``E`` the grid edges crossed (each arc's
  two ends are crossed edges, each shared by four faces). The components of ``S`` are
  those of ``{F < c}`` plus those of ``{F > c}``, less one (a closed surface in a box:
  each of its components separates), and the sign sets' components come from the
  grid's edges joined by each cube's corner sets.

The level must not equal a grid value (integer data: use an x.5 level, docs/design.md §10), and the
surface must not reach the volume's border (close it with :func:`isojax.close_surface`). Where a
face's saddle is exactly the level (a tie) the surface has no topology: it is counted with the
side above the level joined there, as marching cubes joins it.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import ndimage as ndi
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ._jit import numba
from ._rdt import roots01

__all__ = ["surface_topology"]

#: A face saddle exactly on the level is counted with the level lowered by this many times the
#: smallest ``|F - c|`` (:func:`surface_topology`, :func:`isojax._mc33.fix`).
TIE = 1e-6

# corner n of a cube is (i, j, k) = (n >> 2, (n >> 1) & 1, n & 1), the order of a (2, 2, 2)
# block; the slices are along k
OFFSETS = np.array([(n >> 2, (n >> 1) & 1, n & 1) for n in range(8)])
EDGES = np.array(
    [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
)
# faces as (A, B, C, D) with A, D and B, C the diagonals
FACES = np.array(
    [(0, 2, 4, 6), (1, 3, 5, 7), (0, 1, 4, 5), (2, 3, 6, 7), (0, 1, 2, 3), (4, 5, 6, 7)]
)


@numba.njit(cache=True)
def _root(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@numba.njit(cache=True)
def _join(parent, a, b):
    ra, rb = _root(parent, a), _root(parent, b)
    if ra != rb:
        parent[max(ra, rb)] = min(ra, rb)


@numba.njit(cache=True)
def _slice_joins(f, parent_out):
    """Union-find over the 8 corners: corners in one component of their sign set in the cube."""
    a0, a1, b0, b1 = f[0], f[1], f[4], f[5]
    c0, c1, d0, d1 = f[2], f[3], f[6], f[7]
    raw = np.empty(8)
    ne = 0
    for p, q in ((a0, a1), (b0, b1), (c0, c1), (d0, d1)):
        if (p < 0) != (q < 0):
            raw[ne] = p / (p - q)
            ne += 1
    qa = (a1 - a0) * (d1 - d0) - (b1 - b0) * (c1 - c0)
    qb = a0 * (d1 - d0) + d0 * (a1 - a0) - b0 * (c1 - c0) - c0 * (b1 - b0)
    qc = a0 * d0 - b0 * c0
    ne = roots01(qa, qb, qc, raw, ne)
    # 0, the events in (0, 1) sorted and distinct (every interval has a positive length), 1
    ev = np.empty(ne + 2)
    ev[0] = 0.0
    k = 1
    for r in np.sort(raw[:ne]):
        if ev[k - 1] < r < 1.0:
            ev[k] = r
            k += 1
    ev[k] = 1.0
    ne = k + 1
    # nodes: 4 per interval (its slice's corners A, B, C, D), then the 8 cube corners
    ni = ne - 1
    parent = np.arange(4 * ni + 8)
    sign_prev = np.zeros(4, np.bool_)
    for it in range(ni):
        t = 0.5 * (ev[it] + ev[it + 1])
        va = a0 + t * (a1 - a0)
        vb = b0 + t * (b1 - b0)
        vc = c0 + t * (c1 - c0)
        vd = d0 + t * (d1 - d0)
        neg = (va < 0, vb < 0, vc < 0, vd < 0)
        base = 4 * it
        # sides of the square: A-B, A-C, B-D, C-D
        for u, v in ((0, 1), (0, 2), (1, 3), (2, 3)):
            if neg[u] == neg[v]:
                _join(parent, base + u, base + v)
        if neg[0] == neg[3] and neg[1] == neg[2] and neg[0] != neg[1]:
            g = va * vd - vb * vc
            if g > 0:
                _join(parent, base, base + 3)
            elif g < 0:
                _join(parent, base + 1, base + 2)
        if it > 0:  # along the vertical edges that keep their sign
            for u in range(4):
                if neg[u] == sign_prev[u]:
                    _join(parent, base - 4 + u, base + u)
        sign_prev[0], sign_prev[1], sign_prev[2], sign_prev[3] = neg
    # the cube's corners: A = (0, 1) at t = 0, 1, B = (4, 5), C = (2, 3), D = (6, 7)
    last = 4 * (ni - 1)
    for u, (lo, hi) in enumerate(((0, 1), (4, 5), (2, 3), (6, 7))):
        _join(parent, 4 * ni + lo, u)
        _join(parent, 4 * ni + hi, last + u)
    for n in range(8):
        parent_out[n] = _root(parent, 4 * ni + n)


@numba.njit(cache=True, parallel=True)
def _cubes(corners, edges, faces):
    """Per cube: 2 P - L (its open pieces' disks) and its corners' component roots."""
    m = corners.shape[0]
    disks = np.zeros(m, np.int64)
    roots = np.empty((m, 8), np.int64)
    for q in numba.prange(m):
        f = corners[q]
        neg = f < 0
        root = np.empty(8, np.int64)
        _slice_joins(f, root)
        # R- + R+: distinct roots (a root is the class's smallest node: a slice node or corner)
        seen = np.empty(8, np.int64)
        r_all = 0
        for n in range(8):
            new = True
            for k in range(r_all):
                if seen[k] == root[n]:
                    new = False
            if new:
                seen[r_all] = root[n]
                r_all += 1
        # on the boundary: edges, then each ambiguous face's saddle
        par = np.arange(8)
        for e in range(edges.shape[0]):
            u, v = edges[e, 0], edges[e, 1]
            if neg[u] == neg[v]:
                _join(par, u, v)
        for k in range(faces.shape[0]):
            a, b, c, d = faces[k, 0], faces[k, 1], faces[k, 2], faces[k, 3]
            if neg[a] == neg[d] and neg[b] == neg[c] and neg[a] != neg[b]:
                g = f[a] * f[d] - f[b] * f[c]
                if g > 0:
                    _join(par, a, d)
                elif g < 0:
                    _join(par, b, c)
        n_all = 0
        for n in range(8):
            if _root(par, n) == n:
                n_all += 1
        p = r_all - 1
        loops = n_all - 1
        disks[q] = 2 * p - loops
        # roots as corner indices: the smallest corner of each class
        for n in range(8):
            roots[q, n] = n
            for k in range(n):
                if root[k] == root[n]:
                    roots[q, n] = k
                    break
    return disks, roots


def ambiguous_faces(corners: np.ndarray) -> np.ndarray:
    """(m, 6) bool: the face's diagonals have one sign each, different (``corners``: (m, 8))."""
    neg = corners[:, FACES] < 0  # (m, 6, 4): A, B, C, D
    a, b, c, d = neg[..., 0], neg[..., 1], neg[..., 2], neg[..., 3]
    return (a == d) & (b == c) & (a != b)


def tie_faces(corners: np.ndarray) -> np.ndarray:
    """(m, 6) bool: the face is ambiguous and its saddle is exactly the level."""
    f = corners[:, FACES]
    g = f[..., 0] * f[..., 3] - f[..., 1] * f[..., 2]
    return ambiguous_faces(corners) & (g == 0)


def surface_topology(values, level) -> tuple[int, int]:
    """(components, Euler characteristic) of the trilinear isosurface ``F = level``.

    Parameters
    ----------
    values : array_like or Volume
        (nx, ny, nz) voxel values (any real dtype; compared in float64), or an
        :class:`isojax.Volume` (its values: the topology does not depend on spacing or
        orientation).
    level : float
        The level ``c``. No voxel may equal it, and the surface must not reach the border.
        Where a face's saddle lies exactly on it (``A D = B C``: it happens in integer data
        even at x.5 levels, e.g. 18.5 * 23.5 = 23.5 * 18.5 on the pelvis) the surface pinches
        to a point and has no topology; the count is then that of the level lowered by
        :data:`TIE` times the smallest ``|F - c|`` (no voxel changes side), with a warning:
        the side above the level joins through the saddle, as Lewiner's marching cubes
        (scikit-image's ``test_face``) joins it at a tie.

    Returns
    -------
    (int, int)
        Its number of connected components and its Euler characteristic ``V - E + F``
        (``2 - 2 g`` per closed component).

    >>> import numpy as np, isojax
    >>> x = np.linspace(-1, 1, 24)
    >>> X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    >>> torus = (np.hypot(X, Y) - 0.5) ** 2 + Z**2 - 0.2**2
    >>> isojax.surface_topology(torus, 0.0)
    (1, 0)
    """
    from .volume import Volume

    f = np.asarray(values.values if isinstance(values, Volume) else values, np.float64)
    if f.ndim != 3 or min(f.shape) < 2:
        raise ValueError(f"values must be a 3-D array of at least 2 per axis, got shape {f.shape}")
    c = float(level)
    if not np.isfinite(c) or not np.isfinite(f).all():
        raise ValueError("values and level must be finite")
    d = f - c
    if (d == 0).any():
        raise ValueError(
            f"{int((d == 0).sum())} voxels equal the level {c:g}: the topology is not defined "
            "there (take a level between the data's values, e.g. x.5 for integer data)"
        )
    neg = d < 0
    border = np.concatenate(
        [neg[[0, -1]].ravel(), neg[:, [0, -1]].ravel(), neg[:, :, [0, -1]].ravel()]
    )
    if border.any() and not border.all():
        raise ValueError("the surface reaches the volume's border: close it first (close_surface)")
    nx, ny, nz = neg.shape
    cube_neg = np.stack(
        [neg[i : nx - 1 + i, j : ny - 1 + j, k : nz - 1 + k] for i, j, k in OFFSETS], -1
    )
    ijk = np.argwhere(cube_neg.any(-1) & ~cube_neg.all(-1))
    if ijk.shape[0] == 0:
        return 0, 0
    node = ijk[:, None, :] + OFFSETS[None]
    corners = d[node[..., 0], node[..., 1], node[..., 2]]
    ties = int(tie_faces(corners).sum())  # (cube, face) pairs with a saddle on the level
    if ties:
        # a face saddle exactly on the level: the surface pinches to a point there and has no
        # topology; count it just below the level (no voxel changes side), where the side
        # above joins through the saddle, as marching cubes joins it
        delta = TIE * float(np.abs(d).min())
        warnings.warn(
            f"{ties} ambiguous cube faces have their saddle exactly on the level {c:g} (the "
            f"surface pinches to a point there): counted at the level - {delta:.3g}, where the "
            "side above the level joins there (as in marching cubes)",
            stacklevel=2,
        )
        corners = corners + delta
    disks, roots = _cubes(np.ascontiguousarray(corners), EDGES, FACES)
    crossed = sum(
        int((s[1:] != s[:-1]).sum()) for s in (neg, np.moveaxis(neg, 1, 0), np.moveaxis(neg, 2, 0))
    )
    euler = int(disks.sum()) - crossed
    # components of each sign set: the grid's edges, joined by each cube's corner classes
    lin = np.ravel_multi_index(tuple(node.reshape(-1, 3).T), f.shape).reshape(-1, 8)
    keep = roots != np.arange(8)[None, :]  # a corner joined to a smaller corner of its class
    here, there = lin[keep], np.take_along_axis(lin, roots, axis=1)[keep]
    comps = 0
    for sign in (neg, ~neg):
        lab, n = ndi.label(sign)  # 6-connected: along grid edges
        a, b = lab.ravel()[here], lab.ravel()[there]
        ok = (a > 0) & (b > 0)
        g = coo_matrix((np.ones(int(ok.sum())), (a[ok] - 1, b[ok] - 1)), shape=(n, n))
        comps += connected_components(g, directed=False)[0]
    return comps - 1, euler
