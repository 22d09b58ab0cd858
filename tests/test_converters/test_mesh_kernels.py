"""Mesh kernels against slow, obvious NumPy oracles on small seeded inputs."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters._kernels import bvh as kb
from distmap.converters._kernels import components as kc
from distmap.converters._kernels import pseudonormal as kp
from distmap.converters._kernels import triangle_distance as kt
from distmap.converters._kernels import winding as kw
from distmap.converters._mesh_io import decode_tristrips
from distmap.converters._topology import Topology
from distmap.formats import _grid_kernels as gk
from mesh_shapes import box, icosphere


# -- oracles ------------------------------------------------------------------------------
def seg_d2(p, a, b):
    """Squared distance from points (M, 3) to segment ab (3,), by clamped projection."""
    e = b - a
    ee = e @ e
    t = np.zeros(len(p)) if ee == 0 else np.clip((p - a) @ e / ee, 0.0, 1.0)
    q = a + t[:, None] * e
    return ((p - q) ** 2).sum(1)


def tri_d2(p, a, b, c):
    """Squared point-triangle distance: the plane projection if it falls inside, else the edges."""
    n = np.cross(b - a, c - a)
    nn = n @ n
    edges = np.minimum(np.minimum(seg_d2(p, a, b), seg_d2(p, b, c)), seg_d2(p, c, a))
    if nn <= 1e-24 * ((b - a) @ (b - a)) * ((c - a) @ (c - a)) or nn == 0:
        return edges
    s = (p - a) @ n / nn
    q = p - s[:, None] * n  # projection onto the plane
    # Barycentric signs of the projection: inside when all three sub-areas agree with n.
    inside = np.ones(len(p), bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.cross(v - u, q - u) @ n >= 0
    return np.where(inside, s * s * nn, edges)


def all_pairs_d2(points, tris):
    """(M, F) squared distances, every point to every triangle."""
    return np.stack([tri_d2(points, t[0], t[1], t[2]) for t in tris.reshape(-1, 3, 3)], 1)


def solid_angle_girard(q, tris):
    """Signed solid angles by the spherical excess (Girard / L'Huilier), not Van Oosterom."""
    out = np.zeros((len(q), len(tris)))
    for j, t in enumerate(tris.reshape(-1, 3, 3)):
        u = t[None] - q[:, None, :]
        u /= np.linalg.norm(u, axis=2, keepdims=True)
        a = np.arccos(np.clip((u[:, 1] * u[:, 2]).sum(1), -1, 1))
        b = np.arccos(np.clip((u[:, 2] * u[:, 0]).sum(1), -1, 1))
        c = np.arccos(np.clip((u[:, 0] * u[:, 1]).sum(1), -1, 1))
        s = 0.5 * (a + b + c)
        x = np.tan(s / 2) * np.tan((s - a) / 2) * np.tan((s - b) / 2) * np.tan((s - c) / 2)
        e = 4 * np.arctan(np.sqrt(np.clip(x, 0, None)))
        sign = np.sign(np.einsum("ij,ij->i", u[:, 0], np.cross(u[:, 1], u[:, 2])))
        out[:, j] = sign * e
    return out


def _cross(a, b):
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def _inside(x, t, n):
    """Is x (..., 3), on the plane of t (..., 3, 3) with normal n, inside t?"""
    ok = np.ones(x.shape[:-1], bool)
    for k in range(3):
        e = t[..., (k + 1) % 3, :] - t[..., k, :]
        ok &= (_cross(e, x - t[..., k, :]) * n).sum(-1) >= 0
    return ok


def ray_hits_oracle(o, d, tris):
    """Crossings of the ray o + s d (s > 0) with the triangles, by plane hit + inside test."""
    t = tris.reshape(-1, 3, 3)
    n = _cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    den = n @ d
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((t[:, 0] - o) * n).sum(1) / den
    x = o + s[:, None] * d
    return int(((den != 0) & (s > 0) & _inside(x, t, n)).sum())


def segments_cross_oracle(p, q, t, tol=0.0):
    """(A, B) bool: does segment p[a] q[a] pass through triangle t[b]'s plane inside it?

    With ``tol`` (voxels): ends within ``tol`` of the plane count as on it, a segment in
    the plane counts when the boxes overlap, and the inside test is widened by ``tol``.
    """
    n = _cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    nl = np.linalg.norm(n, axis=1)
    u = n / np.where(nl > 0, nl, 1.0)[:, None]
    sp = ((p[:, None] - t[None, :, 0]) * u[None]).sum(-1)
    sq = ((q[:, None] - t[None, :, 0]) * u[None]).sum(-1)
    apart = ((sp > tol) & (sq > tol)) | ((sp < -tol) & (sq < -tol))
    flat = (np.abs(sp) <= tol) & (np.abs(sq) <= tol)
    den = np.where(flat | (sp == sq), 1.0, sp - sq)
    w = np.clip(sp / den, 0.0, 1.0)
    x = p[:, None] + w[..., None] * (q - p)[:, None]
    tt = np.broadcast_to(t[None], x.shape[:2] + (3, 3))
    inside = np.ones(x.shape[:2], bool)
    for k in range(3):
        e = tt[..., (k + 1) % 3, :] - tt[..., k, :]
        c = (_cross(e, x - tt[..., k, :]) * u[None]).sum(-1)
        inside &= c >= -tol * np.linalg.norm(e, axis=-1)
    lo, hi = t.min(1), t.max(1)
    box = np.all((np.maximum(p, q)[:, None] >= lo[None] - tol) & (np.minimum(p, q)[:, None] <= hi[None] + tol), -1)
    return (nl[None] > 0) & ~apart & np.where(flat, box, inside)


def random_tris(rng, f, degenerate=True):
    t = rng.normal(size=(f, 3, 3))
    if degenerate:
        t[0, 1] = t[0, 0]  # two coincident corners
        t[1, 2] = 0.3 * t[1, 0] + 0.7 * t[1, 1]  # collinear
        t[2, :] = t[2, 0]  # a point
        t[3, 1] = t[3, 0] + 1e-9 * rng.normal(size=3)  # needle
    return t




# -- closest point ------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2], ids=lambda s: f"seed{s}")
def test_closest_point_triangle_matches_oracle_including_degenerate(seed):
    rng = np.random.default_rng(seed)
    tris = random_tris(rng, 12)
    pts = rng.normal(scale=1.5, size=(300, 3))
    # Points right on the planes and edges too.
    pts[:20] = tris[4, 0] + rng.uniform(0, 1, (20, 1)) * (tris[4, 1] - tris[4, 0])
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    want = all_pairs_d2(pts, t9)
    for j in range(len(tris)):
        d2, region, vw = kt.closest_points(pts, np.repeat(t9[j:j + 1], len(pts), 0))
        np.testing.assert_allclose(d2, want[:, j], rtol=1e-9, atol=1e-12)
        # The reported closest point is at the reported distance and on the triangle.
        a, b, c = tris[j]
        q = a + vw[:, :1] * (b - a) + vw[:, 1:] * (c - a)
        np.testing.assert_allclose(((pts - q) ** 2).sum(1), d2, rtol=1e-7, atol=1e-12)
        assert np.all(vw >= -1e-12) and np.all(vw.sum(1) <= 1 + 1e-12)
        assert set(np.unique(region)) <= set(range(7))


def test_tetrahedron_distances_are_libigl_values():
    # libigl's signed_distance test: the unit tetrahedron, and the distance from its
    # centroid to each face, sqrt(1/12) for a regular tetrahedron of edge 1 (scaled).
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / np.sqrt(8)
    t9 = np.ascontiguousarray(v[[[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]].reshape(-1, 9))
    centroid = np.zeros((4, 3))
    d2, _, _ = kt.closest_points(centroid, t9)
    np.testing.assert_allclose(np.sqrt(d2), np.sqrt(1 / 24), rtol=1e-14)  # inradius, edge 1
    # Edge-1 regular tetrahedron: inradius = sqrt(1/24); edge sqrt(2): sqrt(1/12).
    d2, _, _ = kt.closest_points(centroid, np.ascontiguousarray(t9 * np.sqrt(2)))
    np.testing.assert_allclose(np.sqrt(d2), np.sqrt(1 / 12), rtol=1e-14)
    # A vertex region and an edge region, with their regions reported.
    p = np.array([[2.0, 2.0, 2.0], [0.0, 0.0, 1.0]]) / np.sqrt(8)
    d2, region, _ = kt.closest_points(p, np.ascontiguousarray(t9[[0, 0]]))
    np.testing.assert_allclose(d2[0], ((p[0] - v[0]) ** 2).sum())
    assert region[0] == kt.REGION_VERTEX_A


# -- band ---------------------------------------------------------------------------------
def _band_inputs(tris9, width):
    t3 = tris9.reshape(-1, 3, 3)
    lo = np.ascontiguousarray(t3.min(1))
    hi = np.ascontiguousarray(t3.max(1))
    blo = np.ceil(lo - width).astype(np.int64) >> 3
    bhi = np.floor(hi + width).astype(np.int64) >> 3
    counts = kt.count_block_pairs(blo, bhi, tris9, width)
    off = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=off[1:])
    keys, ptris = kt.block_pairs(blo, bhi, off, gk.KEY_BIAS, gk.KEY_BITS, tris9, width)
    order = np.argsort(keys, kind="stable")
    keys, ptris = keys[order], ptris[order]
    first = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    ukeys = keys[first]
    starts = np.append(first, len(keys)).astype(np.int64)
    m = gk.KEY_MASK
    b = np.stack([((ukeys >> 42) & m) - gk.KEY_BIAS, ((ukeys >> 21) & m) - gk.KEY_BIAS, (ukeys & m) - gk.KEY_BIAS], 1)
    origins = np.ascontiguousarray(b * 8, np.int64)
    planes = kt.triangle_planes(tris9)
    return ukeys, origins, starts, ptris, lo, hi, planes


def _voxels(origins):
    off = np.arange(512)
    return (origins[:, None, :] + np.stack([off >> 6, (off >> 3) & 7, off & 7], 1)[None]).reshape(-1, 3)


@pytest.mark.parametrize("width", [1.0, 2.5], ids=["w1", "w2.5"])
@pytest.mark.parametrize("seed", [3, 4], ids=lambda s: f"seed{s}")
def test_band_distance_is_brute_force_minimum(seed, width):
    rng = np.random.default_rng(seed)
    tris = random_tris(rng, 30) * 4.0 + 10.0
    tris[5] = tris[6]  # an exact duplicate: ties go to the lower index
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, width)
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, width)
    pts = _voxels(origins).astype(float)
    d2 = all_pairs_d2(pts, t9)
    best = d2.min(1)
    within = best < width * width
    got = dist.reshape(-1)
    np.testing.assert_allclose(got[within], np.sqrt(best[within]), rtol=1e-12, atol=1e-12)
    assert np.all(np.isinf(got[~within]))
    idx = nearest.reshape(-1)
    assert np.all(idx[~within] == -1)
    # The reported triangle attains the minimum (and is the lowest index doing so, up to rounding).
    np.testing.assert_allclose(d2[np.flatnonzero(within), idx[within]], best[within], rtol=1e-12, atol=1e-12)
    assert not np.any(idx == 6)  # always beaten by its duplicate 5


