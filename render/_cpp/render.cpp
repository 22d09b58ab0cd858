// Kernels of the renderer and the normal estimators (port of render/_kernels.py).
//
// A grid is passed as its dense block table (or an empty one), its sorted packed leaf keys,
// its (N, 512) leaf values (float32 or float64) and its three tile tables, exactly what
// formats/_grid_kernels looks values up in (grid_search.h); a world point goes to index space
// through a (3, 4) world-to-index affine. Every value is used as float64 and every operation
// keeps the numba kernels' order, so images are the same to the last bit. The Python wrappers
// (render/normals.py, render/raycast.py) check every input before calling in here.
//
// Estimator codes: 0 CD2, 1 CD4, 2 cubic B-spline derivative, 3 Sobel, 4 Gaussian derivative.
// Every gradient is with respect to index coordinates.
#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "distmap_native.h"
#include "grid_search.h"

namespace distmap {
namespace {

constexpr int EST_CD2 = 0, EST_CD4 = 1, EST_BSPLINE = 2, EST_SOBEL = 3, EST_GAUSSIAN = 4;
constexpr double INF = std::numeric_limits<double>::infinity();

using AnyArray = nb::ndarray<nb::ro, nb::c_contig, nb::device::cpu>;  // any dtype, read-only

// One grid's lookup tables: the tree (grid_search.h's GridView: block codes, tiles, the
// background) and a dense block table of the codes (covering every leaf and level-1 tile), so
// that a block's code is one load; without a table (nx == 0), the tree's searches.
template <typename T>
struct Field {
    GridView<T> tree;
    const int32_t *bidx; int64_t nx, ny, nz;
    int64_t blo0, blo1, blo2;

    int64_t block(int64_t bx, int64_t by, int64_t bz) const {
        if (nx > 0) {
            const int64_t x = bx - blo0, y = by - blo1, z = bz - blo2;
            if (0 <= x && x < nx && 0 <= y && y < ny && 0 <= z && z < nz) return bidx[(x * ny + y) * nz + z];
            return -1;
        }
        return tree.block_code(bx, by, bz);
    }

    // Value of voxel (i, j, k).
    double value(int64_t i, int64_t j, int64_t k) const {
        const int64_t c = block(i >> 3, j >> 3, k >> 3);
        if (c >= 0) return tree.leaf(c, i, j, k);
        return tree.constant(c, i, j, k);
    }

    // The rare corners outside the block table or in an upper tile, kept out of line so
    // that the inlined sampler stays small.
    __attribute__((noinline)) double value_cold(int64_t i, int64_t j, int64_t k) const { return value(i, j, k); }

    // Value of voxel (i, j, k): one table load where the table covers it.
    inline double corner(int64_t i, int64_t j, int64_t k) const {
        const int64_t x = (i >> 3) - blo0, y = (j >> 3) - blo1, z = (k >> 3) - blo2;
        if (0 <= x && x < nx && 0 <= y && y < ny && 0 <= z && z < nz) {
            const int64_t c = bidx[(x * ny + y) * nz + z];
            if (c >= 0) return tree.leaf(c, i, j, k);
            if (c <= -2) return tree.t1v[-2 - c];
            if (tree.n2 == 0 && tree.n3 == 0) return tree.background;
        }
        return value_cold(i, j, k);
    }

    // Trilinear interpolation at one index point (grid_search.h's stencil). Two out of three
    // points have their 2x2x2 stencil inside one 8^3 block: one block lookup serves all eight
    // corners there.
    __attribute__((always_inline)) inline double trilinear(double x, double y, double z) const {
        const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
        const int64_t i0 = int64_t(fx), j0 = int64_t(fy), k0 = int64_t(fz);
        const double tx = x - fx, ty = y - fy, tz = z - fz;
        const int64_t li = i0 & 7, lj = j0 & 7, lk = k0 & 7;
        if (li < 7 && lj < 7 && lk < 7 && nx > 0) {
            const int64_t bx = (i0 >> 3) - blo0, by = (j0 >> 3) - blo1, bz = (k0 >> 3) - blo2;
            if (0 <= bx && bx < nx && 0 <= by && by < ny && 0 <= bz && bz < nz) {
                const int64_t n = bidx[(bx * ny + by) * nz + bz];
                if (n >= 0) {
                    const T *v = tree.values + n * 512;
                    return trilinear_stencil(
                        [v](int64_t i, int64_t j, int64_t k) { return double(v[leaf_offset(i, j, k)]); }, i0, j0,
                        k0, tx, ty, tz);
                }
                if (n <= -2) return tree.t1v[-2 - n];
                if (tree.n2 == 0 && tree.n3 == 0) return tree.background;
            }
        }
        return trilinear_stencil([this](int64_t i, int64_t j, int64_t k) { return corner(i, j, k); }, i0, j0, k0,
                                 tx, ty, tz);
    }
};

// The eleven arrays and the background of a grid as they come from Python
// (render.normals.grid_arrays); `vals` is float32 or float64, dispatched on at run time.
struct GridArgs {
    nb::ndarray<const int32_t, nb::c_contig, nb::device::cpu> bidx;
    In<int64_t> blo, keys;
    AnyArray vals;
    In<int64_t> t1k; In<double> t1v;
    In<int64_t> t2k; In<double> t2v;
    In<int64_t> t3k; In<double> t3v;
    double bg;

    bool is_float() const {
        if (vals.dtype() == nb::dtype<float>()) return true;
        if (vals.dtype() == nb::dtype<double>()) return false;
        throw nb::type_error("leaf values must be float32 or float64");
    }

