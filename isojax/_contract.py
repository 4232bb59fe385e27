"""An exact-topology mesh on the Poisson-disk samples: marching cubes contracted onto them.

Where the samples are too sparse for the topological ball property (creases across voxel
faces, near-pinches, blobs smaller than ``r``: every CT scan), the restricted Delaunay
triangulation of the samples is not homeomorphic to the surface. :func:`contract` meshes the
same samples with the surface's topology instead:

1. **The surface's own mesh.** :func:`isojax.marching_cubes` of the trilinear interpolant:
   closed, embedded, of the exact topology (:mod:`isojax._mc33`, but for the rare cube it
   cannot fix). Its vertices lie on the surface (the interpolant is linear along
   every grid line).
2. **Regions.** Each sample takes the nearest mesh vertex not taken by another (within its 8
   nearest), which moves onto the sample. A multi-source Dijkstra over the mesh's edges
   grows the samples' geodesic Voronoi regions: the mesh's analogue of the restricted
   Voronoi diagram. A component with no sample gets one at a vertex.
3. **Contraction.** Every other vertex is collapsed into its region's root along the
   Dijkstra tree, farthest first within its region, the regions (and, in step 2, the samples)
   taken in a sweep through space, so that consecutive collapses touch the same faces and
   grid cells; each collapse only if it passes the **link condition**
   (the two ends' common neighbours are the two opposite vertices, and the component keeps
   more than 4 vertices). A collapse with the link condition is a homeomorphism of the
   surface (Dey, Edelsbrunner, Guha and Nekhayev, "Topology preserving edge contraction",
   1999), so the result has the mesh's topology, whatever the sampling density. Each
   collapse (and each move in step 2) must also leave the mesh **embedded**: no changed
   triangle may cross another, turn over or fold over a neighbour (exact segment-triangle
   tests against every face whose box meets its own, from a grid of the faces' boxes). A
   vertex that cannot be collapsed is kept: an *extra*
   vertex, a surface point like the samples. On large meshes the regions are collapsed in
   slabs of space on all cores, every other slab at a time, so that no two touch the same
   face (:func:`_slab_pass`); the result does not depend on the number of cores.
4. **Flips.** An edge is flipped where that raises the smallest angle of its two triangles
   (Lawson's rule, which in the plane gives the Delaunay triangulation; each flip raises
   the sorted angle list, so flipping ends), the new pair is flat (normals within 30
   degrees; the old pair may fold, as a sliver's normal does) and turned as the old one,
   the new edge is not an edge already (flips keep the topology) and the embedding is
   kept. Then the extras are tried once more against every neighbour in their region, and
   flipped again.
   A seed left without a vertex splits the nearest face that takes it without a crossing
   (:func:`_split_in`), and the mesh is flipped once more.
5. **The certificate.** Every pair of faces whose boxes meet is tested
   (:func:`crossing_faces`); near a face that crosses another the mesh vertices are frozen
   and the contraction runs again.

The result is closed, oriented as the marching-cubes mesh, embedded and of its topology
(the exact one wherever :mod:`isojax._mc33` is: see docs/design.md §7). Its vertices are the
samples and the extras. It is not restricted Delaunay: the angle theorem does not hold, and
the angles are measured (docs/design.md §7).
"""

from __future__ import annotations

import heapq
from typing import NamedTuple

import numpy as np

from ._embed import _OVERLAP, _box, _dot, _normal, _pt, _sub, crossing_faces
from ._facegrid import _FOLD, _cells, _clear, _compact, _grid_add, _grid_drop, _new_grid, _room
from ._flip import _flips, _reflip, _vertex_faces
from ._jit import numba

_CANDIDATES = 8  # nearest mesh vertices tried as a sample's root
_SWEEP = 4.0  # block edge of the contraction's sweep, in grid cells (2 median edges each)
_PARALLEL_MIN = 20_000  # mesh vertices from which the collapses run in slabs (_slab_pass)
_SLAB = 16  # grid cells per slab of the parallel collapses
_SLAB_NODES = 12  # grid nodes a slab may add per vertex it collapses


# --------------------------------------------------------------------------- the stages


