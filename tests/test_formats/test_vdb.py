"""The .vdb codec against real OpenVDB (vdb_print, pyopenvdb, adobe-lagrange) and itself.

Real OpenVDB checks skip (with the reason) only when the tools are missing. Kernels
of ``formats/_vdb_kernels.py`` are compared with slow, obvious Python oracles.
"""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import blosc
import numpy as np
import pytest
from conftest import SYSTEM_PYTHON, dense_sphere_grid, have_pyopenvdb, have_vdb_print

try:
    import lagrange
except ImportError:
    lagrange = None

from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats import _vdb_kernels as K
from distmap.formats import _vdb_meta as M
from distmap.formats import vdb
from distmap.formats._vdb_stream import ByteReader
from distmap.formats._vdb_values import NodeFlag, ValueCodec, decode_nodes, encode_nodes
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import Transform

HERE = Path(__file__).resolve().parent
DUMP = HERE.parent / "pyopenvdb_dump.py"
HAVE_PYOPENVDB = have_pyopenvdb()
HAVE_VDB_PRINT = have_vdb_print()
needs_pyopenvdb = pytest.mark.skipif(not HAVE_PYOPENVDB, reason="pyopenvdb (python3-openvdb) not installed")
needs_vdb_print = pytest.mark.skipif(not HAVE_VDB_PRINT, reason="vdb_print (libopenvdb-tools) not installed")
SHARED_FLOAT_FILES = [
    "arnoldusd_smoke_half.vdb",  # format 222, Houdini, half-float fog
    "lukasgartmair_isosurface_mesh_levelset.vdb",  # format 223, level set, blosc
    "arnoldusd_torus01_fog.vdb",  # format 224, fog, blosc
]
COMPRESSIONS = ["blosc", "zip", "none"]


# -- helpers ----------------------------------------------------------------------------
def pyopenvdb_dump(path: Path, tmp_path: Path, probe=None, *, voxels=True, dense=None) -> tuple[dict, dict]:
    """What OpenVDB itself reads from ``path`` (see tests/pyopenvdb_dump.py).

    Returns the file metadata and, per float grid name, its info dict with the
    arrays added (``ijk``, ``values``, ``probe_values``, ...). OpenVDB lists grids by
    name, not in file order, hence the dict.
    """
    out = tmp_path / f"{path.stem}.dump.npz"
    cmd = [SYSTEM_PYTHON, str(DUMP), str(path), str(out)]
    if probe is not None:
        np.save(tmp_path / "probe.npy", np.asarray(probe, dtype=np.int64))
        cmd += ["--probe", str(tmp_path / "probe.npy")]
    if not voxels:
        cmd.append("--no-voxels")
    if dense is not None:
        cmd.append("--dense=" + ",".join(str(int(x)) for x in dense))
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    with np.load(out) as d:
        arrays = {k: d[k] for k in d.files}
    info = json.loads(bytes(arrays.pop("info")))
    grids = {}
    floats = [g for g in info["grids"] if not g.get("skipped")]
    for k, g in enumerate(floats):
        g.update({key[len(f"g{k}_"):]: a for key, a in arrays.items() if key.startswith(f"g{k}_")})
        grids[g["name"]] = g
    return info["file_metadata"], grids


