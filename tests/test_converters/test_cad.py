"""CAD converter: readers, units, bodies, tessellation, exact distances, truth, CLI.

Numbers are checked against analytic truth where the part has one (the radius-5
sphere, the tetrahedron) and against OCCT's own ``BRepExtrema_DistShapeShape`` +
``BRepClass3d_SolidClassifier`` (a slow, obvious oracle) elsewhere.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from conftest import DATA, REPO

pytest.importorskip("OCP")

from distmap.cli import main  # noqa: E402
from distmap.converters import cad  # noqa: E402
from distmap.converters.dispatch import convert_path  # noqa: E402
from distmap.errors import FormatError, InvalidInputError, ResourceLimitError  # noqa: E402

CAD = DATA / "cad"
SAMPLES = REPO / "samples"
needs_data = pytest.mark.skipif(not CAD.is_dir(), reason=f"shared CAD data not found at {CAD}")


@pytest.fixture(scope="module")
def sphere():
    return cad.read_cad(SAMPLES / "axom_revolved_sphere.step")


@pytest.fixture(scope="module")
def tet():
    return cad.read_cad(SAMPLES / "axom_tet.step")


def _tet_vertices(model) -> np.ndarray:
    mesh = cad.tessellate(model, deflection=0.01)
    return np.unique(np.round(mesh.vertices, 9), axis=0)


# -- oracles --------------------------------------------------------------------------
def _seg_dist(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _tet_sdf(p, verts):
    """Signed distance to a tetrahedron: faces, edges, vertices by brute force."""
    c = verts.mean(0)
    faces = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]
    planes = []
    for f in faces:
        a, b, cc = verts[list(f)]
        n = np.cross(b - a, cc - a)
        n /= np.linalg.norm(n)
        if (c - a) @ n > 0:
            n = -n
        planes.append((a, n))
    s = np.stack([(p - a) @ n for a, n in planes], 1)
    inside = (s < 0).all(1)
    d = np.full(len(p), np.inf)
    for (a, n), f in zip(planes, faces):
        q = p - ((p - a) @ n)[:, None] * n
        tri = verts[list(f)]
        # q inside triangle: same side of all three edges within the plane.
        ok = np.ones(len(p), bool)
        for i in range(3):
            e0, e1 = tri[i], tri[(i + 1) % 3]
            other = tri[(i + 2) % 3]
            side = np.cross(e1 - e0, q - e0) @ n
            ref = np.cross(e1 - e0, other - e0) @ n
            ok &= side * ref >= 0
        d = np.where(ok, np.minimum(d, np.abs((p - a) @ n)), d)
    for i in range(4):
        for j in range(i + 1, 4):
            d = np.minimum(d, _seg_dist(p, verts[i], verts[j]))
    return np.where(inside, -d, d)


def _occt_signed(shape, points):
    """Oracle: fresh DistShapeShape to the shells plus the solid classifier, point by point."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
    from OCP.BRepClass3d import BRepClass3d_SolidClassifier
    from OCP.BRepExtrema import BRepExtrema_DistShapeShape
    from OCP.gp import gp_Pnt
    from OCP.TopAbs import TopAbs_ShapeEnum, TopAbs_State
    from OCP.TopExp import TopExp_Explorer

    shell = TopExp_Explorer(shape, TopAbs_ShapeEnum.TopAbs_SHELL).Current()
    out = []
    for p in points:
        v = BRepBuilderAPI_MakeVertex(gp_Pnt(*p)).Vertex()
        d = BRepExtrema_DistShapeShape(v, shell).Value()
        cls = BRepClass3d_SolidClassifier(shape)
        cls.Perform(gp_Pnt(*p), 1e-9)
        out.append(-d if cls.State() == TopAbs_State.TopAbs_IN else d)
    return np.array(out)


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


# -- tessellation ---------------------------------------------------------------------
@pytest.mark.parametrize("deflection", [0.1, 0.02], ids=["coarse", "fine"])
def test_tessellation_is_watertight_outward_and_within_its_stated_deflection(sphere, deflection):
    mesh = cad.tessellate(sphere, deflection=deflection)
    v, t = mesh.vertices, mesh.triangles
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # closed, manifold: the weld worked, poles included
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert 0.97 * 4 / 3 * np.pi * 125 < volume < 4 / 3 * np.pi * 125  # inscribed, outward
    probe = np.concatenate([(a + b + c) / 3, (a + b) / 2, (b + c) / 2, (c + a) / 2])
    deviation = np.abs(np.linalg.norm(probe, axis=1) - 5.0).max()
    assert deviation <= mesh.achieved_deflection * (1 + 1e-9)
    assert mesh.achieved_deflection <= 2.0 * deflection  # the re-mesh threshold
    assert mesh.curvature == pytest.approx(0.4)


@needs_data
def test_weld_is_topological_for_faces_with_locations():
    m = cad.read_cad(CAD / "occt_Motor-c.brep")
    mesh = cad.tessellate(cad.CadModel(m.source, m.format, m.unit, None, m.bodies[:3]), deflection=0.5)
    for b in range(3):
        t = mesh.triangles[mesh.body_ids == b]
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all()


@needs_data
@pytest.mark.parametrize("name", ["occt_Motor-c.brep", "occt_shell1_open.brep"])
def test_bulk_triangulation_read_is_node_by_node_bit_for_bit(name):
    """The BinTools stream gives OCP's own nodes, triangles and UV nodes, also for a triangulation listed twice."""
    from OCP.BRep import BRep_Tool
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm

    m = cad.read_cad(CAD / name)
    tris = []
    with cm._meshed_bodies(list(m.bodies), 0.5, 0.5) as shapes:
        for meshed in shapes:
            for face in cm.indexed(meshed, cm._FACE):
                tri = BRep_Tool.Triangulation_s(face, TopLoc_Location())
                if tri is not None:
                    tris.append(tri)
    tris = tris + tris[:3]  # the first three again: written once, read back for each
    got = cm._bulk_triangulations(tris)
    assert got is not None and len(got) == len(tris) > 50
    for tri, (v, t, uv) in zip(tris, got):
        n = tri.NbNodes()
        np.testing.assert_array_equal(v, [tri.Node(i).Coord() for i in range(1, n + 1)])
        np.testing.assert_array_equal(t, [tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)])
        assert (uv is None) == (not tri.HasUVNodes())
        if uv is not None:
            np.testing.assert_array_equal(uv, [tri.UVNode(i).Coord() for i in range(1, n + 1)])


