"""The mesh kernels are compiled code: no numba import, shapes checked before use."""

from __future__ import annotations

import ast
import subprocess
import sys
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


# A conversion in a fresh process: resident memory before it, after it (its grid alive)
# and at its peak, MiB. ``extra_hold`` keeps freed memory until the process ends, as the
# ``distmap convert`` command does (dispatch.keep_freed_memory), to show what the measure
# sees when nothing is given back.
_MEMORY_AFTER = """
import sys
sys.path.insert(0, {tests!r})
from mesh_shapes import icosphere
from distmap.converters import mesh as M
from distmap.converters.dispatch import keep_freed_memory
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
v, f = icosphere(5)
M.mesh_to_sdf(v, f, resolution=16)
if {extra_hold}:
    keep_freed_memory()
before = rss()
res = M.mesh_to_sdf(v, f, resolution=384)
# (the peak of this process's own memory: ru_maxrss would carry over the forking
# parent's, which in a long pytest run is far above this conversion's)
peak = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")) / 1024
print(before, rss(), peak, res.grid.active_voxels)
"""


def _memory_after(extra_hold: bool) -> tuple[float, float, float]:
    code = _MEMORY_AFTER.format(tests=str(Path(__file__).resolve().parents[1]), extra_hold=extra_hold)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    before, after, peak, _ = map(float, out.split())
    return before, after, peak


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm (glibc's allocator)")
def test_conversion_gives_its_freed_memory_back():
    # Within a conversion freed arrays stay in the heap for the next ones
    # (band.freed_memory_kept); when it ends the free memory goes back to the system, so
    # a batch worker between jobs holds its results, not its peak.
    before, after, peak = _memory_after(False)
    assert peak - before > 40  # the band's working arrays: a peak worth measuring
    assert after - before < 0.35 * (peak - before), (before, after, peak)
    # Kept until the process ends (the convert command's choice), it stays near its peak.
    before, after, peak = _memory_after(True)
    assert after - before > 0.6 * (peak - before), (before, after, peak)
