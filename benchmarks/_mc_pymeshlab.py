"""The peer pipeline end to end, as its users run it: read an NRRD with pynrrd, marching
cubes (scikit-image), pymeshlab Poisson-disk sampling, write the points.

Usage: python _mc_pymeshlab.py VOLUME.nrrd LEVEL RADIUS_WORLD OUT.npz
(used by ``poisson_disk.py``'s end-to-end column; no isojax import).
"""

import sys

import nrrd
import numpy as np
import pymeshlab
from skimage.measure import marching_cubes


def main(path, level, radius, out):
    values, header = nrrd.read(path)
    if "space directions" in header:
        spacing = np.linalg.norm(np.asarray(header["space directions"], float), axis=1)
    else:
        spacing = np.asarray(header.get("spacings", (1.0, 1.0, 1.0)), float)
    verts, faces, _, _ = marching_cubes(values.astype(np.float32), level, spacing=tuple(spacing))
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=verts, face_matrix=faces))
    absolute = getattr(pymeshlab, "PureValue", None) or pymeshlab.AbsoluteValue
    ms.generate_sampling_poisson_disk(radius=absolute(radius))
    np.savez(out, points=ms.current_mesh().vertex_matrix())


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4])
