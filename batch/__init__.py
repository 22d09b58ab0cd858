"""Batch conversion of asset libraries: manifests, resumable runs, sidecars, summaries.

A run turns SOURCES (folders, globs, TOML or CSV manifests) into a list of
:class:`AssetSpec`, keys each by a hash of its input file, its settings and the
converter code (:func:`code_fingerprint`), skips what an earlier run already
finished, and runs the rest on an executor:

* :class:`LocalExecutor` (the default): ``jobs`` worker processes on this machine.
  Each asset runs in a worker; the parent kills a worker that runs past the
  asset's timeout and replaces a worker that dies (a crash, the OOM killer), so one
  asset never takes the others down.
* :class:`DaskExecutor`: the same tasks on a ``dask.distributed`` cluster
  (``scheduler="tcp://host:8786"``). The output folder must be visible to every
  worker under the same path (a shared file system). Dask retries a task whose
  worker died on another worker and reports ``KilledWorker`` when that keeps
  happening; a task past its timeout is cancelled and its worker restarted.
* ``jobs=0``: in this process, without timeout or crash isolation (debugging).

Per asset (:func:`run_asset`, run in the worker): resolve the voxel size (a target
``resolution`` in voxels across the largest extent, from a cheap bounds read:
256 when nothing is given), estimate the memory the conversion needs and refuse it
over the limit, convert, write the grid file (``.vdb`` default, ``.nvdb``, ``.npz``,
dense ``.nrrd`` for small grids; written to a temporary file and renamed), render a
thumbnail and evaluate against the source when those are available and asked for,
and write ``NAME.distmap.json``: the sidecar with the settings, key, timings per
stage, grid summaries, active voxels, file size, diagnostics from the grid
metadata, warnings, the evaluator's summary and, for a failure, the error.

Resumable: an asset whose sidecar holds the same key, status ``converted`` and an
output file of the recorded size is *up to date* and skipped. A failure caused by
the input itself (:class:`~distmap.errors.InputError` other than a resource
limit: a corrupt file, an option that does not apply) is deterministic for that
key, so it is skipped too and reported as failed again; timeouts, dead workers,
resource limits and converter errors are retried on the next run (and ``retry``
times within a run). ``force=True`` redoes everything.

The run writes ``summary.json``, ``summary.csv`` (one row per asset) and
``summary.html`` (a table with thumbnails) into the output folder.

Asset libraries are untrusted. :func:`collect_assets` refuses a build123d script
(code) found by a folder walk or a glob unless ``allow_scripts``; one named on its
own or in a manifest row with ``script = true`` runs. :func:`run_batch` refuses an
output outside the output folder (:func:`output_path`) or on another file of the
run, records every refusal as a failure with ``error_type`` ``"Refused"`` and goes
on, and first sweeps the temporaries killed writers left
(:func:`sweep_stale_temporaries`). Workers end a script's whole process group when
stopped, and end themselves when the parent is gone.

Several machines (a shared folder, the same distmap install on each)::

    host-a$ dask scheduler --host 0.0.0.0 --port 8786
    host-b$ dask worker tcp://host-a:8786 --nworkers 4 --nthreads 1 --memory-limit 8GiB
    host-c$ dask worker tcp://host-a:8786 --nworkers 4 --nthreads 1 --memory-limit 8GiB
    host-a$ distmap batch /shared/assets -o /shared/out --scheduler tcp://host-a:8786

One thread per worker process: converters run their compiled kernels on OpenMP
threads themselves, and a timed-out task is ended by ending its worker process.

Split assets: an asset whose memory estimate is over the per-worker limit is not
refused but split (:mod:`distmap.converters.split`) when its converter takes
``ijk_box`` (implicit scenes, meshes, CAD parts and scans; grid files never, and
options a converter cannot clip, such as a scan's ``mc`` or ``edt`` method, are
refused with the reason): its first task plans leaf-aligned index boxes
that each fit the limit, one task per box converts that box into a part
(``OUTDIR/.distmap-parts/NAME-KEY/part-NNNN.npz``, lossless), and a last task
stitches the parts into one grid, writes it and the sidecar (``split``: the boxes,
the sign method, seconds per part) and removes the parts. The parts run on any
worker, local or Dask, in parallel. Every voxel's sign must be decided where it
lies for the parts to agree: a mesh's ``auto`` sign becomes ``winding`` when split
and ``flood`` is refused; a CAD part keeps its converter's ``auto``, which is decided
from the whole shape in every part.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import hashlib
import html
import io
import json
import logging
import math
import os
import re
import socket
import stat
import subprocess
import sys
import threading
import time
import tomllib
import traceback
import uuid
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from glob import glob, has_magic
from pathlib import Path
from types import MappingProxyType

import numpy as np

from distmap import __version__
from distmap.converters import registry
from distmap.errors import (
    ConversionError,
    FormatError,
    InputError,
    InvalidInputError,
    ResourceLimitError,
)
from distmap.formats._atomic import atomic_path, temporary_target

#: Status of an asset's first task when it was split (never a final status).
_SPLIT = "split"
#: Hidden folder of the output folder that holds the parts of split assets.
PARTS_DIR = ".distmap-parts"

__all__ = [
    "OutputFormat",
    "Status",
    "AssetSpec",
    "AssetRecord",
    "BatchResult",
    "DEFAULT_RESOLUTION",
    "collect_assets",
    "Origin",
    "SCRIPT_FIELD",
    "output_path",
    "sweep_stale_temporaries",
    "load_manifest",
    "load_config",
    "asset_key",
    "code_fingerprint",
    "file_digest",
    "probe_bounds",
    "resolve_voxel_size",
    "estimate_memory",
    "run_asset",
    "run_batch",
    "LocalExecutor",
    "DaskExecutor",
    "parse_bytes",
]

logger = logging.getLogger(__name__)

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


def _coerce(enum, value, name: str):
    try:
        return enum(value)
    except ValueError:
        valid = ", ".join(e.value for e in enum)
        raise InvalidInputError(f"{name} must be one of {valid}, got {value!r}") from None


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
        object.__setattr__(self, "format", _coerce(OutputFormat, self.format, "format"))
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


# -- manifests and sources ----------------------------------------------------------
def _merge(*layers: Mapping) -> dict:
    """Later layers win; setting voxel_size clears an earlier resolution and back."""
    out: dict = {}
    for layer in layers:
        for k, v in layer.items():
            if v is None:
                continue
            if k == "voxel_size":
                out.pop("resolution", None)
            elif k == "resolution":
                out.pop("voxel_size", None)
            if k in ("options", "export") and isinstance(v, Mapping):
                out[k] = {**out.get(k, {}), **v}
            else:
                out[k] = v
    return out


def _fields_to_spec(fields: Mapping, *, where: str) -> dict:
    """Split flat manifest fields into spec fields, converter options and export options."""
    spec, options, export = {}, {}, {}
    for k, v in fields.items():
        if v is None:
            continue
        if k == SCRIPT_FIELD:
            raise FormatError(f"{where}: '{SCRIPT_FIELD}' allows one asset row to run its build123d script; "
                              "give it in that [[asset]] row (or the CSV row), not as a default")
        if k == "options":
            if not isinstance(v, Mapping):
                raise FormatError(f"{where}: 'options' must be a table, got {type(v).__name__}")
            options.update(v)
        elif k == "export":
            if not isinstance(v, Mapping):
                raise FormatError(f"{where}: 'export' must be a table, got {type(v).__name__}")
            export.update(v)
        elif k in EXPORT_OPTIONS:
            export[k] = v
        elif k in _SPEC_FIELDS:
            spec[k] = v
        else:
            options[k] = v  # converter option (checked by the converter, per asset)
    if options:
        spec["options"] = options
    if export:
        spec["export"] = export
    return spec


def _parse_voxel_size(value, where: str) -> tuple[float, str | None]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value), None
    from distmap.units import parse_length

    return parse_length(str(value), name=f"{where}: voxel_size")


def _normalise(fields: Mapping, *, base: Path, where: str) -> dict:
    """Coerce one manifest row (TOML values or CSV strings) into spec fields."""
    spec = _fields_to_spec(fields, where=where)
    if "voxel_size" in spec and "resolution" in spec:
        raise InvalidInputError(f"{where}: give voxel_size or resolution, not both")
    if "path" in spec:
        p = Path(str(spec["path"])).expanduser()
        spec["path"] = p if p.is_absolute() else (base / p)
    if "truth" in spec:
        t = Path(str(spec["truth"])).expanduser()
        spec["truth"] = t if t.is_absolute() else (base / t)
    if "voxel_size" in spec:
        value, unit = _parse_voxel_size(spec["voxel_size"], where)
        spec["voxel_size"] = value
        if unit is not None:
            spec["options"] = {**spec.get("options", {}), "voxel_unit": unit}
    for k, conv in (("resolution", int), ("half_width", float), ("timeout", float)):
        if k in spec:
            try:
                v = spec[k]
                spec[k] = conv(float(v)) if conv is int and isinstance(v, str) else conv(v)
            except (TypeError, ValueError):
                raise InvalidInputError(f"{where}: {k} must be a number, got {spec[k]!r}") from None
    if "name" in spec:
        spec["name"] = str(spec["name"])
    return spec


def _csv_value(text: str):
    t = text.strip()
    if t == "":
        return None
    low = t.lower()
    if low in ("true", "yes"):
        return True
    if low in ("false", "no"):
        return False
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    return t


def load_config(path) -> dict:
    """Default settings from a TOML file's ``[defaults]`` table (or its top level).

    Raises
    ------
    FormatError
        If the file is not valid TOML.
    InvalidInputError
        If it does not exist.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InvalidInputError(f"{p}: no such config file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: invalid TOML ({exc})") from exc
    table = data.get("defaults", data)
    if not isinstance(table, Mapping):
        raise FormatError(f"{p}: [defaults] must be a table")
    return _normalise({k: v for k, v in table.items() if k != "asset"}, base=p.parent, where=str(p))


