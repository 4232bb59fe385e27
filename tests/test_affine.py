"""Scanner orientation (issue 16): results follow the scan's affine exactly.

The sampler works axis-aligned; every output is mapped through the rotation or
flips (an isometry). The reference is nibabel's ``apply_affine`` of the same
voxel-index points: sampling the oriented volume and its ``aligned()`` copy with
one key gives the same points up to that map.
"""

from __future__ import annotations

import jax
import nibabel as nib
import nrrd
import numpy as np
import pytest
from _oracles import bin_index, chi_square_p, reference_bin_areas
from nibabel.affines import apply_affine
from scipy.spatial.transform import Rotation

import isojax
from isojax.examples import fig4_cube

KEY = jax.random.key(7)
SPACING = np.array([0.9, 1.2, 1.5])
ORIGIN = np.array([10.0, -20.0, 5.0])


def _blob(n=20):
    """An off-centre ellipsoid distance-like field: no symmetry hides a wrong map."""
    g = np.arange(n, dtype=np.float64)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    return (
        np.sqrt(((x - 8.5) / 6) ** 2 + ((y - 10.2) / 5) ** 2 + ((z - 9.3) / 7) ** 2) - 1.0
    ).astype(np.float32)


DIRECTIONS = {
    "flips": np.diag([-1.0, -1.0, 1.0]),
    "one flip": np.diag([1.0, 1.0, -1.0]),
    "permutation": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    "rotation": Rotation.from_euler("zyx", [30, -20, 65], degrees=True).as_matrix(),
    "rotation+flip": Rotation.from_euler("xz", [40, 10], degrees=True).as_matrix()
    @ np.diag([1.0, -1.0, 1.0]),
}


def affine_of(direction):
    a = np.eye(4)
    a[:3, :3] = direction * SPACING
    a[:3, 3] = ORIGIN
    return a


def to_index(vol_aligned, pts):
    """Aligned-frame points to voxel-index coordinates (continuous)."""
    return (np.asarray(pts, np.float64) - vol_aligned.origin) / vol_aligned.spacing


def load_nifti(tmp_path, values, affine):
    path = tmp_path / "v.nii.gz"
    nib.save(nib.Nifti1Image(values, affine), path)
    return isojax.load(path)


def load_nrrd(tmp_path, values, affine):
    path = tmp_path / "v.nrrd"
    header = {
        "space": "left-posterior-superior",
        "space directions": affine[:3, :3].T,  # one row per axis
        "space origin": affine[:3, 3],
    }
    nrrd.write(str(path), values, header)
    return isojax.load(path)


@pytest.mark.parametrize("name", sorted(DIRECTIONS))
@pytest.mark.parametrize("loader", [load_nifti, load_nrrd])
def test_outputs_equal_apply_affine(tmp_path, name, loader):
    affine = affine_of(DIRECTIONS[name])
    vol = loader(tmp_path, _blob(), affine)
    np.testing.assert_allclose(vol.affine, affine, atol=1e-5)
    flat = vol.aligned()
    surf, flat_surf = isojax.isosurface(vol, 0.0), isojax.isosurface(flat, 0.0)

    pts, nrm, _ = isojax.sample_with_normals(KEY, surf, 3000)
    ref, ref_n, _ = isojax.sample_with_normals(KEY, flat_surf, 3000)
    want = apply_affine(affine, to_index(flat, ref))
    np.testing.assert_allclose(pts, want, atol=2e-4)
    np.testing.assert_allclose(nrm, ref_n @ (affine[:3, :3] / SPACING).T, atol=1e-5)
    # normals are unit and point up the gradient in scanner space too (outward here)
    centre = apply_affine(affine, [8.5, 10.2, 9.3])
    assert np.mean(np.sum((pts - centre) * nrm, axis=1) > 0) > 0.99

    pd, _ = isojax.poisson_disk(KEY, surf, radius=0.1)
    pd0, _ = isojax.poisson_disk(KEY, flat_surf, radius=0.1)
    np.testing.assert_allclose(
        pd.points, apply_affine(affine, to_index(flat, pd0.points)), atol=1e-6
    )
    np.testing.assert_array_equal(pd.radii, pd0.radii)
    mesh = isojax.restricted_delaunay(pd, surf, inside="below")
    assert np.array_equal(mesh.vertices, pd.points)  # vertices are the samples, exactly
    assert mesh.is_watertight and mesh.volume > 0  # outward, also through a reflection
    mesh0 = isojax.restricted_delaunay(pd0, flat_surf, inside="below")
    assert abs(mesh.area - mesh0.area) < 1e-6 * mesh0.area  # areas are unchanged
    assert len(mesh.faces) == len(mesh0.faces)

    mc, mc0 = isojax.marching_cubes(surf, refine=1), isojax.marching_cubes(flat_surf, refine=1)
    np.testing.assert_allclose(
        mc.vertices, apply_affine(affine, to_index(flat, mc0.vertices)), atol=1e-4
    )
    assert mc.volume > 0 and abs(mc.area - mc0.area) < 1e-6 * mc0.area

    a = isojax.integrate(KEY, surf, 200_000).value
    assert float(a) == pytest.approx(float(isojax.integrate(KEY, flat_surf, 200_000).value))
    cov = isojax.coverage(KEY, pd, surf, n=100_000)
    assert cov.ratio <= 1.0