def vdb_print(path: Path) -> list[dict]:
    """Per grid: name, class, background, active voxel count from ``vdb_print -l -m``."""
    out = subprocess.run(["vdb_print", "-l", "-m", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    grids = []
    for block in out.stdout.split("\nName: ")[1:]:
        fields = {"name": block.splitlines()[0].strip()}
        for key, pat in (("type", r"Type: (\S+)"), ("background", r"Background value: (\S+)"),
                         ("active_voxels", r"Number of active voxels:\s+([\d,]+)"),
                         ("class", r"\n\s+class: (.+)"), ("compression", r"file_compression: (.+)")):
            m = re.search(pat, block)
            fields[key] = m.group(1).strip() if m else None
        if fields["active_voxels"] is not None:
            fields["active_voxels"] = int(fields["active_voxels"].replace(",", ""))
        grids.append(fields)
    return grids


def sorted_active(ijk, values):
    order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    return np.asarray(ijk)[order], np.asarray(values, dtype=np.float64)[order]


def fog_with_tiles(dtype="float32") -> Grid:
    """A fog grid with leaves and tiles at all three levels, active and inactive."""
    rng = np.random.default_rng(7)
    origins = np.array([[0, 0, 0], [8, 0, 0], [-16, 8, 24], [120, -8, 0]])
    values = rng.random((4, 8, 8, 8)).astype(dtype)
    active = rng.random((4, 8, 8, 8)) < 0.6
    values[~active] = 0.0
    values[2][~active[2]] = 0.25  # a second inactive value in one leaf
    return Grid(
        origins, values, active, transform=Transform.uniform(0.5, origin=(1.0, -2.0, 0.5)), background=0.0,
        grid_class=GridClass.FOG_VOLUME, name="density",
        tile_origins=[[16, 0, 0], [24, 8, 0], [256, 0, 0], [384, 128, 0], [8192, 0, -4096]],
        tile_levels=[1, 1, 2, 2, 3], tile_values=[1.0, 0.5, 0.75, 0.125, 0.25],
        tile_active=[True, False, True, False, True],
        metadata={"source": "test", "count": 3, "scale": 0.5, "flag": True,
                  "ivec": (1, -2, 3), "dvec": (0.5, 1.5, -2.0)},
    )


@pytest.fixture(scope="module")
def sphere() -> Grid:
    return dense_sphere_grid(radius=1.0, voxel_size=0.05, center=(0.05, -0.1, 0.2))


@pytest.fixture(scope="module")
def grid_set(sphere) -> GridSet:
    d64 = dense_sphere_grid(radius=0.5, voxel_size=0.05, dtype="float64").replace(name="double")
    return GridSet([sphere, fog_with_tiles(), d64], metadata={"project": "distmap tests", "run": 2})


@pytest.fixture(scope="module")
def sphere_fine() -> Grid:
    """Issue 2's acceptance grid: sphere of radius 1 at voxel size 0.01 (a 211^3 dense build)."""
    return dense_sphere_grid(radius=1.0, voxel_size=0.01)


# -- distmap -> distmap ---------------------------------------------------------------------
@pytest.mark.parametrize("active_mask", [True, False], ids=["mask", "nomask"])
@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_round_trip_is_bit_identical(tmp_path, grid_set, compression, active_mask):
    path = tmp_path / "g.vdb"
    vdb.write(path, grid_set, compression=compression, active_mask=active_mask)
    back = vdb.read(path)
    assert list(back) == list(grid_set)
    for name, g in grid_set.items():
        assert back[name].equals(g), name
        assert dict(back[name].metadata) == dict(g.metadata), name
    assert back["double"].dtype == np.float64
    assert back.metadata["project"] == "distmap tests" and back.metadata["run"] == 2
    assert back.metadata["creator"] == vdb.CREATOR


def test_level_set_inactive_voxels_keep_their_sign(tmp_path, sphere):
    inside = sphere.leaf_values[~sphere.leaf_active]
    assert np.count_nonzero(inside == -sphere.background) > 0  # the grid has inside inactive voxels
    assert np.count_nonzero(inside == sphere.background) > 0
    vdb.write(tmp_path / "s.vdb", sphere)
    back = vdb.read(tmp_path / "s.vdb")["surface"]
    assert np.array_equal(back.leaf_values, sphere.leaf_values)
    assert np.array_equal(back.leaf_active, sphere.leaf_active)
    inside_tiles = (back.tile_levels == 1) & (back.tile_values == -sphere.background)
    assert inside_tiles.sum() == sphere.tile_count > 0


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_half_float_round_trip_is_within_half_precision(tmp_path, grid_set, compression):
    path = tmp_path / "h.vdb"
    vdb.write(path, grid_set, compression=compression, half=True)
    back = vdb.read(path)
    for name, g in grid_set.items():
        b = back[name]
        assert b.dtype == g.dtype
        assert np.array_equal(b.leaf_active, g.leaf_active)
        ref = g.leaf_values.astype(np.float16).astype(g.dtype)
        assert np.array_equal(b.leaf_values, ref), name
        assert np.abs(b.leaf_values - g.leaf_values).max() <= 2**-11 * np.abs(g.leaf_values).max()
        assert b.background == float(np.float16(g.background))


def test_instanced_grids_are_written_once(tmp_path, sphere):
    moved = sphere.replace(name="moved", transform=Transform.uniform(0.05, origin=(5.0, 0.0, 0.0)))
    vdb.write(tmp_path / "one.vdb", sphere)
    vdb.write(tmp_path / "two.vdb", GridSet([sphere, moved]))
    extra = (tmp_path / "two.vdb").stat().st_size - (tmp_path / "one.vdb").stat().st_size
    assert 0 < extra < 2000  # descriptor, metadata and transform only
    back = vdb.read(tmp_path / "two.vdb")
    assert back["surface"].equals(sphere) and back["moved"].equals(moved)
    only = vdb.read(tmp_path / "two.vdb", names=["moved"])
    assert list(only) == ["moved"] and only["moved"].equals(moved)


def test_transforms_round_trip_exactly(tmp_path, sphere):
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0, 0.5], [s, c, 0, -1.0], [0, 0, 1, 2.0], [0, 0, 0, 1]]) @ np.diag([0.05, 0.05, 0.05, 1])
    grids = [
        sphere.replace(name="uniform"),
        sphere.replace(name="aniso", transform=Transform.from_affine(np.diag([0.1, 0.2, 0.05, 1.0]))),
        sphere.replace(name="flipped", transform=Transform.from_affine(np.diag([-0.1, 0.1, 0.1, 1.0]))),
        sphere.replace(name="affine", transform=Transform.from_affine(rot)),
    ]
    vdb.write(tmp_path / "t.vdb", grids)
    back = vdb.read(tmp_path / "t.vdb")
    for g in grids:
        assert back[g.name].transform == g.transform, g.name


def test_empty_and_unnamed_grids(tmp_path):
    empty = Grid(np.zeros((0, 3)), np.zeros((0, 8, 8, 8), np.float32), transform=Transform.uniform(1.0),
                 background=3.0, name="")
    vdb.write(tmp_path / "e.vdb", empty)
    back = vdb.read(tmp_path / "e.vdb")
    assert list(back) == [""] and back[""].equals(empty)


