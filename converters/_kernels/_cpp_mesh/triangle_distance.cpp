// Narrow-band distance kernels: triangle planes, (block, triangle) pairs, the band's exact
// unsigned distances, Morton codes. See converters/_kernels/triangle_distance.py.
#include <nanobind/stl/tuple.h>

#include <cstring>
#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif
#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "common.h"
#include "geometry.h"

namespace distmap::mesh {

// Centre of an 8^3 block to its farthest voxel centre, voxels.
static const double BLOCK_REACH = 3.5 * std::sqrt(3.0);

static auto closest_points(In<double> points, In<double> tris) {
    need(points, "points", {-1, 3});
    need(tris, "tris", {int64_t(points.shape(0)), 9});
    int64_t m = points.shape(0);
    auto d2 = new_array<double>({size_t(m)});
    auto region = new_array<int8_t>({size_t(m)});
    auto vw = new_array<double>({size_t(m), 2});
    const double *p = points.data(), *t = tris.data();
    double *od = d2.data(), *ovw = vw.data();
    int8_t *orr = region.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 1024) schedule(static)
        for (int64_t i = 0; i < m; ++i) {
            Closest c = closest_point_triangle(p[3 * i], p[3 * i + 1], p[3 * i + 2], t + 9 * i);
            od[i] = c.d2;
            orr[i] = int8_t(c.region);
            ovw[2 * i] = c.v;
            ovw[2 * i + 1] = c.w;
        }
    }
    return std::make_tuple(d2, region, vw);
}

static auto triangle_planes(In<double> tris) {
    need(tris, "tris", {-1, 9});
    int64_t f = tris.shape(0);
    auto out = new_array<double>({size_t(f), 4});
    const double *T = tris.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 4096) schedule(static)
        for (int64_t t = 0; t < f; ++t) {
            const double *tr = T + 9 * t;
            double *ot = o + 4 * t;
            ot[0] = ot[1] = ot[2] = ot[3] = 0.0;
            double e1x = tr[3] - tr[0], e1y = tr[4] - tr[1], e1z = tr[5] - tr[2];
            double e2x = tr[6] - tr[0], e2y = tr[7] - tr[1], e2z = tr[8] - tr[2];
            double e3x = tr[6] - tr[3], e3y = tr[7] - tr[4], e3z = tr[8] - tr[5];
            double nx = e1y * e2z - e1z * e2y;
            double ny = e1z * e2x - e1x * e2z;
            double nz = e1x * e2y - e1y * e2x;
            double nn = nx * nx + ny * ny + nz * nz;
            double l1 = e1x * e1x + e1y * e1y + e1z * e1z;
            double l2 = e2x * e2x + e2y * e2y + e2z * e2z;
            double l3 = e3x * e3x + e3y * e3y + e3z * e3z;
            // |n|^2 = l_i l_j sin^2 for each corner; the largest pair gives the smallest sine.
            double big = pmax(pmax(l1 * l2, l1 * l3), l2 * l3);
            if (!(nn > 1e-8 * big)) continue;
            double inv = 1.0 / std::sqrt(nn);
            nx *= inv;
            ny *= inv;
            nz *= inv;
            ot[0] = nx;
            ot[1] = ny;
            ot[2] = nz;
            ot[3] = nx * tr[0] + ny * tr[1] + nz * tr[2];
        }
    }
    return out;
}

