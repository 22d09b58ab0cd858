// Scan kernels: tricubic B-spline evaluation, closest-point projection onto its iso-surface,
// the re-initialisation passes, separable filters, Otsu's threshold and block sign flags.
//
// A port of the numba kernels that were converters/_kernels/scan.py (see that module for the
// method and its references: Unser 1999 and Unser, Aldroubi & Eden 1993 for the splines,
// Chopp 2001 and Saye 2014 for the projections, Otsu 1979). The arithmetic is kept operation
// for operation, float64 where numba computed in float64 and rounded to float32 at the same
// stores, so slabs and split boxes still agree bit for bit and results match numba's.
#include "grid_native.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <tuple>

#include <nanobind/stl/tuple.h>
#include <vector>

namespace distmap::scan {

namespace {

constexpr double TINY = 1e-30;
constexpr double INF = std::numeric_limits<double>::infinity();

template <typename T>
using In3 = nb::ndarray<const T, nb::ndim<3>, nb::c_contig, nb::device::cpu>;
template <typename T>
using Out3 = nb::ndarray<T, nb::ndim<3>, nb::c_contig, nb::device::cpu>;

// A C-contiguous 3-D array as pointer and shape.
template <typename T>
struct Vol {
    T *p;
    int64_t n0, n1, n2;
    T &operator()(int64_t i, int64_t j, int64_t k) const { return p[(i * n1 + j) * n2 + k]; }
};

template <typename A>
auto vol(A &a) {
    using T = std::remove_reference_t<decltype(*a.data())>;
    return Vol<T>{a.data(), static_cast<int64_t>(a.shape(0)), static_cast<int64_t>(a.shape(1)),
                  static_cast<int64_t>(a.shape(2))};
}

template <typename T>
const T *need(const In<T> &a, size_t n, const char *what) {
    if (a.size() != n) throw std::invalid_argument(std::string(what) + ": wrong size");
    return a.data();
}

// ---------------------------------------------------------------------------------------
// the tricubic B-spline
// ---------------------------------------------------------------------------------------
struct W {
    double w[4], d[4], h[4];
};

inline W weights(double t) {
    double s = 1.0 - t, t2 = t * t, t3 = t2 * t;
    return {{s * s * s / 6.0, (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0, (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
             t3 / 6.0},
            {-0.5 * s * s, 1.5 * t2 - 2.0 * t, -1.5 * t2 + t + 0.5, 0.5 * t2},
            {s, 3.0 * t - 2.0, 1.0 - 3.0 * t, t}};
}

inline int64_t clampi(int64_t i, int64_t n) { return i < 0 ? 0 : (i >= n ? n - 1 : i); }

template <typename C>
void value_grad(const Vol<const C> &coef, double u0, double u1, double u2, double &f, double &g0, double &g1,
                double &g2) {
    double f0 = std::floor(u0), f1 = std::floor(u1), f2 = std::floor(u2);
    int64_t i0 = static_cast<int64_t>(f0) - 1, i1 = static_cast<int64_t>(f1) - 1, i2 = static_cast<int64_t>(f2) - 1;
    W A = weights(u0 - f0), B = weights(u1 - f1), Cw = weights(u2 - f2);
    f = g0 = g1 = g2 = 0.0;
    int64_t n0 = coef.n0, n1 = coef.n1, n2 = coef.n2;
    bool inner = i0 >= 0 && i1 >= 0 && i2 >= 0 && i0 + 3 < n0 && i1 + 3 < n1 && i2 + 3 < n2;
    int64_t k0 = inner ? i2 : clampi(i2, n2), k1 = inner ? i2 + 1 : clampi(i2 + 1, n2);
    int64_t k2 = inner ? i2 + 2 : clampi(i2 + 2, n2), k3 = inner ? i2 + 3 : clampi(i2 + 3, n2);
    for (int a = 0; a < 4; ++a) {
        int64_t ia = inner ? i0 + a : clampi(i0 + a, n0);
        double va = 0.0, vb = 0.0, vc = 0.0;
        for (int b = 0; b < 4; ++b) {
            int64_t ib = inner ? i1 + b : clampi(i1 + b, n1);
            const C *row = coef.p + (ia * n1 + ib) * n2;
            double x0 = row[k0], x1 = row[k1], x2 = row[k2], x3 = row[k3];
            double s = Cw.w[0] * x0 + Cw.w[1] * x1 + Cw.w[2] * x2 + Cw.w[3] * x3;
            double sd = Cw.d[0] * x0 + Cw.d[1] * x1 + Cw.d[2] * x2 + Cw.d[3] * x3;
            va += B.w[b] * s;
            vb += B.d[b] * s;
            vc += B.w[b] * sd;
        }
        f += A.w[a] * va;
        g0 += A.d[a] * va;
        g1 += A.w[a] * vb;
        g2 += A.w[a] * vc;
    }
}

struct FGH {
    double f, g0, g1, g2, h00, h11, h22, h01, h02, h12;
};

template <typename C>
FGH value_grad_hess(const Vol<const C> &coef, double u0, double u1, double u2) {
    double f0 = std::floor(u0), f1 = std::floor(u1), f2 = std::floor(u2);
    int64_t i0 = static_cast<int64_t>(f0) - 1, i1 = static_cast<int64_t>(f1) - 1, i2 = static_cast<int64_t>(f2) - 1;
    W A = weights(u0 - f0), B = weights(u1 - f1), Cw = weights(u2 - f2);
    FGH r{0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
    int64_t n0 = coef.n0, n1 = coef.n1, n2 = coef.n2;
    bool inner = i0 >= 0 && i1 >= 0 && i2 >= 0 && i0 + 3 < n0 && i1 + 3 < n1 && i2 + 3 < n2;
    int64_t k0 = inner ? i2 : clampi(i2, n2), k1 = inner ? i2 + 1 : clampi(i2 + 1, n2);
    int64_t k2 = inner ? i2 + 2 : clampi(i2 + 2, n2), k3 = inner ? i2 + 3 : clampi(i2 + 3, n2);
    for (int a = 0; a < 4; ++a) {
        int64_t ia = inner ? i0 + a : clampi(i0 + a, n0);
        double aww = 0.0, adw = 0.0, ahw = 0.0, awd = 0.0, add = 0.0, awh = 0.0;
        for (int b = 0; b < 4; ++b) {
            int64_t ib = inner ? i1 + b : clampi(i1 + b, n1);
            const C *row = coef.p + (ia * n1 + ib) * n2;
            double x0 = row[k0], x1 = row[k1], x2 = row[k2], x3 = row[k3];
            double cw = Cw.w[0] * x0 + Cw.w[1] * x1 + Cw.w[2] * x2 + Cw.w[3] * x3;
            double cd = Cw.d[0] * x0 + Cw.d[1] * x1 + Cw.d[2] * x2 + Cw.d[3] * x3;
            double ch = Cw.h[0] * x0 + Cw.h[1] * x1 + Cw.h[2] * x2 + Cw.h[3] * x3;
            aww += B.w[b] * cw;
            adw += B.d[b] * cw;
            ahw += B.h[b] * cw;
            awd += B.w[b] * cd;
            add += B.d[b] * cd;
            awh += B.w[b] * ch;
        }
        r.f += A.w[a] * aww;
        r.g0 += A.d[a] * aww;
        r.g1 += A.w[a] * adw;
        r.g2 += A.w[a] * awd;
        r.h00 += A.h[a] * aww;
        r.h11 += A.w[a] * ahw;
        r.h22 += A.w[a] * awh;
        r.h01 += A.d[a] * adw;
        r.h02 += A.d[a] * awd;
        r.h12 += A.w[a] * add;
    }
    return r;
}

// World-to-input-index map (Ainv row-major) and the coefficient array's offset.
struct Map {
    double A[9];
    double off[3];
};

Map make_map(const In<double> &Ainv, const In<double> &off) {
    Map m;
    const double *a = need(Ainv, 9, "Ainv"), *o = need(off, 3, "off");
    std::copy(a, a + 9, m.A);
    std::copy(o, o + 3, m.off);
    return m;
}

template <typename C>
void world_fg(const Vol<const C> &coef, const Map &M, double w0, double w1, double w2, double &f, double &g0,
              double &g1, double &g2) {
    const double *A = M.A;
    double u0 = A[0] * w0 + A[1] * w1 + A[2] * w2 - M.off[0];
    double u1 = A[3] * w0 + A[4] * w1 + A[5] * w2 - M.off[1];
    double u2 = A[6] * w0 + A[7] * w1 + A[8] * w2 - M.off[2];
    double a, b, c;
    value_grad(coef, u0, u1, u2, f, a, b, c);
    g0 = A[0] * a + A[3] * b + A[6] * c;
    g1 = A[1] * a + A[4] * b + A[7] * c;
    g2 = A[2] * a + A[5] * b + A[8] * c;
}

template <typename C>
FGH world_fgh(const Vol<const C> &coef, const Map &M, double w0, double w1, double w2) {
    const double *A = M.A;
    double u0 = A[0] * w0 + A[1] * w1 + A[2] * w2 - M.off[0];
    double u1 = A[3] * w0 + A[4] * w1 + A[5] * w2 - M.off[1];
    double u2 = A[6] * w0 + A[7] * w1 + A[8] * w2 - M.off[2];
    FGH r = value_grad_hess(coef, u0, u1, u2);
    double a = r.g0, b = r.g1, c = r.g2;
    double h00 = r.h00, h11 = r.h11, h22 = r.h22, h01 = r.h01, h02 = r.h02, h12 = r.h12;
    double a00 = A[0], a01 = A[1], a02 = A[2], a10 = A[3], a11 = A[4], a12 = A[5], a20 = A[6], a21 = A[7],
           a22 = A[8];
    FGH o;
    o.f = r.f;
    o.g0 = a00 * a + a10 * b + a20 * c;
    o.g1 = a01 * a + a11 * b + a21 * c;
    o.g2 = a02 * a + a12 * b + a22 * c;
    double t00 = h00 * a00 + h01 * a10 + h02 * a20;
    double t10 = h01 * a00 + h11 * a10 + h12 * a20;
    double t20 = h02 * a00 + h12 * a10 + h22 * a20;
    double t01 = h00 * a01 + h01 * a11 + h02 * a21;
    double t11 = h01 * a01 + h11 * a11 + h12 * a21;
    double t21 = h02 * a01 + h12 * a11 + h22 * a21;
    double t02 = h00 * a02 + h01 * a12 + h02 * a22;
    double t12 = h01 * a02 + h11 * a12 + h12 * a22;
    double t22 = h02 * a02 + h12 * a12 + h22 * a22;
    o.h00 = a00 * t00 + a10 * t10 + a20 * t20;
    o.h11 = a01 * t01 + a11 * t11 + a21 * t21;
    o.h22 = a02 * t02 + a12 * t12 + a22 * t22;
    o.h01 = a00 * t01 + a10 * t11 + a20 * t21;
    o.h02 = a00 * t02 + a10 * t12 + a20 * t22;
    o.h12 = a01 * t02 + a11 * t12 + a21 * t22;
    return o;
}

struct Proj {
    double p0, p1, p2, step, f_start;
};

template <typename C>
Proj project(const Vol<const C> &coef, const Map &M, double iso, double x0, double x1, double x2, double s0,
             double s1, double s2, int64_t maxit, double tol, double maxstep) {
    double p0 = s0, p1 = s1, p2 = s2, f_start = 0.0, dn = INF;
    for (int64_t it = 0; it < maxit; ++it) {
        double f, g0, g1, g2;
        world_fg(coef, M, p0, p1, p2, f, g0, g1, g2);
        if (it == 0) f_start = f;
        double gg = g0 * g0 + g1 * g1 + g2 * g2;
        if (!(gg > TINY)) return {p0, p1, p2, INF, f_start};
        double r = (f - iso) / gg;
        double v0 = x0 - p0, v1 = x1 - p1, v2 = x2 - p2;
        double vg = (v0 * g0 + v1 * g1 + v2 * g2) / gg;
        double d0 = -r * g0 + v0 - vg * g0;
        double d1 = -r * g1 + v1 - vg * g1;
        double d2 = -r * g2 + v2 - vg * g2;
        dn = std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        if (dn > maxstep) {
            double k = maxstep / dn;
            d0 *= k;
            d1 *= k;
            d2 *= k;
        }
        p0 += d0;
        p1 += d1;
        p2 += d2;
        if (dn < tol) break;
    }
    return {p0, p1, p2, dn, f_start};
}

template <typename C>
Proj project_newton(const Vol<const C> &coef, const Map &M, double iso, double x0, double x1, double x2, double s0,
                    double s1, double s2, int64_t maxit, double tol, double maxstep) {
    double p0 = s0, p1 = s1, p2 = s2;
    FGH q = world_fgh(coef, M, p0, p1, p2);
    double gg = q.g0 * q.g0 + q.g1 * q.g1 + q.g2 * q.g2;
    if (!(gg > TINY)) return {p0, p1, p2, INF, 0.0};
    double lam = ((x0 - p0) * q.g0 + (x1 - p1) * q.g1 + (x2 - p2) * q.g2) / gg;
    double dn = INF;
    for (int64_t it = 0; it < maxit; ++it) {
        double g0 = q.g0, g1 = q.g1, g2 = q.g2;
        double r0 = p0 - x0 + lam * g0, r1 = p1 - x1 + lam * g1, r2 = p2 - x2 + lam * g2;
        double rf = q.f - iso;
        double m00 = 1.0 + lam * q.h00, m11 = 1.0 + lam * q.h11, m22 = 1.0 + lam * q.h22;
        double m01 = lam * q.h01, m02 = lam * q.h02, m12 = lam * q.h12;
        double c00 = m11 * m22 - m12 * m12;
        double c01 = m02 * m12 - m01 * m22;
        double c02 = m01 * m12 - m02 * m11;
        double c11 = m00 * m22 - m02 * m02;
        double c12 = m01 * m02 - m00 * m12;
        double c22 = m00 * m11 - m01 * m01;
        double det = m00 * c00 + m01 * c01 + m02 * c02;
        if (!(std::fabs(det) > 1e-12)) return {p0, p1, p2, INF, 0.0};
        double a0 = (c00 * r0 + c01 * r1 + c02 * r2) / det;
        double a1 = (c01 * r0 + c11 * r1 + c12 * r2) / det;
        double a2 = (c02 * r0 + c12 * r1 + c22 * r2) / det;
        double b0 = (c00 * g0 + c01 * g1 + c02 * g2) / det;
        double b1 = (c01 * g0 + c11 * g1 + c12 * g2) / det;
        double b2 = (c02 * g0 + c12 * g1 + c22 * g2) / det;
        double gb = g0 * b0 + g1 * b1 + g2 * b2;
        if (!(std::fabs(gb) > TINY)) return {p0, p1, p2, INF, 0.0};
        double dl = (rf - (g0 * a0 + g1 * a1 + g2 * a2)) / gb;
        double d0 = -(a0 + b0 * dl), d1 = -(a1 + b1 * dl), d2 = -(a2 + b2 * dl);
        dn = std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        if (dn > maxstep) {
            double k = maxstep / dn;
            d0 *= k;
            d1 *= k;
            d2 *= k;
            dl *= k;
        }
        p0 += d0;
        p1 += d1;
        p2 += d2;
        lam += dl;
        if (dn < tol) break;
        q = world_fgh(coef, M, p0, p1, p2);
    }
    return {p0, p1, p2, dn, 0.0};
}

// First-order shift of the iso-surface caused by a Gaussian pre-filter of covariance S.
double shift_from_fgh(const double *S, const FGH &q) {
    double g0 = q.g0, g1 = q.g1, g2 = q.g2;
    double gg = g0 * g0 + g1 * g1 + g2 * g2;
    if (!(gg > 1e-30)) return 0.0;
    double gn = std::sqrt(gg);
    double n0 = g0 / gn, n1 = g1 / gn, n2 = g2 / gn;
    double s0 = S[0] * n0 + S[1] * n1 + S[2] * n2;
    double s1 = S[3] * n0 + S[4] * n1 + S[5] * n2;
    double s2 = S[6] * n0 + S[7] * n1 + S[8] * n2;
    double nsn = n0 * s0 + n1 * s1 + n2 * s2;
    double m00 = S[0] - 2.0 * n0 * s0 + n0 * n0 * nsn;
    double m11 = S[4] - 2.0 * n1 * s1 + n1 * n1 * nsn;
    double m22 = S[8] - 2.0 * n2 * s2 + n2 * n2 * nsn;
    double m01 = 0.5 * (S[1] + S[3]) - n0 * s1 - s0 * n1 + n0 * n1 * nsn;
    double m02 = 0.5 * (S[2] + S[6]) - n0 * s2 - s0 * n2 + n0 * n2 * nsn;
    double m12 = 0.5 * (S[5] + S[7]) - n1 * s2 - s1 * n2 + n1 * n2 * nsn;
    double tr = m00 * q.h00 + m11 * q.h11 + m22 * q.h22 + 2.0 * (m01 * q.h01 + m02 * q.h02 + m12 * q.h12);
    return 0.5 * tr / gn;
}

// Output index -> world (relative to input voxel 0).
struct OutMap {
    double L[9], t[3];
    int64_t lo[3];
    inline void world(int64_t i, int64_t j, int64_t k, double &w0, double &w1, double &w2) const {
        double a = static_cast<double>(lo[0] + i), b = static_cast<double>(lo[1] + j),
               c = static_cast<double>(lo[2] + k);
        w0 = L[0] * a + L[1] * b + L[2] * c + t[0];
        w1 = L[3] * a + L[4] * b + L[5] * c + t[1];
        w2 = L[6] * a + L[7] * b + L[8] * c + t[2];
    }
};

OutMap make_out(const In<double> &Lout, const In<double> &tout, const In<int64_t> &out_lo) {
    OutMap o;
    const double *L = need(Lout, 9, "Lout"), *t = need(tout, 3, "tout");
    const int64_t *lo = need(out_lo, 3, "out_lo");
    std::copy(L, L + 9, o.L);
    std::copy(t, t + 3, o.t);
    std::copy(lo, lo + 3, o.lo);
    return o;
}

template <typename T>
double trilinear_clamped(const Vol<const T> &a, double u0, double u1, double u2) {
    int64_t n0 = a.n0, n1 = a.n1, n2 = a.n2;
    if (u0 < 0.0) u0 = 0.0;
    if (u1 < 0.0) u1 = 0.0;
    if (u2 < 0.0) u2 = 0.0;
    if (u0 > static_cast<double>(n0 - 1)) u0 = static_cast<double>(n0) - 1.0;
    if (u1 > static_cast<double>(n1 - 1)) u1 = static_cast<double>(n1) - 1.0;
    if (u2 > static_cast<double>(n2 - 1)) u2 = static_cast<double>(n2) - 1.0;
    double f0 = std::floor(u0), f1 = std::floor(u1), f2 = std::floor(u2);
    int64_t i0 = static_cast<int64_t>(f0), i1 = static_cast<int64_t>(f1), i2 = static_cast<int64_t>(f2);
    double t0 = u0 - f0, t1 = u1 - f1, t2 = u2 - f2;
    double acc = 0.0;
    for (int a_ = 0; a_ < 2; ++a_) {
        double wa = a_ == 1 ? t0 : 1.0 - t0;
        if (wa == 0.0) continue;
        int64_t ia = std::min(i0 + a_, n0 - 1);
        for (int b_ = 0; b_ < 2; ++b_) {
            double wb = b_ == 1 ? t1 : 1.0 - t1;
            if (wb == 0.0) continue;
            int64_t ib = std::min(i1 + b_, n1 - 1);
            for (int c_ = 0; c_ < 2; ++c_) {
                double wc = c_ == 1 ? t2 : 1.0 - t2;
                if (wc == 0.0) continue;
                acc += wa * wb * wc * static_cast<double>(a(ia, ib, std::min(i2 + c_, n2 - 1)));
            }
        }
    }
    return acc;
}

// ---------------------------------------------------------------------------------------
// bindings: scalar spline queries (tests and diagnostics)
// ---------------------------------------------------------------------------------------
template <typename C>
std::tuple<double, double, double, double> py_value_grad(In3<C> coef, double u0, double u1, double u2) {
    auto cv = Vol<const C>{coef.data(), (int64_t)coef.shape(0), (int64_t)coef.shape(1), (int64_t)coef.shape(2)};
    double f, g0, g1, g2;
    value_grad(cv, u0, u1, u2, f, g0, g1, g2);
    return {f, g0, g1, g2};
}

template <typename C>
nb::ndarray<nb::numpy, double> py_hessian(In3<C> coef, double u0, double u1, double u2) {
    auto cv = Vol<const C>{coef.data(), (int64_t)coef.shape(0), (int64_t)coef.shape(1), (int64_t)coef.shape(2)};
    FGH r = value_grad_hess(cv, u0, u1, u2);
    auto H = new_array<double>({3, 3});
    double *h = H.data();
    h[0] = r.h00, h[4] = r.h11, h[8] = r.h22;
    h[1] = h[3] = r.h01;
    h[2] = h[6] = r.h02;
    h[5] = h[7] = r.h12;
    return H;
}

template <typename C>
std::tuple<double, double, double, double, double> py_project(In3<C> coef, In<double> Ainv, In<double> off,
                                                              double iso, double x0, double x1, double x2, double s0,
                                                              double s1, double s2, int64_t maxit, double tol,
                                                              double maxstep) {
    auto cv = Vol<const C>{coef.data(), (int64_t)coef.shape(0), (int64_t)coef.shape(1), (int64_t)coef.shape(2)};
    Proj p = project(cv, make_map(Ainv, off), iso, x0, x1, x2, s0, s1, s2, maxit, tol, maxstep);
    return {p.p0, p.p1, p.p2, p.step, p.f_start};
}

template <typename C>
std::tuple<double, double, double, double> py_project_newton(In3<C> coef, In<double> Ainv, In<double> off, double iso,
                                                             double x0, double x1, double x2, double s0, double s1,
                                                             double s2, int64_t maxit, double tol, double maxstep) {
    auto cv = Vol<const C>{coef.data(), (int64_t)coef.shape(0), (int64_t)coef.shape(1), (int64_t)coef.shape(2)};
    Proj p = project_newton(cv, make_map(Ainv, off), iso, x0, x1, x2, s0, s1, s2, maxit, tol, maxstep);
    return {p.p0, p.p1, p.p2, p.step};
}

// ---------------------------------------------------------------------------------------
// the re-initialisation passes
// ---------------------------------------------------------------------------------------
template <typename T>
std::tuple<nb::ndarray<nb::numpy, bool>, nb::ndarray<nb::numpy, bool>> sign_and_valid(
    In3<T> dens_a, In<double> off_a, In<double> Ainv_a, In<double> Lout, In<double> tout, In<int64_t> out_lo,
    int64_t nx, int64_t ny, int64_t nz, In<double> valid_lo_a, In<double> valid_hi_a, double iso, bool on_nodes) {
    Map M = make_map(Ainv_a, off_a);
    OutMap O = make_out(Lout, tout, out_lo);
    const double *vlo = need(valid_lo_a, 3, "valid_lo"), *vhi = need(valid_hi_a, 3, "valid_hi");
    auto dens = Vol<const T>{dens_a.data(), (int64_t)dens_a.shape(0), (int64_t)dens_a.shape(1),
                             (int64_t)dens_a.shape(2)};
    auto inside_a = new_array<bool>({(size_t)nx, (size_t)ny, (size_t)nz});
    auto valid_a = new_array<bool>({(size_t)nx, (size_t)ny, (size_t)nz});
    bool *inside = inside_a.data(), *valid = valid_a.data();
    {
        nb::gil_scoped_release release;
        const double *A = M.A;
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < nx; ++i)
            for (int64_t j = 0; j < ny; ++j)
                for (int64_t k = 0; k < nz; ++k) {
                    double w0, w1, w2;
                    O.world(i, j, k, w0, w1, w2);
                    double u0 = A[0] * w0 + A[1] * w1 + A[2] * w2;
                    double u1 = A[3] * w0 + A[4] * w1 + A[5] * w2;
                    double u2 = A[6] * w0 + A[7] * w1 + A[8] * w2;
                    int64_t v = (i * ny + j) * nz + k;
                    valid[v] = vlo[0] <= u0 && u0 <= vhi[0] && vlo[1] <= u1 && u1 <= vhi[1] && vlo[2] <= u2 &&
                               u2 <= vhi[2];
                    if (on_nodes) {
                        int64_t a = std::min(std::max((int64_t)std::floor(u0 - M.off[0] + 0.5), (int64_t)0), dens.n0 - 1);
                        int64_t b = std::min(std::max((int64_t)std::floor(u1 - M.off[1] + 0.5), (int64_t)0), dens.n1 - 1);
                        int64_t c = std::min(std::max((int64_t)std::floor(u2 - M.off[2] + 0.5), (int64_t)0), dens.n2 - 1);
                        inside[v] = static_cast<double>(dens(a, b, c)) > iso;
                    } else {
                        inside[v] = trilinear_clamped(dens, u0 - M.off[0], u1 - M.off[1], u2 - M.off[2]) > iso;
                    }
                }
    }
    return {inside_a, valid_a};
}

nb::ndarray<nb::numpy, bool> near_mask(In3<bool> inside_a, In3<bool> valid_a) {
    if (inside_a.shape(0) != valid_a.shape(0) || inside_a.shape(1) != valid_a.shape(1) ||
        inside_a.shape(2) != valid_a.shape(2))
        throw std::invalid_argument("near_mask: inside and valid differ in shape");
    auto inside = vol(inside_a);
    auto valid = vol(valid_a);
    int64_t nx = inside.n0, ny = inside.n1, nz = inside.n2;
    auto near_a = new_array<bool>({(size_t)nx, (size_t)ny, (size_t)nz});
    bool *near = near_a.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < nx; ++i)
            for (int64_t j = 0; j < ny; ++j)
                for (int64_t k = 0; k < nz; ++k) {
                    int64_t v = (i * ny + j) * nz + k;
                    if (!valid(i, j, k)) {
                        near[v] = false;
                        continue;
                    }
                    bool s = inside(i, j, k), hit = false;
                    if (i > 0 && valid(i - 1, j, k) && inside(i - 1, j, k) != s)
                        hit = true;
                    else if (i < nx - 1 && valid(i + 1, j, k) && inside(i + 1, j, k) != s)
                        hit = true;
                    else if (j > 0 && valid(i, j - 1, k) && inside(i, j - 1, k) != s)
                        hit = true;
                    else if (j < ny - 1 && valid(i, j + 1, k) && inside(i, j + 1, k) != s)
                        hit = true;
                    else if (k > 0 && valid(i, j, k - 1) && inside(i, j, k - 1) != s)
                        hit = true;
                    else if (k < nz - 1 && valid(i, j, k + 1) && inside(i, j, k + 1) != s)
                        hit = true;
                    near[v] = hit;
                }
    }
    return near_a;
}

template <typename C>
void project_near(In3<C> coef_a, In<double> off, In<double> Ainv, In<double> Sigma_a, bool use_corr, In<double> Lout,
                  In<double> tout, In<int64_t> out_lo, int64_t ny, int64_t nz, In<int64_t> idx_a, double iso,
                  int64_t maxit, double tol, double maxstep, Out<float> cp_a, Out<float> dist_a, Out<float> corr_a,
                  Out<int8_t> st_a, Out<bool> ins_a) {
    Map M = make_map(Ainv, off);
    OutMap O = make_out(Lout, tout, out_lo);
    double S[9];
    const double *s9 = need(Sigma_a, 9, "Sigma");
    std::copy(s9, s9 + 9, S);
    auto coef = Vol<const C>{coef_a.data(), (int64_t)coef_a.shape(0), (int64_t)coef_a.shape(1),
                             (int64_t)coef_a.shape(2)};
    size_t n = dist_a.size();
    if (cp_a.size() != 3 * n || corr_a.size() != n || st_a.size() != n || ins_a.size() != n)
        throw std::invalid_argument("project_near: per-voxel arrays differ in size");
    const int64_t *idx = idx_a.data();
    int64_t m = (int64_t)idx_a.size();
    float *cp = cp_a.data(), *dist = dist_a.data(), *corr = corr_a.data();
    int8_t *st = st_a.data();
    bool *ins = ins_a.data();
    nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t q = 0; q < m; ++q) {
        int64_t v = idx[q];
        int64_t i = v / (ny * nz), j = (v / nz) % ny, k = v % nz;
        double x0, x1, x2;
        O.world(i, j, k, x0, x1, x2);
        Proj p = project(coef, M, iso, x0, x1, x2, x0, x1, x2, maxit, tol, maxstep);
        if (p.step < 10.0 * tol) {
            ins[v] = p.f_start > iso;
            cp[3 * v] = (float)p.p0;
            cp[3 * v + 1] = (float)p.p1;
            cp[3 * v + 2] = (float)p.p2;
            double e0 = x0 - p.p0, e1 = x1 - p.p1, e2 = x2 - p.p2;
            dist[v] = (float)std::sqrt(e0 * e0 + e1 * e1 + e2 * e2);
            if (use_corr) corr[v] = (float)shift_from_fgh(S, world_fgh(coef, M, p.p0, p.p1, p.p2));
            st[v] = 1;
        }
    }
}

// In-place sum over a window of 2 r + 1 voxels along axis (zero outside), each sum taken
// afresh in a fixed order so a voxel's result depends only on its window.
template <typename T>
void box_sum_lines(Out3<T> a_a, int64_t r, int64_t axis) {
    auto a = vol(a_a);
    int64_t nx = a.n0, ny = a.n1, nz = a.n2;
    nb::gil_scoped_release release;
    if (axis == 2) {
#pragma omp parallel
        {
            std::vector<T> buf(nz);
#pragma omp for schedule(static)
            for (int64_t i = 0; i < nx; ++i)
                for (int64_t j = 0; j < ny; ++j) {
                    for (int64_t k = 0; k < nz; ++k) buf[k] = a(i, j, k);
                    for (int64_t k = 0; k < nz; ++k) {
                        double acc = 0.0;
                        for (int64_t t = std::max(k - r, (int64_t)0); t < std::min(k + r + 1, nz); ++t)
                            acc += static_cast<double>(buf[t]);
                        a(i, j, k) = static_cast<T>(acc);
                    }
                }
        }
    } else {
        int64_t n = axis == 0 ? nx : ny, outer = axis == 0 ? ny : nx;
#pragma omp parallel
        {
            std::vector<double> acc(nz);
            std::vector<T> buf(n * nz);
#pragma omp for schedule(static)
            for (int64_t o = 0; o < outer; ++o) {
                for (int64_t t = 0; t < n; ++t)
                    for (int64_t k = 0; k < nz; ++k) buf[t * nz + k] = axis == 0 ? a(t, o, k) : a(o, t, k);
                for (int64_t t = 0; t < n; ++t) {
                    std::fill(acc.begin(), acc.end(), 0.0);
                    for (int64_t q = std::max(t - r, (int64_t)0); q < std::min(t + r + 1, n); ++q)
                        for (int64_t k = 0; k < nz; ++k) acc[k] += static_cast<double>(buf[q * nz + k]);
                    for (int64_t k = 0; k < nz; ++k) {
                        if (axis == 0)
                            a(t, o, k) = static_cast<T>(acc[k]);
                        else
                            a(o, t, k) = static_cast<T>(acc[k]);
                    }
                }
            }
        }
    }
}

void mark_ring(In<int64_t> front_a, In<int8_t> st_a, In<float> dist_a, In3<bool> valid_a, int64_t ring,
               double background, Out<bool> cand_a, int64_t ny, int64_t nz) {
    auto valid = vol(valid_a);
    int64_t nx = valid.n0;
    size_t n = st_a.size();
    if (dist_a.size() != n || cand_a.size() != n || valid_a.size() != n)
        throw std::invalid_argument("mark_ring: per-voxel arrays differ in size");
    const int64_t *front = front_a.data();
    const int8_t *st = st_a.data();
    const float *dist = dist_a.data();
    bool *cand = cand_a.data();
    int64_t m = (int64_t)front_a.size();
    nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
    for (int64_t q = 0; q < m; ++q) {
        int64_t v = front[q];
        if (st[v] != ring - 1 || !(static_cast<double>(dist[v]) < background)) continue;
        int64_t i = v / (ny * nz), j = (v / nz) % ny, k = v % nz;
        for (int64_t ii = std::max(i - 1, (int64_t)0); ii < std::min(i + 2, nx); ++ii)
            for (int64_t jj = std::max(j - 1, (int64_t)0); jj < std::min(j + 2, ny); ++jj)
                for (int64_t kk = std::max(k - 1, (int64_t)0); kk < std::min(k + 2, nz); ++kk) {
                    int64_t u = (ii * ny + jj) * nz + kk;
                    if (st[u] == 0 && valid(ii, jj, kk)) cand[u] = true;  // idempotent write
                }
    }
}

template <typename C>
void project_ring(In3<C> coef_a, In<double> off, In<double> Ainv, In<double> Lout, In<double> tout,
                  In<int64_t> out_lo, int64_t nx, int64_t ny, int64_t nz, In<int64_t> cidx_a, int64_t ring,
                  double iso, int64_t maxit, double tol, double maxstep, double background, Out<float> cp_a,
                  Out<float> dist_a, Out<float> corr_a, Out<int8_t> st_a) {
    Map M = make_map(Ainv, off);
    OutMap O = make_out(Lout, tout, out_lo);
    auto coef = Vol<const C>{coef_a.data(), (int64_t)coef_a.shape(0), (int64_t)coef_a.shape(1),
                             (int64_t)coef_a.shape(2)};
    size_t n = dist_a.size();
    if (cp_a.size() != 3 * n || corr_a.size() != n || st_a.size() != n)
        throw std::invalid_argument("project_ring: per-voxel arrays differ in size");
    const int64_t *cidx = cidx_a.data();
    int64_t m = (int64_t)cidx_a.size();
    float *cp = cp_a.data(), *dist = dist_a.data(), *corr = corr_a.data();
    int8_t *st = st_a.data();
    nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 64)
    for (int64_t q = 0; q < m; ++q) {
        int64_t v = cidx[q];
        int64_t i = v / (ny * nz), j = (v / nz) % ny, k = v % nz;
        double x0, x1, x2;
        O.world(i, j, k, x0, x1, x2);
        double best = INF;
        int64_t bu = -1;
        for (int64_t ii = std::max(i - 1, (int64_t)0); ii < std::min(i + 2, nx); ++ii)
            for (int64_t jj = std::max(j - 1, (int64_t)0); jj < std::min(j + 2, ny); ++jj)
                for (int64_t kk = std::max(k - 1, (int64_t)0); kk < std::min(k + 2, nz); ++kk) {
                    int64_t u = (ii * ny + jj) * nz + kk;
                    int64_t s = st[u];
                    if (s > 0 && s < ring) {
                        double e0 = x0 - (double)cp[3 * u], e1 = x1 - (double)cp[3 * u + 1],
                               e2 = x2 - (double)cp[3 * u + 2];
                        double d = e0 * e0 + e1 * e1 + e2 * e2;
                        if (d < best) {
                            best = d;
                            bu = u;
                        }
                    }
                }
        if (bu < 0) bu = (int64_t)n - 1;  // as numba's wrap-around of index -1 (never reached)
        double c0 = cp[3 * bu], c1 = cp[3 * bu + 1], c2 = cp[3 * bu + 2];
        best = std::sqrt(best);
        corr[v] = corr[bu];
        st[v] = (int8_t)ring;
        if (best > background + maxstep) {
            cp[3 * v] = (float)c0, cp[3 * v + 1] = (float)c1, cp[3 * v + 2] = (float)c2;
            dist[v] = (float)best;
            continue;
        }
        Proj p = project_newton(coef, M, iso, x0, x1, x2, c0, c1, c2, maxit, 100.0 * tol, maxstep);
        double e0 = x0 - p.p0, e1 = x1 - p.p1, e2 = x2 - p.p2;
        double dd = std::sqrt(e0 * e0 + e1 * e1 + e2 * e2);
        if (p.step < 100.0 * tol && dd <= best + tol) {
            cp[3 * v] = (float)p.p0, cp[3 * v + 1] = (float)p.p1, cp[3 * v + 2] = (float)p.p2;
            dist[v] = (float)dd;
        } else {
            cp[3 * v] = (float)c0, cp[3 * v + 1] = (float)c1, cp[3 * v + 2] = (float)c2;
            dist[v] = (float)best;
        }
    }
}

