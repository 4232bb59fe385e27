"""The file readers behind :func:`isojax.load`: each checks what an untrusted file
declares (sizes, detached data paths) before it reads or allocates anything."""

from __future__ import annotations

import io
import operator
import os
import re
import stat
import zipfile
import zlib
from pathlib import Path

import numpy as np

from isojax import _frame
from isojax.volume import Volume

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


def _volume(values, spacing, origin, override, path, direction=None) -> Volume:
    """Build the Volume, prefixing validation errors with the file name."""
    if override is not None:
        spacing = override
    try:
        return Volume(
            _native(np.asarray(values)), spacing=spacing, origin=origin, direction=direction
        )
    except (TypeError, ValueError) as e:
        raise type(e)(f"{path}: {e}") from e


def _is_zarr(path: Path) -> bool:
    """A zarr store: a ``.zarr`` suffix, or a directory with zarr metadata (v2 or v3)."""
    return _suffix(path) == ".zarr" or (
        path.is_dir() and any((path / m).exists() for m in ("zarr.json", ".zarray", ".zgroup"))
    )


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


# --------------------------------------------------------------------------- untrusted files
#
# Scans come from other labs and through web services: a header must neither make
# the reader open a file of its choosing nor allocate what its sizes claim before
# the file is known to hold that much.

#: Largest output of DEFLATE (gzip, zip) per input byte (RFC 1951: 258 bytes per
#: 2 bits at best, 1032:1), plus slack for headers.
_DEFLATE_RATIO = 1032
_NPY_MAX_HEADER = 100_000
#: What corrupt or truncated compressed data raises (gzip, bz2, zip members).
_DECODE_ERRORS = (OSError, EOFError, zlib.error)


def _check_regular(path: Path, what: str = "file") -> None:
    """Refuse FIFOs, devices and sockets before opening (opening a FIFO blocks)."""
    st = os.stat(path)  # follows links, opens nothing
    if not stat.S_ISREG(st.st_mode):
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "not a regular file"
        raise ValueError(f"{path}: the {what} is {kind}; isojax reads only regular files")


def _confined(header: Path, name: str, allow_outside: bool, what: str) -> Path:
    """The file ``name`` named by ``header``, resolved relative to the header's folder.

    Symbolic links are resolved first; a target outside the header's folder is
    refused unless ``allow_outside``. Nothing is opened.
    """
    folder = header.parent
    target = Path(os.path.realpath(folder / os.path.expanduser(name)))
    root = Path(os.path.realpath(folder))
    if not allow_outside and not target.is_relative_to(root):
        raise ValueError(
            f"{header}: the {what} {name!r} resolves to {str(target)!r}, outside the "
            f"header's folder {str(root)!r}; refused (a header must not make isojax open "
            "arbitrary files). Pass allow_outside=True for a layout you trust"
        )
    if not target.exists():
        raise FileNotFoundError(f"{header}: the {what} {name!r} does not exist ({str(target)!r})")
    _check_regular(target, what)
    return target


