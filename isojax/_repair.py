"""Repairs that keep a mesh the boundary of a union of Delaunay tetrahedra (docs/design.md §7).

The restricted Delaunay mesh of :mod:`isojax.delaunay` is the boundary between the
Delaunay tetrahedra with inside and with outside circumcentres. Where the sample is
too coarse for the surface, inside tetrahedra touch along an edge (a non-manifold
edge), or a sample's tetrahedra all lie on one side (the sample is in no triangle).
Moving a tetrahedron to the other side toggles its four faces: the mesh stays closed
and oriented. Refinement (:mod:`isojax._refine`) runs both repairs after every
triangulation and checks the topology of the result like any other mesh.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .quality import triangle_quality


def _circumcentres(t: np.ndarray) -> np.ndarray:
    """Circumcentres of triangles ``t`` (m, 3, 3)."""
    a, b = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    n = np.cross(a, b)
    la, lb = np.sum(a * a, axis=1), np.sum(b * b, axis=1)
    num = la[:, None] * np.cross(b, n) + lb[:, None] * np.cross(n, a)
    return t[:, 0] + num / (2.0 * np.maximum(np.sum(n * n, axis=1), 1e-300))[:, None]


def attach_isolated(pts, faces, reach):
    """Split a face by each sample that lies in no triangle; returns ``(faces, split)``.

    Such a sample ``p`` is a cap: its restricted Voronoi cell is bounded by one Voronoi
    facet, so no Voronoi edge of its cell crosses the surface and every Delaunay
    tetrahedron at ``p`` lies on one side. The mesh is the boundary between the Delaunay
    tetrahedra with inside and with outside circumcentres (:mod:`isojax.delaunay`); moving
    one tetrahedron ``(p, a, b, c)`` with ``abc`` a mesh face to the other side glues a
    ball along one disk, which keeps the topology, and replaces ``abc`` by the three
    triangles ``abp, bcp, cap``: a face split, so the mesh stays a closed oriented
    manifold. ``(p, a, b, c)`` must be a Delaunay tetrahedron (empty circumsphere, checked
    against every sample); among the faces within ``2 reach[p]`` that qualify, the split
    with the largest smallest angle is taken. Samples with none stay isolated.
    """
    n = pts.shape[0]
    faces = np.asarray(faces, np.int64).copy()
    split = 0
    tree = cKDTree(pts)
    for _ in range(4):  # two samples may want one face: the second retries with the new faces
        used = np.zeros(n, bool)
        used[faces.ravel()] = True
        lone = np.flatnonzero(~used)
        if lone.size == 0 or faces.shape[0] == 0:
            break
        near = cKDTree(pts[faces].mean(axis=1)).query_ball_point(pts[lone], 2.0 * reach[lone])
        taken = np.zeros(faces.shape[0], bool)
        new = []
        for p, cand in zip(lone, near, strict=True):
            cand = np.asarray(cand, np.int64)
            cand = cand[~taken[cand]]
            if cand.size == 0:
                continue
            f = faces[cand]
            q = np.concatenate([np.broadcast_to(pts[p], (cand.size, 1, 3)), pts[f]], axis=1)
            m = q[:, 1:] - q[:, :1]
            det = np.linalg.det(m)
            flat = np.abs(det) <= 1e-12 * np.prod(np.linalg.norm(m, axis=2), axis=1)
            m[flat] = np.eye(3)  # placeholder, dropped below
            x = q[:, 0] + np.linalg.solve(m, 0.5 * np.sum(m * m, axis=2)[..., None])[..., 0]
            tri = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1)  # (k, 3, 2)
            t3 = np.concatenate([pts[tri], np.broadcast_to(pts[p], (cand.size, 3, 1, 3))], axis=2)
            tq = triangle_quality(t3.reshape(-1, 3), np.arange(9 * cand.size).reshape(-1, 3))
            angle = tq["min_angle"].reshape(-1, 3).min(axis=1)
            angle[flat] = -1.0
            for i in np.argsort(-angle):
                if angle[i] < 0.0:
                    break
                rad = np.linalg.norm(x[i] - q[i, 0]) * (1.0 - 1e-9)
                if tree.query_ball_point(x[i], rad, return_length=True) > 4:
                    continue
                inner = tree.query_ball_point(x[i], rad)
                if set(inner) <= {int(p), *f[i].tolist()}:  # empty: Delaunay
                    taken[cand[i]] = True
                    a, b, c = f[i]
                    new.append([[a, b, p], [b, c, p], [c, a, p]])
                    break
        if not new:
            break
        split += len(new)
        faces = np.concatenate([faces[~taken], np.concatenate(new)])
    return faces, split


def _oriented(a, b, c, d, pts, inside_tet):
    """Face ``abc`` of the tetrahedron ``abcd``, wound with its normal outward: away from
    ``d`` if the tetrahedron is inside, towards ``d`` if it is outside."""
    n = np.cross(pts[b] - pts[a], pts[c] - pts[a])
    away = np.dot(n, pts[d] - pts[a]) < 0.0
    return (a, b, c) if away == inside_tet else (a, c, b)


def repair_edges(pts, faces, cells, sign, reach, passes: int = 3):
    """Make each non-manifold edge manifold by moving Delaunay tetrahedra across the mesh.

    The mesh is the boundary of a union of Delaunay tetrahedra (:mod:`isojax.delaunay`).
    An edge with 4, 6, ... triangles has its tetrahedra alternate inside and outside
    more than twice around it. The tetrahedra around the edge are those of a Delaunay
    triangulation of the samples near it (kept only if their circumspheres lie within
    that neighbourhood, so that they are global Delaunay tetrahedra); their sides follow
    from the mesh's faces and winding. Where the field at the edge's midpoint is inside,
    every outside run but the largest moves inside (the inside parts join along the edge),
    otherwise every inside run but the largest moves outside. Moving a tetrahedron toggles
    its four faces, so the mesh stays the boundary of a union of tetrahedra: closed and
    oriented. A move that would leave an edge with an odd number of triangles is undone.
    Returns ``(faces, moved)``; the topology is then checked like any other mesh.
    """
    from scipy.spatial import Delaunay

    n = pts.shape[0]
    faces = np.asarray(faces, np.int64)
    moved = 0
    tree = cKDTree(pts)
    for _ in range(passes):
        e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        code, mult = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
        bad = code[mult > 2]
        if bad.size == 0:
            break
        bu, bv = bad // n, bad % n
        mids = 0.5 * (pts[bu] + pts[bv])
        rads = 3.0 * np.maximum.reduce(
            [reach[bu], reach[bv], np.linalg.norm(pts[bu] - pts[bv], axis=1)]
        )
        locals_ = tree.query_ball_point(mids, rads)
        # only faces with a vertex in some neighbourhood can change; every face of an
        # edge between two such vertices is among them, so their edge counts are whole
        near = np.zeros(n, bool)
        near[np.concatenate([np.asarray(x, np.int64) for x in locals_])] = True
        insub = near[faces].any(axis=1)
        sub = faces[insub]
        current = {tuple(sorted(f)): tuple(f) for f in sub.tolist()}
        se = np.sort(sub[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        scode, smult = np.unique(se[:, 0] * n + se[:, 1], return_counts=True)
        edge_count = dict(zip(scode.tolist(), smult.tolist(), strict=True))
        touched = set()
        for c, mid, rad, local in zip(bad.tolist(), mids, rads.tolist(), locals_, strict=True):
            u, v = c // n, c % n
            if u in touched or v in touched:
                continue  # one edge at a time per neighbourhood, then re-check
            local = np.asarray(local, np.int64)
            if local.size < 5:
                continue
            try:
                tri = Delaunay(pts[local])
            except Exception:  # noqa: BLE001 - qhull refuses flat sets: leave the edge
                continue
            simp = local[tri.simplices]
            ring = simp[np.any(simp == u, axis=1) & np.any(simp == v, axis=1)]
            if ring.shape[0] < 3:
                continue
            q = pts[ring]
            m = q[:, 1:] - q[:, :1]
            det = np.linalg.det(m)
            if np.any(np.abs(det) < 1e-14 * rad**3):
                continue
            cc = q[:, 0] + np.linalg.solve(m, 0.5 * np.sum(m * m, axis=2)[..., None])[..., 0]
            cr = np.linalg.norm(cc - q[:, 0], axis=1)
            if np.any(np.linalg.norm(cc - mid, axis=1) + cr > rad):
                continue  # a circumsphere leaves the neighbourhood: not surely Delaunay
            # the apexes of each tetrahedron around uv, and the ring's order
            apex = np.array([[w for w in t if w != u and w != v] for t in ring.tolist()])
            side = np.zeros(len(ring), np.int8)  # +1 inside, -1 outside, 0 unknown
            for k, (w1, w2) in enumerate(apex.tolist()):
                for w, other in ((w1, w2), (w2, w1)):
                    f = current.get(tuple(sorted((u, v, w))))
                    if f is not None:
                        a, b, cc_ = f
                        nrm = np.cross(pts[b] - pts[a], pts[cc_] - pts[a])
                        s_ = -1 if np.dot(nrm, pts[other] - pts[a]) > 0 else 1
                        if side[k] not in (0, s_):
                            side[k] = 2  # contradictory: the local triangulation differs
                        else:
                            side[k] = s_
            if np.any(side == 2) or np.all(side == 0):
                continue
            # propagate across faces that are not in the mesh
            order = _ring_order(apex)
            if order is None:
                continue
            k0 = int(np.flatnonzero(side[order] != 0)[0])
            lab = np.zeros(len(order), np.int8)
            lab[k0] = side[order][k0]
            for step in range(1, len(order)):
                i, j = order[(k0 + step - 1) % len(order)], order[(k0 + step) % len(order)]
                shared = set(apex[i].tolist()) & set(apex[j].tolist())
                w = shared.pop()
                wall = tuple(sorted((u, v, w))) in current
                lab[(k0 + step) % len(order)] = (
                    -lab[(k0 + step - 1) % len(order)]
                    if wall
                    else lab[(k0 + step - 1) % len(order)]
                )
            if np.any((side[order] != 0) & (side[order] != lab)):
                continue
            runs = _runs(lab)
            if len(runs) <= 2:
                continue
            val, _ = cells.value(mid[None])
            join = bool(np.isfinite(val[0])) and sign * float(val[0]) < 0.0
            target = -1 if join else 1  # the label of the runs to move
            cand = [r for r in runs if lab[r[0]] == target]
            cand.sort(key=len)
            flip = [order[i] for r in cand[:-1] for i in r]
            change = {}  # face key -> new winding, or None (removed)
            for t in flip:
                a, b, c3, d = ring[t].tolist()
                for f, opp in (((a, b, c3), d), ((a, b, d), c3), ((a, c3, d), b), ((b, c3, d), a)):
                    key = tuple(sorted(f))
                    there = change[key] is not None if key in change else key in current
                    change[key] = None if there else _oriented(*f, opp, pts, target == -1)
            delta = {}
            for key, f in change.items():
                sgn = (f is not None) - (key in current)
                for x, y in ((key[0], key[1]), (key[1], key[2]), (key[0], key[2])):
                    delta[x * n + y] = delta.get(x * n + y, 0) + sgn
            if any((edge_count.get(k, 0) + dv) % 2 for k, dv in delta.items()):
                continue  # the local triangulation disagrees with the mesh: leave the edge
            for key, f in change.items():
                if f is None:
                    current.pop(key, None)
                else:
                    current[key] = f
            for k, dv in delta.items():
                edge_count[k] = edge_count.get(k, 0) + dv
            moved += len(flip)
            touched.update(ring.ravel().tolist())
        faces = np.concatenate(
            [faces[~insub], np.array(list(current.values()), np.int64).reshape(-1, 3)]
        )
    return faces, moved


def _ring_order(apex):
    """Cyclic order of the tetrahedra around an edge (consecutive ones share an apex)."""
    k = apex.shape[0]
    at = {}
    for i, (w1, w2) in enumerate(apex.tolist()):
        at.setdefault(w1, []).append(i)
        at.setdefault(w2, []).append(i)
    if any(len(x) != 2 for x in at.values()):
        return None
    order, cur = [0], 0
    w = apex[0, 1]
    for _ in range(k - 1):
        nxt = [i for i in at[w] if i != cur][0]
        order.append(nxt)
        w = apex[nxt, 0] if apex[nxt, 1] == w else apex[nxt, 1]
        cur = nxt
    return np.array(order) if len(set(order)) == k else None


def _runs(lab):
    """Maximal cyclic runs of equal labels, as lists of positions."""
    k = len(lab)
    start = next((i for i in range(k) if lab[i] != lab[i - 1]), None)
    if start is None:
        return [list(range(k))]
    runs, cur = [], [start]
    for s in range(1, k):
        i = (start + s) % k
        if lab[i] == lab[cur[-1]]:
            cur.append(i)
        else:
            runs.append(cur)
            cur = [i]
    runs.append(cur)
    return runs
