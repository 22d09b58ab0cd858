"""``distmap._jit.thread_map``: order, errors, per-thread kernel threads, same results."""

import numpy as np
import pytest

from distmap import _jit
from distmap.converters.mesh import mesh_to_sdf
from mesh_shapes import box, icosphere


def test_thread_map_keeps_order_and_runs_single_threaded_kernels_off_the_caller():
    before = _jit.get_num_threads()
    seen = _jit.thread_map(lambda x: (x, _jit.get_num_threads()), range(7))
    assert [s[0] for s in seen] == list(range(7))
    if before > 1:  # spread over threads, each with one kernel thread
        assert {s[1] for s in seen} == {1}
    assert _jit.get_num_threads() == before  # the caller's own count is untouched


def test_thread_map_raises_the_first_error():
    def f(x):
        if x == 3:
            raise ValueError("item 3")
        return x

    with pytest.raises(ValueError, match="item 3"):
        _jit.thread_map(f, range(6))


def test_thread_map_conversions_equal_one_after_the_other():
    shapes = [icosphere(2), icosphere(1, radius=0.6, center=(0.2, 0.0, 0.1)), box((0.4, 0.2, 0.6))]

    def convert(vf):
        return mesh_to_sdf(*vf, voxel_size=0.05, sign="pseudonormal").grid

    spread = _jit.thread_map(convert, shapes)
    for vf, g in zip(shapes, spread):
        assert g.equals(convert(vf))
    assert len({g.active_voxels for g in spread}) == 3
