"""How a scan's intensities become the values of its ``density`` grid.

Medical users want the raw values (Hounsfield units for CT); volume shaders in Blender
and Houdini expect a density in [0, 1]. :class:`DensityMapping` is the choice, parsed
from ``raw``, ``normalized`` or ``window=LO,HI`` by :func:`parse_density` and recorded
in the grid's metadata as its :meth:`~DensityMapping.label`. Light on purpose (NumPy
only): the command line parses it before any converter is imported.

Example
-------
>>> import numpy as np
>>> m = parse_density("window=-200,1200")
>>> m.label(), m.apply(np.array([-1000.0, -200.0, 500.0, 3000.0]), vmin=-1000.0, vmax=3000.0).tolist()
('window=-200,1200', [0.0, 0.0, 0.5, 1.0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from distmap.errors import InvalidInputError

__all__ = ["DensityKind", "DensityMapping", "parse_density"]


class DensityKind(StrEnum):
    """What the density grid holds."""

    RAW = "raw"  #: the scan's own values
    NORMALIZED = "normalized"  #: (v - min) / (max - min) over the whole volume
    WINDOW = "window"  #: (v - lo) / (hi - lo), clipped to [0, 1] (a CT window)


@dataclass(frozen=True)
class DensityMapping:
    """A map from scan values to density values.

    Attributes
    ----------
    kind : DensityKind
    lo, hi : float or None
        The window, for ``window`` only.
    """

    kind: DensityKind = DensityKind.RAW
    lo: float | None = None
    hi: float | None = None

    def label(self) -> str:
        """The metadata (and command line) spelling: ``raw``, ``normalized``, ``window=LO,HI``."""
        if self.kind is DensityKind.WINDOW:
            return f"window={self.lo:g},{self.hi:g}"
        return self.kind.value

    def apply(self, values: np.ndarray, *, vmin: float, vmax: float) -> np.ndarray:
        """Mapped values, float32 (raw values are only converted to float32).

        Parameters
        ----------
        values : ndarray
            Scan values, any shape.
        vmin, vmax : float
            The whole volume's range (for ``normalized``).
        """
        v = np.asarray(values, dtype=np.float32)
        if self.kind is DensityKind.RAW:
            return v
        if self.kind is DensityKind.NORMALIZED:
            lo, hi = float(vmin), float(vmax)
        else:
            lo, hi = float(self.lo), float(self.hi)  # type: ignore[arg-type]
        span = hi - lo
        if not span > 0:
            return np.zeros_like(v)
        return np.clip((v - np.float32(lo)) * np.float32(1.0 / span), 0.0, 1.0).astype(np.float32)


def parse_density(value) -> DensityMapping:
    """A :class:`DensityMapping` from ``raw``, ``normalized``, ``window=LO,HI`` (or one already made).

    Raises
    ------
    InvalidInputError
        For another spelling, or a window whose ``HI`` is not above ``LO``.
    """
    if isinstance(value, DensityMapping):
        return value
    text = str(value).strip().lower()
    if text in (DensityKind.RAW, DensityKind.NORMALIZED):
        return DensityMapping(DensityKind(text))
    if text.startswith("window="):
        parts = text[len("window="):].split(",")
        try:
            lo, hi = (float(p) for p in parts)
        except ValueError:
            lo = hi = math.nan
        if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
            return DensityMapping(DensityKind.WINDOW, lo, hi)
        raise InvalidInputError(f"density window must be window=LO,HI with finite HI > LO, got {value!r}")
    raise InvalidInputError(f"density must be raw, normalized or window=LO,HI, got {value!r}")
