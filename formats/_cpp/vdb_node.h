// One .vdb tree node's value buffer: the pieces shared by the node-array kernels (vdb.cpp) and
// the whole-tree codec (vdb_codec.cpp). A port of OpenVDB's io/Compression.h:
//
//   [value mask, S/8 bytes (leaf buffers only)] uint8 flag (NodeFlag)
//   [inactive value 0 (flags 2, 4, 5)] [inactive value 1 (flag 5)]   (vsz bytes each)
//   [selection mask, S/8 bytes (flags 3, 4, 5)]
//   values: [int64 chunk size (zip/blosc; <= 0: -size raw bytes follow)] bytes
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <utility>

namespace distmap::vdbnode {

// -- IEEE half floats -----------------------------------------------------------------------------
// Round a double to the nearest half (ties to even): beyond +-65504 it becomes +-inf, a NaN
// keeps the top 10 bits of its significand (and stays a NaN), as numpy's float16 casts do. A
// float widens to double exactly, so one rounding serves both types.
inline uint16_t to_half(double x) {
    uint64_t d;
    std::memcpy(&d, &x, 8);
    const uint16_t sgn = uint16_t((d >> 48) & 0x8000u);
    const int64_t exp = int64_t((d >> 52) & 0x7ff);
    const uint64_t mant = d & ((uint64_t(1) << 52) - 1);
    if (exp == 0x7ff) {
        if (mant == 0) return uint16_t(sgn | 0x7c00u);
        const uint16_t top = uint16_t(mant >> 42);
        return uint16_t(sgn | 0x7c00u | (top ? top : 1u));
    }
    const int64_t e = exp - 1023 + 15;  // the half's biased exponent
    if (e >= 31) return uint16_t(sgn | 0x7c00u);
    if (e <= 0) {  // a subnormal half (or zero): count units of 2^-24
        if (exp == 0) return sgn;
        const uint64_t m = mant | (uint64_t(1) << 52);
        const int64_t shift = 1051 - exp;  // m * 2^(exp - 1075) / 2^-24
        if (shift > 63) return sgn;
        uint64_t q = m >> shift;
        const uint64_t rem = m & ((uint64_t(1) << shift) - 1), half = uint64_t(1) << (shift - 1);
        if (rem > half || (rem == half && (q & 1))) ++q;  // q may reach 0x400: the smallest normal
        return uint16_t(sgn | q);
    }
    uint32_t h = uint32_t(e << 10) | uint32_t(mant >> 42);
    const uint64_t rem = mant & ((uint64_t(1) << 42) - 1), half = uint64_t(1) << 41;
    if (rem > half || (rem == half && (h & 1))) ++h;  // a carry into the exponent is right (to inf at most)
    return uint16_t(sgn | h);
}

// A half's value, exactly, as a float.
inline float from_half(uint16_t h) {
    const uint32_t sgn = uint32_t(h & 0x8000u) << 16, e = (h >> 10) & 0x1fu, m = h & 0x3ffu;
    uint32_t f;
    if (e == 0) {
        if (m == 0) {
            f = sgn;
        } else {
            const float v = std::ldexp(float(m), -24);
            std::memcpy(&f, &v, 4);
            f |= sgn;
        }
    } else if (e == 31) {
        f = sgn | 0x7f800000u | (m << 13);
    } else {
        f = sgn | ((e + 112) << 23) | (m << 13);
    }
    float out;
    std::memcpy(&out, &f, 4);
    return out;
}

// -- MaskCompress ---------------------------------------------------------------------------------
// OpenVDB's MaskCompress for one node of `size` values: the flag and the inactive values where
// the selection mask is off (a0) and on (a1). Distinct inactive values (neither active nor a
// child slot) are counted in slot order with exact comparisons, stopping at three, as OpenVDB
// does; a NaN among them stores every value (flag 6). The selection bit of slot i is
// `flag in (3, 4, 5) && !active[i] && v[i] == a1`.
template <typename T>
inline int classify(const T *v, const bool *act, const bool *chi, int64_t size, T bg, T &a0, T &a1) {
    const T nbg = -bg;
    int cnt = 0;
    a0 = bg;
    a1 = bg;
    bool has_nan = false;
    for (int64_t i = 0; i < size; ++i) {
        if (act[i] || (chi && chi[i])) continue;
        const T x = v[i];
        if (x != x) {
            has_nan = true;
            break;
        }
        if ((cnt > 0 && x == a0) || (cnt > 1 && x == a1)) continue;
        if (cnt == 0)
            a0 = x;
        else if (cnt == 1)
            a1 = x;
        if (++cnt >= 3) break;
    }
    int f = 6;
    if (has_nan || cnt > 2) {
        f = 6;
    } else if (cnt == 0) {
        f = 0;
    } else if (cnt == 1) {
        f = a0 == bg ? 0 : (a0 == nbg ? 1 : 2);
    } else if (a0 != bg && a1 != bg) {
        f = 5;
    } else if (a1 == bg) {
        f = a0 == nbg ? 3 : 4;
    } else {  // a0 is the background: swap so the stored value comes first
        std::swap(a0, a1);
        f = a0 == nbg ? 3 : 4;
    }
    if (f == 0 || f == 6)
        a0 = bg;
    else if (f == 1)
        a0 = nbg;
    if (f != 5) a1 = bg;
    if (f == 3) a0 = nbg;
    return f;
}

inline bool has_inactive0(int f) { return f == 2 || f == 4 || f == 5; }
inline bool has_inactive1(int f) { return f == 5; }
inline bool has_selection(int f) { return f == 3 || f == 4 || f == 5; }

// -- scanning -------------------------------------------------------------------------------------
enum Scan : int { SCAN_OK = 0, SCAN_TRUNCATED = 1, SCAN_BAD_FLAG = 2, SCAN_BAD_RAW_SIZE = 3 };

// Where one node's parts lie in the file.
struct Layout {
    uint8_t flag = 0;
    int64_t iv0_at = -1, iv1_at = -1, sel_at = -1, data_at = 0, data_len = 0, count = 0;
    bool compressed = false;
};

// Walk one node's value buffer from byte p of b[0, end) (p is left past it, or where it failed).
// `count_active`: the node's active values; the values stored are those (mask compression,
// flags 0-5) or all `size`.
inline int scan_one(const uint8_t *b, int64_t end, int64_t &p, int64_t size, int64_t count_active, int64_t vsz,
                    int64_t isz, bool with_masks, bool mask_compressed, bool chunked, bool half, Layout &L) {
    const int64_t msz = size / 8;
    if (with_masks) {
        if (p + msz > end) return SCAN_TRUNCATED;
        p += msz;
    }
    if (p + 1 > end) return SCAN_TRUNCATED;
    const int f = b[p];
    if (f > 6) return SCAN_BAD_FLAG;
    L.flag = uint8_t(f);
    p += 1;
    if (has_inactive0(f)) { L.iv0_at = p; p += vsz; }
    if (has_inactive1(f)) { L.iv1_at = p; p += vsz; }
    if (has_selection(f)) { L.sel_at = p; p += msz; }
    if (p > end) return SCAN_TRUNCATED;
    const int64_t cnt = (mask_compressed && f != 6) ? count_active : size;
    L.count = cnt;
    const int64_t nbytes = cnt * isz;
    if (half && cnt == 0) {
        L.data_at = p;
        return SCAN_OK;  // HalfWriter writes nothing for an empty buffer
    }
    if (chunked) {
        if (p + 8 > end) return SCAN_TRUNCATED;
        int64_t c;
        std::memcpy(&c, b + p, 8);
        p += 8;
        if (c <= 0) {
            if (c == INT64_MIN || -c != nbytes) {
                p -= 8;
                return SCAN_BAD_RAW_SIZE;
            }
            L.data_at = p;
            L.data_len = nbytes;
        } else {
            L.data_at = p;
            L.data_len = c;
            L.compressed = true;
        }
    } else {
        L.data_at = p;
        L.data_len = nbytes;
    }
    if (L.data_len > end - p) return SCAN_TRUNCATED;
    p += L.data_len;
    return SCAN_OK;
}

// Bits of a little-endian mask.
inline bool bit(const uint8_t *m, int64_t i) { return (m[i >> 3] >> (i & 7)) & 1; }

inline int64_t popcount(const uint8_t *m, int64_t nbytes) {
    int64_t n = 0;
    int64_t i = 0;
    for (; i + 8 <= nbytes; i += 8) {
        uint64_t w;
        std::memcpy(&w, m + i, 8);
        n += __builtin_popcountll(w);
    }
    for (; i < nbytes; ++i) n += __builtin_popcount(m[i]);
    return n;
}

}  // namespace distmap::vdbnode
