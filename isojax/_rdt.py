"""Compiled restricted-Delaunay facet search (numba), see :mod:`isojax.delaunay`.

Samples are relabelled so that the index is the rank: a facet is found once, from
its lowest-ranked vertex ``a``. All arithmetic is float64.
"""

from __future__ import annotations

import numpy as np

from ._jit import numba


@numba.njit(cache=True, nogil=True)
def _find(keys, key):
    i = np.searchsorted(keys, key)
    if i < keys.shape[0] and keys[i] == key:
        return i
    return -1


@numba.njit(cache=True, nogil=True)
def _cubic(f, u0, v0, w0, du, dv, dw):
    """Coefficients of the trilinear ``f`` (8 corner values) along ``(u0 + s du, ...)``."""
    c0 = f[0]
    cu = f[1] - f[0]
    cv = f[2] - f[0]
    cw = f[4] - f[0]
    cuv = f[3] - f[2] - f[1] + f[0]
    cuw = f[5] - f[4] - f[1] + f[0]
    cvw = f[6] - f[4] - f[2] + f[0]
    cuvw = f[7] - f[6] - f[5] + f[4] - f[3] + f[2] + f[1] - f[0]
    uv0, uv1, uv2 = u0 * v0, u0 * dv + du * v0, du * dv
    uw0, uw1, uw2 = u0 * w0, u0 * dw + du * w0, du * dw
    vw0, vw1, vw2 = v0 * w0, v0 * dw + dv * w0, dv * dw
    p0 = c0 + cu * u0 + cv * v0 + cw * w0 + cuv * uv0 + cuw * uw0 + cvw * vw0 + cuvw * uv0 * w0
    p1 = (
        cu * du
        + cv * dv
        + cw * dw
        + cuv * uv1
        + cuw * uw1
        + cvw * vw1
        + cuvw * (uv0 * dw + uv1 * w0)
    )
    p2 = cuv * uv2 + cuw * uw2 + cvw * vw2 + cuvw * (uv1 * dw + uv2 * w0)
    p3 = cuvw * uv2 * dw
    return p0, p1, p2, p3


@numba.njit(cache=True, nogil=True)
def _poly(p0, p1, p2, p3, s):
    return p0 + s * (p1 + s * (p2 + s * p3))


@numba.njit(cache=True, nogil=True)
def roots01(a, b, c, out, m):
    """Append the roots in (0, 1) of ``a t^2 + b t + c`` to ``out[m:]``, sorted and distinct
    (a double root is left out); returns the new count."""
    if a != 0.0:
        disc = b * b - 4.0 * a * c
        if disc > 0.0:
            sq = np.sqrt(disc)
            q = -0.5 * (b + sq) if b >= 0.0 else -0.5 * (b - sq)
            r1 = q / a
            r2 = c / q if q != 0.0 else r1
            if r1 > r2:
                r1, r2 = r2, r1
            if 0.0 < r1 < 1.0:
                out[m] = r1
                m += 1
            if 0.0 < r2 < 1.0 and r2 != r1:
                out[m] = r2
                m += 1
    elif b != 0.0:
        r1 = -c / b
        if 0.0 < r1 < 1.0:
            out[m] = r1
            m += 1
    return m


@numba.njit(cache=True, nogil=True)
def _knots(p0, p1, p2, p3, knots):
    """``{0, critical points in (0, 1), 1}`` of the cubic, sorted; returns their count."""
    knots[0] = 0.0
    m = roots01(3.0 * p3, 2.0 * p2, p1, knots, 1)
    knots[m] = 1.0
    return m + 1


