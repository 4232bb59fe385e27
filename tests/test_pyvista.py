"""pyvista interop (issue 16): isojax.to_pyvista and Volume.from_pyvista.

The oracle for positions is the affine itself (nibabel's ``apply_affine`` of the
voxel indices, computed here), against the points VTK generates for the image
(``image.points``, which applies VTK's own origin/spacing/direction); the oracle
for the point order is VTK's documented x-fastest numbering.
"""

from __future__ import annotations

import doctest
import subprocess
import sys

import jax
import numpy as np
import pytest
import trimesh
from nibabel.affines import apply_affine
from scipy.spatial.transform import Rotation

import isojax
import isojax._pyvista

pv = pytest.importorskip("pyvista")

SHAPE = (5, 4, 3)  # three different lengths: a transposed order cannot hide


def _affine(direction, spacing=(0.7, 1.3, 2.1), origin=(-12.0, 40.5, 7.25)):
    a = np.eye(4)
    a[:3, :3] = np.asarray(direction, float) * np.asarray(spacing)
    a[:3, 3] = origin
    return a


DIRECTIONS = {
    "identity": np.eye(3),
    "flips": np.diag([-1.0, -1.0, 1.0]),  # the common NIfTI/DICOM relation
    "rotated": Rotation.from_euler("zyx", [31, -17, 53], degrees=True).as_matrix(),
    "rotated-reflected": Rotation.from_euler("xz", [40, 110], degrees=True).as_matrix()
    @ np.diag([1.0, -1.0, 1.0]),
    "permutation": np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]),
}


def _volume(direction, dtype=np.int16):
    values = np.random.default_rng(1).integers(-1000, 3000, SHAPE).astype(dtype)
    return isojax.Volume.from_affine(values, _affine(direction))


def _mismatches(image, vol) -> int:
    """Voxels whose VTK point is not at ``affine @ (i, j, k, 1)`` or does not hold
    ``values[i, j, k]``, with VTK's numbering ``n = i + nx * (j + ny * k)``."""
    nx, ny, nz = vol.shape
    ijk = np.stack(np.meshgrid(*map(np.arange, vol.shape), indexing="ij"), -1).reshape(-1, 3)
    n = ijk[:, 0] + nx * (ijk[:, 1] + ny * ijk[:, 2])
    at = ~np.all(np.isclose(image.points[n], apply_affine(vol.affine, ijk), atol=1e-9), axis=1)
    vals = np.asarray(image.active_scalars)[n] != vol.values[tuple(ijk.T)]
    return int(np.sum(at | vals))


@pytest.mark.parametrize("which", list(DIRECTIONS))
def test_volume_points_are_the_voxels_world_positions(which):
    vol = _volume(DIRECTIONS[which])
    image = isojax.to_pyvista(vol)
    assert isinstance(image, pv.ImageData) and image.dimensions == SHAPE
    assert image.active_scalars_name == "values" and image.active_scalars.dtype == np.int16
    assert _mismatches(image, vol) == 0
    # the same positions through isojax's own map (aligned frame -> world)
    ijk = np.array([[0, 0, 0], [4, 0, 0], [0, 3, 0], [0, 0, 2], [4, 3, 2], [2, 1, 1]])
    world = vol._world(vol.origin + ijk * vol.spacing)
    n = ijk[:, 0] + 5 * (ijk[:, 1] + 4 * ijk[:, 2])
    np.testing.assert_allclose(image.points[n], world, atol=1e-9)


def test_position_check_detects_a_transposed_order():
    # negative control: C order (z fastest) puts the values at the wrong points
    vol = _volume(DIRECTIONS["rotated"])
    wrong = isojax.to_pyvista(vol)
    wrong.point_data["values"] = vol.values.ravel(order="C")
    assert _mismatches(wrong, vol) > 0.9 * vol.values.size
    # and an ImageData that ignores the direction puts the points elsewhere
    flat = pv.ImageData(dimensions=SHAPE, spacing=vol.spacing, origin=vol.origin)
    flat.point_data["values"] = vol.values.ravel(order="F")
    assert _mismatches(flat, vol) > 0.9 * vol.values.size


