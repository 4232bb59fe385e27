"""JAX kernels: per-cell proposal regions and the batched proposal step.

Everything here is a pure function of arrays, jitted with the shape-setting
arguments static and vmapped over cells or proposals. The public modules
(`surface`, `sampling`, `integrate`) validate inputs and call these.

Cell mathematics (docs/design.md §2). A cell is an axis-aligned box with the 8 values
of the trilinear interpolant at its corners, corner index ``dx + 2 dy + 4 dz``.
For a chart along axis ``a`` write the cell-local coordinates as ``(u, v, t)``
with ``t`` along ``a`` and ``(u, v)`` the other two axes in increasing order;
then ``F - c = alpha(u, v) + t beta(u, v)`` with ``alpha``, ``beta`` bilinear,
and the surface is the graph ``t = -alpha / beta`` over the chart's domain
``{(u, v) : 0 <= -alpha/beta < 1}``. One *region* is a rectangle of ``(u, v)``
from which proposals are drawn uniformly; a row of the region table stores the
bilinear coefficients of ``alpha`` and ``beta`` re-parameterised over that
rectangle, so a proposal needs one gathered row (stored as 16 columns) and
no permutation:

    row = [a0 a1 a2 a3 | b0 b1 b2 b3 | ou su ov sv ot st | bound axis]

with ``alpha(xi, eta) = a0 + a1 xi + a2 eta + a3 xi eta`` for
``(xi, eta) in [0, 1)^2``, world coordinates ``ou + su xi``, ``ov + sv eta``,
``ot + st t``, and ``bound`` an upper bound of the rejection density over the
region.

Partition of unity (Algorithm 1). ``weights="continuous"`` uses
``phi_i = |n_i| / sum_j |n_j|`` so that ``phi_i / |n_i| = 1 / |n|_1 <= 1``;
``weights="step"`` is the paper's ``gamma`` with threshold ``1/sqrt(3)`` (less
1e-5, see ``_STEP_THRESHOLD``) and bound ``sqrt(3)``.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._aot import kernel
from ._streams import Stream, stream, unit

ROW = 16
# The paper's step gamma switches a chart on at |n_i| >= 1/sqrt(3). Exactly there
# (planes with normal (1, 1, 1)/sqrt(3), e.g. x + y + z = c) float rounding would
# decide the switch differently in each chart's evaluation, breaking the partition
# of unity on a whole surface. The proof only needs a threshold <= 1/sqrt(3)
# (paper, Algorithm 1), so ours sits 1e-5 below it: 100x the float32 error of a
# normal, and a bound 1/_STEP_THRESHOLD that is sqrt(3) to 2e-5.
_STEP_THRESHOLD = 1.0 / math.sqrt(3.0) - 1e-5
# (u, v, t) axes for each chart axis a, and the transpose of the 2x2x2 corner
# block that puts them in that order
_UVT = ((1, 2, 0), (0, 2, 1), (0, 1, 2))

REGIONS = ("face", "bbox", "tiles")
WEIGHTS = ("continuous", "step")


# --------------------------------------------------------------------------
# per-cell charts and regions
# --------------------------------------------------------------------------
def _bilinear_coeffs(f00, f10, f01, f11):
    return f00, f10 - f00, f01 - f00, f11 - f10 - f01 + f00


def _eval_bilinear(c, u, v):
    return c[0] + c[1] * u + c[2] * v + c[3] * u * v


def _chart(corners, origin, size, a):
    """Coefficients of alpha, beta over the cell's (u, v) square for chart axis a."""
    block = corners.reshape(2, 2, 2, order="F")  # block[dx, dy, dz]
    f = jnp.transpose(block, _UVT[a])  # f[iu, iv, it]
    al = _bilinear_coeffs(f[0, 0, 0], f[1, 0, 0], f[0, 1, 0], f[1, 1, 0])
    top = _bilinear_coeffs(f[0, 0, 1], f[1, 0, 1], f[0, 1, 1], f[1, 1, 1])
    be = tuple(t - s for t, s in zip(top, al, strict=True))
    ax = _UVT[a]
    o = jnp.stack([origin[ax[0]], origin[ax[1]], origin[a]])
    h = jnp.stack([size[ax[0]], size[ax[1]], size[a]])
    return f, al, be, o, h


