"""Exact point-triangle distance and the narrow-band distance kernel.

Pure numba kernels of contiguous arrays; the wrapper in
:mod:`distmap.converters.mesh` checks inputs and owns the API.

* :func:`closest_point_triangle`: Ericson's closest point on a triangle by Voronoi
  regions (C. Ericson, *Real-Time Collision Detection*, Morgan Kaufmann 2005,
  section 5.1.5), with degenerate triangles (zero area) handled as their three
  edges (section 5.1.2, closest point on a segment).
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

from distmap._jit import njit, prange

# Feature of a triangle that holds the closest point (Ericson's Voronoi regions).
REGION_FACE = 0
REGION_VERTEX_A = 1
REGION_VERTEX_B = 2
REGION_VERTEX_C = 3
REGION_EDGE_AB = 4
REGION_EDGE_BC = 5
REGION_EDGE_CA = 6


@njit
def closest_point_segment(px, py, pz, ax, ay, az, bx, by, bz):
    """Closest point on segment ``ab`` to ``p``: ``(d2, t)`` with the point at ``a + t (b - a)``.

    A zero-length segment returns ``t = 0``.
    """
    ex = bx - ax
    ey = by - ay
    ez = bz - az
    ee = ex * ex + ey * ey + ez * ez
    t = 0.0
    if ee > 0.0:
        t = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / ee
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
    qx = ax + t * ex - px
    qy = ay + t * ey - py
    qz = az + t * ez - pz
    return qx * qx + qy * qy + qz * qz, t


@njit
def _degenerate_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Closest point on a zero-area triangle: the best of its three edges."""
    d_ab, t_ab = closest_point_segment(px, py, pz, ax, ay, az, bx, by, bz)
    d_bc, t_bc = closest_point_segment(px, py, pz, bx, by, bz, cx, cy, cz)
    d_ca, t_ca = closest_point_segment(px, py, pz, cx, cy, cz, ax, ay, az)
    # (v, w) are barycentric weights of b and c: point = a + v (b - a) + w (c - a).
    d2 = d_ab
    v = t_ab
    w = 0.0
    region = REGION_EDGE_AB if 0.0 < t_ab < 1.0 else (REGION_VERTEX_A if t_ab <= 0.0 else REGION_VERTEX_B)
    if d_bc < d2:
        d2 = d_bc
        v = 1.0 - t_bc
        w = t_bc
        region = REGION_EDGE_BC if 0.0 < t_bc < 1.0 else (REGION_VERTEX_B if t_bc <= 0.0 else REGION_VERTEX_C)
    if d_ca < d2:
        d2 = d_ca
        v = 0.0
        w = 1.0 - t_ca
        region = REGION_EDGE_CA if 0.0 < t_ca < 1.0 else (REGION_VERTEX_C if t_ca <= 0.0 else REGION_VERTEX_A)
    return d2, region, v, w


