"""Scan converter: kernels against slow oracles, phantoms against analytic truth, bad input."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from distmap.converters import scan
from distmap.converters._kernels import scan as ks
from distmap.converters._kernels.scan import reinit
from distmap.errors import InvalidInputError
from distmap.formats.grid import GridClass
from distmap.formats.volumes import Volume

_spec = importlib.util.spec_from_file_location("scan_phantoms", Path(__file__).with_name("scan_phantoms.py"))
ph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ph)


# -- oracles ------------------------------------------------------------------------------
def bspline_oracle(coef, u):
    """Tricubic B-spline by scipy's order-3 interpolation of the coefficients (no prefilter)."""
    return ndimage.map_coordinates(coef.astype(np.float64), np.atleast_2d(u).T, order=3, prefilter=False,
                                   mode="nearest")


def fd_grad(func, u, e=1e-4):
    g = np.empty(3)
    for a in range(3):
        d = np.zeros(3)
        d[a] = e
        g[a] = (func(u + d) - func(u - d)) / (2 * e)
    return g


@pytest.fixture(scope="module")
def sphere16():
    """Partial-volume ball of radius 16 voxels, off-centre in a 40^3 unit grid."""
    c = np.array([20.3, 19.7, 20.1])
    f = ph.ellipsoid_density((40, 40, 40), np.eye(4), c, (16, 16, 16))
    p, n = ph.ellipsoid_truth(c, (16, 16, 16), 3000)
    return f, c, p, n


# -- kernels ------------------------------------------------------------------------------
def test_bspline_value_grad_hessian_match_oracle():
    rng = np.random.default_rng(0)
    coef = rng.normal(size=(9, 8, 10)).astype(np.float32)
    for u in rng.uniform(1.5, 6.5, size=(20, 3)):
        f, g0, g1, g2 = ks.bspline_value_grad(coef, *u)
        assert f == pytest.approx(bspline_oracle(coef, u)[0], abs=1e-5)
        np.testing.assert_allclose([g0, g1, g2], fd_grad(lambda x: bspline_oracle(coef, x)[0], u), atol=2e-4)
        H = ks.bspline_hessian(coef, *u)
        Hfd = np.stack([fd_grad(lambda x, a=a: ks.bspline_value_grad(coef, *x)[1 + a], u) for a in range(3)])
        np.testing.assert_allclose(H, Hfd, atol=2e-4)
        np.testing.assert_allclose(H, H.T, atol=1e-12)


@pytest.mark.parametrize("sigma", [(1.0, 1.0, 1.0), (0.7, 1.6, 0.0)], ids=["iso", "aniso"])
def test_gaussian_filter3_matches_scipy(sigma):
    rng = np.random.default_rng(1)
    a = (rng.random((14, 11, 17)) * 100).astype(np.float32)
    keep = a.copy()
    got = ks.gaussian_filter3(a, np.array(sigma))
    want = ndimage.gaussian_filter(a.astype(np.float64), sigma, mode="nearest", truncate=4.0)
    np.testing.assert_allclose(got, want, atol=2e-4)
    np.testing.assert_array_equal(a, keep)  # the input is never written


def test_bspline_prefilter_interpolates():
    rng = np.random.default_rng(2)
    a = (rng.random((12, 9, 15)) * 50).astype(np.float32)
    c = ks.bspline_prefilter3(a)
    want = ndimage.spline_filter(a.astype(np.float64), order=3, mode="mirror")
    np.testing.assert_allclose(c, want, atol=1e-5 * np.abs(want).max())  # float32 recursions
    nodes = np.argwhere(np.ones(a.shape, bool)).astype(float)
    back = ndimage.map_coordinates(c.astype(np.float64), nodes.T, order=3, prefilter=False, mode="mirror")
    np.testing.assert_allclose(back.reshape(a.shape), a, atol=1e-3)


