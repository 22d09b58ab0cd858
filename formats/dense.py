"""Dense export of a bounded region for medical and scientific tools (NRRD, NIfTI).

Sparse grids become dense arrays only here, and only up to a size limit: the caller
gets :class:`~distmap.errors.ResourceLimitError` with the size the array would have
taken. The region defaults to the active bounding box of the grid, padded by one
voxel so the zero crossing is inside the exported volume. Voxel ``[0, 0, 0]`` of the
array is index ``ijk_min``; the file's affine is the grid's transform shifted by it,
so world positions agree with the ``.vdb``.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np

from distmap._deps import optional_import
from distmap.errors import InvalidInputError
from distmap.formats.atomic import atomic_path
from distmap.formats.grid import DEFAULT_DENSE_LIMIT_BYTES, Grid, as_gridset

__all__ = ["dense_region", "write_nrrd", "write_nifti"]


def _pick(grids, grid: str | None) -> Grid:
    gs = as_gridset(grids)
    if grid is not None:
        return gs[grid]
    if len(gs) == 1:
        return gs.grids[0]
    return gs.surface


def dense_region(
    grid: Grid, *, ijk_min=None, shape=None, pad: int = 1, limit_bytes: int = DEFAULT_DENSE_LIMIT_BYTES
) -> tuple[np.ndarray, np.ndarray]:
    """Dense values of a box of the grid and the (4, 4) affine of that array.

    Parameters
    ----------
    grid : Grid
    ijk_min, shape : (3,) int, optional
        The index box; by default the active bounding box padded by ``pad`` voxels.
    limit_bytes : int
        Refuse arrays larger than this.

    Returns
    -------
    values : (X, Y, Z) ndarray of the grid's dtype
    affine : (4, 4) float64, array index to world

    Raises
    ------
    ResourceLimitError
        If the array would exceed ``limit_bytes`` (the message gives its size).
    InvalidInputError
        If the grid is empty and no box is given.
    """
    if ijk_min is None or shape is None:
        bbox = grid.bbox_index
        if bbox is None:
            raise InvalidInputError(f"grid {grid.name!r} has no active voxels; give ijk_min and shape")
        lo, hi = bbox
        ijk_min = lo - pad if ijk_min is None else np.asarray(ijk_min)
        shape = (hi + pad) - np.asarray(ijk_min) + 1 if shape is None else shape
    lo = np.asarray(ijk_min, dtype=np.int64).reshape(3)
    values = grid.to_dense(lo, shape, limit_bytes=limit_bytes)
    affine = grid.transform.matrix.copy()
    affine[:3, 3] = grid.transform.index_to_world(lo.astype(np.float64))
    return values, affine


def write_nrrd(path, grids, *, grid: str | None = None, ijk_min=None, shape=None,
               limit_bytes: int = DEFAULT_DENSE_LIMIT_BYTES, encoding: str = "gzip") -> None:
    """Write one grid's bounded region as a NRRD file (version 4, attached header).

    The header carries ``space directions`` and ``space origin`` from the transform
    (world units) and key/values ``distmap_name``, ``distmap_class`` and
    ``distmap_background``.

    Parameters
    ----------
    grid : str, optional
        Name of the grid to export (default: the only grid, else ``surface``).
    encoding : {"gzip", "raw"}
    """
    if encoding not in ("gzip", "raw"):
        raise InvalidInputError(f"encoding must be 'gzip' or 'raw', got {encoding!r}")
    g = _pick(grids, grid)
    values, affine = dense_region(g, ijk_min=ijk_min, shape=shape, limit_bytes=limit_bytes)
    # NRRD's fastest axis comes first; our arrays are [x, y, z] C-order, so write the
    # Fortran-order bytes to keep axis 0 = x fastest.
    data = np.asfortranarray(values.astype("<f4" if values.dtype == np.float32 else "<f8"))
    dirs = " ".join("(" + ",".join(repr(float(v)) for v in affine[:3, a]) + ")" for a in range(3))
    origin = "(" + ",".join(repr(float(v)) for v in affine[:3, 3]) + ")"
    header = (
        "NRRD0004\n"
        "# written by distmap\n"
        f"type: {'float' if values.dtype == np.float32 else 'double'}\n"
        "dimension: 3\n"
        "space: 3D-right-handed\n"
        f"sizes: {values.shape[0]} {values.shape[1]} {values.shape[2]}\n"
        f"space directions: {dirs}\n"
        f"space origin: {origin}\n"
        "kinds: domain domain domain\n"
        "endian: little\n"
        f"encoding: {encoding}\n"
        f"distmap_name:={g.name}\n"
        f"distmap_class:={g.grid_class.value}\n"
        f"distmap_background:={g.background!r}\n"
        "\n"
    ).encode("ascii")
    payload = data.tobytes(order="F")
    if encoding == "gzip":
        payload = gzip.compress(payload, compresslevel=6)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(header + payload)


def write_nifti(path, grids, *, grid: str | None = None, ijk_min=None, shape=None,
                limit_bytes: int = DEFAULT_DENSE_LIMIT_BYTES) -> None:
    """Write one grid's bounded region as NIfTI-1 (``.nii`` or ``.nii.gz``) with its affine.

    The affine goes into both qform and sform (code 2, aligned); NIfTI assumes
    millimetres, so world units should be millimetres for medical viewers.
    """
    nib = optional_import("nibabel", extra="scan")
    g = _pick(grids, grid)
    values, affine = dense_region(g, ijk_min=ijk_min, shape=shape, limit_bytes=limit_bytes)
    img = nib.Nifti1Image(values, affine)
    img.set_qform(affine, code=2)
    img.set_sform(affine, code=2)
    img.header["descrip"] = f"distmap {g.name} {g.grid_class.value}"[:79].encode()
    suffix = ".nii.gz" if str(path).lower().endswith(".gz") else ".nii"
    with atomic_path(path) as tmp:
        # nibabel chooses compression from the file name, so give the temp one the suffix.
        real = Path(str(tmp) + suffix)
        try:
            nib.save(img, str(real))
            real.replace(tmp)
        finally:
            real.unlink(missing_ok=True)
