"""Narrow-band planning and assembly shared by the converters.

:func:`plan_band` decides, from a distance *bound*, which 8^3 leaves can hold band
voxels and which regions are constant tiles, visiting nodes top-down from OpenVDB's
root level (4096^3 voxels) by octree bisection: 4096 -> 2048 -> ... -> 128 -> 64 ->
... -> 8. A node whose voxel centres lie within ``rho`` (half the diagonal of their
box) of its centre ``c`` is constant when ``|bound(c)| >= rho + reach``: the exact
distance ``d`` is 1-Lipschitz and ``|d| >= |bound|`` with the same sign, so every
voxel of the node is at least ``reach`` from the surface, on the side the sign says.
Only nodes that straddle the band are split, so the work grows with the surface
area, not the volume (Museth, "VDB: high-resolution sparse volumes with dynamic
topology", ACM TOG 32(3), 2013, section 5; the hierarchical culling of Frisken et
al., "Adaptively sampled distance fields", SIGGRAPH 2000).

Constant inside nodes become tiles of OpenVDB's levels (1: 8^3, 2: 128^3, 3: 4096^3
voxels); a node between two levels is written as tiles of the level below it, and
:func:`merge_tiles` folds complete sets of tiles back into their parent.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from distmap._log import get_logger
from distmap.converters._kernels import band as _kb
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.grid import LEAF_DIM, TILE_SPANS, block_keys
from distmap.formats.transform import Transform

__all__ = [
    "BandPlan",
    "DEFAULT_LIMIT_BYTES",
    "LEAF_BYTES",
    "plan_band",
    "merge_tiles",
    "compact_leaves",
    "index_box",
    "check_ijk_box",
    "clip_tiles",
]

logger = get_logger(__name__)

#: Default ceiling on the memory of a converted band (leaf values, masks, origins).
DEFAULT_LIMIT_BYTES = 8 * 1024**3
#: Bytes per float32 leaf: 512 values, 512 mask bytes, its origin.
LEAF_BYTES = 512 * 4 + 512 + 12
_ROOT = TILE_SPANS[3]
# A relative margin on the culling threshold, far above float64 rounding of the bound.
_MARGIN = 1e-9


@dataclass(frozen=True)
class BandPlan:
    """What :func:`plan_band` found.

    Attributes
    ----------
    leaf_origins : (N, 3) int32
        Minimum corners of the leaves to evaluate, sorted by block key.
    tile_origins : (T, 3) int32
        Minimum corners of constant inside tiles.
    tile_levels : (T,) uint8
        Their levels (1, 2 or 3).
    visits : tuple of (span, tested, split)
        For each node size, top-down: how many nodes had their bound evaluated and how
        many straddled the band and were split (at span 8: became leaves).
    """

    leaf_origins: np.ndarray
    tile_origins: np.ndarray
    tile_levels: np.ndarray
    visits: tuple[tuple[int, int, int], ...]

    @property
    def nodes_tested(self) -> int:
        """Total bound evaluations over all levels."""
        return int(sum(t for _, t, _ in self.visits))


def index_box(lo_world, hi_world, *, voxel_size: float, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive index box of voxel centres within ``pad`` of a world box (origin 0)."""
    lo = np.floor((np.asarray(lo_world, np.float64) - pad) / voxel_size).astype(np.int64) - 1
    hi = np.ceil((np.asarray(hi_world, np.float64) + pad) / voxel_size).astype(np.int64) + 1
    return lo, hi


def check_resolution(resolution) -> int:
    """A converter's ``resolution`` (voxels across the largest extent) as an int.

    Raises
    ------
    InvalidInputError
        Unless it is a positive int (a bool is not).
    """
    if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer) or resolution < 1:
        raise InvalidInputError(f"resolution must be a positive int, got {resolution!r}")
    return int(resolution)


def check_ijk_box(ijk_box) -> tuple[np.ndarray, np.ndarray]:
    """Validate a converter's ``ijk_box``: inclusive ``(lo, hi)`` on 8^3 leaf boundaries.

    A box whose faces lie between leaves keeps every leaf whole, so the leaves of
    several boxes that tile space are exactly the leaves of one conversion.

    Returns
    -------
    lo, hi : (3,) int64
        ``lo`` a multiple of 8, ``hi + 1`` a multiple of 8, ``lo <= hi``.

    Raises
    ------
    InvalidInputError
        If the box is not two integer 3-vectors on leaf boundaries.
    """
    try:
        box = np.asarray(ijk_box, dtype=np.float64).reshape(2, 3)
    except (TypeError, ValueError):
        raise InvalidInputError(f"ijk_box must be ((i, j, k), (i, j, k)), got {ijk_box!r}") from None
    if not np.all(np.isfinite(box)) or np.any(box != np.round(box)):
        raise InvalidInputError(f"ijk_box must hold whole voxel indices, got {box.tolist()}")
    lo, hi = box.astype(np.int64)
    if np.any(lo % LEAF_DIM) or np.any((hi + 1) % LEAF_DIM) or np.any(hi < lo):
        raise InvalidInputError(
            f"ijk_box must start on a multiple of 8 and end just before one (whole 8^3 leaves), "
            f"got {lo.tolist()}..{hi.tolist()}"
        )
    return lo, hi


