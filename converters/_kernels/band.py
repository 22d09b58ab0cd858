"""Numba kernels for narrow-band assembly (shared by the converters)."""

from __future__ import annotations

from distmap._jit import njit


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
