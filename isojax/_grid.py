"""Poisson-disk packing on a background grid (numba), uniform or adaptive.

The samples are hashed (open addressing) into cubic grid cells of edge ``2 r``;
a cell lists its samples (a chain through ``nxt``). A query reads only the
cells that its reach meets: 2 x 2 x 2 cells for a conflict check (reach ``r``),
about 3 x 3 x 3 for a covering test. Adaptive radii (in ``[r, lam r]``) are
grouped into classes ``[r 2^c, r 2^(c+1))``, each on its own grid of cells of
edge twice its largest radius, so that a query reads a few cells per class.
Two samples closer than ``r`` conflict, so a cell holds a few samples, and the
work of a query is bounded whatever the voxel size or the number of samples.
(Cells of edge ``r / sqrt(3)``, one sample each, would need 5 x 5 x 5 lookups per
query; edges from ``r`` to ``3 r`` were timed and ``2 r`` was fastest.) It
replaces the k-d tree builds and queries of every gap-filling iteration:

- :meth:`GridPacking.add` throws darts *one at a time in proposal order*: it is
  sequential dart throwing itself, not a batch resolver (a parallel pass first
  drops the darts that an existing sample rejects: they are rejected wherever
  they come in the order);
- :meth:`GridPacking.prune` drops the fragments that one disk covers, trying
  *every* sample within reach (not a few nearest ones), or (uniform radii) that
  two of the nearby disks cover together (:func:`_pair_covers`), and lists for
  each fragment left the samples that may cover one of its children;
- :meth:`GridPacking.split` splits fragments into the 8 children that meet the
  surface and no listed disk (adaptive: no disk) covers, on all cores.

The tests' arithmetic is that of :class:`isojax._kdpack.TreePacking` (the same
margins, the same order of operations), the k-d tree fallback for boxes too
large for the grid's keys.
"""

from __future__ import annotations

import math

import numpy as np

from ._gapfill import Fragments
from ._jit import numba
from ._streams import FIB64

_EDGE = 2.0  # grid cell edge / the class's largest radius
_MUL = np.uint64(FIB64)
_EMPTY = -1
_OFF = 1 << 19  # cell index offset: 20 bits per axis, the radius class above them
MAX_LAM = 128.0  # at most 7 radius classes: 3 key bits
_PREFILTER = 4096  # darts from which add() first drops, in parallel, those existing samples reject


@numba.njit(cache=True, nogil=True)
def _key(cls, i, j, k):
    return (cls << 60) | ((i + _OFF) << 40) | ((j + _OFF) << 20) | (k + _OFF)


@numba.njit(cache=True, nogil=True)
def _find(keys, key):
    """Slot of ``key`` in the open-addressing table, or the empty slot it would take."""
    mask = keys.shape[0] - 1
    h = np.int64((np.uint64(key) * _MUL) >> np.uint64(32)) & mask  # tables <= 2^32 slots
    while keys[h] != _EMPTY and keys[h] != key:
        h = (h + 1) & mask
    return h


@numba.njit(cache=True, nogil=True)
def _cell(x, o, inv):
    return int(math.floor((x - o) * inv))


@numba.njit(cache=True, nogil=True)
def _insert(keys, head, nxt, pts, cls, q, o, inv):
    """Put sample ``q`` (its point and class already stored) into its cell."""
    c = cls[q]
    iv = inv[c]
    key = _key(
        c, _cell(pts[q, 0], o[0], iv), _cell(pts[q, 1], o[1], iv), _cell(pts[q, 2], o[2], iv)
    )
    s = _find(keys, key)
    if keys[s] == _EMPTY:
        keys[s] = key
        head[s] = -1
    nxt[q] = head[s]
    head[s] = q


@numba.njit(cache=True, nogil=True)
def _rehash(keys, head, nxt, pts, cls, n, o, inv):
    keys[:] = _EMPTY
    for q in range(n):
        _insert(keys, head, nxt, pts, cls, q, o, inv)


@numba.njit(cache=True, nogil=True)
def _runs(f):
    """Bounds of at most 64 runs of ``f`` items, one core's work each."""
    return np.linspace(0, f, min(f, 64) + 1).astype(np.int64)


@numba.njit(cache=True, nogil=True)
def _near(pts, rad, q, x, y, z, hx, hy, hz, rmin, factor, strict):
    """Whether sample ``q`` has ``sum((|q - x| + h)^2) < max(rmin, r_q)^2 factor``
    (``<=`` unless ``strict``)."""
    fx = abs(pts[q, 0] - x) + hx
    fy = abs(pts[q, 1] - y) + hy
    fz = abs(pts[q, 2] - z) + hz
    m = max(rmin, rad[q])
    d2, lim = fx * fx + fy * fy + fz * fz, m * m * factor
    return d2 < lim or (not strict and d2 == lim)