def _edge_bbox(f):
    """Bounding box (u0, u1, v0, v1) of the chart's domain from the edge crossings."""
    pts_u, pts_v, ok = [], [], []

    def cross(f0, f1):
        d = f1 - f0
        straddle = (f0 * f1 <= 0) & (d != 0)
        s = jnp.where(d == 0, 1.0, d)
        x = jnp.clip(-f0 / s, 0.0, 1.0)
        both = (f0 == 0) & (f1 == 0)  # whole edge on the surface
        return x, straddle, both

    for iv in (0, 1):
        for it in (0, 1):  # edges along u
            x, s, b = cross(f[0, iv, it], f[1, iv, it])
            pts_u += [x, jnp.float32(0.0), jnp.float32(1.0)]
            pts_v += [jnp.float32(iv)] * 3
            ok += [s, b, b]
    for iu in (0, 1):
        for it in (0, 1):  # edges along v
            x, s, b = cross(f[iu, 0, it], f[iu, 1, it])
            pts_u += [jnp.float32(iu)] * 3
            pts_v += [x, jnp.float32(0.0), jnp.float32(1.0)]
            ok += [s, b, b]
    for iu in (0, 1):
        for iv in (0, 1):  # edges along t project to the face corner
            f0, f1 = f[iu, iv, 0], f[iu, iv, 1]
            pts_u.append(jnp.float32(iu))
            pts_v.append(jnp.float32(iv))
            ok.append(f0 * f1 <= 0)
    pu, pv, ok = jnp.stack(pts_u), jnp.stack(pts_v), jnp.stack(ok)
    big = jnp.float32(2.0)
    u0 = jnp.min(jnp.where(ok, pu, big))
    u1 = jnp.max(jnp.where(ok, pu, -big))
    v0 = jnp.min(jnp.where(ok, pv, big))
    v1 = jnp.max(jnp.where(ok, pv, -big))
    # float error in the crossings must never make the box too tight
    pad = jnp.float32(1e-5)
    return (
        jnp.clip(u0 - pad, 0.0, 1.0),
        jnp.clip(u1 + pad, 0.0, 1.0),
        jnp.clip(v0 - pad, 0.0, 1.0),
        jnp.clip(v1 + pad, 0.0, 1.0),
        jnp.any(ok),
    )


def _abs_range(vals):
    lo, hi = jnp.min(vals), jnp.max(vals)
    alo = jnp.where((lo <= 0) & (hi >= 0), 0.0, jnp.minimum(jnp.abs(lo), jnp.abs(hi)))
    return alo, jnp.maximum(jnp.abs(lo), jnp.abs(hi))


def _region_bound(al, be, h, u0, u1, v0, v1, weights):
    """Upper bound of phi_t/|n_t| over the box [u0,u1]x[v0,v1]x[0,1], and activity."""
    us = jnp.stack([u0, u1, u0, u1])
    vs = jnp.stack([v0, v0, v1, v1])
    ts = jnp.array([0.0, 0.0, 1.0, 1.0], jnp.float32)
    two_v = jnp.stack([v0, v1, v0, v1])
    two_u = jnp.stack([u0, u1, u0, u1])
    # F_u is bilinear in (v, t), F_v in (u, t), F_t = beta in (u, v): corners suffice
    fu = (al[1] + al[3] * two_v) + ts * (be[1] + be[3] * two_v)
    fv = (al[2] + al[3] * two_u) + ts * (be[2] + be[3] * two_u)
    ft = _eval_bilinear(be, us, vs)
    lo_u, hi_u = _abs_range(fu / h[0])
    lo_v, hi_v = _abs_range(fv / h[1])
    lo_t, hi_t = _abs_range(ft / h[2])
    # |g_j| ranges over the box: [lo_j, hi_j]. On the positive orthant |a|_2/|a|_1
    # is quasi-convex and a_t/|a|_2 quasi-concave (their sub-/super-level sets are
    # convex), so over the box of |g| their max / min sit at its 8 vertices.
    vert = [jnp.stack(c) for c in itertools.product((lo_u, hi_u), (lo_v, hi_v), (lo_t, hi_t))]
    vert = jnp.stack(vert)  # (8, 3)
    n1 = jnp.sum(vert, axis=1)
    n2 = jnp.sqrt(jnp.sum(vert * vert, axis=1))
    nonzero = n1 > 0
    norm_lo = jnp.sqrt(lo_u**2 + lo_v**2 + lo_t**2)
    safety = jnp.float32(1.0 + 1e-5)  # float32 rounding of ranges vs. evaluation
    if weights == "continuous":
        ratio = jnp.where(nonzero, n2 / jnp.where(nonzero, n1, 1.0), 0.0)
        best = jnp.max(ratio)
        bound = jnp.where(best > 0, jnp.minimum(best * safety, 1.0), 1.0)
        return bound, jnp.bool_(True)
    nt = jnp.where(n2 > 0, vert[:, 2] / jnp.where(n2 > 0, n2, 1.0), 1.0)
    n_lo = jnp.where(jnp.any(n2 > 0), jnp.min(nt), 0.0) / safety
    n_hi = jnp.where(norm_lo > 0, hi_t / jnp.where(norm_lo > 0, norm_lo, 1.0), 1.0)
    bound = 1.0 / jnp.maximum(n_lo, _STEP_THRESHOLD)
    return bound, n_hi >= _STEP_THRESHOLD * (1.0 - 1e-5)