def _radial_coef(r0=6.0, n=20, c=(9.6, 10.2, 9.9)):
    """Spline coefficients of the field r0 - |x - c| (a ball; the iso-0 surface is a sphere)."""
    ijk = np.argwhere(np.ones((n, n, n), bool)).astype(float)
    f = (r0 - np.linalg.norm(ijk - c, axis=1)).reshape(n, n, n)
    return ks.bspline_prefilter3(f.astype(np.float32)), np.array(c), r0


@pytest.mark.parametrize("project", ["chopp", "newton"])
def test_projection_finds_closest_point_on_sphere(project):
    coef, c, r0 = _radial_coef()
    rng = np.random.default_rng(3)
    eye, off = np.eye(3), np.zeros(3)
    for _ in range(30):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        x = c + d * (r0 + rng.uniform(-1.5, 2.5))
        if project == "chopp":
            p0, p1, p2, step, _ = ks.project_point(coef, eye, off, 0.0, *x, *x, 30, 1e-6, 1.0)
        else:
            e = d + 0.15 * rng.normal(size=3)
            s = c + e / np.linalg.norm(e) * r0  # on the sphere, near the foot
            p0, p1, p2, step = ks.project_point_newton(coef, eye, off, 0.0, *x, *s, 30, 1e-6, 1.0)
        p = np.array([p0, p1, p2])
        assert step < 1e-5
        assert bspline_oracle(coef, p)[0] == pytest.approx(0.0, abs=1e-4)  # on the spline surface
        np.testing.assert_allclose(p, c + d * r0, atol=5e-3)  # the foot of the perpendicular


def test_reinit_slab_matches_analytic_distance():
    """Every band value of a spline ball against the exact distance to its sphere.

    The spline interpolates ``r0 - |x - c|``; at radius 8 its iso-surface is the
    sphere to about 3e-3 voxel (measured with scipy's spline), the tolerance here.
    """
    coef, c, r0 = _radial_coef(r0=8.0, n=24, c=(11.7, 12.1, 11.9))
    nodes = np.argwhere(np.ones(coef.shape, bool)).astype(float)
    dens = np.ascontiguousarray(bspline_oracle(coef, nodes).reshape(coef.shape), dtype=np.float32)
    shape = np.array(coef.shape, np.int64)
    eye, z3 = np.eye(3), np.zeros(3)
    vals, act = ks.reinit_slab(coef, dens, z3, eye, np.zeros((3, 3)), eye, z3, np.zeros(3, np.int64), shape,
                               z3, shape - 1.0, 0.0, 3.0, 4, 12, 1e-5, 1.0)
    exact = (np.linalg.norm(nodes - c, axis=1) - r0).reshape(coef.shape)
    band = np.abs(exact) < 2.9
    assert np.all(act[band])  # the whole band is active ...
    assert not np.any(act[np.abs(exact) > 3.1])  # ... and nothing beyond it
    np.testing.assert_allclose(vals[act], exact[act], atol=4e-3)
    np.testing.assert_array_equal(vals[~act], np.where(exact[~act] < 0, -3.0, 3.0))


def test_otsu_matches_scikit_image():
    filters = pytest.importorskip("skimage.filters")
    rng = np.random.default_rng(4)
    a = np.concatenate([rng.normal(60, 10, 5000), rng.normal(160, 20, 3000)]).clip(0, 255).astype(np.uint8)
    assert scan.otsu_threshold(a) == pytest.approx(filters.threshold_otsu(a), abs=1.0)
    f = a.astype(np.float32) / 255
    assert scan.otsu_threshold(f) == pytest.approx(filters.threshold_otsu(f, nbins=1024), abs=2e-3)


