"""DICOM series (one 2-D image per file) read with pydicom, as a Volume in LPS.

A CT or MR series is a set of files, each one slice, that share a
``SeriesInstanceUID``. The geometry is in the headers, in the patient's LPS
millimetres: the centre of pixel ``(row r, column c)`` of a slice is

    ImagePositionPatient + c * PixelSpacing[1] * row_dir + r * PixelSpacing[0] * col_dir

with ``ImageOrientationPatient = (row_dir, col_dir)`` (``row_dir`` points along
a row, i.e. towards increasing column). The volume is indexed ``[x, y, z]`` =
``[column, row, slice]``, slices sorted along the slice normal
``n = row_dir x col_dir``, so ``direction = [row_dir, col_dir, n]`` (a rotation)
and the slice spacing is the distance between consecutive positions along ``n``
(never ``SliceThickness``, which is the thickness of the reconstructed slab and
often differs). ``RescaleSlope`` / ``RescaleIntercept`` are applied per slice
(Hounsfield units for CT).

Files are treated as untrusted: only regular files are read, the pixel data's
length must match ``Rows * Columns * BitsAllocated / 8`` before it is decoded,
compressed transfer syntaxes and multi-frame files are refused with the reason.
"""

from __future__ import annotations

import os
import stat
from collections import Counter
from pathlib import Path

import numpy as np

__all__ = ["load_series"]

#: Largest relative deviation of a slice step from the mean step still taken as even.
STEP_TOL = 1e-3
#: Largest in-plane offset of consecutive slices (mm, relative to the step) before the
#: stack is called sheared (gantry tilt).
SHEAR_TOL = 1e-3
#: Largest deviation between slices' orientation cosines taken as the same orientation.
ORIENT_TOL = 1e-4

_UNCOMPRESSED = {
    "1.2.840.10008.1.2",  # implicit VR little endian
    "1.2.840.10008.1.2.1",  # explicit VR little endian
    "1.2.840.10008.1.2.2",  # explicit VR big endian (retired)
}
_DICOMDIR = "1.2.840.10008.1.3.10"


def _pydicom():
    try:
        import pydicom
        import pydicom.errors  # noqa: F401  (pydicom.errors.InvalidDicomError below)
    except ImportError as e:
        raise ImportError(
            "reading DICOM needs pydicom, which is not installed: "
            "pip install 'isojax[dicom]' (or pip install pydicom)"
        ) from e
    return pydicom


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def _read_header(pydicom, path: Path, *, strict: bool):
    """The dataset without pixel data, or ``None`` for a non-DICOM file if not ``strict``."""
    if not _regular(path):
        if strict:
            raise ValueError(f"{path}: not a regular file; isojax reads only regular files")
        return None
    try:
        ds = pydicom.dcmread(str(path), stop_before_pixels=True)
    except pydicom.errors.InvalidDicomError as e:  # no DICM preamble or a broken header
        if strict:
            raise ValueError(f"{path}: not a DICOM file ({e})") from e
        return None
    except MemoryError:
        raise
    except Exception as e:  # pydicom raises many types on corrupt files
        raise ValueError(f"{path}: not a readable DICOM file ({e})") from e
    meta = getattr(ds, "file_meta", None)
    if meta is not None and str(meta.get("MediaStorageSOPClassUID", "")) == _DICOMDIR:
        if strict:
            _refuse(path, "a DICOMDIR index, not an image; pass the image files or their folder")
        return None
    return ds


def _refuse(path, why: str):
    raise ValueError(f"{path}: {why}")


