"""NanoVDB export: checked by real NanoVDB code (warp's loader and validator on the CPU,
OpenVDB's vdb_tool as a writer for our reader) and by round trips through our reader."""

from __future__ import annotations

import shutil
import struct
import subprocess

import numpy as np
import pytest
from conftest import dense_sphere_grid

from distmap.errors import FormatError, InvalidInputError
from distmap.formats import nvdb
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import Transform


def _tiled_grid(dtype="float32") -> Grid:
    """A sphere plus tiles at all three levels, active and inactive, away from the leaves."""
    s = dense_sphere_grid(radius=0.8, voxel_size=0.1, center=(0.05, -0.3, 0.2), dtype=dtype)
    return s.replace(
        tile_origins=[[64, 64, 64], [72, 64, 64], [128 * 3, 0, 0], [128 * 5, 128, 0], [8192, 0, 0], [-8192, 4096, 0]],
        tile_levels=[1, 1, 2, 2, 3, 3],
        tile_values=[-0.3, 0.25, -0.3, 0.125, 0.5, -0.3],
        tile_active=[False, True, False, True, True, False],
        metadata={"distmap_source": "test"},
    )


def _rotated_grid() -> Grid:
    """Tilted, anisotropic voxels (a scan's affine) with a translation."""
    rng = np.random.default_rng(7)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q @ np.diag([0.1, 0.15, 0.2])
    m[:3, 3] = [1.5, -2.0, 0.25]
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    return g.replace(transform=Transform(m))


def _random_ijk(grid: Grid, n: int, seed: int, pad: int = 12) -> np.ndarray:
    lo, hi = grid.bbox_index
    rng = np.random.default_rng(seed)
    return rng.integers(lo - pad, hi + pad + 1, size=(n, 3))


@pytest.fixture(scope="module")
def warp_reader():
    """Load a .nvdb with warp (which validates the whole tree) and look values up on the CPU."""
    wp = pytest.importorskip("warp")
    wp.config.quiet = True
    wp.init()

    @wp.kernel
    def _lookup(vid: wp.uint64, ijk: wp.array(dtype=wp.vec3i), out: wp.array(dtype=wp.float32)):
        t = wp.tid()
        p = ijk[t]
        out[t] = wp.volume_lookup_f(vid, p[0], p[1], p[2])

    @wp.kernel
    def _sample(vid: wp.uint64, xyz: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.float32),
                uvw_out: wp.array(dtype=wp.vec3)):
        t = wp.tid()
        uvw = wp.volume_world_to_index(vid, xyz[t])
        uvw_out[t] = uvw
        out[t] = wp.volume_sample_f(vid, uvw, wp.Volume.LINEAR)

    class Reader:
        def load(self, path):
            with open(path, "rb") as fh:
                return wp.Volume.load_from_nvdb(fh, device="cpu")

        def lookup(self, vol, ijk):
            a = wp.array(np.asarray(ijk, np.int32), dtype=wp.vec3i, device="cpu")
            out = wp.zeros(len(ijk), dtype=wp.float32, device="cpu")
            wp.launch(_lookup, dim=len(ijk), inputs=[vol.id, a, out], device="cpu")
            return out.numpy()

        def sample(self, vol, xyz):
            a = wp.array(np.asarray(xyz, np.float32), dtype=wp.vec3, device="cpu")
            out = wp.zeros(len(xyz), dtype=wp.float32, device="cpu")
            uvw = wp.zeros(len(xyz), dtype=wp.vec3, device="cpu")
            wp.launch(_sample, dim=len(xyz), inputs=[vol.id, a, out, uvw], device="cpu")
            return out.numpy(), uvw.numpy()

        def voxels(self, vol):
            return vol.get_voxels().numpy()

    return Reader()


@pytest.mark.parametrize("make", [_tiled_grid, _rotated_grid, lambda: dense_sphere_grid(radius=0.5, voxel_size=0.05)],
                         ids=["tiles-all-levels", "rotated-anisotropic", "small-sphere"])
def test_warp_reads_every_value(tmp_path, warp_reader, make):
    g = make()
    path = tmp_path / "g.nvdb"
    nvdb.write(path, g)
    vol = warp_reader.load(path)
    info = vol.get_grid_info()
    assert (info.name, info.type_str, info.grid_count) == ("surface", "float", 1)
    # Every allocated voxel is one of our leaf voxels, and the other way round.
    ours = (g.leaf_origins[:, None, :] + np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1)
            .reshape(1, 512, 3)).reshape(-1, 3)
    theirs = warp_reader.voxels(vol)
    assert len(theirs) == len(ours)
    assert set(map(tuple, theirs.tolist())) == set(map(tuple, ours.tolist()))
    # Values at leaf voxels, tiles and empty space, bit for bit.
    ijk = np.concatenate([ours[::7], _random_ijk(g, 4000, 1)])
    if g.tile_count:
        ijk = np.concatenate([ijk, g.tile_origins, g.tile_origins + 3])
    np.testing.assert_array_equal(warp_reader.lookup(vol, ijk), g.values_at_ijk(ijk).astype(np.float32))


