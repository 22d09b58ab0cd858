"""Sizing and splitting: an asset's bounds, voxel size and memory need, and the plan of a split."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from distmap.batch.specs import DEFAULT_RESOLUTION, AssetSpec, _jsonable
from distmap.converters import registry
from distmap.errors import FormatError, InvalidInputError, ResourceLimitError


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
