"""Radii in world units (issue 16): ``radius_world=``, ``-r 2mm``, ``--close`` keeps the
world radius, and the error for an oversized radius names the unit and suggests one."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import isojax
from isojax import cli

KEY = jax.random.key(5)


@pytest.fixture(scope="module")
def surf():
    # anisotropic spacing and an origin: the normalised unit is 19 * 1.5 = 28.5 world units
    vol = isojax.examples.sphere(20)
    vol = isojax.Volume(vol.values, spacing=(1.2, 1.5, 0.9), origin=(3.0, -2.0, 7.0))
    return isojax.isosurface(vol, 0.0)


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_radius_world_is_radius_times_scale(surf):
    assert surf.scale == pytest.approx(28.5)
    a, ia = isojax.poisson_disk(KEY, surf, radius=0.06)
    b, ib = isojax.poisson_disk(KEY, surf, radius_world=0.06 * surf.scale)
    np.testing.assert_array_equal(a.points, b.points)
    assert b.radius_world == pytest.approx(0.06 * 28.5) and ib.radius == pytest.approx(0.06)
    # negative control: the same number as a normalised radius is another sampling
    c, _ = isojax.poisson_disk(KEY, surf, radius_world=0.06)
    assert len(c) != len(a)
    assert not cKDTree(b.points).query_pairs(0.06 * surf.scale * (1 - 1e-6))


def test_radius_arguments(surf):
    with pytest.raises(TypeError, match="exactly one"):
        isojax.poisson_disk(KEY, surf, radius=0.1, radius_world=2.0)
    with pytest.raises(TypeError, match="exactly one"):
        isojax.poisson_disk(KEY, surf, radius_world=2.0, count=100)
    with pytest.raises(ValueError, match=r"radius_world must be .*\(world units\)"):
        isojax.poisson_disk(KEY, surf, radius_world=-2.0)


def test_expected_count_and_radius_for_count(surf):
    for r in (0.04, 0.08):
        pd, _ = isojax.poisson_disk(KEY, surf, radius=r)
        assert 0.9 < len(pd) / isojax.expected_count(KEY, surf, r) < 1.1
    r = isojax.radius_for_count(KEY, surf, 400)
    pd, _ = isojax.poisson_disk(KEY, surf, radius=r)
    assert 360 < len(pd) < 440
    with pytest.raises(ValueError, match="count"):
        isojax.radius_for_count(KEY, surf, 0)


def test_cli_radius_in_mm(tmp_path, capsys):
    vol = isojax.examples.sphere(20)
    np.save(tmp_path / "s.npy", np.asarray(vol.values))
    out = tmp_path / "pd.npz"
    # spacing 2: the normalised unit is 38 world units; -r 3mm = -r 3/38
    base = ("poisson-disk", tmp_path / "s.npy", "--level", 0, "--spacing", 2, 2, 2, "-q")
    code, stdout, err = run(capsys, *base, "-r", "3mm", "-o", out)
    assert code == 0, err
    got = np.load(out)
    assert got["radius_world"] == pytest.approx(3.0)
    assert got["radius"] == pytest.approx(3.0 / 38)
    assert not cKDTree(got["points"]).query_pairs(3.0 * (1 - 1e-6))
    first = got["points"]
    code, _, err = run(capsys, *base, "-r", 3.0 / 38, "-o", out)
    assert code == 0, err
    np.testing.assert_allclose(np.load(out)["points"], first, rtol=0, atol=1e-9)
    code, _, err = run(capsys, *base, "-r", "3cm", "-o", out)
    assert code == 2 and "with 'mm' (world units" in err


def _world_r(stdout):
    return float(re.search(r"normalised, ([0-9.e+-]+) world", stdout).group(1))


def test_cli_close_keeps_the_world_radius(tmp_path, capsys):
    vol = isojax.examples.sphere(24, radius=0.6)  # cut by the box: --close pads it
    np.save(tmp_path / "cut.npy", np.asarray(vol.values))
    radii, edges = {}, {}
    for r in ("0.08", "1.5mm"):
        for flags in ([], ["--close"]):
            obj = tmp_path / "m.obj"
            code, stdout, err = run(
                capsys,
                "mesh",
                tmp_path / "cut.npy",
                "--level",
                0,
                "-r",
                r,
                *flags,
                "-o",
                obj,
                "-q",
            )
            assert code == 0, err
            mesh = trimesh.load(obj, process=False)
            radii[r, bool(flags)] = _world_r(stdout)
            edges[r, bool(flags)] = mesh.edges_unique_length.min()
            assert mesh.is_watertight == bool(flags)
    # the normalised unit is the loaded volume's: 0.08 * 23 voxels
    assert radii["0.08", False] == pytest.approx(0.08 * 23, rel=1e-6)
    assert radii["0.08", True] == pytest.approx(0.08 * 23, rel=1e-6)
    assert radii["1.5mm", False] == pytest.approx(1.5) and radii["1.5mm", True] == pytest.approx(
        1.5
    )
    for key, e in edges.items():  # restricted-Delaunay edges are >= r
        assert e >= radii[key] * (1 - 1e-6)
    # (the old CLI measured --close on the padded box: 0.08 * 25, 8.7 % more, fails above)


@pytest.mark.parametrize("command", ["mesh", "poisson-disk"])
def test_cli_oversized_radius_names_unit_and_suggests(tmp_path, capsys, command):
    code, _, err = run(capsys, command, "sphere", "-r", 2, "-o", tmp_path / "x.ply", "-q")
    assert code == 2
    assert "normalised unit" in err and "too large" in err
    m = re.search(r"For about 10,000 samples use -r ([0-9.e-]+)mm .* or -r ([0-9.e-]+) ", err)
    assert m, err
    surf = isojax.isosurface(isojax.examples.sphere(), isojax.examples.default_level("sphere"))
    n = isojax.expected_count(KEY, surf, float(m.group(2)))
    assert 9000 < n < 11000
    assert float(m.group(1)) == pytest.approx(float(m.group(2)) * surf.scale, rel=2e-3)
    code, _, err = run(capsys, command, "sphere", "-r", "5mm", "-o", tmp_path / "x.ply", "-q")
    assert code == 2 and "-r 5mm (world units) is too large" in err
