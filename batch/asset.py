"""Running one asset in a worker: convert it whole, convert one part of a split, or stitch the parts."""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from distmap import __version__
from distmap.batch import keys
from distmap.batch.sizing import (
    SplitPlan,
    _record,
    _split_plan,
    cad_unit,
    estimate_memory,
    probe_bounds,
    resolve_voxel_size,
)
from distmap.batch.specs import (
    _SPLIT,
    DEFAULT_RESOLUTION,
    PARTS_DIR,
    REFUSED,
    SIDECAR_VERSION,
    THUMBNAIL_SIZE,
    AssetSpec,
    Status,
    _jsonable,
    _write_json,
    output_path,
)
from distmap.batch.tasks import Record, Task, TaskKind
from distmap.errors import InputError, InvalidInputError, ResourceLimitError

logger = logging.getLogger("distmap.batch")

# -- one asset (runs in a worker) ---------------------------------------------------
AssetRecord = Record
"""The sidecar of one asset (a read-only mapping over its JSON object); see :func:`run_asset`."""


class _Capture(logging.Handler):
    """distmap's warnings logged by this thread (a Dask worker runs several assets at once)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.messages: list[str] = []

    def emit(self, record):
        if record.thread == self.thread:
            self.messages.append(f"{record.name}: {record.getMessage()}")


def _reset_peak_rss() -> None:
    """Start the worker's peak-memory count afresh, so the next figure is this asset's.

    Linux keeps the high-water mark of resident memory per process (``VmHWM``) and resets
    it when ``5`` is written to ``/proc/self/clear_refs``; elsewhere nothing is reset and
    the figure is the process's peak so far. A worker running several assets at once (Dask
    threads) has one count: each figure is then the process's peak since the latest start.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:  # not Linux, or /proc read-only: the figure stays the process's peak
        pass


def _peak_rss_mib() -> float | None:
    """Peak resident memory since :func:`_reset_peak_rss`, MiB (``None`` where unknown).

    ``VmHWM`` on Linux: ``ru_maxrss`` would count the forking parent's peak (Linux carries
    it over fork and exec) and every earlier asset's in the same worker.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:  # not Linux: the process's peak so far
        pass
    try:
        import resource

        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return round(kb / 1024.0 if sys.platform != "darwin" else kb / 2**20, 1)
    except (ImportError, OSError):
        return None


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
        :func:`distmap.render.evaluate.evaluate`, and write its error viewer.
    thumbnails : bool
        Render ``NAME.png`` with :func:`distmap.render.render_grid`.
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
    Record
        The sidecar (a read-only mapping, as written): ``name``, ``source``, ``kind``, ``status``, ``key``, ``settings``,
        ``voxel_size``, ``stages`` (seconds per stage), ``seconds``, ``active_voxels``,
        ``grids`` (summaries), ``file_bytes``, ``output``, ``thumbnail``,
        ``diagnostics`` (grid metadata), ``warnings``, ``evaluation``,
        ``peak_rss_mib`` (the worker's peak resident memory while this asset ran), ``worker``,
        ``attempt`` and, on failure, ``error``,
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
        "distmap": __version__, "code": keys.code_fingerprint(), "sidecar_version": SIDECAR_VERSION,
        "started": time.time(),
    }
    _reset_peak_rss()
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
    return Record(rec)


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


def _part_task(task: Task, rec: AssetRecord, n: int) -> Task:
    """The task converting box ``n`` of a split asset (from its first task and record)."""
    plan = rec["split"]
    folder = f"{PARTS_DIR}/{rec.name}-{task.key[:12]}"
    return task.replace(kind=TaskKind.PART, part=n, part_count=len(plan["boxes"]), box=plan["boxes"][n],
                        voxel_size=plan["voxel_size"], options=plan["options"], folder=folder,
                        file=f"{folder}/part-{n:04d}.npz", attempt=1)


def _run_part(task: Task) -> Record:
    """Convert one box of a split asset into its part file; return a small record."""
    from distmap.converters.dispatch import convert_with
    from distmap.formats import npz

    spec = AssetSpec.from_dict(task.spec)
    rec = {"name": spec.name, "part": task.part, "box": task.box, "status": Status.FAILED.value,
           "worker": f"{socket.gethostname()}:{os.getpid()}", "attempt": task.attempt, "warnings": []}
    _reset_peak_rss()
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            options = {**task.options, "ijk_box": task.box}
            grids = convert_with(_record(spec), spec.path, voxel_size=task.voxel_size, half_width=spec.half_width,
                                 options=options)
            path = Path(task.out_dir) / task.file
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
    return Record(rec)


def _stitch_task(task: Task, plan_rec: AssetRecord, part_recs: list, started: float) -> Task:
    """The task that stitches a split asset's parts and finishes it."""
    pre = {k: plan_rec[k] for k in _PLAN_FIELDS if k in plan_rec}
    parts = {"plan": plan_rec["split"], "pre": pre, "pre_stages": plan_rec.get("stages", {}),
             "folder": f"{PARTS_DIR}/{plan_rec.name}-{task.key[:12]}",
             "records": [{k: r.get(k) for k in ("part", "box", "seconds", "worker", "peak_rss_mib", "leaf_count",
                                                "warnings")} for r in part_recs],
             "started": started}
    return task.replace(kind=TaskKind.STITCH, parts=parts, attempt=1)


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


