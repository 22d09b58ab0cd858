"""PNG output: 8-bit or 16-bit greyscale, RGB or RGBA, written atomically.

The encoder is the PNG specification's minimum (ISO/IEC 15948: IHDR, one zlib IDAT,
IEND, filter type 0 on every row), so 16-bit colour needs no imaging library. Floats
are quantised in one compiled pass (``render/_cpp/png.cpp``), straight into the filtered
rows. The rows are deflated at
zlib level 1 in blocks of 256 KiB on the kernel threads (zlib releases the GIL), joined
as pigz does into one zlib stream: every block but the last ends on a byte boundary
(``Z_FULL_FLUSH``) and the stream ends with the Adler-32 of the whole. The block size is
fixed, so the bytes do not depend on the thread count. On a rendered 1024x1024 image
level 1 took a third of level 6's time for a file 6% larger (385 kB against 361 kB).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from distmap._threads import thread_map
from distmap.errors import InvalidInputError
from distmap.formats.atomic import atomic_path
from distmap.render import _native

__all__ = ["quantize", "encode_png", "write_png"]

_COLOR_TYPES = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> PNG colour type (grey, grey+alpha, RGB, RGBA)

#: zlib level of the image data, chosen by measurement (see the module docstring).
DEFAULT_LEVEL = 1

#: Bytes of filtered rows deflated as one block.
_BLOCK_BYTES = 1 << 18


def _check_image(image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in _COLOR_TYPES or a.shape[0] < 1 or a.shape[1] < 1:
        raise InvalidInputError(f"image must be (H, W), (H, W, 1|2|3|4), got shape {np.shape(image)}")
    return a


def quantize(image, *, bits: int = 8) -> np.ndarray:
    """Clip float values to [0, 1] and round to ``bits``-bit integers (NaN becomes 0).

    Integer images are passed through when their dtype matches (uint8 for 8 bits,
    uint16 for 16).

    Returns
    -------
    (H, W, C) uint8 or big-endian uint16
    """
    if bits not in (8, 16):
        raise InvalidInputError(f"bits must be 8 or 16, got {bits!r}")
    a = _check_image(image)
    want = np.uint8 if bits == 8 else np.uint16
    if a.dtype.kind in "ui":
        if a.dtype != want:
            raise InvalidInputError(f"integer images must be {np.dtype(want).name} for {bits}-bit PNG, got {a.dtype}")
        q = a
    elif a.dtype == np.float32 or a.dtype == np.float64:
        # np.rint(np.clip(np.nan_to_num(a, nan=0), 0, 1) * top) in one compiled pass
        q = _native.quantize(np.ascontiguousarray(a), bits)
        return q if bits == 8 else q.view(">u2")
    elif a.dtype.kind == "f":
        top = (1 << bits) - 1
        q = np.rint(np.clip(np.nan_to_num(a.astype(np.float64), nan=0.0), 0.0, 1.0) * top).astype(want)
    else:
        raise InvalidInputError(f"image must be float or unsigned integers, got dtype {a.dtype}")
    return q.astype(q.dtype.newbyteorder(">")) if bits == 16 else q


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def _deflate(raw: memoryview, level: int) -> bytes:
    """One zlib stream of ``raw``, deflated in blocks of :data:`_BLOCK_BYTES` in parallel."""
    n = len(raw)
    starts = list(range(0, n, _BLOCK_BYTES)) or [0]

    def block(k: int) -> bytes:
        c = zlib.compressobj(level, zlib.DEFLATED, -15)  # raw deflate: no header of its own
        s = starts[k]
        last = k == len(starts) - 1
        return c.compress(raw[s:s + _BLOCK_BYTES]) + c.flush(zlib.Z_FINISH if last else zlib.Z_FULL_FLUSH)

    # zlib header (RFC 1950, 2.2): deflate, 32 KiB window, FLEVEL from the level, FCHECK.
    flevel = 0 if level <= 1 else 1 if level < 6 else 2 if level == 6 else 3
    cmf, flg = 0x78, flevel << 6
    flg += (31 - (cmf * 256 + flg) % 31) % 31
    return b"".join([bytes((cmf, flg)), *thread_map(block, range(len(starts))),
                     struct.pack(">I", zlib.adler32(raw) & 0xFFFFFFFF)])


def encode_png(image, *, bits: int = 8, level: int = DEFAULT_LEVEL) -> bytes:
    """PNG file bytes of an image (see :func:`write_png`); ``level`` is zlib's, 0-9."""
    if not (isinstance(level, int) and 0 <= level <= 9):
        raise InvalidInputError(f"level must be an integer 0-9, got {level!r}")
    if bits not in (8, 16):
        raise InvalidInputError(f"bits must be 8 or 16, got {bits!r}")
    a = _check_image(image)
    h, w, c = a.shape
    header = struct.pack(">IIBBBBB", w, h, bits, _COLOR_TYPES[c], 0, 0, 0)
    if a.dtype == np.float32 or a.dtype == np.float64:
        # Quantised straight into the filtered rows (filter type None): no second copy.
        raw = _native.quantize_rows(np.ascontiguousarray(a), bits)
    else:
        rows = np.ascontiguousarray(quantize(a, bits=bits)).reshape(h, -1).view(np.uint8)
        raw = np.empty((h, rows.shape[1] + 1), np.uint8)
        raw[:, 0] = 0  # filter type None
        raw[:, 1:] = rows
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", _deflate(memoryview(raw).cast("B"), level))
            + _chunk(b"IEND", b""))


def write_png(path, image, *, bits: int = 8) -> Path:
    """Write an image as a PNG file.

    Parameters
    ----------
    path : str or PathLike
        Output file; written to a temporary file first and renamed.
    image : (H, W) or (H, W, C) array_like
        C = 1, 2, 3 or 4 (grey, grey + alpha, RGB, RGBA). Floats are clipped to
        [0, 1] (NaN as 0) and scaled to the full integer range, values as given (no
        gamma is applied); uint8 (8-bit) or uint16 (16-bit) are written as they are.
    bits : int
        8 or 16 bits per channel.

    Returns
    -------
    Path
        The PNG file written.

    Raises
    ------
    InvalidInputError
        For a wrong shape, dtype or bit depth.
    """
    data = encode_png(image, bits=bits)
    out = Path(path)
    with atomic_path(out) as tmp:
        tmp.write_bytes(data)
    return out
