"""Untrusted input files and interrupted writes (issue 15).

Loaders: a header must not make isojax open files outside its folder (nor a FIFO,
which would hang), and its declared sizes are checked against the file before
anything is allocated. Writers: outputs appear complete or not at all. A
hypothesis fuzz test feeds mutated NRRD / NIfTI / NPY / NPZ files to the loaders.
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import io
import os
import signal
import stat
import tempfile
import tracemalloc
import zipfile
from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import isojax
from isojax._atomic import TEMP_MARK, atomic_open, atomic_path

ARR = np.arange(4 * 3 * 5, dtype=np.int16).reshape(4, 3, 5) - 20


@contextlib.contextmanager
def no_hang(seconds: int = 10):
    """Fail (instead of hanging the suite) if the block takes longer than ``seconds``."""

    def alarm(signum, frame):
        raise TimeoutError(f"took more than {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def opened_paths(monkeypatch):
    """Record every path opened through ``open``/``os.open`` inside the block."""
    seen = []
    real_open, real_os_open = open, os.open

    def rec_open(file, *a, **k):
        if isinstance(file, str | os.PathLike):
            seen.append(os.path.realpath(file))
        return real_open(file, *a, **k)

    def rec_os_open(path, *a, **k):
        seen.append(os.path.realpath(path))
        return real_os_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", rec_open)
    monkeypatch.setattr(os, "open", rec_os_open)
    try:
        yield seen
    finally:
        monkeypatch.setattr("builtins.open", real_open)
        monkeypatch.setattr(os, "open", real_os_open)


def write_nhdr(folder: Path, data_file: str, *, sizes=(4, 3, 5), extra: str = "") -> Path:
    hdr = folder / "scan.nhdr"
    hdr.write_text(
        "NRRD0004\n"
        "type: int16\n"
        "dimension: 3\n"
        f"sizes: {' '.join(map(str, sizes))}\n"
        "endian: little\n"
        "encoding: raw\n"
        f"{extra}"
        f"data file: {data_file}\n\n"
    )
    return hdr


def raw_bytes(arr=ARR) -> bytes:
    return np.asarray(arr, "<i2").tobytes(order="F")


# --------------------------------------------------------------------------- detached data


def test_detached_data_inside_the_folder_is_read(tmp_path):
    (tmp_path / "scan.raw").write_bytes(raw_bytes())
    vol = isojax.load(write_nhdr(tmp_path, "scan.raw"))
    np.testing.assert_array_equal(vol.values, ARR)
    sub = tmp_path / "data"
    sub.mkdir()
    (sub / "s.raw").write_bytes(raw_bytes())
    np.testing.assert_array_equal(isojax.load(write_nhdr(tmp_path, "data/s.raw")).values, ARR)


def test_detached_data_outside_the_folder_is_refused_before_opening(tmp_path, monkeypatch):
    scans = tmp_path / "scans"
    scans.mkdir()
    secret = tmp_path / "secret.raw"
    secret.write_bytes(raw_bytes())
    for name in ("../secret.raw", str(secret), "sub/../../secret.raw"):
        hdr = write_nhdr(scans, name)
        with opened_paths(monkeypatch) as seen, pytest.raises(ValueError) as e:
            isojax.load(hdr)
        msg = str(e.value)
        assert "outside the header's folder" in msg and "allow_outside=True" in msg
        assert "bytes" not in msg  # nothing read, nothing told about the file
        assert str(secret) not in seen  # refused before anything is opened
    # the explicit opt-out for trusted layouts
    vol = isojax.load(write_nhdr(scans, "../secret.raw"), allow_outside=True)
    np.testing.assert_array_equal(vol.values, ARR)


def test_symlink_pointing_outside_is_refused(tmp_path, monkeypatch):
    scans = tmp_path / "scans"
    scans.mkdir()
    secret = tmp_path / "secret.raw"
    secret.write_bytes(raw_bytes())
    (scans / "link.raw").symlink_to(secret)
    with opened_paths(monkeypatch) as seen, pytest.raises(ValueError, match="outside"):
        isojax.load(write_nhdr(scans, "link.raw"))
    assert str(secret) not in seen
    # a link to a folder outside is refused the same way
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "x.raw").write_bytes(raw_bytes())
    (scans / "dir").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="outside"):
        isojax.load(write_nhdr(scans, "dir/x.raw"))
    # control: a link that stays inside the folder is fine
    (scans / "real.raw").write_bytes(raw_bytes())
    (scans / "inner.raw").symlink_to(scans / "real.raw")
    np.testing.assert_array_equal(isojax.load(write_nhdr(scans, "inner.raw")).values, ARR)


def test_fifo_is_refused_not_a_hang(tmp_path):
    fifo = tmp_path / "data.raw"
    os.mkfifo(fifo)
    with no_hang(), pytest.raises(ValueError, match="FIFO"):
        isojax.load(write_nhdr(tmp_path, "data.raw"))
    # the volume file itself a FIFO: refused as well
    for name in ("vol.nrrd", "vol.npy", "vol.nii"):
        os.mkfifo(tmp_path / name)
        with no_hang(), pytest.raises(ValueError, match="FIFO"):
            isojax.load(tmp_path / name)
    os.mkfifo(tmp_path / "raw.bin")
    with no_hang(), pytest.raises(ValueError, match="FIFO"):
        isojax.io.load_raw(tmp_path / "raw.bin", (2, 2, 2), "uint8")


def test_missing_data_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        isojax.load(write_nhdr(tmp_path, "nothing.raw"))


def test_multi_file_data_is_refused_clearly(tmp_path):
    with pytest.raises(ValueError, match="several files"):
        isojax.load(write_nhdr(tmp_path, "slice%03d.raw 0 4 1"))


# --------------------------------------------------------------------------- sizes


def test_raw_size_mismatch(tmp_path):
    (tmp_path / "short.raw").write_bytes(raw_bytes()[:-2])
    with pytest.raises(ValueError, match="declares 120 bytes"):
        isojax.load(write_nhdr(tmp_path, "short.raw"))
    (tmp_path / "long.raw").write_bytes(raw_bytes() + b"\0\0")
    with pytest.raises(ValueError, match="does not match"):
        isojax.load(write_nhdr(tmp_path, "long.raw"))
    # byte skip and line skip are honoured, and counted in the check
    (tmp_path / "skip.raw").write_bytes(b"junk line\n" + b"xyz" + raw_bytes())
    hdr = write_nhdr(tmp_path, "skip.raw", extra="line skip: 1\nbyte skip: 3\n")
    np.testing.assert_array_equal(isojax.load(hdr).values, ARR)
    (tmp_path / "tail.raw").write_bytes(b"any header of any length" + raw_bytes())
    hdr = write_nhdr(tmp_path, "tail.raw", extra="byte skip: -1\n")
    np.testing.assert_array_equal(isojax.load(hdr).values, ARR)


def attached_nrrd(path: Path, sizes: str, body: bytes, encoding: str = "gzip", kind="int16"):
    head = (
        f"NRRD0004\ntype: {kind}\ndimension: 3\nsizes: {sizes}\nendian: little\n"
        f"encoding: {encoding}\n\n"
    )
    path.write_bytes(head.encode() + body)
    return path


def traced_peak(fn):
    tracemalloc.start()
    try:
        try:
            fn()
        finally:
            peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return peak


def test_header_sizes_are_not_allocated_before_the_check(tmp_path):
    """A tiny file that claims 10^4 x 10^4 x 10^4 samples: a clear error, no allocation."""
    cases = [
        attached_nrrd(tmp_path / "a.nrrd", "10000 10000 10000", gzip.compress(raw_bytes())),
        attached_nrrd(tmp_path / "b.nrrd", "10000 10000 10000", raw_bytes(), "raw"),
        attached_nrrd(tmp_path / "c.nrrd", "4000 4000 4000", bz2.compress(raw_bytes()), "bzip2"),
    ]
    npy = tmp_path / "big.npy"
    buf = io.BytesIO()
    np.save(buf, ARR)
    npy.write_bytes(buf.getvalue().replace(b"(4, 3, 5)", b"(4000, 3000, 5000)"))
    cases.append(npy)
    npz = tmp_path / "big.npz"
    with zipfile.ZipFile(npz, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("values.npy", npy.read_bytes())
    cases.append(npz)
    hdr = nib.Nifti1Header()
    hdr.set_data_shape((2000, 2000, 2000))
    hdr.set_data_dtype(np.int16)
    img = nib.Nifti1Image(ARR, np.eye(4))
    small = img.to_bytes()
    nii = tmp_path / "big.nii"
    nii.write_bytes(bytes(hdr.binaryblock) + small[348:])
    cases.append(nii)
    niigz = tmp_path / "big.nii.gz"
    niigz.write_bytes(gzip.compress(nii.read_bytes()))
    cases.append(niigz)
    for path in cases:
        err = []

        def run(path=path, err=err):
            try:
                isojax.load(path)
            except ValueError as e:
                err.append(str(e))

        peak = traced_peak(run)
        assert err, f"{path.name}: no error"
        assert str(path) in err[0] and ("declares" in err[0] or "claims" in err[0]), err[0]
        assert peak < 8 << 20, f"{path.name}: {peak / 2**20:.0f} MiB allocated"


def test_nifti_and_npy_size_checks_accept_good_files(tmp_path):
    img = nib.Nifti1Image(ARR, np.diag([2.0, 3.0, 1.5, 1.0]))
    for name in ("a.nii", "a.nii.gz"):
        nib.save(img, tmp_path / name)
        np.testing.assert_array_equal(isojax.load(tmp_path / name).values, ARR)
    # one byte short of the header's claim: refused
    short = tmp_path / "short.nii"
    short.write_bytes((tmp_path / "a.nii").read_bytes()[:-1])
    with pytest.raises(ValueError, match="declares"):
        isojax.load(short)
    np.save(tmp_path / "a.npy", ARR)
    (tmp_path / "b.npy").write_bytes((tmp_path / "a.npy").read_bytes()[:-1])
    with pytest.raises(ValueError, match="declares"):
        isojax.load(tmp_path / "b.npy")


def test_nrrd_encodings_round_trip(tmp_path):
    f = ARR.astype(np.float32) / 7
    for enc in ("raw", "gzip", "bzip2", "ascii"):
        p = tmp_path / f"{enc}.nrrd"
        nrrd.write(str(p), f, {"encoding": enc, "spacings": [1.0, 2.0, 3.0]})
        vol = isojax.load(p)
        np.testing.assert_allclose(vol.values, f, rtol=1e-6)
        np.testing.assert_array_equal(vol.spacing, [1.0, 2.0, 3.0])


def test_truncated_gzip_is_a_clear_error(tmp_path):
    body = gzip.compress(raw_bytes())
    p = attached_nrrd(tmp_path / "t.nrrd", "4 3 5", body[: len(body) // 2])
    with pytest.raises(ValueError, match="t.nrrd"):
        isojax.load(p)
    p = attached_nrrd(tmp_path / "u.nrrd", "4 3 4", body)  # one slice fewer declared
    with pytest.raises(ValueError, match="does not match"):
        isojax.load(p)


# --------------------------------------------------------------------------- atomic writes


def strays(folder: Path):
    return [p.name for p in folder.iterdir() if TEMP_MARK in p.name]


def test_atomic_open_failure_keeps_previous_file(tmp_path):
    out = tmp_path / "out.bin"
    out.write_bytes(b"previous result")
    with pytest.raises(RuntimeError), atomic_open(out) as f:
        f.write(b"new partial ...")
        raise RuntimeError("disk full, say")
    assert out.read_bytes() == b"previous result"
    assert strays(tmp_path) == []
    with atomic_open(out, "w") as f:
        f.write("complete")
    assert out.read_text() == "complete" and strays(tmp_path) == []


def test_atomic_open_is_invisible_until_complete(tmp_path):
    out = tmp_path / "new.txt"
    with atomic_open(out, "w") as f:
        f.write("half")
        assert not out.exists()  # nothing under the name while writing
        assert len(strays(tmp_path)) == 1
    assert out.read_text() == "half"


def test_atomic_permissions_and_links(tmp_path):
    umask = os.umask(0o027)
    try:
        with atomic_open(tmp_path / "a", "w") as f:
            f.write("x")
    finally:
        os.umask(umask)
    mode = stat.S_IMODE(os.stat(tmp_path / "a").st_mode)
    assert mode == 0o666 & ~isojax._atomic._umask  # as open() would make it
    os.chmod(tmp_path / "a", 0o600)
    with atomic_open(tmp_path / "a", "w") as f:
        f.write("y")
    assert stat.S_IMODE(os.stat(tmp_path / "a").st_mode) == 0o600  # kept
    (tmp_path / "link").symlink_to(tmp_path / "a")
    with atomic_open(tmp_path / "link", "w") as f:
        f.write("via link")
    assert (tmp_path / "link").is_symlink() and (tmp_path / "a").read_text() == "via link"
    with pytest.raises(FileNotFoundError, match="output directory"):
        with atomic_open(tmp_path / "missing" / "x"):
            pass
    with pytest.raises(IsADirectoryError):
        with atomic_open(tmp_path):
            pass


def test_atomic_path_and_save_npz(tmp_path):
    out = tmp_path / "m.txt"
    with pytest.raises(KeyboardInterrupt), atomic_path(out) as tmp:
        tmp.write_text("partial")
        raise KeyboardInterrupt
    assert not out.exists() and strays(tmp_path) == []
    vol = isojax.Volume(ARR, spacing=(1, 2, 3))
    p = isojax.io.save_npz(tmp_path / "v", vol)
    np.testing.assert_array_equal(isojax.load(p).values, ARR)
    assert strays(tmp_path) == []


# --------------------------------------------------------------------------- fuzzing


def _seed_files() -> dict[str, list[tuple[str, bytes]]]:
    """Small valid files of each format (name -> [(file name, bytes)])."""
    out = {}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for enc in ("raw", "gzip", "ascii"):
            nrrd.write(str(d / "x.nrrd"), ARR, {"encoding": enc, "space origin": [1, 2, 3]})
            out[f"nrrd-{enc}"] = [("x.nrrd", (d / "x.nrrd").read_bytes())]
        hdr = (
            b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 5\nendian: little\n"
            b"encoding: raw\nspacings: 1 2 3\ndata file: x.raw\n\n"
        )
        out["nhdr"] = [("x.nhdr", hdr), ("x.raw", raw_bytes())]
        img = nib.Nifti1Image(ARR, np.diag([2.0, 3.0, 1.5, 1.0]))
        out["nii"] = [("x.nii", img.to_bytes())]
        out["nii.gz"] = [("x.nii.gz", gzip.compress(img.to_bytes()))]
        buf = io.BytesIO()
        np.save(buf, ARR)
        out["npy"] = [("x.npy", buf.getvalue())]
        buf = io.BytesIO()
        np.savez_compressed(buf, values=ARR, spacing=np.ones(3))
        out["npz"] = [("x.npz", buf.getvalue())]
    return out


SEEDS = _seed_files()
NASTY_LINES = [
    b"sizes: 100000 100000 100000",
    b"sizes: 0 3 5",
    b"sizes: -4 3 5",
    b"sizes: 4 3",
    b"dimension: 0",
    b"dimension: 99999999999999999999",
    b"type: block",
    b"type: float",
    b"encoding: hex",
    b"encoding: bzip2",
    b"endian: middle",
    b"data file: ../../etc/passwd",
    b"data file: /dev/zero",
    b"data file: LIST",
    b"byte skip: -1",
    b"byte skip: 999999999",
    b"line skip: 999999999",
    b"space directions: (1,0,0) (0,nan,0) (0,0,1)",
    b"space origin: (inf,0,0)",
    b"spacings: 0 -1 nan",
    b"sizes: 4 3 5 1",
    b"no colon here",
    b"\xff\xfe\x00garbage",
]


@st.composite
def mutated(draw):
    kind = draw(st.sampled_from(sorted(SEEDS)))
    files = [[name, bytearray(data)] for name, data in SEEDS[kind]]
    target = files[0][1] if draw(st.booleans()) or len(files) == 1 else files[1][1]
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "append", "line", "int", "splice"]))
        n = len(target)
        if op == "flip" and n:
            i = draw(st.integers(0, min(n - 1, 600)))
            target[i] = draw(st.integers(0, 255))
        elif op == "truncate" and n:
            del target[draw(st.integers(0, n - 1)) :]
        elif op == "append":
            target += draw(st.binary(max_size=64))
        elif op == "line" and kind.startswith(("nrrd", "nhdr")):
            lines = bytes(target).split(b"\n")
            i = draw(st.integers(1, max(1, min(len(lines) - 1, 12))))
            lines.insert(i, draw(st.sampled_from(NASTY_LINES)))
            if draw(st.booleans()) and len(lines) > i + 1:
                del lines[i + 1]
            target[:] = b"\n".join(lines)
        elif op == "int" and n >= 8:
            # overwrite a little-endian integer inside the binary header (dims, offsets)
            i = draw(st.integers(0, min(n, 352) - 4))
            v = draw(st.sampled_from([0, 1, 7, 348, 540, 2**15 - 1, 2**31 - 1, 2**32 - 1]))
            target[i : i + 4] = v.to_bytes(4, "little")
        elif op == "splice" and n:
            i = draw(st.integers(0, n))
            target[i:i] = draw(st.binary(min_size=1, max_size=16))
    return kind, [(name, bytes(data)) for name, data in files]


ALLOWED = (ValueError, TypeError, FileNotFoundError)


@settings(
    max_examples=500,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
    database=None,
)
@given(case=mutated())
def test_fuzz_loaders(case):
    """Every mutated file gives a Volume or an isojax error: no hang, crash or big allocation."""
    _, files = case
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for name, data in files:
            (d / name).write_bytes(data)
        error = []

        def run():
            try:
                vol = isojax.load(d / files[0][0])
                assert isinstance(vol, isojax.Volume)
            except ALLOWED as e:
                error.append(e)

        with no_hang(20):
            peak = traced_peak(run)
        if error:
            assert str(error[0]), "an error needs a message"
        assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB allocated for a file of a few kB"
