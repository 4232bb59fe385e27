"""Opt-in tuning of glibc's allocator for long sampling runs."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory() -> bool:
    """Let glibc reuse freed buffers instead of returning them to the OS.

    Each sampling batch allocates ~100 MB of fresh intermediates (4–12 MB
    arrays). By default glibc maps such blocks with ``mmap`` and unmaps them when
    freed, so every batch pays page faults on new memory. Measured here on
    10^7-point runs: minor page faults fell from ~340 k to ~4 k and system time
    by half; the end-to-end gain (0–40 %) is within this machine's noise.
    This sets ``M_MMAP_THRESHOLD`` to 32 MiB (its maximum) and
    ``M_TRIM_THRESHOLD`` to 1 GiB, the same as ``MALLOC_MMAP_THRESHOLD_`` and
    ``MALLOC_TRIM_THRESHOLD_`` in the environment. The cost: memory freed by the
    process stays reserved by it (resident size stays near its peak).

    It changes the whole process, so the library never calls it by itself; the
    ``isojax`` command line does. Returns False where it does not apply (not
    Linux/glibc).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024)
        ok &= libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError):
        return False
    return bool(ok)
