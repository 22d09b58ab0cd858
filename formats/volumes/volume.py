"""The :class:`Volume` value every volume reader returns, and the helpers the readers share."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import MappingProxyType

import numpy as np

from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import resolve_reference
from distmap.formats.transform import Transform

__all__ = ["SUPPORTED_DTYPES", "Volume", "folder_files"]

#: Voxel dtypes a Volume may hold (kinds: bool, signed and unsigned ints, floats).
SUPPORTED_DTYPES = tuple(
    np.dtype(t) for t in ("bool", "u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8")
)


@dataclass(frozen=True, eq=False)
class Volume:
    """A scalar volume on a regular grid with its index-to-world affine.

    Parameters
    ----------
    data : (X, Y, Z) ndarray
        Voxel values indexed ``[i, j, k]``; one of :data:`SUPPORTED_DTYPES`. Kept
        read-only.
    affine : (4, 4) array_like of float
        ``xyz_mm = affine @ [i, j, k, 1]``; voxel centres at integer ``ijk``.
    source : str
        Path of the file (or directory) read, for messages.
    format : str
        ``"nifti"``, ``"nrrd"``, ``"dicom"``, ``"mhd"``, ``"raw"``, ``"tiff"``,
        ``"slc"`` or ``"array"``.
    metadata : mapping
        Format-specific facts (``space``, ``modality``, header fields), JSON-friendly.

    Raises
    ------
    InvalidInputError
        If the array is not 3-D, has an unsupported dtype, or the affine is not a
        finite, invertible (4, 4) matrix.
    """

    data: np.ndarray = field(repr=False)
    affine: np.ndarray = field(repr=False)
    source: str = "<array>"
    format: str = "array"
    metadata: Mapping = field(default_factory=dict)

    def __post_init__(self):
        a = np.asarray(self.data)
        if a.ndim != 3:
            raise InvalidInputError(f"{self.source}: volume data must be 3-D, got shape {a.shape}")
        if a.dtype.newbyteorder("=") not in SUPPORTED_DTYPES:
            raise InvalidInputError(
                f"{self.source}: unsupported voxel dtype {a.dtype}; expected one of "
                f"{', '.join(str(t) for t in SUPPORTED_DTYPES)}"
            )
        if not a.dtype.isnative:
            a = a.astype(a.dtype.newbyteorder("="))
        if min(a.shape) < 1:
            raise InvalidInputError(f"{self.source}: volume is empty, shape {a.shape}")
        if a.flags.writeable:
            a = a.view()
            a.setflags(write=False)
        t = Transform.from_affine(self.affine)  # validates
        object.__setattr__(self, "data", a)
        object.__setattr__(self, "affine", t.matrix)
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)

    @cached_property
    def transform(self) -> Transform:
        """The affine as a :class:`Transform`."""
        return Transform(self.affine)

    @property
    def spacing(self) -> np.ndarray:
        """(3,) float64 voxel edge lengths along ``i, j, k``, millimetres."""
        return self.transform.voxel_sizes

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:g}" for s in self.spacing)
        return (f"Volume({self.source!r}, format={self.format}, shape={self.shape}, "
                f"dtype={self.data.dtype}, spacing=({sp}))")


def _check_dtype(dtype, path) -> np.dtype:
    dt = np.dtype(dtype)
    if dt.newbyteorder("=") not in SUPPORTED_DTYPES:
        raise UnsupportedFormatError(
            f"{path}: unsupported voxel type {dt}; distmap reads "
            f"{', '.join(str(t) for t in SUPPORTED_DTYPES)}"
        )
    return dt


def _scale_affine(spacing, origin=(0.0, 0.0, 0.0), directions=None) -> np.ndarray:
    """Affine with columns ``directions[:, a] * spacing[a]`` and translation ``origin``."""
    m = np.eye(4)
    d = np.eye(3) if directions is None else np.asarray(directions, dtype=np.float64)
    m[:3, :3] = d * np.asarray(spacing, dtype=np.float64)[None, :]
    m[:3, 3] = np.asarray(origin, dtype=np.float64)
    return m


def _prod(shape) -> int:
    """Product of a header's sizes as a Python int (no int64 overflow)."""
    n = 1
    for s in shape:
        n *= int(s)
    return n


def _payload_to_array(buf: bytes, dtype: np.dtype, shape, path, *, what="data") -> np.ndarray:
    """Fortran-order (X fastest) array from raw bytes; checks the byte count."""
    need = _prod(shape) * dtype.itemsize
    if len(buf) != need:
        raise FormatError(
            f"{path}: header says {'x'.join(str(s) for s in shape)} voxels of {dtype} "
            f"({need} bytes), but the {what} holds {len(buf)} bytes"
        )
    a = np.frombuffer(buf, dtype=dtype).reshape(tuple(shape), order="F")
    return a


def folder_files(folder: Path, *, suffixes: tuple[str, ...] | None = None) -> list[Path]:
    """The regular files of a scan folder (no hidden ones), sorted by name; a symlink
    that leads out of the folder is refused, naming it, and a FIFO or device is left out
    (never opened)."""
    out = []
    for f in sorted(folder.iterdir()):
        if f.name.startswith(".") or (suffixes is not None and f.suffix.lower() not in suffixes):
            continue
        if f.is_symlink():
            resolve_reference(f, os.path.relpath(f.resolve(), folder.resolve()), what=f"slice {f.name}")
        if f.is_file():
            out.append(f)
    return out
