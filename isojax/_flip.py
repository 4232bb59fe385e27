"""Step 4's edge flips of :mod:`isojax._contract`: each edge of a pair of triangles that
the flip makes flat (to 30 degrees) and of a larger smallest angle is flipped, where the face
grid's exact test (:func:`isojax._facegrid._clear`) finds that the new pair crosses no face.

The faces of an edge are found through opposite half-edges, built once per call from the
vertex-face lists and kept up to date by each flip.
"""

from __future__ import annotations

import numpy as np

from ._embed import _dot, _min_angle, _normal
from ._facegrid import _clear, _grid_add, _new_grid
from ._jit import numba

_FLAT = np.cos(np.radians(30.0))  # flips only in quads flat to 30 degrees


@numba.njit(cache=True)
def _vertex_faces(F, falive, nv):
    """Linked lists of each vertex's live faces: head, tail, face, next."""
    vhead = np.full(nv, -1, np.int64)
    vtail = np.full(nv, -1, np.int64)
    vf = np.empty(3 * F.shape[0], np.int64)
    vn = np.full(3 * F.shape[0], -1, np.int64)
    k = 0
    for i in range(F.shape[0]):
        if not falive[i]:
            continue
        for c in range(3):
            a = F[i, c]
            vf[k] = i
            if vhead[a] < 0:
                vhead[a] = k
            else:
                vn[vtail[a]] = k
            vtail[a] = k
            k += 1
    return vhead, vtail, vf, vn


@numba.njit(cache=True)
def _opposites(F, falive, vhead, vf, vn):
    """The half-edge across each live one, ``3 f + k`` for edge ``k`` of face ``f`` (from
    ``F[f, k+1]`` to ``F[f, k+2]``, indices mod 3), or -1; found in the vertex-face lists
    (stale entries are checked and skipped)."""
    opp = np.full(3 * F.shape[0], -1, np.int64)
    for f in range(F.shape[0]):
        if not falive[f]:
            continue
        for k in range(3):
            a, b = F[f, (k + 1) % 3], F[f, (k + 2) % 3]
            j = vhead[b]
            while j >= 0 and opp[3 * f + k] < 0:
                h = vf[j]
                j = vn[j]
                if falive[h] and h != f:
                    for m in range(3):
                        if F[h, (m + 1) % 3] == b and F[h, (m + 2) % 3] == a:
                            opp[3 * f + k] = 3 * h + m
    return opp


@numba.njit(cache=True)
def _adjacent(c, d, f, F, opp):
    """Vertices ``c`` and ``d`` share an edge: ``d`` is among the vertices around ``c``,
    walked over the half-edges from face ``f`` (which holds ``c``) one way round and, where
    that meets a boundary, the other. Where a walk does not end within 4096 faces, say yes
    (the flip is then not made)."""
    for side in (2, 1):  # across the edge from c to its successor, then from its predecessor
        h = f
        for _ in range(4096):
            p = 0 if F[h, 0] == c else (1 if F[h, 1] == c else 2)
            if F[h, (p + 1) % 3] == d or F[h, (p + 2) % 3] == d:
                return True
            e = opp[3 * h + (p + side) % 3]
            if e < 0:
                break  # a boundary: walk the other way
            h = e // 3
            if h == f:
                return False
        else:
            return True
    return False


@numba.njit(cache=True)
def _link(opp, x, y):
    opp[x] = y
    if y >= 0:
        opp[y] = x


@numba.njit(cache=True)
def _flips(P, F, falive, frozen, vhead, vf, vn, seen, scale, grid):
    """The flips of step 4 on the live faces, in place (the vertex-face lists then hold
    stale entries: rebuild them before collapsing). Returns (flips, grid)."""
    opp = _opposites(F, falive, vhead, vf, vn)
    stack = []
    for f in range(F.shape[0]):
        if falive[f]:
            for k in range(3):
                if F[f, (k + 1) % 3] < F[f, (k + 2) % 3] and opp[3 * f + k] >= 0:
                    stack.append(3 * f + k)
    nflip = 0
    new = np.empty((2, 3), np.int64)
    old = np.empty(2, np.int64)
    while len(stack) > 0:
        e = stack.pop()
        fi, k = e // 3, e % 3
        o = opp[e]
        if o < 0:
            continue
        gi, j = o // 3, o % 3
        # fi = (c, a, b) and gi = (d, b, a), cyclically; the flip makes (c, a, d), (d, b, c)
        c, a, b, d = F[fi, k], F[fi, (k + 1) % 3], F[fi, (k + 2) % 3], F[gi, j]
        if c == d or frozen[a] or frozen[b] or frozen[c] or frozen[d]:
            continue
        if (
            min(_min_angle(P, c, a, d), _min_angle(P, d, b, c))
            <= min(_min_angle(P, c, a, b), _min_angle(P, d, b, a)) + 1e-12
        ):
            continue  # the flip must raise the pair's smallest angle
        nf0 = _normal(P, c, a, b)
        ng0 = _normal(P, d, b, a)
        n1 = _normal(P, c, a, d)
        n2 = _normal(P, d, b, c)
        no = (nf0[0] + ng0[0], nf0[1] + ng0[1], nf0[2] + ng0[2])  # the old pair's normal
        if (_dot(n1, n2) < _FLAT * np.sqrt(_dot(n1, n1) * _dot(n2, n2))
                or _dot(n1, no) <= 0.0 or _dot(n2, no) <= 0.0):  # fmt: skip
            continue  # the new pair must be flat (the old one may fold: a sliver's normal)
        new[0, 0], new[0, 1], new[0, 2] = c, a, d
        new[1, 0], new[1, 1], new[1, 2] = d, b, c
        old[0], old[1] = fi, gi
        if _adjacent(c, d, fi, F, opp):
            continue  # the edge c-d is there already
        if not _clear(new, old, F, P, seen, scale, grid):
            continue
        ca, bc = opp[3 * fi + (k + 2) % 3], opp[3 * fi + (k + 1) % 3]
        ad, db = opp[3 * gi + (j + 1) % 3], opp[3 * gi + (j + 2) % 3]
        F[fi, 0], F[fi, 1], F[fi, 2] = c, a, d
        F[gi, 0], F[gi, 1], F[gi, 2] = d, b, c
        _link(opp, 3 * fi, ad)  # edge 0 of (c, a, d): a -> d
        _link(opp, 3 * fi + 1, 3 * gi + 1)  # d -> c and c -> d
        _link(opp, 3 * fi + 2, ca)
        _link(opp, 3 * gi, bc)
        _link(opp, 3 * gi + 2, db)
        grid = _grid_add(fi, F, P, grid)
        grid = _grid_add(gi, F, P, grid)
        nflip += 1
        for h in (3 * fi + 2, 3 * fi, 3 * gi + 2, 3 * gi):
            stack.append(h)
    return nflip, grid


@numba.njit(cache=True)
def _reflip(P, F, frozen, scale, lo, g, dims):
    """Step 4's flips of the whole mesh (P, F), in place (after :func:`_split_in`)."""
    falive = np.ones(F.shape[0], np.bool_)
    vhead, _, vf, vn = _vertex_faces(F, falive, P.shape[0])
    grid = _new_grid(F, P, lo, g, dims)
    seen = np.zeros(F.shape[0] + 1, np.int64)
    return _flips(P, F, falive, frozen, vhead, vf, vn, seen, scale, grid)[0]
