"""Exact distances to a B-rep, and surface samples with exact normals.

:class:`BrepQuery` finds the nearest point of a set of bodies to a query point:
the minimum over face interiors (``BRepExtrema_ExtPF``: orthogonal projections
kept only inside the trimmed face), edge interiors (``BRepExtrema_ExtPC``) and
vertices. That is the decomposition ``BRepExtrema_DistShapeShape`` itself uses;
doing it here lets each face and edge keep its initialised extrema object (the
surface sampling grid of ``Extrema_GenExtPS`` is built once, not per query) and
skips every face and edge whose bounding box is farther than the best distance
so far, or than an upper bound the caller knows (the tessellated distance plus
its deflection). On ``occt_screw.step`` that is about 30x faster than a fresh
``BRepExtrema_DistShapeShape`` per point.

The sign of a solid comes from the nearest point when it lies inside a face: the
direction to the query point against the face's outward normal (``BRepLProp``,
face orientation applied). When the nearest point is on an edge or a vertex,
where that test is ambiguous, ``BRepClass3d_SolidClassifier`` decides. Several
solids are united by the minimum of their signed distances (as the converter
unites their grids): outside all of them that is the distance to the nearest
face of any; inside, the depth in the deepest solid containing the point, so
faces of another part that passes through it do not count. Open bodies get no
sign here.

:func:`exact_signed_distance` spreads queries over processes (``spawn``; each
worker reads the bodies once from BREP files). :func:`sample_surface` draws
points on the faces with their exact normals and their distance to the nearest
crease, the ground truth of the evaluator.
"""

from __future__ import annotations

import math
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Curve, BRepAdaptor_Surface
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
from OCP.BRepClass import BRepClass_FaceClassifier
from OCP.BRepClass3d import BRepClass3d_SolidClassifier
from OCP.BRepExtrema import BRepExtrema_ExtPC, BRepExtrema_ExtPF
from OCP.BRepLProp import BRepLProp_SLProps
from OCP.BRepTools import BRepTools
from OCP.Extrema import Extrema_ExtAlgo, Extrema_ExtFlag
from OCP.GCPnts import GCPnts_QuasiUniformDeflection
from OCP.gp import gp_Pnt, gp_Pnt2d
from OCP.TopAbs import TopAbs_Orientation, TopAbs_ShapeEnum, TopAbs_State

from distmap.converters._cad_occt import bbox, indexed, quiet
from distmap.converters._cad_topology import BodyKind, CadBody, crease_edges

__all__ = ["BrepQuery", "exact_signed_distance", "sample_surface", "SurfaceSamples",
           "NEAREST_FACE", "NEAREST_EDGE", "NEAREST_VERTEX"]

_FACE = TopAbs_ShapeEnum.TopAbs_FACE
_EDGE = TopAbs_ShapeEnum.TopAbs_EDGE
_VERTEX = TopAbs_ShapeEnum.TopAbs_VERTEX

