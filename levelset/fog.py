"""Level set to fog volume, in OpenVDB's ``sdfToFogVolume`` convention.

A fog volume is a density in [0, 1] for volume shaders (Houdini's Volume VOP, Blender's
Principled Volume read a float grid named ``density``): 1 deep inside, 0 outside and a
linear ramp across the interior half of the narrow band::

    density = 0                 where phi > 0 (inactive)
    density = -phi / cutoff     where -cutoff <= phi <= 0 (active where above 0)
    density = 1                 deeper inside, as active tiles of 1

``cutoff`` is the world distance inside the surface where the ramp reaches 1; by
default the interior band width, i.e. the smallest value in the grid (``-background``
for a level set). Given one larger than the interior band, it is clamped to it, as
OpenVDB does; given a smaller one, the density is 1 beyond it (OpenVDB's own code
would leave ``phi / cutoff`` above 1 there: a density stays in [0, 1] here).

The conversion follows ``openvdb::tools::sdfToFogVolume`` (``tools/LevelSetUtil.h``)
step for step, tiles included, so the result is identical to ``vdb_tool -ls2fog`` on
the same grid, to the bit: leaf values are ``phi * (1 / cutoff)`` in the grid's float
type (``cutoff`` negated, as OpenVDB holds it), a leaf with no density left is dropped, and an interior tile becomes an active
tile of 1 where OpenVDB's tree walk reaches it: an 8^3 tile in a 128^3 node that keeps
a leaf, a 128^3 slot (of a 4096^3 node that keeps a leaf) whose origin voxel is inside,
a root tile. Interior tiles elsewhere are dropped, as OpenVDB drops them.

Example
-------
>>> from distmap.levelset.fog import to_fog
>>> fog = to_fog(level_set)                    # doctest: +SKIP
>>> fog.name, fog.grid_class.value, fog.background   # doctest: +SKIP
('density', 'fog_volume', 0.0)
"""

from __future__ import annotations

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet, block_keys
from distmap.levelset import _ops_native
from distmap.levelset._io import Outcome, history_metadata, history_of
from distmap.levelset._keys import member, unique

__all__ = ["to_fog", "fog_operation", "FOG_NAME"]

#: Name of the fog grid: what Houdini, Blender and the renderer's volume mode look for.
FOG_NAME = "density"

_LOG2 = {1: 3, 2: 7, 3: 12}  # log2 of a node's span at each tile level (8, 128, 4096)


def _min_sdf(grid: Grid) -> float:
    """OpenVDB's clamp for the cutoff: the smallest tile value of the 8^3-tile nodes
    (the lower internal nodes, empty slots holding the background), else, when that is
    not negative, the smallest leaf value, inactive voxels included."""
    leaf_nodes = grid.leaf_origins.astype(np.int64) >> _LOG2[2]
    l1 = grid.tile_levels == 1
    tile_nodes = grid.tile_origins[l1].astype(np.int64) >> _LOG2[2]
    nodes = unique(block_keys(np.concatenate([leaf_nodes, tile_nodes])))
    m = np.inf
    if nodes.size:
        # A node has 16^3 slots; slots holding neither a leaf nor a tile hold the background.
        filled = grid.leaf_count + int(l1.sum())
        if filled < nodes.size * 4096:
            m = grid.background
        if l1.any():
            m = min(m, float(grid.tile_values[l1].min()))
    if m > 0.0 and grid.leaf_count:
        m = min(m, float(grid.leaf_values.min()))
    return m


