"""Scene-format mesh readers: glTF/GLB (node transforms, accessors, external buffers kept
inside the file's folder) and 3MF (zip members, build items, units), each to a
:class:`~distmap.converters._mesh_read.RawMesh`.

As every reader, they are complete or they fail with a
:class:`~distmap.errors.FormatError` or :class:`~distmap.errors.UnsupportedFormatError`
naming the file.
"""

from __future__ import annotations

import base64
import json
import struct
import zipfile
import zlib
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from distmap.converters._mesh_read import RawMesh, decode_tristrips
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import check_payload, resolve_reference

__all__ = ["read_gltf", "read_3mf"]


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
