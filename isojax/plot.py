"""Figures of samples, spectra, convergence and meshes (matplotlib, imported lazily).

Every function returns an :class:`isojax.plot.Figure`, a
:class:`matplotlib.figure.Figure` built without ``pyplot`` (no global state, nothing
is shown) that a notebook displays as a PNG (``_repr_png_``): the value of a cell's
last line, or ``display(fig)``. Save it with ``fig.savefig(path)``. :func:`figure`
gives an empty one for figures of your own. Install with
``pip install 'isojax[plot]'``.
"""

from __future__ import annotations

import io
from collections.abc import Mapping

import numpy as np

__all__ = ["figure", "samples", "histogram", "spectrum", "convergence", "meshes"]

_FIGURE = None


def _figure_class():
    """The Figure subclass, made on first use so that importing isojax.plot needs no matplotlib."""
    global _FIGURE
    if _FIGURE is None:
        try:
            from matplotlib.figure import Figure as _MplFigure
        except ImportError as e:  # the plot extra is optional
            raise ImportError("isojax.plot needs matplotlib: pip install 'isojax[plot]'") from e

        class Figure(_MplFigure):
            """A matplotlib Figure that IPython and Jupyter display as a PNG, without pyplot."""

            def _repr_png_(self):
                buf = io.BytesIO()
                self.savefig(buf, format="png", bbox_inches="tight")
                return buf.getvalue()

        Figure.__module__ = __name__  # pickles as isojax.plot.Figure (see __getattr__)
        Figure.__qualname__ = "Figure"
        _FIGURE = Figure
    return _FIGURE


def __getattr__(name):
    if name == "Figure":
        return _figure_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def figure(figsize=(5.0, 3.5), **kwargs):
    """An empty :class:`Figure` (constrained layout) for figures of your own.

    Keyword arguments go to :class:`matplotlib.figure.Figure`. Like every figure of
    this module it shows itself in a notebook, and pyplot's state is untouched.

    >>> fig = figure((4, 3))
    >>> ax = fig.add_subplot()
    """
    kwargs.setdefault("layout", "constrained")
    return _figure_class()(figsize=figsize, **kwargs)


def _figure(figsize):
    return figure(figsize)


