"""mesh_to_sdf: exact distances, every sign method against winding-number truth, inactive
space, widths, thin walls, confidence, repair and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from distmap._threads import get_num_threads, set_num_threads
from distmap.converters._kernels import winding as kw
from distmap.converters.mesh import MASK_NAME, Sign, mesh_distance, mesh_to_sdf
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.grid import GridClass
from mesh_shapes import box, icosphere


# -- shapes -------------------------------------------------------------------------------
def merge(*meshes):
    vs, fs, n = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def torus(r_major=1.0, r_minor=0.4, n=32, m=16, center=(0.0, 0.0, 0.0)):
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    w = np.linspace(0, 2 * np.pi, m, endpoint=False)
    uu, ww = np.meshgrid(u, w, indexing="ij")
    v = np.stack([(r_major + r_minor * np.cos(ww)) * np.cos(uu),
                  (r_major + r_minor * np.cos(ww)) * np.sin(uu), r_minor * np.sin(ww)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a = i * m + j
    b = ((i + 1) % n) * m + j
    c = ((i + 1) % n) * m + (j + 1) % m
    d = i * m + (j + 1) % m
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v + center, f


def voxel_points(grid, limit=4000, seed=0):
    """Active voxels as (world xyz, values): all of them, or a seeded sample of ``limit``."""
    ijk, val = grid.active_ijk()
    if limit is not None and len(ijk) > limit:
        sel = np.random.default_rng(seed).choice(len(ijk), limit, replace=False)
        ijk, val = ijk[sel], val[sel]
    return grid.transform.index_to_world(ijk), val.astype(np.float64)


def winding_truth(v, f, xyz):
    return np.abs(kw.exact_winding_numbers(np.ascontiguousarray(xyz), np.ascontiguousarray(v[f].reshape(-1, 9)))) > 0.5


WATERTIGHT = {
    "sphere": lambda: icosphere(3, 1.0, (0.013, -0.021, 0.007)),
    "box": lambda: box((1.3, 0.9, 0.7), (0.011, 0.02, -0.013)),
    "torus": lambda: torus(center=(0.01, 0.0, 0.02)),
}
METHODS = [Sign.WINDING, Sign.PSEUDONORMAL, Sign.FLOOD, Sign.PARITY]


# -- distances and signs ------------------------------------------------------------------
@pytest.mark.parametrize("shape", sorted(WATERTIGHT), ids=str)
def test_band_distances_are_exact(shape):
    v, f = WATERTIGHT[shape]()
    r = mesh_to_sdf(v, f, voxel_size=0.05, sign="winding")
    xyz, val = voxel_points(r.grid, limit=None)
    want = mesh_distance(v, f, xyz)
    # Exact up to float32 rounding of the stored value.
    np.testing.assert_allclose(np.abs(val), want, rtol=2 ** -23, atol=1e-7)
    assert np.all(np.abs(val) < 3 * 0.05)
    assert r.grid.grid_class is GridClass.LEVEL_SET and r.grid.dtype == np.float32


@pytest.mark.parametrize("method", METHODS, ids=str)
@pytest.mark.parametrize("shape", sorted(WATERTIGHT), ids=str)
def test_every_sign_method_matches_winding_truth_on_watertight_meshes(shape, method):
    v, f = WATERTIGHT[shape]()
    r = mesh_to_sdf(v, f, voxel_size=0.05, sign=method)
    assert r.sign is method and r.grid.metadata["sign_method"] == method.value
    xyz, val = voxel_points(r.grid)
    truth = winding_truth(v, f, xyz)
    on_surface = val == 0
    assert np.array_equal((val < 0)[~on_surface], truth[~on_surface])
    # Inactive space keeps its sign: every voxel of a box around the mesh.
    lo = np.floor(v.min(0) / 0.05).astype(int) - 5
    hi = np.ceil(v.max(0) / 0.05).astype(int) + 5
    ijk = np.stack(np.meshgrid(*[np.arange(a, b + 1, 3) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    got = r.grid.values_at_ijk(ijk)
    pts = ijk * 0.05
    want = winding_truth(v, f, pts)
    sure = mesh_distance(v, f, pts) > 1e-9
    assert np.array_equal((got < 0)[sure], want[sure])
    assert r.uncertain_voxels == 0


def test_tetrahedron_signed_distance_at_centroid_for_every_method():
    # libigl's fixture: a regular tetrahedron of edge sqrt(2); its centroid is sqrt(1/12)
    # inside each face. The centroid sits on a voxel centre (the origin).
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / 2.0
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    tol = {Sign.WINDING: 1e-7, Sign.PSEUDONORMAL: 1e-7, Sign.FLOOD: 1e-7, Sign.PARITY: 1e-7}
    for method in METHODS:
        r = mesh_to_sdf(v, f, voxel_size=0.05, interior_width=10, sign=method)
        got = r.grid.values_at_ijk([[0, 0, 0]])[0]
        assert abs(got + np.sqrt(1 / 12)) < tol[method], method
        # The vertex (0.5, 0.5, 0.5) is 10 voxels from the origin; one voxel beyond it
        # along the diagonal the distance is one diagonal voxel.
        out = r.grid.values_at_ijk([[11, 11, 11]])[0]
        assert abs(out - np.sqrt(3) * 0.05) < 1e-7


def test_auto_picks_pseudonormal_for_clean_and_winding_for_open_meshes():
    v, f = icosphere(2)
    r = mesh_to_sdf(v, f, voxel_size=0.1)
    assert r.sign is Sign.PSEUDONORMAL and r.grid.metadata["sign_requested"] == "auto"
    assert r.diagnostics.watertight and r.diagnostics.self_intersecting_faces == 0
    opened = f[:-3]
    r = mesh_to_sdf(v, opened, voxel_size=0.1)
    assert r.sign is Sign.WINDING
    assert r.grid.metadata["mesh_boundary_edges"] == r.diagnostics.boundary_edges > 0
    assert "boundary edges" in r.sign_reason
    # Inside-out: watertight and oriented, but negative volume -> winding.
    r = mesh_to_sdf(v, f[:, ::-1], voxel_size=0.1)
    assert r.sign is Sign.WINDING and "inside out" in r.sign_reason
    xyz, val = voxel_points(r.grid)
    assert np.array_equal(val < 0, winding_truth(v, f, xyz))  # |w| > 1/2: still solid


def test_two_overlapping_spheres_are_self_intersecting_and_signed_by_winding():
    v, f = merge(icosphere(2, 1.0), icosphere(2, 1.0, (1.2, 0.0, 0.0)))
    r = mesh_to_sdf(v, f, voxel_size=0.1)
    assert r.sign is Sign.WINDING and r.diagnostics.self_intersecting_faces > 0
    xyz, val = voxel_points(r.grid)
    off = val != 0  # a vertex of one sphere lies on a voxel centre
    assert np.array_equal((val < 0)[off], winding_truth(v, f, xyz)[off])


def test_interior_tiles_cover_the_inside_hierarchically():
    v, f = box((4.0, 4.0, 4.0), (0.013, 0.017, 0.021))
    r = mesh_to_sdf(v, f, voxel_size=0.05, sign="pseudonormal")
    g = r.grid
    assert g.tile_count > 0 and np.all(g.tile_values == -g.background)
    assert not g.tile_active.any()
    # Tiles are inside, leaves never overlap them, deep inside is -background.
    centres = g.transform.index_to_world(g.tile_origins + 0.5 * np.array([0, 8, 128, 4096])[g.tile_levels][:, None])
    assert np.all(np.abs(centres - 0.015).max(1) < 2.0)
    assert g.values_at_ijk([[0, 0, 0]])[0] == np.float32(-g.background)
    assert g.values_at_ijk([[60, 0, 0]])[0] == np.float32(g.background)


@pytest.mark.slow
def test_level_two_tiles_for_a_large_interior():
    v, f = box((8.0, 8.0, 8.0), (3.2 + 0.011, 3.2, 3.2))  # index box about [-16, 144]
    r = mesh_to_sdf(v, f, voxel_size=0.05, sign="winding")
    assert 2 in set(r.grid.tile_levels.tolist())
    assert r.grid.values_at_ijk([[64, 64, 64]])[0] == np.float32(-r.grid.background)


# -- widths and interior fill -------------------------------------------------------------
def test_exterior_and_interior_widths_are_separate():
    v, f = icosphere(3, 1.0, (0.01, 0.02, 0.0))
    h = 0.04
    r = mesh_to_sdf(v, f, voxel_size=h, exterior_width=2, interior_width=5, sign="winding")
    xyz, val = voxel_points(r.grid)
    assert val.max() < 2 * h and val.min() > -5 * h
    assert val.max() > 1.5 * h and val.min() < -4.5 * h
    assert r.grid.background == pytest.approx(2 * h)
    assert r.grid.metadata["exterior_band_width"] == 2.0
    assert r.grid.metadata["interior_band_width"] == 5.0
    # Every voxel within the widths is active (against the exact distance).
    lo, hi = np.floor(v.min(0) / h) - 3, np.ceil(v.max(0) / h) + 3
    ijk = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    ijk = ijk[np.random.default_rng(1).choice(len(ijk), 6000, replace=False)]
    pts = ijk * h
    d = mesh_distance(v, f, pts)
    ins = winding_truth(v, f, pts)
    want = np.where(ins, d < 5 * h, d < 2 * h)
    np.testing.assert_array_equal(r.grid.is_active_ijk(ijk), want)


def test_fill_interior_makes_every_inside_voxel_exact():
    v, f = icosphere(3, 1.0, (0.01, 0.02, 0.0))
    h = 0.1
    r = mesh_to_sdf(v, f, voxel_size=h, fill_interior=True, sign="winding")
    lo, hi = np.floor(v.min(0) / h) - 2, np.ceil(v.max(0) / h) + 2
    ijk = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    pts = ijk * h
    ins = winding_truth(v, f, pts)
    got = r.grid.values_at_ijk(ijk)
    np.testing.assert_allclose(got[ins], -mesh_distance(v, f, pts[ins]), rtol=2 ** -23, atol=1e-7)
    assert r.grid.is_active_ijk(ijk)[ins].all()
    assert r.grid.tile_count == 0 and r.grid.metadata["fill_interior"] is True


# -- thin walls ---------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS, ids=str)
def test_thin_slab_keeps_positive_signs_on_both_sides(method):
    h = 0.1
    v, f = box((2.0, 2.0, 0.03), (0.013, 0.021, 0.05 + 0.003))  # 0.3 voxels thick, between two voxel planes
    r = mesh_to_sdf(v, f, voxel_size=h, sign=method)
    ijk = np.array([[i, j, k] for i in range(-5, 6) for j in range(-5, 6) for k in (-1, 0, 1, 2)])
    got = r.grid.values_at_ijk(ijk)
    assert np.all(got > 0), method  # no voxel centre lies inside the slab
    np.testing.assert_allclose(got, mesh_distance(v, f, ijk * h), rtol=2 ** -23, atol=1e-7)


@pytest.mark.parametrize("method", [Sign.WINDING, Sign.PSEUDONORMAL, Sign.PARITY], ids=str)
def test_thin_hollow_shell_has_an_outside_cavity(method):
    # A closed box with a 0.4-voxel wall: the cavity is outside the solid.
    h = 0.1
    # Walls between voxel planes on every side: centre offsets within (0.04, 0.06) voxels*h.
    c = (0.05, 0.049, 0.051)
    outer_v, outer_f = box((2.08, 2.08, 2.08), c)
    inner_v, inner_f = box((2.0, 2.0, 2.0), c)
    v, f = merge((outer_v, outer_f), (inner_v, inner_f[:, ::-1]))
    r = mesh_to_sdf(v, f, voxel_size=h, sign=method)
    ijk = np.array([[i, j, k] for i in range(-12, 13, 3) for j in range(-12, 13, 3) for k in range(-12, 13, 3)])
    pts = ijk * h
    got = r.grid.values_at_ijk(ijk)
    assert np.all(got > 0), method  # cavity and outside alike; no centre falls in the wall
    near = mesh_distance(v, f, pts) < 3 * h
    np.testing.assert_allclose(got[near], mesh_distance(v, f, pts[near]), rtol=2 ** -23, atol=1e-7)


def test_flood_fill_calls_an_enclosed_cavity_inside():
    # The documented limit of flood fill: what the outside cannot reach is inside.
    h = 0.1
    c = (0.05, 0.049, 0.051)
    v, f = merge(box((2.08, 2.08, 2.08), c), box((2.0, 2.0, 2.0), c))
    f[12:] = f[12:, ::-1]
    r = mesh_to_sdf(v, f, voxel_size=h, sign="flood")
    assert r.grid.values_at_ijk([[0, 0, 0]])[0] < 0
    assert r.uncertain_voxels > 0  # the pseudonormal disagrees, and it is reported


# -- confidence ---------------------------------------------------------------------------
def test_confidence_mask_marks_voxels_near_a_hole():
    v, f = icosphere(3)
    opened = f[np.abs(v[f].mean(1)[:, 2]) < 0.9]  # two polar caps removed
    r = mesh_to_sdf(v, opened, voxel_size=0.05, sign="winding", confidence_mask=True)
    assert r.uncertain_voxels > 0 and r.mask is not None
    assert r.mask.name == MASK_NAME and r.mask.active_voxels == r.uncertain_voxels
    assert r.grid.metadata["sign_uncertain_voxels"] == r.uncertain_voxels
    gs = r.grids()
    assert set(gs) == {"surface", MASK_NAME}
    # Uncertain voxels are near the holes, not on the closed equator.
    ijk, _ = r.mask.active_ijk()
    z = np.abs(ijk[:, 2] * 0.05)
    assert np.median(z) > 0.6
    clean = mesh_to_sdf(v, f, voxel_size=0.05, sign="winding", confidence_mask=True)
    assert clean.uncertain_voxels == 0 and clean.mask.active_voxels == 0


# -- determinism --------------------------------------------------------------------------
def test_result_does_not_depend_on_thread_count():
    v, f = merge(icosphere(3), box((0.5, 0.5, 0.5), (0.9, 0.0, 0.0)))
    f = np.concatenate([f, f[:7]])  # duplicated faces: exact ties
    before = get_num_threads()
    try:
        set_num_threads(1)
        a = mesh_to_sdf(v, f, voxel_size=0.05, sign="winding")
        set_num_threads(before)
        b = mesh_to_sdf(v, f, voxel_size=0.05, sign="winding")
    finally:
        set_num_threads(before)
    assert a.grid.equals(b.grid)


# -- repair -------------------------------------------------------------------------------
def test_repair_is_reported_and_fixes_an_inside_out_mesh():
    v, f = icosphere(2)
    r = mesh_to_sdf(v, f[:, ::-1], voxel_size=0.1, repair=True, sign="pseudonormal")
    assert r.repair is not None and r.repair.flipped_faces == len(f) and r.repair.inside_out_pieces == 1
    assert "flipped 320 faces" in r.grid.metadata["repair"]
    xyz, val = voxel_points(r.grid)
    assert np.array_equal(val < 0, winding_truth(v, f, xyz))
    plain = mesh_to_sdf(v, f, voxel_size=0.1)
    assert plain.repair is None and plain.grid.metadata["repair"] == "not requested"


def test_repair_merges_split_vertices_and_drops_bad_faces():
    v, f = box((1.0, 1.0, 1.0))
    soup_v = v[f].reshape(-1, 3) + np.random.default_rng(0).normal(scale=1e-9, size=(36, 3))
    soup_f = np.arange(36).reshape(-1, 3)
    soup_f = np.concatenate([soup_f, soup_f[:1], [[0, 0, 1]]])  # a duplicate and a degenerate face
    r = mesh_to_sdf(soup_v, soup_f, voxel_size=0.1, repair=True)
    assert r.repair.merged_vertices == 28
    assert r.repair.duplicate_faces == 1 and r.repair.degenerate_faces == 1
    assert r.diagnostics.watertight and r.sign is Sign.PSEUDONORMAL


# -- bad input ----------------------------------------------------------------------------
GOOD_V, GOOD_F = box((1.0, 1.0, 1.0))


@pytest.mark.parametrize(
    "vertices, faces, kwargs, match",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), {}, "empty"),
        (GOOD_V, np.zeros((0, 3), int), {}, "empty"),
        (np.where(np.arange(8)[:, None] == 3, np.nan, GOOD_V), GOOD_F, {}, "finite.*vertex 3"),
        (np.where(np.arange(8)[:, None] == 5, np.inf, GOOD_V), GOOD_F, {}, "finite.*vertex 5"),
        (GOOD_V, GOOD_F + 1, {}, r"\[0, 7\], got \[1, 8\]"),
        (GOOD_V, -GOOD_F, {}, "must lie in"),
        (GOOD_V, GOOD_F.astype(float), {}, "integers"),
        (GOOD_V[:, :2], GOOD_F, {}, r"vertices must be \(V, 3\)"),
        (GOOD_V, GOOD_F[:, :2], {}, r"faces must be \(F, 3\)"),
        (np.zeros((3, 3)), np.array([[0, 1, 2]]), {}, "zero area"),
        (GOOD_V, GOOD_F, {"voxel_size": 0.0}, "voxel_size"),
        (GOOD_V, GOOD_F, {"voxel_size": np.nan}, "voxel_size"),
        (GOOD_V, GOOD_F, {"half_width": 0.5}, "half_width.*>= 1"),
        (GOOD_V, GOOD_F, {"exterior_width": np.inf}, "exterior_width"),
        (GOOD_V, GOOD_F, {"sign": "magic"}, "auto, winding, pseudonormal, flood, parity"),
        (GOOD_V, GOOD_F, {"repair": "yes"}, "repair must be True or False"),
        (GOOD_V, GOOD_F, {"voxel_size": 1e-9}, "reaches .* voxels from the origin"),
    ],
    ids=["empty", "no-faces", "nan", "inf", "index-high", "index-negative", "float-faces",
         "2d-vertices", "2-column-faces", "zero-area", "zero-voxel", "nan-voxel", "narrow-band",
         "inf-width", "bad-sign", "bad-flag", "coordinates"],
)
def test_bad_input_is_refused(vertices, faces, kwargs, match):
    kw = {"voxel_size": 0.1, **kwargs}
    with pytest.raises(InvalidInputError, match=match):
        mesh_to_sdf(vertices, faces, **kw)


def test_band_that_does_not_fit_is_refused_before_allocating():
    with pytest.raises(ResourceLimitError, match=r"needs about [\d.]+ GiB .* over the limit of 0\.00 GiB"):
        mesh_to_sdf(GOOD_V, GOOD_F, voxel_size=0.01, memory_limit=1000)
    # A huge band at a tiny voxel size is refused from the area estimate, at once.
    with pytest.raises(ResourceLimitError, match=r"surface area .* voxels\^2"):
        mesh_to_sdf(GOOD_V * 1000, GOOD_F, voxel_size=0.01)


def test_public_entry_points():
    import distmap.converters as conv

    v, f = box((1.0, 1.0, 1.0))
    r = conv.mesh_to_sdf(v, f, voxel_size=0.25, sign="winding")
    assert r.grid.name == "surface" and r.grids().surface is r.grid
    assert callable(conv.load_mesh)


def test_empty_blocks_decided_by_seeds_match_direct_winding_numbers():
    """Blocks decided through gradient bounds take the side the winding number gives each."""
    from distmap.converters import _sign

    v, f = icosphere(4, radius=1.0)
    f = f[v[f].mean(1)[:, 2] < 0.6]  # a hole: inside and outside meet, the region splits
    h = 0.02
    calls = {}
    orig = _sign._empty_by_seeds

    def spy(ctx, coords):
        out = orig(ctx, coords)
        calls["coords"], calls["out"] = coords, out
        calls["truth"] = ctx.winding((coords * 8 + 3.5).astype(float))[0]
        return out

    _sign._empty_by_seeds = spy
    try:
        mesh_to_sdf(v, f, voxel_size=h, sign="winding", cap_holes=False)  # the seeds, not the caps
    finally:
        _sign._empty_by_seeds = orig
    assert len(calls["coords"]) > 1000
    assert np.array_equal(calls["out"], calls["truth"])
    assert calls["truth"].any() and not calls["truth"].all()


def _boxes(grid, cut):
    """27 leaf-aligned boxes tiling the grid's bounds, cut at -cut and +cut on each axis."""
    lo = grid.leaf_origins.min(0) - 8
    hi = grid.leaf_origins.max(0) + 15
    spans = [[(lo[a], -cut - 1), (-cut, cut - 1), (cut, hi[a])] for a in range(3)]
    return [tuple(zip(x, y, z)) for x in spans[0] for y in spans[1] for z in spans[2]]


