"""Gradients of Monte Carlo surface integrals: cost, standard error, accuracy.

Three tables, all on sphere distance fields (``isojax.examples.sphere``, R = 0.4,
level 0), in one process:

1. cost: ``integrate`` value alone against value + gradient (``jax.value_and_grad``
   with respect to every corner value and the level) at the same ``n``, on a
   fixed table, both jitted; compile and steady state reported separately. Peers:
   a central finite difference in the level (two value calls) and the naive
   pathwise ``jax.grad`` of the estimator (no crease terms: wrong, shown for its
   cost and its answer).
2. standard error of ``integrate_grad`` against ``n`` on 32^3 (d/d level, and the
   median over grid values), with the time per call.
3. d(area)/d(level) at 32^3, 64^3, 128^3 against a central finite difference of
   converged areas and against 8 pi R.

    python benchmarks/gradients.py            # 64^3 cost, n up to 4e6, 32/64/128^3
    python benchmarks/gradients.py --quick    # smaller n, 32/64^3 accuracy only
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import numpy as np

R = 0.4


def loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def best_of(fn, repeat):
    """(best seconds, last result) over ``repeat`` calls ``fn(i)`` (results blocked)."""
    import jax

    best, out = float("inf"), None
    for i in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(i))
        best = min(best, time.perf_counter() - t0)
    return best, out


def first_call(fn):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(0))
    return time.perf_counter() - t0


def cost_row(vol, surf, n, repeat):
    import jax

    import isojax
    from isojax import _kernels

    # private: the undecorated forward pass, for the pathwise peer
    from isojax.integrate import _LANES_PER_CHUNK, _forward, _Static

    def value(corners, level, key):
        s = dataclasses.replace(surf, corners=corners, level=level)
        return isojax.integrate(key, s, n).value

    def pathwise(corners, level, key):
        # what plain autodiff of the estimator gives: differentiate the forward pass
        m = surf.num_cells
        per = max(2, -(-n // (3 * m)))
        chunk = max(1, min(m, _LANES_PER_CHUNK // (3 * per)))
        st = _Static(per, chunk, None, "continuous", "bbox", None)
        seeds = _kernels.seeds_from_key(key)
        return _forward(st, seeds, corners, surf.origin, surf.size, level, surf.valid, ())[0]

    fv = jax.jit(value)
    fg = jax.jit(jax.value_and_grad(value, argnums=(0, 1)))
    fp = jax.jit(jax.value_and_grad(pathwise, argnums=(0, 1)))
    c0, lv = surf.corners, surf.level
    keys = [jax.random.key(i) for i in range(repeat + 1)]
    d = 0.05 * float(vol.spacing[0])  # the FD peer's cost: two value calls
    row = {"size": vol.shape[0], "cells": surf.num_cells, "n": n}
    row["value_compile_s"] = first_call(lambda i: fv(c0, lv, keys[i]))
    row["value_s"], _ = best_of(lambda i: fv(c0, lv, keys[i + 1]), repeat)
    row["grad_compile_s"] = first_call(lambda i: fg(c0, lv, keys[i]))
    row["grad_s"], (_, (_, g_level)) = best_of(lambda i: fg(c0, lv, keys[i + 1]), repeat)
    row["grad_level"] = float(g_level)
    row["fd_s"], _ = best_of(
        lambda i: (fv(c0, lv + d, keys[i]) - fv(c0, lv - d, keys[i])) / (2 * d), repeat
    )
    first_call(lambda i: fp(c0, lv, keys[i]))
    row["pathwise_s"], (_, (_, p_level)) = best_of(lambda i: fp(c0, lv, keys[i + 1]), repeat)
    row["pathwise_level"] = float(p_level)
    row["ratio"] = row["grad_s"] / row["value_s"]
    return row


def cost_table(size, ns, repeat):
    import isojax

    vol = isojax.examples.sphere(size, radius=R)
    surf = isojax.isosurface(vol, 0.0)
    return [cost_row(vol, surf, n, repeat) for n in ns]


def stderr_row(vol, n):
    import jax

    import isojax

    def fn(i):
        return isojax.integrate_grad(jax.random.key(i), vol, 0.0, n)[1]

    compile_s = first_call(fn)
    t, g = best_of(lambda i: fn(i + 1), 2)
    se = np.asarray(g.values_stderr)
    return {
        "size": vol.shape[0],
        "n": n,
        "first_s": compile_s,
        "s": t,
        "level": float(g.level),
        "level_se": float(g.level_stderr),
        "values_se_median": float(np.median(se[se > 0])),
    }


def stderr_table(size, ns):
    import isojax

    vol = isojax.examples.sphere(size, radius=R)
    return [stderr_row(vol, n) for n in ns]


def accuracy_table(sizes, n32, n_fd, delta=0.05):
    """``n = n32 (size / 32)^2``: about the same proposals per boundary cell."""
    import jax

    import isojax

    rows = []
    for size in sizes:
        vol = isojax.examples.sphere(size, radius=R)
        t0 = time.perf_counter()
        n = n32 * (size // 32) ** 2
        _, g = isojax.integrate_grad(jax.random.key(0), vol, 0.0, n)
        t = time.perf_counter() - t0
        a = [
            isojax.integrate(jax.random.key(k), isojax.isosurface(vol, c), n_fd)
            for k, c in ((1, delta), (2, -delta))
        ]
        fd = (float(a[0].value) - float(a[1].value)) / (2 * delta)
        fd_se = np.hypot(float(a[0].stderr), float(a[1].stderr)) / (2 * delta)
        exact = 8 * np.pi * R
        rows.append(
            {
                "size": size,
                "n": n,
                "level": float(g.level),
                "level_se": float(g.level_stderr),
                "fd": fd,
                "fd_se": fd_se,
                "z_vs_fd": (float(g.level) - fd) / np.hypot(float(g.level_stderr), fd_se),
                "rel_err_vs_8piR": float(g.level) / exact - 1,
                "s_incl_compile": t,
            }
        )
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller n; accuracy at 32^3, 64^3")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out", help="write all results as JSON")
    a = p.parse_args(argv)
    import jax

    print(
        f"# {platform.node()} cpus={os.cpu_count()} python={platform.python_version()} "
        f"jax={jax.__version__} backend={jax.default_backend()} load={loadavg()}"
    )
    ns = [250_000, 1_000_000] if a.quick else [250_000, 1_000_000, 4_000_000]
    out = {"load_before": loadavg()}

    out["cost"] = cost_table(64, ns, a.repeat)
    print("\n## value vs value + gradient (sphere 64^3, fixed table, jit; seconds)")
    print(
        f"{'n':>9} {'cells':>6} {'value':>8} {'val+grad':>9} {'ratio':>6} "
        f"{'FD(2 val)':>9} {'pathwise':>9} | {'dA/dc':>7} {'pathwise':>8} "
        f"| compile: {'value':>5} {'grad':>5}"
    )
    for r in out["cost"]:
        print(
            f"{r['n']:>9} {r['cells']:>6} {r['value_s']:>8.4f} {r['grad_s']:>9.4f} "
            f"{r['ratio']:>5.2f}x {r['fd_s']:>9.4f} {r['pathwise_s']:>9.4f} | "
            f"{r['grad_level']:>7.3f} {r['pathwise_level']:>8.3f} "
            f"| {r['value_compile_s']:>14.1f} {r['grad_compile_s']:>5.1f}"
        )
    print(f"(8 pi R = {8 * np.pi * R:.4f}; target ratio <= 3x)")

    out["stderr"] = stderr_table(32, ns)
    print("\n## integrate_grad standard error vs n (sphere 32^3, 16 batches)")
    print(f"{'n':>9} {'s':>7} {'dA/dc':>8} {'se':>8} {'se*sqrt(n)':>10} {'median se(values)':>18}")
    for r in out["stderr"]:
        print(
            f"{r['n']:>9} {r['s']:>7.3f} {r['level']:>8.4f} {r['level_se']:>8.4f} "
            f"{r['level_se'] * np.sqrt(r['n']):>10.1f} {r['values_se_median']:>18.2e}"
        )

    sizes = [32, 64] if a.quick else [32, 64, 128]
    n32, n_fd = (1_000_000, 4_000_000) if a.quick else (4_000_000, 16_000_000)
    out["accuracy"] = accuracy_table(sizes, n32, n_fd)
    print(f"\n## d(area)/d(level) vs central FD (level +-0.05, n = {n_fd}) and 8 pi R")
    head = ("size", 5), ("n", 9), ("dA/dc", 8), ("se", 7), ("FD", 8), ("FD se", 7), ("z", 6)
    print(" ".join(f"{h:>{w}}" for h, w in head) + f" {'vs 8piR':>8}")
    for r in out["accuracy"]:
        print(
            f"{r['size']:>5} {r['n']:>9} {r['level']:>8.4f} {r['level_se']:>7.4f} {r['fd']:>8.4f} "
            f"{r['fd_se']:>7.4f} {r['z_vs_fd']:>6.2f} {100 * r['rel_err_vs_8piR']:>7.3f}%"
        )
    out["load_after"] = loadavg()
    print(f"# load after: {out['load_after']}")
    if a.out:
        from isojax._atomic import atomic_open

        with atomic_open(a.out, "w") as fh:  # complete or absent, never partial
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
