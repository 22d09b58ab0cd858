"""Hash-table kernels for mesh topology: welding, edge tables, pieces, duplicates.

Thin wrappers of the C++ kernels in ``_cpp_mesh/topology.cpp`` (module ``_mesh_native``);
:class:`distmap.converters._topology.Topology` checks inputs and owns the API.
Sorting-based equivalents (``np.unique`` on void views and edge keys) cost seconds on
meshes of a million triangles; open addressing with linear probing (Knuth, *The Art
of Computer Programming* vol. 3, section 6.4, algorithm L) does each table in one
pass. Every id is numbered in order of first occurrence, so results do not depend on
hashing.
"""

from __future__ import annotations

from distmap.converters._kernels import _mesh_native as _native

def weld(bits):
    """Vertex ids by bit-identical position.

    Parameters
    ----------
    bits : (V, 3) int64
        The float64 coordinates reinterpreted as integers (``-0.0`` made ``+0.0`` first).

    Returns
    -------
    ids : (V,) int64
        Id of each vertex, numbered in order of first occurrence.
    first : (U,) int64
        Index of the first vertex with each id.
    """
    return _native.weld(bits)


def edge_table(ids, keep):
    """Undirected edges of the kept faces, with their use counts per direction.

    Edges are bucketed by their lower vertex id (a vertex has a handful of edges,
    so each bucket is searched linearly): two linear passes, cache-friendly, and
    numbered by ``(lo, first occurrence)``.

    Parameters
    ----------
    ids : (F, 3) int64
        Welded corner ids.
    keep : (F,) bool
        Faces to count (non-degenerate).

    Returns
    -------
    edge_of : (F, 3) int64
        Edge of corners (a, b), (b, c), (c, a) of each face; -1 for faces not kept.
    ends : (E, 2) int64
        ``(lo, hi)`` ids of each edge (``lo < hi``).
    forward, backward : (E,) int64
        Uses from ``lo`` to ``hi`` and from ``hi`` to ``lo``.
    """
    return _native.edge_table(ids, keep)


def face_geometry(vertices, faces):
    """Unit normals (zero for zero-area faces), areas and the signed volume sum.

    Returns
    -------
    unit : (F, 3) float64
    area : (F,) float64
    volume : float
        ``sum a . (b x c) / 6`` (the divergence theorem over the faces).
    """
    return _native.face_geometry(vertices, faces)


def count_pieces(ids, n_ids):
    """Connected pieces through shared vertices (union-find over the corners of every face)."""
    return _native.count_pieces(ids, n_ids)


def duplicate_faces(ids, keep):
    """Kept faces whose corner set repeats an earlier kept face's."""
    return _native.duplicate_faces(ids, keep)


def group_by_key(keys):
    """Stable grouping of int64 keys: what ``np.argsort(keys, kind="stable")`` gives, in O(n).

    Keys are numbered by a hash table, counted, and scattered in input order into
    the slots of their sorted distinct values (a counting sort over the distinct
    keys, which are few next to the pairs).

    Returns
    -------
    unique : (U,) int64
        Distinct keys, ascending.
    starts : (U + 1,) int64
        Group ``u`` is ``order[starts[u]:starts[u + 1]]``.
    order : (n,) int64
        Input positions, grouped by key in ascending key order, ascending within a group.
    """
    return _native.group_by_key(keys)


def triangle_corners(vertices, faces, h):
    """(F, 9) corners ``ax ay az bx by bz cx cy cz`` of each face, divided by ``h`` (to index space)."""
    return _native.triangle_corners(vertices, faces, h)


def centroids(vertices, faces):
    """(F, 3) centroid of each face."""
    return _native.centroids(vertices, faces)


def nearest_within(points, radius):
    """Nearest other point of each point within its own radius.

    A uniform grid of cells twice the largest radius, so only the 27 cells around a
    point's own are searched: for near-coincident points (seams, cracks), not a
    general k-nearest-neighbour query.

    Parameters
    ----------
    points : (P, 3) float64
    radius : (P,) float64
        Search radius of each point, same units; finite, >= 0.

    Returns
    -------
    (P,) int64
        Index of the nearest other point at distance ``<= radius`` (ties to the lowest
        index), or -1 where there is none.
    """
    return _native.nearest_within(points, radius)
