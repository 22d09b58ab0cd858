"""Level-set filters: each pass is checked against a dense NumPy oracle of the same filter,
the re-distanced surface against the filtered field's root along rays, and the
zero-set movement report against analytic shrinkage."""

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
from distmap.levelset import filter as F
from distmap.levelset.filter import FilterMode
from distmap.levelset.filter import filter as filter_level_set

H = 0.05  # a unit sphere of 20 voxels in radius
R = 1.0


@pytest.fixture(scope="module")
def sphere():
    return dense_sphere_grid(radius=R, voxel_size=H, half_width=3.0)


def dense_of(grid: Grid, pad: int = 6):
    lo, hi = grid.bbox_index
    lo = lo - pad
    shape = hi - lo + 1 + pad
    d = grid.to_dense(lo, shape).astype(np.float64)
    act = np.zeros(shape, bool)
    ijk, _ = grid.active_ijk()
    act[tuple((ijk - lo).T)] = True
    return lo, shape, d, act


def box_oracle(d, act, w):
    """OpenVDB's box: 1-D means along x, z, y in turn, written at active voxels only."""
    cur = d.copy()
    k = 2 * w + 1
    for ax in (0, 2, 1):
        p = np.pad(cur, [(w, w) if a == ax else (0, 0) for a in range(3)], mode="edge")
        s = sum(np.take(p, np.arange(o, o + cur.shape[ax]), axis=ax) for o in range(k)) / k
        cur = np.where(act, s, cur)
    return cur


def median_oracle(d, act, w):
    k = 2 * w + 1
    p = np.pad(d, w, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(p, (k, k, k))
    return np.where(act, np.median(win.reshape(*d.shape, -1), axis=-1), d)


@pytest.mark.parametrize("w", [1, 2])
def test_box_pass_matches_the_dense_oracle(sphere, w):
    lo, shape, d, act = dense_of(sphere)
    got = F._mean(sphere, w).to_dense(lo, shape)
    assert np.abs(got - box_oracle(d, act, w))[act].max() < 1e-6


def test_median_pass_matches_the_dense_oracle(sphere):
    lo, shape, d, act = dense_of(sphere)
    got = F._median(sphere, 1).to_dense(lo, shape)
    assert np.abs(got - median_oracle(d, act, 1))[act].max() == 0.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["float32", "float64"])
def test_compiled_passes_match_the_dense_oracles_in_either_dtype(sphere, dtype):
    # The compiled passes keep the grid's dtype and read float64 grids without narrowing.
    g = sphere.replace(leaf_values=sphere.leaf_values.astype(dtype))
    lo, shape, d, act = dense_of(g)
    box = F._gaussian(g, 1)
    assert box.leaf_values.dtype == dtype
    want = box_oracle(box_oracle(box_oracle(box_oracle(d, act, 1), act, 1), act, 1), act, 1)
    assert np.abs(box.to_dense(lo, shape) - want)[act].max() < (1e-6 if dtype is np.float32 else 1e-12)
    med = F._median(g, 2)
    assert med.leaf_values.dtype == dtype
    assert np.abs(med.to_dense(lo, shape) - median_oracle(d, act, 2))[act].max() == 0.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("tilted", [False, True], ids=["axis-aligned", "tilted-anisotropic"])
