"""Marching cubes' interiors made those of the trilinear interpolant (docs/design.md §7).

scikit-image's Lewiner marching cubes decides some cube interiors wrongly. :func:`fix`
corrects, per brick of :func:`isojax.marching_cubes`, the two kinds found on the CT scans:

- **Case 4** (two opposite corners of one sign, the other six of the other): the surface is
  two caps or one tunnel (Chernyaev's MC33 cases 4.1.1 and 4.1.2). skimage makes a tunnel
  in about one random such cube in five where the interpolant has two caps (it never misses
  a true one): 13 cubes of headsq, 78 of the CT bunny and 664 of the pelvis at x.5 levels.
  :func:`tunnel` decides it exactly (below), and a false tunnel's six triangles become the
  two caps.
- **A missed tunnel at an ambiguous face**: the cube holds one piece of Euler
  characteristic 0 (an annulus, by :func:`isojax.topology.surface_topology`'s slice sweep)
  where skimage made two disks (the bunny: 9 cubes, the pelvis: 116). Their boundary
  cycles are joined by a band (:func:`_band`) that uses each boundary edge in its
  direction, so the winding and the neighbouring cubes are unchanged.

A change that would give an edge more than two triangles is not made, nor a band that
crosses itself (:func:`_embedded_band` tries every start; the bunny has 8 such cubes at
``refine=1``). :func:`fix` returns those cubes, and any other cube with an ambiguous face
or of case 4 whose triangles are not the interpolant's pieces, as many and of the same
Euler characteristic as the slice sweep finds (:func:`_mismatched`: cubes where skimage
merges or splits pieces, or decides a face otherwise than the neighbour's mesh needs).
:func:`refine_cubes` meshes them again 4, 8 or 16 times finer and stitches them in (at
``refine=1``: the bunny's 8, the pelvis's 124 at 200.3, all of its 119 at 200.5);
a cube left, counted in ``marching_cubes(...).metadata["unembedded_tunnels"]``, keeps
skimage's mesh.

The test (:func:`tunnel`). Flip the axes so that the minority corners are ``000`` and
``111``. In the slice ``z = t`` the interpolant is bilinear with corner values ``A(t)``,
``B(t)``, ``C(t)``, ``D(t)`` at ``(0, 0)``, ``(1, 0)``, ``(0, 1)``, ``(1, 1)``, each linear in
``t``. Every component of a bilinear function's minority set in a square holds a corner,
and only ``A`` (for ``t < t_A``) and ``D`` (for ``t > t_D``) have the minority sign. So the
two corners are joined in the cube iff some slice ``t`` in ``(t_D, t_A)`` joins them, i.e.
iff its saddle has the minority sign: ``A D - B C > 0`` (minority negative). ``A D - B C``
is a quadratic in ``t``, negative at both ends of the interval, so its largest value is at
its vertex.
"""

from __future__ import annotations

import numpy as np

from .topology import EDGES, FACES, OFFSETS, TIE, _cubes, ambiguous_faces, tie_faces


def opposite_pair(corners: np.ndarray) -> np.ndarray:
    """(m,) bool: exactly two opposite corners have one sign (``corners``: (m, 8), level 0)."""
    neg = corners < 0
    ns = neg.sum(axis=1)
    out = np.zeros(corners.shape[0], bool)
    for b in range(4):
        out |= (ns == 2) & neg[:, b] & neg[:, 7 - b]
        out |= (ns == 6) & ~neg[:, b] & ~neg[:, 7 - b]
    return out