def test_block_sign_flags_match_numpy():
    rng = np.random.default_rng(7)
    data = np.asfortranarray(rng.integers(0, 10, size=(19, 8, 13)).astype(np.uint8))
    data[:8] = 9  # whole blocks above
    data[16:] = 0  # and below
    above, below = ks.block_sign_flags(data, 4.0)
    pad = np.pad(data.astype(float), [(0, -n % 8) for n in data.shape], constant_values=np.nan)
    blocks = pad.reshape(3, 8, 1, 8, 2, 8).transpose(0, 2, 4, 1, 3, 5).reshape(3, 1, 2, -1)
    np.testing.assert_array_equal(above, (blocks > 4).any(-1))
    np.testing.assert_array_equal(below, (blocks <= 4).any(-1))
    assert above[0].all() and not below[0].any() and not above[2].any()


def test_average_shift_box_matches_a_gather():
    """Separable box sums against a direct 5^3 mean over the ring-1 voxels."""
    rng = np.random.default_rng(3)
    shape = (11, 9, 14)
    st = np.where(rng.random(shape) < 0.3, 1, rng.integers(0, 3, shape) * 2).astype(np.int16).ravel()
    corr = np.where(st == 1, rng.normal(size=st.size), 0.0).astype(np.float32)  # as the near pass leaves it
    idx = np.flatnonzero(st > 0)
    got = reinit._average_shift_box(idx, st, corr.copy(), *shape, 2)
    ring1 = (st == 1).reshape(shape).astype(float)
    box = np.ones((5, 5, 5))
    s = ndimage.convolve(np.where(st == 1, corr, 0).reshape(shape).astype(float), box, mode="constant")
    c = ndimage.convolve(ring1, box, mode="constant")
    want = np.where(st == 1, (s / np.maximum(c, 1)).ravel(), 0.0)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


# -- phantoms -----------------------------------------------------------------------------
def test_sphere_meets_accuracy_goal(sphere16):
    f, c, p, n = sphere16
    gs = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, keep_density=False)
    pos, ang = ph.surface_errors(gs["surface"], p, n)
    assert pos.mean() < 0.05 and pos.max() < 0.1  # goal: < 0.1 voxel
    assert ang.mean() < 0.3 and ang.max() < 2.0  # goal: <= 0.3 degrees mean
    # The baseline this beats: about a tenth of a voxel and 9 degrees.
    gs_edt = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, method="edt", keep_density=False)
    pos_e, ang_e = ph.surface_errors(gs_edt["surface"], p, n)
    assert ang_e.mean() > 5.0 and pos_e.mean() > 0.1


def test_sphere_band_values_are_distances(sphere16):
    f, c, _, _ = sphere16
    g = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, keep_density=False)["surface"]
    ijk, v = g.active_ijk()
    exact = np.linalg.norm(ijk - c, axis=1) - 16.0
    assert g.background == 3.0 and g.grid_class is GridClass.LEVEL_SET
    assert np.abs(v - exact).max() < 0.08
    assert g.values_at_ijk([[20, 20, 20]])[0] == -3.0  # deep inside: -background
    assert g.values_at_ijk([[0, 0, 0]])[0] == 3.0


@pytest.mark.parametrize("sigma, goal", [(0.0, 3.0), (1.5, 0.15)], ids=["unsmoothed", "sigma1.5"])
def test_sigma_option_is_recorded_and_trades_smoothness(sphere16, sigma, goal):
    f, c, p, n = sphere16
    g = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, sigma=sigma, keep_density=False)["surface"]
    pos, ang = ph.surface_errors(g, p, n)
    assert g.metadata["sigma_voxels"] == (sigma, sigma, sigma)
    assert ang.mean() < goal and pos.mean() < 0.05


def test_noisy_sphere_with_prefilter():
    c = np.array([16.4, 15.8, 16.2])
    f = ph.ellipsoid_density((32, 32, 32), np.eye(4), c, (12, 12, 12), k=8)
    f += np.random.default_rng(5).normal(0, 0.05, f.shape)
    p, n = ph.ellipsoid_truth(c, (12, 12, 12), 2000)
    g = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, sigma=2.0, keep_density=False)["surface"]
    pos, ang = ph.surface_errors(g, p, n)
    assert pos.mean() < 0.05 and ang.mean() < 1.0


