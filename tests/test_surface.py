"""Boundary-cell tables and the clear errors every public function gives for bad input."""

import jax
import numpy as np
import pytest

import isojax


def _brute_force_cells(values, c):
    v = np.asarray(values, np.float64)
    cs = [
        v[dx : v.shape[0] - 1 + dx, dy : v.shape[1] - 1 + dy, dz : v.shape[2] - 1 + dz]
        for dz in (0, 1)
        for dy in (0, 1)
        for dx in (0, 1)
    ]
    lo, hi = np.minimum.reduce(cs), np.maximum.reduce(cs)
    return np.flatnonzero(((lo <= c) & (hi >= c) & ~((lo == c) & (hi == c))).ravel())


def test_table_matches_brute_force_and_corner_order():
    rng = np.random.default_rng(0)
    vals = rng.normal(size=(7, 6, 5)).astype(np.float32)
    vol = isojax.Volume(vals, spacing=(0.5, 1.0, 2.0), origin=(1.0, -2.0, 3.0))
    surf = isojax.isosurface(vol, 0.1)
    ref = _brute_force_cells(vals, np.float32(0.1))
    assert surf.num_cells == ref.size and surf.level_shift == 0.0
    i, j, k = np.unravel_index(ref, (6, 5, 4))
    np.testing.assert_allclose(
        np.asarray(surf.origin), np.stack([1 + 0.5 * i, -2 + 1.0 * j, 3 + 2.0 * k], 1), rtol=1e-6
    )
    corners = np.asarray(surf.corners)
    for n, (dx, dy, dz) in enumerate(
        (dx, dy, dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)
    ):
        np.testing.assert_array_equal(corners[:, n], vals[i + dx, j + dy, k + dz])


def test_slabs_do_not_change_the_table(monkeypatch):
    from isojax import surface

    vol = isojax.examples.torus(40)
    a = isojax.isosurface(vol, 0.0)
    monkeypatch.setattr(surface, "_SLAB_CELLS", 1000)
    b = isojax.isosurface(vol, 0.0)
    np.testing.assert_array_equal(np.asarray(a.corners), np.asarray(b.corners))


@pytest.mark.parametrize(
    "dtype, layout",  # each pair is one numba specialisation to compile
    [(np.int16, "C"), (np.uint8, "C"), (np.float32, "C"), (np.float64, "C"),
     (np.int16, "F"), (np.int16, "strided")],
)  # fmt: skip
def test_compiled_scan_equals_numpy_and_brute_force(monkeypatch, dtype, layout):
    from isojax import surface

    rng = np.random.default_rng(1)
    vals = rng.integers(0, 4, size=(23, 19, 17)).astype(dtype)  # many corners at c = 2
    vals[3:7, 2:6, 4:9] = 2  # cells with every corner at c: excluded
    if layout == "F":
        vals = np.asfortranarray(vals)
    elif layout == "strided":
        vals = np.asarray(np.repeat(vals, 2, axis=1)[:, ::2])
    c = np.float32(2)
    ref = _brute_force_cells(vals, c)
    monkeypatch.setattr(surface, "_COMPILED_SCAN", 1 << 62)
    numpy_scan = surface._scan(vals, c)
    monkeypatch.setattr(surface, "_COMPILED_SCAN", 0)
    compiled = surface._scan(vals, c)
    np.testing.assert_array_equal(numpy_scan, ref)
    np.testing.assert_array_equal(compiled, ref)
    # the input tests both parts of the rule: cells equal to c, and cells touching it
    flat = _brute_force_cells(vals, c + np.float32(0.5))
    assert 0 < ref.size < vals.size and not np.array_equal(ref, flat)
    corners = [vals[dx : 22 + dx, dy : 18 + dy, dz : 16 + dz] for dx in (0, 1)
               for dy in (0, 1) for dz in (0, 1)]  # fmt: skip
    lo, hi = np.minimum.reduce(corners), np.maximum.reduce(corners)
    equal = np.flatnonzero(((lo == 2) & (hi == 2)).ravel())
    assert equal.size and not np.isin(equal, compiled).any()


def test_traced_table_matches_eager():
    vol = isojax.examples.sphere(20)
    eager = isojax.isosurface(vol, 0.05, capacity=4000)
    traced = jax.jit(lambda c: isojax.isosurface(vol, c, capacity=4000))(0.05)
    m = int(np.sum(np.asarray(eager.valid)))
    assert int(np.sum(np.asarray(traced.valid))) == m and not bool(traced.overflow)
    np.testing.assert_array_equal(np.asarray(eager.corners)[:m], np.asarray(traced.corners)[:m])
    np.testing.assert_allclose(
        np.asarray(eager.origin)[:m], np.asarray(traced.origin)[:m], atol=1e-6
    )


