"""Import heavy optional dependencies on demand, with a message naming the extra."""

from __future__ import annotations

import importlib
from types import ModuleType

from distmap.errors import MissingDependencyError

__all__ = ["optional_import"]


def optional_import(module: str, *, extra: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingDependencyError` naming the extra.

    Parameters
    ----------
    module : str
        Dotted module name, for example ``"trimesh"`` or ``"skimage.measure"``.
    extra : str
        The ``distmap`` extra that installs it, for example ``"mesh"``.

    Raises
    ------
    MissingDependencyError
        If the module cannot be imported.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(
            f"{module} is needed for this; install it with: pip install 'distmap[{extra}]'"
        ) from exc
