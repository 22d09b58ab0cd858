"""Readers for scalar volumes: NIfTI, NRRD, DICOM series, MetaImage, raw, TIFF, SLC.

Every reader returns a :class:`Volume`: a 3-D array indexed ``[i, j, k]`` (``i``
varies fastest in the file, as all these formats store it), a (4, 4) affine from
index to world millimetres in the file's own patient space (RAS for NIfTI, LPS for
DICOM and MetaImage, whatever ``space`` says for NRRD; recorded as
``metadata["space"]``), and where it came from. Values are the physical values
(DICOM and NIfTI rescale slope and intercept applied).

The layers follow the house style: a header parser per format (``parse_nrrd_header``,
``parse_mhd_header``, ``parse_slc_header``) that only reads text, a payload reader
that checks the byte count against the header, and :func:`read_volume`, which picks
the reader by suffix. No algorithm lives here: iso-surfaces and distances are in
:mod:`distmap.converters.scan`.

Raises
------
FormatError
    A header that does not match its data size, a truncated or corrupt file,
    missing or unevenly spaced DICOM slices; the message names the file.
UnsupportedFormatError
    A valid file holding what distmap does not read (complex or RGB voxels, 4-D
    series, compressed DICOM without a decoder).
"""

from __future__ import annotations

import logging
import warnings
import os
import struct
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import MappingProxyType

import numpy as np

from distmap._deps import optional_import
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import bounded_decompress, check_input_file, check_payload, resolve_reference
from distmap.formats.transform import Transform

__all__ = [
    "Volume",
    "read_volume",
    "read_nifti",
    "read_nrrd",
    "read_dicom_series",
    "read_mhd",
    "read_raw",
    "read_tiff",
    "read_slc",
    "parse_nrrd_header",
    "parse_mhd_header",
    "parse_slc_header",
    "SUPPORTED_DTYPES",
    "VOLUME_SUFFIXES",
]

logger = logging.getLogger(__name__)

#: Voxel dtypes a Volume may hold (kinds: bool, signed and unsigned ints, floats).
SUPPORTED_DTYPES = tuple(
    np.dtype(t) for t in ("bool", "u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8")
)

#: suffix -> reader name, longest suffix first when matching.
VOLUME_SUFFIXES = {
    ".nii.gz": "nifti", ".nii": "nifti",
    ".nrrd": "nrrd", ".nhdr": "nrrd",
    ".mhd": "mhd", ".mha": "mhd",
    ".dcm": "dicom",
    ".tif": "tiff", ".tiff": "tiff",
    ".slc": "slc",
    ".raw": "raw",
}


# ---------------------------------------------------------------------------------
# the value
# ---------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Volume:
    """A scalar volume on a regular grid with its index-to-world affine.

    Parameters
    ----------
    data : (X, Y, Z) ndarray
        Voxel values indexed ``[i, j, k]``; one of :data:`SUPPORTED_DTYPES`. Kept
        read-only.
    affine : (4, 4) array_like of float
        ``xyz_mm = affine @ [i, j, k, 1]``; voxel centres at integer ``ijk``.
    source : str
        Path of the file (or directory) read, for messages.
    format : str
        ``"nifti"``, ``"nrrd"``, ``"dicom"``, ``"mhd"``, ``"raw"``, ``"tiff"``,
        ``"slc"`` or ``"array"``.
    metadata : mapping
        Format-specific facts (``space``, ``modality``, header fields), JSON-friendly.

    Raises
    ------
    InvalidInputError
        If the array is not 3-D, has an unsupported dtype, or the affine is not a
        finite, invertible (4, 4) matrix.
    """

    data: np.ndarray = field(repr=False)
    affine: np.ndarray = field(repr=False)
    source: str = "<array>"
    format: str = "array"
    metadata: Mapping = field(default_factory=dict)

    def __post_init__(self):
        a = np.asarray(self.data)
        if a.ndim != 3:
            raise InvalidInputError(f"{self.source}: volume data must be 3-D, got shape {a.shape}")
        if a.dtype.newbyteorder("=") not in SUPPORTED_DTYPES:
            raise InvalidInputError(
                f"{self.source}: unsupported voxel dtype {a.dtype}; expected one of "
                f"{', '.join(str(t) for t in SUPPORTED_DTYPES)}"
            )
        if not a.dtype.isnative:
            a = a.astype(a.dtype.newbyteorder("="))
        if min(a.shape) < 1:
            raise InvalidInputError(f"{self.source}: volume is empty, shape {a.shape}")
        if a.flags.writeable:
            a = a.view()
            a.setflags(write=False)
        t = Transform.from_affine(self.affine)  # validates
        object.__setattr__(self, "data", a)
        object.__setattr__(self, "affine", t.matrix)
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)

    @cached_property
    def transform(self) -> Transform:
        """The affine as a :class:`Transform`."""
        return Transform(self.affine)

    @property
    def spacing(self) -> np.ndarray:
        """(3,) float64 voxel edge lengths along ``i, j, k``, millimetres."""
        return self.transform.voxel_sizes

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:g}" for s in self.spacing)
        return (f"Volume({self.source!r}, format={self.format}, shape={self.shape}, "
                f"dtype={self.data.dtype}, spacing=({sp}))")


def _check_dtype(dtype, path) -> np.dtype:
    dt = np.dtype(dtype)
    if dt.newbyteorder("=") not in SUPPORTED_DTYPES:
        raise UnsupportedFormatError(
            f"{path}: unsupported voxel type {dt}; distmap reads "
            f"{', '.join(str(t) for t in SUPPORTED_DTYPES)}"
        )
    return dt


def _scale_affine(spacing, origin=(0.0, 0.0, 0.0), directions=None) -> np.ndarray:
    """Affine with columns ``directions[:, a] * spacing[a]`` and translation ``origin``."""
    m = np.eye(4)
    d = np.eye(3) if directions is None else np.asarray(directions, dtype=np.float64)
    m[:3, :3] = d * np.asarray(spacing, dtype=np.float64)[None, :]
    m[:3, 3] = np.asarray(origin, dtype=np.float64)
    return m


def _prod(shape) -> int:
    """Product of a header's sizes as a Python int (no int64 overflow)."""
    n = 1
    for s in shape:
        n *= int(s)
    return n


def _payload_to_array(buf: bytes, dtype: np.dtype, shape, path, *, what="data") -> np.ndarray:
    """Fortran-order (X fastest) array from raw bytes; checks the byte count."""
    need = _prod(shape) * dtype.itemsize
    if len(buf) != need:
        raise FormatError(
            f"{path}: header says {'x'.join(str(s) for s in shape)} voxels of {dtype} "
            f"({need} bytes), but the {what} holds {len(buf)} bytes"
        )
    a = np.frombuffer(buf, dtype=dtype).reshape(tuple(shape), order="F")
    return a


