"""Kernels compiled once per machine, not traced again in every process (docs/design.md §3).

JAX's persistent cache keeps compiled executables, but it is keyed by the lowered
module: a fresh process still traces and lowers every kernel before it can look one
up. For a short command that is most of the run (1.1 s of ``isojax poisson-disk``'s
3 s on headsq: the region-table kernel alone traces for 0.3 s). :func:`kernel` wraps
a jitted function so that, where the persistent cache is on (the command line, or
:func:`isojax.enable_compilation_cache`), each signature is compiled once and its
executable serialised next to JAX's cache (``<cache>/aot``); a later process loads it
and calls it without tracing. Without a cache folder the jitted function is called
as it is.

The file's name hashes everything the executable depends on: the kernel's name, its
static arguments, the shapes, dtypes and weak types of the others and their tree,
the source of every module of the package, the jax and jaxlib versions, the device,
the CPU model and ``XLA_FLAGS``. An executable is written only if its loaded copy
gives the same bits as the fresh one on the call's own arguments; otherwise a
``.jit`` marker sends later processes to the jitted function (and JAX's cache). A
file that cannot be read or loaded is compiled again, and a call the loaded
executable refuses (a type it was not compiled for) goes
to the jitted function. The folder is the user's own, like JAX's cache, which also
loads serialised executables.

Loading takes about 40 ms an executable (0.5 s of a short command). XLA deserialises
without holding the GIL, so :func:`prefetch` (the command line) loads on a background
thread the executables that the last process of the same command used, listed in
``<cache>/aot/<command>.used``, while this one imports numba and reads its input. The
kernels take them from there; one not prefetched is loaded as before.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import pickle
import re
import tempfile
import threading
from concurrent.futures import Future
from pathlib import Path

import jax
import numpy as np

_STATIC = (int, float, bool, str, type(None))
_MISS = object()
_NAME = re.compile(r"[A-Za-z0-9_]+-[0-9a-f]{12}-[0-9a-f]{20}\.bin")
_PREFETCHED: dict[str, Future] = {}  # file name -> its executable, loading or loaded
_USED: list[str] = []  # the files this process's kernels loaded or wrote


def _static_ok(v) -> bool:
    if isinstance(v, tuple):
        return all(_static_ok(x) for x in v)
    return isinstance(v, _STATIC)


_FINGERPRINT = None


def _fingerprint() -> str:
    """What every executable depends on besides its own signature (computed once)."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import jaxlib

        h = hashlib.sha256()
        for f in sorted(Path(__file__).parent.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        dev = jax.devices()[0]
        cpu = ""
        try:
            with open("/proc/cpuinfo") as fh:
                cpu = next((line for line in fh if line.startswith("model name")), "")
        except OSError:
            pass
        for part in (jax.__version__, jaxlib.__version__, dev.platform, dev.device_kind, cpu,
                     os.environ.get("XLA_FLAGS", ""), str(jax.config.jax_enable_x64)):  # fmt: skip
            h.update(b"\0" + part.encode())
        _FINGERPRINT = h.hexdigest()
    return _FINGERPRINT


def _folder() -> Path | None:
    """``<persistent cache>/aot``, or None where the persistent cache is off."""
    base = jax.config.jax_compilation_cache_dir
    return Path(base) / "aot" if base else None


class kernel:  # noqa: N801 (a decorator, named like one)
    """``jitted`` with its executables kept on disk (see the module's docstring).

    Positional arguments are the traced ones and keyword arguments the static ones,
    as every kernel of the package is called. Attributes (``lower``,
    ``__wrapped__``) are the jitted function's.
    """

    def __init__(self, jitted):
        self._jitted = jitted
        self._name = getattr(jitted, "__name__", "kernel")
        self._loaded: dict = {}
        self.__doc__ = jitted.__doc__
        self.__wrapped__ = getattr(jitted, "__wrapped__", jitted)

    def __getattr__(self, name):
        return getattr(self._jitted, name)

    def __call__(self, *args, **static):
        folder = _folder()
        if folder is None or jax.device_count() != 1 or not _static_ok(tuple(static.values())):
            return self._jitted(*args, **static)
        leaves, tree = jax.tree.flatten(args)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self._jitted(*args, **static)  # inside a user's jit, grad or vmap
        try:
            avals = tuple(jax.typeof(x) for x in leaves)
        except TypeError:
            return self._jitted(*args, **static)
        key = (tuple(sorted(static.items())), avals, tree)
        compiled = self._loaded.get(key, _MISS)
        if compiled is _MISS:
            compiled = self._loaded[key] = self._load(folder, key, args, static)
        if compiled is None:
            return self._jitted(*args, **static)
        try:
            return compiled(*args)
        except TypeError:  # e.g. an argument committed elsewhere: the jitted path decides
            return self._jitted(*args, **static)

    def _load(self, folder: Path, key, args, static):
        from jax.experimental import serialize_executable as se

        fp = _fingerprint()
        digest = hashlib.sha256(f"{self._name}\0{key!r}\0{fp}".encode()).hexdigest()
        path = folder / f"{self._name}-{fp[:12]}-{digest[:20]}.bin"
        refused = path.with_suffix(".jit")  # its copy failed the check: the jitted path
        if refused.exists():
            return None
        try:
            fut = _PREFETCHED.pop(path.name, None)
            if fut is not None and fut.cancel():
                fut = None  # the thread has not come to it: load it here
            loaded = _read(path) if fut is None else fut.result()
            _USED.append(path.name)
            return loaded
        except Exception:  # noqa: BLE001 (none yet, or a stale or damaged file: compile)
            pass
        try:
            compiled = _fresh(self._jitted.lower(*args, **static))
        except Exception:  # noqa: BLE001 (lowering is the jitted path's to report)
            return None
        try:  # written only if the loaded copy gives the same bits on these arguments
            data = pickle.dumps(se.serialize(compiled))
            again = se.deserialize_and_load(*pickle.loads(data))
            ok = _same(compiled(*args), again(*args))
            folder.mkdir(parents=True, exist_ok=True)
            _prune(folder, fp[:12])
            fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
            with os.fdopen(fd, "wb") as fh:
                fh.write(data if ok else b"")
            os.replace(tmp, path if ok else refused)
            if ok:
                _USED.append(path.name)
        except Exception:  # noqa: BLE001 (not serialisable, or an unwritable disk: time only)
            pass
        return compiled


def _read(path: Path):
    from jax.experimental import serialize_executable as se

    payload, in_tree, out_tree = pickle.loads(path.read_bytes())
    return se.deserialize_and_load(payload, in_tree, out_tree)


def prefetch(command: str) -> None:
    """Load, on a background thread, the executables the last process of ``command``
    used (see the module's docstring), and record this one's at exit. Nothing where
    the persistent cache is off or more than one device is used."""
    folder = _folder()
    if folder is None or jax.device_count() != 1 or not re.fullmatch(r"[a-z_]+", command):
        return
    record = folder / f"{command}.used"
    try:
        names = record.read_text().split()
    except (OSError, UnicodeDecodeError):
        names = []
    current = f"-{_fingerprint()[:12]}-"
    paths = [folder / n for n in dict.fromkeys(names) if _NAME.fullmatch(n) and current in n]
    for p in paths:
        _PREFETCHED[p.name] = Future()

    def load():
        for p in paths:
            fut = _PREFETCHED.get(p.name)
            if fut is None or not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(_read(p))
            except Exception as e:  # noqa: BLE001 (gone or damaged: the kernel decides)
                fut.set_exception(e)

    thread = threading.Thread(target=load, name="isojax-prefetch", daemon=True)
    thread.start()
    atexit.register(_record, record, names, thread)


def _record(record: Path, before: list, thread: threading.Thread) -> None:
    for fut in list(_PREFETCHED.values()):
        fut.cancel()  # not needed now (e.g. an early error exit)
    thread.join(timeout=10.0)  # not torn down while XLA loads
    used = list(dict.fromkeys(_USED))
    if not used or used == before:
        return
    try:
        fd, tmp = tempfile.mkstemp(dir=record.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write("\n".join(used) + "\n")
        os.replace(tmp, record)
    except OSError:
        pass


_PRUNED = set()


def _prune(folder: Path, current: str) -> None:
    """Delete the executables of other versions (once per folder and process)."""
    if folder in _PRUNED:
        return
    _PRUNED.add(folder)
    for f in [*folder.glob("*.bin"), *folder.glob("*.jit")]:
        if f.stem.rsplit("-", 2)[-2:-1] != [current]:
            f.unlink(missing_ok=True)


def _fresh(lowered):
    """``lowered.compile()`` past JAX's persistent cache: an executable that cache loaded
    serialises without its kernels' code (jax 0.10, CPU: "Function ... not found" when
    the copy runs)."""
    from jax._src import compilation_cache

    folder = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    compilation_cache.reset_cache()
    try:
        return lowered.compile()
    finally:
        jax.config.update("jax_compilation_cache_dir", folder)
        compilation_cache.reset_cache()


def _same(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=x.dtype.kind in "fc")
        for x, y in zip(la, lb, strict=True)
    )