def test_large_triangles_reach_only_blocks_along_their_plane():
    """Blocks of a large triangle's box beyond its band are dropped, and no band voxel is lost."""
    rng = np.random.default_rng(9)
    tris = rng.uniform(0, 60, size=(6, 3, 3))  # triangles tens of voxels across
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    width = 2.0
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, width)
    blo = np.ceil(lo - width).astype(np.int64) >> 3
    bhi = np.floor(hi + width).astype(np.int64) >> 3
    assert len(ptris) < 0.5 * np.prod(bhi - blo + 1, axis=1).sum()
    dist, _ = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, width)
    # Oracle: every voxel of the boxes, brute force.
    g = np.stack(np.meshgrid(*[np.arange(blo.min() * 8, (bhi.max() + 1) * 8)] * 3, indexing="ij"), -1)
    pts = g.reshape(-1, 3).astype(float)
    best = np.sqrt(all_pairs_d2(pts, t9).min(1))
    inside = best < width
    have = dict(zip(map(tuple, _voxels(origins).tolist()), dist.reshape(-1).tolist()))
    got = np.array([have.get(tuple(p), np.inf) for p in pts[inside].astype(int).tolist()])
    np.testing.assert_allclose(got, best[inside], rtol=1e-12, atol=1e-12)


def test_nearest_triangles_bvh_is_brute_force():
    rng = np.random.default_rng(5)
    tris = random_tris(rng, 60)
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    tree = kb.build_bvh(np.ascontiguousarray(tris.min(1)), np.ascontiguousarray(tris.max(1)), 4)
    pts = rng.normal(scale=2, size=(400, 3))
    d2, idx = kb.nearest_triangles(pts, t9, *tree, np.inf)
    want = all_pairs_d2(pts, t9)
    np.testing.assert_allclose(d2, want.min(1), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(want[np.arange(len(pts)), idx], want.min(1), rtol=1e-12, atol=1e-14)
    # With an upper bound, farther points report nothing.
    d2b, idxb = kb.nearest_triangles(pts, t9, *tree, 0.5)
    far = want.min(1) >= 0.25
    assert np.all(idxb[far] == -1) and np.all(idxb[~far] >= 0)


def test_renearest_band_is_nearest_triangles_at_the_redone_voxels():
    # Band voxels nearest to a "cap" (index >= first) take their nearest of the faces,
    # in place, as nearest_triangles at their centres would give, bit for bit; the others
    # keep their values.
    rng = np.random.default_rng(15)
    tris = rng.uniform(0, 16, size=(40, 3, 3))
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    tree = kb.build_bvh(np.ascontiguousarray(tris.min(1)), np.ascontiguousarray(tris.max(1)), 4)
    # The last two blocks lie beyond the width of every triangle's box: culled whole.
    origins = np.array([[0, 0, 0], [8, 0, 0], [0, 8, 8], [16, 16, 8], [-8, 0, 0], [-16, 0, 0], [24, 24, 24]],
                       np.int64)
    first = 40
    nearest = rng.integers(-1, 50, size=(len(origins), 512)).astype(np.int32)
    dist = rng.uniform(0, 3, size=nearest.shape)
    dist[nearest < 0] = np.inf
    before_d, before_n = dist.copy(), nearest.copy()
    upper = 2.5
    redone = kb.renearest_band(dist, nearest, origins, first, t9, *tree, upper)
    sel = before_n >= first
    assert redone == sel.sum() > 0
    np.testing.assert_array_equal(dist[~sel], before_d[~sel])
    np.testing.assert_array_equal(nearest[~sel], before_n[~sel])
    off = np.arange(512)
    pts = (origins[:, None, :] + np.stack([off >> 6, (off >> 3) & 7, off & 7], 1)[None]).reshape(-1, 3)
    pts = pts[sel.reshape(-1)].astype(np.float64)
    d2, t = kb.nearest_triangles(pts, t9, *tree, upper)
    np.testing.assert_array_equal(nearest[sel], t)
    np.testing.assert_array_equal(dist[sel], np.where(t >= 0, np.sqrt(d2), np.inf))
    # And against brute force: the lowest index among the nearest, nothing at or beyond upper.
    want = all_pairs_d2(pts, t9)
    best = want.min(1)
    found = best < upper * upper
    assert 0 < found.sum() < len(found)
    np.testing.assert_allclose(dist[sel][found], np.sqrt(best[found]), rtol=1e-12)
    assert np.all(np.isinf(dist[sel][~found])) and np.all(nearest[sel][~found] == -1)
    assert np.all(want[np.flatnonzero(found), nearest[sel][found]] <= best[found] * (1 + 1e-12))


def test_bvh_covers_every_triangle_once():
    rng = np.random.default_rng(6)
    tris = random_tris(rng, 500, degenerate=False)
    tris[100:150] = tris[100]  # many identical centroids: one leaf, not an endless split
    node_lo, node_hi, child, start, count, order = kb.build_bvh(
        np.ascontiguousarray(tris.min(1)), np.ascontiguousarray(tris.max(1)), 8)
    assert sorted(order.tolist()) == list(range(500))
    leaves = child < 0
    assert count[leaves].sum() == 500
    for n in np.flatnonzero(leaves):
        t = tris[order[start[n]:start[n] + count[n]]]
        assert np.all(t.min((0, 1)) >= node_lo[n]) and np.all(t.max((0, 1)) <= node_hi[n])


# -- winding numbers ----------------------------------------------------------------------
def test_exact_winding_matches_spherical_excess_oracle():
    rng = np.random.default_rng(7)
    tris = random_tris(rng, 25, degenerate=False)
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    q = rng.normal(scale=2, size=(200, 3))
    want = solid_angle_girard(q, t9).sum(1) / (4 * np.pi)
    np.testing.assert_allclose(kw.exact_winding_numbers(q, t9), want, atol=1e-9)


@pytest.mark.parametrize("beta", [2.0, 4.0], ids=["beta2", "beta4"])
def test_fast_winding_approximates_exact(beta):
    v, f = icosphere(3)
    rng = np.random.default_rng(8)
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    t3 = v[f]
    tree = kb.build_bvh(np.ascontiguousarray(t3.min(1)), np.ascontiguousarray(t3.max(1)), 8)
    _, _, ch, st, ct, od = tree
    mom = kw.winding_moments(t9, *tree)
    q = rng.uniform(-2, 2, size=(3000, 3))
    exact = kw.exact_winding_numbers(q, t9)
    fast = kw.fast_winding_numbers(q, t9, ch, st, ct, od, *mom, beta)
    tol = 0.1 if beta == 2.0 else 0.01  # Barill et al. report ~1e-2 at beta 2
    assert np.abs(fast - exact).max() < tol
    r = np.linalg.norm(q, axis=1)
    # A closed sphere: 1 inside, 0 outside (away from the polygonal surface).
    assert np.all(np.abs(fast[r < 0.9] - 1) < tol) and np.all(np.abs(fast[r > 1.1]) < tol)
    # Far from the mesh every node is expanded: the moments alone must be right.
    far = rng.normal(size=(50, 3)) * 30
    np.testing.assert_allclose(kw.fast_winding_numbers(far, t9, ch, st, ct, od, *mom, beta),
                               kw.exact_winding_numbers(far, t9), atol=1e-5)


def test_ray_parity_votes_match_oracle():
    v, f = icosphere(1)
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    t3 = v[f]
    tree = kb.build_bvh(np.ascontiguousarray(t3.min(1)), np.ascontiguousarray(t3.max(1)), 4)
    rng = np.random.default_rng(9)
    q = rng.uniform(-1.3, 1.3, size=(150, 3))
    dirs = rng.normal(size=(3, 3))
    votes = kb.ray_parity_votes(q, dirs, t9, *tree)
    want = np.array([sum(ray_hits_oracle(p, d, t9) & 1 for d in dirs) for p in q])
    assert 0 < (want == 3).sum() < len(q)  # points inside and outside
    np.testing.assert_array_equal(votes, want)


# -- self-intersections -------------------------------------------------------------------
def test_self_intersections_found_only_where_faces_cross():
    v1, f1 = icosphere(1)
    v2, f2 = icosphere(1, center=(1.5, 0, 0))
    v3, f3 = icosphere(1, center=(5.0, 0, 0))
    v = np.concatenate([v1, v2, v3])
    f = np.concatenate([f1, f2 + len(v1), f3 + len(v1) + len(v2)])
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    t3 = v[f]
    tree = kb.build_bvh(np.ascontiguousarray(t3.min(1)), np.ascontiguousarray(t3.max(1)), 8)
    flags = kb.self_intersecting(t9, Topology(v, f).ids, *tree)
    n = len(f1)
    assert flags[:2 * n].sum() > 0  # the two overlapping spheres
    assert not flags[2 * n:].any()  # the separate one
    # Oracle: faces of different spheres share no vertex; a pair crosses when an edge
    # of one meets the other (plane crossing inside both).
    a, b = t3[:n], t3[n:2 * n]
    hit = np.zeros((n, n), bool)
    for k in range(3):
        hit |= segments_cross_oracle(a[:, k], a[:, (k + 1) % 3], b)
        hit |= segments_cross_oracle(b[:, k], b[:, (k + 1) % 3], a).T
    want = np.concatenate([hit.any(1), hit.any(0), np.zeros(n, bool)])
    np.testing.assert_array_equal(flags, want)
    # any_self_intersection: each pair once, stopping at the first; True with the two
    # overlapping spheres in the set, False for any one sphere, alone or with the far one.
    ids = Topology(v, f).ids
    assert kb.any_self_intersection(t9, ids, *tree)
    for keep in (slice(0, n), slice(n, 2 * n), np.r_[0:n, 2 * n:3 * n]):
        sub = np.ascontiguousarray(t9[keep])
        s3 = sub.reshape(-1, 3, 3)
        st = kb.build_bvh(np.ascontiguousarray(s3.min(1)), np.ascontiguousarray(s3.max(1)), 8)
        assert not kb.any_self_intersection(sub, np.ascontiguousarray(ids[keep]), *st)
    # One crossing pair among many clean faces is found whichever index is larger.
    for order in (slice(None), slice(None, None, -1)):
        pair = np.concatenate([t9[:2 * n][flags[:2 * n]][:1], t9[n:2 * n], t9[:n][::-1]])
        pids = np.concatenate([ids[:2 * n][flags[:2 * n]][:1], ids[n:2 * n], ids[:n][::-1]])
        pair, pids = np.ascontiguousarray(pair[order]), np.ascontiguousarray(pids[order])
        p3 = pair.reshape(-1, 3, 3)
        pt = kb.build_bvh(np.ascontiguousarray(p3.min(1)), np.ascontiguousarray(p3.max(1)), 8)
        assert kb.any_self_intersection(pair, pids, *pt) == kb.self_intersecting(pair, pids, *pt).any()


# -- regions ------------------------------------------------------------------------------
def _open_oracle(origins, dist, t9):
    """Open-edge bits by brute force: ball sum, else no triangle touches the segment."""
    pts = _voxels(origins).astype(float)
    out = np.zeros(len(pts), np.uint8)
    dflat = dist.reshape(-1)
    for i, p in enumerate(pts):
        for axis in range(3):
            q = p.copy()
            q[axis] += 1
            j = None
            if (int(p[axis]) & 7) < 7:
                j = i + (64, 8, 1)[axis]
            if j is not None and dflat[i] + dflat[j] > 1 + kc.SAFE_MARGIN:
                out[i] |= 1 << axis
                continue
            if j is None and not np.isfinite(dflat[i]):
                out[i] |= 1 << axis
                continue
            touched = bool(segments_cross_oracle(p[None], q[None], t9.reshape(-1, 3, 3), tol=kc.SEGMENT_TOL).any())
            if not touched:
                out[i] |= 1 << axis
    return out.reshape(-1, 512)


def test_open_edges_match_brute_force():
    v, f = icosphere(1, radius=4.3, center=(8.2, 8.4, 8.1))
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    t3 = v[f]
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, 1.5)
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, 1.5)
    tree = kb.build_bvh(lo, hi, 4)
    signs = kp.pseudonormal_signs(origins, nearest, t9, *Topology(v, f).pseudonormals())
    want = _open_oracle(origins, dist, t9)
    for trust in (False, True):  # exact pseudonormals on a closed sphere: the same answer
        got = kc.open_edges(origins, ukeys, dist, nearest, signs, trust, t9, *tree, gk.KEY_BIAS, gk.KEY_BITS)
        np.testing.assert_array_equal(got, want)