    template <typename T>
    Field<T> field() const {
        if (bidx.ndim() != 3) throw nb::value_error("the block table must be 3-D");
        if (blo.shape(0) != 3) throw nb::value_error("the block table's origin must be (3,)");
        if (vals.ndim() != 2 || vals.shape(1) != 512 || vals.shape(0) != keys.shape(0))
            throw nb::value_error("leaf values must be (N, 512) with N leaf keys");
        if (t1v.shape(0) != t1k.shape(0) || t2v.shape(0) != t2k.shape(0) || t3v.shape(0) != t3k.shape(0))
            throw nb::value_error("each tile table needs one value per key");
        const int64_t *b = blo.data();
        const GridView<T> tree{keys.data(), int64_t(keys.shape(0)), static_cast<const T *>(vals.data()),
                               t1k.data(), int64_t(t1k.shape(0)), t1v.data(),
                               t2k.data(), int64_t(t2k.shape(0)), t2v.data(),
                               t3k.data(), int64_t(t3k.shape(0)), t3v.data(), bg};
        return Field<T>{tree, bidx.data(), int64_t(bidx.shape(0)), int64_t(bidx.shape(1)), int64_t(bidx.shape(2)),
                        b[0], b[1], b[2]};
    }
};

// Run fn(Field<float>) or fn(Field<double>) by the grid's value type.
template <typename Fn>
auto with_field(const GridArgs &g, Fn &&fn) {
    if (g.is_float()) return fn(g.field<float>());
    return fn(g.field<double>());
}

struct Vec3 { double x, y, z; };

// -- gradient estimators --------------------------------------------------------------------
// Cubic B-spline weights and their derivatives at nodes -1, 0, 1, 2 for fraction t.
inline void bspline_weights(double t, double w[4], double d[4]) {
    const double s = 1.0 - t;
    w[0] = s * s * s / 6.0;
    w[1] = (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0;
    w[2] = (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0;
    w[3] = t * t * t / 6.0;
    d[0] = -0.5 * s * s;
    d[1] = 1.5 * t * t - 2.0 * t;
    d[2] = -1.5 * t * t + t + 0.5;
    d[3] = 0.5 * t * t;
}

// Normalisers of the Gaussian weights at nodes 0..n-1 for a point at u: (S, mu, M2) with
// w_a = exp(-((a - u) / sigma)^2 / 2) / S summing to 1, mu = sum w_a (a - u) and
// M2 = sum w_a ((a - u) - mu) (a - u).
inline void gauss_moments(double u, int64_t n, double sigma, double &s, double &mu, double &m2) {
    s = 0.0;
    double s1 = 0.0, s2 = 0.0;
    for (int64_t a = 0; a < n; ++a) {
        const double e = (double(a) - u) / sigma;
        const double w = std::exp(-0.5 * e * e);
        s += w;
        s1 += w * (double(a) - u);
        s2 += w * (double(a) - u) * (double(a) - u);
    }
    mu = s1 / s;
    m2 = s2 / s - mu * s1 / s;
}

// Smoothing weight and derivative weight of node a: sum(w) = 1, sum(d) = 0, sum(d (a - u)) = 1.
inline void gauss_weight(int64_t a, double u, double sigma, double s, double mu, double m2, double &w, double &d) {
    const double e = (double(a) - u) / sigma;
    w = std::exp(-0.5 * e * e) / s;
    d = w * ((double(a) - u) - mu) / m2;
}

template <typename T>
inline double cd4(const Field<T> &f, double x, double y, double z, double ex, double ey, double ez) {
    const double p1 = f.trilinear(x + ex, y + ey, z + ez);
    const double m1 = f.trilinear(x - ex, y - ey, z - ez);
    const double p2 = f.trilinear(x + 2.0 * ex, y + 2.0 * ey, z + 2.0 * ez);
    const double m2 = f.trilinear(x - 2.0 * ex, y - 2.0 * ey, z - 2.0 * ez);
    return (8.0 * (p1 - m1) - (p2 - m2)) / 12.0;
}

// Index-space gradient at one point by estimator `est`.
template <typename T>
Vec3 gradient(const Field<T> &f, double x, double y, double z, int est, double sigma) {
    if (est == EST_CD2) {
        return {0.5 * (f.trilinear(x + 1.0, y, z) - f.trilinear(x - 1.0, y, z)),
                0.5 * (f.trilinear(x, y + 1.0, z) - f.trilinear(x, y - 1.0, z)),
                0.5 * (f.trilinear(x, y, z + 1.0) - f.trilinear(x, y, z - 1.0))};
    }
    if (est == EST_CD4) {
        return {cd4(f, x, y, z, 1.0, 0.0, 0.0), cd4(f, x, y, z, 0.0, 1.0, 0.0), cd4(f, x, y, z, 0.0, 0.0, 1.0)};
    }
    if (est == EST_BSPLINE) {
        const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
        const int64_t i0 = int64_t(fx) - 1, j0 = int64_t(fy) - 1, k0 = int64_t(fz) - 1;
        double wx[4], dx[4], wy[4], dy[4], wz[4], dz[4];
        bspline_weights(x - fx, wx, dx);
        bspline_weights(y - fy, wy, dy);
        bspline_weights(z - fz, wz, dz);
        double gx = 0.0, gy = 0.0, gz = 0.0;
        for (int a = 0; a < 4; ++a)
            for (int b = 0; b < 4; ++b)
                for (int c = 0; c < 4; ++c) {
                    const double v = f.value(i0 + a, j0 + b, k0 + c);
                    gx += dx[a] * wy[b] * wz[c] * v;
                    gy += wx[a] * dy[b] * wz[c] * v;
                    gz += wx[a] * wy[b] * dz[c] * v;
                }
        return {gx, gy, gz};
    }
    if (est == EST_SOBEL) {
        // Trilinear interpolation of the 3x3x3 Sobel gradient at voxel centres equals the
        // same stencil applied to trilinear samples (both are linear and shift-invariant).
        double gx = 0.0, gy = 0.0, gz = 0.0;
        for (int a = -1; a < 2; ++a) {
            const double sa = a == 0 ? 2.0 : 1.0;
            for (int b = -1; b < 2; ++b) {
                const double sb = b == 0 ? 2.0 : 1.0;
                for (int c = -1; c < 2; ++c) {
                    const double sc = c == 0 ? 2.0 : 1.0;
                    if (a == 0 && b == 0 && c == 0) continue;
                    const double v = f.trilinear(x + a, y + b, z + c);
                    gx += double(a) * sb * sc * v;
                    gy += double(b) * sa * sc * v;
                    gz += double(c) * sa * sb * v;
                }
            }
        }
        // Smoothing [1, 2, 1] / 4 on two axes, derivative [-1, 0, 1] / 2 on the third.
        return {gx / 32.0, gy / 32.0, gz / 32.0};
    }
    // EST_GAUSSIAN: derivative of the Gaussian-filtered field at the point, the weights on
    // each axis normalised so that constants give 0 and linear ramps their exact slope
    // despite the truncated window; weights are recomputed in the loops (no allocation).
    const int64_t r = std::max<int64_t>(1, int64_t(std::ceil(3.0 * sigma)));
    const int64_t n = 2 * r;
    const int64_t cx = int64_t(std::floor(x)) - r + 1;
    const int64_t cy = int64_t(std::floor(y)) - r + 1;
    const int64_t cz = int64_t(std::floor(z)) - r + 1;
    const double ux = x - double(cx), uy = y - double(cy), uz = z - double(cz);
    double sx, mx, qx, sy, my, qy, sz, mz, qz;
    gauss_moments(ux, n, sigma, sx, mx, qx);
    gauss_moments(uy, n, sigma, sy, my, qy);
    gauss_moments(uz, n, sigma, sz, mz, qz);
    double gx = 0.0, gy = 0.0, gz = 0.0;
    for (int64_t a = 0; a < n; ++a) {
        double wa, da;
        gauss_weight(a, ux, sigma, sx, mx, qx, wa, da);
        for (int64_t b = 0; b < n; ++b) {
            double wb, db;
            gauss_weight(b, uy, sigma, sy, my, qy, wb, db);
            for (int64_t c = 0; c < n; ++c) {
                double wc, dc;
                gauss_weight(c, uz, sigma, sz, mz, qz, wc, dc);
                const double v = f.value(cx + a, cy + b, cz + c);
                gx += da * wb * wc * v;
                gy += wa * db * wc * v;
                gz += wa * wb * dc * v;
            }
        }
    }
    return {gx, gy, gz};
}

// -- shading --------------------------------------------------------------------------------
struct Lights {
    const double *dirs; const double *cols; int64_t n;
};

struct Material {
    double ka, kd, ks, shininess;
};

// Blinn-Phong colour of one sample (ambient + per light diffuse and specular); n the unit
// normal, v the unit vector towards the eye, c the base colour, `strength` the normal's
// magnitude (the patent scales diffuse and specular by it).
inline Vec3 phong(double nx, double ny, double nz, double vx, double vy, double vz, double cr, double cg,
                  double cb, const Lights &L, const Material &M, double strength) {
    double r = M.ka * cr, g = M.ka * cg, b = M.ka * cb;
    for (int64_t i = 0; i < L.n; ++i) {
        const double lx = L.dirs[3 * i], ly = L.dirs[3 * i + 1], lz = L.dirs[3 * i + 2];
        const double ndl = nx * lx + ny * ly + nz * lz;
        if (ndl <= 0.0) continue;
        const double hx = lx + vx, hy = ly + vy, hz = lz + vz;
        const double hn = std::sqrt(hx * hx + hy * hy + hz * hz);
        double spec = 0.0;
        if (hn > 0.0) {
            const double ndh = (nx * hx + ny * hy + nz * hz) / hn;
            if (ndh > 0.0) spec = M.ks * std::pow(ndh, M.shininess);
        }
        const double dif = M.kd * ndl;
        r += strength * L.cols[3 * i] * (dif * cr + spec);
        g += strength * L.cols[3 * i + 1] * (dif * cg + spec);
        b += strength * L.cols[3 * i + 2] * (dif * cb + spec);
    }
    return {r, g, b};
}

// -- ray set-up -----------------------------------------------------------------------------
struct Affine {
    double m[12];  // (3, 4) world-to-index
    inline Vec3 apply(double px, double py, double pz) const {
        return {m[0] * px + m[1] * py + m[2] * pz + m[3], m[4] * px + m[5] * py + m[6] * pz + m[7],
                m[8] * px + m[9] * py + m[10] * pz + m[11]};
    }
    inline Vec3 linear(double dx, double dy, double dz) const {
        return {m[0] * dx + m[1] * dy + m[2] * dz, m[4] * dx + m[5] * dy + m[6] * dz,
                m[8] * dx + m[9] * dy + m[10] * dz};
    }
    // g_world = A^-T g_index (m holds A^-1).
    inline Vec3 gradient_to_world(double gx, double gy, double gz) const {
        return {gx * m[0] + gy * m[4] + gz * m[8], gx * m[1] + gy * m[5] + gz * m[9],
                gx * m[2] + gy * m[6] + gz * m[10]};
    }
};

Affine affine(const In<double> &inv) {
    if (inv.ndim() != 2 || inv.shape(0) != 3 || inv.shape(1) != 4) throw nb::value_error("inv must be (3, 4)");
    Affine a;
    for (int i = 0; i < 12; ++i) a.m[i] = inv.data()[i];
    return a;
}

// Clip the interval (t0, t1) of o + t d to lo <= x <= hi on one axis.
inline void slab1(double o, double d, double lo, double hi, double &t0, double &t1) {
    if (d != 0.0) {
        double ta = (lo - o) / d, tb = (hi - o) / d;
        if (ta > tb) std::swap(ta, tb);
        t0 = std::max(t0, ta);
        t1 = std::min(t1, tb);
        return;
    }
    if (o < lo || o > hi) {
        t0 = 1.0;
        t1 = -1.0;
    }
}

// Ray parameter at which u + t d leaves [lo, hi) on one axis (inf if parallel).
inline double exit_at(double u, double d, double lo, double hi) {
    if (d > 0.0) return (hi - u) / d;
    if (d < 0.0) return (lo - u) / d;
    return INF;
}

// The chessboard proximity map of empty cells (proximity clouds: Cohen and Sheffer,
// "Proximity clouds -- an acceleration technique for 3D grid traversal", The Visual
// Computer 11 (1994)).
struct Proximity {
    const int32_t *d; int64_t nx, ny, nz;
    double lo0, lo1, lo2, cell, inv_cell;

    // Ray parameter (world units) that is safe to advance from index point u along the
    // index-space direction d (dlen = |d|, voxels per world unit) without any trilinear
    // stencil touching an occupied cell; 0 if none. At chessboard distance k >= 2 cells every
    // occupied voxel is at least (k - 1) cell - 1 voxels away; in an empty cell next to an
    // occupied one (k == 1) the ray may still cross the part [lo, hi - 1) per axis.
    inline double skip(double ux, double uy, double uz, double dx, double dy, double dz, double dlen) const {
        if (nx == 0) return 0.0;
        // (times the reciprocal of a power of two: the same as dividing by it, and cheaper)
        const int64_t cx = int64_t(std::floor((ux - lo0) * inv_cell));
        const int64_t cy = int64_t(std::floor((uy - lo1) * inv_cell));
        const int64_t cz = int64_t(std::floor((uz - lo2) * inv_cell));
        if (cx < 0 || cy < 0 || cz < 0 || cx >= nx || cy >= ny || cz >= nz) return 0.0;
        const int32_t dcell = d[(cx * ny + cy) * nz + cz];
        if (dcell < 1) return 0.0;
        // Every cell within chessboard distance dcell - 1 of this one is empty: the cube of
        // them, less the one voxel a trilinear stencil reaches beyond its point on the upper
        // side, is safe; the ray may go on to where it leaves that box.
        const double r = double(dcell - 1) * cell;
        const double lx = lo0 + double(cx) * cell - r, ly = lo1 + double(cy) * cell - r,
                     lz = lo2 + double(cz) * cell - r;
        const double span = cell + 2.0 * r - 1.0;
        if (ux < lx || uy < ly || uz < lz || ux >= lx + span || uy >= ly + span || uz >= lz + span) return 0.0;
        const double t = std::min(std::min(exit_at(ux, dx, lx, lx + span), exit_at(uy, dy, ly, ly + span)),
                                  exit_at(uz, dz, lz, lz + span));
        return t < INF ? t : 0.0;
    }
};

Proximity proximity(const nb::ndarray<const int32_t, nb::c_contig, nb::device::cpu> &prox, const In<double> &plo,
                    double cell) {
    if (prox.ndim() != 3 || plo.shape(0) != 3) throw nb::value_error("prox must be 3-D and plo (3,)");
    int ex = 0;
    if (!(cell > 0.0) || std::frexp(cell, &ex) != 0.5) throw nb::value_error("cell must be a power of two");
    const double *p = plo.data();
    return Proximity{prox.data(), int64_t(prox.shape(0)), int64_t(prox.shape(1)), int64_t(prox.shape(2)),
                     p[0], p[1], p[2], cell, 1.0 / cell};
}

// Options of the surface trace (see trace_surface's docstring in render/_kernels.py).
struct TraceOpts {
    double lo[3], hi[3];
    double iso;
    bool distance_step;
    double step_scale, relax, min_step, fixed_step;
    int64_t max_steps, refine_iters;
    double tol;
};

TraceOpts trace_opts(const In<double> &lo, const In<double> &hi, double iso, bool distance_step, double step_scale,
                     double relax, double min_step, double fixed_step, int64_t max_steps, int64_t refine_iters,
                     double tol) {
    if (lo.shape(0) != 3 || hi.shape(0) != 3) throw nb::value_error("lo and hi must be (3,)");
    TraceOpts o;
    for (int i = 0; i < 3; ++i) {
        o.lo[i] = lo.data()[i];
        o.hi[i] = hi.data()[i];
    }
    o.iso = iso;
    o.distance_step = distance_step;
    o.step_scale = step_scale;
    o.relax = relax;
    o.min_step = min_step;
    o.fixed_step = fixed_step;
    o.max_steps = max_steps;
    o.refine_iters = refine_iters;
    o.tol = tol;
    return o;
}

struct Hit { double t; int32_t n; };

// -- surface mode: sphere tracing -----------------------------------------------------------
// First crossing of value = iso along one ray (Hart, "Sphere tracing", The Visual Computer 12
// (1996)), over-relaxed (Keinert et al., "Enhanced sphere tracing", STAG 2014), empty cells
// crossed in one step from the proximity map, the bracket refined by Illinois regula falsi.
template <typename T>
Hit trace_ray(const Field<T> &f, const Affine &inv, const TraceOpts &o, const Proximity &P, double ox, double oy,
              double oz, double dx, double dy, double dz) {
    const Vec3 oi = inv.apply(ox, oy, oz);
    const Vec3 di = inv.linear(dx, dy, dz);
    const double oi0 = oi.x, oi1 = oi.y, oi2 = oi.z, di0 = di.x, di1 = di.y, di2 = di.z;
    const double dlen = std::sqrt(di0 * di0 + di1 * di1 + di2 * di2);  // voxels per world unit
    double t0 = 0.0, t1 = INF;
    slab1(oi0, di0, o.lo[0], o.hi[0], t0, t1);
    slab1(oi1, di1, o.lo[1], o.hi[1], t0, t1);
    slab1(oi2, di2, o.lo[2], o.hi[2], t0, t1);
    if (!(t1 > t0)) return {NAN, 0};
    double t = t0, fv = 0.0;
    // `have`: fv is the sample at t. After a step that the proximity map alone decided, the
    // landing point is not sampled and the next sample is compared with the last one taken
    // (tp, fp): rays cross empty space with no field samples at all.
    bool have = false, sampled = false, hit = false;
    double tp = t, fp = 0.0;
    int32_t n = 0;
    double ta = t, fa = fv, tb = t, fb = fv;
    double om = o.relax;
    while (n < o.max_steps) {
        if (t > t1) break;
        const double skip = P.skip(oi0 + t * di0, oi1 + t * di1, oi2 + t * di2, di0, di1, di2, dlen);
        if (!have) {
            if (skip >= o.min_step) {
                // (a skip shorter than the smallest step is ignored: a point that a rounding
                // left just inside a cell boundary must not stall the ray)
                t += skip;
                continue;
            }
            fv = f.trilinear(oi0 + t * di0, oi1 + t * di1, oi2 + t * di2) - o.iso;
            n += 1;
            if (sampled && (fp < 0.0) != (fv < 0.0)) {
                hit = true;
                ta = tp; fa = fp; tb = t; fb = fv;
                break;
            }
            have = true;
            sampled = true;
        }
        if (fv == 0.0) {
            hit = true;
            ta = t; fa = 0.0; tb = t; fb = 0.0;
            break;
        }
        const double radius = std::abs(fv) * o.step_scale;
        const double step = o.distance_step ? std::max(om * radius, o.min_step) : o.fixed_step;
        if (skip >= step) {
            // Empty space ahead: jump without sampling the landing point.
            tp = t;
            fp = fv;
            have = false;
            t += skip;
            continue;
        }
        const bool relaxed = o.distance_step && om > 1.0;
        if (t >= t1) break;
        const double tn = std::min(t + step, t1);
        const double fn = f.trilinear(oi0 + tn * di0, oi1 + tn * di1, oi2 + tn * di2) - o.iso;
        n += 1;
        if (relaxed && tn - t > radius + std::abs(fn) * o.step_scale) {
            // The over-relaxed step left a gap between the two distance spheres, where a thin
            // part could hide: undo it and take plain steps from here on.
            om = 1.0;
            continue;
        }
        if ((fv < 0.0) != (fn < 0.0) || fn == 0.0) {
            hit = true;
            ta = t; fa = fv; tb = tn; fb = fn;
            break;
        }
        t = tn;
        fv = fn;
    }
    if (!hit) return {NAN, n};
    int side = 0;
    for (int64_t it = 0; it < o.refine_iters; ++it) {
        if (fb == fa || tb - ta <= o.tol) break;
        double tc = (ta * fb - tb * fa) / (fb - fa);
        if (!(tc > ta && tc < tb)) tc = 0.5 * (ta + tb);
        const double fc = f.trilinear(oi0 + tc * di0, oi1 + tc * di1, oi2 + tc * di2) - o.iso;
        n += 1;
        if (fc == 0.0) return {tc, n};
        if ((fc < 0.0) == (fb < 0.0)) {
            tb = tc;
            fb = fc;
            if (side == -1) fa *= 0.5;
            side = -1;
        } else {
            ta = tc;
            fa = fc;
            if (side == 1) fb *= 0.5;
            side = 1;
        }
    }
    if (fb == fa) return {0.5 * (ta + tb), n};
    const double tc = (ta * fb - tb * fa) / (fb - fa);
    return {(tc >= ta && tc <= tb) ? tc : 0.5 * (ta + tb), n};
}

using Int32Grid = nb::ndarray<const int32_t, nb::c_contig, nb::device::cpu>;

void check_rays(const In<double> &a, const char *name) {
    if (a.ndim() != 2 || a.shape(1) != 3) throw nb::value_error((std::string(name) + " must be (M, 3)").c_str());
}

nb::ndarray<nb::numpy, double> trilinear_points(In<double> uvw, Int32Grid bidx, In<int64_t> blo, In<int64_t> keys,
                                                AnyArray vals, In<int64_t> t1k, In<double> t1v, In<int64_t> t2k,
                                                In<double> t2v, In<int64_t> t3k, In<double> t3v, double bg) {
    check_rays(uvw, "uvw");
    GridArgs g{bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg};
    const int64_t m = uvw.shape(0);
    auto out = new_array<double>({size_t(m)});
    double *o = out.data();
    const double *p = uvw.data();
    with_field(g, [&](auto f) {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t q = 0; q < m; ++q) o[q] = f.trilinear(p[3 * q], p[3 * q + 1], p[3 * q + 2]);
        return 0;
    });
    return out;
}

nb::ndarray<nb::numpy, double> gradient_points(In<double> uvw, int est, double sigma, Int32Grid bidx, In<int64_t> blo,
                                               In<int64_t> keys, AnyArray vals, In<int64_t> t1k, In<double> t1v,
                                               In<int64_t> t2k, In<double> t2v, In<int64_t> t3k, In<double> t3v,
                                               double bg) {
    check_rays(uvw, "uvw");
    GridArgs g{bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg};
    const int64_t m = uvw.shape(0);
    auto out = new_array<double>({size_t(m), 3});
    double *o = out.data();
    const double *p = uvw.data();
    with_field(g, [&](auto f) {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 256)
        for (int64_t q = 0; q < m; ++q) {
            const Vec3 gr = gradient(f, p[3 * q], p[3 * q + 1], p[3 * q + 2], est, sigma);
            o[3 * q] = gr.x;
            o[3 * q + 1] = gr.y;
            o[3 * q + 2] = gr.z;
        }
        return 0;
    });
    return out;
}

Lights lights(const In<double> &dirs, const In<double> &cols) {
    if (dirs.ndim() != 2 || dirs.shape(1) != 3 || cols.ndim() != 2 || cols.shape(1) != 3 ||
        cols.shape(0) != dirs.shape(0))
        throw nb::value_error("light_dirs and light_cols must be (L, 3)");
    return Lights{dirs.data(), cols.data(), int64_t(dirs.shape(0))};
}

nb::ndarray<nb::numpy, double> shade_phong(In<double> normals, In<double> view, In<double> colors,
                                           In<double> light_dirs, In<double> light_cols, double ka, double kd,
                                           double ks, double shininess) {
    check_rays(normals, "normals");
    check_rays(view, "view");
    check_rays(colors, "colors");
    const int64_t m = normals.shape(0);
    if (int64_t(view.shape(0)) != m || int64_t(colors.shape(0)) != m)
        throw nb::value_error("normals, view and colors must have the same length");
    const Lights L = lights(light_dirs, light_cols);
    const Material M{ka, kd, ks, shininess};
    auto out = new_array<double>({size_t(m), 3});
    double *o = out.data();
    const double *nn = normals.data(), *vv = view.data(), *cc = colors.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t p = 0; p < m; ++p) {
            const Vec3 c = phong(nn[3 * p], nn[3 * p + 1], nn[3 * p + 2], vv[3 * p], vv[3 * p + 1], vv[3 * p + 2],
                                 cc[3 * p], cc[3 * p + 1], cc[3 * p + 2], L, M, 1.0);
            o[3 * p] = c.x;
            o[3 * p + 1] = c.y;
            o[3 * p + 2] = c.z;
        }
    }
    return out;
}

