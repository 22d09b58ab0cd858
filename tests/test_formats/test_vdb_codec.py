"""The compiled .vdb value codec (formats/_cpp/vdb_codec.cpp, blosc_lz4.h) against independent
decoders: python-blosc (c-blosc and liblz4) for the frames, numpy for half floats, the
node-by-node Python path and the older kernels for the node bytes and trees.
"""

from __future__ import annotations

import struct

import blosc
import numpy as np
import pytest
from conftest import dense_sphere_grid

from distmap.formats import _native as N
from distmap.formats import _vdb_kernels as K
from distmap.formats import _vdb_meta as M
from distmap.formats import _vdb_tree, vdb
from distmap.formats._vdb_stream import ByteReader
from distmap.formats._vdb_values import ValueCodec, encode_nodes
from distmap.formats.grid import Grid, GridClass
from distmap.formats.transform import Transform

SIZES = [0, 1, 3, 4, 5, 64, 100, 127, 128, 129, 130, 131, 200, 511, 512, 513, 514, 2048, 2050, 4097, 32768,
         131072, 262147]


def payload(kind: str, n: int, rng) -> bytes:
    if kind == "random":  # incompressible
        return rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    if kind == "zeros":
        return bytes(n)
    if kind == "smooth":  # float32 samples of a smooth function: what shuffle + LZ4 is for
        return np.sin(np.arange(n // 4 + 1) * 0.01).astype(np.float32).tobytes()[:n]
    if kind == "period3":  # short-period repeats: matches that overlap their own output
        return (b"abc" * (n // 3 + 1))[:n]
    if kind == "level_set":  # a narrow band's values, a few distinct levels
        return rng.choice(np.float32([0.3, -0.3, 0.1, -0.1, 0.0]), n // 4 + 1).tobytes()[:n]
    raise ValueError(kind)


KINDS = ["random", "zeros", "smooth", "period3", "level_set"]


def test_our_frames_decode_with_python_blosc():
    rng = np.random.default_rng(3)
    for ts in (1, 2, 4, 8, 16, 17):
        for n in SIZES:
            for kind in KINDS:
                raw = payload(kind, n, rng)
                frame = N.blosc_encode(np.frombuffer(raw, np.uint8), ts).tobytes()
                assert blosc.decompress(frame) == raw, (ts, n, kind)
                version, versionlz, flags, typesize, nbytes, _, cbytes = struct.unpack_from("<BBBBIII", frame)
                assert (version, versionlz, flags >> 5, typesize, nbytes, cbytes) == (2, 1, 1, ts, n, len(frame))
                assert len(frame) <= n + 16  # never more than a MEMCPYED frame
                st, back = N.blosc_decode(np.frombuffer(frame, np.uint8), n)
                assert st == N.FRAME_OK and back.tobytes() == raw
    # Compressible data is compressed, and about as well as c-blosc does (same algorithm).
    raw = payload("smooth", 2048, rng)
    ours = N.blosc_encode(np.frombuffer(raw, np.uint8), 4).size
    theirs = len(blosc.compress(raw, typesize=4, clevel=9, cname="lz4", shuffle=blosc.SHUFFLE))
    assert ours < 0.8 * len(raw) and ours <= 1.02 * theirs


@pytest.mark.parametrize("cname", ["lz4", "lz4hc"])
@pytest.mark.parametrize("shuffle", [blosc.NOSHUFFLE, blosc.SHUFFLE], ids=["noshuffle", "shuffle"])
@pytest.mark.parametrize("clevel", [0, 1, 5, 9])
def test_python_blosc_frames_decode_with_ours(clevel, shuffle, cname):
    rng = np.random.default_rng(clevel)
    for ts in (1, 2, 3, 4, 8, 16, 17, 32):
        for n in SIZES + [1 << 20]:  # a MiB makes several blocks
            for kind in KINDS:
                raw = payload(kind, n, rng)
                frame = blosc.compress(raw, typesize=ts, clevel=clevel, cname=cname, shuffle=shuffle)
                st, back = N.blosc_decode(np.frombuffer(frame, np.uint8), n)
                assert st == N.FRAME_OK, (ts, n, kind, frame[:16].hex())
                assert back.tobytes() == raw, (ts, n, kind)


def test_frames_of_other_codecs_and_filters_are_left_to_python_blosc():
    raw = payload("smooth", 4096, np.random.default_rng(0))
    for cname in ("blosclz", "zlib", "zstd"):
        frame = blosc.compress(raw, typesize=4, clevel=5, cname=cname)
        st, _ = N.blosc_decode(np.frombuffer(frame, np.uint8), len(raw))
        assert st == N.FRAME_UNSUPPORTED, cname
    frame = blosc.compress(raw, typesize=4, clevel=5, cname="lz4", shuffle=blosc.BITSHUFFLE)
    assert N.blosc_decode(np.frombuffer(frame, np.uint8), len(raw))[0] == N.FRAME_UNSUPPORTED


def test_damaged_frames_are_refused_or_read_as_c_blosc_reads_them():
    """Ours never accepts a frame c-blosc refuses, nor reads one differently."""
    rng = np.random.default_rng(11)
    accepted = refused = 0
    for kind in ("smooth", "level_set", "period3"):
        raw = payload(kind, 2048, rng)
        good = N.blosc_encode(np.frombuffer(raw, np.uint8), 4).tobytes()
        for trial in range(300):
            bad = bytearray(good)
            for _ in range(int(rng.integers(1, 4))):
                bad[int(rng.integers(16, len(bad)))] ^= int(rng.integers(1, 256))
            st, back = N.blosc_decode(np.frombuffer(bytes(bad), np.uint8), len(raw))
            if st == N.FRAME_OK:
                accepted += 1
                assert blosc.decompress(bytes(bad)) == back.tobytes(), (kind, trial)
            else:
                refused += 1
        for cut in range(0, len(good), 37):  # truncated frames
            assert N.blosc_decode(np.frombuffer(good[:cut], np.uint8), len(raw))[0] == N.FRAME_CORRUPT
    assert accepted > 0 and refused > 0
    # A header that claims other sizes is refused before anything is allocated for it.
    frame = bytearray(N.blosc_encode(np.frombuffer(raw, np.uint8), 4).tobytes())
    st, back = N.blosc_decode(np.frombuffer(bytes(frame), np.uint8), 1 << 30)
    assert st == N.FRAME_CORRUPT and back.size == 0


# -- node buffers ---------------------------------------------------------------------------
def nodes(rng, n, size, dtype, bg, *, with_child):
    """Nodes with every MaskCompress case: zero to three+ distinct inactive values (the
    background, its negative, others, a NaN), dense to empty active masks, child slots."""
    levels = np.array([bg, -bg, 0.125, -2.5, 0.0], dtype=dtype)
    v = np.empty((n, size), dtype=dtype)
    for k in range(n):
        pick = levels[rng.permutation(levels.size)[: 1 + k % 4]]
        v[k] = pick[rng.integers(0, pick.size, size)]
    active = rng.random((n, size)) < np.array([0.0, 0.5, 0.95, 1.0])[np.arange(n) % 4][:, None]
    child = (rng.random((n, size)) < 0.05) & ~active if with_child else np.zeros((n, size), bool)
    v[3, 11] = np.nan  # an inactive NaN: the node keeps every value
    active[3, 11] = child[3, 11] = False
    return v, active, child


def _expected_raw_nodes(v, active, child, bg, half, with_masks):
    """The node bytes the older kernels assemble (mask_compress + pack_nodes, values inline)."""
    n, size = v.shape
    flags, iv0, iv1, sel = K.mask_compress(v, active, child, v.dtype.type(bg))
    keep = active | (flags == 6)[:, None]
    with np.errstate(over="ignore"):
        stored = v.astype("<f2") if half else v
        if half:
            iv0 = iv0.astype(np.float16).astype(v.dtype)
            iv1 = iv1.astype(np.float16).astype(v.dtype)
    isz = stored.dtype.itemsize
    vsz = v.dtype.itemsize
    out, _, hdr, _ = K.pack_nodes(stored.view(np.uint8).reshape(n, size, isz), keep, flags,
                                  iv0.view(np.uint8).reshape(n, vsz), iv1.view(np.uint8).reshape(n, vsz),
                                  sel, active, with_masks, True)
    return out.tobytes(), hdr, keep


@pytest.mark.parametrize("half", [False, True], ids=["full", "half"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("size,with_child", [(512, False), (4096, True)], ids=["leaves", "internal"])
def test_encoded_nodes_match_the_older_kernels(dtype, half, size, with_child):
    rng = np.random.default_rng(5)
    v, active, child = nodes(rng, 60, size, dtype, 0.3, with_child=with_child)
    with_masks = not with_child
    want, hdr, keep = _expected_raw_nodes(v, active, child, 0.3, half, with_masks)
    c = child if with_child else np.zeros((0, 0), bool)
    got, starts = N.encode_value_nodes(v, active, c, np.zeros(0, np.int64), 0.3, half, True, False, with_masks)
    assert got.tobytes() == want and np.array_equal(starts, hdr)
    # Blosc: the same headers, then int64 size and a frame python-blosc decodes to the values.
    got, starts = N.encode_value_nodes(v, active, c, np.zeros(0, np.int64), 0.3, half, True, True, with_masks)
    isz = 2 if half else v.dtype.itemsize
    for k in range(v.shape[0]):
        node = got[starts[k] : starts[k + 1]].tobytes()
        head = want[hdr[k] : hdr[k + 1] - int(keep[k].sum()) * isz]
        assert node.startswith(head), k
        values = want[hdr[k + 1] - int(keep[k].sum()) * isz : hdr[k + 1]]
        if half and not values:
            assert node == head  # OpenVDB's HalfWriter writes nothing for no values
            continue
        (c_len,) = struct.unpack_from("<q", node, len(head))
        assert c_len == len(node) - len(head) - 8
        assert blosc.decompress(node[len(head) + 8 :]) == values, k
    # An order picks rows without gathering them.
    order = rng.permutation(v.shape[0])[:25].astype(np.int64)
    a, _ = N.encode_value_nodes(v, active, c, order, 0.3, half, True, True, with_masks)
    b, _ = N.encode_value_nodes(v[order], active[order], child[order] if with_child else c, np.zeros(0, np.int64),
                                0.3, half, True, True, with_masks)
    assert a.tobytes() == b.tobytes()


def test_half_floats_round_as_numpy_does(tmp_path):
    """Every float32 exponent, ties, subnormals, overflow; float64 values that a float32
    step would round twice. Written as half, read back: numpy's float16 cast, bit for bit."""
    rng = np.random.default_rng(9)
    bits = rng.integers(0, 2**32, 512 * 40, dtype=np.uint64).astype(np.uint32)
    f32 = bits.view(np.float32)
    f32 = f32[np.abs(f32) < 65519]  # beyond, half is inf, which the reader refuses
    specials = np.float32([0.0, -0.0, 65504, 65519.99, -65519.99, 6.1e-5, 6.0e-8, 5.96e-8, 2.98e-8,
                           2.99e-8, 1e-45, 1.0 + 2**-11, 1.0 + 3 * 2**-11, 2049.0, 2051.0])
    halfway = (np.arange(-30000, 30000, 7, dtype=np.float32) + 0.5)  # ties between halves near 2048..
    f32 = np.concatenate([specials, halfway / 8, f32])
    x64 = 1.0 + 2.0**-11 + 2.0**-40 * rng.integers(1, 2**10, 2000)  # just above a tie: rounds up
    for values in (f32, x64, -x64):
        n = values.size // 512 * 512
        v = values[:n].reshape(-1, 8, 8, 8)
        g = Grid(np.arange(v.shape[0])[:, None] * np.array([8, 0, 0]), v, np.ones(v.shape, bool),
                 transform=Transform.uniform(1.0), background=0.0, grid_class=GridClass.UNKNOWN, name="h")
        for compression in ("none", "blosc"):
            p = tmp_path / f"h_{compression}.vdb"
            vdb.write(p, g, half=True, compression=compression)
            back = vdb.read(p)["h"].leaf_values
            with np.errstate(over="ignore"):
                want = v.astype(np.float16).astype(v.dtype)
            assert np.array_equal(back.view(np.uint8), want.view(np.uint8)), compression


# -- whole trees --------------------------------------------------------------------------------
def _grids():
    """A level set, a float64 one, and a fog with leaves and tiles at all three levels."""
    sphere = dense_sphere_grid(radius=1.0, voxel_size=0.05, center=(0.05, -0.1, 0.2))
    d64 = dense_sphere_grid(radius=0.5, voxel_size=0.05, dtype="float64").replace(name="double")
    rng = np.random.default_rng(4)
    values = rng.random((3, 8, 8, 8)).astype(np.float32)
    active = rng.random((3, 8, 8, 8)) < 0.7
    values[~active] = 0.5
    fog = Grid([[0, 0, 0], [-8, 16, 0], [128, 0, 8]], values, active, transform=Transform.uniform(0.1),
               background=0.0, grid_class=GridClass.FOG_VOLUME, name="fog",
               tile_origins=[[8, 8, 8], [256, 128, 0], [4096, 0, 0], [16, 0, 0]], tile_levels=[1, 2, 3, 1],
               tile_values=[0.25, 0.75, 1.0, 0.125], tile_active=[True, False, True, False])
    return [sphere, fog, d64]


def _tree_fields(t):
    return {k: getattr(t, k) for k in ("leaf_origins", "leaf_values", "leaf_active", "tile_origins", "tile_levels",
                                       "tile_values", "tile_active")}


@pytest.mark.parametrize("active_mask", [True, False], ids=["mask", "nomask"])
@pytest.mark.parametrize("half", [False, True], ids=["full", "half"])
@pytest.mark.parametrize("compression", ["blosc", "none"])
def test_one_pass_tree_decode_matches_node_by_node(tmp_path, compression, half, active_mask, monkeypatch):
    p = tmp_path / "g.vdb"
    vdb.write(p, _grids(), compression=compression, half=half, active_mask=active_mask)
    raw = p.read_bytes()
    calls = []
    native = _vdb_tree._decode_nodes_native

    def spy(*args):
        out = native(*args)
        calls.append(out is not None)
        return out

    def read_trees():
        r = ByteReader(raw, source="g")
        M.read_header(r)
        M.read_metadata(r, "file")
        trees = []
        for i in range(r.i32("count")):
            gd = M.read_descriptor(r, i)  # each grid follows its descriptor
            flags = r.u32("flags")
            M.read_metadata(r, "meta")
            M.read_transform(r, "xform")
            dtype = np.dtype("<f8") if gd.type_name == "Tree_double_5_4_3" else np.dtype("<f4")
            trees.append(_vdb_tree.decode_tree(r, lambda bg: ValueCodec(dtype, gd.half, flags, bg), "grid"))
            assert r.pos == gd.end_pos
        return trees

    monkeypatch.setattr(_vdb_tree, "_decode_nodes_native", spy)
    fast = read_trees()
    assert calls == [True] * 3  # the one-pass decoder read every grid
    monkeypatch.setattr(_vdb_tree, "_decode_nodes_native", lambda *a: None)
    slow = read_trees()
    for a, b in zip(fast, slow):
        for (name, x), y in zip(_tree_fields(a).items(), _tree_fields(b).values()):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=True), name


def _leaf_chunks(raw: bytes, block_pos: int, end_pos: int):
    """(offset of the int64 size, values size) of each leaf buffer's chunk, float32 blosc."""
    out, p = [], block_pos
    while p < end_pos:
        count = int(np.unpackbits(np.frombuffer(raw[p : p + 64], np.uint8)).sum())
        f = raw[p + 64]
        p += 65 + 4 * (f in (2, 4, 5)) + 4 * (f == 5) + 64 * (f in (3, 4, 5))
        n = 512 if f == 6 else count
        (c,) = struct.unpack_from("<q", raw, p)
        out.append((p, n * 4))
        p += 8 + abs(c)
    return out


def test_files_with_frames_of_other_codecs_still_read(tmp_path):
    """Leaf frames re-made with BloscLZ (older writers' default): the one-pass decoder
    refuses them and the node-by-node path reads the file as before."""
    g = dense_sphere_grid(radius=1.0, voxel_size=0.05)
    p = tmp_path / "g.vdb"
    vdb.write(p, g)
    raw = p.read_bytes()
    r = ByteReader(raw, source="g")
    M.read_header(r)
    M.read_metadata(r, "file")
    start = r.pos + 4
    r.i32("count")
    gd = M.read_descriptor(r, 0)
    pieces, q = [raw[: gd.block_pos]], gd.block_pos
    for at, nbytes in _leaf_chunks(raw, gd.block_pos, gd.end_pos):
        (c,) = struct.unpack_from("<q", raw, at)
        values = blosc.decompress(raw[at + 8 : at + 8 + c])
        assert len(values) == nbytes
        frame = blosc.compress(values, typesize=4, clevel=9, cname="blosclz")
        pieces += [raw[q:at], struct.pack("<q", len(frame)), frame]
        q = at + 8 + c
    pieces.append(raw[q:])
    body = b"".join(pieces)
    end = gd.end_pos + len(body) - len(raw)
    desc = M.encode_descriptor(gd.unique_name, "Tree_float_5_4_3", False, "", gd.grid_pos, gd.block_pos, end)
    body = body[:start] + desc + body[start + len(desc) :]
    other = tmp_path / "blosclz.vdb"
    other.write_bytes(body)
    got = vdb.read(other)["surface"]
    assert got.equals(vdb.read(p)["surface"]) and got.equals(g)
    # ...and that file went down the slow path (the fast one refused it).
    r = ByteReader(body, source="x")
    M.read_header(r)
    M.read_metadata(r, "file")
    r.i32("count")
    M.read_descriptor(r, 0)
    r.seek(gd.grid_pos, "grid")
    r.u32("flags")
    M.read_metadata(r, "meta")
    M.read_transform(r, "xform")
    r.i32("buffers")
    r.scalar(np.float32, "bg")
    r.u32("tiles")
    n_up = r.u32("children")
    status = N.decode_tree_float(np.frombuffer(body, np.uint8), r.pos, n_up, g.background, False, True, True)[0]
    assert status != N.TREE_OK


def test_encode_nodes_keeps_its_parts_contract():
    """per_node parts index each node's bytes; without it one part holds them all."""
    rng = np.random.default_rng(2)
    v, active, child = nodes(rng, 30, 4096, "float32", 0.3, with_child=True)
    codec = ValueCodec(np.dtype("float32"), False, M.COMPRESS_BLOSC | M.COMPRESS_ACTIVE_MASK, 0.3)
    parts: list = [b"x"]
    starts = encode_nodes(v, active, child, codec, with_masks=False, parts=parts, per_node=True)
    assert len(starts) == 31 and starts[0] == 1 and starts[-1] == len(parts)
    whole: list = []
    encode_nodes(v, active, child, codec, with_masks=False, parts=whole)
    assert len(whole) == 1 and b"".join(bytes(x) for x in parts[1:]) == bytes(whole[0])
