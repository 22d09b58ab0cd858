"""Implicit shapes with exact signed distances: primitives, rigid motions and CSG.

Primitives, each with an exact signed distance (negative inside, world units):
:class:`Sphere`, :class:`Box`, :class:`RoundedBox`, :class:`Cylinder` (capped),
:class:`Capsule`, :class:`Torus` (a ring torus) and :class:`HalfSpace`. Rigid motions
and uniform scale (:class:`Transformed`, or ``shape.translated(...)``,
``shape.rotated(...)``, ``shape.scaled(...)``) keep the distance exact; it scales
with the scale. CSG: :class:`Union` (``a | b``), :class:`Intersection` (``a & b``)
and :class:`Difference` (``a - b``), n-ary.

Every shape has

* ``bound(xyz)``: the classic min/max CSG combination of the primitives' exact
  distances. It has the right sign and ``|bound| <= |sdf|`` everywhere, so it is what
  the converter culls with; it is exact for a primitive, and for a union outside /
  an intersection inside, but inside a union near a seam it is too small.
* ``sdf(xyz)``, ``closest_point(xyz)``, ``normal(xyz)``: the exact signed distance to
  the boundary, the nearest boundary point and the outward unit normal (the unit
  gradient of the distance). For CSG they are computed by re-distancing: the
  nearest boundary point is found among the critical points of the distance on the
  strata of the arrangement of the primitives' smooth supporting surfaces (planes,
  spheres, infinite cylinders, tori) - foot points on faces, closest points on the
  edge curves where two surfaces meet (closed-form-free: a Newton projection and
  tangent-step iteration) and the vertices where three meet - keeping only those on
  the CSG boundary (see :mod:`distmap.converters._kernels.implicit`).

Exactness of CSG ``sdf``: faces are always exact (each supporting surface has a unique
nearest point). Edges and vertices are found by local iterations seeded at the foot
points near the query point: exact to float rounding when the nearest boundary point
is within a distance of the query that is small against the curvature radius of the
edge curves (always so in a narrow band of a few voxels on features of more than a
few voxels, and everywhere for edges that are lines or circles: plane/plane,
plane/sphere, sphere/sphere, coaxial cylinder/plane). Far from the surface, an edge
curve with several local minima of the distance (a plane cutting a cylinder
obliquely in an ellipse, cylinder/cylinder or torus seams) may yield a distance that
is too large, never too small. Tangential contacts and coincident faces of different
primitives are degenerate: no edge is taken there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property

import numpy as np

from distmap.converters._kernels import implicit as _k
from distmap.errors import InvalidInputError

__all__ = [
    "Interior",
    "Shape",
    "Sphere",
    "Box",
    "RoundedBox",
    "Cylinder",
    "Capsule",
    "Torus",
    "HalfSpace",
    "Transformed",
    "Union",
    "Intersection",
    "Difference",
    "rotation_matrix",
]

# Tolerances relative to the scene's coordinate scale: Newton residuals, and the
# offset of the membership samples either side of a candidate boundary point. Both
# sit orders of magnitude above float64 rounding (1e-16) and below float32 (6e-8).
_TOL_REL = 1e-13
_EPS_REL = 1e-9

# What a conversion stores inside; here, beside the shapes, because both scene files
# (their ``interior`` key) and the converter take it.

class Interior(StrEnum):
    """What the converter stores inside the surface."""

    #: A narrow band both sides (``half_width`` voxels); the far interior is inactive
    #: tiles of ``-background`` (OpenVDB level sets).
    BAND = "band"
    #: Every voxel inside is active and holds its exact (negative) distance, at any
    #: depth (OpenVDB's infinite interior band width); cost grows with the volume.
    FILL = "fill"


# --------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------
def _number(value, name: str) -> float:
    if isinstance(value, bool):
        raise InvalidInputError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise InvalidInputError(f"{name} must be finite, got {value!r}")
    return v


def _positive(value, name: str) -> float:
    v = _number(value, name)
    if not v > 0.0:
        raise InvalidInputError(f"{name} must be positive, got {value!r}")
    return v


def _vec3(value, name: str) -> tuple[float, float, float]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be 3 numbers, got {value!r}") from exc
    if a.shape != (3,):
        raise InvalidInputError(f"{name} must be 3 numbers, got {value!r}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} must be finite, got {value!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _unit(value, name: str) -> tuple[float, float, float]:
    a = np.array(_vec3(value, name))
    n = float(np.linalg.norm(a))
    if not n > 0.0:
        raise InvalidInputError(f"{name} must be a non-zero vector, got {value!r}")
    a /= n
    return (float(a[0]), float(a[1]), float(a[2]))


def _z_to(axis) -> np.ndarray:
    """A rotation taking +z to the unit vector ``axis`` (Rodrigues)."""
    n = np.asarray(axis, np.float64)
    c = float(n[2])
    v = np.array([-n[1], n[0], 0.0])  # z x n
    s2 = float(v @ v)
    if s2 < 1e-30:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / s2)


def rotation_matrix(*, axis=None, angle=None, euler=None, matrix=None, degrees: bool = False) -> np.ndarray:
    """A (3, 3) rotation from exactly one of: axis and angle, Euler angles, a matrix.

    Parameters
    ----------
    axis : (3,) array_like of float, optional
        Rotation axis (any length but zero), with ``angle``.
    angle : float, optional
        Right-handed angle about ``axis``; radians unless ``degrees``.
    euler : (3,) array_like of float, optional
        Angles about x, then y, then z (fixed axes): ``R = Rz @ Ry @ Rx``.
    matrix : (3, 3) array_like of float, optional
        An orthonormal matrix with determinant +1 (checked to 1e-9).
    degrees : bool
        Angles are in degrees.

    Raises
    ------
    InvalidInputError
        If not exactly one form is given, or the matrix is not a rotation.
    """
    forms = [axis is not None or angle is not None, euler is not None, matrix is not None]
    if sum(forms) != 1:
        raise InvalidInputError("give exactly one of axis and angle, euler, matrix")
    k = math.pi / 180.0 if degrees else 1.0
    if forms[0]:
        if axis is None or angle is None:
            raise InvalidInputError("axis and angle go together")
        a = np.array(_unit(axis, "axis"))
        t = _number(angle, "angle") * k
        vx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        return np.eye(3) + math.sin(t) * vx + (1.0 - math.cos(t)) * (vx @ vx)
    if forms[1]:
        ex, ey, ez = (v * k for v in _vec3(euler, "euler"))
        cx, sx, cy, sy, cz, sz = math.cos(ex), math.sin(ex), math.cos(ey), math.sin(ey), math.cos(ez), math.sin(ez)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
        ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
        return rz @ ry @ rx
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"matrix must be 3x3 numbers, got {matrix!r}") from exc
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise InvalidInputError(f"matrix must be 3x3 finite numbers, got shape {m.shape}")
    if not np.allclose(m.T @ m, np.eye(3), rtol=0.0, atol=1e-9) or np.linalg.det(m) <= 0.0:
        raise InvalidInputError("matrix must be a rotation (orthonormal, determinant +1)")
    return m.copy()


def _as_query(xyz) -> tuple[np.ndarray, tuple[int, ...]]:
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise InvalidInputError(f"xyz must be (..., 3) points, got shape {p.shape}")
    return np.ascontiguousarray(p.reshape(-1, 3)), p.shape[:-1]


# --------------------------------------------------------------------------------------
# compiled scenes (flat arrays for the kernels)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Compiled:
    arrays: tuple
    scale: float  # coordinate scale of the scene, world units

    @property
    def n_primitives(self) -> int:
        return int(self.arrays[0].shape[0])


def _surfaces(kind: int, par: np.ndarray, rot: np.ndarray, t: np.ndarray, s: float):
    """Supporting surfaces of one placed primitive: (kind, tag, param(12)) rows.

    ``param = [c (3), a (3), major, radius, patch centre (3), patch radius]``, world
    units; the patch sphere encloses the part of the surface on the primitive.
    """
    out = []

    def add(k, tag, c, a, major, r, pc, pr):
        out.append((k, tag, [*c, *a, major, r, *pc, pr]))

    def hyp(*v):
        return s * math.sqrt(sum(q * q for q in v))

    z3 = np.zeros(3)
    ez = rot[:, 2]
    if kind == _k.SPHERE:
        add(_k.S_SPHERE, 0, t, z3, 0.0, s * par[0], t, s * par[0])
    elif kind in (_k.BOX, _k.ROUNDED_BOX):
        rr = par[3] if kind == _k.ROUNDED_BOX else 0.0
        e = par[:3] - rr
        tag_of = (lambda k: k) if kind == _k.BOX else (lambda k: 0)
        for k in range(3):
            i, j = [q for q in range(3) if q != k]
            for sg in (1.0, -1.0):
                c = t + sg * s * par[k] * rot[:, k]
                add(_k.S_PLANE, tag_of(k), c, sg * rot[:, k], 0.0, 0.0, c, hyp(e[i], e[j]))
        if kind == _k.ROUNDED_BOX:
            for k in range(3):
                i, j = [q for q in range(3) if q != k]
                for si in (1.0, -1.0):
                    for sj in (1.0, -1.0):
                        c = t + s * (si * e[i] * rot[:, i] + sj * e[j] * rot[:, j])
                        add(_k.S_CYLINDER, 0, c, rot[:, k], 0.0, s * rr, c, hyp(e[k], rr))
            for sx in (1.0, -1.0):
                for sy in (1.0, -1.0):
                    for sz in (1.0, -1.0):
                        c = t + s * (sx * e[0] * rot[:, 0] + sy * e[1] * rot[:, 1] + sz * e[2] * rot[:, 2])
                        add(_k.S_SPHERE, 0, c, z3, 0.0, s * rr, c, s * rr)
    elif kind == _k.CYLINDER:
        add(_k.S_CYLINDER, 0, t, ez, 0.0, s * par[0], t, hyp(par[0], par[1]))
        for sg in (1.0, -1.0):
            c = t + sg * s * par[1] * ez
            add(_k.S_PLANE, 1, c, sg * ez, 0.0, 0.0, c, s * par[0])
    elif kind == _k.CAPSULE:
        add(_k.S_CYLINDER, 0, t, ez, 0.0, s * par[0], t, hyp(par[0], par[1]))
        for sg in (1.0, -1.0):
            c = t + sg * s * par[1] * ez
            add(_k.S_SPHERE, 0, c, z3, 0.0, s * par[0], c, s * par[0])
    elif kind == _k.TORUS:
        add(_k.S_TORUS, 0, t, ez, s * par[0], s * par[1], t, s * (par[0] + par[1]))
    else:  # HALF_SPACE
        add(_k.S_PLANE, 0, t, ez, 0.0, 0.0, t, np.inf)
    return out


def _compile(shape: Shape) -> _Compiled:
    prims = []  # (kind, params, rot local->world, t, s)
    prog: list[tuple[int, int]] = []

    def visit(node, rot, t, s):
        if isinstance(node, Transformed):
            r = np.array(node.rotation)
            visit(node.shape, rot @ r, t + s * (rot @ np.array(node.translation)), s * node.scale)
        elif isinstance(node, _Primitive):
            kind, par, r0, t0 = node._placement()
            prog.append((_k.OP_PRIM, len(prims)))
            prims.append((kind, np.asarray(par, np.float64), rot @ r0, t + s * (rot @ t0), s))
        elif isinstance(node, Union | Intersection):
            for c in node.children:
                visit(c, rot, t, s)
            prog.append((_k.OP_MIN if isinstance(node, Union) else _k.OP_MAX, len(node.children)))
        elif isinstance(node, Difference):
            visit(node.base, rot, t, s)
            for c in node.cutters:
                visit(c, rot, t, s)
                prog.append((_k.OP_NEG, 0))
            prog.append((_k.OP_MAX, 1 + len(node.cutters)))
        else:  # pragma: no cover - Shape subclasses are closed
            raise InvalidInputError(f"not a shape: {type(node).__name__}")

    visit(shape, np.eye(3), np.zeros(3), 1.0)
    p = len(prims)
    ptype = np.array([q[0] for q in prims], np.int64)
    pframe = np.zeros((p, 12))
    pscale = np.zeros(p)
    pparam = np.zeros((p, 4))
    stype, sprim, stag, sparam, pstart = [], [], [], [], [0]
    scale = 0.0
    for j, (kind, par, rot, t, s) in enumerate(prims):
        pframe[j, :9] = rot.T.ravel()
        pframe[j, 9:] = t
        pscale[j] = s
        pparam[j, : len(par)] = par
        scale = max(scale, float(np.abs(t).max()) + s * float(np.abs(par).max(initial=0.0)))
        for kk, tag, prm in _surfaces(kind, pparam[j], rot, t, s):
            stype.append(kk)
            sprim.append(j)
            stag.append(tag)
            sparam.append(prm)
        pstart.append(len(stype))
    arrays = (
        ptype,
        np.ascontiguousarray(pframe),
        pscale,
        np.ascontiguousarray(pparam),
        np.array(prog, np.int64).reshape(-1, 2),
        np.array(stype, np.int64),
        np.array(sprim, np.int64),
        np.array(stag, np.int64),
        np.ascontiguousarray(np.array(sparam, np.float64).reshape(-1, 12)),
        np.array(pstart, np.int64),
    )
    return _Compiled(arrays, max(scale, 1e-300))


# --------------------------------------------------------------------------------------
# shapes
# --------------------------------------------------------------------------------------
class Shape:
    """Base class of implicit shapes (immutable values; see the module docstring)."""

    # -- queries ----------------------------------------------------------------------
    @cached_property
    def _compiled(self) -> _Compiled:
        return _compile(self)

    @property
    def is_exact(self) -> bool:
        """True when :meth:`bound` is already the exact distance (one primitive)."""
        return self._compiled.n_primitives == 1

    def bound(self, xyz) -> np.ndarray:
        """CSG min/max bound of the signed distance at (..., 3) world points.

        Returns
        -------
        (...) float64
            Same sign as :meth:`sdf` and never larger in magnitude; equal to it for a
            single primitive. World units, negative inside.
        """
        p, lead = _as_query(xyz)
        out = np.empty(len(p))
        _k.bound_points(p, self._compiled.arrays, out)
        return out.reshape(lead)

    def _exact(self, xyz):
        p, lead = _as_query(xyz)
        c = self._compiled
        scale = max(c.scale, float(np.abs(p).max(initial=0.0)))
        d = np.empty(len(p))
        cp = np.empty((len(p), 3))
        n = np.empty((len(p), 3))
        _k.exact_points(p, np.inf, _EPS_REL * scale, _TOL_REL * scale, scale, c.arrays, d, cp, n)
        return d.reshape(lead), cp.reshape(*lead, 3), n.reshape(*lead, 3)

    def sdf(self, xyz) -> np.ndarray:
        """Exact signed distance to the boundary at (..., 3) world points.

        Returns
        -------
        (...) float64
            World units, negative inside. For CSG, see the module docstring for where
            the value is proven exact; elsewhere it is never below the true distance.
        """
        return self._exact(xyz)[0]

    def closest_point(self, xyz) -> np.ndarray:
        """Nearest boundary point to each of (..., 3) world points; (..., 3) float64."""
        return self._exact(xyz)[1]

    def normal(self, xyz) -> np.ndarray:
        """Outward unit normal (unit gradient of :meth:`sdf`) at (..., 3) points.

        On the medial axis, where the gradient is undefined, one of the nearest
        boundary points decides. Returns (..., 3) float64.
        """
        return self._exact(xyz)[2]

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World axis-aligned ``(lo, hi)`` box containing the solid, or None if unbounded.

        An empty intersection gives ``lo > hi`` on some axis.
        """
        raise NotImplementedError

    # -- construction -----------------------------------------------------------------
    def translated(self, offset) -> Transformed:
        """This shape moved by ``offset`` (3,) world units."""
        return Transformed(self, translation=offset)

    def rotated(self, *, axis=None, angle=None, euler=None, matrix=None, degrees: bool = False) -> Transformed:
        """This shape rotated about the world origin (see :func:`rotation_matrix`)."""
        r = rotation_matrix(axis=axis, angle=angle, euler=euler, matrix=matrix, degrees=degrees)
        return Transformed(self, rotation=r)

    def scaled(self, factor: float) -> Transformed:
        """This shape scaled uniformly about the world origin (distances scale too)."""
        return Transformed(self, scale=factor)

    def __or__(self, other: Shape) -> Union:
        return Union(self, other)

    def __and__(self, other: Shape) -> Intersection:
        return Intersection(self, other)

    def __sub__(self, other: Shape) -> Difference:
        return Difference(self, other)


