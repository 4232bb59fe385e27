"""Benchmark: the paper's Table 2, meshing quality of MC, MPS, AMPS and CGAL, side by side.

For each input (real CT volumes and signed-distance volumes of meshes), in one process
and on the same trilinear isosurface:

- ``MC``: scikit-image ``marching_cubes`` of the voxels at the level.
- ``MPS``: ``isojax.poisson_disk`` (uniform, r = 0.008 normalised, maximal) then
  ``isojax.restricted_delaunay(repair=False)``, the paper's plain construction; sampling
  and meshing seconds reported apart.
- ``MPS+repair``: the same with the library's default ``repair=True`` (the mesh made a
  closed 2-manifold by moving Delaunay tetrahedra, samples in no triangle attached).
- ``MPS+refine``: the same sample meshed with ``refine=True`` (refinement to the
  topological ball property, then to angles >= 26 deg); meshing seconds include it, and
  the points inserted and whether the mesh is certified are reported. Its total time is
  compared with CGAL's in the notes (``--no-refine`` skips the row).
- ``AMPS``: the same with ``isojax.curvature_radius(vol, surf, r, lam=8, grade=0.15)``
  (the paper's lambda; the field graded so that it grows at most 0.15 per unit length);
  the radius-field time is part of sampling. MPS and AMPS: the fastest of ``--repeat``
  runs with different keys (the first also compiles).
- ``CGAL``: the ``cgal`` package's ``Surface_mesher`` on the same volume as a gray-level
  image (it interpolates trilinearly too), angle bound 30 deg, distance bound a quarter of
  the radius bound, and the radius bound searched (at most ``--cgal-tries`` runs) so that
  its vertex count is within 5 % of MPS's; the last run's ``make_surface_mesh`` seconds are
  reported. It runs in a child process (``_cgal_peer.py``) killed after
  ``--cgal-timeout`` s. Skipped with a printed line when ``cgal`` is not installed.

CT volumes are cut by their scan's box; CGAL never finishes on such an open surface
(DESIGN §6), so every CT input is padded by two voxels of "outside"
(``isojax.close_surface``) and all four methods mesh that same padded volume. The mesh
inputs are closed already (``isojax.sdf.mesh_sdf`` pads them).

Every mesh is measured by ``isojax.mesh_quality`` against ``isojax.marching_cubes`` of the
same interpolant refined 4x per cell edge (2x or 1x where that would exceed
``--max-reference`` vertices; the factor is printed): Q1 and Q2 min/avg, angles, Hausdorff
and RMS distances in % of the reference's bounding-box diagonal, % of triangles with an
angle below 30 deg, % of vertices of valence 5-7, plus the topology counts: boundary and
non-manifold edges, watertight (trimesh ``is_watertight`` and ``is_winding_consistent``),
and the Euler characteristic and components next to the trilinear surface's own, counted
exactly by ``isojax.surface_topology`` (the MC row is scikit-image's marching cubes, whose
MC33 interior test makes false tunnels on the CT scans: docs/design.md §7).

Usage::

    python benchmarks/table2.py                # headsq, bunny (half), pelvis; meshes at 512
    python benchmarks/table2.py --quick        # headsq; meshes at 128 (a few minutes)
    python benchmarks/table2.py --inputs headsq genus3 --res 256 --out /tmp/t2

Writes ``table2.md`` and ``table2.csv`` to ``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from sampling import DATA, loadavg, machine, timed

import isojax
from isojax._atomic import atomic_open

HERE = Path(__file__).resolve().parent
CT = {
    # name -> (file under DATA, level): integer data at x.5, off the lattice of values, so
    # that no voxel sits exactly on the level (degenerate; docs/design.md §10)
    "headsq": ("headsq.nrrd", 500.5),
    "bunny": ("bunny_ct_half.nrrd", 1000.5),
    "bunny_full": ("bunny_ct_full.nrrd", 1000.5),
    "pelvis": ("vhf_pelvis.nrrd", 200.5),
}
MESHES = {
    "genus3": "meshes/genus3.off",
    "maxpl": "meshes/max-planck_10k.obj",
    "botijo": "meshes/Botijo.obj",
}
DEFAULT_INPUTS = ("headsq", "bunny", "pelvis", "genus3", "maxpl", "botijo")
QUICK_INPUTS = ("headsq", "genus3", "maxpl", "botijo")
RADIUS = 0.008
LAM = 8.0
GRADE = 0.15  # AMPS radius growth limit (isojax.curvature_radius(grade=...))
CGAL_ANGLE = 30.0
CGAL_DISTANCE = 0.25  # distance bound / radius bound
#: Targets of the issue (uniform MPS).
TARGETS = {"q1_min": 0.48, "q1_avg": 0.81, "v567": 96.0, "vps_ratio": 10.0, "meshing": 100e3}

COLUMNS = [
    ("input", "input"),
    ("method", "method"),
    ("#V", "vertices"),
    ("Q1 min/avg", ("q1_min", "q1_avg")),
    ("Q2 min/avg", ("q2_min", "q2_avg")),
    ("θmin/θmax", ("angle_min", "angle_max")),
    ("Hdist %", "hausdorff"),
    ("RMS %", "rms"),
    ("%θ<30°", "pct_angle_below_30"),
    ("v567 %", "v567"),
    ("sampling s", "sampling_s"),
    ("meshing s", "meshing_s"),
    ("bnd/nm edges", ("boundary_edges", "non_manifold_edges")),
    ("watertight", "watertight"),
    ("χ (exact)", ("euler", "ref_euler")),
    ("comps (exact)", ("components", "ref_components")),
    ("inserted", "inserted"),
]


# --------------------------------------------------------------------------- inputs


def load_input(name: str, res: int):
    """(Volume, level, inside, description) of an input; None if its file is absent."""
    if name in CT:
        fname, level = CT[name]
        path = DATA / fname
        if not path.exists():
            return None
        vol = isojax.load(path)
        inside = isojax.inside_of(vol, level)
        padded = isojax.close_surface(vol, level, inside=inside, width=2)
        return padded, level, inside, f"{fname} {vol.shape} +2 pad, level {level:g}"
    from isojax.sdf import mesh_sdf

    path = DATA / MESHES[name]
    if not path.exists():
        return None
    cache = HERE / "results" / "cache" / f"{name}_{res}.npz"
    if cache.exists():
        with np.load(cache) as f:
            vol = isojax.Volume(f["values"], f["spacing"], f["origin"])
        note = "cached"
    else:
        dt, vol = timed(lambda: mesh_sdf(path, res))
        cache.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(cache) as f:  # a killed run must not leave a broken cache
            np.savez(f, values=vol.values, spacing=vol.spacing, origin=vol.origin)
        note = f"built in {dt:.1f} s"
    return vol, 0.0, "below", f"SDF of {MESHES[name]} {vol.shape} ({note}), level 0"


def reference(surf, max_vertices: int):
    m = int(surf.count())
    for refine in (4, 2, 1):
        if 2 * m * refine * refine <= max_vertices or refine == 1:
            dt, ref = timed(lambda refine=refine: isojax.marching_cubes(surf, refine=refine))
            return ref, refine, dt
    raise AssertionError


# --------------------------------------------------------------------------- methods


def run_mc(vol, level, inside):
    import trimesh
    from skimage.measure import marching_cubes

    direction = "descent" if inside == "below" else "ascent"
    dt, (v, f, _, _) = timed(
        lambda: marching_cubes(
            np.asarray(vol.values, np.float32),
            level,
            spacing=tuple(vol.spacing),
            gradient_direction=direction,
        )
    )
    mesh = trimesh.Trimesh(v.astype(np.float64) + vol.origin, f, process=False)
    return mesh, {"sampling_s": math.nan, "meshing_s": dt}


def run_mps(
    key,
    vol,
    surf,
    inside,
    adaptive: bool,
    repeat: int,
    refine: bool = False,
    repair=False,
    exact=False,
):
    """Best of ``repeat`` runs (keys folded from ``key``): the first run of a shape also
    JIT-compiles, which the best of two leaves out. ``refine``: meshing includes the
    refinement to the topological ball property (one run: it is deterministic);
    ``repair``: the repair to a closed 2-manifold (off here, the paper's plain construction,
    unless asked); ``exact``: the library's default, the repaired mesh if it has marching
    cubes' topology, else marching cubes contracted onto the samples."""
    best = None
    for i in range(repeat):
        k = jax.random.fold_in(key, i)
        t0 = time.perf_counter()
        field = None
        if adaptive:
            field = isojax.curvature_radius(vol, surf, RADIUS, LAM, grade=GRADE)
        pd, info = isojax.poisson_disk(k, surf, radius=RADIUS, adaptive=field, lam=LAM)
        ts = time.perf_counter() - t0
        tm, mesh = timed(
            lambda pd=pd: isojax.restricted_delaunay(
                pd,
                surf,
                inside=inside,
                refine=refine,
                repair=repair or refine or exact,
                exact=exact,
            )
        )
        if best is None or ts + tm < best[1]["sampling_s"] + best[1]["meshing_s"]:
            extra = {"sampling_s": ts, "meshing_s": tm, "maximal": bool(info.maximal)}
            if refine or exact:
                md = mesh.metadata
                extra.update(inserted=md["inserted"], certified=bool(md["certified"]))
            best = (mesh, extra)
        if refine:
            break
    return best


