// distmap.levelset._filter_native: the filter passes of levelset/filter.py over a sparse
// grid's leaves, each leaf read with a halo from its 26 neighbour blocks.
//
// The block table holds the grid's leaves (N blocks of 8^3 float32 or float64, OpenVDB's offset
// x*64 + y*8 + z) followed by constant blocks standing in for the neighbours that have no
// leaf (a tile's value, or the background with its sign); `nbr` (N, 27) names, for each
// leaf, the block of each neighbour (dx, dy, dz in -1..1, index (dx+1)*9 + (dy+1)*3 + dz+1).
// Radii are at most 8 voxels, so a halo never reaches past the 26 neighbours.
//
// The arithmetic is the NumPy passes' it replaces, step for step (values read as
// float64, sums in window order from the lowest offset, one division, one rounding to
// the grid's dtype), so the results are the same to the last bit:
// * box: OpenVDB's LevelSetFilter::mean (tools/LevelSetFilter.h, the separable box
//   filter, axes x, z, y in turn); each axis pass reads the values the previous one left,
//   everywhere (Jacobi), and writes active voxels only. `passes` box filters in a row are
//   the Gaussian of W. M. Wells, "Efficient synthesis of Gaussian filters by cascaded
//   uniform filters", IEEE TPAMI 8(2), 1986.
// * median: the median of the (2w+1)^3 window at each active voxel (J. W. Tukey's
//   running median, as LevelSetFilter::median); the window has an odd count, so the
//   median is its middle element, found by selection.
// * project: the Newton projections of the movement report onto the trilinear zero set,
//   every step of a point in one pass, in index space (the world step mapped back through
//   the inverse metric). Each step reads the trilinear value at the point and its central
//   differences one voxel either side along each axis (what Grid.sample_index and
//   Grid.gradient compute, through the same trilinear_stencil); the seven stencils of a
//   point share their leaves, so each of its (at most eight) blocks is looked up once.
#include "distmap_native.h"
#include "grid_search.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <vector>

