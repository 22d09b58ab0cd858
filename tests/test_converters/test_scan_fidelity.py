"""The default scan route keeps the data's iso-surface.

Fidelity: ``|phi|`` (trilinear, output voxels) at the vertices of a marching-cubes
surface of the raw volume placed by the file's affine, and the surface components
(larger than two voxels) of that raw surface that the zero set lost
(:func:`scan_phantoms.fidelity`). Before the raw-preserving default, sigma 1 gave
medians of 0.11-0.64 voxel and p95 up to the band's edge on these scans, and lost
every thin tube and sheet below.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from distmap.converters import scan
from distmap.formats.volumes import Volume, read_volume

_spec = importlib.util.spec_from_file_location("scan_phantoms", Path(__file__).with_name("scan_phantoms.py"))
ph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ph)

pytest.importorskip("skimage")

#: Real CT and MRI volumes (shared/data/scans), converted at their Otsu iso-value.
SCANS = ["HeadMRVolume/HeadMRVolume.mhd", "avg152T1_RL_nifti.nii.gz", "CT_pitch.nii.gz",
         "headsq_quarter/quarter.nhdr"]


@pytest.mark.parametrize("rel", SCANS, ids=[s.split("/")[0] for s in SCANS])
def test_default_keeps_the_raw_iso_surface_of_real_scans(data_dir, rel):
    vol = read_volume(data_dir / "scans" / rel)
    iso = scan.otsu_threshold(vol.data)
    g = scan.scan_to_sdf(vol, iso=iso, keep_density=False)["surface"]
    fid = ph.fidelity(g, vol, iso)
    assert fid["median"] <= 0.05 and fid["p95"] <= 0.5, fid
    assert fid["components"] > 0 and fid["lost"] == 0, fid
    m = g.metadata
    assert m["smoothing"] == "raw-preserving" and 0 < m["blend_lo_voxels"] < m["blend_hi_voxels"]
    assert m["noise"] > 0 and m["sigma_voxels"] == (1.0, 1.0, 1.0)


@pytest.fixture(scope="module", params=[0.0, 0.05], ids=["clean", "noise5pct"])
def thin(request):
    return Volume(ph.thin_structures(noise=request.param, seed=3), np.eye(4))


def test_thin_tubes_and_sheets_survive_the_default(thin):
    """Tubes 0.6-1.5 voxels across and sheets 0.5-1 voxel thick: sigma 1 erases them
    (or the whole surface), the default keeps every raw component."""
    g = scan.scan_to_sdf(thin, iso=0.5, keep_density=False)["surface"]
    fid = ph.fidelity(g, thin, 0.5)
    assert fid["components"] >= 7 and fid["lost"] == 0, fid
    assert fid["median"] <= 0.05 and fid["p95"] <= 0.5, fid
    half = scan.scan_to_sdf(thin, iso=0.5, sigma=0.5, keep_density=False)["surface"]
    assert ph.fidelity(half, thin, 0.5)["lost"] > 0  # what the old filter did


def _sphere(noise):
    c = np.array([24.3, 23.7, 24.1])
    f = ph.ellipsoid_density((48, 48, 48), np.eye(4), c, (16, 16, 16))
    if noise:
        f = f + np.random.default_rng(0).normal(0, noise, f.shape)
    p, n = ph.ellipsoid_truth(c, (16, 16, 16), 3000)
    return Volume(f, np.eye(4)), p, n


def test_sphere_normals_stay_smooth_without_and_with_noise():
    """Radius-16 sphere: at most 0.3 degrees mean normal error without noise; with
    5 % noise no worse than sigma 1 (the old default)."""
    vol, p, n = _sphere(0.0)
    g = scan.scan_to_sdf(vol, iso=0.5, keep_density=False)["surface"]
    assert np.nanmean(ph.surface_errors(g, p, n)[1]) <= 0.3
    vol, p, n = _sphere(0.05)
    new = np.nanmean(ph.surface_errors(scan.scan_to_sdf(vol, iso=0.5, keep_density=False)["surface"], p, n)[1])
    old = np.nanmean(ph.surface_errors(scan.scan_to_sdf(vol, iso=0.5, sigma=1, keep_density=False)["surface"],
                                       p, n)[1])
    assert new <= old * (1 + 1e-3)


def test_noise_estimate_tracks_added_noise():
    vol, _, _ = _sphere(0.05)
    noise, jitter = scan.surface_noise(vol.data, 0.5)
    assert 0.04 < noise < 0.06 and jitter > 0
    assert scan.surface_noise(np.zeros((8, 8, 8)), 0.5) == (0.0, 0.0)


def test_slabs_give_the_same_grid_bit_for_bit_with_the_blend(data_dir):
    vol = read_volume(data_dir / "scans" / "HeadMRVolume" / "HeadMRVolume.mhd")
    a = scan.scan_to_sdf(vol, iso=41, keep_density=False)["surface"]
    b = scan.scan_to_sdf(vol, iso=41, keep_density=False, slab_memory=2**20)["surface"]
    assert a.equals(b)
