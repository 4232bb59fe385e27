"""isojax: unbiased sampling, integration and meshing of trilinear isosurfaces in JAX."""

from . import analysis, examples, scale
from ._allocator import keep_freed_memory
from .delaunay import close_surface, inside_of, restricted_delaunay
from .gradients import Gradient, integrate_grad
from .integrate import Estimate, integrate
from .io import load, load_raw
from .islands import RemovedParts, remove_small_parts
from .poisson import (
    Coverage,
    PoissonDisk,
    PoissonDiskInfo,
    coverage,
    curvature_radius,
    poisson_disk,
)
from .quality import marching_cubes, mesh_quality, point_mesh_distance, triangle_quality
from .sampling import RegionTable, SampleInfo, region_table, sample, sample_with_normals
from .sdf import mesh_sdf
from .surface import EmptySurfaceError, Isosurface, isosurface
from .volume import Volume

__version__ = "0.1.0"

__all__ = [
    "analysis",
    "close_surface",
    "Coverage",
    "Estimate",
    "Gradient",
    "EmptySurfaceError",
    "Isosurface",
    "PoissonDisk",
    "PoissonDiskInfo",
    "RegionTable",
    "RemovedParts",
    "SampleInfo",
    "Volume",
    "coverage",
    "curvature_radius",
    "examples",
    "inside_of",
    "integrate",
    "integrate_grad",
    "isosurface",
    "keep_freed_memory",
    "load",
    "load_raw",
    "marching_cubes",
    "mesh_quality",
    "mesh_sdf",
    "point_mesh_distance",
    "poisson_disk",
    "region_table",
    "remove_small_parts",
    "restricted_delaunay",
    "sample",
    "sample_with_normals",
    "scale",
    "triangle_quality",
]
