// distmap.levelset._ops_native: the per-voxel passes of fog, segment and clip
// (levelset/fog.py, levelset/segment.py, levelset/clip.py), each one pass over the leaves
// where NumPy made several (and temporaries of every leaf value).
//
// fog_leaves
//     OpenVDB's SDFVoxelsToFogVolume (tools/LevelSetUtil.h) per leaf voxel, in the grid's
//     own float type: 0 where phi > 0, else phi * weight (weight = 1 / cutoff), clamped to
//     1 when asked; active where the density is above 0; and which leaves keep an active
//     voxel. The same products as NumPy's `v * weight` (one IEEE multiply each), so the
//     result is bit for bit the one fog.py computed before, and OpenVDB's.
// interior_components
//     The connected pieces of a level set's interior (phi < 0, leaf voxels and interior
//     tiles, 6-connected): each leaf labelled alone, then the labels joined across leaf
//     faces, leaf-tile and tile-tile faces by union-find with path halving (R. E. Tarjan,
//     "Efficiency of a good but not linear set union algorithm", JACM 22(2), 1975). Pieces
//     are numbered by their first voxel in leaf order (leaf, then x*64 + y*8 + z), pieces
//     made of tiles alone after those, by tile: scipy.ndimage.label's numbering of the
//     stacked leaves, which segment.py used before. Also each piece's size (voxels, tiles
//     counted whole), inclusive index box, and the sorted (leaf * n + piece) pairs of the
//     leaves holding its interior.
// box_sdf_leaves
//     Exact signed distance to a world box at every voxel of the given leaves, for an
//     affine index-to-world map; for a diagonal one the same arithmetic, in the same order,
//     as clip.py's axis-by-axis NumPy (bit for bit).
#include "distmap_native.h"
#include "grid_search.h"

#include <nanobind/stl/tuple.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <vector>

namespace distmap::levelset {

namespace {

// Union-find with path halving over int64 node ids.
struct Dsu {
    std::vector<int64_t> parent;
    explicit Dsu(int64_t n) : parent(size_t(n)) {
        for (int64_t i = 0; i < n; ++i) parent[size_t(i)] = i;
    }
    int64_t find(int64_t x) {
        while (parent[size_t(x)] != x) {
            parent[size_t(x)] = parent[size_t(parent[size_t(x)])];
            x = parent[size_t(x)];
        }
        return x;
    }
    void unite(int64_t a, int64_t b) {
        a = find(a);
        b = find(b);
        if (a == b) return;
        if (a < b) std::swap(a, b);
        parent[size_t(a)] = b;  // the smaller id is the root
    }
};

constexpr int64_t SPAN[4] = {0, 8, 128, 4096};
// log2 of a tile's span in 8^3 blocks, per level.
constexpr int BLOCK_SHIFT[4] = {0, 0, 4, 9};

// Tiles of one level: sorted block keys (of origin >> log2 span) and their tile indices.
struct TileTable {
    std::vector<int64_t> keys, index;
    int64_t find(int64_t key) const {
        const int64_t k = search_key(keys.data(), int64_t(keys.size()), key);
        return k < 0 ? -1 : index[size_t(k)];
    }
};

}  // namespace

// values (N*512) of T; weight = 1 / cutoff in T. Returns density (N*512) T, active (N*512)
// bool and keep (N) bool (the leaf has an active voxel).
template <typename T>
static nb::tuple fog_leaves(In<T> values, T weight, bool clamp) {
    const int64_t S = int64_t(values.size());
    if (S % 512) throw std::invalid_argument("fog_leaves: values must hold whole leaves of 512");
    const int64_t N = S / 512;
    auto dens = new_array<T>({size_t(S)});
    auto act = new_array<bool>({size_t(S)});
    auto keep = new_array<bool>({size_t(N)});
    const T *v = values.data();
    T *d = dens.data();
    bool *a = act.data();
    bool *kp = keep.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t l = 0; l < N; ++l) {
            bool any = false;
            for (int64_t s = l * 512; s < (l + 1) * 512; ++s) {
                T x = v[s] * weight;
                if (v[s] > T(0)) x = T(0);
                // np.minimum(x, 1): x when x <= 1 or NaN, else 1.
                if (clamp && x > T(1)) x = T(1);
                d[s] = x;
                a[s] = x > T(0);
                any |= a[s];
            }
            kp[l] = any;
        }
    }
    return nb::make_tuple(dens, act, keep);
}

