// A bounding-volume hierarchy over triangles and the queries that walk it.
// See converters/_kernels/bvh.py for the design (Wald 2007 midpoint splits, children
// after their parent, best-first nearest queries, ray parity, self-intersection).
#include <nanobind/stl/tuple.h>

#include <numeric>

#include "common.h"
#include "geometry.h"
#include "tree.h"

namespace distmap::mesh {

constexpr int MAX_DEPTH = 60;

static auto build_bvh(In<double> lo_a, In<double> hi_a, int64_t leaf_size) {
    need(lo_a, "lo", {-1, 3});
    int64_t f = lo_a.shape(0);
    need(hi_a, "hi", {f, 3});
    const double *lo = lo_a.data(), *hi = hi_a.data();
    std::vector<double> node_lo, node_hi;
    std::vector<int32_t> child;
    std::vector<int64_t> start, count;
    std::vector<int32_t> order(f);
    int64_t nodes = 1;
    {
        nb::gil_scoped_release release;
        std::vector<double> cen(3 * f);
        for (int64_t i = 0; i < 3 * f; ++i) cen[i] = 0.5 * (lo[i] + hi[i]);
        std::iota(order.begin(), order.end(), 0);
        int64_t cap = 2 * f + 1;
        node_lo.assign(3 * cap, 0.0);
        node_hi.assign(3 * cap, 0.0);
        child.assign(cap, -1);
        start.assign(cap, 0);
        count.assign(cap, 0);
        struct Item {
            int64_t node, s, e, depth;
        };
        std::vector<Item> stack;
        stack.push_back({0, 0, f, 0});
        std::vector<double> keys;
        std::vector<int32_t> sub, idx;
        while (!stack.empty()) {
            Item it = stack.back();
            stack.pop_back();
            int64_t node = it.node, s = it.s, e = it.e;
            double bl[3] = {INF, INF, INF}, bh[3] = {-INF, -INF, -INF};
            double cl[3] = {INF, INF, INF}, ch[3] = {-INF, -INF, -INF};
            for (int64_t q = s; q < e; ++q) {
                int64_t t = order[q];
                for (int a = 0; a < 3; ++a) {
                    bl[a] = pmin(bl[a], lo[3 * t + a]);
                    bh[a] = pmax(bh[a], hi[3 * t + a]);
                    cl[a] = pmin(cl[a], cen[3 * t + a]);
                    ch[a] = pmax(ch[a], cen[3 * t + a]);
                }
            }
            for (int a = 0; a < 3; ++a) {
                node_lo[3 * node + a] = bl[a];
                node_hi[3 * node + a] = bh[a];
            }
            start[node] = s;
            count[node] = e - s;
            if (e - s <= leaf_size || it.depth >= MAX_DEPTH) continue;
            int axis = 0;
            double ext = ch[0] - cl[0];
            for (int a = 1; a < 3; ++a)
                if (ch[a] - cl[a] > ext) {
                    ext = ch[a] - cl[a];
                    axis = a;
                }
            if (!(ext > 0.0)) continue;  // every centroid coincides: one leaf
            double mid = 0.5 * (cl[axis] + ch[axis]);
            int64_t i = s, j = e - 1;
            while (i <= j) {
                if (cen[3 * order[i] + axis] < mid)
                    ++i;
                else {
                    std::swap(order[i], order[j]);
                    --j;
                }
            }
            int64_t m = i;
            if (m == s || m == e) {
                // All centroids on one side of the midpoint (rounding): sort and halve.
                // (A stable sort; numba's quicksort may order equal keys otherwise, which
                // changes only the tree's shape, never a query's answer beyond rounding.)
                sub.assign(order.begin() + s, order.begin() + e);
                idx.resize(e - s);
                std::iota(idx.begin(), idx.end(), 0);
                std::stable_sort(idx.begin(), idx.end(), [&](int32_t x, int32_t y) {
                    return cen[3 * sub[x] + axis] < cen[3 * sub[y] + axis];
                });
                for (int64_t q = 0; q < e - s; ++q) order[s + q] = sub[idx[q]];
                m = (s + e) / 2;
            }
            int64_t c = nodes;
            nodes += 2;
            child[node] = int32_t(c);
            stack.push_back({c, s, m, it.depth + 1});
            stack.push_back({c + 1, m, e, it.depth + 1});
        }
    }
    size_t M = size_t(nodes);
    auto a_lo = new_array<double>({M, 3});
    auto a_hi = new_array<double>({M, 3});
    auto a_child = new_array<int32_t>({M});
    auto a_start = new_array<int64_t>({M});
    auto a_count = new_array<int64_t>({M});
    std::copy(node_lo.begin(), node_lo.begin() + 3 * M, a_lo.data());
    std::copy(node_hi.begin(), node_hi.begin() + 3 * M, a_hi.data());
    std::copy(child.begin(), child.begin() + M, a_child.data());
    std::copy(start.begin(), start.begin() + M, a_start.data());
    std::copy(count.begin(), count.begin() + M, a_count.data());
    return std::make_tuple(a_lo, a_hi, a_child, a_start, a_count, to_array(order, {size_t(f)}));
}

// The tree's arrays, checked once per query.
static Tree tree_of(In<double> &node_lo, In<double> &node_hi, In<int32_t> &child, In<int64_t> &start,
                    In<int64_t> &count, In<int32_t> &order, int64_t f) {
    need(node_lo, "node_lo", {-1, 3});
    int64_t m = node_lo.shape(0);
    need(node_hi, "node_hi", {m, 3});
    need(child, "child", {m});
    need(start, "start", {m});
    need(count, "count", {m});
    need(order, "order", {f});
    return {node_lo.data(), node_hi.data(), child.data(), start.data(), count.data(), order.data()};
}

static inline double box_d2(double px, double py, double pz, const Tree &T, int64_t n) {
    const double *l = T.lo + 3 * n, *h = T.hi + 3 * n;
    double d = 0.0, v;
    v = l[0] - px;
    if (v > 0.0) d += v * v;
    v = px - h[0];
    if (v > 0.0) d += v * v;
    v = l[1] - py;
    if (v > 0.0) d += v * v;
    v = py - h[1];
    if (v > 0.0) d += v * v;
    v = l[2] - pz;
    if (v > 0.0) d += v * v;
    v = pz - h[2];
    if (v > 0.0) d += v * v;
    return d;
}

// The nearest triangle to a point below sqrt(best2): (squared distance, triangle), the
// lowest index among ties; (best2, -1) where none is nearer.
static inline std::pair<double, int32_t> nearest_in_tree(double px, double py, double pz, const Tree &T,
                                                         const double *TR, double best2, bool empty) {
    double best = best2;
    int32_t bt = -1;
    int64_t stack[STACK];
    int top = empty ? 0 : 1;
    stack[0] = 0;
    while (top > 0) {
        int64_t n = stack[--top];
        if (box_d2(px, py, pz, T, n) > best) continue;
        int64_t c = T.child[n];
        if (c < 0) {
            for (int64_t q = T.start[n]; q < T.start[n] + T.count[n]; ++q) {
                int32_t t = T.order[q];
                double d2 = closest_point_triangle(px, py, pz, TR + 9 * int64_t(t)).d2;
                if (d2 < best || (d2 == best && t < bt)) {
                    best = d2;
                    bt = t;
                }
            }
            continue;
        }
        // Visit the nearer child first: push it last.
        double da = box_d2(px, py, pz, T, c), db = box_d2(px, py, pz, T, c + 1);
        if (da <= db) {
            if (db <= best) stack[top++] = c + 1;
            if (da <= best) stack[top++] = c;
        } else {
            if (da <= best) stack[top++] = c;
            if (db <= best) stack[top++] = c + 1;
        }
    }
    return {best, bt};
}

// box_d2 from the nearest point of the box [l, h] (no larger than box_d2 from any point
// of it: each term is rounded from a smaller or equal difference).
static inline double boxes_d2(const double *bl, const double *bh, const Tree &T, int64_t n) {
    const double *l = T.lo + 3 * n, *h = T.hi + 3 * n;
    double d = 0.0, v;
    for (int a = 0; a < 3; ++a) {
        v = l[a] - bh[a];
        if (v > 0.0) d += v * v;
        v = bl[a] - h[a];
        if (v > 0.0) d += v * v;
    }
    return d;
}

// Whether nearest_in_tree from some point of the box [l, h] could reach a leaf with
// bound best2: if not, it finds no triangle from any point of the box.
static bool leaf_within(const double *bl, const double *bh, const Tree &T, double best2, bool empty) {
    int64_t stack[STACK];
    int top = empty ? 0 : 1;
    stack[0] = 0;
    while (top > 0) {
        int64_t n = stack[--top];
        if (boxes_d2(bl, bh, T, n) > best2) continue;
        int64_t c = T.child[n];
        if (c < 0) return true;
        stack[top++] = c;
        stack[top++] = c + 1;
    }
    return false;
}

static auto nearest_triangles(In<double> points, In<double> tris, In<double> node_lo, In<double> node_hi,
                              In<int32_t> child, In<int64_t> start, In<int64_t> count, In<int32_t> order,
                              double upper) {
    need(points, "points", {-1, 3});
    need(tris, "tris", {-1, 9});
    Tree T = tree_of(node_lo, node_hi, child, start, count, order, tris.shape(0));
    int64_t m = points.shape(0);
    auto out = new_array<double>({size_t(m)});
    auto tri = new_array<int32_t>({size_t(m)});
    const double *P = points.data(), *TR = tris.data();
    double *od = out.data();
    int32_t *ot = tri.data();
    double u2 = upper * upper;
    bool empty = node_lo.shape(0) == 0;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 64) schedule(dynamic, 64)
        for (int64_t p = 0; p < m; ++p) {
            auto [best, bt] = nearest_in_tree(P[3 * p], P[3 * p + 1], P[3 * p + 2], T, TR, u2, empty);
            od[p] = best;
            ot[p] = bt;
        }
    }
    return std::make_tuple(out, tri);
}

