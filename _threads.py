"""Threads for the compiled kernels: one setting, read once, shared by every module.

The count comes from the ``DISTMAP_THREADS`` environment variable (default: every core
this process may use) or from :func:`set_num_threads`. Kernel modules are C++ with OpenMP
loops, all linked to the same OpenMP runtime, so the count set here holds for all of them.
Idle OpenMP threads sleep between parallel loops (``OMP_WAIT_POLICY=PASSIVE``, set in
``distmap/__init__.py`` before any kernel module loads the runtime): the serial numpy
between kernels, batch workers sharing the cores and other processes keep their CPU.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, TypeVar

from distmap import _omp
from distmap.errors import InvalidInputError

__all__ = ["default_num_threads", "get_num_threads", "set_num_threads", "thread_map"]

T = TypeVar("T")
R = TypeVar("R")


def default_num_threads() -> int:
    """``DISTMAP_THREADS`` if set, else the cores this process may run on."""
    raw = os.environ.get("DISTMAP_THREADS", "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            raise InvalidInputError(f"DISTMAP_THREADS must be a positive integer, got {raw!r}") from None
        if n < 1:
            raise InvalidInputError(f"DISTMAP_THREADS must be a positive integer, got {raw!r}")
        return n
    return len(os.sched_getaffinity(0))


def set_num_threads(n: int) -> None:
    """Threads for the kernels' parallel loops started from the calling thread."""
    if int(n) < 1:
        raise InvalidInputError(f"thread count must be at least 1, got {n}")
    _omp.set_num_threads(int(n))


def get_num_threads() -> int:
    """Threads the calling thread's next parallel kernel loop uses."""
    return int(_omp.get_num_threads())


def thread_map(fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """``[fn(x) for x in items]`` with the items spread over the kernel threads.

    Each item runs on one thread with single-threaded kernels. For several small jobs that
    beats running them one after the other with parallel kernels: waking the sleeping
    OpenMP threads costs tens of microseconds a loop, and a mesh conversion launches some
    fifty, so small meshes hardly use the second core. Results come back in the items'
    order; the first exception is raised.
    """
    items = list(items)
    n = min(get_num_threads(), len(items))
    if n < 2:
        return [fn(x) for x in items]
    # Plain threads, not concurrent.futures: that package and the logging it imports cost
    # a command such as ``distmap render`` (which deflates its PNG here) a few percent of
    # its start-up, and a pool adds nothing for one batch of jobs.
    import threading

    results: list = [None] * len(items)
    errors: list[BaseException | None] = [None] * len(items)
    todo = iter(range(len(items)))  # shared: next() on it is atomic under the GIL

    def work() -> None:
        _omp.set_num_threads(1)
        for i in todo:
            try:
                results[i] = fn(items[i])
            except BaseException as exc:  # noqa: BLE001 - re-raised below, in the items' order
                errors[i] = exc

    threads = [threading.Thread(target=work, name=f"distmap-thread_map-{k}") for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    first = next((e for e in errors if e is not None), None)
    if first is not None:
        raise first
    return results

set_num_threads(default_num_threads())
