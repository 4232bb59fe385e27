"""Exact embedding tests for triangle meshes: does a face cross another?

A mesh can be closed, manifold and of the right topology and still cross itself, which
trimesh does not see and TetGen refuses. :func:`crossing_faces` tests every pair of faces
whose boxes meet: two faces cross if an edge of one meets the other (Moller-Trumbore,
closed, with a relative slack) other than at a vertex they share; two faces that share an
edge cross only where they fold flat onto each other. Coplanar pairs that share no edge are
not detected (segment tests are blind to them). Used by :mod:`isojax._contract` (each
collapse, and the certificate) and :mod:`isojax._mc33` (its bands).
"""

from __future__ import annotations

import numpy as np

from ._jit import numba

_OVERLAP = -1.0 + 1e-12  # cos of a fold that overlaps: the certificate's
_EPS = 1e-9  # relative slack of the intersection tests (conservative: touching counts)


@numba.njit(cache=True)
def _pt(P, i):
    return (P[i, 0], P[i, 1], P[i, 2])


@numba.njit(cache=True)
def _sub(u, w):
    return (u[0] - w[0], u[1] - w[1], u[2] - w[2])


@numba.njit(cache=True)
def _cross(u, w):
    return (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])


@numba.njit(cache=True)
def _dot(u, w):
    return u[0] * w[0] + u[1] * w[1] + u[2] * w[2]


@numba.njit(cache=True)
def _normal(P, t0, t1, t2):
    a = _pt(P, t0)
    return _cross(_sub(_pt(P, t1), a), _sub(_pt(P, t2), a))


@numba.njit(cache=True, nogil=True)
def _min_angle(P, a, b, c):
    """The smallest angle (radians) of the triangle of points ``a``, ``b``, ``c`` of ``P``."""
    best = 4.0
    for x, y, z in ((a, b, c), (b, c, a), (c, a, b)):
        e1, e2 = _sub(_pt(P, y), _pt(P, x)), _sub(_pt(P, z), _pt(P, x))
        cs = _dot(e1, e2) / max(np.sqrt(_dot(e1, e1) * _dot(e2, e2)), 1e-300)
        best = min(best, np.arccos(min(1.0, max(-1.0, cs))))
    return best


@numba.njit(cache=True)
def _seg_hits(p, q, a, b, c, tol):
    """Segment pq meets the closed triangle abc at a point that is not within ``tol`` of a
    shared end (``p`` or ``q`` equal to a vertex of abc). Coplanar pairs: no."""
    d = _sub(q, p)
    e1 = _sub(b, a)
    e2 = _sub(c, a)
    h = _cross(d, e2)
    det = _dot(e1, h)
    if abs(det) <= 1e-12 * np.sqrt(_dot(d, d) * _dot(e1, e1) * _dot(e2, e2)):
        return False
    f = 1.0 / det
    s = _sub(p, a)
    u = f * _dot(s, h)
    if u < -_EPS or u > 1.0 + _EPS:
        return False
    qv = _cross(s, e1)
    w = f * _dot(d, qv)
    if w < -_EPS or u + w > 1.0 + _EPS:
        return False
    t = f * _dot(e2, qv)
    if t < -_EPS or t > 1.0 + _EPS:
        return False
    x = (p[0] + t * d[0], p[1] + t * d[1], p[2] + t * d[2])
    for y in (p, q):  # at an end that is also a vertex of abc: the shared vertex itself
        if y == a or y == b or y == c:
            e = _sub(x, y)
            if _dot(e, e) <= tol * tol:
                return False
    return True


@numba.njit(cache=True)
def _one_side(P, s, n, t, tol):
    """The vertices of t not shared with s lie strictly on one side of s's plane (normal
    ``n``, of length ``ln``)."""
    ln = np.sqrt(_dot(n, n))
    o = _pt(P, s[0])
    pos = 0
    neg = 0
    m = 0
    for k in range(3):
        if t[k] == s[0] or t[k] == s[1] or t[k] == s[2]:
            continue
        m += 1
        d = _dot(n, _sub(_pt(P, t[k]), o))
        if d > tol * ln:
            pos += 1
        elif d < -tol * ln:
            neg += 1
    return pos == m or neg == m


@numba.njit(cache=True)
def _crosses(P, s, ns_, t, nt, tol, fold):
    """Triangles s and t (vertex ids; normals ``ns_``, ``nt``) meet other than in their
    shared vertices (a shared edge: a fold whose normals' cosine is below ``fold``)."""
    shared = 0
    for i in range(3):
        for j in range(3):
            if s[i] == t[j]:
                shared += 1
    if shared == 3:
        return True  # the same triangle twice
    if shared == 2:
        return _dot(ns_, nt) < fold * np.sqrt(_dot(ns_, ns_) * _dot(nt, nt))
    if _one_side(P, s, ns_, t, tol) or _one_side(P, t, nt, s, tol):
        return False
    a, b, c = _pt(P, t[0]), _pt(P, t[1]), _pt(P, t[2])
    x, y, z = _pt(P, s[0]), _pt(P, s[1]), _pt(P, s[2])
    return (_seg_hits(x, y, a, b, c, tol) or _seg_hits(y, z, a, b, c, tol)
            or _seg_hits(z, x, a, b, c, tol) or _seg_hits(a, b, x, y, z, tol)
            or _seg_hits(b, c, x, y, z, tol) or _seg_hits(c, a, x, y, z, tol))  # fmt: skip


@numba.njit(cache=True)
def _tri_cross(P, s, t, tol, fold):
    """:func:`_crosses` with the normals computed."""
    return _crosses(P, s, _normal(P, s[0], s[1], s[2]), t, _normal(P, t[0], t[1], t[2]), tol, fold)


