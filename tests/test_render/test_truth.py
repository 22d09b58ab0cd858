"""Ground truths: exact surface sampling, normals, distances, edges and mesh queries."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.errors import InvalidInputError, UnsupportedFormatError
from distmap.render.truth import (
    BoxTruth,
    DelegateTruth,
    ImplicitTruth,
    MeshTruth,
    SphereTruth,
    TorusTruth,
    random_rotation,
    truth_from_source,
)


def icosphere(level=2, radius=1.0, center=(0.0, 0.0, 0.0)):
    """Octahedron subdivided ``level`` times and pushed onto a sphere (outward winding)."""
    v = [np.array(p, float) for p in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
    f = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    for _ in range(level):
        cache = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = v[a] + v[b]
                v.append(m / np.linalg.norm(m))
                cache[key] = len(v) - 1
            return cache[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = nf
    return np.array(v) * radius + np.asarray(center), np.array(f)


def cube_mesh(half=1.0):
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    return v, np.array(f)


def test_sphere_samples_are_exact_and_area_uniform():
    t = SphereTruth((0.3, -0.2, 0.1), 2.0)
    rng = np.random.default_rng(0)
    p, n = t.sample_surface(40000, rng)
    np.testing.assert_allclose(np.linalg.norm(p - t.center, axis=1), 2.0, rtol=1e-12)
    np.testing.assert_allclose(n, (p - t.center) / 2.0, atol=1e-12)
    # Archimedes: the height of a uniform point on a sphere is uniform.
    counts, _ = np.histogram(p[:, 2] - t.center[2], bins=10, range=(-2, 2))
    assert np.abs(counts - 4000).max() < 5 * np.sqrt(4000)
    np.testing.assert_allclose(t.sdf(p), 0.0, atol=1e-12)
    np.testing.assert_allclose(t.normals_near(t.center + 3.0 * n), n, atol=1e-12)


def test_torus_samples_follow_the_area_element():
    rng = np.random.default_rng(1)
    rot = random_rotation(rng)
    t = TorusTruth((1.0, 0.0, -1.0), 3.0, 1.0, rotation=rot)
    p, n = t.sample_surface(40000, rng)
    np.testing.assert_allclose(t.sdf(p), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(t.normals_near(p + 0.3 * n), n, atol=1e-12)
    # The outer half (cos v > 0) has area fraction 1/2 + r / (pi R).
    q = (p - t.center) @ rot
    outer = np.hypot(q[:, 0], q[:, 1]) > 3.0
    assert abs(outer.mean() - (0.5 + 1.0 / (3 * np.pi))) < 0.01
    # Normals are the unit gradient of the distance (central differences).
    e = 1e-6
    g = np.stack([(t.sdf(p + e * np.eye(3)[a]) - t.sdf(p - e * np.eye(3)[a])) / (2 * e) for a in range(3)], 1)
    np.testing.assert_allclose(g, n, atol=1e-6)


def test_box_faces_by_area_and_edge_distance_by_brute_force():
    rng = np.random.default_rng(2)
    rot = random_rotation(rng)
    t = BoxTruth((0.5, 0.0, 0.0), (1.0, 2.0, 0.5), rotation=rot)
    p, n = t.sample_surface(30000, rng)
    np.testing.assert_allclose(t.sdf(p), 0.0, atol=1e-12)
    local_n = np.rint(n @ rot).astype(int)
    axis = np.argmax(np.abs(local_n), axis=1)
    frac = np.bincount(axis, minlength=3) / len(axis)
    areas = np.array([2 * 0.5, 1 * 0.5, 1 * 2]) * 4  # y*z, x*z, x*y per pair of faces
    np.testing.assert_allclose(frac, areas / areas.sum(), atol=0.01)
    np.testing.assert_allclose(t.normals_near(p + 0.05 * n), n, atol=1e-12)
    # Edge distance against points densely spread along the 12 edges.
    q = p[:300]
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * t.half
    dense = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(corners[i] != corners[j]) == 1:
                s = np.linspace(0, 1, 4001)[:, None]
                dense.append(corners[i] + s * (corners[j] - corners[i]))
    dense = np.concatenate(dense) @ rot.T + t.center
    brute = np.linalg.norm(q[:, None] - dense[None], axis=2).min(1)
    np.testing.assert_allclose(t.edge_distance(q), brute, atol=1e-3)


def test_mesh_closest_points_against_dense_barycentric_oracle():
    v, f = icosphere(level=1, radius=1.5)
    t = MeshTruth(v, f)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(60, 3)) * 1.2
    q, fi = t.closest(x)
    # Oracle: every triangle sampled on a fine barycentric lattice.
    k = 60
    a, b = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
    keep = a + b <= k
    bary = np.stack([a[keep], b[keep]], 1) / k
    tri = v[f]
    pts = tri[:, 0, None] + bary[None, :, :1] * (tri[:, 1] - tri[:, 0])[:, None] + \
        bary[None, :, 1:] * (tri[:, 2] - tri[:, 0])[:, None]
    pts = pts.reshape(-1, 3)
    brute = np.linalg.norm(x[:, None] - pts[None], axis=2).min(1)
    got = np.linalg.norm(q - x, axis=1)
    assert np.all(got <= brute + 1e-12)
    assert np.all(got >= brute - 0.02)
    # The reported face holds the point.
    np.testing.assert_allclose(np.einsum("ij,ij->i", q - v[t.faces[fi, 0]], t.face_normals[fi]), 0, atol=1e-12)


def test_mesh_inside_sign_and_sharp_edges_of_a_cube():
    v, f = cube_mesh(1.0)
    t = MeshTruth(v, f)
    assert not t.flipped
    a, b = t.sharp_edges(30.0)
    assert len(a) == 12
    np.testing.assert_allclose(np.linalg.norm(b - a, axis=1), 2.0)
    rng = np.random.default_rng(4)
    x = rng.uniform(-2, 2, size=(500, 3))
    x = x[np.abs(np.abs(x).max(1) - 1.0) > 1e-3]
    np.testing.assert_array_equal(t.inside(x), np.abs(x).max(1) < 1.0)
    d = t.sdf(x)
    exact = BoxTruth((0, 0, 0), 1.0).sdf(x)
    np.testing.assert_allclose(d, exact, atol=1e-12)
    # Flipped winding is detected and the normals still point outward.
    tf = MeshTruth(v, f[:, ::-1])
    assert tf.flipped
    np.testing.assert_allclose(tf.face_normals, t.face_normals, atol=1e-12)
    p, n = t.sample_surface(1000, rng)
    ed = t.edge_distance(p)
    np.testing.assert_allclose(ed, BoxTruth((0, 0, 0), 1.0).edge_distance(p), atol=1e-12)


def test_mesh_samples_are_area_uniform():
    v, f = cube_mesh(1.0)
    v = v * np.array([1.0, 2.0, 3.0])
    t = MeshTruth(v, f)
    p, n = t.sample_surface(30000, np.random.default_rng(5))
    axis = np.argmax(np.abs(n), axis=1)
    frac = np.bincount(axis, minlength=3) / len(axis)
    areas = np.array([2 * 3, 1 * 3, 1 * 2], float)
    np.testing.assert_allclose(frac, areas / areas.sum(), atol=0.01)


def test_mesh_curvature_estimate_of_a_sphere():
    v, f = icosphere(level=4, radius=2.0)
    t = MeshTruth(v, f)
    kappa = t.estimate_max_curvature(percentile=50.0)
    assert abs(kappa - 0.5) < 0.05


def test_implicit_truth_from_converter_shapes():
    impl = pytest.importorskip("distmap.converters.implicit")
    shape = impl.Box(size=(2.0, 1.0, 0.5), center=(0.1, 0.2, 0.3))
    t = truth_from_source(shape)
    assert isinstance(t, ImplicitTruth)
    rng = np.random.default_rng(6)
    p, n = t.sample_surface(20000, rng, spacing=0.05)
    np.testing.assert_allclose(shape.sdf(p), 0.0, atol=1e-9)
    axis = np.argmax(np.abs(n), axis=1)
    frac = np.bincount(axis, minlength=3) / len(axis)
    areas = np.array([1.0 * 0.5, 2.0 * 0.5, 2.0 * 1.0])
    np.testing.assert_allclose(frac, areas / areas.sum(), atol=0.015)
    ball = truth_from_source(impl.Sphere(radius=1.0))
    p, n = ball.sample_surface(20000, rng, spacing=0.05)
    counts, _ = np.histogram(p[:, 2], bins=8, range=(-1, 1))
    assert np.abs(counts - 2500).max() < 5 * np.sqrt(2500)
    np.testing.assert_allclose(n, p, atol=1e-9)


def test_truth_from_scene_file(tmp_path):
    pytest.importorskip("distmap.converters.implicit")
    scene = tmp_path / "ball.toml"
    scene.write_text('[[shape]]\ntype = "sphere"\nradius = 0.75\n', encoding="utf-8")
    t = truth_from_source(scene)
    p, _ = t.sample_surface(500, np.random.default_rng(0), spacing=0.05)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.75, atol=1e-9)


def test_truth_from_source_accepts_meshes_and_refuses_the_unknown(tmp_path):
    v, f = cube_mesh()
    assert isinstance(truth_from_source((v, f)), MeshTruth)
    t = SphereTruth((0, 0, 0), 1.0)
    assert truth_from_source(t) is t
    with pytest.raises(InvalidInputError, match="no such file"):
        truth_from_source(tmp_path / "missing.toml")
    other = tmp_path / "part.xyz"
    other.write_text("1 2 3", encoding="utf-8")
    with pytest.raises(UnsupportedFormatError, match="no ground truth for this kind of file"):
        truth_from_source(other)
    with pytest.raises(InvalidInputError, match="truth must be a Truth"):
        truth_from_source(42)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: SphereTruth((0, 0, 0), -1.0), "radius must be positive"),
        (lambda: TorusTruth((0, 0, 0), 1.0, 2.0), "torus needs 0 < minor < major"),
        (lambda: BoxTruth((0, 0, 0), (1.0, 0.0, 1.0)), "half_size must be positive"),
        (lambda: MeshTruth(np.zeros((3, 2)), [[0, 1, 2]]), r"vertices must be \(V, 3\)"),
        (lambda: MeshTruth(np.eye(3), [[0, 1, 3]]), "faces index vertices 0..2"),
        (lambda: MeshTruth(np.zeros((3, 3)), [[0, 1, 2]]), "no triangle of positive area"),
        (lambda: SphereTruth((0, 0, 0), 1.0).sample_surface(0, np.random.default_rng(0)),
         "number of samples must be >= 1"),
    ],
    ids=["radius", "torus", "box", "vertices", "faces", "degenerate", "samples"],
)
def test_truth_inputs_are_checked(call, match):
    with pytest.raises(InvalidInputError, match=match):
        call()


def test_mesh_file_and_delegate_truths(data_dir):
    pytest.importorskip("distmap.converters.mesh")
    t = truth_from_source(data_dir / "meshes" / "classic" / "joint.obj")
    assert isinstance(t, MeshTruth) and len(t.faces) == 446
    p, n = t.sample_surface(200, np.random.default_rng(0))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)

    class Exact:  # what a converter's exact surface offers
        kind = "exact"

        def sample_surface(self, n, rng, *, spacing=None, bounds=None):
            return SphereTruth((0, 0, 0), 2.0).sample_surface(n, rng)

        def normals_near(self, xyz):
            return 3.0 * np.asarray(xyz)

    d = truth_from_source(Exact())
    assert isinstance(d, DelegateTruth) and d.kind == "exact" and d.sdf([[0, 0, 0]]) is None
    p, n = d.sample_surface(10, np.random.default_rng(1))
    np.testing.assert_allclose(d.normals_near(p), n, atol=1e-12)


@pytest.mark.slow
def test_cad_truth_has_exact_normals():
    pytest.importorskip("distmap.converters.cad")
    from pathlib import Path

    step = Path(__file__).resolve().parents[2] / "samples" / "axom_revolved_sphere.step"
    t = truth_from_source(step)
    assert isinstance(t, DelegateTruth) and t.kind == "cad"
    p, n = t.sample_surface(300, np.random.default_rng(0))
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 5.0, rtol=1e-9)
    np.testing.assert_allclose(n, p / 5.0, atol=1e-9)
    np.testing.assert_allclose(t.normals_near(1.2 * p[:20]), n[:20], atol=1e-9)


def test_mesh_inside_equals_the_exact_winding_number_on_an_open_mesh():
    from distmap.converters._kernels import winding

    v, f = icosphere(level=3, radius=1.0)
    f = f[v[f].mean(1)[:, 2] < 0.5]  # a cap removed: w takes every value near the hole
    t = MeshTruth(v, f)
    rng = np.random.default_rng(11)
    x = rng.uniform(-1.3, 1.3, size=(3000, 3))
    w = np.abs(winding.exact_winding_numbers(x, np.ascontiguousarray(v[t.faces].reshape(-1, 9))))
    assert ((w > 0.3) & (w < 0.7)).sum() > 100
    np.testing.assert_array_equal(t.inside(x), w > 0.5)