def test_tilted_anisotropic_ellipsoid_in_world_units():
    R = ph.rotation([1, 1, 0], 25)
    A = np.eye(4)
    A[:3, :3] = R @ np.diag([0.8, 0.8, 2.0])
    A[:3, 3] = [-20.0, -18.0, 5.0]
    shape = (44, 44, 18)
    centre = A[:3, :3] @ (np.array(shape) / 2 - 0.5) + A[:3, 3]
    radii = (11.0, 9.0, 8.0)
    f = ph.ellipsoid_density(shape, A, centre, radii, k=8)
    g = scan.scan_to_sdf(Volume(f, A), iso=0.5, keep_density=False)["surface"]
    # The output keeps the input rotation with cubic voxels of the finest spacing.
    np.testing.assert_allclose(g.transform.linear, R * 0.8, atol=1e-12)
    np.testing.assert_allclose(g.transform.translation, A[:3, 3])
    p, n = ph.ellipsoid_truth(centre, radii, 2000)
    pos, ang = ph.surface_errors(g, p, n)
    assert pos.mean() < 0.1 and ang.mean() < 2.0
    coarse = scan.scan_to_sdf(Volume(f, A), iso=0.5, voxel_size=1.6, keep_density=False)["surface"]
    assert coarse.voxel_size == pytest.approx(1.6)
    pos_c, _ = ph.surface_errors(coarse, p, n)
    assert pos_c.mean() < 0.1


@pytest.mark.slow
def test_torus_phantom():
    A = np.eye(4)
    c = (23.6, 23.4, 11.7)
    f = ph.torus_density((48, 48, 24), A, c, 14.0, 6.0)
    p, n = ph.torus_truth(c, 14.0, 6.0, 3000)
    g = scan.scan_to_sdf(Volume(f, A), iso=0.5, keep_density=False)["surface"]
    pos, ang = ph.surface_errors(g, p, n)
    assert pos.mean() < 0.05 and ang.mean() < 0.5


def test_slabs_give_the_same_grid(sphere16, monkeypatch):
    f = sphere16[0]
    one = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, keep_density=False)["surface"]
    monkeypatch.setattr(scan, "SLAB_BYTES", 1)  # one 8-plane slab at a time
    many = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, keep_density=False)["surface"]
    assert one.equals(many)


def test_slab_memory_option_gives_the_same_grid(sphere16):
    """A memory target small enough for one 8-plane slab at a time (five of them here).

    Every value depends only on the input near its voxel (finite prefilter, fixed-order
    sums, margins in every axis), so the slabs give the one-slab grid bit for bit.
    """
    f = sphere16[0]
    one = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, keep_density=False)["surface"]
    many = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, keep_density=False, slab_memory=1)["surface"]
    assert one.equals(many)
    np.testing.assert_array_equal(one.leaf_values, many.leaf_values)


def test_fir_prefilter_is_local_and_matches_the_recursive_one():
    rng = np.random.default_rng(3)
    a = rng.random((40, 37, 33)).astype(np.float32)
    whole = ks.bspline_prefilter3_fir(a)
    np.testing.assert_allclose(whole, ks.bspline_prefilter3(a), rtol=0, atol=5e-6)
    t = ks.FIR_TAPS
    sub = ks.bspline_prefilter3_fir(a[5:35, 4:30, 6:28])
    np.testing.assert_array_equal(sub[t:-t, t:-t, t:-t], whole[5 + t:35 - t, 4 + t:30 - t, 6 + t:28 - t])


