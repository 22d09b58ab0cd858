"""Exact re-distancing: a level set whose band holds the true distance to a field's zero set.

:func:`redistance` takes any sparse field whose sign is right (a level set, a filtered or
resampled one, an offset one) and returns, on any output transform, a level set whose
active voxels are exactly those within the half-width of the zero set ``Z = {F = level}``
of ``F``, the trilinear interpolant of the field's voxel values, each holding the exact
signed distance to ``Z`` in world units (negative inside, ``F < level``).

Method (compiled, :mod:`distmap.levelset._native`): ``Z`` is the union of the pieces of
trilinear polynomials in the cells whose corners change sign. A voxel's distance is the
minimum over cells of the distance to the cell's piece, each found by Newton's method on
the Lagrangian with the cell's faces as an active set (R. I. Saye, "High-order methods for
computing distances to implicitly defined surfaces", Commun. Appl. Math. Comput. Sci.
9(1), 2014). Voxels within one voxel of ``Z`` try every nearby cell; further voxels start
from their neighbours' closest points and walk across cell faces (closest-point
propagation; D. L. Chopp, "Some improvements of the fast marching method", SIAM J. Sci.
Comput. 23(1), 2001). The band grows one layer of voxels at a time until no new voxel is
within the half-width, so it is complete; memory is proportional to the band, never to
the bounding box. On a crumpled zero set (a filtered scan) a walk can end on a local
minimum while a nearer piece lies where no neighbour's point leads, so (one field) every
voxel not settled exactly, within six voxels of ``Z`` (input voxels, or output voxels
where those are larger), is then checked against every crossing cell within its distance,
each cell solved only where its lower bounds cannot rule it out; and a cell whose solution
ends on its boundary (where the active set may have held the wrong face) is searched by
subdivision, octants down to an eighth of a cell, each bounded on its own polynomial
(branch and bound). Improvements are grown and repaired around and checked again (a point
is taken where it is nearer by ``eps``, 0.01 of the larger of the input and output voxel
edges), so each value is within about ``2 eps`` of the distance to the nearest point of
``Z``, save where Newton's method stops at a minimum inside a cell that is not the cell's
nearest. A voxel the check will search (axis-aligned input, output no finer than it) takes
its walk's first end (no ring of cells around a point on a cell's boundary): the repair
sweeps and the check find what the rings would. Two-field (CSG) results are not checked
so.

Shortcuts (output voxel centres on input voxel centres of an axis-aligned input: the
inputs' own transform, or one an integer factor coarser with index offsets in whole input
voxels, as every level of detail; always for the two-field kernel, for one field with
``assume_distance``): where an input's voxel values are signed
distances, most voxels' distances to the result follow from them without a solve. With
``F`` a signed distance, ``|F - level|`` is a lower bound on the distance to ``{F =
level}`` (1-Lipschitz) and the point ``p = x - (F - level) grad F`` is a point of that set
at that distance where ``F(p) = level``; for two fields, inside both sets of an
intersection the distance to its boundary is the nearer of the two, and outside one set
it is that set's distance where that set's closest point lies inside the other (a union
and a difference are intersections of complements). Each premise is checked at each voxel:
``|grad F| = 1`` within 1e-3 by central (or one-sided second-order) differences, ``F(p) =
level`` within 0.01 voxel, the other field at ``p`` a voxel clear of its surface, and no
crossing cell within the input's band of the voxel has an edge whose corner values change
sign by more than the edge's length (a band cut off by the end of the data, inside values
next to the outside background: its zero set closes there, nearer than the values say); a
voxel failing any check is solved as above, so a field that is no distance (a filtered one) is
still re-distanced, and seams and creases are still solved. The values taken are the
inputs' own distances, which differ from the distance to their trilinear zero set by that
zero set's interpolation error (``h**2 kappa / 8`` and below: 0.003 voxel on the spheres of
the tests). A voxel whose clamped values (``|F|`` at the background) bound its distance
beyond the half-width is outside the band.

Levels of detail (:func:`redistance_levels`): each level after the first takes, at its
voxels that are the level before's voxel centres within that level's band, that level's
closest points and distances as solved (exact, not revisited), and solves the rest.

The two-field kernel behind :func:`distmap.levelset.csg.csg` lives here too
(:func:`redistance_pair`), so every module re-distances through one code path.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from distmap.converters._band import merge_tiles
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, LEAF_OFFSETS, Grid, GridClass, block_keys
from distmap.formats.transform import Transform
from distmap.levelset import _keys

__all__ = ["redistance", "redistance_levels", "redistance_pair", "PairOp"]

# Voxel coordinates pack 21 bits per axis in the kernel's keys.
_COORD_LIMIT = (1 << 20) - 64
# Seeds: output voxels within this many output voxels of a crossing cell's box try the cell.
_SEED_MARGIN = 0.99


class PairOp(IntEnum):
    """How two fields combine in :func:`redistance_pair` (the kernel's op codes)."""

    UNION = 1  #: min(Fa, Fb)
    INTERSECT = 2  #: max(Fa, Fb)
    SUBTRACT = 3  #: max(Fa, -Fb)


def _tables(grid: Grid):
    """The grid's leaf keys and values (float32) and its three tile tables, as the kernel
    reads them (the layout of :class:`distmap.formats.grid.Grid`)."""
    keys = np.ascontiguousarray(block_keys(grid.leaf_origins.astype(np.int64) >> 3))
    values = np.ascontiguousarray(grid.leaf_values.reshape(grid.leaf_count, 512), dtype=np.float32)
    out = [keys, values]
    for lev, log2 in ((1, 3), (2, 7), (3, 12)):
        sel = grid.tile_levels == lev
        k = block_keys(grid.tile_origins[sel].astype(np.int64) >> log2)
        order = np.argsort(k, kind="stable")
        out += [np.ascontiguousarray(k[order]), np.ascontiguousarray(grid.tile_values[sel][order], dtype=np.float64)]
    return out


def _check_field(field, what: str) -> Grid:
    if not isinstance(field, Grid):
        raise InvalidInputError(f"{what} must be a Grid, got {type(field).__name__}")
    if field.leaf_count == 0:
        raise InvalidInputError(f"{what} {field.name!r} has no leaves: no zero set to re-distance to")
    bb = field.bbox_index
    if bb is not None and (np.abs(bb[0]).max() > _COORD_LIMIT or np.abs(bb[1]).max() > _COORD_LIMIT):
        raise InvalidInputError(f"{what} {field.name!r} reaches beyond +-{_COORD_LIMIT} voxels")
    return field


def _check_output(transform: Transform, cutoff: float, fields: list[Grid]) -> None:
    """Refuse outputs whose band would leave the kernel's coordinate range."""
    for f in fields:
        bw = f.bbox_world
        if bw is None:
            continue
        lo, hi = bw[0] - cutoff, bw[1] + cutoff
        corners = np.array([[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)])
        ijk = transform.world_to_index(corners)
        if np.abs(ijk).max() > _COORD_LIMIT:
            raise InvalidInputError(
                f"the output transform puts {f.name!r} beyond +-{_COORD_LIMIT} voxels; use a coarser "
                "voxel size or a nearer origin")


def _half_width(half_width, default: float) -> float:
    hw = default if half_width is None else half_width
    try:
        hw = float(hw)
    except (TypeError, ValueError):
        raise InvalidInputError(f"half_width must be a number of voxels, got {half_width!r}") from None
    if not np.isfinite(hw) or hw < 1.0:
        raise InvalidInputError(f"half_width must be at least 1 voxel, got {hw}")
    return hw


def _inside_tiles(leaf_origins: np.ndarray, transform: Transform, inside_at) -> tuple[np.ndarray, np.ndarray]:
    """Inside tiles of the new grid: blocks with no leaf are on one side of the surface (the
    band is complete and at least a voxel wide, so a block the surface crosses has a leaf),
    and ``inside_at(xyz)`` at the block's centre says which. Nodes of 128^3 voxels with no
    leaf become level-2 tiles whole; :func:`merge_tiles` folds complete sets upward."""
    if leaf_origins.shape[0] == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.uint8)
    lo = leaf_origins.min(0).astype(np.int64)
    hi = leaf_origins.max(0).astype(np.int64) + LEAF_DIM
    n0 = lo // 128
    n1 = (hi - 1) // 128
    nodes = np.stack(np.meshgrid(*[np.arange(n0[d], n1[d] + 1) for d in range(3)], indexing="ij"), -1).reshape(-1, 3)
    node_of_leaf = _keys.unique(block_keys(leaf_origins.astype(np.int64) >> 7))
    has = _keys.member(node_of_leaf, block_keys(nodes))
    origins, levels = [], []
    empty = nodes[~has] * 128
    if empty.size:
        inside = inside_at(transform.index_to_world(empty + 63.5))
        origins.append(empty[inside])
        levels.append(np.full(int(inside.sum()), 2, np.uint8))
    busy = nodes[has] * 128
    if busy.size:
        sub = np.stack(np.meshgrid(*[np.arange(16)] * 3, indexing="ij"), -1).reshape(-1, 3) * LEAF_DIM
        leaf_keys = _keys.unique(block_keys(leaf_origins.astype(np.int64) >> 3))
        for start in range(0, busy.shape[0], 64):
            blocks = (busy[start:start + 64, None, :] + sub[None]).reshape(-1, 3)
            blocks = blocks[~_keys.member(leaf_keys, block_keys(blocks >> 3))]
            if not blocks.size:
                continue
            inside = inside_at(transform.index_to_world(blocks + 3.5))
            origins.append(blocks[inside])
            levels.append(np.ones(int(inside.sum()), np.uint8))
    if not origins:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.uint8)
    return merge_tiles(np.concatenate(origins), np.concatenate(levels))


