"""NRRD (``.nrrd``, ``.nhdr`` with detached data) and MetaImage (``.mhd`` + ``.raw``/``.zraw``, ``.mha``) volumes.

Own header parsers (:func:`parse_nrrd_header`, :func:`parse_mhd_header`) that only read
text, then payload readers that check the byte count against the header. pynrrd
cannot read detached multi-file data, hence a parser of our own.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import numpy as np

from distmap.errors import FormatError, UnsupportedFormatError
from distmap.formats._safe_io import bounded_decompress, check_payload, resolve_reference
from distmap.formats.volumes.volume import Volume, _payload_to_array, _prod, _scale_affine


__all__ = ["parse_nrrd_header", "read_nrrd", "parse_mhd_header", "read_mhd"]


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
