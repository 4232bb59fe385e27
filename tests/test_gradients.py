"""Gradients of Monte Carlo surface integrals: finite differences, closed forms, autodiff.

References are independent of isojax: a float64 quadrature of the same
trilinear interpolant (exact chart domains, Gauss–Legendre between every
breakpoint) differenced centrally, the closed-form area of a plane in a box,
and central differences of converged area estimates. Comparisons are z-scores
against the estimator's reported standard errors, with fixed keys.
"""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import isojax
from isojax.integrate import _estimate_grad

R = 0.4  # sphere radius (normalised units)
H8 = 1.0 / 7.0  # spacing of the 8^3 volumes (unit cube)


# --------------------------------------------------------------------------
# oracle: ∫ f dA per cell by quadrature (float64, no isojax code)
# --------------------------------------------------------------------------
_UVT = ((1, 2, 0), (0, 2, 1), (0, 1, 2))


def _bilinear(f00, f10, f01, f11):
    return np.stack([f00, f10 - f00, f01 - f00, f11 - f10 - f01 + f00], axis=-1)


def _coef(c, i, nd):
    """Coefficient i of bilinear coefficients c (C, 4), with nd trailing axes."""
    return c[(slice(None), i) + (None,) * nd]


def _eval(c, u, v, nd):
    return _coef(c, 0, nd) + _coef(c, 1, nd) * u + (_coef(c, 2, nd) + _coef(c, 3, nd) * u) * v


def _root(c0, c1):
    ok = c1 != 0
    return np.where(ok, -c0 / np.where(ok, c1, 1.0), np.nan)


