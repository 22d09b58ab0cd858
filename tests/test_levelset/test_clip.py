"""distmap clip: a closed cut (a valid level set) and OpenVDB's tools::clip, checked
against the exact distance to a ball cut by a plane and against vdb_tool -clip."""

import json
import shutil
import subprocess

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters.dispatch import read_path, write_path
from distmap.errors import InvalidInputError
from distmap.formats.grid import GridSet
from distmap.levelset.clip import box_sdf, clip
from distmap.levelset.fog import to_fog
from tests.conftest import dense_sphere_grid

needs_vdb_tool = pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool (OpenVDB) not installed")

BOX = (-0.5, -2.0, -2.0, 2.0, 0.3, 2.0)  # cuts the unit ball at x = -0.5 and y = 0.3


def _vdb_sphere(tmp_path, voxel=0.04):
    subprocess.run(["vdb_tool", "-sphere", f"voxel={voxel}", "radius=1", "-write", "s.vdb"], cwd=tmp_path,
                   check=True, capture_output=True, timeout=120)
    return read_path(tmp_path / "s.vdb").grids[0]


def _all_voxels(grid, pad=4):
    lo, hi = grid.bbox_index
    axes = [np.arange(lo[d] - pad, hi[d] + pad + 1) for d in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


@pytest.mark.openvdb
@needs_vdb_tool
def test_openvdb_cut_is_vdb_tool_clip_everywhere(tmp_path):
    grid = _vdb_sphere(tmp_path)
    bbox = "bbox=({},{},{}),({},{},{})".format(*BOX)
    subprocess.run(["vdb_tool", "-read", "s.vdb", "-clip", bbox, "-write", "c.vdb"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=120)
    theirs = read_path(tmp_path / "c.vdb").grids[0]
    ours = clip(grid, bbox=BOX, cut="openvdb")
    pts = _all_voxels(grid)
    np.testing.assert_array_equal(ours.values_at_ijk(pts), theirs.values_at_ijk(pts))
    np.testing.assert_array_equal(ours.is_active_ijk(pts), theirs.is_active_ijk(pts))
    assert ours.active_voxels == theirs.active_voxels


def _ball_cut_distance(x, c=0.3, xmin=-0.5):
    """Exact signed distance to the unit ball cut to x >= xmin, y <= c (a convex solid):
    the nearest of its candidate closest points (sphere, the two disks, their rims, the
    planes' common line and the rims' crossings), each kept only where it lies on the
    solid."""
    def on_solid(p, tol=1e-9):
        return (np.linalg.norm(p, axis=1) <= 1 + tol) & (p[:, 0] >= xmin - tol) & (p[:, 1] <= c + tol)

    with np.errstate(invalid="ignore", divide="ignore"):
        return _ball_cut(x, c, xmin, on_solid)


def _ball_cut(x, c, xmin, on_solid):
    cands = [x / np.linalg.norm(x, axis=1, keepdims=True)]
    for axis, value in ((1, c), (0, xmin)):
        p = x.copy()
        p[:, axis] = value
        cands.append(p)  # onto the plane
        centre = np.zeros(3)
        centre[axis] = value
        rho = np.sqrt(1 - value**2)
        q = p - centre
        cands.append(centre + rho * q / np.linalg.norm(q, axis=1, keepdims=True))  # onto its rim
    # The line where the two planes meet (inside the ball between the rims' crossings).
    cands.append(np.column_stack([np.full(len(x), xmin), np.full(len(x), c), x[:, 2]]))
    # The two rims cross at two points (x = xmin, y = c, z = +-sqrt(1 - xmin^2 - c^2)).
    z = np.sqrt(1 - xmin**2 - c**2)
    for s in (1, -1):
        cands.append(np.broadcast_to([xmin, c, s * z], x.shape))
    best = np.full(len(x), np.inf)
    for p in cands:
        d = np.linalg.norm(x - p, axis=1)
        best = np.where(on_solid(p), np.minimum(best, d), best)
    inside = on_solid(x, tol=0)
    depth = np.minimum.reduce([1 - np.linalg.norm(x, axis=1), x[:, 0] - xmin, c - x[:, 1]])
    return np.where(inside, -depth, best)


def test_closed_cut_is_a_valid_level_set_of_the_cut_ball():
    h = 0.05
    grid = dense_sphere_grid(radius=1.0, voxel_size=h, half_width=3.0)
    out = clip(grid, bbox=BOX)
    bg = grid.background
    pts = _all_voxels(grid)
    x = grid.transform.index_to_world(pts)
    truth = _ball_cut_distance(x)
    val = out.values_at_ijk(pts)
    act = out.is_active_ijk(pts)
    # Signs everywhere: the cut ball, nothing of the rest.
    assert np.array_equal(val < 0, truth < 0)
    # Inside: exact (max of the two distances is the distance to the intersection).
    ins = (truth < 0) & (truth > -bg)
    assert np.abs(val[ins] - truth[ins]).max() < 1e-5 * h
    # Outside: exact too, near the rims included (max alone is a lower bound there).
    out_band = (truth > 0) & act
    sphere_part = np.maximum(np.linalg.norm(x, axis=1) - 1, box_sdf(x, np.array(BOX[:3]), np.array(BOX[3:])))
    rim = out_band & (sphere_part < truth - 0.01 * h)
    assert rim.sum() > 100
    err = np.abs(val[out_band] - truth[out_band])
    assert err.max() < 0.01 * h  # the trilinear sphere lies within ~0.006 voxel of the sphere
    # The band is complete, across the cut faces too.
    assert act[np.abs(truth) < bg - 0.01 * h].all()
    assert np.all(np.abs(val[act]) < bg + 1e-6)  # (float32 rounding of the band's edge)


def test_closed_cut_splits_interior_tiles(tmp_path):
    # A grid whose interior is tiles: the cut face through them gets its band.
    g = dense_sphere_grid(radius=1.0, voxel_size=0.05)
    assert g.tile_count > 0
    out = clip(g, bbox=(-2, -2, -2, 2, 0.0, 2))
    pts = _all_voxels(g)
    x = g.transform.index_to_world(pts)
    truth = _ball_cut_distance(x, c=0.0, xmin=-2.0)  # the lower half ball
    inside = (truth < 0) & (truth > -g.background)
    np.testing.assert_allclose(out.values_at_ijk(pts)[inside], truth[inside], atol=1e-6)
    assert np.array_equal(out.values_at_ijk(pts) < 0, truth < 0)
    # (to the band's edge, less the trilinear zero set's own 0.01 voxel off the sphere)
    assert out.is_active_ijk(pts)[np.abs(truth) < g.background - 0.01 * g.voxel_size].all()


def test_clip_like_a_level_set_keeps_its_inside():
    h = 0.05
    a = dense_sphere_grid(radius=1.0, voxel_size=h)
    b = dense_sphere_grid(radius=0.8, voxel_size=0.04, center=(0.9, 0.0, 0.0))
    out = clip(a, like=b)
    pts = _all_voxels(a)
    x = a.transform.index_to_world(pts)
    truth = np.maximum(np.linalg.norm(x, axis=1) - 1, np.linalg.norm(x - [0.9, 0, 0], axis=1) - 0.8)
    val = out.values_at_ijk(pts)
    # Within b's own (thinner) band, a voxel of b short of its edge (beyond it b holds
    # no distance, only its sign, and trilinear samples there mix in its background).
    inside = (truth < 0) & (truth > -(b.background - b.voxel_size))
    # b is sampled trilinearly on its own 0.04 grid: within 0.02 of a's voxel.
    assert np.abs(val[inside] - truth[inside]).max() < 0.02 * h
    assert np.array_equal(val < 0, truth < 0)


def test_clip_like_a_fog_volume_uses_its_active_box():
    a = dense_sphere_grid(radius=1.0, voxel_size=0.05)
    fog = to_fog(dense_sphere_grid(radius=0.5, voxel_size=0.05, center=(1.0, 0.0, 0.0)))
    lo, hi = fog.bbox_world
    half = 0.5 * fog.voxel_size
    box = (*(lo - half), *(hi + half))
    assert clip(a, like=fog).equals(clip(a, bbox=box).replace(metadata=clip(a, like=fog).metadata))


def test_clip_bad_input():
    a = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    with pytest.raises(InvalidInputError, match="nothing inside the clip region"):
        clip(a, bbox=(5, 5, 5, 6, 6, 6))
    with pytest.raises(InvalidInputError, match="x0 <= x1"):
        clip(a, bbox=(1, 0, 0, 0, 1, 1))
    with pytest.raises(InvalidInputError, match="one of them"):
        clip(a)
    with pytest.raises(InvalidInputError, match="not a level set"):
        clip(to_fog(a), bbox=BOX)
    with pytest.raises(InvalidInputError, match="cut must be one of closed, openvdb"):
        clip(a, bbox=BOX, cut="round")


def test_cli_clip(tmp_path, capsys):
    a = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    path = tmp_path / "a.vdb"
    write_path(path, GridSet([a], metadata={"asset": "ball"}))
    out = tmp_path / "c.vdb"
    assert main(["clip", str(path), "--bbox", *map(str, BOX), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["cut"] == "closed" and summary["lower_bound_voxels"] == 0  # a box: exact
    got = read_path(out)
    assert got.metadata["asset"] == "ball"
    assert json.loads(got["surface"].metadata["distmap_history"])[-1] == {"op": "clip", "cut": "closed",
                                                                          "bbox": list(BOX)}
    # Clipping it away entirely: exit 2, the file named, nothing written.
    empty = tmp_path / "e.vdb"
    assert main(["clip", str(path), "--bbox", "5", "5", "5", "6", "6", "6", "-o", str(empty)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "nothing inside the clip region" in err
    assert not empty.exists()
    # --like a file that is not there: exit 2 before any work.
    assert main(["clip", str(path), "--like", str(tmp_path / "nope.vdb"), "-o", str(empty)]) == 2
    assert not empty.exists()


@pytest.mark.parametrize("cut", ["closed", "openvdb"])
def test_a_box_that_holds_only_exterior_band_is_an_empty_result(cut):
    a = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    # Just outside the sphere: band voxels (phi in 0..3 voxels), no interior.
    with pytest.raises(InvalidInputError, match="nothing inside the clip region"):
        clip(a, bbox=(1.05, -0.2, -0.2, 1.25, 0.2, 0.2), cut=cut)


def test_cli_clip_bad_options(tmp_path, capsys):
    a = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    path = tmp_path / "a.vdb"
    write_path(path, GridSet([a]))
    out = tmp_path / "c.vdb"
    assert main(["clip", str(path), "--bbox", *map(str, BOX), "--cut", "round", "-o", str(out)]) == 2
    assert "--cut must be one of closed, openvdb, got 'round'" in capsys.readouterr().err
    assert main(["clip", str(path), "--bbox", "1", "0", "0", "0", "1", "1", "-o", str(out)]) == 2
    assert "x0 <= x1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # both regions: argparse refuses, exit 2
        main(["clip", str(path), "--bbox", *map(str, BOX), "--like", str(path), "-o", str(out)])
    assert e.value.code == 2
    assert not out.exists()