def test_zero_set_projection_is_newton_on_the_grids_own_sampling(sphere, dtype, tilted):
    # The movement report's compiled projection: six world-space Newton steps
    # x <- x - phi grad / |grad|^2 on the grid's own trilinear value and central-difference
    # gradient (sample_trilinear, gradient), taken in index space; from points in leaves,
    # across leaf faces, in the inside tile and beyond the band.
    from distmap.formats.transform import Transform
    from distmap.levelset import _filter_native

    g = sphere.replace(leaf_values=sphere.leaf_values.astype(dtype))
    if tilted:
        c, s = np.cos(0.4), np.sin(0.4)
        lin = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([H, 1.3 * H, 0.8 * H])
        g = g.replace(transform=Transform.from_affine(np.vstack([np.hstack([lin, [[0.01], [-0.02], [0.03]]]),
                                                                 [0, 0, 0, 1]])))
    rng = np.random.default_rng(5)
    d = rng.normal(size=(3000, 3))
    shell = d / np.linalg.norm(d, axis=1, keepdims=True) * (1.0 + rng.uniform(-2 * H, 2 * H, (3000, 1)))
    p = np.concatenate([shell, rng.normal(size=(3000, 3)) * 0.6, rng.uniform(-1.3, 1.3, (3000, 3)),
                        np.array([[0.0, 0.0, 0.0], [4 * H, 0.0, 0.0], [2.0, 2.0, 2.0]])])
    x = p.copy()
    for _ in range(6):
        phi, grad = g.sample_trilinear(x), g.gradient(x)
        g2 = np.einsum("ij,ij->i", grad, grad)
        with np.errstate(invalid="ignore", divide="ignore"):
            x = x - np.where(g2[:, None] > 0, (phi / g2)[:, None] * grad, 0.0)
    inv = g.transform.inverse_matrix[:3, :3]
    uvw = _filter_native.project(np.ascontiguousarray(g.transform.world_to_index(p)), np.ascontiguousarray(inv @ inv.T),
                                 6, *g.search_tables(), float(g.background))
    got = g.transform.index_to_world(uvw)
    # the points the report keeps (on the zero set to a hundredth of a voxel): the same
    # ones, at the same places; the others (from flat inside, where steps run off) differ
    # only by rounding amplified along the way
    keep = np.abs(g.sample_trilinear(x)) < 0.01 * H
    assert np.array_equal(keep, np.abs(g.sample_trilinear(got)) < 0.01 * H)
    assert keep.sum() > 3000 and (np.linalg.norm(x - p, axis=1)[keep] > H).sum() > 1000
    np.testing.assert_allclose(got[keep], x[keep], rtol=0, atol=1e-9 * H)


def test_curvature_step_is_the_sphere_speed(sphere):
    # phi_t = H |grad phi| with H = 1/R on a unit sphere: each voxel near it rises by
    # dt / r, dt = h^2 / 3 (OpenVDB's step).
    ijk, v = sphere.active_ijk()
    out = F._curvature(sphere, 1)
    r = np.linalg.norm(sphere.transform.index_to_world(ijk.astype(np.float64)), axis=1)
    near = np.abs(v) < H
    step = out.values_at_ijk(ijk)[near] - v[near]
    assert np.allclose(step, H * H / 3 / r[near], rtol=2e-3)


def ray_radius(grid: Grid, u: np.ndarray) -> np.ndarray:
    """Where the grid's trilinear zero set crosses the rays from the origin along ``u``."""
    r = np.full(len(u), R)
    for _ in range(30):
        r = r - grid.sample_trilinear(r[:, None] * u)
    return r


