"""The default mesh of a closed surface has the surface's topology (isojax._contract).

Oracles: :func:`isojax.surface_topology` (the exact count, from the voxels alone), an exact
test of every pair of faces (:func:`isojax._contract.crossing_faces`), trimesh, and where
installed manifold3d and TetGen. Negative controls: the repaired restricted Delaunay mesh
(``exact=False``) of the same samples, and the naive dual of the same regions (no link
condition), both of another topology.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from test_facetmerge import tetgen_accepts
from test_refine import DATA, headsq_closed, random_field, topology

import isojax
from isojax import _facetmerge
from isojax._contract import contract
from isojax._embed import crossing_faces
from isojax._flip import _reflip


def _check_exact(mesh, pd, exact):
    """Closed, wound, embedded, every sample a vertex of a triangle, of the topology ``exact``
    but for the missed tunnels marching cubes left as two disks (each: chi + 2)."""
    md = mesh.metadata
    n = len(pd.points)
    k = md["reference"]["unembedded_tunnels"]
    exact = (exact[0], exact[1] + 2 * k)
    assert md["method"] == "contracted marching cubes" and md["certified"] == (k == 0)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert md["boundary_edges"] == 0 and md["non_manifold_edges"] == 0
    assert np.array_equal(np.asarray(mesh.vertices)[:n], np.asarray(pd.points))
    assert np.unique(mesh.faces).size == len(mesh.vertices)  # samples and extras all used
    assert not crossing_faces(mesh.vertices, mesh.faces).any()
    assert topology(np.asarray(mesh.faces), len(mesh.vertices)) == exact
    assert mesh.volume > 0  # outward


def test_headsq_default_mesh_has_the_exact_topology():
    """headsq closed at 500.5, r = 0.02: the default mesh is certified, of the exact topology
    (36 components, chi 30), and manifold3d and TetGen accept it. Negative control: the
    repaired restricted Delaunay mesh of the same samples has another topology."""
    vol, surf = headsq_closed()
    exact = isojax.surface_topology(vol, 500.5)
    assert exact == (36, 30)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.02)
    mesh = isojax.restricted_delaunay(pd, surf)
    _check_exact(mesh, pd, exact)
    assert mesh.metadata["inserted"] < 0.1 * len(pd.points)
    rdt = isojax.restricted_delaunay(pd, surf, exact=False)
    assert topology(np.asarray(rdt.faces), len(rdt.vertices)) != exact
    m3 = pytest.importorskip("manifold3d")
    man = m3.Manifold(m3.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                              tri_verts=np.asarray(mesh.faces, np.uint32)))  # fmt: skip
    assert man.status() == m3.Error.NoError and man.num_vert() == len(mesh.vertices)
    tetgen = pytest.importorskip("tetgen")
    nodes, elems = tetgen.TetGen(
        np.asarray(mesh.vertices), np.asarray(mesh.faces)
    ).tetrahedralize()[:2]
    assert len(elems) > len(mesh.faces)


def test_a_plain_mesh_far_from_a_manifold_is_contracted_without_the_repair(monkeypatch):
    """headsq at r = 0.012, key 3: 203 samples of the plain restricted Delaunay mesh are in no
    disk of triangles (every CT scan: 0.5-1.5 % of the samples), so the default mesh is
    contracted without the tetrahedra-moving repair. Control: with the repair forced, its mesh
    has another topology and is discarded, and the result is the same mesh bit for bit."""
    from isojax import _manifold, delaunay

    _, surf = headsq_closed()
    pd, _ = isojax.poisson_disk(jax.random.key(3), surf, radius=0.012)
    calls = []
    repair = _manifold.manifold_faces
    monkeypatch.setattr(_manifold, "manifold_faces", lambda *a: calls.append(1) or repair(*a))
    mesh = isojax.restricted_delaunay(pd, surf)
    md = mesh.metadata
    assert md["plain_defects"] == 203 and not calls
    assert md["method"] == "contracted marching cubes" and md["certified"]
    monkeypatch.setattr(delaunay, "_REPAIR_MIN", 10**9)
    forced = isojax.restricted_delaunay(pd, surf)
    assert calls and forced.metadata["method"] == "contracted marching cubes"
    assert np.array_equal(forced.vertices, mesh.vertices)
    assert np.array_equal(forced.faces, mesh.faces)


def test_a_plain_mesh_with_few_defects_is_still_repaired(monkeypatch):
    """A smooth 48^3 random field at r = 0.01 (seed 2): 4 samples in no disk, the repair runs
    and its mesh has the surface's topology, so the default mesh is restricted Delaunay.
    Control: with no defect allowed, the same samples are contracted."""
    from isojax import delaunay

    vol = random_field(48, 2)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(2), surf, radius=0.01)
    mesh = isojax.restricted_delaunay(pd, surf)
    assert mesh.metadata["plain_defects"] == 4
    assert mesh.metadata["method"] == "restricted Delaunay" and mesh.metadata["certified"]
    assert topology(np.asarray(mesh.faces), len(mesh.vertices)) == isojax.surface_topology(vol, 0)
    monkeypatch.setattr(delaunay, "_REPAIR_MIN", 0)
    monkeypatch.setattr(delaunay, "_REPAIR_RATE", 0.0)
    contracted = isojax.restricted_delaunay(pd, surf)
    assert contracted.metadata["method"] == "contracted marching cubes"


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), radius=st.sampled_from([0.06, 0.1]))
def test_random_fields_default_mesh_is_exact(seed, radius):
    """On smooth random fields (every surface inside the box), the default mesh is a closed,
    embedded manifold of the exact topology: the restricted Delaunay mesh where it has it,
    else the contracted one (certified)."""
    vol = random_field(32, seed, 2.0)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(seed), surf, radius=radius)
    mesh = isojax.restricted_delaunay(pd, surf)
    exact = isojax.surface_topology(vol, 0.0)
    if mesh.metadata["method"] == "restricted Delaunay":
        assert mesh.is_watertight and mesh.metadata["isolated_vertices"] == 0
        assert not crossing_faces(mesh.vertices, mesh.faces).any()
        assert topology(np.asarray(mesh.faces), len(mesh.vertices)) == exact
    else:
        _check_exact(mesh, pd, exact)


def _regions_dual(v, f, seeds):
    """The naive dual of the seeds' regions on a mesh: a triangle for each face whose three
    vertices fall in three different regions (nearest seed), no link condition."""
    lab = cKDTree(seeds).query(v)[1]
    t = lab[f]
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
    return t[keep]


def test_contraction_keeps_a_torus_at_any_density():
    """A torus (genus 1) contracted onto ever fewer samples stays one component of chi 0,
    closed and embedded, down to a handful of vertices. Negative control: the naive dual of the
    same regions is not a torus at the coarsest sampling."""
    surf = isojax.isosurface(isojax.examples.torus(48), 0.0)
    mc = isojax.marching_cubes(surf, refine=1)
    rng = np.random.default_rng(0)
    wrong = 0
    for k in (400, 60, 12):
        seeds = np.asarray(mc.vertices)[rng.choice(len(mc.vertices), k, replace=False)]
        v, f, info = contract(mc.vertices, mc.faces, seeds)
        assert info["embedded"] and info["unplaced"] == 0
        assert topology(f, len(v)) == (1, 0)
        assert not crossing_faces(v, f).any()
        naive = _regions_dual(np.asarray(mc.vertices), np.asarray(mc.faces), seeds)
        wrong += topology(naive, k) != (1, 0)
    assert wrong >= 1


def test_a_seed_on_a_fin_splits_its_face(monkeypatch):
    """A seed on one of two faces folded 4.6 degrees onto each other (a fin, as marching cubes
    makes on slabs thinner than a voxel) splits that face: the new face on the fold folds as
    sharply as the old pair, which the certificate accepts. Control: with the contraction's
    own fold limit (8 degrees) for that split too, the seed stays unplaced."""
    from isojax import _contract

    P = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0.04, -1], [0.5, -0.04, -1]], float)
    F = np.array([[0, 1, 2], [1, 0, 3]])
    S = (0.45 * P[0] + 0.45 * P[1] + 0.1 * P[2])[None]
    root, P2, F2 = _contract._split_in(np.array([-1]), P, F, S, 2.0)
    assert root[0] == 4 and len(F2) == 4 and np.array_equal(P2[4], S[0])
    assert {tuple(sorted(t)) for t in F2.tolist()} == {(0, 1, 3), (0, 1, 4), (1, 2, 4), (0, 2, 4)}
    assert not crossing_faces(P2, F2).any()
    monkeypatch.setattr(_contract, "_OVERLAP", _contract._FOLD)
    assert _contract._split_in(np.array([-1]), P, F, S, 2.0)[0][0] == -1


def test_samples_denser_than_marching_cubes_get_a_finer_one(monkeypatch):
    """Marching cubes with fewer vertices than samples near them (here forced: one fine cell
    per voxel edge for samples a quarter of a voxel apart) leaves seeds without a vertex of
    their own; they split faces, and 76 find none. The default mesh then contracts marching
    cubes one step finer: certified, every sample in a triangle. Control: without that retry,
    76 samples are in no triangle and the mesh is not certified."""
    from isojax import delaunay

    monkeypatch.setattr(delaunay, "_MC_REFINE", 1)
    vol = random_field(24, 0, 2.0)
    surf = isojax.isosurface(vol, 0.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.02)
    md = isojax.restricted_delaunay(pd, surf).metadata
    assert md["reference"]["refine"] == 2 and md["unplaced"] == 0 and md["certified"]
    monkeypatch.setattr(delaunay, "_MC_RETRY", 1)
    md = isojax.restricted_delaunay(pd, surf).metadata
    assert md["reference"]["refine"] == 1 and md["unplaced"] == 76 and not md["certified"]


def test_crossing_faces_is_exact():
    """Two triangles that pierce each other are found, two that only share a vertex or an edge
    (at any dihedral short of flat) are not, and a pair folded flat onto each other is."""
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -1], [0.3, 0.2, 1], [0.2, 0.4, 1],
                  [1, 1, 0.01], [1, 1, 1e-16]], float)  # fmt: skip
    assert crossing_faces(P, np.array([[0, 1, 2], [3, 4, 5]])).all()
    assert not crossing_faces(P, np.array([[0, 1, 2], [0, 4, 5]])).any()  # a shared vertex
    assert not crossing_faces(P, np.array([[0, 1, 2], [2, 1, 6]])).any()  # an edge, bent
    assert crossing_faces(P, np.array([[0, 1, 2], [1, 2, 0]])).all()  # the same face twice
    folded = np.array([[0, 1, 2], [1, 0, 7]])  # 7 lies (numerically) in the plane, over 2's side
    P[7] = [0.5, 0.5, 0.0]
    assert crossing_faces(P, folded).all()


@pytest.mark.parametrize(
    "b, c, d, flips",
    [
        (1.0, (0.5, 0.05, 0.05), (0.5, -0.8, 0.0), True),  # a sliver folded 45 deg
        (3.0, (1.5, 0.5, 0.5), (1.5, -0.5, 0.5), False),  # a valley: the new pair folds 37 deg
    ],
)
def test_flips_raise_the_smallest_angle_into_flat_pairs_only(b, c, d, flips):
    """Two triangles on edge AB. A sliver (8 deg, its normal 45 deg from its neighbour's, so
    the old pair is not flat) is flipped: the new pair is flat to 10 deg and its smallest
    angle is 32 deg. Negative control: in a valley the flip would raise the smallest angle
    (25 to 35 deg) but fold the new pair 37 deg, off the surface: no flip."""
    P = np.array([(0.0, 0.0, 0.0), (b, 0.0, 0.0), c, d])
    F = np.array([[0, 1, 2], [1, 0, 3]], np.int64)
    before = F.copy()
    lo = P.min(axis=0)
    n = _reflip(P, F, np.zeros(4, bool), 4.0, lo, 1.0, np.array([4, 4, 4], np.int64))
    assert n == int(flips)
    if flips:
        assert {frozenset(t) for t in F.tolist()} == {frozenset((2, 0, 3)), frozenset((3, 1, 2))}
        a = np.degrees(trimesh.triangles.angles(P[F]))
        assert a.min() > 30.0
    else:
        assert np.array_equal(F, before)


def test_ct_bunny_default_mesh_has_the_exact_components(tmp_path, monkeypatch):
    """The CT bunny closed at 1000.5 (1,265 components, chi 2,150), r = 0.012: the default mesh
    is certified: closed, embedded, every sample used, of the exact topology, and TetGen fills it
    (``-p``, ``-pqY`` and ``tetrahedralize()``: ``-pq`` with at most 100,000 Steiner points); the
    repaired restricted Delaunay mesh (negative control) loses hundreds of components. TetGen's
    ``-pq`` stops on about half of such meshes for another reason (needles between extra
    vertices, docs/design.md §7: keys 0, 2 and 3 here, the guard on or off), so the key is one
    where the guard's second rule decides it: 1."""
    nrrd = pytest.importorskip("nrrd")
    path = DATA / "bunny_ct_half.nrrd"
    if not path.exists():
        pytest.skip(f"no CT data at {path}")
    v, _ = nrrd.read(str(path))
    vol = isojax.close_surface(isojax.Volume(v, spacing=1.0), 1000.5, inside="above", width=2)
    surf = isojax.isosurface(vol, 1000.5)
    exact = isojax.surface_topology(vol, 1000.5)
    pd, _ = isojax.poisson_disk(jax.random.key(1), surf, radius=0.012)
    mesh = isojax.restricted_delaunay(pd, surf)
    md = mesh.metadata
    assert md["reference"]["unembedded_tunnels"] == 0
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert not crossing_faces(mesh.vertices, mesh.faces).any()
    assert topology(np.asarray(mesh.faces), len(mesh.vertices)) == exact
    assert md["isolated_vertices"] == 0 and md["unplaced"] == 0 and md["certified"]
    rdt = isojax.restricted_delaunay(pd, surf, exact=False)
    assert topology(np.asarray(rdt.faces), len(rdt.vertices))[0] < exact[0] - 100
    # TetGen fills it keeping its surface as it is (-p, and -pqY, the way to a quality volume
    # mesh of a CT scan; its default -pq splits the surface and fails on some such meshes): the
    # edges its facet merging would flip wrongly are flipped or split first, and the triangles
    # where its second rule would merge a warped facet are split (isojax._facetmerge).
    # Negative control: a guard blind to that rule (no corner counts as sharp).
    assert md["facet_splits"] > 0 and md["facet_flips_left"] == 0
    for options in ({"quality": False}, {"nobisect": True}, {}):
        assert tetgen_accepts(tmp_path, mesh.vertices, mesh.faces, **options), options
    monkeypatch.setattr(_facetmerge, "_SMALL", 1.0)
    blind = isojax.restricted_delaunay(pd, surf)
    assert blind.metadata["certified"] and len(blind.vertices) < len(mesh.vertices)
    assert not tetgen_accepts(tmp_path, blind.vertices, blind.faces)