// values may be dist itself: each voxel reads only its own entry.
void final_values(In<int8_t> st_a, Out<float> dist_a, In<float> corr_a, In<bool> ins_a, double background,
                  Out<float> values_a, Out<bool> active_a) {
    size_t n = st_a.size();
    if (dist_a.size() != n || corr_a.size() != n || ins_a.size() != n || values_a.size() != n ||
        active_a.size() != n)
        throw std::invalid_argument("final_values: per-voxel arrays differ in size");
    const int8_t *st = st_a.data();
    const float *dist = dist_a.data(), *corr = corr_a.data();
    const bool *ins = ins_a.data();
    float *values = values_a.data();
    bool *active = active_a.data();
    nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
    for (int64_t v = 0; v < (int64_t)n; ++v) {
        active[v] = false;
        double sgn = ins[v] ? -1.0 : 1.0;
        if (st[v] > 0) {
            double phi = sgn * (double)dist[v] + (double)corr[v];
            if (std::fabs(phi) < background) {
                values[v] = (float)phi;
                active[v] = true;
                continue;
            }
        }
        values[v] = (float)(sgn * background);
    }
}

// ---------------------------------------------------------------------------------------
// separable filters (float32 arrays, float64 weights)
// ---------------------------------------------------------------------------------------
void check_same(const In3<float> &a, const Out3<float> &out, const char *what) {
    if (a.shape(0) != out.shape(0) || a.shape(1) != out.shape(1) || a.shape(2) != out.shape(2))
        throw std::invalid_argument(std::string(what) + ": input and output differ in shape");
    if (static_cast<const void *>(a.data()) == static_cast<const void *>(out.data()))
        throw std::invalid_argument(std::string(what) + ": output must not be the input");
}

