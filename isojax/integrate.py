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

Gradients. ``jax.grad``, ``jax.jacfwd``, ``jit`` and ``vmap`` of the value with
respect to the table's corner values, the level and ``params`` (``f(p, normal,
params)``, or values ``f`` closes over) use the unbiased estimator of
:mod:`isojax.gradients` (interior term by reparameterisation plus the crease
terms where the surface meets cell faces), through a ``jax.custom_jvp``. Its
rule reuses the value's proposals for the interior term (one pass gives both;
with ``regions="face"`` the value is computed separately) and adds crease
samples. The pathwise derivative of the estimator above would miss the crease
terms (docs/gradients.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from . import _frame
from . import _kernels as K
from . import gradients as G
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
    params=None,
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
    params : pytree of arrays, optional
        If given, ``f`` is called as ``f(p, normal, params)``; ``jax.grad``
        differentiates with respect to it (and to traced values ``f`` closes over).

    Returns
    -------
    Estimate
        ``value`` in world units² (times f), ``stderr`` its standard error,
        ``n`` the proposals in real (non-padding) cells. An empty surface gives
        exactly ``0 ± 0``. A table that overflowed its capacity gives NaN.

    Notes
    -----
    The value is differentiable (``jax.grad``, ``jax.jacfwd``, under ``jit`` and
    ``vmap``) with respect to ``surf.corners``, ``surf.level`` and ``params``,
    through an unbiased gradient estimator on the same ``n`` proposals plus
    crease samples (:mod:`isojax.gradients`; use
    :func:`isojax.integrate_grad` for standard errors). It needs
    ``weights="continuous"`` (the step weights jump inside the surface); it is
    first order only (``jax.hessian`` is not supported), and ``surf.origin``
    and ``surf.size`` are constants.

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32, radius=0.4), 0.0)
    >>> est = isojax.integrate(jax.random.key(0), surf, 100_000)
    >>> bool(abs(est.value - 4 * 3.14159 * 0.4**2) < 0.01)
    True
    """
    if not isinstance(surf, Isosurface):
        raise TypeError(f"expected an isojax.Isosurface, got {type(surf).__name__}")
    _check_common(n, f, params)
    f = _frame.world_fn(surf.frame, f, normals=True)  # f sees scanner points and normals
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
    fp, allp = (
        (None, ()) if f is None else G.hoist_closure(G.Integrand(f, params is not None), params)
    )
    value, var = _integrate(
        seeds,
        surf.corners,
        surf.origin,
        surf.size,
        surf.level,
        surf.valid,
        surf.overflow,
        allp,
        per_region=per_region,
        chunk=chunk,
        f=fp,
        weights=weights,
        regions=regions,
        grad=G.make_config(m, n, batches=1),
    )
    count = jnp.sum(surf.valid, dtype=jnp.int32) * (3 * per_region)
    return Estimate(value, jnp.sqrt(var), count)


def _check_common(n, f, params):
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ValueError(f"n must be a positive integer (static), got {n!r}")
    if f is not None and not callable(f):
        raise TypeError("f must be a function f(p, normal) -> scalar")
    if params is not None:
        if f is None:
            raise ValueError("params are passed to f(p, normal, params): give f as well")
        for leaf in jax.tree_util.tree_leaves(params):
            if not jnp.issubdtype(jnp.result_type(leaf), jnp.inexact):
                raise TypeError(
                    f"params must be a pytree of floating-point arrays, got a leaf of dtype "
                    f"{jnp.result_type(leaf)}"
                )


class _Static(NamedTuple):
    per_region: int
    chunk: int
    f: Callable | None
    weights: str
    regions: str
    grad: G.GradConfig


@functools.partial(
    jax.jit, static_argnames=("per_region", "chunk", "f", "weights", "regions", "grad")
)
def _integrate(
    seeds,
    corners,
    origin,
    size,
    level,
    valid,
    overflow,
    params,
    *,
    per_region,
    chunk,
    f,
    weights,
    regions,
    grad,
):
    st = _Static(per_region, chunk, f, weights, regions, grad)
    return _core(st, seeds, corners, origin, size, level, valid, overflow, params)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _core(st, seeds, corners, origin, size, level, valid, overflow, params):
    value, var = _forward(st, seeds, corners, origin, size, level, valid, params)
    return jnp.where(overflow, jnp.nan, value), var


def _is_zero(t):
    return all(isinstance(x, SymbolicZero) for x in jax.tree_util.tree_leaves(t, is_leaf=_sz))


def _sz(x):
    return isinstance(x, SymbolicZero)


def _dense(t, like):
    return jnp.zeros_like(like) if isinstance(t, SymbolicZero) else t


@functools.partial(_core.defjvp, symbolic_zeros=True)
def _core_jvp(st, primals, tangents):
    seeds, corners, origin, size, level, valid, overflow, params = primals
    _, dc, _, _, dl, _, _, dp = tangents
    if st.weights != "continuous":
        raise ValueError(
            "gradients of integrate need weights='continuous': the step weights "
            "switch charts discontinuously inside the surface"
        )
    fp = G.Integrand(None, False) if st.f is None else st.f
    tan = jnp.zeros((), jnp.float32)
    if _is_zero(dc) and _is_zero(dl):
        value, var = _forward(st, seeds, corners, origin, size, level, valid, params)
    else:
        args = (seeds, corners, origin, size, level, valid, params, fp, st.grad)
        g, val, var = G.corner_grads(*args)
        dz = _dense(dc, corners) - _dense(dl, level)
        tan = tan + jnp.sum(g[0] * dz)
        if st.regions == "bbox":  # the gradient's proposals are the value's: one pass
            value = val[0]
        else:
            value, var = _forward(st, seeds, corners, origin, size, level, valid, params)
    if params != () and not _is_zero(dp):
        dp = jax.tree_util.tree_map(lambda t, p: _dense(t, p), dp, params, is_leaf=_sz)
        _, dv = jax.jvp(
            lambda p: G.interior_value(seeds, corners, origin, size, level, valid, p, fp, st.grad)[
                0
            ],
            (params,),
            (dp,),
        )
        tan = tan + dv
    value = jnp.where(overflow, jnp.nan, value)
    tan = jnp.where(overflow, jnp.nan, tan)
    return (value, var), (tan, jnp.zeros_like(var))


def _forward(st, seeds, corners, origin, size, level, valid, params):
    per_region, chunk, f, weights, regions = st[:5]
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
        hi = jnp.broadcast_to(rid[:, None] ^ jnp.uint32(G._REGION_MIX), (nr, per_region))
        xi = K._unit(K.stream(seeds, G._S_XI, lo, hi))
        eta = K._unit(K.stream(seeds, G._S_ETA, lo, hi))
        cols = [rows[:, i, None] for i in range(K.ROW)]
        point, normal, inside, w = K.evaluate(cols, xi, eta, weights)
        h = w
        if f is not None:
            p = jnp.stack([x.ravel() for x in point], axis=1)
            nn = jnp.stack([x.ravel() for x in normal], axis=1)
            fv = jax.vmap(f, in_axes=(0, 0, None))(p, nn, params)
            fv = jnp.asarray(fv, jnp.float32).reshape(inside.shape)
            h = jnp.where(inside, w * fv, 0.0)
        mean = jnp.mean(h, axis=1)
        var = jnp.var(h, axis=1, ddof=1)
        return jnp.sum(area * mean), jnp.sum(area * area * var) / per_region

    vals, vars_ = jax.lax.map(body, xs)
    return jnp.sum(vals), jnp.sum(vars_)
