"""Pick the converter for an input path (from :mod:`distmap.converters.registry`) and run it.

Each converter exposes ``convert_file(path, *, voxel_size=None, half_width=3.0,
**options) -> GridSet``; each grid codec ``read(path) -> GridSet``. Which one reads
a path, and which options it takes, is its :class:`~distmap.converters.registry.ConverterRecord`.
Writing is :func:`distmap.formats.writers.write_path` (re-exported here).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from distmap.errors import UnsupportedFormatError
from distmap.formats._safe_io import check_input_file
from distmap.formats.writers import OUTPUT_FORMATS, write_path

if TYPE_CHECKING:
    from distmap.converters.registry import ConverterRecord
    from distmap.formats.grid import GridSet

__all__ = ["OUTPUT_FORMATS", "input_kind", "convert_path", "convert_with", "keep_freed_memory", "write_path",
           "read_path"]


def keep_freed_memory() -> None:
    """For a process that converts once and exits: freed memory stays for reuse until it ends
    (:func:`distmap.converters._kernels.band.keep_freed_memory`)."""
    from distmap.converters._kernels.band import keep_freed_memory as keep

    keep()


def input_kind(path) -> str:
    """``implicit``, ``grid``, ``mesh``, ``cad`` or ``scan`` for an input path.

    A directory is a scan (a DICOM series or a TIFF stack).
    """
    from distmap.converters.registry import record_for

    return record_for(path).kind


def convert_path(path, *, voxel_size=None, half_width: float | None = None, **options) -> GridSet:
    """Read or convert ``path`` into a :class:`GridSet`.

    ``voxel_size`` and ``half_width`` left as None mean the converter's (or the
    scene file's) own default. Options that the chosen converter does not take are
    refused, naming them; options set to None are left out.
    """
    from distmap.converters.registry import record_for

    p = Path(path)
    # Stat first, open nothing: a FIFO or a device is named for what it is, never read.
    check_input_file(p, allow_dir=True)
    return convert_with(record_for(p), p, voxel_size=voxel_size, half_width=half_width, options=options)


def convert_with(record: ConverterRecord, path, *, voxel_size=None, half_width: float | None = None,
                 options: Mapping = {}) -> GridSet:  # noqa: B006 - read only
    """Run one record's converter on ``path`` (a built-in's or a user's :func:`custom_record`).

    Raises
    ------
    InvalidInputError
        If an option set (not None) is one the converter does not take.
    """
    from distmap.converters.registry import Sizing

    p = Path(path)
    kwargs = record.check_options(p, options)
    func = record.load("convert")
    if record.sizing is Sizing.FILE:
        return func(p)
    if half_width is not None:
        kwargs["half_width"] = half_width
    return _with_unit(func(p, voxel_size=voxel_size, **kwargs), record.world_unit)


def _with_unit(grids: GridSet, unit: str | None) -> GridSet:
    """Every grid of a conversion says its length unit (metadata ``unit``; ``model``: the source's own)."""
    if unit is None or all("unit" in g.metadata for g in grids.grids):
        return grids
    from distmap.formats.grid import GridSet

    out = [g if "unit" in g.metadata else g.replace(metadata={**g.metadata, "unit": unit}) for g in grids.grids]
    return GridSet(out, metadata=grids.metadata)


def read_path(path) -> GridSet:
    """Read a grid file (``.vdb``, ``.nvdb`` or ``.npz``)."""
    p = Path(path)
    reader = _grid_reader(p)
    if reader is not None:
        check_input_file(p, allow_dir=True)  # as convert_path checks it
        return reader(p)
    from distmap.converters.registry import suffixes

    if input_kind(p) != "grid":
        raise UnsupportedFormatError(f"{p}: not a grid file ({', '.join(suffixes('grid'))})")
    return convert_path(p)


def _grid_reader(p: Path):
    """The codec that reads grid file ``p``, found without the converter registry (whose
    records and dataclasses a command that only reads grids need not load); None to ask
    the registry: for a folder, a name with no grid suffix, or once the registry is
    imported, since only then can a plug-in have claimed a longer suffix
    (``register``) that the registry would pick instead."""
    if "distmap.converters.registry" in sys.modules:
        return None
    from distmap.formats.readers import reader_for

    reader = reader_for(p)
    return None if reader is None or p.is_dir() else reader
