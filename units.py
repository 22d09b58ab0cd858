"""Lengths with optional units on the command line (``0.2mm``, ``5e-3``, ``0.1 in``)."""

from __future__ import annotations

import math
import re

from distmap.errors import InvalidInputError

__all__ = ["UNIT_MM", "parse_length"]

#: Millimetres per unit.
UNIT_MM = {"um": 1e-3, "mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4, "ft": 304.8}

_LENGTH = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Z]*)\s*$")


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
