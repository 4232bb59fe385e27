"""A closed 2-manifold from the mesh's union of Delaunay tetrahedra (docs/design.md §7).

The restricted Delaunay mesh of a closed surface is the boundary of a union ``U`` of
Delaunay tetrahedra (those with inside circumcentres, :mod:`isojax.delaunay`). That
boundary is closed and oriented, but where the sample is too coarse for the surface,
tetrahedra of ``U`` touch along an edge or at a vertex only, and the boundary is not a
manifold there. This module changes ``U`` until its boundary is a 2-manifold:

1. ``U`` is recovered from the mesh: the tetrahedra of the full Delaunay triangulation
   (qhull) labelled by a flood fill from its hull (outside), crossing a mesh face
   switches the side. A mesh face that is not a Delaunay face, or a side that the fill
   reaches both ways, means the mesh is not such a boundary: nothing is changed.
2. **The manifold test at a vertex** ``v``: the tetrahedra around ``v`` are the triangles
   of its link (a sphere; a disk plus the hull's exterior for a hull vertex). The
   boundary of ``U`` is a manifold at ``v`` iff the link triangles of ``U`` form an
   empty set, the whole sphere, or a closed disk: connected, with a connected
   complement, and one contiguous run around every edge at ``v`` (a region of a sphere
   with both sides connected and no pinch is a disk, by the Jordan curve theorem).
3. **Repair, then grow back**: at each vertex that fails the test, the tetrahedra of all
   but the largest inside piece around it leave ``U``; where the inside is one piece but
   the outside is several, the outside ones of all but the largest (and the hull's)
   join it; where both are one piece, all but the largest inside run around each
   failing edge leave. The vertices of the tetrahedra moved are tested again, for 8
   rounds; then, for 8 more, all the tetrahedra of the smaller side at a failing
   vertex move, and after that all of its inside ones (``U`` then only shrinks, so
   this ends). The tetrahedra taken out of ``U`` are then put back one at a time, in
   passes until none can be, whenever the test passes at their four vertices
   afterwards. Every vertex passes in the end, so the boundary is a closed, oriented
   2-manifold: every edge has two triangles, every vertex one fan.
4. **No sample left out**: a sample whose tetrahedra all lie on one side (in no
   triangle) gets one of them, with a face on the boundary, moved to the other side,
   where the test passes at its four vertices and the tetrahedron is not flat (its
   apex at least ``0.2`` times the face's longest edge above it: a flat one folds its
   new faces over the old face's neighbours, which TetGen refuses); of those, the one
   whose three new triangles have the largest smallest angle. Moving it glues a ball
   along one disk, so the topology is unchanged. A sample with none (on a blob with
   fewer than four samples, say) stays out.

The topology where ``U`` was not a manifold is that of the carved-and-regrown union, not
necessarily the surface's: refinement (:mod:`isojax._refine`) checks it like any other.
"""

from __future__ import annotations

import numpy as np

from ._embed import _min_angle
from ._jit import numba

__all__ = ["manifold_faces"]

_GENTLE = 8  # rounds of gentle repairs at failing vertices (smaller pieces move)
_EITHER = 8  # then rounds moving the smaller side at each, then the inside only
_FLAT = 0.2  # an attaching tetrahedron's height over its face, at least this times its longest edge


@numba.njit(cache=True, nogil=True)
def _label(nbr, wall):
    """Inside (1) / outside (0) per tetrahedron by a flood fill from the hull; conflicts."""
    m = nbr.shape[0]
    lab = np.full(m, -1, np.int8)
    queue = np.empty(m, np.int64)
    head, tail = 0, 0
    for t in range(m):
        for i in range(4):
            if nbr[t, i] < 0:
                s = np.int8(1 if wall[t, i] else 0)
                if lab[t] < 0:
                    lab[t] = s
                    queue[tail] = t
                    tail += 1
    conflicts = 0
    for t in range(m):
        for i in range(4):
            if nbr[t, i] < 0 and lab[t] != (1 if wall[t, i] else 0):
                conflicts += 1
    while head < tail:
        t = queue[head]
        head += 1
        for i in range(4):
            u = nbr[t, i]
            if u < 0:
                continue
            s = lab[t] ^ (1 if wall[t, i] else 0)
            if lab[u] < 0:
                lab[u] = s
                queue[tail] = u
                tail += 1
            elif lab[u] != s:
                conflicts += 1
    for t in range(m):
        if lab[t] < 0:
            conflicts += 1
    return lab, conflicts


