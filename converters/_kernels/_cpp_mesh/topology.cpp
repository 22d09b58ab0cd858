// Hash-table kernels for mesh topology: welding, edge tables, pieces, duplicates, key
// grouping (open addressing with linear probing, Knuth TAOCP vol. 3, 6.4, algorithm L).
// Every id is numbered in order of first occurrence. See converters/_kernels/topology.py.
#include <nanobind/stl/tuple.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <numeric>

#include "common.h"

namespace distmap::mesh {

static int64_t capacity(int64_t n) {
    int64_t cap = 16;
    while (cap < 2 * n) cap *= 2;
    return cap;
}

constexpr uint64_t MIX = 0x9E3779B97F4A7C15ull;  // 2^64 / golden ratio (Fibonacci hashing)

static inline int64_t hash3(int64_t a, int64_t b, int64_t c, int64_t mask) {
    uint64_t h = uint64_t(a) * MIX;
    h = (h ^ (h >> 29) ^ uint64_t(b)) * MIX;
    h = (h ^ (h >> 29) ^ uint64_t(c)) * MIX;
    return int64_t((h ^ (h >> 32)) & uint64_t(mask));
}

static auto weld(In<int64_t> bits_a) {
    need(bits_a, "bits", {-1, 3});
    int64_t n = bits_a.shape(0);
    const int64_t *bits = bits_a.data();
    auto ids = new_array<int64_t>({size_t(n)});
    int64_t *id = ids.data();
    std::vector<int64_t> first(n);
    int64_t nu = 0;
    {
        nb::gil_scoped_release release;
        int64_t cap = capacity(n), mask = cap - 1;
        std::vector<int64_t> table(cap, -1);
        for (int64_t i = 0; i < n; ++i) {
            int64_t a = bits[3 * i], b = bits[3 * i + 1], c = bits[3 * i + 2];
            int64_t h = hash3(a, b, c, mask);
            while (true) {
                int64_t j = table[h];
                if (j < 0) {
                    table[h] = i;
                    id[i] = nu;
                    first[nu++] = i;
                    break;
                }
                if (bits[3 * j] == a && bits[3 * j + 1] == b && bits[3 * j + 2] == c) {
                    id[i] = id[j];
                    break;
                }
                h = (h + 1) & mask;
            }
        }
    }
    first.resize(nu);
    return std::make_tuple(ids, to_array(first, {size_t(nu)}));
}

static auto edge_table(In<int64_t> ids_a, In<bool> keep_a) {
    need(ids_a, "ids", {-1, 3});
    int64_t f = ids_a.shape(0);
    need(keep_a, "keep", {f});
    const int64_t *ids = ids_a.data();
    const bool *keep = keep_a.data();
    for (int64_t i = 0; i < 3 * f; ++i)
        if (ids[i] < 0) throw std::invalid_argument("ids: negative vertex id");
    auto edge_of_a = new_array<int64_t>({size_t(f), 3});
    int64_t *edge_of = edge_of_a.data();
    std::vector<int64_t> ends, fwd, bwd;
    int64_t ne = 0;
    {
        nb::gil_scoped_release release;
        int64_t n = 0;
        for (int64_t i = 0; i < 3 * f; ++i) n = std::max(n, ids[i] + 1);
        std::vector<int64_t> start(n + 1, 0);
        for (int64_t t = 0; t < f; ++t)
            if (keep[t])
                for (int e = 0; e < 3; ++e) start[std::min(ids[3 * t + e], ids[3 * t + (e + 1) % 3]) + 1] += 1;
        for (int64_t i = 0; i < n; ++i) start[i + 1] += start[i];
        std::vector<int64_t> fill(start.begin(), start.begin() + n);
        std::vector<int64_t> slot(start[n]);  // corner index 3 t + e, bucketed by lo
        for (int64_t t = 0; t < f; ++t)
            if (keep[t])
                for (int e = 0; e < 3; ++e) {
                    int64_t lo = std::min(ids[3 * t + e], ids[3 * t + (e + 1) % 3]);
                    slot[fill[lo]++] = 3 * t + e;
                }
        std::fill(edge_of, edge_of + 3 * f, int64_t(-1));
        ends.resize(2 * start[n]);
        fwd.assign(start[n], 0);
        bwd.assign(start[n], 0);
        for (int64_t lo = 0; lo < n; ++lo) {
            int64_t first = ne;
            for (int64_t q = start[lo]; q < start[lo + 1]; ++q) {
                int64_t t = slot[q] / 3, e = slot[q] % 3;
                int64_t u = ids[3 * t + e], v = ids[3 * t + (e + 1) % 3];
                int64_t hi = std::max(u, v);
                int64_t j = first;
                while (j < ne && ends[2 * j + 1] != hi) ++j;
                if (j == ne) {
                    ends[2 * ne] = lo;
                    ends[2 * ne + 1] = hi;
                    ++ne;
                }
                edge_of[3 * t + e] = j;
                if (u < v)
                    fwd[j] += 1;
                else
                    bwd[j] += 1;
            }
        }
    }
    ends.resize(2 * ne);
    fwd.resize(ne);
    bwd.resize(ne);
    return std::make_tuple(edge_of_a, to_array(ends, {size_t(ne), 2}), to_array(fwd, {size_t(ne)}),
                           to_array(bwd, {size_t(ne)}));
}

static auto face_geometry(In<double> vertices, In<int64_t> faces) {
    need(vertices, "vertices", {-1, 3});
    need(faces, "faces", {-1, 3});
    int64_t f = faces.shape(0), nv = vertices.shape(0);
    const double *V = vertices.data();
    const int64_t *F = faces.data();
    for (int64_t i = 0; i < 3 * f; ++i)
        if (F[i] < 0 || F[i] >= nv) throw std::invalid_argument("faces: vertex index out of range");
    auto unit = new_array<double>({size_t(f), 3});
    auto area = new_array<double>({size_t(f)});
    double *U = unit.data(), *A = area.data();
    double total = 0.0;
    {
        nb::gil_scoped_release release;
        std::vector<double> vol(f);
#pragma omp parallel for if(f > 4096) schedule(static)
        for (int64_t t = 0; t < f; ++t) {
            const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *c = V + 3 * F[3 * t + 2];
            double e1x = b[0] - a[0], e1y = b[1] - a[1], e1z = b[2] - a[2];
            double e2x = c[0] - a[0], e2y = c[1] - a[1], e2z = c[2] - a[2];
            double nx = e1y * e2z - e1z * e2y;
            double ny = e1z * e2x - e1x * e2z;
            double nz = e1x * e2y - e1y * e2x;
            double ln = std::sqrt(nx * nx + ny * ny + nz * nz);
            U[3 * t] = U[3 * t + 1] = U[3 * t + 2] = 0.0;
            if (ln > 0.0) {
                U[3 * t] = nx / ln;
                U[3 * t + 1] = ny / ln;
                U[3 * t + 2] = nz / ln;
            }
            A[t] = 0.5 * ln;
            vol[t] = (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2]) +
                      a[2] * (b[0] * c[1] - b[1] * c[0]));
        }
        // One running sum in face order: deterministic for any thread count (numba's
        // parfor split this sum over its threads, so its last bits varied with them).
        for (int64_t t = 0; t < f; ++t) total += vol[t];
    }
    return std::make_tuple(unit, area, total / 6.0);
}

