"""Progress of long steps: the library opens stages, the caller decides how to show them.

Library code never prints. A long step opens a :func:`stage` (optionally with a
``total`` of work units it advances through, or named ``step``\\ s it marks as it
goes); whoever called the library installs a :class:`Reporter` with
:func:`reporting` to see them. With no reporter installed a stage costs two clock
reads and one debug log record (``distmap.progress``: "<stage> completed in X ms",
as OpenVDB's ``vdb_tool`` prints per step), so converters, the renderer and the
evaluator report unconditionally.

The reporter lives in a :class:`contextvars.ContextVar`, so it follows the call
stack of one thread (and of asyncio tasks) without being threaded through every
function's arguments, and two callers in two threads do not see each other's
stages. Work handed to a thread pool reports from the thread that waits for it.

Example
-------
>>> from distmap import progress
>>> class Collect:
...     def __init__(self):
...         self.events = []
...     def stage_started(self, s):
...         self.events.append(("start", s.name))
...     def stage_updated(self, s):
...         self.events.append(("update", s.name, s.done))
...     def stage_finished(self, s):
...         self.events.append(("finish", s.name))
>>> rep = Collect()
>>> with progress.reporting(rep):
...     with progress.stage("work", total=2) as s:
...         s.advance()
...         s.advance()
>>> rep.events
[('start', 'work'), ('update', 'work', 1.0), ('update', 'work', 2.0), ('finish', 'work')]
"""

from __future__ import annotations

import contextvars
import functools
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import ParamSpec, Protocol, TypeVar

from distmap._log import get_logger

_P = ParamSpec("_P")
_R = TypeVar("_R")

__all__ = ["Reporter", "Stage", "reporting", "stage", "staged", "step", "current_reporter", "current_stage"]

logger = get_logger(__name__)


@dataclass(eq=False)
class Stage:
    """One long step in progress.

    Attributes
    ----------
    name : str
        What is being done, for people ("mesh: band distances").
    total : float or None
        Work units to do, when known (then :attr:`fraction` and :attr:`eta` are known).
    done : float
        Work units done so far.
    depth : int
        0 for an outermost stage, 1 for a stage opened inside it, and so on.
    started, ended : float
        ``time.perf_counter()`` at the start and the end (None while running).
    steps : list of (str, float)
        Named steps marked with :meth:`step`: name and seconds each took.
    failed : bool
        True when the stage ended by an exception.
    announce : bool
        Say the start at once, however quick the stage turns out (a reporter may
        otherwise hold back the start of a quick step and print only its end).
    """

    name: str
    total: float | None = None
    done: float = 0.0
    depth: int = 0
    started: float = field(default_factory=time.perf_counter)
    ended: float | None = None
    steps: list[tuple[str, float]] = field(default_factory=list)
    failed: bool = False
    announce: bool = False
    _reporter: Reporter | None = field(default=None, repr=False)
    _last: float = field(default=0.0, repr=False)

    @property
    def elapsed(self) -> float:
        """Seconds since the start (to the end once ended)."""
        return (time.perf_counter() if self.ended is None else self.ended) - self.started

    @property
    def fraction(self) -> float | None:
        """Share done in [0, 1], or None without a total."""
        if not self.total:
            return None
        return min(max(self.done / self.total, 0.0), 1.0)

    @property
    def eta(self) -> float | None:
        """Seconds left at the rate so far, or None before any progress or without a total."""
        f = self.fraction
        if f is None or f <= 0.0:
            return None
        return self.elapsed * (1.0 - f) / f

    def advance(self, amount: float = 1.0) -> None:
        """Mark ``amount`` more work units done."""
        self.done += float(amount)
        if self._reporter is not None:
            self._reporter.stage_updated(self)

    def step(self, name: str) -> None:
        """Mark the named step that just ended (the time since the previous one), and advance by 1."""
        now = time.perf_counter()
        self.steps.append((name, now - (self._last or self.started)))
        self._last = now
        logger.debug("%s: %s completed in %.0f ms", self.name, name, 1e3 * self.steps[-1][1])
        self.advance(1.0)


class Reporter(Protocol):
    """What :func:`reporting` installs: told when a stage starts, moves and ends."""

    def stage_started(self, stage: Stage) -> None: ...

    def stage_updated(self, stage: Stage) -> None: ...

    def stage_finished(self, stage: Stage) -> None: ...


_REPORTER: contextvars.ContextVar[Reporter | None] = contextvars.ContextVar("distmap_progress_reporter",
                                                                           default=None)
_DEPTH: contextvars.ContextVar[int] = contextvars.ContextVar("distmap_progress_depth", default=0)
_CURRENT: contextvars.ContextVar[Stage | None] = contextvars.ContextVar("distmap_progress_stage", default=None)


def current_stage() -> Stage | None:
    """The innermost stage open in this context, if any."""
    return _CURRENT.get()


def step(name: str) -> None:
    """Mark the named step that just ended on the innermost open stage (nothing outside any)."""
    s = _CURRENT.get()
    if s is not None:
        s.step(name)


def current_reporter() -> Reporter | None:
    """The reporter installed in this context, if any."""
    return _REPORTER.get()


@contextmanager
def reporting(reporter: Reporter | None) -> Iterator[Reporter | None]:
    """Install ``reporter`` for the stages opened inside the ``with`` block (None: none)."""
    token = _REPORTER.set(reporter)
    depth = _DEPTH.set(0)
    current = _CURRENT.set(None)
    try:
        yield reporter
    finally:
        _CURRENT.reset(current)
        _DEPTH.reset(depth)
        _REPORTER.reset(token)


@contextmanager
def stage(name: str, *, total: float | None = None, announce: bool = False) -> Iterator[Stage]:
    """Open a stage named ``name`` for the ``with`` block; yields the :class:`Stage`.

    Parameters
    ----------
    name : str
        What is being done.
    total : float, optional
        Work units the block will :meth:`~Stage.advance` through (or steps it will mark).
    announce : bool
        Have the start said at once (:attr:`Stage.announce`).
    """
    rep = _REPORTER.get()
    s = Stage(name, None if total is None else float(total), depth=_DEPTH.get(), announce=announce, _reporter=rep)
    token = _DEPTH.set(s.depth + 1)
    current = _CURRENT.set(s)
    if rep is not None:
        rep.stage_started(s)
    try:
        yield s
    except BaseException:
        s.failed = True
        raise
    finally:
        _CURRENT.reset(current)
        _DEPTH.reset(token)
        s.ended = time.perf_counter()
        logger.debug("%s %s in %.0f ms", name, "failed" if s.failed else "completed", 1e3 * s.elapsed)
        if rep is not None:
            rep.stage_finished(s)


def staged(name: str, *, total: float | None = None) -> Callable[[Callable[_P, _R]], Callable[_P, _R]]:
    """Decorator: run the function inside ``stage(name, total=total)`` (its steps mark that stage)."""

    def wrap(func: Callable[_P, _R]) -> Callable[_P, _R]:
        @functools.wraps(func)
        def run(*args: _P.args, **kwargs: _P.kwargs) -> _R:
            with stage(name, total=total):
                return func(*args, **kwargs)

        return run

    return wrap
