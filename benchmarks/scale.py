"""Benchmark: multi-core sampling, and sampling volumes larger than memory on Dask.

Each measurement runs in a fresh Python process (so that CPU pinning, the XLA
device count and the peak resident memory belong to that one job):

1. **cores** — ``isojax.sample`` on a 256³ torus, n = 10⁷, accepted samples/s
   (best of 3 steady-state calls after one compile+first call), in three
   configurations: pinned to one core (``taskset -c 0``), all cores with XLA's
   own threads (the library default), and all cores with one XLA CPU device
   per core and the proposals sharded over them
   (``isojax.scale.use_all_cores()`` + ``isojax.scale.sample_sharded``).
2. **zarr** — a 1024³ float32 torus written to a zarr store (uncompressed,
   128³ chunks, 4 GiB on disk), then, in a new process: ``isojax.load`` it,
   ``isojax.scale.isosurface``, and 10⁷ i.i.d. samples; peak RSS of that process.
3. **field** — a 2048³ lazily generated torus (32 GiB as float32, never
   materialised), 256³ chunks: the same steps and figures.
4. **mps** — Poisson-disk sampling of a 128³ torus in 4³ chunks against the
   in-memory path on the same volume (counts over keys, coverage).

Usage::

    python benchmarks/scale.py                  # everything (zarr + field take minutes)
    python benchmarks/scale.py --quick          # smaller sizes (256³ zarr, 512³ field)
    python benchmarks/scale.py --only cores mps
    python benchmarks/scale.py --zarr-n 768 --field-n 1536 --out scale.json

Load: the script prints ``os.getloadavg()`` before and after every job; on a
shared machine rerun when it was high.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

CORES_JOB = r"""
import json, os, sys, time
mode = sys.argv[1]
if mode == "sharded":
    from isojax import scale
    scale.use_all_cores()
import jax, isojax
from isojax import scale
surf = isojax.isosurface(isojax.examples.torus(256), 0.0)
n = 10_000_000
run = (lambda k: scale.sample_sharded(k, surf, n)) if mode == "sharded" else (
    lambda k: isojax.sample(k, surf, n))
t = time.perf_counter(); pts, info = run(jax.random.key(0)); first = time.perf_counter() - t
best = 1e9
for i in range(3):
    t = time.perf_counter(); pts, info = run(jax.random.key(i + 1))
    best = min(best, time.perf_counter() - t)
print(json.dumps({"mode": mode, "devices": len(jax.devices()), "first_s": first,
                  "best_s": best, "rate": n / best, "acceptance": info.acceptance,
                  "cpus": len(os.sched_getaffinity(0))}))
"""

WRITE_JOB = r"""
import json, sys, time
from isojax import scale
n, chunks, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
t = time.perf_counter()
scale.save_zarr(path, scale.torus(n, chunks=chunks), compressors=None)
print(json.dumps({"write_s": time.perf_counter() - t}))
"""

SAMPLE_JOB = r"""
import json, resource, sys, time
import jax, numpy as np, isojax
from isojax import scale
src, n_pts, keep = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "keep"
t0 = time.perf_counter()
if src.startswith("field:"):
    _, n, chunks = src.split(":")
    cv = scale.torus(int(n), chunks=int(chunks))
else:
    cv = isojax.load(src)
cs = scale.isosurface(cv, 0.0, keep=keep)
t1 = time.perf_counter()
pts, info = scale.sample(jax.random.key(0), cs, n_pts)
t2 = time.perf_counter()
again = None
if keep:  # a second call on the kept tables: proposals only
    del pts
    pts, info = scale.sample(jax.random.key(1), cs, n_pts)
    again = time.perf_counter() - t2
# the torus: every point within half a voxel of the exact surface
q = np.hypot(np.hypot(pts[:, 0], pts[:, 1]) - 0.3, pts[:, 2]) - 0.1
print(json.dumps({
    "shape": cv.shape, "chunks": cv.grid, "dtype": str(cv.values.dtype),
    "bytes": int(np.prod(cv.shape)) * cv.values.dtype.itemsize,
    "cells": cs.num_cells, "isosurface_s": t1 - t0, "sample_s": t2 - t1,
    "rate": n_pts / (t2 - t1), "rounds": info.rounds, "acceptance": info.acceptance,
    "keep": keep, "sample_again_s": again,
    "max_dist_voxels": float(np.abs(q).max() / cv.spacing[0]),
    "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
}))
"""

MPS_JOB = r"""
import json, sys, time
import jax, numpy as np, isojax
from isojax import scale
from scipy.spatial import cKDTree
n, chunks, r, keys = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
vol = isojax.examples.torus(n)
surf = isojax.isosurface(vol, 0.0)
cs = scale.isosurface(scale.torus(n, chunks=chunks), 0.0)
out = {"n": n, "chunks": cs.volume.grid, "radius": r, "memory": [], "chunked": []}
for name, run in (("memory", lambda k: isojax.poisson_disk(k, surf, radius=r)),
                  ("chunked", lambda k: scale.poisson_disk(k, cs, r))):
    run(jax.random.key(100))  # compile
    for i in range(keys):
        t = time.perf_counter(); pd, info = run(jax.random.key(i)); dt = time.perf_counter() - t
        cov = isojax.coverage(jax.random.key(1000 + i), pd, surf)
        pairs = len(cKDTree(pd.points).query_pairs(r * pd.scale * (1 - 1e-9)))
        out[name].append({"count": len(pd), "seconds": dt, "coverage": cov.ratio,
                          "close_pairs": pairs, "maximal": bool(info.maximal)})
