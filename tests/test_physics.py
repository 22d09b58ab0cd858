"""Haptics and contact queries against an analytic sphere."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import dense_sphere_grid

from distmap.errors import InvalidInputError
from distmap.physics import contact, query


@pytest.fixture(scope="module")
def sphere():
    return dense_sphere_grid(radius=1.0, voxel_size=0.05, half_width=4.0, center=(0.2, -0.1, 0.0))


def test_query_distance_normal_depth(sphere):
    c = np.array([0.2, -0.1, 0.0])
    rng = np.random.default_rng(0)
    u = rng.normal(size=(1000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.uniform(0.9, 1.1, size=(1000, 1))
    q = query(sphere, c + r * u)
    np.testing.assert_allclose(q.distance, r[:, 0] - 1.0, atol=2e-3)
    np.testing.assert_allclose(q.penetration_depth, np.maximum(0, 1.0 - r[:, 0]), atol=2e-3)
    ang = np.degrees(np.arccos(np.clip((q.normal * u).sum(1), -1, 1)))
    assert ang.max() < 0.5
    assert not q.saturated.any()
    deep = query(sphere, c)  # 1.0 deep, band is 0.2: only a bound
    assert deep.saturated.all() and deep.penetration_depth[0] == pytest.approx(0.2, rel=1e-6)


def test_contact_forces_of_overlapping_sphere(sphere):
    # Points of a small sphere of radius 0.3 centred 1.2 from the big sphere's centre
    # along +x: its points nearer than 1.0 penetrate, pushed out along the normal.
    c = np.array([0.2, -0.1, 0.0])
    rng = np.random.default_rng(1)
    u = rng.normal(size=(5000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = c + np.array([1.2, 0, 0]) + 0.3 * u  # depth <= 0.1, inside the 0.2 band
    k = 50.0
    hit = contact(pts, sphere, stiffness=k)
    dist = np.linalg.norm(pts - c, axis=1)
    want = np.flatnonzero(dist < 1.0)
    # Trilinear distance agrees with the exact one to well under a voxel; only points
    # within that tolerance of the surface may differ.
    assert set(hit.indices) ^ set(want) <= set(np.flatnonzero(np.abs(dist - 1.0) < 2e-3))
    np.testing.assert_allclose(hit.depth, 1.0 - dist[hit.indices], atol=2e-3)
    radial = (pts[hit.indices] - c) / dist[hit.indices, None]
    np.testing.assert_allclose(hit.force, k * hit.depth[:, None] * radial, atol=k * 2e-3)
    total = hit.total_force
    assert total[0] > 0 and abs(total[1]) < 0.05 * total[0] and abs(total[2]) < 0.05 * total[0]
    # Forces along radii through the big sphere's centre have no torque about it.
    assert np.linalg.norm(hit.torque(c)) < 1e-2 * np.linalg.norm(total)


def test_pose_moves_the_object(sphere):
    pose = np.eye(4)
    pose[:3, 3] = [5.0, 0.0, 0.0]
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose[:3, :3] = rot
    # World point = pose applied to a local point 0.95 along local +x from the centre.
    local = np.array([0.2 + 0.95, -0.1, 0.0])
    world = rot @ local + pose[:3, 3]
    q = query(sphere, world, pose=pose)
    assert q.distance[0] == pytest.approx(-0.05, abs=2e-3)
    np.testing.assert_allclose(q.normal[0], rot @ np.array([1.0, 0, 0]), atol=1e-3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(points=np.zeros((3, 2))), "points must be"),
        (dict(points=np.full((1, 3), np.nan)), "finite"),
        (dict(stiffness=-1.0), "stiffness"),
        (dict(pose=np.diag([2.0, 1, 1, 1])), "rigid"),
    ],
    ids=["shape", "nan", "stiffness", "non-rigid-pose"],
)
def test_contact_rejects_bad_input(sphere, kwargs, match):
    args = dict(points=np.zeros((1, 3)), stiffness=1.0)
    args.update(kwargs)
    with pytest.raises(InvalidInputError, match=match):
        contact(args.pop("points"), sphere, **args)