@numba.njit(cache=True, nogil=True)
def _find(comp, x):
    while comp[x] != x:
        comp[x] = comp[comp[x]]
        x = comp[x]
    return x


@numba.njit(cache=True, nogil=True)
def _local(v, tets, nbr, vptr, vtet):
    """Adjacency of the tetrahedra around ``v`` across faces holding ``v`` (index ``d``
    is the hull's exterior)."""
    lo, hi = vptr[v], vptr[v + 1]
    d = hi - lo
    adj = np.full((d, 3), -1, np.int64)
    for a in range(d):
        t = vtet[lo + a]
        j = 0
        for i in range(4):
            if tets[t, i] == v:
                continue
            u = nbr[t, i]
            if u < 0:
                adj[a, j] = d
            else:  # the tetrahedra at v are sorted (vtet is grouped by vertex, stably)
                adj[a, j] = np.searchsorted(vtet[lo:hi], u)
            j += 1
    return adj


@numba.njit(cache=True, nogil=True)
def _at_hull(d, adj):
    """Which local tetrahedra have a face (holding the vertex) on the hull."""
    out = np.zeros(d, np.bool_)
    for a in range(d):
        for j in range(3):
            if adj[a, j] == d:
                out[a] = True
    return out


@numba.njit(cache=True, nogil=True)
def _rings(v, tets, vptr, vtet):
    """The tetrahedra around each edge ``(v, w)``: local indices grouped by ``w``
    (``members[bounds[g]:bounds[g + 1]]``)."""
    lo, hi = vptr[v], vptr[v + 1]
    d = hi - lo
    ws = np.empty(3 * d, np.int64)
    at = np.empty(3 * d, np.int64)
    q = 0
    for a in range(d):
        t = vtet[lo + a]
        for i in range(4):
            if tets[t, i] != v:
                ws[q] = tets[t, i]
                at[q] = a
                q += 1
    order = np.argsort(ws, kind="mergesort")
    ws, members = ws[order], at[order]
    bounds = [0]
    for x in range(1, 3 * d):
        if ws[x] != ws[x - 1]:
            bounds.append(x)
    bounds.append(3 * d)
    return members, np.array(bounds)


@numba.njit(cache=True, nogil=True)
def _pieces(d, adj, mask):
    """Connected pieces of the masked local tetrahedra: root per tetrahedron (-1 if not
    masked) and each root's size."""
    comp = np.arange(d)
    for a in range(d):
        if not mask[a]:
            continue
        for j in range(3):
            b = adj[a, j]
            if 0 <= b < d and mask[b]:
                ra, rb = _find(comp, a), _find(comp, b)
                if ra != rb:
                    comp[ra] = rb
    root = np.full(d, -1, np.int64)
    size = np.zeros(d, np.int64)
    for a in range(d):
        if mask[a]:
            root[a] = _find(comp, a)
            size[root[a]] += 1
    return root, size


@numba.njit(cache=True, nogil=True)
def _runs_ok(d, adj, inside_local, members, bounds):
    """Every edge at the vertex has one run of inside tetrahedra around it."""
    ring = np.zeros(d, np.bool_)
    for g in range(bounds.size - 1):
        for x in range(bounds[g], bounds[g + 1]):
            ring[members[x]] = inside_local[members[x]]
        _, size = _pieces(d, adj, ring)
        for x in range(bounds[g], bounds[g + 1]):
            ring[members[x]] = False
        if (size > 0).sum() > 1:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _vertex_ok(v, tets, nbr, vptr, vtet, inside):
    """The manifold test at vertex ``v`` (module notes, step 2)."""
    lo, hi = vptr[v], vptr[v + 1]
    d = hi - lo
    nin = 0
    for k in range(lo, hi):
        nin += inside[vtet[k]]
    if nin == 0 or nin == d:
        return True  # no boundary at v, or (a hull vertex) the boundary meets the hull
    adj = _local(v, tets, nbr, vptr, vtet)
    mask = np.zeros(d, np.bool_)
    for a in range(d):
        mask[a] = inside[vtet[lo + a]] == 1
    # (i) inside connected
    _, size = _pieces(d, adj, mask)
    if (size > 0).sum() > 1:
        return False
    # (ii) outside connected, with the hull's exterior joining the hull tetrahedra
    root_o, size_o = _pieces(d, adj, ~mask)
    hull = _at_hull(d, adj)  # at a hull vertex the exterior is an outside piece of its own
    joined = np.zeros(d, np.bool_)  # outside pieces that reach the exterior
    for a in range(d):
        if hull[a] and not mask[a]:
            joined[root_o[a]] = True
    inner_pieces = ((size_o > 0) & ~joined).sum()
    if inner_pieces + (1 if hull.any() else 0) > 1:
        return False
    # (iii) one inside run around every edge at v
    members, bounds = _rings(v, tets, vptr, vtet)
    return _runs_ok(d, adj, mask, members, bounds)


