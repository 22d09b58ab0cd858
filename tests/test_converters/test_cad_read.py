"""CAD reading (:mod:`distmap.converters._cad_read`, :mod:`distmap.converters._cad_model`):
readers, units, sewing, build123d scripts, bounds and the topology checks.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

pytest.importorskip("OCP")

from cad_parts import CAD, SAMPLES, needs_data  # noqa: E402
from distmap.converters import cad  # noqa: E402
from distmap.errors import FormatError, InvalidInputError  # noqa: E402


# -- readers and units ----------------------------------------------------------------
@pytest.mark.parametrize("unit, half", [(None, 1.0), ("mm", 10.0), ("m", 0.01)], ids=["file-cm", "mm", "m"])
def test_step_units_follow_the_file_or_the_request(unit, half):
    m = cad.read_cad(SAMPLES / "axom_tet.step", unit=unit)
    lo, hi = m.bounds()
    assert m.unit == (unit or "cm") and m.source_unit == "centimetre"
    assert np.allclose(lo, -half, rtol=1e-5) and np.allclose(hi, half, rtol=1e-5)


@needs_data
def test_step_assembly_names_paths_and_units():
    m = cad.read_cad(CAD / "pythonocc_as1-oc-214.stp")
    assert len(m.bodies) == 18 and m.solids == 18 and m.unit == "mm"
    names = [b.name for b in m.bodies]
    assert len(set(names)) == 18
    assert sum(n.startswith("nut") for n in names) == 8 and sum(n.startswith("bolt") for n in names) == 6
    assert any("rod-assembly" in b.path for b in m.bodies)
    rc = cad.read_cad(CAD / "vtkdata_red_cube_blue_cylinder.step")
    assert sorted(b.name for b in rc.bodies) == ["blue_cylinder", "red_cube"] and rc.unit == "m"


@needs_data
@pytest.mark.parametrize("name, free_edges", [("occt_shell1_open.brep", 39), ("occt_bearing.iges", 25)],
                         ids=["open-shell", "iges-surfaces"])
def test_non_solids_are_sewn_and_reported_open(name, free_edges):
    m = cad.read_cad(CAD / name)
    (body,) = m.bodies
    assert body.kind.value == "open" and body.free_edges == free_edges
    assert m.warnings and "not a closed solid" in m.warnings[0]


def _box_faces_apart(gap: float):
    """The six faces of a unit cube, loose, the top one lifted by ``gap``."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Trsf, gp_Vec

    from distmap.converters._cad_occt import bbox, compound, indexed
    from distmap.converters._cad_topology import _FACE

    faces = indexed(BRepPrimAPI_MakeBox(1.0, 1.0, 1.0).Shape(), _FACE)
    lift = gp_Trsf()
    lift.SetTranslation(gp_Vec(0.0, 0.0, gap))
    out = []
    for f in faces:
        lo, _ = bbox(f)
        out.append(BRepBuilderAPI_Transform(f, lift, True).Shape() if lo[2] > 0.5 else f)
    return compound(out)


@pytest.mark.parametrize("gap, resolution, sew_tolerance, kind", [
    (1e-4, None, None, "open"),  # 1e-6 of the diagonal: the gap stays
    (1e-4, 2e-4, None, "solid"),  # the file's resolution sews it
    (1e-4, 2e-4, 1e-6, "open"),  # an explicit tolerance wins
    (1e-2, 1.0, None, "open"),  # a resolution over 1e-3 of the diagonal is capped
    (1e-2, None, 2e-2, "solid"),  # ... though the gap can be sewn
], ids=["default", "resolution", "explicit", "capped", "sewable"])
def test_loose_faces_are_sewn_at_the_files_resolution(gap, resolution, sew_tolerance, kind):
    from distmap.converters._cad_read import Leaf, RawCad
    from distmap.converters._cad_topology import make_bodies

    raw = RawCad(source="<shape>", format="shape", unit="mm", source_unit=None,
                 leaves=(Leaf(name="box", path="box", shape=_box_faces_apart(gap)),), resolution=resolution)
    (body,) = make_bodies(raw, sew_tolerance=sew_tolerance)
    assert body.kind.value == kind
    assert body.free_edges == (0 if kind == "solid" else 8)


