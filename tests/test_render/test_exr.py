"""EXR output: the bytes we write, checked by OpenEXR's own C library where it is installed
(Debian's libopenexr, which OpenVDB's tools pull in), read through ctypes."""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import struct

import numpy as np
import pytest

from distmap.errors import InvalidInputError
from distmap.render.exr import encode_exr, write_exr


def _core():
    name = ctypes.util.find_library("OpenEXRCore") or next(
        iter(sorted(glob.glob("/usr/lib/*/libOpenEXRCore*.so*"))), None)
    if name is None:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


CORE = _core()


class _Box(ctypes.Structure):
    _fields_ = [("xmin", ctypes.c_int32), ("ymin", ctypes.c_int32), ("xmax", ctypes.c_int32), ("ymax", ctypes.c_int32)]


class _Str(ctypes.Structure):
    _fields_ = [("length", ctypes.c_int32), ("alloc_size", ctypes.c_int32), ("str", ctypes.c_char_p)]


class _Chan(ctypes.Structure):
    _fields_ = [("name", _Str), ("pixel_type", ctypes.c_int), ("p_linear", ctypes.c_uint8),
                ("reserved", ctypes.c_uint8 * 3), ("x_sampling", ctypes.c_int32), ("y_sampling", ctypes.c_int32)]


class _ChList(ctypes.Structure):
    _fields_ = [("num_channels", ctypes.c_int), ("num_alloced", ctypes.c_int), ("entries", ctypes.POINTER(_Chan))]


class _ChunkInfo(ctypes.Structure):
    # exr_chunk_info_t of OpenEXR 3.1 (openexr_chunkio.h)
    _fields_ = [("idx", ctypes.c_int32), ("start_x", ctypes.c_int32), ("start_y", ctypes.c_int32),
                ("height", ctypes.c_int32), ("width", ctypes.c_int32), ("level_x", ctypes.c_uint8),
                ("level_y", ctypes.c_uint8), ("type", ctypes.c_uint8), ("compression", ctypes.c_uint8),
                ("data_offset", ctypes.c_uint64), ("packed_size", ctypes.c_uint64),
                ("unpacked_size", ctypes.c_uint64), ("sample_count_data_offset", ctypes.c_uint64),
                ("sample_count_table_size", ctypes.c_uint64)]


def _read_with_openexr(path):
    """(data window, [(name, pixel type)], compression, packed rows) as OpenEXR reads them."""
    ctx = ctypes.c_void_p()
    assert CORE.exr_start_read(ctypes.byref(ctx), str(path).encode(), None) == 0, "OpenEXR refused the file"
    try:
        count = ctypes.c_int()
        assert CORE.exr_get_count(ctx, ctypes.byref(count)) == 0 and count.value == 1
        box = _Box()
        assert CORE.exr_get_data_window(ctx, 0, ctypes.byref(box)) == 0
        chl = ctypes.POINTER(_ChList)()
        assert CORE.exr_get_channels(ctx, 0, ctypes.byref(chl)) == 0
        chans = [(chl.contents.entries[i].name.str.decode(), chl.contents.entries[i].pixel_type)
                 for i in range(chl.contents.num_channels)]
        comp = ctypes.c_int()
        assert CORE.exr_get_compression(ctx, 0, ctypes.byref(comp)) == 0
        rows = []
        for y in range(box.ymin, box.ymax + 1):
            ci = _ChunkInfo()
            assert CORE.exr_read_scanline_chunk_info(ctx, 0, y, ctypes.byref(ci)) == 0
            assert ci.start_y == y and ci.height == 1 and ci.width == box.xmax - box.xmin + 1
            buf = ctypes.create_string_buffer(ci.packed_size)
            assert CORE.exr_read_chunk(ctx, 0, ctypes.byref(ci), buf) == 0
            rows.append(buf.raw)
        return (box.xmin, box.ymin, box.xmax, box.ymax), chans, comp.value, rows
    finally:
        CORE.exr_finish(ctypes.byref(ctx))


