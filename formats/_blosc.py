"""The blosc codec for ``.vdb`` and ``.nvdb`` buffers, loaded without its package's import cost.

``import blosc`` runs the package's ``__init__``, which imports its own test suite
(``unittest``, and ``psutil`` where installed): tens of milliseconds on every command
that reads or writes a blosc file, against well under one for the compiled extension the
package wraps. So the extension module ``blosc.blosc_extension`` is loaded from the
installed package's folder on its own, and initialised as the package does (its
thread count, the GIL held).
If the installed package is laid out otherwise, the package itself is imported.
"""

from __future__ import annotations

import atexit
import importlib.machinery
import importlib.util
import os
from functools import cache
from pathlib import Path
from types import ModuleType

from distmap._deps import optional_import

__all__ = ["codec", "compress", "decompress", "SHUFFLE"]

#: blosc's byte-shuffle filter code (``blosc.SHUFFLE``).
SHUFFLE = 1


@cache
def codec() -> ModuleType:
    """The ``blosc.blosc_extension`` module (``compress``, ``decompress``, ``error``).

    Raises
    ------
    MissingDependencyError
        If blosc is not installed.
    """
    spec = importlib.util.find_spec("blosc")  # finds the package without running it
    folder = Path(spec.submodule_search_locations[0]) if spec and spec.submodule_search_locations else None
    found = sorted(folder.glob("blosc_extension*.so")) if folder is not None else []
    if len(found) != 1:
        return optional_import("blosc", extra="all").blosc_extension
    name = "blosc.blosc_extension"
    loader = importlib.machinery.ExtensionFileLoader(name, str(found[0]))
    ext_spec = importlib.util.spec_from_file_location(name, found[0], loader=loader)
    ext = importlib.util.module_from_spec(ext_spec)
    loader.exec_module(ext)
    ext.init()
    ext.set_releasegil(False)
    ext.set_nthreads(min(os.cpu_count() or 1, 8))
    atexit.register(ext.destroy)
    return ext


def compress(raw, *, typesize: int, clevel: int, cname: str, shuffle: int = SHUFFLE) -> bytes:
    """One blosc frame of ``raw`` (bytes-like)."""
    return codec().compress(raw, typesize, clevel, shuffle, cname)


def decompress(frame) -> bytes:
    """The bytes of one blosc frame; raises ``codec().error`` (or ValueError) when it is corrupt."""
    return codec().decompress(frame, False)
