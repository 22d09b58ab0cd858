"""Shared fixtures: paths to the shared data and small helpers."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DISTMAP_SHARED", REPO.parent / "shared"))
DATA = SHARED / "data"
SYSTEM_PYTHON = "/usr/bin/python3"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA}")
    return DATA


def have_pyopenvdb() -> bool:
    import subprocess

    if not Path(SYSTEM_PYTHON).exists():
        return False
    r = subprocess.run([SYSTEM_PYTHON, "-c", "import pyopenvdb"], capture_output=True)
    return r.returncode == 0


def have_vdb_print() -> bool:
    return shutil.which("vdb_print") is not None


def dense_sphere_grid(*, radius=1.0, voxel_size=0.1, half_width=3.0, center=(0.0, 0.0, 0.0), dtype="float32"):
    """An exact sphere level set built densely (small sizes only): the test oracle's grid."""
    import numpy as np

    from distmap.formats.grid import Grid
    from distmap.formats.transform import Transform

    c = np.asarray(center, dtype=np.float64)
    n = int(np.ceil((radius + half_width * voxel_size) / voxel_size)) + 2
    ijk0 = np.floor(c / voxel_size).astype(int) - n
    idx = np.arange(2 * n + 1)
    t = Transform.uniform(voxel_size)
    X, Y, Z = np.meshgrid(*[(ijk0[d] + idx) * voxel_size for d in range(3)], indexing="ij")
    d = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) - radius
    return Grid.from_dense(d.astype(dtype), transform=t, background=half_width * voxel_size, ijk_min=ijk0)


#: A rotated torus scene (TOML) with a known normal-error model, for the render tests.
TORUS_SCENE = """
[[shape]]
type = "torus"
major_radius = 1.0
minor_radius = 0.35
rotate = { euler_degrees = [30.0, 10.0, 0.0] }
"""
