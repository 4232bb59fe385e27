"""Read 3-D scans from disk into :class:`~isojax.volume.Volume`.

:func:`load` picks a reader from the file name:

=================  ==========================================================
suffix             reader, and where spacing / origin come from
=================  ==========================================================
``.npy``           :func:`numpy.load`; spacing 1, origin 0
``.npz``           array ``values`` (or the only array); optional arrays
                   ``spacing`` and ``origin`` (as written by :func:`save_npz`)
``.nrrd .nhdr``    ``pynrrd``; ``space directions`` (else ``spacings``),
                   ``space origin``
``.nii .nii.gz``   ``nibabel``; header zooms, the affine's translation column
``.tif .tiff``     ``tifffile``; a multi-page stack, pages are z slices
directory          every ``.tif``/``.tiff`` file in it, sorted by name, as z
                   slices
=================  ==========================================================

Headerless binary files are read with :func:`load_raw`, which needs the shape
and dtype. Arrays are always returned indexed ``[x, y, z]``.

Only axis-aligned grids can be represented by :class:`Volume`: the voxel size
along each axis is taken from the file, but any rotation or axis flip in the
file's orientation (NRRD ``space directions``, NIfTI affine) is *not* applied.
"""

from __future__ import annotations

import operator
import os
import re
from pathlib import Path

import numpy as np

from isojax import examples as _examples
from isojax.chunked import ChunkedVolume, open_zarr
from isojax.volume import Volume

__all__ = ["SUPPORTED_FORMATS", "load", "load_raw", "save_npz"]

#: Suffixes understood by :func:`load` (a directory of TIFF slices is also accepted).
SUPPORTED_FORMATS = (".npy", ".npz", ".nrrd", ".nhdr", ".nii", ".nii.gz", ".tif", ".tiff")

_TIFF_SUFFIXES = (".tif", ".tiff")


# --------------------------------------------------------------------------- helpers


def _suffix(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".nii.gz"):
        return ".nii.gz"
    return path.suffix.lower()


def _native(arr: np.ndarray) -> np.ndarray:
    """The array in native byte order (JAX and most numpy code expect it)."""
    if not arr.dtype.isnative:
        return arr.astype(arr.dtype.newbyteorder("="))
    return arr


def _to_3d(arr: np.ndarray, path, per_axis: list | None = None):
    """Squeeze one leading or trailing singleton axis of a 4-D array.

    ``per_axis`` (optional, one entry per axis of ``arr``) is reduced the same
    way and returned alongside.
    """
    arr = np.asarray(arr)
    if arr.ndim == 4:
        if arr.shape[-1] == 1:
            drop = 3
        elif arr.shape[0] == 1:
            drop = 0
        else:
            drop = None
        if drop is not None:
            arr = np.squeeze(arr, axis=drop)
            if per_axis is not None:
                per_axis = [p for i, p in enumerate(per_axis) if i != drop]
    if arr.ndim != 3:
        raise ValueError(
            f"{path}: expected a 3-D volume (or 4-D with a single leading or trailing "
            f"channel), got an array of shape {arr.shape}"
        )
    return arr, per_axis


