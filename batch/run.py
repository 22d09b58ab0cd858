"""The run: which assets are up to date, what is refused, the executor's loop, and the sweep of temporaries."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import stat
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from distmap.batch.asset import AssetRecord, _failure, _part_task, _refused_record, _stitch_task
from distmap.batch.executors import DaskExecutor, LocalExecutor, _InlineExecutor
from distmap.batch.keys import asset_key
from distmap.batch.specs import (
    _SUMMARY_FILES,
    PARTS_DIR,
    REFUSED,
    AssetSpec,
    Status,
    output_path,
)
from distmap.batch.summary import write_summary
from distmap.batch.tasks import Record, Task, TaskKind
from distmap.errors import InvalidInputError
from distmap.formats.atomic import temporary_target
from distmap.formats.writers import OUTPUT_FORMATS

logger = logging.getLogger("distmap.batch")

def _drive(executor, tasks: list[Task], *, retry: int, finished: Callable[[AssetRecord], None]) -> None:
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
            rec = Record.of(rec)
            name = task.name
            if rec.failed and not rec.deterministic and task.attempt <= retry:
                logger.info("retrying %s after %s", name, rec.error)
                executor.submit(task.replace(attempt=task.attempt + 1))
                continue
            if task.kind is TaskKind.PART:
                state = splits.get(name)
                if state is None:  # the asset has failed already
                    continue
                if rec.failed:
                    del splits[name]
                    executor.discard(name)
                    a, b = task.box
                    finished(_failure(state["task"], rec.error_type or "Error",
                                      f"part {task.part + 1} of {task.part_count} (index box {a}..{b}): "
                                      f"{rec.error}", deterministic=rec.deterministic))
                    continue
                state["parts"][task.part] = rec
                if all(r is not None for r in state["parts"]):
                    del splits[name]
                    executor.submit(_stitch_task(state["task"], state["record"], state["parts"], state["started"]))
                continue
            if rec.planned_split:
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


def _previous(out: Path, spec: AssetSpec, key: str) -> dict | None:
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
                rec = Record({**old, "status": Status.UP_TO_DATE.value, "stages": {}, "seconds": 0.0,
                              "converted_seconds": old.get("seconds")})
            else:
                rec = Record({**old, "cached": True})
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
            from distmap.converters.registry import added

            tasks = [Task(TaskKind.ASSET, spec.to_dict(), str(out), key, evaluate=evaluate, thumbnails=thumbnails,
                          memory_limit=limit, timeout=spec.timeout or timeout, split=split, records=added())
                     for spec, key in todo]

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
#: File in the output folder a run holds locked while it runs (an exclusive ``flock``).
RUN_LOCK = ".distmap-run.lock"
#: Suffixes of what a run writes (grids, thumbnails, sidecars, summaries): the only
#: temporaries :func:`sweep_stale_temporaries` removes are of files with these.
_WRITTEN_SUFFIXES = (*OUTPUT_FORMATS, ".png", ".json", ".csv", ".html", ".md")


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

    Only regular files named as :func:`~distmap.formats.atomic.atomic_path` names
    its temporaries (:func:`~distmap.formats.atomic.temporary_target`) for a file a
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
