"""Monte Carlo integration: analytic areas, standard errors, jit/vmap batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import isojax

HYPERBOLIC_AREA = 1.1320903933


@pytest.mark.parametrize("weights", ["continuous", "step"])
@pytest.mark.parametrize("regions", ["bbox", "face"])
def test_hyperbolic_cylinder_area(key, weights, regions):
    surf = isojax.isosurface(isojax.examples.hyperbolic_cell(), 0.25)
    est = isojax.integrate(key, surf, 200_000, weights=weights, regions=regions)
    assert 0 < float(est.stderr) < 0.01
    assert abs(float(est.value) - HYPERBOLIC_AREA) < 3 * float(est.stderr)


def test_plane_area_and_integrand(key):
    surf = isojax.isosurface(isojax.examples.plane_cell(), 1.5)
    est = isojax.integrate(key, surf, 100_000)
    assert abs(float(est.value) - 3 * np.sqrt(3) / 4) < 3 * float(est.stderr) + 1e-6
    # ∫ x dA over the plane patch = centroid x (0.5 by symmetry) times the area
    ex = isojax.integrate(key, surf, 100_000, f=lambda p, n: p[0])
    assert abs(float(ex.value) - 0.5 * 3 * np.sqrt(3) / 4) < 3 * float(ex.stderr) + 1e-6
    # the normal is (1, 1, 1)/sqrt(3) everywhere: ∫ n_z dA = area / sqrt(3), exactly
    nz = isojax.integrate(key, surf, 100_000, f=lambda p, n: n[2])
    np.testing.assert_allclose(float(nz.value), float(est.value) / np.sqrt(3), rtol=1e-5)


def test_stderr_is_calibrated(key):
    """Across independent keys the spread of estimates matches the reported stderr."""
    surf = isojax.isosurface(isojax.examples.torus(24), 0.0)
    keys = jax.random.split(key, 40)
    ests = [isojax.integrate(k, surf, 20_000) for k in keys]
    vals = np.array([float(e.value) for e in ests])
    se = np.mean([float(e.stderr) for e in ests])
    ratio = vals.std(ddof=1) / se
    assert 0.6 < ratio < 1.5


def test_sphere_area_converges(key):
    r = 0.4
    areas = []
    for n in (24, 48, 96):
        surf = isojax.isosurface(isojax.examples.sphere(n, radius=r), 0.0)
        areas.append(float(isojax.integrate(key, surf, 400_000).value))
    err = np.abs(np.array(areas) - 4 * np.pi * r**2)
    assert err[2] < 0.005 * 4 * np.pi * r**2
    assert err[2] < err[0]


def test_sample_acceptance_estimates_the_same_area(key):
    surf = isojax.isosurface(isojax.examples.torus(48), 0.0)
    _, info = isojax.sample(key, surf, 200_000)
    via_sample = info.proposal_mass * info.accepted / info.proposals
    est = isojax.integrate(key, surf, 400_000)
    assert abs(via_sample - float(est.value)) < 0.01 * float(est.value)


def test_vmap_over_levels_matches_loop(key):
    vol = isojax.examples.sphere(40, radius=0.3)
    levels = jnp.array([-0.05, 0.0, 0.05, 0.1])
    cap = 12_000

    def area(c):
        return isojax.integrate(key, isojax.isosurface(vol, c, capacity=cap), 400_000)

    batched = jax.jit(jax.vmap(area))(levels)
    assert not np.any(np.asarray(batched.value) != np.asarray(batched.value))  # no NaN
    for i, c in enumerate(np.asarray(levels)):
        one = isojax.integrate(key, isojax.isosurface(vol, float(c), capacity=cap), 400_000)
        np.testing.assert_allclose(float(batched.value[i]), float(one.value), rtol=2e-5)
        exact = 4 * np.pi * (0.3 + float(c)) ** 2  # level c of |p| - r: radius r + c
        # Monte Carlo error plus the O(h^2) shape error of the interpolant (< 0.5 % here)
        assert abs(float(one.value) - exact) < 3 * float(one.stderr) + 0.005 * exact


def test_vmap_over_volumes(key):
    radii = [0.2, 0.3, 0.4]
    stack = jnp.stack([jnp.asarray(isojax.examples.sphere(32, radius=r).values) for r in radii])
    spacing = isojax.examples.sphere(32).spacing

    @jax.jit
    @jax.vmap
    def area(values):
        surf = isojax.isosurface(isojax.Volume(values, spacing=spacing), 0.0, capacity=8000)
        return isojax.integrate(key, surf, 50_000).value

    out = np.asarray(area(stack))
    np.testing.assert_allclose(out, 4 * np.pi * np.array(radii) ** 2, rtol=0.02)


def test_capacity_overflow_gives_nan_under_jit(key):
    vol = isojax.examples.sphere(24)
    est = jax.jit(lambda c: isojax.integrate(key, isojax.isosurface(vol, c, capacity=10), 1000))(
        0.0
    )
    assert np.isnan(float(est.value))
    with pytest.raises(ValueError, match="capacity"):
        isojax.isosurface(vol, 0.0, capacity=10)


def test_empty_surface_integrates_to_zero(key):
    surf = isojax.isosurface(isojax.examples.sphere(16), 5.0)
    assert surf.is_empty
    est = isojax.integrate(key, surf, 1000)
    assert float(est.value) == 0.0 and float(est.stderr) == 0.0


def test_integrate_no_retrace_same_shape(key):
    from isojax.integrate import _integrate

    s1 = isojax.isosurface(isojax.examples.sphere(20, radius=0.3), 0.0, capacity=3000)
    s2 = isojax.isosurface(isojax.examples.sphere(20, radius=0.35), 0.0, capacity=3000)
    isojax.integrate(key, s1, 10_000)
    before = _integrate._cache_size()
    isojax.integrate(key, s2, 10_000)
    assert _integrate._cache_size() == before
