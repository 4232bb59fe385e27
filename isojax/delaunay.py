"""Restricted Delaunay triangulation of Poisson-disk samples on the isosurface.

A triangle ``(a, b, c)`` of samples is *restricted Delaunay* iff its dual Voronoi
edge (the points nearer to ``a, b, c`` than to any other sample) meets the
surface. :func:`restricted_delaunay` finds these triangles without a global
tetrahedralisation (docs/design.md §7), so coplanar samples (planes) and nearly
cospherical ones (spheres) need no special care:

1. For a maximal sampling every surface point ``x`` has its nearest sample
   within ``r``. A restricted facet's crossing ``x`` is equidistant from its
   three vertices and nearer to them than to any other sample, so its
   circumradius is ``<= r`` and every other sample that could be nearer to ``x``
   lies within ``2 r`` of each vertex. Candidates are therefore triples of
   samples within ``2 r`` of each other, and only those neighbours matter.
2. On the line ``C + t n`` through the circumcentre ``C`` along the triangle's
   normal, each neighbour ``q`` is farther than the vertices on a half-line
   (``|x - q|^2 - |x - a|^2`` is linear in ``t``), so the dual Voronoi edge near
   the triangle is an interval, cut to ``|t| <= sqrt(r^2 - R^2)``.
3. The crossings of the trilinear surface with that interval are found exactly:
   along a segment the interpolant is a cubic in each voxel. Every crossing of
   the whole Voronoi edge lies in the interval (by 1.), so their number's parity
   is the whole edge's.
4. The facet is kept iff that number is odd: iff the edge's two ends, the
   circumcentres of the facet's two Delaunay tetrahedra, lie on opposite sides.
   The mesh is therefore the boundary of the union of the Delaunay tetrahedra
   whose circumcentre is inside (as in CGAL's Mesh_3): closed and consistently
   oriented by construction, whatever the sample. Where the topological ball
   property holds every crossed edge is crossed once, and this is the restricted
   Delaunay triangulation; elsewhere (a Voronoi edge through a sheet or tube
   thinner than ``r``) a facet crossed twice would make a hole or a non-manifold
   edge, and is left out instead (``Facets.even_faces``, for refinement).

Because some crossing is within ``r`` of the vertices and samples are ``>= r``
apart, every kept triangle has circumradius ``R <= r`` and edges ``>= r``: its
angles lie in ``[30°, 120°]`` and its edges in ``[r, 2r]`` (docs/design.md §7). Each
facet is oriented so that its normal points out of the ``inside`` region at its
first crossing (for an odd count, the side its far end is on). Where the surface
has no feature size at the scale of ``r`` (features thinner than about ``r``; in
noisy CT also near-pinches at saddles close to the level and sharp creases across
voxel faces) inside tetrahedra can touch along an edge or at a vertex, and a
sample's cell can hold no Voronoi vertex of the other side (the sample is then
in no triangle); these are counted in ``mesh.metadata``, not hidden. By default
(``repair=True``) a closed surface's mesh is then made a closed 2-manifold by moving
Delaunay tetrahedra across it, and such samples are attached (:mod:`isojax._manifold`);
``refine=True`` also inserts surface points toward the surface's topology
(:mod:`isojax._refine`).

Adaptive samplings use a per-sample reach ``rho_a`` in place of ``r`` (:func:`_reach`):
a bound on every surface Delaunay ball through ``a``, from the disks that can cover its
centre (a larger one from farther away, or the field larger there) and from the
distance of each cell's points to their nearest sample. (The largest radius within
``2 r_a`` alone missed facets, and AMPS meshes had holes.)
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from . import _facetmerge, _frame, _manifold, _repair
from . import _kernels as K
from . import _refine as _R
from ._contract import components, contract, prepare
from ._kdpack import flatten
from ._rdt import facets as _facets
from ._validate import check_inside, check_surface, ram_bytes
from .poisson import PoissonDisk, _host_cells
from .surface import Isosurface, border_inside
from .volume import Volume

__all__ = ["restricted_delaunay", "close_surface", "inside_of"]

_CAP = 12  # facets per sample written before a retry with more room
_CHUNK = 1 << 17  # samples per kernel call (bounds the output buffers)
_TIE = 1e-10  # relative tolerance that declares four samples cocircular
_K_NEAR = 6  # samples per cell queried at once for the adaptive reach
_REACH = 1.0 + 1e-6  # margin on r: the covering test leaves distances <= r (1 - 1e-9)
_ON_SURFACE = 1e-3  # |F - c| allowed for a sample, relative to its cell's value range
_INSIDE = ("below", "above")
_BUDGET = 4  # refinement inserts at most this many points per sample by default ...
_MIN_BUDGET = 100_000  # ... or this many, whichever is more
_PER_SAMPLE = 2  # marching cubes vertices per sample the default mesh refines to (docs §7)
_MC_REFINE = 3  # the default mesh's marching cubes: at most this many fine cells per voxel edge,
_MC_RETRY = 6  # ... or this many, where it has too few vertices and a sample is in no triangle
# the default mesh repairs the plain one only where at most this many samples (or this share
# of them) have restricted triangles that are not one disk, or none: beyond that the repaired
# mesh has never had the surface's topology (docs/design.md §7), and the Delaunay
# tetrahedralisation it needs was a quarter of headsq's time
_REPAIR_MIN = 32
_REPAIR_RATE = 1e-3


def _sign(inside: str) -> float:
    if inside not in _INSIDE:
        raise ValueError(
            f"inside must be 'below' (F < level is inside, e.g. signed distances) or "
            f"'above' (F > level is inside, e.g. bone in CT), got {inside!r}"
        )
    return 1.0 if inside == "below" else -1.0


class _Cells:
    """Lookup from integer voxel index to the corner values of a boundary cell."""

    def __init__(self, surf: Isosurface):
        valid = K.to_numpy(surf.valid).astype(bool)
        org = K.to_numpy(surf.origin)[valid].astype(np.float64)
        size = K.to_numpy(surf.size)[valid].astype(np.float64)
        if not np.all(size == size[0]):
            raise ValueError("restricted_delaunay needs cells of one size (one volume's voxels)")
        self.h = size[0].copy()
        self.org0 = org.min(axis=0)
        ijk = np.rint((org - self.org0) / self.h).astype(np.int64)
        self.dims = ijk.max(axis=0) + 1
        keys = ijk[:, 0] + self.dims[0] * (ijk[:, 1] + self.dims[1] * ijk[:, 2])
        order = np.argsort(keys)
        self.keys = keys[order]
        corners = K.to_numpy(surf.corners)[valid][order].astype(np.float64)
        self.level = float(K.to_numpy(surf.level))
        self.vals = corners - self.level
        self.hi = self.org0 + self.dims * self.h

    def residual(self, pts: np.ndarray) -> np.ndarray:
        """``|F(p) - c|`` relative to the cell's value range; inf outside boundary cells."""
        val, spread = self.value(pts)
        return np.abs(val) / np.maximum(spread, 1e-300)

    def value(self, pts: np.ndarray):
        """``F(p) - c`` and the cell's value range; NaN and inf outside boundary cells."""
        g = (pts - self.org0) / self.h
        ijk = np.clip(np.floor(g).astype(np.int64), 0, self.dims - 1)
        keys = ijk[:, 0] + self.dims[0] * (ijk[:, 1] + self.dims[1] * ijk[:, 2])
        at = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        found = self.keys[at] == keys
        t = np.clip(g - ijk, 0.0, 1.0)
        f = self.vals[at]
        x, y, z = t[:, 0], t[:, 1], t[:, 2]
        fx = [f[:, i] * (1 - x) + f[:, i + 1] * x for i in (0, 2, 4, 6)]
        fy = [fx[0] * (1 - y) + fx[1] * y, fx[2] * (1 - y) + fx[3] * y]
        val = fy[0] * (1 - z) + fy[1] * z
        return np.where(found, val, np.nan), np.where(found, np.ptp(f, axis=1), np.inf)


