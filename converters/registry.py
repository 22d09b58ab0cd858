"""The converter registry: one record per input format family, saying what its converter can do.

A :class:`ConverterRecord` names a converter's kind and suffixes, its functions
(``convert``, and where it has them ``bounds``, ``index_box`` and ``clip_refusal``),
the options ``convert`` takes, how its voxels are sized when none is given, and how
it may be split into index boxes (:class:`SplitPolicy`). :mod:`distmap.converters.dispatch`,
:mod:`distmap.converters.split`, :mod:`distmap.render.truth` and :mod:`distmap.batch`
read the records instead of probing modules, so a new input format is one record and
its reader (see ARCHITECTURE.md), as trimesh's per-format loader tables merged in
``exchange/load.py`` and nibabel's ``imageclasses`` with their ``valid_exts`` are.

The records sit here rather than in each converter module, and name their functions
as ``"module:function"`` strings imported on first use: choosing a converter for a
path must not import the others (a mesh conversion loads no CAD or scan module, and
``distmap --help`` no NumPy). This module imports nothing heavy.

A user's own converter (a batch manifest's ``converter = "module:function"``) has no
record; :func:`custom_record` builds one by reading that function's signature and
module, the only place where a converter is probed.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from distmap.errors import InvalidInputError, UnsupportedFormatError
from distmap.formats.readers import READERS

__all__ = [
    "Sizing",
    "SplitPolicy",
    "ConverterRecord",
    "FolderSeries",
    "is_series_folder",
    "RECORDS",
    "records",
    "register",
    "unregister",
    "record_for",
    "record_of_kind",
    "suffix_of",
    "suffixes",
    "companions",
    "custom_record",
    "keyword_parameters",
    "load_target",
]


class Sizing(StrEnum):
    """How a converter's voxel size is found when only a resolution (or nothing) is given."""

    CONVERTER = "converter"  #: ``convert`` takes ``resolution`` and sizes its voxels from its own bounds
    BOUNDS = "bounds"  #: the caller divides the largest extent of ``bounds`` by the resolution
    FILE = "file"  #: a grid file keeps its own voxels; ``convert(path)`` takes no sizing at all


@dataclass(frozen=True)
class SplitPolicy:
    """How a converter's conversion may be cut into leaf-aligned index boxes (``ijk_box``).

    A box's leaves equal the whole conversion's only where every voxel's value and sign
    are decided at that voxel (see :mod:`distmap.converters.split`).

    Attributes
    ----------
    note : str
        What a split asset's sidecar says about its signs (``split.sign``), when the
        converter takes no ``sign`` option.
    signs : bool
        The converter takes ``sign``: ``flood`` is refused (decided from the outside in
        over the whole band), ``auto`` becomes ``auto_sign`` (None: kept), any other
        is kept as requested.
    auto_sign : str, optional
        The sign ``auto`` becomes in a split.
    auto_note : str
        The sidecar's note for ``auto``.
    """

    note: str = "exact at each voxel (from the source at that voxel alone)"
    signs: bool = False
    auto_sign: str | None = None
    auto_note: str = ""

    def for_parts(self, options: Mapping) -> tuple[dict, str, str | None]:
        """The options every part converts with, the sidecar's sign note, and a refusal or None.

        Parameters
        ----------
        options : mapping
            The asset's converter options.

        Returns
        -------
        options : dict
        note : str
        refusal : str or None
            Why the sign cannot be decided box by box (a value, not an exception:
            the caller words the error with the asset's memory figures).
        """
        opts = dict(options)
        if not self.signs:
            return opts, self.note, None
        sign = str(opts.get("sign") or "auto").lower()
        if sign == "flood":
            return opts, "", ("sign 'flood' decides signs from the outside in over the whole band, so the parts "
                              "of a split could disagree: use sign=winding")
        if sign == "auto" and self.auto_sign is not None:
            opts["sign"] = self.auto_sign
            return opts, self.auto_note, None
        if sign == "auto":
            return opts, self.auto_note, None
        return opts, f"{sign} (requested)", None


@dataclass(frozen=True)
class FolderSeries:
    """Slice files whose folder is one input: a DICOM series, a TIFF stack.

    Parameters
    ----------
    suffixes : tuple of str
        Lower-case suffixes of the slices.
    alone : bool
        Found in a folder walk, the folder is a series only if it holds nothing but
        slices (a TIFF stack); otherwise two slices make it one, whatever else is there
        (a DICOM series beside its DICOMDIR).
    """

    suffixes: tuple[str, ...]
    alone: bool


