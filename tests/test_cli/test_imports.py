"""Each command imports only what it needs.

The commands run in a fresh interpreter, as a user starts them, and the test reads the
modules the process ended up with: ``--help``, ``info`` and ``render`` load no converter,
no scipy submodule (``scipy.ndimage`` and ``scipy.special`` generate docstrings at
import), no numba, OCP or trimesh; a mesh conversion loads no CAD or scan module.
"""

import ast
import subprocess
import sys

import pytest
from conftest import REPO, dense_sphere_grid

from distmap.formats import vdb
from distmap.formats.grid import GridSet

# Runs distmap's CLI in this process, then prints the modules it loaded (as a repr: json
# would be one of them).
_RUN = """
import sys
from distmap.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:  # --help
    code = exc.code
sys.stdout.flush()
print("\\nMODULES " + repr(sorted(sys.modules)))
sys.exit(code)
"""

#: Never loaded by a command that only reads or renders grids.
VIEWER_FORBIDDEN = ("distmap.converters.mesh", "distmap.converters.implicit", "distmap.converters.cad",
                    "distmap.converters.scan", "distmap.converters._kernels", "distmap.batch", "numba", "OCP",
                    "trimesh", "scipy.ndimage", "scipy.special", "scipy.spatial", "scipy.sparse", "build123d")
#: Never loaded by a command that reads grids and writes a grid or an image: each was a
#: fixed cost of every run that the command does not need (issue 16). The converter
#: registry (a grid file is read through formats.readers); numpy.ma (np.unique and
#: np.isin import it); logging (distmap._log imports it when a record can be seen);
#: concurrent.futures (thread_map), tempfile (atomic_path), uuid (the .vdb header) and
#: difflib (only for an unknown option).
READER_FORBIDDEN = ("distmap.converters.registry", "numpy.ma", "logging", "concurrent.futures", "tempfile",
                    "uuid", "difflib")
#: Never loaded by a mesh conversion.
MESH_FORBIDDEN = ("distmap.converters.cad", "distmap.converters._cad_exact", "distmap.converters._cad_occt",
                  "distmap.converters.scan", "distmap.converters._kernels.scan", "distmap.converters._kernels.cad_deviation",
                  "OCP", "build123d")


def modules_of(*args) -> set[str]:
    r = subprocess.run([sys.executable, "-c", _RUN, *args], capture_output=True, text=True, cwd=REPO.parent,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    line = [s for s in r.stdout.splitlines() if s.startswith("MODULES ")][-1]
    return set(ast.literal_eval(line[len("MODULES "):]))


def loaded(mods: set[str], forbidden) -> list[str]:
    return sorted(m for m in mods if any(m == f or m.startswith(f + ".") for f in forbidden))


@pytest.fixture(scope="module")
def small_vdb(tmp_path_factory):
    path = tmp_path_factory.mktemp("imports") / "sphere.vdb"
    vdb.write(path, GridSet([dense_sphere_grid(radius=0.5, voxel_size=0.1)]))
    return path


def test_help_imports_no_converter():
    mods = modules_of("--help")
    assert loaded(mods, VIEWER_FORBIDDEN) == []
    assert "numpy" not in mods  # argument parsing alone needs nothing heavy


def test_info_imports_no_converter(small_vdb):
    mods = modules_of("info", str(small_vdb))
    assert "distmap.formats.vdb" in mods  # the check sees the reader it ran
    assert loaded(mods, VIEWER_FORBIDDEN) == []


def test_render_imports_no_converter_and_no_scipy(small_vdb, tmp_path):
    mods = modules_of("render", str(small_vdb), "-o", str(tmp_path / "s.png"), "--size", "32")
    assert "distmap.render._native" in mods
    assert loaded(mods, VIEWER_FORBIDDEN) == []
    assert (tmp_path / "s.png").stat().st_size > 0


def test_mesh_conversion_imports_no_cad_or_scan_module(tmp_path):
    obj = tmp_path / "tet.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    mods = modules_of("convert", str(obj), "-o", str(tmp_path / "tet.vdb"), "--voxel-size", "0.1")
    assert "distmap.converters.mesh" in mods
    assert loaded(mods, MESH_FORBIDDEN) == []


def test_info_and_render_import_none_of_the_fixed_costs(small_vdb, tmp_path):
    for args in (["info", str(small_vdb)], ["render", str(small_vdb), "-o", str(tmp_path / "s.png"), "--size", "32"]):
        mods = modules_of(*args)
        assert "distmap.formats.vdb" in mods
        assert loaded(mods, READER_FORBIDDEN + ("json",)) == [], args[0]  # json: only for --json


@pytest.mark.parametrize("command", [
    ["fog"],
    ["clip", "--bbox", "-1", "-1", "-1", "0", "1", "1"],
    ["clip", "--bbox", "-1", "-1", "-1", "0", "1", "1", "--cut", "openvdb"],
    ["segment"],
], ids=["fog", "clip", "clip-openvdb", "segment"])
def test_level_set_commands_import_none_of_the_fixed_costs(small_vdb, tmp_path, command):
    out = tmp_path / "out.vdb"
    mods = modules_of(command[0], str(small_vdb), *command[1:], "-o", str(out))
    assert out.stat().st_size > 0
    assert f"distmap.levelset.{command[0]}" in mods
    assert loaded(mods, READER_FORBIDDEN) == []
    # Their per-voxel passes are levelset/_cpp_ops' (segment took its labelling from the
    # converters' mesh kernels, a 200 kB module, before).
    assert "distmap.levelset._ops_native" in mods
    assert loaded(mods, ("distmap.converters._kernels",)) == []


def test_a_command_builds_only_its_own_arguments():
    from distmap.cli import build_parser

    sub = next(a for a in build_parser("fog")._actions if a.dest == "command")
    filled = {name for name, p in sub.choices.items() if any("-q" in a.option_strings for a in p._actions)}
    assert filled == {"fog"}
    assert set(sub.choices) == set(next(a for a in build_parser()._actions if a.dest == "command").choices)


@pytest.mark.parametrize("given", [None, "3"], ids=["unset", "set"])
def test_a_command_runs_blas_on_one_thread_unless_told(small_vdb, given):
    # Idle OpenBLAS threads spin on the cores the kernels' OpenMP threads need.
    import os

    code = ("import os, sys\nfrom distmap.cli import main\nmain(sys.argv[1:])\n"
            "print('BLAS', os.environ.get('OPENBLAS_NUM_THREADS'))")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    r = subprocess.run([sys.executable, "-c", code, "info", str(small_vdb)], capture_output=True, text=True,
                       cwd=REPO.parent, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1] == f"BLAS {given or '1'}"
