"""Lengths and sizes with units: ``0.2mm`` on the command line, model units, byte sizes.

:func:`parse_length` reads a length with an optional unit, :func:`check_unit` names a
length unit (a :data:`UNIT_MM` key), :func:`to_model_units` converts a length given in
one unit into a model's unit (what a ``--voxel-size 0.2mm`` becomes for a file in
centimetres), and :func:`parse_bytes` reads a memory size (``4GiB``, ``512MB``).
"""

from __future__ import annotations

import math
import re

from distmap.errors import InvalidInputError

__all__ = ["UNIT_MM", "parse_length", "check_unit", "to_model_units", "parse_bytes"]

#: Millimetres per unit.
UNIT_MM = {"um": 1e-3, "mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4, "ft": 304.8}

_LENGTH = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Z]*)\s*$")
_BYTES = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([kmgt]?i?b?)\s*$", re.IGNORECASE)


def parse_length(text: str, *, name: str = "length") -> tuple[float, str | None]:
    """Parse ``"0.2mm"`` into ``(0.2, "mm")`` and ``"0.01"`` into ``(0.01, None)``.

    A bare number is in the model's own units. The value must be finite and positive.

    Raises
    ------
    InvalidInputError
        On a malformed number, an unknown unit, or a value that is not positive.
    """
    m = _LENGTH.match(str(text))
    if not m:
        raise InvalidInputError(f"{name} must be a number with an optional unit ({', '.join(UNIT_MM)}), got {text!r}")
    value = float(m.group(1))
    unit = m.group(2).lower() or None
    if unit is not None and unit not in UNIT_MM:
        raise InvalidInputError(f"{name}: unknown unit {unit!r}; known: {', '.join(UNIT_MM)}")
    if not math.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{name} must be positive, got {text!r}")
    return value, unit


def check_unit(unit, *, name: str = "unit") -> str:
    """``unit`` as a :data:`UNIT_MM` key (case-insensitive).

    Raises
    ------
    InvalidInputError
        ``"{name} must be one of um, mm, cm, m, in, ft, got 'x'"``.
    """
    u = str(unit).lower()
    if u not in UNIT_MM:
        raise InvalidInputError(f"{name} must be one of {', '.join(UNIT_MM)}, got {unit!r}")
    return u


def to_model_units(length: float, unit, model_unit: str, *, name: str = "voxel_unit") -> float:
    """A ``length`` given in ``unit`` as a length in ``model_unit``.

    Parameters
    ----------
    length : float
    unit : str
        The unit ``length`` is given in (checked by :func:`check_unit`, naming ``name``).
    model_unit : str
        A :data:`UNIT_MM` key: the unit of the model's coordinates.

    Raises
    ------
    InvalidInputError
        For an unknown ``unit``.
    """
    return float(length) * UNIT_MM[check_unit(unit, name=name)] / UNIT_MM[model_unit]


def parse_bytes(text) -> int:
    """``"4GiB"``, ``"512MB"``, ``"2e9"`` or a number of bytes -> int.

    Raises
    ------
    InvalidInputError
        For text that is no size, an unknown unit, or a size that is not positive.
    """
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        v = float(text)
    else:
        m = _BYTES.match(str(text))
        if m is None:
            try:
                v = float(str(text))
            except ValueError:
                raise InvalidInputError(f"expected a size such as 4GiB or 512MB, got {text!r}") from None
        else:
            unit = m.group(2).lower().rstrip("b")
            scale = {"": 1, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12,
                     "ki": 2**10, "mi": 2**20, "gi": 2**30, "ti": 2**40}.get(unit)
            if scale is None:
                raise InvalidInputError(f"unknown size unit in {text!r}")
            v = float(m.group(1)) * scale
    if not (math.isfinite(v) and v > 0):
        raise InvalidInputError(f"a size must be positive, got {text!r}")
    return int(v)