def _neighbours(pts: np.ndarray, reach: np.ndarray, uniform: bool):
    """CSR lists of the samples within ``2 reach[a]`` of each sample ``a``."""
    n = pts.shape[0]
    tree = cKDTree(pts)
    if uniform:
        pairs = tree.query_pairs(2.0 * float(reach[0]), output_type="ndarray")
        src = np.concatenate([pairs[:, 0], pairs[:, 1]])
        dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
        order = np.argsort(src, kind="stable")
        counts = np.bincount(src, minlength=n)
        nbr = dst[order]
    else:
        lists = tree.query_ball_point(pts, 2.0 * reach, workers=-1)
        counts = np.fromiter((len(x) - 1 for x in lists), np.int64, n)
        nbr = np.fromiter((j for i, x in enumerate(lists) for j in x if j != i), np.int64)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    return ptr, nbr.astype(np.int64)


def _reach(pd: PoissonDisk, pts: np.ndarray, surf: Isosurface) -> tuple[np.ndarray, bool]:
    """Per-sample bound on the radius of a surface Delaunay ball with that sample on it.

    A facet's crossing ``x`` is at distance ``d`` from its vertices ``a`` and no sample is
    nearer. Two bounds hold, and ``rho_a`` is the smaller:

    - maximality under the adaptive rule gives a sample ``q`` with ``|x - q| <
      max(r(x), r(q))``: so ``d < r(q)`` with ``|a - q| < 2 r(q)``, or ``d < r(x)``,
      which is at most the field's largest corner value ``f_c`` on the cell ``c`` that
      holds ``x``;
    - ``d`` is at most ``u_c``, the farthest any point of ``c`` can be from its nearest
      sample (the distance from ``c``'s centre to it plus half ``c``'s diagonal).

    Since ``c`` lies within ``d`` of ``a``, ``rho_a`` is the larger of ``r(q)`` over the
    samples ``q`` within ``2 r(q)`` and ``b_c = min(f_c, u_c)`` over the cells within
    ``b_c``, capped by ``u_c`` over the cells within ``u_c`` (``pts``: the samples in
    the cells' frame).
    """
    radii = np.asarray(pd.radii, np.float64)
    if not pd.adaptive and np.all(radii == radii[0]):
        return np.full(radii.shape, radii[0] * _REACH), True
    tree = cKDTree(pts)
    rho = radii.copy()
    counts, flat = flatten(tree.query_ball_point(pts, 2.0 * radii, workers=-1))
    np.maximum.at(rho, flat, np.repeat(radii, counts))
    host = _host_cells(surf)  # the valid cells, as the sampler copied them
    centre, half = host.org + 0.5 * host.size, 0.5 * np.linalg.norm(host.size, axis=1)
    # per cell: its k nearest samples, and all samples within u_c + half its diagonal
    k = min(_K_NEAR, pts.shape[0])
    dist, near = tree.query(centre, k=k, workers=-1)
    dist, near = dist.reshape(-1, k), near.reshape(-1, k)
    far = dist[:, 0] + half  # u_c
    reach = far + half
    more = dist[:, -1] <= reach  # these may have more than k samples within reach
    hit = (dist <= reach[:, None]) & ~more[:, None]
    rows, col = np.nonzero(hit)
    cols = near[rows, col]
    if more.any():
        idx = np.flatnonzero(more)
        counts, flat = flatten(tree.query_ball_point(centre[idx], reach[idx], workers=-1))
        rows = np.concatenate([rows, np.repeat(idx, counts)])
        cols = np.concatenate([cols, flat])
    cap = np.zeros_like(rho)
    np.maximum.at(cap, cols, far[rows])
    if pd.field is not None:
        bound = np.minimum(pd.field[host.index].max(axis=1), far)
        d = np.linalg.norm(pts[cols] - centre[rows], axis=1)
        ok = d <= bound[rows] + half[rows]
        np.maximum.at(rho, cols[ok], bound[rows[ok]])
    return np.minimum(rho, cap) * _REACH, False


