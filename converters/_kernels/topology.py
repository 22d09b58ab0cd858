"""Hash-table kernels for mesh topology: welding, edge tables, pieces, duplicates.

Pure numba kernels of contiguous arrays; :class:`distmap.converters._topology.Topology`
checks inputs and owns the API. Sorting-based equivalents (``np.unique`` on
void views and edge keys) cost seconds on meshes of a million triangles; open
addressing with linear probing (Knuth, *The Art of Computer Programming* vol. 3,
section 6.4, algorithm L) does each table in one pass. Every id is numbered in
order of first occurrence, so results do not depend on hashing.
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange

_MIX = np.uint64(0x9E3779B97F4A7C15)  # 2^64 / golden ratio (Fibonacci hashing)


@njit
def _capacity(n):
    cap = 16
    while cap < 2 * n:
        cap *= 2
    return cap


@njit
def _hash3(a, b, c, mask):
    h = np.uint64(a) * _MIX
    h = (h ^ (h >> np.uint64(29)) ^ np.uint64(b)) * _MIX
    h = (h ^ (h >> np.uint64(29)) ^ np.uint64(c)) * _MIX
    return np.int64((h ^ (h >> np.uint64(32))) & np.uint64(mask))


@njit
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
    n = bits.shape[0]
    cap = _capacity(n)
    mask = cap - 1
    table = np.full(cap, -1, np.int64)
    ids = np.empty(n, np.int64)
    first = np.empty(n, np.int64)
    nu = 0
    for i in range(n):
        a = bits[i, 0]
        b = bits[i, 1]
        c = bits[i, 2]
        h = _hash3(a, b, c, mask)
        while True:
            j = table[h]
            if j < 0:
                table[h] = i
                ids[i] = nu
                first[nu] = i
                nu += 1
                break
            if bits[j, 0] == a and bits[j, 1] == b and bits[j, 2] == c:
                ids[i] = ids[j]
                break
            h = (h + 1) & mask
    return ids, first[:nu].copy()


@njit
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
    f = ids.shape[0]
    n = 0
    for t in range(f):
        for c in range(3):
            n = max(n, ids[t, c] + 1)
    start = np.zeros(n + 1, np.int64)
    for t in range(f):
        if keep[t]:
            for e in range(3):
                start[min(ids[t, e], ids[t, (e + 1) % 3]) + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:n].copy()
    slot = np.empty(start[n], np.int64)  # corner index 3 t + e, bucketed by lo
    for t in range(f):
        if keep[t]:
            for e in range(3):
                lo = min(ids[t, e], ids[t, (e + 1) % 3])
                slot[fill[lo]] = 3 * t + e
                fill[lo] += 1
    edge_of = np.full((f, 3), -1, np.int64)
    ends = np.empty((start[n], 2), np.int64)
    fwd = np.zeros(start[n], np.int64)
    bwd = np.zeros(start[n], np.int64)
    ne = 0
    for lo in range(n):
        first = ne
        for q in range(start[lo], start[lo + 1]):
            t = slot[q] // 3
            e = slot[q] % 3
            u = ids[t, e]
            v = ids[t, (e + 1) % 3]
            hi = max(u, v)
            j = first
            while j < ne and ends[j, 1] != hi:
                j += 1
            if j == ne:
                ends[ne, 0] = lo
                ends[ne, 1] = hi
                ne += 1
            edge_of[t, e] = j
            if u < v:
                fwd[j] += 1
            else:
                bwd[j] += 1
    return edge_of, ends[:ne].copy(), fwd[:ne].copy(), bwd[:ne].copy()


@njit(parallel=True)
def face_geometry(vertices, faces):
    """Unit normals (zero for zero-area faces), areas and the signed volume sum.

    Returns
    -------
    unit : (F, 3) float64
    area : (F,) float64
    volume : float
        ``sum a . (b x c) / 6`` (the divergence theorem over the faces).
    """
    f = faces.shape[0]
    unit = np.zeros((f, 3), np.float64)
    area = np.empty(f, np.float64)
    vol = np.empty(f, np.float64)
    for t in prange(f):
        a = vertices[faces[t, 0]]
        b = vertices[faces[t, 1]]
        c = vertices[faces[t, 2]]
        e1x = b[0] - a[0]
        e1y = b[1] - a[1]
        e1z = b[2] - a[2]
        e2x = c[0] - a[0]
        e2y = c[1] - a[1]
        e2z = c[2] - a[2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if ln > 0.0:
            unit[t, 0] = nx / ln
            unit[t, 1] = ny / ln
            unit[t, 2] = nz / ln
        area[t] = 0.5 * ln
        vol[t] = (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])
                  + a[2] * (b[0] * c[1] - b[1] * c[0]))
    return unit, area, vol.sum() / 6.0


@njit
def _find(parent, x):
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:  # path compression
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@njit
def count_pieces(ids, n_ids):
    """Connected pieces through shared vertices (union-find over the corners of every face)."""
    parent = np.arange(n_ids)
    used = np.zeros(n_ids, np.bool_)
    for t in range(ids.shape[0]):
        a = _find(parent, ids[t, 0])
        used[ids[t, 0]] = True
        for c in range(1, 3):
            used[ids[t, c]] = True
            b = _find(parent, ids[t, c])
            if a != b:
                if a < b:
                    parent[b] = a
                else:
                    parent[a] = b
                    a = b
    pieces = 0
    for i in range(n_ids):
        if used[i] and _find(parent, i) == i:
            pieces += 1
    return pieces


@njit
def duplicate_faces(ids, keep):
    """Kept faces whose corner set repeats an earlier kept face's."""
    f = ids.shape[0]
    cap = _capacity(f)
    mask = cap - 1
    table = np.full(cap, -1, np.int64)
    key = np.empty((f, 3), np.int64)
    dup = 0
    for t in range(f):
        if not keep[t]:
            continue
        a = ids[t, 0]
        b = ids[t, 1]
        c = ids[t, 2]
        if a > b:
            a, b = b, a
        if b > c:
            b, c = c, b
        if a > b:
            a, b = b, a
        key[t, 0] = a
        key[t, 1] = b
        key[t, 2] = c
        h = _hash3(a, b, c, mask)
        while True:
            j = table[h]
            if j < 0:
                table[h] = t
                break
            if key[j, 0] == a and key[j, 1] == b and key[j, 2] == c:
                dup += 1
                break
            h = (h + 1) & mask
    return dup


