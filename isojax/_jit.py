"""numba for isojax's compiled loops, with a faster first load in a fresh process.

When numba first compiles or loads a function in a process, it imports its library of
implementations, and ``numba.np.arraymath`` checks there that BLAS is available by
importing ``scipy.linalg`` (0.2-0.3 s on the project's machine, before any of isojax's
work). isojax's loops call no BLAS. So until that check has run,
``numba.np.linalg.ensure_blas`` is a stand-in that lets it pass without the import
(scipy is installed: scikit-image requires it) and puts the real function back.
Jitted code that does use BLAS (``np.dot`` of float arrays, ``np.linalg``) runs the
real check, with its import, when it is first compiled, as it would have.
Nothing is changed where numba has loaded its implementations already.
"""

from __future__ import annotations

import sys

import numba

__all__ = ["numba"]


def _defer_blas_check() -> None:
    if "numba.np.arraymath" in sys.modules:
        return
    import numba.np.linalg as linalg

    real = getattr(linalg, "ensure_blas", None)
    if real is None:
        return

    def first_check():
        linalg.ensure_blas = real

    linalg.ensure_blas = first_check


_defer_blas_check()
