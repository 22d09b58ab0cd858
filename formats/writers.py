"""The output codecs by suffix: which writer writes a path, and the options it takes.

Each codec module exposes ``write(path, grids, **options)`` (dense files:
``write_nrrd``, ``write_nifti``). The table names writers as ``"module:function"``
strings, so only the codec a path needs is imported.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from distmap.errors import InvalidInputError, UnsupportedFormatError

__all__ = ["Writer", "WRITERS", "OUTPUT_FORMATS", "writer_for", "write_path"]


@dataclass(frozen=True)
class Writer:
    """One output codec: its suffix, its ``module:function`` and the keyword options it takes."""

    suffix: str
    target: str
    options: frozenset[str]


WRITERS: tuple[Writer, ...] = (
    Writer(".vdb", "distmap.formats.vdb:write", frozenset(("compression", "half", "active_mask"))),
    Writer(".npz", "distmap.formats.npz:write", frozenset(("compress",))),
    Writer(".nrrd", "distmap.formats.dense:write_nrrd",
           frozenset(("grid", "ijk_min", "shape", "limit_bytes", "encoding"))),
    Writer(".nii", "distmap.formats.dense:write_nifti", frozenset(("grid", "ijk_min", "shape", "limit_bytes"))),
    Writer(".nii.gz", "distmap.formats.dense:write_nifti", frozenset(("grid", "ijk_min", "shape", "limit_bytes"))),
    Writer(".nvdb", "distmap.formats.nvdb:write", frozenset(("compression",))),
)

#: suffix -> "module:function" of its writer.
OUTPUT_FORMATS: dict[str, str] = {w.suffix: w.target for w in WRITERS}


def writer_for(path) -> Writer:
    """The writer of a path's suffix (the longest that matches: ``.nii.gz`` before ``.gz``);
    :class:`~distmap.errors.UnsupportedFormatError` listing the known suffixes if none does."""
    p = Path(path)
    found = [w for w in WRITERS if p.name.lower().endswith(w.suffix)]
    if not found:
        known = ", ".join(sorted(OUTPUT_FORMATS))
        raise UnsupportedFormatError(f"{p}: unknown output suffix; known: {known}")
    return max(found, key=lambda w: len(w.suffix))


def write_path(path, grids, **options) -> None:
    """Write ``grids`` to ``path`` with the codec its suffix names.

    Options set to None are left to the codec's defaults. An unknown suffix raises
    :class:`~distmap.errors.UnsupportedFormatError` and an option the codec does not
    take :class:`~distmap.errors.InvalidInputError`, before anything is written.
    """
    p = Path(path)
    w = writer_for(p)
    given = {k: v for k, v in options.items() if v is not None}
    unknown = sorted(k for k in given if k not in w.options)
    if unknown:
        raise InvalidInputError(f"{p}: options {unknown} do not apply to {w.suffix} output")
    mod, func = w.target.split(":")
    getattr(importlib.import_module(mod), func)(p, grids, **given)
