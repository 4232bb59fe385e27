"""Argument checks shared by the public entry points.

Validate in Python, compute in jit (house style): every public function calls
these eagerly and raises ``TypeError``/``ValueError`` with a sentence a user
understands, before anything is traced or compiled.
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from . import _kernels as K
from .surface import EmptySurfaceError, Isosurface


def check_options(weights: str, regions: str, tiles: int) -> int:
    if weights not in K.WEIGHTS:
        raise ValueError(f"weights must be one of {K.WEIGHTS}, got {weights!r}")
    if regions not in K.REGIONS:
        raise ValueError(f"regions must be one of {K.REGIONS}, got {regions!r}")
    if isinstance(tiles, bool) or not isinstance(tiles, int | np.integer) or not 1 <= tiles <= 16:
        raise ValueError(f"tiles must be an integer in [1, 16], got {tiles!r}")
    return int(tiles) if regions == "tiles" else 1


def check_surface(surf) -> None:
    if not isinstance(surf, Isosurface):
        raise TypeError(f"expected an isojax.Isosurface, got {type(surf).__name__}")
    if isinstance(surf.corners, jax.core.Tracer):
        raise TypeError(
            "sample() draws a data-dependent number of proposals and cannot run under "
            "jit/vmap; use isojax.integrate for traced surfaces"
        )
    if bool(surf.overflow):
        raise ValueError("the isosurface table overflowed its capacity: rebuild it larger")
    if surf.is_empty:
        raise EmptySurfaceError(
            f"the isosurface F = {float(surf.level):g} has no boundary cells (the level is "
            "outside the volume's value range, or the volume is constant): nothing to sample"
        )


def check_key(key) -> jax.Array:
    if not isinstance(key, jax.Array):
        raise TypeError(
            f"key must be a JAX PRNG key (jax.random.key(seed)), got {type(key).__name__}"
        )
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"expected a single key, got a key array of shape {key.shape}")
        return key
    if key.dtype == jnp.uint32 and key.shape == (2,):  # legacy jax.random.PRNGKey
        return jax.random.wrap_key_data(key)
    raise TypeError("key must be a JAX PRNG key, e.g. jax.random.key(0)")


def ram_bytes() -> int:
    """Physical memory of this machine (1 TiB if the OS will not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 40


def check_n(n, what="n") -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise TypeError(f"{what} must be a positive integer, got {n!r}")
    n = int(n)
    if n <= 0:
        raise ValueError(f"{what} must be a positive integer, got {n}")
    need = n * 3 * 4 * 2
    ram = ram_bytes()
    if need > 0.5 * ram:
        raise ValueError(
            f"{what}={n} points need about {need / 2**30:.1f} GiB, more than half of this "
            f"machine's {ram / 2**30:.1f} GiB: ask for fewer or sample in pieces"
        )
    return n


def check_density(density):
    if density is not None and not callable(density):
        raise TypeError("density must be a function p -> value in [0, 1] of a point p (3,)")
    return density


def check_density_values(phi, codes) -> None:
    """Raise if the density left [0, 1] at a point on the surface."""
    if isinstance(phi, tuple):
        return
    v = K.to_numpy(phi)[codes > 0]
    if not np.all((v >= 0) & (v <= 1)):
        bad = v[~((v >= 0) & (v <= 1))][0]
        raise ValueError(
            f"density returned {float(bad):g} on the surface, outside [0, 1]: scale it into "
            "[0, 1], e.g. density=lambda p: f(p) / f_max"
        )


def check_radius(radius, name: str = "radius", unit: str = "normalised unit") -> float:
    if isinstance(radius, bool):
        raise TypeError(f"{name} must be a positive number, got {radius!r}")
    try:
        r = float(radius)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a positive number, got {radius!r}") from e
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"{name} must be a positive finite number ({unit}), got {r}")
    return r


def check_inside(inside, surf) -> str:
    """``"below"`` or ``"above"``; ``"auto"`` is the guess that :func:`isojax.isosurface`
    made from the volume's border (``surf.inside``, as :func:`isojax.inside_of`)."""
    if inside not in ("auto", "below", "above"):
        raise ValueError(
            "inside must be 'auto' (guess from the volume's border), 'below' (F < level is "
            f"inside, e.g. signed distances) or 'above' (F > level, e.g. bone in CT), got "
            f"{inside!r}"
        )
    if inside != "auto":
        return inside
    guess = getattr(surf, "inside", None)
    if guess is None:
        raise ValueError(
            "inside='auto' needs the guess isojax.isosurface makes from the volume's border, "
            "and this table has none (built under jit, or by hand): pass inside='below' or "
            "'above', e.g. inside=isojax.inside_of(vol, level)"
        )
    return guess


def check_lam(lam) -> float:
    try:
        lam = float(lam)
    except (TypeError, ValueError) as e:
        raise TypeError(f"lam must be a number >= 1, got {lam!r}") from e
    if not (math.isfinite(lam) and lam >= 1):
        raise ValueError(f"lam must be a finite number >= 1 (radii lie in [r, lam r]), got {lam}")
    return lam


def check_integrand(n, f, params):
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ValueError(f"n must be a positive integer (static), got {n!r}")
    if f is not None and not callable(f):
        raise TypeError("f must be a function f(p, normal) -> scalar")
    if params is not None:
        if f is None:
            raise ValueError("params are passed to f(p, normal, params): give f as well")
        for leaf in jax.tree_util.tree_leaves(params):
            if not jnp.issubdtype(jnp.result_type(leaf), jnp.inexact):
                raise TypeError(
                    f"params must be a pytree of floating-point arrays, got a leaf of dtype "
                    f"{jnp.result_type(leaf)}"
                )


def check_integrate_options(weights: str, regions: str) -> None:
    if weights not in K.WEIGHTS:
        raise ValueError(f"weights must be one of {K.WEIGHTS}, got {weights!r}")
    if regions not in ("bbox", "face"):
        raise ValueError(f"integrate supports regions 'bbox' or 'face', got {regions!r}")
