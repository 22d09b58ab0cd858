// distmap.levelset._mesh_native: adaptive dual contouring of a sparse level set.
//
// Ju, Losasso, Schaefer & Warren, "Dual contouring of Hermite data", SIGGRAPH 2002:
// one vertex per cell (per surface component of the cell), placed by minimising the
// quadric error function (QEF) of the tangent planes at the cell's edge crossings, one
// quad per sign-changing edge joining the vertices of its four cells. Here the Hermite
// data is the trilinear interpolant of the grid's values: the crossing on an edge is
// exact for it (the field is linear along an edge) and the normal is its gradient in
// the cell. Manifold as in Schaefer, Ju & Warren, "Manifold dual contouring" (TVCG
// 2007): a cell gets one vertex per loop of its marching-cubes boundary, with
// ambiguous faces resolved by their four signs alone (inside corners kept apart), so
// the two cells sharing a face always agree. Adaptivity: within each 8^3 leaf block
// (as OpenVDB's volumeToMesh merges voxels within a leaf), an octree of 2^3, 4^3 and
// 8^3 nodes is collapsed bottom-up where every child collapsed, the node passes Ju et
// al.'s topological safety test (signs at edge, face and cube midpoints agree with a
// corner; one surface component), its vertex lies within the caller's bound of every
// tangent plane it replaces, its quadric is not of full rank (no corner or tip) and, for
// a smooth (rank-1) node, its normals stay within the caller's cone. Cells that keep
// their vertex (no node holding them merges): those whose own quadric is of full rank,
// and the eight around a voxel whose sign differs from five or six of its six
// neighbours (the end of a spike one voxel thin, whose tip no single cell or node sees
// as a corner). All geometry is in index space (voxel units).
#include <nanobind/stl/tuple.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <vector>

#include "distmap_native.h"

