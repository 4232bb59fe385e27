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


def test_figures_show_themselves_as_png_without_pyplot(run, tmp_path):
    """Notebooks display isojax figures (``_repr_png_``); pyplot is never imported."""
    import pickle
    import subprocess
    import sys

    from IPython.core.formatters import DisplayFormatter

    pd, info = run
    figs = [
        P.figure((2, 2)),
        P.samples(pd.points),
        P.histogram(A.neighbourhood_sizes(pd.points, 0.25)),
        P.convergence(info),
    ]
    formatter = DisplayFormatter()
    for fig in figs:
        assert isinstance(fig, P.Figure) and isinstance(fig, Figure)
        assert fig._repr_png_()[:4] == b"\x89PNG"
        data, _ = formatter.format(fig)
        assert data["image/png"][:4] == b"\x89PNG"
    # negative control: a plain matplotlib Figure has no PNG without pyplot's inline backend
    data, _ = formatter.format(Figure())
    assert "image/png" not in data
    # a fresh process: no pyplot after drawing, and a pickled figure comes back as one
    path = tmp_path / "fig.pickle"
    path.write_bytes(pickle.dumps(figs[3]))
    code = (
        "import pickle, sys; import isojax.plot as P\n"
        f"fig = pickle.loads(open({str(path)!r}, 'rb').read())\n"
        "assert type(fig) is P.Figure, type(fig)\n"
        "P.histogram([1, 2, 2]); fig._repr_png_()\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_histogram_overlays_series_on_one_axis():
    a, b = np.array([1, 2, 2, 3]), np.array([2, 3, 3, 3, 3, 4, 5, 5])
    fig = P.histogram({"a": a, "b": b}, normalize=True)
    ax = fig.axes[0]
    assert len(fig.axes) == 1 and len(ax.patches) == 2  # one outline per series
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["a (4)", "b (8)"]
    assert ax.get_ylabel() == "fraction per bin"
    for patch in ax.patches:  # the outline's top edges: fractions summing to 1
        y = patch.get_xy()[1:-1:2, 1]
        assert math.isclose(y.sum(), 1.0)
    counts = P.histogram({"a": a, "b": b}).axes[0]
    assert counts.get_ylabel() == "count"
    assert math.isclose(counts.patches[1].get_xy()[1:-1:2, 1].sum(), len(b))
    with pytest.raises(ValueError, match=r"values\['b'\]"):
        P.histogram({"a": a, "b": []})
    with pytest.raises(ValueError, match="at least one"):
        P.histogram({})


def test_spectrum_hides_the_window_peak(run):
    pd, _ = run
    spec = A.dda_spectrum(pd.points, None, area=4 * math.pi * 0.4**2, size=17)  # f = 0 in it
    fig = P.spectrum(spec)
    power, mean = fig.axes[0].images[0].get_array(), fig.axes[1].get_lines()[0]
    rho = np.hypot(*np.meshgrid(spec.freq, spec.freq, indexing="ij")) * spec.spacing
    np.testing.assert_array_equal(np.ma.getmaskarray(power), (rho < 0.3).T)
    assert np.all(mean.get_xdata() >= 0.3)
    assert np.nanmax(mean.get_ydata()) <= fig.axes[1].get_ylim()[1]  # nothing off the axis
    assert "r̄" in fig.get_supxlabel() and fig.axes[3].get_ylabel().startswith("power")
    # negative control: with nothing hidden the window's peak (about 17) is in the curve
    bare = P.spectrum(spec, hide_below=0.0)
    assert not np.ma.getmaskarray(bare.axes[0].images[0].get_array()).any()
    assert np.nanmax(bare.axes[1].get_lines()[0].get_ydata()[:2]) > 5
    with pytest.raises(ValueError, match="hide_below"):
        P.spectrum(spec, hide_below=-1)


def test_meshes_are_shaded_by_a_light():
    import trimesh

    ico = trimesh.creation.icosphere(2)
    flat = P.meshes(ico, color=None, shade=False).axes[0].collections[0].get_facecolor()
    assert np.ptp(flat[:, :3], axis=0).max() == 0  # negative control: one colour
    view = (20.0, -60.0)
    lit = P.meshes(ico, color=None, view=view).axes[0].collections[0].get_facecolor()
    # Lambert: each face's grey is 0.8 (ambient + (1 - ambient) |n . light|); compare as
    # sorted sets (the 3-D axes sort faces by depth)
    cos = np.abs(ico.face_normals @ P._light(view))
    np.testing.assert_allclose(np.sort(lit[:, 0]), np.sort(0.8 * (0.45 + 0.55 * cos)), atol=1e-9)
    assert np.ptp(lit[:, 0]) > 0.2
    # colours by quality keep their hue under the light: only the brightness changes
    shaded = P._shade(np.array([[1.0, 0.5, 0.0, 1.0]] * 2), ico.triangles[:2], P._light(view))
    np.testing.assert_allclose(shaded[:, 1] / shaded[:, 0], 0.5)
    assert np.all(shaded[:, 3] == 1.0)
