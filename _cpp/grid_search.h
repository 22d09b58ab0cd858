// The grid's block keys and their search: shared by the formats, render and converters
// kernels (formats/_grid_kernels.py, render/_kernels.py, converters/_kernels/components.py).
//
// Block coordinates (each within +-2**20) pack into one sortable int64: 21 bits per axis,
// biased to be non-negative, x highest. Leaf (8^3) and tile tables are sorted arrays of these
// keys, so a lookup is a binary search (no hash table to build when a grid loads).
#pragma once

#include <cstdint>

namespace distmap {

constexpr int64_t KEY_BITS = 21;
constexpr int64_t KEY_BIAS = int64_t(1) << (KEY_BITS - 1);
constexpr int64_t KEY_MASK = (int64_t(1) << KEY_BITS) - 1;

// Pack block coordinates (each within +-2**20) into one sortable int64.
inline int64_t pack_key(int64_t bx, int64_t by, int64_t bz) {
    return ((bx + KEY_BIAS) << (2 * KEY_BITS)) | ((by + KEY_BIAS) << KEY_BITS) | (bz + KEY_BIAS);
}

// Index of `key` in the sorted `keys[0..n)`, or -1 (lower-bound binary search).
inline int64_t search_key(const int64_t *keys, int64_t n, int64_t key) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = (lo + hi) >> 1;
        if (keys[mid] < key)
            lo = mid + 1;
        else
            hi = mid;
    }
    return (lo < n && keys[lo] == key) ? lo : -1;
}

// Offset of voxel (i, j, k) inside its leaf, in OpenVDB's order x*64 + y*8 + z.
inline int64_t leaf_offset(int64_t i, int64_t j, int64_t k) {
    return ((i & 7) << 6) | ((j & 7) << 3) | (k & 7);
}

// A grid's value tables as raw pointers: leaves (N, 512) of T and the three tile levels
// (8^3, 128^3, 4096^3 blocks) with float64 values. What formats and render both look in.
template <typename T>
struct GridView {
    const int64_t *keys; int64_t n_leaves; const T *values;
    const int64_t *t1k; int64_t n1; const double *t1v;
    const int64_t *t2k; int64_t n2; const double *t2v;
    const int64_t *t3k; int64_t n3; const double *t3v;
    double background;

    // Value at an integer voxel: leaf, else the tile covering it, else the background.
    double value(int64_t i, int64_t j, int64_t k) const {
        int64_t n = search_key(keys, n_leaves, pack_key(i >> 3, j >> 3, k >> 3));
        if (n >= 0) return double(values[n * 512 + leaf_offset(i, j, k)]);
        if (n1 > 0) {
            int64_t t = search_key(t1k, n1, pack_key(i >> 3, j >> 3, k >> 3));
            if (t >= 0) return t1v[t];
        }
        if (n2 > 0) {
            int64_t t = search_key(t2k, n2, pack_key(i >> 7, j >> 7, k >> 7));
            if (t >= 0) return t2v[t];
        }
        if (n3 > 0) {
            int64_t t = search_key(t3k, n3, pack_key(i >> 12, j >> 12, k >> 12));
            if (t >= 0) return t3v[t];
        }
        return background;
    }
};

}  // namespace distmap