def test_open_edges_match_brute_force_on_dense_triangles():
    """Blocks with more triangles than the per-block candidate list holds walk the hierarchy
    per segment, and give the brute-force answer as the list does (the test above)."""
    v, f = icosphere(3, radius=4.3, center=(8.2, 8.4, 8.1))
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, 1.5)
    assert np.diff(starts).min() > 4 * 48  # every block: hundreds of triangles
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, 1.5)
    tree = kb.build_bvh(lo, hi, 4)
    got = kc.open_edges(origins, ukeys, dist, nearest, np.zeros(dist.shape, np.int8), False, t9, *tree,
                        gk.KEY_BIAS, gk.KEY_BITS)
    np.testing.assert_array_equal(got, _open_oracle(origins, dist, t9))


def _empty_block_grid(origins, margin):
    """Block grid of empty-region labels around band blocks, as the converter builds it
    (``margin`` blocks below the band, one above), by scipy's labelling."""
    from scipy import ndimage

    b = origins >> 3
    glo = b.min(0) - margin
    band = np.zeros(tuple(b.max(0) + 1 - glo + 1), bool)
    band[tuple((b - glo).T)] = True
    lab, n_empty = ndimage.label(~band)
    return (lab - 1).astype(np.int32), glo, n_empty


def test_regions_split_inside_from_outside_and_keep_thin_walls():
    # A sphere (inside and outside regions) and a closed slab 0.3 voxels thick.
    v1, f1 = icosphere(2, radius=6.0, center=(12.3, 12.1, 12.2))
    v2, f2 = box((10.0, 10.0, 0.3), center=(30.2, 12.1, 12.35))
    v = np.concatenate([v1, v2])
    f = np.concatenate([f1, f2 + len(v1)])
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, 3.0)
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, 3.0)
    tree = kb.build_bvh(lo, hi, 8)
    signs = np.zeros(dist.shape, np.int8)
    opened = kc.open_edges(origins, ukeys, dist, nearest, signs, False, t9, *tree, gk.KEY_BIAS, gk.KEY_BITS)
    grid, glo, n_empty = _empty_block_grid(origins, margin=1)
    labels, k = kc.band_components(origins, ukeys, dist, opened, grid, glo, n_empty, gk.KEY_BIAS, gk.KEY_BITS)
    pts = _voxels(origins).astype(float)
    w = kw.exact_winding_numbers(pts, t9)
    inside = np.abs(w) > 0.5
    vl = labels[:len(pts)]
    # Every region is on one side: no label holds both an inside and an outside voxel.
    d = dist.reshape(-1)
    sure = ~np.isclose(d, 0.0)
    for lab_id in np.unique(vl):
        sel = (vl == lab_id) & sure
        assert inside[sel].all() or not inside[sel].any()
    # Both faces of the slab are outside and distinct from the sphere's inside.
    assert len(np.unique(vl[inside])) >= 1 and k >= 2