@numba.njit(cache=True)
def _adjacency(f, nv):
    deg = np.zeros(nv, np.int64)
    for i in range(f.shape[0]):
        for k in range(3):
            deg[f[i, k]] += 2
    ptr = np.zeros(nv + 1, np.int64)
    for a in range(nv):
        ptr[a + 1] = ptr[a] + deg[a]
    nbr = np.empty(ptr[-1], np.int64)
    fill = ptr[:-1].copy()
    for i in range(f.shape[0]):
        for k in range(3):
            a = f[i, k]
            nbr[fill[a]] = f[i, (k + 1) % 3]
            nbr[fill[a] + 1] = f[i, (k + 2) % 3]
            fill[a] += 2
    return ptr, nbr


@numba.njit(cache=True)
def _regions(P, ptr, nbr, roots):
    """Multi-source Dijkstra over the mesh's edges: (distance, region, parent) per vertex."""
    nv = P.shape[0]
    dist = np.full(nv, np.inf)
    lab = np.full(nv, -1, np.int64)
    par = np.full(nv, -1, np.int64)
    h = [(0.0, np.int64(0))]
    h.pop()
    for s in range(roots.shape[0]):
        r = roots[s]
        dist[r] = 0.0
        lab[r] = s
        h.append((0.0, r))
    heapq.heapify(h)
    done = np.zeros(nv, np.bool_)
    while len(h) > 0:
        d, a = heapq.heappop(h)
        if done[a]:
            continue
        done[a] = True
        for j in range(ptr[a], ptr[a + 1]):
            b = nbr[j]
            if done[b]:
                continue
            e = _sub(_pt(P, a), _pt(P, b))
            nd = d + np.sqrt(_dot(e, e))
            if nd < dist[b]:
                dist[b] = nd
                lab[b] = lab[a]
                par[b] = a
                heapq.heappush(h, (nd, b))
    return dist, lab, par


@numba.njit(cache=True)
def _ring(a, F, falive, vhead, vf, vn, stamp, sq):
    """The vertices of ``a``'s live faces (``a`` included), each once."""
    out = []
    j = vhead[a]
    while j >= 0:
        fi = vf[j]
        j = vn[j]
        if falive[fi]:
            for c in range(3):
                b = F[fi, c]
                if stamp[b] != sq:
                    stamp[b] = sq
                    out.append(b)
    return out


@numba.njit(cache=True)
def _faces_of(a, F, falive, vhead, vf, vn):
    """The live faces of vertex ``a``, in its list's order (an array)."""
    n = 0
    j = vhead[a]
    while j >= 0:
        n += falive[vf[j]]
        j = vn[j]
    out = np.empty(n, np.int64)
    n = 0
    j = vhead[a]
    while j >= 0:
        if falive[vf[j]]:
            out[n] = vf[j]
            n += 1
        j = vn[j]
    return out


@numba.njit(cache=True)
def _sweep_keys(x, lo, size):
    """Morton keys of the blocks of edge ``size`` (from ``lo``) holding the points ``x``."""
    out = np.empty(x.shape[0], np.int64)
    for q in range(x.shape[0]):
        i0 = max(0, int((x[q, 0] - lo[0]) / size))
        i1 = max(0, int((x[q, 1] - lo[1]) / size))
        i2 = max(0, int((x[q, 2] - lo[2]) / size))
        k = 0
        for bit in range(20):
            k |= (((i0 >> bit) & 1) << (3 * bit) | ((i1 >> bit) & 1) << (3 * bit + 1)
                  | ((i2 >> bit) & 1) << (3 * bit + 2))  # fmt: skip
        out[q] = k
    return out