def cell_integrals(z, origin, h, f=None, k=10):
    """∫ f dA over {F = 0} in each cell; z (C, 8) corner values less the level.

    Chart a with the partition of unity n_a**2 has the integrand |n_a| f over
    {0 <= -alpha/beta < 1}; for fixed u, alpha, beta and alpha + beta are
    linear in v, so the domain is a union of v-intervals with known ends. The
    outer u integral is split wherever those ends cross 0, 1, infinity or each
    other, so each panel is analytic and Gauss–Legendre converges fast.
    """
    z = np.asarray(z, np.float64)
    nc = z.shape[0]
    xg, wg = np.polynomial.legendre.leggauss(k)
    xg, wg = (xg + 1) / 2, wg / 2
    block = np.transpose(z.reshape(nc, 2, 2, 2), (0, 3, 2, 1))  # [dx, dy, dz]
    total = np.zeros(nc)
    for ax in _UVT:
        fb = np.transpose(block, (0, 1 + ax[0], 1 + ax[1], 1 + ax[2]))  # [iu, iv, it]
        al = _bilinear(fb[:, 0, 0, 0], fb[:, 1, 0, 0], fb[:, 0, 1, 0], fb[:, 1, 1, 0])
        top = _bilinear(fb[:, 0, 0, 1], fb[:, 1, 0, 1], fb[:, 0, 1, 1], fb[:, 1, 1, 1])
        be = top - al
        hu, hv, ht = h[ax[0]], h[ax[1]], h[ax[2]]
        bps = []
        for c in (al, be, top):  # ends at v = 0, v = 1, and v -> infinity
            bps += [_root(c[:, 0], c[:, 1]), _root(c[:, 0] + c[:, 2], c[:, 1] + c[:, 3])]
            bps.append(_root(c[:, 2], c[:, 3]))
        for p, q in ((al, be), (al, top), (be, top)):  # two ends meet: a quadratic in u
            c0 = p[:, 0] * q[:, 2] - q[:, 0] * p[:, 2]
            c1 = p[:, 0] * q[:, 3] + p[:, 1] * q[:, 2] - q[:, 0] * p[:, 3] - q[:, 1] * p[:, 2]
            c2 = p[:, 1] * q[:, 3] - q[:, 1] * p[:, 3]
            disc = c1 * c1 - 4 * c2 * c0
            sq = np.sqrt(np.maximum(disc, 0.0))
            quad = (c2 != 0) & (disc >= 0)
            d2 = np.where(quad, 2 * c2, 1.0)
            bps += [
                np.where(quad, (-c1 + sq) / d2, _root(c0, c1)),
                np.where(quad, (-c1 - sq) / d2, np.nan),
            ]
        bp = np.stack(bps, axis=1)
        bp = np.where((bp > 0) & (bp < 1), bp, 1.0)
        bp = np.sort(np.concatenate([np.zeros((nc, 1)), bp, np.ones((nc, 1))], axis=1), axis=1)
        u = bp[:, :-1, None] + np.diff(bp, axis=1)[..., None] * xg  # (C, panels, k)
        wu = np.diff(bp, axis=1)[..., None] * wg

        # v at which alpha, beta, alpha + beta vanish, for each u node
        ends = [
            np.clip(
                np.nan_to_num(
                    _root(_eval(c, u, 0.0, 2), _eval(c, u, 1.0, 2) - _eval(c, u, 0.0, 2))
                ),
                0,
                1,
            )
            for c in (al, be, top)
        ]
        vs = np.sort(np.stack([np.zeros_like(u), *ends, np.ones_like(u)], axis=-1), axis=-1)
        v = vs[..., :-1, None] + np.diff(vs, axis=-1)[..., None] * xg  # (C, panels, k, 4, k)
        wv = np.diff(vs, axis=-1)[..., None] * wg
        uu = u[..., None, None]

        alpha, beta = _eval(al, uu, v, 4), _eval(be, uu, v, 4)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -alpha / beta
        inside = (beta != 0) & (t >= 0) & (t < 1)
        t = np.where(inside, t, 0.5)
        fu = _coef(al, 1, 4) + _coef(al, 3, 4) * v + t * (_coef(be, 1, 4) + _coef(be, 3, 4) * v)
        fv = _coef(al, 2, 4) + _coef(al, 3, 4) * uu + t * (_coef(be, 2, 4) + _coef(be, 3, 4) * uu)
        g = np.stack([fu / hu, fv / hv, beta / ht], axis=-1)
        gn = np.linalg.norm(g, axis=-1)
        good = inside & (gn > 0)
        gn = np.where(good, gn, 1.0)
        integrand = np.where(good, np.abs(g[..., 2]) / gn, 0.0)
        if f is not None:
            loc, nrm = [None] * 3, [None] * 3
            loc[ax[0]], loc[ax[1]], loc[ax[2]] = uu * hu + 0 * v, v * hv, t * ht
            for i in range(3):
                nrm[ax[i]] = g[..., i] / gn
            pts = np.stack(loc, axis=-1) + origin[:, None, None, None, None, :]
            integrand = integrand * np.where(good, f(pts, np.stack(nrm, axis=-1)), 0.0)
        total += hu * hv * np.einsum("cpk,cpkjl,cpkjl->c", wu, wv, integrand)
    return total


