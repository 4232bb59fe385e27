"""Refinement to the topological ball property: watertight meshes with marching cubes' topology."""

from pathlib import Path

import jax
import numpy as np
import pytest
import scipy.ndimage as ndi
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

import isojax
from isojax import _refine, _repair, delaunay
from isojax.delaunay import Facets, _Cells

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def random_field(n, seed, sigma=2.5):
    """A Gaussian-filtered random field, windowed so that every surface lies inside the box."""
    rng = np.random.default_rng(seed)
    f = ndi.gaussian_filter(rng.normal(size=(n, n, n)), sigma)
    f /= f.std()
    x = np.linspace(-1, 1, n)
    d = np.max(np.abs(np.stack(np.meshgrid(x, x, x, indexing="ij"))), axis=0)
    w = np.clip((0.9 - d) / 0.2, 0, 1)
    return isojax.Volume((w * f + (1 - w)).astype(np.float32), spacing=1.0 / (n - 1))


def topology(faces, nv):
    """(components, Euler characteristic) over the vertices that faces use."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    _, lab = connected_components(g, directed=False)
    used = np.unique(faces)
    return int(np.unique(lab[used]).size), int(
        used.size - np.unique(e, axis=0).shape[0] + len(faces)
    )


def true_topology(vol, level):
    """(components, Euler characteristic) of the trilinear surface itself (exact; skimage's
    marching cubes makes false tunnels on CT, tests/test_topology.py)."""
    return isojax.surface_topology(vol.values, level)


def exact(mesh, vol, level):
    """Every check of the issue: closed, manifold, oriented, all samples used, MC topology."""
    md = mesh.metadata
    return (
        md["boundary_edges"] == 0
        and md["non_manifold_edges"] == 0
        and md["isolated_vertices"] == 0
        and mesh.is_watertight
        and mesh.is_winding_consistent
        and topology(mesh.faces, len(mesh.vertices)) == true_topology(vol, level)
    )


def _tbp(md):
    return sum(md["violations_left"][k] for k in _refine.KINDS)


def test_random_field_report_and_never_worse_than_plain():
    """Violations are found on a random smooth field; the refined mesh has no more than the
    plain one, and its report matches the mesh it returns.

    Refinement does not yet certify this input (see the module notes of isojax._refine):
    this test checks what holds today, not the issue's full target.
    """
    vol = random_field(32, seed=2)  # (seed 1's plain mesh is exact already)
    surf = isojax.isosurface(vol, 0.0)
    pd, info = isojax.poisson_disk(jax.random.key(0), surf, radius=0.03)
    assert info.maximal
    mesh = isojax.restricted_delaunay(pd, surf, refine=True)
    md = mesh.metadata
    plain = isojax.restricted_delaunay(pd, surf, refine=False, repair=False)
    assert "certified" not in plain.metadata
    assert sum(md["violations"][k] for k in _refine.KINDS) > 0  # the plain mesh has some
    assert _tbp(md) <= sum(md["violations"][k] for k in _refine.KINDS)
    assert md["certified"] == (_tbp(md) == 0)
    assert md["inserted"] == len(mesh.vertices) - len(pd) >= 0
    # the original samples come first, unchanged; the reported counts are the mesh's
    assert np.array_equal(mesh.vertices[: len(pd)], pd.points)
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, mult = np.unique(edges, axis=0, return_counts=True)
    assert md["non_manifold_edges"] == int(np.sum(mult > 2))
    assert md["boundary_edges"] == int(np.sum(mult == 1))
    # negative control: the plain construction fails the checks on this input
    assert not exact(plain, vol, 0.0)


def min_angle(mesh):
    v = mesh.vertices[mesh.faces]
    out = []
    for i in range(3):
        u, w = v[:, (i + 1) % 3] - v[:, i], v[:, (i + 2) % 3] - v[:, i]
        c = np.sum(u * w, axis=1) / np.linalg.norm(u, axis=1) / np.linalg.norm(w, axis=1)
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return float(np.min(out))


def test_random_field_certified_with_marching_cubes_topology():
    """48^3, sigma 2.5 voxels, r = 0.02 (the issue's field): the plain mesh has holes,
    non-manifold edges and the wrong Euler characteristic; refinement certifies it with a
    few dozen points, and the certified mesh is closed, oriented and of marching cubes'
    topology. Every restricted Delaunay face keeps Chew's bound (>= 26 deg); the few
    faces made by a repair (moved tetrahedra: Delaunay, not restricted Delaunay) are
    outside the theorem and may be worse (16-20 deg on 3 of keys 0-3)."""
    vol = random_field(48, seed=0)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.02)
    plain = isojax.restricted_delaunay(pd, surf, refine=False, repair=False)
    assert not exact(plain, vol, 0.0)  # negative control: the same checks fail unrefined
    assert topology(plain.faces, len(plain.vertices)) != true_topology(vol, 0.0)
    mesh = isojax.restricted_delaunay(pd, surf, refine=True)
    md = mesh.metadata
    assert md["violations"]["topology"] >= 1  # found in the plain mesh ...
    assert md["certified"]
    assert exact(mesh, vol, 0.0)
    assert md["inserted"] < 0.01 * len(pd)
    rdt = ~md["repaired"]
    assert md["repaired"].sum() <= 0.001 * len(mesh.faces)
    assert min_angle(trimesh.Trimesh(mesh.vertices, mesh.faces[rdt], process=False)) >= 26.0 - 1e-6


def test_random_field_fine_radius_certified_with_every_angle_bounded():
    """The issue's field at r = 0.01: the plain mesh has a non-manifold edge (control);
    refinement's edge repair makes two faces at 18.8 deg, off the angle theorem, and the
    exact surface point nearest each one's circumcentre (found along the field's
    gradient at the circumcentre) is inserted until every angle of the whole mesh, the
    repaired faces included, is above Chew's bound (26 deg)."""
    vol = random_field(48, seed=0)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.01)
    plain = isojax.restricted_delaunay(pd, surf, refine=False, repair=False)
    assert plain.metadata["non_manifold_edges"] > 0
    mesh = isojax.restricted_delaunay(pd, surf, refine=True)
    md = mesh.metadata
    assert md["certified"] and exact(mesh, vol, 0.0)
    assert md["violations_left"]["quality"] == 0 and md["inserted_by_kind"]["quality"] > 0
    assert min_angle(mesh) >= 26.0 - 1e-6
    # the inserted points are exact surface points
    assert _Cells(surf).residual(mesh.vertices[len(pd) :]).max() < 1e-9


