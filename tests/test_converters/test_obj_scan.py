"""The compiled OBJ scanner: the same record as the Python reader, or a refusal that
sends the file to it."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

import distmap.converters._kernels.mesh_io as kio
from distmap.converters import _mesh_read as io
from distmap.errors import FormatError, UnsupportedFormatError


def _fields(raw) -> dict:
    """A raw-mesh record's fields by name (RawMesh is a frozen dataclass)."""
    return {f.name: getattr(raw, f.name) for f in dataclasses.fields(raw)}


def _python_record(path, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(kio, "obj_scan", lambda data: None)
        return io.read_obj(path)


def _same(a, b) -> None:
    a, b = _fields(a), _fields(b)
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert a[k].tobytes() == b[k].tobytes(), k  # bit for bit, -0.0 included
        else:
            assert a[k] == b[k], k


def test_scan_reads_numbers_as_float_and_int_do(tmp_path):
    rng = np.random.default_rng(3)
    v = rng.normal(size=(40, 3)) * 10.0 ** rng.integers(-8, 8, size=(40, 1))
    v[0] = [-0.0, 0.0, 1e-300]
    f = rng.integers(0, 40, size=(30, 3))
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in v]
    lines += ["f " + " ".join(str(i + 1) for i in row) for row in f]
    p = tmp_path / "m.obj"
    p.write_text("\n".join(lines) + "\n")
    got = kio.obj_scan(p.read_bytes())
    assert got is not None
    verts, flat, sizes, face_nv, other = got
    assert verts.tobytes() == v.tobytes()  # repr round-trips: exact, signs of zero too
    assert np.array_equal(flat, f.reshape(-1) + 1) and np.array_equal(sizes, np.full(30, 3))
    assert np.array_equal(face_nv, np.full(30, 40)) and other.shape == (0, 4)
    # Spellings of numbers beyond plain decimals, written the way float() and int() read them.
    assert np.array_equal(kio.obj_scan(b"v +1.5 -.25 3.\nv 1E+2 2e-3 0005\n")[0], [[1.5, -0.25, 3.0], [100, 0.002, 5]])


@pytest.mark.parametrize("text", [
    # objects, groups, comments, texture and normal references, negative indices, CRLF
    "# c\r\nmtllib x.mtl\r\no a\r\nv 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nvt 0 0\r\nvn 0 0 1\r\n"
    "f 1/1/1 2/1/1 3/1/1\r\ng g1\r\ns off\r\nusemtl m\r\nv 0 0 1\r\nf -1 -2 -3 -4\r\no b\r\nf 1//1 2//1 4//1\r\n",
    # lone \r breaks, blank lines, runs of spaces, a quad and a pentagon, extra coordinates
    "v 0 0 0 1\rv 1 0 0 0.5 0.2 0.1\r\rv 1 1 0\rv 0 1 0\rv 0.5 2 0\rf  1  2   3 4\rf 1 2 3 4 5\rl 1 2\rp 3\r",
    "g only\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\ng second\nf 3 2 1\n#no space\n\n",
])
def test_scan_gives_the_python_readers_record(tmp_path, monkeypatch, text):
    p = tmp_path / "m.obj"
    p.write_bytes(text.encode())
    assert kio.obj_scan(p.read_bytes()) is not None
    _same(io.read_obj(p), _python_record(p, monkeypatch))


@pytest.mark.parametrize("text", [
    "v 0\t0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # a tab
    "v 1_0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # float() takes underscores
    "v inf 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "v 1e999 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # out of range
    "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # too few numbers
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n",  # too few corners
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3.0\n",
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf /1 2 3\n",
    "v 0 0 0\nv 1 0 0 \\\n 5\nv 0 1 0\nf 1 2 3\n",  # a continued line
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\no caf\u00e9\n",  # UTF-8
])
def test_scan_leaves_the_rest_to_the_python_reader(tmp_path, monkeypatch, text):
    p = tmp_path / "m.obj"
    p.write_bytes(text.encode())
    assert kio.obj_scan(p.read_bytes()) is None
    try:
        want = _python_record(p, monkeypatch)
    except (FormatError, UnsupportedFormatError) as exc:
        with pytest.raises(type(exc), match="^" + re.escape(str(exc)) + "$"):
            io.read_obj(p)
    else:
        _same(io.read_obj(p), want)


def test_scanned_errors_are_the_python_readers(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n")
    with pytest.raises(FormatError, match="face index 0"):
        io.read_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(FormatError, match="refers to vertex 9, but the file has 3"):
        io.read_obj(p)
    p.write_text(" v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(UnsupportedFormatError, match=r"m\.obj:1: indented or tab-separated 'v' lines"):
        io.read_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\ncurv 0 1 1 2\n")
    with pytest.raises(UnsupportedFormatError, match=r"m\.obj:5: freeform geometry \(curv\)"):
        io.read_obj(p)