static inline int64_t find(std::vector<int64_t> &parent, int64_t x) {
    int64_t root = x;
    while (parent[root] != root) root = parent[root];
    while (parent[x] != root) {  // path compression
        int64_t nxt = parent[x];
        parent[x] = root;
        x = nxt;
    }
    return root;
}

static int64_t count_pieces(In<int64_t> ids_a, int64_t n_ids) {
    need(ids_a, "ids", {-1, 3});
    int64_t f = ids_a.shape(0);
    const int64_t *ids = ids_a.data();
    for (int64_t i = 0; i < 3 * f; ++i)
        if (ids[i] < 0 || ids[i] >= n_ids) throw std::invalid_argument("ids: vertex id out of range");
    nb::gil_scoped_release release;
    std::vector<int64_t> parent(n_ids);
    std::iota(parent.begin(), parent.end(), 0);
    std::vector<char> used(n_ids, 0);
    for (int64_t t = 0; t < f; ++t) {
        int64_t a = find(parent, ids[3 * t]);
        used[ids[3 * t]] = 1;
        for (int c = 1; c < 3; ++c) {
            used[ids[3 * t + c]] = 1;
            int64_t b = find(parent, ids[3 * t + c]);
            if (a != b) {
                if (a < b)
                    parent[b] = a;
                else {
                    parent[a] = b;
                    a = b;
                }
            }
        }
    }
    int64_t pieces = 0;
    for (int64_t i = 0; i < n_ids; ++i)
        if (used[i] && find(parent, i) == i) ++pieces;
    return pieces;
}