def test_quiet_nests_and_restores_the_printers_once():
    from OCP.Message import Message

    from distmap.converters._cad_occt import quiet

    messenger = Message.DefaultMessenger_s()
    before = messenger.Printers().Length()
    assert before >= 1
    with quiet():
        assert messenger.Printers().Length() == 0
        with quiet():
            assert messenger.Printers().Length() == 0
        assert messenger.Printers().Length() == 0  # the inner block does not restore them early
        with pytest.raises(ValueError):
            with quiet():
                raise ValueError
        assert messenger.Printers().Length() == 0
    assert messenger.Printers().Length() == before
    with pytest.raises(ValueError):
        with quiet():
            raise ValueError
    assert messenger.Printers().Length() == before


def test_quiet_blocks_of_two_threads_overlap_and_restore_the_printers_once():
    """A opens, B opens, A closes (B still inside: still quiet), B closes: restored."""
    import threading

    from OCP.Message import Message

    from distmap.converters._cad_occt import quiet

    messenger = Message.DefaultMessenger_s()
    before = messenger.Printers().Length()
    a_in, b_in, a_out, b_go = (threading.Event() for _ in range(4))
    seen = {}

    def a():
        with quiet():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def b():
        a_in.wait(5)
        with quiet():
            b_in.set()
            a_out.wait(5)
            seen["after_a"] = messenger.Printers().Length()
            b_go.wait(5)

    threads = [threading.Thread(target=a), threading.Thread(target=b)]
    for th in threads:
        th.start()
    a_out.wait(5)
    b_go.set()
    for th in threads:
        th.join(5)
    assert seen["after_a"] == 0
    assert messenger.Printers().Length() == before
    with quiet():
        assert messenger.Printers().Length() == 0
    assert messenger.Printers().Length() == before


