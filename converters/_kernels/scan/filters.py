"""Separable smoothing of a density volume before it is reconstructed (compiled C++ passes)."""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _grid_native as _native

__all__ = ["gaussian_filter3"]


def gaussian_filter3(a, sigma, truncate=4.0, overwrite_input=False):
    """Separable Gaussian of ``sigma`` voxels per axis, edges clamped, float32 out.

    The kernel is scipy.ndimage's: radius ``int(truncate * sigma + 0.5)``, weights
    ``exp(-x^2 / (2 sigma^2))`` normalised; an axis with sigma 0 is copied.

    Parameters
    ----------
    a : (X, Y, Z) float32, C-contiguous
    sigma : (3,) float
    truncate : float
    overwrite_input : bool
        Let the passes reuse ``a``'s memory (two volume-sized arrays live instead
        of three); its contents are then undefined.

    Returns
    -------
    (X, Y, Z) float32
    """
    cur = np.ascontiguousarray(a, dtype=np.float32)
    owned = bool(overwrite_input) or (cur is not a and not np.shares_memory(cur, a))
    spare = None
    for axis in range(3):
        s = float(sigma[axis])
        if s <= 0.0:
            continue
        r = int(truncate * s + 0.5)
        x = np.arange(-r, r + 1, dtype=np.float64)
        w = np.exp(-0.5 * (x / s) ** 2)
        w /= w.sum()
        if spare is None:
            spare = np.empty_like(cur)
        _native.correlate_axis(cur, w, axis, spare)
        cur, spare = spare, cur
        if not owned:
            spare, owned = None, True  # never write into the caller's array
    return cur if owned else cur.copy()
