"""Split a level set into one level set per connected piece of its interior.

Where OpenVDB's ``segmentSDF`` (``tools/LevelSetUtil.h``) splits the *surface* (the
zero-crossing voxels, grouped by connectivity, each grown over the band along rising
``|phi|`` and copied), :func:`segment` splits the *interior*: the voxels with
``phi < 0`` (tiles included), 6-connected, as a solid modeller counts bodies. The two
agree whenever each body has one closed boundary; a hollow body (a shell with a cavity)
is one segment here and two surfaces (one of them inside out) in OpenVDB.

Each result is a complete level set of its piece alone: its band holds every voxel of
the input band within the half-width of *that piece's* surface, with the signed
distance to that surface. Where two pieces come closer than two half-widths, a band
voxel near both holds, in each grid, the distance to that grid's own piece (the input
held the distance to the nearer one; OpenVDB copies that value into both). Those
voxels are re-valued by Chopp's closest-point iteration on the input's trilinear field
(*Some improvements of the fast marching method*, SIAM J. Sci. Comput. 23(1), 2001),
started from the nearest sample of the piece's own surface (each interior voxel next
to it projected to ``x - phi(x) grad(phi)/|grad(phi)|``) so that it converges on that
piece: the distance to the piece's part of the input's zero set, as exact as that zero
set. Everywhere else the input's values are kept as they are (they already are the
distance to the piece's surface).

Pieces are ordered by size, largest first: by interior voxel count (ties by position),
and named ``<grid>_0``, ``<grid>_1``... (``surface_0``... for the default grid).

The interior is labelled leaf by leaf and the labels joined across leaf faces and
interior tiles (union-find over the block graph; Tarjan, JACM 22(2), 1975), in one
compiled pass (``levelset/_cpp_ops/ops.cpp``) that also counts each piece and bounds
it, so no dense array of the grid's box is ever built.
"""

from __future__ import annotations

import math

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet, block_keys
from distmap.levelset import _ops_native
from distmap.levelset._io import Outcome, history_metadata
from distmap.levelset._keys import unique

__all__ = ["Segments", "segment", "segment_operation"]

_E = np.eye(3, dtype=np.int64)
#: Closest-point iterations for the band voxels near two pieces (each moves at most
#: half a voxel; starting from a sample under a voxel away, a few suffice).
_CHOPP_ITERATIONS = 12
#: Points per closest-point batch (about 3 KB of temporaries a point: 180 MB).
_BATCH = 1 << 16


class Segments(tuple):
    """The level sets of :func:`segment`, largest first (a tuple of Grid), with
    ``interior_voxels`` (per piece) and ``revalued_voxels`` (band voxels near two
    pieces, whose values were recomputed)."""

    interior_voxels: tuple[int, ...]
    revalued_voxels: int