# ---------------------------------------------------------------------------------
# NIfTI (nibabel)
# ---------------------------------------------------------------------------------
def read_nifti(path) -> Volume:
    """Read a NIfTI-1/2 file (``.nii``, ``.nii.gz``) with nibabel.

    The affine is nibabel's best affine (sform, else qform, else the pixdims), in
    RAS millimetres; a trailing singleton time axis is dropped; the scale slope and
    intercept are applied in float32 (never a float64 copy).
    """
    p = Path(path)
    nib = optional_import("nibabel", extra="scan")
    try:
        img = nib.load(str(p))
    except (nib.filebasedimages.ImageFileError, OSError, EOFError, ValueError, zlib.error,
            nib.spatialimages.HeaderDataError) as exc:
        raise FormatError(f"{p}: not a readable NIfTI file ({exc})") from exc
    hdr = img.header
    shape = img.shape
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) != 3:
        raise UnsupportedFormatError(f"{p}: a {len(img.shape)}-D image {img.shape}; distmap reads 3-D volumes")
    dt = _check_dtype(hdr.get_data_dtype(), p)
    # The header's size against the file (a .nii.gz against what its bytes can
    # inflate to) and the memory limit, before nibabel allocates it.
    need = int(hdr.get_data_offset()) + _prod(img.shape) * dt.itemsize
    gz = p.name.lower().endswith(".gz")
    check_payload(p, need, available=p.stat().st_size, compressed=gz, what="NIfTI data",
                  claim=f"{'x'.join(str(int(s)) for s in img.shape)} {dt}")
    try:
        raw = np.asarray(img.dataobj.get_unscaled()).reshape(shape, order="F")
    except (OSError, EOFError, ValueError, zlib.error) as exc:
        raise FormatError(f"{p}: truncated or corrupt NIfTI data ({exc})") from exc
    # nibabel moves scl_slope/scl_inter from the header onto the array proxy on load.
    slope = float(getattr(img.dataobj, "slope", 1.0))
    inter = float(getattr(img.dataobj, "inter", 0.0))
    if slope != 1.0 or inter != 0.0:
        raw = raw.astype(np.float32) * np.float32(slope) + np.float32(inter)
    try:
        units = hdr.get_xyzt_units()[0]
        affine = np.array(img.affine, dtype=np.float64)
    except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError) as exc:
        raise FormatError(f"{p}: corrupt NIfTI header: bad units or orientation ({type(exc).__name__}: {exc})") \
            from exc
    scale = {"meter": 1000.0, "mm": 1.0, "micron": 1e-3}.get(units, 1.0)
    affine[:3, :] *= scale
    meta = {
        "space": "RAS",
        "spatial_units": "mm",
        "nifti_units": str(units),
        "sform_code": int(hdr["sform_code"]) if "sform_code" in hdr else 0,
        "qform_code": int(hdr["qform_code"]) if "qform_code" in hdr else 0,
    }
    return Volume(raw, affine, source=str(p), format="nifti", metadata=meta)