def _cgal_once(vol, level, inside, radius_bound, timeout, workdir):
    import trimesh
    from scipy.ndimage import distance_transform_edt

    sign = 1.0 if inside == "above" else -1.0
    t = sign * (np.asarray(vol.values, np.float64) - level)  # > 0 inside
    off = float(np.abs(t).max())
    # CGAL reads 0 outside the image: shift so that 0 is outside (t = -off)
    values = (t + off).astype(np.float32)
    solid = t > 0
    depth = distance_transform_edt(solid, sampling=vol.spacing)
    center = np.array(np.unravel_index(np.argmax(depth), depth.shape)) * vol.spacing
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) * vol.extent
    bound = 1.001 * float(np.linalg.norm(corners - center, axis=1).max())
    src, dst = Path(workdir) / "in.npz", Path(workdir) / "out.off"
    np.savez(
        src,
        values=values,
        spacing=vol.spacing,
        iso=np.float64(off),
        center=center,
        bound=np.float64(bound),
        angle=np.float64(CGAL_ANGLE),
        radius_bound=np.float64(radius_bound),
        distance_bound=np.float64(CGAL_DISTANCE * radius_bound),
    )
    try:
        res = subprocess.run(
            [sys.executable, str(HERE / "_cgal_peer.py"), str(src), str(dst)],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout:g} s"
    if res.returncode != 0:
        return None, f"failed: {res.stderr.strip().splitlines()[-1:]}"
    out = json.loads(res.stdout.strip().splitlines()[-1])
    mesh = trimesh.load(dst, process=False)
    mesh.vertices = np.asarray(mesh.vertices) + vol.origin
    return (mesh, out["seconds"]), None


