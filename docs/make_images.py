"""Render the README's pictures offscreen: python docs/make_images.py (needs ../shared/data)."""

from pathlib import Path

import jax
import numpy as np

import isojax
from isojax import analysis, plot

OUT = Path(__file__).parent / "images"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def main():
    OUT.mkdir(exist_ok=True)
    vol = isojax.load(DATA / "bunny_ct_half.nrrd")
    surf = isojax.isosurface(vol, 1000.0)
    pd, info = isojax.poisson_disk(jax.random.key(0), surf, radius=0.012)
    shown = pd.points * np.array([1.0, 1.0, -1.0])  # the scan's z points down
    fig = plot.samples(
        shown,
        shown[:, 2] - shown[:, 2].min(),
        size=0.6,
        cmap="copper",
        title=f"{len(pd):,} maximal Poisson-disk samples, r = 0.012 of the scan's box",
        label="height above the lowest sample (mm)",
    )
    ax = fig.axes[0]
    ax.view_init(elev=10, azim=-75)
    ax.set_axis_off()
    fig.savefig(OUT / "bunny_mps.png", dpi=110, bbox_inches="tight")
    spec = analysis.dda_spectrum(
        pd.points,
        None,
        area=float(isojax.integrate(jax.random.key(1), surf, 1 << 20).value),
        size=40,
    )
    plot.spectrum(spec, title="DDA spectrum of the bunny's Poisson-disk set").savefig(
        OUT / "bunny_spectrum.png", dpi=80
    )
    headsq_meshes()
    return len(pd), info.maximal


def headsq_meshes():
    """Marching cubes vs Poisson-disk + restricted Delaunay on the CT head, around the ear."""
    import trimesh
    from skimage.measure import marching_cubes

    vol = isojax.load(DATA / "headsq.nrrd")
    surf = isojax.isosurface(vol, 500.0)
    pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.012)
    mesh = isojax.restricted_delaunay(pd, surf, inside="above")
    v, f, _, _ = marching_cubes(
        np.asarray(vol.values, np.float32),
        500.0,
        spacing=tuple(vol.spacing),
        gradient_direction="ascent",
    )
    mc = trimesh.Trimesh(v + vol.origin, f, process=False)
    p = mesh.vertices
    ear = p[p[:, 0] < p[:, 0].min() + 25].mean(axis=0)  # the head's -x side
    box = (ear - [30, 45, 45], ear + [30, 45, 45])
    fig = plot.meshes(
        mc,
        mesh,
        box=box,
        view=(15, 200),
        titles=[
            f"marching cubes ({len(mc.vertices):,} vertices)",
            f"isojax: Poisson-disk + restricted Delaunay ({len(mesh.vertices):,})",
        ],
    )
    fig.savefig(OUT / "headsq_meshes.png", dpi=80, bbox_inches="tight")


if __name__ == "__main__":
    main()