nb::tuple trace_surface(In<double> origins, In<double> dirs, In<double> inv, In<double> lo, In<double> hi,
                        Int32Grid bidx, In<int64_t> blo, In<int64_t> keys, AnyArray vals, In<int64_t> t1k,
                        In<double> t1v, In<int64_t> t2k, In<double> t2v, In<int64_t> t3k, In<double> t3v, double bg,
                        double iso, bool distance_step, double step_scale, double relax, double min_step,
                        double fixed_step, int64_t max_steps, int64_t refine_iters, double tol, Int32Grid prox,
                        In<double> plo, double cell) {
    check_rays(origins, "origins");
    check_rays(dirs, "dirs");
    const int64_t m = origins.shape(0);
    if (int64_t(dirs.shape(0)) != m) throw nb::value_error("origins and dirs must have the same length");
    GridArgs g{bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg};
    const Affine A = affine(inv);
    const TraceOpts O = trace_opts(lo, hi, iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps,
                                   refine_iters, tol);
    const Proximity P = proximity(prox, plo, cell);
    auto t_out = new_array<double>({size_t(m)});
    auto s_out = new_array<int32_t>({size_t(m)});
    double *to = t_out.data();
    int32_t *so = s_out.data();
    const double *po = origins.data(), *pd = dirs.data();
    with_field(g, [&](auto f) {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 64)
        for (int64_t p = 0; p < m; ++p) {
            const Hit h = trace_ray(f, A, O, P, po[3 * p], po[3 * p + 1], po[3 * p + 2], pd[3 * p], pd[3 * p + 1],
                                    pd[3 * p + 2]);
            to[p] = h.t;
            so[p] = h.n;
        }
        return 0;
    });
    return nb::make_tuple(t_out, s_out);
}