@pytest.mark.parametrize("n, edges", [(1, 0), (50, 30), (2000, 1500), (400, 2000)], ids=["one", "sparse", "weld", "dense"])
def test_weld_components_match_scipy_connected_components(n, edges):
    """Lowest member and component of every node, as scipy's labelling orders them (increasing lowest member)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from distmap.converters._cad_mesh import _weld_components

    rng = np.random.default_rng(n + edges)
    a, b = rng.integers(0, n, edges), rng.integers(0, n, edges)
    # Long chains as well, the worst case for label propagation.
    chain = rng.permutation(n)
    a, b = np.concatenate([a, chain[:-1][: n // 3]]), np.concatenate([b, chain[1:][: n // 3]])
    _, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    first = np.full(label.max() + 1, n)
    np.minimum.at(first, label, np.arange(n))
    got_first, got_label = _weld_components(n, a, b)
    np.testing.assert_array_equal(got_first, first)
    np.testing.assert_array_equal(got_label, label)


def _signed_volume(v, t):
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def test_instances_of_one_part_are_meshed_once_and_placed():
    """A rigidly placed instance is its part's mesh moved; reversed ones face inward; a mirror is its own part."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm
    from distmap.converters._cad_topology import BodyKind, CadBody

    r, height = 3.0, 8.0
    part = BRepPrimAPI_MakeCylinder(r, height).Shape()
    rot = gp_Trsf()
    rot.SetRotation(gp_Ax1(gp_Pnt(1.0, 2.0, 3.0), gp_Dir(1.0, 1.0, 0.5)), 0.7)
    move = gp_Trsf()
    move.SetTranslation(gp_Vec(20.0, -5.0, 2.0))
    rigid = move.Multiplied(rot)
    mirror = gp_Trsf()
    mirror.SetMirror(gp_Ax2(gp_Pnt(-10.0, 0.0, 0.0), gp_Dir(1.0, 0.0, 0.0)))
    shapes = [part, part.Moved(TopLoc_Location(rigid)), part.Reversed(), part.Moved(TopLoc_Location(mirror))]
    bodies = [CadBody(name=f"b{i}", path=f"b{i}", raw_shape=s, kind=BodyKind.SOLID) for i, s in enumerate(shapes)]
    bases, placed = cm._instances(bodies)
    assert len(bases) == 2 and [p[0] for p in placed] == [0, 0, 0, 1] and [p[2] for p in placed] == [0, 0, 1, 0]

    mesh = cm.tessellate_bodies(bodies, deflection=0.02)
    per = []
    for b in range(4):
        t = mesh.triangles[mesh.body_ids == b]
        used = np.unique(t)
        per.append((mesh.vertices[used], np.searchsorted(used, t)))
    # The moved instance: the part's nodes under the placement, the same triangles.
    m = np.array([[rigid.Value(i, j) for j in range(1, 5)] for i in range(1, 4)])
    np.testing.assert_allclose(per[1][0], per[0][0] @ m[:, :3].T + m[:, 3], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(per[1][1], per[0][1])
    # Ground truth: the nodes of the moved instance lie on the moved cylinder.
    axis_o, axis_d = np.array(rigid.TranslationPart().Coord()), m[:, :3] @ [0.0, 0.0, 1.0]
    rel = per[1][0] - axis_o
    z = rel @ axis_d
    rho = np.linalg.norm(rel - z[:, None] * axis_d, axis=1)
    on_side = np.abs(rho - r) < 1e-9
    on_caps = (np.abs(z) < 1e-9) | (np.abs(z - height) < 1e-9)
    assert (on_side | (on_caps & (rho <= r + 1e-9))).all()
    full = np.pi * r * r * height
    vols = [_signed_volume(v, t) for v, t in per]
    assert 0.99 * full < vols[0] < full and vols[1] == pytest.approx(vols[0], rel=1e-12)
    assert vols[2] == pytest.approx(-vols[0], rel=1e-12)  # reversed: the same surface facing inward
    assert 0.99 * full < abs(vols[3]) < full  # the mirror image, meshed on its own


def _counting_classifier(monkeypatch):
    from distmap.converters import _cad_topology as ct

    calls = []
    real = ct._inside_out

    def counted(shape):
        calls.append(1)
        return real(shape)

    monkeypatch.setattr(ct, "_inside_out", counted)
    return calls


def test_an_inside_out_solid_is_turned_by_its_mesh_volume_without_the_classifier(monkeypatch):
    """A reversed box converts to the box's own grid; the tessellation's signed volume says which way it faces."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    from distmap.converters._cad_topology import _inside_out

    box = BRepPrimAPI_MakeBox(gp_Pnt(-1, -1.5, -2), 2.0, 3.0, 4.0).Solid()
    calls = _counting_classifier(monkeypatch)
    models = [cad.as_cad_model(s) for s in (box, box.Reversed())]
    assert calls == [] and not any(m.bodies[0].orientation_known for m in models)
    for m in models:  # a box does not depend on which way the faces point
        np.testing.assert_array_equal(np.round(m.bounds(), 6), [[-1.0, -1.5, -2.0], [1.0, 1.5, 2.0]])
    assert calls == []
    grids = [cad.cad_to_sdf(m, voxel_size=0.25).grids.surface for m in models]
    assert calls == []  # settled by the meshes' volumes
    assert grids[1].equals(grids[0])
    assert grids[0].sample_trilinear([[0.8, 0.0, 0.0], [1.3, 0.0, 0.0]]) == pytest.approx([-0.2, 0.3], abs=1e-6)
    flipped = models[1].bodies[0]
    assert flipped.shape is not flipped.raw_shape and not _inside_out(flipped.shape) and _inside_out(flipped.raw_shape)
    assert models[0].bodies[0].shape is models[0].bodies[0].raw_shape


def test_orientation_unknown_to_the_mesh_is_asked_of_the_classifier(monkeypatch):
    """Exact queries before any tessellation, and a mesh that is not closed, fall back to the classifier."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    from distmap.converters import _cad_mesh as cm

    box = BRepPrimAPI_MakeBox(gp_Pnt(0, 0, 0), 2.0, 2.0, 2.0).Solid().Reversed()
    calls = _counting_classifier(monkeypatch)
    model = cad.as_cad_model(box)
    assert cad.cad_distance(model, [[1.0, 1.0, 0.5], [1.0, 1.0, -0.5]], workers=1) == pytest.approx([-0.5, 0.5])
    assert calls == [1]
    body = cad.as_cad_model(box).bodies[0]
    with cm._meshed([body.raw_shape], 0.01, 0.5) as meshed:
        v, t, f, reached, kappa = cm._extract_all(meshed, 0.01)[0]
    assert _signed_volume(v, t) == pytest.approx(-8.0)
    open_t = np.ascontiguousarray(t[1:], dtype=np.int32)  # one triangle short: the volume is not trusted
    out = cm._outward([body], v, open_t, np.zeros(len(open_t), np.int32), [reached])
    assert calls == [1, 1] and body.orientation_known
    assert _signed_volume(v, out) > 0


@needs_data
def test_assembly_instances_share_checks_and_meshes(monkeypatch):
    """as1 places 5 parts 18 times: BRepCheck runs once per part, the tessellation orients every body, meshes stay per body."""
    from distmap.converters import _cad_topology as ct

    calls = {"check": 0, "inside_out": 0}
    check, inside_out = ct.check_shape, ct._inside_out

    def counted(name, f):
        def g(*a, **k):
            calls[name] += 1
            return f(*a, **k)
        return g

    monkeypatch.setattr(ct, "check_shape", counted("check", check))
    monkeypatch.setattr(ct, "_inside_out", counted("inside_out", inside_out))
    m = cad.read_cad(CAD / "pythonocc_as1-oc-214.stp")
    assert len(m.bodies) == 18 and all(b.valid for b in m.bodies)
    assert calls == {"check": 5, "inside_out": 0}
    assert not any(b.orientation_known for b in m.bodies)
    mesh = cad.tessellate(m, deflection=0.2)
    assert calls == {"check": 5, "inside_out": 0} and all(b.orientation_known for b in m.bodies)
    vols = {}
    for b, body in enumerate(m.bodies):
        t = mesh.triangles[mesh.body_ids == b]
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all()  # each instance closed
        vols.setdefault(body.name.rstrip("_0123456789"), []).append(_signed_volume(mesh.vertices, t))
    for name, v in vols.items():
        assert min(v) > 0 and max(v) == pytest.approx(min(v), rel=1e-9), name  # outward; instances alike


@needs_data
def test_uv_deviation_branch_and_bound_matches_projecting_every_sample():
    """The pruned maximum over the B-spline faces of an open shell equals exact projections of all samples."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.gp import gp_Pnt, gp_Pnt2d
    from OCP.ShapeAnalysis import ShapeAnalysis_Surface
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm

    m = cad.read_cad(CAD / "occt_shell1_open.brep")
    lo, hi = m.bounds()
    d = 0.05 * float(np.max(hi - lo)) / 64
    with cm._meshed_bodies(list(m.bodies), d, 0.5) as (meshed,):
        faces, exact = [], 0.0
        for face in cm.indexed(meshed, cm._FACE):
            got = cm._face_nodes(face)
            if got is None or cm.analytic_triangle_deviation(BRepAdaptor_Surface(face), got[2], got[3]) is not None:
                continue
            tri, _, v, t = got
            if tri.Deflection() <= d:
                continue
            faces.append((face, tri, v, t))
            p3, p2, bound = cm._uv_samples(face, tri, v, t)
            # The samples: every triangle's centroid and edge midpoints, each shared midpoint once.
            w = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])
            every = np.concatenate([k[0] * v[t[:, 0]] + k[1] * v[t[:, 1]] + k[2] * v[t[:, 2]] for k in w])
            np.testing.assert_array_equal(np.unique(p3, axis=0), np.unique(every, axis=0))
            assert len(p3) < len(every)
            loc = TopLoc_Location()
            analysis = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face, loc))
            inv = loc.Transformation().Inverted()
            for q, uv, b in zip(p3, p2, bound):
                analysis.NextValueOfUV(gp_Pnt2d(*uv), gp_Pnt(*q).Transformed(inv), 1e-12, -1.0)
                exact = max(exact, min(analysis.Gap(), b))
        assert len(faces) >= 50 and 0.5 * d < exact < d
        assert cm._uv_deviation(faces) == pytest.approx(exact, rel=1e-12)
        for floor in (0.5 * exact, 0.999 * exact, 1.5 * exact):
            assert max(cm._uv_deviation(faces, floor=floor), floor) == pytest.approx(max(exact, floor), rel=1e-12)


@needs_data
def test_curvature_probing_stops_where_the_voxel_budget_is_capped(sphere):
    """The bearing's B-spline faces reach far above the cap's curvature: stopping there leaves the budget alone."""
    from distmap.converters import _cad_mesh as cm
    from distmap.converters.cad import _capped_curvature, _voxel_part

    m = cad.read_cad(CAD / "occt_bearing.iges")
    lo, hi = m.bounds()
    h = float(np.max(hi - lo)) / 64
    full = cm.tessellate_bodies(list(m.bodies), deflection=0.05 * h)
    enough = _capped_curvature(h)
    cut = cm.tessellate_bodies(list(m.bodies), deflection=0.05 * h, curvature_enough=enough)
    assert full.curvature > 2 * enough  # 809/m sampled where 280/m caps the budget
    assert enough <= cut.curvature <= full.curvature
    assert _voxel_part(h, cut.curvature) == _voxel_part(h, full.curvature) == np.sqrt(3) / 2 * h
    np.testing.assert_array_equal(cut.triangles, full.triangles)
    assert cut.achieved_deflection == full.achieved_deflection
    # Under the threshold nothing changes: the radius-5 sphere's 2/r exactly.
    small = cm.tessellate_bodies(list(sphere.bodies), deflection=0.02, curvature_enough=_capped_curvature(0.1))
    assert small.curvature == pytest.approx(0.4, rel=1e-12)
    g = cad.cad_to_sdf(m, voxel_size=h).grids["surface"]
    assert float(g.metadata["cad_error_voxel"]) == pytest.approx(np.sqrt(3) / 2 * h, rel=1e-12)
    assert float(g.metadata["cad_curvature_max"]) >= enough


@pytest.mark.parametrize("shape", ["sphere", "cylinder", "torus"])
def test_triangle_deviation_against_a_dense_lattice(sphere, shape):
    """Exact on spheres and cylinders (never below an order-24 lattice), within 1% on tori."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder, BRepPrimAPI_MakeTorus

    from distmap.converters import _cad_mesh as cm
    from distmap.converters._cad_topology import BodyKind, CadBody

    solid = {"sphere": lambda: sphere.bodies[0].shape, "cylinder": lambda: BRepPrimAPI_MakeCylinder(3.0, 8.0).Shape(),
             "torus": lambda: BRepPrimAPI_MakeTorus(6.0, 2.0).Shape()}[shape]()
    n = 24
    w = np.array([(i, j, n - i - j) for i in range(n + 1) for j in range(n + 1 - i)], float) / n
    seen = 0
    with cm._meshed_bodies([CadBody(name="b", path="b", raw_shape=solid, kind=BodyKind.SOLID)], 0.02, 0.5) as raws:
        for raw in raws:
            for face in cm.indexed(raw, cm._FACE):
                surf = BRepAdaptor_Surface(face)
                if surf.GetType().name.removeprefix("GeomAbs_").lower() != shape:
                    continue
                _, _, v, t = cm._face_nodes(face)
                got = cm.analytic_triangle_deviation(surf, v, t)
                a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
                pts = (w[:, 0, None, None] * a + w[:, 1, None, None] * b + w[:, 2, None, None] * c).reshape(-1, 3)
                dense = float(cm.analytic_surface_distance(surf, pts).max())
                assert got > 0
                if shape == "torus":
                    assert got == pytest.approx(dense, rel=0.01)
                else:
                    assert dense * (1 - 1e-9) <= got <= dense * 1.01
                seen += 1
    assert seen >= 1


def test_analytic_surface_distance_matches_projection():
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepPrimAPI import (BRepPrimAPI_MakeCone, BRepPrimAPI_MakeCylinder, BRepPrimAPI_MakeSphere,
                                 BRepPrimAPI_MakeTorus)
    from OCP.gp import gp_Pnt
    from OCP.ShapeAnalysis import ShapeAnalysis_Surface
    from OCP.TopAbs import TopAbs_ShapeEnum

    from distmap.converters._cad_mesh import analytic_surface_distance
    from distmap.converters._cad_occt import indexed

    rng = np.random.default_rng(3)
    shapes = (BRepPrimAPI_MakeSphere(3.0).Shape(), BRepPrimAPI_MakeCylinder(2.0, 5.0).Shape(),
              BRepPrimAPI_MakeCone(3.0, 1.0, 4.0).Shape(), BRepPrimAPI_MakeTorus(5.0, 1.5).Shape())
    kinds = set()
    for shape in shapes:
        for face in indexed(shape, TopAbs_ShapeEnum.TopAbs_FACE):
            surf = BRepAdaptor_Surface(face)
            pts = rng.uniform(-6, 6, (20, 3))
            got = analytic_surface_distance(surf, pts)
            if got is None:
                continue
            kinds.add(surf.GetType().name)
            sas = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face))
            ref = []
            for p in pts:
                sas.ValueOfUV(gp_Pnt(*p), 1e-10)
                ref.append(sas.Gap())
            near = np.asarray(ref) < 1.0  # the projection's global search is reliable near the surface
            assert np.allclose(got[near], np.asarray(ref)[near], atol=1e-7)
    assert len(kinds) == 5  # plane, sphere, cylinder, cone, torus