// Each triangle's bounding box and the inclusive range of 8^3 blocks its band box (grown
// by width) touches: numpy's t.min(1), t.max(1), (ceil(lo - width) as int64) >> 3 and
// (floor(hi + width) as int64) >> 3 in one pass (min and max are exact, the rest the same
// IEEE operations; >> on a negative int64 is the arithmetic shift numpy does).
static auto triangle_boxes(In<double> tris, double width) {
    need(tris, "tris", {-1, 9});
    int64_t f = tris.shape(0);
    auto lo = new_array<double>({size_t(f), 3});
    auto hi = new_array<double>({size_t(f), 3});
    auto blo = new_array<int64_t>({size_t(f), 3});
    auto bhi = new_array<int64_t>({size_t(f), 3});
    const double *T = tris.data();
    double *L = lo.data(), *H = hi.data();
    int64_t *BL = blo.data(), *BH = bhi.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 16384) schedule(static)
        for (int64_t t = 0; t < f; ++t)
            for (int a = 0; a < 3; ++a) {
                double x = T[9 * t + a], y = T[9 * t + 3 + a], z = T[9 * t + 6 + a];
                double l = std::min(std::min(x, y), z), h = std::max(std::max(x, y), z);
                L[3 * t + a] = l;
                H[3 * t + a] = h;
                BL[3 * t + a] = int64_t(std::ceil(l - width)) >> 3;
                BH[3 * t + a] = int64_t(std::floor(h + width)) >> 3;
            }
    }
    return std::make_tuple(lo, hi, blo, bhi);
}

// Can a voxel of block (bx, by, bz) lie within the band width of triangle tr? Its
// centre is then within width + BLOCK_REACH of the triangle (reach2 is that squared).
static inline bool block_near(const double *tr, int64_t bx, int64_t by, int64_t bz, double reach2) {
    return closest_point_triangle(8.0 * double(bx) + 3.5, 8.0 * double(by) + 3.5, 8.0 * double(bz) + 3.5, tr).d2 <=
           reach2;
}

static nb::ndarray<nb::numpy, int64_t> count_block_pairs(In<int64_t> block_lo, In<int64_t> block_hi,
                                                         In<double> tris, double width) {
    need(block_lo, "block_lo", {-1, 3});
    int64_t f = block_lo.shape(0);
    need(block_hi, "block_hi", {f, 3});
    need(tris, "tris", {f, 9});
    auto out = new_array<int64_t>({size_t(f)});
    const int64_t *lo = block_lo.data(), *hi = block_hi.data();
    const double *T = tris.data();
    int64_t *o = out.data();
    double reach = width + BLOCK_REACH;
    double reach2 = reach * reach;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 256) schedule(dynamic, 64)
        for (int64_t t = 0; t < f; ++t) {
            const int64_t *l = lo + 3 * t, *h = hi + 3 * t;
            int64_t nx = h[0] - l[0] + 1, ny = h[1] - l[1] + 1, nz = h[2] - l[2] + 1;
            if (nx <= 0 || ny <= 0 || nz <= 0) {
                o[t] = 0;
                continue;
            }
            if (nx * ny * nz <= 8) {  // testing so few blocks costs more than the pairs
                o[t] = nx * ny * nz;
                continue;
            }
            int64_t c = 0;
            for (int64_t bx = l[0]; bx <= h[0]; ++bx)
                for (int64_t by = l[1]; by <= h[1]; ++by)
                    for (int64_t bz = l[2]; bz <= h[2]; ++bz)
                        if (block_near(T + 9 * t, bx, by, bz, reach2)) ++c;
            o[t] = c;
        }
    }
    return out;
}

static auto block_pairs(In<int64_t> block_lo, In<int64_t> block_hi, In<int64_t> offsets, int64_t key_bias,
                        int64_t key_bits, In<double> tris, double width) {
    need(block_lo, "block_lo", {-1, 3});
    int64_t f = block_lo.shape(0);
    need(block_hi, "block_hi", {f, 3});
    need(offsets, "offsets", {f + 1});
    need(tris, "tris", {f, 9});
    const int64_t *lo = block_lo.data(), *hi = block_hi.data(), *off = offsets.data();
    int64_t p = off[f];
    auto keys = new_array<int64_t>({size_t(p)});
    auto out_t = new_array<int32_t>({size_t(p)});
    const double *T = tris.data();
    int64_t *ok = keys.data();
    int32_t *ot = out_t.data();
    double reach = width + BLOCK_REACH;
    double reach2 = reach * reach;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 256) schedule(dynamic, 64)
        for (int64_t t = 0; t < f; ++t) {
            int64_t o = off[t];
            if (o == off[t + 1]) continue;
            const int64_t *l = lo + 3 * t, *h = hi + 3 * t;
            bool whole = ((h[0] - l[0] + 1) * (h[1] - l[1] + 1) * (h[2] - l[2] + 1)) <= 8;
            for (int64_t bx = l[0]; bx <= h[0]; ++bx)
                for (int64_t by = l[1]; by <= h[1]; ++by)
                    for (int64_t bz = l[2]; bz <= h[2]; ++bz)
                        if (whole || block_near(T + 9 * t, bx, by, bz, reach2)) {
                            ok[o] = ((bx + key_bias) << (2 * key_bits)) | ((by + key_bias) << key_bits) |
                                    (bz + key_bias);
                            ot[o] = int32_t(t);
                            ++o;
                        }
        }
    }
    return std::make_tuple(keys, out_t);
}

