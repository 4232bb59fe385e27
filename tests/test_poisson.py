"""Maximal Poisson-disk sampling: spacing, maximality, exactness of the batched dart thrower."""

import dataclasses
import math
from unittest import mock

import _oracles as O
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.spatial import cKDTree

import isojax
from isojax import _gapfill as GF
from isojax import _grid as _grid_module
from isojax import poisson as P
from isojax import sizing
from isojax._grid import GridPacking
from isojax._kdpack import TreePacking, greedy
from isojax._pipeline import box_bounds

P_MIN = 1e-4
# 2-D random sequential adsorption of disks saturates at coverage 0.547069 of
# disks of radius r/2 (Hinrichsen, Feder and Jossang 1986; Torquato et al. 2006)
THETA_JAMMING = 0.547069


def min_distance_ratio(pd):
    """Smallest |p - q| / max(r_p, r_q) over all pairs (brute-force O(n^2) for small sets)."""
    pts, rad = pd.points, pd.radii
    tree = cKDTree(pts)
    pairs = tree.query_pairs(2.0 * rad.max(), output_type="ndarray")
    if not pairs.size:
        return math.inf
    d = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
    return float(np.min(d / np.maximum(rad[pairs[:, 0]], rad[pairs[:, 1]])))


def sequential_reference(points, radii):
    """Plain sequential dart throwing: a dart is kept iff no earlier kept dart conflicts."""
    acc = []
    for i in range(points.shape[0]):
        ok = True
        for j in acc:
            lim = max(radii[i], radii[j])
            if np.sum((points[i] - points[j]) ** 2) < lim * lim * (1 + P._EPS):
                ok = False
                break
        if ok:
            acc.append(i)
    return np.array(acc, dtype=np.int64)


@pytest.fixture(scope="module")
def sphere_surf():
    return isojax.isosurface(isojax.examples.sphere(48), 0.0)


@pytest.fixture(scope="module")
def torus_surf():
    return isojax.isosurface(isojax.examples.torus(64), 0.0)


# ------------------------------------------------------------------ spacing and maximality


@pytest.mark.parametrize("r", [0.05, 0.02])
def test_uniform_spacing_and_coverage(sphere_surf, r):
    pd, info = isojax.poisson_disk(jax.random.key(1), sphere_surf, radius=r)
    r_w = r * sphere_surf.scale
    assert not cKDTree(pd.points).query_pairs(r_w)  # min distance >= r
    assert info.maximal and info.remaining == 0 and info.fragments[-1] == 0
    cov = isojax.coverage(jax.random.key(2), pd, sphere_surf, n=1_000_000)
    assert cov.points == 1_000_000
    assert cov.ratio <= 1.0 + 1e-6, cov
    assert 0.9 < cov.ratio  # a maximal set has holes of radius close to r
    assert cov.distance == pytest.approx(cov.ratio * r_w)
    # the counts add up to the darts (the paper's Table 1 columns)
    assert info.count == len(pd) == info.accepted
    assert info.proposals == info.out_of_cell + info.rejected + info.conflicts + info.accepted
    assert info.out_of_cell_fraction + info.rejected_fraction + info.conflict_fraction + (
        info.accepted_fraction
    ) == pytest.approx(1.0)
    # points lie on the surface: |p| = R up to the interpolant's error
    radius = np.linalg.norm(pd.points, axis=1)
    assert np.all(np.abs(radius - 0.4) < 2e-3)
    np.testing.assert_allclose(pd.radii, r_w)


def test_torus_maximal_points_on_surface(torus_surf):
    pd, info = isojax.poisson_disk(jax.random.key(3), torus_surf, radius=0.03)
    assert info.maximal
    assert min_distance_ratio(pd) >= 1.0
    assert isojax.coverage(jax.random.key(4), pd, torus_surf, n=200_000).ratio <= 1.0 + 1e-6
    x, y, z = pd.points.T
    tube = np.hypot(np.hypot(x, y) - 0.3, z)
    assert np.all(np.abs(tube - 0.1) < 3e-3)


def test_voxels_larger_than_r():
    """r below the voxel size: fragments start below the voxel level."""
    surf = isojax.isosurface(isojax.examples.sphere(12), 0.0)
    pd, info = isojax.poisson_disk(jax.random.key(5), surf, radius=0.03)
    assert info.maximal
    assert not cKDTree(pd.points).query_pairs(0.03 * surf.scale)
    assert isojax.coverage(jax.random.key(6), pd, surf, n=300_000).ratio <= 1.0 + 1e-6


def test_anisotropic_voxels_headsq_like():
    vol = isojax.examples.sphere(32)
    vals = vol.values[:, :, ::2]  # z spacing doubled
    aniso = isojax.Volume(vals, spacing=(1.0, 1.0, 2.0))
    surf = isojax.isosurface(aniso, 0.0)
    r = 0.04
    pd, info = isojax.poisson_disk(jax.random.key(7), surf, radius=r)
    assert info.maximal
    assert not cKDTree(pd.points).query_pairs(r * surf.scale)
    assert isojax.coverage(jax.random.key(8), pd, surf, n=300_000).ratio <= 1.0 + 1e-6


def test_open_surface_plane():
    surf = isojax.isosurface(isojax.examples.plane_cell(), 1.5)
    pd, info = isojax.poisson_disk(jax.random.key(9), surf, radius=0.1)
    assert info.maximal
    np.testing.assert_allclose(pd.points.sum(axis=1), 1.5, atol=1e-5)
    assert not cKDTree(pd.points).query_pairs(0.1 * surf.scale)
    assert isojax.coverage(jax.random.key(10), pd, surf, n=200_000).ratio <= 1.0 + 1e-6


def test_radius_larger_than_object(sphere_surf):
    pd, info = isojax.poisson_disk(jax.random.key(0), sphere_surf, radius=5.0)
    assert len(pd) == 1 and info.maximal
    assert isojax.coverage(jax.random.key(1), pd, sphere_surf, n=10_000).ratio <= 1.0