def is_manifest(path) -> bool:
    """True for a ``.csv`` file or a ``.toml`` file with ``[[asset]]`` tables."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        return True
    if p.suffix.lower() != ".toml" or not p.is_file():
        return False
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
        return False
    return isinstance(data.get("asset"), list)


#: Manifest row field that lets that row's build123d script (``path`` or ``truth``
#: ending in ``.py``) run: ``script = true`` (TOML) or a ``script`` column with
#: ``true``/``yes`` (CSV). Only per row: in ``[defaults]`` or a config it is an error.
SCRIPT_FIELD = "script"


def load_manifest(path) -> tuple[dict, list[dict]]:
    """Read a TOML or CSV manifest.

    TOML: an optional ``[defaults]`` table and ``[[asset]]`` tables, each with a
    ``path`` and any of ``name``, ``voxel_size`` (a number or ``"0.2mm"``),
    ``resolution``, ``half_width``, ``format``, ``output``, ``truth``, ``timeout``,
    ``converter``, converter options (``sign = "winding"``, or an ``options`` table)
    and codec options (``compression``, ``half``). CSV: a header row naming the same
    fields as columns; empty cells take the defaults. Relative paths are relative to
    the manifest's folder. A row's ``script = true`` (:data:`SCRIPT_FIELD`) lets
    :func:`collect_assets` run that row's build123d script; it is not part of the
    returned rows.

    Returns
    -------
    defaults : dict
    rows : list of dict
        Spec fields per asset, paths absolute.

    Raises
    ------
    FormatError
        If the manifest cannot be parsed, a row has no path, or ``script`` is not
        true or false.
    """
    defaults, rows = _read_manifest(path)
    return defaults, [row for _, _, row in rows]


def _script_flag(raw: Mapping, where: str) -> tuple[dict, bool]:
    """A manifest row without its ``script`` field, and whether that field is true."""
    row = dict(raw)
    flag = row.pop(SCRIPT_FIELD, None)
    if flag is None:
        return row, False
    if not isinstance(flag, bool):
        raise FormatError(f"{where}: '{SCRIPT_FIELD}' must be true or false, got {flag!r}")
    return row, flag


def _read_manifest(path) -> tuple[dict, list[tuple[str, bool, dict]]]:
    """:func:`load_manifest` with each row's place (``"lib.toml: asset 3"``) and script flag."""
    p = Path(path)
    base = p.parent.resolve()
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InvalidInputError(f"{p}: no such manifest") from None
    except UnicodeDecodeError as exc:
        raise FormatError(f"{p}: not a text manifest ({exc})") from exc
    if p.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None or "path" not in [f.strip() for f in reader.fieldnames]:
            raise FormatError(f"{p}: a CSV manifest needs a header row with a 'path' column")
        rows_raw = []
        for n, row in enumerate(reader, start=2):
            if None in row:
                raise FormatError(f"{p}: line {n} has more cells than the header")
            rows_raw.append((n, {k.strip(): v for k, v in ((k, _csv_value(v or "")) for k, v in row.items())
                                 if v is not None}))
        defaults = {}
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise FormatError(f"{p}: invalid TOML ({exc})") from exc
        assets = data.get("asset")
        if not isinstance(assets, list) or not assets:
            raise FormatError(f"{p}: expected one or more [[asset]] tables")
        defaults = _normalise(data.get("defaults", {}), base=base, where=f"{p} [defaults]")
        rows_raw = list(enumerate(assets, start=1))
    rows = []
    for n, raw in rows_raw:
        where = f"{p}: {'line' if p.suffix.lower() == '.csv' else 'asset'} {n}"
        if not isinstance(raw, Mapping) or not raw.get("path"):
            raise FormatError(f"{where} has no 'path'")
        fields, script = _script_flag(raw, where)
        rows.append((where, script, _normalise(fields, base=base, where=where)))
    return defaults, rows


def _walk(folder: Path, exclude: Sequence[Path]) -> list[Path]:
    """Asset paths under ``folder``: known input files, DICOM series and TIFF stacks as folders."""
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(folder):
        d = Path(dirpath)
        dirnames[:] = sorted(n for n in dirnames if not n.startswith(".")
                             and not any(_same(d / n, e) for e in exclude))
        files = sorted(f for f in filenames if not f.startswith("."))
        lower = [f.lower() for f in files]
        dcm = [f for f in lower if f.endswith(".dcm")]
        tif = [f for f in lower if f.endswith((".tif", ".tiff"))]
        if d != folder and (len(dcm) >= 2 or (len(tif) >= 2 and len(tif) == len(files))):
            found.append(d)  # one series or stack is one asset
            dirnames[:] = []
            continue
        companions = registry.companions()
        stems_with_header = {f.rsplit(".", 1)[0] for f in lower if f.endswith(tuple(companions))}
        data_suffixes = tuple(sorted({x for data in companions.values() for x in data}))
        for f, low in zip(files, lower):
            path = d / f
            if registry.suffix_of(path) is None:
                continue
            if low.endswith(data_suffixes) and low.rsplit(".", 1)[0] in stems_with_header:
                continue  # data file of a .mhd / .nhdr header next to it
            if is_manifest(path):
                continue
            found.append(path)
    return found


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _unique_names(rows: list[dict]) -> None:
    """Give each row a unique, safe name (stem; on a clash stem plus suffix, then a count)."""
    taken: set[str] = set()
    explicit = [r for r in rows if r.get("name")]
    for r in explicit:
        if r["name"] in taken:
            raise InvalidInputError(f"two assets are both named {r['name']!r}; names must be unique")
        taken.add(r["name"])

    def stem(p: Path) -> str:
        return safe_name(p.name.split(".")[0] if p.is_file() else p.name)

    stems: dict[str, int] = {}
    for r in rows:
        if not r.get("name"):
            s = stem(Path(r["path"]))
            stems[s] = stems.get(s, 0) + 1
    for r in rows:
        if r.get("name"):
            continue
        p = Path(r["path"])
        cand = stem(p)
        if stems[cand] > 1 and p.is_file():
            cand = f"{cand}_{safe_name(p.name.split('.', 1)[1].replace('.', '_'))}"
        n, base = 2, cand
        while cand in taken:
            cand = f"{base}_{n}"
            n += 1
        taken.add(cand)
        r["name"] = cand


def collect_assets(sources: Iterable, *, defaults: Mapping | None = None, overrides: Mapping | None = None,
                   exclude: Iterable = (), allow_scripts: bool = False) -> list[AssetSpec]:
    """Turn folders, globs, files and manifests into asset specifications.

    Parameters
    ----------
    sources : iterable of path-like or str
        Folders (walked recursively: every file with a known input suffix, a folder
        of DICOM files or of TIFF slices as one scan, ``.raw`` files beside their
        ``.mhd`` header skipped, hidden files skipped), glob patterns, single files,
        or manifests (``.csv``, or ``.toml`` with ``[[asset]]`` tables).
    defaults : mapping, optional
        Settings for every asset (a config file's ``[defaults]``); a manifest's own
        defaults and rows override them.
    overrides : mapping, optional
        Settings that override everything, manifest rows included (the command
        line's ``--voxel-size``, ``--resolution``, ``--format``...).
    exclude : iterable of path-like
        Folders not to walk (the output folder).
    allow_scripts : bool
        Let every build123d script (a ``.py`` ``path`` or ``truth``) run. Without
        it a script runs only when it is a source of its own (a file named in
        ``sources``, not found by a folder walk or a glob) or its manifest row says
        ``script = true``; any other script is returned with a ``refusal`` (the run
        records it as refused: scripts are code, not assets).

    Returns
    -------
    list of AssetSpec
        In source order, names unique. A file found by several folder walks, globs,
        names, or by a manifest and one of those, is one asset with the first one's
        settings. Manifest rows naming the same file (however the path is spelled:
        ``a/x.obj``, ``a/../a/x.obj``, a symbolic link) are an asset each when they
        differ in any other field; a row identical to an earlier one comes back
        with a ``refusal`` naming both rows.

    Raises
    ------
    InvalidInputError
        If a source does not exist, a glob matches nothing, nothing is found, or a
        setting is invalid.
    FormatError
        If a manifest cannot be read.
    """
    base_defaults = _normalise(defaults or {}, base=Path.cwd(), where="defaults") if defaults else {}
    over = _normalise(overrides or {}, base=Path.cwd(), where="overrides") if overrides else {}
    exclude = [Path(e) for e in exclude]
    rows: list[_Row] = []
    by_path: dict[Path, list[_Row]] = {}

    def add(fields: dict, origin: _Origin) -> None:
        p = Path(fields["path"]).resolve()
        row = _Row({**fields, "path": p}, origin)
        for earlier in by_path.get(p, ()):
            rows_of_manifests = origin.kind == earlier.origin.kind == Origin.MANIFEST
            if rows_of_manifests and earlier.fields != row.fields:
                continue  # another asset made from the same file
            if rows_of_manifests:
                row.refusal = (f"{origin.where} repeats {earlier.origin.where}: both name {p} with the same "
                               "settings; remove the row, or give it its own name or settings to convert it again")
                break
            # The same file from two walks, globs or names, or a manifest and one of those: one
            # asset with the first one's settings, allowed to run as a script if either allows it.
            earlier.origin = max(earlier.origin, origin, key=lambda o: o.runs_scripts)
            return
        by_path.setdefault(p, []).append(row)
        rows.append(row)

    for src in sources:
        text = str(src)
        paths = [Path(m) for m in sorted(glob(text, recursive=True))] if has_magic(text) else [Path(text)]
        if not paths:
            raise InvalidInputError(f"{text}: the pattern matches nothing")
        for p in paths:
            if not p.exists():
                raise InvalidInputError(f"{p}: no such file or folder")
            if p.is_file() and is_manifest(p):
                mdef, mrows = _read_manifest(p)
                for where, script, r in mrows:
                    add(_merge(base_defaults, mdef, r, over), _Origin(Origin.MANIFEST, where, script))
            elif p.is_dir() and not _looks_like_series(p):
                for f in _walk(p, exclude):
                    add(_merge(base_defaults, {"path": f}, over), _Origin(Origin.FOLDER, f"found in folder {p}"))
            elif has_magic(text):
                add(_merge(base_defaults, {"path": p}, over), _Origin(Origin.GLOB, f"matched by {text!r}"))
            else:
                add(_merge(base_defaults, {"path": p}, over), _Origin(Origin.NAMED, "named on its own", True))
    if not rows:
        raise InvalidInputError("no assets found in " + ", ".join(str(s) for s in sources))
    for r in rows:
        if not Path(r.fields["path"]).exists():
            raise InvalidInputError(f"{r.fields['path']}: no such file or folder (listed in a manifest)")
    fields = [r.fields for r in rows]
    _unique_names(fields)
    specs = []
    for r, f in zip(rows, fields):
        spec = AssetSpec(**{k: v for k, v in f.items() if k in _SPEC_FIELDS})
        refusal = r.refusal or _script_refusal(spec, r.origin, allow_scripts=allow_scripts)
        specs.append(replace(spec, refusal=refusal) if refusal else spec)
    return specs


