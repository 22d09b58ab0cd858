"""The voxel-size-from-error-target model: inverse consistency, curvature estimates, and a
conversion at the chosen voxel size that meets its target."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distmap.errors import InvalidInputError
from distmap.render.error_model import (
    MAX_H_KAPPA,
    estimate_max_curvature,
    plan_voxel_size,
    predict_normal_error_deg,
    voxel_size_for_normal_error,
)
from distmap.render.evaluate import make_phantom
from distmap.render.truth import MeshTruth, SphereTruth, TorusTruth

from .test_truth import icosphere
from conftest import TORUS_SCENE


@pytest.mark.parametrize("est", ["cd2", "cd4", "bspline"], ids=["cd2", "cd4", "bspline"])
@pytest.mark.parametrize("stat", ["mean", "p99", "max"], ids=["mean", "p99", "max"])
def test_inverse_meets_the_target_exactly(est, stat):
    h = voxel_size_for_normal_error(0.05, 2.0, estimator=est, statistic=stat)
    np.testing.assert_allclose(predict_normal_error_deg(h, 2.0, estimator=est, statistic=stat), 0.05, rtol=1e-12)
    # Halving the voxel size quarters the predicted error.
    np.testing.assert_allclose(predict_normal_error_deg(h / 2, 2.0, estimator=est, statistic=stat), 0.0125,
                               rtol=1e-12)


def test_model_is_capped_where_it_stops_holding_and_flat_surfaces_are_free():
    assert voxel_size_for_normal_error(30.0, 1.0) == MAX_H_KAPPA
    assert voxel_size_for_normal_error(0.1, 0.0) == math.inf


@pytest.mark.parametrize("stat", ["max", "mean"], ids=["max", "mean"])
def test_plan_for_a_sphere_meets_its_target_when_converted(stat):
    sphere = SphereTruth((0.0, 0.0, 0.0), 1.0)
    plan = plan_voxel_size(sphere, 0.05, statistic=stat)
    assert plan.curvature == 1.0 and plan.predicted_deg == pytest.approx(0.05)
    grid, truth = make_phantom("sphere", radius_voxels=1.0 / plan.voxel_size, seed=3)
    check = plan.check(grid, truth, samples=6000)
    # The constants are rounded up from the worst shape: met, and not by a wide margin.
    assert check["meets_target"]
    assert 0.6 * plan.target_deg < check["measured_deg"] <= plan.target_deg


def test_curvature_estimates():
    assert estimate_max_curvature(TorusTruth((0, 0, 0), 2.0, 0.5)) == 2.0
    v, f = icosphere(level=4, radius=2.0)
    # Vertex normals of an uneven tessellation scatter: the 99th percentile errs high
    # (a finer voxel than needed), never low.
    assert 0.5 <= estimate_max_curvature(MeshTruth(v, f)) < 0.65
    impl = pytest.importorskip("distmap.converters.implicit")
    torus = impl.Torus(major_radius=1.0, minor_radius=0.25, axis=(0.2, 0.3, 1.0))
    np.testing.assert_allclose(estimate_max_curvature(torus, samples=1500), 4.0, rtol=0.02)
    # Creases (a cube's edges) fall in the discarded tail: a box is flat.
    cube = impl.Box(size=1.0)
    assert estimate_max_curvature(cube, samples=1500) < 1e-3


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: predict_normal_error_deg(0.0, 1.0), "voxel_size must be a positive number"),
        (lambda: predict_normal_error_deg(0.1, -1.0), "curvature must be a non-negative number"),
        (lambda: voxel_size_for_normal_error(0.1, 1.0, estimator="sobel"), "the error model covers estimators"),
        (lambda: voxel_size_for_normal_error(0.1, 1.0, statistic="p50"), "statistic must be one of mean, p99, max"),
        (lambda: plan_voxel_size(None, 0.1), "needs a source or a curvature"),
        (lambda: plan_voxel_size(None, -0.1, curvature=1.0), "max_normal_error_deg must be a positive number"),
    ],
    ids=["voxel", "curvature", "estimator", "statistic", "source", "target"],
)
def test_error_model_inputs_are_checked(call, match):
    with pytest.raises(InvalidInputError, match=match):
        call()


def _write_off(path, v, f):
    lines = ["OFF", f"{len(v)} {len(f)} 0"]
    lines += [f"{a:.12g} {b:.12g} {c:.12g}" for a, b, c in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _cd2_mean(grid, source):
    from distmap.render.evaluate import evaluate
    from distmap.render.truth import truth_from_source

    res = evaluate(grid, truth_from_source(source), estimators=("cd2",), samples=8000, seed=11)
    e = res.normal_errors["cd2"]
    return float(np.mean(e[np.isfinite(e)]))


def test_convert_for_normal_error_meets_the_target_on_an_analytic_torus(tmp_path):
    from distmap.render.error_model import convert_for_normal_error

    scene = tmp_path / "torus.toml"
    scene.write_text(TORUS_SCENE, encoding="utf-8")
    res = convert_for_normal_error(scene, 0.05, samples=8000)
    g = res.grids.surface
    # The model alone suffices on a smooth analytic surface: no refinement.
    assert len(res.attempts) == 1 and res.voxel_size == res.plan.voxel_size
    np.testing.assert_allclose(res.plan.curvature, 1.0 / 0.35, rtol=1e-6)
    assert g.voxel_size == pytest.approx(res.plan.voxel_size, rel=1e-12)
    # Measured independently (other samples): the CD2 mean meets the target, and the
    # coarsest size the model allows is not wastefully fine.
    measured = _cd2_mean(g, scene)
    assert 0.5 * 0.05 < measured <= 0.05
    m = g.metadata
    assert m["normal_error_target_deg"] == 0.05 and m["normal_error_statistic"] == "mean"
    assert m["normal_error_estimator"] == "cd2" and m["chosen_voxel_size"] == pytest.approx(g.voxel_size)
    assert m["normal_error_meets_target"] is True


def test_convert_for_normal_error_meets_the_target_on_a_mesh(tmp_path):
    from distmap.render.error_model import convert_for_normal_error

    v, f = icosphere(level=5, radius=1.0)
    path = tmp_path / "sphere.off"
    _write_off(path, v, f)
    # Measured against the mesh's own faces, the facets add about 1 deg here whatever
    # the voxel size (down to the facet size), which the smooth model does not
    # predict: a target above that is met, and the check says by how much.
    res = convert_for_normal_error(path, 2.0, samples=8000)
    assert res.check["meets_target"]
    assert _cd2_mean(res.grids.surface, path) <= 2.0
    assert res.grids.surface.metadata["normal_error_target_deg"] == 2.0


def test_convert_for_normal_error_refuses_a_voxel_size_and_flat_surfaces(tmp_path):
    from distmap.render.error_model import convert_for_normal_error

    scene = tmp_path / "torus.toml"
    scene.write_text(TORUS_SCENE, encoding="utf-8")
    with pytest.raises(InvalidInputError, match="chooses the voxel size; do not also give voxel_size"):
        convert_for_normal_error(scene, 0.1, voxel_size=0.01)
    flat = tmp_path / "box.toml"
    flat.write_text('[[shape]]\ntype = "box"\nsize = 1.0\n', encoding="utf-8")
    with pytest.raises(InvalidInputError, match="no curvature"):
        convert_for_normal_error(flat, 0.1)


def test_cli_convert_max_normal_error(tmp_path, capsys):
    from distmap.cli import main
    from distmap.formats import vdb

    scene = tmp_path / "torus.toml"
    scene.write_text(TORUS_SCENE, encoding="utf-8")
    out = tmp_path / "torus.vdb"
    assert main(["convert", str(scene), "-o", str(out), "--max-normal-error", "0.08"]) == 0
    text = capsys.readouterr().out
    assert "for 0.08 deg cd2 mean" in text and "measured" in text and "NOT met" not in text
    g = vdb.read(out).surface
    assert g.metadata["normal_error_target_deg"] == pytest.approx(0.08)
    assert g.metadata["normal_error_measured_deg"] <= 0.08
    assert g.voxel_size == pytest.approx(g.metadata["chosen_voxel_size"], rel=1e-6)
    assert main(["convert", str(scene), "-o", str(out), "--max-normal-error", "0.1", "--voxel-size", "0.02"]) == 2
    assert "--max-normal-error chooses the voxel size" in capsys.readouterr().err
