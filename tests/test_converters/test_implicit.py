"""Implicit shapes: exact distances, exact CSG re-distancing, culling and scene files.

Every kernel is checked against a slow, obvious NumPy oracle written here from the
definitions: closed-form primitive distances, a recursive min/max CSG bound, a
two-sphere boundary made of spherical caps and their circle, convex polyhedra as
hulls of triangles, and a brute-force boundary sampled by bisection on grid edges
with a KD-tree (tolerance tied to the sampling step).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull, cKDTree

from distmap.converters import _band
from distmap.converters._kernels import band as _kb
from distmap.converters.dispatch import convert_path
from distmap.converters.implicit import (
    Box,
    Capsule,
    Cylinder,
    Difference,
    HalfSpace,
    Interior,
    Intersection,
    RoundedBox,
    Sphere,
    Torus,
    Transformed,
    Union,
    convert_file,
    implicit_to_sdf,
    load_scene,
    read_scene,
    rotation_matrix,
)
from distmap.errors import FormatError, InvalidInputError, ResourceLimitError
from distmap.formats.grid import GridClass
from distmap.formats.transform import Transform

REPO = Path(__file__).resolve().parents[2]
F32 = 6.0e-8  # float32 relative rounding (2**-24), with a little room


# --------------------------------------------------------------------------------------
# NumPy oracles, from the definitions
# --------------------------------------------------------------------------------------
def _frame(axis):
    """Axial coordinate and radial distance helpers for an axis through the origin."""
    a = np.asarray(axis, float)
    return a / np.linalg.norm(a)


def _axial_radial(p, c, axis):
    a = _frame(axis)
    v = p - np.asarray(c, float)
    z = v @ a
    rho = np.linalg.norm(v - z[..., None] * a, axis=-1)
    return z, rho


def o_box(p, center, size):
    q = p - np.asarray(center, float)
    hi = np.asarray(size, float) / 2
    lo = -hi
    outside = np.linalg.norm(q - np.clip(q, lo, hi), axis=-1)
    depth = np.min(np.minimum(q - lo, hi - q), axis=-1)
    inside = np.all((q > lo) & (q < hi), axis=-1)
    return np.where(inside, -depth, outside)


def o_cylinder(p, center, axis, radius, height):
    z, rho = _axial_radial(p, center, axis)
    h = height / 2
    az = np.abs(z)
    return np.where(
        (rho <= radius) & (az <= h), -np.minimum(radius - rho, h - az),
        np.where(rho <= radius, az - h, np.where(az <= h, rho - radius, np.hypot(rho - radius, az - h))),
    )


def o_capsule(p, a, b, radius):
    a = np.asarray(a, float)
    ab = np.asarray(b, float) - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - radius


def o_torus(p, center, axis, big, small):
    z, rho = _axial_radial(p, center, axis)
    return np.hypot(rho - big, z) - small


def oracle_sdf(shape, p):
    """Exact distance of a primitive or a transformed primitive."""
    p = np.asarray(p, float)
    if isinstance(shape, Sphere):
        return np.linalg.norm(p - np.asarray(shape.center), axis=-1) - shape.radius
    if isinstance(shape, Box):
        return o_box(p, shape.center, shape.size)
    if isinstance(shape, RoundedBox):
        # Minkowski sum of the inner box and a ball
        inner = np.asarray(shape.size) - 2 * shape.radius
        q = p - np.asarray(shape.center)
        hi = inner / 2
        outside = np.linalg.norm(q - np.clip(q, -hi, hi), axis=-1)
        depth = np.min(np.minimum(q + hi, hi - q), axis=-1)
        inside = np.all((q > -hi) & (q < hi), axis=-1)
        return np.where(inside, -depth, outside) - shape.radius
    if isinstance(shape, Cylinder):
        return o_cylinder(p, shape.center, shape.axis, shape.radius, shape.height)
    if isinstance(shape, Capsule):
        return o_capsule(p, shape.a, shape.b, shape.radius)
    if isinstance(shape, Torus):
        return o_torus(p, shape.center, shape.axis, shape.major_radius, shape.minor_radius)
    if isinstance(shape, HalfSpace):
        return p @ np.asarray(shape.plane_normal) - shape.offset
    if isinstance(shape, Transformed):
        r = np.asarray(shape.rotation)
        local = (p - np.asarray(shape.translation)) @ r / shape.scale
        return shape.scale * oracle_sdf(shape.shape, local)
    raise TypeError(type(shape))


def oracle_bound(shape, p):
    """The min/max CSG combination, recursively."""
    p = np.asarray(p, float)
    if isinstance(shape, Union):
        return np.min([oracle_bound(c, p) for c in shape.children], axis=0)
    if isinstance(shape, Intersection):
        return np.max([oracle_bound(c, p) for c in shape.children], axis=0)
    if isinstance(shape, Difference):
        return np.max([oracle_bound(shape.base, p)] + [-oracle_bound(c, p) for c in shape.cutters], axis=0)
    if isinstance(shape, Transformed) and not _is_primitive_chain(shape):
        r = np.asarray(shape.rotation)
        local = (p - np.asarray(shape.translation)) @ r / shape.scale
        return shape.scale * oracle_bound(shape.shape, local)
    return oracle_sdf(shape, p)


def _is_primitive_chain(shape):
    while isinstance(shape, Transformed):
        shape = shape.shape
    return not isinstance(shape, Union | Intersection | Difference)


def oracle_inside(shape, p):
    return oracle_bound(shape, p) < 0.0


def rng_points(seed, n, lo=-2.0, hi=2.0):
    return np.random.default_rng(seed).uniform(lo, hi, (n, 3))


def random_rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


PRIMITIVES = {
    "sphere": Sphere(0.9, (0.1, -0.2, 0.3)),
    "box": Box((1.6, 1.0, 0.6), (0.1, 0.0, -0.1)),
    "rounded_box": RoundedBox((1.6, 1.2, 0.8), 0.25, (0.0, 0.1, 0.0)),
    "cylinder": Cylinder(0.6, 1.4, (0.0, 0.2, 0.0), (1.0, 1.0, 0.5)),
    "capsule": Capsule((-0.7, 0.1, 0.0), (0.6, -0.3, 0.4), 0.35),
    "torus": Torus(1.0, 0.3, (0.1, 0.0, -0.1), (0.2, 1.0, 0.3)),
    "half_space": HalfSpace((0.3, -1.0, 2.0), 0.4),
}


# --------------------------------------------------------------------------------------
# primitives and transforms: exact closed forms
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(PRIMITIVES), ids=list(PRIMITIVES))
def test_primitive_sdf_matches_closed_form(name):
    shape = PRIMITIVES[name]
    p = rng_points(1, 4000)
    np.testing.assert_allclose(shape.sdf(p), oracle_sdf(shape, p), rtol=0, atol=1e-12)
    np.testing.assert_allclose(shape.bound(p), oracle_sdf(shape, p), rtol=0, atol=1e-12)
    assert shape.is_exact


@pytest.mark.parametrize("name", list(PRIMITIVES), ids=list(PRIMITIVES))
def test_primitive_closest_point_and_normal(name):
    shape = PRIMITIVES[name]
    p = rng_points(2, 2000)
    d = shape.sdf(p)
    cp = shape.closest_point(p)
    n = shape.normal(p)
    # The closest point is on the surface, at the distance, along the normal.
    np.testing.assert_allclose(np.abs(oracle_sdf(shape, cp)), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p - cp, axis=1), np.abs(d), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(cp + d[:, None] * n, p, atol=1e-12)
    # The normal is the gradient of the distance where that is smooth.
    e = 1e-6
    g = np.stack([(oracle_sdf(shape, p + e * u) - oracle_sdf(shape, p - e * u)) / (2 * e) for u in np.eye(3)], 1)
    smooth = np.abs(np.linalg.norm(g, axis=1) - 1.0) < 1e-6
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(n[smooth], g[smooth], atol=1e-5)


def test_hand_derived_primitive_values():
    assert Box(2.0).sdf([2.0, 2.0, 2.0]) == pytest.approx(math.sqrt(3.0), abs=1e-15)
    assert Box((2.0, 4.0, 6.0)).sdf([0.0, 0.0, 0.0]) == pytest.approx(-1.0, abs=1e-15)
    assert Cylinder(1.0, 2.0).sdf([2.0, 0.0, 2.0]) == pytest.approx(math.sqrt(2.0), abs=1e-15)
    assert Torus(2.0, 0.5).sdf([0.0, 0.0, 0.0]) == pytest.approx(1.5, abs=1e-15)
    assert Capsule((0, 0, -1), (0, 0, 1), 0.5).sdf([0.0, 0.0, 3.0]) == pytest.approx(1.5, abs=1e-15)
    assert RoundedBox(2.0, 0.5).sdf([2.0, 2.0, 0.0]) == pytest.approx(math.sqrt(2.0) * 1.5 - 0.5, abs=1e-15)
    assert HalfSpace((0, 0, 2.0), 1.0).sdf([5.0, 5.0, -1.0]) == pytest.approx(-2.0, abs=1e-15)


def test_transformed_distance_is_scaled_rigid_pullback():
    base = Union(Box((1.0, 0.6, 0.4)), Torus(0.8, 0.2))  # CSG inside: exercised below too
    r = random_rotation(3)
    t = np.array([0.3, -0.2, 0.5])
    s = 1.7
    prim = PRIMITIVES["rounded_box"]
    shape = Transformed(prim, rotation=r, translation=t, scale=s)
    p = rng_points(4, 3000, -3, 3)
    local = (p - t) @ r / s
    np.testing.assert_allclose(shape.sdf(p), s * oracle_sdf(prim, local), atol=1e-12)
    assert shape.is_exact
    # Methods compose in the order written: scale, then rotate, then translate.
    chained = prim.scaled(s).rotated(matrix=r).translated(t)
    np.testing.assert_allclose(chained.sdf(p), shape.sdf(p), atol=1e-12)
    moved = Transformed(base, rotation=r, translation=t, scale=s)
    np.testing.assert_allclose(moved.bound(p), s * oracle_bound(base, local), atol=1e-12)


def test_rotation_forms_agree():
    r1 = rotation_matrix(axis=(0, 0, 1), angle=90, degrees=True)
    np.testing.assert_allclose(r1 @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    r2 = rotation_matrix(euler=(0, 0, math.pi / 2))
    np.testing.assert_allclose(r2, r1, atol=1e-15)
    # euler: about x first, then y, then z (fixed axes)
    rx = rotation_matrix(axis=(1, 0, 0), angle=0.3)
    ry = rotation_matrix(axis=(0, 1, 0), angle=-0.7)
    rz = rotation_matrix(axis=(0, 0, 1), angle=1.1)
    np.testing.assert_allclose(rotation_matrix(euler=(0.3, -0.7, 1.1)), rz @ ry @ rx, atol=1e-15)
    # A cylinder along an axis equals a z cylinder rotated onto it.
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    z_to_axis = rotation_matrix(axis=np.cross([0, 0, 1], axis), angle=math.acos(axis[2]))
    p = rng_points(5, 1000)
    np.testing.assert_allclose(
        Cylinder(0.5, 1.0, axis=axis).sdf(p), Cylinder(0.5, 1.0).rotated(matrix=z_to_axis).sdf(p), atol=1e-12
    )


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Sphere(-1.0), "radius must be positive"),
        (lambda: Sphere(float("nan")), "radius must be finite"),
        (lambda: Box((1.0, 0.0, 1.0)), "size must be positive"),
        (lambda: Box((1.0, 1.0)), "size must be 3 numbers"),
        (lambda: RoundedBox(1.0, 0.6), "radius must be at most half"),
        (lambda: Torus(1.0, 1.0), "minor_radius must be below"),
        (lambda: Capsule((0, 0, 0), (0, 0, 0), 1.0), "a and b must differ"),
        (lambda: HalfSpace((0, 0, 0)), "normal must be a non-zero vector"),
        (lambda: Cylinder(1.0, 1.0, axis=(0, 0, 0)), "axis must be a non-zero vector"),
        (lambda: Transformed(Sphere(1.0), scale=0.0), "scale must be positive"),
        (lambda: Transformed(Sphere(1.0), rotation=np.diag([1.0, 1.0, -1.0])), "must be a rotation"),
        (lambda: Transformed("ball"), "shape must be a Shape"),
        (lambda: Difference(Sphere(1.0)), "Difference needs at least 2"),
        (lambda: Union(Sphere(1.0), 3), "Union takes Shape objects"),
        (lambda: rotation_matrix(axis=(0, 0, 1)), "axis and angle go together"),
        (lambda: rotation_matrix(), "exactly one of"),
    ],
    ids=["neg-radius", "nan-radius", "zero-size", "short-size", "rounding", "torus", "capsule",
         "normal", "axis", "scale", "reflection", "not-shape", "difference", "union-type",
         "axis-no-angle", "no-rotation"],
)
def test_bad_shapes_raise(make, match):
    with pytest.raises(InvalidInputError, match=match):
        make()


# --------------------------------------------------------------------------------------
# CSG: the bound, and exact re-distancing
# --------------------------------------------------------------------------------------
def test_bound_kernel_matches_recursive_oracle():
    shape = Difference(
        Intersection(RoundedBox(2.0, 0.1), Sphere(1.35)),
        Union(*(Cylinder(0.45, 3.0, axis=a) for a in np.eye(3))),
        Torus(1.2, 0.1, axis=(1, 1, 0)).translated((0.1, 0, 0)),
    ).rotated(euler=(0.2, 0.1, 0.5)).scaled(1.3)
    p = rng_points(6, 5000)
    np.testing.assert_allclose(shape.bound(p), oracle_bound(shape, p), atol=1e-12)
    assert not shape.is_exact


def two_sphere_oracle(op, ca, ra, cb, rb, p):
    """Signed distance to union / intersection / difference of two spheres, by hand.

    The boundary is made of spherical caps cut by the radical plane plus their common
    circle; on a sphere the distance grows with the angle from the foot point, so the
    nearest point of a cap is the foot point if the cap holds it, else on the circle.
    """
    ca, cb = np.asarray(ca, float), np.asarray(cb, float)
    axis = (cb - ca) / np.linalg.norm(cb - ca)
    dab = np.linalg.norm(cb - ca)
    xa = (dab**2 + ra**2 - rb**2) / (2 * dab)  # circle plane, from ca along axis
    rho = math.sqrt(ra**2 - xa**2)
    v = p - ca
    z = v @ axis
    radial = np.linalg.norm(v - z[:, None] * axis, axis=1)
    circle = np.hypot(z - xa, radial - rho)

    def cap(c, r, keep_inside_other, other_c, other_r):
        w = p - c
        lw = np.linalg.norm(w, axis=1)
        foot = c + r * w / lw[:, None]
        in_other = np.linalg.norm(foot - other_c, axis=1) < other_r
        ok = in_other if keep_inside_other else ~in_other
        return np.where(ok, np.abs(lw - r), circle)

    in_a = np.linalg.norm(p - ca, axis=1) < ra
    in_b = np.linalg.norm(p - cb, axis=1) < rb
    if op == "union":
        dist = np.minimum(cap(ca, ra, False, cb, rb), cap(cb, rb, False, ca, ra))
        inside = in_a | in_b
    elif op == "intersection":
        dist = np.minimum(cap(ca, ra, True, cb, rb), cap(cb, rb, True, ca, ra))
        inside = in_a & in_b
    else:
        dist = np.minimum(cap(ca, ra, False, cb, rb), cap(cb, rb, True, ca, ra))
        inside = in_a & ~in_b
    return np.where(inside, -dist, dist)


TWO_SPHERES = dict(ca=(-0.4513, 0.1027, 0.0061), ra=1.0, cb=(0.5049, -0.0968, 0.2033), rb=0.8)


def _two_spheres(op):
    a = Sphere(TWO_SPHERES["ra"], TWO_SPHERES["ca"])
    b = Sphere(TWO_SPHERES["rb"], TWO_SPHERES["cb"])
    return {"union": a | b, "intersection": a & b, "difference": a - b}[op]


@pytest.mark.parametrize("op", ["union", "intersection", "difference"], ids=str)
def test_two_spheres_exact_everywhere(op):
    shape = _two_spheres(op)
    p = rng_points(7, 6000, -2.0, 2.0)
    want = two_sphere_oracle(op, **TWO_SPHERES, p=p)
    np.testing.assert_allclose(shape.sdf(p), want, atol=1e-12)
    # the bound is strictly weaker somewhere (that is why re-distancing exists)
    assert np.max(np.abs(want) - np.abs(shape.bound(p))) > 0.05
    assert np.all(np.abs(shape.bound(p)) <= np.abs(want) + 1e-12)


def test_union_seam_is_distance_to_intersection_circle():
    # Inside the union near the seam the nearest boundary point is on the circle.
    a, r = 0.5, 1.0
    shape = Sphere(r, (-a, 0, 0)) | Sphere(r, (a, 0, 0))
    rho = math.sqrt(r * r - a * a)
    y = np.linspace(0.05, rho - 0.01, 9)
    p = np.stack([np.zeros_like(y), y, np.zeros_like(y)], 1)
    np.testing.assert_allclose(shape.sdf(p), -(rho - y), atol=1e-13)
    np.testing.assert_allclose(shape.closest_point(p), np.tile([0.0, rho, 0.0], (9, 1)), atol=1e-12)
    np.testing.assert_allclose(shape.normal(p), np.tile([0.0, 1.0, 0.0], (9, 1)), atol=1e-12)


def _equivalents():
    r = random_rotation(11)
    t = np.array([0.2, -0.1, 0.3])

    def place(s):
        return Transformed(s, rotation=r, translation=t)

    return {
        # plane/plane edges and three-plane vertices shared between two boxes
        "box&box": (place(Box((2, 2, 2)) & Box((1.5, 1.0, 3.0), (0.5, 0.3, 0.7))),
                    place(Box((1.25, 1.0, 1.8), (0.375, 0.3, 0.1)))),
        # coincident faces of two primitives, anti-parallel normals
        "box|box": (place(Box((1, 1, 1), (-0.5, 0, 0)) | Box((1, 1, 1), (0.5, 0, 0))), place(Box((2, 1, 1)))),
        "box-slab": (place(Box((2, 2, 2)) - Box((1, 3, 3), (1.0, 0, 0))), place(Box((1.5, 2, 2), (-0.25, 0, 0)))),
        # cylinder/plane rim circles
        "cylinder&plane": (place(Cylinder(0.6, 4.0) & HalfSpace((0, 0, 1), 0.5)),
                           place(Cylinder(0.6, 2.5, (0, 0, -0.75)))),
        # tangent seams: the union is exactly a capsule
        "capsule": (place(Union(Cylinder(0.4, 1.2), Sphere(0.4, (0, 0, 0.6)), Sphere(0.4, (0, 0, -0.6)))),
                    place(Capsule((0, 0, -0.6), (0, 0, 0.6), 0.4))),
        # a box whose faces are far away changes nothing
        "sphere&box": (place(Sphere(0.8) & Box(5.0)), place(Sphere(0.8))),
    }


@pytest.mark.parametrize("name", list(_equivalents()), ids=list(_equivalents()))
def test_csg_identities_reproduce_primitives(name):
    csg, prim = _equivalents()[name]
    rng = np.random.default_rng(12)
    p = rng.uniform(-1.8, 1.8, (5000, 3))
    near = p[np.abs(prim.sdf(p)) < 0.3]
    q = np.concatenate([near, p[:1500]])
    np.testing.assert_allclose(csg.sdf(q), prim.sdf(q), atol=1e-10)


def point_triangle_distance(p, tri):
    """(M,) distance from points to the nearest of triangles (T, 3, 3), brute force."""
    best = np.full(len(p), np.inf)
    for a, b, c in tri:
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n)
        h = (p - a) @ n
        q = p - h[:, None] * n
        inside = np.ones(len(p), bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.cross(v - u, q - u) @ n >= 0
        d = np.where(inside, np.abs(h), np.inf)
        for u, v in ((a, b), (b, c), (c, a)):
            t = np.clip(((p - u) @ (v - u)) / ((v - u) @ (v - u)), 0, 1)
            d = np.minimum(d, np.linalg.norm(p - (u + t[:, None] * (v - u)), axis=1))
        best = np.minimum(best, d)
    return best


def test_convex_polyhedron_edges_and_vertices_exact():
    # A cube cut by two oblique half-spaces, rotated: its edges are lines where planes
    # of different primitives meet, its vertices points where three meet.
    r = random_rotation(13)
    halves = [((1.0, 0.7, 0.4), 0.55), ((-0.3, 1.0, -0.8), 0.45)]
    shape = Transformed(Intersection(Box(2.0), *(HalfSpace(n, o) for n, o in halves)), rotation=r)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    planes = [(np.array(n) / np.linalg.norm(n), o) for n, o in halves]
    planes += [(s * e, 1.0) for e in np.eye(3) for s in (1.0, -1.0)]
    verts = []
    for i in range(len(planes)):
        for j in range(i + 1, len(planes)):
            for k in range(j + 1, len(planes)):
                m = np.array([planes[i][0], planes[j][0], planes[k][0]])
                if abs(np.linalg.det(m)) < 1e-9:
                    continue
                v = np.linalg.solve(m, [planes[i][1], planes[j][1], planes[k][1]])
                if all(n @ v <= o + 1e-12 for n, o in planes):
                    verts.append(v)
    verts = np.array(verts)
    assert len(verts) > len(corners) // 2
    hull = ConvexHull(verts)
    tri = verts[hull.simplices] @ r.T
    p = rng_points(14, 3000, -1.8, 1.8)
    local = p @ r
    inside = np.all([local @ n < o for n, o in planes], axis=0)
    want = np.where(inside, -1, 1) * point_triangle_distance(p, tri)
    np.testing.assert_allclose(shape.sdf(p), want, atol=1e-10)


def boundary_samples(shape, lo, hi, step):
    """Points on the boundary of a CSG solid, by bisection on crossing grid edges.

    Only the NumPy membership oracle is used. Every boundary point of the box lies
    within about ``sqrt(3) * step`` of a sample (the diagonal of its grid cell).
    """
    axes = [np.arange(lo[d], hi[d] + step, step) for d in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    ins = oracle_inside(shape, g.reshape(-1, 3)).reshape(g.shape[:3])
    out = []
    for d in range(3):
        sl0 = [slice(None)] * 3
        sl1 = [slice(None)] * 3
        sl0[d] = slice(None, -1)
        sl1[d] = slice(1, None)
        cross = ins[tuple(sl0)] != ins[tuple(sl1)]
        a = g[tuple(sl0)][cross]
        b = g[tuple(sl1)][cross]
        ia = ins[tuple(sl0)][cross]
        for _ in range(50):
            m = 0.5 * (a + b)
            im = oracle_inside(shape, m)
            same = im == ia
            a = np.where(same[:, None], m, a)
            b = np.where(same[:, None], b, m)
        out.append(0.5 * (a + b))
    return np.concatenate(out)


_BITE_ROT = rotation_matrix(axis=(1, 2, 3), angle=0.4)
SAMPLED = {
    # (shape, centre of a region around a seam)
    # a plane cutting a cylinder obliquely: an elliptic edge
    "ellipse": (Cylinder(0.5, 2.0) & HalfSpace((0.5, 0.0, 1.0), 0.2), (0.45, 0.1, -0.02)),
    # two cylinders crossing: quartic edges (concave seams inside the union)
    "cross": (Cylinder(0.4, 2.0, axis=(1, 0, 0)) | Cylinder(0.3, 2.0, axis=(0, 1, 0.2)), (0.25, 0.2, 0.33)),
    # box with a spherical bite at a corner, rotated: circle arcs and their end points
    "bite": ((Box(1.6) - Sphere(0.7, (0.8, 0.8, 0.8))).rotated(matrix=_BITE_ROT), _BITE_ROT @ [0.32, 0.28, 0.8]),
    # torus fused with a box: torus/plane seams
    "torus|box": (Torus(0.7, 0.25) | Box((0.6, 0.6, 0.9), (0.7, 0.0, 0.0)), (0.4, 0.2, 0.2)),
}


@pytest.mark.parametrize("name", list(SAMPLED), ids=list(SAMPLED))
def test_csg_against_sampled_boundary(name):
    shape, centre = SAMPLED[name]
    centre = np.asarray(centre, float)
    inner, margin, step = 0.15, 0.1, 0.004
    rng = np.random.default_rng(15)
    p = centre + rng.uniform(-inner, inner, (20000, 3))
    p = p[np.abs(shape.bound(p)) < 0.06]
    d = shape.sdf(p)
    keep = np.abs(d) < 0.06  # the sampled box holds every boundary point this near
    p, d = p[keep][:600], d[keep][:600]
    assert len(p) == 600
    samples = boundary_samples(shape, centre - inner - margin, centre + inner + margin, step)
    sampled, _ = cKDTree(samples).query(p)
    cover = math.sqrt(3.0) * step
    # never farther than a true boundary point; never nearer than the sampling allows
    assert np.all(np.abs(d) <= sampled + 1e-9)
    assert np.all(np.abs(d) >= sampled - cover)
    # the seam matters here: the bound is off by more than the sampling tolerance
    assert np.max(np.abs(d) - np.abs(shape.bound(p))) > cover
    np.testing.assert_array_equal(d < 0, oracle_inside(shape, p))
    # the closest point is a boundary point at that distance
    cp = shape.closest_point(p)
    n = shape.normal(p)
    np.testing.assert_allclose(np.linalg.norm(p - cp, axis=1), np.abs(d), atol=1e-12)
    e = 1e-7
    flips = oracle_inside(shape, cp - e * n) != oracle_inside(shape, cp + e * n)
    assert flips.mean() > 0.99


def test_sdf_is_exact_far_from_sphere_seams_too():
    # Faces and circle edges are exact at any distance, not just in the band.
    for op in ("union", "intersection", "difference"):
        p = rng_points(16, 2000, -6, 6)
        np.testing.assert_allclose(_two_spheres(op).sdf(p), two_sphere_oracle(op, **TWO_SPHERES, p=p), atol=1e-11)


# --------------------------------------------------------------------------------------
# conversion to a narrow-band grid
# --------------------------------------------------------------------------------------
def dense_box(grid, shape):
    lo, hi = shape.bounds()
    h = grid.voxel_size
    pad = grid.background + 2 * h
    i0 = np.floor((lo - pad) / h).astype(int)
    i1 = np.ceil((hi + pad) / h).astype(int)
    axes = [np.arange(i0[d], i1[d] + 1) for d in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


CONVERT = {
    "sphere": (Sphere(0.7, (0.013, -0.021, 0.034)), lambda s, p: oracle_sdf(s, p)),
    "torus": (Torus(0.6, 0.2, (0.0, 0.05, 0.0), (1, 2, 3)), lambda s, p: oracle_sdf(s, p)),
    "rounded_box": (RoundedBox((1.0, 0.7, 0.5), 0.1).rotated(euler=(0.3, 0.2, 0.1)), lambda s, p: oracle_sdf(s, p)),
    "two-spheres": (_two_spheres("union"), lambda s, p: two_sphere_oracle("union", **TWO_SPHERES, p=p)),
    "bitten": (_two_spheres("difference"), lambda s, p: two_sphere_oracle("difference", **TWO_SPHERES, p=p)),
}


@pytest.mark.parametrize("name", list(CONVERT), ids=list(CONVERT))
def test_grid_band_is_exact_and_complete(name):
    shape, oracle = CONVERT[name]
    h, hw = 0.025, 3.0
    g = implicit_to_sdf(shape, voxel_size=h, half_width=hw)
    assert g.grid_class is GridClass.LEVEL_SET
    assert g.background == float(np.float32(hw * h))
    assert g.dtype == np.float32
    ijk = dense_box(g, shape)
    d = oracle(shape, g.transform.index_to_world(ijk))
    band = np.abs(d) < g.background
    # active set is exactly {|d| < background} over the whole box around the shape
    np.testing.assert_array_equal(g.is_active_ijk(ijk), band)
    assert g.active_voxels == int(band.sum())
    v = g.values_at_ijk(ijk)
    np.testing.assert_allclose(v[band], d[band], rtol=0, atol=F32 * g.background + 1e-12)
    # inactive voxels and tiles keep the sign: +-background
    np.testing.assert_array_equal(v[~band], np.where(d[~band] < 0, -1, 1) * np.float32(g.background))


def test_grid_of_lattice_aligned_shared_faces():
    # Voxel centres on a face two boxes share are inside the union, not on a crack;
    # likewise where a cutter's face coincides with the base's.
    h = 0.05
    pairs = [
        (Box((1.0, 1.0, 1.0), (-0.5, 0, 0)) | Box((1.0, 1.0, 1.0), (0.5, 0, 0)), Box((2.0, 1.0, 1.0))),
        (Box(2.0) - Box((2.0, 2.0, 3.0), (1.0, 0, 0)), Box((1.0, 2.0, 2.0), (-0.5, 0, 0))),
    ]
    for csg, box in pairs:
        a = implicit_to_sdf(csg, voxel_size=h)
        b = implicit_to_sdf(box, voxel_size=h)
        ijk = dense_box(b, box)
        np.testing.assert_array_equal(a.is_active_ijk(ijk), b.is_active_ijk(ijk))
        np.testing.assert_allclose(a.values_at_ijk(ijk), b.values_at_ijk(ijk), atol=1e-7)
    on_face = np.array([[0.0, 0.1, 0.2], [0.0, -0.3, 0.05]])
    np.testing.assert_allclose(pairs[0][0].sdf(on_face), pairs[0][1].sdf(on_face), atol=1e-12)


def test_grid_tiles_hold_inside_sign_at_every_level():
    r = 1.0
    shape = Sphere(r)
    h = 0.004  # 250 voxels: level-2 (128^3) tiles fit inside
    g = implicit_to_sdf(shape, voxel_size=h)
    levels = set(np.unique(g.tile_levels).tolist())
    assert {1, 2} <= levels
    assert not g.tile_active.any()
    np.testing.assert_array_equal(g.tile_values, -g.background)
    spans = np.array([0, 8, 128, 4096])[g.tile_levels]
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    far = g.tile_origins[:, None, :] + corners[None] * (spans[:, None, None] - 1)
    # every voxel of a tile is at least a band inside (the farthest is a corner)
    assert np.all(oracle_sdf(shape, g.transform.index_to_world(far.reshape(-1, 3))) <= -g.background)
    rng = np.random.default_rng(17)
    deep = rng.normal(size=(2000, 3))
    deep *= (rng.uniform(0, r - 0.05, 2000) / np.linalg.norm(deep, axis=1))[:, None]
    np.testing.assert_array_equal(g.sample_nearest(deep), -np.float32(g.background))
    far_out = rng.uniform(-50, 50, (2000, 3))
    far_out = far_out[np.linalg.norm(far_out, axis=1) > r + 0.05]
    np.testing.assert_array_equal(g.sample_nearest(far_out), np.float32(g.background))


def test_root_tiles_inside_a_huge_shape():
    # plan_band on its own: a region deep inside a sphere becomes level-3 tiles.
    t = Transform.uniform(1.0)
    shape = Sphere(1e5, (4096.0, 4096.0, 4096.0))
    plan = _band.plan_band(shape.bound, transform=t, index_lo=(0, 0, 0), index_hi=(8191, 8191, 8191), reach=3.0)
    assert len(plan.leaf_origins) == 0
    np.testing.assert_array_equal(plan.tile_levels, [3] * 8)
    assert plan.visits[0] == (4096, 8, 0)


def test_culling_work_grows_with_surface_not_volume():
    shape = Sphere(1.0, (0.011, 0.007, -0.013))
    counts = []
    for h in (0.01, 0.005):
        t = Transform.uniform(h)
        lo, hi = _band.index_box(*shape.bounds(), voxel_size=h, pad=3 * h)
        plan = _band.plan_band(shape.bound, transform=t, index_lo=lo, index_hi=hi, reach=3 * h)
        counts.append((len(plan.leaf_origins), plan.nodes_tested))
    leaves = counts[1][0] / counts[0][0]
    tested = counts[1][1] / counts[0][1]
    assert 3.5 < leaves < 4.5, counts
    assert 3.0 < tested < 5.0, counts


def test_culling_keeps_every_band_voxel():
    # Independent of the leaf kernel: every voxel with |d| < band lies in a planned leaf.
    shape = SAMPLED["bite"][0]
    h = 0.02
    t = Transform.uniform(h)
    lo, hi = _band.index_box(*shape.bounds(), voxel_size=h, pad=3 * h)
    plan = _band.plan_band(shape.bound, transform=t, index_lo=lo, index_hi=hi, reach=3 * h)
    axes = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    xyz = t.index_to_world(ijk)
    near = np.abs(shape.bound(xyz)) < 3 * h  # |sdf| >= |bound|: nothing else can be in the band
    band = np.zeros(len(ijk), bool)
    band[near] = np.abs(shape.sdf(xyz[near])) < 3 * h
    planned = {tuple(o) for o in plan.leaf_origins.tolist()}
    blocks = {tuple(b) for b in ((ijk[band] >> 3) << 3).tolist()}
    assert blocks <= planned
    assert len(planned) < 1.6 * len(blocks)


def test_fill_interior_holds_exact_depth():
    shape = Sphere(0.5, (0.0123, -0.0071, 0.0042))
    g = implicit_to_sdf(shape, voxel_size=0.05, interior="fill")
    assert g.tile_count == 0
    ijk = dense_box(g, shape)
    d = oracle_sdf(shape, g.transform.index_to_world(ijk))
    want_active = (d < 0) | (np.abs(d) < g.background)
    np.testing.assert_array_equal(g.is_active_ijk(ijk), want_active)
    v = g.values_at_ijk(ijk)
    np.testing.assert_allclose(v[want_active], d[want_active], atol=F32)
    assert v.min() < -0.45  # the centre: far deeper than the band


def test_grid_of_empty_intersection_is_empty():
    g = implicit_to_sdf(Sphere(0.5) & Sphere(0.5, (3, 0, 0)), voxel_size=0.1)
    assert g.leaf_count == 0 and g.tile_count == 0 and g.active_voxels == 0


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(shape=HalfSpace((0, 0, 1))), InvalidInputError, "unbounded"),
        (dict(shape=Sphere(1.0) | HalfSpace((0, 0, 1))), InvalidInputError, "unbounded"),
        (dict(voxel_size=-0.1), InvalidInputError, "voxel_size must be a finite positive"),
        (dict(voxel_size=float("nan")), InvalidInputError, "voxel_size must be a finite positive"),
        (dict(half_width=0), InvalidInputError, "half_width must be positive"),
        (dict(interior="solid"), InvalidInputError, "interior must be one of 'band', 'fill'"),
        (dict(shape="sphere"), InvalidInputError, "shape must be a Shape"),
        (dict(limit_bytes=10**6), ResourceLimitError, "narrow band needs about"),
        (dict(voxel_size=1e-7), InvalidInputError, "beyond the grid's"),
    ],
    ids=["half-space", "union-half-space", "neg-voxel", "nan-voxel", "half-width", "interior",
         "not-shape", "limit", "too-fine"],
)
def test_conversion_refuses_bad_input(kwargs, error, match):
    args = dict(shape=Sphere(1.0), voxel_size=0.01)
    args.update(kwargs)
    shape = args.pop("shape")
    with pytest.raises(error, match=match):
        implicit_to_sdf(shape, **args)


def test_compact_rows_and_merge_tiles_match_numpy():
    rng = np.random.default_rng(18)
    v = rng.normal(size=(50, 512)).astype(np.float32)
    a = rng.random((50, 512)) < 0.5
    keep = rng.random(50) < 0.4
    want_v, want_a = v[keep].copy(), a[keep].copy()
    n = _kb.compact_rows(v, a, keep)
    assert n == keep.sum()
    np.testing.assert_array_equal(v[:n], want_v)
    np.testing.assert_array_equal(a[:n], want_a)
    # 4096 level-1 tiles filling one level-2 slot fold into it; a partial slot stays.
    g = np.arange(16) * 8
    full = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    part = full[:100] + 128
    o, lv = _band.merge_tiles(np.concatenate([full, part]), np.ones(4196, np.uint8))
    assert sorted(map(tuple, o[lv == 2].tolist())) == [(0, 0, 0)]
    assert (lv == 1).sum() == 100


# --------------------------------------------------------------------------------------
# scene files
# --------------------------------------------------------------------------------------
MINIMAL = """
[[shape]]
type = "sphere"
radius = 1.0
center = [0.0, 0.0, 0.0]
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_minimal_scene_is_the_sphere(tmp_path):
    path = write(tmp_path, MINIMAL)
    assert load_scene(path) == Sphere(1.0)
    gs = convert_file(path, voxel_size=0.05)
    assert gs.surface.equals(implicit_to_sdf(Sphere(1.0), voxel_size=0.05))
    # through the dispatcher, as the CLI calls it
    assert convert_path(path, voxel_size=0.05, half_width=3.0).surface.equals(gs.surface)


