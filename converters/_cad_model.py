"""A CAD model as bodies in one length unit: reading files and shapes, tessellating.

:func:`read_cad` reads STEP/STP (AP203, AP214, AP242, with the assembly tree and part
names, through OCCT's XCAF reader), IGES, OpenCASCADE ``.brep`` and build123d scripts
(run in a child interpreter); :func:`as_cad_model` takes build123d/OCP shapes handed to
the Python API. The length unit comes from the file (STEP/IGES), millimetres when it
has none. Loose faces are sewn and closed shells become solids
(:mod:`distmap.converters._cad_topology`); :func:`tessellate` meshes the bodies with an
absolute chordal deflection (:mod:`distmap.converters._cad_mesh`). Re-exported by
:mod:`distmap.converters.cad`, the public home of these names.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from distmap._deps import optional_import
from distmap.errors import InvalidInputError
from distmap.formats.transform import check_voxel_size
from distmap.progress import staged

__all__ = ["CAD_SUFFIXES", "CadModel", "read_cad", "as_cad_model", "tessellate"]

#: File suffixes and their readers.
CAD_SUFFIXES = {".step": "step", ".stp": "step", ".iges": "iges", ".igs": "iges",
                ".brep": "brep", ".brp": "brep", ".py": "build123d"}
#: Names OCCT gives unnamed shapes; replaced by the file stem.
_GENERIC_NAMES = {"COMPOUND", "COMPSOLID", "SOLID", "SHELL", "FACE", "SHAPE"}


def _ocp():
    optional_import("OCP", extra="cad")


# -- the model ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CadModel:
    """A CAD model as bodies, in one length unit.

    Attributes
    ----------
    source : str
        The file, or ``"<shape>"`` for an in-memory shape.
    format : str
        ``step``, ``iges``, ``brep``, ``build123d`` or ``shape``.
    unit : str
        Length unit of the geometry (a :data:`~distmap.units.UNIT_MM` key).
    source_unit : str or None
        The unit as the file writes it.
    bodies : tuple of CadBody
        See :class:`distmap.converters._cad_topology.CadBody` (``name``, ``path``,
        ``shape``, ``kind`` solid/open, ``free_edges``, ``sewn``, ``valid``,
        ``invalid_faces``).
    warnings : tuple of str
        What the caller should know (open bodies, invalid bodies, unknown units).
    """

    source: str
    format: str
    unit: str
    source_unit: str | None
    bodies: tuple
    warnings: tuple[str, ...] = ()

    @property
    def solids(self) -> int:
        return sum(b.kind.value == "solid" for b in self.bodies)

    @property
    def open_bodies(self) -> int:
        return sum(b.kind.value == "open" for b in self.bodies)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` (3,) float64 bounding box of all bodies (exact geometry)."""
        from distmap.converters._cad_occt import bbox, compound

        # One box of all bodies: only the faces that reach the model's sides are
        # fitted (occt_Motor-c.brep: 0.57 s body by body, 0.018 s at once).
        # raw_shape: a reversal moves no point, and .shape could run the classifier.
        box = bbox(compound(b.raw_shape for b in self.bodies), optimal=True)
        if box is None:
            raise InvalidInputError(f"{self.source}: the model has no geometry to bound")
        return box

    def summary(self) -> dict:
        """JSON-friendly description."""
        return {
            "source": self.source, "format": self.format, "unit": self.unit, "source_unit": self.source_unit,
            "bodies": [{"name": b.name, "path": b.path, "kind": b.kind.value, "free_edges": b.free_edges,
                        "sewn": b.sewn, "valid": b.valid, "invalid_faces": list(b.invalid_faces)}
                       for b in self.bodies],
            "warnings": list(self.warnings),
        }


#: Placeholder name of bodies whose file gives them none (see :func:`_name_unnamed`).
_UNNAMED = "\x00unnamed"