@numba.njit(cache=True, nogil=True)
def _all_ok(t, tets, nbr, vptr, vtet, inside):
    for i in range(4):
        if not _vertex_ok(tets[t, i], tets, nbr, vptr, vtet, inside):
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _fix(v, tets, nbr, vptr, vtet, inside, removed, added):
    """A gentle repair at a failing vertex, in place: the inside tetrahedra around ``v``
    in all but its largest inside piece go out; else (one inside piece) the outside ones
    in all but the largest outside piece (and the hull's) come in; else those of all but
    the largest inside run around each failing edge at ``v`` go out."""
    lo, hi = vptr[v], vptr[v + 1]
    d = hi - lo
    adj = _local(v, tets, nbr, vptr, vtet)
    mask = np.zeros(d, np.bool_)
    for a in range(d):
        mask[a] = inside[vtet[lo + a]] == 1
    root, size = _pieces(d, adj, mask)
    big = np.argmax(size)
    if (size > 0).sum() > 1:
        for a in range(d):
            if mask[a] and root[a] != big:
                inside[vtet[lo + a]] = 0
                removed[vtet[lo + a]] = True
        return
    # one inside piece but several outside ones (inside wraps around v): the outside
    # pieces not reaching the hull, all but the largest, come in
    out_mask = ~mask
    hull = _at_hull(d, adj)
    root_o, size_o = _pieces(d, adj, out_mask)
    if (size_o > 0).sum() > 1:
        keep = np.zeros(d, np.bool_)  # roots kept outside: the largest and the hull's
        keep[np.argmax(size_o)] = True
        for a in range(d):
            if hull[a] and out_mask[a]:
                keep[root_o[a]] = True
        for a in range(d):
            if out_mask[a] and not keep[root_o[a]]:
                inside[vtet[lo + a]] = 1
                added[vtet[lo + a]] = True
        return
    members, bounds = _rings(v, tets, vptr, vtet)
    ring = np.zeros(d, np.bool_)
    for g in range(bounds.size - 1):
        for x in range(bounds[g], bounds[g + 1]):
            ring[members[x]] = mask[members[x]]
        r2, s2 = _pieces(d, adj, ring)
        if (s2 > 0).sum() > 1:
            keep = np.argmax(s2)
            for x in range(bounds[g], bounds[g + 1]):
                b = members[x]
                if ring[b] and r2[b] != keep:
                    inside[vtet[lo + b]] = 0
                    removed[vtet[lo + b]] = True
                    mask[b] = False
        for x in range(bounds[g], bounds[g + 1]):
            ring[members[x]] = False


@numba.njit(cache=True, nogil=True)
def _carve_and_grow(tets, nbr, vptr, vtet, inside, bad):
    """Step 3 of the module notes, in place on ``inside``, from the failing vertices
    ``bad`` (also changed); returns tetrahedra moved."""
    m = tets.shape[0]
    start = inside.copy()
    removed = np.zeros(m, np.bool_)
    added = np.zeros(m, np.bool_)
    it = 0
    while bad.any():
        snap = inside.copy()
        for v in np.flatnonzero(bad):
            lo, hi = vptr[v], vptr[v + 1]
            if it < _GENTLE:
                _fix(v, tets, nbr, vptr, vtet, inside, removed, added)
                continue
            nin = 0
            for k in range(lo, hi):
                nin += inside[vtet[k]]
            # after the gentle rounds: all of one side at v moves, the smaller side for a
            # while, then always the inside (which only shrinks the union, so this ends)
            fill = it < _GENTLE + _EITHER and 2 * nin > hi - lo
            for k in range(lo, hi):
                t = vtet[k]
                if fill and not inside[t]:
                    inside[t] = 1
                    added[t] = True
                elif not fill and inside[t]:
                    inside[t] = 0
                    removed[t] = True
        it += 1
        check = bad.copy()
        for t in np.flatnonzero(inside != snap):
            for i in range(4):
                check[tets[t, i]] = True
        bad[:] = False
        for v in np.flatnonzero(check):
            if not _vertex_ok(v, tets, nbr, vptr, vtet, inside):
                bad[v] = True
    # grow back what was taken out of the union and is still out
    cand = np.flatnonzero(removed & (start == 1) & (inside == 0))
    changed = True
    while changed:
        changed = False
        for t in cand:
            if inside[t]:
                continue
            inside[t] = 1
            if _all_ok(t, tets, nbr, vptr, vtet, inside):
                changed = True
            else:
                inside[t] = 0
    return int((inside != start).sum())