def clip_tiles(origins, levels, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The parts of tiles inside the inclusive leaf-aligned box ``[lo, hi]``.

    A tile that straddles a face of the box is replaced by the tiles of the level
    below it that lie inside (down to level 1, which a leaf-aligned box never cuts).
    :func:`merge_tiles` over the clipped tiles of boxes that partition space gives
    back the tiles of the whole.

    Parameters
    ----------
    origins : (T, 3) int
    levels : (T,) uint8
    lo, hi : (3,) int
        From :func:`check_ijk_box`.

    Returns
    -------
    origins (T', 3) int32, levels (T',) uint8
    """
    o = np.asarray(origins, np.int64).reshape(-1, 3)
    lv = np.asarray(levels, np.uint8).reshape(-1)
    lo = np.asarray(lo, np.int64)
    hi = np.asarray(hi, np.int64)
    out_o, out_l = [], []
    for level in (3, 2, 1):
        sel = lv == level
        if not sel.any():
            continue
        to = o[sel]
        span = TILE_SPANS[level]
        inside = np.all((to >= lo) & (to + span - 1 <= hi), axis=1)
        meets = np.all((to <= hi) & (to + span - 1 >= lo), axis=1)
        out_o.append(to[inside])
        out_l.append(np.full(int(inside.sum()), level, np.uint8))
        cut = to[meets & ~inside]
        if len(cut):  # level 1 is never cut: the box is leaf-aligned
            child, n = TILE_SPANS[level - 1], span // TILE_SPANS[level - 1]
            g = np.arange(n, dtype=np.int64) * child
            off = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
            ch = (cut[:, None, :] + off[None]).reshape(-1, 3)
            ch = ch[np.all((ch <= hi) & (ch + child - 1 >= lo), axis=1)]
            o = np.concatenate([o, ch])
            lv = np.concatenate([lv, np.full(len(ch), level - 1, np.uint8)])
    if not out_o:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.uint8)
    return np.concatenate(out_o).astype(np.int32), np.concatenate(out_l)


def _tiles_for(origins: np.ndarray, span: int) -> tuple[np.ndarray, int]:
    """Tiles of one OpenVDB level that exactly cover nodes of ``span``."""
    level = 3 if span >= TILE_SPANS[3] else 2 if span >= TILE_SPANS[2] else 1
    ts = TILE_SPANS[level]
    n = span // ts
    if n == 1:
        return origins, level
    g = np.arange(n, dtype=np.int64) * ts
    off = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return (origins[:, None, :] + off[None, :, :]).reshape(-1, 3), level


def _children(nodes: np.ndarray, span: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    half = span // 2
    off = np.array([[a, b, c] for a in (0, half) for b in (0, half) for c in (0, half)], np.int64)
    ch = (nodes[:, None, :] + off[None, :, :]).reshape(-1, 3)
    keep = np.all((ch <= hi) & (ch + (half - 1) >= lo), axis=1)
    return ch[keep]


def plan_band(
    bound: Callable[[np.ndarray], np.ndarray],
    *,
    transform: Transform,
    index_lo,
    index_hi,
    reach: float,
    tile_inside: bool = True,
    limit_bytes: int = DEFAULT_LIMIT_BYTES,
) -> BandPlan:
    """Cull the index box ``[index_lo, index_hi]`` down to the leaves near the surface.

    Parameters
    ----------
    bound : callable
        ``bound(xyz)`` for (M, 3) float64 world points returns (M,) float64 values with
        the sign of the true signed distance ``d`` and ``|bound| <= |d|`` (a CSG
        min/max combination of exact distances is such a bound).
    transform : Transform
        Uniform index-to-world map (rotation allowed, one voxel size).
    index_lo, index_hi : (3,) int
        Inclusive index box outside which everything is outside the surface by more
        than ``reach``.
    reach : float
        Band half-width, world units (the level set's background).
    tile_inside : bool
        True: constant inside nodes become tiles. False: they are split down to leaves
        (for a filled interior, whose values vary).
    limit_bytes : int
        Refuse plans whose leaves would need more memory than this.

    Returns
    -------
    BandPlan

    Raises
    ------
    InvalidInputError
        If the transform is not uniform or ``reach`` is not positive.
    ResourceLimitError
        If the leaves would exceed ``limit_bytes``; raised as early as the estimate
        allows, before the finest levels are visited.
    """
    if not transform.is_uniform:
        raise InvalidInputError("plan_band needs a uniform transform (one voxel size)")
    reach = float(reach)
    if not (math.isfinite(reach) and reach > 0.0):
        raise InvalidInputError(f"reach must be a finite positive distance, got {reach}")
    h = transform.voxel_size
    lo = np.asarray(index_lo, np.int64).reshape(3)
    hi = np.asarray(index_hi, np.int64).reshape(3)
    r0 = np.floor_divide(lo, _ROOT)
    r1 = np.floor_divide(hi, _ROOT)
    axes = [np.arange(r0[d], r1[d] + 1, dtype=np.int64) * _ROOT for d in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    span = _ROOT
    tiles_o: list[np.ndarray] = []
    tiles_l: list[np.ndarray] = []
    visits = []
    while True:
        centres = transform.index_to_world(nodes + 0.5 * (span - 1))
        v = np.asarray(bound(centres), dtype=np.float64)
        rho = h * (span - 1) * math.sqrt(3.0) / 2.0
        thr = (rho + reach) * (1.0 + _MARGIN)
        inside = v <= -thr
        split = ~((v >= thr) | inside)
        if tile_inside:
            if inside.any():
                o, lev = _tiles_for(nodes[inside], span)
                tiles_o.append(o)
                tiles_l.append(np.full(len(o), lev, np.uint8))
            n_vol = 0
        else:
            n_vol = int(inside.sum())
            split |= inside
        visits.append((span, int(len(nodes)), int(split.sum())))
        # Surface nodes hold about (span/8)^2 leaves each; inside nodes of a filled
        # interior (span/8)^3. Stop before the finest levels if that cannot fit.
        k = span // LEAF_DIM
        estimate = (int(split.sum()) - n_vol) * k * k + n_vol * k**3
        if estimate * LEAF_BYTES > (1 if span == LEAF_DIM else 4) * limit_bytes:
            raise ResourceLimitError(
                f"the narrow band needs about {estimate * LEAF_BYTES / 2**30:.1f} GiB "
                f"({estimate} leaves of 8^3 voxels at voxel size {h:g}), over the limit of "
                f"{limit_bytes / 2**30:.1f} GiB; use a larger voxel size"
            )
        if span == LEAF_DIM:
            leaves = nodes[split]
            break
        nodes = _children(nodes[split], span, lo, hi)
        span //= 2
    order = np.argsort(block_keys(leaves >> 3), kind="stable")
    leaves = np.ascontiguousarray(leaves[order], dtype=np.int32)
    t_o = np.concatenate(tiles_o) if tiles_o else np.zeros((0, 3), np.int64)
    t_l = np.concatenate(tiles_l) if tiles_l else np.zeros(0, np.uint8)
    for s, t, n in visits:
        logger.debug("span %d: %d nodes tested, %d split", s, t, n)
    return BandPlan(leaves, t_o.astype(np.int32), t_l, tuple(visits))


def merge_tiles(origins, levels) -> tuple[np.ndarray, np.ndarray]:
    """Fold complete sets of equal tiles into their parent tile.

    All tiles given must share one value (inside tiles of a level set do). Where the
    4096 level-1 tiles of a level-2 slot are all present, they become one level-2
    tile; likewise 32768 level-2 tiles become a level-3 tile.

    Parameters
    ----------
    origins : (T, 3) int
    levels : (T,) uint8

    Returns
    -------
    origins (T', 3) int32, levels (T',) uint8
    """
    o = np.asarray(origins, np.int64).reshape(-1, 3)
    lv = np.asarray(levels, np.uint8).reshape(-1)
    for child, parent in ((1, 2), (2, 3)):
        sel = lv == child
        if not sel.any():
            continue
        full = (TILE_SPANS[parent] // TILE_SPANS[child]) ** 3
        shift = int(math.log2(TILE_SPANS[parent]))
        pk = block_keys(o[sel] >> shift)
        uk, inv, cnt = np.unique(pk, return_inverse=True, return_counts=True)
        done = cnt[inv] == full
        if not done.any():
            continue
        new = (o[sel][done] >> shift)[np.unique(inv[done], return_index=True)[1]] << shift
        rest = np.ones(len(o), bool)
        rest[np.flatnonzero(sel)[done]] = False
        o = np.concatenate([o[rest], new])
        lv = np.concatenate([lv[rest], np.full(len(new), parent, np.uint8)])
    return o.astype(np.int32), lv


def compact_leaves(values: np.ndarray, active: np.ndarray, keep: np.ndarray) -> int:
    """Move kept leaves to the front, in place (no second copy of the band).

    Parameters
    ----------
    values : (N, 8, 8, 8) float32 or float64, C-contiguous
    active : (N, 8, 8, 8) bool, C-contiguous
    keep : (N,) bool

    Returns
    -------
    int
        The number kept; use ``values[:count]`` and ``active[:count]``.
    """
    n = values.shape[0]
    return int(_kb.compact_rows(values.reshape(n, -1), active.reshape(n, -1), np.ascontiguousarray(keep, bool)))
