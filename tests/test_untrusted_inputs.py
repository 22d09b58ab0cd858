"""Readers and writers: hostile inputs and outputs get exit 2 and a clear
message, read nothing outside what the user named, allocate nothing a header merely
claims, and outputs are checked before any work and written with the umask's mode."""

from __future__ import annotations

import base64
import gzip
import json
import os
import re
import socket
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters._mesh_io import load_mesh
from distmap.errors import FormatError
from distmap.formats import vdb
from distmap.formats.atomic import atomic_path
from distmap.formats.volumes import read_volume

REPO = Path(__file__).resolve().parents[1]
JOINT = REPO / "samples" / "joint.obj"

CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], "<f4")
CUBE_T = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], "<u4")


def run_cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


def gltf_with_uri(path: Path, uri: str) -> None:
    pos, idx = CUBE_V.tobytes(), CUBE_T.tobytes()
    doc = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(pos) + len(idx), "uri": uri}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
                           {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 8, "type": "VEC3"},
                         {"bufferView": 1, "componentType": 5125, "count": 36, "type": "SCALAR"}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
           "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    path.write_text(json.dumps(doc))


# -- 3: references only inside the file's own folder ---------------------------------------
def test_gltf_buffer_uri_resolves_only_inside_its_folder(tmp_path):
    blob = CUBE_V.tobytes() + CUBE_T.tobytes()
    (tmp_path / "secret.bin").write_bytes(blob)  # a private file beside the asset folder
    assets = tmp_path / "assets"
    assets.mkdir()
    (assets / "cube.bin").write_bytes(blob)
    (assets / "link.bin").symlink_to(tmp_path / "secret.bin")
    gltf_with_uri(assets / "ok.gltf", "cube.bin")
    assert len(load_mesh(assets / "ok.gltf").faces) == 12
    data = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    gltf_with_uri(assets / "data.gltf", data)
    assert len(load_mesh(assets / "data.gltf").faces) == 12
    messages = {}
    for name, uri in [("up", "../secret.bin"), ("abs", str(tmp_path / "secret.bin")), ("link", "link.bin"),
                      ("etc", "/etc/passwd"), ("missing_outside", "../nothing.bin"), ("file", "file:///etc/passwd"),
                      ("missing_abs", "/nonexistent/x.bin")]:
        gltf_with_uri(assets / f"{name}.gltf", uri)
        with pytest.raises(FormatError, match="is refused: an external file must lie inside") as info:
            load_mesh(assets / f"{name}.gltf")
        assert repr(uri) in str(info.value)
        messages[name] = str(info.value).replace(repr(uri), "URI").replace(str(assets / f"{name}.gltf"), "X")
    # The same words whether the outside file exists or not: nothing is revealed.
    assert len(set(messages.values())) == 1


def test_nrrd_and_mhd_data_files_stay_inside_their_folder(tmp_path):
    (tmp_path / "secret.raw").write_bytes(np.arange(8, dtype="<i2").tobytes())
    d = tmp_path / "scan"
    d.mkdir()
    (d / "v.nhdr").write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\nendian: little\n"
                              "encoding: raw\ndata file: ../secret.raw\n")
    with pytest.raises(FormatError, match=r"NRRD data file '\.\./secret\.raw' is refused"):
        read_volume(d / "v.nhdr")
    (d / "v.mhd").write_text(f"NDims = 3\nDimSize = 2 2 2\nElementType = MET_SHORT\n"
                             f"ElementDataFile = {tmp_path / 'secret.raw'}\n")
    with pytest.raises(FormatError, match="data file .* is refused"):
        read_volume(d / "v.mhd")


# -- 5: header sizes against the bytes and the memory limit --------------------------------
def nifti_claiming(n: int, *, version: int = 1) -> bytes:
    import nibabel as nib

    img = (nib.Nifti1Image if version == 1 else nib.Nifti2Image)(np.zeros((2, 2, 2), np.float32), np.eye(4))
    hdr = img.header
    hdr.set_data_shape((n, n, n))
    raw = hdr.binaryblock
    return raw + b"\0" * (4 if version == 1 else 0) + b"\0" * 60


@pytest.mark.parametrize("n, version, suffix", [(1400, 1, ".nii"), (32767, 1, ".nii"), (60000, 2, ".nii"),
                                                (60000, 2, ".nii.gz"), (1400, 1, ".nii.gz")],
                         ids=["1400-nii1", "32767-nii1", "60000-nii2", "60000-nii2-gz", "1400-gz"])