def restricted_delaunay(
    pd: PoissonDisk,
    surf: Isosurface,
    *,
    inside: str = "auto",
    refine: bool = False,
    repair: bool = True,
    exact: bool = True,
    max_points: int | None = None,
) -> trimesh.Trimesh:
    """Mesh Poisson-disk samples by the restricted Delaunay triangulation.

    Parameters
    ----------
    pd : PoissonDisk
        Samples of ``surf`` from :func:`isojax.poisson_disk` (maximal, so every
        surface point is within ``r`` of a sample).
    surf : Isosurface
        The surface the samples lie on; its trilinear interpolant decides which
        dual Voronoi edges cross it.
    inside : {"auto", "below", "above"}
        Which side is inside: ``"below"`` (``F < level``, signed distances) or
        ``"above"`` (``F > level``, e.g. bone in CT). Faces are oriented with
        outward normals (counter-clockwise seen from outside). ``"auto"``
        (default, as the CLI): :func:`inside_of`'s guess from the volume's
        border, stored by :func:`isojax.isosurface` as ``surf.inside``.
    refine : bool
        Off by default: insert exact surface points where the topological ball
        property fails (:mod:`isojax._refine`), and then where a triangle's angles
        drop below 26°; make non-manifold edges manifold by moving Delaunay
        tetrahedra across the mesh, and attach samples in no triangle by splitting
        a Delaunay face; repeat until no violation is left, the budget is spent or
        12 rounds bring no better mesh, keeping the best round. ``certified``
        means closed, manifold, oriented, every sample used and marching cubes'
        topology per component. It certifies most smooth fields; on CT scans
        (creases across voxel faces, pinches at saddles near the level, blobs
        below ``r``) it may not. ``False`` is the paper's plain construction
        (facets crossed an odd number of times: the same where the topological
        ball property holds, and closed and oriented everywhere).
    repair : bool
        On by default, for a closed surface (one the volume's box does not cut): make
        the mesh a closed 2-manifold with every sample in a triangle where it can, by
        moving Delaunay tetrahedra across it (:mod:`isojax._manifold`; guaranteed
        whenever the mesh is the boundary of a union of Delaunay tetrahedra, which the
        plain construction always is). The faces it makes are Delaunay but not
        restricted Delaunay (``metadata["repaired"]``), outside the angle theorem, and
        where the plain mesh was not a manifold the topology is the repair's: compare
        it with the surface's by ``refine``, whose ``certified`` judges the repaired
        mesh. ``refine=False, repair=False`` is the paper's plain construction.
    exact : bool
        On by default, for a closed surface and without ``refine``: the (repaired) mesh is
        compared with :func:`isojax.marching_cubes` of the surface, of its exact topology
        (docs/design.md §7). If it is not a closed manifold of that Euler characteristic
        and number of components, with every sample in a triangle, the samples are meshed
        instead by contracting the marching-cubes mesh onto them (:mod:`isojax._contract`:
        edge collapses under the link condition, each checked to keep the mesh embedded,
        then Delaunay flips): closed, embedded and of marching cubes' topology, whatever
        the sampling density. Its faces are not restricted Delaunay (``repaired`` is True
        for all) and its extra vertices are marching-cubes vertices (surface points).
        Where a component of marching cubes is nearest to no sample (a blob within ``r`` of
        another part, which a maximal sampling may leave without one: the CT scans), the
        restricted Delaunay mesh cannot have that topology and is not built; where more than
        32 samples and 0.1 % of them are in no disk of its triangles (``plain_defects``;
        0.5-1.5 % on CT scans), it is not repaired (the repaired mesh has never had the
        topology there).
    max_points : int, optional
        At most this many points are inserted (default ``max(100000, 4 n)``).

    Returns
    -------
    trimesh.Trimesh
        Vertices are ``pd.points`` in the same order (world units), faces the
        restricted Delaunay triangles. ``mesh.metadata`` holds ``samples``,
        ``faces``, ``boundary_edges`` (of which ``box_boundary_edges`` lie where
        the surface leaves the volume's box: not defects), ``non_manifold_edges``,
        ``isolated_vertices``, ``euler`` (V - E + F over used vertices),
        ``crossings`` ((F, 3) where each face's Voronoi edge first meets the surface; for
        a face made by a repair, its circumcentre), ``repaired`` ((F,) bool: made by a
        repair, so Delaunay but not restricted Delaunay, outside the angle theorem),
        ``radius`` (normalised) and ``seconds``. With ``refine``: ``inserted`` (points
        appended after ``pd.points``), ``violations`` (per kind, in the plain mesh),
        ``violations_left`` (in the returned mesh, the round with the fewest),
        ``inserted_by_kind`` (over all rounds), ``rounds``, ``removed``, ``attached``
        (samples attached by a face split), ``moved_tetrahedra`` (moved by the edge
        repair; the faces they make are Delaunay but not restricted Delaunay) and
        ``certified`` (no violation left). Refinement does not yet certify every input.
        With ``exact`` (closed surfaces): ``method`` (``"restricted Delaunay"`` or
        ``"contracted marching cubes"``), ``plain_defects`` (samples of the plain mesh in no
        disk of triangles, where it was built), ``reference`` (marching cubes' ``euler``,
        ``components``, ``refine`` and ``unembedded_tunnels``: cubes it could not make the
        interpolant's, usually 0), ``components``, and for a contracted mesh
        ``inserted`` (its extra vertices, after the samples), ``unplaced`` (samples in no
        triangle), ``embedded`` (no face crosses another, by an exact test of the whole
        mesh) and ``certified`` (closed, manifold, embedded, every vertex used, and the
        reference's topology, with no unembedded tunnel). Every edge that TetGen's facet
        merging may re-triangulate is then made locally Delaunay, by a flip that keeps the
        mesh embedded or else a split, and each triangle where it would merge a facet far from
        plane is split in three (:mod:`isojax._facetmerge`; the faces changed are
        ``repaired``): ``facet_splits`` counts the vertices this adds, after the others, and
        ``facet_flips_left`` what is left (0 on every input tried).

    >>> import jax, isojax
    >>> surf = isojax.isosurface(isojax.examples.sphere(32), 0.0)
    >>> pd, _ = isojax.poisson_disk(jax.random.key(0), surf, radius=0.1)
    >>> mesh = isojax.restricted_delaunay(pd, surf)
    >>> mesh.metadata["euler"], mesh.metadata["boundary_edges"]
    (2, 0)
    """
    t0 = time.perf_counter()
    if not isinstance(pd, PoissonDisk):
        raise TypeError(f"expected a PoissonDisk from isojax.poisson_disk, got {type(pd).__name__}")
    check_surface(surf)
    inside = check_inside(inside, surf)  # "auto" -> the side stored by isosurface()
    sign = _sign(inside)
    pts = _frame.from_world(_frame.of(surf), pd.points)  # scanner -> the cells' frame
    n = pts.shape[0]
    if n < 3:
        raise ValueError(f"need at least 3 samples to make a triangle, got {n}")
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ValueError("pd.points must be a finite (n, 3) array")
    if n * (_CAP * 48 + 1024) > ram_bytes() // 2:
        raise MemoryError(f"{n} samples need more memory than half of this machine's RAM")
    cells = _Cells(surf)
    res = cells.residual(pts)
    off = res > _ON_SURFACE
    if off.any():
        i = int(np.argmax(off))
        raise ValueError(
            f"{int(off.sum())} of {n} samples are not on this isosurface (first: sample {i} at "
            f"{pts[i].tolist()}); mesh a PoissonDisk made from the same surface"
        )
    rho, uniform = _reach(pd, pts, surf)
    sides = _R.open_sides(cells.keys, cells.vals, cells.dims)
    margin = float(rho.max()) + float(cells.h.max())

    def near_box(x):
        return _R.near_open_side(x, cells.org0, cells.hi, sides, margin)

    report = None
    manifold = repair and not sides.any()  # a closed surface
    exact = exact and manifold and not refine

    def finer(r=None):  # marching cubes (refinement r), its topology, prepared for contraction
        mc, ref, labels = _reference(surf, inside, n, r)
        return mc, ref, prepare(mc.vertices, mc.faces, pts, labels)

    mc, ref, prep = finer() if exact else (None, None, None)
    if exact and not _every_part_sampled(prep, mc.faces):
        # the restricted Delaunay mesh lacks a component: contract without trying it
        pts, faces, report = _contracted(pts, mc, ref, near_box, prep, finer)
    else:
        fc = _triangulate(pts, rho, uniform, cells, sign)
        defects = _defects(fc.faces, n) if exact else 0
        if defects > max(_REPAIR_MIN, _REPAIR_RATE * n):
            # this far from a manifold, the repair has never given the surface's topology
            # (docs/design.md §7): contract without it
            pts, faces, report = _contracted(pts, mc, ref, near_box, prep, finer)
            report["plain_defects"] = defects
        else:
            if refine:
                limit = _check_max_points(max_points, n)
                pts, fc, report = _refine_loop(
                    pts, rho, fc, cells, sign, near_box, surf, inside, limit, manifold
                )
            elif manifold:
                fc, moved, attached = _made_manifold(pts, fc)
                report = dict(moved_tetrahedra=moved, attached=attached)
            faces, xs = fc.faces, fc.crossings
            repaired = np.zeros(len(faces), bool) if fc.repaired is None else fc.repaired
            if exact:
                pts, faces, more = _exact(pts, faces, mc, ref, near_box, prep, finer)
                report.update(more, plain_defects=defects)
    if report is not None and report.get("method") == "contracted marching cubes":
        xs = pts[faces].mean(axis=1)
        repaired = np.ones(len(faces), bool)
    if exact:
        # leave TetGen's facet merging nothing to flip (it flips into repeated edges and
        # crossings) and no warped facet to refine: each edge it may re-triangulate made locally
        # Delaunay, by a flip or a split, and the triangles at its sharp corners split in three
        m = len(pts)
        pts, faces, parent, same, left = _facetmerge.guard(pts, faces)
        xs = np.where(same[:, None], xs[parent], pts[faces].mean(axis=1))
        repaired = repaired[parent] | ~same
        report.update(facet_splits=len(pts) - m, facet_flips_left=left)

    mesh = trimesh.Trimesh(vertices=pts, faces=faces, process=False)
    mesh.metadata.update(_topology(faces, pts.shape[0], pts, near_box))
    mesh.metadata.update(
        crossings=xs,
        repaired=repaired,
        radius=float(pd.radius),
        seconds=time.perf_counter() - t0,
    )
    if report is not None:
        mesh.metadata.update(report)
    frame = _frame.of(surf)
    if frame is None:
        return mesh
    # scanner coordinates: the samples exactly as given, inserted points mapped
    world = np.concatenate([pd.points, _frame.to_world(frame, pts[n:], np.float64)])
    return _frame.mesh_to_world(frame, mesh, vertices=world)


