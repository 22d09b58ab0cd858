"""Offsets and morphology of level sets, exact: the result is re-distanced, not advected.

``offset(grid, d)`` grows the surface by ``d`` world units (shrinks it for ``d < 0``): the
new surface is the level set ``{F = d}`` of the grid's distance field, and its band holds
the exact signed distance to it. Where ``|d|`` plus the trilinear stencil fits inside the
band the level is taken from the grid as it is; otherwise the distance field is first
rebuilt exactly from the surface out to ``|d|`` plus a margin (sparse, see
:func:`~distmap.levelset._redistance.redistance`), then the shifted level is re-distanced.
The second pass matters: the shifted distance field is not a distance near the creases
that an offset makes (concave parts of a grown surface, convex parts of a shrunk one).
On the far side of the new surface (outside a grown one, inside a shrunk one) the
distance to it is the old distance minus ``d`` exactly, so there the grid's own values,
shifted, are kept where its band holds them.

OpenVDB's ``dilate``/``erode`` move the band with a level-set PDE and renormalise, so
their error grows with the distance; here it does not.

``open_(grid, d)`` (shrink then grow) removes parts thinner than ``2 d``; ``close(grid,
d)`` (grow then shrink) fills gaps narrower than ``2 d`` (Serra, "Image analysis and
mathematical morphology", 1982).
"""

from __future__ import annotations

import math

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.levelset._io import check_level_set, with_history
from distmap.levelset._redistance import redistance

__all__ = ["offset", "open_", "close"]

# Voxels of valid band needed beyond the new level: a crossing cell's corners lie within
# sqrt(3) voxels of it, and the stencil must not read clamped values.
_STENCIL = 2.0


def _check(grid, distance, what: str) -> tuple[Grid, float]:
    check_level_set(grid)
    try:
        d = float(distance)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{what} must be a number (world units), got {distance!r}") from None
    if not math.isfinite(d):
        raise InvalidInputError(f"{what} must be finite, got {distance!r}")
    return grid, d


def _offset(grid: Grid, d: float, half_width: float | None = None) -> Grid:
    h = grid.voxel_size
    hw = grid.half_width if half_width is None else half_width
    src = grid
    if abs(d) > (grid.half_width - _STENCIL) * h:
        # Rebuild the distance field exactly out to the new level plus the stencil.
        src = redistance(grid, half_width=abs(d) / h + _STENCIL + 1.0)
    try:
        out = redistance(src, level=d, half_width=hw, name=grid.name)
    except InvalidInputError as exc:
        if "no surface" in str(exc):
            raise InvalidInputError(
                f"offsetting {grid.name!r} by {d:g} leaves nothing: the grid would be empty") from None
        raise
    if d == 0.0:
        return out
    # On the far side of the new surface (outside a grown one, inside a shrunk one) the
    # distance to the offset surface is the grid's own distance minus d, exactly: use the
    # grid's values there, where its band holds them. They keep what the trilinear zero set
    # cannot show (a sharp convex corner of a mesh, which trilinear interpolation cuts).
    n, i, j, k = np.nonzero(out.leaf_active)
    ijk = out.leaf_origins[n].astype(np.int64) + np.stack([i, j, k], 1)
    f = grid.values_at_ijk(ijk)
    shifted = f - d
    v = out.leaf_values[n, i, j, k].astype(np.float64)
    use = (grid.is_active_ijk(ijk) & (np.abs(f) < grid.background) & (np.sign(shifted) == np.sign(d))
           & (np.sign(v) == np.sign(d)))
    values = out.leaf_values.copy()
    values[n[use], i[use], j[use], k[use]] = shifted[use]
    return out.replace(leaf_values=values)


def offset(grid: Grid, distance: float, *, half_width: float | None = None) -> Grid:
    """The level set of ``grid``'s surface moved outwards by ``distance``.

    Parameters
    ----------
    grid : Grid
        A level set (negative inside).
    distance : float
        World units; positive grows (dilates), negative shrinks (erodes).
    half_width : float, optional
        Result band half-width in voxels (default the grid's). Values on the far side of
        the new surface are the grid's own distances minus ``distance`` wherever the
        grid's band reaches: a result band of ``grid.half_width - |distance|`` voxels or
        less is that exactly.

    Returns
    -------
    Grid
        A float32 level set on ``grid``'s transform with its half-width, name and
        metadata, whose band holds the exact signed distance to ``{F = distance}`` (F the
        trilinear interpolant of ``grid``); history ``{"op": "offset", "distance": d}``.

    Raises
    ------
    InvalidInputError
        If ``grid`` is not a non-empty level set, ``distance`` is not finite, or a
        shrink leaves nothing.
    """
    grid, d = _check(grid, distance, "distance")
    return with_history(_offset(grid, d, half_width), "offset", distance=d)


def open_(grid: Grid, distance: float) -> Grid:
    """Morphological opening: shrink by ``distance``, then grow by it (world units, >= 0).

    Removes parts thinner than ``2 * distance`` and rounds convex corners; history
    ``{"op": "open", "distance": d}``. Raises InvalidInputError as :func:`offset` does,
    and if ``distance`` is negative.
    """
    grid, d = _check(grid, distance, "distance")
    if d < 0:
        raise InvalidInputError(f"an opening takes a distance >= 0, got {d:g}")
    return with_history(_offset(_offset(grid, -d), d), "open", distance=d)


def close(grid: Grid, distance: float) -> Grid:
    """Morphological closing: grow by ``distance``, then shrink by it (world units, >= 0).

    Fills gaps and concave notches narrower than ``2 * distance``; history ``{"op":
    "close", "distance": d}``. Raises InvalidInputError as :func:`offset` does.
    """
    grid, d = _check(grid, distance, "distance")
    if d < 0:
        raise InvalidInputError(f"a closing takes a distance >= 0, got {d:g}")
    return with_history(_offset(_offset(grid, d), -d), "close", distance=d)