def run_cgal(vol, level, inside, target_vertices, tries, timeout):
    """CGAL with its radius bound searched to match ``target_vertices`` within 5 %."""
    rb = 1.5 * RADIUS * vol.scale  # a first guess: CGAL's balls are wider than MPS's disks
    log = []
    best = None
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(tries):
            got, err = _cgal_once(vol, level, inside, rb, timeout, tmp)
            if got is None:
                log.append(f"radius bound {rb:.4g}: {err}")
                if best is None and "timed out" in err:
                    rb *= 1.5  # coarser is faster
                    continue
                break
            mesh, seconds = got
            nv = len(mesh.vertices)
            log.append(f"radius bound {rb:.4g}: {nv} vertices in {seconds:.2f} s")
            if best is None or abs(nv - target_vertices) < abs(
                len(best[0].vertices) - target_vertices
            ):
                best = (mesh, seconds, rb)
            if abs(nv / target_vertices - 1) <= 0.05:
                break
            rb *= math.sqrt(nv / target_vertices)
    if best is None:
        return None, {"log": log}
    mesh, seconds, rb = best
    return mesh, {
        "sampling_s": math.nan,
        "meshing_s": seconds,
        "radius_bound": rb / vol.scale,
        "log": log,
    }


# --------------------------------------------------------------------------- table


