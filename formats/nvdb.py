"""NanoVDB ``.nvdb`` files for GPU renderers (writer and reader).

NanoVDB (Museth 2021, "NanoVDB: A GPU-Friendly and Portable VDB Data Structure for
Real-Time Rendering and Simulation", SIGGRAPH talks) linearises an OpenVDB 5-4-3 tree
into one pointer-free buffer. Our :class:`~distmap.formats.grid.Grid` is already
that tree, flattened, so the writer only has to lay the nodes out.

Layers, bottom to top (all little-endian, every struct 32-byte aligned):

1. **Records**: fixed structured dtypes for ``GridData`` (672 B), ``TreeData`` (64 B),
   ``RootData`` (64 B float / 96 B double) and its tiles (32 B), the upper internal
   node (32^3 slots, 270,400 B), the lower internal node (16^3 slots, 33,856 B) and
   the leaf (8^3 voxels, 2,144 B float / 4,224 B double). Offsets are those of
   NanoVDB ABI 32 (``NanoVDB.h``, ``PNanoVDB.h``).
2. **Grid buffer**: ``[GridData][TreeData][RootData][root tiles][upper nodes]
   [lower nodes][leaves]``, breadth-first; every child pointer is a signed byte
   offset from its parent node; nodes of a level are ordered as a depth-first walk
   of their parents visits them. Nodes carry the index bounding box of their active
   values and min / max / average / standard deviation of those values (tiles
   weighted by the voxels they cover).
3. **File**: one segment, ``FileHeader`` (16 B: magic ``NanoVDB0``, version, grid
   count, codec) then per grid ``FileMetaData`` (176 B) plus its NUL-terminated name,
   then the grid buffers, each raw, or as ZIP (one zlib chunk) or BLOSC (LZ4 chunks
   of at most 1 GiB), every chunk preceded by its uint64 byte count.

The checksum is written as *disabled* (all bits set), which NanoVDB readers accept.
Our tiles map one to one: level-1 tiles are values in lower nodes, level-2 tiles
values in upper nodes, level-3 tiles root tiles. Slots with neither child nor tile
hold the background, so a lookup anywhere returns what :meth:`Grid.values_at_ijk`
returns. The reader here reads back what this writer writes (float and double
grids of this layout), for tests and round trips; other NanoVDB files are refused.
"""

from __future__ import annotations

import struct
import zlib
from enum import StrEnum
from pathlib import Path

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import bounded_decompress, check_finite_values, check_input_file, check_payload
from distmap.formats.atomic import atomic_path
from distmap.formats.grid import Grid, GridClass, GridSet, as_gridset
from distmap.formats.transform import Transform

__all__ = ["Codec", "write", "read", "encode_grid", "NANOVDB_VERSION"]

MAGIC_NUMB = 0x304244566F6E614E  # "NanoVDB0": file header and grid, readers of 32.x accept it
MAGIC_GRID = 0x314244566F6E614E  # "NanoVDB1": kept in GridData.mData2 since 32.6
#: NanoVDB version we write (major 32 = the ABI of these layouts).
NANOVDB_VERSION = (32, 6, 0)
_MAX_NAME = 256
_BLOSC_CHUNK = 1 << 30
_CHECKSUM_DISABLED = 0xFFFFFFFFFFFFFFFF

# GridFlags: HasBBox | HasMinMax | HasAverage | HasStdDeviation | IsBreadthFirst
_GRID_FLAGS = (1 << 1) | (1 << 2) | (1 << 3) | (1 << 4) | (1 << 5)
_GRID_TYPE = {np.dtype(np.float32): 1, np.dtype(np.float64): 2}
_GRID_CLASS = {GridClass.UNKNOWN: 0, GridClass.LEVEL_SET: 1, GridClass.FOG_VOLUME: 2}
_CLASS_FROM = {v: k for k, v in _GRID_CLASS.items()}

_INT_MAX, _INT_MIN = np.iinfo(np.int32).max, np.iinfo(np.int32).min
_DBL_MAX = np.finfo(np.float64).max

# Edge log2 of each node level: leaf 3, lower 4 (+3 = 7 total), upper 5 (+7 = 12 total).
_LEAF_TOTAL, _LOWER_TOTAL, _UPPER_TOTAL = 3, 7, 12


class Codec(StrEnum):
    """Compression of the grid buffers in the file (``io::Codec``)."""

    NONE = "none"  #: raw buffer, what GPU loaders map directly
    ZIP = "zip"  #: one zlib stream per grid
    BLOSC = "blosc"  #: blosc LZ4 chunks of at most 1 GiB


_CODEC_ID = {Codec.NONE: 0, Codec.ZIP: 1, Codec.BLOSC: 2}
_CODEC_FROM = {v: k for k, v in _CODEC_ID.items()}