@njit
def closest_point_triangle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Squared distance from ``p`` to triangle ``abc`` and where the closest point lies.

    Returns
    -------
    d2 : float
        Squared distance.
    region : int
        ``REGION_*`` code of the feature holding the closest point.
    v, w : float
        Barycentric weights of ``b`` and ``c``: the closest point is
        ``a + v (b - a) + w (c - a)``.
    """
    abx = bx - ax
    aby = by - ay
    abz = bz - az
    acx = cx - ax
    acy = cy - ay
    acz = cz - az
    # Zero-area triangles have no face region; Ericson's divisions would be 0/0.
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    nn = nx * nx + ny * ny + nz * nz
    scale = (abx * abx + aby * aby + abz * abz) * (acx * acx + acy * acy + acz * acz)
    # sin(angle at a) below 1e-8: the height is under 1e-8 of an edge, below float32
    # rounding, and the normal would be mostly rounding error.
    if not nn > 1e-16 * scale or scale == 0.0:
        return _degenerate_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)

    apx = px - ax
    apy = py - ay
    apz = pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz, REGION_VERTEX_A, 0.0, 0.0

    bpx = px - bx
    bpy = py - by
    bpz = pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz, REGION_VERTEX_B, 1.0, 0.0

    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        qx = ax + v * abx - px
        qy = ay + v * aby - py
        qz = az + v * abz - pz
        return qx * qx + qy * qy + qz * qz, REGION_EDGE_AB, v, 0.0

    cpx = px - cx
    cpy = py - cy
    cpz = pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz, REGION_VERTEX_C, 0.0, 1.0

    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        qx = ax + w * acx - px
        qy = ay + w * acy - py
        qz = az + w * acz - pz
        return qx * qx + qy * qy + qz * qz, REGION_EDGE_CA, 0.0, w

    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx = bx + w * (cx - bx) - px
        qy = by + w * (cy - by) - py
        qz = bz + w * (cz - bz) - pz
        return qx * qx + qy * qy + qz * qz, REGION_EDGE_BC, 1.0 - w, w

    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    # Inside the face region the distance is the distance to the plane; computing
    # it from the normal is exact to rounding even for needle triangles.
    s = (apx * nx + apy * ny + apz * nz)
    return s * s / nn, REGION_FACE, v, w


@njit(parallel=True)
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
    m = points.shape[0]
    d2 = np.empty(m, np.float64)
    region = np.empty(m, np.int8)
    vw = np.empty((m, 2), np.float64)
    for i in prange(m):
        t = tris[i]
        d, r, v, w = closest_point_triangle(points[i, 0], points[i, 1], points[i, 2],
                                            t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8])
        d2[i] = d
        region[i] = r
        vw[i, 0] = v
        vw[i, 1] = w
    return d2, region, vw


@njit(parallel=True)
def triangle_planes(tris):
    """Unit normal and offset ``(nx, ny, nz, n.a)`` per triangle, for plane-distance bounds.

    Triangles whose smallest corner sine is below 1e-4 get zeros (no bound): their
    computed normal carries a relative error of about ``eps / sin``, which would make
    the bound unsafe. (F, 9) float64 in, (F, 4) float64 out.
    """
    f = tris.shape[0]
    out = np.zeros((f, 4), np.float64)
    for t in prange(f):
        tr = tris[t]
        e1x = tr[3] - tr[0]
        e1y = tr[4] - tr[1]
        e1z = tr[5] - tr[2]
        e2x = tr[6] - tr[0]
        e2y = tr[7] - tr[1]
        e2z = tr[8] - tr[2]
        e3x = tr[6] - tr[3]
        e3y = tr[7] - tr[4]
        e3z = tr[8] - tr[5]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        nn = nx * nx + ny * ny + nz * nz
        l1 = e1x * e1x + e1y * e1y + e1z * e1z
        l2 = e2x * e2x + e2y * e2y + e2z * e2z
        l3 = e3x * e3x + e3y * e3y + e3z * e3z
        # |n|^2 = l_i l_j sin^2 for each corner; the largest pair gives the smallest sine.
        big = max(l1 * l2, l1 * l3, l2 * l3)
        if not nn > 1e-8 * big:
            continue
        inv = 1.0 / np.sqrt(nn)
        nx *= inv
        ny *= inv
        nz *= inv
        out[t, 0] = nx
        out[t, 1] = ny
        out[t, 2] = nz
        out[t, 3] = nx * tr[0] + ny * tr[1] + nz * tr[2]
    return out


#: Centre of an 8^3 block to its farthest voxel centre, voxels.
BLOCK_REACH = 3.5 * np.sqrt(3.0)


@njit
def _block_near(tr, bx, by, bz, reach2):
    """Can a voxel of block ``(bx, by, bz)`` lie within the width of triangle ``tr``?

    A voxel within ``width`` of the triangle puts the block's centre within
    ``width + BLOCK_REACH`` of it, so blocks farther than that (``reach2`` is its
    square) hold no voxel the triangle reaches: large triangles then touch the
    blocks along their plane, not every block of their bounding box.
    """
    d2, _, _, _ = closest_point_triangle(8.0 * bx + 3.5, 8.0 * by + 3.5, 8.0 * bz + 3.5,
                                         tr[0], tr[1], tr[2], tr[3], tr[4], tr[5], tr[6], tr[7], tr[8])
    return d2 <= reach2


@njit(parallel=True)
def count_block_pairs(block_lo, block_hi, tris, width):
    """Number of 8^3 blocks of each triangle's band box its band can reach: (F,) int64.

    Boxes of at most 8 blocks are counted whole (testing them costs more than
    the pairs); larger ones keep the blocks :func:`_block_near` admits.
    """
    f = block_lo.shape[0]
    out = np.empty(f, np.int64)
    reach = width + BLOCK_REACH
    reach2 = reach * reach
    for t in prange(f):
        nx = block_hi[t, 0] - block_lo[t, 0] + 1
        ny = block_hi[t, 1] - block_lo[t, 1] + 1
        nz = block_hi[t, 2] - block_lo[t, 2] + 1
        if nx <= 0 or ny <= 0 or nz <= 0:
            out[t] = 0
            continue
        if nx * ny * nz <= 8:
            out[t] = nx * ny * nz
            continue
        c = 0
        for bx in range(block_lo[t, 0], block_hi[t, 0] + 1):
            for by in range(block_lo[t, 1], block_hi[t, 1] + 1):
                for bz in range(block_lo[t, 2], block_hi[t, 2] + 1):
                    if _block_near(tris[t], bx, by, bz, reach2):
                        c += 1
        out[t] = c
    return out


@njit(parallel=True)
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
    f = block_lo.shape[0]
    p = offsets[f]
    keys = np.empty(p, np.int64)
    out_t = np.empty(p, np.int32)
    reach = width + BLOCK_REACH
    reach2 = reach * reach
    for t in prange(f):
        o = offsets[t]
        if o == offsets[t + 1]:
            continue
        whole = ((block_hi[t, 0] - block_lo[t, 0] + 1) * (block_hi[t, 1] - block_lo[t, 1] + 1)
                 * (block_hi[t, 2] - block_lo[t, 2] + 1)) <= 8
        for bx in range(block_lo[t, 0], block_hi[t, 0] + 1):
            for by in range(block_lo[t, 1], block_hi[t, 1] + 1):
                for bz in range(block_lo[t, 2], block_hi[t, 2] + 1):
                    if whole or _block_near(tris[t], bx, by, bz, reach2):
                        keys[o] = (((bx + key_bias) << (2 * key_bits)) | ((by + key_bias) << key_bits)
                                   | (bz + key_bias))
                        out_t[o] = t
                        o += 1
    return keys, out_t


@njit(parallel=True)
def band_distance(tris, tri_lo, tri_hi, planes, block_origins, starts, pair_tris, width):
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

    Returns
    -------
    dist : (N, 512) float64
        Unsigned distance in voxels (``inf`` at or beyond ``width``), offset ``x*64 + y*8 + z``.
    nearest : (N, 512) int32
        Index of the nearest triangle (lowest index among ties), -1 beyond ``width``.
    """
    n = block_origins.shape[0]
    dist = np.empty((n, 512), np.float64)
    nearest = np.empty((n, 512), np.int32)
    w2 = width * width
    for b in prange(n):
        best = dist[b]
        bt = nearest[b]
        for v in range(512):
            best[v] = w2
            bt[v] = -1
        ox = block_origins[b, 0]
        oy = block_origins[b, 1]
        oz = block_origins[b, 2]
        for q in range(starts[b], starts[b + 1]):
            t = pair_tris[q]
            lx = tri_lo[t, 0]
            ly = tri_lo[t, 1]
            lz = tri_lo[t, 2]
            hx = tri_hi[t, 0]
            hy = tri_hi[t, 1]
            hz = tri_hi[t, 2]
            nx = planes[t, 0]
            ny = planes[t, 1]
            nz = planes[t, 2]
            nd = planes[t, 3]
            ax = tris[t, 0]
            ay = tris[t, 1]
            az = tris[t, 2]
            bx = tris[t, 3]
            by = tris[t, 4]
            bz = tris[t, 5]
            cx = tris[t, 6]
            cy = tris[t, 7]
            cz = tris[t, 8]
            # Voxels of this block inside the triangle's box grown by the width.
            i0 = max(ox, np.int64(np.ceil(lx - width)))
            i1 = min(ox + 7, np.int64(np.floor(hx + width)))
            j0 = max(oy, np.int64(np.ceil(ly - width)))
            j1 = min(oy + 7, np.int64(np.floor(hy + width)))
            k0 = max(oz, np.int64(np.ceil(lz - width)))
            k1 = min(oz + 7, np.int64(np.floor(hz + width)))
            for i in range(i0, i1 + 1):
                dx = 0.0
                if i < lx:
                    dx = lx - i
                elif i > hx:
                    dx = i - hx
                for j in range(j0, j1 + 1):
                    dy = 0.0
                    if j < ly:
                        dy = ly - j
                    elif j > hy:
                        dy = j - hy
                    dxy = dx * dx + dy * dy
                    if dxy >= w2:
                        continue
                    base = ((i - ox) << 6) | ((j - oy) << 3)
                    pxy = nx * i + ny * j - nd
                    for k in range(k0, k1 + 1):
                        dz = 0.0
                        if k < lz:
                            dz = lz - k
                        elif k > hz:
                            dz = k - hz
                        off = base | (k - oz)
                        cur = best[off]
                        # Box and plane distances are lower bounds: skip triangles that
                        # cannot win. Within a block triangles come in index order, so a
                        # bound that only ties cannot win the tie either.
                        # (A bounding-sphere bound halves the exact tests but costs more
                        # than it saves.)
                        if dxy + dz * dz >= cur:
                            continue
                        s = pxy + nz * k
                        if s * s >= cur:
                            continue
                        d2, _, _, _ = closest_point_triangle(float(i), float(j), float(k),
                                                             ax, ay, az, bx, by, bz, cx, cy, cz)
                        # Ties go to the lower index (bt = -1: nothing within the width yet).
                        if d2 < cur or (d2 == cur and t < bt[off]):
                            best[off] = d2
                            bt[off] = t
        for v in range(512):
            if bt[v] < 0:
                best[v] = np.inf
            else:
                best[v] = np.sqrt(best[v])
    return dist, nearest


@njit
def _spread_bits(x):
    """Spread the low 21 bits of ``x`` to every third bit (for Morton codes)."""
    x &= 0x1FFFFF
    x = (x | (x << 32)) & 0x1F00000000FFFF
    x = (x | (x << 16)) & 0x1F0000FF0000FF
    x = (x | (x << 8)) & 0x100F00F00F00F00F
    x = (x | (x << 4)) & 0x10C30C30C30C30C3
    x = (x | (x << 2)) & 0x1249249249249249
    return x


@njit(parallel=True)
def morton_codes(points, lo, scale):
    """63-bit Morton codes of (M, 3) points quantised as ``(p - lo) * scale`` (clamped to 21 bits)."""
    m = points.shape[0]
    out = np.empty(m, np.int64)
    for i in prange(m):
        c = 0
        for a in range(3):
            q = np.int64((points[i, a] - lo[a]) * scale)
            q = min(max(q, 0), (1 << 21) - 1)
            c |= _spread_bits(q) << a
        out[i] = c
    return out
