"""Deviation and curvature of a CAD tessellation (:mod:`distmap.converters._cad_measure`),
against dense lattices, projections and loops.
"""

from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("OCP")

from cad_parts import CAD, needs_data  # noqa: E402
from cad_parts import sphere  # noqa: E402, F401 (fixtures)
from distmap.converters import cad  # noqa: E402


def test_uv_deviation_branch_and_bound_matches_projecting_every_sample():
    """The pruned maximum over the B-spline faces of an open shell equals exact projections of all samples."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.gp import gp_Pnt, gp_Pnt2d
    from OCP.ShapeAnalysis import ShapeAnalysis_Surface
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_measure as ms
    from distmap.converters import _cad_mesh as cm

    m = cad.read_cad(CAD / "occt_shell1_open.brep")
    lo, hi = m.bounds()
    d = 0.05 * float(np.max(hi - lo)) / 64
    with cm._meshed_bodies(list(m.bodies), d, 0.5) as (meshed,):
        faces, exact = [], 0.0
        for face in cm.indexed(meshed, cm._FACE):
            got = cm._face_nodes(face)
            if got is None or ms.analytic_triangle_deviation(BRepAdaptor_Surface(face), got[2], got[3]) is not None:
                continue
            tri, _, v, t = got
            if tri.Deflection() <= d:
                continue
            faces.append((face, tri, v, t))
            p3, p2, bound = ms._uv_samples(face, tri, v, t)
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
        assert ms._uv_deviation(faces) == pytest.approx(exact, rel=1e-12)
        for floor in (0.5 * exact, 0.999 * exact, 1.5 * exact):
            assert max(ms._uv_deviation(faces, floor=floor), floor) == pytest.approx(max(exact, floor), rel=1e-12)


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

    from distmap.converters import _cad_measure as ms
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
                got = ms.analytic_triangle_deviation(surf, v, t)
                a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
                pts = (w[:, 0, None, None] * a + w[:, 1, None, None] * b + w[:, 2, None, None] * c).reshape(-1, 3)
                dense = float(ms.analytic_surface_distance(surf, pts).max())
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

    from distmap.converters._cad_measure import analytic_surface_distance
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
    from distmap.converters._cad_measure import _owner_max

    rng = np.random.default_rng(5)
    owner = np.repeat(rng.integers(0, 5, 30), rng.integers(1, 6, 30))  # runs, owners recurring
    values = rng.random(len(owner))
    expect = np.zeros(6)
    for o, v in zip(owner, values):
        expect[o] = max(expect[o], v)
    np.testing.assert_array_equal(_owner_max(values, owner, 6), expect)
    assert (_owner_max(np.zeros(0), np.zeros(0, int), 3) == 0).all()


def test_lattice_deviation_kernel_matches_the_per_face_closed_forms():
    """Cones and tori (a spindle torus too) in one kernel call: per owner, the per-face lattice maxima."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCone, BRepPrimAPI_MakeTorus
    from OCP.GeomAbs import GeomAbs_SurfaceType
    from OCP.TopAbs import TopAbs_ShapeEnum

    from distmap.converters import _cad_measure as ms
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
                o, d = ms._axis_frame(prim.Position())
                pq = (prim.SemiAngle(), prim.RefRadius()) if kind == GeomAbs_SurfaceType.GeomAbs_Cone else (
                    prim.MajorRadius(), prim.MinorRadius())
                faces.append((k, kind == GeomAbs_SurfaceType.GeomAbs_Cone, o, d, *pq, v, t))
                expect[k] = max(expect[k], ms.analytic_triangle_deviation(surf, v, t))
    assert len({f[0] for f in faces}) == 3 and (expect > 1e-3).all()
    np.testing.assert_allclose(ms._lattice_deviation(faces, 4), np.r_[expect, 0.0], rtol=1e-12, atol=0)


def _bspline_faces(path):
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.GeomAbs import GeomAbs_SurfaceType

    from distmap.converters import _cad_mesh as cm

    m = cad.read_cad(path)
    for body in m.bodies:
        for face in cm.indexed(body.shape, cm._FACE):
            surf = BRepAdaptor_Surface(face)
            if surf.GetType() == GeomAbs_SurfaceType.GeomAbs_BSplineSurface:
                yield face, surf


def _occt_points(surf, u, v) -> np.ndarray:
    """(M, 3): OCCT's points of a face's surface at (u[i], v[i])."""
    return np.array([surf.Value(a, b).Coord() for a, b in zip(u, v)])