def _version_word(major: int, minor: int, patch: int) -> int:
    return (major << 21) | (minor << 10) | patch


# -- layer 1: records ---------------------------------------------------------------
def _layout(value: np.dtype) -> dict:
    """Structured dtypes of the node records for value type float32 or float64."""
    v = np.dtype(value).newbyteorder("<")
    vs = v.itemsize
    if vs == 4:
        root_off, root_size, tile_val, leaf_stats, leaf_table, leaf_size = 28, 64, 20, 80, 96, 2144
    else:
        root_off, root_size, tile_val, leaf_stats, leaf_table, leaf_size = 32, 96, 24, 80, 128, 4224
    stats = lambda base: dict(  # noqa: E731 - four consecutive values or stats
        names=["min", "max", "avg", "std"], formats=[v] * 4, offsets=[base + n * vs for n in range(4)]
    )

    def rec(fields: dict, extra: dict, itemsize: int) -> np.dtype:
        names = list(fields) + extra["names"]
        formats = [f for f, _ in fields.values()] + extra["formats"]
        offsets = [o for _, o in fields.values()] + extra["offsets"]
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})

    root = rec({"bbox": (("<i4", (2, 3)), 0), "table_size": ("<u4", 24), "background": (v, root_off)},
               stats(root_off + vs), root_size)
    tile = np.dtype({"names": ["key", "child", "state", "value"], "formats": ["<u8", "<i8", "<u4", v],
                     "offsets": [0, 8, 16, tile_val], "itemsize": 32})

    def internal(log2: int) -> np.dtype:
        n = 1 << (3 * log2)
        mask = n // 8
        base = 32 + 2 * mask
        return rec({"bbox": (("<i4", (2, 3)), 0), "flags": ("<u8", 24), "value_mask": (("u1", mask), 32),
                    "child_mask": (("u1", mask), 32 + mask), "table": (("<i8", n), base + 32)},
                   stats(base), base + 32 + 8 * n)

    leaf = rec({"bbox_min": (("<i4", 3), 0), "bbox_dif": (("u1", 3), 12), "flags": ("u1", 15),
                "value_mask": (("u1", 64), 16), "values": ((v, 512), leaf_table)},
               stats(leaf_stats), leaf_size)
    upper, lower = internal(5), internal(4)
    assert upper.itemsize == 270400 and lower.itemsize == 33856 and upper.fields["table"][1] == 8256
    return {"value": v, "root": root, "tile": tile, "upper": upper, "lower": lower, "leaf": leaf}


_GRID_HEAD = struct.Struct("<QQIIIIQ256s")  # magic, checksum, version, flags, index, count, size, name
_MAP = struct.Struct("<9f9f3ff9d9d3dd")  # 264 B at 296
_GRID_TAIL = struct.Struct("<6d3dIIqIIQQ")  # world bbox, voxel size, class, type, blind off/count, data0..2
_TREE = struct.Struct("<4q3I3IQ")
_FILE_HEADER = struct.Struct("<QIHH")
_FILE_META = struct.Struct("<QQQQII6d6i3dI4I3IHHI")
assert _GRID_HEAD.size == 296 and _MAP.size == 264 and _GRID_TAIL.size == 112 and _TREE.size == 64
assert _FILE_META.size == 176


def _string_hash(name: str) -> int:
    """``nanovdb::io::stringHash`` of a grid name (FileMetaData.nameKey)."""
    h = 0
    for c in name.encode("utf-8"):
        overflow = h >> 56
        h = (h * 67 + c + overflow) & 0xFFFFFFFFFFFFFFFF
    return h


def _root_key(origin: np.ndarray) -> np.ndarray:
    """64-bit root keys (NANOVDB_USE_SINGLE_ROOT_KEY) of (M, 3) upper-node origins."""
    u = origin.astype(np.int64) & 0xFFFFFFFF
    return ((u[:, 2] >> 12) | ((u[:, 1] >> 12) << 21) | ((u[:, 0] >> 12) << 42)).astype(np.uint64)


def _slot(ijk: np.ndarray, log2: int, child_total: int) -> np.ndarray:
    """Linear slot of (M, 3) coordinates in a node of edge ``1 << log2`` children."""
    m = (1 << (log2 + child_total)) - 1
    c = (ijk.astype(np.int64) & m) >> child_total
    return (c[:, 0] << (2 * log2)) | (c[:, 1] << log2) | c[:, 2]


def _mask_bytes(bits: np.ndarray) -> np.ndarray:
    """(N, n) bool -> (N, n/8) uint8 in NanoVDB's Mask order (bit i of 64-bit word i/64)."""
    return np.packbits(bits, axis=1, bitorder="little")