// closest_point_triangle(...).d2 for the voxels of one (i, j) row of a band box, with
// everything that does not depend on k computed once per triangle or per row. Each
// expression is the one closest_point_triangle evaluates, in its order (sums left to
// right, no contraction: -ffp-contract=off), so the x + y part of a three-term sum is
// the same rounded value whether it is kept or recomputed: the result is bit for bit
// that of closest_point_triangle.
struct TriangleRow {
    // Per triangle (as closest_point_triangle's first lines).
    double ax, ay, az, bx, by, bz, cx, cy, cz;
    double abx, aby, abz, acx, acy, acz, bcx, bcy, bcz, nx, ny, nz, nn;
    bool degenerate;
    // Per row (px, py fixed).
    double px, py, apx, apy, bpx, bpy, cpx, cpy;
    double d1xy, d2xy, d3xy, d4xy, d5xy, d6xy, aaxy, bbxy, ccxy, sxy;

    explicit TriangleRow(const double *tr)
        : ax(tr[0]), ay(tr[1]), az(tr[2]), bx(tr[3]), by(tr[4]), bz(tr[5]), cx(tr[6]), cy(tr[7]), cz(tr[8]) {
        abx = bx - ax, aby = by - ay, abz = bz - az;
        acx = cx - ax, acy = cy - ay, acz = cz - az;
        bcx = cx - bx, bcy = cy - by, bcz = cz - bz;
        nx = aby * acz - abz * acy;
        ny = abz * acx - abx * acz;
        nz = abx * acy - aby * acx;
        nn = nx * nx + ny * ny + nz * nz;
        double scale = (abx * abx + aby * aby + abz * abz) * (acx * acx + acy * acy + acz * acz);
        degenerate = !(nn > 1e-16 * scale) || scale == 0.0;
    }

    void row(double x, double y) {
        px = x, py = y;
        apx = px - ax, apy = py - ay;
        bpx = px - bx, bpy = py - by;
        cpx = px - cx, cpy = py - cy;
        d1xy = abx * apx + aby * apy;
        d2xy = acx * apx + acy * apy;
        d3xy = abx * bpx + aby * bpy;
        d4xy = acx * bpx + acy * bpy;
        d5xy = abx * cpx + aby * cpy;
        d6xy = acx * cpx + acy * cpy;
        aaxy = apx * apx + apy * apy;
        bbxy = bpx * bpx + bpy * bpy;
        ccxy = cpx * cpx + cpy * cpy;
        sxy = apx * nx + apy * ny;
    }

    inline double dist2(double pz) const {
        if (degenerate) return degenerate_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz).d2;
        double apz = pz - az;
        double d1 = d1xy + abz * apz;
        double d2 = d2xy + acz * apz;
        if (d1 <= 0.0 && d2 <= 0.0) return aaxy + apz * apz;
        double bpz = pz - bz;
        double d3 = d3xy + abz * bpz;
        double d4 = d4xy + acz * bpz;
        if (d3 >= 0.0 && d4 <= d3) return bbxy + bpz * bpz;
        double vc = d1 * d4 - d3 * d2;
        if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {
            double v = d1 / (d1 - d3);
            double qx = ax + v * abx - px, qy = ay + v * aby - py, qz = az + v * abz - pz;
            return qx * qx + qy * qy + qz * qz;
        }
        double cpz = pz - cz;
        double d5 = d5xy + abz * cpz;
        double d6 = d6xy + acz * cpz;
        if (d6 >= 0.0 && d5 <= d6) return ccxy + cpz * cpz;
        double vb = d5 * d2 - d1 * d6;
        if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {
            double w = d2 / (d2 - d6);
            double qx = ax + w * acx - px, qy = ay + w * acy - py, qz = az + w * acz - pz;
            return qx * qx + qy * qy + qz * qz;
        }
        double va = d3 * d6 - d5 * d4;
        if (va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0) {
            double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
            double qx = bx + w * bcx - px, qy = by + w * bcy - py, qz = bz + w * bcz - pz;
            return qx * qx + qy * qy + qz * qz;
        }
        double s = sxy + apz * nz;
        return s * s / nn;
    }
};