_NO_PRIOR = (np.zeros((0, 3), np.int32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32), np.zeros(0))


def _run(a: Grid, b: Grid | None, op: int, level: float, transform: Transform, half_width: float,
         name: str, metadata, shortcut: bool, prior=_NO_PRIOR, want_points: bool = False, cells=None):
    """The kernel's grid, with ``want_points`` its kept voxels' closest points
    ``(ijk (K, 3) int32, cell origins (K, 3) int32, local coordinates (K, 3) float32,
    distances (K,) float64)`` (else None), and the field's crossing cells (the kernel's
    ``CellCache``); ``prior``: such points of an earlier call on the same zero set, at this
    transform's voxels, taken as solved; ``cells``: the crossing cells an earlier call on
    the same field and level returned (found again when they are of another field)."""
    from distmap.levelset import _native

    cutoff = half_width * transform.voxel_size
    fields = [a] if b is None else [a, b]
    _check_output(transform, cutoff, fields)
    ta = _tables(a)
    tb = _tables(b) if b is not None else _tables(a)
    origins, values, active, ncells, nleaves, layers, pco, ps, pd, cells = _native.redistance(
        ta[0], ta[1], ta[2], ta[3], ta[4], ta[5], ta[6], ta[7], float(a.background),
        tb[0], tb[1], tb[2], tb[3], tb[4], tb[5], tb[6], tb[7], float((b or a).background),
        int(op), float(level),
        np.ascontiguousarray(a.transform.linear).reshape(9), np.ascontiguousarray(a.transform.translation),
        np.ascontiguousarray(transform.linear).reshape(9), np.ascontiguousarray(transform.translation),
        float(cutoff), _SEED_MARGIN, bool(shortcut),
        *(np.ascontiguousarray(x) for x in prior), bool(want_points), cells, cells is not None or want_points,
    )
    if nleaves == 0:
        raise InvalidInputError(f"{a.name!r}: the result has no surface (no voxel changes sign"
                                + (f" at level {level:g})" if b is None else ")"))

    def inside_at(xyz):
        fa = a.sample_trilinear(xyz) - (level if b is None else 0.0)
        if b is None:
            return fa < 0.0
        fb = b.sample_trilinear(xyz)
        r = {PairOp.UNION: np.minimum(fa, fb), PairOp.INTERSECT: np.maximum(fa, fb),
             PairOp.SUBTRACT: np.maximum(fa, -fb)}[PairOp(op)]
        return r < 0.0

    t_org, t_lev = _inside_tiles(origins, transform, inside_at)
    grid = Grid(
        origins, values.reshape(-1, 8, 8, 8), active.reshape(-1, 8, 8, 8), transform=transform,
        background=cutoff, grid_class=GridClass.LEVEL_SET, name=name,
        tile_origins=t_org, tile_levels=t_lev, tile_values=np.full(t_lev.shape[0], -cutoff),
        tile_active=np.zeros(t_lev.shape[0], bool), metadata=metadata,
    )
    if not want_points:
        return grid, None, cells
    n, off = np.nonzero(active)
    return grid, ((origins[n] + LEAF_OFFSETS[off]).astype(np.int32), pco[n, off], ps[n, off], pd[n, off]), cells


