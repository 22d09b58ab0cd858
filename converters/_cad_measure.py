"""How far a CAD tessellation deviates from the exact surface, and how curved the faces are.

The chordal deviation reached by a tessellation is measured per face: closed forms
for planes, spheres, cylinders, cones and tori (:func:`analytic_surface_distance`,
:func:`analytic_triangle_deviation`, a barycentric lattice on cones and tori through
:mod:`distmap.converters._kernels.cad_deviation`), and projections of triangle
centroids and edge midpoints onto free-form surfaces (:func:`_uv_deviation`; a B-spline
face's surface points all come from one kernel call on its poles and knots,
:class:`_BSpline`).
:func:`_curvature_sum` samples ``|k1| + |k2|`` on a face for the voxel part of the
error budget. :mod:`distmap.converters._cad_mesh` meshes and calls these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepLProp import BRepLProp_SLProps
from OCP.GeomAbs import GeomAbs_SurfaceType
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
from OCP.ShapeAnalysis import ShapeAnalysis_Surface
from OCP.TopLoc import TopLoc_Location

from distmap.converters._kernels import cad_deviation as _kdev

__all__ = ["analytic_surface_distance", "analytic_triangle_deviation"]

#: Surfaces :func:`analytic_triangle_deviation` measures besides planes.
_ELEMENTARY = frozenset((GeomAbs_SurfaceType.GeomAbs_Sphere, GeomAbs_SurfaceType.GeomAbs_Cylinder,
                         GeomAbs_SurfaceType.GeomAbs_Cone, GeomAbs_SurfaceType.GeomAbs_Torus))


def _axis_frame(ax3) -> tuple[np.ndarray, np.ndarray]:
    return np.array(ax3.Location().Coord()), np.array(ax3.Direction().Coord())


def analytic_surface_distance(surf: BRepAdaptor_Surface, points: np.ndarray) -> np.ndarray | None:
    """Distance from (M, 3) points to the untrimmed elementary surface of a face, or None.

    Closed forms for planes, cylinders, cones, spheres and tori (the adaptor
    applies the face's location); None for free-form surfaces. Near a face, the
    untrimmed surface's nearest point is the face's, which is what a chordal
    deviation measures.
    """
    kind = surf.GetType()
    p = np.asarray(points, dtype=np.float64)
    if kind == GeomAbs_SurfaceType.GeomAbs_Plane:
        o, n = _axis_frame(surf.Plane().Position())
        return np.abs((p - o) @ n)
    if kind == GeomAbs_SurfaceType.GeomAbs_Sphere:
        sph = surf.Sphere()
        return np.abs(np.linalg.norm(p - np.array(sph.Location().Coord()), axis=1) - sph.Radius())
    if kind in (GeomAbs_SurfaceType.GeomAbs_Cylinder, GeomAbs_SurfaceType.GeomAbs_Cone,
                GeomAbs_SurfaceType.GeomAbs_Torus):
        prim = {GeomAbs_SurfaceType.GeomAbs_Cylinder: surf.Cylinder,
                GeomAbs_SurfaceType.GeomAbs_Cone: surf.Cone,
                GeomAbs_SurfaceType.GeomAbs_Torus: surf.Torus}[kind]()
        o, d = _axis_frame(prim.Position())
        rel = p - o
        z = rel @ d
        rho = np.linalg.norm(rel - z[:, None] * d, axis=1)
        if kind == GeomAbs_SurfaceType.GeomAbs_Cylinder:
            return np.abs(rho - prim.Radius())
        if kind == GeomAbs_SurfaceType.GeomAbs_Cone:
            # In the (rho, z) half-plane the cone is two generator lines, one per
            # nappe: through (R0, 0) along (sin a, cos a), and its mirror image.
            a = prim.SemiAngle()
            r0 = prim.RefRadius()
            return np.minimum(np.abs((rho - r0) * np.cos(a) - z * np.sin(a)),
                              np.abs((rho + r0) * np.cos(a) + z * np.sin(a)))
        # Two generator circles meet the half-plane: the tube at this azimuth and,
        # for spindle tori (minor radius > major), the one from the opposite side.
        big, small = prim.MajorRadius(), prim.MinorRadius()
        return np.minimum(np.abs(np.hypot(rho - big, z) - small), np.abs(np.hypot(rho + big, z) - small))
    return None


def _cross(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (T, 3) arrays (np.cross's axis handling costs more than the arithmetic here)."""
    out = np.empty(np.broadcast_shapes(u.shape, w.shape))
    out[:, 0] = u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]
    out[:, 1] = u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]
    out[:, 2] = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    return out