namespace distmap::levelset_mesh {

namespace {

// -- marching-cubes component table ---------------------------------------------------
// Corner c = dx | dy << 1 | dz << 2. Edge ids: x-edges dy + 2dz, y-edges 4 + dx + 2dz,
// z-edges 8 + dx + 2dy.
struct Tables {
    int8_t comp[256][12];  // component of each crossing edge, -1 where no crossing
    int8_t ncomp[256];
    int8_t amb_face[256];  // 1 where some face has four crossings
    int corner[12][2];
    int axis[12];
    Tables() {
        for (int e = 0; e < 12; ++e) {
            int a = e / 4, r = e % 4, lo_bit = r & 1, hi_bit = r >> 1;
            int d[3] = {0, 0, 0};
            // the two fixed coordinates, in order (y,z) for x, (x,z) for y, (x,y) for z
            int o1 = a == 0 ? 1 : 0, o2 = a == 2 ? 1 : 2;
            d[o1] = lo_bit;
            d[o2] = hi_bit;
            d[a] = 0;
            corner[e][0] = d[0] | d[1] << 1 | d[2] << 2;
            d[a] = 1;
            corner[e][1] = d[0] | d[1] << 1 | d[2] << 2;
            axis[e] = a;
        }
        for (int cfg = 0; cfg < 256; ++cfg) {
            int parent[12];
            bool cross[12];
            for (int e = 0; e < 12; ++e) {
                parent[e] = e;
                cross[e] = ((cfg >> corner[e][0]) & 1) != ((cfg >> corner[e][1]) & 1);
            }
            auto find = [&](int x) {
                while (parent[x] != x) x = parent[x] = parent[parent[x]];
                return x;
            };
            auto unite = [&](int x, int y) { parent[find(x)] = find(y); };
            amb_face[cfg] = 0;
            for (int fa = 0; fa < 3; ++fa)
                for (int side = 0; side < 2; ++side) {
                    int fe[4], n = 0;
                    for (int e = 0; e < 12; ++e) {
                        if (axis[e] == fa) continue;
                        int c0 = corner[e][0];
                        if (((c0 >> fa) & 1) == side) fe[n++] = e;
                    }
                    int xe[4], nx = 0;
                    for (int i = 0; i < 4; ++i)
                        if (cross[fe[i]]) xe[nx++] = fe[i];
                    if (nx == 2) {
                        unite(xe[0], xe[1]);
                    } else if (nx == 4) {
                        amb_face[cfg] = 1;
                        // keep each inside corner apart: join the two face edges at it
                        for (int c = 0; c < 8; ++c) {
                            if (((c >> fa) & 1) != side || !((cfg >> c) & 1)) continue;
                            int at[2], m = 0;
                            for (int i = 0; i < 4; ++i)
                                if (corner[fe[i]][0] == c || corner[fe[i]][1] == c) at[m++] = fe[i];
                            unite(at[0], at[1]);
                        }
                    }
                }
            int label[12], nc = 0;
            for (int e = 0; e < 12; ++e) label[e] = -1;
            for (int e = 0; e < 12; ++e) {
                comp[cfg][e] = -1;
                if (!cross[e]) continue;
                int r = find(e);
                if (label[r] < 0) label[r] = nc++;
                comp[cfg][e] = int8_t(label[r]);
            }
            ncomp[cfg] = int8_t(nc);
        }
    }
};

const Tables &tables() {
    static const Tables t;
    return t;
}

// -- block lookup -----------------------------------------------------------------------
constexpr int64_t KEY_BIAS = 1 << 20;

inline int64_t block_key(int64_t bx, int64_t by, int64_t bz) {
    return ((bx + KEY_BIAS) << 42) | ((by + KEY_BIAS) << 21) | (bz + KEY_BIAS);
}

inline uint64_t mix(uint64_t x) {
    x ^= x >> 33;
    x *= 0xff51afd7ed558ccdULL;
    x ^= x >> 33;
    x *= 0xc4ceb9fe1a85ec53ULL;
    x ^= x >> 33;
    return x;
}

struct BlockMap {
    std::vector<int64_t> keys;
    std::vector<int32_t> vals;
    uint64_t mask = 0;
    explicit BlockMap(size_t n) {
        size_t cap = 16;
        while (cap < 2 * n + 1) cap <<= 1;
        keys.assign(cap, INT64_MIN);
        vals.assign(cap, -1);
        mask = cap - 1;
    }
    void insert(int64_t k, int32_t v) {
        uint64_t h = mix(uint64_t(k)) & mask;
        while (keys[h] != INT64_MIN && keys[h] != k) h = (h + 1) & mask;
        keys[h] = k;
        vals[h] = v;
    }
    int32_t find(int64_t k) const {
        uint64_t h = mix(uint64_t(k)) & mask;
        while (true) {
            if (keys[h] == k) return vals[h];
            if (keys[h] == INT64_MIN) return -1;
            h = (h + 1) & mask;
        }
    }
};

template <typename T>
struct Field {
    const int32_t *origins;  // (M, 3) block origins: leaves first, then ghosts
    const T *leaf;           // (N, 512)
    const double *ghost;     // (M - N,) constant value of each ghost block
    int64_t n_leaves, n_blocks;
    double fallback;
    BlockMap map;
    Field(const int32_t *o, const T *l, const double *g, int64_t n, int64_t m, double fb)
        : origins(o), leaf(l), ghost(g), n_leaves(n), n_blocks(m), fallback(fb), map(size_t(m)) {
        for (int64_t b = 0; b < m; ++b)
            map.insert(block_key(o[3 * b] >> 3, o[3 * b + 1] >> 3, o[3 * b + 2] >> 3), int32_t(b));
    }
    int32_t block_of(int64_t i, int64_t j, int64_t k) const { return map.find(block_key(i >> 3, j >> 3, k >> 3)); }
    double at_block(int32_t b, int64_t i, int64_t j, int64_t k) const {
        if (b < 0) return fallback;
        if (b < n_leaves) return double(leaf[int64_t(b) * 512 + (i & 7) * 64 + (j & 7) * 8 + (k & 7)]);
        return ghost[b - n_leaves];
    }
    double at(int64_t i, int64_t j, int64_t k) const { return at_block(block_of(i, j, k), i, j, k); }
    double trilinear(double x, double y, double z) const {
        double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
        int64_t i = int64_t(fx), j = int64_t(fy), k = int64_t(fz);
        double u = x - fx, v = y - fy, w = z - fz;
        double c[8];
        for (int q = 0; q < 8; ++q) c[q] = at(i + (q & 1), j + ((q >> 1) & 1), k + (q >> 2));
        double x00 = c[0] + u * (c[1] - c[0]), x10 = c[2] + u * (c[3] - c[2]);
        double x01 = c[4] + u * (c[5] - c[4]), x11 = c[6] + u * (c[7] - c[6]);
        double y0 = x00 + v * (x10 - x00), y1 = x01 + v * (x11 - x01);
        return y0 + w * (y1 - y0);
    }
};

// -- quadric error functions --------------------------------------------------------------
struct Qef {
    double a00 = 0, a01 = 0, a02 = 0, a11 = 0, a12 = 0, a22 = 0;
    double b0 = 0, b1 = 0, b2 = 0, c = 0;
    double m0 = 0, m1 = 0, m2 = 0;
    int n = 0;
    void add(const double p[3], const double nn[3]) {
        double d = nn[0] * p[0] + nn[1] * p[1] + nn[2] * p[2];
        a00 += nn[0] * nn[0]; a01 += nn[0] * nn[1]; a02 += nn[0] * nn[2];
        a11 += nn[1] * nn[1]; a12 += nn[1] * nn[2]; a22 += nn[2] * nn[2];
        b0 += nn[0] * d; b1 += nn[1] * d; b2 += nn[2] * d;
        c += d * d;
        m0 += p[0]; m1 += p[1]; m2 += p[2];
        ++n;
    }
    void add(const Qef &q) {
        a00 += q.a00; a01 += q.a01; a02 += q.a02; a11 += q.a11; a12 += q.a12; a22 += q.a22;
        b0 += q.b0; b1 += q.b1; b2 += q.b2; c += q.c;
        m0 += q.m0; m1 += q.m1; m2 += q.m2;
        n += q.n;
    }
    double error(const double x[3]) const {
        double ax0 = a00 * x[0] + a01 * x[1] + a02 * x[2];
        double ax1 = a01 * x[0] + a11 * x[1] + a12 * x[2];
        double ax2 = a02 * x[0] + a12 * x[1] + a22 * x[2];
        double e = x[0] * ax0 + x[1] * ax1 + x[2] * ax2 - 2 * (b0 * x[0] + b1 * x[1] + b2 * x[2]) + c;
        return e > 0 ? e : 0;
    }
};

// Eigen-decomposition of a symmetric 3x3 matrix by cyclic Jacobi rotations.
void jacobi3(double A[3][3], double V[3][3], double w[3]) {
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) V[i][j] = i == j;
    for (int sweep = 0; sweep < 24; ++sweep) {
        double off = A[0][1] * A[0][1] + A[0][2] * A[0][2] + A[1][2] * A[1][2];
        if (off < 1e-30) break;
        for (int p = 0; p < 2; ++p)
            for (int q = p + 1; q < 3; ++q) {
                if (std::fabs(A[p][q]) < 1e-300) continue;
                double theta = (A[q][q] - A[p][p]) / (2 * A[p][q]);
                double t = (theta >= 0 ? 1 : -1) / (std::fabs(theta) + std::sqrt(theta * theta + 1));
                double cs = 1 / std::sqrt(t * t + 1), sn = t * cs;
                for (int k = 0; k < 3; ++k) {
                    double akp = A[k][p], akq = A[k][q];
                    A[k][p] = cs * akp - sn * akq;
                    A[k][q] = sn * akp + cs * akq;
                }
                for (int k = 0; k < 3; ++k) {
                    double apk = A[p][k], aqk = A[q][k];
                    A[p][k] = cs * apk - sn * aqk;
                    A[q][k] = sn * apk + cs * aqk;
                }
                for (int k = 0; k < 3; ++k) {
                    double vkp = V[k][p], vkq = V[k][q];
                    V[k][p] = cs * vkp - sn * vkq;
                    V[k][q] = sn * vkp + cs * vkq;
                }
            }
    }
    for (int i = 0; i < 3; ++i) w[i] = A[i][i];
}

// The QEF's minimiser nearest the mass point: x = m + A^+ (b - A m), singular values
// under `rel` of the largest truncated (Ju et al. 2002, sec. 2.3; Lindstrom 2000), then
// clamped to the box [lo, hi]. Returns the residual at the clamped point.
double solve(const Qef &q, const double lo[3], const double hi[3], double rel, double x[3], int *rank = nullptr) {
    double m[3] = {q.m0 / q.n, q.m1 / q.n, q.m2 / q.n};
    double A[3][3] = {{q.a00, q.a01, q.a02}, {q.a01, q.a11, q.a12}, {q.a02, q.a12, q.a22}};
    double r[3] = {q.b0 - (q.a00 * m[0] + q.a01 * m[1] + q.a02 * m[2]),
                   q.b1 - (q.a01 * m[0] + q.a11 * m[1] + q.a12 * m[2]),
                   q.b2 - (q.a02 * m[0] + q.a12 * m[1] + q.a22 * m[2])};
    double V[3][3], w[3];
    jacobi3(A, V, w);
    double wmax = std::max({std::fabs(w[0]), std::fabs(w[1]), std::fabs(w[2])});
    for (int i = 0; i < 3; ++i) x[i] = m[i];
    if (rank) *rank = 0;
    for (int k = 0; k < 3; ++k) {
        if (!(std::fabs(w[k]) > rel * wmax) || wmax <= 0) continue;
        if (rank) ++*rank;
        double proj = V[0][k] * r[0] + V[1][k] * r[1] + V[2][k] * r[2];
        double s = proj / w[k];
        for (int i = 0; i < 3; ++i) x[i] += s * V[i][k];
    }
    for (int i = 0; i < 3; ++i) x[i] = std::min(std::max(x[i], lo[i]), hi[i]);
    return q.error(x);
}

// Hermite data of one crossing edge of a cell, in the cell's local coordinates:
// the crossing point (exact for the trilinear field, linear along the edge) and the unit
// gradient of the cell's trilinear interpolant there.
void crossing(const double c[8], int e, double level, const Tables &tb, double p[3], double nrm[3]) {
    int c0 = tb.corner[e][0], c1 = tb.corner[e][1], a = tb.axis[e];
    double v0 = c[c0], v1 = c[c1];
    double t = (level - v0) / (v1 - v0);
    t = std::min(std::max(t, 0.0), 1.0);
    p[0] = c0 & 1; p[1] = (c0 >> 1) & 1; p[2] = (c0 >> 2) & 1;
    p[a] = t;
    double u = p[0], v = p[1], w = p[2];
    nrm[0] = (1 - v) * (1 - w) * (c[1] - c[0]) + v * (1 - w) * (c[3] - c[2]) + (1 - v) * w * (c[5] - c[4]) +
             v * w * (c[7] - c[6]);
    nrm[1] = (1 - u) * (1 - w) * (c[2] - c[0]) + u * (1 - w) * (c[3] - c[1]) + (1 - u) * w * (c[6] - c[4]) +
             u * w * (c[7] - c[5]);
    nrm[2] = (1 - u) * (1 - v) * (c[4] - c[0]) + u * (1 - v) * (c[5] - c[1]) + (1 - u) * v * (c[6] - c[2]) +
             u * v * (c[7] - c[3]);
    double len = std::sqrt(nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]);
    if (len > 0) {
        for (int i = 0; i < 3; ++i) nrm[i] /= len;
    } else {  // a flat spot: the edge's own direction, towards increasing values
        nrm[0] = nrm[1] = nrm[2] = 0;
        nrm[a] = v1 > v0 ? 1 : -1;
    }
}

