"""Regenerate ``phantom_ct.nii.gz``: a small synthetic CT head phantom for the scan demo.

72 x 64 x 44 voxels of 1 x 1 x 1.5 mm, int16 Hounsfield units: air (-1000), soft
tissue (40) inside a bone shell (1200, an ellipsoidal "skull") with a
dense inclusion (800). The shell is 5 mm thick: 3.3 slices, so a one-voxel
pre-filter keeps its full contrast. Partial-volume edges, a Gaussian point-spread of 0.6 voxel
and +-8 HU noise (seeded). Each face is found at its mid-level: ``--iso 620`` the
inner bone face, ``--iso 100`` the outer one; Otsu (``--iso auto``) picks about -350 HU.

Run: ``.venv/bin/python samples/make_phantom_ct.py`` (writes next to this file).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location(
    "scan_phantoms", HERE.parent / "tests/test_converters/scan_phantoms.py")
ph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ph)


def main() -> None:
    shape = (72, 64, 44)
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    affine[:3, 3] = [-35.5, -31.5, -32.25]  # centred on the world origin
    c = np.zeros(3)
    outer = ph.ellipsoid_density(shape, affine, c, (31, 27, 28), k=6)
    inner = ph.ellipsoid_density(shape, affine, c, (26, 22, 23), k=6)
    blob = ph.ellipsoid_density(shape, affine, (8.0, -6.0, 5.0), (5, 5, 5), k=6)
    hu = -1000 + outer * 1040  # soft tissue inside the outer surface
    hu += (outer - inner) * 1160  # the shell is bone
    hu += blob * 760
    hu = ndimage.gaussian_filter(hu, 0.6, mode="nearest")
    hu += np.random.default_rng(0).normal(0, 8, shape)
    img = nib.Nifti1Image(np.round(hu).astype(np.int16), affine)
    img.header.set_xyzt_units("mm")
    nib.save(img, HERE / "phantom_ct.nii.gz")


if __name__ == "__main__":
    main()
