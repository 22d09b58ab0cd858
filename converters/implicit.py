"""Implicit and parametric shapes to narrow-band level sets: the patent's first source.

Shapes
------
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

Conversion
----------
:func:`implicit_to_sdf` visits nodes top-down from OpenVDB's root nodes (4096^3
voxels) by octree bisection, cull by the bound (:mod:`distmap.converters._band`),
and evaluates only the 8^3 leaves that straddle the band, in parallel (compiled
C++ with OpenMP, :mod:`distmap.converters._kernels.implicit`):
the cost grows with the surface area, not the volume. Band voxels
(``|d| < background``) are active and hold the exact distance (float32); inactive
voxels in leaves hold ``+-background`` by sign; constant inside regions become
inactive tiles of ``-background`` at levels 1, 2 and 3.

Scene files (TOML)
------------------
A scene lists shapes; several top-level ``[[shape]]`` tables are unioned::

    # optional defaults; the call's arguments override them
    voxel_size = 0.02
    half_width = 3.0          # voxels
    interior = "band"         # or "fill"

    [[shape]]
    type = "sphere"
    radius = 1.0
    center = [0.0, 0.0, 0.0]

    [[shape]]                 # CSG: the first child minus the others
    type = "difference"
    translate = [3.0, 0.0, 0.0]
    rotate = { axis = [0.0, 0.0, 1.0], degrees = 30.0 }
    children = [
      { type = "box", size = [2.0, 2.0, 2.0] },
      { use = "hole" },       # a named shape from [defs]
    ]

    [defs.hole]               # named shapes, drawn only where used
    type = "cylinder"
    radius = 0.5
    height = 3.0

Shape tables (``type`` and its keys; vectors are 3 numbers, lengths world units):

==================  ======================================================================
``sphere``          ``radius``; ``center`` = [0, 0, 0]
``box``             ``size`` (edge lengths, 3 numbers or one); ``center``
``rounded_box``     ``size``, ``radius`` (edge rounding, at most half the smallest size);
                    ``center``
``cylinder``        ``radius``, ``height``; ``center``; ``axis`` = [0, 0, 1] (capped)
``capsule``         ``a``, ``b`` (segment end points), ``radius``
``torus``           ``major_radius``, ``minor_radius`` (smaller); ``center``;
                    ``axis`` = [0, 0, 1]
``half_space``      ``normal``; ``offset`` = 0 or ``point``: inside where
                    ``normal . x < offset`` (unbounded: intersect it with a bounded shape)
``union``,          ``children``: a list of shape tables (inline tables or
``intersection``    ``[[shape.children]]`` arrays of tables)
``difference``      ``children``: the first minus all the others (at least two)
``{ use = "N" }``   the shape ``[defs.N]`` (defs may use other defs)
==================  ======================================================================

Any shape table may also carry ``translate`` (3 numbers), ``rotate`` (a table with
``axis`` and ``degrees``, or ``euler_degrees`` = [x, y, z] meaning rotate about x,
then y, then z (fixed axes), or ``matrix``, 3 rows of 3) and ``scale`` (a positive
number); they apply in the order scale, rotate, translate. Unknown keys and types are
errors, which name the file, the table and the key.
"""

from __future__ import annotations

import logging
import math
import os
import time
import tomllib
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property
from pathlib import Path

import numpy as np

from distmap.converters import _band
from distmap.converters._kernels import implicit as _k
from distmap.errors import FormatError, InvalidInputError
from distmap.formats._safe_io import check_input_file
from distmap.formats.grid import LEAF_DIM, Grid, GridClass, GridSet
from distmap.formats.transform import Transform, check_voxel_size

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
    "implicit_to_sdf",
    "Scene",
    "read_scene",
    "load_scene",
    "bounds",
    "convert_file",
]

logger = logging.getLogger(__name__)

# Tolerances relative to the scene's coordinate scale: Newton residuals, and the
# offset of the membership samples either side of a candidate boundary point. Both
# sit orders of magnitude above float64 rounding (1e-16) and below float32 (6e-8).
_TOL_REL = 1e-13
_EPS_REL = 1e-9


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