def _reference(surf, inside, n, r=None):
    """(marching cubes, its topology, its components' labels): :func:`isojax.marching_cubes`
    of the surface in the samples' (cells') frame, ``r`` fine cells per voxel edge, or by
    default refined (at most ``_MC_REFINE``) until it has 2 vertices per sample, so that every
    sample finds a vertex of its own (a seed without one splits a face instead). The vertices
    grow as the square of the refinement, so the first try after the voxels' is the refinement
    that square predicts. (Where skimage decides a cube wrongly and no local fix corrects it,
    ``marching_cubes`` meshes that cube again finer: ``isojax._mc33.refine_cubes``.)"""
    from .quality import marching_cubes

    aligned = dataclasses.replace(surf, frame=None)
    search, r = r is None, r or 1
    mc = marching_cubes(aligned, refine=r, inside=inside)
    while search and r < _MC_REFINE and len(mc.vertices) < _PER_SAMPLE * n:
        guess = int(np.sqrt(_PER_SAMPLE * n / max(len(mc.vertices), 1)) * r) if r == 1 else 0
        r = min(_MC_REFINE, max(r + 1, guess))
        mc = marching_cubes(aligned, refine=r, inside=inside)
    f, nv = np.asarray(mc.faces, np.int64), len(mc.vertices)
    used = np.flatnonzero(np.bincount(f.ravel(), minlength=nv))
    ref = dict(euler=int(used.size - len(_edge_counts(f, nv)[0]) + len(f)), refine=r)
    ref["unembedded_tunnels"] = int(mc.metadata["unembedded_tunnels"])
    labels = components(f, nv)
    ref["components"] = int(np.unique(labels[1][used]).size)
    return mc, ref, labels


