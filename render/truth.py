"""Ground truth for the evaluator: surfaces whose normals and distances are known.

A :class:`Truth` samples points area-uniformly on the true surface (seeded) with
their exact outward normals, and answers the questions the evaluator asks: the
signed distance at points (for sign errors), the normal of the nearest surface point
(for the error view), the distance to sharp edges (to bin errors near creases) and
the largest curvature (for the error model).

* :class:`SphereTruth`, :class:`TorusTruth`, :class:`BoxTruth`: analytic shapes, exact
  everything (the box has sharp edges; the sphere and torus have none).
* :class:`ImplicitTruth`: any shape with ``sdf(xyz)``, ``normal(xyz)`` and
  ``closest_point(xyz)`` (the shapes of :mod:`distmap.converters.implicit`).
* :class:`MeshTruth`: a triangle mesh; face normals, exact zero distance at sampled
  points, sharp edges where the dihedral angle exceeds a threshold, inside by the
  winding number. With ``reference`` (an analytic truth the mesh approximates), the
  evaluator keeps faceting error apart from voxel error.

:func:`truth_from_source` builds one from a shape, a mesh, a scene or a mesh file.
"""

from __future__ import annotations

import importlib
import logging
import math
from pathlib import Path

import numpy as np

from distmap.errors import InvalidInputError, MissingDependencyError, UnsupportedFormatError

__all__ = [
    "Truth",
    "SphereTruth",
    "TorusTruth",
    "BoxTruth",
    "ImplicitTruth",
    "MeshTruth",
    "DelegateTruth",
    "truth_from_source",
    "random_rotation",
]

logger = logging.getLogger(__name__)


def _pts(xyz) -> np.ndarray:
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"xyz must be (M, 3) points, got shape {p.shape}")
    return p


def _unit_rows(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, v / n, np.nan)


