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
``refine=1``, 1 at ``refine=2``, each two disks instead of an annulus, Euler characteristic
2 too high: counted in ``marching_cubes(...).metadata["unembedded_tunnels"]``). Left as
skimage makes them: cubes where it merges or splits pieces (4 on the pelvis).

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

from .topology import EDGES, FACES, OFFSETS, _cubes, ambiguous_faces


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
    g = np.zeros(3)
    for n, (i, j, k) in enumerate(OFFSETS):
        w = np.array([p[0] if i else 1 - p[0], p[1] if j else 1 - p[1], p[2] if k else 1 - p[2]])
        s = np.array([1.0 if i else -1.0, 1.0 if j else -1.0, 1.0 if k else -1.0])
        g += f[n] * s * np.array([w[1] * w[2], w[0] * w[2], w[0] * w[1]])
    return g


def _by_cube(cubes, verts, faces, shape):
    """Per cube (rows of ``cubes``): the faces whose centroid lies in it, as slices of an order."""
    key = np.ravel_multi_index(tuple(cubes.T), tuple(shape))
    cen = np.floor(verts[faces].mean(axis=1)).astype(np.int64)
    fkey = np.ravel_multi_index(tuple(np.clip(cen, 0, shape - 1).T), tuple(shape))
    order = np.argsort(fkey, kind="stable")
    lo = np.searchsorted(fkey[order], key)
    hi = np.searchsorted(fkey[order], key, side="right")
    return order, lo, hi


def _caps(corners, cubes, verts, faces, shape):
    """Per false case-4 tunnel: (its six faces' rows, the two caps that replace them)."""
    false = ~tunnel(corners)
    cubes, corners = cubes[false], corners[false]
    order, lo, hi = _by_cube(cubes, verts, faces, shape)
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
        out.append((band, caps))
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


def _tubes(corners, cubes, verts, faces, shape):
    """Per cube with an ambiguous face that holds one tunnel (one piece, Euler characteristic
    0) where skimage made two disks: (their faces' rows, the band that joins them); and the
    number of such cubes where no band is embedded (left as two disks)."""
    disks, roots = _cubes(np.ascontiguousarray(corners), EDGES, FACES)
    pieces = np.array([len(set(r)) for r in roots.tolist()]) - 1
    one = (pieces == 1) & (disks == 0)
    cubes = cubes[one]
    order, lo, hi = _by_cube(cubes, verts, faces, shape)
    out = []
    unembedded = 0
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
            unembedded += 1
        else:
            out.append((rows, band))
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


def fix(vals: np.ndarray, cubes: np.ndarray, verts: np.ndarray, faces: np.ndarray):
    """Faces of a skimage mesh with its interiors made those of the trilinear interpolant.

    Each false case-4 tunnel becomes two caps; where a cube with an ambiguous face holds one
    tunnel and skimage made two disks, they are joined by a band. ``vals``: node values
    relative to the level (the array skimage meshed); ``cubes``: (m, 3) the lower corners of
    the cubes it meshed; ``verts``, ``faces``: its output (array index units). Returns
    ``(faces, fixed, unembedded)``: ``fixed`` the number of cubes changed, ``unembedded``
    the missed tunnels left as skimage made them because every band would cross itself.
    """
    corners = vals[tuple((cubes[:, None, :] + OFFSETS[None]).transpose(2, 0, 1))]
    shape = np.array(vals.shape, np.int64)
    four = opposite_pair(corners)
    ambiguous = ambiguous_faces(corners).any(axis=1)
    cubes_fixed = []  # (rows dropped, faces added) per cube
    if four.any():
        cubes_fixed += _caps(corners[four], cubes[four], verts, faces, shape)
    pick = ambiguous & ~four
    unembedded = 0
    if pick.any():
        tubes, unembedded = _tubes(corners[pick], cubes[pick], verts, faces, shape)
        cubes_fixed += tubes
    keep = np.ones(faces.shape[0], bool)
    while cubes_fixed:
        keep[:] = True
        for rows, _ in cubes_fixed:
            keep[rows] = False
        new = np.array([t for _, tris in cubes_fixed for t in tris], faces.dtype).reshape(-1, 3)
        out = np.concatenate([faces[keep], new])
        e = np.sort(out[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        key = e[:, 0] * (verts.shape[0] + 1) + e[:, 1]
        uniq, count = np.unique(key, return_counts=True)
        bad = set(uniq[count > 2].tolist())
        if not bad:
            return out, len(cubes_fixed), unembedded
        # leave as skimage made them the cubes whose new faces make such an edge
        kept = [
            (rows, tris)
            for rows, tris in cubes_fixed
            if not any(
                min(u, v) * (verts.shape[0] + 1) + max(u, v) in bad
                for t in tris
                for u, v in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
            )
        ]
        if len(kept) == len(cubes_fixed):  # the edges were skimage's own: none of ours
            return out, len(cubes_fixed), unembedded
        cubes_fixed = kept
    return faces, 0, unembedded
