"""What TetGen's facet merging would flip, or merge into a warped facet, is dealt with first
(isojax._facetmerge).

Oracles: TetGen itself (its default ``tetrahedralize()``, ``-pq``, in a subprocess, since it
may crash), the exact crossing test of :mod:`isojax._embed`, and the mesh's own topology.
Negative control: the same meshes without the guard, which TetGen refuses.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from isojax._embed import crossing_faces
from isojax._facetmerge import _delaunay, _rules, _table, guard

_TETGEN = """
import json, sys, numpy as np, tetgen
d = np.load(sys.argv[1])
tetgen.TetGen(d["V"], d["F"]).tetrahedralize(**json.loads(sys.argv[2]))
"""


def tetgen_accepts(tmp_path, P, F, **options) -> bool:
    """TetGen's ``tetrahedralize(**options)`` (default: ``-pq``) fills the mesh, in a subprocess
    (it can crash)."""
    pytest.importorskip("tetgen")
    path = tmp_path / "mesh.npz"
    np.savez(path, V=np.asarray(P, np.float64), F=np.asarray(F, np.int64))
    cmd = [sys.executable, "-c", _TETGEN, str(path), json.dumps(options)]
    return subprocess.run(cmd, capture_output=True).returncode == 0


def _thin_tetrahedron(eps, half_width):
    """u, w on the x axis, p, q across it at height ``eps``: the pair (u, w, p), (w, u, q) is
    within a fraction of a degree of flat and not Delaunay, and p q is an edge already."""
    P = np.array([[-1, 0, 0], [1, 0, 0], [0, half_width, eps], [0, -half_width, eps]], float)
    F = np.array([[0, 1, 2], [1, 0, 3], [2, 3, 1], [3, 2, 0]])
    c = P.mean(axis=0)
    for i, f in enumerate(F):  # outward
        if np.cross(P[f[1]] - P[f[0]], P[f[2]] - P[f[0]]) @ (P[f].mean(axis=0) - c) < 0:
            F[i] = f[::-1]
    return P, F


def _euler(F, nv):
    e = {frozenset(e) for f in F.tolist() for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    return nv - len(e) + len(F)


def _to_do(P, F):
    eid, h0, h1, _ = _table(F, len(P))
    may, ridge = _rules(P, F, eid, h0, h1)
    return int((may & ~_delaunay(P, F, h0, h1)).sum()) + len(ridge)


def _check_guarded(P0, F0, P, F, parent, same, left):
    """Closed, the same topology, embedded, nothing left for TetGen to flip; every new vertex
    on an input face and every unchanged face its parent."""
    assert left == 0 and _to_do(P, F) == 0
    assert np.array_equal(P[: len(P0)], P0)
    assert _euler(F, len(P)) == _euler(F0, len(P0))
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert (count == 2).all()  # closed, manifold
    assert not crossing_faces(P, F).any()
    assert np.array_equal(F[same], F0[parent[same]])
    # each new vertex on the input surface (an edge's split, or a ridge triangle's incentre),
    # or on a flipped pair (within 5.1 degrees of flat: it moves by under 5 % of an edge)
    new = P[len(P0) :]
    if len(new):
        tri = P0[F0]
        near = trimesh.triangles.closest_point(
            np.repeat(tri, len(new), axis=0), np.tile(new, (len(F0), 1))
        )
        dist = (
            np.linalg.norm(near - np.tile(new, (len(F0), 1)), axis=1)
            .reshape(len(F0), -1)
            .min(axis=0)
        )
        edge = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max()
        assert (dist < 0.05 * edge).all()


def test_a_thin_tetrahedron_tetgen_refuses_is_split(tmp_path):
    """A tetrahedron 0.001 thick: TetGen dissolves its long edge (a 11 degree corner beside a
    flat edge: rule 2), flips it onto the edge p q that exists already, and fails. The guard
    splits the two triangles with that corner at their incentres (then no corner is between two
    edges TetGen keeps, and the long edge stays), and TetGen fills it."""
    P0, F0 = _thin_tetrahedron(0.001, 0.2)
    eid, h0, h1, _ = _table(F0, len(P0))
    may, ridge = _rules(P0, F0, eid, h0, h1)
    assert may.sum() == 1 and not _delaunay(P0, F0, h0[may], h1[may]).any()
    assert sorted(ridge) == [0, 1]  # the two triangles on the long edge
    P, F, parent, same, left = guard(P0, F0)
    _check_guarded(P0, F0, P, F, parent, same, left)
    assert len(P) == 6 and sorted(np.unique(parent[~same])) == [0, 1]  # only those two changed
    assert not tetgen_accepts(tmp_path, P0, F0)  # negative control
    assert tetgen_accepts(tmp_path, P, F)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_guard_leaves_nearly_flat_meshes_nothing_to_flip(seed):
    """Random closed meshes with many nearly flat, sharp, non-Delaunay pairs: a sphere's convex
    hull squashed to a thin lens (both sides nearly flat, 1-2 % thick). After the guard no edge
    that TetGen may dissolve is left non-Delaunay, the mesh is embedded with the same topology,
    and what changed is flips and splits. Negative control: before it, some such edge."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(seed)
    x = rng.normal(size=(rng.integers(40, 120), 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    x[:, 2] *= rng.uniform(0.005, 0.02)
    hull = ConvexHull(x)
    F0 = hull.simplices.copy()
    c = x.mean(axis=0)
    for i, f in enumerate(F0):
        if np.cross(x[f[1]] - x[f[0]], x[f[2]] - x[f[0]]) @ (x[f].mean(axis=0) - c) < 0:
            F0[i] = f[::-1]
    used = np.unique(F0)
    P0 = x[used]
    F0 = np.searchsorted(used, F0)
    assert _to_do(P0, F0) > 0
    _check_guarded(P0, F0, *guard(P0, F0))
