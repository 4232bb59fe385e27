"""Signed-distance volumes of meshes: the sphere's known distance, exact values in the band
against the brute-force point-to-mesh distance, parity signs on rays through edges and
vertices, closed level-0 surfaces of the right genus, the torus's area, bad input."""

import doctest
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

import isojax
from isojax import sdf
from isojax.sdf import mesh_sdf

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MESHES = DATA / "meshes"


def _nodes(vol):
    """World positions (N, 3) of all nodes, in values.reshape(-1) order."""
    ijk = np.indices(vol.shape).reshape(3, -1).T
    return vol.origin + ijk * vol.spacing


def _octahedron():
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    f = []
    for sx in (0, 1):
        for sy in (2, 3):
            for sz in (4, 5):
                f.append([sx, sy, sz])
    mesh = trimesh.Trimesh(v, np.array(f), process=False)
    mesh.fix_normals()
    return mesh


# --------------------------------------------------------------------------- grid


def test_grid_layout():
    mesh = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    vol = mesh_sdf(mesh, 20, padding=0.1)
    h = 2.0 * 1.2 / 20
    assert isinstance(vol, isojax.Volume)
    assert vol.values.dtype == np.float32
    np.testing.assert_allclose(vol.spacing, h)
    assert vol.shape[0] == 21  # n cells on the longest side
    # other sides: enough cells of the same h for extent + 2 * padding, rounded up
    assert vol.shape[1] - 1 == int(np.ceil((1.0 + 0.4) / h - 1e-9))
    assert vol.shape[2] - 1 == int(np.ceil((0.5 + 0.4) / h - 1e-9))
    lo, hi = vol.bounds
    assert np.all(lo <= mesh.bounds[0] - 0.2 + 1e-12) and np.all(hi >= mesh.bounds[1] + 0.2 - 1e-12)
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-12)  # centred on the mesh


# --------------------------------------------------------------------------- sphere


def test_sphere_distance_sign_and_clamp():
    mesh = trimesh.creation.icosphere(subdivisions=4)
    vol = mesh_sdf(mesh, 64)
    h = float(vol.spacing[0])
    bh = np.float32(3.0 * h)
    # chord error: the faces lie inside the unit sphere, at most `chord` below it, so the
    # distance to the mesh and to the sphere differ by at most chord (their Hausdorff distance)
    tri = mesh.triangles
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    plane = np.abs(np.einsum("ij,ij->i", nrm / np.linalg.norm(nrm, axis=1)[:, None], tri[:, 0]))
    chord = 1.0 - plane.min()
    assert 0 < chord < 3e-3
    ref = np.linalg.norm(_nodes(vol), axis=1) - 1.0
    val = vol.values.reshape(-1).astype(np.float64)

    band = np.abs(ref) < bh - chord
    assert band.sum() > 10_000
    assert np.abs(val[band] - ref[band]).max() <= chord + 1e-6

    inside, outside = ref < -chord, ref > 0
    assert np.all(val[inside] < 0) and np.all(val[outside] > 0)
    assert inside.sum() > 100_000  # most of the interior is beyond the band: signs by parity

    assert np.abs(val).max() <= bh
    far = np.abs(ref) > bh + chord
    assert np.all(val[far] == np.where(ref[far] > 0, bh, -bh))


def test_band_is_exact_against_point_mesh_distance():
    """|value| = min(exact distance, band h) at every node: the band misses no node."""
    mesh = trimesh.creation.torus(1.0, 0.4, 24, 16)
    for band in (1.0, 3.0):
        vol = mesh_sdf(mesh, 40, band=band, padding=0.02)
        bh = np.float32(band * vol.spacing[0])
        d = isojax.point_mesh_distance(_nodes(vol), mesh)
        assert (d < bh).sum() > 5000
        np.testing.assert_allclose(
            np.abs(vol.values.reshape(-1)), np.minimum(d, bh), rtol=1e-6, atol=1e-7
        )


def test_unwelded_mesh_is_closed():
    """A triangle soup with duplicated vertices is welded by position for the closed check."""
    mesh = trimesh.creation.icosphere(2)
    soup = trimesh.Trimesh(
        mesh.triangles.reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False
    )
    a, b = mesh_sdf(mesh, 16), mesh_sdf(soup, 16)
    np.testing.assert_array_equal(a.values, b.values)


# --------------------------------------------------------------------------- exact ties


@pytest.mark.parametrize("n", [12, 24, 48])
def test_box_with_edges_on_node_columns(n):
    # extents 2, padding 0.25: h = 3 / n, the faces, edges and vertices of the box lie on node
    # planes and columns, and the face diagonals pass through nodes (x, ±x)
    mesh = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    vol = mesh_sdf(mesh, n, padding=0.25)
    h = float(vol.spacing[0])
    p = _nodes(vol)
    assert np.any(np.sum(np.abs(p) == 1.0, axis=1) == 3)  # nodes on the box's vertices
    q = np.abs(p) - 1.0
    exact = np.where(
        q.max(axis=1) > 0, np.linalg.norm(np.maximum(q, 0), axis=1), q.max(axis=1)
    )  # the box's signed distance
    bh = np.float32(3.0 * h)
    val = vol.values.reshape(-1)
    np.testing.assert_allclose(val, np.clip(exact, -bh, bh), atol=1e-6)
    off = np.abs(exact) > 1e-9
    assert np.all(np.sign(val[off]) == np.sign(exact[off]))