@dataclass(frozen=True, init=False)
class Union(Shape):
    """Points in any child: ``Union(a, b, c)`` or ``a | b | c``."""

    children: tuple

    def __init__(self, *children: Shape):
        kids = []
        for c in _check_children(children, "Union", 1):
            kids.extend(c.children if isinstance(c, Union) else [c])
        object.__setattr__(self, "children", tuple(kids))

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
        kids = []
        for c in _check_children(children, "Intersection", 1):
            kids.extend(c.children if isinstance(c, Intersection) else [c])
        object.__setattr__(self, "children", tuple(kids))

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


# --------------------------------------------------------------------------------------
# conversion
# --------------------------------------------------------------------------------------
def implicit_to_sdf(
    shape: Shape,
    *,
    voxel_size: float,
    half_width: float = 3.0,
    interior: Interior | str = Interior.BAND,
    name: str = "surface",
    limit_bytes: int = _band.DEFAULT_LIMIT_BYTES,
    ijk_box=None,
) -> Grid:
    """Convert a shape into a narrow-band level set with exact distances.

    Parameters
    ----------
    shape : Shape
        A bounded shape (a half-space must be intersected with something bounded).
    voxel_size : float
        Voxel edge, world units; voxel centres sit at ``voxel_size * ijk``.
    half_width : float
        Band half-width in voxels (OpenVDB's default 3); background is
        ``half_width * voxel_size``.
    interior : Interior or str
        ``"band"`` (inside tiles of ``-background``) or ``"fill"`` (every inside voxel
        active with its exact distance; memory grows with the volume).
    name : str
        Grid name.
    limit_bytes : int
        Refuse conversions whose leaves would need more memory than this.
    ijk_box : ((3,) int, (3,) int), optional
        Convert only the inclusive index box ``(lo, hi)``, on 8^3 leaf boundaries
        (``lo`` a multiple of 8, ``hi + 1`` too): the leaves and inside tiles of the
        whole conversion that lie in the box, bit for bit, so boxes that partition
        space convert in separate processes and stitch into the whole (the batch
        engine does this for assets too large for one worker). Every voxel's value
        and sign come from the shape at that voxel alone, so tiles always agree.

    Returns
    -------
    Grid
        A level set: float32 leaves, active exactly where ``|d| < background`` (and,
        for ``"fill"``, everywhere inside), exact distances at active voxels (see the
        module docstring for CSG), ``+-background`` at inactive voxels by sign,
        inactive inside tiles at levels 1, 2 and 3.

    Raises
    ------
    InvalidInputError
        Bad arguments, or an unbounded shape.
    ResourceLimitError
        If the band would exceed ``limit_bytes``; raised before the leaves are
        allocated.
    """
    if not isinstance(shape, Shape):
        raise InvalidInputError(f"shape must be a Shape, got {type(shape).__name__}")
    h = check_voxel_size(voxel_size)
    hw = _positive(half_width, "half_width")
    try:
        interior = Interior(interior)
    except ValueError as exc:
        valid = ", ".join(repr(m.value) for m in Interior)
        raise InvalidInputError(f"interior must be one of {valid}, got {interior!r}") from exc
    try:
        limit_bytes = int(limit_bytes)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"limit_bytes must be an integer, got {limit_bytes!r}") from exc
    box = shape.bounds()
    if box is None:
        raise InvalidInputError("shape is unbounded (a half-space, or a union with one); intersect it with a bounded shape")
    # The grid stores its background in the leaves' precision (float32); activity is
    # decided against that same value, so |d| < grid.background holds exactly.
    bg = float(np.float32(hw * h))
    transform = Transform.uniform(h)
    meta = {"distmap_source": "implicit", "distmap_interior": interior.value}
    empty = dict(transform=transform, background=bg, grid_class=GridClass.LEVEL_SET, name=name, metadata=meta)
    if np.any(box[0] > box[1]):
        return Grid(np.zeros((0, 3), np.int32), np.zeros((0, 8, 8, 8), np.float32), **empty)
    limit = (1 << 20) * LEAF_DIM - 4096
    # The index range in float first: a huge shape at a tiny voxel overflows int64
    # (and warns) if cast before it is checked. Overflow to inf is what is checked for.
    with np.errstate(over="ignore", invalid="ignore"):
        span = np.concatenate([(np.asarray(box[0], np.float64) - bg) / h, (np.asarray(box[1], np.float64) + bg) / h])
    if not np.all(np.isfinite(span)) or np.abs(span).max() >= limit:
        lo_s = ", ".join(f"{v:.3g}" for v in span[:3])
        hi_s = ", ".join(f"{v:.3g}" for v in span[3:])
        raise InvalidInputError(
            f"the shape spans index [{lo_s}]..[{hi_s}] at voxel size {h:g}, beyond the grid's "
            f"+-{limit} voxels; use a larger voxel size"
        )
    lo, hi = _band.index_box(box[0], box[1], voxel_size=h, pad=bg)
    comp = shape._compiled
    # The tolerances scale with the whole box, clipped or not, so a clipped leaf is
    # evaluated exactly as in the whole conversion.
    scale = max(comp.scale, float(np.abs(np.concatenate([lo, hi])).max()) * h)
    clip = None
    if ijk_box is not None:
        clip = _band.check_ijk_box(ijk_box)
        lo, hi = np.maximum(lo, clip[0]), np.minimum(hi, clip[1])
        if np.any(lo > hi):
            return Grid(np.zeros((0, 3), np.int32), np.zeros((0, 8, 8, 8), np.float32), **empty)
    t0 = time.perf_counter()
    plan = _band.plan_band(
        shape.bound, transform=transform, index_lo=lo, index_hi=hi, reach=bg,
        tile_inside=interior is Interior.BAND, limit_bytes=limit_bytes,
    )
    plan_tiles = (plan.tile_origins, plan.tile_levels)
    if clip is not None:  # root and upper nodes reach past the box: keep their part in it
        plan_tiles = _band.clip_tiles(*plan_tiles, *clip)
    t1 = time.perf_counter()
    n = len(plan.leaf_origins)
    values = np.empty((n, 8, 8, 8), np.float32)
    active = np.empty((n, 8, 8, 8), bool)
    status = np.empty(n, np.int8)
    _k.eval_leaves(
        plan.leaf_origins, h, 0.0, 0.0, 0.0, bg, bg, interior is Interior.FILL, shape.is_exact,
        _EPS_REL * scale, _TOL_REL * scale, scale, comp.arrays,
        values.reshape(n, 512), active.reshape(n, 512), status,
    )
    t2 = time.perf_counter()
    keep = (status == 1) | (status == 3)
    inside_leaves = plan.leaf_origins[status == 2]
    origins = plan.leaf_origins[keep]
    count = _band.compact_leaves(values, active, keep) if n else 0  # a clipped box may hold no leaf
    values = values[:count]
    active = active[:count]
    t_o, t_l = _band.merge_tiles(
        np.concatenate([plan_tiles[0], inside_leaves]),
        np.concatenate([plan_tiles[1], np.ones(len(inside_leaves), np.uint8)]),
    )
    logger.debug(
        "implicit_to_sdf: %d nodes tested in %.3fs, %d leaves evaluated in %.3fs, %d kept, %d tiles",
        plan.nodes_tested, t1 - t0, n, t2 - t1, count, len(t_o),
    )
    return Grid(
        origins, values, active, **empty,
        tile_origins=t_o, tile_levels=t_l, tile_values=np.full(len(t_o), -bg),
        tile_active=np.zeros(len(t_o), bool),
    )


