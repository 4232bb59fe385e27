"""isojax: unbiased sampling, integration and meshing of trilinear isosurfaces in JAX."""

import importlib

from . import chunked, examples
from ._allocator import keep_freed_memory
from ._cache import enable_compilation_cache
from .gradients import Gradient
from .integrate import Estimate, integrate, integrate_grad
from .io import load, load_raw
from .sampling import RegionTable, SampleInfo, region_table, sample, sample_with_normals
from .surface import EmptySurfaceError, Isosurface, isosurface
from .volume import Volume

# Imported on first use (PEP 562): they bring numba, scipy.spatial, trimesh and
# scikit-image, which a sampling or integration run never needs (cold start).
_LAZY = {
    "analysis": ("analysis", None),
    "scale": ("scale", None),
    "close_surface": ("delaunay", "close_surface"),
    "inside_of": ("delaunay", "inside_of"),
    "restricted_delaunay": ("delaunay", "restricted_delaunay"),
    "Coverage": ("poisson", "Coverage"),
    "PoissonDisk": ("poisson", "PoissonDisk"),
    "PoissonDiskInfo": ("poisson", "PoissonDiskInfo"),
    "coverage": ("poisson", "coverage"),
    "expected_count": ("poisson", "expected_count"),
    "radius_for_count": ("poisson", "radius_for_count"),
    "poisson_disk": ("poisson", "poisson_disk"),
    "marching_cubes": ("quality", "marching_cubes"),
    "mesh_quality": ("quality", "mesh_quality"),
    "point_mesh_distance": ("quality", "point_mesh_distance"),
    "triangle_quality": ("quality", "triangle_quality"),
    "mesh_sdf": ("sdf", "mesh_sdf"),
    "RemovedParts": ("islands", "RemovedParts"),
    "remove_small_parts": ("islands", "remove_small_parts"),
    "curvature_radius": ("sizing", "curvature_radius"),
    "surface_topology": ("topology", "surface_topology"),
    "to_pyvista": ("_pyvista", "to_pyvista"),  # pyvista itself only inside the function
}


def __getattr__(name):
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'isojax' has no attribute {name!r}") from None
    mod = importlib.import_module(f".{module}", __name__)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


__version__ = "0.1.0"

__all__ = [
    "analysis",
    "chunked",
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
    "enable_compilation_cache",
    "coverage",
    "curvature_radius",
    "examples",
    "expected_count",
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
    "radius_for_count",
    "region_table",
    "remove_small_parts",
    "restricted_delaunay",
    "sample",
    "sample_with_normals",
    "scale",
    "surface_topology",
    "to_pyvista",
    "triangle_quality",
]