def _finite_vector(x, length: int | None = None) -> np.ndarray | None:
    """``x`` as a finite float vector, or ``None`` if it is missing or not finite."""
    if x is None:
        return None
    try:
        v = np.asarray(x, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None
    if v.size == 0 or not np.all(np.isfinite(v)):
        return None
    if length is not None and v.size != length:
        return None
    return v


def _volume(values, spacing, origin, override, path) -> Volume:
    """Build the Volume, prefixing validation errors with the file name."""
    if override is not None:
        spacing = override
    try:
        return Volume(_native(np.asarray(values)), spacing=spacing, origin=origin)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{path}: {e}") from e


def _is_zarr(path: Path) -> bool:
    """A zarr store: a ``.zarr`` suffix, or a directory with zarr metadata (v2 or v3)."""
    return _suffix(path) == ".zarr" or (
        path.is_dir() and any((path / m).exists() for m in ("zarr.json", ".zarray", ".zgroup"))
    )


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


# --------------------------------------------------------------------------- readers


def _load_npy(path: Path):
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        if "Object arrays" in str(e):
            raise TypeError(
                f"{path}: holds an object array, which cannot be loaded without "
                "unpickling; save a numeric array instead"
            ) from e
        raise ValueError(f"{path}: not a readable .npy file ({e})") from e
    arr, _ = _to_3d(arr, path)
    return arr, 1.0, 0.0


def _load_npz(path: Path, key: str | None):
    try:
        npz = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{path}: not a readable .npz archive ({e})") from e
    with npz:
        names = list(npz.files)
        if key is not None:
            if key not in names:
                raise ValueError(f"{path}: no array named {key!r}; the file has {names}")
            vname = key
        elif "values" in names:
            vname = "values"
        else:
            candidates = [k for k in names if k not in ("spacing", "origin")]
            if len(candidates) != 1:
                raise ValueError(
                    f"{path}: cannot tell which array holds the volume (arrays: {names}); "
                    "name it 'values' or pass key=..."
                )
            vname = candidates[0]
        try:
            arr = npz[vname]
        except ValueError as e:
            raise TypeError(
                f"{path}: array {vname!r} cannot be read without unpickling (object dtype?)"
            ) from e
        spacing = npz["spacing"] if "spacing" in names and vname != "spacing" else 1.0
        origin = npz["origin"] if "origin" in names and vname != "origin" else 0.0
    arr, _ = _to_3d(arr, path)
    return arr, spacing, origin


def _load_nrrd(path: Path):
    import nrrd

    try:
        arr, header = nrrd.read(str(path))
    except nrrd.NRRDError as e:
        raise ValueError(f"{path}: not a readable NRRD file ({e})") from e
    ndim = np.ndim(arr)

    # Per-axis spacing: norm of the axis's row of `space directions`, else `spacings`.
    spacing = [None] * ndim
    directions = header.get("space directions")
    if directions is not None:
        for i, row in enumerate(list(directions)[:ndim]):
            v = _finite_vector(row)
            if v is not None:
                spacing[i] = float(np.linalg.norm(v))
    spacings = header.get("spacings")
    if spacings is not None:
        for i, s in enumerate(list(spacings)[:ndim]):
            if spacing[i] is None and s is not None and np.isfinite(s):
                spacing[i] = abs(float(s))
    # Per-axis origin fallback: `axis mins`.
    mins = header.get("axis mins")
    mins = list(mins)[:ndim] if mins is not None else [None] * ndim
    mins += [None] * (ndim - len(mins))

    arr, per_axis = _to_3d(arr, path, list(zip(spacing, mins, strict=True)))
    spacing = [1.0 if s is None else s for s, _ in per_axis]

    origin = _finite_vector(header.get("space origin"), length=3)
    if origin is None:
        origin = [m if m is not None and np.isfinite(m) else 0.0 for _, m in per_axis]
    return arr, spacing, origin


def _load_nifti(path: Path):
    import nibabel as nib

    try:
        img = nib.load(str(path))
    except nib.filebasedimages.ImageFileError as e:
        raise ValueError(f"{path}: not a readable NIfTI file ({e})") from e
    # dataobj keeps the stored dtype (e.g. int16) unless scl_slope/inter apply.
    arr = np.asanyarray(img.dataobj)
    arr, _ = _to_3d(arr, path)
    zooms = tuple(float(z) for z in img.header.get_zooms()[:3])
    if len(zooms) < 3:
        zooms = zooms + (1.0,) * (3 - len(zooms))
    zooms = [z if np.isfinite(z) and z > 0 else 1.0 for z in zooms]
    affine = img.affine
    origin = affine[:3, 3] if affine is not None else np.zeros(3)
    return arr, zooms, origin


def _read_tiff(path: Path) -> np.ndarray:
    """The first image series of a TIFF file; colour (RGB) images are refused."""
    import tifffile

    try:
        with tifffile.TiffFile(str(path)) as tif:
            if len(tif.series) > 1:
                raise ValueError(
                    f"{path}: the TIFF holds {len(tif.series)} image series (pages of "
                    "different shapes or types); a volume needs pages of one shape"
                )
            series = tif.series[0]
            axes, shape = series.axes, series.shape
            if "S" in axes and shape[axes.index("S")] > 1:
                raise ValueError(
                    f"{path}: a colour TIFF (axes {axes!r}, shape {shape}); convert it to "
                    "one channel. Note that tifffile.imwrite stores a stack with 3 or 4 "
                    "slices, or with 3 or 4 samples along x, as RGB unless "
                    "photometric='minisblack' is given"
                )
            return series.asarray()
    except tifffile.TiffFileError as e:
        raise ValueError(f"{path}: not a readable TIFF file ({e})") from e


def _zyx_to_xyz(arr: np.ndarray, path) -> np.ndarray:
    arr, _ = _to_3d(arr, path)
    return np.transpose(arr, (2, 1, 0))


def _load_tiff(path: Path):
    arr = _read_tiff(path)
    if arr.ndim == 2:
        raise ValueError(
            f"{path}: a single 2-D image of shape {arr.shape}; a volume needs a "
            "multi-page stack (or a directory of slices)"
        )
    return _zyx_to_xyz(arr, path), 1.0, 0.0


def _load_tiff_dir(path: Path):
    files = sorted(
        (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in _TIFF_SUFFIXES),
        key=_natural_key,
    )
    if not files:
        raise ValueError(f"{path}: directory contains no .tif/.tiff slices")
    slices = []
    for f in files:
        s = _read_tiff(f)
        if s.ndim == 3 and 1 in (s.shape[0], s.shape[-1]):
            s = np.squeeze(s, axis=0 if s.shape[0] == 1 else 2)
        if s.ndim != 2:
            raise ValueError(f"{f}: expected a 2-D slice, got shape {s.shape} (one image per file)")
        if slices and s.shape != slices[0].shape:
            raise ValueError(
                f"{f}: slice shape {s.shape} differs from {slices[0].shape} of {files[0].name}"
            )
        slices.append(s)
    return _zyx_to_xyz(np.stack(slices, axis=0), path), 1.0, 0.0


# --------------------------------------------------------------------------- public API


def load(path, *, spacing=None, key: str | None = None) -> Volume | ChunkedVolume:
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

        Orientation is not applied: rotations, oblique axes and axis flips in
        an NRRD or NIfTI header are ignored; only the voxel sizes (always
        positive) and the origin are kept.
    spacing : 3 positive floats, or one, optional
        Voxel size along x, y, z (world units, e.g. mm). Replaces the spacing
        from the file; use it for formats without one (``.npy``, TIFF).
    key : str, optional
        For ``.npz`` and zarr groups only: the name of the array holding the volume.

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

    if p.is_dir():
        values, sp, origin = _load_tiff_dir(p)
    else:
        suffix = _suffix(p)
        if suffix == ".npy":
            values, sp, origin = _load_npy(p)
        elif suffix == ".npz":
            values, sp, origin = _load_npz(p, key)
        elif suffix in (".nrrd", ".nhdr"):
            values, sp, origin = _load_nrrd(p)
        elif suffix in (".nii", ".nii.gz"):
            values, sp, origin = _load_nifti(p)
        elif suffix in _TIFF_SUFFIXES:
            values, sp, origin = _load_tiff(p)
        else:
            raise ValueError(
                f"{p}: unsupported file type {suffix or '(no suffix)'!r}; supported are "
                f"{', '.join(SUPPORTED_FORMATS)} and directories of TIFF slices "
                "(use isojax.io.load_raw for headerless raw binary files)"
            )
    return _volume(values, sp, origin, spacing, p)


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
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {str(p)!r}")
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
    np.savez_compressed(p, values=vol.values, spacing=vol.spacing, origin=vol.origin)
    return p