# --------------------------------------------------------------------------------------
# scene files
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    """A scene file's shape and its conversion defaults (None where it sets none)."""

    shape: Shape
    voxel_size: float | None = None
    half_width: float | None = None
    interior: Interior | None = None
    description: str = ""
    path: str = field(default="", compare=False)


_TRANSFORM_KEYS = {"translate", "rotate", "scale"}
_TYPES: dict[str, tuple[set[str], set[str]]] = {
    # type: (required keys, optional keys)
    "sphere": ({"radius"}, {"center"}),
    "box": ({"size"}, {"center"}),
    "rounded_box": ({"size", "radius"}, {"center"}),
    "cylinder": ({"radius", "height"}, {"center", "axis"}),
    "capsule": ({"a", "b", "radius"}, set()),
    "torus": ({"major_radius", "minor_radius"}, {"center", "axis"}),
    "half_space": ({"normal"}, {"offset", "point"}),
    "union": ({"children"}, set()),
    "intersection": ({"children"}, set()),
    "difference": ({"children"}, set()),
}
_PRIMS = {"sphere": Sphere, "box": Box, "rounded_box": RoundedBox, "cylinder": Cylinder,
          "capsule": Capsule, "torus": Torus}
_TOP_KEYS = {"shape", "defs", "voxel_size", "half_width", "interior", "description"}