// In place, for the band voxels whose nearest triangle is `first` or beyond (a hole cap):
// their nearest of the triangles the tree holds, below `upper` (the distance then, else
// inf; the triangle, else -1). The voxel-by-voxel nearest_triangles at the voxel centres,
// without their (M, 3) points and index arrays. Returns the number of voxels redone.
static int64_t renearest_band(Out<double> dist, Out<int32_t> nearest, In<int64_t> block_origins, int64_t first,
                              In<double> tris, In<double> node_lo, In<double> node_hi, In<int32_t> child,
                              In<int64_t> start, In<int64_t> count, In<int32_t> order, double upper) {
    need(block_origins, "block_origins", {-1, 3});
    int64_t n = block_origins.shape(0);
    need(dist, "dist", {n, 512});
    need(nearest, "nearest", {n, 512});
    need(tris, "tris", {-1, 9});
    Tree T = tree_of(node_lo, node_hi, child, start, count, order, tris.shape(0));
    double *D = dist.data();
    int32_t *NR = nearest.data();
    const int64_t *BO = block_origins.data();
    const double *TR = tris.data();
    double u2 = upper * upper;
    bool empty = node_lo.shape(0) == 0;
    int64_t redone = 0;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 8) schedule(dynamic, 4) reduction(+ : redone)
        for (int64_t b = 0; b < n; ++b) {
            int64_t todo = 0;
            for (int off = 0; off < 512; ++off) todo += NR[512 * b + off] >= first;
            if (todo == 0) continue;
            // Most voxels nearest to a cap lie over its middle, beyond the width of every
            // face: a block whose box no leaf reaches gets what each query would give.
            const double bl[3] = {double(BO[3 * b]), double(BO[3 * b + 1]), double(BO[3 * b + 2])};
            const double bh[3] = {bl[0] + 7.0, bl[1] + 7.0, bl[2] + 7.0};
            if (!leaf_within(bl, bh, T, u2, empty)) {
                for (int off = 0; off < 512; ++off) {
                    int64_t i = 512 * b + off;
                    if (NR[i] < first) continue;
                    D[i] = INF;
                    NR[i] = -1;
                }
                redone += todo;
                continue;
            }
            for (int off = 0; off < 512; ++off) {
                int64_t i = 512 * b + off;
                if (NR[i] < first) continue;
                double px = double(BO[3 * b] + (off >> 6)), py = double(BO[3 * b + 1] + ((off >> 3) & 7)),
                       pz = double(BO[3 * b + 2] + (off & 7));
                auto [best, bt] = nearest_in_tree(px, py, pz, T, TR, u2, empty);
                D[i] = bt >= 0 ? std::sqrt(best) : INF;
                NR[i] = bt;
                ++redone;
            }
        }
    }
    return redone;
}

