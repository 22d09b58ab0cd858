"""Pick the converter for an input path (from :mod:`distmap.converters.registry`) and run it.

Each converter exposes ``convert_file(path, *, voxel_size=None, half_width=3.0,
**options) -> GridSet``; each grid codec ``read(path) -> GridSet``. Which one reads
a path, and which options it takes, is its :class:`~distmap.converters.registry.ConverterRecord`.
Writing is :func:`distmap.formats.writers.write_path` (re-exported here).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from distmap.converters.registry import ConverterRecord, Sizing, record_for, suffixes
from distmap.errors import UnsupportedFormatError
from distmap.formats._safe_io import check_input_file
from distmap.formats.grid import GridSet
from distmap.formats.writers import OUTPUT_FORMATS, write_path

__all__ = ["OUTPUT_FORMATS", "input_kind", "convert_path", "convert_with", "write_path", "read_path"]


def input_kind(path) -> str:
    """``implicit``, ``grid``, ``mesh``, ``cad`` or ``scan`` for an input path.

    A directory is a scan (a DICOM series or a TIFF stack).
    """
    return record_for(path).kind


def convert_path(path, *, voxel_size=None, half_width: float | None = None, **options) -> GridSet:
    """Read or convert ``path`` into a :class:`GridSet`.

    ``voxel_size`` and ``half_width`` left as None mean the converter's (or the
    scene file's) own default. Options that the chosen converter does not take are
    refused, naming them; options set to None are left out.
    """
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
    out = [g if "unit" in g.metadata else g.replace(metadata={**g.metadata, "unit": unit}) for g in grids.grids]
    return GridSet(out, metadata=grids.metadata)


def read_path(path) -> GridSet:
    """Read a grid file (``.vdb``, ``.nvdb`` or ``.npz``)."""
    p = Path(path)
    if input_kind(p) != "grid":
        raise UnsupportedFormatError(f"{p}: not a grid file ({', '.join(suffixes('grid'))})")
    return convert_path(p)