def _components_oracle(origins, opened, grid, glo, n_empty):
    """Region labels by scipy's connected components over the explicit node graph."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nv = len(origins) * 512
    index = {tuple(o >> 3): i for i, o in enumerate(origins)}
    edges = []
    for b, o in enumerate(origins):
        for off in range(512):
            c = (off >> 6, (off >> 3) & 7, off & 7)
            for axis, stride in enumerate((64, 8, 1)):
                if c[axis] < 7:
                    if opened[b, off] >> axis & 1:
                        edges.append((b * 512 + off, b * 512 + off + stride))
                    continue
            for axis, stride in enumerate((64, 8, 1)):
                for sgn in (1, -1):
                    if c[axis] != (7 if sgn > 0 else 0):
                        continue
                    nb = list(o >> 3)
                    nb[axis] += sgn
                    other = c[axis] - 7 * sgn
                    o2 = off + (other - c[axis]) * stride
                    if tuple(nb) in index:
                        if sgn > 0 and opened[b, off] >> axis & 1:
                            edges.append((b * 512 + off, index[tuple(nb)] * 512 + o2))
                        continue
                    g = np.array(nb) - glo
                    if (g < 0).any() or (g >= grid.shape).any():
                        continue
                    if sgn > 0 and not opened[b, off] >> axis & 1:
                        continue
                    edges.append((b * 512 + off, nv + int(grid[tuple(g)])))
    e = np.array(edges, np.int64).reshape(-1, 2)
    total = nv + n_empty
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(total, total))
    k, lab = connected_components(adj, directed=False)
    # Number by first node, as band_components does.
    _, first = np.unique(lab, return_index=True)
    rank = np.empty(k, np.int64)
    rank[np.argsort(first)] = np.arange(k)
    return rank[lab], k


@pytest.mark.parametrize("clip", [False, True])
def test_regions_equal_connected_components_of_the_node_graph(clip):
    # Two shells and a thin slab, so that regions, empty regions and face joins all occur;
    # clipped, the block grid loses its margin on one side (joins beyond it are unknown).
    v1, f1 = icosphere(2, radius=6.0, center=(12.3, 12.1, 12.2))
    v2, f2 = box((10.0, 10.0, 0.3), center=(30.2, 12.1, 12.35))
    v3, f3 = icosphere(1, radius=2.5, center=(12.3, 12.1, 12.2))
    v = np.concatenate([v1, v2, v3])
    f = np.concatenate([f1, f2 + len(v1), f3 + len(v1) + len(v2)])
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, 3.0)
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, 3.0)
    tree = kb.build_bvh(lo, hi, 8)
    opened = kc.open_edges(origins, ukeys, dist, nearest, np.zeros(dist.shape, np.int8), False, t9, *tree,
                           gk.KEY_BIAS, gk.KEY_BITS)
    grid, glo, n_empty = _empty_block_grid(origins, margin=0 if clip else 1)
    labels, k = kc.band_components(origins, ukeys, dist, opened, grid, glo, n_empty, gk.KEY_BIAS, gk.KEY_BITS)
    want, k_want = _components_oracle(origins, opened, grid, glo, n_empty)
    assert k == k_want and k >= 3
    np.testing.assert_array_equal(labels, want)


def test_component_samples_in_parts_equal_one_serial_pass():
    rng = np.random.default_rng(5)
    nb, n_empty, k = 64, 7, 5
    labels = rng.integers(0, k, size=nb * 512 + n_empty).astype(np.int32)
    labels[-n_empty:] = rng.integers(0, k, size=n_empty)
    dist = rng.choice([0.3, 1.5, 2.5, np.inf], size=(nb, 512))  # many equal distances and classes
    one, size1 = kc.component_samples(labels, k, dist, 16, 1)
    for parts in (2, 3):
        got, size = kc.component_samples(labels, k, dist, 16, parts)
        np.testing.assert_array_equal(got, one)
        np.testing.assert_array_equal(size, size1)


def test_component_samples_prefer_far_nodes_and_cover_each_region():
    labels = np.array([0, 0, 1, 1, 1, 0, 2, 2], np.int32)
    dist = np.array([[0.1, 2.5, 0.2, np.inf, 0.3, 1.5, 0.4, 0.5] + [np.inf] * 504])
    labels = np.concatenate([labels, np.full(504, 2, np.int32), np.array([1], np.int32)])
    samples, size = kc.component_samples(labels, 3, dist, 2)
    assert size.tolist() == [3, 3, 2 + 504]
    # Region 0: the farthest (2.5) voxel is both a prior sample and the 'far' slot.
    assert samples[0, 2] == 1 and 1 in samples[0, :2]
    # Region 1 holds the empty-region node 512: it comes first.
    assert samples[1, 0] == 512


def test_open_edges_are_the_oriented_boundary():
    v, f = box((2.0, 2.0, 2.0))
    topo = Topology(v, f[2:])  # one face (two triangles) removed: a square hole
    seg, net = topo.open_edges
    assert len(seg) == 4 and np.all(net == 1)
    # The hole's edges form one loop, each running the way its (remaining) face runs it.
    starts = {tuple(a) for a in seg[:, 0]}
    ends = {tuple(b) for b in seg[:, 1]}
    assert starts == ends
    flipped = Topology(v, np.concatenate([f[:1], f[1:2, ::-1]]))  # two faces running a diagonal alike
    seg2, net2 = flipped.open_edges
    assert 2 in net2.tolist()


def _winding_gradient_norm(pts, t9, eps=1e-3):
    """|grad w| at (..., 3) points by central differences of the exact winding number."""
    fd = np.zeros(pts.shape[:-1])
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        hi = kw.exact_winding_numbers((pts + d).reshape(-1, 3), t9)
        lo = kw.exact_winding_numbers((pts - d).reshape(-1, 3), t9)
        fd += ((hi - lo) / (2 * eps)).reshape(fd.shape) ** 2
    return np.sqrt(fd)


def test_gradient_bound_exceeds_the_true_winding_gradient():
    v, f = icosphere(3, radius=20.0, center=(30.3, 30.1, 30.2))
    keep = v[f].mean(1)[:, 2] < 30.2 + 14.0  # a cap removed: the hole's rim is the open loop
    f = f[keep]
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    seg, net = Topology(v, f).open_edges
    rng = np.random.default_rng(12)
    origins = (rng.uniform(0, 56, size=(40, 3)) // 8 * 8).astype(np.int64)
    s6 = np.ascontiguousarray(seg.reshape(-1, 6))
    g = kw.block_gradient_bounds(origins, s6, net.astype(float), np.inf)  # block centre only
    g_oct = kw.block_gradient_bounds(origins, s6, net.astype(float), 0.0)  # octants refine
    assert np.all(g_oct <= g)
    pts = origins[:, None, :] + rng.uniform(0, 7, size=(40, 6, 3))
    fd = _winding_gradient_norm(pts, t9)
    finite = np.isfinite(g)
    assert finite.sum() > 10
    # Points on the surface would jump; the sphere's band is excluded by staying off it.
    r = np.linalg.norm(pts - [30.3, 30.1, 30.2], axis=2)
    off = np.abs(r - 20.0) > 1.0
    for bound in (g, g_oct):
        ok = np.isfinite(bound)
        assert np.all(fd[ok][off[ok]] <= bound[ok, None].repeat(6, 1)[off[ok]] * 1.0001)
    # Per octant: each point against its own octant's bound.
    g8 = kw.cell_gradient_bounds(origins, s6, net.astype(float), 4)
    local = np.floor(pts - origins[:, None, :]).astype(int)
    q = (local[..., 0] >> 2) * 4 + (local[..., 1] >> 2) * 2 + (local[..., 2] >> 2)
    mine = np.take_along_axis(g8, q, axis=1)
    ok = np.isfinite(mine) & off
    assert ok.sum() > 100
    assert np.all(fd[ok] <= mine[ok] * 1.0001)
    assert np.all(g8.max(axis=1)[np.isfinite(g)] >= g_oct[np.isfinite(g)] * 0.9999)
    # A closed mesh has no open edges: the winding number is locally constant.
    vc, fc = icosphere(2)
    assert len(Topology(vc, fc).open_edges[0]) == 0


@pytest.mark.parametrize("cell", [4, 2])
def test_cell_gradient_bounds_exceed_the_true_winding_gradient_at_voxel_centres(cell):
    v, f = icosphere(3, radius=20.0, center=(30.3, 30.1, 30.2))
    f = f[v[f].mean(1)[:, 2] < 30.2 + 14.0]  # a cap removed: the hole's rim is the open loop
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    seg, net = Topology(v, f).open_edges
    s6 = np.ascontiguousarray(seg.reshape(-1, 6))
    rng = np.random.default_rng(21)
    # Blocks near the rim (z about 44), where cells matter.
    origins = (rng.uniform([16, 16, 36], [44, 44, 48], size=(40, 3)) // 8 * 8).astype(np.int64)
    g = kw.cell_gradient_bounds(origins, s6, net.astype(float), cell)
    m = 8 // cell
    assert g.shape == (40, m ** 3)
    local = rng.integers(0, 8, size=(40, 30, 3))
    pts = (origins[:, None, :] + local).astype(float)
    fd = _winding_gradient_norm(pts, t9)
    q = ((local[..., 0] // cell) * m + local[..., 1] // cell) * m + local[..., 2] // cell
    mine = np.take_along_axis(g, q, axis=1)
    r = np.linalg.norm(pts - [30.3, 30.1, 30.2], axis=2)
    ok = np.isfinite(mine) & (np.abs(r - 20.0) > 1.0)  # off the surface, where w is smooth
    assert ok.sum() > 200
    assert np.all(fd[ok] <= mine[ok] * 1.0001)
    # Smaller cells are never looser than the block's octants that hold them.
    if cell == 2:
        g8 = kw.cell_gradient_bounds(origins, s6, net.astype(float), 4)
        parent = np.array([((i // 2) * 2 + (j // 2)) * 2 + (k // 2) for i in range(4) for j in range(4) for k in range(4)])
        fin = np.isfinite(g8[:, parent])
        assert np.all(g[fin] <= g8[:, parent][fin] * 1.0001)


@pytest.mark.parametrize("sub", [8, 4])
def test_local_seeds_give_nearest_seed_by_in_block_steps(sub):
    rng = np.random.default_rng(13)
    opened = rng.integers(0, 8, size=(2, 512)).astype(np.uint8)
    labels = np.concatenate([rng.integers(0, 3, size=1024).astype(np.int32), np.zeros(0, np.int32)])
    dist = rng.uniform(0.1, 3.0, size=(2, 512))
    selected = np.array([True, False, True])
    seeds, owner, steps = kc.local_seeds(np.array([0, 1]), labels, selected, opened, dist, True, sub)
    for i in range(2):
        sel = selected[labels[i * 512:(i + 1) * 512]]
        # Oracle: breadth-first search on the in-block graph of selected voxels.
        adj = {o: [] for o in range(512)}
        for o in range(512):
            c = (o >> 6, (o >> 3) & 7, o & 7)
            for axis, step in enumerate((64, 8, 1)):
                if c[axis] % sub != sub - 1 and (opened[i, o] >> axis) & 1 and sel[o] and sel[o + step]:
                    adj[o].append(o + step)
                    adj[o + step].append(o)
        src = [s for s in seeds[i] if s >= 0]
        best = {s: 0 for s in src}
        frontier = list(src)
        while frontier:
            nxt = []
            for u in frontier:
                for w in adj[u]:
                    if w not in best:
                        best[w] = best[u] + 1
                        nxt.append(w)
            frontier = nxt
        for o in range(512):
            if not sel[o]:
                assert owner[i, o] == -1
            else:
                assert steps[i, o] == best[o]
                assert seeds[i, owner[i, o]] >= 0
        # Every in-block part has a seed at its farthest voxel.
        assert all(sel[s] for s in src)


# -- pseudonormals and strips -------------------------------------------------------------
def test_pseudonormal_signs_match_winding_on_a_closed_mesh():
    v, f = icosphere(2, radius=5.0, center=(10.2, 10.3, 10.1))
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, 3.0)
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, 3.0)
    fn, en, cn = Topology(v, f).pseudonormals()
    s = kp.pseudonormal_signs(origins, nearest, t9, fn, en, cn).reshape(-1)
    pts = _voxels(origins).astype(float)
    have = nearest.reshape(-1) >= 0
    w = kw.exact_winding_numbers(pts[have], t9)
    np.testing.assert_array_equal(s[have] < 0, w > 0.5)


def pseudonormals_oracle(v, f, ids, edge_of, n_edges):
    """Face, edge and angle-weighted vertex normals by NumPy scatter-adds (arccos angles)."""
    p = v[f]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    ln = np.linalg.norm(n, axis=1)
    fn = np.zeros_like(n)
    fn[ln > 0] = n[ln > 0] / ln[ln > 0, None]
    es = np.zeros((n_edges, 3))
    for e in range(3):
        ok = edge_of[:, e] >= 0
        np.add.at(es, edge_of[ok, e], fn[ok])
    vs = np.zeros((ids.max() + 1, 3))
    for c in range(3):
        a = p[:, (c + 1) % 3] - p[:, c]
        b = p[:, (c + 2) % 3] - p[:, c]
        with np.errstate(invalid="ignore"):
            cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        ang = np.where(np.isfinite(cos), np.arccos(np.clip(cos, -1, 1)), 0.0)
        np.add.at(vs, ids[:, c], fn * ang[:, None])
    en = np.where((edge_of >= 0)[..., None], es[np.maximum(edge_of, 0)], 0.0)
    return fn, en, vs[ids]


def test_feature_normals_match_oracle_with_defects():
    v, f = icosphere(1)
    v = v + np.random.default_rng(11).normal(scale=0.05, size=v.shape)
    f = np.concatenate([f, [[0, 1, 1]], f[:1], [[f[0, 0], f[0, 1], 5]]])  # degenerate, duplicate, fin
    topo = Topology(v, f)
    edge_of, counts, _ = topo.edges
    got = kp.feature_normals(v, f, topo.ids, edge_of, len(counts), len(topo.weld[1]))
    want = pseudonormals_oracle(v, f, topo.ids, edge_of, len(counts))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-12)
    assert counts.max() >= 3  # the fin makes a non-manifold edge


def test_decode_tristrips_keeps_orientation_and_drops_stitches():
    strips = np.array([0, 1, 2, 3, 4, -1, 5, 6, 7, 7, 8, -1, 9, 10])
    t = decode_tristrips(strips)
    assert t.tolist() == [[0, 1, 2], [2, 1, 3], [2, 3, 4], [5, 6, 7]]


def _topology_oracle(v, f):
    """Sorting-based topology in plain Python: weld classes, edge multisets, pieces, duplicates."""
    key = [tuple(p) for p in (np.asarray(v, np.float64) + 0.0).tolist()]
    wid = {}
    ids = np.array([[wid.setdefault(key[c], len(wid)) for c in face] for face in f.tolist()])
    edges = {}
    dup_seen, dups = set(), 0
    for t, (a, b, c) in enumerate(ids.tolist()):
        p = np.asarray(v, np.float64)[f[t]]
        if len({a, b, c}) < 3 or not np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0])) > 0:
            continue
        s = tuple(sorted((a, b, c)))
        dups += s in dup_seen
        dup_seen.add(s)
        for u, w in ((a, b), (b, c), (c, a)):
            e = edges.setdefault((min(u, w), max(u, w)), [0, 0])
            e[0 if u < w else 1] += 1
    parent = list(range(len(wid)))

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for a, b, c in ids.tolist():
        for u in (b, c):
            ra, ru = find(a), find(u)
            parent[max(ra, ru)] = min(ra, ru)
    pieces = len({find(i) for i in set(ids.ravel().tolist())})
    return ids, edges, pieces, dups


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_topology_kernels_match_a_python_oracle(seed):
    rng = np.random.default_rng(seed)
    # A welded grid surface with repeated corner positions, -0.0, duplicated,
    # flipped, degenerate and non-manifold faces, and two separate pieces.
    g = np.array([(x, y, 0.0) for x in range(5) for y in range(5)])
    g[0, 0] = -0.0
    quads = [(x * 5 + y, x * 5 + y + 1, (x + 1) * 5 + y) for x in range(4) for y in range(4)]
    quads += [(x * 5 + y + 1, (x + 1) * 5 + y + 1, (x + 1) * 5 + y) for x in range(4) for y in range(4)]
    f = np.array(quads)
    extra = np.array([f[3], f[5][::-1], [0, 0, 1], [0, 1, 2], f[7]])  # duplicate, flipped, degenerates
    far = np.array([[10.0, 0, 0], [11, 0, 0], [10, 1, 0]])
    v = np.concatenate([g, g[rng.permutation(len(g))], far])  # every position twice
    f = np.concatenate([f, extra, f[:4] + 25, [[50, 51, 52]]])
    f = f[rng.permutation(len(f))]
    topo = Topology(v, f)
    ids, edges, pieces, dups = _topology_oracle(v, f)
    # Weld: the same partition of corners (ids may be numbered differently).
    pairs = set(zip(ids.ravel().tolist(), topo.ids.ravel().tolist()))
    assert len(pairs) == len(set(ids.ravel().tolist())) == len(set(topo.ids.ravel().tolist()))
    edge_of, counts, same_dir = topo.edges
    d = topo.diagnostics()
    assert sorted(counts.tolist()) == sorted(a + b for a, b in edges.values())
    assert int(same_dir.sum()) == sum(max(a - 1, 0) + max(b - 1, 0) for a, b in edges.values())
    assert d.boundary_edges == sum(a + b == 1 for a, b in edges.values())
    assert d.nonmanifold_edges == sum(a + b > 2 for a, b in edges.values()) > 0
    assert d.duplicate_faces == dups > 0
    assert d.pieces == pieces == 2
    seg, net = topo.open_edges
    assert sorted(net.tolist()) == sorted(abs(a - b) for a, b in edges.values() if a != b)
    # Every face's edge index names an edge with both its corners.
    ok = edge_of >= 0
    assert ok.sum() == 3 * sum(1 for t in range(len(f)) if not topo.degenerate[t])


def test_box_gradient_bound_exceeds_the_true_winding_gradient():
    v, f = icosphere(3, radius=20.0, center=(30.3, 30.1, 30.2))
    f = f[v[f].mean(1)[:, 2] < 30.2 + 14.0]  # a cap removed
    t9 = np.ascontiguousarray(v[f].reshape(-1, 9))
    seg, net = Topology(v, f).open_edges
    s6 = np.ascontiguousarray(seg.reshape(-1, 6))
    rng = np.random.default_rng(21)
    half = 7.5 * np.sqrt(3.0)  # cubes of 16 voxel centres a side
    centres = rng.uniform(-40, 100, size=(60, 3))
    g = kw.box_gradient_bounds(centres, half, s6, net.astype(float))
    pts = centres[:, None, :] + rng.uniform(-7.5, 7.5, size=(60, 5, 3))
    fd = _winding_gradient_norm(pts, t9)
    r = np.linalg.norm(pts - [30.3, 30.1, 30.2], axis=2)
    off = np.abs(r - 20.0) > 1.0
    ok = np.isfinite(g)
    assert ok.sum() > 20 and (~ok).sum() > 0
    assert np.all(fd[ok][off[ok]] <= np.repeat(g[ok, None], 5, 1)[off[ok]] * 1.0001)


def test_coarse_seeds_give_steps_by_breadth_first_search():
    rng = np.random.default_rng(22)
    redo = rng.uniform(size=(11, 9, 13)) < 0.6
    s = 4
    cells = np.argwhere(np.ones((3, 3, 4), bool)).astype(np.int64)
    seeds, owner, steps = kc.coarse_seeds(redo, s, cells)
    for c, (cx, cy, cz) in enumerate(cells):
        sub = np.zeros((s, s, s), bool)
        blk = redo[cx * s:(cx + 1) * s, cy * s:(cy + 1) * s, cz * s:(cz + 1) * s]
        sub[:blk.shape[0], :blk.shape[1], :blk.shape[2]] = blk
        flat = sub.reshape(-1)
        assert np.array_equal(owner[c] >= 0, flat)
        for part, seed in enumerate(seeds[c][seeds[c] >= 0]):
            # Oracle: breadth-first search from the seed over the selected blocks.
            dist = {int(seed): 0}
            frontier = [int(seed)]
            while frontier:
                nxt = []
                for u in frontier:
                    ux, uy, uz = u // (s * s), (u // s) % s, u % s
                    for dx, dy, dz in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
                        x, y, z = ux + dx, uy + dy, uz + dz
                        w = (x * s + y) * s + z
                        if 0 <= x < s and 0 <= y < s and 0 <= z < s and flat[w] and w not in dist:
                            dist[w] = dist[u] + 1
                            nxt.append(w)
                frontier = nxt
            members = np.flatnonzero(owner[c] == part)
            assert sorted(dist) == members.tolist()  # a part is exactly what the seed reaches
            assert all(steps[c, w] == d for w, d in dist.items())


def test_group_by_key_is_a_stable_argsort():
    from distmap.converters._kernels import topology as ktop

    rng = np.random.default_rng(5)
    keys = rng.integers(-50, 50, size=5000) * 1_000_003 + (1 << 40)
    uk, starts, order = ktop.group_by_key(keys)
    ref = np.argsort(keys, kind="stable")
    assert np.array_equal(order, ref)
    assert np.array_equal(uk, np.unique(keys))
    assert np.array_equal(np.diff(starts), np.unique(keys, return_counts=True)[1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_within_is_the_brute_force_nearest_other_point(seed):
    from distmap.converters._kernels import topology as ktop

    rng = np.random.default_rng(seed)
    p = rng.random((400, 3))
    # Near-coincident pairs (a crack's seam) among scattered points, radii per point.
    p = np.concatenate([p, p[:150] + rng.normal(0.0, 1e-4, (150, 3))])
    r = rng.random(len(p)) * 3e-4
    r[:5] = 0.0
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    np.fill_diagonal(d, np.inf)
    j = np.argmin(d, axis=1)  # ties to the lowest index
    ref = np.where(d[np.arange(len(p)), j] <= r, j, -1)
    got = ktop.nearest_within(p, r)
    assert np.array_equal(got, ref)
    assert 50 < np.count_nonzero(got >= 0) < len(p)  # both outcomes are exercised
    with pytest.raises(ValueError, match="radius"):
        ktop.nearest_within(p, -r)


@pytest.mark.parametrize("k", [3, 5000])
def test_region_counts_and_sign_gathers_match_numpy(k):
    # Over 65,536 voxels and few regions, the counts are summed from per-thread tables.
    rng = np.random.default_rng(k)
    m = 200_000
    labels = rng.integers(0, k, m).astype(np.int32)
    dist = np.where(rng.random(m) < 0.1, 0.0, rng.random(m))
    pn = rng.integers(-1, 2, m).astype(np.int8)
    off, pin, pout = kc.region_counts(labels, dist, pn, k)
    assert np.array_equal(off, np.bincount(labels, dist > 0, minlength=k).astype(np.int64))
    assert np.array_equal(pin, np.bincount(labels[pn < 0], minlength=k))
    assert np.array_equal(pout, np.bincount(labels[pn > 0], minlength=k))
    state = rng.random(k) < 0.5
    inside, uncertain = kc.pseudonormal_field(pn, labels, state)
    assert np.array_equal(inside, np.where(pn != 0, pn < 0, state[labels]))
    assert np.array_equal(uncertain, (pn != 0) & ((pn < 0) != state[labels]))
    assert np.array_equal(kc.region_state(labels, state), state[labels])
    with pytest.raises(ValueError, match="region out of range"):
        kc.pseudonormal_field(pn, labels, state[:-1])
    # The orientation test and the disagreement flags, read straight or reversed.
    rows = m // 512
    pn2, ins2 = pn[: 512 * rows].reshape(rows, 512), inside[: 512 * rows].reshape(rows, 512)
    unc2 = rng.random((rows, 512)) < 0.01
    has = pn2 != 0
    dis = np.count_nonzero(has & ((pn2 < 0) != ins2))
    assert kp.pseudonormal_agreement(pn2, ins2) == (np.count_nonzero(has) - dis, dis)
    for flip in (False, True):
        s = -pn2 if flip else pn2
        want = unc2 | ((s != 0) & ((s < 0) != ins2))
        assert np.array_equal(kp.with_disagreement(pn2, ins2, unc2, flip=flip), want)


def test_triangle_corners_and_centroids_match_numpy_bit_for_bit():
    from distmap.converters._kernels import topology as ktop

    rng = np.random.default_rng(8)
    v = rng.normal(size=(50, 3))
    f = rng.integers(0, 50, size=(200, 3))
    assert np.array_equal(ktop.triangle_corners(v, f, 0.013), (v / 0.013)[f].reshape(-1, 9))
    assert np.allclose(ktop.centroids(v, f), v[f].mean(axis=1), rtol=0, atol=1e-15)


def _wavy_caps(subdiv=3, radius=20.0, centre=(30.3, 30.1, 30.2)):
    """Fan caps of an icosphere with a wavy hole (top) and a round one (bottom), grouped
    by loop, with each loop's centre, ball radius and area."""
    v, f = icosphere(subdiv, radius=radius, center=centre)
    c = v[f].mean(1) - centre
    theta = np.arctan2(c[:, 1], c[:, 0])
    f = f[(c[:, 2] < radius * (0.75 + 0.2 * np.sin(3 * theta))) & (c[:, 2] > -0.95 * radius)]
    caps = Topology(v, f).hole_caps()
    order = np.argsort(caps.loop, kind="stable")
    tris = np.ascontiguousarray(caps.vertices[caps.faces[order]].reshape(-1, 9))
    start = np.searchsorted(caps.loop[order], np.arange(caps.loops + 1)).astype(np.int64)
    c3 = tris.reshape(-1, 3, 3)
    ball = c3[start[:-1], 2]
    loop = caps.loop[order]
    radius_k = np.array([np.linalg.norm(c3[loop == k, :2] - ball[k], axis=2).max() for k in range(caps.loops)])
    area = np.bincount(loop, 0.5 * np.linalg.norm(np.cross(c3[:, 1] - c3[:, 0], c3[:, 2] - c3[:, 0]), axis=1))
    return tris, start, ball, radius_k, area


