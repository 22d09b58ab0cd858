"""Mesh readers: every format round-trips a known mesh; incomplete files are refused."""

from __future__ import annotations

import base64
import json
import struct
import zipfile

import numpy as np
import pytest

from distmap.converters._mesh_io import load_mesh, triangulate
from distmap.converters.mesh import convert_file
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError

# A unit cube as 8 vertices, 6 quads and 12 triangles (outward).
CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
CUBE_Q = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
CUBE_T = np.concatenate([CUBE_Q[:, [0, 1, 2]], CUBE_Q[:, [0, 2, 3]]])


def signed_volume(v, f):
    p = v[f]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6)


def corner_sets(v, f):
    """Triangles as sorted tuples of rounded corner positions (order and indexing free)."""
    return sorted(tuple(sorted(map(tuple, np.round(v[t], 9)))) for t in f)


def assert_same_surface(mesh, v, f):
    assert corner_sets(mesh.vertices, mesh.faces) == corner_sets(v, f)
    assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(signed_volume(v, f))


# -- STL ----------------------------------------------------------------------------------
def write_binary_stl(path, v, f, count=None):
    p = v[f].astype("<f4")
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    rec = np.zeros(len(f), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"], rec["v"] = n, p
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(f) if count is None else count) + rec.tobytes())


def write_ascii_stl(path, v, f):
    lines = ["solid cube"]
    for t in f:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v[t]]
        lines += ["    endloop", "  endfacet"]
    path.write_text("\n".join(lines + ["endsolid cube", ""]))


def test_stl_binary_and_ascii_read_the_same_welded_mesh(tmp_path):
    write_binary_stl(tmp_path / "b.stl", CUBE_V, CUBE_T)
    write_ascii_stl(tmp_path / "a.stl", CUBE_V, CUBE_T)
    for name in ("a.stl", "b.stl"):
        m = load_mesh(tmp_path / name)
        assert len(m.vertices) == 8 and len(m.faces) == 12  # corners welded
        assert_same_surface(m, CUBE_V, CUBE_T)
        assert m.format == "stl" and m.polygons == 12


@pytest.mark.parametrize("damage, match", [
    ("truncate", "announces 12 triangles"),
    ("count", "announces 13 triangles"),
    ("garbage", "not a valid STL"),
    ("ascii-cut", "incomplete|truncated"),
], ids=str)
def test_stl_incomplete_is_refused_naming_the_file(tmp_path, damage, match):
    p = tmp_path / "bad.stl"
    if damage == "truncate":
        write_binary_stl(p, CUBE_V, CUBE_T)
        p.write_bytes(p.read_bytes()[:-20])
    elif damage == "count":
        write_binary_stl(p, CUBE_V, CUBE_T, count=13)
    elif damage == "garbage":
        p.write_bytes(np.random.default_rng(0).integers(0, 255, 1000, dtype=np.uint8).tobytes())
    else:
        write_ascii_stl(p, CUBE_V, CUBE_T)
        p.write_text(p.read_text()[:-200])
    with pytest.raises(FormatError, match=f"bad.stl.*({match})"):
        load_mesh(p)


# -- OBJ ----------------------------------------------------------------------------------
def test_obj_quads_polygons_negative_indices_and_parts(tmp_path):
    # Two objects: the cube as quads (with v/vt/vn references), and an L-shaped hexagon
    # written with negative indices, which ear clipping must not cut across its notch.
    hexa = np.array([[0, 0, 5], [2, 0, 5], [2, 1, 5], [1, 1, 5], [1, 2, 5], [0, 2, 5]], float)
    lines = ["# test", "mtllib x.mtl", "o cube"]
    lines += [f"v {x} {y} {z}" for x, y, z in CUBE_V]
    lines += ["vt 0 0", "vn 0 0 1"]
    lines += ["f " + " ".join(f"{i + 1}/1/1" for i in q) for q in CUBE_Q]
    lines += ["o ell"] + [f"v {x} {y} {z}" for x, y, z in hexa]
    lines += ["f -6 -5 -4 -3 -2 -1", "l 1 2"]
    (tmp_path / "m.obj").write_text("\n".join(lines) + "\n")
    m = load_mesh(tmp_path / "m.obj")
    assert m.part_names == ("cube", "ell") and m.polygons == 7
    assert len(m.faces) == 12 + 4
    cube = m.part(0)
    assert signed_volume(*cube) == pytest.approx(1.0)
    hv, hf = m.part(1)
    area = 0.5 * np.linalg.norm(np.cross(hv[hf[:, 1]] - hv[hf[:, 0]], hv[hf[:, 2]] - hv[hf[:, 0]]), axis=1)
    assert area.sum() == pytest.approx(3.0)  # the L's area: no triangle spans the notch
    assert any("triangulated 7" in n for n in m.notes) and any("line" in n for n in m.notes)


