"""Unbiased gradients of Monte Carlo surface integrals (area, ``∫ f dA``).

The value of :func:`isojax.integrate` is a sum over (cell, chart) of
``h_u h_v ∫_D w du dv``: ``D`` is the chart's domain in the cell face's local
coordinates, ``w = f / |n|_1`` the chart integrand (continuous weights). Its
derivative with respect to a corner value, the level or a parameter of ``f``
has two parts (docs/gradients.md derives them):

- the *interior* term ``∫_D ∂w/∂θ du dv`` at fixed ``(u, v)`` (reparameterisation:
  the surface point moves along the chart axis), with the proposal rectangle
  held fixed. Per proposal, the chain rule through ``t = -alpha/beta`` reduces it
  to four partials of ``w f`` (written out for the area, autodiff for ``f``)
  contracted with the 8 trilinear basis functions;
- the *crease* term, a line integral over the two curves where the patch meets
  the cell faces normal to the chart axis (``t = 0``: ``alpha = 0``; ``t = 1``:
  ``alpha + beta = 0``), where the domain's boundary moves:
  ``∮ w σ_s ∂(c - f_s)/∂θ / |∇f_s| dl`` with ``f_s`` the face's bilinear function,
  ``σ_0 = sign(beta)``, ``σ_1 = -sign(beta)``. Each crease is a level curve of a
  bilinear function and is sampled without bias by the graph trick one
  dimension down (solve ``v`` given a uniform ``u``, or ``u`` given ``v``, with
  weights ``|f_v|, |f_u| / (|f_u| + |f_v|)``), which turns the integrand into
  ``w σ_s ∂(c - f_s)/∂θ / (|f_u| + |f_v|)``.

The two cells that share a face see the same crease with nearly opposite
terms; both sample it at the same points (common random numbers: the points are
a hash of the face's grid position), so the difference, not each side, carries
the variance. Crease points are stratified. The interior proposals are
:func:`isojax.integrate`'s own, so one pass gives the value and the per-cell
corner gradients ``(M, 8)``; the tangent rule of ``integrate`` is then one
contraction, and its transpose (``jax.grad``) is as cheap. Standard errors
come from independent batches (batch means), which accounts for every
correlation, the shared crease points included.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _kernels as K
from ._streams import Mix, Stream, interior_uniforms, stream, triple32, unit

__all__ = [
    "Gradient",
    "GradConfig",
    "Integrand",
    "corner_grads",
    "interior_value",
    "make_config",
    "proposals_per_region",
]

# lanes (proposals) per lax.map chunk: a few dozen values per lane are alive at once
_LANES_PER_CHUNK = 1 << 16
# random streams (isojax._streams): the interior proposals are integrate's own
# (interior_uniforms, the same region ids), so that one pass gives the value and its
# gradient; the crease points have their own stream


class GradConfig(NamedTuple):
    """Static sizes of the gradient estimator (hashable, for ``jit``)."""

    per_region: int  # interior proposals per (cell, chart) and batch
    crease: int  # stratified crease points per (face, sub-chart) and batch
    batches: int  # independent batches (for the standard error)
    chunk: int  # cells per lax.map step


class Gradient(NamedTuple):
    """Gradient estimates of an integral with their standard errors.

    Attributes
    ----------
    values : (nx, ny, nz) float32, d(integral)/d(grid value)
    values_stderr : (nx, ny, nz) float32, standard error of each entry
    level : () float32, d(integral)/d(level)
    level_stderr : () float32
    params : pytree like ``params`` (``None`` without params)
    params_stderr : pytree like ``params`` (``None`` without params)
    batches : int, the number of independent batches behind the standard errors
    """

    values: jax.Array
    values_stderr: jax.Array
    level: jax.Array
    level_stderr: jax.Array
    params: Any
    params_stderr: Any
    batches: int


# --------------------------------------------------------------------------
# the integrand f(p, normal, params), hashable for jit's static arguments
# --------------------------------------------------------------------------
class Integrand:
    """``f(p, normal)`` or ``f(p, normal, params)`` as ``g(p, normal, params)``.

    Equality and hash follow the user's function, so that ``jit`` caches by it.
    """

    def __init__(self, f: Callable | None, takes_params: bool):
        self.f = f
        self.takes_params = takes_params

    def __call__(self, p, normal, params):
        if self.f is None:
            return jnp.ones((), jnp.float32)
        if self.takes_params:
            return self.f(p, normal, params)
        return self.f(p, normal)

    def __eq__(self, other):
        return (
            isinstance(other, Integrand)
            and self.f is other.f
            and self.takes_params == other.takes_params
        )

    def __hash__(self):
        return hash((id(self.f), self.takes_params))


class _Converted:
    """Closure-converted ``g(p, n, params, *consts)`` called as ``g(p, n, (params, consts))``."""

    def __init__(self, g):
        self.g = g

    def __call__(self, p, normal, params):
        user, consts = params
        return self.g(p, normal, user, *consts)

    def __eq__(self, other):
        return isinstance(other, _Converted) and self.g is other.g

    def __hash__(self):
        return hash(id(self.g))


def hoist_closure(fp: Integrand, params):
    """Move traced values that ``f`` closes over into explicit parameters.

    Returns ``(g, all_params)`` with ``g(p, n, all_params)``: gradients then
    reach values ``f`` captures from an enclosing ``jax.grad`` / ``jit``.
    """
    if fp.f is None:
        return fp, (params, [])
    z = jnp.zeros(3, jnp.float32)
    g, consts = jax.closure_convert(fp, z, z, params)
    return _Converted(g), (params, list(consts))


# --------------------------------------------------------------------------
# static tables: everything per chart is linear in the 8 corner values
# --------------------------------------------------------------------------
def _corner_index(a, iu, iv, it):
    ax = K._UVT[a]
    return (iu << ax[0]) + (iv << ax[1]) + (it << ax[2])


# corner index of (chart a, face side s, face corner j = iu + 2 iv)
_FACE = np.array(
    [[[_corner_index(a, j & 1, j >> 1, s) for j in range(4)] for s in (0, 1)] for a in range(3)]
)
_BIL = np.array([[1, 0, 0, 0], [-1, 1, 0, 0], [-1, 0, 1, 0], [1, -1, -1, 1]], np.float32)
# bilinear coefficients of face (a, s) from the 8 corners: (3, 2, 4, 8)
_FACE_COEF = np.einsum("ij,asjk->asik", _BIL, np.eye(8, dtype=np.float32)[_FACE])
_AL = _FACE_COEF[:, 0]  # alpha = the t = 0 face
_BE = _FACE_COEF[:, 1] - _FACE_COEF[:, 0]  # beta = top - bottom
_UVT = np.array(K._UVT)  # (3, 3): chart a's (u, v, t) axes
_CHART = np.array(
    [
        [[[_corner_index(a, i, j, k) for k in (0, 1)] for j in (0, 1)] for i in (0, 1)]
        for a in range(3)
    ]
)  # (3, 2, 2, 2): f[iu, iv, it] per chart
# local corner k = iu + 2 iv + 4 it of chart a is the cell's corner _CHART[a, iu, iv, it];
# inverted per chart: the local corner of the cell's corner j
_CORNER_TO_LOCAL = np.argsort(_CHART.transpose(0, 3, 2, 1).reshape(3, 8), axis=1)
_STEP = np.eye(3, dtype=np.int32)  # grid offset of the t = 1 face of chart a


def _normal_and_weight(axis, fu, fv, ft, hh):
    """Unit normal (x, y, z) and ``1/|n|_1`` from local derivatives (0 where they vanish)."""
    gu, gv, gt = fu / hh[..., 0], fv / hh[..., 1], ft / hh[..., 2]
    n1 = jnp.abs(gu) + jnp.abs(gv) + jnp.abs(gt)
    good = n1 > 0
    # mask before sqrt and divisions: no inf derivative at 0, no NaN in a where branch
    n2 = jnp.sqrt(jnp.where(good, gu * gu + gv * gv + gt * gt, 1.0))
    inv = jnp.where(good, 1.0 / n2, 0.0)
    w = jnp.where(good, n2 / jnp.where(good, n1, 1.0), 0.0)
    return K._permute_back(axis, gu * inv, gv * inv, gt * inv), w, good


def _interior_lane(al, be, u, v, hh, oo, axis, fp, params):
    """``w f`` at the surface point of a chart over local ``(u, v)`` (0 if none)."""
    alpha = K._eval_bilinear(al, u, v)
    beta = K._eval_bilinear(be, u, v)
    nz = beta != 0
    t = jnp.where(nz, -alpha / jnp.where(nz, beta, 1.0), 2.0)
    inside = nz & (t >= 0) & (t < 1)
    t = jnp.where(inside, t, 0.5)
    fu = (al[1] + al[3] * v) + t * (be[1] + be[3] * v)
    fv = (al[2] + al[3] * u) + t * (be[2] + be[3] * u)
    normal, w, good = _normal_and_weight(axis, fu, fv, beta, hh)
    point = K._permute_back(axis, oo[0] + hh[0] * u, oo[1] + hh[1] * v, oo[2] + hh[2] * t)
    val = jnp.asarray(fp(jnp.stack(point), jnp.stack(normal), params), jnp.float32)
    return jnp.where(inside & good, w * val, 0.0)


def _interior_lanes(z8, o, s, seeds, cell_uid, cfg):
    """Per-chart tables and the fixed (stop-gradient) proposal points of one cell.

    The rectangle is the chart's exact bounding box, held constant: the
    integral over it of the indicator-weighted integrand only changes where the
    indicator does (the creases), see docs/gradients.md.
    """
    f = jax.lax.stop_gradient(z8)[_CHART]  # (3, 2, 2, 2)
    u0, u1, v0, v1, has = jax.vmap(K._edge_bbox)(f)
    hh, oo = s[_UVT], o[_UVT]  # (3, 3)
    ok = has & (u1 > u0) & (v1 > v0)
    area = jnp.where(ok, hh[:, 0] * hh[:, 1] * (u1 - u0) * (v1 - v0), 0.0)
    n = cfg.batches * cfg.per_region
    lo = jnp.arange(n, dtype=jnp.uint32)[None, :]
    region_id = cell_uid * jnp.uint32(3) + jnp.arange(3, dtype=jnp.uint32)[:, None]
    xi, eta = interior_uniforms(seeds, region_id, lo)
    u = u0[:, None] + (u1 - u0)[:, None] * xi  # (3, n)
    v = v0[:, None] + (v1 - v0)[:, None] * eta
    return u, v, hh, oo, area


def _interior(z8, o, s, seeds, cell_uid, fp, params, cfg, *, grads):
    """Interior term of one cell, per batch.

    ``grads=True``: d/d(corner - level) (B, 8) at fixed ``(u, v)``, with the
    value (B,) and its variance () from the same proposals. ``grads=False``:
    the value (B,), differentiable in params.
    """
    u, v, hh, oo, area = _interior_lanes(z8, o, s, seeds, cell_uid, cfg)
    al = jnp.einsum("aij,j->ai", _AL, z8)
    be = jnp.einsum("aij,j->ai", _BE, z8)
    axis = jnp.arange(3, dtype=jnp.float32)

    def lane(al_, be_, uu, vv, hh_, oo_, ax, p):
        return _interior_lane(al_, be_, uu, vv, hh_, oo_, ax, fp, p)

    per_chart = (0, 0, 0, 0, 0, 0, 0, None)
    lanes = (None, None, 0, 0, None, None, None, None)
    shape = (3, cfg.batches, cfg.per_region)
    if not grads:
        h = jax.vmap(jax.vmap(lane, lanes), per_chart)(al, be, u, v, hh, oo, axis, params)
        return jnp.einsum("a,abk->b", area, h.reshape(shape)) / cfg.per_region
    return _interior_grads(al, be, u, v, hh, oo, area, fp, jax.lax.stop_gradient(params), cfg)


def _surface_partials(fu, fv, ft, t, u, v, hh, oo, fp, params):
    """``h = w f`` at the surface point and its partials in ``(F_u, F_v, F_t, t)``.

    All arrays (3, n) (chart, lane); ``hh``, ``oo`` (3, 3). Without ``f`` the
    partials of ``w = |g|_2 / |g|_1`` (``g`` the world gradient) are written out;
    with ``f`` they come from reverse-mode AD of this small function per lane.
    """
    if isinstance(fp, Integrand) and fp.f is None:
        gu, gv, gt = fu / hh[:, 0, None], fv / hh[:, 1, None], ft / hh[:, 2, None]
        n1 = jnp.abs(gu) + jnp.abs(gv) + jnp.abs(gt)
        good = n1 > 0
        n1 = jnp.where(good, n1, 1.0)
        n2 = jnp.sqrt(jnp.where(good, gu * gu + gv * gv + gt * gt, 1.0))
        a, b = 1.0 / (n2 * n1), n2 / (n1 * n1)
        parts = [
            jnp.where(good, (g * a - jnp.sign(g) * b) / hh[:, k, None], 0.0)
            for k, g in enumerate((gu, gv, gt))
        ]
        return jnp.where(good, n2 / n1, 0.0), *parts, jnp.zeros_like(t)

    def one(fu_, fv_, ft_, t_, u_, v_, h_, o_, ax):
        normal, w, good = _normal_and_weight(ax, fu_, fv_, ft_, h_)
        point = K._permute_back(ax, o_[0] + h_[0] * u_, o_[1] + h_[1] * v_, o_[2] + h_[2] * t_)
        val = jnp.asarray(fp(jnp.stack(point), jnp.stack(normal), params), jnp.float32)
        return jnp.where(good, w * val, 0.0)

    lanes = (0, 0, 0, 0, 0, 0, None, None, None)
    fn = jax.vmap(jax.vmap(jax.value_and_grad(one, argnums=(0, 1, 2, 3)), lanes), (0,) * 9)
    h, parts = fn(fu, fv, ft, t, u, v, hh, oo, jnp.arange(3, dtype=jnp.float32))
    return h, *parts


def _interior_grads(al, be, u, v, hh, oo, area, fp, params, cfg):
    """d(interior term)/d(corner - level) per batch, (B, 8), at fixed ``(u, v)``.

    Also the value per batch (B,) and the variance of the whole estimate ()
    (as :func:`isojax.integrate`'s: within-region variances), from the same lanes.

    With ``F = sum_j z_j phi_j`` and ``t`` solving ``F = 0`` along the chart,
    ``dt/dz_j = -phi_j / F_t`` and ``d(F_u, F_v, F_t)/dz_j = grad phi_j +
    (F_ut, F_vt, 0) dt/dz_j`` (``F_tt = 0``), so each lane's derivative is
    ``H . grad phi_j + T phi_j`` with ``H`` the partials of ``h`` in the local
    gradient and ``T = -(h_t + H_u F_ut + H_v F_vt) / F_t``: four numbers per
    lane, contracted with the 8 trilinear basis functions.
    """

    def c(x, i):
        return x[:, i, None]

    alpha = c(al, 0) + c(al, 1) * u + c(al, 2) * v + c(al, 3) * u * v
    beta = c(be, 0) + c(be, 1) * u + c(be, 2) * v + c(be, 3) * u * v
    nz = beta != 0
    bs = jnp.where(nz, beta, 1.0)
    t = jnp.where(nz, -alpha / bs, 2.0)
    inside = nz & (t >= 0) & (t < 1)
    t = jnp.where(inside, t, 0.5)
    fut, fvt = c(be, 1) + c(be, 3) * v, c(be, 2) + c(be, 3) * u
    fu = c(al, 1) + c(al, 3) * v + t * fut
    fv = c(al, 2) + c(al, 3) * u + t * fvt
    h, hu, hv, ht, htt = _surface_partials(fu, fv, beta, t, u, v, hh, oo, fp, params)
    h, hu, hv, ht = (jnp.where(inside, x, 0.0) for x in (h, hu, hv, ht))
    tt = jnp.where(inside, -(htt + hu * fut + hv * fvt) / bs, 0.0)
    # materialise the per-lane numbers: XLA on CPU would otherwise fuse (and repeat)
    # the whole lane, hashes included, into each of the 8 corner sums below
    h, hu, hv, ht, tt, u, v, t = jax.lax.optimization_barrier((h, hu, hv, ht, tt, u, v, t))
    # trilinear basis (and derivatives) along u, v, t: index 0 -> 1 - x, 1 -> x
    bu, bv, bt = ((1 - x, x) for x in (u, v, t))
    sign = (-1.0, 1.0)  # derivative of (1 - x, x)
    terms = []
    for it in (0, 1):
        for iv in (0, 1):
            for iu in (0, 1):
                terms.append(
                    (sign[iu] * hu * bv[iv] + sign[iv] * hv * bu[iu]) * bt[it]
                    + (sign[it] * ht + tt * bt[it]) * bu[iu] * bv[iv]
                )
    # batch means, reduced along the minor (lane) axis one corner at a time: XLA on
    # CPU is ~15x slower reducing a middle axis of a stacked (3, B, per, 8) array
    shape = (3, cfg.batches, cfg.per_region)
    d = jnp.stack([x.reshape(shape).mean(axis=-1) for x in terms], axis=-1)  # (3, B, 8)
    # a permutation per chart: static column picks, not a one-hot dot
    # (XLA on CPU ran that small batched dot through a transposing copy)
    grads = sum(area[a] * d[a][:, _CORNER_TO_LOCAL[a]] for a in range(3))
    value = jnp.einsum("a,ab->b", area, h.reshape(shape).mean(axis=-1))
    n = cfg.batches * cfg.per_region
    var = jnp.sum(area * area * jnp.var(h, axis=-1, ddof=1)) / n
    return grads, value, var


def _crease_interval(fs, d):
    """Range of the parameter (u for d = 0, v for d = 1) over the crease fs = 0 on a face.

    fs (2, 2) = face values [iu, iv]. Bilinear level curves have monotone
    branches, so the range is that of the crossings on the face's edges.
    """
    qs, ok = [], []
    for i in (0, 1):  # edges along the parameter's axis: the crossing's parameter
        f0, f1 = (fs[0, i], fs[1, i]) if d == 0 else (fs[i, 0], fs[i, 1])
        den = f1 - f0
        qs.append(jnp.clip(-f0 / jnp.where(den != 0, den, 1.0), 0.0, 1.0))
        ok.append((f0 * f1 <= 0) & (den != 0))
    for i in (0, 1):  # edges across it: the crossing sits at parameter i
        f0, f1 = (fs[i, 0], fs[i, 1]) if d == 0 else (fs[0, i], fs[1, i])
        qs.append(jnp.float32(i))
        ok.append(f0 * f1 <= 0)
    qs, ok = jnp.stack(qs), jnp.stack(ok)
    pad = jnp.float32(1e-5)
    q0 = jnp.clip(jnp.min(jnp.where(ok, qs, 2.0)) - pad, 0.0, 1.0)
    q1 = jnp.clip(jnp.max(jnp.where(ok, qs, -1.0)) + pad, 0.0, 1.0)
    return q0, jnp.maximum(q1, q0), jnp.any(ok)


def _face_hash(pos):
    """32-bit hash of a face's grid position and axis, ``pos (..., 4)`` int32."""
    h = triple32(pos[..., 0].astype(jnp.uint32) ^ jnp.uint32(Mix.FACE))
    for k in (1, 2, 3):
        h = triple32(h ^ pos[..., k].astype(jnp.uint32))
    return h


def _crease(z8, o, s, idx, seeds, fp, params, cfg):
    """Crease terms of one cell: d/d(corner - level) per batch, (B, 8).

    Axes: chart a (3), face side s (2: t = 0, t = 1), sub-chart d (2: u given and
    v solved, or v given), lane (B * crease). Nothing here is differentiated.
    """
    z8 = jax.lax.stop_gradient(z8)
    params = jax.lax.stop_gradient(params)
    nb, ns = cfg.batches, cfg.crease
    fs = z8[_FACE]  # (3, 2, 4): face corner values, j = iu + 2 iv
    p = jnp.einsum("ij,asj->asi", _BIL, fs)  # bilinear coefficients (3, 2, 4)
    grid = fs.reshape(3, 2, 2, 2).swapaxes(-1, -2)  # [a, s, iu, iv]
    q0, q1, has = (
        jnp.stack(x, axis=2)
        for x in zip(
            *(jax.vmap(jax.vmap(lambda g, d=d: _crease_interval(g, d)))(grid) for d in (0, 1)),
            strict=True,
        )
    )  # (3, 2, 2) each
    # the same face from both cells sharing it: common random numbers
    pos = idx[None, None, :] + _STEP[:, None, :] * jnp.arange(2, dtype=jnp.int32)[None, :, None]
    axes = jnp.broadcast_to(jnp.arange(3, dtype=jnp.int32)[:, None, None], (3, 2, 1))
    hi = _face_hash(jnp.concatenate([pos, axes], axis=-1))  # (3, 2)
    lane = jnp.arange(2 * nb * ns, dtype=jnp.uint32).reshape(2, nb * ns)
    r = unit(stream(seeds, Stream.CREASE, lane[None, None], hi[:, :, None, None]))
    strat = (jnp.arange(nb * ns) % ns).astype(jnp.float32)[None, None, None, :]
    ex = (Ellipsis, None)
    q = q0[ex] + (q1 - q0)[ex] * (strat + r) / ns  # (3, 2, 2, L)
    d = jnp.arange(2)[None, None, :, None]
    p0, p1, p2, p3 = (p[:, :, i, None, None] for i in range(4))
    num = jnp.where(d == 0, p0 + p1 * q, p0 + p2 * q)
    den = jnp.where(d == 0, p2 + p3 * q, p1 + p3 * q)
    okd = den != 0
    x = jnp.where(okd, -num / jnp.where(okd, den, 1.0), -1.0)
    hit = has[ex] & okd & (x >= 0) & (x <= 1)
    x = jnp.where(hit, x, 0.5)
    u = jnp.where(d == 0, q, x)
    v = jnp.where(d == 0, x, q)
    fu, fv = p1 + p3 * v, p2 + p3 * u
    be = jnp.einsum("aij,j->ai", _BE, z8)[:, None, None, None, :]
    beta = be[..., 0] + be[..., 1] * u + be[..., 2] * v + be[..., 3] * u * v
    hh = s[_UVT][:, None, None, None, :]
    oo = o[_UVT][:, None, None, None, :]
    axis = jnp.arange(3, dtype=jnp.float32)[:, None, None, None]
    side = jnp.arange(2, dtype=jnp.float32)[None, :, None, None]
    normal, w, good = _normal_and_weight(axis, fu, fv, beta, hh)
    l1 = jnp.abs(fu) + jnp.abs(fv)
    ok = hit & good & (l1 > 0) & (beta != 0)
    point = K._permute_back(
        axis,
        oo[..., 0] + hh[..., 0] * u,
        oo[..., 1] + hh[..., 1] * v,
        oo[..., 2] + hh[..., 2] * side,
    )
    if isinstance(fp, Integrand) and fp.f is None:
        val = jnp.float32(1.0)
    else:
        flat = [jnp.broadcast_to(c, u.shape).ravel() for c in (*point, *normal)]
        val = jax.vmap(fp, in_axes=(0, 0, None))(
            jnp.stack(flat[:3], axis=1), jnp.stack(flat[3:], axis=1), params
        )
        val = jnp.asarray(val, jnp.float32).reshape(u.shape)
    sigma = 1.0 - 2.0 * side  # sign(beta) on t = 0, -sign(beta) on t = 1
    coef = (q1 - q0)[ex] * hh[..., 0] * hh[..., 1] * sigma * jnp.sign(beta) * w * val
    coef = jnp.where(ok, coef / jnp.where(ok, l1, 1.0), 0.0)
    # d(c - f_s)/d(corner j) = -(bilinear weight of face corner j at (u, v))
    # batch means along the minor (lane) axis, one face corner at a time (see _interior_grads)
    b = ((1 - u) * (1 - v), u * (1 - v), (1 - u) * v, u * v)
    g = [-(coef * bj).reshape(3, 2, 2, nb, ns).mean(axis=-1).sum(axis=2) for bj in b]
    g = jnp.stack(g, axis=-1)  # (3, 2, B, 4)
    return jnp.einsum("asbj,asjk->bk", g, np.eye(8, dtype=np.float32)[_FACE])


# --------------------------------------------------------------------------
# the whole table, chunked
# --------------------------------------------------------------------------
def _grid_index(origin, size, valid):
    """Integer grid position of each cell, relative to the table's lowest cell."""
    big = jnp.float32(np.inf)
    ref = jnp.min(jnp.where(valid[:, None], origin, big), axis=0)
    ref = jnp.where(jnp.isfinite(ref), ref, 0.0)
    return jnp.round((origin - ref[None, :]) / size).astype(jnp.int32)


def _chunks(cfg, arrays):
    """Cell arrays ``(z, origin, size, valid, index)`` as ``(nchunks, chunk, ...)``, padded.

    Padding cells are invalid (size 1, so nothing divides by 0), and a chunk
    counter is appended for the cells' random streams.
    """
    m = arrays[0].shape[0]
    nchunks = -(-m // cfg.chunk)
    pad = nchunks * cfg.chunk - m
    fills = (0.0, 0.0, 1.0, False, 0)

    def prep(x, fill):
        if pad:
            x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])
        return x.reshape((nchunks, cfg.chunk) + x.shape[1:])

    xs = tuple(prep(x, fl) for x, fl in zip(arrays, fills, strict=True))
    return xs + (jnp.arange(nchunks, dtype=jnp.uint32),)


