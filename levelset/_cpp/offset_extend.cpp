// distmap.levelset._offset_native: a level set's distance field extended beyond its band by
// closest-point propagation (levelset/offset.py).
//
// Inside its band a level set converted from a mesh (or any exact one) holds the true
// signed distance d at each voxel centre. Beyond the band the values come from
// re-distancing the band's trilinear zero set, which cuts sharp convex corners: there they
// are too far by up to ~0.15 voxel. This kernel replaces them with distances to closest
// points of the surface itself, taken from the band:
//
// 1. Each band voxel q whose six axis neighbours are in the band on its side gives the
//    closest point c = q - grad(d^2 / 2)(q), the gradient by central differences of d^2.
//    The squared distance to a plane, a line or a point is a quadratic, which central
//    differences differentiate exactly, so c is exact when the stencil sees one face, edge
//    or vertex of a polyhedron; for a smooth surface of radius R its error is O(h^2 / R)
//    (c is taken at distance |d| along that direction, so the error moves c along the
//    surface and leaves it only by O(h^4 / (R^2 |d|)))
//    (H. Pottmann and M. Hofer, "Geometry of the squared distance function to curves and
//    surfaces", Visualization and Mathematics III, 2003). A stencil that straddles the
//    medial axis gives |grad(d^2/2)| != |d| or a c nearer to some neighbour than that
//    neighbour's distance (c is then off the surface); such voxels give no point.
//    Where the stencil also sees a plane (second differences of d vanish along the three
//    axes), the six neighbours' closest points lie on it around c, and so does the disc
//    of radius RHO about c that their hull contains: the sample is that disc, else the
//    point c.
// 2. Voxels in order of |value| (nearest the surface first) take the nearest of their 26
//    neighbours' samples (a voxel keeps the sample nearest to it) (closest-point propagation: D. L. Chopp, "Some improvements
//    of the fast marching method", SIAM J. Sci. Comput. 23(1), 2001, section 3); a voxel
//    beyond the band gets the sign of its value times min(|value|, |p - c|).
//
// Every sample that passes the checks lies on the surface (to rounding, for polyhedra), so
// the distance to it is an upper bound of |d(p)|, exact when p's closest point lies in a
// propagated sample (on a face's discs, at a convex vertex, which every voxel of its cone
// maps to) and otherwise too far by about delta^2 / (2 |d|), delta the distance from p's
// closest point to the nearest propagated sample (along an edge, where samples are points). Index space, voxel units: the caller passes a uniform grid.
#include "distmap_native.h"
#include "grid_search.h"

#include <nanobind/stl/tuple.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <vector>

