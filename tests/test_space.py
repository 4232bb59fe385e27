"""Coordinate systems of the outputs (issue 16): RAS for NIfTI, LPS for DICOM, an NRRD's
``space``; the SPACE=RAS/LPS tags that 3D Slicer reads, and ``--space``.

Slicer (>= 4.11) reads a model file without a tag as LPS, so an untagged RAS mesh
shows up mirrored in x and y. The tags are read back here with the VTK readers
and calls that Slicer's ``vtkMRMLModelStorageNode`` uses: ``vtkPolyDataReader`` /
``vtkSTLReader.GetHeader()``, ``vtkPLYReader.GetComments()``,
``vtkOBJReader.GetComment()`` and the ``SPACE`` field data of a ``.vtp``.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import nibabel as nib
import nrrd
import numpy as np
import pytest
import trimesh

from isojax import _space, cli

SHAPE = (20, 18, 16)
SPACING = (1.5, 1.5, 2.0)
LEVEL = "500"
RADIUS = "0.12"


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _values():
    i, j, k = np.meshgrid(*map(np.arange, SHAPE), indexing="ij")
    r = np.sqrt(((i - 9.3) / 6.5) ** 2 + ((j - 8.1) / 5.8) ** 2 + ((k - 7.4) / 5.1) ** 2)
    return (1000 * (1.2 - r)).astype(np.float32)  # bright solid: inside is above the level


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """The same values as NIfTI (flipped x, y: the usual RAS affine), NRRD in three
    spaces, and .npy (no space)."""
    d = tmp_path_factory.mktemp("scans")
    affine = np.diag([-SPACING[0], -SPACING[1], SPACING[2], 1.0])
    affine[:3, 3] = (40.0, 30.0, -20.0)
    nib.save(nib.Nifti1Image(_values(), affine), d / "scan.nii.gz")
    for name, space in [("lps", "left-posterior-superior"), ("las", "left-anterior-superior"),
                        ("xyz", "scanner-xyz")]:  # fmt: skip
        header = {"space": space, "space directions": np.diag(SPACING), "space origin": [5, 6, 7]}
        nrrd.write(str(d / f"{name}.nrrd"), _values(), header)
    np.save(d / "scan.npy", _values())
    return d


def read_vtk(path):
    """Header line, points and triangles of the binary legacy POLYDATA isojax writes."""
    data = path.read_bytes()
    lines = data.split(b"\n", 5)
    assert lines[0] == b"# vtk DataFile Version 4.2" and lines[2] == b"BINARY"
    n = int(lines[4].split()[1])
    rest = lines[5]
    pts = np.frombuffer(rest[: 24 * n], ">f8").reshape(n, 3)
    poly_line, _, body = rest[24 * n + 1 :].partition(b"\n")
    k = int(poly_line.split()[1])
    cells = np.frombuffer(body[: 16 * k], ">i4").reshape(k, 4)
    assert (cells[:, 0] == 3).all()
    return lines[1].decode(), pts, cells[:, 1:].astype(np.int64)


def mesh(capsys, source, out, *extra):
    code, _, err = run(capsys, "mesh", source, "--level", LEVEL, "-r", RADIUS, "-o", out, "-q",
                       *extra)  # fmt: skip
    assert code == 0, err
    return read_vtk(out) if out.suffix == ".vtk" else None


def test_space_of_each_source(scans, tmp_path):
    assert _space.of_source(scans / "scan.nii.gz") == "RAS"
    assert _space.of_source(scans / "lps.nrrd") == "LPS"
    assert _space.of_source(scans / "las.nrrd") == "LAS"
    assert _space.of_source(scans / "xyz.nrrd") is None  # no anatomical meaning
    assert _space.of_source(scans / "scan.npy") is None
    assert _space.of_source("sphere") is None  # a built-in example
    (tmp_path / "series").mkdir()
    (tmp_path / "series" / "a.dcm").write_bytes(b"")
    assert _space.of_source(tmp_path / "series") == "LPS"  # a folder of DICOM files
    assert _space.of_source(tmp_path / "series" / "a.dcm") == "LPS"
    assert _space.of_source([tmp_path / "series" / "a.dcm"]) == "LPS"
    assert _space.tag("RAS") == "SPACE=RAS" and _space.tag("LAS") is None
    np.testing.assert_array_equal(_space.signs("RAS", "LPS"), [-1, -1, 1])
    np.testing.assert_array_equal(_space.signs("LAS", "RAS"), [-1, 1, 1])
    with pytest.raises(ValueError, match="same axes"):
        _space.signs("RAS", "SAR")


def test_shared_data_is_lps():
    from pathlib import Path

    path = Path(__file__).parents[1] / ".." / "shared" / "data" / "headsq.nrrd"
    if not path.exists():
        pytest.skip(f"no {path}")
    assert _space.of_source(path) == "LPS"


def test_vtk_header_names_the_inputs_space(scans, tmp_path, capsys):
    head, pts, _ = mesh(capsys, scans / "scan.nii.gz", tmp_path / "a.vtk")
    assert head == "isojax output. SPACE=RAS"
    assert pts[:, 0].max() < 40.5 and pts[:, 1].max() < 30.5  # the flipped axes: RAS
    head, _, _ = mesh(capsys, scans / "lps.nrrd", tmp_path / "b.vtk")
    assert head == "isojax output. SPACE=LPS"
    # negative control: no space known, no tag (Slicer would assume LPS)
    head, _, _ = mesh(capsys, scans / "scan.npy", tmp_path / "c.vtk")
    assert head == "isojax output"


def test_dicom_input_is_tagged_lps(tmp_path, capsys):
    pytest.importorskip("pydicom")
    from test_dicom import _truth, write_series

    folder = tmp_path / "ct"
    write_series(folder, _truth(), row_dir=(1, 0, 0), col_dir=(0, 1, 0), origin=(-10, -20, 5))
    head, _, _ = mesh(capsys, folder, tmp_path / "m.vtk")
    assert head == "isojax output. SPACE=LPS"


def _slicer_tag(path) -> str | None:
    """The tag as Slicer's model storage node finds it (VTK's readers)."""
    vtk = pytest.importorskip("vtk")
    suffix = path.suffix
    if suffix == ".vtk":
        r = vtk.vtkPolyDataReader()
        r.SetFileName(str(path))
        r.Update()
        return r.GetHeader()
    if suffix == ".vtp":
        r = vtk.vtkXMLPolyDataReader()
        r.SetFileName(str(path))
        r.Update()
        a = r.GetOutput().GetFieldData().GetAbstractArray("SPACE")
        return None if a is None else "SPACE=" + a.GetValue(0)
    if suffix == ".stl":
        r = vtk.vtkSTLReader()
        r.SetFileName(str(path))
        r.Update()
        return r.GetHeader()
    if suffix == ".ply":
        r = vtk.vtkPLYReader()
        r.SetFileName(str(path))
        r.Update()
        c = r.GetComments()
        return " ".join(c.GetValue(i) for i in range(c.GetNumberOfValues()))
    r = vtk.vtkOBJReader()
    r.SetFileName(str(path))
    r.Update()
    return r.GetComment()


@pytest.mark.parametrize("suffix", [".vtk", ".vtp", ".stl", ".ply", ".obj"])
def test_every_slicer_format_is_tagged(scans, tmp_path, capsys, suffix):
    ref = mesh(capsys, scans / "scan.nii.gz", tmp_path / "ref.vtk")
    out = tmp_path / f"m{suffix}"
    mesh(capsys, scans / "scan.nii.gz", out)
    assert "SPACE=RAS" in (_slicer_tag(out) or "")
    if suffix in (".stl", ".ply", ".obj"):  # the tag leaves the file readable
        m = trimesh.load(out, process=False)
        if suffix == ".stl":  # STL stores every triangle's corners
            np.testing.assert_allclose(m.vertices.reshape(-1, 3, 3)[:, 0], ref[1][ref[2][:, 0]],
                                       atol=1e-4)  # fmt: skip
        else:
            np.testing.assert_allclose(m.vertices, ref[1], atol=1e-4)
            np.testing.assert_array_equal(m.faces, ref[2])
    # negative control: an input without a space gives no tag
    mesh(capsys, scans / "scan.npy", out)
    assert "SPACE=" not in (_slicer_tag(out) or "")


def test_space_option_negates_x_and_y(scans, tmp_path, capsys):
    _, ras, faces = mesh(capsys, scans / "scan.nii.gz", tmp_path / "ras.vtk")
    head, lps, faces2 = mesh(capsys, scans / "scan.nii.gz", tmp_path / "lps.vtk", "--space", "lps")
    assert head == "isojax output. SPACE=LPS"
    np.testing.assert_array_equal(lps, ras * [-1, -1, 1])
    np.testing.assert_array_equal(faces2, faces)  # a rotation: the winding stays outward
    assert trimesh.Trimesh(lps, faces2, process=False).volume > 0
    _, same, _ = mesh(capsys, scans / "scan.nii.gz", tmp_path / "same.vtk", "--space", "ras")
    np.testing.assert_array_equal(same, ras)  # already RAS: unchanged
    _, lps_in, _ = mesh(capsys, scans / "lps.nrrd", tmp_path / "n1.vtk")
    head, ras_out, _ = mesh(capsys, scans / "lps.nrrd", tmp_path / "n2.vtk", "--space", "ras")
    assert head == "isojax output. SPACE=RAS"
    np.testing.assert_array_equal(ras_out, lps_in * [-1, -1, 1])


def test_space_option_rewinds_a_reflection(scans, tmp_path, capsys):
    _, las, faces = mesh(capsys, scans / "las.nrrd", tmp_path / "las.vtk")
    head, ras, faces2 = mesh(capsys, scans / "las.nrrd", tmp_path / "ras.vtk", "--space", "ras")
    assert head == "isojax output. SPACE=RAS"
    np.testing.assert_array_equal(ras, las * [-1, 1, 1])
    np.testing.assert_array_equal(faces2, faces[:, ::-1])
    assert trimesh.Trimesh(ras, faces2, process=False).volume > 0
    # negative control: the mirrored vertices with the old winding are inside out
    assert trimesh.Trimesh(ras, faces, process=False).volume < 0
    assert head != _space.tag("LAS")  # Slicer knows no LAS: the LAS file had no tag
    assert read_vtk(tmp_path / "las.vtk")[0] == "isojax output"


def test_points_follow_the_space(scans, tmp_path, capsys):
    args = ["sample", scans / "scan.nii.gz", "--level", LEVEL, "-n", 200, "-q"]
    assert run(capsys, *args, "-o", tmp_path / "a.npz")[0] == 0
    assert run(capsys, *args, "-o", tmp_path / "b.vtp", "--space", "lps")[0] == 0
    ref = np.load(tmp_path / "a.npz")
    root = ET.parse(tmp_path / "b.vtp").getroot()
    field = root.find("PolyData/FieldData/DataArray")
    assert field.get("Name") == "SPACE" and field.get("type") == "String"
    assert bytes(int(c) for c in field.text.split()) == b"LPS\0"
    arrays = {a.get("Name"): np.array(a.text.split(), float) for a in root.iter("DataArray")}
    np.testing.assert_allclose(arrays["Points"].reshape(-1, 3), ref["points"] * [-1, -1, 1],
                               rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(arrays["Normals"].reshape(-1, 3), ref["normals"] * [-1, -1, 1],
                               rtol=1e-6)  # fmt: skip
    pd = ["poisson-disk", scans / "lps.nrrd", "--level", LEVEL, "-r", RADIUS, "-q"]
    assert run(capsys, *pd, "-o", tmp_path / "p.npz")[0] == 0
    assert run(capsys, *pd, "-o", tmp_path / "p.ply", "--space", "ras")[0] == 0
    data = (tmp_path / "p.ply").read_bytes()
    head = data[: data.index(b"end_header\n")].decode()
    assert "comment SPACE=RAS\n" in head
    n = int(re.search(r"element vertex (\d+)", head).group(1))
    body = np.frombuffer(data[len(head) + 11 :], "<f4").reshape(n, 4)
    np.testing.assert_allclose(body[:, :3], np.load(tmp_path / "p.npz")["points"] * [-1, -1, 1],
                               rtol=1e-6)  # fmt: skip


def test_space_option_needs_a_known_space(scans, tmp_path, capsys):
    for source, level in [("sphere", 0), (scans / "scan.npy", LEVEL), (scans / "xyz.nrrd", LEVEL)]:
        code, _, err = run(capsys, "mesh", source, "--level", level, "-r", RADIUS, "--space",
                           "lps", "-o", tmp_path / "m.vtk", "-q")  # fmt: skip
        assert code == 2 and "is not known" in err, err
    assert not (tmp_path / "m.vtk").exists()


def test_info_says_the_space(scans, capsys):
    code, out, err = run(capsys, "info", scans / "scan.nii.gz")
    assert code == 0, err
    assert re.search(r"^space\s+RAS mm: outputs are tagged SPACE=RAS", out, re.M)
    assert re.search(r"^space\s+LPS mm", run(capsys, "info", scans / "lps.nrrd")[1], re.M)
    assert re.search(r"^space\s+LAS mm;.*--space ras or lps",
                     run(capsys, "info", scans / "las.nrrd")[1], re.M)  # fmt: skip
    assert re.search(r"^space\s+not recorded", run(capsys, "info", scans / "scan.npy")[1], re.M)


def test_space_of_odd_sources_opens_nothing_it_should_not(tmp_path, capsys):
    import os

    fifo = tmp_path / "pipe.nrrd"
    os.mkfifo(fifo)  # opening it for reading would block: it must not be opened
    assert _space.of_source(fifo) is None
    code, _, err = run(capsys, "mesh", fifo, "--level", 1, "-r", RADIUS, "--space", "lps",
                       "-o", tmp_path / "m.vtk", "-q")  # fmt: skip
    assert code == 2 and "is a FIFO" in err and "is not known" not in err, err
    broken = tmp_path / "broken.nrrd"
    broken.write_bytes(b"NRRD0005\ntype: nonsense\n\n")
    assert _space.of_source(broken) is None
    code, _, err = run(capsys, "mesh", tmp_path / "absent.nii.gz", "--level", 1, "-r", RADIUS,
                       "--space", "lps", "-o", tmp_path / "m.vtk", "-q")  # fmt: skip
    assert code == 2 and "no such file" in err, err
