"""``distmap convert`` on CAD input: assemblies, the exact normal channel, bad input.

Numbers against exact truth: distances to box faces (known planes), the
tetrahedron's face normals from the B-rep (:func:`distmap.converters.cad.cad_truth`).
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from conftest import DATA, REPO

pytest.importorskip("OCP")

from distmap.cli import main  # noqa: E402
from distmap.formats import vdb  # noqa: E402

CAD = DATA / "cad"
SAMPLES = REPO / "samples"
needs_data = pytest.mark.skipif(not CAD.is_dir(), reason=f"shared CAD data not found at {CAD}")


def _write_brep(path, *shapes):
    """A ``.brep`` holding a compound of ``shapes`` (none: an empty compound)."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepTools import BRepTools
    from OCP.TopoDS import TopoDS_Compound

    comp = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(comp)
    for s in shapes:
        builder.Add(comp, s)
    BRepTools.Write_s(comp, str(path))


def _two_boxes(path):
    """Two unnamed 10 mm cubes, ``[0, 10]^3`` and ``[20, 30] x [0, 10]^2``."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    _write_brep(path, BRepPrimAPI_MakeBox(gp_Pnt(0, 0, 0), 10, 10, 10).Shape(),
                BRepPrimAPI_MakeBox(gp_Pnt(20, 0, 0), 10, 10, 10).Shape())


def _wire_assembly(path):
    """A STEP assembly ``frame`` of two placed line edges: an assembly with no solid and no face."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge
    from OCP.gp import gp_Pnt, gp_Trsf, gp_Vec
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_StepModelType
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDataStd import TDataStd_Name
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopLoc import TopLoc_Location
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    from distmap.converters._cad_occt import quiet

    doc = TDocStd_Document(TCollection_ExtendedString("XmlOcaf"))
    tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    asm = tool.NewShape()
    TDataStd_Name.Set_s(asm, TCollection_ExtendedString("frame"))
    part = tool.AddShape(BRepBuilderAPI_MakeEdge(gp_Pnt(0, 0, 0), gp_Pnt(10, 0, 0)).Edge(), False)
    shift = gp_Trsf()
    shift.SetTranslation(gp_Vec(0, 10, 0))
    tool.AddComponent(asm, part, TopLoc_Location())
    tool.AddComponent(asm, part, TopLoc_Location(shift))
    tool.UpdateAssemblies()
    with quiet():
        writer = STEPCAFControl_Writer()
        writer.Transfer(doc, STEPControl_StepModelType.STEPControl_AsIs)
        writer.Write(str(path))


@needs_data
def test_separate_grids_are_named_after_the_step_products(tmp_path, capsys):
    src = CAD / "vtkdata_red_cube_blue_cylinder.step"  # metres: a 10 mm cube at x <= 0, a cylinder at x >= 5 mm
    out = tmp_path / "parts.vdb"
    # --unit model: the file's metres (the command line's default is mm, tested in test_cli_usability).
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "1mm", "--assembly", "separate",
                 "--unit", "model"]) == 0
    printed = capsys.readouterr().out
    assert "red_cube: level_set, voxel 0.001" in printed and "blue_cylinder: level_set" in printed
    grids = vdb.read(out)
    assert sorted(g.name for g in grids.grids) == ["blue_cylinder", "red_cube"]
    cube, cyl = grids["red_cube"], grids["blue_cylinder"]
    # Half a voxel inside the cube's x = 0 face, 5 voxels from its edges: the field is planar there.
    p = np.array([[-0.0005, 0.005, 0.005]])
    err = abs(float(cube.sample_trilinear(p)[0]) - (-0.0005))
    assert err <= float(cube.metadata["cad_error_budget"]) and err < 1e-3 * 0.001
    # The cylinder's grid does not see the cube: outside its band there, background.
    assert cyl.sample_trilinear(p)[0] == pytest.approx(3 * 0.001, rel=1e-6)
    assert cyl.sample_trilinear([[0.01, 0.005, 0.005]])[0] < 0  # the cylinder's own centre

    union = tmp_path / "union.vdb"
    assert main(["convert", str(src), "-o", str(union), "--voxel-size", "1mm", "--assembly", "union",
                 "--unit", "model"]) == 0
    (g,) = vdb.read(union).grids
    assert g.name == "surface" and float(g.sample_trilinear(p)[0]) == pytest.approx(-0.0005, abs=1e-6)