@pytest.mark.parametrize("case", ["closed", "holed", "holed-uncapped"])
def test_ijk_box_parts_stitch_into_the_whole_conversion_bit_for_bit(case):
    from distmap.converters.split import stitch

    v, f = icosphere(3, radius=1.0, center=(0.013, -0.021, 0.007))
    sign = "auto"
    if case != "closed":
        f = f[v[f].mean(1)[:, 2] < 0.7]  # open: auto picks winding, one split region
        sign = "winding"
    caps = case != "holed-uncapped"
    h = 0.04  # 25 voxels of radius: the central box [-8, 7]^3 lies wholly inside the band
    whole = mesh_to_sdf(v, f, voxel_size=h, sign=sign, cap_holes=caps).grid
    assert whole.metadata["sign_hole_caps"] == (1 if case == "holed" else 0)
    parts = [mesh_to_sdf(v, f, voxel_size=h, sign=sign, ijk_box=b, cap_holes=caps).grid for b in _boxes(whole, 8)]
    assert sum(p.leaf_count > 0 for p in parts) > 12  # faces and edges of the 3x3x3 cut hold surface
    centre = parts[13]
    assert centre.leaf_count == 0 and centre.tile_count > 0 and np.all(centre.tile_values < 0)
    assert stitch(parts).equals(stitch([whole]))
    for p in parts:
        assert p.metadata["sign_method"] == whole.metadata["sign_method"]


