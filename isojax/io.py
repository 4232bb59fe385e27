"""Read 3-D scans from disk into :class:`~isojax.volume.Volume`.

:func:`load` picks a reader from the file name:

=================  ==========================================================
suffix             reader, and where spacing / origin come from
=================  ==========================================================
``.npy``           :func:`numpy.load`; spacing 1, origin 0
``.npz``           array ``values`` (or the only array); optional arrays
                   ``spacing`` and ``origin`` (as written by :func:`save_npz`)
``.nrrd .nhdr``    ``pynrrd``; ``space directions`` (else ``spacings``),
                   ``space origin``; orientation from the directions
``.nii .nii.gz``   ``nibabel``; the affine (spacing, orientation, origin)
``.tif .tiff``     ``tifffile``; a multi-page stack, pages are z slices
directory          every ``.tif``/``.tiff`` file in it, sorted by name, as z
                   slices; else the DICOM series in it (:mod:`isojax._dicom`)
``.dcm``, list     a DICOM series (``pydicom``, extra ``dicom``): LPS, HU
=================  ==========================================================

Headerless binary files are read with :func:`load_raw`, which needs the shape
and dtype. Arrays are always returned indexed ``[x, y, z]``.

A file's orientation (rotation and flips, NRRD ``space directions``, NIfTI
affine) becomes the volume's ``direction``:
results come out in the file's scanner coordinates. ``oriented=False`` keeps
voxel-aligned coordinates instead. Sheared grids (gantry tilt) are refused.
"""

from __future__ import annotations

import operator
import os
from pathlib import Path

import numpy as np

from isojax import _dicom
from isojax import examples as _examples
from isojax._atomic import atomic_open
from isojax._readers import (
    _TIFF_SUFFIXES,
    _check_regular,
    _has_tiff,
    _is_zarr,
    _load_nifti,
    _load_npy,
    _load_npz,
    _load_nrrd,
    _load_tiff,
    _load_tiff_dir,
    _native,
    _suffix,
    _volume,
)
from isojax.chunked import ChunkedVolume, open_zarr
from isojax.volume import Volume

__all__ = ["SUPPORTED_FORMATS", "load", "load_raw", "save_npz"]

#: Suffixes understood by :func:`load` (a directory of TIFF slices is also accepted).
SUPPORTED_FORMATS = (".npy", ".npz", ".nrrd", ".nhdr", ".nii", ".nii.gz", ".tif", ".tiff", ".dcm")


# --------------------------------------------------------------------------- public API