@pytest.mark.parametrize("text, match", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "refers to vertex 4, but the file has 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "fewer than 3 corners"),
    ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", "does not hold 3 numbers"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "not an integer"),
    ("v 0 0 0\nv 1 0 0\n", "no faces"),
    ("cstype bspline\nv 0 0 0\n", "freeform"),
], ids=["out-of-range", "zero", "short-face", "short-vertex", "bad-index", "no-faces", "freeform"])
def test_obj_bad_files_are_refused(tmp_path, text, match):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(FormatError, match=f"bad.obj.*{match}"):
        load_mesh(p)


def test_obj_that_is_binary_is_refused(tmp_path):
    p = tmp_path / "bin.obj"
    p.write_bytes(b"\xff\xfe\x00\x81" * 100)
    with pytest.raises(FormatError, match="bin.obj: not a text OBJ"):
        load_mesh(p)


# -- OFF ----------------------------------------------------------------------------------
def test_off_and_coff_with_colours(tmp_path):
    body = [f"{x} {y} {z}" for x, y, z in CUBE_V]
    (tmp_path / "a.off").write_text("OFF\n# c\n8 6 12\n" + "\n".join(body) + "\n"
                                    + "\n".join("4 " + " ".join(map(str, q)) for q in CUBE_Q) + "\n")
    (tmp_path / "b.off").write_text("COFF 8 6 0\n" + "\n".join(b + " 255 0 0 255" for b in body) + "\n"
                                    + "\n".join("4 " + " ".join(map(str, q)) + " 1 0 0" for q in CUBE_Q) + "\n")
    for name in ("a.off", "b.off"):
        m = load_mesh(tmp_path / name)
        assert len(m.faces) == 12 and signed_volume(m.vertices, m.faces) == pytest.approx(1.0)


@pytest.mark.parametrize("text, match, exc", [
    ("OFF\n8 6 0\n0 0 0\n", "announces 8 vertices and 6 faces", FormatError),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", r"must lie in \[0, 2\]", FormatError),
    ("PLY\n", "not an OFF file", FormatError),
    ("4OFF\n1 0 0\n0 0 0 0\n", "not 3-D", UnsupportedFormatError),
    ("OFF BINARY\n", "binary OFF", UnsupportedFormatError),
], ids=["truncated", "index", "magic", "4d", "binary"])
def test_off_bad_files_are_refused(tmp_path, text, match, exc):
    p = tmp_path / "bad.off"
    p.write_text(text)
    with pytest.raises(exc, match=f"bad.off.*{match}"):
        load_mesh(p)


# -- PLY ----------------------------------------------------------------------------------
def write_ply(path, v, faces=None, strips=None, fmt="binary_little_endian", count_type="uchar"):
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    head = ["ply", f"format {fmt} 1.0", "comment test", f"element vertex {len(v)}",
            "property float x", "property float y", "property float z", "property uchar red"]
    if faces is not None:
        head += [f"element face {len(faces)}", f"property list {count_type} int vertex_indices"]
    if strips is not None:
        head += ["element tristrips 1", "property list int int vertex_indices"]
    head += ["end_header"]
    out = ("\n".join(head) + "\n").encode()
    ct = {"uchar": "u1", "int": "i4"}[count_type]
    if order is None:
        body = [f"{x} {y} {z} 7" for x, y, z in v]
        body += [f"{len(p)} " + " ".join(map(str, p)) for p in (faces or [])]
        if strips is not None:
            body += [f"{len(strips)} " + " ".join(map(str, strips))]
        return path.write_bytes(out + ("\n".join(body) + "\n").encode())
    rec = np.zeros(len(v), dtype=[("x", order + "f4"), ("y", order + "f4"), ("z", order + "f4"), ("r", "u1")])
    rec["x"], rec["y"], rec["z"] = v.T
    out += rec.tobytes()
    for p in faces or []:
        out += np.array([len(p)], order + ct).tobytes() + np.asarray(p, order + "i4").tobytes()
    if strips is not None:
        out += np.array([len(strips)], order + "i4").tobytes() + np.asarray(strips, order + "i4").tobytes()
    path.write_bytes(out)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"], ids=str)
