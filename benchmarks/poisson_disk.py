"""Benchmark: maximal Poisson-disk sampling of an isosurface, isojax vs pymeshlab and Open3D.

For each input volume and radius ``r`` (normalised unit: longest box edge = 1), in
one process and on the same surface:

1. ``isojax.isosurface(vol, level)`` (the boundary-cell table) is timed.
2. isojax: ``isojax.poisson_disk(key, surf, radius=r)`` (uniform, to maximality).
   The first call on a surface builds its region table and, the first time in the
   process, JIT-compiles the kernels: it is reported as *first call*, never mixed
   into the steady state, which is the best of ``--repeat`` calls with other keys
   after 3 more warm-up calls (the gap-filling kernel compiles once per
   fragment-count bucket, and the first calls still meet new buckets).
3. Peers on the marching-cubes mesh (scikit-image, same volume, level, spacing and
   origin, so that its coordinates are isojax's world coordinates), best of
   ``--repeat``: pymeshlab ``generate_sampling_poisson_disk`` with the absolute
   radius ``r * surf.scale`` (timed with and without marching cubes), and Open3D
   ``sample_points_poisson_disk`` asked for isojax's point count. A peer that
   cannot be imported is skipped with a printed line.
4. For inputs read from a file, adaptive sampling (``--adaptive LAM``, default 8):
   ``curvature_radius(vol, surf, r, LAM)`` (timed apart), then steady state as in
   2., checked under the paper's rule (smallest ``|p - q| / max(r_p, r_q)``, and
   ``isojax.coverage``'s ratio).
5. For inputs read from a file: end to end in fresh processes (what a user at
   the shell waits for, persistent caches warm from one earlier run),
   ``isojax poisson-disk FILE`` against marching cubes + pymeshlab
   (``_mc_pymeshlab.py``: pynrrd, scikit-image, pymeshlab), each from reading
   the file to writing the points, best of ``--repeat``.

Every method's result is measured the same way: the point count, the minimum
pairwise distance / r (cKDTree), and the coverage radius / r, the largest distance
from ``--test-points`` unbiased isojax surface points to the nearest sample
(``isojax.coverage``, with the same key, hence the same test points, for all).
``<= 1`` means no surface point could be added: a verified maximal set.

Usage::

    python benchmarks/poisson_disk.py             # torus 256^3, headsq, bunny; r = 0.02 .. 0.005
    python benchmarks/poisson_disk.py --quick     # torus 128^3, headsq; r = 0.016, 0.01
    python benchmarks/poisson_disk.py --inputs headsq --radii 0.01 --repeat 2 --out pd.json
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

# helpers shared with the sampling benchmark (same folder)
from sampling import DATA, best_of, loadavg, machine, timed

from isojax._atomic import atomic_open

INPUTS = {
    # name -> (file under DATA or None for the analytic torus, level)
    "torus256": (None, 0.0),
    "headsq": ("headsq.nrrd", 500.0),
    "bunny": ("bunny_ct_half.nrrd", 1000.0),
}
RADII = (0.02, 0.012, 0.008, 0.005)
PEERS = ("pymeshlab", "open3d")
QUICK_INPUTS = ("torus256", "headsq")
QUICK_RADII = (0.016, 0.01)

#: Targets of the issue.
TARGET_RATE = 100e3  # points / s to verified maximality
TARGET_RATIO = 2.0  # x pymeshlab points / s
WARMUP = 3  # calls between the first call and the timed ones
TARGET_E2E = 2.0  # isojax poisson-disk / (marching cubes + pymeshlab), fresh processes
TARGET_ADAPTIVE = 30e3  # adaptive (curvature_radius, lam 8) points / s on the scans


# --------------------------------------------------------------------------- helpers


def load_inputs(names, quick):
    """Yield (name, volume, level, file or None) for the chosen inputs; skip absent data
    with a line."""
    import isojax

    for name in names:
        path, level = INPUTS[name]
        if path is None:
            n = 128 if quick else 256
            label = f"torus{n}"
            t, vol = timed(lambda n=n: isojax.examples.torus(n))
            print(f"[{label}] isojax.examples.torus({n}) built in {t:.2f} s")
            yield label, vol, level, None
            continue
        file = DATA / path
        if not file.exists():
            print(f"[{name}] skipped: {file} not found")
            continue
        t, vol = timed(lambda file=file: isojax.load(file))
        print(f"[{name}] loaded {file.name} {list(vol.shape)} in {t:.2f} s")
        yield name, vol, level, file


def min_distance(points) -> float:
    """Smallest pairwise distance of a point set (world units)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return float("nan")
    d, _ = cKDTree(points).query(points, k=2)
    return float(d[:, 1].min())