@njit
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
    n = keys.shape[0]
    cap = _capacity(n)
    mask = cap - 1
    table = np.full(cap, -1, np.int64)
    first_of = np.empty(n, np.int64)  # distinct key -> first position
    gid = np.empty(n, np.int64)
    nu = 0
    for i in range(n):
        k = keys[i]
        h = _hash3(k, 0, 0, mask)
        while True:
            j = table[h]
            if j < 0:
                table[h] = nu
                first_of[nu] = i
                gid[i] = nu
                nu += 1
                break
            if keys[first_of[j]] == k:
                gid[i] = j
                break
            h = (h + 1) & mask
    uk = np.empty(nu, np.int64)
    for u in range(nu):
        uk[u] = keys[first_of[u]]
    rank_order = np.argsort(uk)
    rank = np.empty(nu, np.int64)
    for r in range(nu):
        rank[rank_order[r]] = r
    starts = np.zeros(nu + 1, np.int64)
    for i in range(n):
        starts[rank[gid[i]] + 1] += 1
    for r in range(nu):
        starts[r + 1] += starts[r]
    fill = starts[:nu].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        r = rank[gid[i]]
        order[fill[r]] = i
        fill[r] += 1
    return uk[rank_order], starts, order


@njit(parallel=True)
def triangle_corners(vertices, faces, h):
    """(F, 9) corners ``ax ay az bx by bz cx cy cz`` of each face, divided by ``h`` (to index space)."""
    f = faces.shape[0]
    out = np.empty((f, 9), np.float64)
    for t in prange(f):
        for c in range(3):
            for a in range(3):
                out[t, 3 * c + a] = vertices[faces[t, c], a] / h
    return out


@njit(parallel=True)
def centroids(vertices, faces):
    """(F, 3) centroid of each face."""
    f = faces.shape[0]
    out = np.empty((f, 3), np.float64)
    for t in prange(f):
        for a in range(3):
            out[t, a] = (vertices[faces[t, 0], a] + vertices[faces[t, 1], a] + vertices[faces[t, 2], a]) / 3.0
    return out
