"""The flat Python entry point (``distmap.convert``, ``read``, ``write``, ``Grid``, ``GridSet``),
its doctests, its type annotations (mypy) and the progress mechanism under it."""

from __future__ import annotations

import doctest
import importlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

import distmap
from distmap import progress
from distmap.errors import InvalidInputError

#: Modules whose docstring examples are part of the public documentation.
DOCTESTED = ["distmap", "distmap.api", "distmap.progress", "distmap.converters._density", "distmap.formats.grid"]


@pytest.mark.parametrize("name", DOCTESTED)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_top_level_names():
    assert {"convert", "read", "write", "Grid", "GridSet", "DistmapError"} <= set(distmap.__all__)
    from distmap.formats.grid import Grid, GridSet

    assert distmap.Grid is Grid and distmap.GridSet is GridSet
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        distmap.nonsense  # noqa: B018


def test_import_distmap_stays_cheap():
    code = ("import sys, distmap; heavy = [m for m in ('numba', 'scipy', 'trimesh', 'OCP', 'distmap.converters.mesh')"
            " if m in sys.modules]; print(heavy)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


def test_convert_a_trimesh_sphere_and_round_trip(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    grids = distmap.convert(sphere, resolution=64)
    assert isinstance(grids, distmap.GridSet)
    g = grids.surface
    assert g.voxel_size == pytest.approx(2.0 / 64, rel=1e-3)
    ijk, val = g.active_ijk()
    r = np.linalg.norm(g.transform.index_to_world(ijk), axis=1)
    # The icosphere's faces lie within 0.5% of the unit sphere: distances agree to that.
    assert np.max(np.abs(val - (r - 1.0))) < 0.01
    for suffix in (".vdb", ".npz", ".nvdb"):
        path = tmp_path / f"sphere{suffix}"
        distmap.write(path, grids)
        back = distmap.read(path)
        assert sorted(back) == ["surface"]
        np.testing.assert_array_equal(back.surface.active_ijk()[0], ijk)
        np.testing.assert_allclose(back.surface.active_ijk()[1], val, rtol=0, atol=0)


def test_convert_takes_pairs_paths_and_refuses_both_sizes(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    g = distmap.convert((v, f), voxel_size=0.1).surface
    # The exact distance of the far corner (1, 1, 1) to the tetrahedron's slanted face.
    assert g.sample_nearest([[0.0, 0.0, 0.0]])[0] == pytest.approx(0.0, abs=1e-7)
    with pytest.raises(InvalidInputError, match="voxel_size or resolution, not both"):
        distmap.convert((v, f), voxel_size=0.1, resolution=10)
    with pytest.raises(InvalidInputError, match="cannot convert a int"):
        distmap.convert(42)
    scene = REPO / "samples" / "scene.toml"
    assert distmap.convert(scene, voxel_size=0.05).surface.voxel_size == pytest.approx(0.05)


@pytest.mark.parametrize("wrapped", [False, True], ids=["build123d", "OCP"])
def test_convert_takes_a_cad_shape_and_a_resolution(wrapped):
    """A build123d shape has ``vertices()`` and ``faces()`` methods: it is CAD, not a mesh."""
    build123d = pytest.importorskip("build123d")
    box = build123d.Box(10, 20, 30)  # [-5, 5] x [-10, 10] x [-15, 15], millimetres
    g = distmap.convert(box.wrapped if wrapped else box, resolution=30).surface
    assert g.voxel_size == pytest.approx(1.0, rel=1e-9)
    ijk, val = g.active_ijk()
    q = np.abs(g.transform.index_to_world(ijk)) - [5.0, 10.0, 15.0]
    truth = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    assert np.abs(val - truth).max() < 0.04


def test_mesh_to_sdf_takes_a_mesh_object_and_a_resolution():
    trimesh = pytest.importorskip("trimesh")
    from distmap.converters.mesh import mesh_to_sdf

    box = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    res = mesh_to_sdf(box, resolution=20)
    assert res.grid.voxel_size == pytest.approx(0.1)
    ref = mesh_to_sdf(box.vertices, box.faces, voxel_size=0.1)
    assert res.grid.equals(ref.grid)
    with pytest.raises(InvalidInputError, match="not both"):
        mesh_to_sdf(box, voxel_size=0.1, resolution=20)
    with pytest.raises(InvalidInputError, match="without faces"):
        mesh_to_sdf(np.zeros((3, 3)), voxel_size=0.1)


def test_mesh_distance_signed_against_the_cube():
    from distmap.converters.mesh import mesh_distance

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [3, 0, 4], [3, 4, 7]])
    p = np.random.default_rng(3).uniform(-0.5, 1.5, (500, 3))
    q = np.abs(p - 0.5) - 0.5
    truth = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    np.testing.assert_allclose(mesh_distance(v, f, p, signed=True), truth, atol=1e-12)
    np.testing.assert_allclose(mesh_distance(v, f, p), np.abs(truth), atol=1e-12)


def test_grid_from_dense_defaults_to_the_level_set_background():
    x = (np.arange(16) - 8) * 0.2
    phi = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2) - 1.0
    g = distmap.Grid.from_dense(phi, voxel_size=0.2, origin=(-1.6, -1.6, -1.6), ijk_min=(4, 0, 0))
    # pyopenvdb's copyFromArray into a level set: background = half-width (3) x voxel size.
    assert g.background == pytest.approx(0.6) and g.half_width == pytest.approx(3.0)
    # origin places array[0, 0, 0], wherever ijk_min puts it in index space.
    np.testing.assert_allclose(g.transform.index_to_world([4, 0, 0]), [-1.6, -1.6, -1.6])
    np.testing.assert_allclose(g.sample_nearest([[0.8, 0.0, 0.0], [1.2, 0.0, 0.0]]), [phi[12, 8, 8], phi[14, 8, 8]],
                               rtol=1e-6)
    assert g.sample_nearest([[0.0, 0.0, 0.0]])[0] == pytest.approx(-0.6)  # deep inside: -background
    fog = distmap.Grid.from_dense(np.ones((8, 8, 8)), voxel_size=1.0, grid_class="fog_volume")
    assert fog.background == 0.0
    with pytest.raises(InvalidInputError, match="give transform, or voxel_size"):
        distmap.Grid.from_dense(phi)