def test_nifti_claims_are_refused_before_allocating(tmp_path, capsys, n, version, suffix):
    data = nifti_claiming(n, version=version)
    p = tmp_path / f"huge{suffix}"
    p.write_bytes(gzip.compress(data) if suffix.endswith(".gz") else data)
    assert p.stat().st_size < 1000
    t0 = time.perf_counter()
    rc, text = run_cli(["convert", p, "-o", tmp_path / "out.vdb"], capsys)
    assert rc == 2, text
    assert f"{n}x{n}x{n}" in text and "the header claims" in text and "Traceback" not in text
    assert time.perf_counter() - t0 < 30
    assert not (tmp_path / "out.vdb").exists()


def test_nifti_claim_grows_no_memory_under_a_limit(tmp_path):
    p = tmp_path / "huge.nii"
    p.write_bytes(nifti_claiming(1400))
    code = ("import resource,sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30));"
            "from distmap.cli import main; rc = main(['info', sys.argv[1]]) if False else "
            "main(['convert', sys.argv[1], '-o', sys.argv[2]]);"
            # VmHWM, not ru_maxrss: Linux keeps ru_maxrss across fork and exec, so it would
            # start at the RSS of the test process that started this one.
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0].split()[1];"
            "print('peak', hwm); sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(p), str(tmp_path / "o.vdb")], capture_output=True,
                       text=True, cwd=REPO.parent, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "1400x1400x1400" in r.stderr
    peak_kb = int(r.stdout.split()[-1])
    assert peak_kb < 1 << 20  # < 1 GiB: the 2.8 GB the header claims was never allocated


@pytest.mark.parametrize("kind", ["nrrd-gz", "mhd-zlib", "ply", "slc", "npz-member"], ids=str)
def test_other_header_claims_are_refused(tmp_path, kind):
    if kind == "nrrd-gz":
        p = tmp_path / "v.nrrd"
        p.write_bytes(b"NRRD0004\ntype: float\ndimension: 3\nsizes: 60000 60000 60000\nendian: little\n"
                      b"encoding: gzip\n\n" + gzip.compress(b"\0" * 1000))
        read, match = read_volume, "NRRD data: the header claims"
    elif kind == "mhd-zlib":
        import zlib

        p = tmp_path / "v.mhd"
        (tmp_path / "v.zraw").write_bytes(zlib.compress(b"\0" * 1000))
        p.write_text("NDims = 3\nDimSize = 32767 32767 32767\nElementType = MET_FLOAT\nCompressedData = True\n"
                     "ElementDataFile = v.zraw\n")
        read, match = read_volume, "MetaImage data: the header claims"
    elif kind == "ply":
        p = tmp_path / "v.ply"
        p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 2147483647\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header\n" + b"\0" * 120)
        read, match = load_mesh, "PLY elements: the header claims"
    elif kind == "slc":
        p = tmp_path / "v.slc"
        p.write_bytes(b"11111 60000 60000 60000 8 1 1 1 1 0 0 1 0 0 X" + b"\0" * 100)
        read, match = read_volume, "SLC voxels: the header claims"
    else:
        import io
        import zipfile

        from distmap.formats import npz

        def member(a=None, shape=None):
            f = io.BytesIO()
            if a is not None:
                np.lib.format.write_array(f, a)
            else:
                np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": shape})
                f.write(b"\0" * 64)
            return f.getvalue()

        head = json.dumps({"format": npz.FORMAT_NAME, "version": npz.FORMAT_VERSION,
                           "grids": [{"name": "surface"}]}).encode()
        p = tmp_path / "b.npz"
        with zipfile.ZipFile(p, "w") as z:
            z.writestr("header.json.npy", member(np.frombuffer(head, np.uint8)))
            z.writestr("g0.leaf_origins.npy", member(shape=(10**12, 3)))
        read, match = npz.read, r"member g0\.leaf_origins\.npy claims"
    with pytest.raises((FormatError, MemoryError), match=match):
        read(p)


# -- 6: corrupt .vdb payloads ---------------------------------------------------------------
def _levelset_vdb(tmp_path, compression):
    from distmap.converters.dispatch import convert_path, write_path

    g = convert_path(JOINT, resolution=24)
    p = tmp_path / f"j_{compression}.vdb"
    write_path(p, g, compression=compression)
    return p, float(g["surface"].background)