@numba.njit(cache=True)
def _run(P, F, cand, seeds, comp, frozen, scale, lo, g, dims):
    """Steps 2-4 (module docstring) on the mesh (P, F), in place; see :func:`contract`.

    ``frozen`` vertices are not moved, collapsed, collapsed into nor flipped around.
    Returns (root per seed or -1, live vertices, live faces, flips, vertices tried in the
    parallel slabs of :func:`_slab_pass` over both phases).
    """
    nv = P.shape[0]
    nf = F.shape[0]
    falive = np.ones(nf, np.bool_)
    vhead, vtail, vf, vn = _vertex_faces(F, falive, nv)
    grid = _new_grid(F, P, lo, g, dims)
    seen = np.zeros(nf + 1, np.int64)

    # step 2: each sample moves its root vertex onto itself (the first candidate that can)
    ns = seeds.shape[0]
    root = np.full(ns, -1, np.int64)
    isroot = np.zeros(nv, np.bool_)
    for s in np.argsort(_sweep_keys(seeds, lo, _SWEEP * g), kind="mergesort"):
        for ci in range(cand.shape[1]):
            a = cand[s, ci]
            if isroot[a] or frozen[a]:
                continue
            fl = _faces_of(a, F, falive, vhead, vf, vn)
            new = np.empty((len(fl), 3), np.int64)
            for m in range(len(fl)):
                new[m] = F[fl[m]]
            old = P[a].copy()
            P[a] = seeds[s]
            good = _clear(new, fl, F, P, seen, scale, grid)
            if good:
                root[s] = a
                isroot[a] = True
                for fi in fl:
                    grid = _grid_add(fi, F, P, grid)
                break
            P[a] = old
    # a component with no root gets one at a vertex
    has = np.zeros(comp.max() + 1, np.bool_)
    for s in range(ns):
        if root[s] >= 0:
            has[comp[root[s]]] = True
    for a in range(nv):
        if not has[comp[a]]:
            has[comp[a]] = True
            isroot[a] = True
    ptr, nbr = _adjacency(F, nv)
    roots = np.flatnonzero(isroot)
    dist, lab, par = _regions(P, ptr, nbr, roots)
    # farthest first within a region, the regions in a sweep through space (Morton order of
    # their roots' blocks): consecutive collapses then touch the same faces and grid cells
    first = np.argsort(-dist, kind="mergesort")
    order = first[np.argsort(_sweep_keys(P[roots], lo, _SWEEP * g)[lab[first]], kind="mergesort")]
    ncomp = np.zeros(comp.max() + 1, np.int64)
    for a in range(nv):
        ncomp[comp[a]] += 1
    valive = np.ones(nv, np.bool_)

    # step 3, and the second try of step 4: collapses
    nflip = 0
    nslab = 0
    for phase in range(2):
        if phase == 1:
            nf_, grid = _flips(P, F, falive, frozen, vhead, vf, vn, seen, scale, grid)
            nflip += nf_
            vhead, vtail, vf, vn = _vertex_faces(F, falive, nv)
        todo = order
        if nv >= _PARALLEL_MIN:
            done = np.zeros(nv, np.bool_)
            for parity in range(2):
                grid = _slab_pass(parity, order, done, phase, P, F, falive, frozen, isroot,
                                  valive, par, lab, roots.shape[0], comp, ncomp, vhead, vtail,
                                  vf, vn, scale, grid)  # fmt: skip
            todo = order[~done[order]]
            nslab += nv - todo.shape[0]
        grid = _collapse(todo, phase, P, F, falive, frozen, isroot, valive, par, lab, comp,
                         ncomp, vhead, vtail, vf, vn, seen, scale, grid, -1)[1]  # fmt: skip
    nf_, grid = _flips(P, F, falive, frozen, vhead, vf, vn, seen, scale, grid)
    nflip += nf_
    return root, valive, falive, nflip, nslab


