"""Voxel size from a normal-error target: a measured error model and its inverse.

On a smooth surface sampled as an exact distance map, the angular error of the
difference estimators grows as the square of the voxel size times the curvature:

    theta  ~=  c * (h * kappa) ** 2      (radians)

with ``h`` the voxel size and ``kappa`` the largest principal curvature. The
constants ``c`` below were measured by ``bench/bench_error_model.py`` on spheres and
(randomly rotated) tori of 4 to 24 voxels' curvature radius, 20 000 area-uniform
samples each, and rounded up; the torus, whose two curvatures differ, is the worse
case and sets them. They hold for ``h * kappa <= 0.25`` (at least 4 voxels per
curvature radius). A NumPy estimate gives ``theta_max ~= 0.3 (h kappa)^2`` for CD2;
the measured 0.27 agrees.

Sharp edges are not smooth: within a voxel or two of a crease the estimated normal
blends both sides whatever the voxel size (see the evaluator's edge bins), so the
target applies to the smooth parts and the curvature estimate ignores creases.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.progress import staged
from distmap.render.normals import Estimator
from distmap.render.truth import MeshTruth, truth_from_source

__all__ = [
    "Statistic",
    "ERROR_MODEL",
    "predict_normal_error_deg",
    "voxel_size_for_normal_error",
    "estimate_max_curvature",
    "VoxelSizePlan",
    "plan_voxel_size",
    "ErrorTargetResult",
    "convert_for_normal_error",
]

logger = logging.getLogger(__name__)


class Statistic(StrEnum):
    """Which statistic of the angular error a target bounds."""

    MEAN = "mean"
    P99 = "p99"
    MAX = "max"


#: ``c`` of ``theta = c (h kappa)^2`` radians, per estimator and statistic
#: (bench/bench_error_model.py; sphere and torus, rounded up).
ERROR_MODEL: dict[Estimator, dict[Statistic, float]] = {
    Estimator.CD2: {Statistic.MEAN: 0.105, Statistic.P99: 0.235, Statistic.MAX: 0.28},
    Estimator.CD4: {Statistic.MEAN: 0.045, Statistic.P99: 0.12, Statistic.MAX: 0.175},
    Estimator.BSPLINE: {Statistic.MEAN: 0.047, Statistic.P99: 0.098, Statistic.MAX: 0.105},
}
#: The model's range of validity, ``h * kappa``.
MAX_H_KAPPA = 0.25


def _coefficient(estimator, statistic) -> float:
    est = coerce_choice(Estimator, estimator, "estimator")
    if est not in ERROR_MODEL:
        valid = ", ".join(e.value for e in ERROR_MODEL)
        raise InvalidInputError(f"the error model covers estimators {valid}, got {est.value!r}")
    return ERROR_MODEL[est][coerce_choice(Statistic, statistic, "statistic")]


def _positive(value, name) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}")
    return v


def predict_normal_error_deg(voxel_size: float, curvature: float, *, estimator: Estimator | str = "cd2",
                             statistic: Statistic | str = "max") -> float:
    """Predicted angular normal error in degrees on a smooth surface.

    Parameters
    ----------
    voxel_size : float
        World units.
    curvature : float
        Largest principal curvature, 1 / world units (0 for flat surfaces).
    estimator : {"cd2", "cd4", "bspline"}
    statistic : {"mean", "p99", "max"}
    """
    h = _positive(voxel_size, "voxel_size")
    k = float(curvature)
    if not (math.isfinite(k) and k >= 0):
        raise InvalidInputError(f"curvature must be a non-negative number, got {curvature!r}")
    return math.degrees(_coefficient(estimator, statistic) * (h * k) ** 2)


def voxel_size_for_normal_error(max_normal_error_deg: float, curvature: float, *,
                                estimator: Estimator | str = "cd2", statistic: Statistic | str = "max") -> float:
    """The coarsest voxel size whose predicted error meets the target.

    ``h = sqrt(theta / c) / kappa``, capped at ``MAX_H_KAPPA / kappa`` where the model
    stops holding. Returns ``inf`` for a flat surface (no curvature limit).
    """
    theta = math.radians(_positive(max_normal_error_deg, "max_normal_error_deg"))
    k = float(curvature)
    if not (math.isfinite(k) and k >= 0):
        raise InvalidInputError(f"curvature must be a non-negative number, got {curvature!r}")
    if k == 0:
        return math.inf
    c = _coefficient(estimator, statistic)
    return min(math.sqrt(theta / c), MAX_H_KAPPA) / k


def estimate_max_curvature(truth, *, samples: int = 4000, percentile: float = 99.0, seed: int = 0,
                           spacing: float | None = None, bounds=None) -> float:
    """Largest principal curvature of a truth's smooth parts (1 / world units).

    Analytic truths know it; meshes use :meth:`MeshTruth.estimate_max_curvature`;
    other truths are probed: at sampled surface points the shape operator is
    estimated from normals a small step away along two tangents, and the given
    percentile of the larger principal curvature is returned (creases, where normals
    jump, fall in the discarded tail).
    """
    tr = truth_from_source(truth)
    if tr.max_curvature is not None:
        return float(tr.max_curvature)
    if isinstance(tr, MeshTruth):
        return tr.estimate_max_curvature(percentile=percentile)
    rng = np.random.default_rng(seed)
    p, n = tr.sample_surface(int(samples), rng, spacing=spacing, bounds=bounds)
    b = tr.bounds() or bounds
    size = float(np.linalg.norm(np.asarray(b[1]) - np.asarray(b[0]))) if b is not None else 1.0
    eps = 1e-4 * size
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    dn1 = (tr.normals_near(p + eps * t1) - tr.normals_near(p - eps * t1)) / (2 * eps)
    dn2 = (tr.normals_near(p + eps * t2) - tr.normals_near(p - eps * t2)) / (2 * eps)
    s = np.stack([np.stack([(dn1 * t1).sum(1), (dn1 * t2).sum(1)], 1),
                  np.stack([(dn2 * t1).sum(1), (dn2 * t2).sum(1)], 1)], 1)
    s = 0.5 * (s + np.transpose(s, (0, 2, 1)))
    kmax = np.abs(np.linalg.eigvalsh(s)).max(1)
    kmax = kmax[np.isfinite(kmax)]
    return float(np.percentile(kmax, percentile)) if kmax.size else 0.0


@dataclass(frozen=True)
class VoxelSizePlan:
    """A voxel size chosen for a normal-error target, and what the model predicts.

    Attributes
    ----------
    voxel_size : float
        World units (``inf`` when the surface is flat).
    curvature : float
        Largest principal curvature used, 1 / world units.
    target_deg, predicted_deg : float
        The target and the model's prediction at ``voxel_size``.
    estimator, statistic : str
    coefficient : float
        ``c`` of the model ``theta = c (h kappa)^2``.
    """

    voxel_size: float
    curvature: float
    target_deg: float
    predicted_deg: float
    estimator: str
    statistic: str
    coefficient: float

    def to_dict(self) -> dict:
        return {
            "voxel_size": self.voxel_size if math.isfinite(self.voxel_size) else None,
            "curvature": self.curvature, "target_deg": self.target_deg, "predicted_deg": self.predicted_deg,
            "estimator": self.estimator, "statistic": self.statistic, "coefficient": self.coefficient,
            "model": "theta = c (h kappa)^2 radians, smooth parts only",
        }

    def check(self, grid, truth, *, samples: int = 20000, seed: int = 0) -> dict:
        """Evaluate a grid converted at this voxel size: predicted against measured.

        Returns ``{"predicted_deg", "measured_deg", "target_deg", "meets_target",
        "measured_smooth_deg"}``; the last one leaves out samples within 2 voxels of a
        sharp edge, which the model does not cover.
        """
        from distmap.render.evaluate import evaluate

        res = evaluate(grid, truth, estimators=(self.estimator,), samples=samples, seed=seed)
        e = res.normal_errors[self.estimator]
        stat = Statistic(self.statistic)

        def value(v):
            v = v[np.isfinite(v)]
            if not v.size:
                return None
            return float({Statistic.MEAN: np.mean, Statistic.P99: lambda x: np.percentile(x, 99),
                          Statistic.MAX: np.max}[stat](v))

        measured = value(e)
        smooth = measured
        if res.edge_distance_voxels is not None:
            smooth = value(e[~(res.edge_distance_voxels < 2.0)])
        return {"predicted_deg": self.predicted_deg, "measured_deg": measured, "measured_smooth_deg": smooth,
                "target_deg": self.target_deg,
                "meets_target": smooth is not None and smooth <= self.target_deg}


def plan_voxel_size(source, max_normal_error_deg: float, *, estimator: Estimator | str = "cd2",
                    statistic: Statistic | str = "max", curvature: float | None = None,
                    bounds=None) -> VoxelSizePlan:
    """Choose the coarsest voxel size whose predicted normal error meets a target.

    Parameters
    ----------
    source : Truth or source, optional when ``curvature`` is given
        The surface (anything :func:`~distmap.render.truth.truth_from_source` takes).
    max_normal_error_deg : float
        Target angular error, degrees.
    estimator : {"cd2", "cd4", "bspline"}
        The estimator the error is measured with.
    statistic : {"mean", "p99", "max"}
        The statistic the target bounds.
    curvature : float, optional
        Largest principal curvature, instead of estimating it from ``source``.

    Returns
    -------
    VoxelSizePlan
    """
    est = coerce_choice(Estimator, estimator, "estimator")
    stat = coerce_choice(Statistic, statistic, "statistic")
    c = _coefficient(est, stat)
    target = _positive(max_normal_error_deg, "max_normal_error_deg")
    if curvature is None:
        if source is None:
            raise InvalidInputError("plan_voxel_size needs a source or a curvature")
        curvature = estimate_max_curvature(source, bounds=bounds)
    k = float(curvature)
    h = voxel_size_for_normal_error(target, k, estimator=est, statistic=stat)
    pred = predict_normal_error_deg(h, k, estimator=est, statistic=stat) if math.isfinite(h) else 0.0
    logger.info("voxel size %.6g for %.4g deg (%s %s), curvature %.6g", h, target, est.value, stat.value, k)
    return VoxelSizePlan(h, k, target, pred, est.value, stat.value, c)


@dataclass(frozen=True, eq=False)
class ErrorTargetResult:
    """A conversion whose voxel size was chosen for a normal-error target.

    Attributes
    ----------
    grids : GridSet
        The converted grids; the surface grid's metadata records the target
        (``normal_error_target_deg``, ``normal_error_estimator``,
        ``normal_error_statistic``), the model's voxel size and the one used
        (``planned_voxel_size``, ``chosen_voxel_size``), the curvature used, the
        predicted error and, when checked, the measured one.
    plan : VoxelSizePlan
        The model's choice (before any refinement).
    voxel_size : float
        The voxel size of ``grids``.
    check : dict or None
        :meth:`VoxelSizePlan.check` of ``grids`` against the source.
    attempts : list of dict
        ``{"voxel_size", "measured_deg", "measured_smooth_deg", "meets_target"}`` per
        conversion, in order.
    """

    grids: object
    plan: VoxelSizePlan
    voxel_size: float
    check: dict | None
    attempts: list


@staged("normal-error target: voxel size, conversion, check")
def convert_for_normal_error(path, max_normal_error_deg: float, *, estimator: Estimator | str = "cd2",
                             statistic: Statistic | str = "mean", half_width: float | None = None,
                             check: bool = True, max_refinements: int = 3, samples: int = 20000,
                             seed: int = 0, **options) -> ErrorTargetResult:
    """Convert a source at the coarsest voxel size whose normal error meets a target.

    The surface's largest principal curvature comes from the source
    (:func:`estimate_max_curvature`), the voxel size from the error model
    (:func:`plan_voxel_size`); the source is then converted at that size
    (:func:`distmap.converters.dispatch.convert_path`) and, with ``check``, the result
    is evaluated against the source. The model covers smooth surfaces only: measured
    against a mesh's own faces, the facets add an error (normals blend across each
    facet edge within about a voxel of it) that does not fall until the voxel is
    smaller than the facets (about 1 deg on an 8192-face sphere). So where the
    measured error misses the target, the voxel size is scaled by
    ``min(0.85, target / measured)`` and the source converted again, at most
    ``max_refinements`` times; a miss that remains is reported, not raised.

    Parameters
    ----------
    path : str or PathLike
        Any source ``convert_path`` takes that also has a ground truth
        (:func:`~distmap.render.truth.truth_from_source`): a scene file, a mesh, a
        CAD part.
    max_normal_error_deg : float
        Target angular normal error, degrees.
    estimator : {"cd2", "cd4", "bspline"}
        Estimator the target is for.
    statistic : {"mean", "p99", "max"}
        Statistic of the error the target bounds, on samples farther than 2 voxels
        from sharp edges (default the mean: near creases the largest errors do not
        fall with the voxel size).
    half_width : float, optional
        Band half-width in voxels (the converter's default when None).
    check : bool
        Evaluate the converted surface (``samples`` points, ``seed``) and refine; each
        check costs about as much as a conversion for meshes.
    max_refinements : int
        Most extra conversions when a check misses the target (0: trust the model).
    **options
        Passed to ``convert_path``; ``voxel_size`` and ``resolution`` are refused,
        since the target chooses the voxel size.

    Returns
    -------
    ErrorTargetResult

    Raises
    ------
    InvalidInputError
        For a bad target, estimator, statistic or ``max_refinements``, a
        ``voxel_size`` or ``resolution`` given with the target, or a flat surface
        (the model sets no limit).
    """
    from distmap.converters.dispatch import convert_path
    from distmap.formats.grid import GridSet

    given = sorted(k for k in ("voxel_size", "resolution") if options.get(k) is not None)
    if given:
        raise InvalidInputError(f"max_normal_error_deg chooses the voxel size; do not also give {', '.join(given)}")
    options.pop("voxel_size", None)
    options.pop("resolution", None)
    target = _positive(max_normal_error_deg, "max_normal_error_deg")
    if isinstance(max_refinements, bool) or not isinstance(max_refinements, int) or max_refinements < 0:
        raise InvalidInputError(f"max_refinements must be a non-negative integer, got {max_refinements!r}")
    truth = truth_from_source(path, unit=options.get("unit"))  # a CAD part in the unit it is converted to
    plan = plan_voxel_size(truth, target, estimator=estimator, statistic=statistic)
    if not math.isfinite(plan.voxel_size):
        raise InvalidInputError(f"{path}: the surface has no curvature, so the normal-error model sets no voxel "
                                "size; give a voxel size instead")
    h = plan.voxel_size
    attempts = []
    while True:
        grids = convert_path(path, voxel_size=h, half_width=half_width, **options)
        result = plan.check(grids.surface, truth, samples=samples, seed=seed) if check else None
        if result is None:
            break
        attempts.append({"voxel_size": h, "measured_deg": result["measured_deg"],
                         "measured_smooth_deg": result["measured_smooth_deg"],
                         "meets_target": result["meets_target"]})
        got = result["measured_smooth_deg"]
        if result["meets_target"] or got is None or len(attempts) > max_refinements:
            break
        logger.info("voxel size %.6g gave %.4g deg for a %.4g deg target: refining", h, got, target)
        h *= min(0.85, target / got)
    meta = {
        "normal_error_target_deg": plan.target_deg, "normal_error_estimator": plan.estimator,
        "normal_error_statistic": plan.statistic, "planned_voxel_size": plan.voxel_size,
        "chosen_voxel_size": h, "planned_curvature": plan.curvature,
        "normal_error_predicted_deg": plan.predicted_deg,
    }
    if result is not None and result["measured_smooth_deg"] is not None:
        meta["normal_error_measured_deg"] = result["measured_smooth_deg"]
        meta["normal_error_meets_target"] = bool(result["meets_target"])
    surface = grids.surface
    out = [g.replace(metadata={**g.metadata, **meta}) if g is surface else g for g in grids.grids]
    return ErrorTargetResult(GridSet(out, metadata=grids.metadata), plan, h, result, attempts)