def test_scene_transforms_csg_and_defs_build_the_same_shapes(tmp_path):
    text = """
    voxel_size = 0.04
    half_width = 2.5
    interior = "fill"
    description = "test"

    [defs.hole]
    type = "cylinder"
    radius = 0.3
    height = 3.0
    axis = [1, 0, 0]

    [defs.pair]
    type = "union"
    children = [{ use = "hole" }, { use = "hole", rotate = { axis = [0, 0, 1], degrees = 90 } }]

    [[shape]]
    type = "difference"
    scale = 2.0
    rotate = { euler_degrees = [10, 20, 30] }
    translate = [1, 2, 3]
    children = [{ type = "box", size = 1.5 }, { use = "pair" }]

    [[shape]]
    type = "intersection"
    [[shape.children]]
    type = "torus"
    major_radius = 1.0
    minor_radius = 0.2
    [[shape.children]]
    type = "half_space"
    normal = [0, 0, 2]
    point = [0, 0, 0.1]

    [[shape]]
    type = "capsule"
    a = [0, 0, 0]
    b = [0, 0, 1]
    radius = 0.1
    """
    scene = read_scene(write(tmp_path, text))
    hole = Cylinder(0.3, 3.0, axis=(1, 0, 0))
    pair = Union(hole, Transformed(hole, rotation=rotation_matrix(axis=(0, 0, 1), angle=90, degrees=True)))
    first = Transformed(
        Transformed(Transformed(Difference(Box(1.5), pair), scale=2.0),
                    rotation=rotation_matrix(euler=(10, 20, 30), degrees=True)),
        translation=(1, 2, 3),
    )
    want = Union(first, Intersection(Torus(1.0, 0.2), HalfSpace((0, 0, 1), 0.1)), Capsule((0, 0, 0), (0, 0, 1), 0.1))
    assert scene.shape == want
    assert (scene.voxel_size, scene.half_width, scene.interior, scene.description) == (0.04, 2.5, Interior.FILL, "test")