def _box_bounds(lo_local, hi_local, rot=np.eye(3), t=np.zeros(3), s=1.0):
    lo_local = np.asarray(lo_local, np.float64)
    hi_local = np.asarray(hi_local, np.float64)
    corners = np.array([[(hi_local if (c >> d) & 1 else lo_local)[d] for d in range(3)] for c in range(8)])
    w = s * corners @ np.asarray(rot).T + t
    return w.min(0), w.max(0)


class _Primitive(Shape):
    def _placement(self):
        """(kind, params, rotation local->world (3, 3), translation (3,))."""
        raise NotImplementedError

    def _local_extent(self) -> np.ndarray | None:
        raise NotImplementedError

    def bounds(self):
        e = self._local_extent()
        if e is None:
            return None
        _, _, r, t = self._placement()
        return _box_bounds(-e, e, r, t)


@dataclass(frozen=True)
class Sphere(_Primitive):
    """A ball: ``sdf(x) = |x - center| - radius``.

    Parameters
    ----------
    radius : float
        World units, positive.
    center : (3,) float
    """

    radius: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "center", _vec3(self.center, "center"))

    def _placement(self):
        return _k.SPHERE, [self.radius], np.eye(3), np.array(self.center)

    def _local_extent(self):
        return np.full(3, self.radius)


