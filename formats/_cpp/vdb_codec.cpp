// The .vdb value codec for whole grids: every node of a level encoded in one call, and a whole
// tree (topology and leaf buffers) decoded in one call, over OpenMP threads with the GIL
// released. Blosc frames (LZ4, byte shuffle) are made and read by blosc_lz4.h and raw buffers
// are copied; zip stays with Python's zlib (formats/_vdb_values.py).
//
// Layouts: node buffers in vdb_node.h, the tree in formats/_vdb_tree.py (OpenVDB's
// tree/RootNode.h, InternalNode.h and LeafNode.h writeTopology/writeBuffers).
#include <sys/mman.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <new>
#include <memory>
#include <vector>

#include "blosc_lz4.h"
#include "formats.h"
#include "vdb_node.h"

namespace distmap {
namespace {

using namespace vdbnode;

constexpr int64_t BLOSC_TYPESIZE = 4;  // OpenVDB passes sizeof(float) for every value type

template <typename T>
inline void put_value(uint8_t *o, T v) {
    std::memcpy(o, &v, sizeof(T));
}

template <typename T>
inline T get_value(const uint8_t *p) {
    T v;
    std::memcpy(&v, p, sizeof(T));
    return v;
}

// Eight bools (bytes 0 or 1) as the bits of one byte, the first the lowest: the products of
// the multiplier put bool j at bit 56 + j and nothing else there.
inline uint8_t pack8(const bool *b) {
    uint64_t w;
    std::memcpy(&w, b, 8);
    return uint8_t((w * 0x0102040810204080ull) >> 56);
}

inline uint8_t *put_bits(uint8_t *o, const bool *bits, int64_t nbits) {
    for (int64_t b = 0; b < nbits / 8; ++b) o[b] = pack8(bits + 8 * b);
    return o + nbits / 8;
}

// The eight bools of a mask byte (bit j to byte j).
struct Unpack8 {
    uint64_t t[256];
    Unpack8() {
        for (int v = 0; v < 256; ++v) {
            t[v] = 0;
            for (int j = 0; j < 8; ++j) t[v] |= uint64_t((v >> j) & 1) << (8 * j);
        }
    }
};
const Unpack8 UNPACK8;

inline void get_bits(bool *out, const uint8_t *m, int64_t nbits) {
    for (int64_t b = 0; b < nbits / 8; ++b) std::memcpy(out + 8 * b, &UNPACK8.t[m[b]], 8);
}

// A growing byte buffer that does not clear what it adds.
struct Bytes {
    std::unique_ptr<uint8_t[]> p;
    size_t size = 0, cap = 0;
    uint8_t *grow(size_t n) {  // room for n more bytes after `size`
        if (size + n > cap) {
            const size_t c = std::max(size + n, 2 * cap);
            std::unique_ptr<uint8_t[]> q(new uint8_t[c]);
            if (size) std::memcpy(q.get(), p.get(), size);
            p = std::move(q);
            cap = c;
        }
        return p.get() + size;
    }
};

// A new array like new_array, in transparent huge pages when it is large: a grid's tens of
// megabytes otherwise cost one page fault per 4 KiB, which took more time than decoding them.
template <typename T>
nb::ndarray<nb::numpy, T> big_array(std::initializer_list<size_t> shape) {
    size_t n = 1;
    for (size_t s : shape) n *= s;
    constexpr size_t HUGE_PAGE = size_t(1) << 21;
    const size_t bytes = n * sizeof(T);
    if (bytes < 2 * HUGE_PAGE) return new_array<T>(shape);
    void *data = nullptr;
    if (posix_memalign(&data, HUGE_PAGE, (bytes + HUGE_PAGE - 1) / HUGE_PAGE * HUGE_PAGE) != 0) throw std::bad_alloc();
#ifdef MADV_HUGEPAGE
    madvise(data, bytes, MADV_HUGEPAGE);  // a hint: without it the array is simply in small pages
#endif
    nb::capsule owner(data, [](void *p) noexcept { std::free(p); });
    return nb::ndarray<nb::numpy, T>(static_cast<T *>(data), shape.size(), shape.begin(), owner);
}

// -- encoding -------------------------------------------------------------------------------------
// The stored form of n nodes (rows order[k] of values/active/child, or rows k without an
// order), concatenated: (bytes, starts (n + 1,)) with node k in bytes[starts[k]:starts[k + 1]].
// What formats/_vdb_values.py encode_nodes wrote with mask_compress, pack_nodes and one blosc
// call per node; `blosc` false stores the values raw (no chunk size).
template <typename T>
nb::tuple encode_nodes(In<T> values, In<bool> active, In<bool> child, In<int64_t> order, T background, bool half,
                       bool mask_compressed, bool blosc_, bool with_masks) {
    if (values.ndim() != 2 || active.ndim() != 2 || values.shape(0) != active.shape(0) ||
        values.shape(1) != active.shape(1))
        throw nb::value_error("values and active must be (rows, S) alike");
    const int64_t rows = values.shape(0), size = values.shape(1);
    const bool has_child = child.size() > 0;
    if (has_child && (child.ndim() != 2 || child.shape(0) != values.shape(0) || child.shape(1) != values.shape(1)))
        throw nb::value_error("child must be (rows, S) like values, or empty");
    if (size % 8) throw nb::value_error("S must be a multiple of 8");
    const bool ordered = order.ndim() == 1 && order.shape(0) > 0;
    const int64_t n = ordered ? int64_t(order.shape(0)) : rows;
    const int64_t *ord = ordered ? order.data() : nullptr;
    for (int64_t k = 0; ordered && k < n; ++k)
        if (ord[k] < 0 || ord[k] >= rows) throw nb::value_error("order holds a row outside values");
    const T *v = values.data();
    const bool *act = active.data(), *chi = has_child ? child.data() : nullptr;
    const int64_t vsz = sizeof(T), isz = half ? 2 : vsz, msz = size / 8;
    const int64_t head_max = (with_masks ? msz : 0) + 1 + 2 * vsz + msz;
    const int64_t node_max = head_max + 8 + blosc::max_frame(size * isz) + vsz;  // + the compaction's spare write

    const int nt = omp_get_max_threads();
    std::vector<Bytes> bufs(static_cast<size_t>(nt));
    std::vector<int64_t> lens(static_cast<size_t>(n));
    int64_t *len = lens.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel num_threads(nt)
        {
            // Contiguous node ranges per thread, so the threads' buffers concatenate in order.
            const int t = omp_get_thread_num(), threads = omp_get_num_threads();
            const int64_t k0 = n * t / threads, k1 = n * (t + 1) / threads;
            Bytes &out = bufs[size_t(t)];
            out.grow(size_t(std::min<int64_t>((k1 - k0) * node_max, int64_t(1) << 24)));
            std::vector<uint8_t> stored(static_cast<size_t>((size + 1) * isz));
            blosc::Scratch scratch;
            for (int64_t k = k0; k < k1; ++k) {
                const int64_t row = ordered ? ord[k] : k;
                const T *vk = v + row * size;
                const bool *ak = act + row * size, *ck = chi ? chi + row * size : nullptr;
                T a0 = 0, a1 = 0;
                const int f = mask_compressed ? classify(vk, ak, ck, size, background, a0, a1) : 6;
                const T sel_value = a1;  // the selection compares at full precision
                if (half) {  // inactive values are written at full size, truncated to half precision
                    a0 = T(from_half(to_half(double(a0))));
                    a1 = T(from_half(to_half(double(a1))));
                }
                uint8_t *o = out.grow(size_t(node_max)), *const o0 = o;
                if (with_masks) o = put_bits(o, ak, size);
                *o++ = uint8_t(f);
                if (has_inactive0(f)) {
                    put_value(o, a0);
                    o += vsz;
                }
                if (has_inactive1(f)) {
                    put_value(o, a1);
                    o += vsz;
                }
                if (has_selection(f)) {
                    for (int64_t b = 0; b < msz; ++b) {
                        bool sel[8];
                        for (int j = 0; j < 8; ++j) sel[j] = !ak[8 * b + j] && vk[8 * b + j] == sel_value;
                        o[b] = pack8(sel);
                    }
                    o += msz;
                }
                // The values kept: the active ones, or all with flag 6 (branch-free compaction).
                uint8_t *s = blosc_ ? stored.data() : o;
                int64_t cnt = 0;
                if (f == 6) {
                    cnt = size;
                    if (half)
                        for (int64_t i = 0; i < size; ++i) {
                            const uint16_t h = to_half(double(vk[i]));
                            std::memcpy(s + 2 * i, &h, 2);
                        }
                    else
                        std::memcpy(s, vk, size_t(size) * sizeof(T));
                } else if (half) {
                    for (int64_t i = 0; i < size; ++i) {
                        const uint16_t h = to_half(double(vk[i]));
                        std::memcpy(s + 2 * cnt, &h, 2);
                        cnt += ak[i];
                    }
                } else {
                    for (int64_t i = 0; i < size; ++i) {
                        put_value(s + cnt * vsz, vk[i]);
                        cnt += ak[i];
                    }
                }
                if (!blosc_) {
                    o += cnt * isz;
                } else if (!(half && cnt == 0)) {  // OpenVDB's HalfWriter writes nothing for no values
                    const int64_t c = blosc::encode_frame(stored.data(), cnt * isz, BLOSC_TYPESIZE, o + 8, scratch);
                    std::memcpy(o, &c, 8);
                    o += 8 + c;
                }
                len[k] = o - o0;
                out.size += size_t(len[k]);
            }
        }
    }
    auto starts = new_array<int64_t>({size_t(n + 1)});
    int64_t *st = starts.data();
    st[0] = 0;
    for (int64_t k = 0; k < n; ++k) st[k + 1] = st[k] + len[k];
    auto bytes = big_array<uint8_t>({size_t(st[n])});
    {
        nb::gil_scoped_release release;
        uint8_t *o = bytes.data();
        for (auto &b : bufs) {
            if (b.size) std::memcpy(o, b.p.get(), b.size);
            o += b.size;
        }
    }
    return nb::make_tuple(bytes, starts);
}

// -- decoding -------------------------------------------------------------------------------------
constexpr int64_t UPPER_LOG2 = 5, LOWER_LOG2 = 4, LEAF_LOG2 = 3;
constexpr int64_t UPPER_SLOTS = 1 << 15, LOWER_SLOTS = 1 << 12, LEAF_SLOTS = 1 << 9;

enum Tree : int { TREE_OK = 0, TREE_REFUSED = 1 };

struct Node {
    int64_t origin[3];
    int level;                // 0 leaf, 1 lower, 2 upper
    const uint8_t *cmask;     // child mask (internal nodes)
    const uint8_t *vmask;     // value mask
    int64_t out;              // first value in the level's output
    Layout L;
};

inline void slot_origin(const int64_t *parent, int64_t slot, int64_t log2, int64_t span, int64_t *o) {
    const int64_t m = (int64_t(1) << log2) - 1;
    o[0] = parent[0] + ((slot >> (2 * log2)) & m) * span;
    o[1] = parent[1] + ((slot >> log2) & m) * span;
    o[2] = parent[2] + (slot & m) * span;
}

// Decode one node's values into out[0, size): stored values (decompressed into `tmp`), then the
// inactive ones by the node's flag. False when its blosc frame is refused.
template <typename T, bool HALF>
bool decode_node(const uint8_t *b, const Node &nd, int64_t size, T bg, T *out, std::vector<uint8_t> &tmp,
                 blosc::Scratch &scratch) {
    const Layout &L = nd.L;
    const int64_t isz = HALF ? 2 : sizeof(T), nbytes = L.count * isz;
    const uint8_t *st = b + L.data_at;
    if (L.compressed) {
        if (int64_t(tmp.size()) < nbytes) tmp.resize(size_t(nbytes));
        if (blosc::decode_frame(b + L.data_at, L.data_len, tmp.data(), nbytes, scratch) != blosc::Frame::OK)
            return false;
        st = tmp.data();
    }
    auto stored = [st](int64_t p) -> T {
        if constexpr (HALF) {
            uint16_t h;
            std::memcpy(&h, st + 2 * p, 2);
            return T(from_half(h));
        } else {
            return get_value<T>(st + p * sizeof(T));
        }
    };
    if (L.count == size) {
        if constexpr (HALF)
            for (int64_t i = 0; i < size; ++i) out[i] = stored(i);
        else
            std::memcpy(out, st, size_t(size) * sizeof(T));
        return true;
    }
    const T iv0 = L.iv0_at >= 0 ? get_value<T>(b + L.iv0_at) : (L.flag == 0 ? bg : T(-bg));
    const T iv1 = L.iv1_at >= 0 ? get_value<T>(b + L.iv1_at) : bg;
    const uint8_t *sel = L.sel_at >= 0 ? b + L.sel_at : nullptr;
    int64_t p = 0;
    for (int64_t w = 0; w < size / 8; ++w) {
        const unsigned am = nd.vmask[w], sm = sel ? sel[w] : 0u;
        T *o = out + 8 * w;
        if (am == 0xff) {
            for (int j = 0; j < 8; ++j) o[j] = stored(p + j);
            p += 8;
            continue;
        }
        for (int j = 0; j < 8; ++j) {
            if ((am >> j) & 1)
                o[j] = stored(p++);
            else
                o[j] = ((sm >> j) & 1) ? iv1 : iv0;
        }
    }
    return true;
}

template <typename T>
bool decode_node(const uint8_t *b, const Node &nd, int64_t size, bool half, T bg, T *out, std::vector<uint8_t> &tmp,
                 blosc::Scratch &scratch) {
    return half ? decode_node<T, true>(b, nd, size, bg, out, tmp, scratch)
                : decode_node<T, false>(b, nd, size, bg, out, tmp, scratch);
}

// A tree's upper nodes (with their lower nodes and leaf masks) from byte `pos` of buf, then its
// leaf buffers: what formats/_vdb_tree.py decode_tree reads node by node. Returns (status, end,
// leaf_origins (N, 3) int32, leaf_values (N, 512) T, leaf_active (N, 512) bool, tile_origins
// (M, 3) int32, tile_levels (M,) uint8, tile_values (M,) float64, tile_active (M,) bool) with
// the tiles of the internal nodes in file order. Any irregularity (truncation, an unaligned
// origin, a bad flag or raw size, a blosc frame that is not LZ4 or does not decode) gives
// TREE_REFUSED and empty arrays: the caller then reads the tree the slow way, which names what
// is wrong or decodes the frames it can.
template <typename T>
nb::tuple decode_tree(In<uint8_t> buf, int64_t pos, int64_t n_up, T bg, bool half, bool mask_compressed,
                      bool chunked) {
    const uint8_t *b = buf.data();
    const int64_t end = buf.shape(0), vsz = sizeof(T), isz = half ? 2 : vsz;
    std::vector<Node> internal, leaves;
    int status = TREE_OK;
    int64_t p = pos;
    int64_t n_up_vals = 0, n_lo_vals = 0;
    {
        nb::gil_scoped_release release;
        auto scan = [&](Node &nd, int64_t size, bool with_masks) {
            const int64_t active = popcount(nd.vmask, size / 8);
            return scan_one(b, end, p, size, active, vsz, isz, with_masks, mask_compressed, chunked, half, nd.L) ==
                   SCAN_OK;
        };
        if (pos < 0 || pos > end || n_up < 0) status = TREE_REFUSED;
        for (int64_t u = 0; u < n_up && status == TREE_OK; ++u) {
            if (12 + 2 * UPPER_SLOTS / 8 > end - p) { status = TREE_REFUSED; break; }
            Node up{};
            for (int d = 0; d < 3; ++d) {
                up.origin[d] = int32_t(blosc::rd32(b + p + 4 * d));
                if (up.origin[d] % 4096) status = TREE_REFUSED;
            }
            up.level = 2;
            up.cmask = b + p + 12;
            up.vmask = up.cmask + UPPER_SLOTS / 8;
            p += 12 + 2 * UPPER_SLOTS / 8;
            if (status != TREE_OK || !scan(up, UPPER_SLOTS, false)) { status = TREE_REFUSED; break; }
            up.out = n_up_vals;
            n_up_vals += UPPER_SLOTS;
            internal.push_back(up);
            for (int64_t s = 0; s < UPPER_SLOTS && status == TREE_OK; ++s) {
                if (!bit(up.cmask, s)) continue;
                Node lo{};
                slot_origin(up.origin, s, UPPER_LOG2, 128, lo.origin);
                if (2 * LOWER_SLOTS / 8 > end - p) { status = TREE_REFUSED; break; }
                lo.level = 1;
                lo.cmask = b + p;
                lo.vmask = b + p + LOWER_SLOTS / 8;
                p += 2 * LOWER_SLOTS / 8;
                if (!scan(lo, LOWER_SLOTS, false)) { status = TREE_REFUSED; break; }
                lo.out = n_lo_vals;
                n_lo_vals += LOWER_SLOTS;
                internal.push_back(lo);
                const int64_t children = popcount(lo.cmask, LOWER_SLOTS / 8);
                if (children * 64 > end - p) { status = TREE_REFUSED; break; }
                for (int64_t c = 0; c < LOWER_SLOTS; ++c) {
                    if (!bit(lo.cmask, c)) continue;
                    Node lf{};
                    slot_origin(lo.origin, c, LOWER_LOG2, 8, lf.origin);
                    lf.level = 0;
                    lf.cmask = nullptr;
                    lf.vmask = b + p;
                    p += 64;
                    leaves.push_back(lf);
                }
            }
        }
        for (size_t k = 0; k < leaves.size() && status == TREE_OK; ++k) {
            leaves[k].out = int64_t(k) * LEAF_SLOTS;
            if (!scan(leaves[k], LEAF_SLOTS, true)) status = TREE_REFUSED;
        }
    }
    const size_t nl = status == TREE_OK ? leaves.size() : 0;
    auto leaf_origins = new_array<int32_t>({nl, 3});
    auto leaf_values = big_array<T>({nl, size_t(LEAF_SLOTS)});
    auto leaf_active = big_array<bool>({nl, size_t(LEAF_SLOTS)});
    std::vector<T> up_vals, lo_vals;
    std::vector<int64_t> t_o;
    std::vector<uint8_t> t_l, t_a;
    std::vector<double> t_v;
    if (status == TREE_OK) {
        nb::gil_scoped_release release;
        up_vals.resize(size_t(n_up_vals));
        lo_vals.resize(size_t(n_lo_vals));
        T *lv = leaf_values.data();
        int32_t *lo = leaf_origins.data();
        bool *la = leaf_active.data();
        const int64_t n_int = int64_t(internal.size()), n_all = n_int + int64_t(nl);
        std::atomic<bool> failed{false};
#pragma omp parallel
        {
            std::vector<uint8_t> tmp;
            blosc::Scratch scratch;
#pragma omp for schedule(dynamic, 64)
            for (int64_t k = 0; k < n_all; ++k) {
                if (failed.load(std::memory_order_relaxed)) continue;
                bool ok;
                if (k < n_int) {
                    const Node &nd = internal[size_t(k)];
                    T *out = nd.level == 2 ? up_vals.data() + nd.out : lo_vals.data() + nd.out;
                    ok = decode_node(b, nd, nd.level == 2 ? UPPER_SLOTS : LOWER_SLOTS, half, bg, out, tmp, scratch);
                } else {
                    const int64_t l = k - n_int;
                    const Node &nd = leaves[size_t(l)];
                    ok = decode_node(b, nd, LEAF_SLOTS, half, bg, lv + nd.out, tmp, scratch);
                    for (int d = 0; d < 3; ++d) lo[3 * l + d] = int32_t(nd.origin[d]);
                    get_bits(la + nd.out, nd.vmask, LEAF_SLOTS);
                }
                if (!ok) failed.store(true, std::memory_order_relaxed);
            }
        }
        if (failed.load()) status = TREE_REFUSED;
        // Tiles: slots of internal nodes that hold no child and are active or not the background.
        for (int64_t k = 0; k < n_int && status == TREE_OK; ++k) {
            const Node &nd = internal[size_t(k)];
            const bool upper = nd.level == 2;
            const int64_t slots = upper ? UPPER_SLOTS : LOWER_SLOTS;
            const T *vals = upper ? up_vals.data() + nd.out : lo_vals.data() + nd.out;
            for (int64_t s = 0; s < slots; ++s) {
                if (bit(nd.cmask, s)) continue;
                const bool a = bit(nd.vmask, s);
                if (!a && vals[s] == bg) continue;
                int64_t o[3];
                slot_origin(nd.origin, s, upper ? UPPER_LOG2 : LOWER_LOG2, upper ? 128 : 8, o);
                t_o.insert(t_o.end(), o, o + 3);
                t_l.push_back(uint8_t(nd.level));
                t_v.push_back(double(vals[s]));
                t_a.push_back(a);
            }
        }
    }
    const size_t nt = status == TREE_OK ? t_l.size() : 0;
    auto tile_origins = new_array<int32_t>({nt, 3});
    auto tile_levels = new_array<uint8_t>({nt});
    auto tile_values = new_array<double>({nt});
    auto tile_active = new_array<bool>({nt});
    for (size_t k = 0; k < nt; ++k) {
        for (int d = 0; d < 3; ++d) tile_origins.data()[3 * k + d] = int32_t(t_o[3 * k + d]);
        tile_levels.data()[k] = t_l[k];
        tile_values.data()[k] = t_v[k];
        tile_active.data()[k] = t_a[k] != 0;
    }
    if (status != TREE_OK) {
        auto empty_o = new_array<int32_t>({0, 3});
        auto empty_v = new_array<T>({0, size_t(LEAF_SLOTS)});
        auto empty_a = new_array<bool>({0, size_t(LEAF_SLOTS)});
        return nb::make_tuple(status, p, empty_o, empty_v, empty_a, tile_origins, tile_levels, tile_values,
                              tile_active);
    }
    return nb::make_tuple(status, p, leaf_origins, leaf_values, leaf_active, tile_origins, tile_levels, tile_values,
                          tile_active);
}

// -- single frames (for tests against python-blosc) -------------------------------------------------
nb::ndarray<nb::numpy, uint8_t> blosc_encode(In<uint8_t> raw, int64_t typesize) {
    if (raw.ndim() != 1) throw nb::value_error("raw must be a 1-D uint8 array");
    if (typesize < 1 || typesize > blosc::MAX_TYPESIZE) throw nb::value_error("typesize must be 1..255");
    const int64_t n = raw.shape(0);
    if (n > (int64_t(1) << 30)) throw nb::value_error("raw is over 1 GiB");
    std::vector<uint8_t> out(size_t(blosc::max_frame(n)));
    int64_t len;
    {
        nb::gil_scoped_release release;
        blosc::Scratch s;
        len = blosc::encode_frame(raw.data(), n, typesize, out.data(), s);
    }
    auto a = new_array<uint8_t>({size_t(len)});
    std::memcpy(a.data(), out.data(), size_t(len));
    return a;
}

nb::tuple blosc_decode(In<uint8_t> frame, int64_t nbytes) {
    if (frame.ndim() != 1) throw nb::value_error("frame must be a 1-D uint8 array");
    if (nbytes < 0 || nbytes > (int64_t(1) << 31)) throw nb::value_error("nbytes must be 0..2**31");
    const int64_t len = frame.shape(0);
    // Allocate only what the frame's own header agrees to.
    const bool plausible = len >= blosc::HEADER && int64_t(blosc::rd32(frame.data() + 4)) == nbytes;
    auto out = new_array<uint8_t>({size_t(plausible ? nbytes : 0)});
    int st = int(blosc::Frame::CORRUPT);
    if (plausible) {
        nb::gil_scoped_release release;
        blosc::Scratch s;
        st = int(blosc::decode_frame(frame.data(), len, out.data(), nbytes, s));
    }
    return nb::make_tuple(st, out);
}

}  // namespace