def test_scene_defaults_and_overrides(tmp_path):
    path = write(tmp_path, "voxel_size = 0.1\nhalf_width = 2.0\n" + MINIMAL)
    g = convert_file(path).surface
    assert (g.voxel_size, g.background) == (0.1, float(np.float32(2.0 * 0.1)))
    g = convert_file(path, voxel_size=0.05, half_width=3.0).surface
    assert (g.voxel_size, g.background) == (0.05, float(np.float32(3.0 * 0.05)))
    # resolution: voxels across the largest extent, over the scene's voxel size
    g = convert_file(path, resolution=40).surface
    assert g.voxel_size == pytest.approx(2.0 / 40)
    with pytest.raises(InvalidInputError, match="no voxel size"):
        convert_file(write(tmp_path, MINIMAL, "bare.toml"))
    with pytest.raises(InvalidInputError, match="resolution must be a positive int"):
        convert_file(path, resolution=0)


def test_sample_scene_size_at_its_default_voxel_size():
    scene = read_scene(REPO / "samples" / "scene.toml")
    assert scene.voxel_size is not None
    g = convert_file(REPO / "samples" / "scene.toml").surface
    assert 5_000 < g.active_voxels < 1_000_000
    ijk, v = g.active_ijk()
    pick = np.random.default_rng(19).choice(len(v), 3000, replace=False)
    np.testing.assert_allclose(v[pick], scene.shape.sdf(g.transform.index_to_world(ijk[pick])), atol=F32)