struct BlockOut {
    std::vector<double> pos;  // local vertex positions (index space, absolute)
    int32_t first[512];       // first local vertex of each cell, -1 where none
    uint8_t cfg[512];
    uint8_t merged[512];      // 1 where the cell belongs to a collapsed node (one vertex)
};

template <typename T>
struct Contour {
    const Field<T> &F;
    double level, tol2, rel;
    int max_node;
    double tol, min_cos, rank_rel;
    bool cone_all, keep_corners;
    double inv_h, ftol;  // 1 / voxel size (values to voxels); bound on |F| at a merged vertex
    const Tables &tb = tables();

    // Values at local corners 0..8 of block b (origin o), index [x*81 + y*9 + z].
    void gather(const int32_t o[3], int32_t b, double *g) const {
        for (int x = 0; x < 9; ++x)
            for (int y = 0; y < 9; ++y)
                for (int z = 0; z < 9; ++z) {
                    int64_t i = o[0] + x, j = o[1] + y, k = o[2] + z;
                    g[x * 81 + y * 9 + z] = (x < 8 && y < 8 && z < 8) ? F.at_block(b, i, j, k) : F.at(i, j, k);
                }
    }

    static int corner_cfg(const double *g, int x, int y, int z, int s, double level, double c[8]) {
        int cfg = 0;
        for (int q = 0; q < 8; ++q) {
            double v = g[(x + s * (q & 1)) * 81 + (y + s * ((q >> 1) & 1)) * 9 + (z + s * (q >> 2))];
            if (c) c[q] = v;
            if (v < level) cfg |= 1 << q;
        }
        return cfg;
    }