def test_owner_max_against_a_loop():
    from distmap.converters._cad_mesh import _owner_max

    rng = np.random.default_rng(5)
    owner = np.repeat(rng.integers(0, 5, 30), rng.integers(1, 6, 30))  # runs, owners recurring
    values = rng.random(len(owner))
    expect = np.zeros(6)
    for o, v in zip(owner, values):
        expect[o] = max(expect[o], v)
    np.testing.assert_array_equal(_owner_max(values, owner, 6), expect)
    assert (_owner_max(np.zeros(0), np.zeros(0, int), 3) == 0).all()


def test_location_matrices_are_cached_per_equal_location():
    from OCP.gp import gp_Ax1, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm

    move, turn = gp_Trsf(), gp_Trsf()
    move.SetTranslation(gp_Vec(1.0, -2.0, 3.0))
    turn.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1)), 0.5)
    a, b = TopLoc_Location(move), TopLoc_Location(turn)
    cache: dict = {}
    ma, mb = cm._location_matrix(a, cache), cm._location_matrix(b, cache)
    assert cm._location_matrix(TopLoc_Location(a), cache) is ma  # an equal location: the cached matrix
    np.testing.assert_array_equal(ma, [[1, 0, 0, 1], [0, 1, 0, -2], [0, 0, 1, 3]])
    c, s_ = np.cos(0.5), np.sin(0.5)
    np.testing.assert_allclose(mb, [[c, -s_, 0, 0], [s_, c, 0, 0], [0, 0, 1, 0]], atol=1e-15)
    assert sum(len(v) for v in cache.values()) == 2