// A whole surface image: per pixel the camera ray (as render.camera.Camera.rays), the trace,
// the normal by estimator `est` mapped to world space (times `sign`) and Blinn-Phong shading;
// float32 (h, w, 4) RGB and coverage, or with a (3,) `background` (h, w, 3) RGB over it,
// composited in float64 as raycast.render_grid did (rgb + (1 - coverage) background) and then
// rounded once. Rows go to the threads one at a time (dynamic schedule: the object fills the
// middle rows, so equal chunks would leave threads idle); `rows` is the order in which they are
// dealt. Every pixel is written by its thread, so the image's pages are first touched there
// and no serial pass fills it beforehand.
nb::ndarray<nb::numpy, float> render_surface(
    In<double> eye, In<double> fwd, In<double> right, In<double> up, bool perspective, double tan_half,
    double half_height, int64_t w, int64_t h, In<int64_t> rows, In<double> inv, In<double> lo, In<double> hi,
    Int32Grid bidx, In<int64_t> blo, In<int64_t> keys, AnyArray vals, In<int64_t> t1k, In<double> t1v,
    In<int64_t> t2k, In<double> t2v, In<int64_t> t3k, In<double> t3v, double bg, double iso, bool distance_step,
    double step_scale, double relax, double min_step, double fixed_step, int64_t max_steps, int64_t refine_iters,
    double tol, Int32Grid prox, In<double> plo, double cell, int est, double sigma, double sign, In<double> color,
    In<double> light_dirs, In<double> light_cols, double ka, double kd, double ks, double shininess,
    In<double> background) {
    if (eye.shape(0) != 3 || fwd.shape(0) != 3 || right.shape(0) != 3 || up.shape(0) != 3 || color.shape(0) != 3)
        throw nb::value_error("eye, fwd, right, up and color must be (3,)");
    if (background.ndim() != 1 || (background.shape(0) != 0 && background.shape(0) != 3))
        throw nb::value_error("background must be (0,) or (3,)");
    if (w < 1 || h < 1 || int64_t(rows.shape(0)) != h) throw nb::value_error("rows must list the h image rows");
    GridArgs g{bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg};
    const Affine A = affine(inv);
    const TraceOpts O = trace_opts(lo, hi, iso, distance_step, step_scale, relax, min_step, fixed_step, max_steps,
                                   refine_iters, tol);
    const Proximity P = proximity(prox, plo, cell);
    const Lights L = lights(light_dirs, light_cols);
    const Material M{ka, kd, ks, shininess};
    const int64_t *rw = rows.data();
    for (int64_t q = 0; q < h; ++q)
        if (rw[q] < 0 || rw[q] >= h) throw nb::value_error("rows must list the h image rows");
    const double E[3] = {eye.data()[0], eye.data()[1], eye.data()[2]};
    const double F[3] = {fwd.data()[0], fwd.data()[1], fwd.data()[2]};
    const double R[3] = {right.data()[0], right.data()[1], right.data()[2]};
    const double U[3] = {up.data()[0], up.data()[1], up.data()[2]};
    const double C[3] = {color.data()[0], color.data()[1], color.data()[2]};
    const bool over = background.shape(0) == 3;
    const int64_t nc = over ? 3 : 4;
    const double BG[3] = {over ? background.data()[0] : 0.0, over ? background.data()[1] : 0.0,
                          over ? background.data()[2] : 0.0};
    auto out = new_array<float>({size_t(h), size_t(w), size_t(nc)});
    float *o = out.data();
    const double aspect = double(w) / double(h);
    // One pixel's RGB and coverage, as float32 (the coverage is 0 or 1).
    auto put = [&](float *px, double r, double g, double b, double a) {
        if (over) {
            px[0] = float(r + (1.0 - a) * BG[0]);
            px[1] = float(g + (1.0 - a) * BG[1]);
            px[2] = float(b + (1.0 - a) * BG[2]);
        } else {
            px[0] = float(r);
            px[1] = float(g);
            px[2] = float(b);
            px[3] = float(a);
        }
    };
    with_field(g, [&](auto f) {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 1)
        for (int64_t q = 0; q < h; ++q) {
            const int64_t r = rw[q];
            const double y = 1.0 - 2.0 * (double(r) + 0.5) / double(h);
            float *orow = o + r * w * nc;
            for (int64_t c = 0; c < w; ++c) {
                const double x = (2.0 * (double(c) + 0.5) / double(w) - 1.0) * aspect;
                double ox, oy, oz, dx, dy, dz;
                if (perspective) {
                    ox = E[0];
                    oy = E[1];
                    oz = E[2];
                    dx = F[0] + tan_half * (x * R[0] + y * U[0]);
                    dy = F[1] + tan_half * (x * R[1] + y * U[1]);
                    dz = F[2] + tan_half * (x * R[2] + y * U[2]);
                    const double dn = std::sqrt(dx * dx + dy * dy + dz * dz);
                    dx /= dn;
                    dy /= dn;
                    dz /= dn;
                } else {
                    ox = E[0] + half_height * (x * R[0] + y * U[0]);
                    oy = E[1] + half_height * (x * R[1] + y * U[1]);
                    oz = E[2] + half_height * (x * R[2] + y * U[2]);
                    dx = F[0];
                    dy = F[1];
                    dz = F[2];
                }
                const Hit hit = trace_ray(f, A, O, P, ox, oy, oz, dx, dy, dz);
                const double t = hit.t;
                if (!(t == t)) {
                    put(orow + nc * c, 0.0, 0.0, 0.0, 0.0);
                    continue;
                }
                const Vec3 u = A.apply(ox + t * dx, oy + t * dy, oz + t * dz);
                const Vec3 gi = gradient(f, u.x, u.y, u.z, est, sigma);
                double wx = sign * (gi.x * A.m[0] + gi.y * A.m[4] + gi.z * A.m[8]);
                double wy = sign * (gi.x * A.m[1] + gi.y * A.m[5] + gi.z * A.m[9]);
                double wz = sign * (gi.x * A.m[2] + gi.y * A.m[6] + gi.z * A.m[10]);
                const double gn = std::sqrt(wx * wx + wy * wy + wz * wz);
                if (gn > 0.0) {
                    wx /= gn;
                    wy /= gn;
                    wz /= gn;
                } else {
                    // A vanished gradient (a flat spot of a density) shades as ambient only.
                    wx = wy = wz = 0.0;
                }
                const Vec3 col = phong(wx, wy, wz, -dx, -dy, -dz, C[0], C[1], C[2], L, M, 1.0);
                put(orow + nc * c, col.x, col.y, col.z, 1.0);
            }
        }
        return 0;
    });
    return out;
}