# ---------------------------------------------------------------------------------
# NRRD (own parser: pynrrd cannot read detached multi-file data)
# ---------------------------------------------------------------------------------
_NRRD_TYPES = {
    **dict.fromkeys(("signed char", "int8", "int8_t"), "i1"),
    **dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    **dict.fromkeys(("short", "short int", "signed short", "signed short int", "int16", "int16_t"), "i2"),
    **dict.fromkeys(("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    **dict.fromkeys(("int", "signed int", "int32", "int32_t"), "i4"),
    **dict.fromkeys(("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    **dict.fromkeys(("longlong", "long long", "long long int", "signed long long", "signed long long int",
                     "int64", "int64_t"), "i8"),
    **dict.fromkeys(("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"), "u8"),
    "float": "f4",
    "double": "f8",
}
_NRRD_SPACES = {
    "right-anterior-superior": "RAS", "ras": "RAS",
    "left-anterior-superior": "LAS", "las": "LAS",
    "left-posterior-superior": "LPS", "lps": "LPS",
    "3d-right-handed": "3D-right-handed", "3d-left-handed": "3D-left-handed",
    "scanner-xyz": "scanner-xyz",
}


def parse_nrrd_header(text: str, *, path="<nrrd>") -> dict:
    """Parse NRRD header lines into a dict of raw string fields.

    Field names are lower-cased; ``key:=value`` pairs go under ``"keyvalues"``;
    a trailing ``data file: LIST`` keeps the file names that follow under
    ``"data file list"``. Only text handling happens here.

    Raises
    ------
    FormatError
        If the magic line is missing or a line is not ``field: value``.
    """
    lines = text.split("\n")
    if not lines or not re.match(r"^NRRD000[1-5]\s*$", lines[0]):
        raise FormatError(f"{path}: not a NRRD file (first line {lines[0][:20]!r})")
    out: dict = {"keyvalues": {}}
    it = iter(lines[1:])
    for line in it:
        line = line.rstrip("\r")
        if line.startswith("#"):
            continue
        if not line.strip():
            break
        if ":=" in line:
            k, v = line.split(":=", 1)
            out["keyvalues"][k] = v
            continue
        if ": " not in line:
            raise FormatError(f"{path}: bad NRRD header line {line!r}")
        k, v = line.split(": ", 1)
        k = k.strip().lower()
        if k == "datafile":
            k = "data file"
        out[k] = v.strip()
        if k == "data file" and re.match(r"^LIST(\s+\d+)?$", out[k]):
            out["data file list"] = [x.strip() for x in it if x.strip()]
            break
    return out


def _nrrd_vectors(text: str) -> list:
    vecs = []
    for tok in re.findall(r"\([^)]*\)|none", text):
        if tok == "none":
            vecs.append(None)
        else:
            vecs.append([float(x) for x in tok.strip("()").split(",")])
    return vecs


def _decode_nrrd(buf: bytes, encoding: str, path, *, max_bytes: int) -> bytes:
    enc = encoding.lower()
    try:
        if enc == "raw":
            return buf
        if enc in ("gzip", "gz"):
            return bounded_decompress(buf, codec="gzip", max_bytes=max_bytes, path=path, what="NRRD data")
        if enc in ("bzip2", "bz2"):
            return bounded_decompress(buf, codec="bzip2", max_bytes=max_bytes, path=path, what="NRRD data")
    except (OSError, EOFError, ValueError, zlib.error) as exc:
        raise FormatError(f"{path}: corrupt {enc} NRRD data ({exc})") from exc
    raise UnsupportedFormatError(f"{path}: NRRD encoding {encoding!r} is not supported (raw, gzip, bzip2, ascii)")


def read_nrrd(path) -> Volume:
    """Read a NRRD volume, attached (``.nrrd``) or detached (``.nhdr``).

    Detached data may be one file, a ``LIST`` of files, or a ``%d`` pattern with
    ``min max step`` (as VTK's ``headsq``: ``data file: quarter.%d 1 93 1``), each
    file holding consecutive slices along the slowest axis. Encodings raw, gzip,
    bzip2 and ascii; ``byte skip`` (``-1``: data at the end) and ``line skip``.
    The affine comes from ``space directions`` and ``space origin``, else from
    ``spacings`` (default 1).
    """
    p = Path(path)
    try:
        blob = p.read_bytes()
    except OSError as exc:
        raise FormatError(f"{p}: cannot read ({exc})") from exc
    end = blob.find(b"\n\n")
    head = blob if end < 0 else blob[:end]
    try:
        hdr = parse_nrrd_header(head.decode("latin-1"), path=p)
    except UnicodeDecodeError as exc:  # pragma: no cover - latin-1 never fails
        raise FormatError(f"{p}: unreadable NRRD header") from exc
    for req in ("type", "dimension", "sizes", "encoding"):
        if req not in hdr:
            raise FormatError(f"{p}: NRRD header lacks the required field {req!r}")
    tname = hdr["type"].strip().lower()
    if tname not in _NRRD_TYPES:
        raise UnsupportedFormatError(f"{p}: NRRD type {hdr['type']!r} is not supported")
    dtype = np.dtype(_NRRD_TYPES[tname])
    if dtype.itemsize > 1:
        endian = hdr.get("endian", "").lower()
        if endian not in ("little", "big"):
            raise FormatError(f"{p}: NRRD type {tname} needs 'endian: little|big'")
        dtype = dtype.newbyteorder("<" if endian == "little" else ">")
    try:
        dim = int(hdr["dimension"])
        sizes = [int(s) for s in hdr["sizes"].split()]
    except ValueError as exc:
        raise FormatError(f"{p}: bad NRRD dimension/sizes ({exc})") from exc
    if len(sizes) != dim:
        raise FormatError(f"{p}: NRRD dimension {dim} but {len(sizes)} sizes")
    if sizes and min(sizes) < 1:
        raise FormatError(f"{p}: NRRD sizes {sizes} must be positive")
    sizes_sp = sizes
    if dim == 4 and sizes[0] == 1:
        sizes_sp = sizes[1:]
    elif dim == 4 and sizes[3] == 1:
        sizes_sp = sizes[:3]
    if len(sizes_sp) != 3:
        raise UnsupportedFormatError(f"{p}: a {dim}-D NRRD with sizes {sizes}; distmap reads 3-D scalar volumes")
    encoding = hdr["encoding"].strip().lower()
    ascii_enc = encoding in ("ascii", "text", "txt")
    try:
        byte_skip = int(hdr.get("byte skip", "0"))
        line_skip = int(hdr.get("line skip", "0"))
    except ValueError as exc:
        raise FormatError(f"{p}: bad NRRD byte/line skip ({exc})") from exc

    # -- the data files ------------------------------------------------------------
    if "data file" not in hdr:
        if end < 0:
            raise FormatError(f"{p}: NRRD header has no blank line before the data")
        chunks = [blob[end + 2:]]
        files = [p]
        if encoding != "raw":  # raw data are a view of the file, its size checked exactly below
            check_payload(p, _prod(sizes) * dtype.itemsize, available=None if ascii_enc else len(chunks[0]),
                          compressed=True, what="NRRD data", claim=f"{'x'.join(map(str, sizes))} {dtype}")
    else:
        spec = hdr["data file"]
        if "data file list" in hdr:
            names = hdr["data file list"]
        else:
            m = re.match(r"^(\S*%\d*d\S*)\s+(-?\d+)\s+(-?\d+)\s+(-?\d+)(\s+\d+)?$", spec)
            if m:
                fmt, lo, hi, step = m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4))
                if step == 0:
                    raise FormatError(f"{p}: NRRD data file step is 0")
                stop = hi + (1 if step > 0 else -1)
                count = len(range(lo, stop, step))
                if count > max(sizes):
                    raise FormatError(f"{p}: NRRD data file pattern names {count} files, more than the "
                                      f"{max(sizes)} slices of sizes {sizes}")
                try:
                    names = [fmt % n for n in range(lo, stop, step)]
                except (TypeError, ValueError) as exc:
                    raise FormatError(f"{p}: bad NRRD data file pattern {fmt!r} ({exc})") from exc
            else:
                names = [spec]
        # Detached data only from the header's own folder (no absolute path, '..' or symlink out).
        files = [resolve_reference(p, n, what="NRRD data file") for n in names]
        if not files:
            raise FormatError(f"{p}: NRRD data file list is empty")
        held = sum(f.stat().st_size for f in files)
        if encoding != "raw":
            check_payload(p, _prod(sizes) * dtype.itemsize, available=None if ascii_enc else held,
                          compressed=True, what="NRRD data", claim=f"{'x'.join(map(str, sizes))} {dtype}")
        chunks = []
        for f in files:
            try:
                chunks.append(f.read_bytes())
            except OSError as exc:
                raise FormatError(f"{p}: NRRD data file {f.name} cannot be read ({exc})") from exc

    n_each = _prod(sizes) // max(1, len(files))
    if _prod(sizes) % len(files):
        raise FormatError(f"{p}: {len(files)} data files do not divide {sizes} evenly")
    parts = []
    for f, c in zip(files, chunks):
        if line_skip:
            for _ in range(line_skip):
                nl = c.find(b"\n")
                if nl < 0:
                    raise FormatError(f"{f}: fewer lines than 'line skip: {line_skip}'")
                c = c[nl + 1:]
        if ascii_enc:
            try:
                vals = np.array(c.decode("ascii").split(), dtype=np.float64)
            except (UnicodeDecodeError, ValueError) as exc:
                raise FormatError(f"{f}: bad ascii NRRD data ({exc})") from exc
            if vals.size != n_each:
                raise FormatError(f"{f}: NRRD header says {n_each} values, file holds {vals.size}")
            parts.append(vals.astype(dtype.newbyteorder("=")).tobytes())
            continue
        if encoding == "raw":
            need = n_each * dtype.itemsize
            if byte_skip == -1:
                c = c[len(c) - need:] if len(c) >= need else c
            elif byte_skip:
                c = c[byte_skip:]
            dec = c
        else:
            dec = _decode_nrrd(c[byte_skip:] if byte_skip > 0 else c, encoding, f,
                               max_bytes=n_each * dtype.itemsize)
        parts.append(dec)
    if ascii_enc:
        dtype = dtype.newbyteorder("=")
    buf = b"".join(parts)
    data = _payload_to_array(buf, dtype, sizes_sp, p, what=f"{len(files)} data file(s)")

    # -- geometry ------------------------------------------------------------------
    space = _NRRD_SPACES.get(hdr.get("space", "").strip().lower(), hdr.get("space", "").strip() or None)
    origin = np.zeros(3)
    if "space origin" in hdr:
        o = _nrrd_vectors(hdr["space origin"])
        if not o or o[0] is None or len(o[0]) != 3:
            raise FormatError(f"{p}: bad NRRD space origin {hdr['space origin']!r}")
        origin = np.array(o[0])
    if "space directions" in hdr:
        vecs = [v for v in _nrrd_vectors(hdr["space directions"]) if v is not None]
        if len(vecs) != 3 or any(len(v) != 3 for v in vecs):
            raise FormatError(f"{p}: bad NRRD space directions {hdr['space directions']!r}")
        affine = np.eye(4)
        affine[:3, :3] = np.array(vecs).T
        affine[:3, 3] = origin
    else:
        sp = [1.0, 1.0, 1.0]
        if "spacings" in hdr:
            vals = [v for v in hdr["spacings"].split() if v.lower() != "nan"]
            try:
                sp = [abs(float(v)) for v in vals][-3:] if len(vals) >= 3 else sp
            except ValueError as exc:
                raise FormatError(f"{p}: bad NRRD spacings {hdr['spacings']!r}") from exc
        affine = _scale_affine(sp, origin)
    meta = {"space": space or "unknown", "encoding": encoding, "data_files": len(files)}
    return Volume(data, affine, source=str(p), format="nrrd", metadata=meta)


