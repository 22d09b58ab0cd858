"""OpenVDB ``.vdb`` files, read and written in our own code (NumPy, zlib, blosc).

``read(path)`` gives every float and double grid of a file written by OpenVDB
(file formats 222 to 224: OpenVDB 2.0 to 12, Houdini, Blender; and 225, OpenVDB 13,
whose change concerns only half-valued grid types); ``write(path, grids)`` writes
format 224, as OpenVDB 10 and 11 do, which OpenVDB, Houdini and Blender open. The
layers, bottom up:

* :mod:`~distmap.formats._vdb_stream`: bounds-checked little-endian reading;
* :mod:`~distmap.formats._vdb_meta`: file header, metadata, transforms, descriptors;
* :mod:`~distmap.formats._vdb_values`: node value buffers (active-mask compression,
  half floats, zip and blosc), a port of OpenVDB's ``io/Compression.h``;
* :mod:`~distmap.formats._vdb_tree`: the 5-4-3 tree <-> a Grid's leaves and tiles;
* this module: grids and files.

The tree is OpenVDB's (Museth, "VDB: High-resolution sparse volumes with dynamic
topology", ACM Transactions on Graphics 32(3), 2013): a root table of 4096^3 nodes,
32^3 and 16^3 internal nodes, 8^3 leaves, which is exactly distmap's
:class:`~distmap.formats.grid.Grid` flattened (tiles at levels 1, 2, 3).

What is kept
------------
Leaf values and active masks bit for bit (float32 and float64; half floats are
lossy by design), inactive values (a level set's ``-background`` inside), tiles at
all three levels, the transform (exact doubles), name, class and metadata. Slots
that are inactive and equal to the background are empty space in both models, so
an explicit inactive background tile of a Grid reads back as no tile.

Choices
-------
* Grids distmap cannot hold (points, vectors, integers, booleans, masks, OpenVDB
  13's ``Tree_half_5_4_3``) are skipped and logged; :func:`read` raises :class:`UnsupportedFormatError` only when
  no float grid is left, or when ``names`` asks for one of them.
* ``compression="zip"`` zips level sets and fog volumes too (OpenVDB's writer
  silently drops zip for those classes; its reader reads them either way).
* Grids of a write that share their leaf arrays (``grid.replace(name=...,
  transform=...)``) are written once and referenced as OpenVDB instances.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import StrEnum
from pathlib import Path

import numpy as np

import distmap
from distmap._log import get_logger
from distmap.choices import coerce_choice
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats import _vdb_meta as M
from distmap.formats._safe_io import check_input_file
from distmap.formats._vdb_stream import I32, U32, ByteReader
from distmap.formats._vdb_tree import TreeArrays, TreeStats, decode_tree, encode_tree
from distmap.formats._vdb_values import ValueCodec
from distmap.formats.atomic import atomic_path
from distmap.formats.grid import Grid, GridClass, GridSet, as_gridset

__all__ = ["Compression", "read", "write", "CREATOR"]

logger = get_logger(__name__)

#: Value of the ``creator`` metadata in files we write.
CREATOR = f"distmap {distmap.__version__}"


class Compression(StrEnum):
    """How leaf and internal-node value buffers are compressed."""

    BLOSC = "blosc"  #: blosc frames of lz4, level 9, byte shuffle: OpenVDB's default, fast
    ZIP = "zip"  #: zlib deflate level 6: smaller and slower
    NONE = "none"  #: raw values


_CODEC_FLAGS = {Compression.BLOSC: M.COMPRESS_BLOSC, Compression.ZIP: M.COMPRESS_ZIP, Compression.NONE: 0}
_TREE_TYPES = {"Tree_float_5_4_3": np.dtype("<f4"), "Tree_double_5_4_3": np.dtype("<f8")}
_CLASS_TO_VDB = {GridClass.LEVEL_SET: "level set", GridClass.FOG_VOLUME: "fog volume", GridClass.UNKNOWN: "unknown"}
_VDB_TO_CLASS = {v: k for k, v in _CLASS_TO_VDB.items()}
#: Grid metadata that the codec owns: written from the Grid's fields and the write,
#: and not copied into Grid.metadata on read.
RESERVED_GRID_METADATA = frozenset({
    "name", "class", "creator", "is_saved_as_half_float", "file_bbox_min", "file_bbox_max",
    "file_mem_bytes", "file_voxel_count", "file_compression", "file_delayed_load",
})


# -- writing --------------------------------------------------------------------------
def _same_tree(a: Grid, b: Grid) -> bool:
    """True when ``b`` can be written as an OpenVDB instance of ``a`` (shared leaves)."""
    return (
        a.leaf_values is b.leaf_values
        and a.background == b.background
        and np.array_equal(a.leaf_origins, b.leaf_origins)
        and np.array_equal(a.leaf_active, b.leaf_active)
        and np.array_equal(a.tile_origins, b.tile_origins)
        and np.array_equal(a.tile_levels, b.tile_levels)
        and np.array_equal(a.tile_values, b.tile_values)
        and np.array_equal(a.tile_active, b.tile_active)
    )


def _mem_bytes(dtype: np.dtype, stats: TreeStats) -> int:
    """An estimate of OpenVDB's in-memory tree size (the ``file_mem_bytes`` statistic)."""
    slot = max(8, dtype.itemsize)  # NodeUnion of a child pointer and a value
    return int(
        stats.leaves * (512 * dtype.itemsize + 96)
        + stats.lowers * (4096 * slot + 2 * 512 + 16)
        + stats.uppers * (32768 * slot + 2 * 4096 + 16)
        + 128 + 64 * (stats.uppers + stats.root_tiles)
    )