def _tiling(lo, hi, cuts):
    """Boxes tiling [lo, hi] cut at the given planes per axis."""
    import itertools

    axes = []
    for d in range(3):
        pts = [int(lo[d])] + [c for c in cuts[d] if lo[d] < c <= hi[d]] + [int(hi[d]) + 1]
        axes.append([(pts[i], pts[i + 1] - 1) for i in range(len(pts) - 1)])
    return [((a[0], b[0], c[0]), (a[1], b[1], c[1])) for a, b, c in itertools.product(*axes)]


def _tilted_ellipsoid():
    th = 0.3
    rot = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    A = np.eye(4)
    A[:3, :3] = rot @ np.diag([0.8, 1.0, 1.5])
    A[:3, 3] = [3, -2, 5]
    centre = A[:3, :3] @ np.array([22, 20, 12]) + A[:3, 3]
    return Volume(ph.ellipsoid_density((44, 40, 26), A, centre, (12, 9, 10), k=6), A)


@pytest.mark.parametrize("voxel_size, cuts", [(None, [[8, 24], [16], [8]]), (1.3, [[-8, 16], [8, 32], [16]])],
                         ids=["native", "resampled"])
def test_ijk_box_parts_stitch_into_the_whole_bit_for_bit(voxel_size, cuts):
    from distmap.converters.split import stitch_sets

    vol = _tilted_ellipsoid()
    whole = scan.scan_to_sdf(vol, iso=0.5, voxel_size=voxel_size)
    lo, hi = scan.index_box(None, volume=vol, voxel_size=voxel_size)
    boxes = _tiling(lo, hi, cuts)
    parts = [scan.scan_to_sdf(vol, iso=0.5, voxel_size=voxel_size, ijk_box=b) for b in boxes]
    assert len(boxes) >= 8 and sum(p["surface"].leaf_count > 0 for p in parts) >= 4
    stitched = stitch_sets(parts)
    for name in ("surface", "density"):
        assert stitched[name].equals(whole[name]), name
        np.testing.assert_array_equal(stitched[name].leaf_values, whole[name].leaf_values)


def test_ijk_box_of_a_label_map_and_only_the_box_is_converted():
    from distmap.converters.split import stitch

    d = np.zeros((40, 36, 30), np.uint8)
    d[6:20, 8:28, 5:25] = 1
    d[22:36, 6:30, 8:22] = 2
    vol = Volume(d, np.eye(4))
    whole = scan.scan_to_sdf(vol, label="all", keep_density=False)
    lo, hi = scan.index_box(None, volume=vol)
    boxes = _tiling(lo, hi, [[16, 24], [16], []])
    parts = [scan.scan_to_sdf(vol, label="all", keep_density=False, ijk_box=b) for b in boxes]
    for name in ("label_1", "label_2"):
        assert stitch([p[name] for p in parts]).equals(whole[name]), name
    for b, p in zip(boxes, parts, strict=True):
        o = p["label_1"].leaf_origins
        assert np.all(o >= b[0]) and np.all(o + 7 <= b[1])


@pytest.mark.parametrize("kwargs, match", [
    (dict(ijk_box=((0, 0, 0), (10, 7, 7))), r"ijk_box must start on a multiple of 8"),
    (dict(ijk_box=((0, 0, 0), (7, 7, 7)), method="mc"), r"method 'mc' works on the whole volume"),
    (dict(ijk_box=((0, 0, 0), (7, 7, 7)), method="edt"), r"method 'edt' works on the whole volume"),
], ids=["off-leaf", "mc", "edt"])
def test_ijk_box_refusals(sphere16, kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        scan.scan_to_sdf(Volume(sphere16[0], np.eye(4)), iso=0.5, **kwargs)
    assert scan.clip_refusal(method=kwargs.get("method", "reinit")) is None or "method" in kwargs


def test_far_blocks_are_skipped_but_keep_their_sign():
    """A half-space: only the blocks near the plane are computed; the rest are tiles or empty.

    ``x < 40.3`` is inside. The partial-volume ramp is one sample wide, so the
    unsmoothed spline puts the 0.5 level within a tenth of a voxel of the plane;
    band values are then ``x`` minus one constant, and deep voxels +-background.
    """
    x = np.arange(96, dtype=float)[:, None, None] * np.ones((1, 24, 24))
    f = np.clip(40.3 - x + 0.5, 0.0, 1.0)
    g = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, sigma=0, keep_density=False)["surface"]
    assert set(np.unique(g.leaf_origins[:, 0])) == {32, 40}  # the leaves at the plane, nothing else
    assert set(np.unique(g.tile_origins[:, 0])) == {0, 8, 16, 24}  # inside tiles beyond the band
    ijk, v = g.active_ijk()
    offset = ijk[:, 0] - v
    assert np.ptp(offset) < 1e-4 and abs(offset.mean() - 40.3) < 0.1
    np.testing.assert_array_equal(g.values_at_ijk([[3, 5, 7], [90, 5, 7]]), [-3.0, 3.0])


