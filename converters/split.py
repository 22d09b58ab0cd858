"""One conversion split into leaf-aligned index boxes, and the parts stitched back.

An asset whose band does not fit one worker's memory is converted box by box: the
index box of the whole conversion is bisected (:func:`plan_boxes`) into boxes whose
faces lie between 8^3 leaves, each box is converted on its own by a converter that
takes ``ijk_box`` (its record's ``split`` policy, :mod:`distmap.converters.registry`), and :func:`stitch` joins the parts.

Leaves never straddle a box face, so each leaf is computed by exactly one part. A
part's leaves equal the whole conversion's leaves in its box when every voxel's
value and sign are decided from the source at that voxel alone: exact implicit
distances are; a mesh's distances are (the nearest triangles within the band), and
winding-number signs are (each voxel's winding number sums over every triangle,
whichever box it lies in), but a flood fill from the outside is not, so it is refused
for split meshes. A scan's ``reinit`` values depend only on the input near each
voxel (finite prefilter, margins in every axis), so its boxes agree too; its
``mc`` and ``edt`` methods are whole-volume and refused. A converter whose index
space is not ``ijk * voxel_size`` (a scan keeps its volume's rotation and origin)
gives the box to cut with its own ``index_box(path, voxel_size=, half_width=)``. Constant tiles that a box cuts are kept as the finer tiles inside it
(:func:`distmap.converters._band.clip_tiles`); :func:`stitch` folds complete sets
back with :func:`distmap.converters._band.merge_tiles`, giving the same tiles as the
whole conversion. This is the distributed layout of Museth's VDB (ACM TOG 32(3),
2013): the tree is a disjoint union of leaf nodes, so a grid partitioned by node
boundaries is merged by concatenation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from distmap.converters._band import merge_tiles
from distmap.converters.registry import keyword_parameters
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.grid import LEAF_DIM, Grid, GridSet

__all__ = ["SPLIT_ALIGNMENTS", "MAX_BOXES", "splittable", "conversion_box", "plan_boxes", "stitch", "stitch_sets"]

#: Cut positions tried, largest first: multiples of a level-2 node (128 voxels) keep
#: upper tiles whole where the box allows; down to one leaf (8) for small assets.
SPLIT_ALIGNMENTS = (128, 64, 32, 16, 8)
#: More parts than this and the split is refused (scheduling overhead, file count).
MAX_BOXES = 4096


def splittable(func: Callable) -> bool:
    """True when a function takes ``ijk_box`` (converts one index box).

    For a function without a record (a user's converter, a converter's inner
    function); a registered converter says so in its record's ``split`` policy.
    """
    params = keyword_parameters(func)
    return params is not None and "ijk_box" in params


def conversion_box(lo_world, hi_world, *, voxel_size: float, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive, leaf-aligned index box holding every band voxel of a source.

    Parameters
    ----------
    lo_world, hi_world : (3,) float
        The source's world bounds.
    voxel_size : float
        World units; the transform is ``ijk * voxel_size`` (origin 0), as the converters'.
    half_width : float
        Band half-width, voxels; two more voxels of margin are added.

    Returns
    -------
    lo, hi : (3,) int64
        ``lo`` a multiple of 8 and ``hi + 1`` a multiple of 8.
    """
    pad = (float(half_width) + 2.0) * voxel_size
    lo = np.floor((np.asarray(lo_world, np.float64) - pad) / voxel_size).astype(np.int64)
    hi = np.ceil((np.asarray(hi_world, np.float64) + pad) / voxel_size).astype(np.int64)
    lo = (lo // LEAF_DIM) * LEAF_DIM
    hi = -((-(hi + 1)) // LEAF_DIM) * LEAF_DIM - 1
    return lo, hi


def plan_boxes(lo, hi, *, need: Callable[[np.ndarray, np.ndarray], float], limit: float,
               max_boxes: int = MAX_BOXES) -> list[tuple[np.ndarray, np.ndarray]]:
    """Bisect a leaf-aligned box until each part's memory estimate fits the limit.

    The longest side is cut nearest its middle at a multiple of the largest of
    :data:`SPLIT_ALIGNMENTS` that falls inside it, so the parts stay leaf-aligned.

    Parameters
    ----------
    lo, hi : (3,) int
        Inclusive box on leaf boundaries (:func:`conversion_box`).
    need : callable(lo, hi) -> bytes
        Memory estimate of converting one box.
    limit : float
        Bytes one part may need.
    max_boxes : int
        Refuse plans with more parts.

    Returns
    -------
    list of (lo, hi)
        Disjoint boxes covering ``[lo, hi]``, in lexicographic order of ``lo``.

    Raises
    ------
    InvalidInputError
        If the box is not leaf-aligned.
    ResourceLimitError
        If one leaf's box is still over the limit, or more than ``max_boxes`` parts
        would be needed.
    """
    lo = np.asarray(lo, np.int64).reshape(3)
    hi = np.asarray(hi, np.int64).reshape(3)
    if np.any(lo % LEAF_DIM) or np.any((hi + 1) % LEAF_DIM) or np.any(hi < lo):
        raise InvalidInputError(f"box {lo.tolist()}..{hi.tolist()} is not on 8^3 leaf boundaries")
    todo = [(lo, hi)]
    done: list[tuple[np.ndarray, np.ndarray]] = []
    while todo:
        a, b = todo.pop()
        if need(a, b) <= limit:
            done.append((a, b))
            continue
        size = b - a + 1
        d = int(np.argmax(size))
        if size[d] <= LEAF_DIM:
            raise ResourceLimitError(
                f"one 8^3-leaf box needs about {need(a, b) / 2**20:,.1f} MiB, over the limit of "
                f"{limit / 2**20:,.1f} MiB per worker; give the workers more memory or a larger voxel size"
            )
        mid = int(a[d]) + int(size[d]) // 2
        for align in SPLIT_ALIGNMENTS:
            cut = int(round(mid / align)) * align
            if a[d] < cut <= b[d]:
                break
        left_hi, right_lo = b.copy(), a.copy()
        left_hi[d], right_lo[d] = cut - 1, cut
        todo += [(a, left_hi), (right_lo, b)]
        if len(done) + len(todo) > max_boxes:
            raise ResourceLimitError(
                f"splitting needs more than {max_boxes} boxes to fit {limit / 2**20:,.1f} MiB per worker; "
                "give the workers more memory or a larger voxel size"
            )
    return sorted(done, key=lambda box: tuple(box[0].tolist()))


def stitch(parts: Sequence[Grid]) -> Grid:
    """Join grids converted on disjoint leaf-aligned boxes into one grid.

    Parameters
    ----------
    parts : sequence of Grid
        Same name, class, transform, background and value type; leaves disjoint.
        The first part's metadata is kept.

    Returns
    -------
    Grid
        Leaves concatenated (the grid sorts them); tiles of equal value and
        activity folded into complete parents.

    Raises
    ------
    InvalidInputError
        If there are no parts, their headers differ, or two parts hold the same leaf.
    """
    parts = list(parts)
    if not parts:
        raise InvalidInputError("stitch needs at least one part")
    first = parts[0]
    for n, g in enumerate(parts[1:], start=1):
        same = (g.name == first.name and g.grid_class == first.grid_class and g.transform == first.transform
                and g.background == first.background and g.dtype == first.dtype)
        if not same:
            raise InvalidInputError(f"part {n} ({g!r}) does not match part 0 ({first!r}): name, class, transform, "
                                    "background and value type must agree")
    origins = np.concatenate([g.leaf_origins for g in parts])
    values = np.concatenate([g.leaf_values for g in parts])
    active = np.concatenate([g.leaf_active for g in parts])
    t_o = np.concatenate([g.tile_origins for g in parts]).astype(np.int64)
    t_l = np.concatenate([g.tile_levels for g in parts])
    t_v = np.concatenate([g.tile_values for g in parts])
    t_a = np.concatenate([g.tile_active for g in parts])
    out_o, out_l, out_v, out_a = [], [], [], []
    # merge_tiles folds tiles of one value: group by value and activity first.
    groups = np.unique(np.stack([t_v, t_a.astype(np.float64)], 1), axis=0) if len(t_v) else np.zeros((0, 2))
    for value, act in groups:
        sel = (t_v == value) & (t_a == bool(act))
        o, lv = merge_tiles(t_o[sel], t_l[sel])
        out_o.append(o)
        out_l.append(lv)
        out_v.append(np.full(len(o), value))
        out_a.append(np.full(len(o), bool(act)))
    cat = (lambda xs, shape, dtype: np.concatenate(xs) if xs else np.zeros(shape, dtype))
    try:
        return Grid(
            origins, values, active, transform=first.transform, background=first.background,
            grid_class=first.grid_class, name=first.name,
            tile_origins=cat(out_o, (0, 3), np.int32), tile_levels=cat(out_l, 0, np.uint8),
            tile_values=cat(out_v, 0, np.float64), tile_active=cat(out_a, 0, bool),
            metadata=dict(first.metadata),
        )
    except InvalidInputError as exc:
        raise InvalidInputError(f"the parts overlap: {exc}") from exc


def stitch_sets(parts: Sequence[GridSet]) -> GridSet:
    """:func:`stitch` every grid name of the parts; the first part's file metadata.

    Raises
    ------
    InvalidInputError
        If the parts do not hold the same grid names, or :func:`stitch` refuses one.
    """
    parts = list(parts)
    if not parts:
        raise InvalidInputError("stitch_sets needs at least one part")
    names = list(parts[0])
    for n, p in enumerate(parts[1:], start=1):
        if list(p) != names:
            raise InvalidInputError(f"part {n} holds grids {list(p)}, part 0 holds {names}")
    return GridSet([stitch([p[name] for p in parts]) for name in names], metadata=dict(parts[0].metadata))
