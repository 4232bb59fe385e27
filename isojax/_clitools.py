"""Command-line helpers for scans: radii with a unit (``-r 2mm``), the check for an
oversized radius, the output's coordinate system (``--space``), and the report of
``isojax info VOLUME``.

Nothing here prints: :mod:`isojax.cli` prints what these functions return, and
reports their ``ValueError`` as ``isojax: error: ...``.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

__all__ = ["parse_radius", "world_radius", "output_space", "to_space", "describe", "INFO_RADII"]

#: Fewer expected samples than this: the radius is taken for a unit mistake.
MIN_SAMPLES = 20
#: The sample count that the error for an oversized radius suggests a radius for.
SUGGEST_SAMPLES = 10_000


class Radius(float):
    """A ``-r`` value: a float, with ``world`` true for a number given with ``mm``."""

    world: bool = False


def parse_radius(text: str) -> Radius:
    """``-r 0.01`` (normalised unit) or ``-r 2mm`` (world units, the volume's mm)."""
    t = text.strip().lower()
    world = t.endswith("mm")
    num = t[:-2].strip() if world else t
    try:
        x = float(num)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number (normalised unit, longest box edge = 1) or a number with "
            f"'mm' (world units, e.g. 2mm), got {text!r}"
        ) from None
    r = Radius(x)
    r.world = world
    return r


def output_space(volume, space: str | None):
    """``(name, factors)``: the output's coordinate system (``"RAS"``, ``"LPS"`` or
    None when unknown) and the per-axis factors taking the volume's coordinates
    there (None: unchanged). ``space`` is ``--space`` (None: the scan's own). Call it
    after loading ``volume``, so that a missing or unreadable file is reported as such."""
    from . import _space

    src = _space.of_source(volume)
    if space is None:
        return src, None
    if src is None:
        raise ValueError(
            f"--space {space}: the coordinate system of {volume} is not known (NIfTI is "
            "RAS, DICOM LPS, NRRD the 'space' of its header; other files and the built-in "
            "examples have none), so there is nothing to convert from"
        )
    return space.upper(), _space.signs(src, space.upper())


def to_space(factors, points=None, normals=None, mesh=None):
    """Points, normals and a trimesh (in place) multiplied by ``factors``; a
    reflection (an odd number of -1) rewinds the faces so they stay outward."""
    if factors is None:
        return points, normals
    if mesh is not None:
        mesh.vertices = np.asarray(mesh.vertices, np.float64) * factors
        if np.prod(factors) < 0:
            mesh.faces = np.asarray(mesh.faces)[:, ::-1].copy()

    def scale(a):
        return None if a is None else (np.asarray(a) * factors).astype(np.asarray(a).dtype)

    return scale(points), scale(normals)


def world_radius(radius: Radius, vol, surf) -> float:
    """``-r`` in world units; an oversized one (too few samples) is refused, naming the
    unit and the radius that gives about :data:`SUGGEST_SAMPLES` samples."""
    import jax

    import isojax

    r = float(radius)
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"-r: the radius must be a positive finite number, got {radius}")
    r_world = r if radius.world else r * vol.scale
    if radius.world:
        given = f"-r {r:g}mm (world units)"
    else:
        given = f"-r {r:g} (normalised unit: 1 = the volume's longest box edge, {vol.scale:g} mm)"
    key = jax.random.key(0)
    expect = isojax.expected_count(key, surf, r_world / surf.scale)
    if expect < MIN_SAMPLES:
        best = isojax.radius_for_count(key, surf, SUGGEST_SAMPLES) * surf.scale
        raise ValueError(
            f"{given} is too large for this surface: it would give about {expect:.2g} "
            f"samples (at least {MIN_SAMPLES} needed). For about {SUGGEST_SAMPLES:,} "
            f"samples use -r {best:.3g}mm (world units) or -r {best / vol.scale:.3g} "
            "(normalised unit)"
        )
    return r_world


#: Normalised radii that ``isojax info`` reports (the paper quotes 0.005 .. 0.010).
INFO_RADII = (0.0025, 0.005, 0.01, 0.02)
#: Largest number of values that the histogram and Otsu's method look at (a strided
#: subsample beyond it: the levels are a suggestion, not a measurement).
HIST_MAX = 1 << 24
HIST_BINS = 24
BAR = 40


def _subsample(values: np.ndarray) -> tuple[np.ndarray, int]:
    step = 1
    while values.size / step**3 > HIST_MAX:
        step += 1
    return np.asarray(values[::step, ::step, ::step], np.float64).ravel(), step


def _histogram(v: np.ndarray, lo: float, hi: float) -> list[str]:
    counts, edges = np.histogram(v, bins=HIST_BINS, range=(lo, hi) if hi > lo else None)
    top = math.log1p(counts.max())
    width = max(len(f"{e:.5g}") for e in edges)
    lines = []
    for c, a, b in zip(counts, edges[:-1], edges[1:], strict=True):
        bar = "#" * (round(BAR * math.log1p(c) / top) if top > 0 else 0)
        lines.append(
            f"  {a:>{width}.5g} .. {b:>{width}.5g} | {bar:<{BAR}} {100 * c / v.size:5.1f}%"
        )
    return lines