class Origin(StrEnum):
    """How :func:`collect_assets` found an asset (decides whether its script may run)."""

    NAMED = "named"  #: a file given on its own: the user named it
    MANIFEST = "manifest"  #: a manifest row (its script runs with ``script = true``)
    FOLDER = "folder"  #: found by walking a folder
    GLOB = "glob"  #: matched by a glob pattern


@dataclass
class _Origin:
    kind: Origin
    where: str  #: for messages: "lib.toml: asset 3", "found in folder assets"
    runs_scripts: bool = False  #: named on its own, or a manifest row with script = true


@dataclass
class _Row:
    fields: dict
    origin: _Origin
    refusal: str | None = None


#: Suffix of the sources that are code: build123d scripts, run by the CAD converter.
SCRIPT_SUFFIX = ".py"


def _script_refusal(spec: AssetSpec, origin: _Origin, *, allow_scripts: bool) -> str | None:
    """Why an asset's code may not run, or None (no code, or allowed).

    Code is a build123d script (the asset or its ``truth``) and a manifest's
    ``converter = "module:function"``.
    """
    if allow_scripts or origin.runs_scripts:
        return None
    if spec.converter and origin.kind is Origin.MANIFEST:
        # ``module:function`` is code too: importing the module runs it, and a module
        # beside the manifest is on the import path of a `python -m distmap` run.
        return (f"converter {spec.converter!r} names code, not an asset (listed in {origin.where} without "
                f"{SCRIPT_FIELD} = true); distmap imports a manifest's converter only in a row with "
                f"{SCRIPT_FIELD} = true, or with --allow-scripts (allow_scripts=True)")
    # A custom converter reads its path itself; the evaluator runs a .py truth as a script.
    scripts = [p for p in ((None if spec.converter else spec.path), spec.truth)
               if p is not None and p.suffix.lower() == SCRIPT_SUFFIX and p.is_file()]
    if not scripts:
        return None
    how = {Origin.FOLDER: origin.where, Origin.GLOB: origin.where,
           Origin.MANIFEST: f"listed in {origin.where} without {SCRIPT_FIELD} = true"}.get(origin.kind, origin.where)
    return (f"{scripts[0]} is a build123d script, which is code, not an asset ({how}); distmap runs a script "
            f"only when it is named on its own, in a manifest row with {SCRIPT_FIELD} = true, or with "
            "--allow-scripts (allow_scripts=True)")


def _looks_like_series(p: Path) -> bool:
    """A folder given directly that is one scan (DICOM files or TIFF slices only)."""
    files = [f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")]
    if not files or any(f.is_dir() for f in p.iterdir() if not f.name.startswith(".")):
        return False
    low = [f.name.lower() for f in files]
    return all(n.endswith(".dcm") for n in low) or all(n.endswith((".tif", ".tiff")) for n in low)


# -- keys ---------------------------------------------------------------------------
def file_digest(path) -> str:
    """SHA-256 of an input: a file's bytes; a folder's relative names and bytes.

    A ``.mhd`` or ``.nhdr`` header also hashes the other files of its folder (its
    detached data).
    """
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.is_file())
    elif p.suffix.lower() in registry.companions():
        files = [p] + sorted(f for f in p.parent.iterdir() if f.is_file() and f != p)
    else:
        files = [p]
    for f in files:
        h.update(str(f.relative_to(p if p.is_dir() else p.parent)).encode() + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


#: Parts of the package whose source a conversion runs: the converters, the formats
#: and the top-level modules (``tests/``, ``bench/`` and ``render/`` are not hashed;
#: the renderer only draws thumbnails and evaluates).
CODE_FOLDERS = ("converters", "formats", "batch")


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 of the source that converts an asset, computed once per process.

    Hashes the relative name and bytes of every ``.py`` file of ``converters/``,
    ``formats/`` and the package's top level, so a changed converter changes
    every :func:`asset_key` and a re-run converts again instead of calling the old
    output up to date. Edits made after the first call in a process are not seen
    by that process.
    """
    return source_fingerprint(Path(__file__).resolve().parents[1])  # distmap/, above batch/


def source_fingerprint(root) -> str:
    """:func:`code_fingerprint` of the package tree at ``root`` (not cached)."""
    root = Path(root)
    files = sorted(root.glob("*.py"))
    for folder in CODE_FOLDERS:
        files += sorted((root / folder).rglob("*.py"))
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def asset_key(spec: AssetSpec, *, digest: str | None = None, evaluate: bool = False) -> str:
    """The key of an asset's output: a hash of its input, settings, distmap's version
    and the converter code (:func:`code_fingerprint`)."""
    blob = json.dumps({
        "input": digest if digest is not None else file_digest(spec.path),
        "settings": spec.settings(),
        "evaluate": bool(evaluate),
        "distmap": __version__,
        "code": code_fingerprint(),
        "sidecar": SIDECAR_VERSION,
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


# -- bounds, voxel size, memory -----------------------------------------------------
def _record(spec: AssetSpec):
    """The converter record of an asset: its own converter's, or the one its path's suffix names."""
    return registry.custom_record(spec.converter) if spec.converter else registry.record_for(spec.path)


def probe_bounds(path, kind: str, *, converter: str | None = None,
                 unit: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World bounds ``(lo, hi)`` of a source, read as cheaply as its format allows.

    The ``bounds`` function of the converter's record (``converter``'s module's
    ``bounds(path)`` for a custom converter): a mesh's vertices, a CAD model's exact
    box, a scan's index box through its affine, a scene's shape bounds. ``unit``
    (converters whose record has a ``unit``, CAD): the bounds in that unit, as the
    converter converts with the same ``unit``; None keeps the file's own.

    Raises
    ------
    InvalidInputError
        If the bounds of this kind of source cannot be probed (give a voxel size).
    FormatError
        If the file holds no geometry.
    """
    p = Path(path)
    rec = registry.custom_record(converter) if converter else registry.record_of_kind(kind)
    if rec is None or rec.bounds is None:
        raise InvalidInputError(f"{p}: cannot read the bounds of a {kind} source; give a voxel_size")
    lo, hi = rec.load("bounds")(p, unit=unit) if rec.unit is not None else rec.load("bounds")(p)
    return np.asarray(lo, float), np.asarray(hi, float)


def resolve_voxel_size(spec: AssetSpec, kind: str) -> tuple[float | None, dict]:
    """Voxel size for an asset, and what was used to find it.

    An explicit ``voxel_size`` is returned as is; otherwise the largest extent of
    :func:`probe_bounds` divided by ``resolution`` (default
    :data:`DEFAULT_RESOLUTION`). Grid files keep their own voxels (``None``).
    """
    if spec.voxel_size is not None:
        return spec.voxel_size, {"voxel_size_from": "given"}
    if kind == "grid":
        return None, {"voxel_size_from": "grid file"}
    res = spec.resolution or DEFAULT_RESOLUTION
    lo, hi = probe_bounds(spec.path, kind, converter=spec.converter, unit=cad_unit(spec, kind))
    extent = float(np.max(hi - lo))
    if not (math.isfinite(extent) and extent > 0):
        raise FormatError(f"{spec.path}: bounds {lo.tolist()} .. {hi.tolist()} have no extent")
    how = {"voxel_size_from": f"resolution {res}", "resolution": res, "bounds": [lo.tolist(), hi.tolist()]}
    return extent / res, how


def cad_unit(spec: AssetSpec, kind: str) -> str | None:
    """The unit an asset converts in: its ``unit`` option, else its record's (CAD: mm).

    None: the file's own (``unit = "model"``), or a kind without a unit policy. A batch
    of STEP files in inches, centimetres and millimetres comes out at one scale.
    """
    rec = None if spec.converter else registry.record_of_kind(kind)
    if rec is None or rec.unit is None:
        return None
    unit = spec.options.get("unit") or rec.unit
    return None if unit == "model" else unit


def estimate_memory(kind: str, *, extent, voxel_size: float, half_width: float, input_bytes: int = 0) -> int:
    """A rough upper estimate of a conversion's working set, bytes.

    The band of a closed surface inside the asset's box is at most the box's surface
    area (voxels) times ``2 * half_width + 1``, doubled for surfaces that fold, and
    rounded up to 8^3 leaves; each band voxel costs about 32 bytes while converting
    (float32 value and mask, float64 working arrays). Scans also hold the input
    volume as float32 plus filter and spline copies (about 16 bytes a voxel, from
    ``input_bytes`` at one byte a voxel as a floor). Grid files: 8 times their size.
    """
    if kind == "grid":
        return int(8 * input_bytes)
    n = np.ceil(np.asarray(extent, float) / voxel_size) + 2 * half_width + 2
    area = 2.0 * (n[0] * n[1] + n[1] * n[2] + n[0] * n[2])
    band = 2.0 * area * (2 * half_width + 1)
    band = min(band, float(np.prod(n)))
    leaf_voxels = band * 2.0  # partly filled 8^3 blocks
    total = leaf_voxels * 32.0
    if kind == "scan":
        total += 16.0 * max(float(np.prod(n)), float(input_bytes))
    return int(total)


def _total_memory() -> int:
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8 * 2**30


_BYTES = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?i?b?)\s*$", re.IGNORECASE)


def parse_bytes(text) -> int:
    """``"4GiB"``, ``"512MB"``, ``"2e9"`` or a number of bytes -> int."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        v = float(text)
    else:
        m = _BYTES.match(str(text))
        if m is None:
            try:
                v = float(str(text))
            except ValueError:
                raise InvalidInputError(f"expected a size such as 4GiB or 512MB, got {text!r}") from None
        else:
            unit = m.group(2).lower().rstrip("b")
            scale = {"": 1, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12,
                     "ki": 2**10, "mi": 2**20, "gi": 2**30, "ti": 2**40}.get(unit)
            if scale is None:
                raise InvalidInputError(f"unknown size unit in {text!r}")
            v = float(m.group(1)) * scale
    if not (math.isfinite(v) and v > 0):
        raise InvalidInputError(f"a size must be positive, got {text!r}")
    return int(v)


# -- one asset (runs in a worker) ---------------------------------------------------
AssetRecord = dict
"""The sidecar of one asset (a JSON object); see :func:`run_asset`."""


class _Capture(logging.Handler):
    """distmap's warnings logged by this thread (a Dask worker runs several assets at once)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.messages: list[str] = []

    def emit(self, record):
        if record.thread == self.thread:
            self.messages.append(f"{record.name}: {record.getMessage()}")


def _peak_rss_mib() -> float | None:
    try:
        import resource

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return round(kb / 1024.0 if sys.platform != "darwin" else kb / 2**20, 1)
    except (ImportError, OSError):
        return None


def _write_json(path: Path, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_jsonable(data), indent=2, default=str))


