"""The OpenVDB 5-4-3 tree: topology and buffers <-> distmap's flat leaves and tiles.

OpenVDB's ``Tree_float_5_4_3`` (Museth, "VDB: High-resolution sparse volumes with
dynamic topology", ACM TOG 32(3), 2013) is a hash-map root over 4096^3 upper
internal nodes (32^3 slots of 128^3), lower internal nodes (16^3 slots of 8^3) and
8^3 leaves. Its serialisation (``tree/Tree.h``, ``RootNode.h``, ``InternalNode.h``,
``LeafNode.h``: ``writeTopology``/``writeBuffers``) is::

    topology:
      int32  buffer count (1)
      ValueT background (truncated to half precision for _HalfFloat grids)
      uint32 root tile count, uint32 root child count
      tiles, in (x, y, z) order:   int32[3] origin, ValueT value, uint8 active
      children, in (x, y, z) order: int32[3] origin, then the upper node:
        child mask (4096 B), value mask (4096 B), its 32768 slot values (see
        _vdb_values), then for each child in slot order the lower node:
          child mask (512 B), value mask (512 B), its 4096 slot values, then for
          each child leaf in slot order its value mask (64 B)
    buffers, leaves in the same depth-first order:
      value mask (64 B), then the leaf's 512 values (see _vdb_values)

Slots are numbered ``x * D^2 + y * D + z`` of the node-local child coordinates
(D = 32, 16, 8); mask bit ``n`` is bit ``n % 64`` of little-endian uint64 word
``n // 64``. Root tiles are distmap's level-3 tiles, inactive-or-active slot values
of upper and lower nodes its level-2 and level-1 tiles; slots that are inactive
and equal to the background are empty space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from distmap.formats import _native
from distmap.formats._vdb_meta import COMPRESS_ZIP
from distmap.formats._vdb_stream import I32, U32, ByteReader
from distmap.formats._vdb_values import ValueCodec, decode_nodes, encode_nodes

__all__ = ["TreeArrays", "TreeStats", "encode_tree", "decode_tree"]

UPPER_LOG2, LOWER_LOG2, LEAF_LOG2 = 5, 4, 3
UPPER_SLOTS, LOWER_SLOTS, LEAF_SLOTS = 1 << 15, 1 << 12, 1 << 9
UPPER_SPAN, LOWER_SPAN = 4096, 128  # voxels per upper node edge, per upper slot edge


@dataclass(frozen=True)
class TreeArrays:
    """A tree in distmap's flat form (the arrays :class:`~distmap.formats.grid.Grid` takes)."""

    background: float
    leaf_origins: np.ndarray  # (N, 3) int32
    leaf_values: np.ndarray  # (N, 512) float32 or float64, offset x*64 + y*8 + z
    leaf_active: np.ndarray  # (N, 512) bool
    tile_origins: np.ndarray  # (T, 3) int32
    tile_levels: np.ndarray  # (T,) uint8
    tile_values: np.ndarray  # (T,) float64
    tile_active: np.ndarray  # (T,) bool


