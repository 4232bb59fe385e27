"""The analysis functions against known answers: white noise, planar periodograms, spheres."""

import math

import jax
import numpy as np
import pytest

import isojax
from isojax import analysis as A

R = 0.4  # the sphere example's radius


@pytest.fixture(scope="module")
def sphere():
    surf = isojax.isosurface(isojax.examples.sphere(48), 0.0)
    pts, nrm, _ = isojax.sample_with_normals(jax.random.key(3), surf, 12000)
    return surf, pts.astype(np.float64), nrm.astype(np.float64)


def test_white_noise_spectrum_is_flat(sphere):
    _, pts, nrm = sphere
    spec = A.dda_spectrum(pts[:3000], nrm[:3000], area=4 * math.pi * R**2, size=40)
    f, mean, aniso = A.radial_profile(spec, bins=20)
    band = (f > 0.6) & (f < 2.8)
    assert np.all(np.abs(mean[band] - 1.0) < 0.15), mean[band]
    assert np.all(aniso[band] < -10.0)  # isotropic: little variance around each annulus


def test_planar_dda_is_the_periodogram():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.random((300, 2)), np.zeros((300, 1))], axis=1)
    nrm = np.tile([0.0, 0.0, 1.0], (300, 1))
    spec = A.dda_spectrum(pts, nrm, radius=2.0, area=1.0, window=None, size=9, freq_max=2.0)
    t1, t2 = A._tangent_frame(nrm[:1])
    uv = np.stack([pts @ t1[0], pts @ t2[0]], axis=1)
    fx, fy = np.meshgrid(spec.freq, spec.freq, indexing="ij")
    phase = 2 * math.pi * (uv[:, 0, None, None] * fx + uv[:, 1, None, None] * fy)
    want = np.abs(np.exp(1j * phase).sum(axis=0)) ** 2 / 300
    np.testing.assert_allclose(spec.power, want, rtol=1e-9, atol=1e-9)


def test_poisson_disk_is_blue_noise(sphere):
    surf = sphere[0]
    r = 0.05
    pd, _ = isojax.poisson_disk(jax.random.key(1), surf, radius=r)
    area = 4 * math.pi * R**2
    edges, g = A.pair_correlation(pd.points, area, 4 * r, bins=40)
    centres = 0.5 * (edges[1:] + edges[:-1])
    assert np.all(g[edges[1:] < r] == 0)
    assert abs(np.mean(g[centres > 2.5 * r]) - 1.0) < 0.15
    spec = A.dda_spectrum(pd.points, None, area=area, size=32)
    f, mean, _ = A.radial_profile(spec, bins=16)
    assert np.all(mean[(f > 0.2) & (f < 0.5)] < 0.3)  # no low-frequency power
    assert mean[(f > 0.8) & (f < 1.5)].max() > 1.0  # the blue-noise peak
    # i.i.d. points: g = 1 down to 0 (white noise); the control for the test above
    _, pts, _ = sphere
    _, g_iid = A.pair_correlation(pts[: len(pd)], area, 4 * r, bins=8)
    assert np.all(np.abs(g_iid[1:] - 1.0) < 0.3) and g_iid[0] > 0.5


def test_neighbourhood_sizes_uniform_vs_projected(sphere):
    _, pts, _ = sphere
    d = 0.05
    sizes = A.neighbourhood_sizes(pts, d)
    # a spherical cap within chord distance d has area pi d^2 exactly
    expect = (len(pts) - 1) * math.pi * d**2 / (4 * math.pi * R**2)
    assert abs(sizes.mean() - expect) < 4 * math.sqrt(expect / len(pts)) * 3
    z = pts[:, 2] / R
    low, pole = sizes[(z > 0.25) & (z < 0.45)].mean(), sizes[z > 0.8].mean()
    assert abs(low / pole - 1) < 0.06
    # negative control: uniform in the disk, lifted to the hemisphere (density ~ |n_z|)
    rng = np.random.default_rng(1)
    u = rng.random((20000, 2)) * 2 - 1
    u = u[np.sum(u * u, axis=1) < 1][:4000] * R
    bad = np.concatenate([u, np.sqrt(R**2 - np.sum(u * u, axis=1))[:, None]], axis=1)
    bs = A.neighbourhood_sizes(bad, d)
    zb = bad[:, 2] / R
    assert bs[(zb > 0.25) & (zb < 0.45)].mean() < 0.67 * bs[zb > 0.8].mean()


def test_estimate_normals_on_sphere(sphere):
    _, pts, nrm = sphere
    est = A.estimate_normals(pts[:3000])
    assert np.median(np.abs(np.sum(est * nrm[:3000], axis=1))) > 0.99


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        A.neighbourhood_sizes(np.zeros((5, 2)), 0.1)
    with pytest.raises(ValueError, match="NaN"):
        A.pair_correlation(np.full((5, 3), np.nan), 1.0, 0.1)
    with pytest.raises(ValueError, match="radius"):
        A.neighbourhood_sizes(np.zeros((5, 3)), -1.0)
    with pytest.raises(ValueError, match="area"):
        A.dda_spectrum(np.random.default_rng(0).random((10, 3)))
    with pytest.raises(ValueError, match="window"):
        A.dda_spectrum(np.random.default_rng(0).random((10, 3)), area=1.0, window="box")
