"""``distmap._threads``: one thread setting for every compiled kernel, and ``thread_map``."""

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, dense_sphere_grid

from distmap import _threads
from distmap.errors import InvalidInputError
from distmap.render.raycast import render_grid


def test_thread_map_keeps_order_and_runs_single_threaded_kernels_off_the_caller():
    before = _threads.get_num_threads()
    seen = _threads.thread_map(lambda x: (x, _threads.get_num_threads()), range(7))
    assert [s[0] for s in seen] == list(range(7))
    if before > 1:  # spread over threads, each with one kernel thread
        assert {s[1] for s in seen} == {1}
    assert _threads.get_num_threads() == before  # the caller's own count is untouched


def test_thread_map_raises_the_first_error():
    def f(x):
        if x == 3:
            raise ValueError("item 3")
        return x

    with pytest.raises(ValueError, match="item 3"):
        _threads.thread_map(f, range(6))


def test_thread_map_renders_equal_one_after_the_other():
    grids = [dense_sphere_grid(radius=r, voxel_size=0.1, center=(0.1 * r, 0.0, 0.0)) for r in (0.6, 0.8, 1.0)]

    def render(g):
        return render_grid(g, size=(48, 40))

    spread = _threads.thread_map(render, grids)
    for g, img in zip(grids, spread):
        assert np.array_equal(img, render(g))
    assert len({float(img.sum()) for img in spread}) == 3


def test_set_num_threads_holds_for_the_kernels_and_rejects_zero():
    before = _threads.get_num_threads()
    try:
        _threads.set_num_threads(1)
        assert _threads.get_num_threads() == 1
        g = dense_sphere_grid(radius=0.8, voxel_size=0.1)
        one = render_grid(g, size=(40, 40))
        _threads.set_num_threads(2)
        assert _threads.get_num_threads() == 2
        assert np.array_equal(render_grid(g, size=(40, 40)), one)  # threads never change a pixel
    finally:
        _threads.set_num_threads(before)
    with pytest.raises(InvalidInputError, match="at least 1"):
        _threads.set_num_threads(0)


def _threads_in_fresh_process(value: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, DISTMAP_THREADS=value)
    code = "from distmap import _threads; print(_threads.get_num_threads())"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO.parent)


def test_distmap_threads_environment_variable_sets_the_count():
    r = _threads_in_fresh_process("3")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "3"


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_bad_distmap_threads_is_a_clear_error(value):
    r = _threads_in_fresh_process(value)
    assert r.returncode != 0
    assert "DISTMAP_THREADS must be a positive integer" in r.stderr
