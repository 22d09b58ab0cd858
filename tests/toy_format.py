"""A toy input format added the way ARCHITECTURE.md says: one converter record plus its reader.

A ``.ball`` file is one line of text, ``radius cx cy cz`` (world units): a sphere. The
reader parses it, ``bounds`` gives its box, and ``convert_file`` converts it with the
implicit converter's exact sphere distance. :data:`RECORD` is all the rest of distmap
needs to know (tests/test_converters/test_registry.py registers it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distmap.converters.implicit import Sphere, implicit_to_sdf
from distmap.converters.registry import ConverterRecord, Sizing, SplitPolicy
from distmap.errors import FormatError
from distmap.formats.grid import GridSet

RECORD = ConverterRecord(
    "ball", (".ball",), "toy_format:convert_file", options=frozenset({"ijk_box"}), bounds="toy_format:bounds",
    sizing=Sizing.BOUNDS, split=SplitPolicy())


def read_ball(path) -> tuple[float, np.ndarray]:
    """``(radius, center)`` of a ``.ball`` file."""
    try:
        values = [float(x) for x in Path(path).read_text().split()]
    except ValueError as exc:
        raise FormatError(f"{path}: not a ball file ({exc})") from exc
    if len(values) != 4 or not values[0] > 0:
        raise FormatError(f"{path}: a ball file holds 'radius cx cy cz', radius positive")
    return values[0], np.array(values[1:])


def bounds(path) -> tuple[np.ndarray, np.ndarray]:
    r, c = read_ball(path)
    return c - r, c + r


def convert_file(path, *, voxel_size=None, half_width=3.0, ijk_box=None) -> GridSet:
    r, c = read_ball(path)
    h = 2 * r / 64 if voxel_size is None else voxel_size
    grid = implicit_to_sdf(Sphere(r, center=tuple(c)), voxel_size=h, half_width=half_width, ijk_box=ijk_box)
    return GridSet([grid], metadata={"source": str(path)})