# ---------------------------------------------------------------------------------
# MetaImage (.mhd + .raw/.zraw, .mha)
# ---------------------------------------------------------------------------------
_MET_TYPES = {
    "MET_CHAR": "i1", "MET_UCHAR": "u1", "MET_SHORT": "i2", "MET_USHORT": "u2",
    "MET_INT": "i4", "MET_UINT": "u4", "MET_LONG": "i4", "MET_ULONG": "u4",
    "MET_LONG_LONG": "i8", "MET_ULONG_LONG": "u8", "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}


def parse_mhd_header(text: str, *, path="<mhd>") -> dict:
    """Parse ``Key = Value`` MetaImage header lines (up to ``ElementDataFile``).

    Keys keep their case; the value of ``ElementDataFile`` ends the header. For
    ``ElementDataFile = LIST`` the file names that follow are kept under
    ``"ElementDataFileList"``.

    Raises
    ------
    FormatError
        If a line is not ``Key = Value`` or there is no ``ElementDataFile``.
    """
    out: dict = {}
    lines = iter(text.splitlines())
    for line in lines:
        if not line.strip():
            continue
        if "=" not in line:
            raise FormatError(f"{path}: bad MetaImage header line {line[:60]!r}")
        k, v = line.split("=", 1)
        out[k.strip()] = v.strip()
        if k.strip() == "ElementDataFile":
            if v.strip().upper().startswith("LIST"):
                out["ElementDataFileList"] = [x.strip() for x in lines if x.strip()]
            break
    if "ElementDataFile" not in out:
        raise FormatError(f"{path}: MetaImage header has no ElementDataFile")
    return out


def _mhd_bool(v: str | None) -> bool:
    return str(v).strip().lower() in ("true", "1", "yes")


def _mhd_floats(h: dict, key: str, n: int, path, default=None) -> np.ndarray | None:
    if key not in h:
        return default
    try:
        vals = [float(x) for x in h[key].split()]
    except ValueError as exc:
        raise FormatError(f"{path}: bad MetaImage {key} {h[key]!r}") from exc
    if len(vals) != n:
        raise FormatError(f"{path}: MetaImage {key} has {len(vals)} values, expected {n}")
    return np.array(vals)


def read_mhd(path) -> Volume:
    """Read a MetaImage volume (``.mhd`` with a ``.raw``/``.zraw`` file, or ``.mha``).

    Handles ``CompressedData = True`` (zlib, the ``.zraw`` files), ``LOCAL`` data
    after the header, ``HeaderSize`` (``-1``: data at the end), byte order
    (``ElementByteOrderMSB`` / ``BinaryDataByteOrderMSB``), ``ElementSpacing``
    (else ``ElementSize``), ``Offset``/``Position``/``Origin`` and
    ``TransformMatrix`` (direction cosines, one triple per index axis, as ITK
    writes them). World space is ITK's LPS.
    """
    p = Path(path)
    try:
        blob = p.read_bytes()
    except OSError as exc:
        raise FormatError(f"{p}: cannot read ({exc})") from exc
    # The header is text up to the end of the ElementDataFile line.
    m = re.search(rb"ElementDataFile\s*=\s*([^\r\n]*)\r?\n?", blob)
    if m is None:
        raise FormatError(f"{p}: MetaImage header has no ElementDataFile")
    if m.group(1).strip().upper().startswith(b"LIST"):
        head_end = len(blob)
    else:
        head_end = m.end()
    h = parse_mhd_header(blob[:head_end].decode("latin-1"), path=p)
    try:
        ndims = int(h.get("NDims", "0"))
        dims = [int(x) for x in h.get("DimSize", "").split()]
    except ValueError as exc:
        raise FormatError(f"{p}: bad MetaImage NDims/DimSize ({exc})") from exc
    if ndims != len(dims) or ndims == 0:
        raise FormatError(f"{p}: MetaImage NDims {ndims} but DimSize {dims}")
    if ndims == 4 and dims[3] == 1:
        dims = dims[:3]
    if len(dims) != 3:
        raise UnsupportedFormatError(f"{p}: a {ndims}-D MetaImage {dims}; distmap reads 3-D volumes")
    if h.get("ElementNumberOfChannels", "1").strip() != "1":
        raise UnsupportedFormatError(f"{p}: {h['ElementNumberOfChannels']} channels per voxel; distmap reads scalars")
    et = h.get("ElementType", "")
    if et not in _MET_TYPES:
        raise UnsupportedFormatError(f"{p}: MetaImage ElementType {et!r} is not supported")
    msb = _mhd_bool(h.get("ElementByteOrderMSB", h.get("BinaryDataByteOrderMSB", "False")))
    dtype = np.dtype(_MET_TYPES[et]).newbyteorder(">" if msb else "<")
    compressed = _mhd_bool(h.get("CompressedData", "False"))
    try:
        header_size = int(h.get("HeaderSize", "0"))
    except ValueError as exc:
        raise FormatError(f"{p}: bad MetaImage HeaderSize ({exc})") from exc
    if min(dims) < 1:
        raise FormatError(f"{p}: MetaImage DimSize {dims} must be positive")
    need = _prod(dims) * dtype.itemsize

    edf = h["ElementDataFile"]
    if edf.upper() == "LOCAL":
        files = []
    elif "ElementDataFileList" in h:
        files = [resolve_reference(p, n, what="data file") for n in h["ElementDataFileList"]]
    else:
        mm = re.match(r"^(\S*%\d*d\S*)\s+(-?\d+)\s+(-?\d+)\s+(-?\d+)", edf)
        if mm:
            fmt, lo, hi, step = mm.group(1), int(mm.group(2)), int(mm.group(3)), int(mm.group(4))
            count = len(range(lo, hi + 1, step or 1))
            if count > max(dims):
                raise FormatError(f"{p}: ElementDataFile pattern names {count} files, more than the "
                                  f"{max(dims)} slices of DimSize {dims}")
            try:
                names = [fmt % n for n in range(lo, hi + 1, step or 1)]
            except (TypeError, ValueError) as exc:
                raise FormatError(f"{p}: bad ElementDataFile pattern {fmt!r} ({exc})") from exc
            files = [resolve_reference(p, n, what="data file") for n in names]
        else:
            files = [resolve_reference(p, edf, what="data file")]
    # What the header claims against the bytes there (zlib data: what they can
    # inflate to) and the memory limit, before reading or inflating.
    # (Raw data are read as they are, their size checked exactly below.)
    if compressed:
        held = len(blob) - head_end if not files else sum(f.stat().st_size for f in files)
        check_payload(p, need, available=held, compressed=True, what="MetaImage data",
                      claim=f"{'x'.join(map(str, dims))} {et}")
    payloads = [blob[head_end:]] if not files else [_read_part(f, p) for f in files]
    if compressed:
        if len(payloads) != 1:
            raise UnsupportedFormatError(f"{p}: compressed MetaImage split over files is not supported")
        buf = bounded_decompress(payloads[0][header_size:] if header_size > 0 else payloads[0], codec="zlib",
                                 max_bytes=need, path=p, what="compressed MetaImage data")
    else:
        if header_size == -1:
            per = need // len(payloads)
            payloads = [c[len(c) - per:] if len(c) >= per else c for c in payloads]
        elif header_size > 0:
            payloads = [c[header_size:] for c in payloads]
        buf = b"".join(payloads)
    data = _payload_to_array(buf, dtype, dims, p, what=f"data file {edf}" if edf.upper() != "LOCAL" else "data")

    spacing = _mhd_floats(h, "ElementSpacing", 3, p)
    if spacing is None:
        spacing = _mhd_floats(h, "ElementSize", 3, p, default=np.ones(3))
    origin = np.zeros(3)
    for key in ("Offset", "Position", "Origin"):
        if key in h:
            origin = _mhd_floats(h, key, 3, p)
            break
    direction = None
    for key in ("TransformMatrix", "Rotation", "Orientation"):
        if key in h:
            # Each consecutive triple is the world direction of one index axis
            # (ITK's MetaImageIO reads value [a * 3 + r] as row r of axis a).
            direction = _mhd_floats(h, key, 9, p).reshape(3, 3).T
            break
    affine = _scale_affine(np.abs(spacing), origin, direction)
    meta = {"space": "LPS", "compressed": compressed, "element_type": et}
    if "AnatomicalOrientation" in h:
        meta["anatomical_orientation"] = h["AnatomicalOrientation"]
    return Volume(data, affine, source=str(p), format="mhd", metadata=meta)


def _read_part(f: Path, header: Path) -> bytes:
    try:
        return f.read_bytes()
    except OSError as exc:
        raise FormatError(f"{header}: data file {f.name} cannot be read ({exc})") from exc


# ---------------------------------------------------------------------------------
# raw
# ---------------------------------------------------------------------------------
def read_raw(path, *, shape, dtype, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0),
             byte_order: str = "little", offset: int = 0, order: str = "F") -> Volume:
    """Read a headerless volume whose layout the caller gives.

    Parameters
    ----------
    path : path-like
    shape : (3,) int
        Voxel counts along ``i, j, k``.
    dtype : str or numpy dtype
        One of :data:`SUPPORTED_DTYPES` (``"uint8"``, ``"int16"``, ``"float32"``...).
    spacing : (3,) float
        Voxel edge lengths, millimetres.
    origin : (3,) float
        World position of voxel ``(0, 0, 0)``.
    byte_order : {"little", "big"}
    offset : int
        Header bytes to skip.
    order : {"F", "C"}
        ``"F"``: ``i`` varies fastest in the file (the usual scan layout); ``"C"``:
        ``k`` fastest.

    Raises
    ------
    InvalidInputError
        If an option is malformed.
    FormatError
        If the file size is not ``offset + prod(shape) * itemsize``.
    """
    p = Path(path)
    try:
        shp = tuple(int(s) for s in shape)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"shape must be three positive ints, got {shape!r}") from exc
    if len(shp) != 3 or min(shp) < 1:
        raise InvalidInputError(f"shape must be three positive ints, got {shape!r}")
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:
        raise InvalidInputError(f"dtype must name a numpy dtype, got {dtype!r}") from exc
    _check_dtype(dt, p)
    if byte_order not in ("little", "big"):
        raise InvalidInputError(f"byte_order must be 'little' or 'big', got {byte_order!r}")
    if order not in ("F", "C"):
        raise InvalidInputError(f"order must be 'F' or 'C', got {order!r}")
    sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise InvalidInputError(f"spacing must be three positive numbers, got {spacing!r}")
    if int(offset) < 0:
        raise InvalidInputError(f"offset must be >= 0, got {offset!r}")
    dt = dt.newbyteorder("<" if byte_order == "little" else ">")
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise FormatError(f"{p}: cannot read ({exc})") from exc
    need = _prod(shp) * dt.itemsize
    if size != int(offset) + need:
        raise FormatError(
            f"{p}: {'x'.join(map(str, shp))} voxels of {np.dtype(dtype)} after {int(offset)} header bytes "
            f"need {int(offset) + need} bytes, the file has {size}"
        )
    check_payload(p, need, available=size, what="raw volume")
    a = np.fromfile(p, dtype=dt, offset=int(offset), count=_prod(shp))
    a = a.reshape(shp, order=order)
    return Volume(a, _scale_affine(sp, origin), source=str(p), format="raw", metadata={"space": "unknown"})