# -- real OpenVDB reads our files ---------------------------------------------------------------
@needs_vdb_print
@pytest.mark.parametrize("half", [False, True], ids=["full", "half"])
def test_vdb_print_lists_our_grids(tmp_path, grid_set, half):
    path = tmp_path / "g.vdb"
    vdb.write(path, grid_set, half=half)
    info = {g["name"]: g for g in vdb_print(path)}  # vdb_print lists grids by name
    assert sorted(info) == sorted(grid_set)
    for g in grid_set.grids:
        got = info[g.name]
        assert got["type"] == ("Tree_double_5_4_3" if g.dtype == np.float64 else "Tree_float_5_4_3")
        assert got["class"] == {"level_set": "level set", "fog_volume": "fog volume"}[g.grid_class.value]
        assert float(got["background"]) == pytest.approx(g.background, rel=1e-3 if half else 1e-6)
        assert got["active_voxels"] == g.active_voxels
        assert got["compression"] == "blosc + active values"


@needs_pyopenvdb
@pytest.mark.parametrize("half", [False, True], ids=["float", "half"])
@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_pyopenvdb_reads_our_files(tmp_path, grid_set, compression, half):
    path = tmp_path / "g.vdb"
    floats = GridSet([grid_set["surface"], grid_set["density"]])  # pyopenvdb has no DoubleGrid
    vdb.write(path, floats, compression=compression, half=half)
    rng = np.random.default_rng(3)
    probe = np.concatenate([rng.integers(-16, 17, size=(3000, 3)),
                            [[16, 0, 0], [28, 12, 3], [300, 7, 9], [8192 + 5, 3, -2000], [9000, 0, 0]]])
    file_meta, seen = pyopenvdb_dump(path, tmp_path, probe)
    assert sorted(seen) == sorted(floats)
    for g in floats.grids:
        got = seen[g.name]
        assert got["active_voxels"] == g.active_voxels
        assert got["background"] == pytest.approx(g.background, rel=1e-3 if half else 1e-7)
        assert got["save_float_as_half"] is half
        ijk, values = sorted_active(*g.active_ijk())
        got_ijk, got_values = sorted_active(got["ijk"], got["values"])
        assert np.array_equal(got_ijk, ijk)
        ref = values.astype(np.float32).astype(np.float16) if half else values.astype(np.float32)
        assert np.array_equal(got_values, ref.astype(np.float64))
        # Inactive values (a level set's -background inside) and tiles, through an accessor.
        expect = g.values_at_ijk(probe)
        if half:
            expect = np.where(g.is_active_ijk(probe) | (g.grid_class is GridClass.FOG_VOLUME),
                              expect.astype(np.float32).astype(np.float16),
                              np.sign(expect) * float(np.float16(g.background)))
        assert np.array_equal(got["probe_values"], expect.astype(np.float32).astype(np.float64))
        assert np.array_equal(got["probe_active"], g.is_active_ijk(probe))
    assert seen["density"]["metadata"]["ivec"] == [1, -2, 3]
    assert seen["density"]["metadata"]["dvec"] == [0.5, 1.5, -2.0]
    assert file_meta["creator"] == vdb.CREATOR


@needs_pyopenvdb
def test_pyopenvdb_sees_our_transforms(tmp_path, sphere):
    c, s = np.cos(0.4), np.sin(0.4)
    affine = np.array([[0.1 * c, -0.2 * s, 0, 1.5], [0.1 * s, 0.2 * c, 0, -1.0], [0, 0, 0.05, 2.0], [0, 0, 0, 1]])
    grids = [sphere.replace(name="aniso", transform=Transform.from_affine(np.diag([0.1, 0.2, 0.05, 1.0]))),
             sphere.replace(name="affine", transform=Transform.from_affine(affine))]
    vdb.write(tmp_path / "t.vdb", grids)
    _, seen = pyopenvdb_dump(tmp_path / "t.vdb", tmp_path)
    unit = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    for g in grids:
        assert np.allclose(seen[g.name]["frame"], g.transform.index_to_world(unit), rtol=0, atol=1e-12), g.name


@pytest.mark.skipif(lagrange is None, reason="adobe-lagrange not installed")
def test_lagrange_loads_our_files(tmp_path, sphere):
    for compression in COMPRESSIONS:
        path = tmp_path / f"s_{compression}.vdb"
        vdb.write(path, sphere, compression=compression)
        g = lagrange.volume.Grid.load(path)
        assert g.num_active_voxels == sphere.active_voxels
        assert g.voxel_size == pytest.approx([sphere.voxel_size] * 3)
        pts = np.random.default_rng(5).uniform(-1.3, 1.3, size=(2000, 3))
        got = g.sample_trilinear_world_space(pts)
        assert np.allclose(got, sphere.sample_trilinear(pts), rtol=0, atol=1e-6), compression


# -- we read real OpenVDB's files ---------------------------------------------------------------
@needs_pyopenvdb
@pytest.mark.parametrize("name", SHARED_FLOAT_FILES)
def test_shared_files_hold_the_values_openvdb_reads(tmp_path, data_dir, name):
    """Every value of the active bounding box (active or not), counts, class, transform."""
    path = data_dir / "vdb" / name
    gs = vdb.read(path)
    (g,) = gs.grids
    lo, hi = g.bbox_index
    lo, shape = lo - 2, hi - lo + 5
    _, seen = pyopenvdb_dump(path, tmp_path, voxels=False, dense=[*lo, *shape])
    got = seen[g.name]
    assert g.active_voxels == got["active_voxels"]
    assert g.leaf_count == got["leaf_count"]
    assert g.background == got["background"]
    assert g.grid_class.value.replace("_", " ") == got["class"]
    unit = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.allclose(got["frame"], g.transform.index_to_world(unit), rtol=0, atol=1e-12)
    assert np.array_equal(g.to_dense(lo, shape), got["dense"])


