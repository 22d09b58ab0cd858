"""distmap fog: OpenVDB's sdfToFogVolume, checked against vdb_tool -ls2fog itself."""

import json
import shutil
import subprocess

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters.dispatch import read_path, write_path
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import Transform
from distmap.levelset.fog import to_fog
from tests.conftest import dense_sphere_grid

needs_vdb_tool = pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool (OpenVDB) not installed")


def _vdb_tool(*args, cwd):
    subprocess.run(["vdb_tool", *args], cwd=cwd, check=True, capture_output=True, timeout=120)


def _same_tree(a: Grid, b: Grid) -> None:
    """Leaves (values and states, inactive voxels included) and tiles identical."""
    assert np.array_equal(a.leaf_origins, b.leaf_origins)
    assert np.array_equal(a.leaf_active, b.leaf_active)
    np.testing.assert_array_equal(a.leaf_values, b.leaf_values)
    ta = sorted(zip(map(tuple, a.tile_origins.tolist()), a.tile_levels.tolist(), a.tile_values.tolist(),
                    a.tile_active.tolist()))
    tb = sorted(zip(map(tuple, b.tile_origins.tolist()), b.tile_levels.tolist(), b.tile_values.tolist(),
                    b.tile_active.tolist()))
    assert ta == tb
    assert a.background == b.background == 0.0
    assert a.grid_class is b.grid_class is GridClass.FOG_VOLUME


@pytest.mark.openvdb
@needs_vdb_tool
def test_fog_is_vdb_tool_ls2fog_bit_for_bit(tmp_path):
    _vdb_tool("-sphere", "voxel=0.04", "radius=1", "-write", "s.vdb", cwd=tmp_path)
    _vdb_tool("-read", "s.vdb", "-ls2fog", "-write", "f.vdb", cwd=tmp_path)
    ours = to_fog(read_path(tmp_path / "s.vdb").surface)
    theirs = read_path(tmp_path / "f.vdb").grids[0]
    assert ours.tile_count > 0  # the sphere's interior tiles are part of the check
    _same_tree(ours, theirs)
    assert ours.name == "density"


def _tile_zoo() -> Grid:
    """A level set with interior tiles at every level and in every place OpenVDB's tile
    walk treats differently: beside a kept leaf, in a 128^3 node with no leaf, as a
    128^3 tile, as a root tile, and in a 4096^3 node that keeps no leaf."""
    h, bg = 0.1, 0.3
    x = np.arange(8)
    ramp = ((x - 3.5) * h).astype(np.float32)[:, None, None] * np.ones((1, 8, 8), np.float32)
    leaf_active = np.abs(ramp) < bg
    leaves = np.stack([ramp, np.full((8, 8, 8), bg, np.float32)])  # a ramp leaf and an exterior one
    return Grid(
        [[0, 0, 0], [0, 0, 4096 * 2]], leaves, np.stack([leaf_active, np.zeros((8, 8, 8), bool)]),
        transform=Transform.uniform(h), background=bg,
        tile_origins=[[8, 0, 0], [256, 0, 0], [128, 0, 0], [4096, 0, 0], [0, 4096, 0], [264, 0, 0]],
        tile_levels=[1, 1, 2, 3, 2, 1], tile_values=[-bg, -bg, -bg, -bg, -bg, bg],
        tile_active=[False] * 6,
    )


@pytest.mark.openvdb
@needs_vdb_tool
def test_fog_tile_walk_matches_vdb_tool_at_every_level(tmp_path):
    grid = _tile_zoo()
    write_path(tmp_path / "zoo.vdb", GridSet([grid]))
    _vdb_tool("-read", "zoo.vdb", "-ls2fog", "-write", "f.vdb", cwd=tmp_path)
    theirs = read_path(tmp_path / "f.vdb").grids[0]
    ours = to_fog(grid)
    _same_tree(ours, theirs)
    # The walk's quirks, as OpenVDB has them: the 8^3 tile in a node with no leaf
    # makes its whole 128^3 node dense (OpenVDB reads the node's origin voxel), the
    # 128^3 tile in a 4096^3 node with no kept leaf is dropped.
    levels = {tuple(o): int(lv) for o, lv in zip(ours.tile_origins.tolist(), ours.tile_levels)}
    assert levels[(8, 0, 0)] == 1 and levels[(128, 0, 0)] == 2 and levels[(256, 0, 0)] == 2
    assert levels[(4096, 0, 0)] == 3 and (0, 4096, 0) not in levels


def test_fog_ramp_and_cutoff_against_formula():
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    bg = np.float32(g.background)
    fog = to_fog(g)
    phi = g.leaf_values
    keep = np.isin(g.leaf_origins.view([("", g.leaf_origins.dtype)] * 3),
                   fog.leaf_origins.view([("", fog.leaf_origins.dtype)] * 3)).ravel()
    want = np.where(phi > 0, 0, phi * (np.float32(1) / -bg))[keep]
    np.testing.assert_array_equal(fog.leaf_values, want)
    assert np.array_equal(fog.leaf_active, want > 0)
    assert fog.value_range == (pytest.approx(float(want[want > 0].min())), 1.0)
    # A cutoff inside the band: the ramp reaches 1 there and stays 1 deeper in.
    half = to_fog(g, cutoff=0.5 * float(bg))
    ijk, val = half.active_ijk()
    p = g.values_at_ijk(ijk)
    np.testing.assert_allclose(val, np.minimum(1.0, p / -(0.5 * float(bg))), rtol=2e-7, atol=0)
    # One wider than the band is clamped to it, as OpenVDB does.
    assert to_fog(g, cutoff=10.0).equals(fog.replace(metadata=to_fog(g, cutoff=10.0).metadata))