@numba.njit(cache=True)
def _collapse(todo, phase, P, F, falive, frozen, isroot, valive, par, lab, comp, ncomp, vhead,
              vtail, vf, vn, seen, scale, grid, node_end):  # fmt: skip
    """The collapses of the vertices ``todo``, in order: step 3's into the Dijkstra parent
    (``phase`` 0), or step 4's second try into every neighbour in the same region (1).

    ``node_end`` < 0: the grid's nodes grow as needed and are compacted now and then.
    Otherwise (a slab of :func:`_slab_pass`) they must stay below ``node_end``: the
    collapses stop before one that would pass it. Returns (vertices done, grid).
    """
    stamp = np.zeros(P.shape[0], np.int64)
    sq = 0
    for it in range(todo.shape[0]):
        if node_end < 0 and it % 65536 == 0:
            grid = _compact(grid)
        a = todo[it]
        if isroot[a] or not valive[a] or frozen[a] or ncomp[comp[a]] <= 4:
            continue
        # targets: the Dijkstra parent's representative; then (phase 1) every neighbour in
        # the same region (those of other regions too: 25-30 % fewer extras on the CT
        # scans, but TetGen's -pq then fails on the bunny and the pelvis; docs/design.md §7)
        sq += 1
        tl = []
        if phase == 0:
            t = par[a]
            while not valive[t]:
                t = par[t]
            tl.append(t)
        else:
            for b in _ring(a, F, falive, vhead, vf, vn, stamp, sq):
                if b != a and lab[b] == lab[a]:
                    tl.append(b)
        for t in tl:
            if frozen[t]:
                continue
            sq += 1
            _ring(t, F, falive, vhead, vf, vn, stamp, sq)  # stamps its vertices
            if stamp[a] != sq:
                continue  # not adjacent
            tmark = sq
            sq += 1
            fl = _faces_of(a, F, falive, vhead, vf, vn)
            common = 0
            nshared = 0
            for fi in fl:
                if F[fi, 0] == t or F[fi, 1] == t or F[fi, 2] == t:
                    nshared += 1
                for c in range(3):
                    b = F[fi, c]
                    if b != a and b != t and stamp[b] == tmark:
                        stamp[b] = sq
                        common += 1
            if common != 2 or nshared != 2:
                continue  # the link condition
            new = np.empty((len(fl) - 2, 3), np.int64)
            ok = True
            m = 0
            for fi in fl:
                if not (F[fi, 0] == t or F[fi, 1] == t or F[fi, 2] == t):
                    n0 = _normal(P, F[fi, 0], F[fi, 1], F[fi, 2])
                    for c in range(3):
                        new[m, c] = t if F[fi, c] == a else F[fi, c]
                    n1 = _normal(P, new[m, 0], new[m, 1], new[m, 2])
                    if _dot(n0, n1) <= 0.0:
                        ok = False  # the triangle would turn over
                    m += 1
            if not ok:
                continue
            if node_end >= 0:  # the grid nodes this collapse would add
                need = 0
                for m in range(new.shape[0]):
                    b = _box(P, new[m], 0.0)
                    i0, j0, k0, i1, j1, k1 = _cells(b, grid[0], grid[1], grid[2])
                    need += (i1 - i0 + 1) * (j1 - j0 + 1) * (k1 - k0 + 1)
                if grid[9][0] + need > node_end:
                    return it, grid
            if not _clear(new, fl, F, P, seen, scale, grid):
                continue
            for fi in fl:
                if F[fi, 0] == t or F[fi, 1] == t or F[fi, 2] == t:
                    falive[fi] = False
                    _grid_drop(fi, grid)
                else:
                    for c in range(3):
                        if F[fi, c] == a:
                            F[fi, c] = t
                    grid = _grid_add(fi, F, P, grid)
            vn[vtail[t]] = vhead[a]
            vtail[t] = vtail[a]
            valive[a] = False
            par[a] = t
            ncomp[comp[a]] -= 1
            break
    return todo.shape[0], grid