def samples(
    points, values=None, *, size: float = 1.0, cmap: str = "viridis", title=None, label=None
):
    """3-D scatter of points (n, 3), coloured by ``values`` (n,) if given.

    E.g. ``values=isojax.analysis.neighbourhood_sizes(points, d)`` gives the
    paper's Fig. 4–5 colouring; ``label`` names the colour bar (what the colour means).
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {p.shape}")
    if values is not None:
        values = np.asarray(values)
        if values.shape != (p.shape[0],):
            raise ValueError(f"values must have shape ({p.shape[0]},), got {values.shape}")
    fig = _figure((5, 5))
    ax = fig.add_subplot(projection="3d")
    colour = {} if values is None else {"c": values, "cmap": cmap}  # a cmap alone warns
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=size, linewidths=0, **colour)
    lo, hi = p.min(axis=0), p.max(axis=0)
    ax.set_box_aspect(np.maximum(hi - lo, 1e-12))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if values is not None:
        fig.colorbar(sc, ax=ax, shrink=0.6, label=label)
    if title:
        ax.set_title(title)
    return fig


def histogram(
    values,
    *,
    bins=None,
    xlabel: str = "neighbourhood size",
    normalize: bool = False,
    title=None,
):
    """Histogram of integer or real values (default: one bin per integer for integers).

    ``values``: a 1-D array, or a mapping ``{label: array}`` of several series drawn
    on one axis with the same bins (outlines, labelled with their counts).
    ``normalize=True`` plots the fraction of each series in each bin, so that series of
    different sizes compare.
    """
    series = dict(values) if isinstance(values, Mapping) else {None: values}
    if not series:
        raise ValueError("give at least one series of values")
    arrays = {}
    for name, v in series.items():
        v = np.asarray(v)
        if v.ndim != 1 or v.size == 0:
            what = "values" if name is None else f"values[{name!r}]"
            raise ValueError(f"{what} must be a non-empty 1-D array, got shape {v.shape}")
        arrays[name] = v
    if bins is None:
        every = np.concatenate(list(arrays.values()))
        integer = all(v.dtype.kind in "iu" for v in arrays.values())
        bins = np.arange(every.min(), every.max() + 2) - 0.5 if integer else 50
        if not integer:
            bins = np.histogram_bin_edges(every, bins)
    several = len(arrays) > 1
    fig = _figure((7, 3) if several else (5, 3))
    ax = fig.add_subplot()
    for name, v in arrays.items():
        weights = np.full(v.size, 1.0 / v.size) if normalize else None
        if several:
            ax.hist(
                v, bins=bins, weights=weights, histtype="step", lw=1.5, label=f"{name} ({v.size:,})"
            )
        else:
            ax.hist(v, bins=bins, weights=weights, color="0.35", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction per bin" if normalize else "count")
    if several or next(iter(arrays)) is not None:  # beside the axis: it never hides a bar
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if title:
        ax.set_title(title)
    return fig


def spectrum(spec, *, bins: int = 24, hide_below: float = 0.3, title=None):
    """A DDA spectrum (:func:`isojax.analysis.dda_spectrum`): power, radial mean, anisotropy.

    Frequencies are in units of ``1 / r̄``, with ``r̄ = sqrt(area / n)`` the mean
    sample spacing (``spec.spacing``); power 1 is white noise (i.i.d. points). The
    Gaussian window's own transform adds a peak of height about ``2 pi (5/3)^2 ~ 17`` at
    ``f = 0`` that says nothing about the points: frequencies ``f r̄ < hide_below`` are
    masked in the image (drawn in blue) and left out of the curves (a grey band).
    """
    from matplotlib import colormaps

    from .analysis import Spectrum, radial_profile

    if not isinstance(spec, Spectrum):
        raise TypeError(f"expected an isojax.analysis.Spectrum, got {type(spec).__name__}")
    if not 0 <= hide_below < float(np.abs(spec.freq).max() * spec.spacing):
        raise ValueError(f"hide_below must be in [0, the largest f r̄), got {hide_below}")
    f, mean, aniso = radial_profile(spec, bins=bins)
    fig = _figure((10.5, 3.6))
    a0, a1, a2 = fig.subplots(1, 3)
    ext = float(np.abs(spec.freq).max() * spec.spacing)
    fr = spec.freq * spec.spacing
    rho = np.hypot(*np.meshgrid(fr, fr, indexing="ij"))
    power = np.ma.masked_where(rho < hide_below, spec.power)
    top = max(2.0, float(np.quantile(power.compressed(), 0.99)))
    cmap = colormaps["gray"].with_extremes(bad="tab:blue")
    im = a0.imshow(
        power.T, origin="lower", extent=(-ext, ext, -ext, ext), cmap=cmap, vmin=0, vmax=top
    )
    fig.colorbar(im, ax=a0, shrink=0.85, label="power P (1 = white noise)")
    a0.set_xlabel("f_x r̄")
    a0.set_ylabel("f_y r̄")
    a0.set_title(f"power (blue: f r̄ < {hide_below:g}, window)", fontsize=9)
    keep = f >= hide_below
    for ax, y in ((a1, mean), (a2, aniso)):
        ax.plot(f[keep], y[keep], "k.-")
        if hide_below > 0:
            ax.axvspan(0, hide_below, color="0.85", lw=0)
        ax.set_xlim(0, ext)
        ax.set_xlabel("f r̄")
    a1.axhline(1.0, color="tab:blue", lw=0.8, ls="--", label="white noise")
    a1.set_ylim(0.0, max(2.0, 1.1 * float(np.nanmax(mean[keep]))))
    a1.set_ylabel("mean power P")
    a1.legend(fontsize=8, loc="lower right")
    a1.set_title("radial mean: P averaged over rings |f| = f", fontsize=9)
    a2.set_ylabel("anisotropy (dB)")
    a2.set_title("anisotropy: ring variance / mean²", fontsize=9)
    fig.supxlabel("frequency f in cycles per mean sample spacing r̄ = √(area / n)", fontsize=9)
    if title:
        fig.suptitle(title)
    return fig


def convergence(*runs, labels=None, title=None):
    """Uncovered fragments after each gap-filling iteration (the paper's Fig. 8).

    ``runs``: ``PoissonDiskInfo`` objects or sequences of counts.
    """
    if not runs:
        raise ValueError("give at least one run (a PoissonDiskInfo or a list of counts)")
    fig = _figure((5, 3))
    ax = fig.add_subplot()
    for i, run in enumerate(runs):
        counts = np.asarray(getattr(run, "fragments", run), dtype=float)
        if counts.ndim != 1:
            raise ValueError("each run must be a 1-D sequence of fragment counts")
        label = labels[i] if labels is not None else None
        it = np.arange(counts.size)
        ok = counts > 0
        ax.semilogy(it[ok], counts[ok], "o-", ms=3, label=label)
    ax.set_xlabel("gap-filling iteration")
    ax.set_ylabel("uncovered fragments")
    if labels is not None:
        ax.legend()
    if title:
        ax.set_title(title)
    return fig


_QUALITY = {"q1": "Q1", "q2": "Q2", "min_angle": "smallest angle (deg)"}


def _light(view, towards=(45.0, 60.0)):
    """Unit vector towards a light above and beside the camera of ``view`` (elev, azim), degrees."""
    elev, azim = np.radians(np.asarray(view, float) + np.asarray(towards))
    return np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])


def _shade(rgba, tri, light, ambient=0.45):
    """Lambert shading of facets (both sides lit: the winding of a mesh may not be known)."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    cos = np.abs(n @ light) / np.where(norm > 0, norm, 1.0)
    out = np.array(rgba, float)
    out[:, :3] *= (ambient + (1.0 - ambient) * np.where(norm > 0, cos, 1.0))[:, None]
    return out


def meshes(
    *items, color="min_angle", titles=None, view=(20.0, -60.0), box=None, shade: bool = True
):
    """Triangle meshes side by side, each triangle coloured by its quality, and shaded.

    ``items``: ``trimesh.Trimesh`` objects (e.g. marching cubes and a restricted
    Delaunay mesh of the same surface); ``color``: ``"min_angle"`` (degrees, on a
    0–60 scale: the 30° guarantee is the scale's middle), ``"q1"`` or ``"q2"`` (0–1),
    from :func:`isojax.triangle_quality`, or ``None`` (plain grey, to see the shape).
    ``shade``: darken each triangle by the angle between its normal and a light above
    and beside the camera (Lambert), so that the shape reads in 3-D.
    ``box``: optional ``(lo, hi)`` world corners to crop all meshes to (triangles whose
    centroid lies inside), e.g. a close-up.
    """
    from matplotlib import colormaps
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .quality import triangle_quality

    if not items:
        raise ValueError("give at least one mesh")
    if color is not None and color not in _QUALITY:
        raise ValueError(f"color must be one of {tuple(_QUALITY)} or None, got {color!r}")
    if titles is not None and len(titles) != len(items):
        raise ValueError(f"give one title per mesh ({len(items)}), got {len(titles)}")
    top = 60.0 if color == "min_angle" else 1.0
    fig = _figure((4.2 * len(items) + (0.8 if color else 0.0), 4.4))
    axes = [fig.add_subplot(1, len(items), i + 1, projection="3d") for i in range(len(items))]
    cmap = colormaps["RdYlGn"]
    light = _light(view)
    lo_all, hi_all = None, None
    for i, (ax, m) in enumerate(zip(axes, items, strict=True)):
        v, f = np.asarray(m.vertices, float), np.asarray(m.faces)
        if box is not None:
            c = v[f].mean(axis=1)
            f = f[np.all((c >= box[0]) & (c <= box[1]), axis=1)]
            if f.shape[0] == 0:
                raise ValueError(f"mesh {i} has no triangle inside the box")
        tri = v[f]
        if color is None:
            rgba = np.tile([0.8, 0.8, 0.8, 1.0], (len(f), 1))
        else:
            rgba = cmap(np.clip(triangle_quality(v, f)[color] / top, 0, 1))
        if shade:
            rgba = _shade(rgba, tri, light)
        edges = rgba * [0.7, 0.7, 0.7, 1.0]  # darker than the face: shapes show, colours stay
        coll = Poly3DCollection(tri, facecolors=rgba, edgecolors=edges, linewidths=0.1)
        ax.add_collection3d(coll)
        lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
        lo_all = lo if lo_all is None else np.minimum(lo_all, lo)
        hi_all = hi if hi_all is None else np.maximum(hi_all, hi)
        ax.view_init(*view)
        ax.set_axis_off()
        if titles is not None:
            ax.set_title(titles[i], fontsize=9)
    for ax in axes:
        ax.set_xlim(lo_all[0], hi_all[0])
        ax.set_ylim(lo_all[1], hi_all[1])
        ax.set_zlim(lo_all[2], hi_all[2])
        ax.set_box_aspect(np.maximum(hi_all - lo_all, 1e-12))
    if color is not None:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        fig.colorbar(
            ScalarMappable(Normalize(0, top), cmap), ax=axes, shrink=0.6, label=_QUALITY[color]
        )
    return fig
