"""Tessellate CAD bodies with an absolute chordal deflection.

``BRepMesh_IncrementalMesh`` with absolute linear deflection, angular deflection
``angle`` (radians), in parallel, and ``ForceFaceDeflection`` (see :func:`_mesh_copy`). Unlike
build123d's ``tessellate(tolerance)`` (relative to the shape size, and a no-op on a
shape that already has a triangulation), every call meshes a fresh topological copy
(``BRepBuilderAPI_Copy``, geometry shared, no mesh copied), so the result never
depends on an earlier, coarser or finer triangulation.

BRepMesh aims at the requested deflection but does not guarantee it, and what it
reaches is not monotone in the request. The deviation reached is measured per face
(BRepMesh's ``Poly_Triangulation::Deflection()`` figure, replaced by the distance of
triangle centroids and edge midpoints to the surface where that figure exceeds the
request) and its maximum is what the error budget states. A body over 1.5x the
request is meshed once more at a coarser request and the better pass kept; one
still over 2.5x is refined in proportion (:func:`tessellate_bodies`).

Face ids are ``TopExp::MapShapes`` order within each body, offset by the face
counts of the bodies before it; the copy keeps that order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.BRepBuilderAPI import BRepBuilderAPI_Copy
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepLProp import BRepLProp_SLProps
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.GeomAbs import GeomAbs_SurfaceType
from OCP.gp import gp_Pnt, gp_Pnt2d
from OCP.IMeshTools import IMeshTools_Parameters
from OCP.ShapeAnalysis import ShapeAnalysis_Surface
from OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as AncestorMap
from OCP.TopAbs import TopAbs_Orientation, TopAbs_ShapeEnum
from OCP.TopExp import TopExp
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Compound, TopoDS_Iterator
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from distmap.converters._cad_occt import ShapeMap, indexed, quiet, shape_list
from distmap.converters._cad_topology import CadBody

__all__ = ["CadMesh", "tessellate_bodies"]

_FACE = TopAbs_ShapeEnum.TopAbs_FACE
_EDGE = TopAbs_ShapeEnum.TopAbs_EDGE


@dataclass(frozen=True, eq=False)
class CadMesh:
    """A triangle mesh of CAD bodies, traced back to B-rep faces.

    Attributes
    ----------
    vertices : (V, 3) float64
        Model units; nodes lie on the exact surface (BRepMesh places them there).
    triangles : (T, 3) int32
        Counter-clockwise seen from outside for solids (face orientation applied).
    face_ids : (T,) int32
        Global B-rep face id of each triangle.
    body_ids : (T,) int32
        Body index of each triangle.
    face_offsets : (B + 1,) int64
        Body ``b`` owns face ids ``face_offsets[b]:face_offsets[b + 1]``.
    deflection : float
        Requested absolute chordal deflection, model units.
    angle : float
        Angular deflection, radians.
    achieved_deflection : float
        Largest deflection reached on any face, model units: the tessellation part
        of the error budget (BRepMesh's figure, measured where it exceeds the
        request).
    curvature : float
        Largest ``|k1| + |k2|`` (sum of absolute principal curvatures, 1/model
        units) sampled at the nodes: what the voxel part of the budget needs.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    face_ids: np.ndarray
    body_ids: np.ndarray
    face_offsets: np.ndarray
    deflection: float
    angle: float
    achieved_deflection: float
    curvature: float = 0.0

    @property
    def triangle_count(self) -> int:
        return int(self.triangles.shape[0])


def _mesh_copy(shape, deflection: float, angle: float):
    copy = BRepBuilderAPI_Copy(shape, False, False).Shape()
    params = IMeshTools_Parameters()
    params.Deflection = deflection
    params.Angle = angle
    params.Relative = False
    params.InParallel = True
    # By default a face's deflection is raised to that of its boundary edges,
    # which IGES edge tolerances make coarse (a bearing face reached 9x the
    # request); forcing it keeps every face at the requested deflection.
    params.ForceFaceDeflection = True
    with quiet():
        BRepMesh_IncrementalMesh(copy, params)
    return copy