// Four voxels of a row at once where the CPU has AVX2 (x86-64 with GCC or Clang; elsewhere
// the scalar loop below is the only one). Each lane takes the region of the first branch
// of TriangleRow::dist2 whose condition holds (the branch the scalar code returns from)
// and evaluates that branch's expression: the same IEEE operations on the same operands
// in the same order (no contraction), so each lane's value is bit for bit the scalar one.
// The branches share one division (an edge's parameter, or the face's s^2 / |n|^2, by
// the lane's region) and one edge point, their operands chosen lane by lane, where
// evaluating every branch took four divisions. The k terms come precomputed per pair and
// half row (ZHalf). The culls and the update are the scalar ones too, lane by lane, and
// triangles still come in index order (the culls' outcome depends on it: a bound can
// round above a distance it bounds, so another order could visit other voxels), so the
// distances and nearest triangles are exactly those of the scalar loop.
#if defined(__x86_64__) && defined(__GNUC__)
#define DISTMAP_BAND_AVX2 1
typedef double v4d __attribute__((vector_size(32)));
typedef long long v4m __attribute__((vector_size(32)));
typedef int v4i __attribute__((vector_size(16)));
typedef int v8i __attribute__((vector_size(32)));

// The k terms of TriangleRow::dist2 (and the culls) for four voxels of a row.
struct ZHalf {
    v4d pz, apz, bpz, cpz, abz_apz, acz_apz, abz_bpz, acz_bpz, abz_cpz, acz_cpz, apz2, bpz2, cpz2, apz_nz;
    v4d dzz, nzk;
    v4m valid;

    __attribute__((always_inline)) void set(const TriangleRow &r, v4d fk) {
        pz = fk;
        apz = fk - r.az, bpz = fk - r.bz, cpz = fk - r.cz;
        abz_apz = r.abz * apz, acz_apz = r.acz * apz;
        abz_bpz = r.abz * bpz, acz_bpz = r.acz * bpz;
        abz_cpz = r.abz * cpz, acz_cpz = r.acz * cpz;
        apz2 = apz * apz, bpz2 = bpz * bpz, cpz2 = cpz * cpz;
        apz_nz = apz * r.nz;
    }
};