@pytest.mark.parametrize("make", [_rotated_grid, _tiled_grid], ids=["rotated-anisotropic", "tiles"])
def test_warp_transform_and_trilinear_match(tmp_path, warp_reader, make):
    g = make()
    path = tmp_path / "g.nvdb"
    nvdb.write(path, g)
    vol = warp_reader.load(path)
    rng = np.random.default_rng(3)
    lo, hi = g.bbox_world
    xyz = rng.uniform(lo, hi, size=(3000, 3))
    values, uvw = warp_reader.sample(vol, xyz)
    np.testing.assert_allclose(uvw, g.transform.world_to_index(xyz), atol=2e-3)
    # warp maps world to index in float32; compare at its own index points.
    np.testing.assert_allclose(values, g.sample_index(uvw.astype(np.float64)), atol=1e-5)


def test_warp_reads_several_grids_and_double(tmp_path, warp_reader):
    s = dense_sphere_grid(radius=0.6, voxel_size=0.1)
    fog = s.replace(name="density", grid_class=GridClass.FOG_VOLUME, background=0.0,
                    leaf_values=np.clip(-s.leaf_values / 0.3, 0, 1).astype(np.float32))
    d = dense_sphere_grid(radius=0.6, voxel_size=0.1, dtype="float64").replace(name="surface_f64")
    path = tmp_path / "multi.nvdb"
    nvdb.write(path, GridSet([s, fog, d]))
    first = warp_reader.load(path)
    second = first.load_next_grid()
    third = second.load_next_grid()
    got = [(v.get_grid_info().name, v.get_grid_info().type_str, v.get_grid_info().grid_index) for v in (first, second, third)]
    assert got == [("surface", "float", 0), ("density", "float", 1), ("surface_f64", "double", 2)]
    ijk = _random_ijk(fog, 2000, 5)
    np.testing.assert_array_equal(warp_reader.lookup(second, ijk), fog.values_at_ijk(ijk).astype(np.float32))


@pytest.mark.parametrize("codec", ["none", "zip", "blosc"], ids=["none", "zip", "blosc"])
def test_codecs_load_in_warp_and_round_trip(tmp_path, warp_reader, codec):
    g = _tiled_grid()
    path = tmp_path / f"g_{codec}.nvdb"
    nvdb.write(path, g, compression=codec)
    vol = warp_reader.load(path)
    ijk = _random_ijk(g, 1000, 2)
    np.testing.assert_array_equal(warp_reader.lookup(vol, ijk), g.values_at_ijk(ijk).astype(np.float32))
    r = nvdb.read(path).grids[0]
    np.testing.assert_array_equal(r.values_at_ijk(ijk), g.values_at_ijk(ijk))
    raw = tmp_path / "raw.nvdb"
    nvdb.write(raw, g)
    assert (path.stat().st_size < raw.stat().st_size / 10) == (codec != "none")


def test_empty_grid_loads(tmp_path, warp_reader):
    g = Grid(np.zeros((0, 3)), np.zeros((0, 8, 8, 8), np.float32), transform=Transform.uniform(0.5), background=1.5)
    path = tmp_path / "empty.nvdb"
    nvdb.write(path, g)
    vol = warp_reader.load(path)
    assert warp_reader.lookup(vol, [[0, 0, 0], [100, -5, 3]]).tolist() == [1.5, 1.5]
    assert nvdb.read(path).grids[0].leaf_count == 0


@pytest.mark.parametrize("dtype", ["float32", "float64"], ids=["float", "double"])
def test_round_trip_values_states_header(tmp_path, dtype):
    g = _tiled_grid(dtype)
    path = tmp_path / "g.nvdb"
    nvdb.write(path, g)
    r = nvdb.read(path).grids[0]
    assert (r.name, r.grid_class, r.dtype, r.background, r.transform) == (g.name, g.grid_class, g.dtype, g.background,
                                                                          g.transform)
    assert r.active_voxels == g.active_voxels
    np.testing.assert_array_equal(r.leaf_origins, g.leaf_origins)
    np.testing.assert_array_equal(r.leaf_values, g.leaf_values)
    np.testing.assert_array_equal(r.leaf_active, g.leaf_active)
    ijk = np.concatenate([_random_ijk(g, 3000, 4), g.tile_origins + 1])
    np.testing.assert_array_equal(r.values_at_ijk(ijk), g.values_at_ijk(ijk))
    np.testing.assert_array_equal(r.is_active_ijk(ijk), g.is_active_ijk(ijk))


