"""Refinement of a restricted Delaunay mesh to the surface's topology (docs/design.md §7).

The restricted Delaunay triangulation (RDT) of a sample is homeomorphic to the surface
when every Voronoi face that meets the surface meets it in a topological ball
(Edelsbrunner and Shah). The trilinear interpolant has creases, near-pinches and blobs
smaller than ``r``, where a uniform sample cannot have that property. This module checks
it through what the RDT shows and inserts exact surface points where it fails (Chew's
rule: the centre of a surface Delaunay ball, i.e. a crossing of a Voronoi edge, as in
Cheng-Dey-Ramos-Ray, DelIso and Boissonnat-Oudot), then meshes again, until nothing fails.

Violations, per kind (the keys of ``mesh.metadata["violations"]``):

``voronoi_edge``
    a facet's dual Voronoi edge crosses the surface more than once (all crossings are
    counted exactly: the field along the edge is a cubic per voxel); the crossing
    farthest from the facet's vertices is inserted.
``edge``
    an edge with other than two triangles away from the volume's box (a Voronoi facet
    that meets the surface in other than one arc, or a missed facet); the crossing of
    its incident facet with the largest surface Delaunay ball is inserted.
``orientation``
    two triangles that traverse an edge in the same direction (inconsistent winding).
``umbrella``
    a sample whose triangles do not form one disk around it (none, or several fans): the
    Voronoi cell meets the surface in a non-disk or in several pieces.
``component``
    a Voronoi cell that reaches a second connected component of the surface (a blob,
    or a sheet within ``r``, with no sample of its own): found with probe points, the
    exact edge crossings of the voxels, labelled by the components of the marching-cubes
    mesh (:func:`isojax.marching_cubes`, whose cube interiors are the interpolant's); a probe
    of that component is inserted, and a component with no triangle of its own (a blob
    with fewer than four samples) gets at once the crossings of six axis rays from its
    centre (an octahedron: what a closed mesh of a small, possibly thin blob needs; no
    smallest ball applies to them).

``topology``
    a component of the surface whose mesh has the wrong topology (a lost handle or
    tunnel, a missed sheet, two pieces where there is one) although every local check
    passes. The surface's components and their Euler characteristics are those of the
    marching-cubes mesh (:func:`isojax.marching_cubes`, whose cube interiors are the
    interpolant's: exact on headsq and the CT bunny, one handle off on the pelvis; components
    cut by the volume's box are not compared). Each
    triangle belongs to the component of its vertices (their nearest probe); a triangle
    whose vertices lie on different components is a bridge, and its component counts as
    wrong too. Where a component is wrong, its restricted Voronoi cells are traced on
    a finer marching-cubes mesh (``FINE`` cells per voxel edge; each vertex in the cell
    of its nearest sample): a cell that is not a disk (Euler characteristic <= 0: a
    handle or tunnel inside it, or a thin tube through one of its facets) gets its
    farthest surface point. Once the Voronoi-edge, edge and orientation checks pass,
    probes farther from every triangle than twice their nearest-sample distance (a lost
    sheet), and the farthest crossing of each Voronoi edge on that component crossed an
    even number of times (a facet left out of the mesh: a tube or sheet thinner than
    the facet, the usual lost handle) are inserted too.

``quality`` (a shape bound, not a topological violation): a facet whose surface Delaunay
ball is larger than ``ratio`` times its shortest edge; its ball centre is inserted,
which keeps every angle above ``asin(1 / (2 ratio))`` (Chew). Triangles of the plain
Poisson-disk sample (ball <= r, edges >= r) never qualify, so they keep the theorem.

Two repairs run after every triangulation. Both keep the mesh the boundary of a union
of Delaunay tetrahedra (closed and oriented); the faces they make are Delaunay but not
restricted Delaunay, so the shape test above judges them by their own circumradius:

- :func:`isojax._repair.repair_edges`: an edge where inside tetrahedra touch (4, 6, ...
  triangles) is made manifold by moving the tetrahedra of all but one run around it to
  the other side, joining the inside parts where the field at the edge's midpoint is
  inside and separating them otherwise.
- :func:`isojax._repair.attach_isolated`: a sample in no triangle (its restricted
  Voronoi cell is a cap bounded by one Voronoi facet) splits a face with which it forms
  a Delaunay tetrahedron; moving that tetrahedron glues a ball along one disk, so the
  topology is unchanged.

``certified`` therefore means: closed, manifold, oriented, every sample in a triangle,
and per component of the surface one piece with marching cubes' Euler characteristic,
which for closed orientable surfaces is the same surface up to homeomorphism.

Insertions of one round form an independent set: candidates are taken in decreasing
ball radius ``d`` and one is skipped if it lies within ``d`` of one taken before, so
that a new point is never nearer than its own ball radius to another sample.

After insertion the sample is no longer a uniform r-sample. Every surface point stays
within ``r`` of a sample, and a facet's crossing is at most its nearest sample's
distance away, so the search reach ``rho`` of a sample is shrunk to follow the local
spacing: ``min(r, 3 d_2)`` with ``d_2`` its second-nearest-sample distance (``r`` for the
plain sample, whose spacing is ``>= r``). A facet whose ball is larger than the reach
of all its vertices would be missed; a missed facet leaves a hole, which is an ``edge``
violation, so a certified mesh (no violation of any kind) has none.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ._jit import numba
from ._rdt import _crossing, count_crossings

KINDS = ("voronoi_edge", "edge", "orientation", "umbrella", "component", "topology")
_FAR_ON_WRONG = 2.0  # on a wrong component: probes farther than this times their sample distance
FINE = 4  # fine marching-cubes cells per voxel edge, to trace restricted Voronoi cells
RATIO = 1.0 / (2.0 * np.sin(np.radians(26.0)))  # ball / shortest edge: angles >= 26 deg
_REACH_FACTOR = 3.0  # rho = min(r, 3 d_2)
_MAX_ROUNDS = 40
_PATIENCE = 12  # rounds without a better mesh before refinement gives up
_MIN_SCALE = 1.0 / 32.0  # no point is inserted with a ball smaller than this times r
# candidate kind of a bare blob's points (counted as "component"): a one-off insertion,
# so exempt from the smallest ball (a blob may be far smaller than r / 32)
BLOB = len(KINDS) + 1


# ----------------------------------------------------------------------------- kernels


@numba.njit(cache=True, nogil=True, parallel=True)
def voronoi_edge_crossings(faces, segs, pts, keys, corners, org0, h, dims):
    """Per facet: crossings of its dual Voronoi edge, the farthest one and its distance."""
    nf = faces.shape[0]
    count = np.zeros(nf, np.int64)
    far = np.zeros((nf, 4))
    for f in numba.prange(nf):
        out = np.empty(4)
        count[f] = count_crossings(
            segs[f, :3], segs[f, 3:], pts[faces[f, 0]], keys, corners, org0, h, dims, out, True
        )
        far[f] = out
    return count, far


# ----------------------------------------------------------------------------- analysis


class Probes:
    """Exact surface points (the voxels' edge crossings) labelled by surface component."""

    def __init__(self, mesh, fine=None):
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        e = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        g = coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(v.shape[0],) * 2)
        _, lab = connected_components(g, directed=False)
        used = np.zeros(v.shape[0], bool)
        used[f.ravel()] = True
        self.points = v[used]
        _, self.label = np.unique(lab[used], return_inverse=True)
        self.components = int(self.label.max(initial=-1) + 1)
        self.tree = cKDTree(self.points)
        # per component: Euler characteristic, and whether it is closed (no boundary edge)
        remap = np.full(v.shape[0], -1, np.int64)
        remap[used] = np.arange(self.points.shape[0])
        self.euler, self.closed = _component_topology(remap[f], self.label, self.components)
        self._fine, self._fine_mesh = fine, None

    def fine(self):
        """``(points, faces, edges, label)`` of the finer marching-cubes mesh (built once).

        Its vertices lie on the fine grid's edges, along which the trilinear interpolant
        is linear: exact surface points, like the probes.
        """
        if self._fine_mesh is None:
            m = self._fine()
            v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
            _, near = self.tree.query(v)
            e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
            e = np.unique(e[:, 0] * v.shape[0] + e[:, 1])
            e = np.stack([e // v.shape[0], e % v.shape[0]], axis=1)
            self._fine_mesh = (v, f, e, self.label[near])
        return self._fine_mesh


_STAR = np.concatenate([np.eye(3), -np.eye(3)])  # ray directions from a blob's centre


def _spread_probes(probes, which: np.ndarray, cells, k: int = 4):
    """Points spread over each component in ``which`` (a blob with no triangle of its own),
    and the half of their smallest mutual distance (so that :func:`select` keeps them all).

    The points are the exact crossings of six axis rays from the centroid of the blob's
    probes that land on the blob: its extremes on both sides of every axis, which a thin
    blob needs (its four farthest probes lie on the rim, nearly in a plane, and their
    Delaunay ball holds no surface). Where fewer than ``k`` rays land on it, its
    farthest probes (farthest-point order) fill up to ``k``.
    """
    xs, ds = [], []
    order = np.argsort(probes.label, kind="stable")
    bounds = np.searchsorted(probes.label[order], np.arange(probes.components + 1))
    hit = np.empty(6)
    for c in np.flatnonzero(which):
        p = probes.points[order[bounds[c] : bounds[c + 1]]]
        centre = p.mean(axis=0)
        length = 2.0 * float(np.ptp(p, axis=0).max()) + float(cells.h.max())
        star = []
        for u in _STAR:
            if _crossing(centre, centre + length * u, cells.keys, cells.vals, cells.org0,
                         cells.h, cells.dims, hit):  # fmt: skip
                star.append(hit[:3].copy())
        star = np.array(star).reshape(-1, 3)
        if star.shape[0]:
            star = star[probes.label[probes.tree.query(star)[1]] == c]
        q = star
        if q.shape[0] < k:
            take = [0]
            d = np.linalg.norm(p - p[0], axis=1)
            for _ in range(min(k, p.shape[0]) - 1):
                take.append(int(np.argmax(d)))
                d = np.minimum(d, np.linalg.norm(p - p[take[-1]], axis=1))
            q = np.concatenate([q, p[np.unique(take)][: k - q.shape[0]]])
        gap = np.linalg.norm(q[:, None] - q[None], axis=2)
        gap[np.diag_indices(q.shape[0])] = np.inf
        xs.append(q)
        ds.append(np.full(q.shape[0], 0.5 * float(gap.min()) if q.shape[0] > 1 else 0.0))
    return np.concatenate(xs), np.concatenate(ds)


def _component_topology(faces: np.ndarray, label: np.ndarray, k: int):
    """Euler characteristic (V - E + F) and closedness of each of ``k`` labelled pieces.

    ``label`` gives each vertex's piece; every face must lie in one piece.
    """
    n = label.size
    fl = label[faces[:, 0]] if faces.shape[0] else np.zeros(0, np.int64)
    _, first, mult = np.unique(
        np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1) @ np.array([n, 1]),
        return_index=True,
        return_counts=True,
    )
    el = np.repeat(fl, 3)[first]
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    euler = (
        np.bincount(label[used], minlength=k)
        - np.bincount(el, minlength=k)
        + np.bincount(fl, minlength=k)
    )
    open_ = np.bincount(el[mult == 1], minlength=k) > 0
    return euler.astype(np.int64), ~open_


def _topology_check(pts, fc, cells, own_label, probes, dist, near_box, local_ok):
    """Components whose mesh has the wrong topology, and the points to insert on them.

    Local violations are fixed first (they usually are the cause): with any left
    (``local_ok`` false; samples in no triangle do not count) the components are only
    compared, and nothing is inserted.
    """
    faces = fc.faces
    k = probes.components
    nf = faces.shape[0]
    fl = own_label[faces]
    bridge = (fl[:, 0] != fl[:, 1]) | (fl[:, 1] != fl[:, 2])
    wrong = np.zeros(k, bool)
    wrong[fl[bridge].ravel()] = True
    ok = ~bridge
    sub = faces[ok]
    # the mesh's pieces per component: Euler characteristic and number of pieces
    if sub.shape[0]:
        used = np.unique(sub)
        remap = np.full(pts.shape[0], -1, np.int64)
        remap[used] = np.arange(used.size)
        local = remap[sub]
        e = local[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        g = coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(used.size,) * 2)
        npieces, piece = connected_components(g, directed=False)
        vlab = own_label[used]
        euler, _ = _component_topology(local, vlab, k)
        pieces = np.bincount(np.unique(vlab * npieces + piece) // npieces, minlength=k)
    else:
        euler, pieces = np.zeros(k, np.int64), np.zeros(k, np.int64)
    cut = np.zeros(k, bool)  # components cut by the volume's box: not compared
    cut[probes.label[near_box(probes.points)]] = True
    cut |= ~probes.closed
    wrong |= ~cut & ((euler != probes.euler) | (pieces != 1))
    if not (local_ok and nf and wrong.any()):
        return wrong, np.zeros((0, 3)), np.zeros(0)
    from .quality import _TriangleGrid

    # the surface away from the mesh: a lost sheet (probes far from every triangle)
    idx = np.flatnonzero(wrong[probes.label] & (dist > 0.0))
    gap = _TriangleGrid(pts, faces).distance(probes.points[idx])
    lost = idx[gap > _FAR_ON_WRONG * dist[idx]]
    xs, ds = [probes.points[lost]], [dist[lost]]
    # a thin tube or sheet between a facet's vertices: its Voronoi edge crosses the
    # surface an even number of times (so the facet is not in the mesh)
    ev = fc.even_faces[wrong[own_label[fc.even_faces[:, 0]]]]
    if ev.shape[0]:
        _, far = voronoi_edge_crossings(
            ev, fc.even_segments[wrong[own_label[fc.even_faces[:, 0]]]], pts,
            cells.keys, cells.vals, cells.org0, cells.h, cells.dims,
        )  # fmt: skip
        xs.append(far[:, :3])
        ds.append(far[:, 3])
    # a handle or tunnel inside one Voronoi cell, or through one Voronoi facet: the
    # restricted Voronoi cell of a sample, traced on the fine marching-cubes mesh (each
    # vertex in the cell of its nearest sample), is not a disk (Euler characteristic <= 0)
    if probes._fine is not None:
        fv, ff, fe, flab = probes.fine()
        x, d = _non_disk_cells(pts, fv, ff, fe, wrong[flab])
        xs.append(x)
        ds.append(d)
    return wrong, np.concatenate(xs), np.concatenate(ds)


def _non_disk_cells(pts, fv, ff, fe, sel):
    """Per sample whose restricted Voronoi cell is not a disk, its farthest surface point.

    ``fv``, ``ff``, ``fe``: a fine mesh of exact surface points, its faces and edges;
    ``sel``: its vertices to look at.
    The cell of sample ``p`` is the sub-complex of vertices nearest ``p`` (edges and
    triangles with all their vertices there); Euler characteristic <= 0 means a hole.
    Returns ``(points, distances)``.
    """
    n = pts.shape[0]
    keep = np.flatnonzero(sel)
    if keep.size == 0:
        return np.zeros((0, 3)), np.zeros(0)
    dist, lab = cKDTree(pts).query(fv[keep])
    owner = np.full(fv.shape[0], -1, np.int64)
    owner[keep] = lab
    f = ff[np.all(owner[ff] >= 0, axis=1)]
    e = fe[np.all(owner[fe] >= 0, axis=1)]
    same_e = owner[e[:, 0]] == owner[e[:, 1]]
    same_f = (owner[f[:, 0]] == owner[f[:, 1]]) & (owner[f[:, 1]] == owner[f[:, 2]])
    chi = (
        np.bincount(lab, minlength=n)
        - np.bincount(owner[e[same_e, 0]], minlength=n)
        + np.bincount(owner[f[same_f, 0]], minlength=n)
    )
    bad = (chi <= 0)[lab]
    if not bad.any():
        return np.zeros((0, 3)), np.zeros(0)
    idx, who = np.flatnonzero(bad), lab[bad]
    order = np.lexsort((-dist[idx], who))
    first = np.r_[True, who[order][1:] != who[order][:-1]]
    best = idx[order][first]
    return fv[keep[best]], dist[best]


def reach(pts: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Search reach following the local spacing: ``min(rho, 3 d_2)`` (see the module notes)."""
    if pts.shape[0] < 3:
        return rho.copy()
    d, _ = cKDTree(pts).query(pts, k=3)
    return np.minimum(rho, _REACH_FACTOR * d[:, 2])


def _edges(faces: np.ndarray, n: int):
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    und = np.sort(directed, axis=1)
    code, inv, mult = np.unique(und[:, 0] * n + und[:, 1], return_inverse=True, return_counts=True)
    dcode, dmult = np.unique(directed[:, 0] * n + directed[:, 1], return_counts=True)
    return code, inv.reshape(-1), mult, dcode[dmult > 1]


def _link_components(faces: np.ndarray, n: int) -> np.ndarray:
    """Number of fans (connected pieces of the link) around each vertex (0 if unused)."""
    if faces.shape[0] == 0:
        return np.zeros(n, np.int64)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    # link nodes are (vertex, neighbour) pairs; each face joins two of them per vertex
    p = np.concatenate([a, b, c])
    u = np.concatenate([b, c, a])
    w = np.concatenate([c, a, b])
    code, inv = np.unique(np.concatenate([p * n + u, p * n + w]), return_inverse=True)
    k = p.size
    g = coo_matrix((np.ones(k), (inv[:k], inv[k:])), shape=(code.size, code.size))
    _, lab = connected_components(g, directed=False)
    owner = code // n
    pairs = np.unique(owner * code.size + lab)
    return np.bincount(pairs // code.size, minlength=n)


def _largest_ball(group: np.ndarray, facet: np.ndarray, dface: np.ndarray) -> np.ndarray:
    """Per distinct ``group`` value (an edge, a vertex), its facet with the largest
    surface Delaunay ball ``dface``."""
    order = np.lexsort((-dface[facet], group))
    first = np.r_[True, group[order][1:] != group[order][:-1]]
    return facet[order][first]


def analyse(pts, fc, cells, near_box, probes, ratio):
    """Violations per kind of one RDT (``fc``, :class:`isojax.delaunay.Facets`), and
    candidate points ``(x, d, kind)`` to insert.

    ``near_box(x)`` says which points lie where the surface is cut by the volume's box
    (edges there may bound the mesh, fans there may be open).
    """
    faces, xs = fc.faces, fc.crossings
    n = pts.shape[0]
    # a repaired face's "crossing" is its circumcentre, off the surface: never inserted
    on = np.ones(faces.shape[0], bool) if fc.repaired is None else ~fc.repaired
    cand_x, cand_d, cand_k = [], [], []
    counts = dict.fromkeys(KINDS, 0)
    nf = faces.shape[0]
    dface = np.linalg.norm(xs - pts[faces[:, 0]], axis=1) if nf else np.zeros(0)

    # Voronoi edges of the mesh's facets that cross the surface more than once
    if nf:
        cnt, far = voronoi_edge_crossings(
            faces, fc.segments, pts, cells.keys, cells.vals, cells.org0, cells.h, cells.dims
        )
        multi = cnt > 1
        counts["voronoi_edge"] = int(multi.sum())
        cand_x.append(far[multi, :3])
        cand_d.append(far[multi, 3])
        cand_k.append(np.full(int(multi.sum()), 0))
    # edges with other than two triangles, and inconsistent winding
    bad_vertex = np.zeros(n, bool)
    if nf:
        code, inv, mult, twice = _edges(faces, n)
        mid = 0.5 * (pts[code // n] + pts[code % n])
        bad = (mult != 2) & ~near_box(mid)
        counts["edge"] = int(bad.sum())
        counts["orientation"] = int(twice.size)
        if twice.size:
            tw = np.unique(np.sort(np.stack([twice // n, twice % n], 1), axis=1), axis=0)
            bad[np.searchsorted(code, tw[:, 0] * n + tw[:, 1])] = True
        face_of = np.repeat(np.arange(nf), 3)
        hit = bad[inv] & on[face_of]
        if hit.any():
            # per bad edge, its incident facet with the largest surface Delaunay ball
            best = _largest_ball(inv[hit], face_of[hit], dface)
            cand_x.append(xs[best])
            cand_d.append(dface[best])
            cand_k.append(np.full(best.size, 1))
            bad_vertex[code[bad] // n] = True
            bad_vertex[code[bad] % n] = True
    # umbrellas: one fan per sample (samples near the box may have an open fan)
    fans = _link_components(faces, n)
    inner = ~near_box(pts)
    bad_umb = inner & (fans != 1)
    counts["umbrella"] = int(bad_umb.sum())
    if nf and bad_umb.any():
        fv = faces.ravel()
        fi = np.repeat(np.arange(nf), 3)
        sel = bad_umb[fv] & ~bad_vertex[fv] & on[fi]  # bad edges' vertices have some
        if sel.any():
            best = _largest_ball(fv[sel], fi[sel], dface)
            cand_x.append(xs[best])
            cand_d.append(dface[best])
            cand_k.append(np.full(best.size, 3))
    # Voronoi cells that reach another component of the surface (and empty umbrellas)
    if probes is not None and probes.points.shape[0]:
        dist, owner = cKDTree(pts).query(probes.points)
        _, nearest_probe = probes.tree.query(pts)
        own_label = probes.label[nearest_probe]
        foreign = probes.label != own_label[owner]
        empty = fans == 0
        isolated = empty[owner] & inner[owner]
        counts["component"] = int(np.unique(owner[foreign]).size)
        for mask, kind in ((foreign, 4), (isolated & ~foreign, 3)):
            if not mask.any():
                continue
            # per (owner, component): the probe farthest from its owner
            key = owner[mask].astype(np.int64) * (probes.components + 1) + probes.label[mask]
            idx = np.flatnonzero(mask)
            order = np.lexsort((-dist[idx], key))
            first = np.r_[True, key[order][1:] != key[order][:-1]]
            best = idx[order][first]
            cand_x.append(probes.points[best])
            cand_d.append(dist[best])
            cand_k.append(np.full(best.size, kind))
        # a component with no triangle of its own (a blob smaller than r, with fewer
        # than the four samples a closed mesh needs): its extremes along the axes at once
        bare = np.ones(probes.components, bool)
        if nf:
            fl = own_label[faces]
            bare[fl[(fl[:, 0] == fl[:, 1]) & (fl[:, 1] == fl[:, 2]), 0]] = False
        if bare.any():
            bx, bd = _spread_probes(probes, bare, cells)
            cand_x.append(bx)
            cand_d.append(bd)
            cand_k.append(np.full(bd.size, BLOB))
    # components meshed with the wrong topology although every local check passes
    if probes is not None and probes.points.shape[0] and nf:
        wrong, tx, td = _topology_check(
            pts, fc, cells, own_label, probes, dist, near_box,
            local_ok=not (counts["voronoi_edge"] or counts["edge"] or counts["orientation"]),
        )  # fmt: skip
        counts["topology"] = int(wrong.sum())
        cand_x.append(tx)
        cand_d.append(td)
        cand_k.append(np.full(td.size, 5))
    # shape: surface Delaunay ball against the shortest edge
    if nf and ratio is not None:
        e = np.stack(
            [
                np.linalg.norm(pts[faces[:, i]] - pts[faces[:, (i + 1) % 3]], axis=1)
                for i in (0, 1, 2)
            ]
        ).min(axis=0)
        poor = dface > ratio * e
        counts["quality"] = int(poor.sum())
        cand_x.append(xs[poor & on])
        cand_d.append(dface[poor & on])
        # a poor repaired face: its circumcentre moved onto the surface
        px, pd_ = _onto_surface(pts, faces[poor & ~on], xs[poor & ~on], cells)
        cand_x.append(px)
        cand_d.append(pd_)
        cand_k.append(np.full(int((poor & on).sum()) + pd_.size, 6))
    if cand_x:
        cx, cd, ck = np.concatenate(cand_x), np.concatenate(cand_d), np.concatenate(cand_k)
    else:
        cx, cd, ck = np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64)
    return counts, cx, cd, ck


def _onto_surface(pts, faces, centres, cells):
    """The surface point nearest each centre along its face's normal or the field's
    gradient at the face's centroid or at the centre (exact crossings, within two
    circumradii either way), and the circumradius; faces with none are left out."""
    xs, ds = [], []
    hit = np.empty(6)
    step = 0.05 * cells.h
    for f, c in zip(faces, centres, strict=True):
        q = pts[f]
        nrm = np.cross(q[1] - q[0], q[2] - q[0])
        # and the field's gradient at the centroid and at the centre (the face may stand
        # across the surface)
        grads = [
            np.array([np.diff(cells.value(np.stack([m - e, m + e]))[0])[0] for e in np.diag(step)])
            for m in (q.mean(axis=0), c)
        ]
        rad = float(np.linalg.norm(c - q[0]))
        best, bd = None, np.inf
        for u in (nrm, *map(np.nan_to_num, grads)):
            u = u / max(float(np.linalg.norm(u)), 1e-300)
            for sgn in (1.0, -1.0):
                if _crossing(c, c + sgn * 2.0 * rad * u, cells.keys, cells.vals, cells.org0,
                             cells.h, cells.dims, hit):  # fmt: skip
                    d = float(np.linalg.norm(hit[:3] - c))
                    if d < bd:
                        best, bd = hit[:3].copy(), d
        if best is not None:
            xs.append(best)
            ds.append(rad)
    return np.array(xs).reshape(-1, 3), np.array(ds)


def select(pts, cx, cd, tol: float, banned=None, smallest=0.0) -> np.ndarray:
    """Indices of an independent set of candidates (decreasing ball radius ``d``).

    A candidate is dropped when it lies within ``tol`` of a sample (it would duplicate
    one) or of a ``banned`` point, when its ball is smaller than ``smallest`` (near a
    singular point of the surface Chew's rule would insert without end; a scalar or one
    per candidate), or within ``d`` of a candidate taken before it.
    """
    if cx.shape[0] == 0:
        return np.zeros(0, np.int64)
    dist, _ = cKDTree(pts).query(cx)
    ok = (dist > tol) & (cd >= smallest)
    if banned is not None and banned.shape[0]:
        ok &= cKDTree(banned).query(cx)[0] > tol
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(-cd[idx], kind="stable")]
    cx, cd = cx[idx], cd[idx]
    pairs = cKDTree(cx).query_pairs(float(cd.max()) if cd.size else 0.0, output_type="ndarray")
    if pairs.size:
        dd = np.linalg.norm(cx[pairs[:, 0]] - cx[pairs[:, 1]], axis=1)
        i, j = pairs.min(axis=1), pairs.max(axis=1)  # i is taken first (larger ball)
        close = dd < cd[j]
        return idx[_greedy(cx.shape[0], i[close], j[close])]
    return idx


@numba.njit(cache=True)
def _greedy_kernel(n, ptr, later):
    take = np.ones(n, np.bool_)
    for i in range(n):
        if take[i]:
            for k in range(ptr[i], ptr[i + 1]):
                take[later[k]] = False
    return take


def _greedy(n: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sequential acceptance in index order: ``hi`` is dropped if ``lo`` was taken."""
    order = np.argsort(lo, kind="stable")
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(lo, minlength=n), out=ptr[1:])
    return np.flatnonzero(_greedy_kernel(n, ptr, hi[order].astype(np.int64)))


_SIDES = (
    (0, 0, (0, 2, 4, 6)),
    (0, 1, (1, 3, 5, 7)),
    (1, 0, (0, 1, 4, 5)),
    (1, 1, (2, 3, 6, 7)),
    (2, 0, (0, 1, 2, 3)),
    (2, 1, (4, 5, 6, 7)),
)


def open_sides(keys: np.ndarray, vals: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """(3, 2) bool: where the surface is cut by the box of its cells (low, high per axis).

    The outermost boundary cells hold the surface's extreme points; the surface goes on
    beyond a side of their box iff some outer face there has a sign change (its cell
    beyond would be a boundary cell too, so it is outside the volume).
    """
    ijk = np.stack(
        [keys % dims[0], (keys // dims[0]) % dims[1], keys // (dims[0] * dims[1])], axis=1
    )
    out = np.zeros((3, 2), bool)
    for axis, hi, corners in _SIDES:
        layer = ijk[:, axis] == (dims[axis] - 1 if hi else 0)
        f = vals[layer][:, list(corners)]
        out[axis, hi] = bool(np.any((f.min(axis=1) <= 0.0) & (f.max(axis=1) >= 0.0)))
    return out


def near_open_side(x: np.ndarray, lo, hi, sides: np.ndarray, margin: float) -> np.ndarray:
    """Points within ``margin`` of a side of the box where the surface is cut."""
    near = np.zeros(x.shape[0], bool)
    for axis in range(3):
        if sides[axis, 0]:
            near |= x[:, axis] - lo[axis] <= margin
        if sides[axis, 1]:
            near |= hi[axis] - x[:, axis] <= margin
    return near
