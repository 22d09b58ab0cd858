"""DICOM series (a folder of slices, or one file of it), read with pydicom."""

from __future__ import annotations

import logging
import struct
import warnings
from pathlib import Path

import numpy as np

from distmap._deps import optional_import
from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats._safe_io import check_payload
from distmap.formats.volumes.volume import Volume, folder_files


__all__ = ["read_dicom_series"]

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------
# DICOM series (pydicom)
# ---------------------------------------------------------------------------------
# What pydicom raises on a corrupt file, besides its own InvalidDicomError.
_DICOM_ERRORS = (OSError, EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError, struct.error,
                 OverflowError)


def _dcmread(pydicom, f: Path, **kw):
    """``pydicom.dcmread`` (its warnings are collected by :func:`read_dicom_series`)."""
    return pydicom.dcmread(str(f), **kw)


def read_dicom_series(path, *, series_uid: str | None = None, spacing_rtol: float = 0.01) -> Volume:
    """Read a DICOM series: a directory of slices, or one ``.dcm`` file (and its
    directory's slices of the same series).

    Slices are sorted by the projection of ImagePositionPatient on the slice normal
    (the cross product of the ImageOrientationPatient cosines); the slice spacing
    comes from those positions, not from SliceThickness. Rescale slope and
    intercept are applied. World space is DICOM's LPS, millimetres.

    Parameters
    ----------
    path : path-like
    series_uid : str, optional
        Which series to read when the directory holds several (default: the one
        with the most slices, or the file's own series).
    spacing_rtol : float
        Relative tolerance on equal slice spacing.

    Raises
    ------
    FormatError
        Missing slices (a gap that is a multiple of the spacing), uneven spacing,
        slices of different size or orientation, duplicate positions, a file that
        is not DICOM; the message names the directory and the positions.
    UnsupportedFormatError
        Multi-frame or colour images, compressed pixel data without a decoder.
    """
    p = Path(path)
    pydicom = optional_import("pydicom", extra="scan")
    try:
        # pydicom warns about damaged elements as it parses them (lazily, so anywhere
        # below): the warnings are logged, and the checks here decide.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            vol = _read_dicom_series(p, pydicom, series_uid=series_uid, spacing_rtol=spacing_rtol)
        for w in caught:
            logger.info("%s: %s", p, w.message)
        return vol
    except (ArithmeticError, *_DICOM_ERRORS) as exc:
        # A damaged element (a bad number, a missing or short tag) in a file pydicom
        # could parse: the series is refused, naming the error.
        raise FormatError(f"{p}: damaged DICOM header or pixel data ({type(exc).__name__}: {exc})") from exc


