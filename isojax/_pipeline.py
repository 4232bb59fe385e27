"""The one proposal pipeline: draw -> pick -> gather -> evaluate -> accept.

Every sampler of isojax (``sample``, Poisson-disk initial darts and gap filling,
the chunked sampler) makes its proposals here (docs/design.md §3):

1. **draw** the uniforms of proposals ``start .. start + batch - 1`` from the
   counter-based streams (:func:`isojax._kernels.draw_uniforms`), so that proposal
   ``j`` depends only on the seeds and ``j``, never on the batch size;
2. **pick** a region and **gather** its row: from a region table by Walker's alias
   method (:class:`TableRows`), or a uniform box of equal-size fragments
   (:class:`BoxRows`, no table);
3. **evaluate** the chart root, the cell test and the rejection step
   (:func:`isojax._kernels.evaluate_batch`): lane codes 0 (out of cell),
   1 (rejected), 2 (accepted);
4. **accept** on the host (:func:`tally`): the accepted lanes in proposal order,
   the code counts, and the density check.

The four kernels are separate jits on purpose (see ``draw_uniforms``): fused,
XLA would recompute the hashes and gathers in every consumer. :func:`batches`
dispatches the next batch before the host reads the current one, so the
device computes while the host copies.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from typing import NamedTuple

import jax
import numpy as np

from . import _kernels as K
from ._validate import check_density_values

__all__ = ["TableRows", "BoxRows", "Proposals", "Batch", "batches", "collect", "tally", "take"]


@dataclasses.dataclass(frozen=True, eq=False)
class TableRows:
    """Rows from a region table (:class:`isojax.RegionTable`), picked by alias."""

    prob: jax.Array
    alias: jax.Array
    cols: tuple
    log2_slots: int

    @classmethod
    def of(cls, table, sharding=None) -> TableRows:
        arrays = (table.prob, table.alias, table.cols)
        if sharding is not None:
            arrays = jax.device_put(arrays, sharding)
        return cls(*arrays, table.log2_slots)

    def __call__(self, slot, coin):
        region = K.pick_regions(self.prob, self.alias, slot, coin, log2_slots=self.log2_slots)
        return K.gather_rows(self.cols, region), region


_RESIDENT = 1 << 14  # BoxRows of at least this many (padded) boxes live on the device


@dataclasses.dataclass(frozen=True, eq=False)
class BoxRows:
    """Face proposals on equal-size trilinear boxes, without a region table.

    Gap-filling fragments of one iteration all have the same size, so a box
    chosen uniformly (exactly: :func:`isojax._kernels.box_rows`) makes an exact
    proposal; the chart is chosen with exactly known probabilities (multiples of
    2**-24) and ``bounds`` makes the accepted density the same for every chart
    (:func:`box_bounds`).
    The arrays are padded to a power of 4 (at least 256 boxes): the padding
    costs no lanes (the box is drawn among the real ones), and the few shapes
    are few compiled kernels to load in a fresh process.
    """

    vals: np.ndarray | jax.Array  # (cap, 8) float32 corner values minus the level, padded
    size: np.ndarray | jax.Array  # (cap, 3) float32
    count: np.int32  # the real boxes, the rest is padding
    reject_below: np.uint32  # 2**32 mod count (kernels.lemire_threshold)
    thresholds: np.ndarray  # (2,) float32 chart thresholds
    bounds: np.ndarray  # (3,) float32 per-chart bounds

    @classmethod
    def of(cls, vals: np.ndarray, size: np.ndarray, bounds) -> BoxRows:
        n = vals.shape[0]
        cap = 1 << max(8, 2 * math.ceil(math.log2(n) / 2))  # a power of 4: few shapes
        v = np.zeros((cap, 8), np.float32)
        v[:n] = vals
        s = np.ones((cap, 3), np.float32)
        s[:n] = size
        q, _ = chart_choice(size[0])
        if cap >= _RESIDENT:
            # once on the device: a kernel call copies host arrays in on every launch
            # (650 k boxes, 41 launches: 0.5 s against 0.1 s on the CT bunny at r = 0.005)
            v, s = jax.device_put((v, s))
        # small ones stay host arrays: the kernel call moves them with the rest
        return cls(
            v,
            s,
            np.int32(n),
            np.uint32(K.lemire_threshold(n)),
            np.asarray(q, np.float32),
            np.asarray(bounds, np.float32),
        )

    def __call__(self, slot, coin):
        return K.box_rows(
            self.vals,
            self.size,
            self.count,
            self.reject_below,
            slot,
            coin,
            self.thresholds,
            self.bounds,
        )


def chart_choice(h: np.ndarray):
    """Thresholds (2,) on a 24-bit coin and the exact chart probabilities (3,).

    Charts are chosen in proportion to their face areas of a box of edges ``h``,
    rounded to multiples of 2**-24 so that each probability is known exactly.
    """
    area = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]], np.float64)
    q = np.floor(np.cumsum(area)[:2] / area.sum() * 2.0**24) * 2.0**-24
    p = np.diff(np.concatenate([[0.0], q, [1.0]]))
    return q, p


def box_bounds(h: np.ndarray, weights: str) -> np.ndarray:
    """Per-chart bounds (3,) for :class:`BoxRows` on boxes of edges ``h``: with them
    every chart has the same accepted density per unit area (the exact proposal)."""
    area = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]], np.float64)
    _, p = chart_choice(h)
    ratio = p / area
    wmax = 1.0 if weights == "continuous" else 1.0 / K._STEP_THRESHOLD
    return wmax * ratio / ratio.min() * (1 + 1e-6)


@dataclasses.dataclass(frozen=True, eq=False)
class Proposals:
    """One proposal stream: a row source, its seeds and the evaluation options."""

    rows: TableRows | BoxRows
    seeds: jax.Array
    batch: int
    weights: str
    density: Callable | None = None
    normals: bool = False
    draw: Callable = K.draw_uniforms

    def launch(self, start: int):
        """Dispatch proposals ``start .. start + batch - 1`` (device arrays, not waited for)."""
        slot, coin, xi, eta, u = self.draw(
            self.seeds,
            np.uint32(start & 0xFFFFFFFF),
            np.uint32(start >> 32),
            batch=self.batch,
        )
        row, region = self.rows(slot, coin)
        out = K.evaluate_batch(
            row,
            region,
            xi,
            eta,
            u,
            weights=self.weights,
            density=self.density,
            normals=self.normals,
        )
        return start, region, out


class Batch(NamedTuple):
    """One evaluated batch, on the host side of the pipeline."""

    start: int  # number of its first proposal
    codes: np.ndarray  # (batch,) uint8: 0 out of cell, 1 rejected, 2 accepted
    points: jax.Array  # (batch, 3) float32 (read the accepted rows with :func:`take`)
    normals: jax.Array | tuple  # (batch, 3), or () without normals
    region: jax.Array  # (batch,) int32; -1: the lane made no proposal


def _resolve(launched) -> Batch:
    start, region, (points, normals, codes, phi) = launched
    codes = K.to_numpy(codes)
    check_density_values(phi, codes)
    return Batch(start, codes, points, normals, region)


def batches(
    prop: Proposals,
    start: int = 0,
    stop: int | None = None,
    ahead: Callable[[], bool] | None = None,
) -> Iterator[Batch]:
    """Batches ``start, start + batch, ...`` (up to ``stop`` proposals, or forever).

    The next batch is dispatched before this one is handed over, unless
    ``ahead()`` says it is probably not needed (then it is dispatched on demand).
    The caller stops by leaving the loop.
    """
    pending = prop.launch(start)
    while True:
        nxt = start + prop.batch
        more = stop is None or nxt < stop
        queued = prop.launch(nxt) if more and (ahead is None or ahead()) else None
        yield _resolve(pending)
        if not more:
            return
        pending = queued if queued is not None else prop.launch(nxt)
        start = nxt


def tally(
    codes: np.ndarray,
    *,
    lanes: int | None = None,
    limit: int | None = None,
    region: np.ndarray | None = None,
):
    """Accepted lanes (in proposal order) and the code counts (3,) of one batch.

    ``lanes``: only the first ``lanes`` proposals exist (an exact proposal count).
    ``limit``: stop at the ``limit``-th accepted lane; the counts then end at the
    proposal that produced it, so they do not depend on the batch size.
    ``region``: lanes with ``region < 0`` made no proposal and are not counted.
    """
    if lanes is not None:
        codes = codes[:lanes]
    idx = np.flatnonzero(codes == 2)
    if limit is not None and idx.size >= limit:
        idx = idx[:limit]
        codes = codes[: int(idx[-1]) + 1] if limit else codes[:0]
    counted = codes if region is None else codes[region[: codes.size] >= 0]
    return idx, np.bincount(counted, minlength=3)[:3]


def take(rows, idx: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The rows ``idx`` of a device array, as numpy (into ``out`` if given)."""
    return np.take(K.to_numpy(rows), idx, axis=0, out=out)


def collect(prop: Proposals, start: int, count: int):
    """Exactly the proposals ``start .. start + count - 1``, accepted ones gathered.

    Returns the accepted points (k, 3) float32 (in the row source's frame), their
    normals (k, 3) or None, their regions (k,) int32, and the code counts (3,) of
    the proposals made (lanes past ``count``, and box lanes with region -1, are
    not counted).
    """
    pts, nrm, reg = [], [], []
    counts = np.zeros(3, np.int64)
    for b in batches(prop, start, stop=start + count):
        region = K.to_numpy(b.region)
        idx, c = tally(b.codes, lanes=min(prop.batch, start + count - b.start), region=region)
        counts += c
        pts.append(take(b.points, idx))
        reg.append(region[idx])
        if prop.normals:
            nrm.append(take(b.normals, idx))
    return (
        np.concatenate(pts),
        np.concatenate(nrm) if prop.normals else None,
        np.concatenate(reg),
        counts,
    )
