"""OpenEXR output: uncompressed scanline images in half or single-precision float.

The file layout is OpenEXR 2's single-part scanline form ("OpenEXR File Layout",
openexr.com): the magic number and version, a header of named attributes (the eight
required ones: ``channels``, ``compression``, ``dataWindow``, ``displayWindow``,
``lineOrder``, ``pixelAspectRatio``, ``screenWindowCenter``, ``screenWindowWidth``),
an offset table with one entry per scanline, and one chunk per scanline (``y``, byte
count, then each channel's row in the channel list's alphabetical order). Everything
is little-endian. No compression, so no codec is needed; values are written as they
are (linear, unclipped, NaN kept), which is what EXR is for.
"""

from __future__ import annotations

import struct
from enum import StrEnum
from pathlib import Path

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.atomic import atomic_path

__all__ = ["PixelType", "encode_exr", "write_exr"]

_MAGIC = 20000630
_VERSION = 2  # single-part scanline, no long names
_CHANNEL_NAMES = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


class PixelType(StrEnum):
    """Sample type of the channels (OpenEXR's ``HALF`` and ``FLOAT``)."""

    HALF = "half"  #: IEEE 754 binary16 (2 bytes a sample)
    FLOAT = "float"  #: IEEE 754 binary32 (4 bytes a sample)


_TYPE_CODE = {PixelType.HALF: 1, PixelType.FLOAT: 2}
_DTYPE = {PixelType.HALF: np.dtype("<f2"), PixelType.FLOAT: np.dtype("<f4")}


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def encode_exr(image, *, pixel_type: PixelType | str = PixelType.HALF) -> bytes:
    """The bytes of an uncompressed scanline OpenEXR file.

    Parameters
    ----------
    image : (H, W) or (H, W, 1|2|3|4) array_like of float
        Grey (channel ``Y``), grey and alpha (``Y``, ``A``), RGB or RGBA; linear
        values, written unclipped (values beyond half's range become inf in ``half``).
    pixel_type : {"half", "float"}

    Returns
    -------
    bytes

    Raises
    ------
    InvalidInputError
        For an image of another shape or dtype, or an unknown pixel type.
    """
    pt = coerce_choice(PixelType, pixel_type, "pixel_type")
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in _CHANNEL_NAMES or a.shape[0] < 1 or a.shape[1] < 1:
        raise InvalidInputError(f"image must be (H, W) or (H, W, 1|2|3|4), got shape {np.shape(image)}")
    if a.dtype.kind not in "fui" or a.dtype == np.bool_:
        raise InvalidInputError(f"image must hold numbers, got dtype {a.dtype}")
    h, w, c = a.shape
    names = _CHANNEL_NAMES[c]
    order = sorted(range(c), key=lambda i: names[i])  # the file lists channels alphabetically
    with np.errstate(over="ignore"):
        data = a.astype(_DTYPE[pt])
    chlist = b"".join(names[i].encode() + b"\0" + struct.pack("<iB3xii", _TYPE_CODE[pt], 0, 1, 1)
                      for i in order) + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = b"".join([
        struct.pack("<ii", _MAGIC, _VERSION),
        _attr("channels", "chlist", chlist),
        _attr("compression", "compression", b"\0"),  # NO_COMPRESSION
        _attr("dataWindow", "box2i", box),
        _attr("displayWindow", "box2i", box),
        _attr("lineOrder", "lineOrder", b"\0"),  # INCREASING_Y
        _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
        _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        b"\0",
    ])
    # Each chunk: y, byte count, then every channel's row; rows laid out (H, C, W).
    rows = np.ascontiguousarray(data[:, :, order].transpose(0, 2, 1)).reshape(h, -1)
    row_bytes = rows.shape[1] * rows.itemsize
    start = len(header) + 8 * h
    offsets = start + np.arange(h, dtype=np.uint64) * np.uint64(8 + row_bytes)
    chunks = bytearray()
    prefix = struct.Struct("<ii")
    for y in range(h):
        chunks += prefix.pack(y, row_bytes)
        chunks += rows[y].tobytes()
    return header + offsets.astype("<u8").tobytes() + bytes(chunks)


def write_exr(path, image, *, pixel_type: PixelType | str = PixelType.HALF) -> None:
    """Write :func:`encode_exr` of ``image`` to ``path`` (temporary file, then rename).

    Raises
    ------
    InvalidInputError
        As :func:`encode_exr`.
    """
    data = encode_exr(image, pixel_type=pixel_type)
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(data)
