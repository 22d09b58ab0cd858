"""Cameras (rays, projection, framing, turntables) and the PNG writer."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from distmap.errors import InvalidInputError
from distmap.render.camera import Camera, frame_bbox, turntable
from distmap.render.png import encode_png, write_png


@pytest.mark.parametrize("projection", ["perspective", "orthographic"], ids=["persp", "ortho"])
def test_rays_and_project_are_inverse(projection):
    cam = Camera.look_at((3.0, 2.0, 5.0), (0.1, -0.2, 0.3), projection=projection, fov_deg=40.0)
    size = (33, 21)
    o, d = cam.rays(size)
    assert o.shape == d.shape == (33 * 21, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    pix, depth = cam.project(o + 4.0 * d, size)
    cols, rows = np.meshgrid(np.arange(33) + 0.5, np.arange(21) + 0.5)
    np.testing.assert_allclose(pix[:, 0], cols.ravel(), atol=1e-9)
    np.testing.assert_allclose(pix[:, 1], rows.ravel(), atol=1e-9)
    assert np.all(depth > 0)
    # The centre pixel of an odd-sized image looks at the target.
    centre = (21 // 2) * 33 + 33 // 2
    to_target = np.array([0.1, -0.2, 0.3]) - o[centre]
    np.testing.assert_allclose(d[centre], to_target / np.linalg.norm(to_target), atol=1e-12)


def test_image_rows_go_down_and_columns_right():
    cam = Camera.look_at((0.0, 0.0, 10.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    (pix_up, _), (pix_right, _) = cam.project([[0.0, 1.0, 0.0]], 64), cam.project([[1.0, 0.0, 0.0]], 64)
    assert pix_up[0, 1] < 32 and abs(pix_up[0, 0] - 32) < 1e-9
    assert pix_right[0, 0] > 32 and abs(pix_right[0, 1] - 32) < 1e-9


@pytest.mark.parametrize("projection", ["perspective", "orthographic"], ids=["persp", "ortho"])
@pytest.mark.parametrize("size", [(64, 64), (96, 40), (40, 96)], ids=["square", "wide", "tall"])
def test_frame_bbox_sees_every_corner(projection, size):
    lo, hi = np.array([-1.0, 2.0, 0.5]), np.array([3.0, 2.5, 4.0])
    cam = frame_bbox(lo, hi, size=size, projection=projection, view=(0.3, 0.9, -0.4))
    corners = np.array([[(hi if (c >> a) & 1 else lo)[a] for a in range(3)] for c in range(8)])
    pix, depth = cam.project(corners, size)
    assert np.all(depth > 0)
    assert np.all(pix >= 0) and np.all(pix[:, 0] <= size[0]) and np.all(pix[:, 1] <= size[1])
    # Framing is tight: the bounding sphere touches the frame within the margin.
    pc, _ = cam.project([(lo + hi) / 2], size)
    np.testing.assert_allclose(pc[0], np.array(size) / 2, atol=1e-9)


def test_turntable_circles_at_constant_distance():
    lo, hi = -np.ones(3), np.ones(3)
    cams = turntable(lo, hi, 8, elevation_deg=30.0)
    d = [np.linalg.norm(c.eye) for c in cams]
    np.testing.assert_allclose(d, d[0], rtol=1e-12)
    for c in cams:
        np.testing.assert_allclose(c.forward, -c.eye / np.linalg.norm(c.eye), atol=1e-12)
        np.testing.assert_allclose(np.degrees(np.arcsin(c.eye[1] / np.linalg.norm(c.eye))), 30.0, atol=1e-9)
    az = [np.arctan2(c.eye[0], c.eye[2]) for c in cams]
    np.testing.assert_allclose(np.diff(np.unwrap(az)), 2 * np.pi / 8, atol=1e-12)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: Camera.look_at((0, 0, 1), (0, 0, 1)), "eye and target must differ"),
        (lambda: Camera.look_at((0, 0, 1), (0, 0, 0), up=(0, 0, 1)), "up must not be parallel"),
        (lambda: Camera.look_at((0, 0, 1), (0, 0, 0), fov_deg=0), "fov_deg must be in"),
        (lambda: Camera.look_at((0, 0, 1), (0, 0, 0), projection="fisheye"), "projection must be one of"),
        (lambda: Camera.look_at((0, 0, 1), (0, 0, 0)).rays((0, 4)), "size must be between"),
        (lambda: frame_bbox((1, 1, 1), (0, 0, 0)), "box must have lo <= hi"),
        (lambda: turntable((0, 0, 0), (1, 1, 1), 0), "frames must be >= 1"),
    ],
    ids=["same-point", "up-parallel", "fov", "projection", "size", "box", "frames"],
)
def test_camera_inputs_are_checked(call, match):
    with pytest.raises(InvalidInputError, match=match):
        call()


# -- PNG ------------------------------------------------------------------------------
def _decode_png(data: bytes):
    """Minimal PNG decoder (the oracle): chunks with CRCs, one zlib stream, filter 0."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + n
    w, h, bits, ctype, _, _, _ = header
    chans = {0: 1, 4: 2, 2: 3, 6: 4}[ctype]
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, -1)
    assert np.all(raw[:, 0] == 0)
    px = raw[:, 1:].copy()
    dt = np.dtype(">u2") if bits == 16 else np.uint8
    return px.view(dt).reshape(h, w, chans), bits


