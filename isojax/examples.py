"""Built-in synthetic volumes for tests, demos and benchmarks.

Every factory returns a :class:`~isojax.volume.Volume` with ``float32`` values.
Level 0 is the surface for the signed-distance examples (negative inside);
:data:`EXAMPLES` records each example's default isovalue.

The smooth examples (:func:`sphere`, :func:`torus`, :func:`genus3`,
:func:`gyroid`) live in the paper's normalised unit: the longest edge of the
bounding box is 1 (spacing ``1 / (n - 1)`` with ``n`` samples along the
longest axis) and the box is centred at the world origin
(``origin = -extent / 2``), so their world coordinates lie in
``[-0.5, 0.5]`` along the longest axis.

The single-cell examples (:func:`fig4_cube`, :func:`plane_cell`,
:func:`hyperbolic_cell`) are *not* normalised or centred: each is the unit cube
``[0, 1]^3`` (2 x 2 x 2 samples, spacing 1, origin 0). Their corner values are
listed in the corner order used throughout isojax::

    corner index c = dx + 2*dy + 4*dz,   dx, dy, dz in {0, 1}
    values[dx, dy, dz] = corner_values[c]

so corner 0 is ``(0, 0, 0)``, corner 1 is ``(1, 0, 0)``, corner 2 is
``(0, 1, 0)``, corner 4 is ``(0, 0, 1)`` and corner 7 is ``(1, 1, 1)``.

>>> from isojax import examples
>>> vol = examples.example("sphere", n=32)
>>> vol.shape, float(vol.scale)
((32, 32, 32), 1.0)
>>> examples.default_level("plane")
1.5
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from isojax.volume import Volume

__all__ = [
    "EXAMPLES",
    "default_level",
    "example",
    "fig4_cube",
    "genus3",
    "gyroid",
    "hyperbolic_cell",
    "plane_cell",
    "sphere",
    "torus",
]

#: Corner values of the paper's Fig. 4 cell, in corner order ``dx + 2*dy + 4*dz``.
FIG4_CORNERS = (-3.0, 3.0, 1.0, -1.0, 2.0, -1.0, 12.0, 1.0)


# --------------------------------------------------------------------------- helpers


def _check_n(n, name: str = "n", minimum: int = 2) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise TypeError(f"{name} must be an integer number of samples, got {n!r}")
    if n < minimum:
        raise ValueError(f"{name} must be at least {minimum} samples, got {n}")
    return int(n)


def _check_positive(name: str, x) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a number, got {x!r}") from e
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a positive finite number, got {x}")
    return x


def _unit_grid(shape: tuple[int, int, int]):
    """Centred, normalised grid for ``shape``.

    Returns
    -------
    coords : tuple of three 1-D float64 arrays, broadcastable as ``np.ogrid``
        World x (shape ``(nx, 1, 1)``), y (``(1, ny, 1)``), z (``(1, 1, nz)``).
    spacing : float
        ``1 / (max(shape) - 1)``, the same along every axis.
    origin : (3,) float64 array
        ``-extent / 2`` so that the box is centred at 0.
    """
    h = 1.0 / (max(shape) - 1)
    extent = (np.asarray(shape, dtype=np.float64) - 1.0) * h
    origin = -extent / 2.0
    axes = [origin[a] + np.arange(shape[a], dtype=np.float64) * h for a in range(3)]
    x = axes[0][:, None, None]
    y = axes[1][None, :, None]
    z = axes[2][None, None, :]
    return (x, y, z), h, origin


def _volume(values: np.ndarray, spacing, origin) -> Volume:
    return Volume(np.ascontiguousarray(values, dtype=np.float32), spacing=spacing, origin=origin)


def _unit_cell(corner_values) -> Volume:
    """2 x 2 x 2 unit-cube volume with ``values[dx, dy, dz] = corner_values[dx + 2*dy + 4*dz]``."""
    vals = np.asarray(corner_values, dtype=np.float64)
    # Fortran order makes the first index (dx) the fastest: c = dx + 2*dy + 4*dz.
    values = vals.reshape((2, 2, 2), order="F")
    return _volume(values, spacing=1.0, origin=0.0)


def _torus_sdf(x, y, z, R: float, r: float, cx: float = 0.0) -> np.ndarray:
    """Signed distance to a torus around the z axis through ``(cx, 0, 0)``."""
    q = np.sqrt((x - cx) ** 2 + y**2) - R  # (nx, ny, 1): 2-D, cheap
    return np.sqrt(q**2 + z**2) - r  # the only full 3-D temporaries


# --------------------------------------------------------------------------- smooth examples


def sphere(n: int = 64, radius: float = 0.4) -> Volume:
    """Signed distance to a sphere of ``radius`` centred in a cube.

    Parameters
    ----------
    n : int
        Samples per axis; the volume has shape ``(n, n, n)``.
    radius : float
        Sphere radius in the normalised unit (the cube's edge is 1, so the
        sphere lies inside the box for ``radius < 0.5``).

    Returns
    -------
    Volume
        ``float32`` values ``|p| - radius``; level 0 is the sphere, negative
        inside. Spacing ``1 / (n - 1)``, origin ``(-0.5, -0.5, -0.5)``.
    """
    n = _check_n(n)
    radius = _check_positive("radius", radius)
    (x, y, z), h, origin = _unit_grid((n, n, n))
    values = np.sqrt(x**2 + y**2 + z**2) - radius
    return _volume(values, h, origin)


def torus(n: int = 128, R: float = 0.3, r: float = 0.1) -> Volume:
    """Signed distance to a torus around the z axis, centred in a cube.

    Parameters
    ----------
    n : int
        Samples per axis; the volume has shape ``(n, n, n)``.
    R : float
        Distance from the centre to the tube's centre line (normalised unit).
    r : float
        Tube radius (normalised unit). The surface stays inside the box for
        ``R + r < 0.5``.

    Returns
    -------
    Volume
        ``float32`` values ``sqrt((sqrt(x^2 + y^2) - R)^2 + z^2) - r``; level 0
        is the torus (genus 1), negative inside.
    """
    n = _check_n(n)
    R = _check_positive("R", R)
    r = _check_positive("r", r)
    (x, y, z), h, origin = _unit_grid((n, n, n))
    return _volume(_torus_sdf(x, y, z, R, r), h, origin)


def genus3(n: int = 128) -> Volume:
    """A genus-3 solid: the union of three overlapping tori in a row along x.

    The tori have ``R = 0.17``, ``r = 0.06`` and centres at
    ``x = -0.3, 0, 0.3`` in *design units*; neighbouring tori overlap so
    the union (the minimum of the three signed distances) is one solid with
    three handles. The row is 1.06 design units long, so the whole design is
    scaled by ``1 / 1.2`` to leave a margin inside the normalised box (whose
    longest edge, along x, is 1): in world units the centres are at
    ``x = -0.25, 0, 0.25``, ``R = 0.1417`` and ``r = 0.05``.

    Parameters
    ----------
    n : int
        Samples along x. The volume has shape
        ``(n, ceil(0.55 n), ceil(0.25 n))``; the surface stays at least about
        0.05 (world units) away from every face of the box.

    Returns
    -------
    Volume
        ``float32`` values, the union's signed distance (exact outside, a
        bound inside) in world units; level 0 is the surface, negative inside.
    """
    n = _check_n(n, minimum=8)
    shape = (n, math.ceil(0.55 * n), math.ceil(0.25 * n))
    (x, y, z), h, origin = _unit_grid(shape)
    s = 1.0 / 1.2
    R, r = 0.17 * s, 0.06 * s
    values = _torus_sdf(x, y, z, R, r, cx=-0.3 * s)
    for cx in (0.0, 0.3 * s):
        np.minimum(values, _torus_sdf(x, y, z, R, r, cx=cx), out=values)
    return _volume(values, h, origin)


def gyroid(n: int = 64, periods: float = 2.0) -> Volume:
    """The gyroid ``sin x cos y + sin y cos z + sin z cos x`` in a cube.

    Parameters
    ----------
    n : int
        Samples per axis; the volume has shape ``(n, n, n)``.
    periods : float
        Number of periods of the trigonometric functions across the box: world
        coordinates are scaled by ``2 pi periods`` (the box edge is 1).

    Returns
    -------
    Volume
        ``float32`` values in ``[-1.5, 1.5]``; level 0 is the gyroid, which is
        cut by the box (an open surface with boundary on the box faces).
    """
    n = _check_n(n)
    periods = _check_positive("periods", periods)
    (x, y, z), h, origin = _unit_grid((n, n, n))
    k = 2.0 * np.pi * periods
    x, y, z = k * x, k * y, k * z
    values = np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z)
    values += np.sin(z) * np.cos(x)
    return _volume(values, h, origin)


# --------------------------------------------------------------------------- single cells


def fig4_cube() -> Volume:
    """The single trilinear cell of the paper's Fig. 4 (level 0).

    A 2 x 2 x 2 volume, the unit cube ``[0, 1]^3`` (spacing 1, origin 0; not
    normalised or centred). Its corner values, in corner order
    ``c = dx + 2*dy + 4*dz`` with ``dx, dy, dz`` in ``{0, 1}``, are::

        c:      0   1   2   3   4   5   6   7
        value: -3   3   1  -1   2  -1  12   1

    i.e. ``values[dx, dy, dz] = FIG4_CORNERS[dx + 2*dy + 4*dz]``; for example
    ``values[1, 1, 0] = -1`` (corner 3) and ``values[0, 1, 1] = 12`` (corner 6).

    Returns
    -------
    Volume
        ``float32`` values, shape ``(2, 2, 2)``.
    """
    return _unit_cell(FIG4_CORNERS)


def plane_cell() -> Volume:
    """Unit cube with corner values ``x + y + z``; level 1.5 is the plane ``x + y + z = 1.5``.

    Returns
    -------
    Volume
        ``float32`` values, shape ``(2, 2, 2)``, spacing 1, origin 0; the
        trilinear interpolant is exactly ``x + y + z`` inside the cell.
    """
    d = np.arange(2, dtype=np.float64)
    return _volume(d[:, None, None] + d[None, :, None] + d[None, None, :], 1.0, 0.0)


def hyperbolic_cell() -> Volume:
    """Unit cube with corner values ``x * y``; level 0.25 is the cylinder ``xy = 0.25``.

    Returns
    -------
    Volume
        ``float32`` values, shape ``(2, 2, 2)``, spacing 1, origin 0; the
        trilinear interpolant is exactly ``x * y`` (independent of z), so the
        level-0.25 surface is a hyperbolic cylinder along z.
    """
    d = np.arange(2, dtype=np.float64)
    values = np.broadcast_to(d[:, None, None] * d[None, :, None], (2, 2, 2))
    return _volume(values, 1.0, 0.0)


# --------------------------------------------------------------------------- registry

#: Example name -> (factory, default isovalue).
EXAMPLES: dict[str, tuple[Callable[..., Volume], float]] = {
    "sphere": (sphere, 0.0),
    "torus": (torus, 0.0),
    "genus3": (genus3, 0.0),
    "gyroid": (gyroid, 0.0),
    "fig4": (fig4_cube, 0.0),
    "plane": (plane_cell, 1.5),
    "hyperbolic": (hyperbolic_cell, 0.25),
}


def _lookup(name: str) -> tuple[Callable[..., Volume], float]:
    try:
        return EXAMPLES[name]
    except (KeyError, TypeError):
        valid = ", ".join(sorted(EXAMPLES))
        raise ValueError(f"unknown example {name!r}; valid names are: {valid}") from None


def example(name: str, **kwargs) -> Volume:
    """Build the built-in example ``name``.

    Parameters
    ----------
    name : str
        One of the keys of :data:`EXAMPLES`: ``"sphere"``, ``"torus"``,
        ``"genus3"``, ``"gyroid"``, ``"fig4"``, ``"plane"``, ``"hyperbolic"``.
    **kwargs
        Passed to the factory (e.g. ``n=32`` for the smooth examples).

    Returns
    -------
    Volume

    Raises
    ------
    ValueError
        If ``name`` is not a known example.
    """
    factory, _ = _lookup(name)
    return factory(**kwargs)


def default_level(name: str) -> float:
    """The isovalue at which example ``name`` shows its intended surface.

    Raises
    ------
    ValueError
        If ``name`` is not a known example.
    """
    _, level = _lookup(name)
    return float(level)