// keys (N) sorted packed leaf keys, origins (N, 3) int32 in keys' order, values (N*512) T;
// tiles: origins (T, 3) int32, levels (T) uint8, values (T) float64.
template <typename T>
static nb::tuple interior_components(In<int64_t> keys, In<int32_t> origins, In<T> values, In<int32_t> tile_origins,
                                     In<uint8_t> tile_levels, In<double> tile_values) {
    const int64_t N = int64_t(keys.shape(0));
    const int64_t NT = int64_t(tile_levels.size());
    if (int64_t(values.size()) != N * 512 || int64_t(origins.size()) != 3 * N
        || int64_t(tile_origins.size()) != 3 * NT || int64_t(tile_values.size()) != NT)
        throw std::invalid_argument("interior_components: inconsistent table sizes");
    const int64_t *key = keys.data();
    const int32_t *org = origins.data();
    const T *v = values.data();
    const int32_t *to = tile_origins.data();
    const uint8_t *tl = tile_levels.data();
    const double *tv = tile_values.data();
    for (int64_t t = 0; t < NT; ++t)
        if (tl[t] < 1 || tl[t] > 3) throw std::invalid_argument("interior_components: tile level not 1, 2 or 3");

    auto comp_arr = new_array<int32_t>({size_t(N * 512)});
    auto tcomp_arr = new_array<int64_t>({size_t(NT)});
    int32_t *comp = comp_arr.data();
    int64_t *tcomp = tcomp_arr.data();
    int64_t n = 0;
    std::vector<int64_t> size, lo, hi, pairs;
    {
        nb::gil_scoped_release release;
        // 1. Each leaf alone: local labels 0..m-1 by first voxel (offset order), -1 outside.
        std::vector<int32_t> count(size_t(N), 0);
#pragma omp parallel for schedule(static)
        for (int64_t l = 0; l < N; ++l) {
            int16_t par[512];
            const T *lv = v + l * 512;
            auto find = [&](int16_t x) {
                while (par[x] != x) {
                    par[x] = par[par[x]];
                    x = par[x];
                }
                return x;
            };
            for (int s = 0; s < 512; ++s) {
                par[s] = int16_t(s);
                if (!(lv[s] < T(0))) continue;
                // Join with the -x, -y, -z neighbours (already visited).
                const int x = s >> 6, y = (s >> 3) & 7, z = s & 7;
                const int nbr[3] = {x ? s - 64 : -1, y ? s - 8 : -1, z ? s - 1 : -1};
                for (int q : nbr) {
                    if (q < 0 || !(lv[q] < T(0))) continue;
                    int16_t a = find(int16_t(s)), b = find(int16_t(q));
                    if (a == b) continue;
                    if (a < b) std::swap(a, b);
                    par[a] = b;
                }
            }
            int32_t *lc = comp + l * 512;
            int16_t id[512];
            int32_t m = 0;
            for (int s = 0; s < 512; ++s) {
                if (!(lv[s] < T(0))) {
                    lc[s] = -1;
                    continue;
                }
                const int16_t r = find(int16_t(s));
                if (r == s) id[s] = int16_t(m++);  // the root is the component's first voxel
                lc[s] = id[r];
            }
            count[size_t(l)] = m;
        }
        std::vector<int64_t> base(size_t(N) + 1, 0);
        for (int64_t l = 0; l < N; ++l) base[size_t(l) + 1] = base[size_t(l)] + count[size_t(l)];
        const int64_t n_lab = base[size_t(N)];
        Dsu dsu(n_lab + NT);

        TileTable tables[4];
        for (int64_t t = 0; t < NT; ++t) {
            const int lev = tl[t];
            const int sh = BLOCK_SHIFT[lev];
            tables[lev].keys.push_back(pack_key(int64_t(to[3 * t]) >> (3 + sh), int64_t(to[3 * t + 1]) >> (3 + sh),
                                                int64_t(to[3 * t + 2]) >> (3 + sh)));
            tables[lev].index.push_back(t);
        }
        for (int lev = 1; lev <= 3; ++lev) {
            TileTable &tt = tables[lev];
            std::vector<size_t> o(tt.keys.size());
            for (size_t i = 0; i < o.size(); ++i) o[i] = i;
            std::sort(o.begin(), o.end(), [&](size_t a, size_t b) { return tt.keys[a] < tt.keys[b]; });
            std::vector<int64_t> k2(o.size()), i2(o.size());
            for (size_t i = 0; i < o.size(); ++i) {
                k2[i] = tt.keys[o[i]];
                i2[i] = tt.index[o[i]];
            }
            tt.keys.swap(k2);
            tt.index.swap(i2);
        }
        // Tile holding 8^3 block (bx, by, bz), or -1.
        auto tile_at = [&](int64_t bx, int64_t by, int64_t bz) -> int64_t {
            for (int lev = 1; lev <= 3; ++lev) {
                if (tables[lev].keys.empty()) continue;
                const int sh = BLOCK_SHIFT[lev];
                const int64_t t = tables[lev].find(pack_key(bx >> sh, by >> sh, bz >> sh));
                if (t >= 0) return t;
            }
            return -1;
        };
        auto leaf_at = [&](int64_t bx, int64_t by, int64_t bz) { return search_key(key, N, pack_key(bx, by, bz)); };

        // 2. Leaf to leaf across the +axis faces; leaf to an interior tile across any face.
        for (int64_t l = 0; l < N; ++l) {
            if (!count[size_t(l)]) continue;
            const int64_t bx = int64_t(org[3 * l]) >> 3, by = int64_t(org[3 * l + 1]) >> 3,
                          bz = int64_t(org[3 * l + 2]) >> 3;
            const int32_t *lc = comp + l * 512;
            for (int axis = 0; axis < 3; ++axis) {
                for (int side = 0; side < 2; ++side) {  // 0: the -axis face, 1: the +axis face
                    const int d = side ? 1 : -1;
                    const int64_t nb_l = leaf_at(bx + (axis == 0) * d, by + (axis == 1) * d, bz + (axis == 2) * d);
                    // The voxel at (u, w) of this face and of the neighbour's facing one.
                    auto offset = [&](int at, int u, int w) {
                        int c[3];
                        c[axis] = at;
                        c[axis == 0 ? 1 : 0] = u;
                        c[axis == 2 ? 1 : 2] = w;
                        return (c[0] << 6) | (c[1] << 3) | c[2];
                    };
                    if (nb_l >= 0) {
                        if (!side || !count[size_t(nb_l)]) continue;  // each leaf pair once, from its -side leaf
                        const int32_t *nc = comp + nb_l * 512;
                        for (int u = 0; u < 8; ++u)
                            for (int w = 0; w < 8; ++w) {
                                const int32_t a = lc[offset(7, u, w)], b = nc[offset(0, u, w)];
                                if (a >= 0 && b >= 0) dsu.unite(base[size_t(l)] + a, base[size_t(nb_l)] + b);
                            }
                        continue;
                    }
                    const int64_t t = tile_at(bx + (axis == 0) * d, by + (axis == 1) * d, bz + (axis == 2) * d);
                    if (t < 0 || !(tv[t] < 0.0)) continue;
                    for (int u = 0; u < 8; ++u)
                        for (int w = 0; w < 8; ++w) {
                            const int32_t a = lc[offset(side ? 7 : 0, u, w)];
                            if (a >= 0) dsu.unite(base[size_t(l)] + a, n_lab + t);
                        }
                }
            }
        }
        // 3. Tile to tile: the 8^3 blocks just outside each interior tile's faces.
        for (int64_t t = 0; t < NT; ++t) {
            if (!(tv[t] < 0.0)) continue;
            const int64_t nblk = SPAN[tl[t]] / 8;
            const int64_t b0[3] = {int64_t(to[3 * t]) >> 3, int64_t(to[3 * t + 1]) >> 3, int64_t(to[3 * t + 2]) >> 3};
            for (int axis = 0; axis < 3; ++axis) {
                const int o1 = axis == 0 ? 1 : 0, o2 = axis == 2 ? 1 : 2;
                for (int64_t off : {nblk, int64_t(-1)}) {
                    for (int64_t u = 0; u < nblk; ++u)
                        for (int64_t w = 0; w < nblk; ++w) {
                            int64_t b[3];
                            b[axis] = b0[axis] + off;
                            b[o1] = b0[o1] + u;
                            b[o2] = b0[o2] + w;
                            const int64_t q = tile_at(b[0], b[1], b[2]);
                            if (q >= 0 && tv[q] < 0.0) dsu.unite(n_lab + t, n_lab + q);
                        }
                }
            }
        }
        // 4. Pieces numbered by first node (leaf labels in leaf order, then interior tiles).
        std::vector<int64_t> node_comp(size_t(n_lab + NT), -1), root_comp(size_t(n_lab + NT), -1);
        for (int64_t x = 0; x < n_lab + NT; ++x) {
            if (x >= n_lab && !(tv[x - n_lab] < 0.0)) continue;
            const int64_t r = dsu.find(x);
            if (root_comp[size_t(r)] < 0) root_comp[size_t(r)] = n++;
            node_comp[size_t(x)] = root_comp[size_t(r)];
        }
        for (int64_t t = 0; t < NT; ++t) tcomp[t] = node_comp[size_t(n_lab + t)];
        size.assign(size_t(n), 0);
        lo.assign(size_t(3 * n), INT64_MAX);
        hi.assign(size_t(3 * n), INT64_MIN);
        // 5. Per voxel: its piece; per (leaf, piece): voxels and box, folded into the pieces'.
        std::vector<int64_t> leaf_pairs(static_cast<size_t>(n_lab));  // piece of each leaf label
        for (int64_t x = 0; x < n_lab; ++x) leaf_pairs[size_t(x)] = node_comp[size_t(x)];
#pragma omp parallel for schedule(static)
        for (int64_t l = 0; l < N; ++l) {
            int32_t *lc = comp + l * 512;
            const int64_t b = base[size_t(l)];
            for (int s = 0; s < 512; ++s)
                if (lc[s] >= 0) lc[s] = int32_t(leaf_pairs[size_t(b + lc[s])]);
        }
        for (int64_t l = 0; l < N; ++l) {
            const int32_t m = count[size_t(l)];
            if (!m) continue;
            const int32_t *lc = comp + l * 512;
            const int64_t ox = org[3 * l], oy = org[3 * l + 1], oz = org[3 * l + 2];
            // Pieces of this leaf, sorted and distinct (a leaf holds few).
            int64_t here[512];
            int nh = 0;
            for (int32_t k = 0; k < m; ++k) here[nh++] = leaf_pairs[size_t(base[size_t(l)] + k)];
            std::sort(here, here + nh);
            nh = int(std::unique(here, here + nh) - here);
            for (int k = 0; k < nh; ++k) pairs.push_back(l * n + here[k]);
            for (int s = 0; s < 512; ++s) {
                const int32_t c = lc[s];
                if (c < 0) continue;
                ++size[size_t(c)];
                const int64_t p[3] = {ox + (s >> 6), oy + ((s >> 3) & 7), oz + (s & 7)};
                for (int a = 0; a < 3; ++a) {
                    lo[size_t(3 * c + a)] = std::min(lo[size_t(3 * c + a)], p[a]);
                    hi[size_t(3 * c + a)] = std::max(hi[size_t(3 * c + a)], p[a]);
                }
            }
        }
        for (int64_t t = 0; t < NT; ++t) {
            const int64_t c = tcomp[t];
            if (c < 0) continue;
            const int64_t s = SPAN[tl[t]];
            size[size_t(c)] += s * s * s;
            for (int a = 0; a < 3; ++a) {
                lo[size_t(3 * c + a)] = std::min(lo[size_t(3 * c + a)], int64_t(to[3 * t + a]));
                hi[size_t(3 * c + a)] = std::max(hi[size_t(3 * c + a)], int64_t(to[3 * t + a]) + s - 1);
            }
        }
    }
    auto size_arr = new_array<int64_t>({size_t(n)});
    auto lo_arr = new_array<int64_t>({size_t(n), 3});
    auto hi_arr = new_array<int64_t>({size_t(n), 3});
    auto pairs_arr = new_array<int64_t>({pairs.size()});
    std::copy(size.begin(), size.end(), size_arr.data());
    std::copy(lo.begin(), lo.end(), lo_arr.data());
    std::copy(hi.begin(), hi.end(), hi_arr.data());
    std::copy(pairs.begin(), pairs.end(), pairs_arr.data());
    return nb::make_tuple(comp_arr, tcomp_arr, n, size_arr, lo_arr, hi_arr, pairs_arr);
}

