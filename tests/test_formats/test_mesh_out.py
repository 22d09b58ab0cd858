"""Mesh writers (OBJ, binary PLY, binary STL): round trips through distmap's own mesh
readers and through trimesh, atomic writes, refused suffixes."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters._mesh_io import load_mesh
from distmap.errors import InvalidInputError
from distmap.formats.mesh_out import MESH_OUT_SUFFIXES, write_mesh

#: A unit tetrahedron, counter-clockwise from outside (its signed volume is +1/6).
TET_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def _random_closed_mesh(seed: int = 3):
    """An icosphere-like closed mesh with irregular float64 coordinates."""
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(seed)
    v = m.vertices * (1.0 + 0.1 * rng.random((len(m.vertices), 1))) + np.array([12.345678, -3.25, 1e-3])
    return v, np.asarray(m.faces, np.int64)


def _signed_volume(v, f) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _same_triangles(v1, f1, v2, f2, *, atol):
    """Same set of oriented triangles (as coordinate triples, up to rotation of corners)."""
    def canon(v, f):  # the writers keep each triangle's corner order: compare directly
        return np.round(v[f].reshape(len(f), 9) / atol).astype(np.int64)

    a, b = canon(v1, f1), canon(v2, f2)
    a = a[np.lexsort(a.T[::-1])]
    b = b[np.lexsort(b.T[::-1])]
    return a.shape == b.shape and np.abs(a - b).max() <= 1


@pytest.mark.parametrize("suffix,atol", [(".obj", 1e-7), (".ply", 1e-12), (".stl", 1e-5)],
                         ids=["obj", "ply", "stl"])
def test_round_trip_through_distmap_readers(tmp_path, suffix, atol):
    v, f = _random_closed_mesh()
    p = write_mesh(tmp_path / f"m{suffix}", v, f)
    back = load_mesh(p)
    assert len(back.faces) == len(f)
    # STL stores no shared vertices: the reader welds them back to the same count
    assert len(back.vertices) == len(v)
    assert _same_triangles(v, f, back.vertices, back.faces, atol=atol)
    assert _signed_volume(back.vertices, back.faces) == pytest.approx(_signed_volume(v, f), rel=1e-5)


@pytest.mark.parametrize("suffix", MESH_OUT_SUFFIXES, ids=lambda s: s[1:])
def test_round_trip_through_trimesh(tmp_path, suffix):
    trimesh = pytest.importorskip("trimesh")
    p = write_mesh(tmp_path / f"tet{suffix}", TET_V, TET_F)
    m = trimesh.load(p, force="mesh", process=True)
    assert len(m.faces) == 4
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume == pytest.approx(1.0 / 6.0, rel=1e-6)  # positive: outward winding kept
    assert np.allclose(np.sort(m.vertices, axis=0), np.sort(TET_V, axis=0), atol=1e-6)


def test_stl_normals_are_unit_and_outward(tmp_path):
    p = write_mesh(tmp_path / "tet.stl", TET_V, TET_F)
    data = p.read_bytes()
    assert data[:80].startswith(b"distmap")
    assert int.from_bytes(data[80:84], "little") == 4
    rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), offset=84)
    centroid = TET_V.mean(0)
    out = np.einsum("ij,ij->i", rec["n"], rec["v"].mean(1) - centroid)
    assert np.all(out > 0)
    assert np.allclose(np.linalg.norm(rec["n"], axis=1), 1.0, atol=1e-6)


def test_ply_header_is_binary_little_endian(tmp_path):
    p = write_mesh(tmp_path / "tet.ply", TET_V, TET_F)
    head = p.read_bytes().split(b"end_header\n")[0].decode()
    assert "format binary_little_endian 1.0" in head
    assert "element vertex 4" in head and "element face 4" in head


@pytest.mark.parametrize("name", ["m.off", "m.vdb", "m"], ids=["off", "vdb", "none"])
def test_unknown_suffix_is_refused_and_nothing_written(tmp_path, name):
    with pytest.raises(InvalidInputError, match="cannot write a mesh"):
        write_mesh(tmp_path / name, TET_V, TET_F)
    assert list(tmp_path.iterdir()) == []


def test_bad_arrays_are_refused_before_writing(tmp_path):
    with pytest.raises(InvalidInputError, match="face indices must lie in"):
        write_mesh(tmp_path / "m.obj", TET_V, TET_F + 1)
    with pytest.raises(InvalidInputError, match="faces must be"):
        write_mesh(tmp_path / "m.obj", TET_V, TET_F.astype(float))
    with pytest.raises(InvalidInputError, match="finite"):
        write_mesh(tmp_path / "m.ply", TET_V * np.nan, TET_F)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", MESH_OUT_SUFFIXES, ids=lambda s: s[1:])
def test_refused_write_keeps_the_old_file(tmp_path, suffix):
    p = tmp_path / f"m{suffix}"
    p.write_bytes(b"old")
    with pytest.raises(InvalidInputError, match="face indices"):
        write_mesh(p, TET_V, TET_F - 1)
    assert p.read_bytes() == b"old"
    assert sorted(x.name for x in tmp_path.iterdir()) == [p.name]


def test_write_replaces_an_existing_file_whole(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("x" * 100000)
    write_mesh(p, TET_V, TET_F)
    text = p.read_text()
    assert text.count("\nv ") == 4 and text.count("\nf ") == 4 and "x" not in text


def test_obj_text_is_what_printf_g9_writes(tmp_path):
    """The compiled OBJ formatter writes each coordinate as ``"%.9g"`` and each index as
    ``"%d"`` (1-based): the bytes Python's own formatting makes, for values that take
    every branch of %g (exponents both ways, rounding up to a new digit, signed zero,
    subnormals, float32 values)."""
    rng = np.random.default_rng(7)
    special = [0.0, -0.0, 1.0, -1.0, 1e-5, 1e-4, 9.9999999995e-5, 123456789.0, 999999999.5, 1234567890123.0,
               1e300, -1e-300, 5e-324, 0.1, 1 / 3, 2 / 3, 1e16, 3.0000000005, 0.000123456789123, 1e9, 1e-9]
    vals = np.concatenate([special, rng.standard_normal(3000) * 10.0 ** rng.integers(-12, 12, 3000),
                           rng.random(300).astype(np.float32).astype(np.float64)])
    v = vals[: len(vals) // 3 * 3].reshape(-1, 3)
    f = rng.integers(0, len(v), (500, 3))
    path = write_mesh(tmp_path / "m.obj", v, f)
    body = path.read_bytes().split(b"\n", 1)[1]
    want = (("v %.9g %.9g %.9g\n" * len(v)) % tuple(v.ravel().tolist())
            + ("f %d %d %d\n" * len(f)) % tuple((f + 1).ravel().tolist())).encode("ascii")
    assert body == want