@numba.njit(cache=True, nogil=True)
def _first_root(p0, p1, p2, p3):
    """Smallest root of the cubic in [0, 1], or -1 if none (exact sign analysis).

    The cubic is monotone between its critical points, so it has a root in
    ``[0, 1]`` iff its sign changes (or vanishes) between consecutive points of
    ``{0, critical points in (0, 1), 1}``; the root is then refined by bisection.
    """
    knots = np.empty(4)
    m = _knots(p0, p1, p2, p3, knots)
    lo = knots[0]
    flo = _poly(p0, p1, p2, p3, lo)
    if flo == 0.0:
        return lo
    for i in range(1, m):
        hi = knots[i]
        fhi = _poly(p0, p1, p2, p3, hi)
        if fhi == 0.0:
            return hi
        if (flo < 0.0) != (fhi < 0.0):
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                fm = _poly(p0, p1, p2, p3, mid)
                if fm == 0.0 or mid == lo or mid == hi:
                    return mid
                if (fm < 0.0) == (flo < 0.0):
                    lo, flo = mid, fm
                else:
                    hi = mid
            return 0.5 * (lo + hi)
        lo, flo = hi, fhi
    return -1.0


@numba.njit(cache=True, nogil=True)
def _dda_axis(tmax):
    """The axis whose voxel boundary the DDA walk crosses next."""
    k = 0
    if tmax[1] < tmax[k]:
        k = 1
    if tmax[2] < tmax[k]:
        k = 2
    return k


@numba.njit(cache=True, nogil=True)
def _cell_row(keys, dims, i, j, l):
    """Table row of voxel ``(i, j, l)``, or -1 (outside the grid, or not a boundary cell)."""
    if 0 <= i < dims[0] and 0 <= j < dims[1] and 0 <= l < dims[2]:
        return _find(keys, i + dims[0] * (j + dims[1] * l))
    return -1


@numba.njit(cache=True, nogil=True)
def _dda_start(p0, p1, org0, h, g0, d, cell, step, tmax, tdel):
    """Set up a 3-D DDA walk of the voxels along ``p0 -> p1`` (Amanatides-Woo): the
    start in grid units ``g0``, direction ``d``, first voxel, steps and crossing times."""
    for k in range(3):
        g0[k] = (p0[k] - org0[k]) / h[k]
        d[k] = (p1[k] - org0[k]) / h[k] - g0[k]
        cell[k] = np.int64(np.floor(g0[k]))
        if d[k] > 0.0:
            step[k] = 1
            tmax[k] = (cell[k] + 1 - g0[k]) / d[k]
            tdel[k] = 1.0 / d[k]
        elif d[k] < 0.0:
            step[k] = -1
            tmax[k] = (cell[k] - g0[k]) / d[k]
            tdel[k] = -1.0 / d[k]
        else:
            step[k] = 0
            tmax[k] = np.inf
            tdel[k] = np.inf


@numba.njit(cache=True, nogil=True)
def _crossing(p0, p1, keys, corners, org0, h, dims, out):
    """First point of the segment ``p0 -> p1`` on the surface; its gradient in ``out``.

    Walks the voxels the segment passes (3-D DDA); in each boundary cell the
    field along the segment is a cubic. Returns True and writes
    ``out = (x, grad F(x))`` (6 numbers) when there is a crossing.
    """
    g0 = np.empty(3)
    d = np.empty(3)
    cell = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    tmax = np.empty(3)
    tdel = np.empty(3)
    _dda_start(p0, p1, org0, h, g0, d, cell, step, tmax, tdel)
    s = 0.0
    for _ in range(1 << 20):
        k = _dda_axis(tmax)
        s1 = min(tmax[k], 1.0)
        if s1 > s:
            i, j, l = cell[0], cell[1], cell[2]
            row = _cell_row(keys, dims, i, j, l)
            if row >= 0:
                f = corners[row]
                u0 = g0[0] + s * d[0] - i
                v0 = g0[1] + s * d[1] - j
                w0 = g0[2] + s * d[2] - l
                ds = s1 - s
                q0, q1, q2, q3 = _cubic(f, u0, v0, w0, d[0] * ds, d[1] * ds, d[2] * ds)
                root = _first_root(q0, q1, q2, q3)
                if root >= 0.0:
                    u = u0 + root * d[0] * ds
                    v = v0 + root * d[1] * ds
                    w = w0 + root * d[2] * ds
                    for m in range(3):
                        out[m] = p0[m] + (s + root * ds) * (p1[m] - p0[m])
                    # gradient of the trilinear interpolant, world units
                    fx0 = (f[1] - f[0]) * (1 - v) + (f[3] - f[2]) * v
                    fx1 = (f[5] - f[4]) * (1 - v) + (f[7] - f[6]) * v
                    fy0 = (f[2] - f[0]) * (1 - u) + (f[3] - f[1]) * u
                    fy1 = (f[6] - f[4]) * (1 - u) + (f[7] - f[5]) * u
                    f00 = f[0] + (f[1] - f[0]) * u
                    f10 = f[2] + (f[3] - f[2]) * u
                    f01 = f[4] + (f[5] - f[4]) * u
                    f11 = f[6] + (f[7] - f[6]) * u
                    out[3] = (fx0 * (1 - w) + fx1 * w) / h[0]
                    out[4] = (fy0 * (1 - w) + fy1 * w) / h[1]
                    out[5] = ((f01 - f00) * (1 - v) + (f11 - f10) * v) / h[2]
                    return True
            s = s1
        if s1 >= 1.0:
            return False
        cell[k] += step[k]
        tmax[k] += tdel[k]
    return False