@numba.njit(cache=True)
def _slab_pass(parity, order, done, phase, P, F, falive, frozen, isroot, valive, par, lab,
               nreg, comp, ncomp, vhead, vtail, vf, vn, scale, grid):  # fmt: skip
    """:func:`_collapse` of the regions of every other slab of space, the slabs in parallel.

    Space is cut across its longest axis into slabs of ``_SLAB`` grid cells. A region belongs
    to the slab of its box's low end, its box being that of the live faces on its vertices.
    That box bounds every face its collapses make, remove or test
    (:func:`isojax._facegrid._clear`) until its neighbours' collapses change those faces;
    they are all in the same pass, so every face a slab's collapses touch lies within that
    slab and the next. A region whose box reaches further, or whose component has fewer than
    5 roots and other regions in other slabs (the link condition's count of the component's
    vertices), waits for the sequential pass.
    Slabs two apart then touch disjoint faces and grid cells: each gets its own stamps, its
    own marks and its own run of grid nodes. The result depends neither on the threads nor
    their timing. Marks the vertices done in ``done``; returns the grid.
    """
    lo, g, dims = grid[0], grid[1], grid[2]
    ax = np.argmax(dims)
    bmin = np.full(nreg, np.inf)
    bmax = np.full(nreg, -np.inf)
    for fi in range(F.shape[0]):
        if not falive[fi]:
            continue
        x0 = min(P[F[fi, 0], ax], P[F[fi, 1], ax], P[F[fi, 2], ax])
        x1 = max(P[F[fi, 0], ax], P[F[fi, 1], ax], P[F[fi, 2], ax])
        for c in range(3):
            r = lab[F[fi, c]]
            bmin[r] = min(bmin[r], x0)
            bmax[r] = max(bmax[r], x1)
    nslab = dims[ax] // _SLAB + 1
    half = _SLAB - 1
    slab = np.full(nreg, -1, np.int64)
    for r in range(nreg):
        if bmin[r] > bmax[r]:
            continue
        c0 = max(0, int(np.floor((bmin[r] - lo[ax]) / g)) - 1)
        c1 = int(np.floor((bmax[r] - lo[ax]) / g)) + 1
        s = c0 // _SLAB
        if c1 <= (s + 1) * _SLAB - 1 + half:
            slab[r] = s
    # a component with few roots: all its regions in one slab, or none in parallel
    ncomps = comp.max() + 1
    nroot = np.zeros(ncomps, np.int64)
    smin = np.full(ncomps, nslab, np.int64)
    smax = np.full(ncomps, -1, np.int64)
    rcomp = np.full(nreg, -1, np.int64)
    for a in range(P.shape[0]):
        if isroot[a]:
            nroot[comp[a]] += 1
        r = lab[a]
        if r >= 0 and rcomp[r] < 0:
            rcomp[r] = comp[a]
    for r in range(nreg):
        c = rcomp[r]
        if c < 0:
            continue
        s = slab[r] if slab[r] >= 0 else nslab  # an ineligible region splits its component
        smin[c] = min(smin[c], s)
        smax[c] = max(smax[c], s)
    for r in range(nreg):
        c = rcomp[r]
        if slab[r] >= 0 and nroot[c] < 5 and smin[c] != smax[c]:
            slab[r] = -1
    # the vertices of each slab of this parity, in order
    cnt = np.zeros(nslab + 1, np.int64)
    for a in order:
        s = slab[lab[a]] if lab[a] >= 0 else -1
        if s >= 0 and s % 2 == parity and not done[a]:
            cnt[s + 1] += 1
    ptr = np.cumsum(cnt)
    lists = np.empty(ptr[-1], np.int64)
    fill = ptr[:-1].copy()
    for a in order:
        s = slab[lab[a]] if lab[a] >= 0 else -1
        if s >= 0 and s % 2 == parity and not done[a]:
            lists[fill[s]] = a
            fill[s] += 1
    # a run of grid nodes per slab
    lo_, g_, dims_, head, nface, nnext, nver, fver, fbox, used = grid
    start = np.empty(nslab, np.int64)
    end = np.empty(nslab, np.int64)
    u = used[0]
    for s in range(nslab):
        start[s] = u
        u += _SLAB_NODES * (ptr[s + 1] - ptr[s]) + 1024
        end[s] = u
    nface, nnext, nver = _room(nface, nnext, nver, u)
    upto = _collapse_slabs(ptr, lists, start, end, phase, P, F, falive, frozen, isroot, valive,
                           par, lab, comp, ncomp, vhead, vtail, vf, vn, scale, head, nface,
                           nnext, nver, fver, fbox, lo_, g_, dims_)  # fmt: skip
    for s in range(nslab):
        for i in range(ptr[s], ptr[s] + upto[s]):
            done[lists[i]] = True
    # the component counts again (the slabs' decrements of a shared one may race)
    ncomp[:] = 0
    for a in range(P.shape[0]):
        if valive[a]:
            ncomp[comp[a]] += 1
    used[0] = u
    return lo_, g_, dims_, head, nface, nnext, nver, fver, fbox, used


@numba.njit(cache=True, parallel=True)
def _collapse_slabs(ptr, lists, start, end, phase, P, F, falive, frozen, isroot, valive, par,
                    lab, comp, ncomp, vhead, vtail, vf, vn, scale, head, nface, nnext, nver,
                    fver, fbox, lo, g, dims):  # fmt: skip
    """:func:`_collapse` of each slab's vertices ``lists[ptr[s]:ptr[s + 1]]``, the slabs in
    parallel, slab ``s`` adding grid nodes from ``start[s]`` below ``end[s]``. Returns the
    vertices each did."""
    nslab = ptr.shape[0] - 1
    upto = np.zeros(nslab, np.int64)
    for s in numba.prange(nslab):
        if ptr[s + 1] == ptr[s]:
            continue
        grid = (lo, g, dims, head, nface, nnext, nver, fver, fbox, np.array([start[s]]))
        seen = np.zeros(F.shape[0] + 1, np.int64)
        upto[s] = _collapse(lists[ptr[s]:ptr[s + 1]], phase, P, F, falive, frozen, isroot,
                            valive, par, lab, comp, ncomp, vhead, vtail, vf, vn, seen, scale,
                            grid, end[s])[0]  # fmt: skip
    return upto


