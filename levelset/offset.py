"""Offsets and morphology of level sets, exact: the result is re-distanced, not advected.

``offset(grid, d)`` grows the surface by ``d`` world units (shrinks it for ``d < 0``): the
new surface is the level set ``{F = d}`` of the grid's distance field, and its band holds
the signed distance to it. Where ``|d|`` plus the trilinear stencil fits inside the band the
level is taken from the grid as it is; otherwise the field is first widened out to ``|d|``
plus a margin: the grid's own band values where it holds them, beyond that the nearer of
the distance to the band's trilinear zero set (:func:`~distmap.levelset._redistance.
redistance`) and the distance to the band's closest points propagated outwards
(:mod:`distmap.levelset._offset_native`: closest points from central differences of
``d**2``, exact for the faces, edges and vertices of a polyhedron; H. Pottmann and M. Hofer,
"Geometry of the squared distance function to curves and surfaces", 2003; D. L. Chopp,
SIAM J. Sci. Comput. 23(1), 2001). Then the shifted level is re-distanced: the shifted field
is not a distance near the creases that an offset makes (concave parts of a grown surface,
convex parts of a shrunk one).

What is exact, for a grid whose band holds true distances (a mesh or an analytic shape):

* on the far side of the new surface (outside a grown one, inside a shrunk one) the
  distance to it is the old distance minus ``d``: the widened field's values, shifted.
  Within the grid's band that is exact; beyond it the closest-point distance is an upper
  bound, exact where the voxel's closest point is a propagated one (a convex vertex, a face
  covered by the samples' discs, axis-aligned faces and edges) and otherwise too far by
  about ``delta**2 / (2 |F|)``, ``delta`` the gap between samples (up to 0.12 voxel along
  oblique convex edges, where few stencils see the edge alone); the trilinear zero set's
  distance caps it. On non-uniform voxels only the trilinear zero set is used;
* on the near side the distance is at least ``|F - d|`` (distance is 1-Lipschitz), equal to
  it away from the offset's creases, so the re-distanced value is clamped to that bound
  where the grid's band holds ``F``: this restores the offset's rounded convex corners,
  which the trilinear level set flattens by up to ``h / 8``.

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
from distmap.formats.grid import LEAF_DIM, LEAF_OFFSETS, Grid
from distmap.levelset._io import check_band_budget, check_level_set, surface_area, with_history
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


def _extend(grid: Grid, wide: Grid) -> Grid:
    """``wide`` (``grid`` re-distanced to a wider band) with ``grid``'s own values wherever
    its band holds them, and beyond that band the closest-point extension of those values
    (:mod:`distmap.levelset._offset_native`): exact distances where the band is exact, not
    the distances to its trilinear zero set, which cuts sharp convex corners."""
    from distmap.levelset import _offset_native

    h = grid.voxel_size
    # Active voxels as flat indices into the (L, 8, 8, 8) leaves (np.nonzero's order).
    flat = np.flatnonzero(wide.leaf_active)
    ijk = _flat_ijk(wide, flat)
    f = grid.values_at_ijk(ijk)
    known = grid.is_active_ijk(ijk) & (np.abs(f) < grid.background)
    values = wide.leaf_values.astype(np.float64) / h
    values.reshape(-1)[flat[known]] = f[known] / h
    if grid.transform.is_uniform:
        # Index-space lengths are world lengths over h only on uniform voxels. A Grid keeps
        # its leaves sorted by block key, as the kernel searches them.
        kn = np.zeros(wide.leaf_active.size, np.uint8)
        kn[flat[known]] = 1
        new, _ = _offset_native.extend(
            wide.search_tables()[0], np.ascontiguousarray(wide.leaf_origins, dtype=np.int32), values.reshape(-1),
            np.ascontiguousarray(wide.leaf_active, dtype=np.uint8).reshape(-1), kn)
        values = new.reshape(values.shape)
    return wide.replace(leaf_values=(values * h).astype(np.float32))


def _flat_ijk(grid: Grid, flat: np.ndarray) -> np.ndarray:
    """(M, 3) int64 voxel indices of the flat leaf-voxel indices ``flat`` (leaf * 512 + offset)."""
    return grid.leaf_origins[flat >> 9].astype(np.int64) + LEAF_OFFSETS[flat & (LEAF_DIM ** 3 - 1)]


def _depth_bound(grid: Grid) -> float:
    """World distance no point inside ``grid``'s surface lies beyond, from the surface.

    ``F`` is at least the smallest value the tree holds (outside the leaves and tiles it
    is the background): when that is above ``-background``, the interior is thinner than
    the band and its deepest point is that deep. Otherwise the interior lies within the
    leaves and inside tiles, widened by a voxel where the band meets the background, and
    no ball is wider than the narrowest side of that box: half that side bounds the depth.
    """
    lows = [float(grid.leaf_values.min())] if grid.leaf_count else []
    lows += [float(grid.tile_values.min())] if grid.tile_count else []
    low = min(lows) if lows else grid.background
    if low > -grid.background:
        return max(-low, 0.0)
    spans = np.array([0, 8, 128, 4096], dtype=np.int64)[grid.tile_levels]
    lo = np.concatenate([grid.leaf_origins, grid.tile_origins]).astype(np.int64).min(0)
    hi = np.concatenate([grid.leaf_origins.astype(np.int64) + LEAF_DIM,
                         grid.tile_origins.astype(np.int64) + spans[:, None]]).max(0)
    # hi is one past the last voxel: the box of voxel centres widened by a voxel each side
    # spans (hi - lo + 1) voxels along each index axis
    return float(np.min((hi - lo + 1) * grid.transform.voxel_sizes)) / 2.0


def _check_size(grid: Grid, d: float, reach: float) -> None:
    """Refuse before widening when the shift empties the grid or its band would not fit.

    ``reach``: half-width, in voxels, the field is widened to. Its voxels are those
    within ``reach`` voxels of the surface: on the outside at most the parallel body of
    the surface's box (Steiner's formula, ``A r + pi (a + b + c) r**2 + 4/3 pi r**3`` for
    a box of sides ``a, b, c`` and the surface's area ``A``), on the inside at most the
    box itself.
    """
    if d < 0 and -d >= _depth_bound(grid):
        raise InvalidInputError(f"offsetting {grid.name!r} by {d:g} leaves nothing: the grid would be empty "
                                f"(it is nowhere deeper than {_depth_bound(grid):.6g} inside)")
    h, r = grid.voxel_size, reach * grid.voxel_size
    box = grid.bbox_world
    sides = (box[1] - box[0] + h) if box is not None else np.zeros(3)
    area = surface_area(grid)
    outside = area * r + math.pi * float(sides.sum()) * r * r + 4.0 / 3.0 * math.pi * r ** 3
    inside = min(area * r, float(np.prod(sides)))
    check_band_budget((outside + inside) / grid.transform.voxel_volume,
                      what=f"offsetting {grid.name!r} by {d:g} ({d / h:.4g} voxels)",
                      hint="resample it to a coarser voxel size first ('distmap resample --voxel-size')")


def _offset(grid: Grid, d: float, half_width: float | None = None) -> Grid:
    h = grid.voxel_size
    hw = grid.half_width if half_width is None else half_width
    src = grid
    if abs(d) > (grid.half_width - _STENCIL) * h:
        _check_size(grid, d, abs(d) / h + _STENCIL + 1.0)
        # Widen the distance field out to the new level plus the stencil.
        src = _extend(grid, redistance(grid, half_width=abs(d) / h + _STENCIL + 1.0, assume_distance=True))
    try:
        # The band holds distances (or their closest-point extension): most voxels' distance
        # to {F = d} is |F - d| with a witness on it, checked voxel by voxel (the
        # shortcuts of distmap.levelset._redistance); the offset's creases are solved.
        out = redistance(src, level=d, half_width=hw, name=grid.name, assume_distance=True)
    except InvalidInputError as exc:
        if "no surface" in str(exc):
            raise InvalidInputError(
                f"offsetting {grid.name!r} by {d:g} leaves nothing: the grid would be empty") from None
        raise
    if d == 0.0:
        return out
    flat = np.flatnonzero(out.leaf_active)
    ijk = _flat_ijk(out, flat)
    v = out.leaf_values.reshape(-1)[flat].astype(np.float64)
    s = np.sign(d)
    # On the far side of the new surface (outside a grown one, inside a shrunk one) the
    # distance to the offset surface is the distance minus d, exactly: the widened field's
    # values there, shifted. They keep what the trilinear level set cannot show (a sharp
    # convex corner of a mesh, which trilinear interpolation cuts).
    f = src.values_at_ijk(ijk)
    shifted = f - d
    far = (src.is_active_ijk(ijk) & (np.abs(f) < src.background) & (np.sign(shifted) == s) & (np.sign(v) == s))
    values = out.leaf_values.copy()
    # Clamped to the band: where the field is no distance (a scan's), F - d can pass the
    # background at the band's edge, and a level set's active value never does (readers,
    # distmap's own among them, refuse such a file).
    bg = out.background
    values.reshape(-1)[flat[far]] = np.clip(shifted[far], -bg, bg)
    # On the near side the distance is Lipschitz: |value| >= |F - d| where F is a true
    # distance (the grid's own band), with equality away from the creases that the offset
    # makes. The trilinear level set falls short of it around the offset's convex corners
    # (spheres of radius |d| about a mesh's corners), so take the bound there.
    fg = grid.values_at_ijk(ijk)
    near = (~far & grid.is_active_ijk(ijk) & (np.abs(fg) < grid.background) & (np.sign(v) == -s))
    bound = fg - d
    fix = near & (s * (v - bound) > 0)
    values.reshape(-1)[flat[fix]] = np.clip(bound[fix], -bg, bg)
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
        shrink leaves nothing (one deeper than the shape can be is refused before any
        work).
    ResourceLimitError
        If the field widened out to ``|distance|`` would need more than
        :data:`~distmap.levelset._io.LIMIT_BYTES` (estimated before the work).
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