@dataclass(frozen=True)
class ConverterRecord:
    """What one converter is and can do.

    Attributes
    ----------
    kind : str
        ``implicit``, ``grid``, ``mesh``, ``cad``, ``scan`` (or a plug-in's own).
    suffixes : tuple of str
        Lower-case file suffixes it reads (``.nii.gz`` as one suffix).
    convert : str
        ``"module:function"``: ``convert(path, *, voxel_size, half_width, **options) -> GridSet``
        (with :attr:`Sizing.FILE`, ``convert(path) -> GridSet``).
    options : frozenset of str or None
        Keyword options ``convert`` takes besides ``voxel_size`` and ``half_width``;
        any other is refused before converting, naming it. None: any (a custom
        converter with ``**options``). The converter checks the values itself.
    bounds : str, optional
        ``"module:function"``: ``bounds(path) -> (lo, hi)`` world bounds, read as
        cheaply as the format allows (with :attr:`unit`: ``bounds(path, unit=)``).
    index_box : str, optional
        ``"module:function"``: ``index_box(path, *, voxel_size, half_width) -> (lo, hi)``,
        the leaf-aligned index box of a whole conversion, for converters whose index
        space is not ``ijk * voxel_size`` (a scan keeps its volume's rotation and origin).
    clip_refusal : str, optional
        ``"module:function"``: ``clip_refusal(**options) -> str | None``, why options
        keep a conversion from converting one index box.
    sizing : Sizing
    split : SplitPolicy, optional
        None: the converter takes no ``ijk_box`` and is never split.
    unit : str, optional
        The length unit a batch converts this kind to unless the asset's ``unit``
        option says otherwise (CAD: ``mm``); ``convert`` and ``bounds`` then take ``unit``.
    world_unit : str, optional
        Metadata ``unit`` of the grids when the converter records none (``model``: the
        source's own; a scan's spacings are millimetres). None: grids are left as the
        converter made them (a user's converter).
    series : tuple of FolderSeries
        The slice files whose folder is one input of this kind (a DICOM series, a TIFF
        stack); empty when a folder is never an input.
    companions : mapping of str to tuple of str
        Header suffix -> suffixes of the detached data files beside it (``.mhd`` ->
        ``.raw``): a folder walk skips those, and an asset's key hashes its folder.
    """

    kind: str
    suffixes: tuple[str, ...]
    convert: str
    options: frozenset[str] | None = frozenset()
    bounds: str | None = None
    index_box: str | None = None
    clip_refusal: str | None = None
    sizing: Sizing = Sizing.BOUNDS
    split: SplitPolicy | None = None
    unit: str | None = None
    world_unit: str | None = "model"
    series: tuple[FolderSeries, ...] = ()
    companions: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "suffixes", tuple(s.lower() for s in self.suffixes))
        for name in ("convert", "bounds", "index_box", "clip_refusal"):
            target = getattr(self, name)
            if target is not None and (not isinstance(target, str) or target.count(":") != 1):
                raise InvalidInputError(f"{self.kind} record: {name} must be 'module:function', got {target!r}")
        if self.options is not None:
            object.__setattr__(self, "options", frozenset(self.options))

    def load(self, name: str = "convert") -> Callable:
        """The function a field names, imported now (``name``: ``convert``, ``bounds``...)."""
        target = getattr(self, name)
        if target is None:
            raise InvalidInputError(f"the {self.kind} converter has no {name}")
        return load_target(target)

    @property
    def label(self) -> str:
        """How messages name this converter: ``mesh input``, ``this converter (mod:func)``."""
        return f"this converter ({self.convert})" if self.kind == "custom" else f"{self.kind} input"

    def check_options(self, path, options: Mapping) -> dict:
        """The options that are set (not None), refusing any ``convert`` does not take.

        Raises
        ------
        InvalidInputError
            Naming the file and the options.
        """
        given = {k: v for k, v in options.items() if v is not None}
        if self.sizing is Sizing.FILE and given:
            raise InvalidInputError(f"{path}: options {sorted(given)} do not apply to a grid file")
        if self.options is not None:
            unknown = sorted(k for k in given if k not in self.options)
            if unknown:
                raise InvalidInputError(f"{path}: options {unknown} do not apply to {self.label}")
        return given


