// Chordal deviation of cone and torus triangles (converters/_cad_mesh), and points and
// derivatives of B-spline surfaces for the free-form faces' deviation and curvature; see
// converters/_kernels/cad_deviation.py.
#include <algorithm>

#include "common.h"
#include "geometry.h"

namespace distmap::mesh {

static nb::ndarray<nb::numpy, double> lattice_deviation(In<double> z, In<double> off, In<bool> is_cone, In<double> p,
                                                        In<double> q, In<double> weights) {
    need(z, "z", {-1, 3});
    int64_t n = z.shape(0);
    need(off, "off", {n, 3, 3});
    need(is_cone, "is_cone", {n});
    need(p, "p", {n});
    need(q, "q", {n});
    need(weights, "weights", {-1, 3});
    int64_t l = weights.shape(0);
    auto out = new_array<double>({size_t(n)});
    const double *Z = z.data(), *O = off.data(), *P = p.data(), *Q = q.data(), *W = weights.data();
    const bool *C = is_cone.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n * l > 4096) schedule(dynamic, 16)
        for (int64_t i = 0; i < n; ++i) {
            bool cone = C[i];
            double ca = std::cos(P[i]), sa = std::sin(P[i]);
            const double *zi = Z + 3 * i, *oi = O + 9 * i;
            double best = 0.0;
            for (int64_t s = 0; s < l; ++s) {
                double w0 = W[3 * s], w1 = W[3 * s + 1], w2 = W[3 * s + 2];
                double zz = zi[0] * w0 + zi[1] * w1 + zi[2] * w2;
                double rx = oi[0] * w0 + oi[3] * w1 + oi[6] * w2;
                double ry = oi[1] * w0 + oi[4] * w1 + oi[7] * w2;
                double rz = oi[2] * w0 + oi[5] * w1 + oi[8] * w2;
                double rho = std::sqrt(rx * rx + ry * ry + rz * rz);
                double d;
                if (cone)
                    d = pmin(std::abs((rho - Q[i]) * ca - zz * sa), std::abs((rho + Q[i]) * ca + zz * sa));
                else {
                    double a = rho - P[i], b = rho + P[i];  // numba's x ** 2 is x * x
                    d = pmin(std::abs(std::sqrt(a * a + zz * zz) - Q[i]), std::abs(std::sqrt(b * b + zz * zz) - Q[i]));
                }
                if (d > best) best = d;
            }
            o[i] = best;
        }
    }
    return out;
}


// OCCT's largest B-spline degree (Geom_BSplineSurface::MaxDegree).
constexpr int MAX_DEGREE = 25;

// Span of t (Piegl & Tiller, The NURBS Book, 2nd ed., 1997, A2.1): the largest i with
// U[i] <= t, clamped to the valid spans p .. n - 1 (beyond the ends: the end spans,
// whose polynomials extrapolate as OCCT's evaluation of a non-periodic surface does).
static inline int64_t find_span(const double *U, int64_t len, int p, int64_t n, double t) {
    int64_t i = int64_t(std::upper_bound(U, U + len, t) - U) - 1;
    return std::min(std::max(i, int64_t(p)), n - 1);
}