def test_ply_faces_in_every_encoding(tmp_path, fmt):
    mixed = [list(q) for q in CUBE_Q[:3]] + [list(t) for t in CUBE_T[[3, 4, 5, 9, 10, 11]]]  # quads, triangles
    write_ply(tmp_path / "m.ply", CUBE_V, faces=mixed, fmt=fmt)
    m = load_mesh(tmp_path / "m.ply")
    assert len(m.faces) == 12 and signed_volume(m.vertices, m.faces) == pytest.approx(1.0)
    write_ply(tmp_path / "t.ply", CUBE_V, faces=[list(t) for t in CUBE_T], fmt=fmt, count_type="int")
    assert_same_surface(load_mesh(tmp_path / "t.ply"), CUBE_V, CUBE_T)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"], ids=str)
def test_ply_triangle_strips_are_decoded(tmp_path, fmt):
    # The cube's side band as one strip, the two caps as two more after restarts.
    strips = [1, 0, 5, 4, 7, 6, 3, 2, 1, 0, -1, 0, 2, 4, 6, -1, 1, 5, 3, 7]
    write_ply(tmp_path / "s.ply", CUBE_V, strips=strips, fmt=fmt)
    m = load_mesh(tmp_path / "s.ply")
    assert len(m.faces) == 12
    assert any("triangle strips" in n for n in m.notes)
    edges = np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]]), 1)
    _, ec = np.unique(edges, axis=0, return_counts=True)
    assert np.all(ec == 2)  # closed
    assert signed_volume(m.vertices, m.faces) == pytest.approx(1.0)  # orientation kept


@pytest.mark.parametrize("damage, match", [
    ("truncate", "truncated"), ("magic", "not a PLY"), ("noend", "end_header"),
    ("format", "unknown PLY format"), ("novertex", "lacks x, y or z"),
], ids=str)
def test_ply_bad_files_are_refused(tmp_path, damage, match):
    p = tmp_path / "bad.ply"
    write_ply(p, CUBE_V, faces=[list(t) for t in CUBE_T])
    data = p.read_bytes()
    if damage == "truncate":
        data = data[:-7]
    elif damage == "magic":
        data = b"plx" + data[3:]
    elif damage == "noend":
        data = data.replace(b"end_header", b"end_headxr")
    elif damage == "format":
        data = data.replace(b"binary_little_endian", b"binary_middle_endian")
    else:
        data = data.replace(b"property float z", b"property float w")
    p.write_bytes(data)
    with pytest.raises(FormatError, match=f"bad.ply.*{match}"):
        load_mesh(p)


def test_igea_triangle_strips_decode_completely(data_dir):
    m = load_mesh(data_dir / "meshes/classic/igea_tristrips.ply")
    assert len(m.faces) == 268_686 and len(m.vertices) == 134_345


@pytest.mark.parametrize("name, faces", [
    ("broken/suzanne.obj", 968), ("broken/cube_40k_grid_internal_faces.obj", 96_000),
    ("classic/bob_small.ply", 500), ("classic/fandisk.off", 14_454),
    ("broken/two_cubes_shared_edge.stl", 24),
], ids=lambda x: str(x).split("/")[-1])
def test_shared_meshes_read_with_their_documented_counts(data_dir, name, faces):
    assert len(load_mesh(data_dir / "meshes" / name).faces) == faces


# -- glTF ---------------------------------------------------------------------------------
def gltf_document(v, f, nodes, scenes=True, extra=None):
    pos = v.astype("<f4").tobytes()
    idx = f.astype("<u4").tobytes()
    blob = pos + idx
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
                        {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(v), "type": "VEC3"},
                      {"bufferView": 1, "componentType": 5125, "count": f.size, "type": "SCALAR"}],
        "meshes": [{"name": "cube", "primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": nodes,
    }
    if scenes:
        doc["scenes"] = [{"nodes": [0]}]
        doc["scene"] = 0
    doc.update(extra or {})
    return doc, blob


def write_gltf(path, doc, blob):
    doc = json.loads(json.dumps(doc))
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    path.write_text(json.dumps(doc))


def write_glb(path, doc, blob):
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)


NODES = [
    {"name": "root", "translation": [10.0, 0.0, 0.0], "children": [1, 2]},
    # 90 degrees about z, then scale 2 (column-major matrix form)
    {"name": "turned", "mesh": 0, "rotation": [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], "scale": [2.0, 2.0, 2.0]},
    {"name": "mirrored", "mesh": 0, "matrix": [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 5, 0, 1]},
]