def test_cap_winding_bounds_exceed_the_exact_winding_number():
    tris, start, ball, radius, area = _wavy_caps()
    rng = np.random.default_rng(5)
    centres = rng.uniform(-60, 120, size=(400, 3))
    half = 3.5 * np.sqrt(3.0)
    b = kw.cap_winding_bounds(centres, half, ball, radius, area)
    pts = centres[:, None, :] + rng.uniform(-3.5, 3.5, size=(400, 6, 3))
    w = np.abs(kw.exact_winding_numbers(np.ascontiguousarray(pts.reshape(-1, 3)), tris)).reshape(400, 6)
    finite = np.isfinite(b)
    assert finite.sum() > 200 and (~finite).sum() > 5
    assert np.all(w[finite] <= b[finite, None])
    assert np.median(b[finite] / w[finite].max(1)) < 50  # a bound that can be used


@pytest.mark.parametrize("half", [0.0, 6.0, 20.8])
def test_cap_intervals_bound_the_exact_winding_number_over_their_balls(half):
    tris, start, ball, radius, area = _wavy_caps()
    rng = np.random.default_rng(12)
    centres = rng.uniform(-40, 100, size=(300, 3))
    centres[0] = tris[5].reshape(3, 3).mean(0) + 0.1  # by a cap: no bound over a ball around it
    w, r = kw.cap_intervals(centres, half, tris, start)
    finite = np.isfinite(r)
    np.testing.assert_allclose(w[finite], kw.exact_winding_numbers(centres[finite], tris), rtol=0, atol=1e-12)
    u = rng.normal(size=(300, 8, 3))
    u *= half * rng.uniform(0, 1, size=(300, 8, 1)) ** (1 / 3) / np.linalg.norm(u, axis=2, keepdims=True)
    pts = np.ascontiguousarray((centres[:, None, :] + u).reshape(-1, 3))
    wp = kw.exact_winding_numbers(pts, tris).reshape(300, 8)
    assert finite.sum() > 100
    assert np.all(np.abs(wp[finite] - w[finite, None]) <= r[finite, None] + 1e-12)
    if half:
        assert not finite[0]
        assert np.median(r[finite]) < 0.25  # a bound that can clear boxes