def _facets(faces):
    """A mesh as refinement sees it, with no facet crossed an even number of times."""
    faces = np.asarray(faces, np.int64)
    m = faces.shape[0]
    return Facets(
        faces, np.zeros((m, 3)), np.zeros((m, 6)), np.zeros((0, 3), np.int64), np.zeros((0, 6))
    )


def test_topology_check_sees_a_lost_handle():
    """A torus meshed as if it were a sphere is caught: a wrong Euler characteristic on a
    closed component is a ``topology`` violation even when every local check passes."""
    surf = isojax.isosurface(isojax.examples.torus(48), 0.0)
    probes = _refine.Probes(isojax.marching_cubes(surf, refine=1))
    assert probes.components == 1 and probes.euler.tolist() == [0] and probes.closed.all()
    ball = trimesh.creation.icosphere(subdivisions=3)
    pts = np.asarray(ball.vertices) * 0.3
    own = probes.label[probes.tree.query(pts)[1]]
    dist = cKDTree(pts).query(probes.points)[0]
    wrong, x, d = _refine._topology_check(
        pts, _facets(ball.faces), None, own, probes, dist, lambda q: np.zeros(len(q), bool), True
    )
    assert wrong.tolist() == [True]
    # control: the marching-cubes mesh itself is right
    mc = isojax.marching_cubes(surf, refine=1)
    mv, mf = np.asarray(mc.vertices), np.asarray(mc.faces)
    own = probes.label[probes.tree.query(mv)[1]]
    dist = cKDTree(mv).query(probes.points)[0]
    wrong, _, _ = _refine._topology_check(
        mv, _facets(mf), None, own, probes, dist, lambda q: np.zeros(len(q), bool), True
    )
    assert not wrong.any()


