"""Tests for isojax.volume, isojax.io and isojax.examples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import isojax.io
from isojax import examples
from isojax.volume import Volume

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def arr():
    """A small anisotropic int16 volume whose entries all differ: values[x, y, z]."""
    return np.arange(5 * 4 * 3, dtype=np.int16).reshape(5, 4, 3) - 30


# --------------------------------------------------------------------------- round trips


def test_npy_round_trip(tmp_path, arr):
    np.save(tmp_path / "v.npy", arr)
    vol = isojax.io.load(tmp_path / "v.npy")
    np.testing.assert_array_equal(vol.values, arr)
    assert vol.values.dtype == np.int16
    np.testing.assert_array_equal(vol.spacing, 1.0)
    np.testing.assert_array_equal(vol.origin, 0.0)
    vol = isojax.io.load(str(tmp_path / "v.npy"), spacing=(1.0, 2.0, 0.5))
    np.testing.assert_array_equal(vol.spacing, [1.0, 2.0, 0.5])


def test_npy_big_endian_becomes_native(tmp_path, arr):
    np.save(tmp_path / "v.npy", arr.astype(">f4"))
    vol = isojax.io.load(tmp_path / "v.npy")
    assert vol.values.dtype.isnative
    np.testing.assert_array_equal(vol.values, arr)


def test_npy_4d_singleton_squeezed(tmp_path, arr):
    np.save(tmp_path / "lead.npy", arr[None])
    np.save(tmp_path / "trail.npy", arr[..., None])
    for name in ("lead.npy", "trail.npy"):
        np.testing.assert_array_equal(isojax.io.load(tmp_path / name).values, arr)


def test_npz_round_trip(tmp_path, arr):
    np.savez(tmp_path / "a.npz", values=arr, spacing=[0.5, 1.0, 2.0], origin=[1.0, -2.0, 3.0])
    vol = isojax.io.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(vol.values, arr)
    np.testing.assert_allclose(vol.spacing, [0.5, 1.0, 2.0])
    np.testing.assert_allclose(vol.origin, [1.0, -2.0, 3.0])

    np.savez(tmp_path / "only.npz", scan=arr)
    np.testing.assert_array_equal(isojax.io.load(tmp_path / "only.npz").values, arr)

    np.savez(tmp_path / "two.npz", a=arr, b=arr + 1)
    with pytest.raises(ValueError, match="key="):
        isojax.io.load(tmp_path / "two.npz")
    np.testing.assert_array_equal(isojax.io.load(tmp_path / "two.npz", key="b").values, arr + 1)


def test_save_npz_round_trip(tmp_path, arr):
    vol = Volume(arr, spacing=(0.25, 0.5, 3.0), origin=(-1.0, 0.0, 7.5))
    written = isojax.io.save_npz(tmp_path / "saved", vol)
    assert written == tmp_path / "saved.npz"
    back = isojax.io.load(written)
    np.testing.assert_array_equal(back.values, arr)
    np.testing.assert_allclose(back.spacing, vol.spacing)
    np.testing.assert_allclose(back.origin, vol.origin)


def test_nrrd_round_trip(tmp_path, arr):
    nrrd = pytest.importorskip("nrrd")
    header = {
        "space": "left-posterior-superior",
        "space directions": np.diag([0.7, 1.3, 2.5]),
        "space origin": np.array([10.0, -5.0, 2.0]),
    }
    nrrd.write(str(tmp_path / "v.nrrd"), arr, header)
    vol = isojax.io.load(tmp_path / "v.nrrd")
    np.testing.assert_array_equal(vol.values, arr)
    np.testing.assert_allclose(vol.spacing, [0.7, 1.3, 2.5])
    np.testing.assert_allclose(vol.origin, [10.0, -5.0, 2.0])


def test_nrrd_none_axis_and_spacings_fallback(tmp_path, arr):
    nrrd = pytest.importorskip("nrrd")
    # A leading non-spatial axis of length 1: its `space directions` row is "none".
    directions = np.array([[np.nan] * 3, [2.0, 0, 0], [0, 3.0, 0], [0, 0, -4.0]])
    nrrd.write(
        str(tmp_path / "four.nrrd"),
        arr[None],
        {"space": "left-posterior-superior", "space directions": directions},
    )
    vol = isojax.io.load(tmp_path / "four.nrrd")
    np.testing.assert_array_equal(vol.values, arr)
    np.testing.assert_allclose(vol.spacing, [2.0, 3.0, 4.0])  # lengths: the flip is ignored

    nrrd.write(str(tmp_path / "sp.nrrd"), arr, {"spacings": [1.5, 2.0, 0.5]})
    np.testing.assert_allclose(isojax.io.load(tmp_path / "sp.nrrd").spacing, [1.5, 2.0, 0.5])

    nrrd.write(str(tmp_path / "bare.nrrd"), arr)
    np.testing.assert_allclose(isojax.io.load(tmp_path / "bare.nrrd").spacing, 1.0)


def test_nifti_round_trip(tmp_path, arr):
    nib = pytest.importorskip("nibabel")
    spacing = np.array([0.8, 1.2, 2.0])
    affine = np.diag([*spacing, 1.0])
    affine[:3, 3] = [-12.0, 4.0, 30.0]
    nib.save(nib.Nifti1Image(arr, affine), str(tmp_path / "v.nii.gz"))
    vol = isojax.io.load(tmp_path / "v.nii.gz")
    np.testing.assert_array_equal(vol.values, arr)
    assert vol.values.dtype == np.int16
    np.testing.assert_allclose(vol.spacing, spacing, rtol=1e-6)
    np.testing.assert_allclose(vol.origin, [-12.0, 4.0, 30.0])

    nib.save(nib.Nifti1Image(arr.astype(np.float32), affine), str(tmp_path / "v.nii"))
    np.testing.assert_array_equal(isojax.io.load(tmp_path / "v.nii").values, arr)


def test_tif_stack_round_trip(tmp_path, arr):
    tifffile = pytest.importorskip("tifffile")
    stack = np.ascontiguousarray(arr.transpose(2, 1, 0))  # (z, y, x) as tifffile stores it
    # photometric is needed: tifffile would store 3 or 4 slices as RGB planes.
    tifffile.imwrite(tmp_path / "v.tif", stack, photometric="minisblack")
    vol = isojax.io.load(tmp_path / "v.tif", spacing=(1.0, 1.0, 4.0))
    assert vol.shape == arr.shape
    np.testing.assert_array_equal(vol.values, arr)
    np.testing.assert_array_equal(vol.spacing, [1.0, 1.0, 4.0])


def test_tif_single_page_is_rejected(tmp_path, arr):
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "one.tiff", arr[:, :, 0])
    with pytest.raises(ValueError, match="2-D"):
        isojax.io.load(tmp_path / "one.tiff")
    tifffile.imwrite(tmp_path / "rgb.tif", np.zeros((4, 5, 3), np.uint8), photometric="rgb")
    with pytest.raises(ValueError, match="colour"):
        isojax.io.load(tmp_path / "rgb.tif")


def test_tif_directory_of_slices(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    arr = np.arange(4 * 3 * 12, dtype=np.uint16).reshape(4, 3, 12)  # 12 slices: s2 < s10
    d = tmp_path / "slices"
    d.mkdir()
    for k in range(arr.shape[2]):
        tifffile.imwrite(d / f"s{k}.tif", np.ascontiguousarray(arr[:, :, k].T))  # (y, x)
    (d / "notes.txt").write_text("ignored")
    vol = isojax.io.load(d)
    np.testing.assert_array_equal(vol.values, arr)

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no .tif"):
        isojax.io.load(empty)


@pytest.mark.parametrize("dtype", [np.int16, np.float32])
@pytest.mark.parametrize("byte_order", ["little", "big"])
@pytest.mark.parametrize("order", ["F", "C"])
def test_raw_round_trip(tmp_path, arr, dtype, byte_order, order):
    code = {"little": "<", "big": ">"}[byte_order]
    data = arr.astype(np.dtype(dtype).newbyteorder(code))
    path = tmp_path / "v.raw"
    path.write_bytes(data.tobytes(order=order))
    vol = isojax.io.load_raw(
        path, arr.shape, dtype, byte_order=byte_order, order=order, spacing=(1, 2, 3)
    )
    np.testing.assert_array_equal(vol.values, arr)
    assert vol.values.dtype == np.dtype(dtype)
    assert vol.values.dtype.isnative
    np.testing.assert_array_equal(vol.spacing, [1.0, 2.0, 3.0])


def test_raw_f_order_is_x_fastest(tmp_path):
    # Three z slices of 2 x 2, each written row by row with x fastest.
    path = tmp_path / "v.raw"
    np.arange(12, dtype="<u2").tofile(path)
    vol = isojax.io.load_raw(path, (2, 2, 3), "uint16")
    assert vol.values[1, 0, 0] == 1 and vol.values[0, 1, 0] == 2 and vol.values[0, 0, 1] == 4


def test_raw_offset_and_errors(tmp_path, arr):
    path = tmp_path / "v.raw"
    path.write_bytes(b"HDR!" + arr.astype("<i2").tobytes(order="F"))
    vol = isojax.io.load_raw(path, arr.shape, "int16", offset=4)
    np.testing.assert_array_equal(vol.values, arr)
    with pytest.raises(ValueError, match="bytes"):
        isojax.io.load_raw(path, arr.shape, "int16")  # offset forgotten
    with pytest.raises(ValueError, match="bytes"):
        isojax.io.load_raw(path, (5, 4, 4), "int16", offset=4)
    with pytest.raises(ValueError, match="byte_order"):
        isojax.io.load_raw(path, arr.shape, "int16", offset=4, byte_order="middle")
    with pytest.raises(ValueError, match="order"):
        isojax.io.load_raw(path, arr.shape, "int16", offset=4, order="A")
    with pytest.raises(FileNotFoundError):
        isojax.io.load_raw(tmp_path / "missing.raw", arr.shape, "int16")


# --------------------------------------------------------------------------- errors


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.nrrd"
    with pytest.raises(FileNotFoundError, match="nope.nrrd"):
        isojax.io.load(missing)


def test_unknown_suffix(tmp_path):
    path = tmp_path / "scan.xyz"
    path.write_bytes(b"0")
    with pytest.raises(ValueError, match=r"\.nrrd"):
        isojax.io.load(path)


def test_2d_npy_rejected(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros((4, 5)))
    with pytest.raises(ValueError, match=r"\(4, 5\)"):
        isojax.io.load(tmp_path / "flat.npy")
    np.save(tmp_path / "rgb.npy", np.zeros((4, 5, 6, 3)))
    with pytest.raises(ValueError, match=r"\(4, 5, 6, 3\)"):
        isojax.io.load(tmp_path / "rgb.npy")


def test_nan_rejected(tmp_path):
    a = np.zeros((3, 3, 3))
    a[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Volume(a)
    np.save(tmp_path / "nan.npy", a)
    with pytest.raises(ValueError, match="NaN"):
        isojax.io.load(tmp_path / "nan.npy")


def test_non_numeric_rejected(tmp_path):
    with pytest.raises(TypeError):
        Volume(np.full((2, 2, 2), "a"))
    np.save(tmp_path / "str.npy", np.full((2, 2, 2), "abc"))
    with pytest.raises(TypeError):
        isojax.io.load(tmp_path / "str.npy")
    with pytest.raises(TypeError):
        isojax.io.load_raw(tmp_path / "str.npy", (2, 2, 2), "U3")


@pytest.mark.parametrize("spacing", [0.0, -1.0, (1.0, 0.0, 1.0), (1.0, 1.0, -2.0)])
def test_bad_spacing_rejected(tmp_path, spacing):
    with pytest.raises(ValueError, match="positive"):
        Volume(np.zeros((2, 2, 2)), spacing=spacing)
    np.save(tmp_path / "v.npy", np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="positive"):
        isojax.io.load(tmp_path / "v.npy", spacing=spacing)


# --------------------------------------------------------------------------- real data


def test_headsq_nrrd():
    path = DATA / "headsq.nrrd"
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent")
    vol = isojax.io.load(path)
    assert vol.shape == (64, 64, 93)
    np.testing.assert_allclose(vol.spacing, [3.2, 3.2, 1.5], rtol=1e-6)
    lo, hi = vol.value_range()
    assert lo < 500 < hi  # the skin isovalue from the data README


# --------------------------------------------------------------------------- examples

SMALL = {"sphere": {"n": 24}, "torus": {"n": 32}, "genus3": {"n": 48}, "gyroid": {"n": 24}}


@pytest.mark.parametrize("name", sorted(examples.EXAMPLES))
def test_example_builds(name):
    vol = examples.example(name, **SMALL.get(name, {}))
    assert isinstance(vol, Volume)
    assert vol.values.dtype == np.float32
    assert np.all(np.isfinite(vol.values))
    level = examples.default_level(name)
    assert examples.EXAMPLES[name][1] == level
    assert vol.values.min() < level < vol.values.max()


@pytest.mark.parametrize("name", ["sphere", "torus", "genus3", "gyroid"])
def test_smooth_examples_normalised_and_centred(name):
    vol = examples.example(name, **SMALL[name])
    assert vol.scale == pytest.approx(1.0)
    np.testing.assert_allclose(vol.bounds.sum(axis=0), 0.0, atol=1e-12)  # centred at 0


@pytest.mark.parametrize("name", ["sphere", "torus", "genus3"])
def test_closed_examples_do_not_touch_the_box(name):
    v = examples.example(name, **SMALL[name]).values
    faces = [v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1]]
    assert min(float(f.min()) for f in faces) > 0


def test_sphere_distance_and_box():
    vol = examples.sphere(n=33, radius=0.3)
    assert vol.shape == (33, 33, 33)
    np.testing.assert_allclose(vol.extent, 1.0)
    np.testing.assert_allclose(vol.origin, -0.5)
    assert vol.values[16, 16, 16] == pytest.approx(-0.3)
    assert vol.values[0, 16, 16] == pytest.approx(0.2)


def test_genus3_shape():
    vol = examples.genus3(n=40)
    assert vol.shape == (40, 22, 10)
    assert vol.extent.argmax() == 0


def test_fig4_corner_order():
    vol = examples.fig4_cube()
    corners = [-3, 3, 1, -1, 2, -1, 12, 1]
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                assert vol.values[dx, dy, dz] == corners[dx + 2 * dy + 4 * dz]
    np.testing.assert_array_equal(vol.spacing, 1.0)
    np.testing.assert_array_equal(vol.origin, 0.0)


def test_unit_cells():
    plane = examples.plane_cell().values
    hyper = examples.hyperbolic_cell().values
    for x in (0, 1):
        for y in (0, 1):
            for z in (0, 1):
                assert plane[x, y, z] == x + y + z
                assert hyper[x, y, z] == x * y


def test_example_registry_errors():
    with pytest.raises(ValueError, match="sphere"):
        examples.example("teapot")
    with pytest.raises(ValueError, match="genus3"):
        examples.default_level("teapot")


def test_load_example_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    vol = isojax.io.load("fig4")
    np.testing.assert_array_equal(vol.values, examples.fig4_cube().values)
    np.save(tmp_path / "plane", np.zeros((2, 2, 2)))  # "plane.npy", not "plane": still example
    np.testing.assert_array_equal(isojax.io.load("plane").values, examples.plane_cell().values)
    with pytest.raises(FileNotFoundError, match="built-in examples"):
        isojax.io.load("teapot")


# --------------------------------------------------------------------------- Volume units


def test_to_unit_to_world_round_trip():
    vol = Volume(np.zeros((5, 9, 3)), spacing=(0.5, 0.25, 2.0), origin=(1.0, -3.0, 10.0))
    assert vol.scale == pytest.approx(4.0)
    rng = np.random.default_rng(0)
    pts = vol.origin + rng.random((10, 3)) * vol.extent
    np.testing.assert_allclose(vol.to_world(vol.to_unit(pts)), pts)
    np.testing.assert_allclose(vol.to_unit(vol.bounds[0]), 0.0)
    assert vol.to_unit(vol.bounds[1]).max() == pytest.approx(1.0)


def test_normalized_longest_edge_is_one():
    vol = Volume(np.zeros((5, 9, 3)), spacing=(0.5, 0.25, 2.0), origin=(1.0, -3.0, 10.0))
    unit = vol.normalized()
    assert unit.scale == pytest.approx(1.0)
    np.testing.assert_allclose(unit.extent, vol.extent / vol.scale)
    np.testing.assert_array_equal(unit.origin, 0.0)
