"""Benchmark: eager calls on new surfaces (compile once per size bucket) against jit(vmap).

Users loop in Python over scans, levels or optimisation steps; each new surface has its
own number of boundary cells. This times, on 48^3 sphere distance fields of slightly
different radii (each table a different size), n = 2e5:

1. per call on a *new* surface and on the *same* surface again: integrate,
   integrate_grad, poisson_disk (r = 0.02), coverage, sample, with the number of XLA
   compiles each call made;
2. a Python loop of integrate (and of integrate_grad) over 32 new volumes against
   jax.jit(jax.vmap(...)) of the same computation with a fixed capacity on the same
   volumes (its compile excluded, reported apart). The loop runs after a warm-up loop
   over 32 *other* volumes of the same radius range: that is what "excluding the first
   compile" means for bucketed shapes (each size bucket compiles once per process);
3. poisson_disk on a new surface against a surface it has seen.

Usage::

    python benchmarks/retrace.py [--n 200000] [--volumes 32] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

import isojax

_compiles = [0]


def _listen(name, duration, **kw):
    if name == "/jax/core/compile/backend_compile_duration":
        _compiles[0] += 1


monitoring.register_event_duration_secs_listener(_listen)


def load() -> str:
    la = os.getloadavg()[0]
    return f"{la:.2f}" + (" (HIGH: > 1.5, figures disturbed)" if la > 1.5 else "")


def timed(fn):
    c0, t0 = _compiles[0], time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    return time.perf_counter() - t0, _compiles[0] - c0


def volumes(count: int, offset: float):
    # radii 0.30 .. 0.36: every table has its own size, within a few size buckets
    radii = 0.30 + 0.06 * (np.arange(count) + offset) / count
    return [isojax.examples.sphere(48, radius=float(r)) for r in radii]


def per_call(vols, n, key):
    rows = {}
    fns = {
        "integrate": lambda v: isojax.integrate(key, isojax.isosurface(v, 0.0), n).value,
        "integrate_grad": lambda v: isojax.integrate_grad(key, v, 0.0, n)[1].level,
        "poisson_disk": lambda v: isojax.poisson_disk(key, isojax.isosurface(v, 0.0), 0.02)[0],
        "sample": lambda v: isojax.sample(key, isojax.isosurface(v, 0.0), n)[0],
    }
    for name, fn in fns.items():
        new = [timed(lambda v=v, fn=fn: fn(v)) for v in vols[:6]]
        again = timed(lambda fn=fn: fn(vols[5]))
        rows[name] = {
            "new_s": [round(t, 4) for t, _ in new],
            "new_compiles": [c for _, c in new],
            "again_s": round(again[0], 4),
        }
    surf = isojax.isosurface(vols[0], 0.0)
    pd, _ = isojax.poisson_disk(key, surf, 0.02)
    cov = []
    for v in vols[6:12]:
        s = isojax.isosurface(v, 0.0)
        p, _ = isojax.poisson_disk(key, s, 0.02)
        cov.append(timed(lambda s=s, p=p: isojax.coverage(key, p, s, n=n).ratio))
    rows["coverage"] = {
        "new_s": [round(t, 4) for t, _ in cov],
        "new_compiles": [c for _, c in cov],
        "again_s": round(timed(lambda: isojax.coverage(key, pd, surf, n=n).ratio)[0], 4),
    }
    return rows


def loops(warm, vols, n, key):
    cap = max(isojax.isosurface(v, 0.0).num_boundary_cells for v in warm + vols)
    cap = int(1024 * np.ceil(cap / 1024))
    spacing, origin = vols[0].spacing, vols[0].origin

    def area(values):
        vol = isojax.Volume(values, spacing=spacing, origin=origin)
        return isojax.integrate(key, isojax.isosurface(vol, 0.0, capacity=cap), n).value

    stack = jnp.asarray(np.stack([v.values for v in vols]).astype(np.float32))
    out = {"capacity": cap}
    for name, eager, batched in [
        (
            "integrate",
            lambda v: isojax.integrate(key, isojax.isosurface(v, 0.0), n).value,
            jax.jit(jax.vmap(area)),
        ),
        (
            "integrate_grad",
            lambda v: isojax.integrate_grad(key, v, 0.0, n)[1].values,
            jax.jit(jax.vmap(jax.grad(area))),
        ),
    ]:
        t_warm, c_warm = timed(lambda eager=eager: [eager(v) for v in warm])
        t_loop, c_loop = timed(lambda eager=eager: [eager(v) for v in vols])
        t_first, _ = timed(lambda batched=batched: batched(stack))
        t_vmap = min(timed(lambda batched=batched: batched(stack))[0] for _ in range(2))
        out[name] = {
            "warmup_loop_s": round(t_warm, 3),
            "warmup_compiles": c_warm,
            "loop_s": round(t_loop, 3),
            "loop_compiles": c_loop,
            "vmap_compile_and_first_s": round(t_first, 3),
            "vmap_s": round(t_vmap, 3),
            "ratio": round(t_loop / t_vmap, 2),
        }
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=200_000)
    p.add_argument("--volumes", type=int, default=32)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    key = jax.random.key(0)
    print(f"machine: {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}")
    print(f"python {platform.python_version()}, jax {jax.__version__}, load {load()}")
    warm = volumes(a.volumes, 0.25)
    vols = volumes(a.volumes, 0.75)
    res = {"n": a.n, "volumes": a.volumes, "load_before": os.getloadavg()[0]}
    res["per_call"] = per_call(warm, a.n, key)
    print(f"\nper call (new surfaces: 6 in a row; 'again': the 6th once more), load {load()}")
    print(f"{'call':<16}{'new surface s':<42}{'compiles':<20}{'again s':>8}")
    for name, r in res["per_call"].items():
        new = " ".join(f"{t:.3f}" for t in r["new_s"])
        print(f"{name:<16}{new:<42}{str(r['new_compiles']):<20}{r['again_s']:>8.3f}")
    res["loops"] = loops(warm, vols, a.n, key)
    print(f"\nloop over {a.volumes} new volumes vs jit(vmap) (capacity {res['loops']['capacity']})")
    for name in ("integrate", "integrate_grad"):
        r = res["loops"][name]
        print(
            f"{name:<16} warm-up loop {r['warmup_loop_s']:.2f} s "
            f"({r['warmup_compiles']} compiles), "
            f"loop {r['loop_s']:.2f} s ({r['loop_compiles']} compiles), "
            f"vmap {r['vmap_s']:.2f} s (+compile {r['vmap_compile_and_first_s']:.1f} s): "
            f"{r['ratio']:.2f}x  [target <= 2x]"
        )
    s_seen = isojax.isosurface(vols[0], 0.0)
    isojax.poisson_disk(key, s_seen, 0.02)
    t_seen = min(timed(lambda: isojax.poisson_disk(key, s_seen, 0.02)[0])[0] for _ in range(3))
    new_surfs = [isojax.isosurface(v, 0.0) for v in vols[1:7]]
    t_new = [timed(lambda s=s: isojax.poisson_disk(key, s, 0.02)[0])[0] for s in new_surfs]
    res["poisson_new_vs_seen"] = {"seen_s": t_seen, "new_s": t_new}
    print(
        f"poisson_disk r=0.02: seen surface {t_seen:.3f} s, new surfaces median "
        f"{np.median(t_new):.3f} s: {np.median(t_new) / t_seen:.2f}x  [target <= 1.5x]"
    )
    res["load_after"] = os.getloadavg()[0]
    print(f"load after: {load()}")
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
