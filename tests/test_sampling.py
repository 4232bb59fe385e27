"""Statistical tests of the sampler: each must fail for a biased sampler."""

import itertools

import _oracles as O
import jax
import numpy as np
import pytest
from scipy import integrate as spi
from scipy import stats

import isojax
from isojax import _kernels as K

OPTIONS = list(itertools.product(("continuous", "step"), ("face", "bbox", "tiles")))
# Fixed keys make every test deterministic. With ~80 tests at 1e-4 a correct
# sampler fails one with probability < 1 %; every negative control sits below 1e-6.
P_MIN = 1e-4


def _unit_surface(corners, level=0.0):
    vals = np.zeros((2, 2, 2), np.float32)
    c = np.asarray(corners, np.float32)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                vals[dx, dy, dz] = c[dx + 2 * dy + 4 * dz]
    return isojax.isosurface(isojax.Volume(vals), level)


# ---------------------------------------------------------------- plane
def _plane_x_cdf(x):
    x = np.asarray(x)
    lo = (0.5 * x + 0.5 * x**2) / 0.75
    hi = (0.375 + 1.5 * (x - 0.5) - 0.5 * (x**2 - 0.25)) / 0.75
    return np.where(x < 0.5, lo, hi)


@pytest.mark.parametrize("weights,regions", OPTIONS)
def test_plane_on_surface_and_marginal(key, weights, regions):
    surf = isojax.isosurface(isojax.examples.plane_cell(), 1.5)
    pts, info = isojax.sample(key, surf, 20_000, weights=weights, regions=regions)
    assert pts.shape == (20_000, 3) and info.accepted == 20_000
    assert np.all((pts >= 0) & (pts <= 1))
    assert np.abs(pts.sum(axis=1) - 1.5).max() < 1e-5
    for d in range(3):
        assert stats.kstest(pts[:, d], _plane_x_cdf).pvalue > P_MIN


def test_plane_negative_control():
    """Uniform points in the cube projected onto the plane: on it, but biased."""
    u = np.random.default_rng(1).random((60_000, 3))
    p = u - ((u.sum(axis=1, keepdims=True) - 1.5) / 3.0)
    p = p[np.all((p >= 0) & (p <= 1), axis=1)][:20_000]
    assert stats.kstest(p[:, 2], _plane_x_cdf).pvalue < 1e-6


# ---------------------------------------------------------------- hyperbolic cylinder
def _arc_cdf():
    x = np.linspace(0.25, 1.0, 20001)
    s = spi.cumulative_trapezoid(np.sqrt(1 + 0.25**2 / x**4), x, initial=0.0)
    return x, s / s[-1], s[-1]


@pytest.mark.parametrize("weights,regions", OPTIONS)
def test_hyperbolic_cylinder_uniform(key, weights, regions):
    surf = isojax.isosurface(isojax.examples.hyperbolic_cell(), 0.25)
    pts, _ = isojax.sample(key, surf, 20_000, weights=weights, regions=regions)
    assert np.abs(pts[:, 0] * pts[:, 1] - 0.25).max() < 1e-5
    assert stats.kstest(pts[:, 2], "uniform").pvalue > P_MIN
    xs, cdf, length = _arc_cdf()
    assert abs(length - 1.1320903933) < 1e-6
    u = np.interp(pts[:, 0], xs, cdf)
    assert stats.kstest(u, "uniform").pvalue > P_MIN


def test_hyperbolic_negative_control():
    rng = np.random.default_rng(2)
    pts = O.project_one_face(rng, [0, 0, 0, 1, 0, 0, 0, 1], 0.25, 20_000, axis=0)
    xs, cdf, _ = _arc_cdf()
    assert stats.kstest(np.interp(pts[:, 0], xs, cdf), "uniform").pvalue < 1e-6


# ---------------------------------------------------------------- sphere
def test_sphere_z_uniform_and_on_surface(key):
    r = 0.4
    surf = isojax.isosurface(isojax.examples.sphere(48, radius=r), 0.0)
    pts, nrm, info = isojax.sample_with_normals(key, surf, 30_000)
    rad = np.linalg.norm(pts, axis=1)
    assert np.abs(rad - r).max() < 2e-3  # O(h^2) shape error of the interpolant
    assert stats.kstest(pts[:, 2], stats.uniform(-r, 2 * r).cdf).pvalue > P_MIN
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    assert np.min(np.sum(nrm * pts, axis=1) / rad) > 0.99  # outward normals
    assert info.acceptance > 0.55


