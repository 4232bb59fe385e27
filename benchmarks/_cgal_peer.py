"""CGAL Surface_mesher on a gray-level image, run as a child process by table2.py.

    python _cgal_peer.py IN.npz OUT.off

``IN.npz`` holds ``values`` (float32, indexed [x, y, z], the solid where ``values > iso``),
``spacing`` (3,), ``iso``, ``center`` (a point inside the solid, image coordinates: world
minus the volume's origin), ``bound`` (radius of a sphere around ``center`` enclosing the
surface), ``angle`` (degrees), ``radius_bound`` and ``distance_bound`` (world units). It
writes the mesh as OFF and prints one JSON line: seconds (make_surface_mesh alone), vertices.

It runs in its own process because the CGAL mesher can run for minutes and tens of GB on an
open surface (DESIGN §6): the parent kills it at a timeout. CGAL's image reader takes an
INRIMAGE file, which this writes (a 256-byte text header, then little-endian float32 with x
fastest); CGAL interpolates the image trilinearly, the same interpolant isojax samples.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_inr(path, values: np.ndarray, spacing) -> None:
    nx, ny, nz = values.shape
    header = (
        "#INRIMAGE-4#{\n"
        f"XDIM={nx}\nYDIM={ny}\nZDIM={nz}\nVDIM=1\nTYPE=float\nPIXSIZE=32 bits\nCPU=decm\n"
        f"VX={spacing[0]:.9g}\nVY={spacing[1]:.9g}\nVZ={spacing[2]:.9g}\n"
    )
    end = "##}\n"
    header = header + "\n" * (256 - len(header) - len(end)) + end
    assert len(header) == 256
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        # INRIMAGE stores x fastest: the Fortran order of an [x, y, z] array
        f.write(np.asarray(values, "<f4").ravel(order="F").tobytes())


def main(src: str, dst: str) -> None:
    from CGAL import CGAL_Surface_mesher as S
    from CGAL.CGAL_Kernel import Point_3, Sphere_3
    from CGAL.CGAL_Polyhedron_3 import Polyhedron_3

    d = np.load(src)
    with tempfile.TemporaryDirectory() as tmp:
        inr = str(Path(tmp) / "volume.inr")
        write_inr(inr, d["values"], d["spacing"])
        image = S.Gray_level_image_3(inr, float(d["iso"]))
    c = [float(x) for x in d["center"]]
    bound = float(d["bound"])
    surface = S.Implicit_surface_Gray_level_image_3(
        image, Sphere_3(Point_3(*c), bound * bound), 1e-5
    )
    criteria = S.Surface_mesh_default_criteria_3(
        float(d["angle"]), float(d["radius_bound"]), float(d["distance_bound"])
    )
    tr = S.Surface_mesh_default_triangulation_3()
    c2t3 = S.Complex_2_in_triangulation_3(tr)
    t0 = time.perf_counter()
    S.make_surface_mesh(c2t3, surface, criteria, S.MANIFOLD_TAG)
    seconds = time.perf_counter() - t0
    poly = Polyhedron_3()
    S.output_surface_facets_to_polyhedron(c2t3, poly)
    poly.write_to_file(dst)
    print(json.dumps({"seconds": seconds, "vertices": int(poly.size_of_vertices())}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