# ------------------------------------------------------------------ exactness


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 300),
    lam=st.sampled_from([1.0, 2.0, 5.0]),
    existing=st.integers(0, 40),
)
def test_batched_darts_equal_sequential(seed, n, lam, existing):
    """The batch resolver is exactly sequential dart throwing (vs a brute-force O(n^2) loop)."""
    rng = np.random.default_rng(seed)
    r = 0.08
    pts = rng.random((existing + n, 3)) * np.array([1.0, 1.0, 0.2])
    rad = r * (1.0 + (lam - 1.0) * rng.random(existing + n))
    ref = sequential_reference(pts, rad)
    pack = TreePacking(r, lam, P._EPS)
    pack.add(pts[:existing], rad[:existing])
    pack.add(pts[existing:], rad[existing:])
    np.testing.assert_array_equal(pack.points, pts[ref])
    np.testing.assert_array_equal(pack.radii, rad[ref])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 200), p=st.floats(0.0, 0.2))
def test_greedy_is_sequential_on_random_graphs(seed, n, p):
    rng = np.random.default_rng(seed)
    adj = np.triu(rng.random((n, n)) < p, 1)
    lo, hi = np.nonzero(adj)
    got = greedy(n, lo, hi)
    want = np.zeros(n, bool)
    for j in range(n):
        want[j] = not np.any(want[:j] & adj[:j, j])
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("r", [0.03, 0.012])
def test_saturation_density_matches_rsa(sphere_surf, r):
    """Counts of maximal sets on a sphere match 2-D RSA jamming; a non-maximal thrower fails.

    At r = 0.03 gap filling starts at depth 1 (a voxel's diagonal is 1.2 r); at 0.012
    (3.1 r) it starts at depth 2, after a split on the corner test alone
    (:func:`isojax.poisson._gap_fill`)."""
    area = float(isojax.integrate(jax.random.key(0), sphere_surf, 1 << 20).value)
    expect = THETA_JAMMING * area / (math.pi * (0.5 * r * sphere_surf.scale) ** 2)
    counts = np.array(
        [len(isojax.poisson_disk(jax.random.key(s), sphere_surf, radius=r)[0]) for s in range(12)]
    )
    # jammed RSA counts fluctuate far less than Poisson counts; curvature and
    # finite size move the mean by well under 1 % at R / r = 13
    assert abs(counts.mean() / expect - 1) < 0.01, (counts.mean(), expect)
    t = stats.ttest_1samp(counts, expect * 1.0)
    assert t.pvalue > P_MIN or abs(counts.mean() / expect - 1) < 0.004

    # negative control: initial darts only (the paper's "stop after many misses"
    # without gap filling) leaves holes: far fewer points, coverage > r
    r_w = r * sphere_surf.scale
    pts, _ = isojax.sample(jax.random.key(99), sphere_surf, int(3 * expect))
    pack = TreePacking(r_w, 1.0, P._EPS)
    pack.add(pts.astype(np.float64), np.full(pts.shape[0], r_w))
    assert len(pack.points) < 0.97 * expect
    bad = isojax.PoissonDisk(pack.points, pack.radii, r, 1.0, sphere_surf.scale)
    assert isojax.coverage(jax.random.key(3), bad, sphere_surf, n=200_000).ratio > 1.0


def test_deterministic_per_key(torus_surf):
    a, ia = isojax.poisson_disk(jax.random.key(11), torus_surf, radius=0.04)
    b, ib = isojax.poisson_disk(jax.random.key(11), torus_surf, radius=0.04)
    c, _ = isojax.poisson_disk(jax.random.key(12), torus_surf, radius=0.04)
    np.testing.assert_array_equal(a.points, b.points)
    assert ia.fragments == ib.fragments and ia.proposals == ib.proposals
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


# ------------------------------------------------------------------ fragments