def tunnel(corners: np.ndarray) -> np.ndarray:
    """(m,) bool: the two opposite minority corners are joined inside the cube.

    ``corners``: (m, 8) values relative to the level, each row of the case-4 pattern
    (:func:`opposite_pair`).
    """
    a = np.asarray(corners, np.float64).copy()
    flip = (a < 0).sum(axis=1) != 2
    a[flip] = -a[flip]  # the minority sign is now negative
    first = np.argmax(a < 0, axis=1)  # the minority corner with the smaller index
    # flip axis k where that corner has coordinate 1: corner n -> n ^ first
    idx = np.arange(8)[None, :] ^ first[:, None]
    a = np.take_along_axis(a, idx, axis=1)
    a0, a1, b0, b1 = a[:, 0], a[:, 1], a[:, 4], a[:, 5]  # A = (0,0), B = (1,0): x = bit 2
    c0, c1, d0, d1 = a[:, 2], a[:, 3], a[:, 6], a[:, 7]  # C = (0,1), D = (1,1); t = bit 0
    t_a = a0 / (a0 - a1)  # A < 0 for t < t_A
    t_d = d0 / (d0 - d1)  # D < 0 for t > t_D
    qa = (a1 - a0) * (d1 - d0) - (b1 - b0) * (c1 - c0)
    qb = a0 * (d1 - d0) + d0 * (a1 - a0) - b0 * (c1 - c0) - c0 * (b1 - b0)
    qc = a0 * d0 - b0 * c0
    with np.errstate(divide="ignore", invalid="ignore"):
        tv = np.clip(-qb / (2.0 * qa), t_d, t_a)
    tv = np.where(qa != 0, tv, t_d)
    # negative at both ends: if it is positive anywhere there, it is at the (clipped) vertex
    return (t_d < t_a) & (qa * tv * tv + qb * tv + qc > 0)


