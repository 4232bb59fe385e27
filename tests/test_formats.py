"""Formats that imaging and FEM tools read (issue 16): meshes to .vtu/.msh/.inp
through meshio and to legacy .vtk and .vtp (written here, read back with VTK's own
readers where VTK is installed), points to .vtp; every file complete or absent."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh

from isojax import _formats, cli
from isojax._atomic import TEMP_MARK

meshio = pytest.importorskip("meshio")


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def read_vtp(path):
    """Points, cells (connectivity split by offsets) and point data of a .vtp file."""
    piece = ET.parse(path).getroot().find("PolyData/Piece")

    def arr(node, name):
        a = next(d for d in node.iter("DataArray") if d.get("Name") == name)
        v = np.array(a.text.split(), float)
        return v.reshape(-1, int(a.get("NumberOfComponents")))

    pts = arr(piece.find("Points"), "Points")
    kind = "Polys" if int(piece.get("NumberOfPolys")) else "Verts"
    conn = arr(piece.find(kind), "connectivity").ravel().astype(int)
    offs = arr(piece.find(kind), "offsets").ravel().astype(int)
    cells = np.split(conn, offs[:-1])
    data = {
        d.get("Name"): arr(piece.find("PointData"), d.get("Name"))
        for d in piece.find("PointData").iter("DataArray")
    }
    assert int(piece.get("NumberOfPoints")) == len(pts)
    return pts, cells, data


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The same mesh (same seed) as a PLY, written by trimesh."""
    path = tmp_path_factory.mktemp("ref") / "m.ply"
    assert cli.main(["mesh", "torus", "-r", "0.06", "-o", str(path), "-q"]) == 0
    return trimesh.load(path, process=False)


@pytest.mark.parametrize("suffix", [".vtu", ".msh", ".inp"])
def test_meshio_formats_read_back(tmp_path, capsys, reference, suffix):
    out = tmp_path / f"m{suffix}"
    code, _, err = run(capsys, "mesh", "torus", "-r", 0.06, "-o", out, "-q")
    assert code == 0, err
    m = meshio.read(out)
    np.testing.assert_allclose(m.points, reference.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(m.cells_dict["triangle"], reference.faces)  # winding kept
    assert not [p for p in tmp_path.iterdir() if TEMP_MARK in p.name]


def test_legacy_vtk_mesh(tmp_path, capsys, reference):
    """POLYDATA, file version 4.2 (what 3D Slicer writes; VTK < 9 reads no 5.1)."""
    out = tmp_path / "m.vtk"
    code, _, err = run(capsys, "mesh", "torus", "-r", 0.06, "-o", out, "-q")
    assert code == 0, err
    head = out.read_bytes()[:120].split(b"\n")
    assert head[0] == b"# vtk DataFile Version 4.2" and head[3] == b"DATASET POLYDATA"
    pv = pytest.importorskip("pyvista")
    poly = pv.read(out)
    np.testing.assert_allclose(poly.points, reference.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(poly.regular_faces, reference.faces)  # winding kept
    assert not [p for p in tmp_path.iterdir() if TEMP_MARK in p.name]


def test_vtp_mesh_and_points(tmp_path, capsys, reference):
    code, _, err = run(capsys, "mesh", "torus", "-r", 0.06, "-o", tmp_path / "m.vtp", "-q")
    assert code == 0, err
    pts, cells, _ = read_vtp(tmp_path / "m.vtp")
    np.testing.assert_allclose(pts, reference.vertices, rtol=0, atol=1e-6)  # PLY is float32
    np.testing.assert_array_equal(np.array(cells), reference.faces)

    code, _, err = run(capsys, "sample", "sphere", "-n", 500, "-o", tmp_path / "s.vtp", "-q")
    assert code == 0, err
    code, _, err = run(capsys, "sample", "sphere", "-n", 500, "-o", tmp_path / "s.npz", "-q")
    assert code == 0, err
    pts, cells, data = read_vtp(tmp_path / "s.vtp")
    ref = np.load(tmp_path / "s.npz")
    np.testing.assert_allclose(pts, ref["points"], rtol=1e-6)
    np.testing.assert_allclose(data["Normals"], ref["normals"], rtol=1e-6)
    assert [c.tolist() for c in cells] == [[i] for i in range(500)]

    code, _, err = run(capsys, "poisson-disk", "sphere", "-r", 0.1, "-o", tmp_path / "p.vtp", "-q")
    assert code == 0, err
    code, _, err = run(capsys, "poisson-disk", "sphere", "-r", 0.1, "-o", tmp_path / "p.npz", "-q")
    assert code == 0, err
    pts, _, data = read_vtp(tmp_path / "p.vtp")
    ref = np.load(tmp_path / "p.npz")
    np.testing.assert_allclose(pts, ref["points"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(data["radius"].ravel(), ref["radii"])


def test_missing_meshio_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "meshio", None)
    code, _, err = run(capsys, "mesh", "sphere", "-r", 0.1, "-o", tmp_path / "m.vtu", "-q")
    assert code == 2 and "isojax[mesh]" in err
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "m.vtu"
    out.write_bytes(b"old")

    def broken(path, mesh, file_format=None):
        with open(path, "wb") as f:
            f.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(meshio, "write", broken)
    mesh = trimesh.creation.icosahedron()
    with pytest.raises(RuntimeError, match="disk full"):
        _formats.write_mesh(out, mesh)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.vtu"]
