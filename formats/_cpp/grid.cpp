// Grid queries behind distmap.formats.grid.Grid (port of formats/_grid_kernels.py).
//
// A grid is its sorted packed leaf keys, its (N, 512) leaf values in OpenVDB's leaf order and
// three tile tables (grid_search.h). Every value is returned as float64, as the numba kernels
// did (a float32 leaf value widens exactly).
#include <cmath>

#include "formats.h"
#include "grid_search.h"

namespace distmap {
namespace {

template <typename T>
GridView<T> view(const In<int64_t> &keys, const In<T> &values, const In<int64_t> &t1k,
                 const In<double> &t1v, const In<int64_t> &t2k, const In<double> &t2v,
                 const In<int64_t> &t3k, const In<double> &t3v, double background) {
    if (values.ndim() != 2 || values.shape(1) != 512 || values.shape(0) != keys.shape(0))
        throw nb::value_error("values must be (N, 512) with N leaf keys");
    if (t1v.shape(0) != t1k.shape(0) || t2v.shape(0) != t2k.shape(0) || t3v.shape(0) != t3k.shape(0))
        throw nb::value_error("each tile table needs one value per key");
    return GridView<T>{keys.data(), int64_t(keys.shape(0)), values.data(),
                       t1k.data(), int64_t(t1k.shape(0)), t1v.data(),
                       t2k.data(), int64_t(t2k.shape(0)), t2v.data(),
                       t3k.data(), int64_t(t3k.shape(0)), t3v.data(), background};
}

void check_points(size_t ndim, size_t cols, const char *name) {
    if (ndim != 2 || cols != 3) throw nb::value_error((std::string(name) + " must be (M, 3)").c_str());
}

// (M,) float64 of fn(point) for every row of (M, 3) points, on the kernel threads.
template <typename P, typename Fn>
nb::ndarray<nb::numpy, double> per_point(const In<P> &points, Fn fn) {
    const int64_t m = points.shape(0);
    auto out = new_array<double>({size_t(m)});
    double *o = out.data();
    const P *p = points.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t q = 0; q < m; ++q) o[q] = fn(p + 3 * q);
    }
    return out;
}

template <typename T>
nb::ndarray<nb::numpy, double> lookup_ijk(In<int64_t> ijk, In<int64_t> keys, In<T> values, In<int64_t> t1k,
                                          In<double> t1v, In<int64_t> t2k, In<double> t2v, In<int64_t> t3k,
                                          In<double> t3v, double background) {
    check_points(ijk.ndim(), ijk.shape(1), "ijk");
    const GridView<T> g = view(keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background);
    return per_point(ijk, [&g](const int64_t *c) { return g.value(c[0], c[1], c[2]); });
}

nb::ndarray<nb::numpy, bool> active_ijk_mask(In<int64_t> ijk, In<int64_t> keys, In<bool> active, In<int64_t> t1k,
                                             In<bool> t1a, In<int64_t> t2k, In<bool> t2a, In<int64_t> t3k,
                                             In<bool> t3a) {
    check_points(ijk.ndim(), ijk.shape(1), "ijk");
    if (active.ndim() != 2 || active.shape(1) != 512 || active.shape(0) != keys.shape(0))
        throw nb::value_error("active must be (N, 512) with N leaf keys");
    const int64_t m = ijk.shape(0);
    auto out = new_array<bool>({size_t(m)});
    bool *o = out.data();
    const int64_t *p = ijk.data();
    const int64_t *lk = keys.data();
    const int64_t nl = keys.shape(0);
    const bool *act = active.data();
    const int64_t *tk[3] = {t1k.data(), t2k.data(), t3k.data()};
    const int64_t tn[3] = {int64_t(t1k.shape(0)), int64_t(t2k.shape(0)), int64_t(t3k.shape(0))};
    const bool *ta[3] = {t1a.data(), t2a.data(), t3a.data()};
    const int shift[3] = {3, 7, 12};
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t q = 0; q < m; ++q) {
            const int64_t i = p[3 * q], j = p[3 * q + 1], k = p[3 * q + 2];
            bool v = false;
            int64_t n = search_key(lk, nl, pack_key(i >> 3, j >> 3, k >> 3));
            if (n >= 0) {
                v = act[n * 512 + leaf_offset(i, j, k)];
            } else {
                for (int l = 0; l < 3; ++l) {
                    if (tn[l] == 0) continue;
                    const int s = shift[l];
                    int64_t t = search_key(tk[l], tn[l], pack_key(i >> s, j >> s, k >> s));
                    if (t >= 0) {
                        v = ta[l][t];
                        break;
                    }
                }
            }
            o[q] = v;
        }
    }
    return out;
}

template <typename T>
nb::ndarray<nb::numpy, double> trilinear(In<double> uvw, In<int64_t> keys, In<T> values, In<int64_t> t1k,
                                         In<double> t1v, In<int64_t> t2k, In<double> t2v, In<int64_t> t3k,
                                         In<double> t3v, double background) {
    check_points(uvw.ndim(), uvw.shape(1), "uvw");
    const GridView<T> g = view(keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background);
    return per_point(uvw, [&g](const double *c) {
        const double x = c[0], y = c[1], z = c[2];
        if (!(std::isfinite(x) && std::isfinite(y) && std::isfinite(z))) return double(NAN);
        const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
        return trilinear_stencil([&g](int64_t i, int64_t j, int64_t k) { return g.value(i, j, k); }, int64_t(fx),
                                 int64_t(fy), int64_t(fz), x - fx, y - fy, z - fz);
    });
}

}  // namespace

void bind_grid(nb::module_ &m) {
    m.attr("KEY_BITS") = KEY_BITS;
    m.attr("KEY_BIAS") = KEY_BIAS;
    m.attr("KEY_MASK") = KEY_MASK;
    m.def("pack_key", [](int64_t bx, int64_t by, int64_t bz) { return pack_key(bx, by, bz); },
          "Pack block coordinates (each within +-2**20) into one sortable int64.");
    // Overloads by value type: the value arrays never convert (a float64 grid must not be
    // narrowed to the float32 overload when a scalar argument needs converting).
#define GRID_ARGS(first) nb::arg(first), nb::arg("keys"), nb::arg("values").noconvert(), nb::arg("t1k"), \
    nb::arg("t1v"), nb::arg("t2k"), nb::arg("t2v"), nb::arg("t3k"), nb::arg("t3v"), nb::arg("background")
    m.def("lookup_ijk", &lookup_ijk<float>, GRID_ARGS("ijk"));
    m.def("lookup_ijk", &lookup_ijk<double>, GRID_ARGS("ijk"), "Values at (M, 3) int64 voxels; (M,) float64.");
    m.def("active_ijk_mask", &active_ijk_mask, "Active state at (M, 3) int64 voxels; (M,) bool.");
    m.def("trilinear", &trilinear<float>, GRID_ARGS("uvw"));
    m.def("trilinear", &trilinear<double>, GRID_ARGS("uvw"),
          "Trilinear interpolation at (M, 3) float64 index points; (M,) float64 (NaN for non-finite points).");
#undef GRID_ARGS
}

}  // namespace distmap