// Slab test for a ray o + s d (s >= 0) given 1/d.
static inline bool ray_box(double ox, double oy, double oz, double ix, double iy, double iz, const Tree &T,
                           int64_t n) {
    double t0 = 0.0, t1 = INF;
    const double o[3] = {ox, oy, oz}, inv[3] = {ix, iy, iz};
    for (int a = 0; a < 3; ++a) {
        double ta = (T.lo[3 * n + a] - o[a]) * inv[a];
        double tb = (T.hi[3 * n + a] - o[a]) * inv[a];
        if (ta > tb) std::swap(ta, tb);
        // NaN (0 * inf) means the ray runs inside the slab's plane: keep it.
        if (ta > t0) t0 = ta;
        if (tb < t1) t1 = tb;
        if (t0 > t1) return false;
    }
    return true;
}

static nb::ndarray<nb::numpy, int32_t> ray_parity_votes(In<double> points, In<double> directions, In<double> tris,
                                                        In<double> node_lo, In<double> node_hi, In<int32_t> child,
                                                        In<int64_t> start, In<int64_t> count, In<int32_t> order) {
    need(points, "points", {-1, 3});
    need(directions, "directions", {-1, 3});
    need(tris, "tris", {-1, 9});
    Tree T = tree_of(node_lo, node_hi, child, start, count, order, tris.shape(0));
    int64_t m = points.shape(0), r = directions.shape(0);
    auto out = new_array<int32_t>({size_t(m)});
    const double *P = points.data(), *DIR = directions.data(), *TR = tris.data();
    int32_t *o = out.data();
    bool empty = node_lo.shape(0) == 0;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m * r > 64) schedule(dynamic, 16)
        for (int64_t p = 0; p < m; ++p) {
            double ox = P[3 * p], oy = P[3 * p + 1], oz = P[3 * p + 2];
            int32_t votes = 0;
            int64_t stack[STACK];
            for (int64_t ray = 0; ray < r; ++ray) {
                double dx = DIR[3 * ray], dy = DIR[3 * ray + 1], dz = DIR[3 * ray + 2];
                double ix = dx != 0.0 ? 1.0 / dx : INF;
                double iy = dy != 0.0 ? 1.0 / dy : INF;
                double iz = dz != 0.0 ? 1.0 / dz : INF;
                int hits = 0;
                int top = empty ? 0 : 1;
                stack[0] = 0;
                while (top > 0) {
                    int64_t n = stack[--top];
                    if (!ray_box(ox, oy, oz, ix, iy, iz, T, n)) continue;
                    int64_t c = T.child[n];
                    if (c < 0) {
                        for (int64_t q = T.start[n]; q < T.start[n] + T.count[n]; ++q)
                            if (crossing(ox, oy, oz, dx, dy, dz, TR + 9 * int64_t(T.order[q])) > 0.0) ++hits;
                        continue;
                    }
                    stack[top] = c;
                    stack[top + 1] = c + 1;
                    top += 2;
                }
                votes += hits & 1;
            }
            o[p] = votes;
        }
    }
    return out;
}