@numba.njit(cache=True, nogil=True)
def _any(keys, head, nxt, pts, rad, o, iv, k, x, y, z, hx, hy, hz, reach, rmin, factor, strict):
    """A sample ``q`` of class ``k`` in the cells within ``reach`` of ``(x, y, z)`` that
    is :func:`_near`, or -1."""
    for a in range(_cell(x - reach, o[0], iv), _cell(x + reach, o[0], iv) + 1):
        for b in range(_cell(y - reach, o[1], iv), _cell(y + reach, o[1], iv) + 1):
            for c in range(_cell(z - reach, o[2], iv), _cell(z + reach, o[2], iv) + 1):
                s = _find(keys, _key(k, a, b, c))
                if keys[s] == _EMPTY:
                    continue
                q = head[s]
                while q >= 0:
                    if _near(pts, rad, q, x, y, z, hx, hy, hz, rmin, factor, strict):
                        return q
                    q = nxt[q]
    return -1


@numba.njit(cache=True, nogil=True)
def _conflicts(keys, head, nxt, pts, rad, o, inv, upper, eps, x, y, z, rp):
    """Whether a dart at ``(x, y, z)`` with radius ``rp`` conflicts with a sample:
    ``|d - q|^2 < max(r_d, r_q)^2 (1 + eps)``. Class ``c`` holds radii up to
    ``upper[c]``, so its samples that can conflict lie within ``max(r_d, upper[c])``:
    only those cells are read. The classes of large disks, which reject most
    darts and need the fewest cells, are read first."""
    for k in range(upper.shape[0] - 1, -1, -1):
        reach = max(rp, upper[k]) * (1 + eps)
        if _any(keys, head, nxt, pts, rad, o, inv[k], k,
                x, y, z, 0.0, 0.0, 0.0, reach, rp, 1 + eps, True) >= 0:  # fmt: skip
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _throw(cand, crad, ccls, keys, head, nxt, pts, rad, cls, n, o, inv, upper, eps):
    """Sequential dart throwing: dart ``d`` is kept iff it conflicts with no sample
    (earlier darts included; :func:`_conflicts`). Returns the new ``n``."""
    for d in range(cand.shape[0]):
        x, y, z, rp = cand[d, 0], cand[d, 1], cand[d, 2], crad[d]
        if not _conflicts(keys, head, nxt, pts, rad, o, inv, upper, eps, x, y, z, rp):
            pts[n, 0], pts[n, 1], pts[n, 2] = x, y, z
            rad[n] = rp
            cls[n] = ccls[d]
            _insert(keys, head, nxt, pts, cls, n, o, inv)
            n += 1
    return n


@numba.njit(cache=True, nogil=True, parallel=True)
def _free(cand, crad, keys, head, nxt, pts, rad, o, inv, upper, eps):
    """Darts that conflict with no sample yet (:func:`_conflicts`), on all cores. A
    dart that conflicts with one is rejected wherever it comes in the order, so
    only the others need the sequential loop."""
    out = np.ones(cand.shape[0], np.bool_)
    for d in numba.prange(cand.shape[0]):
        x, y, z, rp = cand[d, 0], cand[d, 1], cand[d, 2], crad[d]
        out[d] = not _conflicts(keys, head, nxt, pts, rad, o, inv, upper, eps, x, y, z, rp)
    return out


@numba.njit(cache=True, nogil=True)
def _covered_by_one(keys, head, nxt, pts, rad, o, inv, upper, eps, cx, cy, cz, hx, hy, hz, rlo,
                    hint):  # fmt: skip
    """A sample that covers the box (centre ``c``, half-edges ``h``) under the adaptive
    rule, its farthest corner within ``max(r_q, rlo)``, or -1. Sample ``hint`` is tried
    first where it is one (>= 0), then the classes of large disks, which cover most."""
    if hint >= 0 and _near(pts, rad, hint, cx, cy, cz, hx, hy, hz, rlo, 1 - eps, False):
        return hint
    for k in range(upper.shape[0] - 1, -1, -1):
        q = _any(keys, head, nxt, pts, rad, o, inv[k], k,
                 cx, cy, cz, hx, hy, hz, max(upper[k], rlo), rlo, 1 - eps, False)  # fmt: skip
        if q >= 0:
            return q
    return -1


@numba.njit(cache=True, nogil=True)
def _rlo(frad, i, r):
    """Box ``i``'s smallest radius: the least of its corners' ``frad``, or ``r``."""
    if not frad.shape[0]:
        return r
    rlo = frad[i, 0]
    for c in range(1, 8):
        rlo = min(rlo, frad[i, c])
    return rlo