// origins (P, 3) int64 leaf origins; linear (3, 3) and translation (3) the index-to-world
// map; lo, hi (3) the box. Returns (P*512) float64 signed distances, leaf by leaf in
// offset order x*64 + y*8 + z.
static nb::ndarray<nb::numpy, double> box_sdf_leaves(In<int64_t> origins, In<double> linear, In<double> translation,
                                                     In<double> lo, In<double> hi) {
    const int64_t P = int64_t(origins.size()) / 3;
    if (int64_t(origins.size()) != 3 * P || linear.size() != 9 || translation.size() != 3 || lo.size() != 3
        || hi.size() != 3)
        throw std::invalid_argument("box_sdf_leaves: bad shapes");
    const int64_t *o = origins.data();
    double L[9], t[3], c[3], e[3];
    for (int i = 0; i < 9; ++i) L[i] = linear.data()[i];
    for (int a = 0; a < 3; ++a) {
        t[a] = translation.data()[a];
        c[a] = 0.5 * (lo.data()[a] + hi.data()[a]);
        e[a] = 0.5 * (hi.data()[a] - lo.data()[a]);
    }
    const bool diagonal = L[1] == 0 && L[2] == 0 && L[3] == 0 && L[5] == 0 && L[6] == 0 && L[7] == 0;
    auto out = new_array<double>({size_t(P * 512)});
    double *f = out.data();
    // numpy's maximum and minimum (the first argument unless the second is strictly past it).
    auto npmax = [](double a, double b) { return a >= b ? a : b; };
    auto npmin = [](double a, double b) { return a <= b ? a : b; };
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(static)
        for (int64_t l = 0; l < P; ++l) {
            double q[3][8][3];  // diagonal: q per axis and step; else unused
            if (diagonal) {
                for (int a = 0; a < 3; ++a)
                    for (int k = 0; k < 8; ++k)
                        q[a][k][0] = std::abs(L[4 * a] * double(o[3 * l + a] + k) + t[a] - c[a]) - e[a];
            }
            for (int s = 0; s < 512; ++s) {
                const int k[3] = {s >> 6, (s >> 3) & 7, s & 7};
                double qa[3];
                if (diagonal) {
                    for (int a = 0; a < 3; ++a) qa[a] = q[a][k[a]][0];
                } else {
                    const double p[3] = {double(o[3 * l] + k[0]), double(o[3 * l + 1] + k[1]),
                                         double(o[3 * l + 2] + k[2])};
                    for (int a = 0; a < 3; ++a) {
                        const double x = p[0] * L[3 * a] + p[1] * L[3 * a + 1] + p[2] * L[3 * a + 2] + t[a];
                        qa[a] = std::abs(x - c[a]) - e[a];
                    }
                }
                const double mx = npmax(qa[0], 0.0), my = npmax(qa[1], 0.0), mz = npmax(qa[2], 0.0);
                const double outside = std::sqrt(mx * mx + my * my + mz * mz);
                const double inside = npmin(npmax(npmax(qa[0], qa[1]), qa[2]), 0.0);
                f[l * 512 + s] = outside + inside;
            }
        }
    }
    return out;
}