def map_valid_chunks(fn, xs, valid):
    """``jax.lax.map(fn, xs)`` over only the chunks up to the last valid cell.

    ``xs`` are ``(nchunks, chunk, ...)`` arrays and ``valid`` the ``(nchunks *
    chunk,)``-or-shorter cell mask; the outputs of the chunks after the last valid
    cell are zeros, which is what ``fn`` gives for all-invalid chunks, so the
    result equals ``lax.map``'s while a bucketed table's padding costs nothing. A
    loop with a traced trip count: forward mode and ``vmap`` only, not reverse.
    """
    nchunks, chunk = xs[0].shape[:2]
    last = jnp.max(jnp.where(valid, jnp.arange(valid.shape[0], dtype=jnp.int32) + 1, 0))
    todo = (last + chunk - 1) // chunk
    first = jax.tree_util.tree_map(lambda x: x[0], xs)
    out = jax.eval_shape(fn, first)
    init = jax.tree_util.tree_map(lambda o: jnp.zeros((nchunks,) + o.shape, o.dtype), out)

    def body(i, acc):
        y = fn(jax.tree_util.tree_map(lambda x: jax.lax.dynamic_index_in_dim(x, i, 0, False), xs))
        return jax.tree_util.tree_map(
            lambda a, b: jax.lax.dynamic_update_index_in_dim(a, b, i, 0), acc, y
        )

    return jax.lax.fori_loop(0, todo, body, init)