@numba.njit(cache=True, nogil=True)
def _box_covered(o0, o1, o2, h0, h1, h2, rlo, keys, head, nxt, pts, rad, o, inv, upper, eps,
                 hint):  # fmt: skip
    """A disk that covers the box of corner ``o`` and half-edges ``h`` whose smallest
    radius is ``rlo`` (:func:`_covered_by_one`), or -1."""
    return _covered_by_one(
        keys, head, nxt, pts, rad, o, inv, upper, eps, o0 + h0, o1 + h1, o2 + h2,
        h0 * (1 + 1e-7), h1 * (1 + 1e-7), h2 * (1 + 1e-7), rlo, hint,
    )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _cell_covered(org, size, frad, i, r, keys, head, nxt, pts, rad, o, inv, upper, eps, hint):
    return _box_covered(
        org[i, 0], org[i, 1], org[i, 2], 0.5 * size[i, 0], 0.5 * size[i, 1], 0.5 * size[i, 2],
        _rlo(frad, i, r), keys, head, nxt, pts, rad, o, inv, upper, eps, hint,
    )  # fmt: skip


@numba.njit(cache=True, nogil=True, parallel=True)
def _covered_radii(org, size, frad, r, keys, head, nxt, pts, rad, o, inv, upper, eps):
    """Boxes one disk covers under the adaptive rule: a sample ``q`` whose farthest
    box corner is within ``max(r_q, rlo)``, ``rlo`` the box's smallest radius (the
    least of its corners' ``frad`` (F, 8), or ``r`` where ``frad`` is empty). Runs of
    boxes go to a core each, and the disk that covered a box is tried first on the
    next."""
    f = org.shape[0]
    out = np.zeros(f, np.bool_)
    bounds = _runs(f)
    nchunk = bounds.shape[0] - 1
    for t in numba.prange(nchunk):
        last = -1
        for i in range(bounds[t], bounds[t + 1]):
            q = _cell_covered(
                org, size, frad, i, r, keys, head, nxt, pts, rad, o, inv, upper, eps, last
            )
            out[i] = q >= 0
            if q >= 0:
                last = q
    return out


@numba.njit(cache=True, nogil=True, parallel=True)
def _covered_blocks(perm, starts, blo, bhi, org, size, frad, r, keys, head, nxt, pts, rad, o,
                    inv, upper, eps):  # fmt: skip
    """:func:`_covered_radii` of the voxels, a block of voxels at a time: block ``b``
    (its voxels ``perm[starts[b]:starts[b + 1]]``, inside its box ``[blo[b], bhi[b]]``)
    that one disk covers under the least of its voxels' radii covers each of them,
    and only the voxels of the other blocks are tested one by one."""
    out = np.zeros(org.shape[0], np.bool_)
    for b in numba.prange(starts.shape[0] - 1):
        rlo = np.inf
        for m in range(starts[b], starts[b + 1]):
            rlo = min(rlo, _rlo(frad, perm[m], r))
        lo, hi = blo[b], bhi[b]
        last = _box_covered(
            lo[0], lo[1], lo[2], 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]),
            0.5 * (hi[2] - lo[2]), rlo, keys, head, nxt, pts, rad, o, inv, upper, eps, -1,
        )  # fmt: skip
        whole = last >= 0
        for m in range(starts[b], starts[b + 1]):
            i = perm[m]
            if whole:
                out[i] = True
                continue
            q = _cell_covered(
                org, size, frad, i, r, keys, head, nxt, pts, rad, o, inv, upper, eps, last
            )
            out[i] = q >= 0
            if q >= 0:
                last = q
    return out


_K = 8  # samples listed per fragment for its children's covering tests


@numba.njit(cache=True, nogil=True)
def _bisector_gap(ax, ay, az, bx, by, bz, x, y, z):
    """``|x - a|^2 - |x - b|^2``: linear in ``x``, 0 on the bisector plane."""
    return (
        (x - ax) ** 2
        + (y - ay) ** 2
        + (z - az) ** 2
        - ((x - bx) ** 2 + (y - by) ** 2 + (z - bz) ** 2)
    )


@numba.njit(cache=True, nogil=True)
def _pair_covers(pts, a, b, cx, cy, cz, hx, hy, hz, lim):
    """Whether the disks of samples ``a`` and ``b`` (radius ``sqrt(lim)``) together
    cover the box (centre ``c``, half-edges ``h``): exactly.

    The bisector plane of ``a`` and ``b`` cuts the box into two convex pieces, and
    the union covers the box iff each piece lies in the disk on its side (there
    that disk is the nearer one). A convex piece lies in a ball iff its vertices
    do: the box corners on that side and the points where the plane crosses the
    box edges (on the plane both disks are equally near).
    """
    ax, ay, az = pts[a, 0], pts[a, 1], pts[a, 2]
    bx, by, bz = pts[b, 0], pts[b, 1], pts[b, 2]
    side = 0  # bit k: corner k is nearer to a
    for k in range(8):
        x = cx + (hx if k & 1 else -hx)
        y = cy + (hy if k & 2 else -hy)
        z = cz + (hz if k & 4 else -hz)
        da = (x - ax) ** 2 + (y - ay) ** 2 + (z - az) ** 2
        db = (x - bx) ** 2 + (y - by) ** 2 + (z - bz) ** 2
        if min(da, db) > lim:
            return False
        if da <= db:
            side |= 1 << k
    if side == 0 or side == 255:
        return False  # one disk holds every corner: the single-disk test's case
    for k1 in range(8):
        x = cx + (hx if k1 & 1 else -hx)
        y = cy + (hy if k1 & 2 else -hy)
        z = cz + (hz if k1 & 4 else -hz)
        for bit in (1, 2, 4):
            k2 = k1 | bit
            if k2 == k1 or ((side >> k1) & 1) == ((side >> k2) & 1):
                continue
            # the edge k1 -> k2 meets the bisector at parameter t
            ex, ey, ez = (
                (2.0 * hx, 0.0, 0.0)
                if bit == 1
                else ((0.0, 2.0 * hy, 0.0) if bit == 2 else (0.0, 0.0, 2.0 * hz))
            )
            f1 = _bisector_gap(ax, ay, az, bx, by, bz, x, y, z)
            f2 = _bisector_gap(ax, ay, az, bx, by, bz, x + ex, y + ey, z + ez)
            t = f1 / (f1 - f2)
            px, py, pz = x + t * ex, y + t * ey, z + t * ez
            if (px - ax) ** 2 + (py - ay) ** 2 + (pz - az) ** 2 > lim:
                return False
    return True