def _get(ds, name: str, path, count: int | None = None) -> np.ndarray:
    """A numeric attribute as a float vector, checked; a clear error when missing."""
    if name not in ds:
        raise ValueError(f"{path}: the DICOM attribute {name} is missing; cannot place the slice")
    try:
        v = np.asarray(ds[name].value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: the DICOM attribute {name} is not numeric ({e})") from e
    if (count is not None and v.size != count) or not np.all(np.isfinite(v)):
        raise ValueError(
            f"{path}: the DICOM attribute {name} must be {count} finite numbers, got {v.tolist()}"
        )
    return v


def _int(ds, name: str, path) -> int:
    v = ds.get(name)
    try:
        return int(v)
    except (TypeError, ValueError):
        raise ValueError(
            f"{path}: the DICOM attribute {name} is missing or not an integer"
        ) from None


class _Slice:
    """The geometry and pixel layout of one file, read from its header."""

    def __init__(self, ds, path: Path):
        self.path = path
        self.uid = str(ds.get("SeriesInstanceUID", "")) or "(no SeriesInstanceUID)"
        self.description = str(ds.get("SeriesDescription", ""))
        try:
            frames = int(ds.get("NumberOfFrames", 1))
        except (TypeError, ValueError):
            frames = 2  # unreadable: treat as multi-frame, refused below
        if frames > 1:
            _refuse(
                path,
                f"a multi-frame DICOM ({ds.get('NumberOfFrames')} frames in one file, e.g. "
                "enhanced CT/MR); isojax reads series of single-slice files",
            )
        ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "1.2.840.10008.1.2"))
        if ts not in _UNCOMPRESSED:
            _refuse(
                path,
                f"compressed pixel data (transfer syntax {ts}); decompress the series first "
                "(e.g. `gdcmconv --raw` or `dcmdjpeg`)",
            )
        self.rows = _int(ds, "Rows", path)
        self.cols = _int(ds, "Columns", path)
        self.bits = _int(ds, "BitsAllocated", path)
        samples = int(ds.get("SamplesPerPixel", 1))
        if samples != 1:
            _refuse(path, f"{samples} samples per pixel (colour); a volume needs grey values")
        if self.rows < 1 or self.cols < 1 or self.bits not in (8, 16, 32, 64):
            _refuse(
                path,
                f"unsupported image layout Rows={self.rows} Columns={self.cols} "
                f"BitsAllocated={self.bits}",
            )
        iop = _get(ds, "ImageOrientationPatient", path, 6)
        self.row_dir, self.col_dir = iop[:3], iop[3:]
        for name, v in (("row", self.row_dir), ("column", self.col_dir)):
            if abs(np.linalg.norm(v) - 1) > ORIENT_TOL:
                _refuse(
                    path,
                    f"ImageOrientationPatient's {name} direction {v.tolist()} is not a unit vector",
                )
        if abs(self.row_dir @ self.col_dir) > ORIENT_TOL:
            _refuse(
                path, "ImageOrientationPatient's row and column directions are not perpendicular"
            )
        self.normal = np.cross(self.row_dir, self.col_dir)
        self.position = _get(ds, "ImagePositionPatient", path, 3)
        self.pixel_spacing = _get(ds, "PixelSpacing", path, 2)
        if np.any(self.pixel_spacing <= 0):
            _refuse(path, f"PixelSpacing must be positive, got {self.pixel_spacing.tolist()}")
        self.slope = float(_get(ds, "RescaleSlope", path, 1)[0]) if "RescaleSlope" in ds else 1.0
        self.intercept = (
            float(_get(ds, "RescaleIntercept", path, 1)[0]) if "RescaleIntercept" in ds else 0.0
        )


def _series_list(groups: dict[str, list[_Slice]]) -> str:
    lines = []
    for uid, sl in groups.items():
        desc = f" {sl[0].description!r}" if sl[0].description else ""
        lines.append(f"  {uid}{desc}: {len(sl)} files, {sl[0].cols}x{sl[0].rows}")
    return "\n".join(lines)


def _consistent(slices: list[_Slice], where) -> None:
    """All slices share the image size, pixel spacing and orientation (else: mixed)."""
    first = slices[0]
    for s in slices[1:]:
        what = None
        if (s.rows, s.cols) != (first.rows, first.cols):
            what = f"image size {s.cols}x{s.rows} (the first has {first.cols}x{first.rows})"
        elif not np.allclose(s.pixel_spacing, first.pixel_spacing, rtol=1e-4, atol=0):
            what = f"PixelSpacing {s.pixel_spacing.tolist()} ({first.pixel_spacing.tolist()})"
        elif np.abs(np.r_[s.row_dir - first.row_dir, s.col_dir - first.col_dir]).max() > 1e-3:
            what = "ImageOrientationPatient (a different orientation)"
        if what is not None:
            raise ValueError(
                f"{where}: mixed series: {s.path.name} differs from {first.path.name} in {what}; "
                "a volume needs slices of one image size, spacing and orientation"
            )