def test_ijk_box_refuses_flood_and_bad_boxes():
    v, f = icosphere(2)
    with pytest.raises(InvalidInputError, match="flood"):
        mesh_to_sdf(v, f, voxel_size=0.1, sign="flood", ijk_box=((0, 0, 0), (7, 7, 7)))
    with pytest.raises(InvalidInputError, match="ijk_box"):
        mesh_to_sdf(v, f, voxel_size=0.1, ijk_box=((1, 0, 0), (7, 7, 7)))


@pytest.mark.parametrize("caps", [False, True])
def test_winding_signs_near_a_hole_equal_exact_winding_numbers(caps):
    """Seeds, octant seeds and one-by-one voxels together give the exact winding sign;
    so do the regions of the capped mesh."""
    v, f = icosphere(4, radius=1.0)
    f = f[v[f].mean(1)[:, 2] < 0.6]
    g = mesh_to_sdf(v, f, voxel_size=0.01, sign="winding", cap_holes=caps).grid
    assert g.metadata["sign_hole_caps"] == int(caps)
    ijk, val = g.active_ijk()
    near_rim = np.abs(g.transform.index_to_world(ijk)[:, 2] - 0.6) < 0.1  # where seeds cannot reach far
    pick = np.random.default_rng(3).choice(np.flatnonzero(near_rim), 12000, replace=False)
    xyz, val = g.transform.index_to_world(ijk[pick]), val[pick]
    w = kw.exact_winding_numbers(np.ascontiguousarray(xyz), np.ascontiguousarray(v[f].reshape(-1, 9)))
    clear = np.abs(np.abs(w) - 0.5) > 0.1  # beyond the fast winding number's error
    assert clear.sum() > 0.8 * len(w)
    assert np.array_equal((val < 0)[clear], (np.abs(w) > 0.5)[clear])