@numba.njit(cache=True, nogil=True)
def _pairs_cover(pts, row, n, cx, cy, cz, hx, hy, hz, lim):
    """Whether two of the samples ``row[:n]`` together cover the box."""
    for i in range(n):
        for j in range(i + 1, n):
            if _pair_covers(pts, row[i], row[j], cx, cy, cz, hx, hy, hz, lim):
                return True
    return False


@numba.njit(cache=True, nogil=True)
def _list_box(keys, head, nxt, pts, o, inv, lim, cx, cy, cz, hx, hy, hz, row, hint):
    """A sample that covers the box (centre ``c``, half-edges ``h``), trying sample
    ``hint`` first where it is one (>= 0); else -2 where two listed samples cover it
    together, or -1 where it is not covered. Then ``row`` lists the samples within
    ``r + |h| / 2`` of ``c`` (``row[0] == -2``: more than :data:`_K`; -1 ends a shorter
    list).

    A child's centre is within ``|h| / 2`` of its parent's, so a sample that
    covers a child is within ``r + |h| / 2`` of the parent's centre: the children
    try the list, or search the grid where it overflowed.
    """
    if hint >= 0:
        fx = abs(pts[hint, 0] - cx) + hx
        fy = abs(pts[hint, 1] - cy) + hy
        fz = abs(pts[hint, 2] - cz) + hz
        if fx * fx + fy * fy + fz * fz <= lim:
            return hint  # the loop below would find a cover too: it lies within reach
    r = math.sqrt(lim)
    reach = r + 0.5 * math.sqrt(hx * hx + hy * hy + hz * hz)
    reach2 = reach * reach
    listed = 0
    for a in range(_cell(cx - reach, o[0], inv), _cell(cx + reach, o[0], inv) + 1):
        for b in range(_cell(cy - reach, o[1], inv), _cell(cy + reach, o[1], inv) + 1):
            for c in range(_cell(cz - reach, o[2], inv), _cell(cz + reach, o[2], inv) + 1):
                s = _find(keys, _key(0, a, b, c))
                if keys[s] == _EMPTY:
                    continue
                q = head[s]
                while q >= 0:
                    dx, dy, dz = abs(pts[q, 0] - cx), abs(pts[q, 1] - cy), abs(pts[q, 2] - cz)
                    fx, fy, fz = dx + hx, dy + hy, dz + hz
                    if fx * fx + fy * fy + fz * fz <= lim:
                        return q
                    if dx * dx + dy * dy + dz * dz <= reach2:
                        if listed < _K:
                            row[listed] = q
                        listed += 1
                    q = nxt[q]
    if listed > _K:
        row[0] = -2
        return -1
    if listed < _K:
        row[listed] = -1
    return -2 if _pairs_cover(pts, row, listed, cx, cy, cz, hx, hy, hz, lim) else -1


@numba.njit(cache=True, nogil=True)
def _list_fragment(org, size, i, keys, head, nxt, pts, o, inv, lim, nb, keep, last):
    """:func:`_list_box` of box ``i`` (corner ``org[i]``, edges ``size[i]``) into
    ``nb[i]``, trying sample ``last`` first; ``keep[i]``: no sample covers it. Returns
    the sample to try first on the next box."""
    h0, h1, h2 = 0.5 * size[i, 0], 0.5 * size[i, 1], 0.5 * size[i, 2]
    q = _list_box(
        keys, head, nxt, pts, o, inv, lim,
        org[i, 0] + h0, org[i, 1] + h1, org[i, 2] + h2,
        h0 * (1 + 1e-7), h1 * (1 + 1e-7), h2 * (1 + 1e-7),
        nb[i], last,
    )  # fmt: skip
    keep[i] = q == -1
    return q if q >= 0 else last