class _SceneReader:
    def __init__(self, path: Path, defs: dict):
        self.path = path
        self.defs = defs
        self.building: list[str] = []
        self.built: dict[str, Shape] = {}

    def fail(self, where: str, message: str):
        raise FormatError(f"{self.path}: {where}: {message}")

    def vector(self, where, tab, key, *, unit=False, scalar_ok=False):
        v = tab[key]
        if scalar_ok and isinstance(v, int | float) and not isinstance(v, bool):
            v = [v, v, v]
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            self.fail(where, f"key {key!r}: expected 3 numbers, got {v!r}")
        return [float(x) for x in v]

    def number(self, where, tab, key):
        v = tab[key]
        if not isinstance(v, int | float) or isinstance(v, bool):
            self.fail(where, f"key {key!r}: expected a number, got {v!r}")
        return float(v)

    def shape(self, tab, where: str) -> Shape:
        if not isinstance(tab, dict):
            self.fail(where, f"expected a table describing a shape, got {tab!r}")
        if "use" in tab:
            return self.use(tab, where)
        if "type" not in tab:
            self.fail(where, "missing key 'type' (or 'use')")
        kind = tab["type"]
        if kind not in _TYPES:
            self.fail(where, f"key 'type': unknown shape type {kind!r}; valid: {', '.join(sorted(_TYPES))}")
        where = f"{where} ({kind})"
        required, optional = _TYPES[kind]
        for key in sorted(required - tab.keys()):
            self.fail(where, f"missing key {key!r}")
        extra = set(tab) - required - optional - _TRANSFORM_KEYS - {"type"}
        if extra:
            valid = ", ".join(sorted(required | optional | _TRANSFORM_KEYS))
            self.fail(where, f"unknown key {sorted(extra)[0]!r}; valid keys for {kind}: {valid}")
        if kind in ("union", "intersection", "difference"):
            kids = tab["children"]
            if not isinstance(kids, list) or not kids:
                self.fail(where, "key 'children': expected a non-empty list of shape tables")
            least = 2 if kind == "difference" else 1
            if len(kids) < least:
                self.fail(where, f"key 'children': {kind} needs at least {least} shapes, got {len(kids)}")
            shapes = [self.shape(c, f"{where} > children #{i + 1}") for i, c in enumerate(kids)]
            node = {"union": Union, "intersection": Intersection, "difference": Difference}[kind](*shapes)
        else:
            args = {}
            for key in required | optional:
                if key not in tab:
                    continue
                if key in ("center", "axis", "a", "b", "normal", "point"):
                    args[key] = self.vector(where, tab, key)
                elif key == "size":
                    args[key] = self.vector(where, tab, key, scalar_ok=True)
                else:
                    args[key] = self.number(where, tab, key)
            if kind == "half_space":
                if "offset" in args and "point" in args:
                    self.fail(where, "give either 'offset' or 'point', not both")
                if "point" in args:
                    n = np.asarray(args["normal"])
                    nn = float(np.linalg.norm(n))
                    args["offset"] = float(n @ np.asarray(args.pop("point"))) / nn if nn > 0 else 0.0
            node = self.construct(where, HalfSpace if kind == "half_space" else _PRIMS[kind], args)
        return self.transformed(node, tab, where)

    def construct(self, where, cls, args):
        try:
            return cls(**args)
        except InvalidInputError as exc:
            msg = str(exc)
            key = msg.split(" ", 1)[0]
            self.fail(where, f"key {key!r}: {msg}" if key in args else msg)

    def transformed(self, node: Shape, tab: dict, where: str) -> Shape:
        if "scale" in tab:
            s = self.number(where, tab, "scale")
            if not s > 0.0:
                self.fail(where, f"key 'scale': must be positive, got {s!r}")
            node = Transformed(node, scale=s)
        if "rotate" in tab:
            node = Transformed(node, rotation=self.rotation(tab["rotate"], where))
        if "translate" in tab:
            node = Transformed(node, translation=self.vector(where, tab, "translate"))
        return node

    def rotation(self, rot, where: str) -> np.ndarray:
        w = f"{where}, key 'rotate'"
        if not isinstance(rot, dict):
            self.fail(w, f"expected a table such as {{ axis = [0, 0, 1], degrees = 90 }}, got {rot!r}")
        forms = {"axis": {"axis", "degrees"}, "euler_degrees": {"euler_degrees"}, "matrix": {"matrix"}}
        given = [f for f in forms if f in rot]
        if len(given) != 1 or set(rot) - forms[given[0]] or (given[0] == "axis" and "degrees" not in rot):
            self.fail(w, f"expected exactly one of {{axis, degrees}}, {{euler_degrees}}, {{matrix}}; got keys {sorted(rot)}")
        try:
            if given[0] == "axis":
                return rotation_matrix(axis=self.vector(w, rot, "axis"), angle=self.number(w, rot, "degrees"), degrees=True)
            if given[0] == "euler_degrees":
                return rotation_matrix(euler=self.vector(w, rot, "euler_degrees"), degrees=True)
            return rotation_matrix(matrix=rot["matrix"])
        except InvalidInputError as exc:
            self.fail(w, str(exc))

    def use(self, tab: dict, where: str) -> Shape:
        ref = tab["use"]
        extra = set(tab) - {"use"} - _TRANSFORM_KEYS
        if extra:
            self.fail(where, f"unknown key {sorted(extra)[0]!r}; a 'use' table takes only translate, rotate, scale")
        if not isinstance(ref, str) or ref not in self.defs:
            known = ", ".join(sorted(self.defs)) or "none"
            self.fail(where, f"key 'use': no shape named {ref!r} in [defs] (defined: {known})")
        if ref in self.building:
            self.fail(where, f"key 'use': shape {ref!r} uses itself ({' -> '.join([*self.building, ref])})")
        if ref not in self.built:
            self.building.append(ref)
            self.built[ref] = self.shape(self.defs[ref], f"[defs.{ref}]")
            self.building.pop()
        return self.transformed(self.built[ref], tab, f"{where} (use {ref!r})")


