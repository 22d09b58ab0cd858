"""Compiled kernels behind :class:`distmap.formats.grid.Grid` queries.

Pure functions of contiguous arrays: sorted packed block keys, leaf value arrays
flattened to (N, 512) in OpenVDB's leaf order (offset ``x*64 + y*8 + z``), and
per-level tile tables. No Python objects, no I/O. The C++ is ``formats/_cpp/grid.cpp``
(the key packing and search in ``_cpp/grid_search.h``, shared with the render and
mesh kernels), parallel over points with OpenMP, the GIL released.

Functions
---------
pack_key(bx, by, bz)
    Pack block coordinates (each within +-2**20) into one sortable int64.
lookup_ijk(ijk, keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background)
    Values at (M, 3) int64 voxels; ``keys`` (N,) int64 sorted packed leaf keys,
    ``values`` (N, 512) float32 or float64, ``t1k, t2k, t3k`` sorted packed tile keys
    at levels 1 (8^3), 2 (128^3), 3 (4096^3) with float64 values ``t*v``; (M,) float64.
active_ijk_mask(ijk, keys, active, t1k, t1a, t2k, t2a, t3k, t3a)
    Active state at integer voxels; ``active`` (N, 512) bool, ``t*a`` tile flags; (M,) bool.
trilinear(uvw, keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background)
    Trilinear interpolation at (M, 3) float64 index points (voxel centres at
    integers); (M,) float64, NaN where a point is not finite.
"""

from __future__ import annotations

from distmap.formats._native import (
    KEY_BIAS,
    KEY_BITS,
    KEY_MASK,
    active_ijk_mask,
    lookup_ijk,
    pack_key,
    trilinear,
)

__all__ = ["KEY_BIAS", "KEY_BITS", "KEY_MASK", "active_ijk_mask", "lookup_ijk", "pack_key", "trilinear"]