def load_target(target: str) -> Callable:
    """``module:function`` -> the function (the module imported now)."""
    mod, func = target.split(":")
    return getattr(importlib.import_module(mod), func)


_C = "distmap.converters"
_MESH_OPTIONS = ("sign", "repair", "scale", "exterior_width", "interior_width", "fill_interior", "interior",
                 "confidence_mask", "split_parts", "resolution", "voxel_unit", "unit", "ijk_box")
_CAD_OPTIONS = ("voxel_unit", "resolution", "exact", "sign", "interior", "assembly", "unit", "deflection", "allow_invalid",
                "normals", "workers", "ijk_box")
_SCAN_OPTIONS = ("iso", "label", "sigma", "method", "slab_memory", "density", "density_on_surface", "air_below",
                 "ijk_box")

#: The built-in converters, in the order their suffixes are listed.
RECORDS: tuple[ConverterRecord, ...] = (
    ConverterRecord(
        "implicit", (".toml",), f"{_C}.implicit:convert_file",
        options=frozenset(("interior", "resolution", "ijk_box")), bounds=f"{_C}.implicit:bounds",
        sizing=Sizing.CONVERTER, split=SplitPolicy()),
    *(ConverterRecord("grid", (suffix,), reader, sizing=Sizing.FILE) for suffix, reader in READERS.items()),
    ConverterRecord(
        "mesh", (".stl", ".obj", ".ply", ".off", ".glb", ".gltf", ".3mf"), f"{_C}.mesh:convert_file",
        options=frozenset(_MESH_OPTIONS), bounds=f"{_C}._mesh_io:bounds", sizing=Sizing.CONVERTER,
        # Winding numbers sum over every triangle, whichever box a voxel lies in.
        split=SplitPolicy(signs=True, auto_sign="winding", auto_note=(
            "winding (auto becomes winding when split: each voxel's winding number sums over every triangle)"))),
    ConverterRecord(
        "cad", (".step", ".stp", ".iges", ".igs", ".brep", ".brp", ".py"), f"{_C}.cad:convert_file",
        options=frozenset(_CAD_OPTIONS), bounds=f"{_C}.cad:bounds", clip_refusal=f"{_C}.cad:clip_refusal",
        unit="mm",
        # The CAD converter's own choice is made from the whole shape in every part and its
        # boxes stitch bit for bit; one winding mesh of touching solids would measure
        # distances to their shared faces.
        split=SplitPolicy(signs=True, auto_note="auto (the CAD converter's choice, the same in every part)")),
    ConverterRecord(
        "scan", (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mhd", ".mha", ".dcm", ".tif", ".tiff", ".slc", ".raw"),
        f"{_C}.scan:convert_file", options=frozenset(_SCAN_OPTIONS), bounds=f"{_C}.scan:bounds",
        index_box=f"{_C}.scan:index_box", clip_refusal=f"{_C}.scan:clip_refusal",
        split=SplitPolicy(note=("reinit: each box from the input its blocks can see plus the filter and sign "
                                "margins, bit for bit the whole conversion's")),
        world_unit="mm",  # NIfTI, NRRD and DICOM spacings are millimetres
        series=(FolderSeries((".dcm",), alone=False), FolderSeries((".tif", ".tiff"), alone=True)),
        companions={".mhd": (".raw", ".zraw"), ".nhdr": (".raw", ".gz", ".bz2")}),
)

#: Records added by :func:`register` (a plug-in's formats), looked up before the built-in ones.
_ADDED: list[ConverterRecord] = []


def records() -> tuple[ConverterRecord, ...]:
    """Every record: the registered ones first, then :data:`RECORDS`."""
    return (*_ADDED, *RECORDS)


def register(record: ConverterRecord) -> ConverterRecord:
    """Add a converter for new suffixes.

    In this process; :func:`distmap.batch.run_batch` hands the records registered when
    it starts to its workers (local or Dask), which register them in turn
    (:func:`adopt`), so a ``module:function`` they name must be importable there.

    Raises
    ------
    InvalidInputError
        If one of its suffixes is already taken.
    """
    taken = {s: r.kind for r in records() for s in r.suffixes}
    clash = sorted(s for s in record.suffixes if s in taken)
    if clash:
        raise InvalidInputError(f"suffixes {clash} are already read by the {taken[clash[0]]} converter")
    _ADDED.insert(0, record)
    return record


def added() -> tuple[ConverterRecord, ...]:
    """The records :func:`register` added, newest first (what a batch hands its workers)."""
    return tuple(_ADDED)


def adopt(records: tuple[ConverterRecord, ...]) -> None:
    """Register each of ``records`` this process lacks (a batch worker, for its caller's).

    Records already registered (equal) are left as they are, so adopting twice, or in
    the caller's own process, changes nothing.

    Raises
    ------
    InvalidInputError
        If one takes a suffix another record in this process reads.
    """
    for record in reversed(records):  # oldest first, so the order of added() is kept
        if record not in _ADDED:
            register(record)


def unregister(record: ConverterRecord) -> None:
    """Remove a record :func:`register` added."""
    _ADDED[:] = [r for r in _ADDED if r is not record]


def suffixes(kind: str | None = None) -> tuple[str, ...]:
    """The suffixes of every converter, or of one kind, in record order."""
    return tuple(s for r in records() if kind is None or r.kind == kind for s in r.suffixes)


def suffix_of(path) -> str | None:
    """The longest known input suffix ``path``'s name ends with (``.nii.gz`` before ``.gz``), or None."""
    name = Path(path).name.lower()
    found = [s for s in suffixes() if name.endswith(s)]
    return max(found, key=len) if found else None


def record_for(path) -> ConverterRecord:
    """The record of the converter that reads ``path`` (a folder: the one that reads folders).

    Raises
    ------
    UnsupportedFormatError
        If no converter reads its suffix.
    """
    p = Path(path)
    if p.is_dir():
        return next(r for r in records() if r.series)
    s = suffix_of(p)
    if s is None:
        known = ", ".join(sorted(suffixes()))
        raise UnsupportedFormatError(f"{p}: unknown input suffix; known: {known}")
    return next(r for r in records() if s in r.suffixes)


def is_series_folder(names, *, given: bool) -> bool:
    """Whether a folder holding the files ``names`` is one input (a series of slices).

    ``given``: the folder was named by the user, so it is a series when every file is a
    slice of one kind; found in a folder walk, by each series' own rule
    (:class:`FolderSeries`), with at least two slices.
    """
    low = [n.lower() for n in names]
    for series in (x for r in records() for x in r.series):
        hits = sum(n.endswith(series.suffixes) for n in low)
        if given and low and hits == len(low):
            return True
        if not given and hits >= 2 and (not series.alone or hits == len(low)):
            return True
    return False


def companions() -> dict[str, tuple[str, ...]]:
    """Header suffix -> suffixes of its detached data files (``.mhd`` -> ``.raw``), over every record."""
    return {h: data for r in records() for h, data in r.companions.items()}


def record_of_kind(kind: str) -> ConverterRecord | None:
    """The first record of a kind (``grid`` has one per codec: the first), or None."""
    return next((r for r in records() if r.kind == kind), None)


def custom_record(target: str) -> ConverterRecord:
    """A record for a user's ``"module:function"`` converter, read from its signature and module.

    The function's keyword parameters are its options (any, with ``**options``); it
    sizes its own voxels when it takes ``resolution`` and may be split when it takes
    ``ijk_box``; its module's ``bounds``, ``index_box`` and ``clip_refusal`` are used
    where it has them.

    Raises
    ------
    InvalidInputError
        If ``target`` is not ``module:function``.
    """
    if not isinstance(target, str) or ":" not in target:
        raise InvalidInputError(f"converter must be 'module:function', got {target!r}")
    module_name = target.split(":")[0]
    params = keyword_parameters(load_target(target))
    module = importlib.import_module(module_name)
    has = {name: f"{module_name}:{name}" if callable(getattr(module, name, None)) else None
           for name in ("bounds", "index_box", "clip_refusal")}
    return ConverterRecord(
        "custom", (), target, options=None if params is None else frozenset(params) - {"path", "voxel_size", "half_width"},
        sizing=Sizing.CONVERTER if params is not None and "resolution" in params else Sizing.BOUNDS,
        split=SplitPolicy() if params is not None and "ijk_box" in params else None, world_unit=None, **has)


def keyword_parameters(func: Callable) -> frozenset[str] | None:
    """Names a function takes by keyword; None when it takes ``**kwargs`` (anything)."""
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return frozenset()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return None
    return frozenset(n for n, p in params.items()
                     if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD))