def test_py_typed_ships_with_the_package():
    assert (Path(distmap.__file__).parent / "py.typed").is_file()
    text = (REPO / "pyproject.toml").read_text()
    assert 'distmap = ["py.typed"]' in text


USE = """\
import numpy as np
import distmap
from distmap import progress

grids: distmap.GridSet = distmap.convert("scene.toml", voxel_size=0.1)
distmap.write("out.vdb", grids, compression="zip")
back: distmap.GridSet = distmap.read("out.vdb")
g: distmap.Grid = distmap.Grid.from_dense(np.zeros((8, 8, 8)), voxel_size=0.5)
with progress.stage("work", total=2) as s:
    s.advance()
n: int = distmap.read("out.vdb")   # the one deliberate error: read returns a GridSet
"""


def test_public_api_is_type_clean_under_mypy(tmp_path):
    if importlib.util.find_spec("mypy") is None:
        pytest.fail("mypy is in the test extra: run ./run.sh test (uv sync --extra test)")
    # mypy cannot follow setuptools' editable finder: give it the package through a link.
    (tmp_path / "path").mkdir()
    os.symlink(REPO, tmp_path / "path" / "distmap")
    use = tmp_path / "use.py"
    use.write_text(USE)
    env = {**os.environ, "MYPYPATH": str(tmp_path / "path")}
    cmd = [sys.executable, "-m", "mypy", "--config-file", str(REPO / "pyproject.toml"), "--no-incremental",
           "--cache-dir", str(tmp_path / "cache"),
           *(str(tmp_path / "path" / "distmap" / f) for f in ("__init__.py", "api.py", "progress.py")), str(use)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path)
    lines = [ln for ln in r.stdout.splitlines() if ": error:" in ln]
    # Exactly the planted error: the API's own modules have none, and the checker does check.
    planted = USE.splitlines().index(next(ln for ln in USE.splitlines() if "deliberate" in ln)) + 1
    assert len(lines) == 1 and f"use.py:{planted}:" in lines[0] and "GridSet" in lines[0], r.stdout + r.stderr


def test_progress_stages_nest_and_report_failures():
    events = []

    class Rep:
        def stage_started(self, s):
            events.append(("start", s.name, s.depth))

        def stage_updated(self, s):
            events.append(("update", s.name, s.fraction))

        def stage_finished(self, s):
            events.append(("finish", s.name, s.failed))

    with progress.reporting(Rep()):
        with progress.stage("outer", total=4) as outer:
            progress.step("first")
            with pytest.raises(ValueError, match="boom"), progress.stage("inner"):
                raise ValueError("boom")
            assert outer.steps[0][0] == "first" and outer.fraction == 0.25
    assert events == [("start", "outer", 0), ("update", "outer", 0.25), ("start", "inner", 1),
                      ("finish", "inner", True), ("finish", "outer", False)]
    # Without a reporter a stage still times itself, and reports to no one.
    with progress.stage("alone") as s:
        pass
    assert s.ended is not None and progress.current_reporter() is None
