"""Gap filling: fragments (dyadic sub-boxes of voxels) and their darts.

A fragment is an axis-aligned sub-box of one boundary voxel; a sub-box of a
voxel is again a trilinear cell whose corner values are interpolated, so the
proposal kernel never needs to know which it samples (docs/design.md §4). One
gap-filling iteration throws darts into all live fragments (:func:`box_darts`,
no region table: the fragments of one iteration have one size), then splits
each into 8 (:func:`split`, or the compiled :meth:`isojax._grid.GridPacking.split`)
and keeps the children that meet the surface (exact corner test) and are not
covered by one disk.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import _pipeline as pipe

__all__ = [
    "Fragments",
    "CORNERS",
    "grid27",
    "children",
    "window",
    "split",
    "trilinear",
    "box_darts",
    "LANES",
    "SMALL_LANES",
]

LANES = 1 << 15  # proposals per kernel launch (one compiled shape)
SMALL_LANES = 1 << 12  # the batch of a small gap-filling request (a second shape)


@dataclasses.dataclass
class Fragments:
    """Dyadic sub-boxes of boundary voxels, float64, values relative to the level."""

    org: np.ndarray  # (F, 3) world
    size: np.ndarray  # (F, 3) world
    vals: np.ndarray  # (F, 8) F - c at the corners
    rad: np.ndarray | None  # (F, 8) radius field at the corners, or None
    depth: int
    nb: np.ndarray | None = None  # (F, k) samples that may cover it, -1 padded

    @property
    def n(self) -> int:
        return int(self.org.shape[0])

    def take(self, mask) -> Fragments:
        if mask.dtype == np.bool_:
            mask = np.flatnonzero(mask)  # once, not per array
        return Fragments(
            self.org[mask],
            self.size[mask],
            self.vals[mask],
            None if self.rad is None else self.rad[mask],
            self.depth,
            None if self.nb is None else self.nb[mask],
        )

    def rlo(self):
        return None if self.rad is None else self.rad.min(axis=1)


def _corner_offsets() -> np.ndarray:
    """(8, 3) 0/1 offsets of corner ``dx + 2 dy + 4 dz``."""
    i = np.arange(8)
    return np.stack([i & 1, (i >> 1) & 1, (i >> 2) & 1], axis=1).astype(np.float64)


CORNERS = _corner_offsets()


def grid27(vals: np.ndarray) -> np.ndarray:
    """(F, 8) corner values -> (F, 3, 3, 3) values at the corners of the 8 half-size boxes.

    The trilinear interpolant restricted to a sub-box is trilinear with the
    interpolated corner values; at the midpoints of a 2x2x2 block those are
    averages along each axis in turn. Axes are ``[F, z, y, x]``.
    """
    f = vals.reshape(-1, 2, 2, 2)  # [F, dz, dy, dx]
    g = np.empty((f.shape[0], 3, 3, 3))
    g[:, ::2, ::2, ::2] = f
    g[:, 1, ::2, ::2] = 0.5 * (f[:, 0] + f[:, 1])
    g[:, :, 1, ::2] = 0.5 * (g[:, :, 0, ::2] + g[:, :, 2, ::2])
    g[:, :, :, 1] = 0.5 * (g[:, :, :, 0] + g[:, :, :, 2])
    return g


def children(g: np.ndarray, parent: np.ndarray, child: np.ndarray) -> np.ndarray:
    """(k, 8) corner values of children ``child`` (0..7) of ``parent`` from the 27-grids."""
    ex, ey, ez = child & 1, (child >> 1) & 1, (child >> 2) & 1
    out = np.empty((parent.size, 8))
    for k in range(8):
        dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
        out[:, k] = g[parent, ez + dz, ey + dy, ex + dx]
    return out


def window(g, op):
    """op over each 2x2x2 window of the 27-grids: (F, 3, 3, 3) -> (F, 8) by child index."""
    a = op(g[:, :, :, :-1], g[:, :, :, 1:])
    a = op(a[:, :, :-1], a[:, :, 1:])
    a = op(a[:, :-1], a[:, 1:])
    return a.reshape(-1, 8)  # [F, ez, ey, ex] -> child ex + 2 ey + 4 ez


def split(fr: Fragments, covered=None) -> Fragments:
    """The 8 children of every fragment that meet the surface (exact corner test).

    ``covered(org, size) -> mask``, if given, drops covered children before their
    corner values are gathered: the reference for the compiled
    :meth:`isojax._grid.GridPacking.split`.
    """
    g = grid27(fr.vals)
    lo, hi = window(g, np.minimum), window(g, np.maximum)
    keep = np.flatnonzero(((lo <= 0) & (hi >= 0) & ~((lo == 0) & (hi == 0))).ravel())
    parent, child = keep >> 3, keep & 7
    half = 0.5 * fr.size[parent]
    org = fr.org[parent] + half * CORNERS[child]
    if covered is not None:
        live = ~covered(org, half)
        parent, child, half, org = parent[live], child[live], half[live], org[live]
    rad = None if fr.rad is None else children(grid27(fr.rad), parent, child)
    return Fragments(org, half, children(g, parent, child), rad, fr.depth + 1)


def trilinear(corners: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of (n, 8) corner values at local coordinates t (n, 3)."""
    t = np.clip(t, 0.0, 1.0)
    f = corners.reshape(-1, 2, 2, 2)  # [n, dz, dy, dx]
    tx, ty, tz = t[:, 0, None, None], t[:, 1, None], t[:, 2]
    fx = f[..., 0] + tx * (f[..., 1] - f[..., 0])  # [n, dz, dy]
    fy = fx[..., 0] + ty * (fx[..., 1] - fx[..., 0])  # [n, dz]
    return fy[:, 0] + tz * (fy[:, 1] - fy[:, 0])


def box_darts(fr: Fragments, bounds, weights: str, seeds, start: int, total: float):
    """About ``total`` face proposals spread over the equal-size fragments ``fr``.

    ``bounds`` (3,) are the per-chart bounds, :func:`isojax._pipeline.box_bounds` of
    the fragments' size for an exact proposal. The proposals are numbered from
    ``start`` rounded up to a multiple of the batch (skipped numbers are never
    used, so no stream is reused); a request of at most :data:`SMALL_LANES` lanes
    runs in one small batch, so that the last iterations, with few fragments, do
    not pay for a full one. Returns the code counts (3,), the accepted points
    (k, 3) float32 in their fragment's local frame, their fragment indices (k,)
    and the next unused proposal number.
    """
    rows = pipe.BoxRows.of(fr.vals, fr.size, bounds)
    batch = SMALL_LANES if total <= SMALL_LANES else LANES
    start = -(-start // batch) * batch
    lanes = max(1, -(-int(total) // batch)) * batch
    prop = pipe.Proposals(rows, seeds, batch, weights)
    pts, _, frag, counts = pipe.collect(prop, start, lanes)
    return counts, pts, frag, start + lanes
