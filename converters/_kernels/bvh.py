"""A bounding-volume hierarchy over triangles and the queries that walk it.

Built top-down by splitting each node's triangles at the midpoint of the longest
axis of their centroids (falling back to an equal split when all centroids lie on
one side), as in Wald, *On fast construction of SAH-based bounding volume
hierarchies* (IEEE RT 2007), without the cost model. Children follow their parent
in the node arrays, so a reverse sweep visits children before parents.

Queries (all in the triangles' coordinates):

* :func:`nearest_triangles`: exact closest triangle, best-first with box pruning.
* :func:`ray_parity_votes`: ray-crossing counts along fixed directions
  (the Jordan-curve parity test; Möller & Trumbore, *Fast, minimum storage
  ray-triangle intersection*, JGT 2(1), 1997).
* :func:`self_intersecting`: triangles that cross another triangle that is not a
  topological neighbour (edge-triangle tests after box overlap).
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _mesh_native as _native

#: Depth limit of :func:`build_bvh` (its traversal stacks hold 256 nodes).
MAX_DEPTH = 60


def build_bvh(lo, hi, leaf_size):
    """Build the hierarchy over (F, 3) triangle boxes.

    Returns
    -------
    node_lo, node_hi : (M, 3) float64
        Node boxes.
    child : (M,) int32
        Index of the first child (the second is ``child + 1``), -1 for leaves.
    start, count : (M,) int64
        Leaf ``m`` holds ``order[start[m]:start[m] + count[m]]``.
    order : (F,) int32
        Triangle indices grouped by leaf.
    """
    return _native.build_bvh(lo, hi, leaf_size)


def triangle_bvh(tris, leaf_size=8):
    """:func:`build_bvh` over the boxes of (F, 9) triangles ``ax ay az bx by bz cx cy cz``."""
    t3 = tris.reshape(-1, 3, 3)
    a, b, c = t3[:, 0], t3[:, 1], t3[:, 2]
    # Corner by corner (what t3.min(1) gives, exactly), 20x quicker than a reduction over
    # the short axis.
    return build_bvh(np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c), leaf_size)


def nearest_triangles(points, tris, node_lo, node_hi, child, start, count, order, upper):
    """Exact nearest triangle to each point.

    Parameters
    ----------
    points : (M, 3) float64
    tris : (F, 9) float64
    node_lo, node_hi, child, start, count, order
        From :func:`build_bvh`.
    upper : float
        Only distances below ``upper`` are searched (``inf`` for no limit).

    Returns
    -------
    d2 : (M,) float64
        Squared distance (``upper**2`` where nothing is nearer).
    nearest : (M,) int32
        Triangle index (lowest index among ties), -1 where nothing is nearer.
    """
    return _native.nearest_triangles(points, tris, node_lo, node_hi, child, start, count, order, upper)


def renearest_band(dist, nearest, block_origins, first, tris, node_lo, node_hi, child, start, count, order, upper):
    """In place: band voxels nearest to a triangle ``first`` or beyond take their nearest of ``tris``.

    The voxel-by-voxel :func:`nearest_triangles` at those voxels' centres, written
    back: the distance (``inf`` where nothing is nearer than ``upper``) and the
    triangle (-1 there), without the points' arrays.

    Parameters
    ----------
    dist : (N, 512) float64, C-contiguous, written
        Distance in voxels.
    nearest : (N, 512) int32, C-contiguous, written
        Nearest triangle; voxels with ``nearest >= first`` are redone.
    block_origins : (N, 3) int64
        ``ijk`` of each block's minimum corner.
    first : int
        First index of the triangles to replace (the caps after the faces).
    tris : (F, 9) float64
        The triangles to search (index space), with their tree from :func:`build_bvh`.
    upper : float
        Only distances below ``upper`` are searched.

    Returns
    -------
    int
        The number of voxels redone.
    """
    return _native.renearest_band(dist, nearest, block_origins, int(first), tris, node_lo, node_hi, child, start,
                                  count, order, float(upper))


def ray_parity_votes(points, directions, tris, node_lo, node_hi, child, start, count, order):
    """Number of rays (of ``directions``) from each point that cross the mesh an odd number of times.

    Parameters
    ----------
    points : (M, 3) float64
    directions : (R, 3) float64
        Ray directions (need not be unit).

    Returns
    -------
    (M,) int32
        Odd-crossing rays per point, 0..R.
    """
    return _native.ray_parity_votes(points, directions, tris, node_lo, node_hi, child, start, count, order)


def self_intersecting(tris, ids, node_lo, node_hi, child, start, count, order):
    """Flag triangles that cross another triangle they share no edge with.

    Parameters
    ----------
    tris : (F, 9) float64
    ids : (F, 3) int64
        Corner vertex ids after merging coincident positions.

    Returns
    -------
    (F,) bool
        True where the triangle crosses another one (edge through interior), not
        counting zero-area triangles, pairs sharing an edge, or contact only at a
        shared vertex. Coplanar overlaps are not detected.
    """
    return _native.self_intersecting(tris, ids, node_lo, node_hi, child, start, count, order)


def any_self_intersection(tris, ids, node_lo, node_hi, child, start, count, order) -> bool:
    """``self_intersecting(...).any()``, testing each pair once and stopping at the first."""
    return _native.any_self_intersection(tris, ids, node_lo, node_hi, child, start, count, order)
