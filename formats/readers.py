"""The grid-file codecs by suffix: which reader reads a ``.vdb``, ``.npz`` or ``.nvdb`` file.

The counterpart of :mod:`~distmap.formats.writers`. The converter registry
(:mod:`distmap.converters.registry`) lists these as its ``grid`` records, and
:func:`distmap.converters.dispatch.read_path` reads a grid file through this table
alone, so a command that only reads grids (``info``, ``render``, the level-set
operations) imports neither the registry nor a converter. Each target is a
``"module:function"`` string, so only the codec a path needs is imported.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

__all__ = ["READERS", "reader_for"]

#: suffix -> ``"module:function"`` of its reader, ``read(path) -> GridSet``.
READERS: dict[str, str] = {
    ".vdb": "distmap.formats.vdb:read",
    ".npz": "distmap.formats.npz:read",
    ".nvdb": "distmap.formats.nvdb:read",
}


def reader_for(path) -> Callable | None:
    """The reader of ``path``'s suffix (the longest that matches: ``.nvdb`` before
    ``.vdb``), imported now; None when the name ends in none of them."""
    name = Path(path).name.lower()
    found = [s for s in READERS if name.endswith(s)]
    if not found:
        return None
    mod, func = READERS[max(found, key=len)].split(":")
    return getattr(importlib.import_module(mod), func)
