"""Normal-accuracy evaluation of a grid against ground truth, and the Fig. 7 phantoms.

:func:`evaluate` samples points area-uniformly on the true surface and measures, for
each normal estimator, the angle between the estimated and the true normal; it also
measures the zero-set position error (``|phi|`` at true surface points, in voxels),
the eikonal residual ``| |grad phi| - 1 |`` over the band, sign errors against the
truth's inside test, the error binned by distance to sharp edges, and (for meshes
that tessellate a known shape) the faceting error apart from the voxel error.

:func:`evaluate_phantom` builds the patent's Fig. 7 comparison in 3-D: a sphere (or a
torus or rotated box) sampled as an exact distance map, a binary field, a Gaussian
pre-filtered binary field (Wang and Kaufman 1993) or a smooth density, and evaluates
it the same way.

Angles are computed as ``atan2(|a x b|, a . b)``, which keeps its precision for the
thousandths of a degree that distance maps reach (``arccos`` of a dot product does
not).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import Transform
from distmap.progress import staged
from distmap.progress import step as _progress_step
from distmap.render.camera import Camera
from distmap.render.normals import Estimator, _check_sigma, estimate_gradient
from distmap.render.raycast import default_camera, trace_surface
from distmap.render.truth import BoxTruth, SphereTruth, TorusTruth, Truth, random_rotation, truth_from_source

__all__ = [
    "Field",
    "Phantom",
    "EvaluationResult",
    "angle_deg",
    "error_stats",
    "evaluate",
    "make_phantom",
    "evaluate_phantom",
    "error_view",
    "EDGE_BINS_VOXELS",
    "THICKNESS_BINS_VOXELS",
    "local_thickness",
    "LevelSetTruth",
    "LevelPick",
    "evaluate_levels",
    "pick_level",
]

logger = logging.getLogger(__name__)

#: Bin edges (voxels) of the distance to the nearest sharp edge.
EDGE_BINS_VOXELS = (0.0, 1.0, 2.0, 4.0, 8.0, np.inf)
#: Bin edges (voxels) of the local thickness: features below a voxel, walls thinner
#: than two voxels (their two bands overlap: the zero set and the normals of one side
#: see the other), thinner than four, and the rest.
THICKNESS_BINS_VOXELS = (0.0, 1.0, 2.0, 4.0, np.inf)
#: Thickness is traced this far (voxels); beyond it a sample counts as thick (inf).
_THICKNESS_REACH_VOXELS = 4.0
_STAT_KEYS = ("mean", "rms", "median", "p95", "p99", "max")


class Field(StrEnum):
    """What a phantom's voxels hold (Fig. 7 of the patent, in 3-D)."""

    DISTANCE = "distance"  #: exact signed distance, a narrow-band level set (Fig. 7(d))
    BINARY = "binary"  #: 1 inside, 0 outside at voxel centres (Fig. 7(c))
    #: the binary field pre-filtered with a Gaussian of ``sigma`` voxels (Wang and Kaufman,
    #: "Volume sampled voxelization of geometric primitives", IEEE Visualization 1993)
    GAUSSIAN = "gaussian"
    #: a band-limited density, ``erfc(d / (sqrt 2 sigma h)) / 2``: the Gaussian-filtered
    #: indicator of the tangent half-space, what ideal volume sampling gives
    DENSITY = "density"


class Phantom(StrEnum):
    """Analytic phantom shapes."""

    SPHERE = "sphere"  #: radius ``radius_voxels``
    TORUS = "torus"  #: tube radius ``radius_voxels``, ring radius 2.5 times that, random axis
    BOX = "box"  #: half-edge ``radius_voxels``, randomly rotated (sharp edges)


def angle_deg(a, b) -> np.ndarray:
    """Angle in degrees between rows of (M, 3) vectors; NaN where either is NaN or zero."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = np.linalg.norm(np.cross(a, b), axis=-1)
    d = (a * b).sum(-1)
    with np.errstate(invalid="ignore"):
        out = np.degrees(np.arctan2(c, d))
    bad = ~(np.linalg.norm(a, axis=-1) > 0) | ~(np.linalg.norm(b, axis=-1) > 0)
    return np.where(bad, np.nan, out)


def error_stats(values) -> dict:
    """``{mean, rms, median, p95, p99, max, count}`` of the finite values (NaNs are
    counted in ``invalid``); all None when there is none."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    ok = np.isfinite(v)
    f = v[ok]
    out = {"count": int(f.size), "invalid": int((~ok).sum())}
    if not f.size:
        out.update({k: None for k in _STAT_KEYS})
        return out
    out.update({
        "mean": float(f.mean()),
        "rms": float(np.sqrt((f * f).mean())),
        "median": float(np.median(f)),
        "p95": float(np.percentile(f, 95)),
        "p99": float(np.percentile(f, 99)),
        "max": float(f.max()),
    })
    return out