def test_corrupt_blosc_frames_are_format_errors_naming_grid_and_block(tmp_path, capsys):
    from distmap.formats._vdb_values import _BLOSC_HEADER

    p, _ = _levelset_vdb(tmp_path, "blosc")
    data = p.read_bytes()
    # Each node's blosc frame: an int64 byte count, then a frame header whose cbytes is it.
    starts = [i for i in range(8, len(data) - 16)
              if 16 < struct.unpack_from("<q", data, i - 8)[0] < 1 << 20
              and _BLOSC_HEADER.unpack_from(data, i)[-1] == struct.unpack_from("<q", data, i - 8)[0]]
    assert len(starts) > 20
    for s in starts[:40]:
        bad = bytearray(data)
        n = struct.unpack_from("<q", data, s - 8)[0]
        for j in range(16, min(n, 48)):  # damage the compressed payload, not the frame header
            bad[s + j] ^= 0xA5
        q = tmp_path / "bad.vdb"
        q.write_bytes(bytes(bad))
        for cmd in (["info", q], ["convert", q, "-o", tmp_path / "o.npz"]):
            rc, text = run_cli(cmd, capsys)
            assert rc == 2 and "Traceback" not in text, text
            assert re.search(r"grid 'surface'", text) and re.search(r"node \d+", text), text


def test_level_set_values_outside_the_background_are_refused(tmp_path):
    p, bg = _levelset_vdb(tmp_path, "none")
    g = vdb.read(p)["surface"]
    data = bytearray(p.read_bytes())
    # Find a stored active value and put twice the background there (a flipped exponent bit).
    vals = g.leaf_values[g.leaf_active]
    v0 = vals[np.argmax(np.abs(vals) > 0.1 * bg)]
    k = bytes(data).find(np.float32(v0).tobytes())
    assert k > 0
    struct.pack_into("<f", data, k, 2 * bg)
    q = tmp_path / "flipped.vdb"
    q.write_bytes(bytes(data))
    with pytest.raises(FormatError, match=r"outside the level set's band \[-0\.\d+, 0\.\d+\]"):
        vdb.read(q)
    assert g.background == pytest.approx(bg)


# -- 7: outputs checked before any work ----------------------------------------------------
@pytest.mark.parametrize("out, match", [
    ("/proc/x.vdb", "not writable"),
    ("{tmp}/nonexistent/dir/x.vdb", "does not exist.*--parents"),
    ("{tmp}/out.xyz", "unknown output suffix"),
    ("{tmp}", "is a directory.*distmap batch"),
], ids=["proc", "missing-folder", "suffix", "directory"])
def test_bad_outputs_are_refused_before_converting(tmp_path, capsys, out, match):
    import re

    big = tmp_path / "big.toml"
    big.write_text('[[shape]]\ntype = "sphere"\nradius = 1.0\n')
    t0 = time.perf_counter()
    # At voxel 1e-4 this conversion would take minutes: the refusal must come first.
    rc, text = run_cli(["convert", big, "-o", out.format(tmp=tmp_path), "--voxel-size", "1e-4"], capsys)
    assert rc == 2 and re.search(match, text), text
    assert time.perf_counter() - t0 < 10


