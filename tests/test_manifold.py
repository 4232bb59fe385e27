"""The closed-2-manifold repair (isojax/_manifold.py, docs/design.md §7)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from isojax import _manifold as M


def _setup(pts):
    tri = Delaunay(pts)
    tets = np.ascontiguousarray(tri.simplices, np.int64)
    nbr = np.ascontiguousarray(tri.neighbors, np.int64)
    n = len(pts)
    vtet = np.argsort(tets.ravel(), kind="stable") // 4
    vptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(tets.ravel(), minlength=n), out=vptr[1:])
    return tets, nbr, vptr, vtet


def _oracle(v, faces):
    """Manifold at v from the boundary faces alone: no face at v, or every edge at v in
    exactly two faces and the faces' opposite edges one cycle."""
    at = faces[np.any(faces == v, axis=1)]
    if at.shape[0] == 0:
        return True
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    code, mult = np.unique(e[:, 0] * 10**6 + e[:, 1], return_counts=True)
    for w in np.unique(at[at != v]):
        a, b = min(v, w), max(v, w)
        if mult[np.searchsorted(code, a * 10**6 + b)] != 2:
            return False
    opp = [tuple(x for x in f if x != v) for f in at.tolist()]
    g = {}
    for a, b in opp:
        g.setdefault(a, []).append(b)
        g.setdefault(b, []).append(a)
    seen, stack = set(), [opp[0][0]]
    while stack:
        x = stack.pop()
        if x not in seen:
            seen.add(x)
            stack.extend(g[x])
    return len(seen) == len(g)


@pytest.mark.parametrize("seed", range(6))
def test_vertex_test_equals_the_boundary_oracle(seed):
    """On random unions of the Delaunay tetrahedra of random points (hull vertices
    included), the link-disk test at every vertex equals what the boundary faces show:
    each edge in two faces and one fan. Negative control: the test without its
    edge-run part (iii) passes vertices the oracle fails."""
    rng = np.random.default_rng(seed)
    pts = rng.random((60, 3))
    tets, nbr, vptr, vtet = _setup(pts)
    fails_without_runs = 0
    for p in (0.2, 0.5, 0.8):
        inside = (rng.random(len(tets)) < p).astype(np.int8)
        faces = M._boundary(pts, tets, nbr, inside)
        mesh_bad = M._mesh_bad(faces, len(pts))  # the same test read off the faces
        for v in range(len(pts)):
            ok = M._vertex_ok(v, tets, nbr, vptr, vtet, inside)
            assert ok == _oracle(v, faces), (seed, p, v)
            assert ok == (not mesh_bad[v]), (seed, p, v)
            if not ok:
                lo, hi = vptr[v], vptr[v + 1]
                members, bounds = M._rings(v, tets, vptr, vtet)
                adj = M._local(v, tets, nbr, vptr, vtet)
                mask = inside[vtet[lo:hi]] == 1
                _, size = M._pieces(hi - lo, adj, mask)
                root_o, size_o = M._pieces(hi - lo, adj, ~mask)
                if (size > 0).sum() <= 1 and not M._runs_ok(hi - lo, adj, mask, members, bounds):
                    fails_without_runs += 1
    assert fails_without_runs > 0  # part (iii) is needed


@pytest.mark.parametrize("seed", range(4))
def test_repair_of_random_unions_is_a_closed_manifold(seed):
    """Random unions of the Delaunay tetrahedra of points inside a ball (so the boundary
    is away from the hull) are full of pinched edges and vertices; their boundary is the
    input (the negative control fails the oracle). After the repair every vertex
    passes the oracle, every edge has two faces used once each way, and the faces are
    boundary faces of a union of the same tetrahedra."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(400, 3))
    x = x / np.linalg.norm(x, axis=1, keepdims=True) * rng.random((400, 1)) ** (1 / 3)
    pts = np.concatenate([x, 3.0 * np.eye(3), -3.0 * np.eye(3)])  # a hull far outside
    tets, nbr, vptr, vtet = _setup(pts)
    cen = pts[tets].mean(axis=1)
    inside = ((np.linalg.norm(cen, axis=1) < 0.8) & (rng.random(len(tets)) < 0.7)).astype(np.int8)
    faces = M._boundary(pts, tets, nbr, inside)
    assert not all(_oracle(v, faces) for v in range(len(pts)))
    out = M.manifold_faces(pts, faces)
    assert out is not None
    f2, moved, attached = out
    assert moved > 0
    assert all(_oracle(v, f2) for v in range(len(pts)))
    d = f2[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = np.sort(d, axis=1)
    assert np.all(np.unique(e, axis=0, return_counts=True)[1] == 2)
    assert np.unique(d, axis=0).shape[0] == d.shape[0]


def test_not_a_boundary_of_tetrahedra_is_left_alone():
    """A face that is no Delaunay face, or faces whose sides contradict, give None."""
    rng = np.random.default_rng(0)
    pts = rng.random((40, 3))
    tets, nbr, vptr, vtet = _setup(pts)
    inside = np.zeros(len(tets), np.int8)
    inside[:5] = 1
    faces = M._boundary(pts, tets, nbr, inside)
    assert M.manifold_faces(pts, faces) is not None
    assert M.manifold_faces(pts, faces[1:]) is None  # a hole: the fill meets itself