@numba.njit(cache=True, nogil=True)
def count_crossings(p0, p1, pa, keys, corners, org0, h, dims, far, locate):
    """Number of crossings of the surface along ``p0 -> p1`` (a tangency counts twice).

    The same voxel walk as :func:`_crossing`; in each boundary cell the field is a cubic,
    monotone between its critical points, so its roots are the sign changes between
    consecutive knots. With ``locate``, each root is found by bisection and ``far[:3]``
    is the crossing farthest from ``pa``, ``far[3]`` that distance (-1 without one).
    """
    g0 = np.empty(3)
    d = np.empty(3)
    cell = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    tmax = np.empty(3)
    tdel = np.empty(3)
    knots = np.empty(4)
    far[3] = -1.0
    _dda_start(p0, p1, org0, h, g0, d, cell, step, tmax, tdel)
    count = 0
    s = 0.0
    for _ in range(1 << 20):
        k = _dda_axis(tmax)
        s1 = min(tmax[k], 1.0)
        if s1 > s:
            i, j, l = cell[0], cell[1], cell[2]
            row = _cell_row(keys, dims, i, j, l)
            if row >= 0:
                f = corners[row]
                ds = s1 - s
                q0, q1, q2, q3 = _cubic(
                    f,
                    g0[0] + s * d[0] - i,
                    g0[1] + s * d[1] - j,
                    g0[2] + s * d[2] - l,
                    d[0] * ds,
                    d[1] * ds,
                    d[2] * ds,
                )
                m = _knots(q0, q1, q2, q3, knots)
                lo = knots[0]
                flo = _poly(q0, q1, q2, q3, lo)
                for kk in range(1, m):
                    hi = knots[kk]
                    fhi = _poly(q0, q1, q2, q3, hi)
                    if (flo < 0.0) != (fhi < 0.0):
                        count += 1
                        if not locate:
                            lo, flo = hi, fhi
                            continue
                        a_, b_, fa = lo, hi, flo
                        for _it in range(60):
                            mid = 0.5 * (a_ + b_)
                            fm = _poly(q0, q1, q2, q3, mid)
                            if mid == a_ or mid == b_:
                                break
                            if (fm < 0.0) == (fa < 0.0):
                                a_, fa = mid, fm
                            else:
                                b_ = mid
                        t = s + 0.5 * (a_ + b_) * ds
                        dist = 0.0
                        for mm in range(3):
                            x = p0[mm] + t * (p1[mm] - p0[mm])
                            dist += (x - pa[mm]) ** 2
                        dist = np.sqrt(dist)
                        if dist > far[3]:
                            far[3] = dist
                            for mm in range(3):
                                far[mm] = p0[mm] + t * (p1[mm] - p0[mm])
                    lo, flo = hi, fhi
            s = s1
        if s1 >= 1.0:
            break
        cell[k] += step[k]
        tmax[k] += tdel[k]
    return count


