"""How the command line shows progress (:mod:`distmap.progress` stages) and warnings.

Only the CLI imports this. On a terminal, a live display with percent, elapsed time
and ETA (rich, when installed); otherwise plain timestamped lines on stderr, one when
a stage has run a quarter of a second, "<stage> completed in X ms" when it ends (as OpenVDB's
``vdb_tool`` logs), and a line with percent and ETA every few seconds in between.

Verbosity: 0 (``-q``) shows nothing but warnings and errors; 1 (default) the outer three
levels of stages; 2 (``-v``) every stage and the time of each named step.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

from distmap.progress import Stage

__all__ = ["LineReporter", "make_reporter", "warn"]

#: Deepest stage shown without -v (0: the command; 1: a converter; 2: its parts, as CAD's exact distances).
_DEFAULT_DEPTH = 2
#: Seconds between two progress lines of one stage on a pipe.
_LINE_INTERVAL = 2.0
#: Seconds a stage runs before its first line: quicker steps print only their end.
START_DELAY = 0.25
#: Seconds without a line after which a running stage says where it is.
HEARTBEAT = 15.0
#: How often the ticker looks.
_TICK = 0.1


def _stamp() -> str:
    t = time.time()
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t % 1 * 1000):03d}"


def _seconds(s: float) -> str:
    return f"{s:.0f} s" if s >= 10 else f"{s:.1f} s"


def warn(message: str, *, stream: TextIO | None = None) -> None:
    """Print a warning line on stderr (shown at every verbosity, ``-q`` included)."""
    print(f"warning: {message}", file=sys.stderr if stream is None else stream, flush=True)


class LineReporter:
    """Timestamped lines, for logs and pipes.

    A stage's first line waits :data:`START_DELAY` seconds, so a step that is over at
    once (or a command that fails on its input) prints only its result or its error; a
    step still running then gets its line, and one every :data:`HEARTBEAT` seconds (with
    percent and ETA when known), from a ticker thread, so a log never goes silent.
    """

    def __init__(self, verbosity: int = 1, stream: TextIO | None = None):
        self.verbosity = verbosity
        self.stream = sys.stderr if stream is None else stream
        self._lock = threading.Lock()
        self._open: dict[int, Stage] = {}
        self._said: dict[int, float] = {}  # stage -> time of its last line
        self._steps: dict[int, int] = {}
        self._stop: threading.Event | None = None
        self._ticker: threading.Thread | None = None

    def _shown(self, s: Stage) -> bool:
        return self.verbosity >= 2 or s.depth <= _DEFAULT_DEPTH

    def _print(self, s: Stage, text: str) -> None:
        print(f"{_stamp()} {'  ' * s.depth}{text}", file=self.stream, flush=True)

    def _say_started(self, s: Stage, now: float) -> None:
        """Print the start line of ``s`` and of the stages around it not yet said (outer first)."""
        for o in sorted(self._open.values(), key=lambda x: x.depth):
            if o.depth <= s.depth and id(o) not in self._said:
                self._said[id(o)] = now
                self._print(o, f"{o.name} ...")

    def _tick(self, stop: threading.Event) -> None:
        # Its own event, not self._stop: the last stage to finish clears that attribute
        # (under the lock) while this loop may be between two looks.
        while not stop.wait(_TICK):
            now = time.perf_counter()
            with self._lock:
                for s in list(self._open.values()):
                    if id(s) not in self._said:
                        if now - s.started >= START_DELAY:
                            self._say_started(s, now)
                    elif now - self._said[id(s)] >= HEARTBEAT:
                        self._said[id(s)] = now
                        self._print(s, f"{s.name}: {self._where(s)}")

    @staticmethod
    def _where(s: Stage) -> str:
        text = f"{_seconds(s.elapsed)} so far"
        if s.fraction is not None:
            text = f"{100 * s.fraction:.0f}%, " + text + ("" if s.eta is None else f", eta {_seconds(s.eta)}")
        return text

    def stage_started(self, s: Stage) -> None:
        if not self._shown(s):
            return
        with self._lock:
            self._open[id(s)] = s
            if s.announce:
                self._say_started(s, time.perf_counter())
            if self._ticker is None:
                self._stop = threading.Event()
                self._ticker = threading.Thread(target=self._tick, args=(self._stop,), name="distmap-progress",
                                                daemon=True)
                self._ticker.start()

    def stage_updated(self, s: Stage) -> None:
        if not self._shown(s):
            return
        with self._lock:
            now = time.perf_counter()
            if self.verbosity >= 2:
                seen = self._steps.get(id(s), 0)
                if len(s.steps) > seen:
                    self._say_started(s, now)
                for name, seconds in s.steps[seen:]:
                    self._print(s, f"  {name} completed in {1e3 * seconds:.0f} ms")
                self._steps[id(s)] = len(s.steps)
            if s.fraction is not None and id(s) in self._said and now - self._said[id(s)] >= _LINE_INTERVAL:
                self._said[id(s)] = now
                self._print(s, f"{s.name}: {self._where(s)}")

    def stage_finished(self, s: Stage) -> None:
        if not self._shown(s):
            return
        with self._lock:
            self._open.pop(id(s), None)
            self._steps.pop(id(s), None)
            said = self._said.pop(id(s), None) is not None
            # A failure the error message will report, and that no line announced, stays quiet.
            if said or not s.failed:
                self._print(s, f"{s.name} {'failed' if s.failed else 'completed'} in {1e3 * s.elapsed:.0f} ms")
            ticker, stop = self._ticker, self._stop
            if not self._open:
                self._ticker = self._stop = None
        if not self._open and ticker is not None and stop is not None:
            stop.set()
            ticker.join()


class _RichReporter:
    """A live display on a terminal: one line per running stage with percent, elapsed and ETA."""

    def __init__(self, verbosity: int = 1):
        from rich.console import Console
        from rich.progress import (BarColumn, Progress, SpinnerColumn, TaskProgressColumn, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        self.verbosity = verbosity
        self.console = Console(stderr=True)
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 TaskProgressColumn(), TimeElapsedColumn(), TextColumn("eta"),
                                 TimeRemainingColumn(), console=self.console, transient=True)
        self._tasks: dict[int, object] = {}
        self._steps: dict[int, int] = {}
        self._open = 0

    def _shown(self, s: Stage) -> bool:
        return self.verbosity >= 2 or s.depth <= _DEFAULT_DEPTH

    def stage_started(self, s: Stage) -> None:
        if not self._shown(s):
            return
        if self._open == 0:
            self.progress.start()
        self._open += 1
        self._tasks[id(s)] = self.progress.add_task("  " * s.depth + s.name, total=s.total)

    def stage_updated(self, s: Stage) -> None:
        task = self._tasks.get(id(s))
        if task is None:
            return
        self.progress.update(task, completed=s.done, total=s.total)  # type: ignore[arg-type]
        if self.verbosity >= 2:
            seen = self._steps.get(id(s), 0)
            for name, seconds in s.steps[seen:]:
                self.progress.console.print(f"{'  ' * s.depth}  {s.name}: {name} completed in "
                                            f"{1e3 * seconds:.0f} ms", highlight=False, markup=False)
            self._steps[id(s)] = len(s.steps)

    def stage_finished(self, s: Stage) -> None:
        task = self._tasks.pop(id(s), None)
        self._steps.pop(id(s), None)
        if task is None:
            return
        self.progress.remove_task(task)  # type: ignore[arg-type]
        if self.verbosity >= 2 or s.depth == 0:
            self.progress.console.print(f"{'  ' * s.depth}{s.name} {'failed' if s.failed else 'completed'} in "
                                        f"{1e3 * s.elapsed:.0f} ms", highlight=False, markup=False)
        self._open -= 1
        if self._open == 0:
            self.progress.stop()


def make_reporter(verbosity: int):
    """The reporter for this verbosity and stderr: None when quiet, a live display on a
    terminal (when rich is installed), timestamped lines otherwise."""
    if verbosity <= 0:
        return None
    if sys.stderr.isatty():
        try:
            return _RichReporter(verbosity)
        except ImportError:
            pass
    return LineReporter(verbosity)
