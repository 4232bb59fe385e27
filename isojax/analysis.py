"""Statistics of surface point sets: neighbourhood sizes, pair correlation, blue-noise spectra.

The measurements of the paper's Fig. 4–5 (neighbourhood sizes), Fig. 8
(gap-filling convergence: ``PoissonDiskInfo.fragments``) and Fig. 9
(differential domain analysis, Wei and Wang 2011). Everything takes world
coordinates and returns numpy arrays; nothing here draws (see ``isojax.plot``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .examples import _check_positive

__all__ = [
    "neighbourhood_sizes",
    "pair_correlation",
    "estimate_normals",
    "dda_spectrum",
    "radial_profile",
    "Spectrum",
]


def _points(points, what="points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what} must have shape (n, 3), got {p.shape}")
    if p.shape[0] < 2:
        raise ValueError(f"{what} needs at least 2 points, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} contain NaN or infinite values")
    return p


def neighbourhood_sizes(points, radius: float) -> np.ndarray:
    """Number of *other* points within ``radius`` of each point, (n,) int.

    The paper's Fig. 4–5 colour samples by it: for unbiased i.i.d. samples it
    is Binomial with mean ``(n - 1) * (area within radius) / A`` away from the
    surface's boundary, the same everywhere.
    """
    p = _points(points)
    r = _check_positive("radius", radius)
    tree = cKDTree(p)
    return tree.query_ball_point(p, r, return_length=True, workers=-1).astype(np.int64) - 1


def pair_correlation(points, area: float, r_max: float, bins: int = 50):
    """Pair correlation ``g(rho)`` of points on a surface of the given area.

    ``g`` = pairs at a distance in ``[rho, rho + d)`` over their expected number
    ``n (n - 1) / (2 A) * pi ((rho + d)^2 - rho^2)``: 1 for i.i.d. uniform
    points (for ``rho`` small against the curvature radii and ignoring the
    surface's boundary), 0 below ``r`` for a Poisson-disk set.
    Returns the bin edges (bins + 1,) and ``g`` (bins,).
    """
    p = _points(points)
    area = _check_positive("area", area)
    r_max = _check_positive("r_max", r_max)
    pairs = cKDTree(p).query_pairs(r_max, output_type="ndarray")
    d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
    edges = np.linspace(0.0, r_max, int(bins) + 1)
    count = np.histogram(d, edges)[0]
    n = p.shape[0]
    expect = 0.5 * n * (n - 1) / area * math.pi * np.diff(edges**2)
    return edges, count / expect


def estimate_normals(points, k: int = 12) -> np.ndarray:
    """Unit normals (n, 3) by local PCA of the ``k`` nearest points (sign arbitrary)."""
    p = _points(points)
    k = int(min(max(k, 3), p.shape[0]))
    _, j = cKDTree(p).query(p, k=k, workers=-1)
    nb = p[j] - p[j].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    return np.linalg.eigh(cov)[1][:, :, 0]


def _tangent_frame(normals: np.ndarray):
    """Two unit tangents (n, 3) each, orthogonal to the normals, chosen per point."""
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    axis = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    t1 = np.cross(n, axis)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


class Spectrum(NamedTuple):
    """A 2-D power spectrum on a square grid of frequencies (cycles per world unit)."""

    freq: np.ndarray  # (m,) frequencies along each axis
    power: np.ndarray  # (m, m) P(fx, fy)
    spacing: float  # mean sample spacing sqrt(A / n) used to scale frequencies


def dda_spectrum(
    points,
    normals=None,
    *,
    area: float | None = None,
    radius: float | None = None,
    window: str | None = "gaussian",
    freq_max: float = 3.0,
    size: int = 48,
    chunk: int = 1 << 20,
) -> Spectrum:
    """Differential domain analysis (Wei and Wang 2011) of points on a surface.

    ``P(f) = (1/n) sum_j sum_k w(d_jk) cos(2 pi f . d_jk)`` over the differentials
    ``d_jk`` from each point ``j`` to its neighbours ``k`` within ``radius``
    (including ``k = j``), projected onto the tangent plane at ``j``. On a plane
    with ``window=None`` and a radius that reaches every pair this is exactly the
    2-D periodogram ``|sum_k exp(2 pi i f . x_k)|^2 / n``; i.i.d. points give
    ``P = 1`` (white noise), Poisson-disk sets ``P ~ 0`` at low frequencies.

    Parameters
    ----------
    points : (n, 3) world coordinates
    normals : (n, 3), optional; estimated by local PCA if omitted
    area : surface area (default: the convex hull is not it, so it is required
        unless ``radius`` is given; used for the mean spacing ``sqrt(A / n)``)
    radius : neighbourhood radius (default 5 mean spacings)
    window : ``"gaussian"`` (weights ``exp(-d^2 / (2 (radius/3)^2))``, which keeps
        the truncation from ringing; its own transform adds a narrow peak at
        ``f = 0``, so read spectra from about ``f r̄ > 0.3``) or None
    freq_max, size : the grid is ``size x size`` frequencies in
        ``[-freq_max, freq_max]`` mean-spacing units
    """
    p = _points(points)
    n = p.shape[0]
    if area is None and radius is None:
        raise ValueError("give the surface area (area=...) or a neighbourhood radius")
    spacing = math.sqrt(_check_positive("area", area) / n) if area is not None else radius / 5.0
    radius = 5.0 * spacing if radius is None else _check_positive("radius", radius)
    if window not in ("gaussian", None):
        raise ValueError(f"window must be 'gaussian' or None, got {window!r}")
    nrm = estimate_normals(p) if normals is None else np.asarray(normals, np.float64)
    if nrm.shape != p.shape or not np.all(np.isfinite(nrm)):
        raise ValueError(f"normals must be finite with the points' shape {p.shape}")
    t1, t2 = _tangent_frame(nrm)
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    # both directions of each pair, each projected at its own base point j
    j = np.concatenate([pairs[:, 0], pairs[:, 1]])
    k = np.concatenate([pairs[:, 1], pairs[:, 0]])
    d = p[k] - p[j]
    uv = np.stack([np.einsum("ij,ij->i", d, t1[j]), np.einsum("ij,ij->i", d, t2[j])], axis=1)
    if window == "gaussian":
        w = np.exp(-np.sum(d * d, axis=1) / (2.0 * (radius / 3.0) ** 2))
    else:
        w = np.ones(d.shape[0])
    freq = np.linspace(-freq_max, freq_max, int(size)) / spacing
    fx, fy = np.meshgrid(freq, freq, indexing="ij")
    f = np.stack([fx.ravel(), fy.ravel()], axis=1)
    acc = np.zeros(f.shape[0])
    step = max(1, chunk // f.shape[0])
    for s in range(0, uv.shape[0], step):
        phase = 2.0 * math.pi * (uv[s : s + step] @ f.T)
        acc += w[s : s + step] @ np.cos(phase)
    power = (n + acc) / n  # the k = j terms contribute 1 each
    return Spectrum(freq=freq, power=power.reshape(fx.shape), spacing=spacing)


def radial_profile(spec: Spectrum, bins: int = 24):
    """Radial mean and anisotropy (dB) of a spectrum.

    Returns ``(f, mean, anisotropy)``: ``f`` the annulus centres in mean-spacing
    units, ``mean`` the average power in each annulus and ``anisotropy`` =
    ``10 log10(var / mean^2)`` over it (0 dB for a single periodogram of white
    noise; the windowed DDA averages over neighbourhoods, so it is far lower).
    """
    fx, fy = np.meshgrid(spec.freq, spec.freq, indexing="ij")
    rho = np.hypot(fx, fy) * spec.spacing
    edges = np.linspace(0.0, float(np.abs(spec.freq).max() * spec.spacing), int(bins) + 1)
    idx = np.digitize(rho.ravel(), edges) - 1
    ok = (idx >= 0) & (idx < bins)
    pw = spec.power.ravel()[ok]
    idx = idx[ok]
    cnt = np.bincount(idx, minlength=bins).astype(float)
    s1 = np.bincount(idx, weights=pw, minlength=bins)
    s2 = np.bincount(idx, weights=pw * pw, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / cnt
        var = s2 / cnt - mean**2
        aniso = 10.0 * np.log10(np.maximum(var, 1e-300) / mean**2)
    return 0.5 * (edges[1:] + edges[:-1]), mean, aniso