@numba.njit(cache=True, nogil=True, parallel=True)
def facets(pts, rho, ptr, nbr, keys, corners, org0, h, dims, sign, cap, tol, a0, a1):
    """Restricted-Delaunay facets found from each sample (index = rank).

    For sample ``a`` with neighbours ``nbr[ptr[a]:ptr[a+1]]`` (all samples within
    ``2 rho[a]``), every triple ``a < b < c`` of them whose circumradius is at
    most ``rho[a]`` spans a line ``C + t n`` of points equidistant from the three.
    The points of it nearer to ``a, b, c`` than to any other neighbour form an
    interval (each neighbour ``q`` cuts it by a linear inequality in ``t``);
    restricted to ``|t| <= sqrt(rho^2 - R^2)`` this is the part of the dual
    Voronoi edge within ``rho`` of its samples. The facet is written iff the surface
    crosses it, with ``odd`` set iff it crosses an odd number of times (the facets
    of the mesh, see :mod:`isojax.delaunay`); it is oriented so that its normal has
    the sign ``sign`` against the gradient at the first crossing.

    Cocircular ties (``q`` on the triple's circumcircle, in its plane) are broken
    by symbolic perturbation: the lowest-ranked of the four is lifted, which keeps
    the two triangles on the diagonal that avoids it.

    Samples ``a0 <= a < a1`` are processed. Returns ``(out (m, cap, 3), count (m,),
    crossings (m, cap, 3), segments (m, cap, 6), odd (m, cap))`` for ``m = a1 - a0``: the
    segments are the ends of each facet's dual Voronoi edge within ``rho`` (refinement
    counts all of its crossings); ``count`` may exceed ``cap`` (then only ``cap`` facets
    were written).
    """
    m = a1 - a0
    out = np.full((m, cap, 3), -1, np.int64)
    xs = np.zeros((m, cap, 3))
    segs = np.zeros((m, cap, 6))
    count = np.zeros(m, np.int64)
    odd = np.zeros((m, cap), np.bool_)
    for ia in numba.prange(m):
        a = a0 + ia
        lo_n, hi_n = ptr[a], ptr[a + 1]
        ra = rho[a]
        lim = 4.0 * ra * ra
        pa = pts[a]
        seg0 = np.empty(3)
        seg1 = np.empty(3)
        hit = np.empty(6)
        spare = np.empty(4)
        for jb in range(lo_n, hi_n):
            b = nbr[jb]
            if b <= a:
                continue
            eb0 = pts[b, 0] - pa[0]
            eb1 = pts[b, 1] - pa[1]
            eb2 = pts[b, 2] - pa[2]
            lb = eb0 * eb0 + eb1 * eb1 + eb2 * eb2
            for jc in range(lo_n, hi_n):
                c = nbr[jc]
                if c <= b:
                    continue
                dbc0 = pts[c, 0] - pts[b, 0]
                dbc1 = pts[c, 1] - pts[b, 1]
                dbc2 = pts[c, 2] - pts[b, 2]
                if dbc0 * dbc0 + dbc1 * dbc1 + dbc2 * dbc2 > lim:
                    continue
                ec0 = pts[c, 0] - pa[0]
                ec1 = pts[c, 1] - pa[1]
                ec2 = pts[c, 2] - pa[2]
                lc = ec0 * ec0 + ec1 * ec1 + ec2 * ec2
                n0 = eb1 * ec2 - eb2 * ec1
                n1 = eb2 * ec0 - eb0 * ec2
                n2 = eb0 * ec1 - eb1 * ec0
                nn = n0 * n0 + n1 * n1 + n2 * n2
                if nn <= 1e-24 * lb * lc:
                    continue  # collinear
                # circumcentre: a + (lb (ec x n) + lc (n x eb)) / (2 |n|^2)
                x0 = (lb * (ec1 * n2 - ec2 * n1) + lc * (n1 * eb2 - n2 * eb1)) / (2.0 * nn)
                x1 = (lb * (ec2 * n0 - ec0 * n2) + lc * (n2 * eb0 - n0 * eb2)) / (2.0 * nn)
                x2 = (lb * (ec0 * n1 - ec1 * n0) + lc * (n0 * eb1 - n1 * eb0)) / (2.0 * nn)
                r2 = x0 * x0 + x1 * x1 + x2 * x2
                if r2 > ra * ra:
                    continue
                cx0, cx1, cx2 = pa[0] + x0, pa[1] + x1, pa[2] + x2
                inv = 1.0 / np.sqrt(nn)
                u0, u1, u2 = n0 * inv, n1 * inv, n2 * inv
                tm = np.sqrt(ra * ra - r2)
                tlo, thi = -tm, tm
                empty = False
                for jq in range(lo_n, hi_n):
                    q = nbr[jq]
                    if q == b or q == c:
                        continue
                    d0 = cx0 - pts[q, 0]
                    d1 = cx1 - pts[q, 1]
                    d2 = cx2 - pts[q, 2]
                    big_a = d0 * d0 + d1 * d1 + d2 * d2 - r2
                    big_b = 2.0 * (u0 * d0 + u1 * d1 + u2 * d2)
                    if abs(big_a) <= tol * r2 and abs(big_b) * max(tm, 1e-300) <= tol * r2:
                        # q on the circumcircle: lifted lowest rank decides
                        if q < a:
                            continue
                        # exclude iff q lies on a's side of the line bc
                        w0 = pts[q, 0] - pts[b, 0]
                        w1 = pts[q, 1] - pts[b, 1]
                        w2 = pts[q, 2] - pts[b, 2]
                        sq = (dbc1 * w2 - dbc2 * w1) * n0 + (dbc2 * w0 - dbc0 * w2) * n1
                        sq += (dbc0 * w1 - dbc1 * w0) * n2
                        z0, z1, z2 = -eb0, -eb1, -eb2  # a - b
                        sa = (dbc1 * z2 - dbc2 * z1) * n0 + (dbc2 * z0 - dbc0 * z2) * n1
                        sa += (dbc0 * z1 - dbc1 * z0) * n2
                        if (sq > 0.0) == (sa > 0.0):
                            empty = True
                            break
                        continue
                    if big_b > 0.0:
                        tlo = max(tlo, -big_a / big_b)
                    elif big_b < 0.0:
                        thi = min(thi, -big_a / big_b)
                    elif big_a <= 0.0:
                        empty = True
                    if empty or tlo >= thi:
                        empty = True
                        break
                if empty:
                    continue
                seg0[0], seg0[1], seg0[2] = cx0 + tlo * u0, cx1 + tlo * u1, cx2 + tlo * u2
                seg1[0], seg1[1], seg1[2] = cx0 + thi * u0, cx1 + thi * u1, cx2 + thi * u2
                if not _crossing(seg0, seg1, keys, corners, org0, h, dims, hit):
                    continue
                k = count[ia]
                count[ia] = k + 1
                if k >= cap:
                    continue
                n_x = count_crossings(seg0, seg1, pa, keys, corners, org0, h, dims, spare, False)
                odd[ia, k] = n_x % 2 == 1
                flip = sign * (n0 * hit[3] + n1 * hit[4] + n2 * hit[5]) < 0.0
                out[ia, k, 0] = a
                out[ia, k, 1] = c if flip else b
                out[ia, k, 2] = b if flip else c
                xs[ia, k, 0] = hit[0]
                xs[ia, k, 1] = hit[1]
                xs[ia, k, 2] = hit[2]
                for m3 in range(3):
                    segs[ia, k, m3] = seg0[m3]
                    segs[ia, k, 3 + m3] = seg1[m3]
    return out, count, xs, segs, odd