def test_png_8bit_rgb_round_trips_through_pillow(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.random((17, 23, 3))
    path = write_png(tmp_path / "a.png", img)
    got = np.asarray(Image.open(path))
    np.testing.assert_array_equal(got, np.rint(img * 255).astype(np.uint8))


@pytest.mark.parametrize("channels", [1, 2, 3, 4], ids=["grey", "grey-alpha", "rgb", "rgba"])
def test_png_16bit_is_exact(tmp_path, channels):
    rng = np.random.default_rng(channels)
    img = rng.random((9, 14, channels))
    img[0, 0] = np.nan
    img[0, 1] = 2.0
    write_png(tmp_path / "b.png", img, bits=16)
    px, bits = _decode_png((tmp_path / "b.png").read_bytes())
    assert bits == 16
    want = np.rint(np.clip(np.nan_to_num(img, nan=0.0), 0, 1) * 65535).astype(np.uint16)
    np.testing.assert_array_equal(px.astype(np.uint16), want)
    assert px[0, 0, 0] == 0 and px[0, 1, 0] == 65535


def test_png_accepts_uint8_and_2d(tmp_path):
    img = np.arange(48, dtype=np.uint8).reshape(6, 8)
    write_png(tmp_path / "g.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "g.png")), img)


@pytest.mark.parametrize(
    "image, bits, match",
    [
        (np.zeros((4, 4, 3)), 12, "bits must be 8 or 16"),
        (np.zeros((4, 4, 5)), 8, r"image must be \(H, W\)"),
        (np.zeros((4, 4, 3), np.uint16), 8, "integer images must be uint8"),
        (np.zeros((4, 4, 3), complex), 8, "image must be float or unsigned"),
    ],
    ids=["bits", "channels", "int-dtype", "complex"],
)
def test_png_inputs_are_checked(tmp_path, image, bits, match):
    with pytest.raises(InvalidInputError, match=match):
        write_png(tmp_path / "x.png", image, bits=bits)
    assert not list(tmp_path.iterdir())


def test_encode_png_is_deterministic():
    img = np.linspace(0, 1, 30).reshape(5, 6)
    assert encode_png(img) == encode_png(img)


def test_package_exports_are_lazy_and_complete():
    import importlib

    import distmap.render as r

    for name in r.__all__:
        assert getattr(r, name) is getattr(importlib.import_module(f"distmap.render.{r._EXPORTS[name]}"), name)
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        r.nope  # noqa: B018


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("bits", [8, 16])
def test_quantize_is_numpys_formula(dtype, bits):
    from distmap.render.png import quantize

    rng = np.random.default_rng(bits)
    img = rng.uniform(-0.2, 1.2, (13, 7, 3)).astype(dtype)
    img.flat[:6] = [np.nan, np.inf, -np.inf, 0.5, 1.0, 0.0]
    img.flat[6:9] = (np.arange(3) + 0.5) / ((1 << bits) - 1)  # ties round to even
    q = quantize(img, bits=bits)
    want = np.rint(np.clip(np.nan_to_num(img.astype(np.float64), nan=0.0), 0.0, 1.0) * ((1 << bits) - 1))
    assert q.dtype == (np.uint8 if bits == 8 else np.dtype(">u2")) and q.shape == img.shape
    np.testing.assert_array_equal(q.astype(np.int64), want.astype(np.int64))
    if dtype is np.float64:  # exact ties there: 0.5, 1.5 and 2.5 go to 0, 2 and 2
        assert q.flat[6:9].tolist() == [0, 2, 2]


@pytest.mark.parametrize("shape", [(700, 401, 3), (1, 3000, 4), (90000, 4, 1)], ids=["rgb", "one-row", "narrow"])
def test_png_in_many_deflate_blocks_decodes_to_its_pixels(tmp_path, shape):
    # Images larger than one deflate block (256 KiB): the blocks, deflated apart, make one
    # valid zlib stream, the same bytes with one thread or two.
    from distmap._threads import get_num_threads, set_num_threads
    from distmap.render.png import quantize

    rng = np.random.default_rng(shape[0])
    img = rng.random(shape).astype(np.float32)
    img[: shape[0] // 2] = 0.25  # flat and noisy parts, as a render has
    n = get_num_threads()
    try:
        set_num_threads(1)
        one = encode_png(img)
        set_num_threads(2)
        two = encode_png(img)
    finally:
        set_num_threads(n)
    assert one == two
    px, bits = _decode_png(two)
    assert bits == 8
    np.testing.assert_array_equal(px, quantize(img))
    (tmp_path / "p.png").write_bytes(two)
    got = np.asarray(Image.open(tmp_path / "p.png"))
    np.testing.assert_array_equal(got.reshape(shape), quantize(img))
