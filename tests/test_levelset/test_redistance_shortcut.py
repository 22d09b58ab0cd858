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