def _face_nodes(face):
    """``(tri, loc, nodes (n, 3), triangles (t, 3) 0-based, oriented)`` of a meshed face, or None."""
    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(face, loc)
    if tri is None or tri.NbTriangles() == 0:
        return None
    n = tri.NbNodes()
    node, triangle = tri.Node, tri.Triangle
    v = np.array([p.Coord() for p in map(node, range(1, n + 1))], dtype=np.float64)
    if not loc.IsIdentity():
        # The location's affine map in numpy, not gp_Pnt.Transformed per node from Python.
        trsf = loc.Transformation()
        m = np.array([[trsf.Value(r, c) for c in range(1, 5)] for r in range(1, 4)])
        v = v @ m[:, :3].T + m[:, 3]
    t = np.array([k.Get() for k in map(triangle, range(1, tri.NbTriangles() + 1))], dtype=np.int64) - 1
    if face.Orientation() == TopAbs_Orientation.TopAbs_REVERSED:
        t = t[:, ::-1]
    return tri, loc, v, t


def _weld_pairs(shape, meshed: dict) -> tuple[list, list]:
    """Node index pairs to weld, from each edge's node lists in the faces it bounds."""
    a_list, b_list = [], []
    anc = AncestorMap()
    TopExp.MapShapesAndUniqueAncestors_s(shape, _EDGE, _FACE, anc)
    face_index = ShapeMap()
    TopExp.MapShapes_s(shape, _FACE, face_index)
    for i in range(1, anc.Extent() + 1):
        edge = TopoDS.Edge(anc.FindKey(i))
        lists = []
        for f in shape_list(anc.FindFromIndex(i)):
            fid = face_index.FindIndex(f) - 1
            if fid not in meshed:
                continue
            tri, loc, off = meshed[fid]
            # A seam has one node list per side; asking with both orientations finds both.
            for e in (edge, TopoDS.Edge(edge.Reversed())):
                poly = BRep_Tool.PolygonOnTriangulation_s(e, tri, loc)
                if poly is not None:
                    lists.append(np.array([poly.Node(k) for k in range(1, poly.NbNodes() + 1)], np.int64) - 1 + off)
        if not lists:
            continue
        if BRep_Tool.Degenerated_s(edge):
            nodes = np.concatenate(lists)
            a_list.append(np.full(len(nodes), nodes[0]))
            b_list.append(nodes)
            continue
        for other in lists[1:]:
            if len(other) == len(lists[0]):
                a_list.append(lists[0])
                b_list.append(other)
    return a_list, b_list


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
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    if kind == GeomAbs_SurfaceType.GeomAbs_Plane:
        o, n = _axis_frame(surf.Plane().Position())
        return float(np.abs((v - o) @ n).max()) if len(v) else 0.0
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
    if kind not in (GeomAbs_SurfaceType.GeomAbs_Cone, GeomAbs_SurfaceType.GeomAbs_Torus):
        return None
    w = np.vstack([_LATTICE, [1 / 3, 1 / 3, 1 / 3]])
    pts = (w[:, 0, None, None] * a[None] + w[:, 1, None, None] * b[None] + w[:, 2, None, None] * c[None]).reshape(-1, 3)
    d = analytic_surface_distance(surf, pts)
    return float(d.max()) if len(d) else 0.0


def _round_deviation(faces: list) -> float:
    """:func:`analytic_triangle_deviation` of many sphere and cylinder faces in one vectorised pass.

    ``faces``: ``(point, axis, radius, v, t)`` per face, ``axis`` None for a sphere
    (``point`` its centre), else the cylinder's axis through ``point``. Per
    triangle the arithmetic is that of the per-face function; the maximum over
    all faces is returned (0 for none).
    """
    if not faces:
        return 0.0
    a, b, c, p0, r = [], [], [], [], []
    for point, axis, radius, v, t in faces:
        ta, tb, tc = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        if axis is not None:
            ta, tb, tc = (x - ((x - point) @ axis)[:, None] * axis for x in (ta, tb, tc))
        a.append(ta)
        b.append(tb)
        c.append(tc)
        p0.append(np.broadcast_to(point, ta.shape))
        r.append(np.full(len(t), radius))
    near = _nearest_on_triangles(np.concatenate(p0), np.concatenate(a), np.concatenate(b), np.concatenate(c))
    return float(np.max(np.abs(np.concatenate(r) - near)))