def _gradient(f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Gradient of the trilinear interpolant of one cube's (8,) corners at local point p."""
    w = np.where(OFFSETS, p, 1.0 - p)  # (8, 3): each corner's weight factors
    d = np.stack([w[:, 1] * w[:, 2], w[:, 0] * w[:, 2], w[:, 0] * w[:, 1]], axis=1)
    return f @ (d * np.where(OFFSETS, 1.0, -1.0))


def _face_keys(verts, faces, shape):
    """The cube of each face's centroid, as an index into the cubes of ``shape``."""
    cen = np.floor(verts[faces].mean(axis=1)).astype(np.int64)
    return np.ravel_multi_index(tuple(np.clip(cen, 0, shape - 1).T), tuple(shape))


def _by_cube(cubes, fkey, shape):
    """Per cube (rows of ``cubes``): the faces whose centroid lies in it (``fkey``:
    :func:`_face_keys`), as slices of an order of those faces."""
    key = np.ravel_multi_index(tuple(cubes.T), tuple(shape))
    mark = np.zeros(int(np.prod(shape)), bool)
    mark[key] = True
    sel = np.flatnonzero(mark[fkey])
    order = sel[np.argsort(fkey[sel], kind="stable")]
    lo = np.searchsorted(fkey[order], key)
    hi = np.searchsorted(fkey[order], key, side="right")
    return order, lo, hi


def _caps(corners, cubes, verts, faces, fkey, shape):
    """Per false case-4 tunnel: (the cube, its six faces' rows, the two caps that replace
    them)."""
    false = ~tunnel(corners)
    cubes, corners = cubes[false], corners[false]
    order, lo, hi = _by_cube(cubes, fkey, shape)
    out = []
    for q in np.flatnonzero(hi - lo == 6):  # a tunnel band (two caps are two faces: right)
        band = order[lo[q] : hi[q]]
        fv = faces[band]
        ids = np.unique(fv)
        local = verts[ids] - cubes[q]
        f = corners[q]
        minority = f < 0 if (f < 0).sum() == 2 else f > 0
        m0, m1 = OFFSETS[np.flatnonzero(minority)]
        near0 = np.linalg.norm(local - m0, axis=1) < np.linalg.norm(local - m1, axis=1)
        if ids.size != 6 or near0.sum() != 3:
            continue  # not the six-vertex band of case 4.1.2: leave it
        # skimage's orientation: the sign of normal . grad F on its own faces
        tri = verts[fv]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ref = np.sign(sum(nrm[i] @ _gradient(f, tri[i].mean(axis=0) - cubes[q]) for i in range(6)))
        caps = []
        for group in (ids[near0], ids[~near0]):
            p = verts[group]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            if np.sign(n @ _gradient(f, p.mean(axis=0) - cubes[q])) != ref:
                group = group[::-1]
            caps.append(tuple(group))
        out.append((cubes[q], band, caps))
    return out


def _cycle(tris):
    """The directed boundary cycle of a disk of triangles (as its faces traverse it), or None."""
    edges = {(int(a), int(b)) for t in tris for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    nxt = {a: b for a, b in edges if (b, a) not in edges}
    if not nxt:
        return None
    cyc = [next(iter(nxt))]
    while len(cyc) <= len(nxt):
        v = nxt.get(cyc[-1])
        if v is None:
            return None
        if v == cyc[0]:
            return cyc if len(cyc) == len(nxt) else None
        cyc.append(v)
    return None


def _band(a, b, pos, j0):
    """Triangles of the annulus between two directed cycles, each edge used in its direction.

    ``pos``: the vertices in the cube's frame. ``a`` is walked forward from ``a[0]`` and ``b``
    backward from ``b[j0]``; each step takes the shorter of the two new diagonals that
    repeat none before. A diagonal between two vertices on one face of the cube lies in that
    face, by the neighbouring cube's triangles: it is taken only where no other is (the
    caller checks that it makes no edge of more than two triangles). None if no step is left.
    """

    def length(u, v):
        p, q = pos[u], pos[v]
        in_face = (((p == 0) & (q == 0)) | ((p == 1) & (q == 1))).any()
        return float(np.linalg.norm(p - q)) + (10.0 if in_face else 0.0)

    n, m = len(a), len(b)
    # the diagonal is (a[i % n], b[(j0 - k) % m]); one that recurs would repeat an edge
    seen = {(0, 0)}
    i = k = 0
    tris = []
    while i < n or k < m:
        ai, ai1 = a[i % n], a[(i + 1) % n]
        bj, bj1 = b[(j0 - k) % m], b[(j0 - k - 1) % m]
        last = i + k + 1 == n + m
        ok_a = i < n and (last or ((i + 1) % n, k % m) not in seen)
        ok_b = k < m and (last or (i % n, (k + 1) % m) not in seen)
        la = length(ai1, bj) if ok_a else np.inf
        lb = length(ai, bj1) if ok_b else np.inf
        if not (ok_a or ok_b):
            return None
        if ok_a and (la <= lb or not ok_b):
            tris.append((ai, ai1, bj))
            i += 1
        else:
            tris.append((bj1, bj, ai))
            k += 1
        seen.add((i % n, k % m))
    return tris


def _sweep(corners):
    """Per cube (``corners`` (m, 8)), by the slice sweep (:func:`isojax.topology._cubes`):
    (the Euler characteristic of its surface, its number of pieces)."""
    disks, roots = _cubes(np.ascontiguousarray(corners), EDGES, FACES)
    return disks, np.array([len(set(r)) for r in roots.tolist()], np.int64) - 1


def _tubes(disks, pieces, cubes, verts, faces, fkey, shape):
    """Per cube with an ambiguous face that holds one tunnel (one piece, Euler characteristic
    0, by :func:`_sweep`) where skimage made two disks: (the cube, their faces' rows, the band
    that joins them); and the cubes where no band is embedded (left as two disks)."""
    one = (pieces == 1) & (disks == 0)
    cubes = cubes[one]
    order, lo, hi = _by_cube(cubes, fkey, shape)
    out = []
    unembedded = []
    for q in range(cubes.shape[0]):
        rows = order[lo[q] : hi[q]]
        tris = faces[rows]
        # skimage's pieces in the cube: faces joined by shared vertices
        label = np.arange(len(tris))
        for u in range(len(tris)):
            for v in range(u):
                if label[u] != label[v] and set(tris[u]) & set(tris[v]):
                    label[label == label[u]] = label[v]
        groups = [tris[label == g] for g in np.unique(label)]
        if len(groups) != 2:
            continue
        loops = [_cycle(g) for g in groups]
        if any(c is None for c in loops):
            continue
        band = _embedded_band(loops[0], loops[1], verts, cubes[q])
        if band is None:
            unembedded.append(cubes[q])
        else:
            out.append((cubes[q], rows, band))
    return out, unembedded


def _embedded_band(a, b, verts, cube):
    """The shortest band (:func:`_band`, from each start on ``b``) of which no two triangles
    cross or fold flat onto each other; None if every start gives a crossing."""
    from ._embed import band_crosses

    best, best_len = None, np.inf
    for j0 in range(len(b)):
        band = _band(a, b, verts - cube, j0)
        if band is None:
            continue
        tris = np.array(band, np.int64)
        if band_crosses(verts, tris):
            continue
        e = verts[tris] - verts[tris[:, [1, 2, 0]]]
        total = float(np.linalg.norm(e, axis=2).sum())
        if total < best_len:
            best, best_len = band, total
    return best


def _mismatched(disks, pieces, cubes, verts, faces, fkey, shape):
    """(k, 3): the cubes whose triangles are not the interpolant's pieces, as many and of the
    same Euler characteristic as :func:`_sweep` finds (``disks``, ``pieces``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = cubes.shape[0]
    if m == 0:
        return np.zeros((0, 3), np.int64)
    order, lo, hi = _by_cube(cubes, fkey, shape)
    cube = np.repeat(np.arange(m), hi - lo)  # per face of a checked cube: its row
    f = faces[np.concatenate([order[a:b] for a, b in zip(lo, hi, strict=True)])]
    nv = verts.shape[0]
    n_f = np.bincount(cube, minlength=m)
    nodes, inv = np.unique(cube[:, None] * nv + f, return_inverse=True)
    inv = inv.reshape(-1, 3)
    n_v = np.bincount(nodes // nv, minlength=m)
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)
    ekey = np.unique((np.repeat(cube, 3) * nv + e[..., 0].ravel()) * nv + e[..., 1].ravel())
    n_e = np.bincount(ekey // (nv * nv), minlength=m)
    k = len(nodes)
    g = coo_matrix((np.ones(2 * len(f)), (inv[:, [0, 1]].ravel(), inv[:, [1, 2]].ravel())), (k, k))
    _, label = connected_components(g, directed=False)
    n_p = np.bincount(np.unique(nodes // nv * k + label) // k, minlength=m)
    bad = (n_p != pieces) | (n_v - n_e + n_f != disks)
    return cubes[bad]


def fix(vals: np.ndarray, cubes: np.ndarray, verts: np.ndarray, faces: np.ndarray):
    """Faces of a skimage mesh with its interiors made those of the trilinear interpolant.

    Each false case-4 tunnel becomes two caps; where a cube with an ambiguous face holds one
    tunnel and skimage made two disks, they are joined by a band. ``vals``: node values
    relative to the level (the array skimage meshed); ``cubes``: (m, 3) the lower corners of
    the cubes it meshed; ``verts``, ``faces``: its output (array index units). Returns
    ``(faces, fixed, wrong)``: ``fixed`` the number of cubes changed, ``wrong`` (k, 3) the
    cubes left as skimage made them though it decided them wrongly (every band would cross
    itself, or a change would give an edge more than two triangles): for
    :func:`refine_cubes`.
    """
    corners = vals[tuple((cubes[:, None, :] + OFFSETS[None]).transpose(2, 0, 1))]
    shape = np.array(vals.shape, np.int64)
    four = opposite_pair(corners)
    ambiguous = ambiguous_faces(corners).any(axis=1)
    checked = four | ambiguous
    if not checked.any():  # no cube of case 4 or with an ambiguous face: nothing to judge
        return faces, 0, np.zeros((0, 3), np.int64)
    fkey = _face_keys(verts, faces, shape)
    # a face saddle exactly on the level (integer data) has no topology: judged as just below
    # the level, where the side above joins, as skimage joins it (its test_face at a tie) and
    # isojax.surface_topology counts it
    tie = tie_faces(corners).any(axis=1)
    swept = corners.copy()
    swept[tie] += TIE * np.abs(corners[tie]).min(axis=1, keepdims=True)
    disks, pieces = _sweep(swept[checked])
    cubes_fixed = []  # (cube, rows dropped, faces added)
    wrong = []
    if four.any():
        cubes_fixed += _caps(corners[four], cubes[four], verts, faces, fkey, shape)
    pick = (ambiguous & ~four)[checked]
    if pick.any():
        tubes, wrong = _tubes(
            disks[pick], pieces[pick], cubes[checked][pick], verts, faces, fkey, shape
        )
        cubes_fixed += tubes

    def result(out, fixed, okey):
        bad = _mismatched(disks, pieces, cubes[checked], verts, out, okey, shape)
        w = np.array(wrong, np.int64).reshape(-1, 3)
        return out, len(fixed), np.unique(np.concatenate([w, bad]), axis=0)

    keep = np.ones(faces.shape[0], bool)
    while cubes_fixed:
        keep[:] = True
        for _, rows, _ in cubes_fixed:
            keep[rows] = False
        new = np.array([t for *_, tris in cubes_fixed for t in tris], faces.dtype).reshape(-1, 3)
        out = np.concatenate([faces[keep], new])
        okey = np.concatenate([fkey[keep], _face_keys(verts, new, shape)])
        e = np.sort(out[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        key = e[:, 0] * (verts.shape[0] + 1) + e[:, 1]
        uniq, count = np.unique(key, return_counts=True)
        bad = set(uniq[count > 2].tolist())
        if not bad:
            return result(out, cubes_fixed, okey)
        # leave as skimage made them the cubes whose new faces make such an edge
        kept = []
        for item in cubes_fixed:
            if any(
                min(u, v) * (verts.shape[0] + 1) + max(u, v) in bad
                for t in item[2]
                for u, v in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
            ):
                wrong.append(item[0])
            else:
                kept.append(item)
        if len(kept) == len(cubes_fixed):  # the edges were skimage's own: none of ours
            return result(out, cubes_fixed, okey)
        cubes_fixed = kept
    return result(faces, [], fkey)


# --------------------------------------------------------------------------- local refinement


def refine_cubes(P, F, cubes, corners_of, submesh, edge_vertex, ks=(4, 8, 16), grow=4):
    """The mesh with the cubes ``cubes`` meshed again, ``k`` times finer, and stitched in.

    For the cubes :func:`fix` leaves wrong (docs/design.md §7). A sub-box of a trilinear cube
    is a trilinear cube, so ``submesh(corners, k)`` (marching cubes of one cube refined ``k``
    times per edge, :func:`fix` applied; None where it leaves a cube wrong) meshes the same
    interpolant, and its vertices on the cube's edges are the mesh's own there (the
    interpolant is linear along an edge: one crossing). Its vertices inside the cube's faces
    are new: each triangle of a neighbouring cube on a segment the old mesh had there becomes
    a fan over the new path (same winding). Face-adjacent cubes are replaced together (their
    sub-meshes share the vertices on the common face). A group is replaced only if every new
    path joins its segment's ends, no edge gets a third triangle or a repeated direction, and
    no new triangle crosses another near it (:func:`isojax._embed.crossing_faces`); otherwise
    the next ``k`` is tried. Where a path ends elsewhere, the old mesh decided the face
    between the group and a neighbour differently: the neighbour joins the group (``grow``
    times at most). A group that no ``k`` replaces is left as it was.

    ``P`` (n, 3): vertex positions in units of the cubes; ``F`` (m, 3) faces; ``cubes``
    (u, 3) integer lower corners; ``corners_of(cube)``: its (8,) node values;
    ``edge_vertex(node, axis)``: the mesh's vertex on the edge from ``node`` along ``axis``
    (-1 if none). Returns ``(P, F, left)``, ``left`` the cubes not replaced.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from ._embed import crossing_faces

    cubes = np.unique(np.asarray(cubes, np.int64).reshape(-1, 3), axis=0)
    if cubes.shape[0] == 0:
        return P, F, 0
    P = np.asarray(P, np.float64)
    cell = np.floor(P[F].mean(axis=1)).astype(np.int64)  # the cube of each face
    lo = np.minimum(cell.min(axis=0), cubes.min(axis=0)) - grow - 4
    dims = np.maximum(cell.max(axis=0), cubes.max(axis=0)) - lo + grow + 5

    def key(x):
        return np.ravel_multi_index(tuple((np.asarray(x) - lo).T), tuple(dims))

    fkey = key(cell)
    order = np.argsort(fkey, kind="stable")
    fkey = fkey[order]
    box = [tuple(d) for d in np.array(np.meshgrid(*[range(-2, 3)] * 3)).reshape(3, -1).T.tolist()]
    local, alive, rows = [], [], []  # the faces a replacement may touch, loaded cube by cube
    owner, e2f, closed = {}, {}, set()  # cube -> faces; directed edge -> face; edges the mesh had

    def add(t, c):
        owner.setdefault(c, []).append(len(local))
        for e in _dir_edges(t):
            e2f[e] = len(local)
        local.append(t)
        alive.append(True)

    def load(group):  # the faces of the cubes within 2 of the group: all a fan or a test meets
        for q in group:
            for d in box:
                c = (q[0] + d[0], q[1] + d[1], q[2] + d[2])
                if c in owner:
                    continue
                owner[c] = []
                kc = key(c)
                for r in order[np.searchsorted(fkey, kc) : np.searchsorted(fkey, kc, "right")]:
                    t = tuple(int(v) for v in F[r])
                    add(t, c)
                    closed.update(_dir_edges(t))
                    rows.append(r)

    state = dict(base=P, extra=np.zeros((0, 3)), n=P.shape[0], shared={})
    # groups: face-adjacent cubes
    ck = key(cubes)
    six = np.vstack([np.eye(3, dtype=np.int64), -np.eye(3, dtype=np.int64)])
    nb = key((cubes[:, None, :] + six[None]).reshape(-1, 3))
    pos = np.searchsorted(ck, nb)
    hit = (pos < len(ck)) & (ck[np.minimum(pos, len(ck) - 1)] == nb)
    src = np.repeat(np.arange(len(ck)), 6)[hit]
    n_g, label = connected_components(
        coo_matrix((np.ones(hit.sum()), (src, pos[hit])), (len(ck), len(ck))), directed=False
    )
    done = set()
    left = 0
    for g in range(n_g):
        group = wrong = [tuple(int(v) for v in q) for q in cubes[label == g]]
        for _ in range(grow + 1):
            load(group)
            blockers = set()
            for k in ks:
                subs = [submesh(corners_of(np.array(q)), k) for q in group]
                if any(s is None for s in subs):
                    continue
                own = [i for q in group for i in owner[q] if alive[i]]
                plan, blocked = _stitch(group, k, subs, own, local, e2f, closed, state, edge_vertex)
                blockers |= blocked
                if plan is None:
                    continue
                new_v, new_keys, tris, fans = plan
                gone = set(own) | set(fans)
                around = {(q[0] + x, q[1] + y, q[2] + z) for q in group for x, y, z in box}
                trial = [local[i] for c in around for i in owner[c] if alive[i] and i not in gone]
                added = tris + [t for fan in fans.values() for t in fan]
                faces_now = np.array(trial + added, np.int64)
                edges = [e for t in faces_now.tolist() for e in _dir_edges(t)]
                if len(set(edges)) != len(edges):
                    continue  # a repeated direction: an edge of three faces, or a turned one
                used = np.unique(faces_now)
                at = _positions(dict(state, extra=np.concatenate([state["extra"], new_v])), used)
                if crossing_faces(at, np.searchsorted(used, faces_now))[len(trial) :].any():
                    continue
                for i in gone:
                    alive[i] = False
                    for e in _dir_edges(local[i]):
                        if e2f.get(e) == i:
                            del e2f[e]
                state["extra"] = np.concatenate([state["extra"], new_v])
                state["n"] += len(new_v)
                state["shared"].update(new_keys)
                cube = np.floor(_positions(state, np.reshape(added, (-1, 3))).mean(axis=1))
                for t, c in zip(added, cube.astype(np.int64).tolist(), strict=True):
                    add(t, tuple(c))
                done.update(group)
                group = []
                break
            grown = {q for q in blockers if q not in done and q not in group}
            if not group or not grown:
                break
            group = group + sorted(grown)
        left += sum(q not in done for q in wrong)
    keep = np.ones(F.shape[0], bool)
    keep[rows] = False
    tail = np.array([t for t, a in zip(local, alive, strict=True) if a], np.int64).reshape(-1, 3)
    return np.concatenate([P, state["extra"]]), np.concatenate([F[keep], tail]), left


def _dir_edges(t):
    return ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))