@numba.njit(cache=True)
def _box(P, t, pad):
    return (min(P[t[0], 0], P[t[1], 0], P[t[2], 0]) - pad,
            min(P[t[0], 1], P[t[1], 1], P[t[2], 1]) - pad,
            min(P[t[0], 2], P[t[1], 2], P[t[2], 2]) - pad,
            max(P[t[0], 0], P[t[1], 0], P[t[2], 0]) + pad,
            max(P[t[0], 1], P[t[1], 1], P[t[2], 1]) + pad,
            max(P[t[0], 2], P[t[1], 2], P[t[2], 2]) + pad)  # fmt: skip


@numba.njit(cache=True)
def _apart(u, w):
    return (u[3] < w[0] or w[3] < u[0] or u[4] < w[1] or w[4] < u[1]
            or u[5] < w[2] or w[5] < u[2])  # fmt: skip


@numba.njit(cache=True)
def _any_pair_crosses(P, T, tol):
    for i in range(T.shape[0]):
        for j in range(i):
            if _tri_cross(P, T[i], T[j], tol, _OVERLAP):
                return True
    return False


def band_crosses(P, T) -> bool:
    """Two of the triangles ``T`` (k, 3) cross, or fold onto each other (all pairs)."""
    P = np.asarray(P, np.float64)
    ext = P[T.ravel()].max(axis=0) - P[T.ravel()].min(axis=0)
    return bool(_any_pair_crosses(P, np.asarray(T, np.int64), 1e-7 * float(np.linalg.norm(ext))))


# --------------------------------------------------------------------------- embedding


@numba.njit(cache=True, nogil=True)
def _grid_build(tri, lo, g, dims):
    """CSR lists of the triangles whose bounding box meets each grid cell."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    nt = tri.shape[0]
    box = np.empty((nt, 6), np.int64)
    start = np.zeros(nx * ny * nz + 1, np.int64)
    for t in range(nt):
        for a in range(3):
            mn = min(tri[t, 0, a], tri[t, 1, a], tri[t, 2, a])
            mx = max(tri[t, 0, a], tri[t, 1, a], tri[t, 2, a])
            box[t, a] = min(dims[a] - 1, max(0, int(np.floor((mn - lo[a]) / g))))
            box[t, 3 + a] = min(dims[a] - 1, max(0, int(np.floor((mx - lo[a]) / g))))
        for i in range(box[t, 0], box[t, 3] + 1):
            for j in range(box[t, 1], box[t, 4] + 1):
                for k in range(box[t, 2], box[t, 5] + 1):
                    start[(i * ny + j) * nz + k + 1] += 1
    for c in range(nx * ny * nz):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for t in range(nt):
        for i in range(box[t, 0], box[t, 3] + 1):
            for j in range(box[t, 1], box[t, 4] + 1):
                for k in range(box[t, 2], box[t, 5] + 1):
                    c = (i * ny + j) * nz + k
                    items[fill[c]] = t
                    fill[c] += 1
    return start, items


@numba.njit(cache=True, parallel=True)
def _crossing_faces(P, F, which, start, items, lo, g, dims, scale):
    """(F,) bool: the face (of those in ``which``) crosses another (the exact test of
    :func:`_tri_cross`), by a grid of the faces' boxes (CSR ``start``, ``items``, from
    :func:`_grid_build`)."""
    out = np.zeros(F.shape[0], np.bool_)
    tol = scale * 1e-7
    for j in numba.prange(which.shape[0]):
        f = which[j]
        b = np.empty(6, np.int64)
        for a in range(3):
            mn = min(P[F[f, 0], a], P[F[f, 1], a], P[F[f, 2], a])
            mx = max(P[F[f, 0], a], P[F[f, 1], a], P[F[f, 2], a])
            b[a] = min(dims[a] - 1, max(0, int(np.floor((mn - lo[a]) / g))))
            b[3 + a] = min(dims[a] - 1, max(0, int(np.floor((mx - lo[a]) / g))))
        for x in range(b[0], b[3] + 1):
            for y in range(b[1], b[4] + 1):
                for z in range(b[2], b[5] + 1):
                    c = (x * dims[1] + y) * dims[2] + z
                    for s in range(start[c], start[c + 1]):
                        h = items[s]
                        if h == f or out[f]:
                            continue
                        if not _apart(
                            _box(P, F[f], scale * _EPS), _box(P, F[h], 0.0)
                        ) and _tri_cross(P, F[f], F[h], tol, _OVERLAP):
                            out[f] = True
    return out


def crossing_faces(P, F, which=None) -> np.ndarray:
    """(F,) bool: the face crosses another face of the mesh (P, F) other than at shared
    vertices (or folds onto a neighbour): an exact test of every pair of faces whose boxes
    meet. With ``which`` (face indices), only those faces are tested (the others: False)."""
    P = np.asarray(P, np.float64)
    F = np.asarray(F, np.int64)
    which = np.arange(len(F)) if which is None else np.asarray(which, np.int64)
    if len(F) == 0:
        return np.zeros(0, bool)
    tri = P[F]
    lo = tri.min(axis=(0, 1))
    ext = tri.max(axis=(0, 1)) - lo
    size = float(np.median(np.linalg.norm(tri[:, 0] - tri[:, 1], axis=1)))
    g = max(2.0 * size, float(np.cbrt(np.prod(ext) / (4.0 * len(F)))), 1e-300)
    dims = (np.floor(ext / g) + 1).astype(np.int64)
    start, items = _grid_build(tri, lo, g, dims)
    return _crossing_faces(P, F, which, start, items, lo, g, dims, float(np.linalg.norm(ext)))