def _open_confined(target: Path):
    """Open a checked path without following a link swapped in since, nor blocking."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    fd = os.open(target, flags)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ValueError(f"{target}: not a regular file; isojax reads only regular files")
    return os.fdopen(fd, "rb")


def _read_capped(stream, limit: int) -> bytearray:
    """At most ``limit + 1`` bytes of ``stream``, read in chunks (never ``limit`` at once)."""
    out = bytearray()
    while len(out) <= limit:
        chunk = stream.read(min(1 << 22, limit + 1 - len(out)))
        if not chunk:
            break
        out += chunk
    return out


def _mismatch(path, declared: int, got: str) -> ValueError:
    return ValueError(
        f"{path}: the header declares {declared} bytes of data, but {got}; the header "
        "does not match the file (truncated or corrupt?)"
    )


def _check_compressed(path, declared: int, compressed: int) -> None:
    if declared > _DEFLATE_RATIO * compressed + 1024:
        raise _mismatch(
            path, declared, f"the {compressed} compressed bytes cannot expand to that much"
        )


# --------------------------------------------------------------------------- readers


def _npy_header(stream, size: int, where):
    """``(shape, fortran, dtype, data_offset)`` of an ``.npy`` stream of ``size`` bytes.

    The header's length is checked against ``size`` before it is read, and the
    data's declared length must be exactly what follows the header.
    """
    fmt = np.lib.format
    prefix = bytes(_read_capped(stream, 11))
    if len(prefix) < 10 or prefix[:6] != fmt.MAGIC_PREFIX:
        raise ValueError(f"{where}: not a readable .npy file (no NumPy magic string)")
    major = prefix[6]
    if major == 1:
        hlen, start = int.from_bytes(prefix[8:10], "little"), 10
    elif major == 2 and len(prefix) >= 12:
        hlen, start = int.from_bytes(prefix[8:12], "little"), 12
    else:
        raise ValueError(f"{where}: unsupported .npy format version {major}.{prefix[7]}")
    if start + hlen > size or hlen > _NPY_MAX_HEADER:
        raise ValueError(
            f"{where}: the .npy header claims {hlen} bytes, more than the file's {size}"
        )
    rest = bytes(_read_capped(stream, start + hlen - len(prefix) - 1))
    buf = io.BytesIO(prefix + rest)
    buf.seek(8)
    try:
        read = fmt.read_array_header_1_0 if major == 1 else fmt.read_array_header_2_0
        shape, fortran, dtype = read(buf, max_header_size=_NPY_MAX_HEADER)
    except MemoryError:
        raise
    except Exception as e:  # ValueError, SyntaxError, tokenize.TokenError, ... on a bad header
        raise ValueError(f"{where}: not a readable .npy header ({e})") from e
    if dtype.hasobject:
        raise TypeError(
            f"{where}: holds an object array, which cannot be loaded without "
            "unpickling; save a numeric array instead"
        )
    count = 1
    for n in shape:
        count *= int(n)
    declared = count * dtype.itemsize
    if start + hlen + declared != size:
        raise _mismatch(where, declared, f"{size - start - hlen} follow the .npy header")
    return shape, fortran, dtype, start + hlen


def _load_npy(path: Path):
    size = os.stat(path).st_size
    with open(path, "rb") as f:
        _npy_header(f, size, path)  # before numpy allocates what the header says
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{path}: not a readable .npy file ({e})") from e
    arr, _ = _to_3d(arr, path)
    return arr, 1.0, 0.0


def _npz_member(zf: zipfile.ZipFile, name: str, path: Path) -> np.ndarray:
    """One array of an ``.npz``, its sizes checked against the archive first."""
    info = zf.getinfo(name + ".npy")
    where = f"{path} [{name}]"
    if info.compress_type == zipfile.ZIP_STORED:
        if info.file_size != info.compress_size:
            raise _mismatch(where, info.file_size, f"{info.compress_size} are stored")
    elif info.compress_type == zipfile.ZIP_DEFLATED:
        _check_compressed(where, info.file_size, info.compress_size)
    else:
        raise ValueError(
            f"{where}: compressed with zip method {info.compress_type}; NumPy writes only "
            "stored or deflated members"
        )
    try:
        with zf.open(info) as m:
            _npy_header(m, info.file_size, where)
        with zf.open(info) as m:
            return np.lib.format.read_array(m, allow_pickle=False)
    except (zipfile.BadZipFile, *_DECODE_ERRORS) as e:  # zlib, CRC and truncation errors
        raise ValueError(f"{where}: unreadable archive member ({e})") from e


def _load_npz(path: Path, key: str | None):
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise ValueError(f"{path}: not a readable .npz archive ({e})") from e
    with zf:
        names = [n[: -len(".npy")] for n in zf.namelist() if n.endswith(".npy")]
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
        arr = _npz_member(zf, vname, path)
        spacing = _npz_member(zf, "spacing", path) if "spacing" in names else 1.0
        origin = _npz_member(zf, "origin", path) if "origin" in names else 0.0
        if vname == "spacing":
            spacing = 1.0
        if vname == "origin":
            origin = 0.0
    arr, _ = _to_3d(arr, path)
    return arr, spacing, origin


_NRRD_TYPES = {
    name: code
    for names, code in (
        ("signed char|int8|int8_t", "i1"),
        ("uchar|unsigned char|uint8|uint8_t", "u1"),
        ("short|short int|signed short|signed short int|int16|int16_t", "i2"),
        ("ushort|unsigned short|unsigned short int|uint16|uint16_t", "u2"),
        ("int|signed int|int32|int32_t", "i4"),
        ("uint|unsigned int|uint32|uint32_t", "u4"),
        ("longlong|long long|long long int|signed long long|signed long long int", "i8"),
        ("int64|int64_t", "i8"),
        ("ulonglong|unsigned long long|unsigned long long int|uint64|uint64_t", "u8"),
        ("float", "f4"),
        ("double", "f8"),
    )
    for name in names.split("|")
}
_NRRD_ENCODINGS = {
    "raw": "raw",
    "gzip": "gzip",
    "gz": "gzip",
    "bzip2": "bzip2",
    "bz2": "bzip2",
    "ascii": "ascii",
    "text": "ascii",
    "txt": "ascii",
}


def _nrrd_int(header, names, default, path) -> int:
    for name in names:
        if name in header:
            v = header[name]
            if isinstance(v, int | np.integer) and not isinstance(v, bool):
                return int(v)
            raise ValueError(f"{path}: NRRD field {name!r} must be an integer, got {v!r}")
    return default


def _nrrd_layout(header, path):
    """``(sizes, dtype, encoding)`` from a parsed header, every field checked."""
    dim = _nrrd_int(header, ("dimension",), None, path)
    if dim is None or not 1 <= dim <= 16:
        raise ValueError(f"{path}: NRRD 'dimension' must be an integer in 1..16, got {dim!r}")
    sizes = header.get("sizes")
    try:
        sizes = [operator.index(n) for n in np.asarray(sizes).ravel()]
    except (TypeError, ValueError):
        sizes = None
    if sizes is None or len(sizes) != dim or any(n < 1 for n in sizes):
        raise ValueError(
            f"{path}: NRRD 'sizes' must be {dim} positive integers, got {header.get('sizes')!r}"
        )
    kind = header.get("type")
    code = _NRRD_TYPES.get(str(kind).strip().lower()) if kind is not None else None
    if code is None:
        raise ValueError(f"{path}: unsupported NRRD sample type {kind!r}")
    encoding = _NRRD_ENCODINGS.get(str(header.get("encoding", "")).strip().lower())
    if encoding is None:
        raise ValueError(
            f"{path}: unsupported NRRD encoding {header.get('encoding')!r} (isojax reads "
            "raw, gzip, bzip2 and ascii)"
        )
    dtype = np.dtype(code)
    if dtype.itemsize > 1 and encoding != "ascii":
        endian = str(header.get("endian", "")).strip().lower()
        if endian not in ("little", "big"):
            raise ValueError(
                f"{path}: NRRD 'endian' must be 'little' or 'big' for {dtype.itemsize}-byte "
                f"samples, got {header.get('endian')!r}"
            )
        dtype = dtype.newbyteorder("<" if endian == "little" else ">")
    return sizes, dtype, encoding


def _nrrd_data_file(header, path: Path, allow_outside: bool) -> Path | None:
    name = header.get("data file", header.get("datafile"))
    if name is None:
        return None
    name = str(name).strip()
    if name.startswith("LIST") or (" " in name and "%" in name):
        raise ValueError(
            f"{path}: detached data in several files ({name!r}) is not supported; "
            "join them into one file"
        )
    return _confined(path, name, allow_outside, "NRRD data file")


def _nrrd_body(header, fh, path: Path, allow_outside: bool) -> np.ndarray:
    """The data block, read only after its size is checked against the file."""
    import bz2
    import gzip

    sizes, dtype, encoding = _nrrd_layout(header, path)
    line_skip = _nrrd_int(header, ("line skip", "lineskip"), 0, path)
    byte_skip = _nrrd_int(header, ("byte skip", "byteskip"), 0, path)
    if line_skip < 0 or byte_skip < -1:
        raise ValueError(
            f"{path}: NRRD line skip must be >= 0 and byte skip >= -1, got "
            f"{line_skip} and {byte_skip}"
        )
    count = int(np.prod(sizes, dtype=object))
    declared = count * dtype.itemsize
    source = _nrrd_data_file(header, path, allow_outside)
    f = _open_confined(source) if source is not None else fh
    where = source if source is not None else path
    try:
        size = os.fstat(f.fileno()).st_size
        for _ in range(line_skip):
            if not f.readline():
                raise ValueError(f"{where}: NRRD line skip {line_skip} passes the end of the file")
        left = size - f.tell()
        if encoding == "raw":
            if byte_skip == -1:
                if left < declared:
                    raise _mismatch(where, declared, f"only {left} follow the header")
                f.seek(size - declared)
            else:
                if left - byte_skip != declared:
                    raise _mismatch(where, declared, f"{left - byte_skip} follow the header")
                f.seek(byte_skip, os.SEEK_CUR)
            data = np.frombuffer(_read_capped(f, declared - 1), dtype=dtype)
        elif encoding == "ascii":
            if byte_skip > 0:
                f.seek(byte_skip, os.SEEK_CUR)
            tokens = f.read().split()
            if len(tokens) != count:
                raise ValueError(
                    f"{where}: the header declares {count} samples, but the text holds "
                    f"{len(tokens)}; the header does not match the file"
                )
            try:
                data = np.array(tokens, dtype=np.float64 if dtype.kind == "f" else np.int64)
            except (ValueError, OverflowError) as e:
                raise ValueError(f"{where}: unreadable NRRD ascii samples ({e})") from e
            data = data.astype(dtype.newbyteorder("="))
        else:
            if byte_skip == -1:
                raise ValueError(f"{where}: byte skip -1 with {encoding} encoding is not supported")
            if encoding == "gzip":
                _check_compressed(where, declared + byte_skip, left)
                stream = gzip.GzipFile(fileobj=f, mode="rb")
            else:
                stream = bz2.BZ2File(f, mode="rb")
            need = declared + byte_skip
            try:
                raw = _read_capped(stream, need)
            except (*_DECODE_ERRORS, ValueError) as e:  # bad data, truncated stream
                raise ValueError(f"{where}: unreadable {encoding} data ({e})") from e
            if len(raw) != need:
                got = f"{len(raw) - byte_skip} decompress" if len(raw) < need else "more follow"
                raise _mismatch(where, declared, got)
            data = np.frombuffer(raw, dtype=dtype, offset=byte_skip)
    finally:
        if source is not None:
            f.close()
    return data.reshape(sizes, order="F")


def _read_nrrd(path: Path, allow_outside: bool):
    """``(array [x, y, ...], header)``: pynrrd's header parser, then a checked body."""
    import nrrd

    with open(path, "rb") as fh:
        try:
            header = nrrd.read_header(fh)
        except (nrrd.NRRDError, ValueError, TypeError, KeyError, IndexError, StopIteration) as e:
            raise ValueError(f"{path}: not a readable NRRD header ({e})") from e
        return _nrrd_body(header, fh, path, allow_outside), header


