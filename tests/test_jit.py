"""numba's first load in a fresh process does not import scipy.linalg (isojax._jit), and
jitted code that uses BLAS still gets numba's real check and the right answers."""

import subprocess
import sys

_RUN = """
import sys
import jax, numpy as np
import isojax
surf = isojax.isosurface(isojax.examples.sphere(16), 0.0)
pd, info = isojax.poisson_disk(jax.random.key(0), surf, radius=0.3)
assert info.maximal and len(pd) > 10
print(int("scipy.linalg" in sys.modules))
import numba
import numba.np.arraymath, numba.np.linalg
print(int(numba.np.arraymath._HAVE_BLAS))

@numba.njit
def dot(a, b):
    return np.dot(a, b)

a, b = np.random.default_rng(0).random((7, 5)), np.random.default_rng(1).random(5)
assert np.allclose(dot(a, b), a @ b) and np.isclose(dot(b, b), b @ b)
print(int("scipy.linalg" in sys.modules))
"""


def _flags(prelude: str = "") -> list[int]:
    out = subprocess.run(
        [sys.executable, "-c", prelude + _RUN], capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return [int(x) for x in out.stdout.split()]


def test_first_numba_load_skips_scipy_linalg_and_blas_still_works():
    # after poisson_disk: no scipy.linalg; BLAS on as in stock numba; the first jitted
    # np.dot imports it (the real check ran) and gives numpy's answers
    assert _flags() == [0, 1, 1]
    # negative control: numba's implementations loaded before isojax (stock start-up)
    assert _flags("import numba.np.arraymath\n") == [1, 1, 1]
