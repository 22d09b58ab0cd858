"""Offsets and morphology (levelset/offset.py): exact spheres, and a concave mesh against a
brute-force point-triangle distance."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters.implicit import Sphere, implicit_to_sdf
from distmap.converters.mesh import mesh_to_sdf
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid
from distmap.levelset._io import history_of
from distmap.levelset._redistance import redistance
from distmap.levelset.offset import _extend, close, offset, open_
from test_converters.test_mesh_kernels import tri_d2
from test_levelset.test_redistance import band_errors, sphere_sd

H = 0.02


@pytest.fixture(scope="module")
def sphere():
    return implicit_to_sdf(Sphere(1.0), voxel_size=H)


@pytest.mark.parametrize("voxels", [5.0, -5.0])
def test_sphere_offset_is_the_exact_sphere(sphere, voxels):
    out = offset(sphere, voxels * H)
    r = 1.0 + voxels * H
    err, missing, extra = band_errors(out, lambda x: sphere_sd(x, r), lo=np.full(3, -1.25), hi=np.full(3, 1.25))
    assert err < 0.01
    assert missing == 0 and extra == 0
    assert out.half_width == pytest.approx(sphere.half_width)
    assert history_of(out)[-1] == {"op": "offset", "distance": voxels * H}


def l_prism():
    """A closed L-shaped prism (a concave vertical edge), outward faces."""
    poly = np.array([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2), (0, 1)], float) * 0.45 - 0.45
    n = len(poly)
    v = np.concatenate([np.c_[poly, np.full(n, -0.22)], np.c_[poly, np.full(n, 0.23)]])
    # caps: the L as the rectangles (0,1,2,6) and (6,3,4,5) (vertex 6 is (0, 1), 3 is (1, 1))
    bottom = [(0, 2, 1), (0, 6, 2), (6, 3, 2), (6, 5, 3), (5, 4, 3)]
    top = [(a + n, b + n, c + n) for a, c, b in bottom]
    sides = []
    for i in range(n):
        j = (i + 1) % n
        sides += [(i, j, j + n), (i, j + n, i + n)]
    return v, np.array(bottom + top + sides, np.int64)


def mesh_sd(x, v, f):
    d2 = np.min(np.stack([tri_d2(x, *v[t]) for t in f], 1), 1)
    return np.sqrt(d2)


def test_concave_mesh_offset_by_two_voxels():
    # "Exact for distances within the band": a band of 6 voxels holds the mesh's exact
    # distances out to the grown surface's own band (2 + 3 voxels).
    v, f = l_prism()
    g = mesh_to_sdf(v, f, voxel_size=H, half_width=6.0).grid
    out = offset(g, 2 * H, half_width=3.0)
    assert out.half_width == pytest.approx(3.0)
    ijk, val = out.active_ijk()
    x = out.transform.index_to_world(ijk)
    inside_mesh = g.sample_trilinear(x) < 0
    d = mesh_sd(x, v, f) * np.where(inside_mesh, -1.0, 1.0)
    truth = d - 2 * H
    # Outside the grown surface, distance to the mesh minus 2 voxels is the exact distance.
    outside = truth > 0
    assert outside.sum() > 1000
    assert np.abs(val[outside] - truth[outside]).max() / H < 0.05
    # Inside it is an upper bound of the (negative) distance, reached away from the crease
    # that the grown concave edge makes (there the distance is larger). Around the grown
    # convex corners (spheres of radius 2 voxels) the re-distanced trilinear zero set is
    # h / 8 from the sphere: the one place the inside misses 0.05 voxel.
    inner = ~outside
    assert np.all(val[inner] <= truth[inner] + 0.15 * H)
    assert np.mean(np.abs(val[inner] - truth[inner]) < 0.05 * H) > 0.95


@pytest.mark.parametrize("voxels", [2, -2])
def test_mesh_offset_beyond_the_band_is_exact(voxels):
    # Issue 19's acceptance: a mesh grid (band 3) offset by +2 voxels lies within 0.05
    # voxel of the exact distance to the mesh minus 2 voxels. Beyond the source band (3 to
    # 5 voxels out) the values were the distances to the band's trilinear zero set, which
    # cuts the convex edges and corners (0.14 voxel off there); the closest-point
    # extension gives the exact distances. Truth: brute-force point-triangle distance.
    v, f = l_prism()
    v = v * 2.0
    g = mesh_to_sdf(v, f, voxel_size=H).grid
    assert g.half_width == pytest.approx(3.0)
    d = voxels * H
    out = offset(g, d)
    ijk, val = out.active_ijk()
    x = out.transform.index_to_world(ijk)
    truth = mesh_sd(x, v, f) * np.where(g.sample_trilinear(x) < 0, -1.0, 1.0) - d
    far = truth * np.sign(d) > 0
    beyond = np.abs(truth + d) >= g.background  # the voxels the source band does not hold
    assert far.sum() > 50000 and (far & beyond).sum() > 10000
    assert np.abs(val[far] - truth[far]).max() / H < 0.05
    # Near side: never nearer than the Lipschitz bound |F - d|, mostly on it.
    assert np.all(np.sign(d) * (val[~far] - truth[~far]) <= 1e-5 * H)
    assert np.mean(np.abs(val[~far] - truth[~far]) < 0.05 * H) > 0.9


def test_open_close_and_empty(sphere):
    # Two offsets, each re-distancing a trilinear zero set h / (4 R) = 0.005 voxel inside
    # the sphere it samples: the errors add up.
    opened = open_(sphere, 3 * H)
    err, missing, extra = band_errors(opened, sphere_sd, lo=np.full(3, -1.2), hi=np.full(3, 1.2), tol=0.02)
    assert err < 0.02 and missing == 0 and extra == 0
    assert [e["op"] for e in history_of(opened)] == ["open"]
    closed = close(sphere, 3 * H)
    err, _, _ = band_errors(closed, sphere_sd, lo=np.full(3, -1.2), hi=np.full(3, 1.2))
    assert err < 0.02
    with pytest.raises(InvalidInputError, match="empty"):
        offset(sphere, -1.5)
    with pytest.raises(InvalidInputError, match="finite"):
        offset(sphere, float("nan"))
    with pytest.raises(InvalidInputError, match=">= 0"):
        open_(sphere, -H)


# -- CLI ---------------------------------------------------------------------------------
@pytest.fixture
def small_file(tmp_path):
    from distmap.formats.grid import GridSet
    from distmap.formats.vdb import write

    g = implicit_to_sdf(Sphere(0.5), voxel_size=0.05)
    write(tmp_path / "s.vdb", GridSet([g]))
    return tmp_path / "s.vdb"


@pytest.mark.parametrize("flag, value, radius", [("--distance", 0.1, 0.6), ("--distance", -0.1, 0.4),
                                                 ("--open", 0.1, 0.5), ("--close", 0.1, 0.5)])
def test_cli_offset_modes(small_file, tmp_path, capsys, flag, value, radius):
    import json

    from distmap.cli import main
    from distmap.converters.dispatch import read_path

    out = tmp_path / "o.npz"
    assert main(["offset", str(small_file), flag, str(value), "-o", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["op"] == {"--distance": "offset", "--open": "open", "--close": "close"}[flag]
    g = read_path(out).surface
    ijk, v = g.active_ijk()
    err = np.abs(v - sphere_sd(g.transform.index_to_world(ijk), radius)).max() / g.voxel_size
    assert err < 0.1  # a 10-voxel sphere: its trilinear zero set is a few hundredths of a voxel off


def test_cli_offset_bad_input_exit_2(small_file, tmp_path, capsys):
    from distmap.cli import main

    out = tmp_path / "o.vdb"
    assert main(["offset", str(small_file), "--distance", "-2", "-o", str(out)]) == 2
    assert "empty" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit):
        main(["offset", str(small_file), "--distance", "1", "--open", "1", "-o", str(out)])
    assert not out.exists()


def _shifted(grid, s, box):
    """``grid`` moved by the whole voxels ``s`` (values and active states at ``ijk + s``),
    re-blocked: leaf boundaries fall elsewhere on the shape."""
    lo, hi = box
    lo = lo - 2
    shape = tuple(int(x) for x in hi - lo + 3)
    ijk, _ = grid.active_ijk()
    act = np.zeros(shape, bool)
    act[tuple((ijk - lo).T)] = True
    return Grid.from_dense(grid.to_dense(lo, shape), transform=grid.transform, background=grid.background,
                           ijk_min=lo + np.asarray(s), active=act, name=grid.name)


@pytest.mark.parametrize("s", [(3, 5, 1), (1, 7, 4)], ids=["3-5-1", "1-7-4"])
def test_band_extension_does_not_see_leaf_boundaries(s):
    # The closest-point extension beyond the band reads each voxel's 26 neighbours through
    # a table of each leaf's neighbour leaves: moved by whole voxels that are not whole
    # leaves, the same shape gives the same values (to float32 rounding of the index
    # coordinates), though it moves 8k of 21k voxels by up to 0.65 voxel.
    v, f = l_prism()
    h = 0.04
    g = mesh_to_sdf(v, f, voxel_size=h).grid
    wide = redistance(g, half_width=6.0, assume_distance=True)
    ref = _extend(g, wide)
    ijk, val = ref.active_ijk()
    moved = np.abs(wide.values_at_ijk(ijk) - val)
    assert moved.max() > 0.3 * h and np.count_nonzero(moved > 1e-3 * h) > 1000
    box = wide.bbox_index
    out = _extend(_shifted(g, s, box), _shifted(wide, s, box))
    assert out.active_voxels == ref.active_voxels
    assert np.abs(out.values_at_ijk(ijk + np.asarray(s)) - val).max() < 1e-5 * h