def _ratio(a, b):
    return None if a is None or b is None or not b > 0 else float(a / b)


def _binned(values, dist_vox, edges=EDGE_BINS_VOXELS) -> list[dict]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        # The open last bin holds the infinite distances too (no edge, or thicker than
        # the traced reach).
        sel = (dist_vox >= lo) & ((dist_vox < hi) | (np.isinf(hi) & (dist_vox == np.inf)))
        s = error_stats(values[sel])
        out.append({"lo_voxels": lo, "hi_voxels": None if np.isinf(hi) else hi, "count": s["count"],
                    "mean": s["mean"], "p95": s["p95"], "max": s["max"]})
    return out


@dataclass(frozen=True, eq=False)
class EvaluationResult:
    """What :func:`evaluate` measured; arrays for plots, :meth:`to_dict` for JSON.

    Attributes
    ----------
    grid_info : dict
        Name, class, voxel size and band of the evaluated grid.
    truth_info : dict
        :meth:`Truth.describe` of the ground truth.
    points : (N, 3) float64
        Surface sample points, world units.
    true_normals : (N, 3) float64
    normal_errors : dict of str to (N,) float64
        Angular error in degrees per estimator (NaN where the estimate vanished).
    position_error_voxels : (N,) float64
    edge_distance_voxels : (N,) float64 or None
        Distance of each sample to the nearest sharp edge.
    eikonal : (K,) float64 or None
        ``| |grad phi| - 1 |`` at band voxels (level sets).
    sign : dict or None
        ``{checked, errors, fraction, tolerance_voxels}``.
    faceting_error_deg : (N,) float64 or None
        Mesh normal against the reference shape's normal.
    reference_errors : dict of str to (N,) float64 or None
        Estimated normal against the reference shape's normal.
    params : dict
        Estimators, samples, seed, sigma, edge angle.
    thickness_voxels : (N,) float64 or None
        Local thickness at each sample (:func:`local_thickness`), voxels; ``inf``
        beyond the traced reach (4 voxels); None where the truth has no distance.
    """

    grid_info: dict
    truth_info: dict
    points: np.ndarray = field(repr=False)
    true_normals: np.ndarray = field(repr=False)
    normal_errors: dict = field(repr=False)
    position_error_voxels: np.ndarray = field(repr=False)
    edge_distance_voxels: np.ndarray | None = field(repr=False, default=None)
    eikonal: np.ndarray | None = field(repr=False, default=None)
    sign: dict | None = None
    faceting_error_deg: np.ndarray | None = field(repr=False, default=None)
    reference_errors: dict | None = field(repr=False, default=None)
    params: dict = field(default_factory=dict)
    thickness_voxels: np.ndarray | None = field(repr=False, default=None)

    @property
    def samples(self) -> int:
        return int(len(self.points))

    @cached_property
    def normal_error_stats(self) -> dict:
        """``{estimator: stats}`` in degrees."""
        return {k: error_stats(v) for k, v in self.normal_errors.items()}

    def to_dict(self) -> dict:
        """JSON-friendly summary.

        Keys: ``normal_error_deg`` (estimator to ``{mean, rms, median, p95, p99, max,
        count, invalid}``), ``position_error_voxels`` (same statistics), ``samples``,
        ``eikonal_residual``, ``sign_errors``, ``edge_bins`` (per estimator, error by
        distance to sharp edges, or None), ``faceting_error_deg`` and
        ``normal_error_vs_reference_deg`` (or None), ``grid``, ``truth``, ``params``.
        """
        edge = None
        if self.edge_distance_voxels is not None and np.isfinite(self.edge_distance_voxels).any():
            edge = {k: _binned(v, self.edge_distance_voxels) for k, v in self.normal_errors.items()}
        return {
            "normal_error_deg": self.normal_error_stats,
            "position_error_voxels": error_stats(self.position_error_voxels),
            "samples": self.samples,
            "eikonal_residual": None if self.eikonal is None else error_stats(self.eikonal),
            "sign_errors": self.sign,
            "edge_bins": edge,
            "faceting_error_deg": None if self.faceting_error_deg is None else error_stats(self.faceting_error_deg),
            "normal_error_vs_reference_deg": None if self.reference_errors is None else
            {k: error_stats(v) for k, v in self.reference_errors.items()},
            "stability": self.stability(),
            "grid": self.grid_info,
            "truth": self.truth_info,
            "params": self.params,
        }

    def stability(self) -> dict:
        """Where the error is large, instead of a mean over the whole surface.

        Returns
        -------
        dict
            ``thickness_bins``: per estimator, the error by local thickness
            (:data:`THICKNESS_BINS_VOXELS`), or None without thickness;
            ``position_by_thickness``: ``|phi|`` at the true surface (voxels) in the
            same bins; ``regions``: one entry per fragile region that holds samples,
            ``{region, count, fraction, mean_deg, p95_deg, max_deg, rest_mean_deg,
            ratio, position_mean_voxels, position_max_voxels,
            rest_position_mean_voxels, position_ratio}`` for the first estimator, a
            ratio being the region's mean over the rest's (regions: ``sharp edge < 1
            voxel``, ``sharp edge 1-2 voxels``, ``wall < 2 voxels``, ``feature < 1
            voxel``); ``present``: the regions holding at least 1% of the samples;
            ``flagged``: those of them whose mean normal or position error is at
            least twice the rest's.
        """
        est0 = next(iter(self.normal_errors))
        e0 = self.normal_errors[est0]
        th = self.thickness_voxels
        masks = {}
        if self.edge_distance_voxels is not None:
            ed = self.edge_distance_voxels
            masks["sharp edge < 1 voxel"] = ed < 1.0
            masks["sharp edge 1-2 voxels"] = (ed >= 1.0) & (ed < 2.0)
        if th is not None:
            masks["wall < 2 voxels"] = th < 2.0
            masks["feature < 1 voxel"] = th < 1.0
        regions = []
        present = []
        flagged = []
        n = max(len(e0), 1)
        for name, m in masks.items():
            if not m.any():
                continue
            inside = error_stats(e0[m])
            rest = error_stats(e0[~m])
            pin = error_stats(self.position_error_voxels[m])
            prest = error_stats(self.position_error_voxels[~m])
            frac = float(m.sum() / n)
            row = {"region": name, "count": int(m.sum()), "fraction": frac, "mean_deg": inside["mean"],
                   "p95_deg": inside["p95"], "max_deg": inside["max"], "rest_mean_deg": rest["mean"],
                   "ratio": _ratio(inside["mean"], rest["mean"]),
                   "position_mean_voxels": pin["mean"], "position_max_voxels": pin["max"],
                   "rest_position_mean_voxels": prest["mean"],
                   "position_ratio": _ratio(pin["mean"], prest["mean"])}
            regions.append(row)
            if frac >= 0.01:
                present.append(name)
                # A region that is the whole surface (no rest) has nothing to compare with.
                if any(r is not None and r >= 2.0 for r in (row["ratio"], row["position_ratio"])):
                    flagged.append(name)
        return {
            "estimator": est0,
            "thickness_bins": None if th is None else
            {k: _binned(v, th, THICKNESS_BINS_VOXELS) for k, v in self.normal_errors.items()},
            "position_by_thickness": None if th is None else
            _binned(self.position_error_voxels, th, THICKNESS_BINS_VOXELS),
            "regions": regions,
            "present": present,
            "flagged": flagged,
        }

    def worst(self, estimator: str = "cd2", n: int = 10) -> list[dict]:
        """The ``n`` samples with the largest error for one estimator."""
        e = self.normal_errors[str(coerce_choice(Estimator, estimator, "estimator"))]
        order = np.argsort(np.where(np.isfinite(e), e, np.inf))[::-1][:n]
        rows = []
        for i in order:
            rows.append({
                "error_deg": None if not np.isfinite(e[i]) else float(e[i]),
                "point": self.points[i].tolist(),
                "edge_distance_voxels": None if self.edge_distance_voxels is None
                else float(self.edge_distance_voxels[i]),
                "position_error_voxels": float(self.position_error_voxels[i]),
            })
        return rows


