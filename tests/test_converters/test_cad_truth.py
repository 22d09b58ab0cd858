"""Exact B-rep distances and the evaluator's CAD truth (:mod:`distmap.converters._cad_exact`,
:mod:`distmap.converters._cad_truth`), against OCCT's own extrema and the analytic parts.
"""

from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("OCP")

from cad_parts import CAD, _occt_signed, _seg_dist, _tet_sdf, _tet_vertices, needs_data  # noqa: E402
from cad_parts import sphere, tet  # noqa: E402, F401 (fixtures)
from distmap.converters import cad  # noqa: E402
from distmap.errors import InvalidInputError  # noqa: E402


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