def test_anisotropic_spacing_sphere(key):
    """Anisotropic voxels: the interpolant of a sphere SDF stays a near-sphere."""
    r, h = 0.4, np.array([1.0, 1.6, 0.7]) / 50
    n = np.ceil(1.0 / h).astype(int) + 1
    g = [np.arange(k) * s - 0.5 for k, s in zip(n, h, strict=True)]
    x, y, z = np.meshgrid(*g, indexing="ij")
    vol = isojax.Volume(np.sqrt(x**2 + y**2 + z**2) - r, spacing=h, origin=[a[0] for a in g])
    surf = isojax.isosurface(vol, 0.0)
    pts, _ = isojax.sample(key, surf, 30_000)
    assert np.abs(np.linalg.norm(pts, axis=1) - r).max() < 5e-3
    for d in range(3):
        assert stats.kstest(pts[:, d], stats.uniform(-r, 2 * r).cdf).pvalue > P_MIN


# ---------------------------------------------------------------- general cells
CELLS = {
    "fig4": list(isojax.examples.FIG4_CORNERS),
    "saddle": [1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0],
    "tunnel": [-1.0, 0.3, 0.4, -0.2, 0.5, -0.1, -0.3, 1.2],
    "random": list(np.random.default_rng(7).normal(size=8)),
}


@pytest.fixture(scope="module")
def reference_areas():
    return {name: O.reference_bin_areas(c, 0.0, bins=3) for name, c in CELLS.items()}


@pytest.mark.parametrize("cell", sorted(CELLS))
@pytest.mark.parametrize("weights,regions", OPTIONS)
def test_general_cells_chi_square(key, reference_areas, cell, weights, regions):
    surf = _unit_surface(CELLS[cell])
    pts, _ = isojax.sample(key, surf, 40_000, weights=weights, regions=regions)
    counts = np.bincount(O.bin_index(pts, 3), minlength=27)
    assert O.chi_square_p(counts, reference_areas[cell]) > P_MIN


@pytest.mark.parametrize("cell", sorted(CELLS))
def test_general_cells_negative_control(reference_areas, cell):
    """Projecting from one face is biased: the same chi-square test rejects it."""
    pts = O.project_one_face(np.random.default_rng(3), CELLS[cell], 0.0, 40_000)
    counts = np.bincount(O.bin_index(pts, 3), minlength=27)
    assert O.chi_square_p(counts, reference_areas[cell]) < 1e-6


def test_truncated_batch_is_unbiased(key):
    """n far below one batch: the first n accepted of a batch are still i.i.d."""
    surf = _unit_surface(CELLS["fig4"])
    ref = O.reference_bin_areas(CELLS["fig4"], 0.0, bins=3)
    pts, _ = isojax.sample(key, surf, 5_000, batch_size=1 << 20)
    counts = np.bincount(O.bin_index(pts, 3), minlength=27)
    assert O.chi_square_p(counts, ref) > P_MIN


# ---------------------------------------------------------------- density
def test_density_guided_sphere(key):
    r = 0.4
    surf = isojax.isosurface(isojax.examples.sphere(48, radius=r), 0.0)
    pts, info = isojax.sample(key, surf, 30_000, density=lambda p: 0.5 + 0.5 * p[2] / r)
    # z has density ∝ (0.5 + 0.5 z / r) on [-r, r]: CDF ((z/r + 1)/2)^2
    cdf = lambda z: np.clip((z / r + 1) / 2, 0, 1) ** 2  # noqa: E731
    assert stats.kstest(pts[:, 2], cdf).pvalue > P_MIN
    # hemisphere counts: ∫φ over the upper : lower hemispheres = 3 : 1
    up = int(np.sum(pts[:, 2] > 0))
    assert stats.binomtest(up, len(pts), 0.75).pvalue > P_MIN
    assert info.rejected > 0


def test_density_ignored_would_fail(key):
    """Negative control for the density test: uniform points fail it."""
    r = 0.4
    surf = isojax.isosurface(isojax.examples.sphere(48, radius=r), 0.0)
    pts, _ = isojax.sample(key, surf, 30_000)
    assert stats.binomtest(int(np.sum(pts[:, 2] > 0)), len(pts), 0.75).pvalue < 1e-6


