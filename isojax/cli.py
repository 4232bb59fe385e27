"""Command-line interface: ``isojax sample``, ``area``, ``poisson-disk``, ``mesh``, ``quality``,
``examples``.

::

    isojax sample VOLUME [--level C] -n N [--seed S] [--density EXPR]
                  [--mode iid|stratified] [--weights continuous|step]
                  [--regions bbox|tiles|face] [--spacing SX SY SZ] [--inside auto|below|above]
                  [--space ras|lps] -o OUT.(npz|ply|xyz|vtp) [--quiet]
    isojax area   VOLUME [--level C] [-n N] [--seed S] [--spacing SX SY SZ]
    isojax poisson-disk VOLUME [--level C] (-r R | --count N) [--adaptive] [--lam L]
                  [--seed S] [--spacing SX SY SZ] [--space ras|lps]
                  -o OUT.(npz|ply|xyz|vtp) [--quiet]
    isojax mesh   VOLUME [--level C] -r R [--adaptive [--lam L] [--grade G]] [--close]
                  [--min-size N] [--refine] [--no-repair] [--no-exact]
                  [--inside auto|below|above] [--seed S] [--spacing SX SY SZ] [--space ras|lps]
                  -o OUT.(ply|obj|stl|off|vtk|vtp|vtu|msh|inp) [--quiet]
    isojax quality MESH [--reference VOLUME [--level C] [--refine K]] [--json] [-o OUT.json]
    isojax info   VOLUME [--level C] [--series UID] [--spacing SX SY SZ]
    isojax examples

``VOLUME`` is any file :func:`isojax.load` reads or the name of a built-in
example (then ``--level`` defaults to the example's isovalue). ``-r R`` is in the
normalised unit (the loaded volume's longest box edge = 1, also with
``--close``), ``-r 2mm`` in world units; a radius that would give fewer than 20
samples is refused with a suggestion. Outputs are in the scan's coordinates (RAS
for NIfTI, LPS for DICOM, an NRRD's ``space``), or ``--space``'s, and tagged
``SPACE=RAS``/``LPS`` for 3D Slicer where the format allows (:mod:`isojax._formats`).
User errors are reported as ``isojax: error: <message>`` on stderr with exit code 2.

Every output is written to a temporary file in the output's folder and renamed
onto its name when complete: a failed or killed run leaves the previous file, if
any, as it was, never a partial one.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from ._atomic import atomic_open
from ._clitools import Progress, describe, output_space, parse_radius, to_space, world_radius
from ._formats import write_mesh, write_ply, write_vtp

__all__ = ["main"]

PROG = "isojax"
OUTPUT_FORMATS = (".npz", ".ply", ".xyz", ".vtp")
MESH_FORMATS = (".ply", ".obj", ".stl", ".off", ".vtp", ".vtk", ".vtu", ".msh", ".inp")
MESH_GRADE = 0.15
PROGRESS_MIN_POINTS = 1_000_000
DEFAULT_AREA_N = 1_000_000


class CLIError(Exception):
    """A user error detected by the CLI itself (reported like library ValueErrors)."""


# --------------------------------------------------------------------------- parsing


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors use the CLI's message format."""

    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(2, f"{PROG}: error: {message}\n")