def test_file_metadata_and_node_stats(tmp_path):
    g = _tiled_grid()
    path = tmp_path / "g.nvdb"
    nvdb.write(path, g)
    raw = path.read_bytes()
    magic, version, count, codec = struct.unpack_from("<QIHH", raw, 0)
    assert (magic, version >> 21, count, codec) == (nvdb.MAGIC_NUMB, 32, 1, 0)
    grid_size, file_size, key, voxels, gtype, gclass = struct.unpack_from("<QQQQII", raw, 16)
    assert (grid_size, file_size, voxels, gtype, gclass) == (len(raw) - 16 - 176 - 8, grid_size, g.active_voxels, 1, 1)
    assert key == nvdb._string_hash("surface")
    # Root statistics: min/max/average over active voxels, tiles weighted by their voxels.
    root = 672 + 64
    bbox = struct.unpack_from("<6i", raw, 16 + 176 + 8 + root)
    bg, vmin, vmax, avg = struct.unpack_from("<4f", raw, 16 + 176 + 8 + root + 28)
    lo, hi = g.bbox_index
    assert list(bbox) == lo.tolist() + hi.tolist()
    assert (bg, vmin, vmax) == pytest.approx((0.3, *g.value_range))
    ijk, v = g.active_ijk()
    act = g.tile_active
    spans = np.array([0, 8, 128, 4096], np.float64)[g.tile_levels[act]] ** 3
    expect = (v.astype(np.float64).sum() + (g.tile_values[act] * spans).sum()) / (len(v) + spans.sum())
    assert avg == pytest.approx(expect, rel=1e-5)


def test_string_hash_matches_nanovdb():
    # nameKey that OpenVDB 10's NanoVDB writer (vdb_tool) stored for a grid named "sphere".
    assert nvdb._string_hash("sphere") == 157553053337
    assert nvdb._string_hash("") == 0


@pytest.mark.skipif(shutil.which("vdb_tool") is None, reason="vdb_tool (OpenVDB) not installed")
def test_reads_nanovdb_written_by_openvdb(tmp_path):
    path = tmp_path / "sphere.nvdb"
    subprocess.run(["vdb_tool", "-sphere", "r=1.0", "d=32", "-write", str(path)], check=True, capture_output=True)
    g = nvdb.read(path).grids[0]
    assert (g.name, g.grid_class) == ("sphere", GridClass.LEVEL_SET)
    ijk, v = g.active_ijk()
    xyz = g.transform.index_to_world(ijk)
    assert len(v) > 1000
    np.testing.assert_allclose(v, np.linalg.norm(xyz, axis=1) - 1.0, atol=1e-5)


def test_bad_options_write_nothing(tmp_path):
    g = dense_sphere_grid(radius=0.5, voxel_size=0.1)
    path = tmp_path / "x.nvdb"
    with pytest.raises(InvalidInputError, match="compression must be one of none, zip, blosc"):
        nvdb.write(path, g, compression="lzma")
    with pytest.raises(InvalidInputError, match="shorter than 256 bytes"):
        nvdb.write(path, g.replace(name="n" * 300))
    with pytest.raises(InvalidInputError, match="at least one grid"):
        nvdb.write(path, GridSet([]))
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_old_file(tmp_path, monkeypatch):
    g = dense_sphere_grid(radius=0.5, voxel_size=0.1)
    path = tmp_path / "x.nvdb"
    nvdb.write(path, g)
    before = path.read_bytes()

    def boom(data, codec):
        raise OSError("disk full")

    monkeypatch.setattr(nvdb, "_compress", boom)
    with pytest.raises(OSError, match="disk full"):
        nvdb.write(path, g.replace(background=0.2))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.nvdb"]


@pytest.mark.parametrize("cut", [10, 100, 400, -100], ids=["header", "metadata", "grid", "tail"])
def test_truncated_file_is_format_error(tmp_path, cut):
    path = tmp_path / "g.nvdb"
    nvdb.write(path, dense_sphere_grid(radius=0.5, voxel_size=0.1))
    raw = path.read_bytes()
    path.write_bytes(raw[:cut])
    with pytest.raises(FormatError, match="truncated|not a NanoVDB"):
        nvdb.read(path)


def test_not_nanovdb_is_format_error(tmp_path):
    path = tmp_path / "g.nvdb"
    path.write_bytes(b"OpenVDB!" + bytes(200))
    with pytest.raises(FormatError, match="not a NanoVDB file"):
        nvdb.read(path)


def test_nvdb_refuses_non_finite_values(tmp_path):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1, half_width=3.0)
    v = g.leaf_values.copy()
    v.reshape(-1)[[5, 700]] = [np.nan, -np.inf]
    path = tmp_path / "nan.nvdb"
    with np.errstate(invalid="ignore"):  # the writer's statistics meet the NaN
        nvdb.write(path, GridSet([g.replace(leaf_values=v)]))
    with pytest.raises(FormatError, match=r"nan\.nvdb: grid 'surface' holds 2 non-finite value"):
        nvdb.read(path)
