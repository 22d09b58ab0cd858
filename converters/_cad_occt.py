"""Small OpenCASCADE (OCP) helpers shared by the CAD modules.

Imported only through :mod:`distmap.converters.cad`, which checks that OCP is
installed first (``pip install 'distmap[cad]'``).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import numpy as np
from OCP.Bnd import Bnd_Box
from OCP.BRep import BRep_Builder
from OCP.BRepBndLib import BRepBndLib
from OCP.collections import IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher as ShapeMap
from OCP.Message import Message
from OCP.TopAbs import TopAbs_Orientation, TopAbs_ShapeEnum
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Compound, TopoDS_Shape

__all__ = ["quiet", "indexed", "bbox", "compound", "ShapeMap", "shape_list", "rigid_placement",
           "part_of"]

_DOWNCAST = {
    TopAbs_ShapeEnum.TopAbs_COMPOUND: TopoDS.Compound,
    TopAbs_ShapeEnum.TopAbs_COMPSOLID: TopoDS.CompSolid,
    TopAbs_ShapeEnum.TopAbs_SOLID: TopoDS.Solid,
    TopAbs_ShapeEnum.TopAbs_SHELL: TopoDS.Shell,
    TopAbs_ShapeEnum.TopAbs_FACE: TopoDS.Face,
    TopAbs_ShapeEnum.TopAbs_WIRE: TopoDS.Wire,
    TopAbs_ShapeEnum.TopAbs_EDGE: TopoDS.Edge,
    TopAbs_ShapeEnum.TopAbs_VERTEX: TopoDS.Vertex,
}


#: Open :func:`quiet` blocks, in all threads, and the printers the first one detached;
#: only the last one to close puts them back.
_QUIET_DEPTH = 0
_QUIET_PRINTERS: list = []
_QUIET_LOCK = threading.Lock()


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Detach OCCT's default message printers for the duration of the block.

    OCCT's readers write progress and parse errors straight to stdout; a library
    must not print, so the printers are removed and put back afterwards (the
    caller turns failures into exceptions with their own message).

    Re-entrant: a block inside another costs nothing, where detaching and
    restoring costs about 1 ms from Python (reading OCP's printer sequence;
    ``occt_Motor-c.brep`` entered 40 blocks per conversion, one per body check).
    Like OCCT's messenger, it is process-wide: blocks open in several threads
    (conversions on ``thread_map``) count together, and the printers come back
    when the last of them closes, whichever thread opened the first.
    """
    global _QUIET_DEPTH
    with _QUIET_LOCK:
        if _QUIET_DEPTH == 0:
            messenger = Message.DefaultMessenger_s()
            seq = messenger.Printers()
            _QUIET_PRINTERS[:] = [seq.Value(i) for i in range(1, seq.Length() + 1)]
            for p in _QUIET_PRINTERS:
                messenger.RemovePrinter(p)
        _QUIET_DEPTH += 1
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _QUIET_DEPTH -= 1
            if _QUIET_DEPTH == 0:
                messenger = Message.DefaultMessenger_s()
                for p in _QUIET_PRINTERS:
                    messenger.AddPrinter(p)
                _QUIET_PRINTERS.clear()


def indexed(shape: TopoDS_Shape, kind: TopAbs_ShapeEnum) -> list:
    """Unique sub-shapes of ``kind`` in ``TopExp::MapShapes`` order, downcast.

    This order defines face and edge ids everywhere in distmap's CAD code.
    """
    m = ShapeMap()
    TopExp.MapShapes_s(shape, kind, m)
    cast = _DOWNCAST[kind]
    return [cast(m.FindKey(i)) for i in range(1, m.Extent() + 1)]


def compound(shapes) -> TopoDS_Compound:
    """A compound of ``shapes`` (shared, not copied)."""
    comp = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(comp)
    for s in shapes:
        builder.Add(comp, s)
    return comp


def shape_list(shapes) -> list:
    """An ``NCollection_List`` of shapes as a Python list.

    Python iteration over OCP's lists costs about a millisecond per list; the
    usual one or two entries (faces of an edge) are read with ``First``/``Last``.
    """
    n = shapes.Size()
    if n == 0:
        return []
    if n == 1:
        return [shapes.First()]
    if n == 2:
        return [shapes.First(), shapes.Last()]
    return list(shapes)


