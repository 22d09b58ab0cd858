// The per-node byte work of the .vdb value-buffer codec (port of formats/_vdb_kernels.py):
// OpenVDB's io/Compression.h MaskCompress, writeCompressedValues and readCompressedValues,
// over many nodes at once, so that Python loops over nodes only to call zlib or blosc.
//
// Per-node layout (S values per node, M = S/8 mask bytes):
//   [value mask, M bytes (leaf buffers only)] uint8 flag
//   [inactive value 0 (flags 2, 4, 5)] [inactive value 1 (flag 5)]   (vsz bytes each)
//   [selection mask, M bytes (flags 3, 4, 5)] values: [int64 chunk size (zip/blosc)] bytes
#include <cstring>
#include <vector>

#include "formats.h"
#include "vdb_node.h"

namespace distmap {
namespace {

using vdbnode::SCAN_BAD_FLAG;
using vdbnode::SCAN_BAD_RAW_SIZE;
using vdbnode::SCAN_OK;
using vdbnode::SCAN_TRUNCATED;

void check_nodes(const char *name, size_t ndim, size_t n, size_t s, size_t want_n, size_t want_s) {
    if (ndim != 2 || n != want_n || s != want_s)
        throw nb::value_error((std::string(name) + " must be (n, S) like values").c_str());
}

// MaskCompress per node: flags, the two inactive values and the selection masks. Distinct
// inactive values are counted in slot order with exact comparisons, stopping at three, as
// OpenVDB does; a NaN among them stores every value (flag 6).
template <typename T>
nb::tuple mask_compress(In<T> values, In<bool> active, In<bool> child, T background) {
    if (values.ndim() != 2) throw nb::value_error("values must be (n, S)");
    const int64_t n = values.shape(0), size = values.shape(1);
    check_nodes("active", active.ndim(), active.shape(0), active.shape(1), n, size);
    check_nodes("child", child.ndim(), child.shape(0), child.shape(1), n, size);
    auto flags = new_array<uint8_t>({size_t(n)});
    auto iv0 = new_array<T>({size_t(n)});
    auto iv1 = new_array<T>({size_t(n)});
    auto selection = new_array<bool>({size_t(n), size_t(size)});
    uint8_t *fl = flags.data();
    T *o0 = iv0.data(), *o1 = iv1.data();
    bool *sel = selection.data();
    const T *v = values.data();
    const bool *act = active.data(), *chi = child.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t k = 0; k < n; ++k) {
            const T *vk = v + k * size;
            const bool *ak = act + k * size, *ck = chi + k * size;
            T a0, a1;
            const int f = vdbnode::classify(vk, ak, ck, size, background, a0, a1);
            fl[k] = uint8_t(f);
            o0[k] = a0;
            o1[k] = a1;
            bool *sk = sel + k * size;
            for (int64_t i = 0; i < size; ++i) sk[i] = (f == 3 || f == 4 || f == 5) && !ak[i] && vk[i] == a1;
        }
    }
    return nb::make_tuple(flags, iv0, iv1, selection);
}

// Pack a row of bools into bytes, least significant bit first; returns the position after.
inline int64_t put_bits(uint8_t *out, int64_t pos, const bool *bits, int64_t nbits) {
    for (int64_t b = 0; b < nbits / 8; ++b) {
        uint8_t byte = 0;
        for (int j = 0; j < 8; ++j)
            if (bits[b * 8 + j]) byte |= uint8_t(1u << j);
        out[pos + b] = byte;
    }
    return pos + nbits / 8;
}