class _Acc:
    """Per-node accumulators of active-value statistics and bounding boxes."""

    def __init__(self, n: int):
        self.count = np.zeros(n, np.float64)
        self.sum = np.zeros(n, np.float64)
        self.sumsq = np.zeros(n, np.float64)
        self.lo_v = np.full(n, np.inf)
        self.hi_v = np.full(n, -np.inf)
        self.lo = np.full((n, 3), np.iinfo(np.int64).max, np.int64)
        self.hi = np.full((n, 3), np.iinfo(np.int64).min, np.int64)

    def add(self, idx, count, total, total_sq, vmin, vmax, lo, hi) -> None:
        sel = np.asarray(count) > 0
        idx = np.asarray(idx)[sel]
        np.add.at(self.count, idx, np.asarray(count, np.float64)[sel])
        np.add.at(self.sum, idx, np.asarray(total, np.float64)[sel])
        np.add.at(self.sumsq, idx, np.asarray(total_sq, np.float64)[sel])
        np.minimum.at(self.lo_v, idx, np.asarray(vmin, np.float64)[sel])
        np.maximum.at(self.hi_v, idx, np.asarray(vmax, np.float64)[sel])
        np.minimum.at(self.lo, idx, np.asarray(lo, np.int64)[sel])
        np.maximum.at(self.hi, idx, np.asarray(hi, np.int64)[sel])

    def add_tiles(self, idx, origins, values, span: int) -> None:
        n = len(idx)
        c = np.full(n, float(span) ** 3)
        v = np.asarray(values, np.float64)
        o = np.asarray(origins, np.int64).reshape(-1, 3)
        self.add(idx, c, v * c, v * v * c, v, v, o, o + span - 1)

    @property
    def active(self) -> np.ndarray:
        return self.count > 0

    def stats(self):
        """(min, max, avg, std) arrays, zero where a node has no active value."""
        act = self.active
        with np.errstate(invalid="ignore", divide="ignore"):
            avg = np.where(act, self.sum / np.maximum(self.count, 1), 0.0)
            var = np.where(act, self.sumsq / np.maximum(self.count, 1) - avg * avg, 0.0)
        return (np.where(act, self.lo_v, 0.0), np.where(act, self.hi_v, 0.0), avg, np.sqrt(np.maximum(var, 0.0)))

    def bbox(self, origins: np.ndarray):
        """Active bbox per node; empty nodes get ``origin..origin`` (NanoVDB derives the origin from it)."""
        act = self.active[:, None]
        return np.where(act, self.lo, origins), np.where(act, self.hi, origins)


# -- layer 2: one grid buffer --------------------------------------------------------
def _check(grid: Grid) -> None:
    if grid.dtype not in _GRID_TYPE:
        raise UnsupportedFormatError(f"grid {grid.name!r}: NanoVDB export takes float32 or float64, got {grid.dtype}")
    if len(grid.name.encode("utf-8")) >= _MAX_NAME:
        raise InvalidInputError(f"grid name must be shorter than {_MAX_NAME} bytes for NanoVDB, got {len(grid.name)}")