def _sort_and_step(slices: list[_Slice], where):
    """Slices sorted along the normal and the slice step vector; checks gaps and shear."""
    n = slices[0].normal
    s = np.array([sl.position @ n for sl in slices])
    order = np.argsort(s, kind="stable")
    slices = [slices[i] for i in order]
    s = s[order]
    steps = np.diff(s)
    dup = np.flatnonzero(steps <= 1e-6 * max(1.0, np.abs(s).max()))
    if dup.size:
        a, b = slices[dup[0]], slices[dup[0] + 1]
        raise ValueError(
            f"{where}: {a.path.name} and {b.path.name} lie at the same position along the "
            f"slice normal ({s[dup[0]]:g} mm): duplicate slices, or several series or "
            "acquisitions mixed (choose one with series=...)"
        )
    step = np.median(steps)
    ratio = steps / step
    big = np.flatnonzero(ratio > 1.5)
    if big.size and np.all(np.abs(ratio[big] - np.round(ratio[big])) < 0.05):
        i = big[0]
        missing = int(np.round(ratio[i])) - 1
        raise ValueError(
            f"{where}: a gap in the series: {missing} slice(s) missing between "
            f"{slices[i].path.name} and {slices[i + 1].path.name} (positions {s[i]:g} and "
            f"{s[i + 1]:g} mm along the normal, {steps[i]:g} mm apart where the other slices "
            f"are {step:g} mm apart)"
        )
    if np.abs(steps - step).max() > STEP_TOL * step:
        i = int(np.argmax(np.abs(steps - step)))
        raise ValueError(
            f"{where}: uneven slice spacing: the steps along the slice normal range from "
            f"{steps.min():g} to {steps.max():g} mm (e.g. {steps[i]:g} mm between "
            f"{slices[i].path.name} and {slices[i + 1].path.name}); a regular grid needs "
            "equal steps. Resample the series onto an even grid first"
        )
    dz = (s[-1] - s[0]) / (len(s) - 1)
    offset = (slices[-1].position - slices[0].position) / (len(s) - 1)
    lateral = offset - dz * n
    if np.linalg.norm(lateral) > SHEAR_TOL * dz + 1e-4:
        raise ValueError(
            f"{where}: the slices are shifted sideways by {np.linalg.norm(lateral):g} mm per "
            f"slice (a {np.degrees(np.arctan2(np.linalg.norm(lateral), dz)):.2f} degree tilt, "
            "e.g. CT gantry tilt): a sheared grid cannot be sampled as axis-aligned voxels; "
            "resample it onto an orthogonal grid first"
        )
    return slices, float(dz)


def _pixels(pydicom, sl: _Slice) -> np.ndarray:
    """The slice's stored values ``(rows, cols)``, length checked before decoding."""
    try:
        ds = pydicom.dcmread(str(sl.path))
    except MemoryError:
        raise
    except Exception as e:
        raise ValueError(f"{sl.path}: not a readable DICOM file ({e})") from e
    if "PixelData" not in ds:
        raise ValueError(f"{sl.path}: the DICOM file holds no pixel data")
    declared = sl.rows * sl.cols * sl.bits // 8
    got = len(ds.PixelData)
    if got not in (declared, declared + 1):  # pixel data is padded to an even length
        raise ValueError(
            f"{sl.path}: Rows x Columns x BitsAllocated declare {declared} bytes of pixel "
            f"data, but the file holds {got}; the file is truncated or corrupt"
        )
    try:
        arr = ds.pixel_array
    except MemoryError:
        raise
    except Exception as e:
        raise ValueError(f"{sl.path}: cannot decode the pixel data ({e})") from e
    if arr.shape != (sl.rows, sl.cols):
        raise ValueError(
            f"{sl.path}: pixel data of shape {arr.shape}, expected {(sl.rows, sl.cols)}"
        )
    return arr