def _unnamed(name: str, stem: str) -> bool:
    """True for a name the file did not really give: empty, OCCT's generic type names, or the file stem.

    The readers fall back to the file stem for unnamed STEP/IGES labels and for
    BREP files and unlabelled script shapes.
    """
    return not name.strip() or name.upper() in _GENERIC_NAMES or name == stem


def _name_unnamed(bodies: list, stem: str) -> list:
    """Names for bodies the file leaves unnamed: the file stem for a lone body, else ``solid_0``, ``solid_1``...

    Open bodies are ``open_0``, ``open_1``... (they are not solids); numbers
    count in body order and skip names the file already uses.
    """
    unnamed = [b.name.startswith(_UNNAMED) for b in bodies]
    if not any(unnamed):
        return bodies
    if len(bodies) == 1:
        return [replace(bodies[0], name=stem)]
    taken = {b.name for b, u in zip(bodies, unnamed) if not u}
    counts = {"solid": 0, "open": 0}
    out = []
    for b, u in zip(bodies, unnamed):
        if u:
            kind = b.kind.value
            while f"{kind}_{counts[kind]}" in taken:
                counts[kind] += 1
            b = replace(b, name=f"{kind}_{counts[kind]}")
            taken.add(b.name)
            counts[kind] += 1
        out.append(b)
    return out


def _finish_model(raw, *, sew_tolerance) -> CadModel:
    from distmap.converters._cad_read import Leaf
    from distmap.converters._cad_topology import make_bodies

    stem = Path(raw.source).stem if raw.source != "<shape>" else "part"
    leaves = tuple(Leaf(name=_UNNAMED if _unnamed(lf.name, stem) else lf.name, path=lf.path, shape=lf.shape)
                   for lf in raw.leaves)
    raw = replace(raw, leaves=leaves)
    bodies = make_bodies(raw, sew_tolerance=sew_tolerance)
    if not bodies:
        raise InvalidInputError(f"{raw.source}: holds no solid and no face (an empty shape or an empty assembly)")
    bodies = _name_unnamed(bodies, stem)
    notes = []
    for b in bodies:
        if b.kind.value == "open":
            notes.append(f"body {b.name!r} is not a closed solid ({b.free_edges} free edges after sewing)")
        if not b.valid:
            faces = f" (faces {list(b.invalid_faces)[:10]})" if b.invalid_faces else ""
            notes.append(f"body {b.name!r} fails BRepCheck{faces}")
    return CadModel(source=raw.source, format=raw.format, unit=raw.unit, source_unit=raw.source_unit,
                    bodies=tuple(bodies), warnings=tuple(notes))


@staged("CAD: reading")
def read_cad(path, *, unit: str | None = None, sew_tolerance: float | None = None,
             script_timeout: float = 600.0) -> CadModel:
    """Read a CAD file into bodies.

    Parameters
    ----------
    path : path-like
        ``.step``/``.stp``, ``.iges``/``.igs``, ``.brep``/``.brp``, or a build123d
        script ``.py``. A script defines its part as (first found) the return value
        of a module-level ``build()`` function, a module-level ``result``, or a
        module-level ``part``; each may be a build123d shape, a ``BuildPart``
        context, an OCP shape, or a list of them (one body each). It runs in a
        child interpreter (``__name__ == "__distmap__"``, so a
        ``if __name__ == "__main__":`` viewer block is skipped).
    unit : str, optional
        Length unit to convert STEP/IGES geometry into (``mm``, ``cm``, ``m``,
        ``in``, ``ft``, ``um``); default the file's own. BREP files and scripts
        carry no unit and are taken to be in ``unit`` (default ``mm``).
    sew_tolerance : float, optional
        Sewing tolerance for loose faces, model units. Default 1e-6 of their
        bounding box diagonal, or an IGES file's stated resolution (global
        parameter 19) where that is larger, up to 1e-3 of the diagonal.
    script_timeout : float
        Seconds a build123d script may run.

    Returns
    -------
    CadModel

    Raises
    ------
    InvalidInputError
        Missing file, unknown suffix, a script that fails, a model with no face.
    FormatError
        A file OCCT cannot read.
    MissingDependencyError
        Without OCP (``pip install 'distmap[cad]'``).
    """
    _ocp()
    from distmap.converters import _cad_read as rd

    p = Path(path)
    kind = CAD_SUFFIXES.get(p.suffix.lower())
    if kind is None:
        raise InvalidInputError(f"{p}: not a CAD file; known suffixes: {', '.join(CAD_SUFFIXES)}")
    if kind == "step":
        raw = rd.read_step(p, unit=unit)
    elif kind == "iges":
        raw = rd.read_iges(p, unit=unit)
    elif kind == "brep":
        raw = rd.read_brep(p, unit=unit)
    else:
        raw = rd.read_script(p, unit=unit, timeout=script_timeout)
    if not raw.leaves:
        raise InvalidInputError(f"{p}: holds no shape (an empty model)")
    return _finish_model(raw, sew_tolerance=sew_tolerance)