@dataclass(frozen=True)
class Box(_Primitive):
    """An axis-aligned box (rotate it with :meth:`Shape.rotated`).

    Parameters
    ----------
    size : (3,) float or float
        Edge lengths, world units, positive; a number means a cube.
    center : (3,) float
    """

    size: tuple[float, float, float]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        size = self.size
        if np.ndim(size) == 0:
            size = (size, size, size)
        v = _vec3(size, "size")
        if min(v) <= 0.0:
            raise InvalidInputError(f"size must be positive, got {list(v)}")
        object.__setattr__(self, "size", v)
        object.__setattr__(self, "center", _vec3(self.center, "center"))

    def _placement(self):
        return _k.BOX, [0.5 * s for s in self.size], np.eye(3), np.array(self.center)

    def _local_extent(self):
        return 0.5 * np.array(self.size)


@dataclass(frozen=True)
class RoundedBox(_Primitive):
    """A box with edges and corners rounded by ``radius`` (outer size ``size``).

    Parameters
    ----------
    size : (3,) float or float
        Outer edge lengths, world units.
    radius : float
        Rounding radius, positive, at most half the smallest edge.
    center : (3,) float
    """

    size: tuple[float, float, float]
    radius: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        size = self.size
        if np.ndim(size) == 0:
            size = (size, size, size)
        v = _vec3(size, "size")
        if min(v) <= 0.0:
            raise InvalidInputError(f"size must be positive, got {list(v)}")
        r = _positive(self.radius, "radius")
        if r > 0.5 * min(v):
            raise InvalidInputError(f"radius must be at most half the smallest size ({0.5 * min(v):g}), got {r:g}")
        object.__setattr__(self, "size", v)
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "center", _vec3(self.center, "center"))

    def _placement(self):
        return _k.ROUNDED_BOX, [*(0.5 * s for s in self.size), self.radius], np.eye(3), np.array(self.center)

    def _local_extent(self):
        return 0.5 * np.array(self.size)


