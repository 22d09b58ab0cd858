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


@njit
def feature_normals(vertices, faces, ids, edge_of, n_edges, n_ids):
    """Face, edge and vertex pseudonormals (Bærentzen & Aanæs 2005).

    Parameters
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    ids : (F, 3) int64
        Welded vertex id of each corner (0 .. n_ids - 1).
    edge_of : (F, 3) int64
        Edge index of edges ab, bc, ca of each face (-1 for degenerate faces).
    n_edges, n_ids : int

    Returns
    -------
    face_n : (F, 3) float64
        Unit face normals (zero for zero-area faces).
    edge_n : (F, 3, 3) float64
        Per face edge: the sum of the unit normals of every face on that edge.
    corner_n : (F, 3, 3) float64
        Per face corner: the sum over the faces around that welded vertex of the
        face's angle there (``atan2(|u x v|, u . v)``) times its unit normal.
    """
    f = faces.shape[0]
    face_n = np.zeros((f, 3), np.float64)
    edge_sum = np.zeros((n_edges, 3), np.float64)
    vert_sum = np.zeros((n_ids, 3), np.float64)
    for t in range(f):
        a = faces[t, 0]
        b = faces[t, 1]
        c = faces[t, 2]
        e1x = vertices[b, 0] - vertices[a, 0]
        e1y = vertices[b, 1] - vertices[a, 1]
        e1z = vertices[b, 2] - vertices[a, 2]
        e2x = vertices[c, 0] - vertices[a, 0]
        e2y = vertices[c, 1] - vertices[a, 1]
        e2z = vertices[c, 2] - vertices[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if not ln > 0.0:
            continue
        nx /= ln
        ny /= ln
        nz /= ln
        face_n[t, 0] = nx
        face_n[t, 1] = ny
        face_n[t, 2] = nz
        for e in range(3):
            k = edge_of[t, e]
            if k >= 0:
                edge_sum[k, 0] += nx
                edge_sum[k, 1] += ny
                edge_sum[k, 2] += nz
        for q in range(3):
            p0 = faces[t, q]
            p1 = faces[t, (q + 1) % 3]
            p2 = faces[t, (q + 2) % 3]
            ux = vertices[p1, 0] - vertices[p0, 0]
            uy = vertices[p1, 1] - vertices[p0, 1]
            uz = vertices[p1, 2] - vertices[p0, 2]
            vx = vertices[p2, 0] - vertices[p0, 0]
            vy = vertices[p2, 1] - vertices[p0, 1]
            vz = vertices[p2, 2] - vertices[p0, 2]
            cx = uy * vz - uz * vy
            cy = uz * vx - ux * vz
            cz = ux * vy - uy * vx
            ang = np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), ux * vx + uy * vy + uz * vz)
            i = ids[t, q]
            vert_sum[i, 0] += ang * nx
            vert_sum[i, 1] += ang * ny
            vert_sum[i, 2] += ang * nz
    edge_n = np.zeros((f, 3, 3), np.float64)
    corner_n = np.zeros((f, 3, 3), np.float64)
    for t in range(f):
        for e in range(3):
            k = edge_of[t, e]
            if k >= 0:
                for d in range(3):
                    edge_n[t, e, d] = edge_sum[k, d]
            i = ids[t, e]
            for d in range(3):
                corner_n[t, e, d] = vert_sum[i, d]
    return face_n, edge_n, corner_n


@njit(parallel=True)
def with_disagreement(pn, inside, uncertain):
    """``uncertain`` or where a pseudonormal sign exists and disagrees with ``inside``.

    All (N, 512); ``pn`` int8 (0: none), ``inside`` and ``uncertain`` bool.
    """
    n = pn.shape[0]
    out = np.empty((n, 512), np.bool_)
    for b in prange(n):
        for v in range(512):
            s = pn[b, v]
            out[b, v] = uncertain[b, v] or (s != 0 and (s < 0) != inside[b, v])
    return out
