"""Benchmark: i.i.d. area-uniform sampling of an isosurface, isojax vs trimesh.

For each input volume, in one process and on the same surface:

1. ``isojax.isosurface(vol, level)`` (the boundary-cell table) is timed.
2. Each isojax configuration is prepared and timed:

   - *table*: the first ``isojax.region_table(surf, ...)`` call (builds the
     proposal regions; includes the JIT compile of the region kernel);
   - *compile+first*: one warm-up ``isojax.sample`` call with the same ``n`` as
     the timed runs (the batch size depends on ``n``, so a smaller warm-up would
     compile a different kernel);
   - *steady state*: the best of ``--repeat`` calls of
     ``isojax.sample(jax.random.key(i), surf, n, ...)``.

3. The peer, ``trimesh.sample.sample_surface(mesh, n)``, runs on the
   marching-cubes mesh (scikit-image) of the same volume at the same level,
   best of ``--repeat``. Marching cubes is timed separately.

Compile / preparation time is never mixed into a steady-state figure.

Usage::

    python benchmarks/sampling.py                 # n = 10^7, torus 256^3 and the CT bunny
    python benchmarks/sampling.py --quick         # n = 10^6, torus 128^3 and the bunny
    python benchmarks/sampling.py --inputs bunny --repeat 2 --out results.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from isojax._atomic import atomic_open

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BUNNY = DATA / "bunny_ct_half.nrrd"
BUNNY_LEVEL = 1000.0

#: Targets of the issue.
TARGET_RATE = 30e6  # accepted samples / s
TARGET_ACCEPT = 0.55  # fraction of proposals accepted
TARGET_RATIO = 15.0  # x trimesh sample_surface

#: name -> keyword arguments of isojax.sample / isojax.region_table
CONFIGS = {
    "default": {},
    "bbox": {"regions": "bbox"},
    "tiles2": {"regions": "tiles", "tiles": 2},
    "tiles3": {"regions": "tiles", "tiles": 3},
    "paper": {"regions": "face", "weights": "step"},
}


# --------------------------------------------------------------------------- helpers


def machine() -> dict:
    import jax

    model = platform.processor() or ""
    if not model or model in ("x86_64", "aarch64", "i386"):
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.lower().startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "cpu_count": os.cpu_count(),
        "cpus_usable": affinity,
        "cpu_model": model or "unknown",
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def best_of(fn, repeat):
    """(best seconds, result of the best run) over ``repeat`` calls ``fn(i)``."""
    best, best_out = float("inf"), None
    for i in range(repeat):
        dt, out = timed(lambda i=i: fn(i))
        if dt < best:
            best, best_out = dt, out
    return best, best_out


def load_inputs(names, quick):
    """Yield (name, volume, level) for the chosen inputs; skip absent data with a line."""
    import isojax

    for name in names:
        if name == "torus256":
            n = 128 if quick else 256
            label = f"torus{n}"
            t, vol = timed(lambda n=n: isojax.examples.torus(n))
            print(f"[{label}] isojax.examples.torus({n}) built in {t:.2f} s")
            yield label, vol, 0.0
        elif name == "bunny":
            if not BUNNY.exists():
                print(f"[bunny] skipped: {BUNNY} not found")
                continue
            t, vol = timed(lambda: isojax.load(BUNNY))
            print(f"[bunny] loaded {BUNNY.name} in {t:.2f} s")
            yield "bunny", vol, BUNNY_LEVEL
        else:  # argparse restricts the choices
            raise ValueError(name)


# --------------------------------------------------------------------------- one input


def bench_isojax(surf, n, repeat, name, kwargs):
    import jax

    import isojax

    regions = kwargs.get("regions", isojax.sampling.DEFAULT_REGIONS)
    tiles = kwargs.get("tiles", isojax.sampling.DEFAULT_TILES) if regions == "tiles" else 1
    key = (kwargs.get("weights", "continuous"), regions, tiles)
    # region_table caches per surface and options: "bbox" reuses "default"'s table
    cached = key in isojax.sampling._TABLES.get(surf, {})
    t_table, _ = timed(lambda: isojax.region_table(surf, **kwargs))
    t_first, _ = timed(lambda: isojax.sample(jax.random.key(10_000), surf, n, **kwargs))
    t_best, (pts, info) = best_of(
        lambda i: isojax.sample(jax.random.key(i), surf, n, **kwargs), repeat
    )
    assert pts.shape == (n, 3) and info.accepted == n, (pts.shape, info)
    return {
        "config": name,
        "kwargs": kwargs,
        "table_cached": cached,
        "table_s": t_table,
        "compile_first_s": t_first,
        "best_s": t_best,
        "samples_per_s": n / t_best,
        "proposals_per_s": info.proposals / t_best,
        "accepted_frac": info.acceptance,
        "out_of_cell_frac": info.out_of_cell_fraction,
        "rejected_frac": info.rejected_fraction,
        "proposals": info.proposals,
        "regions": info.regions,
        "proposal_mass": info.proposal_mass,
    }


def bench_trimesh(vol, level, n, repeat):
    import skimage.measure
    import trimesh
    import trimesh.sample

    values = np.asarray(vol.values, dtype=np.float32)
    t_mc, (verts, faces, _, _) = timed(
        lambda: skimage.measure.marching_cubes(values, level, spacing=tuple(vol.spacing))
    )
    verts = verts + np.asarray(vol.origin)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    # first call fills trimesh's cached face areas (no compile, but keep it out of the best)
    t_first, _ = timed(lambda: trimesh.sample.sample_surface(mesh, 1000, seed=10_000))
    t_best, (pts, _) = best_of(lambda i: trimesh.sample.sample_surface(mesh, n, seed=i), repeat)
    assert len(pts) == n
    return {
        "config": "trimesh",
        "marching_cubes_s": t_mc,
        "vertices": int(len(verts)),
        "faces": int(len(faces)),
        "mesh_area": float(mesh.area),
        "first_small_s": t_first,
        "best_s": t_best,
        "samples_per_s": n / t_best,
    }


def targets(row, peer_rate):
    ratio = row["samples_per_s"] / peer_rate if peer_rate else float("nan")
    row["x_trimesh"] = ratio
    row["meets_rate"] = bool(row["samples_per_s"] >= TARGET_RATE)
    row["meets_accept"] = bool(row["accepted_frac"] >= TARGET_ACCEPT)
    row["meets_ratio"] = bool(ratio >= TARGET_RATIO)
    return row


def print_table(label, result):
    iso = result["isojax"]
    peer = result["trimesh"]
    s = result["surface"]
    print()
    print(
        f"== {label}: volume {s['shape']}, level {s['level']:g}, n = {result['n']:,}, "
        f"best of {result['repeat']} =="
    )
    print(
        f"isojax.isosurface: {s['cells']:,} boundary cells in {s['first_s']:.3f} s "
        f"(best {s['best_s']:.3f} s)"
    )
    if result.get("loadavg", {}).get("before") is not None:
        la = result["loadavg"]
        print(f"load average (1/5/15 min) before {la['before']}, after {la['after']}")
    print(
        f"marching cubes (skimage): {peer['vertices']:,} vertices, {peer['faces']:,} faces "
        f"in {peer['marching_cubes_s']:.3f} s"
    )
    yes = lambda b: "met" if b else "NOT met"  # noqa: E731
    head = (
        f"{'config':<9} {'regions':>9} {'table s':>8} {'comp+1st s':>10} {'best s':>7} "
        f"{'M samp/s':>9} {'M prop/s':>9} {'% acc':>6} {'% out':>6} {'% rej':>6} {'x trimesh':>9}"
    )
    print(head)
    print("-" * len(head))
    for r in iso:
        table = f"{r['table_s']:.3f}" + ("*" if r["table_cached"] else "")
        print(
            f"{r['config']:<9} {r['regions']:>9,} {table:>8} {r['compile_first_s']:>10.2f} "
            f"{r['best_s']:>7.3f} {r['samples_per_s'] / 1e6:>9.2f} "
            f"{r['proposals_per_s'] / 1e6:>9.2f} "
            f"{100 * r['accepted_frac']:>6.1f} {100 * r['out_of_cell_frac']:>6.1f} "
            f"{100 * r['rejected_frac']:>6.1f} {r['x_trimesh']:>9.2f}"
        )
    print(
        f"{'trimesh':<9} {peer['faces']:>9,} {'':>8} {peer['first_small_s']:>10.2f} "
        f"{peer['best_s']:>7.3f} {peer['samples_per_s'] / 1e6:>9.2f} {'':>9} {'':>6} {'':>6} "
        f"{'':>6} {1.0:>9.2f}"
    )
    if any(r["table_cached"] for r in iso):
        print("  * table already cached by an earlier configuration with the same options")
    print("  (trimesh 'regions' = mesh faces; its first call, n = 1000, fills cached face areas)")
    print(
        f"targets: >= {TARGET_RATE / 1e6:.0f} M accepted samples/s, >= {100 * TARGET_ACCEPT:.0f} % "
        f"accepted, >= {TARGET_RATIO:.0f}x trimesh"
    )
    for r in iso:
        print(
            f"  {r['config']:<9} rate {yes(r['meets_rate']):<8} acceptance "
            f"{yes(r['meets_accept']):<8} x trimesh {yes(r['meets_ratio'])}"
        )


def loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def run_input(label, vol, level, n, repeat):
    import isojax

    load_before = loadavg()

    t_first, surf = timed(lambda: isojax.isosurface(vol, level))
    t_best = t_first
    for _ in range(repeat - 1):
        dt, _ = timed(lambda: isojax.isosurface(vol, level))
        t_best = min(t_best, dt)
    surface = {
        "shape": list(vol.shape),
        "spacing": [float(x) for x in vol.spacing],
        "level": float(level),
        "level_shift": float(surf.level_shift),
        "cells": int(surf.num_cells),
        "first_s": t_first,
        "best_s": t_best,
    }
    print(f"[{label}] isosurface: {surf.num_cells:,} cells in {t_first:.3f} s")

    rows = []
    for name, kwargs in CONFIGS.items():
        r = bench_isojax(surf, n, repeat, name, kwargs)
        print(
            f"[{label}] {name:<8} table {r['table_s']:.2f} s, "
            f"compile+first {r['compile_first_s']:.2f} s, "
            f"best {r['best_s']:.3f} s -> {r['samples_per_s'] / 1e6:.2f} M samples/s, "
            f"{100 * r['accepted_frac']:.1f} % accepted",
            flush=True,
        )
        rows.append(r)
    peer = bench_trimesh(vol, level, n, repeat)
    print(
        f"[{label}] trimesh  marching cubes {peer['marching_cubes_s']:.3f} s, "
        f"best {peer['best_s']:.3f} s "
        f"-> {peer['samples_per_s'] / 1e6:.2f} M samples/s",
        flush=True,
    )
    for r in rows:
        targets(r, peer["samples_per_s"])
    load = {"before": load_before, "after": loadavg()}
    return {
        "n": n,
        "repeat": repeat,
        "surface": surface,
        "isojax": rows,
        "trimesh": peer,
        "loadavg": load,
    }


# --------------------------------------------------------------------------- main


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=None, help="samples per run (default 10_000_000)")
    p.add_argument(
        "--quick", action="store_true", help="n = 1_000_000 and the torus at 128^3 instead of 256^3"
    )
    p.add_argument(
        "--inputs",
        nargs="+",
        choices=["torus256", "bunny"],
        default=["torus256", "bunny"],
        help="input volumes (torus256 becomes torus128 with --quick)",
    )
    p.add_argument(
        "--repeat", type=int, default=3, help="timed runs per configuration (best reported)"
    )
    p.add_argument("--out", type=Path, default=None, help="write all results as JSON here")
    p.add_argument(
        "--keep-freed-memory",
        action="store_true",
        help="call isojax.keep_freed_memory() first (what the isojax CLI does)",
    )
    args = p.parse_args(argv)
    n = args.n if args.n is not None else (1_000_000 if args.quick else 10_000_000)
    if n <= 0 or args.repeat <= 0:
        p.error("--n and --repeat must be positive")

    info = machine()
    print(
        f"machine: {info['cpu_count']} CPUs ({info['cpus_usable']} usable), {info['cpu_model']}; "
        f"{info['platform']}"
    )
    print(
        f"python {info['python']}, jax {info['jax']}, backend {info['backend']} {info['devices']}"
    )
    print(f"n = {n:,}, repeat = {args.repeat}, quick = {args.quick}", flush=True)
    if args.keep_freed_memory:
        import isojax

        print(f"isojax.keep_freed_memory(): {isojax.keep_freed_memory()}", flush=True)

    results = {}
    t0 = time.perf_counter()
    for label, vol, level in load_inputs(args.inputs, args.quick):
        results[label] = run_input(label, vol, level, n, args.repeat)
    for label, res in results.items():
        print_table(label, res)
    total = time.perf_counter() - t0
    print(f"\ntotal {total:.1f} s")

    if args.out is not None:
        doc = {
            "date": datetime.date.today().isoformat(),
            "argv": sys.argv[1:] if argv is None else list(argv),
            "machine": info,
            "n": n,
            "repeat": args.repeat,
            "quick": args.quick,
            "targets": {
                "samples_per_s": TARGET_RATE,
                "accepted_frac": TARGET_ACCEPT,
                "x_trimesh": TARGET_RATIO,
            },
            "results": results,
            "total_s": total,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(args.out, "w") as f:  # complete or absent, never partial
            f.write(json.dumps(doc, indent=2))
        print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
