"""Kernels behind :mod:`distmap.converters.scan`, one module a job.

* :mod:`.bspline`: the tricubic B-spline (Unser 1999): prefilters and evaluation;
* :mod:`.filters`: separable Gaussian smoothing;
* :mod:`.reinit`: sub-voxel re-initialisation by closest points on the spline's
  iso-surface (Chopp 2001; Saye 2014);
* :mod:`.thresholds`: Otsu's threshold, blocks that straddle an iso-value.

The per-voxel loops are compiled C++ (``_cpp_grid/scan.cpp``, built at install time
into :mod:`distmap.converters._kernels._grid_native`), parallel with OpenMP and the GIL
released; these modules keep the drivers that allocate and sequence them, and the
kernels' Python signatures. Pure functions of contiguous arrays and scalars; no I/O,
no logging.
"""

from __future__ import annotations

from distmap.converters._kernels.scan.bspline import (
    FIR_TAPS,
    bspline_hessian,
    bspline_prefilter3,
    bspline_prefilter3_fir,
    bspline_value_grad,
)
from distmap.converters._kernels.scan.filters import gaussian_filter3
from distmap.converters._kernels.scan.reinit import (
    project_point,
    project_point_newton,
    reinit_from_signs,
    reinit_slab,
    slab_signs,
)
from distmap.converters._kernels.scan.thresholds import block_sign_flags, otsu_threshold_hist

__all__ = [
    "FIR_TAPS",
    "bspline_value_grad",
    "bspline_hessian",
    "bspline_prefilter3",
    "bspline_prefilter3_fir",
    "gaussian_filter3",
    "project_point",
    "project_point_newton",
    "reinit_slab",
    "slab_signs",
    "reinit_from_signs",
    "otsu_threshold_hist",
    "block_sign_flags",
]
