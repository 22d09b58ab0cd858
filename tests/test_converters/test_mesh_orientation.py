"""Meshes wound inside out or partly flipped: signs and the confidence report against
exact (brute-force) winding numbers.

Truth: the generalized winding number summed over every triangle
(:func:`~distmap.converters._kernels.winding.exact_winding_numbers`); inside where
``|w| > 1/2``. A voxel is *clear* when ``|w|`` is more than 0.1 from 1/2.
"""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters._kernels import winding as kw
from distmap.converters._mesh_io import load_mesh
from distmap.converters.mesh import mesh_distance, mesh_to_sdf

CLASSIC = ["bob_small.ply", "spot.obj", "decimated_knight.off", "joint.obj", "bunny_libigl.off", "fertility.off",
           "fandisk.off", "teapot_newell.obj", "featuretype_tessellated.stl", "stanford_bunny.obj", "armadillo.obj",
           "nefertiti.obj", "igea_tristrips.ply"]
#: Voxels across the largest extent.
N = 48


def _mesh(data_dir, name):
    m = load_mesh(data_dir / "meshes" / "classic" / name)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _exact_w(v, f, xyz):
    return np.abs(kw.exact_winding_numbers(np.ascontiguousarray(xyz, np.float64),
                                           np.ascontiguousarray(v[f].reshape(-1, 9), np.float64)))


def _signs(r):
    ijk, val = r.grid.active_ijk()
    return ijk, val


@pytest.mark.parametrize("name", CLASSIC, ids=CLASSIC)
def test_inside_out_mesh_gives_the_outward_grid(data_dir, name):
    """Every face reversed: the same active voxels, the same sign on every clear voxel,
    and no more than twice the outward mesh's uncertain voxels (before the fix, the
    pseudonormals, all reversed, flagged nearly every voxel)."""
    v, f = _mesh(data_dir, name)
    h = float(np.ptp(v, 0).max()) / N
    out = mesh_to_sdf(v, f, voxel_size=h)
    inv = mesh_to_sdf(v, f[:, ::-1], voxel_size=h)
    ia, va = _signs(out)
    ib, vb = _signs(inv)
    assert np.array_equal(ia, ib)
    np.testing.assert_allclose(np.abs(va), np.abs(vb), atol=1e-5 * h)
    differ = (va < 0) != (vb < 0)
    if differ.any():
        w = _exact_w(v, f, out.grid.transform.index_to_world(ia[differ]))
        assert np.all(np.abs(w - 0.5) <= 0.1), f"{int(np.sum(np.abs(w - 0.5) > 0.1))} clear voxels differ"
    assert inv.uncertain_voxels <= 2 * out.uncertain_voxels
    if inv.diagnostics.watertight and inv.diagnostics.oriented:
        assert inv.grid.metadata["mesh_faces_reversed"] and inv.diagnostics.signed_volume < 0


@pytest.mark.parametrize("name", ["bob_small.ply", "spot.obj", "bunny_libigl.off", "fandisk.off"])
def test_one_percent_flipped_faces_change_signs_only_next_to_them(data_dir, name):
    v, f = _mesh(data_dir, name)
    h = float(np.ptp(v, 0).max()) / N
    rng = np.random.default_rng(17)
    flip = rng.choice(len(f), max(1, len(f) // 100), replace=False)
    g = f.copy()
    g[flip] = g[flip][:, ::-1]
    out = mesh_to_sdf(v, f, voxel_size=h)
    bad = mesh_to_sdf(v, g, voxel_size=h)
    ia, va = _signs(out)
    ib, vb = _signs(bad)
    common, xa, xb = np.intersect1d(ia @ [1 << 42, 1 << 21, 1], ib @ [1 << 42, 1 << 21, 1], return_indices=True)
    differ = (va[xa] < 0) != (vb[xb] < 0)
    pts = out.grid.transform.index_to_world(ia[xa][differ])
    if len(pts):
        assert mesh_distance(v, f[flip], pts).max() <= h * (1 + 1e-9)
    # Voxels active in one grid only lie within a voxel of a flipped face too.
    only = np.setdiff1d(np.arange(len(ia)), xa)
    if len(only):
        assert mesh_distance(v, f[flip], out.grid.transform.index_to_world(ia[only])).max() <= h * (1 + 1e-9)


def _pushed_through(v, f, k, seed=0):
    """``k`` vertices of a closed mesh moved through the body and out the other side:
    their fans cross the surface (self-intersections), the mesh stays watertight."""
    rng = np.random.default_rng(seed)
    c = v.mean(0)
    w = v.copy()
    for i in rng.choice(len(v), k, replace=False):
        w[i] = c - 1.15 * (v[i] - c)
    return w, f


SELF = [("two overlapping spots", "spot.obj", 0), ("spot with 3 vertices pushed through", "spot.obj", 3),
        ("two overlapping knights", "decimated_knight.off", 0),
        ("bob with 2 vertices pushed through", "bob_small.ply", 2)]


@pytest.mark.parametrize("case, base, pushed", SELF, ids=[c[0] for c in SELF])
def test_self_intersecting_closed_meshes_match_exact_winding_numbers(data_dir, case, base, pushed):
    """Watertight meshes with a few self-intersections: the sign of every band voxel
    against brute-force winding numbers; at most 1e-4 of them wrong (the issue's bar).
    Before the fix, pseudonormal signs were trusted to join regions across crossing
    sheets: 429 of 19,663 voxels of the two spots were wrong."""
    v, f = _mesh(data_dir, base)
    if pushed:
        v, f = _pushed_through(v, f, pushed)
    else:
        v, f = np.concatenate([v, v + 0.31 * np.ptp(v, 0)]), np.concatenate([f, f + len(v)])
    h = float(np.ptp(v, 0).max()) / 40
    r = mesh_to_sdf(v, f, voxel_size=h)
    assert r.diagnostics.watertight and r.diagnostics.self_intersecting_faces > 0
    ijk, val = r.grid.active_ijk()
    off = val != 0
    w = _exact_w(v, f, r.grid.transform.index_to_world(ijk[off]))
    wrong = (val[off] < 0) != (w > 0.5)
    assert wrong.sum() <= 1e-4 * off.sum(), f"{int(wrong.sum())} of {int(off.sum())} wrong"
    # The confidence report flags the voxels whose pseudonormal disagrees (near the
    # crossings), not the band: measured 1.0-6.2 %.
    assert r.uncertain_voxels < 0.1 * off.sum()
