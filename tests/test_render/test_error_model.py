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