def _count(text: str) -> int:
    """An integer count; also accepts 1e6 and 1_000_000."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and x == int(x)):
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    return int(x)


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Unbiased sampling and Monte Carlo integration on isosurfaces of "
        "trilinearly interpolated 3-D volumes.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    def add_spacing_arg(p, text):
        p.add_argument(
            "--spacing", type=float, nargs=3, default=None, metavar=("SX", "SY", "SZ"), help=text
        )

    def add_volume_args(p):
        p.add_argument(
            "volume",
            metavar="VOLUME",
            help="a volume file (.npy .npz .nrrd .nhdr .nii .nii.gz .tif .tiff .dcm, or a "
            "directory of TIFF slices or DICOM files) or the name of a built-in example (see "
            "'isojax examples')",
        )
        p.add_argument(
            "--series",
            default=None,
            metavar="UID",
            help="DICOM: the SeriesInstanceUID to read from a folder with several series",
        )
        p.add_argument(
            "--level",
            type=float,
            default=None,
            metavar="C",
            help="isovalue (required for files; defaults to the example's level)",
        )
        add_spacing_arg(p, "voxel size along x, y, z (replaces the file's spacing)")
        p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")

    def add_inside_arg(p):
        p.add_argument(
            "--inside",
            choices=("auto", "below", "above"),
            default="auto",
            help="which side of the level is the solid, for outward normals: 'below' "
            "(distance fields), 'above' (CT), or 'auto' (from the volume's border; default)",
        )

    def add_space_arg(p):
        p.add_argument(
            "--space",
            choices=("ras", "lps"),
            default=None,
            help="coordinate system of the output (x, y negated as needed); default: the "
            "scan's own, RAS for NIfTI, LPS for DICOM, the 'space' of an NRRD. Files that "
            "can say so (.vtk .vtp .stl .ply .obj) are tagged SPACE=RAS/LPS for 3D Slicer",
        )

    def add_adaptive_args(p):
        p.add_argument(
            "--adaptive",
            action="store_true",
            help="radii from the surface curvature, in [R, LAM * R] (isojax.curvature_radius)",
        )
        p.add_argument("--lam", type=float, default=8.0, metavar="LAM", help="max/min radius (8)")

    ps = sub.add_parser("sample", help="draw random points (with normals) on the isosurface")
    add_volume_args(ps)
    ps.add_argument("-n", type=_count, required=True, metavar="N", help="number of points")
    ps.add_argument(
        "--density",
        default=None,
        metavar="EXPR",
        help="sampling density in [0, 1] as a Python expression in the world coordinates "
        "x, y, z, with jnp (jax.numpy) and pi, e.g. '0.5 + 0.5 * jnp.tanh(z)'",
    )
    ps.add_argument("--mode", choices=("iid", "stratified"), default="iid")
    ps.add_argument("--weights", choices=("continuous", "step"), default="continuous")
    ps.add_argument(
        "--regions",
        choices=("tiles", "bbox", "face"),
        default=None,
        help="proposal regions (default: the library's, the fastest)",
    )
    ps.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT",
        help="output file: .npz (points, normals, level), .ply (binary point cloud with "
        "normals), .xyz (text 'x y z nx ny nz') or .vtp (VTK points, Normals)",
    )
    add_inside_arg(ps)
    add_space_arg(ps)
    ps.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    ps.set_defaults(func=_cmd_sample)

    pa = sub.add_parser("area", help="estimate the isosurface's area")
    add_volume_args(pa)
    pa.add_argument(
        "-n",
        type=_count,
        default=DEFAULT_AREA_N,
        metavar="N",
        help=f"number of proposals (default {DEFAULT_AREA_N:_})",
    )
    pa.set_defaults(func=_cmd_area)

    pp = sub.add_parser(
        "poisson-disk", help="maximal Poisson-disk sampling (uniform or curvature-adaptive)"
    )
    add_volume_args(pp)
    size = pp.add_mutually_exclusive_group(required=True)
    size.add_argument(
        "-r",
        "--radius",
        type=parse_radius,
        metavar="R",
        help="disk radius: a number in the normalised unit (the volume's longest box edge = "
        "1), or with 'mm' in world units (e.g. -r 2mm)",
    )
    size.add_argument(
        "--count", type=_count, metavar="N", help="search the radius that gives N points (1 %%)"
    )
    add_adaptive_args(pp)
    pp.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT",
        help="output file: .npz (points, radii, level, radius), .ply (binary, x y z radius) "
        ", .xyz (text 'x y z radius') or .vtp (VTK points, radius)",
    )
    add_space_arg(pp)
    pp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    pp.set_defaults(func=_cmd_poisson)

    pm = sub.add_parser(
        "mesh", help="Poisson-disk sampling then restricted-Delaunay meshing of the isosurface"
    )
    add_volume_args(pm)
    pm.add_argument(
        "-r",
        "--radius",
        type=parse_radius,
        required=True,
        metavar="R",
        help="disk radius: a number in the normalised unit (the loaded volume's longest box "
        "edge = 1, also with --close), or with 'mm' in world units (e.g. -r 2mm); edges come "
        "out in [R, 2R]",
    )
    add_adaptive_args(pm)
    pm.add_argument(
        "--grade",
        type=float,
        default=MESH_GRADE,
        metavar="G",
        help=f"with --adaptive: radius growth limit per unit length (default {MESH_GRADE}; "
        "keeps neighbouring disks alike, hence the angles large)",
    )
    pm.add_argument(
        "--close",
        action="store_true",
        help="pad the volume with one voxel of 'outside' so a surface cut by the volume's "
        "box closes there (otherwise the mesh has boundary edges along the box)",
    )
    add_inside_arg(pm)
    pm.add_argument(
        "--min-size",
        type=int,
        default=0,
        metavar="N",
        help="first remove islands and cavities of fewer than N voxels (isojax."
        "remove_small_parts); the mesh is then exact for the cleaned volume (default 0: none)",
    )
    pm.add_argument(
        "--refine",
        action="store_true",
        help="insert surface points where the topological ball property fails, toward "
        "marching cubes' topology (certifies smooth fields; not yet noisy CT)",
    )
    pm.add_argument(
        "--no-repair",
        dest="repair",
        action="store_false",
        help="the paper's plain restricted Delaunay mesh, without the default repair to a "
        "closed 2-manifold (moved Delaunay tetrahedra) of a closed surface",
    )
    pm.add_argument(
        "--no-exact", dest="exact", action="store_false",
        help="keep the repaired mesh if its topology is not marching cubes' (default: contract)",
    )  # fmt: skip
    pm.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT",
        help="output mesh: .ply .obj .stl .off .vtk .vtp, or through meshio .vtu .msh .inp",
    )
    add_space_arg(pm)
    pm.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    pm.set_defaults(func=_cmd_mesh)

    pq = sub.add_parser(
        "quality", help="mesh quality (the paper's Table 2 statistics), optionally distances"
    )
    pq.add_argument("mesh", metavar="MESH", help="a triangle mesh file (.ply .obj .stl .off ...)")
    pq.add_argument(
        "--reference",
        default=None,
        metavar="VOLUME",
        help="a volume (file or built-in example): report Hausdorff and RMS distances to a "
        "marching-cubes mesh of its isosurface at --level, refined --refine times",
    )
    pq.add_argument(
        "--level", type=float, default=None, metavar="C", help="isovalue of the reference"
    )
    add_spacing_arg(pq, "voxel size of the reference volume (replaces the file's spacing)")
    pq.add_argument(
        "--refine", type=int, default=4, metavar="K", help="reference refinement (default 4)"
    )
    pq.add_argument("--json", action="store_true", help="print the statistics as JSON")
    pq.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="OUT.json",
        help="also write the statistics as JSON to this file (complete or not at all)",
    )
    pq.set_defaults(func=_cmd_quality)

    pi = sub.add_parser(
        "info", help="a volume's geometry, value histogram, suggested levels and radii"
    )
    add_volume_args(pi)  # --level: the level for the radii (default: Otsu's)
    pi.set_defaults(func=_cmd_info)

    pe = sub.add_parser("examples", help="list the built-in example volumes")
    pe.set_defaults(func=_cmd_examples)
    return parser


# --------------------------------------------------------------------------- helpers


def _check_n(n: int, what: str = "-n") -> None:
    if n <= 0:
        raise CLIError(f"{what} must be a positive integer, got {n}")


def _check_seed(seed: int) -> None:
    if not 0 <= seed < 2**63:
        raise CLIError(f"--seed must be an integer in [0, 2**63), got {seed}")


def _is_example(name: str) -> bool:
    from . import examples

    return name in examples.EXAMPLES and not os.path.exists(name)


def _load_surface(args):
    """Load ``args.volume`` and build the isosurface at the requested or default level."""
    import isojax

    if args.level is None:
        if not _is_example(args.volume):
            raise CLIError(
                f"--level is required for volume files (only built-in examples have a default "
                f"level): {args.volume}"
            )
        level = isojax.examples.default_level(args.volume)
    else:
        level = args.level
    if not math.isfinite(level):
        raise CLIError(f"--level must be a finite number, got {level}")
    vol = isojax.load(args.volume, spacing=args.spacing, series=getattr(args, "series", None))
    if not isinstance(vol, isojax.Volume):  # a zarr store: chunked, possibly larger than memory
        raise CLIError(
            f"{args.volume} is a chunked (zarr) volume; the command line works on volumes in "
            "memory: use isojax.scale (sample, integrate, poisson_disk) from Python, see "
            "docs/scale.md"
        )
    surf = isojax.isosurface(vol, level)
    if surf.is_empty:
        lo, hi = vol.value_range()
        raise isojax.EmptySurfaceError(
            f"the isosurface F = {level:g} has no boundary cells: the level is outside the "
            f"volume's value range [{float(lo):g}, {float(hi):g}] (or the volume is constant)"
        )
    return vol, surf, level


def _compile_density(expr: str):
    """``lambda p: EXPR`` with ``x, y, z = p[0], p[1], p[2]`` and namespace {jnp, pi}."""
    import jax
    import jax.numpy as jnp

    try:
        ast.parse(expr, mode="eval")
    except SyntaxError as e:
        caret = " " * max(0, (e.offset or 1) - 1) + "^"
        raise CLIError(f"--density: invalid expression ({e.msg}):\n  {expr}\n  {caret}") from None
    namespace = {"__builtins__": {}, "jnp": jnp, "pi": math.pi}
    code = compile(f"lambda x, y, z: ({expr}\n)", "<--density>", "eval")
    fxyz = eval(code, namespace)  # restricted namespace; the user's own expression

    def density(p):
        return fxyz(p[0], p[1], p[2])

    # evaluate it once abstractly so that name errors etc. are reported clearly
    try:
        out = jax.eval_shape(density, jax.ShapeDtypeStruct((3,), jnp.float32))
    except Exception as e:  # any failure of the user's expression
        raise CLIError(f"--density {expr!r} cannot be evaluated: {type(e).__name__}: {e}") from None
    shape = getattr(out, "shape", None)
    if shape is None or tuple(shape) != ():
        raise CLIError(
            f"--density {expr!r} must give one number per point, got shape {shape} "
            "(use x, y, z, not p)"
        )
    return density


def _output_format(path: str, formats=OUTPUT_FORMATS, what: str = "output") -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in formats:
        raise CLIError(
            f"unknown {what} format {suffix or '(no suffix)'!r} of {path!r}: use one of "
            f"{', '.join(formats)}"
        )
    parent = Path(path).expanduser().parent
    if not parent.is_dir():
        raise CLIError(f"output directory does not exist: {str(parent)!r}")
    return suffix


def _write(path: str, fmt: str, points, normals, level: float, space=None) -> None:
    points = np.asarray(points, np.float32)
    normals = np.asarray(normals, np.float32)
    if fmt == ".npz":
        with atomic_open(path) as f:  # a file object: numpy appends nothing to the name
            np.savez(f, points=points, normals=normals, level=np.float64(level))
    elif fmt == ".ply":
        write_ply(path, points, normals, space=space)
    elif fmt == ".vtp":
        write_vtp(path, points, space=space, Normals=normals)
    else:
        with atomic_open(path) as f:
            np.savetxt(f, np.concatenate([points, normals], axis=1), fmt="%.7g")


# --------------------------------------------------------------------------- commands


def _cmd_sample(args) -> int:
    import jax

    import isojax

    fmt = _output_format(args.output)  # before any work
    _check_n(args.n)
    _check_seed(args.seed)
    density = _compile_density(args.density) if args.density is not None else None
    _, surf, level = _load_surface(args)
    space, factors = output_space(args.volume, args.space)
    key = jax.random.key(args.seed)

    progress = None
    if args.n >= PROGRESS_MIN_POINTS and not args.quiet:
        progress = Progress(args.n)
    t0 = time.perf_counter()
    try:
        options = {} if args.regions is None else {"regions": args.regions}
        points, normals, info = isojax.sample_with_normals(
            key,
            surf,
            args.n,
            density=density,
            mode=args.mode,
            weights=args.weights,
            progress=progress,
            inside=args.inside,
            **options,
        )
    finally:
        if progress is not None:
            progress.close()
    seconds = time.perf_counter() - t0

    _write(args.output, fmt, *to_space(factors, points, normals), level, space)
    count = int(points.shape[0])
    rate = count / seconds if seconds > 0 else float("inf")
    print(
        f"{count} points -> {args.output}: {info.proposals} proposals, "
        f"acceptance {100 * info.acceptance:.1f}%, out of cell "
        f"{100 * info.out_of_cell_fraction:.1f}%, rejected {100 * info.rejected_fraction:.1f}%, "
        f"{seconds:.3g} s, {rate:,.0f} points/s"
    )
    return 0


def _cmd_area(args) -> int:
    import jax

    import isojax

    _check_n(args.n)
    _check_seed(args.seed)
    _, surf, _ = _load_surface(args)
    est = isojax.integrate(jax.random.key(args.seed), surf, args.n)
    value, se = float(est.value), float(est.stderr)
    if not math.isfinite(value):
        raise CLIError("the area estimate is not finite (the isosurface table overflowed)")
    s2 = float(surf.scale) ** 2
    cells = int(surf.count())
    print(f"area = {value:.6g} ± {se:.2g} (world units^2)")
    print(f"boundary cells: {cells}")
    print(f"area = {value / s2:.6g} ± {se / s2:.2g} (normalised unit^2, scale = {surf.scale:g})")
    return 0


def _cmd_poisson(args) -> int:
    import jax

    import isojax

    fmt = _output_format(args.output)  # before any work
    _check_seed(args.seed)
    if args.count is not None:
        _check_n(args.count, "--count")
    vol, surf, level = _load_surface(args)
    space, factors = output_space(args.volume, args.space)
    key = jax.random.key(args.seed)
    adaptive = r_world = None
    if args.radius is not None:
        r_world = world_radius(args.radius, vol, surf)
    if args.adaptive:
        if args.radius is None:
            raise CLIError("--adaptive needs a base radius -r (not --count)")
        adaptive = isojax.curvature_radius(vol, surf, r_world / surf.scale, args.lam)
    pd, info = _poisson_disk(args, key, surf, r_world, adaptive, count=args.count)
    pd = dataclasses.replace(pd, points=to_space(factors, pd.points)[0])
    points = np.asarray(pd.points, np.float32)
    radii = np.asarray(pd.radii, np.float32)
    if fmt == ".npz":
        with atomic_open(args.output) as f:
            np.savez(
                f,
                points=pd.points,
                radii=pd.radii,
                level=np.float64(level),
                radius=np.float64(info.radius),
                radius_world=np.float64(pd.radius_world),
            )
    elif fmt == ".ply":
        write_ply(args.output, points, space=space, radius=radii)
    elif fmt == ".vtp":
        write_vtp(args.output, pd.points, space=space, radius=pd.radii)
    else:
        with atomic_open(args.output) as f:
            np.savetxt(f, np.concatenate([points, radii[:, None]], axis=1), fmt="%.9g")
    state = "maximal" if info.maximal else f"NOT maximal: {info.remaining} fragments left"
    print(
        f"{info.count} points -> {args.output} (r = {info.radius:.6g} normalised, "
        f"{info.radius * surf.scale:.6g} world; {state})"
    )
    print(
        f"darts {info.proposals}: out of cell {100 * info.out_of_cell_fraction:.2f}%, "
        f"rejected {100 * info.rejected_fraction:.2f}%, conflicts "
        f"{100 * info.conflict_fraction:.2f}%, accepted {100 * info.accepted_fraction:.2f}%; "
        f"{info.iterations} gap-filling iterations; {info.seconds:.3g} s, "
        f"{info.points_per_second:,.0f} points/s"
    )
    return 0


def _poisson_disk(args, key, surf, r_world, adaptive, count=None):
    """isojax.poisson_disk with the CLI's progress bar (closed on any exit)."""
    import isojax

    progress = None if args.quiet else Progress(count)
    try:
        return isojax.poisson_disk(
            key,
            surf,
            radius_world=r_world,
            count=count,
            adaptive=adaptive,
            lam=args.lam,
            progress=progress,
        )
    finally:
        if progress is not None:
            progress.close()