def _thumbnail(grids, out: Path, size: int) -> str:
    """Render a thumbnail with the reference renderer; the file's name."""
    from distmap.render import render_grid, write_png

    image = render_grid(grids, size=(size, size))
    write_png(out, image)
    return out.name


def _evaluate(surface, truth: Path, samples: int, viewer: Path | None = None) -> dict:
    """The evaluator's summary of ``surface`` against ``truth``; the error viewer written to ``viewer``."""
    # distmap.render.evaluate is also a submodule name, so ask the submodule for the function.
    from distmap.render.evaluate import evaluate
    from distmap.render.truth import truth_from_source

    # A CAD truth is read in the unit the grid was converted to.
    tr = truth_from_source(truth, unit=surface.metadata.get("unit"))
    result = evaluate(surface, tr, samples=samples)
    if viewer is not None:
        from distmap.render.view import write_error_viewer_html

        write_error_viewer_html(surface, tr, result, viewer)
    return result.to_dict()


def run_asset(spec: AssetSpec, out_dir, *, key: str, evaluate: bool = False, thumbnails: bool = True,
              memory_limit: int | None = None, attempt: int = 1, samples: int = 5000, split: bool = True,
              thumbnail_size: int = THUMBNAIL_SIZE, default_resolution: int | None = DEFAULT_RESOLUTION,
              parts: Mapping | None = None) -> AssetRecord:
    """Convert one asset, write its grid file, thumbnail and sidecar; return the sidecar.

    Every exception of the conversion is caught here and recorded with the asset
    (type, message, traceback): in a batch one asset's failure, whatever its cause,
    must not stop the others. Nothing is printed.

    Parameters
    ----------
    spec : AssetSpec
    out_dir : path-like
    key : str
        The asset's key (:func:`asset_key`), stored in the sidecar.
    evaluate : bool
        Evaluate the surface against ``spec.truth`` (default: the source) with
        :func:`distmap.render.evaluate`, when that exists.
    thumbnails : bool
        Render ``NAME.png`` with :func:`distmap.render.render_grid`, when that exists.
    memory_limit : int, optional
        Bytes one worker may use; an asset whose :func:`estimate_memory` is over it
        is planned as a split (status ``"split"``, the plan in ``split``; the run
        converts the parts) when ``split`` and its converter allow, and otherwise
        fails with :class:`ResourceLimitError` before converting.
    attempt : int
        Which try this is (recorded).
    samples : int
        Evaluator sample points.
    split : bool
        Allow splitting an asset over ``memory_limit`` (else it is refused).
    thumbnail_size : int
        Pixels across the thumbnail.
    default_resolution : int or None
        Voxels across an asset that gives neither voxel size nor resolution; None
        leaves the voxel size to the converter (a scene's own, a scan's spacing).
    parts : mapping, optional
        Internal: the plan and part files of a split asset, to stitch instead of
        converting.

    Returns
    -------
    dict
        The sidecar: ``name``, ``source``, ``kind``, ``status``, ``key``, ``settings``,
        ``voxel_size``, ``stages`` (seconds per stage), ``seconds``, ``active_voxels``,
        ``grids`` (summaries), ``file_bytes``, ``output``, ``thumbnail``,
        ``diagnostics`` (grid metadata), ``warnings``, ``evaluation``,
        ``peak_rss_mib``, ``worker``, ``attempt`` and, on failure, ``error``,
        ``error_type``, ``deterministic``, ``traceback``. A spec with a ``refusal``
        is not converted: its sidecar says why (``error_type`` ``"Refused"``).
    """
    out = Path(out_dir)
    if spec.refusal:
        return _refused_record(spec, out, spec.refusal)
    rec: dict = {
        "name": spec.name, "source": str(spec.path), "status": Status.FAILED.value, "key": key,
        "settings": spec.settings(), "spec": spec.to_dict(), "stages": {}, "warnings": [],
        "worker": f"{socket.gethostname()}:{os.getpid()}", "attempt": attempt,
        "distmap": __version__, "code": code_fingerprint(), "sidecar_version": SIDECAR_VERSION,
        "started": time.time(),
    }
    capture = _Capture()
    root = logging.getLogger("distmap")
    root.addHandler(capture)
    stages = rec["stages"]
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                rec["status"] = _run_stages(spec, out, rec, stages, evaluate=evaluate, thumbnails=thumbnails,
                                            memory_limit=memory_limit, samples=samples, split=split,
                                            thumbnail_size=thumbnail_size, parts=parts,
                                            default_resolution=default_resolution)
            except Exception as exc:  # noqa: BLE001 - isolation: record any failure with the asset
                rec["error"] = f"{type(exc).__name__}: {exc}"
                rec["error_type"] = type(exc).__name__
                rec["deterministic"] = isinstance(exc, InputError) and not isinstance(exc, ResourceLimitError)
                rec["traceback"] = traceback.format_exc()
        rec["warnings"] += [f"{w.category.__name__}: {w.message}" for w in caught]
    finally:
        root.removeHandler(capture)
    rec["warnings"] = capture.messages + rec["warnings"]
    if "error" in rec:
        logger.warning("%s failed: %s", spec.path, rec["error"])
    rec["seconds"] = round(sum(stages.values()), 6)
    rec["peak_rss_mib"] = _peak_rss_mib()
    rec["finished"] = time.time()
    _write_json(out / spec.sidecar_name, rec)
    return rec


def _run_stages(spec: AssetSpec, out: Path, rec: dict, stages: dict, *, evaluate, thumbnails, memory_limit,
                samples, split, thumbnail_size, parts, default_resolution) -> str:
    """The stages of one asset; returns its status (``converted``, or ``split`` with the plan)."""
    from distmap.converters.dispatch import write_path

    if parts is not None:
        grids = _stitch_parts(spec, out, rec, stages, parts)
    else:
        grids = _convert(spec, rec, stages, memory_limit=memory_limit, split=split,
                         default_resolution=default_resolution)
        if isinstance(grids, SplitPlan):
            rec["split"] = grids.to_dict()
            return _SPLIT
    surface = grids.surface if any(g.grid_class.value == "level_set" for g in grids.grids) else grids.grids[0]
    rec["voxel_size"] = float(surface.voxel_size)
    rec["grids"] = [_grid_summary(g) for g in grids.grids]
    rec["active_voxels"] = int(surface.active_voxels)
    rec["leaf_count"] = int(surface.leaf_count)
    rec["diagnostics"] = {"file": _jsonable(dict(grids.metadata)),
                          **{g.name: _jsonable(dict(g.metadata)) for g in grids.grids}}
    t = time.perf_counter()
    target_path = output_path(out, spec)
    write_path(target_path, grids, **dict(spec.export))
    stages["write_s"] = time.perf_counter() - t
    rec["output"] = spec.output_name
    rec["file_bytes"] = target_path.stat().st_size
    if parts is not None:  # the grid is written: its parts are no longer needed
        import shutil

        shutil.rmtree(out / parts["folder"], ignore_errors=True)
        with contextlib.suppress(OSError):  # the last split asset takes the folder with it
            (out / PARTS_DIR).rmdir()
    if thumbnails:
        t = time.perf_counter()
        rec["thumbnail"] = _thumbnail(grids, out / spec.thumbnail_name, thumbnail_size)
        stages["thumbnail_s"] = time.perf_counter() - t
    if evaluate:
        t = time.perf_counter()
        truth = spec.truth or spec.path
        rec["evaluation"] = _evaluate(surface, truth, samples, out / spec.viewer_name)
        rec["viewer"] = spec.viewer_name
        stages["evaluate_s"] = time.perf_counter() - t
    return Status.CONVERTED.value


def _convert(spec: AssetSpec, rec: dict, stages: dict, *, memory_limit, split, default_resolution):
    """Bounds, voxel size, memory estimate and conversion: the grids, or the plan of a split."""
    from distmap.converters.dispatch import convert_with
    from distmap.converters.registry import Sizing
    from distmap.formats._safe_io import check_input_file

    if not spec.path.exists():
        raise InvalidInputError(f"{spec.path}: no such file or folder")
    record = _record(spec)
    kind = record.kind
    rec["kind"] = kind
    input_bytes = (sum(f.stat().st_size for f in spec.path.rglob("*") if f.is_file())
                   if spec.path.is_dir() else spec.path.stat().st_size)
    rec["input_bytes"] = input_bytes
    t = time.perf_counter()
    options = {k: v for k, v in spec.options.items() if v is not None}
    if cad_unit(spec, kind) is not None:
        options["unit"] = cad_unit(spec, kind)
    bounds = None
    if kind == "grid":
        voxel_size, how = None, {"voxel_size_from": "grid file"}
    elif spec.voxel_size is None and spec.resolution is None and default_resolution is None:
        voxel_size, how = None, {"voxel_size_from": "the converter's default"}
    elif spec.voxel_size is None and record.sizing is Sizing.CONVERTER:
        # The converter sizes its voxels itself (it knows its own scale options).
        res = spec.resolution or default_resolution
        voxel_size, how = None, {"voxel_size_from": f"resolution {res} (by the converter)", "resolution": res}
        options["resolution"] = res
    else:
        given = spec.resolution is not None or spec.voxel_size is not None
        voxel_size, how = resolve_voxel_size(spec if given else replace(spec, resolution=default_resolution), kind)
        bounds = how.get("bounds")
        if "voxel_unit" in how and "voxel_unit" not in options:
            options["voxel_unit"] = how["voxel_unit"]
    if bounds is None and kind != "grid" and memory_limit is not None:
        with contextlib.suppress(InvalidInputError):  # unprobeable kinds go without an estimate
            bounds = [b.tolist() for b in probe_bounds(spec.path, kind, converter=spec.converter,
                                                       unit=cad_unit(spec, kind))]
            how["bounds"] = bounds
    stages["bounds_s"] = time.perf_counter() - t
    rec.update(how)
    rec["voxel_size"] = voxel_size
    need = None
    if kind == "grid":
        need = estimate_memory("grid", extent=(0, 0, 0), voxel_size=1.0, half_width=spec.half_width,
                               input_bytes=input_bytes)
    elif bounds is not None:
        lo, hi = (np.asarray(v, float) for v in bounds)
        h = voxel_size if voxel_size is not None else float(np.max(hi - lo)) / how["resolution"]
        if h > 0:
            need = estimate_memory(kind, extent=hi - lo, voxel_size=h, half_width=spec.half_width,
                                   input_bytes=input_bytes)
    rec["memory_estimate_bytes"] = need
    if memory_limit is not None and need is not None and need > memory_limit:
        t = time.perf_counter()
        plan = _split_plan(spec, record, options, bounds=bounds, voxel_size=voxel_size, how=how,
                           need=need, limit=memory_limit, allowed=split)
        stages["plan_s"] = time.perf_counter() - t
        return plan
    t = time.perf_counter()
    if not spec.converter:
        check_input_file(spec.path, allow_dir=True)
    grids = convert_with(record, spec.path, voxel_size=voxel_size, half_width=spec.half_width, options=options)
    stages["convert_s"] = time.perf_counter() - t
    return grids