def _pick_grid(grid) -> Grid:
    if isinstance(grid, Grid):
        return grid
    if isinstance(grid, GridSet):
        try:
            return grid.surface
        except KeyError:
            if len(grid) == 1:
                return grid.grids[0]
            raise InvalidInputError(f"no level set to evaluate in the set; have {list(grid)}") from None
    raise InvalidInputError(f"grid must be a Grid or GridSet, got {type(grid).__name__}")


def _eikonal(grid: Grid, rng, limit: int) -> np.ndarray | None:
    if grid.grid_class is not GridClass.LEVEL_SET or not grid.leaf_count:
        return None
    ijk, vals = grid.active_ijk()
    h = grid.voxel_size
    # Keep voxels whose CD2 stencil stays inside the band (values not clamped).
    keep = np.abs(vals) < grid.background - 1.5 * h
    ijk = ijk[keep]
    if not len(ijk):
        return None
    if len(ijk) > limit:
        ijk = ijk[rng.choice(len(ijk), limit, replace=False)]
    xyz = grid.transform.index_to_world(ijk.astype(np.float64))
    g = estimate_gradient(grid, xyz, estimator=Estimator.CD2)
    return np.abs(np.linalg.norm(g, axis=1) - 1.0)


#: Budget of truth-query work for the sign check (points times query cost).
_SIGN_BUDGET = 5e7


