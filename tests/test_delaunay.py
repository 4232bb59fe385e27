"""Restricted Delaunay meshing: guarantees, topology, orientation, ties, bad input."""

import dataclasses

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay, cKDTree
from test_refine import DATA, _reach_within_2r, headsq_closed, random_field

import isojax
from isojax import _rdt, delaunay
from isojax.delaunay import _Cells, close_surface, inside_of, restricted_delaunay

Q_30_30_120 = 3.0 / (3.0 + 2.0 * np.sqrt(3.0))  # Q1 = Q2 of the 30-30-120 triangle


def _mps(key, vol, r, level=0.0, **kw):
    surf = isojax.isosurface(vol, level)
    pd, info = isojax.poisson_disk(key, surf, radius=r, **kw)
    assert info.maximal
    return pd, surf


def _angles_q(mesh):
    v, f = mesh.vertices, mesh.faces
    a, b, c = (
        np.linalg.norm(v[f[:, (i + 1) % 3]] - v[f[:, (i + 2) % 3]], axis=1) for i in range(3)
    )
    area = mesh.area_faces
    s = (a + b + c) / 2
    h = np.maximum(np.maximum(a, b), c)
    q1 = 6 / np.sqrt(3) * area / (s * h)
    q2 = 2 * (area / s) / (a * b * c / (4 * area))
    return np.degrees(mesh.face_angles), q1, q2


def _check_guarantees(mesh, pd):
    r = pd.radius * pd.scale
    edges = mesh.edges_unique_length / r
    ang, q1, q2 = _angles_q(mesh)
    assert edges.min() >= 1 - 1e-6 and edges.max() <= 2 + 1e-6
    assert ang.min() >= 30 - 1e-4 and ang.max() <= 120 + 1e-4
    assert q1.min() >= Q_30_30_120 - 1e-5 and q2.min() >= Q_30_30_120 - 1e-5
    # every face's Voronoi-edge crossing is within r of its vertices, on the surface
    x = mesh.metadata["crossings"]
    d = np.linalg.norm(mesh.vertices[mesh.faces] - x[:, None, :], axis=2)
    assert d.max() <= r * (1 + 1e-5)
    assert np.allclose(d, d[:, :1], rtol=1e-6)


def _closed_manifold(mesh, euler):
    md = mesh.metadata
    assert md["boundary_edges"] == 0 and md["non_manifold_edges"] == 0
    assert md["isolated_vertices"] == 0
    assert md["euler"] == euler == mesh.euler_number
    assert mesh.is_watertight and mesh.is_winding_consistent


def test_sphere_guarantees_and_orientation(key):
    vol = isojax.examples.sphere(32)
    pd, surf = _mps(key, vol, 0.04)
    mesh = restricted_delaunay(pd, surf)
    _check_guarantees(mesh, pd)
    _closed_manifold(mesh, 2)
    # outward normals: positive volume close to the sphere's
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 0.4**3, rel=0.03)
    flipped = restricted_delaunay(pd, surf, inside="above")
    assert flipped.volume == pytest.approx(-mesh.volume)
    assert np.array_equal(np.sort(np.sort(flipped.faces, 1), 0), np.sort(np.sort(mesh.faces, 1), 0))


@pytest.mark.parametrize(
    "vol, r, euler",
    [
        (isojax.examples.torus(64), 0.02, 0),
        (isojax.examples.genus3(96), 0.012, -4),
    ],
    ids=["torus", "genus3"],
)
def test_closed_surfaces_euler(key, vol, r, euler):
    pd, surf = _mps(key, vol, r)
    # the paper's theorem: the plain restricted Delaunay mesh
    mesh = restricted_delaunay(pd, surf, refine=False, repair=False)
    _check_guarantees(mesh, pd)
    _closed_manifold(mesh, euler)
    # valence 5-7 for nearly every vertex
    val = np.bincount(mesh.edges_unique.ravel(), minlength=len(pd))
    assert np.mean((val >= 5) & (val <= 7)) > 0.9