// The exact distance from voxels outside both a level set's interior A and a world box B to
// A & B, where a closest point is found (clip.py's _outside_box_cut, candidate by candidate,
// in the same float64 operations and order as its NumPy): on the surface inside the box
// (x - phi n), on a box face inside the surface (the box point nearest x), or on the rim where
// a face beyond which x lies cuts the surface (Chopp's closest-point iteration in the face's
// plane: D. L. Chopp, SIAM J. Sci. Comput. 23(1), 2001). ijk (M, 3) int64 voxels, phi (M,)
// their values; the grid's tables as Grid.search_tables gives them; linear (3, 3),
// translation (3) index-to-world, inv (4, 4) its inverse; lo, hi (3) the box; h the voxel
// size; iterations the rim search's cap. Returns best (M,) float64, the nearest candidate
// (+inf where none was found), and rim (M,) bool, where the rims were searched (neither of
// the first two candidates held).
template <typename T>
static nb::tuple box_cut_distance(
        In<int64_t> ijk, In<double> phi, In<int64_t> keys, In<T> values, In<int64_t> t1k, In<double> t1v,
        In<int64_t> t2k, In<double> t2v, In<int64_t> t3k, In<double> t3v, double background, In<double> linear,
        In<double> translation, In<double> inv, In<double> lo_a, In<double> hi_a, double h, int64_t iterations) {
    const int64_t M = int64_t(phi.size());
    if (int64_t(ijk.size()) != 3 * M || values.size() != keys.size() * 512 || linear.size() != 9
        || translation.size() != 3 || inv.size() != 16 || lo_a.size() != 3 || hi_a.size() != 3
        || t1v.size() != t1k.size() || t2v.size() != t2k.size() || t3v.size() != t3k.size())
        throw std::invalid_argument("box_cut_distance: bad shapes");
    const GridView<T> g{keys.data(), int64_t(keys.shape(0)), values.data(),
                        t1k.data(), int64_t(t1k.shape(0)), t1v.data(),
                        t2k.data(), int64_t(t2k.shape(0)), t2v.data(),
                        t3k.data(), int64_t(t3k.shape(0)), t3v.data(), background};
    double L[9], t[3], Iv[16], lo[3], hi[3], c[3], e[3];
    for (int i = 0; i < 9; ++i) L[i] = linear.data()[i];
    for (int i = 0; i < 16; ++i) Iv[i] = inv.data()[i];
    for (int a = 0; a < 3; ++a) {
        t[a] = translation.data()[a];
        lo[a] = lo_a.data()[a];
        hi[a] = hi_a.data()[a];
        c[a] = 0.5 * (lo[a] + hi[a]);
        e[a] = 0.5 * (hi[a] - lo[a]);
    }
    const int64_t *ip = ijk.data();
    const double *ph = phi.data();
    auto out = new_array<double>({size_t(M)});
    auto rim = new_array<bool>({size_t(M)});
    double *best_out = out.data();
    bool *rim_out = rim.data();
    auto npmax = [](double a, double b) { return a >= b ? a : b; };
    auto npmin = [](double a, double b) { return a <= b ? a : b; };
    auto clipv = [&](double x, double a, double b) { return npmin(npmax(x, a), b); };
    // Block codes (GridView::block_code) of the blocks a voxel's samples touch, cached by
    // the parity of their coordinates: any 2x2x2 blocks (all a trilinear stencil, or the
    // seven samples of a value and its central differences, can reach) fill distinct slots,
    // and a rim search's point moves at most half a voxel a step.
    // A block without a leaf holds one value (its tile's or the background: tiles cover
    // whole blocks), kept beside its code.
    struct BlockCache {
        int64_t key[8];
        int64_t code[8];
        double value[8];
    };
    auto block_slot = [&g](BlockCache &bc, int64_t bx, int64_t by, int64_t bz) {
        const int slot = int((bx & 1) | ((by & 1) << 1) | ((bz & 1) << 2));
        const int64_t k = pack_key(bx, by, bz);
        if (bc.key[slot] != k) {
            bc.key[slot] = k;
            const int64_t c = g.block_code(bx, by, bz);
            bc.code[slot] = c;
            if (c < 0) bc.value[slot] = g.constant(c, bx << 3, by << 3, bz << 3);
        }
        return slot;
    };
    // Grid.sample_index: trilinear at an index point (NaN where it is not finite), the same
    // stencil and corner values as GridView::value.
    auto sample_index = [&](BlockCache &bc, const double *u) {
        if (!(std::isfinite(u[0]) && std::isfinite(u[1]) && std::isfinite(u[2]))) return double(NAN);
        const double fx = std::floor(u[0]), fy = std::floor(u[1]), fz = std::floor(u[2]);
        const int64_t i0 = int64_t(fx), j0 = int64_t(fy), k0 = int64_t(fz);
        auto corner = [&](int64_t i, int64_t j, int64_t k) {
            const int slot = block_slot(bc, i >> 3, j >> 3, k >> 3);
            const int64_t c = bc.code[slot];
            return c >= 0 ? g.leaf(c, i, j, k) : bc.value[slot];
        };
        return trilinear_stencil(corner, i0, j0, k0, u[0] - fx, u[1] - fy, u[2] - fz);
    };
    // Transform.world_to_index: p @ inv[:3, :3].T + inv[:3, 3].
    auto to_index = [&](const double *x, double *u) {
        for (int a = 0; a < 3; ++a) u[a] = x[0] * Iv[4 * a] + x[1] * Iv[4 * a + 1] + x[2] * Iv[4 * a + 2] + Iv[4 * a + 3];
    };
    auto sample_world = [&](BlockCache &bc, const double *x) {
        double u[3];
        to_index(x, u);
        return sample_index(bc, u);
    };
    // Grid.gradient: central differences one voxel either side along each index axis, to
    // world by the chain rule (g @ inv[:3, :3]).
    auto gradient = [&](BlockCache &bc, const double *x, double *gw) {
        double u[3], gi[3];
        to_index(x, u);
        for (int a = 0; a < 3; ++a) {
            double up[3] = {u[0], u[1], u[2]}, dn[3] = {u[0], u[1], u[2]};
            up[a] = u[a] + 1.0;
            dn[a] = u[a] - 1.0;
            gi[a] = 0.5 * (sample_index(bc, up) - sample_index(bc, dn));
        }
        for (int j = 0; j < 3; ++j) gw[j] = gi[0] * Iv[j] + gi[1] * Iv[4 + j] + gi[2] * Iv[8 + j];
    };
    {
        nb::gil_scoped_release release;
#pragma omp parallel for schedule(dynamic, 64)
        for (int64_t m = 0; m < M; ++m) {
            BlockCache bc;
            for (int k = 0; k < 8; ++k) bc.key[k] = -1;  // no packed key is negative
            double x[3];
            for (int a = 0; a < 3; ++a) {
                const double p0 = double(ip[3 * m]), p1 = double(ip[3 * m + 1]), p2 = double(ip[3 * m + 2]);
                x[a] = p0 * L[3 * a] + p1 * L[3 * a + 1] + p2 * L[3 * a + 2] + t[a];
            }
            double best = INFINITY;
            // On the surface, inside the box.
            {
                double gw[3];
                gradient(bc, x, gw);
                const double n = std::sqrt(gw[0] * gw[0] + gw[1] * gw[1] + gw[2] * gw[2]);
                double ca[3];
                bool finite = true;
                for (int a = 0; a < 3; ++a) {
                    const double na = n > 0 ? gw[a] / n : double(NAN);
                    ca[a] = x[a] - ph[m] * na;
                    finite &= bool(std::isfinite(ca[a]));
                }
                if (finite) {
                    double q[3];
                    for (int a = 0; a < 3; ++a) q[a] = std::abs(ca[a] - c[a]) - e[a];
                    const double mx = npmax(q[0], 0.0), my = npmax(q[1], 0.0), mz = npmax(q[2], 0.0);
                    const double f = std::sqrt(mx * mx + my * my + mz * mz) + npmin(npmax(npmax(q[0], q[1]), q[2]), 0.0);
                    if (f <= 1e-9 * h) best = ph[m];
                }
            }
            // On a face (or edge, corner) of the box, inside the surface.
            {
                double cb[3];
                for (int a = 0; a < 3; ++a) cb[a] = clipv(x[a], lo[a], hi[a]);
                if (sample_world(bc, cb) <= 0.0) {
                    const double d0 = x[0] - cb[0], d1 = x[1] - cb[1], d2 = x[2] - cb[2];
                    best = npmin(best, std::sqrt(d0 * d0 + d1 * d1 + d2 * d2));
                }
            }
            // On the rim of each face the voxel lies beyond, where neither candidate holds.
            rim_out[m] = !std::isfinite(best);
            if (rim_out[m]) {
                for (int axis = 0; axis < 3; ++axis) {
                    const int o0 = axis == 0 ? 1 : 0, o1 = axis == 2 ? 1 : 2;
                    for (int side = 0; side < 2; ++side) {
                        const double plane = side ? hi[axis] : lo[axis];
                        if (!(side ? x[axis] > hi[axis] : x[axis] < lo[axis])) continue;
                        double q[3] = {x[0], x[1], x[2]};
                        q[axis] = plane;
                        q[o0] = clipv(q[o0], lo[o0], hi[o0]);
                        q[o1] = clipv(q[o1], lo[o1], hi[o1]);
                        for (int64_t it = 0; it < iterations; ++it) {
                            const double fp = sample_world(bc, q);
                            double gr[3];
                            gradient(bc, q, gr);
                            gr[axis] = 0.0;
                            double g2 = gr[0] * gr[0] + gr[1] * gr[1] + gr[2] * gr[2];
                            const bool good = g2 > 0;
                            if (!good) g2 = 1.0;
                            double onto[3], tg[3] = {0.0, 0.0, 0.0};
                            const double s_onto = -(fp / g2);
                            for (int a = 0; a < 3; ++a) onto[a] = s_onto * gr[a];
                            tg[o0] = -gr[o1];
                            tg[o1] = gr[o0];
                            const double rg = std::sqrt(g2);
                            for (int a = 0; a < 3; ++a) tg[a] /= rg;
                            const double r0 = x[0] - q[0], r1 = x[1] - q[1], r2 = x[2] - q[2];
                            const double along = r0 * tg[0] + r1 * tg[1] + r2 * tg[2];
                            double step[3];
                            for (int a = 0; a < 3; ++a) step[a] = onto[a] + along * tg[a];
                            const double size = std::sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2]);
                            const double scale = npmin(1.0, 0.5 * h / npmax(size, 1e-300));
                            for (int a = 0; a < 3; ++a) step[a] *= scale;
                            if (good)
                                for (int a = 0; a < 3; ++a) q[a] = q[a] + step[a];
                            q[o0] = clipv(q[o0], lo[o0], hi[o0]);
                            q[o1] = clipv(q[o1], lo[o1], hi[o1]);
                            if (!(good && size >= 1e-6 * h)) break;
                        }
                        if (std::abs(sample_world(bc, q)) < 1e-4 * h) {
                            const double d0 = x[0] - q[0], d1 = x[1] - q[1], d2 = x[2] - q[2];
                            best = npmin(best, std::sqrt(d0 * d0 + d1 * d1 + d2 * d2));
                        }
                    }
                }
            }
            best_out[m] = best;
        }
    }
    return nb::make_tuple(out, rim);
}