class Tester:
    """Measures any point set against the same unbiased isojax surface points.

    ``coverage_over_r`` is ``isojax.coverage(key(1), ...)`` (its test points depend
    only on the key and the surface: the same for every method); ``uncovered`` is
    the fraction of another ``n`` i.i.d. surface points (``isojax.sample``, key 2)
    farther than ``r`` from every sample (0 for a maximal set).
    """

    def __init__(self, surf, r, n):
        import jax

        import isojax

        self.surf, self.r, self.n = surf, r, n
        self.r_w = r * surf.scale
        self.x = np.asarray(isojax.sample(jax.random.key(2), surf, n)[0], np.float64)

    def measure(self, points, pd=None) -> dict:
        import jax
        from scipy.spatial import cKDTree

        import isojax

        points = np.asarray(points, np.float64)
        if pd is None:  # a peer's points, wrapped as a uniform set of radius r
            pd = isojax.PoissonDisk(
                points, np.full(len(points), self.r_w), self.r, 1.0, self.surf.scale
            )
        t, cov = timed(lambda: isojax.coverage(jax.random.key(1), pd, self.surf, self.n))
        d, _ = cKDTree(points).query(self.x, k=1)
        return {
            "points": int(len(points)),
            "min_dist_over_r": min_distance(points) / self.r_w,
            "coverage_over_r": cov.distance / self.r_w,
            "uncovered": float(np.mean(d > self.r_w)),
            "coverage_s": t,
        }


def marching_cubes(vol, level):
    import skimage.measure

    values = np.asarray(vol.values, dtype=np.float32)
    t, (verts, faces, _, _) = timed(
        lambda: skimage.measure.marching_cubes(values, level, spacing=tuple(vol.spacing))
    )
    verts = (verts + np.asarray(vol.origin)).astype(np.float64)
    return t, verts, faces.astype(np.int32)


# --------------------------------------------------------------------------- methods


def bench_isojax(surf, r, repeat, tester):
    import jax

    import isojax

    t_first, (pd, first) = timed(
        lambda: isojax.poisson_disk(jax.random.key(10_000), surf, radius=r)
    )
    # warm-up with other keys: each new fragment-count bucket of the gap-filling
    # kernel compiles once per process, which the first few calls still meet
    for i in range(WARMUP):
        isojax.poisson_disk(jax.random.key(20_000 + i), surf, radius=r)
    t_best, (pd, info) = best_of(
        lambda i: isojax.poisson_disk(jax.random.key(i), surf, radius=r), repeat
    )
    row = {"method": "isojax", "first_s": t_first, "first_count": first.count}
    row.update(tester.measure(pd.points, pd))
    row.update(
        {
            "best_s": t_best,
            "points_per_s": info.count / t_best,
            "maximal": bool(info.maximal),
            "verified": bool(info.maximal and row["coverage_over_r"] <= 1.0),
            "proposals": info.proposals,
            "out_of_cell_frac": info.out_of_cell_fraction,
            "rejected_frac": info.rejected_fraction,
            "accepted_frac": info.accepted_fraction,
            "conflict_frac": info.conflict_fraction,
            "iterations": info.iterations,
            "fragments": list(info.fragments),
            "remaining": info.remaining,
        }
    )
    return row