def test_parents_creates_the_missing_folder(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "joint.vdb"
    rc, text = run_cli(["convert", JOINT, "-o", out, "--resolution", "16", "--parents"], capsys)
    assert rc == 0, text
    assert out.is_file()


def test_render_and_evaluate_outputs_are_checked_first(tmp_path, capsys):
    grid = tmp_path / "g.vdb"
    assert run_cli(["convert", JOINT, "-o", grid, "--resolution", "16"], capsys)[0] == 0
    rc, text = run_cli(["render", grid, "-o", tmp_path / "x.gif"], capsys)  # (.jpg is written since)
    assert rc == 2 and "unknown output suffix" in text
    rc, text = run_cli(["evaluate", grid, "--truth", JOINT, "--json", tmp_path / "no" / "e.json"], capsys)
    assert rc == 2 and "--parents" in text


# -- 8: the output may not be the input ----------------------------------------------------
def test_output_equal_to_input_is_refused_unless_overwrite(tmp_path, capsys):
    src = tmp_path / "g.vdb"
    assert run_cli(["convert", JOINT, "-o", src, "--resolution", "16"], capsys)[0] == 0
    before = src.read_bytes()
    os.link(src, tmp_path / "hard.vdb")
    (tmp_path / "soft.vdb").symlink_to(src)
    for out in (src, tmp_path / "hard.vdb", tmp_path / "soft.vdb", tmp_path / "." / "sub" / ".." / "g.vdb"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        rc, text = run_cli(["convert", src, "-o", out], capsys)
        assert rc == 2 and "is the input" in text and "--overwrite" in text, text
    assert src.read_bytes() == before
    rc, text = run_cli(["convert", src, "-o", src, "--overwrite"], capsys)
    assert rc == 0, text


# -- 9: huge scenes checked in float --------------------------------------------------------
def test_huge_scene_at_tiny_voxel_is_refused_without_warnings(tmp_path):
    p = tmp_path / "big.toml"
    p.write_text('[[shape]]\ntype = "sphere"\nradius = 1e30\n')
    r = subprocess.run([sys.executable, "-W", "error", "-m", "distmap", "convert", str(p), "-o",
                        str(tmp_path / "o.vdb"), "--voxel-size", "1e-6"], capture_output=True, text=True,
                       cwd=REPO.parent, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "beyond the grid's" in r.stderr and "1e+36" in r.stderr
    assert "Warning" not in r.stderr and "9223372036854775807" not in r.stderr


# -- 10: outputs get the umask's mode -------------------------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077], ids=oct)
def test_atomic_outputs_get_the_mode_open_would_give(tmp_path, umask):
    old = os.umask(umask)
    try:
        with atomic_path(tmp_path / "x.vdb") as tmp:
            tmp.write_bytes(b"x")
        with open(tmp_path / "plain", "w") as f:
            f.write("x")
    finally:
        os.umask(old)
    want = stat.S_IMODE((tmp_path / "plain").stat().st_mode)
    assert want == 0o666 & ~umask
    assert stat.S_IMODE((tmp_path / "x.vdb").stat().st_mode) == want


def test_converted_grid_and_png_are_world_readable_under_umask_022(tmp_path, capsys):
    old = os.umask(0o022)
    try:
        assert run_cli(["convert", JOINT, "-o", tmp_path / "g.vdb", "--resolution", "16"], capsys)[0] == 0
        assert run_cli(["convert", tmp_path / "g.vdb", "-o", tmp_path / "g.npz"], capsys)[0] == 0
    finally:
        os.umask(old)
    for name in ("g.vdb", "g.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644


# -- 14: special files are named, never opened ----------------------------------------------
def test_fifo_socket_and_device_inputs_say_what_they_are(tmp_path, capsys):
    fifo = tmp_path / "pipe.vdb"
    os.mkfifo(fifo)
    (tmp_path / "zero.vdb").symlink_to("/dev/zero")
    (tmp_path / "dangling.vdb").symlink_to(tmp_path / "nothing.vdb")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "s.obj"))
    try:
        cases = [(["info", fifo], "not a regular file: FIFO"),
                 (["convert", fifo, "-o", tmp_path / "o.npz"], "not a regular file: FIFO"),
                 (["info", tmp_path / "zero.vdb"], "not a regular file: character device"),
                 (["convert", tmp_path / "s.obj", "-o", tmp_path / "o.vdb"], "not a regular file: socket"),
                 (["info", tmp_path / "dangling.vdb"], "a symlink to .* which does not exist")]
        for argv, match in cases:
            import re

            rc, text = run_cli(argv, capsys)  # a FIFO opened for reading would block here
            assert rc == 2 and re.search(match, text), text
            assert "no such file" not in text
    finally:
        sock.close()


@pytest.mark.parametrize("ref", ["../secret.stp", "/etc/passwd", "link.stp"], ids=["up", "abs", "symlink"])
def test_step_external_references_must_stay_in_the_folder(tmp_path, ref):
    pytest.importorskip("OCP")
    from distmap.converters._cad_read import read_step

    src = Path(__file__).resolve().parents[2] / "shared" / "data" / "cad" / "axom_tet.step"
    if not src.is_file():
        pytest.skip("shared CAD data not found")
    (tmp_path / "secret.stp").write_bytes(src.read_bytes())
    d = tmp_path / "assets"
    d.mkdir()
    (d / "link.stp").symlink_to(tmp_path / "secret.stp")
    text = src.read_text(encoding="latin-1")
    k = text.rindex("ENDSEC;")
    p = d / "part.step"
    p.write_text(text[:k] + f"#99999=DOCUMENT_FILE('{ref}','',$,$,'','');\n" + text[k:], encoding="latin-1")
    with pytest.raises(FormatError, match=r"STEP external reference \(DOCUMENT_FILE\) .* is refused"):
        read_step(p)
