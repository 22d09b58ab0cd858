"""Levels of detail: one level set at 1, 2, 4... times the voxel size, all in one set.

:func:`lod` is distmap's counterpart of OpenVDB's ``tools::MultiResGrid`` (``vdb_tool
-multires``): level ``k`` has voxels ``2**k`` times the finest level's, with index
``(0, 0, 0)`` at the same world point, so each coarse voxel centre is a fine voxel centre.
OpenVDB restricts each level from the one below by averaging values; here every coarse
level is built from the *finest* level's zero set directly
(:func:`distmap.levelset._redistance.redistance` at the coarse voxel centres), so each
level is a true signed distance to the same surface and the surface does not drift from
level to level. The levels are computed finest first, and level ``k``'s voxels that lie in
level ``k - 1``'s band take its solutions (the distance to the same surface at the same
point: :func:`distmap.levelset._redistance.redistance_levels`), so the coarse levels agree
with each other where they overlap and only their outer band is solved again.

The grids are named ``NAME``, ``NAME_lod1``, ``NAME_lod2``... (``NAME`` is the source
grid's, ``surface`` by default) and carry metadata ``lod_level`` (int, 0 for the finest)
and ``lod_of`` (the finest grid's name). :func:`levels_of_detail` finds them again in a
set, finest first.

Example
-------
>>> from distmap.levelset.lod import lod
>>> levels = lod(grid, levels=4)        # doctest: +SKIP
>>> [g.voxel_size / grid.voxel_size for g in levels]   # doctest: +SKIP
[1.0, 2.0, 4.0, 8.0]
"""

from __future__ import annotations

from collections.abc import Mapping

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.levelset._io import check_has_inside, check_level_set, check_voxel_fits, with_history
from distmap.levelset.resample import scaled_transform

__all__ = ["LOD_LEVEL_KEY", "LOD_OF_KEY", "MAX_LEVELS", "lod", "level_name", "levels_of_detail"]

#: Metadata key of a level's index (int, 0 for the finest).
LOD_LEVEL_KEY = "lod_level"
#: Metadata key naming the finest grid of a level's sequence.
LOD_OF_KEY = "lod_of"
#: Most levels :func:`lod` builds (level 15 has voxels 32768 times the finest's).
MAX_LEVELS = 16


def level_name(name: str, level: int) -> str:
    """The grid name of ``level`` of the sequence whose finest grid is ``name``."""
    return name if level == 0 else f"{name}_lod{level}"


def lod(grid: Grid, *, levels: int, half_width: float | None = None) -> list[Grid]:
    """Levels of detail of a level set.

    Parameters
    ----------
    grid : Grid
        The finest level: a non-empty level set (negative inside, world units).
    levels : int
        How many levels, the finest included (1 to :data:`MAX_LEVELS`); level ``k`` has
        voxel size ``2**k * grid.voxel_size``.
    half_width : float, optional
        Band half-width of every coarse level, in that level's voxels; default the
        finest's.

    Returns
    -------
    list of Grid
        ``levels`` level sets, finest first: level 0 is ``grid`` itself (values untouched,
        metadata added), level ``k`` the exact signed distance at its own voxel centres to
        the trilinear zero set of ``grid``, over a complete band. Each has metadata
        ``lod_level`` and ``lod_of`` and the operation in ``distmap_history``.

    Raises
    ------
    InvalidInputError
        If ``grid`` is not a non-empty level set, ``levels`` is out of range, the
        coarsest level's voxels are larger than the whole grid (before any work), or a
        coarse level has no voxel inside the surface.

    Notes
    -----
    Coarse levels are re-distanced by closest-point projection onto the finest level's
    trilinear zero set (Chopp 2001, see :mod:`distmap.levelset._redistance`), not
    restricted by averaging as in OpenVDB's ``MultiResGrid`` (Museth, "VDB: High-resolution
    sparse volumes with dynamic topology", ACM TOG 32(3), 2013).
    """
    n = _check_levels(levels)
    check_level_set(grid)
    hw = grid.half_width if half_width is None else float(half_width)
    if not hw > 0:
        raise InvalidInputError(f"half_width must be a positive number of voxels, got {half_width!r}")
    from distmap.levelset._redistance import redistance_levels

    check_voxel_fits(grid, grid.voxel_size * 2 ** (n - 1), what=f"{n} levels of detail (level {n - 1})")
    base = grid.name
    out = [_tag(grid, 0, base, n)]
    targets = [scaled_transform(grid.transform, grid.voxel_size * 2**k) for k in range(1, n)]
    # Every coarse voxel centre is a fine one: where the fine band holds a distance, checked
    # voxel by voxel, it is taken without a solve; and level k's voxels that are level
    # k - 1's take that level's solutions (the same distance to the same surface).
    levels = redistance_levels(grid, targets, half_width=hw, names=[level_name(base, k) for k in range(1, n)],
                               assume_distance=True)
    for k, g in enumerate(levels, start=1):
        try:
            check_has_inside(g, what=f"level {k} of {n} (voxel size {g.voxel_size:g})")
        except InvalidInputError as exc:
            raise InvalidInputError(f"{exc}; --levels {k} or fewer keep the shape") from None
        out.append(_tag(g.replace(metadata=dict(grid.metadata)), k, base, n))
    return out


def levels_of_detail(grids: Mapping[str, Grid], name: str | None = None) -> list[Grid]:
    """The levels of detail in a set, finest first (empty when it has none).

    Parameters
    ----------
    grids : GridSet or mapping of name to Grid
    name : str, optional
        The finest grid's name; default the first sequence found.
    """
    seqs: dict[str, list[Grid]] = {}
    for g in grids.values():
        if LOD_OF_KEY in g.metadata and LOD_LEVEL_KEY in g.metadata:
            seqs.setdefault(str(g.metadata[LOD_OF_KEY]), []).append(g)
    if not seqs:
        return []
    key = name if name is not None else next(iter(seqs))
    return sorted(seqs.get(key, []), key=lambda g: int(g.metadata[LOD_LEVEL_KEY]))


def _tag(grid: Grid, level: int, base: str, levels: int) -> Grid:
    meta = dict(grid.metadata)
    meta[LOD_LEVEL_KEY] = int(level)
    meta[LOD_OF_KEY] = base
    g = grid.replace(metadata=meta)
    return with_history(g, "lod", level=level, levels=levels, voxel_size=g.voxel_size,
                        voxel_size_finest=g.voxel_size / 2**level)


def _check_levels(levels) -> int:
    if isinstance(levels, bool) or not isinstance(levels, int):
        raise InvalidInputError(f"levels must be an int from 1 to {MAX_LEVELS}, got {levels!r}")
    if not 1 <= levels <= MAX_LEVELS:
        raise InvalidInputError(f"levels must be from 1 to {MAX_LEVELS}, got {levels}")
    return int(levels)
