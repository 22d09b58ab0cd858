"""Normal estimators and their kernels against slow NumPy oracles and analytic fields."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import correlate, map_coordinates

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass
from distmap.formats.transform import Transform
from distmap.render import _kernels as K
from distmap.render.normals import Estimator, block_table, estimate_gradient, estimate_normals, grid_arrays

N = 20


@pytest.fixture(scope="module")
def field():
    """A random smooth-ish dense field stored as a grid whose every block is a leaf."""
    rng = np.random.default_rng(7)
    f = rng.normal(size=(N, N, N)).astype(np.float32)
    g = Grid.from_dense(f, transform=Transform.uniform(1.0), background=0.0,
                        active=np.ones(f.shape, bool), grid_class=GridClass.FOG_VOLUME, name="f")
    return f.astype(np.float64), g


def _points(rng, m, lo=3.5, hi=N - 4.5):
    return rng.uniform(lo, hi, size=(m, 3))


def _tri(f, p):
    return map_coordinates(f, p.T, order=1, mode="constant", cval=0.0)


def _oracle_cd(f, p, order):
    g = np.zeros_like(p)
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1.0
        if order == 2:
            g[:, a] = 0.5 * (_tri(f, p + e) - _tri(f, p - e))
        else:
            g[:, a] = (8 * (_tri(f, p + e) - _tri(f, p - e)) - (_tri(f, p + 2 * e) - _tri(f, p - 2 * e))) / 12
    return g


def _beta3(x):
    ax = np.abs(x)
    return np.where(ax < 1, 2 / 3 - ax**2 + ax**3 / 2, np.where(ax < 2, (2 - ax) ** 3 / 6, 0.0))


def _dbeta3(x):
    ax = np.abs(x)
    return np.where(ax < 1, -2 * x + 1.5 * x * ax, np.where(ax < 2, -0.5 * np.sign(x) * (2 - ax) ** 2, 0.0))


def _oracle_bspline(f, p):
    out = np.zeros_like(p)
    for m, (x, y, z) in enumerate(p):
        i0, j0, k0 = (int(np.floor(c)) for c in (x, y, z))
        for i in range(i0 - 1, i0 + 3):
            for j in range(j0 - 1, j0 + 3):
                for k in range(k0 - 1, k0 + 3):
                    v = f[i, j, k]
                    out[m, 0] += v * _dbeta3(x - i) * _beta3(y - j) * _beta3(z - k)
                    out[m, 1] += v * _beta3(x - i) * _dbeta3(y - j) * _beta3(z - k)
                    out[m, 2] += v * _beta3(x - i) * _beta3(y - j) * _dbeta3(z - k)
    return out


def _oracle_sobel(f, p):
    """Sobel gradients at voxel centres (scipy correlate), then trilinear interpolation."""
    s = np.array([1.0, 2.0, 1.0]) / 4
    d = np.array([-1.0, 0.0, 1.0]) / 2
    out = np.zeros_like(p)
    for a in range(3):
        k1 = [s, s, s]
        k1[a] = d
        kern = np.einsum("i,j,k->ijk", *k1)
        ga = correlate(f, kern, mode="constant")
        out[:, a] = _tri(ga, p)
    return out


def _oracle_gaussian(f, p, sigma):
    r = max(1, int(np.ceil(3 * sigma)))
    out = np.zeros_like(p)
    for m, x in enumerate(p):
        ws, ds = [], []
        c0 = np.floor(x).astype(int) - r + 1
        for a in range(3):
            nodes = c0[a] + np.arange(2 * r)
            u = nodes - x[a]
            w = np.exp(-0.5 * (u / sigma) ** 2)
            w /= w.sum()
            dd = w * (u - (w * u).sum())
            dd /= (dd * u).sum()
            ws.append(w)
            ds.append(dd)
        block = f[c0[0]:c0[0] + 2 * r, c0[1]:c0[1] + 2 * r, c0[2]:c0[2] + 2 * r]
        out[m, 0] = np.einsum("ijk,i,j,k->", block, ds[0], ws[1], ws[2])
        out[m, 1] = np.einsum("ijk,i,j,k->", block, ws[0], ds[1], ws[2])
        out[m, 2] = np.einsum("ijk,i,j,k->", block, ws[0], ws[1], ds[2])
    return out


def test_trilinear_kernel_matches_scipy(field):
    f, g = field
    rng = np.random.default_rng(1)
    p = rng.uniform(0, N - 1, size=(3000, 3))
    # Include exact voxel centres and block faces (the single-leaf fast path's edges).
    p[:200] = np.round(p[:200])
    p[200:400, 0] = 7.0 + rng.uniform(0, 1, 200)
    got = K.trilinear_points(np.ascontiguousarray(p), *grid_arrays(g))
    np.testing.assert_allclose(got, _tri(f, p), rtol=0, atol=1e-9)


def test_trilinear_kernel_matches_grid_with_tiles_and_background():
    # A level set with interior tiles and background: the kernel must agree with the
    # foundation's own trilinear lookup everywhere, leaves or not.
    n = 64
    ii = np.indices((n, n, n)).astype(np.float64)
    d = (np.sqrt(((ii - 31.3) ** 2).sum(0)) - 24.0).astype(np.float32) * 0.1
    g = Grid.from_dense(d, transform=Transform.uniform(0.1), background=0.3)
    assert g.tile_count > 0
    rng = np.random.default_rng(2)
    p = rng.uniform(-10, n + 10, size=(5000, 3))
    got = K.trilinear_points(p, *grid_arrays(g))
    np.testing.assert_allclose(got, g.sample_index(p), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "est, oracle",
    [
        ("cd2", lambda f, p: _oracle_cd(f, p, 2)),
        ("cd4", lambda f, p: _oracle_cd(f, p, 4)),
        ("bspline", _oracle_bspline),
        ("sobel", _oracle_sobel),
        ("gaussian", lambda f, p: _oracle_gaussian(f, p, 1.0)),
    ],
    ids=["cd2", "cd4", "bspline", "sobel", "gaussian"],
)
def test_gradient_kernels_match_oracles(field, est, oracle):
    f, g = field
    rng = np.random.default_rng(3)
    p = _points(rng, 150)
    got = estimate_gradient(g, p, estimator=est)
    np.testing.assert_allclose(got, oracle(f, p), rtol=0, atol=1e-9)


def test_gaussian_estimator_width_matches_oracle(field):
    f, g = field
    rng = np.random.default_rng(4)
    p = _points(rng, 40, lo=5.5, hi=N - 6.5)
    got = estimate_gradient(g, p, estimator="gaussian", sigma=1.6)
    np.testing.assert_allclose(got, _oracle_gaussian(f, p, 1.6), rtol=0, atol=1e-9)


@pytest.mark.parametrize("est", [e.value for e in Estimator], ids=[e.value for e in Estimator])
def test_linear_field_gives_exact_world_gradient_on_tilted_anisotropic_voxels(est):
    # f(x) = c . x in world space, sampled on tilted, anisotropic voxels: every
    # estimator reproduces linear functions, and the chain rule must map it back.
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q @ np.diag([0.5, 1.0, 2.0])
    m[:3, 3] = [0.3, -1.0, 2.0]
    t = Transform(m)
    c = np.array([0.7, -1.3, 0.4])
    ijk = np.indices((24, 24, 24)).reshape(3, -1).T.astype(np.float64)
    vals = (t.index_to_world(ijk) @ c).reshape(24, 24, 24)
    g = Grid.from_dense(vals, transform=t, background=0.0, active=np.ones(vals.shape, bool),
                        grid_class=GridClass.FOG_VOLUME)
    p = t.index_to_world(rng.uniform(6, 17, size=(50, 3)))
    got = estimate_gradient(g, p, estimator=est)
    np.testing.assert_allclose(got, np.broadcast_to(c, got.shape), rtol=0, atol=1e-9)


def test_normals_of_sphere_level_set_are_radial_and_outward():
    n = 40
    c = np.array([19.4, 20.2, 19.7])
    ii = np.indices((n, n, n)).astype(np.float64)
    d = (np.sqrt(((ii - c[:, None, None, None]) ** 2).sum(0)) - 12.0).astype(np.float32)
    g = Grid.from_dense(d, transform=Transform.uniform(1.0), background=3.0)
    rng = np.random.default_rng(6)
    u = rng.normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for est in ("cd2", "cd4", "bspline", "sobel", "gaussian"):
        nrm = estimate_normals(g, c + 12.0 * u, estimator=est)
        cosang = (nrm * u).sum(1)
        assert cosang.min() > np.cos(np.radians(0.5)), est
    # A density (high inside) has its outward normal against the gradient.
    dens = Grid.from_dense((d < 0).astype(np.float32), transform=Transform.uniform(1.0), background=0.0,
                           grid_class=GridClass.FOG_VOLUME)
    nrm = estimate_normals(dens, c + 12.0 * u, estimator="gaussian")
    assert np.mean((nrm * u).sum(1)) > 0.9


def test_normals_vanish_to_nan_outside_the_band():
    n = 24
    ii = np.indices((n, n, n)).astype(np.float64)
    d = (np.sqrt(((ii - 11.5) ** 2).sum(0)) - 6.0).astype(np.float32)
    g = Grid.from_dense(d, transform=Transform.uniform(1.0), background=2.0)
    far = np.array([[100.0, 100.0, 100.0]])
    assert np.all(np.isnan(estimate_normals(g, far)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(estimator="cd3"), "estimator must be one of cd2, cd4, bspline, sobel, gaussian"),
        (dict(sigma=0.0), "sigma must be in"),
        (dict(sigma="wide"), "sigma must be a positive number"),
    ],
    ids=["estimator", "sigma-zero", "sigma-type"],
)
def test_estimator_options_are_checked(field, kwargs, match):
    _, g = field
    with pytest.raises(InvalidInputError, match=match):
        estimate_gradient(g, [[5.0, 5.0, 5.0]], **kwargs)


def test_points_and_grid_are_checked(field):
    _, g = field
    with pytest.raises(InvalidInputError, match=r"xyz must be \(M, 3\) world points"):
        estimate_gradient(g, np.zeros((4, 2)))
    with pytest.raises(InvalidInputError, match="grid must be a Grid"):
        estimate_gradient("grid", [[0.0, 0.0, 0.0]])


def test_block_table_lookups_match_binary_search_with_tiles():
    # Level-1 tiles inside a sphere level set: table codes and searched lookups agree.
    n = 64
    ii = np.indices((n, n, n)).astype(np.float64)
    d = (np.sqrt(((ii - 31.3) ** 2).sum(0)) - 24.0).astype(np.float32) * 0.1
    g = Grid.from_dense(d, transform=Transform.uniform(0.1), background=0.3, ijk_min=(-13, 5, -40))
    table, lo = block_table(g)
    assert table.size and (table <= -2).any() and (table >= 0).any()
    rng = np.random.default_rng(8)
    p = rng.uniform(-20, n + 10, size=(20000, 3)) + np.array([-13, 5, -40])
    fast = K.trilinear_points(p, *grid_arrays(g, table=True))
    slow = K.trilinear_points(p, *grid_arrays(g))
    np.testing.assert_array_equal(fast, slow)
    np.testing.assert_allclose(fast, g.sample_index(p), rtol=0, atol=1e-12)
    gf = K.gradient_points(p[:2000], 1, 1.0, *grid_arrays(g, table=True))
    gs = K.gradient_points(p[:2000], 1, 1.0, *grid_arrays(g))
    np.testing.assert_array_equal(gf, gs)