#: (method, mean and max position error in voxels, mean and max normal error in degrees) on the
#: noiseless radius-16 sphere: measured 0.015/0.04 vox, 0.13/0.9 deg (reinit); 0.030/0.098 vox,
#: 1.3/5.5 deg (mc: flat facets); 0.15/0.49 vox, 9.0/37 deg (edt).
SPHERE_GOALS = [
    ("reinit", 0.05, 0.1, 0.3, 2.0),
    ("mc", 0.05, 0.1, 2.0, 8.0),
    ("edt", 0.2, 0.6, 12.0, 45.0),
]


@pytest.mark.parametrize("method, pos_mean, pos_max, ang_mean, ang_max", SPHERE_GOALS,
                         ids=[g[0] for g in SPHERE_GOALS])
def test_every_method_on_the_sphere(sphere16, method, pos_mean, pos_max, ang_mean, ang_max):
    f, c, p, n = sphere16
    g = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, method=method, keep_density=False)["surface"]
    pos, ang = ph.surface_errors(g, p, n)
    assert g.metadata["method"] == method
    assert pos.mean() < pos_mean and pos.max() < pos_max
    assert ang.mean() < ang_mean and ang.max() < ang_max
    assert g.values_at_ijk([[20, 20, 20]])[0] == -3.0 and g.values_at_ijk([[0, 0, 0]])[0] == 3.0


def test_marching_cubes_route_gives_distances_to_its_mesh(sphere16):
    """Band values are exact distances to the Lewiner mesh, which lies on the sphere
    to a tenth of a voxel; the mesh's size is recorded."""
    pytest.importorskip("skimage")
    f, c, _, _ = sphere16
    g = scan.scan_to_sdf(Volume(f, np.eye(4)), iso=0.5, method="mc", keep_density=False)["surface"]
    assert g.metadata["sigma_voxels"] == (0.0, 0.0, 0.0) and g.metadata["mc_triangles"] > 5000
    ijk, v = g.active_ijk()
    exact = np.linalg.norm(ijk - c, axis=1) - 16.0
    assert np.abs(v - exact).max() < 0.15 and np.abs(v - exact).mean() < 0.04
    assert np.all(np.abs(v) < 3.0)


def test_marching_cubes_route_in_world_units():
    """Tilted, anisotropic voxels: the mesh is built in input index space and measured in world mm."""
    pytest.importorskip("skimage")
    R = ph.rotation([0, 1, 1], 20)
    A = np.eye(4)
    A[:3, :3] = R @ np.diag([1.0, 1.0, 2.0])
    shape = (36, 36, 18)
    centre = A[:3, :3] @ (np.array(shape) / 2 - 0.5)
    f = ph.ellipsoid_density(shape, A, centre, (12.0, 10.0, 9.0), k=8)
    g = scan.scan_to_sdf(Volume(f, A), iso=0.5, method="mc", keep_density=False)["surface"]
    p, n = ph.ellipsoid_truth(centre, (12.0, 10.0, 9.0), 2000)
    pos, ang = ph.surface_errors(g, p, n)
    assert g.voxel_size == pytest.approx(1.0)
    assert pos.mean() < 0.1 and ang.mean() < 3.0