// -- volume mode: the patent's ray caster ---------------------------------------------------
struct Luts {
    double lo, scale;
    const double *color; const double *opacity; int64_t n;
};

// Colour and opacity of one value through the lookup tables (linear between entries).
inline void classify(double v, const Luts &T, double &r, double &g, double &b, double &a) {
    const int64_t nl = T.n;
    double u = (v - T.lo) * T.scale * double(nl - 1);
    if (!(u > 0.0)) u = 0.0;
    if (u > double(nl - 1)) u = double(nl) - 1.0;
    const int64_t i = std::min(int64_t(u), nl - 2);
    const double w = u - double(i);
    r = T.color[3 * i] * (1.0 - w) + T.color[3 * (i + 1)] * w;
    g = T.color[3 * i + 1] * (1.0 - w) + T.color[3 * (i + 1) + 1] * w;
    b = T.color[3 * i + 2] * (1.0 - w) + T.color[3 * (i + 1) + 2] * w;
    a = T.opacity[i] * (1.0 - w) + T.opacity[i + 1] * w;
}

Luts luts(double lo, double scale, const In<double> &color, const In<double> &opacity) {
    if (color.ndim() != 2 || color.shape(1) != 3 || color.shape(0) < 2 || opacity.shape(0) != color.shape(0))
        throw nb::value_error("color_lut must be (n, 3) with n >= 2 and opacity_lut (n,)");
    return Luts{lo, scale, color.data(), opacity.data(), int64_t(opacity.shape(0))};
}