__attribute__((always_inline)) static inline v4d dist2_x4(const TriangleRow &r, const ZHalf &Z) {
    v4d d1 = r.d1xy + Z.abz_apz;
    v4d d2 = r.d2xy + Z.acz_apz;
    v4d d3 = r.d3xy + Z.abz_bpz;
    v4d d4 = r.d4xy + Z.acz_bpz;
    v4d vc = d1 * d4 - d3 * d2;
    v4d d5 = r.d5xy + Z.abz_cpz;
    v4d d6 = r.d6xy + Z.acz_cpz;
    v4d vb = d5 * d2 - d1 * d6;
    v4d va = d3 * d6 - d5 * d4;
    v4d e43 = d4 - d3, e56 = d5 - d6;
    // The scalar branches' conditions, and each lane's first one that holds.
    v4m is_a = (d1 <= 0.0) & (d2 <= 0.0);
    v4m is_b = ((d3 >= 0.0) & (d4 <= d3)) & ~is_a;
    v4m taken = is_a | is_b;
    v4m is_ab = ((vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0)) & ~taken;
    taken |= is_ab;
    v4m is_c = ((d6 >= 0.0) & (d5 <= d6)) & ~taken;
    taken |= is_c;
    v4m is_ca = ((vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0)) & ~taken;
    taken |= is_ca;
    v4m is_bc = ((va <= 0.0) & (e43 >= 0.0) & (e56 >= 0.0)) & ~taken;
    taken |= is_bc;
    v4m vertex = is_a | is_b | is_c;
    v4d s = r.sxy + Z.apz_nz;
    // Face: s * s / nn; edge ab: d1 / (d1 - d3); ca: d2 / (d2 - d6); bc: e43 / (e43 + e56).
    v4d num = taken ? (is_ab ? d1 : (is_ca ? d2 : e43)) : s * s;
    v4d den = taken ? (is_ab ? d1 - d3 : (is_ca ? d2 - d6 : e43 + e56)) : r.nn;
    v4d q = num / den;
    // Edge point: a + v ab (ab), a + w ac (ca), b + w bc (bc), less p.
    v4d ox = is_bc ? r.bx : r.ax, oy = is_bc ? r.by : r.ay, oz = is_bc ? r.bz : r.az;
    v4d ex = is_ab ? r.abx : (is_ca ? r.acx : r.bcx);
    v4d ey = is_ab ? r.aby : (is_ca ? r.acy : r.bcy);
    v4d ez = is_ab ? r.abz : (is_ca ? r.acz : r.bcz);
    v4d qx = ox + q * ex - r.px, qy = oy + q * ey - r.py, qz = oz + q * ez - Z.pz;
    v4d edge = qx * qx + qy * qy + qz * qz;
    // Vertex: |p - a|^2 (a), |p - b|^2 (b), |p - c|^2 (c), the row's x, y part first.
    v4d vxy = is_a ? r.aaxy : (is_b ? r.bbxy : r.ccxy);
    v4d vert = vxy + (is_a ? Z.apz2 : (is_b ? Z.bpz2 : Z.cpz2));
    return vertex ? vert : (taken ? edge : q);
}
#endif

// The arrays band_distance reads and writes.
struct BandArgs {
    const double *T, *TL, *TH, *PL;
    const int64_t *BO, *ST;
    const int32_t *PT;
    double *D;
    int32_t *NR;
    double width, w2;
};

// One (block, triangle) pair of band_distance: the triangle's box and plane, and the
// voxels of the block inside the box grown by the width.
struct PairBox {
    double lx, ly, lz, hx, hy, hz, nx, ny, nz, nd;
    int64_t i0, i1, j0, j1, k0, k1;

    PairBox(const BandArgs &A, int32_t t, int64_t ox, int64_t oy, int64_t oz) {
        const double width = A.width;
        lx = A.TL[3 * t], ly = A.TL[3 * t + 1], lz = A.TL[3 * t + 2];
        hx = A.TH[3 * t], hy = A.TH[3 * t + 1], hz = A.TH[3 * t + 2];
        nx = A.PL[4 * t], ny = A.PL[4 * t + 1], nz = A.PL[4 * t + 2], nd = A.PL[4 * t + 3];
        i0 = std::max(ox, int64_t(std::ceil(lx - width)));
        i1 = std::min(ox + 7, int64_t(std::floor(hx + width)));
        j0 = std::max(oy, int64_t(std::ceil(ly - width)));
        j1 = std::min(oy + 7, int64_t(std::floor(hy + width)));
        k0 = std::max(oz, int64_t(std::ceil(lz - width)));
        k1 = std::min(oz + 7, int64_t(std::floor(hz + width)));
    }
};

// Box distance of a voxel coordinate to [lo, hi] on one axis.
static inline double box_gap(double f, double lo, double hi) {
    double d = 0.0;
    if (f < lo)
        d = lo - f;
    else if (f > hi)
        d = f - hi;
    return d;
}

static inline void block_start(double *best, int32_t *bt, double w2) {
    for (int v = 0; v < 512; ++v) {
        best[v] = w2;
        bt[v] = -1;
    }
}

static inline void block_finish(double *best, const int32_t *bt) {
    for (int v = 0; v < 512; ++v) best[v] = bt[v] < 0 ? INF : std::sqrt(best[v]);
}