// The closed cut's pass over the leaves a box cuts (clip.py's _clip): u = max(phi, f) with f
// the box's signed distance (box_sdf_leaves' arithmetic), the new value where |u| < bg
// (active) else +-bg by u's sign, in the grid's type; and the voxels outside both the
// surface and the box with u inside the band (the wedge near the rims, where max is only a
// lower bound), with their phi and u in float64, for the exact pass. values (P*512) of T.
template <typename T>
static nb::tuple closed_cut_leaves(In<T> values, In<int64_t> origins, In<double> linear, In<double> translation,
                                   In<double> lo, In<double> hi, double bg) {
    const int64_t P = int64_t(origins.size()) / 3;
    if (int64_t(values.size()) != P * 512) throw std::invalid_argument("closed_cut_leaves: bad shapes");
    auto f_arr = box_sdf_leaves(origins, linear, translation, lo, hi);
    const double *f = f_arr.data();
    const T *v = values.data();
    auto out = new_array<T>({size_t(P * 512)});
    auto act = new_array<bool>({size_t(P * 512)});
    T *o = out.data();
    bool *a = act.data();
    std::vector<int64_t> wedge;
    {
        nb::gil_scoped_release release;
        // np.maximum(v, f): v unless f is strictly greater (both finite here).
        auto npmax = [](double x, double y) { return x >= y ? x : y; };
#pragma omp parallel for schedule(static)
        for (int64_t s = 0; s < P * 512; ++s) {
            const double u = npmax(double(v[s]), f[s]);
            const bool in = std::abs(u) < bg;
            a[s] = in;
            o[s] = T(in ? u : std::copysign(bg, u));
        }
        for (int64_t s = 0; s < P * 512; ++s) {
            const double x = double(v[s]);
            if (x > 0 && f[s] > 0 && npmax(x, f[s]) < bg) wedge.push_back(s);
        }
    }
    auto w = new_array<int64_t>({wedge.size()});
    auto wv = new_array<double>({wedge.size()});
    auto wu = new_array<double>({wedge.size()});
    for (size_t k = 0; k < wedge.size(); ++k) {
        const int64_t s = wedge[k];
        w.data()[k] = s;
        wv.data()[k] = double(v[s]);
        wu.data()[k] = (double(v[s]) >= f[s] ? double(v[s]) : f[s]);
    }
    return nb::make_tuple(out, act, w, wv, wu);
}

}  // namespace distmap::levelset

