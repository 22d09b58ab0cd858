"""The compiled passes of fog, segment and clip (``levelset/_cpp_ops/ops.cpp``) against
slow, obvious NumPy oracles on small seeded inputs: the NumPy each replaced, bit for bit
where the kernel promises it, and a dense ``scipy.ndimage.label`` for the pieces."""

import numpy as np
import pytest
from scipy import ndimage

from distmap.formats.grid import LEAF_OFFSETS, Grid
from distmap.formats.transform import Transform
from distmap.levelset import _ops_native
from distmap.levelset.clip import _RIM_ITERATIONS, box_sdf


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("clamp", [False, True], ids=["default-cutoff", "cutoff"])
def test_fog_leaves_is_numpys_leaf_pass_bit_for_bit(dtype, clamp):
    rng = np.random.default_rng(3)
    v = rng.normal(0.0, 0.3, (5, 512)).astype(dtype)
    v[1] = np.abs(v[1])  # a leaf with no density left
    v[2, :7] = [np.nan, 0.0, -0.0, np.inf, -np.inf, -1e-30, 1e-30]
    cut = dtype(-0.25)
    weight = dtype(1) / cut
    dens, act, keep = _ops_native.fog_leaves(v.reshape(-1), float(weight), clamp)
    with np.errstate(invalid="ignore"):
        want = v * weight
        np.copyto(want, dtype(0), where=v > 0)
        if clamp:
            np.minimum(want, dtype(1), out=want)
        want_act = want > 0
    assert dens.dtype == dtype
    assert np.array_equal(dens.view(np.uint8), want.reshape(-1).view(np.uint8))  # bits, NaN and -0 included
    assert np.array_equal(act, want_act.reshape(-1))
    assert np.array_equal(keep, want_act.any(1))
    assert keep.tolist() == [True, False, True, True, True]


def _random_grid(seed, *, tiles=True):
    """Random blobs over a few leaves, with interior tiles beside them (levels 1 and 2)."""
    rng = np.random.default_rng(seed)
    blocks = {tuple(b) for b in rng.integers(-2, 3, (18, 3))}
    if tiles:
        blocks = (blocks - {(3, 0, 0), (4, 0, 0)}) | {(2, 0, 0)}
    origins = np.array(sorted(blocks), np.int64) * 8
    # Smooth random field: a few random balls (negative inside) in the leaves' box.
    ijk = (origins[:, None, :] + LEAF_OFFSETS[None]).reshape(-1, 3)
    centres = rng.uniform(-16, 24, (6, 3))
    d = np.min(np.linalg.norm(ijk[:, None, :] - centres[None], axis=2) - rng.uniform(2, 7, 6), axis=1)
    values = np.clip(d * 0.1, -0.3, 0.3).astype(np.float32).reshape(-1, 8, 8, 8)
    to, tl, tv = np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    if tiles:
        # Two interior 8^3 tiles in a row off the leaves' +x side, joined to a leaf; an
        # interior 128^3 tile (level 2) apart from everything: a piece of a tile alone;
        # an exterior one.
        to = np.array([[24, 0, 0], [32, 0, 0], [128, 0, 0], [-256, 0, 0]])
        tl = np.array([1, 1, 2, 2])
        tv = np.array([-0.3, -0.3, -0.3, 0.3])
        values[np.all(origins == [16, 0, 0], axis=1)] = -0.3  # joins the tiles to a leaf
    return Grid(origins, values, np.abs(values) < 0.3, transform=Transform.uniform(0.1), background=0.3,
                tile_origins=to, tile_levels=tl, tile_values=tv, tile_active=np.zeros(len(tl), bool))


