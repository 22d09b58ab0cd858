"""The evaluator: Fig. 7 acceptance numbers, metrics against known answers, the error view."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.formats.transform import Transform
from distmap.render.evaluate import (
    angle_deg,
    error_stats,
    error_view,
    evaluate,
    evaluate_phantom,
    make_phantom,
)
from distmap.render.truth import MeshTruth, SphereTruth

from .test_truth import icosphere


def test_acceptance_sphere_r16_distance_cd2():
    r = evaluate_phantom("sphere", radius_voxels=16, field="distance", estimators=("cd2",))
    mean = r.to_dict()["normal_error_deg"]["cd2"]["mean"]
    assert 0.015 <= mean <= 0.03


def test_acceptance_sphere_r16_binary_central_differences():
    r = evaluate_phantom("sphere", radius_voxels=16, field="binary", estimators=("cd2",))
    assert r.to_dict()["normal_error_deg"]["cd2"]["mean"] > 8.0


def test_gaussian_prefilter_helps_binary_fields():
    b = evaluate_phantom("sphere", radius_voxels=8, field="binary", estimators=("cd2",), samples=4000)
    g = evaluate_phantom("sphere", radius_voxels=8, field="gaussian", estimators=("cd2",), samples=4000)
    eb = b.normal_error_stats["cd2"]["mean"]
    eg = g.normal_error_stats["cd2"]["mean"]
    assert 1.0 < eg < 6.0 < eb


def test_distance_map_error_falls_as_one_over_r_squared():
    e8 = evaluate_phantom("sphere", radius_voxels=8, estimators=("cd2",), samples=4000).normal_error_stats
    e16 = evaluate_phantom("sphere", radius_voxels=16, estimators=("cd2",), samples=4000).normal_error_stats
    ratio = e8["cd2"]["mean"] / e16["cd2"]["mean"]
    assert 3.3 < ratio < 4.7


def test_json_contract():
    r = evaluate_phantom("sphere", radius_voxels=6, samples=500, estimators=("cd2", "cd4", "bspline"))
    d = json.loads(json.dumps(r.to_dict()))
    assert d["samples"] == 500
    for est in ("cd2", "cd4", "bspline"):
        assert {"mean", "rms", "median", "p95", "p99", "max"} <= set(d["normal_error_deg"][est])
    assert {"mean", "rms", "median", "p95", "p99", "max"} <= set(d["position_error_voxels"])
    assert d["params"]["field"] == "distance" and d["params"]["radius_voxels"] == 6.0
    assert d["sign_errors"]["errors"] == 0
    assert d["edge_bins"] is None  # a sphere has no sharp edges


def test_angle_keeps_precision_for_tiny_angles():
    eps = 1e-9
    a = np.array([[1.0, 0.0, 0.0]])
    b = np.array([[1.0, eps, 0.0]])
    np.testing.assert_allclose(angle_deg(a, b), np.degrees(eps), rtol=1e-9)
    np.testing.assert_allclose(angle_deg(a, -a), 180.0)
    assert np.isnan(angle_deg(a, np.zeros((1, 3))))[0]


def test_error_stats_of_known_values():
    v = np.array([1.0, 2.0, 3.0, 4.0, np.nan])
    s = error_stats(v)
    assert s["count"] == 4 and s["invalid"] == 1
    assert s["mean"] == 2.5 and s["max"] == 4.0 and s["median"] == 2.5
    np.testing.assert_allclose(s["rms"], np.sqrt(7.5))
    np.testing.assert_allclose(s["p95"], np.percentile([1, 2, 3, 4], 95))
    assert error_stats([np.nan])["mean"] is None


def test_position_and_eikonal_on_exact_and_scaled_fields():
    grid, truth = make_phantom("sphere", radius_voxels=10, seed=1)
    r = evaluate(grid, truth, estimators=("cd2",), samples=2000)
    d = r.to_dict()
    assert d["position_error_voxels"]["max"] < 0.05
    assert d["eikonal_residual"]["mean"] < 0.01
    # Doubling the values: same zero set, same normals, gradient twice too long.
    doubled = grid.replace(leaf_values=grid.leaf_values * 2, tile_values=grid.tile_values * 2,
                           background=2 * grid.background)
    d2 = evaluate(doubled, truth, estimators=("cd2",), samples=2000).to_dict()
    np.testing.assert_allclose(d2["eikonal_residual"]["median"], 1.0, atol=0.02)
    np.testing.assert_allclose(d2["normal_error_deg"]["cd2"]["mean"], d["normal_error_deg"]["cd2"]["mean"],
                               rtol=1e-5)


def test_sign_errors_are_counted():
    grid, truth = make_phantom("sphere", radius_voxels=10, seed=2)
    vals = grid.leaf_values.copy()
    act = grid.leaf_active
    # Flip the sign of active voxels in one leaf, where the true distance is large.
    n = int(np.argmax((act & (np.abs(vals) > 1.5)).reshape(len(vals), -1).sum(1)))
    flip = act[n] & (np.abs(vals[n]) > 1.5)
    vals[n][flip] *= -1
    bad = grid.replace(leaf_values=vals)
    s = evaluate(bad, truth, estimators=("cd2",), samples=200, sign_samples=10**7).to_dict()["sign_errors"]
    assert s["errors"] == int(flip.sum())


def test_box_error_concentrates_at_edges():
    r = evaluate_phantom("box", radius_voxels=12, samples=6000, estimators=("cd2",))
    bins = r.to_dict()["edge_bins"]["cd2"]
    near, far = bins[0], bins[-1]
    assert near["count"] > 0 and far["count"] > 0
    assert near["mean"] > 5.0 and far["mean"] < 0.01
    worst = r.worst("cd2", 5)
    assert all(w["edge_distance_voxels"] < 1.5 for w in worst)


def test_faceting_is_kept_apart_from_voxel_error():
    # A fine sphere level set checked against a coarse tessellation of the same sphere:
    # the mesh's faceting dominates; the grid against the shape stays small.
    grid, sph = make_phantom("sphere", radius_voxels=12, seed=3)
    v, f = icosphere(level=3, radius=sph.radius, center=sph.center)
    mesh = MeshTruth(v, f, reference=sph)
    d = evaluate(grid, mesh, estimators=("cd2",), samples=4000, sign_samples=2000).to_dict()
    assert d["faceting_error_deg"]["mean"] > 1.0
    assert d["normal_error_vs_reference_deg"]["cd2"]["mean"] < 0.2
    np.testing.assert_allclose(d["normal_error_deg"]["cd2"]["mean"], d["faceting_error_deg"]["mean"], rtol=0.1)


def test_evaluate_against_implicit_truth_and_converter_grid():
    impl = pytest.importorskip("distmap.converters.implicit")
    shape = impl.Torus(major_radius=1.0, minor_radius=0.35, axis=(0.3, 0.2, 1.0))
    grid = impl.implicit_to_sdf(shape, voxel_size=0.035)
    d = evaluate(grid, shape, estimators=("cd2",), samples=3000).to_dict()
    # Tube radius 10 voxels: CD2 error of the order of the sphere's at R = 10.
    assert d["normal_error_deg"]["cd2"]["mean"] < 0.15
    assert d["position_error_voxels"]["p99"] < 0.1
    assert d["sign_errors"]["errors"] == 0


def test_error_view_of_a_sphere():
    grid, truth = make_phantom("sphere", radius_voxels=12, seed=4)
    img, err, vmax = error_view(grid, truth, size=40)
    assert img.shape == (40, 40, 3)
    hit = np.isfinite(err)
    assert hit.sum() > 200
    assert np.nanmax(err) < 0.3 and vmax <= np.nanmax(err)
    # Misses show the background.
    np.testing.assert_allclose(img[~hit], np.broadcast_to([0.11, 0.11, 0.13], img[~hit].shape), atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(kind="cone"), "kind must be one of sphere, torus, box"),
        (dict(field="ct"), "field must be one of distance, binary, gaussian, density"),
        (dict(radius_voxels=0.5), r"radius_voxels must be in \[1, 512\]"),
        (dict(estimators=("cd9",)), "estimator must be one of"),
        (dict(samples=0), "samples must be >= 1"),
        (dict(half_width=0.5), "half_width must be in"),
    ],
    ids=["kind", "field", "radius", "estimator", "samples", "half-width"],
)
def test_phantom_options_are_checked(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        evaluate_phantom(**{"radius_voxels": 4, "samples": 10, **kwargs})


def test_evaluate_checks_its_grid():
    with pytest.raises(InvalidInputError, match="grid must be a Grid or GridSet"):
        evaluate("grid.vdb", SphereTruth((0, 0, 0), 1.0))
    g = Grid.from_dense(np.ones((8, 8, 8), np.float32), transform=Transform.uniform(1.0), background=3.0)
    with pytest.raises(InvalidInputError, match="estimators must name at least one"):
        evaluate(g, SphereTruth((0, 0, 0), 1.0), estimators=())


# -- stability: thin walls and features below a voxel -------------------------------------
def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("thickness_voxels", [0.6, 1.5, 3.0], ids=["t0.6", "t1.5", "t3.0"])
def test_local_thickness_of_a_rotated_slab_is_its_thickness(thickness_voxels):
    from distmap.render.evaluate import local_thickness
    from distmap.render.truth import BoxTruth

    h = 0.1
    slab = BoxTruth((0.013, -0.021, 0.0071), (1.5, 1.5, 0.5 * thickness_voxels * h), rotation=_rotation(4))
    p, n = slab.sample_surface(3000, np.random.default_rng(2))
    th = local_thickness(slab, p, n, voxel_size=h)
    big = np.abs(np.abs(n @ slab.rotation[:, 2]) - 1.0) < 1e-9
    # On the two large faces the ray through the wall meets the other face: exactly
    # the thickness (a point within 0.01 voxels of the rim may run down the side face
    # instead). From the rims it runs 30 voxels along the slab: beyond the reach
    # (but for points on a rim's own edges, which may run down a large face).
    rim = np.abs(slab._local(p)[:, :2]).max(1) > 1.5 - 0.001
    np.testing.assert_allclose(th[big & ~rim], thickness_voxels, atol=1e-3)
    assert np.mean(np.isinf(th[~big])) > 0.95


def test_stability_flags_a_fin_below_a_voxel_and_not_a_thick_cube():
    from distmap.converters.implicit import Box, Union, implicit_to_sdf

    h = 0.1
    cube = Box(size=(1.2, 1.2, 1.2), center=(0.013, -0.021, 0.0071))
    fin = Box(size=(2.4, 2.4, 0.6 * h), center=(1.8, 0.0, 0.03))
    # The fin's two faces are 2 x 2.4^2 of the 8.64 + 11.52 (less the small overlap).
    fin_share = 2 * 2.4 * 2.4 / (6 * 1.2 ** 2 + 2 * 2.4 * 2.4 + 4 * 2.4 * 0.06)
    shape = Union(cube, fin)
    st = evaluate(implicit_to_sdf(shape, voxel_size=h), shape, estimators=("cd2",), samples=6000,
                  seed=1).to_dict()["stability"]
    regions = {r["region"]: r for r in st["regions"]}
    sub = regions["feature < 1 voxel"]
    assert sub["fraction"] == pytest.approx(fin_share, abs=0.03)
    # The fin's surface is not where the grid puts it (its voxel centres barely reach
    # inside): several times the rest's position error, so it is flagged.
    assert sub["position_ratio"] > 2.0 and "feature < 1 voxel" in st["flagged"]
    assert "wall < 2 voxels" in st["present"]
    # Binned by thickness, the fin lands in the first bin and the cube's faces in the last.
    bins = st["thickness_bins"]["cd2"]
    assert bins[0]["count"] == sub["count"] and bins[-1]["count"] > 0.3 * 6000
    # A thick cube alone has no thin region at all.
    st = evaluate(implicit_to_sdf(cube, voxel_size=h), cube, estimators=("cd2",), samples=3000,
                  seed=1).to_dict()["stability"]
    assert "wall < 2 voxels" not in st["present"] and "feature < 1 voxel" not in st["present"]
    assert "sharp edge < 1 voxel" in st["flagged"]


def test_stability_is_in_the_json_and_the_report(tmp_path):
    from distmap.render.report import report_html

    grid, truth = make_phantom("box", radius_voxels=6, seed=5)
    res = evaluate(grid, truth, estimators=("cd2",), samples=2000)
    d = json.loads(json.dumps(res.to_dict()))
    assert set(d["stability"]) >= {"thickness_bins", "position_by_thickness", "regions", "present", "flagged"}
    text = report_html(res)
    assert "Stability: where the error is large" in text and "sharp edge &lt; 1 voxel" in text


def test_stability_near_the_edges_of_a_rotated_cube():
    # Exact distances of a randomly rotated cube: flat faces are exact far from the
    # edges (CD2 of a linear field), and within a voxel of an edge the normals blend.
    grid, truth = make_phantom("box", radius_voxels=10, seed=3)
    res = evaluate(grid, truth, estimators=("cd2",), samples=4000)
    d = res.to_dict()
    far = [b for b in d["edge_bins"]["cd2"] if b["lo_voxels"] >= 4.0]
    assert all(b["count"] > 0 and b["max"] < 1e-3 for b in far)
    regions = {r["region"]: r for r in d["stability"]["regions"]}
    near = regions["sharp edge < 1 voxel"]
    assert near["mean_deg"] > 10.0 and near["ratio"] > 10.0
    assert d["stability"]["flagged"] == ["sharp edge < 1 voxel"]
    # Edge samples are a known share of the surface: 12 edges of length 20 voxels,
    # a 1-voxel strip on each of their two faces, over 6 faces of 20^2 (corners aside).
    assert near["fraction"] == pytest.approx(12 * 2 * 20 / (6 * 20 ** 2), abs=0.05)


@pytest.mark.slow
def test_stability_near_the_creases_of_fandisk():
    from pathlib import Path

    from distmap.converters.dispatch import convert_path

    path = Path("/work/shared/data/meshes/classic/fandisk.off")
    if not path.exists():
        pytest.skip("shared meshes not available")
    g = convert_path(path, resolution=64).surface
    d = evaluate(g, path, estimators=("cd2",), samples=4000, sign_samples=2000).to_dict()
    regions = {r["region"]: r for r in d["stability"]["regions"]}
    # Near its creases the error is many times that of its smooth patches.
    assert regions["sharp edge < 1 voxel"]["ratio"] > 5.0
    assert "sharp edge < 1 voxel" in d["stability"]["flagged"]
    bins = d["edge_bins"]["cd2"]
    assert bins[0]["mean"] > 5 * bins[2]["mean"]