def encode_grid(grid: Grid, *, index: int = 0, count: int = 1) -> tuple[bytes, dict]:
    """Serialise one grid as a NanoVDB grid buffer.

    Parameters
    ----------
    grid : Grid
        float32 (NanoVDB ``Float``) or float64 (``Double``) values.
    index, count : int
        This grid's position in the file and the number of grids (``mGridIndex``,
        ``mGridCount``).

    Returns
    -------
    buffer : bytes
        The grid buffer (``GridData`` first), a multiple of 32 bytes.
    info : dict
        What the file's ``FileMetaData`` needs: ``voxel_count``, ``node_count``
        (leaf, lower, upper, root), ``tile_count`` (lower, upper, root active
        tiles), ``index_bbox``, ``world_bbox``, ``voxel_size``, ``grid_type``,
        ``grid_class``.

    Raises
    ------
    UnsupportedFormatError
        If the values are not float32 or float64.
    InvalidInputError
        If the name is 256 bytes or longer.
    """
    _check(grid)
    lay = _layout(grid.dtype)
    vdt = lay["value"]
    bg = vdt.type(grid.background)

    leaf_o = grid.leaf_origins.astype(np.int64)
    t1 = grid.tile_levels == 1
    t2 = grid.tile_levels == 2
    t3 = grid.tile_levels == 3
    t1_o, t2_o, t3_o = (grid.tile_origins[s].astype(np.int64) for s in (t1, t2, t3))
    t1_v, t2_v, t3_v = (grid.tile_values[s] for s in (t1, t2, t3))
    t1_a, t2_a, t3_a = (grid.tile_active[s] for s in (t1, t2, t3))

    # Node origins: upper nodes cover 4096^3, lower nodes 128^3.
    up_mask, lo_mask = ~np.int64((1 << _UPPER_TOTAL) - 1), ~np.int64((1 << _LOWER_TOTAL) - 1)
    upper_src = np.concatenate([leaf_o, t1_o, t2_o]) & up_mask
    upper_keys_all = _root_key(upper_src)
    upper_keys, first = np.unique(upper_keys_all, return_index=True)  # sorted by key
    upper_org = upper_src[first]
    lower_src = np.concatenate([leaf_o, t1_o]) & lo_mask
    # Order lower nodes by (parent upper, slot in parent): a depth-first walk.
    lo_parent = np.searchsorted(upper_keys, _root_key(lower_src))
    lo_slot = _slot(lower_src, 5, _LOWER_TOTAL)
    lo_sort = np.unique(np.stack([lo_parent, lo_slot], 1), axis=0, return_index=True)[1]
    lower_org = lower_src[lo_sort]
    lower_parent = lo_parent[lo_sort]
    lower_slot = lo_slot[lo_sort]
    lower_id = lower_parent.astype(np.int64) * 32768 + lower_slot

    def lower_index(ijk):
        p = np.searchsorted(upper_keys, _root_key(ijk & up_mask)).astype(np.int64) * 32768 + _slot(ijk, 5, _LOWER_TOTAL)
        return np.searchsorted(lower_id, p)

    # Leaves in walk order too.
    leaf_parent = lower_index(leaf_o)
    leaf_slot = _slot(leaf_o, 4, _LEAF_TOTAL)
    leaf_order = np.lexsort((leaf_slot, leaf_parent))
    leaf_o, leaf_parent, leaf_slot = leaf_o[leaf_order], leaf_parent[leaf_order], leaf_slot[leaf_order]
    values = grid.leaf_values.reshape(-1, 512)[leaf_order]
    active = grid.leaf_active.reshape(-1, 512)[leaf_order]

    n_up, n_lo, n_leaf = len(upper_org), len(lower_org), len(leaf_o)
    root_tiles = n_up + len(t3_o)

    # Byte layout.
    off_grid, off_tree = 0, 672
    off_root = off_tree + 64
    off_tiles = off_root + lay["root"].itemsize
    off_upper = off_tiles + 32 * root_tiles
    off_lower = off_upper + n_up * lay["upper"].itemsize
    off_leaf = off_lower + n_lo * lay["lower"].itemsize
    size = off_leaf + n_leaf * lay["leaf"].itemsize
    buf = np.zeros(size, np.uint8)
    view = lambda name, off, n: np.ndarray((n,), lay[name], buf, off)  # noqa: E731

    # Leaves: values, masks, stats, bboxes.
    leaves = view("leaf", off_leaf, n_leaf)
    leaves["values"] = values
    leaves["value_mask"] = _mask_bytes(active)
    cnt = active.sum(1)
    v64 = values.astype(np.float64)
    lmin = np.where(active, v64, np.inf).min(1, initial=np.inf)
    lmax = np.where(active, v64, -np.inf).max(1, initial=-np.inf)
    lsum = np.where(active, v64, 0.0).sum(1)
    lsq = np.where(active, v64 * v64, 0.0).sum(1)
    a3 = active.reshape(-1, 8, 8, 8)
    loc_lo = np.zeros((n_leaf, 3), np.int64)
    loc_hi = np.zeros((n_leaf, 3), np.int64)
    for axis in range(3):
        line = a3.any(axis=tuple(d for d in (1, 2, 3) if d != axis + 1))
        loc_lo[:, axis] = np.argmax(line, axis=1)
        loc_hi[:, axis] = 7 - np.argmax(line[:, ::-1], axis=1)
    has = cnt > 0
    leaf_lo = np.where(has[:, None], leaf_o + loc_lo, leaf_o)
    leaf_hi = np.where(has[:, None], leaf_o + loc_hi, leaf_o)
    leaves["bbox_min"] = leaf_lo
    leaves["bbox_dif"] = (leaf_hi - leaf_lo).astype(np.uint8)
    leaves["flags"] = np.where(has, 2, 0)  # bit 1: has a bbox of active values
    with np.errstate(invalid="ignore", divide="ignore"):
        avg = np.where(has, lsum / np.maximum(cnt, 1), 0.0)
        std = np.sqrt(np.maximum(np.where(has, lsq / np.maximum(cnt, 1) - avg * avg, 0.0), 0.0))
    leaves["min"], leaves["max"] = np.where(has, lmin, 0.0), np.where(has, lmax, 0.0)
    leaves["avg"], leaves["std"] = avg, std

    # Lower nodes: leaves and level-1 tiles.
    lower_acc = _Acc(n_lo)
    lower_acc.add(leaf_parent, cnt, lsum, lsq, lmin, lmax, leaf_lo, leaf_hi)
    t1_parent = lower_index(t1_o)
    lower_acc.add_tiles(t1_parent[t1_a], t1_o[t1_a], t1_v[t1_a], 8)
    lowers = view("lower", off_lower, n_lo)
    _fill_internal(lowers, lower_acc, lower_org, 4096, bg, vdt,
                   child_parent=leaf_parent, child_slot=leaf_slot,
                   child_offsets=off_leaf + np.arange(n_leaf, dtype=np.int64) * lay["leaf"].itemsize,
                   node_offsets=off_lower + np.arange(n_lo, dtype=np.int64) * lay["lower"].itemsize,
                   tile_parent=t1_parent, tile_slot=_slot(t1_o, 4, _LEAF_TOTAL), tile_values=t1_v, tile_active=t1_a)

    # Upper nodes: lower nodes and level-2 tiles.
    upper_acc = _Acc(n_up)
    lmin2, lmax2, lavg, lstd = lower_acc.stats()
    lb_lo, lb_hi = lower_acc.bbox(lower_org)
    upper_acc.add(lower_parent, lower_acc.count, lower_acc.sum, lower_acc.sumsq, lower_acc.lo_v, lower_acc.hi_v,
                  lb_lo, lb_hi)
    t2_parent = np.searchsorted(upper_keys, _root_key(t2_o & up_mask))
    upper_acc.add_tiles(t2_parent[t2_a], t2_o[t2_a], t2_v[t2_a], 128)
    uppers = view("upper", off_upper, n_up)
    _fill_internal(uppers, upper_acc, upper_org, 32768, bg, vdt,
                   child_parent=lower_parent, child_slot=lower_slot,
                   child_offsets=off_lower + np.arange(n_lo, dtype=np.int64) * lay["lower"].itemsize,
                   node_offsets=off_upper + np.arange(n_up, dtype=np.int64) * lay["upper"].itemsize,
                   tile_parent=t2_parent, tile_slot=_slot(t2_o, 5, _LOWER_TOTAL), tile_values=t2_v, tile_active=t2_a)

    # Root: child tiles for upper nodes, value tiles for level-3 tiles, sorted by key.
    root_acc = _Acc(1)
    ub_lo, ub_hi = upper_acc.bbox(upper_org)
    root_acc.add(np.zeros(n_up, np.int64), upper_acc.count, upper_acc.sum, upper_acc.sumsq, upper_acc.lo_v,
                 upper_acc.hi_v, ub_lo, ub_hi)
    root_acc.add_tiles(np.zeros(int(t3_a.sum()), np.int64), t3_o[t3_a], t3_v[t3_a], 4096)
    tiles = view("tile", off_tiles, root_tiles)
    keys = np.concatenate([upper_keys, _root_key(t3_o)])
    child = np.concatenate([off_upper + np.arange(n_up, dtype=np.int64) * lay["upper"].itemsize - off_root,
                            np.zeros(len(t3_o), np.int64)])
    state = np.concatenate([np.zeros(n_up, np.uint32), t3_a.astype(np.uint32)])
    tval = np.concatenate([np.zeros(n_up), t3_v])
    order = np.argsort(keys, kind="stable")
    tiles["key"], tiles["child"], tiles["state"], tiles["value"] = keys[order], child[order], state[order], tval[order]
    root = view("root", off_root, 1)
    rmin, rmax, ravg, rstd = root_acc.stats()
    empty = not root_acc.active[0]
    root_lo = np.full(3, _INT_MAX) if empty else root_acc.lo[0]
    root_hi = np.full(3, _INT_MIN) if empty else root_acc.hi[0]
    root["bbox"] = np.stack([root_lo, root_hi])[None]
    root["table_size"] = root_tiles
    root["background"] = bg
    root["min"], root["max"], root["avg"], root["std"] = rmin, rmax, ravg, rstd

    # Tree header: offsets from the tree to the first node of each level.
    counts = (n_leaf, n_lo, n_up)
    starts = [off_leaf, off_lower, off_upper, off_root]
    for lev in (2, 1, 0):  # an empty level points where the next one up starts
        if counts[lev] == 0:
            starts[lev] = starts[lev + 1]
    voxel_count = int(grid.active_voxels)
    tile_count = (int(t1_a.sum()), int(t2_a.sum()), int(t3_a.sum()))
    buf[off_tree:off_tree + 64] = np.frombuffer(
        _TREE.pack(*(s - off_tree for s in starts), *counts, *tile_count, voxel_count), np.uint8)

    # Grid header: map, world bbox (NanoVDB maps the index box [min, max + 1]), voxel size.
    tr = grid.transform
    lin, inv = tr.linear, tr.inverse_matrix[:3, :3]
    t = tr.translation
    if empty:
        wlo, whi = np.full(3, _DBL_MAX), np.full(3, -_DBL_MAX)
    else:
        corners = np.array([[(root_hi[d] + 1) if (c >> d) & 1 else root_lo[d] for d in range(3)] for c in range(8)],
                           np.float64)
        w = tr.index_to_world(corners)
        wlo, whi = w.min(0), w.max(0)
    name = grid.name.encode("utf-8")
    major, minor, patch = NANOVDB_VERSION
    head = _GRID_HEAD.pack(MAGIC_NUMB, _CHECKSUM_DISABLED, _version_word(major, minor, patch), _GRID_FLAGS,
                           index, count, size, name)
    mp = _MAP.pack(*lin.ravel(), *inv.ravel(), *t, 1.0, *lin.ravel(), *inv.ravel(), *t, 1.0)
    gclass = _GRID_CLASS[grid.grid_class]
    gtype = _GRID_TYPE[grid.dtype]
    tail = _GRID_TAIL.pack(*wlo, *whi, *tr.voxel_sizes, gclass, gtype, size, 0, 0, 0, MAGIC_GRID)
    buf[0:672] = np.frombuffer(head + mp + tail, np.uint8)
    info = dict(voxel_count=voxel_count, node_count=(n_leaf, n_lo, n_up, 1), tile_count=tile_count,
                index_bbox=(root_lo.tolist(), root_hi.tolist()), world_bbox=(wlo.tolist(), whi.tolist()),
                voxel_size=tr.voxel_sizes.tolist(), grid_type=gtype, grid_class=gclass)
    return buf.tobytes(), info