// Correlation with an odd kernel along axis, edges clamped (scipy.ndimage mode="nearest").
void correlate_axis(In3<float> a_a, In<double> w_a, int64_t axis, Out3<float> out_a) {
    check_same(a_a, out_a, "correlate_axis");
    auto a = vol(a_a);
    auto out = vol(out_a);
    const double *w = w_a.data();
    int64_t nx = a.n0, ny = a.n1, nz = a.n2, r = ((int64_t)w_a.size() - 1) / 2;
    nb::gil_scoped_release release;
    if (axis == 0) {
#pragma omp parallel for schedule(static)
        for (int64_t j = 0; j < ny; ++j)
            for (int64_t i = 0; i < nx; ++i) {
                float *o = &out(i, j, 0);
                for (int64_t k = 0; k < nz; ++k) o[k] = 0.0f;
                for (int64_t t = -r; t <= r; ++t) {
                    int64_t ii = std::min(std::max(i + t, (int64_t)0), nx - 1);
                    double wt = w[t + r];
                    const float *s = &a(ii, j, 0);
                    for (int64_t k = 0; k < nz; ++k) o[k] = (float)((double)o[k] + wt * (double)s[k]);
                }
            }
    } else if (axis == 1) {
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < nx; ++i)
            for (int64_t j = 0; j < ny; ++j) {
                float *o = &out(i, j, 0);
                for (int64_t k = 0; k < nz; ++k) o[k] = 0.0f;
                for (int64_t t = -r; t <= r; ++t) {
                    int64_t jj = std::min(std::max(j + t, (int64_t)0), ny - 1);
                    double wt = w[t + r];
                    const float *s = &a(i, jj, 0);
                    for (int64_t k = 0; k < nz; ++k) o[k] = (float)((double)o[k] + wt * (double)s[k]);
                }
            }
    } else {
#pragma omp parallel
        {
            std::vector<double> buf(nz + 2 * r);
#pragma omp for schedule(static)
            for (int64_t i = 0; i < nx; ++i)
                for (int64_t j = 0; j < ny; ++j) {
                    for (int64_t k = 0; k < nz + 2 * r; ++k)
                        buf[k] = a(i, j, std::min(std::max(k - r, (int64_t)0), nz - 1));
                    for (int64_t k = 0; k < nz; ++k) {
                        double acc = 0.0;
                        for (int64_t t = 0; t < 2 * r + 1; ++t) acc += w[t] * buf[k + t];
                        out(i, j, k) = (float)acc;
                    }
                }
        }
    }
}

