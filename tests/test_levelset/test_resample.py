"""Resampling a level set: the band on the new transform is the exact distance to the
source's zero set (checked against the analytic sphere), complete, and refused cleanly."""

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
from distmap.formats.transform import Transform
from distmap.levelset.resample import resample, scaled_transform

H = 0.02  # source voxel: a unit sphere is 50 voxels in radius


@pytest.fixture(scope="module")
def sphere():
    return dense_sphere_grid(radius=1.0, voxel_size=H, half_width=3.0)


def sphere_error_voxels(grid: Grid, radius: float = 1.0, center=(0.0, 0.0, 0.0)) -> float:
    """Largest |value - analytic signed distance| over the active voxels, in the grid's voxels."""
    ijk, v = grid.active_ijk()
    x = grid.transform.index_to_world(ijk.astype(np.float64)) - np.asarray(center)
    d = np.linalg.norm(x, axis=1) - radius
    return float(np.max(np.abs(v - d)) / grid.voxel_size)


def band_misses(grid: Grid, radius: float = 1.0, slack_voxels: float = 0.05) -> tuple[int, int]:
    """(voxels within the band of the analytic sphere that are inactive, active voxels
    beyond it): the band is complete when both are 0. ``slack_voxels`` covers the
    zero set's own distance from the analytic sphere."""
    h = grid.voxel_size
    hw = grid.half_width
    t = grid.transform
    assert t.is_scale_translate and np.allclose(t.translation, 0.0)
    n = int(np.ceil((radius + hw * h) / h)) + 2
    r1 = np.arange(-n, n + 1)
    jj, kk = np.meshgrid(r1, r1, indexing="ij")
    missing = 0
    for i in r1:
        r = np.sqrt((i * h) ** 2 + (jj * h) ** 2 + (kk * h) ** 2)
        inner = np.abs(r - radius) < (hw - slack_voxels) * h
        if inner.any():
            ijk = np.stack([np.full(int(inner.sum()), i), jj[inner], kk[inner]], 1)
            missing += int((~grid.is_active_ijk(ijk)).sum())
    ijk, v = grid.active_ijk()
    r = np.linalg.norm(t.index_to_world(ijk.astype(np.float64)), axis=1)
    extra = int((np.abs(r - radius) > (hw + slack_voxels) * h).sum())
    return missing, extra


@pytest.mark.parametrize("factor", [0.5, 1.7, 3.0], ids=["finer-0.5", "coarser-1.7", "coarser-3"])
def test_resampled_sphere_is_the_exact_distance(sphere, factor):
    out = resample(sphere, voxel_size=H * factor)
    assert out.voxel_size == pytest.approx(H * factor)
    assert out.half_width == pytest.approx(3.0)
    assert out.grid_class is GridClass.LEVEL_SET
    # The acceptance bound: within 0.02 of an output voxel of the analytic sphere.
    assert sphere_error_voxels(out) < 0.02
    assert band_misses(out) == (0, 0)
    # Inactive space keeps its sign: the centre is inside, far away is outside.
    assert out.values_at_ijk([[0, 0, 0]])[0] < 0
    assert out.values_at_ijk([[0, 0, int(3 / out.voxel_size)]])[0] > 0


def test_half_width_is_in_output_voxels(sphere):
    out = resample(sphere, voxel_size=2 * H, half_width=5.0)
    assert out.half_width == pytest.approx(5.0)
    assert out.background == pytest.approx(5.0 * 2 * H)
    # Five coarse voxels are ten source voxels: far beyond the source's band, rebuilt
    # from its zero set.
    ijk, v = out.active_ijk()
    assert np.abs(v).max() > 4.5 * 2 * H
    assert sphere_error_voxels(out) < 0.02
    assert band_misses(out) == (0, 0)


def test_like_and_transform_give_the_voxel_size_result(sphere):
    target = scaled_transform(sphere.transform, 1.7 * H)
    like = Grid(np.zeros((1, 3), int), np.zeros((1, 8, 8, 8), np.float32), transform=target, background=0.1)
    a = resample(sphere, voxel_size=1.7 * H)
    b = resample(sphere, like=like)
    c = resample(sphere, transform=target)
    assert a.transform == b.transform == c.transform == target
    assert np.array_equal(a.leaf_values, b.leaf_values) and np.array_equal(a.leaf_values, c.leaf_values)


def test_shifted_and_tilted_target(sphere):
    # A target whose voxel centres fall between the source's, turned about an axis:
    # still the distance to the same surface.
    c, s = np.cos(0.3), np.sin(0.3)
    m = np.eye(4)
    m[:3, :3] = 1.3 * H * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = [0.37 * H, -0.21 * H, 0.05 * H]
    out = resample(sphere, transform=Transform(m))
    assert sphere_error_voxels(out) < 0.02