namespace distmap::levelset {

namespace {

template <typename T>
struct Table {
    const T *blocks;  // (B, 512)
    const int64_t *nbr;   // (N, 27)
    int64_t n;            // leaves
    int64_t nblocks;
    // The value at leaf-local voxel (x, y, z) of leaf l, each coordinate in -8 .. 15.
    T at(int64_t l, int x, int y, int z) const {
        const int bx = (x >> 3) + 1, by = (y >> 3) + 1, bz = (z >> 3) + 1;
        const int64_t b = nbr[l * 27 + bx * 9 + by * 3 + bz];
        return blocks[b * 512 + (x & 7) * 64 + (y & 7) * 8 + (z & 7)];
    }
};

template <typename T>
void check(In<T> blocks, In<int64_t> nbr, In<uint8_t> active, int64_t width) {
    if (blocks.ndim() != 2 || blocks.shape(1) != 512) throw std::invalid_argument("blocks must be (B, 512)");
    if (nbr.ndim() != 2 || nbr.shape(1) != 27) throw std::invalid_argument("nbr must be (N, 27)");
    if (active.size() != nbr.shape(0) * 512) throw std::invalid_argument("active must be (N, 512)");
    if ((int64_t)blocks.shape(0) < (int64_t)nbr.shape(0)) throw std::invalid_argument("blocks must start with the N leaves");
    if (width < 1 || width > 8) throw std::invalid_argument("width must be 1..8");
    const int64_t *p = nbr.data(), nb_ = (int64_t)blocks.shape(0);
    for (size_t q = 0; q < nbr.size(); ++q)
        if (p[q] < 0 || p[q] >= nb_) throw std::invalid_argument("nbr names a block outside the table");
}

}  // namespace

// `passes` separable box filters of radius `width`; returns the leaves' new values (N, 512).
template <typename T>
nb::ndarray<nb::numpy, T> box(In<T> blocks, In<int64_t> nbr, In<uint8_t> active, int64_t width, int64_t passes) {
    check(blocks, nbr, active, width);
    const int64_t n = (int64_t)nbr.shape(0), nb_ = (int64_t)blocks.shape(0);
    // A private copy of the table: the leaves are updated between axis passes.
    std::vector<T> cur(blocks.data(), blocks.data() + nb_ * 512);
    std::vector<T> next((size_t)n * 512);
    const uint8_t *act = active.data();
    const int w = (int)width;
    const double k = 2.0 * w + 1.0;
    {
        nb::gil_scoped_release release;
        Table<T> t{cur.data(), nbr.data(), n, nb_};
        for (int64_t p = 0; p < passes; ++p)
            for (int axis : {0, 2, 1}) {
#pragma omp parallel for schedule(static)
                for (int64_t l = 0; l < n; ++l) {
                    for (int q = 0; q < 512; ++q) {
                        const int x = q >> 6, y = (q >> 3) & 7, z = q & 7;
                        double acc = 0.0;
                        for (int o = -w; o <= w; ++o)
                            acc += (double)(axis == 0   ? t.at(l, x + o, y, z)
                                            : axis == 1 ? t.at(l, x, y + o, z)
                                                        : t.at(l, x, y, z + o));
                        next[l * 512 + q] = act[l * 512 + q] ? (T)(acc / k) : cur[l * 512 + q];
                    }
                }
                std::copy(next.begin(), next.end(), cur.begin());
            }
    }
    auto out = new_array<T>({(size_t)n, 512});
    std::copy(cur.begin(), cur.begin() + n * 512, out.data());
    return out;
}

// The median of the (2 width + 1)^3 window at each active voxel; inactive voxels keep
// their values. Returns the leaves' new values (N, 512).
template <typename T>
nb::ndarray<nb::numpy, T> median(In<T> blocks, In<int64_t> nbr, In<uint8_t> active, int64_t width) {
    check(blocks, nbr, active, width);
    const int64_t n = (int64_t)nbr.shape(0), nb_ = (int64_t)blocks.shape(0);
    auto out = new_array<T>({(size_t)n, 512});
    T *o = out.data();
    const uint8_t *act = active.data();
    const int w = (int)width, k = 2 * w + 1, m = k * k * k;
    {
        nb::gil_scoped_release release;
        Table<T> t{blocks.data(), nbr.data(), n, nb_};
#pragma omp parallel
        {
            std::vector<T> win((size_t)m);
#pragma omp for schedule(static)
            for (int64_t l = 0; l < n; ++l)
                for (int q = 0; q < 512; ++q) {
                    if (!act[l * 512 + q]) {
                        o[l * 512 + q] = t.blocks[l * 512 + q];
                        continue;
                    }
                    const int x = q >> 6, y = (q >> 3) & 7, z = q & 7;
                    int c = 0;
                    for (int a = -w; a <= w; ++a)
                        for (int b = -w; b <= w; ++b)
                            for (int d = -w; d <= w; ++d) win[c++] = t.at(l, x + a, y + b, z + d);
                    // Values compare as their float64 images do: the middle element is NumPy's
                    // median of the window read as float64, rounded back exactly.
                    std::nth_element(win.begin(), win.begin() + m / 2, win.end());
                    o[l * 512 + q] = win[m / 2];
                }
        }
    }
    return out;
}


// The trilinear value at index point u and, per axis, half the difference of the samples
// one voxel above and below, into r[0..3] (NaN for a non-finite point).
template <typename T>
void probe_point(const GridView<T> &g, const double *u, double *r) {
    if (!(std::isfinite(u[0]) && std::isfinite(u[1]) && std::isfinite(u[2]))) {
        r[0] = r[1] = r[2] = r[3] = NAN;
        return;
    }
    // The blocks under voxels floor(u) - 2 .. floor(u) + 3 (the shifted stencils'
    // corners, with a voxel to spare for rounding): two per axis at most.
    int64_t b0[3];
    for (int a = 0; a < 3; ++a) b0[a] = ((int64_t)std::floor(u[a]) - 2) >> 3;
    int64_t code[2][2][2];
    bool known[2][2][2] = {};
    auto value = [&](int64_t i, int64_t j, int64_t k) -> double {
        const int64_t bi = (i >> 3) - b0[0], bj = (j >> 3) - b0[1], bk = (k >> 3) - b0[2];
        if (bi < 0 || bi > 1 || bj < 0 || bj > 1 || bk < 0 || bk > 1) return g.value(i, j, k);
        if (!known[bi][bj][bk]) {
            code[bi][bj][bk] = g.block_code(i >> 3, j >> 3, k >> 3);
            known[bi][bj][bk] = true;
        }
        const int64_t c = code[bi][bj][bk];
        return c >= 0 ? g.leaf(c, i, j, k) : g.constant(c, i, j, k);
    };
    auto sample = [&](double x, double y, double z) -> double {
        const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
        return trilinear_stencil(value, int64_t(fx), int64_t(fy), int64_t(fz), x - fx, y - fy, z - fz);
    };
    r[0] = sample(u[0], u[1], u[2]);
    for (int a = 0; a < 3; ++a) {
        double hi[3] = {u[0], u[1], u[2]}, lo[3] = {u[0], u[1], u[2]};
        hi[a] = u[a] + 1.0;
        lo[a] = u[a] - 1.0;
        r[1 + a] = 0.5 * (sample(hi[0], hi[1], hi[2]) - sample(lo[0], lo[1], lo[2]));
    }
}

template <typename T>
GridView<T> view_of(In<int64_t> &keys, In<T> &values, In<int64_t> &t1k, In<double> &t1v, In<int64_t> &t2k,
                    In<double> &t2v, In<int64_t> &t3k, In<double> &t3v, double background) {
    if (values.size() != keys.size() * 512) throw std::invalid_argument("values must be (N, 512) for N keys");
    return GridView<T>{keys.data(), (int64_t)keys.size(), values.data(), t1k.data(), (int64_t)t1k.size(), t1v.data(),
                       t2k.data(), (int64_t)t2k.size(), t2v.data(), t3k.data(), (int64_t)t3k.size(), t3v.data(),
                       background};
}

// `iterations` Newton steps of each (M, 3) index point towards the zero set of the
// trilinear field (Chopp 2001): u <- u - phi (g^T W g)^-1 W g, g the central differences
// and W (3 x 3, row-major) the inverse metric A^-1 A^-T of the index-to-world map A, which
// is the world step x <- x - phi grad / |grad|^2 in index coordinates; no step where the
// differences vanish. Returns the points, (M, 3) float64.
template <typename T>
nb::ndarray<nb::numpy, double> project(In<double> uvw, In<double> w, int64_t iterations, In<int64_t> keys,
                                       In<T> values, In<int64_t> t1k, In<double> t1v, In<int64_t> t2k,
                                       In<double> t2v, In<int64_t> t3k, In<double> t3v, double background) {
    if (uvw.ndim() != 2 || uvw.shape(1) != 3) throw std::invalid_argument("uvw must be (M, 3)");
    if (w.size() != 9) throw std::invalid_argument("w must be 3 x 3");
    if (iterations < 0) throw std::invalid_argument("iterations must be >= 0");
    const GridView<T> g = view_of(keys, values, t1k, t1v, t2k, t2v, t3k, t3v, background);
    const int64_t m = (int64_t)uvw.shape(0);
    auto out = new_array<double>({(size_t)m, 3});
    double *o = out.data();
    const double *pu = uvw.data(), *W = w.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t q = 0; q < m; ++q) {
            double u[3] = {pu[3 * q], pu[3 * q + 1], pu[3 * q + 2]};
            for (int64_t it = 0; it < iterations; ++it) {
                double r[4];
                probe_point(g, u, r);
                double wg[3];
                for (int a = 0; a < 3; ++a) wg[a] = W[3 * a] * r[1] + W[3 * a + 1] * r[2] + W[3 * a + 2] * r[3];
                const double g2 = r[1] * wg[0] + r[2] * wg[1] + r[3] * wg[2];
                // (no step where the differences vanish or are not numbers; a NaN value makes
                // a NaN point, which the caller's final check drops)
                if (!(g2 > 0.0)) continue;
                const double f = r[0] / g2;
                for (int a = 0; a < 3; ++a) u[a] -= f * wg[a];
            }
            for (int a = 0; a < 3; ++a) o[3 * q + a] = u[a];
        }
    }
    return out;
}

}  // namespace distmap::levelset