@pytest.mark.parametrize("n", [8, 16, 20])
def test_octahedron_with_rays_through_vertices(n):
    # the columns x = 0 and y = 0 run along projected edges, (0, 0) through two vertices
    mesh = _octahedron()
    assert mesh.is_watertight
    vol = mesh_sdf(mesh, n, padding=0.25, band=100.0)  # band wider than the grid: all exact
    p = _nodes(vol)
    assert np.any(np.all(p[:, :2] == 0, axis=1))
    plane = (np.abs(p).sum(axis=1) - 1.0) / np.sqrt(3.0)
    val = vol.values.reshape(-1)
    inside = plane < 0
    np.testing.assert_allclose(val[inside], plane[inside], atol=1e-6)  # convex: nearest plane
    off = np.abs(plane) > 1e-9
    assert np.all((val[off] < 0) == inside[off])


def test_odd_columns_are_recast_and_counted():
    """A lone triangle (not closed: the public function refuses it) leaves odd columns; the
    retry along shifted lines runs and reports the columns that stay odd."""
    tri = np.array([[[0.1, 0.1, 0.5], [0.9, 0.15, 0.5], [0.2, 0.85, 0.6]]])
    origin, h = np.zeros(3), 0.1
    values = np.empty((11, 11, 11), np.float32)
    left = sdf._signs(tri, origin, h, values.shape, values, np.float32(1.0))
    assert left > 0
    inside = values[:, :, 6] < 0  # one hit below z = 0.6: the columns under the triangle
    assert 0 < inside.sum() == left
    assert np.all(values[:, :, :5] > 0)


# --------------------------------------------------------------------------- surfaces


def test_torus_area():
    mesh = trimesh.creation.torus(1.0, 0.4)
    vol = mesh_sdf(mesh, 64)
    p = _nodes(vol)
    tube = np.hypot(np.hypot(p[:, 0], p[:, 1]) - 1.0, p[:, 2]) - 0.4
    val = vol.values.reshape(-1)
    assert np.all(val[tube < -0.02] < 0) and np.all(val[tube > 0.02] > 0)
    surf = isojax.isosurface(vol, 0.0)
    est = isojax.integrate(jax.random.key(0), surf, 200_000)
    assert abs(float(est.value) / mesh.area - 1.0) < 0.02
    mc = isojax.marching_cubes(surf, refine=1)
    assert mc.is_watertight and mc.euler_number == 0


@pytest.mark.skipif(not MESHES.is_dir(), reason=f"no test meshes in {MESHES}")
@pytest.mark.parametrize(
    "name, genus", [("genus3.off", 3), ("max-planck_10k.obj", 0), ("Botijo.obj", 5)]
)
def test_data_meshes_closed_with_right_genus(name, genus):
    vol = mesh_sdf(MESHES / name, 64)  # a path: loaded with trimesh.load(force="mesh")
    assert max(vol.shape) == 65
    mc = isojax.marching_cubes(isojax.isosurface(vol, 0.0), refine=1)
    assert mc.is_watertight
    assert mc.euler_number == 2 - 2 * genus


# --------------------------------------------------------------------------- bad input


def test_bad_input(tmp_path):
    sphere = trimesh.creation.icosphere(1)
    with pytest.raises(TypeError, match="trimesh.Trimesh or a path"):
        mesh_sdf(np.zeros((4, 3)))
    with pytest.raises(FileNotFoundError, match="no such mesh file"):
        mesh_sdf(tmp_path / "missing.obj")
    (tmp_path / "empty.obj").write_text("# nothing here\n")
    with pytest.raises(ValueError):
        mesh_sdf(tmp_path / "empty.obj")
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[1:], process=False)
    with pytest.raises(ValueError, match="3 boundary edges"):
        mesh_sdf(holed, 16)
    with pytest.raises(ValueError, match="at least 8"):
        mesh_sdf(sphere, 7)
    for n in (16.0, True, "16"):
        with pytest.raises(TypeError, match="n must be an integer"):
            mesh_sdf(sphere, n)
    for n in (1_000_000, 10**30):
        with pytest.raises(ValueError, match="half of this machine's"):
            mesh_sdf(sphere, n)
    for band in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="band must be a positive"):
            mesh_sdf(sphere, 16, band=band)
    with pytest.raises(ValueError, match="padding must be a non-negative"):
        mesh_sdf(sphere, 16, padding=-0.1)
    with pytest.raises(TypeError, match="band must be a number"):
        mesh_sdf(sphere, 16, band="3")


def test_docstring_examples():
    result = doctest.testmod(sdf, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
