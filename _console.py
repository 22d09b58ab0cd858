"""How the command line shows progress (:mod:`distmap.progress` stages) and warnings.

Only the CLI imports this. On a terminal, a live display with percent, elapsed time
and ETA (rich, when installed); otherwise plain timestamped lines on stderr, one when
a stage starts, "<stage> completed in X ms" when it ends (as OpenVDB's ``vdb_tool``
logs), and a line with percent and ETA at most every few seconds in between.

Verbosity: 0 (``-q``) shows nothing but warnings and errors; 1 (default) the outer three
levels of stages; 2 (``-v``) every stage and the time of each named step.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from distmap.progress import Stage

__all__ = ["LineReporter", "make_reporter", "warn"]

#: Deepest stage shown without -v (0: the command; 1: a converter; 2: its parts, as CAD's exact distances).
_DEFAULT_DEPTH = 2
#: Seconds between two progress lines of one stage on a pipe.
_LINE_INTERVAL = 2.0


def _stamp() -> str:
    t = time.time()
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t % 1 * 1000):03d}"


def _seconds(s: float) -> str:
    return f"{s:.0f} s" if s >= 10 else f"{s:.1f} s"


def warn(message: str, *, stream: TextIO | None = None) -> None:
    """Print a warning line on stderr (shown at every verbosity, ``-q`` included)."""
    print(f"warning: {message}", file=sys.stderr if stream is None else stream, flush=True)


class LineReporter:
    """Timestamped lines, for logs and pipes."""

    def __init__(self, verbosity: int = 1, stream: TextIO | None = None):
        self.verbosity = verbosity
        self.stream = sys.stderr if stream is None else stream
        self._last: dict[int, float] = {}
        self._steps: dict[int, int] = {}

    def _shown(self, s: Stage) -> bool:
        return self.verbosity >= 2 or s.depth <= _DEFAULT_DEPTH

    def _print(self, s: Stage, text: str) -> None:
        print(f"{_stamp()} {'  ' * s.depth}{text}", file=self.stream, flush=True)

    def stage_started(self, s: Stage) -> None:
        if self._shown(s):
            self._last[id(s)] = time.perf_counter()
            self._print(s, f"{s.name} ...")

    def stage_updated(self, s: Stage) -> None:
        if not self._shown(s):
            return
        if self.verbosity >= 2:
            seen = self._steps.get(id(s), 0)
            for name, seconds in s.steps[seen:]:
                self._print(s, f"  {name} completed in {1e3 * seconds:.0f} ms")
            self._steps[id(s)] = len(s.steps)
        now = time.perf_counter()
        if s.fraction is not None and now - self._last.get(id(s), 0.0) >= _LINE_INTERVAL:
            self._last[id(s)] = now
            eta = s.eta
            self._print(s, f"{s.name}: {100 * s.fraction:.0f}%"
                           + ("" if eta is None else f", eta {_seconds(eta)}"))

    def stage_finished(self, s: Stage) -> None:
        self._last.pop(id(s), None)
        self._steps.pop(id(s), None)
        if self._shown(s):
            self._print(s, f"{s.name} {'failed' if s.failed else 'completed'} in {1e3 * s.elapsed:.0f} ms")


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
