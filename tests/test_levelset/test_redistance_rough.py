"""Re-distancing a rough surface (levelset/_redistance.py, redistance.cpp) against a
brute-force oracle: the CT head's skin (``scans/headsq_quarter`` at iso 500), mean-filtered,
where a closest point propagated from the neighbours' can end on a local minimum of the
distance while a nearer piece of the crumpled zero set lies elsewhere.

The oracle: the trilinear interpolant is linear along every line parallel to an axis, so
its roots on the lines ``(p/n, q/n)`` through every crossing cell are exact points of the
zero set, spaced 1/n of a voxel; the distance to the nearest of them is at least the true
distance and exceeds it by at most ``r**2 / (2 d)`` (``r`` the largest gap, about 0.09
voxel at n = 8: 0.004 voxel at a voxel from the surface). An exact re-distancing is never
farther than the oracle, and never nearer than the oracle less that gap.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from distmap.converters import scan
from distmap.formats.grid import Grid
from distmap.levelset._redistance import redistance

CT = "scans/headsq_quarter/quarter.nhdr"


def zero_set_points(field: Grid, n: int = 8) -> np.ndarray:
    """(P, 3) float64 index points of the trilinear zero set of ``field``: the roots on the
    axis-parallel lines at 1/n of a voxel through every cell whose corners change sign and
    touch a leaf (the cells the kernel sees)."""
    lo = field.leaf_origins.min(0).astype(int) - 1
    hi = field.leaf_origins.max(0).astype(int) + 9
    shape = hi - lo + 1
    ijk = np.stack(np.meshgrid(*[np.arange(lo[d], hi[d] + 1) for d in range(3)], indexing="ij"), -1).reshape(-1, 3)
    vals = field.values_at_ijk(ijk).astype(np.float64).reshape(shape)
    inleaf = np.zeros(tuple(shape), bool)
    for o in field.leaf_origins.astype(int) - lo:
        inleaf[o[0]:o[0] + 8, o[1]:o[1] + 8, o[2]:o[2] + 8] = True
    cshape = tuple(shape - 1)
    neg, pos, touch = np.zeros(cshape, bool), np.zeros(cshape, bool), np.zeros(cshape, bool)
    for q in range(8):
        a, b, c = q >> 2 & 1, q >> 1 & 1, q & 1
        sl = (slice(a, shape[0] - 1 + a), slice(b, shape[1] - 1 + b), slice(c, shape[2] - 1 + c))
        neg |= vals[sl] < 0
        pos |= ~(vals[sl] < 0)
        touch |= inleaf[sl]
    cells = np.argwhere(neg & pos & touch)
    corners = np.stack([vals[cells[:, 0] + (q >> 2 & 1), cells[:, 1] + (q >> 1 & 1), cells[:, 2] + (q & 1)]
                        for q in range(8)], 1).reshape(-1, 2, 2, 2)
    t = np.arange(n + 1) / n
    P, Q = (a.ravel() for a in np.meshgrid(t, t, indexing="ij"))
    pts = []
    for axis in range(3):
        w = np.moveaxis(corners, 1 + axis, 1)
        others = [a for a in range(3) if a != axis]

        def bilinear(f):
            return (f[:, 0, 0, None] * (1 - P) * (1 - Q) + f[:, 1, 0, None] * P * (1 - Q)
                    + f[:, 0, 1, None] * (1 - P) * Q + f[:, 1, 1, None] * P * Q)

        v0, v1 = bilinear(w[:, 0]), bilinear(w[:, 1])
        m, line = np.nonzero((v0 == 0) | ((v0 < 0) != (v1 < 0)))
        loc = np.zeros((m.size, 3))
        a0, a1 = v0[m, line], v1[m, line]
        loc[:, axis] = a0 / np.where(a0 == 0, 1.0, a0 - a1)
        loc[:, others[0]] = P[line]
        loc[:, others[1]] = Q[line]
        pts.append(cells[m] + lo + loc)
    return np.concatenate(pts)


@pytest.fixture(scope="module")
def rough(data_dir):
    # A 40-voxel cube of the skin, mean-filtered (a 3^3 box over the level set's values,
    # inactive voxels at +-background): the part of the head where, before the check of
    # grown voxels, most voxels ended on a nearer local minimum's far side.
    g = scan.convert_file(data_dir / CT, iso="500")["surface"]
    lo = np.array([40, 24, 8])
    ijk = np.stack(np.meshgrid(*[np.arange(lo[d] - 1, lo[d] + 41) for d in range(3)], indexing="ij"), -1)
    dense = g.values_at_ijk(ijk.reshape(-1, 3)).reshape(ijk.shape[:3]).astype(np.float64)
    mean = ndimage.uniform_filter(dense, size=3, mode="nearest")[1:-1, 1:-1, 1:-1]
    return Grid.from_dense(mean.astype(np.float32), voxel_size=g.voxel_size, origin=lo * g.voxel_size,
                           ijk_min=lo, background=g.background)


def test_rough_surface_values_are_the_nearest_points(rough):
    out = redistance(rough, half_width=3.0)
    assert out.transform == rough.transform
    tree = cKDTree(zero_set_points(rough, 8))
    ijk, v = out.active_ijk()
    oracle = tree.query(ijk.astype(np.float64))[0]  # index units: voxels
    ours = np.abs(v.astype(np.float64)) / out.voxel_size
    assert ijk.shape[0] > 15000
    # never farther than a point of the zero set by more than the check's 0.01 voxel (plus
    # the Newton solves' own local minima inside a cell, which it takes as they are; before
    # the check, 0.15 voxel here) ...
    assert (ours - oracle).max() < 0.02
    # ... nor nearer than the oracle's sampling gap allows (an upper bound: a point found)
    assert (oracle - ours).max() < 0.05
    # and complete: every voxel the oracle puts within the half-width is in the band
    inactive = np.stack(np.meshgrid(*[np.arange(38, 83), np.arange(22, 67), np.arange(6, 51)], indexing="ij"),
                        -1).reshape(-1, 3)
    inactive = inactive[~out.is_active_ijk(inactive)]
    assert tree.query(inactive.astype(np.float64))[0].min() > 3.0 - 0.01
