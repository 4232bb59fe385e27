"""Which anatomical coordinate system a scan's world coordinates are in, for the files
that imaging tools read.

``isojax.load`` keeps each format's own convention (README "Units and conventions"):
NIfTI affines map to **RAS+** mm, DICOM to **LPS** mm, NRRD to its header's
``space``. 3D Slicer (>= 4.11) reads a model file as LPS unless the file says
otherwise, with a ``SPACE=RAS`` or ``SPACE=LPS`` tag: in the header line of a
legacy ``.vtk`` file and of an STL file, a ``comment`` line of a PLY, the first
comment of an OBJ, and a ``SPACE`` string array in the field data of a ``.vtp``
(Slicer's ``vtkMRMLModelStorageNode``). So a RAS mesh from a NIfTI scan written
without the tag shows up mirrored in x and y. The CLI tags every file it can
and converts on request (``--space``).

A space is named by its three axis letters (``"RAS"``: x to the right, y
anterior, z superior); going from one to another negates the axes whose letters
differ.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["NRRD_SPACES", "of_source", "signs", "tag"]

#: NRRD ``space`` values (full names and the abbreviations the format allows) with a
#: fixed anatomical meaning. Others (``scanner-xyz``, ``3D-right-handed``, ...) are None.
NRRD_SPACES = {
    "right-anterior-superior": "RAS",
    "ras": "RAS",
    "left-anterior-superior": "LAS",
    "las": "LAS",
    "left-posterior-superior": "LPS",
    "lps": "LPS",
}

_OPPOSITE = {"R": "L", "L": "R", "A": "P", "P": "A", "S": "I", "I": "S"}


def of_source(source) -> str | None:
    """The space of the coordinates ``isojax.load(source)`` gives: ``"RAS"`` for
    NIfTI, ``"LPS"`` for DICOM (a folder without TIFF slices, a ``.dcm`` file, a
    list of files), the header's ``space`` for NRRD, None when unknown (``.npy``,
    ``.npz``, TIFF, zarr, built-in examples, an NRRD without an anatomical space)."""
    from ._readers import _has_tiff, _is_zarr, _suffix

    if isinstance(source, list | tuple):
        return "LPS"
    p = Path(os.fspath(source)).expanduser()
    if not p.exists() or _is_zarr(p):
        return None
    suffix = _suffix(p)
    if suffix in (".nii", ".nii.gz"):
        return "RAS"
    if suffix == ".dcm" or (p.is_dir() and not _has_tiff(p)):
        return "LPS"
    if suffix in (".nrrd", ".nhdr") and p.is_file():  # never open a FIFO or device
        import nrrd

        try:
            with open(p, "rb") as fh:  # the header only
                space = nrrd.read_header(fh).get("space")
        except Exception:  # a broken header: the loader says what is wrong with it
            return None
        return NRRD_SPACES.get(str(space).strip().lower()) if space is not None else None
    return None


def signs(src: str, dst: str) -> np.ndarray:
    """Per-axis factors (+1 or -1) taking ``src`` coordinates to ``dst`` ones."""
    out = []
    for a, b in zip(src, dst, strict=True):
        if b not in (a, _OPPOSITE[a]):
            raise ValueError(f"spaces {src} and {dst} do not have the same axes")
        out.append(1.0 if a == b else -1.0)
    return np.array(out)


def tag(space: str | None) -> str | None:
    """Slicer's tag for a model file's coordinate system (it knows RAS and LPS only)."""
    return f"SPACE={space}" if space in ("RAS", "LPS") else None
