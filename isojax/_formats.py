"""Output formats that imaging and FEM tools read: VTK PolyData (legacy ``.vtk`` and
XML ``.vtp``, written here), PLY point clouds, and through meshio (the ``mesh``
extra) ``.vtu``, Gmsh ``.msh`` and Abaqus ``.inp``.

Every file goes through :mod:`isojax._atomic`: complete under its name, or absent.
Coordinates are written as given (the scan's world coordinates, e.g. LPS or RAS
mm; see the README's units section). With ``space="RAS"`` or ``"LPS"``, the
formats 3D Slicer reads carry its coordinate-system tag (:mod:`isojax._space`):
``.vtk`` and ``.stl`` in the header line, ``.ply`` and ``.obj`` in a comment,
``.vtp`` as a ``SPACE`` string in the field data. ``.off``, ``.xyz``, ``.npz``
and the meshio formats have no place for it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._atomic import atomic_open, atomic_path
from ._space import tag as _tag

__all__ = ["MESHIO_FORMATS", "write_ply", "write_vtk", "write_vtp", "write_mesh"]

#: Mesh suffixes written through meshio, and meshio's name of each format.
MESHIO_FORMATS = {".vtu": "vtu", ".msh": "gmsh", ".inp": "abaqus"}


def _meshio():
    try:
        import meshio
    except ImportError as e:
        raise ImportError(
            "writing .vtu/.msh/.inp meshes needs meshio, which is not installed: "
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


def _field_data(space: str | None) -> str:
    """Slicer's ``SPACE`` field: a VTK string array, ASCII codes, NUL-terminated."""
    if _tag(space) is None:
        return ""
    codes = " ".join(str(b) for b in space.encode("ascii")) + " 0"
    return (
        '<FieldData><DataArray type="String" Name="SPACE" NumberOfTuples="1" '
        f'format="ascii">{codes}</DataArray></FieldData>\n'
    )


def write_vtp(path, points, faces=None, *, space: str | None = None, **point_data) -> None:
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
        f"<PolyData>\n{_field_data(space)}"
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


def _header(space: str | None) -> str:
    return "isojax output" + (f". {_tag(space)}" if _tag(space) else "")


def write_vtk(path, vertices, faces, *, space: str | None = None) -> None:
    """Legacy VTK PolyData, file version 4.2 (what Slicer writes; VTK < 9 cannot
    read 5.1), binary: double points, triangles as POLYGONS."""
    pts = np.asarray(vertices, np.float64).reshape(-1, 3)
    tri = np.asarray(faces, np.int64).reshape(-1, 3)
    if tri.size and (tri.min() < 0 or tri.max() >= len(pts)):
        raise ValueError(f"faces index vertices 0..{len(pts) - 1}, got {tri.min()}..{tri.max()}")
    cells = np.concatenate([np.full((len(tri), 1), 3), tri], axis=1).astype(">i4")
    with atomic_open(path) as f:
        f.write(f"# vtk DataFile Version 4.2\n{_header(space)}\nBINARY\n".encode("ascii"))
        f.write(f"DATASET POLYDATA\nPOINTS {len(pts)} double\n".encode("ascii"))
        f.write(pts.astype(">f8").tobytes() + b"\n")
        f.write(f"POLYGONS {len(tri)} {cells.size}\n".encode("ascii"))
        f.write(cells.tobytes() + b"\n")


def write_ply(path, points: np.ndarray, normals=None, *, space: str | None = None, **scalars):
    """Binary little-endian PLY point cloud: float x y z [nx ny nz] [scalars...]."""
    n = int(points.shape[0])
    names = list("xyz") + (["nx", "ny", "nz"] if normals is not None else []) + list(scalars)
    rec = np.empty(n, dtype=[(c, "<f4") for c in names])
    for i, c in enumerate("xyz"):
        rec[c] = points[:, i]
        if normals is not None:
            rec["n" + c] = normals[:, i]
    for name, values in scalars.items():
        rec[name] = values
    comment = f"comment {_tag(space)}\n" if _tag(space) else ""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by isojax\n"
        f"{comment}element vertex {n}\n"
        + "".join(f"property float {c}\n" for c in names)
        + "end_header\n"
    )
    with atomic_open(path) as f:
        f.write(header.encode("ascii"))
        rec.tofile(f)


def _trimesh_bytes(mesh, suffix: str, space: str | None) -> bytes:
    """trimesh's export, with Slicer's tag where the format has room for it."""
    tag = _tag(space)
    if suffix == ".obj":
        return mesh.export(file_type="obj", header=_header(space)).encode("utf-8")
    data = mesh.export(file_type=suffix[1:])
    data = data.encode("utf-8") if isinstance(data, str) else data
    if tag is None:
        return data
    if suffix == ".stl" and not data.startswith(b"solid"):  # binary: an 80-byte header
        return _header(space).encode("ascii").ljust(80, b"\0") + data[80:]
    if suffix == ".ply":
        end = data.index(b"\n", data.index(b"\nformat ") + 1) + 1  # after the format line
        return data[:end] + f"comment {tag}\n".encode("ascii") + data[end:]
    return data


def write_mesh(path, mesh, space: str | None = None) -> None:
    """A triangle mesh (trimesh) to ``path``, its format from the suffix: ``.vtk`` and
    ``.vtp`` here, :data:`MESHIO_FORMATS` through meshio, else trimesh's export.
    ``space`` ("RAS"/"LPS"): the coordinate system, tagged where the format allows."""
    suffix = Path(path).suffix.lower()
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if suffix == ".vtp":
        write_vtp(path, vertices, faces, space=space)
    elif suffix == ".vtk":
        write_vtk(path, vertices, faces, space=space)
    elif suffix in MESHIO_FORMATS:
        meshio = _meshio()
        m = meshio.Mesh(vertices, [("triangle", faces)])
        with atomic_path(path) as tmp:  # meshio writes by name: tell it the format
            meshio.write(str(tmp), m, file_format=MESHIO_FORMATS[suffix])
    else:
        data = _trimesh_bytes(mesh, suffix, space)
        with atomic_open(path) as f:
            f.write(data)