def _uv_deviation(face, tri, v: np.ndarray, t: np.ndarray, *, max_projections: int = 256) -> float:
    """Largest distance from triangle centroids and edge midpoints to the face's surface.

    Elementary surfaces have closed forms (:func:`analytic_surface_distance`).
    On free-form surfaces each sample's UV image (the same barycentric weights in the triangle's UV
    nodes) is a point of the surface, so ``|S(uv) - p|`` bounds the sample's
    distance from above; it is loose where the parametrisation is uneven (sphere
    poles). Samples are therefore projected exactly
    (``ShapeAnalysis_Surface::NextValueOfUV``, Newton from the UV image) in order
    of decreasing bound, stopping once no remaining bound can beat the largest
    exact distance found: branch and bound, exact at a fraction of the cost.
    After ``max_projections`` the largest remaining bound is returned, which is
    still an upper bound for every sample.

    Used where BRepMesh's own figure exceeds the request: that figure is
    sometimes far too pessimistic (100x on a B-spline patch of
    ``occt_shell1_open.brep``) and sometimes right (2x on a torus).
    """
    surf = BRepAdaptor_Surface(face)
    weights = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])
    p3 = np.concatenate([w[0] * v[t[:, 0]] + w[1] * v[t[:, 1]] + w[2] * v[t[:, 2]] for w in weights])
    exact = analytic_surface_distance(surf, p3)
    if exact is not None:
        return float(exact.max())
    if not tri.HasUVNodes():
        return float(tri.Deflection())
    uv = np.array([tri.UVNode(i).Coord() for i in range(1, tri.NbNodes() + 1)], dtype=np.float64)
    p2 = np.concatenate([w[0] * uv[t[:, 0]] + w[1] * uv[t[:, 1]] + w[2] * uv[t[:, 2]] for w in weights])
    s3 = np.array([surf.Value(a, b).Coord() for a, b in p2])
    bound = np.sqrt(((s3 - p3) ** 2).sum(1))
    loc = TopLoc_Location()
    geom = BRep_Tool.Surface_s(face, loc)
    analysis = ShapeAnalysis_Surface(geom)
    inv = loc.Transformation().Inverted()
    best = 0.0
    order = np.argsort(-bound)
    for n, k in enumerate(order):
        if bound[k] <= best:
            return best
        if n == max_projections:
            # Every sample left is bounded by its UV figure: still an upper bound.
            return max(best, float(bound[k]))
        q = gp_Pnt(*p3[k]).Transformed(inv)
        analysis.NextValueOfUV(gp_Pnt2d(*p2[k]), q, 1e-12, -1.0)
        best = max(best, min(float(analysis.Gap()), float(bound[k])))
    return best


