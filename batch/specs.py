"""Asset specifications: what one asset of a batch is, and the values a run records about it."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from types import MappingProxyType

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.atomic import atomic_path

#: Status of an asset's first task when it was split (never a final status).
_SPLIT = "split"
#: Hidden folder of the output folder that holds the parts of split assets.
PARTS_DIR = ".distmap-parts"
#: ``error_type`` of an asset the run refused to convert (status ``failed``).
REFUSED = "Refused"

#: Voxels across the largest extent of an asset when neither a voxel size nor a
#: resolution is given.
DEFAULT_RESOLUTION = 256
#: Version of the sidecar layout and of the key recipe; a change redoes every asset.
SIDECAR_VERSION = 1
THUMBNAIL_SIZE = 160
_SUMMARY_FILES = ("summary.json", "summary.csv", "summary.html")


class OutputFormat(StrEnum):
    """File format of each asset's grids."""

    VDB = "vdb"  #: OpenVDB (Houdini, Blender, OpenVDB tools); the default
    NVDB = "nvdb"  #: NanoVDB, for GPU renderers
    NPZ = "npz"  #: distmap's lossless NumPy archive
    NRRD = "nrrd"  #: dense NRRD of the surface grid's active box (small grids only)


class Status(StrEnum):
    """Outcome of one asset in one run."""

    CONVERTED = "converted"  #: converted and written in this run
    UP_TO_DATE = "up_to_date"  #: an earlier run's output has the same key; nothing done
    FAILED = "failed"  #: see ``error``; ``cached`` when an earlier run failed the same way


# -- asset specifications ---------------------------------------------------------
#: Converter options that may appear as top-level manifest fields or CSV columns.
CONVERTER_OPTIONS = ("sign", "interior", "repair", "iso", "label", "sigma", "exact", "method")
#: Options of the output codec.
EXPORT_OPTIONS = ("compression", "half")
_SPEC_FIELDS = ("path", "name", "voxel_size", "resolution", "half_width", "format", "output", "converter",
                "truth", "timeout", "options", "export")


@dataclass(frozen=True)
class AssetSpec:
    """One asset of a batch: where it is and how to convert it.

    Parameters
    ----------
    path : Path
        The source: a mesh, CAD file, scan (a file or a DICOM/TIFF folder), scene
        ``.toml`` or grid file.
    name : str
        Output base name (``NAME.vdb``, ``NAME.distmap.json``, ``NAME.png``); unique
        within a run.
    voxel_size : float, optional
        Voxel edge, in the model's units (or ``voxel_unit`` in ``options``). Exclusive
        with ``resolution``.
    resolution : int, optional
        Voxels across the largest extent of the asset's bounds; the default
        (:data:`DEFAULT_RESOLUTION`) applies when neither is given.
    half_width : float
        Band half-width in voxels (background = ``half_width * voxel_size``).
    format : OutputFormat
    output : str, optional
        Output file name in the output folder (default ``NAME.FORMAT``).
    options : mapping
        Converter options (``sign``, ``interior``, ``iso``, ...); refused per asset
        by the converter when they do not apply.
    export : mapping
        Codec options (``compression``, ``half`` for ``.vdb``).
    converter : str, optional
        ``"module:function"`` taking ``(path, *, voxel_size, half_width, **options)``
        and returning a GridSet, instead of the converter chosen by suffix. A module
        that also has ``bounds(path) -> (lo, hi)`` serves resolution requests.
    truth : Path, optional
        Ground truth for ``evaluate`` (default: the source itself).
    timeout : float, optional
        Seconds this asset may take (default: the run's timeout).
    refusal : str, optional
        Why the run will not convert this asset (set by :func:`collect_assets`: a
        build123d script the user did not allow, a manifest row repeating another);
        :func:`run_batch` records it as refused and converts the rest. Never read
        from a manifest.
    """

    path: Path
    name: str
    voxel_size: float | None = None
    resolution: int | None = None
    half_width: float = 3.0
    format: OutputFormat = OutputFormat.VDB
    output: str | None = None
    options: Mapping = field(default_factory=dict)
    export: Mapping = field(default_factory=dict)
    converter: str | None = None
    truth: Path | None = None
    timeout: float | None = None
    refusal: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))
        if self.output is not None:  # a CSV cell "7" arrives as a number
            object.__setattr__(self, "output", str(self.output))
        object.__setattr__(self, "format", coerce_choice(OutputFormat, self.format, "format"))
        if self.truth is not None:
            object.__setattr__(self, "truth", Path(self.truth))
        if self.voxel_size is not None and self.resolution is not None:
            raise InvalidInputError(f"{self.path}: give voxel_size or resolution, not both")
        if self.voxel_size is not None:
            v = float(self.voxel_size)
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"{self.path}: voxel_size must be a positive number, got {self.voxel_size!r}")
            object.__setattr__(self, "voxel_size", v)
        if self.resolution is not None:
            r = self.resolution
            if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 1 <= int(r) <= 1 << 20:
                raise InvalidInputError(f"{self.path}: resolution must be a whole number of voxels, got {r!r}")
            object.__setattr__(self, "resolution", int(r))
        hw = float(self.half_width)
        if not (math.isfinite(hw) and hw > 0):
            raise InvalidInputError(f"{self.path}: half_width must be a positive number of voxels, got {self.half_width!r}")
        object.__setattr__(self, "half_width", hw)
        if self.timeout is not None:
            t = float(self.timeout)
            if not (t > 0):
                raise InvalidInputError(f"{self.path}: timeout must be positive seconds, got {self.timeout!r}")
            object.__setattr__(self, "timeout", t)
        if not _SAFE_NAME.fullmatch(self.name):
            raise InvalidInputError(f"{self.path}: name must be letters, digits, '_', '-' or '.', got {self.name!r}")
        unknown = sorted(set(self.export) - set(EXPORT_OPTIONS))
        if unknown:
            raise InvalidInputError(f"{self.path}: unknown export options {unknown}; known: {list(EXPORT_OPTIONS)}")
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))
        object.__setattr__(self, "export", MappingProxyType(dict(self.export)))

    @property
    def output_name(self) -> str:
        return self.output or f"{self.name}.{self.format.value}"

    @property
    def sidecar_name(self) -> str:
        return f"{self.name}.distmap.json"

    @property
    def thumbnail_name(self) -> str:
        return f"{self.name}.png"

    @property
    def viewer_name(self) -> str:
        """The interactive normal-error viewer written with ``evaluate``."""
        return f"{self.name}.view.html"

    def settings(self) -> dict:
        """The settings that decide the output (what the key hashes, with the input)."""
        return {
            "voxel_size": self.voxel_size,
            "resolution": self.resolution,
            "half_width": self.half_width,
            "format": self.format.value,
            "output": self.output_name,
            "options": _jsonable(dict(self.options)),
            "export": _jsonable(dict(self.export)),
            "converter": self.converter,
        }

    def to_dict(self) -> dict:
        d = {"path": str(self.path), "name": self.name, **self.settings()}
        d["truth"] = None if self.truth is None else str(self.truth)
        d["timeout"] = self.timeout
        d["output"] = self.output
        return d

    @classmethod
    def from_dict(cls, data: Mapping) -> AssetSpec:
        d = dict(data)
        return cls(**{k: d[k] for k in _SPEC_FIELDS if k in d and d[k] is not None})