@needs_pyopenvdb
@pytest.mark.parametrize("name", [pytest.param(SHARED_FLOAT_FILES[0], marks=pytest.mark.slow),
                                  *SHARED_FLOAT_FILES[1:]])
def test_shared_files_have_the_active_voxels_openvdb_reads(tmp_path, data_dir, name):
    path = data_dir / "vdb" / name
    gs = vdb.read(path)
    _, seen = pyopenvdb_dump(path, tmp_path)
    assert sorted(gs) == sorted(seen)
    for g in gs.grids:
        ijk, values = sorted_active(*g.active_ijk())
        got_ijk, got_values = sorted_active(seen[g.name]["ijk"], seen[g.name]["values"])
        assert np.array_equal(ijk, got_ijk)
        assert np.array_equal(values, got_values)


@needs_pyopenvdb
@pytest.mark.parametrize("half", [False, True], ids=["float", "half"])
def test_files_written_by_openvdb_read_back(tmp_path, half):
    path = tmp_path / "ov.vdb"
    script = (
        "import pyopenvdb as v, sys\n"
        "g = v.createLevelSetSphere(radius=1.0, center=(0.3, -0.2, 0.1), voxelSize=0.07)\n"
        "g.name = 'ls'; g.saveFloatAsHalf = sys.argv[2] == '1'\n"
        "f = v.FloatGrid(0.0); f.name = 'fog'; f.gridClass = v.GridClass.FOG_VOLUME\n"
        "f.fill((0, 0, 0), (255, 127, 135), 0.5)\n"  # aligned: level-2 and level-1 tiles, no leaves
        "f.fill((300, 3, 3), (305, 6, 9), 0.7)\n"  # two leaves
        "f.fill((4096, 0, 0), (8191, 4095, 4095), 0.25, False)\n"  # an inactive root tile
        "v.write(sys.argv[1], [g, f], metadata={'note': 'from pyopenvdb'})\n"
    )
    subprocess.run([SYSTEM_PYTHON, "-c", script, str(path), "1" if half else "0"], check=True, timeout=60)
    probe = np.array([[4100, 5, 5], [100, 3, 3], [0, 0, 0], [-5, 0, 0], [302, 4, 4]])
    gs = vdb.read(path)
    file_meta, seen = pyopenvdb_dump(path, tmp_path, probe=probe)
    assert list(gs) == ["ls", "fog"] and gs.metadata["note"] == file_meta["note"] == "from pyopenvdb"
    for g in gs.grids:
        got = seen[g.name]
        assert g.active_voxels == got["active_voxels"]
        ijk, values = sorted_active(*g.active_ijk())
        got_ijk, got_values = sorted_active(got["ijk"], got["values"])
        assert np.array_equal(ijk, got_ijk) and np.array_equal(values, got_values)
        assert np.array_equal(g.values_at_ijk(probe), got["probe_values"])
        assert np.array_equal(g.is_active_ijk(probe), got["probe_active"])
    fog = gs["fog"]
    assert set(fog.tile_levels.tolist()) == {1, 2, 3}
    assert fog.values_at_ijk([[5000, 10, 10]])[0] == 0.25 and not fog.is_active_ijk([[5000, 10, 10]])[0]


@pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool (libopenvdb-tools) not installed")
def test_stream_files_without_grid_offsets_and_duplicate_names(tmp_path):
    """OpenVDB's io::Stream (vdb_tool writing to stdout) stores no grid offsets."""
    make = ["vdb_tool", "-sphere", "voxel=0.1", "radius=1", "-sphere", "voxel=0.1", "radius=0.5", "-write"]
    with open(tmp_path / "stream.vdb", "wb") as f:
        subprocess.run(make + ["stdout.vdb"], stdout=f, check=True, timeout=60)
    subprocess.run(make + [str(tmp_path / "file.vdb")], check=True, capture_output=True, timeout=60)
    r = ByteReader((tmp_path / "stream.vdb").read_bytes(), source="s")
    assert not M.read_header(r).has_grid_offsets
    stream, file = vdb.read(tmp_path / "stream.vdb"), vdb.read(tmp_path / "file.vdb")
    assert list(stream) == list(file) == ["sphere", "sphere[1]"]  # OpenVDB's names for duplicates
    for name in stream:
        assert stream[name].equals(file[name]), name
    if HAVE_VDB_PRINT:
        assert [g["active_voxels"] for g in vdb_print(tmp_path / "stream.vdb")] == [
            g.active_voxels for g in stream.grids]
    only = vdb.read(tmp_path / "stream.vdb", names=["sphere[1]"])
    assert list(only) == ["sphere[1]"] and only["sphere[1]"].equals(file["sphere[1]"])


def test_points_only_file_is_unsupported(data_dir):
    path = data_dir / "vdb" / "vtkdata_sphere_points.vdb"
    with pytest.raises(UnsupportedFormatError, match=r"no float or double grid.*'points' \(Tree_ptdataidx32_5_4_3\)"):
        vdb.read(path)