def mean_root(u: np.ndarray, weights: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Root along each ray of the continuous filtered field sum_o w_o (|x + o| - R)."""
    lo = np.full(len(u), R - 0.3)
    hi = np.full(len(u), R + 0.3)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        x = mid[:, None, None] * u[:, None, :] + offsets[None]
        f = (np.linalg.norm(x, axis=2) - R) @ weights
        lo, hi = np.where(f < 0, mid, lo), np.where(f < 0, hi, mid)
    return 0.5 * (lo + hi)


def directions(n=200, seed=3):
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


@pytest.mark.parametrize("mode,passes", [("mean", 1), ("gaussian", 4)])
def test_filtered_surface_is_the_filtered_field_root(sphere, mode, passes):
    # Oracle: the same box passes over a dense exact distance map eight voxels deep (no
    # band edge within the kernel's reach), trilinearly interpolated: the result's zero set
    # must sit on that field's zero set, up to re-distancing's own trilinear bias (about
    # 0.004 voxel inward per re-distancing on this sphere; the Gaussian's wider reach
    # re-distances twice: the band widened first, then rebuilt).
    big = dense_sphere_grid(radius=R, voxel_size=H, half_width=8.0)
    lo, shape, d, act = dense_of(big, pad=2)
    cur = d
    for _ in range(passes):
        cur = box_oracle(cur, np.ones_like(act), 1)
    ref = Grid.from_dense(cur, transform=big.transform, ijk_min=lo, background=8 * H)
    res = filter_level_set(sphere, mode=mode, width=1, iterations=1)
    u = directions()
    got = ray_radius(res.grid, u)
    want = ray_radius(ref, u)
    assert np.abs(got - want).max() / H < 0.02
    # Shrinkage ~ (total variance) / R: 2/3 h^2 per box pass, measured from the input's
    # own trilinear zero set (which already sits a little inside the analytic sphere), plus
    # the re-distancing bias above.
    r0 = ray_radius(sphere, u)
    assert np.mean(r0 - got) == pytest.approx(passes * (2 / 3) * H * H / R, abs=0.02 * H)
    # The report: every point moved by about that shrinkage.
    assert res.moved_rms == pytest.approx(np.mean(r0 - got), rel=0.05)
    assert res.moved_max_voxels == pytest.approx(res.moved_max / H)


def test_curvature_flow_shrinks_the_sphere_as_r2_minus_2t(sphere):
    n = 10
    res = filter_level_set(sphere, mode="curvature", iterations=n)
    u = directions()
    r0 = ray_radius(sphere, u)
    want = np.sqrt(r0 * r0 - 2 * n * H * H / 3)
    got = ray_radius(res.grid, u)
    # Within 0.1 voxel after ten steps of 1/60 voxel each: each re-distancing stores exact
    # distances at voxel centres, whose trilinear zero set sits ~0.004 voxel inside the
    # surface on a sphere of 20 voxels (interpolating a convex distance), and the curvature
    # stencil reads the zero set's voxel-scale ripple; OpenVDB's PDE renormalisation has
    # neither, nor exact distances.
    assert np.abs(got - want).max() / H < 0.1
    assert np.mean(r0 - got) == pytest.approx(np.mean(r0 - want), rel=0.35)
    assert res.moved_rms == pytest.approx(np.mean(r0 - got), rel=0.05)
    # Re-distanced: the band holds the distance to the shrunken sphere.
    ijk, v = res.grid.active_ijk()
    r = np.linalg.norm(res.grid.transform.index_to_world(ijk.astype(np.float64)), axis=1)
    assert np.abs(v - (r - np.mean(got))).max() / H < 0.1


def test_median_removes_a_spike_and_the_band_is_rebuilt():
    g = dense_sphere_grid(radius=R, voxel_size=H, half_width=3.0)
    ijk, v = g.active_ijk()
    # A one-voxel spike outward at the north pole.
    vals = np.array(g.leaf_values)
    top = int(round(R / H))
    for dz in (1, 2):
        n = np.nonzero((g.leaf_origins == (np.array([0, 0, top + dz]) // 8) * 8).all(1))[0][0]
        loc = np.array([0, 0, top + dz]) - g.leaf_origins[n]
        vals[n, loc[0], loc[1], loc[2]] = -0.5 * H
    spiky = g.replace(leaf_values=vals)
    res = filter_level_set(spiky, mode="median", width=1)
    spike = [[0, 0, top + 1], [0, 0, top + 2]]
    assert (spiky.values_at_ijk(spike) < 0).all()  # the spike was there: inside, above the pole
    assert np.allclose(res.grid.values_at_ijk(spike), [H, 2 * H], atol=0.05 * H)  # and is gone
    assert ray_radius(res.grid, np.array([[0.0, 0.0, 1.0]]))[0] == pytest.approx(R, abs=0.05 * H)
    ijk, v = res.grid.active_ijk()
    assert np.abs(v).max() < 3 * H
    assert res.grid.half_width == pytest.approx(3.0)


def test_keeps_metadata_and_records_history(sphere):
    res = filter_level_set(sphere.replace(metadata={"unit": "mm"}), mode="mean")
    assert res.grid.metadata["unit"] == "mm"
    h = json.loads(res.grid.metadata["distmap_history"])[-1]
    assert h["op"] == "filter" and h["mode"] == "mean" and h["width"] == 1
    d = res.to_dict()
    assert set(d["zero_set_moved"]) == {"max", "rms", "max_voxels", "rms_voxels", "samples"}


def test_bad_arguments_are_refused(sphere):
    with pytest.raises(InvalidInputError, match="mode must be one of mean, gaussian, median, curvature"):
        filter_level_set(sphere, mode="blur")
    with pytest.raises(InvalidInputError, match="width must be from 1 to 8"):
        filter_level_set(sphere, mode="mean", width=0)
    with pytest.raises(InvalidInputError, match="iterations must be from 1"):
        filter_level_set(sphere, mode="mean", iterations=0)
    with pytest.raises(InvalidInputError, match="not a level set"):
        filter_level_set(sphere.replace(grid_class=GridClass.FOG_VOLUME), mode="mean")
    assert FilterMode("gaussian") is FilterMode.GAUSSIAN


def test_a_filter_that_removes_the_surface_is_refused():
    tiny = dense_sphere_grid(radius=0.06, voxel_size=H, half_width=3.0)
    with pytest.raises(InvalidInputError, match="removed the whole surface"):
        filter_level_set(tiny, mode="gaussian", width=3, iterations=3)


@pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool not on PATH")
def test_mean_moves_the_surface_as_openvdb_does(sphere, tmp_path):
    # The same filter as OpenVDB's LevelSetFilter::mean: the two shrink the sphere alike
    # (OpenVDB renormalises with a PDE; distances differ in the band, not the surface).
    write_path(tmp_path / "s.vdb", GridSet([sphere]))
    subprocess.run(["vdb_tool", "-quiet", "-read", str(tmp_path / "s.vdb"), "-mean", "size=1",
                    "-write", str(tmp_path / "m.vdb")], check=True, capture_output=True)
    theirs = read_path(tmp_path / "m.vdb").surface
    ours = filter_level_set(sphere, mode="mean").grid
    u = directions()
    assert np.abs(ray_radius(ours, u) - ray_radius(theirs, u)).max() / H < 0.05


# -- CLI ---------------------------------------------------------------------------------
@pytest.fixture
def sphere_file(tmp_path, sphere):
    dens = Grid(np.zeros((1, 3), int), np.full((1, 8, 8, 8), 0.5, np.float32), transform=sphere.transform,
                background=0.0, grid_class=GridClass.FOG_VOLUME, name="density")
    path = tmp_path / "in.vdb"
    write_path(path, GridSet([sphere, dens]))
    return path


def test_cli_filter_json_and_kept_grids(sphere_file, tmp_path, capsys):
    out = tmp_path / "out.vdb"
    assert main(["filter", str(sphere_file), "--mode", "gaussian", "--width", "1", "--iterations", "2",
                 "-o", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["mode"] == "gaussian" and rep["iterations"] == 2
    mv = rep["zero_set_moved"]
    assert mv["rms_voxels"] == pytest.approx(2 * 4 * (2 / 3) * H / R, rel=0.1)
    assert mv["max"] >= mv["rms"] > 0
    grids = read_path(out)
    assert set(grids) == {"surface", "density"}
    assert grids["density"].equals(read_path(sphere_file)["density"])


def test_cli_filter_bad_input_exits_2_and_writes_nothing(sphere_file, tmp_path, capsys):
    out = tmp_path / "out.vdb"
    assert main(["filter", str(sphere_file), "--mode", "mean", "--grid", "density", "-o", str(out)]) == 2
    assert "not a level set" in capsys.readouterr().err
    assert main(["filter", str(sphere_file), "--mode", "mean", "--width", "99", "-o", str(out)]) == 2
    assert main(["filter", str(tmp_path / "missing.vdb"), "--mode", "mean", "-o", str(out)]) == 2
    assert not out.exists()