def test_headsq_flipped_nifti_matches_nibabel(tmp_path):
    """The issue's case: headsq as NIfTI with the common affine diag(-3.2, -3.2, 1.5)."""
    path = "../shared/data/headsq.nrrd"
    try:
        values = nrrd.read(path)[0]
    except FileNotFoundError:
        pytest.skip("../shared/data is absent")
    affine = np.diag([-3.2, -3.2, 1.5, 1.0])
    vol = load_nifti(tmp_path, values, affine)
    far = apply_affine(affine, np.array(values.shape) - 1)
    assert far[0] == pytest.approx(-201.6)
    np.testing.assert_allclose(vol.bounds, np.sort(np.stack([np.zeros(3), far]), axis=0))
    surf = isojax.isosurface(vol, 500.5)
    mesh = isojax.marching_cubes(surf, refine=1)
    assert mesh.vertices[:, 0].max() <= 1e-6 and mesh.vertices[:, 0].min() >= -201.6 - 1e-6
    # and nothing changes in voxel-aligned mode
    flat = isojax.load(tmp_path / "v.nii.gz", oriented=False)
    assert flat.direction is None and flat.bounds[1, 0] == pytest.approx(201.6)


def test_chi_square_on_a_rotated_cell():
    """The Fig. 4 cell, rotated and flipped: the sampler's chi-square test still passes,
    and mapping back with the wrong (unflipped) matrix fails it (negative control)."""
    level = 0.0
    cube = fig4_cube()
    values = np.asarray(cube.values, np.float64)
    corners = [values[n & 1, (n >> 1) & 1, (n >> 2) & 1] for n in range(8)]
    direction = DIRECTIONS["rotation+flip"]
    vol = isojax.Volume(values, spacing=1.0, origin=(3.0, 4.0, 5.0), direction=direction)
    assert np.all(cube.spacing == 1.0)
    pts, _ = isojax.sample(KEY, isojax.isosurface(vol, level), 40_000)
    ref = reference_bin_areas(corners, level, bins=3)
    inv = np.linalg.inv(vol.affine)
    local = apply_affine(inv, pts)
    assert local.min() > -1e-5 and local.max() < 1 + 1e-5

    def p_value(cell_points):
        counts = np.bincount(bin_index(cell_points, 3), minlength=27)
        if counts[ref == 0].sum() > 0:  # points where the surface has no area
            return 0.0
        return chi_square_p(counts, ref)

    assert p_value(local) > 1e-3
    wrong = np.eye(4)
    wrong[:3, :3] = direction @ np.diag([1.0, -1.0, 1.0])  # forgets the flip
    wrong[:3, 3] = vol.origin
    bad = np.clip(apply_affine(np.linalg.inv(wrong), pts), 0, 1 - 1e-9)
    assert p_value(bad) < 1e-6


def test_user_functions_see_scanner_coordinates():
    direction = DIRECTIONS["rotation"]
    vol = isojax.Volume(_blob(), spacing=SPACING, origin=ORIGIN, direction=direction)
    surf = isojax.isosurface(vol, 0.0)
    cx = float(np.median(isojax.sample(KEY, surf, 2000)[0][:, 0]))
    pts, _ = isojax.sample(KEY, surf, 2000, density=lambda p: (p[0] > cx).astype(float))
    assert np.all(pts[:, 0] > cx - 1e-4)  # the density's x is the scanner's x
    half = isojax.integrate(KEY, surf, 400_000, f=lambda p, nrm: (p[0] > cx).astype(float))
    total = isojax.integrate(KEY, surf, 400_000)
    assert 0.3 < float(half.value / total.value) < 0.7
    flux = isojax.integrate(KEY, surf, 400_000, f=lambda p, nrm: nrm[0])
    assert abs(float(flux.value)) < 4 * float(flux.stderr) + 1e-3  # ∮ n dA = 0
    radius_x = []

    def rfun(p):
        radius_x.append(np.asarray(p)[:, 0])
        return np.full(len(p), 0.1)

    isojax.poisson_disk(KEY, surf, radius=0.1, adaptive=rfun, lam=2.0)
    xs = np.concatenate(radius_x)
    assert xs.min() >= vol.bounds[0, 0] - 1e-6 and xs.max() <= vol.bounds[1, 0] + 1e-6


def test_close_surface_keeps_the_scanner_position():
    vol = isojax.Volume(_blob(), spacing=SPACING, origin=ORIGIN, direction=DIRECTIONS["one flip"])
    closed = isojax.close_surface(vol, 0.0, inside="below")
    np.testing.assert_allclose(
        apply_affine(closed.affine, [1, 1, 1]), apply_affine(vol.affine, [0, 0, 0]), atol=1e-9
    )
    np.testing.assert_allclose(closed.direction, vol.direction)


def test_unit_round_trip_and_repr():
    vol = isojax.Volume(_blob(), spacing=SPACING, origin=ORIGIN, direction=DIRECTIONS["rotation"])
    p = np.random.default_rng(0).normal(size=(5, 3)) * 10
    np.testing.assert_allclose(vol.to_world(vol.to_unit(p)), p, atol=1e-9)
    corner = apply_affine(vol.affine, np.array(vol.shape) - 1)
    np.testing.assert_allclose(vol.to_unit(corner), vol.extent / vol.scale, atol=1e-12)
    assert "oriented" in repr(vol) and "oriented" not in repr(vol.aligned())


def test_shear_is_refused_with_the_reason(tmp_path):
    sheared = np.eye(4)
    sheared[0, 2] = 0.3  # a gantry tilt: z steps move along x
    with pytest.raises(ValueError, match="shear"):
        isojax.Volume.from_affine(_blob(), sheared)
    nib.save(nib.Nifti1Image(_blob(), sheared), tmp_path / "tilt.nii")
    with pytest.raises(ValueError, match=r"tilt.nii.*shear.*oriented=False"):
        isojax.load(tmp_path / "tilt.nii")
    assert isojax.load(tmp_path / "tilt.nii", oriented=False).direction is None
    with pytest.raises(ValueError, match="orthonormal"):
        isojax.Volume(_blob(), direction=np.diag([1.0, 2.0, 1.0]))
