"""Volume readers: round trips through files written here, the shared scans, and bad input."""

from __future__ import annotations

import gzip
import shutil
import zlib

import numpy as np
import pytest

from distmap.errors import FormatError, InvalidInputError, UnsupportedFormatError
from distmap.formats import volumes as vm
from distmap.formats.volumes import Volume, read_volume


@pytest.fixture
def cube():
    rng = np.random.default_rng(0)
    return rng.integers(-300, 3000, size=(7, 5, 4)).astype(np.int16)


def tilted_affine():
    a = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    a[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.diag([0.8, 0.9, 2.5])
    a[:3, 3] = [-10.0, 4.0, 7.5]
    return a


# -- the value ----------------------------------------------------------------------------
def test_volume_is_read_only_and_checked(cube):
    v = Volume(cube, tilted_affine(), source="x.nii")
    assert not v.data.flags.writeable and v.shape == (7, 5, 4)
    np.testing.assert_allclose(v.spacing, [0.8, 0.9, 2.5])
    with pytest.raises(InvalidInputError, match=r"x\.nii: volume data must be 3-D"):
        Volume(cube[0], np.eye(4), source="x.nii")
    with pytest.raises(InvalidInputError, match="unsupported voxel dtype complex64"):
        Volume(cube.astype(np.complex64), np.eye(4))
    with pytest.raises(InvalidInputError, match="singular"):
        Volume(cube, np.diag([1.0, 0.0, 1.0, 1.0]))


# -- NIfTI --------------------------------------------------------------------------------
def test_nifti_round_trip_with_scaling(tmp_path, cube):
    nib = pytest.importorskip("nibabel")
    img = nib.Nifti1Image(cube, tilted_affine())
    img.header.set_slope_inter(0.5, -10.0)
    p = tmp_path / "scan.nii.gz"
    nib.save(img, p)
    v = read_volume(p)
    assert v.format == "nifti" and v.metadata["space"] == "RAS"
    assert v.data.dtype == np.float32  # scaled in float32, never float64
    np.testing.assert_allclose(v.data, cube * 0.5 - 10.0, rtol=1e-6)
    np.testing.assert_allclose(v.affine, tilted_affine(), atol=1e-5)


def test_nifti_4d_refused(tmp_path):
    nib = pytest.importorskip("nibabel")
    p = tmp_path / "series.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4, 3), np.uint8), np.eye(4)), p)
    with pytest.raises(UnsupportedFormatError, match=r"series\.nii: a 4-D image"):
        read_volume(p)


def test_nifti_truncated(tmp_path, cube):
    nib = pytest.importorskip("nibabel")
    p = tmp_path / "cut.nii"
    nib.save(nib.Nifti1Image(cube, np.eye(4)), p)
    p.write_bytes(p.read_bytes()[:-50])
    with pytest.raises(FormatError, match=r"cut\.nii"):
        read_volume(p)


def test_shared_niftis(data_dir):
    ct = read_volume(data_dir / "scans/CT_pitch.nii.gz")
    assert ct.shape == (175, 248, 58) and ct.data.dtype == np.uint8
    np.testing.assert_allclose(ct.spacing, [0.8125, 0.8125, 2.39705], atol=1e-4)
    assert abs(ct.affine[2, 1]) > 0.1  # oblique: rotation about x kept
    eng = read_volume(data_dir / "scans/engine.nii.gz")
    assert eng.shape == (256, 256, 128)


# -- NRRD ---------------------------------------------------------------------------------
def _nrrd_header(shape, extra=""):
    return (f"NRRD0004\n# comment\ntype: short\ndimension: 3\nsizes: {shape[0]} {shape[1]} {shape[2]}\n"
            f"endian: big\n{extra}")


@pytest.mark.parametrize("encoding", ["raw", "gzip", "ascii"])
def test_nrrd_attached_round_trip(tmp_path, cube, encoding):
    a = tilted_affine()
    dirs = " ".join("(" + ",".join(f"{x:.17g}" for x in a[:3, i]) + ")" for i in range(3))
    head = _nrrd_header(cube.shape, f"encoding: {encoding}\nspace: left-posterior-superior\n"
                                    f"space directions: {dirs}\nspace origin: ({a[0, 3]},{a[1, 3]},{a[2, 3]})\n"
                                    "k:=v\n\n")
    payload = cube.astype(">i2").tobytes(order="F")
    if encoding == "gzip":
        payload = gzip.compress(payload)
    elif encoding == "ascii":
        payload = " ".join(str(x) for x in cube.ravel(order="F")).encode()
    p = tmp_path / "a.nrrd"
    p.write_bytes(head.encode() + payload)
    v = read_volume(p)
    np.testing.assert_array_equal(v.data, cube)
    np.testing.assert_allclose(v.affine, a)
    assert v.metadata["space"] == "LPS"


def test_nrrd_detached_list_and_pattern(tmp_path, cube):
    for z in range(cube.shape[2]):
        (tmp_path / f"s{z + 1:02d}.raw").write_bytes(cube[:, :, z].astype(">i2").tobytes(order="F"))
    (tmp_path / "pat.nhdr").write_text(_nrrd_header(cube.shape, "encoding: raw\nspacings: 2 3 4\n"
                                                    f"data file: s%02d.raw 1 {cube.shape[2]} 1\n"))
    names = "\n".join(f"s{z + 1:02d}.raw" for z in range(cube.shape[2]))
    (tmp_path / "list.nhdr").write_text(_nrrd_header(cube.shape, f"encoding: raw\ndata file: LIST\n{names}\n"))
    for name in ("pat.nhdr", "list.nhdr"):
        v = read_volume(tmp_path / name)
        np.testing.assert_array_equal(v.data, cube)
        assert v.metadata["data_files"] == cube.shape[2]
    np.testing.assert_allclose(read_volume(tmp_path / "pat.nhdr").spacing, [2, 3, 4])


def test_headsq_quarter_detached_slices(data_dir):
    d = data_dir / "scans/headsq_quarter"
    v = read_volume(d / "quarter.nhdr")
    assert v.shape == (64, 64, 93) and v.data.dtype == np.int16
    np.testing.assert_allclose(v.spacing, [3.2, 3.2, 1.5])
    assert int(v.data.min()) == 0 and int(v.data.max()) == 3926
    z = 41  # slice 42 lives in quarter.42
    want = np.fromfile(d / "quarter.42", dtype="<i2").reshape(64, 64).T
    np.testing.assert_array_equal(v.data[:, :, z], want)


@pytest.mark.parametrize(
    "header, match, exc",
    [
        ("encoding: raw\n\n", r"bad\.nrrd: header says 7x5x4 voxels of >i2 \(280 bytes\)", FormatError),
        ("encoding: hex\n\n", r"bad\.nrrd: NRRD encoding 'hex' is not supported", UnsupportedFormatError),
    ],
    ids=["size-mismatch", "encoding"],
)
def test_nrrd_bad(tmp_path, cube, header, match, exc):
    p = tmp_path / "bad.nrrd"
    p.write_bytes(_nrrd_header(cube.shape, header).encode() + b"\0" * 100)
    with pytest.raises(exc, match=match):
        read_volume(p)


def test_nrrd_unsupported_type(tmp_path):
    p = tmp_path / "c.nrrd"
    p.write_bytes(b"NRRD0004\ntype: block\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\n" + b"\0" * 8)
    with pytest.raises(UnsupportedFormatError, match=r"c\.nrrd: NRRD type 'block'"):
        read_volume(p)


def test_nrrd_missing_data_file(tmp_path, cube):
    (tmp_path / "m.nhdr").write_text(_nrrd_header(cube.shape, "encoding: raw\ndata file: gone.raw\n"))
    with pytest.raises(FormatError, match=r"m\.nhdr: NRRD data file gone\.raw cannot be read"):
        read_volume(tmp_path / "m.nhdr")


# -- MetaImage ----------------------------------------------------------------------------
@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "zraw"])
def test_mhd_round_trip(tmp_path, cube, compressed):
    a = tilted_affine()
    direction = a[:3, :3] / np.linalg.norm(a[:3, :3], axis=0)
    tm = " ".join(f"{x:.17g}" for x in direction.T.ravel())  # one triple per index axis
    payload = cube.astype("<i2").tobytes(order="F")
    name = "v.zraw" if compressed else "v.raw"
    (tmp_path / name).write_bytes(zlib.compress(payload) if compressed else payload)
    (tmp_path / "v.mhd").write_text(
        f"ObjectType = Image\nNDims = 3\nDimSize = 7 5 4\nElementType = MET_SHORT\n"
        f"ElementSpacing = 0.8 0.9 2.5\nOffset = -10 4 7.5\nTransformMatrix = {tm}\n"
        f"ElementByteOrderMSB = False\nCompressedData = {compressed}\nElementDataFile = {name}\n")
    v = read_volume(tmp_path / "v.mhd")
    np.testing.assert_array_equal(v.data, cube)
    np.testing.assert_allclose(v.affine, a, atol=1e-12)