@numba.njit(cache=True, nogil=True, parallel=True)
def _covered(vals, org, size, keys, head, nxt, pts, o, inv, lim):
    """The boxes no sample covers (their vals, org, size) and their sample lists
    (:func:`_list_box`), on all cores. Runs of boxes go to a core each, and the sample
    that covered a box is tried first on the next (neighbours in the voxels' and the
    children's order: most often it covers that one too)."""
    f = org.shape[0]
    nb = np.empty((f, _K), np.int64)
    keep = np.zeros(f, np.bool_)
    bounds = _runs(f)
    nchunk = bounds.shape[0] - 1
    for t in numba.prange(nchunk):
        last = -1
        for i in range(bounds[t], bounds[t + 1]):
            last = _list_fragment(org, size, i, keys, head, nxt, pts, o, inv, lim, nb, keep, last)
    idx = np.flatnonzero(keep)
    return vals[idx], org[idx], size[idx], nb[idx]


@numba.njit(cache=True, nogil=True, parallel=True)
def _covered_in_blocks(perm, starts, blo, bhi, vals, org, size, keys, head, nxt, pts, rad, o,
                       inv, lim, r, eps):  # fmt: skip
    """:func:`_covered` of the voxels, a block of voxels at a time (as
    :func:`_covered_blocks`): a block that one disk covers drops all its voxels, and
    the voxels of the others are listed one by one. The same voxels are left, with
    the same lists."""
    f = org.shape[0]
    nb = np.empty((f, _K), np.int64)
    keep = np.zeros(f, np.bool_)
    reach = math.sqrt(lim)
    for b in numba.prange(starts.shape[0] - 1):
        lo, hi = blo[b], bhi[b]
        h0, h1, h2 = 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), 0.5 * (hi[2] - lo[2])
        last = _any(keys, head, nxt, pts, rad, o, inv, 0, lo[0] + h0, lo[1] + h1, lo[2] + h2,
                    h0 * (1 + 1e-7), h1 * (1 + 1e-7), h2 * (1 + 1e-7), reach, r, 1 - eps,
                    False)  # fmt: skip
        if last >= 0:
            continue  # keep[i] stays False for all its voxels
        for m in range(starts[b], starts[b + 1]):
            last = _list_fragment(
                org, size, perm[m], keys, head, nxt, pts, o, inv, lim, nb, keep, last
            )
    idx = np.flatnonzero(keep)
    return vals[idx], org[idx], size[idx], nb[idx]


@numba.njit(cache=True, nogil=True, parallel=True)
def _split(vals, frad, org, size, nb, keys, head, nxt, pts, rad, o, inv, upper, r, eps):
    """Children of every fragment that meet the surface (exact corner test) and no
    disk covers; as :func:`isojax._gapfill.split`, child by child.

    Uniform radii (``frad`` empty): the covering samples are looked for among the
    parent's listed ones (see :func:`_covered`). Adaptive (``frad`` (F, 8) the
    radius field at the corners, interpolated for the children like the values):
    every sample within reach, per radius class, as :func:`_covered_radii`.
    Chunks of fragments run on all cores, each writing its children from row
    ``8 * (its first fragment)``; the rows are then packed in fragment order.
    """
    f = vals.shape[0]
    adaptive = frad.shape[0] > 0
    out_v = np.empty((8 * f, 8))
    out_r = np.empty((8 * f if adaptive else 0, 8))
    out_o = np.empty((8 * f, 3))
    out_s = np.empty((8 * f, 3))
    bounds = _runs(f)
    nchunk = bounds.shape[0] - 1
    got = np.zeros(nchunk, np.int64)
    for t in numba.prange(nchunk):
        got[t] = _split_range(
            bounds[t], bounds[t + 1], vals, frad, org, size, nb, keys, head, nxt, pts, rad,
            o, inv, upper, r, eps, out_v, out_r, out_o, out_s,
        )  # fmt: skip
    total = got.sum()
    res_v = np.empty((total, 8))
    res_r = np.empty((total if adaptive else 0, 8))
    res_o = np.empty((total, 3))
    res_s = np.empty((total, 3))
    at = np.zeros(nchunk + 1, np.int64)
    at[1:] = np.cumsum(got)
    for t in numba.prange(nchunk):
        src, dst = 8 * bounds[t], at[t]
        for m in range(got[t]):
            res_v[dst + m] = out_v[src + m]
            res_o[dst + m] = out_o[src + m]
            res_s[dst + m] = out_s[src + m]
            if adaptive:
                res_r[dst + m] = out_r[src + m]
    return res_v, res_r, res_o, res_s