def _rows_for_chart(corners, origin, size, a, regions, tiles, weights):
    f, al, be, o, h = _chart(corners, origin, size, a)
    if regions == "face":
        u0 = v0 = jnp.zeros((1,), jnp.float32)
        u1 = v1 = jnp.ones((1,), jnp.float32)
        ok = jnp.ones((1,), bool)
        bound = jnp.full(
            (1,), 1.0 if weights == "continuous" else 1.0 / _STEP_THRESHOLD, jnp.float32
        )
    else:
        bu0, bu1, bv0, bv1, has = _edge_bbox(f)
        k = 1 if regions == "bbox" else tiles
        g = jnp.arange(k, dtype=jnp.float32) / k
        gu0, gv0 = jnp.meshgrid(g, g, indexing="ij")
        gu0, gv0 = gu0.ravel(), gv0.ravel()
        u0 = jnp.maximum(gu0, bu0)
        u1 = jnp.minimum(gu0 + 1.0 / k, bu1)
        v0 = jnp.maximum(gv0, bv0)
        v1 = jnp.minimum(gv0 + 1.0 / k, bv1)
        ok = has & (u1 > u0) & (v1 > v0)
        if regions == "tiles":
            # keep a tile only where tile x [0, 1] can hold a root (corner test)
            cs = []
            for uu in (u0, u1):
                for vv in (v0, v1):
                    a_ = _eval_bilinear(al, uu, vv)
                    cs += [a_, a_ + _eval_bilinear(be, uu, vv)]
            cs = jnp.stack(cs)
            ok = ok & (jnp.min(cs, axis=0) <= 0) & (jnp.max(cs, axis=0) >= 0)
        bound, active = jax.vmap(
            lambda a0, a1, b0, b1: _region_bound(al, be, h, a0, a1, b0, b1, weights)
        )(u0, u1, v0, v1)
        ok = ok & active
    du, dv = u1 - u0, v1 - v0
    # alpha and beta re-parameterised over the region (bilinear restricts to bilinear)
    ra, rb = (
        _bilinear_coeffs(*(_eval_bilinear(c, uu, vv) for vv in (v0, v1) for uu in (u0, u1)))
        for c in (al, be)
    )
    n = u0.shape[0]
    rows = jnp.stack(
        [*ra, *rb]
        + [o[0] + h[0] * u0, h[0] * du, o[1] + h[1] * v0, h[1] * dv]
        + [jnp.broadcast_to(o[2], (n,)), jnp.broadcast_to(h[2], (n,))]
        + [bound, jnp.full((n,), float(a), jnp.float32)],
        axis=-1,
    ).astype(jnp.float32)
    area = h[0] * h[1] * du * dv
    weight = jnp.where(ok, area * bound, 0.0)
    return rows, weight, jnp.where(ok, area, 0.0)