def test_cap_classes_are_conservative_and_sharp_against_exact_winding_numbers():
    """Bit 0 wherever |w| > lo at a band voxel, bit 1 wherever |w| >= hi; few false alarms."""
    tris, start, ball, radius, area = _wavy_caps()
    lo_c = np.floor(tris.reshape(-1, 3).min(0) / 8).astype(np.int64) * 8 - 16
    hi_c = np.ceil(tris.reshape(-1, 3).max(0) / 8).astype(np.int64) * 8 + 16
    axes = [np.arange(lo_c[a], hi_c[a], 8) for a in range(3)]
    origins = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(9)
    dist = np.where(rng.random((len(origins), 512)) < 0.5, 1.0, np.inf)  # half the voxels in the band
    blocks = np.arange(len(origins), dtype=np.int64)
    lo, hi = 0.25, 0.5
    got = kw.cap_classes(origins, blocks, dist, tris, start, ball, radius, area, lo, hi)
    off = np.stack(np.meshgrid(np.arange(8), np.arange(8), np.arange(8), indexing="ij"), -1).reshape(-1, 3)
    pts = np.ascontiguousarray((origins[:, None, :] + off[None]).reshape(-1, 3).astype(float))
    w = np.abs(kw.exact_winding_numbers(pts, tris)).reshape(len(origins), 512)
    band = np.isfinite(dist)
    assert (w >= hi).sum() > 100 and ((w > lo) & band).sum() > 1000
    assert np.all(got[(w > lo) & band] & 1)
    assert np.all(got[w >= hi] & 2)
    # Sharp: false alarms stay a small share (they only cost evaluations).
    assert ((got & 2) > 0).sum() < 1.5 * (w >= hi - 0.02).sum()
    assert ((got & 1) > 0)[band].sum() < 1.5 * ((w > lo - 0.02) & band).sum()


