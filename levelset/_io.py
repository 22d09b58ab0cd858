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
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from distmap.errors import InputError, InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet

__all__ = ["check_level_set", "HISTORY_KEY", "pick_level_set", "history_of", "with_history", "history_metadata",
           "replace_grids", "check_not_empty", "read_level_set", "Outcome", "run_operation"]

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


def check_level_set(grid, what: str = "grid", *, need_active: bool = True) -> Grid:
    """``grid`` if it is a level set with active voxels (``need_active``), else an
    :class:`InvalidInputError` naming it as ``what``: the one input check every
    operation's library function makes."""
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"{what} must be a Grid, got {type(grid).__name__}")
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"{what} {grid.name!r} is a {grid.grid_class.value}, not a level set")
    if need_active and grid.active_voxels == 0:
        raise InvalidInputError(f"{what} {grid.name!r} has no active voxels")
    return grid


def history_of(grid: Grid) -> list[dict]:
    """The operations recorded on ``grid``, oldest first (empty when none)."""
    return _history(grid.metadata)


def _history(metadata: Mapping) -> list[dict]:
    text = metadata.get(HISTORY_KEY)
    if not text:
        return []
    try:
        items = json.loads(text)
    except (TypeError, ValueError):
        return [{"op": "unreadable", "text": str(text)}]
    return items if isinstance(items, list) else [{"op": "unreadable", "text": str(text)}]


def with_history(grid: Grid, op: str, **params) -> Grid:
    """``grid`` with ``{"op": op, **params}`` appended to its history (JSON-safe values)."""
    return grid.replace(metadata=history_metadata(grid.metadata, op, **params))


def history_metadata(metadata: Mapping, op: str, **params) -> dict:
    """``metadata`` with ``{"op": op, **params}`` appended to its history: the metadata
    :func:`with_history` gives a grid, for an operation that builds its result with it
    (one :class:`Grid` construction, with its checks and sorts, instead of two)."""
    meta = dict(metadata)
    meta[HISTORY_KEY] = json.dumps(_history(metadata) + [{"op": op, **params}], default=str,
                                   separators=(",", ":"))
    return meta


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


def check_not_empty(results: Sequence[Grid], *, what: str, op: str) -> None:
    """Refuse results an operation emptied (no active voxel and no interior).

    Raises
    ------
    InvalidInputError
        Naming ``what`` (the input) and ``op`` when there is no result, or a result
        grid has no active voxel.
    """
    if not results:
        raise InvalidInputError(f"{what}: {op} leaves no grid")
    for g in results:
        if g.active_voxels == 0:
            raise InvalidInputError(f"{what}: {op} empties grid {g.name!r} (no active voxel left)")


def read_level_set(path, name: str | None = None) -> Grid:
    """The level set of a second input file (CSG's B, ``--like``...): read it and pick
    its grid as :func:`pick_level_set` does, every error naming ``path``.

    Raises
    ------
    InputError
        If the file cannot be read, has no such grid, or the grid is not a level set
        (a fog volume is refused) or is empty.
    """
    from distmap.converters.dispatch import read_path

    return pick_level_set(read_path(path), name, what=str(path))


def _brief(grid: Grid) -> dict:
    """The part of :meth:`Grid.summary` known without a pass over the leaves (the active
    count is the writer's, already counted)."""
    return {"name": grid.name, "class": grid.grid_class.value, "active_voxels": grid.active_voxels,
            "leaf_count": grid.leaf_count}


@dataclass(frozen=True)
class Outcome:
    """What an operation run by :func:`run_operation` returns.

    Attributes
    ----------
    grids : sequence of Grid
        The result grids, put into the input set by name (:func:`replace_grids`).
    remove : sequence of str
        Names of input grids to drop (the source grid when it is replaced by grids
        of other names, as ``segment`` and ``fog`` do).
    info : dict
        Numbers a user wants in the ``--json`` summary (voxels, error bounds...).
    """

    grids: Sequence[Grid]
    remove: Sequence[str] = ()
    info: Mapping = field(default_factory=dict)


def run_operation(path, output, operation: Callable[[Grid, GridSet], Outcome], *, op: str,
                  grid: str | None = None, level_set: bool = True, write_options: Mapping | None = None,
                  metadata: Mapping | None = None, details: bool = True) -> dict:
    """Read ``path``, pick its grid, run ``operation``, write ``output``; the summary.

    Every level-set command does the same around its own call: read any grid file
    distmap reads, pick the grid (:func:`pick_level_set`, or any grid by name when
    ``level_set`` is False), refuse an empty result, keep the untouched grids and the
    file metadata, write atomically (nothing is written when anything fails).

    Parameters
    ----------
    path : path-like
        Input grid file (``.vdb``, ``.nvdb``, ``.npz``).
    output : path-like
        Output file, any format :func:`~distmap.converters.dispatch.write_path` writes;
        its checks (suffix, folder, not an input) are the caller's, before this call.
    operation : callable
        ``operation(grid, grids) -> Outcome``: the picked grid and the whole input set.
    op : str
        The operation's name, for messages and the summary.
    grid : str, optional
        Name of the grid to work on (default the set's level set).
    level_set : bool
        Require a level set (a fog volume is refused).
    write_options : mapping, optional
        Codec options for :func:`~distmap.converters.dispatch.write_path`.
    metadata : mapping, optional
        File metadata to add.
    details : bool
        Give each result grid's whole :meth:`~distmap.formats.grid.Grid.summary`
        (value range, bounding boxes: passes over every leaf); else only its ``name``,
        ``class``, ``active_voxels`` and ``leaf_count``, which cost nothing (what a
        command prints when it is not asked for ``--json``).

    Returns
    -------
    dict
        JSON-ready: ``op``, ``input``, ``output``, ``grid`` (the source grid's name),
        ``grids`` (a summary of each result grid), ``removed``, ``kept`` (the other
        grids), ``time_s`` and the operation's ``info``.

    Raises
    ------
    InputError
        Bad input, its message naming ``path``: an unreadable file, no such grid, a
        fog volume given as a level set, an operation that empties the grid.
    """
    from distmap.converters.dispatch import read_path, write_path

    what = str(path)
    t0 = time.perf_counter()
    grids = read_path(path)
    if level_set:
        src = pick_level_set(grids, grid, what=what)
    else:
        if grid is not None and grid not in grids:
            raise InvalidInputError(f"{what}: no grid named {grid!r}; have {list(grids)}")
        if not len(grids):
            raise InvalidInputError(f"{what}: holds no grid")
        src = grids[grid] if grid is not None else grids.grids[0]
        if src.active_voxels == 0:
            raise InvalidInputError(f"{what}: grid {src.name!r} has no active voxels")
    try:
        outcome = operation(src, grids)
    except InputError as exc:
        if str(exc).startswith(what):
            raise
        raise type(exc)(f"{what}: {exc}") from exc
    check_not_empty(outcome.grids, what=what, op=op)
    out = replace_grids(grids, outcome.grids, remove=outcome.remove, metadata=metadata)
    t1 = time.perf_counter()
    write_path(output, out, **dict(write_options or {}))
    t2 = time.perf_counter()
    made = {g.name for g in outcome.grids}
    return {
        "op": op, "input": what, "output": str(output), "grid": src.name,
        "grids": [g.summary() if details else _brief(g) for g in outcome.grids],
        "removed": [n for n in outcome.remove if n not in made],
        "kept": [n for n in out if n not in made],
        **dict(outcome.info),
        "time_s": {"read_and_compute": t1 - t0, "write": t2 - t1, "total": t2 - t0},
    }
