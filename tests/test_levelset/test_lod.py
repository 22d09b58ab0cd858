"""Levels of detail: every level a complete, exact band around the finest level's surface,
readable by OpenVDB, listed by ``info``, evaluated per level, picked by a normal-error target."""

import json
import shutil
import subprocess

import numpy as np
import pytest
from conftest import dense_sphere_grid

from distmap.cli import main
from distmap.converters.dispatch import read_path, write_path
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.levelset.lod import levels_of_detail, lod
from distmap.render.evaluate import LevelSetTruth, pick_level
from distmap.render.truth import SphereTruth

H = 0.02


@pytest.fixture(scope="module")
def sphere():
    return dense_sphere_grid(radius=1.0, voxel_size=H, half_width=3.0)


@pytest.fixture(scope="module")
def levels(sphere):
    return lod(sphere, levels=4)


def zero_set_points(grid: Grid, n: int = 20000, seed: int = 0) -> np.ndarray:
    """Points on the grid's trilinear zero set (Newton-projected voxel centres)."""
    ijk, v = grid.active_ijk()
    ijk = ijk[np.abs(v) < grid.voxel_size]
    ijk = ijk[np.random.default_rng(seed).choice(len(ijk), min(n, len(ijk)), replace=False)]
    p = grid.transform.index_to_world(ijk.astype(np.float64))
    for _ in range(8):
        g = grid.gradient(p)
        p = p - (grid.sample_trilinear(p) / np.einsum("ij,ij->i", g, g))[:, None] * g
    assert np.abs(grid.sample_trilinear(p)).max() < 1e-4 * grid.voxel_size
    return p


def test_levels_are_named_tagged_and_doubled(sphere, levels):
    assert [g.name for g in levels] == ["surface", "surface_lod1", "surface_lod2", "surface_lod3"]
    assert [g.metadata["lod_level"] for g in levels] == [0, 1, 2, 3]
    assert all(g.metadata["lod_of"] == "surface" for g in levels)
    assert [g.voxel_size for g in levels] == pytest.approx([H, 2 * H, 4 * H, 8 * H])
    # Level 0 is the input's values untouched; the coarse voxel (0,0,0) sits on the fine one.
    assert np.array_equal(levels[0].leaf_values, sphere.leaf_values)
    for g in levels:
        assert np.allclose(g.transform.index_to_world([[0, 0, 0]]), sphere.transform.index_to_world([[0, 0, 0]]))
        assert json.loads(g.metadata["distmap_history"])[-1]["op"] == "lod"


def test_each_level_is_exact_to_the_finest_zero_set(sphere, levels):
    # The finest level's zero set: the analytic sphere to 0.005 fine voxels (trilinear
    # interpolation of r - 1 at 50 voxels of radius), so the analytic distance is a truth
    # for it well inside the 0.05-voxel bound; checked here on points of that zero set.
    p = zero_set_points(sphere)
    assert np.abs(np.linalg.norm(p, axis=1) - 1.0).max() < 0.006 * H
    for g in levels[1:]:
        h = g.voxel_size
        ijk, v = g.active_ijk()
        r = np.linalg.norm(g.transform.index_to_world(ijk.astype(np.float64)), axis=1)
        assert np.abs(v - (r - 1.0)).max() / h < 0.05, g.name
        # Band complete: every voxel within 3 voxels (less the slack) is active, none beyond.
        n = int(np.ceil((1.0 + 3 * h) / h)) + 2
        ax = np.arange(-n, n + 1)
        cand = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        rc = np.linalg.norm(cand * h, axis=1)
        inner = cand[np.abs(rc - 1.0) < (3.0 - 0.05) * h]
        assert g.is_active_ijk(inner).all(), g.name
        assert (np.abs(r - 1.0) <= (3.0 + 0.05) * h).all(), g.name


def test_each_level_holds_the_finer_levels_distances_at_its_voxel_centres(levels):
    # A coarse voxel centre is a voxel centre of every finer level, and the distance there
    # to the one surface is one number: each level holds the finer level's own value at
    # the voxels that level's band covers (taken from it, not solved again).
    for fine, coarse in zip(levels[1:], levels[2:]):
        ijk, v = coarse.active_ijk()
        f = fine.values_at_ijk(ijk * 2)
        inner = np.abs(f) < fine.background * (1 - 1e-6)
        assert inner.sum() > 500, coarse.name
        assert np.array_equal(v[inner], f[inner]), coarse.name


def test_coarse_levels_follow_the_finest_surface_not_the_analytic_one():
    # A finest level whose surface is a sphere of radius 1.01 stored in a grid that
    # says nothing of it: the coarse levels must find 1.01, the surface they are given.
    g = dense_sphere_grid(radius=1.01, voxel_size=0.04, half_width=3.0)
    out = lod(g, levels=2)[1]
    ijk, v = out.active_ijk()
    r = np.linalg.norm(out.transform.index_to_world(ijk.astype(np.float64)), axis=1)
    assert np.abs(v - (r - 1.01)).max() / out.voxel_size < 0.05


def test_levels_of_detail_finds_the_sequence(levels):
    other = dense_sphere_grid(radius=0.5, voxel_size=0.1).replace(name="other")
    gs = GridSet([levels[2], other, levels[0], levels[3], levels[1]])
    assert [g.name for g in levels_of_detail(gs)] == [g.name for g in levels]
    assert levels_of_detail(GridSet([other])) == []


