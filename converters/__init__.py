"""Converters: sources (implicit shapes, meshes, CAD, scans) to narrow-band grids.

Entry points are imported lazily, so ``import distmap.converters`` stays light:
``distmap.converters.mesh_to_sdf`` and ``distmap.converters.load_mesh`` come from
:mod:`distmap.converters.mesh`.
"""

_LAZY = {"mesh_to_sdf": "distmap.converters.mesh", "load_mesh": "distmap.converters.mesh"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'distmap.converters' has no attribute {name!r}")