// The voxels of one pair, one at a time.
__attribute__((always_inline)) static inline void pair_scalar(const PairBox &P, TriangleRow &tri, int32_t t,
                                                              double w2, double *best, int32_t *bt, int64_t ox,
                                                              int64_t oy, int64_t oz) {
    for (int64_t i = P.i0; i <= P.i1; ++i) {
        double fi = double(i);
        double dx = box_gap(fi, P.lx, P.hx);
        for (int64_t j = P.j0; j <= P.j1; ++j) {
            double fj = double(j);
            double dy = box_gap(fj, P.ly, P.hy);
            double dxy = dx * dx + dy * dy;
            if (dxy >= w2) continue;
            int64_t base = ((i - ox) << 6) | ((j - oy) << 3);
            double pxy = P.nx * fi + P.ny * fj - P.nd;
            bool row_ready = false;  // the row's part of the exact test, at its first use
            for (int64_t k = P.k0; k <= P.k1; ++k) {
                double fk = double(k);
                double dz = box_gap(fk, P.lz, P.hz);
                int64_t o = base | (k - oz);
                double cur = best[o];
                // Box and plane distances are lower bounds: skip triangles that
                // cannot win. Within a block triangles come in index order, so a
                // bound that only ties cannot win the tie either.
                if (dxy + dz * dz >= cur) continue;
                double s = pxy + P.nz * fk;
                if (s * s >= cur) continue;
                if (!row_ready) {
                    tri.row(fi, fj);
                    row_ready = true;
                }
                double d2 = tri.dist2(fk);
                if (d2 < cur || (d2 == cur && t < bt[o])) {
                    best[o] = d2;
                    bt[o] = t;
                }
            }
        }
    }
}

// One block of band_distance, a voxel at a time.
static inline void band_block(const BandArgs &A, int64_t b) {
    double *best = A.D + 512 * b;
    int32_t *bt = A.NR + 512 * b;
    block_start(best, bt, A.w2);
    int64_t ox = A.BO[3 * b], oy = A.BO[3 * b + 1], oz = A.BO[3 * b + 2];
    for (int64_t q = A.ST[b]; q < A.ST[b + 1]; ++q) {
        int32_t t = A.PT[q];
        PairBox P(A, t, ox, oy, oz);
        TriangleRow tri(A.T + 9 * t);
        pair_scalar(P, tri, t, A.w2, best, bt, ox, oy, oz);
    }
    block_finish(best, bt);
}

static void band_blocks_scalar(const BandArgs &A, int64_t n) {
#pragma omp parallel for if(n > 1) schedule(dynamic, 1)
    for (int64_t b = 0; b < n; ++b) band_block(A, b);
}