@dataclass(frozen=True)
class TreeStats:
    """Node counts of a written tree (for ``file_mem_bytes``)."""

    leaves: int
    lowers: int
    uppers: int
    root_tiles: int


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique rows of an (M, 3) int array in lexicographic (x, y, z) order, and the inverse."""
    if a.shape[0] == 0:
        return a.reshape(0, 3), np.zeros(0, dtype=np.int64)
    order = np.lexsort((a[:, 2], a[:, 1], a[:, 0]))
    s = a[order]
    new = np.ones(s.shape[0], dtype=bool)
    new[1:] = (s[1:] != s[:-1]).any(axis=1)
    inverse = np.empty(a.shape[0], dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return s[new], inverse


def _slot(c: np.ndarray, shift: int, log2: int) -> np.ndarray:
    """Slot index ``x*D^2 + y*D + z`` of (M, 3) coordinates in their parent node."""
    m = (1 << log2) - 1
    q = (c >> shift) & m
    return (q[:, 0] << (2 * log2)) | (q[:, 1] << log2) | q[:, 2]


def _slot_coords(slots: np.ndarray, log2: int) -> np.ndarray:
    """Inverse of :func:`_slot`: (M, 3) node-local child coordinates."""
    m = (1 << log2) - 1
    s = slots.astype(np.int64)
    return np.stack([(s >> (2 * log2)) & m, (s >> log2) & m, s & m], axis=1)


def _node_parts(values, active, child, codec) -> tuple[list, list]:
    """Encode internal nodes, returning (parts, starts) with node k in parts[starts[k]:starts[k+1]]."""
    parts: list = []
    starts = encode_nodes(values, active, child, codec, with_masks=False, parts=parts, per_node=True)
    return parts, starts


def encode_tree(grid, codec: ValueCodec) -> tuple[list, list, TreeStats]:
    """Build the 5-4-3 tree of a Grid and serialise it.

    Parameters
    ----------
    grid : Grid
    codec : ValueCodec
        Value type, half flag, compression flags and the full-precision background.

    Returns
    -------
    topology, buffers : list of bytes-like
        The two sections, as parts to be written in order.
    stats : TreeStats

    Notes
    -----
    Node membership, ordering (root map order, then slot order, depth first), masks
    and slot values are computed with vectorised NumPy over all leaves and tiles, and
    all nodes of a level are encoded in one kernel call (blosc frames included; the
    leaves in depth-first order without gathering them); the only Python loops
    interleave the internal nodes' parts (tens to thousands of nodes) and, for zip,
    hand each node to zlib.
    """
    vdt = codec.value_dtype
    bg = vdt.type(codec.background)
    o = grid.leaf_origins.astype(np.int64)
    lev = grid.tile_levels
    t_o = grid.tile_origins.astype(np.int64)
    t_v = grid.tile_values.astype(vdt)
    t_a = grid.tile_active
    t1, t2, t3 = (lev == 1), (lev == 2), (lev == 3)

    # Lower nodes: every 128^3 block holding a leaf or a level-1 tile.
    lower_c, lower_inv = _unique_rows(np.concatenate([o >> 7, t_o[t1] >> 7]))
    n_leaf = o.shape[0]
    leaf_lower, t1_lower = lower_inv[:n_leaf], lower_inv[n_leaf:]
    # Upper nodes: every 4096^3 block holding a lower node or a level-2 tile.
    upper_c, upper_inv = _unique_rows(np.concatenate([lower_c >> 5, t_o[t2] >> 12]))
    n_low = lower_c.shape[0]
    lower_upper, t2_upper = upper_inv[:n_low], upper_inv[n_low:]
    n_up = upper_c.shape[0]

    # Depth-first order: lowers by (upper, slot), leaves by (lower rank, slot).
    lower_slot = _slot(lower_c, 0, UPPER_LOG2)
    lower_order = np.lexsort((lower_slot, lower_upper))
    lower_rank = np.empty(n_low, dtype=np.int64)
    lower_rank[lower_order] = np.arange(n_low)
    leaf_slot = _slot(o, 3, LOWER_LOG2)
    leaf_order = np.lexsort((leaf_slot, lower_rank[leaf_lower]))

    # Upper nodes' slot tables.
    up_child = np.zeros((n_up, UPPER_SLOTS), dtype=bool)
    up_child[lower_upper, lower_slot] = True
    up_vals = np.full((n_up, UPPER_SLOTS), bg, dtype=vdt)
    up_vals[up_child] = 0  # OpenVDB writes zero in child slots
    up_act = np.zeros((n_up, UPPER_SLOTS), dtype=bool)
    s2 = _slot(t_o[t2], 7, UPPER_LOG2)
    up_vals[t2_upper, s2] = t_v[t2]
    up_act[t2_upper, s2] = t_a[t2]
    # Lower nodes' slot tables, in depth-first order.
    lo_child = np.zeros((n_low, LOWER_SLOTS), dtype=bool)
    lo_child[lower_rank[leaf_lower], leaf_slot] = True
    lo_vals = np.full((n_low, LOWER_SLOTS), bg, dtype=vdt)
    lo_vals[lo_child] = 0
    lo_act = np.zeros((n_low, LOWER_SLOTS), dtype=bool)
    s1 = _slot(t_o[t1], 3, LOWER_LOG2)
    lo_vals[lower_rank[t1_lower], s1] = t_v[t1]
    lo_act[lower_rank[t1_lower], s1] = t_a[t1]

    up_parts, up_starts = _node_parts(up_vals, up_act, up_child, codec)
    lo_parts, lo_starts = _node_parts(lo_vals, lo_act, lo_child, codec)
    leaf_active = grid.leaf_active.reshape(n_leaf, LEAF_SLOTS)
    leaf_masks = np.packbits(leaf_active, axis=1, bitorder="little")[leaf_order].tobytes()
    # Leaves per lower (in depth-first order) and lowers per upper, as offsets.
    leaf_end = np.cumsum(np.bincount(lower_rank[leaf_lower], minlength=n_low)).tolist()
    low_end = np.cumsum(np.bincount(lower_upper, minlength=n_up)).tolist()

    bg_file = vdt.type(np.float16(bg)) if codec.half else bg
    order3 = np.lexsort((t_o[t3][:, 2], t_o[t3][:, 1], t_o[t3][:, 0]))
    root_tiles = np.zeros(int(t3.sum()), dtype=[("o", "<i4", (3,)), ("v", vdt), ("a", "u1")])
    root_tiles["o"] = t_o[t3][order3]
    root_tiles["v"] = t_v[t3][order3]
    root_tiles["a"] = t_a[t3][order3]

    topo: list = [I32.pack(1), bg_file.tobytes(), U32.pack(root_tiles.shape[0]), U32.pack(n_up),
                  root_tiles.tobytes()]
    up_origin = (upper_c * UPPER_SPAN).astype("<i4")
    up_cm = np.packbits(up_child, axis=1, bitorder="little")
    up_vm = np.packbits(up_act, axis=1, bitorder="little")
    lo_cm = np.packbits(lo_child, axis=1, bitorder="little")
    lo_vm = np.packbits(lo_act, axis=1, bitorder="little")
    r0 = 0
    for u in range(n_up):
        topo += [up_origin[u].tobytes(), up_cm[u].tobytes(), up_vm[u].tobytes()]
        topo += up_parts[up_starts[u] : up_starts[u + 1]]
        for r in range(r0, low_end[u]):
            topo += [lo_cm[r].tobytes(), lo_vm[r].tobytes()]
            topo += lo_parts[lo_starts[r] : lo_starts[r + 1]]
            a = leaf_end[r - 1] if r else 0
            topo.append(leaf_masks[a * 64 : leaf_end[r] * 64])
        r0 = low_end[u]

    buffers: list = []
    if n_leaf:
        encode_nodes(grid.leaf_values.reshape(n_leaf, LEAF_SLOTS), leaf_active, None, codec, with_masks=True,
                     parts=buffers, order=leaf_order)
    return topo, buffers, TreeStats(n_leaf, n_low, n_up, int(root_tiles.shape[0]))


def _read_mask(r: ByteReader, slots: int, what: str) -> np.ndarray:
    raw = r.array(np.uint8, slots // 8, what)
    return np.unpackbits(raw, bitorder="little").astype(bool)


def _tiles_of(vals, act, child, bg):
    """Slots of one internal node that hold a tile (active, or a non-background value)."""
    return np.flatnonzero(~child & (act | (vals != bg)))


def _decode_nodes_native(r: ByteReader, n_up: int, codec: ValueCodec, bg):
    """Every internal node and leaf buffer in one compiled pass (``_native.decode_tree_*``),
    the reader left past them; ``None`` (the reader where it was) when the pass refuses the
    file: something is truncated or corrupt, or a blosc frame is not LZ4."""
    decode = _native.decode_tree_double if codec.value_dtype == np.float64 else _native.decode_tree_float
    whole = np.frombuffer(r.buf, dtype=np.uint8)
    status, end, *arrays = decode(whole, r.pos, n_up, float(bg), codec.half,
                                  codec.mask_compressed, codec.chunked)
    if status != _native.TREE_OK:
        return None
    r.seek(int(end), "end of the tree")
    return arrays


def decode_tree(r: ByteReader, codec_for, what: str) -> TreeArrays:
    """Read a tree's topology and buffers (the inverse of :func:`encode_tree`).

    Parameters
    ----------
    r : ByteReader
        Positioned at the start of the topology.
    codec_for : callable
        ``codec_for(background) -> ValueCodec``: the value codec, given the
        background read from the file.
    what : str
        Description for error messages (``"grid 'density'"``).

    Raises
    ------
    FormatError
        Truncated data, misaligned node origins or impossible counts.

    Notes
    -----
    Blosc and raw trees are read in one compiled pass over every internal node and
    leaf buffer (:func:`_decode_nodes_native`, the LZ4 frames decoded on the kernel
    threads). Zip trees, blosc frames of other codecs and anything that pass refuses
    are read node by node below, whose checks name the node that is wrong.
    """
    vdt = codec_for(0.0).value_dtype
    count = r.i32(f"buffer count of {what}")
    if count != 1:
        raise r.error(f"corrupt file: {what} claims {count} value buffers per leaf, expected 1", at=r.pos - 4)
    bg = r.scalar(vdt, f"background of {what}")
    codec = codec_for(float(bg))
    n_tiles = r.u32(f"root tile count of {what}")
    n_up = r.u32(f"root child count of {what}")
    tile_rec = np.dtype([("o", "<i4", (3,)), ("v", vdt), ("a", "u1")])
    if n_tiles * tile_rec.itemsize > r.remaining or n_up * (12 + 2 * UPPER_SLOTS // 8) > r.remaining:
        raise r.error(f"truncated or corrupt file: {what} claims {n_tiles} root tiles and {n_up} root children, "
                      f"more than the {r.remaining} bytes left hold")
    root = r.array(tile_rec, n_tiles, f"root tiles of {what}")
    t_o = [root["o"].astype(np.int64)]
    t_l = [np.full(n_tiles, 3, dtype=np.uint8)]
    t_v = [root["v"].astype(np.float64)]
    t_a = [root["a"] != 0]
    if np.any(t_o[0] % UPPER_SPAN):
        raise r.error(f"corrupt file: a root tile of {what} is not aligned to 4096 voxels")
    keep = t_a[0] | (root["v"] != bg)
    t_o[0], t_l[0], t_v[0], t_a[0] = t_o[0][keep], t_l[0][keep], t_v[0][keep], t_a[0][keep]

    if not codec.flags & COMPRESS_ZIP:
        fast = _decode_nodes_native(r, n_up, codec, bg)
        if fast is not None:
            origins, values, masks, n_o, n_l, n_v, n_a = fast
            return TreeArrays(
                background=float(bg),
                leaf_origins=origins,
                leaf_values=values,
                leaf_active=masks,
                tile_origins=np.concatenate([t_o[0], n_o]).astype(np.int32),
                tile_levels=np.concatenate([t_l[0], n_l]),
                tile_values=np.concatenate([t_v[0], n_v]),
                tile_active=np.concatenate([t_a[0], n_a]),
            )
    # Node by node: zip, blosc frames of other codecs, and files the compiled pass refused
    # (this pass names what is wrong).
    leaf_origins = []
    leaf_masks = []
    for u in range(n_up):
        origin = r.array("<i4", 3, f"origin of upper node {u} of {what}").astype(np.int64)
        if np.any(origin % UPPER_SPAN):
            raise r.error(f"corrupt file: upper node {u} of {what} has unaligned origin {origin.tolist()}")
        uc = _read_mask(r, UPPER_SLOTS, f"child mask of upper node {u} of {what}")
        ua = _read_mask(r, UPPER_SLOTS, f"value mask of upper node {u} of {what}")
        uv = decode_nodes(r, ua[None], codec, with_masks=False, what=f"upper node {u} of {what}")[0]
        s = _tiles_of(uv, ua, uc, bg)
        if s.size:
            t_o.append(origin + _slot_coords(s, UPPER_LOG2) * LOWER_SPAN)
            t_l.append(np.full(s.size, 2, dtype=np.uint8))
            t_v.append(uv[s].astype(np.float64))
            t_a.append(ua[s])
        for ls in np.flatnonzero(uc):
            lo_origin = origin + _slot_coords(np.array([ls]), UPPER_LOG2)[0] * LOWER_SPAN
            lw = f"lower node at {lo_origin.tolist()} of {what}"
            lc = _read_mask(r, LOWER_SLOTS, f"child mask of {lw}")
            la = _read_mask(r, LOWER_SLOTS, f"value mask of {lw}")
            lv = decode_nodes(r, la[None], codec, with_masks=False, what=lw)[0]
            s = _tiles_of(lv, la, lc, bg)
            if s.size:
                t_o.append(lo_origin + _slot_coords(s, LOWER_LOG2) * 8)
                t_l.append(np.full(s.size, 1, dtype=np.uint8))
                t_v.append(lv[s].astype(np.float64))
                t_a.append(la[s])
            children = np.flatnonzero(lc)
            if children.size:
                raw = r.array(np.uint8, children.size * 64, f"leaf masks of {lw}")
                leaf_masks.append(raw.reshape(children.size, 64))
                leaf_origins.append(lo_origin + _slot_coords(children, LOWER_LOG2) * 8)

    if leaf_masks:
        masks = np.unpackbits(np.concatenate(leaf_masks), axis=1, bitorder="little").astype(bool)
        origins = np.concatenate(leaf_origins)
        values = decode_nodes(r, masks, codec, with_masks=True, what=f"leaf buffers of {what}")
    else:
        masks = np.zeros((0, LEAF_SLOTS), dtype=bool)
        origins = np.zeros((0, 3), dtype=np.int64)
        values = np.zeros((0, LEAF_SLOTS), dtype=vdt)
    return TreeArrays(
        background=float(bg),
        leaf_origins=origins.astype(np.int32),
        leaf_values=values,
        leaf_active=masks,
        tile_origins=np.concatenate(t_o).astype(np.int32),
        tile_levels=np.concatenate(t_l),
        tile_values=np.concatenate(t_v),
        tile_active=np.concatenate(t_a),
    )