@dataclass(frozen=True)
class Cylinder(_Primitive):
    """A capped cylinder.

    Parameters
    ----------
    radius, height : float
        World units, positive; ``height`` is the full length along the axis.
    center : (3,) float
        Midpoint of the axis.
    axis : (3,) float
        Direction of the axis (normalised here).
    """

    radius: float
    height: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self):
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "height", _positive(self.height, "height"))
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        object.__setattr__(self, "axis", _unit(self.axis, "axis"))

    def _placement(self):
        return _k.CYLINDER, [self.radius, 0.5 * self.height], _z_to(self.axis), np.array(self.center)

    def _local_extent(self):
        return np.array([self.radius, self.radius, 0.5 * self.height])


@dataclass(frozen=True)
class Capsule(_Primitive):
    """All points within ``radius`` of the segment from ``a`` to ``b``.

    Parameters
    ----------
    a, b : (3,) float
        End points of the core segment (distinct).
    radius : float
        World units, positive.
    """

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float

    def __post_init__(self):
        a = _vec3(self.a, "a")
        b = _vec3(self.b, "b")
        if a == b:
            raise InvalidInputError("a and b must differ (a capsule of length 0 is a Sphere)")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))

    def _placement(self):
        a, b = np.array(self.a), np.array(self.b)
        d = b - a
        half = 0.5 * float(np.linalg.norm(d))
        return _k.CAPSULE, [self.radius, half], _z_to(d / (2 * half)), 0.5 * (a + b)

    def _local_extent(self):
        half = 0.5 * float(np.linalg.norm(np.subtract(self.b, self.a)))
        return np.array([self.radius, self.radius, half + self.radius])


