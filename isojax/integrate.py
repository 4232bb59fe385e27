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
import numpy as np
from jax.custom_derivatives import SymbolicZero

from . import _frame
from . import _kernels as K
from . import gradients as G
from . import surface as _surface
from ._streams import Salt, derive, interior_uniforms, seeds_from_key
from ._validate import check_integrand, check_integrate_options
from .gradients import Gradient
from .surface import Isosurface, isosurface
from .volume import Volume

__all__ = ["Estimate", "integrate", "integrate_grad"]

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
        Number of proposals (static), spread evenly over the (cell, chart) regions.
        An eager call rounds the proposals per region up to a size bucket (at most
        1.5x) and pads the table to a bucketed number of slots, so that surfaces of
        a similar size share one compiled kernel; ``Estimate.n`` reports the
        proposals made. A traced table (``capacity``) spreads ``n`` over its slots.
    f : callable, optional
        ``f(p, normal) -> scalar`` for one world point ``p`` (3,) and its unit
        normal (3,), in ``jax.numpy``; vmapped over points. Static: each new
        function object compiles anew, so define it once, outside a loop (pass
        changing values as ``params``).
    weights : {"continuous", "step"}
        Chart partition of unity (see :func:`isojax.sample`). ``weights`` and
        ``regions`` are static (part of the compiled program).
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
    check_integrand(n, f, params)
    check_integrate_options(weights, regions)
    f = _frame.world_fn(surf.frame, f, normals=True)  # f sees scanner points and normals
    if not isinstance(surf.overflow, jax.core.Tracer) and bool(surf.overflow):
        raise ValueError("the isosurface table overflowed its capacity: rebuild it larger")
    surf, cells = _bucketed(surf)
    m = surf.num_slots
    if m == 0:
        z = jnp.zeros((), jnp.float32)
        return Estimate(z, z, jnp.zeros((), jnp.int32))
    bucketed = cells is not None
    per_region = G.proposals_per_region(n, cells if bucketed else m, batches=1, bucketed=bucketed)
    chunk = max(1, min(m, _LANES_PER_CHUNK // (3 * per_region)))
    seeds = seeds_from_key(key)
    fp, allp = (
        (None, ()) if f is None else G.hoist_closure(G.Integrand(f, params is not None), params)
    )
    value, var = _integrate(
        seeds,
        *_table(surf),
        surf.overflow,
        allp,
        per_region=per_region,
        chunk=chunk,
        f=fp,
        weights=weights,
        regions=regions,
        grad=G.make_config(m, per_region, batches=1),
    )
    count = jnp.sum(surf.valid, dtype=jnp.int32) * (3 * per_region)
    return Estimate(value, jnp.sqrt(var), count)


def _is_traced(surf: Isosurface) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(surf))


def _bucketed(surf: Isosurface):
    """An eager table padded to a bucketed number of slots, and its real cell count.

    Padding rows are invalid and contribute exactly 0, and every real cell keeps its
    row and so its random streams: the estimate is that of the unpadded table with
    the same proposals per region. A traced table, or one that already has padding
    (built with a ``capacity``: the caller chose the shapes), is returned as is,
    with ``None``: ``n`` is then spread over its slots.
    """
    if _is_traced(surf):
        return surf, None
    cells = surf.num_boundary_cells
    if cells != surf.num_slots:
        return surf, None
    return _surface.padded(surf, K.bucket(cells, (1, 1.5))), cells


def _table(surf: Isosurface):
    """The traced arrays of a table, in the order the jitted estimators take them."""
    return surf.corners, surf.origin, surf.size, surf.level, surf.valid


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
        lanes = jnp.arange(per_region, dtype=jnp.uint32)[None, :]
        xi, eta = interior_uniforms(seeds, rid[:, None], lanes)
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

    vals, vars_ = G.map_valid_chunks(body, xs, valid)
    return jnp.sum(vals), jnp.sum(vars_)


# --------------------------------------------------------------------------
# public: gradients with standard errors, on a volume's grid
# --------------------------------------------------------------------------
def integrate_grad(
    key: jax.Array,
    vol: Volume,
    level,
    n: int = 1_000_000,
    f: Callable | None = None,
    *,
    params=None,
    capacity: int | None = None,
    batches: int = 16,
):
    """Estimate ``∫ f dA`` over ``F = level`` and its gradient, with standard errors.

    The gradient is with respect to every grid value of ``vol``, the level, and
    ``params`` (``f(p, normal, params)``); it is the estimator that
    ``jax.grad`` of :func:`isojax.integrate` uses, here split into ``batches``
    independent batches so that each entry gets a standard error.

    Parameters
    ----------
    key : jax.Array
    vol : Volume
    level : float
    n : int
        Interior proposals, shared by the value and the gradient: each (cell, chart)
        region gets ``batches`` times a bucketed ``ceil(n / (3 cells batches))``
        (``Estimate.n`` reports them), plus the crease samples of the gradient.
    f : callable, optional
        ``f(p, normal)``, or ``f(p, normal, params)`` when ``params`` is given.
    params : pytree of arrays, optional
    capacity : int, optional
        Table slots, as for :func:`isojax.isosurface` (needed under ``jit``).
    batches : int
        Independent batches behind the standard errors (>= 2).

    Returns
    -------
    (Estimate, Gradient)
        The value and the gradient estimates. The value is
        :func:`isojax.integrate`'s estimator on the gradient's own interior
        proposals (so it is the integral whose gradient is reported, from the
        same random numbers), with its standard error from the within-region
        variances, as there. An empty surface gives zeros.

    >>> import jax, numpy as np, isojax
    >>> vol = isojax.examples.sphere(24, radius=0.3)
    >>> est, grad = isojax.integrate_grad(jax.random.key(0), vol, 0.0, 200_000)
    >>> bool(abs(grad.level - 8 * np.pi * 0.3) < 5 * grad.level_stderr + 0.05)
    True
    """
    if not isinstance(vol, Volume):
        raise TypeError(f"integrate_grad expects an isojax.Volume, got {type(vol).__name__}")
    if isinstance(batches, bool) or not isinstance(batches, int) or batches < 2:
        raise ValueError(f"batches must be an integer >= 2, got {batches!r}")
    check_integrand(n, f, params)
    # the grid's orientation is an isometry: work aligned, f sees scanner coordinates
    f, vol = _frame.world_fn(vol.frame, f, normals=True), vol.aligned()
    return _estimate_grad(key, vol, level, n, f, params, capacity, batches)


def _estimate_grad(key, vol, level, n, f, params, capacity, batches, crease=None):
    """:func:`integrate_grad` after validation; ``crease=0`` drops the crease terms.

    The crease-free estimator (the pathwise derivative at fixed proposal
    rectangles) is biased; it is kept for the tests' negative control.
    """
    surf, cells = _bucketed(isosurface(vol, level, capacity=capacity))
    shape = vol.shape
    m = surf.num_slots
    if m == 0:
        z = jnp.zeros((), jnp.float32)
        zg = jnp.zeros(shape, jnp.float32)
        pz = None if params is None else jax.tree_util.tree_map(jnp.zeros_like, params)
        return Estimate(z, z, jnp.zeros((), jnp.int32)), Gradient(zg, zg, z, z, pz, pz, batches)
    if not isinstance(surf.overflow, jax.core.Tracer) and bool(surf.overflow):
        raise ValueError("the isosurface table overflowed its capacity: rebuild it larger")
    fp, allp = G.hoist_closure(G.Integrand(f, params is not None), params)
    per = G.proposals_per_region(
        n, m if cells is None else cells, batches=batches, bucketed=cells is not None
    )
    cfg = G.make_config(m, per, batches=batches, crease=crease)
    seeds = seeds_from_key(derive(key, Salt.GRADIENT))
    grid = (jnp.asarray(vol.origin, jnp.float32), jnp.asarray(vol.spacing, jnp.float32))
    value, var, gv, gvs, gl, gls, gp, gps = _integrate_grad(
        seeds,
        *_table(surf),
        grid,
        allp,
        shape=shape,
        fp=fp,
        cfg=cfg,
        with_params=params is not None,
    )
    nan = jnp.where(surf.overflow, jnp.nan, 1.0)
    count = jnp.sum(surf.valid, dtype=jnp.int32) * (3 * batches * per)
    est = Estimate(value * nan, jnp.sqrt(var), count)
    gp, gps = (None, None) if params is None else (gp, gps)
    return est, Gradient(gv * nan, gvs * nan, gl * nan, gls * nan, gp, gps, batches)


def _cells_on_grid(origin, grid, shape):
    """Grid index (i, j, k) of each cell's corner 0 (world origin and spacing are exact)."""
    o, sp = grid
    idx = jnp.round((origin - o[None, :]) / sp[None, :]).astype(jnp.int32)
    return jnp.clip(idx, 0, jnp.asarray(np.asarray(shape) - 2, jnp.int32)[None, :])


_ROW_SCATTER_MAX = 1 << 25  # grid nodes x batches scattered at once (128 MiB of float32)


@functools.partial(jax.jit, static_argnames=("shape", "fp", "cfg", "with_params"))
def _integrate_grad(
    seeds, corners, origin, size, level, valid, grid, allp, *, shape, fp, cfg, with_params
):
    cells = _cells_on_grid(origin, grid, shape)
    g, value_b, var = G.corner_grads(seeds, corners, origin, size, level, valid, allp, fp, cfg)
    nb = cfg.batches
    offs = np.array([(dx, dy, dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
    pos = cells[:, None, :] + jnp.asarray(offs, jnp.int32)[None, :, :]  # (M, 8, 3)
    flat = (pos[..., 0] * shape[1] + pos[..., 1]) * shape[2] + pos[..., 2]
    size_ = shape[0] * shape[1] * shape[2]
    # two passes (mean, then squared deviations): no float32 cancellation
    g = jax.lax.optimization_barrier(g)  # (not recomputed inside the scatters)
    if size_ * nb <= _ROW_SCATTER_MAX:
        # one scatter of rows of B (grid node, batch): XLA on CPU pays per scattered
        # row, so this is ~3x faster than one scatter per batch
        rows = jnp.moveaxis(g, 0, -1).reshape(-1, nb)
        per_batch = jnp.zeros((size_, nb), jnp.float32).at[flat.ravel()].add(rows)
        mean = jnp.mean(per_batch, axis=1)
        dev = per_batch - mean[:, None]
        vars_ = jnp.sum(dev * dev, axis=1) / (nb * (nb - 1))
    else:  # a large grid: one batch at a time, in the memory of two grids

        def scatter(gb):
            return jnp.zeros(size_, jnp.float32).at[flat.ravel()].add(gb.ravel())

        mean = scatter(jnp.mean(g, axis=0))

        def step(acc, gb):
            dev = scatter(gb) - mean
            return acc + dev * dev, None

        ss, _ = jax.lax.scan(step, jnp.zeros(size_, jnp.float32), g)
        vars_ = ss / (nb * (nb - 1))
    gl_b = -jnp.sum(g, axis=(1, 2))
    gl = jnp.mean(gl_b)
    gls = jnp.std(gl_b, ddof=1) / np.sqrt(nb)
    gp = gps = None
    if with_params:
        jac = jax.jacrev(
            lambda p: G.interior_value(seeds, corners, origin, size, level, valid, p, fp, cfg)
        )(allp)[0]
        gp = jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), jac)
        gps = jax.tree_util.tree_map(lambda x: jnp.std(x, axis=0, ddof=1) / np.sqrt(nb), jac)
    value = jnp.mean(value_b)
    return value, var, mean.reshape(shape), jnp.sqrt(vars_).reshape(shape), gl, gls, gp, gps