def corner_grads(seeds, corners, origin, size, level, valid, params, fp, cfg):
    """Per-batch estimates of d(value)/d(corners) (B, M, 8) (d/d level = -sum).

    Also the interior value per batch (B,) and its variance (), from the same
    proposals as :func:`isojax.integrate` when ``cfg.batches == 1``.
    """
    z = (corners - level).astype(jnp.float32)
    idx = _grid_index(origin, size, valid)

    def fn(zc, oc, sc, vc, ic, ci):
        uid = ci * jnp.uint32(cfg.chunk) + jnp.arange(cfg.chunk, dtype=jnp.uint32)

        def one(z8, o, s, v, i, u):
            g, val, var = _interior(z8, o, s, seeds, u, fp, params, cfg, grads=True)
            if cfg.crease:
                g = g + _crease(z8, o, s, i, seeds, fp, params, cfg)
            return jnp.where(v, g, 0.0), jnp.where(v, val, 0.0), jnp.where(v, var, 0.0)

        g, val, var = jax.vmap(one)(zc, oc, sc, vc, ic, uid)
        return g, jnp.sum(val, axis=0), jnp.sum(var)

    m = corners.shape[0]
    xs = _chunks(cfg, (z, origin.astype(jnp.float32), size.astype(jnp.float32), valid, idx))
    g, val, var = map_valid_chunks(lambda x: fn(*x), xs, valid)  # (nchunks, chunk, B, 8), ...
    g = g.reshape((-1,) + g.shape[2:])[:m]
    return jnp.moveaxis(g, 1, 0), jnp.sum(val, axis=0), jnp.sum(var)