#: Where the nearest point lies.
NEAREST_FACE = 0
NEAREST_EDGE = 1
NEAREST_VERTEX = 2


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance from point ``p`` (3,) to each box ``lo[i], hi[i]`` (N, 3)."""
    d = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    return np.sqrt((d * d).sum(1))


class BrepQuery:
    """Nearest points and signs on the faces, edges and vertices of bodies.

    Face ids follow :func:`distmap.converters._cad_occt.indexed` order per body,
    offset body by body, as :class:`~distmap.converters._cad_mesh.CadMesh` does.

    Parameters
    ----------
    bodies : list of CadBody
    """

    def __init__(self, bodies: list[CadBody]):
        self.bodies = list(bodies)
        faces, face_body, edges, edge_body, verts = [], [], [], [], []
        for b, body in enumerate(self.bodies):
            fs = indexed(body.shape, _FACE)
            faces += fs
            face_body += [b] * len(fs)
            es = [e for e in indexed(body.shape, _EDGE) if not BRep_Tool.Degenerated_s(e)]
            edges += es
            edge_body += [b] * len(es)
            verts += [BRep_Tool.Pnt_s(v).Coord() for v in indexed(body.shape, _VERTEX)]
        self.faces = faces
        self.edges = edges
        self.face_body = np.asarray(face_body, np.int32)
        self.edge_body = np.asarray(edge_body, np.int32)
        self.vertices = np.asarray(verts, np.float64).reshape(-1, 3)
        self._vert_body = np.concatenate(
            [np.full(len(indexed(body.shape, _VERTEX)), b, np.int32) for b, body in enumerate(self.bodies)]
        ) if self.bodies else np.zeros(0, np.int32)
        self.face_lo, self.face_hi = self._boxes(faces)
        self.edge_lo, self.edge_hi = self._boxes(edges)
        self._ext_pf = []
        self._adaptors = []
        for f in faces:
            ext = BRepExtrema_ExtPF()
            # MINMAX with the gradient algorithm, as BRepExtrema_DistShapeShape uses:
            # MIN alone fails (IsDone false) on 2343 of 12780 point-face pairs of
            # occt_bearing.iges, and MIN with the tree algorithm misses solutions.
            ext.Initialize(f, Extrema_ExtFlag.Extrema_ExtFlag_MINMAX, Extrema_ExtAlgo.Extrema_ExtAlgo_Grad)
            self._ext_pf.append(ext)
            self._adaptors.append(BRepAdaptor_Surface(f))
        self._ext_pc = []
        for e in edges:
            ext = BRepExtrema_ExtPC()
            ext.Initialize(e)
            self._ext_pc.append(ext)
        self._classifiers: dict[int, BRepClass3d_SolidClassifier] = {}
        boxes = [bbox(b.shape, optimal=True) for b in self.bodies]
        self.body_lo = np.array([bx[0] for bx in boxes]).reshape(-1, 3)
        self.body_hi = np.array([bx[1] for bx in boxes]).reshape(-1, 3)
        diag = float(np.linalg.norm(self.body_hi.max(0) - self.body_lo.min(0))) if self.bodies else 1.0
        self._tol = max(1e-9 * diag, 1e-12)

    @staticmethod
    def _boxes(shapes) -> tuple[np.ndarray, np.ndarray]:
        lo = np.empty((len(shapes), 3))
        hi = np.empty((len(shapes), 3))
        for i, s in enumerate(shapes):
            b = bbox(s, optimal=True)
            lo[i], hi[i] = b if b is not None else (np.full(3, np.inf), np.full(3, -np.inf))
        return lo, hi

    # -- one point ---------------------------------------------------------------------
    def nearest(self, p, upper: float = math.inf, body: int | None = None):
        """Nearest point of the bodies (or of one body) to ``p``.

        Parameters
        ----------
        p : (3,) float
        upper : float
            A known upper bound of the distance (prunes the search); if it proves
            too small the search is repeated without it.
        body : int, optional
            Search only this body's faces, edges and vertices.

        Returns
        -------
        dist : float
        kind : int
            ``NEAREST_FACE``, ``NEAREST_EDGE`` or ``NEAREST_VERTEX``.
        index : int
            Face, edge or vertex index.
        point : (3,) float64
        uv : tuple of float or None
            Surface parameters when the nearest point is inside a face.
        """
        p = np.asarray(p, dtype=np.float64)
        best2 = upper * upper if math.isfinite(upper) else math.inf
        found = None
        if len(self.vertices):
            dv = ((self.vertices - p) ** 2).sum(1)
            if body is not None:
                dv = np.where(self._vert_body == body, dv, np.inf)
            i = int(np.argmin(dv))
            if dv[i] <= best2:
                best2 = float(dv[i])
                found = (NEAREST_VERTEX, i, self.vertices[i].copy(), None)
        vertex = BRepBuilderAPI_MakeVertex(gp_Pnt(*p)).Vertex()
        bd = _box_distance(p, self.face_lo, self.face_hi)
        if body is not None:
            bd = np.where(self.face_body == body, bd, np.inf)
        for f in np.argsort(bd):
            if bd[f] * bd[f] >= best2:
                break
            ext = self._ext_pf[f]
            ext.Perform(vertex, self.faces[f])
            if not ext.IsDone():
                continue
            for k in range(1, ext.NbExt() + 1):
                d2 = ext.SquareDistance(k)
                if d2 < best2:
                    best2 = d2
                    found = (NEAREST_FACE, int(f), np.array(ext.Point(k).Coord()), ext.Parameter(k))
        be = _box_distance(p, self.edge_lo, self.edge_hi)
        if body is not None:
            be = np.where(self.edge_body == body, be, np.inf)
        for e in np.argsort(be):
            if be[e] * be[e] >= best2:
                break
            ext = self._ext_pc[e]
            ext.Perform(vertex)
            if not ext.IsDone():
                continue
            for k in range(1, ext.NbExt() + 1):
                if not ext.IsMin(k):
                    continue
                d2 = ext.SquareDistance(k)
                if d2 < best2:
                    best2 = d2
                    found = (NEAREST_EDGE, int(e), np.array(ext.Point(k).Coord()), None)
        if found is None:
            if math.isfinite(upper):
                return self.nearest(p, body=body)
            raise RuntimeError("no face, edge or vertex to measure a distance to")
        return (math.sqrt(best2),) + found

    def _classify(self, b: int, p: np.ndarray) -> bool:
        if np.any(p < self.body_lo[b] - self._tol) or np.any(p > self.body_hi[b] + self._tol):
            return False
        cls = self._classifiers.get(b)
        if cls is None:
            cls = self._classifiers[b] = BRepClass3d_SolidClassifier(self.bodies[b].shape)
        cls.Perform(gp_Pnt(*p), self._tol)
        return cls.State() == TopAbs_State.TopAbs_IN

    def _owner(self, kind: int, index: int) -> int:
        if kind == NEAREST_FACE:
            return int(self.face_body[index])
        if kind == NEAREST_EDGE:
            return int(self.edge_body[index])
        return int(self._vert_body[index])

    def face_normal(self, f: int, u: float, v: float) -> np.ndarray | None:
        """Outward unit normal of face ``f`` at ``(u, v)`` (face orientation applied), or None."""
        props = BRepLProp_SLProps(self._adaptors[f], u, v, 1, self._tol)
        if not props.IsNormalDefined():
            return None
        n = np.array(props.Normal().Coord())
        if self.faces[f].Orientation() == TopAbs_Orientation.TopAbs_REVERSED:
            n = -n
        return n

    def _gradient(self, p, q, dist, kind, index, uv, inside: bool) -> np.ndarray:
        """Unit gradient of the signed distance: ``(p - q) / d`` away from the surface."""
        if dist > self._tol:
            g = (p - q) / dist
        elif kind == NEAREST_FACE:
            g = self.face_normal(index, *uv)
            g = np.full(3, np.nan) if g is None else g / np.linalg.norm(g)
            return g
        else:
            return np.full(3, np.nan)
        return -g if inside else g

    def signed(self, p, upper: float = math.inf) -> tuple[float, int, int, np.ndarray]:
        """``(distance, nearest face or -1, kind, gradient (3,))`` at one point.

        Negative inside a solid, unsigned for open bodies (whose gradient then
        points away from the surface on both sides). The gradient is the unit
        vector from the nearest point to ``p`` (flipped inside), the face normal
        on the surface, NaN on an edge or vertex.
        """
        p = np.asarray(p, dtype=np.float64)
        dist, kind, index, q, uv = self.nearest(p, upper)
        owner = self._owner(kind, index)
        solid = [b for b, body in enumerate(self.bodies) if body.kind is BodyKind.SOLID]
        face = index if kind == NEAREST_FACE else -1
        if not solid:
            return dist, face, kind, self._gradient(p, q, dist, kind, index, uv, False)
        inside = None
        if self.bodies[owner].kind is BodyKind.SOLID and kind == NEAREST_FACE and dist > self._tol:
            n = self.face_normal(index, *uv)
            if n is not None:
                s = float(np.dot(p - q, n))
                # At an interior minimum p - q is along the normal; a small
                # projection means a degenerate case for the classifier.
                if abs(s) > 0.5 * dist:
                    inside = s < 0.0
        if inside is None and self.bodies[owner].kind is BodyKind.SOLID:
            inside = self._classify(owner, p) if dist > self._tol else False
        containing = [owner] if inside else []
        containing += [b for b in solid if b != owner and self._classify(b, p)]
        if len(containing) > 1 or (containing and containing[0] != owner):
            # Inside the union: the CSG union by minimum takes the deepest body
            # (faces of other parts that pass through it are not boundary).
            best = None
            for b in containing:
                got = self.nearest(p, body=b)
                if best is None or got[0] > best[0]:
                    best = got
            dist, kind, index, q, uv = best
            face = index if kind == NEAREST_FACE else -1
        grad = self._gradient(p, q, dist, kind, index, uv, bool(containing))
        return (-dist if containing else dist), face, kind, grad

    def signed_many(self, points: np.ndarray, upper: np.ndarray | None = None):
        """:meth:`signed` for (M, 3) points.

        Returns ``distance (M,)``, ``face (M,) int32``, ``kind (M,) int8``,
        ``gradient (M, 3)``.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        up = np.full(len(pts), math.inf) if upper is None else np.asarray(upper, np.float64).reshape(-1)
        d = np.empty(len(pts))
        f = np.empty(len(pts), np.int32)
        k = np.empty(len(pts), np.int8)
        g = np.empty((len(pts), 3))
        with quiet():
            for i, p in enumerate(pts):
                d[i], f[i], k[i], g[i] = self.signed(p, float(up[i]))
        return d, f, k, g


