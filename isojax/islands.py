"""Removing islands and cavities below a size before meshing (noisy scans, docs/design.md §7).

The exact topology of a CT at a threshold can mean thousands of tiny components. The
mesh of :func:`isojax.restricted_delaunay` reproduces them (it is exact by default);
:func:`remove_small_parts` gives a cleaned volume whose mesh is exact *for that volume*.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage

from .volume import Volume

__all__ = ["remove_small_parts", "RemovedParts"]


class RemovedParts(NamedTuple):
    """What :func:`remove_small_parts` took out (counts of connected parts and voxels)."""

    islands: int
    cavities: int
    voxels: int


def remove_small_parts(vol: Volume, level, min_size: int, *, inside: str | None = None):
    """Drop the islands and cavities of fewer than ``min_size`` voxels.

    The inside (``F < level`` for ``inside="below"``, ``F > level`` for ``"above"``) and
    the outside of the level are labelled by :func:`scipy.ndimage.label` (face
    connectivity, 6 neighbours). Every inside part and every outside part that does not
    touch the volume's border (a cavity) with fewer than ``min_size`` voxels has its
    values mirrored across the level (``v -> 2 level - v``), so it joins what surrounds
    it and its surface disappears; other values are unchanged. The background (outside
    parts on the border) is never removed.

    Parameters
    ----------
    vol : Volume
    level : float
    min_size : int
        Parts of fewer voxels than this are removed (``min_size <= 1`` removes nothing).
    inside : {"below", "above"}, optional
        Which side is the solid; default :func:`isojax.inside_of`.

    Returns
    -------
    (Volume, RemovedParts)
        The cleaned volume (same spacing and origin; integer data stays integer when the
        mirrored values fit its type, else float32) and the counts removed.

    >>> import numpy as np, isojax
    >>> v = np.zeros((12, 12, 12), np.int16); v[2:8, 2:8, 2:8] = 100; v[10, 10, 10] = 100
    >>> clean, info = isojax.remove_small_parts(isojax.Volume(v), 50.5, 8, inside="above")
    >>> info.islands, int(clean.values[10, 10, 10]) < 50.5
    (1, True)
    """
    from .delaunay import _sign, inside_of

    if not isinstance(vol, Volume):
        raise TypeError(f"expected an isojax.Volume, got {type(vol).__name__}")
    c = float(level)
    if not np.isfinite(c):
        raise ValueError(f"level must be finite, got {level!r}")
    if isinstance(min_size, bool) or not isinstance(min_size, int | np.integer):
        raise TypeError(f"min_size must be an integer number of voxels, got {min_size!r}")
    if min_size < 0:
        raise ValueError(f"min_size must be >= 0, got {min_size}")
    inside = inside_of(vol, c) if inside is None else inside
    sign = _sign(inside)  # +1: below is inside
    values = np.asarray(vol.values)
    solid = values < c if sign > 0 else values > c
    drop = np.zeros(values.shape, bool)
    counts = []
    for mask, is_solid in ((solid, True), (~solid, False)):
        lab, n = ndimage.label(mask)
        if n == 0:
            counts.append(0)
            continue
        size = np.bincount(lab.ravel(), minlength=n + 1)
        small = size < int(min_size)
        small[0] = False
        if not is_solid:  # the background touches the border: keep it
            border = np.unique(
                np.concatenate(
                    [np.ravel(x) for x in (lab[0], lab[-1], lab[:, 0], lab[:, -1])]
                    + [np.ravel(lab[:, :, 0]), np.ravel(lab[:, :, -1])]
                )
            )
            small[border] = False
        counts.append(int(small.sum()))
        drop |= small[lab]
    out = values
    if drop.any():
        mirrored = 2.0 * c - values[drop].astype(np.float64)
        dtype = values.dtype
        if np.issubdtype(dtype, np.integer):
            info = np.iinfo(dtype)
            fits = np.all(mirrored >= info.min) and np.all(mirrored <= info.max)
            whole = np.all(mirrored == np.round(mirrored))
            if not (fits and whole):
                dtype = np.dtype(np.float32)
        out = values.astype(dtype, copy=True)
        out[drop] = mirrored.astype(dtype)
        # a cavity voxel exactly at the level mirrors to the level: move it into the solid
        at = drop & (out == c)
        if at.any():
            out = out.astype(np.float32) if np.issubdtype(out.dtype, np.integer) else out
            out[at] = np.nextafter(out.dtype.type(c), out.dtype.type(c - sign))
    cleaned = Volume(out, spacing=vol.spacing, origin=vol.origin, direction=vol.direction)
    return cleaned, RemovedParts(counts[0], counts[1], int(drop.sum()))
