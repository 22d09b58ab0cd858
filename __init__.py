"""distmap: narrow-band signed distance grids from implicit shapes, meshes, CAD and scans.

Sign convention (stated once, used everywhere): negative inside, positive outside, as
OpenVDB level sets; distances in world units; band widths in voxels; ``ijk`` is index
space, ``xyz`` world space, and voxel centres sit at integer ``ijk``. Gibson's patent
(EP 0915434) uses positive inside; converters negate at that boundary.

The entry point: :func:`convert` a path, a mesh or a CAD shape into a :class:`GridSet`,
:func:`write` it (``.vdb``, ``.nvdb``, ``.npz``, NRRD, NIfTI) and :func:`read` it back;
:class:`Grid` is one sparse grid (``Grid.from_dense`` builds one from an array).
Everything heavy is imported on first use, so ``import distmap`` is cheap.

>>> import distmap, trimesh
>>> grids = distmap.convert(trimesh.creation.icosphere(), resolution=32)
>>> grids.surface.grid_class.value
'level_set'
"""

import os as _os
from typing import TYPE_CHECKING

# The kernels' OpenMP runtime reads these when it loads, which is after this package
# runs and before any kernel module's first import: idle threads sleep between parallel
# loops instead of spinning (batch workers and the serial numpy between kernels keep
# their CPU), and DISTMAP_THREADS, when set, is every loop's thread count.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if _os.environ.get("DISTMAP_THREADS", "").strip():
    _os.environ.setdefault("OMP_NUM_THREADS", _os.environ["DISTMAP_THREADS"].strip())

from distmap.errors import DistmapError  # noqa: E402

if TYPE_CHECKING:  # what the lazy names below resolve to, for type checkers
    from distmap.api import convert, read, write
    from distmap.formats.grid import Grid, GridSet

__version__ = "0.1.0"
__all__ = ["DistmapError", "Grid", "GridSet", "__version__", "convert", "read", "write"]

# name -> module; imported on first access (module __getattr__, PEP 562).
_LAZY = {
    "convert": "distmap.api",
    "read": "distmap.api",
    "write": "distmap.api",
    "Grid": "distmap.formats.grid",
    "GridSet": "distmap.formats.grid",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'distmap' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