    // Ju et al.'s topological safety test for collapsing the node of size s at (x,y,z):
    // the sign at the middle of every node edge and face and at its centre agrees with
    // the sign of at least one corner of that edge, face or node.
    bool topo_safe(const double *g, int x, int y, int z, int s) const {
        int h = s / 2;
        auto in = [&](int a, int b2, int c2) { return g[(x + a) * 81 + (y + b2) * 9 + (z + c2)] < level; };
        // edges
        for (int e = 0; e < 12; ++e) {
            int c0 = tb.corner[e][0], c1 = tb.corner[e][1], a = tb.axis[e];
            int p[3] = {s * (c0 & 1), s * ((c0 >> 1) & 1), s * (c0 >> 2)};
            bool s0 = in(p[0], p[1], p[2]);
            bool s1 = in(s * (c1 & 1), s * ((c1 >> 1) & 1), s * (c1 >> 2));
            p[a] = h;
            bool sm = in(p[0], p[1], p[2]);
            if (sm != s0 && sm != s1) return false;
        }
        // faces
        for (int a = 0; a < 3; ++a)
            for (int side = 0; side < 2; ++side) {
                int p[3] = {h, h, h};
                p[a] = side * s;
                bool sm = in(p[0], p[1], p[2]);
                bool ok = false;
                for (int q = 0; q < 8 && !ok; ++q) {
                    int d[3] = {q & 1, (q >> 1) & 1, q >> 2};
                    if (d[a] != side) continue;
                    if (in(s * d[0], s * d[1], s * d[2]) == sm) ok = true;
                }
                if (!ok) return false;
            }
        bool sc = in(h, h, h);
        for (int q = 0; q < 8; ++q)
            if (in(s * (q & 1), s * ((q >> 1) & 1), s * (q >> 2)) == sc) return true;
        return false;
    }

    // Largest distance from the node's vertex v to a tangent plane of its crossings: the
    // merged node passes only where every one of its planes runs within the bound.
    double max_plane_distance(const double *g, int x0, int y0, int z0, int s, const double v[3], bool cone) const {
        double worst = 0;
        double nsum[3] = {0, 0, 0};
        std::vector<double> &ns = scratch_normals();
        ns.clear();
        for (int x = x0; x < x0 + s; ++x)
            for (int y = y0; y < y0 + s; ++y)
                for (int z = z0; z < z0 + s; ++z) {
                    double c[8];
                    int cfg = corner_cfg(g, x, y, z, 1, level, c);
                    if (cfg == 0 || cfg == 255) continue;
                    for (int e = 0; e < 12; ++e) {
                        if (tb.comp[cfg][e] < 0) continue;
                        double p[3], n[3];
                        crossing(c, e, level, tb, p, n);
                        double d = n[0] * (v[0] - x - p[0]) + n[1] * (v[1] - y - p[1]) + n[2] * (v[2] - z - p[2]);
                        worst = std::max(worst, std::fabs(d));
                        for (int i = 0; i < 3; ++i) nsum[i] += n[i];
                        ns.insert(ns.end(), {n[0], n[1], n[2]});
                    }
                }
        if (cone && min_cos > -1) {
            // a normal cone: no merging across a tip or a tight bend, whose tangent planes
            // can all pass near one point while the merged triangles cut the feature off
            double len = std::sqrt(nsum[0] * nsum[0] + nsum[1] * nsum[1] + nsum[2] * nsum[2]);
            if (!(len > 0)) return HUGE_VAL;
            for (size_t i = 0; i < ns.size(); i += 3)
                if ((ns[i] * nsum[0] + ns[i + 1] * nsum[1] + ns[i + 2] * nsum[2]) / len < min_cos) return HUGE_VAL;
        }
        return worst;
    }