# -- holes closed by caps -----------------------------------------------------------------
def wavy_holes(subdiv=4):
    """An icosphere with a wavy hole around the top and a round one at the bottom: the top
    loop rises and falls by 0.2, so its fan cap is far from where ``|w| = 1/2``."""
    v, f = icosphere(subdiv, radius=1.0)
    c = v[f].mean(1)
    theta = np.arctan2(c[:, 1], c[:, 0])
    keep = (c[:, 2] < 0.75 + 0.2 * np.sin(3 * theta)) & (c[:, 2] > -0.95)
    return v, f[keep]


def test_hole_caps_close_simple_loops_and_refuse_the_rest():
    from distmap.converters._topology import Topology

    v, f = wavy_holes(3)
    topo = Topology(v, f)
    caps = topo.hole_caps()
    assert caps.loops == 2 and len(caps.faces) == topo.diagnostics().boundary_edges
    closed = Topology(caps.vertices, np.concatenate([topo.ids, caps.faces])).diagnostics()
    assert closed.watertight and closed.oriented and closed.boundary_edges == 0
    # The closed mesh's winding number is an integer: 1 inside, 0 outside.
    tris = np.ascontiguousarray(caps.vertices[np.concatenate([topo.ids, caps.faces])].reshape(-1, 9))
    w = kw.exact_winding_numbers(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.5], [0.0, 0.0, 2.0]]), tris)
    np.testing.assert_allclose(w, [1.0, 1.0, 0.0], atol=1e-9)
    assert Topology(*icosphere(2)).hole_caps() is None  # nothing to close
    # Two squares sharing one corner: that vertex starts two boundary edges.
    sv = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [-1, 0, 0], [-1, -1, 0], [0, -1, 0]], float)
    sf = np.array([[0, 1, 2], [0, 2, 3], [0, 4, 5], [0, 5, 6]])
    assert Topology(sv, sf).hole_caps() is None
    # A non-manifold edge (a third face on a box edge) is not a hole either.
    bv, bf = box((1.0, 1.0, 1.0))
    e = bf[0]
    nv = np.concatenate([bv, [[3.0, 3.0, 3.0]]])
    nf = np.concatenate([bf, [[e[0], e[1], len(bv)]]])  # a fin: three faces on one edge
    assert Topology(nv, nf).hole_caps() is None
    # A crack: an icosphere's top cap on vertices of its own, 1e-12 away (an unwelded seam).
    iv, jf = icosphere(2)
    top = iv[jf].mean(1)[:, 2] > 0.7
    used = np.unique(jf[top])
    shifted = np.concatenate([iv, iv[used] + 1e-12])
    remap = np.arange(len(iv))
    remap[used] = len(iv) + np.arange(len(used))
    cracked = np.concatenate([jf[~top], remap[jf[top]]])
    assert Topology(shifted, cracked).diagnostics().boundary_edges > 0
    assert Topology(shifted, cracked).hole_caps() is None
    assert Topology(iv, jf[~top]).hole_caps().loops == 1  # the same hole without its lid