def bbox(shape: TopoDS_Shape, *, optimal: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """Axis-aligned ``(lo, hi)`` of a shape as (3,) float64, or None when void.

    ``optimal`` gives ``BRepBndLib::AddOptimal``'s box (the exact geometry, no
    tolerance) instead of the control-point box, which can be much larger for
    B-splines; see :func:`_optimal_box` for how it is found.
    """
    if optimal:
        return _optimal_box(shape)
    box = Bnd_Box()
    BRepBndLib.Add_s(shape, box, False)
    return _corners(box)


def _corners(box: Bnd_Box) -> tuple[np.ndarray, np.ndarray] | None:
    if box.IsVoid():
        return None
    lo = np.array(box.CornerMin().Coord(), dtype=np.float64)
    hi = np.array(box.CornerMax().Coord(), dtype=np.float64)
    return lo, hi


def _optimal_box(shape: TopoDS_Shape) -> tuple[np.ndarray, np.ndarray] | None:
    """``BRepBndLib::AddOptimal``'s box, fitting only the faces that can reach its sides.

    AddOptimal's box is the union of each face's exact extent (plus edges outside
    faces and vertices outside edges), and fitting one is a minimisation: 1.0 s
    for the 1,000-odd faces of ``occt_Motor-c.brep``, 0.8 s for the bearing's 213
    B-spline faces. A face's quick box (``BRepBndLib::Add``: control points and
    curve extents, enlarged by the tolerance) holds its exact extent, so along
    each of the six directions faces are fitted in the order of their quick
    bound until none can pass what is fitted: the same union, bit for bit, from
    the few faces that make it.
    """
    faces = indexed(shape, TopAbs_ShapeEnum.TopAbs_FACE)
    loose = (TopExp_Explorer(shape, TopAbs_ShapeEnum.TopAbs_EDGE, TopAbs_ShapeEnum.TopAbs_FACE).More()
             or TopExp_Explorer(shape, TopAbs_ShapeEnum.TopAbs_VERTEX, TopAbs_ShapeEnum.TopAbs_EDGE).More())
    if len(faces) < 2 or loose:
        return _corners(_add_optimal(shape))
    quick = np.empty((len(faces), 6))
    for i, f in enumerate(faces):
        box = Bnd_Box()
        BRepBndLib.Add_s(f, box, False)
        quick[i] = (np.inf,) * 3 + (-np.inf,) * 3 if box.IsVoid() else box.CornerMin().Coord() + box.CornerMax().Coord()
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    fitted = np.zeros(len(faces), bool)
    for axis in range(3):
        for side in (-1, 1):
            bound = quick[:, axis] if side < 0 else quick[:, 3 + axis]
            for i in np.argsort(side * -bound, kind="stable"):
                if (bound[i] >= lo[axis]) if side < 0 else (bound[i] <= hi[axis]):
                    break  # no face left can pass this side
                if not fitted[i]:
                    fitted[i] = True
                    got = _corners(_add_optimal(faces[i]))
                    if got is not None:
                        np.minimum(lo, got[0], out=lo)
                        np.maximum(hi, got[1], out=hi)
    return (lo, hi) if fitted.any() and np.isfinite(lo).all() else None


def _add_optimal(shape: TopoDS_Shape) -> Bnd_Box:
    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    return box


def rigid_placement(shape: TopoDS_Shape) -> np.ndarray | None:
    """The (3, 4) matrix ``[R | t]`` of a shape's location if it is a rigid motion, else None.

    Rigid: ``R`` orthonormal with determinant +1 (no scale, no mirror), so
    distances, curvatures and the side a face faces do not change.
    """
    trsf = shape.Location().Transformation()
    m = np.array([[trsf.Value(r, c) for c in range(1, 5)] for r in range(1, 4)])
    rot = m[:, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-12 or np.linalg.det(rot) <= 0:
        return None
    return m


def part_of(shape: TopoDS_Shape) -> tuple[TopoDS_Shape, np.ndarray | None, bool] | None:
    """``(part, placement, reversed)`` of an instance, or None if its placement is not rigid.

    The part is the shared ``TShape`` unplaced and forward; ``shape`` is the part
    moved by ``placement`` (None: the identity) and reversed if ``reversed``.
    Assemblies place one part many times, and what does not change under a
    rigid motion (validity, orientation, a mesh's deviation) need only be found
    once per part.
    """
    placement = None
    if not shape.Location().IsIdentity():
        placement = rigid_placement(shape)
        if placement is None:
            return None
    part = shape.Located(TopLoc_Location()).Oriented(TopAbs_Orientation.TopAbs_FORWARD)
    return part, placement, shape.Orientation() == TopAbs_Orientation.TopAbs_REVERSED
