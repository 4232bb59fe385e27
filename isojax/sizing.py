"""Sizing fields for adaptive Poisson-disk sampling: curvature radii and gradation.

A radius field is given by its values at the corners of the surface table's
cells, ``(M, 8)`` in world units; between them it is the trilinear interpolant,
so its minimum over any sub-box of a cell is a corner value (exact), which the
gap-filling covering test relies on (docs/design.md §4).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from . import _frame
from . import _kernels as K
from ._gapfill import CORNERS
from ._jit import numba
from ._validate import check_lam, check_radius
from .surface import Isosurface

__all__ = ["curvature_radius", "radius_field"]


def radius_field(adaptive, surf: Isosurface, r_w: float, lam: float, cells) -> np.ndarray | None:
    """(M, 8) world radii at the corners of the valid cells, clipped to [r, lam r]."""
    if adaptive is None or adaptive is False:
        return None
    if adaptive is True:
        raise TypeError(
            "adaptive=True needs the volume for curvature: pass "
            "adaptive=isojax.curvature_radius(vol, surf, radius, lam), a radius array "
            "(M, 8) or a function of world points (n, 3) -> radii (normalised unit)"
        )
    if callable(adaptive):
        org = K.to_numpy(surf.origin)[cells].astype(np.float64)
        size = K.to_numpy(surf.size)[cells].astype(np.float64)
        pts = (org[:, None, :] + size[:, None, :] * CORNERS[None]).reshape(-1, 3)
        vals = np.asarray(adaptive(_frame.to_world(_frame.of(surf), pts)), dtype=np.float64)
        if vals.shape not in ((pts.shape[0],), (pts.shape[0], 1)):
            raise ValueError(
                f"the radius function returned shape {vals.shape} for {pts.shape[0]} points; "
                "it must return one radius per point"
            )
        vals = vals.reshape(-1, 8)
    else:
        vals = np.asarray(adaptive, dtype=np.float64)
        if vals.shape != (surf.num_cells, 8):
            raise ValueError(
                f"a radius array must have shape (M, 8) = ({surf.num_cells}, 8), one value per "
                f"corner of each cell of the surface table; got {vals.shape}"
            )
        if cells.size != vals.shape[0]:  # else every cell is valid: cells == arange(M)
            vals = vals[cells]
    out, bad = _scaled(vals, float(surf.scale), float(r_w), float(lam * r_w))
    if bad == 1:
        raise ValueError("the radius field has NaN or infinite values on the surface's cells")
    if bad == 2:
        raise ValueError("the radius field must be positive")
    return out


@numba.njit(cache=True, nogil=True, parallel=True)
def _scaled(vals, scale, lo, hi):
    """``clip(vals * scale, lo, hi)`` in one pass, and 1 if a value is not finite, else
    2 if one is not positive, else 0."""
    out = np.empty(vals.shape)
    n = vals.shape[0]
    nchunk = min(n, 64)
    flags = np.zeros(max(nchunk, 1), np.int64)
    for t in numba.prange(nchunk):
        for i in range(t * n // nchunk, (t + 1) * n // nchunk):
            for c in range(vals.shape[1]):
                v = vals[i, c]
                if not np.isfinite(v):
                    flags[t] = 1
                elif v <= 0 and flags[t] == 0:
                    flags[t] = 2
                out[i, c] = min(max(v * scale, lo), hi)
    bad = 0
    for t in range(flags.shape[0]):
        if flags[t] == 1:
            return out, 1
        bad = max(bad, flags[t])
    return out, bad


def _vertex_curvature(vol, surf: Isosurface):
    """Max |principal curvature| (world units) at the unique grid vertices of the cells.

    Returns ``kappa`` (V,), ``ok`` (V,) (nonzero gradient), ``inv`` (M * 8,)
    mapping each cell corner to its vertex, and the vertices' sorted linear grid indices (V,).
    """
    values = np.asarray(vol.values)
    sp = np.asarray(vol.spacing, np.float64)
    shape = np.array(values.shape)
    org = K.to_numpy(surf.origin).astype(np.float64)
    ijk0 = np.rint((org - np.asarray(vol.origin, np.float64)) / sp).astype(np.int64)
    ijk = (ijk0[:, None, :] + CORNERS[None].astype(np.int64)).reshape(-1, 3)
    if np.any(ijk < 0) or np.any(ijk >= shape):
        raise ValueError("the surface table does not belong to this volume (cells outside it)")
    lin = np.ravel_multi_index(ijk.T, values.shape)
    # the unique vertices by marking them on the grid (one byte per voxel): np.unique
    # sorts all M * 8 corners (1.4 s for the pelvis's 5 M, against 0.4 s)
    mark = np.zeros(values.size, np.bool_)
    mark[lin] = True
    uniq = np.flatnonzero(mark)
    del mark
    inv = np.searchsorted(uniq, lin)
    values = values.view(np.ndarray)  # a memmap or other subclass: the same buffer
    if not values.dtype.isnative or values.dtype.kind not in "iuf":
        values = values.astype(np.float64)  # numba reads native ints and floats
    kappa, ok = _curvature_at(values, uniq, sp)
    return kappa, ok, inv, uniq


@numba.njit(cache=True, nogil=True, parallel=True)
def _curvature_at(values, lin, sp):
    """``kappa``, ``ok`` at grid vertices ``lin``: central differences, clamped at the
    border; the largest |eigenvalue| of ``P H P / |g|`` (its eigenvalues are 0 and two
    whose sum ``t`` and sum of squares ``f`` are its trace and squared norm, so the
    largest is ``(|t| + sqrt(2 f - t^2)) / 2``)."""
    nx, ny, nz = values.shape
    kappa = np.zeros(lin.size)
    ok = np.zeros(lin.size, np.bool_)
    for m in numba.prange(lin.size):
        x, y, z = lin[m] // (ny * nz), (lin[m] // nz) % ny, lin[m] % nz
        # the stencil's rows, columns and layers (-1, 0, +1), clamped at the border
        i = (max(x - 1, 0), x, min(x + 1, nx - 1))
        j = (max(y - 1, 0), y, min(y + 1, ny - 1))
        k = (max(z - 1, 0), z, min(z + 1, nz - 1))
        f = np.empty((3, 3, 3))
        for a in range(3):
            for b in range(3):
                for c in range(3):
                    f[a, b, c] = values[i[a], j[b], k[c]]
        g = np.array([f[2, 1, 1] - f[0, 1, 1], f[1, 2, 1] - f[1, 0, 1], f[1, 1, 2] - f[1, 1, 0]])
        g /= 2 * sp
        h = np.empty((3, 3))
        h[0, 0] = (f[2, 1, 1] - 2 * f[1, 1, 1] + f[0, 1, 1]) / sp[0] ** 2
        h[1, 1] = (f[1, 2, 1] - 2 * f[1, 1, 1] + f[1, 0, 1]) / sp[1] ** 2
        h[2, 2] = (f[1, 1, 2] - 2 * f[1, 1, 1] + f[1, 1, 0]) / sp[2] ** 2
        h[0, 1] = h[1, 0] = (f[2, 2, 1] - f[2, 0, 1] - f[0, 2, 1] + f[0, 0, 1]) / (
            4 * sp[0] * sp[1]
        )
        h[0, 2] = h[2, 0] = (f[2, 1, 2] - f[2, 1, 0] - f[0, 1, 2] + f[0, 1, 0]) / (
            4 * sp[0] * sp[2]
        )
        h[1, 2] = h[2, 1] = (f[1, 2, 2] - f[1, 2, 0] - f[1, 0, 2] + f[1, 0, 0]) / (
            4 * sp[1] * sp[2]
        )
        gn = np.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2)
        if gn > 0:
            n = g / gn
            proj = np.eye(3) - np.outer(n, n)
            q = proj @ h @ proj
            t = q[0, 0] + q[1, 1] + q[2, 2]
            fro = (q * q).sum()
            kappa[m] = 0.5 * (abs(t) + np.sqrt(max(0.0, 2.0 * fro - t * t))) / gn
            ok[m] = True
    return kappa, ok


def curvature_radius(
    vol,
    surf: Isosurface,
    radius: float,
    lam: float = 8.0,
    *,
    quantile: float = 0.95,
    grade: float | None = None,
) -> np.ndarray:
    """Curvature-driven radius field for adaptive sampling, (M, 8) in the normalised unit.

    At each grid vertex of the surface's cells the maximal principal curvature
    ``kappa`` of the level set through it is computed from central differences
    of the volume (gradient ``g`` and Hessian ``H``: the eigenvalues of
    ``P H P / |g|`` with ``P = I - n n^T``). The radius is ``r * kappa_q / kappa``
    clipped to ``[r, lam r]``, where ``kappa_q`` is the ``quantile`` of
    ``kappa`` over those vertices: the most curved ``1 - quantile`` get ``r``,
    flatter parts up to ``lam r``. Pass it as ``poisson_disk(..., adaptive=...)``.

    ``grade`` (optional, > 0) limits how fast the radius may grow: the field is
    lowered to the largest one with ``r(x) <= r(y) + grade * |x - y|`` between
    neighbouring grid vertices (a size-field gradation, as in mesh generation).
    Curvature from noisy CT changes abruptly; a graded field keeps neighbouring
    disks of similar size, which is what keeps the restricted Delaunay
    triangles' angles away from 0 (e.g. ``grade=0.2``).

    >>> import isojax
    >>> vol = isojax.examples.torus(32)
    >>> surf = isojax.isosurface(vol, 0.0)
    >>> field = isojax.curvature_radius(vol, surf, 0.05, 4.0)
    >>> field.shape == (surf.num_cells, 8), bool((field >= 0.05 - 1e-9).all())
    (True, True)
    """
    r, lam = check_radius(radius), check_lam(lam)
    if not 0 < quantile <= 1:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    kappa, ok, inv, uniq = _vertex_curvature(vol, surf)
    kappa = kappa * vol.scale  # per normalised unit
    kq = float(np.quantile(kappa[ok], quantile)) if np.any(ok) else 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        rad = np.where(kappa > 0, r * kq / kappa, lam * r)
    rad = np.clip(np.nan_to_num(rad, nan=lam * r, posinf=lam * r), r, lam * r)
    if grade is not None:
        grade = float(grade)
        if not (math.isfinite(grade) and grade > 0):
            raise ValueError(
                f"grade must be a positive number (radius growth per unit), got {grade}"
            )
        rad = _graded(rad, uniq, vol, grade)
    return rad[inv].reshape(-1, 8)


def _graded(rad, lin, vol, grade):
    """Lower ``rad`` (at grid vertices ``lin``, sorted) until ``r_i <= r_j + grade d_ij``
    for every pair of 26-neighbours in the set (d in the normalised unit): the largest
    such field below ``rad`` (a shortest-path problem; Gauss-Seidel sweeps, forward and
    backward, in numba, until nothing changes)."""
    shape = np.asarray(vol.values.shape, np.int64)
    sp = np.asarray(vol.spacing, np.float64) / vol.scale
    offsets = np.array([d for d in itertools.product((-1, 0, 1), repeat=3) if any(d)], np.int64)
    steps = grade * np.linalg.norm(offsets * sp, axis=1)
    src, dst, step = _neighbour_pairs(np.asarray(lin, np.int64), shape, offsets, steps)
    return _relax(np.array(rad, np.float64), src, dst, step)


@numba.njit(cache=True, nogil=True)
def _neighbour_pairs(lin, shape, offsets, steps):
    """Pairs ``(i, j)`` of grid vertices in ``lin`` (sorted linear indices) that are
    26-neighbours, ordered by ``i`` then offset, with the step of their offset. For one
    offset the neighbour's index grows with ``i``: one forward pointer per offset."""
    n, m = lin.size, offsets.shape[0]
    delta = (offsets[:, 0] * shape[1] + offsets[:, 1]) * shape[2] + offsets[:, 2]
    at = np.zeros(m, np.int64)
    src = np.empty(n * m, np.int64)
    dst = np.empty(n * m, np.int64)
    step = np.empty(n * m)
    k = 0
    for i in range(n):
        x = lin[i] // (shape[1] * shape[2])
        y = (lin[i] // shape[2]) % shape[1]
        z = lin[i] % shape[2]
        for o in range(m):
            q = lin[i] + delta[o]
            while at[o] < n and lin[at[o]] < q:
                at[o] += 1
            qx, qy, qz = x + offsets[o, 0], y + offsets[o, 1], z + offsets[o, 2]
            if qx < 0 or qy < 0 or qz < 0 or qx >= shape[0] or qy >= shape[1] or qz >= shape[2]:
                continue
            if at[o] < n and lin[at[o]] == q:
                src[k], dst[k], step[k] = i, at[o], steps[o]
                k += 1
    return src[:k], dst[:k], step[:k]


@numba.njit(cache=True, nogil=True)
def _relax(rad, src, dst, step):
    n = src.size
    changed = True
    while changed:
        changed = False
        for k in range(n):  # forward
            v = rad[dst[k]] + step[k]
            if v < rad[src[k]]:
                rad[src[k]] = v
                changed = True
        for k in range(n - 1, -1, -1):  # backward
            v = rad[dst[k]] + step[k]
            if v < rad[src[k]]:
                rad[src[k]] = v
                changed = True
    return rad


# ----------------------------------------------------------------------------- public API
