"""Numba kernels behind the ``.vdb`` value-buffer codec (:mod:`._vdb_values`).

Pure functions of contiguous arrays: no files, no compression libraries, no
logging. They do the per-node byte work of OpenVDB's ``io/Compression.h``
(``MaskCompress``, ``writeCompressedValues``, ``readCompressedValues``) so that
the Python wrapper loops over nodes only to call zlib or blosc.

Per-node layout (S values per node, M = S/8 mask bytes)::

    [value mask, M bytes (leaf buffers only)]
    uint8 flag
    [inactive value 0 (flags 2, 4, 5)] [inactive value 1 (flag 5)]   (vsz bytes each)
    [selection mask, M bytes (flags 3, 4, 5)]
    values: [int64 chunk size (zip/blosc)] bytes
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit

__all__ = ["mask_compress", "pack_nodes", "scan_nodes", "gather_bytes", "expand_nodes",
           "SCAN_OK", "SCAN_TRUNCATED", "SCAN_BAD_FLAG", "SCAN_BAD_RAW_SIZE"]

SCAN_OK = 0
SCAN_TRUNCATED = 1
SCAN_BAD_FLAG = 2
SCAN_BAD_RAW_SIZE = 3


@njit
def mask_compress(values, active, child, background):
    """OpenVDB's ``MaskCompress`` per node.

    Parameters
    ----------
    values : (n, S) float32 or float64
    active : (n, S) bool
        Value masks.
    child : (n, S) bool
        Child masks (all False for leaves); child slots are not inactive values.
    background : scalar of values.dtype
        Full-precision tree background.

    Returns
    -------
    flags : (n,) uint8
        Per-node flag 0..6 (see ``_vdb_values.NodeFlag``).
    iv0, iv1 : (n,) values.dtype
        Inactive values reconstructed where the selection mask is off / on.
    selection : (n, S) bool

    Notes
    -----
    Distinct inactive values are counted in slot order with exact comparisons,
    stopping at three, exactly as OpenVDB does, so flags and stored values match its
    files byte for byte. One deliberate difference: a node whose inactive values
    include a NaN stores all values (flag 6); OpenVDB's scheme can lose such NaNs.
    """
    n, size = values.shape
    flags = np.empty(n, np.uint8)
    iv0 = np.empty(n, values.dtype)
    iv1 = np.empty(n, values.dtype)
    selection = np.zeros((n, size), np.bool_)
    bg = background
    nbg = -background
    for k in range(n):
        cnt = 0
        a0 = bg
        a1 = bg
        has_nan = False
        for i in range(size):
            if active[k, i] or child[k, i]:
                continue
            x = values[k, i]
            if x != x:
                has_nan = True
                break
            if (cnt > 0 and x == a0) or (cnt > 1 and x == a1):
                continue
            if cnt == 0:
                a0 = x
            elif cnt == 1:
                a1 = x
            cnt += 1
            if cnt >= 3:
                break
        f = 6
        if has_nan or cnt > 2:
            f = 6
        elif cnt == 0:
            f = 0
        elif cnt == 1:
            if a0 == bg:
                f = 0
            elif a0 == nbg:
                f = 1
            else:
                f = 2
        else:  # two distinct inactive values
            if a0 != bg and a1 != bg:
                f = 5
            elif a1 == bg:
                f = 3 if a0 == nbg else 4
            else:  # a0 is the background: swap so the stored value comes first
                t = a0
                a0 = a1
                a1 = t
                f = 3 if a0 == nbg else 4
        if f == 0 or f == 6:
            a0 = bg
        elif f == 1:
            a0 = nbg
        if f != 5:
            a1 = bg
        if f == 3:
            a0 = nbg
        flags[k] = f
        iv0[k] = a0
        iv1[k] = a1
        if f == 3 or f == 4 or f == 5:
            for i in range(size):
                if not active[k, i] and values[k, i] == a1:
                    selection[k, i] = True
    return flags, iv0, iv1, selection


@njit
def _put_bits(out, pos, bits, k):
    """Pack row ``k`` of a bool array into bytes at ``out[pos:]``, least significant bit first."""
    nbytes = bits.shape[1] // 8
    for b in range(nbytes):
        byte = 0
        for j in range(8):
            if bits[k, b * 8 + j]:
                byte |= 1 << j
        out[pos + b] = byte
    return pos + nbytes


@njit
def pack_nodes(stored, keep, flags, iv0b, iv1b, selection, masks, with_masks, inline):
    """Assemble the per-node bytes of n nodes.

    Parameters
    ----------
    stored : (n, S, isz) uint8
        Values in their stored type (float32, float64 or half), as bytes.
    keep : (n, S) bool
        Which values are written (active ones, or all for flag 6).
    flags : (n,) uint8
    iv0b, iv1b : (n, vsz) uint8
        Inactive values as bytes (full value size).
    selection, masks : (n, S) bool
        Selection masks and value masks.
    with_masks : bool
        Prefix each node with its packed value mask.
    inline : bool
        Put each node's values right after its header in ``out`` (no compression);
        otherwise gather them into ``data``.

    Returns
    -------
    out : (B,) uint8
        Headers (and values when ``inline``).
    data : (D,) uint8
        Gathered values when not ``inline`` (else empty).
    hdr : (n + 1,) int64
        Node k's part of ``out`` is ``out[hdr[k]:hdr[k + 1]]``.
    dat : (n + 1,) int64
        Node k's values are ``data[dat[k]:dat[k + 1]]`` (or, inline, the tail of its part).
    """
    n, size, isz = stored.shape
    vsz = iv0b.shape[1]
    msz = size // 8
    hdr = np.zeros(n + 1, np.int64)
    dat = np.zeros(n + 1, np.int64)
    for k in range(n):
        cnt = 0
        for i in range(size):
            if keep[k, i]:
                cnt += 1
        f = flags[k]
        h = 1
        if with_masks:
            h += msz
        if f == 2 or f == 4 or f == 5:
            h += vsz
        if f == 5:
            h += vsz
        if f == 3 or f == 4 or f == 5:
            h += msz
        d = cnt * isz
        dat[k + 1] = dat[k] + d
        hdr[k + 1] = hdr[k] + h + (d if inline else 0)
    out = np.empty(hdr[n], np.uint8)
    data = np.empty(0 if inline else dat[n], np.uint8)
    for k in range(n):
        p = hdr[k]
        if with_masks:
            p = _put_bits(out, p, masks, k)
        f = flags[k]
        out[p] = f
        p += 1
        if f == 2 or f == 4 or f == 5:
            for b in range(vsz):
                out[p + b] = iv0b[k, b]
            p += vsz
        if f == 5:
            for b in range(vsz):
                out[p + b] = iv1b[k, b]
            p += vsz
        if f == 3 or f == 4 or f == 5:
            p = _put_bits(out, p, selection, k)
        if inline:
            dst = out
        else:
            dst = data
            p = dat[k]
        for i in range(size):
            if keep[k, i]:
                for b in range(isz):
                    dst[p + b] = stored[k, i, b]
                p += isz
    return out, data, hdr, dat


@njit
def scan_nodes(buf, start, counts_active, size, vsz, isz, with_masks, mask_compressed, chunked, half):
    """Walk n nodes' value buffers in ``buf`` from byte ``start``, recording where things are.

    Parameters
    ----------
    buf : (B,) uint8
        The whole file.
    start : int
        Byte offset of the first node.
    counts_active : (n,) int64
        Active values per node (from the topology's value masks).
    size, vsz, isz : int
        Values per node, bytes per full value, bytes per stored value.
    with_masks, mask_compressed, chunked, half : bool
        Leaf buffers (a mask copy first); active-mask compression; zip or blosc
        chunks with int64 size prefixes; half-float storage.

    Returns
    -------
    status : int
        ``SCAN_OK`` or an error code; then ``err_node`` and ``pos`` say where.
    err_node : int
    pos : int
        Offset just past the last node (or of the failure).
    flags : (n,) uint8
    iv0_at, iv1_at, sel_at : (n,) int64
        Offsets of inactive values and selection masks, -1 where absent.
    data_at, data_len : (n,) int64
        Offset and byte length of each node's value bytes (compressed or raw).
    compressed : (n,) bool
        The bytes are a zlib/blosc chunk (else raw values).
    counts : (n,) int64
        Values stored per node.
    """
    n = counts_active.shape[0]
    msz = size // 8
    flags = np.zeros(n, np.uint8)
    iv0_at = np.full(n, -1, np.int64)
    iv1_at = np.full(n, -1, np.int64)
    sel_at = np.full(n, -1, np.int64)
    data_at = np.zeros(n, np.int64)
    data_len = np.zeros(n, np.int64)
    compressed = np.zeros(n, np.bool_)
    counts = np.zeros(n, np.int64)
    end = buf.shape[0]
    p = start
    for k in range(n):
        if with_masks:
            if p + msz > end:
                return SCAN_TRUNCATED, k, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
            p += msz
        if p + 1 > end:
            return SCAN_TRUNCATED, k, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
        f = buf[p]
        if f > 6:
            return SCAN_BAD_FLAG, k, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
        flags[k] = f
        p += 1
        if f == 2 or f == 4 or f == 5:
            iv0_at[k] = p
            p += vsz
        if f == 5:
            iv1_at[k] = p
            p += vsz
        if f == 3 or f == 4 or f == 5:
            sel_at[k] = p
            p += msz
        if p > end:
            return SCAN_TRUNCATED, k, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
        cnt = counts_active[k] if (mask_compressed and f != 6) else size
        counts[k] = cnt
        nbytes = cnt * isz
        if half and cnt == 0:
            data_at[k] = p
            continue  # HalfWriter writes nothing for an empty buffer
        if chunked:
            if p + 8 > end:
                return SCAN_TRUNCATED, k, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
            c = np.int64(0)
            for b in range(8):
                c |= np.int64(buf[p + b]) << np.int64(8 * b)
            p += 8
            if c <= 0:
                if -c != nbytes:
                    return SCAN_BAD_RAW_SIZE, k, p - 8, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
                data_at[k] = p
                data_len[k] = nbytes
            else:
                data_at[k] = p
                data_len[k] = c
                compressed[k] = True
        else:
            data_at[k] = p
            data_len[k] = nbytes
        if p + data_len[k] > end:
            return SCAN_TRUNCATED, k, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts
        p += data_len[k]
    return SCAN_OK, -1, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts


@njit
def gather_bytes(buf, at, lengths):
    """Concatenate ``buf[at[k]:at[k] + lengths[k]]`` for all k into one (sum(lengths),) uint8 array."""
    total = 0
    for k in range(at.shape[0]):
        total += lengths[k]
    out = np.empty(total, np.uint8)
    p = 0
    for k in range(at.shape[0]):
        n = lengths[k]
        out[p : p + n] = buf[at[k] : at[k] + n]
        p += n
    return out


@njit
def expand_nodes(flat, counts, active, iv0, iv1, buf, sel_at):
    """Rebuild n nodes' S values from their stored values and inactive-value rules.

    Parameters
    ----------
    flat : (sum(counts),) float32 or float64
        Stored values of all nodes, in node order.
    counts : (n,) int64
        Values stored per node: S (every value) or the active count.
    active : (n, S) bool
    iv0, iv1 : (n,) flat.dtype
        Inactive values where the selection mask is off / on.
    buf : (B,) uint8
        The file, holding the selection masks.
    sel_at : (n,) int64
        Offset of each node's selection mask in ``buf``, or -1 (all off).

    Returns
    -------
    (n, S) flat.dtype
    """
    n, size = active.shape
    out = np.empty((n, size), flat.dtype)
    p = 0
    for k in range(n):
        if counts[k] == size:
            out[k, :] = flat[p : p + size]
            p += size
            continue
        s = sel_at[k]
        for i in range(size):
            if active[k, i]:
                out[k, i] = flat[p]
                p += 1
            elif s >= 0 and (buf[s + (i >> 3)] >> (i & 7)) & 1:
                out[k, i] = iv1[k]
            else:
                out[k, i] = iv0[k]
    return out