@needs_data
def test_iges_resolution_is_read_in_model_units():
    from distmap.converters._cad_read import read_iges

    # Global parameter 19 of occt_bearing.iges: 0.0001, in millimetres (parameter 14, flag 2).
    assert read_iges(CAD / "occt_bearing.iges").resolution == pytest.approx(1e-4, rel=1e-12)
    assert read_iges(CAD / "occt_bearing.iges", unit="cm").resolution == pytest.approx(1e-5, rel=1e-12)


@pytest.mark.parametrize(
    "content, suffix, error, match",
    [
        (b"garbage\nnot a step\n", ".step", FormatError, "not a readable STEP file"),
        (b"ISO-10303-21;\nHEADER;\nENDSEC;\nDATA;\nENDSEC;\nEND-ISO-10303-21;\n", ".stp", FormatError,
         "holds no shape"),
        (b"", ".step", FormatError, "the file is empty"),
        (b"garbage\n", ".iges", FormatError, "(not a readable IGES file|IGES file holds no shape)"),
        (b"garbage\n", ".brep", FormatError, "not a readable OpenCASCADE BREP"),
    ],
    ids=["garbage-step", "empty-step", "zero-bytes", "garbage-iges", "garbage-brep"],
)
def test_bad_files_name_the_file(tmp_path, content, suffix, error, match):
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(content)
    with pytest.raises(error, match=match) as info:
        cad.read_cad(path)
    assert str(path) in str(info.value)


def test_missing_file_and_unknown_unit(tmp_path):
    with pytest.raises(InvalidInputError, match="no such file"):
        cad.read_cad(tmp_path / "nope.step")
    with pytest.raises(InvalidInputError, match="unit must be one of"):
        cad.read_cad(SAMPLES / "axom_tet.step", unit="parsec")


def test_empty_shape_is_refused():
    from OCP.BRep import BRep_Builder
    from OCP.TopoDS import TopoDS_Compound

    comp = TopoDS_Compound()
    BRep_Builder().MakeCompound(comp)
    with pytest.raises(InvalidInputError, match="no solid and no face"):
        cad.as_cad_model(comp)


# -- build123d scripts ----------------------------------------------------------------
# The runner takes build123d objects and plain OCP shapes alike; importing build123d
# costs about 14 s of CPU, so the fast tests script with OCP and one slow test uses
# build123d itself.
_BOX = "from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder\n"
SCRIPTS = {
    # build() wins over a module-level part; the __main__ block (a viewer) is skipped.
    "build": (_BOX + "part = BRepPrimAPI_MakeCylinder(1, 4).Shape()\n"
              "def build():\n    return BRepPrimAPI_MakeBox(10, 20, 30).Shape()\n"
              "if __name__ == '__main__':\n    raise SystemExit('viewer block must not run')\n"),
    "result": _BOX +
    "result = [BRepPrimAPI_MakeBox(10, 20, 30).Shape(), BRepPrimAPI_MakeCylinder(1, 4).Shape()]\n",
}


@pytest.mark.parametrize("kind", list(SCRIPTS), ids=list(SCRIPTS))
def test_scripts_define_their_part_by_build_result_or_part(tmp_path, kind):
    path = tmp_path / f"{kind}.py"
    path.write_text(SCRIPTS[kind])
    m = cad.read_cad(path)
    assert m.format == "build123d" and m.unit == "mm"
    assert len(m.bodies) == (2 if kind == "result" else 1)
    lo, hi = m.bounds()
    assert np.allclose(hi - lo, [10, 20, 30] if kind != "result" else [11, 21, 30], atol=1e-6)


