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

from distmap._jit import njit, prange
from distmap.converters._kernels.bvh import STACK
from distmap.converters._kernels.triangle_distance import closest_point_triangle

INV_4PI = 1.0 / (4.0 * np.pi)


@njit
def solid_angle(qx, qy, qz, tr):
    """Signed solid angle of triangle ``tr`` (9 floats) seen from ``q``, in ``[-2 pi, 2 pi]``."""
    ax = tr[0] - qx
    ay = tr[1] - qy
    az = tr[2] - qz
    bx = tr[3] - qx
    by = tr[4] - qy
    bz = tr[5] - qz
    cx = tr[6] - qx
    cy = tr[7] - qy
    cz = tr[8] - qz
    la = np.sqrt(ax * ax + ay * ay + az * az)
    lb = np.sqrt(bx * bx + by * by + bz * bz)
    lc = np.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
    den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc
           + (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la)
    if det == 0.0 and den <= 0.0:
        return 0.0  # q on the triangle's plane, outside or on it: no signed area
    return 2.0 * np.arctan2(det, den)


@njit(parallel=True)
def exact_winding_numbers(points, tris):
    """Winding number at each point by summing every triangle: (M,) float64."""
    m = points.shape[0]
    out = np.empty(m, np.float64)
    for p in prange(m):
        s = 0.0
        for t in range(tris.shape[0]):
            s += solid_angle(points[p, 0], points[p, 1], points[p, 2], tris[t])
        out[p] = s * INV_4PI
    return out


@njit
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
    m = node_lo.shape[0]
    area = np.zeros(m, np.float64)
    wc = np.zeros((m, 3), np.float64)
    normal = np.zeros((m, 3), np.float64)
    s = np.zeros((m, 3, 3), np.float64)  # sum c_i (a_i n_i)^T, about the origin
    for n in range(m - 1, -1, -1):
        c = child[n]
        if c < 0:
            for q in range(start[n], start[n] + count[n]):
                tr = tris[order[q]]
                e1x = tr[3] - tr[0]
                e1y = tr[4] - tr[1]
                e1z = tr[5] - tr[2]
                e2x = tr[6] - tr[0]
                e2y = tr[7] - tr[1]
                e2z = tr[8] - tr[2]
                nx = 0.5 * (e1y * e2z - e1z * e2y)
                ny = 0.5 * (e1z * e2x - e1x * e2z)
                nz = 0.5 * (e1x * e2y - e1y * e2x)
                a = np.sqrt(nx * nx + ny * ny + nz * nz)
                cx = (tr[0] + tr[3] + tr[6]) / 3.0
                cy = (tr[1] + tr[4] + tr[7]) / 3.0
                cz = (tr[2] + tr[5] + tr[8]) / 3.0
                area[n] += a
                wc[n, 0] += a * cx
                wc[n, 1] += a * cy
                wc[n, 2] += a * cz
                normal[n, 0] += nx
                normal[n, 1] += ny
                normal[n, 2] += nz
                cc = (cx, cy, cz)
                nn = (nx, ny, nz)
                for i in range(3):
                    for j in range(3):
                        s[n, i, j] += cc[i] * nn[j]
        else:
            for d in range(c, c + 2):
                area[n] += area[d]
                for i in range(3):
                    wc[n, i] += wc[d, i]
                    normal[n, i] += normal[d, i]
                    for j in range(3):
                        s[n, i, j] += s[d, i, j]
    centre = np.empty((m, 3), np.float64)
    radius = np.empty(m, np.float64)
    moment = np.empty((m, 3, 3), np.float64)
    for n in range(m):
        for i in range(3):
            if area[n] > 0.0:
                centre[n, i] = wc[n, i] / area[n]
            else:
                centre[n, i] = 0.5 * (node_lo[n, i] + node_hi[n, i])
        r2 = 0.0
        for i in range(3):
            d = max(abs(node_lo[n, i] - centre[n, i]), abs(node_hi[n, i] - centre[n, i]))
            r2 += d * d
        radius[n] = np.sqrt(r2)
        for i in range(3):
            for j in range(3):
                moment[n, i, j] = s[n, i, j] - centre[n, i] * normal[n, j]
    return centre, radius, normal, moment


@njit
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
    leaf_tris, node = pack_winding_tree(tris, order, centre, radius, normal, moment)
    return fast_winding_packed(points, leaf_tris, child, start, count, node, beta)