# -- label maps, binary masks, density ----------------------------------------------------
def _two_balls():
    ijk = np.argwhere(np.ones((40, 30, 30), bool)).astype(float)
    lab = np.zeros(len(ijk), np.uint8)
    lab[np.linalg.norm(ijk - (11, 15, 15), axis=1) < 7] = 1
    lab[np.linalg.norm(ijk - (29, 15, 15), axis=1) < 6] = 3
    return lab.reshape(40, 30, 30)


def test_label_map_gives_one_level_set_per_label():
    lab = _two_balls()
    gs = scan.scan_to_sdf(Volume(lab, np.eye(4), source="balls.nii"), label="all", keep_density=False)
    assert sorted(gs) == ["label_1", "label_3"]
    for name, c, r in (("label_1", (11, 15, 15), 7), ("label_3", (29, 15, 15), 6)):
        g = gs[name]
        assert g.metadata["label"] == int(name[-1])
        # A voxelised ball of radius r: its smoothed 0.5 surface lies within a voxel of r.
        for axis in range(3):
            x = np.array(c, float)
            x[axis] += r
            assert abs(g.sample_trilinear([x])[0]) < 0.7
        assert g.sample_trilinear([c])[0] == -g.background
    one = scan.scan_to_sdf(Volume(lab, np.eye(4)), label=3, keep_density=False)
    assert list(one) == ["surface"] and one["surface"].sample_trilinear([(11, 15, 15)])[0] > 0


def test_binary_mask_is_smoothed_at_its_midpoint():
    lab = (_two_balls() == 1).astype(np.uint8) * 255
    g = scan.scan_to_sdf(Volume(lab, np.eye(4)), keep_density=False)["surface"]
    assert g.metadata["iso"] == 127.5 and g.metadata["iso_method"] == "binary_midpoint"
    assert g.metadata["binary"] is True and g.metadata["sigma_voxels"] == (1.0, 1.0, 1.0)


def test_otsu_iso_and_density_grid():
    f = (ph.ellipsoid_density((24, 24, 24), np.eye(4), (11.5, 12.2, 11.8), (7, 7, 7), k=4) * 200 + 20)
    vol = Volume(f.astype(np.float32), np.eye(4), source="ball.nrrd")
    gs = scan.scan_to_sdf(vol, iso="auto")
    g = gs["surface"]
    assert g.metadata["iso_method"] == "otsu" and 60 < g.metadata["iso"] < 180
    dens = gs["density"]
    assert dens.grid_class is GridClass.FOG_VOLUME and dens.background == 0.0
    ijk = np.argwhere(np.ones(f.shape, bool))
    np.testing.assert_allclose(dens.values_at_ijk(ijk), f.astype(np.float32).ravel(), rtol=1e-6)
    assert dens.transform == vol.transform


# -- bad input ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(iso=300.0), r"scan\.nii: nothing above iso 300"),
        (dict(iso=-1.0), r"scan\.nii: nothing below iso"),
        (dict(method="fmm"), r"method must be one of reinit, edt, mc, got 'fmm'"),
        (dict(slab_memory=0), r"scan\.nii: slab_memory must be a positive number of bytes"),
        (dict(sigma=-1), r"sigma must be >= 0"),
        (dict(half_width=0.5), r"half_width must be >= 1"),
        (dict(iso="bright"), r"iso must be a number or 'auto'"),
        (dict(label=7), r"label 7 is not in the volume"),
        (dict(voxel_size=0), r"voxel_size must be a finite positive number"),
    ],
    ids=["nothing-above", "nothing-below", "method", "slab-memory", "sigma", "half-width", "iso-str", "label",
         "voxel-size"],
)
def test_bad_options_are_refused(kwargs, match):
    vol = Volume(_two_balls(), np.eye(4), source="scan.nii")
    with pytest.raises(InvalidInputError, match=match):
        scan.scan_to_sdf(vol, **kwargs)