@kernel
@functools.partial(jax.jit, static_argnames=("regions", "tiles", "weights"))
def cell_regions(corners, origin, size, level, valid, *, regions, tiles, weights):
    """Region rows for a batch of cells.

    corners (M, 8), origin (M, 3), size (M, 3), level (), valid (M,) ->
    rows (M, K, 16), weight (M, K) = area * bound (0 where empty), area (M, K),
    with K = 3 (face, bbox) or 3 * tiles**2 (tiles).
    """
    c = (corners - level).astype(jnp.float32)

    def one(cc, oo, ss):
        out = [_rows_for_chart(cc, oo, ss, a, regions, tiles, weights) for a in range(3)]
        return tuple(jnp.concatenate(parts, axis=0) for parts in zip(*out, strict=True))

    rows, weight, area = jax.vmap(one)(c, origin.astype(jnp.float32), size.astype(jnp.float32))
    weight = jnp.where(valid[:, None], weight, 0.0)
    area = jnp.where(valid[:, None], area, 0.0)
    return rows, weight, area


# --------------------------------------------------------------------------
# evaluation of a proposal
# --------------------------------------------------------------------------
def _permute_back(axis, pu, pv, pt):
    """(u, v, t) components -> (x, y, z) for chart axis ``axis`` (0, 1 or 2)."""
    x = jnp.where(axis == 0, pt, pu)
    y = jnp.where(axis == 0, pu, jnp.where(axis == 1, pt, pv))
    z = jnp.where(axis == 2, pt, pv)
    return x, y, z


def evaluate(cols, xi, eta, weights):
    """Point, unit normal, in-cell flag and ``phi_t / |n_t|`` for proposals (xi, eta).

    cols: the 16 row entries, each (...) (columns of the region table gathered
    per proposal); xi, eta (...) -> point (3 arrays), normal (3 arrays), inside,
    w (each (...)). ``w`` is 0 outside the cell; every division is masked first.
    """
    a0, a1, a2, a3, b0, b1, b2, b3 = cols[:8]
    ou, su, ov, sv, ot, st = cols[8:14]
    axis = cols[15]
    al = a0 + a1 * xi + a2 * eta + a3 * xi * eta
    be = b0 + b1 * xi + b2 * eta + b3 * xi * eta
    nz = be != 0
    t = jnp.where(nz, -al / jnp.where(nz, be, 1.0), 2.0)
    inside = nz & (t >= 0) & (t < 1)
    t = jnp.where(inside, t, 0.5)
    fx = a1 + a3 * eta + t * (b1 + b3 * eta)
    fy = a2 + a3 * xi + t * (b2 + b3 * xi)
    ok = inside & (su > 0) & (sv > 0)
    gu = jnp.where(ok, fx / jnp.where(ok, su, 1.0), 0.0)
    gv = jnp.where(ok, fy / jnp.where(ok, sv, 1.0), 0.0)
    gt = jnp.where(ok, be / st, 0.0)
    n2 = jnp.sqrt(gu * gu + gv * gv + gt * gt)
    good = ok & (n2 > 0)
    inv = jnp.where(good, 1.0 / jnp.where(good, n2, 1.0), 0.0)
    nu, nv, nt = gu * inv, gv * inv, gt * inv
    anu, anv, ant = jnp.abs(nu), jnp.abs(nv), jnp.abs(nt)
    if weights == "continuous":
        n1 = anu + anv + ant
        w = jnp.where(good, 1.0 / jnp.where(good, n1, 1.0), 0.0)
    else:
        thr = jnp.float32(_STEP_THRESHOLD)
        act = [(x >= thr).astype(jnp.float32) for x in (anu, anv, ant)]
        cnt = act[0] + act[1] + act[2]
        on = good & (act[2] > 0)
        w = jnp.where(on, 1.0 / jnp.where(on, ant * cnt, 1.0), 0.0)
    point = _permute_back(axis, ou + su * xi, ov + sv * eta, ot + st * t)
    normal = _permute_back(axis, nu, nv, nt)
    return point, normal, good, w