// In-place cubic B-spline prefilter along axis (mirror boundaries; causal start of horizon terms).
void spline_axis(Out3<float> c_a, int64_t axis, int64_t horizon) {
    auto c = vol(c_a);
    const double z = std::sqrt(3.0) - 2.0;
    int64_t nx = c.n0, ny = c.n1, nz = c.n2;
    nb::gil_scoped_release release;
    if (axis == 2) {
        int64_t n = nz;
        if (n == 1) return;
#pragma omp parallel for schedule(static)
        for (int64_t i = 0; i < nx; ++i)
            for (int64_t j = 0; j < ny; ++j) {
                float *l = &c(i, j, 0);
                double acc = 0.0, zk = 1.0;
                for (int64_t k = 0; k < std::min(horizon, n); ++k) {
                    acc += zk * (double)l[k];
                    zk *= z;
                }
                l[0] = (float)(6.0 * acc);
                for (int64_t k = 1; k < n; ++k) l[k] = (float)(6.0 * (double)l[k] + z * (double)l[k - 1]);
                l[n - 1] = (float)((z / (z * z - 1.0)) * ((double)l[n - 1] + z * (double)l[n - 2]));
                for (int64_t k = n - 2; k >= 0; --k) l[k] = (float)(z * ((double)l[k + 1] - (double)l[k]));
            }
    } else {
        int64_t outer = axis == 0 ? ny : nx, n = axis == 0 ? nx : ny;
        if (n <= 1) return;
        const double g = z / (z * z - 1.0);
#pragma omp parallel
        {
            std::vector<double> row(nz);
#pragma omp for schedule(static)
            for (int64_t o = 0; o < outer; ++o) {
                auto at = [&](int64_t t) -> float * { return axis == 0 ? &c(t, o, 0) : &c(o, t, 0); };
                double zk = 1.0;
                std::fill(row.begin(), row.end(), 0.0);
                for (int64_t t = 0; t < std::min(horizon, n); ++t) {
                    const float *s = at(t);
                    for (int64_t k = 0; k < nz; ++k) row[k] += zk * (double)s[k];
                    zk *= z;
                }
                float *l0 = at(0);
                for (int64_t k = 0; k < nz; ++k) l0[k] = (float)(6.0 * row[k]);
                for (int64_t t = 1; t < n; ++t) {
                    float *l = at(t);
                    const float *p = at(t - 1);
                    for (int64_t k = 0; k < nz; ++k) l[k] = (float)(6.0 * (double)l[k] + z * (double)p[k]);
                }
                {
                    float *l = at(n - 1);
                    const float *p = at(n - 2);
                    for (int64_t k = 0; k < nz; ++k) l[k] = (float)(g * ((double)l[k] + z * (double)p[k]));
                }
                for (int64_t t = n - 2; t >= 0; --t) {
                    float *l = at(t);
                    const float *nx_ = at(t + 1);
                    for (int64_t k = 0; k < nz; ++k) l[k] = (float)(z * ((double)nx_[k] - (double)l[k]));
                }
            }
        }
    }
}