// The patent's pre-classified sample: classify the 8 neighbours through the tables, then
// interpolate colour and opacity trilinearly (VisGetSampleColor and VisGetSampleTransp, with
// the weights the listing meant).
template <typename T>
inline void classified_sample(const Field<T> &f, double x, double y, double z, const Luts &L, double &r, double &g,
                              double &b, double &a) {
    const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
    const int64_t i0 = int64_t(fx), j0 = int64_t(fy), k0 = int64_t(fz);
    const double tx = x - fx, ty = y - fy, tz = z - fz;
    r = g = b = a = 0.0;
    for (int di = 0; di < 2; ++di) {
        const double wx = di == 1 ? tx : 1.0 - tx;
        for (int dj = 0; dj < 2; ++dj) {
            const double wy = dj == 1 ? ty : 1.0 - ty;
            for (int dk = 0; dk < 2; ++dk) {
                const double wz = dk == 1 ? tz : 1.0 - tz;
                const double w = wx * wy * wz;
                const double v = f.value(i0 + di, j0 + dj, k0 + dk);
                double cr, cg, cb, ca;
                classify(v, L, cr, cg, cb, ca);
                r += w * cr;
                g += w * cg;
                b += w * cb;
                a += w * ca;
            }
        }
    }
}

struct VolumeOpts {
    bool has_distance, preclassify, interior_only;
    double step, step_voxels, max_opacity, surface_width;
    int est;
    double sigma;
};

