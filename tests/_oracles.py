"""Independent references for the statistical tests (no isojax code inside)."""

import numpy as np
from scipy import stats
from skimage.measure import marching_cubes


def trilinear(corners, x, y, z):
    """Trilinear interpolant of a unit cell, corners indexed dx + 2 dy + 4 dz."""
    c = np.asarray(corners, float)
    out = 0.0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                wx = x if dx else 1 - x
                wy = y if dy else 1 - y
                wz = z if dz else 1 - z
                out = out + c[dx + 2 * dy + 4 * dz] * wx * wy * wz
    return out


def reference_bin_areas(corners, level, bins=2, res=193, scale=(1.0, 1.0, 1.0)):
    """Area of {F = level} in each of bins^3 sub-boxes of the unit cell.

    Marching cubes on a fine sampling of the same trilinear function; each
    triangle goes to the sub-box of its centroid. Error O(1/res) at bin borders.
    ``scale``: the cell's edge lengths in world units (areas then in world units).
    """
    g = np.linspace(0.0, 1.0, res)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    f = trilinear(corners, x, y, z)
    h = 1.0 / (res - 1)
    verts, faces, _, _ = marching_cubes(f, level, spacing=(h, h, h))
    tri = verts[faces]
    world = tri * np.asarray(scale, float)
    area = 0.5 * np.linalg.norm(
        np.cross(world[:, 1] - world[:, 0], world[:, 2] - world[:, 0]), axis=1
    )
    cen = tri.mean(axis=1)
    return np.bincount(bin_index(cen, bins), weights=area, minlength=bins**3)


def bin_index(points, bins):
    ijk = np.clip((np.asarray(points) * bins).astype(int), 0, bins - 1)
    return ijk[:, 0] + bins * (ijk[:, 1] + bins * ijk[:, 2])


def chi_square_p(counts, ref_area, min_frac=0.005):
    """p-value of observed bin counts against expected counts ∝ reference areas."""
    counts = np.asarray(counts, float)
    p = np.asarray(ref_area, float) / np.sum(ref_area)
    big = p > min_frac
    obs = np.append(counts[big], counts[~big].sum())
    exp = np.append(p[big], p[~big].sum()) * counts.sum()
    keep = exp > 0
    return stats.chisquare(obs[keep], exp[keep]).pvalue


def project_one_face(rng, corners, level, n, axis=2):
    """A biased sampler (negative control): uniform on one face, solved along ``axis``."""
    c = np.asarray(corners, float) - level
    out, got = [], 0
    for _ in range(1000):
        u, v = rng.random(4 * n), rng.random(4 * n)
        pts = [u, v]
        pts.insert(axis, np.zeros_like(u))
        a = trilinear(c, *pts)
        pts[axis] = np.ones_like(u)
        b = trilinear(c, *pts) - a
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -a / b
        ok = (t >= 0) & (t < 1)
        pts[axis] = t
        out.append(np.stack(pts, axis=1)[ok])
        got += int(ok.sum())
        if got >= n:
            return np.concatenate(out)[:n]
    raise RuntimeError("the surface has (almost) no graph along this axis")
