"""distmap segment: pieces of the interior, each a complete level set of its own surface."""

import json
import shutil
import subprocess

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters.dispatch import read_path, write_path
from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridSet
from distmap.formats.transform import Transform
from distmap.levelset.fog import to_fog
from distmap.levelset.segment import segment

needs_vdb_tool = pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool (OpenVDB) not installed")

H, HW = 0.05, 3.0


def _two_spheres(gap_voxels=1.5):
    """Spheres of radii 0.5 and 0.4, ``gap_voxels`` apart: the exact union SDF (min of
    the two distances, exact for disjoint spheres) and each sphere's own distance."""
    ca = np.array([-(0.5 + gap_voxels * H / 2), 0.0, 0.0])
    cb = np.array([0.4 + gap_voxels * H / 2, 0.1, 0.0])
    n = 40
    idx = np.arange(-n, n + 1)
    p = np.stack(np.meshgrid(idx * H, idx * H, idx * H, indexing="ij"), -1)
    da = np.linalg.norm(p - ca, axis=-1) - 0.5
    db = np.linalg.norm(p - cb, axis=-1) - 0.4
    g = Grid.from_dense(np.minimum(da, db).astype(np.float32), transform=Transform.uniform(H),
                        background=HW * H, ijk_min=(-n, -n, -n))
    return g, da, db, n


def test_two_close_spheres_each_piece_is_its_own_level_set():
    g, da, db, n = _two_spheres()
    pieces = segment(g)
    assert [p.name for p in pieces] == ["surface_0", "surface_1"]
    assert pieces.interior_voxels[0] > pieces.interior_voxels[1]  # largest first
    assert pieces.revalued_voxels > 0
    bg = g.background
    box = np.argwhere(np.ones(da.shape, bool)) - n
    for piece, truth in zip(pieces, (da, db)):
        ijk, v = piece.active_ijk()
        t = truth[tuple((ijk + n).T)]
        # The distance to this piece's own surface, in the gap too (the input holds the
        # distance to the nearer sphere there: up to a voxel and a half less). The
        # re-valued voxels hold the distance to the trilinear zero set, which lies
        # within 0.03 voxel of the sphere at 8-10 voxels radius.
        assert np.abs(v - t).max() < 0.05 * H
        assert np.abs(t).max() < bg + 0.05 * H
        # Complete band: every voxel within the half-width of this sphere is active.
        want = np.argwhere(np.abs(truth) < bg - 0.05 * H) - n
        assert piece.is_active_ijk(want).all()
        # Signs: inside this sphere only (the other sphere is outside).
        allv = piece.values_at_ijk(box).reshape(truth.shape)
        assert np.array_equal(allv < 0, truth < 0)


def test_segment_of_one_body_with_a_cavity_is_one_piece():
    # A spherical shell: one body, two surfaces (OpenVDB's segmentSDF, splitting
    # surfaces, gives two; this splits interiors).
    n = 24
    idx = np.arange(-n, n + 1) * H
    r = np.linalg.norm(np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1), axis=-1)
    phi = np.abs(r - 0.8) - 0.2
    g = Grid.from_dense(phi.astype(np.float32), transform=Transform.uniform(H), background=HW * H,
                        ijk_min=(-n, -n, -n))
    pieces = segment(g)
    assert len(pieces) == 1 and pieces.revalued_voxels == 0
    ijk, v = pieces[0].active_ijk()
    np.testing.assert_array_equal(v, g.values_at_ijk(ijk).astype(np.float32))
    assert pieces[0].active_voxels == g.active_voxels


