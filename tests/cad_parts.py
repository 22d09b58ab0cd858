"""CAD parts and slow, obvious oracles shared by the CAD tests.

The fixtures ``sphere`` (the radius-5 revolved sphere) and ``tet`` (the tetrahedron)
are read once per test module that imports them.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import DATA, REPO

CAD = DATA / "cad"
SAMPLES = REPO / "samples"
needs_data = pytest.mark.skipif(not CAD.is_dir(), reason=f"shared CAD data not found at {CAD}")


@pytest.fixture(scope="module")
def sphere():
    from distmap.converters import cad

    return cad.read_cad(SAMPLES / "axom_revolved_sphere.step")


@pytest.fixture(scope="module")
def tet():
    from distmap.converters import cad

    return cad.read_cad(SAMPLES / "axom_tet.step")


def _tet_vertices(model) -> np.ndarray:
    from distmap.converters import cad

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