#: Fields of a split asset's first record that its stitching record keeps.
_PLAN_FIELDS = ("kind", "input_bytes", "voxel_size_from", "resolution", "bounds", "voxel_unit",
                "memory_estimate_bytes")


@dataclass(frozen=True)
class SplitPlan:
    """Leaf-aligned index boxes that convert an asset over the memory limit part by part.

    Attributes
    ----------
    voxel_size : float
        The whole conversion's, world units; every part converts with it.
    options : dict
        The converter options every part converts with (a mesh's ``auto`` sign made ``winding``).
    sign : str
        How signs are decided, for the sidecar.
    limit_bytes : int
    index_box : list
        ``[lo, hi]`` inclusive index box of the whole conversion.
    boxes : list
        ``[lo, hi]`` of each part, in order.
    part_estimate_bytes : int
        The largest part's memory estimate.
    """

    voxel_size: float
    options: dict
    sign: str
    limit_bytes: int
    index_box: list
    boxes: list
    part_estimate_bytes: int

    def to_dict(self) -> dict:
        """The sidecar's ``split`` (before the parts ran)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _split_plan(spec: AssetSpec, record, options: Mapping, *, bounds, voxel_size, how, need: int,
                limit: int, allowed: bool) -> SplitPlan:
    """Leaf-aligned index boxes for an asset over the memory limit, or why it cannot be split.

    Raises
    ------
    ResourceLimitError
        If splitting is off, the converter cannot convert one box, the voxel size is
        given in another unit, the sign method is not decided voxel by voxel, or even
        the smallest boxes are over the limit.
    """
    from distmap.converters.split import conversion_box, plan_boxes

    kind = record.kind
    over = (f"{spec.path}: converting needs about {need / 2**20:,.0f} MiB, over the limit of "
            f"{limit / 2**20:,.0f} MiB per worker")
    if not allowed:
        raise ResourceLimitError(f"{over}; give a larger voxel size or a smaller resolution (splitting is off)")
    if record.split is None:
        raise ResourceLimitError(
            f"{over}, and the {kind} converter cannot convert one index box (it takes no ijk_box), so the asset "
            "cannot be split across workers; give a larger voxel size or a smaller resolution"
        )
    reason = (record.load("clip_refusal")(**{k: v for k, v in options.items() if k != "resolution"})
              if record.clip_refusal is not None else None)
    if reason:
        raise ResourceLimitError(f"{over}, and {reason}, so the asset cannot be split across workers; give a larger "
                                 "voxel size or a smaller resolution")
    if options.get("voxel_unit") or options.get("scale"):
        raise ResourceLimitError(f"{over}; a split needs the voxel size in the model's own units (no voxel_unit "
                                 "or scale); give a larger voxel size or a smaller resolution")
    if bounds is None or (voxel_size is None and "resolution" not in how):
        raise ResourceLimitError(f"{over}; a split needs the asset's bounds and voxel size before converting; "
                                 "give a voxel size or a resolution")
    lo_w, hi_w = (np.asarray(b, float) for b in bounds)
    # The converter's own arithmetic for a resolution, so every part has the voxels of the whole.
    h = voxel_size if voxel_size is not None else float(np.max(hi_w - lo_w)) / how["resolution"]
    # Every voxel's sign must be decided where it lies: the record's split policy says how.
    opts, note, refusal = record.split.for_parts({k: v for k, v in options.items() if k != "resolution"})
    if refusal:
        raise ResourceLimitError(f"{over}; {refusal}")
    if record.index_box is not None:
        # The converter's own index space (a scan's keeps the volume's rotation and origin).
        lo, hi = (np.asarray(b, np.int64) for b in record.load("index_box")(spec.path, voxel_size=h,
                                                                           half_width=spec.half_width))
    else:
        lo, hi = conversion_box(lo_w, hi_w, voxel_size=h, half_width=spec.half_width)

    def need_box(a, b):
        return estimate_memory(kind, extent=(b - a + 1) * h, voxel_size=h, half_width=spec.half_width)

    boxes = plan_boxes(lo, hi, need=need_box, limit=limit)
    return SplitPlan(voxel_size=h, options=_jsonable(opts), sign=note, limit_bytes=int(limit),
                     index_box=[lo.tolist(), hi.tolist()], boxes=[[a.tolist(), b.tolist()] for a, b in boxes],
                     part_estimate_bytes=int(max(need_box(a, b) for a, b in boxes)))


def _part_task(task: dict, rec: AssetRecord, n: int) -> dict:
    """The task converting box ``n`` of a split asset (plain data, like every task)."""
    plan = rec["split"]
    folder = f"{PARTS_DIR}/{rec['name']}-{task['key'][:12]}"
    return {**task, "kind": "part", "part": n, "part_count": len(plan["boxes"]), "box": plan["boxes"][n],
            "voxel_size": plan["voxel_size"], "options": plan["options"], "folder": folder,
            "file": f"{folder}/part-{n:04d}.npz", "attempt": 1}


def _run_part(task: dict) -> dict:
    """Convert one box of a split asset into its part file; return a small record."""
    from distmap.converters.dispatch import convert_with
    from distmap.formats import npz

    spec = AssetSpec.from_dict(task["spec"])
    rec = {"name": spec.name, "part": task["part"], "box": task["box"], "status": Status.FAILED.value,
           "worker": f"{socket.gethostname()}:{os.getpid()}", "attempt": task["attempt"], "warnings": []}
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            options = {**task["options"], "ijk_box": task["box"]}
            grids = convert_with(_record(spec), spec.path, voxel_size=task["voxel_size"], half_width=spec.half_width,
                                 options=options)
            path = Path(task["out_dir"]) / task["file"]
            path.parent.mkdir(parents=True, exist_ok=True)
            npz.write(path, grids)
            rec["status"] = Status.CONVERTED.value
            rec["leaf_count"] = int(sum(g.leaf_count for g in grids.grids))
        except Exception as exc:  # noqa: BLE001 - isolation: the parent fails the asset with this
            rec["error"] = f"{type(exc).__name__}: {exc}"
            rec["error_type"] = type(exc).__name__
            rec["deterministic"] = isinstance(exc, InputError) and not isinstance(exc, ResourceLimitError)
            rec["traceback"] = traceback.format_exc()
    rec["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
    rec["seconds"] = round(time.perf_counter() - t, 6)
    rec["peak_rss_mib"] = _peak_rss_mib()
    return rec


def _stitch_task(task: dict, plan_rec: AssetRecord, part_recs: list, started: float) -> dict:
    """The task that stitches a split asset's parts and finishes it."""
    pre = {k: plan_rec[k] for k in _PLAN_FIELDS if k in plan_rec}
    parts = {"plan": plan_rec["split"], "pre": pre, "pre_stages": plan_rec.get("stages", {}),
             "folder": f"{PARTS_DIR}/{plan_rec['name']}-{task['key'][:12]}",
             "records": [{k: r.get(k) for k in ("part", "box", "seconds", "worker", "peak_rss_mib", "leaf_count",
                                                "warnings")} for r in part_recs],
             "started": started}
    return {**task, "kind": "stitch", "parts": parts, "attempt": 1}


def _stitch_parts(spec: AssetSpec, out: Path, rec: dict, stages: dict, parts: Mapping):
    """Read a split asset's parts and stitch them into one grid set (the ``stitch_s`` stage)."""
    from distmap.converters.split import stitch_sets
    from distmap.formats import npz

    rec.update(parts["pre"])
    stages.update(parts["pre_stages"])
    records = sorted(parts["records"], key=lambda r: r["part"])
    # Seconds of the parts added up (they ran side by side: see split.wall_s for the elapsed time).
    stages["convert_s"] = float(sum(r["seconds"] or 0.0 for r in records))
    t = time.perf_counter()
    grids = stitch_sets([npz.read(out / parts["folder"] / f"part-{r['part']:04d}.npz") for r in records])
    stages["stitch_s"] = time.perf_counter() - t
    for r in records:
        rec["warnings"] += [f"part {r['part']}: {w}" for w in r.get("warnings") or []]
    plan = parts["plan"]
    rec["voxel_size"] = plan["voxel_size"]
    rec["split"] = {**plan, "parts": len(records), "wall_s": round(time.time() - parts["started"], 3),
                    "part_seconds": [r["seconds"] for r in records], "part_workers": [r["worker"] for r in records],
                    "part_peak_rss_mib": [r["peak_rss_mib"] for r in records]}
    return grids


def _grid_summary(g) -> dict:
    s = g.summary()
    s.pop("metadata", None)
    return s


def _execute(task: dict) -> AssetRecord:
    """Entry point of a worker: ``task`` is plain data (picklable, Dask-friendly).

    ``kind`` is ``asset`` (convert, or plan a split), ``part`` (one box of a split
    asset) or ``stitch`` (join a split asset's parts and finish it).
    """
    if task.get("kind") == "part":
        return _run_part(task)
    spec = AssetSpec.from_dict(task["spec"])
    return run_asset(spec, task["out_dir"], key=task["key"], evaluate=task["evaluate"],
                     thumbnails=task["thumbnails"], memory_limit=task["memory_limit"], attempt=task["attempt"],
                     split=task.get("split", True), parts=task.get("parts"))


def _failure(task: dict, error_type: str, message: str, *, deterministic: bool = False) -> AssetRecord:
    """The sidecar the parent writes when a worker could not (timeout, death).

    For a part of a split asset nothing is written: the run fails the asset.
    """
    spec = AssetSpec.from_dict(task["spec"])
    rec = {
        "name": spec.name, "source": str(spec.path), "status": Status.FAILED.value, "key": task["key"],
        "settings": spec.settings(), "spec": spec.to_dict(), "stages": {}, "warnings": [],
        "attempt": task["attempt"], "distmap": __version__, "sidecar_version": SIDECAR_VERSION,
        "error": f"{error_type}: {message}", "error_type": error_type, "deterministic": bool(deterministic),
        "seconds": task.get("elapsed", 0.0), "finished": time.time(),
    }
    if task.get("kind") == "part":
        rec["part"] = task["part"]
    else:
        _write_json(Path(task["out_dir"]) / spec.sidecar_name, rec)
    return rec


