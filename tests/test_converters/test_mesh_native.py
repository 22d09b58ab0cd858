"""The mesh kernels are compiled code: no numba import, shapes checked before use."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from distmap.converters._kernels import bvh as kb
from distmap.converters._kernels import triangle_distance as kt

KERNELS = Path(__file__).resolve().parents[2] / "converters" / "_kernels"
MESH_MODULES = ["triangle_distance", "bvh", "winding", "pseudonormal", "topology", "components", "band",
                "cad_deviation"]


@pytest.mark.parametrize("name", MESH_MODULES)
def test_mesh_kernel_module_imports_no_jit(name):
    tree = ast.parse((KERNELS / f"{name}.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert not {m for m in imported if m.startswith("numba") or m == "distmap._jit"}, imported


def _tetra():
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / np.sqrt(8)
    return np.ascontiguousarray(v[[[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]].reshape(-1, 9))


def test_wrong_shapes_raise_before_any_read():
    t9 = _tetra()
    with pytest.raises(ValueError, match="tris: unexpected shape"):
        kt.closest_points(np.zeros((4, 3)), t9[:3])
    with pytest.raises(ValueError, match="planes: unexpected shape"):
        kt.band_distance(t9, t9[:, :3].copy(), t9[:, 3:6].copy(), np.zeros((3, 4)), np.zeros((1, 3), np.int64),
                         np.array([0, 4], np.int64), np.arange(4, dtype=np.int32), 3.0)
    tree = kb.triangle_bvh(t9)
    with pytest.raises(ValueError, match="order: unexpected shape"):
        kb.nearest_triangles(np.zeros((2, 3)), t9[:2].copy(), *tree, np.inf)



@pytest.mark.parametrize("shape, fill", [((1, 1, 1), 1.0), ((7, 5, 3), 0.5), ((16, 9, 12), 0.35), ((20, 20, 20), 0.7),
                                         ((4, 0, 3), 0.5)], ids=str)
def test_label_6_numbers_components_as_scipy_does(shape, fill):
    from scipy import ndimage

    from distmap.converters._kernels.components import label_6

    mask = np.random.default_rng(7).random(shape) < fill
    labels, n = label_6(mask)
    want, n_want = ndimage.label(mask)
    assert n == n_want and labels.dtype == np.int32
    np.testing.assert_array_equal(labels, want)  # the same numbers, not only the same partition
    with pytest.raises(ValueError, match="mask: unexpected shape"):
        label_6(mask.reshape(-1))