def test_mha_local_big_endian(tmp_path, cube):
    head = b"NDims = 3\nDimSize = 7 5 4\nElementType = MET_SHORT\nElementByteOrderMSB = True\nElementDataFile = LOCAL\n"
    (tmp_path / "v.mha").write_bytes(head + cube.astype(">i2").tobytes(order="F"))
    np.testing.assert_array_equal(read_volume(tmp_path / "v.mha").data, cube)


def test_shared_metaimages(data_dir):
    head = read_volume(data_dir / "scans/HeadMRVolume/HeadMRVolume.mhd")
    assert head.shape == (48, 62, 42) and head.data.dtype == np.uint8
    raw = np.fromfile(data_dir / "scans/HeadMRVolume/HeadMRVolume.raw", np.uint8).reshape(48, 62, 42, order="F")
    np.testing.assert_array_equal(head.data, raw)
    np.testing.assert_allclose(head.spacing, [4, 4, 4])
    frog = read_volume(data_dir / "scans/frogtissue/frogtissue.mhd")
    assert frog.shape == (500, 470, 136) and frog.metadata["compressed"] is True
    assert np.unique(frog.data).size == 26 and int(frog.data.max()) == 29
    np.testing.assert_allclose(frog.spacing, [1, 1, 1.5])


@pytest.mark.parametrize(
    "edit, match, exc",
    [
        (("DimSize = 7 5 4", "DimSize = 7 5 5"), r"v\.mhd: header says 7x5x5 voxels", FormatError),
        (("MET_SHORT", "MET_FLOAT_MATRIX"), r"v\.mhd: MetaImage ElementType 'MET_FLOAT_MATRIX'",
         UnsupportedFormatError),
        (("ElementDataFile = v.raw", "ElementDataFile = w.raw"), r"v\.mhd: data file w\.raw cannot be read",
         FormatError),
    ],
    ids=["size-mismatch", "dtype", "missing-file"],
)
def test_mhd_bad(tmp_path, cube, edit, match, exc):
    (tmp_path / "v.raw").write_bytes(cube.astype("<i2").tobytes(order="F"))
    text = "NDims = 3\nDimSize = 7 5 4\nElementType = MET_SHORT\nElementDataFile = v.raw\n"
    (tmp_path / "v.mhd").write_text(text.replace(*edit))
    with pytest.raises(exc, match=match):
        read_volume(tmp_path / "v.mhd")


