"""Chunked (Dask) volumes and multi-core sampling: exact across chunks, one result per key."""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from scipy import stats

import isojax
from isojax import scale

pytest.importorskip("dask")

P_MIN = 1e-4


@pytest.fixture(scope="module")
def sphere_cs():
    """Sphere distance field 32³ in 27 uneven chunks (11, 11, 10 voxels per axis)."""
    return scale.isosurface(scale.sphere(32, chunks=11), 0.0)


@pytest.fixture(scope="module")
def chunk_areas():
    """Reference per-chunk areas, independent of isojax.scale: the in-memory table's
    cells grouped by the chunk (11 voxels per axis) holding their lowest corner,
    each group integrated by isojax.integrate with many proposals (~0.2 % error)."""
    vol = isojax.examples.sphere(32)
    surf = isojax.isosurface(vol, 0.0)
    ijk = np.round((np.asarray(surf.origin) - vol.origin) / vol.spacing).astype(int)
    owner = (ijk // 11) @ np.array([9, 3, 1])
    areas = np.zeros(27)
    for c in range(27):
        part = dataclasses.replace(surf, valid=jax.numpy.asarray(owner == c))
        areas[c] = float(isojax.integrate(jax.random.key(c), part, 3 * surf.num_cells * 64).value)
    return areas


def _owned_cells(cv, level):
    """(origin rows) of every chunk's own table, concatenated."""
    rows = []
    for _, off, block in scale._halo_blocks(cv):
        surf = scale._chunk_surface(
            block.compute(), off, scale._Where(cv.spacing, cv.origin, level, cv.scale)
        )
        if surf is not None:
            rows.append(np.asarray(surf.origin)[np.asarray(surf.valid)])
    return np.concatenate(rows)


@pytest.mark.parametrize("source", ["field", "array"])
def test_chunk_tables_partition_the_in_memory_table(source):
    vol = isojax.examples.torus(30)
    cv = scale.torus(30, chunks=(7, 16, 30)) if source == "field" else scale.chunked(vol, 9)
    if source == "field":  # the lazy field is the example, value for value
        np.testing.assert_array_equal(cv.values.compute(), vol.values)
    surf = isojax.isosurface(vol, 0.0)
    ref = np.asarray(surf.origin)
    got = _owned_cells(cv, 0.0)

    # every cell exactly once: the same multiset of cell indices
    def ijk(a):
        i = np.round((a - vol.origin) / vol.spacing).astype(np.int64)
        return i[np.lexsort(i.T)]

    np.testing.assert_array_equal(ijk(got), ijk(ref))
    cs = scale.isosurface(cv, 0.0)
    assert cs.num_cells == surf.num_cells
    np.testing.assert_allclose(cs.mass.sum(), isojax.region_table(surf).mass, rtol=1e-6)


def test_one_voxel_last_chunk():
    # chunks (10, 10, 1): the last chunk owns no cells; its voxels are its neighbours' halo
    vol = isojax.examples.sphere(21)
    cs = scale.isosurface(scale.sphere(21, chunks=10), 0.0)
    assert cs.volume.chunks[0] == (10, 10, 1)
    assert cs.num_cells == isojax.isosurface(vol, 0.0).num_cells


def test_level_nudged_like_in_memory():
    # integer data and an integer level: faces lie in the surface unless the level moves
    vals = (np.indices((12, 12, 12)).sum(axis=0) % 5).astype(np.int16)
    vol = isojax.Volume(vals)
    surf = isojax.isosurface(vol, 2)
    cs = scale.isosurface(scale.chunked(vol, 5), 2)
    assert surf.level_shift != 0 and cs.level == float(surf.level)
    assert cs.level_shift == surf.level_shift and cs.num_cells == surf.num_cells


def test_chunk_counts_follow_areas(key, sphere_cs, chunk_areas):
    n = 200_000
    pts, info = scale.sample(key, sphere_cs, n)
    assert pts.shape == (n, 3) and info.chunk_counts.sum() == n and info.accepted >= n
    live = chunk_areas > 0
    expect = n * chunk_areas[live] / chunk_areas.sum()
    chi = np.sum((info.chunk_counts[live] - expect) ** 2 / expect)
    assert stats.chi2.sf(chi, live.sum() - 1) > P_MIN
    # on the sphere: |p| = 0.4 to the interpolant's accuracy, z uniform on [-0.4, 0.4]
    assert np.abs(np.linalg.norm(pts, axis=1) - 0.4).max() < 2e-3
    assert stats.kstest(pts[:20_000, 2], stats.uniform(-0.4, 0.8).cdf).pvalue > P_MIN


def test_points_split_on_proposal_mass_fails(key, sphere_cs, chunk_areas):
    # negative control: n *points* split on the proposal masses W_c (acceptance
    # differs between chunks, so chunks get counts in proportion to W_c, not area)
    n = 200_000

    def points_on_masses(rng, left, prob, accept):
        need = rng.multinomial(left, prob)
        per = np.ceil((need + 6 * np.sqrt(need) + 16) / accept).astype(np.int64)
        return np.where(need > 0, per, 0), need

    _, _, info = scale._sample(key, sphere_cs, n, None, normals=False, plan=points_on_masses)
    live = chunk_areas > 0
    got = info.chunk_counts[live]
    expect = got.sum() * chunk_areas[live] / chunk_areas.sum()
    chi = np.sum((got - expect) ** 2 / expect)
    assert stats.chi2.sf(chi, live.sum() - 1) < 1e-6


def test_random_order(key, sphere_cs):
    # the points come in random order: the first half's chunk histogram is the second's
    pts, _ = scale.sample(key, sphere_cs, 40_000)
    cell = np.floor((pts + 0.5) / (1 / 31) / 11).astype(int) @ np.array([9, 3, 1])
    a = np.bincount(cell[:20_000], minlength=27)
    b = np.bincount(cell[20_000:], minlength=27)
    live = (a + b) > 0
    assert stats.chi2_contingency(np.stack([a[live], b[live]]))[1] > P_MIN


def test_deterministic_per_key_and_scheduler(key, sphere_cs):
    import dask

    a, _ = scale.sample(key, sphere_cs, 5000)
    with dask.config.set(scheduler="synchronous"):
        b, _ = scale.sample(key, sphere_cs, 5000)
    c, _ = scale.sample(jax.random.fold_in(key, 1), sphere_cs, 5000)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_kept_tables_give_the_same_points(key, sphere_cs):
    kept = scale.isosurface(scale.sphere(32, chunks=11), 0.0, keep=True)
    assert kept.tables is not None and sphere_cs.tables is None
    np.testing.assert_array_equal(kept.mass, sphere_cs.mass)
    a, _ = scale.sample(key, sphere_cs, 5000)
    b, _ = scale.sample(key, kept, 5000)
    np.testing.assert_array_equal(a, b)


def test_normals(key, sphere_cs):
    pts, nrm, info = scale.sample_with_normals(key, sphere_cs, 2000)
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.min(np.sum(nrm * radial, axis=1)) > 0.99


def test_integrate_matches_in_memory(key, sphere_cs):
    est, per = scale.integrate(key, sphere_cs, 300_000)
    ref = isojax.integrate(key, isojax.isosurface(isojax.examples.sphere(32), 0.0), 300_000)
    se = np.hypot(est.stderr, float(ref.stderr))
    assert abs(est.value - float(ref.value)) < 4 * se
    assert abs(est.value - 4 * np.pi * 0.16) < 0.01  # O(h^2) shape error of the interpolant
    assert per.shape == (27,) and np.isclose(per.sum(), est.value)


def test_zarr_round_trip(tmp_path, key):
    vol = isojax.examples.sphere(20)
    vol = isojax.Volume(vol.values, spacing=(0.5, 1.0, 2.0), origin=(1.0, 2.0, 3.0))
    path = scale.save_zarr(tmp_path / "sphere.zarr", vol, chunks=8)
    cv = isojax.load(path)
    assert isinstance(cv, scale.ChunkedVolume) and cv.grid == (3, 3, 3)
    np.testing.assert_array_equal(cv.values.compute(), vol.values)
    np.testing.assert_array_equal(cv.spacing, vol.spacing)
    np.testing.assert_array_equal(cv.origin, vol.origin)
    cs = scale.isosurface(cv, 0.0)
    assert cs.num_cells == isojax.isosurface(vol, 0.0).num_cells
    pts, _ = scale.sample(key, cs, 100)
    assert np.all((pts >= vol.bounds[0]) & (pts <= vol.bounds[1]))
    assert isojax.load(path, spacing=2.0).spacing.tolist() == [2.0, 2.0, 2.0]


@pytest.mark.parametrize("processes", [False, True], ids=["threads", "processes"])
def test_local_cluster_end_to_end(key, sphere_cs, processes):
    # processes=True: worker processes unpickle the chunk tasks and compile their own kernels
    distributed = pytest.importorskip("distributed")
    local, _ = scale.sample(key, sphere_cs, 3000)
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=processes, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster),
    ):
        # (with processes, the tables kept on the workers)
        cs = scale.isosurface(scale.sphere(32, chunks=11), 0.0, keep=processes)
        pts, info = scale.sample(key, cs, 3000)
        est, _ = scale.integrate(key, cs, 50_000)
    np.testing.assert_array_equal(pts, local)  # the scheduler does not change the result
    assert info.chunk_counts.sum() == 3000 and abs(est.value - 4 * np.pi * 0.16) < 0.02


