"""``distmap convert`` on scans: every route, and each bad input (exit 2, file named, nothing written)."""

from __future__ import annotations

import importlib.util
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from distmap.cli import main
from distmap.formats import vdb

_spec = importlib.util.spec_from_file_location(
    "scan_phantoms", Path(__file__).resolve().parents[1] / "test_converters/scan_phantoms.py")
ph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ph)


@pytest.fixture()
def ball_nii(tmp_path):
    """A partial-volume ball of radius 7 voxels scaled to 0..1000, in a 24^3 NIfTI."""
    nib = pytest.importorskip("nibabel")
    f = ph.ellipsoid_density((24, 24, 24), np.eye(4), (11.6, 12.2, 11.9), (7, 7, 7), k=6) * 1000
    path = tmp_path / "ball.nii.gz"
    nib.save(nib.Nifti1Image(f.astype(np.int16), np.eye(4)), str(path))
    return path


@pytest.mark.parametrize("method", ["reinit", "mc", "edt"])
def test_convert_ball_every_method(ball_nii, tmp_path, capsys, method):
    out = tmp_path / f"ball_{method}.vdb"
    argv = ["convert", str(ball_nii), "-o", str(out), "--iso", "500", "--method", method]
    if method == "reinit":
        argv += ["--slab-memory", "64KiB"]  # several slabs on a tiny volume: same answer
    assert main(argv) == 0
    gs = vdb.read(out)
    g = gs["surface"]
    assert g.metadata["method"] == method and "density" in gs
    # The 500 level of the ball is its surface, radius 7 about (11.6, 12.2, 11.9).
    assert abs(g.sample_trilinear([[18.6, 12.2, 11.9]])[0]) < (0.1 if method != "edt" else 0.6)
    assert "surface: level_set" in capsys.readouterr().out


def _nrrd(path: Path, header: str, payload: bytes) -> Path:
    path.write_bytes(header.encode() + payload)
    return path


@pytest.fixture()
def dicom_series(tmp_path):
    pytest.importorskip("pydicom")
    data = Path(__file__).resolve().parents[2].parent / "shared/data/scans/dicom_mr_t1_slab"
    src = sorted(data.glob("*.dcm"))
    if not src:
        pytest.skip(f"shared DICOM series not found at {data}")
    d = tmp_path / "series"
    d.mkdir()
    for n, f in enumerate(src):
        shutil.copy(f, d / f"im{n}.dcm")
    return d


def _missing_slice(d: Path) -> Path:
    (d / "im2.dcm").unlink()
    return d


def _uneven_spacing(d: Path) -> Path:
    import pydicom

    ds = pydicom.dcmread(d / "im2.dcm")
    pos = [float(x) for x in ds.ImagePositionPatient]
    pos[2] += 0.4
    ds.ImagePositionPatient = pos
    ds.save_as(d / "im2.dcm")
    return d


def _truncated_nifti(tmp_path: Path, ball: Path) -> Path:
    import gzip

    raw = gzip.decompress(ball.read_bytes())
    p = tmp_path / "cut.nii"
    p.write_bytes(raw[: len(raw) // 2])
    return p


def _complex_nifti(tmp_path: Path, ball: Path) -> Path:
    import nibabel as nib

    p = tmp_path / "cplx.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.complex64), np.eye(4)), str(p))
    return p


def _short_mhd(tmp_path: Path, ball: Path) -> Path:
    (tmp_path / "m.raw").write_bytes(b"\0" * 60)
    p = tmp_path / "m.mhd"
    p.write_text("ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
                 "ElementDataFile = m.raw\n")
    return p


HEADER = "NRRD0004\ntype: {t}\ndimension: 3\nsizes: 4 4 4\nendian: little\nencoding: raw\n\n"

BAD = {
    "size-mismatch": (lambda tmp, ball: _nrrd(tmp / "short.nrrd", HEADER.format(t="short"), b"\0" * 100),
                      [], r"short\.nrrd: header says 4x4x4 voxels of int16 \(128 bytes\), but .* holds 100 bytes"),
    "truncated-nifti": (_truncated_nifti, [], r"cut\.nii: "),
    "mhd-size-mismatch": (_short_mhd, [], r"m\.mhd: .*64 bytes.*60 bytes"),
    "unsupported-dtype-nifti": (_complex_nifti, [], r"cplx\.nii: unsupported voxel type complex64"),
    "unsupported-dtype": (lambda tmp, ball: _nrrd(tmp / "blk.nrrd", HEADER.format(t="block"), b"\0" * 64),
                          [], r"blk\.nrrd: NRRD type 'block'"),
    "nothing-above-iso": (lambda tmp, ball: ball, ["--iso", "5000"], r"ball\.nii\.gz: nothing above iso 5000"),
    "nothing-below-iso": (lambda tmp, ball: ball, ["--iso", "-1"], r"ball\.nii\.gz: nothing below iso -1"),
    "bad-method": (lambda tmp, ball: ball, ["--method", "fmm"], r"method must be one of reinit, edt, mc"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_scan_exit_2_and_nothing_written(case, ball_nii, tmp_path, capsys):
    make, extra, match = BAD[case]
    src = make(tmp_path, ball_nii)
    out = tmp_path / "out"
    out.mkdir()
    assert main(["convert", str(src), "-o", str(out / "o.vdb"), *extra]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("damage, match", [(_missing_slice, r"series: missing slice\(s\)"),
                                            (_uneven_spacing, r"series: uneven slice spacing")],
                         ids=["missing-slice", "uneven-spacing"])
def test_bad_dicom_series_exit_2_and_nothing_written(dicom_series, damage, match, tmp_path, capsys):
    src = damage(dicom_series)
    out = tmp_path / "out"
    out.mkdir()
    assert main(["convert", str(src), "-o", str(out / "o.vdb"), "--iso", "100"]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err
    assert list(out.iterdir()) == []


def test_bad_slab_memory_is_refused_by_the_parser(ball_nii, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["convert", str(ball_nii), "-o", str(tmp_path / "o.vdb"), "--slab-memory", "lots"])
    assert exc.value.code == 2 and "--slab-memory" in capsys.readouterr().err
    assert not (tmp_path / "o.vdb").exists()