def test_density_out_of_range_raises(key):
    surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    with pytest.raises(ValueError, match=r"outside \[0, 1\]"):
        isojax.sample(key, surf, 100, density=lambda p: 1.5 + 0 * p[0])
    with pytest.raises(ValueError, match=r"outside \[0, 1\]"):
        isojax.sample(key, surf, 100, density=lambda p: p[0] * np.nan)
    with pytest.raises(ValueError, match="zero"):
        isojax.sample(key, surf, 10, density=lambda p: 0.0 * p[0], batch_size=1024)


# ---------------------------------------------------------------- stratified
def test_stratified_paper_configuration(key):
    """Whole faces, step weights, cubic voxels: the same proposals per cell and chart."""
    r = 0.4
    surf = isojax.isosurface(isojax.examples.sphere(32, radius=r), 0.0)
    table = isojax.region_table(surf, weights="step", regions="face")
    pts, info = isojax.sample(
        key, surf, 20 * table.size, mode="stratified", weights="step", regions="face"
    )
    assert info.proposals == 20 * table.size
    assert stats.kstest(pts[:, 2], stats.uniform(-r, 2 * r).cdf).pvalue > P_MIN
    area = info.proposal_mass * info.accepted / info.proposals
    assert abs(area - 4 * np.pi * r**2) < 0.02 * 4 * np.pi * r**2


# ---------------------------------------------------------------- reproducibility
def test_same_key_same_points_and_batch_size_invariance(key):
    surf = isojax.isosurface(isojax.examples.torus(32), 0.0)
    a, ia = isojax.sample(key, surf, 5000, batch_size=1 << 10)
    b, ib = isojax.sample(key, surf, 5000, batch_size=1 << 16)
    np.testing.assert_array_equal(a, b)
    assert ia == ib
    c, _ = isojax.sample(jax.random.fold_in(key, 1), surf, 5000)
    assert not np.allclose(a, c)


def test_prefix_of_larger_run(key):
    """The first k of n points are the k points of a run asked for k."""
    surf = isojax.isosurface(isojax.examples.torus(32), 0.0)
    a, _ = isojax.sample(key, surf, 3000)
    b, _ = isojax.sample(key, surf, 1000)
    np.testing.assert_array_equal(a[:1000], b)


def test_no_retrace_for_new_data_of_same_shape(key):
    s1 = isojax.isosurface(isojax.examples.sphere(24, radius=0.3), 0.0)
    s2 = isojax.isosurface(isojax.examples.sphere(24, radius=0.31), 0.0)
    t1, t2 = isojax.region_table(s1), isojax.region_table(s2)
    assert t1.size != t2.size and t1.log2_slots == t2.log2_slots  # padded to one shape
    isojax.sample(key, s1, 2000)
    before = K.evaluate_batch._cache_size()
    isojax.sample(key, s2, 2000)
    assert K.evaluate_batch._cache_size() == before


def test_alias_table_exact():
    from isojax._alias import alias_probabilities, alias_table

    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 1000, 4097):
        w = rng.pareto(0.8, size=n) * (rng.random(n) < 0.7)
        w[0] += 1.0
        prob, alias = alias_table(w)
        np.testing.assert_allclose(alias_probabilities(prob, alias, n), w / w.sum(), atol=1e-7)


@pytest.mark.parametrize("weights,regions", OPTIONS)
def test_region_bounds_hold(weights, regions):
    """Every region's bound dominates phi_t/|n_t| inside it (else rejection saturates)."""
    rng = np.random.default_rng(5)
    vals = rng.normal(size=(6, 5, 4)).astype(np.float32)
    surf = isojax.isosurface(isojax.Volume(vals, spacing=(1.0, 0.6, 1.7)), 0.0)
    table = isojax.region_table(surf, weights=weights, regions=regions)
    rows = np.stack([np.asarray(c)[: table.size] for c in table.cols], axis=1)
    reps = 400
    r = np.repeat(rows, reps, axis=0)
    xi, eta = (rng.random(r.shape[0]).astype(np.float32) for _ in range(2))
    _, _, inside, w = K.evaluate([r[:, i] for i in range(K.ROW)], xi, eta, weights)
    inside, w = np.asarray(inside), np.asarray(w)
    assert inside.mean() > 0.3
    assert np.all(w[inside] <= r[inside, 14] * (1 + 1e-6))
