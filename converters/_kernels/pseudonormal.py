"""Sign by the angle-weighted pseudonormal of the closest feature.

Bærentzen & Aanæs, *Signed distance computation using the angle weighted
pseudonormal*, IEEE TVCG 11(3), 2005: for a closed, consistently oriented,
non-self-intersecting mesh, ``p`` is inside exactly when ``(p - c) . n < 0``,
where ``c`` is the closest point and ``n`` the pseudonormal of the feature holding
it: the face normal, the sum of the two face normals of an edge, or the
angle-weighted sum of the face normals around a vertex.
"""

from __future__ import annotations

from distmap.converters._kernels import _mesh_native as _native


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
    return _native.pseudonormal_signs(block_origins, nearest, tris, face_n, edge_n, corner_n)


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
    return _native.feature_normals(vertices, faces, ids, edge_of, n_edges, n_ids)


def with_disagreement(pn, inside, uncertain, *, flip: bool = False):
    """``uncertain`` or where a pseudonormal sign exists and disagrees with ``inside``.

    All (N, 512); ``pn`` int8 (0: none), ``inside`` and ``uncertain`` bool. With
    ``flip`` every pseudonormal sign is read reversed (a mesh wound inward).
    """
    return _native.with_disagreement(pn, inside, uncertain, bool(flip))


def pseudonormal_agreement(pn, inside):
    """``(agree, disagree)``: voxels whose pseudonormal sign agrees / disagrees with ``inside``.

    ``pn`` (N, 512) int8 (0: no sign, not counted), ``inside`` (N, 512) bool.
    """
    return _native.pseudonormal_agreement(pn, inside)
