"""Atomic output files: write a temporary file beside the target, then rename it.

A run that fails or is killed while writing must never leave a partial file
under the output's name. Every writer in isojax (and in ``benchmarks/``) goes
through :func:`atomic_open` or :func:`atomic_path`:

1. a temporary file is created in the target's own folder (so that the final
   rename stays on one file system), named ``.NAME.isojax-XXXXXXXX.tmp``;
2. the caller writes it; it is flushed and ``fsync``-ed;
3. ``os.replace`` puts it onto the target's name in one step.

If the caller raises (or a ``KeyboardInterrupt`` arrives), the temporary file
is removed and the previous target, if any, is left byte for byte as it was. A
``SIGKILL`` cannot be caught: it may leave the hidden temporary file behind,
but never a partial file under the target's name.

Targets that are not regular files (``/dev/stdout``, a FIFO) are written
directly, since there is nothing to replace atomically there. A symbolic link
as target is followed: the file it points to is replaced, the link is kept.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
import threading
from pathlib import Path

__all__ = ["atomic_open", "atomic_path", "TEMP_MARK"]

#: Part of every temporary file's name (tests look for stray ones with it).
TEMP_MARK = ".isojax-"

_umask_lock = threading.Lock()
_umask: int | None = None


def _file_mode() -> int:
    """Permissions a plain ``open(path, "w")`` would give: 0o666 less the umask."""
    global _umask
    with _umask_lock:
        if _umask is None:
            _umask = os.umask(0o022)  # read it (os.umask has no getter) ...
            os.umask(_umask)  # ... and put it back
    return 0o666 & ~_umask


def _target(path) -> tuple[Path, bool]:
    """The file to replace (links followed) and whether it is written atomically."""
    p = Path(os.fspath(path)).expanduser()
    real = Path(os.path.realpath(p))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return real, True
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(f"output {str(p)!r} is a directory, not a file")
    return real, stat.S_ISREG(st.st_mode)


def _temp_in(folder: Path, name: str) -> tuple[int, str]:
    if not folder.is_dir():
        raise FileNotFoundError(f"output directory does not exist: {str(folder)!r}")
    return tempfile.mkstemp(dir=folder, prefix=f".{name}{TEMP_MARK}", suffix=".tmp")


def _finish(tmp: str, target: Path, mode: int) -> None:
    os.chmod(tmp, mode)
    os.replace(tmp, target)
    with contextlib.suppress(OSError):  # the rename's directory entry: best effort
        dfd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def _mode_for(target: Path) -> int:
    try:
        return stat.S_IMODE(os.stat(target).st_mode)  # an existing file keeps its permissions
    except FileNotFoundError:
        return _file_mode()


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", **kwargs):
    """Open ``path`` for writing so that it appears complete or not at all.

    Parameters
    ----------
    path : str or os.PathLike
        The output file.
    mode : {"wb", "w"}
        Binary or text; ``kwargs`` (e.g. ``encoding``, ``newline``) go to
        :func:`open` for text.

    Yields
    ------
    file object
        Write to it; on a normal exit of the ``with`` block the data is flushed,
        synced and renamed onto ``path``. On an exception nothing is renamed
        and the temporary file is removed.

    >>> import pathlib, tempfile
    >>> from isojax._atomic import atomic_open
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> with atomic_open(out, "w") as f:
    ...     _ = f.write("hello")
    >>> out.read_text()
    'hello'
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes whole files: mode 'wb' or 'w', got {mode!r}")
    target, atomic = _target(path)
    if not atomic:  # a stream or device: nothing to replace
        with open(target, mode, **kwargs) as f:
            yield f
        return
    fd, tmp = _temp_in(target.parent, target.name)
    with _removed_on_error(tmp):
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        _finish(tmp, target, _mode_for(target))


@contextlib.contextmanager
def atomic_path(path):
    """A temporary path to write ``path`` by name (for writers that only take names).

    The temporary name ends with ``.tmp``, not the target's suffix: writers that
    choose a format from the name must be told the format explicitly. After
    a normal exit the file is synced and renamed onto ``path``; on an exception
    it is removed.

    Yields
    ------
    pathlib.Path
        Where to write.
    """
    target, atomic = _target(path)
    if not atomic:
        yield target
        return
    fd, tmp = _temp_in(target.parent, target.name)
    os.close(fd)
    with _removed_on_error(tmp):
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        _finish(tmp, target, _mode_for(target))


@contextlib.contextmanager
def _removed_on_error(tmp):
    """Remove the temporary file if the block raises (or is interrupted), then re-raise."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
