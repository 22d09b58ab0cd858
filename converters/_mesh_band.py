"""The narrow band of a mesh conversion: which 8^3 blocks the band touches, their
(block, triangle) candidate lists, the block-resolution grid of the empty space around
them, and the interior tiles; with the memory checks that refuse a band too large
before it is built.

:func:`distmap.converters.mesh.mesh_to_sdf` calls these at its band and assembly stages.
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import bvh as _bvh
from distmap.converters._kernels import components as _cc
from distmap.converters._kernels import topology as _tk
from distmap.converters._kernels import triangle_distance as _td
from distmap.errors import ResourceLimitError
from distmap.formats import _grid_kernels as _gk
from distmap.formats.grid import LEAF_DIM

#: Working bytes per voxel of a band block (distances, nearest triangle, regions,
#: union-find, signs, output values and masks, temporaries).
_BYTES_PER_BAND_VOXEL = 56
#: Working bytes per (block, triangle) pair (key, index, sort order and copies).
_BYTES_PER_PAIR = 40
#: Most (block, triangle) candidates of the triangles' band boxes to test for reach
#: (about a minute of work): beyond it the voxel size is far too small for the mesh.
_MAX_BLOCK_TESTS = 4e9
#: Bytes per block of the block-resolution region grid (label, mask, scipy's labels).
_BYTES_PER_GRID_BLOCK = 13


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB"


# -- the band ---------------------------------------------------------------------------
def _block_origins(keys: np.ndarray) -> np.ndarray:
    bias = _gk.KEY_BIAS
    mask = _gk.KEY_MASK
    bits = _gk.KEY_BITS
    b = np.stack([((keys >> (2 * bits)) & mask) - bias, ((keys >> bits) & mask) - bias, (keys & mask) - bias], 1)
    return np.ascontiguousarray(b * LEAF_DIM, dtype=np.int64)


def _spatial_order(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Stable Morton order of triangle centroids (duplicates keep their order)."""
    c = _tk.centroids(v, f)
    lo = c.min(axis=0)
    ext = float(np.max(c.max(axis=0) - lo))
    scale = ((1 << 21) - 1) / ext if ext > 0 else 0.0
    return np.argsort(_td.morton_codes(np.ascontiguousarray(c), lo, scale), kind="stable")


def _band(tris: np.ndarray, width: float, h: float, limit: int, box=None):
    """Exact unsigned distances on every block within ``width`` voxels of a triangle.

    With ``box`` (inclusive ``ijk`` bounds on leaf boundaries) only the blocks inside
    it: each triangle's block range is clipped first, so the pairs (and memory) are
    those of the box, and a block's minimum runs over the same triangles as unclipped.
    """
    lo, hi, blo, bhi = _td.triangle_boxes(tris, width)
    if box is not None:
        blo = np.maximum(blo, box[0] >> 3)
        bhi = np.minimum(bhi, box[1] >> 3)
        miss = (bhi < blo).any(axis=1)
        bhi[miss] = blo[miss] - 1  # no block on any axis: no pairs
    dims = np.maximum((bhi - blo + 1).astype(np.float64), 0.0)
    boxes = float((dims[:, 0] * dims[:, 1] * dims[:, 2]).sum())
    if boxes > _MAX_BLOCK_TESTS:
        raise ResourceLimitError(
            f"the triangles' band boxes span {boxes:.3g} (block, triangle) candidates at voxel size {h:g}, "
            f"over {_MAX_BLOCK_TESTS:.3g}; use a larger voxel size"
        )
    counts = _td.count_block_pairs(blo, bhi, tris, float(width))  # only blocks the band can reach
    pairs = float(counts.sum())
    if pairs * _BYTES_PER_PAIR > limit:
        raise ResourceLimitError(
            f"the band would touch {pairs:.3g} (block, triangle) pairs needing about "
            f"{_gib(pairs * _BYTES_PER_PAIR)} at voxel size {h:g}, over the limit of {_gib(limit)}; "
            "use a larger voxel size"
        )
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    keys, ptris = _td.block_pairs(blo, bhi, offsets, _gk.KEY_BIAS, _gk.KEY_BITS, tris, float(width))
    if not len(keys):  # a clip box the band does not reach
        return (np.zeros(0, np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 512)),
                np.zeros((0, 512), np.int32), (lo, hi))
    ukeys, starts, order = _tk.group_by_key(keys)  # a stable sort by block, in linear time
    del keys
    ptris = ptris[order]
    del order
    n = len(ukeys)
    need = n * 512 * _BYTES_PER_BAND_VOXEL
    if need > limit:
        raise ResourceLimitError(
            f"the band needs about {_gib(need)} ({n} blocks of 8^3 voxels at voxel size {h:g}), "
            f"over the limit of {_gib(limit)}; use a larger voxel size"
        )
    origins = _block_origins(ukeys)
    planes = _td.triangle_planes(tris)
    dist, nearest = _td.band_distance(tris, lo, hi, planes, origins, starts, ptris, width)
    return ukeys, origins, dist, nearest, (lo, hi)


def _block_grid(origins: np.ndarray, limit: int, h: float, box=None):
    """Block-resolution grid of empty-region labels around the band (one-block margin).

    With a clip ``box`` the grid is the box's blocks and nothing else: blocks beyond
    it may hold surface the clipped band does not know of, so they must not join
    regions.
    """
    b = origins >> 3
    if box is not None:
        glo = box[0] >> 3
        ghi = box[1] >> 3
    else:
        glo = b.min(0) - 1
        ghi = b.max(0) + 1
    shape = tuple(int(x) for x in ghi - glo + 1)
    cells = float(np.prod(shape, dtype=np.float64))
    if cells * _BYTES_PER_GRID_BLOCK > limit:
        raise ResourceLimitError(
            f"the block grid around the band needs about {_gib(cells * _BYTES_PER_GRID_BLOCK)} "
            f"({shape[0]}x{shape[1]}x{shape[2]} blocks at voxel size {h:g}), over the limit of {_gib(limit)}"
        )
    band = np.zeros(shape, bool)
    band[tuple((b - glo).T)] = True
    labels, n_empty = _cc.label_6(~band)
    grid = labels.astype(np.int32) - 1  # band blocks -> -1, empty regions 0..n-1
    return grid, glo, int(n_empty)


def _enclosing_caps(caps, tris: np.ndarray, tree, h: float):
    """``caps``, or None where a loop's fan lies on the faces (most of its triangles'
    centroids within 1e-3 voxel of them).

    A flat open sheet's fan lies in the sheet, and a soup triangle's fan is the
    triangle: they close no volume, so the capped regions would separate nothing and
    :func:`~distmap.converters._sign.uncap` would evaluate the whole band one voxel
    at a time; such meshes keep the seeds.
    """
    c = caps.vertices[caps.faces].mean(axis=1) / h
    d2, _ = _bvh.nearest_triangles(np.ascontiguousarray(c), tris, *tree, 1e-3)
    on = d2 < 1e-6
    if (np.bincount(caps.loop, on, minlength=caps.loops) > 0.5 * np.bincount(caps.loop, minlength=caps.loops)).any():
        return None
    return caps


def _inside_tiles(block_coords: np.ndarray):
    """Level-1 tiles at the given block coordinates, folded into level 2/3 where complete."""
    from distmap.converters._band import merge_tiles

    if not len(block_coords):
        return np.zeros((0, 3), np.int32), np.zeros(0, np.uint8)
    return merge_tiles(block_coords * LEAF_DIM, np.ones(len(block_coords), np.uint8))