def _cap_case(tris, start, ball, radius, area, margin=16):
    lo_c = np.floor(tris.reshape(-1, 3).min(0) / 8).astype(np.int64) * 8 - margin
    hi_c = np.ceil(tris.reshape(-1, 3).max(0) / 8).astype(np.int64) * 8 + margin
    axes = [np.arange(lo_c[a], hi_c[a], 8) for a in range(3)]
    origins = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist = np.where(np.random.default_rng(9).random((len(origins), 512)) < 0.5, 1.0, np.inf)
    return (origins, np.arange(len(origins), dtype=np.int64), dist, tris, start, ball, radius, area)


def _flat_cap(n=64, radius=37.0, centre=(40.0, 41.0, 24.0)):
    """One fan cap over a wavy loop in the plane z = 24: voxel centres lie on it, and
    on spokes and rim edges, where the solid angles are ill-conditioned or jump."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = radius * (1 + 0.2 * np.sin(5 * t))
    rim = np.stack([centre[0] + r * np.cos(t), centre[1] + r * np.sin(t), np.full(n, centre[2])], 1)
    rim[::8, :2] = np.round(rim[::8, :2])  # some rim vertices on voxel centres
    c = np.asarray(centre, float)
    tris = np.ascontiguousarray(np.concatenate([rim, np.roll(rim, -1, 0), np.repeat(c[None], n, 0)], 1))
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 3:6] - tris[:, :3], tris[:, 6:] - tris[:, :3]), axis=1).sum()
    return tris, np.array([0, n], np.int64), c[None], np.array([np.linalg.norm(rim - c, axis=1).max()]), np.array([area])


@pytest.mark.parametrize("case", ["wavy", "wavy-small", "flat", "flat-tilted", "flat-shuffled", "flat-not-a-fan"])
def test_cap_classes_fast_path_equals_the_scalar_sums_bit_for_bit(case):
    """The AVX2 sums decide only where the scalar ones provably decide the same: both
    thresholds of the classes of a flat cap whose plane holds voxel centres (|w| = 1/2
    on the cap, the rule for points on it), and of curved caps, at two scales. Fans
    (hole caps) share their corner terms in any triangle order; a cap that is no fan
    (one spoke's centre moved) takes every term per triangle."""
    if case.startswith("wavy"):
        parts = _wavy_caps(radius=8.0 if case == "wavy-small" else 20.0)
    else:
        parts = _flat_cap()
        tris = parts[0].reshape(-1, 3, 3).copy()
        if case == "flat-tilted":
            tris[..., 2] += 0.25 * (tris[..., 0] - 40.0)  # a plane through voxel centres x = 40 + 4 k
        elif case == "flat-shuffled":
            tris = tris[np.random.default_rng(4).permutation(len(tris))]
        elif case == "flat-not-a-fan":
            tris[7, 2] += 1e-9
        parts = (np.ascontiguousarray(tris.reshape(-1, 9)),) + parts[1:]
    args = _cap_case(*parts)
    for lo, hi in ((0.25, 0.5), (0.4999, 0.5), (0.45, 0.499)):
        want = kw.cap_classes(*args, lo, hi, exact=True)
        got = kw.cap_classes(*args, lo, hi)
        assert len(np.unique(want)) >= 2 or lo > 0.25
        assert np.array_equal(got, want)


@pytest.mark.parametrize("case", ["wavy", "flat"])
def test_winding_reaches_equals_the_exact_winding_numbers_test(case):
    """``|w| >= level`` as exact_winding_numbers gives it, at voxel centres around and on
    the caps and at levels that some points meet exactly (0 and 1/2 on a flat cap)."""
    tris = (_wavy_caps() if case == "wavy" else _flat_cap())[0]
    lo = np.floor(tris.reshape(-1, 3).min(0)) - 6
    hi = np.ceil(tris.reshape(-1, 3).max(0)) + 6
    axes = [np.arange(lo[a], hi[a] + 1, 1.0 if case == "flat" else 2.0) for a in range(3)]
    pts = np.ascontiguousarray(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    w = np.abs(kw.exact_winding_numbers(pts, tris))
    for level in (0.0, 0.25, 0.5, float(np.median(w)), float(w.max())):
        want = w >= level
        assert np.array_equal(kw.winding_reaches(pts, tris, level), want)


def test_open_edges_see_triangles_within_the_segment_tolerance():
    """A pair whose segment passes within SEGMENT_TOL of a triangle, outside the triangle's
    own box, is closed as the exact test says: the boxes open_edges uses to skip that
    test must cover its tolerance band (a box without the margin would open this pair)."""
    gap = 0.5 * kc.SEGMENT_TOL
    # T0: a wide sheet at y = 9.3, nearest to both ends of the pair (9,9,9)-(10,9,9), which it
    # does not cross; T1: the plane x = 9.5, whose edge at y = 9 + gap misses the segment
    # by gap < SEGMENT_TOL, so only the hierarchy's walk finds it; T2, far off, shares
    # T1's leaf and takes the leaf's box below y = 9, so the walk reaches T1.
    t3 = np.array([[[7.0, 9.3, 7.0], [13.0, 9.3, 7.0], [10.0, 9.3, 13.0]],
                   [[9.5, 9.0 + gap, 8.0], [9.5, 10.0, 8.0], [9.5, 9.0 + gap, 10.0]],
                   [[12.0, 8.0, 12.0], [13.0, 8.0, 12.0], [12.5, 8.2, 13.0]]])
    t9 = np.ascontiguousarray(t3.reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, 1.5)
    dist, nearest = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, 1.5)
    tree = kb.build_bvh(lo, hi, 4)
    got = kc.open_edges(origins, ukeys, dist, nearest, np.zeros(dist.shape, np.int8), False, t9, *tree,
                        gk.KEY_BIAS, gk.KEY_BITS)
    b = np.flatnonzero((origins == 8).all(axis=1))[0]
    voxel = (1 << 6) | (1 << 3) | 1  # (9, 9, 9) in the block at (8, 8, 8)
    assert nearest[b, voxel] == 0 and nearest[b, voxel + 64] == 0
    assert not got[b, voxel] & 1  # closed by T1, found within the tolerance
    np.testing.assert_array_equal(got, _open_oracle(origins, dist, t9))


@pytest.mark.parametrize("width", [1.0, 3.0], ids=["w1", "w3"])
def test_band_distance_vector_rows_are_the_scalar_loop_bit_for_bit(width):
    """The four-voxel rows (AVX2) give the scalar loop's distances and nearest triangles exactly:
    triangles of many sizes, on half-integer and integer coordinates (ties between edges,
    corners on voxel centres), a duplicate, a needle and a zero-area one."""
    rng = np.random.default_rng(21)
    tris = np.concatenate([random_tris(rng, 200) * 6.0 + 20.0, rng.uniform(10, 40, (40, 3, 3))])
    tris[:60] = np.round(tris[:60] * 2.0) / 2.0  # on the half-voxel lattice
    tris[7] = tris[8]  # a duplicate
    tris[9, 2] = tris[9, 0] + 1e-9 * (tris[9, 1] - tris[9, 0])  # a needle
    tris[10, 2] = tris[10, 1]  # zero area
    t9 = np.ascontiguousarray(tris.reshape(-1, 9))
    ukeys, origins, starts, ptris, lo, hi, planes = _band_inputs(t9, width)
    d_vec, n_vec = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, width)
    d_sca, n_sca = kt.band_distance(t9, lo, hi, planes, origins, starts, ptris, width, vector=False)
    assert np.isfinite(d_vec).sum() > 10000
    assert d_vec.tobytes() == d_sca.tobytes()
    np.testing.assert_array_equal(n_vec, n_sca)


