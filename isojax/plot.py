"""Figures of samples, spectra and convergence (matplotlib, imported lazily).

Every function returns a :class:`matplotlib.figure.Figure` built without
``pyplot`` (no global state, nothing is shown); save it with
``fig.savefig(path)`` or display it in a notebook. Install with
``pip install 'isojax[plot]'``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["samples", "histogram", "spectrum", "convergence"]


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
