"""Compile once, not once per surface: eager entry points on surfaces of many sizes compile a
bounded number of executables (sizes are bucketed), and padding does not change results."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import monitoring

import isojax
from isojax import _kernels as K
from isojax import gradients as G
from isojax.integrate import _integrate

_EVENT = "/jax/core/compile/backend_compile_duration"
_count = [0]


def _listener(name, duration, **kwargs):
    if name == _EVENT:
        _count[0] += 1


monitoring.register_event_duration_secs_listener(_listener)


@contextlib.contextmanager
def compiles():
    """Counts XLA backend compiles inside the block: ``with compiles() as c: ...; c()``."""
    start = _count[0]
    yield lambda: _count[0] - start


# 8 spheres, each with its own number of boundary cells (within one octave)
RADII = [0.30 + 0.01 * i for i in range(8)]
VOLS = [isojax.examples.sphere(32, radius=r) for r in RADII]
SURFS = [isojax.isosurface(v, 0.0) for v in VOLS]
KEY = jax.random.key(0)


def test_surfaces_differ_in_size():
    sizes = {s.num_slots for s in SURFS}
    assert len(sizes) == len(SURFS)


def test_counter_sees_per_size_compiles():
    # negative control: a kernel whose shape follows the data compiles once per size,
    # and the bounds below would catch that
    f = jax.jit(lambda x: jnp.sum(x * x))
    with compiles() as c:
        for s in SURFS:
            f(s.corners).block_until_ready()
    assert c() >= len(SURFS)


def _after_first(fn, surfaces):
    """Compiles over all but the first call (the first may compile anything)."""
    fn(surfaces[0])
    with compiles() as c:
        for s in surfaces[1:]:
            fn(s)
    return c()


# per-size compiles would give >= 7 (one per new surface); buckets give a few at the
# boundaries the 8 sizes cross
BOUND = 4


def test_integrate_compiles_per_bucket_not_per_surface():
    n = _after_first(lambda s: isojax.integrate(KEY, s, 50_000).value.block_until_ready(), SURFS)
    assert n <= BOUND, n


def test_integrate_grad_compiles_per_bucket_not_per_surface():
    n = _after_first(
        lambda v: isojax.integrate_grad(KEY, v, 0.0, 50_000, batches=4)[
            1
        ].level.block_until_ready(),
        VOLS,
    )
    assert n <= 2 * BOUND, n  # value and gradient executables


def test_jax_grad_of_eager_integrate_compiles_per_bucket():
    def level_grad(v):
        def area(level):
            vol = isojax.Volume(v.values, spacing=v.spacing, origin=v.origin)
            return isojax.integrate(KEY, isojax.isosurface(vol, level, capacity=4096), 50_000).value

        return jax.grad(area)(0.0).block_until_ready()

    # a fixed capacity is one shape: nothing recompiles after the first call
    assert _after_first(level_grad, VOLS) == 0


@pytest.mark.parametrize("normals", [False, True])
def test_sample_compiles_per_bucket(normals):
    fn = isojax.sample_with_normals if normals else isojax.sample
    assert _after_first(lambda s: fn(KEY, s, 20_000), SURFS) <= BOUND


def test_poisson_disk_and_coverage_compile_per_bucket():
    def run(s):
        pd, _ = isojax.poisson_disk(KEY, s, radius=0.06)
        isojax.coverage(KEY, pd, s, n=20_000)

    assert _after_first(run, SURFS) <= BOUND


def test_host_stages_compile_nothing_per_surface():
    # numpy/numba stages: curvature radii, marching cubes, mesh quality
    def run(i):
        isojax.curvature_radius(VOLS[i], SURFS[i], 0.05, 4.0)
        mesh = isojax.marching_cubes(SURFS[i], refine=1)
        isojax.mesh_quality(mesh)

    run(0)
    with compiles() as c:
        for i in range(1, len(SURFS)):
            run(i)
    assert c() <= BOUND


def test_padding_does_not_change_the_estimate():
    # an eager table is padded to a bucket of slots; the padding rows contribute exactly 0
    # and the real rows keep their random streams: the padded estimate is the unpadded one
    surf = SURFS[3]
    n = 60_000
    est = isojax.integrate(KEY, surf, n)
    cells = surf.num_boundary_cells
    per = G.proposals_per_region(n, cells, batches=1, bucketed=True)
    m = surf.num_slots
    seeds = isojax._streams.seeds_from_key(KEY)
    value, var = _integrate(
        seeds,
        surf.corners,
        surf.origin,
        surf.size,
        surf.level,
        surf.valid,
        surf.overflow,
        (),
        per_region=per,
        chunk=max(1, min(m, (1 << 18) // (3 * per))),
        f=None,
        weights="continuous",
        regions="bbox",
        grad=G.make_config(m, per, batches=1),
    )
    np.testing.assert_allclose(float(est.value), float(value), rtol=2e-6)
    np.testing.assert_allclose(float(est.stderr), float(np.sqrt(var)), rtol=1e-4)
    # it spends at least n proposals, at most 1.5 n (the per-region bucket)
    assert n <= int(est.n) <= 1.5 * n + 6 * cells
    assert K.bucket(m, (1, 1.5)) > m  # (the padding really happened on this surface)


def test_enable_compilation_cache_sets_the_cli_options(tmp_path):
    # in a child process: the option is global, and this test process keeps its own
    import subprocess
    import sys

    code = (
        "import jax, isojax; "
        f"p = isojax.enable_compilation_cache({str(tmp_path / 'c')!r}); "
        "print(p, jax.config.jax_compilation_cache_dir, "
        "jax.config.jax_persistent_cache_min_compile_time_secs)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    path, cache_dir, min_time = out.stdout.split()
    assert path == cache_dir == str(tmp_path / "c") and float(min_time) == 0.0
    assert (tmp_path / "c").is_dir()
    # and importing isojax alone sets nothing
    out = subprocess.run(
        [sys.executable, "-c", "import jax, isojax; print(jax.config.jax_compilation_cache_dir)"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "None"