@numba.njit(cache=True, nogil=True)
def _mesh_bad(faces, n):
    """Per vertex, whether the faces at it fail to be one disk (an edge at it in other than
    two faces, or their opposite edges not one cycle): the test of step 2 read off the
    boundary faces, without the tetrahedra."""
    cnt = np.zeros(n + 1, np.int64)
    for f in range(faces.shape[0]):
        for k in range(3):
            cnt[faces[f, k] + 1] += 1
    ptr = np.cumsum(cnt)
    fill = ptr[:-1].copy()
    opp = np.empty((ptr[-1], 2), np.int64)
    for f in range(faces.shape[0]):
        for k in range(3):
            v = faces[f, k]
            opp[fill[v], 0] = faces[f, (k + 1) % 3]
            opp[fill[v], 1] = faces[f, (k + 2) % 3]
            fill[v] += 1
    bad = np.zeros(n, np.bool_)
    for v in range(n):
        lo, hi = ptr[v], ptr[v + 1]
        k = hi - lo
        if k == 0:
            continue
        ends = opp[lo:hi].ravel()
        order = np.argsort(ends)
        se = ends[order]
        # every link vertex exactly twice
        ok = True
        for x in range(0, 2 * k, 2):
            if se[x] != se[x + 1] or (x + 2 < 2 * k and se[x + 2] == se[x]):
                ok = False
                break
        if not ok:
            bad[v] = True
            continue
        # one cycle: walk from the first edge
        seen = 1
        cur_e, cur_w = 0, opp[lo, 1]
        while True:
            nxt = -1
            for e in range(k):
                if e != cur_e and (opp[lo + e, 0] == cur_w or opp[lo + e, 1] == cur_w):
                    nxt = e
                    break
            if nxt == 0 or nxt < 0:
                break
            seen += 1
            cur_w = opp[lo + nxt, 1] if opp[lo + nxt, 0] == cur_w else opp[lo + nxt, 0]
            cur_e = nxt
        if seen != k:
            bad[v] = True
    return bad


@numba.njit(cache=True, nogil=True)
def _attach(pts, tets, nbr, vptr, vtet, inside, used):
    """Step 4 of the module notes, in place; returns the number of samples attached.

    The candidates of a sample are tried in decreasing smallest new angle (ties in
    ``vtet`` order), and the first that passes the test at its four vertices is taken:
    the best one, with no test of the others.
    """
    n = vptr.size - 1
    done = 0
    for v in range(n):
        if used[v] or vptr[v + 1] == vptr[v]:
            continue
        lo, hi = vptr[v], vptr[v + 1]
        angle = np.full(hi - lo, -1.0)
        for k in range(lo, hi):
            t = vtet[k]
            j = 0
            for i in range(4):
                if tets[t, i] == v:
                    j = i
            u = nbr[t, j]  # across the face opposite v
            other = 0 if u < 0 else inside[u]
            if other == inside[t]:
                continue  # that face is not on the boundary
            f = np.empty(3, np.int64)
            q = 0
            for i in range(4):
                if i != j:
                    f[q] = tets[t, i]
                    q += 1
            # a flat tetrahedron would fold its three new faces over the old one's
            # neighbours: its apex must stand clear of the face
            e1, e2 = pts[f[1]] - pts[f[0]], pts[f[2]] - pts[f[0]]
            nrm = np.cross(e1, e2)
            height = abs(np.dot(nrm, pts[v] - pts[f[0]])) / max(np.sqrt(np.dot(nrm, nrm)), 1e-300)
            longest = np.sqrt(max(np.dot(e1, e1), np.dot(e2, e2), np.dot(e2 - e1, e2 - e1)))
            if height < _FLAT * longest:
                continue
            angle[k - lo] = min(
                _min_angle(pts, v, f[0], f[1]),
                min(_min_angle(pts, v, f[1], f[2]), _min_angle(pts, v, f[2], f[0])),
            )
        for a in np.argsort(-angle, kind="mergesort"):
            if angle[a] < 0.0:
                break
            t = vtet[lo + a]
            inside[t] ^= 1
            if _all_ok(t, tets, nbr, vptr, vtet, inside):
                for i in range(4):
                    used[tets[t, i]] = True
                done += 1
                break
            inside[t] ^= 1
    return done