def _count(n) -> int:
    n = int(n)
    if n < 1:
        raise InvalidInputError(f"number of samples must be >= 1, got {n}")
    return n


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random (3, 3) rotation matrix (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from (M, 3) points to (S, 3)-(S, 3) segments: (M, S)."""
    ab = b - a
    ap = p[:, None, :] - a[None]
    ll = np.maximum((ab * ab).sum(1), 1e-300)
    t = np.clip((ap * ab[None]).sum(2) / ll, 0.0, 1.0)
    c = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - c, axis=2)


class Truth:
    """Base class of ground truths (see the module docstring).

    Subclasses implement :meth:`sample_surface` and :meth:`normals_near`; the other
    queries return None where the truth cannot answer them.
    """

    kind = "truth"
    #: Largest principal curvature (1 / world units), or None if unknown.
    max_curvature: float | None = None
    #: An analytic truth that this one approximates (a tessellation's shape), or None.
    reference: Truth | None = None
    #: Relative cost of one :meth:`sdf` query (a mesh: its face count), for budgets.
    query_cost: float = 1.0

    def sample_surface(self, n: int, rng: np.random.Generator, *, spacing: float | None = None,
                       bounds=None) -> tuple[np.ndarray, np.ndarray]:
        """``n`` area-uniform surface points and their unit outward normals, (n, 3) each.

        ``spacing`` (world units; the grid's voxel size) and ``bounds`` (a world box)
        are hints for truths that must search for their surface.
        """
        raise NotImplementedError

    def normals_near(self, xyz) -> np.ndarray:
        """Unit outward normal of the nearest surface point to each of (M, 3) points."""
        raise NotImplementedError

    def sdf(self, xyz) -> np.ndarray | None:
        """Signed distance (negative inside, world units) at (M, 3) points, or None."""
        return None

    def inside(self, xyz) -> np.ndarray | None:
        """(M,) bool inside test, or None (default: ``sdf < 0``)."""
        d = self.sdf(xyz)
        return None if d is None else d < 0

    def edge_distance(self, xyz, *, angle_deg: float = 30.0) -> np.ndarray | None:
        """World distance from (M, 3) surface points to the nearest sharp edge, or None.

        ``inf`` where the surface has no sharp edge.
        """
        return None

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World ``(lo, hi)`` box of the surface, or None if unknown."""
        return None

    def describe(self) -> dict:
        """JSON-friendly description."""
        return {"kind": self.kind}


# -- analytic shapes --------------------------------------------------------------------
class SphereTruth(Truth):
    """A sphere (exact normals, no edges, curvature ``1 / radius``)."""

    kind = "sphere"

    def __init__(self, center, radius: float):
        self.center = np.asarray(center, dtype=np.float64).reshape(3)
        self.radius = float(radius)
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise InvalidInputError(f"radius must be positive, got {radius!r}")
        self.max_curvature = 1.0 / self.radius

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        u = rng.normal(size=(_count(n), 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return self.center + self.radius * u, u

    def normals_near(self, xyz):
        return _unit_rows(_pts(xyz) - self.center)

    def sdf(self, xyz):
        return np.linalg.norm(_pts(xyz) - self.center, axis=1) - self.radius

    def edge_distance(self, xyz, *, angle_deg=30.0):
        return np.full(len(_pts(xyz)), np.inf)

    def bounds(self):
        return self.center - self.radius, self.center + self.radius

    def describe(self):
        return {"kind": self.kind, "center": self.center.tolist(), "radius": self.radius}


class TorusTruth(Truth):
    """A ring torus about ``axis`` (exact; curvature ``1 / minor``)."""

    kind = "torus"

    def __init__(self, center, major: float, minor: float, *, rotation=None):
        self.center = np.asarray(center, dtype=np.float64).reshape(3)
        self.major = float(major)
        self.minor = float(minor)
        if not (0 < self.minor < self.major):
            raise InvalidInputError(f"torus needs 0 < minor < major, got {minor!r}, {major!r}")
        self.rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        self.max_curvature = 1.0 / self.minor

    def _local(self, p):
        return (p - self.center) @ self.rotation

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        n = _count(n)
        out_u = np.empty(0)
        out_v = np.empty(0)
        # Area element (R + r cos v): rejection sampling of v.
        while out_u.size < n:
            u = rng.uniform(0, 2 * np.pi, 2 * n)
            v = rng.uniform(0, 2 * np.pi, 2 * n)
            keep = rng.uniform(0, self.major + self.minor, 2 * n) < self.major + self.minor * np.cos(v)
            out_u = np.concatenate([out_u, u[keep]])
            out_v = np.concatenate([out_v, v[keep]])
        u, v = out_u[:n], out_v[:n]
        nl = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
        pl = np.stack([self.major * np.cos(u), self.major * np.sin(u), np.zeros(n)], 1) + self.minor * nl
        return pl @ self.rotation.T + self.center, nl @ self.rotation.T

    def sdf(self, xyz):
        q = self._local(_pts(xyz))
        rho = np.hypot(q[:, 0], q[:, 1]) - self.major
        return np.hypot(rho, q[:, 2]) - self.minor

    def normals_near(self, xyz):
        q = self._local(_pts(xyz))
        rxy = np.hypot(q[:, 0], q[:, 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            ring = np.stack([q[:, 0] / rxy * self.major, q[:, 1] / rxy * self.major, np.zeros(len(q))], 1)
        return _unit_rows(q - ring) @ self.rotation.T

    def edge_distance(self, xyz, *, angle_deg=30.0):
        return np.full(len(_pts(xyz)), np.inf)

    def bounds(self):
        o = self.major + self.minor
        ext = np.abs(self.rotation) @ np.array([o, o, self.minor])
        return self.center - ext, self.center + ext

    def describe(self):
        return {"kind": self.kind, "center": self.center.tolist(), "major": self.major, "minor": self.minor,
                "rotation": self.rotation.tolist()}


class BoxTruth(Truth):
    """A (rotated) box: flat faces, 12 sharp edges, exact distance."""

    kind = "box"

    def __init__(self, center, half_size, *, rotation=None):
        self.center = np.asarray(center, dtype=np.float64).reshape(3)
        self.half = np.broadcast_to(np.asarray(half_size, dtype=np.float64), (3,)).copy()
        if np.any(~(self.half > 0)):
            raise InvalidInputError(f"half_size must be positive, got {half_size!r}")
        self.rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        self.max_curvature = 0.0

    def _local(self, p):
        return (p - self.center) @ self.rotation

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        n = _count(n)
        hx, hy, hz = self.half
        areas = np.array([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy, hx * hy])
        face = rng.choice(6, size=n, p=areas / areas.sum())
        q = rng.uniform(-1, 1, size=(n, 3)) * self.half
        axis = face // 2
        side = np.where(face % 2 == 0, 1.0, -1.0)
        q[np.arange(n), axis] = side * self.half[axis]
        nl = np.zeros((n, 3))
        nl[np.arange(n), axis] = side
        return q @ self.rotation.T + self.center, nl @ self.rotation.T

    def sdf(self, xyz):
        q = np.abs(self._local(_pts(xyz))) - self.half
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)

    def normals_near(self, xyz):
        ql = self._local(_pts(xyz))
        q = np.abs(ql) - self.half
        outside = np.maximum(q, 0.0)
        out = np.where(np.any(q > 0, axis=1)[:, None], outside, 0.0)
        # Inside: the nearest face is the one with the largest q.
        ins = ~np.any(q > 0, axis=1)
        k = np.argmax(q, axis=1)
        out[ins, k[ins]] = 1.0
        n = np.sign(ql) * out
        return _unit_rows(n) @ self.rotation.T

    def _edges(self):
        h = self.half
        a, b = [], []
        for axis in range(3):
            o = [d for d in range(3) if d != axis]
            for s1 in (-1, 1):
                for s2 in (-1, 1):
                    p = np.zeros(3)
                    p[o[0]] = s1 * h[o[0]]
                    p[o[1]] = s2 * h[o[1]]
                    q = p.copy()
                    p[axis] = -h[axis]
                    q[axis] = h[axis]
                    a.append(p)
                    b.append(q)
        return np.array(a), np.array(b)

    def edge_distance(self, xyz, *, angle_deg=30.0):
        if angle_deg >= 90.0:
            return np.full(len(_pts(xyz)), np.inf)
        a, b = self._edges()
        return _segment_distance(self._local(_pts(xyz)), a, b).min(1)

    def bounds(self):
        ext = np.abs(self.rotation) @ self.half
        return self.center - ext, self.center + ext

    def describe(self):
        return {"kind": self.kind, "center": self.center.tolist(), "half_size": self.half.tolist(),
                "rotation": self.rotation.tolist()}


# -- generic implicit shapes ------------------------------------------------------------
def _normal_creases(points: np.ndarray, normals: np.ndarray, angle_deg: float) -> np.ndarray:
    """Approximate distance to creases from samples: half the distance to the nearest
    sample whose normal differs by more than ``angle_deg`` (``inf`` if none).

    A sample facing more than 120 degrees away is no crease but the far side of a thin
    wall: without this rule every point of a wall thinner than the sample spacing
    would count as on an edge. Edges sharper than 60 degrees inside are then missed;
    the evaluator's thickness bins catch their tips instead.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    k = min(64, len(points))
    dist, idx = tree.query(points, k=k)
    cosang = np.einsum("ij,ikj->ik", normals, normals[idx])
    far = (cosang < np.cos(np.radians(angle_deg))) & (cosang >= -0.5)
    d = np.where(far, dist, np.inf).min(1)
    return 0.5 * d


class ImplicitTruth(Truth):
    """Any shape with ``sdf``, ``normal`` and ``closest_point`` at (M, 3) world points.

    Surface samples: uniform points in a thin shell ``|sdf| < delta`` (found by
    subdividing the bounds, keeping cells the surface may cross), moved to their
    closest surface points; area-uniform to first order in ``delta`` times the
    curvature.
    """

    kind = "implicit"

    def __init__(self, shape, *, name: str = ""):
        for attr in ("sdf", "normal", "closest_point"):
            if not callable(getattr(shape, attr, None)):
                raise InvalidInputError(f"an implicit truth needs shape.{attr}(xyz); {type(shape).__name__} lacks it")
        self.shape = shape
        self.name = name or type(shape).__name__
        self._cache: dict = {}

    def bounds(self):
        b = getattr(self.shape, "bounds", None)
        if callable(b):
            try:
                r = b()
            except NotImplementedError:
                return None
            if r is not None:
                lo, hi = (np.asarray(v, dtype=np.float64) for v in r)
                if np.all(hi >= lo) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
                    return lo, hi
        return None

    def _shell_cells(self, lo, hi, cell):
        """Centres of cells of edge ``cell`` the surface may cross, by octree refinement."""
        size = float((hi - lo).max())
        c = size
        centres = ((lo + hi) / 2)[None]
        # A lower bound of |distance| culls safely (the CSG bound of the implicit shapes).
        lower = getattr(self.shape, "bound", None)
        lower = lower if callable(lower) else self.shape.sdf
        while c > cell:
            c /= 2
            offs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * (c / 2)
            centres = (centres[:, None, :] + offs[None]).reshape(-1, 3)
            d = np.asarray(lower(centres))
            # Keep every cell within half a diagonal plus the shell of the surface.
            centres = centres[np.abs(d) <= c * math.sqrt(3) / 2 + 0.2 * cell + 1e-12 * size]
            if len(centres) > 4_000_000:
                raise InvalidInputError("surface too large for the requested sampling spacing")
        return centres, c

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        n = _count(n)
        b = self.bounds() or bounds
        if b is None:
            raise InvalidInputError(f"{self.name}: no bounds to sample the surface in; pass bounds")
        lo, hi = (np.asarray(v, dtype=np.float64) for v in b)
        pad = 1e-3 * float((hi - lo).max()) + (spacing or 0.0)
        lo, hi = lo - pad, hi + pad
        cell = float(spacing) if spacing else float((hi - lo).max()) / 64
        centres, c = self._shell_cells(lo, hi, cell)
        if not len(centres):
            raise InvalidInputError(f"{self.name}: no surface found within the bounds")
        delta = 0.1 * c
        got = []
        total = 0
        while total < n:
            m = max(4 * n, 1000)
            pick = centres[rng.integers(0, len(centres), m)]
            p = pick + rng.uniform(-0.5, 0.5, size=(m, 3)) * c
            keep = np.abs(self.shape.sdf(p)) < delta
            p = p[keep]
            # The cells are disjoint and equal, each picked with equal chance: the
            # points are uniform in the union of cells, hence in the shell.
            got.append(p)
            total += len(p)
        p = np.concatenate(got)[:n]
        q = self.shape.closest_point(p)
        return q, _unit_rows(self.shape.normal(q))

    def normals_near(self, xyz):
        return _unit_rows(self.shape.normal(_pts(xyz)))

    def sdf(self, xyz):
        return np.asarray(self.shape.sdf(_pts(xyz)), dtype=np.float64)

    def edge_distance(self, xyz, *, angle_deg=30.0):
        p = _pts(xyz)
        if len(p) < 2:
            return None
        return _normal_creases(p, self.normals_near(p), angle_deg)

    def describe(self):
        return {"kind": self.kind, "shape": self.name, "edge_distance": "approximate, from sample normals"}


# -- meshes -----------------------------------------------------------------------------
def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (M, 3): Ericson,
    "Real-Time Collision Detection" (2005), section 5.1.5, vectorised."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = (ab * ap).sum(1)
    d2 = (ac * ap).sum(1)
    bp = p - b
    d3 = (ab * bp).sum(1)
    d4 = (ac * bp).sum(1)
    cp = p - c
    d5 = (ab * cp).sum(1)
    d6 = (ac * cp).sum(1)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(invalid="ignore", divide="ignore"):
        denom = 1.0 / (va + vb + vc)
        v = vb * denom
        w = vc * denom
        out = a + ab * v[:, None] + ac * w[:, None]
        # Edge and vertex regions, in the order of the book's tests (later ones win).
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    bad = ~np.all(np.isfinite(out), axis=1)
    if bad.any():  # degenerate triangles: nearest vertex
        cand = np.stack([a[bad], b[bad], c[bad]], 1)
        k = np.argmin(np.linalg.norm(cand - p[bad][:, None], axis=2), axis=1)
        out[bad] = cand[np.arange(len(k)), k]
    return out


class MeshTruth(Truth):
    """A triangle mesh as ground truth.

    Parameters
    ----------
    vertices : (V, 3) array_like of float
    faces : (F, 3) array_like of int
        Consistently wound; if the signed volume is negative the normals are flipped.
    reference : Truth, optional
        The analytic shape the mesh tessellates, to split faceting from voxel error.
    name : str
    """

    kind = "mesh"

    def __init__(self, vertices, faces, *, reference: Truth | None = None, name: str = ""):
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
            raise InvalidInputError(f"vertices must be (V, 3) finite floats, got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
            raise InvalidInputError(f"faces must be (F, 3) integers, got shape {f.shape} dtype {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InvalidInputError(f"faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        cr = np.cross(b - a, c - a)
        area2 = np.linalg.norm(cr, axis=1)
        keep = area2 > 0
        if not keep.any():
            raise InvalidInputError("mesh has no triangle of positive area")
        self.vertices = v
        self.faces = f[keep].astype(np.int64)
        self._a, self._b, self._c = a[keep], b[keep], c[keep]
        self.face_normals = cr[keep] / area2[keep, None]
        self.areas = 0.5 * area2[keep]
        vol = float((self._a * np.cross(self._b, self._c)).sum() / 6.0)
        self.flipped = vol < 0
        if self.flipped:
            self.face_normals = -self.face_normals
        self.reference = reference
        self.name = name
        self.max_curvature = None
        self.query_cost = float(len(self.faces))
        self._tree = None
        self._edge_cache: dict = {}

    def bounds(self):
        return self.vertices[self.faces].reshape(-1, 3).min(0), self.vertices[self.faces].reshape(-1, 3).max(0)

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        n = _count(n)
        fi = rng.choice(len(self.areas), size=n, p=self.areas / self.areas.sum())
        r1 = np.sqrt(rng.random(n))
        r2 = rng.random(n)
        p = ((1 - r1)[:, None] * self._a[fi] + (r1 * (1 - r2))[:, None] * self._b[fi]
             + (r1 * r2)[:, None] * self._c[fi])
        return p, self.face_normals[fi].copy()

    def _hierarchy(self):
        """Triangles (F, 9), their bounding-volume hierarchy and winding-number moments."""
        if self._tree is None:
            from distmap.converters._kernels import bvh, winding

            t9 = np.ascontiguousarray(np.concatenate([self._a, self._b, self._c], axis=1), np.float64)
            tree = bvh.triangle_bvh(t9)
            self._tree = (t9, tree, winding.winding_moments(t9, *tree))
        return self._tree

    def closest(self, xyz) -> tuple[np.ndarray, np.ndarray]:
        """Nearest surface points (M, 3) and their face indices (M,).

        An exact nearest-triangle search over a bounding-volume hierarchy (the mesh
        converter's kernel), then the closest point on that triangle.
        """
        from distmap.converters._kernels import bvh

        p = _pts(xyz)
        t9, tree, _ = self._hierarchy()
        _, fi = bvh.nearest_triangles(np.ascontiguousarray(p), t9, *tree, np.inf)
        fi = fi.astype(np.int64)
        return _closest_on_triangles(p, self._a[fi], self._b[fi], self._c[fi]), fi

    def normals_near(self, xyz):
        _, f = self.closest(xyz)
        return self.face_normals[f]

    def inside(self, xyz):
        """Inside where the generalized winding number exceeds 1/2 (Jacobson, Kavan and
        Sorkine-Hornung, "Robust inside-outside segmentation using generalized winding
        numbers", ACM TOG 32(4), 2013).

        Evaluated hierarchically (Barill et al., ACM TOG 37(4), 2018), and exactly, over
        every face, wherever the fast value is within 0.2 of 1/2 (its error is below 0.1).
        """
        from distmap.converters._kernels import winding

        p = np.ascontiguousarray(_pts(xyz))
        t9, (_, _, ch, st, ct, od), moments = self._hierarchy()
        w = np.abs(winding.fast_winding_numbers(p, t9, ch, st, ct, od, *moments, 2.0))
        near = np.abs(w - 0.5) < 0.2
        if near.any():
            w[near] = np.abs(winding.exact_winding_numbers(np.ascontiguousarray(p[near]), t9))
        return w > 0.5

    def sdf(self, xyz):
        p = _pts(xyz)
        q, _ = self.closest(p)
        d = np.linalg.norm(q - p, axis=1)
        return np.where(self.inside(p), -d, d)

    def sharp_edges(self, angle_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
        """Segments ``(a (S, 3), b (S, 3))`` of edges whose dihedral angle exceeds
        ``angle_deg``, plus boundary and non-manifold edges."""
        key = round(float(angle_deg), 6)
        if key in self._edge_cache:
            return self._edge_cache[key]
        f = self.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        fid = np.tile(np.arange(len(f)), 3)
        es = np.sort(e, axis=1)
        order = np.lexsort((es[:, 1], es[:, 0]))
        es, fid = es[order], fid[order]
        uniq, start, counts = np.unique(es, axis=0, return_index=True, return_counts=True)
        sharp = counts != 2
        two = counts == 2
        n1 = self.face_normals[fid[start[two]]]
        n2 = self.face_normals[fid[start[two] + 1]]
        cosang = np.clip((n1 * n2).sum(1), -1, 1)
        sharp[np.flatnonzero(two)] = cosang < np.cos(np.radians(angle_deg))
        segs = uniq[sharp]
        out = (self.vertices[segs[:, 0]], self.vertices[segs[:, 1]])
        self._edge_cache[key] = out
        return out

    def edge_distance(self, xyz, *, angle_deg=30.0):
        from scipy.spatial import cKDTree

        p = _pts(xyz)
        a, b = self.sharp_edges(angle_deg)
        if not len(a):
            return np.full(len(p), np.inf)
        # Candidate segments from a tree of points along them, then exact distances.
        lengths = np.linalg.norm(b - a, axis=1)
        step = max(float(np.median(lengths)) / 4, 1e-12)
        nseg = np.maximum(1, np.ceil(lengths / step).astype(int))
        sid = np.repeat(np.arange(len(a)), nseg + 1)
        t = np.concatenate([np.linspace(0, 1, k + 1) for k in nseg])
        pts = a[sid] + t[:, None] * (b - a)[sid]
        tree = cKDTree(pts)
        k = min(8, len(pts))
        dist, idx = tree.query(p, k=k)
        idx = idx.reshape(len(p), -1)
        best = np.full(len(p), np.inf)
        for j in range(idx.shape[1]):
            s = sid[idx[:, j]]
            ab = b[s] - a[s]
            tt = np.clip(((p - a[s]) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0, 1)
            best = np.minimum(best, np.linalg.norm(p - (a[s] + tt[:, None] * ab), axis=1))
        return best

    def estimate_max_curvature(self, *, angle_deg: float = 30.0, percentile: float = 99.0) -> float:
        """Largest curvature of the smooth parts (1 / world units), at a percentile.

        Normal curvature along each edge from area-weighted vertex normals,
        ``|(n_i - n_j) . (v_i - v_j)| / |v_i - v_j|^2`` (exact on a sphere; Taubin,
        "Estimating the tensor of curvature of a surface from a polyhedral
        approximation", ICCV 1995); edges touching a sharp edge are left out.
        """
        f = self.faces
        nv = len(self.vertices)
        vn = np.zeros((nv, 3))
        for k in range(3):
            np.add.at(vn, f[:, k], self.face_normals * self.areas[:, None])
        vn = _unit_rows(vn)
        e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
        a, b = self.sharp_edges(angle_deg)
        on_sharp = np.zeros(nv, bool)
        if len(a):
            from scipy.spatial import cKDTree

            tree = cKDTree(self.vertices)
            for seg in (a, b):
                on_sharp[tree.query(seg)[1]] = True
        keep = ~on_sharp[e[:, 0]] & ~on_sharp[e[:, 1]]
        e = e[keep]
        if not len(e):
            return 0.0
        dv = self.vertices[e[:, 0]] - self.vertices[e[:, 1]]
        dn = vn[e[:, 0]] - vn[e[:, 1]]
        ll = (dv * dv).sum(1)
        ok = ll > 0
        kappa = np.abs((dn * dv).sum(1)[ok]) / ll[ok]
        return float(np.percentile(kappa, percentile)) if kappa.size else 0.0

    def describe(self):
        d = {"kind": self.kind, "name": self.name, "faces": int(len(self.faces)),
             "vertices": int(len(self.vertices)), "normals_flipped": bool(self.flipped)}
        if self.reference is not None:
            d["reference"] = self.reference.describe()
        return d


# -- truths provided by converters -------------------------------------------------------
class DelegateTruth(Truth):
    """A truth whose queries another object answers (a converter's exact surface, such
    as :class:`distmap.converters.cad.CadSurface` for CAD B-reps).

    The object must have ``sample_surface(n, rng, *, spacing, bounds)`` and
    ``normals_near(xyz)``; ``sdf``, ``edge_distance``, ``bounds``, ``describe``,
    ``max_curvature`` and ``query_cost`` are used when present.
    """

    def __init__(self, source, *, name: str = ""):
        for attr in ("sample_surface", "normals_near"):
            if not callable(getattr(source, attr, None)):
                raise InvalidInputError(f"a truth needs {attr}(); {type(source).__name__} lacks it")
        self.source = source
        self.name = name
        self.kind = str(getattr(source, "kind", "delegate"))
        self.query_cost = float(getattr(source, "query_cost", 1.0))
        self._curv = None

    @property
    def max_curvature(self):
        if self._curv is None:
            self._curv = getattr(self.source, "max_curvature", None)
        return self._curv

    def sample_surface(self, n, rng, *, spacing=None, bounds=None):
        p, nrm = self.source.sample_surface(_count(n), rng, spacing=spacing, bounds=bounds)
        return np.asarray(p, dtype=np.float64), _unit_rows(np.asarray(nrm, dtype=np.float64))

    def normals_near(self, xyz):
        return _unit_rows(np.asarray(self.source.normals_near(_pts(xyz)), dtype=np.float64))

    def sdf(self, xyz):
        f = getattr(self.source, "sdf", None)
        return None if f is None else np.asarray(f(_pts(xyz)), dtype=np.float64)

    def edge_distance(self, xyz, *, angle_deg=30.0):
        f = getattr(self.source, "edge_distance", None)
        return None if f is None else np.asarray(f(_pts(xyz), angle_deg=angle_deg), dtype=np.float64)

    def bounds(self):
        f = getattr(self.source, "bounds", None)
        return None if f is None else f()

    def describe(self):
        f = getattr(self.source, "describe", None)
        d = dict(f()) if callable(f) else {"kind": self.kind}
        if self.name:
            d["name"] = self.name
        return d


# -- from a source ----------------------------------------------------------------------
def _import(module: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        # A missing third-party library inside the converter says what to install.
        if isinstance(exc, MissingDependencyError):
            raise
        raise UnsupportedFormatError(f"{what} need {module}, which is not available: {exc}") from exc


def _mesh_arrays(obj):
    if isinstance(obj, tuple) and len(obj) >= 2:
        return obj[0], obj[1]
    v = getattr(obj, "vertices", None)
    f = getattr(obj, "faces", None)
    if v is None or f is None:
        raise InvalidInputError(f"expected a mesh with vertices and faces, got {type(obj).__name__}")
    return v, f


def truth_from_source(path_or_shape, *, reference: Truth | None = None, unit: str | None = None) -> Truth:
    """Ground truth from a source.

    Parameters
    ----------
    path_or_shape : Truth, shape, (vertices, faces), str or PathLike
        A :class:`Truth` is returned as is; an object with ``sdf``, ``normal`` and
        ``closest_point`` becomes an :class:`ImplicitTruth`; a ``(vertices, faces)``
        pair or an object with ``vertices`` and ``faces`` a :class:`MeshTruth`; a
        ``.toml`` scene file is read with :func:`distmap.converters.implicit.load_scene`,
        a mesh file with :func:`distmap.converters.mesh.load_mesh` and a CAD file
        (STEP, IGES, BREP, or a build123d ``.py`` script, run in a child
        interpreter as the CAD converter runs it: the part is what ``build()``
        returns, else ``result``, else ``part``) becomes a :class:`DelegateTruth`
        over :class:`distmap.converters.cad.CadSurface` (exact B-rep normals); any
        object with ``sample_surface`` and ``normals_near`` is delegated to as well.
    reference : Truth, optional
        For meshes: the analytic shape they tessellate.
    unit : str, optional
        For CAD files: the length unit to read the geometry in (the grid's metadata
        ``unit``, so a grid converted to millimetres is compared with millimetres);
        None or ``model``: the file's own.

    Raises
    ------
    InvalidInputError
        If the source is not understood or a file does not exist.
    UnsupportedFormatError
        For a file kind with no truth or whose reader is unavailable.
    """
    src = path_or_shape
    if isinstance(src, Truth):
        return src
    if isinstance(src, (str, Path)):
        p = Path(src)
        if not p.exists():
            raise InvalidInputError(f"{p}: no such file")
        from distmap.converters import registry

        s = registry.suffix_of(p)
        kind = next(r.kind for r in registry.records() if s in r.suffixes) if s is not None else None
        if kind == "implicit":
            mod = _import("distmap.converters.implicit", "implicit scenes")
            return ImplicitTruth(mod.load_scene(p), name=p.name)
        if kind == "mesh":
            mod = _import("distmap.converters.mesh", "mesh files")
            v, f = _mesh_arrays(mod.load_mesh(p))
            return MeshTruth(v, f, reference=reference, name=p.name)
        if kind == "cad":
            # build123d scripts run as the CAD converter runs them (build(), else result, else part).
            mod = _import("distmap.converters.cad", "CAD files and build123d scripts")
            if unit in (None, "model"):
                return DelegateTruth(mod.CadSurface(p), name=p.name)
            return DelegateTruth(mod.CadSurface(mod.read_cad(p, unit=unit)), name=p.name)
        cad = [x for x in registry.suffixes("cad") if x != ".py"]
        raise UnsupportedFormatError(
            f"{p}: no ground truth for this kind of file; use an implicit scene (.toml), a mesh "
            f"({', '.join(registry.suffixes('mesh'))}), a CAD file ({', '.join(cad)}) or a build123d "
            "script (.py)"
        )
    if all(callable(getattr(src, a, None)) for a in ("sdf", "normal", "closest_point")):
        return ImplicitTruth(src)
    if all(callable(getattr(src, a, None)) for a in ("sample_surface", "normals_near")):
        return DelegateTruth(src)
    if isinstance(src, tuple) or (hasattr(src, "vertices") and hasattr(src, "faces")):
        v, f = _mesh_arrays(src)
        return MeshTruth(v, f, reference=reference)
    raise InvalidInputError(
        f"truth must be a Truth, an implicit shape, a mesh or a file path, got {type(src).__name__}"
    )