namespace distmap::levelset {

namespace {

// Tolerance of the two closest-point checks, voxels: above float32 rounding of d^2 on a
// band of tens of voxels, below the errors a medial-axis stencil makes (tenths of a voxel).
constexpr double TOL = 0.02;
// A stencil is flat where |second difference of d| stays below this along each axis (voxels;
// a sphere of radius R voxels gives ~1/R there, so only planes and radii over ~500 voxels).
constexpr double FLAT = 2e-3;
// Radius of the disc about c that the hull of the six neighbours' closest points (the
// plane's projection of the octahedron |x|_1 <= 1) contains: its inradius is >= 1/sqrt(3).
constexpr double RHO = 0.5;
// Propagation reach: a voxel looks at the samples of the voxels within R steps (2 finds
// no nearer samples than 1 on the bench meshes).
constexpr int R = 1;

struct Field {
    const int64_t *keys;  // sorted block keys of the leaves
    int64_t n;
    const int32_t *org;   // (n, 3) leaf origins
    // Each leaf's 27 neighbour leaves (itself in the middle), index or -1: both passes look
    // only at voxels one step from a voxel of a known leaf, so one binary search per
    // neighbour block is done once here rather than once per voxel and neighbour.
    std::vector<int64_t> nbr;
    void build_neighbours() {
        nbr.assign(size_t(n) * 27, -1);
#pragma omp parallel for schedule(static)
        for (int64_t l = 0; l < n; ++l) {
            const int64_t bx = int64_t(org[3 * l]) >> 3, by = int64_t(org[3 * l + 1]) >> 3,
                          bz = int64_t(org[3 * l + 2]) >> 3;
            for (int dx = -1; dx <= 1; ++dx)
                for (int dy = -1; dy <= 1; ++dy)
                    for (int dz = -1; dz <= 1; ++dz)
                        nbr[size_t(l) * 27 + size_t((dx + 1) * 9 + (dy + 1) * 3 + (dz + 1))] =
                            search_key(keys, n, pack_key(bx + dx, by + dy, bz + dz));
        }
    }
    // Slot of voxel (i, j, k), at most one step from leaf l's blocks (the 3^3 blocks about
    // it): leaf * 512 + offset, or -1 outside every leaf.
    int64_t slot_near(int64_t l, int64_t i, int64_t j, int64_t k) const {
        const int64_t bx = (i >> 3) - (int64_t(org[3 * l]) >> 3) + 1, by = (j >> 3) - (int64_t(org[3 * l + 1]) >> 3) + 1,
                      bz = (k >> 3) - (int64_t(org[3 * l + 2]) >> 3) + 1;
        const int64_t b = nbr[size_t(l) * 27 + size_t(bx * 9 + by * 3 + bz)];
        return b < 0 ? -1 : b * 512 + leaf_offset(i, j, k);
    }
};

}  // namespace

// values (L*512) float64 voxel units, active/known (L*512) uint8: the grid's values, its
// active voxels and the ones whose values are exact (the source band). Returns the new
// values (unknown active voxels replaced where a closest point reaches them) and the count
// of voxels whose value moved.
static std::tuple<nb::ndarray<nb::numpy, double>, int64_t> extend(
        In<int64_t> keys, In<int32_t> origins, In<double> values, In<uint8_t> active, In<uint8_t> known) {
    const int64_t L = int64_t(keys.shape(0));
    const int64_t S = L * 512;
    if (int64_t(values.size()) != S || int64_t(active.size()) != S || int64_t(known.size()) != S
        || int64_t(origins.size()) != 3 * L)
        throw std::invalid_argument("extend: inconsistent table sizes");
    Field f{keys.data(), L, origins.data(), {}};
    const double *v = values.data();
    const uint8_t *act = active.data();
    const uint8_t *kn = known.data();
    auto out = new_array<double>({size_t(S)});
    double *o = out.data();
    // Per sample slot: its closest point c, the plane's normal and whether it is a disc.
    std::vector<float> cp(size_t(S) * 3, 0.0f), nrm(size_t(S) * 3, 0.0f);
    std::vector<uint8_t> flat(size_t(S), 0);
    // Per voxel: the slot of its sample, or -1.
    std::vector<int64_t> src(size_t(S), -1);
    int64_t moved = 0;
    {
        nb::gil_scoped_release release;
        std::copy(v, v + S, o);
        f.build_neighbours();
        auto coords = [&](int64_t s, int64_t &i, int64_t &j, int64_t &k) {
            const int64_t l = s >> 9, off = s & 511;
            i = int64_t(f.org[3 * l]) + (off >> 6);
            j = int64_t(f.org[3 * l + 1]) + ((off >> 3) & 7);
            k = int64_t(f.org[3 * l + 2]) + (off & 7);
        };
        // 1. closest points of the band voxels, from central differences of d^2 / 2.
#pragma omp parallel for schedule(dynamic, 64)
        for (int64_t l = 0; l < L; ++l) {
            for (int64_t off = 0; off < 512; ++off) {
                const int64_t s = l * 512 + off;
                if (!act[s] || !kn[s] || v[s] == 0.0) continue;
                int64_t i, j, k;
                coords(s, i, j, k);
                const double dq = v[s];
                double m[3], second[3];
                bool ok = true;
                for (int a = 0; a < 3 && ok; ++a) {
                    const int64_t e[3] = {a == 0, a == 1, a == 2};
                    const int64_t sp = f.slot_near(l, i + e[0], j + e[1], k + e[2]);
                    const int64_t sm = f.slot_near(l, i - e[0], j - e[1], k - e[2]);
                    if (sp < 0 || sm < 0 || !act[sp] || !act[sm] || !kn[sp] || !kn[sm]
                        || v[sp] * dq <= 0.0 || v[sm] * dq <= 0.0) {
                        ok = false;
                        break;
                    }
                    m[a] = (v[sp] * v[sp] - v[sm] * v[sm]) * 0.25;
                    second[a] = v[sp] + v[sm] - 2.0 * dq;
                }
                if (!ok) continue;
                const double len = std::sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
                if (std::abs(len - std::abs(dq)) > TOL) continue;
                // The direction from the differences, the length from the exact value: a
                // curved surface's O(h^2 / R) error of the differences moves c along the
                // surface (second order off it), not across it.
                const double scale = std::abs(dq) / len;
                const double c[3] = {double(i) - m[0] * scale, double(j) - m[1] * scale, double(k) - m[2] * scale};
                // c on the surface: no voxel is nearer to it than its own distance.
                for (int dx = -1; dx <= 1 && ok; ++dx)
                    for (int dy = -1; dy <= 1 && ok; ++dy)
                        for (int dz = -1; dz <= 1 && ok; ++dz) {
                            const int64_t sn = f.slot_near(l, i + dx, j + dy, k + dz);
                            if (sn < 0 || !act[sn] || !kn[sn]) continue;
                            const double x = double(i + dx) - c[0], y = double(j + dy) - c[1],
                                         z = double(k + dz) - c[2];
                            if (std::abs(v[sn]) > std::sqrt(x * x + y * y + z * z) + TOL) ok = false;
                        }
                if (!ok) continue;
                for (int a = 0; a < 3; ++a) {
                    cp[3 * s + a] = float(c[a]);
                    nrm[3 * s + a] = float(m[a] / len);
                }
                flat[s] = std::abs(second[0]) < FLAT && std::abs(second[1]) < FLAT && std::abs(second[2]) < FLAT;
                src[s] = s;
            }
        }
        // Squared distance from point (x, y, z) to sample q: to its disc, or its point.
        auto sample_dist2 = [&](int64_t q, double x, double y, double z) {
            const double w[3] = {x - cp[3 * q], y - cp[3 * q + 1], z - cp[3 * q + 2]};
            const double ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
            if (!flat[q]) return ww;
            const double a = w[0] * nrm[3 * q] + w[1] * nrm[3 * q + 1] + w[2] * nrm[3 * q + 2];
            const double lat = std::sqrt(std::max(ww - a * a, 0.0));
            const double out = std::max(lat - RHO, 0.0);
            return a * a + out * out;
        };
        // 2. propagation, nearest the surface first.
        std::vector<int64_t> order;
        order.reserve(size_t(S / 4));
        for (int64_t s = 0; s < S; ++s)
            if (act[s] && src[s] < 0) order.push_back(s);
        std::vector<float> mag(order.size());
        for (size_t n = 0; n < order.size(); ++n) mag[n] = float(std::abs(v[order[n]]));
        std::vector<int64_t> idx(order.size());
        std::iota(idx.begin(), idx.end(), int64_t(0));
        std::sort(idx.begin(), idx.end(), [&](int64_t a, int64_t b) { return mag[a] < mag[b]; });
        for (int64_t n : idx) {
            const int64_t s = order[size_t(n)];
            int64_t i, j, k;
            coords(s, i, j, k);
            const double sign = v[s] < 0.0 ? -1.0 : 1.0;
            double best = INFINITY;
            int64_t from = -1;
            for (int dx = -R; dx <= R; ++dx)
                for (int dy = -R; dy <= R; ++dy)
                    for (int dz = -R; dz <= R; ++dz) {
                        if (!dx && !dy && !dz) continue;
                        const int64_t sn = f.slot_near(s >> 9, i + dx, j + dy, k + dz);
                        if (sn < 0 || src[sn] < 0) continue;
                        const int64_t q = src[sn];
                        const double dd = sample_dist2(q, double(i), double(j), double(k));
                        if (dd < best) {
                            best = dd;
                            from = q;
                        }
                    }
            if (from < 0) continue;
            src[s] = from;
            if (kn[s]) continue;
            const double dist = std::sqrt(best);
            if (dist < std::abs(v[s])) {
                o[s] = sign * dist;
                ++moved;
            }
        }
    }
    return {out, moved};
}

}  // namespace distmap::levelset

NB_MODULE(_offset_native, m) {
    using namespace nanobind::literals;
    m.doc() = "Compiled kernel of distmap.levelset.offset: closest-point extension of a level set's band.";
    m.def("extend", &distmap::levelset::extend, "keys"_a, "origins"_a, "values"_a, "active"_a, "known"_a);
}