@pytest.mark.parametrize("which", list(DIRECTIONS))
def test_round_trip_keeps_values_and_affine(which):
    vol = _volume(DIRECTIONS[which], dtype=np.float32)
    back = isojax.Volume.from_pyvista(isojax.to_pyvista(vol))
    assert back.values.dtype == np.float32 and back.shape == SHAPE
    np.testing.assert_array_equal(back.values, vol.values)
    np.testing.assert_allclose(back.affine, vol.affine, rtol=0, atol=1e-12)
    assert (back.direction is None) == (which == "identity")


def test_from_pyvista_reads_images_made_by_pyvista():
    """An image built with pyvista's own API: points and values at VTK's positions."""
    rot = DIRECTIONS["rotated-reflected"]
    image = pv.ImageData(dimensions=(6, 3, 4), spacing=(0.5, 2.0, 1.5), origin=(3, -2, 9))
    image.direction_matrix = rot
    image.point_data["density"] = np.arange(72, dtype=np.float64)  # x fastest
    image.cell_data["label"] = np.zeros(image.n_cells)
    vol = isojax.Volume.from_pyvista(image)
    assert vol.shape == (6, 3, 4) and vol.values[1, 0, 0] == 1 and vol.values[0, 1, 0] == 6
    assert vol.values[0, 0, 1] == 18
    assert _mismatches(image, vol) == 0
    # an extent that does not start at 0 (a VOI of a larger image): the first point
    image = pv.ImageData(
        dimensions=(4, 3, 2), spacing=(1, 2, 3), origin=(1, 1, 1), offset=(2, 0, 5)
    )
    image.direction_matrix = rot
    image.point_data["v"] = np.arange(24.0)
    vol = isojax.Volume.from_pyvista(image)
    np.testing.assert_allclose(vol.origin, image.points[0], atol=1e-12)
    assert _mismatches(image, vol) == 0
    # a plain vtkImageData (not wrapped by pyvista)
    from vtkmodules.vtkCommonDataModel import vtkImageData

    raw = vtkImageData()
    raw.DeepCopy(image)
    np.testing.assert_array_equal(isojax.Volume.from_pyvista(raw).values, vol.values)


def test_from_pyvista_chooses_the_array():
    image = pv.ImageData(dimensions=(3, 3, 3))
    image.point_data["a"] = np.zeros(27)
    image.point_data["b"] = np.arange(27.0)
    assert isojax.Volume.from_pyvista(image).values.max() == 0  # active: the first one
    assert isojax.Volume.from_pyvista(image, name="b").values.max() == 26
    image.point_data.active_scalars_name = None
    with pytest.raises(ValueError, match=r"several point arrays \(a, b\).*name="):
        isojax.Volume.from_pyvista(image)
    with pytest.raises(ValueError, match=r"no point array 'c'.*\['a', 'b'\]"):
        isojax.Volume.from_pyvista(image, name="c")


def test_from_pyvista_errors():
    cells = pv.ImageData(dimensions=(3, 3, 3))
    cells.cell_data["label"] = np.ones(8)
    with pytest.raises(ValueError, match=r"cell data only \(label\).*cell_data_to_point_data"):
        isojax.Volume.from_pyvista(cells)
    cells.point_data["v"] = np.ones(27)
    with pytest.raises(ValueError, match="'label' is cell data"):
        isojax.Volume.from_pyvista(cells, name="label")
    with pytest.raises(ValueError, match="no point data"):
        isojax.Volume.from_pyvista(pv.ImageData(dimensions=(3, 3, 3)))
    vec = pv.ImageData(dimensions=(3, 3, 3))
    vec.point_data["velocity"] = np.ones((27, 3))
    with pytest.raises(ValueError, match="'velocity' has 3 components"):
        isojax.Volume.from_pyvista(vec)
    grid = pv.ImageData(dimensions=(3, 3, 3))
    grid.point_data["v"] = np.ones(27)
    for other in (grid.cast_to_structured_grid(), grid.cast_to_rectilinear_grid()):
        with pytest.raises(ValueError, match=rf"pyvista.ImageData.*got {type(other).__name__}"):
            isojax.Volume.from_pyvista(other)
    with pytest.raises(ValueError, match="got ndarray"):
        isojax.Volume.from_pyvista(np.zeros((3, 3, 3)))
    flat = pv.ImageData(dimensions=(4, 4, 1))
    flat.point_data["v"] = np.ones(16)
    with pytest.raises(ValueError, match="at least 2 samples along every axis"):
        isojax.Volume.from_pyvista(flat)


