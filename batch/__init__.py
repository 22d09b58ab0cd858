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

The package's modules, one job each: :mod:`~distmap.batch.specs` (an asset's
specification, statuses), :mod:`~distmap.batch.manifests` (folders, globs and
manifests to specs), :mod:`~distmap.batch.keys` (content keys), :mod:`~distmap.batch.sizing`
(bounds, voxel size, memory, the plan of a split), :mod:`~distmap.batch.asset` (one
asset in a worker: whole, part, stitch), :mod:`~distmap.batch.executors` (local pool,
Dask, inline), :mod:`~distmap.batch.run` (the run loop, refusals, the sweep) and
:mod:`~distmap.batch.summary`; :mod:`~distmap.batch.tasks` holds the :class:`Task` a worker
runs and the :class:`Record` (an asset's sidecar) it returns. What each converter can do (bounds, sizing, split
policy) is its record in :mod:`distmap.converters.registry`.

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

from distmap.batch.asset import AssetRecord, run_asset
from distmap.batch.executors import DaskExecutor, LocalExecutor
from distmap.batch.keys import CODE_FOLDERS, asset_key, code_fingerprint, file_digest, source_fingerprint
from distmap.batch.manifests import (
    SCRIPT_FIELD,
    SCRIPT_SUFFIX,
    Origin,
    collect_assets,
    is_manifest,
    load_config,
    load_manifest,
)
from distmap.batch.run import RUN_LOCK, BatchResult, run_batch, sweep_stale_temporaries
from distmap.batch.sizing import SplitPlan, cad_unit, estimate_memory, probe_bounds, resolve_voxel_size
from distmap.batch.specs import (
    CONVERTER_OPTIONS,
    DEFAULT_RESOLUTION,
    EXPORT_OPTIONS,
    PARTS_DIR,
    REFUSED,
    SIDECAR_VERSION,
    THUMBNAIL_SIZE,
    AssetSpec,
    OutputFormat,
    Status,
    output_path,
    replace_spec,
    safe_name,
)
from distmap.batch.summary import write_summary
from distmap.batch.tasks import Record, Task, TaskKind
from distmap.units import parse_bytes

__all__ = [
    "OutputFormat",
    "Status",
    "AssetSpec",
    "AssetRecord",
    "Record",
    "Task",
    "TaskKind",
    "BatchResult",
    "SplitPlan",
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
    "CODE_FOLDERS",
    "CONVERTER_OPTIONS",
    "EXPORT_OPTIONS",
    "PARTS_DIR",
    "REFUSED",
    "RUN_LOCK",
    "SCRIPT_SUFFIX",
    "SIDECAR_VERSION",
    "THUMBNAIL_SIZE",
    "cad_unit",
    "is_manifest",
    "replace_spec",
    "safe_name",
    "source_fingerprint",
    "write_summary",
]
