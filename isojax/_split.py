"""Compiled fragment splitting for uniform Poisson-disk gap filling (numba).

The numpy version (:func:`isojax._gapfill.split` with a covering test) builds
several temporaries per child; this loop does the same arithmetic in the same
order, one child at a time, so that both give identical fragments.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def split_uniform(vals, org, size, nb, ext, lim):
    """Children of every fragment that meet the surface and no listed disk covers.

    vals (F, 8) corner values minus the level, org / size (F, 3) boxes, nb (F, k)
    sample indices into ``ext`` (-1: the last row, a point at infinity), ``lim``
    the squared radius (with its margin). Returns the children's vals, org,
    size, nb and the parent index of each.
    """
    f = vals.shape[0]
    k = nb.shape[1]
    out_v = np.empty((8 * f, 8))
    out_o = np.empty((8 * f, 3))
    out_s = np.empty((8 * f, 3))
    out_n = np.empty((8 * f, k), np.int64)
    out_p = np.empty(8 * f, np.int64)
    g = np.empty((3, 3, 3))
    m = 0
    for i in range(f):
        for c in range(8):
            g[2 * (c >> 2), 2 * ((c >> 1) & 1), 2 * (c & 1)] = vals[i, c]
        for y in (0, 2):
            for x in (0, 2):
                g[1, y, x] = 0.5 * (g[0, y, x] + g[2, y, x])
        for z in range(3):
            for x in (0, 2):
                g[z, 1, x] = 0.5 * (g[z, 0, x] + g[z, 2, x])
        for z in range(3):
            for y in range(3):
                g[z, y, 1] = 0.5 * (g[z, y, 0] + g[z, y, 2])
        for ch in range(8):
            ex, ey, ez = ch & 1, (ch >> 1) & 1, ch >> 2
            lo, hi = np.inf, -np.inf
            for c in range(8):
                v = g[ez + (c >> 2), ey + ((c >> 1) & 1), ex + (c & 1)]
                lo = min(lo, v)
                hi = max(hi, v)
            if not (lo <= 0.0 and hi >= 0.0) or (lo == 0.0 and hi == 0.0):
                continue
            covered = False
            for j in range(k):
                q = nb[i, j]
                if q < 0:
                    q = ext.shape[0] - 1
                d2 = 0.0
                for a in range(3):
                    h = 0.5 * size[i, a]
                    e = (ex, ey, ez)[a]
                    lo_a = org[i, a] + h * e
                    far = abs(ext[q, a] - (lo_a + 0.5 * h)) + 0.5 * h * (1 + 1e-7)
                    d2 += far * far
                if d2 <= lim:
                    covered = True
                    break
            if covered:
                continue
            for c in range(8):
                out_v[m, c] = g[ez + (c >> 2), ey + ((c >> 1) & 1), ex + (c & 1)]
            for a in range(3):
                h = 0.5 * size[i, a]
                out_s[m, a] = h
                out_o[m, a] = org[i, a] + h * (ex, ey, ez)[a]
            for j in range(k):
                out_n[m, j] = nb[i, j]
            out_p[m] = i
            m += 1
    return out_v[:m], out_o[:m], out_s[:m], out_n[:m], out_p[:m]