def _every_part_sampled(prep, faces) -> bool:
    """Every component of the marching-cubes mesh (``faces``; ``prep``: its
    :func:`isojax._contract.prepare` with the samples) holds the nearest vertex of some sample.
    Where one does not (a blob within ``r`` of another part, which no sample reached), the
    restricted Delaunay mesh, whose vertices are the samples, cannot have the surface's
    topology. (A sample nearest to another part's vertex only makes this say True: then the
    mesh is built and compared, as before.)"""
    hit = np.zeros(prep.ncomp, bool)
    hit[prep.comp[prep.cand[:, 0]]] = True
    used = np.bincount(np.asarray(faces).ravel(), minlength=prep.comp.size) > 0
    return bool(hit[prep.comp[used]].all())


def _exact(pts, faces, mc, ref, near_box, prep, finer):
    """(points, faces, report): the restricted Delaunay mesh if it has the topology of the
    surface's marching-cubes mesh ``mc`` (:func:`_reference`), else that mesh contracted
    onto the samples (module ``_contract``)."""
    from .quality import _components

    n = pts.shape[0]
    top = _topology(faces, n, pts, near_box)
    comps = _components(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), n, np.unique(faces))
    if (top["boundary_edges"] == 0 and top["non_manifold_edges"] == 0
            and top["isolated_vertices"] == 0 and top["euler"] == ref["euler"]
            and comps == ref["components"]):  # fmt: skip
        return pts, faces, dict(
            method="restricted Delaunay", reference=ref, components=comps, inserted=0,
            embedded=True, certified=ref["unembedded_tunnels"] == 0,
        )  # fmt: skip
    return _contracted(pts, mc, ref, near_box, prep, finer)