def load(
    path,
    *,
    spacing=None,
    key: str | None = None,
    allow_outside: bool = False,
    oriented: bool = True,
    series: str | None = None,
) -> Volume | ChunkedVolume:
    """Load a 3-D scan, or a built-in example, as a :class:`Volume`.

    Parameters
    ----------
    path : str or os.PathLike
        A file with one of the suffixes in :data:`SUPPORTED_FORMATS`, a
        directory of ``.tif``/``.tiff`` slices, or the name of a built-in
        example (a key of :data:`isojax.examples.EXAMPLES`, e.g. ``"torus"``)
        that is not an existing file.

        * ``.npy``: a 3-D array ``[x, y, z]``; spacing 1, origin 0.
        * ``.npz``: the array ``values`` (or the only array, or ``key``), and
          optional arrays ``spacing`` (3 values or one) and ``origin`` (3).
        * ``.nrrd``/``.nhdr``: spacing per axis is the length of the axis's
          ``space directions`` vector, else the ``spacings`` field, else 1;
          axes marked ``none`` (e.g. a channel axis) are skipped. Origin is
          ``space origin`` (else ``axis mins``, else 0).
        * ``.nii``/``.nii.gz``: spacing is ``header.get_zooms()[:3]`` and
          origin the affine's translation column ``affine[:3, 3]``. The
          scaling ``scl_slope``/``scl_inter`` is applied.
        * ``.tif``/``.tiff``: a multi-page stack whose pages are z slices
          (tifffile returns ``(z, y, x)``; the array is transposed to
          ``[x, y, z]``); spacing 1.
        * ``.zarr`` (or a directory with zarr metadata): opened lazily as an
          :class:`isojax.chunked.ChunkedVolume` (needs the ``dask`` extra); the
          array at the root, or ``key`` (default ``"values"``) of a group;
          spacing and origin from its ``spacing``/``origin`` attributes.
        * directory: each ``.tif``/``.tiff`` file is one z slice ``(y, x)``,
          in order of file name (digit runs compare as numbers, so
          ``s2.tif`` comes before ``s10.tif``).
        * DICOM (needs pydicom, ``pip install 'isojax[dicom]'``): a directory
          without TIFF slices (its DICOM files; others are skipped), a list of
          files, or one ``.dcm`` file (the series it belongs to, from its
          folder). Slices are sorted along the slice normal, the rescale is
          applied (HU for CT), spacing is ``PixelSpacing`` and the distance
          between slice positions (not ``SliceThickness``), and
          ``ImageOrientationPatient``/``ImagePositionPatient`` give the
          direction and origin (LPS mm). Mixed series, gaps, uneven steps and
          tilted stacks are refused, naming the files.

        Orientation is applied: the NRRD ``space directions`` (unit vectors,
        their lengths are the spacing) and ``space origin``, and the NIfTI
        affine (sform, else qform, as nibabel picks), become the volume's
        ``direction``, ``spacing`` and ``origin``, so every result is in the
        file's scanner coordinates (NIfTI: RAS+ mm; NRRD: its ``space``, e.g.
        LPS for ``left-posterior-superior``). A grid with shear is refused.
    spacing : 3 positive floats, or one, optional
        Voxel size along x, y, z (world units, e.g. mm). Replaces the spacing
        from the file; use it for formats without one (``.npy``, TIFF).
    key : str, optional
        For ``.npz`` and zarr groups only: the name of the array holding the volume.
    oriented : bool
        ``False``: ignore rotations and flips, keep only positive voxel sizes
        and the origin (voxel-aligned coordinates, the behaviour before
        orientation was supported; also loads sheared grids).
    series : str, optional
        DICOM only: the ``SeriesInstanceUID`` to read from a folder (or list)
        holding several series (the error lists them).
    allow_outside : bool
        Let an NRRD header's ``data file`` lie outside the header's folder.
        By default such a file (after resolving symbolic links) is refused
        before anything is opened: a header passed on by someone else must
        not make isojax read files of its choosing. Set it only for a layout
        you trust.

    Untrusted files: only regular files are read (a FIFO or device is refused,
    never opened). Before any data is read, the sizes a header declares are
    checked against the file's length (for compressed data, against what the
    compressed bytes can hold, and decompression stops at the declared size),
    so a corrupt or hostile header gives a ``ValueError``, never a huge
    allocation or a hang.

    Returns
    -------
    Volume
        Values ``(nx, ny, nz)`` in the file's dtype (native byte order). A 4-D
        array with a leading or trailing axis of length 1 is squeezed to 3-D.
        A zarr store gives an :class:`isojax.chunked.ChunkedVolume` instead (use
        the functions of :mod:`isojax.scale`, or ``.to_volume()`` if it fits).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist (and is not an example name).
    ValueError
        For an unsupported suffix, an array that is not 3-D, unreadable file
        contents, non-finite values or non-positive spacing.
    TypeError
        If the values are not a real numeric array.
    """
    if isinstance(path, list | tuple):  # the files of one DICOM series
        values, sp, origin, direction = _dicom.load_series(path, series=series, oriented=oriented)
        return _volume(values, sp, origin, spacing, "DICOM series", direction)
    if isinstance(path, str) and path in _examples.EXAMPLES and not os.path.exists(path):
        vol = _examples.example(path)
        if spacing is not None:
            vol = Volume(vol.values, spacing=spacing, origin=vol.origin)
        return vol
    try:
        p = Path(os.fspath(path)).expanduser()
    except TypeError as e:
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}") from e
    if not p.exists():
        hint = ""
        if isinstance(path, str) and not p.suffix:
            hint = f" (built-in examples are: {', '.join(_examples.EXAMPLES)})"
        raise FileNotFoundError(f"no such file or directory: {str(p)!r}{hint}")
    if _is_zarr(p):  # chunked storage: opened lazily, never read whole
        return open_zarr(p, spacing=spacing, key=key)
    if key is not None and _suffix(p) != ".npz":
        raise ValueError(f"key={key!r} only applies to .npz and zarr files, not {p.name!r}")
    dicom = (p.is_dir() and not _has_tiff(p)) or _suffix(p) == ".dcm"
    if series is not None and not dicom:
        raise ValueError(f"series={series!r} only applies to DICOM series, not {p.name!r}")
    if dicom:
        if not p.is_dir():
            _check_regular(p)
        folder = p if p.is_dir() else p.parent
        uid = series if p.is_dir() or series is not None else _dicom.series_of(p)
        values, sp, origin, direction = _dicom.load_series(folder, series=uid, oriented=oriented)
        return _volume(values, sp, origin, spacing, p, direction)

    direction = None
    if p.is_dir():
        values, sp, origin = _load_tiff_dir(p)
    else:
        _check_regular(p)
        suffix = _suffix(p)
        if suffix == ".npy":
            values, sp, origin = _load_npy(p)
        elif suffix == ".npz":
            values, sp, origin = _load_npz(p, key)
        elif suffix in (".nrrd", ".nhdr"):
            values, sp, origin, direction = _load_nrrd(p, allow_outside)
        elif suffix in (".nii", ".nii.gz"):
            values, sp, origin, direction = _load_nifti(p, oriented)
        elif suffix in _TIFF_SUFFIXES:
            values, sp, origin = _load_tiff(p)
        else:
            raise ValueError(
                f"{p}: unsupported file type {suffix or '(no suffix)'!r}; supported are "
                f"{', '.join(SUPPORTED_FORMATS)} and directories of TIFF slices "
                "(use isojax.io.load_raw for headerless raw binary files)"
            )
    return _volume(values, sp, origin, spacing, p, direction if oriented else None)


