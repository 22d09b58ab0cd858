"""The distmap exception tree.

Every error distmap raises derives from :class:`DistmapError` and also from the
builtin that fits it, so callers can catch either ``DistmapError`` or, say,
``ValueError``. The CLI maps :class:`InputError` subclasses to exit code 2
(bad input) and everything else to exit code 1.
"""

from __future__ import annotations

__all__ = [
    "DistmapError",
    "InputError",
    "InvalidInputError",
    "FormatError",
    "UnsupportedFormatError",
    "ResourceLimitError",
    "MissingDependencyError",
    "ConversionError",
]


class DistmapError(Exception):
    """Base class of every error raised by distmap."""


class InputError(DistmapError):
    """Base class of errors caused by the caller's input (CLI exit code 2)."""


class InvalidInputError(InputError, ValueError):
    """An argument has the wrong type, shape, dtype or value."""


class FormatError(InputError, ValueError):
    """A file is truncated, corrupt or not what its name says."""


class UnsupportedFormatError(FormatError):
    """A file is valid but holds something distmap does not support (a points grid, say)."""


class ResourceLimitError(InputError, MemoryError):
    """The request would need more memory or disk than the configured limit."""


class MissingDependencyError(DistmapError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


class ConversionError(DistmapError, RuntimeError):
    """A conversion failed for a reason that is not the caller's input."""
