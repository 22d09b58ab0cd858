"""Triangle-mesh writers: Wavefront OBJ, binary little-endian PLY, binary STL.

Each writer takes ``(V, 3)`` float vertices and ``(F, 3)`` integer faces (counter-clockwise
seen from outside) and writes the file atomically (:func:`distmap.formats.atomic.atomic_path`):
a failed write leaves nothing behind and an existing file untouched. Layers, as the
readers in :mod:`distmap.converters._mesh_io`: a header, then the payload in explicit
byte order.

* OBJ: ``v x y z`` lines (9 significant digits: float32 round-trips exactly, float64
  to 1e-9 relative; OpenVDB writes 6), then ``f a b c`` lines, 1-based. The text is
  formatted by a compiled kernel (``formats/_cpp/mesh_text.cpp``), byte for byte what
  Python's ``"%.9g"`` and ``"%d"`` make.
* PLY 1.0 ``binary_little_endian``: ``vertex`` with ``double x, y, z``, ``face`` with
  ``list uchar int vertex_indices``.
* STL binary: 80-byte header, little-endian ``uint32`` count, per triangle a float32
  unit normal, three float32 corners and a zero ``uint16``. STL has no shared vertices
  and no more than float32 precision.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats import _native
from distmap.formats.atomic import atomic_path

__all__ = ["MeshFormat", "MESH_OUT_SUFFIXES", "mesh_format_of", "write_mesh", "write_obj", "write_ply", "write_stl"]


class MeshFormat(StrEnum):
    """Mesh file formats distmap writes, named by suffix."""

    OBJ = "obj"  #: Wavefront OBJ text
    PLY = "ply"  #: Stanford PLY, binary little-endian
    STL = "stl"  #: binary STL


#: Suffixes :func:`write_mesh` accepts.
MESH_OUT_SUFFIXES = tuple(f".{f.value}" for f in MeshFormat)


def mesh_format_of(path) -> MeshFormat:
    """The :class:`MeshFormat` of ``path``'s suffix.

    Raises
    ------
    InvalidInputError
        If the suffix is not one of :data:`MESH_OUT_SUFFIXES`.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_OUT_SUFFIXES:
        raise InvalidInputError(f"{path}: cannot write a mesh as {suffix or 'no suffix'!r}; "
                                f"use one of {', '.join(MESH_OUT_SUFFIXES)}")
    return MeshFormat(suffix[1:])


def _check(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.number):
        raise InvalidInputError(f"vertices must be (V, 3) numbers, got shape {v.shape} of {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InvalidInputError(f"faces must be (F, 3) integers, got shape {f.shape} of {f.dtype}")
    v = v.astype(np.float64, copy=False)
    if not np.all(np.isfinite(v)):
        raise InvalidInputError("vertices must be finite")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise InvalidInputError(f"face indices must lie in [0, {len(v) - 1}], got [{f.min()}, {f.max()}]")
    return np.ascontiguousarray(v), np.ascontiguousarray(f, dtype=np.int64)


def write_obj(path, vertices, faces) -> Path:
    """Write a Wavefront OBJ file (see the module docstring). Returns ``path``."""
    v, f = _check(vertices, faces)
    head = f"# distmap mesh: {len(v)} vertices, {len(f)} triangles\n".encode("ascii")
    body = _native.obj_body(v, f)
    p = Path(path)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(head)
            fh.write(body)
    return p


def write_ply(path, vertices, faces) -> Path:
    """Write a binary little-endian PLY file (see the module docstring). Returns ``path``."""
    v, f = _check(vertices, faces)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment distmap mesh\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    if len(v) > np.iinfo(np.int32).max:
        raise InvalidInputError(f"PLY int indices hold at most {np.iinfo(np.int32).max} vertices, got {len(v)}")
    rec = np.empty(len(f), dtype=np.dtype([("n", "u1"), ("i", "<i4", 3)]))
    rec["n"] = 3
    rec["i"] = f
    p = Path(path)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(v.astype("<f8").tobytes())
            fh.write(rec.tobytes())
    return p


def write_stl(path, vertices, faces) -> Path:
    """Write a binary STL file (see the module docstring). Returns ``path``."""
    v, f = _check(vertices, faces)
    if len(f) > np.iinfo(np.uint32).max:
        raise InvalidInputError(f"binary STL holds at most {np.iinfo(np.uint32).max} triangles, got {len(f)}")
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    rec = np.zeros(len(f), dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["n"] = n
    rec["v"] = t
    header = b"distmap mesh (binary STL)".ljust(80, b" ")
    p = Path(path)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(np.uint32(len(f)).astype("<u4").tobytes())
            fh.write(rec.tobytes())
    return p


_WRITERS = {MeshFormat.OBJ: write_obj, MeshFormat.PLY: write_ply, MeshFormat.STL: write_stl}


def write_mesh(path, vertices, faces) -> Path:
    """Write a triangle mesh in the format its suffix names (``.obj``, ``.ply``, ``.stl``).

    Parameters
    ----------
    path : path-like
    vertices : (V, 3) array_like of float
    faces : (F, 3) array_like of int
        0-based, counter-clockwise seen from outside.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InvalidInputError
        If the suffix is not one of :data:`MESH_OUT_SUFFIXES` (nothing is written), or
        the arrays are malformed.
    """
    fmt = mesh_format_of(path)
    return _WRITERS[fmt](path, vertices, faces)