@numba.njit(cache=True, nogil=True)
def _fill27(row, g):
    """The 27-grid of a box's 8 corner values (as :func:`isojax._gapfill.grid27`)."""
    for c in range(8):
        g[2 * (c >> 2), 2 * ((c >> 1) & 1), 2 * (c & 1)] = row[c]
    for y in (0, 2):
        for x in (0, 2):
            g[1, y, x] = 0.5 * (g[0, y, x] + g[2, y, x])
    for z in range(3):
        for x in (0, 2):
            g[z, 1, x] = 0.5 * (g[z, 0, x] + g[z, 2, x])
    for z in range(3):
        for y in range(3):
            g[z, y, 1] = 0.5 * (g[z, y, 0] + g[z, y, 2])


@numba.njit(cache=True, nogil=True)
def _split_range(i0, i1, vals, frad, org, size, nb, keys, head, nxt, pts, rad, o, inv, upper,
                 r, eps, out_v, out_r, out_o, out_s):  # fmt: skip
    """:func:`_split` of fragments ``i0 .. i1 - 1``, children from row ``8 i0``; returns
    their number."""
    lim = r * r * (1 - eps)  # the uniform covering bound (GridPacking.cover)
    adaptive = frad.shape[0] > 0
    g = np.empty((3, 3, 3))
    gr = np.empty((3, 3, 3))
    m = 8 * i0
    last = -1  # the disk that covered the last child (adaptive): tried first
    for i in range(i0, i1):
        _fill27(vals[i], g)
        if adaptive:
            _fill27(frad[i], gr)
        h0, h1, h2 = 0.5 * size[i, 0], 0.5 * size[i, 1], 0.5 * size[i, 2]
        for ch in range(8):
            ex, ey, ez = ch & 1, (ch >> 1) & 1, ch >> 2
            lo, hi = np.inf, -np.inf
            for c in range(8):
                v = g[ez + (c >> 2), ey + ((c >> 1) & 1), ex + (c & 1)]
                lo = min(lo, v)
                hi = max(hi, v)
            if not (lo <= 0.0 and hi >= 0.0) or (lo == 0.0 and hi == 0.0):
                continue
            o0, o1, o2 = org[i, 0] + h0 * ex, org[i, 1] + h1 * ey, org[i, 2] + h2 * ez
            cx, cy, cz = o0 + 0.5 * h0, o1 + 0.5 * h1, o2 + 0.5 * h2
            hx, hy, hz = 0.5 * h0 * (1 + 1e-7), 0.5 * h1 * (1 + 1e-7), 0.5 * h2 * (1 + 1e-7)
            covered = False
            if adaptive:
                rlo = np.inf
                for c in range(8):
                    rlo = min(rlo, gr[ez + (c >> 2), ey + ((c >> 1) & 1), ex + (c & 1)])
                q = _covered_by_one(
                    keys, head, nxt, pts, rad, o, inv, upper, eps, cx, cy, cz, hx, hy, hz, rlo,
                    last,
                )  # fmt: skip
                covered = q >= 0
                if covered:
                    last = q
            elif nb[i, 0] == -2:
                reach = math.sqrt(lim)
                covered = _any(keys, head, nxt, pts, rad, o, inv[0], 0,
                               cx, cy, cz, hx, hy, hz, reach, r, 1 - eps, False) >= 0  # fmt: skip
            else:
                listed = _K
                for j in range(_K):
                    q = nb[i, j]
                    if q < 0:
                        listed = j
                        break
                    fx = abs(pts[q, 0] - cx) + hx
                    fy = abs(pts[q, 1] - cy) + hy
                    fz = abs(pts[q, 2] - cz) + hz
                    if fx * fx + fy * fy + fz * fz <= lim:
                        covered = True
                        break
                if not covered:
                    covered = _pairs_cover(pts, nb[i], listed, cx, cy, cz, hx, hy, hz, lim)
            if covered:
                continue
            for c in range(8):
                out_v[m, c] = g[ez + (c >> 2), ey + ((c >> 1) & 1), ex + (c & 1)]
                if adaptive:
                    out_r[m, c] = gr[ez + (c >> 2), ey + ((c >> 1) & 1), ex + (c & 1)]
            out_o[m, 0], out_o[m, 1], out_o[m, 2] = o0, o1, o2
            out_s[m, 0], out_s[m, 1], out_s[m, 2] = h0, h1, h2
            m += 1
    return m - 8 * i0


@numba.njit(cache=True, nogil=True)
def _radii_at(corners, rows, org, size, pts, lo, hi):
    out = np.empty(rows.shape[0])
    shifted = org.shape[0] > 0
    for i in range(rows.shape[0]):
        j = rows[i]
        px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
        if shifted:
            px, py, pz = px - org[j, 0], py - org[j, 1], pz - org[j, 2]
        tx = min(max(px / size[j, 0], 0.0), 1.0)
        ty = min(max(py / size[j, 1], 0.0), 1.0)
        tz = min(max(pz / size[j, 2], 0.0), 1.0)
        f = corners[j]
        x00 = f[0] + tx * (f[1] - f[0])
        x10 = f[2] + tx * (f[3] - f[2])
        x01 = f[4] + tx * (f[5] - f[4])
        x11 = f[6] + tx * (f[7] - f[6])
        y0 = x00 + ty * (x10 - x00)
        y1 = x01 + ty * (x11 - x01)
        out[i] = min(max(y0 + tz * (y1 - y0), lo), hi)
    return out


