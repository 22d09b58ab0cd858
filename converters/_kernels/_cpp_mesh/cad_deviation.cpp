// Chordal deviation of cone and torus triangles (converters/_cad_mesh), and points of
// B-spline surfaces for the free-form faces' deviation; see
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

// The non-zero basis functions N_{i - p} .. N_i of span i at t (A2.2), into n[0 .. p].
static void basis_functions(const double *U, int p, int64_t i, double t, double *n) {
    double left[MAX_DEGREE + 1], right[MAX_DEGREE + 1];
    n[0] = 1.0;
    for (int j = 1; j <= p; ++j) {
        left[j] = t - U[i + 1 - j];
        right[j] = U[i + j] - t;
        double saved = 0.0;
        for (int r = 0; r < j; ++r) {
            double temp = n[r] / (right[r + 1] + left[j - r]);
            n[r] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        n[j] = saved;
    }
}

static nb::ndarray<nb::numpy, double> bspline_points(In<double> poles, In<double> weights, In<double> u_knots,
                                                     In<double> v_knots, int p, int q, In<double> u, In<double> v) {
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
    auto out = new_array<double>({size_t(m), 3});
    const double *P = poles.data(), *W = rational ? weights.data() : nullptr, *UK = u_knots.data(),
                 *VK = v_knots.data(), *Uv = u.data(), *Vv = v.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 4096) schedule(static)
        for (int64_t i = 0; i < m; ++i) {
            int64_t su = find_span(UK, nu + p + 1, p, nu, Uv[i]), sv = find_span(VK, nv + q + 1, q, nv, Vv[i]);
            double bu[MAX_DEGREE + 1], bv[MAX_DEGREE + 1];
            basis_functions(UK, p, su, Uv[i], bu);
            basis_functions(VK, q, sv, Vv[i], bv);
            // The homogeneous point (x w, y w, z w, w), then the rational one (A4.3).
            double h[4] = {0.0, 0.0, 0.0, 0.0};
            for (int a = 0; a <= p; ++a)
                for (int b = 0; b <= q; ++b) {
                    int64_t c = (su - p + a) * nv + (sv - q + b);
                    double w = rational ? W[c] : 1.0, f = bu[a] * bv[b];
                    h[0] += f * (P[3 * c] * w);
                    h[1] += f * (P[3 * c + 1] * w);
                    h[2] += f * (P[3 * c + 2] * w);
                    h[3] += f * w;
                }
            for (int c = 0; c < 3; ++c) o[3 * i + c] = rational ? h[c] / h[3] : h[c];
        }
    }
    return out;
}

void register_cad_deviation(nb::module_ &m) {
    m.def("lattice_deviation", &lattice_deviation, nb::arg("z"), nb::arg("off"), nb::arg("is_cone"), nb::arg("p"),
          nb::arg("q"), nb::arg("weights"));
    m.def("bspline_points", &bspline_points, nb::arg("poles"), nb::arg("weights"), nb::arg("u_knots"),
          nb::arg("v_knots"), nb::arg("p"), nb::arg("q"), nb::arg("u"), nb::arg("v"));
}

}  // namespace distmap::mesh