# -- process pool ----------------------------------------------------------------------
# Each worker process holds one BrepQuery, built by the initializer from BREP files;
# the state is per process and never shared.
_WORKER: BrepQuery | None = None


def _init_worker(folder: str, kinds: list[str], names: list[str]) -> None:
    global _WORKER
    from OCP.BRep import BRep_Builder
    from OCP.TopoDS import TopoDS_Shape

    bodies = []
    for n, (kind, name) in enumerate(zip(kinds, names)):
        shape = TopoDS_Shape()
        with quiet():
            BRepTools.Read_s(shape, str(Path(folder, f"body{n}.brep")), BRep_Builder())
        bodies.append(CadBody(name=name, path=name, raw_shape=shape, kind=BodyKind(kind)))  # written outward
    _WORKER = BrepQuery(bodies)


def _work(points: np.ndarray, upper: np.ndarray):
    return _WORKER.signed_many(points, upper)


def exact_signed_distance(bodies: list[CadBody], points, *, upper=None, workers: int | None = None,
                          chunk: int = 4096):
    """Exact signed distances from points to bodies.

    Parameters
    ----------
    bodies : list of CadBody
    points : (M, 3) array_like of float
        Model units.
    upper : (M,) array_like of float, optional
        Upper bounds of the unsigned distances (speed only: a bound that is too
        small costs a second search, never a wrong answer).
    workers : int, optional
        Processes; default all CPUs when there are more than ``4 * chunk`` points,
        else 1 (in this process). Workers start with ``spawn`` (OCCT and OpenMP
        run threads, which ``fork`` would copy mid-state) and import OCP, about
        2 s each; a script that calls this with workers must guard its entry
        point with ``if __name__ == "__main__":``.
    chunk : int
        Points per task.

    Returns
    -------
    distance : (M,) float64
        Negative inside a solid; unsigned when no body is a solid.
    face : (M,) int32
        Face of the nearest point, -1 when it is an edge or a vertex.
    kind : (M,) int8
        ``NEAREST_FACE``, ``NEAREST_EDGE`` or ``NEAREST_VERTEX``.
    gradient : (M, 3) float64
        Unit gradient of the signed distance (see :meth:`BrepQuery.signed`).
    """
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    up = np.full(len(pts), math.inf) if upper is None else np.asarray(upper, np.float64).reshape(-1)
    if workers is None:
        workers = (os.cpu_count() or 1) if len(pts) > 4 * chunk else 1
    workers = max(1, min(int(workers), math.ceil(len(pts) / chunk) or 1))
    if workers == 1:
        return BrepQuery(bodies).signed_many(pts, up)
    with tempfile.TemporaryDirectory(prefix="distmap-exact-") as tmp:
        for n, body in enumerate(bodies):
            BRepTools.Write_s(body.shape, str(Path(tmp, f"body{n}.brep")))
        kinds = [b.kind.value for b in bodies]
        names = [b.name for b in bodies]
        starts = range(0, len(pts), chunk)
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=_init_worker, initargs=(tmp, kinds, names)) as pool:
            parts = list(pool.map(_work, [pts[s:s + chunk] for s in starts], [up[s:s + chunk] for s in starts]))
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))