@pytest.mark.parametrize("container", ["gltf", "glb"], ids=str)
def test_gltf_node_transforms_are_applied(tmp_path, container):
    doc, blob = gltf_document(CUBE_V, CUBE_T, NODES)
    p = tmp_path / f"scene.{container}"
    (write_gltf if container == "gltf" else write_glb)(p, doc, blob)
    m = load_mesh(p)
    assert m.part_names == ("mirrored", "turned") and len(m.faces) == 24
    tv, tf = m.part(m.part_names.index("turned"))
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    want = (2 * CUBE_V) @ rot.T + [10, 0, 0]
    assert corner_sets(tv, tf) == corner_sets(want, CUBE_T)
    assert signed_volume(tv, tf) == pytest.approx(8.0)
    mv, mf = m.part(m.part_names.index("mirrored"))
    assert signed_volume(mv, mf) == pytest.approx(1.0)  # the mirror flips winding back outward
    assert np.allclose(mv.min(0), [9.0, 5.0, 0.0])


@pytest.mark.parametrize("damage, match, exc", [
    ("draco", "KHR_draco_mesh_compression", UnsupportedFormatError),
    ("short-buffer", "runs past", FormatError),
    ("no-position", "no POSITION", FormatError),
    ("bad-json", "does not parse", FormatError),
    ("glb-truncated", "announces", FormatError),
], ids=str)
def test_gltf_bad_files_are_refused(tmp_path, damage, match, exc):
    doc, blob = gltf_document(CUBE_V, CUBE_T, NODES)
    p = tmp_path / "bad.gltf"
    if damage == "draco":
        doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    elif damage == "short-buffer":
        doc["accessors"][1]["count"] = 999
    elif damage == "no-position":
        doc["meshes"][0]["primitives"][0]["attributes"] = {"NORMAL": 0}
    if damage == "bad-json":
        p.write_text("{not json")
    elif damage == "glb-truncated":
        p = tmp_path / "bad.glb"
        write_glb(p, doc, blob)
        p.write_bytes(p.read_bytes()[:-40])
    else:
        write_gltf(p, doc, blob)
    with pytest.raises(exc, match=f"bad.gl.*{match}"):
        load_mesh(p)


