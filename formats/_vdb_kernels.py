"""Compiled kernels behind the ``.vdb`` value-buffer codec (:mod:`._vdb_values`).

Pure functions of contiguous arrays: no files, no compression libraries, no
logging. They do the per-node byte work of OpenVDB's ``io/Compression.h``
(``MaskCompress``, ``writeCompressedValues``, ``readCompressedValues``) for the
node-by-node path, where the Python wrapper loops over nodes only to call zlib or
python-blosc (zip files, other blosc codecs, files the one-pass decoder refuses). The
C++ is ``formats/_cpp/vdb.cpp``; every function releases the GIL. Blosc and raw
buffers of whole levels and trees go through ``formats/_cpp/vdb_codec.cpp``
(``_native.encode_value_nodes``, ``decode_tree_float``/``decode_tree_double``).

Per-node layout (S values per node, M = S/8 mask bytes)::

    [value mask, M bytes (leaf buffers only)]
    uint8 flag
    [inactive value 0 (flags 2, 4, 5)] [inactive value 1 (flag 5)]   (vsz bytes each)
    [selection mask, M bytes (flags 3, 4, 5)]
    values: [int64 chunk size (zip/blosc)] bytes

Functions
---------
mask_compress(values, active, child, background)
    OpenVDB's ``MaskCompress`` per node. ``values`` (n, S) float32 or float64,
    ``active`` and ``child`` (n, S) bool (child slots are not inactive values),
    ``background`` the full-precision tree background. Returns ``flags`` (n,) uint8
    (``_vdb_values.NodeFlag``), ``iv0, iv1`` (n,) values.dtype (inactive values where
    the selection mask is off / on) and ``selection`` (n, S) bool. Distinct inactive
    values are counted in slot order with exact comparisons, stopping at three,
    exactly as OpenVDB does, so flags and stored values match its files byte for
    byte; a node whose inactive values include a NaN stores all values (flag 6),
    where OpenVDB's scheme can lose such NaNs.
pack_nodes(stored, keep, flags, iv0b, iv1b, selection, masks, with_masks, inline)
    Assemble the per-node bytes of n nodes: ``stored`` (n, S, isz) uint8 values in
    their stored type, ``keep`` (n, S) bool values written, ``iv0b, iv1b`` (n, vsz)
    uint8 inactive values, ``selection, masks`` (n, S) bool. Returns ``out`` (headers,
    and values when ``inline``), ``data`` (gathered values otherwise), and ``hdr, dat``
    (n + 1,) int64 byte ranges of each node in ``out`` and ``data``.
scan_nodes(buf, start, counts_active, size, vsz, isz, with_masks, mask_compressed, chunked, half)
    Walk n nodes' value buffers in the file ``buf`` (B,) uint8 from byte ``start``.
    Returns ``status`` (``SCAN_*``), ``err_node``, ``pos`` (just past the last node,
    or where it failed), then per node ``flags`` uint8, ``iv0_at, iv1_at, sel_at``
    int64 offsets (-1 where absent), ``data_at, data_len`` int64, ``compressed`` bool
    and ``counts`` int64 (values stored).
gather_bytes(buf, at, lengths)
    Concatenate ``buf[at[k]:at[k] + lengths[k]]`` into one (sum(lengths),) uint8 array.
expand_nodes(flat, counts, active, iv0, iv1, buf, sel_at)
    Rebuild n nodes' S values, (n, S) of flat.dtype, from their stored values
    ``flat`` (in node order), the active masks and the inactive-value rules.
"""

from __future__ import annotations

from distmap.formats._native import (
    SCAN_BAD_FLAG,
    SCAN_BAD_RAW_SIZE,
    SCAN_OK,
    SCAN_TRUNCATED,
    expand_nodes,
    gather_bytes,
    mask_compress,
    pack_nodes,
    scan_nodes,
)

__all__ = ["mask_compress", "pack_nodes", "scan_nodes", "gather_bytes", "expand_nodes",
           "SCAN_OK", "SCAN_TRUNCATED", "SCAN_BAD_FLAG", "SCAN_BAD_RAW_SIZE"]