def _density_values(density, point):
    """The user's density at the proposals, or None (checked on the host)."""
    if density is None:
        return None
    p = jnp.stack([c.ravel() for c in point], axis=1)
    return jnp.asarray(jax.vmap(density)(p), jnp.float32).reshape(point[0].shape)


@kernel
@functools.partial(jax.jit, static_argnames=("batch",))
def draw_uniforms(seeds, start_lo, start_hi, *, batch):
    """The 5 uniforms (slot, coin, xi, eta, u) of proposals ``start .. start + batch - 1``.

    ``start`` is a multiple of ``batch`` (a power of two), so the high word is
    the same for the whole batch. Proposal ``j`` depends on ``j`` and the seeds
    only: results do not depend on the batch size. Each output is one fusion
    computing its own stream; everything that reads them is a separate jit, so
    that XLA cannot fuse the hash into (and repeat it in) every consumer.
    """
    lo = start_lo + jnp.arange(batch, dtype=jnp.uint32)
    slot = stream(seeds, Stream.SLOT, lo, start_hi)
    uniforms = (Stream.COIN, Stream.XI, Stream.ETA, Stream.U)
    return (slot, *(unit(stream(seeds, k, lo, start_hi)) for k in uniforms))


@kernel
@functools.partial(jax.jit, static_argnames=("log2_slots",))
def pick_regions(prob, alias, slot_bits, coin, *, log2_slots):
    """Walker alias choice: slot from the top bits, then the slot's own item or its alias."""
    slot = (slot_bits >> jnp.uint32(32 - log2_slots)).astype(jnp.int32)
    return jnp.where(coin < prob[slot], slot, alias[slot])


@kernel
@jax.jit
def gather_rows(cols, region):
    """The 16 row entries of each proposal's region (region < 0: row 0)."""
    r = jnp.maximum(region, 0)
    return tuple(c[r] for c in cols)


@kernel
@functools.partial(jax.jit, static_argnames=("weights", "density", "normals"))
def evaluate_batch(row, region, xi, eta, u, *, weights, density=None, normals=True):
    """Evaluate proposals (region < 0: no proposal).

    ``row`` comes from :func:`gather_rows` (a separate jit, so that the gathers are
    not fused into and repeated by every consumer). Returns the points as 3
    arrays, the normals as 3 arrays (empty if ``normals=False``), the lane codes
    (0 out of cell, 1 rejected, 2 accepted) and the density values (empty without
    a density). Accepted lanes are picked out, and the density checked, on the host.
    """
    point, normal, inside, w = evaluate(row, xi, eta, weights)
    phi = _density_values(density, point)
    inside = inside & (region >= 0)
    acc = inside & (u * row[14] < (w if phi is None else w * phi))
    codes = inside.astype(jnp.uint8) + acc.astype(jnp.uint8)
    # (batch, 3) rows: the host then takes accepted rows with one contiguous gather
    point = jnp.stack(point, axis=1)
    normal = jnp.stack(normal, axis=1) if normals else ()
    return point, normal, codes, (() if phi is None else phi)


def mul_wide(a, b):
    """The high and low 32-bit words of the 64-bit product of uint32 arrays ``a * b``
    (16-bit halves, so that no partial product overflows)."""
    m16 = jnp.uint32((1 << 16) - 1)
    a0, a1, b0, b1 = a & m16, a >> 16, b & m16, b >> 16
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p00 >> 16) + (p01 & m16) + (p10 & m16)  # < 3 * 2**16
    hi = p11 + (p01 >> 16) + (p10 >> 16) + (mid >> 16)
    return hi, (mid << 16) | (p00 & m16)


def lemire_threshold(n: int) -> int:
    """``2**32 mod n``: :func:`box_rows` drops the lanes whose low product word is
    below it (Lemire's multiply-and-reject), leaving exactly ``2**32 // n`` words
    per slot."""
    return (1 << 32) % int(n)


