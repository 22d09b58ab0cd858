"""Exact point-triangle distance and the narrow-band distance kernel.

Thin wrappers of the C++ kernels in ``_cpp_mesh/`` (module ``_mesh_native``): contiguous
arrays of fixed dtypes in, arrays out, the GIL released; the wrapper in
:mod:`distmap.converters.mesh` checks inputs and owns the API.

* ``closest_point_triangle`` (``_cpp_mesh/geometry.h``, :func:`closest_points` here):
  Ericson's closest point on a triangle by Voronoi regions (C. Ericson, *Real-Time
  Collision Detection*, Morgan Kaufmann 2005, section 5.1.5), with degenerate
  triangles (zero area) handled as their three edges (section 5.1.2, closest point
  on a segment).
* :func:`band_distance`: for every 8^3 leaf block, the triangles whose band box
  touches it, and within the block only the voxels inside each triangle's band
  box: the scan-conversion scheme of OpenVDB's ``meshToVolume`` (Museth, *VDB*,
  ACM TOG 32(3), 2013, section 6). Blocks are the unit of parallel work, so each
  voxel's minimum is owned by one thread and no atomic or lock is needed; ties
  go to the lower triangle index, so the result does not depend on the thread
  count or the order of the triangles.

All coordinates are in index space (voxel units, voxel centres at integers).
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _mesh_native as _native

# Feature of a triangle that holds the closest point (Ericson's Voronoi regions).
REGION_FACE = 0
REGION_VERTEX_A = 1
REGION_VERTEX_B = 2
REGION_VERTEX_C = 3
REGION_EDGE_AB = 4
REGION_EDGE_BC = 5
REGION_EDGE_CA = 6


def closest_points(points, tris):
    """Closest feature of given triangles to given points.

    Parameters
    ----------
    points : (M, 3) float64
    tris : (M, 9) float64
        Triangle ``m`` as ``ax ay az bx by bz cx cy cz``.

    Returns
    -------
    d2 : (M,) float64
    region : (M,) int8
    vw : (M, 2) float64
    """
    return _native.closest_points(points, tris)


def triangle_planes(tris):
    """Unit normal and offset ``(nx, ny, nz, n.a)`` per triangle, for plane-distance bounds.

    Triangles whose smallest corner sine is below 1e-4 get zeros (no bound): their
    computed normal carries a relative error of about ``eps / sin``, which would make
    the bound unsafe. (F, 9) float64 in, (F, 4) float64 out.
    """
    return _native.triangle_planes(tris)


#: Centre of an 8^3 block to its farthest voxel centre, voxels.
BLOCK_REACH = 3.5 * np.sqrt(3.0)


def triangle_boxes(tris, width):
    """Each triangle's bounding box and the blocks its band box touches.

    Parameters
    ----------
    tris : (F, 9) float64
        Triangles in index space.
    width : float
        Band width, voxels.

    Returns
    -------
    lo, hi : (F, 3) float64
        Corner-wise minimum and maximum.
    block_lo, block_hi : (F, 3) int64
        Inclusive 8^3 block range of the box grown by ``width``:
        ``ceil(lo - width) >> 3`` and ``floor(hi + width) >> 3``.
    """
    return _native.triangle_boxes(tris, float(width))


def count_block_pairs(block_lo, block_hi, tris, width):
    """Number of 8^3 blocks of each triangle's band box its band can reach: (F,) int64.

    Boxes of at most 8 blocks are counted whole (testing them costs more than
    the pairs); larger ones keep the blocks whose centre lies within ``width +
    BLOCK_REACH`` of the triangle.
    """
    return _native.count_block_pairs(block_lo, block_hi, tris, width)


def block_pairs(block_lo, block_hi, offsets, key_bias, key_bits, tris, width):
    """(block key, triangle) pairs for the blocks :func:`count_block_pairs` counts.

    Parameters
    ----------
    block_lo, block_hi : (F, 3) int64
        Inclusive block ranges.
    offsets : (F + 1,) int64
        Exclusive prefix sum of :func:`count_block_pairs`.
    key_bias, key_bits : int
        Block key packing of :mod:`distmap.formats.grid`.
    tris : (F, 9) float64
    width : float
        Band width, voxels (the same as given to :func:`count_block_pairs`).

    Returns
    -------
    keys : (P,) int64
    tris : (P,) int32
    """
    return _native.block_pairs(block_lo, block_hi, offsets, key_bias, key_bits, tris, width)


def band_distance(tris, tri_lo, tri_hi, planes, block_origins, starts, pair_tris, width, *, vector=True):
    """Exact unsigned distance to the nearest triangle for the voxels of each block.

    Parameters
    ----------
    tris : (F, 9) float64
        Triangles in index space, ``ax ay az bx by bz cx cy cz``.
    tri_lo, tri_hi : (F, 3) float64
        Each triangle's bounding box (not expanded).
    planes : (F, 4) float64
        From :func:`triangle_planes` (only used as a lower bound).
    block_origins : (N, 3) int64
        ``ijk`` of each block's minimum corner (multiples of 8).
    starts : (N + 1,) int64
        Block ``n`` owns ``pair_tris[starts[n]:starts[n + 1]]``.
    pair_tris : (P,) int32
        Triangles whose band box touches each block, grouped by block.
    width : float
        Band width in voxels; voxels at or beyond it keep ``inf``.
    vector : bool
        Four voxels of a row at once where the CPU has AVX2 (x86-64); False: the scalar
        loop everywhere. The results are bit for bit the same (the tests compare them).

    Returns
    -------
    dist : (N, 512) float64
        Unsigned distance in voxels (``inf`` at or beyond ``width``), offset ``x*64 + y*8 + z``.
    nearest : (N, 512) int32
        Index of the nearest triangle (lowest index among ties), -1 beyond ``width``.
    """
    return _native.band_distance(tris, tri_lo, tri_hi, planes, block_origins, starts, pair_tris, width, bool(vector))


def morton_codes(points, lo, scale):
    """63-bit Morton codes of (M, 3) points quantised as ``(p - lo) * scale`` (clamped to 21 bits)."""
    return _native.morton_codes(points, lo, scale)