_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def safe_name(text: str) -> str:
    """A file and grid name Houdini, Blender and shells accept: ``[A-Za-z0-9_.-]``."""
    s = re.sub(r"[^A-Za-z0-9_.\-]+", "_", text).strip("._-")
    return s or "asset"


def replace_spec(spec: AssetSpec, **changes) -> AssetSpec:
    """A copy of a spec with some fields changed (clears the other of voxel_size / resolution)."""
    if changes.get("voxel_size") is not None:
        changes.setdefault("resolution", None)
    if changes.get("resolution") is not None:
        changes.setdefault("voxel_size", None)
    return replace(spec, **changes)


def _write_json(path: Path, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_jsonable(data), indent=2, default=str))


def output_path(out_dir, spec: AssetSpec) -> Path:
    """``OUTDIR/OUTPUT`` of an asset, checked to stay inside the output folder.

    Raises
    ------
    InvalidInputError
        If the asset's ``output`` is an absolute path, has a ``..`` part, names the
        folder itself or distmap's parts folder, or resolves outside ``out_dir``
        through a symbolic link already there (a linked sub-folder or file).
    """
    out = Path(out_dir)
    rel = Path(spec.output_name)
    why = None
    if rel.is_absolute() or rel.drive:
        why = "is an absolute path"
    elif ".." in rel.parts:
        why = "has a '..' part"
    elif not rel.parts:
        why = "names the output folder itself"
    elif rel.parts[0] == PARTS_DIR:
        why = f"is inside {PARTS_DIR}, the folder of split assets' parts"
    else:
        try:
            root, target = out.resolve(), (out / rel).resolve()
        except (OSError, RuntimeError) as exc:  # a symbolic-link loop
            why = f"cannot be resolved ({exc})"
        else:
            if target == root or not target.is_relative_to(root):
                why = f"resolves to {target} through a symbolic link, outside the output folder {root}"
    if why is not None:
        raise InvalidInputError(f"{spec.path}: output {spec.output_name!r} {why}; an output must be a relative "
                                "path inside the output folder (-o)")
    return out / rel