class Prepared(NamedTuple):
    """A mesh's components and its vertices nearest to the seeds (:func:`prepare`)."""

    ncomp: int
    comp: np.ndarray  # (nv,) component of each vertex
    tree: object  # scipy.spatial.cKDTree of the vertices
    cand: np.ndarray  # (n, k) the k nearest vertices of each seed, nearest first


def components(faces, nv: int):
    """(count, label per vertex) of the connected components of a mesh's ``nv`` vertices
    (an unused vertex is a component of its own)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, np.int64)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    return connected_components(coo_matrix((np.ones(a.size), (a, b)), (nv, nv)), directed=False)


def prepare(vertices, faces, seeds, labels=None) -> Prepared:
    """The components of the mesh (``labels``: :func:`components`, where the caller has
    them) and the :data:`_CANDIDATES` vertices nearest to each seed, which :func:`contract`
    starts from."""
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, np.float64)
    nv = V.shape[0]
    ncomp, comp = components(faces, nv) if labels is None else labels
    k = min(_CANDIDATES, nv)
    tree = cKDTree(V)
    cand = tree.query(np.asarray(seeds, np.float64), k=k, workers=-1)[1].reshape(len(seeds), k)
    return Prepared(int(ncomp), comp.astype(np.int64), tree, cand.astype(np.int64))


def contract(
    vertices, faces, seeds, *, rounds: int = 8, prepared: Prepared | None = None
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Contract a closed, embedded, oriented mesh onto ``seeds`` (points on its surface).

    Parameters
    ----------
    vertices, faces : the mesh (marching cubes of the surface: module docstring).
    seeds : (n, 3) the samples, within about a mesh edge of the mesh.
    rounds : each move, collapse and flip is checked to keep the mesh embedded (module
        docstring), and the whole result is then tested. Where a face crosses another, the
        mesh vertices within twice its size are frozen (neither moved nor collapsed) and
        the contraction is run again, at most ``rounds`` times.
    prepared : :func:`prepare` of the same mesh and seeds, where the caller has it.

    Returns
    -------
    (vertices, faces, info): vertices are ``seeds`` in their order, then the extra vertices
    (mesh vertices kept); faces oriented as the input's. A seed that found no root of its own
    splits the nearest face that takes it without a crossing (a stellar subdivision: same
    topology); one that finds none is an isolated vertex. ``info``: ``extras``, ``unplaced``
    (seeds in no triangle), ``flips``, ``rounds``, ``frozen`` (mesh vertices frozen),
    ``components`` of the input, ``embedded`` (no face crosses another: the last test found
    none) and ``slab_share`` (the share of the last round's collapse tries made in parallel
    slabs of space, :func:`_slab_pass`; 0 below ``_PARALLEL_MIN`` mesh vertices).
    """
    V = np.array(vertices, np.float64)
    F0 = np.array(faces, np.int64)
    S = np.asarray(seeds, np.float64)
    nv = V.shape[0]
    ncomp, comp, tree, cand = prepare(V, F0, S) if prepared is None else prepared
    lo, g, dims = _grid_frame(V, F0)
    scale = float(np.linalg.norm(V.max(axis=0) - lo))
    frozen = np.zeros(nv, bool)
    for rnd in range(rounds + 1):
        P, F = V.copy(), F0.copy()
        root, valive, falive, flips, nslab = _run(P, F, cand, S, comp, frozen, scale, lo, g, dims)
        F = F[falive]
        root, P, F = _split_in(root, P, F, S, scale)
        if len(P) > nv:  # seeds split into faces: flip around them
            flips += _reflip(P, F, np.concatenate([frozen, np.zeros(len(P) - nv, bool)]),
                             scale, lo, g, dims)  # fmt: skip
        bad = crossing_faces(P, F)
        if not bad.any() or rnd == rounds:
            break
        # freeze the mesh vertices within twice each crossing face's size of it
        tri = P[F[bad]]
        centre = tri.mean(axis=1)
        size = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
        for idx in tree.query_ball_point(centre, 2.0 * size):
            frozen[idx] = True
    n = len(S)
    extras = np.flatnonzero(valive)
    extras = extras[~np.isin(extras, root)]
    index = np.full(P.shape[0], -1, np.int64)
    placed = root >= 0
    index[root[placed]] = np.flatnonzero(placed)
    index[extras] = n + np.arange(len(extras))
    out_v = np.concatenate([S, P[extras]])
    info = dict(
        extras=len(extras),
        unplaced=int(n - placed.sum()),
        flips=int(flips),
        rounds=rnd + 1,
        frozen=int(frozen.sum()),
        components=int(ncomp),
        embedded=not bad.any(),
        slab_share=nslab / (2 * nv),
    )
    return out_v, index[F], info