@pytest.mark.parametrize("width", [1.0, 3.0, 2.5], ids=["w1", "w3", "w2.5"])
def test_triangle_boxes_is_the_numpy_boxes(width):
    """Boxes and block ranges are numpy's min/max, ceil/floor and arithmetic shift exactly:
    negative and positive coordinates, corners on integers and half-integers, block
    boundaries (multiples of 8) just inside and outside the grown box."""
    rng = np.random.default_rng(5)
    t3 = rng.uniform(-40, 40, (500, 3, 3))
    t3[:100] = np.round(t3[:100] * 2.0) / 2.0
    t3[100:150] = np.round(t3[100:150] / 8.0) * 8.0 + rng.choice([-width, width, -1e-12, 1e-12], (50, 3, 3))
    t9 = np.ascontiguousarray(t3.reshape(-1, 9))
    lo, hi, blo, bhi = kt.triangle_boxes(t9, width)
    want_lo, want_hi = t3.min(1), t3.max(1)
    assert lo.tobytes() == want_lo.tobytes() and hi.tobytes() == want_hi.tobytes()
    np.testing.assert_array_equal(blo, np.ceil(want_lo - width).astype(np.int64) >> 3)
    np.testing.assert_array_equal(bhi, np.floor(want_hi + width).astype(np.int64) >> 3)
    assert (blo < 0).any() and (bhi > 0).any()


def test_band_leaves_is_signed_band_values_and_kept_leaves():
    """The fused leaf kernel returns bit for bit what the three passes it replaces return."""
    from distmap.converters._kernels import band as kband

    rng = np.random.default_rng(5)
    n = 40
    dist = rng.uniform(0.0, 5.0, (n, 512))
    dist[rng.random((n, 512)) < 0.3] = np.inf
    dist[3] = np.inf  # a block with no active voxel
    dist[4, :7] = 0.0
    inside = rng.random((n, 512)) < 0.5
    inside[5] = True
    dist[5] = 4.0  # inside, beyond the band: dropped, counted inside
    uncertain = rng.random((n, 512)) < 0.2
    int_w, ext_w, h, bg = 2.0, 3.0, 0.01, 0.03
    active = kband.signed_band(inside, dist, int_w, ext_w)
    values, keep, n_inside = kband.signed_values(inside, dist, active, h, bg)
    lv, la, lu = kband.kept_leaves(keep, values, active, uncertain, dist)
    keep2, n_inside2, lv2, la2, lu2 = kband.band_leaves(inside, dist, uncertain, int_w, ext_w, h, bg)
    assert not keep[3] and not keep[5] and n_inside[5] == 512 and keep.sum() < n
    np.testing.assert_array_equal(keep2, keep)
    np.testing.assert_array_equal(n_inside2, n_inside)
    assert lv2.tobytes() == lv.tobytes()
    np.testing.assert_array_equal(la2, la)
    np.testing.assert_array_equal(lu2, lu)
