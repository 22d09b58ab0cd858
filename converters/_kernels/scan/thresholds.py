"""Iso-value kernels: Otsu's threshold from a histogram, and which blocks straddle an iso-value."""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _grid_native as _native

__all__ = ["otsu_threshold_hist", "block_sign_flags"]


def otsu_threshold_hist(counts, centers):
    """Otsu's threshold from a histogram (N. Otsu, "A threshold selection method from
    gray-level histograms", IEEE Trans. SMC 9(1), 1979): the bin boundary that
    maximises the between-class variance.

    Parameters
    ----------
    counts : (B,) float64
    centers : (B,) float64 bin centres

    Returns
    -------
    float : the centre of the last bin of the lower class (as scikit-image).
    """
    return _native.otsu_threshold_hist(counts, centers)


# Kinds the compiled block_sign_flags reads in place (any strides, negative ones too;
# native byte order).
_FLAG_DTYPES = frozenset(np.dtype(t) for t in (np.bool_, np.int8, np.uint8, np.int16, np.uint16, np.int32,
                                                np.uint32, np.int64, np.uint64, np.float32, np.float64))


def block_sign_flags(data, iso):
    """Which 8^3 blocks of ``data`` hold a value above ``iso`` and which one at or below it.

    Parameters
    ----------
    data : (X, Y, Z) numeric array, any layout
    iso : float

    Returns
    -------
    above, below : (ceil(X/8), ceil(Y/8), ceil(Z/8)) bool
        A block holds at least one value ``> iso`` / ``<= iso``.
    """
    a = np.asarray(data)
    if a.dtype not in _FLAG_DTYPES:  # float16, byte-swapped data: compared as float64
        a = a.astype(np.float64)
    return _native.block_sign_flags(a, float(iso))