def test_keeps_metadata_and_records_history(sphere):
    g = sphere.replace(metadata={"unit": "mm", "note": "kept"})
    out = resample(g, voxel_size=2 * H)
    assert out.metadata["unit"] == "mm" and out.metadata["note"] == "kept"
    hist = json.loads(out.metadata["distmap_history"])
    assert hist[-1]["op"] == "resample" and hist[-1]["factor"] == pytest.approx(2.0)


def test_bad_requests_are_refused(sphere):
    with pytest.raises(InvalidInputError, match="exactly one of voxel_size, like and transform"):
        resample(sphere)
    with pytest.raises(InvalidInputError, match="exactly one of"):
        resample(sphere, voxel_size=0.1, transform=sphere.transform)
    with pytest.raises(InvalidInputError, match="voxel_size must be a finite positive number"):
        resample(sphere, voxel_size=-1.0)
    with pytest.raises(InvalidInputError, match="half_width must be a positive number"):
        resample(sphere, voxel_size=0.1, half_width=0.0)
    fog = sphere.replace(grid_class=GridClass.FOG_VOLUME)
    with pytest.raises(InvalidInputError, match="not a level set"):
        resample(fog, voxel_size=0.1)


@pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool not on PATH")
def test_more_accurate_than_openvdb_resample(sphere, tmp_path):
    # OpenVDB's resampleToMatch on the same case (factor 1.7): its band is an
    # interpolation; ours is the distance to the source's surface.
    target = scaled_transform(sphere.transform, 1.7 * H)
    bg = 3 * 1.7 * H  # the target's background is vdb_tool's band: three voxels, as ours
    like = Grid(np.zeros((1, 3), int), np.full((1, 8, 8, 8), bg, np.float32), transform=target,
                background=bg, name="target")
    write_path(tmp_path / "s.vdb", GridSet([sphere]))
    write_path(tmp_path / "t.vdb", GridSet([like]))
    subprocess.run(["vdb_tool", "-quiet", "-read", str(tmp_path / "t.vdb"), "-read", str(tmp_path / "s.vdb"),
                    "-resample", "vdb=0,1", "-write", str(tmp_path / "r.vdb")], check=True, capture_output=True)
    theirs = read_path(tmp_path / "r.vdb").grids[-1]
    ours = resample(sphere, like=like)
    assert sphere_error_voxels(ours) < sphere_error_voxels(theirs)


# -- CLI ---------------------------------------------------------------------------------
@pytest.fixture
def sphere_file(tmp_path):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.05, half_width=3.0).replace(metadata={"unit": "mm"})
    dens = Grid(np.zeros((1, 3), int), np.full((1, 8, 8, 8), 0.5, np.float32), transform=g.transform,
                background=0.0, grid_class=GridClass.FOG_VOLUME, name="density")
    path = tmp_path / "in.vdb"
    write_path(path, GridSet([g, dens], metadata={"creator_note": "file meta"}))
    return path


def test_cli_resample_writes_the_grid_and_keeps_the_rest(sphere_file, tmp_path, capsys):
    out = tmp_path / "out.vdb"
    assert main(["resample", str(sphere_file), "--voxel-size", "0.1", "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["voxel_size"] == pytest.approx(0.1) and report["factor"] == pytest.approx(2.0)
    grids = read_path(out)
    assert set(grids) == {"surface", "density"}
    assert grids["surface"].voxel_size == pytest.approx(0.1)
    assert sphere_error_voxels(grids["surface"]) < 0.02
    assert grids["density"].equals(read_path(sphere_file)["density"])
    assert grids["surface"].metadata["unit"] == "mm"


def test_cli_resample_like(sphere_file, tmp_path):
    other = tmp_path / "other.vdb"
    write_path(other, GridSet([dense_sphere_grid(radius=0.3, voxel_size=0.07)]))
    out = tmp_path / "out.npz"
    assert main(["resample", str(sphere_file), "--like", str(other), "-o", str(out), "-q"]) == 0
    assert read_path(out)["surface"].voxel_size == pytest.approx(0.07)


def test_cli_resample_bad_input_exits_2_and_writes_nothing(sphere_file, tmp_path, capsys):
    out = tmp_path / "out.vdb"
    assert main(["resample", str(sphere_file), "--grid", "density", "--voxel-size", "0.1", "-o", str(out)]) == 2
    assert "is a fog_volume, not a level set" in capsys.readouterr().err
    assert main(["resample", str(sphere_file), "--voxel-size", "-0.1", "-o", str(out)]) == 2
    assert main(["resample", str(sphere_file), "--voxel-size", "0.1", "-o", str(tmp_path / "x.png")]) == 2
    assert not out.exists() and not (tmp_path / "x.png").exists()
    with pytest.raises(SystemExit) as exc:
        main(["resample", str(sphere_file), "-o", str(out)])
    assert exc.value.code == 2