def fmt(key, row):
    def one(k):
        x = row.get(k, math.nan)
        if isinstance(x, str):
            return x
        if x is None or (isinstance(x, float) and math.isnan(x)):
            return "–"
        if isinstance(x, bool):
            return "yes" if x else "no"
        if k in ("vertices", "boundary_edges", "non_manifold_edges", "euler", "ref_euler"):
            return f"{int(x):,}" if k == "vertices" else str(int(x))
        if k.startswith(("q1", "q2")):
            return f"{x:.4f}" if x < 0.01 else f"{x:.3f}"
        if k.startswith("angle"):
            return f"{x:.1f}"
        if k in ("hausdorff", "rms"):
            return f"{x:.3f}"
        if k in ("pct_angle_below_30", "v567"):
            return f"{x:.2f}" if k == "pct_angle_below_30" else f"{x:.1f}"
        if k in ("components", "ref_components", "inserted"):
            return f"{int(x):,}"
        return f"{x:.3g}"

    return "/".join(one(k) for k in key) if isinstance(key, tuple) else one(key)


def markdown(rows):
    head = "| " + " | ".join(c for c, _ in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(fmt(k, r) for _, k in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


CSV_KEYS = [
    "input",
    "method",
    "vertices",
    "faces",
    "q1_min",
    "q1_avg",
    "q2_min",
    "q2_avg",
    "angle_min",
    "angle_max",
    "hausdorff",
    "rms",
    "pct_angle_below_30",
    "v567",
    "sampling_s",
    "meshing_s",
    "boundary_edges",
    "non_manifold_edges",
    "euler",
    "components",
    "ref_euler",
    "ref_components",
    "watertight",
    "inserted",
    "certified",
    "degenerate_faces",
    "reference_refine",
]


def measure(method, mesh, extra, ref, refine, name, samples, seed):
    q = isojax.mesh_quality(mesh, reference=ref, samples=samples, seed=seed)
    row = {"input": name, "method": method, **q, **extra, "reference_refine": refine}
    row["watertight"] = bool(mesh.is_watertight and mesh.is_winding_consistent)
    vps = row["vertices"] / (np.nan_to_num(row["sampling_s"]) + row["meshing_s"])
    row["vertices_per_s"] = vps
    return row


def run_input(name, args, rows, notes):
    got = load_input(name, args.res)
    if got is None:
        print(f"[{name}] skipped: its file is not under {DATA}")
        return
    vol, level, inside, desc = got
    print(f"\n[{name}] {desc}; inside {inside}; load {loadavg()}", flush=True)
    surf = isojax.isosurface(vol, level)
    ref, refine, dt = reference(surf, args.max_reference)
    print(f"  reference: marching cubes x{refine}, {len(ref.vertices):,} vertices, {dt:.1f} s")
    key = jax.random.key(args.seed)
    done = []

    try:  # the topology to match: the trilinear surface's, exact
        comps, euler = isojax.surface_topology(np.asarray(vol.values), level)
    except ValueError as e:  # a voxel on the level, or a surface at the border
        print(f"  no exact topology: {e}")
        comps = euler = math.nan
    print(f"  exact topology: {comps} components, Euler characteristic {euler}")

    def add(method, mesh, extra):
        row = measure(method, mesh, extra, ref, refine, name, args.samples, args.seed)
        row.update(ref_euler=euler, ref_components=comps)
        rows.append(row)
        done.append(row)
        print("  " + " | ".join(f"{c} {fmt(k, row)}" for c, k in COLUMNS[1:]), flush=True)

    add("MC", *run_mc(vol, level, inside))
    add("MPS", *run_mps(key, vol, surf, inside, False, args.repeat))
    mps = done[-1]  # the paper's construction: its targets and the speed against CGAL
    add("MPS+repair", *run_mps(key, vol, surf, inside, False, args.repeat, repair=True))
    notes.append(
        f"{name}: MPS+repair (exact=False) meshing {done[-1]['meshing_s']:.3g} s against "
        f"{mps['meshing_s']:.3g} s plain; watertight {done[-1]['watertight']}"
    )
    add("MPS default", *run_mps(key, vol, surf, inside, False, args.repeat, exact=True))
    default_row = done[-1]
    if args.refine:
        add("MPS+refine", *run_mps(key, vol, surf, inside, False, 1, refine=True))
        ref_row = done[-1]
    if args.adaptive:
        add("AMPS", *run_mps(key, vol, surf, inside, True, args.repeat))
    if args.cgal:
        mesh, extra = run_cgal(
            vol, level, inside, mps["vertices"], args.cgal_tries, args.cgal_timeout
        )
        for line in extra["log"]:
            print(f"  CGAL {line}")
        if mesh is None:
            notes.append(f"{name}: CGAL gave no mesh ({'; '.join(extra['log'])})")
        else:
            add("CGAL", mesh, {k: v for k, v in extra.items() if k != "log"})
            cg = done[-1]
            ratio = mps["vertices_per_s"] / cg["vertices_per_s"]
            total = default_row["sampling_s"] + default_row["meshing_s"]
            notes.append(
                f"{name}: MPS default {total:.1f} s (certified: {default_row['certified']}, "
                f"{default_row['inserted']:,} extra vertices) vs CGAL {cg['meshing_s']:.1f} s "
                f"({total / cg['meshing_s']:.2f}x)"
            )
            if args.refine:
                total = ref_row["sampling_s"] + ref_row["meshing_s"]
                notes.append(
                    f"{name}: MPS+refine {total:.1f} s (certified: {ref_row['certified']}, "
                    f"{ref_row['inserted']:,} points inserted) vs CGAL {cg['meshing_s']:.1f} s "
                    f"({total / cg['meshing_s']:.2f}x; target <= 1x for a certified mesh)"
                )
            notes.append(
                f"{name}: MPS {mps['vertices_per_s']:,.0f} vertices/s (sampling + meshing) vs "
                f"CGAL {cg['vertices_per_s']:,.0f} ({ratio:.1f}x); Q1 min MPS "
                f"{mps['q1_min']:.3f} vs CGAL {cg['q1_min']:.3f}; CGAL radius bound "
                f"{cg['radius_bound']:.4g} (normalised) for {cg['vertices']:,} vertices"
            )
    met = [
        f"Q1 min {mps['q1_min']:.3f} (target {TARGETS['q1_min']})",
        f"Q1 avg {mps['q1_avg']:.3f} ({TARGETS['q1_avg']})",
        f"v567 {mps['v567']:.1f} % ({TARGETS['v567']})",
        f"meshing {mps['vertices'] / mps['meshing_s']:,.0f} vertices/s ({TARGETS['meshing']:,.0f})",
    ]
    notes.append(f"{name}: MPS " + "; ".join(met))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="headsq and the meshes at 128")
    p.add_argument("--inputs", nargs="+", choices=(*CT, *MESHES), default=None)
    p.add_argument("--res", type=int, default=None, help="SDF cells on the longest side")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeat", type=int, default=2, help="MPS/AMPS runs, the fastest reported")
    p.add_argument("--samples", type=int, default=200_000, help="distance sample points")
    p.add_argument("--max-reference", type=int, default=16_000_000)
    p.add_argument("--no-cgal", dest="cgal", action="store_false")
    p.add_argument("--no-adaptive", dest="adaptive", action="store_false")
    p.add_argument("--no-refine", dest="refine", action="store_false", help="skip MPS+refine")
    p.add_argument("--cgal-tries", type=int, default=4)
    p.add_argument("--cgal-timeout", type=float, default=600.0)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    if args.inputs is None:
        args.inputs = QUICK_INPUTS if args.quick else DEFAULT_INPUTS
    if args.res is None:
        args.res = 128 if args.quick else 512
    if args.cgal:
        try:
            import CGAL.CGAL_Surface_mesher  # noqa: F401
        except ImportError:
            print("cgal is not installed (pip install cgal): CGAL rows skipped")
            args.cgal = False
    info = machine()
    print(f"machine: {info['cpu_count']} CPUs ({info['cpus_usable']} usable), {info['cpu_model']}")
    print(
        f"python {info['python']}, jax {info['jax']} ({info['backend']}); {datetime.date.today()}"
    )
    print(f"r = {RADIUS} (normalised), AMPS lam = {LAM}, grade {GRADE}; SDF at {args.res}")
    rows, notes = [], []
    for name in args.inputs:
        run_input(name, args, rows, notes)
    md = markdown(rows)
    print("\n" + md + "\n")
    for n in notes:
        print(n)
    args.out.mkdir(parents=True, exist_ok=True)
    header = (
        f"Table 2 ({datetime.date.today()}; {info['cpu_count']} CPUs, {info['cpu_model']}; "
        f"r = {RADIUS}, SDF at {args.res})\n\n"
    )
    with atomic_open(args.out / "table2.md", "w") as f:
        f.write(header + md + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    with atomic_open(args.out / "table2.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_KEYS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {args.out / 'table2.md'} and {args.out / 'table2.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