// One ray of composite_volume: premultiplied (r, g, b, opacity).
template <typename TD, typename TS>
void composite_ray(const Field<TD> &D, const Affine &dinv, const Field<TS> &S, const Affine &sinv, const Luts &LU,
                   const VolumeOpts &o, const Lights &L, const Material &M, const Proximity &P, double ox, double oy,
                   double oz, double dx, double dy, double dz, double t0, double t1, double *out) {
    out[0] = out[1] = out[2] = out[3] = 0.0;
    if (!(t1 > t0)) return;
    const int64_t nl = L.n;
    const double vx = -dx, vy = -dy, vz = -dz;
    const Vec3 dd = dinv.linear(dx, dy, dz);
    const double dl = std::sqrt(dd.x * dd.x + dd.y * dd.y + dd.z * dd.z);
    double trans = 1.0, cr = 0.0, cg = 0.0, cb = 0.0;
    double t = t0, prev = INF;
    while (t <= t1 && 1.0 - trans < o.max_opacity) {
        double px = ox + t * dx, py = oy + t * dy, pz = oz + t * dz;
        Vec3 u = dinv.apply(px, py, pz);
        const double skip = P.skip(u.x, u.y, u.z, dd.x, dd.y, dd.z, dl);
        if (skip >= o.step) {
            t += o.step * std::floor(skip / o.step);
            continue;
        }
        double dist = 0.0;
        Vec3 s{0.0, 0.0, 0.0};
        if (o.has_distance) {
            s = sinv.apply(px, py, pz);
            dist = S.trilinear(s.x, s.y, s.z);
            if (o.interior_only) {
                if (dist > 0.0) {
                    prev = dist;
                    t += o.step;
                    continue;
                }
                if (prev > 0.0 && prev < INF) {
                    // Just entered: re-anchor the samples at the crossing, so the depth of
                    // every sample below the surface is the same on every ray.
                    t -= o.step * (-dist) / (prev - dist);
                    px = ox + t * dx;
                    py = oy + t * dy;
                    pz = oz + t * dz;
                    u = dinv.apply(px, py, pz);
                    s = sinv.apply(px, py, pz);
                    dist = S.trilinear(s.x, s.y, s.z);
                }
                // Inside now, whatever the rounding of the re-anchored sample says.
                prev = std::min(dist, 0.0);
            }
        }
        double r, g, b, a;
        if (o.preclassify) {
            classified_sample(D, u.x, u.y, u.z, LU, r, g, b, a);
        } else {
            classify(D.trilinear(u.x, u.y, u.z), LU, r, g, b, a);
        }
        if (a <= 0.0) {
            t += o.step;
            continue;
        }
        if (a >= 1.0)
            a = 1.0;
        else
            a = 1.0 - std::pow(1.0 - a, o.step_voxels);
        if (nl > 0) {
            double mag = 1.0, wx, wy, wz;
            if (o.has_distance) {
                const Vec3 gi = gradient(S, s.x, s.y, s.z, o.est, o.sigma);
                const Vec3 gw = sinv.gradient_to_world(gi.x, gi.y, gi.z);
                wx = gw.x;
                wy = gw.y;
                wz = gw.z;
                mag = std::max(0.0, 1.0 - std::abs(dist) / o.surface_width);
            } else {
                const Vec3 gi = gradient(D, u.x, u.y, u.z, o.est, o.sigma);
                const Vec3 gw = dinv.gradient_to_world(gi.x, gi.y, gi.z);
                wx = -gw.x;
                wy = -gw.y;
                wz = -gw.z;
            }
            const double gn = std::sqrt(wx * wx + wy * wy + wz * wz);
            double sr = M.ka * r, sg = M.ka * g, sb = M.ka * b;
            if (gn > 0.0 && mag > 0.0) {
                const double nx = wx / gn, ny = wy / gn, nz = wz / gn;
                if (nx * vx + ny * vy + nz * vz >= 0.0) {
                    const Vec3 c = phong(nx, ny, nz, vx, vy, vz, r, g, b, L, M, mag);
                    sr = c.x;
                    sg = c.y;
                    sb = c.z;
                }
            }
            r = sr;
            g = sg;
            b = sb;
        }
        cr += trans * a * r;
        cg += trans * a * g;
        cb += trans * a * b;
        trans *= 1.0 - a;
        t += o.step;
    }
    out[0] = cr;
    out[1] = cg;
    out[2] = cb;
    out[3] = 1.0 - trans;
}