def read_scene(path) -> Scene:
    """Read a TOML scene file (format in the module docstring).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    Scene
        The shape (a union of the top-level ``[[shape]]`` tables) and the defaults the
        file sets.

    Raises
    ------
    InvalidInputError
        If the file does not exist.
    FormatError
        If it is not TOML, or a table is wrong; the message names the file, the table
        and the key.
    """
    p = Path(os.fspath(path))
    check_input_file(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: not a valid TOML file: {exc}") from exc
    extra = set(data) - _TOP_KEYS
    if extra:
        raise FormatError(f"{p}: unknown top-level key {sorted(extra)[0]!r}; valid: {', '.join(sorted(_TOP_KEYS))}")
    defs = data.get("defs", {})
    if not isinstance(defs, dict):
        raise FormatError(f"{p}: key 'defs': expected tables [defs.NAME], got {defs!r}")
    shapes = data.get("shape")
    if shapes is None:
        raise FormatError(f"{p}: no [[shape]] tables; a scene needs at least one")
    if not isinstance(shapes, list):
        raise FormatError(f"{p}: key 'shape': expected [[shape]] tables (an array of tables), got a {type(shapes).__name__}")
    reader = _SceneReader(p, defs)
    built = [reader.shape(t, f"[[shape]] #{i + 1}") for i, t in enumerate(shapes)]
    shape = built[0] if len(built) == 1 else Union(*built)
    kw = {}
    for key in ("voxel_size", "half_width"):
        if key in data:
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise FormatError(f"{p}: key {key!r}: expected a positive number, got {v!r}")
            kw[key] = float(v)
    if "interior" in data:
        try:
            kw["interior"] = Interior(data["interior"])
        except ValueError:
            valid = ", ".join(repr(m.value) for m in Interior)
            raise FormatError(f"{p}: key 'interior': expected one of {valid}, got {data['interior']!r}") from None
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise FormatError(f"{p}: key 'description': expected a string, got {desc!r}")
    return Scene(shape, description=desc, path=str(p), **kw)


def load_scene(path) -> Shape:
    """The shape of a TOML scene file (see :func:`read_scene`)."""
    return read_scene(path).shape


def bounds(path) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box ``(lo, hi)`` of a scene file's shape (what ``resolution`` divides).

    Raises
    ------
    InvalidInputError
        If the shape is unbounded or empty.
    """
    box = read_scene(path).shape.bounds()
    if box is None or np.any(box[0] > box[1]):
        raise InvalidInputError(f"{path}: the scene's shape is unbounded or empty")
    return box[0], box[1]


def convert_file(path, *, voxel_size=None, half_width=None, interior=None, resolution=None,
                 ijk_box=None) -> GridSet:
    """Convert a TOML scene file into a grid set with one ``surface`` level set.

    Parameters
    ----------
    path : str or os.PathLike
    voxel_size : float, optional
        Voxel edge, world units. Precedence: this, else ``resolution``, else the
        scene's ``voxel_size``; one of them is required.
    half_width : float, optional
        Band half-width in voxels; overrides the scene's (default 3).
    interior : Interior or str, optional
        Overrides the scene's (default ``"band"``).
    resolution : int, optional
        Voxels across the largest extent of the shape's bounding box, when no
        ``voxel_size`` is given.
    ijk_box : ((3,) int, (3,) int), optional
        Convert only this leaf-aligned index box (see :func:`implicit_to_sdf`).

    Raises
    ------
    InvalidInputError, FormatError
        Bad arguments or a bad scene (the message names the file).
    ResourceLimitError
        If the band would not fit the memory limit.
    """
    scene = read_scene(path)
    vs = voxel_size
    if vs is None and resolution is not None:
        if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer) or resolution < 1:
            raise InvalidInputError(f"resolution must be a positive int, got {resolution!r}")
        box = scene.shape.bounds()
        if box is None or np.any(box[0] > box[1]):
            raise InvalidInputError(f"{path}: resolution needs a bounded, non-empty shape; give a voxel size")
        vs = float(np.max(box[1] - box[0])) / int(resolution)
    if vs is None:
        vs = scene.voxel_size
    if vs is None:
        raise InvalidInputError(f"{path}: no voxel size; pass one (--voxel-size) or set voxel_size in the scene")
    hw = half_width if half_width is not None else (scene.half_width or 3.0)
    inter = interior if interior is not None else (scene.interior or Interior.BAND)
    grid = implicit_to_sdf(scene.shape, voxel_size=vs, half_width=hw, interior=inter, ijk_box=ijk_box)
    meta = {"source": Path(path).name}
    if scene.description:
        meta["description"] = scene.description
    return GridSet([grid], metadata=meta)