def test_integer_data_at_an_integer_level_is_nudged(key):
    """A face lying in the surface must not be counted by both of its cells."""
    vals = np.zeros((2, 2, 3), np.int16)
    vals[:, :, 0], vals[:, :, 1], vals[:, :, 2] = -1, 0, 1  # the plane z = 1 at level 0
    surf = isojax.isosurface(isojax.Volume(vals), 0)
    assert surf.level_shift != 0.0 and abs(surf.level_shift) < 1e-5
    est = isojax.integrate(key, surf, 20_000)
    assert abs(float(est.value) - 1.0) < 1e-3
    pts, _ = isojax.sample(key, surf, 1000)
    assert np.abs(pts[:, 2] - 1.0).max() < 1e-4


def test_degenerate_all_equal_cell_is_excluded():
    vals = np.zeros((3, 2, 2), np.float32)
    vals[2] = 1.0  # cell 0 is flat at the level, cell 1 straddles it
    surf = isojax.isosurface(isojax.Volume(vals), 0.0)
    # the eager path moves the level off the data values; either way no flat cell is kept
    assert surf.num_cells == 1 and float(np.asarray(surf.origin)[0, 0]) == 1.0


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "values,exc,match",
    [
        (np.full((4, 4, 4), np.nan), ValueError, "NaN"),
        (np.array([[[0.0, np.inf], [1, 2]], [[0, 1], [2, 3]]]), ValueError, "NaN/inf"),
        (np.zeros((4, 4)), ValueError, "3-D"),
        (np.zeros((4, 4, 4, 4)), ValueError, "3-D"),
        (np.zeros((1, 4, 4)), ValueError, "at least 2"),
        (np.array([[["a", "b"]] * 2] * 2), TypeError, "dtype"),
        (np.zeros((2, 2, 2), bool), TypeError, "dtype"),
        (np.zeros((2, 2, 2), complex), TypeError, "dtype"),
    ],
)
def test_bad_volumes(values, exc, match):
    with pytest.raises(exc, match=match):
        isojax.Volume(values)


@pytest.mark.parametrize("spacing", [0, -1.0, (1, 0, 1), (1, 1), (1, np.nan, 1)])
def test_bad_spacing(spacing):
    with pytest.raises(ValueError, match="spacing"):
        isojax.Volume(np.zeros((2, 2, 2)), spacing=spacing)


def test_no_surface_is_explicit(key):
    for vol, level in [
        (isojax.examples.sphere(16), 10.0),
        (isojax.Volume(np.ones((4, 4, 4))), 1.0),
        (isojax.Volume(np.ones((4, 4, 4))), 0.0),
    ]:
        surf = isojax.isosurface(vol, level)
        assert surf.is_empty
        assert float(isojax.integrate(key, surf, 100).value) == 0.0
        with pytest.raises(isojax.EmptySurfaceError, match="no boundary cells"):
            isojax.sample(key, surf, 10)


def test_bad_arguments(key):
    surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    with pytest.raises(ValueError, match="finite"):
        isojax.isosurface(isojax.examples.sphere(16), float("nan"))
    with pytest.raises(TypeError, match="level"):
        isojax.isosurface(isojax.examples.sphere(16), "zero")
    with pytest.raises(TypeError, match="Volume"):
        isojax.isosurface(np.zeros((3, 3, 3)), 0.0)
    for n in (0, -5):
        with pytest.raises(ValueError, match="positive"):
            isojax.sample(key, surf, n)
    for n in (1.5, True, "10"):
        with pytest.raises(TypeError, match="positive integer"):
            isojax.sample(key, surf, n)
    with pytest.raises(ValueError, match="GiB"):
        isojax.sample(key, surf, 10**13)
    with pytest.raises(TypeError, match="key"):
        isojax.sample(0, surf, 10)
    with pytest.raises(ValueError, match="regions"):
        isojax.sample(key, surf, 10, regions="cube")
    with pytest.raises(ValueError, match="weights"):
        isojax.sample(key, surf, 10, weights="gauss")
    with pytest.raises(ValueError, match="mode"):
        isojax.sample(key, surf, 10, mode="sobol")
    with pytest.raises(TypeError, match="density"):
        isojax.sample(key, surf, 10, density=0.5)
    with pytest.raises(ValueError, match="n must"):
        isojax.integrate(key, surf, 0)
    with pytest.raises(ValueError, match="capacity"):
        jax.jit(lambda c: isojax.isosurface(isojax.examples.sphere(8), c))(0.0)
    with pytest.raises(TypeError, match="jit"):
        jax.jit(lambda s: isojax.sample(key, s, 10)[0])(surf)


def test_keep_freed_memory_is_opt_in_and_harmless(key):
    import platform

    applied = isojax.keep_freed_memory()
    assert applied is (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc")
    surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    pts, _ = isojax.sample(key, surf, 100)
    assert pts.shape == (100, 3)