    static std::vector<double> &scratch_normals() {
        thread_local std::vector<double> v;
        return v;
    }

    void block(int32_t b, BlockOut &out, double *g) const {
        const int32_t *o = F.origins + 3 * int64_t(b);
        gather(o, b, g);
        std::memset(out.merged, 0, sizeof(out.merged));
        for (int i = 0; i < 512; ++i) out.first[i] = -1;
        // one QEF per cell (cells of one component; several components solve alone)
        std::vector<Qef> cq(512);
        std::vector<uint8_t> ok(512, 0);  // 1: empty or one component (may collapse)
        bool any = false;
        // Voxels whose sign differs from five or six of their six neighbours: the end of
        // a spike (or pit) one voxel thin. The cells around one keep their vertices: the
        // tip's crossings spread over up to eight cells and nodes, none of which alone
        // sees a corner, and merging them cuts the spike back (Bob's tuft).
        uint8_t spike[729];
        const bool tips = tol2 >= 0 && max_node >= 2 && keep_corners;
        if (tips) {
            for (int x = 0; x < 9; ++x)
                for (int y = 0; y < 9; ++y)
                    for (int z = 0; z < 9; ++z) {
                        const bool in0 = g[x * 81 + y * 9 + z] < level;
                        int differ = 0;
                        for (int a = 0; a < 3; ++a)
                            for (int sd = -1; sd <= 1; sd += 2) {
                                int p[3] = {x, y, z};
                                p[a] += sd;
                                double val = (p[0] >= 0 && p[0] < 9 && p[1] >= 0 && p[1] < 9 && p[2] >= 0 && p[2] < 9)
                                                 ? g[p[0] * 81 + p[1] * 9 + p[2]]
                                                 : F.at(o[0] + p[0], o[1] + p[1], o[2] + p[2]);
                                differ += (val < level) != in0;
                            }
                        spike[x * 81 + y * 9 + z] = differ >= 5;
                    }
        }
        for (int x = 0; x < 8; ++x)
            for (int y = 0; y < 8; ++y)
                for (int z = 0; z < 8; ++z) {
                    int ci = x * 64 + y * 8 + z;
                    double c[8];
                    int cfg = corner_cfg(g, x, y, z, 1, level, c);
                    out.cfg[ci] = uint8_t(cfg);
                    int nc = tb.ncomp[cfg];
                    ok[ci] = nc <= 1;
                    if (nc == 0) continue;
                    any = true;
                    Qef q[4];
                    for (int e = 0; e < 12; ++e) {
                        int k = tb.comp[cfg][e];
                        if (k < 0) continue;
                        double p[3], n[3];
                        crossing(c, e, level, tb, p, n);
                        p[0] += x; p[1] += y; p[2] += z;
                        q[k].add(p, n);
                    }
                    cq[ci] = q[0];
                    bool corner = false;
                    if (nc == 1 && tol2 >= 0 && max_node >= 2 && keep_corners) {
                        // a cell whose own planes span space holds a corner or a tip: it
                        // keeps its vertex, so no merged neighbour can cut the feature off
                        double lo[3] = {double(x), double(y), double(z)}, hi[3] = {x + 1.0, y + 1.0, z + 1.0};
                        double v[3];
                        int rank = 0;
                        solve(q[0], lo, hi, rank_rel, v, &rank);
                        corner = rank >= 3;
                        for (int q = 0; q < 8 && tips && !corner; ++q)
                            corner = spike[(x + (q & 1)) * 81 + (y + ((q >> 1) & 1)) * 9 + (z + (q >> 2))];
                    }
                    if (nc > 1 || tol2 < 0 || max_node < 2 || corner) {
                        // solved now: this cell keeps its own vertices
                        out.first[ci] = int32_t(out.pos.size() / 3);
                        double lo[3] = {double(x), double(y), double(z)}, hi[3] = {x + 1.0, y + 1.0, z + 1.0};
                        for (int k = 0; k < nc; ++k) {
                            double v[3];
                            solve(q[k], lo, hi, rel, v);
                            for (int i = 0; i < 3; ++i) out.pos.push_back(o[i] + v[i]);
                        }
                        ok[ci] = 0;
                    }
                }
        if (!any) return;
        if (tol2 >= 0 && max_node >= 2) collapse(g, o, out, cq, ok);
    }