def _sign_errors(grid: Grid, truth: Truth, rng, limit: int, iso: float, tol_voxels: float) -> dict | None:
    if not grid.leaf_count:
        return None
    limit = min(limit, max(1000, int(_SIGN_BUDGET / max(truth.query_cost, 1.0))))
    ijk, vals = grid.active_ijk()
    if len(ijk) > limit:
        sel = rng.choice(len(ijk), limit, replace=False)
        ijk, vals = ijk[sel], vals[sel]
    xyz = grid.transform.index_to_world(ijk.astype(np.float64))
    true_d = truth.sdf(xyz)
    if true_d is None:
        return None
    h = grid.voxel_size
    far = np.abs(true_d) > tol_voxels * h
    if grid.grid_class is GridClass.LEVEL_SET:
        grid_inside = vals < iso
    else:
        grid_inside = vals > iso
    wrong = far & (grid_inside != (true_d < 0))
    n = int(far.sum())
    return {"checked": n, "errors": int(wrong.sum()), "fraction": float(wrong.sum() / n) if n else 0.0,
            "tolerance_voxels": tol_voxels}


#: Budget of truth-query work for thickness tracing (points times steps times cost).
_THICKNESS_BUDGET = 2e8


def local_thickness(truth, points, normals, *, voxel_size: float, reach_voxels: float = _THICKNESS_REACH_VOXELS,
                    max_steps: int = 96) -> np.ndarray | None:
    """Thickness of the solid behind each surface point, in voxels.

    From each point the ray along the inward normal is sphere-traced through the
    truth's signed distance (inside, ``|sdf|`` is a safe step: Hart, "Sphere
    tracing", The Visual Computer 12, 1996) to where it leaves the solid: a wall's
    thickness on its faces, a wire's or a small part's diameter, the far side of a
    convex part. Unlike the inscribed-ball radius it does not shrink at convex edges,
    which the edge distance covers.

    Parameters
    ----------
    truth : Truth
    points, normals : (N, 3) float64
        Surface points and their unit outward normals.
    voxel_size : float
        The unit of the result, world units.
    reach_voxels : float
        Rays are traced this far; samples thicker than it get ``inf``.
    max_steps : int
        Steps per ray; a ray that runs out (an inexact distance bound) gets ``inf``.

    Returns
    -------
    (N,) float64 or None
        Voxels; None when the truth has no signed distance, or when its queries are
        so costly (a large mesh) that tracing every sample would exceed a fixed
        budget; then the samples past the budget get NaN.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    h = float(voxel_size)
    if not len(p) or truth.sdf(p[:1]) is None:
        return None
    limit = int(_THICKNESS_BUDGET / max_steps / max(truth.query_cost, 1.0))
    out = np.full(len(p), np.nan)
    m = min(len(p), max(limit, 0))
    if m == 0:
        return None
    p, n = p[:m], n[:m]
    reach = reach_voxels * h
    tol = 1e-3 * h
    # Start just inside; a wall thinner than the start is found by the first sample.
    t = np.full(m, 0.02 * h)
    thick = np.full(m, np.inf)
    live = np.ones(m, bool)
    prev = np.zeros(m)
    for _ in range(max_steps):
        idx = np.flatnonzero(live)
        if not idx.size:
            break
        d = truth.sdf(p[idx] - t[idx, None] * n[idx])
        out_now = d >= -tol
        # Left the solid: bisect between the last inside point and here.
        done = idx[out_now]
        if done.size:
            lo = prev[done].copy()
            hi = t[done].copy()
            for _ in range(12):
                mid = 0.5 * (lo + hi)
                dm = truth.sdf(p[done] - mid[:, None] * n[done])
                ins = dm < 0
                lo = np.where(ins, mid, lo)
                hi = np.where(ins, hi, mid)
            thick[done] = 0.5 * (lo + hi)
            live[done] = False
        go = idx[~out_now]
        prev[go] = t[go]
        # At least 0.05 voxels a step: a ray that runs along a face just beside it
        # (from a point at a rim) would otherwise crawl. A gap thinner than that
        # between two parts can be stepped over.
        t[go] = t[go] + np.maximum(-d[~out_now], 0.05 * h)
        beyond = go[t[go] > reach]
        live[beyond] = False
    out[:m] = thick / h
    return out


@staged("evaluate: normal and position error", total=7)  # the steps marked below
def evaluate(grid, truth, *, estimators=("cd2", "cd4", "bspline"), samples: int = 20000, seed: int = 0,
             sigma: float = 1.0, isovalue: float | None = None, edge_angle_deg: float = 30.0,
             eikonal_samples: int = 100_000, sign_samples: int = 20_000,
             sign_tolerance_voxels: float = 0.5) -> EvaluationResult:
    """Measure a grid's normal and position accuracy against ground truth.

    Parameters
    ----------
    grid : Grid or GridSet
        A level set (negative inside) or a density (high inside); from a set, the
        ``surface`` level set.
    truth : Truth or source
        Anything :func:`distmap.render.truth.truth_from_source` accepts.
    estimators : sequence of Estimator or str
        Normal estimators to compare (``cd2``, ``cd4``, ``bspline``, ``sobel``,
        ``gaussian``).
    samples : int
        Surface points (area-uniform). Cost is linear in it.
    seed : int
        Seed of every random choice.
    sigma : float
        Width of the ``gaussian`` estimator, voxels.
    isovalue : float, optional
        The surface level: 0 for level sets, 0.5 for densities by default.
    edge_angle_deg : float
        Dihedral angle above which an edge is sharp.
    eikonal_samples, sign_samples : int
        Band voxels checked for the eikonal residual and for sign errors (fewer for
        sign errors when each truth query is costly, as a mesh's winding number is).
    sign_tolerance_voxels : float
        Sign errors are counted only where the true distance exceeds this.

    Returns
    -------
    EvaluationResult

    Raises
    ------
    InvalidInputError
        For invalid arguments.
    """
    g = _pick_grid(grid)
    tr = truth_from_source(truth)
    ests = [coerce_choice(Estimator, e, "estimator") for e in (estimators if not isinstance(estimators, str) else [estimators])]
    if not ests:
        raise InvalidInputError("estimators must name at least one estimator")
    ests = list(dict.fromkeys(ests))
    samples = int(samples)
    if samples < 1:
        raise InvalidInputError(f"samples must be >= 1, got {samples}")
    sigma = _check_sigma(sigma)
    level_set = g.grid_class is GridClass.LEVEL_SET
    iso = float(isovalue) if isovalue is not None else (0.0 if level_set else 0.5)
    outward = 1.0 if level_set else -1.0
    rng = np.random.default_rng(seed)
    h = g.voxel_size

    points, true_n = tr.sample_surface(samples, rng, spacing=h, bounds=g.bbox_world)
    _progress_step(f"{samples} surface samples")
    errors = {}
    est_normals = {}
    for e in ests:
        gr = estimate_gradient(g, points, estimator=e, sigma=sigma) * outward
        est_normals[str(e)] = gr
        errors[str(e)] = angle_deg(gr, true_n)
    _progress_step("normals " + ", ".join(str(e) for e in ests))

    phi = g.sample_trilinear(points)
    if level_set:
        pos = np.abs(phi - iso) / h
    else:
        gr = est_normals.get("cd2")
        if gr is None:
            gr = estimate_gradient(g, points, estimator=Estimator.CD2)
        with np.errstate(invalid="ignore", divide="ignore"):
            pos = np.abs(phi - iso) / np.linalg.norm(gr, axis=1) / h
    _progress_step("positions")

    edge = tr.edge_distance(points, angle_deg=edge_angle_deg)
    _progress_step("sharp-edge distances")
    edge_vox = None if edge is None else np.asarray(edge, dtype=np.float64) / h

    facet = None
    ref_err = None
    if tr.reference is not None:
        ref_n = tr.reference.normals_near(points)
        facet = angle_deg(true_n, ref_n)
        ref_err = {k: angle_deg(v, ref_n) for k, v in est_normals.items()}

    eik = _eikonal(g, rng, int(eikonal_samples)) if level_set else None
    _progress_step("eikonal residual")
    sign = _sign_errors(g, tr, rng, int(sign_samples), iso, float(sign_tolerance_voxels))
    _progress_step("sign errors")
    thick = local_thickness(tr, points, true_n, voxel_size=h)
    _progress_step("local thickness")

    info = {"name": g.name, "class": g.grid_class.value, "voxel_size": h, "background": g.background,
            "half_width": g.half_width if level_set else None, "active_voxels": g.active_voxels}
    params = {"estimators": [str(e) for e in ests], "samples": samples, "seed": int(seed), "sigma": sigma,
              "isovalue": iso, "edge_angle_deg": float(edge_angle_deg)}
    return EvaluationResult(info, tr.describe(), points, true_n, errors, pos, edge_vox, eik, sign, facet,
                            ref_err, params, thick)


# -- phantoms ---------------------------------------------------------------------------
def make_phantom(kind: Phantom | str = Phantom.SPHERE, *, radius_voxels: float = 16.0,
                 field: Field | str = Field.DISTANCE, voxel_size: float = 1.0, half_width: float = 3.0,
                 sigma: float = 1.0, seed: int = 0, center=None) -> tuple[Grid, Truth]:
    """A phantom grid and its analytic truth.

    The shape's centre is placed at a random sub-voxel offset (seeded) so results do
    not depend on alignment with the lattice; the box and torus get a random rotation.

    Parameters
    ----------
    kind : Phantom or str
        ``sphere``, ``torus`` or ``box``.
    radius_voxels : float
        Sphere radius, torus tube radius or box half-edge, in voxels (>= 1).
    field : Field or str
        ``distance`` (a level set of half-width ``half_width``), ``binary``,
        ``gaussian`` (binary filtered with ``sigma`` voxels) or ``density``.
    voxel_size : float
        World size of a voxel.
    sigma : float
        Filter width in voxels for ``gaussian`` and ``density``.
    center : (3,) float, optional
        World centre; default a random offset in the first voxel.

    Returns
    -------
    (Grid, Truth)
    """
    kind = coerce_choice(Phantom, kind, "kind")
    fld = coerce_choice(Field, field, "field")
    r = float(radius_voxels)
    if not (np.isfinite(r) and 1.0 <= r <= 512.0):
        raise InvalidInputError(f"radius_voxels must be in [1, 512], got {radius_voxels!r}")
    h = float(voxel_size)
    if not (np.isfinite(h) and h > 0):
        raise InvalidInputError(f"voxel_size must be positive, got {voxel_size!r}")
    hw = float(half_width)
    if not (np.isfinite(hw) and 1.0 <= hw <= 32.0):
        raise InvalidInputError(f"half_width must be in [1, 32] voxels, got {half_width!r}")
    sigma = _check_sigma(sigma)
    rng = np.random.default_rng(seed)
    c = rng.uniform(0.0, 1.0, 3) * h if center is None else np.asarray(center, dtype=np.float64).reshape(3)
    R = r * h
    if kind is Phantom.SPHERE:
        truth: Truth = SphereTruth(c, R)
    elif kind is Phantom.TORUS:
        truth = TorusTruth(c, 2.5 * R, R, rotation=random_rotation(rng))
    else:
        truth = BoxTruth(c, R, rotation=random_rotation(rng))
    lo, hi = truth.bounds()
    pad = (hw + 4.0 * sigma + 4.0) * h
    ijk_lo = np.floor((lo - pad) / h).astype(np.int64)
    ijk_hi = np.ceil((hi + pad) / h).astype(np.int64)
    shape = tuple(int(s) for s in ijk_hi - ijk_lo + 1)
    if int(np.prod(shape)) > 64_000_000:
        raise InvalidInputError(f"phantom of {shape} voxels is too large; lower radius_voxels")
    transform = Transform.uniform(h)
    axes = [(ijk_lo[d] + np.arange(shape[d])) * h for d in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    d = truth.sdf(np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)).reshape(shape)
    if fld is Field.DISTANCE:
        grid = Grid.from_dense(d.astype(np.float32), transform=transform, background=hw * h, ijk_min=ijk_lo,
                               name="surface")
    else:
        if fld is Field.BINARY:
            v = (d < 0).astype(np.float32)
        elif fld is Field.GAUSSIAN:
            from scipy.ndimage import gaussian_filter

            v = gaussian_filter((d < 0).astype(np.float64), sigma, mode="constant").astype(np.float32)
        else:
            from scipy.special import erfc

            v = (0.5 * erfc(d / (np.sqrt(2.0) * sigma * h))).astype(np.float32)
        grid = Grid.from_dense(v, transform=transform, background=0.0, ijk_min=ijk_lo,
                               grid_class=GridClass.FOG_VOLUME, name="density")
    return grid, truth


def evaluate_phantom(kind: Phantom | str = Phantom.SPHERE, *, radius_voxels: float = 16.0,
                     field: Field | str = Field.DISTANCE, estimators=("cd2", "cd4", "bspline"),
                     samples: int = 20000, seed: int = 0, sigma: float = 1.0, half_width: float = 3.0,
                     **kwargs) -> EvaluationResult:
    """Evaluate a Fig. 7 phantom (see :func:`make_phantom` and :func:`evaluate`).

    ``sigma`` is both the phantom's filter width and the ``gaussian`` estimator's.
    Other keyword arguments go to :func:`evaluate`.
    """
    grid, truth = make_phantom(kind, radius_voxels=radius_voxels, field=field, half_width=half_width,
                               sigma=sigma, seed=seed)
    res = evaluate(grid, truth, estimators=estimators, samples=samples, seed=seed, sigma=sigma, **kwargs)
    params = dict(res.params, phantom=str(coerce_choice(Phantom, kind, "kind")), field=str(coerce_choice(Field, field, "field")),
                  radius_voxels=float(radius_voxels))
    return EvaluationResult(res.grid_info, res.truth_info, res.points, res.true_normals, res.normal_errors,
                            res.position_error_voxels, res.edge_distance_voxels, res.eikonal, res.sign,
                            res.faceting_error_deg, res.reference_errors, params, res.thickness_voxels)

# -- levels of detail -------------------------------------------------------------------
class LevelSetTruth(Truth):
    """The zero set of a level set as ground truth (the finest level of a LOD sequence).

    Surface samples are voxel centres near the zero set, jittered within their voxel and
    projected onto the trilinear zero set by Newton steps (Chopp 2001); roughly
    area-uniform (a voxel's share of the surface varies by up to sqrt(3) with the
    normal's direction). Normals are the grid's fourth-order central differences (CD4).
    """

    kind = "level_set"

    def __init__(self, grid: Grid):
        if not isinstance(grid, Grid) or grid.grid_class is not GridClass.LEVEL_SET:
            raise InvalidInputError("a level-set truth needs a level-set Grid")
        self.grid = grid

    def _project(self, p: np.ndarray, steps: int = 8) -> np.ndarray:
        g = self.grid
        for _ in range(steps):
            phi = g.sample_trilinear(p)
            gr = g.gradient(p)
            g2 = np.einsum("ij,ij->i", gr, gr)
            with np.errstate(invalid="ignore", divide="ignore"):
                p = p - np.where(g2[:, None] > 0, (phi / g2)[:, None] * gr, 0.0)
        return p

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        g = self.grid
        ijk, vals = g.active_ijk()
        near = ijk[np.abs(vals) < 0.87 * g.voxel_size]
        if not len(near):
            raise InvalidInputError(f"grid {g.name!r} has no zero set to sample")
        pick = near[rng.integers(0, len(near), int(n))].astype(np.float64)
        p = g.transform.index_to_world(pick + rng.uniform(-0.5, 0.5, pick.shape))
        p = self._project(p)
        ok = np.abs(g.sample_trilinear(p)) < 1e-3 * g.voxel_size
        p = p[ok]
        return p, self.normals_near(p)

    def normals_near(self, xyz):
        p = self._project(np.asarray(xyz, dtype=np.float64).reshape(-1, 3))
        gr = estimate_gradient(self.grid, p, estimator=Estimator.CD4)
        with np.errstate(invalid="ignore", divide="ignore"):
            return gr / np.linalg.norm(gr, axis=1, keepdims=True)

    def sdf(self, xyz):
        return self.grid.sample_trilinear(xyz)

    def bounds(self):
        return self.grid.bbox_world

    def describe(self):
        return {"kind": self.kind, "grid": self.grid.name, "voxel_size": self.grid.voxel_size}


def evaluate_levels(levels, truth=None, *, samples: int = 20000, seed: int = 0,
                    estimators=("cd2", "cd4", "bspline")) -> list[EvaluationResult]:
    """Evaluate every level of detail against one truth.

    Parameters
    ----------
    levels : sequence of Grid, or GridSet
        Levels of detail, finest first; from a set, the sequence that
        :func:`distmap.levelset.lod.levels_of_detail` finds.
    truth : Truth or source, optional
        Anything :func:`evaluate` takes; default the finest level's zero set
        (:class:`LevelSetTruth`), so the error is each level's against the finest.
    samples, seed, estimators
        As :func:`evaluate`; every level is measured at the same truth points.

    Returns
    -------
    list of EvaluationResult
        One per level, finest first.
    """
    if isinstance(levels, GridSet):
        from distmap.levelset.lod import levels_of_detail

        levels = levels_of_detail(levels)
    levels = list(levels)
    if not levels:
        raise InvalidInputError("no levels of detail to evaluate")
    tr = LevelSetTruth(levels[0]) if truth is None else truth_from_source(truth)
    return [evaluate(g, tr, samples=samples, seed=seed, estimators=estimators) for g in levels]


@dataclass(frozen=True)
class LevelPick:
    """The coarsest level of detail that meets a normal-error target.

    Attributes
    ----------
    level : int
        Index of the picked level (0 the finest).
    errors : list of float
        Each level's CD2 mean normal error, degrees, finest first.
    results : list of EvaluationResult
    """

    level: int
    errors: list
    results: list = field(repr=False)


def pick_level(levels, *, max_normal_error: float, truth=None, samples: int = 20000,
               seed: int = 0) -> LevelPick:
    """The coarsest level whose CD2 mean normal error is at most ``max_normal_error``.

    Parameters
    ----------
    levels : sequence of Grid
        Finest first.
    max_normal_error : float
        Degrees, the CD2 mean as :func:`evaluate` reports it.
    truth : Truth or source, optional
        Default the finest level (see :func:`evaluate_levels`).

    Raises
    ------
    InvalidInputError
        If the target is not positive, or no level meets it (the message gives the
        finest level's error).
    """
    target = float(max_normal_error)
    if not target > 0:
        raise InvalidInputError(f"max_normal_error must be a positive angle in degrees, got {max_normal_error!r}")
    results = evaluate_levels(levels, truth, samples=samples, seed=seed, estimators=("cd2",))
    errors = [float(r.normal_error_stats["cd2"]["mean"]) for r in results]
    ok = [k for k, e in enumerate(errors) if e <= target]
    if not ok:
        raise InvalidInputError(
            f"no level meets a normal error of {target:g} deg; the finest has {errors[0]:.4g} deg (cd2 mean)")
    return LevelPick(max(ok), errors, results)


# -- error view -------------------------------------------------------------------------
def error_view(grid, truth, *, estimator: Estimator | str = Estimator.CD2, size=(384, 384),
               camera: Camera | None = None, max_error_deg: float | None = None, cmap: str = "inferno",
               background=(0.11, 0.11, 0.13), sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray, float]:
    """An image whose pixels are coloured by the angular normal error at the surface.

    Each pixel's ray is traced to the grid's surface; the estimated normal there is
    compared with the truth's normal at the nearest true surface point.

    Parameters
    ----------
    grid : Grid or GridSet
    truth : Truth or source
    estimator : Estimator or str
    size : int or (width, height)
    camera : Camera, optional
        Default: framing the grid.
    max_error_deg : float, optional
        Error mapped to the top of the colour map; default the 99th percentile.
    cmap : str
        A matplotlib colour map name.
    background : (3,) float

    Returns
    -------
    image : (H, W, 3) float32
    errors : (H, W) float64
        Degrees; NaN where the ray misses.
    vmax : float
        The error at the top of the colour map.
    """
    from distmap._deps import optional_import

    mpl_cm = optional_import("matplotlib", extra="render")
    g = _pick_grid(grid)
    tr = truth_from_source(truth)
    cam = default_camera(g, size) if camera is None else camera
    hits = trace_surface(g, cam, size, normals=estimator, sigma=sigma)
    hit = hits.hit
    err = np.full(hit.shape, np.nan)
    if hit.any():
        p = hits.points[hit]
        err[hit] = angle_deg(hits.normals[hit], tr.normals_near(p))
    vals = err[np.isfinite(err)]
    vmax = float(max_error_deg) if max_error_deg is not None else (
        float(np.percentile(vals, 99)) if vals.size else 1.0)
    vmax = vmax if vmax > 0 else 1.0
    cm = mpl_cm.colormaps[cmap]
    img = np.empty(hit.shape + (3,))
    img[:] = np.asarray(background, dtype=np.float64)
    if vals.size:
        img[np.isfinite(err)] = cm(np.clip(err[np.isfinite(err)] / vmax, 0, 1))[:, :3]
    # Hits with no normal (a vanished gradient) get the worst colour, not the background.
    img[hit & ~np.isfinite(err)] = cm(1.0)[:3]
    return img.astype(np.float32), err, vmax
