"""The compiled implicit and scan kernels (``_grid_native``): no JIT, any input layout, thread safety."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from distmap._threads import thread_map
from distmap.converters._kernels import implicit as ki
from distmap.converters._kernels import scan as ks
from distmap.converters.implicit import Box, Cylinder, Sphere


def test_kernel_modules_load_without_numba():
    code = ("import sys; import distmap.converters._kernels.implicit, distmap.converters._kernels.scan; "
            "sys.exit(3 if 'numba' in sys.modules or 'distmap._jit' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def _flags_oracle(data, iso):
    pad = np.pad(data.astype(float), [(0, -n % 8) for n in data.shape], constant_values=np.nan)
    b = [(n + 7) // 8 for n in data.shape]
    blocks = pad.reshape(b[0], 8, b[1], 8, b[2], 8).transpose(0, 2, 4, 1, 3, 5).reshape(*b, -1)
    return (blocks > iso).any(-1), (blocks <= iso).any(-1)


@pytest.mark.parametrize("layout", ["C", "F", "reversed", "strided", "float16", "big-endian", "bool", "read-only"])
def test_block_sign_flags_read_every_layout_and_kind(layout):
    rng = np.random.default_rng(11)
    base = rng.integers(0, 10, size=(21, 17, 12)).astype(np.int16)
    data = {
        "C": base, "F": np.asfortranarray(base), "reversed": base[::-1, :, ::-1], "strided": base[::2, 1::3],
        "float16": base.astype(np.float16), "big-endian": base.astype(">i2"), "bool": base > 4,
        "read-only": np.lib.stride_tricks.as_strided(base, writeable=False),
    }[layout]
    iso = 0.5 if layout == "bool" else 4.5
    above, below = ks.block_sign_flags(data, iso)
    want = _flags_oracle(np.asarray(data), iso)
    np.testing.assert_array_equal(above, want[0])
    np.testing.assert_array_equal(below, want[1])
    assert above.any() and below.any()


def _scene():
    drill = Cylinder(0.3, 3.0, axis=(1.0, 0.0, 0.0)) | Cylinder(0.3, 3.0, axis=(0.0, 1.0, 0.0))
    return (Box((1.6, 1.4, 1.2)) & Sphere(1.0)) - drill


def test_outputs_of_the_wrong_dtype_are_refused_not_copied():
    """A converted copy of an output would take the results and be thrown away."""
    sc = _scene()._compiled.arrays
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [2.0, 0.0, 0.0]])
    with pytest.raises(TypeError):
        ki.bound_points(pts, sc, np.empty(3, np.float32))
    out = np.full(3, np.nan)
    ki.bound_points(pts, sc, out)
    # in a drill (0.3 from its wall), in the solid (0.1 below the box's top), beside the box
    np.testing.assert_allclose(out, [0.3, -0.1, 1.2], atol=1e-12)


def test_leaves_evaluated_from_many_threads_match_one_call():
    """Per-thread scratch: concurrent calls (thread_map, Dask threads) give the serial bits."""
    shape = _scene()
    comp = shape._compiled
    h = 0.05
    g = np.arange(-24, 24, 8)
    origins = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3).astype(np.int32)

    def run(o):
        n = len(o)
        v = np.empty((n, 512), np.float32)
        a = np.empty((n, 512), bool)
        s = np.empty(n, np.int8)
        ki.eval_leaves(o, h, 0.0, 0.0, 0.0, 3 * h, 3 * h, False, False, 1e-9 * 2, 1e-13 * 2, 2.0, comp.arrays,
                       v, a, s)
        return v, a, s

    whole = run(origins)
    parts = thread_map(run, [origins[i::4] for i in range(4)] * 2)
    for k, (v, a, s) in enumerate(parts):
        i = k % 4
        np.testing.assert_array_equal(v, whole[0][i::4])
        np.testing.assert_array_equal(a, whole[1][i::4])
        np.testing.assert_array_equal(s, whole[2][i::4])
    assert (whole[2] == 1).any() and (whole[2] == 0).any()  # the band and empty leaves both occur