void bind_vdb_codec(nb::module_ &m) {
    m.attr("TREE_OK") = int(TREE_OK);
    m.attr("FRAME_OK") = int(blosc::Frame::OK);
    m.attr("FRAME_CORRUPT") = int(blosc::Frame::CORRUPT);
    m.attr("FRAME_UNSUPPORTED") = int(blosc::Frame::UNSUPPORTED);
#define EN_ARGS nb::arg("values").noconvert(), nb::arg("active"), nb::arg("child"), nb::arg("order"), \
    nb::arg("background"), nb::arg("half"), nb::arg("mask_compressed"), nb::arg("blosc"), nb::arg("with_masks")
    m.def("encode_value_nodes", &encode_nodes<float>, EN_ARGS);
    m.def("encode_value_nodes", &encode_nodes<double>, EN_ARGS,
          "The stored form of n nodes' value buffers, concatenated: (bytes, starts).");
#undef EN_ARGS
#define DT_ARGS nb::arg("buf"), nb::arg("pos"), nb::arg("n_up"), nb::arg("background"), nb::arg("half"), \
    nb::arg("mask_compressed"), nb::arg("chunked")
    m.def("decode_tree_float", &decode_tree<float>, DT_ARGS);
    m.def("decode_tree_double", &decode_tree<double>, DT_ARGS,
          "A tree's internal nodes and leaf buffers in one pass; status TREE_OK or refused.");
#undef DT_ARGS
    m.def("blosc_encode", &blosc_encode, nb::arg("raw"), nb::arg("typesize"),
          "One blosc1 frame (LZ4, byte shuffle, one block) of raw bytes.");
    m.def("blosc_decode", &blosc_decode, nb::arg("frame"), nb::arg("nbytes"),
          "(status, bytes) of one blosc1 frame of LZ4 blocks; status FRAME_OK, FRAME_CORRUPT or FRAME_UNSUPPORTED.");
}

}  // namespace distmap