def _stitch(group, k, subs, own, local, e2f, closed, state, edge_vertex):
    """The plan to put the sub-meshes ``subs`` (vertices in ``[0, k]^3``, faces; one per cube
    of ``group``) in place of the faces ``own``: ``(plan, blockers)``, the plan (new vertex
    positions, their keys, the new faces, {neighbour face: its fan}) or None, and the cubes
    of the neighbour faces whose segment no new path joins."""
    new_v, new_keys, tris = [], {}, []
    corner_ids = set()  # the mesh's vertices on the cubes' edges: where a path ends
    for q, (g, f) in zip(group, subs, strict=True):
        q = np.array(q, np.int64)
        on = (g == 0) | (g == k)
        frac = g != np.floor(g)
        ids = np.empty(len(g), np.int64)
        for j in range(len(g)):
            if on[j].sum() == 2 and frac[j].sum() == 1:  # on one of the cube's edges
                v = edge_vertex(q + (g[j] == k).astype(np.int64), int(np.argmax(frac[j])))
                if v < 0:
                    return None, set()
                ids[j] = v
                corner_ids.add(v)
                continue
            kk = None
            if on[j].sum() == 1 and frac[j].sum() == 1:  # inside a face: shared with a cube
                node = tuple((q * k + np.floor(g[j])).astype(np.int64).tolist())
                kk = (k, node, int(np.argmax(frac[j])))  # refined beside it, now or before
                known = state["shared"].get(kk, new_keys.get(kk))
                if known is not None:
                    ids[j] = known
                    continue
            ids[j] = state["n"] + len(new_v)
            if kk is not None:
                new_keys[kk] = ids[j]
            new_v.append(q + g[j] / k)
        tris += [tuple(int(v) for v in ids[t]) for t in f]
    sub_edges = {e for t in tris for e in _dir_edges(t)}
    nxt = {}
    for u, v in sub_edges:
        if (v, u) not in sub_edges:
            if u in nxt:
                return None, set()
            nxt[u] = v
    own_edges = {e for i in own for e in _dir_edges(local[i])}
    fans, blockers = {}, set()
    walked = 0
    for a, b in (e for e in own_edges if e[::-1] not in own_edges):
        path = [a]
        while path[-1] in nxt and (len(path) == 1 or path[-1] not in corner_ids):
            path.append(nxt[path[-1]])
            if len(path) > len(nxt) + 1:
                return None, blockers
        nb = e2f.get((b, a))
        if path[-1] != b:  # the face was decided otherwise: the cube across it joins
            m = _positions(state, [a, b]).mean(axis=0)
            axis = int(np.argmin(np.abs(m - np.rint(m))))
            c = np.floor(m).astype(np.int64)
            c[axis] = int(np.rint(m[axis]))
            for side in (c, c - np.eye(3, dtype=np.int64)[axis]):
                if tuple(side.tolist()) not in group:
                    blockers.add(tuple(side.tolist()))
            fans = None
            continue
        walked += len(path) - 1
        if len(path) == 2 or fans is None:
            continue
        if nb is None:
            # a group refined before: its path must be this one reversed; an open edge of
            # the mesh stays open
            back = all((path[i + 1], path[i]) in e2f for i in range(len(path) - 1))
            if not back and (b, a) in closed:
                return None, blockers
            continue
        fans.setdefault(nb, {})[(b, a)] = path[::-1]
    if fans is None or walked != len(nxt):
        return None, blockers  # a path ends elsewhere, or a boundary the old mesh did not have
    pos = np.array(new_v, np.float64).reshape(-1, 3)
    return (
        pos,
        new_keys,
        tris,
        {nb: _fan(local[nb], paths) for nb, paths in fans.items()},
    ), blockers


def _fan(t, paths):
    """Triangle ``t`` with some of its edges replaced by ``paths`` ({(u, v): [u, ..., v]}), as
    a fan (same winding) from a vertex on no replaced edge, else from its first."""
    ring = []
    for u, v in _dir_edges(t):
        ring += paths.get((u, v), [u, v])[:-1]
    # the apex: a vertex of t whose edges are both kept, else the first of t
    starts = {u for u, _ in paths} | {v for _, v in paths}
    apex = next((x for x in t if x not in starts), t[0])
    i = ring.index(apex)
    ring = ring[i:] + ring[:i]
    return [(apex, ring[j], ring[j + 1]) for j in range(1, len(ring) - 1)]


def _positions(state, v):
    """The positions of the vertices ``v`` (any shape; of the mesh, or new)."""
    v = np.asarray(v, np.int64)
    base, extra = state["base"], state["extra"]
    new = v >= len(base)
    out = base[np.where(new, 0, v)]
    out[new] = extra[v[new] - len(base)]
    return out