static int64_t duplicate_faces(In<int64_t> ids_a, In<bool> keep_a) {
    need(ids_a, "ids", {-1, 3});
    int64_t f = ids_a.shape(0);
    need(keep_a, "keep", {f});
    const int64_t *ids = ids_a.data();
    const bool *keep = keep_a.data();
    nb::gil_scoped_release release;
    int64_t cap = capacity(f), mask = cap - 1;
    std::vector<int64_t> table(cap, -1), key(3 * f);
    int64_t dup = 0;
    for (int64_t t = 0; t < f; ++t) {
        if (!keep[t]) continue;
        int64_t a = ids[3 * t], b = ids[3 * t + 1], c = ids[3 * t + 2];
        if (a > b) std::swap(a, b);
        if (b > c) std::swap(b, c);
        if (a > b) std::swap(a, b);
        key[3 * t] = a;
        key[3 * t + 1] = b;
        key[3 * t + 2] = c;
        int64_t h = hash3(a, b, c, mask);
        while (true) {
            int64_t j = table[h];
            if (j < 0) {
                table[h] = t;
                break;
            }
            if (key[3 * j] == a && key[3 * j + 1] == b && key[3 * j + 2] == c) {
                ++dup;
                break;
            }
            h = (h + 1) & mask;
        }
    }
    return dup;
}

static auto group_by_key(In<int64_t> keys_a) {
    need(keys_a, "keys", {-1});
    int64_t n = keys_a.shape(0);
    const int64_t *keys = keys_a.data();
    auto order_a = new_array<int64_t>({size_t(n)});
    int64_t *order = order_a.data();
    std::vector<int64_t> uk_sorted, starts;
    {
        nb::gil_scoped_release release;
        int64_t cap = capacity(n), mask = cap - 1;
        std::vector<int64_t> table(cap, -1), first_of(n), gid(n);
        int64_t nu = 0;
        for (int64_t i = 0; i < n; ++i) {
            int64_t k = keys[i];
            int64_t h = hash3(k, 0, 0, mask);
            while (true) {
                int64_t j = table[h];
                if (j < 0) {
                    table[h] = nu;
                    first_of[nu] = i;
                    gid[i] = nu++;
                    break;
                }
                if (keys[first_of[j]] == k) {
                    gid[i] = j;
                    break;
                }
                h = (h + 1) & mask;
            }
        }
        std::vector<int64_t> uk(nu), rank_order(nu), rank(nu);
        for (int64_t u = 0; u < nu; ++u) uk[u] = keys[first_of[u]];
        std::iota(rank_order.begin(), rank_order.end(), 0);
        std::sort(rank_order.begin(), rank_order.end(), [&](int64_t x, int64_t y) { return uk[x] < uk[y]; });
        for (int64_t r = 0; r < nu; ++r) rank[rank_order[r]] = r;
        starts.assign(nu + 1, 0);
        for (int64_t i = 0; i < n; ++i) starts[rank[gid[i]] + 1] += 1;
        for (int64_t r = 0; r < nu; ++r) starts[r + 1] += starts[r];
        std::vector<int64_t> fill(starts.begin(), starts.begin() + nu);
        for (int64_t i = 0; i < n; ++i) order[fill[rank[gid[i]]]++] = i;
        uk_sorted.resize(nu);
        for (int64_t r = 0; r < nu; ++r) uk_sorted[r] = uk[rank_order[r]];
    }
    size_t nu = uk_sorted.size();
    return std::make_tuple(to_array(uk_sorted, {nu}), to_array(starts, {nu + 1}), order_a);
}

static nb::ndarray<nb::numpy, double> triangle_corners(In<double> vertices, In<int64_t> faces, double h) {
    need(vertices, "vertices", {-1, 3});
    need(faces, "faces", {-1, 3});
    int64_t f = faces.shape(0), nv = vertices.shape(0);
    const double *V = vertices.data();
    const int64_t *F = faces.data();
    for (int64_t i = 0; i < 3 * f; ++i)
        if (F[i] < 0 || F[i] >= nv) throw std::invalid_argument("faces: vertex index out of range");
    auto out = new_array<double>({size_t(f), 9});
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 16384) schedule(static)
        for (int64_t t = 0; t < f; ++t)
            for (int c = 0; c < 3; ++c)
                for (int a = 0; a < 3; ++a) o[9 * t + 3 * c + a] = V[3 * F[3 * t + c] + a] / h;
    }
    return out;
}

static nb::ndarray<nb::numpy, double> centroids(In<double> vertices, In<int64_t> faces) {
    need(vertices, "vertices", {-1, 3});
    need(faces, "faces", {-1, 3});
    int64_t f = faces.shape(0), nv = vertices.shape(0);
    const double *V = vertices.data();
    const int64_t *F = faces.data();
    for (int64_t i = 0; i < 3 * f; ++i)
        if (F[i] < 0 || F[i] >= nv) throw std::invalid_argument("faces: vertex index out of range");
    auto out = new_array<double>({size_t(f), 3});
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 16384) schedule(static)
        for (int64_t t = 0; t < f; ++t)
            for (int a = 0; a < 3; ++a)
                o[3 * t + a] = (V[3 * F[3 * t] + a] + V[3 * F[3 * t + 1] + a] + V[3 * F[3 * t + 2] + a]) / 3.0;
    }
    return out;
}