def test_non_disk_restricted_voronoi_cells():
    """On a torus traced finely, one sample alone owns an annulus (a whole ring of the
    tube): its cell is found; with samples all round it, none is."""
    surf = isojax.isosurface(isojax.examples.torus(48), 0.0)
    fine = isojax.marching_cubes(surf, refine=2)
    fv, ff = np.asarray(fine.vertices), np.asarray(fine.faces)
    e = np.unique(np.sort(ff[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    sel = np.ones(len(fv), bool)
    # samples: vertices spread over the surface (farthest-point order)
    rng = np.random.default_rng(0)
    good = fv[rng.choice(len(fv), 400, replace=False)]
    x, _ = _refine._non_disk_cells(good, fv, ff, e, sel)
    assert len(x) == 0
    # two samples only, one per side of the hole: each owns an annulus-like half torus
    two = fv[[np.argmin(fv[:, 0]), np.argmax(fv[:, 0])]]
    x, d = _refine._non_disk_cells(two, fv, ff, e, sel)
    assert len(x) == 2 and np.all(d > 0)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    sigma=st.sampled_from([2.0, 2.5, 3.0]),
    radius=st.sampled_from([0.03, 0.04, 0.05]),
)
def test_certificate_is_sound(seed, sigma, radius):
    """Random smooth volumes: whenever refinement says ``certified``, the mesh is closed,
    manifold, oriented, uses every sample and has marching cubes' topology; with no
    quality violation left, every angle is above Chew's bound asin(1 / (2 ratio))."""
    vol = random_field(28, seed=seed, sigma=sigma)
    surf = isojax.isosurface(vol, 0.0)
    if surf.num_boundary_cells == 0:
        return
    pd, _ = isojax.poisson_disk(jax.random.key(seed), surf, radius=radius)
    if len(pd) < 3:
        return
    mesh = isojax.restricted_delaunay(pd, surf, refine=True)
    md = mesh.metadata
    assert md["certified"] == (_tbp(md) == 0)
    if md["certified"]:
        assert exact(mesh, vol, 0.0)
        if md["violations_left"]["quality"] == 0:
            bound = np.degrees(np.arcsin(1.0 / (2.0 * _refine.RATIO)))
            assert min_angle(mesh) >= bound - 1e-6


def test_smooth_closed_surface_needs_no_insertion(key):
    """A sphere sampled coarsely: the plain mesh is already certified, nothing is inserted."""
    surf = isojax.isosurface(isojax.examples.sphere(32), 0.0)
    pd, _ = isojax.poisson_disk(key, surf, radius=0.05)
    mesh = isojax.restricted_delaunay(pd, surf, refine=True)
    md = mesh.metadata
    assert md["certified"] and md["inserted"] == 0 and md["rounds"] == 0
    assert exact(mesh, isojax.examples.sphere(32), 0.0)
    assert np.array_equal(mesh.faces, isojax.restricted_delaunay(pd, surf, refine=False).faces)


def _reach_within_2r(pd, pts, surf):
    """The earlier adaptive reach: the largest radius among the samples within ``2 r_a``."""
    radii = np.asarray(pd.radii, np.float64)
    lists = cKDTree(pts).query_ball_point(pts, 2.0 * radii)
    return np.array([radii[x].max() for x in lists]) * delaunay._REACH, False


@pytest.mark.skipif(not (DATA / "meshes" / "Botijo.obj").exists(), reason="no shared data")
def test_adaptive_mesh_is_exact(monkeypatch):
    """AMPS (curvature radii, lam = 8) of a distance field: the plain construction is
    already exact (closed, oriented, marching cubes' topology) with its angles >= 25 deg,
    and refinement certifies it. The reach bounds every surface Delaunay ball (a facet's
    crossing is covered by a larger disk, or lies where the field is larger).
    Negative control: the earlier reach (the largest radius among the samples within
    ``2 r_a``) misses facets whose ball is larger than that, and the mesh has holes."""
    from isojax.sdf import mesh_sdf

    vol = mesh_sdf(DATA / "meshes" / "Botijo.obj", 96)
    surf = isojax.isosurface(vol, 0.0)
    field = isojax.curvature_radius(vol, surf, 0.012, 8.0, grade=0.15)
    for seed in range(2):
        pd, _ = isojax.poisson_disk(jax.random.key(seed), surf, 0.012, adaptive=field, lam=8.0)
        assert pd.radii.max() > 3 * pd.radii.min()  # really adaptive
        plain = isojax.restricted_delaunay(pd, surf, inside="below", repair=False)
        assert exact(plain, vol, 0.0) and min_angle(plain) >= 25.0
        mesh = isojax.restricted_delaunay(pd, surf, inside="below", refine=True)
        assert mesh.metadata["certified"] and exact(mesh, vol, 0.0)
        assert min_angle(mesh) >= 25.0
        with monkeypatch.context() as m:
            m.setattr(delaunay, "_reach", _reach_within_2r)
            holed = isojax.restricted_delaunay(pd, surf, inside="below", exact=False)
        assert holed.metadata["boundary_edges"] > 0 and not exact(holed, vol, 0.0)


def test_bare_blob_gets_points_on_both_sides_of_its_thin_axis():
    """A blob around one voxel node, thin along x (0.15 voxel) and wider along y and z, far
    smaller than r: the points given to a component with no triangle of its own are exact
    surface points of that blob on both sides of every axis (the ray crossings from its
    centre: an octahedron, whose Delaunay tetrahedra have their circumcentres inside).
    Negative control: its four probes in farthest-point order (the earlier rule) keep one
    side of the thin axis only. The whole mesh, refined, is certified with marching
    cubes' topology."""
    n = 40
    x = np.arange(n, dtype=np.float64)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    big = 10.0 - np.sqrt((X - 14) ** 2 + (Y - 20) ** 2 + (Z - 20) ** 2) / 0.93  # steep
    blob = 1.0 - np.sqrt(
        ((X - 31.02) / 0.1) ** 2 + ((Y - 20.05) / 0.6) ** 2 + ((Z - 20.03) / 0.6) ** 2
    )
    vol = isojax.Volume(-np.maximum(big, blob).astype(np.float32), spacing=1.0 / (n - 1))
    surf = isojax.isosurface(vol, 0.0)
    cells = _Cells(surf)
    probes = _refine.Probes(isojax.quality.marching_cubes(surf, refine=1, inside="below"))
    assert probes.components == 2
    small = int(np.argmin(np.bincount(probes.label)))
    which = np.arange(probes.components) == small
    pts, d = _refine._spread_probes(probes, which, cells)
    assert cells.residual(pts).max() < 1e-9 and d.min() > 0
    assert np.all(probes.label[probes.tree.query(pts)[1]] == small)
    p = probes.points[probes.label == small]
    assert np.all(np.ptp(pts, axis=0) >= 0.9 * np.ptp(p, axis=0))  # every axis spanned
    # control: the earlier rule, four probes in farthest-point order, keeps one side of
    # the thin axis only (a tetrahedron whose circumcentre lies outside the blob)
    take, dist = [0], np.linalg.norm(p - p[0], axis=1)
    for _ in range(3):
        take.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(p - p[take[-1]], axis=1))
    assert np.ptp(p[take, 0]) < 0.6 * np.ptp(p[:, 0])
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)
    mesh = isojax.restricted_delaunay(pd, surf, refine=True)
    assert mesh.metadata["certified"] and exact(mesh, vol, 0.0)