def _words(values: np.ndarray) -> np.ndarray:
    """Table words (int64) holding float32 bits in the low half, or float64 bits."""
    if values.dtype.itemsize == 4:
        return values.view(np.uint32).astype(np.int64)
    return values.view(np.int64)


def _fill_internal(nodes, acc: _Acc, origins, slots: int, bg, vdt, *, child_parent, child_slot, child_offsets,
                   node_offsets, tile_parent, tile_slot, tile_values, tile_active) -> None:
    """Masks, table, stats and bbox of internal nodes (upper or lower)."""
    n = len(nodes)
    if n == 0:
        return
    bg_word = _words(np.array([bg], vdt))[0]
    table = np.full((n, slots), bg_word, np.int64)
    child_mask = np.zeros((n, slots), bool)
    value_mask = np.zeros((n, slots), bool)
    child_mask[child_parent, child_slot] = True
    table[child_parent, child_slot] = child_offsets - node_offsets[child_parent]
    tv = _words(np.asarray(tile_values, vdt))
    table[tile_parent, tile_slot] = tv
    value_mask[tile_parent, tile_slot] = np.asarray(tile_active, bool)
    nodes["table"] = table
    nodes["child_mask"] = _mask_bytes(child_mask)
    nodes["value_mask"] = _mask_bytes(value_mask)
    lo, hi = acc.bbox(origins)
    nodes["bbox"] = np.stack([lo, hi], 1)
    nodes["flags"] = np.where(acc.active, 2, 0)  # bit 1: has active values
    mn, mx, avg, std = acc.stats()
    nodes["min"], nodes["max"], nodes["avg"], nodes["std"] = mn, mx, avg, std


