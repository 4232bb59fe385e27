"""The exact topology of the trilinear isosurface (isojax.topology) and marching cubes' case 4
made exact (isojax._mc33), against brute force on fine grids."""

import os

import numpy as np
import pytest
import trimesh
from scipy import ndimage as ndi
from skimage.measure import marching_cubes as skimage_mc
from test_refine import topology

import isojax
from isojax import _mc33, quality
from isojax._embed import crossing_faces
from isojax.topology import EDGES, FACES, _cubes

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


def _fine(a, n):
    """The trilinear interpolant of one cube's (8,) corners (corner 4 i + 2 j + k) on n^3 nodes."""
    t = np.linspace(0.0, 1.0, n)
    x, y, z = np.meshgrid(t, t, t, indexing="ij")
    a = np.asarray(a, np.float64).reshape(2, 2, 2)
    w = ((1 - x, x), (1 - y, y), (1 - z, z))
    corners = [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    return sum(a[i, j, k] * w[0][i] * w[1][j] * w[2][k] for i, j, k in corners)


def _case4(rng, m):
    """m random cubes whose two opposite corners have one sign and the six others the other."""
    a = rng.uniform(0.05, 1.0, (m, 8)) * rng.choice([1.0, 30.0], (m, 1))
    b = rng.integers(0, 8, m)
    rows = np.arange(m)
    a[rows, b] *= -rng.uniform(0.05, 3.0, m)
    a[rows, 7 - b] *= -rng.uniform(0.05, 3.0, m)
    flip = rng.random(m) < 0.5
    a[flip] = -a[flip]
    return a


def test_case4_tunnel_test_equals_brute_force_and_skimage_does_not():
    """The closed-form interior test says whether the two minority corners are joined exactly as
    a flood fill of the interpolant on a 61^3 grid does; skimage's Lewiner marching cubes (a
    tunnel band of 6 triangles against 2 caps) disagrees on some cubes (the control)."""
    a = _case4(np.random.default_rng(0), 150)
    assert _mc33.opposite_pair(a).all()
    exact = _mc33.tunnel(a)
    brute = np.array(
        [ndi.label(_fine(c, 61) < 0 if (c < 0).sum() == 2 else _fine(c, 61) > 0)[1] == 1 for c in a]
    )
    np.testing.assert_array_equal(exact, brute)
    assert 0 < exact.sum() < len(a)
    sk = np.array([len(skimage_mc(c.reshape(2, 2, 2), 0.0)[1]) > 2 for c in a])
    assert (sk & ~exact).sum() >= 10  # false tunnels
    assert not (~sk & exact).any()  # skimage never misses a true one


def test_fix_tunnels_leaves_two_caps_where_the_interpolant_has_them():
    a = _case4(np.random.default_rng(1), 60)
    exact = _mc33.tunnel(a)
    fixed = 0
    for c, tun in zip(a, exact, strict=True):
        vals = c.reshape(2, 2, 2)
        v, f, _, _ = skimage_mc(vals, 0.0)
        f2, n, _ = _mc33.fix(vals, np.zeros((1, 3), np.int64), v.astype(np.float64), f)
        fixed += n
        assert len(f2) == (6 if tun else 2)
        if not tun:  # two caps, wound as skimage winds a lone corner's cap of that sign
            m = np.flatnonzero(c < 0 if (c < 0).sum() == 2 else c > 0)
            corner = np.array([(n >> 2, (n >> 1) & 1, n & 1) for n in m], float)
            lone = np.where(np.arange(8) == m[0], c[m[0]], -c[m[0]]).reshape(2, 2, 2)
            lv, lf, _, _ = skimage_mc(lone, 0.0)
            tri = lv[lf[0]]
            want = np.sign(np.cross(tri[1] - tri[0], tri[2] - tri[0]) @ (corner[0] - tri.mean(0)))
            for t in f2:
                p = v[t]
                near = corner[np.argmin(np.linalg.norm(corner - p.mean(0), axis=1))]
                assert np.sign(np.cross(p[1] - p[0], p[2] - p[0]) @ (near - p.mean(0))) == want
    assert fixed == sum(len(skimage_mc(c.reshape(2, 2, 2), 0.0)[1]) > 2 for c in a[~exact]) > 0


def test_missed_tunnels_become_one_band():
    """Random cubes with an ambiguous face whose interpolant holds one tunnel (one piece, Euler
    characteristic 0, by the slice sweep) where skimage makes two disks: after the fix the
    cube's surface is one consistently wound, embedded annulus on the same boundary edges, or,
    where every band crosses itself (20 of these 28 cubes), skimage's two disks, counted."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4000, 8))
    disks, roots = _cubes(a, EDGES, FACES)
    pieces = np.array([len(set(r)) for r in roots.tolist()]) - 1
    found = left = 0
    for c in a[(pieces == 1) & (disks == 0) & ~_mc33.opposite_pair(a)]:
        vals = c.reshape(2, 2, 2)
        v, f, _, _ = skimage_mc(vals, 0.0)
        m = trimesh.Trimesh(v, f, process=False)
        if len(m.split(only_watertight=False)) != 2:
            continue  # skimage made the tunnel itself
        found += 1
        f2, n, wrong = _mc33.fix(vals, np.zeros((1, 3), np.int64), v.astype(np.float64), f)
        assert n + len(wrong) == 1
        if len(wrong):  # every band from every start crosses itself: left as skimage made it
            assert np.array_equal(f2, f) and np.array_equal(wrong, [[0, 0, 0]])
            left += 1
            continue
        band = trimesh.Trimesh(v, f2, process=False)
        assert len(band.split(only_watertight=False)) == 1
        assert band.is_winding_consistent
        assert len(band.vertices) - len(band.edges_unique) + len(band.faces) == 0

        # the same boundary edges, in the same direction (what the neighbouring cubes meet)
        def boundary(tris):
            e = {(a, b) for t in tris for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
            return {x for x in e if x[::-1] not in e}

        assert boundary(f2.tolist()) == boundary(f.tolist())
        assert not crossing_faces(v, f2).any()  # embedded
    assert found - left >= 3


def _no_finer_cubes(P, F, cubes, *args, **kwargs):
    """``_mc33.refine_cubes`` that leaves every cube as it was (the negative control)."""
    return P, F, len(cubes)


def test_cubes_no_band_fixes_are_meshed_again_finer():
    """The cubes of the test above where every band crosses itself: isojax.marching_cubes meshes
    each again 4 or 8 times finer (a sub-box of a trilinear cube is one), and the result is
    the interpolant's: one annulus (Euler characteristic 0), consistently wound and embedded,
    with the cube's edge crossings as its only vertices on the cube's edges. Control: without
    the refinement (``_mc33.refine_cubes`` a no-op) each is two disks."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4000, 8))
    disks, roots = _cubes(a, EDGES, FACES)
    pieces = np.array([len(set(r)) for r in roots.tolist()]) - 1
    tested = 0
    for c in a[(pieces == 1) & (disks == 0) & ~_mc33.opposite_pair(a)]:
        vals = c.reshape(2, 2, 2)
        v, f, _, _ = skimage_mc(vals, 0.0)
        if len(trimesh.Trimesh(v, f, process=False).split(only_watertight=False)) != 2:
            continue
        if len(_mc33.fix(vals, np.zeros((1, 3), np.int64), v.astype(np.float64), f)[2]) == 0:
            continue  # a band fixed it
        tested += 1
        surf = isojax.isosurface(isojax.Volume(vals), 0.0)
        mc = isojax.marching_cubes(surf, refine=1)
        assert mc.metadata["unembedded_tunnels"] == 0
        assert topology(np.asarray(mc.faces), len(mc.vertices)) == (1, 0)
        assert mc.is_winding_consistent
        assert not crossing_faces(mc.vertices, mc.faces).any()
        lo, size = np.asarray(surf.origin).min(axis=0), np.asarray(surf.size).reshape(-1, 3)[0]
        g = (np.asarray(mc.vertices) - lo) / size
        on_edge = (np.isclose(g, 0) | np.isclose(g, 1)).sum(axis=1) == 2
        crossed = sum(np.sign(c[i]) != np.sign(c[j]) for i, j in EDGES)
        assert on_edge.sum() == crossed
        with pytest.MonkeyPatch.context() as m:
            m.setattr(_mc33, "refine_cubes", _no_finer_cubes)
            old = isojax.marching_cubes(surf, refine=1)
        assert topology(np.asarray(old.faces), len(old.vertices)) == (2, 2)
        assert old.metadata["unembedded_tunnels"] == 1
    assert tested >= 15


def test_cube_components_equal_brute_force():
    """Per cube, the slice sweep's components of {F < c} and {F > c} (as corner sets) are those a
    flood fill finds on a 61^3 grid, for random cubes of every sign pattern; counting only the
    components on the cube's boundary (no interior joins) misses some (the control)."""
    rng = np.random.default_rng(2)
    a = rng.normal(size=(400, 8)) * rng.choice([1.0, 10.0], (400, 1))
    a = a[(a < 0).any(1) & (a > 0).any(1)]
    _, roots = _cubes(a, EDGES, FACES)
    boundary_only = 0
    for c, rt in zip(a, roots, strict=True):
        f = _fine(c, 61)
        got = len(set(rt.tolist()))
        lab_n, nn = ndi.label(f < 0)
        lab_p, np_ = ndi.label(f > 0)
        assert got == nn + np_, c
        # the corner sets too: corners in one class iff one flood component
        corner_lab = [
            (lab_n if c[n] < 0 else lab_p)[(n >> 2) * 60, ((n >> 1) & 1) * 60, (n & 1) * 60]
            * (1 if c[n] < 0 else -1)
            for n in range(8)
        ]
        for u in range(8):
            for v in range(8):
                assert (rt[u] == rt[v]) == (corner_lab[u] == corner_lab[v])
        boundary_only += _boundary_classes(c) != got
    assert boundary_only > 0


def _boundary_classes(c):
    """Sign-set components of a cube counted on its boundary only (edges and face saddles)."""
    parent = list(range(8))

    def root(a):
        while parent[a] != a:
            a = parent[a]
        return a

    for u, v in EDGES:
        if (c[u] < 0) == (c[v] < 0):
            parent[root(u)] = root(v)
    for a, b, cc, d in FACES:
        if (c[a] < 0) == (c[d] < 0) != (c[b] < 0) == (c[cc] < 0):
            u, v = (a, d) if c[a] * c[d] - c[b] * c[cc] > 0 else (b, cc)
            parent[root(u)] = root(v)
    return len({root(n) for n in range(8)})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_surface_topology_equals_refined_marching_cubes(seed):
    """On smooth random fields: the exact count equals marching cubes' (case 4 fixed) at 1 and 2
    fine cells per voxel (the interpolant is the same at every refinement)."""
    g = ndi.gaussian_filter(np.random.default_rng(seed).normal(size=(36, 36, 36)), 2.0)
    g[[0, -1]] = g[:, [0, -1]] = g[:, :, [0, -1]] = 1.0
    surf = isojax.isosurface(isojax.Volume(g, spacing=1.0), 0.0)
    want = isojax.surface_topology(g, 0.0)
    for k in (1, 2):
        m = isojax.marching_cubes(surf, refine=k)
        assert topology(np.asarray(m.faces), len(m.vertices)) == want


def test_torus_and_two_spheres():
    x = np.linspace(-1, 1, 30)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    torus = (np.hypot(X, Y) - 0.5) ** 2 + Z**2 - 0.15**2
    assert isojax.surface_topology(torus, 0.0) == (1, 0)
    balls = np.minimum(np.linalg.norm(np.stack([X - 0.5, Y, Z]), axis=0),
                       np.linalg.norm(np.stack([X + 0.5, Y, Z]), axis=0)) - 0.3  # fmt: skip
    assert isojax.surface_topology(balls, 0.0) == (2, 4)
    assert isojax.surface_topology(-balls, 0.0) == (2, 4)  # the sign does not matter
    assert isojax.surface_topology(isojax.Volume(balls, spacing=0.1), 0.0) == (2, 4)


def _tie_volume():
    """Two positive voxels diagonal on a face whose saddle is exactly the level (18.5 * 23.5 =
    23.5 * 18.5), the other two negative, in a negative box: the surface pinches to a point."""
    v = np.full((6, 6, 6), -1000.0)
    v[2, 2, 2], v[3, 3, 2], v[2, 3, 2], v[3, 2, 2] = 18.5, 23.5, -23.5, -18.5
    return v


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_face_saddle_on_the_level_is_counted_as_marching_cubes_joins_it(sign):
    """A tie is counted just below the level, with a warning: the side above joins through the
    saddle, as skimage's Lewiner marching cubes joins it at a tie, and so isojax's marching
    cubes, whose checks judge the cube so, agrees. Negated (the other diagonal above) too.
    The other convention, the level just above, counts otherwise (the negative control)."""
    v = sign * _tie_volume()
    with pytest.warns(UserWarning, match="saddle exactly on the level"):
        at = isojax.surface_topology(v, 0.0)
    below, above = isojax.surface_topology(v, -1e-3), isojax.surface_topology(v, 1e-3)
    assert at == below == ((1, 2) if sign > 0 else (2, 4)) and above != below
    sv, sf, _, _ = skimage_mc(v.astype(np.float32), 0.0)
    sk = trimesh.Trimesh(sv, sf, process=False)
    assert (len(sk.split(only_watertight=False)), sk.euler_number) == at
    mc = isojax.marching_cubes(isojax.isosurface(isojax.Volume(v), 0.0), refine=1)
    assert mc.euler_number == at[1] and mc.metadata["unembedded_tunnels"] == 0


def test_a_tie_cube_decided_the_other_way_is_wrong():
    """:func:`isojax._mc33.fix` judges a cube with a tie face as the count does (the side above
    the level joined): given the mesh of the level just above (the two blobs apart), it reports
    both cubes of the tie face wrong; given skimage's mesh at the level, none. Until stop 30 tie
    cubes were exempt, and the first passed too."""
    v = _tie_volume()
    cubes = np.argwhere(np.ones((5, 5, 5), bool))
    for shift, wrong in ((0.0, []), (1e-3, [[2, 2, 1], [2, 2, 2]])):
        sv, sf, _, _ = skimage_mc((v - shift).astype(np.float32), 0.0)
        assert _mc33.fix(v, cubes, sv, sf)[2].tolist() == wrong


def test_surface_topology_rejects_bad_input():
    x = np.linspace(-1, 1, 12)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    r = np.sqrt(X**2 + Y**2 + Z**2)
    with pytest.raises(ValueError, match="equal the level"):
        isojax.surface_topology(np.round(r * 4), 2.0)
    with pytest.raises(ValueError, match="border"):
        isojax.surface_topology(X, 0.01)
    with pytest.raises(ValueError, match="3-D"):
        isojax.surface_topology(np.zeros((4, 4)), 0.5)
    with pytest.raises(ValueError, match="finite"):
        isojax.surface_topology(np.full((4, 4, 4), np.nan), 0.5)


@pytest.mark.skipif(not os.path.exists(os.path.join(DATA, "headsq.nrrd")), reason="no data")
def test_headsq_topology_where_skimage_is_wrong():
    """headsq at 500.5, closed: skimage's marching cubes makes 13 false case-4 tunnels (fewer
    components, a lower Euler characteristic); the exact count agrees with isojax's marching
    cubes at 1 and 2 fine cells per voxel, and brute force confirms one of the cubes."""
    import nrrd

    v, _ = nrrd.read(os.path.join(DATA, "headsq.nrrd"))
    vol = isojax.close_surface(isojax.Volume(v, spacing=1.0), 500.5, inside="above", width=2)
    f = np.asarray(vol.values, np.float64) - 500.5
    exact = isojax.surface_topology(f, 0.0)
    sv, sf, _, _ = skimage_mc(f, 0.0)
    m = trimesh.Trimesh(sv, sf, process=False)
    m.merge_vertices()
    assert topology(np.asarray(m.faces), len(m.vertices)) != exact  # skimage: 32, chi 4
    surf = isojax.isosurface(vol, 500.5)
    for k in (1, 2):
        mc = isojax.marching_cubes(surf, refine=k, inside="above")
        assert topology(np.asarray(mc.faces), len(mc.vertices)) == exact
    cells = np.stack(
        [f[i : f.shape[0] - 1 + i, j : f.shape[1] - 1 + j, k : f.shape[2] - 1 + k]
         for i in (0, 1) for j in (0, 1) for k in (0, 1)], -1)  # fmt: skip
    c = cells.reshape(-1, 8)
    pick = np.flatnonzero(_mc33.opposite_pair(c))
    false = pick[~_mc33.tunnel(c[pick])]
    wrong = [q for q in false if len(skimage_mc(c[q].reshape(2, 2, 2), 0.0)[1]) > 2]
    assert len(wrong) == 13
    q = c[wrong[0]]
    assert ndi.label(_fine(q, 121) < 0 if (q < 0).sum() == 2 else _fine(q, 121) > 0)[1] == 2


@pytest.mark.skipif(not os.path.exists(os.path.join(DATA, "bunny_ct_half.nrrd")), reason="no data")
def test_bunny_marching_cubes_has_the_exact_topology(monkeypatch):
    """The CT bunny at 1000.5, closed: skimage misses 9 tunnels at ambiguous faces and makes 78
    false ones in case 4; isojax's marching cubes, with both fixed (bands, caps, and the cubes
    no band fixes meshed again finer), is watertight, consistently wound and embedded, of the
    exact components and Euler characteristic, at 1 and 3 fine cells per voxel. Negative
    controls: without the finer cubes, the missed tunnels whose every band crosses itself stay
    two disks (+2 each); the earlier nudge off the level makes refine 3 wrong; the band of
    the earlier rule (from the vertex of b nearest a[0]) makes faces that cross."""
    import nrrd

    v, _ = nrrd.read(os.path.join(DATA, "bunny_ct_half.nrrd"))
    vol = isojax.close_surface(isojax.Volume(v, spacing=1.0), 1000.5, inside="above", width=2)
    exact = isojax.surface_topology(vol, 1000.5)
    sv, sf, _, _ = skimage_mc(np.asarray(vol.values, np.float64), 1000.5)
    m = trimesh.Trimesh(sv, sf, process=False)
    m.merge_vertices()
    assert topology(np.asarray(m.faces), len(m.vertices)) != exact  # the control
    surf = isojax.isosurface(vol, 1000.5)
    mc = isojax.marching_cubes(surf, refine=1, inside="above")
    assert mc.is_watertight and mc.is_winding_consistent
    assert not crossing_faces(mc.vertices, mc.faces).any()
    assert mc.metadata["unembedded_tunnels"] == 0
    assert topology(np.asarray(mc.faces), len(mc.vertices)) == exact
    with monkeypatch.context() as m:
        m.setattr(_mc33, "refine_cubes", _no_finer_cubes)
        coarse = isojax.marching_cubes(surf, refine=1, inside="above")
    k = coarse.metadata["unembedded_tunnels"]
    comps, chi = topology(np.asarray(coarse.faces), len(coarse.vertices))
    assert 0 < k < 9 and comps == exact[0] and chi == exact[1] + 2 * k
    # at 3 fine cells per voxel too; the control: the earlier nudge off the level (2^-14 of
    # the largest cell range) moves face-centre nodes near a pinch across a face's decision
    fine = isojax.marching_cubes(surf, refine=3, inside="above")
    assert topology(np.asarray(fine.faces), len(fine.vertices)) == exact
    with monkeypatch.context() as m:
        m.setattr(quality, "_NUDGE", 2.0**-14)
        nudged = isojax.marching_cubes(surf, refine=3, inside="above")
    assert topology(np.asarray(nudged.faces), len(nudged.vertices)) != exact

    def nearest_start(a, b, verts, cube):
        pos = verts - cube
        return _mc33._band(
            a, b, pos, int(np.argmin([np.linalg.norm(pos[a[0]] - pos[v]) for v in b]))
        )

    with monkeypatch.context() as m:
        m.setattr(_mc33, "_embedded_band", nearest_start)
        old = isojax.marching_cubes(surf, refine=1, inside="above")
    assert crossing_faces(old.vertices, old.faces).any()


def _pelvis_marching_cubes(level):
    """(counted topology, surface, marching cubes) of the pelvis closed at ``level``, the mesh
    checked: of that topology, watertight, consistently wound, embedded, no cube left wrong."""
    import nrrd

    v, _ = nrrd.read(os.path.join(DATA, "vhf_pelvis.nrrd"))
    vol = isojax.close_surface(isojax.Volume(v, spacing=1.0), level, inside="above", width=2)
    exact = isojax.surface_topology(vol, level)
    surf = isojax.isosurface(vol, level)
    mc = isojax.marching_cubes(surf, refine=1, inside="above")
    assert mc.metadata["unembedded_tunnels"] == 0
    assert topology(np.asarray(mc.faces), len(mc.vertices)) == exact
    assert mc.is_watertight and mc.is_winding_consistent
    assert not crossing_faces(mc.vertices, mc.faces).any()
    return exact, surf, mc


@pytest.mark.skipif(not os.path.exists(os.path.join(DATA, "vhf_pelvis.nrrd")), reason="no data")
def test_pelvis_marching_cubes_has_the_exact_topology(monkeypatch):
    """The pelvis at 200.3 (no face saddle on the level), closed: isojax's marching cubes is of
    the exact components and Euler characteristic, watertight, consistently wound and embedded.
    Dozens of its cubes need meshing again finer, some with a neighbour whose shared face
    skimage decided otherwise (``_mc33.refine_cubes`` grows the group). Control: without the
    finer cubes the topology is wrong."""
    exact, surf, mc = _pelvis_marching_cubes(200.3)
    assert np.unique(np.asarray(mc.faces)).size == len(mc.vertices)  # no vertex left unused
    with monkeypatch.context() as m:
        m.setattr(_mc33, "refine_cubes", _no_finer_cubes)
        coarse = isojax.marching_cubes(surf, refine=1, inside="above")
    assert coarse.metadata["unembedded_tunnels"] > 20
    assert topology(np.asarray(coarse.faces), len(coarse.vertices)) != exact
    single = _mc33.refine_cubes
    with monkeypatch.context() as m:  # groups that never grow: some cubes stay wrong
        m.setattr(_mc33, "refine_cubes", lambda *a, **k: single(*a, **{**k, "grow": 0}))
        assert (
            isojax.marching_cubes(surf, refine=1, inside="above").metadata["unembedded_tunnels"] > 0
        )


@pytest.mark.skipif(not os.path.exists(os.path.join(DATA, "vhf_pelvis.nrrd")), reason="no data")
def test_pelvis_at_a_level_with_ties_has_the_counted_topology(monkeypatch):
    """The pelvis at 200.5, closed: 15 face saddles exactly on the level (ties). Its marching
    cubes has the counted components and Euler characteristic (3,245, 2,032: ties joined on the
    side above, as skimage joins them) with no cube left wrong. Two of its wrong cubes, meeting
    along an edge, each need the cube beside both in their group, and that cube meshed 4 or 8
    times finer has a sub-cube skimage decides wrongly (its corner at -0.5 of a range of 170):
    16 times finer it is right. Control: with 4 and 8 alone both cubes are left as skimage made
    them (until stop 30: 3,245 and 2,032 against a count of 2,034, the ties counted the other
    way)."""
    with pytest.warns(UserWarning, match="30 ambiguous cube faces have their saddle"):
        exact, surf, _ = _pelvis_marching_cubes(200.5)
    assert exact == (3245, 2032)
    single = _mc33.refine_cubes
    with monkeypatch.context() as m:
        m.setattr(_mc33, "refine_cubes", lambda *a, **k: single(*a, **{**k, "ks": (4, 8)}))
        coarse = isojax.marching_cubes(surf, refine=1, inside="above")
    assert coarse.metadata["unembedded_tunnels"] == 2
