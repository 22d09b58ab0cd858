"""Pick the reader or converter for an input path and the writer for an output path.

Each converter module exposes ``convert_file(path, *, voxel_size=None, half_width=3.0,
**options) -> GridSet``; each codec exposes ``read(path) -> GridSet`` and
``write(path, grids, **options)``. The tables map suffixes to ``module:function``
strings so heavy modules are imported only when used.
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

from distmap.errors import InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import check_input_file
from distmap.formats.grid import GridSet

__all__ = ["INPUT_KINDS", "OUTPUT_FORMATS", "input_kind", "convert_path", "write_path", "read_path"]

#: suffix -> (kind, "module:function")
INPUT_KINDS: dict[str, tuple[str, str]] = {
    ".toml": ("implicit", "distmap.converters.implicit:convert_file"),
    ".vdb": ("grid", "distmap.formats.vdb:read"),
    ".npz": ("grid", "distmap.formats.npz:read"),
    ".nvdb": ("grid", "distmap.formats.nvdb:read"),
    **{s: ("mesh", "distmap.converters.mesh:convert_file")
       for s in (".stl", ".obj", ".ply", ".off", ".glb", ".gltf", ".3mf")},
    **{s: ("cad", "distmap.converters.cad:convert_file")
       for s in (".step", ".stp", ".iges", ".igs", ".brep", ".brp", ".py")},
    **{s: ("scan", "distmap.converters.scan:convert_file")
       for s in (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mhd", ".mha", ".dcm",
                 ".tif", ".tiff", ".slc", ".raw")},
}

#: suffix -> "module:function"
OUTPUT_FORMATS: dict[str, str] = {
    ".vdb": "distmap.formats.vdb:write",
    ".npz": "distmap.formats.npz:write",
    ".nrrd": "distmap.formats.dense:write_nrrd",
    ".nii": "distmap.formats.dense:write_nifti",
    ".nii.gz": "distmap.formats.dense:write_nifti",
    ".nvdb": "distmap.formats.nvdb:write",
}


def _suffix(path: Path, table) -> str | None:
    name = path.name.lower()
    for s in sorted(table, key=len, reverse=True):
        if name.endswith(s):
            return s
    return None


def _load(target: str):
    mod, func = target.split(":")
    return getattr(importlib.import_module(mod), func)


def input_kind(path) -> str:
    """``implicit``, ``grid``, ``mesh``, ``cad`` or ``scan`` for an input path.

    A directory is a scan (a DICOM series or a TIFF stack).
    """
    p = Path(path)
    if p.is_dir():
        return "scan"
    s = _suffix(p, INPUT_KINDS)
    if s is None:
        known = ", ".join(sorted(INPUT_KINDS))
        raise UnsupportedFormatError(f"{p}: unknown input suffix; known: {known}")
    return INPUT_KINDS[s][0]


def convert_path(path, *, voxel_size=None, half_width: float | None = None, **options) -> GridSet:
    """Read or convert ``path`` into a :class:`GridSet`.

    ``voxel_size`` and ``half_width`` left as None mean the converter's (or the
    scene file's) own default. Options that the chosen converter does not take are
    refused, naming them.
    """
    p = Path(path)
    # Stat first, open nothing: a FIFO or a device is named for what it is, never read.
    check_input_file(p, allow_dir=True)
    kind = input_kind(p)
    target = "distmap.converters.scan:convert_file" if p.is_dir() else INPUT_KINDS[_suffix(p, INPUT_KINDS)][1]
    func = _load(target)
    if kind == "grid":
        extra = {k: v for k, v in options.items() if v is not None}
        if extra:
            raise InvalidInputError(f"{p}: options {sorted(extra)} do not apply to a grid file")
        return func(p)
    params = inspect.signature(func).parameters
    takes_any = any(v.kind is inspect.Parameter.VAR_KEYWORD for v in params.values())
    aliases = {"interior": "fill_interior"} if kind == "mesh" else {}
    unknown = [k for k, v in options.items()
               if v is not None and aliases.get(k, k) not in params and not takes_any]
    if unknown:
        raise InvalidInputError(f"{p}: options {sorted(unknown)} do not apply to {kind} input")
    kwargs = {k: v for k, v in options.items() if v is not None}
    if kind == "mesh" and "interior" in kwargs:
        # The mesh converter names OpenVDB's infinite interior band ``fill_interior``.
        interior = kwargs.pop("interior")
        if interior not in ("band", "fill"):
            raise InvalidInputError(f"{p}: interior must be 'band' or 'fill', got {interior!r}")
        kwargs["fill_interior"] = interior == "fill"
    if half_width is not None:
        kwargs["half_width"] = half_width
    return _with_unit(func(p, voxel_size=voxel_size, **kwargs), kind)


#: The length unit of a kind's world coordinates when its converter records none.
_KIND_UNIT = {"scan": "mm"}  # NIfTI, NRRD and DICOM spacings are millimetres


def _with_unit(grids: GridSet, kind: str) -> GridSet:
    """Every grid of a conversion says its length unit (metadata ``unit``; ``model``: the source's own)."""
    if all("unit" in g.metadata for g in grids.grids):
        return grids
    unit = _KIND_UNIT.get(kind, "model")
    out = [g if "unit" in g.metadata else g.replace(metadata={**g.metadata, "unit": unit}) for g in grids.grids]
    return GridSet(out, metadata=grids.metadata)


def read_path(path) -> GridSet:
    """Read a grid file (``.vdb``, ``.nvdb`` or ``.npz``)."""
    p = Path(path)
    if input_kind(p) != "grid":
        raise UnsupportedFormatError(f"{p}: not a grid file (.vdb, .nvdb or .npz)")
    return convert_path(p)


def write_path(path, grids: GridSet, **options) -> None:
    """Write ``grids`` to ``path`` with the codec its suffix names."""
    p = Path(path)
    s = _suffix(p, OUTPUT_FORMATS)
    if s is None:
        known = ", ".join(sorted(OUTPUT_FORMATS))
        raise UnsupportedFormatError(f"{p}: unknown output suffix; known: {known}")
    func = _load(OUTPUT_FORMATS[s])
    params = inspect.signature(func).parameters
    given = {k: v for k, v in options.items() if v is not None}
    unknown = sorted(k for k in given if k not in params)
    if unknown:
        raise InvalidInputError(f"{p}: options {unknown} do not apply to {s} output")
    func(p, grids, **given)