def test_lattice_deviation_kernel_matches_the_per_face_closed_forms():
    """Cones and tori (a spindle torus too) in one kernel call: per owner, the per-face lattice maxima."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCone, BRepPrimAPI_MakeTorus
    from OCP.GeomAbs import GeomAbs_SurfaceType
    from OCP.TopAbs import TopAbs_ShapeEnum

    from distmap.converters import _cad_mesh as cm
    from distmap.converters._cad_occt import indexed

    shapes = [BRepPrimAPI_MakeCone(3.0, 1.0, 4.0).Shape(), BRepPrimAPI_MakeTorus(5.0, 1.5).Shape(),
              BRepPrimAPI_MakeTorus(1.0, 2.0).Shape()]
    faces, expect = [], np.zeros(len(shapes))
    with cm._meshed(shapes, 0.05, 0.5) as meshed_shapes:
        for k, meshed in enumerate(meshed_shapes):
            for face in indexed(meshed, TopAbs_ShapeEnum.TopAbs_FACE):
                surf = BRepAdaptor_Surface(face)
                kind = surf.GetType()
                if kind not in (GeomAbs_SurfaceType.GeomAbs_Cone, GeomAbs_SurfaceType.GeomAbs_Torus):
                    continue
                _, _, v, t = cm._face_nodes(face)
                prim = surf.Cone() if kind == GeomAbs_SurfaceType.GeomAbs_Cone else surf.Torus()
                o, d = cm._axis_frame(prim.Position())
                pq = (prim.SemiAngle(), prim.RefRadius()) if kind == GeomAbs_SurfaceType.GeomAbs_Cone else (
                    prim.MajorRadius(), prim.MinorRadius())
                faces.append((k, kind == GeomAbs_SurfaceType.GeomAbs_Cone, o, d, *pq, v, t))
                expect[k] = max(expect[k], cm.analytic_triangle_deviation(surf, v, t))
    assert len({f[0] for f in faces}) == 3 and (expect > 1e-3).all()
    np.testing.assert_allclose(cm._lattice_deviation(faces, 4), np.r_[expect, 0.0], rtol=1e-12, atol=0)


# -- exact distances ------------------------------------------------------------------
@needs_data
@pytest.mark.parametrize("name", ["occt_screw.step", "occt_bearing.iges"], ids=["solid", "iges-surfaces"])
def test_brep_query_matches_occt_distshapeshape_and_classifier(name):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
    from OCP.BRepExtrema import BRepExtrema_DistShapeShape
    from OCP.gp import gp_Pnt

    from distmap.converters._cad_exact import BrepQuery

    m = cad.read_cad(CAD / name)
    lo, hi = m.bounds()
    rng = np.random.default_rng(7)
    box = lo - 0.05 * (hi - lo) + 1.1 * (hi - lo) * rng.random((15, 3))
    # Points near the surface too, where B-spline projections are hardest.
    mesh = cad.tessellate(m, deflection=1e-3 * float(np.linalg.norm(hi - lo)))
    near = mesh.vertices[rng.choice(len(mesh.vertices), 15)] + rng.normal(size=(15, 3)) * 0.01 * (hi - lo)
    pts = np.concatenate([box, near])
    got, _, _, _ = BrepQuery(list(m.bodies)).signed_many(pts)
    if m.solids:
        ref = _occt_signed(m.bodies[0].shape, pts)
    else:
        ref = np.array([BRepExtrema_DistShapeShape(BRepBuilderAPI_MakeVertex(gp_Pnt(*p)).Vertex(),
                                                   m.bodies[0].shape).Value() for p in pts])
    assert np.allclose(got, ref, atol=1e-9 * float(np.linalg.norm(hi - lo)))


def test_cad_distance_on_the_sphere(sphere):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(200, 3)) * 4
    d = cad.cad_distance(sphere, p, workers=1)
    assert np.allclose(d, np.linalg.norm(p, axis=1) - 5.0, atol=1e-9)
    with pytest.raises(InvalidInputError, match="points must be finite"):
        cad.cad_distance(sphere, np.full((2, 3), np.nan))


# -- conversion -----------------------------------------------------------------------
def _near_surface_points(rng, n, radius, spread):
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True) * (radius + rng.uniform(-spread, spread, (n, 1)))


def test_sphere_meets_its_stated_error_budget(sphere):
    h = 0.5
    res = cad.cad_to_sdf(sphere, voxel_size=h)
    g = res.grids.surface
    meta = g.metadata
    assert meta["unit"] == "mm" and meta["cad_sign_method"] == "pseudonormal"
    assert meta["cad_deflection_requested"] == pytest.approx(0.05 * h)
    ijk, values = g.active_ijk()
    xyz = g.transform.index_to_world(ijk.astype(float))
    truth = np.linalg.norm(xyz, axis=1) - 5.0
    err_centres = np.abs(values - truth).max()
    assert err_centres <= res.budget["centres"]
    assert err_centres > 0.5 * res.budget["tessellation"]  # the stated part is not a loose guess
    rng = np.random.default_rng(1)
    p = _near_surface_points(rng, 3000, 5.0, 0.5 * h)
    err = np.abs(g.sample_trilinear(p) - (np.linalg.norm(p, axis=1) - 5.0)).max()
    assert err <= res.budget["total"]
    assert res.budget["total"] == pytest.approx(meta["cad_error_budget"])


def test_exact_mode_is_exact_at_voxel_centres(sphere):
    h = 1.0
    res = cad.cad_to_sdf(sphere, voxel_size=h, exact=True, workers=1)
    g = res.grids.surface
    ijk, values = g.active_ijk()
    xyz = g.transform.index_to_world(ijk.astype(float))
    truth = np.linalg.norm(xyz, axis=1) - 5.0
    assert np.abs(values - truth).max() < 1e-6
    # Active exactly where the exact distance is inside the band: every lattice point of it.
    assert (np.abs(truth) < 3 * h).all()
    r = np.arange(-9, 10)
    lattice = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3) * h
    assert len(values) == int((np.abs(np.linalg.norm(lattice, axis=1) - 5.0) < 3 * h).sum())
    plain = cad.cad_to_sdf(sphere, voxel_size=h).grids.surface
    assert g.metadata["cad_exact_max_difference"] == pytest.approx(
        np.abs(plain.values_at_ijk(ijk) - values).max(), rel=1e-3, abs=1e-6)
    assert g.metadata["cad_exact"] is True


def test_tetrahedron_against_analytic_distance(tet):
    verts = _tet_vertices(tet)
    assert len(verts) == 4
    res = cad.cad_to_sdf(tet, voxel_size=0.1)
    g = res.grids.surface
    ijk, values = g.active_ijk()
    xyz = g.transform.index_to_world(ijk.astype(float))
    assert np.abs(values - _tet_sdf(xyz, verts)).max() < 1e-6  # planar faces: the tessellation is exact
    deep = verts.mean(0)
    assert g.sample_trilinear(deep[None])[0] < 0  # inside tiles keep the sign


def test_dispatcher_converts_voxel_units(tet):
    grids = convert_path(SAMPLES / "axom_tet.step", voxel_size=1.0, voxel_unit="mm", half_width=2.0)
    g = grids.surface
    assert g.voxel_size == pytest.approx(0.1) and g.metadata["unit"] == "cm"
    assert g.half_width == pytest.approx(2.0)


@needs_data
def test_open_shell_winding_and_unsigned(caplog):
    with caplog.at_level("WARNING", logger="distmap.converters.cad"):
        res = cad.cad_to_sdf(CAD / "occt_shell1_open.brep", voxel_size=2.0)
    g = res.grids.surface
    assert g.metadata["cad_sign_method"] == "winding" and g.metadata["cad_open_bodies"] == 1
    assert "signs from generalized winding numbers" in caplog.text
    un = cad.cad_to_sdf(CAD / "occt_shell1_open.brep", voxel_size=2.0, sign="unsigned").grids.surface
    assert un.grid_class.value == "unknown" and un.tile_count == 0
    _, values = un.active_ijk()
    assert values.min() >= 0 and un.active_voxels == g.active_voxels


@needs_data
def test_separate_assembly_gives_one_named_grid_per_solid():
    res = cad.cad_to_sdf(CAD / "vtkdata_red_cube_blue_cylinder.step", voxel_size=0.001, assembly="separate")
    assert sorted(res.grids) == ["blue_cylinder", "red_cube"]
    cube = res.grids["red_cube"]
    # The cube spans x in [-0.01, 0] m; its centre is 5 mm inside it.
    assert cube.sample_trilinear([[-0.005, 0.005, 0.005]])[0] < 0
    with pytest.raises(InvalidInputError, match="assembly must be one of union, separate"):
        cad.cad_to_sdf(CAD / "vtkdata_red_cube_blue_cylinder.step", voxel_size=0.001, assembly="split")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(voxel_size=0.0), "voxel_size must be a finite positive number"),
        (dict(voxel_size=0.5, half_width=0.5), "half_width must be at least 1 voxel"),
        (dict(voxel_size=0.5, sign="parity"), "sign must be one of auto, winding, unsigned"),
        (dict(voxel_size=0.5, exact="yes"), "exact must be True or False"),
        (dict(voxel_size=0.5, deflection=-1.0), "deflection must be a finite positive number"),
    ],
    ids=["voxel", "width", "sign", "exact", "deflection"],
)
def test_bad_options_are_refused_before_work(sphere, kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        cad.cad_to_sdf(sphere, **kwargs)


# -- ground truth ---------------------------------------------------------------------
def test_truth_on_the_sphere_is_exact_and_reproducible(sphere):
    t = cad.cad_truth(sphere, samples=500, seed=4)
    assert len(t) == 500 and t.solid and t.creases == 0
    assert np.allclose(np.linalg.norm(t.points, axis=1), 5.0, atol=1e-9)
    assert np.allclose(t.normals, t.points / 5.0, atol=1e-9)
    assert np.isinf(t.edge_distance).all() and t.face_types == ("sphere",)
    again = cad.cad_truth(sphere, samples=500, seed=4)
    assert np.array_equal(again.points, t.points)
    # Uniform in area: the z coordinate of uniform points on a sphere is uniform.
    assert abs(np.mean(t.points[:, 2])) < 0.5 and abs(np.mean(np.abs(t.points[:, 2])) - 2.5) < 0.4


def test_truth_on_the_tetrahedron_gives_face_normals_and_edge_distances(tet):
    verts = _tet_vertices(tet)
    t = cad.cad_truth(tet, samples=400, seed=2)
    assert t.creases == 6
    edges = np.min([_seg_dist(t.points, verts[i], verts[j]) for i in range(4) for j in range(i + 1, 4)], axis=0)
    assert np.allclose(t.edge_distance, edges, atol=1e-9)
    # Each normal is the outward normal of the plane the point lies on.
    centre = verts.mean(0)
    assert ((t.points - centre) * t.normals).sum(1).min() > 0
    assert np.allclose(np.linalg.norm(t.normals, axis=1), 1.0)
    assert np.abs(_tet_sdf(t.points, verts)).max() < 1e-9
    assert len(np.unique(np.round(t.normals, 6), axis=0)) == 4


# -- CLI ------------------------------------------------------------------------------
@pytest.mark.parametrize("extra", [[], ["--exact"]], ids=["tessellated", "exact"])
def test_cli_converts_a_step_file_with_units(tmp_path, capsys, extra):
    from distmap.formats import npz

    out = tmp_path / "tet.npz"
    # --unit model: the file's centimetres (the command line's default is mm).
    assert main(["convert", str(SAMPLES / "axom_tet.step"), "-o", str(out), "--voxel-size", "2.5mm", "--unit", "model"]
                + extra) == 0
    assert "surface: level_set, voxel 0.25" in capsys.readouterr().out
    meta = npz.read(out).surface.metadata
    assert meta["unit"] == "cm" and meta["cad_exact"] is bool(extra)


@pytest.mark.parametrize(
    "name, content, match",
    [
        ("broken.step", "this is not STEP\n", "not a readable STEP file"),
        ("raises.py", "raise ValueError('no part today')\n", "ValueError: no part today"),
    ],
    ids=["unreadable-step", "raising-script"],
)
def test_cli_bad_cad_input_exits_2_and_writes_nothing(tmp_path, capsys, name, content, match):
    src = tmp_path / name
    src.write_text(textwrap.dedent(content))
    out = tmp_path / "out.vdb"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.5"]) == 2
    err = capsys.readouterr().err
    assert str(src) in err and match in err
    assert not out.exists() and list(tmp_path.iterdir()) == [src]


def test_cad_surface_answers_the_evaluator_queries(tet):
    verts = _tet_vertices(tet)
    surf = cad.CadSurface(tet)
    pts, normals = surf.sample_surface(50, np.random.default_rng(5))
    assert np.abs(_tet_sdf(pts, verts)).max() < 1e-9
    rng = np.random.default_rng(6)
    q = rng.uniform(-1.2, 1.2, (40, 3))
    assert np.allclose(surf.sdf(q, workers=1), _tet_sdf(q, verts), atol=1e-9)
    # Normals of the nearest point: the gradient of the exact distance (finite differences).
    e = 1e-6
    grad = np.stack([(_tet_sdf(q + e * np.eye(3)[k], verts) - _tet_sdf(q - e * np.eye(3)[k], verts)) / (2 * e)
                     for k in range(3)], 1)
    assert np.allclose(surf.normals_near(q), grad / np.linalg.norm(grad, axis=1, keepdims=True), atol=1e-5)
    edges = np.min([_seg_dist(q, verts[i], verts[j]) for i in range(4) for j in range(i + 1, 4)], axis=0)
    assert np.allclose(surf.edge_distance(q), edges, atol=1e-9)
    assert surf.max_curvature == 0.0


def test_exact_normal_channel_beats_central_differences_at_creases(tet):
    h = 0.25
    res = cad.cad_to_sdf(tet, voxel_size=h, normals=True, workers=1)
    assert {"surface", "normal_x", "normal_y", "normal_z"} <= set(res.grids)
    g = res.grids.surface
    assert g.metadata["cad_exact"] is True and res.grids["normal_x"].active_voxels == g.active_voxels
    truth = cad.cad_truth(tet, samples=400, seed=8)
    near = truth.edge_distance < 2 * h
    assert near.sum() > 40

    def err(n):
        return np.degrees(np.arccos(np.clip((n * truth.normals).sum(1), -1, 1)))

    side = err(cad.side_normals(res.grids, truth.points))
    cd2 = err(g.normal(truth.points))
    # Planar faces: the channel is exact away from the edges and nearly so at them.
    assert side[~near].max() < 1e-4
    assert side[near].mean() < 0.2 * cd2[near].mean()
    with pytest.raises(InvalidInputError, match="no exact normal channel"):
        cad.side_normals(cad.cad_to_sdf(tet, voxel_size=h).grids, truth.points)
    with pytest.raises(ResourceLimitError, match="exact pass would query"):
        cad.cad_to_sdf(tet, voxel_size=h, exact=True, exact_limit=100)


def _open_box():
    """A 2 x 2 x 2 box at the origin with its top face (z = 2) removed: an open shell."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.TopAbs import TopAbs_ShapeEnum
    from OCP.TopoDS import TopoDS_Shell

    from distmap.converters._cad_occt import bbox, indexed

    b = BRep_Builder()
    shell = TopoDS_Shell()
    b.MakeShell(shell)
    for f in indexed(BRepPrimAPI_MakeBox(2.0, 2.0, 2.0).Shape(), TopAbs_ShapeEnum.TopAbs_FACE):
        lo, hi = bbox(f)
        if not (lo[2] > 1.99 and hi[2] < 2.01):
            b.Add(shell, f)
    return shell