def _dense_oracle(grid):
    """Pieces by scipy.ndimage.label (6-connected) of the dense interior, numbered as the
    kernel promises (by first voxel in leaf order, tile-only pieces after, by tile)."""
    lo = np.minimum(grid.leaf_origins.min(0), grid.tile_origins.min(0) if grid.tile_count else 0) - 1
    hi = np.maximum(grid.leaf_origins.max(0) + 8, (grid.tile_origins + np.array([0, 8, 128, 4096])[
        grid.tile_levels][:, None]).max(0) if grid.tile_count else 0) + 1
    dense = grid.to_dense(lo, hi - lo) < 0
    lab, _ = ndimage.label(dense)
    leaf_ijk = (grid.leaf_origins[:, None, :].astype(np.int64) + LEAF_OFFSETS[None]).reshape(-1, 3)
    leaf_lab = lab[tuple((leaf_ijk - lo).T)]
    tile_lab = lab[tuple((grid.tile_origins.astype(np.int64) - lo).T)] if grid.tile_count else np.zeros(0, int)
    first = {}
    for x in np.concatenate([leaf_lab, np.where(grid.tile_values < 0, tile_lab, 0)]):
        if x and x not in first:
            first[x] = len(first)
    renum = np.vectorize(lambda x: first.get(x, -1), otypes=[np.int64])
    return renum(leaf_lab) if leaf_lab.size else leaf_lab, renum(tile_lab) if tile_lab.size else tile_lab, lab, lo


@pytest.mark.parametrize("seed", [0, 1, 2, 5])
@pytest.mark.parametrize("tiles", [False, True], ids=["leaves", "leaves-and-tiles"])
def test_interior_components_against_dense_labels(seed, tiles):
    g = _random_grid(seed, tiles=tiles)
    comp, tcomp, n, size, lo, hi, pairs = _ops_native.interior_components(
        g.search_tables()[0], g.leaf_origins, g.leaf_values.reshape(-1), g.tile_origins, g.tile_levels,
        g.tile_values)
    want, want_t, lab, box0 = _dense_oracle(g)
    assert n == len(set(want[want >= 0]) | set(want_t[want_t >= 0]))
    assert np.array_equal(comp, want)
    assert np.array_equal(tcomp, np.where(g.tile_values < 0, want_t, -1))
    spans = np.array([0, 8, 128, 4096])[g.tile_levels]
    leaf_ijk = (g.leaf_origins[:, None, :].astype(np.int64) + LEAF_OFFSETS[None]).reshape(-1, 3)
    for k in range(n):
        own = comp == k
        t = tcomp == k
        assert size[k] == own.sum() + (spans[t] ** 3).sum()
        pts = [leaf_ijk[own]] + [g.tile_origins[t], g.tile_origins[t] + spans[t, None] - 1]
        pts = np.concatenate(pts)
        assert np.array_equal(lo[k], pts.min(0)) and np.array_equal(hi[k], pts.max(0))
    leaf_of = np.repeat(np.arange(g.leaf_count), 512)
    assert np.array_equal(pairs, np.unique(leaf_of[comp >= 0] * n + comp[comp >= 0]))
    if tiles:
        assert (tcomp >= 0).sum() == 3  # the three interior tiles
        at = {tuple(o): k for k, o in enumerate(g.tile_origins.tolist())}
        joined = comp[np.repeat(np.all(g.leaf_origins == [16, 0, 0], axis=1), 512)][0]
        assert tcomp[at[24, 0, 0]] == tcomp[at[32, 0, 0]] == joined
        assert tcomp[at[128, 0, 0]] == n - 1  # the tile alone: the last piece


def _box_sdf_points(grid, origins, lo, hi):
    ijk = (origins[:, None, :] + LEAF_OFFSETS[None]).reshape(-1, 3)
    return box_sdf(grid.transform.index_to_world(ijk), lo, hi)


@pytest.mark.parametrize("rotated", [False, True], ids=["axis-aligned", "rotated"])
def test_box_sdf_leaves_is_box_sdf_at_every_voxel(rotated):
    if rotated:
        a = np.deg2rad(17.0)
        lin = 0.05 * np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        t = Transform.from_affine(np.block([[lin, np.array([[0.1], [-0.2], [0.3]])], [np.zeros((1, 3)), 1]]))
    else:
        t = Transform.uniform(0.05, origin=(0.1, -0.2, 0.3))
    g = Grid(np.zeros((1, 3)), np.zeros((1, 8, 8, 8), np.float32), transform=t, background=0.15)
    origins = np.array([[0, 0, 0], [-16, 8, 24], [64, -40, 8]], np.int64)
    lo, hi = np.array([-0.2, -0.5, 0.0]), np.array([1.0, 0.4, 0.6])
    got = _ops_native.box_sdf_leaves(origins, t.linear, t.translation, lo, hi)
    want = _box_sdf_points(g, origins, lo, hi)
    if rotated:
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    else:  # clip.py's axis-by-axis arithmetic: the same bits as box_sdf
        assert np.array_equal(got, want)


