"""The face grid of :mod:`isojax._contract`: which live faces a changed triangle may cross.

Each face is listed in the cells of a uniform grid that its box meets; a face that changes
gets new nodes and its old ones go stale (a version per face), and :func:`_clear` unlinks
stale and dead nodes as it walks the cells. :func:`_clear` is the contraction's embedding
test: exact segment-triangle tests (:mod:`isojax._embed`) of new triangles against every
live face whose box meets theirs.
"""

from __future__ import annotations

import numpy as np

from ._embed import _EPS, _apart, _box, _crosses, _dot, _normal
from ._jit import numba

_FOLD = -0.99  # cos of the sharpest dihedral the contraction makes between two triangles


@numba.njit(cache=True)
def _cells(b, lo, g, dims):
    """The grid cells (lowest and highest index per axis) that the box ``b`` meets."""
    i0 = min(dims[0] - 1, max(0, int(np.floor((b[0] - lo[0]) / g))))
    j0 = min(dims[1] - 1, max(0, int(np.floor((b[1] - lo[1]) / g))))
    k0 = min(dims[2] - 1, max(0, int(np.floor((b[2] - lo[2]) / g))))
    i1 = min(dims[0] - 1, max(0, int(np.floor((b[3] - lo[0]) / g))))
    j1 = min(dims[1] - 1, max(0, int(np.floor((b[4] - lo[1]) / g))))
    k1 = min(dims[2] - 1, max(0, int(np.floor((b[5] - lo[2]) / g))))
    return i0, j0, k0, i1, j1, k1


@numba.njit(cache=True)
def _grid_add(fi, F, P, grid):
    """Add face ``fi`` (its current shape) to the grid cells its box meets.

    ``grid`` = (lo, g, dims, head, node face, node next, node version, face version, face
    boxes, [nodes used]); the face's older nodes become stale, and :func:`_clear` unlinks
    stale and dead nodes as it meets them. Returns the grid (its node arrays may have grown).
    """
    lo, g, dims, head, nface, nnext, nver, fver, fbox, used = grid
    fver[fi] += 1
    b = _box(P, F[fi], 0.0)
    for c in range(6):
        fbox[fi, c] = b[c]
    i0, j0, k0, i1, j1, k1 = _cells(b, lo, g, dims)
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            for k in range(k0, k1 + 1):
                c = (i * dims[1] + j) * dims[2] + k
                u = used[0]
                if u == nface.shape[0]:
                    nface, nnext, nver = _room(nface, nnext, nver, 2 * u)
                nface[u] = fi
                nver[u] = fver[fi]
                nnext[u] = head[c]
                head[c] = u
                used[0] = u + 1
    return lo, g, dims, head, nface, nnext, nver, fver, fbox, used


@numba.njit(cache=True)
def _room(nface, nnext, nver, size):
    """The grid's node arrays with room for ``size`` nodes (the same arrays if they have it)."""
    grow = size - nface.shape[0]
    if grow <= 0:
        return nface, nnext, nver
    extra = np.empty(grow, np.int64)
    return (np.concatenate((nface, extra)), np.concatenate((nnext, extra)),
            np.concatenate((nver, extra)))  # fmt: skip


@numba.njit(cache=True)
def _grid_drop(fi, grid):
    """Face ``fi`` is dead: its grid nodes become stale."""
    fver = grid[7]
    fver[fi] += 1


@numba.njit(cache=True)
def _new_grid(F, P, lo, g, dims, m=-1):
    """The grid of :func:`_grid_add` holding the faces of ``F`` (the first ``m``; room for
    all)."""
    nf = F.shape[0]
    grid = (lo, g, dims, np.full(dims[0] * dims[1] * dims[2], -1, np.int64),
            np.empty(4 * nf, np.int64), np.empty(4 * nf, np.int64), np.empty(4 * nf, np.int64),
            np.zeros(nf, np.int64), np.empty((nf, 6)), np.zeros(1, np.int64))  # fmt: skip
    for i in range(nf if m < 0 else m):
        grid = _grid_add(i, F, P, grid)
    return grid


