"""Near-flat edges that a volume mesher flips: TetGen's facet merging, played in advance.

TetGen's ``-p`` (what the ``tetgen`` package's ``tetrahedralize()`` runs by default) first
merges the input triangles into facets (``mergefacets`` in tetgen.cxx) and re-triangulates
each facet by Lawson flips (``lawsonflip``), without asking whether a flipped edge is already an
edge or whether the flipped triangles cross the rest of the surface. Where one does, it stops
in ``recoversubfaces`` ("Internal TetGen error"). An edge of two triangles is dissolved

1. where their normals are within 0.1 degree (``facet_separate_ang_tol`` = 179.9), or
2. where a triangle has an angle below 15 degrees (``facet_small_ang_tol``) between two edges
   that are both still edges: the flatter of the two goes if it is within 5.1 degrees of flat
   (``facet_separate_ang_tol`` - 5), triangles in their order, one edge per triangle.

A facet merged by rule 2 is up to 5.1 degrees from plane, and TetGen's quality refinement
(``-q``) puts points into it and flips inside it as if it were plane: in slabs thinner than a
voxel it stops in ``insertpoint`` or ``repair_tet``. So :func:`guard` first splits every triangle
with a corner where rule 2 may act (below 15 degrees, between two edges rule 1 keeps, the flatter
within 5.1 degrees of flat) at its incentre into three (:func:`_split3`): their new edges lie in
the triangle's plane, so rule 1 dissolves them and no corner of the three is between two kept
edges. The triangle's neighbours keep their corners, so one round removes every such corner.

A dissolved edge is flipped where it is not locally Delaunay (its two opposite angles sum past
180 degrees), and the flips go on over the dissolved edges and the new ones, in an order that
decides the result on a facet that is not plane. :func:`guard` leaves those flips nothing to do:
every edge that the two rules may dissolve, in whatever order TetGen meets them, is made
locally Delaunay,

- by a flip, where the new edge is not an edge already and neither new triangle crosses or
  folds onto a face (the exact test of :mod:`isojax._embed`): the pair is within 5.1 degrees
  of flat, so the surface moves by less than that, with the same topology;
- else by a split at the feet of its two opposite vertices (one point where they are close;
  kept within the middle 70 % of the edge): each part then faces its opposite vertices at
  angles below 90 degrees, so it is locally Delaunay. The surface stays the same point set
  (the new vertices lie on the old edge, or inside a split triangle).

Flips and splits change other corners, so this repeats until nothing is left to do (16 rounds
at most, ``left`` counts what remains).
"""

from __future__ import annotations

import numpy as np

from ._embed import crossing_faces

_FLAT = np.cos(np.radians(0.1))  # rule 1
_RIDGE = np.cos(np.radians(5.1))  # rule 2: an edge this close to flat
_SMALL = np.cos(np.radians(15.0))  # rule 2: a corner this sharp
_ROUNDS = 16


def _table(F: np.ndarray, nv: int):
    """(eid, h0, h1, every): half-edge ``h = 3 f + k`` is ``F[f, k] -> F[f, k + 1]``; ``eid[h]``
    its edge (-1 where the edge has other than two triangles: never dissolved), ``h0``/``h1``
    each such edge's two half-edges, ``every`` the keys ``min * nv + max`` of all edges,
    sorted."""
    a, b = F.reshape(-1), F[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b) * nv + np.maximum(a, b)
    o = np.argsort(key, kind="stable")
    k, first, count = np.unique(key[o], return_index=True, return_counts=True)
    two = count == 2
    h0, h1 = o[first[two]], o[first[two] + 1]
    eid = np.full(len(key), -1, np.int64)
    eid[h0] = eid[h1] = np.arange(len(h0))
    return eid, h0, h1, k