# -- layer 3: the file ---------------------------------------------------------------
def _compress(data: bytes, codec: Codec) -> bytes:
    if codec is Codec.NONE:
        return data
    if codec is Codec.ZIP:
        z = zlib.compress(data)
        return struct.pack("<Q", len(z)) + z
    from distmap.formats import _blosc

    out = []
    for start in range(0, len(data), _BLOSC_CHUNK):
        c = _blosc.compress(data[start:start + _BLOSC_CHUNK], typesize=4, clevel=9, cname="lz4")
        out.append(struct.pack("<Q", len(c)) + c)
    return b"".join(out)


def write(path, grids, *, compression: Codec | str = Codec.NONE) -> None:
    """Write grids to a NanoVDB ``.nvdb`` file (atomically), one segment.

    Parameters
    ----------
    path : path-like
    grids : Grid, GridSet or iterable of Grid
        float32 or float64 grids; level sets are written with class ``LevelSet``
        (Houdini, Blender and NanoVDB renderers treat them as SDFs), fog volumes as
        ``FogVolume``.
    compression : Codec or str
        ``none`` (default, what GPU loaders map directly), ``zip`` or ``blosc``.

    Raises
    ------
    InvalidInputError
        If ``compression`` is unknown, there are no grids, or a name is too long.
    UnsupportedFormatError
        If a grid is neither float32 nor float64.
    """
    codec = coerce_choice(Codec, compression, "compression")
    gs = as_gridset(grids)
    if len(gs) == 0:
        raise InvalidInputError("a NanoVDB file needs at least one grid")
    if len(gs) > 0xFFFF:
        raise InvalidInputError(f"a NanoVDB segment holds at most 65535 grids, got {len(gs)}")
    for g in gs.grids:  # check every grid before encoding any
        _check(g)
    major, minor, patch = NANOVDB_VERSION
    version = _version_word(major, minor, patch)
    metas, payloads = [], []
    for n, g in enumerate(gs.grids):
        data, info = encode_grid(g, index=n, count=len(gs))
        payload = _compress(data, codec)
        name = g.name.encode("utf-8")
        (ilo, ihi), (wlo, whi) = info["index_bbox"], info["world_bbox"]
        metas.append(_FILE_META.pack(
            len(data), len(payload), _string_hash(g.name), info["voxel_count"], info["grid_type"],
            info["grid_class"], *wlo, *whi, *ilo, *ihi, *info["voxel_size"], len(name) + 1, *info["node_count"],
            *info["tile_count"], _CODEC_ID[codec], 0, version) + name + b"\0")
        payloads.append(payload)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(_FILE_HEADER.pack(MAGIC_NUMB, version, len(gs), _CODEC_ID[codec]))
        for m in metas:
            fh.write(m)
        for p in payloads:
            fh.write(p)