# -- raw ----------------------------------------------------------------------------------
def test_raw_with_given_layout(tmp_path, cube):
    p = tmp_path / "v.raw"
    p.write_bytes(b"HEAD" + cube.astype(">i2").tobytes(order="F"))
    v = read_volume(p, shape=(7, 5, 4), dtype="int16", byte_order="big", offset=4, spacing=(1, 2, 3))
    np.testing.assert_array_equal(v.data, cube)
    np.testing.assert_allclose(v.spacing, [1, 2, 3])
    with pytest.raises(FormatError, match=r"v\.raw: 7x5x5 voxels of int16 after 4 header bytes need 354 bytes"):
        read_volume(p, shape=(7, 5, 5), dtype="int16", offset=4)
    with pytest.raises(InvalidInputError, match=r"v\.raw: a \.raw volume needs \['shape', 'dtype'\]"):
        read_volume(p)
    with pytest.raises(UnsupportedFormatError, match="unsupported voxel type complex128"):
        read_volume(p, shape=(7, 5, 4), dtype="complex128")
    (tmp_path / "x.nii").write_bytes(b"x")
    with pytest.raises(InvalidInputError, match=r"options \['spacing'\] do not apply to nifti"):
        read_volume(tmp_path / "x.nii", spacing=1)


# -- TIFF ---------------------------------------------------------------------------------
def test_tiff_stack_and_directory(tmp_path, cube):
    tifffile = pytest.importorskip("tifffile")
    zyx = np.ascontiguousarray(cube.transpose(2, 1, 0))
    tifffile.imwrite(tmp_path / "stack.tif", zyx, imagej=True, resolution=(1 / 0.5, 1 / 0.5),
                     metadata={"spacing": 2.0, "unit": "mm"})
    v = read_volume(tmp_path / "stack.tif")
    np.testing.assert_array_equal(v.data, cube)
    np.testing.assert_allclose(v.spacing, [0.5, 0.5, 2.0])
    d = tmp_path / "slices"
    d.mkdir()
    for z in range(zyx.shape[0]):
        tifffile.imwrite(d / f"img{z:03d}.tif", zyx[z])
    v2 = read_volume(d, spacing=(1, 1, 3))
    np.testing.assert_array_equal(v2.data, cube)
    np.testing.assert_allclose(v2.spacing, [1, 1, 3])


