"""Numba kernels for narrow-band assembly (shared by the converters)."""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange


@njit
def compact_rows(values, active, keep):
    """Move the rows with ``keep`` to the front of ``values`` and ``active``, in place.

    Parameters
    ----------
    values : (N, 512) float32 or float64
    active : (N, 512) bool
    keep : (N,) bool

    Returns
    -------
    int
        Number of kept rows; rows ``[0, count)`` hold them in their original order.
    """
    dst = 0
    for src in range(keep.shape[0]):
        if keep[src]:
            if dst != src:
                values[dst, :] = values[src, :]
                active[dst, :] = active[src, :]
            dst += 1
    return dst


@njit(parallel=True)
def signed_band(inside, dist, int_w, ext_w):
    """(N, 512) bool: voxels within the band width of their side (``int_w`` inside, ``ext_w`` out)."""
    n = dist.shape[0]
    active = np.empty((n, 512), np.bool_)
    for b in prange(n):
        for v in range(512):
            active[b, v] = dist[b, v] < (int_w if inside[b, v] else ext_w)
    return active


@njit(parallel=True)
def signed_values(inside, dist, active, h, background):
    """Level-set values and per-block counts of a signed band, in one pass.

    Returns
    -------
    values : (N, 512) float32
        ``-dist * h`` inside, ``dist * h`` outside where active; ``-/+ background`` elsewhere.
    keep : (N,) bool
        Blocks with an active voxel.
    n_inside : (N,) int64
        Inside voxels per block.
    """
    n = dist.shape[0]
    values = np.empty((n, 512), np.float32)
    keep = np.zeros(n, np.bool_)
    n_inside = np.zeros(n, np.int64)
    for b in prange(n):
        c = 0
        k = False
        for v in range(512):
            ins = inside[b, v]
            c += ins
            if active[b, v]:
                k = True
                d = dist[b, v]
                values[b, v] = np.float32(-d * h if ins else d * h)
            else:
                values[b, v] = np.float32(-background if ins else background)
        keep[b] = k
        n_inside[b] = c
    return values, keep, n_inside


@njit(parallel=True)
def kept_leaves(keep, values, active, uncertain, dist):
    """The rows of ``keep`` blocks, gathered in one parallel pass.

    Returns
    -------
    values : (K, 512) float32
    active : (K, 512) bool
    uncertain : (K, 512) bool
        ``uncertain & active & (dist > 0)``: on the surface no side is wrong.
    """
    n = keep.shape[0]
    ptr = np.zeros(n + 1, np.int64)
    for b in range(n):
        ptr[b + 1] = ptr[b] + (1 if keep[b] else 0)
    k = ptr[n]
    out_v = np.empty((k, 512), values.dtype)
    out_a = np.empty((k, 512), np.bool_)
    out_u = np.empty((k, 512), np.bool_)
    for b in prange(n):
        if not keep[b]:
            continue
        r = ptr[b]
        for v in range(512):
            a = active[b, v]
            out_v[r, v] = values[b, v]
            out_a[r, v] = a
            out_u[r, v] = uncertain[b, v] and a and dist[b, v] > 0.0
    return out_v, out_a, out_u
