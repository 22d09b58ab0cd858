"""Exact ground truth on a CAD model's B-rep, for the evaluator.

:func:`cad_truth` samples points on the exact faces with exact normals, face ids and
the distance to the nearest crease; :func:`cad_distance` gives exact signed distances
at any points; :class:`CadSurface` bundles these behind the methods of the evaluator's
truths (:mod:`distmap.render.truth`). The B-rep queries are
:mod:`distmap.converters._cad_exact`'s. Re-exported by :mod:`distmap.converters.cad`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from distmap.converters._cad_model import as_cad_model, tessellate
from distmap.errors import InvalidInputError
from distmap.formats.transform import check_voxel_size

__all__ = ["CadTruth", "CadSurface", "cad_truth", "cad_distance"]


@dataclass(frozen=True, eq=False)
class CadTruth:
    """Exact surface samples of a CAD model, for the evaluator.

    Attributes
    ----------
    points : (M, 3) float64
        On the exact faces, model units.
    normals : (M, 3) float64
        Exact outward unit normals (face orientation applied; for open bodies the
        faces' own orientation).
    face_ids : (M,) int32
        Global face id (``TopExp::MapShapes`` order per body, offset by body).
    body_ids : (M,) int32
    edge_distance : (M,) float64
        Distance to the nearest crease edge (normal jump above ``crease_angle``
        degrees, or a free boundary), model units; inf when there is none.
    unit : str
    source : str
    face_types : tuple of str
        Surface type of each face (``plane``, ``cylinder``, ``bspline``...).
    creases : int
        Number of crease edges.
    solid : bool
        True when every body is a closed solid (signed distances are meaningful).
    """

    points: np.ndarray
    normals: np.ndarray
    face_ids: np.ndarray
    body_ids: np.ndarray
    edge_distance: np.ndarray
    unit: str
    source: str
    face_types: tuple[str, ...]
    creases: int
    solid: bool
    metadata: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def summary(self) -> dict:
        return {"source": self.source, "unit": self.unit, "samples": len(self), "faces": len(self.face_types),
                "creases": self.creases, "solid": self.solid}


def cad_truth(source, *, samples: int = 20000, seed: int = 0, unit: str = "mm", crease_angle: float = 1.0,
              deflection: float | None = None) -> CadTruth:
    """Points on the exact surface with exact normals: the evaluator's CAD ground truth.

    Usage for the evaluator: sample the grid's normal (or position) at
    ``truth.points`` and compare with ``truth.normals``; split the error by
    ``truth.edge_distance / voxel_size`` to see creases, by ``face_ids`` or
    ``face_types[face_ids]`` to see surface kinds. The tessellation part of a
    grid's normal error is the angle between ``truth.normals`` and the normals of
    the triangles nearest to ``truth.points`` in the grid's tessellation
    (:func:`tessellate` with the grid's ``cad_deflection_achieved``); the rest is
    the voxel part.

    Parameters
    ----------
    source : CadModel, path-like, build123d object or OCP shape
    samples : int
        Number of points (> 0).
    seed : int
        Seed of ``np.random.default_rng``; same seed, same points.
    unit : str
        Unit of in-memory shapes.
    crease_angle : float
        Normal jump, degrees, above which an edge is a crease.
    deflection : float, optional
        Tessellation used to draw faces by area (default 1e-3 of the diagonal).

    Returns
    -------
    CadTruth
    """
    model = as_cad_model(source, unit=unit)
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InvalidInputError(f"samples must be a positive int, got {samples!r}")
    crease_angle = float(crease_angle)
    if not 0.0 < crease_angle < 180.0:
        raise InvalidInputError(f"crease_angle must be in (0, 180) degrees, got {crease_angle!r}")
    from OCP.BRepAdaptor import BRepAdaptor_Surface

    from distmap.converters._cad_exact import sample_surface

    lo, hi = model.bounds()
    diag = float(np.linalg.norm(hi - lo))
    defl = 1e-3 * diag if deflection is None else check_voxel_size(deflection, name="deflection")
    try:
        s = sample_surface(list(model.bodies), samples=int(samples), seed=int(seed), deflection=defl,
                           crease_angle=crease_angle)
    except ValueError as exc:
        raise InvalidInputError(f"{model.source}: {exc}") from exc
    from distmap.converters._cad_occt import indexed
    from OCP.TopAbs import TopAbs_ShapeEnum

    types = []
    for b in model.bodies:
        for f in indexed(b.shape, TopAbs_ShapeEnum.TopAbs_FACE):
            types.append(BRepAdaptor_Surface(f).GetType().name.removeprefix("GeomAbs_").removesuffix("Surface").lower())
    return CadTruth(points=s.points, normals=s.normals, face_ids=s.face_ids, body_ids=s.body_ids,
                    edge_distance=s.edge_distance, unit=model.unit, source=model.source, face_types=tuple(types),
                    creases=s.creases, solid=model.open_bodies == 0,
                    metadata=MappingProxyType({"crease_angle_deg": crease_angle, "seed": int(seed)}))


class CadSurface:
    """Exact queries on a CAD model's surface, with the methods of the evaluator's truths.

    ``render.truth.Truth`` lives above the converters; a CAD truth there can
    delegate every method to this object:

    * :meth:`sample_surface` ``(n, rng)`` -> points and exact outward normals;
    * :meth:`normals_near` -> exact normal of the nearest surface point;
    * :meth:`sdf` -> exact signed distance (:func:`cad_distance`);
    * :meth:`edge_distance` -> distance to the nearest crease;
    * :meth:`bounds`, :attr:`max_curvature`, :attr:`query_cost`.

    Parameters
    ----------
    source : CadModel, path-like, build123d object or OCP shape
    unit : str
        Unit of in-memory shapes.
    """

    kind = "cad"

    def __init__(self, source, *, unit: str = "mm"):
        self.model = as_cad_model(source, unit=unit)
        self._query = None
        self._creases: dict[float, np.ndarray] = {}
        self._mesh = None

    @property
    def query(self):
        """The :class:`~distmap.converters._cad_exact.BrepQuery` (built on first use)."""
        if self._query is None:
            from distmap.converters._cad_exact import BrepQuery

            self._query = BrepQuery(list(self.model.bodies))
        return self._query

    @property
    def max_curvature(self) -> float:
        """Largest principal curvature sampled on the faces (1 / model units)."""
        if self._mesh is None:
            lo, hi = self.model.bounds()
            self._mesh = tessellate(self.model, deflection=1e-3 * float(np.linalg.norm(hi - lo)))
        return float(self._mesh.curvature)

    @property
    def query_cost(self) -> float:
        """Relative cost of one :meth:`sdf` query (faces and edges searched)."""
        return float(len(self.query.faces) + len(self.query.edges))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.model.bounds()

    def sample_surface(self, n, rng=None, *, spacing=None, bounds=None) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points on the exact faces and their exact unit outward normals, (n, 3) each."""
        seed = int(np.random.default_rng(rng).integers(2**31)) if not isinstance(rng, (int, np.integer)) else int(rng)
        t = cad_truth(self.model, samples=int(n), seed=seed)
        return np.array(t.points), np.array(t.normals)

    def sdf(self, xyz, *, workers: int | None = None) -> np.ndarray:
        """Exact signed distance at (M, 3) points (negative inside solids)."""
        return cad_distance(self.model, xyz, workers=workers)

    def normals_near(self, xyz) -> np.ndarray:
        """Exact unit normal of the nearest surface point to each of (M, 3) points.

        On a face: the face's outward normal there; off the surface: the gradient
        of the signed distance (the direction from the nearest point, outward),
        which is the nearest point's normal inside a face and the only normal an
        edge or vertex has.
        """
        _, _, _, g = self.query.signed_many(np.asarray(xyz, np.float64).reshape(-1, 3))
        return g

    def edge_distance(self, xyz, *, angle_deg: float = 30.0) -> np.ndarray:
        """Distance from (M, 3) points to the nearest crease sharper than ``angle_deg``; inf if none."""
        from distmap.converters._cad_exact import _crease_polylines, segment_distance

        key = float(angle_deg)
        segs = self._creases.get(key)
        if segs is None:
            lo, hi = self.model.bounds()
            segs, _ = _crease_polylines(list(self.model.bodies), 1e-5 * float(np.linalg.norm(hi - lo)), key)
            self._creases[key] = segs
        return segment_distance(np.asarray(xyz, np.float64).reshape(-1, 3), segs)

    def describe(self) -> dict:
        return {"kind": self.kind, **self.model.summary()}


def cad_distance(source, points, *, upper=None, workers: int | None = None, unit: str = "mm") -> np.ndarray:
    """Exact signed distances from points to a CAD model's B-rep.

    Parameters
    ----------
    source : CadModel, path-like, build123d object or OCP shape
    points : (M, 3) array_like of float
        Model units.
    upper : (M,) array_like of float, optional
        Known upper bounds of ``|d|`` (speed only).
    workers : int, optional
        Processes (default: all CPUs for more than 2048 points).

    Returns
    -------
    (M,) float64
        Negative inside a solid; unsigned for models without a solid body, and
        outside everything else when the model mixes solids and open bodies.
    """
    model = as_cad_model(source, unit=unit)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise InvalidInputError(f"points must be finite (M, 3) coordinates, got shape {p.shape}")
    from distmap.converters._cad_exact import exact_signed_distance

    d, _, _, _ = exact_signed_distance(list(model.bodies), p, upper=upper, workers=workers)
    return d