def _load_nrrd(path: Path, allow_outside: bool = False):
    arr, header = _read_nrrd(path, allow_outside)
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

    rows = list(directions)[:ndim] if directions is not None else [None] * ndim
    rows += [None] * (ndim - len(rows))
    arr, per_axis = _to_3d(arr, path, list(zip(spacing, mins, rows, strict=True)))
    spacing = [1.0 if s is None else s for s, _, _ in per_axis]

    origin = _finite_vector(header.get("space origin"), length=3)
    if origin is None:
        origin = [m if m is not None and np.isfinite(m) else 0.0 for _, m, _ in per_axis]
    # orientation: column i is the unit direction of axis i in the header's `space`
    vecs = [_finite_vector(r, length=3) for _, _, r in per_axis]
    direction = None
    if all(v is not None and np.linalg.norm(v) > 0 for v in vecs):
        direction = np.stack([v / np.linalg.norm(v) for v in vecs], axis=1)
        try:
            direction = _frame.as_direction(direction)
        except ValueError as e:
            raise ValueError(
                f"{path}: 'space directions' {np.stack(vecs).tolist()}: {e}; or load it "
                "with oriented=False (axis-aligned, spacing from the vectors' lengths)"
            ) from None
    return arr, spacing, origin, direction


def _read_nifti(path: Path):
    """A nibabel image of a ``.nii``/``.nii.gz`` whose sizes were checked first.

    The header (348 bytes for NIfTI-1, 540 for NIfTI-2) is parsed on its own; its
    data offset plus ``prod(shape) * itemsize`` must be the file's length (for
    ``.nii.gz``, the decompressed length, read in chunks and never past it).
    """
    import gzip

    import nibabel as nib

    gz = _suffix(path) == ".nii.gz"
    with open(path, "rb") as raw:
        size = os.fstat(raw.fileno()).st_size
        stream = gzip.GzipFile(fileobj=raw, mode="rb") if gz else raw
        try:
            head = _read_capped(stream, 539)
            n = int.from_bytes(head[:4], "little") if len(head) >= 4 else 0
            if n not in (348, 540):
                n = int.from_bytes(head[:4], "big")
            if n not in (348, 540) or len(head) < n:
                raise ValueError(f"{path}: not a NIfTI file (no 348- or 540-byte header)")
            header_cls, image_cls = (
                (nib.Nifti1Header, nib.Nifti1Image)
                if n == 348
                else (nib.Nifti2Header, nib.Nifti2Image)
            )
            try:
                # check=False: nibabel would log its complaints; ours follow below
                hdr = header_cls.from_fileobj(io.BytesIO(bytes(head[:n])), check=False)
                magic = bytes(hdr["magic"]).rstrip(b"\0")
                shape = tuple(int(d) for d in hdr.get_data_shape())
                dtype = np.dtype(hdr.get_data_dtype())
                offset = int(hdr.get_data_offset())
            except MemoryError:
                raise
            except Exception as e:  # nibabel raises many types on a corrupt header
                raise ValueError(f"{path}: not a readable NIfTI header ({e})") from e
            if magic in (b"ni1", b"ni2"):
                raise ValueError(
                    f"{path}: the header of a .hdr/.img pair (magic {magic.decode()!r}); "
                    "isojax reads single-file .nii/.nii.gz only"
                )
            if magic not in (b"n+1", b"n+2") or dtype.hasobject or dtype.kind not in "iuf":
                raise ValueError(
                    f"{path}: not a readable NIfTI header (magic {magic!r}, dtype {dtype})"
                )
            count = 1
            for d in shape:
                count *= d
            need = max(offset, n) + count * dtype.itemsize
            if gz:
                _check_compressed(path, need, size)
                body = head + _read_capped(stream, need - len(head))
                if len(body) != need:
                    got = f"{len(body)} decompress" if len(body) < need else "more follow"
                    raise _mismatch(path, need, got)
            elif size != need:
                raise _mismatch(path, need, f"the file has {size}")
        except _DECODE_ERRORS as e:  # a corrupt or truncated gzip stream
            raise ValueError(f"{path}: unreadable gzip data ({e})") from e
    try:
        if gz:
            return image_cls.from_bytes(bytes(body))
        return nib.load(str(path), mmap=False)
    except MemoryError:
        raise
    except Exception as e:  # nibabel raises many types on corrupt files
        raise ValueError(f"{path}: not a readable NIfTI file ({e})") from e


