"""The level-set commands of the ``distmap`` CLI (csg, offset, filter, resample, lod,
mesh, fog, segment, clip): argument parsing and calls into :mod:`distmap.levelset`.

:mod:`distmap.cli` calls :func:`add_commands` while building its parser and dispatches
through :data:`COMMANDS`; each command's parser and handler sit together in one section
below. Handlers get the parsed ``args`` and return the exit code, as ``cli``'s own do.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["add_commands", "COMMANDS"]

#: command name -> handler(args) -> exit code; filled by each section's ``_add_*``.
COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def add_commands(sub, *, output_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add every level-set command to the subparsers ``sub``.

    ``output_flags`` is ``cli``'s helper that adds ``--parents`` and ``--overwrite``.
    """
    _add_csg(sub, output_flags)
    _add_offset(sub, output_flags)
    _add_filter(sub, output_flags)
    _add_resample(sub, output_flags)
    _add_lod(sub, output_flags)
    _add_mesh(sub, output_flags)
    _add_fog(sub, output_flags)
    _add_segment(sub, output_flags)
    _add_clip(sub, output_flags)


# -- csg -------------------------------------------------------------------------------


def _add_csg(sub, output_flags) -> None:
    pass


# -- offset ----------------------------------------------------------------------------


def _add_offset(sub, output_flags) -> None:
    pass


# -- filter ----------------------------------------------------------------------------


def _add_filter(sub, output_flags) -> None:
    pass


# -- resample --------------------------------------------------------------------------


def _add_resample(sub, output_flags) -> None:
    pass


# -- lod -------------------------------------------------------------------------------


def _add_lod(sub, output_flags) -> None:
    pass


# -- mesh ------------------------------------------------------------------------------


def _add_mesh(sub, output_flags) -> None:
    pass


# -- fog -------------------------------------------------------------------------------


def _add_fog(sub, output_flags) -> None:
    pass


# -- segment ---------------------------------------------------------------------------


def _add_segment(sub, output_flags) -> None:
    pass


# -- clip ------------------------------------------------------------------------------


def _add_clip(sub, output_flags) -> None:
    pass