def _open_box_distance(p):
    """Unsigned distance to the five faces of the open box, as distance to axis-aligned rectangles."""
    d = np.full(len(p), np.inf)
    for axis, value in ((0, 0.0), (0, 2.0), (1, 0.0), (1, 2.0), (2, 0.0)):
        q = np.clip(p, 0.0, 2.0)
        q[:, axis] = value
        d = np.minimum(d, np.linalg.norm(p - q, axis=1))
    return d


def test_open_shell_exact_mode_keeps_winding_signs_and_exact_magnitudes():
    model = cad.as_cad_model(_open_box())
    assert model.bodies[0].kind.value == "open" and model.bodies[0].free_edges == 4
    h = 0.25
    plain = cad.cad_to_sdf(model, voxel_size=h).grids.surface
    exact = cad.cad_to_sdf(model, voxel_size=h, exact=True, workers=1).grids.surface
    ijk, values = exact.active_ijk()
    xyz = exact.transform.index_to_world(ijk.astype(float))
    assert np.allclose(np.abs(values), _open_box_distance(xyz), atol=1e-6)
    # Winding numbers: inside the cup is inside (|w| ~ 1 below the rim), outside is outside.
    assert exact.sample_trilinear([[1.0, 1.0, 0.5]])[0] < 0 < exact.sample_trilinear([[1.0, 1.0, -0.5]])[0]
    same = np.sign(plain.values_at_ijk(ijk)) == np.sign(values)
    assert same.mean() > 0.99


