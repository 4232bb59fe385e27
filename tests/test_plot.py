"""Figures build offscreen, return Figures, and reject bad input (matplotlib optional)."""

import io
import math

import jax
import numpy as np
import pytest

import isojax
from isojax import analysis as A

pytest.importorskip("matplotlib")
from matplotlib.figure import Figure  # noqa: E402

import isojax.plot as P  # noqa: E402


def png_bytes(fig):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=40)
    return buf.getvalue()


@pytest.fixture(scope="module")
def run():
    surf = isojax.isosurface(isojax.examples.sphere(24), 0.0)
    pd, info = isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)
    return pd, info


def test_samples_and_histogram(run):
    pd, _ = run
    sizes = A.neighbourhood_sizes(pd.points, 0.25)
    fig = P.samples(pd.points, sizes, title="neighbourhood sizes")
    assert isinstance(fig, Figure) and len(fig.axes) == 2  # scatter + colour bar
    assert png_bytes(fig)[:4] == b"\x89PNG"
    fig = P.histogram(sizes)
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    assert sum(p.get_height() for p in ax.patches) == len(sizes)  # one bar per integer
    with pytest.raises(ValueError, match="shape"):
        P.samples(pd.points[:, :2])
    with pytest.raises(ValueError, match="values"):
        P.samples(pd.points, sizes[:-1])
    with pytest.raises(ValueError, match="non-empty"):
        P.histogram([])


def test_spectrum_and_convergence(run):
    pd, info = run
    spec = A.dda_spectrum(pd.points, None, area=4 * math.pi * 0.4**2, size=16)
    fig = P.spectrum(spec, title="MPS")
    assert isinstance(fig, Figure) and len(fig.axes) == 4  # 3 panels + colour bar
    png_bytes(fig)
    fig = P.convergence(info, [100, 10, 1, 0], labels=["run", "list"])
    line = fig.axes[0].get_lines()[0]
    np.testing.assert_array_equal(line.get_ydata(), [c for c in info.fragments if c > 0])
    with pytest.raises(TypeError, match="Spectrum"):
        P.spectrum(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="at least one"):
        P.convergence()


def test_meshes_coloured_by_quality():
    import trimesh

    a = trimesh.creation.icosphere(2)
    b = trimesh.creation.box()
    fig = P.meshes(a, b, color="q1", titles=["ico", "box"])
    assert isinstance(fig, Figure) and len(fig.axes) == 3  # two meshes + colour bar
    assert png_bytes(fig)[:4] == b"\x89PNG"
    coll = fig.axes[0].collections[0]
    assert len(coll.get_facecolor()) == len(a.faces)
    fig = P.meshes(a, box=([-2, -2, 0], [2, 2, 2]))
    assert len(fig.axes[0].collections[0].get_facecolor()) < len(a.faces)
    with pytest.raises(ValueError, match="color"):
        P.meshes(a, color="beauty")
    with pytest.raises(ValueError, match="at least one"):
        P.meshes()
    with pytest.raises(ValueError, match="one title per mesh"):
        P.meshes(a, b, titles=["x"])
    with pytest.raises(ValueError, match="no triangle inside"):
        P.meshes(a, box=([5, 5, 5], [6, 6, 6]))