// Does an edge of a not touching a vertex shared with b cross b (closed segment)?
static inline bool edges_cross(const double *ta, const int64_t *ia, const double *tb, const int64_t *ib) {
    for (int e = 0; e < 3; ++e) {
        int u = e, v = (e + 1) % 3;
        bool shared = false;
        for (int c = 0; c < 3; ++c)
            if (ia[u] == ib[c] || ia[v] == ib[c]) shared = true;
        if (shared) continue;
        double ax = ta[3 * u], ay = ta[3 * u + 1], az = ta[3 * u + 2];
        double s = crossing(ax, ay, az, ta[3 * v] - ax, ta[3 * v + 1] - ay, ta[3 * v + 2] - az, tb);
        if (0.0 <= s && s <= 1.0) return true;
    }
    return false;
}

// Do the corners of b not shared with a lie strictly on one side of a's plane?
static inline bool one_side(const double *ta, const int64_t *ia, const double *tb, const int64_t *ib) {
    double e1x = ta[3] - ta[0], e1y = ta[4] - ta[1], e1z = ta[5] - ta[2];
    double e2x = ta[6] - ta[0], e2y = ta[7] - ta[1], e2z = ta[8] - ta[2];
    double nx = e1y * e2z - e1z * e2y;
    double ny = e1z * e2x - e1x * e2z;
    double nz = e1x * e2y - e1y * e2x;
    int pos = 0, neg = 0;
    for (int c = 0; c < 3; ++c) {
        if (ib[c] == ia[0] || ib[c] == ia[1] || ib[c] == ia[2]) continue;
        double d = ((tb[3 * c] - ta[0]) * nx + (tb[3 * c + 1] - ta[1]) * ny + (tb[3 * c + 2] - ta[2]) * nz);
        if (d > 0.0)
            ++pos;
        else if (d < 0.0)
            ++neg;
        else
            return false;  // touching the plane: let the exact test decide
    }
    return pos == 0 || neg == 0;
}