def _contracted(pts, mc, ref, near_box, prep, finer):
    """(points, faces, report): ``mc`` contracted onto the samples ``pts`` (``prep``:
    :func:`isojax._contract.prepare` of both). Where a sample is left in no triangle and
    ``mc`` has fewer than 2 vertices per sample (samples below a third of a voxel apart),
    marching cubes one step finer, ``finer(r)``, is contracted instead, up to ``_MC_RETRY``
    fine cells per voxel edge."""
    from .quality import _components

    n = pts.shape[0]
    v, f, info = contract(mc.vertices, mc.faces, pts, prepared=prep)
    while info["unplaced"] and ref["refine"] < _MC_RETRY and len(mc.vertices) < _PER_SAMPLE * n:
        mc, ref, prep = finer(ref["refine"] + 1)
        v, f, info = contract(mc.vertices, mc.faces, pts, prepared=prep)
    top = _topology(f, len(v), v, near_box)
    comps = _components(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), len(v), np.unique(f))
    certified = bool(
        info["embedded"] and info["unplaced"] == 0 and ref["unembedded_tunnels"] == 0
        and top["boundary_edges"] == 0 and top["isolated_vertices"] == 0
        and top["non_manifold_edges"] == 0 and top["euler"] == ref["euler"]
        and comps == ref["components"]
    )  # fmt: skip
    report = dict(
        method="contracted marching cubes", reference=ref, components=comps,
        inserted=len(v) - n, unplaced=info["unplaced"], embedded=info["embedded"],
        certified=certified,
    )  # fmt: skip
    return v, f, report


def _check_max_points(max_points, n: int) -> int:
    if max_points is None:
        return max(_MIN_BUDGET, _BUDGET * n)
    if isinstance(max_points, bool) or not isinstance(max_points, int | np.integer):
        raise TypeError(f"max_points must be an integer or None, got {max_points!r}")
    if max_points < 0:
        raise ValueError(f"max_points must be >= 0, got {max_points}")
    return int(max_points)


class Facets(NamedTuple):
    """Delaunay facets whose dual Voronoi edge meets the surface.

    ``faces`` (crossed an odd number of times: the mesh), their first ``crossings`` and
    the ``segments`` of their Voronoi edges within reach; ``even_faces`` and
    ``even_segments``: those crossed a positive even number of times (not in the mesh;
    refinement uses them to find thin tubes); ``repaired``: which faces a repair made
    (their "crossing" is their circumcentre, off the surface: never inserted).
    """

    faces: np.ndarray
    crossings: np.ndarray
    segments: np.ndarray
    even_faces: np.ndarray
    even_segments: np.ndarray
    repaired: np.ndarray | None = None  # per face: made by a repair (no surface ball)


def _triangulate(pts, rho, uniform, cells, sign) -> Facets:
    """Restricted Delaunay facets of ``pts`` with per-sample reach ``rho``."""
    n = pts.shape[0]
    order = np.lexsort((np.arange(n), -rho))  # rank: reach descending, then index
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    ptr0, nbr0 = _neighbours(pts, rho, uniform)
    counts = np.diff(ptr0)[order]
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    gather = np.repeat(ptr0[order] - ptr[:-1], counts) + np.arange(ptr[-1])
    nbr = rank[nbr0[gather]]
    pr, rr = pts[order], rho[order]

    faces, xs, segs, odd = [], [], [], []
    for a0 in range(0, n, _CHUNK):
        a1 = min(n, a0 + _CHUNK)
        cap = _CAP
        while True:
            out, cnt, x, sg, od = _facets(
                pr, rr, ptr, nbr, cells.keys, cells.vals, cells.org0, cells.h, cells.dims,
                sign, cap, _TIE, a0, a1,
            )  # fmt: skip
            if cnt.max(initial=0) <= cap:
                break
            cap = int(cnt.max())
        keep = out[:, :, 0] >= 0
        faces.append(out[keep])
        xs.append(x[keep])
        segs.append(sg[keep])
        odd.append(od[keep])
    faces = order[np.concatenate(faces)] if faces else np.zeros((0, 3), np.int64)
    xs = np.concatenate(xs) if xs else np.zeros((0, 3))
    segs = np.concatenate(segs) if segs else np.zeros((0, 6))
    odd = np.concatenate(odd) if odd else np.zeros(0, bool)
    return Facets(faces[odd], xs[odd], segs[odd], faces[~odd], segs[~odd])


