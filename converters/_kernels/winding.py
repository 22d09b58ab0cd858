"""Generalized winding numbers, exact and fast.

The winding number of a point ``q`` with respect to oriented triangles is the sum
of their signed solid angles over ``4 pi`` (Jacobson, Kavan & Sorkine-Hornung,
*Robust inside-outside segmentation using generalized winding numbers*, ACM TOG
32(4), 2013). The solid angle of one triangle is Van Oosterom & Strackee's formula
(*The solid angle of a plane triangle*, IEEE TBME 30(2), 1983).

:func:`fast_winding_numbers` evaluates it hierarchically (Barill, Dickson, Schmidt,
Levin & Jacobson, *Fast winding numbers for soups and clouds*, ACM TOG 37(4),
2018): a node of the hierarchy far from ``q`` (distance over ``beta`` times its
radius) is replaced by its dipole expansion to second order (the area vector
``N = sum a_i n_i`` and the first moment ``M = sum a_i (c_i - p) n_i^T`` about its
area centroid ``p``); near nodes are summed exactly. The expansion is exact for
the node's flat triangles to the order taken, and the error decays as
``(r / |q - p|)^3``.
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _mesh_native as _native

INV_4PI = 1.0 / (4.0 * np.pi)


def exact_winding_numbers(points, tris):
    """Winding number at each point by summing every triangle: (M,) float64."""
    return _native.exact_winding_numbers(points, tris)


def winding_reaches(points, tris, level):
    """``abs(exact_winding_numbers(points, tris)) >= level``, bit for bit, faster.

    The sums are taken as in :func:`cap_classes`' fast path (AVX2, a proven bound on
    their distance from the scalar sums); only points whose interval straddles
    ``level`` are summed as :func:`exact_winding_numbers` sums them.

    Returns
    -------
    (M,) bool
    """
    return _native.winding_reaches(points, tris, float(level))


def winding_moments(tris, node_lo, node_hi, child, start, count, order):
    """Per-node expansion data for :func:`fast_winding_numbers`.

    Returns
    -------
    centre : (M, 3) float64
        Area-weighted centroid (box centre for zero total area).
    radius : (M,) float64
        Distance from ``centre`` to the farthest box corner.
    normal : (M, 3) float64
        Sum of area vectors ``a_i n_i``.
    moment : (M, 3, 3) float64
        ``sum a_i (c_i - centre) n_i^T``.
    """
    return _native.winding_moments(tris, node_lo, node_hi, child, start, count, order)


def fast_winding_numbers(points, tris, child, start, count, order, centre, radius, normal, moment, beta):
    """Winding number at each point, hierarchically (Barill et al. 2018).

    Parameters
    ----------
    points : (M, 3) float64
    tris : (F, 9) float64
    child, start, count, order
        From :func:`distmap.converters._kernels.bvh.build_bvh`.
    centre, radius, normal, moment
        From :func:`winding_moments`.
    beta : float
        A node is expanded when ``|q - centre| > beta * radius`` (2 in the paper).

    Returns
    -------
    (M,) float64
    """
    leaf_tris, node = _native.pack_winding_tree(tris, order, centre, radius, normal, moment)
    return _native.fast_winding_packed(points, leaf_tris, child, start, count, node, beta)


def pack_winding_tree(tris, order, centre, radius, normal, moment):
    """``(leaf_tris (F, 9), node (M, 16))`` for :func:`fast_winding_packed`.

    One cache line pair per node and the triangles in leaf order: a traversal reads
    what it needs contiguously (about 230 nodes and 45 triangles a point).
    """
    return _native.pack_winding_tree(tris, order, centre, radius, normal, moment)



def fast_winding_packed(points, leaf_tris, child, start, count, node, beta):
    """:func:`fast_winding_numbers` on :func:`pack_winding_tree`'s arrays: nodes
    ``(M, 16)`` (centre, radius, area vector, moment ``M[i, j]`` at ``7 + 3 i + j``),
    triangles in leaf order."""
    return _native.fast_winding_packed(points, leaf_tris, child, start, count, node, beta)


def block_gradient_bounds(block_origins, segments, weights, enough):
    """Upper bound on ``|grad w|`` over each 8^3 block, from the mesh's open edges.

    The gradient of a surface's solid angle is the Biot-Savart field of its boundary
    curve (the magnetic scalar potential of a current loop): interior edges of a
    consistently oriented mesh cancel, and what remains are the oriented edges whose
    faces do not pair up, each ``net`` times. So ``grad w(p)`` is the field of those
    segments over ``4 pi``, computed exactly at a centre ``c``; around it the field can
    grow by at most ``r * sum_e 3 net_e |e| / (4 pi d_e^3)`` (its derivative bound,
    ``r`` the distance from ``c`` to the farthest voxel centre, ``d_e`` the least
    distance from those voxels to the edge). The block's centre is tried first; where
    that bound exceeds ``enough``, the eight 4^3 octants are bounded separately (their
    maximum is tighter) and the smaller of the two bounds is kept.

    Parameters
    ----------
    block_origins : (N, 3) int64
    segments : (E, 6) float64
        Oriented open edges in index space, ``ax ay az bx by bz``.
    weights : (E,) float64
        ``net`` of each edge.
    enough : float
        A bound below this needs no refinement.

    Returns
    -------
    (N,) float64
        Bound per voxel step on the box of voxel centres ``[o, o + 7]^3``; ``inf``
        where an open edge comes within a voxel of it.
    """
    return _native.block_gradient_bounds(block_origins, segments, weights, enough)


def box_gradient_bounds(centres, half, segments, weights):
    """Upper bound on ``|grad w|`` over boxes of voxel centres, from the open edges.

    As :func:`block_gradient_bounds` (the field at the centre plus its derivative
    bound times the radius) for boxes of any size, without refinement.

    Parameters
    ----------
    centres : (M, 3) float64
        Box centres in index space.
    half : float
        Distance from a centre to its box's farthest voxel centre.
    segments : (E, 6) float64
    weights : (E,) float64

    Returns
    -------
    (M,) float64
        Bound per voxel step; ``inf`` where an open edge comes within a voxel of the box.
    """
    return _native.box_gradient_bounds(centres, half, segments, weights)


def cell_gradient_bounds(block_origins, segments, weights, cell):
    """(N, (8 / cell)^3) bounds on ``|grad w|`` over each block's ``cell^3`` cells.

    As :func:`block_gradient_bounds` per cell (``cell`` 4 or 2): cell ``q = (i * m + j)
    * m + k`` for cell coordinates ``i = x // cell`` etc., ``m = 8 // cell``; ``inf``
    where an open edge comes within a voxel of the cell's voxel centres.
    """
    return _native.cell_gradient_bounds(block_origins, segments, weights, cell)


def cap_winding_bounds(centres, half, ball_centre, ball_radius, area):
    """Upper bound on ``|w|`` of a set of surfaces over boxes of points.

    A surface of area ``A`` at distance at least ``d`` from ``q`` subtends a solid
    angle of at most ``A / d^2`` (the integrand of the solid angle is at most
    ``1 / |x - q|^2``); surface ``k`` lies in the ball ``(ball_centre[k],
    ball_radius[k])``, so every point within ``half`` of a box centre ``c`` is at
    least ``|c - ball_centre[k]| - ball_radius[k] - half`` from it.

    Parameters
    ----------
    centres : (M, 3) float64
        Box centres, index space.
    half : float
        Distance from a centre to its box's farthest point (0 for points).
    ball_centre : (L, 3) float64
    ball_radius, area : (L,) float64
        Index space (voxels, voxels^2).

    Returns
    -------
    (M,) float64
        Bound on ``|sum_k w_k|``; ``inf`` where a ball comes within ``half`` of the centre.
    """
    return _native.cap_winding_bounds(centres, half, ball_centre, ball_radius, area)


def cap_intervals(centres, half, tris, start):
    """Every cap's summed winding number at ball centres, with a bound over each ball.

    As :func:`cap_classes` bounds its boxes: ``w`` at the centre exactly, and the
    Biot-Savart bound on ``|grad w|`` from the caps' boundary loops times ``half``.

    Parameters
    ----------
    centres : (M, 3) float64
        Ball centres, index space.
    half : float
        Ball radius, voxels.
    tris : (C, 9) float64
        Cap triangles grouped by cap, index space; corners 0 and 1 are the boundary edge.
    start : (L + 1,) int64
        Cap ``k`` owns ``tris[start[k]:start[k + 1]]``.

    Returns
    -------
    w : (M,) float64
        Signed sum of the caps' winding numbers at each centre.
    r : (M,) float64
        ``|w(p) - w(centre)| <= r`` for every ``p`` within ``half``; ``inf`` where the
        ball meets a cap or comes within a voxel of a cap's boundary.
    """
    return _native.cap_intervals(np.ascontiguousarray(centres, np.float64), float(half),
                                 np.ascontiguousarray(tris, np.float64), np.ascontiguousarray(start, np.int64))


def cap_classes(block_origins, blocks, dist, tris, start, ball_centre, ball_radius, area, lo, hi, *, exact=False):
    """Where the winding number of hole caps may exceed ``lo`` and reach ``hi``, per voxel.

    Interval arithmetic from the centre of a ball that misses every cap: ``w`` there
    exactly, plus the Biot-Savart bound on ``|grad w|`` from the caps' boundary loops
    (``edge_field`` in ``_cpp_mesh/winding.cpp``) times the radius; a block first, then halves of undecided
    boxes down to single voxels, which are summed exactly. The ``lo`` test is only
    needed where a voxel is in the band (finite ``dist``): elsewhere only the sign
    (``hi``) matters. Per block, caps whose ball bound (:func:`cap_winding_bounds`) is
    below 1e-4 enter as that bound, and caps whose own interval over the block is
    narrower than 0.01 as that interval; only the others are summed in smaller boxes.

    The sums that decide each box and voxel are first taken four triangles (or edges)
    at a time (AVX2, where the CPU has it): the solid angles with a rational arctangent
    (Cephes, Moshier 1989) instead of the C library's, every term's ``det`` and ``den``
    being the scalar ones bit for bit, and the boxes' Biot-Savart radii with the scalar
    operations per edge in another summation order. Each fast sum is within a proven
    bound of the scalar one (``fast_sum_gap``, ``fast_radius`` in
    ``_cpp_mesh/winding.cpp``); every comparison is monotone in the sums, so it is made
    at the corners of their intervals, and only where the corners disagree are the
    scalar sums taken. Whether a box meets a cap is tested exactly, only for the
    triangles whose distance lower bound (plane and edge half-spaces) does not clear
    it. The output is the scalar code's, bit for bit (``exact=True`` runs only that).

    Parameters
    ----------
    block_origins : (N, 3) int64
    blocks : (B,) int64
        Blocks to classify.
    dist : (N, 512) float64
        Band distances (``inf`` beyond the band).
    tris : (C, 9) float64
        Cap triangles grouped by cap, index space; corners 0 and 1 are the boundary edge.
    start : (L + 1,) int64
        Cap ``k`` owns ``tris[start[k]:start[k + 1]]``.
    ball_centre : (L, 3) float64
    ball_radius, area : (L,) float64
    lo, hi : float
    exact : bool
        Only the scalar sums (the reference the fast path is proven equal to).

    Returns
    -------
    (B, 512) uint8
        Bit 0: ``|w|`` may exceed ``lo`` (band voxels only); bit 1: ``|w|`` may reach ``hi``.
    """
    return _native.cap_classes(block_origins, blocks, dist, tris, start, ball_centre, ball_radius, area, lo, hi,
                               exact)
