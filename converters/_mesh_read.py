"""Mesh file readers, one per format (STL, OBJ, PLY with strips, OFF; glTF/GLB and 3MF in
:mod:`distmap.converters._mesh_read_scene`), each to a :class:`RawMesh`.

Readers are complete or they fail: a header announcing more than the payload holds,
an index out of range, or a construct they cannot represent (Draco compression,
freeform OBJ surfaces, binary OFF) raises :class:`~distmap.errors.FormatError` or
:class:`~distmap.errors.UnsupportedFormatError` naming the file.
:func:`distmap.converters._mesh_io.load_mesh` makes the raw record a mesh.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from distmap.errors import FormatError, UnsupportedFormatError
from distmap.formats._safe_io import check_payload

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



# glTF and 3MF hold scenes (node transforms, several meshes, zip members): their own
# module, imported when such a file is read (with json, zipfile, base64 and xml.etree it
# costs 8-13 ms, paid before every STL or OBJ conversion when imported here).
def read_gltf(path: Path) -> RawMesh:
    """glTF 2.0 (``.gltf`` + buffers, or ``.glb``): :func:`distmap.converters._mesh_read_scene.read_gltf`."""
    from distmap.converters._mesh_read_scene import read_gltf as read

    return read(path)


def read_3mf(path: Path) -> RawMesh:
    """3MF core: :func:`distmap.converters._mesh_read_scene.read_3mf`."""
    from distmap.converters._mesh_read_scene import read_3mf as read

    return read(path)


#: suffix -> (format name, reader): the readers' table.
READERS = {".stl": ("stl", read_stl), ".obj": ("obj", read_obj), ".ply": ("ply", read_ply),
            ".off": ("off", read_off), ".glb": ("gltf", read_gltf), ".gltf": ("gltf", read_gltf),
            ".3mf": ("3mf", read_3mf)}