def test_errors():
    with pytest.raises(TypeError, match="dask array"):
        scale.ChunkedVolume(np.zeros((4, 4, 4)))
    with pytest.raises(TypeError, match="ChunkedIsosurface"):
        scale.sample(jax.random.key(0), isojax.isosurface(isojax.examples.sphere(8), 0.0), 10)
    cs = scale.isosurface(scale.sphere(12, chunks=6), 5.0)
    assert cs.is_empty
    with pytest.raises(isojax.EmptySurfaceError):
        scale.sample(jax.random.key(0), cs, 10)
    assert scale.integrate(jax.random.key(0), cs, 100)[0].value == 0.0
    with pytest.raises(ValueError, match="shape"):
        scale.field_volume(lambda x, y, z: x, (1, 4, 4))


_SHARDED = """
import jax, numpy as np, sys
from isojax import scale
assert scale.use_all_cores(2) == 2 and len(jax.devices()) == 2
import isojax
surf = isojax.isosurface(isojax.examples.torus(24), 0.0)
a, ia = scale.sample_sharded(jax.random.key(3), surf, 5000, batch_size=4096)
b, ib = isojax.sample(jax.random.key(3), surf, 5000, batch_size=4096)
assert np.array_equal(a, b) and ia == ib, "sharded points differ"
np.save(sys.argv[1], a)
"""