# -- surface samples -------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Points drawn on the faces, with exact normals (see :func:`sample_surface`).

    Attributes
    ----------
    points, normals : (M, 3) float64
    face_ids, body_ids : (M,) int32
    edge_distance : (M,) float64
    creases : int
        Number of crease edges the edge distances are measured to.
    """

    points: np.ndarray
    normals: np.ndarray
    face_ids: np.ndarray
    body_ids: np.ndarray
    edge_distance: np.ndarray
    creases: int


def _crease_polylines(bodies: list[CadBody], deflection: float, angle_deg: float) -> tuple[np.ndarray, int]:
    """Crease edges as (S, 2, 3) segments within ``deflection`` of the exact curves, and their count."""
    segs = []
    count = 0
    for body in bodies:
        sharp = crease_edges(body.shape, angle_deg=angle_deg)
        for edge, is_sharp in zip(indexed(body.shape, _EDGE), sharp):
            if not is_sharp:
                continue
            count += 1
            curve = BRepAdaptor_Curve(edge)
            disc = GCPnts_QuasiUniformDeflection(curve, deflection)
            if not disc.IsDone() or disc.NbPoints() < 2:
                continue
            pts = np.array([disc.Value(i).Coord() for i in range(1, disc.NbPoints() + 1)])
            segs.append(np.stack([pts[:-1], pts[1:]], axis=1))
    return (np.concatenate(segs) if segs else np.zeros((0, 2, 3))), count


def segment_distance(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distance from each of (M, 3) points to the nearest of (S, 2, 3) segments.

    Candidates come from a KD-tree on segment midpoints: a segment can only be
    nearer than ``r`` if its midpoint is within ``r`` plus its half-length.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not len(segs):
        return np.full(len(points), np.inf)
    a = segs[:, 0]
    ab = segs[:, 1] - a
    mid = a + 0.5 * ab
    reach = 0.5 * float(np.linalg.norm(ab, axis=1).max())
    tree = cKDTree(mid)

    def seg_dist(pi, si):
        ap = points[pi] - a[si]
        t = np.clip((ap * ab[si]).sum(-1) / np.maximum((ab[si] ** 2).sum(-1), 1e-300), 0.0, 1.0)
        return np.linalg.norm(ap - t[..., None] * ab[si], axis=-1)

    k = min(8, len(segs))
    _, idx = tree.query(points, k=k)
    idx = idx.reshape(len(points), k)
    out = seg_dist(np.broadcast_to(np.arange(len(points))[:, None], idx.shape), idx).min(1)
    for i in range(len(points)):
        cand = tree.query_ball_point(points[i], out[i] + reach)
        if len(cand) > k:
            cand = np.asarray(cand)
            out[i] = min(out[i], float(seg_dist(np.full(len(cand), i), cand).min()))
    return out


def sample_surface(bodies: list[CadBody], *, samples: int, seed: int = 0, deflection: float,
                   crease_angle: float = 1.0, edge_deflection: float | None = None) -> SurfaceSamples:
    """Draw points on the exact faces with their exact outward normals.

    The bodies are tessellated (``deflection``, model units) and a triangle is
    drawn in proportion to its area; a point is drawn uniformly in the triangle's
    UV image (its nodes' surface parameters), then evaluated on the exact
    surface, ``S(u, v)``, with the normal from the first derivatives
    (``BRepLProp_SLProps``, flipped on reversed faces). Points whose normal is
    undefined (sphere poles) or that fall outside the trimmed face
    (``BRepClass_FaceClassifier``) are drawn again. The density is uniform in
    area up to the triangle-to-surface map, close to uniform when the
    tessellation is fine.

    ``edge_distance`` is the distance to the nearest crease (see
    :func:`~distmap.converters._cad_topology.crease_edges`), measured against the
    crease curves discretised within ``edge_deflection`` (default 1e-5 of the
    model's diagonal); inf when the model has no crease.
    """
    from distmap.converters._cad_mesh import _face_nodes, _meshed_bodies

    rng = np.random.default_rng(seed)
    query = BrepQuery(bodies)
    uv_tris, tri_face, tri_area = [], [], []
    fid = 0
    with _meshed_bodies(bodies, deflection, 0.5) as shapes:
        for meshed in shapes:
            for face in indexed(meshed, _FACE):
                got = _face_nodes(face)
                if got is not None and got[0].HasUVNodes():
                    tri, _, nodes, tr = got
                    uv = np.array([tri.UVNode(i).Coord() for i in range(1, tri.NbNodes() + 1)])
                    area = 0.5 * np.linalg.norm(np.cross(nodes[tr[:, 1]] - nodes[tr[:, 0]],
                                                         nodes[tr[:, 2]] - nodes[tr[:, 0]]), axis=1)
                    uv_tris.append(uv[tr])
                    tri_face.append(np.full(len(tr), fid, np.int32))
                    tri_area.append(area)
                fid += 1
    if not uv_tris or np.concatenate(tri_area).sum() <= 0:
        raise ValueError("the model has no surface area to sample")
    uv_tris = np.concatenate(uv_tris)
    tri_face = np.concatenate(tri_face)
    tri_area = np.concatenate(tri_area)
    prob = tri_area / tri_area.sum()
    pts, nrm, fids = [], [], []
    drawn = 0
    with quiet():
        while len(pts) < samples and drawn < 20 * samples + 1000:
            need = samples - len(pts)
            picks = rng.choice(len(prob), size=need, p=prob)
            r = rng.random((need, 2))
            flip = r.sum(1) > 1.0
            r[flip] = 1.0 - r[flip]
            tri = uv_tris[picks]
            uvs = tri[:, 0] + r[:, :1] * (tri[:, 1] - tri[:, 0]) + r[:, 1:] * (tri[:, 2] - tri[:, 0])
            drawn += need
            for f, (u, w) in zip(tri_face[picks], uvs):
                face = query.faces[f]
                if BRepClass_FaceClassifier(face, gp_Pnt2d(u, w), query._tol).State() != TopAbs_State.TopAbs_IN:
                    continue
                n = query.face_normal(int(f), u, w)
                if n is None:
                    continue
                pts.append(query._adaptors[f].Value(u, w).Coord())
                nrm.append(n / np.linalg.norm(n))
                fids.append(int(f))
    if len(pts) < samples:
        raise ValueError(f"could draw only {len(pts)} of {samples} surface samples")
    points = np.asarray(pts, np.float64)
    normals = np.asarray(nrm, np.float64)
    face_ids = np.asarray(fids, np.int32)
    diag = float(np.linalg.norm(query.body_hi.max(0) - query.body_lo.min(0)))
    segs, creases = _crease_polylines(bodies, edge_deflection or 1e-5 * diag, crease_angle)
    edge_distance = segment_distance(points, segs)
    body_ids = query.face_body[face_ids]
    for arr in (points, normals, face_ids, edge_distance, body_ids):
        arr.setflags(write=False)
    return SurfaceSamples(points, normals, face_ids, body_ids, edge_distance, creases)
