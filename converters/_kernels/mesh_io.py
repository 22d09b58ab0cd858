"""Compiled scanning of mesh files: the plain form of Wavefront OBJ in one pass.

A thin wrapper of ``_cpp_mesh/mesh_io.cpp`` (module ``_mesh_native``);
:func:`distmap.converters._mesh_io.read_obj` owns the API, the checks and the error
messages. Splitting, joining and converting a million number tokens through Python
strings costs about a quarter of a second for a 70k-triangle OBJ, all of it before
any parallel work can start; the scanner does it in one pass over the bytes.
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _mesh_native as _native

__all__ = ["obj_scan"]


def obj_scan(data: bytes):
    """Vertices, face indices and the other statements of a plain OBJ file.

    Plain means printable ASCII with ``\\n``, ``\\r`` or ``\\r\\n`` line breaks, no
    backslash or tab, every ``v`` line with at least three decimal numbers first and
    every ``f`` line with at least three corners, each a decimal integer (``a``,
    ``a/b``, ``a//c``, ``a/b/c``). Numbers are read as Python's ``float`` and ``int``
    read them (correctly rounded); a number out of range is not plain.

    Parameters
    ----------
    data : bytes
        The whole file.

    Returns
    -------
    None, where the file is not plain (the caller parses it itself); else
    vertices : (V, 3) float64
        The first three numbers of each ``v`` line.
    flat : (K,) int64
        Each ``f`` line's corner indices as written (1-based, or negative: relative).
    sizes : (F,) int64
        Corners of each ``f`` line.
    face_nv : (F,) int64
        Vertices defined before each ``f`` line.
    other : (O, 4) int64
        Byte start and end, line number (from 0) and faces before, of every line
        that is not ``v``, ``f``, ``vt``, ``vn``, a ``# `` comment or empty.
    """
    plain, vertices, flat, sizes, face_nv, other = _native.obj_scan(np.frombuffer(data, np.uint8))
    if not plain:
        return None
    return vertices, flat, sizes, face_nv, other
