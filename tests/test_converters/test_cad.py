"""CAD conversion (:mod:`distmap.converters.cad`): error budget, exact mode, assemblies, splits.

Numbers are checked against analytic truth where the part has one (the radius-5
sphere, the tetrahedron) and against OCCT's own ``BRepExtrema_DistShapeShape`` +
``BRepClass3d_SolidClassifier`` (a slow, obvious oracle) elsewhere.
"""

from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("OCP")

from cad_parts import CAD, SAMPLES, _tet_sdf, _tet_vertices, needs_data  # noqa: E402
from cad_parts import sphere, tet  # noqa: E402, F401 (fixtures)
from distmap.converters import cad  # noqa: E402
from distmap.converters.dispatch import convert_path  # noqa: E402
from distmap.errors import InvalidInputError, ResourceLimitError  # noqa: E402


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
