"""Mesh file readers, one per format (STL, OBJ, PLY with strips, OFF, glTF/GLB, 3MF), each to a :class:`RawMesh`.

Readers are complete or they fail: a header announcing more than the payload holds,
an index out of range, or a construct they cannot represent (Draco compression,
freeform OBJ surfaces, binary OFF) raises :class:`~distmap.errors.FormatError` or
:class:`~distmap.errors.UnsupportedFormatError` naming the file.
:func:`distmap.converters._mesh_io.load_mesh` makes the raw record a mesh.
"""

from __future__ import annotations

import base64
import json
import re
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import check_payload, resolve_reference

__all__ = ["RawMesh", "READERS", "read_stl", "read_obj", "read_off", "read_ply", "read_gltf", "read_3mf",
           "decode_tristrips"]


@dataclass(frozen=True, eq=False)
class RawMesh:
    """What a mesh reader found in a file: positions, faces, parts, unit (before :func:`load_mesh`'s checks).

    Attributes
    ----------
    vertices : (V, 3) float
        Positions in the file's units.
    triangles : (T, 3) int, optional
        The faces, when the file stores triangles; else ``flat`` and ``sizes``.
    flat, sizes : (N,) int and (P,) int, optional
        Polygons: corner indices concatenated, and corners per polygon (triangulated later).
    part_ids : (T,) or (P,) int, optional
        Part of each triangle or polygon; None: one part.
    part_names : tuple of str
        Names of the parts (empty: one part, ``mesh``).
    extra_triangles : (E, 3) int, optional
        Triangles beside the polygons (PLY triangle strips), in part 0.
    polygons, unit : int and str, optional
        Faces the file counts (STL facets; None: those read); the unit it declares (a ``UNIT_MM`` key).
    notes : tuple of str
        What the reader did beyond copying.
    """

    vertices: np.ndarray
    triangles: np.ndarray | None = None
    flat: np.ndarray | None = None
    sizes: np.ndarray | None = None
    part_ids: np.ndarray | None = None
    part_names: tuple[str, ...] = ()
    extra_triangles: np.ndarray | None = None
    polygons: int | None = None
    unit: str | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        if (self.triangles is None) == (self.flat is None) or (self.flat is None) != (self.sizes is None):
            raise ValueError("a raw mesh has triangles, or flat polygon corners with their sizes")
        object.__setattr__(self, "part_names", tuple(self.part_names))
        object.__setattr__(self, "notes", tuple(self.notes))



def _polygons_from_lists(lists) -> tuple[np.ndarray, np.ndarray]:
    sizes = np.fromiter((len(p) for p in lists), np.int64, count=len(lists))
    flat = np.fromiter((i for p in lists for i in p), np.int64, count=int(sizes.sum()))
    return flat, sizes


def decode_tristrips(indices: np.ndarray) -> np.ndarray:
    """Triangles of a strip index list with ``-1`` restarts (PLY ``tristrips``).

    Triangle ``k`` of a strip is ``(s[k], s[k+1], s[k+2])``, with the first two
    swapped for odd ``k`` so that all triangles keep the strip's orientation;
    degenerate triangles (a repeated index, used to stitch strips) are dropped.

    Returns
    -------
    (F, 3) int64
    """
    s = np.asarray(indices, np.int64).reshape(-1)
    if len(s) < 3:
        return np.zeros((0, 3), np.int64)
    # Position of each index within its strip: distance to the last restart before it.
    pos = np.arange(len(s))
    last_cut = np.maximum.accumulate(np.where(s < 0, pos, -1))
    k = pos - last_cut - 1
    i = np.arange(len(s) - 2)
    ok = (s[i] >= 0) & (s[i + 1] >= 0) & (s[i + 2] >= 0)
    i = i[ok]
    t = np.stack([s[i], s[i + 1], s[i + 2]], 1)
    odd = (k[i] & 1) == 1
    t[odd] = t[odd][:, [1, 0, 2]]
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
    return t[keep]


# -- STL ----------------------------------------------------------------------------------
_STL_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf)"
_STL_VERTEX = re.compile(rb"vertex\s+(" + _STL_FLOAT.encode() + rb")\s+(" + _STL_FLOAT.encode()
                         + rb")\s+(" + _STL_FLOAT.encode() + rb")", re.IGNORECASE)


