"""Every level-set command on real and hostile inputs, as a user meets them.

Builds the inputs in a work folder: the shared real ``.vdb`` files (a fog volume, a smoke
volume, a mesh level set, a points grid), grids converted from the shared meshes and scans
(``distmap convert``; ``.vdb``, ``.npz``, ``.nvdb``), and hostile grids (a fog grid where a
level set is expected, rotated and non-uniform transforms, an empty grid, tiles only, a
half-width of 1 voxel, NaN/inf values, several grids in one file, a negative background,
voxels of 1e-5 and 1e4, a shape thinner than a voxel...). Then runs each command line in
``CASES`` as its own process (``python -m distmap``) and classifies the outcome:

* ``works``: exit 0, every written grid file reads back (and a ``.vdb`` opens in
  ``vdb_print``), each level set has active voxels, finite values within its band and a
  voxel inside;
* ``refused``: exit 2, one ``error:`` line, nothing written;
* ``FAIL``: anything else (a traceback, another exit code, a timeout, junk output).

Run: ``python bench/levelset_robustness.py [--workdir DIR] [--timeout 300] [-k TEXT]``; writes
``bench/results/levelset_robustness.json`` and ``levelset_robustness.md`` (the table), with
``uptime`` before and after.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"
sys.path.insert(0, str(REPO / "tests"))

#: Command lines, ``IN`` files relative to the work folder, ``SH/`` the shared .vdb
#: folder, ``OUT`` a fresh folder per case.
CASES = """
# real files
fog SH/arnoldusd_smoke_half.vdb -o OUT/a.vdb
fog SH/arnoldusd_torus01_fog.vdb -o OUT/a.vdb
fog SH/lukasgartmair_isosurface_mesh_levelset.vdb -o OUT/a.vdb
fog SH/vtkdata_sphere_points.vdb -o OUT/a.vdb
offset SH/lukasgartmair_isosurface_mesh_levelset.vdb --distance 0.5 -o OUT/a.vdb
offset SH/lukasgartmair_isosurface_mesh_levelset.vdb --open 1 -o OUT/a.vdb
offset SH/arnoldusd_smoke_half.vdb --distance 0.5 -o OUT/a.vdb
filter SH/lukasgartmair_isosurface_mesh_levelset.vdb --mode mean -o OUT/a.vdb
filter SH/lukasgartmair_isosurface_mesh_levelset.vdb --mode gaussian -o OUT/a.vdb
filter SH/lukasgartmair_isosurface_mesh_levelset.vdb --mode median -o OUT/a.vdb
filter SH/lukasgartmair_isosurface_mesh_levelset.vdb --mode curvature --iterations 3 -o OUT/a.vdb
resample SH/lukasgartmair_isosurface_mesh_levelset.vdb --voxel-size 0.5 -o OUT/a.vdb
resample SH/lukasgartmair_isosurface_mesh_levelset.vdb --voxel-size 2 -o OUT/a.vdb
resample SH/lukasgartmair_isosurface_mesh_levelset.vdb --like SH/arnoldusd_torus01_fog.vdb -o OUT/a.vdb
lod SH/lukasgartmair_isosurface_mesh_levelset.vdb --levels 3 -o OUT/a.vdb
lod SH/lukasgartmair_isosurface_mesh_levelset.vdb --levels 8 -o OUT/a.vdb
lod SH/lukasgartmair_isosurface_mesh_levelset.vdb --levels 3 --max-normal-error 5 -o OUT/a.vdb
mesh SH/lukasgartmair_isosurface_mesh_levelset.vdb -o OUT/a.obj --json
mesh SH/lukasgartmair_isosurface_mesh_levelset.vdb -o OUT/a.stl --adaptivity 0.5
mesh SH/arnoldusd_smoke_half.vdb -o OUT/a.ply
segment SH/lukasgartmair_isosurface_mesh_levelset.vdb -o OUT/a.vdb
segment SH/vtkdata_sphere_points.vdb -o OUT/a.vdb
clip SH/lukasgartmair_isosurface_mesh_levelset.vdb --bbox -5 -5 -5 0 0 0 -o OUT/a.vdb
clip SH/lukasgartmair_isosurface_mesh_levelset.vdb --bbox 100 100 100 101 101 101 -o OUT/a.vdb
clip SH/lukasgartmair_isosurface_mesh_levelset.vdb --like SH/arnoldusd_torus01_fog.vdb -o OUT/a.vdb
csg union SH/lukasgartmair_isosurface_mesh_levelset.vdb sphere.vdb -o OUT/a.vdb
csg union SH/lukasgartmair_isosurface_mesh_levelset.vdb SH/arnoldusd_torus01_fog.vdb -o OUT/a.vdb
# converted from shared meshes and scans (.vdb, .npz, .nvdb)
offset bob.nvdb --distance 0.05 -o OUT/a.nvdb
filter spot.npz --mode median -o OUT/a.npz
resample spot.npz --voxel-size 0.05 -o OUT/a.vdb
lod bob.nvdb --levels 3 -o OUT/a.vdb
mesh spot.npz -o OUT/a.stl --json
mesh bob_moved.vdb -o OUT/a.obj --json
fog bob.nvdb -o OUT/a.vdb
segment spot.npz -o OUT/a.vdb
clip bob.nvdb --like spot.npz -o OUT/a.vdb
csg intersect spot.npz bob.nvdb -o OUT/a.vdb
csg union sphere.vdb bob.vdb -o OUT/a.vdb
csg union bob.vdb ctpitch.vdb -o OUT/a.vdb
csg union ctpitch.vdb bob.vdb -o OUT/a.vdb
resample ctpitch.vdb --like bob.vdb -o OUT/a.vdb
resample bob.vdb --like ctpitch.vdb -o OUT/a.vdb
resample mrhead.vdb --like ctpitch.vdb -o OUT/a.vdb
lod ctpitch.vdb --levels 3 -o OUT/a.vdb
lod mrhead.vdb --levels 3 --max-normal-error 5 -o OUT/a.vdb --json
filter ctpitch.vdb --mode gaussian -o OUT/a.vdb
segment ctpitch.vdb -o OUT/a.vdb
clip ctpitch.vdb --bbox -20 -50 -50 50 50 50 -o OUT/a.vdb
clip sphere.vdb --like ctpitch.vdb -o OUT/a.vdb
fog ctpitch.vdb -o OUT/a.vdb
fog ctpitch.vdb --name density2 -o OUT/a.vdb
mesh ctpitch.vdb -o OUT/a.ply --adaptivity 0.3 --json
offset ctpitch.vdb --distance 3 -o OUT/a.vdb
offset mrhead.vdb --close 8 -o OUT/a.vdb
offset mrhead.vdb --distance -6 -o OUT/a.vdb
csg intersect mrhead.vdb ctpitch.vdb -o OUT/a.vdb
# empty, tiles only, half-width 1
offset empty.vdb --distance 0.1 -o OUT/a.vdb
offset tiles_only.vdb --distance 0.1 -o OUT/a.vdb
fog tiles_only.vdb -o OUT/a.vdb
mesh tiles_only.vdb -o OUT/a.obj
segment tiles_only.vdb -o OUT/a.vdb
clip tiles_only.vdb --bbox 0 0 0 1 1 1 -o OUT/a.vdb
filter tiles_only.vdb --mode mean -o OUT/a.vdb
resample tiles_only.vdb --voxel-size 0.2 -o OUT/a.vdb
lod tiles_only.vdb --levels 2 -o OUT/a.vdb
csg union sphere.vdb tiles_only.vdb -o OUT/a.vdb
offset hw1.vdb --distance 0.05 -o OUT/a.vdb
offset hw1.vdb --distance 0.5 -o OUT/a.vdb
filter hw1.vdb --mode median --width 2 -o OUT/a.vdb
resample hw1.vdb --voxel-size 0.05 -o OUT/a.vdb
lod hw1.vdb --levels 3 -o OUT/a.vdb
mesh hw1.vdb -o OUT/a.obj --json
fog hw1.vdb -o OUT/a.vdb
segment hw1.vdb -o OUT/a.vdb
clip hw1.vdb --bbox -2 -2 0 2 2 2 -o OUT/a.vdb
csg subtract hw1.vdb sphere2.vdb -o OUT/a.vdb
# huge and emptying offsets
offset sphere.vdb --distance 2 -o OUT/a.vdb
offset sphere.vdb --distance 50 -o OUT/a.vdb
offset sphere.vdb --distance 1e30 -o OUT/a.vdb
offset sphere.vdb --distance -1.0 -o OUT/a.vdb
offset sphere.vdb --distance -5 -o OUT/a.vdb
offset sphere.vdb --distance -50 -o OUT/a.vdb
offset sphere.vdb --distance nan -o OUT/a.vdb
offset sphere.vdb --open 0.6 -o OUT/a.vdb
offset sphere.vdb --open 1.5 -o OUT/a.vdb
offset sphere.vdb --open -1 -o OUT/a.vdb
offset sphere.vdb --close 3 -o OUT/a.vdb
offset sphere.vdb --distance 0 -o OUT/a.vdb
# NaN / inf (.vdb, .npz, .nvdb)
offset nan.vdb --distance 0.1 -o OUT/a.vdb
fog nan.vdb -o OUT/a.vdb
mesh nan.vdb -o OUT/a.obj
csg union sphere2.vdb inf.vdb -o OUT/a.vdb
segment inf.vdb -o OUT/a.vdb
offset nan.npz --distance 0.1 -o OUT/a.vdb
fog nan.nvdb -o OUT/a.vdb
clip nan.npz --bbox -2 -2 0 2 2 2 -o OUT/a.vdb
# rotated and non-uniform transforms
offset sphere_rot.vdb --distance 0.2 -o OUT/a.vdb
filter sphere_rot.vdb --mode curvature -o OUT/a.vdb
resample sphere_rot.vdb --voxel-size 0.05 -o OUT/a.vdb
resample sphere.vdb --transform 0.07 -0.03 0 0.01 0.03 0.07 0 0 0 0 0.0761577 0.02 -o OUT/a.vdb
resample sphere.vdb --transform 1 0 0 0 1 0 0 0 0 0 0 0 -o OUT/a.vdb
lod sphere_rot.vdb --levels 2 -o OUT/a.vdb
mesh sphere_rot.vdb -o OUT/a.ply --json
csg union sphere_rot.vdb sphere2.vdb -o OUT/a.vdb
csg union sphere2.vdb sphere_rot.vdb -o OUT/a.vdb
clip sphere_rot.vdb --bbox -2 -2 0 2 2 2 -o OUT/a.vdb
offset sphere_nonuni.vdb --distance 0.5 -o OUT/a.vdb
filter sphere_nonuni.vdb --mode gaussian -o OUT/a.vdb
resample sphere_nonuni.vdb --voxel-size 0.1 -o OUT/a.vdb
lod sphere_nonuni.vdb --levels 2 -o OUT/a.vdb
mesh sphere_nonuni.vdb -o OUT/a.ply --json
csg intersect sphere_nonuni.vdb sphere2.vdb -o OUT/a.vdb
csg intersect sphere2.vdb sphere_nonuni.vdb -o OUT/a.vdb
fog sphere_nonuni.vdb -o OUT/a.vdb
segment sphere_nonuni.vdb -o OUT/a.vdb
# several grids in one file, grid classes
offset multi.vdb --distance 0.1 -o OUT/a.vdb
offset multi.vdb --distance 0.1 --grid small -o OUT/a.vdb
offset multi.vdb --distance 0.1 --grid density -o OUT/a.vdb
offset multi.vdb --distance 0.1 --grid nope -o OUT/a.vdb
offset multi.vdb --distance 0.1 --grid small -o OUT/a.nrrd
fog multi.vdb -o OUT/a.vdb
fog multi.vdb --name fogd --grid small -o OUT/a.vdb
segment multi.vdb -o OUT/a.vdb
lod multi.vdb --grid small --levels 2 -o OUT/a.vdb
filter multi.vdb --grid small --mode mean -o OUT/a.vdb
resample multi.vdb --grid small --voxel-size 0.05 -o OUT/a.vdb
mesh multi.vdb --grid small -o OUT/a.obj
clip multi.vdb --grid small --bbox -2 -2 0 2 2 2 -o OUT/a.vdb
csg union multi.vdb multi.vdb --grid small -o OUT/a.vdb
csg union sphere.vdb fog_as_surface.vdb -o OUT/a.vdb
offset fog_as_surface.vdb --distance 0.1 -o OUT/a.vdb
fog negbg.vdb -o OUT/a.vdb
offset bg0.vdb --distance 0.1 -o OUT/a.vdb
# CSG of different sizes, empty and degenerate results
csg union sphere.vdb far.vdb -o OUT/a.vdb
csg intersect sphere.vdb far.vdb -o OUT/a.vdb
csg subtract sphere.vdb sphere.vdb -o OUT/a.vdb
csg union sphere64.vdb sphere.vdb -o OUT/a.vdb
csg subtract mega.vdb micro.vdb -o OUT/a.vdb
csg union sphere.vdb sphere2.vdb --half-width 0 -o OUT/a.vdb
csg union sphere.vdb sphere2.vdb --half-width 1e9 -o OUT/a.vdb
# resample and lod extremes
resample sphere.vdb --voxel-size 0.0001 -o OUT/a.vdb
resample sphere.vdb --voxel-size 100 -o OUT/a.vdb
resample sphere.vdb --voxel-size 1.5 -o OUT/a.vdb
resample sphere.vdb --voxel-size 0 -o OUT/a.vdb
resample sphere.vdb --voxel-size nan -o OUT/a.vdb
resample far.vdb --voxel-size 3 -o OUT/a.vdb
resample offcentre.vdb --voxel-size 1.4 -o OUT/a.vdb
resample sphere.vdb --voxel-size 0.2 --half-width 1e9 -o OUT/a.vdb
lod sphere.vdb --levels 16 -o OUT/a.vdb
lod sphere.vdb --levels 0 -o OUT/a.vdb
lod sphere.vdb --levels 5 -o OUT/a.vdb
lod sphere.vdb --levels 3 -o OUT/a.nrrd
lod sphere.vdb --levels 3 --max-normal-error 0.001 -o OUT/a.vdb
# tiny and huge voxels, thinner than a voxel
offset micro.vdb --distance 2e-5 -o OUT/a.vdb
offset micro.vdb --distance=-5e-5 -o OUT/a.vdb
filter micro.vdb --mode mean -o OUT/a.vdb
lod micro.vdb --levels 3 -o OUT/a.vdb
mesh micro.vdb -o OUT/a.obj --json
offset mega.vdb --distance 2e4 -o OUT/a.vdb
resample mega.vdb --voxel-size 2e4 -o OUT/a.vdb
mesh mega.vdb -o OUT/a.obj --json
filter tiny.vdb --mode median --width 2 -o OUT/a.vdb
filter tiny.vdb --mode curvature --iterations 50 -o OUT/a.vdb
segment two.vdb -o OUT/a.npz --json
segment dust.vdb -o OUT/a.vdb
segment two.vdb -o OUT/a.nrrd
# filter options
filter sphere.vdb --mode mean --width 0 -o OUT/a.vdb
filter sphere.vdb --mode mean --width 1000 -o OUT/a.vdb
filter sphere.vdb --mode mean --iterations 100000 -o OUT/a.vdb
# clip regions
clip sphere.vdb --bbox 1 1 1 0 0 0 -o OUT/a.vdb
clip sphere.vdb --bbox 0 0 0 nan 1 1 -o OUT/a.vdb
clip sphere.vdb --bbox 0 0 0 0 0 0 -o OUT/a.vdb
clip sphere.vdb --like far.vdb -o OUT/a.vdb
clip sphere.vdb --like empty.vdb -o OUT/a.vdb
clip sphere.vdb --like nosuch.vdb -o OUT/a.vdb
clip sphere.vdb --like SH/vtkdata_sphere_points.vdb -o OUT/a.vdb
clip sphere.vdb --bbox -2 -2 0 2 2 2 --cut bogus -o OUT/a.vdb
clip mega.vdb --like micro.vdb -o OUT/a.vdb
# output paths
offset sphere.vdb --distance 0.1 -o OUT/exists.vdb
offset sphere.vdb --distance 0.1 -o sphere.vdb
offset sphere.vdb --distance 0.1 -o OUT/nodir/a.vdb
offset sphere.vdb --distance 0.1 -o OUT/nodir/a.vdb --parents
offset sphere.vdb --distance 0.1 -o OUT/a.xyz
offset sphere.vdb --distance 0.1 -o OUT
offset sphere.vdb --distance 0.1 -o OUT/a.nii.gz
mesh sphere.vdb -o OUT/a.vdb
mesh sphere.vdb -o OUT/nodir/a.obj
mesh sphere.vdb -o OUT/a.ply --adaptivity 2
fog sphere.vdb -o OUT/a.obj
fog sphere.vdb -o OUT/a.nii
segment sphere.vdb -o OUT/a.txt
"""


#: What the first run of these cases found (2026-12-24, session 8), each fixed with a test in
#: tests/test_levelset/test_robustness.py; the table below is the run after the fixes.
FINDINGS = """\
Found before the fixes (each now fixed, with a test in `tests/test_levelset/test_robustness.py`):