def to_fog(grid: Grid, *, cutoff: float | None = None, name: str = FOG_NAME) -> Grid:
    """A fog volume (density in [0, 1]) from a level set, as OpenVDB's ``sdfToFogVolume``.

    Parameters
    ----------
    grid : Grid
        A level set (negative inside, world units).
    cutoff : float, optional
        World distance inside the surface where the density reaches 1 (its sign is
        ignored); default, and at most, the interior band width (the smallest value in
        the grid, ``-background`` for a level set).
    name : str
        Name of the result (``density``: what Houdini, Blender and
        :func:`distmap.render.raycast.render_grid` look for).

    Returns
    -------
    Grid
        Class ``fog_volume``, background 0, same transform, dtype and metadata: leaves
        over the interior half of the band (active where the density is above 0) and
        active tiles of 1 over the interior. Nothing outside the surface is active.

    Raises
    ------
    InvalidInputError
        If ``grid`` is not a level set, ``cutoff`` is not a finite non-zero number, or
        the result would be empty (no voxel inside the surface).
    """
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"grid {grid.name!r} is a {grid.grid_class.value}, not a level set")
    dt = grid.dtype.type
    if cutoff is None:
        c = -np.finfo(grid.dtype).max
    else:
        try:
            c = float(cutoff)
        except (TypeError, ValueError):
            raise InvalidInputError(f"cutoff must be a number, got {cutoff!r}") from None
        if not np.isfinite(c) or c == 0.0:
            raise InvalidInputError(f"cutoff must be a finite non-zero distance, got {cutoff!r}")
        c = -abs(c)
    cut = dt(max(_min_sdf(grid), c))
    if not cut < 0:
        raise InvalidInputError(f"grid {grid.name!r} has no voxel inside the surface: its fog volume is empty")

    # Leaves: phi > 0 -> 0 (inactive), else phi * (1 / cutoff), active where above 0;
    # float arithmetic in the grid's type, exactly as OpenVDB's SDFVoxelsToFogVolume.
    # One compiled pass (the same IEEE products NumPy's ``v * weight`` makes); OpenVDB
    # leaves phi / cutoff > 1 deeper than a given cutoff inside the band, a density stays
    # in [0, 1] here (the default cutoff never reaches past 1).
    weight = dt(1) / cut
    n = grid.leaf_count
    dens, active, keep = _ops_native.fog_leaves(grid.leaf_values.reshape(-1), float(weight), cutoff is not None)
    dens, active = dens.reshape(n, 8, 8, 8), active.reshape(n, 8, 8, 8)
    if keep.all():  # no copy of the leaves when every one keeps some density
        origins, dens_kept, active_kept = grid.leaf_origins.astype(np.int64), dens, active
    else:
        origins, dens_kept, active_kept = grid.leaf_origins[keep].astype(np.int64), dens[keep], active[keep]

    lower = unique(block_keys(origins >> _LOG2[2]))     # 128^3 nodes that keep a leaf
    up_keys = unique(block_keys(origins >> _LOG2[3]))   # 4096^3 nodes that keep a leaf
    tile_o, tile_l = [], []

    # Level 1: interior 8^3 tiles inside a kept 128^3 node.
    sel = (grid.tile_levels == 1) & (grid.tile_values < 0)
    if sel.any():
        o = grid.tile_origins[sel].astype(np.int64)
        o = o[member(lower, block_keys(o >> _LOG2[2]))]
        tile_o.append(o)
        tile_l.append(np.full(len(o), 1, np.uint8))
    # Level 2: a 128^3 slot of a kept 4096^3 node that keeps no leaf becomes a tile of 1
    # when the voxel at its origin is inside (OpenVDB reads that one voxel of the input
    # with its leaves taken out): an interior 128^3 tile there, or an interior 8^3 tile
    # at the slot's origin. Every other slot reads a stolen leaf or empty space: outside.
    if len(up_keys):
        cand = []
        sel = (grid.tile_levels == 2) & (grid.tile_values < 0)
        cand.append(grid.tile_origins[sel].astype(np.int64))
        sel = (grid.tile_levels == 1) & (grid.tile_values < 0) & np.all(grid.tile_origins % 128 == 0, axis=1)
        cand.append(grid.tile_origins[sel].astype(np.int64))
        o = np.concatenate(cand)
        o = o[member(up_keys, block_keys(o >> _LOG2[3])) & ~member(lower, block_keys(o >> _LOG2[2]))]
        tile_o.append(o)
        tile_l.append(np.full(len(o), 2, np.uint8))
    # Level 3: interior root tiles.
    sel = (grid.tile_levels == 3) & (grid.tile_values < 0)
    if sel.any():
        tile_o.append(grid.tile_origins[sel].astype(np.int64))
        tile_l.append(np.full(int(sel.sum()), 3, np.uint8))

    to = np.concatenate(tile_o) if tile_o else np.zeros((0, 3), np.int64)
    tl = np.concatenate(tile_l) if tile_l else np.zeros(0, np.uint8)
    if not keep.any() and not len(to):
        raise InvalidInputError(f"grid {grid.name!r} has no voxel inside the surface: its fog volume is empty")
    return Grid(
        origins, dens_kept, active_kept, transform=grid.transform, background=0.0,
        grid_class=GridClass.FOG_VOLUME, name=name, tile_origins=to, tile_levels=tl,
        tile_values=np.ones(len(to)), tile_active=np.ones(len(to), bool),
        metadata=history_metadata(grid.metadata, "fog", source=grid.name, cutoff=float(-cut)),
    )


def fog_operation(*, cutoff: float | None = None, keep: bool = False, name: str = FOG_NAME):
    """The ``distmap fog`` step for :func:`~distmap.levelset._io.run_operation`: the
    picked level set becomes the fog grid ``name`` (kept beside it with ``keep``). A
    grid of that name already in the file (a scan's own density) is never replaced."""

    def run(grid: Grid, grids: GridSet) -> Outcome:
        if name in grids and grids[name] is not grid:
            raise InvalidInputError(f"already holds a grid named {name!r} ({grids[name].grid_class.value}): "
                                    "name the fog grid otherwise (--name)")
        if grid.name == name and keep:
            raise InvalidInputError(f"the level set is named {name!r}: --keep needs another name for the fog "
                                    "grid (--name)")
        fog = to_fog(grid, cutoff=cutoff, name=name)
        used = history_of(fog)[-1]["cutoff"]
        return Outcome([fog], remove=() if keep else (grid.name,),
                       info={"cutoff": used, "density_voxels": fog.active_voxels})

    return run