# -- executors ------------------------------------------------------------------------
#: Seconds a local worker has to unwind after SIGTERM (end a build123d script's
#: process group, remove its temporary folder) before it is killed.
_STOP_GRACE = 3.0


def _worker_main(rfd: int, wfd: int, parent: int | None = None) -> None:  # pragma: no cover - in the worker
    """Loop of a local worker: receive ``(id, task)``, send ``(id, record)``; ``None`` ends it.

    SIGTERM (the parent ending a task past its timeout, or the run) unwinds the
    worker as ``SystemExit``, so a running script's process group is killed and its
    temporary folder removed (see :func:`distmap.converters._cad_read.read_script`).
    When the parent is gone (killed), the worker ends itself the same way, quietly.
    """
    import signal
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and ends us
    signal.signal(signal.SIGTERM, _exit_on_signal)
    _watch_parent(os.getppid() if parent is None else parent)
    logging.getLogger().addHandler(logging.NullHandler())  # warnings go to the sidecar, not stderr
    inbox, outbox = Connection(rfd, writable=False), Connection(wfd, readable=False)
    import distmap.converters.dispatch  # noqa: F401 - numpy, the kernels, the grid: loaded before the clock starts

    if not _send(outbox, ("ready", os.getpid())):
        return
    while True:
        try:
            msg = inbox.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        tid, task = msg
        if not _send(outbox, (tid, _execute(task))):
            return


def _send(outbox, msg) -> bool:  # pragma: no cover - runs in the worker process
    """Send to the parent; False when it is gone (a broken pipe: nobody wants the record)."""
    try:
        outbox.send(msg)
    except (BrokenPipeError, ConnectionResetError):
        return False
    return True


def _exit_on_signal(signum, frame):  # pragma: no cover - runs in the worker process
    import signal

    # Once: a second SIGTERM must not interrupt the cleanup the first one started.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise SystemExit(0)


def _watch_parent(parent: int) -> None:  # pragma: no cover - runs in the worker process
    """End this worker when ``parent`` is gone: SIGTERM to unwind, then a hard exit."""

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        import signal

        os.kill(os.getpid(), signal.SIGTERM)
        # The main thread may sit in a compiled kernel that does not return to Python soon.
        time.sleep(_STOP_GRACE)
        os._exit(0)

    threading.Thread(target=watch, daemon=True, name="distmap-parent-watch").start()