def _rescaled(raw: list[np.ndarray], slices: list[_Slice]) -> np.ndarray:
    """Stack ``[x, y, z]`` with the rescale applied; integers kept when it is integral."""
    stack = np.stack([r.T for r in raw], axis=-1)  # (cols, rows, n) = [x, y, z]
    slope = np.array([s.slope for s in slices])
    inter = np.array([s.intercept for s in slices])
    if np.all(slope == 1) and np.all(inter == 0):
        return stack
    integral = np.all(slope == np.round(slope)) and np.all(inter == np.round(inter))
    if integral:
        out = stack.astype(np.int64) * slope.astype(np.int64) + inter.astype(np.int64)
        for dt in (np.int16, np.int32):
            info = np.iinfo(dt)
            if out.min() >= info.min and out.max() <= info.max:
                return out.astype(dt)
        return out
    return (stack * slope + inter).astype(np.float32)


def _collect(source, where, series):
    """The slices of the chosen series from a folder or a list of files."""
    if isinstance(source, Path):
        files = sorted(p for p in source.iterdir() if not p.name.startswith(".") and _regular(p))
        strict = False
    else:
        strict = True
        files = []
        for p in source:
            try:
                files.append(Path(os.fspath(p)).expanduser())
            except TypeError:
                raise TypeError(f"DICOM files must be paths, got {type(p).__name__}") from None
        for f in files:
            if not f.exists():
                raise FileNotFoundError(f"no such DICOM file: {str(f)!r}")
    if not files:
        raise ValueError(f"{where}: contains no .tif/.tiff slices and no DICOM image files")
    pydicom = _pydicom()
    slices = []
    for f in files:
        ds = _read_header(pydicom, f, strict=strict)
        if ds is not None:
            slices.append(_Slice(ds, f))
    if not slices:
        raise ValueError(f"{where}: contains no .tif/.tiff slices and no DICOM image files")
    groups: dict[str, list[_Slice]] = {}
    for s in slices:
        groups.setdefault(s.uid, []).append(s)
    if series is not None:
        if str(series) not in groups:
            raise ValueError(
                f"{where}: no series with SeriesInstanceUID {series!r}; the series are:\n"
                + _series_list(groups)
            )
        return groups[str(series)]
    if len(groups) > 1:
        kind = "mixes" if strict else "holds"
        raise ValueError(
            f"{where}: {kind} {len(groups)} DICOM series; choose one with "
            "series=SeriesInstanceUID (CLI: --series UID). The series are:\n" + _series_list(groups)
        )
    return slices


def load_series(source, *, series=None, oriented: bool = True):
    """``(values [x, y, z], spacing, origin, direction)`` of one DICOM series.

    ``source``: a folder (every non-hidden file in it that is DICOM; other files
    are skipped) or a list of files (each must be DICOM). ``series``: the
    ``SeriesInstanceUID`` to read when there are several. Coordinates are LPS mm.
    """
    where = source if isinstance(source, Path) else f"the {len(source)} DICOM files"
    slices = _collect(source, where, series)
    pydicom = _pydicom()
    if len(slices) < 2:
        raise ValueError(f"{where}: the series has {len(slices)} slice; a volume needs at least 2")
    _consistent(slices, where)
    slices, dz = _sort_and_step(slices, where)
    raw = [_pixels(pydicom, s) for s in slices]
    dtypes = Counter(r.dtype for r in raw)
    if len(dtypes) > 1:
        raise ValueError(f"{where}: mixed series: slices store different pixel types {dtypes}")
    values = _rescaled(raw, slices)
    first = slices[0]
    spacing = np.array([first.pixel_spacing[1], first.pixel_spacing[0], dz])
    direction = np.stack([first.row_dir, first.col_dir, first.normal], axis=1)
    return values, spacing, first.position.copy(), direction if oriented else None


def series_of(path: Path) -> str:
    """The SeriesInstanceUID of one DICOM file (to load the series it belongs to)."""
    ds = _read_header(_pydicom(), path, strict=True)
    return str(ds.get("SeriesInstanceUID", "")) or "(no SeriesInstanceUID)"