    // Bottom-up octree collapse of the block's cells, then vertices for what remains.
    void collapse(const double *g, const int32_t o[3], BlockOut &out, std::vector<Qef> &cq,
                  std::vector<uint8_t> &ok) const {
        // level L holds nodes of size s = 1 << L, (8/s)^3 of them
        std::vector<Qef> nq[4];
        std::vector<uint8_t> nok[4];
        std::vector<std::array<double, 3>> nv[4];
        nq[0] = cq;
        nok[0] = ok;
        int top = 0;
        for (int L = 1; L <= 3 && (1 << L) <= max_node; ++L) {
            int s = 1 << L, n = 8 / s, nc = 2 * n;  // nc: children per axis
            nq[L].assign(n * n * n, Qef());
            nok[L].assign(n * n * n, 0);
            nv[L].assign(n * n * n, {0, 0, 0});
            bool any_ok = false;
            for (int X = 0; X < n; ++X)
                for (int Y = 0; Y < n; ++Y)
                    for (int Z = 0; Z < n; ++Z) {
                        int ni = (X * n + Y) * n + Z;
                        bool all = true;
                        Qef q;
                        for (int d = 0; d < 8 && all; ++d) {
                            int cx = 2 * X + (d & 1), cy = 2 * Y + ((d >> 1) & 1), cz = 2 * Z + (d >> 2);
                            int ch = (cx * nc + cy) * nc + cz;
                            if (!nok[L - 1][ch]) all = false;
                            else q.add(nq[L - 1][ch]);
                        }
                        if (!all) continue;
                        int x = X * s, y = Y * s, z = Z * s;
                        int cfg = corner_cfg(g, x, y, z, s, level, nullptr);
                        if (tb.ncomp[cfg] > 1 || tb.amb_face[cfg]) continue;
                        if ((q.n == 0) != (tb.ncomp[cfg] == 0)) continue;
                        if (!topo_safe(g, x, y, z, s)) continue;
                        if (q.n > 0) {
                            double lo[3] = {double(x), double(y), double(z)};
                            double hi[3] = {double(x + s), double(y + s), double(z + s)};
                            double v[3];
                            int rank = 0;
                            double err = solve(q, lo, hi, rel, v);
                            double vr[3];
                            solve(q, lo, hi, rank_rel, vr, &rank);
                            if (err > tol2 * q.n) continue;
                            // a corner or tip (normals spanning space) keeps its cells, as
                            // does a smooth patch bending more than the normal cone; a
                            // crease (rank 2) merges along its length
                            if (rank >= 3) continue;
                            if (max_plane_distance(g, x, y, z, s, v, cone_all || rank == 1) > tol) continue;
                            // the planes can agree on a point the field does not: keep the
                            // merged vertex near the zero set too (values in voxels)
                            double fv = F.trilinear(o[0] + v[0], o[1] + v[1], o[2] + v[2]) - level;
                            if (std::fabs(fv) * inv_h > ftol) continue;
                            nv[L][ni] = {v[0], v[1], v[2]};
                        }
                        nq[L][ni] = q;
                        nok[L][ni] = 1;
                        any_ok = true;
                    }
            if (!any_ok) break;
            top = L;
        }
        // Assign vertices top-down: a cell takes the vertex of its largest collapsed node.
        std::vector<uint8_t> done(512, 0);
        for (int L = top; L >= 0; --L) {
            int s = 1 << L, n = 8 / s;
            for (int X = 0; X < n; ++X)
                for (int Y = 0; Y < n; ++Y)
                    for (int Z = 0; Z < n; ++Z) {
                        int ni = (X * n + Y) * n + Z;
                        int x0 = X * s, y0 = Y * s, z0 = Z * s;
                        if (done[x0 * 64 + y0 * 8 + z0]) continue;
                        if (L > 0 && !nok[L][ni]) continue;
                        if (L == 0 && !ok[ni]) continue;  // solved in block() already
                        const Qef &q = nq[L][ni];
                        if (q.n == 0) {
                            for (int x = x0; x < x0 + s; ++x)
                                for (int y = y0; y < y0 + s; ++y)
                                    for (int z = z0; z < z0 + s; ++z) done[x * 64 + y * 8 + z] = 1;
                            continue;
                        }
                        int32_t vid = int32_t(out.pos.size() / 3);
                        double v[3];
                        if (L > 0) {
                            v[0] = nv[L][ni][0]; v[1] = nv[L][ni][1]; v[2] = nv[L][ni][2];
                        } else {
                            double lo[3] = {double(x0), double(y0), double(z0)};
                            double hi[3] = {x0 + 1.0, y0 + 1.0, z0 + 1.0};
                            solve(q, lo, hi, rel, v);
                        }
                        for (int i = 0; i < 3; ++i) out.pos.push_back(o[i] + v[i]);
                        for (int x = x0; x < x0 + s; ++x)
                            for (int y = y0; y < y0 + s; ++y)
                                for (int z = z0; z < z0 + s; ++z) {
                                    int ci = x * 64 + y * 8 + z;
                                    done[ci] = 1;
                                    out.first[ci] = vid;
                                    out.merged[ci] = 1;
                                }
                    }
        }
    }
};

