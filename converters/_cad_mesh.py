"""Tessellate CAD bodies with an absolute chordal deflection.

``BRepMesh_IncrementalMesh`` with absolute linear deflection, angular deflection
``angle`` (radians), in parallel, and ``ForceFaceDeflection`` (see :func:`_meshed`). Unlike
build123d's ``tessellate(tolerance)`` (relative to the shape size, and a no-op on a
shape that already has a triangulation), every pass strips the shapes of any
triangulation first and again when it has been read (``BRepTools::Clean``), so
the result never depends on an earlier, coarser or finer one, and the model's
shapes never keep one. Instances of one part
(an assembly's nuts and bolts) are meshed and measured once, unplaced, and moved
to each placement (:func:`_instances`).

BRepMesh aims at the requested deflection but does not guarantee it, and what it
reaches is not monotone in the request. The deviation reached is measured per face
(BRepMesh's ``Poly_Triangulation::Deflection()`` figure, replaced by the distance of
triangle centroids and edge midpoints to the surface where that figure exceeds the
request) and its maximum is what the error budget states. A body over 1.5x the
request is meshed once more at a coarser request and the better pass kept; one
still over 2.5x is refined in proportion (:func:`tessellate_bodies`).

Face ids are ``TopExp::MapShapes`` order within each body, offset by the face
counts of the bodies before it.
"""

from __future__ import annotations

import io
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepLProp import BRepLProp_SLProps
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.BRepTools import BRepTools
from OCP.BinTools import BinTools, BinTools_FormatVersion
from OCP.GeomAbs import GeomAbs_SurfaceType
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
from OCP.IMeshTools import IMeshTools_Parameters
from OCP.ShapeAnalysis import ShapeAnalysis_Surface
from OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as AncestorMap
from OCP.TopAbs import TopAbs_Orientation, TopAbs_ShapeEnum
from OCP.TopExp import TopExp
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Face

from distmap.converters._kernels import cad_deviation as _kdev
from distmap.converters._kernels import topology as _ktopo
from distmap.converters._cad_occt import ShapeMap, compound, indexed, part_of, quiet, shape_list
from distmap.converters._cad_topology import BodyKind, CadBody, settle_orientation

__all__ = ["CadMesh", "tessellate_bodies"]

_FACE = TopAbs_ShapeEnum.TopAbs_FACE
_EDGE = TopAbs_ShapeEnum.TopAbs_EDGE
#: Surfaces :func:`analytic_triangle_deviation` measures besides planes.
_ELEMENTARY = frozenset((GeomAbs_SurfaceType.GeomAbs_Sphere, GeomAbs_SurfaceType.GeomAbs_Cylinder,
                         GeomAbs_SurfaceType.GeomAbs_Cone, GeomAbs_SurfaceType.GeomAbs_Torus))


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
        units) sampled at the nodes: what the voxel part of the budget needs
        (sampling may stop at a threshold; see :func:`tessellate_bodies`).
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


#: Held while shapes carry a triangulation of :func:`_meshed` (two threads
#: converting one model would otherwise mesh and strip each other's faces).
_MESH_LOCK = threading.RLock()


@contextmanager
def _meshed(shapes: list, deflection: float, angle: float) -> Iterator[list]:
    """The shapes meshed in place for the block (faces of every shape in parallel, one BRepMesh call).

    Meshing in place and stripping the triangulations afterwards
    (``BRepTools::Clean``, about 2.5 ms on ``occt_Motor-c.brep``) replaces a
    topological copy per pass (``BRepBuilderAPI_Copy``, 16-22 ms there) and gives
    the same triangulations. The shapes are the model's own (files are read into
    new shapes and in-memory shapes copied, :func:`~distmap.converters.cad.as_cad_model`).
    Read what is needed inside the block: the faces lose their triangulations at its end.
    """
    comp = compound(shapes)
    params = IMeshTools_Parameters()
    params.Deflection = deflection
    params.Angle = angle
    params.Relative = False
    params.InParallel = True
    # By default a face's deflection is raised to that of its boundary edges,
    # which IGES edge tolerances make coarse (a bearing face reached 9x the
    # request); forcing it keeps every face at the requested deflection.
    params.ForceFaceDeflection = True
    with _MESH_LOCK:
        # BRepMesh keeps a finer triangulation already there (a .brep file may
        # carry one; a sphere meshed at 0.002 kept its 25,138 triangles when
        # asked for 0.05): strip it, so the request alone decides.
        BRepTools.Clean_s(comp)
        try:
            with quiet():
                BRepMesh_IncrementalMesh(comp, params)
            yield shapes
        finally:
            BRepTools.Clean_s(comp)