@njit
def pack_winding_tree(tris, order, centre, radius, normal, moment):
    """``(leaf_tris (F, 9), node (M, 16))`` for :func:`fast_winding_packed`.

    One cache line pair per node and the triangles in leaf order: a traversal reads
    what it needs contiguously (about 230 nodes and 45 triangles a point).
    """
    m = centre.shape[0]
    node = np.empty((m, 16), np.float64)
    for n in range(m):
        for i in range(3):
            node[n, i] = centre[n, i]
            node[n, 4 + i] = normal[n, i]
            for j in range(3):
                node[n, 7 + 3 * i + j] = moment[n, i, j]
        node[n, 3] = radius[n]
    leaf_tris = np.empty((order.shape[0], 9), np.float64)
    for q in range(order.shape[0]):
        leaf_tris[q] = tris[order[q]]
    return leaf_tris, node


#: Points per parallel chunk of :func:`fast_winding_packed` (one traversal stack each).
_CHUNK = 256


@njit(parallel=True)
def fast_winding_packed(points, leaf_tris, child, start, count, node, beta):
    """:func:`fast_winding_numbers` on :func:`pack_winding_tree`'s arrays: nodes
    ``(M, 16)`` (centre, radius, area vector, moment ``M[i, j]`` at ``7 + 3 i + j``),
    triangles in leaf order."""
    m = points.shape[0]
    out = np.empty(m, np.float64)
    for ch in prange((m + _CHUNK - 1) // _CHUNK):
        stack = np.empty(STACK, np.int64)
        for p in range(ch * _CHUNK, min(m, (ch + 1) * _CHUNK)):
            qx = points[p, 0]
            qy = points[p, 1]
            qz = points[p, 2]
            acc = 0.0
            top = 1
            stack[0] = 0
            while top > 0:
                top -= 1
                n = stack[top]
                rx = node[n, 0] - qx
                ry = node[n, 1] - qy
                rz = node[n, 2] - qz
                r2 = rx * rx + ry * ry + rz * rz
                lim = beta * node[n, 3]
                if r2 > lim * lim:
                    # Dipole term g(r).N plus the gradient term tr(J M), g(r) = r/|r|^3,
                    # J = I/|r|^3 - 3 r r^T/|r|^5: tr(J M) = tr(M)/|r|^3 - 3 r^T M r/|r|^5.
                    rl = np.sqrt(r2)
                    inv3 = 1.0 / (r2 * rl)
                    dip = (rx * node[n, 4] + ry * node[n, 5] + rz * node[n, 6]) * inv3
                    mx = node[n, 7] * rx + node[n, 8] * ry + node[n, 9] * rz
                    my = node[n, 10] * rx + node[n, 11] * ry + node[n, 12] * rz
                    mz = node[n, 13] * rx + node[n, 14] * ry + node[n, 15] * rz
                    acc += dip + (node[n, 7] + node[n, 11] + node[n, 15]) * inv3 \
                        - 3.0 * inv3 / r2 * (rx * mx + ry * my + rz * mz)
                    continue
                c = child[n]
                if c < 0:
                    for q in range(start[n], start[n] + count[n]):
                        acc += solid_angle(qx, qy, qz, leaf_tris[q])
                    continue
                stack[top] = c
                stack[top + 1] = c + 1
                top += 2
            out[p] = acc * INV_4PI
    return out


@njit
def _edge_field(cx, cy, cz, half, segments, weights):
    """``(|field at c|, sum 3 net |e| / d^3, too close)`` for the oriented open edges."""
    fx = 0.0
    fy = 0.0
    fz = 0.0
    curv = 0.0
    for e in range(segments.shape[0]):
        ax = segments[e, 0] - cx
        ay = segments[e, 1] - cy
        az = segments[e, 2] - cz
        bx = segments[e, 3] - cx
        by = segments[e, 4] - cy
        bz = segments[e, 5] - cz
        ex = bx - ax
        ey = by - ay
        ez = bz - az
        el = np.sqrt(ex * ex + ey * ey + ez * ez)
        if el == 0.0:
            continue
        t = -(ax * ex + ay * ey + az * ez) / (el * el)
        t = min(max(t, 0.0), 1.0)
        px = ax + t * ex
        py = ay + t * ey
        pz = az + t * ez
        d = np.sqrt(px * px + py * py + pz * pz) - half
        if d < 1.0:
            return 0.0, 0.0, True
        curv += weights[e] * 3.0 * el / (d * d * d)
        # Field of the straight segment at c: (u x r_a) / |u x r_a|^2 (u.r_b/|r_b| - u.r_a/|r_a|).
        ux = ex / el
        uy = ey / el
        uz = ez / el
        kx = uy * az - uz * ay
        ky = uz * ax - ux * az
        kz = ux * ay - uy * ax
        kk = kx * kx + ky * ky + kz * kz
        if kk == 0.0:
            continue  # c on the edge's line, outside the segment: no field
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        f = weights[e] * ((ux * bx + uy * by + uz * bz) / lb - (ux * ax + uy * ay + uz * az) / la) / kk
        fx += f * kx
        fy += f * ky
        fz += f * kz
    return np.sqrt(fx * fx + fy * fy + fz * fz), curv, False


@njit(parallel=True)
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
    n = block_origins.shape[0]
    out = np.zeros(n, np.float64)
    whole = 3.5 * np.sqrt(3.0)  # centre to corner of the 8^3 voxel centres
    half = 1.5 * np.sqrt(3.0)  # octant centre to corner of its 4^3 voxel centres
    for b in prange(n):
        f, curv, close = _edge_field(block_origins[b, 0] + 3.5, block_origins[b, 1] + 3.5,
                                     block_origins[b, 2] + 3.5, whole, segments, weights)
        g = np.inf if close else (f + whole * curv) / (4.0 * np.pi)
        if g > enough:
            go = 0.0
            for q in range(8):
                cx = block_origins[b, 0] + (1.5 if (q & 4) == 0 else 5.5)
                cy = block_origins[b, 1] + (1.5 if (q & 2) == 0 else 5.5)
                cz = block_origins[b, 2] + (1.5 if (q & 1) == 0 else 5.5)
                f, curv, close = _edge_field(cx, cy, cz, half, segments, weights)
                if close:
                    go = np.inf
                    break
                go = max(go, (f + half * curv) / (4.0 * np.pi))
            g = min(g, go)
        out[b] = g
    return out


@njit(parallel=True)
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
    m = centres.shape[0]
    out = np.empty(m, np.float64)
    for b in prange(m):
        f, curv, close = _edge_field(centres[b, 0], centres[b, 1], centres[b, 2], half, segments, weights)
        out[b] = np.inf if close else (f + half * curv) / (4.0 * np.pi)
    return out


@njit(parallel=True)
def cell_gradient_bounds(block_origins, segments, weights, cell):
    """(N, (8 / cell)^3) bounds on ``|grad w|`` over each block's ``cell^3`` cells.

    As :func:`block_gradient_bounds` per cell (``cell`` 4 or 2): cell ``q = (i * m + j)
    * m + k`` for cell coordinates ``i = x // cell`` etc., ``m = 8 // cell``; ``inf``
    where an open edge comes within a voxel of the cell's voxel centres.
    """
    n = block_origins.shape[0]
    m = 8 // cell
    out = np.empty((n, m * m * m), np.float64)
    half = 0.5 * (cell - 1) * np.sqrt(3.0)
    mid = 0.5 * (cell - 1)
    for b in prange(n):
        for q in range(m * m * m):
            cx = block_origins[b, 0] + cell * (q // (m * m)) + mid
            cy = block_origins[b, 1] + cell * ((q // m) % m) + mid
            cz = block_origins[b, 2] + cell * (q % m) + mid
            f, curv, close = _edge_field(cx, cy, cz, half, segments, weights)
            out[b, q] = np.inf if close else (f + half * curv) / (4.0 * np.pi)
    return out


@njit(parallel=True)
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
    m = centres.shape[0]
    out = np.empty(m, np.float64)
    for p in prange(m):
        s = 0.0
        for k in range(ball_centre.shape[0]):
            dx = centres[p, 0] - ball_centre[k, 0]
            dy = centres[p, 1] - ball_centre[k, 1]
            dz = centres[p, 2] - ball_centre[k, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz) - ball_radius[k] - half
            if d <= 0.0:
                s = np.inf
                break
            s += area[k] / (d * d)
        out[p] = s * INV_4PI
    return out


@njit
def _cap_interval(cx, cy, cz, half, tris, segs, ones, start, near, nn):
    """``(w at c, radius)`` of the near caps' summed ``w`` over the ball ``(c, half)``;
    radius ``inf`` where the ball meets a cap (``w`` jumps by 1 across it) or comes
    within a voxel of a cap's boundary."""
    h2 = half * half
    w = 0.0
    grad = 0.0
    for i in range(nn):
        k = near[i]
        for t in range(start[k], start[k + 1]):
            tr = tris[t]
            d2, _, _, _ = closest_point_triangle(cx, cy, cz, tr[0], tr[1], tr[2], tr[3], tr[4], tr[5],
                                                 tr[6], tr[7], tr[8])
            if d2 <= h2:
                return 0.0, np.inf
            w += solid_angle(cx, cy, cz, tr)
        f, curv, close = _edge_field(cx, cy, cz, half, segs[start[k]:start[k + 1]], ones[start[k]:start[k + 1]])
        if close:
            return 0.0, np.inf
        grad += (f + half * curv) * INV_4PI
    return w * INV_4PI, grad * half


@njit(parallel=True)
def cap_classes(block_origins, blocks, dist, tris, start, ball_centre, ball_radius, area, lo, hi):
    """Where the winding number of hole caps may exceed ``lo`` and reach ``hi``, per voxel.

    Interval arithmetic from the centre of a ball that misses every cap: ``w`` there
    exactly, plus the Biot-Savart bound on ``|grad w|`` from the caps' boundary loops
    (:func:`_edge_field`) times the radius; a block first, then halves of undecided
    boxes down to single voxels, which are summed exactly. The ``lo`` test is only
    needed where a voxel is in the band (finite ``dist``): elsewhere only the sign
    (``hi``) matters. Per block, caps whose ball bound (:func:`cap_winding_bounds`) is
    below 1e-4 enter as that bound, and caps whose own interval over the block is
    narrower than 0.01 as that interval; only the others are summed in smaller boxes.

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

    Returns
    -------
    (B, 512) uint8
        Bit 0: ``|w|`` may exceed ``lo`` (band voxels only); bit 1: ``|w|`` may reach ``hi``.
    """
    nb = blocks.shape[0]
    n_caps = ball_centre.shape[0]
    out = np.zeros((nb, 512), np.uint8)
    segs = np.ascontiguousarray(tris[:, :6])
    ones = np.ones(tris.shape[0])
    big = 3.5 * np.sqrt(3.0)
    for i in prange(nb):
        b = blocks[i]
        ox = block_origins[b, 0]
        oy = block_origins[b, 1]
        oz = block_origins[b, 2]
        near = np.empty(n_caps, np.int64)
        one = np.empty(1, np.int64)
        nn = 0
        # The block's fixed part: w0 +- r0 from far and smooth caps.
        w0 = 0.0
        r0 = 0.0
        for k in range(n_caps):
            dx = ox + 3.5 - ball_centre[k, 0]
            dy = oy + 3.5 - ball_centre[k, 1]
            dz = oz + 3.5 - ball_centre[k, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz) - ball_radius[k] - big
            bound = np.inf if d <= 0.0 else area[k] * INV_4PI / (d * d)
            if bound <= 1e-4:
                r0 += bound
                continue
            one[0] = k
            wk, rk = _cap_interval(ox + 3.5, oy + 3.5, oz + 3.5, big, tris, segs, ones, start, one, 1)
            if rk < 0.01:
                w0 += wk
                r0 += rk
            else:
                near[nn] = k
                nn += 1
        # Boxes (x0, y0, z0, size) still to classify: a stack, 7 per level at most.
        stack = np.empty((32, 4), np.int64)
        if nn > 0:
            stack[0, 0] = 0
            stack[0, 1] = 0
            stack[0, 2] = 0
            stack[0, 3] = 8
            top = 1
        else:
            # Every cap is far or smooth over the block: one interval decides, or else
            # both bits are set (a threshold falls within 0.01 per cap of w0).
            w = abs(w0)
            code = 0 if w + r0 < lo else (1 if w + r0 < hi else 3)
            for v in range(512):
                out[i, v] = code if dist[b, v] < np.inf else code & 2
            top = 0
        while top > 0:
            top -= 1
            x0 = stack[top, 0]
            y0 = stack[top, 1]
            z0 = stack[top, 2]
            size = stack[top, 3]
            if size == 1:
                px = float(ox + x0)
                py = float(oy + y0)
                pz = float(oz + z0)
                w = 0.0
                for j in range(nn):
                    k = near[j]
                    for t in range(start[k], start[k + 1]):
                        w += solid_angle(px, py, pz, tris[t])
                w = abs(w * INV_4PI + w0)
                out[i, (x0 << 6) | (y0 << 3) | z0] = (1 if w + r0 > lo else 0) | (2 if w + r0 >= hi else 0)
                continue
            has = False
            for x in range(x0, x0 + size):
                for y in range(y0, y0 + size):
                    for z in range(z0, z0 + size):
                        if dist[b, (x << 6) | (y << 3) | z] < np.inf:
                            has = True
            m = 0.5 * (size - 1)
            w, r = _cap_interval(ox + x0 + m, oy + y0 + m, oz + z0 + m, m * np.sqrt(3.0), tris, segs, ones, start,
                                 near, nn)
            w = abs(w + w0)
            r += r0
            code = -1
            if w + r < lo:
                code = 0
            elif w + r < hi and (w - r > lo or not has):
                code = 1 if has else 0  # boxes without a band voxel need only the sign
            if code >= 0:
                for x in range(x0, x0 + size):
                    for y in range(y0, y0 + size):
                        for z in range(z0, z0 + size):
                            out[i, (x << 6) | (y << 3) | z] = code
                continue
            half = size // 2
            for q in range(8):
                stack[top, 0] = x0 + half * (q >> 2)
                stack[top, 1] = y0 + half * ((q >> 1) & 1)
                stack[top, 2] = z0 + half * (q & 1)
                stack[top, 3] = half
                top += 1
    return out