def test_refine_matches_trilinear():
    rng = np.random.default_rng(0)
    vals = rng.normal(size=(5, 8))
    g = GF.grid27(vals)
    parent, child = np.repeat(np.arange(5), 8), np.tile(np.arange(8), 5)
    kids = GF.children(g, parent, child).reshape(5, 8, 8)
    lo = GF.window(g, np.minimum)
    np.testing.assert_array_equal(lo, kids.min(axis=2))
    for ch in range(8):
        off = GF.CORNERS[ch] * 0.5
        for k in range(8):
            t = off + 0.5 * GF.CORNERS[k]
            want = GF.trilinear(vals, np.broadcast_to(t, (5, 3)))
            np.testing.assert_allclose(kids[:, ch, k], want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n", [1, 3, 27, 1000, 196_613, (1 << 31) - 1])
def test_box_choice_is_lemires_exact_rule(n):
    """The box of a gap-filling lane is Lemire's multiply-and-reject choice, computed
    exactly: box = (word * n) >> 32, and the lane proposes iff the low word of the
    product is >= 2**32 mod n, which leaves every box exactly 2**32 // n words.
    Checked against Python's integers on random words and on the words at the edges
    of every box's range; control: dropping the rejection (the plain multiply-shift,
    biased by up to one word in 2**32 // n) disagrees on the edge words."""
    from isojax import _kernels as K

    rng = np.random.default_rng(n)
    edges = [-(-(s << 32) // n) + d for s in rng.integers(0, n, 64).tolist() for d in (-1, 0, 1)]
    words = np.concatenate([rng.integers(0, 1 << 32, 4096), [0, 1, (1 << 32) - 1], edges])
    words = words[(words >= 0) & (words < (1 << 32))].astype(np.uint32)
    t = K.lemire_threshold(n)
    _, box = K.box_rows(
        jnp.zeros((256, 8)), jnp.ones((256, 3)), jnp.int32(n),
        jnp.uint32(t), jnp.asarray(words), jnp.zeros(words.size), jnp.array([0.3, 0.6]),
        jnp.ones(3),
    )  # fmt: skip
    prod = words.astype(object) * n
    want = np.array([p >> 32 if (p & 0xFFFFFFFF) >= t else -1 for p in prod])
    np.testing.assert_array_equal(np.asarray(box), want)
    assert t == (1 << 32) % n and ((1 << 32) - t) % n == 0  # 2**32 - t words: n equal shares
    if t:  # control: without the rejection some lane would propose
        hi, _ = K.mul_wide(jnp.asarray(words), jnp.uint32(n))
        assert np.any((np.asarray(hi) != want) & (want < 0))


@pytest.mark.parametrize("scale", [(1.0, 1.0, 1.0), (1.0, 2.5, 0.4)])
def test_box_darts_are_uniform(scale):
    """Gap-filling darts (face proposals on equal boxes, no table) are uniform in area.

    27 sub-boxes of the Fig. 4 cell, stretched by ``scale``: chi-square of counts
    per sub-box against marching-cubes areas. Negative control on the stretched
    cell: the z chart's bound 3x too large (its points under-accepted) fails.
    """
    from isojax._streams import seeds_from_key

    corners = np.asarray(isojax.examples.FIG4_CORNERS, float)
    scale = np.asarray(scale)
    ref = O.reference_bin_areas(corners, 0.0, bins=3, scale=scale)
    idx = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    order = idx[:, 0] + 3 * (idx[:, 1] + 3 * idx[:, 2])  # the oracle's bin index
    t = (idx[:, None, :] + GF.CORNERS[None]) / 3.0
    vals = np.stack([O.trilinear(corners, *t[:, k].T) for k in range(8)], axis=1)
    fr = GF.Fragments(idx * scale / 3.0, np.tile(scale / 3.0, (27, 1)), vals, None, 0)
    seeds = seeds_from_key(jax.random.key(7))
    _, pts, reg, _ = GF.box_darts(
        fr, box_bounds(fr.size[0], "continuous"), "continuous", seeds, 0, 300_000
    )
    counts = np.bincount(order[reg], minlength=27)
    assert counts.sum() > 20_000
    local = (fr.org[reg] + pts) / scale
    np.testing.assert_allclose(O.trilinear(corners, *local.T), 0.0, atol=1e-4)
    assert O.chi_square_p(counts, ref) > P_MIN
    if not np.all(scale == 1):
        _, pts, reg, _ = GF.box_darts(fr, [1, 1, 3], "continuous", seeds, 0, 300_000)
        assert O.chi_square_p(np.bincount(order[reg], minlength=27), ref) < 1e-6


def _brute_covered(pts, r):
    """The one-disk covering test against every sample (the grid's arithmetic)."""

    def covered(org, size, nb=None):
        half = 0.5 * size * (1 + 1e-7)
        far = np.abs(pts[None, :, :] - (org + 0.5 * size)[:, None, :]) + half[:, None, :]
        d2 = np.einsum("fkj,fkj->fk", far, far)
        return np.any(d2 <= r * r * (1 - P._EPS), axis=1)

    return covered


def _grid(r, pts=None, lo=(0, 0, 0), hi=(1, 1, 1)):
    g = GridPacking(r, P._EPS, np.asarray(lo, float), np.asarray(hi, float))
    if pts is not None:
        g.add(pts)
    return g


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 400),
    existing=st.integers(0, 40),
    lattice=st.booleans(),
    lam=st.sampled_from([1.0, 2.0, 5.0, 8.0]),
    prefilter=st.booleans(),
    chunk=st.sampled_from([None, 1, 7, 64]),
)
def test_grid_darts_equal_sequential(seed, n, existing, lattice, lam, prefilter, chunk):
    """The background grid throws darts exactly as the brute-force sequential loop,
    uniform and under the adaptive rule (radii in [r, lam r], several classes).

    ``lattice``: darts on a lattice of spacing r, so that many pairs are at
    distance exactly r (kept: not a conflict) or r (1 +- 1e-12), across cell borders.
    ``prefilter``: the parallel drop of darts that existing samples reject runs on
    every batch (it runs from 4096 darts otherwise). ``chunk``: into an empty packing
    the first ``chunk`` darts go first, then the prefilter drops some of the rest.
    """
    rng = np.random.default_rng(seed)
    r = 0.08
    if lattice:
        ijk = rng.integers(0, 12, (existing + n, 3))
        jitter = rng.choice([0.0, 1e-12, -1e-12], size=(existing + n, 3))
        pts = ijk * r * (1 + jitter) * np.array([1.0, 1.0, 0.2])
        rad = r * rng.choice([1.0, 2.0, lam], size=existing + n) if lam > 1 else None
    else:
        pts = rng.random((existing + n, 3)) * np.array([1.0, 1.0, 0.2])
        rad = r * (1.0 + (lam - 1.0) * rng.random(existing + n)) if lam > 1 else None
    rad = np.full(existing + n, r) if rad is None else np.minimum(rad, lam * r)
    ref = sequential_reference(pts, rad)
    g = GridPacking(r, P._EPS, np.zeros(3), np.ones(3), lam)
    with mock.patch.object(_grid_module, "_PREFILTER", 1 if prefilter else 1 << 62):
        got = g.add(pts[:existing], rad[:existing], chunk)
        got += g.add(pts[existing:], rad[existing:], chunk)
    assert got == ref.size  # two batches, and a rehash
    np.testing.assert_array_equal(g.points, pts[ref])
    np.testing.assert_array_equal(g.radii, rad[ref])
    # control: the order matters (a resolver that reorders darts would fail)
    if ref.size < pts.shape[0] - 10:
        assert not np.array_equal(_grid(r, pts[::-1]).points, pts[ref])


def test_grid_adaptive_covering_equals_brute_force():
    """The adaptive covering rule (farthest corner within max(r_q, rlo)) on the grid
    equals the test against every sample, and the k-d tree path's, in the prune and
    in the split; control: the uniform rule (r_q ignored) drops fewer boxes."""
    rng = np.random.default_rng(5)
    r, lam = 0.02, 8.0
    pts = rng.random((4000, 3))
    rad = np.minimum(r * 2.0 ** rng.uniform(0, 3.2, 4000), lam * r)
    g = GridPacking(r, P._EPS, np.zeros(3), np.ones(3), lam)
    g.add(pts, rad)
    org = rng.random((3000, 3))
    size = np.full((3000, 3), 0.01) * rng.uniform(0.5, 3.0, (3000, 1))
    frad = r * (1 + (lam - 1) * rng.random((3000, 8)))
    fr = GF.Fragments(org, size, rng.normal(size=(3000, 8)), frad, 2)
    half = 0.5 * size * (1 + 1e-7)
    far = np.abs(g.points[None] - (org + 0.5 * size)[:, None]) + half[:, None]
    lim = np.maximum(g.radii[None, :], fr.rlo()[:, None])
    brute = np.any(np.sum(far**2, axis=2) <= lim**2 * (1 - P._EPS), axis=1)
    assert 0.05 < brute.mean() < 0.95
    kept = g.prune(fr)
    np.testing.assert_array_equal(kept.org, org[~brute])
    trees = TreePacking(r, lam, P._EPS)
    trees.points, trees.radii = g.points, g.radii
    np.testing.assert_array_equal(trees.covered_all(org, size, fr.rlo()), brute)
    uniform = np.any(np.sum(far**2, axis=2) <= fr.rlo()[:, None] ** 2 * (1 - P._EPS), axis=1)
    assert uniform.sum() < brute.sum()
    # the compiled split of adaptive fragments (children's radii interpolated like
    # their values) equals the numpy split followed by the k-d tree covering test
    want = GF.split(kept)
    want = want.take(~trees.covered_all(want.org, want.size, want.rlo()))
    got = g.split(kept)
    assert 100 < got.n < GF.split(kept).n
    for a, b in zip(
        (want.vals, want.rad, want.org, want.size),
        (got.vals, got.rad, got.org, got.size),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("b, adaptive", [(2, True), (4, True), (8, True), (2, False)])
def test_block_prune_equals_voxel_prune(b, adaptive):
    """The voxel prune by blocks (a block one disk covers drops all its voxels) leaves
    exactly the voxels that the voxel-by-voxel prune leaves, adaptive or uniform (then
    with the same sample lists), on a grid of voxels of a thin shell (blocks partly
    filled, some covered, some not; uniform: blocks of half-diagonal below r, as
    :func:`isojax.poisson._prune_voxels` makes them). Control: blocks whose boxes are
    shrunk by a quarter drop voxels that no disk covers."""
    rng = np.random.default_rng(b)
    r, lam, h = 0.02, 8.0 if adaptive else 1.0, 0.01
    ijk = np.stack(np.meshgrid(*[np.arange(40)] * 3, indexing="ij"), -1).reshape(-1, 3)
    c = (ijk + 0.5) * h - 0.2
    shell = np.abs(np.linalg.norm(c, axis=1) - 0.15) < 0.01
    org = ijk[shell] * h + 0.1  # away from the grid's origin
    size = np.full(org.shape, h)
    frad = r * 2.0 ** rng.uniform(0, 3, (org.shape[0], 8)) if adaptive else None
    fr = GF.Fragments(org, size, rng.normal(size=(org.shape[0], 8)), frad, 0)
    npts = 300 if adaptive else 1500
    pts = org[rng.choice(org.shape[0], npts, replace=False)] + h * rng.random((npts, 3))
    g = GridPacking(r, P._EPS, np.zeros(3), np.ones(3), lam)
    g.add(pts, np.minimum(r * 2.0 ** rng.uniform(0, 3.2, npts), lam * r) if adaptive else None)
    want = g.prune(fr)
    blocks = _grid_module.voxel_blocks(org, size, b)
    perm, starts, lo, hi = blocks
    assert np.array_equal(np.sort(perm), np.arange(org.shape[0]))
    assert np.all(org[perm] >= np.repeat(lo, np.diff(starts), axis=0))
    assert np.all(org[perm] + h <= np.repeat(hi, np.diff(starts), axis=0))
    if adaptive:
        covered = _grid_module._covered_blocks(
            *blocks, org, size, frad, r, *g._state(), g._rad, g.origin, g.inv, g.upper, g.eps
        )
        assert 0.1 < covered.mean() < 0.9
    got = g.prune_blocks(fr, blocks)
    assert 0.1 * fr.n < want.n < 0.9 * fr.n
    pairs = (got.org, got.vals, got.rad), (want.org, want.vals, want.rad)
    if not adaptive:  # the children's covering tests use the lists, read to the first -1 or -2
        ends = [np.where(np.cumsum(x < 0, axis=1) - (x < 0) > 0, -1, x) for x in (got.nb, want.nb)]
        assert (ends[1] >= 0).sum() > want.n
        pairs = (*pairs[0], ends[0]), (*pairs[1], ends[1])
    for a, w in zip(*pairs, strict=True):
        np.testing.assert_array_equal(a, w)
    mid, half = 0.5 * (lo + hi), 0.375 * (hi - lo)
    shrunk = g.prune_blocks(fr, (perm, starts, mid - half, mid + half))
    assert shrunk.n < want.n


def test_block_prune_leaves_the_same_sampling(monkeypatch):
    """On a surface of more than 65 k voxels adaptive sampling prunes the voxels by
    blocks first, and gives for a key exactly the set it gives voxel by voxel;
    the set is maximal under the paper's rule. The same for uniform sampling."""
    vol = isojax.examples.torus(224)
    surf = isojax.isosurface(vol, 0.0)
    assert int(np.asarray(surf.valid).sum()) >= P._BLOCK_VOXELS
    field = isojax.curvature_radius(vol, surf, 0.01, 8.0)
    calls = []
    real = GridPacking.prune_blocks

    def spy(self, fr, blocks):
        calls.append(blocks[1].size - 1)
        return real(self, fr, blocks)

    monkeypatch.setattr(GridPacking, "prune_blocks", spy)
    pd, info = isojax.poisson_disk(jax.random.key(8), surf, 0.01, adaptive=field, lam=8.0)
    assert calls and calls[0] < surf.num_cells  # blocks were tested
    monkeypatch.setattr(P, "_BLOCK_VOXELS", 1 << 62)
    again, _ = isojax.poisson_disk(jax.random.key(8), surf, 0.01, adaptive=field, lam=8.0)
    assert len(calls) == 1
    np.testing.assert_array_equal(pd.points, again.points)
    assert info.maximal and min_distance_ratio(pd) >= 1.0
    assert isojax.coverage(jax.random.key(9), pd, surf, n=200_000).ratio <= 1.0
    # uniform, at a radius of at least 2 voxel diagonals (blocks of 2^3 voxels)
    monkeypatch.undo()
    monkeypatch.setattr(GridPacking, "prune_blocks", spy)
    pd, info = isojax.poisson_disk(jax.random.key(8), surf, 0.02)
    assert len(calls) == 2 and calls[1] < surf.num_cells
    monkeypatch.setattr(P, "_BLOCK_VOXELS", 1 << 62)
    again, _ = isojax.poisson_disk(jax.random.key(8), surf, 0.02)
    assert len(calls) == 2
    np.testing.assert_array_equal(pd.points, again.points)
    assert info.maximal and min_distance_ratio(pd) >= 1.0


def test_compiled_radii_equal_numpy_trilinear():
    """The compiled radius lookup equals numpy's trilinear interpolation, clipped, for
    world points (box origins subtracted) and box-local ones, points outside their
    box included (clamped to it)."""
    rng = np.random.default_rng(0)
    corners = rng.uniform(0.5, 3.0, (50, 8))
    org, size = rng.normal(size=(50, 3)), rng.uniform(0.1, 2.0, (50, 3))
    rows = rng.integers(0, 50, 2000)
    t = rng.uniform(-0.2, 1.2, (2000, 3))
    local = t * size[rows]
    want = np.clip(GF.trilinear(corners[rows], t), 1.0, 2.5)
    got = _grid_module.radii_at(corners, rows, org, size, org[rows] + local, 1.0, 2.5)
    np.testing.assert_allclose(got, want, rtol=1e-14)
    np.testing.assert_array_equal(
        _grid_module.radii_at(corners, rows, None, size, local, 1.0, 2.5),
        np.clip(GF.trilinear(corners[rows], local / size[rows]), 1.0, 2.5),
    )
    assert np.any(got == 1.0) and np.any(got == 2.5) and np.any((got > 1.0) & (got < 2.5))


def test_kdtree_fallback_is_maximal(sphere_surf, monkeypatch):
    """A box too large for the grid's keys falls back to k-d trees: still maximal,
    with minimum distance r, and the same RSA density (within 3 %) as the grid."""
    r = 0.05
    grid_pd, _ = isojax.poisson_disk(jax.random.key(4), sphere_surf, radius=r)
    monkeypatch.setattr(GridPacking, "fits", staticmethod(lambda *a: False))
    pd, info = isojax.poisson_disk(jax.random.key(4), sphere_surf, radius=r)
    assert info.maximal and abs(len(pd) / len(grid_pd) - 1) < 0.03
    assert min_distance_ratio(pd) >= 1.0
    assert isojax.coverage(jax.random.key(5), pd, sphere_surf, n=100_000).ratio <= 1.0


def test_grid_fixed_points_and_box_limits():
    """Fixed samples (a neighbouring chunk's) are kept as given, and darts respect them."""
    rng = np.random.default_rng(3)
    r = 0.05
    fixed = rng.random((50, 3))  # they may conflict among themselves: kept as given
    darts = rng.random((500, 3))
    g = _grid(r)
    g.points = fixed
    g.add(darts)
    kept = list(fixed)
    for p in darts:  # sequential throwing with the fixed samples already in place
        if not np.any(np.sum((np.asarray(kept) - p) ** 2, axis=1) < r * r * (1 + P._EPS)):
            kept.append(p)
    np.testing.assert_array_equal(g.points, np.asarray(kept))
    assert GridPacking.fits(r, [0, 0, 0], [1, 1, 1])
    assert not GridPacking.fits(1e-7, [0, 0, 0], [1, 1, 1])  # 20-bit cell indices
    assert not GridPacking.fits(r, [0, 0, 0], [1, 1, 1], lam=200.0)  # 3-bit classes
    with pytest.raises(ValueError, match="too large"):
        GridPacking(1e-7, P._EPS, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="radius r"):
        g.radii = np.full(len(g.points), 2 * r)


@pytest.mark.parametrize("box", [0.004, 0.03, 0.06])
def test_grid_prune_and_split_equal_brute_force(box):
    """The grid's covering tests decide as the test against every sample, plus
    pairs of disks.

    Boxes from far below r to about r (lists overflow at the largest size, and
    the children then search the grid). Every box one disk covers is dropped;
    the others are dropped only where two listed disks cover them together
    (:func:`isojax._grid._pair_covers`), and each such box is checked against
    every sample at 4096 points of it and its corners. The split equals the numpy
    split with the brute-force covering test, less children a pair covers
    (checked the same way). Controls: a test against the nearest sample only (the
    shortcut of the k-d tree code before the grid) keeps boxes that the grid
    drops, and the pair test drops boxes that no single disk covers.
    """
    rng = np.random.default_rng(4)
    r = 0.1
    g = _grid(r, rng.random((3000, 3)))  # a dense 3-D packing: some lists overflow
    org = rng.random((4000, 3))
    size = np.full((4000, 3), box) * rng.uniform(0.5, 1.5, 3)
    vals = rng.normal(size=(4000, 8)) - 0.3
    fr = GF.Fragments(org, size, vals, None, 3)
    brute = _brute_covered(g.points, r)
    pruned = g.prune(fr)
    keep = ~brute(org, size)
    assert 0 < keep.sum() < keep.size
    got = np.zeros(4000, bool)  # kept by the grid
    at = {tuple(o): i for i, o in enumerate(org.tolist())}
    got[[at[tuple(o)] for o in pruned.org.tolist()]] = True
    assert not np.any(got & ~keep)  # everything one disk covers is dropped
    by_pair = keep & ~got
    _assert_union_covers(g.points, r, org[by_pair], size[by_pair], rng)
    assert by_pair.any()  # control: pairs drop boxes that no single disk covers
    for a, b in ((pruned.size, size[got]), (pruned.vals, vals[got])):
        np.testing.assert_array_equal(a, b)
    want = GF.split(GF.Fragments(org[got], size[got], vals[got], None, 3), brute)
    kids = g.split(pruned)
    assert want.n > 100
    if box == 0.06:
        assert np.any(pruned.nb[:, 0] == -2)
    at = {tuple(o): i for i, o in enumerate(want.org.tolist())}
    idx = np.array([at[tuple(o)] for o in kids.org.tolist()], np.int64)
    assert np.all(np.diff(idx) > 0)  # a subsequence of the reference, in order
    for a, b in ((kids.vals, want.vals[idx]), (kids.size, want.size[idx])):
        np.testing.assert_array_equal(a, b)
    gone = np.setdiff1d(np.arange(want.n), idx)
    _assert_union_covers(g.points, r, want.org[gone], want.size[gone], rng)
    if box == 0.03:  # tiny boxes: the nearest sample decides; large: none covers
        nearest = g.points[cKDTree(g.points).query(org + 0.5 * size, k=1)[1]]
        far = np.abs(nearest - (org + 0.5 * size)) + 0.5 * size * (1 + 1e-7)
        near_covered = np.sum(far * far, axis=1) <= r * r * (1 - P._EPS)
        assert np.sum(~near_covered) > keep.sum()


def test_pair_cover_is_exact():
    """Two disks cover a box iff the two pieces the bisector cuts off lie in their
    own disks (their vertices do): never a box with a point outside the union
    (brute force at 4000 points, over 3000 random boxes and pairs); the corners
    alone are not enough (control: a box whose corners are covered but not its
    middle), and a box only the two together cover is found."""
    from isojax._grid import _pair_covers

    rng = np.random.default_rng(11)
    lim = 1.0 - P._EPS
    found = 0
    for _ in range(3000):
        pts = rng.normal(size=(2, 3)) * 0.7
        c, h = rng.normal(size=3) * 0.3, rng.uniform(0.05, 0.6, 3)
        if _pair_covers(pts, 0, 1, *c, *h, lim):
            found += 1
            x = c + h * rng.uniform(-1, 1, (4000, 3))
            d2 = np.minimum(((x - pts[0]) ** 2).sum(1), ((x - pts[1]) ** 2).sum(1))
            assert d2.max() <= lim
    assert found > 50
    h = (1.0, 0.1, 0.1)
    ends = np.array([[-0.9, 0.0, 0.0], [0.9, 0.0, 0.0]])
    assert not _pair_covers(ends, 0, 1, 0.0, 0.0, 0.0, *h, 0.3**2)  # gap at x = 0
    assert _pair_covers(ends / 1.8, 0, 1, 0.0, 0.0, 0.0, *h, 0.8**2)  # disks at +-0.5, r 0.8
    assert not _pair_covers(ends / 1.8, 0, 1, 0.0, 0.0, 0.0, *h, 0.5**2)  # r 0.5: corners out


def _assert_union_covers(pts, r, org, size, rng, m=4096):
    """Every box (org, size) lies in the union of the disks: its corners and ``m``
    uniform points of it are each within r of a sample (brute force)."""
    tree = cKDTree(pts)
    for o, h in zip(org, size, strict=True):
        x = np.concatenate([o + h * GF.CORNERS, o + h * rng.random((m, 3))])
        d, _ = tree.query(x, k=1)
        assert d.max() <= r, (o, h, d.max())


@pytest.mark.parametrize("grid", [True, False], ids=["grid", "kdtree"])
def test_covered_boxes_are_covered(grid):
    """Every point of a box declared covered is within r of some sample (the grid,
    and the k-d tree fallback with the same rule)."""
    rng = np.random.default_rng(1)
    r = 0.1
    pack = _grid(r) if grid else TreePacking(r, 1.0, P._EPS)
    pack.add(rng.random((400, 3)), np.full(400, r))
    org = rng.random((3000, 3))
    size = rng.random((3000, 3)) * 0.06
    if grid:
        left = pack.prune(GF.Fragments(org, size, np.zeros((3000, 8)), None, 0)).org
        cov = ~(org[:, None, :] == left[None, :, :]).all(axis=2).any(axis=1)
    else:
        cov = pack.covered_all(org, size, np.full(3000, r))
    assert cov.any() and not cov.all()
    tree = cKDTree(pack.points)
    for i in np.flatnonzero(cov)[:300]:
        x = org[i] + size[i] * rng.random((200, 3))
        corners = org[i] + size[i] * GF.CORNERS
        assert np.max(tree.query(x)[0]) <= r
        assert np.max(tree.query(corners)[0]) <= r


# ------------------------------------------------------------------ adaptive


def test_adaptive_function_rule_and_coverage(torus_surf):
    def radius(p):
        return 0.02 + 0.06 * (p[:, 0] + 0.5)

    pd, info = isojax.poisson_disk(
        jax.random.key(13), torus_surf, radius=0.02, adaptive=radius, lam=4.0
    )
    s = torus_surf.scale
    assert info.maximal and pd.adaptive
    assert pd.radii.min() >= 0.02 * s * (1 - 1e-12) and pd.radii.max() <= 0.08 * s * (1 + 1e-12)
    want = np.clip(0.02 + 0.06 * (pd.points[:, 0] + 0.5), 0.02, 0.08) * s
    np.testing.assert_allclose(pd.radii, want, rtol=0.05)  # trilinear on the grid
    assert min_distance_ratio(pd) >= 1.0  # the paper's rule max(r_p, r_q)
    cov = isojax.coverage(jax.random.key(14), pd, torus_surf, n=300_000)
    assert cov.ratio <= 1.0 + 1e-6
    # radii vary: more points per area where r is small
    left = np.sum(pd.points[:, 0] < -0.2)
    right = np.sum(pd.points[:, 0] > 0.2)
    assert left > 2 * right


def test_adaptive_coverage_finds_a_far_large_disk(sphere_surf):
    """``coverage`` under the adaptive rule is exact where its nearest-sample bound
    exceeds 1: one large disk at the centre covers the whole sphere, behind 80
    nearer medium disks that cover nothing (and 200 tiny far ones). Control: the
    16 nearest samples alone would report the sphere uncovered."""
    s = sphere_surf.scale
    x = np.asarray(isojax.sample(jax.random.key(3), sphere_surf, 20_000)[0], np.float64)
    c = x.mean(axis=0)
    rs = float(np.linalg.norm(x - c, axis=1).mean())
    rng = np.random.default_rng(0)
    u = rng.normal(size=(80, 3))
    medium = c + 0.5 * rs * u / np.linalg.norm(u, axis=1, keepdims=True)
    far = c + 10 * rs + rng.random((200, 3))
    pts = np.concatenate([[c], medium, far])
    radii = np.concatenate([[1.5 * rs], np.full(80, 0.1 * rs), np.full(200, 1e-3 * rs)])
    field = np.full((sphere_surf.num_cells, 8), 1e-3 * rs)
    pd = isojax.PoissonDisk(pts, radii, 1e-3 * rs / s, 1500.0, s, field)
    cov = isojax.coverage(jax.random.key(4), pd, sphere_surf, n=20_000)
    assert 0.6 < cov.ratio < 0.7  # |x - c| / (1.5 rs)
    from scipy.spatial import cKDTree

    dk, jk = cKDTree(pts).query(x, k=16)
    assert np.max(np.min(dk / np.maximum(1e-3 * rs, radii[jk]), axis=1)) > 1
    # without the large disk the sphere is not covered: the ratio reported is the
    # exact one at the worst test point (every sample tried)
    pd = isojax.PoissonDisk(pts[1:], radii[1:], 1e-3 * rs / s, 1500.0, s, field)
    cov = isojax.coverage(jax.random.key(4), pd, sphere_surf, n=20_000)
    exact = np.min(np.linalg.norm(pts[1:] - cov.worst, axis=1) / np.maximum(1e-3 * rs, radii[1:]))
    assert cov.ratio > 1 and np.isclose(cov.ratio, exact, rtol=1e-12)


def test_vertex_curvature_of_sphere():
    """Level sets of a sphere distance field through a vertex p are spheres of radius |p|."""
    vol = isojax.examples.sphere(48)
    surf = isojax.isosurface(vol, 0.0)
    kappa, ok, inv, _ = sizing._vertex_curvature(vol, surf)
    org = np.asarray(surf.origin, np.float64)
    size = np.asarray(surf.size, np.float64)
    corner = (org[:, None, :] + size[:, None, :] * GF.CORNERS[None]).reshape(-1, 3)
    dist = np.linalg.norm(corner, axis=1)
    np.testing.assert_allclose(kappa[inv], 1.0 / dist, rtol=0.02)
    assert ok.all()


def _curvature_numpy(values, lin, sp):
    """The curvature formula in plain numpy (central differences clamped at the border,
    eigenvalues of P H P / |g| by LAPACK): the compiled kernel's oracle."""
    shape = np.array(values.shape)
    p = np.stack(np.unravel_index(lin, values.shape), axis=1)

    def at(d):
        q = np.clip(p + np.asarray(d), 0, shape - 1)
        return values[q[:, 0], q[:, 1], q[:, 2]].astype(np.float64)

    f0, e = at((0, 0, 0)), np.eye(3, dtype=np.int64)
    g = np.stack([(at(e[a]) - at(-e[a])) / (2 * sp[a]) for a in range(3)], axis=1)
    h = np.empty((p.shape[0], 3, 3))
    for a in range(3):
        h[:, a, a] = (at(e[a]) - 2 * f0 + at(-e[a])) / sp[a] ** 2
        for b in range(a + 1, 3):
            v = at(e[a] + e[b]) - at(e[a] - e[b]) - at(e[b] - e[a]) + at(-e[a] - e[b])
            h[:, a, b] = h[:, b, a] = v / (4 * sp[a] * sp[b])
    gn = np.linalg.norm(g, axis=1)
    n = g / np.where(gn > 0, gn, 1.0)[:, None]
    proj = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    eig = np.abs(np.linalg.eigvalsh(proj @ h @ proj)).max(axis=1)
    return np.where(gn > 0, eig / np.where(gn > 0, gn, 1.0), 0.0), gn > 0


def test_vertex_curvature_compiled_equals_numpy(tmp_path):
    """The compiled curvature kernel equals the numpy formula (LAPACK eigenvalues) on a
    CT-like integer volume with anisotropic spacing and a surface at the border, for every
    layout a volume comes in: big-endian, Fortran order, a memmap, a strided view.
    Negative control: reflecting instead of clamping at the border differs there."""
    rng = np.random.default_rng(3)
    f = ndi.gaussian_filter(rng.normal(size=(20, 18, 16)), 2.0)
    ct = np.round(1000 * f / f.std()).astype(np.int16)
    sp = (0.7, 1.1, 2.5)
    mm = np.lib.format.open_memmap(tmp_path / "v.npy", mode="w+", dtype=ct.dtype, shape=ct.shape)
    mm[:] = ct
    layouts = [ct, ct.astype(">i2"), np.asfortranarray(ct), mm]
    want = None
    for values in layouts:
        vol = isojax.Volume(values, spacing=sp)
        surf = isojax.isosurface(vol, 100.5)
        kappa, ok, _, lin = sizing._vertex_curvature(vol, surf)
        if want is None:
            want, want_ok = _curvature_numpy(ct, lin, np.asarray(sp))
            ijk = np.stack(np.unravel_index(lin, ct.shape), 1)
            border = np.any((ijk == 0) | (ijk == np.array(ct.shape) - 1), axis=1)
            assert border.any()  # the clamp is exercised
        np.testing.assert_allclose(kappa, want, rtol=1e-9, atol=1e-12)
        assert np.array_equal(ok, want_ok)
    wide = np.zeros((20, 36, 16), np.int16)
    wide[:, ::2] = ct
    vol = isojax.Volume(wide[:, ::2], spacing=sp)  # a strided view
    kappa = sizing._vertex_curvature(vol, isojax.isosurface(vol, 100.5))[0]
    np.testing.assert_allclose(kappa, want, rtol=1e-9, atol=1e-12)
    # negative control: reflecting instead of clamping at the border changes only there
    pad = np.pad(ct, 1, mode="reflect")
    lin_pad = np.ravel_multi_index(tuple(np.stack(np.unravel_index(lin, ct.shape)) + 1), pad.shape)
    other = _curvature_numpy(pad, lin_pad, np.asarray(sp))[0]
    assert np.allclose(other[~border], want[~border])
    assert not np.allclose(other[border], want[border], rtol=1e-9, atol=1e-12)


def test_curvature_radius_field():
    vol = isojax.examples.torus(48)
    surf = isojax.isosurface(vol, 0.0)
    field = isojax.curvature_radius(vol, surf, 0.01, 8.0)
    assert field.shape == (surf.num_cells, 8)
    assert field.min() >= 0.01 and field.max() <= 0.08
    # an ellipsoid: max principal curvature a/c^2 = 10 at the x tips, b/c^2 ~ 1.2 at
    # the z poles; radius ~ 1/kappa, so the poles get radii several times the tips'
    g = np.mgrid[-1:1:40j, -1:1:40j, -1:1:40j] / np.array([0.9, 0.5, 0.3])[:, None, None, None]
    ell = isojax.Volume(np.sqrt((g**2).sum(0)) - 1.0)
    es = isojax.isosurface(ell, 0.0)
    f = isojax.curvature_radius(ell, es, 0.01, 8.0)
    pd, info = isojax.poisson_disk(jax.random.key(15), es, radius=0.01, adaptive=f, lam=8.0)
    assert info.maximal and min_distance_ratio(pd) >= 1.0
    u = pd.points / np.abs(pd.points).max(axis=0)
    tips = pd.radii[np.abs(u[:, 0]) > 0.95]
    poles = pd.radii[np.abs(u[:, 2]) > 0.95]
    assert tips.size and poles.size
    assert poles.mean() > 3 * tips.mean()
    assert isojax.coverage(jax.random.key(16), pd, es, n=200_000).ratio <= 1.0 + 1e-6


def test_curvature_radius_grade():
    """A graded field is the largest one below the raw field that grows at most ``grade``
    per unit between neighbouring grid vertices (checked against a brute-force relaxation
    on the unique corners) and leaves a field that already satisfies it unchanged."""
    vol = isojax.examples.torus(32)
    surf = isojax.isosurface(vol, 0.0)
    raw = isojax.curvature_radius(vol, surf, 0.01, 8.0, quantile=0.3)
    g = isojax.curvature_radius(vol, surf, 0.01, 8.0, quantile=0.3, grade=0.01)
    assert np.all(g <= raw + 1e-15) and np.any(g < raw - 1e-6)
    org = np.asarray(surf.origin, np.float64)[np.asarray(surf.valid)]
    size = np.asarray(surf.size, np.float64)[np.asarray(surf.valid)]
    x = ((org[:, None, :] + size[:, None, :] * GF.CORNERS[None]) / vol.scale).reshape(-1, 3)
    key = np.round((x - x.min(axis=0)) / (size[0, 0] / vol.scale)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    xs, rs, rr = x[first], g.reshape(-1)[first], raw.reshape(-1)[first]
    assert np.allclose(g.reshape(-1), rs[inv.reshape(-1)])  # one value per grid vertex
    h = size[0, 0] / vol.scale
    from scipy.spatial import cKDTree

    pairs = cKDTree(xs).query_pairs(np.sqrt(3) * h * 1.001, output_type="ndarray")
    d = np.linalg.norm(xs[pairs[:, 0]] - xs[pairs[:, 1]], axis=1)
    assert np.all(np.abs(rs[pairs[:, 0]] - rs[pairs[:, 1]]) <= 0.01 * d * (1 + 1e-6))
    # brute force: Bellman-Ford from the raw values over the same pairs
    want = rr.copy()
    for _ in range(10_000):
        new = want.copy()
        np.minimum.at(new, pairs[:, 0], want[pairs[:, 1]] + 0.01 * d)
        np.minimum.at(new, pairs[:, 1], want[pairs[:, 0]] + 0.01 * d)
        if np.array_equal(new, want):
            break
        want = new
    np.testing.assert_allclose(rs, want, rtol=1e-6)
    again = isojax.curvature_radius(vol, surf, 0.01, 8.0, quantile=0.3, grade=1e6)
    np.testing.assert_array_equal(again, raw)
    with pytest.raises(ValueError, match="grade"):
        isojax.curvature_radius(vol, surf, 0.01, 8.0, grade=0.0)


# ------------------------------------------------------------------ count mode


def test_count_mode_within_one_percent(torus_surf):
    pd, info = isojax.poisson_disk(jax.random.key(16), torus_surf, count=1500)
    assert abs(len(pd) - 1500) <= 15
    assert info.maximal
    assert not cKDTree(pd.points).query_pairs(info.radius * torus_surf.scale)
    assert pd.radius == info.radius


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize("r", [0.0, -0.1, float("nan"), float("inf")])
def test_bad_radius(sphere_surf, r):
    with pytest.raises(ValueError, match="radius"):
        isojax.poisson_disk(jax.random.key(0), sphere_surf, radius=r)


def test_bad_arguments(sphere_surf):
    k = jax.random.key(0)
    with pytest.raises(TypeError, match="radius"):
        isojax.poisson_disk(k, sphere_surf, radius="big")
    with pytest.raises(TypeError, match="exactly one"):
        isojax.poisson_disk(k, sphere_surf)
    with pytest.raises(TypeError, match="exactly one"):
        isojax.poisson_disk(k, sphere_surf, radius=0.1, count=10)
    with pytest.raises(ValueError, match="count"):
        isojax.poisson_disk(k, sphere_surf, count=0)
    with pytest.raises(ValueError, match="lam"):
        isojax.poisson_disk(
            k, sphere_surf, radius=0.1, adaptive=lambda p: p[:, 0] * 0 + 0.1, lam=0.5
        )
    with pytest.raises(TypeError, match="curvature_radius"):
        isojax.poisson_disk(k, sphere_surf, radius=0.1, adaptive=True)
    with pytest.raises(ValueError, match="NaN"):
        isojax.poisson_disk(k, sphere_surf, radius=0.1, adaptive=lambda p: p[:, 0] * np.nan)
    with pytest.raises(ValueError, match="shape"):
        isojax.poisson_disk(k, sphere_surf, radius=0.1, adaptive=np.ones((3, 8)))
    with pytest.raises(ValueError, match="one radius per point"):
        isojax.poisson_disk(k, sphere_surf, radius=0.1, adaptive=lambda p: np.ones(3))
    with pytest.raises(TypeError, match="key"):
        isojax.poisson_disk(0, sphere_surf, radius=0.1)
    with pytest.raises(TypeError, match="PoissonDisk"):
        isojax.coverage(k, np.zeros((3, 3)), sphere_surf)
    size = np.asarray(sphere_surf.size).copy()
    size[0] *= 2
    odd = dataclasses.replace(sphere_surf, size=jax.numpy.asarray(size))
    with pytest.raises(ValueError, match="one size"):
        isojax.poisson_disk(k, odd, radius=0.1)


def test_radius_too_small_refused_up_front(sphere_surf):
    with pytest.raises(ValueError, match=r"about .* points .* GiB"):
        isojax.poisson_disk(jax.random.key(0), sphere_surf, radius=1e-6)


def test_empty_surface():
    surf = isojax.isosurface(isojax.examples.sphere(16), 10.0)
    with pytest.raises(isojax.EmptySurfaceError):
        isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)


# ------------------------------------------------------------------ random volumes


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), r=st.floats(0.04, 0.3))
def test_random_volumes(seed, r):
    rng = np.random.default_rng(seed)
    vol = isojax.Volume(rng.normal(size=(6, 6, 6)))
    surf = isojax.isosurface(vol, float(rng.normal(scale=0.3)))
    if surf.is_empty:
        return
    pd, info = isojax.poisson_disk(jax.random.key(seed), surf, radius=r)
    assert info.maximal
    assert not cKDTree(pd.points).query_pairs(r * surf.scale)
    assert isojax.coverage(jax.random.key(1), pd, surf, n=100_000).ratio <= 1.0 + 1e-6
