"""DICOM series (issue 16): written here with pydicom, read back by isojax.load.

The oracle is the DICOM standard's own geometry, computed here independently of
the loader: the centre of pixel (row j, column i) of a slice is
``ImagePositionPatient + i * dx * row_dir + j * dy * col_dir`` with
``(dy, dx) = PixelSpacing`` and ``(row_dir, col_dir) = ImageOrientationPatient``.
"""

from __future__ import annotations

import sys

import jax
import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

import isojax

pydicom = pytest.importorskip("pydicom")
from pydicom.dataset import FileDataset, FileMetaDataset  # noqa: E402
from pydicom.uid import ExplicitVRLittleEndian, generate_uid  # noqa: E402

CT_IMAGE = "1.2.840.10008.5.1.4.1.1.2"
KEY = jax.random.key(3)
NX, NY, NZ = 18, 14, 12
PIXEL = (0.8, 1.1)  # PixelSpacing = (row spacing dy, column spacing dx)
DZ = 1.7
SLOPE, INTERCEPT = 2.0, -1024.0


def _truth():
    """Stored values ``[column i, row j, slice k]`` of an off-centre ellipsoid (int16)."""
    i, j, k = np.meshgrid(np.arange(NX), np.arange(NY), np.arange(NZ), indexing="ij")
    r = np.sqrt(((i - 8.3) / 5.5) ** 2 + ((j - 6.1) / 4.2) ** 2 + ((k - 5.4) / 3.9) ** 2)
    return np.round(1500 - 600 * r).astype(np.int16)  # HU = 2 * stored - 1024


def write_series(
    folder,
    stored,
    *,
    row_dir,
    col_dir,
    origin,
    positions=None,
    uid=None,
    name="im",
    slope=SLOPE,
    intercept=INTERCEPT,
    thickness=5.0,
    order=None,
):
    """One file per slice ``stored[:, :, k]`` at ``positions[k]`` (default: an even stack
    along ``row_dir x col_dir``), written in ``order`` (a permutation) with shuffled names."""
    folder.mkdir(exist_ok=True)
    row_dir, col_dir = np.asarray(row_dir, float), np.asarray(col_dir, float)
    normal = np.cross(row_dir, col_dir)
    nz = stored.shape[2]
    if positions is None:
        positions = [np.asarray(origin) + k * DZ * normal for k in range(nz)]
    uid = uid or generate_uid()
    order = range(nz) if order is None else order
    paths = []
    for n, k in enumerate(order):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CT_IMAGE
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        path = folder / f"{name}{(7 * n + 3) % 101:03d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = CT_IMAGE
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.SeriesInstanceUID = uid
        ds.SeriesDescription = name
        ds.Modality = "CT"
        ds.InstanceNumber = n + 1
        ds.ImageOrientationPatient = [float(x) for x in np.r_[row_dir, col_dir]]
        ds.ImagePositionPatient = [float(x) for x in positions[k]]
        ds.PixelSpacing = list(PIXEL)
        ds.SliceThickness = thickness  # deliberately not the step: must be ignored
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        ds.Rows, ds.Columns = stored.shape[1], stored.shape[0]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
        ds.PixelRepresentation = 1
        ds.PixelData = np.ascontiguousarray(stored[:, :, k].T).astype("<i2").tobytes()
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths


ROTATION = Rotation.from_euler("zyx", [25, -15, 40], degrees=True).as_matrix()
CASES = {
    "axial": (np.eye(3), None),
    "rotated": (ROTATION, None),
    # rows run towards -x and columns towards +z (a flipped coronal-like stack), and the
    # files are written from the top slice down: the loader must sort along the normal
    "flipped": (np.array([[-1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), "reversed"),
    "rotated, shuffled": (ROTATION @ np.diag([1.0, -1.0, -1.0]), "shuffled"),
}


def _order(kind):
    if kind == "reversed":
        return list(range(NZ))[::-1]
    if kind == "shuffled":
        return list(np.random.default_rng(0).permutation(NZ))
    return None


def _oracle(ipp, row_dir, col_dir, i, j):
    """Patient coordinates of pixel (column i, row j) of the slice at ``ipp``."""
    dy, dx = PIXEL
    return ipp + np.multiply.outer(i * dx, row_dir) + np.multiply.outer(j * dy, col_dir)


@pytest.mark.parametrize("case", sorted(CASES))
def test_voxels_and_samples_in_patient_coordinates(tmp_path, case):
    direction, kind = CASES[case]
    row_dir, col_dir = direction[:, 0], direction[:, 1]
    origin = np.array([-120.0, 35.5, 410.0])
    stored = _truth()
    paths = write_series(
        tmp_path / "s",
        stored,
        row_dir=row_dir,
        col_dir=col_dir,
        origin=origin,
        order=_order(kind),
    )
    for source in (tmp_path / "s", paths, paths[0]):  # folder, list, one file of the series
        vol = isojax.load(source)
        assert vol.shape == (NX, NY, NZ)
        # spacing from PixelSpacing (dx = column spacing first) and the positions
        np.testing.assert_allclose(vol.spacing, [PIXEL[1], PIXEL[0], DZ], rtol=1e-9)
        # rescale applied: HU
        np.testing.assert_array_equal(vol.values, SLOPE * stored.astype(np.int64) + INTERCEPT)

    # every voxel of the volume sits where DICOM puts that pixel (and holds its value)
    normal = np.cross(row_dir, col_dir)
    i, j = np.meshgrid(np.arange(NX), np.arange(NY), indexing="ij")
    for k in (0, 5, NZ - 1):
        ipp = origin + k * DZ * normal
        want = _oracle(ipp, row_dir, col_dir, i, j)
        idx = np.stack([i, j, np.full_like(i, k)], axis=-1).astype(float)
        got = idx @ vol.affine[:3, :3].T + vol.affine[:3, 3]
        np.testing.assert_allclose(got, want, atol=1e-9)

    # samples: on the surface of the written data, at DICOM's patient coordinates
    level = 900.0
    pts, _ = isojax.sample(KEY, isojax.isosurface(vol, level), 2000)
    pts = np.asarray(pts, np.float64)
    # invert the oracle: p = origin + i dx row + j dy col + k dz normal
    m = np.stack([PIXEL[1] * row_dir, PIXEL[0] * col_dir, DZ * normal], axis=1)
    ijk = np.linalg.solve(m, (pts - origin).T)
    hu = SLOPE * stored.astype(np.float64) + INTERCEPT
    vals = map_coordinates(hu, ijk, order=1, mode="nearest")
    assert np.abs(vals - level).max() < 0.1  # HU; float32 points on a ~300 HU/voxel slope
    # negative control: a loader that dropped the orientation fails the same oracle
    if case != "axial":
        bad, _ = isojax.sample(KEY, isojax.isosurface(vol.aligned(), level), 2000)
        ijk = np.linalg.solve(m, (np.asarray(bad, np.float64) - origin).T)
        assert np.abs(map_coordinates(hu, ijk, order=1, mode="nearest") - level).max() > 100


def test_slice_thickness_is_not_the_spacing(tmp_path):
    write_series(
        tmp_path / "s",
        _truth(),
        row_dir=[1, 0, 0],
        col_dir=[0, 1, 0],
        origin=[0, 0, 0],
        thickness=0.5,
    )
    assert isojax.load(tmp_path / "s").spacing[2] == pytest.approx(DZ)


def test_oriented_false_is_voxel_aligned(tmp_path):
    write_series(
        tmp_path / "s", _truth(), row_dir=ROTATION[:, 0], col_dir=ROTATION[:, 1], origin=[1, 2, 3]
    )
    vol = isojax.load(tmp_path / "s", oriented=False)
    assert vol.direction is None
    np.testing.assert_allclose(vol.spacing, [PIXEL[1], PIXEL[0], DZ])


def test_float_rescale_and_no_rescale(tmp_path):
    stored = _truth()
    write_series(
        tmp_path / "a",
        stored,
        row_dir=[1, 0, 0],
        col_dir=[0, 1, 0],
        origin=[0, 0, 0],
        slope=0.5,
        intercept=-3.25,
    )
    vol = isojax.load(tmp_path / "a")
    assert vol.values.dtype == np.float32
    np.testing.assert_allclose(vol.values, 0.5 * stored - 3.25)
    write_series(
        tmp_path / "b",
        stored,
        row_dir=[1, 0, 0],
        col_dir=[0, 1, 0],
        origin=[0, 0, 0],
        slope=1.0,
        intercept=0.0,
    )
    vol = isojax.load(tmp_path / "b")
    assert vol.values.dtype == np.int16
    np.testing.assert_array_equal(vol.values, stored)


def _stack(origin, steps):
    return [np.asarray(origin, float) + np.array([0, 0, z]) for z in np.r_[0, np.cumsum(steps)]]


def test_uneven_spacing_is_refused(tmp_path):
    steps = [DZ] * 5 + [1.3 * DZ] + [DZ] * 5
    write_series(
        tmp_path / "s",
        _truth(),
        row_dir=[1, 0, 0],
        col_dir=[0, 1, 0],
        origin=[0, 0, 0],
        positions=_stack([0, 0, 0], steps),
    )
    with pytest.raises(ValueError, match="uneven slice spacing"):
        isojax.load(tmp_path / "s")


def test_gap_is_refused(tmp_path):
    stored = _truth()
    paths = write_series(
        tmp_path / "s", stored, row_dir=[1, 0, 0], col_dir=[0, 1, 0], origin=[0, 0, 0]
    )
    paths[6].unlink()  # one slice missing
    with pytest.raises(ValueError, match=r"gap in the series: 1 slice\(s\) missing"):
        isojax.load(tmp_path / "s")


def test_tilted_stack_is_refused(tmp_path):
    tilt = [np.array([0.0, 0.3 * k, DZ * k]) for k in range(NZ)]  # gantry tilt: shear
    write_series(
        tmp_path / "s",
        _truth(),
        row_dir=[1, 0, 0],
        col_dir=[0, 1, 0],
        origin=[0, 0, 0],
        positions=tilt,
    )
    with pytest.raises(ValueError, match="sheared grid"):
        isojax.load(tmp_path / "s")


def test_two_series_in_a_folder(tmp_path):
    stored = _truth()
    folder = tmp_path / "study"
    a, b = "1.2.826.0.1.3680043.8.498.1", "1.2.826.0.1.3680043.8.498.2"
    write_series(
        folder, stored, row_dir=[1, 0, 0], col_dir=[0, 1, 0], origin=[0, 0, 0], uid=a, name="bone"
    )
    write_series(
        folder,
        stored[:, :, :6],
        row_dir=[0, 1, 0],
        col_dir=[1, 0, 0],
        origin=[5, 5, 5],
        uid=b,
        name="soft",
    )
    (folder / "README.txt").write_text("not DICOM, skipped")
    with pytest.raises(ValueError, match="holds 2 DICOM series") as e:
        isojax.load(folder)
    assert a in str(e.value) and b in str(e.value) and "'soft'" in str(e.value)
    assert isojax.load(folder, series=a).shape == (NX, NY, NZ)
    vb = isojax.load(folder, series=b)
    assert vb.shape == (NX, NY, 6)
    np.testing.assert_allclose(vb.direction[:, 2], [0, 0, -1])  # row x col of this series
    with pytest.raises(ValueError, match="no series with SeriesInstanceUID"):
        isojax.load(folder, series="1.2.3")
    # a list of files that mixes the two series
    files = sorted(folder.glob("*.dcm"))
    with pytest.raises(ValueError, match="mixes 2 DICOM series"):
        isojax.load(files)


def test_mixed_image_sizes_are_refused(tmp_path):
    folder = tmp_path / "s"
    uid = generate_uid()
    write_series(folder, _truth(), row_dir=[1, 0, 0], col_dir=[0, 1, 0], origin=[0, 0, 0], uid=uid)
    write_series(
        folder,
        _truth()[:10, :, :1],
        row_dir=[1, 0, 0],
        col_dir=[0, 1, 0],
        origin=[0, 0, 50],
        uid=uid,
        name="x",
    )
    with pytest.raises(ValueError, match="mixed series.*image size"):
        isojax.load(folder)


def test_untrusted_files(tmp_path):
    paths = write_series(
        tmp_path / "s", _truth(), row_dir=[1, 0, 0], col_dir=[0, 1, 0], origin=[0, 0, 0]
    )
    # truncated pixel data: the declared size is checked before decoding
    ds = pydicom.dcmread(paths[3])
    ds.PixelData = ds.PixelData[: len(ds.PixelData) // 2]
    ds.save_as(paths[3])
    with pytest.raises(ValueError, match=r"declare \d+ bytes of pixel data.*truncated"):
        isojax.load(tmp_path / "s")
    # headers whose Rows x Columns claim a huge image: refused before any allocation
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.Rows, ds.Columns = 60000, 60000
        ds.save_as(p)
    with pytest.raises(ValueError, match=r"declare 7200000000 bytes of pixel data.*truncated"):
        isojax.load(tmp_path / "s")
    # garbage in a list of files, and a missing geometry attribute
    junk = tmp_path / "junk.dcm"
    junk.write_bytes(b"\0" * 128 + b"DICM" + b"\xff" * 300)
    with pytest.raises(ValueError, match="junk.dcm"):
        isojax.load([junk, paths[0]])
    (tmp_path / "t").mkdir()
    q = write_series(
        tmp_path / "t", _truth(), row_dir=[1, 0, 0], col_dir=[0, 1, 0], origin=[0, 0, 0]
    )
    ds = pydicom.dcmread(q[2])
    del ds.ImagePositionPatient
    ds.save_as(q[2])
    with pytest.raises(ValueError, match="ImagePositionPatient is missing"):
        isojax.load(q)


def test_folder_without_images(tmp_path):
    (tmp_path / "notes.txt").write_text("nothing here")
    with pytest.raises(ValueError, match="no .tif/.tiff slices and no DICOM"):
        isojax.load(tmp_path)
    with pytest.raises(ValueError, match="series=.*only applies to DICOM"):
        isojax.load(tmp_path / "notes.txt", series="1.2")


def test_missing_pydicom_names_the_extra(tmp_path, monkeypatch):
    write_series(tmp_path / "s", _truth(), row_dir=[1, 0, 0], col_dir=[0, 1, 0], origin=[0, 0, 0])
    monkeypatch.setitem(sys.modules, "pydicom", None)  # import pydicom raises ImportError
    with pytest.raises(ImportError, match=r"isojax\[dicom\]"):
        isojax.load(tmp_path / "s")


def test_cli_reads_a_chosen_series(tmp_path, capsys):
    from isojax import cli

    folder = tmp_path / "study"
    a, b = "1.2.826.0.1.3680043.8.498.1", "1.2.826.0.1.3680043.8.498.2"
    for uid, name in ((a, "one"), (b, "two")):
        write_series(
            folder,
            _truth(),
            row_dir=[1, 0, 0],
            col_dir=[0, 1, 0],
            origin=[0, 0, 0],
            uid=uid,
            name=name,
        )
    assert cli.main(["area", str(folder), "--level", "900", "-n", "20000"]) == 2
    assert b in capsys.readouterr().err
    assert cli.main(["area", str(folder), "--level", "900", "-n", "20000", "--series", b]) == 0
    assert "area" in capsys.readouterr().out