# ---------------------------------------------------------------------------------
# TIFF stacks (tifffile)
# ---------------------------------------------------------------------------------
_TIFF_ERRORS = (OSError, ValueError, TypeError, KeyError, IndexError, EOFError, ArithmeticError, struct.error,
                zlib.error)


def _tiff_array(tifffile, f: Path, owner: Path) -> np.ndarray:
    """One TIFF file's first series, its size checked against the file and the memory
    limit before tifffile allocates it (compressed pages: what they can inflate to)."""
    try:
        with tifffile.TiffFile(str(f)) as tf:
            series = tf.series[0]
            shape, dtype = tuple(int(s) for s in series.shape), np.dtype(series.dtype)
            compressed = any(int(getattr(pg, "compression", 1)) != 1 for pg in tf.pages[:1])
            check_payload(f, _prod(shape) * dtype.itemsize, available=f.stat().st_size, compressed=compressed,
                          what="TIFF pixels", claim=f"{'x'.join(map(str, shape))} {dtype}")
            return series.asarray()
    except (tifffile.TiffFileError, *_TIFF_ERRORS) as exc:
        raise FormatError(f"{owner}: not a readable TIFF{'' if f == owner else f' slice {f.name}'} ({exc})") from exc


def folder_files(folder: Path, *, suffixes: tuple[str, ...] | None = None) -> list[Path]:
    """The regular files of a scan folder (no hidden ones), sorted by name; a symlink
    that leads out of the folder is refused, naming it, and a FIFO or device is left out
    (never opened)."""
    out = []
    for f in sorted(folder.iterdir()):
        if f.name.startswith(".") or (suffixes is not None and f.suffix.lower() not in suffixes):
            continue
        if f.is_symlink():
            resolve_reference(f, os.path.relpath(f.resolve(), folder.resolve()), what=f"slice {f.name}")
        if f.is_file():
            out.append(f)
    return out