def _splice(out: Path, sources: list[tuple[Path, int]]) -> None:
    """A file holding grid ``i`` of each source (grid sections are position-independent)."""
    header = M.encode_header() + M.encode_metadata({}) + struct.pack("<i", len(sources))
    parts, pos = [header], len(header)
    for src, i in sources:
        r = ByteReader(src.read_bytes(), source=str(src))
        M.read_header(r)
        M.read_metadata(r, "file")
        r.i32("count")
        for _ in range(i + 1):
            gd = M.read_descriptor(r, 0)
            r.seek(gd.end_pos, "end")
        body = bytes(r.buf[gd.grid_pos : gd.end_pos])
        size = M.descriptor_size(gd.unique_name, gd.type_name, gd.half, gd.instance_parent)
        gp = pos + size
        bp = gp + (gd.block_pos - gd.grid_pos) if gd.block_pos else 0
        parts += [M.encode_descriptor(gd.unique_name, gd.type_name, gd.half, gd.instance_parent, gp, bp,
                                      gp + len(body)), body]
        pos = gp + len(body)
    out.write_bytes(b"".join(parts))


def test_points_grid_beside_float_grids_is_skipped(tmp_path, data_dir, sphere):
    ours = tmp_path / "s.vdb"
    vdb.write(ours, sphere)
    mixed = tmp_path / "mixed.vdb"
    _splice(mixed, [(data_dir / "vdb" / "vtkdata_sphere_points.vdb", 0), (ours, 0)])
    if HAVE_VDB_PRINT:  # the spliced file is a valid VDB file for OpenVDB too
        assert sorted(g["name"] for g in vdb_print(mixed)) == ["points", "surface"]
    gs = vdb.read(mixed)
    assert list(gs) == ["surface"] and gs["surface"].equals(sphere)
    assert list(vdb.read(mixed, names="surface")) == ["surface"]
    with pytest.raises(UnsupportedFormatError, match="grid 'points' has type 'Tree_ptdataidx32_5_4_3'"):
        vdb.read(mixed, names=["surface", "points"])
    with pytest.raises(InvalidInputError, match=r"no grid named 'nope'; the file has \['points', 'surface'\]"):
        vdb.read(mixed, names=["nope"])


# -- acceptance (issue 2) ------------------------------------------------------------------------
@needs_vdb_print
def test_acceptance_vdb_print_shows_the_sphere(tmp_path, sphere_fine):
    path = tmp_path / "sphere.vdb"
    vdb.write(path, sphere_fine)
    (info,) = vdb_print(path)
    assert info["class"] == "level set"
    assert info["background"] == "0.03"
    assert info["active_voxels"] == sphere_fine.active_voxels > 700_000


@needs_pyopenvdb
@pytest.mark.parametrize("half", [False, True], ids=["float32", "half"])
def test_acceptance_openvdb_lookups_match_the_analytic_distance(tmp_path, sphere_fine, half):
    path = tmp_path / "sphere.vdb"
    vdb.write(path, sphere_fine, half=half)
    ijk, _ = sphere_fine.active_ijk()
    pick = ijk[np.random.default_rng(11).choice(len(ijk), 10_000, replace=False)]
    _, seen = pyopenvdb_dump(path, tmp_path, probe=pick, voxels=False)
    got = seen["surface"]
    assert got["probe_active"].all()
    exact = np.linalg.norm(sphere_fine.transform.index_to_world(pick), axis=1) - 1.0
    err = np.abs(got["probe_values"] - exact)
    h = sphere_fine.voxel_size
    assert err.max() <= (1e-3 * h if half else 1e-6)


# -- bad input ----------------------------------------------------------------------------------
def test_truncated_files_raise_format_error(tmp_path, grid_set):
    good = tmp_path / "g.vdb"
    vdb.write(good, grid_set)
    raw = good.read_bytes()
    cut = tmp_path / "cut.vdb"
    for n in sorted({0, 5, 8, 20, 60, 200, 500, 2000} | set(np.linspace(100, len(raw) - 1, 40).astype(int))):
        cut.write_bytes(raw[:n])
        with pytest.raises(FormatError, match=r"cut\.vdb: (not an OpenVDB file|truncated or corrupt)"):
            vdb.read(cut)


def _first_grid(raw: bytes) -> tuple[M.GridDescriptor, int, int]:
    """The first grid's descriptor, where it starts, and where its first leaf's chunk size is."""
    r = ByteReader(raw, source="g")
    M.read_header(r)
    M.read_metadata(r, "file")
    r.i32("count")
    start = r.pos
    gd = M.read_descriptor(r, 0)
    flag = raw[gd.block_pos + 64]
    chunk = gd.block_pos + 65 + 4 * (flag in (2, 4, 5)) + 4 * (flag == 5) + 64 * (flag in (3, 4, 5))
    return gd, start, chunk


def _patch(raw: bytes, old: bytes, new: bytes) -> bytes:
    assert raw.count(old) >= 1 and len(old) == len(new)
    return raw.replace(old, new, 1)