def test_unnamed_solids_become_solid_0_solid_1(tmp_path):
    src = tmp_path / "boxes.brep"
    _two_boxes(src)
    out = tmp_path / "boxes.vdb"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "1", "--assembly", "separate"]) == 0
    grids = vdb.read(out)
    assert [g.name for g in grids.grids] == ["solid_0", "solid_1"]
    a, b = grids["solid_0"], grids["solid_1"]
    near_a, near_b = [[9.5, 5.0, 5.0]], [[20.5, 5.0, 5.0]]  # half a voxel inside each box's facing wall
    assert float(a.sample_trilinear(near_a)[0]) == pytest.approx(-0.5, abs=1e-6)
    assert float(b.sample_trilinear(near_b)[0]) == pytest.approx(-0.5, abs=1e-6)
    assert float(a.sample_trilinear(near_b)[0]) == pytest.approx(3.0, abs=1e-6)  # 10.5 mm away: background
    assert float(b.sample_trilinear(near_a)[0]) == pytest.approx(3.0, abs=1e-6)


def test_exact_normals_agree_with_brep_normals(tmp_path, capsys):
    from distmap.converters import cad

    src = SAMPLES / "axom_tet.step"  # centimetres
    out = tmp_path / "tet.vdb"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "2.5mm", "--normals", "exact",
                 "--unit", "model"]) == 0
    grids = vdb.read(out)
    assert {g.name for g in grids.grids} == {"surface", "normal_x", "normal_y", "normal_z"}
    g = grids.surface
    assert g.metadata["cad_exact"] is True and grids["normal_x"].active_voxels == g.active_voxels
    h = 0.25
    truth = cad.cad_truth(src, samples=400, seed=3)
    n = cad.side_normals(grids, truth.points)
    deg = np.degrees(np.arccos(np.clip((n * truth.normals).sum(1), -1.0, 1.0)))
    cd2 = np.degrees(np.arccos(np.clip((g.normal(truth.points) * truth.normals).sum(1), -1.0, 1.0)))
    near = truth.edge_distance < 2 * h
    assert near.sum() > 40 and (~near).sum() > 40
    # Planar faces: the exact channel is the face normal away from the edges (float32 storage) ...
    assert deg[~near].max() < 1e-4
    # ... and at the creases it beats central differences of the same grid fivefold.
    assert deg[near].mean() < 0.2 * cd2[near].mean()
    # The stored channel is the unit B-rep normal at every active voxel.
    _, nx = grids["normal_x"].active_ijk()
    _, ny = grids["normal_y"].active_ijk()
    _, nz = grids["normal_z"].active_ijk()
    norm = np.sqrt(nx.astype(float) ** 2 + ny.astype(float) ** 2 + nz.astype(float) ** 2)
    assert np.all((np.abs(norm - 1.0) < 1e-6) | (norm == 0.0))  # 0: a centre exactly on an edge


def test_normals_and_assembly_are_refused_for_meshes(tmp_path, capsys):
    src = SAMPLES / "joint.obj"
    out = tmp_path / "joint.vdb"
    assert main(["convert", str(src), "-o", str(out), "--normals", "exact", "--assembly", "separate"]) == 2
    assert "options ['assembly', 'normals'] do not apply to mesh input" in capsys.readouterr().err
    assert not out.exists()


_EMPTY_SCRIPT = """\
from OCP.BRep import BRep_Builder
from OCP.TopoDS import TopoDS_Compound
result = TopoDS_Compound()
BRep_Builder().MakeCompound(result)
"""


@pytest.mark.parametrize(
    "name, make, match",
    [
        ("broken.step", "this is not STEP\n", "not a readable STEP file"),
        ("empty.brep", lambda p: _write_brep(p), "holds no solid and no face"),
        ("frame.step", _wire_assembly, "holds no solid and no face"),
        ("raises.py", "raise ValueError('no part today')\n", "script failed: ValueError: no part today"),
        ("empty_part.py", _EMPTY_SCRIPT, "holds no solid and no face"),
    ],
    ids=["unreadable-step", "empty-shape", "assembly-without-solid", "raising-script", "script-empty-shape"],
)
def test_bad_cad_input_exits_2_names_the_file_and_writes_nothing(tmp_path, capsys, name, make, match):
    src = tmp_path / name
    if callable(make):
        make(src)
    else:
        src.write_text(textwrap.dedent(make))
    out = tmp_path / "out.vdb"
    # -q: no progress lines on stderr before the error (a slow first read may print them).
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.5", "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("distmap convert: error: ") and str(src) in err and match in err
    assert list(tmp_path.iterdir()) == [src]


