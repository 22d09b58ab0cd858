"""Every level-set command on hostile inputs: it works, or it exits 2 with a message that
names the file and says what is wrong, before the heavy work and with nothing written.
Never a hang, a process killed for memory, or a result that has lost its surface."""

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters.dispatch import write_path
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.grid import Grid, GridSet
from distmap.formats.transform import Transform
from distmap.levelset.csg import csg
from distmap.levelset.lod import lod
from distmap.levelset.offset import offset
from distmap.levelset.resample import resample
from tests.conftest import dense_sphere_grid


@pytest.fixture(scope="module")
def sphere():
    return dense_sphere_grid(radius=1.0, voxel_size=0.1, half_width=3.0)


@pytest.fixture
def files(tmp_path, sphere):
    tiles = Grid(np.zeros((0, 3), int), np.zeros((0, 8, 8, 8), np.float32), transform=Transform.uniform(0.1),
                 background=0.3, tile_origins=[[0, 0, 0], [8, 0, 0]], tile_levels=[1, 1],
                 tile_values=[-0.3, -0.3], tile_active=[True, True])
    paths = {"tiles": tmp_path / "tiles.vdb", "sphere": tmp_path / "sphere.vdb"}
    write_path(paths["tiles"], GridSet([tiles]))
    write_path(paths["sphere"], GridSet([sphere]))
    return paths


# (command words before the input, words after it, output suffix)
COMMANDS = {
    "csg": (["csg", "union", "{sphere}"], [], ".vdb"),
    "offset": (["offset"], ["--distance", "0.1"], ".vdb"),
    "filter": (["filter"], ["--mode", "mean"], ".vdb"),
    "resample": (["resample"], ["--voxel-size", "0.2"], ".vdb"),
    "lod": (["lod"], ["--levels", "2"], ".vdb"),
    "mesh": (["mesh"], [], ".obj"),
    "fog": (["fog"], [], ".vdb"),
    "segment": (["segment"], [], ".vdb"),
    "clip": (["clip"], ["--bbox", "0", "0", "0", "1", "1", "1"], ".vdb"),
}


