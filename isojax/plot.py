"""Figures of samples, spectra, convergence and meshes (matplotlib, imported lazily).

Every function returns a :class:`matplotlib.figure.Figure` built without
``pyplot`` (no global state, nothing is shown); save it with
``fig.savefig(path)`` or display it in a notebook. Install with
``pip install 'isojax[plot]'``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["samples", "histogram", "spectrum", "convergence", "meshes"]


def _figure(figsize):
    try:
        from matplotlib.figure import Figure
    except ImportError as e:  # the plot extra is optional
        raise ImportError("isojax.plot needs matplotlib: pip install 'isojax[plot]'") from e
    return Figure(figsize=figsize, layout="constrained")


def samples(points, values=None, *, size: float = 1.0, cmap: str = "viridis", title=None):
    """3-D scatter of points (n, 3), coloured by ``values`` (n,) if given.

    E.g. ``values=isojax.analysis.neighbourhood_sizes(points, d)`` gives the
    paper's Fig. 4–5 colouring.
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
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=values, s=size, cmap=cmap, linewidths=0)
    lo, hi = p.min(axis=0), p.max(axis=0)
    ax.set_box_aspect(np.maximum(hi - lo, 1e-12))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if values is not None:
        fig.colorbar(sc, ax=ax, shrink=0.6)
    if title:
        ax.set_title(title)
    return fig


def histogram(values, *, bins=None, xlabel: str = "neighbourhood size", title=None):
    """Histogram of integer or real values (default: one bin per integer for integers)."""
    v = np.asarray(values)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"values must be a non-empty 1-D array, got shape {v.shape}")
    if bins is None:
        bins = np.arange(v.min(), v.max() + 2) - 0.5 if v.dtype.kind in "iu" else 50
    fig = _figure((5, 3))
    ax = fig.add_subplot()
    ax.hist(v, bins=bins, color="0.35")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")
    if title:
        ax.set_title(title)
    return fig


def spectrum(spec, *, bins: int = 24, title=None):
    """A DDA spectrum (:func:`isojax.analysis.dda_spectrum`): power, radial mean, anisotropy."""
    from .analysis import Spectrum, radial_profile

    if not isinstance(spec, Spectrum):
        raise TypeError(f"expected an isojax.analysis.Spectrum, got {type(spec).__name__}")
    f, mean, aniso = radial_profile(spec, bins=bins)
    fig = _figure((10, 3.2))
    a0, a1, a2 = fig.subplots(1, 3)
    ext = float(np.abs(spec.freq).max() * spec.spacing)
    # the window's own transform puts a narrow peak at f = 0: keep it off the scale
    top = float(np.quantile(spec.power, 0.99))
    im = a0.imshow(
        spec.power.T, origin="lower", extent=(-ext, ext, -ext, ext), cmap="gray", vmin=0, vmax=top
    )
    fig.colorbar(im, ax=a0, shrink=0.8)
    a0.set_xlabel("f r̄")
    a0.set_ylabel("f r̄")
    a0.set_title("power")
    a1.plot(f, mean, "k-")
    a1.axhline(1.0, color="0.6", lw=0.8)
    a1.set_ylim(0.0, max(2.0, 1.1 * float(np.nanmax(mean[f > 0.25]))))
    a1.set_xlabel("f r̄")
    a1.set_title("radial mean")
    a2.plot(f, aniso, "k-")
    a2.set_xlabel("f r̄")
    a2.set_title("anisotropy (dB)")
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


def meshes(*items, color: str = "min_angle", titles=None, view=(20.0, -60.0), box=None):
    """Triangle meshes side by side, each triangle coloured by its quality.

    ``items``: ``trimesh.Trimesh`` objects (e.g. marching cubes and a restricted
    Delaunay mesh of the same surface); ``color``: ``"min_angle"`` (degrees, on a
    0–60 scale: the 30° guarantee is the scale's middle), ``"q1"`` or ``"q2"`` (0–1),
    from :func:`isojax.triangle_quality`. ``box``: optional ``(lo, hi)`` world corners
    to crop all meshes to (triangles whose centroid lies inside), e.g. a close-up.
    """
    from matplotlib import colormaps
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .quality import triangle_quality

    if not items:
        raise ValueError("give at least one mesh")
    if color not in _QUALITY:
        raise ValueError(f"color must be one of {tuple(_QUALITY)}, got {color!r}")
    if titles is not None and len(titles) != len(items):
        raise ValueError(f"give one title per mesh ({len(items)}), got {len(titles)}")
    top = 60.0 if color == "min_angle" else 1.0
    fig = _figure((4.2 * len(items) + 0.8, 4.4))
    axes = [fig.add_subplot(1, len(items), i + 1, projection="3d") for i in range(len(items))]
    cmap = colormaps["RdYlGn"]
    lo_all, hi_all = None, None
    for i, (ax, m) in enumerate(zip(axes, items, strict=True)):
        v, f = np.asarray(m.vertices, float), np.asarray(m.faces)
        if box is not None:
            c = v[f].mean(axis=1)
            f = f[np.all((c >= box[0]) & (c <= box[1]), axis=1)]
            if f.shape[0] == 0:
                raise ValueError(f"mesh {i} has no triangle inside the box")
        q = triangle_quality(v, f)[color]
        tri = v[f]
        coll = Poly3DCollection(
            tri, facecolors=cmap(np.clip(q / top, 0, 1)), edgecolors="k", linewidths=0.08
        )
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
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig.colorbar(
        ScalarMappable(Normalize(0, top), cmap), ax=axes, shrink=0.6, label=_QUALITY[color]
    )
    return fig
