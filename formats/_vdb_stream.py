"""Bounds-checked little-endian reading and writing for the ``.vdb`` codec.

Every multi-byte number in a ``.vdb`` file is little-endian (OpenVDB writes native
order and every platform it supports is little-endian). :class:`ByteReader` is a
cursor over the file's bytes whose every read checks the remaining length, so a
truncated or corrupt file raises :class:`~distmap.errors.FormatError` naming the
file, the byte offset and what was being read, instead of returning garbage.
"""

from __future__ import annotations

import struct

import numpy as np

from distmap.errors import FormatError

__all__ = ["ByteReader", "pack_string", "I32", "U32", "I64", "U8"]

I32 = struct.Struct("<i")
U32 = struct.Struct("<I")
I64 = struct.Struct("<q")
U8 = struct.Struct("<B")


def pack_string(text: str | bytes) -> bytes:
    """OpenVDB ``writeString``: uint32 byte length, then the bytes (no terminator)."""
    raw = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    return U32.pack(len(raw)) + raw


class ByteReader:
    """A cursor over a byte buffer; every read is bounds-checked.

    Parameters
    ----------
    data : bytes-like
        The whole file.
    source : str
        Name used in error messages (the file path).
    """

    __slots__ = ("buf", "pos", "source", "size")

    def __init__(self, data, *, source: str):
        self.buf = memoryview(data).cast("B")
        self.size = len(self.buf)
        self.pos = 0
        self.source = source

    # -- errors -------------------------------------------------------------------
    def error(self, what: str, *, at: int | None = None) -> FormatError:
        """A FormatError that names the file and the byte offset."""
        offset = self.pos if at is None else at
        return FormatError(f"{self.source}: {what} (at byte {offset})")

    def _need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.size:
            left = self.size - self.pos
            raise FormatError(
                f"{self.source}: truncated or corrupt file: {what} needs {n} bytes "
                f"at byte {self.pos}, {left} left"
            )

    # -- positioning --------------------------------------------------------------
    def seek(self, pos: int, what: str) -> None:
        if not 0 <= pos <= self.size:
            raise FormatError(
                f"{self.source}: truncated or corrupt file: {what} points to byte {pos}, "
                f"file has {self.size}"
            )
        self.pos = pos

    def skip(self, n: int, what: str) -> None:
        self._need(n, what)
        self.pos += n

    @property
    def remaining(self) -> int:
        return self.size - self.pos

    # -- scalars ------------------------------------------------------------------
    def _unpack(self, st: struct.Struct, what: str):
        self._need(st.size, what)
        (v,) = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return v

    def u8(self, what: str) -> int:
        return self._unpack(U8, what)

    def i32(self, what: str) -> int:
        return self._unpack(I32, what)

    def u32(self, what: str) -> int:
        return self._unpack(U32, what)

    def i64(self, what: str) -> int:
        return self._unpack(I64, what)

    def scalar(self, dtype: np.dtype, what: str):
        """One value of a little-endian NumPy dtype, as a NumPy scalar."""
        dt = np.dtype(dtype).newbyteorder("<")
        return self.array(dt, 1, what)[0]

    # -- blocks -------------------------------------------------------------------
    def take(self, n: int, what: str) -> memoryview:
        """The next ``n`` bytes as a zero-copy view."""
        self._need(n, what)
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        """The next ``count`` values of ``dtype`` (read-only view, little-endian)."""
        dt = np.dtype(dtype)
        if dt.byteorder == ">" or (dt.byteorder == "=" and not np.little_endian):
            dt = dt.newbyteorder("<")
        n = int(count) * dt.itemsize
        self._need(n, what)
        out = np.frombuffer(self.buf, dtype=dt, count=int(count), offset=self.pos)
        self.pos += n
        return out

    def string(self, what: str, *, limit: int = 1 << 20) -> str:
        """OpenVDB ``readString``: uint32 length then bytes, decoded as UTF-8."""
        n = self.u32(f"length of {what}")
        if n > limit:
            raise self.error(f"truncated or corrupt file: {what} claims {n} bytes", at=self.pos - 4)
        raw = bytes(self.take(n, what))
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            return raw.decode("latin-1")
