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

Blosc and raw buffers are encoded by one compiled call per level
(``_native.encode_value_nodes``) and decoded with the whole tree in
:mod:`._vdb_tree`; :func:`decode_nodes` and the zip encoder here are the
node-by-node path, for zip, for blosc frames of codecs other than LZ4 (python-blosc)
and for files the compiled pass refuses (its checks name what is wrong).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from distmap.errors import FormatError
from distmap.formats import _blosc
from distmap.formats import _native
from distmap.formats import _vdb_kernels as _k
from distmap.formats._vdb_meta import COMPRESS_ACTIVE_MASK, COMPRESS_BLOSC, COMPRESS_ZIP
from distmap.formats._vdb_stream import I64, ByteReader

__all__ = ["NodeFlag", "ValueCodec", "classify_inactive", "encode_nodes", "decode_nodes"]

_NO_CHILD = np.zeros((0, 0), dtype=bool)
_NO_ORDER = np.zeros(0, dtype=np.int64)
ZIP_LEVEL = 6  # zlib's Z_DEFAULT_COMPRESSION, what OpenVDB uses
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
    v = np.ascontiguousarray(values)
    if v.dtype not in (np.float32, np.float64):
        raise TypeError(f"values must be float32 or float64, got {v.dtype}")
    a = np.ascontiguousarray(active, dtype=bool)
    c = np.zeros(a.shape, dtype=bool) if child is None else np.ascontiguousarray(child, dtype=bool)
    return _k.mask_compress(v, a, c, v.dtype.type(background))


def encode_nodes(values: np.ndarray, active: np.ndarray, child: np.ndarray | None, codec: ValueCodec,
                 *, with_masks: bool, parts: list, per_node: bool = False,
                 order: np.ndarray | None = None) -> list[int] | None:
    """Append the stored form of ``n`` nodes' value buffers to ``parts``.

    Parameters
    ----------
    values : (rows, S) float array
    active : (rows, S) bool
    child : (rows, S) bool or None
        Child masks (internal nodes only).
    codec : ValueCodec
        Background is the full-precision tree background.
    with_masks : bool
        Prefix each node with its packed value mask (leaf buffers repeat it).
    parts : list
        Bytes-like pieces are appended here (one ``writelines`` at the end).
    per_node : bool
        Keep each node's bytes in separate parts and return where they start.
    order : (n,) int64, optional
        Write rows ``order[k]`` (default: every row in order), without gathering them.

    Returns
    -------
    list of int or None
        With ``per_node``, ``n + 1`` indices into ``parts``: node k's bytes are
        ``parts[b[k]:b[k + 1]]``.

    Notes
    -----
    Blosc and raw buffers are encoded by one compiled call for all nodes
    (``_native.encode_value_nodes``: classification, half floats, blosc frames of LZ4
    blocks, over the kernel threads). Zip runs the classification and byte assembly
    in compiled kernels (:mod:`._vdb_kernels`) and hands each node's values to zlib
    from Python, since each node is its own zlib stream.
    """
    vdt = codec.value_dtype
    v = np.ascontiguousarray(values, dtype=vdt)
    a = np.ascontiguousarray(active, dtype=bool)
    if not codec.flags & COMPRESS_ZIP:
        c = _NO_CHILD if child is None else np.ascontiguousarray(child, dtype=bool)
        o = _NO_ORDER if order is None else np.ascontiguousarray(order, dtype=np.int64)
        out, starts = _native.encode_value_nodes(v, a, c, o, vdt.type(codec.background), codec.half,
                                                 codec.mask_compressed, bool(codec.flags & COMPRESS_BLOSC),
                                                 with_masks)
        if not per_node:
            parts.append(out)
            return None
        m = memoryview(out)
        s = starts.tolist()
        first = len(parts)
        parts.extend(m[s[k] : s[k + 1]] for k in range(len(s) - 1))
        return list(range(first, first + len(s)))
    if order is not None:
        v, a = v[order], a[order]
        child = None if child is None else np.asarray(child)[order]
    n, size = v.shape
    if codec.mask_compressed:
        flags, iv0, iv1, selection = classify_inactive(v, a, child, codec.background)
    else:
        flags = np.full(n, NodeFlag.NO_MASK_AND_ALL_VALS, dtype=np.uint8)
        iv0 = iv1 = np.zeros(n, dtype=vdt)
        selection = np.zeros((n, size), dtype=bool)
    keep = a | (flags == NodeFlag.NO_MASK_AND_ALL_VALS)[:, None]
    if codec.half:
        with np.errstate(over="ignore"):  # documented: beyond +-65504 becomes +-inf
            stored = v.astype("<f2")
        # Inactive values are written at full size but truncated to half precision.
        with np.errstate(over="ignore"):
            iv0 = iv0.astype(np.float16).astype(vdt)
            iv1 = iv1.astype(np.float16).astype(vdt)
    else:
        stored = v
    isz = codec.stored_dtype.itemsize
    out, data, hdr, dat = _k.pack_nodes(
        stored.view(np.uint8).reshape(n, size, isz), keep, flags,
        np.ascontiguousarray(iv0, dtype=vdt).view(np.uint8).reshape(n, vdt.itemsize),
        np.ascontiguousarray(iv1, dtype=vdt).view(np.uint8).reshape(n, vdt.itemsize),
        selection, a, with_masks, False,
    )
    hdr_l = hdr.tolist()
    out_m = memoryview(out)
    data_m = memoryview(data)
    dat_l = dat.tolist()
    append = parts.append
    pack = I64.pack
    bounds = []
    for k in range(n):
        bounds.append(len(parts))
        append(out_m[hdr_l[k] : hdr_l[k + 1]])
        s, e = dat_l[k], dat_l[k + 1]
        if codec.half and s == e:
            continue  # OpenVDB's HalfWriter writes nothing for an empty buffer
        c = zlib.compress(data_m[s:e], ZIP_LEVEL)
        if len(c) < e - s:  # OpenVDB keeps raw bytes when zlib does not shrink them
            append(pack(len(c)))
            append(c)
        else:
            append(pack(-(e - s)))
            append(data_m[s:e])
    bounds.append(len(parts))
    return bounds if per_node else None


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
    ext = _blosc.codec()
    try:
        out = ext.decompress(comp, False)
    except (RuntimeError, ValueError, TypeError, ext.error) as exc:
        raise r.error(f"corrupt file: blosc frame of {what} does not decompress ({exc})") from exc
    if len(out) != nbytes:
        raise r.error(f"corrupt file: blosc frame of {what} gave {len(out)} bytes, expected {nbytes}")
    return out