@pytest.mark.slow
def test_build123d_script_and_objects(tmp_path):
    path = tmp_path / "bracket.py"
    path.write_text(textwrap.dedent("""\
        from build123d import BuildPart, Box, Cylinder, Mode
        with BuildPart() as part:
            Box(10, 20, 30)
            Cylinder(3, 30, mode=Mode.SUBTRACT)
        """))
    m = cad.read_cad(path)
    assert m.solids == 1
    from build123d import Box

    box = Box(2, 2, 2)
    mesh = cad.tessellate(box, deflection=0.01)
    assert mesh.triangle_count == 12
    res = cad.cad_to_sdf(m, voxel_size=1.0)
    g = res.grids.surface
    assert g.sample_trilinear([[0.0, 0.0, 0.0]])[0] > 0  # the hole
    assert g.sample_trilinear([[4.0, 8.0, 0.0]])[0] < 0  # the wall


@pytest.mark.parametrize(
    "source, match",
    [
        ("raise RuntimeError('boom in the script')\n", "script failed: RuntimeError: boom in the script"),
        ("x = 1\n", "defines no part"),
        ("import sys\nsys.exit(3)\n", r"sys.exit\(3\)"),
        ("result = 42\n", "expected a build123d shape"),
    ],
    ids=["raises", "no-part", "exits", "not-a-shape"],
)
def test_failing_scripts_name_the_file(tmp_path, source, match):
    path = tmp_path / "bad_part.py"
    path.write_text(source)
    with pytest.raises(InvalidInputError, match=match) as info:
        cad.read_cad(path)
    assert str(path) in str(info.value)


def test_api_shapes_are_copied_not_meshed_in_place():
    from OCP.BRep import BRep_Tool
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.TopAbs import TopAbs_ShapeEnum
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters._cad_occt import indexed

    box = BRepPrimAPI_MakeBox(2, 2, 2).Shape()
    mesh = cad.tessellate(box, deflection=0.01)
    assert mesh.triangle_count == 12
    face = indexed(box, TopAbs_ShapeEnum.TopAbs_FACE)[0]
    assert BRep_Tool.Triangulation_s(face, TopLoc_Location()) is None


