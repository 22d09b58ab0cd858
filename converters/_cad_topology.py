"""From raw leaf shapes to bodies: solids, sewn shells, open surfaces; validity; creases.

* Every ``TopoDS_Solid`` whose shells are all closed is a **solid** body.
* Faces that belong to no solid (IGES trimmed surfaces, loose faces, open shells)
  are sewn (``BRepBuilderAPI_Sewing``); each sewn shell that closes becomes a solid
  (``ShapeFix_Solid::SolidFromShell`` orients it), the rest stay an **open** body,
  which the converter signs by winding numbers and reports.
* ``BRepCheck_Analyzer`` checks each body; an invalid body is reported with the
  ids of the faces that fail on their own.
* :func:`crease_edges` tells sharp edges (creases, open boundaries) from smooth
  ones (seams, tangent fillet joins) for the sharp-edge analysis.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property

import numpy as np
from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Curve2d, BRepAdaptor_Surface
from OCP.BRepBuilderAPI import BRepBuilderAPI_Sewing
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepClass3d import BRepClass3d_SolidClassifier
from OCP.BRepLProp import BRepLProp_SLProps
from OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as AncestorMap
from OCP.ShapeFix import ShapeFix_Solid
from OCP.TopAbs import TopAbs_Orientation, TopAbs_ShapeEnum, TopAbs_State
from OCP.TopExp import TopExp
from OCP.TopoDS import TopoDS, TopoDS_Shape

from distmap.converters._cad_occt import ShapeMap, bbox, compound, indexed, part_of, quiet, shape_list
from distmap.converters._cad_read import RawCad

__all__ = ["BodyKind", "CadBody", "make_bodies", "check_shape", "free_edge_count", "crease_edges", "settle_orientation"]

logger = logging.getLogger(__name__)

_SOLID = TopAbs_ShapeEnum.TopAbs_SOLID
_SHELL = TopAbs_ShapeEnum.TopAbs_SHELL
_FACE = TopAbs_ShapeEnum.TopAbs_FACE
_EDGE = TopAbs_ShapeEnum.TopAbs_EDGE

#: Largest sewing tolerance taken from a file's stated resolution, as a fraction
#: of the loose faces' bounding-box diagonal.
_RESOLUTION_CAP = 1e-3


class BodyKind(StrEnum):
    """What a body is, which decides how its sign is found."""

    SOLID = "solid"  #: closed, oriented: inside is well defined
    OPEN = "open"  #: open shells or loose faces: signed by winding numbers, or unsigned


@dataclass(frozen=True, eq=False)
class CadBody:
    """One body of a CAD model.

    Attributes
    ----------
    name : str
        Unique within the model (a grid name when solids are converted separately).
    path : str
        Assembly path of the instance it came from.
    raw_shape : TopoDS_Shape
        The shape as read: a ``TopoDS_Solid`` for solids, a compound of shells
        and faces for open bodies.
    kind : BodyKind
    free_edges : int
        Boundary edges (bounding one face only; seams and degenerate edges excluded).
    sewn : bool
        True if sewing loose faces made it.
    valid : bool
        ``BRepCheck_Analyzer`` verdict.
    invalid_faces : tuple of int
        Face ids (``TopExp::MapShapes`` order within the body) that fail BRepCheck alone.
    inside_out : bool or None
        Whether a solid's faces point inward as read: False (the default) takes
        ``raw_shape`` as it is, True reverses it. None (solids as read from a
        file): not known yet; decided on the first use of :attr:`shape` by the
        classifier (about 2 ms a solid: 0.03 s for the 17 solids of
        ``occt_Motor-c.brep``, a fifth of its read), or before that, for free,
        by the sign of the tessellation's volume (:func:`settle_orientation`).
    shape : TopoDS_Shape
        The body with its faces outward (a property).
    """

    name: str
    path: str
    raw_shape: TopoDS_Shape
    kind: BodyKind
    free_edges: int = 0
    sewn: bool = False
    valid: bool = True
    invalid_faces: tuple[int, ...] = ()
    inside_out: bool | None = False

    @cached_property
    def shape(self) -> TopoDS_Shape:
        """The body, faces outward: ``raw_shape``, reversed when the solid is inside out."""
        flip = self.inside_out
        if flip is None:
            flip = self.kind is BodyKind.SOLID and _inside_out(self.raw_shape)
            _log_flip(self, flip)
        return self.raw_shape.Reversed() if flip else self.raw_shape

    @property
    def orientation_known(self) -> bool:
        return self.inside_out is not None or "shape" in self.__dict__


def settle_orientation(body: CadBody, inside_out: bool | None) -> bool:
    """Fix a solid's unknown orientation; True when :attr:`CadBody.shape` is ``raw_shape`` reversed.

    ``inside_out``: the caller's verdict (the tessellation's signed volume), or
    None to ask the classifier. A body whose orientation is known keeps it.
    """
    if inside_out is not None and not body.orientation_known:
        _log_flip(body, inside_out)
        # The cached_property's slot: the body stays immutable to its users.
        body.__dict__["shape"] = body.raw_shape.Reversed() if inside_out else body.raw_shape
    return body.shape is not body.raw_shape  # without a verdict, the property asks the classifier


def _log_flip(body: CadBody, flip: bool) -> None:
    if flip:
        # An inside-out solid (faces oriented inward): reversed, so that the
        # tessellation and the classifier agree on outside.
        logger.info("%s: solid %r is oriented inside out; reversed", body.path, body.name)


def free_edge_count(shape: TopoDS_Shape) -> int:
    """Edges of ``shape`` that bound exactly one face (not seams, not degenerate)."""
    anc = AncestorMap()
    TopExp.MapShapesAndUniqueAncestors_s(shape, _EDGE, _FACE, anc)
    n = 0
    for i in range(1, anc.Extent() + 1):
        edge = TopoDS.Edge(anc.FindKey(i))
        faces = anc.FindFromIndex(i)
        if faces.Size() != 1 or BRep_Tool.Degenerated_s(edge):
            continue
        if BRep_Tool.IsClosed_s(edge, TopoDS.Face(faces.First())):
            continue  # a seam: both sides are the same face
        n += 1
    return n


def check_shape(shape: TopoDS_Shape) -> tuple[bool, tuple[int, ...]]:
    """``(valid, invalid face ids)`` from ``BRepCheck_Analyzer``.

    OCP cannot hand back BRepCheck's status lists, so an invalid shape's faces are
    checked one by one to say which ones fail on their own (the list may be empty
    when only the assembly of faces is at fault, an orientation or a shell).
    """
    with quiet():
        if BRepCheck_Analyzer(shape, True, True).IsValid():  # geometric controls, in parallel
            return True, ()
        bad = tuple(i for i, f in enumerate(indexed(shape, _FACE)) if not BRepCheck_Analyzer(f).IsValid())
    return False, bad


def _inside_out(solid: TopoDS_Shape) -> bool:
    """True when a closed solid's faces point inward (the point at infinity classifies IN).

    Much cheaper than the sign of ``BRepGProp`` volume integrals (1.5 s for the
    17 solids of ``occt_Motor-c.brep``).
    """
    cls = BRepClass3d_SolidClassifier(solid)
    cls.PerformInfinitePoint(1e-9)
    return cls.State() == TopAbs_State.TopAbs_IN


def _unique_names(names: list[str]) -> list[str]:
    """``nut, nut, rod`` -> ``nut_1, nut_2, rod``: every repeated name gets a number."""
    counts: dict[str, int] = {}
    for n in names:
        counts[n] = counts.get(n, 0) + 1
    seen: dict[str, int] = {}
    out = []
    taken = set(n for n, c in counts.items() if c == 1)
    for n in names:
        if counts[n] == 1:
            out.append(n)
            continue
        k = seen.get(n, 0)
        while True:
            k += 1
            cand = f"{n}_{k}"
            if cand not in taken:
                break
        seen[n] = k
        taken.add(cand)
        out.append(cand)
    return out


def make_bodies(raw: RawCad, *, sew_tolerance: float | None = None) -> list[CadBody]:
    """Bodies of a raw model, with validity filled in.

    Parameters
    ----------
    raw : RawCad
    sew_tolerance : float, optional
        Sewing tolerance in model units; default ``1e-6`` of the loose faces'
        bounding box diagonal (at least OCCT's confusion tolerance, 1e-7), or the
        file's stated resolution (``RawCad.resolution``) where that is larger, up
        to ``1e-3`` of the diagonal.

    Returns
    -------
    list of CadBody
        Solids first in file order, then open bodies; names unique.
    """
    with quiet():  # once for all the checks below, which each enter it again
        return _make_bodies(raw, sew_tolerance)


def _make_bodies(raw: RawCad, sew_tolerance: float | None) -> list[CadBody]:
    pending: list[tuple[str, str, TopoDS_Shape, str]] = []  # name, path, shape, how
    for leaf in raw.leaves:
        solids = indexed(leaf.shape, _SOLID)
        in_solid = ShapeMap()
        for s in solids:
            TopExp.MapShapes_s(s, _FACE, in_solid)
            shells = indexed(s, _SHELL)
            if shells and all(BRep_Tool.IsClosed_s(sh) for sh in shells):
                pending.append((leaf.name, leaf.path, s, "solid"))
            else:
                pending.append((leaf.name, leaf.path, s, "open"))
        loose = [f for f in indexed(leaf.shape, _FACE) if not in_solid.Contains(f)]
        if not loose:
            continue
        tol = sew_tolerance
        if tol is None:
            box = bbox(compound(loose))
            diag = float(np.linalg.norm(box[1] - box[0])) if box is not None else 1.0
            tol = max(1e-6 * diag, 1e-7)
            if raw.resolution is not None:
                # Gaps under the file's stated resolution are not meant to be
                # there. Sewing at it is also cheaper: occt_bearing.iges (1e-4 mm,
                # 6e-4 of its diagonal) sews in 0.26 s against 0.36 s at 1e-6 of
                # the diagonal, to the same 25 free edges. Capped, since files
                # carry exporters' defaults as well as real figures.
                tol = max(tol, min(raw.resolution, _RESOLUTION_CAP * diag))
        with quiet():
            sewing = BRepBuilderAPI_Sewing(tol)
            for f in loose:
                sewing.Add(f)
            sewing.Perform()
            sewn = sewing.SewedShape()
        open_parts = []
        shells = indexed(sewn, _SHELL)
        in_shell = ShapeMap()
        for sh in shells:
            TopExp.MapShapes_s(sh, _FACE, in_shell)
            if BRep_Tool.IsClosed_s(sh):
                fix = ShapeFix_Solid()
                solid = fix.SolidFromShell(sh)
                pending.append((leaf.name, leaf.path, solid, "sewn"))
            else:
                open_parts.append(sh)
        open_parts += [f for f in indexed(sewn, _FACE) if not in_shell.Contains(f)]
        if open_parts:
            pending.append((leaf.name, leaf.path, compound(open_parts), "open"))
    order = sorted(range(len(pending)), key=lambda i: pending[i][3] == "open")
    pending = [pending[i] for i in order]
    names = _unique_names([p[0] for p in pending])
    bodies = []
    # Instances of one part under rigid placements (assembly parts placed many
    # times: 18 bodies, 5 parts in pythonocc_as1-oc-214.stp) share the verdict,
    # which neither a rigid motion nor a reversal changes: checked once per part.
    parts = ShapeMap()
    seen: dict[int, tuple[bool, tuple[int, ...]]] = {}
    for name, (_, path, shape, how) in zip(names, pending):
        if how == "open":
            valid, bad = check_shape(shape)
            bodies.append(CadBody(name=name, path=path, raw_shape=shape, kind=BodyKind.OPEN,
                                  free_edges=free_edge_count(shape), valid=valid, invalid_faces=bad))
            continue
        inst = part_of(shape)
        key = None if inst is None else parts.Add(inst[0])
        if key in seen:
            valid, bad = seen[key]
        else:
            valid, bad = check_shape(shape)  # the same verdict for the shape and its reverse
            if key is not None:
                seen[key] = (valid, bad)
        # Orientation is left open: the tessellation's signed volume settles it for
        # free, and anything else that needs it first asks the classifier.
        bodies.append(CadBody(name=name, path=path, raw_shape=shape, kind=BodyKind.SOLID, sewn=how == "sewn",
                              valid=valid, invalid_faces=bad, inside_out=None))
    return bodies


def _face_normal(face, u: float, v: float) -> np.ndarray | None:
    props = BRepLProp_SLProps(BRepAdaptor_Surface(face), u, v, 1, 1e-9)
    if not props.IsNormalDefined():
        return None
    n = np.array(props.Normal().Coord())
    if face.Orientation() == TopAbs_Orientation.TopAbs_REVERSED:
        n = -n
    return n


def crease_edges(shape: TopoDS_Shape, *, angle_deg: float = 1.0, probes: int = 5) -> list[bool]:
    """For each edge of ``shape`` (``TopExp::MapShapes`` order): is it a crease?

    A crease is an edge where the surface normal jumps by more than ``angle_deg``
    between its two faces, or a free (boundary) edge. Seams (the same face on both
    sides, smooth by construction) and degenerate edges (sphere poles) are not
    creases; nor are tangent joins such as a fillet meeting a plane.

    The normals of both faces are compared at ``probes`` points along the edge,
    evaluated through each face's own p-curve.
    """
    anc = AncestorMap()
    TopExp.MapShapesAndUniqueAncestors_s(shape, _EDGE, _FACE, anc)
    edge_map = ShapeMap()
    TopExp.MapShapes_s(shape, _EDGE, edge_map)
    cos_tol = np.cos(np.radians(angle_deg))
    out = []
    for i in range(1, edge_map.Extent() + 1):
        edge = TopoDS.Edge(edge_map.FindKey(i))
        if BRep_Tool.Degenerated_s(edge):
            out.append(False)
            continue
        idx = anc.FindIndex(edge)
        faces = [TopoDS.Face(f) for f in shape_list(anc.FindFromIndex(idx))] if idx else []
        if len(faces) == 1:
            out.append(not BRep_Tool.IsClosed_s(edge, faces[0]))
            continue
        if len(faces) != 2:
            out.append(True)  # non-manifold edge: treat as sharp
            continue
        sharp = False
        c2 = [BRepAdaptor_Curve2d(edge, f) for f in faces]
        t0, t1 = c2[0].FirstParameter(), c2[0].LastParameter()
        for t in np.linspace(t0, t1, probes + 2)[1:-1]:
            normals = []
            for c, f in zip(c2, faces):
                uv = c.Value(t)
                normals.append(_face_normal(f, uv.X(), uv.Y()))
            if normals[0] is None or normals[1] is None:
                continue
            if float(np.dot(normals[0], normals[1])) < cos_tol:
                sharp = True
                break
        out.append(sharp)
    return out