def _weld(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Share bit-identical corners: ``(vertices, faces)`` from (3F, 3) corners."""
    p = np.ascontiguousarray(points, np.float64) + 0.0
    key = p.view(np.dtype((np.void, 24))).ravel()
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    return p[first], inv.reshape(-1, 3).astype(np.int64)


def read_stl(path: Path) -> RawMesh:
    """STL, binary or ASCII, as a raw record."""
    data = path.read_bytes()
    if len(data) >= 84:
        n = struct.unpack("<I", data[80:84])[0]
        if 84 + 50 * n == len(data):
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                                count=n, offset=84)
            v, f = _weld(rec["v"].reshape(-1, 3).astype(np.float64))
            return RawMesh(v, triangles=f, polygons=n, notes=("binary STL",))
    if data.lstrip()[:5].lower() == b"solid":
        text = data
        facets = len(re.findall(rb"\bfacet\s+normal\b", text, re.IGNORECASE))
        ends = len(re.findall(rb"\bendfacet\b", text, re.IGNORECASE))
        vs = _STL_VERTEX.findall(text)
        if facets != ends or len(vs) != 3 * facets:
            raise FormatError(
                f"{path}: ASCII STL is incomplete: {facets} facets, {ends} endfacet, "
                f"{len(vs)} vertices (expected {3 * facets})"
            )
        if not re.search(rb"\bendsolid\b", text[-1024:], re.IGNORECASE):
            raise FormatError(f"{path}: ASCII STL is truncated (no endsolid)")
        v = np.array(vs, dtype=np.float64).reshape(-1, 3) if vs else np.zeros((0, 3))
        v, f = _weld(v)
        return RawMesh(v, triangles=f, polygons=facets, notes=("ASCII STL",))
    if len(data) >= 84:
        n = struct.unpack("<I", data[80:84])[0]
        raise FormatError(
            f"{path}: not a valid STL: binary header announces {n} triangles "
            f"({84 + 50 * n} bytes) but the file has {len(data)} bytes, and it is not ASCII STL"
        )
    raise FormatError(f"{path}: not a valid STL ({len(data)} bytes)")


# -- OBJ ----------------------------------------------------------------------------------
def _bulk_rows(lines: list[str], path: Path, what: str, ncol: int) -> np.ndarray:
    """First ``ncol`` numbers of each line (after its tag), as (len(lines), ncol) float64."""
    if not lines:
        return np.zeros((0, ncol))
    toks = " ".join(lines).split()
    per = len(toks) // len(lines)
    if per * len(lines) == len(toks) and per >= ncol + 1:
        arr = np.array(toks, dtype=object).reshape(len(lines), per)
        if np.all(arr[:, 0] == arr[0, 0]):
            try:
                return arr[:, 1:ncol + 1].astype(np.float64)
            except ValueError as exc:
                raise FormatError(f"{path}: a {what} line does not hold {ncol} numbers ({exc})") from exc
    try:
        return np.array([ln.split()[1:ncol + 1] for ln in lines], dtype=np.float64).reshape(-1, ncol)
    except ValueError as exc:
        raise FormatError(f"{path}: a {what} line does not hold {ncol} numbers ({exc})") from exc


_OBJ_SLASH = re.compile(r"/\S*")


def read_obj(path: Path) -> RawMesh:
    """Wavefront OBJ (``v``, ``f``, ``o``/``g``) as a raw record."""
    from distmap.converters._kernels.mesh_io import obj_scan

    # Plain files (ASCII, decimal numbers) in one compiled pass; the rest, and every
    # error message, through the strings below. Both give the same record.
    raw = path.read_bytes()
    scan = obj_scan(raw)
    if scan is not None:
        v, flat, sizes, face_nv, other_at = scan
        other = [(i, raw[a:b].decode("ascii"), fb) for a, b, i, fb in other_at.tolist()]
    else:
        try:
            text = path.read_text(encoding="utf-8", errors="strict")
        except UnicodeDecodeError as exc:
            raise FormatError(f"{path}: not a text OBJ file ({exc.reason} at byte {exc.start})") from exc
        text = text.replace("\\\r\n", " ").replace("\\\n", " ")
        lines = text.splitlines()
        heads = np.array([ln[:2] for ln in lines], dtype="<U2")
        is_v = heads == "v "
        is_f = heads == "f "
        vlines = [lines[i] for i in np.flatnonzero(is_v)]
        flines = [lines[i] for i in np.flatnonzero(is_f)]
        # Vertices defined before each face (for negative indices) and faces before each line.
        face_nv = np.cumsum(is_v)[is_f]
        faces_before = np.cumsum(is_f) - is_f
        other = [(int(i), lines[i], int(faces_before[i])) for i in np.flatnonzero(
            ~(is_v | is_f | (heads == "vt") | (heads == "vn") | (heads == "# ") | (heads == "")))]
    parts: list[tuple[int, str]] = []  # (first face, name)
    tags_seen: dict[str, int] = {}
    have_o = any(ln.lstrip().startswith("o ") for _, ln, _ in other)
    for i, ln, before in other:
        s = ln.strip()
        if not s or s[0] == "#":
            continue
        tag, _, rest = s.partition(" ")
        if tag in ("v", "f"):
            # Indented or tab-separated statements: rare enough to refuse politely.
            raise UnsupportedFormatError(f"{path}:{i + 1}: indented or tab-separated '{tag}' lines are not supported")
        if tag == "o" or (tag == "g" and not have_o):
            parts.append((before, rest.strip() or f"part{len(parts)}"))
        elif tag in ("cstype", "curv", "curv2", "surf", "deg", "bmat", "step"):
            raise UnsupportedFormatError(f"{path}:{i + 1}: freeform geometry ({tag}) is not supported")
        else:
            tags_seen[tag] = tags_seen.get(tag, 0) + 1
    if scan is None:
        v = _bulk_rows(vlines, path, "vertex", 3)
        # Faces: drop texture/normal references, then corner counts from the 'f' tokens.
        toks = np.array(_OBJ_SLASH.sub("", " ".join(flines)).split(), dtype=object)
        is_f = toks == "f"
        starts = np.flatnonzero(is_f)
        sizes = np.diff(np.append(starts, len(toks))) - 1
        if len(sizes) and sizes.min() < 3:
            k = int(np.flatnonzero(sizes < 3)[0])
            raise FormatError(f"{path}: face {k} ({flines[k].strip()!r}) has fewer than 3 corners")
        try:
            flat = toks[~is_f].astype(np.int64)
        except ValueError as exc:
            raise FormatError(f"{path}: a face index is not an integer ({exc})") from exc
    nv_at = np.repeat(face_nv.astype(np.int64), sizes)
    if np.any(flat == 0):
        raise FormatError(f"{path}: face index 0 (OBJ indices start at 1)")
    flat = np.where(flat > 0, flat - 1, flat + nv_at)
    if len(flat) and (flat.min() < 0 or flat.max() >= len(v)):
        bad = int(np.flatnonzero((flat < 0) | (flat >= len(v)))[0])
        raise FormatError(f"{path}: a face refers to vertex {int(flat[bad]) + 1}, but the file has {len(v)}")
    part_of = np.zeros(len(sizes), np.int64)
    names = ["mesh"]
    if parts:
        firsts = [p[0] for p in parts]
        names = [p[1] for p in parts]
        part_of = np.searchsorted(np.asarray(firsts), np.arange(len(sizes)), side="right") - 1
        if len(part_of) and part_of.min() < 0:  # faces before the first 'o'
            names = ["mesh"] + names
            part_of = part_of + 1
    notes = []
    for tag in ("l", "p"):
        if tag in tags_seen:
            notes.append(f"ignored {tags_seen[tag]} {'line' if tag == 'l' else 'point'} elements")
    return RawMesh(v, flat=flat, sizes=sizes, part_ids=part_of, part_names=names, notes=notes)


# -- OFF ----------------------------------------------------------------------------------
def read_off(path: Path) -> RawMesh:
    """Object File Format (OFF, COFF, NOFF, CNOFF, STOFF) as a raw record."""
    raw = path.read_bytes()
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        if raw[:3] == b"OFF" or b"BINARY" in raw[:32]:
            raise UnsupportedFormatError(f"{path}: binary OFF is not supported") from None
        raise FormatError(f"{path}: not a text OFF file") from None
    lines = []
    for line in text.splitlines():
        s = line.split("#", 1)[0].strip()
        if s:
            lines.append(s)
    if not lines:
        raise FormatError(f"{path}: empty OFF file")
    first = lines[0].split()
    kw = first[0]
    m = re.fullmatch(r"(ST)?(C)?(N)?(4)?(n)?OFF", kw)
    if not m:
        raise FormatError(f"{path}: not an OFF file (first word {kw!r})")
    if m.group(4) or m.group(5):
        raise UnsupportedFormatError(f"{path}: {kw} (not 3-D) is not supported")
    if len(first) > 1 and first[1].upper() == "BINARY":
        raise UnsupportedFormatError(f"{path}: binary OFF is not supported")
    rest = first[1:]
    body = lines[1:]
    if len(rest) < 2:
        if not body:
            raise FormatError(f"{path}: OFF header has no counts")
        rest = body[0].split()
        body = body[1:]
    try:
        nv, nf = int(rest[0]), int(rest[1])
    except (ValueError, IndexError) as exc:
        raise FormatError(f"{path}: bad OFF counts {rest!r}") from exc
    if nv < 0 or nf < 0:
        raise FormatError(f"{path}: negative OFF counts {nv} {nf}")
    if len(body) < nv + nf:
        raise FormatError(f"{path}: OFF header announces {nv} vertices and {nf} faces, "
                          f"but only {len(body)} data lines follow")
    try:
        v = np.array([ln.split()[:3] for ln in body[:nv]], dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise FormatError(f"{path}: a vertex line does not hold three numbers ({exc})") from exc
    flines = body[nv:nv + nf]
    toks = " ".join(flines).split()
    per = len(toks) // nf if nf else 0
    flat = sizes = None
    if nf and per * nf == len(toks) and per >= 4:
        arr = np.array(toks, dtype=object).reshape(nf, per)
        try:
            n = arr[:, 0].astype(np.int64)
        except ValueError as exc:
            raise FormatError(f"{path}: bad OFF face corner count ({exc})") from exc
        if np.all(n == n[0]) and n[0] >= 3 and n[0] + 1 <= per:
            try:
                flat = arr[:, 1:1 + n[0]].astype(np.int64).reshape(-1)
            except ValueError as exc:
                raise FormatError(f"{path}: bad OFF face index ({exc})") from exc
            sizes = n
    if flat is None:
        lists = []
        for k, ln in enumerate(flines):
            t = ln.split()
            try:
                n = int(t[0])
                idx = [int(x) for x in t[1:1 + n]]
            except (ValueError, IndexError) as exc:
                raise FormatError(f"{path}: bad face {k}: {ln!r}") from exc
            if len(idx) != n or n < 3:
                raise FormatError(f"{path}: face {k} announces {n} corners but has {len(idx)} (need >= 3)")
            lists.append(idx)
        flat, sizes = _polygons_from_lists(lists)
    if len(flat) and (flat.min() < 0 or flat.max() >= nv):
        raise FormatError(f"{path}: OFF face indices must lie in [0, {nv - 1}]")
    return RawMesh(v, flat=flat, sizes=sizes)


# -- PLY ----------------------------------------------------------------------------------
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list  # (name, dtype) or (name, count dtype, item dtype)


def parse_ply_header(data: bytes, path: Path) -> tuple[str, list[_PlyElement], int]:
    """``(format, elements, payload offset)`` from the start of a PLY file."""
    if not data.startswith(b"ply"):
        raise FormatError(f"{path}: not a PLY file (no 'ply' magic)")
    end = re.search(rb"end_header\r?\n", data[:1 << 20])
    if not end:
        raise FormatError(f"{path}: PLY header has no end_header")
    fmt = None
    elements: list[_PlyElement] = []
    for raw in data[:end.start()].decode("ascii", errors="replace").splitlines()[1:]:
        t = raw.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "element":
            try:
                elements.append(_PlyElement(t[1], int(t[2]), []))
            except (IndexError, ValueError) as exc:
                raise FormatError(f"{path}: bad PLY element line {raw!r}") from exc
            if elements[-1].count < 0:
                raise FormatError(f"{path}: PLY element {t[1]} has a negative count {t[2]}")
        elif t[0] == "property":
            if not elements:
                raise FormatError(f"{path}: PLY property before any element")
            try:
                if t[1] == "list":
                    elements[-1].props.append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
                else:
                    elements[-1].props.append((t[2], _PLY_TYPES[t[1]]))
            except (KeyError, IndexError) as exc:
                raise FormatError(f"{path}: bad PLY property line {raw!r}") from exc
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FormatError(f"{path}: unknown PLY format {fmt!r}")
    # Every row takes at least its scalars' (and list counts') bytes, or two characters
    # per value in ASCII: a count the payload cannot hold is refused before any loop.
    left = len(data) - end.end()
    need = 0
    for el in elements:
        if fmt == "ascii":
            row = 2 * max(1, len(el.props))
        else:
            row = max(1, sum(np.dtype(p[1]).itemsize for p in el.props))
        need += el.count * row
    check_payload(path, need, available=left, what="PLY elements",
                  claim=", ".join(f"{el.count} {el.name}" for el in elements))
    return fmt, elements, end.end()


def _ply_binary_element(buf: memoryview, pos: int, el: _PlyElement, order: str, path: Path):
    """Read one binary element; returns (dict of arrays or list-of-arrays, new position)."""
    has_list = any(len(p) == 3 for p in el.props)
    if not has_list:
        dt = np.dtype([(p[0], order + p[1]) for p in el.props])
        need = dt.itemsize * el.count
        if pos + need > len(buf):
            raise FormatError(f"{path}: PLY element {el.name} is truncated "
                              f"({el.count} rows need {need} bytes, {len(buf) - pos} left)")
        rec = np.frombuffer(buf, dtype=dt, count=el.count, offset=pos)
        return {p[0]: rec[p[0]] for p in el.props}, pos + need
    # Fast path: every list has the length of the first row's.
    if el.count > 0:
        fields = []
        probe = pos
        ok = True
        for p in el.props:
            if len(p) == 2:
                fields.append((p[0], order + p[1]))
                probe += np.dtype(p[1]).itemsize
            else:
                if probe + np.dtype(p[1]).itemsize > len(buf):
                    ok = False
                    break
                n = int(np.frombuffer(buf, dtype=order + p[1], count=1, offset=probe)[0])
                fields.append((p[0] + "__n", order + p[1]))
                fields.append((p[0], order + p[2], (n,)))
                probe += np.dtype(p[1]).itemsize + n * np.dtype(p[2]).itemsize
        if ok:
            dt = np.dtype(fields)
            if pos + dt.itemsize * el.count <= len(buf):
                rec = np.frombuffer(buf, dtype=dt, count=el.count, offset=pos)
                lists_ok = all(
                    np.all(rec[p[0] + "__n"] == rec.dtype[p[0]].shape[0]) for p in el.props if len(p) == 3
                )
                if lists_ok:
                    out = {p[0]: rec[p[0]] for p in el.props}
                    return out, pos + dt.itemsize * el.count
    # General path: row by row.
    cols: dict[str, list] = {p[0]: [] for p in el.props}
    for _ in range(el.count):
        for p in el.props:
            if len(p) == 2:
                size = np.dtype(p[1]).itemsize
                if pos + size > len(buf):
                    raise FormatError(f"{path}: PLY element {el.name} is truncated")
                cols[p[0]].append(np.frombuffer(buf, order + p[1], 1, pos)[0])
                pos += size
            else:
                cs = np.dtype(p[1]).itemsize
                if pos + cs > len(buf):
                    raise FormatError(f"{path}: PLY element {el.name} is truncated")
                n = int(np.frombuffer(buf, order + p[1], 1, pos)[0])
                pos += cs
                isz = np.dtype(p[2]).itemsize
                if n < 0 or pos + n * isz > len(buf):
                    raise FormatError(f"{path}: PLY element {el.name} is truncated (list of {n})")
                cols[p[0]].append(np.frombuffer(buf, order + p[2], n, pos))
                pos += n * isz
    return cols, pos


def _ply_ascii_elements(text: str, elements: list[_PlyElement], path: Path) -> dict:
    toks = text.split()
    pos = 0
    out = {}
    for el in elements:
        cols: dict[str, list] = {p[0]: [] for p in el.props}
        scalar_only = all(len(p) == 2 for p in el.props)
        if scalar_only:
            n = len(el.props) * el.count
            if pos + n > len(toks):
                raise FormatError(f"{path}: PLY element {el.name} is truncated")
            a = np.array(toks[pos:pos + n], dtype=np.float64).reshape(el.count, len(el.props))
            out[el.name] = {p[0]: a[:, i] for i, p in enumerate(el.props)}
            pos += n
            continue
        for _ in range(el.count):
            for p in el.props:
                if pos >= len(toks):
                    raise FormatError(f"{path}: PLY element {el.name} is truncated")
                if len(p) == 2:
                    cols[p[0]].append(float(toks[pos]))
                    pos += 1
                else:
                    n = int(toks[pos])
                    pos += 1
                    if n < 0 or pos + n > len(toks):
                        raise FormatError(f"{path}: PLY element {el.name} is truncated")
                    cols[p[0]].append(np.array(toks[pos:pos + n], dtype=np.int64))
                    pos += n
        out[el.name] = cols
    return out


def read_ply(path: Path) -> RawMesh:
    """PLY (ASCII or binary; ``face`` lists and ``tristrips``) as a raw record."""
    data = path.read_bytes()
    fmt, elements, off = parse_ply_header(data, path)
    if fmt == "ascii":
        values = _ply_ascii_elements(data[off:].decode("ascii", errors="replace"), elements, path)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        buf = memoryview(data)
        values = {}
        pos = off
        for el in elements:
            values[el.name], pos = _ply_binary_element(buf, pos, el, order, path)
    if "vertex" not in values:
        raise FormatError(f"{path}: PLY has no vertex element")
    vx = values["vertex"]
    if not all(k in vx for k in ("x", "y", "z")):
        raise FormatError(f"{path}: PLY vertex element lacks x, y or z")
    v = np.stack([np.asarray(vx[k], np.float64) for k in ("x", "y", "z")], 1)
    flat = np.zeros(0, np.int64)
    sizes = np.zeros(0, np.int64)
    notes = []
    strips = np.zeros((0, 3), np.int64)
    if "face" in values:
        fv = values["face"]
        key = "vertex_indices" if "vertex_indices" in fv else "vertex_index" if "vertex_index" in fv else None
        if key is None:
            raise FormatError(f"{path}: PLY face element has no vertex_indices list")
        col = fv[key]
        if isinstance(col, np.ndarray) and col.ndim == 2:
            flat = col.astype(np.int64).reshape(-1)
            sizes = np.full(len(col), col.shape[1], np.int64)
        else:
            flat, sizes = _polygons_from_lists([np.asarray(c, np.int64).tolist() for c in col])
        if len(sizes) and sizes.min() < 3:
            raise FormatError(f"{path}: PLY face {int(np.argmin(sizes))} has fewer than 3 corners")
    if "tristrips" in values:
        col = values["tristrips"].get("vertex_indices")
        if col is None:
            raise FormatError(f"{path}: PLY tristrips element has no vertex_indices list")
        idx = np.concatenate([np.asarray(c, np.int64).reshape(-1) for c in col]) if len(col) else np.zeros(0, np.int64)
        strips = decode_tristrips(idx)
        notes.append(f"decoded {len(strips)} triangles from {len(col)} triangle strips")
    others = [e.name for e in elements if e.name not in ("vertex", "face", "tristrips") and e.count]
    if others:
        notes.append(f"ignored PLY elements {others}")
    return RawMesh(v, flat=flat, sizes=sizes, extra_triangles=strips, notes=notes)


# -- glTF ---------------------------------------------------------------------------------
_GLTF_COMPONENT = {5120: "i1", 5121: "u1", 5122: "i2", 5123: "u2", 5125: "u4", 5126: "f4"}
_GLTF_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _gltf_load(path: Path) -> tuple[dict, bytes | None]:
    data = path.read_bytes()
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise FormatError(f"{path}: truncated GLB header")
        _, version, length = struct.unpack("<4sII", data[:12])
        if version != 2:
            raise UnsupportedFormatError(f"{path}: GLB version {version} (only 2 is supported)")
        if length > len(data):
            raise FormatError(f"{path}: GLB announces {length} bytes, file has {len(data)}")
        pos = 12
        js = None
        binchunk = None
        while pos + 8 <= length:
            clen, ctype = struct.unpack("<II", data[pos:pos + 8])
            chunk = data[pos + 8:pos + 8 + clen]
            if len(chunk) != clen:
                raise FormatError(f"{path}: truncated GLB chunk")
            if ctype == 0x4E4F534A:
                js = chunk
            elif ctype == 0x004E4942 and binchunk is None:
                binchunk = chunk
            pos += 8 + clen  # chunk lengths are padded to 4 bytes by the writer
        if js is None:
            raise FormatError(f"{path}: GLB has no JSON chunk")
        text = js
    else:
        text = data
        binchunk = None
    try:
        doc = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: glTF JSON does not parse ({exc})") from exc
    if not isinstance(doc, dict) or "asset" not in doc:
        raise FormatError(f"{path}: not a glTF document (no asset)")
    return doc, binchunk


def _gltf_buffers(doc: dict, binchunk: bytes | None, path: Path) -> list[bytes]:
    out = []
    for i, b in enumerate(doc.get("buffers", [])):
        uri = b.get("uri")
        if uri is None:
            if binchunk is None:
                raise FormatError(f"{path}: buffer {i} refers to a missing GLB binary chunk")
            data = binchunk
        elif isinstance(uri, str) and uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1])
            except (ValueError, IndexError) as exc:
                raise FormatError(f"{path}: buffer {i} has a bad data URI") from exc
        else:
            from urllib.parse import unquote

            if not isinstance(uri, str):
                raise FormatError(f"{path}: buffer {i} uri is not a string")
            # Only a file inside the glTF's own folder (symlinks followed) may be read.
            p = resolve_reference(path, unquote(uri), what=f"buffer {i} uri")
            length = b.get("byteLength", 0)
            if not isinstance(length, int) or length < 0:
                raise FormatError(f"{path}: buffer {i} has a bad byteLength {length!r}")
            check_payload(path, length, available=p.stat().st_size, what=f"buffer {i} ({uri!r})")
            data = p.read_bytes()
        if len(data) < b.get("byteLength", 0):
            raise FormatError(f"{path}: buffer {i} holds {len(data)} bytes, expected {b['byteLength']}")
        out.append(data)
    return out


def _gltf_accessor(doc, buffers, index, path) -> np.ndarray:
    try:
        acc = doc["accessors"][index]
    except (KeyError, IndexError, TypeError) as exc:
        raise FormatError(f"{path}: accessor {index} does not exist") from exc
    if "sparse" in acc:
        raise UnsupportedFormatError(f"{path}: sparse accessor {index} is not supported")
    comp = _GLTF_COMPONENT.get(acc.get("componentType"))
    width = _GLTF_WIDTH.get(acc.get("type"))
    count = int(acc.get("count", 0))
    if comp is None or width is None:
        raise FormatError(f"{path}: accessor {index} has a bad type")
    if "bufferView" not in acc:
        return np.zeros((count, width), comp)
    view = doc["bufferViews"][acc["bufferView"]]
    data = buffers[view["buffer"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    item = np.dtype("<" + comp).itemsize * width
    stride = view.get("byteStride") or item
    end = start + stride * (count - 1) + item if count else start
    if end > view.get("byteOffset", 0) + view["byteLength"] or end > len(data):
        raise FormatError(f"{path}: accessor {index} runs past its buffer view")
    raw = np.frombuffer(data, dtype=np.uint8, count=end - start, offset=start)
    if stride == item:
        arr = raw.view("<" + comp).reshape(count, width)
    else:
        arr = np.lib.stride_tricks.as_strided(raw, shape=(count, item), strides=(stride, 1)).copy()
        arr = arr.view("<" + comp).reshape(count, width)
    return arr


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # column-major
    m = np.eye(4)
    s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    r = _quat_matrix(np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64))
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def read_gltf(path: Path) -> RawMesh:
    """glTF 2.0 (``.gltf`` + buffers, or ``.glb``): every mesh node of the scene, transformed."""
    doc, binchunk = _gltf_load(path)
    try:
        return _read_gltf(path, doc, binchunk)
    except (KeyError, IndexError, TypeError, AttributeError, ValueError) as exc:
        if isinstance(exc, (FormatError, InvalidInputError)):
            raise
        # The JSON parsed but is not the glTF structure (a missing index, a wrong type):
        # refused naming the file, whatever the lookup that failed.
        raise FormatError(f"{path}: malformed glTF document ({type(exc).__name__}: {exc})") from exc


def _read_gltf(path: Path, doc: dict, binchunk) -> RawMesh:
    required = set(doc.get("extensionsRequired", []))
    if required:
        raise UnsupportedFormatError(f"{path}: required glTF extensions {sorted(required)} are not supported")
    buffers = _gltf_buffers(doc, binchunk, path)
    meshes = doc.get("meshes", [])
    nodes = doc.get("nodes", [])
    # Instances: (mesh index, world matrix, name) by walking the scene graph.
    instances = []
    if nodes:
        scenes = doc.get("scenes", [])
        if scenes:
            roots = scenes[doc.get("scene", 0)].get("nodes", [])
        else:
            children = {c for n in nodes for c in n.get("children", [])}
            roots = [i for i in range(len(nodes)) if i not in children]
        stack = [(r, np.eye(4), 0) for r in roots]
        while stack:
            i, parent, depth = stack.pop()
            if depth > 1000:
                raise FormatError(f"{path}: glTF node hierarchy is cyclic or too deep")
            node = nodes[i]
            world = parent @ _node_matrix(node)
            if "mesh" in node:
                name = node.get("name") or meshes[node["mesh"]].get("name") or f"node{i}"
                instances.append((node["mesh"], world, name))
            for c in node.get("children", []):
                stack.append((c, world, depth + 1))
    else:
        instances = [(i, np.eye(4), m.get("name") or f"mesh{i}") for i, m in enumerate(meshes)]
    verts, faces, part_of, names, notes = [], [], [], [], []
    base = 0
    skipped = 0
    strips = 0
    for mi, world, name in sorted(instances, key=lambda t: t[2]):
        tri_count = 0
        for prim in meshes[mi].get("primitives", []):
            mode = prim.get("mode", 4)
            if mode in (0, 1, 2, 3):
                skipped += 1
                continue
            if "POSITION" not in prim.get("attributes", {}):
                raise FormatError(f"{path}: a primitive of mesh {mi} has no POSITION")
            pos = _gltf_accessor(doc, buffers, prim["attributes"]["POSITION"], path).astype(np.float64)
            if pos.shape[1] != 3:
                raise FormatError(f"{path}: POSITION of mesh {mi} is not VEC3")
            if "indices" in prim:
                idx = _gltf_accessor(doc, buffers, prim["indices"], path).reshape(-1).astype(np.int64)
            else:
                idx = np.arange(len(pos), dtype=np.int64)
            if len(idx) and (idx.min() < 0 or idx.max() >= len(pos)):
                raise FormatError(f"{path}: indices of mesh {mi} out of range")
            if mode == 4:
                if len(idx) % 3:
                    raise FormatError(f"{path}: triangle indices of mesh {mi} are not a multiple of 3")
                tri = idx.reshape(-1, 3)
            elif mode == 5:
                tri = decode_tristrips(idx)
                strips += 1
            else:
                tri = np.stack([np.full(max(len(idx) - 2, 0), idx[0] if len(idx) else 0),
                                idx[1:-1], idx[2:]], 1) if len(idx) >= 3 else np.zeros((0, 3), np.int64)
                strips += 1
            p = pos @ world[:3, :3].T + world[:3, 3]
            if np.linalg.det(world[:3, :3]) < 0:
                tri = tri[:, ::-1]  # a mirroring transform flips the winding
            verts.append(p)
            faces.append(tri + base)
            base += len(p)
            tri_count += len(tri)
        if tri_count:
            names.append(name)
            part_of.append(np.full(tri_count, len(names) - 1, np.int64))
    if skipped:
        notes.append(f"ignored {skipped} point or line primitives")
    if strips:
        notes.append(f"decoded {strips} strip or fan primitives")
    notes.append(f"{len(names)} mesh instances with node transforms applied")
    v = np.concatenate(verts) if verts else np.zeros((0, 3))
    f = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    pid = np.concatenate(part_of) if part_of else np.zeros(0, np.int64)
    return RawMesh(v, triangles=f, part_ids=pid, part_names=names, notes=notes, unit="m")


# -- 3MF ----------------------------------------------------------------------------------
_NS3MF = "{http://schemas.microsoft.com/3dmanufacturing/core/2015/02}"
#: 3MF unit names -> distmap.units keys.
_UNITS_3MF = {"micron": "um", "millimeter": "mm", "centimeter": "cm", "inch": "in", "foot": "ft", "meter": "m"}


def _matrix_3mf(text: str | None, path: Path) -> np.ndarray:
    m = np.eye(4)
    if text:
        try:
            a = np.array(text.split(), np.float64)
        except ValueError as exc:
            raise FormatError(f"{path}: bad 3MF transform {text!r}") from exc
        if a.size != 12:
            raise FormatError(f"{path}: 3MF transform needs 12 numbers, got {a.size}")
        # 3MF multiplies row vectors: [x y z 1] @ M with M 4x3 given row by row.
        m[:3, :3] = a[:9].reshape(3, 3).T
        m[:3, 3] = a[9:12]
    return m


def _zip_member(zf: zipfile.ZipFile, name: str, path: Path) -> bytes:
    """One member of a 3MF archive, its announced size checked first (zip bombs) and
    its CRC by :mod:`zipfile`."""
    info = zf.getinfo(name)
    check_payload(path, info.file_size, available=info.compress_size, compressed=info.compress_type != 0,
                  what=f"3MF part {name}")
    try:
        return zf.read(info)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
        raise FormatError(f"{path}: 3MF part {name} is corrupt ({exc})") from exc


def read_3mf(path: Path) -> RawMesh:
    """3MF core: every build item's objects (mesh or components), transformed."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise FormatError(f"{path}: not a 3MF file (not a zip archive)") from exc
    with zf:
        names = zf.namelist()
        model_name = None
        if "_rels/.rels" in names:
            try:
                rels = ElementTree.fromstring(_zip_member(zf, "_rels/.rels", path))
            except ElementTree.ParseError as exc:
                raise FormatError(f"{path}: 3MF relationships XML does not parse ({exc})") from exc
            for r in rels:
                if r.get("Type", "").endswith("/3dmodel"):
                    model_name = r.get("Target", "").lstrip("/")
        if model_name is None or model_name not in names:
            cand = [n for n in names if n.lower().endswith(".model")]
            if not cand:
                raise FormatError(f"{path}: 3MF archive has no .model part")
            model_name = cand[0]
        try:
            root = ElementTree.fromstring(_zip_member(zf, model_name, path))
        except ElementTree.ParseError as exc:
            raise FormatError(f"{path}: 3MF model XML does not parse ({exc})") from exc
    if root.tag != _NS3MF + "model":
        raise FormatError(f"{path}: 3MF root element is {root.tag!r}, not model")
    required = root.get("requiredextensions", "").split()
    if required:
        raise UnsupportedFormatError(f"{path}: 3MF required extensions {required} are not supported")
    unit = root.get("unit", "millimeter")
    objects = {}
    res = root.find(_NS3MF + "resources")
    if res is None:
        raise FormatError(f"{path}: 3MF model has no resources")
    for obj in res.findall(_NS3MF + "object"):
        oid = obj.get("id")
        mesh = obj.find(_NS3MF + "mesh")
        comps = obj.find(_NS3MF + "components")
        if mesh is not None:
            vs = mesh.find(_NS3MF + "vertices")
            ts = mesh.find(_NS3MF + "triangles")
            try:
                v = np.array([[float(e.get("x")), float(e.get("y")), float(e.get("z"))]
                              for e in (vs if vs is not None else [])], np.float64).reshape(-1, 3)
                t = np.array([[int(e.get("v1")), int(e.get("v2")), int(e.get("v3"))]
                              for e in (ts if ts is not None else [])], np.int64).reshape(-1, 3)
            except (TypeError, ValueError) as exc:
                raise FormatError(f"{path}: 3MF object {oid} has a bad vertex or triangle") from exc
            if len(t) and (t.min() < 0 or t.max() >= len(v)):
                raise FormatError(f"{path}: 3MF object {oid} has triangle indices out of range")
            objects[oid] = ("mesh", v, t, obj.get("name") or f"object{oid}")
        elif comps is not None:
            lst = []
            for c in comps.findall(_NS3MF + "component"):
                if any(k.endswith("}path") for k in c.attrib):
                    raise UnsupportedFormatError(f"{path}: 3MF components in other model parts are not supported")
                lst.append((c.get("objectid"), _matrix_3mf(c.get("transform"), path)))
            objects[oid] = ("components", lst, None, obj.get("name") or f"object{oid}")
    build = root.find(_NS3MF + "build")
    if build is None:
        raise FormatError(f"{path}: 3MF model has no build")
    verts, faces, part_of, pnames = [], [], [], []
    base = 0

    def emit(oid, m, depth, name):
        nonlocal base
        if depth > 64:
            raise FormatError(f"{path}: 3MF components nest too deep (cycle?)")
        if oid not in objects:
            raise FormatError(f"{path}: 3MF refers to missing object {oid}")
        kind, a, b, _ = objects[oid]
        count = 0
        if kind == "mesh":
            p = a @ m[:3, :3].T + m[:3, 3]
            t = b[:, ::-1] if np.linalg.det(m[:3, :3]) < 0 else b
            verts.append(p)
            faces.append(t + base)
            base += len(p)
            count += len(t)
        else:
            for cid, cm in a:
                count += emit(cid, m @ cm, depth + 1, name)
        return count

    for item in build.findall(_NS3MF + "item"):
        oid = item.get("objectid")
        if any(k.endswith("}path") for k in item.attrib):
            raise UnsupportedFormatError(f"{path}: 3MF build items in other model parts are not supported")
        name = objects.get(oid, (None, None, None, f"object{oid}"))[3]
        n = emit(oid, _matrix_3mf(item.get("transform"), path), 0, name)
        if n:
            pnames.append(name)
            part_of.append(np.full(n, len(pnames) - 1, np.int64))
    v = np.concatenate(verts) if verts else np.zeros((0, 3))
    f = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    pid = np.concatenate(part_of) if part_of else np.zeros(0, np.int64)
    if unit not in _UNITS_3MF:
        raise FormatError(f"{path}: unknown 3MF unit {unit!r}; known: {', '.join(_UNITS_3MF)}")
    return RawMesh(v, triangles=f, part_ids=pid, part_names=pnames, unit=_UNITS_3MF[unit],
                   notes=(f"3MF unit {unit}",))


#: suffix -> (format name, reader): the readers' table.
READERS = {".stl": ("stl", read_stl), ".obj": ("obj", read_obj), ".ply": ("ply", read_ply),
            ".off": ("off", read_off), ".glb": ("gltf", read_gltf), ".gltf": ("gltf", read_gltf),
            ".3mf": ("3mf", read_3mf)}