def test_corrupt_files_raise_with_the_reason(tmp_path, sphere):
    good = tmp_path / "g.vdb"
    vdb.write(good, sphere)
    raw = good.read_bytes()
    bad = tmp_path / "bad.vdb"
    gd, dstart, chunk = _first_grid(raw)
    short_end = M.encode_descriptor(gd.unique_name, "Tree_float_5_4_3", False, "", gd.grid_pos, gd.block_pos,
                                    gd.end_pos - 1)
    cases = [
        (b"NOT A VDB FILE AT ALL" + raw[21:], FormatError, "not an OpenVDB file: wrong magic number"),
        (raw[:8] + struct.pack("<I", 221) + raw[12:], UnsupportedFormatError, "version 221 is older than 222"),
        (_patch(raw, b"Tree_float_5_4_3", b"Tree_int64_5_4_3"), UnsupportedFormatError,
         "no float or double grid.*Tree_int64_5_4_3"),
        (_patch(raw, b"UniformScaleTranslateMap", b"UniformScaleTranslateMaq"), UnsupportedFormatError,
         "unknown transform map type 'UniformScaleTranslateMaq'"),
        # the first leaf buffer: 64 mask bytes, then its per-node flag
        (raw[: gd.block_pos + 64] + b"\x09" + raw[gd.block_pos + 65 :], FormatError, "unknown compression flag 9"),
        (raw[:chunk] + struct.pack("<q", 10**9) + raw[chunk + 8 :], FormatError, "truncated or corrupt"),
        (raw[: gd.grid_pos] + struct.pack("<I", 0x40) + raw[gd.grid_pos + 4 :], FormatError,
         "unknown compression flags 0x40"),
        (raw[:dstart] + short_end + raw[dstart + len(short_end) :], FormatError, "ends at byte"),
        (raw[:dstart] + struct.pack("<I", 10**8) + raw[dstart + 4 :], FormatError, "truncated or corrupt"),
    ]
    for data, exc, msg in cases:
        bad.write_bytes(data)
        with pytest.raises(exc, match=msg) as info:
            vdb.read(bad)
        assert str(bad) in str(info.value)


def test_corrupt_blosc_frame_is_refused(tmp_path, sphere):
    good = tmp_path / "g.vdb"
    vdb.write(good, sphere)
    raw = bytearray(good.read_bytes())
    _, _, chunk = _first_grid(bytes(raw))
    raw[chunk + 8 + 4 : chunk + 8 + 8] = struct.pack("<I", 1 << 30)  # blosc header: uncompressed size
    (tmp_path / "bad.vdb").write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="blosc frame of node 0 of leaf buffers of grid 'surface' says"):
        vdb.read(tmp_path / "bad.vdb")


def test_bad_arguments_are_refused_before_writing(tmp_path, sphere):
    path = tmp_path / "x.vdb"
    with pytest.raises(InvalidInputError, match="compression must be one of blosc, zip, none, got 'lz4'"):
        vdb.write(path, sphere, compression="lz4")
    with pytest.raises(InvalidInputError, match="half must be True or False"):
        vdb.write(path, sphere, half=1)
    with pytest.raises(InvalidInputError, match="metadata 'bad': expected str, bool, int"):
        vdb.write(path, sphere.replace(metadata={"bad": {"a": 1}}))
    with pytest.raises(InvalidInputError, match="GridSet holds Grid objects"):
        vdb.write(path, [sphere, "not a grid"])
    with pytest.raises(InvalidInputError, match="no such file"):
        vdb.read(tmp_path / "missing.vdb")
    with pytest.raises(InvalidInputError, match="names must be str"):
        vdb.read(tmp_path / "missing.vdb", names=[1])
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_the_old_file(tmp_path, sphere, monkeypatch):
    path = tmp_path / "x.vdb"
    vdb.write(path, sphere)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(vdb, "encode_tree", boom)
    with pytest.raises(RuntimeError, match="disk on fire"):
        vdb.write(path, sphere)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.vdb"]


# -- kernels against slow oracles --------------------------------------------------------------
def mask_compress_oracle(values, active, child, bg):
    """OpenVDB's MaskCompress, one node at a time, as written in io/Compression.h."""
    flags, iv0s, iv1s, sels = [], [], [], []
    for v, a, c in zip(values, active, child):
        inactive = [v[i] for i in range(v.size) if not a[i] and not c[i]]
        uniq = []
        for x in inactive:
            if x != x:  # distmap stores every value of nodes with NaN inactive values
                uniq = None
                break
            if x not in uniq:
                uniq.append(x)
            if len(uniq) == 3:
                break
        iv = [bg, bg]
        if uniq is None or len(uniq) > 2:
            f = 6
        elif len(uniq) == 0:
            f = 0
        elif len(uniq) == 1:
            f, iv[0] = (0, bg) if uniq[0] == bg else ((1, -bg) if uniq[0] == -bg else (2, uniq[0]))
        else:
            a0, a1 = uniq
            if a0 != bg and a1 != bg:
                f, iv = 5, [a0, a1]
            else:
                other = a0 if a1 == bg else a1
                f, iv = (3, [-bg, bg]) if other == -bg else (4, [other, bg])
        sel = np.array([f in (3, 4, 5) and not a[i] and v[i] == iv[1] for i in range(v.size)])
        flags.append(f)
        iv0s.append(iv[0])
        iv1s.append(iv[1])
        sels.append(sel)
    return np.array(flags), np.array(iv0s), np.array(iv1s), np.array(sels)


def random_nodes(rng, n, size, dtype, bg, *, with_child=False):
    palette = np.array([bg, -bg, 0.5, -0.25, 0.0, 2.0], dtype=dtype)
    v = np.empty((n, size), dtype=dtype)
    for k in range(n):  # each node draws from a random few of the palette values
        choice = palette[rng.choice(palette.size, size=rng.integers(1, 4), replace=False)]
        v[k] = choice[rng.integers(0, choice.size, size)]
    active = rng.random((n, size)) < rng.choice([0.0, 0.3, 0.9, 1.0], size=(n, 1))
    child = (rng.random((n, size)) < 0.1) & ~active if with_child else np.zeros((n, size), bool)
    v[5, 7] = np.nan
    active[5, 7] = False
    child[5, 7] = False
    return v, active, child


