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

from distmap._jit import njit, prange
from distmap.converters._kernels.triangle_distance import closest_point_triangle

MAX_DEPTH = 60
STACK = 256


@njit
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
    f = lo.shape[0]
    cen = 0.5 * (lo + hi)
    order = np.arange(f).astype(np.int32)
    cap = 2 * f + 1
    node_lo = np.empty((cap, 3), np.float64)
    node_hi = np.empty((cap, 3), np.float64)
    child = np.full(cap, -1, np.int32)
    start = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    st_node = np.empty(STACK, np.int64)
    st_s = np.empty(STACK, np.int64)
    st_e = np.empty(STACK, np.int64)
    st_d = np.empty(STACK, np.int64)
    top = 0
    st_node[0] = 0
    st_s[0] = 0
    st_e[0] = f
    st_d[0] = 0
    top = 1
    nodes = 1
    while top > 0:
        top -= 1
        node = st_node[top]
        s = st_s[top]
        e = st_e[top]
        depth = st_d[top]
        bl = np.full(3, np.inf)
        bh = np.full(3, -np.inf)
        cl = np.full(3, np.inf)
        ch = np.full(3, -np.inf)
        for q in range(s, e):
            t = order[q]
            for a in range(3):
                bl[a] = min(bl[a], lo[t, a])
                bh[a] = max(bh[a], hi[t, a])
                cl[a] = min(cl[a], cen[t, a])
                ch[a] = max(ch[a], cen[t, a])
        for a in range(3):
            node_lo[node, a] = bl[a]
            node_hi[node, a] = bh[a]
        start[node] = s
        count[node] = e - s
        if e - s <= leaf_size or depth >= MAX_DEPTH:
            continue
        axis = 0
        ext = ch[0] - cl[0]
        for a in range(1, 3):
            if ch[a] - cl[a] > ext:
                ext = ch[a] - cl[a]
                axis = a
        if not ext > 0.0:
            continue  # every centroid coincides: one leaf
        mid = 0.5 * (cl[axis] + ch[axis])
        i = s
        j = e - 1
        while i <= j:
            if cen[order[i], axis] < mid:
                i += 1
            else:
                tmp = order[i]
                order[i] = order[j]
                order[j] = tmp
                j -= 1
        m = i
        if m == s or m == e:
            # All centroids on one side of the midpoint (rounding): sort and halve.
            sub = order[s:e].copy()
            keys = np.empty(e - s, np.float64)
            for q in range(e - s):
                keys[q] = cen[sub[q], axis]
            idx = np.argsort(keys)
            for q in range(e - s):
                order[s + q] = sub[idx[q]]
            m = (s + e) // 2
        c = nodes
        nodes += 2
        child[node] = c
        st_node[top] = c
        st_s[top] = s
        st_e[top] = m
        st_d[top] = depth + 1
        top += 1
        st_node[top] = c + 1
        st_s[top] = m
        st_e[top] = e
        st_d[top] = depth + 1
        top += 1
    return (node_lo[:nodes].copy(), node_hi[:nodes].copy(), child[:nodes].copy(),
            start[:nodes].copy(), count[:nodes].copy(), order)


def triangle_bvh(tris, leaf_size=8):
    """:func:`build_bvh` over the boxes of (F, 9) triangles ``ax ay az bx by bz cx cy cz``."""
    t3 = tris.reshape(-1, 3, 3)
    return build_bvh(np.ascontiguousarray(t3.min(1)), np.ascontiguousarray(t3.max(1)), leaf_size)


@njit
def _box_d2(px, py, pz, node_lo, node_hi, n):
    d = 0.0
    v = node_lo[n, 0] - px
    if v > 0.0:
        d += v * v
    v = px - node_hi[n, 0]
    if v > 0.0:
        d += v * v
    v = node_lo[n, 1] - py
    if v > 0.0:
        d += v * v
    v = py - node_hi[n, 1]
    if v > 0.0:
        d += v * v
    v = node_lo[n, 2] - pz
    if v > 0.0:
        d += v * v
    v = pz - node_hi[n, 2]
    if v > 0.0:
        d += v * v
    return d


