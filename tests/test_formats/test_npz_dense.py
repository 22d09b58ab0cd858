"""distmap .npz round trips and dense NRRD/NIfTI export."""

from __future__ import annotations

import gzip
import zipfile

import numpy as np
import pytest
from conftest import dense_sphere_grid

from distmap.errors import FormatError, ResourceLimitError
from distmap.formats import dense, npz
from distmap.formats.grid import GridClass, GridSet


@pytest.fixture(scope="module")
def grids():
    s = dense_sphere_grid(radius=0.8, voxel_size=0.05, center=(0.1, 0.0, -0.05))
    d64 = dense_sphere_grid(radius=0.5, voxel_size=0.05, dtype="float64").replace(
        name="double", metadata={"source": "test", "n": 3, "scale": 0.5, "flag": True, "v": (1.0, 2.0, 3.0)}
    )
    fog = s.replace(name="density", grid_class=GridClass.FOG_VOLUME, background=0.0)
    return GridSet([s, d64, fog], metadata={"creator": "test"})


@pytest.mark.parametrize("compress", [True, False], ids=["deflate", "stored"])
def test_npz_round_trip_is_bit_identical(tmp_path, grids, compress):
    path = tmp_path / "g.npz"
    npz.write(path, grids, compress=compress)
    back = npz.read(path)
    assert list(back) == list(grids)
    for name in grids:
        assert back[name].equals(grids[name]), name
    assert back["double"].metadata["v"] == [1.0, 2.0, 3.0]
    assert back.metadata["creator"] == "test"


def test_npz_refuses_corrupt_and_foreign_files(tmp_path, grids):
    good = tmp_path / "g.npz"
    npz.write(good, grids)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(FormatError, match="cut.npz: corrupt or truncated"):
        npz.read(cut)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(FormatError, match="not a distmap .npz"):
        npz.read(other)
    with zipfile.ZipFile(tmp_path / "v.npz", "w") as z:
        z.writestr("header.json.npy", b"garbage")
    with pytest.raises(FormatError, match="v.npz"):
        npz.read(tmp_path / "v.npz")


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(Exception, match="Grid"):
        npz.write(tmp_path / "x.npz", [object()])
    assert list(tmp_path.iterdir()) == []


def _read_nrrd(path):
    raw = path.read_bytes()
    head, payload = raw.split(b"\n\n", 1)
    fields = dict(line.split(": ", 1) for line in head.decode().splitlines()[1:] if ": " in line)
    sizes = tuple(int(s) for s in fields["sizes"].split())
    data = np.frombuffer(gzip.decompress(payload), dtype="<f4").reshape(sizes, order="F")
    dirs = [tuple(float(v) for v in d.strip("()").split(",")) for d in fields["space directions"].split()]
    origin = np.array([float(v) for v in fields["space origin"].strip("()").split(",")])
    return data, np.array(dirs).T, origin


def test_nrrd_export_places_values_in_world(tmp_path, grids):
    g = grids["surface"]
    dense.write_nrrd(tmp_path / "s.nrrd", grids)
    data, dirs, origin = _read_nrrd(tmp_path / "s.nrrd")
    lo, hi = g.bbox_index
    assert data.shape == tuple(hi - lo + 3)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, data.shape, size=(500, 3))
    world = idx @ dirs.T + origin
    np.testing.assert_array_equal(data[tuple(idx.T)], g.sample_nearest(world).astype(np.float32))


def test_nifti_export_affine(tmp_path, grids):
    nib = pytest.importorskip("nibabel")
    g = grids["surface"]
    dense.write_nifti(tmp_path / "s.nii.gz", grids)
    img = nib.load(tmp_path / "s.nii.gz")
    data = np.asarray(img.dataobj)
    idx = np.random.default_rng(1).integers(0, data.shape, size=(300, 3))
    world = nib.affines.apply_affine(img.affine, idx)
    np.testing.assert_array_equal(data[tuple(idx.T)], g.sample_nearest(world).astype(np.float32))


def test_dense_export_refuses_large_regions_with_size(tmp_path, grids):
    with pytest.raises(ResourceLimitError, match=r"needs .* MiB, over the limit"):
        dense.write_nrrd(tmp_path / "big.nrrd", grids, limit_bytes=1000)
    assert not (tmp_path / "big.nrrd").exists()


@pytest.mark.parametrize("where", ["leaf", "tile"])
def test_npz_refuses_non_finite_values(tmp_path, where):
    # (the .vdb reader refuses them too: one NaN by a surface poisons every distance,
    # normal and ray step around it, in every command that reads the grid)
    from distmap.converters.implicit import Sphere, implicit_to_sdf

    g = implicit_to_sdf(Sphere(1.0), voxel_size=0.05)  # inside tiles too
    if where == "leaf":
        v = g.leaf_values.copy()
        v.reshape(-1)[17] = np.nan
        g = g.replace(leaf_values=v)
    else:
        assert g.tile_count > 0
        t = g.tile_values.copy()
        t[0] = np.inf
        g = g.replace(tile_values=t)
    path = tmp_path / "nan.npz"
    npz.write(path, GridSet([g]))
    with pytest.raises(FormatError, match=r"nan\.npz: grid 'surface' holds 1 non-finite value"):
        npz.read(path)
