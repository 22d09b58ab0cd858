"""The built wheel works with no compiler and no source tree.

Builds the wheel from a copy of the project's files (``uv build --wheel``, offline, its
build requirements from uv's cache), installs it into a new virtual environment and
converts, renders and evaluates a small mesh there, from a folder outside the source
tree, with ``CC``/``CXX`` pointing at ``false``: every compiled kernel must come inside
the wheel.

The runtime dependencies come from the locked packages already in this project's venv
(a path entry in the new venv): ``uv pip install --offline`` cannot install them from
uv's cache, which holds unpacked archives without the registry metadata it asks for.
The editable install's finder lives in a ``.pth`` file of that folder and is not run for
a plain path entry, so ``distmap`` can only come from the wheel (checked).
"""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from distmap.formats import vdb

pytestmark = pytest.mark.slow

TET = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def _run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, **kw)
    assert r.returncode == 0, f"{cmd}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    uv = shutil.which("uv")
    if uv is None:
        pytest.skip("uv is not on PATH")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    files = _run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO).stdout.split()
    for f in files:
        if f.startswith("tests/") or not (REPO / f).is_file():
            continue
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, src / f)
    env = dict(os.environ, UV_OFFLINE="1")
    _run([uv, "build", "--wheel", "--out-dir", str(tmp / "dist"), str(src)], env=env, cwd=tmp)
    (whl,) = (tmp / "dist").glob("distmap-*.whl")
    return uv, tmp, whl


def test_wheel_holds_the_compiled_kernels_and_no_sources(wheel):
    _, _, whl = wheel
    names = zipfile.ZipFile(whl).namelist()
    for mod in ("distmap/_omp", "distmap/formats/_native", "distmap/render/_native"):
        assert any(n.startswith(mod + ".") and n.endswith(".so") for n in names), mod
    assert not [n for n in names if n.endswith((".cpp", ".h", "CMakeLists.txt"))]


def test_wheel_converts_renders_and_evaluates_without_a_compiler(wheel, tmp_path):
    uv, tmp, whl = wheel
    venv = tmp_path / "venv"
    _run([uv, "venv", "-q", "--python", sys.executable, str(venv)], env=dict(os.environ, UV_OFFLINE="1"))
    py = venv / "bin" / "python"
    _run([uv, "pip", "install", "-q", "--no-deps", "--python", str(py), str(whl)],
         env=dict(os.environ, UV_OFFLINE="1"))
    site = _run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
    Path(site, "_distmap_runtime_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")

    work = tmp_path / "work"
    work.mkdir()
    (work / "tet.obj").write_text(TET)
    env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(work), "CC": "/bin/false", "CXX": "/bin/false",
           "LANG": "C.UTF-8"}
    where = _run([str(py), "-c", "import distmap.render._native as n, distmap; print(distmap.__file__, n.__file__)"],
                 env=env, cwd=work).stdout.split()
    assert all(p.startswith(site) for p in where), where  # the wheel's files, not the source tree

    distmap = str(venv / "bin" / "distmap")
    _run([distmap, "convert", "tet.obj", "-o", "tet.vdb", "--voxel-size", "0.05"], env=env, cwd=work)
    _run([distmap, "render", "tet.vdb", "-o", "tet.png", "--size", "64"], env=env, cwd=work)
    _run([distmap, "evaluate", "tet.vdb", "--truth", "tet.obj", "--json", "err.json"], env=env, cwd=work)

    assert (work / "tet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    g = vdb.read(work / "tet.vdb").grids[0]
    inside, outside = g.sample_trilinear(np.array([[0.1, 0.1, 0.1], [0.4, 0.4, 0.4]]))
    # exact distances within the band: 0.1 to the three coordinate faces; outside, to the slanted face
    assert inside == pytest.approx(-0.1, abs=0.005)
    assert outside == pytest.approx((1.2 - 1.0) / np.sqrt(3.0), abs=0.005)
    err = json.loads((work / "err.json").read_text())
    assert err["normal_error_deg"]["cd2"]["invalid"] == 0
    assert err["position_error_voxels"]["mean"] < 0.1