@numba.njit(cache=True, nogil=True)
def _boundary(pts, tets, nbr, inside):
    """Faces between inside and outside tetrahedra, wound outward (away from inside)."""
    m = tets.shape[0]
    out = np.empty((4 * m, 3), np.int64)
    k = 0
    for t in range(m):
        if not inside[t]:
            continue
        for i in range(4):
            u = nbr[t, i]
            if u >= 0 and inside[u]:
                continue
            a, b, c = tets[t, (i + 1) % 4], tets[t, (i + 2) % 4], tets[t, (i + 3) % 4]
            nrm = np.cross(pts[b] - pts[a], pts[c] - pts[a])
            if np.dot(nrm, pts[tets[t, i]] - pts[a]) > 0.0:
                b, c = c, b
            out[k, 0], out[k, 1], out[k, 2] = a, b, c
            k += 1
    return out[:k]


def find_rows(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index in ``table`` of each of ``rows`` (rows of 3 vertex indices, compared in
    order; the first of equal rows), or -1."""
    if table.shape[0] == 0:
        return np.full(rows.shape[0], -1, np.int64)
    table = np.ascontiguousarray(table, np.int64)
    rows = np.ascontiguousarray(rows, np.int64)
    n = int(max(table.max(), rows.max(initial=0))) + 1
    if n < 1 << 21:  # three indices fit in 63 bits: sort integers
        t = (table[:, 0] * n + table[:, 1]) * n + table[:, 2]
        r = (rows[:, 0] * n + rows[:, 1]) * n + rows[:, 2]
    else:
        key = np.dtype((np.void, 8 * 3))
        t, r = table.view(key).ravel(), rows.view(key).ravel()
    order = np.argsort(t, kind="stable")
    at = np.minimum(np.searchsorted(t[order], r), t.size - 1)
    return np.where(t[order][at] == r, order[at], -1)


def manifold_faces(pts: np.ndarray, faces: np.ndarray):
    """Faces of a closed 2-manifold close to the mesh ``faces`` (the module notes).

    Returns ``(faces, moved, attached)``, or ``None`` when ``faces`` is not the boundary
    of a union of the Delaunay tetrahedra of ``pts`` (then nothing can be said).
    """
    from scipy.spatial import Delaunay

    n = pts.shape[0]
    faces = np.ascontiguousarray(faces, np.int64)
    bad = _mesh_bad(faces, n)
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    if not bad.any() and used.all():
        return faces, 0, 0  # a closed 2-manifold through every sample already
    try:
        tri = Delaunay(pts)
    except Exception:  # noqa: BLE001 - qhull refuses flat or tiny sets
        return None
    tets = np.ascontiguousarray(tri.simplices, np.int64)
    nbr = np.ascontiguousarray(tri.neighbors, np.int64)
    m = tets.shape[0]
    opp = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    at = find_rows(np.sort(tets[:, opp].reshape(-1, 3), axis=1), np.sort(faces, axis=1))
    if np.any(at < 0):
        return None  # a mesh face that is not a Delaunay face
    wall = np.zeros((m, 4), bool)
    t, i = np.divmod(at, 4)
    wall[t, i] = True
    # the same face seen from the tetrahedron on its other side
    u = nbr[t, i]
    ok = u >= 0
    wall[u[ok], np.argmax(nbr[u[ok]] == t[ok, None], axis=1)] = True
    lab, conflicts = _label(nbr, wall)
    if conflicts:
        return None
    vtet = np.argsort(tets.ravel(), kind="stable") // 4
    vptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(tets.ravel(), minlength=n), out=vptr[1:])
    inside = lab.astype(np.int8)
    moved = _carve_and_grow(tets, nbr, vptr, vtet, inside, bad)
    used = np.zeros(n, bool)
    out = _boundary(pts, tets, nbr, inside)
    used[out.ravel()] = True
    attached = 0
    for _ in range(4):  # an attachment makes new boundary faces for the next sample
        k = _attach(pts, tets, nbr, vptr, vtet, inside, used)
        attached += k
        if k == 0:
            break
    if attached:
        out = _boundary(pts, tets, nbr, inside)
    return out, int(moved), int(attached)