// Front-to-back emission-absorption compositing along each ray (the patent's VisProject,
// with its bugs fixed); (M, 4) premultiplied RGB and opacity. See render/_kernels.py.
nb::ndarray<nb::numpy, double> composite_volume(
    In<double> origins, In<double> dirs, In<double> t_near, In<double> t_far, In<double> dinv, Int32Grid dbidx,
    In<int64_t> dblo, In<int64_t> dkeys, AnyArray dvals, In<int64_t> d1k, In<double> d1v, In<int64_t> d2k,
    In<double> d2v, In<int64_t> d3k, In<double> d3v, double dbg, In<double> sinv, Int32Grid sbidx, In<int64_t> sblo,
    In<int64_t> skeys, AnyArray svals, In<int64_t> s1k, In<double> s1v, In<int64_t> s2k, In<double> s2v,
    In<int64_t> s3k, In<double> s3v, double sbg, bool has_distance, double lut_lo, double lut_scale,
    In<double> color_lut, In<double> opacity_lut, bool preclassify, double step, double step_voxels,
    double max_opacity, int est, double sigma, In<double> light_dirs, In<double> light_cols, double ka, double kd,
    double ks, double shininess, double surface_width, bool interior_only, Int32Grid prox, In<double> plo,
    double cell) {
    check_rays(origins, "origins");
    check_rays(dirs, "dirs");
    const int64_t m = origins.shape(0);
    if (int64_t(dirs.shape(0)) != m || int64_t(t_near.shape(0)) != m || int64_t(t_far.shape(0)) != m)
        throw nb::value_error("origins, dirs, t_near and t_far must have the same length");
    GridArgs gd{dbidx, dblo, dkeys, dvals, d1k, d1v, d2k, d2v, d3k, d3v, dbg};
    GridArgs gs{sbidx, sblo, skeys, svals, s1k, s1v, s2k, s2v, s3k, s3v, sbg};
    const Affine DA = affine(dinv), SA = affine(sinv);
    const Luts LU = luts(lut_lo, lut_scale, color_lut, opacity_lut);
    const Lights L = lights(light_dirs, light_cols);
    const Material M{ka, kd, ks, shininess};
    const Proximity P = proximity(prox, plo, cell);
    const VolumeOpts O{has_distance, preclassify, interior_only, step, step_voxels, max_opacity, surface_width,
                       est, sigma};
    auto out = new_array<double>({size_t(m), 4});
    double *o = out.data();
    const double *po = origins.data(), *pd = dirs.data(), *tn = t_near.data(), *tf = t_far.data();
    with_field(gd, [&](auto D) {
        return with_field(gs, [&](auto S) {
            nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 64)
            for (int64_t p = 0; p < m; ++p)
                composite_ray(D, DA, S, SA, LU, O, L, M, P, po[3 * p], po[3 * p + 1], po[3 * p + 2], pd[3 * p],
                              pd[3 * p + 1], pd[3 * p + 2], tn[p], tf[p], o + 4 * p);
            return 0;
        });
    });
    return out;
}

nb::tuple classify_one(double v, double lut_lo, double lut_scale, In<double> color_lut, In<double> opacity_lut) {
    const Luts LU = luts(lut_lo, lut_scale, color_lut, opacity_lut);
    double r, g, b, a;
    classify(v, LU, r, g, b, a);
    return nb::make_tuple(r, g, b, a);
}

// Chessboard distance, in cells, from every cell to the nearest occupied one (0 on occupied
// cells), by the two raster passes of the 3x3x3 chamfer with unit weights, which is exact for
// the chessboard metric (Rosenfeld and Pfaltz, "Sequential operations in digital picture
// processing", JACM 13 (1966); what scipy.ndimage.distance_transform_cdt computes, without
// importing scipy.ndimage into every render). Cells farther than any occupied one, or all of
// them when none is occupied, keep INT32_MAX.
nb::ndarray<nb::numpy, int32_t> chessboard_distance(nb::ndarray<const bool, nb::c_contig, nb::device::cpu> occupied) {
    if (occupied.ndim() != 3) throw nb::value_error("occupied must be 3-D");
    const int64_t X = occupied.shape(0), Y = occupied.shape(1), Z = occupied.shape(2);
    auto out = new_array<int32_t>({size_t(X), size_t(Y), size_t(Z)});
    int32_t *d = out.data();
    const bool *occ = occupied.data();
    {
        nb::gil_scoped_release release;
        const int32_t far = std::numeric_limits<int32_t>::max();
        for (int64_t i = 0; i < X * Y * Z; ++i) d[i] = occ[i] ? 0 : far;
        auto at = [&](int64_t x, int64_t y, int64_t z) -> int32_t & { return d[(x * Y + y) * Z + z]; };
        // Forward: the 13 neighbours before a cell in raster order; backward: the 13 after.
        for (int pass = 0; pass < 2; ++pass) {
            const int s = pass == 0 ? -1 : 1;
            for (int64_t xi = 0; xi < X; ++xi) {
                const int64_t x = pass == 0 ? xi : X - 1 - xi;
                for (int64_t yi = 0; yi < Y; ++yi) {
                    const int64_t y = pass == 0 ? yi : Y - 1 - yi;
                    for (int64_t zi = 0; zi < Z; ++zi) {
                        const int64_t z = pass == 0 ? zi : Z - 1 - zi;
                        int32_t best = at(x, y, z);
                        if (best == 0) continue;
                        for (int a = -1; a <= 1; ++a)
                            for (int b = -1; b <= 1; ++b)
                                for (int c = -1; c <= 1; ++c) {
                                    // causal neighbours: raster offset (a, b, c) before the cell
                                    const int lex = a != 0 ? a : (b != 0 ? b : c);
                                    if (lex != s) continue;
                                    const int64_t u = x + a, v = y + b, w = z + c;
                                    if (u < 0 || v < 0 || w < 0 || u >= X || v >= Y || w >= Z) continue;
                                    const int32_t n = at(u, v, w);
                                    if (n != far && n + 1 < best) best = n + 1;
                                }
                        at(x, y, z) = best;
                    }
                }
            }
        }
    }
    return out;
}

}  // namespace

void bind_png(nb::module_ &m);  // png.cpp

}  // namespace distmap

NB_MODULE(_native, m) {
    using namespace distmap;
    m.doc() = "Compiled kernels of distmap.render: ray casting, normal estimators, shading.";
    m.attr("EST_CD2") = EST_CD2;
    m.attr("EST_CD4") = EST_CD4;
    m.attr("EST_BSPLINE") = EST_BSPLINE;
    m.attr("EST_SOBEL") = EST_SOBEL;
    m.attr("EST_GAUSSIAN") = EST_GAUSSIAN;
    m.def("trilinear_points", &trilinear_points, "Trilinear samples at (M, 3) float64 index points; (M,) float64.");
    m.def("gradient_points", &gradient_points, "Index-space gradients at (M, 3) float64 index points; (M, 3) float64.");
    m.def("shade_phong", &shade_phong, "Blinn-Phong colours of M samples; (M, 3) float64.");
    m.def("trace_surface", &trace_surface, "First crossing of value = iso along each ray: (t (M,), steps (M,) int32).");
    m.def("render_surface", &render_surface, "A whole surface image; (h, w, 4) float64 RGB and coverage.");
    m.def("composite_volume", &composite_volume, "Front-to-back compositing along each ray; (M, 4) float64.");
    m.def("chessboard_distance", &chessboard_distance,
          "Chessboard distance (X, Y, Z) int32 from every cell to the nearest occupied one.");
    m.def("classify", &classify_one, "Colour and opacity (r, g, b, a) of one value through the lookup tables.");
    bind_png(m);
}