def _normals(P, F):
    n = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def _rules(P, F, eid, h0, h1):
    """(gone, ridge): ``gone`` (E,) bool, the edges TetGen's two rules may dissolve (module
    docstring), whatever the order in which it meets them (rule 2 dissolves at most the flatter
    edge of a sharp corner); ``ridge`` the triangles with a corner where rule 2 may dissolve one:
    its two edges both kept by rule 1, the flatter within 5.1 degrees of flat."""
    N = _normals(P, F)
    dot = np.einsum("ij,ij->i", N[h0 // 3], N[h1 // 3])  # NaN (degenerate face): never flat
    flat = dot > _FLAT
    gone = flat.copy()
    # corner at F[f, k + 1], between half-edges 3 f + k and 3 f + k + 1
    u = P[F] - P[F[:, [1, 2, 0]]]  # u[f, k] = F[f, k] - F[f, k + 1]
    w = P[F[:, [2, 0, 1]]] - P[F[:, [1, 2, 0]]]  # F[f, k + 2] - F[f, k + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("fkd,fkd->fk", u, w) / (np.linalg.norm(u, axis=2) * np.linalg.norm(w, axis=2))
    e1 = eid.reshape(-1, 3)
    e2 = e1[:, [1, 2, 0]]
    d = np.nan_to_num(dot, nan=-2.0)
    d1, d2 = d[e1], d[e2]
    corner = (c > _SMALL) & (e1 >= 0) & (e2 >= 0) & (np.maximum(d1, d2) > _RIDGE)
    gone[np.where(d1 >= d2, e1, e2)[corner]] = True
    ridge = (corner & ~flat[e1] & ~flat[e2]).any(axis=1)
    return gone, np.flatnonzero(ridge)


def _split3(P, F, tri):
    """Split each triangle ``tri`` at its incentre into three: (P, F, parent). The new edges lie
    in the triangle's plane (rule 1 dissolves them), so no corner of the three is between two
    edges that TetGen keeps, and each new edge faces angles of half the triangle's, summing to
    less than 90 degrees: locally Delaunay."""
    x, y, z = F[tri, 0], F[tri, 1], F[tri, 2]
    lx = np.linalg.norm(P[y] - P[z], axis=1, keepdims=True)
    ly = np.linalg.norm(P[z] - P[x], axis=1, keepdims=True)
    lz = np.linalg.norm(P[x] - P[y], axis=1, keepdims=True)
    m = (lx * P[x] + ly * P[y] + lz * P[z]) / (lx + ly + lz)
    c = len(P) + np.arange(len(tri))
    keep = np.ones(len(F), bool)
    keep[tri] = False
    new = np.concatenate([np.stack(e, axis=1) for e in ((x, y, c), (y, z, c), (z, x, c))])
    parent = np.concatenate([np.flatnonzero(keep), np.tile(tri, 3)])
    return np.concatenate([P, m]), np.concatenate([F[keep], new]), parent


def _angle(P, p, x, y):
    """The angles at ``p`` of the triangles (p, x, y) (arrays of vertices)."""
    u, w = P[x] - P[p], P[y] - P[p]
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("...d,...d->...", u, w) / (
            np.linalg.norm(u, axis=-1) * np.linalg.norm(w, axis=-1)
        )
    return np.arccos(np.clip(c, -1.0, 1.0))


def _delaunay(P, F, h0, h1) -> np.ndarray:
    """(E,) bool: the edge (half-edges ``h0``, ``h1``) is locally Delaunay: its opposite angles
    sum to at most 180 degrees."""
    f0, k0, f1, k1 = h0 // 3, h0 % 3, h1 // 3, h1 % 3
    x, y = F[f0, k0], F[f0, (k0 + 1) % 3]
    p, q = F[f0, (k0 + 2) % 3], F[f1, (k1 + 2) % 3]
    return ~(_angle(P, p, x, y) + _angle(P, q, x, y) > np.pi)


def _flip(P, F, h0, h1, every, todo):
    """(F, illegal): the edges ``todo`` flipped, at most one per triangle, where the new edge is
    not an edge already and no new triangle crosses (or folds onto) a face; ``illegal`` the
    edges whose flip was either (they are split instead)."""
    nv = len(P)
    F = F.copy()
    used = np.zeros(len(F), bool)
    made, done, illegal = set(), [], []
    for e in todo.tolist():
        fa, fb = h0[e] // 3, h1[e] // 3
        if used[fa] or used[fb]:
            continue
        used[fa] = used[fb] = True
        ka, kb = h0[e] % 3, h1[e] % 3
        x, y, p, q = F[fa, ka], F[fa, (ka + 1) % 3], F[fa, (ka + 2) % 3], F[fb, (kb + 2) % 3]
        pq = min(p, q) * nv + max(p, q)
        j = np.searchsorted(every, pq)
        if pq in made or (j < len(every) and every[j] == pq):
            illegal.append(e)  # an edge already (counting those this round removes)
            continue
        made.add(pq)
        done.append((e, fa, fb, F[fa].copy(), F[fb].copy()))
        F[fa], F[fb] = (p, x, q), (q, y, p)
    while done:  # take back the flips whose triangles cross, until none is left
        which = np.array([f for d in done for f in d[1:3]])
        hit = crossing_faces(P, F, which)
        keep = []
        for d in done:
            if hit[d[1]] or hit[d[2]]:
                F[d[1]], F[d[2]] = d[3], d[4]
                illegal.append(d[0])
            else:
                keep.append(d)
        if len(keep) == len(done):
            break
        done = keep
    return F, np.asarray(illegal, np.int64)


def _split(P, F, h0, h1, edges):
    """Split each of ``edges`` (indices into the table) at the feet of its opposite vertices,
    at most one edge per triangle: (P, F, parent), ``parent`` each new face's old face."""
    newP, keep, newF, parent = [], np.ones(len(F), bool), [], []
    used = np.zeros(len(F), bool)
    nv = len(P)
    for e in edges.tolist():
        fa, fb = h0[e] // 3, h1[e] // 3
        if used[fa] or used[fb]:
            continue
        used[fa] = used[fb] = True
        ka = h0[e] % 3
        x, y = F[fa, ka], F[fa, (ka + 1) % 3]
        d = P[y] - P[x]
        ts = []
        for f in (fa, fb):
            p = next(v for v in F[f] if v != x and v != y)
            ts.append(float(np.clip((P[p] - P[x]) @ d / (d @ d), 0.15, 0.85)))
        ts = sorted(ts)
        if ts[1] - ts[0] < 0.1:
            ts = [0.5 * (ts[0] + ts[1])]
        m = list(range(nv + len(newP), nv + len(newP) + len(ts)))
        newP += [P[x] + t * d for t in ts]
        chain = [x, *m, y]  # x -> y, as in face fa
        for f, path in ((fa, chain), (fb, chain[::-1])):
            p = next(v for v in F[f] if v != x and v != y)
            keep[f] = False
            newF += [(s, t, p) for s, t in zip(path[:-1], path[1:], strict=True)]
            parent += [f] * (len(path) - 1)
    P = np.concatenate([P, np.reshape(newP, (-1, 3))])
    F = np.concatenate([F[keep], np.asarray(newF, F.dtype).reshape(-1, 3)])
    return P, F, np.concatenate([np.flatnonzero(keep), np.asarray(parent, np.int64)])


def guard(P, F):
    """(P, F, parent, same, left): the mesh (P, F) with every edge that TetGen's facet merging
    may flip made locally Delaunay, by a flip where that keeps the mesh embedded and else by a
    split, and every triangle where its second rule would merge a warped facet split in three
    (module docstring), so that TetGen's flips find nothing to do. ``parent`` maps each
    face to the input face it lies in or replaces, ``same`` says it is that face unchanged, and
    ``left`` counts the edges and triangles still to do after the last round (0: none)."""
    P = np.asarray(P, np.float64)
    F = np.asarray(F, np.int64)
    parent, same = np.arange(len(F)), np.ones(len(F), bool)
    for rnd in range(_ROUNDS + 1):
        eid, h0, h1, every = _table(F, len(P))
        may, ridge = _rules(P, F, eid, h0, h1)
        may = np.flatnonzero(may)
        todo = may[~_delaunay(P, F, h0[may], h1[may])]
        if (len(todo) == 0 and len(ridge) == 0) or rnd == _ROUNDS:
            break
        if len(ridge):  # first: rule 2's edges are then kept, and need no flip
            P, F, up = _split3(P, F, ridge)
            parent, same = parent[up], same[up]
            same[len(F) - 3 * len(ridge) :] = False
            continue
        F2, illegal = _flip(P, F, h0, h1, every, todo)
        same &= (F2 == F).all(axis=1)
        F = F2
        if len(illegal):
            P, F, up = _split(P, F, h0, h1, illegal)
            cut = np.bincount(up, minlength=len(parent))[up] > 1
            parent, same = parent[up], same[up] & ~cut
    return P, F, parent, same, len(todo) + len(ridge)