def _cmd_mesh(args) -> int:
    import jax

    import isojax

    _output_format(args.output, MESH_FORMATS, "mesh")  # before any work
    _check_seed(args.seed)
    vol, surf, level = _load_surface(args)
    space, factors = output_space(args.volume, args.space)
    inside = isojax.inside_of(vol, level) if args.inside == "auto" else args.inside
    r_world = world_radius(args.radius, vol, surf)  # of the loaded volume: --close keeps it
    if args.min_size < 0:
        raise CLIError(f"--min-size must be >= 0 voxels, got {args.min_size}")
    if args.min_size > 1:
        vol, removed = isojax.remove_small_parts(vol, level, args.min_size, inside=inside)
        print(
            f"removed {removed.islands} islands and {removed.cavities} cavities of fewer than "
            f"{args.min_size} voxels ({removed.voxels} voxels)"
        )
    if args.close:
        vol = isojax.close_surface(vol, level, inside=inside)
    if args.close or args.min_size > 1:
        surf = isojax.isosurface(vol, level)
    adaptive = None
    if args.adaptive:
        r = r_world / surf.scale
        adaptive = isojax.curvature_radius(vol, surf, r, args.lam, grade=args.grade)
    pd, info = _poisson_disk(args, jax.random.key(args.seed), surf, r_world, adaptive)
    if not args.quiet:
        print(f"meshing {len(pd)} samples ...", file=sys.stderr)
    mesh = isojax.restricted_delaunay(
        pd, surf, inside=inside, refine=args.refine, repair=args.repair, exact=args.exact
    )
    to_space(factors, mesh=mesh)
    write_mesh(args.output, mesh, space)  # complete or absent (isojax._atomic)
    md = mesh.metadata
    tq = isojax.triangle_quality(mesh.vertices, mesh.faces)
    print(
        f"{len(mesh.vertices)} vertices, {len(mesh.faces)} faces -> {args.output} "
        f"(r = {info.radius:.6g} normalised, {info.radius * surf.scale:.6g} world; "
        f"inside {inside})"
    )
    print(
        f"angles {tq['min_angle'].min():.2f}..{tq['max_angle'].max():.2f} deg, Q1 min "
        f"{tq['q1'].min():.3f}; Euler characteristic {md['euler']}; boundary edges "
        f"{md['boundary_edges']} ({md['box_boundary_edges']} on the volume's box), "
        f"non-manifold edges {md['non_manifold_edges']}"
    )
    if md.get("refine"):
        left = {k: v for k, v in md["violations_left"].items() if v}
        print(
            f"refinement: {md['inserted']} points inserted in {md['rounds']} rounds; "
            + ("certified (a closed manifold with marching cubes' topology, every sample used)"
               if md["certified"] else f"NOT certified, violations left: {left}")
        )  # fmt: skip
    contracted = md.get("method") == "contracted marching cubes"
    if contracted:
        ref, ok = md["reference"], "certified" if md["certified"] else "NOT certified"
        print(f"marching cubes (x{ref['refine']}, {ref['components']} components, Euler "
              f"{ref['euler']}) contracted onto the samples, {md['inserted']} of its vertices "
              f"kept; {ok}")  # fmt: skip
    print(f"sampling {info.seconds:.3g} s, meshing {md['seconds']:.3g} s")
    if not contracted and (md.get("moved_tetrahedra") or md.get("attached")):
        print(
            f"repaired to a closed 2-manifold: {md['moved_tetrahedra']} Delaunay tetrahedra "
            f"moved, {md['attached']} samples attached ({int(md['repaired'].sum())} faces)"
        )
    if md["isolated_vertices"]:
        k = md["isolated_vertices"]
        print(f"{k} sample{'s' * (k != 1)} in no triangle (blobs below r: --refine)")
    holes = md["boundary_edges"] - md["box_boundary_edges"] + md["non_manifold_edges"]
    if holes and not args.repair:
        print("not a closed manifold: without --no-repair it is repaired to one")
    if md["box_boundary_edges"] and not args.close:
        print("the surface is cut by the volume's box; --close closes it there")
    return 0


