"""TIFF stacks (tifffile), VolVis SLC files and headerless raw volumes."""

from __future__ import annotations

import re
import struct
import zlib
from pathlib import Path

import numpy as np

from distmap._deps import optional_import
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import check_payload
from distmap.formats.volumes.volume import Volume, _check_dtype, _prod, _scale_affine, folder_files


__all__ = ["read_raw", "read_tiff", "parse_slc_header", "read_slc"]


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
