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
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.BRepTools import BRepTools
from OCP.BinTools import BinTools, BinTools_FormatVersion
from OCP.GeomAbs import GeomAbs_SurfaceType
from OCP.IMeshTools import IMeshTools_Parameters
from OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as AncestorMap
from OCP.TopAbs import TopAbs_Orientation, TopAbs_ShapeEnum
from OCP.TopExp import TopExp
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Face

from distmap.converters._kernels import topology as _ktopo
from distmap.converters._cad_measure import (
    _axis_frame,
    _curvature_sum,
    _lattice_deviation,
    _round_deviation,
    _uv_deviation,
    analytic_triangle_deviation,
)
from distmap.converters._cad_occt import ShapeMap, compound, indexed, part_of, quiet, shape_list
from distmap.converters._cad_topology import BodyKind, CadBody, settle_orientation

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
