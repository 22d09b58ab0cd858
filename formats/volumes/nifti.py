"""NIfTI-1/2 volumes (``.nii``, ``.nii.gz``), read with nibabel."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from distmap._deps import optional_import
from distmap.errors import FormatError, UnsupportedFormatError
from distmap.formats._safe_io import check_payload
from distmap.formats.volumes.volume import Volume, _check_dtype, _prod


__all__ = ["read_nifti"]


def read_nifti(path) -> Volume:
    """Read a NIfTI-1/2 file (``.nii``, ``.nii.gz``) with nibabel.

    The affine is nibabel's best affine (sform, else qform, else the pixdims), in
    RAS millimetres; a trailing singleton time axis is dropped; the scale slope and
    intercept are applied in float32 (never a float64 copy).
    """
    p = Path(path)
    nib = optional_import("nibabel", extra="scan")
    try:
        img = nib.load(str(p))
    except (nib.filebasedimages.ImageFileError, OSError, EOFError, ValueError, zlib.error,
            nib.spatialimages.HeaderDataError) as exc:
        raise FormatError(f"{p}: not a readable NIfTI file ({exc})") from exc
    hdr = img.header
    shape = img.shape
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) != 3:
        raise UnsupportedFormatError(f"{p}: a {len(img.shape)}-D image {img.shape}; distmap reads 3-D volumes")
    dt = _check_dtype(hdr.get_data_dtype(), p)
    # The header's size against the file (a .nii.gz against what its bytes can
    # inflate to) and the memory limit, before nibabel allocates it.
    need = int(hdr.get_data_offset()) + _prod(img.shape) * dt.itemsize
    gz = p.name.lower().endswith(".gz")
    check_payload(p, need, available=p.stat().st_size, compressed=gz, what="NIfTI data",
                  claim=f"{'x'.join(str(int(s)) for s in img.shape)} {dt}")
    try:
        raw = np.asarray(img.dataobj.get_unscaled()).reshape(shape, order="F")
    except (OSError, EOFError, ValueError, zlib.error) as exc:
        raise FormatError(f"{p}: truncated or corrupt NIfTI data ({exc})") from exc
    # nibabel moves scl_slope/scl_inter from the header onto the array proxy on load.
    slope = float(getattr(img.dataobj, "slope", 1.0))
    inter = float(getattr(img.dataobj, "inter", 0.0))
    if slope != 1.0 or inter != 0.0:
        raw = raw.astype(np.float32) * np.float32(slope) + np.float32(inter)
    try:
        units = hdr.get_xyzt_units()[0]
        affine = np.array(img.affine, dtype=np.float64)
    except (KeyError, ValueError, TypeError, IndexError, np.linalg.LinAlgError) as exc:
        raise FormatError(f"{p}: corrupt NIfTI header: bad units or orientation ({type(exc).__name__}: {exc})") \
            from exc
    scale = {"meter": 1000.0, "mm": 1.0, "micron": 1e-3}.get(units, 1.0)
    affine[:3, :] *= scale
    meta = {
        "space": "RAS",
        "spatial_units": "mm",
        "nifti_units": str(units),
        "sform_code": int(hdr["sform_code"]) if "sform_code" in hdr else 0,
        "qform_code": int(hdr["qform_code"]) if "qform_code" in hdr else 0,
    }
    return Volume(raw, affine, source=str(p), format="nifti", metadata=meta)