def _sphere_and_blob():
    """A sphere (radius 7.7 voxels) and a blob (radius 1) 1.5 voxels off it, closed, level 0."""
    x = np.arange(32.0)[:, None, None], np.arange(32.0)[None, :, None], np.arange(32.0)[None, None]
    ball = np.sqrt((x[0] - 14) ** 2 + (x[1] - 16) ** 2 + (x[2] - 16) ** 2) - 7.7
    blob = np.sqrt((x[0] - 24.2) ** 2 + (x[1] - 16) ** 2 + (x[2] - 16) ** 2) - 1.0
    return isojax.isosurface(isojax.Volume(np.minimum(ball, blob)), 0.0)


def test_an_unsampled_blob_skips_the_restricted_delaunay_mesh(monkeypatch):
    """Where a marching-cubes component is nearest to no sample (a blob within r of another
    part, which maximality lets go unsampled), the restricted Delaunay mesh cannot have the
    surface's topology: the default mesh contracts marching cubes without building it, and
    has both components. Negative control: where the blob has a sample, it is built."""
    import isojax.delaunay as D

    surf = _sphere_and_blob()
    mc = isojax.marching_cubes(surf, refine=1)
    far = np.asarray(mc.vertices)[:, 0] > 22.5  # the blob's vertices
    unsampled = sampled = None
    for k in range(20):
        pd, _ = isojax.poisson_disk(jax.random.key(k), surf, radius=0.15)
        on_blob = (np.asarray(pd.points)[:, 0] > 22.5).any()
        prep = D.prepare(mc.vertices, mc.faces, np.asarray(pd.points))
        every = D._every_part_sampled(prep, mc.faces)
        assert every or not on_blob  # a blob with a sample is never read as unsampled
        if on_blob and sampled is None:
            sampled = pd
        if not every and unsampled is None:
            unsampled = pd
    assert unsampled is not None and sampled is not None and far.any()

    def no_triangulation(*args):
        raise AssertionError("built the restricted Delaunay mesh")

    monkeypatch.setattr(D, "_triangulate", no_triangulation)
    mesh = isojax.restricted_delaunay(unsampled, surf)
    assert mesh.metadata["method"] == "contracted marching cubes"
    assert mesh.metadata["components"] == 2 and mesh.metadata["certified"]
    assert mesh.is_watertight and topology(np.asarray(mesh.faces), len(mesh.vertices)) == (2, 4)
    with pytest.raises(AssertionError, match="built the restricted Delaunay"):
        isojax.restricted_delaunay(sampled, surf)


def test_the_parallel_slabs_give_one_mesh_on_any_number_of_threads():
    """headsq closed at 500.5, r = 0.012, contracted with 1 and with 2 threads: almost every
    collapse is tried in the parallel slabs (``_slab_pass``), and the two meshes are the same
    bit for bit, embedded and of the exact topology. (Slabs that shared a face would race:
    their result would depend on the threads' timing.)"""
    from isojax._jit import numba

    vol, surf = headsq_closed()
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.012)
    mc = isojax.marching_cubes(surf, refine=1, inside=surf.inside)
    out = []
    threads = numba.get_num_threads()
    try:
        for k in (1, 2):
            numba.set_num_threads(min(k, numba.config.NUMBA_NUM_THREADS))
            out.append(contract(mc.vertices, mc.faces, pd.points))
    finally:
        numba.set_num_threads(threads)
    (v1, f1, i1), (v2, f2, i2) = out
    assert np.array_equal(v1, v2) and np.array_equal(f1, f2) and i1 == i2
    assert i1["slab_share"] > 0.9 and i1["embedded"] and i1["unplaced"] == 0
    assert topology(f1, len(v1)) == isojax.surface_topology(vol, 500.5)