# -- 3MF ----------------------------------------------------------------------------------
def write_3mf(path, v, f, transform="1 0 0 0 1 0 0 0 1 5 0 0", components=False):
    verts = "".join(f'<vertex x="{x}" y="{y}" z="{z}"/>' for x, y, z in v)
    tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in f)
    objs = f'<object id="1" type="model" name="cube"><mesh><vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>'
    item = '<item objectid="1" transform="' + transform + '"/>'
    if components:
        objs += ('<object id="2" type="model" name="pair"><components><component objectid="1"/>'
                 '<component objectid="1" transform="1 0 0 0 1 0 0 0 1 0 3 0"/></components></object>')
        item = '<item objectid="2"/>'
    model = ('<?xml version="1.0" encoding="UTF-8"?><model unit="millimeter" xml:lang="en-US" '
             'xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02">'
             f"<resources>{objs}</resources><build>{item}</build></model>")
    rels = ('<?xml version="1.0" encoding="UTF-8"?><Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
            '<Relationship Target="/3D/3dmodel.model" Id="rel0" Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("[Content_Types].xml", "<Types/>")
        z.writestr("_rels/.rels", rels)
        z.writestr("3D/3dmodel.model", model)


def test_3mf_build_transforms_and_components(tmp_path):
    write_3mf(tmp_path / "a.3mf", CUBE_V, CUBE_T)
    m = load_mesh(tmp_path / "a.3mf")
    assert_same_surface(m, CUBE_V + [5, 0, 0], CUBE_T)
    assert m.part_names == ("cube",) and any("millimeter" in n for n in m.notes)
    write_3mf(tmp_path / "b.3mf", CUBE_V, CUBE_T, components=True)
    m = load_mesh(tmp_path / "b.3mf")
    assert len(m.faces) == 24 and signed_volume(m.vertices, m.faces) == pytest.approx(2.0)
    assert m.vertices[:, 1].max() == pytest.approx(4.0)


@pytest.mark.parametrize("damage, match", [
    ("zip", "not a zip"), ("index", "out of range"), ("transform", "12 numbers"),
], ids=str)
def test_3mf_bad_files_are_refused(tmp_path, damage, match):
    p = tmp_path / "bad.3mf"
    if damage == "zip":
        p.write_bytes(b"PK not really")
    elif damage == "index":
        write_3mf(p, CUBE_V, CUBE_T + 1)
    else:
        write_3mf(p, CUBE_V, CUBE_T, transform="1 0 0")
    with pytest.raises(FormatError, match=f"bad.3mf.*{match}"):
        load_mesh(p)


# -- loader and converter front door ------------------------------------------------------
def test_load_mesh_checks_path_suffix_and_scale(tmp_path):
    with pytest.raises(InvalidInputError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "x.dxf").write_text("0")
    with pytest.raises(InvalidInputError, match="unknown mesh suffix '.dxf'"):
        load_mesh(tmp_path / "x.dxf")
    write_binary_stl(tmp_path / "c.stl", CUBE_V, CUBE_T)
    with pytest.raises(InvalidInputError, match="scale must be a finite positive"):
        load_mesh(tmp_path / "c.stl", scale=-1)
    m = load_mesh(tmp_path / "c.stl", scale=0.001)
    assert m.vertices.max() == pytest.approx(0.001) and "scaled by 0.001" in m.notes


def test_triangulate_quads_choose_the_inner_diagonal():
    # A dart (non-convex quad): only the diagonal 1-3 keeps both halves inside.
    v = np.array([[0, 0, 0], [2, 1, 0], [0, 2, 0], [0.5, 1, 0]], float)
    f, src, split = triangulate(np.array([0, 1, 2, 3]), np.array([4]), v)
    assert split == 1 and sorted(map(sorted, f.tolist())) == [[0, 1, 3], [1, 2, 3]]


def test_convert_file_default_resolution_and_metadata(tmp_path):
    write_binary_stl(tmp_path / "c.stl", CUBE_V * 2, CUBE_T)
    gs = convert_file(tmp_path / "c.stl", resolution=32)
    g = gs["surface"]
    assert g.voxel_size == pytest.approx(2 / 32)
    assert g.metadata["source_format"] == "stl" and g.metadata["sign_method"] == "pseudonormal"
    gs = convert_file(tmp_path / "c.stl", voxel_size=0.25, sign="flood", confidence_mask=True)
    assert set(gs) == {"surface", "sign_uncertain"} and gs["surface"].metadata["sign_method"] == "flood"
    default = convert_file(tmp_path / "c.stl")
    assert default["surface"].voxel_size == pytest.approx(2 / 256)


def test_convert_file_splits_gltf_parts_into_named_grids(tmp_path):
    doc, blob = gltf_document(CUBE_V, CUBE_T, NODES)
    write_glb(tmp_path / "s.glb", doc, blob)
    gs = convert_file(tmp_path / "s.glb", voxel_size=0.25, split_parts=True)
    assert set(gs) == {"mirrored", "turned"}
    assert convert_file(tmp_path / "s.glb", voxel_size=0.25)["surface"].leaf_count > 0


def test_convert_file_errors_name_the_file(tmp_path):
    p = tmp_path / "flat.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(InvalidInputError, match="flat.obj: all 1 faces have zero area"):
        convert_file(p, voxel_size=0.1)
    write_binary_stl(tmp_path / "c.stl", CUBE_V, CUBE_T)
    with pytest.raises(InvalidInputError, match="resolution must be a positive int"):
        convert_file(tmp_path / "c.stl", resolution=0)


def test_convert_file_voxel_units_and_interior_through_the_dispatcher(tmp_path):
    from distmap.converters.dispatch import convert_path

    write_3mf(tmp_path / "mm.3mf", CUBE_V * 10, CUBE_T, transform="1 0 0 0 1 0 0 0 1 0 0 0")  # a 10 mm cube
    g = convert_path(tmp_path / "mm.3mf", voxel_size=0.001, voxel_unit="m", half_width=3.0)["surface"]
    assert g.voxel_size == pytest.approx(1.0) and g.metadata["source_unit"] == "mm"
    write_binary_stl(tmp_path / "c.stl", CUBE_V, CUBE_T)
    with pytest.raises(InvalidInputError, match="c.stl: STL files declare no unit"):
        convert_path(tmp_path / "c.stl", voxel_size=0.1, voxel_unit="mm")
    g = convert_path(tmp_path / "c.stl", voxel_size=0.25, interior="fill", sign="winding", repair=None)["surface"]
    assert g.metadata["fill_interior"] is True and g.tile_count == 0
    with pytest.raises(InvalidInputError, match="interior must be 'band' or 'fill'"):
        convert_path(tmp_path / "c.stl", voxel_size=0.25, interior="solid")
    with pytest.raises(InvalidInputError, match=r"options \['iso'\] do not apply to mesh input"):
        convert_path(tmp_path / "c.stl", voxel_size=0.25, iso=0.5)