@kernel
@jax.jit
def box_rows(vals, size, count, reject_below, slot_bits, coin, thresholds, bounds):
    """Face proposals on a list of equal-size trilinear boxes, without a region table.

    Gap-filling fragments all have the same size within one iteration, so a
    uniform box is exact. The box is ``floor(word * count / 2**32)`` of a random
    32-bit word, and lanes whose low product word is below ``reject_below``
    (:func:`lemire_threshold`) make no proposal (region -1): every box then has
    exactly ``2**32 // count`` words (D. Lemire, "Fast random integer generation
    in an interval", 2019), so the choice is exactly uniform, and at most
    ``count / 2**32`` of the lanes are lost, whatever ``count``.
    The chart axis is ``sum(coin >= thresholds)``; ``thresholds`` are multiples of
    2**-24 (the coin's resolution), so chart ``a`` has an exactly known
    probability ``p_a`` and its row's ``bound`` (``p_a C / A_a`` times the weight
    bound, from the host) makes the accepted density the same for every chart.
    vals (C, 8) corner values minus the level (C >= count, padded), size (C, 3) ->
    the 16 row entries in the box's local frame (origin 0) and the region index
    (the box, or -1).
    """
    hi, lo = mul_wide(slot_bits, count.astype(jnp.uint32))
    ok = lo >= reject_below
    box = hi.astype(jnp.int32)
    v = vals[box]
    h = size[box]
    axis = (coin >= thresholds[0]).astype(jnp.int32) + (coin >= thresholds[1]).astype(jnp.int32)
    block = v.reshape(-1, 2, 2, 2)  # [lane, dz, dy, dx]
    rows = []
    for a in range(3):
        # f[iu, iv, it] for chart a (see _UVT), from block[dz, dy, dx]
        f = jnp.transpose(block, (0, *(3 - i for i in _UVT[a])))
        al = _bilinear_coeffs(f[:, 0, 0, 0], f[:, 1, 0, 0], f[:, 0, 1, 0], f[:, 1, 1, 0])
        top = _bilinear_coeffs(f[:, 0, 0, 1], f[:, 1, 0, 1], f[:, 0, 1, 1], f[:, 1, 1, 1])
        be = tuple(t - s for t, s in zip(top, al, strict=True))
        uu, vv, tt = _UVT[a]
        zero = jnp.zeros_like(h[:, 0])
        rows.append(
            [*al, *be, zero, h[:, uu], zero, h[:, vv], zero, h[:, tt]]
            + [jnp.broadcast_to(bounds[a], zero.shape), jnp.full(zero.shape, float(a))]
        )
    cols = tuple(
        jnp.where(axis == 0, r0, jnp.where(axis == 1, r1, r2))
        for r0, r1, r2 in zip(*rows, strict=True)
    )
    return cols, jnp.where(ok, box, -1)


@kernel
@functools.partial(jax.jit, static_argnames=("batch",))
def draw_given(seeds, start_lo, *, batch):
    """Uniforms (xi, eta, u) for stratified proposals ``start .. start + batch - 1``."""
    lo = start_lo + jnp.arange(batch, dtype=jnp.uint32)
    ks = (Stream.STRATIFIED_XI, Stream.STRATIFIED_ETA, Stream.STRATIFIED_U)
    return tuple(unit(stream(seeds, k, lo, jnp.uint32(0))) for k in ks)


def bucket(x: int, steps: tuple = (1,)) -> int:
    """The smallest size ``>= x`` of the form ``s * 2**k`` with ``s`` in ``steps``.

    Eager entry points round data-dependent sizes (table slots, proposals per
    region) up to these buckets, so that new data of a similar size reuses the
    compiled executables (docs/design.md §3). ``steps=(1, 1.5)`` wastes at most a
    third, ``(1,)`` (powers of two) at most a half.
    """
    x = max(1, int(x))
    p = 1 << max(0, (x - 1).bit_length() - 1)  # the largest power of two below x (or 1)
    return min(c for st in steps for c in (math.ceil(st * p), math.ceil(2 * st * p)) if c >= x)


def to_device(x, dtype=None) -> jax.Array:
    """A host array on the default device, without a compile.

    ``jnp.asarray`` of a numpy array compiles a small staging executable for each
    new shape (tens of ms each); ``jax.device_put`` does not.
    """
    return jax.device_put(np.asarray(x, dtype))


def to_numpy(x) -> np.ndarray:
    return np.asarray(jax.device_get(x))
