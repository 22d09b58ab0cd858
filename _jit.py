"""The one module that imports numba.

Kernels use :func:`njit` (``cache=True, nogil=True``, never ``fastmath``: background
values and clamps rely on IEEE inf and NaN rules) and :func:`prange` for loops that
spread over the cores.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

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

__all__ = ["njit", "prange", "set_num_threads", "get_num_threads", "thread_map"]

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


@numba.njit(parallel=True, cache=True, nogil=True)
def _start_layer(n):
    s = 0
    for i in numba.prange(n):
        s += i
    return s


def _layer_is_thread_safe() -> bool:
    """Whether parallel kernels may run from several Python threads at once.

    OpenMP and TBB allow it; numba's own work queue aborts the process on a
    concurrent launch. The layer is only chosen at the first parallel kernel.
    """
    try:
        layer = numba.threading_layer()
    except ValueError:
        _start_layer(2)
        layer = numba.threading_layer()
    return layer in ("omp", "tbb")


def thread_map(fn, items) -> list:
    """``[fn(x) for x in items]`` with the items spread over numba's threads.

    Each item runs on one thread with single-threaded kernels (numba's thread
    count is per thread). For several small jobs that beats running them one
    after the other with parallel kernels: a parallel loop costs 40-130 us to
    wake the sleeping OpenMP threads (``OMP_WAIT_POLICY=PASSIVE``), and a mesh
    conversion launches some fifty, so small meshes hardly use the second core
    (``occt_Motor-c.brep`` at 64 voxels, five groups of bodies: 0.12 s one after
    the other, 0.065 s spread over two threads). Results come back in the
    items' order; the first exception is raised.
    """
    items = list(items)
    n = min(numba.get_num_threads(), len(items))
    if n < 2 or not _layer_is_thread_safe():
        return [fn(x) for x in items]

    def one(x):
        numba.set_num_threads(1)
        return fn(x)

    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(one, items))
