"""The re-distancing shortcuts (levelset/_redistance.py, redistance.cpp): voxels whose
distance follows from the inputs' own values take it, and only where those values are
distances. A field whose values are twice the distance (same zero set, same sign, a
consistent band) is no distance: its voxels must be solved, and the results stay exact."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters.implicit import Sphere, implicit_to_sdf
from distmap.levelset._redistance import redistance
from distmap.levelset.csg import csg
from test_levelset.test_csg import HI, LO, two_spheres_truth
from test_levelset.test_redistance import band_errors, sphere_sd

H = 0.02


def _steep(grid, factor=2.0):
    """``grid`` with values and background times ``factor``: the same zero set and signs,
    a band whose inactive voxels still hold +-background, but no distance."""
    return grid.replace(leaf_values=grid.leaf_values * factor, tile_values=grid.tile_values * factor,
                        background=grid.background * factor)


@pytest.fixture(scope="module")
def spheres():
    a = implicit_to_sdf(Sphere(1.0), voxel_size=H)
    b = implicit_to_sdf(Sphere(0.8, center=(0.9, 0.0, 0.0)), voxel_size=H, name="ball")
    return a, b


@pytest.mark.parametrize("op", ["union", "subtract"])
def test_csg_of_a_field_that_is_no_distance_is_solved(spheres, op):
    a, b = spheres
    out = csg(_steep(a), b, op, half_width=3.0)
    err, missing, extra = band_errors(out, lambda x: two_spheres_truth(x, op), lo=LO, hi=HI)
    assert err < 0.01
    assert missing == 0 and extra == 0


def test_csg_shortcut_values_are_the_inputs_distances(spheres):
    # Away from the seam the union's distance outside both spheres is min(Fa, Fb) exactly:
    # the values there are the inputs' own (float32), not a solve's.
    a, b = spheres
    out = csg(a, b, "union")
    ijk, v = out.active_ijk()
    x = out.transform.index_to_world(ijk)
    fa, fb = a.values_at_ijk(ijk), b.values_at_ijk(ijk)
    outside = (fa > 0) & (fb > 0) & (np.minimum(fa, fb) < a.background)
    assert outside.sum() > 50000
    assert np.abs(v[outside] - np.minimum(fa, fb)[outside]).max() < 1e-6 * H
    assert np.abs(v - two_spheres_truth(x, "union")).max() < 0.01 * H


@pytest.mark.parametrize("level_voxels", [0.0, 1.5, -1.5])
def test_redistance_assuming_distance_of_a_field_that_is_none(level_voxels):
    g = implicit_to_sdf(Sphere(1.0), voxel_size=H)
    level = 2.0 * level_voxels * H  # the steep field's level of the sphere of radius 1 + level_voxels h
    out = redistance(_steep(g), level=level, half_width=3.0, assume_distance=True)
    err, missing, extra = band_errors(out, lambda x: sphere_sd(x, 1.0 + level_voxels * H),
                                      lo=np.full(3, -1.3), hi=np.full(3, 1.3))
    assert err < 0.01
    assert missing == 0 and extra == 0


def _cut_below(grid, k0: int):
    """``grid`` with every voxel below index ``k0`` along z (and every tile reaching there)
    at +background, inactive: a band cut off by the end of the data, as a scan's at its
    first slice. The trilinear zero set closes between slices k0 - 1 and k0, nearer to the
    voxels above than their values say: no signed distance there."""
    org = grid.leaf_origins.astype(np.int64)
    k = org[:, None, None, None, 2] + np.arange(8)[None, None, None, :]
    below = np.broadcast_to(k < k0, grid.leaf_values.shape)
    keep_tiles = grid.tile_origins[:, 2].astype(np.int64) >= k0
    return grid.replace(
        leaf_values=np.where(below, grid.background, grid.leaf_values).astype(grid.dtype),
        leaf_active=grid.leaf_active & ~below,
        tile_origins=grid.tile_origins[keep_tiles], tile_levels=grid.tile_levels[keep_tiles],
        tile_values=grid.tile_values[keep_tiles], tile_active=grid.tile_active[keep_tiles])


def _same_band(a, b, tol):
    ia, va = a.active_ijk()
    ib, vb = b.active_ijk()
    oa, ob = np.lexsort(ia.T[::-1]), np.lexsort(ib.T[::-1])
    assert np.array_equal(ia[oa], ib[ob]), (len(ia), len(ib))
    assert np.abs(va[oa] - vb[ob]).max() < tol


@pytest.mark.parametrize("factor", [1, 2, 3], ids=["same", "x2", "x3"])
def test_a_band_cut_off_by_the_end_of_the_data_is_solved(factor):
    # Where a band ends at the data's edge (inside values next to the outside background)
    # the values are no distance to the zero set that closes there: the shortcut must not
    # take them, on the input's own voxels (an offset's redistance) nor on coarser ones
    # whose centres are input centres (levels of detail, integer resampling).
    from distmap.levelset.resample import scaled_transform

    h = 0.05
    g = _cut_below(implicit_to_sdf(Sphere(1.0), voxel_size=h), 2)
    t = scaled_transform(g.transform, factor * h)
    fast = redistance(g, transform=t, half_width=3.0, assume_distance=True)
    solved = redistance(g, transform=t, half_width=3.0, assume_distance=False)
    # (the shortcut's values are the input's: they differ from the solve's distance to the
    # trilinear zero set by its interpolation error, h / (8 r) = 0.006 voxel on this sphere;
    # taken next to the cut, they were off by 2.4 voxels)
    _same_band(fast, solved, 0.02 * h)


def test_coarse_voxels_on_fine_centres_take_the_fine_distances():
    # Level-of-detail voxels (every centre a fine centre) within the fine band take the
    # fine level's own values, checked voxel by voxel, not a solve: float32-equal there.
    from distmap.levelset.lod import lod

    g = implicit_to_sdf(Sphere(1.0), voxel_size=H)
    for k, lv in enumerate(lod(g, levels=3)[1:], start=1):
        ijk, v = lv.active_ijk()
        fine = g.values_at_ijk(ijk * 2**k)
        inner = np.abs(fine) < 2.0 * H
        assert inner.sum() > 1000
        assert np.mean(v[inner] == fine[inner]) > 0.9, lv.name
        r = np.linalg.norm(lv.transform.index_to_world(ijk), axis=1)
        assert np.abs(v - (r - 1.0)).max() < 0.01 * lv.voxel_size