def test_voronoi_edge_crossings_are_counted_exactly():
    """A segment through a sphere's distance field crosses it twice; one inside, none."""
    vol = isojax.examples.sphere(16)
    surf = isojax.isosurface(vol, 0.0)
    cells = isojax.delaunay._Cells(surf)
    segs = np.array([[-0.5, 0.01, 0.02, 0.5, 0.01, 0.02], [-0.1, 0, 0, 0.1, 0, 0]])
    pts = np.array([[-0.45, 0.01, 0.02]])
    faces = np.zeros((2, 3), np.int64)
    cnt, far = _refine.voronoi_edge_crossings(
        faces, segs, pts, cells.keys, cells.vals, cells.org0, cells.h, cells.dims
    )
    assert cnt.tolist() == [2, 0]
    assert far[0, 0] == pytest.approx(0.4, abs=0.02)  # the far side of the sphere
    assert far[0, 3] == pytest.approx(0.85, abs=0.02) and far[1, 3] == -1.0


def test_link_components_counts_fans():
    # two fans around vertex 0 (a bow tie) and one closed fan (an octahedron's vertex)
    bow = np.array([[0, 1, 2], [0, 3, 4]])
    assert _refine._link_components(bow, 5)[0] == 2
    octa = trimesh.creation.icosphere(subdivisions=0)
    assert np.all(_refine._link_components(np.asarray(octa.faces), len(octa.vertices)) == 1)


