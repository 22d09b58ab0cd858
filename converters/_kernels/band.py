"""Narrow-band assembly kernels (shared by the converters): thin wrappers of
``_cpp_mesh/band.cpp`` (module ``_mesh_native``)."""

from __future__ import annotations

from contextlib import contextmanager

from distmap.converters._kernels import _mesh_native as _native


@contextmanager
def freed_memory_kept():
    """Keep freed memory in the process for reuse while the block runs (glibc).

    A conversion allocates and frees arrays over every band voxel in turn; glibc
    would map each large one afresh and unmap it when freed, paying its page faults
    and zeroing again. Inside the block large allocations come from the heap and
    freed memory stays there; when the last such block running in the process ends,
    free memory is returned to the system (``malloc_trim``), so a batch worker
    keeps only its results between jobs. Values are never affected; elsewhere than
    glibc it does nothing.
    """
    _native.hold_freed_memory()
    try:
        yield
    finally:
        _native.release_freed_memory()


def keep_freed_memory() -> None:
    """Keep freed memory in the process for reuse from now until it exits (glibc).

    As :func:`freed_memory_kept` holds it inside a conversion, with no end: for a
    process that converts and then exits (the ``distmap convert`` command), where
    giving the memory back after the conversion (``malloc_trim``, 40-50 ms after a
    512-voxel mesh) only makes the file's writing fault its pages in again. A
    long-lived process (a batch worker) leaves it alone.
    """
    _native.hold_freed_memory()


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
    return _native.compact_rows(values, active, keep)


def signed_band(inside, dist, int_w, ext_w):
    """(N, 512) bool: voxels within the band width of their side (``int_w`` inside, ``ext_w`` out)."""
    return _native.signed_band(inside, dist, int_w, ext_w)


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
    return _native.signed_values(inside, dist, active, h, background)


def kept_leaves(keep, values, active, uncertain, dist):
    """The rows of ``keep`` blocks, gathered in one parallel pass.

    Returns
    -------
    values : (K, 512) float32
    active : (K, 512) bool
    uncertain : (K, 512) bool
        ``uncertain & active & (dist > 0)``: on the surface no side is wrong.
    """
    return _native.kept_leaves(keep, values, active, uncertain, dist)


def band_leaves(inside, dist, uncertain, int_w, ext_w, h, background):
    """The leaves of a signed band: :func:`signed_band`, :func:`signed_values` and
    :func:`kept_leaves` in one kernel, without the values and masks of the dropped blocks.

    Parameters
    ----------
    inside, uncertain : (N, 512) bool
    dist : (N, 512) float64
        Unsigned distances, voxels.
    int_w, ext_w : float
        Band widths inside and outside, voxels.
    h, background : float
        Voxel size and background value, world units.

    Returns
    -------
    keep : (N,) bool
        Blocks with an active voxel.
    n_inside : (N,) int64
        Inside voxels per block.
    values : (K, 512) float32
        Of the kept blocks: ``-dist * h`` inside, ``dist * h`` outside where active,
        ``-/+ background`` elsewhere.
    active : (K, 512) bool
    uncertain : (K, 512) bool
        ``uncertain & active & (dist > 0)``.
    """
    return _native.band_leaves(inside, dist, uncertain, float(int_w), float(ext_w), float(h), float(background))