# -- reader (for round trips and tests) ----------------------------------------------
def _decompress(data: memoryview, pos: int, size: int, disk: int, codec: Codec, p: Path) -> bytes:
    # The header's size against the memory limit first; then no codec may produce
    # more than it (a corrupt count or stream is refused, not allocated).
    check_payload(p, size, available=None, what="NanoVDB grid buffer")
    if codec is Codec.NONE:
        out = bytes(data[pos:pos + size])
    elif codec is Codec.ZIP:
        (n,) = struct.unpack_from("<Q", data, pos)
        out = bounded_decompress(data[pos + 8:pos + 8 + n], codec="zlib", max_bytes=size, path=p,
                                 what="NanoVDB grid buffer")
    else:
        from distmap.formats import _blosc

        ext = _blosc.codec()
        parts, q, total = [], pos, 0
        while q < pos + disk:
            (n,) = struct.unpack_from("<Q", data, q)
            frame = bytes(data[q + 8:q + 8 + n])
            if len(frame) < 16:
                raise FormatError(f"{p}: corrupt NanoVDB file: blosc chunk at byte {q} is truncated")
            nbytes, cbytes = struct.unpack_from("<II", frame, 4)[0], struct.unpack_from("<I", frame, 12)[0]
            if cbytes != len(frame) or total + nbytes > size:
                raise FormatError(f"{p}: corrupt NanoVDB file: blosc chunk at byte {q} says {nbytes} bytes in "
                                  f"{cbytes}, expected at most {size - total} in {len(frame)}")
            try:
                parts.append(ext.decompress(frame, False))
            except (RuntimeError, ValueError, TypeError, ext.error) as exc:
                raise FormatError(f"{p}: corrupt NanoVDB file: blosc chunk at byte {q} does not decompress "
                                  f"({exc})") from exc
            total += len(parts[-1])
            q += 8 + n
        out = b"".join(parts)
    if len(out) != size:
        raise FormatError(f"{p}: grid buffer is {len(out)} bytes, header says {size}")
    return out


def read(path) -> GridSet:
    """Read a ``.nvdb`` file of float or double grids in the layout this module writes.

    Raises
    ------
    FormatError
        If the file is not NanoVDB, is truncated, or has another major version.
    UnsupportedFormatError
        If a grid has a value type other than float or double.
    """
    p = Path(path)
    check_input_file(p)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise FormatError(f"{p}: cannot read ({exc.strerror})") from exc
    data = memoryview(raw)
    try:
        magic, version, count, codec_id = _FILE_HEADER.unpack_from(data, 0)
        if magic & 0x00FFFFFFFFFFFFFF != MAGIC_NUMB & 0x00FFFFFFFFFFFFFF:
            raise FormatError(f"{p}: not a NanoVDB file (magic {magic:#x})")
        if version >> 21 != NANOVDB_VERSION[0]:
            raise FormatError(f"{p}: NanoVDB major version {version >> 21} is not supported (this reads 32)")
        codec = _CODEC_FROM.get(codec_id)
        if codec is None:
            raise FormatError(f"{p}: unknown codec {codec_id}")
        pos = _FILE_HEADER.size
        metas = []
        for _ in range(count):
            m = _FILE_META.unpack_from(data, pos)
            name_size = m[21]
            name = bytes(data[pos + 176:pos + 176 + name_size]).rstrip(b"\0").decode("utf-8")
            metas.append((m[0], m[1], name))
            pos += 176 + name_size
        grids = []
        for size, disk, _name in metas:
            if pos + disk > len(data):
                raise FormatError(f"{p}: truncated NanoVDB file")
            grids.append(_decode_grid(_decompress(data, pos, size, disk, codec, p), p))
            pos += disk
    except struct.error as exc:
        raise FormatError(f"{p}: truncated NanoVDB file ({exc})") from exc
    except UnicodeDecodeError as exc:
        raise FormatError(f"{p}: corrupt NanoVDB file: a grid name is not UTF-8 ({exc.reason} at byte {exc.start})") \
            from exc
    return GridSet(grids)


