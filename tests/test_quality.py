"""Mesh quality metrics and the reference marching-cubes mesh: known triangles, topology
counts, exact distances against brute force, the reference's accuracy, bad input."""

import jax
import numpy as np
import pytest
import trimesh
from scipy.ndimage import map_coordinates
from skimage.measure import marching_cubes as skimage_mc

import isojax

Q_30_30_120 = 3.0 / (3.0 + 2.0 * np.sqrt(3.0))  # 0.4641: Q1 = Q2 of the 30-30-120 triangle


# --------------------------------------------------------------------------- triangles


@pytest.mark.parametrize(
    "tri, q1, q2, angles",
    [
        ([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]], 1.0, 1.0, (60, 60)),
        # right isosceles: A = 1/2, p = 1 + 1/sqrt2, h = sqrt2; r_in = A/p, R = sqrt2/2
        (
            [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            6 / np.sqrt(3) * 0.5 / ((1 + 1 / np.sqrt(2)) * np.sqrt(2)),
            2 * (0.5 / (1 + 1 / np.sqrt(2))) / (np.sqrt(2) / 2),
            (45, 90),
        ),
        # the RDT bound: 30-30-120 has Q1 = Q2 = 0.4641
        (
            [[0, 0, 0], [np.sqrt(3), 0, 0], [np.sqrt(3) / 2, 0.5, 0]],
            Q_30_30_120,
            Q_30_30_120,
            (30, 120),
        ),
        # 3-4-5, in 3-D and off the origin: A = 6, p = 6, h = 5, r_in = 1, R = 2.5
        (
            [[1, 2, 3], [1, 5, 3], [1, 2, 7]],
            6 / np.sqrt(3) * 6 / 30,
            2 / 2.5,
            (np.degrees(np.arctan2(3, 4)), 90),
        ),
    ],
)
def test_triangle_quality_known_values(tri, q1, q2, angles):
    q = isojax.triangle_quality(np.array(tri, float), [[0, 1, 2]])
    np.testing.assert_allclose(q["q1"], [q1], rtol=1e-12)
    np.testing.assert_allclose(q["q2"], [q2], rtol=1e-12)
    np.testing.assert_allclose(q["min_angle"], [angles[0]], atol=1e-9)
    np.testing.assert_allclose(q["max_angle"], [angles[1]], atol=1e-9)
    assert not q["degenerate"][0]


def test_triangle_quality_degenerate_and_invariance():
    q = isojax.triangle_quality([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    assert q["degenerate"][0] and q["q1"][0] == 0 and q["q2"][0] == 0
    # invariant under rotation, scaling, translation and vertex order
    rng = np.random.default_rng(0)
    v = rng.normal(size=(30, 3))
    f = rng.choice(30, size=(20, 3), replace=True)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    a = isojax.triangle_quality(v, f)
    b = isojax.triangle_quality(3.7 * v @ rot.T + 5.0, f[:, [2, 0, 1]])
    for k in ("q1", "q2", "min_angle", "max_angle"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-9)
    assert np.all(a["q2"] <= 1 + 1e-12) and np.all(a["q1"] <= 1 + 1e-12)


# --------------------------------------------------------------------------- topology counts


def test_mesh_quality_topology_counts():
    q = isojax.mesh_quality(trimesh.creation.icosphere(3))
    assert (q["euler"], q["boundary_edges"], q["non_manifold_edges"]) == (2, 0, 0)
    assert q["v567"] == 100.0 and np.isnan(q["hausdorff"])

    box = trimesh.creation.box()
    opened = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)  # one square removed
    q = isojax.mesh_quality(opened)
    assert (q["boundary_edges"], q["euler"]) == (4, 1)

    torus = trimesh.creation.torus(1.0, 0.3, major_sections=24, minor_sections=12)
    assert isojax.mesh_quality(torus)["euler"] == 0
    assert isojax.mesh_quality(torus)["components"] == 1
    # two spheres: two components, and the unreferenced vertex above is not one
    two = trimesh.util.concatenate(
        [trimesh.creation.icosphere(1), trimesh.creation.icosphere(1).apply_translation([3, 0, 0])]
    )
    assert (isojax.mesh_quality(two)["components"], isojax.mesh_quality(two)["euler"]) == (2, 4)

    # three triangles on one edge: non-manifold, counted
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [5, 5, 5]], float)
    q = isojax.mesh_quality(trimesh.Trimesh(v, [[0, 1, 2], [1, 0, 3], [0, 1, 4]], process=False))
    assert q["non_manifold_edges"] == 1 and q["unreferenced_vertices"] == 1
    assert q["euler"] == 5 - 7 + 3 and q["components"] == 1


def test_degenerate_faces_are_counted_and_left_out():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [2, 0, 0]], float)
    q = isojax.mesh_quality(trimesh.Trimesh(v, [[0, 1, 2], [0, 1, 3]], process=False))
    assert q["degenerate_faces"] == 1
    assert q["q1_min"] == pytest.approx(1.0) and q["angle_min"] == pytest.approx(60.0)