def _read_dicom_series(p: Path, pydicom, *, series_uid, spacing_rtol) -> Volume:
    from pydicom.errors import InvalidDicomError

    if p.is_dir():
        folder, files = p, folder_files(p)
    else:
        folder, files = p.parent, folder_files(p.parent, suffixes=(".dcm",))
    headers = []
    for f in files:
        try:
            ds = _dcmread(pydicom, f, stop_before_pixels=True)
        except (InvalidDicomError, *_DICOM_ERRORS) as exc:
            if not p.is_dir() and f == p:
                raise FormatError(f"{p}: not a readable DICOM file ({exc})") from exc
            if f.suffix.lower() == ".dcm":
                raise FormatError(f"{f}: not a readable DICOM file ({exc})") from exc
            continue
        if "ImagePositionPatient" not in ds or "ImageOrientationPatient" not in ds:
            continue
        headers.append((f, ds))
    if not headers:
        raise FormatError(f"{folder}: no DICOM image slices with position and orientation")
    if series_uid is None and not p.is_dir():
        own = next((ds for f, ds in headers if f == p), None)
        if own is None:
            raise FormatError(f"{p}: not a DICOM image slice with position and orientation")
        series_uid = str(own.get("SeriesInstanceUID", ""))
    groups: dict[str, list] = {}
    for f, ds in headers:
        groups.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append((f, ds))
    if series_uid is None:
        series_uid = max(groups, key=lambda k: len(groups[k]))
        if len(groups) > 1:
            logger.info("%s holds %d series; reading %s (%d slices)", folder, len(groups), series_uid,
                        len(groups[series_uid]))
    if series_uid not in groups:
        raise InvalidInputError(f"{folder}: no series {series_uid!r}; have {sorted(groups)}")
    sl = groups[series_uid]
    ds0 = sl[0][1]
    if int(ds0.get("NumberOfFrames", 1) or 1) > 1:
        raise UnsupportedFormatError(f"{sl[0][0]}: multi-frame DICOM is not supported")
    if int(ds0.get("SamplesPerPixel", 1)) != 1:
        raise UnsupportedFormatError(f"{sl[0][0]}: colour DICOM ({ds0.SamplesPerPixel} samples) is not supported")
    iop = np.array([float(x) for x in ds0.ImageOrientationPatient])
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    rows, cols = int(ds0.Rows), int(ds0.Columns)
    for f, ds in sl:
        if int(ds.Rows) != rows or int(ds.Columns) != cols:
            raise FormatError(f"{f}: slice is {ds.Rows}x{ds.Columns}, the series is {rows}x{cols}")
        if not np.allclose([float(x) for x in ds.ImageOrientationPatient], iop, atol=1e-4):
            raise FormatError(f"{f}: slice orientation differs from the rest of the series")
    pos = np.array([[float(x) for x in ds.ImagePositionPatient] for _, ds in sl])
    z = pos @ normal
    order = np.argsort(z, kind="stable")
    sl = [sl[i] for i in order]
    pos, z = pos[order], z[order]
    n = len(sl)
    ps = [float(x) for x in ds0.get("PixelSpacing", [1.0, 1.0])]
    if n > 1:
        gaps = np.diff(z)
        if np.any(gaps <= 1e-6):
            i = int(np.argmin(gaps))
            raise FormatError(f"{folder}: two slices at the same position {z[i]:.3f} mm "
                              f"({sl[i][0].name}, {sl[i + 1][0].name})")
        step = float(np.median(gaps))
        bad = np.abs(gaps - step) > spacing_rtol * step
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            ratio = gaps[i] / step
            if abs(ratio - round(ratio)) <= spacing_rtol * ratio and round(ratio) >= 2:
                raise FormatError(
                    f"{folder}: missing slice(s): a gap of {gaps[i]:.3f} mm ({round(ratio) - 1} slice(s) of "
                    f"{step:.3f} mm) between {sl[i][0].name} at {z[i]:.3f} and {sl[i + 1][0].name} at {z[i + 1]:.3f}"
                )
            raise FormatError(
                f"{folder}: uneven slice spacing: {gaps[i]:.3f} mm between {sl[i][0].name} and "
                f"{sl[i + 1][0].name}, the series steps {step:.3f} mm (resample it first)"
            )
        kvec = (pos[-1] - pos[0]) / (n - 1)
    else:
        kvec = normal * float(ds0.get("SpacingBetweenSlices", ds0.get("SliceThickness", 1.0)) or 1.0)
    # Pixel data: [row r, column c]; our i runs along the columns (the row cosine).
    bits = int(ds0.get("BitsAllocated", 16) or 16)
    check_payload(folder, rows * cols * n * max(4, (bits + 7) // 8), available=None, what="DICOM series",
                  claim=f"{n} slices of {rows}x{cols}, {bits} bits")
    planes = []
    for f, _ in sl:
        try:
            ds = _dcmread(pydicom, f)
            px = ds.pixel_array
        except (OSError, EOFError, struct.error) as exc:
            raise FormatError(f"{f}: cannot read the pixel data ({exc})") from exc
        except (RuntimeError, NotImplementedError) as exc:
            raise UnsupportedFormatError(
                f"{f}: cannot decode pixel data with transfer syntax {ds.file_meta.TransferSyntaxUID} ({exc})"
            ) from exc
        except (AttributeError, ValueError) as exc:
            raise FormatError(f"{f}: bad or missing pixel data ({exc})") from exc
        if px.shape != (rows, cols):
            raise FormatError(f"{f}: pixel data of shape {px.shape}, expected ({rows}, {cols})")
        slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
        inter = float(ds.get("RescaleIntercept", 0.0) or 0.0)
        if slope != 1.0 or inter != 0.0:
            px = px.astype(np.float32) * np.float32(slope) + np.float32(inter)
        planes.append(px.T)
    dt = np.result_type(*[q.dtype for q in planes])
    data = np.empty((cols, rows, n), dtype=dt)
    for k, q in enumerate(planes):
        data[:, :, k] = q
    affine = np.eye(4)
    affine[:3, 0] = row * ps[1]
    affine[:3, 1] = col * ps[0]
    affine[:3, 2] = kvec
    affine[:3, 3] = pos[0]
    meta = {
        "space": "LPS",
        "modality": str(ds0.get("Modality", "")),
        "series_uid": series_uid,
        "slices": n,
    }
    return Volume(data, affine, source=str(folder if p.is_dir() else p), format="dicom", metadata=meta)