@njit(parallel=True)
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
    m = points.shape[0]
    out = np.empty(m, np.float64)
    tri = np.empty(m, np.int32)
    u2 = upper * upper
    for p in prange(m):
        px = points[p, 0]
        py = points[p, 1]
        pz = points[p, 2]
        best = u2
        bt = -1
        stack = np.empty(STACK, np.int64)
        top = 1
        stack[0] = 0
        while top > 0:
            top -= 1
            n = stack[top]
            if _box_d2(px, py, pz, node_lo, node_hi, n) > best:
                continue
            c = child[n]
            if c < 0:
                for q in range(start[n], start[n] + count[n]):
                    t = order[q]
                    tr = tris[t]
                    d2, _, _, _ = closest_point_triangle(px, py, pz, tr[0], tr[1], tr[2], tr[3],
                                                         tr[4], tr[5], tr[6], tr[7], tr[8])
                    if d2 < best or (d2 == best and t < bt):
                        best = d2
                        bt = t
                continue
            # Visit the nearer child first: push it last.
            da = _box_d2(px, py, pz, node_lo, node_hi, c)
            db = _box_d2(px, py, pz, node_lo, node_hi, c + 1)
            if da <= db:
                if db <= best:
                    stack[top] = c + 1
                    top += 1
                if da <= best:
                    stack[top] = c
                    top += 1
            else:
                if da <= best:
                    stack[top] = c
                    top += 1
                if db <= best:
                    stack[top] = c + 1
                    top += 1
        out[p] = best
        tri[p] = bt
    return out, tri


@njit
def _ray_box(ox, oy, oz, ix, iy, iz, node_lo, node_hi, n):
    """Slab test for a ray ``o + s d`` (``s >= 0``) given ``1/d``."""
    t0 = 0.0
    t1 = np.inf
    for a in range(3):
        o = ox if a == 0 else (oy if a == 1 else oz)
        inv = ix if a == 0 else (iy if a == 1 else iz)
        ta = (node_lo[n, a] - o) * inv
        tb = (node_hi[n, a] - o) * inv
        if ta > tb:
            tmp = ta
            ta = tb
            tb = tmp
        # NaN (0 * inf) means the ray runs inside the slab's plane: keep it.
        if ta > t0:
            t0 = ta
        if tb < t1:
            t1 = tb
        if t0 > t1:
            return False
    return True


@njit
def _crossing(ox, oy, oz, dx, dy, dz, tr):
    """Möller-Trumbore: parameter ``s`` where the line ``o + s d`` crosses triangle ``tr``.

    ``-inf`` when it misses the closed triangle or runs parallel to its plane
    (T. Möller and B. Trumbore, *Fast, minimum storage ray-triangle intersection*,
    J. Graphics Tools 2(1), 1997).
    """
    e1x = tr[3] - tr[0]
    e1y = tr[4] - tr[1]
    e1z = tr[5] - tr[2]
    e2x = tr[6] - tr[0]
    e2y = tr[7] - tr[1]
    e2z = tr[8] - tr[2]
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if det == 0.0:
        return -np.inf
    inv = 1.0 / det
    tx = ox - tr[0]
    ty = oy - tr[1]
    tz = oz - tr[2]
    u = (tx * px + ty * py + tz * pz) * inv
    if u < 0.0 or u > 1.0:
        return -np.inf
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return -np.inf
    return (e2x * qx + e2y * qy + e2z * qz) * inv


@njit
def _ray_hits_triangle(ox, oy, oz, dx, dy, dz, tr):
    """Does the open ray from ``o`` along ``d`` cross triangle ``tr``?"""
    return _crossing(ox, oy, oz, dx, dy, dz, tr) > 0.0


@njit(parallel=True)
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
    m = points.shape[0]
    r = directions.shape[0]
    out = np.zeros(m, np.int32)
    for p in prange(m):
        ox = points[p, 0]
        oy = points[p, 1]
        oz = points[p, 2]
        votes = 0
        stack = np.empty(STACK, np.int64)
        for ray in range(r):
            dx = directions[ray, 0]
            dy = directions[ray, 1]
            dz = directions[ray, 2]
            ix = 1.0 / dx if dx != 0.0 else np.inf
            iy = 1.0 / dy if dy != 0.0 else np.inf
            iz = 1.0 / dz if dz != 0.0 else np.inf
            hits = 0
            top = 1
            stack[0] = 0
            while top > 0:
                top -= 1
                n = stack[top]
                if not _ray_box(ox, oy, oz, ix, iy, iz, node_lo, node_hi, n):
                    continue
                c = child[n]
                if c < 0:
                    for q in range(start[n], start[n] + count[n]):
                        if _ray_hits_triangle(ox, oy, oz, dx, dy, dz, tris[order[q]]):
                            hits += 1
                    continue
                stack[top] = c
                stack[top + 1] = c + 1
                top += 2
            votes += hits & 1
        out[p] = votes
    return out


