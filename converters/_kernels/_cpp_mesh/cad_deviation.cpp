// Chordal deviation of cone and torus triangles (converters/_cad_mesh); see
// converters/_kernels/cad_deviation.py.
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

void register_cad_deviation(nb::module_ &m) {
    m.def("lattice_deviation", &lattice_deviation, nb::arg("z"), nb::arg("off"), nb::arg("is_cone"), nb::arg("p"),
          nb::arg("q"), nb::arg("weights"));
}

}  // namespace distmap::mesh