def _split_in(root, P, F, S, scale):
    """Each seed with no root splits one of the 128 faces nearest to it (by centroid), the
    nearest that crosses no face when split into three at the seed
    (:func:`isojax._facegrid._clear`): (roots, positions, faces)."""
    from scipy.spatial import cKDTree

    todo = np.flatnonzero(root < 0)
    if todo.size == 0 or len(F) == 0:
        return root, P, F
    base = len(P)
    P = np.concatenate([P, S[todo]])
    k = min(128, len(F))
    cand = cKDTree(P[F].mean(axis=1)).query(S[todo], k=k)[1].reshape(len(todo), k)
    out = np.empty((len(F) + 2 * len(todo), 3), np.int64)
    out[: len(F)] = F
    lo, g, dims = _grid_frame(P, F)
    # a fold as sharp as marching cubes' own fins (slabs thinner than a voxel) only where no
    # face takes the seed without: the certificate's limit, an overlap
    folds = np.array([_FOLD, _OVERLAP])
    got, m = _split_all(todo, cand, P, out, len(F), base, folds, scale, lo, g, dims)
    root = root.copy()
    root[todo[got]] = base + np.flatnonzero(got)
    return root, P, out[:m]


def _grid_frame(P, F):
    """(lo, cell, dims) of the face grid of a mesh: cells of two median edges, at most about
    1e7 of them."""
    lo = P.min(axis=0)
    ext = P.max(axis=0) - lo
    edge = float(np.median(np.linalg.norm(P[F[:, 0]] - P[F[:, 1]], axis=1)))
    g = max(2.0 * edge, float(np.cbrt(np.prod(ext) / 1e7)), 1e-300)
    return lo, g, (np.floor(ext / g) + 1).astype(np.int64)


@numba.njit(cache=True)
def _split_all(todo, cand, P, F, m, base, folds, scale, lo, g, dims):
    """:func:`_split_in`'s splits, in place: seed ``todo[i]`` is vertex ``base + i`` of ``P``
    and tries its candidate faces ``cand[i]`` with each fold limit of ``folds`` in turn;
    ``F`` has room for the new faces after its first ``m``. Returns (split per seed, faces)."""
    grid = _new_grid(F, P, lo, g, dims, m)
    seen = np.zeros(F.shape[0] + 1, np.int64)
    got = np.zeros(todo.shape[0], np.bool_)
    new = np.empty((3, 3), np.int64)
    old = np.empty(1, np.int64)
    for i in range(todo.shape[0]):
        v = base + i
        for fold in folds:
            for f in cand[i]:
                x, y, z = F[f, 0], F[f, 1], F[f, 2]
                new[0, 0], new[0, 1], new[0, 2] = x, y, v
                new[1, 0], new[1, 1], new[1, 2] = y, z, v
                new[2, 0], new[2, 1], new[2, 2] = z, x, v
                old[0] = f
                if _clear(new, old, F, P, seen, scale, grid, fold):
                    F[f] = new[0]
                    F[m] = new[1]
                    F[m + 1] = new[2]
                    for h in (f, m, m + 1):
                        grid = _grid_add(h, F, P, grid)
                    m += 2
                    got[i] = True
                    break
            if got[i]:
                break
    return got, m