def test_sharded_identical_for_any_device_count(tmp_path):
    out = tmp_path / "a.npy"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    subprocess.run([sys.executable, "-c", _SHARDED, str(out)], check=True, env=env, timeout=300)
    surf = isojax.isosurface(isojax.examples.torus(24), 0.0)
    one, _ = isojax.sample(jax.random.key(3), surf, 5000, batch_size=4096)
    np.testing.assert_array_equal(np.load(out), one)  # 2 devices == 1 device, bit for bit


def test_use_all_cores_after_start_raises():
    jax.numpy.zeros(1).block_until_ready()
    if len(jax.devices("cpu")) != 7:
        with pytest.raises(RuntimeError, match="before any JAX computation"):
            scale.use_all_cores(7)


def test_poisson_disk_across_chunk_borders(key):
    from scipy.spatial import cKDTree

    n, r = 40, 0.04
    cs = scale.isosurface(scale.sphere(n, chunks=14), 0.0)
    pd, info = scale.poisson_disk(key, cs, r)
    assert info.maximal and info.remaining == 0 and len(pd) == info.count
    # minimum distance >= r everywhere, across borders included (brute force check)
    assert len(cKDTree(pd.points).query_pairs(r * (1 - 1e-9))) == 0
    # coverage <= r, measured at unbiased surface points near the chunk borders
    surf = isojax.isosurface(isojax.examples.sphere(n), 0.0)
    x, _ = isojax.sample(jax.random.fold_in(key, 1), surf, 300_000)
    h = 1 / (n - 1)
    borders = -0.5 + np.array([14, 28]) * h
    near = np.any(np.abs(x[:, :, None] - borders[None, None, :]) < r, axis=(1, 2))
    assert near.sum() > 50_000
    d, _ = cKDTree(pd.points).query(x[near])
    assert d.max() <= r * pd.scale
    # the count of a maximal set: RSA jamming density 0.70 / r^2 (one run of ~880
    # points spreads by ~2 %; the in-memory path gives 863 and 883 for two keys)
    expect = isojax.poisson.RSA_DENSITY * 4 * np.pi * 0.4**2 / r**2
    assert abs(len(pd) / expect - 1) < 0.05


def test_poisson_disk_needs_wide_chunks(key):
    cs = scale.isosurface(scale.sphere(40, chunks=8), 0.0)
    with pytest.raises(ValueError, match="2 \\* radius"):
        scale.poisson_disk(key, cs, 0.2)


def test_docstring_examples():
    import doctest

    result = doctest.testmod(scale, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def _linear_in_z(p):
    return 0.5 + 1.2 * p[2]  # in [0, 1] on the sphere of radius 0.4 (and a little beyond)


def test_density_guided(key, sphere_cs):
    # density 0.5 + 1.2 z on the sphere: z has density (0.5 + 1.2 z) / 0.4 on [-0.4, 0.4]
    pts, info = scale.sample(key, sphere_cs, 20_000, density=_linear_in_z)
    z = pts[:, 2]

    def cdf(t):
        t = np.clip(t, -0.4, 0.4) + 0.4
        return (0.5 * t + 0.6 * (t * t - 0.8 * t)) / 0.4

    assert stats.kstest(z, cdf).pvalue > P_MIN
    assert stats.kstest(z, stats.uniform(-0.4, 0.8).cdf).pvalue < 1e-6  # control: not uniform
    with pytest.raises(ValueError, match="outside"):
        scale.sample(key, sphere_cs, 100, density=lambda p: 2.0 + p[0])