// Assemble the per-node bytes of n nodes: headers (and values when `inline_`) in `out`,
// gathered values in `data` otherwise; hdr/dat (n + 1,) are each node's byte ranges.
nb::tuple pack_nodes(In<uint8_t> stored, In<bool> keep, In<uint8_t> flags, In<uint8_t> iv0b, In<uint8_t> iv1b,
                     In<bool> selection, In<bool> masks, bool with_masks, bool inline_) {
    if (stored.ndim() != 3) throw nb::value_error("stored must be (n, S, isz) uint8");
    const int64_t n = stored.shape(0), size = stored.shape(1), isz = stored.shape(2);
    check_nodes("keep", keep.ndim(), keep.shape(0), keep.shape(1), n, size);
    check_nodes("selection", selection.ndim(), selection.shape(0), selection.shape(1), n, size);
    check_nodes("masks", masks.ndim(), masks.shape(0), masks.shape(1), n, size);
    if (flags.ndim() != 1 || int64_t(flags.shape(0)) != n || iv0b.ndim() != 2 || int64_t(iv0b.shape(0)) != n ||
        iv1b.ndim() != 2 || int64_t(iv1b.shape(0)) != n || iv1b.shape(1) != iv0b.shape(1))
        throw nb::value_error("flags must be (n,), iv0b and iv1b (n, vsz)");
    const int64_t vsz = iv0b.shape(1), msz = size / 8;
    auto hdr = new_array<int64_t>({size_t(n + 1)});
    auto dat = new_array<int64_t>({size_t(n + 1)});
    int64_t *h = hdr.data(), *d = dat.data();
    const uint8_t *fl = flags.data(), *st = stored.data(), *i0 = iv0b.data(), *i1 = iv1b.data();
    const bool *kp = keep.data(), *se = selection.data(), *ma = masks.data();
    {
        nb::gil_scoped_release release;
        h[0] = d[0] = 0;
        for (int64_t k = 0; k < n; ++k) {
            int64_t cnt = 0;
            for (int64_t i = 0; i < size; ++i) cnt += kp[k * size + i];
            const int f = fl[k];
            int64_t head = 1 + (with_masks ? msz : 0);
            if (f == 2 || f == 4 || f == 5) head += vsz;
            if (f == 5) head += vsz;
            if (f == 3 || f == 4 || f == 5) head += msz;
            const int64_t bytes = cnt * isz;
            d[k + 1] = d[k] + bytes;
            h[k + 1] = h[k] + head + (inline_ ? bytes : 0);
        }
    }
    auto out = new_array<uint8_t>({size_t(h[n])});
    auto data = new_array<uint8_t>({size_t(inline_ ? 0 : d[n])});
    uint8_t *o = out.data(), *da = data.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t k = 0; k < n; ++k) {
            int64_t p = h[k];
            if (with_masks) p = put_bits(o, p, ma + k * size, size);
            const int f = fl[k];
            o[p++] = uint8_t(f);
            if (f == 2 || f == 4 || f == 5) {
                std::memcpy(o + p, i0 + k * vsz, size_t(vsz));
                p += vsz;
            }
            if (f == 5) {
                std::memcpy(o + p, i1 + k * vsz, size_t(vsz));
                p += vsz;
            }
            if (f == 3 || f == 4 || f == 5) p = put_bits(o, p, se + k * size, size);
            uint8_t *dst = o;
            if (!inline_) {
                dst = da;
                p = d[k];
            }
            const bool *kk = kp + k * size;
            const uint8_t *sk = st + k * size * isz;
            for (int64_t i = 0; i < size; ++i) {
                if (!kk[i]) continue;
                std::memcpy(dst + p, sk + i * isz, size_t(isz));
                p += isz;
            }
        }
    }
    return nb::make_tuple(out, data, hdr, dat);
}

// Walk n nodes' value buffers in `buf` from byte `start`, recording where each part lies
// (status, failing node, end position, then per-node flags, offsets, lengths, counts).
nb::tuple scan_nodes(In<uint8_t> buf, int64_t start, In<int64_t> counts_active, int64_t size, int64_t vsz,
                     int64_t isz, bool with_masks, bool mask_compressed, bool chunked, bool half) {
    const int64_t n = counts_active.shape(0), msz = size / 8;
    auto flags = new_array<uint8_t>({size_t(n)});
    auto iv0_at = new_array<int64_t>({size_t(n)});
    auto iv1_at = new_array<int64_t>({size_t(n)});
    auto sel_at = new_array<int64_t>({size_t(n)});
    auto data_at = new_array<int64_t>({size_t(n)});
    auto data_len = new_array<int64_t>({size_t(n)});
    auto compressed = new_array<bool>({size_t(n)});
    auto counts = new_array<int64_t>({size_t(n)});
    uint8_t *fl = flags.data();
    int64_t *a0 = iv0_at.data(), *a1 = iv1_at.data(), *sa = sel_at.data(), *da = data_at.data();
    int64_t *dl = data_len.data(), *co = counts.data();
    bool *cp = compressed.data();
    for (int64_t k = 0; k < n; ++k) {
        fl[k] = 0;
        a0[k] = a1[k] = sa[k] = -1;
        da[k] = dl[k] = co[k] = 0;
        cp[k] = false;
    }
    const uint8_t *b = buf.data();
    const int64_t end = buf.shape(0);
    const int64_t *ca = counts_active.data();
    int status = SCAN_OK;
    int64_t bad = -1, p = start;
    {
        nb::gil_scoped_release release;
        for (int64_t k = 0; k < n; ++k) {
            vdbnode::Layout L;
            const int st = vdbnode::scan_one(b, end, p, size, ca[k], vsz, isz, with_masks, mask_compressed, chunked,
                                             half, L);
            fl[k] = L.flag;
            a0[k] = L.iv0_at;
            a1[k] = L.iv1_at;
            sa[k] = L.sel_at;
            da[k] = L.data_at;
            dl[k] = L.data_len;
            co[k] = L.count;
            cp[k] = L.compressed;
            if (st != SCAN_OK) {
                status = st;
                bad = k;
                break;
            }
        }
    }
    return nb::make_tuple(status, bad, p, flags, iv0_at, iv1_at, sel_at, data_at, data_len, compressed, counts);
}