@pytest.fixture(scope="module")
def mesh():
    vol = isojax.examples.sphere(16)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.12)
    return isojax.restricted_delaunay(pd, surf)


def test_mesh_to_polydata_keeps_vertices_faces_and_area(mesh):
    poly = isojax.to_pyvista(mesh)
    assert isinstance(poly, pv.PolyData) and poly.n_points == len(mesh.vertices)
    np.testing.assert_array_equal(poly.points, mesh.vertices)
    np.testing.assert_array_equal(poly.regular_faces, mesh.faces)  # winding kept
    assert poly.area == pytest.approx(mesh.area, rel=1e-12)
    assert poly.volume == pytest.approx(mesh.volume, rel=1e-9) and mesh.volume > 0
    # VTK's own face normals (no reorientation) are trimesh's outward ones
    n = poly.compute_normals(
        cell_normals=True, point_normals=False, consistent_normals=False, split_vertices=False
    ).cell_data["Normals"]
    np.testing.assert_allclose(n, mesh.face_normals, atol=1e-6)
    # normals and point data come along
    poly = isojax.to_pyvista(mesh, normals=mesh.vertex_normals, curvature=np.arange(poly.n_points))
    assert poly.point_data.active_normals_name == "Normals"
    np.testing.assert_allclose(poly.point_data["Normals"], mesh.vertex_normals)
    np.testing.assert_array_equal(poly.point_data["curvature"], np.arange(poly.n_points))
    tagged = mesh.copy()
    tagged.vertex_attributes["quality"] = np.ones(len(mesh.vertices))
    assert "quality" in isojax.to_pyvista(tagged).point_data


def test_points_to_polydata(key):
    surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    pts, nrm, _ = isojax.sample_with_normals(key, surf, 300)
    cloud = isojax.to_pyvista(pts, normals=nrm)
    assert cloud.n_points == 300 and cloud.n_verts == 300  # one vertex cell per point
    np.testing.assert_allclose(cloud.points, np.asarray(pts, np.float64))
    np.testing.assert_allclose(cloud.point_data["Normals"], np.asarray(nrm, np.float64))
    assert cloud.point_data.active_normals_name == "Normals"
    pd, _ = isojax.poisson_disk(key, surf, radius=0.15)
    cloud = isojax.to_pyvista(pd)
    np.testing.assert_array_equal(cloud.points, pd.points)
    np.testing.assert_array_equal(cloud.point_data["radius"], pd.radii)


def test_to_pyvista_errors():
    with pytest.raises(ValueError, match=r"shape \(n, 3\), got \(4, 2\)"):
        isojax.to_pyvista(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="normals has 3 rows, the points 4"):
        isojax.to_pyvista(np.zeros((4, 3)), normals=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"'w' needs one entry per point \(4\)"):
        isojax.to_pyvista(np.zeros((4, 3)), w=np.zeros(5))
    with pytest.raises(ValueError, match="NaN or inf"):
        isojax.to_pyvista(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="takes no normals"):
        isojax.to_pyvista(isojax.examples.sphere(8), normals=np.zeros((2, 3)))
    with pytest.raises(TypeError, match="got dict"):
        isojax.to_pyvista({"points": 1})
    m = trimesh.creation.icosahedron()
    with pytest.raises(ValueError, match="mesh vertices"):
        isojax.to_pyvista(trimesh.Trimesh(m.vertices[:, :2], m.faces, process=False))


def test_import_isojax_does_not_import_pyvista():
    code = (
        "import sys, numpy as np, isojax\n"
        "f = isojax.to_pyvista\n"  # the lazy attribute: still no pyvista, no VTK
        "bad = [m for m in sys.modules if m.split('.')[0] in ('pyvista', 'vtk', 'vtkmodules')]\n"
        "assert not bad, bad[:5]\n"
        "f(np.zeros((2, 3)))\n"  # control: using it does import pyvista
        "assert 'pyvista' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_pyvista_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyvista", None)  # import pyvista raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'isojax\[pyvista\]'"):
        isojax.to_pyvista(np.zeros((2, 3)))
    with pytest.raises(ImportError, match=r"isojax\[pyvista\]"):
        isojax.Volume.from_pyvista(object())


def test_docstring_examples():
    result = doctest.testmod(isojax._pyvista, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