def _levels(v: np.ndarray) -> list[tuple[str, float]]:
    """Suggested levels: Otsu's threshold, and the 3-class multi-Otsu pair."""
    from skimage.filters import threshold_multiotsu, threshold_otsu

    out = []
    if v.min() == v.max():
        return out
    out.append(("Otsu (2 classes)", float(threshold_otsu(v))))
    try:
        a, b = threshold_multiotsu(v, classes=3)
        out += [("multi-Otsu (3 classes), lower", float(a)), ("multi-Otsu, upper", float(b))]
    except ValueError:  # too few distinct values for three classes
        pass
    return out


def _orientation(vol) -> str:
    d = vol.direction
    if d is None:
        return "axis-aligned (identity direction)"
    if np.allclose(np.abs(d), np.round(np.abs(d))):
        kind = "axis permutation and flips" if np.linalg.det(d) < 0 else "axis permutation"
        if np.allclose(d, np.diag(np.diag(d))):
            kind = "flips of axes " + ", ".join("xyz"[i] for i in range(3) if d[i, i] < 0)
        return kind
    return "rotated" + (" with a reflection" if np.linalg.det(d) < 0 else "")


def _space_line(space: str | None) -> str:
    if space is None:
        return "space      not recorded in the file: outputs keep its coordinates, untagged"
    if space in ("RAS", "LPS"):
        return f"space      {space} mm: outputs are tagged SPACE={space} for 3D Slicer"
    return f"space      {space} mm; 3D Slicer's models know RAS and LPS: use --space ras or lps"


def describe(
    vol, name: str, key, level: float | None = None, radii=INFO_RADII, space: str | None = None
) -> str:
    """The text of ``isojax info``: geometry, coordinate system (``space``, see
    :mod:`isojax._space`), values, suggested levels and radii."""
    import isojax

    lo, hi = (float(x) for x in vol.value_range())
    v, step = _subsample(np.asarray(vol.values))
    sp = ", ".join(f"{s:g}" for s in vol.spacing)
    ext = ", ".join(f"{e:g}" for e in vol.extent)
    nx, ny, nz = vol.shape
    lines = [
        f"{name}",
        f"shape      {nx} x {ny} x {nz} [x, y, z], {vol.values.dtype}, {vol.values.size:,} samples",
        f"spacing    ({sp}) world units (the file's, e.g. mm); box edges ({ext})",
        f"unit       normalised radius 1 = the longest box edge = {vol.scale:g} world units",
        f"direction  {_orientation(vol)}",
        _space_line(space),
        "affine     voxel index (i, j, k, 1) -> world",
    ]
    lines += ["  " + row for row in np.array2string(vol.affine, precision=6).splitlines()]
    sub = "" if step == 1 else f", histogram of every {step}th sample per axis"
    lines += [
        f"values     [{lo:g}, {hi:g}], mean {v.mean():.6g}, median {np.median(v):.6g}{sub}",
        f"histogram  ({HIST_BINS} bins, bar length ~ log(1 + count))",
        *_histogram(v, lo, hi),
    ]
    levels = _levels(v)
    if not levels:
        lines.append("levels     the volume is constant: it has no isosurface")
        return "\n".join(lines)
    lines.append("levels     suggested (scikit-image):")
    for what, c in levels:
        side = isojax.inside_of(vol, c)
        lines.append(f"  --level {c:<12.6g} {what}; the solid is {side} it (inside={side})")
    c = levels[0][1] if level is None else float(level)
    surf = isojax.isosurface(vol, c)
    if surf.is_empty:
        lines.append(f"radii      the level {c:g} is outside [{lo:g}, {hi:g}]: no surface")
        return "\n".join(lines)
    lines.append(
        f"radii      at --level {c:g} ({surf.num_boundary_cells:,} boundary cells); "
        "maximal Poisson-disk sample counts (estimates):"
    )
    for r in radii:
        n = isojax.expected_count(key, surf, r)
        lines.append(f"  -r {r:<8g} = -r {f'{r * vol.scale:.4g}mm':<12} about {n:>12,.0f} samples")
    r10k = isojax.radius_for_count(key, surf, SUGGEST_SAMPLES)
    w10k = f"{r10k * vol.scale:.4g}mm"
    lines.append(f"  -r {r10k:<8.3g} = -r {w10k:<12} about {SUGGEST_SAMPLES:>12,} samples")
    return "\n".join(lines)


class Progress:
    """A tqdm bar fed with the cumulative point count."""

    def __init__(self, total: int | None):
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="pt", unit_scale=True, file=sys.stderr)
        self.done = 0

    def __call__(self, got: int) -> None:
        got = int(got)
        if got > self.done:
            self.bar.update(got - self.done)
            self.done = got

    def close(self) -> None:
        self.bar.close()
