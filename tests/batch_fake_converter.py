"""A tiny converter for the batch tests: ``*.fake`` files are JSON describing a sphere.

Fields: ``radius`` (world units), ``center``; and behaviours for the isolation tests:
``pidfile`` (a path: the converting process writes its pid there first),
``sleep`` (seconds), ``crash`` (the process kills itself), ``fail`` (raise a
ConversionError), ``flaky`` (a marker file path: fail while it does not exist yet,
creating it), ``warn`` (log a warning). Invalid JSON is a FormatError.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from pathlib import Path

import numpy as np

from distmap.errors import ConversionError, FormatError
from distmap.formats.grid import Grid, GridSet
from distmap.formats.transform import Transform

logger = logging.getLogger("distmap.tests.fake")
TARGET = "batch_fake_converter:convert_file"


def _load(path) -> dict:
    try:
        d = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: not a fake asset ({exc})") from exc
    if not isinstance(d, dict) or "radius" not in d:
        raise FormatError(f"{path}: not a fake asset (no radius)")
    return d


def bounds(path):
    d = _load(path)
    c = np.asarray(d.get("center", (0.0, 0.0, 0.0)), float)
    return c - d["radius"], c + d["radius"]


def convert_file(path, *, voxel_size=None, half_width=3.0, scale=1.0):
    d = _load(path)
    if d.get("pidfile"):
        Path(d["pidfile"]).write_text(str(os.getpid()))
    if d.get("sleep"):
        time.sleep(float(d["sleep"]))
    if d.get("crash"):
        os.kill(os.getpid(), signal.SIGKILL)
    if d.get("fail"):
        raise ConversionError(f"{path}: told to fail")
    if d.get("flaky"):
        marker = Path(d["flaky"])
        if not marker.exists():
            marker.write_text("tried once")
            raise ConversionError(f"{path}: flaky first try")
    if d.get("warn"):
        logger.warning("%s", d["warn"])
    h = float(voxel_size)
    r = float(d["radius"]) * scale
    c = np.asarray(d.get("center", (0.0, 0.0, 0.0)), float)
    n = int(np.ceil((r + half_width * h) / h)) + 2
    ijk0 = np.floor(c / h).astype(int) - n
    idx = np.arange(2 * n + 1)
    X, Y, Z = np.meshgrid(*[(ijk0[k] + idx) * h for k in range(3)], indexing="ij")
    dist = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) - r
    g = Grid.from_dense(dist.astype(np.float32), transform=Transform.uniform(h), background=half_width * h,
                        ijk_min=ijk0, metadata={"fake_radius": r})
    return GridSet([g], metadata={"converter": "fake"})