def _unblosc_all(whole: np.ndarray, buf, data_at: np.ndarray, data_len: np.ndarray, compressed: np.ndarray,
                 nbytes: np.ndarray) -> np.ndarray | None:
    """Every node's blosc frame decompressed, the frames' header checks made for all nodes
    at once (what :func:`_unblosc` checks one by one); ``None`` if any frame fails a check
    (the caller then goes node by node, for the message naming it)."""
    c = np.flatnonzero(compressed)
    at, ln, nb = data_at[c], data_len[c], nbytes[c]
    if np.any(ln < _BLOSC_HEADER.size) or np.any(nb == 0):
        return None
    # The header's nbytes and cbytes, little-endian uint32 at offsets 4 and 12.
    head = whole[at[:, None] + np.arange(16)].view("<u4")
    if not (np.array_equal(head[:, 1], nb) and np.array_equal(head[:, 3], ln)):
        return None
    decompress = _blosc.codec().decompress
    ext_error = _blosc.codec().error
    at_l, len_l, comp_l = data_at.tolist(), data_len.tolist(), compressed.tolist()
    try:
        pieces = [decompress(buf[a : a + m], False) if z else buf[a : a + m]
                  for a, m, z in zip(at_l, len_l, comp_l)]
    except (RuntimeError, ValueError, TypeError, ext_error):
        return None
    got = np.fromiter(map(len, pieces), np.int64, count=len(pieces))
    if not np.array_equal(got[c], nb):
        return None
    return np.frombuffer(b"".join(pieces), dtype=np.uint8)


def decode_nodes(r: ByteReader, active: np.ndarray, codec: ValueCodec, *, with_masks: bool,
                 what: str) -> np.ndarray:
    """Read ``n`` nodes' value buffers (the inverse of :func:`encode_nodes`).

    Parameters
    ----------
    r : ByteReader
        Positioned at the first node's buffer; left just past the last.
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
    whole = np.frombuffer(r.buf, dtype=np.uint8)
    a = np.ascontiguousarray(active, dtype=bool)
    status, bad, end, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts = _k.scan_nodes(
        whole, r.pos, np.count_nonzero(a, axis=1).astype(np.int64), size, vsz, isz, with_masks,
        codec.mask_compressed, codec.chunked, codec.half,
    )
    if status == _k.SCAN_TRUNCATED:
        raise FormatError(f"{r.source}: truncated or corrupt file: node {bad} of {what} runs past the end "
                          f"of the file (at byte {end})")
    if status == _k.SCAN_BAD_FLAG:
        raise r.error(f"corrupt file: node {bad} of {what} has unknown compression flag {whole[end]}", at=end)
    if status == _k.SCAN_BAD_RAW_SIZE:
        raise r.error(f"corrupt file: node {bad} of {what} has a raw chunk of the wrong size", at=end)
    r.seek(int(end), f"end of {what}")

    if not compressed.any():
        # Raw values: one gather, no Python loop.
        flat_b = _k.gather_bytes(whole, data_at, data_len)
    else:
        flat_b = None
        if codec.flags & COMPRESS_BLOSC:
            flat_b = _unblosc_all(whole, r.buf, data_at, data_len, compressed, counts * isz)
        if flat_b is None:
            # Node by node, each check with its own message (zip, or a blosc frame that
            # failed the checks of the fast path).
            pieces = []
            at_l, len_l, comp_l = data_at.tolist(), data_len.tolist(), compressed.tolist()
            nb_l = (counts * isz).tolist()
            buf = r.buf
            unpack = _unblosc if codec.flags & COMPRESS_BLOSC else _inflate
            for k in range(n):
                chunk = buf[at_l[k] : at_l[k] + len_l[k]]
                pieces.append(unpack(r, chunk, nb_l[k], f"node {k} of {what}") if comp_l[k] else chunk)
            flat_b = np.frombuffer(b"".join(pieces), dtype=np.uint8)
    flat = flat_b.view(st).astype(vdt, copy=False)
    if flat.size != int(counts.sum()):
        raise r.error(f"corrupt file: values of {what} do not add up to the node counts")

    iv0 = np.where(flags == 0, bg, -bg).astype(vdt)
    iv1 = np.full(n, bg, dtype=vdt)
    has0 = iv0_at >= 0
    if has0.any():
        iv0[has0] = whole[iv0_at[has0][:, None] + np.arange(vsz)].view(vdt).ravel()
    has1 = iv1_at >= 0
    if has1.any():
        iv1[has1] = whole[iv1_at[has1][:, None] + np.arange(vsz)].view(vdt).ravel()
    if (counts == size).all():
        return flat.reshape(n, size)
    return _k.expand_nodes(flat, counts, a, iv0, iv1, whole, sel_at)