def _lookup(keys: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each query key in the sorted ``keys``, or -1."""
    if not keys.size:
        return np.full(query.shape, -1, np.int64)
    i = np.searchsorted(keys, query)
    i = np.minimum(i, keys.size - 1)
    return np.where(keys[i] == query, i, -1)


class _Tree:
    """Leaf lookups by 8^3 block origin."""

    def __init__(self, grid: Grid):
        self.leaf_keys = grid.search_tables()[0]

    def leaf(self, origins: np.ndarray) -> np.ndarray:
        return _lookup(self.leaf_keys, block_keys(origins >> 3))


def _interior_components(grid: Grid):
    """Pieces of the interior (the compiled pass, ``_ops_native.interior_components``).

    Returns (comp (N, 8, 8, 8) int32 with -1 outside, tile_comp (T,) int64 with -1 for
    exterior tiles, n, size (n,) int64 interior voxels per piece (tiles counted whole),
    (lo, hi) (n, 3) int64 inclusive index boxes, pairs (P,) int64: ``leaf * n + piece``
    of every leaf holding some of a piece's interior, sorted).
    """
    comp, tile_comp, n, size, lo, hi, pairs = _ops_native.interior_components(
        grid.search_tables()[0], grid.leaf_origins, grid.leaf_values.reshape(-1), grid.tile_origins,
        grid.tile_levels, grid.tile_values)
    return comp.reshape(grid.leaf_count, 8, 8, 8), tile_comp, int(n), size, (lo, hi), pairs


def _surface_samples(grid: Grid, origins: np.ndarray, values: np.ndarray, label: np.ndarray):
    """Closest points (world) of the interior voxels next to the surface, and their piece.

    ``label`` (n, 8, 8, 8) holds the piece of each voxel of the leaves at ``origins``
    (-1 outside). Returns ((M, 3) closest points, (M,) pieces).
    """
    from distmap.formats.grid import LEAF_OFFSETS

    n, x = np.nonzero(label.reshape(len(origins), 512) >= 0)
    ijk = origins[n] + LEAF_OFFSETS[x]
    near = np.zeros(len(ijk), bool)
    for axis in range(3):
        for sign in (1, -1):
            near |= grid.values_at_ijk(ijk + sign * _E[axis]) >= 0
    ijk = ijk[near]
    phi = values.reshape(len(origins), 512)[n[near], x[near]].astype(np.float64)
    piece = label.reshape(len(origins), 512)[n[near], x[near]]
    xyz = grid.transform.index_to_world(ijk)
    g = grid.gradient(xyz)
    norm = np.linalg.norm(g, axis=1)
    ok = norm > 0
    nrm = g[ok] / norm[ok, None]
    return xyz[ok] - phi[ok, None] * nrm, piece[ok]


def _distance_to_samples(grid: Grid, points: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Unsigned distance from ``points`` (M, 3) world to the input's trilinear zero set
    near ``start`` (M, 3), each point's nearest closest-point sample of its own piece:
    Chopp's closest-point iteration, started there so that it stays on that piece."""
    p = start.copy()
    h = grid.voxel_size
    best = np.linalg.norm(points - p, axis=1)
    for _ in range(_CHOPP_ITERATIONS):
        f = grid.sample_trilinear(p)
        g = grid.gradient(p)
        g2 = np.einsum("mc,mc->m", g, g)
        ok = g2 > 0
        g2 = np.where(ok, g2, 1.0)
        onto = -(f / g2)[:, None] * g                       # onto the zero set
        r = points - p
        along = r - (np.einsum("mc,mc->m", r, g) / g2)[:, None] * g   # tangential part of x - p
        step = onto + along
        n = np.linalg.norm(step, axis=1)
        cap = np.minimum(1.0, 0.5 * h / np.maximum(n, 1e-300))  # at most half a voxel a step
        p = np.where(ok[:, None], p + step * cap[:, None], p)
        on = np.abs(grid.sample_trilinear(p)) < 1e-4 * h
        d = np.linalg.norm(points - p, axis=1)
        best = np.where(on, np.minimum(best, d), best)
        if n.max(initial=0.0) < 1e-6 * h:
            break
    return best


def _revalue(grid: Grid, tree: _Tree, comp, origins, offs, leaf_of, comp_of, conflict, n, boxes):
    """Distances to its own piece's surface for the voxels of conflict leaves that are
    not that piece's interior, every piece at once.

    Returns ``(d, start, projected)``: ``d`` (P, 512) for the P (piece, conflict leaf)
    pairs sorted by piece then leaf, NaN at the piece's own interior voxels, the
    distance elsewhere (inf beyond the band); ``start`` (n + 1,) the first pair of each
    piece; ``projected`` the number of voxels that needed a closest-point projection.
    """
    hot = conflict[leaf_of]
    hl, hk = leaf_of[hot], comp_of[hot]
    order = np.lexsort((hl, hk))
    hl, hk = hl[order], hk[order]
    start = np.searchsorted(hk, np.arange(n + 1))
    d = np.full((len(hl), 512), np.nan)
    if not len(hl):
        return d, start, 0
    from scipy.spatial import cKDTree

    from distmap.formats.grid import LEAF_OFFSETS

    bg, h = grid.background, grid.voxel_size
    values = grid.leaf_values
    near = tree.leaf((origins[unique(hl)][:, None, :] + offs[None]).reshape(-1, 3))
    near = unique(near[near >= 0])
    cp, sp = _surface_samples(grid, origins[near], values[near], comp[near])
    pr, x = np.nonzero(comp[hl].reshape(len(hl), 512) != hk[:, None])
    piece = hk[pr]
    ijk = origins[hl[pr]] + LEAF_OFFSETS[x]
    # Voxels beyond the band's reach of the piece's index box are outside its band.
    gap = np.maximum(boxes[0][piece] - ijk, ijk - boxes[1][piece]).max(1)
    keep = gap <= grid.half_width + 1.0
    d = np.full((len(hl), 512), np.nan)
    d[pr[~keep], x[~keep]] = np.inf
    pr, x, piece, ijk = pr[keep], x[keep], piece[keep], ijk[keep]
    pts = grid.transform.index_to_world(ijk)
    # one value per voxel (gathering whole leaves first took 2 KB a voxel: 4.5 GB here)
    phi = values.reshape(len(values), 512)[hl[pr], x].astype(np.float64)
    out = np.full(len(pr), np.inf)
    if len(cp):
        # Nearest sample of the voxel's own piece: a fourth coordinate keeps pieces apart.
        lo, hi = np.minimum(cp.min(0), pts.min(0)), np.maximum(cp.max(0), pts.max(0))
        big = 4.0 * float(np.linalg.norm(hi - lo)) + 1.0
        own = cKDTree(np.column_stack([cp, sp * big]))
        reach = bg + 2.0 * h
        s_k, idx = own.query(np.column_stack([pts, piece * big]), k=1, distance_upper_bound=reach)
        near_k = np.flatnonzero(s_k <= reach)  # beyond: outside this piece's band
        pts_n, phi_n, s_n = pts[near_k], phi[near_k], s_k[near_k]
        # Nearest sample of any other piece (at least the 8th nearest when all 8 are own).
        k8 = min(8, len(cp))
        dist, nb = cKDTree(cp).query(pts_n, k=k8)
        dist, nb = dist.reshape(len(pts_n), k8), nb.reshape(len(pts_n), k8)
        foreign = sp[nb] != piece[near_k][:, None]
        s_other = np.where(foreign.any(1), np.where(foreign, dist, np.inf).min(1), dist[:, -1])
        # A voxel outside every piece whose nearest sample is clearly this piece's holds
        # the distance to it already; the rest (near two surfaces, or inside another
        # piece) are projected onto this piece's surface.
        mine_already = (phi_n > 0) & (s_other - s_n > h)
        redo = ~mine_already
        out[near_k[mine_already]] = phi_n[mine_already]
        if redo.any():
            # In batches: the iteration's temporaries are a few dozen floats a point, and a
            # grid of many small pieces close together (3,375 specks in 64^3 voxels) has
            # millions of such voxels (5 GB at once; each point's iteration is its own).
            todo = np.flatnonzero(redo)
            for b in range(0, len(todo), _BATCH):
                sel = todo[b:b + _BATCH]
                out[near_k[sel]] = _distance_to_samples(grid, pts_n[sel], cp[idx[near_k[sel]]])
        projected = int(redo.sum())
    else:
        projected = 0
    d[pr, x] = out
    return d, start, projected


def segment(grid: Grid) -> Segments:
    """One level set per connected piece of ``grid``'s interior, largest first.

    Parameters
    ----------
    grid : Grid
        A level set (negative inside).

    Returns
    -------
    Segments
        A tuple of level sets named ``<grid.name>_<i>``, ``i = 0`` the largest piece
        (by interior voxel count), each with the input's transform, background,
        dtype and metadata (plus its history). See the module docstring for the
        values near two pieces.

    Raises
    ------
    InvalidInputError
        If ``grid`` is not a level set or has no interior.
    """
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"grid {grid.name!r} is a {grid.grid_class.value}, not a level set")
    bg = grid.background
    h = grid.voxel_size
    tree = _Tree(grid)
    comp, tile_comp, n, size, (box_lo, box_hi), pairs = _interior_components(grid)
    if n == 0:
        raise InvalidInputError(f"grid {grid.name!r} has no interior (no value below zero): nothing to segment")

    # Leaves each piece may reach: those holding its interior, dilated by enough leaves
    # to cover its band (the band lies within half_width + 1 voxels of the interior).
    n_leaf = grid.leaf_count
    # Interior tiles also reach the leaves next to them.
    origins = grid.leaf_origins.astype(np.int64)
    reach = max(1, math.ceil((grid.half_width + 1.0) / 8.0))
    r = np.arange(-reach, reach + 1, dtype=np.int64) * 8
    offs = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    leaf_of, comp_of = pairs // n, pairs % n
    q = (origins[leaf_of][:, None, :] + offs[None]).reshape(-1, 3)
    nb = tree.leaf(q)
    cq = np.repeat(comp_of, len(offs))
    ok = nb >= 0
    pairs = unique(nb[ok] * n + cq[ok])
    leaf_of, comp_of = pairs // n, pairs % n
    # Keep a leaf for a piece only when it lies within the band's reach of the piece's
    # index box (a small piece does not reach all 26 neighbours of its leaf).
    gap = np.maximum(box_lo[comp_of] - (origins[leaf_of] + 7), origins[leaf_of] - box_hi[comp_of]).max(1)
    near = gap <= grid.half_width + 1.0
    leaf_of, comp_of = leaf_of[near], comp_of[near]
    per_leaf = np.bincount(leaf_of, minlength=n_leaf)
    conflict = per_leaf > 1

    values = grid.leaf_values
    active = grid.leaf_active
    dt = grid.dtype.type
    results = []
    by_comp = np.argsort(comp_of, kind="stable")
    starts = np.searchsorted(comp_of[by_comp], np.arange(n + 1))
    # Closest points on the surface of every piece present in a conflict leaf, from
    # the leaves around those (the interior voxels next to a surface lie there).
    # Band voxels of a piece in a leaf that another piece reaches too: the distance to
    # this piece's own surface, for every piece at once.
    hard_d, hard_start, revalued = _revalue(grid, tree, comp, origins, offs, leaf_of, comp_of, conflict, n,
                                            (box_lo, box_hi))
    for k in range(n):
        leaves = np.sort(leaf_of[by_comp[starts[k]:starts[k + 1]]])
        v = values[leaves].copy()
        a = active[leaves].copy()
        mine = comp[leaves] == k
        hard = conflict[leaves]
        if hard.any():
            dk = hard_d[hard_start[k]:hard_start[k + 1]]  # (hard leaves of k, 512), NaN: this piece's
            redo = ~np.isnan(dk)
            vh = v[hard].reshape(len(dk), 512)
            ah = a[hard].reshape(len(dk), 512)
            vh[redo] = np.minimum(dk[redo], bg).astype(grid.dtype)
            ah[redo] = dk[redo] < bg
            v[hard] = vh.reshape(-1, 8, 8, 8)
            a[hard] = ah.reshape(-1, 8, 8, 8)
        # Other pieces' interiors (in non-conflict leaves there are none) become outside.
        other = (~mine) & (v < 0)
        v[other] = dt(bg)
        a[other] = False
        keep = a.reshape(len(leaves), 512).any(1) | mine.reshape(len(leaves), 512).any(1)
        results.append((int(size[k]), k, (origins[leaves][keep], v[keep], a[keep], tile_comp == k)))
    results.sort(key=lambda t: (-t[0], t[1]))
    # Each grid built once, with its final name and history (a Grid checks and sorts its
    # arrays whenever it is made).
    grids = [
        Grid(o, vals, act, transform=grid.transform, background=bg, grid_class=GridClass.LEVEL_SET,
             name=f"{grid.name}_{i}", tile_origins=grid.tile_origins[tsel], tile_levels=grid.tile_levels[tsel],
             tile_values=grid.tile_values[tsel], tile_active=grid.tile_active[tsel],
             metadata=history_metadata(grid.metadata, "segment", source=grid.name, piece=i, pieces=n,
                                       interior_voxels=s))
        for i, (s, _, (o, vals, act, tsel)) in enumerate(results)
    ]
    out = Segments(grids)
    out.interior_voxels = tuple(s for s, _, _ in results)
    out.revalued_voxels = revalued
    return out


def segment_operation():
    """The ``distmap segment`` step for :func:`~distmap.levelset._io.run_operation`:
    the picked level set is replaced by its pieces."""

    def run(grid: Grid, grids: GridSet) -> Outcome:
        pieces = segment(grid)
        clash = [g.name for g in pieces if g.name in grids and g.name != grid.name]
        if clash:
            raise InvalidInputError(f"the file already holds grids named {clash}: segmenting {grid.name!r} "
                                    "would replace them")
        return Outcome(list(pieces), remove=(grid.name,),
                       info={"pieces": len(pieces), "interior_voxels": list(pieces.interior_voxels),
                             "revalued_voxels": pieces.revalued_voxels})

    return run
