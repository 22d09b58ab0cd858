"""The one module that imports numba.

Kernels use :func:`njit` (``cache=True, nogil=True``, never ``fastmath``: background
values and clamps rely on IEEE inf and NaN rules) and :func:`prange` for loops that
spread over the cores.
"""

from __future__ import annotations

import os

# Prefer OpenMP, then numba's own work queue, and TBB last: numba's TBB layer loads
# the system's older libtbb, after which libraries that bundle a newer TBB (the
# adobe-lagrange wheel's OpenVDB) fail to import with an undefined symbol.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")
# Idle OpenMP threads sleep instead of spinning between parallel loops: the serial
# numpy between kernels, batch workers sharing the cores and other processes then keep
# their CPU. Measured on the 2-core machine under load: a sphere 100 voxels across,
# 0.39 s -> 0.17 s wall. Must be set before the OpenMP runtime starts.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba  # noqa: E402

__all__ = ["njit", "prange", "set_num_threads", "get_num_threads"]

prange = numba.prange
set_num_threads = numba.set_num_threads
get_num_threads = numba.get_num_threads


def njit(*args, parallel: bool = False, **kwargs):
    """``numba.njit`` with the house defaults (cached, GIL released, no fastmath)."""
    kwargs.setdefault("cache", True)
    kwargs.setdefault("nogil", True)
    kwargs["fastmath"] = False
    if parallel:
        kwargs["parallel"] = True
    if args and callable(args[0]) and len(args) == 1:
        return numba.njit(**kwargs)(args[0])
    return numba.njit(*args, **kwargs)