def _cmd_info(args) -> int:
    import jax

    import isojax

    _check_seed(args.seed)
    vol = isojax.load(args.volume, spacing=args.spacing, series=args.series)
    if not isinstance(vol, isojax.Volume):
        raise CLIError(f"{args.volume} is a chunked (zarr) volume; info reads volumes in memory")
    if args.level is not None and not math.isfinite(args.level):
        raise CLIError(f"--level must be a finite number, got {args.level}")
    level = args.level
    if level is None and _is_example(args.volume):
        level = isojax.examples.default_level(args.volume)
    space, _ = output_space(args.volume, None)
    print(describe(vol, str(args.volume), jax.random.key(args.seed), level=level, space=space))
    return 0


def _load_mesh(path: str):
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such mesh file: {path}")
    try:
        mesh = trimesh.load(str(p), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on unreadable input
        raise CLIError(
            f"{path} is not a readable triangle mesh ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise CLIError(f"{path} holds no triangles: not a triangle mesh")
    return mesh


def _cmd_quality(args) -> int:
    import json

    import isojax

    if args.reference is None and (args.level is not None or args.spacing is not None):
        raise CLIError("--level and --spacing describe the --reference volume: give it too")
    if args.output is not None:
        _output_format(args.output, (".json",), "statistics")
    mesh = _load_mesh(args.mesh)
    ref = None
    if args.reference is not None:
        _, surf, _ = _load_surface(
            argparse.Namespace(volume=args.reference, level=args.level, spacing=args.spacing)
        )
        ref = isojax.marching_cubes(surf, refine=args.refine)
    q = isojax.mesh_quality(mesh, reference=ref)
    if args.output is not None:
        with atomic_open(args.output, "w") as f:
            json.dump(q, f, indent=1)
    if args.json:
        print(json.dumps(q, indent=1))
        return 0
    print(f"{args.mesh}: {q['vertices']} vertices, {q['faces']} faces")
    print(
        f"Q1 min/avg {q['q1_min']:.4f}/{q['q1_avg']:.4f}  Q2 min/avg "
        f"{q['q2_min']:.4f}/{q['q2_avg']:.4f}"
    )
    print(
        f"angles {q['angle_min']:.2f}..{q['angle_max']:.2f} deg, "
        f"{q['pct_angle_below_30']:.2f} % of triangles with an angle < 30 deg, "
        f"valence 5-7: {q['v567']:.2f} %"
    )
    print(
        f"Euler characteristic {q['euler']}; boundary edges {q['boundary_edges']}, "
        f"non-manifold edges {q['non_manifold_edges']}, degenerate faces "
        f"{q['degenerate_faces']}"
    )
    if ref is not None:
        print(
            f"Hausdorff {q['hausdorff']:.4f} %, RMS {q['rms']:.4f} % of the diagonal "
            f"({q['diagonal']:.6g}), against marching cubes refined {args.refine}x "
            f"({len(ref.vertices)} vertices)"
        )
    return 0


def _cmd_examples(args) -> int:
    from . import examples

    width = max(len(name) for name in examples.EXAMPLES)
    for name in examples.EXAMPLES:
        print(f"{name:<{width}}  level {examples.default_level(name):g}")
    return 0


# --------------------------------------------------------------------------- entry point


def _enable_compilation_cache(command: str) -> None:
    """Keep compiled kernels between runs (most of a short run is JIT compilation), and
    start loading those the last ``command`` used (``_aot.prefetch``). ``ISOJAX_CACHE_DIR``
    sets the folder (default ``~/.cache/isojax/jax``); an empty value turns it off."""
    from . import _aot
    from ._cache import DEFAULT_CACHE_DIR, enable_compilation_cache

    path = os.environ.get("ISOJAX_CACHE_DIR", str(DEFAULT_CACHE_DIR))
    if path and enable_compilation_cache(path) is not None:
        _aot.prefetch(command)  # they load while this process imports


def main(argv=None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already reported by argparse
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    _enable_compilation_cache(args.func.__name__.removeprefix("_cmd_"))
    import isojax

    isojax.keep_freed_memory()  # our own process: trade resident memory for speed
    try:
        return args.func(args)
    except (CLIError, ValueError, TypeError, OSError, ImportError) as e:
        # ValueError covers isojax.EmptySurfaceError; OSError covers FileNotFoundError
        # and unwritable outputs; ImportError a missing extra (dicom, mesh), named
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