// Non-zero basis functions of span i and their derivatives up to `order` at t (A2.3):
// ders[k][j] is the k-th derivative of N_{i - p + j}.
static void basis_derivatives(const double *U, int p, int64_t i, double t, int order, double ders[3][MAX_DEGREE + 1]) {
    double ndu[MAX_DEGREE + 1][MAX_DEGREE + 1], left[MAX_DEGREE + 1], right[MAX_DEGREE + 1];
    ndu[0][0] = 1.0;
    for (int j = 1; j <= p; ++j) {
        left[j] = t - U[i + 1 - j];
        right[j] = U[i + j] - t;
        double saved = 0.0;
        for (int r = 0; r < j; ++r) {
            ndu[j][r] = right[r + 1] + left[j - r];  // knot differences (lower triangle)
            double temp = ndu[r][j - 1] / ndu[j][r];
            ndu[r][j] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        ndu[j][j] = saved;
    }
    for (int k = 0; k <= order; ++k)
        for (int j = 0; j <= p; ++j) ders[k][j] = k == 0 ? ndu[j][p] : 0.0;
    int top = std::min(order, p);
    double a[2][MAX_DEGREE + 1];
    for (int r = 0; r <= p; ++r) {
        int s1 = 0, s2 = 1;
        a[0][0] = 1.0;
        for (int k = 1; k <= top; ++k) {
            double d = 0.0;
            int rk = r - k, pk = p - k;
            if (r >= k) {
                a[s2][0] = a[s1][0] / ndu[pk + 1][rk];
                d = a[s2][0] * ndu[rk][pk];
            }
            int j1 = rk >= -1 ? 1 : -rk;
            int j2 = r - 1 <= pk ? k - 1 : p - r;
            for (int j = j1; j <= j2; ++j) {
                a[s2][j] = (a[s1][j] - a[s1][j - 1]) / ndu[pk + 1][rk + j];
                d += a[s2][j] * ndu[rk + j][pk];
            }
            if (r <= pk) {
                a[s2][k] = -a[s1][k - 1] / ndu[pk + 1][r];
                d += a[s2][k] * ndu[r][pk];
            }
            ders[k][r] = d;
            std::swap(s1, s2);
        }
    }
    double factor = p;
    for (int k = 1; k <= top; ++k) {
        for (int j = 0; j <= p; ++j) ders[k][j] *= factor;
        factor *= p - k;
    }
}

// Derivative rows of bspline_derivatives: (k, l) = d^(k+l) / du^k dv^l.
static const int ROW_K[6] = {0, 1, 0, 2, 1, 0}, ROW_L[6] = {0, 0, 1, 0, 1, 2};

static nb::ndarray<nb::numpy, double> bspline_derivatives(In<double> poles, In<double> weights, In<double> u_knots,
                                                          In<double> v_knots, int p, int q, In<double> u, In<double> v,
                                                          int order) {
    need(poles, "poles", {-1, -1, 3});
    int64_t nu = poles.shape(0), nv = poles.shape(1);
    bool rational = weights.size() > 0;
    if (rational) need(weights, "weights", {nu, nv});
    if (p < 1 || p > MAX_DEGREE || q < 1 || q > MAX_DEGREE)
        throw std::invalid_argument("degrees: each must lie in 1.." + std::to_string(MAX_DEGREE));
    if (nu <= p || nv <= q) throw std::invalid_argument("poles: fewer than degree + 1 in a direction");
    need(u_knots, "u_knots", {nu + p + 1});
    need(v_knots, "v_knots", {nv + q + 1});
    need(u, "u", {-1});
    int64_t m = u.shape(0);
    need(v, "v", {m});
    if (order < 0 || order > 2) throw std::invalid_argument("order: 0, 1 or 2");
    int rows = order == 0 ? 1 : (order == 1 ? 3 : 6);
    auto out = new_array<double>({size_t(m), size_t(rows), 3});
    const double *P = poles.data(), *W = rational ? weights.data() : nullptr, *UK = u_knots.data(),
                 *VK = v_knots.data(), *Uv = u.data(), *Vv = v.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 4096) schedule(static)
        for (int64_t i = 0; i < m; ++i) {
            double t = Uv[i], s = Vv[i];
            int64_t su = find_span(UK, nu + p + 1, p, nu, t), sv = find_span(VK, nv + q + 1, q, nv, s);
            double bu[3][MAX_DEGREE + 1], bv[3][MAX_DEGREE + 1];
            basis_derivatives(UK, p, su, t, order, bu);
            basis_derivatives(VK, q, sv, s, order, bv);
            // Homogeneous derivatives (x w, y w, z w, w) of every row (Piegl & Tiller A3.6).
            double h[6][4] = {};
            for (int a = 0; a <= p; ++a)
                for (int b = 0; b <= q; ++b) {
                    int64_t c = (su - p + a) * nv + (sv - q + b);
                    double w = rational ? W[c] : 1.0;
                    double x = P[3 * c] * w, y = P[3 * c + 1] * w, z = P[3 * c + 2] * w;
                    for (int r = 0; r < rows; ++r) {
                        double f = bu[ROW_K[r]][a] * bv[ROW_L[r]][b];
                        h[r][0] += f * x;
                        h[r][1] += f * y;
                        h[r][2] += f * z;
                        h[r][3] += f * w;
                    }
                }
            double *oi = o + 3 * rows * i;
            if (!rational) {
                for (int r = 0; r < rows; ++r)
                    for (int c = 0; c < 3; ++c) oi[3 * r + c] = h[r][c];
                continue;
            }
            // The rational surface's derivatives from the homogeneous ones (A4.4, eq. 4.20).
            double w0 = h[0][3];
            for (int c = 0; c < 3; ++c) {
                double S = h[0][c] / w0;
                oi[c] = S;
                if (rows == 1) continue;
                double Su = (h[1][c] - h[1][3] * S) / w0, Sv = (h[2][c] - h[2][3] * S) / w0;
                oi[3 + c] = Su;
                oi[6 + c] = Sv;
                if (rows == 3) continue;
                oi[9 + c] = (h[3][c] - 2.0 * h[1][3] * Su - h[3][3] * S) / w0;
                oi[12 + c] = (h[4][c] - h[1][3] * Sv - h[2][3] * Su - h[4][3] * S) / w0;
                oi[15 + c] = (h[5][c] - 2.0 * h[2][3] * Sv - h[5][3] * S) / w0;
            }
        }
    }
    return out;
}

void register_cad_deviation(nb::module_ &m) {
    m.def("lattice_deviation", &lattice_deviation, nb::arg("z"), nb::arg("off"), nb::arg("is_cone"), nb::arg("p"),
          nb::arg("q"), nb::arg("weights"));
    m.def("bspline_derivatives", &bspline_derivatives, nb::arg("poles"), nb::arg("weights"), nb::arg("u_knots"),
          nb::arg("v_knots"), nb::arg("p"), nb::arg("q"), nb::arg("u"), nb::arg("v"), nb::arg("order"));
}

}  // namespace distmap::mesh