@pytest.mark.parametrize("bg", [0.3, 0.0], ids=["level_set_bg", "zero_bg"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_mask_compress_kernel_matches_oracle(dtype, bg):
    rng = np.random.default_rng(1)
    v, active, child = random_nodes(rng, 300, 64, dtype, bg, with_child=True)
    got = K.mask_compress(v, active, child, v.dtype.type(bg))
    want = mask_compress_oracle(v, active, child, v.dtype.type(bg))
    for g, w, what in zip(got, want, ["flags", "iv0", "iv1", "selection"]):
        assert np.array_equal(g, w), what
    # every per-node flag occurs (with a zero background -0 == +0, so flags 1 and 3 cannot)
    assert set(got[0].tolist()) == (set(range(7)) if bg else {0, 2, 4, 5, 6})


def pack_nodes_oracle(values, keep, flags, iv0, iv1, selection, masks, with_masks):
    out = []
    for k in range(values.shape[0]):
        node = b""
        if with_masks:
            node += np.packbits(masks[k], bitorder="little").tobytes()
        node += bytes([flags[k]])
        if flags[k] in (2, 4, 5):
            node += iv0[k].tobytes()
        if flags[k] == 5:
            node += iv1[k].tobytes()
        if flags[k] in (3, 4, 5):
            node += np.packbits(selection[k], bitorder="little").tobytes()
        out.append((node, values[k][keep[k]].tobytes()))
    return out


@pytest.mark.parametrize("inline", [True, False], ids=["inline", "gathered"])
def test_pack_nodes_kernel_matches_oracle(inline):
    rng = np.random.default_rng(2)
    v, active, child = random_nodes(rng, 120, 512, "float32", 0.3)
    flags, iv0, iv1, sel = K.mask_compress(v, active, child, np.float32(0.3))
    keep = active | (flags == 6)[:, None]
    out, data, hdr, dat = K.pack_nodes(v.view(np.uint8).reshape(120, 512, 4), keep, flags,
                                       iv0.view(np.uint8).reshape(120, 4), iv1.view(np.uint8).reshape(120, 4),
                                       sel, active, True, inline)
    want = pack_nodes_oracle(v, keep, flags, iv0, iv1, sel, active, True)
    for k, (head, vals) in enumerate(want):
        part = out[hdr[k] : hdr[k + 1]].tobytes()
        if inline:
            assert part == head + vals, k
        else:
            assert part == head and data[dat[k] : dat[k + 1]].tobytes() == vals, k


def scan_oracle(buf: bytes, pos, counts_active, size, vsz, isz, with_masks, mask_compressed, chunked, half):
    """Walk the node buffers one field at a time (the obvious parser)."""
    rows = []
    for cnt_a in counts_active:
        if with_masks:
            pos += size // 8
        f = buf[pos]
        pos += 1
        iv0_at = iv1_at = sel_at = -1
        if f in (2, 4, 5):
            iv0_at, pos = pos, pos + vsz
        if f == 5:
            iv1_at, pos = pos, pos + vsz
        if f in (3, 4, 5):
            sel_at, pos = pos, pos + size // 8
        cnt = cnt_a if (mask_compressed and f != 6) else size
        comp, length, at = False, cnt * isz, pos
        if not (half and cnt == 0):
            if chunked:
                (c,) = struct.unpack_from("<q", buf, pos)
                pos += 8
                at = pos
                comp, length = (c > 0), (c if c > 0 else -c)
            pos += length
        else:
            length = 0
        rows.append((f, iv0_at, iv1_at, sel_at, at, length, comp, cnt))
    return pos, rows


SCAN_FIELDS = ["flags", "iv0_at", "iv1_at", "sel_at", "data_at", "data_len", "compressed", "counts"]


@pytest.mark.parametrize("half", [False, True], ids=["float", "half"])
@pytest.mark.parametrize("flags", [M.COMPRESS_ACTIVE_MASK | M.COMPRESS_BLOSC, M.COMPRESS_ACTIVE_MASK | M.COMPRESS_ZIP,
                                   M.COMPRESS_ACTIVE_MASK, M.COMPRESS_ZIP, 0],
                         ids=["blosc", "zip", "active", "zip_nomask", "none"])
def test_scan_and_decode_invert_encode(flags, half):
    rng = np.random.default_rng(4)
    v, active, _ = random_nodes(rng, 80, 512, "float32", 0.3)
    bits = rng.integers(0, 2**32, 512, dtype=np.uint64).astype(np.uint32) & np.uint32(0xBFFFFFFF)
    v[3] = bits.view(np.float32)  # random bits, |v| < 2: zlib cannot shrink them
    active[3] = True
    active[9] = False  # a node with no active value
    codec = ValueCodec(np.dtype("float32"), half, flags, 0.3)
    parts = [b"\xAB" * 13]  # the nodes need not start at byte 0
    encode_nodes(v, active, None, codec, with_masks=True, parts=parts)
    buf = b"".join(bytes(p) for p in parts) + b"tail"
    counts = np.count_nonzero(active, axis=1)
    isz = 2 if half else 4
    got = K.scan_nodes(np.frombuffer(buf, np.uint8), 13, counts.astype(np.int64), 512, 4, isz,
                       True, codec.mask_compressed, codec.chunked, half)
    end, rows = scan_oracle(buf, 13, counts, 512, 4, isz, True, codec.mask_compressed, codec.chunked, half)
    assert got[0] == K.SCAN_OK and got[2] == end == len(buf) - 4
    for name, want, have in zip(SCAN_FIELDS, zip(*rows), got[3:]):
        assert np.array_equal(have, np.array(want)), name
    if flags & M.COMPRESS_ZIP and not half:
        assert len(zlib.compress(v[3].tobytes(), 6)) >= 2048
        assert not got[9][3]  # the incompressible node is stored raw, as OpenVDB does
    # Reading gives the values back; with half floats, rounded to half (the file's
    # background is half(0.3), so inactive +-0.3 come back as +-half(0.3) too).
    r = ByteReader(buf, source="mem")
    r.pos = 13
    file_bg = float(np.float16(0.3)) if half else 0.3
    back = decode_nodes(r, active, ValueCodec(np.dtype("float32"), half, flags, file_bg), with_masks=True,
                        what="test nodes")
    assert r.pos == len(buf) - 4
    ref = v.astype(np.float16).astype(np.float32) if half else v
    assert np.array_equal(back, ref, equal_nan=True)


def test_expand_nodes_kernel_matches_oracle():
    rng = np.random.default_rng(8)
    n, size = 60, 512
    active = rng.random((n, size)) < rng.choice([0.0, 0.4, 1.0], size=(n, 1))
    counts = np.where(rng.random(n) < 0.3, size, active.sum(1)).astype(np.int64)
    flat = rng.random(int(counts.sum())).astype(np.float32)
    iv0 = rng.random(n).astype(np.float32)
    iv1 = rng.random(n).astype(np.float32)
    masks = rng.integers(0, 256, (n, size // 8)).astype(np.uint8)
    buf = np.frombuffer(b"\x00" * 7 + masks.tobytes(), np.uint8)
    sel_at = np.where(rng.random(n) < 0.5, 7 + np.arange(n) * (size // 8), -1).astype(np.int64)
    # oracle: fill from the selection masks, then put the stored values where they belong
    sel = np.unpackbits(masks, axis=1, bitorder="little").astype(bool) & (sel_at >= 0)[:, None]
    want = np.where(sel, iv1[:, None], iv0[:, None])
    keep = active | (counts == size)[:, None]
    want[keep] = flat
    got = K.expand_nodes(np.frombuffer(flat.tobytes(), np.float32), counts, active, iv0, iv1, buf, sel_at)
    assert np.array_equal(got, want)


def test_gather_bytes_kernel_matches_oracle():
    rng = np.random.default_rng(6)
    buf = np.frombuffer(rng.integers(0, 256, 5000).astype(np.uint8).tobytes(), np.uint8)  # read-only, as files
    at = rng.integers(0, 4000, 50).astype(np.int64)
    lengths = rng.integers(0, 900, 50).astype(np.int64)
    want = np.concatenate([buf[a : a + n] for a, n in zip(at, lengths)])
    assert np.array_equal(K.gather_bytes(buf, at, lengths), want)


def test_value_chunks_follow_openvdb_framing():
    """zip chunks are int64 size + zlib stream; blosc ones int64 size + an lz4 blosc frame."""
    v = np.linspace(-0.3, 0.3, 512, dtype=np.float32)[None]
    active = np.ones((1, 512), bool)
    for flags, check in (
        (M.COMPRESS_ZIP, lambda body: zlib.decompress(body)),
        (M.COMPRESS_BLOSC, lambda body: blosc.decompress(body)),
    ):
        parts = []
        encode_nodes(v, active, None, ValueCodec(np.dtype("float32"), False, flags, 0.3), with_masks=False,
                     parts=parts)
        raw = b"".join(bytes(p) for p in parts)
        assert raw[0] == NodeFlag.NO_MASK_AND_ALL_VALS
        (n,) = struct.unpack_from("<q", raw, 1)
        assert n == len(raw) - 9
        assert check(raw[9:]) == v.tobytes()
        if flags == M.COMPRESS_BLOSC:
            assert blosc.get_clib(raw[9:]) == "LZ4"


@pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="needs OpenVDB's vdb_tool")
def test_openvdb_csg_output_with_wild_inactive_values_reads(tmp_path):
    # vdb_tool -union leaves values like 1e24 in inactive voxels; OpenVDB treats them as
    # background, and so must the reader (it refused the file before).
    from distmap.converters.implicit import Sphere, implicit_to_sdf

    a, b, c = tmp_path / "a.vdb", tmp_path / "b.vdb", tmp_path / "c.vdb"
    vdb.write(a, implicit_to_sdf(Sphere(1.0), voxel_size=0.04))
    vdb.write(b, implicit_to_sdf(Sphere(0.8, center=(0.9, 0.0, 0.0)), voxel_size=0.04))
    subprocess.run(["vdb_tool", "-read", str(a), "-read", str(b), "-union", "-write", str(c)], check=True,
                   capture_output=True, timeout=120)
    g = vdb.read(c).surface
    bg = g.background
    inactive = g.leaf_values[~g.leaf_active]
    active = g.leaf_values[g.leaf_active]
    assert g.active_voxels > 1000
    assert np.all(inactive <= bg * (1 + 1e-3)) and np.all(np.isfinite(inactive))
    assert np.all(np.abs(active) <= bg * 1.001)
    # Inside stays inside: the union's centre voxel is negative.
    assert g.sample_trilinear(np.array([[0.45, 0.0, 0.0]]))[0] < 0