def test_touching_solids_unite_by_minimum_like_winding_numbers():
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    boxes = [BRepPrimAPI_MakeBox(gp_Pnt(0, 0, 0), 4.0, 4.0, 4.0).Shape(),
             BRepPrimAPI_MakeBox(gp_Pnt(4, 0, 0), 4.0, 4.0, 4.0).Shape()]  # they share the face x = 4
    model = cad.as_cad_model(boxes)
    assert model.solids == 2
    union = cad.cad_to_sdf(model, voxel_size=0.5).grids.surface
    wind = cad.cad_to_sdf(model, voxel_size=0.5, sign="winding").grids.surface
    assert union.metadata["cad_sign_method"].startswith("pseudonormal per group")
    ijk, values = union.active_ijk()
    assert np.allclose(values, wind.values_at_ijk(ijk), atol=1e-6)
    assert union.active_voxels == wind.active_voxels
    xyz = union.transform.index_to_world(ijk.astype(float))
    outside = (xyz < 0).any(1) | (xyz > [8, 4, 4]).any(1)
    box = np.linalg.norm(np.maximum(np.maximum(-xyz, xyz - [8, 4, 4]), 0), axis=1)
    assert np.allclose(values[outside], box[outside], atol=1e-6)
    assert (values[~outside] <= 0).all()