def read_tiff(path, *, spacing=None) -> Volume:
    """Read a multi-page TIFF, or a directory of single-page TIFF slices sorted by name.

    Pages are slices along ``k``. The spacing comes from ``spacing`` if given, else
    from ImageJ metadata (``spacing`` for z, X/YResolution in pixels per unit), else 1.
    """
    p = Path(path)
    tifffile = optional_import("tifffile", extra="scan")
    if p.is_dir():
        files = folder_files(p, suffixes=(".tif", ".tiff"))
        if not files:
            raise FormatError(f"{p}: no .tif/.tiff files in the directory")
        slices = [_tiff_array(tifffile, f, p) for f in files]
        try:
            arr = np.stack(slices)
        except ValueError as exc:
            raise FormatError(f"{p}: the TIFF slices differ in shape ({exc})") from exc
        probe = files[0]
    else:
        arr = _tiff_array(tifffile, p, p)
        probe = p
    if arr.ndim != 3:
        raise UnsupportedFormatError(f"{p}: TIFF holds an array of shape {arr.shape}; need a 3-D (Z, Y, X) stack")
    sp = [1.0, 1.0, 1.0]
    meta = {"space": "unknown"}
    if spacing is None:
        try:
            with tifffile.TiffFile(str(probe)) as tf:
                page = tf.pages[0]
                ij = tf.imagej_metadata or {}
                if "spacing" in ij:
                    sp[2] = float(ij["spacing"])
                for axis, tag in ((0, "XResolution"), (1, "YResolution")):
                    t = page.tags.get(tag)
                    if t is not None:
                        num, den = t.value
                        if num and den and ij:
                            sp[axis] = den / num
        except (tifffile.TiffFileError, *_TIFF_ERRORS) as exc:
            raise FormatError(f"{p}: cannot read the TIFF tags ({exc})") from exc
    else:
        sp = [float(s) for s in np.asarray(spacing, dtype=np.float64).reshape(3)]
    data = np.ascontiguousarray(arr.transpose(2, 1, 0))
    return Volume(data, _scale_affine(sp), source=str(p), format="tiff", metadata=meta)


# ---------------------------------------------------------------------------------
# VolVis SLC
# ---------------------------------------------------------------------------------
_INT = rb"\s*(-?\d+)"
_FLT = rb"\s*([-+0-9.eE]+)"


def parse_slc_header(blob: bytes, *, path="<slc>") -> tuple[dict, int]:
    """Parse the text header of a VolVis SLC file; return ``(fields, data_offset)``.

    The header is ``11111``, ``x y z bits``, ``dx dy dz``, ``unit origin
    modification compression``, then ``icon_w icon_h X`` and three icon planes
    (red, green, blue) of ``icon_w * icon_h`` bytes; ``data_offset`` points past
    the icon, at the first slice (Kaufman's VolVis, as read by VTK's
    ``vtkSLCReader``).

    Raises
    ------
    FormatError
        If the magic number or a field is missing.
    """
    pat = re.compile(rb"\s*11111" + _INT * 4 + _FLT * 3 + _INT * 4 + _INT * 2 + rb"\s*X")
    m = pat.match(blob)
    if m is None:
        raise FormatError(f"{path}: not a VolVis SLC file (bad magic number or header)")
    g = m.groups()
    fields = {
        "size": tuple(int(x) for x in g[0:3]),
        "bits": int(g[3]),
        "spacing": tuple(float(x) for x in g[4:7]),
        "unit_type": int(g[7]),
        "data_origin": int(g[8]),
        "data_modification": int(g[9]),
        "compression": int(g[10]),
        "icon": (int(g[11]), int(g[12])),
    }
    offset = m.end() + 3 * fields["icon"][0] * fields["icon"][1]
    if offset > len(blob):
        raise FormatError(f"{path}: SLC file ends inside its icon")
    return fields, offset


def _slc_rle_decode(buf: bytes, start: int, size: int, path, z: int) -> np.ndarray:
    """Decode one RLE slice: a byte ``c``; ``c & 0x7f`` is a count (0 ends); with the
    high bit set that many literal bytes follow, else one byte repeated."""
    out = np.empty(size, dtype=np.uint8)
    src = np.frombuffer(buf, dtype=np.uint8)
    pos, o, n = start, 0, len(src)
    while pos < n:
        c = int(src[pos])
        pos += 1
        cnt = c & 0x7F
        if cnt == 0:
            break
        if o + cnt > size:
            raise FormatError(f"{path}: SLC slice {z} decodes to more than {size} voxels")
        if c & 0x80:
            if pos + cnt > n:
                raise FormatError(f"{path}: SLC slice {z} is truncated")
            out[o:o + cnt] = src[pos:pos + cnt]
            pos += cnt
        else:
            if pos >= n:
                raise FormatError(f"{path}: SLC slice {z} is truncated")
            out[o:o + cnt] = src[pos]
            pos += 1
        o += cnt
    if o != size:
        raise FormatError(f"{path}: SLC slice {z} decodes to {o} voxels, expected {size}")
    return out