template <typename T>
auto dual_contour(In<int32_t> origins, In<T> leaf_values, In<double> ghost_values, double level,
                  double tol, double rel, int max_node, double fallback, double voxel_size,
                  double min_cos, double rank_rel, bool cone_all, bool keep_corners) {
    if (origins.ndim() != 2 || origins.shape(1) != 3) throw std::invalid_argument("origins must be (M, 3)");
    if (leaf_values.ndim() != 2 || leaf_values.shape(1) != 512)
        throw std::invalid_argument("leaf_values must be (N, 512)");
    int64_t n = leaf_values.shape(0), m = origins.shape(0);
    if (ghost_values.ndim() != 1 || int64_t(ghost_values.shape(0)) != m - n)
        throw std::invalid_argument("ghost_values must be (M - N,)");
    if (!(max_node == 1 || max_node == 2 || max_node == 4 || max_node == 8))
        throw std::invalid_argument("max_node must be 1, 2, 4 or 8");
    const int32_t *O = origins.data();
    std::vector<double> verts;
    std::vector<int64_t> tris;
    {
        nb::gil_scoped_release release;
        Field<T> F(O, leaf_values.data(), ghost_values.data(), n, m, fallback);
        // Cell blocks: every leaf and the blocks below it on each axis, whose cells
        // reach into the leaf (all present: the caller adds the 26 neighbours).
        std::vector<int32_t> tindex(m, -1), tlist;
        for (int64_t b = 0; b < n; ++b)
            for (int d = 0; d < 8; ++d) {
                int32_t c = F.block_of(O[3 * b] - 8 * (d & 1), O[3 * b + 1] - 8 * ((d >> 1) & 1),
                                       O[3 * b + 2] - 8 * (d >> 2));
                if (c >= 0 && tindex[c] < 0) {
                    tindex[c] = int32_t(tlist.size());
                    tlist.push_back(c);
                }
            }
        int64_t nt = int64_t(tlist.size());
        std::vector<BlockOut> outs(nt);
        Contour<T> C{F, level, tol < 0 ? -1.0 : tol * tol, rel, max_node, tol, min_cos, rank_rel, cone_all, keep_corners, 1.0 / voxel_size, 0.25 + 2 * tol};
#pragma omp parallel
        {
            std::vector<double> g(729);
#pragma omp for schedule(dynamic, 16)
            for (int64_t t = 0; t < nt; ++t) C.block(tlist[t], outs[t], g.data());
        }
        std::vector<int64_t> off(nt + 1, 0);
        for (int64_t t = 0; t < nt; ++t) off[t + 1] = off[t] + int64_t(outs[t].pos.size() / 3);
        verts.resize(3 * off[nt]);
#pragma omp parallel for schedule(static)
        for (int64_t t = 0; t < nt; ++t)
            std::copy(outs[t].pos.begin(), outs[t].pos.end(), verts.begin() + 3 * off[t]);
        const Tables &tb = tables();
        // one triangle list per block, joined in block order: the output does not depend
        // on how the threads shared the blocks
        std::vector<std::vector<int64_t>> parts(nt);
        const double *P = verts.data();
#pragma omp parallel
        {
            std::vector<double> g(729);
#pragma omp for schedule(dynamic, 16)
            for (int64_t t = 0; t < nt; ++t) {
                std::vector<int64_t> &mine = parts[t];
                int32_t b = tlist[t];
                const int32_t *o = O + 3 * int64_t(b);
                C.gather(o, b, g.data());
                bool leaf_block = b < n;
                for (int x = 0; x < 8; ++x)
                    for (int y = 0; y < 8; ++y)
                        for (int z = 0; z < 8; ++z) {
                            double v0 = g[x * 81 + y * 9 + z];
                            bool in0 = v0 < level;
                            for (int a = 0; a < 3; ++a) {
                                int nx = x + (a == 0), ny = y + (a == 1), nz = z + (a == 2);
                                bool in1 = g[nx * 81 + ny * 9 + nz] < level;
                                if (in0 == in1) continue;
                                int64_t gi = o[0] + x, gj = o[1] + y, gk = o[2] + z;
                                if (!leaf_block) {
                                    int32_t nb2 = F.block_of(gi + (a == 0), gj + (a == 1), gk + (a == 2));
                                    if (nb2 < 0 || nb2 >= n) continue;
                                }
                                // the four cells around the edge, counter-clockwise about +axis
                                static const int AB[4][2] = {{1, 1}, {0, 1}, {0, 0}, {1, 0}};
                                int64_t ids[4];
                                bool bad = false;
                                for (int q = 0; q < 4 && !bad; ++q) {
                                    int ca = AB[q][0], cb = AB[q][1];
                                    int64_t ci = gi, cj = gj, ck = gk;
                                    int eid;
                                    if (a == 0) { cj -= ca; ck -= cb; eid = ca + 2 * cb; }
                                    else if (a == 1) { ck -= ca; ci -= cb; eid = 4 + cb + 2 * ca; }  // (z, x): z x x = +y
                                    else { ci -= ca; cj -= cb; eid = 8 + ca + 2 * cb; }
                                    int32_t cbk = F.block_of(ci, cj, ck);
                                    int32_t ct = cbk < 0 ? -1 : tindex[cbk];
                                    if (ct < 0) { bad = true; break; }
                                    const BlockOut &bo = outs[ct];
                                    int li = int((ci & 7) * 64 + (cj & 7) * 8 + (ck & 7));
                                    int32_t f = bo.first[li];
                                    if (f < 0) { bad = true; break; }
                                    int k = bo.merged[li] ? 0 : tb.comp[bo.cfg[li]][eid];
                                    if (k < 0) { bad = true; break; }
                                    ids[q] = off[ct] + f + k;
                                }
                                if (bad) continue;
                                if (!in0) { std::swap(ids[0], ids[3]); std::swap(ids[1], ids[2]); }
                                int64_t u[4];
                                int nu = 0;
                                for (int q = 0; q < 4; ++q)
                                    if (ids[q] != ids[(q + 3) % 4]) u[nu++] = ids[q];
                                if (nu == 4) {
                                    // split along the diagonal whose middle lies nearer the zero set
                                    auto mid = [&](int64_t p, int64_t q) {
                                        return std::fabs(F.trilinear(0.5 * (P[3 * p] + P[3 * q]),
                                                                     0.5 * (P[3 * p + 1] + P[3 * q + 1]),
                                                                     0.5 * (P[3 * p + 2] + P[3 * q + 2])) - level);
                                    };
                                    if (mid(u[0], u[2]) <= mid(u[1], u[3])) {
                                        mine.insert(mine.end(), {u[0], u[1], u[2], u[0], u[2], u[3]});
                                    } else {
                                        mine.insert(mine.end(), {u[0], u[1], u[3], u[1], u[2], u[3]});
                                    }
                                } else if (nu == 3) {
                                    mine.insert(mine.end(), {u[0], u[1], u[2]});
                                }
                            }
                        }
            }
        }
        size_t total = 0;
        for (auto &p : parts) total += p.size();
        tris.reserve(total);
        for (auto &p : parts) tris.insert(tris.end(), p.begin(), p.end());
    }
    auto V = new_array<double>({verts.size() / 3, 3});
    std::copy(verts.begin(), verts.end(), V.data());
    auto Tr = new_array<int64_t>({tris.size() / 3, 3});
    std::copy(tris.begin(), tris.end(), Tr.data());
    return std::make_tuple(V, Tr);
}