def _outside_box_cut_numpy(grid, ijk, phi, lo, hi):
    """The NumPy that box_cut_distance replaced (clip.py before it), less the box-edge
    crossings: the nearest candidate on the surface inside the box, on a face inside the
    surface, on the rim of a face beyond which the voxel lies; and where rims were searched."""
    h = grid.voxel_size
    x = grid.transform.index_to_world(ijk)
    best = np.full(len(x), np.inf)
    n = grid.normal(x)
    ca = x - phi[:, None] * n
    ok = np.all(np.isfinite(ca), axis=1)
    ok[ok] = box_sdf(ca[ok], lo, hi) <= 1e-9 * h
    best[ok] = phi[ok]
    cb = np.clip(x, lo, hi)
    ok = grid.sample_trilinear(cb) <= 0.0
    best = np.where(ok, np.minimum(best, np.linalg.norm(x - cb, axis=1)), best)
    todo = ~np.isfinite(best)
    for axis in range(3):
        other = [d for d in range(3) if d != axis]
        for plane, beyond in ((lo[axis], x[:, axis] < lo[axis]), (hi[axis], x[:, axis] > hi[axis])):
            sel = np.flatnonzero(todo & beyond)
            if not sel.size:
                continue
            xs = x[sel]
            p = xs.copy()
            p[:, axis] = plane
            p[:, other] = np.clip(p[:, other], lo[other], hi[other])
            live = np.arange(len(sel))
            for _ in range(_RIM_ITERATIONS):
                q, xq = p[live], xs[live]
                fp = grid.sample_trilinear(q)
                g = grid.gradient(q)
                g[:, axis] = 0.0
                g2 = np.einsum("mc,mc->m", g, g)
                good = g2 > 0
                g2 = np.where(good, g2, 1.0)
                onto = -(fp / g2)[:, None] * g
                t = np.zeros_like(g)
                t[:, other[0]], t[:, other[1]] = -g[:, other[1]], g[:, other[0]]
                t /= np.sqrt(g2)[:, None]
                along = (np.einsum("mc,mc->m", xq - q, t))[:, None] * t
                step = onto + along
                size = np.linalg.norm(step, axis=1)
                step *= np.minimum(1.0, 0.5 * h / np.maximum(size, 1e-300))[:, None]
                q = np.where(good[:, None], q + step, q)
                q[:, other] = np.clip(q[:, other], lo[other], hi[other])
                p[live] = q
                live = live[good & (size >= 1e-6 * h)]
                if not live.size:
                    break
            on = np.abs(grid.sample_trilinear(p)) < 1e-4 * h
            best[sel] = np.where(on, np.minimum(best[sel], np.linalg.norm(xs - p, axis=1)), best[sel])
    return best, todo


def test_box_cut_distance_is_the_numpy_candidates_bit_for_bit():
    from tests.conftest import dense_sphere_grid

    g = dense_sphere_grid(radius=0.5, voxel_size=0.05)
    lo, hi = np.array([-1.0, -1.0, -0.12]), np.array([1.0, 1.0, 0.17])
    ijk, phi = g.active_ijk()
    phi = phi.astype(np.float64)
    xyz = g.transform.index_to_world(ijk)
    out = (phi > 0) & (box_sdf(xyz, lo, hi) > 0)  # outside both: where the kernel is used
    ijk, phi = ijk[out].astype(np.int64), phi[out]
    t = g.transform
    best, rim = _ops_native.box_cut_distance(ijk, phi, *g.search_tables(), g.background, t.linear,
                                             t.translation, t.inverse_matrix, lo, hi, g.voxel_size,
                                             _RIM_ITERATIONS)
    want, want_rim = _outside_box_cut_numpy(g, ijk, phi, lo, hi)
    assert want_rim.sum() > 50 and np.isfinite(want[want_rim]).sum() > 50  # the rims were searched and found
    assert np.array_equal(rim, want_rim)
    assert np.array_equal(best, want)