#ifdef DISTMAP_BAND_AVX2
// One block of band_distance, rows four voxels at a time (see dist2_x4); zero-area
// triangles a voxel at a time. Everything of a lane that depends on k alone (the box
// and plane culls' k terms, the z parts of the exact test) is the same in every row of
// a pair, so it is computed once per pair and half row: the same expressions, so the
// same values.
__attribute__((target("avx2"))) static void band_block_x4(const BandArgs &A, int64_t b) {
    const double w2 = A.w2;
    double *best = A.D + 512 * b;
    int32_t *bt = A.NR + 512 * b;
    block_start(best, bt, w2);
    int64_t ox = A.BO[3 * b], oy = A.BO[3 * b + 1], oz = A.BO[3 * b + 2];
    const v4d lane = {0.0, 1.0, 2.0, 3.0};
    const v4d zero = {0.0, 0.0, 0.0, 0.0};
    ZHalf half[2];
    for (int64_t q = A.ST[b]; q < A.ST[b + 1]; ++q) {
        int32_t t = A.PT[q];
        PairBox P(A, t, ox, oy, oz);
        TriangleRow tri(A.T + 9 * t);
        if (tri.degenerate) {
            pair_scalar(P, tri, t, w2, best, bt, ox, oy, oz);
            continue;
        }
        int h_lo = int((P.k0 - oz) >> 2), h_hi = int((P.k1 - oz) >> 2);
        for (int h = h_lo; h <= h_hi; ++h) {
            ZHalf &Z = half[h];
            v4d kk = lane + double(4 * h);
            v4d fk = kk + double(oz);
            Z.valid = (kk >= double(P.k0 - oz)) & (kk <= double(P.k1 - oz));
            v4d dz = fk < P.lz ? P.lz - fk : (fk > P.hz ? fk - P.hz : zero);
            Z.dzz = dz * dz;
            Z.nzk = P.nz * fk;
            Z.set(tri, fk);
        }
        for (int64_t i = P.i0; i <= P.i1; ++i) {
            double fi = double(i);
            double dx = box_gap(fi, P.lx, P.hx);
            for (int64_t j = P.j0; j <= P.j1; ++j) {
                double fj = double(j);
                double dy = box_gap(fj, P.ly, P.hy);
                double dxy = dx * dx + dy * dy;
                if (dxy >= w2) continue;
                int64_t base = ((i - ox) << 6) | ((j - oy) << 3);
                double pxy = P.nx * fi + P.ny * fj - P.nd;
                bool row_ready = false;
                for (int h = h_lo; h <= h_hi; ++h) {
                    const ZHalf &Z = half[h];
                    double *bh = best + base + 4 * h;
                    int32_t *th = bt + base + 4 * h;
                    v4d cur;
                    std::memcpy(&cur, bh, sizeof cur);
                    v4d s = pxy + Z.nzk;
                    // The scalar culls, lane by lane (negated as written, for NaN).
                    v4m pass = Z.valid & ~((dxy + Z.dzz) >= cur) & ~((s * s) >= cur);
                    if (!_mm256_movemask_pd((__m256d)pass)) continue;
                    if (!row_ready) {
                        tri.row(fi, fj);
                        row_ready = true;
                    }
                    v4d d2 = dist2_x4(tri, Z);
                    // The scalar update, lane by lane, without a branch per lane.
                    v4m win = pass & (d2 < cur);
                    v4m tie = pass & (d2 == cur);
                    v4i bt4;
                    std::memcpy(&bt4, th, sizeof bt4);
                    if (_mm256_movemask_pd((__m256d)tie)) win |= tie & (__builtin_convertvector(bt4, v4m) > t);
                    v4d nb4 = win ? d2 : cur;
                    v4i w4 = __builtin_shufflevector((v8i)win, (v8i)win, 0, 2, 4, 6);
                    v4i nt4 = w4 ? t : bt4;
                    std::memcpy(bh, &nb4, sizeof nb4);
                    std::memcpy(th, &nt4, sizeof nt4);
                }
            }
        }
    }
    block_finish(best, bt);
}

__attribute__((target("avx2"))) static void band_blocks_avx2(const BandArgs &A, int64_t n) {
#pragma omp parallel for if(n > 1) schedule(dynamic, 1)
    for (int64_t b = 0; b < n; ++b) band_block_x4(A, b);
}
#endif

// Ask the kernel for 2 MiB pages on the 2 MiB-aligned part of a new output buffer (Linux
// transparent huge pages in "madvise" mode, the common default). The band's distances and
// nearest triangles (12 bytes a voxel: 110 MB at 512 voxels across) are first touched
// here, by the worker threads, one 4 KiB page fault (and a trip into the kernel) each
// otherwise: the band stage's page faults on the face scan go from 28k to 8k. A hint
// only: where huge pages are off or none are free the kernel uses small ones, and values
// never change.
static void huge_pages(void *p, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    const uintptr_t H = uintptr_t(2) << 20;
    uintptr_t a = (uintptr_t(p) + H - 1) & ~(H - 1), e = (uintptr_t(p) + bytes) & ~(H - 1);
    if (e > a) madvise((void *)a, e - a, MADV_HUGEPAGE);
#endif
}

