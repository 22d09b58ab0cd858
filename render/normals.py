"""Surface-normal estimators on sampled fields.

On a distance map the gradient of the distance points along the surface normal and
varies slowly, so simple differences of trilinear samples are accurate (the patent,
EP 0 915 434, Fig. 7(f)); on a binary or density field the same differences see
staircases (Fig. 7(e)), which is why the prior art smooths first. Every estimator
here works on any :class:`~distmap.formats.grid.Grid`, so both can be compared on
the same field. Gradients are taken in index space and mapped to world space by the
chain rule, so anisotropic and tilted voxels are handled.

The kernels are in :mod:`distmap.render._kernels`; this module checks inputs.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, block_keys
from distmap.render import _kernels as _k

__all__ = [
    "Estimator",
    "estimator_code",
    "grid_arrays",
    "block_table",
    "field_sign",
    "estimate_gradient",
    "estimate_normals",
]


class Estimator(StrEnum):
    """Gradient estimators, each tied to its source."""

    #: Central differences of trilinear samples one voxel either side (the patent's
    #: ``VisGetSampleGrad``; Hoehne and Bernstein, "Shading 3D-images from CT using
    #: gray-level gradients", IEEE TMI 5 (1986)). Second order.
    CD2 = "cd2"
    #: Fourth-order central differences of trilinear samples, ``(8 (f1 - f-1) - (f2 - f-2)) / 12``
    #: (Fornberg, "Generation of finite difference formulas on arbitrarily spaced grids",
    #: Math. Comp. 51 (1988)).
    CD4 = "cd4"
    #: Analytic derivative of the approximating cubic B-spline through the 4x4x4
    #: neighbourhood (Moeller, Mueller, Kurzion, Machiraju and Yagel, "Design of accurate
    #: and smooth filters for function and derivative reconstruction", IEEE VolVis 1998).
    BSPLINE = "bspline"
    #: 3x3x3 Sobel operator, derivative [-1 0 1]/2 with [1 2 1]/4 smoothing on the other
    #: axes (Zucker and Hummel, "A three-dimensional edge operator", IEEE PAMI 3 (1981)).
    SOBEL = "sobel"
    #: Derivative of the Gaussian-filtered field, sigma in voxels: the pre-filtering of
    #: Wang and Kaufman, "Volume sampled voxelization of geometric primitives", IEEE
    #: Visualization 1993, applied at reconstruction time.
    GAUSSIAN = "gaussian"


_CODES = {
    Estimator.CD2: _k.EST_CD2,
    Estimator.CD4: _k.EST_CD4,
    Estimator.BSPLINE: _k.EST_BSPLINE,
    Estimator.SOBEL: _k.EST_SOBEL,
    Estimator.GAUSSIAN: _k.EST_GAUSSIAN,
}


def estimator_code(estimator) -> int:
    """Kernel code of an estimator name (raises listing the valid names)."""
    return _CODES[coerce_choice(Estimator, estimator, "estimator")]


def _check_sigma(sigma) -> float:
    try:
        s = float(sigma)
    except (TypeError, ValueError):
        raise InvalidInputError(f"sigma must be a positive number of voxels, got {sigma!r}") from None
    if not (np.isfinite(s) and 0.0 < s <= 8.0):
        raise InvalidInputError(f"sigma must be in (0, 8] voxels, got {sigma!r}")
    return s


#: Largest dense block table :func:`grid_arrays` builds (entries, 4 bytes each).
MAX_BLOCK_TABLE = 1 << 23

_EMPTY_TABLE = np.zeros((0, 0, 0), dtype=np.int32)


def block_table(grid: Grid, *, limit: int = MAX_BLOCK_TABLE) -> tuple[np.ndarray, np.ndarray]:
    """Dense (X, Y, Z) int32 table of block codes over the bounding box of the leaves
    and level-1 tiles, and its minimum block coordinate (3,) int64.

    A code is the leaf index (>= 0), ``-2 - t`` for the level-1 tile ``t`` (in the
    grid's key order) or -1 for neither. It turns each lookup into one load, as
    OpenVDB's value accessors amortise tree descents. Returns an empty table (lookups
    fall back to binary search) when the box would hold more than ``limit`` blocks.
    """
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
    b_leaf = grid.leaf_origins.astype(np.int64) >> 3
    t1 = grid.tile_origins[grid.tile_levels == 1].astype(np.int64) >> 3
    if t1.size:
        order = np.argsort(block_keys(t1), kind="stable")
        t1 = t1[order]
        if not np.array_equal(block_keys(t1), grid.tile_keys(1)):
            # The codes would not index the kernels' tile values: search instead.
            return _EMPTY_TABLE, np.zeros(3, np.int64)
    allb = np.concatenate([b_leaf, t1])
    if not len(allb):
        return _EMPTY_TABLE, np.zeros(3, np.int64)
    lo = allb.min(0)
    ext = allb.max(0) - lo + 1
    if int(np.prod(ext)) > limit:
        return _EMPTY_TABLE, np.zeros(3, np.int64)
    table = np.full(tuple(int(e) for e in ext), -1, dtype=np.int32)
    c = b_leaf - lo
    table[c[:, 0], c[:, 1], c[:, 2]] = np.arange(len(b_leaf), dtype=np.int32)
    c = t1 - lo
    table[c[:, 0], c[:, 1], c[:, 2]] = -2 - np.arange(len(t1), dtype=np.int32)
    return table, lo


def grid_arrays(grid: Grid, *, table: bool = False) -> tuple:
    """The arrays the kernels look values up in.

    Parameters
    ----------
    grid : Grid
    table : bool
        Also build the dense block table (:func:`block_table`); worth it when many
        lookups follow (rendering), not for a few thousand points.

    Returns
    -------
    tuple
        ``(table, table_lo, keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background)``:
        the block table (empty unless asked for), sorted packed leaf keys (N,) int64,
        leaf values (N, 512), per-level tile keys and values, the background as float.
    """
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
    bidx, blo = block_table(grid) if table else (_EMPTY_TABLE, np.zeros(3, np.int64))
    return (bidx, blo, *grid.search_tables(), float(grid.background))


def _points(xyz) -> np.ndarray:
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"xyz must be (M, 3) world points, got shape {p.shape}")
    return np.ascontiguousarray(p)


def estimate_gradient(grid: Grid, xyz, *, estimator: Estimator | str = Estimator.CD2,
                      sigma: float = 1.0) -> np.ndarray:
    """World-space gradient of the grid's values at world points.

    Parameters
    ----------
    grid : Grid
        Any grid: a level set (distance, world units) or a density or binary field.
    xyz : (M, 3) array_like of float
        World points.
    estimator : Estimator or str
        ``cd2`` (default, the patent), ``cd4``, ``bspline``, ``sobel`` or ``gaussian``.
        Cost per point in voxel lookups: 48, 96, 64, 208 and ``(2 ceil(3 sigma))^3``.
    sigma : float
        Gaussian width in voxels (``gaussian`` only).

    Returns
    -------
    (M, 3) float64
        Gradient in value units per world unit.

    Raises
    ------
    InvalidInputError
        If the grid, points, estimator or sigma are invalid.
    """
    est = estimator_code(estimator)
    s = _check_sigma(sigma)
    p = _points(xyz)
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
    uvw = np.ascontiguousarray(grid.transform.world_to_index(p))
    g = _k.gradient_points(uvw, est, s, *grid_arrays(grid))
    return grid.transform.gradient_to_world(g)


def field_sign(grid: Grid) -> float:
    """+1 where the outward normal is the gradient (level sets, negative inside), -1 for
    densities (high inside)."""
    return 1.0 if grid.grid_class is GridClass.LEVEL_SET else -1.0


def estimate_normals(grid: Grid, xyz, *, estimator: Estimator | str = Estimator.CD2,
                     sigma: float = 1.0, outward_sign: float | None = None) -> np.ndarray:
    """Unit outward normals at world points.

    Parameters
    ----------
    grid, xyz, estimator, sigma
        As for :func:`estimate_gradient`.
    outward_sign : float, optional
        +1 if the outward normal is the gradient, -1 if it is minus the gradient. By
        default +1 for level sets (negative inside) and -1 for other grids (densities).

    Returns
    -------
    (M, 3) float64
        Unit vectors; NaN where the gradient vanishes (outside the band, say).
    """
    sign = field_sign(grid) if outward_sign is None else float(np.sign(outward_sign) or 1.0)
    g = estimate_gradient(grid, xyz, estimator=estimator, sigma=sigma) * sign
    n = np.linalg.norm(g, axis=1, keepdims=True)
    out = np.full_like(g, np.nan)
    ok = n[:, 0] > 0
    out[ok] = g[ok] / n[ok]
    return out