def rule_min_ratio(pd) -> float:
    """Smallest ``|p - q| / max(r_p, r_q)`` over all pairs (>= 1: the paper's rule)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(pd.points)
    pairs = tree.query_pairs(float(pd.radii.max()), output_type="ndarray")
    if not len(pairs):
        return float("inf")
    d = np.linalg.norm(pd.points[pairs[:, 0]] - pd.points[pairs[:, 1]], axis=1)
    return float(np.min(d / np.maximum(pd.radii[pairs[:, 0]], pd.radii[pairs[:, 1]])))


def bench_adaptive(vol, surf, r, lam, repeat, n_test):
    """Adaptive sampling with ``curvature_radius(vol, surf, r, lam)``: the field's time,
    then as :func:`bench_isojax` (first call, warm-up, best of ``repeat``), and the
    result checked under the paper's rule (minimum ``|p - q| / max(r_p, r_q)``, the
    coverage ratio of ``isojax.coverage``)."""
    import jax

    import isojax

    t_field, field = timed(lambda: isojax.curvature_radius(vol, surf, r, lam))

    def run(i):
        return isojax.poisson_disk(jax.random.key(i), surf, radius=r, adaptive=field, lam=lam)

    t_first, _ = timed(lambda: run(10_000))
    for i in range(WARMUP):
        run(20_000 + i)
    t_best, (pd, info) = best_of(run, repeat)
    cov = isojax.coverage(jax.random.key(1), pd, surf, n_test)
    return {
        "lam": lam,
        "field_s": t_field,
        "first_s": t_first,
        "best_s": t_best,
        "points": info.count,
        "points_per_s": info.count / t_best,
        "rule_min_ratio": rule_min_ratio(pd),
        "coverage_ratio": cov.ratio,
        "maximal": bool(info.maximal),
        "verified": bool(info.maximal and cov.ratio <= 1.0),
        "iterations": info.iterations,
        "fragments": list(info.fragments),
    }


def import_peers() -> dict:
    """The peers that can be imported, name -> module; one printed line per missing one."""
    peers = {}
    for name in PEERS:
        try:
            peers[name] = importlib.import_module(name)
        except (ImportError, OSError) as e:  # OSError: a missing shared library (libusb)
            print(f"{name} skipped: cannot import it ({type(e).__name__}: {e})")
    return peers


def bench_pymeshlab(pymeshlab, mesh, r_w, repeat, tester, t_mc):
    # pymeshlab >= 2022.2 names an absolute value PureValue (older: AbsoluteValue)
    absolute = getattr(pymeshlab, "PureValue", None) or pymeshlab.AbsoluteValue
    verts, faces = mesh

    def run(_):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=verts, face_matrix=faces))
        ms.generate_sampling_poisson_disk(radius=absolute(r_w))
        return ms.current_mesh().vertex_matrix().copy()

    t_best, pts = best_of(run, repeat)
    return peer_row("pymeshlab", pts, t_best, t_mc, tester)


def peer_row(name, pts, t_best, t_mc, tester):
    row = {"method": name, **tester.measure(pts)}
    row.update(
        {
            "best_s": t_best,
            "points_per_s": len(pts) / t_best,
            "with_mc_s": t_best + t_mc,
            "points_per_s_with_mc": len(pts) / (t_best + t_mc),
        }
    )
    return row


def bench_open3d(o3d, mesh, count, repeat, tester, t_mc):
    verts, faces = mesh

    def run(i):
        o3d.utility.random.seed(i)
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces)
        )
        pcd = m.sample_points_poisson_disk(number_of_points=int(count))
        return np.asarray(pcd.points).copy()

    t_best, pts = best_of(run, repeat)
    return peer_row("open3d", pts, t_best, t_mc, tester)


def bench_e2e(file, level, r, r_w, repeat):
    """Fresh processes from the shell, best of ``repeat`` after one warm-up run each
    (persistent caches warm): ``isojax poisson-disk`` against marching cubes +
    pymeshlab (``_mc_pymeshlab.py``), each from reading the file to writing points."""
    import subprocess
    import tempfile

    here = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        cmds = {
            "isojax": [sys.executable, "-m", "isojax", "poisson-disk", str(file), "--level",
                       repr(level), "-r", repr(r), "-o", f"{tmp}/iso.npz", "-q"],
            "pymeshlab": [sys.executable, str(here / "_mc_pymeshlab.py"), str(file),
                          repr(level), repr(r_w), f"{tmp}/pml.npz"],
        }  # fmt: skip
        out = {}
        for name, cmd in cmds.items():
            subprocess.run(cmd, check=True, capture_output=True)  # warm-up (caches)
            best = math.inf
            for _ in range(repeat):
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True, capture_output=True)
                best = min(best, time.perf_counter() - t0)
            out[name] = best
    return out


# --------------------------------------------------------------------------- one input


def run_input(label, vol, level, radii, repeat, n_test, peers, file=None, lam=0.0):
    import isojax

    load_before = loadavg()
    t_surf, surf = timed(lambda: isojax.isosurface(vol, level))
    t_mc, verts, faces = marching_cubes(vol, level)
    print(
        f"[{label}] isosurface: {surf.num_cells:,} cells in {t_surf:.3f} s; marching cubes: "
        f"{len(verts):,} vertices, {len(faces):,} faces in {t_mc:.3f} s",
        flush=True,
    )
    runs = []
    for r in radii:
        tester = Tester(surf, r, n_test)
        iso = bench_isojax(surf, r, repeat, tester)
        print(
            f"[{label} r={r:g}] isojax    first {iso['first_s']:.2f} s, "
            f"best {iso['best_s']:.3f} s, "
            f"{iso['points']:,} points -> {iso['points_per_s']:,.0f} points/s, "
            f"coverage {iso['coverage_over_r']:.4f} r",
            flush=True,
        )
        rows = [iso]
        for name, module in peers.items():
            bench, arg = {
                "pymeshlab": (bench_pymeshlab, r * surf.scale),
                "open3d": (bench_open3d, iso["points"]),
            }[name]
            row = bench(module, (verts, faces), arg, repeat, tester, t_mc)
            print(
                f"[{label} r={r:g}] {row['method']:<9} best {row['best_s']:.3f} s, "
                f"{row['points']:,} points -> {row['points_per_s']:,.0f} points/s, "
                f"coverage {row['coverage_over_r']:.4f} r",
                flush=True,
            )
            rows.append(row)
        pml = next((x for x in rows if x["method"] == "pymeshlab"), None)
        if pml is not None:
            iso["x_pymeshlab"] = iso["points_per_s"] / pml["points_per_s"]
            iso["x_pymeshlab_with_prep"] = (iso["points"] / (iso["best_s"] + t_surf)) / pml[
                "points_per_s_with_mc"
            ]
        run = {"radius": r, "radius_world": r * surf.scale, "rows": rows}
        if lam > 1 and file is not None:
            run["adaptive"] = a = bench_adaptive(vol, surf, r, lam, repeat, n_test)
            print(
                f"[{label} r={r:g}] adaptive (lam {lam:g}) best {a['best_s']:.3f} s, "
                f"{a['points']:,} points -> {a['points_per_s']:,.0f} points/s",
                flush=True,
            )
        if file is not None and "pymeshlab" in peers:
            run["e2e_s"] = bench_e2e(file, level, r, r * surf.scale, repeat)
            print(f"[{label} r={r:g}] end to end, fresh processes: {run['e2e_s']}", flush=True)
        runs.append(run)
    return {
        "shape": list(vol.shape),
        "spacing": [float(x) for x in vol.spacing],
        "level": float(level),
        "scale": float(surf.scale),
        "cells": int(surf.num_cells),
        "isosurface_s": t_surf,
        "marching_cubes_s": t_mc,
        "mc_vertices": int(len(verts)),
        "mc_faces": int(len(faces)),
        "runs": runs,
        "loadavg": {"before": load_before, "after": loadavg()},
    }


def print_table(label, res, repeat, n_test, first_label, skipped):
    print()
    print(
        f"== {label}: volume {res['shape']}, level {res['level']:g}, best of {repeat}, "
        f"coverage from {n_test:,} surface points =="
    )
    print(
        f"isojax.isosurface {res['isosurface_s']:.3f} s ({res['cells']:,} cells); "
        f"marching cubes {res['marching_cubes_s']:.3f} s ({res['mc_faces']:,} faces)"
    )
    la = res["loadavg"]
    if la["before"] is not None:
        print(f"load average (1/5/15 min) before {la['before']}, after {la['after']}")
    yes = lambda b: "met" if b else "NOT met"  # noqa: E731
    for run in res["runs"]:
        r = run["radius"]
        print(f"\n-- r = {r:g} (world {run['radius_world']:.4g}) --")
        head = (
            f"{'method':<10} {'points':>9} {'min d/r':>8} {'cover/r':>8} {'% > r':>7} "
            f"{'first s':>8} {'best s':>7} {'points/s':>9} {'+prep s':>8} {'points/s':>9}"
        )
        print(head)
        print("-" * len(head))
        for x in run["rows"]:
            if x["method"] == "isojax":
                first = f"{x['first_s']:.2f}"
                prep = x["best_s"] + res["isosurface_s"]
            else:
                first = ""
                prep = x["with_mc_s"]
            print(
                f"{x['method']:<10} {x['points']:>9,} {x['min_dist_over_r']:>8.4f} "
                f"{x['coverage_over_r']:>8.4f} {100 * x['uncovered']:>7.3f} {first:>8} "
                f"{x['best_s']:>7.3f} "
                f"{x['points_per_s']:>9,.0f} {prep:>8.3f} {x['points'] / prep:>9,.0f}"
            )
        iso = run["rows"][0]
        for name in skipped:
            print(f"{name:<10} skipped: cannot be imported")
        print(
            "  (+prep: isojax with isojax.isosurface, peers with marching cubes; "
            f"first s: first call on this surface{first_label(label, r)})"
        )
        print(
            f"  isojax Table 1: #V {iso['points']:,}, oob {100 * iso['out_of_cell_frac']:.1f} %, "
            f"rej1 {100 * iso['rejected_frac']:.1f} %, acc {100 * iso['accepted_frac']:.1f} %, "
            f"rej2 {100 * iso['conflict_frac']:.1f} %, {iso['points_per_s']:,.0f} points/s "
            f"({iso['proposals']:,} proposals)"
        )
        print(
            f"  isojax Fig. 8 fragments per iteration ({iso['iterations']} iterations, "
            f"{iso['remaining']} left at the depth cap): {iso['fragments']}"
        )
        if "x_pymeshlab" in iso:
            print(
                f"  isojax / pymeshlab points/s: {iso['x_pymeshlab']:.3f}x "
                f"(with prep: {iso['x_pymeshlab_with_prep']:.3f}x)"
            )
        if "adaptive" in run:
            a = run["adaptive"]
            print(
                f"  isojax adaptive (curvature_radius, lam {a['lam']:g}, field "
                f"{a['field_s']:.3f} s): {a['points']:,} points, first {a['first_s']:.2f} s, "
                f"best {a['best_s']:.3f} s -> {a['points_per_s']:,.0f} points/s; min |p-q| / "
                f"max(r_p, r_q) {a['rule_min_ratio']:.4f}, coverage ratio "
                f"{a['coverage_ratio']:.4f}, {a['iterations']} iterations, fragments "
                f"{a['fragments']}  [target >= {TARGET_ADAPTIVE / 1e3:.0f}k points/s: "
                f"{yes(a['verified'] and a['points_per_s'] >= TARGET_ADAPTIVE)}]"
            )
        if "e2e_s" in run:
            e = run["e2e_s"]
            print(
                f"  end to end in a fresh process (file to points, caches warm): isojax "
                f"{e['isojax']:.2f} s, marching cubes + pymeshlab {e['pymeshlab']:.2f} s: "
                f"{e['isojax'] / e['pymeshlab']:.2f}x  [target <= {TARGET_E2E:g}x]"
            )
        print(
            f"  targets: >= {TARGET_RATE / 1e3:.0f}k points/s to verified maximality: "
            f"{yes(iso['verified'] and iso['points_per_s'] >= TARGET_RATE)} "
            f"(verified maximal: {iso['verified']}); >= {TARGET_RATIO:g}x pymeshlab: "
            + (yes(iso["x_pymeshlab"] >= TARGET_RATIO) if "x_pymeshlab" in iso else "n/a")
        )


# --------------------------------------------------------------------------- main


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"torus 128^3 and headsq, r = {', '.join(map(str, QUICK_RADII))}",
    )
    p.add_argument(
        "--inputs",
        nargs="+",
        choices=list(INPUTS),
        default=None,
        help="input volumes (default: all; with --quick: torus256 and headsq; "
        "torus256 becomes torus128 with --quick)",
    )
    p.add_argument(
        "--radii",
        nargs="+",
        type=float,
        default=None,
        help=f"radii, normalised unit (default {' '.join(map(str, RADII))})",
    )
    p.add_argument("--repeat", type=int, default=3, help="timed runs per method (best reported)")
    p.add_argument(
        "--test-points",
        type=int,
        default=1_000_000,
        help="surface points of the coverage test (default 1_000_000)",
    )
    p.add_argument(
        "--adaptive",
        type=float,
        default=8.0,
        metavar="LAM",
        help="also adaptive sampling (curvature_radius, radii in [r, LAM r]) on the inputs "
        "read from files, at every radius (default 8; 0: off)",
    )
    p.add_argument("--out", type=Path, default=None, help="write all results as JSON here")
    args = p.parse_args(argv)
    inputs = args.inputs or list(QUICK_INPUTS if args.quick else INPUTS)
    radii = args.radii or list(QUICK_RADII if args.quick else RADII)
    if args.repeat <= 0 or args.test_points <= 0 or min(radii) <= 0:
        p.error("--repeat, --test-points and --radii must be positive")
    if args.adaptive != 0 and not args.adaptive >= 1:
        p.error("--adaptive must be 0 (off) or a lam >= 1")

    info = machine()
    print(
        f"machine: {info['cpu_count']} CPUs ({info['cpus_usable']} usable), {info['cpu_model']}; "
        f"{info['platform']}"
    )
    print(
        f"python {info['python']}, jax {info['jax']}, backend {info['backend']} {info['devices']}"
    )
    print(
        f"inputs {inputs}, radii {radii}, repeat = {args.repeat}, quick = {args.quick}",
        flush=True,
    )
    peers = import_peers()
    skipped = [name for name in PEERS if name not in peers]

    results = {}
    t0 = time.perf_counter()
    for label, vol, level, file in load_inputs(inputs, args.quick):
        results[label] = run_input(
            label, vol, level, radii, args.repeat, args.test_points, peers, file, args.adaptive
        )
    first = next(iter(results), None)

    def first_label(label, r):
        return ", includes the JIT compile" if label == first and r == radii[0] else ""

    for label, res in results.items():
        print_table(label, res, args.repeat, args.test_points, first_label, skipped)
    total = time.perf_counter() - t0
    print(f"\ntotal {total:.1f} s")

    if args.out is not None:
        doc = {
            "date": datetime.date.today().isoformat(),
            "argv": sys.argv[1:] if argv is None else list(argv),
            "machine": info,
            "inputs": inputs,
            "radii": radii,
            "repeat": args.repeat,
            "test_points": args.test_points,
            "quick": args.quick,
            "skipped_peers": skipped,
            "targets": {
                "points_per_s": TARGET_RATE,
                "x_pymeshlab": TARGET_RATIO,
                "adaptive_points_per_s": TARGET_ADAPTIVE,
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