def test_open_sides():
    surf = isojax.isosurface(isojax.examples.sphere(16, radius=0.6), 0.0)  # cut by the box
    cells = isojax.delaunay._Cells(surf)
    assert _refine.open_sides(cells.keys, cells.vals, cells.dims).all()
    closed = isojax.delaunay._Cells(isojax.isosurface(isojax.examples.sphere(16), 0.0))
    assert not _refine.open_sides(closed.keys, closed.vals, closed.dims).any()


def test_max_points_and_bad_input(key):
    vol = random_field(24, seed=3)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(key, surf, radius=0.04)
    none = isojax.restricted_delaunay(pd, surf, refine=True, max_points=0)
    assert none.metadata["inserted"] == 0 and len(none.vertices) == len(pd)
    with pytest.raises(ValueError, match="max_points"):
        isojax.restricted_delaunay(pd, surf, refine=True, max_points=-1)
    with pytest.raises(TypeError, match="max_points"):
        isojax.restricted_delaunay(pd, surf, refine=True, max_points=1.5)


# ----------------------------------------------------------------------------- noisy scans


def test_remove_small_parts():
    v = np.zeros((16, 16, 16), np.int16)
    v[2:10, 2:10, 2:10] = 100  # a block (512 voxels) ...
    v[5, 5, 5] = 0  # ... with a one-voxel cavity
    v[13, 13, 13] = 100  # and a one-voxel island
    vol = isojax.Volume(v)
    clean, info = isojax.remove_small_parts(vol, 50.5, 8, inside="above")
    assert info == isojax.RemovedParts(islands=1, cavities=1, voxels=2)
    assert clean.values.dtype == np.int16
    assert clean.values[13, 13, 13] < 50.5 and clean.values[5, 5, 5] > 50.5
    changed = clean.values != v
    assert changed.sum() == 2
    assert true_topology(clean, 50.5) == (1, 2) and true_topology(vol, 50.5) == (3, 6)
    # min_size 0 changes nothing; the background is never removed
    same, info0 = isojax.remove_small_parts(vol, 50.5, 0, inside="above")
    assert np.array_equal(same.values, v) and info0.voxels == 0
    big, _ = isojax.remove_small_parts(vol, 50.5, 10**6, inside="above")
    # parts are labelled on the input: the cavity of the removed block is filled on its own
    assert (big.values > 50.5).sum() == 1 and big.values[5, 5, 5] > 50.5
    with pytest.raises(ValueError, match="min_size"):
        isojax.remove_small_parts(vol, 50.5, -1)
    with pytest.raises(TypeError, match="min_size"):
        isojax.remove_small_parts(vol, 50.5, 2.5)
    with pytest.raises(TypeError, match="Volume"):
        isojax.remove_small_parts(v, 50.5, 2)


# ----------------------------------------------------------------------------- real CT


def headsq_closed(level=500.5):
    """headsq closed at the volume's box (two voxels of outside), its surface at ``level``
    (off the integer lattice by default, DESIGN §7); skips without the data."""
    nrrd = pytest.importorskip("nrrd")
    path = DATA / "headsq.nrrd"
    if not path.exists():
        pytest.skip(f"no CT data at {path}")
    v, hdr = nrrd.read(str(path))
    sp = np.abs(np.diag(np.asarray(hdr["space directions"], float)))
    vol = isojax.close_surface(isojax.Volume(v, spacing=sp), level, inside="above", width=2)
    return vol, isojax.isosurface(vol, level)