def test_matches_brute_force_voronoi(key):
    """The same facets as a full 3-D Delaunay (qhull) with a dense search of each Voronoi edge.

    Each Delaunay facet's Voronoi edge lies on the facet's axis ``C + t n``; qhull
    gives its ends (circumcentres of the two tetrahedra, or a ray for hull
    facets). Its part within r of the vertices is searched for a sign change of
    the interpolant at 801 points.
    """
    pd, surf = _mps(key, isojax.examples.torus(48), 0.05)
    mesh = restricted_delaunay(pd, surf)
    pts, r = pd.points, pd.radius * pd.scale
    tri = Delaunay(pts)
    cells = _Cells(surf)
    t = pts[tri.simplices]
    a = t[:, 1:] - t[:, :1]
    cc = t[:, 0] + np.linalg.solve(a, 0.5 * np.sum(a * a, axis=2)[..., None])[..., 0]
    found = set()
    s = np.linspace(0.0, 1.0, 801)[:, None]
    for i, nb in enumerate(tri.neighbors):
        for j in range(4):
            k = nb[j]
            if 0 <= k < i:
                continue
            face = np.delete(tri.simplices[i], j)
            p0, p1, p2 = pts[face]
            n = np.cross(p1 - p0, p2 - p0)
            n /= np.linalg.norm(n)
            c = cc[i] - np.dot(cc[i] - p0, n) * n  # the facet's circumcentre
            rad2 = np.sum((c - p0) ** 2)
            if rad2 > r * r:
                continue
            tm = np.sqrt(r * r - rad2)
            ti = np.dot(cc[i] - c, n)
            if k >= 0:
                lo, hi = sorted((ti, np.dot(cc[k] - c, n)))
            else:  # hull facet: a ray away from the tetrahedron's fourth vertex
                away = np.dot(pts[tri.simplices[i][j]] - c, n) < 0
                lo, hi = (ti, np.inf) if away else (-np.inf, ti)
            lo, hi = max(lo, -tm), min(hi, tm)
            if lo >= hi:
                continue
            vals = _field(cells, c + (lo + s * (hi - lo)) * n)
            vals = vals[np.isfinite(vals)]
            if vals.size and vals.min() <= 0 <= vals.max():
                found.add(tuple(sorted(face.tolist())))
    ours = {tuple(sorted(f)) for f in mesh.faces.tolist()}
    # dense sampling can miss a double crossing; ours is exact, so extras may appear only there
    assert found <= ours
    assert len(ours - found) <= max(2, len(ours) // 500)


def _field(cells, x):
    g = (x - cells.org0) / cells.h
    ijk = np.clip(np.floor(g).astype(np.int64), 0, cells.dims - 1)
    keys = ijk[:, 0] + cells.dims[0] * (ijk[:, 1] + cells.dims[1] * ijk[:, 2])
    at = np.minimum(np.searchsorted(cells.keys, keys), cells.keys.size - 1)
    ok = cells.keys[at] == keys
    t = g - ijk
    f = cells.vals[at]
    u, v, w = t[:, 0], t[:, 1], t[:, 2]
    fx = [f[:, i] * (1 - u) + f[:, i + 1] * u for i in (0, 2, 4, 6)]
    fy = [fx[0] * (1 - v) + fx[1] * v, fx[2] * (1 - v) + fx[3] * v]
    return np.where(ok, fy[0] * (1 - w) + fy[1] * w, np.nan)


def _plane_volume(n=12):
    x = np.linspace(0, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    return isojax.Volume((X + 0.3 * Y + 0.2 * Z - 0.7).astype(np.float32), spacing=1 / (n - 1))


def test_plane_patch_is_a_disk(key):
    """Exactly coplanar samples (qhull's QH6154 case) mesh into a disk."""
    pd, surf = _mps(key, _plane_volume(), 0.05)
    mesh = restricted_delaunay(pd, surf, refine=False, repair=False)
    _check_guarantees(mesh, pd)
    md = mesh.metadata
    assert md["euler"] == 1 and md["non_manifold_edges"] == 0
    assert md["boundary_edges"] > 0 and md["box_boundary_edges"] == md["boundary_edges"]
    assert mesh.is_winding_consistent


def _lattice(m=10):
    """A square lattice of samples on the plane z = 0.5: every square is cocircular."""
    n = 8
    x = np.linspace(0, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    surf = isojax.isosurface(isojax.Volume((Z - 0.5).astype(np.float32), spacing=1 / 7), 0.0)
    g = np.arange(m + 1) / m
    P = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    pts = np.column_stack([P, np.full(len(P), 0.5)])
    r = 0.08  # spacing 0.1 in [r, sqrt(2) r]: maximal
    pd = isojax.PoissonDisk(pts, np.full(len(pts), r), radius=r, lam=1.0, scale=1.0)
    return pd, surf


def test_cocircular_lattice_ties_are_broken_consistently():
    pd, surf = _lattice()
    mesh = restricted_delaunay(pd, surf)
    md = mesh.metadata
    assert md["faces"] == 2 * 10 * 10
    assert md["non_manifold_edges"] == 0 and md["euler"] == 1 and md["boundary_edges"] == 40
    assert mesh.is_winding_consistent


def test_without_tie_break_lattice_is_non_manifold(monkeypatch):
    """Negative control: with the tie rule off, rounding decides each square (holes, overlaps)."""
    pd, surf = _lattice()
    monkeypatch.setattr(isojax.delaunay, "_TIE", -1.0)
    md = restricted_delaunay(pd, surf).metadata
    assert md["faces"] != 200 or md["non_manifold_edges"] > 0 or md["boundary_edges"] != 40


def test_thin_feature_reports_non_manifold_edges(key):
    """An ellipsoid thinner than r: no crash, and the reported counts are the mesh's."""
    n = 48
    x = np.linspace(-0.5, 0.5, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    vol = isojax.Volume(
        ((X / 0.4) ** 2 + (Y / 0.4) ** 2 + (Z / 0.03) ** 2 - 1).astype(np.float32),
        spacing=1 / (n - 1),
    )
    pd, surf = _mps(key, vol, 0.08)
    mesh = restricted_delaunay(pd, surf)
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, mult = np.unique(edges, axis=0, return_counts=True)
    assert mesh.metadata["non_manifold_edges"] == int(np.sum(mult > 2))
    assert mesh.metadata["boundary_edges"] == int(np.sum(mult == 1))


def test_open_ct_surface_boundary_on_box_and_closing(key):
    """A surface cut by the box has its boundary on the box; close_surface closes it."""
    vol = isojax.examples.sphere(24, radius=0.6)  # the sphere pokes out of the cube
    pd, surf = _mps(key, vol, 0.08)
    mesh = restricted_delaunay(pd, surf)
    md = mesh.metadata
    assert md["boundary_edges"] > 0 and md["box_boundary_edges"] == md["boundary_edges"]
    assert md["non_manifold_edges"] == 0
    closed = close_surface(vol, 0.0, inside="below")
    assert closed.shape == tuple(s + 2 for s in vol.shape)
    assert np.allclose(closed.origin, vol.origin - vol.spacing)
    pd2, surf2 = _mps(key, closed, 0.08)
    _closed_manifold(restricted_delaunay(pd2, surf2), 2)


def test_inside_of_ct_like():
    vol = isojax.examples.sphere(16)
    assert inside_of(vol, 0.0) == "below"
    neg = isojax.Volume(-vol.values, spacing=vol.spacing)
    assert inside_of(neg, 0.0) == "above"
    assert close_surface(neg, 0.0).values[0, 0, 0] < 0  # outside of "above" is below
    ints = isojax.Volume(np.full((4, 4, 4), 7, np.uint8))
    assert close_surface(ints, 5, inside="above").values.dtype == np.uint8


def test_adaptive_mesh(key):
    vol = isojax.examples.sphere(32)
    surf = isojax.isosurface(vol, 0.0)
    field = lambda p: 0.03 + 0.06 * (p[:, 2] + 0.5)  # noqa: E731  radius grows with z
    pd, info = isojax.poisson_disk(key, surf, radius=0.03, adaptive=field, lam=3)
    assert info.maximal
    mesh = restricted_delaunay(pd, surf)
    _closed_manifold(mesh, 2)
    ang = np.degrees(mesh.face_angles)
    assert ang.min() >= 20


@pytest.mark.skipif(not (DATA / "meshes" / "Botijo.obj").exists(), reason="no shared data")
def test_adaptive_reach_bounds_every_surface_delaunay_ball():
    """Under the adaptive rule a facet's surface Delaunay ball can be larger than every
    radius within ``2 r_a`` (a larger disk covers its centre from farther away, or the
    field is larger there). The reach bounds it at each of the facet's vertices: checked
    on every facet found with the largest reach everywhere. Negative control: the
    earlier reach (the largest radius within ``2 r_a``) is exceeded."""
    from isojax.sdf import mesh_sdf

    vol = mesh_sdf(DATA / "meshes" / "Botijo.obj", 96)
    surf = isojax.isosurface(vol, 0.0)
    field = isojax.curvature_radius(vol, surf, 0.012, 8.0, grade=0.15)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, 0.012, adaptive=field, lam=8.0)
    pts = np.asarray(pd.points, np.float64)  # no scanner frame: the cells' frame
    rho, uniform = delaunay._reach(pd, pts, surf)
    assert not uniform
    fc = delaunay._triangulate(
        pts, np.full(len(pd), rho.max()), False, _Cells(surf), delaunay._sign("below")
    )
    ball = np.linalg.norm(fc.crossings - pts[fc.faces[:, 0]], axis=1)[:, None]
    assert np.all(ball <= rho[fc.faces])
    assert np.any(ball > _reach_within_2r(pd, pts, surf)[0][fc.faces])


def test_kernel_finds_crossings_exactly():
    """_first_root on cubics with known roots, including a double crossing in one piece."""
    cases = [
        ((-0.5, 1.0, 0.0, 0.0), 0.5),
        ((0.1, -1.0, 1.0, 0.0), 0.1127016653792583),  # (s - a)(s - b): two roots in [0, 1]
        ((1.0, 1.0, 1.0, 1.0), -1.0),
        ((0.0, 1.0, 0.0, 0.0), 0.0),
    ]
    for coeffs, root in cases:
        assert _rdt._first_root(*coeffs) == pytest.approx(root, abs=1e-12)


def test_bad_input(key):
    pd, surf = _mps(key, isojax.examples.sphere(16), 0.1)
    with pytest.raises(TypeError, match="PoissonDisk"):
        restricted_delaunay(pd.points, surf)
    with pytest.raises(ValueError, match="inside"):
        restricted_delaunay(pd, surf, inside="out")
    empty = dataclasses.replace(pd, points=np.zeros((0, 3)), radii=np.zeros(0))
    with pytest.raises(ValueError, match="at least 3 samples"):
        restricted_delaunay(empty, surf)
    moved = dataclasses.replace(pd, points=pd.points + 0.05)
    with pytest.raises(ValueError, match="not on this isosurface"):
        restricted_delaunay(moved, surf)
    nan = dataclasses.replace(pd, points=np.where(np.arange(3) == 0, np.nan, pd.points))
    with pytest.raises(ValueError, match="finite"):
        restricted_delaunay(nan, surf)
    with pytest.raises(ValueError, match="width"):
        close_surface(isojax.examples.sphere(8), 0.0, width=0)
    with pytest.raises(isojax.EmptySurfaceError):
        restricted_delaunay(pd, isojax.isosurface(isojax.examples.sphere(16), 5.0))


def test_deterministic(key):
    pd, surf = _mps(key, isojax.examples.sphere(16), 0.1)
    a, b = restricted_delaunay(pd, surf), restricted_delaunay(pd, surf)
    assert np.array_equal(a.faces, b.faces)
    jax.block_until_ready(surf.corners)


# ------------------------------------------------------------------ closed by construction


def _inside_tetrahedra_boundary(pts, vol):
    """Oracle: qhull's Delaunay tetrahedra labelled by the field's sign at their
    circumcentres (outside the box and beyond the hull: outside); the facets between an
    inside and an outside tetrahedron."""
    from scipy.ndimage import map_coordinates

    tri = Delaunay(pts)
    t = pts[tri.simplices]
    a = t[:, 1:] - t[:, :1]
    cc = t[:, 0] + np.linalg.solve(a, 0.5 * np.sum(a * a, axis=2)[..., None])[..., 0]
    g = (cc - np.asarray(vol.origin)) / np.asarray(vol.spacing)
    f = map_coordinates(np.asarray(vol.values, np.float64), g.T, order=1, mode="nearest")
    inside = f < 0.0
    out = set()
    for i, nb in enumerate(tri.neighbors):
        for j in range(4):
            k = nb[j]
            if inside[i] != (inside[k] if k >= 0 else False):
                out.add(tuple(sorted(np.delete(tri.simplices[i], j).tolist())))
    return out


def test_mesh_is_the_boundary_of_the_inside_delaunay_tetrahedra(key):
    """The mesh is exactly the boundary of the union of the Delaunay tetrahedra whose
    circumcentre (Voronoi vertex) is inside, from a full 3-D Delaunay (qhull): a facet's
    Voronoi edge crosses the surface an odd number of times iff its two ends lie on
    opposite sides, and every crossing is within reach (maximality). Such a boundary is
    closed and oriented. Negative control: the facets crossed at all (the rule before)
    are not that set, and leave holes or non-manifold edges on this field."""
    vol = random_field(48, 0, 2.5)  # the field: holes under the old rule
    pd, surf = _mps(key, vol, 0.02)
    mesh = restricted_delaunay(pd, surf, repair=False)  # the paper's plain construction
    ours = {tuple(sorted(f)) for f in mesh.faces.tolist()}
    oracle = _inside_tetrahedra_boundary(pd.points, vol)
    assert ours == oracle, (len(ours - oracle), len(oracle - ours))
    md = mesh.metadata
    assert md["boundary_edges"] == 0 and mesh.is_winding_consistent
    _, q1, _ = _angles_q(mesh)
    assert np.degrees(mesh.face_angles).min() >= 30 - 1e-4  # every face has a surface ball
    # negative control: any crossing (odd or even)
    cells = _Cells(surf)
    rho = np.full(len(pd), pd.radius * pd.scale * isojax.delaunay._REACH)
    fc = isojax.delaunay._triangulate(pd.points, rho, True, cells, 1.0)
    crossed = np.concatenate([fc.faces, fc.even_faces])
    assert len(fc.even_faces) > 0
    assert {tuple(sorted(f)) for f in crossed.tolist()} != oracle
    e = np.sort(crossed[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, mult = np.unique(e, axis=0, return_counts=True)
    assert np.any(mult != 2)


def _random_fields(test):
    """Six smooth 24^3 random fields (seed, sigma) and radii, for the hypothesis tests."""
    return settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])(
        given(
            seed=st.integers(0, 10_000),
            sigma=st.floats(1.5, 3.0),
            radius=st.sampled_from([0.03, 0.045, 0.06]),
        )(test)
    )


@_random_fields
def test_plain_mesh_is_a_closed_oriented_cycle(seed, sigma, radius):
    """On any smooth random field, the plain mesh has no boundary edge, every edge has an
    even number of triangles and is traversed equally often each way (the boundary of a
    union of tetrahedra), and every angle keeps the theorem's 30 deg."""
    vol = random_field(24, seed, sigma)
    pd, surf = _mps(jax.random.key(seed), vol, radius)
    mesh = restricted_delaunay(pd, surf, repair=False)
    f = mesh.faces
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, mult = np.unique(e, axis=0, return_counts=True)
    assert np.all(mult % 2 == 0) and mesh.metadata["boundary_edges"] == 0
    d = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = len(mesh.vertices)
    fwd = np.bincount(d[:, 0] * n + d[:, 1], minlength=n * n)
    assert np.array_equal(fwd, np.bincount(d[:, 1] * n + d[:, 0], minlength=n * n))
    if len(f):
        assert np.degrees(mesh.face_angles).min() >= 30 - 1e-4


def _fans(faces, n):
    """Per vertex: the number of cycles its faces' opposite edges form (1 for a manifold
    vertex), or -1 where an opposite-edge endpoint has other than two (not a cycle)."""
    out = np.zeros(n, np.int64)
    for v in np.unique(faces):
        opp = [tuple(x for x in f if x != v) for f in faces[np.any(faces == v, axis=1)].tolist()]
        deg = {}
        for a, b in opp:
            deg[a] = deg.get(a, 0) + 1
            deg[b] = deg.get(b, 0) + 1
        if any(k != 2 for k in deg.values()):
            out[v] = -1
            continue
        g = {}
        for a, b in opp:
            g.setdefault(a, []).append(b)
            g.setdefault(b, []).append(a)
        seen, cycles = set(), 0
        for a in g:
            if a in seen:
                continue
            cycles += 1
            stack = [a]
            while stack:
                x = stack.pop()
                if x not in seen:
                    seen.add(x)
                    stack.extend(g[x])
        out[v] = cycles
    return out


def _assert_closed_manifold(mesh, pts):
    """Every edge in exactly two faces, once each way; every used vertex one fan; every
    face a face of qhull's Delaunay tetrahedra."""
    f = np.asarray(mesh.faces)
    n = len(pts)
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, mult = np.unique(e, axis=0, return_counts=True)
    assert np.all(mult == 2)
    d = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert np.unique(d, axis=0).shape[0] == d.shape[0]  # each directed edge once
    fans = _fans(f, n)
    assert np.all(fans[np.unique(f)] == 1)
    assert mesh.is_watertight and mesh.is_winding_consistent
    tet = Delaunay(pts).simplices
    tf = {
        tuple(sorted(x))
        for t in tet.tolist()
        for x in ((t[0], t[1], t[2]), (t[0], t[1], t[3]), (t[0], t[2], t[3]), (t[1], t[2], t[3]))
    }
    assert {tuple(sorted(x)) for x in f.tolist()} <= tf


@_random_fields
def test_default_mesh_is_a_closed_manifold(seed, sigma, radius):
    """On any smooth random field, the repaired mesh (``exact=False``) is a closed, oriented
    2-manifold whose faces are Delaunay faces, no sample left out that the plain mesh
    used, and the restricted Delaunay faces keep the theorem's 30 deg."""
    vol = random_field(24, seed, sigma)
    pd, surf = _mps(jax.random.key(seed), vol, radius)
    mesh = restricted_delaunay(pd, surf, exact=False)
    if len(mesh.faces) == 0:
        return
    _assert_closed_manifold(mesh, np.asarray(pd.points))
    plain = restricted_delaunay(pd, surf, repair=False)
    assert mesh.metadata["isolated_vertices"] <= plain.metadata["isolated_vertices"]
    rdt = ~mesh.metadata["repaired"]
    assert np.degrees(mesh.face_angles[rdt]).min(initial=90) >= 30 - 1e-4


def test_repair_makes_ct_meshes_closed_manifolds():
    """headsq (closed, level 500.5, r = 0.012): the plain mesh has non-manifold edges and
    vertices (negative control); the default mesh is a closed 2-manifold of Delaunay
    faces that trimesh calls watertight, with the samples of no triangle attached, and
    it changes only faces near the plain mesh's defects."""
    _, surf = headsq_closed()
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.012)
    plain = restricted_delaunay(pd, surf, repair=False)
    pts = np.asarray(pd.points)
    assert plain.metadata["non_manifold_edges"] > 0 or np.any(_fans(plain.faces, len(pts)) != 1)
    mesh = restricted_delaunay(pd, surf, exact=False)
    _assert_closed_manifold(mesh, pts)
    md = mesh.metadata
    assert md["attached"] > 0 and md["isolated_vertices"] < plain.metadata["isolated_vertices"]
    # the faces that changed lie near the plain mesh's defects
    old = {tuple(sorted(f)) for f in plain.faces.tolist()}
    new = {tuple(sorted(f)) for f in mesh.faces.tolist()}
    changed = np.array(sorted(old ^ new))
    e = np.sort(plain.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    code, mult = np.unique(e, axis=0, return_counts=True)
    used = np.zeros(len(pts), bool)
    used[plain.faces.ravel()] = True
    defects = np.concatenate([pts[code[mult != 2].ravel()], pts[~used]])
    dist, _ = cKDTree(defects).query(pts[changed].mean(axis=1))
    assert np.quantile(dist, 0.9) < 4 * pd.radius * pd.scale