@pytest.mark.parametrize("command", list(COMMANDS), ids=list(COMMANDS))
def test_a_level_set_of_tiles_only_is_refused_by_every_command(command, files, tmp_path, capsys):
    # Constant tiles hold no band: segment and clip used to write one as if it were a
    # shape, the re-distancing commands refused it without naming the file.
    before, after, suffix = COMMANDS[command]
    before = [w.format(sphere=files["sphere"]) for w in before]
    out = tmp_path / f"out{suffix}"
    argv = [*before, str(files["tiles"]), *after, "-o", str(out)]
    if command == "csg":  # the tiles as B: the check names the second file too
        argv = ["csg", "union", str(files["sphere"]), str(files["tiles"]), "-o", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"error: {files['tiles']}: grid 'surface' holds only constant tiles" in err
    assert not out.exists()


@pytest.mark.parametrize(("argv", "says"), [
    (["offset", "{sphere}", "--distance", "-1"], "offsetting 'surface' by -1 leaves nothing"),
    (["offset", "{sphere}", "--open", "1.2"], "offsetting 'surface' by -1.2 leaves nothing"),
    (["csg", "subtract", "{sphere}", "{sphere}"], "the subtract of 'surface' and 'surface' has no voxel inside"),
    (["resample", "{sphere}", "--voxel-size", "100"], "voxel size 100 is larger than the whole grid"),
    (["lod", "{sphere}", "--levels", "16"], "voxel size 3276.8 is larger than the whole grid"),
], ids=["offset-empties", "open-empties", "csg-a-minus-a", "resample-too-coarse", "lod-too-coarse"])
def test_errors_of_the_operation_name_the_file(argv, says, files, tmp_path, capsys):
    out = tmp_path / "out.vdb"
    assert main([w.format(sphere=files["sphere"]) for w in argv] + ["-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"error: {files['sphere']}" in err and says in err, err
    assert not out.exists()


def test_a_huge_offset_is_refused_before_any_work(sphere, files, tmp_path, capsys):
    # 500 voxels out: the widened field would hold some 6e8 voxels (hours of work and
    # hundreds of GiB); the command used to run until it was killed.
    with pytest.raises(ResourceLimitError, match=r"offsetting 'surface' by 50 \(500 voxels\) needs a band of about"):
        offset(sphere, 50.0)
    out = tmp_path / "out.vdb"
    assert main(["offset", str(files["sphere"]), "--distance", "50", "-o", str(out)]) == 2
    assert f"error: {files['sphere']}: offsetting" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("d", [-5.0, -50.0], ids=["5x-band", "50x-band"])
def test_a_shrink_deeper_than_the_shape_is_refused_at_once(sphere, d):
    # No point of a sphere of radius 1 is deeper than 1: refused from the tree's extent,
    # not after widening the field to |d| (which for -50 would not fit in memory).
    with pytest.raises(InvalidInputError, match=rf"by {d:g} leaves nothing: the grid would be empty \(it is nowhere "):
        offset(sphere, d)


def test_a_shrink_within_reach_is_unchanged(sphere):
    # The checks refuse nothing that has a result: -0.9 leaves a sphere of radius 0.1.
    out = offset(sphere, -0.9)
    assert out.leaf_values.min() < 0


def test_resampling_finer_than_memory_allows_is_refused(sphere):
    with pytest.raises(ResourceLimitError, match=r"resampling 'surface' to voxel size 0.0001 needs a band of about"):
        resample(sphere, voxel_size=1e-4)


def test_csg_across_voxel_sizes_that_do_not_fit_is_refused():
    # B, a sphere of radius 50 on voxels of 2, brought onto A's voxels of 0.005: some
    # 1e10 voxels. The command used to be killed for memory.
    a = dense_sphere_grid(radius=0.05, voxel_size=0.005)
    b = dense_sphere_grid(radius=50.0, voxel_size=2.0)
    with pytest.raises(ResourceLimitError, match=r"the union of 'surface' and 'surface' on a's voxels \(0.005\) needs"):
        csg(a, b, "union")


def test_a_resample_whose_voxels_miss_the_inside_is_refused():
    # A sphere of radius 0.5 at x = 10.65 on voxels of 1.4: no voxel centre lies inside it
    # (the nearest, x = 11.2, is 0.55 from its centre), so the result's values are all
    # positive and its trilinear field has no surface. It used to be written as a level set.
    far = dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(10.65, 0.0, 0.0))
    with pytest.raises(InvalidInputError, match=r"resampled to voxel size 1.4 has no voxel inside the surface"):
        resample(far, voxel_size=1.4)
    assert resample(far, voxel_size=0.7).leaf_values.min() < 0  # finer voxels do see it


def test_levels_coarser_than_the_shape_are_refused(sphere):
    with pytest.raises(InvalidInputError, match=r"16 levels of detail \(level 15\): voxel size 3276.8 is larger"):
        lod(sphere, levels=16)
    assert len(lod(sphere, levels=3)) == 3


def test_mesh_json_never_opens_the_source_a_grid_records(sphere, tmp_path, capsys):
    # A grid's metadata may name any path (here one gone, and a FIFO, which an open would
    # block on, and a file that is no mesh): the report shows it and opens nothing.
    import json
    import os

    fifo = tmp_path / "pipe.ply"
    os.mkfifo(fifo)
    junk = tmp_path / "junk.obj"
    junk.write_text("not a mesh")
    for recorded in ("gone/bob.ply", str(fifo), str(junk)):
        path = tmp_path / "moved.vdb"
        write_path(path, GridSet([sphere.replace(metadata={"source_path": recorded, "source_scale": 1.0})]))
        out = tmp_path / "m.obj"
        assert main(["mesh", str(path), "-o", str(out), "--json", "--overwrite"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["source_recorded"] == recorded and "source_distance" not in report
        assert report["triangles"] > 0 and out.is_file()


def test_mesh_json_with_a_source_that_is_no_mesh_writes_nothing(files, tmp_path, capsys):
    # The source is read before the mesh is written: a bad one leaves no output behind.
    bad = tmp_path / "notes.txt"
    bad.write_text("not a mesh")
    out = tmp_path / "m.obj"
    assert main(["mesh", str(files["sphere"]), "-o", str(out), "--json", "--source", str(bad)]) == 2
    assert "notes.txt" in capsys.readouterr().err
    assert not out.exists()


def test_an_offset_of_a_field_that_is_no_distance_stays_in_its_band(sphere, tmp_path):
    # A scan's band is no distance: here one twice as steep. The near side's Lipschitz
    # bound F - d then passes the background at the band's edge; such values were written
    # and distmap's own reader refused the file (an MR head closed by 8 mm did this).
    bg = sphere.background
    steep = sphere.replace(leaf_values=np.clip(2.0 * sphere.leaf_values, -bg, bg))
    out = offset(steep, 0.1)
    v = out.leaf_values[out.leaf_active]
    assert np.abs(v).max() <= out.background
    assert v.min() < 0 < v.max()
    path = tmp_path / "o.vdb"
    write_path(path, GridSet([out]))
    from distmap.converters.dispatch import read_path

    assert read_path(path)["surface"].active_voxels == out.active_voxels


def test_a_dense_output_gets_the_result_grid(sphere, tmp_path, capsys):
    # A .nrrd holds one grid: it used to get the set's first level set, here the untouched
    # 'big', not the offset 'small'; lod and segment lost all grids but one.
    path = tmp_path / "two.vdb"
    small = dense_sphere_grid(radius=0.5, voxel_size=0.1).replace(name="small")
    write_path(path, GridSet([sphere.replace(name="big"), small]))
    out = tmp_path / "o.nrrd"
    assert main(["offset", str(path), "--grid", "small", "--distance", "0.1", "-o", str(out)]) == 0
    header = out.read_bytes().split(b"\n\n", 1)[0].decode()
    assert "distmap_name:=small" in header.splitlines()
    pieces = tmp_path / "pieces.vdb"
    write_path(pieces, GridSet([csg(dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(-1.2, 0, 0)),
                                    dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(1.2, 0, 0)), "union")]))
    for argv in (["lod", str(path), "--levels", "2"], ["segment", str(pieces)]):
        out = tmp_path / f"{argv[0]}.nii.gz"
        assert main([*argv, "-o", str(out)]) == 2
        assert "a dense file holds one grid and" in capsys.readouterr().err
        assert not out.exists()


def test_resample_onto_a_full_transform(files, tmp_path, capsys):
    # --transform: the rows of [R|t], here voxels of 0.0762 rotated by 23.2 degrees about
    # z and shifted; the band is the distance to the sphere, as on any other transform.
    from distmap.converters.dispatch import read_path

    out = tmp_path / "rot.vdb"
    rows = ["0.07", "-0.03", "0", "0.01", "0.03", "0.07", "0", "0", "0", "0", "0.0761577", "0.02"]
    assert main(["resample", str(files["sphere"]), "--transform", *rows, "-o", str(out)]) == 0
    g = read_path(out)["surface"]
    assert np.allclose(g.transform.matrix[:3].reshape(-1), [float(r) for r in rows])
    ijk = np.argwhere(g.leaf_active)
    xyz = g.transform.index_to_world(g.leaf_origins[ijk[:, 0]] + ijk[:, 1:])
    exact = np.linalg.norm(xyz, axis=1) - 1.0
    err = np.abs(g.leaf_values[g.leaf_active] - exact) / g.voxel_size
    assert err.max() < 0.05
    bad = tmp_path / "bad.vdb"
    singular = ["1", "0", "0", "0", "1", "0", "0", "0", "0", "0", "0", "0"]
    assert main(["resample", str(files["sphere"]), "--transform", *singular, "-o", str(bad)]) == 2
    assert "--transform: transform matrix is singular" in capsys.readouterr().err
    assert not bad.exists()


@pytest.mark.parametrize("suffix", [".npz", ".nvdb"])
@pytest.mark.parametrize("command", list(COMMANDS), ids=list(COMMANDS))
def test_a_nan_in_a_npz_or_nvdb_is_refused_by_every_command(command, suffix, sphere, files, tmp_path, capsys):
    # Every reader refuses non-finite values now; the .npz and .nvdb readers did not, and
    # every command ran on them (offset wrote a grid from one).
    values = sphere.leaf_values.copy()
    near = np.argwhere(sphere.leaf_active & (np.abs(values) < 0.05))[0]
    values[tuple(near)] = np.nan
    bad = tmp_path / f"nan{suffix}"
    with np.errstate(invalid="ignore"):  # the .nvdb writer's statistics meet the NaN
        write_path(bad, GridSet([sphere.replace(leaf_values=values)]))
    before, after, out_suffix = COMMANDS[command]
    out = tmp_path / f"out{out_suffix}"
    if command == "csg":
        argv = ["csg", "union", str(files["sphere"]), str(bad), "-o", str(out)]
    else:
        argv = [*before, str(bad), *after, "-o", str(out)]
    assert main(argv) == 2
    assert f"error: {bad}: grid 'surface' holds 1 non-finite value(s) (NaN or inf)" in capsys.readouterr().err
    assert not out.exists()


def test_csg_with_b_smaller_than_a_voxel_of_a_is_refused():
    # B (0.00025 across) on A's voxels of 1e4: the re-distancing kernel aborted the
    # process ("cannot create std::vector larger than max_size()").
    a = dense_sphere_grid(radius=1e5, voxel_size=1e4)
    b = dense_sphere_grid(radius=1e-4, voxel_size=1e-5)
    with pytest.raises(InvalidInputError, match=r"b \('surface'\) on a's voxels: voxel size 10000 is larger than the"):
        csg(a, b, "subtract")


def test_a_level_set_with_a_negative_background_is_refused(sphere, tmp_path, capsys):
    # Positive inside, background -0.3: fog wrote a 'density' of the outside.
    path = tmp_path / "flipped.vdb"
    write_path(path, GridSet([sphere.replace(background=-0.3, leaf_values=-sphere.leaf_values)]))
    out = tmp_path / "fog.vdb"
    assert main(["fog", str(path), "-o", str(out)]) == 2
    assert f"error: {path}: grid 'surface' has background -0.3: a level set's background" in capsys.readouterr().err
    assert not out.exists()


def test_segment_of_many_specks_keeps_its_memory_to_the_output():
    # 343 one-voxel pieces 4 voxels apart: every band voxel is near several pieces. The
    # re-valuing gathered a whole leaf (512 values) per voxel: 500 MB here, 5 GB for 3,375
    # specks in 64^3 voxels. numpy's allocations are traced, so the peak is exact.
    import tracemalloc

    from distmap.levelset.segment import segment

    n = 32
    d = np.full((n, n, n), 0.3, np.float32)
    d[2:n - 2:4, 2:n - 2:4, 2:n - 2:4] = -0.05
    g = Grid.from_dense(d, transform=Transform.uniform(0.1), background=0.3)
    tracemalloc.start()
    try:
        pieces = segment(g)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(pieces) == 7 ** 3
    assert peak < 300 * 2**20, peak / 2**20


def test_a_coarse_level_that_loses_the_shape_says_how_many_levels_keep_it():
    # A sphere of radius 0.5 at x = 10.65: level 3 (voxels of 0.8) still has a voxel inside
    # the sphere, level 4 (1.6, no larger than the grid) has none; it used to be written
    # as a level set with no surface.
    far = dense_sphere_grid(radius=0.5, voxel_size=0.1, center=(10.65, 0.0, 0.0))
    assert lod(far, levels=4)[-1].leaf_values.min() < 0
    with pytest.raises(InvalidInputError, match=r"level 4 of 5 \(voxel size 1.6\) has no voxel inside the surface.*"
                                                r"--levels 4 or fewer keep the shape"):
        lod(far, levels=5)


def test_a_nan_in_a_grid_built_in_memory_is_refused_by_the_operations(sphere):
    # (no reader saw it: the operations' own input check)
    from distmap.errors import InvalidInputError
    from distmap.levelset.offset import offset

    values = sphere.leaf_values.copy()
    values.reshape(-1)[np.flatnonzero(sphere.leaf_active.reshape(-1))[:2]] = [np.nan, np.inf]
    with pytest.raises(InvalidInputError, match=r"grid 'surface' holds 2 non-finite value\(s\)"):
        offset(sphere.replace(leaf_values=values), 0.01)
