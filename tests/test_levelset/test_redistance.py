"""Exact re-distancing (levelset/_redistance.py) against analytic spheres and boxes."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters.implicit import Box, Sphere, implicit_to_sdf
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.formats.transform import Transform
from distmap.levelset._redistance import redistance


def sphere_sd(x, radius=1.0, center=(0.0, 0.0, 0.0)):
    return np.linalg.norm(x - np.asarray(center), axis=1) - radius


def box_sd(x, half, center=(0.0, 0.0, 0.0)):
    q = np.abs(x - np.asarray(center)) - np.asarray(half)
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)


def band_errors(out: Grid, truth, *, lo, hi, tol=0.01):
    """(max value error in output voxels, missing band voxels, extra band voxels).

    Every voxel of the output's index box over the world box [lo, hi] is checked: the
    active ones against ``truth``, the others for being outside the half-width."""
    ijk, v = out.active_ijk()
    x = out.transform.index_to_world(ijk)
    err = float(np.abs(v - truth(x)).max() / out.voxel_size)
    corners = np.array([[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)], float)
    idx = out.transform.world_to_index(corners)
    a, b = np.floor(idx.min(0)).astype(int) - 1, np.ceil(idx.max(0)).astype(int) + 1
    grid = np.stack(np.meshgrid(*[np.arange(a[d], b[d] + 1) for d in range(3)], indexing="ij"), -1).reshape(-1, 3)
    d = truth(out.transform.index_to_world(grid))
    act = out.is_active_ijk(grid)
    bw = out.background
    # Within the value tolerance of the half-width either answer is right.
    missing = int(np.count_nonzero((np.abs(d) < bw - tol * out.voxel_size) & ~act))
    extra = int(np.count_nonzero((np.abs(d) > bw + tol * out.voxel_size) & act))
    vals = out.values_at_ijk(grid[~act])
    wrong_sign = int(np.count_nonzero(np.sign(vals) != np.sign(d[~act])))
    return err, missing, extra + wrong_sign


@pytest.fixture(scope="module")
def sphere():
    # 50 voxels of radius: the trilinear zero set of the sampled distance lies within
    # h / (4 R) = 0.005 voxel of the sphere, so the analytic truth is fair at 0.01 voxel.
    return implicit_to_sdf(Sphere(1.0), voxel_size=0.02)


ROT = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])


@pytest.mark.parametrize(
    "transform",
    [
        None,
        Transform.uniform(0.02 / 1.3, origin=(0.003, -0.011, 0.007)),
        Transform.uniform(0.02 * 2.5, origin=(0.01, 0.02, -0.03)),
        Transform.from_affine(np.vstack([np.hstack([ROT * 0.021, [[0.005], [0.0], [-0.01]]]), [0, 0, 0, 1]])),
        Transform.from_affine(np.diag([0.02, 0.025, 0.03, 1.0])),
    ],
    ids=["same", "finer-shifted", "coarser", "rotated", "anisotropic"],
)
def test_sphere_on_any_transform(sphere, transform):
    out = redistance(sphere, transform=transform)
    assert out.transform == (transform or sphere.transform)
    assert out.half_width == pytest.approx(3.0)
    err, missing, extra = band_errors(out, sphere_sd, lo=np.full(3, -1.3), hi=np.full(3, 1.3))
    assert err < 0.01
    assert missing == 0 and extra == 0
    # Sparse: every leaf holds band voxels, and the interior is tiles, not leaves.
    assert out.leaf_active.reshape(out.leaf_count, -1).any(1).all()
    assert out.tile_count > 0
    assert out.values_at_ijk(np.round(out.transform.world_to_index([[0.0, 0.0, 0.0]])).astype(int))[0] < 0


@pytest.mark.parametrize("level_voxels", [-1.0, 0.5, 1.2])
def test_level_shift_is_the_offset_sphere(sphere, level_voxels):
    # Levels within sqrt(3) voxels of the band's edge read clamped corners; offset() widens first.
    level = level_voxels * sphere.voxel_size
    out = redistance(sphere, level=level)
    err, missing, extra = band_errors(out, lambda x: sphere_sd(x, 1.0 + level), lo=np.full(3, -1.3), hi=np.full(3, 1.3))
    assert err < 0.01
    assert missing == 0 and extra == 0


def test_wider_band_and_a_field_that_is_no_distance():
    # F = sd * (2 + x): the right sign and zero set, but no distance anywhere.
    h = 0.02
    n = 60
    x = (np.arange(2 * n + 1) - n) * h
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    d = np.sqrt(X**2 + Y**2 + Z**2) - 1.0
    d = np.where(np.abs(d) < 0.12, d, np.sign(d) * 0.12)
    f = Grid.from_dense((d * (2.0 + X)).astype(np.float32), voxel_size=h, origin=(-n * h,) * 3, ijk_min=(-n,) * 3,
                        half_width=18.0)
    out = redistance(f, half_width=5.0, name="surface2")
    assert out.name == "surface2" and out.half_width == pytest.approx(5.0)
    err, missing, extra = band_errors(out, sphere_sd, lo=np.full(3, -1.4), hi=np.full(3, 1.4))
    assert err < 0.01
    assert missing == 0 and extra == 0


def test_box_edges_and_corners_exact():
    # Faces on voxel-centre planes: the trilinear zero set is the box itself, creases and
    # corners included, so outside the distance is to edges and corners, inside to faces.
    h = 0.05
    half = (0.5, 0.35, 0.25)
    g = implicit_to_sdf(Box(size=tuple(2 * a for a in half)), voxel_size=h)
    rotated = Transform.from_affine(np.vstack([np.hstack([ROT * 0.031, [[0.004], [0.01], [-0.02]]]), [0, 0, 0, 1]]))
    for transform in (None, Transform.uniform(h / 1.5, origin=(0.004, 0.01, -0.02)), rotated):
        out = redistance(g, transform=transform)
        err, missing, extra = band_errors(out, lambda x: box_sd(x, half), lo=-np.array(half) - 0.25,
                                          hi=np.array(half) + 0.25)
        assert err < 0.01
        assert missing == 0 and extra == 0


def test_keeps_metadata_and_refuses_bad_input(sphere):
    g = sphere.replace(metadata={"asset": "ball"})
    assert redistance(g).metadata["asset"] == "ball"
    with pytest.raises(InvalidInputError, match="outside"):
        redistance(sphere, level=5.0)
    with pytest.raises(InvalidInputError, match="half_width"):
        redistance(sphere, half_width=0.5)
    with pytest.raises(InvalidInputError, match="must be a Grid"):
        redistance(np.zeros((4, 4, 4)))
    with pytest.raises(InvalidInputError, match="must be a Transform"):
        redistance(sphere, transform="0.1")
    flat = Grid.from_dense(np.full((8, 8, 8), 0.1, np.float32), voxel_size=0.1)
    with pytest.raises(InvalidInputError, match="no surface"):
        redistance(flat)


def test_two_valued_field_is_the_distance_to_its_mid_cell_planes():
    # Voxels at +-background only (a band cut to one voxel, as where inside values meet the
    # outside background at the end of a scan): the trilinear zero set is the plane halfway
    # between voxel centres, where the halving boxes of the cells' branch and bound have
    # corner values of exactly zero. Every voxel's distance is its distance to that plane.
    h = 0.5
    n = 12
    i = np.arange(-n, n)
    X, Y, Z = np.meshgrid(i, i, i, indexing="ij")
    # a staircase in x: the plane x = 2.5 for y < 0, x = -1.5 for y >= 0 (voxels, index space)
    wall = np.where(Y < 0, 2.5, -1.5)
    f = Grid.from_dense(np.where(X < wall, -1.5, 1.5).astype(np.float32), voxel_size=h, origin=(-n * h,) * 3,
                        ijk_min=(-n,) * 3, half_width=4.0)
    out = redistance(f, half_width=3.0)
    ijk, v = out.active_ijk()
    x, y = ijk[:, 0].astype(float), ijk[:, 1].astype(float)
    # (off the step's riser and the ends of the data, where the zero set closes the box)
    keep = (np.abs(y + 0.5) > 4) & (y >= 4 - n) & (y <= n - 5) & (np.abs(ijk[:, 2]) < n - 4) & (np.abs(x) < n - 5)
    w = np.where(y < 0, 2.5, -1.5)
    assert keep.sum() > 500
    np.testing.assert_allclose(v[keep], (x - w)[keep] * h, atol=1e-6 * h)
