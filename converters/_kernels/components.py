"""Regions of constant sign: union-find over band voxels and empty blocks.

Two neighbouring voxel centres ``a`` and ``b`` (one voxel apart) lie on the same
side of the surface when the segment between them touches no triangle. Two tests
decide it: ``d(a) + d(b) > 1`` suffices (the open balls of radius ``d(a)`` and
``d(b)`` hold no surface point and together cover the segment), and otherwise an
exact segment-triangle test over the hierarchy (:func:`open_edges`). Joining every
such pair (union-find with path halving; Tarjan, *Efficiency of a good but not
linear set union algorithm*, JACM 22(2), 1975) splits the band into regions that
each lie on one side, without any dense voxel array: blocks beyond the band enter
as whole components of a block-resolution grid. Walls thinner than a voxel
separate regions, because the pairs straddling them touch the wall.

The regions are then signed by evaluating the chosen sign method at a few sample
points each (:func:`component_samples`), which is what makes robust signs cheap.
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange
from distmap.formats._grid_kernels import _search

# Pairs whose distances sum to at most 1 + SAFE_MARGIN (voxels) are not joined.
SAFE_MARGIN = 1e-9


@njit
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit
def _union(parent, a, b):
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra == rb:
        return
    if ra < rb:
        parent[rb] = ra
    else:
        parent[ra] = rb


#: Plane and edge tolerance of the segment test, voxels: wider than float64 rounding
#: of index coordinates, so a segment through a shared edge never slips between the
#: two triangles (the test errs towards "crossed", which only splits regions).
SEGMENT_TOL = 1e-9


@njit
def _segment_crosses(ax, ay, az, bx, by, bz, tris, t):
    """Might the closed segment ``ab`` touch triangle ``t`` of ``tris``? Conservative.

    Both ends strictly on one side of the plane: no. Both within the tolerance of the
    plane (the segment lies in it): yes when the boxes overlap. Otherwise the point
    where the segment meets the plane is tested against the edges with the tolerance.
    """
    p0x = tris[t, 0]
    p0y = tris[t, 1]
    p0z = tris[t, 2]
    e1x = tris[t, 3] - p0x
    e1y = tris[t, 4] - p0y
    e1z = tris[t, 5] - p0z
    e2x = tris[t, 6] - p0x
    e2y = tris[t, 7] - p0y
    e2z = tris[t, 8] - p0z
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    nl = np.sqrt(nx * nx + ny * ny + nz * nz)
    if nl == 0.0:
        return False  # zero area: nothing to separate
    da = ((ax - p0x) * nx + (ay - p0y) * ny + (az - p0z) * nz) / nl
    db = ((bx - p0x) * nx + (by - p0y) * ny + (bz - p0z) * nz) / nl
    tol = SEGMENT_TOL
    if (da > tol and db > tol) or (da < -tol and db < -tol):
        return False
    if abs(da) <= tol and abs(db) <= tol:
        lx = min(p0x, tris[t, 3], tris[t, 6])
        hx = max(p0x, tris[t, 3], tris[t, 6])
        ly = min(p0y, tris[t, 4], tris[t, 7])
        hy = max(p0y, tris[t, 4], tris[t, 7])
        lz = min(p0z, tris[t, 5], tris[t, 8])
        hz = max(p0z, tris[t, 5], tris[t, 8])
        return not (max(ax, bx) < lx - tol or min(ax, bx) > hx + tol or max(ay, by) < ly - tol
                    or min(ay, by) > hy + tol or max(az, bz) < lz - tol or min(az, bz) > hz + tol)
    w = da / (da - db)
    w = min(max(w, 0.0), 1.0)
    xx = ax + w * (bx - ax)
    xy = ay + w * (by - ay)
    xz = az + w * (bz - az)
    nx /= nl
    ny /= nl
    nz /= nl
    for e in range(3):
        ux = tris[t, 3 * e]
        uy = tris[t, 3 * e + 1]
        uz = tris[t, 3 * e + 2]
        vx = tris[t, (3 * e + 3) % 9]
        vy = tris[t, (3 * e + 4) % 9]
        vz = tris[t, (3 * e + 5) % 9]
        ex = vx - ux
        ey = vy - uy
        ez = vz - uz
        el = np.sqrt(ex * ex + ey * ey + ez * ez)
        # Signed distance of x from the edge's line, within the plane, positive inside.
        c = ((ey * (xz - uz) - ez * (xy - uy)) * nx + (ez * (xx - ux) - ex * (xz - uz)) * ny
             + (ex * (xy - uy) - ey * (xx - ux)) * nz)
        if c < -tol * el:
            return False
    return True


@njit
def _segment_blocked(ax, ay, az, bx, by, bz, tris, node_lo, node_hi, child, start, count, order, stack):
    """Does any triangle touch the axis-aligned segment ``ab`` (``a <= b``)? BVH walk."""
    top = 1
    stack[0] = 0
    while top > 0:
        top -= 1
        n = stack[top]
        if (node_lo[n, 0] > bx or node_hi[n, 0] < ax or node_lo[n, 1] > by or node_hi[n, 1] < ay
                or node_lo[n, 2] > bz or node_hi[n, 2] < az):
            continue
        c = child[n]
        if c >= 0:
            stack[top] = c
            stack[top + 1] = c + 1
            top += 2
            continue
        for q in range(start[n], start[n] + count[n]):
            if _segment_crosses(ax, ay, az, bx, by, bz, tris, order[q]):
                return True
    return False


@njit(parallel=True)
def open_edges(block_origins, keys, dist, nearest, signs, trust_signs, tris, node_lo, node_hi, child,
               start, count, order, key_bias, key_bits):
    """Which +x/+y/+z neighbour pairs of each voxel cannot be separated by the surface.

    A pair is open when ``d(a) + d(b) > 1`` (the balls argument in the module
    docstring; a neighbour outside every band block is beyond the band width, so at
    least one voxel from the surface), or else when no triangle touches the segment
    between them (the nearest triangles of both ends are tried first, then the
    hierarchy). With ``trust_signs`` (a watertight, consistently oriented mesh, whose
    pseudonormal signs are exact), a segment that misses both nearest triangles is
    open when both ends have the same sign and closed when they differ, skipping the
    hierarchy; voxels on the surface (sign 0) still take the exact test.

    Parameters
    ----------
    block_origins : (N, 3) int64
    keys : (N,) int64
        Sorted packed block keys, in the order of ``block_origins``.
    dist : (N, 512) float64
    nearest : (N, 512) int32
    signs : (N, 512) int8
        Pseudonormal sign per voxel (0 where undecided).
    trust_signs : bool
    tris : (F, 9) float64
    node_lo, node_hi, child, start, count, order
        A :func:`~distmap.converters._kernels.bvh.build_bvh` hierarchy over ``tris``.
    key_bias, key_bits : int
        Block key packing.

    Returns
    -------
    (N, 512) uint8
        Bit ``axis`` set when the pair (voxel, voxel + e_axis) is open.
    """
    n = block_origins.shape[0]
    out = np.zeros((n, 512), np.uint8)
    lim = 1.0 + SAFE_MARGIN
    for b in prange(n):
        stack = np.empty(256, np.int64)
        ox = block_origins[b, 0]
        oy = block_origins[b, 1]
        oz = block_origins[b, 2]
        nb = np.empty(3, np.int64)
        for axis in range(3):
            cx = (ox >> 3) + (1 if axis == 0 else 0)
            cy = (oy >> 3) + (1 if axis == 1 else 0)
            cz = (oz >> 3) + (1 if axis == 2 else 0)
            nb[axis] = _search(keys, ((cx + key_bias) << (2 * key_bits)) | ((cy + key_bias) << key_bits)
                               | (cz + key_bias))
        for off in range(512):
            x = off >> 6
            y = (off >> 3) & 7
            z = off & 7
            da = dist[b, off]
            if da > lim:
                out[b, off] = 7  # da + db > lim for every neighbour: all three pairs open
                continue
            ta = nearest[b, off]
            mask = 0
            for axis in range(3):
                c = x if axis == 0 else (y if axis == 1 else z)
                step = 64 if axis == 0 else (8 if axis == 1 else 1)
                if c < 7:
                    nbk = np.int64(b)
                    o2 = off + step
                else:
                    nbk = nb[axis]
                    o2 = off - 7 * step
                if nbk < 0:
                    mask |= 1 << axis  # the neighbour lies beyond the band width
                    continue
                db = dist[nbk, o2]
                if da + db > lim:
                    mask |= 1 << axis
                    continue
                tb = nearest[nbk, o2]
                ax = float(ox + x)
                ay = float(oy + y)
                az = float(oz + z)
                bx = ax + (1.0 if axis == 0 else 0.0)
                by = ay + (1.0 if axis == 1 else 0.0)
                bz = az + (1.0 if axis == 2 else 0.0)
                if ta >= 0 and _segment_crosses(ax, ay, az, bx, by, bz, tris, ta):
                    continue
                if tb >= 0 and tb != ta and _segment_crosses(ax, ay, az, bx, by, bz, tris, tb):
                    continue
                if trust_signs:
                    sa = signs[b, off]
                    sb = signs[nbk, o2]
                    if sa != 0 and sb != 0:
                        if sa == sb:
                            mask |= 1 << axis
                        continue
                if not _segment_blocked(ax, ay, az, bx, by, bz, tris, node_lo, node_hi, child, start,
                                        count, order, stack):
                    mask |= 1 << axis
            out[b, off] = mask
    return out


@njit
def _block_face_pairs(block_origins, keys, parent, opened, b, block_grid, grid_lo, nv, key_bias, key_bits,
                      scratch):
    """Distinct joins ``(root, root)`` across block ``b``'s faces, in ``scratch[:n]``; returns ``n``.

    A voxel on the ``+axis`` face joins the voxel beyond it (a band block's, or the
    empty region's node) through its open bit; every voxel on a face towards an
    empty region joins that region (an empty block is beyond the width of every
    triangle, so the step cannot cross the surface). A neighbour beyond a clipped
    grid's edge is unknown and joins nothing. ``parent`` holds each band voxel's
    in-block root, so a face gives few distinct pairs.
    """
    n = 0
    bx = block_origins[b, 0] >> 3
    by = block_origins[b, 1] >> 3
    bz = block_origins[b, 2] >> 3
    for axis in range(3):
        stride = 64 if axis == 0 else (8 if axis == 1 else 1)
        bit = np.uint8(1 << axis)
        for sgn in range(2):
            cx = bx + (1 - 2 * sgn if axis == 0 else 0)
            cy = by + (1 - 2 * sgn if axis == 1 else 0)
            cz = bz + (1 - 2 * sgn if axis == 2 else 0)
            nb = _search(keys, ((cx + key_bias) << (2 * key_bits)) | ((cy + key_bias) << key_bits)
                         | (cz + key_bias))
            if nb >= 0 and sgn == 1:
                continue  # that block's own + face joins it
            lab = -1
            if nb < 0:
                gx = cx - grid_lo[0]
                gy = cy - grid_lo[1]
                gz = cz - grid_lo[2]
                if 0 <= gx < block_grid.shape[0] and 0 <= gy < block_grid.shape[1] and 0 <= gz < block_grid.shape[2]:
                    lab = block_grid[gx, gy, gz]
                if lab < 0:
                    continue
            for u in range(8):
                for v in range(8):
                    if axis == 0:
                        lo_off = (u << 3) | v
                    elif axis == 1:
                        lo_off = (u << 6) | v
                    else:
                        lo_off = (u << 6) | (v << 3)
                    hi_off = lo_off + 7 * stride
                    if sgn == 0:
                        if not opened[b, hi_off] & bit:
                            continue
                        ra = parent[b * 512 + hi_off]
                        rb = parent[nb * 512 + lo_off] if nb >= 0 else nv + lab
                    else:
                        ra = parent[b * 512 + lo_off]
                        rb = nv + lab
                    seen = False
                    for q in range(n - 1, -1, -1):
                        if scratch[q, 0] == ra and scratch[q, 1] == rb:
                            seen = True
                            break
                    if not seen:
                        scratch[n, 0] = ra
                        scratch[n, 1] = rb
                        n += 1
    return n


@njit(parallel=True)
def band_components(block_origins, keys, dist, opened, block_grid, grid_lo, n_empty, key_bias, key_bits):
    """Label regions of constant sign.

    Parameters
    ----------
    block_origins : (N, 3) int64
        ``ijk`` of each band block's minimum corner, in the order of ``keys``.
    keys : (N,) int64
        Sorted packed block keys.
    dist : (N, 512) float64
        Unsigned distance in voxels, ``inf`` where not computed (beyond the width).
    opened : (N, 512) uint8
        From :func:`open_edges`.
    block_grid : (X, Y, Z) int32
        Block-resolution grid around the band: the empty-region label (0 ..
        ``n_empty - 1``) of each block that is not a band block, -1 for band blocks.
        Unclipped, it has a margin of at least one empty block around the band; a
        neighbour beyond its edge (a clipped band) joins nothing.
    grid_lo : (3,) int64
        Block coordinates of ``block_grid[0, 0, 0]``.
    n_empty : int
        Number of empty-region labels.

    Returns
    -------
    labels : (N * 512 + n_empty,) int32
        Region of each band voxel (node ``n * 512 + offset``) then of each empty
        region (node ``N * 512 + label``), numbered 0 .. K - 1 in order of first node.
    k : int
        Number of regions.
    """
    n = block_origins.shape[0]
    nv = n * 512
    total = nv + n_empty
    # Unions always hang the larger root under the smaller, so every tree's root is
    # its smallest node: "numbered in order of first node" is the rank of the root,
    # whatever order the unions ran in. That lets all but the small join step run in
    # parallel.
    parent = np.empty(total, np.int32)  # < 2**31 nodes: memory runs out long before
    for i in prange(total):
        parent[i] = i
    # Steps inside a block, in parallel: a block's trees stay within its own 512
    # nodes, so threads never touch the same entries; then each voxel points straight
    # at its in-block root.
    for b in prange(n):
        for off in range(512):
            a = b * 512 + off
            x = off >> 6
            y = (off >> 3) & 7
            z = off & 7
            if x < 7 and opened[b, off] & 1:
                _union(parent, a, a + 64)
            if y < 7 and opened[b, off] & 2:
                _union(parent, a, a + 8)
            if z < 7 and opened[b, off] & 4:
                _union(parent, a, a + 1)
        for off in range(512):
            parent[b * 512 + off] = _find(parent, b * 512 + off)
    # Steps across block faces, as distinct pairs of in-block roots: counted, then
    # written, both in parallel (``parent`` is only read).
    counts = np.zeros(n + 1, np.int64)
    for b in prange(n):
        scratch = np.empty((384, 2), np.int64)
        counts[b + 1] = _block_face_pairs(block_origins, keys, parent, opened, b, block_grid, grid_lo, nv,
                                          key_bias, key_bits, scratch)
    ptr = np.cumsum(counts)
    pairs = np.empty((ptr[n], 2), np.int64)
    for b in prange(n):
        scratch = np.empty((384, 2), np.int64)
        m = _block_face_pairs(block_origins, keys, parent, opened, b, block_grid, grid_lo, nv, key_bias,
                              key_bits, scratch)
        pairs[ptr[b]:ptr[b] + m] = scratch[:m]
    for q in range(pairs.shape[0]):
        _union(parent, pairs[q, 0], pairs[q, 1])
    # Roots ranked by a chunked prefix count, then every node takes its root's rank.
    chunk = 1 << 16
    nchunk = (total + chunk - 1) // chunk
    per = np.zeros(nchunk + 1, np.int64)
    for c in prange(nchunk):
        s = 0
        for i in range(c * chunk, min(total, (c + 1) * chunk)):
            if parent[i] == i:
                s += 1
        per[c + 1] = s
    base = np.cumsum(per)
    labels = np.empty(total, np.int32)
    for c in prange(nchunk):
        r = base[c]
        for i in range(c * chunk, min(total, (c + 1) * chunk)):
            if parent[i] == i:
                labels[i] = r
                r += 1
    for c in prange(nchunk):
        for i in range(c * chunk, min(total, (c + 1) * chunk)):
            x = i
            while parent[x] != x:  # read only: roots are fixed now
                x = parent[x]
            if x != i:
                labels[i] = labels[x]
    return labels, int(base[nchunk])


@njit
def _mix(x):
    """splitmix64 finaliser: a fixed pseudo-random priority per node."""
    z = (x + np.uint64(0x9E3779B97F4A7C15))
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit
def _sample_range(labels, nv, dist, lo, hi, samples, prio, far, fard, size):
    """Fold nodes ``[lo, hi)`` into per-region lists of the lowest ``(priority, node)``."""
    per_component = prio.shape[1]
    for i in range(lo, hi):
        lab = labels[i]
        if i < nv:
            size[lab] += 1
            d = dist[i >> 9, i & 511]
            if np.isfinite(d) and d > fard[lab]:
                fard[lab] = d
                far[lab] = i
            # Far voxels first (top bits), then a fixed hash: winding numbers are
            # cheapest and most telling away from the surface.
            cls = np.uint64(0) if (not np.isfinite(d) or d >= 2.0) else (np.uint64(1) if d >= 1.0 else np.uint64(2))
            h = (cls << np.uint64(62)) | (_mix(np.uint64(i)) >> np.uint64(2)) | np.uint64(1)
        else:
            h = np.uint64(0)  # empty regions lie beyond the band: the most telling samples
        # Keep the lowest priorities, earlier nodes first among equals (insertion into a
        # short sorted list).
        if h < prio[lab, per_component - 1]:
            j = per_component - 1
            while j > 0 and prio[lab, j - 1] > h:
                prio[lab, j] = prio[lab, j - 1]
                samples[lab, j] = samples[lab, j - 1]
                j -= 1
            prio[lab, j] = h
            samples[lab, j] = i


@njit(parallel=True)
def component_samples(labels, k, dist, per_component, parts=0):
    """Up to ``per_component`` sample nodes per region, plus the region's farthest voxel.

    Empty-region nodes (``labels[N*512:]``, far from the surface) come first, then
    voxel nodes by a fixed hash priority, so the choice is deterministic: the lowest
    ``(priority, node)`` pairs, and the farthest voxel with the lowest node among
    equals. Two halves of the nodes are folded in parallel and merged when the
    regions are few enough for two sets of lists (``parts``: 0 chooses; 1 or more
    forces that many).

    Returns
    -------
    samples : (k, per_component + 1) int64
        Node indices, -1 padded.
    size : (k,) int64
        Number of voxel nodes per region.
    """
    nv = dist.shape[0] * 512
    total = labels.shape[0]
    if parts <= 0:
        parts = 2 if k <= 1 << 16 and total > 1 << 20 else 1
    samples = np.full((parts, k, per_component + 1), -1, np.int64)
    prio = np.full((parts, k, per_component), np.iinfo(np.uint64).max, np.uint64)
    far = np.full((parts, k), -1, np.int64)
    fard = np.full((parts, k), -1.0)
    size = np.zeros((parts, k), np.int64)
    cut = total // parts
    for p in prange(parts):
        _sample_range(labels, nv, dist, p * cut, total if p == parts - 1 else (p + 1) * cut, samples[p],
                      prio[p], far[p], fard[p], size[p])
    out = samples[0]
    for p in range(1, parts):
        # The second half's nodes are all later: on equal priority or distance the
        # first half's stay first, as in one serial pass.
        for lab in range(k):
            size[0, lab] += size[p, lab]
            if fard[p, lab] > fard[0, lab]:
                fard[0, lab] = fard[p, lab]
                far[0, lab] = far[p, lab]
            if prio[p, lab, 0] >= prio[0, lab, per_component - 1]:
                continue
            mp = np.empty(per_component, np.uint64)
            ms = np.empty(per_component, np.int64)
            a = 0
            c = 0
            for j in range(per_component):
                if c < per_component and prio[p, lab, c] < prio[0, lab, a]:
                    mp[j] = prio[p, lab, c]
                    ms[j] = samples[p, lab, c]
                    c += 1
                else:
                    mp[j] = prio[0, lab, a]
                    ms[j] = out[lab, a]
                    a += 1
            for j in range(per_component):
                prio[0, lab, j] = mp[j]
                out[lab, j] = ms[j]
    for lab in range(k):
        out[lab, per_component] = far[0, lab]
    return out, size[0]


@njit(parallel=True)
def gather_nodes(labels, selected, nv):
    """Voxel node indices whose region is flagged in ``selected`` (k,) bool, in order."""
    m = nv
    flags = np.zeros(m, np.bool_)
    for i in prange(m):
        flags[i] = selected[labels[i]]
    return np.flatnonzero(flags)


@njit(parallel=True)
def selected_blocks(labels, selected, n_blocks):
    """Band blocks (ascending) holding a voxel of a region flagged in ``selected`` (k,) bool."""
    has = np.zeros(n_blocks, np.bool_)
    for b in prange(n_blocks):
        for off in range(512):
            if selected[labels[b * 512 + off]]:
                has[b] = True
                break
    return np.flatnonzero(has)


@njit(parallel=True)
def undecided_nodes(blocks, labels, selected, done):
    """Voxel nodes (ascending) of ``blocks`` in selected regions that ``done`` does not mark."""
    nb = blocks.shape[0]
    counts = np.zeros(nb + 1, np.int64)
    for i in prange(nb):
        node0 = blocks[i] * 512
        c = 0
        for off in range(512):
            if selected[labels[node0 + off]] and not done[node0 + off]:
                c += 1
        counts[i + 1] = c
    ptr = np.cumsum(counts)
    out = np.empty(ptr[nb], np.int64)
    for i in prange(nb):
        node0 = blocks[i] * 512
        q = ptr[i]
        for off in range(512):
            if selected[labels[node0 + off]] and not done[node0 + off]:
                out[q] = node0 + off
                q += 1
    return out


@njit(parallel=True)
def local_seeds(blocks, labels, selected, opened, dist, lattice, sub=8, walk=True):
    """Seed voxels for the selected regions' voxels of each block, and who is near which.

    Voxels are split into parts inside each ``sub^3`` cell of the block (joined by
    open edges, so by surface-free steps); each part gets a seed at its voxel
    farthest from the surface and, with ``lattice``, every voxel of the lattice
    ``{2, 6}^3`` (``sub = 8``) or ``{1, 3, 5, 7}^3`` (``sub = 4``) that belongs to a
    part is a seed too. A multi-source breadth-first walk inside each part then gives
    every voxel its nearest seed in steps.

    Parameters
    ----------
    blocks : (B,) int64
        Band blocks to process.
    labels : (N * 512 + n_empty,) int32
        Region per node.
    selected : (k,) bool
        Regions to split.
    opened : (N, 512) uint8
        Open-edge bits from :func:`open_edges`.
    dist : (N, 512) float64
    lattice : bool
    sub : int
        Cell edge in voxels, 8 (the block) or 4 (its octants: walks stay inside
        one octant, so an octant's gradient bound holds along them).
    walk : bool
        Without ``lattice``, ``False`` skips the walk: each voxel's owner is its part's
        seed and ``steps`` the part's size minus one, a bound on any shortest walk in
        it (a walk visits distinct voxels). Far from open edges that bound already
        decides, at half the cost.

    Returns
    -------
    seeds : (B, 512) int32
        Seed offsets per block, -1 past the last.
    owner : (B, 512) int32
        Per voxel, the index (into ``seeds[i]``) of its nearest seed; -1 for voxels of
        unselected regions.
    steps : (B, 512) int32
        Per voxel, the steps to that seed along open edges inside the block (with
        ``walk=False``, the bound above).
    """
    nb = blocks.shape[0]
    seeds = np.empty((nb, 512), np.int32)
    owner = np.empty((nb, 512), np.int32)
    steps = np.empty((nb, 512), np.int32)
    per = 32  # blocks per parallel chunk, sharing one set of scratch arrays
    for ch in prange((nb + per - 1) // per):
        sel = np.empty(512, np.bool_)
        parent = np.empty(512, np.int64)
        far = np.empty(512, np.int64)
        best = np.empty(512, np.float64)
        size = np.empty(512, np.int64)
        queue = np.empty(512, np.int64)
        for i in range(ch * per, min(nb, (ch + 1) * per)):
            b = blocks[i]
            seeds[i, :] = -1
            owner[i, :] = -1
            steps[i, :] = 0
            best[:] = -1.0
            far[:] = -1
            size[:] = 0
            for off in range(512):
                sel[off] = selected[labels[b * 512 + off]]
                parent[off] = off
            for off in range(512):
                if not sel[off]:
                    continue
                x = off >> 6
                y = (off >> 3) & 7
                z = off & 7
                for axis in range(3):
                    c = x if axis == 0 else (y if axis == 1 else z)
                    if c % sub == sub - 1 or not (opened[b, off] >> axis) & 1:
                        continue
                    o2 = off + (64 if axis == 0 else (8 if axis == 1 else 1))
                    if sel[o2]:
                        _union(parent, off, o2)
            # Each part's farthest voxel from the surface (lowest offset among equals).
            for off in range(512):
                if not sel[off]:
                    continue
                r = _find(parent, off)
                parent[off] = r
                size[r] += 1
                d = dist[b, off]
                dd = 1e300 if not np.isfinite(d) else d
                if dd > best[r]:
                    best[r] = dd
                    far[r] = off
            # Seeds in offset order: each part's farthest voxel, then the lattice points.
            ns = 0
            tail = 0
            for off in range(512):
                if not sel[off]:
                    continue
                if sub == 8:
                    grid = lattice and ((off >> 6) & 3) == 2 and ((off >> 3) & 3) == 2 and (off & 3) == 2
                else:
                    grid = lattice and ((off >> 6) & 1) == 1 and ((off >> 3) & 1) == 1 and (off & 1) == 1
                if far[parent[off]] == off or grid:
                    seeds[i, ns] = off
                    owner[i, off] = ns
                    ns += 1
                    queue[tail] = off
                    tail += 1
            if not walk and not lattice:
                for off in range(512):
                    if sel[off] and owner[i, off] < 0:
                        r = parent[off]
                        owner[i, off] = owner[i, far[r]]
                        steps[i, off] = size[r] - 1
                continue
            # Multi-source breadth-first walk: nearest seed in steps.
            head = 0
            while head < tail:
                u = queue[head]
                head += 1
                ux = u >> 6
                uy = (u >> 3) & 7
                uz = u & 7
                for axis in range(3):
                    c = ux if axis == 0 else (uy if axis == 1 else uz)
                    step = 64 if axis == 0 else (8 if axis == 1 else 1)
                    # +axis through this voxel's open bit, -axis through the neighbour's.
                    for sgn in range(2):
                        if sgn == 0:
                            if c % sub == sub - 1 or not (opened[b, u] >> axis) & 1:
                                continue
                            v = u + step
                        else:
                            if c % sub == 0:
                                continue
                            v = u - step
                            if not (opened[b, v] >> axis) & 1:
                                continue
                        if sel[v] and owner[i, v] < 0:
                            owner[i, v] = owner[i, u]
                            steps[i, v] = steps[i, u] + 1
                            queue[tail] = v
                            tail += 1
    return seeds, owner, steps


@njit
def seed_points(blocks, block_origins, seeds):
    """Index-space points of the seeds from :func:`local_seeds`, block by block.

    Returns
    -------
    points : (S, 3) float64
    ptr : (B + 1,) int64
        Block ``i``'s seeds are ``points[ptr[i]:ptr[i + 1]]``, in ``seeds[i]`` order.
    """
    nb = blocks.shape[0]
    ptr = np.zeros(nb + 1, np.int64)
    for i in range(nb):
        k = 0
        while k < 512 and seeds[i, k] >= 0:
            k += 1
        ptr[i + 1] = ptr[i] + k
    pts = np.empty((ptr[nb], 3), np.float64)
    for i in range(nb):
        b = blocks[i]
        for k in range(ptr[i + 1] - ptr[i]):
            off = seeds[i, k]
            q = ptr[i] + k
            pts[q, 0] = block_origins[b, 0] + (off >> 6)
            pts[q, 1] = block_origins[b, 1] + ((off >> 3) & 7)
            pts[q, 2] = block_origins[b, 2] + (off & 7)
    return pts, ptr


@njit(parallel=True)
def decide_by_seeds(blocks, owner, steps, w_seed, ptr, grad, error, ambiguity, inside, uncertain, done,
                    cell=4):
    """Give each voxel its seed's side where ``w`` provably stays on it.

    A voxel ``L`` steps from its seed (``owner``, ``steps`` from :func:`local_seeds`)
    takes the seed's side when ``| |w_seed| - 1/2 | > grad * L + error`` (``grad``
    (B, (8 / cell)^3): the bound on ``|grad w|`` per step over the walk's cell, cell
    ``(x // cell * m + y // cell) * m + z // cell`` with ``m = 8 // cell``; with
    ``cell = 4`` and all eight equal for walks over the whole block). Writes
    ``inside``, ``uncertain`` (the seed's margin below ``ambiguity``) and ``done`` at
    node ``block * 512 + offset``.

    Returns
    -------
    (B,) bool
        Blocks that kept an undecided voxel.
    """
    nb = blocks.shape[0]
    m = 8 // cell
    left = np.zeros(nb, np.bool_)
    for i in prange(nb):
        node0 = blocks[i] * 512
        for off in range(512):
            o = owner[i, off]
            if o < 0:
                continue
            ws = w_seed[ptr[i] + o]
            margin = abs(ws - 0.5)
            g = grad[i, (((off >> 6) // cell) * m + ((off >> 3) & 7) // cell) * m + (off & 7) // cell]
            reach = 0.0 if steps[i, off] == 0 else g * steps[i, off]
            if margin > error and margin > reach + error:
                inside[node0 + off] = ws > 0.5
                uncertain[node0 + off] = margin < ambiguity
                done[node0 + off] = True
            else:
                left[i] = True
    return left


@njit
def _cube_neighbour(u, a, s):
    """Neighbour of cell ``u`` of an ``s^3`` cube along direction ``a`` (+x -x +y -y +z -z), or -1."""
    x = u // (s * s) + (1 if a == 0 else (-1 if a == 1 else 0))
    y = (u // s) % s + (1 if a == 2 else (-1 if a == 3 else 0))
    z = u % s + (1 if a == 4 else (-1 if a == 5 else 0))
    if x < 0 or y < 0 or z < 0 or x >= s or y >= s or z >= s:
        return -1
    return (x * s + y) * s + z


@njit(parallel=True)
def coarse_seeds(redo, s, cells):
    """Seeds for the empty blocks to decide, super-block by super-block.

    The block grid is cut into cubes of ``s^3`` blocks. Inside each cube the blocks
    to decide are split into 6-connected parts (empty blocks hold no surface, so
    moving between neighbours crosses none); each part gets one seed, its block
    nearest the cube's centre, and a breadth-first walk gives every block its steps
    (of 8 voxels) to that seed.

    Parameters
    ----------
    redo : (X, Y, Z) bool
        Empty blocks whose side is to be decided.
    s : int
        Cube edge in blocks.
    cells : (C, 3) int64
        Cube coordinates to process (block ``cells * s + (i, j, k)``).

    Returns
    -------
    seeds : (C, s^3) int32
        Local index ``(i * s + j) * s + k`` of each part's seed, -1 past the last.
    owner : (C, s^3) int32
        Per local block, the part (index into ``seeds[c]``), -1 where not to decide.
    steps : (C, s^3) int32
        Block steps to the seed.
    """
    nc = cells.shape[0]
    n = s * s * s
    X, Y, Z = redo.shape
    seeds = np.full((nc, n), -1, np.int32)
    owner = np.full((nc, n), -1, np.int32)
    steps = np.zeros((nc, n), np.int32)
    mid = 0.5 * (s - 1)
    for c in prange(nc):
        sel = np.zeros(n, np.bool_)
        for q in range(n):
            x = cells[c, 0] * s + q // (s * s)
            y = cells[c, 1] * s + (q // s) % s
            z = cells[c, 2] * s + q % s
            sel[q] = x < X and y < Y and z < Z and redo[x, y, z]
        queue = np.empty(n, np.int64)
        ns = 0
        for start in range(n):
            if not sel[start] or owner[c, start] >= 0:
                continue
            # Flood this part once to find its block nearest the centre, then walk from it.
            tail = 1
            queue[0] = start
            owner[c, start] = ns
            head = 0
            best = start
            bd = 1e300
            while head < tail:
                u = queue[head]
                head += 1
                d = (u // (s * s) - mid) ** 2 + ((u // s) % s - mid) ** 2 + (u % s - mid) ** 2
                if d < bd:
                    bd = d
                    best = u
                for a in range(6):
                    v = _cube_neighbour(u, a, s)
                    if v < 0:
                        continue
                    if sel[v] and owner[c, v] < 0:
                        owner[c, v] = ns
                        queue[tail] = v
                        tail += 1
            # Steps from the seed, over the same part.
            part = queue[:tail].copy()
            for q in part:
                steps[c, q] = -1
            steps[c, best] = 0
            queue[0] = best
            head = 0
            tail = 1
            while head < tail:
                u = queue[head]
                head += 1
                for a in range(6):
                    v = _cube_neighbour(u, a, s)
                    if v < 0:
                        continue
                    if owner[c, v] == ns and steps[c, v] < 0:
                        steps[c, v] = steps[c, u] + 1
                        queue[tail] = v
                        tail += 1
            seeds[c, ns] = best
            ns += 1
    return seeds, owner, steps


@njit
def region_counts(vox_labels, dist, pn, k):
    """Per region: voxels off the surface, and voxels the pseudonormal puts inside / outside.

    Parameters
    ----------
    vox_labels : (M,) int32
        Region of each band voxel.
    dist : (M,) float64
    pn : (M,) int8
        Pseudonormal sign (-1 inside, +1 outside, 0 undecided).
    k : int

    Returns
    -------
    off_surface, pn_in, pn_out : (k,) int64
    """
    off = np.zeros(k, np.int64)
    pin = np.zeros(k, np.int64)
    pout = np.zeros(k, np.int64)
    for i in range(vox_labels.shape[0]):
        r = vox_labels[i]
        if dist[i] > 0.0:
            off[r] += 1
        if pn[i] < 0:
            pin[r] += 1
        elif pn[i] > 0:
            pout[r] += 1
    return off, pin, pout
