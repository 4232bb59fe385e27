"""Output formats that imaging and FEM tools read: VTK PolyData (``.vtp``, written
here), and through meshio (the ``mesh`` extra) legacy VTK ``.vtk``, ``.vtu``, Gmsh
``.msh`` and Abaqus ``.inp``.

Every file goes through :mod:`isojax._atomic`: complete under its name, or absent.
Coordinates are written as given (the scan's world coordinates, e.g. LPS or RAS
mm; see the README's units section).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._atomic import atomic_open, atomic_path

__all__ = ["MESHIO_FORMATS", "write_vtp", "write_mesh"]

#: Mesh suffixes written through meshio, and meshio's name of each format.
MESHIO_FORMATS = {".vtk": "vtk", ".vtu": "vtu", ".msh": "gmsh", ".inp": "abaqus"}


def _meshio():
    try:
        import meshio
    except ImportError as e:
        raise ImportError(
            "writing .vtk/.vtu/.msh/.inp meshes needs meshio, which is not installed: "
            "pip install 'isojax[mesh]' (or pip install meshio)"
        ) from e
    return meshio


def _array(name: str, values: np.ndarray, kind: str) -> str:
    values = np.asarray(values)
    comps = 1 if values.ndim == 1 else values.shape[1]
    body = " ".join(repr(float(x)) if kind == "Float64" else str(int(x)) for x in values.ravel())
    return (
        f'<DataArray type="{kind}" Name="{name}" NumberOfComponents="{comps}" '
        f'format="ascii">{body}</DataArray>'
    )


def write_vtp(path, points, faces=None, **point_data) -> None:
    """VTK XML PolyData: triangles ``faces`` (k, 3), or the points as vertices if
    ``faces`` is None, with ``point_data`` arrays ((n,) or (n, c)) per point."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    n = pts.shape[0]
    if faces is None:
        conn, cell, tag = np.arange(n), 1, "Verts"
    else:
        conn, cell, tag = np.asarray(faces, np.int64).reshape(-1, 3), 3, "Polys"
    k = conn.shape[0]
    offsets = np.arange(1, k + 1) * cell
    data = "".join(
        _array(name, np.asarray(v, np.float64), "Float64") for name, v in point_data.items()
    )
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian">\n'
        "<PolyData>\n"
        f'<Piece NumberOfPoints="{n}" NumberOfVerts="{k if tag == "Verts" else 0}" '
        f'NumberOfLines="0" NumberOfStrips="0" NumberOfPolys="{k if tag == "Polys" else 0}">\n'
        f"<PointData>{data}</PointData>\n"
        f"<Points>{_array('Points', pts, 'Float64')}</Points>\n"
        f"<{tag}>{_array('connectivity', conn.ravel(), 'Int64')}"
        f"{_array('offsets', offsets, 'Int64')}</{tag}>\n"
        "</Piece>\n</PolyData>\n</VTKFile>\n"
    )
    with atomic_open(path) as f:
        f.write(text.encode("ascii"))


def write_mesh(path, mesh) -> None:
    """A triangle mesh (trimesh) to ``path``, its format from the suffix:
    ``.vtp`` here, :data:`MESHIO_FORMATS` through meshio, else trimesh's export."""
    suffix = Path(path).suffix.lower()
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if suffix == ".vtp":
        write_vtp(path, vertices, faces)
    elif suffix in MESHIO_FORMATS:
        meshio = _meshio()
        m = meshio.Mesh(vertices, [("triangle", faces)])
        with atomic_path(path) as tmp:  # meshio writes by name: tell it the format
            meshio.write(str(tmp), m, file_format=MESHIO_FORMATS[suffix])
    else:
        with atomic_open(path) as f:
            mesh.export(file_obj=f, file_type=suffix[1:])