NB_MODULE(_filter_native, m) {
    using namespace nanobind::literals;
    m.doc() = "Compiled kernels of distmap.levelset.filter: box and median passes, and value-and-gradient probes.";
    m.def("box", &distmap::levelset::box<float>, "blocks"_a, "nbr"_a, "active"_a, "width"_a, "passes"_a);
    m.def("box", &distmap::levelset::box<double>, "blocks"_a, "nbr"_a, "active"_a, "width"_a, "passes"_a);
    m.def("median", &distmap::levelset::median<float>, "blocks"_a, "nbr"_a, "active"_a, "width"_a);
    m.def("median", &distmap::levelset::median<double>, "blocks"_a, "nbr"_a, "active"_a, "width"_a);
    // Overloads by value type; the values never convert (a float64 grid stays float64).
    m.def("project", &distmap::levelset::project<float>, "uvw"_a, "w"_a, "iterations"_a, "keys"_a,
          "values"_a.noconvert(), "t1k"_a, "t1v"_a, "t2k"_a, "t2v"_a, "t3k"_a, "t3v"_a, "background"_a);
    m.def("project", &distmap::levelset::project<double>, "uvw"_a, "w"_a, "iterations"_a, "keys"_a,
          "values"_a.noconvert(), "t1k"_a, "t1v"_a, "t2k"_a, "t2v"_a, "t3k"_a, "t3v"_a, "background"_a);
}