def test_headsq_closed_exact(key):
    level = 500.5
    vol, surf = headsq_closed(level)
    pd, _ = isojax.poisson_disk(key, surf, radius=0.012)
    plain = isojax.restricted_delaunay(pd, surf, inside="above", refine=False, repair=False)
    assert not exact(plain, vol, level)  # the gap of issue 14
    mesh = isojax.restricted_delaunay(pd, surf, inside="above", refine=True, max_points=2000)
    md = mesh.metadata
    assert _tbp(md) <= sum(md["violations"][k] for k in _refine.KINDS)
    assert md["probe_components"] == true_topology(vol, level)[0]
    # every face not made by a repair has its surface ball's centre on the surface
    assert md["repaired"].any() and not md["repaired"].all()
    assert _Cells(surf).residual(md["crossings"][~md["repaired"]]).max() < 1e-6


def test_attach_isolated_splits_a_delaunay_face():
    """Samples in no triangle are attached by splitting a face whose tetrahedron with the
    sample is Delaunay (empty circumsphere, checked by brute force): no edge changes its
    number of triangles, the winding stays consistent and the topology is the same.
    Control: a point far from every face stays isolated."""
    vol = random_field(32, seed=3)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.03)
    mesh = isojax.restricted_delaunay(pd, surf, repair=False)
    far = np.asarray(mesh.vertices).mean(axis=0) + 10.0
    pts, faces = np.vstack([mesh.vertices, far]), np.asarray(mesh.faces)
    n = len(pts)
    lone = np.setdiff1d(np.arange(n), faces.ravel())
    assert len(lone) == 4  # three samples in no triangle, and the far point
    f2, split = _repair.attach_isolated(pts, faces, _refine.reach(pts, np.full(n, pd.radius)))
    assert split == 3
    assert np.setdiff1d(np.arange(n), f2.ravel()).tolist() == [n - 1]
    assert topology(f2, n) == topology(faces, n)
    m0, m1 = trimesh.Trimesh(pts, faces, process=False), trimesh.Trimesh(pts, f2, process=False)
    assert m1.is_winding_consistent == m0.is_winding_consistent

    def multiplicity(f):
        e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        return np.bincount(np.bincount(np.unique(e, axis=0, return_inverse=True)[1].ravel()))

    assert (
        multiplicity(f2)[1] == 0
        and multiplicity(f2)[3:].tolist() == multiplicity(faces)[3:].tolist()
    )
    for p in lone[:3]:
        t = np.unique(f2[np.any(f2 == p, axis=1)])
        assert len(t) == 4  # p and the face it split
        q = pts[t]
        x = q[0] + np.linalg.solve(q[1:] - q[0], 0.5 * np.sum((q[1:] - q[0]) ** 2, axis=1))
        rad = np.linalg.norm(x - q[0])
        others = np.setdiff1d(np.arange(n), t)
        assert np.linalg.norm(pts[others] - x, axis=1).min() >= rad * (1 - 1e-9)


def test_repair_edges_makes_the_mesh_manifold():
    """A non-manifold edge of the plain mesh (the boundary of the inside Delaunay
    tetrahedra touching along an edge) is made manifold by moving tetrahedra across: every
    edge then has two triangles, the winding is consistent, and only faces near the edge
    change. Control: the plain mesh has the non-manifold edge."""
    from isojax.delaunay import _Cells

    vol = random_field(32, seed=3)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.03)
    mesh = isojax.restricted_delaunay(pd, surf, repair=False)
    pts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    n = len(pts)

    def multiplicity(f):
        e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        code, mult = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
        return code, mult

    code, mult = multiplicity(faces)
    assert np.any(mult > 2) and not mesh.is_watertight  # control
    bad = code[mult > 2]
    reach = _refine.reach(pts, np.full(n, pd.radius))
    f2, moved = _repair.repair_edges(pts, faces, _Cells(surf), 1.0, reach)
    assert moved >= 1
    _, mult2 = multiplicity(f2)
    assert np.all(mult2 == 2)
    m = trimesh.Trimesh(pts, f2, process=False)
    assert m.is_watertight and m.is_winding_consistent
    old = {tuple(sorted(f)) for f in faces.tolist()}
    new = {tuple(sorted(f)) for f in f2.tolist()}
    changed = np.array(sorted(old ^ new))
    ends = pts[np.concatenate([bad // n, bad % n])]
    assert cKDTree(ends).query(pts[changed.ravel()])[0].max() < 6 * pd.radius