@dataclass(frozen=True)
class Torus(_Primitive):
    """A ring torus: points within ``minor_radius`` of a circle of ``major_radius``.

    Parameters
    ----------
    major_radius, minor_radius : float
        World units, ``0 < minor_radius < major_radius`` (so the distance is exact).
    center : (3,) float
    axis : (3,) float
        Normal of the circle's plane.
    """

    major_radius: float
    minor_radius: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self):
        big = _positive(self.major_radius, "major_radius")
        small = _positive(self.minor_radius, "minor_radius")
        if small >= big:
            raise InvalidInputError(f"minor_radius must be below major_radius ({big:g}), got {small:g}")
        object.__setattr__(self, "major_radius", big)
        object.__setattr__(self, "minor_radius", small)
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        object.__setattr__(self, "axis", _unit(self.axis, "axis"))

    def _placement(self):
        return _k.TORUS, [self.major_radius, self.minor_radius], _z_to(self.axis), np.array(self.center)

    def _local_extent(self):
        o = self.major_radius + self.minor_radius
        return np.array([o, o, self.minor_radius])


@dataclass(frozen=True, init=False)
class HalfSpace(_Primitive):
    """Points with ``normal . x < offset`` (unbounded: intersect it with something).

    Parameters
    ----------
    normal : (3,) float
        Outward normal of the plane (normalised here; stored as ``plane_normal``, since
        :meth:`Shape.normal` is the query).
    offset : float
        Signed distance of the plane from the origin along the unit normal.
    """

    plane_normal: tuple[float, float, float]
    offset: float

    def __init__(self, normal, offset: float = 0.0):
        object.__setattr__(self, "plane_normal", _unit(normal, "normal"))
        object.__setattr__(self, "offset", _number(offset, "offset"))

    def _placement(self):
        n = np.array(self.plane_normal)
        return _k.HALF_SPACE, [], _z_to(n), self.offset * n

    def _local_extent(self):
        return None


