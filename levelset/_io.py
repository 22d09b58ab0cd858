"""Shared plumbing of the level-set operations: pick the grid to work on, keep the rest.

Every operation reads a :class:`~distmap.formats.grid.GridSet`, works on one level set of
it (the ``surface`` grid unless the caller names another), and returns a set in which that
grid is replaced and every other grid and the file metadata are kept as they were.

The result grid's ``distmap_history`` metadata is a JSON list of the operations applied,
oldest first, each ``{"op": name, ...parameters}``; readers that do not know the key keep
it as an opaque string (OpenVDB, Houdini and Blender do).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet

__all__ = ["HISTORY_KEY", "pick_level_set", "history_of", "with_history", "replace_grids"]

#: Metadata key of a grid's operation history (a JSON list).
HISTORY_KEY = "distmap_history"


def pick_level_set(grids: GridSet, name: str | None = None, *, what: str) -> Grid:
    """The level set an operation works on.

    Parameters
    ----------
    grids : GridSet
    name : str, optional
        A grid name; default the set's ``surface`` (or else its first level set).
    what : str
        The input as the user named it (a path), for error messages.

    Raises
    ------
    InvalidInputError
        If there is no such grid, or it is not a level set (a fog volume given where a
        level set is needed is refused, never silently treated as distances).
    """
    if name is not None:
        if name not in grids:
            raise InvalidInputError(f"{what}: no grid named {name!r}; have {list(grids)}")
        grid = grids[name]
    else:
        try:
            grid = grids.surface
        except KeyError:
            classes = ", ".join(f"{g.name} ({g.grid_class.value})" for g in grids.grids) or "none"
            raise InvalidInputError(f"{what}: no level set to work on; grids: {classes}") from None
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(
            f"{what}: grid {grid.name!r} is a {grid.grid_class.value}, not a level set")
    if grid.active_voxels == 0:
        raise InvalidInputError(f"{what}: grid {grid.name!r} has no active voxels")
    return grid


def history_of(grid: Grid) -> list[dict]:
    """The operations recorded on ``grid``, oldest first (empty when none)."""
    text = grid.metadata.get(HISTORY_KEY)
    if not text:
        return []
    try:
        items = json.loads(text)
    except (TypeError, ValueError):
        return [{"op": "unreadable", "text": str(text)}]
    return items if isinstance(items, list) else [{"op": "unreadable", "text": str(text)}]


def with_history(grid: Grid, op: str, **params) -> Grid:
    """``grid`` with ``{"op": op, **params}`` appended to its history (JSON-safe values)."""
    entry = {"op": op, **params}
    meta = dict(grid.metadata)
    meta[HISTORY_KEY] = json.dumps(history_of(grid) + [entry], default=str, separators=(",", ":"))
    return grid.replace(metadata=meta)


def replace_grids(grids: GridSet, results: Sequence[Grid], *, remove: Sequence[str] = (),
                  metadata: Mapping | None = None) -> GridSet:
    """``grids`` with ``results`` put in (a grid of the same name is replaced in place, a
    new name is appended) and the names in ``remove`` dropped; file metadata kept and
    updated with ``metadata``."""
    out: dict[str, Grid] = {n: g for n, g in grids.items() if n not in set(remove)}
    for g in results:
        out[g.name] = g
    meta = dict(grids.metadata)
    meta.update(metadata or {})
    return GridSet(out.values(), metadata=meta)