def _coarser_prior(points, finer: Transform, coarser: Transform):
    """The points of a call on ``finer`` at the voxels of ``coarser`` that are ``finer``'s
    voxel centres (``coarser`` = ``finer`` scaled by whole numbers about an index point of
    it), in ``coarser``'s index; no points when it is not such a transform."""
    m = np.linalg.solve(finer.linear, coarser.linear)
    b = np.linalg.solve(finer.linear, coarser.translation - finer.translation)
    mi, bi = np.rint(np.diag(m)), np.rint(b)
    if (np.abs(m - np.diag(mi)).max() > 1e-9 * mi.max() or (mi < 1).any()
            or np.abs(b - bi).max() > 1e-6 * mi.max()):
        return _NO_PRIOR
    ijk, co, s, d = points
    rel = ijk.astype(np.int64) - bi.astype(np.int64)
    on = (rel % mi.astype(np.int64) == 0).all(1)
    return ((rel[on] // mi.astype(np.int64)).astype(np.int32), co[on], s[on], d[on])


def redistance(field: Grid, *, transform: Transform | None = None, half_width: float | None = None,
               level: float = 0.0, name: str | None = None, assume_distance: bool = False) -> Grid:
    """A level set holding the exact signed distance to the zero set of ``field``.

    Parameters
    ----------
    field : Grid
        Any scalar grid whose sign is right where it crosses ``level`` (a level set, or
        a filtered, resampled or shifted one): ``F``, the trilinear interpolant of its
        voxel values, is what is re-distanced; inactive space counts with its value
        (``+-background`` for level sets).
    transform : Transform, optional
        Output index-to-world map (default ``field.transform``): finer, coarser, shifted,
        rotated or anisotropic.
    half_width : float, optional
        Band half-width in output voxels (default ``field.half_width``), at least 1. The
        output background is ``half_width * transform.voxel_size``.
    level : float
        The iso-value whose set is the surface, world units of the field's values;
        ``|level|`` must lie within the field's band.
    name : str, optional
        Output grid name (default the field's).
    assume_distance : bool
        The field's band is expected to hold signed distances (a level set from a mesh or
        an analytic shape, not a filtered one): on the field's own transform, or one whose
        voxel centres are the field's (an integer factor coarser), voxels where that checks
        out (see the module docstring) take ``|F - level|`` without a solve.
        Voxels where it does not are solved, so the result is right either way; the flag
        only spares the checks where they would fail everywhere.

    Returns
    -------
    Grid
        A float32 level set on ``transform``: active exactly where the distance to ``Z``
        is below ``half_width`` output voxels, holding that signed distance (world units,
        negative where ``F < level``), ``+-background`` elsewhere, inside tiles where the
        interior has no band. The field's metadata is kept.

    Raises
    ------
    InvalidInputError
        If the field has no leaves or no zero set at ``level``, ``level`` lies outside its
        band, ``half_width`` is below 1, or the output would leave the coordinate range.
    """
    field = _check_field(field, "field")
    if transform is None:
        transform = field.transform
    if not isinstance(transform, Transform):
        raise InvalidInputError(f"transform must be a Transform, got {type(transform).__name__}")
    default_hw = field.half_width if field.grid_class is GridClass.LEVEL_SET else 3.0
    hw = _half_width(half_width, default_hw)
    try:
        level = float(level)
    except (TypeError, ValueError):
        raise InvalidInputError(f"level must be a number, got {level!r}") from None
    if not np.isfinite(level) or (field.grid_class is GridClass.LEVEL_SET and abs(level) >= field.background):
        raise InvalidInputError(
            f"level {level:g} lies outside {field.name!r}'s band (+-{field.background:g}); widen the band first")
    return _run(field, None, 0, level, transform, hw, field.name if name is None else str(name),
                dict(field.metadata), bool(assume_distance))[0]


def redistance_levels(field: Grid, transforms: list[Transform], *, half_width: float, names: list[str],
                      assume_distance: bool = False) -> list[Grid]:
    """:func:`redistance` of one field onto several transforms, coarser one after another
    (levels of detail): the same grids, each level's voxels that are the level before's
    voxel centres taking that level's solutions (the distance to the same zero set at the
    same point) rather than solving them again.

    Parameters
    ----------
    field : Grid
        As for :func:`redistance` (level 0).
    transforms : list of Transform
        Output transforms, each (best) the one before scaled by whole numbers about one of
        its voxels; any other is solved on its own.
    half_width : float
        Band half-width in each output's voxels, at least 1.
    names : list of str
        One name per transform.
    assume_distance : bool
        As for :func:`redistance`.

    Returns
    -------
    list of Grid
        One level set per transform, as :func:`redistance` makes them.

    Raises
    ------
    InvalidInputError
        As :func:`redistance`, or if ``names`` and ``transforms`` differ in length.
    """
    field = _check_field(field, "field")
    if len(names) != len(transforms):
        raise InvalidInputError(f"{len(names)} names for {len(transforms)} transforms")
    for t in transforms:
        if not isinstance(t, Transform):
            raise InvalidInputError(f"transforms must be Transforms, got {type(t).__name__}")
    hw = _half_width(half_width, 3.0)
    out, prior, prev, cells = [], _NO_PRIOR, None, None
    for k, (t, nm) in enumerate(zip(transforms, names)):
        if prev is not None:
            prior = _coarser_prior(pts, prev, t)
        last = k == len(transforms) - 1
        # (the field's crossing cells are found once, by the first call, for every level)
        g, pts, cells = _run(field, None, 0, 0.0, t, hw, str(nm), dict(field.metadata), bool(assume_distance),
                             prior, not last, cells)
        out.append(g)
        prev = t
    return out


def redistance_pair(a: Grid, b: Grid, op: PairOp | int, *, transform: Transform | None = None,
                    half_width: float | None = None, name: str | None = None) -> Grid:
    """The exact signed distance to the zero set of ``min(Fa, Fb)`` (union), ``max(Fa, Fb)``
    (intersection) or ``max(Fa, -Fb)`` (difference) of two trilinear fields on one index
    space: the pieces of each zero set on the right side of the other, and their
    intersection curve (the seam), each found exactly (see the module docstring).

    Parameters
    ----------
    a, b : Grid
        Level sets with the same transform.
    op : PairOp
    transform : Transform, optional
        Output transform (default ``a.transform``).
    half_width : float, optional
        Output voxels (default ``a.half_width``).
    name : str, optional
        Default ``a.name``.

    Raises
    ------
    InvalidInputError
        If the transforms differ or the result is empty.
    """
    a = _check_field(a, "a")
    b = _check_field(b, "b")
    if a.transform != b.transform:
        raise InvalidInputError("redistance_pair needs both fields on one transform; resample b first")
    op = PairOp(op)
    transform = a.transform if transform is None else transform
    hw = _half_width(half_width, a.half_width)
    return _run(a, b, int(op), 0.0, transform, hw, a.name if name is None else str(name), dict(a.metadata), True)[0]