def radii_at(corners, rows, org, size, pts, lo: float, hi: float) -> np.ndarray:
    """The trilinear field ``corners[rows]`` (corner ``dx + 2 dy + 4 dz``) at points
    ``pts`` of the boxes ``org[rows]``, ``size[rows]`` (``org`` None: ``pts`` are
    box-local), clipped to ``[lo, hi]``: :func:`isojax._gapfill.trilinear`, compiled."""
    org = np.zeros((0, 3)) if org is None else org
    rows = np.asarray(rows, np.int64)
    pts = np.ascontiguousarray(pts, np.float64)
    return _radii_at(corners, rows, org, size, pts, float(lo), float(hi))


def voxel_blocks(org: np.ndarray, size: np.ndarray, b: int):
    """The voxels (corners ``org``, one size) grouped into blocks of ``b^3`` voxels:
    ``perm`` (voxels by block), ``starts`` (block ``k`` is ``perm[starts[k]:starts[k+1]]``)
    and each block's box ``lo``, ``hi`` (k, 3) around its voxels."""
    ijk = np.floor((org - org.min(axis=0)) / size[0] + 0.5).astype(np.int64) // b
    key = (ijk[:, 0] * (ijk[:, 1].max() + 1) + ijk[:, 1]) * (ijk[:, 2].max() + 1) + ijk[:, 2]
    perm = np.argsort(key, kind="stable")
    k = key[perm]
    starts = np.flatnonzero(np.concatenate([[True], k[1:] != k[:-1], [True]]))
    lo = np.minimum.reduceat(org[perm], starts[:-1], axis=0)
    hi = np.maximum.reduceat((org + size)[perm], starts[:-1], axis=0)
    return perm, starts, lo, hi


