"""The compiled render kernels' own pieces, against obvious oracles."""

import numpy as np
import pytest
from scipy.ndimage import distance_transform_cdt

from distmap.render import _kernels as K


@pytest.mark.parametrize("shape, density", [((17, 9, 12), 0.02), ((5, 31, 7), 0.2), ((1, 1, 40), 0.05),
                                            ((24, 24, 24), 0.001)])
def test_chessboard_distance_equals_scipy(shape, density):
    rng = np.random.default_rng(sum(shape))
    occ = rng.random(shape) < density
    occ.flat[rng.integers(0, occ.size)] = True  # at least one occupied cell
    got = K.chessboard_distance(occ)
    assert got.dtype == np.int32 and got.shape == shape
    assert np.array_equal(got, distance_transform_cdt(~occ, metric="chessboard"))


def test_chessboard_distance_brute_force():
    occ = np.zeros((9, 7, 8), bool)
    occ[1, 2, 3] = occ[7, 6, 0] = True
    got = K.chessboard_distance(occ)
    pts = np.argwhere(occ)
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in occ.shape], indexing="ij"), -1)
    want = np.abs(idx[..., None, :] - pts).max(-1).min(-1)
    assert np.array_equal(got, want)