def test_groups_of_bodies_on_threads_unite_as_one_after_the_other(monkeypatch):
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeSphere
    from OCP.gp import gp_Pnt

    shapes = [BRepPrimAPI_MakeBox(gp_Pnt(0, 0, 0), 4.0, 4.0, 4.0).Shape(),
              BRepPrimAPI_MakeBox(gp_Pnt(3, 1, 1), 4.0, 2.0, 2.0).Shape(),  # overlaps the first
              BRepPrimAPI_MakeSphere(gp_Pnt(4, 2, 3.5), 1.5).Shape()]  # overlaps both
    model = cad.as_cad_model(shapes)
    spread = cad.cad_to_sdf(model, voxel_size=0.25).grids.surface
    assert spread.metadata["cad_sign_method"].startswith("pseudonormal per group of disjoint bodies (3)")
    monkeypatch.setattr(cad, "thread_map", lambda fn, items: [fn(x) for x in items])
    assert spread.equals(cad.cad_to_sdf(model, voxel_size=0.25).grids.surface)


def test_exact_distance_of_overlapping_solids_is_their_union_by_minimum():
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    model = cad.as_cad_model([BRepPrimAPI_MakeBox(gp_Pnt(0, 0, 0), 4.0, 4.0, 4.0).Shape(),
                              BRepPrimAPI_MakeBox(gp_Pnt(2, 0, 0), 4.0, 4.0, 4.0).Shape()])
    p = np.array([[3.5, 2.0, 2.0], [1.0, 2.0, 2.0], [7.0, 2.0, 2.0], [3.0, 2.0, 3.9]])
    # Inside both at x = 3.5: 0.5 from the first box's x = 4 face (inside the
    # second box, so no boundary), 1.5 deep in the second: the union's minimum.
    assert np.allclose(cad.cad_distance(model, p, workers=1), [-1.5, -1.0, 1.0, -0.1], atol=1e-9)


# -- split conversions ----------------------------------------------------------------
def _octant_boxes(grid):
    """8 leaf-aligned boxes tiling the grid's bounds, cut near its middle on each axis."""
    lo = grid.leaf_origins.min(0) - 8
    hi = grid.leaf_origins.max(0) + 15
    mid = (lo + hi) // 2 // 8 * 8
    spans = [[(lo[a], mid[a] - 1), (mid[a], hi[a])] for a in range(3)]
    return [tuple(zip(x, y, z)) for x in spans[0] for y in spans[1] for z in spans[2]]


@needs_data
@pytest.mark.parametrize(
    "name, sign, method",
    [("pythonocc_as1-oc-214.stp", None, "pseudonormal per group"),
     ("occt_shell1_open.brep", None, "winding"),
     ("axom_revolved_sphere.step", "winding", "winding")],
    ids=["assembly-union", "open-shell", "sphere-winding"],
)
def test_ijk_box_parts_stitch_into_the_whole_cad_conversion_bit_for_bit(name, sign, method):
    from distmap.converters.split import splittable, stitch

    assert splittable(cad.convert_file) and splittable(cad.cad_to_sdf)
    lo, hi = cad.bounds(CAD / name)  # what batch probes to plan the boxes
    assert np.array_equal(np.array([lo, hi]), np.array(cad.read_cad(CAD / name).bounds()))
    h = float(np.max(hi - lo)) / 24
    whole = cad.convert_file(CAD / name, voxel_size=h, sign=sign).surface
    assert whole.metadata["cad_sign_method"].startswith(method)
    parts = [cad.convert_file(CAD / name, voxel_size=h, sign=sign, ijk_box=b).surface for b in _octant_boxes(whole)]
    assert sum(p.leaf_count > 0 for p in parts) >= 4
    # The same tessellation in every part: it depends on the voxel size and the shape, not on the box.
    for p in parts:
        for key in ("cad_triangles", "cad_deflection_achieved", "cad_error_budget", "cad_sign_method"):
            assert p.metadata[key] == whole.metadata[key]
    joined = stitch(parts)
    assert joined.equals(stitch([whole]))  # leaf origins, values, masks and tiles
    assert joined.leaf_count == whole.leaf_count


def test_ijk_box_is_checked_and_refused_with_exact_mode(sphere):
    with pytest.raises(InvalidInputError, match="ijk_box must start on a multiple of 8"):
        cad.cad_to_sdf(sphere, voxel_size=0.5, ijk_box=((1, 0, 0), (7, 7, 7)))
    for flags in (dict(exact=True), dict(normals=True)):
        with pytest.raises(InvalidInputError, match="ijk_box cannot be combined with exact"):
            cad.cad_to_sdf(sphere, voxel_size=0.5, ijk_box=((0, 0, 0), (7, 7, 7)), **flags)
    with pytest.raises(InvalidInputError, match="ijk_box cannot be combined with exact"):
        cad.convert_file(SAMPLES / "axom_revolved_sphere.step", voxel_size=0.5, exact=True,
                         ijk_box=((0, 0, 0), (7, 7, 7)))