def _curvature_sum(face, tri, v: np.ndarray, probes: int = 64, surf: BRepAdaptor_Surface | None = None) -> float:
    """Largest ``|k1| + |k2|`` (principal curvatures, 1/model units) on a meshed face.

    Elementary surfaces in closed form at every node ``v`` (planes 0, cylinders
    ``1/r``, spheres ``2/r``, cones ``cos(a)/rho`` with ``rho`` the distance to the
    axis, tori ``1/r + |rho - R| / (r rho)``): exact and vectorised, where
    ``BRepLProp`` probes cost about 20 us each from Python. Other surfaces:
    ``BRepLProp_SLProps`` at up to ``probes`` nodes. ``surf``: the face's
    adaptor, when the caller has one.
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
    for i in np.unique(np.linspace(1, n, min(n, probes)).astype(int)):
        uv = tri.UVNode(int(i))
        props.SetParameters(uv.X(), uv.Y())
        if props.IsCurvatureDefined():
            worst = max(worst, abs(props.MaxCurvature()) + abs(props.MinCurvature()))
    return float(worst)


def _extract(shape, request: float):
    """Nodes, triangles and face ids of a meshed shape, welded along its edges.

    Returns ``(vertices, triangles, face_ids, achieved_deflection, curvature)``,
    the arrays None when no face has a triangulation. The achieved deflection is
    BRepMesh's figure per face, replaced by :func:`_uv_deviation` where that
    figure exceeds ``request``; the curvature is :func:`_curvature_sum`'s maximum.

    Faces are triangulated separately; each edge is discretised once and its nodes
    are listed, in the same order, by every face that bounds it
    (``Poly_PolygonOnTriangulation``). Those lists say which nodes to weld, so the
    weld is topological, not a coordinate tolerance: faces with different
    locations round the same point differently, and a tolerance could merge
    distinct nodes of small features. Degenerate edges (sphere poles) weld all
    their nodes into one; triangles that collapse are dropped.
    """
    verts, tris, fids, meshed = [], [], [], {}
    worst = 0.0
    curvature = 0.0
    base = 0
    round_faces: list = []  # (centre or axis point, axis or None, radius, v, t) of spheres and cylinders
    for fid, face in enumerate(indexed(shape, _FACE)):
        got = _face_nodes(face)
        if got is None:
            continue
        tri, loc, v, t = got
        surf = BRepAdaptor_Surface(face)
        kind = surf.GetType()
        # Elementary faces: the deviation itself (BRepMesh's own figure missed the
        # sphere's by 0.4%); spheres and cylinders all at once after the loop (the
        # same arithmetic per triangle, without numpy's per-call cost per face).
        # Free-form faces: BRepMesh's figure, measured where it exceeds the request.
        if kind == GeomAbs_SurfaceType.GeomAbs_Sphere and len(t):
            sph = surf.Sphere()
            round_faces.append((np.array(sph.Location().Coord()), None, sph.Radius(), v, t))
            reached = 0.0
        elif kind == GeomAbs_SurfaceType.GeomAbs_Cylinder and len(t):
            cyl = surf.Cylinder()
            o, d = _axis_frame(cyl.Position())
            round_faces.append((o, d, cyl.Radius(), v, t))
            reached = 0.0
        else:
            reached = analytic_triangle_deviation(surf, v, t)
        if reached is None:
            reached = float(tri.Deflection())
            if reached > request:
                reached = _uv_deviation(face, tri, v, t)
        worst = max(worst, reached)
        curvature = max(curvature, _curvature_sum(face, tri, v, surf=surf))
        verts.append(v)
        tris.append(t + base)
        fids.append(np.full(len(t), fid, np.int32))
        meshed[fid] = (tri, loc, base)
        base += len(v)
    worst = max(worst, _round_deviation(round_faces))
    if not verts:
        return None, None, None, worst, curvature
    v = np.concatenate(verts)
    t = np.concatenate(tris)
    f = np.concatenate(fids)
    a_list, b_list = _weld_pairs(shape, meshed)
    if a_list:
        a = np.concatenate(a_list)
        b = np.concatenate(b_list)
        graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(len(v), len(v)))
        _, label = connected_components(graph, directed=False)
        # Each welded node keeps the coordinates of its lowest-index member.
        first = np.full(label.max() + 1, len(v), np.int64)
        np.minimum.at(first, label, np.arange(len(v)))
        v = v[first]
        t = label[t]
    t = t.astype(np.int32)
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
    return v, np.ascontiguousarray(t[keep]), f[keep], worst, curvature


def _mesh_bodies_raw(bodies: list[CadBody], deflection: float, angle: float) -> list:
    """Meshed copies of bodies, from one BRepMesh call (faces of every body in parallel)."""
    builder = BRep_Builder()
    comp = TopoDS_Compound()
    builder.MakeCompound(comp)
    for body in bodies:
        builder.Add(comp, body.shape)
    meshed = _mesh_copy(comp, deflection, angle)  # keep alive: the iterator does not own it
    it = TopoDS_Iterator(meshed)
    out = []
    while it.More():
        out.append(it.Value())
        it.Next()
    return out


def _mesh_bodies(bodies: list[CadBody], deflection: float, angle: float) -> list:
    """:func:`_extract` of each body, meshed together."""
    return [_extract(m, deflection) for m in _mesh_bodies_raw(bodies, deflection, angle)]


def tessellate_bodies(bodies: list[CadBody], *, deflection: float, angle: float = 0.5,
                      retry_above: float = 1.5, coarser: float = 1.4, overshoot: float = 2.5) -> CadMesh:
    """Mesh bodies with an absolute deflection; one welded mesh per body, concatenated.

    Bodies are not welded to each other: touching solids of an assembly keep
    their own surfaces.

    BRepMesh's reached deviation is not monotone in the request. Measured at
    triangle centroids (0.05 voxel requested, 0.07 tried): the sphere of
    ``axom_revolved_sphere.step`` reaches 2.05x the request at 64 and 256
    voxels but 1.06x at the coarser request, with 30% fewer triangles;
    ``trimesh_featuretype.step`` at 256 voxels 3.71x against 1.36x, 25% fewer;
    ``occt_Motor-c.brep`` 2.22x against 2.04x. So a body that overshoots is first
    meshed again with a *coarser* request (cheaper than the first pass), and
    whichever pass reached less is kept; only a body still far over is refined,
    proportionally (IGES faces whose edge tolerances defeat BRepMesh). Before
    that rule a 2x threshold refined the sphere at 0.022 voxel: 2.3x the
    triangles and 5x the time of the first pass for 0.045 voxel.

    Parameters
    ----------
    bodies : list of CadBody
    deflection : float
        Absolute chordal deflection, model units (> 0).
    angle : float
        Angular deflection, radians (> 0).
    retry_above : float
        A body whose achieved deflection exceeds ``retry_above * deflection``
        is meshed once more at ``coarser * deflection``; the pass that reached
        less is kept.
    coarser : float
        Factor of that second request (> 1).
    overshoot : float
        A body still above ``overshoot * deflection`` is meshed once more with
        a proportionally smaller request. Smaller overshoots are not chased
        (each pass costs a full mesh); the achieved value is stated in the
        budget instead.

    Returns
    -------
    CadMesh
    """
    per_body = _mesh_bodies(bodies, deflection, angle)
    over = [b for b, got in enumerate(per_body) if got[3] > retry_above * deflection]
    if over:
        for b, got in zip(over, _mesh_bodies([bodies[b] for b in over], coarser * deflection, angle)):
            if got[3] < per_body[b][3]:
                per_body[b] = got
    for b, got in enumerate(per_body):
        if got[3] > overshoot * deflection:
            # Deflection falls about linearly with the request; aim a little below.
            (again,) = _mesh_bodies([bodies[b]], 0.9 * deflection * deflection / got[3], angle)
            if again[3] < got[3]:
                per_body[b] = again
    all_v, all_t, all_f, all_b = [], [], [], []
    offsets = [0]
    achieved = 0.0
    base = 0
    curvature = 0.0
    for b, (body, (v, t, f, reached, kappa)) in enumerate(zip(bodies, per_body)):
        achieved = max(achieved, reached)
        curvature = max(curvature, kappa)
        if v is not None:
            all_v.append(v)
            all_t.append(t + base)
            all_f.append(f + offsets[-1])
            all_b.append(np.full(len(t), b, np.int32))
            base += len(v)
        offsets.append(offsets[-1] + len(indexed(body.shape, _FACE)))
    if all_v:
        v = np.concatenate(all_v)
        t = np.ascontiguousarray(np.concatenate(all_t), dtype=np.int32)
        f = np.concatenate(all_f).astype(np.int32)
        bi = np.concatenate(all_b)
    else:
        v = np.zeros((0, 3))
        t = np.zeros((0, 3), np.int32)
        f = np.zeros(0, np.int32)
        bi = np.zeros(0, np.int32)
    off = np.asarray(offsets, dtype=np.int64)
    for a in (v, t, f, bi, off):
        a.setflags(write=False)
    return CadMesh(vertices=v, triangles=t, face_ids=f, body_ids=bi, face_offsets=off,
                   deflection=float(deflection), angle=float(angle), achieved_deflection=float(achieved),
                   curvature=float(curvature))
