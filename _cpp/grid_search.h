// The grid's block keys and their search, its tile lookup and the trilinear stencil: shared by
// the formats, render and converters kernels (formats/_grid_kernels.py, render/_kernels.py,
// converters/_kernels/components.py).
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
// (8^3, 128^3, 4096^3 blocks) with float64 values. What formats and render both look in: the
// one tile lookup of the tree (leaf, else the tile covering the voxel, else the background).
template <typename T>
struct GridView {
    const int64_t *keys; int64_t n_leaves; const T *values;
    const int64_t *t1k; int64_t n1; const double *t1v;
    const int64_t *t2k; int64_t n2; const double *t2v;
    const int64_t *t3k; int64_t n3; const double *t3v;
    double background;

    // Code of 8^3 block (bx, by, bz): its leaf index (>= 0), -2 - t for level-1 tile t, or -1
    // for a block with neither (inside an upper tile, or the background).
    int64_t block_code(int64_t bx, int64_t by, int64_t bz) const {
        const int64_t n = search_key(keys, n_leaves, pack_key(bx, by, bz));
        if (n >= 0) return n;
        if (n1 > 0) {
            const int64_t t = search_key(t1k, n1, pack_key(bx, by, bz));
            if (t >= 0) return -2 - t;
        }
        return -1;
    }

    // Value of voxel (i, j, k) in leaf n.
    double leaf(int64_t n, int64_t i, int64_t j, int64_t k) const {
        return double(values[n * 512 + leaf_offset(i, j, k)]);
    }

    // Value of voxel (i, j, k) of a block without a leaf, from its code: its level-1 tile,
    // else the level-2 or level-3 tile covering it, else the background.
    double constant(int64_t code, int64_t i, int64_t j, int64_t k) const {
        if (code <= -2) return t1v[-2 - code];
        if (n2 > 0) {
            const int64_t t = search_key(t2k, n2, pack_key(i >> 7, j >> 7, k >> 7));
            if (t >= 0) return t2v[t];
        }
        if (n3 > 0) {
            const int64_t t = search_key(t3k, n3, pack_key(i >> 12, j >> 12, k >> 12));
            if (t >= 0) return t3v[t];
        }
        return background;
    }

    // Value at an integer voxel: leaf, else the tile covering it, else the background.
    double value(int64_t i, int64_t j, int64_t k) const {
        const int64_t c = block_code(i >> 3, j >> 3, k >> 3);
        return c >= 0 ? leaf(c, i, j, k) : constant(c, i, j, k);
    }
};

// The trilinear stencil (voxel centres at integers): the 2x2x2 corner values around the index
// point x + (i0, j0, k0), where (tx, ty, tz) in [0, 1) are the fractions, interpolated along
// z, then y, then x. `corner(i, j, k)` gives a voxel's value. Formats (Grid.sample_trilinear)
// and render (the ray caster and its normal estimators) both sample through this one function,
// so their samples agree to the last bit.
template <typename Corner>
inline double trilinear_stencil(const Corner &corner, int64_t i0, int64_t j0, int64_t k0, double tx, double ty,
                                double tz) {
    const double c000 = corner(i0, j0, k0), c001 = corner(i0, j0, k0 + 1);
    const double c010 = corner(i0, j0 + 1, k0), c011 = corner(i0, j0 + 1, k0 + 1);
    const double c100 = corner(i0 + 1, j0, k0), c101 = corner(i0 + 1, j0, k0 + 1);
    const double c110 = corner(i0 + 1, j0 + 1, k0), c111 = corner(i0 + 1, j0 + 1, k0 + 1);
    const double c00 = c000 * (1.0 - tz) + c001 * tz;
    const double c01 = c010 * (1.0 - tz) + c011 * tz;
    const double c10 = c100 * (1.0 - tz) + c101 * tz;
    const double c11 = c110 * (1.0 - tz) + c111 * tz;
    const double c0 = c00 * (1.0 - ty) + c01 * ty;
    const double c1 = c10 * (1.0 - ty) + c11 * ty;
    return c0 * (1.0 - tx) + c1 * tx;
}

}  // namespace distmap