def test_constant_volume_is_refused():
    with pytest.raises(InvalidInputError, match=r"flat\.mhd: the volume is constant"):
        scan.scan_to_sdf(Volume(np.zeros((8, 8, 8), np.uint8), np.eye(4), source="flat.mhd"))


def test_not_a_volume_is_refused():
    with pytest.raises(InvalidInputError, match="volume must be a Volume"):
        scan.scan_to_sdf(np.zeros((8, 8, 8)))


# -- files --------------------------------------------------------------------------------
def test_convert_file_head_mr(data_dir):
    gs = scan.convert_file(data_dir / "scans/HeadMRVolume/HeadMRVolume.mhd", iso="auto")
    g = gs["surface"]
    assert g.voxel_size == 4.0 and g.metadata["iso_method"] == "otsu"
    assert 20 < g.metadata["iso"] < 80 and g.active_voxels > 10000
    assert "density" in gs


def test_convert_path_dispatches_scans(data_dir):
    from distmap.converters.dispatch import convert_path

    gs = convert_path(data_dir / "scans/HeadMRVolume/HeadMRVolume.mhd", iso="60", sigma=None)
    assert gs["surface"].metadata["iso"] == 60.0


def test_sample_phantom_ct_bone_shell():
    """The README demo sample: at each face's mid-level the zero set is on the face.

    The bone shell lies between the ellipsoids of semi-axes (26, 22, 23) and
    (31, 27, 28) mm; tissue is 40 HU, bone 1200, air -1000, so the inner face's
    mid-level is 620 HU and the outer face's 100 HU.
    """
    path = Path(__file__).resolve().parents[2] / "samples/phantom_ct.nii.gz"
    if not path.exists():
        pytest.skip("samples/phantom_ct.nii.gz not generated")
    for iso, radii in ((620, (26.0, 22.0, 23.0)), (100, (31.0, 27.0, 28.0))):
        gs = scan.convert_file(path, iso=str(iso))
        g = gs["surface"]
        for axis in range(3):
            x = np.zeros(3)
            x[axis] = radii[axis]
            assert abs(g.sample_trilinear([x])[0]) < 0.15  # mm
    x = np.array([[24.0, 0, 0], [28.5, 0, 0], [33.0, 0, 0]])
    # iso 100: tissue (40 HU) is below it, so outside; bone inside; air outside.
    np.testing.assert_array_equal(np.sign(g.sample_trilinear(x)), [1, -1, 1])
    assert gs["density"].sample_nearest([[0.0, 0.0, 0.0]])[0] == pytest.approx(40, abs=40)


def test_tiny_label_is_skipped_among_many_but_refused_alone(caplog):
    lab = _two_balls()
    lab[2, 2, 2] = 5  # one voxel: the one-voxel pre-filter leaves it below 0.5
    gs = scan.scan_to_sdf(Volume(lab, np.eye(4), source="seg.nrrd"), label="all", keep_density=False)
    assert sorted(gs) == ["label_1", "label_3"] and gs.metadata["skipped"] == "label_5"
    assert "label_5 has no surface" in caplog.text
    with pytest.raises(InvalidInputError, match=r"seg\.nrrd: no iso-surface at 0\.5 .* try sigma=0"):
        scan.scan_to_sdf(Volume(lab, np.eye(4), source="seg.nrrd"), label=5, keep_density=False)
    one = scan.scan_to_sdf(Volume(lab, np.eye(4)), label=5, sigma=0, keep_density=False)["surface"]
    assert one.sample_trilinear([(2.0, 2.0, 2.0)])[0] < 0