def test_fog_refuses_what_is_not_a_level_set():
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    fog = to_fog(g)
    with pytest.raises(InvalidInputError, match="fog_volume, not a level set"):
        to_fog(fog)
    outside = Grid.from_dense(np.full((8, 8, 8), 0.1, np.float32), voxel_size=0.1, active=np.ones((8, 8, 8), bool))
    with pytest.raises(InvalidInputError, match="no voxel inside the surface"):
        to_fog(outside)
    with pytest.raises(InvalidInputError, match="cutoff must be a finite non-zero"):
        to_fog(g, cutoff=float("nan"))


@pytest.fixture
def sphere_vdb(tmp_path):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    extra = Grid.from_dense(np.ones((8, 8, 8), np.float32), voxel_size=0.1, grid_class="unknown", name="temperature")
    path = tmp_path / "sphere.vdb"
    write_path(path, GridSet([g, extra], metadata={"project": "fogtest"}))
    return path


def test_cli_fog_keeps_other_grids_and_metadata(sphere_vdb, tmp_path, capsys):
    out = tmp_path / "fog.vdb"
    assert main(["fog", str(sphere_vdb), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["grids"][0]["name"] == "density" and summary["removed"] == ["surface"]
    assert summary["kept"] == ["temperature"]
    got = read_path(out)
    assert list(got) == ["temperature", "density"]
    assert got.metadata["project"] == "fogtest"
    dens = got["density"]
    assert dens.grid_class is GridClass.FOG_VOLUME
    assert json.loads(dens.metadata["distmap_history"])[-1]["op"] == "fog"
    # --keep puts the density beside the level set (the patent's two-field voxel).
    both = tmp_path / "both.vdb"
    assert main(["fog", str(sphere_vdb), "-o", str(both), "--keep", "-q"]) == 0
    assert set(read_path(both)) == {"surface", "temperature", "density"}


def test_cli_fog_of_a_fog_volume_is_exit_2_and_writes_nothing(sphere_vdb, tmp_path, capsys):
    fog = tmp_path / "fog.vdb"
    assert main(["fog", str(sphere_vdb), "-o", str(fog), "-q"]) == 0
    out = tmp_path / "again.vdb"
    assert main(["fog", str(fog), "-o", str(out), "--grid", "density"]) == 2
    err = capsys.readouterr().err
    assert str(fog) in err and "fog_volume, not a level set" in err
    assert not out.exists()


def test_render_volume_mode_uses_the_density_grid(sphere_vdb, tmp_path):
    from distmap.render.raycast import render_grid

    fog = tmp_path / "fog.vdb"
    assert main(["fog", str(sphere_vdb), "-o", str(fog), "-q"]) == 0
    grids = read_path(fog)
    rgba = render_grid(grids, size=(24, 24), mode="volume", background=None)
    alpha = rgba[..., 3]
    # Opaque through the middle of the sphere, clear in the corners (outside it).
    assert alpha[12, 12] > 0.5
    assert alpha[0, 0] == 0.0 and alpha[-1, -1] == 0.0


@pytest.mark.openvdb
def test_openvdb_reads_the_fog_as_houdini_and_blender_expect(sphere_vdb, tmp_path):
    from pathlib import Path

    from tests.conftest import SYSTEM_PYTHON, have_pyopenvdb

    if not have_pyopenvdb():
        pytest.skip("Debian's pyopenvdb not installed")
    fog = tmp_path / "fog.vdb"
    assert main(["fog", str(sphere_vdb), "-o", str(fog), "-q"]) == 0
    dump = Path(__file__).resolve().parents[1] / "pyopenvdb_dump.py"
    subprocess.run([SYSTEM_PYTHON, str(dump), str(fog), str(tmp_path / "d.npz")], check=True, capture_output=True,
                   timeout=120)
    with np.load(tmp_path / "d.npz") as z:
        info = json.loads(bytes(z["info"]))
        by_name = {g["name"]: (k, g) for k, g in enumerate(x for x in info["grids"] if not x.get("skipped"))}
        k, g = by_name["density"]
        assert g["class"] == "fog volume" and g["background"] == 0.0
        ours = read_path(fog)["density"]
        assert g["active_voxels"] == ours.active_voxels
        np.testing.assert_array_equal(z[f"g{k}_values"], ours.values_at_ijk(z[f"g{k}_ijk"]))


def test_cli_fog_never_replaces_a_density_grid_already_there(tmp_path, capsys):
    # A scan's file: its level set and its own density (raw intensities).
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    raw = Grid.from_dense(np.full((8, 8, 8), 7.0, np.float32), voxel_size=0.1, grid_class="fog_volume",
                          name="density")
    path = tmp_path / "scan.vdb"
    write_path(path, GridSet([g, raw]))
    out = tmp_path / "fog.vdb"
    assert main(["fog", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "already holds a grid named 'density'" in err and "--name" in err
    assert not out.exists()
    assert main(["fog", str(path), "-o", str(out), "--name", "ls_density", "-q"]) == 0
    got = read_path(out)
    assert set(got) == {"density", "ls_density"} and got["density"].value_range == (7.0, 7.0)