@dataclass(frozen=True)
class Transformed(Shape):
    """``shape`` scaled by ``scale``, then rotated, then translated.

    ``x_world = scale * rotation @ x_shape + translation``; distances scale by ``scale``.

    Parameters
    ----------
    shape : Shape
    rotation : (3, 3) float
        A rotation matrix (orthonormal, determinant +1).
    translation : (3,) float
    scale : float
        Positive.
    """

    shape: Shape
    rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0

    def __post_init__(self):
        if not isinstance(self.shape, Shape):
            raise InvalidInputError(f"shape must be a Shape, got {type(self.shape).__name__}")
        r = rotation_matrix(matrix=self.rotation)
        object.__setattr__(self, "rotation", tuple(tuple(float(v) for v in row) for row in r))
        object.__setattr__(self, "translation", _vec3(self.translation, "translation"))
        object.__setattr__(self, "scale", _positive(self.scale, "scale"))

    def bounds(self):
        b = self.shape.bounds()
        if b is None:
            return None
        if np.any(b[0] > b[1]):
            return b
        return _box_bounds(b[0], b[1], np.array(self.rotation), np.array(self.translation), self.scale)


def _check_children(children, name: str, least: int) -> tuple:
    if len(children) == 1 and isinstance(children[0], list | tuple):
        children = tuple(children[0])
    children = tuple(children)
    if len(children) < least:
        raise InvalidInputError(f"{name} needs at least {least} shape(s), got {len(children)}")
    for c in children:
        if not isinstance(c, Shape):
            raise InvalidInputError(f"{name} takes Shape objects, got {type(c).__name__}")
    return children


