"""Resample a level set onto another transform, re-distanced instead of interpolated.

:func:`resample` puts a level set on a new voxel size, on the transform of another grid,
or on any :class:`~distmap.formats.transform.Transform`. Whichever way the voxel size
changes, the result is built the same way: every output voxel within the band holds the
exact signed distance (world units, negative inside) to the zero set of the *source's*
trilinear interpolant, computed by :func:`distmap.levelset._redistance.redistance` at the
output's voxel centres. So

* going finer does not interpolate values (which would keep the source's kinks between
  voxels in the distances): the finer band is the distance to the source's surface;
* going coarser does not average values (which moves and rounds the surface by up to half
  a coarse voxel): the coarse voxels hold the distance to the fine surface itself.

OpenVDB's ``tools::resampleToMatch`` interpolates (order 0, 1 or 2) and, for level sets,
rebuilds the band by meshing and re-voxelising; the difference is measured in
``bench/bench_levelset_resample.py``.

Example
-------
>>> from distmap.levelset.resample import resample
>>> coarse = resample(grid, voxel_size=2 * grid.voxel_size)      # doctest: +SKIP
>>> matched = resample(grid, like=other_grid)                     # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.formats.transform import Transform, check_voxel_size
from distmap.levelset._io import (check_band_budget, check_has_inside, check_level_set, check_voxel_fits, surface_area,
                                  with_history)

__all__ = ["resample", "scaled_transform"]


def scaled_transform(transform: Transform, voxel_size: float) -> Transform:
    """``transform`` with voxel edge ``voxel_size`` along each of its index axes.

    The index axes keep their directions and index ``(0, 0, 0)`` keeps its world
    position, so a voxel size ``k`` times the source's puts every output voxel centre on a
    source voxel centre when ``k`` is an integer (as OpenVDB's multi-resolution grids do).

    Parameters
    ----------
    transform : Transform
    voxel_size : float
        Output voxel edge, world units.
    """
    h = check_voxel_size(voxel_size)
    m = np.array(transform.matrix)
    m[:3, :3] = transform.linear / transform.voxel_sizes[None, :] * h
    return Transform(m)


def resample(grid: Grid, *, voxel_size: float | None = None, like: Grid | None = None,
             transform: Transform | None = None, half_width: float | None = None,
             name: str | None = None) -> Grid:
    """A level set on a new transform, re-distanced to the source's zero set.

    Give exactly one of ``voxel_size``, ``like`` and ``transform``.

    Parameters
    ----------
    grid : Grid
        The source level set (negative inside, world units).
    voxel_size : float, optional
        Output voxel edge, world units; the index axes and the world position of index
        ``(0, 0, 0)`` are kept (:func:`scaled_transform`).
    like : Grid, optional
        A grid whose transform the output takes.
    transform : Transform, optional
        The output's index-to-world map.
    half_width : float, optional
        Band half-width in *output* voxels; default the source's.
    name : str, optional
        The output grid's name; default the source's.

    Returns
    -------
    Grid
        A level set on the new transform, float32, whose active voxels are exactly those
        within ``half_width`` output voxels of the source's trilinear zero set, each holding
        the exact signed distance to it; metadata kept, the operation appended to
        ``distmap_history``.

    Raises
    ------
    InvalidInputError
        If not exactly one target is given, the source is not a non-empty level set, the
        half-width is not positive, the output voxels are larger than the whole grid, or
        the result has no voxel inside the surface (voxels too coarse for the shape).
    ResourceLimitError
        If the output band would need more than :data:`~distmap.levelset._io.LIMIT_BYTES`
        (estimated before the work).

    Notes
    -----
    The distances are computed by closest-point projection onto the trilinear zero set
    (Chopp, "Some improvements of the fast marching method", SIAM J. Sci. Comput. 23,
    2001) and propagated outward through the band; see
    :mod:`distmap.levelset._redistance`.
    """
    target = _target_transform(grid, voxel_size=voxel_size, like=like, transform=transform)
    hw = _check_half_width(grid.half_width if half_width is None else half_width)
    check_voxel_fits(grid, target.voxel_size, what=f"resampling {grid.name!r}")
    # The output band holds about 2 A w h / V voxels (area A, w voxels of edge h, volume V).
    check_band_budget(2.0 * surface_area(grid) * hw * target.voxel_size / target.voxel_volume,
                      what=f"resampling {grid.name!r} to voxel size {target.voxel_size:g}",
                      hint="give a coarser voxel size")
    from distmap.levelset._redistance import redistance

    # (a level set's band holds distances: on a target whose voxel centres are source voxel
    # centres, an integer factor coarser, they are taken where they check out voxel by voxel)
    out = redistance(grid, transform=target, half_width=hw, name=name or grid.name, assume_distance=True)
    check_has_inside(out, what=f"{grid.name!r} resampled to voxel size {target.voxel_size:g}")
    out = out.replace(metadata=dict(grid.metadata))
    return with_history(out, "resample", voxel_size_from=grid.voxel_size, voxel_size=target.voxel_size,
                        half_width=hw, factor=target.voxel_size / grid.voxel_size)


def _check_half_width(hw) -> float:
    try:
        v = float(hw)
    except (TypeError, ValueError):
        raise InvalidInputError(f"half_width must be a positive number of voxels, got {hw!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise InvalidInputError(f"half_width must be a positive number of voxels, got {hw!r}")
    return v


def _target_transform(grid: Grid, *, voxel_size, like, transform) -> Transform:
    check_level_set(grid)
    given = [k for k, v in (("voxel_size", voxel_size), ("like", like), ("transform", transform))
             if v is not None]
    if len(given) != 1:
        raise InvalidInputError(
            "give exactly one of voxel_size, like and transform, got "
            + (", ".join(given) if given else "none"))
    if voxel_size is not None:
        return scaled_transform(grid.transform, voxel_size)
    if like is not None:
        if not isinstance(like, Grid):
            raise InvalidInputError(f"like must be a Grid, got {type(like).__name__}")
        return like.transform
    if not isinstance(transform, Transform):
        raise InvalidInputError(f"transform must be a Transform, got {type(transform).__name__}")
    return transform