def test_caps_that_close_no_volume_are_not_used():
    """A flat sheet's fan lies in the sheet, a soup triangle's fan is the triangle itself."""
    g = np.stack(np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9), indexing="ij"), -1).reshape(-1, 2)
    sv = np.concatenate([g, np.zeros((len(g), 1))], 1)
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    a = (i * 9 + j).ravel()
    sf = np.concatenate([np.stack([a, a + 9, a + 10], 1), np.stack([a, a + 10, a + 1], 1)])
    r = mesh_to_sdf(sv, sf, voxel_size=0.05, sign="winding")
    assert r.grid.metadata["sign_hole_caps"] == 0
    soup_v = np.random.default_rng(2).uniform(0, 1, (30, 3))
    r = mesh_to_sdf(soup_v, np.arange(30).reshape(10, 3), voxel_size=0.05, sign="winding")
    assert r.grid.metadata["sign_hole_caps"] == 0
    # Bent up into a bowl, the same sheet's fan encloses a volume and is used.
    bowl = sv.copy()
    bowl[:, 2] = 2.0 * ((sv[:, 0] - 0.5) ** 2 + (sv[:, 1] - 0.5) ** 2)
    r = mesh_to_sdf(bowl, sf, voxel_size=0.05, sign="winding")
    assert r.grid.metadata["sign_hole_caps"] == 1