def _stop(proc: subprocess.Popen) -> None:
    """End a local worker: SIGTERM, and SIGKILL if it has not unwound in :data:`_STOP_GRACE` s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(_STOP_GRACE)
        except subprocess.TimeoutExpired:
            proc.kill()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


_WORKER_CMD = ("import sys; from distmap.batch import _worker_main; "
               "_worker_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))")


@dataclass
class _Slot:
    proc: subprocess.Popen
    send: object
    recv: object
    task: dict | None = None
    tid: int | None = None
    started: float = 0.0
    ready: bool = False


class LocalExecutor:
    """A pool of worker processes on this machine, one asset per worker at a time.

    Workers are fresh interpreters (``python -c``, talking over two pipes), so the
    caller's ``__main__`` is never re-imported. Unlike
    :class:`concurrent.futures.ProcessPoolExecutor`, a worker that dies or runs
    past an asset's timeout fails only that asset: the parent kills it if needed,
    records the failure and starts a fresh worker for the next asset.

    Parameters
    ----------
    jobs : int
        Worker processes (started when there is work for them).
    """

    name = "local"

    def __init__(self, jobs: int):
        if jobs < 1:
            raise InvalidInputError(f"jobs must be at least 1, got {jobs}")
        self.jobs = int(jobs)
        self._slots: list[_Slot] = []
        self._queue: deque = deque()
        self._next = 0
        self._failed_starts = 0
        self._done: list[tuple[dict, AssetRecord]] = []

    def memory_limit(self) -> int:
        return _total_memory() // self.jobs

    def _start(self) -> _Slot:
        from multiprocessing.connection import Connection

        to_child_r, to_child_w = os.pipe()
        to_parent_r, to_parent_w = os.pipe()
        env = dict(os.environ)
        # The worker finds what this process finds (distmap, plug-in converters).
        env["PYTHONPATH"] = os.pathsep.join(p if p else os.getcwd() for p in sys.path)
        try:
            proc = subprocess.Popen([sys.executable, "-c", _WORKER_CMD, str(to_child_r), str(to_parent_w),
                                     str(os.getpid())],
                                    pass_fds=(to_child_r, to_parent_w), stdin=subprocess.DEVNULL,
                                    stdout=subprocess.DEVNULL, env=env)
        finally:
            os.close(to_child_r)
            os.close(to_parent_w)
        slot = _Slot(proc, Connection(to_child_w, readable=False), Connection(to_parent_r, writable=False))
        self._slots.append(slot)
        return slot

    def submit(self, task: dict) -> None:
        self._queue.append(task)
        self._dispatch()

    def _dispatch(self) -> None:
        while self._queue:
            idle = [s for s in self._slots if s.ready and s.task is None and s.proc.poll() is None]
            if not idle:
                starting = sum(1 for s in self._slots if not s.ready)
                if len(self._slots) < self.jobs and starting < len(self._queue):
                    self._start()
                    continue
                return
            slot = idle[0]
            task = self._queue.popleft()
            self._next += 1
            slot.task, slot.tid, slot.started = task, self._next, time.monotonic()
            try:
                slot.send.send((slot.tid, task))
            except OSError:
                slot.task = None
                self._retire(slot)
                self._queue.appendleft(task)

    def _retire(self, slot: _Slot) -> None:
        for c in (slot.send, slot.recv):
            with contextlib.suppress(OSError):
                c.close()
        _stop(slot.proc)
        self._slots.remove(slot)

    @property
    def pending(self) -> int:
        return len(self._queue) + sum(1 for s in self._slots if s.task is not None)

    def poll(self, wait: float) -> list[tuple[dict, AssetRecord]]:
        """Wait up to ``wait`` seconds; return ``(task, record)`` of finished assets."""
        from multiprocessing.connection import wait as mp_wait

        busy = [s for s in self._slots if s.task is not None]
        starting = [s for s in self._slots if not s.ready]
        if busy or starting:
            now = time.monotonic()
            deadlines = [s.started + s.task["timeout"] for s in busy if s.task.get("timeout")]
            limit = max(0.0, min([wait] + [d - now for d in deadlines]))
            ready = mp_wait([s.recv for s in busy + starting], timeout=limit)
            for slot in starting:
                if slot.recv in ready:
                    try:
                        msg = slot.recv.recv()
                    except (EOFError, OSError):
                        msg = None
                    if isinstance(msg, tuple) and msg and msg[0] == "ready":
                        slot.ready = True
                    else:  # died while starting: nothing of ours was running in it
                        self._retire(slot)
                        self._failed_starts += 1
                        if self._failed_starts > 3 * self.jobs:
                            raise ConversionError("local batch workers keep dying while starting")
            for slot in busy:
                task = slot.task
                elapsed = time.monotonic() - slot.started
                if slot.recv in ready:
                    try:
                        tid, rec = slot.recv.recv()
                    except (EOFError, OSError):  # the pipe closed: the worker is gone
                        tid, rec = None, None
                    if tid == slot.tid and rec is not None:
                        slot.task = None
                        self._done.append((task, rec))
                        continue
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        slot.proc.wait(2)
                    code = slot.proc.returncode
                    why = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                    task = {**task, "elapsed": elapsed}
                    self._retire(slot)
                    self._done.append((task, _failure(task, "WorkerDied", f"the worker process died ({why})")))
                elif task.get("timeout") and elapsed > task["timeout"]:
                    task = {**task, "elapsed": elapsed}
                    self._retire(slot)
                    self._done.append((task, _failure(task, "Timeout", f"did not finish in {task['timeout']:g} s")))
        else:
            time.sleep(min(wait, 0.05))
        self._dispatch()
        done, self._done = self._done, []
        return done

    def discard(self, name: str) -> None:
        """Drop the queued parts of asset ``name`` (its running ones finish; the run ignores them)."""
        self._queue = deque(t for t in self._queue if not (t.get("kind") == "part" and t["spec"]["name"] == name))

    def close(self) -> None:
        for s in list(self._slots):
            if s.task is None:
                with contextlib.suppress(OSError):
                    s.send.send(None)
            elif s.proc.poll() is None:
                s.proc.terminate()  # all busy workers unwind at once (see _stop)
        for s in list(self._slots):
            if s.task is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    s.proc.wait(2)
            self._retire(s)


def _executing_keys(dask_worker) -> list:
    """Keys a Dask worker is executing now (run on the worker by ``Client.run``)."""
    return [ts.key for ts in dask_worker.state.executing]


async def _exit_worker() -> None:  # pragma: no cover - runs on a Dask worker
    """End this Dask worker process at once (its nanny restarts it); a coroutine, so
    ``Client.run(..., wait=False)`` can send it without waiting for an answer."""
    os._exit(70)


class DaskExecutor:
    """The same tasks on a ``dask.distributed`` cluster.

    Parameters
    ----------
    scheduler : str or distributed.Client
        ``"tcp://host:8786"`` (a client is made and closed with the executor), or a
        client to use.
    """

    name = "dask"

    def __init__(self, scheduler):
        from distmap._deps import optional_import

        self._dist = optional_import("distributed", extra="batch")
        if isinstance(scheduler, str):
            try:
                self.client = self._dist.Client(scheduler, timeout="20s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise InvalidInputError(f"cannot reach the Dask scheduler at {scheduler} ({exc})") from exc
            self._own = True
        else:
            self.client, self._own = scheduler, False
        self._futures: dict = {}  # key -> (future, task)
        self._started: dict = {}  # key -> monotonic time first seen processing
        self._last_check = 0.0

    def memory_limit(self) -> int | None:
        workers = self.client.scheduler_info().get("workers", {})
        limits = [w.get("memory_limit") for w in workers.values() if w.get("memory_limit")]
        return int(min(limits)) if limits else None

    def submit(self, task: dict) -> None:
        kind = task.get("kind", "asset")
        what = f"part{task['part']}" if kind == "part" else kind
        key = f"distmap-batch-{task['spec']['name']}-{what}-{uuid.uuid4().hex[:8]}"
        fut = self.client.submit(_execute, task, key=key, pure=False)
        self._futures[key] = (fut, task)

    @property
    def pending(self) -> int:
        return len(self._futures)

    def poll(self, wait: float) -> list[tuple[dict, AssetRecord]]:
        done_out = []
        if not self._futures:
            time.sleep(min(wait, 0.05))
            return done_out
        end = time.monotonic() + wait
        while time.monotonic() < end and not any(f.done() for f, _ in self._futures.values()):
            time.sleep(0.02)
        for key, (fut, task) in list(self._futures.items()):
            if fut.status == "pending":
                continue
            del self._futures[key]
            self._started.pop(key, None)
            if fut.status == "finished":
                done_out.append((task, fut.result()))
            elif fut.status == "error":
                exc = fut.exception()
                if type(exc).__name__ == "KilledWorker":
                    rec = _failure(task, "WorkerDied", f"the Dask worker running it died ({exc})")
                else:
                    rec = _failure(task, type(exc).__name__, str(exc))
                done_out.append((task, rec))
            else:  # cancelled or lost
                done_out.append((task, _failure(task, "Cancelled", f"the Dask task was {fut.status}")))
        self._check_timeouts(done_out)
        return done_out

    def _check_timeouts(self, done_out: list) -> None:
        timed = {k: t for k, (_, t) in self._futures.items() if t.get("timeout")}
        if not timed or time.monotonic() - self._last_check < 1.0:
            return
        self._last_check = now = time.monotonic()
        # Tasks assigned to a worker may still wait in its queue: ask what really runs.
        try:
            running = self.client.run(_executing_keys, on_error="ignore")
        except (OSError, TimeoutError) as exc:
            logger.warning("cannot ask the Dask workers what they run: %s", exc)
            return
        where = {k: w for w, keys in running.items() if isinstance(keys, list) for k in keys}
        for key, task in timed.items():
            if key in where:
                self._started.setdefault(key, now)
            else:  # not (or no longer, after a worker died) running anywhere
                self._started.pop(key, None)
            start = self._started.get(key)
            if start is not None and now - start > task["timeout"]:
                fut, _ = self._futures.pop(key)
                self._started.pop(key, None)
                fut.cancel()
                # A running task cannot be interrupted: end its worker process (the
                # nanny starts a new one; tasks queued there go to other workers).
                try:
                    self.client.run(_exit_worker, workers=[where[key]], wait=False)
                except Exception as exc:  # noqa: BLE001 - distributed re-raises remote errors as Exception
                    logger.warning("could not stop Dask worker %s: %s", where[key], exc)
                task = {**task, "elapsed": now - start}
                done_out.append((task, _failure(task, "Timeout", f"did not finish in {task['timeout']:g} s")))

    def discard(self, name: str) -> None:
        """Cancel the parts of asset ``name`` that have not finished (the run ignores any result)."""
        for key, (fut, task) in list(self._futures.items()):
            if task.get("kind") == "part" and task["spec"]["name"] == name:
                fut.cancel()
                del self._futures[key]
                self._started.pop(key, None)

    def close(self) -> None:
        for fut, _ in self._futures.values():
            fut.cancel()
        if self._own:
            self.client.close()


class _InlineExecutor:
    """Tasks run one by one in this process (``jobs=0``): no timeout or crash isolation."""

    name = "inline"

    def __init__(self):
        self._queue: deque = deque()

    def memory_limit(self) -> None:
        return None

    def submit(self, task: dict) -> None:
        self._queue.append(task)

    @property
    def pending(self) -> int:
        return len(self._queue)

    def poll(self, wait: float) -> list[tuple[dict, AssetRecord]]:
        task = self._queue.popleft()
        return [(task, _execute(task))]

    def discard(self, name: str) -> None:
        self._queue = deque(t for t in self._queue if not (t.get("kind") == "part" and t["spec"]["name"] == name))

    def close(self) -> None:
        self._queue.clear()


def _drive(executor, tasks: list[dict], *, retry: int, finished: Callable[[AssetRecord], None]) -> None:
    """Run tasks to the end: retries, and the parts and stitching of split assets.

    A failure that may be transient is tried again up to ``retry`` times (each part
    of a split asset on its own); a part that still fails fails its asset: its parts
    not started yet are dropped, and those running are ignored when they come back.
    """
    splits: dict[str, dict] = {}  # asset name -> its first task and record, part records, parts left
    for task in tasks:
        executor.submit(task)
    while executor.pending:
        for task, rec in executor.poll(0.5):
            name = task["spec"]["name"]
            failed = rec["status"] == Status.FAILED.value
            if failed and not rec.get("deterministic") and task["attempt"] <= retry:
                logger.info("retrying %s after %s", name, rec.get("error"))
                executor.submit({**task, "attempt": task["attempt"] + 1})
                continue
            kind = task.get("kind", "asset")
            if kind == "part":
                state = splits.get(name)
                if state is None:  # the asset has failed already
                    continue
                if failed:
                    del splits[name]
                    executor.discard(name)
                    a, b = task["box"]
                    finished(_failure(state["task"], rec.get("error_type") or "Error",
                                      f"part {task['part'] + 1} of {task['part_count']} (index box {a}..{b}): "
                                      f"{rec.get('error')}", deterministic=bool(rec.get("deterministic"))))
                    continue
                state["parts"][task["part"]] = rec
                if all(r is not None for r in state["parts"]):
                    del splits[name]
                    executor.submit(_stitch_task(state["task"], state["record"], state["parts"], state["started"]))
                continue
            if rec["status"] == _SPLIT:
                n = len(rec["split"]["boxes"])
                logger.info("%s: split into %d parts", name, n)
                splits[name] = {"task": task, "record": rec, "parts": [None] * n, "started": time.time()}
                for i in range(n):
                    executor.submit(_part_task(task, rec, i))
                continue
            finished(rec)


# -- the run ------------------------------------------------------------------------
@dataclass(frozen=True)
class BatchResult:
    """What a run did: one record per asset (the sidecars), in input order."""

    out_dir: Path
    records: tuple
    seconds: float
    executor: str
    #: Stale temporaries of earlier, killed runs removed at the start (see :func:`sweep_stale_temporaries`).
    swept: tuple = ()

    @property
    def failed(self) -> list[AssetRecord]:
        return [r for r in self.records if r["status"] == Status.FAILED.value]

    @property
    def converted(self) -> list[AssetRecord]:
        return [r for r in self.records if r["status"] == Status.CONVERTED.value]

    @property
    def up_to_date(self) -> list[AssetRecord]:
        return [r for r in self.records if r["status"] == Status.UP_TO_DATE.value]

    @property
    def refused(self) -> list[AssetRecord]:
        """The failed assets that the run refused to convert (``error_type`` ``"Refused"``)."""
        return [r for r in self.failed if r.get("error_type") == REFUSED]

    @property
    def ok(self) -> bool:
        """True when no asset failed or was refused (the CLI's exit code 0; else 1)."""
        return not self.failed

    def counts(self) -> dict:
        return {s.value: sum(1 for r in self.records if r["status"] == s.value) for s in Status}


def _previous(out: Path, spec: AssetSpec, key: str) -> AssetRecord | None:
    """The earlier sidecar if it has this key and its result still stands."""
    p = out / spec.sidecar_name
    try:
        old = json.loads(p.read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    if old.get("key") != key:
        return None
    if old.get("status") == Status.CONVERTED.value:
        f = out / spec.output_name
        if f.is_file() and f.stat().st_size == old.get("file_bytes"):
            return old
        return None
    if old.get("status") == Status.FAILED.value and old.get("deterministic"):
        return old
    return None


def run_batch(specs: Sequence[AssetSpec], out_dir, *, jobs: int | None = None, scheduler=None, force: bool = False,
              retry: int = 0, timeout: float | None = None, memory_limit: int | None = None, evaluate: bool = False,
              thumbnails: bool = True, split: bool = True, on_start: Callable[[int, int], None] | None = None,
              on_record: Callable[[AssetRecord], None] | None = None) -> BatchResult:
    """Convert every asset that is not up to date; write sidecars and the run summary.

    Parameters
    ----------
    specs : sequence of AssetSpec
    out_dir : path-like
        Created if needed; with ``scheduler``, it must be reachable by every worker.
    jobs : int, optional
        Local worker processes (default: the number of cores); 0 runs in this
        process without isolation. Ignored with ``scheduler``.
    scheduler : str or distributed.Client, optional
        Run on this Dask cluster instead.
    force : bool
        Redo assets that are up to date.
    retry : int
        Tries after the first for failures that may be transient (timeouts, dead
        workers, converter errors); failures caused by the input are not retried.
    timeout : float, optional
        Seconds per asset (an asset's own ``timeout`` wins).
    memory_limit : int, optional
        Bytes one worker may use for one task; default: the memory of the machine
        divided by ``jobs``, or the smallest Dask worker's limit (none with ``jobs=0``).
        An asset estimated over it is split into parts that fit (see the module
        docstring) or, where it cannot be, fails with a resource-limit error.
    evaluate, thumbnails : bool
        See :func:`run_asset`.
    split : bool
        Split assets over ``memory_limit`` across workers (default); False refuses them.
    on_start : callable(total, up_to_date), optional
        Called once the plan is known.
    on_record : callable(record), optional
        Called for every asset as it finishes or is found up to date (progress).

    Returns
    -------
    BatchResult

    Raises
    ------
    InvalidInputError
        If there are no specs, names clash, or ``jobs``/``retry`` are negative.
    """
    t0 = time.perf_counter()
    specs = list(specs)
    if not specs:
        raise InvalidInputError("no assets to convert")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InvalidInputError(f"asset names must be unique; repeated: {dup}")
    if retry < 0:
        raise InvalidInputError(f"retry must be 0 or more, got {retry}")
    if timeout is not None and not timeout > 0:
        raise InvalidInputError(f"timeout must be positive seconds, got {timeout}")
    jobs = (os.cpu_count() or 1) if jobs is None else int(jobs)
    if jobs < 0:
        raise InvalidInputError(f"jobs must be 0 or more, got {jobs}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    records: dict[str, AssetRecord] = {}
    refusals = {s.name: s.refusal for s in specs if s.refusal} | _output_refusals(out, specs)
    todo = []
    for spec in specs:
        if spec.name in refusals:
            records[spec.name] = _refused_record(spec, out, refusals[spec.name])
            continue
        key = asset_key(spec, evaluate=evaluate)
        old = None if force else _previous(out, spec, key)
        if old is not None:
            if old["status"] == Status.CONVERTED.value:
                rec = {**old, "status": Status.UP_TO_DATE.value, "stages": {}, "seconds": 0.0,
                       "converted_seconds": old.get("seconds")}
            else:
                rec = {**old, "cached": True}
            records[spec.name] = rec
        else:
            todo.append((spec, key))
    if on_start is not None:
        on_start(len(specs), len(records) - len(refusals))
    for spec in specs:
        if spec.name in records and on_record is not None:
            on_record(records[spec.name])

    executor = None
    name = "none"
    swept: tuple = ()
    lock = _lock_run(out)
    try:
        # Before any worker starts, so no temporary of this run is swept.
        swept = tuple(sweep_stale_temporaries(out, specs)) if lock is not None else ()
        if todo:
            if scheduler is not None:
                executor = DaskExecutor(scheduler)
            elif jobs == 0:
                executor = _InlineExecutor()
            else:
                # Not fewer workers than jobs for few assets: the parts of a split asset use them.
                executor = LocalExecutor(jobs)
            name = executor.name
            limit = memory_limit if memory_limit is not None else executor.memory_limit()
            tasks = [{"kind": "asset", "spec": spec.to_dict(), "out_dir": str(out), "key": key,
                      "evaluate": evaluate, "thumbnails": thumbnails, "memory_limit": limit, "attempt": 1,
                      "timeout": spec.timeout or timeout, "split": split} for spec, key in todo]

            def finished(rec):
                records[rec["name"]] = rec
                if on_record is not None:
                    on_record(rec)

            _drive(executor, tasks, retry=retry, finished=finished)
    finally:
        if executor is not None:
            executor.close()
        done = [records[s.name] for s in specs if s.name in records]
        result = BatchResult(out, tuple(done), time.perf_counter() - t0, name, swept=tuple(str(p) for p in swept))
        try:
            write_summary(result)
        finally:
            if lock is not None:
                lock.close()  # releases the lock
    return result


# -- what a run refuses, and what it sweeps -------------------------------------------
#: ``error_type`` of an asset the run refused to convert (status ``failed``).
REFUSED = "Refused"
#: File in the output folder a run holds locked while it runs (an exclusive ``flock``).
RUN_LOCK = ".distmap-run.lock"
#: Suffixes of what a run writes (grids, thumbnails, sidecars, summaries): the only
#: temporaries :func:`sweep_stale_temporaries` removes are of files with these.
_WRITTEN_SUFFIXES = (".vdb", ".nvdb", ".npz", ".nrrd", ".nii", ".nii.gz", ".png", ".json", ".csv", ".html", ".md")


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


def _output_refusals(out: Path, specs: Sequence[AssetSpec]) -> dict[str, str]:
    """Why each asset's output may not be written, by name: outside ``out``, or another file of the run."""
    root = out.resolve()
    taken = {root / n: f"the run's {n}" for n in (*_SUMMARY_FILES, RUN_LOCK)}
    for s in specs:
        taken[root / s.sidecar_name] = f"asset {s.name}'s sidecar"
        taken[root / s.thumbnail_name] = f"asset {s.name}'s thumbnail"
    refusals = {}
    for s in specs:
        if s.refusal:
            continue
        try:
            target = output_path(out, s).resolve()
        except InvalidInputError as exc:
            refusals[s.name] = str(exc)
            continue
        if target in taken:
            refusals[s.name] = f"{s.path}: output {s.output_name!r} is also {taken[target]}; give it another output"
            continue
        taken[target] = f"asset {s.name}'s output"
    return refusals


def _refused_record(spec: AssetSpec, out: Path, reason: str) -> AssetRecord:
    """The sidecar of an asset the run will not convert (written; nothing else is)."""
    rec = {
        "name": spec.name, "source": str(spec.path), "status": Status.FAILED.value, "key": None,
        "settings": spec.settings(), "spec": spec.to_dict(), "stages": {}, "warnings": [], "attempt": 0,
        "distmap": __version__, "sidecar_version": SIDECAR_VERSION, "error": f"{REFUSED}: {reason}",
        "error_type": REFUSED, "deterministic": True, "seconds": 0.0, "finished": time.time(),
    }
    _write_json(out / spec.sidecar_name, rec)
    return rec


def _lock_run(out: Path):
    """``OUTDIR/.distmap-run.lock``, open and exclusively locked for this run, or None.

    None when another run into the same folder holds it (its temporaries are live)
    or the file system cannot lock: the run then sweeps nothing.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock, no sweep
        return None
    fh = open(out / RUN_LOCK, "a")  # noqa: SIM115 - held open for the run; closed in run_batch
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        fh.close()
        logger.warning("%s: another run holds %s (or it cannot be locked: %s); stale temporaries are not swept",
                       out, RUN_LOCK, exc)
        return None
    return fh


def sweep_stale_temporaries(out_dir, specs: Sequence[AssetSpec] = ()) -> list[Path]:
    """Remove what killed writers of earlier runs left: ``.NAME.vdb.XXXXXXXX.tmp`` files.

    Only regular files named as :func:`~distmap.formats._atomic.atomic_path` names
    its temporaries (:func:`~distmap.formats._atomic.temporary_target`) for a file a
    run writes (grid, thumbnail, sidecar, summary), in the output folder itself, the
    folders of the assets' outputs and the parts folders of split assets. Call it
    only while no writer of this folder runs: :func:`run_batch` calls it under the
    run lock, before its workers start.

    Returns
    -------
    list of Path
        The files removed.
    """
    out = Path(out_dir)
    folders = {out}
    for s in specs:
        with contextlib.suppress(InvalidInputError):
            folders.add(output_path(out, s).parent)
    parts = out / PARTS_DIR
    if parts.is_dir() and not parts.is_symlink():
        folders |= {d for d in parts.iterdir() if d.is_dir() and not d.is_symlink()}
    swept = []
    for folder in sorted(folders):
        try:
            names = os.listdir(folder)
        except OSError:  # not made yet
            continue
        for n in names:
            final = temporary_target(n)
            if final is None or not final.lower().endswith(_WRITTEN_SUFFIXES):
                continue
            p = folder / n
            try:
                if not stat.S_ISREG(p.lstat().st_mode):
                    continue
                p.unlink()
            except FileNotFoundError:
                continue
            logger.info("removed %s, a temporary a killed writer left", p)
            swept.append(p)
    return swept


# -- summaries ------------------------------------------------------------------------
_CSV_COLUMNS = ("name", "status", "source", "kind", "output", "file_bytes", "voxel_size", "resolution",
                "active_voxels", "seconds", "bounds_s", "convert_s", "write_s", "thumbnail_s", "evaluate_s",
                "peak_rss_mib", "memory_estimate_bytes", "attempt", "warnings", "error")


def _row(r: AssetRecord) -> dict:
    row = {c: r.get(c) for c in _CSV_COLUMNS}
    for k, v in (r.get("stages") or {}).items():
        if k in row:
            row[k] = round(v, 4)
    row["warnings"] = len(r.get("warnings") or [])
    if r["status"] == Status.UP_TO_DATE.value:
        row["seconds"] = 0.0
    return row


def write_summary(result: BatchResult) -> list[Path]:
    """``summary.json``, ``summary.csv`` and ``summary.html`` of a run, in its output folder."""
    out = result.out_dir
    _write_json(out / "summary.json", {
        "distmap": __version__, "executor": result.executor, "seconds": result.seconds,
        "counts": result.counts(), "refused": len(result.refused), "swept_temporaries": list(result.swept),
        "assets": [{k: v for k, v in r.items() if k != "traceback"} for r in result.records],
    })
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in result.records:
        w.writerow(_row(r))
    with atomic_path(out / "summary.csv") as tmp:
        tmp.write_text(buf.getvalue())
    with atomic_path(out / "summary.html") as tmp:
        tmp.write_text(_html(result))
    return [out / n for n in _SUMMARY_FILES]


def _html(result: BatchResult) -> str:
    e = html.escape
    c = result.counts()
    rows = []
    for r in result.records:
        thumb = r.get("thumbnail")
        img = f'<img src="{e(thumb)}" width="96" height="96" alt="">' if thumb else ""
        status = "refused" if r.get("error_type") == REFUSED else r["status"]
        cls = {"failed": "bad", "refused": "bad", "converted": "ok", "up_to_date": "same"}.get(status, "")
        ev = r.get("evaluation") or {}
        ne = (ev.get("normal_error_deg") or {}).get("cd2", {}).get("mean") if isinstance(ev, dict) else None
        viewer = r.get("viewer")
        name = f'<a href="{e(viewer)}">{e(r["name"])}</a>' if viewer else e(r["name"])
        cells = [
            img, name, f'<span class="{cls}">{e(status)}</span>', e(Path(r.get("source", "")).name),
            e(r.get("output") or ""), f"{r.get('active_voxels') or '':,}" if r.get("active_voxels") else "",
            f"{r['voxel_size']:.4g}" if r.get("voxel_size") else "",
            f"{r.get('file_bytes', 0) / 2**20:.2f}" if r.get("file_bytes") else "",
            (f"{r.get('seconds') or 0:.2f}" if status == "converted"
             else f'<span class="same">{r["converted_seconds"]:.2f}</span>' if r.get("converted_seconds") else ""),
            "" if ne is None else f"{ne:.3f}",
            e(r.get("error") or "; ".join(r.get("warnings") or [])),
        ]
        rows.append("<tr>" + "".join(f"<td>{x}</td>" for x in cells[:-1]) + f'<td class="msg">{cells[-1]}</td></tr>')
    head = ["", "asset", "status", "source", "output", "active voxels", "voxel size", "MiB", "seconds",
            "normal error (deg)", "error / warnings"]
    return (
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>distmap batch</title>\n<style>"
        "body{font-family:sans-serif}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px;"
        "vertical-align:middle}td.msg{min-width:24em;max-width:48em;word-break:break-word;font-size:90%}"
        ".bad{color:#b00;font-weight:bold}.ok{color:#070}.same{color:#777}</style></head>\n"
        f"<body><h1>distmap batch</h1><p>{c['converted']} converted, {c['up_to_date']} up to date, "
        f"{c['failed']} failed ({len(result.refused)} refused), {result.seconds:.1f} s"
        + (f" on {e(result.executor)}" if result.executor != "none" else " (nothing to convert)")
        + "; grey seconds: the earlier run that converted it</p>\n<table><tr>"
        + "".join(f"<th>{h}</th>" for h in head) + "</tr>\n" + "\n".join(rows) + "\n</table></body></html>\n"
    )


def replace_spec(spec: AssetSpec, **changes) -> AssetSpec:
    """A copy of a spec with some fields changed (clears the other of voxel_size / resolution)."""
    if changes.get("voxel_size") is not None:
        changes.setdefault("resolution", None)
    if changes.get("resolution") is not None:
        changes.setdefault("voxel_size", None)
    return replace(spec, **changes)
