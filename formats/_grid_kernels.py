"""Numba kernels behind :class:`distmap.formats.grid.Grid` queries.

Pure functions of contiguous arrays: sorted packed block keys, leaf value arrays
flattened to (N, 512) in OpenVDB's leaf order (offset ``x*64 + y*8 + z``), and
per-level tile tables. No Python objects, no I/O.
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange

KEY_BITS = 21
KEY_BIAS = 1 << (KEY_BITS - 1)
KEY_MASK = (1 << KEY_BITS) - 1


@njit
def pack_key(bx, by, bz):
    """Pack block coordinates (each within +-2**20) into one sortable int64."""
    return ((bx + KEY_BIAS) << (2 * KEY_BITS)) | ((by + KEY_BIAS) << KEY_BITS) | (bz + KEY_BIAS)


@njit
def _search(keys, key):
    """Index of ``key`` in sorted ``keys`` or -1."""
    lo = 0
    hi = keys.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    if lo < keys.shape[0] and keys[lo] == key:
        return lo
    return -1


@njit
def _value_ijk(i, j, k, keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background):
    n = _search(keys, pack_key(i >> 3, j >> 3, k >> 3))
    if n >= 0:
        return values[n, ((i & 7) << 6) | ((j & 7) << 3) | (k & 7)]
    if t1k.shape[0] > 0:
        t = _search(t1k, pack_key(i >> 3, j >> 3, k >> 3))
        if t >= 0:
            return t1v[t]
    if t2k.shape[0] > 0:
        t = _search(t2k, pack_key(i >> 7, j >> 7, k >> 7))
        if t >= 0:
            return t2v[t]
    if t3k.shape[0] > 0:
        t = _search(t3k, pack_key(i >> 12, j >> 12, k >> 12))
        if t >= 0:
            return t3v[t]
    return background


@njit(parallel=True)
def lookup_ijk(ijk, keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background):
    """Values at integer voxels.

    Parameters
    ----------
    ijk : (M, 3) int64
    keys : (N,) int64, sorted packed leaf keys
    values : (N, 512) float32 or float64
    t1k, t2k, t3k : (T,) int64 sorted packed tile keys at levels 1 (8^3), 2 (128^3), 3 (4096^3)
    t1v, t2v, t3v : (T,) float64 tile values
    background : float

    Returns
    -------
    (M,) float64
    """
    m = ijk.shape[0]
    out = np.empty(m, dtype=np.float64)
    for p in prange(m):
        out[p] = _value_ijk(ijk[p, 0], ijk[p, 1], ijk[p, 2], keys, values,
                            t1k, t1v, t2k, t2v, t3k, t3v, background)
    return out


@njit(parallel=True)
def active_ijk_mask(ijk, keys, active, t1k, t1a, t2k, t2a, t3k, t3a):
    """Active state at integer voxels; ``active`` is (N, 512) bool, ``t*a`` tile flags."""
    m = ijk.shape[0]
    out = np.zeros(m, dtype=np.bool_)
    for p in prange(m):
        i = ijk[p, 0]
        j = ijk[p, 1]
        k = ijk[p, 2]
        n = _search(keys, pack_key(i >> 3, j >> 3, k >> 3))
        if n >= 0:
            out[p] = active[n, ((i & 7) << 6) | ((j & 7) << 3) | (k & 7)]
            continue
        t = _search(t1k, pack_key(i >> 3, j >> 3, k >> 3)) if t1k.shape[0] > 0 else -1
        if t >= 0:
            out[p] = t1a[t]
            continue
        t = _search(t2k, pack_key(i >> 7, j >> 7, k >> 7)) if t2k.shape[0] > 0 else -1
        if t >= 0:
            out[p] = t2a[t]
            continue
        t = _search(t3k, pack_key(i >> 12, j >> 12, k >> 12)) if t3k.shape[0] > 0 else -1
        if t >= 0:
            out[p] = t3a[t]
    return out


@njit(parallel=True)
def trilinear(uvw, keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background):
    """Trilinear interpolation at continuous index coordinates.

    Parameters
    ----------
    uvw : (M, 3) float64 index-space points (voxel centres at integers)

    Returns
    -------
    (M,) float64
    """
    m = uvw.shape[0]
    out = np.empty(m, dtype=np.float64)
    for p in prange(m):
        x = uvw[p, 0]
        y = uvw[p, 1]
        z = uvw[p, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            out[p] = np.nan
            continue
        fx = np.floor(x)
        fy = np.floor(y)
        fz = np.floor(z)
        i0 = np.int64(fx)
        j0 = np.int64(fy)
        k0 = np.int64(fz)
        tx = x - fx
        ty = y - fy
        tz = z - fz
        acc = 0.0
        for di in range(2):
            wx = tx if di == 1 else 1.0 - tx
            for dj in range(2):
                wy = ty if dj == 1 else 1.0 - ty
                for dk in range(2):
                    wz = tz if dk == 1 else 1.0 - tz
                    w = wx * wy * wz
                    if w != 0.0:
                        acc += w * _value_ijk(i0 + di, j0 + dj, k0 + dk, keys, values,
                                              t1k, t1v, t2k, t2v, t3k, t3v, background)
        out[p] = acc
    return out