def read_slc(path) -> Volume:
    """Read a VolVis SLC volume (8-bit, raw or run-length encoded slices)."""
    p = Path(path)
    try:
        blob = p.read_bytes()
    except OSError as exc:
        raise FormatError(f"{p}: cannot read ({exc})") from exc
    f, pos = parse_slc_header(blob, path=p)
    nx, ny, nz = f["size"]
    if min(nx, ny, nz) < 1:
        raise FormatError(f"{p}: SLC size {f['size']} is empty")
    if f["bits"] != 8:
        raise UnsupportedFormatError(f"{p}: SLC with {f['bits']} bits per voxel; only 8 is defined")
    plane = nx * ny
    # Raw slices hold a byte per voxel; a run-length slice at most 127 voxels per 2 bytes.
    held = len(blob) - pos
    if f["compression"] == 0 and plane * nz > held:
        raise FormatError(f"{p}: SLC file ends in slice {held // plane} of {nz} ({nx}x{ny}x{nz} voxels claimed, "
                          f"{held} bytes held)")
    check_payload(p, plane * nz, available=held if f["compression"] == 0 else 64 * held, what="SLC voxels",
                  claim=f"{nx}x{ny}x{nz} uint8")
    out = np.empty((nz, plane), dtype=np.uint8)
    size_pat = re.compile(rb"\s*(\d+)\s*X")
    for z in range(nz):
        if f["compression"] == 0:
            if pos + plane > len(blob):
                raise FormatError(f"{p}: SLC file ends in slice {z} of {nz}")
            out[z] = np.frombuffer(blob, dtype=np.uint8, count=plane, offset=pos)
            pos += plane
        elif f["compression"] == 1:
            m = size_pat.match(blob, pos)
            if m is None:
                raise FormatError(f"{p}: SLC slice {z} of {nz} has no size line")
            csize = int(m.group(1))
            start = m.end()
            if start + csize > len(blob):
                raise FormatError(f"{p}: SLC file ends in slice {z} of {nz}")
            out[z] = _slc_rle_decode(blob[start:start + csize], 0, plane, p, z)
            pos = start + csize
        else:
            raise UnsupportedFormatError(f"{p}: SLC compression {f['compression']} is not supported")
    data = out.reshape(nz, ny, nx).transpose(2, 1, 0)
    units = {0: 1000.0, 1: 1.0, 2: 1e-3, 3: 304.8, 4: 25.4}
    scale = units.get(f["unit_type"], 1.0)
    affine = _scale_affine(np.array(f["spacing"]) * scale)
    meta = {"space": "unknown", "compression": f["compression"], "unit_type": f["unit_type"]}
    return Volume(data, affine, source=str(p), format="slc", metadata=meta)


# ---------------------------------------------------------------------------------
# DICOM series (pydicom)
# ---------------------------------------------------------------------------------
# What pydicom raises on a corrupt file, besides its own InvalidDicomError.
_DICOM_ERRORS = (OSError, EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError, struct.error,
                 OverflowError)


def _dcmread(pydicom, f: Path, **kw):
    """``pydicom.dcmread`` (its warnings are collected by :func:`read_dicom_series`)."""
    return pydicom.dcmread(str(f), **kw)


def read_dicom_series(path, *, series_uid: str | None = None, spacing_rtol: float = 0.01) -> Volume:
    """Read a DICOM series: a directory of slices, or one ``.dcm`` file (and its
    directory's slices of the same series).

    Slices are sorted by the projection of ImagePositionPatient on the slice normal
    (the cross product of the ImageOrientationPatient cosines); the slice spacing
    comes from those positions, not from SliceThickness. Rescale slope and
    intercept are applied. World space is DICOM's LPS, millimetres.

    Parameters
    ----------
    path : path-like
    series_uid : str, optional
        Which series to read when the directory holds several (default: the one
        with the most slices, or the file's own series).
    spacing_rtol : float
        Relative tolerance on equal slice spacing.

    Raises
    ------
    FormatError
        Missing slices (a gap that is a multiple of the spacing), uneven spacing,
        slices of different size or orientation, duplicate positions, a file that
        is not DICOM; the message names the directory and the positions.
    UnsupportedFormatError
        Multi-frame or colour images, compressed pixel data without a decoder.
    """
    p = Path(path)
    pydicom = optional_import("pydicom", extra="scan")
    try:
        # pydicom warns about damaged elements as it parses them (lazily, so anywhere
        # below): the warnings are logged, and the checks here decide.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            vol = _read_dicom_series(p, pydicom, series_uid=series_uid, spacing_rtol=spacing_rtol)
        for w in caught:
            logger.info("%s: %s", p, w.message)
        return vol
    except (ArithmeticError, *_DICOM_ERRORS) as exc:
        # A damaged element (a bad number, a missing or short tag) in a file pydicom
        # could parse: the series is refused, naming the error.
        raise FormatError(f"{p}: damaged DICOM header or pixel data ({type(exc).__name__}: {exc})") from exc