static inline double min3(double a, double b, double c) { return pmin(pmin(a, b), c); }
static inline double max3(double a, double b, double c) { return pmax(pmax(a, b), c); }

// Whether triangle a crosses another triangle it shares no edge with (b > a only, with
// `later`): the pair test is symmetric, so any() over every a needs each pair once.
static bool crosses_another(int64_t a, const double *TR, const int64_t *ID, const Tree &T, bool empty, bool later) {
    const double *ta = TR + 9 * a;
    const int64_t *ia = ID + 3 * a;
    if (ia[0] == ia[1] || ia[1] == ia[2] || ia[0] == ia[2]) return false;
    const double lo[3] = {min3(ta[0], ta[3], ta[6]), min3(ta[1], ta[4], ta[7]), min3(ta[2], ta[5], ta[8])};
    const double hi[3] = {max3(ta[0], ta[3], ta[6]), max3(ta[1], ta[4], ta[7]), max3(ta[2], ta[5], ta[8])};
    int64_t stack[STACK];
    return box_walk(T, lo, hi, stack, empty, [&](int64_t b, int64_t) {
        if (b == a || (later && b < a)) return false;
        const double *tb = TR + 9 * b;
        if (min3(tb[0], tb[3], tb[6]) > hi[0] || max3(tb[0], tb[3], tb[6]) < lo[0] ||
            min3(tb[1], tb[4], tb[7]) > hi[1] || max3(tb[1], tb[4], tb[7]) < lo[1] ||
            min3(tb[2], tb[5], tb[8]) > hi[2] || max3(tb[2], tb[5], tb[8]) < lo[2])
            return false;
        const int64_t *ib = ID + 3 * b;
        if (ib[0] == ib[1] || ib[1] == ib[2] || ib[0] == ib[2]) return false;
        int nshared = 0;
        for (int x = 0; x < 3; ++x)
            for (int y = 0; y < 3; ++y)
                if (ia[x] == ib[y]) ++nshared;
        if (nshared >= 2) return false;
        // Möller's early rejection: all corners of one triangle strictly on one
        // side of the other's plane (a shared corner, at distance 0, aside).
        if (one_side(ta, ia, tb, ib) || one_side(tb, ib, ta, ia)) return false;
        return edges_cross(ta, ia, tb, ib) || edges_cross(tb, ib, ta, ia);
    });
}