| command, input | was | now |
|---|---|---|
| `offset sphere --distance 50` (500 voxels) | ran > 120 s (hours: the field widened to 6e8 voxels) | exit 2 at once: band budget (8 GiB at 512 B a voxel) with the estimate |
| `offset sphere --distance -50` | the same widening before "leaves nothing" | exit 2 at once: no point is deeper than half the tree's narrowest side |
| `csg union bob.vdb ctpitch.vdb` (voxel 0.039 vs 0.81 mm) | killed for memory (rc -9) | exit 2: band budget |
| `resample sphere --voxel-size 0.0001`, `resample ctpitch --like bob` | killed for memory | exit 2: band budget |
| `lod sphere --levels 16` | killed for memory (coarse re-distancing grows with the square of the voxel ratio) | exit 2: voxels larger than the whole grid |
| `csg subtract mega micro` (voxels 1e4 and 1e-5) | C++ abort (rc -6, std::vector past max_size) | exit 2: B smaller than one of A's voxels |
| `resample far --voxel-size 3`, `resample offcentre --voxel-size 1.4` | exit 0, a level set with no voxel inside (no surface) | exit 2 |
| `csg subtract sphere sphere` | exit 0, values 0..0.3, no inside | exit 2 |
| `segment`/`clip` of a tiles-only level set | exit 0, the tiles written as a shape | exit 2 (every command): no leaves, no band |
| `offset mrhead --close 8` (an MR scan) | exit 0, active values past the background: distmap's own reader refused the file | values clamped to the band |
| any command on a `.npz`/`.nvdb` holding NaN | ran (the .vdb reader refuses NaN, these did not) | exit 2, naming the file |
| `fog` of a level set with background -0.3 | exit 0, a density of the outside | exit 2 |
| `offset multi.vdb --grid small -o x.nrrd` | wrote the untouched grid `big` | writes the result `small` |
| `lod`/`segment` into `.nrrd`/`.nii` | exit 0, all grids but one lost | exit 2 (lod before any work) |
| `mesh bob_moved.vdb --json` (recorded source gone) | wrote the .obj, then exit 2 | exit 0, the recorded path in the report as `source_recorded`, never opened |
| `mesh --json --source notes.txt` | wrote the .obj, then exit 2 | exit 2, nothing written |
| errors of offset, csg, filter, resample, lod, mesh | did not name the file | `distmap offset: error: sphere.vdb: ...` |
| `resample --transform ...` | no such option (issue 19 names it) | any [R\\|t] from the command line |
| `segment dust.vdb` (3,375 one-voxel pieces in 64^3 voxels; found after the run below) | 5.2 GB peak, 39 s | 1.6 GB (the output's size), the same grids |

Known, not changed: an existing output file is replaced without `--overwrite` (only the inputs
are protected, as in `convert`). Fixed after the run: `--distance -5e-5` (a negative number in
exponent notation, which argparse took for an option) is read as a value.
"""


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _distmap(*args, cwd) -> None:
    subprocess.run([sys.executable, "-m", "distmap", *map(str, args), "-q"], cwd=cwd, check=True,
                   capture_output=True, timeout=600)


def make_inputs(work: Path) -> None:
    """The real conversions and the hostile grids, in ``work``."""
    from conftest import dense_sphere_grid

    from distmap.converters.dispatch import write_path
    from distmap.formats.grid import Grid, GridClass, GridSet
    from distmap.formats.transform import Transform
    from distmap.levelset.csg import csg

    _distmap("convert", DATA / "meshes/classic/bob_small.ply", "-o", "bob.vdb", "--resolution", 48, cwd=work)
    _distmap("convert", DATA / "meshes/classic/spot.obj", "-o", "spot.npz", "--resolution", 48, cwd=work)
    _distmap("convert", "bob.vdb", "-o", "bob.nvdb", cwd=work)
    _distmap("convert", DATA / "scans/HeadMRVolume/HeadMRVolume.mhd", "-o", "mrhead.vdb", "--iso", 41, cwd=work)
    _distmap("convert", DATA / "scans/CT_pitch.nii.gz", "-o", "ctpitch.vdb", "--iso", 89, cwd=work)
    # a grid converted elsewhere: its recorded source mesh is not here
    shutil.copy(DATA / "meshes/classic/bob_small.ply", work / "bob_copy.ply")
    _distmap("convert", "bob_copy.ply", "-o", "bob_moved.vdb", "--resolution", 32, cwd=work)
    (work / "bob_copy.ply").unlink()

    def put(name, *grids, **meta):
        write_path(work / name, GridSet(grids, metadata=meta))

    s = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    put("sphere.vdb", s)
    put("sphere2.vdb", dense_sphere_grid(radius=0.8, voxel_size=0.07, center=(0.9, 0, 0)))
    th = 0.4
    m = np.eye(4)
    m[:3, :3] = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]]) * 0.1
    put("sphere_rot.vdb", s.replace(transform=Transform(m)))
    m = np.eye(4)
    m[:3, :3] = np.diag([0.1, 0.1, 0.2])
    put("sphere_nonuni.vdb", s.replace(transform=Transform(m)))
    t = Transform.uniform(0.1)
    none = (np.zeros((0, 3), int), np.zeros((0, 8, 8, 8), np.float32))
    put("empty.vdb", Grid(*none, transform=t, background=0.3))
    put("tiles_only.vdb", Grid(*none, transform=t, background=0.3, tile_origins=[[0, 0, 0], [8, 0, 0]],
                               tile_levels=[1, 1], tile_values=[-0.3, -0.3], tile_active=[True, True]))
    put("hw1.vdb", dense_sphere_grid(radius=1.0, voxel_size=0.1, half_width=1.0))
    near = np.argwhere(s.leaf_active & (np.abs(s.leaf_values) < 0.05))[:5]
    for name, bad in (("nan", np.nan), ("inf", np.inf)):
        v = s.leaf_values.copy()
        v[tuple(near.T)] = bad
        put(f"{name}.vdb", s.replace(leaf_values=v))
        if name == "nan":
            with np.errstate(invalid="ignore"):
                put("nan.npz", s.replace(leaf_values=v))
                put("nan.nvdb", s.replace(leaf_values=v))
    put("fog_as_surface.vdb", s.replace(grid_class=GridClass.FOG_VOLUME))
    put("multi.vdb", s.replace(name="big"), dense_sphere_grid(radius=0.5, voxel_size=0.1).replace(name="small"),
        s.replace(name="density", grid_class=GridClass.FOG_VOLUME), owner="robustness")
    put("bg0.vdb", s.replace(background=0.0))
    put("negbg.vdb", s.replace(background=-0.3, leaf_values=-s.leaf_values))
    put("sphere64.vdb", dense_sphere_grid(radius=1.0, voxel_size=0.1, dtype="float64"))
    put("two.vdb", csg(dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(-1.2, 0, 0)),
                       dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(1.2, 0, 0)), "union"))
    put("far.vdb", dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(10, 0, 0)))
    put("offcentre.vdb", dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(10.65, 0, 0)))
    put("tiny.vdb", dense_sphere_grid(radius=0.12, voxel_size=0.1))
    put("micro.vdb", dense_sphere_grid(radius=1e-4, voxel_size=1e-5))
    put("mega.vdb", dense_sphere_grid(radius=1e5, voxel_size=1e4))
    dust = np.full((64, 64, 64), 0.3, np.float32)
    dust[2:62:4, 2:62:4, 2:62:4] = -0.05  # 3,375 one-voxel pieces, 4 voxels apart
    put("dust.vdb", Grid.from_dense(dust, transform=t, background=0.3))


def _check_outputs(folder: Path) -> tuple[list[str], list[str]]:
    """(notes, problems) of every file a case wrote."""
    from distmap.converters.dispatch import read_path

    notes, problems = [], []
    for f in sorted(folder.rglob("*")):
        if not f.is_file():
            continue
        if f.suffix == ".vdb":
            p = subprocess.run(["vdb_print", str(f)], capture_output=True, text=True)
            if p.returncode != 0:
                problems.append(f"vdb_print fails on {f.name}")
        if f.suffix not in (".vdb", ".npz", ".nvdb"):
            notes.append(f.name)
            continue
        try:
            gs = read_path(f)
        except Exception as exc:  # noqa: BLE001 - the finding is that it does not read back
            problems.append(f"{f.name} does not read back: {exc}")
            continue
        for g in gs.grids:
            if not np.all(np.isfinite(g.leaf_values)):
                problems.append(f"{g.name!r} has non-finite values")
            if g.grid_class.value != "level_set":
                continue
            v = g.leaf_values[g.leaf_active]
            if g.active_voxels == 0:
                problems.append(f"{g.name!r} is empty")
            if v.size and np.abs(v).max() > g.background * (1 + 1e-5):
                problems.append(f"{g.name!r} has values past its background")
            lows = ([float(g.leaf_values.min())] if g.leaf_count else []) + (
                [float(g.tile_values.min())] if g.tile_count else [])
            if not lows or min(lows) >= 0:
                problems.append(f"{g.name!r} has no voxel inside")
        listed = ", ".join(f"{g.name or repr(g.name)} ({g.grid_class.value}, {g.active_voxels:,})"
                           for g in gs.grids[:8])
        notes.append(f"{f.name}: {listed}" + (f" and {len(gs) - 8} more" if len(gs) > 8 else ""))
    return notes, problems


def run_cases(work: Path, timeout: float, only: str | None = None) -> list[dict]:
    rows = []
    shared = DATA / "vdb"
    cases = [c for c in CASES.splitlines() if c.strip() and not c.startswith("#") and (only is None or only in c)]
    for i, line in enumerate(cases):
        out = work / "out" / str(i)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        if "OUT/exists.vdb" in line:
            (out / "exists.vdb").write_bytes(b"old")
        argv = shlex.split(line.replace("OUT", str(out)).replace("SH/", f"{shared}/"))
        t0 = time.perf_counter()
        try:
            p = subprocess.run([sys.executable, "-m", "distmap", *argv], cwd=work, capture_output=True, text=True,
                               timeout=timeout)
            rc, err = p.returncode, p.stderr
        except subprocess.TimeoutExpired:
            rc, err = "timeout", ""
        seconds = time.perf_counter() - t0
        notes, problems = _check_outputs(out)
        lines = [x for x in err.strip().splitlines() if x]
        message = next((x for x in lines if "error:" in x or "failed:" in x), lines[-1] if lines else "")
        if "Traceback" in err:
            problems.append("traceback")
        if rc == 0 and not problems:
            outcome = "works"
        elif rc == 2 and not problems and not notes and "error:" in message:
            outcome = "refused"
        else:
            outcome = "FAIL"
        rows.append({"command": line, "outcome": outcome, "exit": rc, "seconds": round(seconds, 2),
                     "message": message, "written": notes, "problems": problems})
        print(f"[{i}] {outcome:7} {rc!s:>7} {seconds:6.1f}s  {line}\n          {message or '; '.join(notes)}",
              flush=True)
    return rows


def write_table(rows: list[dict], path: Path, *, load: list[str]) -> None:
    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    n = {k: sum(r["outcome"] == k for r in rows) for k in ("works", "refused", "FAIL")}
    lines = [
        "# Level-set commands on real and hostile inputs",
        "",
        "Written by `bench/levelset_robustness.py` (inputs: the shared `.vdb` files under `SH/`, grids",
        "converted from shared meshes and scans, and hostile grids built by the script; see its",
        "docstring). Outcome: **works** (exit 0, every written grid reads back, a `.vdb` opens in",
        "`vdb_print`, each level set non-empty, finite, within its band, with a voxel inside),",
        "**refused** (exit 2, one error line, nothing written), **FAIL** (anything else).",
        "",
        f"{len(rows)} cases: {n['works']} work, {n['refused']} refused, {n['FAIL']} fail. Load: "
        + " / ".join(load) + ".",
        "",
        FINDINGS,
        "| command | outcome | s | message or output |",
        "|---|---|---|---|",
    ]
    for r in rows:
        what = r["message"] if r["outcome"] != "works" else "; ".join(r["written"])
        if r["problems"]:
            what = "; ".join(r["problems"]) + (f" ({what})" if what else "")
        lines.append(f"| `{cell(r['command'])}` | {r['outcome']} | {r['seconds']:.1f} | {cell(what)[:300]} |")
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=None, help="where to build inputs (default a temp folder)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per case")
    ap.add_argument("-k", dest="only", default=None, help="only the cases whose line contains this (a trial run)")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="distmap-robustness-"))
    work.mkdir(parents=True, exist_ok=True)
    load = [_uptime()]
    make_inputs(work)
    rows = run_cases(work, args.timeout, args.only)
    load.append(_uptime())
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "levelset_robustness.json").write_text(json.dumps({"load": load, "cases": rows}, indent=1))
    write_table(rows, RESULTS / "levelset_robustness.md", load=load)
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
