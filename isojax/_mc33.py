"""Marching cubes case 4 made exact for the trilinear interpolant (docs/design.md §7).

In a cube whose two opposite corners have one sign and the other six the other, the
trilinear surface is either two caps around those corners or one tunnel joining them
(Chernyaev's MC33 cases 4.1.1 and 4.1.2). scikit-image's Lewiner marching cubes decides
the interior wrongly here: on random such cubes it makes a tunnel in about one cube in
five where the interpolant has two caps (it never misses a true tunnel). On the shared CT
scans at x.5 levels that is 13 cubes of headsq, 78 of the CT bunny and 664 of the pelvis;
each false tunnel joins two components or adds a handle. :func:`fix_tunnels` decides every
such cube exactly and replaces a false tunnel's six triangles by the two caps.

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

# corner n of a cube is (n >> 2, (n >> 1) & 1, n & 1): the order of the (2, 2, 2) block
OFFSETS = np.array([(n >> 2, (n >> 1) & 1, n & 1) for n in range(8)])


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


def fix_tunnels(vals: np.ndarray, cubes: np.ndarray, verts: np.ndarray, faces: np.ndarray):
    """Faces of a skimage mesh with every false case-4 tunnel replaced by two caps.

    ``vals``: node values relative to the level (the array skimage meshed); ``cubes``: (m, 3)
    the lower corners of the cubes it meshed; ``verts``, ``faces``: its output (array index
    units). Returns ``(faces, fixed)``, ``fixed`` the number of cubes changed.
    """
    corners = vals[tuple((cubes[:, None, :] + OFFSETS[None]).transpose(2, 0, 1))]
    pick = opposite_pair(corners)
    if not pick.any():
        return faces, 0
    cubes, corners = cubes[pick], corners[pick]
    false = ~tunnel(corners)
    if not false.any():
        return faces, 0
    cubes, corners = cubes[false], corners[false]
    shape = np.array(vals.shape, np.int64)
    key = np.ravel_multi_index(tuple(cubes.T), tuple(shape))
    cen = np.floor(verts[faces].mean(axis=1)).astype(np.int64)
    fkey = np.ravel_multi_index(tuple(np.clip(cen, 0, shape - 1).T), tuple(shape))
    order = np.argsort(fkey, kind="stable")
    lo = np.searchsorted(fkey[order], key)
    hi = np.searchsorted(fkey[order], key, side="right")
    drop = np.zeros(faces.shape[0], bool)
    caps = []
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
        for group in (ids[near0], ids[~near0]):
            p = verts[group]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            if np.sign(n @ _gradient(f, p.mean(axis=0) - cubes[q])) != ref:
                group = group[::-1]
            caps.append(group)
        drop[band] = True
    if not caps:
        return faces, 0
    return np.concatenate([faces[~drop], np.array(caps, faces.dtype)]), len(caps) // 2
