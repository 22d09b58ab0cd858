"""Tricubic B-spline kernels: evaluation and the interpolating prefilter.

The density is reconstructed by a tricubic B-spline (Unser, "Splines: a perfect fit
for signal and image processing", IEEE Signal Processing Magazine 16(6), 1999):
:func:`bspline_prefilter3` (recursive) and :func:`bspline_prefilter3_fir` (truncated
direct filter) compute the coefficients, :func:`bspline_value_grad` and
:func:`bspline_hessian` evaluate the spline. Loops are compiled C++
(:mod:`distmap.converters._kernels._grid_native`).
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _grid_native as _native

__all__ = ["FIR_TAPS", "bspline_value_grad", "bspline_hessian", "bspline_prefilter3", "bspline_prefilter3_fir"]


def bspline_value_grad(coef, u0, u1, u2):
    """Value and index-space gradient of the tricubic B-spline with coefficients ``coef``.

    Parameters
    ----------
    coef : (X, Y, Z) float32 or float64
        B-spline coefficients; indices outside the array are clamped to its edge.
    u0, u1, u2 : float
        Continuous index position (voxel centres at integers).

    Returns
    -------
    (f, g0, g1, g2) : floats
    """
    return _native.bspline_value_grad(coef, u0, u1, u2)


def bspline_hessian(coef, u0, u1, u2):
    """(3, 3) index-space Hessian of the tricubic B-spline at ``u``."""
    return _native.bspline_hessian(coef, u0, u1, u2)


_POLE = np.sqrt(3.0) - 2.0


def bspline_prefilter3(a, horizon=16):
    """Cubic B-spline interpolation coefficients of a 3-D array (float32 copy).

    Parameters
    ----------
    a : (X, Y, Z) float array
    horizon : int
        Terms of the causal start sum (|z|^16 = 7e-10).

    Returns
    -------
    (X, Y, Z) float32, such that the tricubic B-spline through them interpolates ``a``.
    """
    c = np.array(a, dtype=np.float32, order="C", copy=True)
    for axis in range(3):
        _native.spline_axis(c, axis, int(horizon))
    return c


#: Half-length of the truncated cubic B-spline prefilter (:func:`bspline_prefilter3_fir`):
#: the weights beyond it sum to ``2 sqrt(3) |z|^13 / (1 - |z|) = 1.8e-7`` of the data.
FIR_TAPS = 12


def bspline_prefilter3_fir(a, taps=FIR_TAPS):
    """Cubic B-spline interpolation coefficients by the truncated direct filter.

    The inverse of the cubic B-spline's sampled kernel ``(1, 4, 1) / 6`` has the
    impulse response ``sqrt(3) z^|k|``, ``z = sqrt(3) - 2`` (Unser, Aldroubi &
    Eden, IEEE Trans. Signal Process. 41(2), 1993); it is applied here as a
    finite filter of ``2 taps + 1`` weights per axis with mirror boundaries at
    the array's ends. Unlike the recursive filter (:func:`bspline_prefilter3`),
    a coefficient depends only on the data within ``taps`` samples per axis, so
    any two regions holding that neighbourhood give it bit for bit: slabs and
    split boxes of one conversion agree exactly.

    Parameters
    ----------
    a : (X, Y, Z) float array
    taps : int
        Half-length (default :data:`FIR_TAPS`).

    Returns
    -------
    (X, Y, Z) float32
    """
    k = np.arange(-int(taps), int(taps) + 1)
    w = np.sqrt(3.0) * _POLE ** np.abs(k).astype(np.float64)
    cur = np.ascontiguousarray(a, dtype=np.float32)
    spare = np.empty_like(cur)
    for axis in range(3):
        if cur.shape[axis] == 1:
            continue
        _native.fir_axis(cur, w, axis, spare)
        if cur is a or np.shares_memory(cur, a):
            cur, spare = spare, np.empty_like(spare)
        else:
            cur, spare = spare, cur
    return cur if not np.shares_memory(cur, a) else cur.copy()