def _refine_loop(pts, rho, fc, cells, sign, near_box, surf, inside, limit, manifold):
    """Insert surface points until the RDT has the topological ball property (``_refine``)."""
    from .quality import marching_cubes

    # probes in the cells' (aligned) frame, like the samples
    aligned = dataclasses.replace(surf, frame=None)
    probes = _R.Probes(
        marching_cubes(aligned, refine=1, inside=inside),
        fine=lambda: marching_cubes(aligned, refine=_R.FINE, inside=inside),
    )
    n0 = pts.shape[0]
    cap = np.full(n0, float(rho.max()))
    cap[:] = rho
    tol = 1e-7 * float(cells.h.min())
    found = None
    inserted = np.zeros(len(_R.KINDS) + 1, np.int64)
    rounds = 0
    banned = np.zeros((0, 3))
    best = None  # the round with the fewest violations: refinement never returns a worse mesh
    fc, moved, split = _repaired(pts, fc, cells, sign, float(rho.max()))
    while True:
        counts, cx, cd, ck = _R.analyse(pts, fc, cells, near_box, probes, _R.RATIO)
        if found is None:
            found = dict(counts)
        left = sum(counts[k] for k in _R.KINDS)
        score = (left, counts["quality"])  # topology first, then shape
        if best is None or score < best[0]:
            best = (score, counts, pts, fc, moved, split)
            best_round = rounds
        if (left == 0 and counts["quality"] == 0) or rounds >= _R._MAX_ROUNDS:
            break
        if rounds - best_round >= _R._PATIENCE:
            break  # no better round for a while: insertions chase a crease or a pinch
        # an inserted point left in no triangle is taken out again, for good
        used = np.zeros(pts.shape[0], bool)
        used[fc.faces.ravel()] = True
        drop = np.flatnonzero(~used[n0:]) + n0
        if drop.size:
            banned = np.concatenate([banned, pts[drop]])
        smallest = np.where(ck == _R.BLOB, 0.0, _R._MIN_SCALE * float(rho.min()))
        take = _R.select(pts, cx, cd, tol, banned, smallest)
        take = take[: max(0, limit - (pts.shape[0] - n0))]
        if take.size == 0 and drop.size == 0:
            break
        rounds += 1
        inserted += np.bincount(np.where(ck[take] == _R.BLOB, 4, ck[take]), minlength=inserted.size)
        keep = np.ones(pts.shape[0], bool)
        keep[drop] = False
        pts = np.concatenate([pts[keep], cx[take]])
        cap = np.concatenate([cap[keep], np.full(take.size, float(rho.max()))])
        fc = _triangulate(pts, _R.reach(pts, cap), False, cells, sign)
        fc, moved, split = _repaired(pts, fc, cells, sign, float(rho.max()))
    names = (*_R.KINDS, "quality")
    _, counts, pts, fc, moved, split = best
    if manifold:  # the best round made a closed 2-manifold, and judged again
        fc, m2, s2 = _made_manifold(pts, fc)
        if m2 or s2:
            moved, split = moved + m2, split + s2
            counts = _R.analyse(pts, fc, cells, near_box, probes, _R.RATIO)[0]
    left = {k: int(v) for k, v in counts.items()}
    return (
        pts,
        fc,
        dict(
            refine=True,
            inserted=int(pts.shape[0] - n0),
            inserted_by_kind={k: int(inserted[i]) for i, k in enumerate(names)},
            violations=found,
            violations_left=left,
            rounds=rounds,
            certified=all(left[k] == 0 for k in _R.KINDS),
            removed=int(banned.shape[0]),
            attached=int(split),
            moved_tetrahedra=int(moved),
            probe_components=probes.components,
        ),
    )


def _defects(faces: np.ndarray, n: int) -> int:
    """Samples whose triangles are not one disk (:func:`isojax._manifold._mesh_bad`) or
    that are in none."""
    faces = np.ascontiguousarray(faces, np.int64)
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    return int(np.count_nonzero(_manifold._mesh_bad(faces, n) | ~used))


def _made_manifold(pts, fc: Facets):
    """``fc`` made a closed 2-manifold (:func:`isojax._manifold.manifold_faces`), the
    tetrahedra moved and the samples attached; unchanged where the mesh is not the
    boundary of a union of Delaunay tetrahedra."""
    out = _manifold.manifold_faces(pts, fc.faces)
    if out is None:
        return fc, 0, 0
    faces, moved, attached = out
    if moved or attached:
        fc = _with_faces(fc, faces, pts)
    return fc, moved, attached


def _repaired(pts, fc: Facets, cells, sign, r: float):
    """Non-manifold edges made manifold, then samples in no triangle attached
    (:func:`isojax._repair.repair_edges`, :func:`isojax._repair.attach_isolated`)."""
    reach = _R.reach(pts, np.full(pts.shape[0], r))
    faces, moved = _repair.repair_edges(pts, fc.faces, cells, sign, reach)
    faces, split = _repair.attach_isolated(pts, faces, reach)
    if moved or split:
        fc = _with_faces(fc, faces, pts)
    return fc, moved, split