# --------------------------------------------------------------------------- distances


def _brute_distance(points, mesh):
    """Independent of Ericson's case analysis: the plane projection if it falls inside the
    triangle (barycentric test), else the nearest of the three edges; all triangles."""
    t = np.asarray(mesh.vertices)[mesh.faces]  # (F, 3, 3)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    nrm = np.cross(b - a, c - a)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)

    def seg(p, u, w):
        d = w - u
        s = np.clip(np.sum((p - u) * d, axis=1) / np.sum(d * d, axis=1), 0, 1)
        return np.linalg.norm(p - (u + s[:, None] * d), axis=1)

    out = []
    for p in points:
        h = np.sum((p - a) * nrm, axis=1)
        q = p - h[:, None] * nrm
        inside = np.ones(len(t), bool)
        for u, w in ((a, b), (b, c), (c, a)):
            inside &= np.sum(np.cross(w - u, q - u) * nrm, axis=1) >= 0
        d = np.minimum(np.minimum(seg(p, a, b), seg(p, b, c)), seg(p, c, a))
        d = np.where(inside, np.abs(h), d)
        out.append(d.min())
    return np.array(out)


def test_point_mesh_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    mesh = trimesh.creation.icosphere(2)
    mesh.vertices = mesh.vertices * [1.0, 0.6, 0.3]  # anisotropic: not a sphere any more
    pts = np.concatenate([rng.normal(size=(300, 3)) * 0.8, mesh.vertices[:20] * 1.01])
    d = isojax.point_mesh_distance(pts, mesh)
    np.testing.assert_allclose(d, _brute_distance(pts, mesh), rtol=1e-9, atol=1e-12)
    # every grid cell size gives the same (exact) answer
    np.testing.assert_allclose(isojax.point_mesh_distance(pts, mesh, cell=0.01), d, rtol=1e-12)


def test_hausdorff_and_rms_of_offset_planes():
    """Two unit squares 0.05 apart: every distance is exactly 0.05."""
    sq = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    up = trimesh.Trimesh(sq.vertices + [0, 0, 0.05], sq.faces)
    q = isojax.mesh_quality(sq, reference=up, samples=2000, seed=3)
    diag = np.linalg.norm([1, 1, 0])
    assert q["diagonal"] == pytest.approx(diag)
    for k in ("hausdorff", "rms", "hausdorff_ab", "rms_ba"):
        assert q[k] == pytest.approx(100 * 0.05 / diag, rel=1e-9)
    q0 = isojax.mesh_quality(sq, reference=sq, samples=2000, seed=jax.random.key(0))
    assert q0["hausdorff"] == pytest.approx(0.0, abs=1e-12)


def test_large_meshes_use_a_subset_of_their_vertices(monkeypatch):
    """Beyond _MAX_VERTEX_POINTS vertices a random subset is queried (same answer here:
    the offset planes are at one distance everywhere)."""
    from isojax import quality

    monkeypatch.setattr(quality, "_MAX_VERTEX_POINTS", 50)
    g = np.linspace(0, 1, 21)
    x, y = np.meshgrid(g, g, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    idx = np.arange(x.size).reshape(21, 21)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
        idx[:-1, 1:].ravel(),
    )
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    sq = trimesh.Trimesh(v, f, process=False)
    up = trimesh.Trimesh(v + [0, 0, 0.05], f, process=False)
    q = isojax.mesh_quality(sq, reference=up, samples=100)
    assert q["hausdorff"] == pytest.approx(100 * 0.05 / np.sqrt(2), rel=1e-9)


def test_hausdorff_sees_a_missing_part():
    """Directional distances are not symmetric: a mesh missing half the reference is close to
    the reference (ab) but the reference is far from it (ba)."""
    ref = trimesh.creation.icosphere(3)
    keep = ref.triangles_center[:, 2] > 0
    half = trimesh.Trimesh(ref.vertices, ref.faces[keep], process=False)
    q = isojax.mesh_quality(half, reference=ref, samples=5000)
    assert q["hausdorff_ab"] < 1.0 and q["hausdorff_ba"] > 20.0
    assert q["hausdorff"] == q["hausdorff_ba"]


# --------------------------------------------------------------------------- the reference mesh


def test_marching_cubes_refine1_is_skimage():
    vol = isojax.examples.sphere(24, radius=0.3)
    surf = isojax.isosurface(vol, 0.0)
    ours = isojax.marching_cubes(surf, refine=1)
    v, f, _, _ = skimage_mc(np.asarray(vol.values, np.float64), 0.0, spacing=tuple(vol.spacing))
    ref = trimesh.Trimesh(v + vol.origin, f)
    assert ours.is_watertight and len(ours.vertices) == len(ref.vertices)
    assert ours.area == pytest.approx(ref.area, rel=1e-5)
    assert ours.volume == pytest.approx(ref.volume, rel=1e-5)