@pytest.mark.skipif(shutil.which("vdb_print") is None, reason="vdb_print not on PATH")
def test_every_level_opens_in_openvdb(levels, tmp_path):
    path = tmp_path / "lod.vdb"
    write_path(path, GridSet(levels))
    r = subprocess.run(["vdb_print", "-l", str(path)], capture_output=True, text=True, check=True)
    for g in levels:
        assert f"Name: {g.name}" in r.stdout
    assert r.stdout.count("class: level set") == len(levels)


def test_bad_levels_are_refused(sphere):
    with pytest.raises(InvalidInputError, match="levels must be from 1 to 16"):
        lod(sphere, levels=0)
    with pytest.raises(InvalidInputError, match="levels must be an int"):
        lod(sphere, levels=2.5)
    with pytest.raises(InvalidInputError, match="not a level set"):
        lod(sphere.replace(grid_class=GridClass.FOG_VOLUME), levels=2)


def test_pick_level_against_truth_and_against_the_finest(levels):
    truth = SphereTruth((0.0, 0.0, 0.0), 1.0)
    loose = pick_level(levels, max_normal_error=5.0, truth=truth, samples=2000)
    # CD2 normal error grows with the voxel: the coarsest level under the target is picked.
    assert loose.errors == sorted(loose.errors)
    assert loose.errors[loose.level] <= 5.0
    assert loose.level == len(levels) - 1 or loose.errors[loose.level + 1] > 5.0
    tight = pick_level(levels, max_normal_error=loose.errors[1] * 1.01, truth=truth, samples=2000)
    assert tight.level == 1
    self_ = pick_level(levels, max_normal_error=loose.errors[1] * 1.01, samples=2000)
    assert self_.errors[0] < 0.05  # the finest against itself: CD2 against its own CD4
    with pytest.raises(InvalidInputError, match="no level meets a normal error of 1e-06 deg"):
        pick_level(levels, max_normal_error=1e-6, truth=truth, samples=500)


def test_level_set_truth_samples_lie_on_the_zero_set(sphere):
    p, n = LevelSetTruth(sphere).sample_surface(3000, np.random.default_rng(1))
    assert len(p) > 2900
    assert np.abs(np.linalg.norm(p, axis=1) - 1.0).max() < 0.006 * H
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, p / np.linalg.norm(p, axis=1)[:, None]),
                                        -1, 1))).max() < 0.1


# -- CLI ---------------------------------------------------------------------------------
SPHERE_SCENE = '[[shape]]\ntype = "sphere"\nradius = 1.0\n'


@pytest.fixture
def sphere_file(tmp_path):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.04, half_width=3.0).replace(metadata={"unit": "mm"})
    dens = Grid(np.zeros((1, 3), int), np.full((1, 8, 8, 8), 0.5, np.float32), transform=g.transform,
                background=0.0, grid_class=GridClass.FOG_VOLUME, name="density")
    path = tmp_path / "in.vdb"
    write_path(path, GridSet([g, dens]))
    return path


def test_cli_lod_info_and_evaluate(sphere_file, tmp_path, capsys):
    out = tmp_path / "lod.vdb"
    assert main(["lod", str(sphere_file), "--levels", "3", "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in report["levels"]] == ["surface", "surface_lod1", "surface_lod2"]
    grids = read_path(out)
    assert set(grids) == {"surface", "density", "surface_lod1", "surface_lod2"}
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "levels of detail: surface (0.04), surface_lod1 (0.08), surface_lod2 (0.16)" in text
    scene = tmp_path / "sphere.toml"
    scene.write_text(SPHERE_SCENE)
    js = tmp_path / "eval.json"
    assert main(["evaluate", str(out), "--truth", str(scene), "--samples", "2000", "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "level 2 surface_lod2 (voxel 0.16): normal error cd2 mean" in text
    lv = json.loads(js.read_text())["levels"]
    means = [x["normal_error_deg"]["cd2"]["mean"] for x in lv]
    assert [x["level"] for x in lv] == [0, 1, 2] and means == sorted(means)


def test_cli_lod_max_normal_error_keeps_levels_up_to_the_pick(sphere_file, tmp_path, capsys):
    scene = tmp_path / "sphere.toml"
    scene.write_text(SPHERE_SCENE)
    out = tmp_path / "lod.vdb"
    assert main(["lod", str(sphere_file), "--levels", "4", "--max-normal-error", "0.3", "--truth", str(scene),
                 "--samples", "2000", "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    errs = [r["normal_error_deg"] for r in report["levels"]]
    k = [r["name"] for r in report["levels"]].index(report["picked"])
    assert errs[k] <= 0.3 and (k == 3 or errs[k + 1] > 0.3)
    assert 0 < k < 3  # the target sits between the levels of this case
    names = {n for n in read_path(out) if n.startswith("surface")}
    assert names == {r["name"] for r in report["levels"][:k + 1]}


def test_cli_lod_bad_input_exits_2_and_writes_nothing(sphere_file, tmp_path, capsys):
    out = tmp_path / "lod.vdb"
    assert main(["lod", str(sphere_file), "--levels", "0", "-o", str(out)]) == 2
    assert main(["lod", str(sphere_file), "--levels", "2", "--grid", "density", "-o", str(out)]) == 2
    assert main(["lod", str(sphere_file), "--levels", "2", "--truth", str(sphere_file), "-o", str(out)]) == 2
    assert "--truth is used only with --max-normal-error" in capsys.readouterr().err
    assert not out.exists()
