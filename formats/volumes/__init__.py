"""Readers for scalar volumes: NIfTI, NRRD, DICOM series, MetaImage, raw, TIFF, SLC.

Every reader returns a :class:`Volume`: a 3-D array indexed ``[i, j, k]`` (``i``
varies fastest in the file, as all these formats store it), a (4, 4) affine from
index to world millimetres in the file's own patient space (RAS for NIfTI, LPS for
DICOM and MetaImage, whatever ``space`` says for NRRD; recorded as
``metadata["space"]``), and where it came from. Values are the physical values
(DICOM and NIfTI rescale slope and intercept applied).

The layers follow the house style: a header parser per format (``parse_nrrd_header``,
``parse_mhd_header``, ``parse_slc_header``) that only reads text, a payload reader
that checks the byte count against the header, and :func:`read_volume`, which picks
the reader by suffix. One module per format family: :mod:`.nifti`, :mod:`.nrrd` (NRRD
and MetaImage), :mod:`.dicom`, :mod:`.stacks` (TIFF, SLC, raw); :mod:`.volume` holds
the value they return. No algorithm lives here: iso-surfaces and distances are in
:mod:`distmap.converters.scan`.

Raises
------
FormatError
    A header that does not match its data size, a truncated or corrupt file,
    missing or unevenly spaced DICOM slices; the message names the file.
UnsupportedFormatError
    A valid file holding what distmap does not read (complex or RGB voxels, 4-D
    series, compressed DICOM without a decoder).
"""

from __future__ import annotations

import logging
from pathlib import Path

from distmap.errors import InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import check_input_file
from distmap.formats.volumes.dicom import read_dicom_series
from distmap.formats.volumes.nifti import read_nifti
from distmap.formats.volumes.nrrd import parse_mhd_header, parse_nrrd_header, read_mhd, read_nrrd
from distmap.formats.volumes.stacks import parse_slc_header, read_raw, read_slc, read_tiff
from distmap.formats.volumes.volume import SUPPORTED_DTYPES, Volume

__all__ = [
    "Volume",
    "read_volume",
    "read_nifti",
    "read_nrrd",
    "read_dicom_series",
    "read_mhd",
    "read_raw",
    "read_tiff",
    "read_slc",
    "parse_nrrd_header",
    "parse_mhd_header",
    "parse_slc_header",
    "SUPPORTED_DTYPES",
    "VOLUME_SUFFIXES",
]

logger = logging.getLogger(__name__)
#: suffix -> reader name, longest suffix first when matching.
VOLUME_SUFFIXES = {
    ".nii.gz": "nifti", ".nii": "nifti",
    ".nrrd": "nrrd", ".nhdr": "nrrd",
    ".mhd": "mhd", ".mha": "mhd",
    ".dcm": "dicom",
    ".tif": "tiff", ".tiff": "tiff",
    ".slc": "slc",
    ".raw": "raw",
}

# ---------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------
def volume_kind(path) -> str:
    """The reader name for ``path``: by suffix, or ``dicom``/``tiff`` for a directory."""
    p = Path(path)
    if p.is_dir():
        names = [f.suffix.lower() for f in p.iterdir() if f.is_file()]
        if names and all(s in (".tif", ".tiff") for s in names):
            return "tiff"
        return "dicom"
    name = p.name.lower()
    for s in sorted(VOLUME_SUFFIXES, key=len, reverse=True):
        if name.endswith(s):
            return VOLUME_SUFFIXES[s]
    raise UnsupportedFormatError(
        f"{p}: unknown volume suffix; known: {', '.join(sorted(VOLUME_SUFFIXES))} or a directory"
    )


def read_volume(path, **raw_options) -> Volume:
    """Read a scalar volume, choosing the reader by suffix (a directory is a DICOM
    series or a TIFF stack).

    Parameters
    ----------
    path : path-like
    **raw_options
        For ``.raw``: ``shape``, ``dtype``, ``spacing``, ``origin``, ``byte_order``,
        ``offset``, ``order`` (see :func:`read_raw`). For TIFF: ``spacing``. For
        DICOM: ``series_uid``, ``spacing_rtol``. Options a reader does not take are
        refused.

    Returns
    -------
    Volume

    Raises
    ------
    InvalidInputError
        If the path does not exist or an option does not apply.
    FormatError, UnsupportedFormatError
        See the module docstring.
    """
    p = Path(path)
    check_input_file(p, allow_dir=True)
    kind = volume_kind(p)
    takes = {
        "nifti": (), "nrrd": (), "mhd": (), "slc": (),
        "raw": ("shape", "dtype", "spacing", "origin", "byte_order", "offset", "order"),
        "tiff": ("spacing",),
        "dicom": ("series_uid", "spacing_rtol"),
    }[kind]
    extra = sorted(k for k in raw_options if k not in takes)
    if extra:
        raise InvalidInputError(f"{p}: options {extra} do not apply to {kind} volumes")
    if kind == "raw":
        missing = [k for k in ("shape", "dtype") if k not in raw_options]
        if missing:
            raise InvalidInputError(f"{p}: a .raw volume needs {missing} (and spacing, byte_order as needed)")
    reader = {
        "nifti": read_nifti, "nrrd": read_nrrd, "mhd": read_mhd, "slc": read_slc,
        "raw": read_raw, "tiff": read_tiff, "dicom": read_dicom_series,
    }[kind]
    vol = reader(p, **raw_options)
    logger.debug("read %r", vol)
    return vol
