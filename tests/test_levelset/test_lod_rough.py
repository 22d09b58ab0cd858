"""Levels of detail of a rough surface (the CT head's skin, ``scans/headsq_quarter`` at iso
500) against the brute-force oracle of ``test_redistance_rough.py``: the distance to the
roots of the finest level's trilinear interpolant on the axis-parallel lines at 1/8 of a
fine voxel through every crossing cell.

Issue 19 asks each level to be within 0.05 of its own voxel of the finest level's zero set.
A coarse level's band reaches 3 of its voxels, 12 fine voxels at level 2: there a closest
point propagated from the neighbours' can end on a local minimum of the distance to the
skin while a nearer piece lies elsewhere, so the whole band is checked, not only the
part within a few fine voxels of the surface (before, level 2 held values 0.13 of its
voxel too far).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_levelset.test_redistance_rough import CT, zero_set_points

from distmap.converters import scan
from distmap.levelset.lod import lod


@pytest.fixture(scope="module")
def skin(data_dir):
    return scan.convert_file(data_dir / CT, iso="500")["surface"]


def test_coarse_levels_of_a_rough_surface_are_within_their_tolerance(skin):
    levels = lod(skin, levels=3)
    tree = cKDTree(zero_set_points(skin, 8))
    h0 = skin.voxel_size
    for g in levels[1:]:
        f = g.voxel_size / h0
        hw = g.half_width
        ijk, v = g.active_ijk()
        u = skin.transform.world_to_index(g.transform.index_to_world(ijk.astype(np.float64)))
        # (in the level's voxels; searched no farther than the band, which keeps it quick)
        oracle = tree.query(u, distance_upper_bound=(hw + 0.1) * f)[0] / f
        ours = np.abs(v.astype(np.float64)) / g.voxel_size
        assert ijk.shape[0] > 15000 / 4 ** (f - 1), g.name
        # never farther than a point of the zero set by more than the check's tolerance
        # (0.01 of the level's voxel, taken twice) ...
        assert (ours - oracle).max() < 0.025, g.name
        # ... nor nearer than the oracle's sampling gap (a fine voxel's 0.05) allows
        assert (oracle - ours).max() < 0.05 / f, g.name
        # and complete: no voxel next to the band that the oracle puts within the
        # half-width (a voxel within it has a neighbour nearer the surface)
        nb = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if a or b or c])
        shell = np.unique((ijk[:, None, :] + nb[None]).reshape(-1, 3), axis=0)
        shell = shell[~g.is_active_ijk(shell)]
        us = skin.transform.world_to_index(g.transform.index_to_world(shell.astype(np.float64)))
        assert tree.query(us, distance_upper_bound=hw * f)[0].min() / f > hw - 0.01, g.name