// Concatenate buf[at[k]:at[k] + lengths[k]] for all k.
nb::ndarray<nb::numpy, uint8_t> gather_bytes(In<uint8_t> buf, In<int64_t> at, In<int64_t> lengths) {
    const int64_t n = at.shape(0), size = buf.shape(0);
    if (int64_t(lengths.shape(0)) != n) throw nb::value_error("at and lengths must have the same length");
    const int64_t *a = at.data(), *l = lengths.data();
    int64_t total = 0;
    for (int64_t k = 0; k < n; ++k) {
        if (l[k] < 0 || a[k] < 0 || a[k] + l[k] > size) throw nb::value_error("a byte range lies outside buf");
        total += l[k];
    }
    auto out = new_array<uint8_t>({size_t(total)});
    uint8_t *o = out.data();
    const uint8_t *b = buf.data();
    {
        nb::gil_scoped_release release;
        int64_t p = 0;
        for (int64_t k = 0; k < n; ++k) {
            std::memcpy(o + p, b + a[k], size_t(l[k]));
            p += l[k];
        }
    }
    return out;
}

// Rebuild n nodes' S values from their stored values and the inactive-value rules.
template <typename T>
nb::ndarray<nb::numpy, T> expand_nodes(In<T> flat, In<int64_t> counts, In<bool> active, In<T> iv0, In<T> iv1,
                                       In<uint8_t> buf, In<int64_t> sel_at) {
    if (active.ndim() != 2) throw nb::value_error("active must be (n, S)");
    const int64_t n = active.shape(0), size = active.shape(1);
    if (int64_t(counts.shape(0)) != n || int64_t(iv0.shape(0)) != n || int64_t(iv1.shape(0)) != n ||
        int64_t(sel_at.shape(0)) != n)
        throw nb::value_error("counts, iv0, iv1 and sel_at must have one entry per node");
    const int64_t *c = counts.data(), *sa = sel_at.data();
    std::vector<int64_t> first(size_t(n) + 1, 0);
    for (int64_t k = 0; k < n; ++k) first[k + 1] = first[k] + c[k];
    if (first[n] > int64_t(flat.shape(0))) throw nb::value_error("flat holds fewer values than counts say");
    const int64_t bsize = buf.shape(0), msz = (size + 7) / 8;
    for (int64_t k = 0; k < n; ++k)
        if (sa[k] >= 0 && sa[k] + msz > bsize) throw nb::value_error("a selection mask lies outside buf");
    auto out = new_array<T>({size_t(n), size_t(size)});
    T *o = out.data();
    const T *fv = flat.data(), *v0 = iv0.data(), *v1 = iv1.data();
    const bool *act = active.data();
    const uint8_t *b = buf.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t k = 0; k < n; ++k) {
            T *ok = o + k * size;
            const T *src = fv + first[k];
            if (c[k] == size) {
                std::memcpy(ok, src, sizeof(T) * size_t(size));
                continue;
            }
            const bool *ak = act + k * size;
            const int64_t s = sa[k];
            int64_t p = 0;
            for (int64_t i = 0; i < size; ++i) {
                if (ak[i])
                    ok[i] = src[p++];
                else if (s >= 0 && ((b[s + (i >> 3)] >> (i & 7)) & 1))
                    ok[i] = v1[k];
                else
                    ok[i] = v0[k];
            }
        }
    }
    return out;
}

}  // namespace

void bind_vdb(nb::module_ &m) {
    m.attr("SCAN_OK") = int(SCAN_OK);
    m.attr("SCAN_TRUNCATED") = int(SCAN_TRUNCATED);
    m.attr("SCAN_BAD_FLAG") = int(SCAN_BAD_FLAG);
    m.attr("SCAN_BAD_RAW_SIZE") = int(SCAN_BAD_RAW_SIZE);
    // Overloads by value type: the value arrays never convert (see grid.cpp).
#define MC_ARGS nb::arg("values").noconvert(), nb::arg("active"), nb::arg("child"), nb::arg("background")
    m.def("mask_compress", &mask_compress<float>, MC_ARGS);
    m.def("mask_compress", &mask_compress<double>, MC_ARGS, "OpenVDB's MaskCompress per node.");
#undef MC_ARGS
    m.def("pack_nodes", &pack_nodes, "Assemble the per-node bytes of n nodes.");
    m.def("scan_nodes", &scan_nodes, "Walk n nodes' value buffers, recording where things are.");
    m.def("gather_bytes", &gather_bytes, "Concatenate byte ranges of buf.");
#define EX_ARGS nb::arg("flat").noconvert(), nb::arg("counts"), nb::arg("active"), nb::arg("iv0").noconvert(), \
    nb::arg("iv1").noconvert(), nb::arg("buf"), nb::arg("sel_at")
    m.def("expand_nodes", &expand_nodes<float>, EX_ARGS);
    m.def("expand_nodes", &expand_nodes<double>, EX_ARGS, "Rebuild n nodes' values from stored values and inactive rules.");
#undef EX_ARGS
}

}  // namespace distmap