def _decode_grid(buf: bytes, p: Path) -> Grid:
    head = _GRID_HEAD.unpack_from(buf, 0)
    name = head[7].split(b"\0", 1)[0].decode("utf-8")
    mp = _MAP.unpack_from(buf, 296)
    tail = _GRID_TAIL.unpack_from(buf, 560)
    gclass, gtype = tail[9], tail[10]
    value = {1: np.float32, 2: np.float64}.get(gtype)
    if value is None:
        raise UnsupportedFormatError(f"{p}: grid {name!r} has NanoVDB type {gtype}; this reads float and double")
    lay = _layout(value)
    off_tree = 672
    offs = _TREE.unpack_from(buf, off_tree)
    n_leaf, n_lo, n_up = offs[4], offs[5], offs[6]
    arr = np.frombuffer(buf, np.uint8)
    view = lambda name, off, n: np.ndarray((n,), lay[name], arr, off)  # noqa: E731
    off_root = off_tree + offs[3]
    root = view("root", off_root, 1)[0]
    tiles = view("tile", off_root + lay["root"].itemsize, int(root["table_size"]))
    leaves = view("leaf", off_tree + offs[0], n_leaf)
    lowers = view("lower", off_tree + offs[1], n_lo)
    uppers = view("upper", off_tree + offs[2], n_up)
    bg = float(root["background"])

    def slot_values(nodes, slots):
        t = np.ascontiguousarray(nodes["table"].reshape(len(nodes), slots))
        return t.view(value) if np.dtype(value).itemsize == 8 else (t & 0xFFFFFFFF).astype(np.uint32).view(value)

    t_o, t_l, t_v, t_a = [], [], [], []
    for nodes, slots, log2, child_total, level in ((lowers, 4096, 4, 3, 1), (uppers, 32768, 5, 7, 2)):
        if not len(nodes):
            continue
        cm = np.unpackbits(nodes["child_mask"], axis=1, bitorder="little").astype(bool)
        vm = np.unpackbits(nodes["value_mask"], axis=1, bitorder="little").astype(bool)
        vals = slot_values(nodes, slots)
        origin = nodes["bbox"][:, 0, :].astype(np.int64) & ~np.int64((1 << (log2 + child_total)) - 1)
        # A slot is a tile when it is active or holds something other than the background.
        tile = ~cm & (vm | (vals != value(bg)))
        ni, si = np.nonzero(tile)
        local = np.stack([si >> (2 * log2), (si >> log2) & ((1 << log2) - 1), si & ((1 << log2) - 1)], 1)
        t_o.append(origin[ni] + (local << child_total))
        t_l.append(np.full(len(ni), level, np.uint8))
        t_v.append(vals[ni, si].astype(np.float64))
        t_a.append(vm[ni, si])
    value_tiles = tiles[tiles["child"] == 0]
    if len(value_tiles):
        k = value_tiles["key"].astype(np.int64)
        mask21 = (1 << 21) - 1
        o = np.stack([(k >> 42) & mask21, (k >> 21) & mask21, k & mask21], 1) << 12
        o = np.where(o >= (1 << 31), o - (1 << 32), o)
        t_o.append(o)
        t_l.append(np.full(len(o), 3, np.uint8))
        t_v.append(value_tiles["value"].astype(np.float64))
        t_a.append(value_tiles["state"] != 0)
    leaf_origin = leaves["bbox_min"].astype(np.int64) & ~np.int64(7)
    leaf_active = np.unpackbits(leaves["value_mask"], axis=1, bitorder="little").astype(bool)
    m = np.eye(4)
    m[:3, :3] = np.array(mp[22:31]).reshape(3, 3)
    m[:3, 3] = mp[40:43]
    cat = lambda parts, shape, dt: np.concatenate(parts) if parts else np.zeros(shape, dt)  # noqa: E731
    check_finite_values(p, name, leaves["values"], *t_v, bg)
    return Grid(
        leaf_origin, leaves["values"].reshape(-1, 8, 8, 8).copy(), leaf_active.reshape(-1, 8, 8, 8),
        transform=Transform(m), background=bg, grid_class=_CLASS_FROM.get(gclass, GridClass.UNKNOWN), name=name,
        tile_origins=cat(t_o, (0, 3), np.int64), tile_levels=cat(t_l, (0,), np.uint8),
        tile_values=cat(t_v, (0,), np.float64), tile_active=cat(t_a, (0,), bool),
    )