# -- SLC ----------------------------------------------------------------------------------
def slc_encode(plane: np.ndarray) -> bytes:
    """VolVis RLE of one slice: runs of 3+ equal bytes repeat, others are literals."""
    out = bytearray()
    b = plane.astype(np.uint8).tobytes()
    i = 0
    while i < len(b):
        j = i
        while j < len(b) and b[j] == b[i] and j - i < 127:
            j += 1
        if j - i >= 3:
            out += bytes([j - i, b[i]])
            i = j
            continue
        j = i
        while j < len(b) and j - i < 127 and not (j + 2 < len(b) and b[j] == b[j + 1] == b[j + 2]):
            j += 1
        out += bytes([0x80 | (j - i)]) + b[i:j]
        i = j
    return bytes(out + b"\0")


@pytest.mark.parametrize("compression", [0, 1], ids=["raw", "rle"])
def test_slc_round_trip(tmp_path, compression):
    rng = np.random.default_rng(7)
    vol = np.zeros((9, 6, 5), np.uint8)
    vol[2:7, 1:5, 1:4] = 200
    vol[::2, ::3, :] = rng.integers(0, 255, size=vol[::2, ::3, :].shape)
    head = b"11111\n9 6 5 8\n0.5 0.5 1.25\n1 6 0 %d\n4 3 X" % compression + bytes(range(36))
    body = b""
    for z in range(5):
        plane = vol[:, :, z].T  # x fastest in the file
        if compression:
            enc = slc_encode(plane)
            body += b"%d X" % len(enc) + enc
        else:
            body += plane.tobytes()
    p = tmp_path / "v.slc"
    p.write_bytes(head + body)
    v = read_volume(p)
    np.testing.assert_array_equal(v.data, vol)
    np.testing.assert_allclose(v.spacing, [0.5, 0.5, 1.25])
    p.write_bytes((head + body)[:-7])
    with pytest.raises(FormatError, match=r"v\.slc: (SLC file ends in slice 4|SLC slice 4)"):
        read_volume(p)