@pytest.mark.openvdb
@needs_vdb_tool
def test_pieces_and_voxels_against_vdb_tool_segment(tmp_path):
    # A large sphere with interior tiles and a small one: vdb_tool builds both, unites
    # them, and segments the union; the pieces agree with ours.
    subprocess.run(["vdb_tool", "-sphere", "voxel=0.04", "radius=1", "-sphere", "voxel=0.04", "radius=0.3",
                    "center=(1.5,0,0)", "-union", "-write", "u.vdb", "-read", "u.vdb", "-segment",
                    "-write", "s.vdb"], cwd=tmp_path, check=True, capture_output=True, timeout=120)
    grid = read_path(tmp_path / "u.vdb").grids[0]
    assert grid.tile_count > 0
    theirs = read_path(tmp_path / "s.vdb").grids
    ours = segment(grid)
    assert len(ours) == len(theirs) == 2
    h, bg = grid.voxel_size, grid.background
    own = [lambda x: np.linalg.norm(x, axis=1) - 1.0,
           lambda x: np.linalg.norm(x - [1.5, 0.0, 0.0], axis=1) - 0.3]
    for piece, dist in zip(ours, own):
        oi, ov = piece.active_ijk()
        mine = {tuple(x) for x in oi.tolist()}
        match = max(theirs, key=lambda t: len(mine & {tuple(x) for x in t.active_ijk()[0].tolist()}))
        ti, tv = match.active_ijk()
        other = {tuple(x) for x in ti.tolist()}
        # Ours is OpenVDB's band less the voxels it copies from the other sphere's side
        # (5 voxels apart, both bands reach into the gap): those lie beyond the
        # half-width of this piece's own surface and hold the other sphere's distance
        assert mine <= other
        extra = np.array(sorted(other - mine), dtype=np.int64).reshape(-1, 3)
        assert len(extra) < 0.05 * len(other)
        d = dist(grid.transform.index_to_world(extra))
        assert np.all(d > bg - 0.05 * h)
        # (or sit on the band's edge, where OpenVDB leaves a voxel at the background active)
        assert np.all((np.abs(match.values_at_ijk(extra) - d) > 0.1 * h) | (d >= bg - 1e-6))
        # Everywhere else the values are OpenVDB's (the input's) to the bit, or, where
        # re-valued, the distance to this piece's own sphere.
        np.testing.assert_allclose(ov, dist(grid.transform.index_to_world(oi)), atol=0.05 * h)
    # The big piece keeps the interior tiles; its interior voxel count is the ball's.
    assert ours[0].tile_count == grid.tile_count
    assert ours.interior_voxels[0] == pytest.approx(4 / 3 * np.pi / 0.04**3, rel=0.01)


def test_segment_refuses_bad_input(tmp_path, capsys):
    g, *_ = _two_spheres()
    with pytest.raises(InvalidInputError, match="not a level set"):
        segment(to_fog(g))
    outside = Grid.from_dense(np.full((8, 8, 8), 0.1, np.float32), voxel_size=0.1, active=np.ones((8, 8, 8), bool))
    with pytest.raises(InvalidInputError, match="no interior"):
        segment(outside)
    path = tmp_path / "out.vdb"
    write_path(path, GridSet([outside]))
    out = tmp_path / "pieces.vdb"
    assert main(["segment", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "no interior" in err
    assert not out.exists()


def test_cli_segment_writes_every_piece(tmp_path, capsys):
    g, *_ = _two_spheres()
    path = tmp_path / "two.vdb"
    write_path(path, GridSet([g], metadata={"scene": "two"}))
    out = tmp_path / "pieces.npz"
    assert main(["segment", str(path), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["pieces"] == 2 and summary["removed"] == ["surface"]
    got = read_path(out)
    assert list(got) == ["surface_0", "surface_1"]
    hist = json.loads(got["surface_1"].metadata["distmap_history"])[-1]
    assert hist == {"op": "segment", "source": "surface", "piece": 1, "pieces": 2,
                    "interior_voxels": summary["interior_voxels"][1]}


def test_segment_joins_tiles_of_every_level():
    # Interior tiles at 8^3, 128^3 and 4096^3, touching or not, and a leaf: the pieces
    # are the face-connected groups, largest first (a root tile is 4096^3 voxels).
    from tests.test_levelset.test_fog import _tile_zoo

    pieces = segment(_tile_zoo())
    assert pieces.interior_voxels == (4096**3, 128**3 + 8**3, 128**3, 8**3, 4 * 64)
    assert [(p.leaf_count, p.tile_count) for p in pieces] == [(0, 1), (0, 2), (0, 1), (0, 1), (1, 0)]


def _roots_oracle(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest node of each node's component, by hooking and pointer jumping in numpy
    (Shiloach and Vishkin, J. Algorithms 3(1), 1982): the numpy reference of union_roots."""
    parent = np.arange(n, dtype=np.int64)
    while a.size:
        pa, pb = parent[a], parent[b]
        differ = pa != pb
        if not differ.any():
            break
        a, b, pa, pb = a[differ], b[differ], pa[differ], pb[differ]
        np.minimum.at(parent, np.maximum(pa, pb), np.minimum(pa, pb))
        while not np.array_equal(parent[parent], parent):
            parent = parent[parent]
    return parent


@pytest.mark.parametrize("n,m,seed", [(1, 0, 0), (50, 20, 1), (2000, 1500, 2), (100_000, 99_000, 3)])
def test_union_roots_against_a_numpy_oracle(n, m, seed):
    from distmap.converters._kernels.components import union_roots

    rng = np.random.default_rng(seed)
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    got = union_roots(n, a, b)
    assert np.array_equal(got, _roots_oracle(n, a, b))
    # Each root is its component's smallest node, and the edges' ends share roots.
    assert np.all(got <= np.arange(n)) and np.array_equal(got[a], got[b])


def test_union_roots_refuses_edges_out_of_range():
    from distmap.converters._kernels.components import union_roots

    with pytest.raises(ValueError, match="out of range"):
        union_roots(3, np.array([0, 3]), np.array([1, 1]))