// For each point, the nearest other point within its own radius (ties to the lowest
// index), or -1: a uniform grid of cells twice the largest radius, so every point within
// a radius lies in one of the 27 cells around a point's own, even after the rounding of
// the cell coordinates. Each point's search is independent: parallel over points.
static auto nearest_within(In<double> points_a, In<double> radius_a) {
    need(points_a, "points", {-1, 3});
    int64_t n = points_a.shape(0);
    need(radius_a, "radius", {n});
    const double *P = points_a.data(), *R = radius_a.data();
    double rmax = 0.0;
    for (int64_t i = 0; i < n; ++i) {
        if (!(R[i] >= 0.0) || !std::isfinite(R[i])) throw std::invalid_argument("radius: must be finite and >= 0");
        rmax = std::max(rmax, R[i]);
    }
    for (int64_t i = 0; i < 3 * n; ++i)
        if (!std::isfinite(P[i])) throw std::invalid_argument("points: must be finite");
    auto near_a = new_array<int64_t>({size_t(n)});
    int64_t *near = near_a.data();
    {
        nb::gil_scoped_release release;
        double cell = rmax > 0.0 ? 2.0 * rmax : 1.0;
        // Cell coordinates, clamped where a radius is far below the coordinates' spacing
        // (there only coincident points are within it, and they share a cell).
        constexpr double LIM = 4.0e18;
        std::vector<std::array<int64_t, 3>> c(n);
        for (int64_t i = 0; i < n; ++i)
            for (int a = 0; a < 3; ++a) c[i][a] = int64_t(std::clamp(std::floor(P[3 * i + a] / cell), -LIM, LIM));
        std::vector<int64_t> order(n);
        std::iota(order.begin(), order.end(), int64_t(0));
        std::sort(order.begin(), order.end(), [&](int64_t x, int64_t y) { return c[x] < c[y] || (c[x] == c[y] && x < y); });
        std::vector<std::array<int64_t, 3>> sorted(n);
        for (int64_t r = 0; r < n; ++r) sorted[r] = c[order[r]];
#pragma omp parallel for if(n > 4096) schedule(static)
        for (int64_t i = 0; i < n; ++i) {
            int64_t best = -1;
            double best_d = 0.0;
            for (int dx = -1; dx <= 1; ++dx)
                for (int dy = -1; dy <= 1; ++dy)
                    for (int dz = -1; dz <= 1; ++dz) {
                        std::array<int64_t, 3> key = {c[i][0] + dx, c[i][1] + dy, c[i][2] + dz};
                        auto lo = std::lower_bound(sorted.begin(), sorted.end(), key);
                        for (auto it = lo; it != sorted.end() && *it == key; ++it) {
                            int64_t j = order[it - sorted.begin()];
                            if (j == i) continue;
                            double ex = P[3 * j] - P[3 * i], ey = P[3 * j + 1] - P[3 * i + 1],
                                   ez = P[3 * j + 2] - P[3 * i + 2];
                            double d = std::sqrt(ex * ex + ey * ey + ez * ez);
                            if (d > R[i]) continue;
                            if (best < 0 || d < best_d || (d == best_d && j < best)) {
                                best = j;
                                best_d = d;
                            }
                        }
                    }
            near[i] = best;
        }
    }
    return near_a;
}

void register_topology(nb::module_ &m) {
    m.def("weld", &weld, nb::arg("bits"));
    m.def("edge_table", &edge_table, nb::arg("ids"), nb::arg("keep"));
    m.def("face_geometry", &face_geometry, nb::arg("vertices"), nb::arg("faces"));
    m.def("count_pieces", &count_pieces, nb::arg("ids"), nb::arg("n_ids"));
    m.def("duplicate_faces", &duplicate_faces, nb::arg("ids"), nb::arg("keep"));
    m.def("group_by_key", &group_by_key, nb::arg("keys"));
    m.def("triangle_corners", &triangle_corners, nb::arg("vertices"), nb::arg("faces"), nb::arg("h"));
    m.def("centroids", &centroids, nb::arg("vertices"), nb::arg("faces"));
    m.def("nearest_within", &nearest_within, nb::arg("points"), nb::arg("radius"));
}

}  // namespace distmap::mesh