def _flattened(cls: type, children) -> tuple:
    """The children of an n-ary ``cls`` node, nested ``cls`` nodes spliced in (``(a | b) | c`` is one union)."""
    kids = []
    for c in _check_children(children, cls.__name__, 1):
        kids.extend(c.children if isinstance(c, cls) else [c])
    return tuple(kids)


@dataclass(frozen=True, init=False)
class Union(Shape):
    """Points in any child: ``Union(a, b, c)`` or ``a | b | c``."""

    children: tuple

    def __init__(self, *children: Shape):
        object.__setattr__(self, "children", _flattened(Union, children))

    def bounds(self):
        bs = [c.bounds() for c in self.children]
        if any(b is None for b in bs):
            return None
        bs = [b for b in bs if not np.any(b[0] > b[1])] or bs[:1]
        return np.min([b[0] for b in bs], 0), np.max([b[1] for b in bs], 0)


@dataclass(frozen=True, init=False)
class Intersection(Shape):
    """Points in every child: ``Intersection(a, b, c)`` or ``a & b & c``."""

    children: tuple

    def __init__(self, *children: Shape):
        object.__setattr__(self, "children", _flattened(Intersection, children))

    def bounds(self):
        bs = [b for b in (c.bounds() for c in self.children) if b is not None]
        if not bs:
            return None
        return np.max([b[0] for b in bs], 0), np.min([b[1] for b in bs], 0)


@dataclass(frozen=True, init=False)
class Difference(Shape):
    """Points in ``base`` and in none of ``cutters``: ``Difference(a, b, c)`` or ``a - b``."""

    base: Shape
    cutters: tuple

    def __init__(self, base: Shape, *cutters: Shape):
        kids = _check_children((base, *cutters), "Difference", 2)
        object.__setattr__(self, "base", kids[0])
        object.__setattr__(self, "cutters", kids[1:])

    def bounds(self):
        return self.base.bounds()