// Whole-sample mirror of index j into [0, n) (-1 -> 1, n -> n - 2).
inline int64_t mirror(int64_t j, int64_t n) {
    if (n == 1) return 0;
    int64_t p = 2 * (n - 1);
    j = ((j % p) + p) % p;
    return j > n - 1 ? p - j : j;
}

// Correlation with a symmetric odd kernel along axis, mirror boundaries; each output sums
// its taps in a fixed order (centre, then pairs outward) in float64.
void fir_axis(In3<float> a_a, In<double> w_a, int64_t axis, Out3<float> out_a) {
    check_same(a_a, out_a, "fir_axis");
    auto a = vol(a_a);
    auto out = vol(out_a);
    const double *w = w_a.data();
    int64_t nx = a.n0, ny = a.n1, nz = a.n2, r = ((int64_t)w_a.size() - 1) / 2;
    nb::gil_scoped_release release;
    if (axis == 2) {
#pragma omp parallel
        {
            std::vector<double> buf(nz + 2 * r);
#pragma omp for schedule(static)
            for (int64_t i = 0; i < nx; ++i)
                for (int64_t j = 0; j < ny; ++j) {
                    for (int64_t k = 0; k < nz + 2 * r; ++k) buf[k] = a(i, j, mirror(k - r, nz));
                    for (int64_t k = 0; k < nz; ++k) {
                        double acc = w[r] * buf[k + r];
                        for (int64_t q = 1; q <= r; ++q) acc += w[r + q] * (buf[k + r - q] + buf[k + r + q]);
                        out(i, j, k) = (float)acc;
                    }
                }
        }
    } else {
        // axis 1: lines (i, ., k) for each i; axis 0: lines (., o, k) for each o.
        int64_t outer = axis == 1 ? nx : ny, n = axis == 1 ? ny : nx;
#pragma omp parallel
        {
            std::vector<double> acc(nz);
#pragma omp for schedule(static)
            for (int64_t o = 0; o < outer; ++o) {
                auto at = [&](int64_t t) -> const float * { return axis == 1 ? &a(o, t, 0) : &a(t, o, 0); };
                for (int64_t t = 0; t < n; ++t) {
                    double w0 = w[r];
                    const float *s = at(t);
                    for (int64_t k = 0; k < nz; ++k) acc[k] = w0 * (double)s[k];
                    for (int64_t q = 1; q <= r; ++q) {
                        const float *lo = at(mirror(t - q, n)), *hi = at(mirror(t + q, n));
                        double wt = w[r + q];
                        for (int64_t k = 0; k < nz; ++k) acc[k] += wt * ((double)lo[k] + (double)hi[k]);
                    }
                    float *d = axis == 1 ? &out(o, t, 0) : &out(t, o, 0);
                    for (int64_t k = 0; k < nz; ++k) d[k] = (float)acc[k];
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// thresholds
// ---------------------------------------------------------------------------------------
double otsu_threshold_hist(In<double> counts_a, In<double> centers_a) {
    size_t nbin = counts_a.size();
    if (centers_a.size() != nbin || nbin == 0)
        throw std::invalid_argument("otsu_threshold_hist: counts and centers must be non-empty and of one length");
    const double *counts = counts_a.data(), *centers = centers_a.data();
    double total = 0.0, sum_all = 0.0;
    for (size_t b = 0; b < nbin; ++b) total += counts[b];
    for (size_t b = 0; b < nbin; ++b) sum_all += counts[b] * centers[b];
    double w0 = 0.0, s0 = 0.0, best = -1.0;
    size_t arg = 0;
    for (size_t b = 0; b + 1 < nbin; ++b) {
        w0 += counts[b];
        s0 += counts[b] * centers[b];
        double w1 = total - w0;
        if (w0 <= 0.0 || w1 <= 0.0) continue;
        double m0 = s0 / w0, m1 = (sum_all - s0) / w1;
        double var = w0 * w1 * ((m0 - m1) * (m0 - m1));
        if (var > best) {
            best = var;
            arg = b;
        }
    }
    return centers[arg];
}

// Which 8^3 blocks of data hold a value above iso and which one at or below it (any strides).
template <typename T>
std::tuple<nb::ndarray<nb::numpy, bool>, nb::ndarray<nb::numpy, bool>> block_sign_flags(
    nb::ndarray<const T, nb::ndim<3>, nb::device::cpu> data, double iso) {
    int64_t nx = data.shape(0), ny = data.shape(1), nz = data.shape(2);
    int64_t sx = data.stride(0), sy = data.stride(1), sz = data.stride(2);
    const T *p = data.data();
    int64_t bx = (nx + 7) / 8, by = (ny + 7) / 8, bz = (nz + 7) / 8;
    auto above_a = new_array<bool>({(size_t)bx, (size_t)by, (size_t)bz});
    auto below_a = new_array<bool>({(size_t)bx, (size_t)by, (size_t)bz});
    bool *above = above_a.data(), *below = below_a.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic)
        for (int64_t q = 0; q < bx * bz; ++q) {
            // One (i-block, k-block) column per task, i innermost: the readers' arrays are
            // Fortran-ordered, so this walks memory in order.
            int64_t ib = q / bz, kb = q % bz;
            for (int64_t jb = 0; jb < by; ++jb) {
                bool a = false, b = false;
                for (int64_t k = kb * 8; k < std::min(kb * 8 + 8, nz); ++k) {
                    for (int64_t j = jb * 8; j < std::min(jb * 8 + 8, ny); ++j)
                        for (int64_t i = ib * 8; i < std::min(ib * 8 + 8, nx); ++i) {
                            if (static_cast<double>(p[i * sx + j * sy + k * sz]) > iso)
                                a = true;
                            else
                                b = true;
                        }
                    if (a && b) break;
                }
                int64_t o = (ib * by + jb) * bz + kb;
                above[o] = a;
                below[o] = b;
            }
        }
    }
    return {above_a, below_a};
}

template <typename C>
void bind_coef(nb::module_ &m) {
    using namespace nb::literals;
    m.def("bspline_value_grad", &py_value_grad<C>, "coef"_a.noconvert(), "u0"_a, "u1"_a, "u2"_a);
    m.def("bspline_hessian", &py_hessian<C>, "coef"_a.noconvert(), "u0"_a, "u1"_a, "u2"_a);
    m.def("project_point", &py_project<C>, "coef"_a.noconvert(), "Ainv"_a, "off"_a, "iso"_a, "x0"_a, "x1"_a, "x2"_a,
          "s0"_a, "s1"_a, "s2"_a, "maxit"_a, "tol"_a, "maxstep"_a);
    m.def("project_point_newton", &py_project_newton<C>, "coef"_a.noconvert(), "Ainv"_a, "off"_a, "iso"_a, "x0"_a,
          "x1"_a, "x2"_a, "s0"_a, "s1"_a, "s2"_a, "maxit"_a, "tol"_a, "maxstep"_a);
    m.def("sign_and_valid", &sign_and_valid<C>, "dens"_a.noconvert(), "off"_a, "Ainv"_a, "Lout"_a, "tout"_a,
          "out_lo"_a, "nx"_a, "ny"_a, "nz"_a, "valid_lo"_a, "valid_hi"_a, "iso"_a, "on_nodes"_a);
    m.def("project_near", &project_near<C>, "coef"_a.noconvert(), "off"_a, "Ainv"_a, "Sigma"_a, "use_corr"_a,
          "Lout"_a, "tout"_a, "out_lo"_a, "ny"_a, "nz"_a, "idx"_a, "iso"_a, "maxit"_a, "tol"_a, "maxstep"_a,
          "cp"_a.noconvert(), "dist"_a.noconvert(), "corr"_a.noconvert(), "st"_a.noconvert(), "ins"_a.noconvert());
    m.def("project_ring", &project_ring<C>, "coef"_a.noconvert(), "off"_a, "Ainv"_a, "Lout"_a, "tout"_a, "out_lo"_a,
          "nx"_a, "ny"_a, "nz"_a, "cidx"_a, "ring"_a, "iso"_a, "maxit"_a, "tol"_a, "maxstep"_a, "background"_a,
          "cp"_a.noconvert(), "dist"_a.noconvert(), "corr"_a.noconvert(), "st"_a.noconvert());
}

template <typename T>
void bind_flags(nb::module_ &m) {
    using namespace nb::literals;
    m.def("block_sign_flags", &block_sign_flags<T>, "data"_a.noconvert(), "iso"_a);
}

}  // namespace

void bind(nb::module_ &m) {
    using namespace nb::literals;
    bind_coef<float>(m);
    bind_coef<double>(m);
    m.def("near_mask", &near_mask, "inside"_a.noconvert(), "valid"_a.noconvert());
    m.def("box_sum_lines", &box_sum_lines<float>, "a"_a.noconvert(), "r"_a, "axis"_a);
    m.def("box_sum_lines", &box_sum_lines<uint8_t>, "a"_a.noconvert(), "r"_a, "axis"_a);
    m.def("box_sum_lines", &box_sum_lines<uint16_t>, "a"_a.noconvert(), "r"_a, "axis"_a);
    m.def("mark_ring", &mark_ring, "front"_a, "st"_a.noconvert(), "dist"_a.noconvert(), "valid"_a.noconvert(),
          "ring"_a, "background"_a, "cand"_a.noconvert(), "ny"_a, "nz"_a);
    m.def("final_values", &final_values, "st"_a.noconvert(), "dist"_a.noconvert(), "corr"_a.noconvert(),
          "ins"_a.noconvert(), "background"_a, "values"_a.noconvert(), "active"_a.noconvert());
    m.def("correlate_axis", &correlate_axis, "a"_a.noconvert(), "w"_a, "axis"_a, "out"_a.noconvert());
    m.def("spline_axis", &spline_axis, "c"_a.noconvert(), "axis"_a, "horizon"_a);
    m.def("fir_axis", &fir_axis, "a"_a.noconvert(), "w"_a, "axis"_a, "out"_a.noconvert());
    m.def("otsu_threshold_hist", &otsu_threshold_hist, "counts"_a, "centers"_a);
    bind_flags<bool>(m);
    bind_flags<int8_t>(m);
    bind_flags<uint8_t>(m);
    bind_flags<int16_t>(m);
    bind_flags<uint16_t>(m);
    bind_flags<int32_t>(m);
    bind_flags<uint32_t>(m);
    bind_flags<int64_t>(m);
    bind_flags<uint64_t>(m);
    bind_flags<float>(m);
    bind_flags<double>(m);
}

}  // namespace distmap::scan