def _with_faces(fc: Facets, faces: np.ndarray, pts: np.ndarray) -> Facets:
    """``fc`` with the mesh's faces replaced; a new face (not a restricted Delaunay facet)
    gets its own circumcentre as its ball (refinement's shape test then judges its angles)
    and no Voronoi edge."""
    old = _manifold.find_rows(_first_smallest(fc.faces), _first_smallest(faces))
    is_new = old < 0
    xs = np.empty((faces.shape[0], 3))
    segs = np.empty((faces.shape[0], 6))
    xs[~is_new], segs[~is_new] = fc.crossings[old[~is_new]], fc.segments[old[~is_new]]
    cc = _repair._circumcentres(pts[faces[is_new]])
    xs[is_new] = cc
    segs[is_new] = np.concatenate([cc, cc], axis=1)
    repaired = is_new.copy()
    if fc.repaired is not None:  # a face made by an earlier repair stays one
        repaired[~is_new] = fc.repaired[old[~is_new]]
    return fc._replace(faces=faces, crossings=xs, segments=segs, repaired=repaired)


def _first_smallest(faces: np.ndarray) -> np.ndarray:
    """Each face rotated (same winding) to start at its smallest vertex index."""
    k = np.argmin(faces, axis=1)[:, None]
    return np.take_along_axis(faces, (k + np.arange(3)) % 3, axis=1)


def _edge_counts(faces: np.ndarray, n: int):
    """Each edge of ``faces`` once, as ``a * n + b`` (``a < b``), sorted, and the number of
    faces it is in (a sort: numpy's ``unique`` is 3 times slower on marching cubes' meshes)."""
    a, b = faces.ravel(), faces[:, [1, 2, 0]].ravel()
    code = np.sort(np.minimum(a, b) * n + np.maximum(a, b))
    start = np.flatnonzero(np.diff(code, prepend=code[:1] - 1))  # where each edge begins
    return code[start], np.diff(np.append(start, code.size))


def _topology(faces: np.ndarray, n: int, pts: np.ndarray, near_box) -> dict:
    code, mult = _edge_counts(np.asarray(faces, np.int64), n)
    boundary = np.stack([code[mult == 1] // n, code[mult == 1] % n], axis=1)
    mid = pts[boundary].mean(axis=1) if boundary.size else np.zeros((0, 3))
    # the surface ends on the volume's box: edges there are the surface's own boundary
    near = near_box(mid) if mid.size else np.zeros(0, bool)
    used = np.unique(faces)
    return dict(
        samples=int(n),
        faces=int(faces.shape[0]),
        boundary_edges=int(boundary.shape[0]),
        box_boundary_edges=int(np.sum(near)),
        non_manifold_edges=int(np.sum(mult > 2)),
        isolated_vertices=int(n - used.size),
        euler=int(used.size - code.size + faces.shape[0]),
    )


# ----------------------------------------------------------------------------- open surfaces


def inside_of(vol: Volume, level) -> str:
    """Guess which side of ``level`` is inside from the volume's border samples.

    Objects are usually surrounded by background: if most border samples are
    below the level (dark air around bright bone), the inside is ``"above"``.
    """
    if not isinstance(vol, Volume):
        raise TypeError(f"expected an isojax.Volume, got {type(vol).__name__}")
    return border_inside(vol.values, level)  # what isosurface() stores as surf.inside


def close_surface(vol: Volume, level, *, inside: str | None = None, width: int = 1) -> Volume:
    """The volume padded by ``width`` samples of "outside", so every level set closes.

    CT objects are often cut by the scan's box, where their isosurface ends;
    meshes of it then have boundary edges along the box. Padding with a value on
    the outside of ``level`` closes the surface there (as the CGAL mesher needs).
    World coordinates are kept (the origin moves out by ``width`` voxels), but
    the box grows, and with it the normalised unit.

    ``inside`` defaults to :func:`inside_of`.
    """
    if not isinstance(vol, Volume):
        raise TypeError(f"expected an isojax.Volume, got {type(vol).__name__}")
    if isinstance(width, bool) or not isinstance(width, int | np.integer) or width < 1:
        raise ValueError(f"width must be a positive integer, got {width!r}")
    c = float(level)
    if not np.isfinite(c):
        raise ValueError(f"level must be finite, got {level!r}")
    inside = inside_of(vol, c) if inside is None else inside
    sign = _sign(inside)
    lo, hi = vol.value_range()
    gap = max(hi - lo, abs(c), 1.0)
    outside = c + sign * gap  # "below" inside: outside is above the level
    values = np.asarray(vol.values)
    if np.issubdtype(values.dtype, np.integer):
        info = np.iinfo(values.dtype)
        if not info.min <= outside <= info.max:
            values = values.astype(np.float32)
        else:
            outside = np.floor(outside) if sign < 0 else np.ceil(outside)
    padded = np.pad(values, int(width), mode="constant", constant_values=outside)
    shift = vol._world(vol.origin - int(width) * vol.spacing)  # one voxel out, along its axes
    return Volume(padded, spacing=vol.spacing, origin=shift, direction=vol.direction)