// Trilinear samples and index-space gradients at (K, 3) index points (for the checks
// of the Python side: distance of a mesh to the zero set by Newton refinement).
template <typename T>
auto sample(In<int32_t> origins, In<T> leaf_values, In<double> ghost_values, In<double> points,
            double fallback) {
    int64_t n = leaf_values.shape(0), m = origins.shape(0), k = points.shape(0);
    if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (K, 3)");
    if (int64_t(ghost_values.shape(0)) != m - n) throw std::invalid_argument("ghost_values must be (M - N,)");
    auto val = new_array<double>({size_t(k)});
    auto grad = new_array<double>({size_t(k), 3});
    const double *p = points.data();
    double *vo = val.data(), *go = grad.data();
    {
        nb::gil_scoped_release release;
        Field<T> F(origins.data(), leaf_values.data(), ghost_values.data(), n, m, fallback);
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < k; ++i) {
            double x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
            double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
            int64_t a = int64_t(fx), b = int64_t(fy), c0 = int64_t(fz);
            double u = x - fx, v = y - fy, w = z - fz;
            double c[8];
            for (int q = 0; q < 8; ++q) c[q] = F.at(a + (q & 1), b + ((q >> 1) & 1), c0 + (q >> 2));
            double x00 = c[0] + u * (c[1] - c[0]), x10 = c[2] + u * (c[3] - c[2]);
            double x01 = c[4] + u * (c[5] - c[4]), x11 = c[6] + u * (c[7] - c[6]);
            double y0 = x00 + v * (x10 - x00), y1 = x01 + v * (x11 - x01);
            vo[i] = y0 + w * (y1 - y0);
            go[3 * i] = (1 - v) * (1 - w) * (c[1] - c[0]) + v * (1 - w) * (c[3] - c[2]) +
                        (1 - v) * w * (c[5] - c[4]) + v * w * (c[7] - c[6]);
            go[3 * i + 1] = (1 - u) * (1 - w) * (c[2] - c[0]) + u * (1 - w) * (c[3] - c[1]) +
                            (1 - u) * w * (c[6] - c[4]) + u * w * (c[7] - c[5]);
            go[3 * i + 2] = y1 - y0;
        }
    }
    return std::make_tuple(val, grad);
}

}  // namespace

}  // namespace distmap::levelset_mesh

NB_MODULE(_mesh_native, m) {
    using namespace distmap::levelset_mesh;
    namespace nb = nanobind;
    m.doc() = "Adaptive dual contouring of sparse level sets (Ju et al. 2002).";
    m.def("dual_contour", &dual_contour<float>, nb::arg("origins"), nb::arg("leaf_values").noconvert(),
          nb::arg("ghost_values"), nb::arg("level"), nb::arg("tol"), nb::arg("rel"), nb::arg("max_node"),
          nb::arg("fallback"), nb::arg("voxel_size"), nb::arg("min_cos"),
          nb::arg("rank_rel"), nb::arg("cone_all"), nb::arg("keep_corners"));
    m.def("dual_contour", &dual_contour<double>, nb::arg("origins"), nb::arg("leaf_values").noconvert(),
          nb::arg("ghost_values"), nb::arg("level"), nb::arg("tol"), nb::arg("rel"), nb::arg("max_node"),
          nb::arg("fallback"), nb::arg("voxel_size"), nb::arg("min_cos"),
          nb::arg("rank_rel"), nb::arg("cone_all"), nb::arg("keep_corners"));
    m.def("sample", &sample<float>, nb::arg("origins"), nb::arg("leaf_values").noconvert(), nb::arg("ghost_values"),
          nb::arg("points"), nb::arg("fallback"));
    m.def("sample", &sample<double>, nb::arg("origins"), nb::arg("leaf_values").noconvert(), nb::arg("ghost_values"),
          nb::arg("points"), nb::arg("fallback"));
}
