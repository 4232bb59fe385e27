"""One orientation default (issue 16): ``inside="auto"`` for meshes and normals, in the
library as in the CLI, and normals that agree with the mesh faces on "outward"."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

import isojax

KEY = jax.random.key(11)
CENTRE = np.array([0.1, -0.05, 0.02])


def _ball(n=28, ct=False):
    """A ball of radius 0.3: a signed distance (negative inside), or as CT would see it
    (bright inside, dark air around: the solid is *above* the level)."""
    g = np.linspace(-0.5, 0.5, n)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    d = np.sqrt((x - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (z - CENTRE[2]) ** 2) - 0.3
    h = g[1] - g[0]
    if ct:
        return isojax.Volume((1000 - 3000 * d).astype(np.float32), spacing=h, origin=-0.5), 1000.0
    return isojax.Volume(d.astype(np.float32), spacing=h, origin=-0.5), 0.0


@pytest.mark.parametrize("ct", [False, True])
def test_auto_meshes_outward_and_normals_agree(ct):
    vol, level = _ball(ct=ct)
    surf = isojax.isosurface(vol, level)
    assert surf.inside == isojax.inside_of(vol, level) == ("above" if ct else "below")
    pd, _ = isojax.poisson_disk(KEY, surf, radius=0.06)
    mesh = isojax.restricted_delaunay(pd, surf)  # the default: inside="auto"
    assert mesh.metadata["boundary_edges"] == 0
    exact = 4 / 3 * np.pi * 0.3**3
    assert mesh.volume == pytest.approx(exact, rel=0.1)  # positive: faces point outward
    # negative control: the other side gives an inside-out mesh
    wrong = "below" if ct else "above"
    assert isojax.restricted_delaunay(pd, surf, inside=wrong).volume < 0

    pts, nrm, _ = isojax.sample_with_normals(KEY, surf, 4000)
    radial = (pts - CENTRE) / np.linalg.norm(pts - CENTRE, axis=1, keepdims=True)
    assert np.min(np.sum(nrm * radial, axis=1)) > 0.98  # outward
    # the same way as the nearest mesh face's normal
    _, face = cKDTree(mesh.triangles_center).query(pts)
    assert np.min(np.sum(nrm * mesh.face_normals[face], axis=1)) > 0.5
    # and the explicit other side flips them
    _, flipped, _ = isojax.sample_with_normals(KEY, surf, 4000, inside=wrong)
    np.testing.assert_array_equal(flipped, -nrm)


def test_auto_outward_on_a_reflected_scan():
    vol, level = _ball(ct=True)
    flip = np.diag([-1.0, 1.0, 1.0])  # a left-right flip, as a NIfTI affine often has
    oriented = isojax.Volume(vol.values, spacing=vol.spacing, origin=(5, 6, 7), direction=flip)
    surf = isojax.isosurface(oriented, level)
    pd, _ = isojax.poisson_disk(KEY, surf, radius=0.06)
    assert isojax.restricted_delaunay(pd, surf).volume > 0
    pts, nrm, _ = isojax.sample_with_normals(KEY, surf, 2000)
    c = pts.mean(axis=0)
    assert np.min(np.sum(nrm * (pts - c), axis=1)) > 0


def test_inside_arguments():
    vol, level = _ball(12)
    surf = isojax.isosurface(vol, level)
    pd, _ = isojax.poisson_disk(KEY, surf, radius=0.15)
    with pytest.raises(ValueError, match="inside must be 'auto'"):
        isojax.restricted_delaunay(pd, surf, inside="out")
    with pytest.raises(ValueError, match="inside must be 'auto'"):
        isojax.sample_with_normals(KEY, surf, 10, inside=None)
    unknown = dataclasses.replace(surf, inside=None)  # e.g. a table built under jit
    with pytest.raises(ValueError, match="inside='auto' needs"):
        isojax.restricted_delaunay(pd, unknown)
    assert len(isojax.restricted_delaunay(pd, unknown, inside="below").faces) > 0
    traced = jax.jit(lambda v: isojax.isosurface(isojax.Volume(v), 0.0, capacity=500))(
        jax.numpy.asarray(vol.values)
    )
    assert traced.inside is None
