"""Value buffers of ``.vdb`` tree nodes: mask compression, half floats, zip and blosc.

A port of OpenVDB's ``io/Compression.h`` (``MaskCompress``,
``writeCompressedValues``/``readCompressedValues``) and ``io/Compression.cc``
(``zipToStream``, ``bloscToStream`` and their readers), vectorised over many nodes
of the same size (512-value leaves, 4096-value lower and 32768-value upper internal
nodes). Each node's values are stored as::

    uint8    per-node flag (NodeFlag below)
    ValueT   inactive value 0        (flags 2, 4, 5; full precision even for half)
    ValueT   inactive value 1        (flag 5)
    bits     selection mask, S/8 bytes (flags 3, 4, 5): on = inactive value 1
    values   the active values only (flags 0-5 with active-mask compression on) or
             all S values (flag 6), as ValueT or as IEEE half (``_HalfFloat`` grids),
             raw, or as a chunk: int64 byte count then zlib data (ZIP) or a blosc
             frame (BLOSC, lz4, level 9, byte shuffle with 4-byte items, one block);
             a negative count means ``-count`` raw bytes follow.

With active-mask compression a level set stores no inactive value at all: its
inactive voxels are ``+background`` or ``-background`` and the selection mask says
which (Museth, "VDB", ACM TOG 32(3), 2013, section 5.2 describes the scheme).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

import blosc
import numpy as np

from distmap.formats._vdb_meta import COMPRESS_ACTIVE_MASK, COMPRESS_BLOSC, COMPRESS_ZIP
from distmap.formats._vdb_stream import I64, ByteReader

__all__ = ["NodeFlag", "ValueCodec", "classify_inactive", "encode_nodes", "decode_nodes"]

ZIP_LEVEL = 6  # zlib's Z_DEFAULT_COMPRESSION, what OpenVDB uses
BLOSC_LEVEL = 9
BLOSC_TYPESIZE = 4  # OpenVDB always passes sizeof(float), for floats, doubles and halves
_BLOSC_HEADER = struct.Struct("<BBBBIII")  # version, versionlz, flags, typesize, nbytes, blocksize, cbytes


class NodeFlag(IntEnum):
    """The per-node byte that says how inactive values are stored (``io/Compression.h``)."""

    NO_MASK_OR_INACTIVE_VALS = 0  #: no inactive values, or all are +background
    NO_MASK_AND_MINUS_BG = 1  #: all inactive values are -background
    NO_MASK_AND_ONE_INACTIVE_VAL = 2  #: all inactive values equal one stored value
    MASK_AND_NO_INACTIVE_VALS = 3  #: mask selects between -background (off) and +background (on)
    MASK_AND_ONE_INACTIVE_VAL = 4  #: mask selects between a stored value (off) and +background (on)
    MASK_AND_TWO_INACTIVE_VALS = 5  #: mask selects between two stored values
    NO_MASK_AND_ALL_VALS = 6  #: more than two inactive values: every value is stored


_ONE_VAL = (2, 4, 5)
_WITH_MASK = (3, 4, 5)


@dataclass(frozen=True)
class ValueCodec:
    """How the value buffers of one grid are stored.

    Parameters
    ----------
    dtype : numpy dtype
        The tree's value type, float32 or float64.
    half : bool
        Values are stored as IEEE half floats (``_HalfFloat`` grid type).
    flags : int
        The grid's compression flags (``COMPRESS_ZIP | COMPRESS_ACTIVE_MASK`` ...).
    background : float
        The tree background. Writers pass the full-precision value (OpenVDB compares
        against it before truncating to half); readers pass the value read from the
        file.
    """

    dtype: np.dtype
    half: bool
    flags: int
    background: float

    @property
    def value_dtype(self) -> np.dtype:
        return np.dtype(self.dtype).newbyteorder("<")

    @property
    def stored_dtype(self) -> np.dtype:
        return np.dtype("<f2") if self.half else self.value_dtype

    @property
    def mask_compressed(self) -> bool:
        return bool(self.flags & COMPRESS_ACTIVE_MASK)

    @property
    def chunked(self) -> bool:
        return bool(self.flags & (COMPRESS_BLOSC | COMPRESS_ZIP))


# -- writing ------------------------------------------------------------------------
def classify_inactive(values: np.ndarray, active: np.ndarray, child: np.ndarray | None, background):
    """OpenVDB's ``MaskCompress`` for many nodes at once.

    Parameters
    ----------
    values : (n, S) float32 or float64
        Node values (child slots of internal nodes hold 0, as OpenVDB writes them).
    active : (n, S) bool
        Value masks.
    child : (n, S) bool or None
        Child masks of internal nodes (their slots are not inactive values).
    background : float
        Full-precision tree background.

    Returns
    -------
    flags : (n,) uint8
        :class:`NodeFlag` per node.
    inactive0, inactive1 : (n,) of values.dtype
        The inactive values the reader reconstructs (selection mask off / on).
    selection : (n, S) bool
        Selection masks (all False where the flag has no mask).

    Notes
    -----
    Distinct inactive values are counted in order of first occurrence, with exact
    (``==``) comparisons, so the flags and stored values match OpenVDB's byte for
    byte. Nodes whose inactive values include a NaN store every value (flag 6),
    which keeps the NaN bits.
    """
    v = values
    n = v.shape[0]
    bg = v.dtype.type(background)
    nbg = -bg
    inact = ~active if child is None else (~active & ~child)
    pos = inact & (v == bg)
    # With a zero background -0 == 0, and MaskCompress counts both as the background.
    neg = np.zeros_like(pos) if nbg == bg else inact & (v == nbg)
    oth = inact & ~(pos | neg)
    rows = np.arange(n)
    has_pos, has_neg, has_oth = pos.any(1), neg.any(1), oth.any(1)
    i1 = oth.argmax(1)
    o1 = v[rows, i1]
    oth2 = oth & (v != o1[:, None])
    has_oth2 = oth2.any(1)
    o2 = v[rows, oth2.argmax(1)]
    has_oth3 = (oth2 & (v != o2[:, None])).any(1)
    has_nan = (inact & np.isnan(v)).any(1)
    nuniq = has_pos.astype(np.int64) + has_neg + has_oth + has_oth2 + has_oth3

    flags = np.full(n, NodeFlag.NO_MASK_AND_ALL_VALS, dtype=np.uint8)
    iv0 = np.full(n, bg, dtype=v.dtype)
    iv1 = np.full(n, bg, dtype=v.dtype)

    one = nuniq == 1
    flags[nuniq == 0] = NodeFlag.NO_MASK_OR_INACTIVE_VALS
    flags[one & has_pos] = NodeFlag.NO_MASK_OR_INACTIVE_VALS
    sel = one & has_neg
    flags[sel] = NodeFlag.NO_MASK_AND_MINUS_BG
    iv0[sel] = nbg
    sel = one & has_oth
    flags[sel] = NodeFlag.NO_MASK_AND_ONE_INACTIVE_VAL
    iv0[sel] = o1[sel]

    two = nuniq == 2
    sel = two & has_pos & has_neg
    flags[sel] = NodeFlag.MASK_AND_NO_INACTIVE_VALS
    iv0[sel] = nbg
    sel = two & has_pos & has_oth
    flags[sel] = NodeFlag.MASK_AND_ONE_INACTIVE_VAL
    iv0[sel] = o1[sel]
    # Neither value is the background: both are stored, in order of first occurrence.
    sel = two & has_neg & has_oth
    neg_first = neg.argmax(1) < i1
    a = sel & neg_first
    b = sel & ~neg_first
    flags[sel] = NodeFlag.MASK_AND_TWO_INACTIVE_VALS
    iv0[a], iv1[a] = nbg, o1[a]
    iv0[b], iv1[b] = o1[b], nbg
    sel = two & has_oth2
    flags[sel] = NodeFlag.MASK_AND_TWO_INACTIVE_VALS
    iv0[sel], iv1[sel] = o1[sel], o2[sel]

    flags[has_nan] = NodeFlag.NO_MASK_AND_ALL_VALS
    masked = np.isin(flags, _WITH_MASK)
    selection = masked[:, None] & ~active & (v == iv1[:, None])
    return flags, iv0, iv1, selection


def _blosc_chunk(raw) -> bytes:
    return blosc.compress(raw, typesize=BLOSC_TYPESIZE, clevel=BLOSC_LEVEL, shuffle=blosc.SHUFFLE, cname="lz4")


def encode_nodes(values: np.ndarray, active: np.ndarray, child: np.ndarray | None, codec: ValueCodec,
                 *, with_masks: bool, parts: list) -> None:
    """Append the stored form of ``n`` nodes' value buffers to ``parts``.

    Parameters
    ----------
    values : (n, S) float array
    active : (n, S) bool
    child : (n, S) bool or None
        Child masks (internal nodes only).
    codec : ValueCodec
        Background is the full-precision tree background.
    with_masks : bool
        Prefix each node with its packed value mask (leaf buffers repeat it).
    parts : list
        Byte strings are appended here (one ``b"".join`` at the end is cheap).

    Notes
    -----
    Classification, gathering of active values, half conversion and bit packing
    are vectorised over all nodes; the loop over nodes only slices and compresses,
    since each node is its own zlib stream or blosc frame.
    """
    n, size = values.shape
    vdt = codec.value_dtype
    v = np.ascontiguousarray(values, dtype=vdt)
    if codec.mask_compressed:
        flags, iv0, iv1, selection = classify_inactive(v, active, child, codec.background)
    else:
        flags = np.full(n, NodeFlag.NO_MASK_AND_ALL_VALS, dtype=np.uint8)
        iv0 = iv1 = np.zeros(n, dtype=vdt)
        selection = np.zeros((n, size), dtype=bool)
    keep = active | (flags == NodeFlag.NO_MASK_AND_ALL_VALS)[:, None]
    counts = np.count_nonzero(keep, axis=1)
    flat = v[keep]
    if codec.half:
        flat = flat.astype("<f2")
        # Inactive values are written at full size but truncated to half precision.
        iv0 = iv0.astype(np.float16).astype(vdt)
        iv1 = iv1.astype(np.float16).astype(vdt)
    isz = codec.stored_dtype.itemsize
    raw = memoryview(np.ascontiguousarray(flat, dtype=codec.stored_dtype).tobytes())
    ends = (np.cumsum(counts) * isz).tolist()
    starts = [0] + ends[:-1]
    flag_list = flags.tolist()
    vsz = vdt.itemsize
    iv0_b = iv0.astype(vdt).tobytes()
    iv1_b = iv1.astype(vdt).tobytes()
    sel_b = np.packbits(selection, axis=1, bitorder="little").tobytes()
    msz = size // 8
    mask_b = np.packbits(active, axis=1, bitorder="little").tobytes() if with_masks else b""
    blosc_on = bool(codec.flags & COMPRESS_BLOSC)
    zip_on = bool(codec.flags & COMPRESS_ZIP) and not blosc_on
    half = codec.half
    append = parts.append
    for k in range(n):
        if with_masks:
            append(mask_b[k * msz : (k + 1) * msz])
        f = flag_list[k]
        append(bytes((f,)))
        if f in _ONE_VAL:
            append(iv0_b[k * vsz : (k + 1) * vsz])
            if f == 5:
                append(iv1_b[k * vsz : (k + 1) * vsz])
        if f in _WITH_MASK:
            append(sel_b[k * msz : (k + 1) * msz])
        s, e = starts[k], ends[k]
        if half and s == e:
            continue  # OpenVDB's HalfWriter writes nothing for an empty buffer
        chunk = raw[s:e]
        if blosc_on:
            c = _blosc_chunk(chunk)
            append(I64.pack(len(c)))
            append(c)
        elif zip_on:
            c = zlib.compress(chunk, ZIP_LEVEL)
            if len(c) < e - s:
                append(I64.pack(len(c)))
                append(c)
            else:
                append(I64.pack(-(e - s)))
                append(chunk)
        else:
            append(chunk)


# -- reading ------------------------------------------------------------------------
def _inflate(r: ByteReader, comp, nbytes: int, what: str) -> bytes:
    d = zlib.decompressobj()
    try:
        out = d.decompress(comp, nbytes)
    except zlib.error as exc:
        raise r.error(f"corrupt file: zlib data of {what} do not decompress ({exc})") from exc
    if len(out) != nbytes or d.unconsumed_tail:
        raise r.error(f"corrupt file: zlib data of {what} hold {len(out)}+ bytes, expected {nbytes}")
    return out


def _unblosc(r: ByteReader, comp, nbytes: int, what: str) -> bytes:
    if len(comp) < _BLOSC_HEADER.size:
        raise r.error(f"corrupt file: blosc frame of {what} is {len(comp)} bytes, shorter than its header")
    _, _, _, _, nb, _, cb = _BLOSC_HEADER.unpack_from(comp, 0)
    # Check the frame's own sizes before decompressing, so a corrupt header can
    # neither allocate a huge buffer nor read past the frame.
    if nb != nbytes or cb != len(comp):
        raise r.error(
            f"corrupt file: blosc frame of {what} says {nb} bytes in {cb}, "
            f"expected {nbytes} bytes in {len(comp)}"
        )
    if nbytes == 0:
        return b""
    try:
        out = blosc.decompress(comp)
    except (RuntimeError, ValueError) as exc:
        raise r.error(f"corrupt file: blosc frame of {what} does not decompress ({exc})") from exc
    if len(out) != nbytes:
        raise r.error(f"corrupt file: blosc frame of {what} gave {len(out)} bytes, expected {nbytes}")
    return out


def decode_nodes(r: ByteReader, active: np.ndarray, codec: ValueCodec, *, with_masks: bool,
                 what: str) -> np.ndarray:
    """Read ``n`` nodes' value buffers (the inverse of :func:`encode_nodes`).

    Parameters
    ----------
    r : ByteReader
        Positioned at the first node's buffer.
    active : (n, S) bool
        Value masks from the topology.
    codec : ValueCodec
        Background is the value read from the file.
    with_masks : bool
        Each node starts with a copy of its value mask (leaf buffers), skipped.
    what : str
        Description for error messages ("leaf buffers of grid 'density'").

    Returns
    -------
    (n, S) array of ``codec.dtype`` with inactive values reconstructed.

    Raises
    ------
    FormatError
        Truncated data, an unknown per-node flag, or a chunk of the wrong size.
    """
    n, size = active.shape
    vdt = codec.value_dtype
    st = codec.stored_dtype
    isz = st.itemsize
    vsz = vdt.itemsize
    bg = vdt.type(codec.background)
    unpack_v = struct.Struct("<f" if vsz == 4 else "<d").unpack_from
    msz = size // 8
    counts_active = np.count_nonzero(active, axis=1).tolist()
    mask_compressed = codec.mask_compressed
    blosc_on = bool(codec.flags & COMPRESS_BLOSC)
    zip_on = bool(codec.flags & COMPRESS_ZIP) and not blosc_on
    half = codec.half
    flags = np.empty(n, dtype=np.uint8)
    iv0 = np.empty(n, dtype=vdt)
    iv1 = np.full(n, bg, dtype=vdt)
    sel_at = np.full(n, -1, dtype=np.int64)
    counts = np.empty(n, dtype=np.int64)
    pieces = []
    buf = r.buf
    for k in range(n):
        if with_masks:
            r.skip(msz, f"value mask of node {k} in {what}")
        f = r.u8(f"flag of node {k} in {what}")
        if f > 6:
            raise r.error(f"corrupt file: node {k} in {what} has unknown compression flag {f}", at=r.pos - 1)
        flags[k] = f
        if f in _ONE_VAL:
            iv0[k] = unpack_v(bytes(r.take(vsz, f"inactive value of node {k} in {what}")))[0]
            if f == 5:
                iv1[k] = unpack_v(bytes(r.take(vsz, f"inactive value of node {k} in {what}")))[0]
        else:
            iv0[k] = bg if f == 0 else -bg
        if f in _WITH_MASK:
            sel_at[k] = r.pos
            r.skip(msz, f"selection mask of node {k} in {what}")
        count = counts_active[k] if (mask_compressed and f != 6) else size
        counts[k] = count
        nbytes = count * isz
        if half and count == 0:
            continue
        if blosc_on or zip_on:
            csize = r.i64(f"chunk size of node {k} in {what}")
            if csize <= 0:
                if -csize != nbytes:
                    raise r.error(
                        f"corrupt file: node {k} in {what} has a {-csize}-byte raw chunk, expected {nbytes}",
                        at=r.pos - 8,
                    )
                pieces.append(r.take(nbytes, f"values of node {k} in {what}"))
            else:
                comp = r.take(csize, f"compressed values of node {k} in {what}")
                if blosc_on:
                    pieces.append(_unblosc(r, comp, nbytes, f"node {k} in {what}"))
                else:
                    pieces.append(_inflate(r, comp, nbytes, f"node {k} in {what}"))
        else:
            pieces.append(r.take(nbytes, f"values of node {k} in {what}"))

    flat = np.frombuffer(b"".join(pieces), dtype=st).astype(vdt)
    out = np.empty((n, size), dtype=vdt)
    out[:] = iv0[:, None]
    masked = np.flatnonzero(sel_at >= 0)
    if masked.size:
        whole = np.frombuffer(buf, dtype=np.uint8)
        idx = sel_at[masked][:, None] + np.arange(msz)
        sel = np.unpackbits(whole[idx], axis=1, bitorder="little").astype(bool)
        rows = out[masked]
        np.copyto(rows, iv1[masked][:, None], where=sel)
        out[masked] = rows
    keep = active.copy()
    keep[counts == size] = True
    out[keep] = flat
    return out