@pytest.mark.skipif(CORE is None, reason="OpenEXR's C library (libopenexr) is not installed")
@pytest.mark.parametrize("pixel_type, code, dtype", [("half", 1, "<f2"), ("float", 2, "<f4")], ids=["half", "float"])
@pytest.mark.parametrize("channels", [1, 3, 4], ids=["Y", "RGB", "RGBA"])
def test_openexr_reads_what_we_write(tmp_path, pixel_type, code, dtype, channels):
    rng = np.random.default_rng(7)
    img = rng.uniform(-0.5, 4.0, size=(5, 7, channels)).astype(np.float32)
    img[0, 0, 0] = np.nan
    path = tmp_path / "img.exr"
    write_exr(path, img if channels > 1 else img[..., 0], pixel_type=pixel_type)
    window, chans, comp, rows = _read_with_openexr(path)
    assert window == (0, 0, 6, 4) and comp == 0  # NO_COMPRESSION
    names = {1: "Y", 3: "RGB", 4: "RGBA"}[channels]
    assert chans == [(n, code) for n in sorted(names)]
    # An uncompressed chunk is each channel's row in the listed order.
    for y, raw in enumerate(rows):
        got = np.frombuffer(raw, dtype=dtype).reshape(channels, 7)
        for k, (n, _) in enumerate(chans):
            want = img[y, :, names.index(n)].astype(dtype)
            np.testing.assert_array_equal(got[k], want)


def test_exr_layout_by_hand():
    # A 1x1 grey half image: magic, version 2, the header, one offset, one chunk.
    data = encode_exr(np.array([[0.5]]))
    assert struct.unpack("<ii", data[:8]) == (20000630, 2)
    assert b"channels\0chlist\0" in data and b"Y\0" in data
    header_end = data.index(b"screenWindowWidth\0float\0") + len(b"screenWindowWidth\0float\0") + 4 + 4 + 1
    (offset,) = struct.unpack("<Q", data[header_end:header_end + 8])
    assert offset == header_end + 8
    y, size = struct.unpack("<ii", data[offset:offset + 8])
    assert (y, size) == (0, 2)
    assert np.frombuffer(data[offset + 8:], "<f2")[0] == np.float16(0.5)


@pytest.mark.parametrize(
    "image, kw, match",
    [(np.zeros((2, 2, 5)), {}, r"image must be \(H, W\)"), (np.zeros((2, 2), bool), {}, "must hold numbers"),
     (np.zeros((2, 2)), {"pixel_type": "double"}, "pixel_type must be one of half, float")],
    ids=["channels", "dtype", "type"],
)
def test_exr_inputs_are_checked(image, kw, match, tmp_path):
    with pytest.raises(InvalidInputError, match=match):
        write_exr(tmp_path / "x.exr", image, **kw)
    assert not (tmp_path / "x.exr").exists()


def test_cli_renders_to_exr(tmp_path):
    from distmap.cli import main
    from distmap.converters.implicit import Sphere, implicit_to_sdf
    from distmap.formats import vdb

    vdb.write(tmp_path / "s.vdb", implicit_to_sdf(Sphere(radius=1.0), voxel_size=0.1))
    out = tmp_path / "s.exr"
    assert main(["render", str(tmp_path / "s.vdb"), "-o", str(out), "--size", "24", "--exr-type", "float"]) == 0
    data = out.read_bytes()
    assert struct.unpack("<ii", data[:8]) == (20000630, 2)
    if CORE is not None:
        window, chans, comp, rows = _read_with_openexr(out)
        assert window == (0, 0, 23, 23) and [n for n, _ in chans] == ["B", "G", "R"]
        # The middle row crosses the lit sphere: its red values vary and stay finite.
        mid = np.frombuffer(rows[12], "<f4").reshape(3, 24)
        assert np.all(np.isfinite(mid)) and mid[2].max() > mid[2].min() + 0.1
    assert main(["render", str(tmp_path / "s.vdb"), "-o", str(tmp_path / "s.png"), "--size", "24",
                 "--bits", "16"]) == 0
    assert (tmp_path / "s.png").read_bytes()[24] == 16  # IHDR bit depth