def test_capped_signs_equal_exact_winding_numbers_at_every_voxel_of_a_wavy_hole():
    """Active and inactive voxels of every leaf, and the tiles, against exact winding
    numbers of the open mesh; the caps alone would be wrong where the loop rises."""
    from distmap.converters._topology import Topology

    v, f = wavy_holes(3)
    h = 0.025
    r = mesh_to_sdf(v, f, voxel_size=h, sign="winding", confidence_mask=True)
    g = r.grid
    assert g.metadata["sign_hole_caps"] == 2
    off = np.stack(np.meshgrid(np.arange(8), np.arange(8), np.arange(8), indexing="ij"), -1).reshape(-1, 3)
    ijk = (g.leaf_origins[:, None, :] + off[None]).reshape(-1, 3)
    val = g.leaf_values.reshape(-1)
    # Every voxel near the wavy loop's cap, and a sample of the rest.
    cap_zone = (np.abs(ijk[:, 2] * h - 0.75) < 0.25) & (np.hypot(ijk[:, 0], ijk[:, 1]) * h < 0.75)
    rest = np.random.default_rng(0).choice(np.flatnonzero(~cap_zone), 20000, replace=False)
    pick = np.concatenate([np.flatnonzero(cap_zone), rest])
    ijk, val = ijk[pick], val[pick]
    xyz = np.ascontiguousarray(g.transform.index_to_world(ijk))
    w = kw.exact_winding_numbers(xyz, np.ascontiguousarray(v[f].reshape(-1, 9)))
    clear = np.abs(np.abs(w) - 0.5) > 0.1
    assert clear.mean() > 0.8  # the cap zone holds many voxels with |w| near 1/2
    assert np.array_equal((val < 0)[clear], (np.abs(w) > 0.5)[clear])
    # The capped mesh's own sign differs from the open mesh's at many of these voxels.
    topo = Topology(v, f)
    caps = topo.hole_caps()
    closed = np.ascontiguousarray(caps.vertices[np.concatenate([topo.ids, caps.faces])].reshape(-1, 9))
    w_closed = kw.exact_winding_numbers(xyz, closed)
    assert ((np.abs(w_closed) > 0.5) != (np.abs(w) > 0.5))[clear].sum() > 20
    # Tiles (empty blocks) take the open mesh's side at their centre.
    t_xyz = np.ascontiguousarray(g.transform.index_to_world(g.tile_origins + 3.5))
    leaf_tiles = g.tile_levels == 1
    wt = kw.exact_winding_numbers(t_xyz[leaf_tiles], np.ascontiguousarray(v[f].reshape(-1, 9)))
    assert len(wt) > 100 and (np.abs(wt) > 0.5).all()  # tiles are inside tiles
    # Distances and the active set are those of the uncapped conversion, bit for bit.
    u = mesh_to_sdf(v, f, voxel_size=h, sign="winding", cap_holes=False).grid
    a = np.lexsort(g.leaf_origins.T[::-1])
    b = np.lexsort(u.leaf_origins.T[::-1])
    assert np.array_equal(g.leaf_origins[a], u.leaf_origins[b])
    assert np.array_equal(g.leaf_active[a], u.leaf_active[b])
    assert np.array_equal(np.abs(g.leaf_values[a]), np.abs(u.leaf_values[b]))
    # Uncertain voxels: near the holes, and every voxel whose |w| is within 0.2 of 1/2.
    mask_ijk, _ = r.mask.active_ijk()
    act_ijk, act_val = g.active_ijk()
    act_ijk = act_ijk[act_val != 0]  # voxel centres on the surface have no side
    wa = kw.exact_winding_numbers(np.ascontiguousarray(g.transform.index_to_world(act_ijk)),
                                  np.ascontiguousarray(v[f].reshape(-1, 9)))
    must = {tuple(x) for x in act_ijk[np.abs(np.abs(wa) - 0.5) < 0.2]}
    assert must and must <= {tuple(x) for x in mask_ijk}


