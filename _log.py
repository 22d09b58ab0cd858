"""Module loggers that import :mod:`logging` only when a record can be seen.

``logging`` and what it brings (traceback, linecache, tokenize, string, threading...)
take about 10 ms to import, some 5% of numpy's own import: on a small ``distmap info``
or ``distmap render`` that is a cost of the command, paid for debug records nobody reads.

A debug or info record is dropped unless something has configured logging (a level
below WARNING, a handler), and nothing can configure it without importing it. So while
``logging`` is not imported, :meth:`Logger.debug` and :meth:`Logger.info` drop their
record, as the root logger's default level (WARNING) would; from WARNING up a record
imports ``logging`` and is logged as usual (with no handler configured, by logging's
last-resort handler on stderr). Once anything has imported ``logging``, every call goes
to ``logging.getLogger(name)`` with the caller's location, so records, levels, handlers
and ``caplog`` behave exactly as with a plain module logger.

>>> from distmap._log import get_logger
>>> logger = get_logger("distmap.example")
>>> logger.debug("%d leaves", 3)    # dropped, or logged when logging is set up
"""

from __future__ import annotations

import sys

__all__ = ["Logger", "get_logger"]


class Logger:
    """The logger of one module, by name: the subset of :class:`logging.Logger` that
    distmap's modules call (``debug``, ``info``, ``warning``, ``error``)."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name

    def _logger(self):
        import logging

        return logging.getLogger(self.name)

    def debug(self, msg, *args, **kwargs) -> None:
        if "logging" in sys.modules:
            self._logger().debug(msg, *args, stacklevel=2, **kwargs)

    def info(self, msg, *args, **kwargs) -> None:
        if "logging" in sys.modules:
            self._logger().info(msg, *args, stacklevel=2, **kwargs)

    def warning(self, msg, *args, **kwargs) -> None:
        self._logger().warning(msg, *args, stacklevel=2, **kwargs)

    def error(self, msg, *args, **kwargs) -> None:
        self._logger().error(msg, *args, stacklevel=2, **kwargs)


def get_logger(name: str) -> Logger:
    """The logger of module ``name`` (``get_logger(__name__)``), in place of
    ``logging.getLogger(__name__)``."""
    return Logger(name)
