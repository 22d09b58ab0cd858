"""Grid model: construction, lookups and queries against dense NumPy oracles."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.grid import Grid, GridClass, GridSet, as_gridset
from distmap.formats.transform import Transform


def sphere_dense(n=40, h=0.1, r=1.2, center=(0.03, -0.02, 0.05)):
    lo = -n / 2 * h
    x = lo + np.arange(n) * h
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    c = np.asarray(center)
    d = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2) - r
    return d.astype(np.float32), Transform.uniform(h, origin=(lo, lo, lo)), c, r


@pytest.fixture(scope="module")
def sphere():
    d, t, c, r = sphere_dense()
    g = Grid.from_dense(d, transform=t, background=0.3)
    return g, d, t, c, r


def test_from_dense_values_match_at_every_voxel(sphere):
    g, d, t, _, _ = sphere
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in d.shape], indexing="ij"), -1).reshape(-1, 3)
    v = g.values_at_ijk(ijk).reshape(d.shape)
    band = np.abs(d) < 0.3
    np.testing.assert_array_equal(v[band], d[band])
    # Outside the band, the sign is kept: +background outside, -background inside.
    np.testing.assert_array_equal(v[~band], np.where(d[~band] < 0, -0.3, 0.3).astype(np.float32))
    assert g.active_voxels == int(band.sum())
    np.testing.assert_array_equal(g.is_active_ijk(ijk).reshape(d.shape), band)


def test_sparse_storage_is_proportional_to_band(sphere):
    g, d, _, _, _ = sphere
    assert g.leaf_count * 512 < d.size
    assert g.nbytes < d.nbytes
    # Far inside is covered by tiles, not leaves.
    assert g.tile_count > 0 and np.all(g.tile_values == -g.background)
    assert g.background == float(np.float32(0.3))


def test_trilinear_matches_scipy_oracle(sphere):
    g, d, t, _, _ = sphere
    rng = np.random.default_rng(1)
    # Points whose 8 neighbours are all in the band, so the dense oracle is exact.
    uvw = rng.uniform(2, d.shape[0] - 3, size=(4000, 3))
    dense = np.where(np.abs(d) < 0.3, d, np.where(d < 0, -0.3, 0.3)).astype(np.float64)
    want = map_coordinates(dense, uvw.T, order=1)
    xyz = t.index_to_world(uvw)
    np.testing.assert_allclose(g.sample_trilinear(xyz), want, atol=1e-6)
    np.testing.assert_allclose(g.sample_index(uvw), want, atol=1e-6)


def test_nearest_rounds_to_voxel_centres(sphere):
    g, d, t, _, _ = sphere
    rng = np.random.default_rng(2)
    ijk = rng.integers(0, d.shape[0], size=(500, 3))
    jitter = rng.uniform(-0.49, 0.49, size=ijk.shape)
    got = g.sample_nearest(t.index_to_world(ijk + jitter))
    np.testing.assert_array_equal(got, g.values_at_ijk(ijk))


def test_gradient_and_normal_of_sphere(sphere):
    g, _, _, c, r = sphere
    rng = np.random.default_rng(3)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    p = c + r * u
    n = g.normal(p)
    err = np.degrees(np.arccos(np.clip((n * u).sum(1), -1, 1)))
    # CD2 of trilinear samples on an exact field: well under a degree at R = 12 voxels.
    assert err.max() < 0.5
    gn = np.linalg.norm(g.gradient(p), axis=1)
    np.testing.assert_allclose(gn, 1.0, atol=0.01)
    assert np.all(g.is_inside(c + 0.5 * r * u)) and not np.any(g.is_inside(c + 1.5 * r * u))


def test_gradient_chain_rule_on_anisotropic_tilted_transform():
    # phi(x) = a . x + b sampled on a rotated, anisotropic lattice: the trilinear
    # interpolant is exact, so the world gradient must be exactly a.
    theta = 0.3
    rot = np.array([[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]])
    m = np.eye(4)
    m[:3, :3] = rot @ np.diag([0.5, 0.8, 2.0])
    m[:3, 3] = [1.0, -2.0, 0.5]
    t = Transform(m)
    a = np.array([0.2, -0.5, 0.3])
    ijk = np.stack(np.meshgrid(*[np.arange(16)] * 3, indexing="ij"), -1).astype(float)
    phi = (t.index_to_world(ijk) @ a + 0.1).astype(np.float64)
    g = Grid.from_dense(phi, transform=t, background=1e9, grid_class="fog_volume")
    pts = t.index_to_world(np.random.default_rng(4).uniform(2, 13, size=(200, 3)))
    np.testing.assert_allclose(g.gradient(pts), np.broadcast_to(a, (200, 3)), atol=1e-9)


def test_tiles_answer_lookups_and_count_as_active():
    t = Transform.uniform(1.0)
    g = Grid(
        np.zeros((1, 3)), np.full((1, 8, 8, 8), 0.5, np.float32), transform=t, background=3.0,
        tile_origins=[[8, 0, 0], [128, 0, 0], [4096, 0, 0]], tile_levels=[1, 2, 3],
        tile_values=[-3.0, -2.0, 7.0], tile_active=[False, True, False],
    )
    got = g.values_at_ijk([[1, 1, 1], [9, 3, 3], [200, 100, 5], [5000, 17, 17], [-1, 0, 0]])
    np.testing.assert_array_equal(got, [0.5, -3.0, -2.0, 7.0, 3.0])
    assert g.active_voxels == 512 + 128**3
    np.testing.assert_array_equal(g.is_active_ijk([[0, 0, 0], [9, 0, 0], [130, 1, 1]]), [True, False, True])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(leaf_origins=[[1, 0, 0]]), "multiples of 8"),
        (dict(leaf_origins=[[0, 0, 0], [0, 0, 0]], n=2), "unique"),
        (dict(tile_origins=[[0, 0, 0]], tile_levels=[1]), "overlaps"),
        (dict(tile_origins=[[8, 0, 0]], tile_levels=[2]), "aligned"),
        (dict(grid_class="smoke"), "grid_class must be one of"),
        (dict(background=float("nan")), "background must be finite"),
    ],
    ids=["unaligned", "duplicate", "tile-overlap", "tile-unaligned", "bad-class", "nan-background"],
)
def test_constructor_rejects_bad_input(kwargs, match):
    n = kwargs.pop("n", 1)
    args = dict(leaf_origins=np.zeros((n, 3)), transform=Transform.uniform(1.0), background=1.0)
    args.update(kwargs)
    origins = args.pop("leaf_origins")
    with pytest.raises(InvalidInputError, match=match):
        Grid(origins, np.zeros((len(origins), 8, 8, 8), np.float32), **args)


def test_transform_rejects_bad_voxel_size():
    for bad in (0.0, -1.0, float("nan"), float("inf"), "x"):
        with pytest.raises(InvalidInputError, match="voxel_size"):
            Transform.uniform(bad)


def test_dense_export_limit_and_round_trip(sphere):
    g, d, _, _, _ = sphere
    back = g.to_dense((0, 0, 0), d.shape)
    band = np.abs(d) < 0.3
    np.testing.assert_array_equal(back[band], d[band])
    with pytest.raises(ResourceLimitError, match="MiB"):
        g.to_dense((0, 0, 0), (4000, 4000, 4000))


def test_bbox_and_summary(sphere):
    g, d, t, c, r = sphere
    lo, hi = g.bbox_world
    # Active voxels lie within r + background of the centre.
    assert np.all(lo >= c - r - 0.3 - 1e-9) and np.all(hi <= c + r + 0.3 + 1e-9)
    s = g.summary()
    assert s["class"] == "level_set" and s["active_voxels"] == g.active_voxels
    assert s["background"] == pytest.approx(0.3) and s["half_width"] == pytest.approx(3.0)


def test_gridset_names_and_surface(sphere):
    g = sphere[0]
    fog = g.replace(name="density", grid_class=GridClass.FOG_VOLUME, background=0.0)
    gs = GridSet([fog, g])
    assert gs.surface is g and list(gs) == ["density", "surface"]
    with pytest.raises(InvalidInputError, match="unique"):
        GridSet([g, g])
    assert as_gridset(g)["surface"] is g
    with pytest.raises(KeyError, match="no grid named"):
        gs["nope"]