class GridPacking:
    """Accepted samples of a Poisson-disk set on a grid, uniform or adaptive.

    Radii lie in ``[r, lam r]``; they are grouped into classes ``[r 2^c, r 2^(c+1))``
    as :class:`isojax._kdpack.TreePacking` does, each class on its own grid of cells of
    edge twice its largest radius (one hash table, the class in the key). The
    samples are kept in acceptance order.
    """

    def __init__(self, r: float, eps: float, lo, hi, lam: float = 1.0):
        """Samples will lie in the box ``[lo, hi]`` (world)."""
        self.r, self.lam, self.eps = float(r), float(lam), float(eps)
        if not self.fits(r, lo, hi, lam):
            raise ValueError(
                f"the box is too large for a grid of cells of edge 2 r, or lam > {MAX_LAM:g}"
            )
        self.origin = np.asarray(lo, np.float64) - 2 * self.r
        nclass = max(1, math.ceil(math.log2(lam) - 1e-12)) if lam > 1 else 1
        self.upper = np.array(
            [self.r * (lam if c == nclass - 1 else 2.0 ** (c + 1)) for c in range(nclass)]
        )
        self.inv = 1.0 / (_EDGE * self.upper)
        self.cover = self.r * self.r * (1 - eps)  # uniform: farthest corner d^2 <= this
        self.n = 0
        self._pts = np.empty((0, 3))
        self._rad = np.empty(0)
        self._cls = np.empty(0, np.int64)
        self._nxt = np.empty(0, np.int64)
        self._keys = np.full(16, _EMPTY, np.int64)
        self._head = np.empty(16, np.int64)

    @staticmethod
    def fits(r, lo, hi, lam: float = 1.0) -> bool:
        """Whether the box's cell indices stay within the 20 bits per axis of a key,
        and the radius classes within its 3 bits."""
        ext = (np.asarray(hi, np.float64) - np.asarray(lo, np.float64)) / (_EDGE * r) + 8
        return bool(np.all(np.isfinite(ext)) and np.all(ext < _OFF) and lam <= MAX_LAM)

    @property
    def uniform(self) -> bool:
        return self.upper.shape[0] == 1 and self.lam == 1.0

    def classes(self, radii: np.ndarray) -> np.ndarray:
        c = np.floor(np.log2(np.maximum(radii / self.r, 1.0))).astype(np.int64)
        return np.minimum(c, self.upper.shape[0] - 1)

    @property
    def points(self) -> np.ndarray:
        return self._pts[: self.n]

    @points.setter
    def points(self, pts) -> None:
        """Replace the samples (fixed ones, radius r) without conflict checks."""
        pts = np.ascontiguousarray(pts, np.float64).reshape(-1, 3)
        self.n = 0
        self._reserve(pts.shape[0])
        self.n = pts.shape[0]
        self._pts[: self.n], self._rad[: self.n], self._cls[: self.n] = pts, self.r, 0
        self._rehash()

    @property
    def radii(self) -> np.ndarray:
        return self._rad[: self.n]

    @radii.setter
    def radii(self, value) -> None:
        if not np.all(np.asarray(value) == self.r) or np.shape(value) != (self.n,):
            raise ValueError("fixed samples have the radius r")

    def _state(self):
        return self._keys, self._head, self._nxt, self._pts

    def _rehash(self) -> None:
        _rehash(*self._state(), self._cls, self.n, self.origin, self.inv)

    def _reserve(self, extra: int) -> None:
        need = self.n + extra
        if need > self._pts.shape[0]:
            cap = max(need, 2 * self._pts.shape[0], 1024)
            for name, shape, dtype in (
                ("_pts", (cap, 3), np.float64),
                ("_rad", (cap,), np.float64),
                ("_cls", (cap,), np.int64),
                ("_nxt", (cap,), np.int64),
            ):
                new = np.empty(shape, dtype)
                new[: self.n] = getattr(self, name)[: self.n]
                setattr(self, name, new)
        if 2 * need > self._keys.shape[0]:  # load factor <= 1/2 (cells <= samples)
            size = 1 << max(4, (4 * need - 1).bit_length())
            self._keys = np.empty(size, np.int64)
            self._head = np.empty(size, np.int64)
            self._rehash()

    def add(self, cand: np.ndarray, crad=None, chunk=None) -> int:
        """Throw darts ``cand`` (k, 3) with radii ``crad`` (default r) in order; return
        the number accepted. Into an empty packing the first ``chunk`` darts (if given)
        go first, so that the prefilter can drop the rest that they reject."""
        cand = np.ascontiguousarray(cand, np.float64).reshape(-1, 3)
        crad = np.full(cand.shape[0], self.r) if crad is None else np.asarray(crad, np.float64)
        if not self.n and chunk and cand.shape[0] >= chunk + _PREFILTER:
            return self.add(cand[:chunk], crad[:chunk]) + self.add(cand[chunk:], crad[chunk:])
        if self.n and cand.shape[0] >= _PREFILTER:
            free = _free(
                cand, crad, *self._state(), self._rad, self.origin, self.inv, self.upper, self.eps
            )
            cand, crad = cand[free], crad[free]
        self._reserve(cand.shape[0])
        before = self.n
        self.n = _throw(
            cand, crad, self.classes(crad), *self._state(), self._rad, self._cls, self.n,
            self.origin, self.inv, self.upper, self.eps,
        )  # fmt: skip
        return self.n - before

    def _uniform_state(self):
        return (*self._state(), self.origin, float(self.inv[0]), self.cover)

    def prune(self, fr: Fragments) -> Fragments:
        """The fragments no sample covers; uniform radii also list, for each, the
        samples that may cover one of its children (for :meth:`split`)."""
        if fr.rad is not None or not self.uniform:
            frad = np.zeros((0, 8)) if fr.rad is None else fr.rad
            cov = _covered_radii(
                fr.org, fr.size, frad, self.r, *self._state(), self._rad, self.origin, self.inv,
                self.upper, self.eps,
            )  # fmt: skip
            return fr.take(~cov)
        vals, org, size, nb = _covered(fr.vals, fr.org, fr.size, *self._uniform_state())
        return Fragments(org, size, vals, None, fr.depth, nb)

    def prune_blocks(self, fr: Fragments, blocks) -> Fragments:
        """:meth:`prune` of the voxels ``fr``, testing the blocks of :func:`voxel_blocks`
        first (the same fragments are left, with the same lists: fewer tests)."""
        if fr.rad is None and self.uniform:
            vals, org, size, nb = _covered_in_blocks(
                *blocks, fr.vals, fr.org, fr.size, *self._state(), self._rad, self.origin,
                float(self.inv[0]), self.cover, self.r, self.eps,
            )  # fmt: skip
            return Fragments(org, size, vals, None, fr.depth, nb)
        cov = _covered_blocks(
            *blocks, fr.org, fr.size, fr.rad, self.r, *self._state(), self._rad, self.origin,
            self.inv, self.upper, self.eps,
        )  # fmt: skip
        return fr.take(~cov)

    def split(self, fr: Fragments) -> Fragments:
        """The children that meet the surface and no disk covers.

        Uniform radii: only the samples :meth:`prune` listed are tried (those
        accepted before it): a child that a later sample covers is kept
        (conservative, never wrong) and dropped by the next prune; fragments no
        prune has listed (``fr.nb`` None) are split on the corner test alone.
        Adaptive radii: every sample within reach.
        """
        adaptive = fr.rad is not None
        nb = fr.nb if fr.nb is not None and not adaptive else np.full((fr.n, 1), -1, np.int64)
        frad = fr.rad if adaptive else np.zeros((0, 8))
        vals, rad, org, size = _split(
            fr.vals, frad, fr.org, fr.size, nb, *self._state(), self._rad, self.origin,
            self.inv, self.upper, self.r, self.eps,
        )  # fmt: skip
        return Fragments(org, size, vals, rad if adaptive else None, fr.depth + 1)