def test_tessellation_ignores_earlier_and_stored_triangulations(tmp_path):
    """Meshing in place strips what was there before and what it made: the request alone decides."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeSphere
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_ShapeEnum
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters._cad_occt import indexed

    def triangulated(model):
        faces = [f for b in model.bodies for f in indexed(b.raw_shape, TopAbs_ShapeEnum.TopAbs_FACE)]
        return [BRep_Tool.Triangulation_s(f, TopLoc_Location()) is not None for f in faces]

    plain = BRepPrimAPI_MakeSphere(5.0).Shape()
    BRepTools.Write_s(plain, str(tmp_path / "plain.brep"))
    BRepMesh_IncrementalMesh(plain, 0.002, False, 0.5, True)
    BRepTools.Write_s(plain, str(tmp_path / "meshed.brep"))  # the fine triangulation goes with it
    want = {d: cad.tessellate(cad.read_cad(tmp_path / "plain.brep"), deflection=d) for d in (0.05, 0.01)}
    assert want[0.05].triangle_count < want[0.01].triangle_count < 0.5 * 25_000  # the stored mesh's size
    m = cad.read_cad(tmp_path / "meshed.brep")
    assert all(triangulated(m))
    for deflection in (0.05, 0.01, 0.05):  # the stored mesh, then a finer pass before a coarser one
        got = cad.tessellate(m, deflection=deflection)
        assert not any(triangulated(m))
        np.testing.assert_array_equal(got.vertices, want[deflection].vertices)
        np.testing.assert_array_equal(got.triangles, want[deflection].triangles)


def _add_optimal_box(shape):
    """Oracle: ``BRepBndLib::AddOptimal`` over the whole shape."""
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    return np.array([box.CornerMin().Coord(), box.CornerMax().Coord()])


def test_optimal_box_fits_only_the_faces_at_its_sides_and_matches_add_optimal(monkeypatch):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder, BRepPrimAPI_MakeTorus
    from OCP.gp import gp_Pnt

    from distmap.converters import _cad_occt as co

    fitted = []
    real = co._add_optimal
    monkeypatch.setattr(co, "_add_optimal", lambda s: (fitted.append(s.ShapeType().name), real(s))[1])
    torus = BRepPrimAPI_MakeTorus(5.0, 1.0).Shape()
    parts = [BRepPrimAPI_MakeBox(gp_Pnt(20, 0, 0), 1.0, 1.0, 1.0).Shape(), BRepPrimAPI_MakeCylinder(2.0, 3.0).Shape(),
             torus]
    shape = co.compound(parts)
    got = co.bbox(shape, optimal=True)
    np.testing.assert_array_equal(np.array(got), _add_optimal_box(shape))  # bit for bit
    n_faces = len(co.indexed(shape, co.TopAbs_ShapeEnum.TopAbs_FACE))
    assert fitted and set(fitted) == {"TopAbs_FACE"} and len(fitted) < n_faces
    fitted.clear()
    # An edge outside any face is part of the box: the whole shape is fitted at once.
    with_edge = co.compound(parts + [BRepBuilderAPI_MakeEdge(gp_Pnt(0, 0, 9), gp_Pnt(0, 0, 12)).Edge()])
    got = co.bbox(with_edge, optimal=True)
    np.testing.assert_array_equal(np.array(got), _add_optimal_box(with_edge))
    assert got[1][2] == pytest.approx(12.0) and fitted == ["TopAbs_COMPOUND"]


@needs_data
@pytest.mark.parametrize("name", ["occt_Motor-c.brep", "occt_bearing.iges", "pythonocc_as1-oc-214.stp"])
def test_model_bounds_match_add_optimal_on_every_body(name):
    m = cad.read_cad(CAD / name)
    want = np.array([_add_optimal_box(b.raw_shape) for b in m.bodies])
    np.testing.assert_array_equal(np.array(m.bounds()), [want[:, 0].min(0), want[:, 1].max(0)])


# -- topology -------------------------------------------------------------------------
def test_invalid_body_is_refused_unless_allowed():
    from OCP.BRep import BRep_Builder
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.TopAbs import TopAbs_ShapeEnum
    from OCP.TopoDS import TopoDS_Shell, TopoDS_Solid

    from distmap.converters._cad_occt import indexed

    box = BRepPrimAPI_MakeBox(4, 4, 4).Shape()
    b = BRep_Builder()
    shell = TopoDS_Shell()
    b.MakeShell(shell)
    for i, f in enumerate(indexed(box, TopAbs_ShapeEnum.TopAbs_FACE)):
        b.Add(shell, f.Reversed() if i == 0 else f)  # one face turned inside out
    solid = TopoDS_Solid()
    b.MakeSolid(solid)
    b.Add(solid, shell)
    model = cad.as_cad_model(solid)
    assert not model.bodies[0].valid and "fails BRepCheck" in model.warnings[0]
    with pytest.raises(InvalidInputError, match="fail BRepCheck"):
        cad.cad_to_sdf(model, voxel_size=1.0)
    res = cad.cad_to_sdf(model, voxel_size=1.0, allow_invalid=True, sign="winding")
    assert res.grids.surface.metadata["cad_invalid_bodies"] == 1


def test_crease_edges_tell_seams_and_tangent_joins_from_creases():
    from OCP.BRepFilletAPI import BRepFilletAPI_MakeFillet
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder, BRepPrimAPI_MakeSphere
    from OCP.TopAbs import TopAbs_ShapeEnum

    from distmap.converters._cad_occt import indexed
    from distmap.converters._cad_topology import crease_edges

    assert sum(crease_edges(BRepPrimAPI_MakeSphere(3.0).Shape())) == 0
    cyl = crease_edges(BRepPrimAPI_MakeCylinder(2.0, 5.0).Shape())
    assert len(cyl) == 3 and sum(cyl) == 2  # two circles; the seam is smooth
    box = BRepPrimAPI_MakeBox(4.0, 4.0, 4.0).Shape()
    mk = BRepFilletAPI_MakeFillet(box)
    mk.Add(1.0, indexed(box, TopAbs_ShapeEnum.TopAbs_EDGE)[0])  # round one edge of the box
    flags = crease_edges(mk.Shape())
    # 12 box edges, one replaced by a fillet face: its 2 tangent joins are smooth,
    # the 11 remaining box edges and the fillet's 2 end arcs are creases.
    assert len(flags) == 15 and sum(flags) == 13
