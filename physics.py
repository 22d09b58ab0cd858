"""Physics and haptics queries on level sets (Gibson, EP 0915434, paragraphs 0023-0024).

The distance map gives, at any point, the signed distance to the surface (negative
inside), the surface normal (the normalised gradient of the distance, central
differences of trilinear samples) and so the penetration depth of a point inside the
object. A contact query maps the points of one object into the distance map of
another: points with negative distance penetrate, and the penalty force on each is
``stiffness * depth`` along the outward normal (pushing the point out).

Depths are only known inside the stored band: a point deeper than the interior band
reads ``background`` and is flagged ``saturated`` (convert with a filled interior to
get true depths everywhere inside).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass

__all__ = ["SurfaceQuery", "Contact", "query", "contact"]


@dataclass(frozen=True)
class SurfaceQuery:
    """Distance, normal and penetration depth at query points.

    Attributes
    ----------
    distance : (M,) float64
        Signed distance, world units, negative inside.
    normal : (M, 3) float64
        Outward unit normal (NaN where the field is flat, outside the band).
    penetration_depth : (M,) float64
        ``max(0, -distance)``, world units.
    saturated : (M,) bool
        The point is at or beyond the edge of the stored band, so ``distance`` is
        only a bound (``|distance| >= background``).
    """

    distance: np.ndarray
    normal: np.ndarray
    penetration_depth: np.ndarray
    saturated: np.ndarray


@dataclass(frozen=True)
class Contact:
    """Penetrating points of one object against the distance map of another.

    Attributes
    ----------
    indices : (K,) int64
        Indices into the query points of the points that penetrate.
    points : (K, 3) float64
        Their world positions.
    depth : (K,) float64
        Penetration depth, world units (positive).
    normal : (K, 3) float64
        Outward unit normal of the other object at each point, world frame.
    force : (K, 3) float64
        Penalty force ``stiffness * depth * normal`` on each point.
    saturated : (K,) bool
        Depth is only a lower bound (point beyond the interior band).
    """

    indices: np.ndarray
    points: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    force: np.ndarray
    saturated: np.ndarray

    @property
    def count(self) -> int:
        return int(self.indices.shape[0])

    @property
    def total_force(self) -> np.ndarray:
        """(3,) sum of the penalty forces."""
        return self.force.sum(axis=0)

    def torque(self, center) -> np.ndarray:
        """(3,) total torque of the penalty forces about ``center`` (world)."""
        c = np.asarray(center, dtype=np.float64).reshape(3)
        return np.cross(self.points - c, self.force).sum(axis=0)


def _check_level_set(grid: Grid) -> None:
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"grid {grid.name!r} must be a level set, got class {grid.grid_class.value}")


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape == (3,):
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"points must be (M, 3), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidInputError("points must be finite")
    return p


def _to_local(points: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray | None]:
    if pose is None:
        return points, None
    m = np.asarray(pose, dtype=np.float64)
    if m.shape != (4, 4):
        raise InvalidInputError(f"pose must be a 4x4 rigid transform, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) <= 0:
        raise InvalidInputError("pose must be a rigid transform (rotation plus translation)")
    return (points - m[:3, 3]) @ r, r


def query(grid: Grid, points, *, pose=None) -> SurfaceQuery:
    """Distance, outward normal and penetration depth at world points.

    Parameters
    ----------
    grid : Grid
        A level set.
    points : (M, 3) array_like of float
        World points.
    pose : (4, 4) array_like, optional
        Rigid placement of the grid's object in the world (grid frame to world);
        default identity. Normals are returned in the world frame.

    Returns
    -------
    SurfaceQuery
    """
    _check_level_set(grid)
    p = _points(points)
    local, rot = _to_local(p, pose)
    d = grid.sample_trilinear(local)
    n = grid.normal(local)
    if rot is not None:
        n = n @ rot.T
    saturated = np.abs(d) >= grid.background * (1.0 - 1e-6)
    return SurfaceQuery(distance=d, normal=n, penetration_depth=np.maximum(0.0, -d), saturated=saturated)


def contact(points, grid: Grid, *, stiffness: float, pose=None) -> Contact:
    """Points of one object that penetrate another, with penalty forces.

    Parameters
    ----------
    points : (M, 3) array_like of float
        World points sampled on (or in) the first object.
    grid : Grid
        Level set of the second object.
    stiffness : float
        Penalty stiffness, force per world unit of depth (non-negative).
    pose : (4, 4) array_like, optional
        Rigid placement of the second object, as in :func:`query`.

    Returns
    -------
    Contact
    """
    k = float(stiffness)
    if not np.isfinite(k) or k < 0:
        raise InvalidInputError(f"stiffness must be a finite non-negative number, got {stiffness!r}")
    p = _points(points)
    q = query(grid, p, pose=pose)
    hit = np.flatnonzero(q.distance < 0.0)
    depth = q.penetration_depth[hit]
    normal = q.normal[hit]
    force = (k * depth)[:, None] * normal
    return Contact(indices=hit, points=p[hit], depth=depth, normal=normal, force=force,
                   saturated=q.saturated[hit])
