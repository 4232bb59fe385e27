"""Kernels compiled once per machine (isojax._aot): same bits, no tracing in a new process."""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from isojax import _aot


def _cli(tmp_path, name, cache, *extra):
    out = tmp_path / f"{name}.npz"
    env = dict(os.environ, ISOJAX_CACHE_DIR=cache, JAX_PLATFORMS="cpu", JAX_LOG_COMPILES="1")
    cmd = [sys.executable, "-m", "isojax", "poisson-disk", "torus", "-r", "0.06", "-q", "-o", out]
    proc = subprocess.run(
        [*cmd, *extra], env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with np.load(out) as f:
        return f["points"], proc.stderr


def _traced(log):
    """Kernels of the package traced in a run's compile log."""
    names = ("cell_regions", "box_rows", "evaluate_batch", "draw_uniforms")
    return {n for n in names if f"Finished tracing {n} for" in log}


def test_a_new_process_loads_the_kernels_and_gets_the_same_samples(tmp_path):
    cache = str(tmp_path / "cache")
    plain, log = _cli(tmp_path, "plain", "")  # no cache: the jitted functions
    assert _traced(log) == {"cell_regions", "box_rows", "evaluate_batch", "draw_uniforms"}
    first, log = _cli(tmp_path, "first", cache)
    assert len(list((tmp_path / "cache" / "aot").glob("*.bin"))) >= 5
    # JAX's own cache now holds every kernel; without our files, the kernels are
    # compiled again past it (an executable it loaded would serialise without its code)
    for f in (tmp_path / "cache" / "aot").glob("*.bin"):
        f.unlink()
    second, log = _cli(tmp_path, "second", cache)
    third, log = _cli(tmp_path, "third", cache)
    assert _traced(log) == set()  # loaded, not traced (the control: the runs above traced)
    for pts in (first, second, third):
        np.testing.assert_array_equal(pts, plain)


@functools.partial(jax.jit, static_argnames=("k",))
def _toy(x, y, *, k):
    return jnp.sin(x) * k + y, jnp.sum(x)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(_aot, "_folder", lambda: tmp_path / "aot")
    return tmp_path / "aot"


def test_kernel_writes_loads_and_equals_the_jitted_function(folder, monkeypatch):
    x = jnp.linspace(0.0, 3.0, 17)
    want = _toy(x, 2.0, k=3)
    got = _aot.kernel(_toy)(x, 2.0, k=3)
    files = list(folder.glob("_toy-*.bin"))
    assert len(files) == 1
    # a new wrapper (as in a new process) loads the file: no lowering
    monkeypatch.setattr(_aot, "_fresh", lambda lowered: pytest.fail("compiled again"))
    again = _aot.kernel(_toy)(x, 2.0, k=3)
    for a, b, c in zip(want, got, again, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    # another signature is another file (and compiles: the control for the line above)
    with pytest.raises(pytest.fail.Exception):
        _aot.kernel(_toy)(x[:5], 2.0, k=3)


def test_damaged_or_stale_files_are_replaced(folder):
    x = jnp.arange(8.0)
    _aot.kernel(_toy)(x, 1.0, k=2)
    (path,) = folder.glob("_toy-*.bin")
    path.write_bytes(b"not an executable")
    stale = folder / "_toy-000000000000-00000000000000000000.bin"
    stale.write_bytes(b"another version's")
    _aot._PRUNED.discard(folder)
    out = _aot.kernel(_toy)(x, 1.0, k=2)  # compiled again, rewritten, the stale one pruned
    np.testing.assert_array_equal(out[0], _toy(x, 1.0, k=2)[0])
    assert path.read_bytes() != b"not an executable" and not stale.exists()


def test_without_a_cache_folder_or_with_a_callable_static_it_is_the_jitted_path(
    tmp_path, monkeypatch
):
    monkeypatch.setattr(_aot, "_fresh", lambda lowered: pytest.fail("compiled"))
    x = jnp.arange(4.0)
    monkeypatch.setattr(_aot, "_folder", lambda: None)
    np.testing.assert_array_equal(_aot.kernel(_toy)(x, 0.0, k=1)[0], jnp.sin(x))
    monkeypatch.setattr(_aot, "_folder", lambda: tmp_path)
    apply = jax.jit(lambda x, *, f: f(x), static_argnames=("f",))
    np.testing.assert_array_equal(_aot.kernel(apply)(x, f=jnp.cos), jnp.cos(x))
    assert not list(tmp_path.glob("*.bin"))


def test_a_copy_that_differs_is_refused_for_good(folder, monkeypatch):
    x = jnp.arange(6.0)
    monkeypatch.setattr(_aot, "_same", lambda a, b: False)
    out = _aot.kernel(_toy)(x, 1.0, k=2)  # the fresh executable's result, no file
    np.testing.assert_array_equal(out[0], _toy(x, 1.0, k=2)[0])
    assert not list(folder.glob("*.bin")) and len(list(folder.glob("_toy-*.jit"))) == 1
    # a new process takes the jitted path without compiling again
    monkeypatch.setattr(_aot, "_fresh", lambda lowered: pytest.fail("compiled again"))
    np.testing.assert_array_equal(_aot.kernel(_toy)(x, 1.0, k=2)[0], out[0])


def test_inside_a_trace_it_is_the_jitted_path(folder, monkeypatch):
    monkeypatch.setattr(_aot, "_fresh", lambda lowered: pytest.fail("compiled for a tracer"))
    k = _aot.kernel(_toy)
    x = jnp.arange(5.0)
    traced = jax.jit(lambda x: k(x, 1.0, k=2)[0])(x)
    grads = jax.grad(lambda x: jnp.sum(k(x, 1.0, k=2)[0]))(x)
    np.testing.assert_array_equal(traced, _toy(x, 1.0, k=2)[0])
    np.testing.assert_allclose(grads, 2 * jnp.cos(x), rtol=1e-6)
    batched = jax.vmap(lambda x: k(x, 1.0, k=2)[1])(jnp.stack([x, x]))
    np.testing.assert_allclose(batched, [10.0, 10.0])
    assert not list(folder.glob("*"))


_RECORD_READS = """
import sys, threading
import isojax._aot as A
real, readers = A._read, []
def read(path):
    readers.append(threading.current_thread().name)
    return real(path)
A._read = read
from isojax.cli import main
rc = main(sys.argv[1:])
print("READERS", ",".join(sorted(set(readers))))
raise SystemExit(rc)
"""


def _cli_readers(tmp_path, cache, name):
    out = tmp_path / f"{name}.npz"
    env = dict(os.environ, ISOJAX_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu")
    args = ["poisson-disk", "torus", "-r", "0.06", "-q", "-o", str(out)]
    proc = subprocess.run(
        [sys.executable, "-c", _RECORD_READS, *args],
        env=env, capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    readers = proc.stdout.split("READERS")[-1].strip()
    with np.load(out) as f:
        return f["points"], set(filter(None, readers.split(",")))


def test_the_command_prefetches_what_its_last_run_used(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _cli_readers(tmp_path, cache, "first")  # compiles and writes
    record = cache / "aot" / "poisson.used"
    names = record.read_text().split()
    assert len(names) >= 5 and all((cache / "aot" / n).is_file() for n in names)
    second, readers = _cli_readers(tmp_path, cache, "second")
    assert "isojax-prefetch" in readers  # loaded on the background thread
    np.testing.assert_array_equal(second, first)
    # a damaged file and names that are not the cache's own: ignored, compiled again
    (cache / "aot" / names[0]).write_bytes(b"not an executable")
    record.write_text("\n".join([*names, "../../outside.bin", "junk"]) + "\n")
    third, _ = _cli_readers(tmp_path, cache, "third")
    np.testing.assert_array_equal(third, first)
    assert (cache / "aot" / names[0]).stat().st_size > 100  # written again
    # control: without the record nothing is prefetched, and the main thread loads
    record.unlink()
    fourth, readers = _cli_readers(tmp_path, cache, "fourth")
    assert readers == {"MainThread"}
    np.testing.assert_array_equal(fourth, first)
