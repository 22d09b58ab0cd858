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