_BYTE_ORDERS = {"little": "<", "big": ">", "native": "="}


def load_raw(
    path,
    shape,
    dtype,
    *,
    byte_order: str = "little",
    order: str = "F",
    spacing=(1.0, 1.0, 1.0),
    origin=(0.0, 0.0, 0.0),
    offset: int = 0,
) -> Volume:
    """Load a headerless binary volume.

    Parameters
    ----------
    path : str or os.PathLike
        The raw file.
    shape : 3 ints
        ``(nx, ny, nz)``, samples along x, y, z.
    dtype : numpy dtype or str
        Sample type, e.g. ``"int16"``, ``np.uint8``, ``"float32"``. Any byte
        order in it is replaced by ``byte_order``.
    byte_order : {"little", "big", "native"}
        Byte order of the samples in the file. The returned values are in
        native byte order.
    order : {"F", "C"}
        Memory layout of the file. ``"F"`` (default): x varies fastest, then
        y, then z, i.e. the file is a sequence of z slices each written row
        by row with x fastest. This is how scanners, ``.raw`` exports of
        ParaView/3D Slicer/ImageJ and the NRRD/NIfTI data blocks store
        volumes. ``"C"``: z varies fastest (a C-ordered numpy array of shape
        ``(nx, ny, nz)`` written with ``tofile``).
    spacing : 3 positive floats, or one
        Voxel size along x, y, z in world units.
    origin : 3 floats
        World position of sample ``(0, 0, 0)``.
    offset : int
        Bytes to skip at the start of the file (a header).

    Returns
    -------
    Volume
        Values of shape ``(nx, ny, nz)``.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        If the file size is not ``offset + nx*ny*nz*itemsize`` bytes, or an
        argument is invalid.
    TypeError
        If ``dtype`` is not a real numeric type.
    """
    p = Path(os.fspath(path)).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
    _check_regular(p)
    try:
        shp = tuple(operator.index(s) for s in shape)
    except (TypeError, ValueError) as e:
        raise TypeError(f"shape must be 3 integers (nx, ny, nz), got {shape!r}") from e
    if len(shp) != 3 or any(s <= 0 for s in shp):
        raise ValueError(f"shape must be 3 positive integers (nx, ny, nz), got {shape!r}")
    if byte_order not in _BYTE_ORDERS:
        raise ValueError(
            f"byte_order must be one of {', '.join(map(repr, _BYTE_ORDERS))}, got {byte_order!r}"
        )
    if order not in ("F", "C"):
        raise ValueError(f"order must be 'F' (x fastest) or 'C' (z fastest), got {order!r}")
    if isinstance(offset, bool) or not isinstance(offset, int | np.integer) or offset < 0:
        raise ValueError(f"offset must be a non-negative integer number of bytes, got {offset!r}")
    try:
        dt = np.dtype(dtype)
    except TypeError as e:
        raise TypeError(f"dtype {dtype!r} is not a numpy dtype") from e
    if not (np.issubdtype(dt, np.integer) or np.issubdtype(dt, np.floating)):
        raise TypeError(f"dtype must be a real integer or floating-point type, got {dt}")
    dt = dt.newbyteorder(_BYTE_ORDERS[byte_order])

    count = shp[0] * shp[1] * shp[2]
    expected = offset + count * dt.itemsize
    size = p.stat().st_size
    if size != expected:
        raise ValueError(
            f"{p}: file has {size} bytes but shape {shp} of {dt.name} "
            f"({dt.itemsize} bytes each) with offset {offset} needs {expected} bytes; "
            "check shape, dtype and offset"
        )
    flat = np.fromfile(p, dtype=dt, count=count, offset=int(offset))
    values = flat.reshape(shp, order=order)
    return Volume(_native(values), spacing=spacing, origin=origin)


def save_npz(path, vol: Volume) -> Path:
    """Write ``vol`` to a compressed ``.npz`` that :func:`load` reads back.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; ``.npz`` is appended if missing (as :func:`numpy.savez`
        does).
    vol : Volume
        Stored as arrays ``values`` ``(nx, ny, nz)``, ``spacing`` ``(3,)`` and
        ``origin`` ``(3,)``.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    if not isinstance(vol, Volume):
        raise TypeError(f"save_npz expects a Volume, got {type(vol).__name__}")
    p = Path(os.fspath(path)).expanduser()
    if not p.name.lower().endswith(".npz"):
        p = p.with_name(p.name + ".npz")
    with atomic_open(p) as f:  # complete or absent, never partial
        np.savez_compressed(f, values=vol.values, spacing=vol.spacing, origin=vol.origin)
    return p