def _load_nifti(path: Path, oriented: bool = True):
    img = _read_nifti(path)
    # dataobj keeps the stored dtype (e.g. int16) unless scl_slope/inter apply.
    try:
        arr = np.asanyarray(img.dataobj)
    except MemoryError:
        raise
    except Exception as e:  # e.g. a corrupt scaling in the header
        raise ValueError(f"{path}: not a readable NIfTI file ({e})") from e
    arr, _ = _to_3d(arr, path)
    zooms = tuple(float(z) for z in img.header.get_zooms()[:3])
    if len(zooms) < 3:
        zooms = zooms + (1.0,) * (3 - len(zooms))
    zooms = [z if np.isfinite(z) and z > 0 else 1.0 for z in zooms]
    affine = img.affine
    origin = affine[:3, 3] if affine is not None else np.zeros(3)
    direction = None
    if oriented and affine is not None and np.all(np.isfinite(affine)):
        # nibabel's affine (sform, else qform): voxel -> RAS+ millimetres
        try:
            zooms, direction, _ = _frame.split_affine(affine, f"{path}: the NIfTI affine")
        except ValueError as e:
            raise ValueError(
                f"{e}; or load it with oriented=False (axis-aligned, spacing from the "
                "header's zooms)"
            ) from None
    return arr, zooms, origin, direction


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


def _has_tiff(path: Path) -> bool:
    return any(p.is_file() and p.suffix.lower() in _TIFF_SUFFIXES for p in path.iterdir())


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