static nb::ndarray<nb::numpy, bool> self_intersecting(In<double> tris, In<int64_t> ids, In<double> node_lo,
                                                      In<double> node_hi, In<int32_t> child, In<int64_t> start,
                                                      In<int64_t> count, In<int32_t> order) {
    need(tris, "tris", {-1, 9});
    int64_t f = tris.shape(0);
    need(ids, "ids", {f, 3});
    Tree T = tree_of(node_lo, node_hi, child, start, count, order, f);
    auto out = new_array<bool>({size_t(f)});
    const double *TR = tris.data();
    const int64_t *ID = ids.data();
    bool *o = out.data();
    bool empty = node_lo.shape(0) == 0;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 64) schedule(dynamic, 16)
        for (int64_t a = 0; a < f; ++a) o[a] = crosses_another(a, TR, ID, T, empty, false);
    }
    return out;
}

// self_intersecting(...).any(), each pair tested once, stopping at the first crossing.
static bool any_self_intersection(In<double> tris, In<int64_t> ids, In<double> node_lo, In<double> node_hi,
                                  In<int32_t> child, In<int64_t> start, In<int64_t> count, In<int32_t> order) {
    need(tris, "tris", {-1, 9});
    int64_t f = tris.shape(0);
    need(ids, "ids", {f, 3});
    Tree T = tree_of(node_lo, node_hi, child, start, count, order, f);
    const double *TR = tris.data();
    const int64_t *ID = ids.data();
    bool empty = node_lo.shape(0) == 0;
    int found = 0;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(f > 64) schedule(dynamic, 16)
        for (int64_t a = 0; a < f; ++a) {
            if (__atomic_load_n(&found, __ATOMIC_RELAXED)) continue;
            if (crosses_another(a, TR, ID, T, empty, true)) __atomic_store_n(&found, 1, __ATOMIC_RELAXED);
        }
    }
    return found != 0;
}

void register_bvh(nb::module_ &m) {
    m.def("build_bvh", &build_bvh, nb::arg("lo"), nb::arg("hi"), nb::arg("leaf_size"));
    m.def("nearest_triangles", &nearest_triangles, nb::arg("points"), nb::arg("tris"), nb::arg("node_lo"),
          nb::arg("node_hi"), nb::arg("child"), nb::arg("start"), nb::arg("count"), nb::arg("order"),
          nb::arg("upper"));
    m.def("renearest_band", &renearest_band, nb::arg("dist").noconvert(), nb::arg("nearest").noconvert(),
          nb::arg("block_origins"), nb::arg("first"), nb::arg("tris"), nb::arg("node_lo"), nb::arg("node_hi"),
          nb::arg("child"), nb::arg("start"), nb::arg("count"), nb::arg("order"), nb::arg("upper"));
    m.def("ray_parity_votes", &ray_parity_votes, nb::arg("points"), nb::arg("directions"), nb::arg("tris"),
          nb::arg("node_lo"), nb::arg("node_hi"), nb::arg("child"), nb::arg("start"), nb::arg("count"),
          nb::arg("order"));
    m.def("any_self_intersection", &any_self_intersection, nb::arg("tris"), nb::arg("ids"), nb::arg("node_lo"),
          nb::arg("node_hi"), nb::arg("child"), nb::arg("start"), nb::arg("count"), nb::arg("order"));
    m.def("self_intersecting", &self_intersecting, nb::arg("tris"), nb::arg("ids"), nb::arg("node_lo"),
          nb::arg("node_hi"), nb::arg("child"), nb::arg("start"), nb::arg("count"), nb::arg("order"));
}

}  // namespace distmap::mesh