@pytest.mark.parametrize("inside, sign", [("below", 1.0), ("above", -1.0)])
def test_marching_cubes_on_the_interpolant(inside, sign):
    """Refining converges to the trilinear surface at O(1/refine^2): vertices have tiny
    residuals, successive area differences shrink 4x, and the extrapolated area agrees with
    isojax.integrate's unbiased area of the interpolant; the winding follows ``inside``; the
    bricks weld watertight."""
    vol = isojax.examples.sphere(32, radius=0.35)
    surf = isojax.isosurface(isojax.Volume(sign * vol.values, vol.spacing, vol.origin), 0.0)
    areas = []
    for r in (1, 2, 4, 8):
        mesh = isojax.marching_cubes(surf, refine=r, inside=inside)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward normals
        areas.append(mesh.area)
    # r = 8: bricks of 8 cells, 3^3 bricks welded; vertices on the trilinear interpolant
    idx = ((mesh.vertices - vol.origin) / vol.spacing).T
    res = map_coordinates(np.asarray(vol.values, np.float64), idx, order=1)
    assert np.max(np.abs(res)) < 0.02 * float(vol.spacing[0])
    d = np.diff(areas)
    assert np.all(d > 0) and np.all((d[:-1] / d[1:] > 3.0) & (d[:-1] / d[1:] < 5.5))
    limit = areas[-1] + d[-1] / 3  # Richardson
    est = isojax.integrate(jax.random.key(0), surf, 1_000_000)
    assert abs(limit - float(est.value)) < 3 * float(est.stderr)


def test_marching_cubes_of_an_open_surface_has_boundary_on_the_box():
    vol = isojax.examples.sphere(24, radius=0.6)  # cut by the box
    mesh = isojax.marching_cubes(isojax.isosurface(vol, 0.0), refine=2)
    q = isojax.mesh_quality(mesh)
    assert q["boundary_edges"] > 0 and q["non_manifold_edges"] == 0
    lo, hi = vol.origin, vol.origin + vol.extent
    b = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    pts = mesh.vertices[mesh.edges_sorted[b].ravel()]
    on_box = np.min(np.minimum(np.abs(pts - lo), np.abs(pts - hi)), axis=1)
    assert on_box.max() < 1e-6  # float32 cell origins in the table


def test_rdt_mesh_meets_the_guarantees_by_mesh_quality():
    vol = isojax.examples.sphere(32, radius=0.4)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.05)
    mesh = isojax.restricted_delaunay(pd, surf)
    q = isojax.mesh_quality(mesh, reference=isojax.marching_cubes(surf, refine=4), samples=20_000)
    assert q["angle_min"] >= 30 - 1e-6 and q["angle_max"] <= 120 + 1e-6
    assert q["q1_min"] >= Q_30_30_120 - 1e-9 and q["q2_min"] >= Q_30_30_120 - 1e-9
    assert q["pct_angle_below_30"] == 0 and q["euler"] == 2
    # a chord of an r-disk sits at most ~r^2/(2R) from the sphere: 0.05^2/0.8 = 0.3 % of 1 unit
    assert q["hausdorff"] < 0.5 and q["rms"] < q["hausdorff"]


# --------------------------------------------------------------------------- bad input


def test_bad_input():
    good = trimesh.creation.icosphere(1)
    with pytest.raises(TypeError, match="trimesh.Trimesh"):
        isojax.mesh_quality(np.zeros((3, 3)))
    with pytest.raises(TypeError, match="reference"):
        isojax.mesh_quality(good, reference="mesh.ply")
    with pytest.raises(ValueError, match="no faces"):
        isojax.mesh_quality(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int)))
    bad = trimesh.Trimesh(good.vertices.copy(), good.faces, process=False)
    bad.vertices[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        isojax.mesh_quality(bad)
    with pytest.raises(ValueError, match="face indices"):
        isojax.triangle_quality(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(ValueError, match="samples"):
        isojax.mesh_quality(good, samples=-1)
    with pytest.raises(TypeError, match="seed"):
        isojax.mesh_quality(good, good, seed="zero")
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        isojax.point_mesh_distance(np.zeros(3), good)
    surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
    for r, err in ((0, ValueError), (2.5, TypeError), (True, TypeError)):
        with pytest.raises(err, match="refine"):
            isojax.marching_cubes(surf, refine=r)
    with pytest.raises(ValueError, match="inside"):
        isojax.marching_cubes(surf, inside="out")
    with pytest.raises(ValueError, match="refine=1000"):
        isojax.marching_cubes(surf, refine=1000)
    with pytest.raises(TypeError, match="Isosurface"):
        isojax.marching_cubes(isojax.examples.sphere(16))
    with pytest.raises(isojax.EmptySurfaceError):
        isojax.marching_cubes(isojax.isosurface(isojax.examples.sphere(16), 5.0))
