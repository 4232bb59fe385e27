"""The boundary-cell scan of a large volume in one compiled pass (numba, all cores).

:func:`isojax.surface._scan` in numpy makes a dozen passes over the volume (0.9 s on
the 47 M-voxel CT bunny); this reads each voxel row once. Same rule, same order:
a cell is on the surface iff the float32 range of its 8 corners contains ``c`` and is
not ``[c, c]``.
"""

from __future__ import annotations

import numpy as np

from ._jit import numba


@numba.njit(cache=True, nogil=True)
def _cell_hits(values, i, j, k, c):
    lo = hi = np.float32(values[i, j, k])
    for di in range(2):
        for dj in range(2):
            for dk in range(2):
                v = np.float32(values[i + di, j + dj, k + dk])
                lo = min(lo, v)
                hi = max(hi, v)
    return lo <= c and hi >= c and not (lo == c and hi == c)


@numba.njit(cache=True, nogil=True, parallel=True)
def _scan_rows(values, c):
    nx, ny, nz = values.shape
    count = np.zeros(nx - 1, np.int64)
    for i in numba.prange(nx - 1):
        n = 0
        for j in range(ny - 1):
            for k in range(nz - 1):
                n += _cell_hits(values, i, j, k, c)
        count[i] = n
    start = np.zeros(nx, np.int64)
    start[1:] = np.cumsum(count)
    out = np.empty(start[-1], np.int64)
    for i in numba.prange(nx - 1):
        p = start[i]
        for j in range(ny - 1):
            for k in range(nz - 1):
                if _cell_hits(values, i, j, k, c):
                    out[p] = (i * (ny - 1) + j) * (nz - 1) + k
                    p += 1
    return out


def scan_cells(values: np.ndarray, c: np.float32) -> np.ndarray:
    """Flat indices (C order over cells) of the boundary cells, ascending."""
    return _scan_rows(values, np.float32(c))