@needs_data
@pytest.mark.parametrize("part", ["occt_Motor-c.brep", "occt_bearing.iges", "pythonocc_as1-oc-214.stp"])
def test_bspline_kernel_matches_occts_evaluation(part):
    """Points of every B-spline face (rational ones in Motor and as1) inside the face's parameter
    box (polynomial faces also a little beyond it), as OCCT's adaptor gives them."""
    from distmap.converters._cad_measure import _bspline_of

    rng = np.random.default_rng(11)
    faces = rational = 0
    for face, surf in _bspline_faces(CAD / part):
        spline = _bspline_of(surf)
        faces += 1
        rational += spline.weights.size > 0
        u0, u1, v0, v1 = surf.FirstUParameter(), surf.LastUParameter(), surf.FirstVParameter(), surf.LastVParameter()
        # Beyond the box only for polynomial faces: a rational one's extrapolation is ill-conditioned
        # in both codes (its weights' sum heads for zero), and no triangulation node lies there.
        out = 0.1 if spline.weights.size == 0 else 0.0
        u = rng.uniform(u0 - out * (u1 - u0), u1 + out * (u1 - u0), 12)
        v = rng.uniform(v0 - out * (v1 - v0), v1 + out * (v1 - v0), 12)
        ref = _occt_points(surf, u, v)
        scale = np.abs(ref).max() + np.abs(spline.poles).max()
        np.testing.assert_allclose(spline.points(u, v), ref, rtol=0, atol=1e-12 * scale)
    assert faces >= 10
    assert rational >= (0 if part == "occt_bearing.iges" else 1)


def test_periodic_bspline_wraps_its_parameters():
    """A cylinder of radius 2 as a periodic B-spline: its non-periodic form with wrapped parameters gives
    OCCT's points several periods away; the face's own surface stays periodic."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.Geom import Geom_CylindricalSurface, Geom_RectangularTrimmedSurface
    from OCP.GeomConvert import GeomConvert
    from OCP.gp import gp_Ax3, gp_Dir, gp_Pnt

    from distmap.converters._cad_measure import _bspline_of

    cyl = Geom_CylindricalSurface(gp_Ax3(gp_Pnt(1, 2, 3), gp_Dir(0, 0.6, 0.8)), 2.0)
    b = GeomConvert.SurfaceToBSplineSurface_s(Geom_RectangularTrimmedSurface(cyl, 0.0, 2 * np.pi, -1.0, 3.0))
    assert b.IsUPeriodic()
    surf = BRepAdaptor_Surface(BRepBuilderAPI_MakeFace(b, 1e-7).Face())
    spline = _bspline_of(surf)
    assert spline.period_u == pytest.approx((0.0, 2 * np.pi)) and spline.period_v is None
    assert surf.BSpline().IsUPeriodic()
    rng = np.random.default_rng(2)
    u = rng.uniform(-15.0, 15.0, 40)
    v = rng.uniform(-1.0, 3.0, 40)
    got = spline.points(u, v)
    np.testing.assert_allclose(got, _occt_points(surf, u, v), atol=1e-9)
    axis = np.array([0, 0.6, 0.8])
    rel = got - np.array([1, 2, 3])
    radial = rel - (rel @ axis)[:, None] * axis
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), 2.0, rtol=0.01)  # a polynomial approximation


def test_bspline_kernel_refuses_bad_arrays():
    from distmap.converters._kernels.cad_deviation import bspline_points

    poles = np.zeros((4, 4, 3))
    knots = np.r_[np.zeros(4), np.ones(4)]
    uv = np.zeros(3)
    none = np.zeros((0, 0))
    assert bspline_points(poles, none, knots, knots, 3, 3, uv, uv).shape == (3, 3)
    with pytest.raises(ValueError, match="u_knots: unexpected shape"):
        bspline_points(poles, none, knots[:-1], knots, 3, 3, uv, uv)
    with pytest.raises(ValueError, match="degrees"):
        bspline_points(poles, none, knots, knots, 0, 3, uv, uv)
    with pytest.raises(ValueError, match="fewer than degree"):
        bspline_points(poles, none, np.r_[np.zeros(5), np.ones(5)], knots, 4, 3, uv, uv)
    with pytest.raises(ValueError, match="weights: unexpected shape"):
        bspline_points(poles, np.ones((4, 3)), knots, knots, 3, 3, uv, uv)
    with pytest.raises(ValueError, match="v: unexpected shape"):
        bspline_points(poles, none, knots, knots, 3, 3, uv, uv[:2])
