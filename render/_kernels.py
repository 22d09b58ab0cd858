"""Numba kernels of the renderer and the normal estimators.

Pure functions of contiguous arrays and scalars (rule 6 of the house style): a grid
is passed as its sorted packed leaf keys, its (N, 512) leaf values and its three
tile tables, exactly what :mod:`distmap.formats._grid_kernels` looks values up in;
a world point goes to index space through a (3, 4) world-to-index affine. No Python
objects, no logging, no I/O. The Python wrappers in :mod:`distmap.render.normals`
and :mod:`distmap.render.raycast` check every input before calling in here.

Estimator codes (see :class:`distmap.render.normals.Estimator` for the papers):
``0`` CD2, ``1`` CD4, ``2`` cubic B-spline derivative, ``3`` Sobel, ``4`` Gaussian
derivative. Every gradient is with respect to index coordinates; the wrappers map
it to world space by the chain rule.
"""

from __future__ import annotations

import math

import numpy as np

from distmap._jit import njit, prange
from distmap.formats._grid_kernels import _search, pack_key

EST_CD2 = 0
EST_CD4 = 1
EST_BSPLINE = 2
EST_SOBEL = 3
EST_GAUSSIAN = 4


# -- value lookups ----------------------------------------------------------------------
# A block code is the leaf index (>= 0), ``-2 - t`` for level-1 tile ``t``, or -1 for a
# block with neither (an upper tile or the background). With a dense block table
# (``bidx``, covering every leaf and level-1 tile) the code is one load; without one,
# two binary searches.
@njit(_nrt=False)
def _block(bx, by, bz, bidx, blo, keys, t1k):
    """Code of block (bx, by, bz) (see above)."""
    if bidx.shape[0] > 0:
        x = bx - blo[0]
        y = by - blo[1]
        z = bz - blo[2]
        if 0 <= x < bidx.shape[0] and 0 <= y < bidx.shape[1] and 0 <= z < bidx.shape[2]:
            return np.int64(bidx[x, y, z])
        return np.int64(-1)
    n = _search(keys, pack_key(bx, by, bz))
    if n >= 0:
        return n
    if t1k.shape[0] > 0:
        t = _search(t1k, pack_key(bx, by, bz))
        if t >= 0:
            return -2 - t
    return np.int64(-1)


@njit(_nrt=False)
def _const(code, i, j, k, t1v, t2k, t2v, t3k, t3v, background):
    """Value of voxel (i, j, k) in a block without a leaf, from its code."""
    if code <= -2:
        return t1v[-2 - code]
    if t2k.shape[0] > 0:
        t = _search(t2k, pack_key(i >> 7, j >> 7, k >> 7))
        if t >= 0:
            return t2v[t]
    if t3k.shape[0] > 0:
        t = _search(t3k, pack_key(i >> 12, j >> 12, k >> 12))
        if t >= 0:
            return t3v[t]
    return background