@njit
def _segment_hits_triangle(ax, ay, az, bx, by, bz, tr):
    """Does the closed segment ``ab`` cross triangle ``tr`` (``s`` in [0, 1])?"""
    t = _crossing(ax, ay, az, bx - ax, by - ay, bz - az, tr)
    return 0.0 <= t <= 1.0


@njit
def _edges_cross(tr_a, ia, tr_b, ib):
    """Does an edge of ``a`` not touching a shared vertex cross ``b``?

    ``ia``/``ib`` are the merged vertex ids of the corners; edges that contain a
    vertex shared with the other triangle are skipped, so neighbours that only
    touch do not count.
    """
    for e in range(3):
        u = e
        v = (e + 1) % 3
        shared = False
        for c in range(3):
            if ia[u] == ib[c] or ia[v] == ib[c]:
                shared = True
        if shared:
            continue
        if _segment_hits_triangle(tr_a[3 * u], tr_a[3 * u + 1], tr_a[3 * u + 2],
                                  tr_a[3 * v], tr_a[3 * v + 1], tr_a[3 * v + 2], tr_b):
            return True
    return False


@njit
def _one_side(tr_a, ia, tr_b, ib):
    """Do the corners of ``b`` not shared with ``a`` lie strictly on one side of ``a``'s plane?"""
    e1x = tr_a[3] - tr_a[0]
    e1y = tr_a[4] - tr_a[1]
    e1z = tr_a[5] - tr_a[2]
    e2x = tr_a[6] - tr_a[0]
    e2y = tr_a[7] - tr_a[1]
    e2z = tr_a[8] - tr_a[2]
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    pos = 0
    neg = 0
    for c in range(3):
        if ib[c] == ia[0] or ib[c] == ia[1] or ib[c] == ia[2]:
            continue
        d = ((tr_b[3 * c] - tr_a[0]) * nx + (tr_b[3 * c + 1] - tr_a[1]) * ny
             + (tr_b[3 * c + 2] - tr_a[2]) * nz)
        if d > 0.0:
            pos += 1
        elif d < 0.0:
            neg += 1
        else:
            return False  # touching the plane: let the exact test decide
    return pos == 0 or neg == 0


@njit(parallel=True)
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
    f = tris.shape[0]
    out = np.zeros(f, np.bool_)
    for a in prange(f):
        ta = tris[a]
        ia = ids[a]
        if ia[0] == ia[1] or ia[1] == ia[2] or ia[0] == ia[2]:
            continue
        lx = min(ta[0], ta[3], ta[6])
        ly = min(ta[1], ta[4], ta[7])
        lz = min(ta[2], ta[5], ta[8])
        hx = max(ta[0], ta[3], ta[6])
        hy = max(ta[1], ta[4], ta[7])
        hz = max(ta[2], ta[5], ta[8])
        stack = np.empty(STACK, np.int64)
        top = 1
        stack[0] = 0
        found = False
        while top > 0 and not found:
            top -= 1
            n = stack[top]
            if (node_lo[n, 0] > hx or node_hi[n, 0] < lx or node_lo[n, 1] > hy
                    or node_hi[n, 1] < ly or node_lo[n, 2] > hz or node_hi[n, 2] < lz):
                continue
            c = child[n]
            if c >= 0:
                stack[top] = c
                stack[top + 1] = c + 1
                top += 2
                continue
            for q in range(start[n], start[n] + count[n]):
                b = order[q]
                if b == a:
                    continue
                tb = tris[b]
                if (min(tb[0], tb[3], tb[6]) > hx or max(tb[0], tb[3], tb[6]) < lx
                        or min(tb[1], tb[4], tb[7]) > hy or max(tb[1], tb[4], tb[7]) < ly
                        or min(tb[2], tb[5], tb[8]) > hz or max(tb[2], tb[5], tb[8]) < lz):
                    continue
                ib = ids[b]
                if ib[0] == ib[1] or ib[1] == ib[2] or ib[0] == ib[2]:
                    continue
                nshared = 0
                for x in range(3):
                    for y in range(3):
                        if ia[x] == ib[y]:
                            nshared += 1
                if nshared >= 2:
                    continue
                # Möller's early rejection: all corners of one triangle strictly on one
                # side of the other's plane (a shared corner, at distance 0, aside).
                if _one_side(ta, ia, tb, ib) or _one_side(tb, ib, ta, ia):
                    continue
                if _edges_cross(ta, ia, tb, ib) or _edges_cross(tb, ib, ta, ia):
                    found = True
                    break
        out[a] = found
    return out
