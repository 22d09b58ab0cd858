"""Coercing a user's choice to its :class:`~enum.StrEnum`, with the one error message.

Choices in distmap's API are ``StrEnum`` members; callers may pass the member or its
string value. Every module checks them through :func:`coerce_choice`, so the message a
user reads is the same everywhere.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TypeVar

from distmap.errors import InvalidInputError

__all__ = ["coerce_choice"]

E = TypeVar("E", bound=StrEnum)


def coerce_choice(enum: type[E], value, name: str) -> E:
    """``value`` as a member of ``enum``.

    Parameters
    ----------
    enum : StrEnum subclass
    value : enum member or str
    name : str
        The option's name as the user knows it, for the message.

    Raises
    ------
    InvalidInputError
        ``"{name} must be one of a, b, c, got 'x'"``.
    """
    try:
        return enum(value)
    except ValueError:
        valid = ", ".join(m.value for m in enum)
        raise InvalidInputError(f"{name} must be one of {valid}, got {value!r}") from None