BAD_SCENES = [
    ("[[shape]]\ntype = 'cone'\nradius = 1.0\n", r"scene\.toml: \[\[shape\]\] #1: key 'type': unknown shape type 'cone'"),
    ("[[shape]]\ntype = 'sphere'\n", r"\[\[shape\]\] #1 \(sphere\): missing key 'radius'"),
    ("[[shape]]\ntype = 'sphere'\nradius = -1.0\n", r"\(sphere\): key 'radius': radius must be positive, got -1"),
    ("[[shape]]\ntype = 'box'\nsize = [1, -2, 3]\n", r"\(box\): key 'size': size must be positive"),
    ("[[shape]]\ntype = 'box'\nsize = [1, 2]\n", r"\(box\): key 'size': expected 3 numbers"),
    ("[[shape]]\ntype = 'sphere'\nradius = 'big'\n", r"key 'radius': expected a number, got 'big'"),
    ("[[shape]]\ntype = 'sphere'\nradius = 1\nradious = 2\n", r"\(sphere\): unknown key 'radious'"),
    ("voxelsize = 0.1\n[[shape]]\ntype = 'sphere'\nradius = 1\n", r"unknown top-level key 'voxelsize'"),
    ("voxel_size = -0.1\n[[shape]]\ntype = 'sphere'\nradius = 1\n", r"key 'voxel_size': expected a positive number"),
    ("interior = 'solid'\n[[shape]]\ntype = 'sphere'\nradius = 1\n", r"key 'interior': expected one of 'band', 'fill'"),
    ("[[shape]]\ntype = 'torus'\nmajor_radius = 1\nminor_radius = 2\n", r"\(torus\): key 'minor_radius': minor_radius must be below"),
    ("[[shape]]\ntype = 'difference'\nchildren = [{ type = 'sphere', radius = 1 }]\n", r"difference needs at least 2"),
    ("[[shape]]\ntype = 'union'\nchildren = [{ type = 'sphere' }]\n", r"#1 \(union\) > children #1 \(sphere\): missing key 'radius'"),
    ("[[shape]]\ntype = 'sphere'\nradius = 1\nrotate = { axis = [0, 0, 1] }\n", r"key 'rotate': expected exactly one of"),
    ("[[shape]]\ntype = 'sphere'\nradius = 1\nscale = 0\n", r"key 'scale': must be positive"),
    ("[[shape]]\nuse = 'nut'\n", r"key 'use': no shape named 'nut' in \[defs\]"),
    ("[defs.a]\nuse = 'b'\n[defs.b]\nuse = 'a'\n[[shape]]\nuse = 'a'\n", r"uses itself \(a -> b -> a\)"),
    ("[[shape]]\nradius = 1\n", r"missing key 'type' \(or 'use'\)"),
    ("description = 'nothing'\n", r"no \[\[shape\]\] tables"),
    ("[shape]\ntype = 'sphere'\n", r"key 'shape': expected \[\[shape\]\] tables"),
    ("[[shape]\ntype = 'sphere'\n", r"scene\.toml: not a valid TOML file"),
]


@pytest.mark.parametrize(("text", "match"), BAD_SCENES, ids=[f"bad{i}" for i in range(len(BAD_SCENES))])
def test_bad_scenes_name_file_table_and_key(tmp_path, text, match):
    with pytest.raises(FormatError, match=match):
        read_scene(write(tmp_path, text))


def test_missing_scene_file(tmp_path):
    with pytest.raises(InvalidInputError, match="no such file"):
        read_scene(tmp_path / "absent.toml")