_OFFSETS = np.array([(dx, dy, dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])


def _boundary_cells(values, h, level):
    """Corner values (less the level), grid positions and origins of cells near the level."""
    cells = np.stack(
        np.meshgrid(*[np.arange(s - 1) for s in values.shape], indexing="ij"), -1
    ).reshape(-1, 3)
    pos = cells[:, None, :] + _OFFSETS[None]
    z = values[pos[..., 0], pos[..., 1], pos[..., 2]].astype(np.float64) - level
    keep = (z.min(axis=1) < 1e-3) & (z.max(axis=1) > -1e-3)
    return z[keep], pos[keep], cells[keep] * h


def oracle_integral(values, h, level=0.0, f=None):
    z, _, origin = _boundary_cells(values, h, level)
    return float(cell_integrals(z, origin, np.full(3, h), f).sum())


def oracle_gradient(values, h, level=0.0, f=None, step=1e-4):
    """Central differences of the quadrature with respect to every grid value."""
    z, pos, origin = _boundary_cells(values, h, level)
    hh = np.full(3, h)
    grad = np.zeros(values.shape)
    for j in range(8):
        e = np.zeros(8)
        e[j] = step
        d = cell_integrals(z + e, origin, hh, f) - cell_integrals(z - e, origin, hh, f)
        np.add.at(grad, tuple(pos[:, j].T), d / (2 * step))
    return grad, float(cell_integrals(z, origin, hh, f).sum())


def bumpy_sphere(seed):
    """8^3 sphere distance field (radius 0.3) plus i.i.d. noise: a random wavy surface."""
    g = np.arange(8) * H8 - 0.5
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    noise = np.random.default_rng(seed).normal(size=x.shape)
    return (np.sqrt(x * x + y * y + z * z) - 0.3 + 0.06 * noise).astype(np.float32)


def f_point_normal(p, n):
    """An integrand that depends on the point and on the normal."""
    return 1.0 + p[..., 0] ** 2 + 0.5 * n[..., 2]


def z_scores(est, ref, se):
    on = se > 0
    assert np.all(est[~on] == 0), "an entry without samples must be exactly 0"
    return (est[on] - ref[on]) / se[on]


def assert_calibrated(z):
    """All |z| < 4.5 (a few hundred entries), at most 2 % beyond 3, mean z^2 in [0.6, 1.6]."""
    assert np.max(np.abs(z)) < 4.5, np.sort(np.abs(z))[-5:]
    assert np.mean(np.abs(z) > 3) <= 0.02
    assert 0.6 < np.mean(z * z) < 1.6, np.mean(z * z)


# --------------------------------------------------------------------------
# the oracle itself
# --------------------------------------------------------------------------
def test_oracle_plane_and_hyperbolic_cell():
    plane = np.array([0, 1, 1, 2, 1, 2, 2, 3.0]) - 1.5  # x + y + z = 1.5 in the unit cube
    one = cell_integrals(plane[None], np.zeros((1, 3)), np.ones(3))
    np.testing.assert_allclose(one, 3 * np.sqrt(3) / 4, rtol=1e-12)
    hyp = isojax.examples.hyperbolic_cell().values.transpose(2, 1, 0).ravel() - 0.25
    area = cell_integrals(hyp[None], np.zeros((1, 3)), np.ones(3), k=16)
    np.testing.assert_allclose(area, 1.1320903933, rtol=1e-9)


# --------------------------------------------------------------------------
# d(area)/d(level) on sphere distance fields
# --------------------------------------------------------------------------
# Every call below on one grid shares one table capacity and one n, so that
# the compiled estimators are reused (compilation dominates this file's time).
SPHERE = {32: 3800, 64: 15500}  # size -> table capacity (levels -0.05 .. 0.05)
N_SPHERE = 4_000_000
DELTA = 0.05


@functools.cache
def sphere_fd(size):
    """Central difference of the area in the level, and its standard error.

    The area of |p| - R = c is 4 pi (R + c)^2: a central difference has no
    truncation error, so a wide step is fine (the interpolant adds O(h^2)).
    """
    vol = isojax.examples.sphere(size, radius=R)
    keys = jax.random.split(jax.random.key(7), 2)
    ests = [
        isojax.integrate(k, isojax.isosurface(vol, c, capacity=SPHERE[size]), N_SPHERE)
        for k, c in zip(keys, (DELTA, -DELTA), strict=True)
    ]
    fd = (float(ests[0].value) - float(ests[1].value)) / (2 * DELTA)
    se = np.hypot(float(ests[0].stderr), float(ests[1].stderr)) / (2 * DELTA)
    return fd, se


def sphere_level_gradient(key, size, crease=None):
    vol = isojax.examples.sphere(size, radius=R)
    args = (key, vol, 0.0, N_SPHERE, None, None, SPHERE[size], 16)
    return _estimate_grad(*args, crease=crease)[1]


@pytest.mark.parametrize("size", [32, 64])
def test_level_gradient_sphere_matches_finite_difference(key, size):
    g = sphere_level_gradient(key, size)
    fd, fd_se = sphere_fd(size)
    se = np.hypot(float(g.level_stderr), fd_se)
    assert float(g.level_stderr) < 0.002 * 8 * np.pi * R
    assert abs(float(g.level) - fd) < 3 * se, (float(g.level), fd, se)
    # and it approaches 8 pi R (O(h^2) shape error of the interpolant)
    assert abs(float(g.level) - 8 * np.pi * R) < 0.003 * 8 * np.pi * R


def test_negative_control_without_crease_terms(key):
    """Dropping the crease terms (the pathwise derivative) fails the same test by far."""
    g = sphere_level_gradient(key, 32, crease=0)
    fd, fd_se = sphere_fd(32)
    se = np.hypot(float(g.level_stderr), fd_se)
    assert abs(float(g.level) - fd) > 20 * se
    assert float(g.level) < 0.5 * fd


# --------------------------------------------------------------------------
# every grid value of random 8^3 volumes
# --------------------------------------------------------------------------
CAP8 = 343  # every cell of an 8^3 volume: one compiled shape for all of them
N8 = 2_000_000


def grad8(key, values, level=0.0, f=None, params=None, crease=None):
    vol = isojax.Volume(values, spacing=H8, origin=0.0)
    return _estimate_grad(key, vol, level, N8, f, params, CAP8, 16, crease=crease)


@pytest.mark.parametrize("f", [None, f_point_normal], ids=["area", "f"])
def test_grid_value_gradients_match_finite_differences(key, f):
    values = bumpy_sphere(0)
    ref, total = oracle_gradient(values, H8, f=f)
    est, g = grad8(key, values, f=f)
    assert abs(float(est.value) - total) < 3 * float(est.stderr)
    z = z_scores(np.asarray(g.values), ref, np.asarray(g.values_stderr))
    assert z.size > 200
    assert_calibrated(z)
    zl = (float(g.level) + ref.sum()) / float(g.level_stderr)  # d/d level = -sum
    assert abs(zl) < 3


def test_negative_control_grid_values(key):
    values = bumpy_sphere(0)
    ref, _ = oracle_gradient(values, H8)
    _, g = grad8(key, values, crease=0)
    z = z_scores(np.asarray(g.values), ref, np.asarray(g.values_stderr))
    assert np.mean(z * z) > 100


# --------------------------------------------------------------------------
# planes: closed form
# --------------------------------------------------------------------------
def plane_area(g, c):
    """Area of {g . x = c} in the unit cube (g > 0), and its gradient in (g, c).

    The volume below the plane is sum_v s_v (c - g.v)_+^3 / (6 g1 g2 g3) over
    the cube's vertices v, s_v = (-1)^|v|; the area is |g| times its c-derivative.
    """
    g = np.asarray(g, np.float64)
    verts = np.array(list(itertools.product((0, 1), repeat=3)), np.float64)
    s = (-1.0) ** verts.sum(axis=1)
    r = np.maximum(c - verts @ g, 0.0)
    p, norm = np.prod(g), np.linalg.norm(g)
    sq = np.sum(s * r * r)
    area = norm * sq / (2 * p)
    d_c = norm * np.sum(s * r) / p
    d_g = g / norm * sq / (2 * p) - area / g - norm / p * (s * r) @ verts
    return area, d_g, d_c


# --------------------------------------------------------------------------
# autodiff composition: jax.grad, jax.jacfwd, jit, vmap, params, closures
# --------------------------------------------------------------------------
def traced_area(values, level, key):
    """The issue's loss: area through a traced table (values and level traced)."""
    vol = isojax.Volume(values, spacing=H8, origin=0.0)
    return isojax.integrate(key, isojax.isosurface(vol, level, capacity=CAP8), N8).value


grad_area = jax.grad(traced_area, argnums=(0, 1))
batched_grad = jax.jit(jax.vmap(grad_area, (None, None, 0)))  # over keys


def test_grad_and_jacfwd_match_oracle_and_each_other(key):
    values = bumpy_sphere(1)
    ref, _ = oracle_gradient(values, H8)
    rev, rev_c = grad_area(jnp.asarray(values), jnp.float32(0.0), key)
    fwd, fwd_c = jax.jacfwd(traced_area, argnums=(0, 1))(jnp.asarray(values), jnp.float32(0.0), key)
    np.testing.assert_allclose(np.asarray(rev), np.asarray(fwd), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(rev_c), float(fwd_c), rtol=1e-4)
    np.testing.assert_allclose(float(rev_c), -float(jnp.sum(rev)), rtol=1e-4)
    # one estimate at the same n and table size as integrate_grad's: same spread
    _, g = grad8(jax.random.fold_in(key, 2), values)
    z = z_scores(np.asarray(rev), ref, np.asarray(g.values_stderr))
    assert_calibrated(z)


def test_jit_and_vmap_compose(key):
    values = jnp.asarray(bumpy_sphere(1))
    keys = jax.random.split(key, 8)
    batched = batched_grad(values, jnp.float32(0.0), keys)
    for i in range(2):
        dv, dc = grad_area(values, jnp.float32(0.0), keys[i])
        np.testing.assert_allclose(np.asarray(batched[0][i]), np.asarray(dv), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(float(batched[1][i]), float(dc), rtol=1e-4)


def test_params_and_closures(key):
    values = bumpy_sphere(2)

    def f(p, nrm, th):
        return th["a"] * p[0] + th["b"] * nrm[2] ** 2

    th = {"a": jnp.float32(2.0), "b": jnp.float32(-1.0)}
    # the integral is linear in (a, b): its gradient is (∫ x dA, ∫ n_z^2 dA)
    ref_x = oracle_integral(values, H8, f=lambda p, nrm: p[..., 0])
    ref_z = oracle_integral(values, H8, f=lambda p, nrm: nrm[..., 2] ** 2)
    _, g = grad8(key, values, f=f, params=th)
    # batch-means errors are t-distributed (15 dof): 4 se is a two-sided p ~ 1e-3
    assert abs(float(g.params["a"]) - ref_x) < 4 * float(g.params_stderr["a"])
    assert abs(float(g.params["b"]) - ref_z) < 4 * float(g.params_stderr["b"])
    # a value that f closes over, under jax.grad (same table and n)
    surf = isojax.isosurface(isojax.Volume(values, spacing=H8, origin=0.0), 0.0, capacity=CAP8)
    ds = jax.grad(lambda s: isojax.integrate(key, surf, N8, lambda p, nrm: s * p[0]).value)(3.0)
    assert abs(float(ds) - ref_x) < 4 * float(g.params_stderr["a"])


def test_plane_matches_closed_form(key):
    """Linear data g . x on the 8^3 grid of the unit cube, level c: area, d/dc, d/dg."""
    gvec, c = np.array([0.53, 0.81, 1.13]), 1.0
    x = np.stack(np.meshgrid(*[np.arange(8) * H8] * 3, indexing="ij"), -1)
    values = (x @ gvec).astype(np.float32)
    area, d_g, d_c = plane_area(gvec, c)
    est, g = grad8(key, values, c)
    assert abs(float(est.value) - area) < 3 * float(est.stderr) + 1e-6
    assert abs(float(g.level) - d_c) < 3 * float(g.level_stderr), (float(g.level), d_c)
    # d/dg = sum_i dA/dv_i x_i, from jax.grad over 8 keys (t-test, 7 dof: 4 se)
    before = batched_grad._cache_size()
    dv, dc = batched_grad(jnp.asarray(values), jnp.float32(c), jax.random.split(key, 8))
    if before:  # compiled by test_jit_and_vmap_compose: new values and level, no retrace
        assert batched_grad._cache_size() == before
    dg = np.einsum("kijl,ijld->kd", np.asarray(dv), x)
    mean, se = dg.mean(axis=0), dg.std(axis=0, ddof=1) / np.sqrt(len(dg))
    assert np.all(np.abs(mean - d_g) < 4 * se), (mean, d_g, se)
    assert abs(np.mean(np.asarray(dc)) - d_c) < 4 * np.std(np.asarray(dc), ddof=1) / np.sqrt(8)


def test_value_is_integrates_estimator_on_the_gradients_proposals(key):
    """integrate_grad's value: integrate's own estimate from the gradient's seeds.

    With n = 3 cells batches, each region has one proposal per batch; integrate
    with 16 per region on the gradient's seeds draws the very same points.
    """
    from isojax._streams import Salt, derive

    vol = isojax.examples.sphere(24, radius=0.3)
    surf = isojax.isosurface(vol, 0.0)
    n = 3 * surf.num_boundary_cells * 16
    est, _ = isojax.integrate_grad(key, vol, 0.0, n)
    same = isojax.integrate(derive(key, Salt.GRADIENT), surf, n)
    assert int(est.n) == int(same.n) == n
    np.testing.assert_allclose(float(est.value), float(same.value), rtol=1e-5)
    np.testing.assert_allclose(float(est.stderr), float(same.stderr), rtol=1e-4)
    # control: integrate on the caller's key draws other points
    other = isojax.integrate(key, surf, n)
    assert abs(float(other.value) - float(est.value)) > 1e-4 * float(est.value)
    assert abs(float(other.value) - float(est.value)) < 5 * float(est.stderr)


def test_large_grid_scatter_path_equals_row_scatter(key, monkeypatch):
    """Grids too large for one (node, batch) scatter take one batch at a time: the
    same means and standard errors."""
    import sys

    I = sys.modules["isojax.integrate"]  # (isojax.integrate is the function)
    values = bumpy_sphere(0)
    _, a = grad8(key, values)
    monkeypatch.setattr(I, "_ROW_SCATTER_MAX", 0)
    statics = ("shape", "fp", "cfg", "with_params")
    fresh = jax.jit(I._integrate_grad.__wrapped__, static_argnames=statics)
    monkeypatch.setattr(I, "_integrate_grad", fresh)
    _, b = grad8(key, values)
    np.testing.assert_allclose(np.asarray(a.values), np.asarray(b.values), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(a.values_stderr), np.asarray(b.values_stderr), rtol=1e-4, atol=1e-7
    )
    assert float(np.abs(np.asarray(a.values)).max()) > 0


# --------------------------------------------------------------------------
# bad input and degenerate data
# --------------------------------------------------------------------------
def test_bad_input(key):
    vol = isojax.examples.sphere(8, radius=0.3)
    surf = isojax.isosurface(vol, 0.0)
    with pytest.raises(TypeError, match="Volume"):
        isojax.integrate_grad(key, surf, 0.0, 1000)
    for b in (1, 0, 2.5, True):
        with pytest.raises(ValueError, match="batches"):
            isojax.integrate_grad(key, vol, 0.0, 1000, batches=b)
    with pytest.raises(ValueError, match="give f"):
        isojax.integrate_grad(key, vol, 0.0, 1000, params={"a": 1.0})
    with pytest.raises(TypeError, match="floating-point"):
        isojax.integrate_grad(key, vol, 0.0, 1000, lambda p, n, t: t, params=jnp.int32(1))
    with pytest.raises(ValueError, match="n must be"):
        isojax.integrate_grad(key, vol, 0.0, 0)
    with pytest.raises(TypeError, match="f must be"):
        isojax.integrate_grad(key, vol, 0.0, 1000, f=3.0)
    with pytest.raises(ValueError, match="weights='continuous'"):
        jax.grad(
            lambda c: (
                isojax.integrate(
                    key, isojax.isosurface(vol, c, capacity=300), 1000, weights="step"
                ).value
            )
        )(0.0)


def test_no_nan_on_flat_and_degenerate_cells(key):
    # integer plateaus: whole faces and cells at the level, constant regions
    values = np.zeros((8, 8, 8), np.float32)
    values[3:, :, :] = 1.0
    values[5:, 2:6, 2:6] = 2.0
    values[:, :, 7] = 1.0
    for level in (0.0, 1.0, 0.5):  # exactly at grid values (traced: not nudged), and between
        dv, dc = grad_area(jnp.asarray(values), jnp.float32(level), key)
        assert np.all(np.isfinite(np.asarray(dv))) and np.isfinite(float(dc))
        _, g = grad8(key, values, level)
        for x in (g.values, g.values_stderr, g.level, g.level_stderr):
            assert np.all(np.isfinite(np.asarray(x)))
    # an empty surface: zeros, under jax.grad too
    _, g = grad8(key, values, 5.0)
    assert float(g.level) == 0 and not np.any(np.asarray(g.values))
    dv, dc = grad_area(jnp.asarray(values), jnp.float32(5.0), key)
    assert float(dc) == 0 and not np.any(np.asarray(dv))