@numba.njit(cache=True)
def _compact(grid):
    """The grid with each cell's live nodes stored together, in their order (the walks of
    :func:`_clear` then read memory in sequence); stale and dead nodes dropped."""
    lo, g, dims, head, nface, nnext, nver, fver, fbox, used = grid
    m = nface.shape[0]  # room for every node, live or not
    face, nxt, ver = np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m, np.int64)
    u = 0
    for c in range(head.shape[0]):
        s = head[c]
        head[c] = -1
        while s >= 0:
            f = nface[s]
            if nver[s] == fver[f]:
                if head[c] < 0:
                    head[c] = u
                else:
                    nxt[u - 1] = u
                face[u], ver[u], nxt[u] = f, nver[s], -1
                u += 1
            s = nnext[s]
    used[0] = u
    return lo, g, dims, head, face, nxt, ver, fver, fbox, used


@numba.njit(cache=True)
def _clear(new, old, F, P, seen, scale, grid, fold=_FOLD):
    """The triangles ``new`` (k, 3) are not degenerate and cross neither each other nor a
    live face but the faces ``old``, those they replace (nor fold onto one sharper than
    ``fold``, a cosine).

    Every live face whose box meets a new face's is tested: the grid (:func:`_grid_add`)
    is walked once over the cells of the new faces' common box. ``seen[-1]`` counts the
    calls, to test each face once.
    """
    tol = scale * 1e-7
    k = new.shape[0]
    nrm = np.empty((k, 3))
    box = np.empty((k, 6))
    ub = np.empty(6)
    ub[:3] = np.inf
    ub[3:] = -np.inf
    for i in range(k):
        t = new[i]
        n = _normal(P, t[0], t[1], t[2])
        if _dot(n, n) <= (scale * 1e-9) ** 4:
            return False
        nrm[i, 0], nrm[i, 1], nrm[i, 2] = n
        b = _box(P, t, scale * _EPS)
        for c in range(3):
            box[i, c] = b[c]
            box[i, 3 + c] = b[3 + c]
            ub[c] = min(ub[c], b[c])
            ub[3 + c] = max(ub[3 + c], b[3 + c])
        for j in range(i):
            if _crosses(P, t, n, new[j], (nrm[j, 0], nrm[j, 1], nrm[j, 2]), tol, fold):
                return False
    seen[-1] += 1
    mark = seen[-1]
    for f in old:
        seen[f] = mark
    lo, gs, dims, head, nface, nnext, nver, fver, fbox, used = grid
    x0, y0, z0, x1, y1, z1 = _cells((ub[0], ub[1], ub[2], ub[3], ub[4], ub[5]), lo, gs, dims)
    for x in range(x0, x1 + 1):
        for y in range(y0, y1 + 1):
            for z in range(z0, z1 + 1):
                c = (x * dims[1] + y) * dims[2] + z
                s = head[c]
                prev = -1
                while s >= 0:
                    f = nface[s]
                    nxt = nnext[s]
                    if nver[s] != fver[f]:  # stale (or dead): unlink
                        if prev < 0:
                            head[c] = nxt
                        else:
                            nnext[prev] = nxt
                        s = nxt
                        continue
                    prev = s
                    s = nxt
                    if seen[f] == mark:
                        continue
                    seen[f] = mark
                    bf = (fbox[f, 0], fbox[f, 1], fbox[f, 2], fbox[f, 3], fbox[f, 4], fbox[f, 5])
                    ng = (np.nan, 0.0, 0.0)
                    for i in range(k):
                        if _apart((box[i, 0], box[i, 1], box[i, 2], box[i, 3], box[i, 4],
                                   box[i, 5]), bf):  # fmt: skip
                            continue
                        g = F[f]
                        if ng[0] != ng[0]:
                            ng = _normal(P, g[0], g[1], g[2])
                        ni = (nrm[i, 0], nrm[i, 1], nrm[i, 2])
                        if _crosses(P, new[i], ni, g, ng, tol, fold):
                            return False
    return True
