"""Opt-in persistent compilation cache (the library never sets JAX options unasked)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["enable_compilation_cache", "DEFAULT_CACHE_DIR"]

DEFAULT_CACHE_DIR = Path.home() / ".cache" / "isojax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep JAX's compiled kernels on disk between processes.

    Most of a short run is compilation (seconds per kernel on a small machine); with
    the cache, a later process loads them instead. ``path`` defaults to
    ``~/.cache/isojax/jax``. Sets ``jax_compilation_cache_dir`` and caches every
    kernel, however quick its compile (a fresh process loads about 20 of them):
    the same options as the ``isojax`` command line. Returns the folder, or None if
    it cannot be created (an unwritable home only costs compile time).

    Call it once, before the first computation, e.g. ``isojax.enable_compilation_cache()``
    at the top of a script or notebook.
    """
    import jax

    folder = Path(path) if path is not None else DEFAULT_CACHE_DIR
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder
