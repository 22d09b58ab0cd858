"""The ``.vdb`` file header, metadata maps, transforms and grid descriptors.

These are the parts of an OpenVDB file around the tree, as OpenVDB's
``io/Archive.cc`` (``readHeader``/``writeHeader``), ``MetaMap.cc``
(``readMeta``/``writeMeta``), ``io/GridDescriptor.cc`` and ``math/Maps.h``
(``read``/``write`` of each map) lay them out (OpenVDB file format version 224;
Museth, "VDB: High-resolution sparse volumes with dynamic topology", ACM TOG 32(3),
2013, describes the tree). All numbers are little-endian.

File layout::

    int64   magic 0x56444220 ("VDB ")
    uint32  file format version (222 to 225 read; 224 written)
    uint32  library major, uint32 library minor
    uint8   has grid offsets (1: each descriptor carries seek positions)
    char[36] UUID text
    MetaMap file metadata
    int32   grid count
    per grid: descriptor (unique name, type name [+ "_HalfFloat"], instance parent,
              int64 grid/block/end positions), then at the grid position: uint32
              compression flags, MetaMap grid metadata, transform, topology, buffers

A MetaMap is ``uint32 count`` then, per entry, ``string name, string type name,
uint32 byte size, payload``; the size prefix lets readers skip types they do not
know. Strings are ``uint32 length`` plus bytes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from distmap._log import get_logger
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._vdb_stream import I64, U32, ByteReader, pack_string
from distmap.formats.transform import Transform

__all__ = [
    "MAGIC",
    "FILE_VERSION",
    "MIN_FILE_VERSION",
    "MAX_KNOWN_FILE_VERSION",
    "LIBRARY_VERSION",
    "COMPRESS_NONE",
    "COMPRESS_ZIP",
    "COMPRESS_ACTIVE_MASK",
    "COMPRESS_BLOSC",
    "compression_to_string",
    "FileHeader",
    "read_header",
    "encode_header",
    "read_metadata",
    "encode_metadata",
    "read_transform",
    "encode_transform",
    "GridDescriptor",
    "read_descriptor",
    "encode_descriptor",
    "descriptor_size",
    "HALF_SUFFIX",
    "NAME_SEP",
]

logger = get_logger(__name__)

MAGIC = 0x56444220
#: The format version written (OpenVDB 6 to 12 write 224).
FILE_VERSION = 224
#: Newest version known: 225 (OpenVDB 13, ``OPENVDB_FILE_VERSION_HALF_GRID``) only
#: adds half-valued grid types, so its float and double grids read as 224's.
MAX_KNOWN_FILE_VERSION = 225
#: Oldest version read: 222 introduced per-grid compression flags and per-node
#: mask compression, the layout every OpenVDB since 2.0 writes.
MIN_FILE_VERSION = 222
#: Library version recorded in files we write (readers use it for nothing that
#: concerns float grids).
LIBRARY_VERSION = (10, 0)

# io/Compression.h
COMPRESS_NONE = 0
COMPRESS_ZIP = 0x1
COMPRESS_ACTIVE_MASK = 0x2
COMPRESS_BLOSC = 0x4

HALF_SUFFIX = "_HalfFloat"
NAME_SEP = "\x1e"  # ASCII record separator between a grid name and its duplicate index


def compression_to_string(flags: int) -> str:
    """OpenVDB's ``compressionToString`` (the ``file_compression`` metadata text)."""
    if flags == COMPRESS_NONE:
        return "none"
    parts = []
    if flags & COMPRESS_ZIP:
        parts.append("zip")
    if flags & COMPRESS_BLOSC:
        parts.append("blosc")
    if flags & COMPRESS_ACTIVE_MASK:
        parts.append("active values")
    return " + ".join(parts)


# -- header -----------------------------------------------------------------------
@dataclass(frozen=True)
class FileHeader:
    """What the first bytes of a ``.vdb`` file say."""

    file_version: int
    library_version: tuple[int, int]
    has_grid_offsets: bool
    uuid: str


def read_header(r: ByteReader) -> FileHeader:
    """Parse the file header; the reader is left at the file metadata.

    Raises
    ------
    FormatError
        Wrong magic number or truncated header.
    UnsupportedFormatError
        File format version older than 222.
    """
    if r.size < 8:
        raise FormatError(f"{r.source}: not an OpenVDB file: only {r.size} bytes")
    magic = r.i64("magic number")
    if magic != MAGIC:
        raise FormatError(
            f"{r.source}: not an OpenVDB file: wrong magic number 0x{magic & 0xFFFFFFFFFFFFFFFF:016x} "
            f"(expected 0x{MAGIC:016x})"
        )
    version = r.u32("file format version")
    if version < MIN_FILE_VERSION:
        raise UnsupportedFormatError(
            f"{r.source}: OpenVDB file format version {version} is older than {MIN_FILE_VERSION} "
            "(OpenVDB 2.0), which distmap does not read; re-save it with a newer OpenVDB"
        )
    if version > MAX_KNOWN_FILE_VERSION:
        logger.warning("%s: file format version %d is newer than %d; reading it as %d",
                       r.source, version, MAX_KNOWN_FILE_VERSION, MAX_KNOWN_FILE_VERSION)
    major = r.u32("library major version")
    minor = r.u32("library minor version")
    offsets = r.u8("grid-offsets flag")
    uid = bytes(r.take(36, "file UUID")).decode("ascii", errors="replace")
    return FileHeader(version, (major, minor), bool(offsets), uid)


def _random_uuid() -> str:
    """``str(uuid.uuid4()).upper()`` (RFC 4122 version 4, as OpenVDB writes it), without
    importing :mod:`uuid`, which imports :mod:`platform`: a few ms of every write command."""
    b = bytearray(os.urandom(16))
    b[6] = (b[6] & 0x0F) | 0x40  # version 4
    b[8] = (b[8] & 0x3F) | 0x80  # RFC 4122 variant
    h = b.hex().upper()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


def encode_header(*, has_grid_offsets: bool = True, uuid: str | None = None) -> bytes:
    """The header OpenVDB 10 writes (format 224), with a fresh random UUID."""
    uid = (uuid or _random_uuid()).encode("ascii")
    if len(uid) != 36:
        raise InvalidInputError(f"uuid must be 36 characters, got {len(uid)}")
    return (
        I64.pack(MAGIC)
        + U32.pack(FILE_VERSION)
        + U32.pack(LIBRARY_VERSION[0])
        + U32.pack(LIBRARY_VERSION[1])
        + bytes([1 if has_grid_offsets else 0])
        + uid
    )


# -- metadata ---------------------------------------------------------------------
#: OpenVDB metadata type name -> (NumPy dtype, count, shape) of its payload.
_NUMERIC_META = {
    "bool": ("<u1", 1),
    "int32": ("<i4", 1),
    "int64": ("<i8", 1),
    "float": ("<f4", 1),
    "double": ("<f8", 1),
    "vec2i": ("<i4", 2),
    "vec2s": ("<f4", 2),
    "vec2d": ("<f8", 2),
    "vec3i": ("<i4", 3),
    "vec3s": ("<f4", 3),
    "vec3d": ("<f8", 3),
    "vec4i": ("<i4", 4),
    "vec4s": ("<f4", 4),
    "vec4d": ("<f8", 4),
    "mat4s": ("<f4", 16),
    "mat4d": ("<f8", 16),
}


def read_metadata(r: ByteReader, what: str) -> dict:
    """Parse a MetaMap into a dict of Python values.

    ``string`` gives str, ``bool`` bool, ints int, floats float, vectors tuples,
    4x4 matrices tuples of 4 row tuples. Types distmap does not know are skipped
    (their size prefix says how far) and logged at debug level.
    """
    count = r.u32(f"{what} entry count")
    if count > r.remaining // 12:
        raise r.error(f"truncated or corrupt file: {what} claims {count} entries", at=r.pos - 4)
    out: dict = {}
    for _ in range(count):
        name = r.string(f"{what} entry name")
        type_name = r.string(f"type of {what} entry {name!r}")
        size = r.u32(f"size of {what} entry {name!r}")
        payload = r.take(size, f"value of {what} entry {name!r}")
        if type_name == "string":
            out[name] = bytes(payload).decode("utf-8", errors="replace")
            continue
        spec = _NUMERIC_META.get(type_name)
        if spec is None:
            logger.debug("%s: skipping %s entry %r of unknown type %r", r.source, what, name, type_name)
            continue
        dt, n = spec
        if size != np.dtype(dt).itemsize * n:
            raise r.error(
                f"corrupt file: {what} entry {name!r} of type {type_name} has {size} bytes, "
                f"expected {np.dtype(dt).itemsize * n}"
            )
        vals = np.frombuffer(payload, dtype=dt, count=n)
        if type_name == "bool":
            out[name] = bool(vals[0])
        elif n == 1:
            out[name] = vals[0].item()
        elif n == 16:
            out[name] = tuple(tuple(row) for row in vals.reshape(4, 4).tolist())
        else:
            out[name] = tuple(vals.tolist())
    return out


def _meta_entry(name: str, value) -> tuple[str, bytes]:
    """(type name, payload) for one Python metadata value."""
    if isinstance(value, (bool, np.bool_)):
        return "bool", bytes([1 if value else 0])
    if isinstance(value, (int, np.integer)):
        v = int(value)
        if not -(2**63) <= v < 2**63:
            raise InvalidInputError(f"metadata {name!r}: integer {v} does not fit in int64")
        return "int64", I64.pack(v)
    if isinstance(value, (float, np.floating)):
        return "double", np.float64(value).tobytes()
    if isinstance(value, str):
        return "string", value.encode("utf-8")
    if isinstance(value, (tuple, list, np.ndarray)):
        a = np.asarray(value)
        if a.shape in ((2,), (3,), (4,), (4, 4)) and a.dtype.kind in "biuf":
            n = a.size
            if a.dtype.kind in "biu":
                if np.abs(a.astype(np.int64)).max(initial=0) >= 2**31:
                    a = a.astype(np.float64)
                else:
                    if n == 16:
                        raise InvalidInputError(f"metadata {name!r}: 4x4 matrices must be float")
                    return f"vec{n}i", a.astype("<i4").tobytes()
            if n == 16:
                return "mat4d", a.astype("<f8").tobytes()
            return f"vec{n}d", a.astype("<f8").tobytes()
    raise InvalidInputError(
        f"metadata {name!r}: expected str, bool, int, float, a 2-, 3- or 4-vector or a 4x4 "
        f"matrix, got {type(value).__name__}"
    )


def encode_metadata(meta: dict) -> bytes:
    """Serialise a dict as a MetaMap, keys in sorted order (as OpenVDB's std::map)."""
    parts = [U32.pack(len(meta))]
    for name in sorted(meta):
        if not isinstance(name, str):
            raise InvalidInputError(f"metadata keys must be str, got {type(name).__name__}")
        type_name, payload = _meta_entry(name, meta[name])
        parts += [pack_string(name), pack_string(type_name), U32.pack(len(payload)), payload]
    return b"".join(parts)


# -- transform --------------------------------------------------------------------
def _vec3(r: ByteReader, what: str) -> np.ndarray:
    return np.array(r.array("<f8", 3, what), dtype=np.float64)


def read_transform(r: ByteReader, what: str) -> Transform:
    """Parse a transform (map type name, then the map's fields as in ``math/Maps.h``).

    Raises
    ------
    UnsupportedFormatError
        For frustum maps and unknown map types.
    FormatError
        If the map is singular or not finite.
    """
    map_type = r.string(f"{what} map type")
    m = np.eye(4)
    if map_type in ("UniformScaleMap", "ScaleMap"):
        scale = _vec3(r, f"{what} scale")
        r.skip(4 * 24, f"{what} cached scale terms")  # voxel size, 1/s, 1/s^2, 1/(2s)
        m[:3, :3] = np.diag(scale)
    elif map_type in ("UniformScaleTranslateMap", "ScaleTranslateMap"):
        m[:3, 3] = _vec3(r, f"{what} translation")
        scale = _vec3(r, f"{what} scale")
        r.skip(4 * 24, f"{what} cached scale terms")
        m[:3, :3] = np.diag(scale)
    elif map_type == "TranslationMap":
        m[:3, 3] = _vec3(r, f"{what} translation")
    elif map_type in ("AffineMap", "UnitaryMap"):
        # Mat4d, row-major, row-vector convention: xyz1 = ijk1 @ M, so ours is M^T.
        m = np.array(r.array("<f8", 16, f"{what} matrix"), dtype=np.float64).reshape(4, 4).T
    elif map_type == "NonlinearFrustumMap":
        raise UnsupportedFormatError(
            f"{r.source}: {what} uses a frustum transform (NonlinearFrustumMap); "
            "distmap supports linear transforms only"
        )
    else:
        raise UnsupportedFormatError(f"{r.source}: {what} has unknown transform map type {map_type!r}")
    try:
        return Transform(m)
    except InvalidInputError as exc:
        raise r.error(f"corrupt file: {what} ({map_type}) is not a valid affine map: {exc}") from exc


def encode_transform(t: Transform) -> bytes:
    """Serialise as the simplest OpenVDB map that is exact for ``t``.

    Axis-aligned equal positive scales give ``UniformScaleTranslateMap`` (what
    OpenVDB's level-set tools write), other axis-aligned scales
    ``ScaleTranslateMap``, anything else ``AffineMap``.
    """
    if t.is_scale_translate:
        s = np.diag(t.linear).astype(np.float64)
        kind = "UniformScaleTranslateMap" if (s[0] == s[1] == s[2] and s[0] > 0) else "ScaleTranslateMap"
        fields = [t.translation, s, np.abs(s), 1.0 / s, 1.0 / (s * s), 0.5 / s]
        return pack_string(kind) + np.concatenate(fields).astype("<f8").tobytes()
    return pack_string("AffineMap") + np.ascontiguousarray(t.matrix.T).astype("<f8").tobytes()


# -- grid descriptors -------------------------------------------------------------
@dataclass(frozen=True)
class GridDescriptor:
    """One grid's entry in the file's table (``io/GridDescriptor.cc``)."""

    unique_name: str
    type_name: str  # without the "_HalfFloat" suffix
    half: bool
    instance_parent: str
    grid_pos: int
    block_pos: int
    end_pos: int

    @property
    def grid_name(self) -> str:
        """The name with the duplicate-index suffix stripped."""
        return self.unique_name.split(NAME_SEP, 1)[0]

    @property
    def display_name(self) -> str:
        """``name`` or ``name[N]`` for duplicates (OpenVDB's ``nameAsString``)."""
        base, sep, idx = self.unique_name.partition(NAME_SEP)
        return f"{base}[{idx}]" if sep else base


def read_descriptor(r: ByteReader, index: int) -> GridDescriptor:
    """Parse one descriptor (format 216 and later carry an instance-parent name)."""
    what = f"grid descriptor {index}"
    unique = r.string(f"{what} name")
    type_name = r.string(f"{what} type")
    half = type_name.endswith(HALF_SUFFIX)
    if half:
        type_name = type_name[: -len(HALF_SUFFIX)]
    parent = r.string(f"{what} instance parent")
    grid_pos = r.i64(f"{what} grid position")
    block_pos = r.i64(f"{what} block position")
    end_pos = r.i64(f"{what} end position")
    return GridDescriptor(unique, type_name, half, parent, grid_pos, block_pos, end_pos)


def encode_descriptor(unique_name: str, type_name: str, half: bool, instance_parent: str,
                      grid_pos: int, block_pos: int, end_pos: int) -> bytes:
    """Serialise a descriptor with its three absolute int64 stream positions."""
    return (
        pack_string(unique_name)
        + pack_string(type_name + (HALF_SUFFIX if half else ""))
        + pack_string(instance_parent)
        + I64.pack(grid_pos)
        + I64.pack(block_pos)
        + I64.pack(end_pos)
    )


def descriptor_size(unique_name: str, type_name: str, half: bool, instance_parent: str) -> int:
    """Byte length of :func:`encode_descriptor`'s output (to place grids before writing)."""
    return len(encode_descriptor(unique_name, type_name, half, instance_parent, 0, 0, 0))