def test_shared_neghip(data_dir):
    v = read_volume(data_dir / "scans/neghip.slc")
    assert v.shape == (66, 66, 66) and v.data.dtype == np.uint8
    assert v.metadata["compression"] == 1 and int(v.data.max()) > 100
    # The field is a molecule in empty space: the faces of the box are near zero.
    assert v.data[0].mean() < v.data[33].mean()


def test_slc_bad_magic(tmp_path):
    (tmp_path / "x.slc").write_bytes(b"12345\n1 1 1 8\n")
    with pytest.raises(FormatError, match=r"x\.slc: not a VolVis SLC file"):
        read_volume(tmp_path / "x.slc")


# -- DICOM --------------------------------------------------------------------------------
@pytest.fixture
def dicom_copy(tmp_path, data_dir):
    pytest.importorskip("pydicom")
    src = sorted((data_dir / "scans/dicom_mr_t1_slab").glob("*.dcm"))
    d = tmp_path / "series"
    d.mkdir()
    for n, f in enumerate(reversed(src)):  # names in the opposite order of positions
        shutil.copy(f, d / f"im{n}.dcm")
    return d


def test_dicom_series_sorted_by_position(dicom_copy, data_dir):
    v = read_volume(dicom_copy)
    assert v.shape == (512, 512, 6) and v.metadata["space"] == "LPS" and v.metadata["modality"] == "MR"
    np.testing.assert_allclose(v.spacing, [0.41015625, 0.41015625, 1.5], atol=1e-6)
    np.testing.assert_allclose(v.affine[2, 3], -6.500669002533)
    import pydicom

    first = pydicom.dcmread(data_dir / "scans/dicom_mr_t1_slab/1-058.dcm").pixel_array
    np.testing.assert_array_equal(v.data[:, :, 0], first.T)  # i runs along a row
    same = read_volume(dicom_copy / "im3.dcm")
    np.testing.assert_array_equal(same.data, v.data)


def test_dicom_missing_slice(dicom_copy):
    (dicom_copy / "im2.dcm").unlink()  # a middle slice
    with pytest.raises(FormatError, match=r"series: missing slice\(s\): a gap of 3\.000 mm \(1 slice"):
        read_volume(dicom_copy)


def test_dicom_uneven_spacing(dicom_copy):
    import pydicom

    ds = pydicom.dcmread(dicom_copy / "im2.dcm")
    pos = [float(x) for x in ds.ImagePositionPatient]
    pos[2] += 0.4
    ds.ImagePositionPatient = pos
    ds.save_as(dicom_copy / "im2.dcm")
    with pytest.raises(FormatError, match=r"series: uneven slice spacing"):
        read_volume(dicom_copy)


def test_dicom_not_dicom(tmp_path):
    pytest.importorskip("pydicom")
    (tmp_path / "junk.dcm").write_bytes(b"not dicom at all")
    with pytest.raises(FormatError, match=r"junk\.dcm: not a readable DICOM file"):
        read_volume(tmp_path / "junk.dcm")


# -- dispatch -----------------------------------------------------------------------------
def test_unknown_suffix_and_missing_path(tmp_path):
    (tmp_path / "v.xyz").write_bytes(b"")
    with pytest.raises(UnsupportedFormatError, match=r"v\.xyz: unknown volume suffix"):
        read_volume(tmp_path / "v.xyz")
    with pytest.raises(InvalidInputError, match="no such file"):
        read_volume(tmp_path / "gone.nii")


def test_header_parsers_are_text_only():
    h = vm.parse_nrrd_header("NRRD0005\ntype: float\nsizes: 1 2 3\nmy key:=my value\n\n")
    assert h["type"] == "float" and h["keyvalues"] == {"my key": "my value"}
    m = vm.parse_mhd_header("NDims = 3\nElementDataFile = LIST\na.raw\nb.raw\n")
    assert m["ElementDataFileList"] == ["a.raw", "b.raw"]
    with pytest.raises(FormatError, match="not a NRRD file"):
        vm.parse_nrrd_header("P6\n")