@pytest.mark.slow
def test_the_sample_build123d_script_converts_as_the_readme_says(tmp_path):
    pytest.importorskip("build123d")
    out = tmp_path / "bracket.vdb"
    assert main(["convert", str(SAMPLES / "bracket.py"), "-o", str(out), "--voxel-size", "0.5mm"]) == 0
    g = vdb.read(out).surface
    assert g.metadata["source_format"] == "build123d" and g.metadata["cad_solids"] == 1
    lo, hi = (np.asarray(b) for b in g.summary()["bbox_world"])
    assert np.allclose(lo, -1.0) and np.allclose(hi, [41.0, 31.0, 31.0])  # the 40 x 30 x 30 part + 3 voxels
    budget = float(g.metadata["cad_error_budget"])
    # Half a voxel under the plate's top face, 4 mm from the hole and 11 mm from the fillet.
    assert abs(float(g.sample_trilinear([[20.0, 15.0, 4.5]])[0]) + 0.5) <= budget
    # In the hole (radius 4 about x = 28, y = 15), 3 mm from its axis: outside, 1 mm from its wall.
    assert abs(float(g.sample_trilinear([[25.0, 15.0, 2.5]])[0]) - 1.0) <= budget + 0.5 ** 2 / 8 / 4.0


@pytest.mark.slow
def test_evaluate_takes_a_build123d_script_as_truth(tmp_path, capsys):
    """``distmap evaluate part.vdb --truth part.py``: the script is the exact B-rep truth."""
    import json

    pytest.importorskip("build123d")
    script = tmp_path / "ball.py"
    script.write_text(textwrap.dedent("""
        from build123d import Sphere

        result = Sphere(5.0)  # radius 5 mm about the origin
    """))
    out = tmp_path / "ball.vdb"
    assert main(["convert", str(script), "-o", str(out), "--voxel-size", "0.5mm"]) == 0
    report = tmp_path / "err.json"
    assert main(["evaluate", str(out), "--truth", str(script), "--samples", "2000", "--json", str(report)]) == 0
    d = json.loads(report.read_text())
    assert d["samples"] == 2000
    g = vdb.read(out).surface
    # Exact surface points: |phi| there is within the grid's stated budget (in voxels).
    assert d["position_error_voxels"]["max"] <= float(g.metadata["cad_error_budget"]) / 0.5
    assert d["normal_error_deg"]["cd2"]["mean"] < 1.0  # 10 voxels of radius
    assert "normal error" in capsys.readouterr().out
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('no part today')\n")
    assert main(["evaluate", str(out), "--truth", str(broken)]) == 2
    assert "broken.py" in capsys.readouterr().err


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


def _box_sdf(p, lo, hi):
    """Exact signed distance to an axis-aligned box (negative inside)."""
    c, r = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
    q = np.abs(p - c) - r
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def test_resolution_sizes_cad_voxels_from_the_exact_box(tmp_path):
    """``--resolution N``: the largest extent of the model's exact box (30 mm) over N, as batch sizes CAD."""
    src, out = tmp_path / "two.brep", tmp_path / "two.vdb"
    _two_boxes(src)
    assert main(["convert", str(src), "-o", str(out), "--resolution", "60"]) == 0
    g = vdb.read(out)["surface"]
    assert g.voxel_size == pytest.approx(0.5, rel=1e-12)
    ijk, val = g.active_ijk()
    xyz = g.transform.index_to_world(ijk)
    truth = np.minimum(_box_sdf(xyz, (0, 0, 0), (10, 10, 10)), _box_sdf(xyz, (20, 0, 0), (30, 10, 10)))
    assert np.abs(val - truth).max() < 0.04 * 0.5
    assert g.metadata["unit"] == "mm"


def test_resolution_and_voxel_size_together_are_refused_for_cad(tmp_path):
    from distmap.converters.dispatch import convert_path
    from distmap.errors import InvalidInputError

    src = tmp_path / "two.brep"
    _two_boxes(src)
    with pytest.raises(InvalidInputError, match="two.brep: give voxel_size or resolution, not both"):
        convert_path(src, voxel_size=0.5, resolution=60)
    with pytest.raises(InvalidInputError, match="resolution must be a positive int"):
        convert_path(src, resolution=0)
