"""Sign by the angle-weighted pseudonormal of the closest feature.

Bærentzen & Aanæs, *Signed distance computation using the angle weighted
pseudonormal*, IEEE TVCG 11(3), 2005: for a closed, consistently oriented,
non-self-intersecting mesh, ``p`` is inside exactly when ``(p - c) . n < 0``,
where ``c`` is the closest point and ``n`` the pseudonormal of the feature holding
it: the face normal, the sum of the two face normals of an edge, or the
angle-weighted sum of the face normals around a vertex.
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange
from distmap.converters._kernels.triangle_distance import (
    REGION_EDGE_AB,
    REGION_FACE,
    REGION_VERTEX_A,
    REGION_VERTEX_C,
    closest_point_triangle,
)


@njit
def _sign_at(px, py, pz, t, tris, face_n, edge_n, corner_n):
    tr = tris[t]
    d2, region, v, w = closest_point_triangle(px, py, pz, tr[0], tr[1], tr[2], tr[3], tr[4],
                                              tr[5], tr[6], tr[7], tr[8])
    if d2 == 0.0:
        return 0  # on the surface: no side
    cx = tr[0] + v * (tr[3] - tr[0]) + w * (tr[6] - tr[0])
    cy = tr[1] + v * (tr[4] - tr[1]) + w * (tr[7] - tr[1])
    cz = tr[2] + v * (tr[5] - tr[2]) + w * (tr[8] - tr[2])
    if region == REGION_FACE:
        nx, ny, nz = face_n[t, 0], face_n[t, 1], face_n[t, 2]
    elif region <= REGION_VERTEX_C:
        c = region - REGION_VERTEX_A
        nx, ny, nz = corner_n[t, c, 0], corner_n[t, c, 1], corner_n[t, c, 2]
    else:
        e = region - REGION_EDGE_AB
        nx, ny, nz = edge_n[t, e, 0], edge_n[t, e, 1], edge_n[t, e, 2]
    s = (px - cx) * nx + (py - cy) * ny + (pz - cz) * nz
    if s < 0.0:
        return -1
    if s > 0.0:
        return 1
    return 0


@njit(parallel=True)
def pseudonormal_signs(block_origins, nearest, tris, face_n, edge_n, corner_n):
    """Sign of each band voxel from the pseudonormal of its nearest triangle's feature.

    Parameters
    ----------
    block_origins : (N, 3) int64
    nearest : (N, 512) int32
        Nearest triangle per voxel, -1 where none was found.
    tris : (F, 9) float64
        Triangles in index space.
    face_n : (F, 3) float64
        Unit face normals (zero for zero-area faces).
    edge_n : (F, 3, 3) float64
        Pseudonormal of edge ``e`` of face ``f`` (edges ab, bc, ca).
    corner_n : (F, 3, 3) float64
        Pseudonormal of the vertex at corner ``c`` of face ``f``.

    Returns
    -------
    (N, 512) int8
        -1 inside, +1 outside, 0 where undecided (no nearest triangle, or the
        voxel centre lies on the surface).
    """
    n = block_origins.shape[0]
    out = np.zeros((n, 512), np.int8)
    for b in prange(n):
        for off in range(512):
            t = nearest[b, off]
            if t < 0:
                continue
            px = float(block_origins[b, 0] + (off >> 6))
            py = float(block_origins[b, 1] + ((off >> 3) & 7))
            pz = float(block_origins[b, 2] + (off & 7))
            out[b, off] = _sign_at(px, py, pz, t, tris, face_n, edge_n, corner_n)
    return out


@njit(parallel=True)
def pseudonormal_signs_at(points, nearest, tris, face_n, edge_n, corner_n):
    """Same as :func:`pseudonormal_signs` for (M, 3) points with known nearest triangles: (M,) int8."""
    m = points.shape[0]
    out = np.zeros(m, np.int8)
    for p in prange(m):
        t = nearest[p]
        if t >= 0:
            out[p] = _sign_at(points[p, 0], points[p, 1], points[p, 2], t, tris, face_n, edge_n, corner_n)
    return out
