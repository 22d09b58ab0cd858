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
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from distmap.errors import InputError, InvalidInputError, ResourceLimitError
from distmap.formats._safe_io import check_finite_values
from distmap.formats.grid import Grid, GridClass, GridSet

__all__ = ["check_level_set", "HISTORY_KEY", "pick_level_set", "history_of", "with_history", "history_metadata",
           "replace_grids", "check_not_empty", "read_level_set", "Outcome", "run_operation", "naming",
           "LIMIT_BYTES", "surface_area", "check_band_budget", "check_has_inside", "check_voxel_fits",
           "ONE_GRID_SUFFIXES", "check_one_grid_output", "write_result"]

#: Metadata key of a grid's operation history (a JSON list).
HISTORY_KEY = "distmap_history"

#: Memory an operation may plan for, bytes: the converters' limit (8 GiB,
#: ``distmap.converters._band.DEFAULT_LIMIT_BYTES``, not imported: its kernels would load
#: for every small ``fog`` or ``segment``).
LIMIT_BYTES = 8 * 1024**3

#: Peak bytes per output band voxel of a re-distancing (leaves, search tables, closest
#: points): about 450 measured (a sphere resampled to 750,000 band voxels, 354 MB peak).
_BAND_VOXEL_BYTES = 512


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
        level set is needed is refused, never silently treated as distances), or it has
        no active voxel, no positive background, no leaf (constant tiles only) or a NaN
        or infinite value.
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
    if not grid.background > 0:
        raise InvalidInputError(f"{what}: grid {grid.name!r} has background {grid.background:g}: a level set's "
                                f"background is its band's outer value, positive (half-width x voxel size)")
    if grid.leaf_count == 0:
        # Constant tiles hold no distances: without a leaf there is no narrow band, so no
        # surface to re-distance, mesh or measure (OpenVDB writes a level set's band in leaves).
        raise InvalidInputError(
            f"{what}: grid {grid.name!r} holds only constant tiles, no leaf voxels: no narrow band, "
            f"so no surface to work on")
    return grid


@contextmanager
def naming(what: str) -> Iterator[None]:
    """Prefix the message of an :class:`~distmap.errors.InputError` raised inside with
    ``what`` (the input's path), unless it already starts with it: a library function
    names its arguments (``grid 'surface'``), the user needs to know which file."""
    try:
        yield
    except InputError as exc:
        if str(exc).startswith(what):
            raise
        raise type(exc)(f"{what}: {exc}") from exc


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
    # (the readers refuse these; a grid built in memory may still hold them, and one NaN
    # near the surface poisons every distance around it)
    check_finite_values("input", grid.name, grid.leaf_values, grid.tile_values, error=InvalidInputError)
    return grid


def surface_area(grid: Grid) -> float:
    """An estimate of the world area of ``grid``'s zero set, from its leaves alone.

    The active voxels with ``|value| < t`` (``t`` the smaller of a voxel edge and the
    background) fill a shell of thickness ``2 t`` about the surface, so there are about
    ``2 t A / V`` of them (``V`` the voxel volume) whatever the band's width or a filled
    interior. A bound for planning memory and time, not a measurement.
    """
    if not grid.leaf_count:
        return 0.0
    t = min(grid.voxel_size, grid.background)
    shell = int(np.count_nonzero(grid.leaf_active & (np.abs(grid.leaf_values) < t)))
    return shell * grid.transform.voxel_volume / (2.0 * t)


def check_band_budget(voxels: float, *, what: str, hint: str, limit_bytes: int = LIMIT_BYTES) -> None:
    """Refuse work whose band would hold about ``voxels`` voxels when that needs more than
    ``limit_bytes``: the check before the heavy work, instead of a process that runs for
    hours or is killed for memory.

    Raises
    ------
    ResourceLimitError
        Saying ``what`` needs how much, the limit, and ``hint`` (what to do instead).
    """
    need = float(voxels) * _BAND_VOXEL_BYTES
    if need > limit_bytes:
        raise ResourceLimitError(
            f"{what} needs a band of about {voxels:.3g} voxels ({need / 2**30:.3g} GiB), over the limit of "
            f"{limit_bytes / 2**30:.3g} GiB; {hint}")