def _read_dicom_series(p: Path, pydicom, *, series_uid, spacing_rtol) -> Volume:
    from pydicom.errors import InvalidDicomError

    if p.is_dir():
        folder, files = p, folder_files(p)
    else:
        folder, files = p.parent, folder_files(p.parent, suffixes=(".dcm",))
    headers = []
    for f in files:
        try:
            ds = _dcmread(pydicom, f, stop_before_pixels=True)
        except (InvalidDicomError, *_DICOM_ERRORS) as exc:
            if not p.is_dir() and f == p:
                raise FormatError(f"{p}: not a readable DICOM file ({exc})") from exc
            if f.suffix.lower() == ".dcm":
                raise FormatError(f"{f}: not a readable DICOM file ({exc})") from exc
            continue
        if "ImagePositionPatient" not in ds or "ImageOrientationPatient" not in ds:
            continue
        headers.append((f, ds))
    if not headers:
        raise FormatError(f"{folder}: no DICOM image slices with position and orientation")
    if series_uid is None and not p.is_dir():
        own = next((ds for f, ds in headers if f == p), None)
        if own is None:
            raise FormatError(f"{p}: not a DICOM image slice with position and orientation")
        series_uid = str(own.get("SeriesInstanceUID", ""))
    groups: dict[str, list] = {}
    for f, ds in headers:
        groups.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append((f, ds))
    if series_uid is None:
        series_uid = max(groups, key=lambda k: len(groups[k]))
        if len(groups) > 1:
            logger.info("%s holds %d series; reading %s (%d slices)", folder, len(groups), series_uid,
                        len(groups[series_uid]))
    if series_uid not in groups:
        raise InvalidInputError(f"{folder}: no series {series_uid!r}; have {sorted(groups)}")
    sl = groups[series_uid]
    ds0 = sl[0][1]
    if int(ds0.get("NumberOfFrames", 1) or 1) > 1:
        raise UnsupportedFormatError(f"{sl[0][0]}: multi-frame DICOM is not supported")
    if int(ds0.get("SamplesPerPixel", 1)) != 1:
        raise UnsupportedFormatError(f"{sl[0][0]}: colour DICOM ({ds0.SamplesPerPixel} samples) is not supported")
    iop = np.array([float(x) for x in ds0.ImageOrientationPatient])
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    rows, cols = int(ds0.Rows), int(ds0.Columns)
    for f, ds in sl:
        if int(ds.Rows) != rows or int(ds.Columns) != cols:
            raise FormatError(f"{f}: slice is {ds.Rows}x{ds.Columns}, the series is {rows}x{cols}")
        if not np.allclose([float(x) for x in ds.ImageOrientationPatient], iop, atol=1e-4):
            raise FormatError(f"{f}: slice orientation differs from the rest of the series")
    pos = np.array([[float(x) for x in ds.ImagePositionPatient] for _, ds in sl])
    z = pos @ normal
    order = np.argsort(z, kind="stable")
    sl = [sl[i] for i in order]
    pos, z = pos[order], z[order]
    n = len(sl)
    ps = [float(x) for x in ds0.get("PixelSpacing", [1.0, 1.0])]
    if n > 1:
        gaps = np.diff(z)
        if np.any(gaps <= 1e-6):
            i = int(np.argmin(gaps))
            raise FormatError(f"{folder}: two slices at the same position {z[i]:.3f} mm "
                              f"({sl[i][0].name}, {sl[i + 1][0].name})")
        step = float(np.median(gaps))
        bad = np.abs(gaps - step) > spacing_rtol * step
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            ratio = gaps[i] / step
            if abs(ratio - round(ratio)) <= spacing_rtol * ratio and round(ratio) >= 2:
                raise FormatError(
                    f"{folder}: missing slice(s): a gap of {gaps[i]:.3f} mm ({round(ratio) - 1} slice(s) of "
                    f"{step:.3f} mm) between {sl[i][0].name} at {z[i]:.3f} and {sl[i + 1][0].name} at {z[i + 1]:.3f}"
                )
            raise FormatError(
                f"{folder}: uneven slice spacing: {gaps[i]:.3f} mm between {sl[i][0].name} and "
                f"{sl[i + 1][0].name}, the series steps {step:.3f} mm (resample it first)"
            )
        kvec = (pos[-1] - pos[0]) / (n - 1)
    else:
        kvec = normal * float(ds0.get("SpacingBetweenSlices", ds0.get("SliceThickness", 1.0)) or 1.0)
    # Pixel data: [row r, column c]; our i runs along the columns (the row cosine).
    bits = int(ds0.get("BitsAllocated", 16) or 16)
    check_payload(folder, rows * cols * n * max(4, (bits + 7) // 8), available=None, what="DICOM series",
                  claim=f"{n} slices of {rows}x{cols}, {bits} bits")
    planes = []
    for f, _ in sl:
        try:
            ds = _dcmread(pydicom, f)
            px = ds.pixel_array
        except (OSError, EOFError, struct.error) as exc:
            raise FormatError(f"{f}: cannot read the pixel data ({exc})") from exc
        except (RuntimeError, NotImplementedError) as exc:
            raise UnsupportedFormatError(
                f"{f}: cannot decode pixel data with transfer syntax {ds.file_meta.TransferSyntaxUID} ({exc})"
            ) from exc
        except (AttributeError, ValueError) as exc:
            raise FormatError(f"{f}: bad or missing pixel data ({exc})") from exc
        if px.shape != (rows, cols):
            raise FormatError(f"{f}: pixel data of shape {px.shape}, expected ({rows}, {cols})")
        slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
        inter = float(ds.get("RescaleIntercept", 0.0) or 0.0)
        if slope != 1.0 or inter != 0.0:
            px = px.astype(np.float32) * np.float32(slope) + np.float32(inter)
        planes.append(px.T)
    dt = np.result_type(*[q.dtype for q in planes])
    data = np.empty((cols, rows, n), dtype=dt)
    for k, q in enumerate(planes):
        data[:, :, k] = q
    affine = np.eye(4)
    affine[:3, 0] = row * ps[1]
    affine[:3, 1] = col * ps[0]
    affine[:3, 2] = kvec
    affine[:3, 3] = pos[0]
    meta = {
        "space": "LPS",
        "modality": str(ds0.get("Modality", "")),
        "series_uid": series_uid,
        "slices": n,
    }
    return Volume(data, affine, source=str(folder if p.is_dir() else p), format="dicom", metadata=meta)


# ---------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------
def volume_kind(path) -> str:
    """The reader name for ``path``: by suffix, or ``dicom``/``tiff`` for a directory."""
    p = Path(path)
    if p.is_dir():
        names = [f.suffix.lower() for f in p.iterdir() if f.is_file()]
        if names and all(s in (".tif", ".tiff") for s in names):
            return "tiff"
        return "dicom"
    name = p.name.lower()
    for s in sorted(VOLUME_SUFFIXES, key=len, reverse=True):
        if name.endswith(s):
            return VOLUME_SUFFIXES[s]
    raise UnsupportedFormatError(
        f"{p}: unknown volume suffix; known: {', '.join(sorted(VOLUME_SUFFIXES))} or a directory"
    )


def read_volume(path, **raw_options) -> Volume:
    """Read a scalar volume, choosing the reader by suffix (a directory is a DICOM
    series or a TIFF stack).

    Parameters
    ----------
    path : path-like
    **raw_options
        For ``.raw``: ``shape``, ``dtype``, ``spacing``, ``origin``, ``byte_order``,
        ``offset``, ``order`` (see :func:`read_raw`). For TIFF: ``spacing``. For
        DICOM: ``series_uid``, ``spacing_rtol``. Options a reader does not take are
        refused.

    Returns
    -------
    Volume

    Raises
    ------
    InvalidInputError
        If the path does not exist or an option does not apply.
    FormatError, UnsupportedFormatError
        See the module docstring.
    """
    p = Path(path)
    check_input_file(p, allow_dir=True)
    kind = volume_kind(p)
    takes = {
        "nifti": (), "nrrd": (), "mhd": (), "slc": (),
        "raw": ("shape", "dtype", "spacing", "origin", "byte_order", "offset", "order"),
        "tiff": ("spacing",),
        "dicom": ("series_uid", "spacing_rtol"),
    }[kind]
    extra = sorted(k for k in raw_options if k not in takes)
    if extra:
        raise InvalidInputError(f"{p}: options {extra} do not apply to {kind} volumes")
    if kind == "raw":
        missing = [k for k in ("shape", "dtype") if k not in raw_options]
        if missing:
            raise InvalidInputError(f"{p}: a .raw volume needs {missing} (and spacing, byte_order as needed)")
    reader = {
        "nifti": read_nifti, "nrrd": read_nrrd, "mhd": read_mhd, "slc": read_slc,
        "raw": read_raw, "tiff": read_tiff, "dicom": read_dicom_series,
    }[kind]
    vol = reader(p, **raw_options)
    logger.debug("read %r", vol)
    return vol