NB_MODULE(_ops_native, m) {
    using namespace nanobind::literals;
    using namespace distmap::levelset;
    m.doc() = "Compiled per-voxel passes of distmap.levelset.fog, segment and clip.";
    m.def("fog_leaves", &fog_leaves<float>, "values"_a.noconvert(), "weight"_a, "clamp"_a);
    m.def("fog_leaves", &fog_leaves<double>, "values"_a.noconvert(), "weight"_a, "clamp"_a,
          "Density, active mask and kept leaves of sdfToFogVolume's leaf pass.");
    m.def("interior_components", &interior_components<float>, "keys"_a, "origins"_a, "values"_a.noconvert(),
          "tile_origins"_a, "tile_levels"_a, "tile_values"_a);
    m.def("interior_components", &interior_components<double>, "keys"_a, "origins"_a, "values"_a.noconvert(),
          "tile_origins"_a, "tile_levels"_a, "tile_values"_a,
          "Connected pieces of a level set's interior: (comp, tile_comp, n, size, lo, hi, pairs).");
    m.def("box_cut_distance", &box_cut_distance<float>, "ijk"_a, "phi"_a, "keys"_a, "values"_a.noconvert(), "t1k"_a,
          "t1v"_a, "t2k"_a, "t2v"_a, "t3k"_a, "t3v"_a, "background"_a, "linear"_a, "translation"_a, "inv"_a, "lo"_a,
          "hi"_a, "h"_a, "iterations"_a);
    m.def("box_cut_distance", &box_cut_distance<double>, "ijk"_a, "phi"_a, "keys"_a, "values"_a.noconvert(), "t1k"_a,
          "t1v"_a, "t2k"_a, "t2v"_a, "t3k"_a, "t3v"_a, "background"_a, "linear"_a, "translation"_a, "inv"_a, "lo"_a,
          "hi"_a, "h"_a, "iterations"_a,
          "Distance from voxels outside a level set and a box to their intersection; +inf where not found.");
    m.def("closed_cut_leaves", &closed_cut_leaves<float>, "values"_a.noconvert(), "origins"_a, "linear"_a,
          "translation"_a, "lo"_a, "hi"_a, "bg"_a);
    m.def("closed_cut_leaves", &closed_cut_leaves<double>, "values"_a.noconvert(), "origins"_a, "linear"_a,
          "translation"_a, "lo"_a, "hi"_a, "bg"_a,
          "The closed box cut over the leaves it crosses: (values, active, wedge, wedge phi, wedge u).");
    m.def("box_sdf_leaves", &box_sdf_leaves, "origins"_a, "linear"_a, "translation"_a, "lo"_a, "hi"_a,
          "Signed distance to a world box at every voxel of the leaves at origins; (P*512,) float64.");
}