def _holed_with_a_ball_in_the_hole():
    """The icosphere open above z = 0.6 and a closed ball on the hole's plane: the fan cap
    cuts the ball, so the capped mesh crosses itself."""
    v, f = icosphere(3, radius=1.0)
    sv, sf = icosphere(2, radius=0.2, center=(0.05, -0.03, 0.58))
    return merge((v, f[v[f].mean(1)[:, 2] < 0.6]), (sv, sf))


@pytest.mark.parametrize("case", ["wavy", "wavy inside out", "ball in the hole"])
def test_capped_regions_from_pseudonormals_give_the_signs_of_exact_segment_tests(case, monkeypatch):
    """Where the capped mesh is closed, oriented and free of self-intersections, its
    pseudonormal signs stand in for the segment tests between neighbours (open_edges'
    shortcut: only whether two signs are equal counts, so an inward winding changes
    nothing); the signs are those of testing every segment, bit for bit."""
    import distmap.converters.mesh as mesh_module

    v, f = wavy_holes(3) if case.startswith("wavy") else _holed_with_a_ball_in_the_hole()
    if case.endswith("inside out"):
        f = f[:, ::-1]
    seen = []
    real = mesh_module._bvh.any_self_intersection

    def spy(tris, ids, *tree):
        out = real(tris, ids, *tree)
        seen.append(out)
        assert out == bool(mesh_module._bvh.self_intersecting(tris, ids, *tree).any())
        return out

    monkeypatch.setattr(mesh_module._bvh, "any_self_intersection", spy)
    fast = mesh_to_sdf(v, f, voxel_size=0.02, sign="winding").grid
    assert fast.metadata["sign_hole_caps"] >= 1
    # The capped mesh is looked at once; the ball crosses the cap, so no shortcut there.
    assert seen == [case == "ball in the hole"]
    monkeypatch.setattr(mesh_module._bvh, "any_self_intersection", lambda *a: True)
    exact = mesh_to_sdf(v, f, voxel_size=0.02, sign="winding").grid
    assert fast.equals(exact)
    ijk, val = fast.active_ijk()
    xyz = np.ascontiguousarray(fast.transform.index_to_world(ijk))
    w = kw.exact_winding_numbers(xyz, np.ascontiguousarray(v[f].reshape(-1, 9)))
    clear = np.abs(np.abs(w) - 0.5) > 0.1
    assert clear.mean() > 0.8
    assert np.array_equal((val < 0)[clear], (np.abs(w) > 0.5)[clear])