def _nearest_on_triangles(p0: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance from a point ``p0`` (3,) (or one per triangle, (T, 3)) to each triangle ``(a, b, c)`` (T, 3), (T,).

    The nearest point is the foot of the perpendicular on the plane when it falls
    inside the triangle, else on an edge. Degenerate triangles (zero area: a
    cylinder triangle seen along the axis) are the union of their edges.
    """
    def seg(q, s0, s1):
        d = s1 - s0
        dd = np.einsum("ij,ij->i", d, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.clip(np.where(dd > 0, np.einsum("ij,ij->i", q - s0, d) / dd, 0.0), 0.0, 1.0)
        return np.linalg.norm(q - (s0 + u[:, None] * d), axis=1)

    q = np.broadcast_to(p0, a.shape)
    best = np.minimum(np.minimum(seg(q, a, b), seg(q, b, c)), seg(q, c, a))
    n = _cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 1e-14 * np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-300)
    nu = np.where(ok[:, None], n / np.where(ok, nn, 1.0)[:, None], 0.0)
    h = np.einsum("ij,ij->i", q - a, nu)
    f = q - h[:, None] * nu
    # Inside when f is on the inner side of all three edges.
    inside = ok.copy()
    for s0, s1 in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", _cross(s1 - s0, f - s0), nu) >= 0
    return np.where(inside, np.abs(h), best)


#: Barycentric samples per triangle for cones and tori: the order-8 lattice without its
#: corners (42 points; on the tori of ``occt_screw.step`` within 0.6% of an order-24
#: lattice's maximum, where centroids and edge midpoints were 3% low).
_LATTICE = np.array([(i, j, 8 - i - j) for i in range(9) for j in range(9 - i)
                     if max(i, j, 8 - i - j) < 8], dtype=np.float64) / 8.0
_LATTICE_CENTROID = np.vstack([_LATTICE, [1 / 3, 1 / 3, 1 / 3]])


def analytic_triangle_deviation(surf: BRepAdaptor_Surface, v: np.ndarray, t: np.ndarray) -> float | None:
    """Largest distance from a face's triangles to its elementary surface, or None for free-form faces.

    Nodes lie on the surface. Spheres and cylinders bound convex sets, so every
    triangle lies inside and its deviation is ``r`` minus the distance from the
    centre (the axis) to the triangle: exact (:func:`_nearest_on_triangles`).
    Planes: exact. Cones and tori: the closed-form distance at the 42 points of
    an order-8 barycentric lattice per triangle and the centroid (sampled, so
    slightly low; centroids and edge midpoints alone missed 0.4% of the true
    maximum on a sphere and 3% on a torus).
    """
    kind = surf.GetType()
    if kind == GeomAbs_SurfaceType.GeomAbs_Plane:
        o, n = _axis_frame(surf.Plane().Position())
        return float(np.abs((v - o) @ n).max()) if len(v) else 0.0
    if kind not in _ELEMENTARY:
        return None  # before gathering corners: free-form faces are most of an IGES model's
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    if kind == GeomAbs_SurfaceType.GeomAbs_Sphere:
        sph = surf.Sphere()
        centre = np.array(sph.Location().Coord())
        return float(np.max(np.abs(sph.Radius() - _nearest_on_triangles(centre, a, b, c)))) if len(t) else 0.0
    if kind == GeomAbs_SurfaceType.GeomAbs_Cylinder:
        cyl = surf.Cylinder()
        o, d = _axis_frame(cyl.Position())

        def flat(x):
            return x - ((x - o) @ d)[:, None] * d

        return float(np.max(np.abs(cyl.Radius() - _nearest_on_triangles(o, flat(a), flat(b), flat(c))))) \
            if len(t) else 0.0
    w = _LATTICE_CENTROID
    pts = (w[:, 0, None, None] * a[None] + w[:, 1, None, None] * b[None] + w[:, 2, None, None] * c[None]).reshape(-1, 3)
    d = analytic_surface_distance(surf, pts)
    return float(d.max()) if len(d) else 0.0


def _owner_max(values: np.ndarray, owner: np.ndarray, owners: int) -> np.ndarray:
    """Maximum of ``values`` (n,) per owner (n,) int, (owners,) float64, 0 where none.

    Per run of equal owners first (the faces come body by body), then per owner.
    """
    out = np.zeros(owners)
    if len(values):
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        np.maximum.at(out, owner[starts], np.maximum.reduceat(values, starts))
    return out


def _round_deviation(faces: list, owners: int) -> np.ndarray:
    """:func:`analytic_triangle_deviation` of many sphere and cylinder faces in one vectorised pass.

    ``faces``: ``(owner, point, axis, radius, v, t)`` per face (the owner a
    body's index), ``axis`` None for a sphere (``point`` its centre), else the
    cylinder's axis through ``point``. Per triangle the arithmetic is that of
    the per-face function; the maximum per owner is returned, (owners,) (0 for
    none).
    """
    if not faces:
        return np.zeros(owners)
    a, b, c, p0, r, own = [], [], [], [], [], []
    for k, point, axis, radius, v, t in faces:
        ta, tb, tc = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        if axis is not None:
            ta, tb, tc = (x - ((x - point) @ axis)[:, None] * axis for x in (ta, tb, tc))
        a.append(ta)
        b.append(tb)
        c.append(tc)
        p0.append(np.broadcast_to(point, ta.shape))
        r.append(np.full(len(t), radius))
        own.append(np.full(len(t), k))
    near = _nearest_on_triangles(np.concatenate(p0), np.concatenate(a), np.concatenate(b), np.concatenate(c))
    return _owner_max(np.abs(np.concatenate(r) - near), np.concatenate(own), owners)


def _lattice_deviation(faces: list, owners: int) -> np.ndarray:
    """:func:`analytic_triangle_deviation` of many cone and torus faces in one vectorised pass.

    ``faces``: ``(owner, is_cone, origin, axis, p, q, v, t)`` per face (the
    owner a body's index), ``p, q`` the semi-angle and reference radius of a cone,
    the major and minor radius of a torus. The same samples (the order-8
    lattice and the centroid) and closed forms as
    :func:`analytic_surface_distance`, in one kernel
    (:func:`~distmap.converters._kernels.cad_deviation.lattice_deviation`:
    Motor's 5583 cone and torus triangles took 13 ms in numpy). The maximum
    per owner is returned, (owners,) (0 for none).
    """
    if not faces:
        return np.zeros(owners)
    zs, qs, cone, p1, p2, own = [], [], [], [], [], []
    for k, is_cone, o, d, p, q, v, t in faces:
        rel = v - o
        z = rel @ d
        off = rel - z[:, None] * d
        zs.append(z[t])  # (T, 3) heights of the corners
        qs.append(off[t])  # (T, 3, 3) offsets of the corners from the axis
        cone.append(np.full(len(t), is_cone))
        p1.append(np.full(len(t), p))
        p2.append(np.full(len(t), q))
        own.append(np.full(len(t), k))
    dev = _kdev.lattice_deviation(np.concatenate(zs), np.concatenate(qs), np.concatenate(cone),
                                  np.concatenate(p1), np.concatenate(p2), _LATTICE_CENTROID)
    return _owner_max(dev, np.concatenate(own), owners)


@dataclass(frozen=True)
class _BSpline:
    """A face's B-spline surface as arrays, for many parameters in one kernel call.

    ``period_u``, ``period_v``: ``(first, period)`` of a periodic direction (its
    parameters are wrapped into ``[first, first + period)``), else None.
    """

    poles: np.ndarray  # (NU, NV, 3)
    weights: np.ndarray  # (NU, NV), or (0, 0) for a polynomial surface
    u_knots: np.ndarray
    v_knots: np.ndarray
    p: int
    q: int
    period_u: tuple[float, float] | None
    period_v: tuple[float, float] | None

    def points(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(M, 3): ``S(u[i], v[i])``."""
        u, v = (np.ascontiguousarray(t, dtype=np.float64) for t in (u, v))
        if self.period_u is not None:
            u = self.period_u[0] + np.mod(u - self.period_u[0], self.period_u[1])
        if self.period_v is not None:
            v = self.period_v[0] + np.mod(v - self.period_v[0], self.period_v[1])
        return _kdev.bspline_points(self.poles, self.weights, self.u_knots, self.v_knots, self.p, self.q, u, v)


def _bspline_of(surf: BRepAdaptor_Surface) -> _BSpline | None:
    """A face's B-spline surface (its location applied) as arrays, or None for another kind.

    Read once per face (about 0.1 ms from Python), so that its points come from one
    kernel call rather than one ``Adaptor3d_Surface::Value`` call (about 2-3 us) each.
    A periodic direction is taken in its non-periodic form (``SetUNotPeriodic``, the
    same surface over one period, on a copy) with its parameters wrapped.
    """
    if surf.GetType() != GeomAbs_SurfaceType.GeomAbs_BSplineSurface:
        return None
    b = surf.BSpline()  # a transformed copy where the face has a location, else the face's own
    period_u = period_v = None
    if b.IsUPeriodic() or b.IsVPeriodic():
        u1, _, v1, _ = b.Bounds()
        periodic_u, periodic_v = b.IsUPeriodic(), b.IsVPeriodic()
        b = b.Copy()
        if periodic_u:
            period_u = (u1, b.UPeriod())
            b.SetUNotPeriodic()
        if periodic_v:
            period_v = (v1, b.VPeriod())
            b.SetVNotPeriodic()
    nu, nv = b.NbUPoles(), b.NbVPoles()
    pole = b.Pole
    poles = np.array([[pole(i, j).Coord() for j in range(1, nv + 1)] for i in range(1, nu + 1)], dtype=np.float64)
    weights = np.zeros((0, 0))
    if b.IsURational() or b.IsVRational():
        weight = b.Weight
        weights = np.array([[weight(i, j) for j in range(1, nv + 1)] for i in range(1, nu + 1)], dtype=np.float64)

    def sequence(arr) -> np.ndarray:
        return np.array([arr.Value(i) for i in range(arr.Lower(), arr.Upper() + 1)], dtype=np.float64)

    return _BSpline(poles, weights, sequence(b.UKnotSequence()), sequence(b.VKnotSequence()), b.UDegree(),
                    b.VDegree(), period_u, period_v)


def _uv_samples(face, tri, v: np.ndarray, t: np.ndarray, *, uv: np.ndarray | None = None):
    """A face's samples for :func:`_uv_deviation`: ``(p3, p2, bound)``, or a float when no projection is needed.

    ``p3`` (M, 3): triangle centroids, then edge midpoints (each edge once);
    ``p2`` (M, 2): their UV images (the same barycentric weights in the UV nodes);
    ``bound`` (M,): ``|S(p2) - p3|``, an upper bound of each sample's distance
    to the surface (``S(p2)`` is a point of it). Elementary surfaces give their
    closed-form maximum (:func:`analytic_surface_distance`), a face without UV
    nodes BRepMesh's figure. ``uv`` (n, 2): the UV nodes, when the caller has them.
    """
    third = 1 / 3
    # Each edge inside the face is shared by two triangles: its midpoint is
    # sampled once (about 2.5 samples per triangle instead of 4; the same points).
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    key = np.unique(e[:, 0] * (int(e.max(initial=0)) + 1) + e[:, 1], return_index=True)[1]
    e0, e1 = e[key, 0], e[key, 1]

    def samples(x):
        return np.concatenate([third * x[t[:, 0]] + third * x[t[:, 1]] + third * x[t[:, 2]], 0.5 * x[e0] + 0.5 * x[e1]])

    surf = BRepAdaptor_Surface(face)
    p3 = samples(v)
    exact = analytic_surface_distance(surf, p3)
    if exact is not None:
        return float(exact.max())
    if not tri.HasUVNodes():
        return float(tri.Deflection())
    if uv is None:
        uv = np.array([tri.UVNode(i).Coord() for i in range(1, tri.NbNodes() + 1)], dtype=np.float64)
    p2 = samples(uv)
    spline = _bspline_of(surf)
    if spline is not None:
        s3 = spline.points(p2[:, 0], p2[:, 1])
    else:
        value = surf.Value
        # Python floats, not numpy rows: unpacking a row into scalars costs more than the evaluation.
        s3 = np.array([value(a, b).Coord() for a, b in p2.tolist()])
    return p3, p2, np.sqrt(((s3 - p3) ** 2).sum(1))


def _uv_deviation(faces: list, *, floor: float = 0.0, max_projections: int = 256) -> float:
    """Largest distance from triangle centroids and edge midpoints to their faces' surfaces.

    ``faces``: ``(face, tri, v, t)`` per face, optionally with the UV nodes
    ``(face, tri, v, t, uv)``. On free-form surfaces each
    sample's UV bound (:func:`_uv_samples`) is loose where the parametrisation
    is uneven (sphere poles; 25x the exact distance in the median on
    ``occt_shell1_open.brep``). Samples are taken in order of decreasing UV
    bound, over all faces at once, until no remaining bound can beat the
    largest distance found (branch and bound). Each is first bounded again from
    one Gauss-Newton step off its UV image (another surface point, so another
    upper bound, usually close to the exact distance), and only if that does
    not dismiss it is it projected exactly
    (``ShapeAnalysis_Surface::NextValueOfUV``, about 45 us each from Python).
    After ``max_projections`` projections per face on average, the largest
    remaining bound is returned, which is still an upper bound for every
    sample.

    Used where BRepMesh's own figure exceeds the request: that figure is
    sometimes far too pessimistic (100x on a B-spline patch of
    ``occt_shell1_open.brep``) and sometimes right (2x on a torus).

    ``floor``: a deviation already reached elsewhere (the caller's maximum over
    the other faces). Samples bounded by it are not examined, since they
    cannot raise that maximum, so the result ``r`` is only promised to satisfy
    ``max(r, floor) == max(deviation, floor)`` (exact for ``floor=0``).

    Projections on ``occt_shell1_open.brep`` at 64 voxels (63 faces, 8952
    samples), the maximum the same each time: face by face without a floor
    3267; with the other faces' maximum as floor 872; with the Newton-step
    bound 2 (at 256 voxels 7445 and 0).
    """
    best = 0.0
    bounds, owner, p3s, p2s, per_face = [], [], [], [], []
    for face, tri, v, t, *uv in faces:
        got = _uv_samples(face, tri, v, t, uv=uv[0] if uv else None)
        if isinstance(got, float):
            best = max(best, got)
            continue
        p3, p2, bound = got
        bounds.append(bound)
        owner.append(np.full(len(bound), len(per_face)))
        p3s.append(p3)
        p2s.append(p2)
        per_face.append(face)
    if not bounds:
        return best
    bound = np.concatenate(bounds)
    owner = np.concatenate(owner)
    p3 = np.concatenate(p3s)
    p2 = np.concatenate(p2s)
    cand = np.flatnonzero(bound > max(best, floor))
    order = cand[np.argsort(-bound[cand], kind="stable")]
    cap = max_projections * len(per_face)
    tools: dict[int, tuple] = {}
    pnt, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    projected = 0
    for k in order.tolist():
        floor_k = max(best, floor)
        if bound[k] <= floor_k:
            break
        if projected == cap:
            # Every sample left is bounded by its UV figure: still an upper bound.
            return max(best, float(bound[k]))
        f = int(owner[k])
        if f not in tools:
            loc = TopLoc_Location()
            geom = BRep_Tool.Surface_s(per_face[f], loc)
            surf = BRepAdaptor_Surface(per_face[f])
            box = (surf.FirstUParameter(), surf.LastUParameter(), surf.FirstVParameter(), surf.LastVParameter())
            tools[f] = (ShapeAnalysis_Surface(geom), loc.Transformation().Inverted(), surf, box)
        analysis, inv, surf, box = tools[f]
        x, y, z = p3[k].tolist()
        u, w = p2[k].tolist()
        # A tighter bound first: one Gauss-Newton step from the UV image, kept
        # in the face's UV box, gives another surface point, so its distance is
        # an upper bound too and usually close to the exact one (the UV bound
        # is 25x the exact distance in the median on occt_shell1_open.brep).
        # Only samples it cannot dismiss are projected exactly.
        surf.D1(u, w, pnt, du, dv)
        sx, sy, sz = pnt.Coord()
        ax, ay, az = du.Coord()
        bx, by, bz = dv.Coord()
        rx, ry, rz = x - sx, y - sy, z - sz
        aa, ab, bb = ax * ax + ay * ay + az * az, ax * bx + ay * by + az * bz, bx * bx + by * by + bz * bz
        det = aa * bb - ab * ab
        if det > 1e-300:
            ar, br = ax * rx + ay * ry + az * rz, bx * rx + by * ry + bz * rz
            u1 = min(max(u + (bb * ar - ab * br) / det, box[0]), box[1])
            w1 = min(max(w + (aa * br - ab * ar) / det, box[2]), box[3])
            qx, qy, qz = surf.Value(u1, w1).Coord()
            if math.sqrt((qx - x) ** 2 + (qy - y) ** 2 + (qz - z) ** 2) <= floor_k:
                continue
        projected += 1
        q = gp_Pnt(x, y, z).Transformed(inv)
        analysis.NextValueOfUV(gp_Pnt2d(u, w), q, 1e-12, -1.0)
        best = max(best, min(float(analysis.Gap()), float(bound[k])))
    return best


def _curvature_sum(face, tri, v: np.ndarray, probes: int = 64, surf: BRepAdaptor_Surface | None = None,
                   enough: float = math.inf) -> float:
    """Largest ``|k1| + |k2|`` (principal curvatures, 1/model units) on a meshed face.

    Elementary surfaces in closed form at every node ``v`` (planes 0, cylinders
    ``1/r``, spheres ``2/r``, cones ``cos(a)/rho`` with ``rho`` the distance to the
    axis, tori ``1/r + |rho - R| / (r rho)``): exact and vectorised, where
    ``BRepLProp`` probes cost about 20 us each from Python. Other surfaces:
    ``BRepLProp_SLProps`` at up to ``probes`` nodes, stopping at the first
    that reaches ``enough`` (what the caller needs to know; the value returned
    is then that probe's). ``surf``: the face's adaptor, when the caller has
    one.
    """
    if surf is None:
        surf = BRepAdaptor_Surface(face)
    kind = surf.GetType()
    if kind == GeomAbs_SurfaceType.GeomAbs_Plane:
        return 0.0
    if kind == GeomAbs_SurfaceType.GeomAbs_Cylinder:
        return 1.0 / surf.Cylinder().Radius()
    if kind == GeomAbs_SurfaceType.GeomAbs_Sphere:
        return 2.0 / surf.Sphere().Radius()
    if kind in (GeomAbs_SurfaceType.GeomAbs_Cone, GeomAbs_SurfaceType.GeomAbs_Torus) and len(v):
        prim = surf.Cone() if kind == GeomAbs_SurfaceType.GeomAbs_Cone else surf.Torus()
        o, d = _axis_frame(prim.Position())
        rel = v - o
        z = rel @ d
        rho = np.linalg.norm(rel - z[:, None] * d, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            if kind == GeomAbs_SurfaceType.GeomAbs_Cone:
                k = math.cos(prim.SemiAngle()) / rho
            else:
                # With R + r cos(phi) the signed distance to the axis, the
                # curvatures are 1/r and cos(phi) / (R + r cos(phi)). A spindle
                # torus (r > R) has nodes on the generator circle of the opposite
                # azimuth too, where that signed distance is -rho.
                big, small = prim.MajorRadius(), prim.MinorRadius()
                far = np.abs(np.hypot(rho + big, z) - small) < np.abs(np.hypot(rho - big, z) - small)
                k = 1.0 / small + np.where(far, rho + big, np.abs(rho - big)) / (small * rho)
        # A node on the axis (cone apex, spindle torus) has no finite curvature:
        # the cap of the voxel part takes over there.
        return float(np.max(np.where(np.isfinite(k), k, np.inf)))
    if not tri.HasUVNodes():
        return 0.0
    n = tri.NbNodes()
    worst = 0.0
    props = BRepLProp_SLProps(surf, 2, 1e-9)
    # Bound methods and Python ints hoisted: the probes are Python calls, about
    # as many as the C++ work they do.
    uv_node, at, defined = tri.UVNode, props.SetParameters, props.IsCurvatureDefined
    k_max, k_min = props.MaxCurvature, props.MinCurvature
    for i in sorted(set(np.linspace(1, n, min(n, probes)).astype(int).tolist())):
        at(*uv_node(i).Coord())
        if defined():
            worst = max(worst, abs(k_max()) + abs(k_min()))
            if worst >= enough:
                break
    return float(worst)