def check_has_inside(grid: Grid, *, what: str) -> Grid:
    """``grid`` if some voxel or tile of it lies inside (a negative value), else an
    :class:`InvalidInputError`: a level set none of whose values is negative has lost its
    surface (the trilinear interpolant is positive everywhere), which happens when its
    voxels are too coarse for the shape or an operation removed everything; ``what`` says
    which result (``"the union of 'a' and 'b'"``)."""
    low = [float(grid.leaf_values.min())] if grid.leaf_count else []
    low += [float(grid.tile_values.min())] if grid.tile_count else []
    if not low or min(low) >= 0.0:
        raise InvalidInputError(f"{what} has no voxel inside the surface: the result would be empty "
                                f"(voxel size {grid.voxel_size:g})")
    return grid


def check_voxel_fits(grid: Grid, voxel_size: float, *, what: str) -> None:
    """Refuse a voxel edge larger than ``grid``'s whole extent (the largest side of its
    active bounding box, world units): on such voxels the surface does not show (one voxel
    inside at best), and re-distancing cost grows with the square of the ratio of the edges
    (2.8 GB for a 26-voxel sphere on voxels 1024 times its own).

    Raises
    ------
    InvalidInputError
        Naming ``what``, the voxel size and the extent.
    """
    box = grid.bbox_world
    extent = float(np.max(box[1] - box[0])) + grid.voxel_size if box is not None else 0.0
    if voxel_size > extent:
        raise InvalidInputError(f"{what}: voxel size {voxel_size:g} is larger than the whole grid "
                                f"{grid.name!r} ({extent:g} across): the surface would not show")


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


#: Output suffixes whose files hold one grid (dense NRRD and NIfTI): they get the
#: operation's result grid, not the set's ``surface`` (which may be an untouched grid).
ONE_GRID_SUFFIXES = (".nrrd", ".nii", ".nii.gz")


def check_one_grid_output(output, count: int, *, op: str) -> None:
    """Refuse ``count`` result grids for an output that holds one (``.nrrd``, ``.nii``),
    instead of writing one of them and losing the rest.

    Raises
    ------
    InvalidInputError
        Naming the output, the count and the formats that hold several grids.
    """
    if count > 1 and str(output).lower().endswith(ONE_GRID_SUFFIXES):
        raise InvalidInputError(f"output {output}: a dense file holds one grid and {op} makes {count}; "
                                f"write .vdb, .nvdb or .npz")


def write_result(output, grids: GridSet, results: Sequence[Grid], *, op: str, remove: Sequence[str] = (),
                 metadata: Mapping | None = None, write_options: Mapping | None = None) -> GridSet:
    """Write an operation's ``results`` put into ``grids`` (:func:`replace_grids`) to
    ``output``, atomically; the set written.

    A ``.vdb``, ``.nvdb`` or ``.npz`` gets the whole set (the other grids and the file
    metadata kept); a dense ``.nrrd`` or ``.nii`` holds one grid, so it gets the one
    result (:func:`check_one_grid_output` refuses several) and the other grids are not
    written.
    """
    from distmap.converters.dispatch import write_path

    check_one_grid_output(output, len(results), op=op)
    out = replace_grids(grids, results, remove=remove, metadata=metadata)
    options = dict(write_options or {})
    if str(output).lower().endswith(ONE_GRID_SUFFIXES):
        options["grid"] = results[0].name
        out = GridSet([out[results[0].name]], metadata=out.metadata)
    write_path(output, out, **options)
    return out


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
    from distmap.converters.dispatch import read_path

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
    with naming(what):
        outcome = operation(src, grids)
    check_not_empty(outcome.grids, what=what, op=op)
    t1 = time.perf_counter()
    out = write_result(output, grids, outcome.grids, op=op, remove=outcome.remove, metadata=metadata,
                       write_options=write_options)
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
