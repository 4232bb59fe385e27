"""Monte Carlo integration over trilinear isosurfaces, jit- and vmap-able.

``integrate(key, surf, n, f)`` estimates ``∫ f(p, n(p)) dA`` over the surface
(``f = 1``: the area). It uses the same charts as the sampler but no rejection
step: for proposal ``(u, v)`` in region ``r`` of area ``|r|``, the contribution
is ``|r| * 1{root in cell} * phi_t/|n_t| * f`` (the rejection probability's
expectation, a Rao–Blackwellised form of the acceptance estimator). Because the
chart weights sum to one, ``E[contribution] = ∫_{surface ∩ region} phi_t f dA``
and the sum over regions is exactly the integral.

Proposals are stratified: every (cell, chart) region receives the same number
``per_region = max(2, ceil(n / (3 M)))`` of independent uniform points, so the
whole computation has a fixed shape, runs under ``jit`` and ``vmap`` (over
levels, volumes or keys), and the standard error follows from the within-region
variances: ``Var = sum_r |r|^2 s_r^2 / per_region``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _kernels as K
from .surface import Isosurface

__all__ = ["Estimate", "integrate"]

_LANES_PER_CHUNK = 1 << 18


class Estimate(NamedTuple):
    """A Monte Carlo estimate: ``value ± stderr`` from ``n`` proposals."""

    value: jax.Array
    stderr: jax.Array
    n: jax.Array


def integrate(
    key: jax.Array,
    surf: Isosurface,
    n: int = 1_000_000,
    f: Callable | None = None,
    *,
    weights: str = "continuous",
    regions: str = "bbox",
) -> Estimate:
    """Estimate ``∫ f(p, normal) dA`` over the isosurface (``f=None``: the area).

    Parameters
    ----------
    key : jax.Array
        A PRNG key (may be traced, e.g. vmapped).
    surf : Isosurface
        May be traced: build it inside ``jit``/``vmap`` with a fixed ``capacity``.
    n : int
        Total number of proposals (static).
    f : callable, optional
        ``f(p, normal) -> scalar`` for one world point ``p`` (3,) and its unit
        normal (3,), in ``jax.numpy``; vmapped over points.
    weights : {"continuous", "step"}
        Chart partition of unity (see :func:`isojax.sample`).
    regions : {"bbox", "face"}
        Proposal rectangles: the exact chart bounding box (default) or the
        whole cell face (the paper's).

    Returns
    -------
    Estimate
        ``value`` in world units² (times f), ``stderr`` its standard error,
        ``n`` the proposals in real (non-padding) cells. An empty surface gives
        exactly ``0 ± 0``. A table that overflowed its capacity gives NaN.

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32, radius=0.4), 0.0)
    >>> est = isojax.integrate(jax.random.key(0), surf, 100_000)
    >>> bool(abs(est.value - 4 * 3.14159 * 0.4**2) < 0.01)
    True
    """
    if not isinstance(surf, Isosurface):
        raise TypeError(f"expected an isojax.Isosurface, got {type(surf).__name__}")
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ValueError(f"n must be a positive integer (static), got {n!r}")
    if f is not None and not callable(f):
        raise TypeError("f must be a function f(p, normal) -> scalar")
    if weights not in K.WEIGHTS:
        raise ValueError(f"weights must be one of {K.WEIGHTS}, got {weights!r}")
    if regions not in ("bbox", "face"):
        raise ValueError(f"integrate supports regions 'bbox' or 'face', got {regions!r}")
    if not isinstance(surf.overflow, jax.core.Tracer) and bool(surf.overflow):
        raise ValueError("the isosurface table overflowed its capacity: rebuild it larger")
    m = surf.num_cells
    if m == 0:
        z = jnp.zeros((), jnp.float32)
        return Estimate(z, z, jnp.zeros((), jnp.int32))
    per_region = max(2, -(-n // (3 * m)))
    chunk = max(1, min(m, _LANES_PER_CHUNK // (3 * per_region)))
    seeds = K.seeds_from_key(key)
    value, var = _integrate(
        seeds,
        surf.corners,
        surf.origin,
        surf.size,
        surf.level,
        surf.valid,
        per_region=per_region,
        chunk=chunk,
        f=f,
        weights=weights,
        regions=regions,
    )
    value = jnp.where(surf.overflow, jnp.nan, value)
    count = jnp.sum(surf.valid, dtype=jnp.int32) * (3 * per_region)
    return Estimate(value, jnp.sqrt(var), count)


@functools.partial(jax.jit, static_argnames=("per_region", "chunk", "f", "weights", "regions"))
def _integrate(
    seeds, corners, origin, size, level, valid, *, per_region, chunk, f, weights, regions
):
    m = corners.shape[0]
    nchunks = -(-m // chunk)
    pad = nchunks * chunk - m
    if pad:
        corners = jnp.concatenate([corners, jnp.zeros((pad, 8), corners.dtype)])
        origin = jnp.concatenate([origin, jnp.zeros((pad, 3), origin.dtype)])
        size = jnp.concatenate([size, jnp.ones((pad, 3), size.dtype)])
        valid = jnp.concatenate([valid, jnp.zeros((pad,), bool)])
    shape = (nchunks, chunk)
    xs = (
        corners.reshape(shape + (8,)),
        origin.reshape(shape + (3,)),
        size.reshape(shape + (3,)),
        valid.reshape(shape),
        jnp.arange(nchunks, dtype=jnp.uint32),
    )

    def body(x):
        c, o, s, v, ci = x
        rows, _, area = K.cell_regions(c, o, s, level, v, regions=regions, tiles=1, weights=weights)
        rows = rows.reshape(-1, K.ROW)
        area = area.reshape(-1)
        nr = rows.shape[0]
        rid = ci * jnp.uint32(nr) + jnp.arange(nr, dtype=jnp.uint32)
        lo = jnp.broadcast_to(jnp.arange(per_region, dtype=jnp.uint32), (nr, per_region))
        hi = jnp.broadcast_to(rid[:, None] ^ jnp.uint32(0x85EBCA6B), (nr, per_region))
        xi = K._unit(K.stream(seeds, 8, lo, hi))
        eta = K._unit(K.stream(seeds, 9, lo, hi))
        cols = [rows[:, i, None] for i in range(K.ROW)]
        point, normal, inside, w = K.evaluate(cols, xi, eta, weights)
        h = w
        if f is not None:
            p = jnp.stack([x.ravel() for x in point], axis=1)
            nn = jnp.stack([x.ravel() for x in normal], axis=1)
            fv = jax.vmap(f)(p, nn)
            fv = jnp.asarray(fv, jnp.float32).reshape(inside.shape)
            h = jnp.where(inside, w * fv, 0.0)
        mean = jnp.mean(h, axis=1)
        var = jnp.var(h, axis=1, ddof=1)
        return jnp.sum(area * mean), jnp.sum(area * area * var) / per_region

    vals, vars_ = jax.lax.map(body, xs)
    return jnp.sum(vals), jnp.sum(vars_)