def _execute(task: Task) -> AssetRecord:
    """Entry point of a worker: ``task`` is plain data (picklable, Dask-friendly).

    Its ``kind`` is ``asset`` (convert, or plan a split), ``part`` (one box of a split
    asset) or ``stitch`` (join a split asset's parts and finish it).
    """
    if task.records:
        from distmap.converters.registry import adopt

        adopt(task.records)
    if task.kind is TaskKind.PART:
        return Record.of(_run_part(task))
    spec = AssetSpec.from_dict(task.spec)
    return run_asset(spec, task.out_dir, key=task.key, evaluate=task.evaluate, thumbnails=task.thumbnails,
                     memory_limit=task.memory_limit, attempt=task.attempt, split=task.split, parts=task.parts)


def _failure(task: Task, error_type: str, message: str, *, deterministic: bool = False) -> AssetRecord:
    """The sidecar the parent writes when a worker could not (timeout, death).

    For a part of a split asset nothing is written: the run fails the asset.
    """
    spec = AssetSpec.from_dict(task.spec)
    rec = {
        "name": spec.name, "source": str(spec.path), "status": Status.FAILED.value, "key": task.key,
        "settings": spec.settings(), "spec": spec.to_dict(), "stages": {}, "warnings": [],
        "attempt": task.attempt, "distmap": __version__, "sidecar_version": SIDECAR_VERSION,
        "error": f"{error_type}: {message}", "error_type": error_type, "deterministic": bool(deterministic),
        "seconds": task.elapsed, "finished": time.time(),
    }
    if task.kind is TaskKind.PART:
        rec["part"] = task.part
    else:
        _write_json(Path(task.out_dir) / spec.sidecar_name, rec)
    return Record(rec)


def _refused_record(spec: AssetSpec, out: Path, reason: str) -> AssetRecord:
    """The sidecar of an asset the run will not convert (written; nothing else is)."""
    rec = {
        "name": spec.name, "source": str(spec.path), "status": Status.FAILED.value, "key": None,
        "settings": spec.settings(), "spec": spec.to_dict(), "stages": {}, "warnings": [], "attempt": 0,
        "distmap": __version__, "sidecar_version": SIDECAR_VERSION, "error": f"{REFUSED}: {reason}",
        "error_type": REFUSED, "deterministic": True, "seconds": 0.0, "finished": time.time(),
    }
    _write_json(out / spec.sidecar_name, rec)
    return Record(rec)