def as_cad_model(obj, *, unit: str = "mm", name: str = "part", sew_tolerance: float | None = None) -> CadModel:
    """A :class:`CadModel` from a path, a build123d object, an OCP shape, or a list of them.

    build123d objects (``Part``, ``Solid``, ``Compound``, ``BuildPart``) and OCP
    ``TopoDS_Shape`` are copied (topology only, geometry shared), so later
    tessellation never touches the caller's shape. A build123d ``Compound`` with
    labelled children becomes one body per child.

    Parameters
    ----------
    obj : CadModel, path-like, build123d object, TopoDS_Shape, or list of those
    unit : str
        Unit of in-memory shapes (they carry none); for paths see :func:`read_cad`.
    name : str
        Body name for unlabelled shapes.
    """
    if isinstance(obj, CadModel):
        return obj
    if isinstance(obj, (str, Path)):
        return read_cad(obj, unit=None if unit == "mm" else unit, sew_tolerance=sew_tolerance)
    _ocp()
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Copy

    from distmap.converters._cad_read import Leaf, RawCad, _check_unit
    from distmap.converters._cad_script_runner import _shapes

    unit = _check_unit(unit) or "mm"
    try:
        pairs = _shapes(obj, name, "a CAD path, a build123d shape, a BuildPart or an OCP TopoDS_Shape")
    except TypeError as exc:
        raise InvalidInputError(str(exc)) from None
    if any(s.IsNull() for _, s in pairs):
        raise InvalidInputError("the shape is null (empty)")
    raw = RawCad(source="<shape>", format="shape", unit=unit, source_unit=None,
                 leaves=tuple(Leaf(name=n, path=n, shape=BRepBuilderAPI_Copy(s, False, False).Shape())
                              for n, s in pairs))
    return _finish_model(raw, sew_tolerance=sew_tolerance)


@staged("CAD: tessellating")
def tessellate(model, *, deflection: float, angle: float = 0.5):
    """Triangle mesh of a model with an absolute chordal deflection.

    Parameters
    ----------
    model : CadModel or anything :func:`as_cad_model` takes
    deflection : float
        Absolute chordal deflection, model units (> 0).
    angle : float
        Angular deflection, radians (> 0).

    Returns
    -------
    CadMesh
        ``vertices`` (V, 3) float64, ``triangles`` (T, 3) int32 (outward),
        ``face_ids``, ``body_ids``, ``achieved_deflection``, ``curvature``; see
        :class:`distmap.converters._cad_mesh.CadMesh`.
    """
    model = as_cad_model(model)
    deflection = check_voxel_size(deflection, name="deflection")
    angle = check_voxel_size(angle, name="angle")
    from distmap.converters._cad_mesh import tessellate_bodies

    return tessellate_bodies(list(model.bodies), deflection=deflection, angle=angle)