// Exact unsigned distance to the nearest triangle for the voxels of each 8^3 block: the
// scan conversion of OpenVDB's meshToVolume (Museth, VDB, ACM TOG 32(3), 2013, section 6).
// Blocks are the unit of parallel work, so each voxel's minimum is owned by one thread;
// ties go to the lower triangle index.
static auto band_distance(In<double> tris, In<double> tri_lo, In<double> tri_hi, In<double> planes,
                          In<int64_t> block_origins, In<int64_t> starts, In<int32_t> pair_tris, double width,
                          bool vector) {
    need(tris, "tris", {-1, 9});
    int64_t f = tris.shape(0);
    need(tri_lo, "tri_lo", {f, 3});
    need(tri_hi, "tri_hi", {f, 3});
    need(planes, "planes", {f, 4});
    need(block_origins, "block_origins", {-1, 3});
    int64_t n = block_origins.shape(0);
    need(starts, "starts", {n + 1});
    need(pair_tris, "pair_tris", {-1});
    auto dist = new_array<double>({size_t(n), 512});
    auto nearest = new_array<int32_t>({size_t(n), 512});
    const double *T = tris.data(), *TL = tri_lo.data(), *TH = tri_hi.data(), *PL = planes.data();
    const int64_t *BO = block_origins.data(), *ST = starts.data();
    const int32_t *PT = pair_tris.data();
    double *D = dist.data();
    int32_t *NR = nearest.data();
    huge_pages(D, sizeof(double) * 512 * size_t(n));
    huge_pages(NR, sizeof(int32_t) * 512 * size_t(n));
    double w2 = width * width;
    {
        nb::gil_scoped_release release;
        BandArgs A{T, TL, TH, PL, BO, ST, PT, D, NR, width, w2};
#ifdef DISTMAP_BAND_AVX2
        if (vector && __builtin_cpu_supports("avx2"))
            band_blocks_avx2(A, n);
        else
#endif
            band_blocks_scalar(A, n);
    }
    return std::make_tuple(dist, nearest);
}

// Spread the low 21 bits of x to every third bit (for Morton codes).
static inline int64_t spread_bits(int64_t x) {
    x &= 0x1FFFFF;
    x = (x | (x << 32)) & 0x1F00000000FFFF;
    x = (x | (x << 16)) & 0x1F0000FF0000FF;
    x = (x | (x << 8)) & 0x100F00F00F00F00F;
    x = (x | (x << 4)) & 0x10C30C30C30C30C3;
    x = (x | (x << 2)) & 0x1249249249249249;
    return x;
}

static nb::ndarray<nb::numpy, int64_t> morton_codes(In<double> points, In<double> lo, double scale) {
    need(points, "points", {-1, 3});
    need(lo, "lo", {3});
    int64_t m = points.shape(0);
    auto out = new_array<int64_t>({size_t(m)});
    const double *P = points.data(), *L = lo.data();
    int64_t *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 4096) schedule(static)
        for (int64_t i = 0; i < m; ++i) {
            int64_t c = 0;
            for (int a = 0; a < 3; ++a) {
                int64_t q = int64_t((P[3 * i + a] - L[a]) * scale);
                q = std::min(std::max(q, int64_t(0)), (int64_t(1) << 21) - 1);
                c |= spread_bits(q) << a;
            }
            o[i] = c;
        }
    }
    return out;
}

void register_triangle_distance(nb::module_ &m) {
    m.def("closest_points", &closest_points, nb::arg("points"), nb::arg("tris"));
    m.def("triangle_planes", &triangle_planes, nb::arg("tris"));
    m.def("triangle_boxes", &triangle_boxes, nb::arg("tris"), nb::arg("width"));
    m.def("count_block_pairs", &count_block_pairs, nb::arg("block_lo"), nb::arg("block_hi"), nb::arg("tris"),
          nb::arg("width"));
    m.def("block_pairs", &block_pairs, nb::arg("block_lo"), nb::arg("block_hi"), nb::arg("offsets"),
          nb::arg("key_bias"), nb::arg("key_bits"), nb::arg("tris"), nb::arg("width"));
    m.def("band_distance", &band_distance, nb::arg("tris"), nb::arg("tri_lo"), nb::arg("tri_hi"),
          nb::arg("planes"), nb::arg("block_origins"), nb::arg("starts"), nb::arg("pair_tris"), nb::arg("width"),
          nb::arg("vector") = true);
    m.def("morton_codes", &morton_codes, nb::arg("points"), nb::arg("lo"), nb::arg("scale"));
}

}  // namespace distmap::mesh