def _grid_metadata(grid: Grid, *, half: bool, flags: int, stats: TreeStats | None) -> dict:
    meta = {k: v for k, v in grid.metadata.items() if k not in RESERVED_GRID_METADATA}
    meta["name"] = grid.name
    meta["class"] = _CLASS_TO_VDB[grid.grid_class]
    meta["creator"] = CREATOR
    meta["is_saved_as_half_float"] = bool(half)
    meta["file_compression"] = M.compression_to_string(flags)
    meta["file_voxel_count"] = int(grid.active_voxels)
    bbox = grid.bbox_index
    if bbox is not None:
        meta["file_bbox_min"] = tuple(int(x) for x in bbox[0])
        meta["file_bbox_max"] = tuple(int(x) for x in bbox[1])
    if stats is not None:
        meta["file_mem_bytes"] = _mem_bytes(grid.dtype, stats)
    return meta


def _check_flag(value, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidInputError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def write(path, grids, *, compression: Compression | str = Compression.BLOSC, half: bool = False,
          active_mask: bool = True) -> None:
    """Write grids to an OpenVDB ``.vdb`` file (format 224), atomically.

    Parameters
    ----------
    path : path-like
        Output file; written to a temporary file beside it and renamed, so a failed
        write leaves nothing behind.
    grids : Grid, GridSet or iterable of Grid
        Names must be unique. float32 grids become ``Tree_float_5_4_3``, float64
        grids ``Tree_double_5_4_3``. A GridSet's metadata becomes file metadata.
    compression : Compression or {"blosc", "zip", "none"}
        Codec for value buffers. Blosc (lz4) is OpenVDB's default and fastest; zip
        gives smaller files at several times the cost.
    half : bool
        Store values as IEEE half floats (``_HalfFloat`` grids): half the size,
        relative rounding error <= 2**-11 (so a level set's error is below
        2**-11 * half_width voxels, 1.5e-3 voxels for a 3-voxel band, and below 1e-3
        voxels where the band's values lie below the next power of two, as for a
        voxel size of 0.01). Values beyond +-65504 become infinite.
    active_mask : bool
        OpenVDB's active-mask compression: store only active values plus, per
        node, what reconstructs the inactive ones (lossless).

    Raises
    ------
    InvalidInputError
        Bad ``grids``, ``compression``, ``half`` or ``active_mask``, or metadata of
        a type OpenVDB cannot hold.
    OSError
        If the file cannot be written.

    Notes
    -----
    Format: OpenVDB's ``io/Archive.cc`` and ``tree/*.h`` (see the layer modules).
    Metadata written per grid: ``name``, ``class`` ("level set", "fog volume",
    "unknown"), ``creator`` ("distmap <version>"), ``is_saved_as_half_float``,
    ``file_bbox_min``/``file_bbox_max`` (vec3i, active voxels), ``file_voxel_count``,
    ``file_mem_bytes`` (int64), ``file_compression``, plus ``grid.metadata``
    (str, bool, int -> int64, float -> double, 3-vectors -> vec3i/vec3d).
    """
    gs = as_gridset(grids)
    comp = coerce_choice(Compression, compression, "compression")
    half = _check_flag(half, "half")
    active_mask = _check_flag(active_mask, "active_mask")
    flags = _CODEC_FLAGS[comp] | (M.COMPRESS_ACTIVE_MASK if active_mask else 0)
    file_meta = {k: v for k, v in gs.metadata.items() if k != "creator"}
    file_meta["creator"] = CREATOR
    # Encode file metadata and grid metadata first: a bad metadata value is the
    # caller's error and must surface before any tree is built.
    file_meta_b = M.encode_metadata(file_meta)
    for g in gs.grids:
        M.encode_metadata(_grid_metadata(g, half=half, flags=flags, stats=None))

    header = M.encode_header(has_grid_offsets=True) + file_meta_b + I32.pack(len(gs))
    pos = len(header)
    out: list = [header]
    written: list[tuple[Grid, str]] = []
    for g in gs.grids:
        unique = g.name if g.name else g.name + M.NAME_SEP + "0"
        type_name = "Tree_double_5_4_3" if g.dtype == np.float64 else "Tree_float_5_4_3"
        parent = next((u for w, u in written if w.dtype == g.dtype and _same_tree(w, g)), "")
        head = [U32.pack(flags)]
        if parent:
            body, buffers, stats = [], [], None
        else:
            codec = ValueCodec(g.dtype, half, flags, g.background)
            body, buffers, stats = encode_tree(g, codec)
        meta = _grid_metadata(g, half=half, flags=flags, stats=stats)
        head += [M.encode_metadata(meta), M.encode_transform(g.transform)]
        grid_pos = pos + M.descriptor_size(unique, type_name, half, parent)
        head_len = sum(len(p) for p in head) + sum(len(p) for p in body)
        buf_len = sum(len(p) for p in buffers)
        block_pos = 0 if parent else grid_pos + head_len
        end_pos = grid_pos + head_len + buf_len
        out.append(M.encode_descriptor(unique, type_name, half, parent, grid_pos, block_pos, end_pos))
        out += head
        out += body
        out += buffers
        pos = end_pos
        written.append((g, unique))
        logger.debug("%s: grid %r: %d leaves, %d bytes%s", path, g.name, g.leaf_count,
                     end_pos - grid_pos, f" (instance of {parent!r})" if parent else "")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.writelines(out)


# -- reading --------------------------------------------------------------------------
def _names_arg(names) -> list[str] | None:
    if names is None:
        return None
    if isinstance(names, str):
        return [names]
    try:
        out = list(names)
    except TypeError as exc:
        raise InvalidInputError(f"names must be a str or an iterable of str, got {type(names).__name__}") from exc
    bad = [n for n in out if not isinstance(n, str)]
    if bad:
        raise InvalidInputError(f"names must be str, got {bad[0]!r}")
    return out


def _grid_class(meta: dict) -> GridClass:
    text = meta.get("class", "unknown")
    cls = _VDB_TO_CLASS.get(text)
    if cls is None:
        logger.info("grid class %r read as unknown", text)
        return GridClass.UNKNOWN
    return cls


def _read_grid(r: ByteReader, gd: M.GridDescriptor, name: str, parent_tree: TreeArrays | None):
    """Read one grid at the reader's position: (metadata, transform, tree)."""
    what = f"grid {name!r}"
    flags = r.u32(f"compression flags of {what}")
    if flags & ~(M.COMPRESS_ZIP | M.COMPRESS_ACTIVE_MASK | M.COMPRESS_BLOSC):
        raise r.error(f"corrupt file: {what} has unknown compression flags 0x{flags:x}", at=r.pos - 4)
    meta = M.read_metadata(r, f"metadata of {what}")
    transform = M.read_transform(r, f"transform of {what}")
    m = np.asarray(transform.matrix, dtype=np.float64)
    # Entries past 1e30 (or not finite) overflow distances and bounds downstream.
    if not np.all(np.isfinite(m)) or np.abs(m).max() > 1e30 or np.any(np.abs(m[:3, :3]).sum(axis=0) < 1e-30):
        raise r.error(f"corrupt file: the transform of {what} is not a usable affine map "
                      f"(voxel size or offset not finite, zero or over 1e30)")
    if gd.instance_parent:
        return meta, transform, parent_tree
    dtype = _TREE_TYPES[gd.type_name]
    tree = decode_tree(r, lambda bg: ValueCodec(dtype, gd.half, flags, bg), what)
    if gd.end_pos and r.pos != gd.end_pos:
        raise r.error(f"corrupt file: {what} ends at byte {r.pos}, its descriptor says {gd.end_pos}")
    return meta, transform, tree


#: Relative slack of the level-set range check: half floats round to 2**-11.
_RANGE_SLACK = 1e-3


def _check_values(source: str, name: str, meta: dict, tree: TreeArrays) -> tuple[np.ndarray, np.ndarray]:
    """Range-check what the format cannot checksum: every value finite, and a level
    set's values at most +background (OpenVDB's exterior band ends there) and, where
    the metadata states the interior band (distmap's files), at least -background
    scaled by interior/exterior width; so a flipped payload byte that gives a wild
    value is refused instead of read. A level set from elsewhere may have a wider
    interior band (OpenVDB's meshToVolume), so its negative side is not bounded.

    Inactive voxels are not part of the band: OpenVDB leaves whatever its operations
    left there (``-union`` writes values like 1e24), so a level set's inactive values
    beyond the band are read as the background with their sign, as OpenVDB treats
    them, instead of refusing the file; a non-finite value is refused wherever it is.

    Returns
    -------
    leaf_values, tile_values : ndarray
        The tree's arrays, copied and clamped only where an inactive value needed it.
    """
    bg = float(tree.background)
    if not np.isfinite(bg):
        raise FormatError(f"{source}: corrupt file: grid {name!r} has a non-finite background {bg}")
    level_set = _grid_class(meta) is GridClass.LEVEL_SET
    limit = abs(bg) * (1 + _RANGE_SLACK) + np.finfo(np.float32).tiny
    ew, iw = meta.get("exterior_band_width"), meta.get("interior_band_width")
    filled = meta.get("fill_interior") is True or meta.get("distmap_interior") == "fill"
    if filled or not all(isinstance(w, (int, float)) and w > 0 for w in (ew, iw)):
        low = -np.inf
    else:
        low = -limit * float(iw) / float(ew)
    out = []
    for what, values, active, origins in (("leaf", tree.leaf_values, tree.leaf_active, tree.leaf_origins),
                                          ("tile", tree.tile_values, tree.tile_active, tree.tile_origins)):
        v = np.asarray(values).reshape(len(origins), -1) if len(origins) else np.zeros((0, 1))
        if v.size:
            # The common case in two reductions and no temporaries: every value finite
            # (min and max are NaN if any value is, +-inf if any is infinite) and, for a
            # level set, inside the band (the same comparisons as below, on the extremes).
            lo_v, hi_v = v.min(), v.max()
            if np.isfinite(lo_v) and np.isfinite(hi_v) and not (level_set and (hi_v > limit or lo_v < low)):
                out.append(values)
                continue
        bad = ~np.isfinite(v)
        kind = "a non-finite value"
        outside = None
        if level_set and not bad.any():
            outside = (v > limit) | (v < low)
            act = np.asarray(active, dtype=bool).reshape(v.shape) if len(origins) else np.zeros(v.shape, bool)
            bad = outside & act
            kind = f"a value outside the level set's band [{low:g}, {bg:g}]"
        if bad.any():
            k = int(np.flatnonzero(bad.any(axis=1))[0])
            val = v[k][bad[k]][0]
            raise FormatError(f"{source}: corrupt file: grid {name!r}: {what} at {tuple(int(c) for c in origins[k])} "
                              f"holds {kind} ({val:g})")
        if outside is not None and outside.any():
            v = v.copy()
            v[outside] = np.copysign(abs(bg), v[outside])
            values = v.reshape(np.shape(values))
        out.append(values)
    return out[0], out[1]


def _make_grid(source: str, name: str, meta: dict, transform, tree: TreeArrays) -> Grid:
    leaf_values, tile_values = _check_values(source, name, meta, tree)
    n = tree.leaf_origins.shape[0]
    extra = {k: v for k, v in meta.items() if k not in RESERVED_GRID_METADATA}
    try:
        return Grid(
            tree.leaf_origins, leaf_values.reshape(n, 8, 8, 8), tree.leaf_active.reshape(n, 8, 8, 8),
            transform=transform, background=tree.background, grid_class=_grid_class(meta), name=name,
            tile_origins=tree.tile_origins, tile_levels=tree.tile_levels, tile_values=tile_values,
            tile_active=tree.tile_active, metadata=extra,
        )
    except InvalidInputError as exc:
        raise FormatError(f"{source}: corrupt file: grid {name!r} is not a valid tree: {exc}") from exc


def read(path, *, names: str | Iterable[str] | None = None) -> GridSet:
    """Read the float and double grids of an OpenVDB ``.vdb`` file.

    Parameters
    ----------
    path : path-like
    names : str or iterable of str, optional
        Read only these grids (by name; a duplicated name's later copies are
        ``name[1]``, ``name[2]``, as OpenVDB prints them). Default: every float
        and double grid.

    Returns
    -------
    GridSet
        Grids in file order, with the file metadata (``creator`` included) as
        ``metadata``. Values are float32 for ``Tree_float_5_4_3`` grids (also when
        stored as half floats) and float64 for ``Tree_double_5_4_3``.

    Raises
    ------
    InvalidInputError
        ``path`` does not exist, or ``names`` names a grid the file does not have.
    FormatError
        Not a VDB file, or truncated or corrupt; the message names the file, the
        byte offset and what was being read.
    UnsupportedFormatError
        File format older than 222, a frustum transform, or no float grid left
        after skipping unsupported ones (points, vectors, ...), or ``names`` asks
        for an unsupported grid.
    """
    p = Path(path)
    wanted = _names_arg(names)
    check_input_file(p)
    source = str(p)
    r = ByteReader(p.read_bytes(), source=source)
    header = M.read_header(r)
    file_meta = M.read_metadata(r, "file metadata")
    count = r.i32("grid count")
    if count < 0 or count > r.remaining // 16:
        raise r.error(f"truncated or corrupt file: grid count {count}", at=r.pos - 4)

    # Descriptors first (with offsets each grid can be found, and skipped, directly).
    entries: list[tuple[M.GridDescriptor, int]] = []
    for i in range(count):
        gd = M.read_descriptor(r, i)
        if header.has_grid_offsets:
            if not (r.pos <= gd.grid_pos <= gd.end_pos <= r.size):
                raise r.error(f"truncated or corrupt file: grid descriptor {i} ({gd.display_name!r}) has "
                              f"positions {gd.grid_pos}..{gd.end_pos} outside the file ({r.size} bytes)")
            entries.append((gd, gd.grid_pos))
            r.seek(gd.end_pos, f"end of grid {gd.display_name!r}")
        else:
            entries.append((gd, r.pos))
            if gd.type_name not in _TREE_TYPES and not gd.instance_parent:
                raise UnsupportedFormatError(
                    f"{source}: grid {gd.display_name!r} has type {gd.type_name!r} and this file has no "
                    "grid offsets, so the grids after it cannot be found"
                )
            _read_grid(r, gd, gd.display_name, None)  # to find the next descriptor

    counts: dict[str, int] = {}
    labels = []
    for gd, _ in entries:
        base = gd.grid_name
        labels.append(base if base not in counts else gd.display_name)
        counts[base] = counts.get(base, 0) + 1
    by_unique = {gd.unique_name: i for i, (gd, _) in enumerate(entries)}

    def supported(i: int) -> bool:
        gd = entries[i][0]
        if gd.instance_parent:
            # OpenVDB instances point at a grid written with its tree, never at an instance.
            j = by_unique.get(gd.instance_parent)
            if j is None or entries[j][0].instance_parent:
                return False
            gd = entries[j][0]
        return gd.type_name in _TREE_TYPES

    if wanted is None:
        chosen = [i for i in range(len(entries)) if supported(i)]
        skipped = [i for i in range(len(entries)) if not supported(i)]
        for i in skipped:
            logger.warning("%s: skipping grid %r of unsupported type %r", source, labels[i], entries[i][0].type_name)
        if skipped and not chosen:
            found = ", ".join(f"{labels[i]!r} ({entries[i][0].type_name})" for i in skipped)
            raise UnsupportedFormatError(
                f"{source}: no float or double grid to read; the file holds {found} "
                "(distmap reads Tree_float_5_4_3 and Tree_double_5_4_3 grids)"
            )
    else:
        index = {lab: i for i, lab in enumerate(labels)}
        missing = [n for n in wanted if n not in index]
        if missing:
            raise InvalidInputError(f"{source}: no grid named {missing[0]!r}; the file has {labels}")
        chosen = []
        for n in wanted:
            i = index[n]
            if not supported(i):
                raise UnsupportedFormatError(
                    f"{source}: grid {n!r} has type {entries[i][0].type_name!r}, which distmap does not read "
                    "(it reads Tree_float_5_4_3 and Tree_double_5_4_3 grids)"
                )
            if i not in chosen:
                chosen.append(i)

    trees: dict[int, TreeArrays] = {}

    def tree_of(i: int) -> tuple[dict, object, TreeArrays]:
        gd, at = entries[i]
        parent = None
        if gd.instance_parent:
            j = by_unique[gd.instance_parent]
            if j not in trees:
                tree_of(j)
            parent = trees[j]
        r.seek(at, f"grid {labels[i]!r}")
        meta, transform, tree = _read_grid(r, gd, labels[i], parent)
        trees[i] = tree
        return meta, transform, tree

    grids = []
    for i in chosen:
        meta, transform, tree = tree_of(i)
        grids.append(_make_grid(source, labels[i], meta, transform, tree))
    return GridSet(grids, metadata=file_meta)