def interior_value(seeds, corners, origin, size, level, valid, params, fp, cfg):
    """Per-batch interior estimates of the value (B,), differentiable in ``params`` only."""
    z = jax.lax.stop_gradient((corners - level).astype(jnp.float32))
    idx = jnp.zeros(origin.shape, jnp.int32)

    def fn(zc, oc, sc, vc, ic, ci):
        uid = ci * jnp.uint32(cfg.chunk) + jnp.arange(cfg.chunk, dtype=jnp.uint32)

        def one(z8, o, s, v, u):
            val = _interior(z8, o, s, seeds, u, fp, params, cfg, grads=False)
            return jnp.where(v, val, 0.0)

        return jnp.sum(jax.vmap(one)(zc, oc, sc, vc, uid), axis=0)

    xs = _chunks(cfg, (z, origin.astype(jnp.float32), size.astype(jnp.float32), valid, idx))
    return jnp.sum(jax.lax.map(lambda x: fn(*x), xs), axis=0)


def proposals_per_region(n: int, cells: int, *, batches: int, bucketed: bool) -> int:
    """Interior proposals per (cell, chart) region and batch for ``n`` over ``cells`` cells.

    ``bucketed``: rounded up to a size bucket (:func:`isojax._kernels.bucket`, at most
    1.5x), so that eager calls on new data of a similar size reuse their executables.
    """
    per = max(1, -(-n // (3 * max(cells, 1) * batches)))
    if batches == 1:
        per = max(2, per)
    return K.bucket(per, (1, 1.5)) if bucketed else per


def make_config(m: int, per: int, *, batches: int, crease: int | None = None) -> GradConfig:
    """Sizes for ``per`` interior proposals per region and batch over ``m`` table slots."""
    ns = crease if crease is not None else max(1, -(-per // 2))
    lanes = batches * max(3 * per, 12 * ns)
    chunk = max(1, min(m, _LANES_PER_CHUNK // lanes))
    return GradConfig(per_region=per, crease=ns, batches=batches, chunk=chunk)
