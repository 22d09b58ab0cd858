"""The shared plumbing of the level-set commands: run_operation and the bad inputs
every command refuses the same way (exit 2, the file named, nothing written)."""

import json

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters.dispatch import read_path, write_path
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridSet
from distmap.levelset._io import (Outcome, check_not_empty, history_of, pick_level_set, replace_grids,
                                  run_operation, with_history)
from distmap.levelset.fog import to_fog
from tests.conftest import dense_sphere_grid


@pytest.fixture
def two_grids(tmp_path):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    extra = Grid.from_dense(np.ones((8, 8, 8), np.float32), voxel_size=0.1, grid_class="unknown", name="heat")
    path = tmp_path / "in.vdb"
    write_path(path, GridSet([g, extra], metadata={"owner": "io-test"}))
    return path


def test_run_operation_replaces_one_grid_and_keeps_the_rest(two_grids, tmp_path):
    out = tmp_path / "out.npz"

    def negate(grid, grids):
        assert set(grids) == {"surface", "heat"}
        flipped = grid.replace(leaf_values=-grid.leaf_values[:, ::-1])
        return Outcome([with_history(flipped, "flip")], info={"answer": 42})

    summary = run_operation(two_grids, out, negate, op="flip")
    assert summary["op"] == "flip" and summary["answer"] == 42 and summary["kept"] == ["heat"]
    assert summary["grid"] == "surface" and summary["removed"] == []
    assert set(summary["time_s"]) == {"read_and_compute", "write", "total"}
    got = read_path(out)
    assert list(got) == ["surface", "heat"]
    assert got.metadata["owner"] == "io-test"
    assert history_of(got["surface"]) == [{"op": "flip"}]
    json.dumps(summary, default=str)


@pytest.mark.parametrize("details", [True, False], ids=["details", "brief"])
def test_run_operation_summaries_are_whole_only_when_asked(two_grids, tmp_path, details):
    def same(grid, grids):
        return Outcome([with_history(grid, "same")])

    summary = run_operation(two_grids, tmp_path / "out.vdb", same, op="same", details=details)
    (g,) = summary["grids"]
    whole = read_path(two_grids)["surface"].summary()
    assert {k: g[k] for k in ("name", "class", "active_voxels", "leaf_count")} == \
        {k: whole[k] for k in ("name", "class", "active_voxels", "leaf_count")}
    # The value range and boxes are passes over every leaf: only with details (--json).
    assert ("value_range" in g) is details and ("bbox_world" in g) is details
    if details:
        assert g["value_range"] == whole["value_range"]


def test_run_operation_refuses_empty_results_and_names_the_file(two_grids, tmp_path):
    out = tmp_path / "out.vdb"

    def empty(grid, grids):
        return Outcome([grid.replace(leaf_active=np.zeros_like(grid.leaf_active))])

    with pytest.raises(InvalidInputError, match=rf"^{two_grids}: shrink empties grid 'surface'"):
        run_operation(two_grids, out, empty, op="shrink")
    assert not out.exists()

    def bad(grid, grids):
        raise InvalidInputError("too thin")

    with pytest.raises(InvalidInputError, match=rf"^{two_grids}: too thin"):
        run_operation(two_grids, out, bad, op="x")
    assert not out.exists()
    with pytest.raises(InvalidInputError, match="no grid named 'nope'"):
        run_operation(two_grids, out, bad, op="x", grid="nope")
    with pytest.raises(InvalidInputError, match="'heat' is a unknown, not a level set"):
        run_operation(two_grids, out, bad, op="x", grid="heat")


def test_check_not_empty():
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    check_not_empty([g], what="f.vdb", op="op")
    with pytest.raises(InvalidInputError, match="f.vdb: op leaves no grid"):
        check_not_empty([], what="f.vdb", op="op")


def test_the_original_names_still_work():
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    gs = GridSet([g])
    assert pick_level_set(gs, what="x") is g
    assert list(replace_grids(gs, [to_fog(g)], remove=["surface"])) == ["density"]


@pytest.mark.parametrize("argv", [
    ["fog"],
    ["segment"],
    ["clip", "--bbox", "-1", "-1", "-1", "1", "1", "1"],
], ids=["fog", "segment", "clip"])
def test_every_command_refuses_a_fog_volume_as_a_level_set(argv, tmp_path, capsys):
    fog = tmp_path / "fog.vdb"
    write_path(fog, GridSet([to_fog(dense_sphere_grid(radius=1.0, voxel_size=0.1))]))
    out = tmp_path / "out.vdb"
    assert main([argv[0], str(fog), *argv[1:], "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(fog) in err and "no level set to work on" in err and "density (fog_volume)" in err
    assert not out.exists()


@pytest.mark.parametrize("argv", [["fog"], ["segment"], ["clip", "--bbox", "0", "0", "0", "1", "1", "1"]],
                         ids=["fog", "segment", "clip"])
def test_every_command_checks_its_output_before_work(argv, two_grids, tmp_path, capsys):
    # The output may not be the input (without --overwrite) nor have an unknown suffix.
    assert main([argv[0], str(two_grids), *argv[1:], "-o", str(two_grids)]) == 2
    assert main([argv[0], str(two_grids), *argv[1:], "-o", str(tmp_path / "out.txt")]) == 2
    assert main([argv[0], str(two_grids), *argv[1:], "-o", str(tmp_path / "no" / "dir" / "o.vdb")]) == 2
    assert not (tmp_path / "out.txt").exists()
    assert read_path(two_grids)["surface"].active_voxels > 0


def test_read_level_set_names_the_second_file(tmp_path):
    good = tmp_path / "b.vdb"
    write_path(good, GridSet([dense_sphere_grid(radius=1.0, voxel_size=0.1)]))
    from distmap.levelset._io import read_level_set

    assert read_level_set(good).name == "surface"
    fog = tmp_path / "fog.vdb"
    write_path(fog, GridSet([to_fog(dense_sphere_grid(radius=1.0, voxel_size=0.1))]))
    with pytest.raises(InvalidInputError, match=rf"^{fog}: no level set to work on; grids: density \(fog_volume\)"):
        read_level_set(fog)
    with pytest.raises(InvalidInputError, match=rf"^{fog}: grid 'density' is a fog_volume, not a level set"):
        read_level_set(fog, "density")