print(json.dumps(out))
"""


def _load() -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def _run(code, args, pin=None, timeout=3600):
    cmd = [sys.executable, "-c", code, *map(str, args)]
    if pin is not None:
        cmd = ["taskset", "-c", pin, *cmd]
    before = _load()
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if p.returncode:
        sys.stderr.write(p.stderr)
        raise SystemExit(f"job failed: {' '.join(cmd[:4])}")
    res = json.loads(p.stdout.strip().splitlines()[-1])
    res["wall_s"] = time.perf_counter() - t
    res["load_before"], res["load_after"] = before, _load()
    return res


def cores(rounds: int):
    """The three configurations in turn, ``rounds`` times: the best of each (other
    processes on a shared machine slow some runs; interleaving spreads that)."""
    print(f"\n== cores: isojax.sample, torus 256^3, n = 1e7, best of {rounds} rounds ==")
    jobs = {
        "one core (taskset -c 0)": (["threads"], "0"),
        "all cores, XLA threads": (["threads"], None),
        "all cores, sharded devices": (["sharded"], None),
    }
    runs = {name: [] for name in jobs}
    for _ in range(rounds):
        for name, (args, pin) in jobs.items():
            runs[name].append(_run(CORES_JOB, args, pin=pin))
    rows = {name: max(rs, key=lambda r: r["rate"]) for name, rs in runs.items()}
    base = rows["one core (taskset -c 0)"]["rate"]
    for name, r in rows.items():
        rates = ", ".join(f"{x['rate'] / 1e6:.2f}" for x in runs[name])
        print(
            f"{name:30s} {r['rate'] / 1e6:6.2f} M accepted/s  x{r['rate'] / base:4.2f}  "
            f"(devices {r['devices']}; all rounds: {rates}; best run's "
            f"{r['load_before']} -> {r['load_after']})"
        )
    return {"best": rows, "runs": runs}


def sample_job(src, n_pts, label, keep=False):
    r = _run(SAMPLE_JOB, [src, n_pts, "keep" if keep else "no"])
    if keep:
        label += f" (keep=True: tables kept; second call {r['sample_again_s']:.1f} s)"
    print(
        f"{label}: {r['shape']} {r['dtype']} ({r['bytes'] / 2**30:.1f} GiB) in {r['chunks']} "
        f"chunks, {r['cells']:,} boundary cells; isosurface {r['isosurface_s']:.1f} s, "
        f"{n_pts:.0e} samples {r['sample_s']:.1f} s ({r['rate'] / 1e6:.2f} M/s, "
        f"{r['rounds']} round), peak RSS {r['peak_rss_gib']:.2f} GiB, max |sdf| "
        f"{r['max_dist_voxels']:.3f} voxel; {r['load_before']} -> {r['load_after']}"
    )
    return r


def zarr_bench(n, chunks, n_pts, tmp):
    print(f"\n== zarr: {n}^3 float32 torus, {chunks}^3 chunks, {n_pts:.0e} samples ==")
    path = os.path.join(tmp, f"torus{n}.zarr")
    w = _run(WRITE_JOB, [n, chunks, path])
    print(f"written in {w['write_s']:.1f} s")
    r = sample_job(path, n_pts, "zarr")
    r["write_s"] = w["write_s"]
    r["kept"] = sample_job(path, n_pts, "zarr", keep=True)
    shutil.rmtree(path, ignore_errors=True)
    return r


def field_bench(n, chunks, n_pts):
    print(f"\n== field: {n}^3 lazily generated torus, {chunks}^3 chunks, {n_pts:.0e} samples ==")
    return sample_job(f"field:{n}:{chunks}", n_pts, "field")


def mps_bench(n, chunks, r, keys):
    print(f"\n== mps: torus {n}^3 in {chunks}^3 chunks, r = {r} (normalised), {keys} keys ==")
    res = _run(MPS_JOB, [n, chunks, r, keys])
    for name in ("memory", "chunked"):
        rows = res[name]
        c = [x["count"] for x in rows]
        print(
            f"{name:8s} count {sum(c) / len(c):9.1f} (min {min(c)}, max {max(c)}), "
            f"coverage max {max(x['coverage'] for x in rows):.4f} r, close pairs "
            f"{sum(x['close_pairs'] for x in rows)}, "
            f"{sum(x['seconds'] for x in rows) / len(rows):.2f} s per run"
        )
    print(f"({res['load_before']} -> {res['load_after']})")
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", default=["cores", "zarr", "field", "mps"])
    ap.add_argument("--zarr-n", type=int)
    ap.add_argument("--field-n", type=int)
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the cores jobs")
    ap.add_argument("--tmp", default=None, help="directory for the zarr store")
    ap.add_argument("--out")
    args = ap.parse_args()
    zn = args.zarr_n or (256 if args.quick else 1024)
    fn = args.field_n or (512 if args.quick else 2048)
    out = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count()}
    tmp = tempfile.mkdtemp(dir=args.tmp)
    try:
        if "cores" in args.only:
            out["cores"] = cores(args.rounds)
        if "zarr" in args.only:
            out["zarr"] = zarr_bench(zn, 128, args.samples, tmp)
        if "field" in args.only:
            out["field"] = field_bench(fn, 256, args.samples)
        if "mps" in args.only:
            out["mps"] = mps_bench(64 if args.quick else 128, 32, 0.02, 3 if args.quick else 5)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.out:
        from isojax._atomic import atomic_open

        with atomic_open(args.out, "w") as f:  # complete or absent, never partial
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