def _location_matrix(loc, cache: dict | None = None) -> np.ndarray:
    """A location's affine map, (3, 4) float64; ``cache`` keeps one per distinct location."""
    key = loc.HashCode()
    if cache is not None:
        for other, m in cache.get(key, ()):
            if other.IsEqual(loc):
                return m
    trsf = loc.Transformation()
    m = np.array([[trsf.Value(r, c) for c in range(1, 5)] for r in range(1, 4)])
    if cache is not None:
        cache.setdefault(key, []).append((loc, m))
    return m


def _placed_nodes(face, loc, v: np.ndarray, t: np.ndarray, cache: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A triangulation's nodes under its location and triangles (1-based) 0-based, oriented as the face.

    ``cache``: location matrices already formed (the faces of a body share a few
    locations; 12 calls from Python each otherwise).
    """
    if not loc.IsIdentity():
        # The location's affine map in numpy, not gp_Pnt.Transformed per node from Python.
        m = _location_matrix(loc, cache)
        v = v @ m[:, :3].T + m[:, 3]
    t = t.astype(np.int64) - 1
    if face.Orientation() == TopAbs_Orientation.TopAbs_REVERSED:
        t = t[:, ::-1]
    return v, t


def _face_nodes(face):
    """``(tri, loc, nodes (n, 3), triangles (t, 3) 0-based, oriented)`` of a meshed face, or None."""
    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(face, loc)
    if tri is None or tri.NbTriangles() == 0:
        return None
    n = tri.NbNodes()
    node, triangle = tri.Node, tri.Triangle
    v = np.array([p.Coord() for p in map(node, range(1, n + 1))], dtype=np.float64)
    t = np.array([k.Get() for k in map(triangle, range(1, tri.NbTriangles() + 1))], dtype=np.int64)
    return (tri, loc) + _placed_nodes(face, loc, v, t)


def _bulk_triangulations(tris: list) -> list | None:
    """``(nodes (n, 3), triangles (t, 3) 1-based, uv (n, 2) or None)`` of each triangulation, or None.

    From Python, OCP hands out a node or a triangle in about 3 us. OCCT's
    binary shape format (``BinTools``, version 4) stores them as raw doubles and
    32-bit ints, so a compound of faces that carry nothing but these
    triangulations is written to memory once and its triangulation section
    read with numpy: bit-identical, and on Motor's 223 faces 8-12 ms against
    60-70 ms. None when the stream is not laid out as expected (the record
    sizes and first nodes are checked against OCP's own answers): the caller
    then reads node by node.
    """
    if not tris:
        return []
    # A triangulation shared by two faces (one face placed twice) is written once.
    first: dict[int, int] = {}
    index = [first.setdefault(id(tri), len(first)) for tri in tris]
    unique = [tris[i] for i in sorted(set(first.values()), key=index.index)]
    builder = BRep_Builder()
    faces = [TopoDS_Face() for _ in unique]
    for face, tri in zip(faces, unique):
        builder.MakeFace(face, tri)
    comp = compound(faces)
    stream = io.BytesIO()
    BinTools.Write_s(comp, stream, True, False, BinTools_FormatVersion.BinTools_FormatVersion_VERSION_4)
    data = stream.getvalue()
    head = data.find(b"\nTriangulations ")
    if head < 0:
        return None
    end = data.index(b"\n", head + 1)
    if int(data[head + 16:end]) != len(unique):
        return None
    pos = end + 1
    out = []
    try:
        for tri in unique:
            nn, nt = (int(x) for x in np.frombuffer(data, "<i4", 2, pos))
            has_uv, has_normals = data[pos + 8], data[pos + 9]
            pos += 18  # two ints, two flags, the deflection
            if nn != tri.NbNodes() or nt != tri.NbTriangles() or has_normals or bool(has_uv) != tri.HasUVNodes():
                return None
            v = np.frombuffer(data, "<f8", 3 * nn, pos).reshape(nn, 3)
            pos += 24 * nn
            uv = None
            if has_uv:
                uv = np.frombuffer(data, "<f8", 2 * nn, pos).reshape(nn, 2)
                pos += 16 * nn
            t = np.frombuffer(data, "<i4", 3 * nt, pos).reshape(nt, 3)
            pos += 12 * nt
            if nn and tuple(v[0]) != tri.Node(1).Coord():
                return None
            out.append((v, t, uv))
    except ValueError:  # a record runs past the end
        return None
    return [out[i] for i in index]


def _weld_pairs(shape, meshed: dict) -> tuple[np.ndarray, np.ndarray]:
    """Node index pairs ``(a, b)`` to weld, from each edge's node lists in the faces it bounds.

    The lists stay Python ints until one array per side at the end: numpy's cost
    per small array was a sixth of this loop's (``occt_Motor-c.brep``: 563 edges,
    36 -> 30 ms).
    """
    a_out: list[int] = []
    b_out: list[int] = []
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
            shift = int(off) - 1
            # A seam has one node list per side, found by asking with both
            # orientations; any other edge gives the same list both ways, so it is
            # asked (and its nodes read from Python) once.
            sides = (edge, TopoDS.Edge(edge.Reversed())) if BRep_Tool.IsClosed_s(edge, tri, loc) else (edge,)
            for e in sides:
                poly = BRep_Tool.PolygonOnTriangulation_s(e, tri, loc)
                if poly is not None:
                    node = poly.Node
                    lists.append([node(k) + shift for k in range(1, poly.NbNodes() + 1)])
        if not lists:
            continue
        if BRep_Tool.Degenerated_s(edge):
            nodes = [n for nodes_of in lists for n in nodes_of]
            a_out += [nodes[0]] * len(nodes)
            b_out += nodes
            continue
        for other in lists[1:]:
            if len(other) == len(lists[0]):
                a_out += lists[0]
                b_out += other
    return np.array(a_out, np.int64), np.array(b_out, np.int64)


def _weld_components(n: int, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Components of the graph of ``n`` nodes and edges ``(a, b)``: ``(first, label)``.

    ``first`` (K,): the lowest node of each component, increasing; ``label``
    (n,): each node's component. Label propagation with pointer jumping: every
    node takes the lowest label among its neighbours' until edges agree; the
    components here are tiny (the two or three faces' copies of an edge's
    nodes, a pole's fan), so it settles in a few rounds. The same result as
    scipy's ``connected_components`` plus a minimum per component, without its
    fixed cost per call (Motor's 17 bodies: 28 ms against 1.4-6 ms).
    """
    lab = np.arange(n)
    while True:
        la, lb = lab[a], lab[b]
        if np.array_equal(la, lb):
            break
        low = np.minimum(la, lb)
        np.minimum.at(lab, a, low)
        np.minimum.at(lab, b, low)
        lab = lab[lab]
    return np.unique(lab, return_inverse=True)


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


def _extract_all(shapes: list, request: float, *, curvature_enough: float = math.inf) -> list[tuple]:
    """Nodes, triangles and face ids of meshed shapes, each welded along its edges.

    Returns per shape ``(vertices, triangles, face_ids, achieved_deflection,
    curvature)``, the arrays None when no face has a triangulation. The achieved
    deflection is BRepMesh's figure per face, replaced by :func:`_uv_deviation`
    where that figure exceeds ``request``; the curvature is
    :func:`_curvature_sum`'s maximum. Free-form faces are probed until one
    value reaches ``curvature_enough`` (in any shape, in order), none after.
    The shapes of one BRepMesh call are read together: one bulk read of their
    triangulations and one vectorised deviation pass (``occt_Motor-c.brep``'s 17
    bodies paid numpy's per-call cost 17 times).

    Faces are triangulated separately; each edge is discretised once and its nodes
    are listed, in the same order, by every face that bounds it
    (``Poly_PolygonOnTriangulation``). Those lists say which nodes to weld, so the
    weld is topological, not a coordinate tolerance: faces with different
    locations round the same point differently, and a tolerance could merge
    distinct nodes of small features. Degenerate edges (sphere poles) weld all
    their nodes into one; triangles that collapse are dropped.
    """
    owners = len(shapes)
    worst = np.zeros(owners)
    curvature = np.zeros(owners)
    seen = 0.0  # the largest curvature probed so far, over all shapes
    per_shape = [([], [], [], {}, []) for _ in shapes]  # verts, tris, fids, meshed, measure
    round_faces: list = []  # (owner, centre or axis point, axis or None, radius, v, t) of spheres and cylinders
    lattice_faces: list = []  # (owner, is_cone, origin, axis, p, q, v, t) of cones and tori
    meshed_faces = []  # (owner, fid, face, tri, loc)
    for k, shape in enumerate(shapes):
        for fid, face in enumerate(indexed(shape, _FACE)):
            loc = TopLoc_Location()
            tri = BRep_Tool.Triangulation_s(face, loc)
            if tri is not None and tri.NbTriangles() > 0:
                meshed_faces.append((k, fid, face, tri, loc))
    bulk = _bulk_triangulations([m[3] for m in meshed_faces])
    base = np.zeros(owners, np.int64)
    locations: dict = {}
    for j, (k, fid, face, tri, loc) in enumerate(meshed_faces):
        verts, tris, fids, meshed, measure = per_shape[k]
        if bulk is None:
            _, _, v, t = _face_nodes(face)
            uv = None
        else:
            v, t, uv = bulk[j]
            v, t = _placed_nodes(face, loc, v, t, locations)
        surf = BRepAdaptor_Surface(face)
        kind = surf.GetType()
        # Elementary faces: the deviation itself (BRepMesh's own figure missed the
        # sphere's by 0.4%); spheres and cylinders, cones and tori all at once
        # after the loop (the same samples per triangle, without numpy's per-call
        # cost per face).
        # Free-form faces: BRepMesh's figure, measured where it exceeds the request.
        if kind == GeomAbs_SurfaceType.GeomAbs_Sphere and len(t):
            sph = surf.Sphere()
            round_faces.append((k, np.array(sph.Location().Coord()), None, sph.Radius(), v, t))
            reached = 0.0
        elif kind == GeomAbs_SurfaceType.GeomAbs_Cylinder and len(t):
            cyl = surf.Cylinder()
            o, d = _axis_frame(cyl.Position())
            round_faces.append((k, o, d, cyl.Radius(), v, t))
            reached = 0.0
        elif kind == GeomAbs_SurfaceType.GeomAbs_Cone and len(t):
            cone = surf.Cone()
            o, d = _axis_frame(cone.Position())
            lattice_faces.append((k, True, o, d, cone.SemiAngle(), cone.RefRadius(), v, t))
            reached = 0.0
        elif kind == GeomAbs_SurfaceType.GeomAbs_Torus and len(t):
            torus = surf.Torus()
            o, d = _axis_frame(torus.Position())
            lattice_faces.append((k, False, o, d, torus.MajorRadius(), torus.MinorRadius(), v, t))
            reached = 0.0
        else:
            reached = analytic_triangle_deviation(surf, v, t)
        if reached is None:
            reached = float(tri.Deflection())
            if reached > request:
                # Measured after every other face, above the maximum they reach.
                measure.append((face, tri, v, t, uv))
                reached = 0.0
        worst[k] = max(worst[k], reached)
        if seen < curvature_enough:
            got = _curvature_sum(face, tri, v, surf=surf, enough=curvature_enough)
            curvature[k] = max(curvature[k], got)
            seen = max(seen, got)
        verts.append(v)
        tris.append(t + base[k])
        fids.append(np.full(len(t), fid, np.int32))
        meshed[fid] = (tri, loc, base[k])
        base[k] += len(v)
    worst = np.maximum(worst, np.maximum(_round_deviation(round_faces, owners),
                                         _lattice_deviation(lattice_faces, owners)))
    out = []
    for k, (shape, (verts, tris, fids, meshed, measure)) in enumerate(zip(shapes, per_shape)):
        reached = float(worst[k])
        if measure:
            reached = max(reached, _uv_deviation(measure, floor=reached))
        if not verts:
            out.append((None, None, None, reached, float(curvature[k])))
            continue
        v = np.concatenate(verts)
        t = np.concatenate(tris)
        f = np.concatenate(fids)
        a, b = _weld_pairs(shape, meshed)
        if len(a):
            first, label = _weld_components(len(v), a, b)
            # Each welded node keeps the coordinates of its lowest-index member.
            v = v[first]
            t = label[t]
        t = t.astype(np.int32)
        keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
        out.append((v, np.ascontiguousarray(t[keep]), f[keep], reached, float(curvature[k])))
    return out


def _meshed_bodies(bodies: list[CadBody], deflection: float, angle: float):
    """:func:`_meshed` of the bodies' shapes (see :func:`_mesh_shape`)."""
    return _meshed([_mesh_shape(body) for body in bodies], deflection, angle)


def _instances(bodies: list[CadBody]) -> tuple[list, list[tuple[int, np.ndarray | None, bool]]]:
    """Distinct base shapes of bodies, and per body ``(base index, placement or None, reversed)``.

    Assemblies place one part many times (``pythonocc_as1-oc-214.stp``: 18
    bodies, 5 parts). An instance is its part (the shared ``TShape``, unplaced,
    forward) moved by a rigid placement, so the part is meshed and measured once
    and its nodes are moved per instance: deviations and curvatures do not
    change under a rigid motion, face order and node lists do not depend on the
    location. Placements with a scale or a mirror keep their own base.
    """
    keys = ShapeMap()
    bases: list = []
    index: dict[int, int] = {}
    out = []
    for body in bodies:
        shape = _mesh_shape(body)
        got = part_of(shape)
        if got is None:
            bases.append(shape)
            out.append((len(bases) - 1, None, False))
            continue
        part, placement, reverse = got
        key = keys.Add(part)
        if key not in index:
            index[key] = len(bases)
            bases.append(part)
        out.append((index[key], placement, reverse))
    return bases, out


def _mesh_shape(body: CadBody):
    """What to mesh: the body outward where its orientation is known, else as read (see :func:`_outward`)."""
    return body.shape if body.orientation_known else body.raw_shape


def _outward(bodies: list[CadBody], v: np.ndarray, t: np.ndarray, body_ids: np.ndarray,
             reached: list[float]) -> np.ndarray:
    """The bodies' mesh turned outward, settling unknown orientations: ``t`` with flipped bodies' rows turned.

    A solid meshed as read is inside out when its closed mesh's signed volume is
    negative. The tessellation moves no surface point by more than the reached
    deviation ``d``, so the volume by less than ``area * d``: a larger volume
    has the sign of the solid's. Otherwise (thin parts, a mesh with holes) the
    classifier decides. Turning the triangles gives the mesh of the reversed
    solid exactly (the same nodes; each face's turn composes with the solid's).

    Closed means every edge of the welded mesh (node indices; bodies share none)
    is used by two triangles, once each way. All bodies are measured at once,
    with one launch of each topology kernel: a mesh diagnosis per body launched
    a dozen small kernels each (18-22 ms on ``occt_Motor-c.brep``'s 17 bodies,
    on threads).

    Parameters
    ----------
    v : (V, 3) float64
    t : (T, 3) int32
        All bodies' triangles, body by body.
    body_ids : (T,) int32
    reached : list of float
        Each body's reached deviation, model units.
    """
    need = np.array([not b.orientation_known and b.kind is BodyKind.SOLID for b in bodies])
    sel = need[body_ids]
    if not sel.any():
        return t
    ts = np.ascontiguousarray(t[sel], dtype=np.int64)
    owner = body_ids[sel]
    _, area, _ = _ktopo.face_geometry(np.ascontiguousarray(v, np.float64), ts)
    a, b, c = v[ts[:, 0]], v[ts[:, 1]], v[ts[:, 2]]
    area = np.bincount(owner, area, minlength=len(bodies))
    volume = np.bincount(owner, np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=len(bodies))
    edge_of, _, forward, backward = _ktopo.edge_table(ts, np.ones(len(ts), bool))
    bad = (forward != 1) | (backward != 1)
    open_ = np.bincount(owner[bad[edge_of].any(axis=1)], minlength=len(bodies)) > 0
    flip = np.zeros(len(bodies), bool)
    for k in np.flatnonzero(need & (np.bincount(owner, minlength=len(bodies)) > 0)):
        trusted = not open_[k] and abs(volume[k]) > 2.0 * area[k] * reached[k]
        flip[k] = settle_orientation(bodies[k], volume[k] < 0.0 if trusted else None)
    if not flip.any():
        return t
    rows = flip[body_ids]
    t = t.copy()
    t[rows] = t[rows][:, ::-1]
    return t


def _place(got, placement: np.ndarray | None, reverse: bool):
    """An :func:`_extract_all` result of a base shape, moved to one instance."""
    v, t, f, reached, kappa = got
    if v is None:
        return got
    if placement is not None:
        v = v @ placement[:, :3].T + placement[:, 3]
    if reverse:
        t = t[:, ::-1]
    return v, t, f, reached, kappa


def tessellate_bodies(bodies: list[CadBody], *, deflection: float, angle: float = 0.5,
                      retry_above: float = 1.5, coarser: float = 1.4, overshoot: float = 2.5,
                      curvature_enough: float = math.inf) -> CadMesh:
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
    curvature_enough : float
        Curvature (``|k1| + |k2|``, 1/model units) above which the caller's
        use of it saturates (the voxel part of the CAD budget is capped there).
        Once a probe reaches it, free-form faces are probed no further (64
        ``BRepLProp`` probes per face, about 20 us each: 0.07-0.1 s of
        ``occt_bearing.iges`` at 64 voxels, whose B-spline faces reach 809/m
        where 280/m caps the budget) and ``CadMesh.curvature`` is the largest
        value sampled in any pass, at least this. Default: probe everything.

    Returns
    -------
    CadMesh
    """
    bases, placed = _instances(bodies)
    seen = [0.0]  # the largest curvature sampled in any pass

    def extract(shapes, request):
        enough = curvature_enough if seen[0] < curvature_enough else 0.0  # 0: reached, probe nothing
        with _meshed(shapes, request, angle) as meshed:
            out = _extract_all(meshed, request, curvature_enough=enough)
        seen[0] = max([seen[0]] + [got[4] for got in out])
        return out

    per_base = extract(bases, deflection)
    over = [k for k, got in enumerate(per_base) if got[3] > retry_above * deflection]
    if over:
        for k, got in zip(over, extract([bases[k] for k in over], coarser * deflection)):
            if got[3] < per_base[k][3]:
                per_base[k] = got
    for k, got in enumerate(per_base):
        if got[3] > overshoot * deflection:
            # Deflection falls about linearly with the request; aim a little below.
            (again,) = extract([bases[k]], 0.9 * deflection * deflection / got[3])
            if again[3] < got[3]:
                per_base[k] = again
    per_body = [_place(per_base[k], placement, reverse) for k, placement, reverse in placed]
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
        # raw_shape: the face count does not depend on the orientation, still unknown here.
        offsets.append(offsets[-1] + len(indexed(body.raw_shape, _FACE)))
    if all_v:
        v = np.concatenate(all_v)
        t = np.ascontiguousarray(np.concatenate(all_t), dtype=np.int32)
        f = np.concatenate(all_f).astype(np.int32)
        bi = np.concatenate(all_b)
        t = _outward(bodies, v, t, bi, [got[3] for got in per_body])
    else:
        v = np.zeros((0, 3))
        t = np.zeros((0, 3), np.int32)
        f = np.zeros(0, np.int32)
        bi = np.zeros(0, np.int32)
    if seen[0] >= curvature_enough:
        # Probing stopped once the threshold was reached, perhaps in a pass not kept.
        curvature = max(curvature, seen[0])
    off = np.asarray(offsets, dtype=np.int64)
    for a in (v, t, f, bi, off):
        a.setflags(write=False)
    return CadMesh(vertices=v, triangles=t, face_ids=f, body_ids=bi, face_offsets=off,
                   deflection=float(deflection), angle=float(angle), achieved_deflection=float(achieved),
                   curvature=float(curvature))
