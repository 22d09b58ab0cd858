"""Executors: a pool of local worker processes, a Dask cluster, or this process (``jobs=0``)."""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass

from distmap.batch.asset import AssetRecord, _execute, _failure
from distmap.batch.sizing import _total_memory
from distmap.batch.tasks import Task, TaskKind
from distmap.errors import ConversionError, InvalidInputError

logger = logging.getLogger("distmap.batch")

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


_WORKER_CMD = ("import sys; from distmap.batch.executors import _worker_main; "
               "_worker_main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))")


@dataclass
class _Slot:
    proc: subprocess.Popen
    send: object
    recv: object
    task: Task | None = None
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
        self._done: list[tuple[Task, AssetRecord]] = []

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

    def submit(self, task: Task) -> None:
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

    def poll(self, wait: float) -> list[tuple[Task, AssetRecord]]:
        """Wait up to ``wait`` seconds; return ``(task, record)`` of finished assets."""
        from multiprocessing.connection import wait as mp_wait

        busy = [s for s in self._slots if s.task is not None]
        starting = [s for s in self._slots if not s.ready]
        if busy or starting:
            now = time.monotonic()
            deadlines = [s.started + s.task.timeout for s in busy if s.task.timeout]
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
                    task = task.replace(elapsed=elapsed)
                    self._retire(slot)
                    self._done.append((task, _failure(task, "WorkerDied", f"the worker process died ({why})")))
                elif task.timeout and elapsed > task.timeout:
                    task = task.replace(elapsed=elapsed)
                    self._retire(slot)
                    self._done.append((task, _failure(task, "Timeout", f"did not finish in {task.timeout:g} s")))
        else:
            time.sleep(min(wait, 0.05))
        self._dispatch()
        done, self._done = self._done, []
        return done

    def discard(self, name: str) -> None:
        """Drop the queued parts of asset ``name`` (its running ones finish; the run ignores them)."""
        self._queue = deque(t for t in self._queue if not (t.kind is TaskKind.PART and t.name == name))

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

    def submit(self, task: Task) -> None:
        what = f"part{task.part}" if task.kind is TaskKind.PART else task.kind.value
        key = f"distmap-batch-{task.name}-{what}-{uuid.uuid4().hex[:8]}"
        fut = self.client.submit(_execute, task, key=key, pure=False)
        self._futures[key] = (fut, task)

    @property
    def pending(self) -> int:
        return len(self._futures)

    def poll(self, wait: float) -> list[tuple[Task, AssetRecord]]:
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
        timed = {k: t for k, (_, t) in self._futures.items() if t.timeout}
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
            if start is not None and now - start > task.timeout:
                fut, _ = self._futures.pop(key)
                self._started.pop(key, None)
                fut.cancel()
                # A running task cannot be interrupted: end its worker process (the
                # nanny starts a new one; tasks queued there go to other workers).
                try:
                    self.client.run(_exit_worker, workers=[where[key]], wait=False)
                except Exception as exc:  # noqa: BLE001 - distributed re-raises remote errors as Exception
                    logger.warning("could not stop Dask worker %s: %s", where[key], exc)
                task = task.replace(elapsed=now - start)
                done_out.append((task, _failure(task, "Timeout", f"did not finish in {task.timeout:g} s")))

    def discard(self, name: str) -> None:
        """Cancel the parts of asset ``name`` that have not finished (the run ignores any result)."""
        for key, (fut, task) in list(self._futures.items()):
            if task.kind is TaskKind.PART and task.name == name:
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

    def submit(self, task: Task) -> None:
        self._queue.append(task)

    @property
    def pending(self) -> int:
        return len(self._queue)

    def poll(self, wait: float) -> list[tuple[Task, AssetRecord]]:
        task = self._queue.popleft()
        return [(task, _execute(task))]

    def discard(self, name: str) -> None:
        self._queue = deque(t for t in self._queue if not (t.kind is TaskKind.PART and t.name == name))

    def close(self) -> None:
        self._queue.clear()