@njit(_nrt=False)
def _value_t(i, j, k, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Value of voxel (i, j, k)."""
    c = _block(i >> 3, j >> 3, k >> 3, bidx, blo, keys, t1k)
    if c >= 0:
        return vals[c, ((i & 7) << 6) | ((j & 7) << 3) | (k & 7)]
    return _const(c, i, j, k, t1v, t2k, t2v, t3k, t3v, bg)


@njit(_nrt=False)
def _value_cold(i, j, k, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """:func:`_value_t` as a real call: the rare corners outside the block table or in
    an upper tile, kept out of the inlined sampler so that it stays small."""
    return _value_t(i, j, k, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)


# The sampler below is inlined into its callers at numba IR level (``inline="always"``):
# LLVM would not inline it, and as a call it passes every field of eleven arrays per
# sample (about 90 arguments): 170 ns per sample along rays against 60 ns inlined, on
# this 2-core machine under load. Everything off the table path goes through the
# non-inlined :func:`_value_cold`, which keeps the inlined body small.
@njit(_nrt=False, inline="always")
def _corner(i, j, k, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Value of voxel (i, j, k): one table load where the table covers it."""
    x = (i >> 3) - blo[0]
    y = (j >> 3) - blo[1]
    z = (k >> 3) - blo[2]
    if 0 <= x < bidx.shape[0] and 0 <= y < bidx.shape[1] and 0 <= z < bidx.shape[2]:
        c = bidx[x, y, z]
        if c >= 0:
            return np.float64(vals[c, ((i & 7) << 6) | ((j & 7) << 3) | (k & 7)])
        if c <= -2:
            return t1v[-2 - c]
        if t2k.shape[0] == 0 and t3k.shape[0] == 0:
            return bg
    return _value_cold(i, j, k, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)


@njit(_nrt=False, inline="always")
def _trilinear(x, y, z, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Trilinear interpolation at one index point (voxel centres at integers).

    Two out of three points have their 2x2x2 stencil inside one 8^3 block: one block
    lookup serves all eight corners there. Otherwise each corner is looked up alone
    (:func:`_corner`).
    """
    fx = math.floor(x)
    fy = math.floor(y)
    fz = math.floor(z)
    i0 = np.int64(fx)
    j0 = np.int64(fy)
    k0 = np.int64(fz)
    tx = x - fx
    ty = y - fy
    tz = z - fz
    li = i0 & 7
    lj = j0 & 7
    lk = k0 & 7
    if li < 7 and lj < 7 and lk < 7 and bidx.shape[0] > 0:
        bx = (i0 >> 3) - blo[0]
        by = (j0 >> 3) - blo[1]
        bz = (k0 >> 3) - blo[2]
        if 0 <= bx < bidx.shape[0] and 0 <= by < bidx.shape[1] and 0 <= bz < bidx.shape[2]:
            n = bidx[bx, by, bz]
            if n >= 0:
                b = (li << 6) | (lj << 3) | lk
                c00 = vals[n, b] * (1.0 - tz) + vals[n, b + 1] * tz
                c01 = vals[n, b + 8] * (1.0 - tz) + vals[n, b + 9] * tz
                c10 = vals[n, b + 64] * (1.0 - tz) + vals[n, b + 65] * tz
                c11 = vals[n, b + 72] * (1.0 - tz) + vals[n, b + 73] * tz
                c0 = c00 * (1.0 - ty) + c01 * ty
                c1 = c10 * (1.0 - ty) + c11 * ty
                return c0 * (1.0 - tx) + c1 * tx
            if n <= -2:
                return t1v[-2 - n]
            if t2k.shape[0] == 0 and t3k.shape[0] == 0:
                return bg
    c000 = _corner(i0, j0, k0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c001 = _corner(i0, j0, k0 + 1, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c010 = _corner(i0, j0 + 1, k0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c011 = _corner(i0, j0 + 1, k0 + 1, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c100 = _corner(i0 + 1, j0, k0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c101 = _corner(i0 + 1, j0, k0 + 1, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c110 = _corner(i0 + 1, j0 + 1, k0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c111 = _corner(i0 + 1, j0 + 1, k0 + 1, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    c00 = c000 * (1.0 - tz) + c001 * tz
    c01 = c010 * (1.0 - tz) + c011 * tz
    c10 = c100 * (1.0 - tz) + c101 * tz
    c11 = c110 * (1.0 - tz) + c111 * tz
    c0 = c00 * (1.0 - ty) + c01 * ty
    c1 = c10 * (1.0 - ty) + c11 * ty
    return c0 * (1.0 - tx) + c1 * tx


@njit(parallel=True)
def trilinear_points(uvw, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Trilinear samples at (M, 3) float64 index points; (M,) float64."""
    m = uvw.shape[0]
    out = np.empty(m, dtype=np.float64)
    for p in prange(m):
        out[p] = _trilinear(uvw[p, 0], uvw[p, 1], uvw[p, 2], bidx, blo, keys, vals,
                            t1k, t1v, t2k, t2v, t3k, t3v, bg)
    return out


# -- gradient estimators ----------------------------------------------------------------
@njit(_nrt=False)
def _bspline_weights(t):
    """Cubic B-spline weights and their derivatives at nodes -1, 0, 1, 2 for fraction t."""
    s = 1.0 - t
    w0 = s * s * s / 6.0
    w1 = (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0
    w2 = (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0
    w3 = t * t * t / 6.0
    d0 = -0.5 * s * s
    d1 = 1.5 * t * t - 2.0 * t
    d2 = -1.5 * t * t + t + 0.5
    d3 = 0.5 * t * t
    return (w0, w1, w2, w3), (d0, d1, d2, d3)


@njit(_nrt=False)
def _cd4(x, y, z, ex, ey, ez, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Fourth-order central difference of trilinear samples along (ex, ey, ez)."""
    p1 = _trilinear(x + ex, y + ey, z + ez, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    m1 = _trilinear(x - ex, y - ey, z - ez, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    p2 = _trilinear(x + 2.0 * ex, y + 2.0 * ey, z + 2.0 * ez, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    m2 = _trilinear(x - 2.0 * ex, y - 2.0 * ey, z - 2.0 * ez, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    return (8.0 * (p1 - m1) - (p2 - m2)) / 12.0


@njit(_nrt=False)
def _gradient(x, y, z, est, sigma, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Index-space gradient at one point by estimator ``est``; returns (gx, gy, gz)."""
    if est == EST_CD2:
        gx = 0.5 * (_trilinear(x + 1.0, y, z, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                    - _trilinear(x - 1.0, y, z, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg))
        gy = 0.5 * (_trilinear(x, y + 1.0, z, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                    - _trilinear(x, y - 1.0, z, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg))
        gz = 0.5 * (_trilinear(x, y, z + 1.0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                    - _trilinear(x, y, z - 1.0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg))
        return gx, gy, gz
    if est == EST_CD4:
        gx = _cd4(x, y, z, 1.0, 0.0, 0.0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
        gy = _cd4(x, y, z, 0.0, 1.0, 0.0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
        gz = _cd4(x, y, z, 0.0, 0.0, 1.0, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
        return gx, gy, gz
    if est == EST_BSPLINE:
        fx = math.floor(x)
        fy = math.floor(y)
        fz = math.floor(z)
        i0 = np.int64(fx) - 1
        j0 = np.int64(fy) - 1
        k0 = np.int64(fz) - 1
        wx, dx = _bspline_weights(x - fx)
        wy, dy = _bspline_weights(y - fy)
        wz, dz = _bspline_weights(z - fz)
        gx = 0.0
        gy = 0.0
        gz = 0.0
        for a in range(4):
            for b in range(4):
                for c in range(4):
                    v = _value_t(i0 + a, j0 + b, k0 + c, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                    gx += dx[a] * wy[b] * wz[c] * v
                    gy += wx[a] * dy[b] * wz[c] * v
                    gz += wx[a] * wy[b] * dz[c] * v
        return gx, gy, gz
    if est == EST_SOBEL:
        # Trilinear interpolation of the 3x3x3 Sobel gradient at voxel centres equals the
        # same stencil applied to trilinear samples (both are linear and shift-invariant).
        gx = 0.0
        gy = 0.0
        gz = 0.0
        for a in range(-1, 2):
            sa = 2.0 if a == 0 else 1.0
            for b in range(-1, 2):
                sb = 2.0 if b == 0 else 1.0
                for c in range(-1, 2):
                    sc = 2.0 if c == 0 else 1.0
                    if a == 0 and b == 0 and c == 0:
                        continue
                    v = _trilinear(x + a, y + b, z + c, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                    gx += a * sb * sc * v
                    gy += b * sa * sc * v
                    gz += c * sa * sb * v
        # Smoothing [1, 2, 1] / 4 on two axes, derivative [-1, 0, 1] / 2 on the third.
        return gx / 32.0, gy / 32.0, gz / 32.0
    # EST_GAUSSIAN: derivative of the Gaussian-filtered field at the point, with the
    # weights on each axis normalised so that constants give 0 and linear ramps their
    # exact slope despite the truncated window. Weights are recomputed in the loops
    # rather than stored, so the kernel allocates nothing.
    r = max(1, int(math.ceil(3.0 * sigma)))
    n = 2 * r
    cx = np.int64(math.floor(x)) - r + 1
    cy = np.int64(math.floor(y)) - r + 1
    cz = np.int64(math.floor(z)) - r + 1
    ux = x - cx
    uy = y - cy
    uz = z - cz
    sx, mx, qx = _gauss_moments(ux, n, sigma)
    sy, my, qy = _gauss_moments(uy, n, sigma)
    sz, mz, qz = _gauss_moments(uz, n, sigma)
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for a in range(n):
        wa, da = _gauss_weight(a, ux, sigma, sx, mx, qx)
        for b in range(n):
            wb, db = _gauss_weight(b, uy, sigma, sy, my, qy)
            for c in range(n):
                wc, dc = _gauss_weight(c, uz, sigma, sz, mz, qz)
                v = _value_t(cx + a, cy + b, cz + c, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                gx += da * wb * wc * v
                gy += wa * db * wc * v
                gz += wa * wb * dc * v
    return gx, gy, gz


@njit(_nrt=False)
def _gauss_moments(u, n, sigma):
    """Normalisers of the Gaussian weights at nodes ``0..n-1`` for a point at ``u``:
    ``(S, mu, M2)`` with ``w_a = exp(-((a - u) / sigma)^2 / 2) / S`` summing to 1,
    ``mu = sum w_a (a - u)`` and ``M2 = sum w_a ((a - u) - mu) (a - u)``."""
    s = 0.0
    s1 = 0.0
    s2 = 0.0
    for a in range(n):
        e = (a - u) / sigma
        w = math.exp(-0.5 * e * e)
        s += w
        s1 += w * (a - u)
        s2 += w * (a - u) * (a - u)
    mu = s1 / s
    return s, mu, s2 / s - mu * s1 / s


@njit(_nrt=False)
def _gauss_weight(a, u, sigma, s, mu, m2):
    """Smoothing weight and derivative weight of node ``a``: sum(w) = 1, sum(d) = 0,
    sum(d * (a - u)) = 1."""
    e = (a - u) / sigma
    w = math.exp(-0.5 * e * e) / s
    return w, w * ((a - u) - mu) / m2


@njit(parallel=True)
def gradient_points(uvw, est, sigma, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg):
    """Index-space gradients at (M, 3) float64 index points; (M, 3) float64."""
    m = uvw.shape[0]
    out = np.empty((m, 3), dtype=np.float64)
    for p in prange(m):
        gx, gy, gz = _gradient(uvw[p, 0], uvw[p, 1], uvw[p, 2], est, sigma,
                               bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
        out[p, 0] = gx
        out[p, 1] = gy
        out[p, 2] = gz
    return out


# -- shading ----------------------------------------------------------------------------
@njit(_nrt=False)
def _phong(nx, ny, nz, vx, vy, vz, cr, cg, cb, light_dirs, light_cols, ka, kd, ks, shininess, strength):
    """Blinn-Phong colour of one sample (ambient + per light diffuse and specular).

    ``n`` the unit normal, ``v`` the unit vector towards the eye, ``c`` the base colour,
    ``light_dirs`` (L, 3) unit vectors towards each light, ``light_cols`` (L, 3),
    ``strength`` the normal's magnitude (the patent scales diffuse and specular by it).
    """
    r = ka * cr
    g = ka * cg
    b = ka * cb
    for i in range(light_dirs.shape[0]):
        lx = light_dirs[i, 0]
        ly = light_dirs[i, 1]
        lz = light_dirs[i, 2]
        ndl = nx * lx + ny * ly + nz * lz
        if ndl <= 0.0:
            continue
        hx = lx + vx
        hy = ly + vy
        hz = lz + vz
        hn = math.sqrt(hx * hx + hy * hy + hz * hz)
        spec = 0.0
        if hn > 0.0:
            ndh = (nx * hx + ny * hy + nz * hz) / hn
            if ndh > 0.0:
                spec = ks * ndh ** shininess
        dif = kd * ndl
        r += strength * light_cols[i, 0] * (dif * cr + spec)
        g += strength * light_cols[i, 1] * (dif * cg + spec)
        b += strength * light_cols[i, 2] * (dif * cb + spec)
    return r, g, b


@njit(parallel=True)
def shade_phong(normals, view, colors, light_dirs, light_cols, ka, kd, ks, shininess):
    """Blinn-Phong colours of M samples.

    Parameters
    ----------
    normals, view, colors : (M, 3) float64
        Unit normals, unit vectors towards the eye, base colours.
    light_dirs, light_cols : (L, 3) float64

    Returns
    -------
    (M, 3) float64
    """
    m = normals.shape[0]
    out = np.empty((m, 3), dtype=np.float64)
    for p in prange(m):
        r, g, b = _phong(normals[p, 0], normals[p, 1], normals[p, 2], view[p, 0], view[p, 1], view[p, 2],
                         colors[p, 0], colors[p, 1], colors[p, 2], light_dirs, light_cols,
                         ka, kd, ks, shininess, 1.0)
        out[p, 0] = r
        out[p, 1] = g
        out[p, 2] = b
    return out


# -- ray set-up -------------------------------------------------------------------------
@njit(_nrt=False, inline="always")
def _to_index(inv, px, py, pz):
    return (inv[0, 0] * px + inv[0, 1] * py + inv[0, 2] * pz + inv[0, 3],
            inv[1, 0] * px + inv[1, 1] * py + inv[1, 2] * pz + inv[1, 3],
            inv[2, 0] * px + inv[2, 1] * py + inv[2, 2] * pz + inv[2, 3])


@njit(_nrt=False, inline="always")
def _slab1(o, d, lo, hi, t0, t1):
    """Clip the interval (t0, t1) of o + t d to lo <= x <= hi on one axis."""
    if d != 0.0:
        ta = (lo - o) / d
        tb = (hi - o) / d
        if ta > tb:
            ta, tb = tb, ta
        return max(t0, ta), min(t1, tb)
    if o < lo or o > hi:
        return 1.0, -1.0
    return t0, t1


@njit(_nrt=False, inline="always")
def _exit(u, d, lo, hi):
    """Ray parameter at which u + t d leaves [lo, hi) on one axis (inf if parallel)."""
    if d > 0.0:
        return (hi - u) / d
    if d < 0.0:
        return (lo - u) / d
    return np.inf


@njit(_nrt=False, inline="always")
def _skip(ux, uy, uz, dx, dy, dz, dlen, prox, plo, cell):
    """Ray parameter (world units) that is safe to advance from index point u along the
    index-space direction d (``dlen = |d|``, voxels per world unit) without any trilinear
    stencil touching an occupied cell; 0 if none.

    From the chessboard proximity map (proximity clouds: Cohen and Sheffer, "Proximity
    clouds -- an acceleration technique for 3D grid traversal", The Visual Computer 11
    (1994)): at chessboard distance ``k >= 2`` cells every occupied voxel is at least
    ``(k - 1) cell - 1`` voxels away. In an empty cell next to an occupied one
    (``k == 1``) the ray may still cross the part of the cell where stencils stay
    inside it, ``[lo, hi - 1)`` per axis, in one step.
    """
    if prox.shape[0] == 0:
        return 0.0
    cx = np.int64(math.floor((ux - plo[0]) / cell))
    cy = np.int64(math.floor((uy - plo[1]) / cell))
    cz = np.int64(math.floor((uz - plo[2]) / cell))
    if cx < 0 or cy < 0 or cz < 0 or cx >= prox.shape[0] or cy >= prox.shape[1] or cz >= prox.shape[2]:
        return 0.0
    dcell = prox[cx, cy, cz]
    if dcell >= 2:
        return ((dcell - 1) * cell - 1.0) / dlen
    if dcell == 1:
        lx = plo[0] + cx * cell
        ly = plo[1] + cy * cell
        lz = plo[2] + cz * cell
        if ux < lx or uy < ly or uz < lz or ux >= lx + cell - 1.0 or uy >= ly + cell - 1.0 or uz >= lz + cell - 1.0:
            return 0.0
        t = min(_exit(ux, dx, lx, lx + cell - 1.0), _exit(uy, dy, ly, ly + cell - 1.0),
                _exit(uz, dz, lz, lz + cell - 1.0))
        return t if t < np.inf else 0.0
    return 0.0


# -- surface mode: sphere tracing -------------------------------------------------------
@njit(parallel=True)
def trace_surface(origins, dirs, inv, lo, hi, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
                  iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps, refine_iters, tol,
                  prox, plo, cell):
    """First crossing of ``value = iso`` along each ray, by sphere tracing.

    The distance to the iso-surface bounds the step (Hart, "Sphere tracing", The Visual
    Computer 12 (1996); the "distance map" acceleration of Zuiderveld and Sramek that
    the patent cites), empty cells are crossed in one step from a proximity map, and
    the bracketed crossing is refined by Illinois regula falsi (a secant step that
    halves the stale end's weight) which never leaves the bracket.

    Parameters
    ----------
    origins, dirs : (M, 3) float64
        World ray origins and unit directions; ``t`` is world distance.
    inv : (3, 4) float64
        World-to-index affine.
    lo, hi : (3,) float64
        Index box that holds every leaf (padded for the trilinear stencil).
    iso : float
        Iso-value (0 for level sets).
    distance_step : bool
        True when values are world distances (level sets): step by ``|value - iso|``.
    step_scale, min_step, fixed_step : float
        Distance steps are scaled by ``step_scale`` and at least ``min_step`` (world);
        without distances the step is ``fixed_step`` (world).
    relax : float
        Over-relaxation of distance steps, in [1, 2) (Keinert, Schaefer, Korndoerfer,
        Ganse and Stamminger, "Enhanced sphere tracing", STAG 2014): a step of
        ``relax * radius`` is kept only if the distance spheres at both ends overlap,
        so no surface can be stepped over; otherwise it is undone and plain steps
        follow. Oblique rays converge in a few steps instead of many.
    max_steps, refine_iters : int
    tol : float
        Refinement stops once the bracket is this short (world units).
    prox : (X, Y, Z) int32, plo : (3,) float64, cell : float
        Chessboard distance (in cells) to the nearest occupied cell, the index of the
        map's minimum corner and the cell edge in voxels; an empty map disables skipping.

    Returns
    -------
    t : (M,) float64
        World distance to the hit along each ray (NaN where the ray misses).
    steps : (M,) int32
        Samples taken (a cost measure).
    """
    m = origins.shape[0]
    t_out = np.full(m, np.nan)
    steps_out = np.zeros(m, dtype=np.int32)
    for p in prange(m):
        t, n = _trace_ray(origins[p, 0], origins[p, 1], origins[p, 2], dirs[p, 0], dirs[p, 1], dirs[p, 2],
                          inv, lo, hi, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
                          iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps, refine_iters,
                          tol, prox, plo, cell)
        t_out[p] = t
        steps_out[p] = n
    return t_out, steps_out


@njit(_nrt=False)
def _trace_ray(ox, oy, oz, dx, dy, dz, inv, lo, hi, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
               iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps, refine_iters, tol,
               prox, plo, cell):
    """One ray of :func:`trace_surface`: ``(t or NaN, samples taken)``.

    A separate function compiled without reference counting, so the loop over
    samples does no atomic increments on the arrays it reads.
    """
    oi0, oi1, oi2 = _to_index(inv, ox, oy, oz)
    di0 = inv[0, 0] * dx + inv[0, 1] * dy + inv[0, 2] * dz
    di1 = inv[1, 0] * dx + inv[1, 1] * dy + inv[1, 2] * dz
    di2 = inv[2, 0] * dx + inv[2, 1] * dy + inv[2, 2] * dz
    dlen = math.sqrt(di0 * di0 + di1 * di1 + di2 * di2)  # voxels per world unit
    t0, t1 = _slab1(oi0, di0, lo[0], hi[0], 0.0, np.inf)
    t0, t1 = _slab1(oi1, di1, lo[1], hi[1], t0, t1)
    t0, t1 = _slab1(oi2, di2, lo[2], hi[2], t0, t1)
    if not (t1 > t0):
        return np.nan, 0
    t = t0
    f = 0.0
    # ``have``: f is the sample at t. After a step that the proximity map alone decided,
    # the landing point is not sampled (nothing there can change side, by the map's
    # construction) and the next sample is compared with the last one taken, (tp, fp):
    # rays cross empty space with no field samples at all.
    have = False
    tp = t
    fp = 0.0
    sampled = False
    n = 0
    hit = False
    ta = t
    fa = f
    tb = t
    fb = f
    om = relax
    while n < max_steps:
        if t > t1:
            break
        skip = _skip(oi0 + t * di0, oi1 + t * di1, oi2 + t * di2, di0, di1, di2, dlen, prox, plo, cell)
        if not have:
            if skip >= min_step:
                # (a skip shorter than the smallest step is ignored: a point that a
                # rounding left just inside a cell boundary must not stall the ray)
                t += skip
                continue
            f = _trilinear(oi0 + t * di0, oi1 + t * di1, oi2 + t * di2, bidx, blo, keys, vals,
                           t1k, t1v, t2k, t2v, t3k, t3v, bg) - iso
            n += 1
            if sampled and (fp < 0.0) != (f < 0.0):
                hit = True
                ta = tp
                fa = fp
                tb = t
                fb = f
                break
            have = True
            sampled = True
        if f == 0.0:
            hit = True
            ta = t
            fa = 0.0
            tb = t
            fb = 0.0
            break
        radius = abs(f) * step_scale
        if distance_step:
            step = max(om * radius, min_step)
        else:
            step = fixed_step
        if skip >= step:
            # Empty space ahead: jump without sampling the landing point.
            tp = t
            fp = f
            have = False
            t += skip
            continue
        relaxed = distance_step and om > 1.0
        if t >= t1:
            break
        tn = min(t + step, t1)
        fn = _trilinear(oi0 + tn * di0, oi1 + tn * di1, oi2 + tn * di2, bidx, blo, keys, vals,
                        t1k, t1v, t2k, t2v, t3k, t3v, bg) - iso
        n += 1
        if relaxed and tn - t > radius + abs(fn) * step_scale:
            # The over-relaxed step left a gap between the two distance spheres, where
            # a thin part could hide: undo it and take plain steps from here on (a
            # failed relaxation costs a sample, so retrying it would not pay).
            om = 1.0
            continue
        if (f < 0.0) != (fn < 0.0) or fn == 0.0:
            hit = True
            ta = t
            fa = f
            tb = tn
            fb = fn
            break
        t = tn
        f = fn
    if not hit:
        return np.nan, n
    side = 0
    for _ in range(refine_iters):
        if fb == fa or tb - ta <= tol:
            break
        tc = (ta * fb - tb * fa) / (fb - fa)
        if not (tc > ta and tc < tb):
            tc = 0.5 * (ta + tb)
        fc = _trilinear(oi0 + tc * di0, oi1 + tc * di1, oi2 + tc * di2, bidx, blo, keys, vals,
                        t1k, t1v, t2k, t2v, t3k, t3v, bg) - iso
        n += 1
        if fc == 0.0:
            return tc, n
        if (fc < 0.0) == (fb < 0.0):
            tb = tc
            fb = fc
            if side == -1:
                fa *= 0.5
            side = -1
        else:
            ta = tc
            fa = fc
            if side == 1:
                fb *= 0.5
            side = 1
    if fb == fa:
        return 0.5 * (ta + tb), n
    tc = (ta * fb - tb * fa) / (fb - fa)
    return (tc if (tc >= ta and tc <= tb) else 0.5 * (ta + tb)), n


@njit(_nrt=False)
def _render_row(r, out, eye, fwd, right, up, perspective, tan_half, half_height, w, h, aspect,
                 inv, lo, hi, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
                 iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps, refine_iters, tol,
                 prox, plo, cell, est, sigma, sign, color, light_dirs, light_cols, ka, kd, ks, shininess):
    """Row ``r`` of :func:`render_surface`, written into ``out[r]``.

    One call per row: called per pixel from the parallel loop, which counts
    references, every call increfs and decrefs each array argument (two dozen
    atomic operations a pixel).
    """
    y = 1.0 - 2.0 * (r + 0.5) / h
    for c in range(w):
        x = (2.0 * (c + 0.5) / w - 1.0) * aspect
        if perspective:
            ox = eye[0]
            oy = eye[1]
            oz = eye[2]
            dx = fwd[0] + tan_half * (x * right[0] + y * up[0])
            dy = fwd[1] + tan_half * (x * right[1] + y * up[1])
            dz = fwd[2] + tan_half * (x * right[2] + y * up[2])
            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx /= dn
            dy /= dn
            dz /= dn
        else:
            ox = eye[0] + half_height * (x * right[0] + y * up[0])
            oy = eye[1] + half_height * (x * right[1] + y * up[1])
            oz = eye[2] + half_height * (x * right[2] + y * up[2])
            dx = fwd[0]
            dy = fwd[1]
            dz = fwd[2]
        t, _ = _trace_ray(ox, oy, oz, dx, dy, dz, inv, lo, hi, bidx, blo, keys, vals,
                          t1k, t1v, t2k, t2v, t3k, t3v, bg, iso, distance_step, step_scale, relax, min_step,
                          fixed_step, max_steps, refine_iters, tol, prox, plo, cell)
        if not (t == t):
            continue
        ux, uy, uz = _to_index(inv, ox + t * dx, oy + t * dy, oz + t * dz)
        gx, gy, gz = _gradient(ux, uy, uz, est, sigma, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
        # World gradient by the chain rule: g_world = A^-T g_index (inv holds A^-1).
        wx = sign * (gx * inv[0, 0] + gy * inv[1, 0] + gz * inv[2, 0])
        wy = sign * (gx * inv[0, 1] + gy * inv[1, 1] + gz * inv[2, 1])
        wz = sign * (gx * inv[0, 2] + gy * inv[1, 2] + gz * inv[2, 2])
        gn = math.sqrt(wx * wx + wy * wy + wz * wz)
        if gn > 0.0:
            wx /= gn
            wy /= gn
            wz /= gn
        else:
            # A vanished gradient (a flat spot of a density) shades as ambient only.
            wx = 0.0
            wy = 0.0
            wz = 0.0
        cr, cg, cb = _phong(wx, wy, wz, -dx, -dy, -dz, color[0], color[1], color[2], light_dirs, light_cols,
                            ka, kd, ks, shininess, 1.0)
        out[r, c, 0] = cr
        out[r, c, 1] = cg
        out[r, c, 2] = cb
        out[r, c, 3] = 1.0


@njit(parallel=True)
def render_surface(eye, fwd, right, up, perspective, tan_half, half_height, w, h, rows,
                   inv, lo, hi, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
                   iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps, refine_iters, tol,
                   prox, plo, cell, est, sigma, sign, color, light_dirs, light_cols, ka, kd, ks, shininess):
    """A whole surface image: per pixel the camera ray (as
    :meth:`distmap.render.camera.Camera.rays`), :func:`_trace_ray`, the normal by
    estimator ``est`` mapped to world space (times ``sign``) and Blinn-Phong shading.

    ``rows`` is the order in which image rows are dealt to the threads.

    Returns
    -------
    (h, w, 4) float64 RGB and coverage (1 on hits, 0 on misses).
    """
    out = np.zeros((h, w, 4), dtype=np.float64)
    aspect = w / h
    for q in prange(h):
        _render_row(rows[q], out, eye, fwd, right, up, perspective, tan_half, half_height, w, h, aspect,
                    inv, lo, hi, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
                    iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps, refine_iters, tol,
                    prox, plo, cell, est, sigma, sign, color, light_dirs, light_cols, ka, kd, ks, shininess)
    return out


# -- volume mode: the patent's ray caster -----------------------------------------------
@njit(_nrt=False)
def _classify(v, lut_lo, lut_scale, color_lut, opacity_lut):
    """Colour and opacity of one value through the lookup tables (linear between entries)."""
    nl = opacity_lut.shape[0]
    u = (v - lut_lo) * lut_scale * (nl - 1)
    if not (u > 0.0):
        u = 0.0
    if u > nl - 1:
        u = nl - 1.0
    i = min(int(u), nl - 2)
    w = u - i
    r = color_lut[i, 0] * (1.0 - w) + color_lut[i + 1, 0] * w
    g = color_lut[i, 1] * (1.0 - w) + color_lut[i + 1, 1] * w
    b = color_lut[i, 2] * (1.0 - w) + color_lut[i + 1, 2] * w
    a = opacity_lut[i] * (1.0 - w) + opacity_lut[i + 1] * w
    return r, g, b, a


@njit(_nrt=False)
def _classified_sample(x, y, z, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg,
                       lut_lo, lut_scale, color_lut, opacity_lut):
    """The patent's pre-classified sample: classify the 8 neighbours through the tables,
    then interpolate colour and opacity trilinearly (``VisGetSampleColor`` and
    ``VisGetSampleTransp``, with the weights the listing meant: its ``temp1`` is
    ``ddx*ddz`` where ``ddx*dy`` is needed)."""
    fx = math.floor(x)
    fy = math.floor(y)
    fz = math.floor(z)
    i0 = np.int64(fx)
    j0 = np.int64(fy)
    k0 = np.int64(fz)
    tx = x - fx
    ty = y - fy
    tz = z - fz
    r = 0.0
    g = 0.0
    b = 0.0
    a = 0.0
    for di in range(2):
        wx = tx if di == 1 else 1.0 - tx
        for dj in range(2):
            wy = ty if dj == 1 else 1.0 - ty
            for dk in range(2):
                wz = tz if dk == 1 else 1.0 - tz
                w = wx * wy * wz
                v = _value_t(i0 + di, j0 + dj, k0 + dk, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
                cr, cg, cb, ca = _classify(v, lut_lo, lut_scale, color_lut, opacity_lut)
                r += w * cr
                g += w * cg
                b += w * cb
                a += w * ca
    return r, g, b, a


@njit(parallel=True)
def composite_volume(origins, dirs, t_near, t_far,
                     dinv, dbidx, dblo, dkeys, dvals, d1k, d1v, d2k, d2v, d3k, d3v, dbg,
                     sinv, sbidx, sblo, skeys, svals, s1k, s1v, s2k, s2v, s3k, s3v, sbg, has_distance,
                     lut_lo, lut_scale, color_lut, opacity_lut, preclassify, step, step_voxels, max_opacity,
                     est, sigma, light_dirs, light_cols, ka, kd, ks, shininess,
                     surface_width, interior_only, prox, plo, cell):
    """Front-to-back emission-absorption compositing along each ray (the patent's
    ``VisProject``, with its bugs fixed).

    At each sample the density channel gives colour and opacity through the lookup
    tables, either classifying the 8 neighbours and interpolating (``preclassify``, as
    the listing does) or interpolating the density and classifying it (post-
    classification, which keeps a steep table from printing the voxel grid); opacity is corrected for the step length (opacity per voxel length in the
    table); the distance channel, where present, decides which samples are inside the
    object (``interior_only``), gives the shading normal by the chosen estimator and the
    normal's magnitude ``max(0, 1 - |d| / surface_width)`` (the patent: large at the
    surface, small away from it). Without a distance channel the normal is minus the
    density gradient with magnitude 1. Samples are shaded only where the normal faces
    the eye, as in the listing. Compositing is ``C += T * a * c``, ``T *= 1 - a``, and
    stops once the opacity ``1 - T`` reaches ``max_opacity``; the listing instead adds
    the sample transparency to the accumulated transparency and weights colours by it.

    Returns
    -------
    (M, 4) float64 premultiplied RGB and opacity.
    """
    m = origins.shape[0]
    out = np.zeros((m, 4), dtype=np.float64)
    for p in prange(m):
        r, g, b, a = _composite_ray(
            origins[p, 0], origins[p, 1], origins[p, 2], dirs[p, 0], dirs[p, 1], dirs[p, 2], t_near[p], t_far[p],
            dinv, dbidx, dblo, dkeys, dvals, d1k, d1v, d2k, d2v, d3k, d3v, dbg,
            sinv, sbidx, sblo, skeys, svals, s1k, s1v, s2k, s2v, s3k, s3v, sbg, has_distance,
            lut_lo, lut_scale, color_lut, opacity_lut, preclassify, step, step_voxels, max_opacity,
            est, sigma, light_dirs, light_cols, ka, kd, ks, shininess,
            surface_width, interior_only, prox, plo, cell)
        out[p, 0] = r
        out[p, 1] = g
        out[p, 2] = b
        out[p, 3] = a
    return out


@njit(_nrt=False)
def _composite_ray(ox, oy, oz, dx, dy, dz, t0, t1,
                   dinv, dbidx, dblo, dkeys, dvals, d1k, d1v, d2k, d2v, d3k, d3v, dbg,
                   sinv, sbidx, sblo, skeys, svals, s1k, s1v, s2k, s2v, s3k, s3v, sbg, has_distance,
                   lut_lo, lut_scale, color_lut, opacity_lut, preclassify, step, step_voxels, max_opacity,
                   est, sigma, light_dirs, light_cols, ka, kd, ks, shininess,
                   surface_width, interior_only, prox, plo, cell):
    """One ray of :func:`composite_volume`: premultiplied ``(r, g, b, opacity)``."""
    if not (t1 > t0):
        return 0.0, 0.0, 0.0, 0.0
    nl = light_dirs.shape[0]
    vx = -dx
    vy = -dy
    vz = -dz
    dl = math.sqrt((dinv[0, 0] * dx + dinv[0, 1] * dy + dinv[0, 2] * dz) ** 2
                   + (dinv[1, 0] * dx + dinv[1, 1] * dy + dinv[1, 2] * dz) ** 2
                   + (dinv[2, 0] * dx + dinv[2, 1] * dy + dinv[2, 2] * dz) ** 2)
    trans = 1.0
    cr = 0.0
    cg = 0.0
    cb = 0.0
    t = t0
    prev = np.inf
    while t <= t1 and 1.0 - trans < max_opacity:
        px = ox + t * dx
        py = oy + t * dy
        pz = oz + t * dz
        ux, uy, uz = _to_index(dinv, px, py, pz)
        skip = _skip(ux, uy, uz, dinv[0, 0] * dx + dinv[0, 1] * dy + dinv[0, 2] * dz,
                     dinv[1, 0] * dx + dinv[1, 1] * dy + dinv[1, 2] * dz,
                     dinv[2, 0] * dx + dinv[2, 1] * dy + dinv[2, 2] * dz, dl, prox, plo, cell)
        if skip >= step:
            t += step * math.floor(skip / step)
            continue
        dist = 0.0
        sx = 0.0
        sy = 0.0
        sz = 0.0
        if has_distance:
            sx, sy, sz = _to_index(sinv, px, py, pz)
            dist = _trilinear(sx, sy, sz, sbidx, sblo, skeys, svals, s1k, s1v, s2k, s2v, s3k, s3v, sbg)
            if interior_only:
                if dist > 0.0:
                    prev = dist
                    t += step
                    continue
                if prev > 0.0 and prev < np.inf:
                    # Just entered: re-anchor the samples at the crossing, so the
                    # depth of every sample below the surface is the same on every
                    # ray (no wood-grain rings from the sample phase).
                    t -= step * (-dist) / (prev - dist)
                    px = ox + t * dx
                    py = oy + t * dy
                    pz = oz + t * dz
                    ux, uy, uz = _to_index(dinv, px, py, pz)
                    sx, sy, sz = _to_index(sinv, px, py, pz)
                    dist = _trilinear(sx, sy, sz, sbidx, sblo, skeys, svals, s1k, s1v, s2k, s2v, s3k, s3v, sbg)
                # Inside now, whatever the rounding of the re-anchored sample says.
                prev = min(dist, 0.0)
        if preclassify:
            r, g, b, a = _classified_sample(ux, uy, uz, dbidx, dblo, dkeys, dvals, d1k, d1v, d2k, d2v, d3k, d3v, dbg,
                                            lut_lo, lut_scale, color_lut, opacity_lut)
        else:
            rho = _trilinear(ux, uy, uz, dbidx, dblo, dkeys, dvals, d1k, d1v, d2k, d2v, d3k, d3v, dbg)
            r, g, b, a = _classify(rho, lut_lo, lut_scale, color_lut, opacity_lut)
        if a <= 0.0:
            t += step
            continue
        if a >= 1.0:
            a = 1.0
        else:
            a = 1.0 - (1.0 - a) ** step_voxels
        if nl > 0:
            mag = 1.0
            if has_distance:
                gx, gy, gz = _gradient(sx, sy, sz, est, sigma, sbidx, sblo, skeys, svals,
                                       s1k, s1v, s2k, s2v, s3k, s3v, sbg)
                wx = gx * sinv[0, 0] + gy * sinv[1, 0] + gz * sinv[2, 0]
                wy = gx * sinv[0, 1] + gy * sinv[1, 1] + gz * sinv[2, 1]
                wz = gx * sinv[0, 2] + gy * sinv[1, 2] + gz * sinv[2, 2]
                mag = max(0.0, 1.0 - abs(dist) / surface_width)
            else:
                gx, gy, gz = _gradient(ux, uy, uz, est, sigma, dbidx, dblo, dkeys, dvals,
                                       d1k, d1v, d2k, d2v, d3k, d3v, dbg)
                wx = -(gx * dinv[0, 0] + gy * dinv[1, 0] + gz * dinv[2, 0])
                wy = -(gx * dinv[0, 1] + gy * dinv[1, 1] + gz * dinv[2, 1])
                wz = -(gx * dinv[0, 2] + gy * dinv[1, 2] + gz * dinv[2, 2])
            gn = math.sqrt(wx * wx + wy * wy + wz * wz)
            sr = ka * r
            sg = ka * g
            sb = ka * b
            if gn > 0.0 and mag > 0.0:
                nx = wx / gn
                ny = wy / gn
                nz = wz / gn
                if nx * vx + ny * vy + nz * vz >= 0.0:
                    sr, sg, sb = _phong(nx, ny, nz, vx, vy, vz, r, g, b, light_dirs, light_cols,
                                        ka, kd, ks, shininess, mag)
            r = sr
            g = sg
            b = sb
        cr += trans * a * r
        cg += trans * a * g
        cb += trans * a * b
        trans *= 1.0 - a
        t += step
    return cr, cg, cb, 1.0 - trans
