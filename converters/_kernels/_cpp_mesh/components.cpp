// Regions of constant sign: union-find over band voxels and empty blocks, their samples,
// and the seeds of the local sign decisions. See converters/_kernels/components.py.
#include <nanobind/stl/tuple.h>

#include <cstring>

#include "common.h"
#include "geometry.h"
#include "tree.h"
#include "grid_search.h"

namespace distmap::mesh {

// Pairs whose distances sum to at most 1 + SAFE_MARGIN (voxels) are not joined.
constexpr double SAFE_MARGIN = 1e-9;
// Plane and edge tolerance of the segment test, voxels.
constexpr double SEGMENT_TOL = 1e-9;

// Union-find with path halving (Tarjan, JACM 22(2), 1975); unions hang the larger root
// under the smaller, so each tree's root is its smallest node.
template <typename I>
static inline I uf_find(I *parent, I x) {
    while (parent[x] != x) {
        parent[x] = parent[parent[x]];
        x = parent[x];
    }
    return x;
}

template <typename I>
static inline void uf_union(I *parent, I a, I b) {
    I ra = uf_find(parent, a), rb = uf_find(parent, b);
    if (ra == rb) return;
    if (ra < rb)
        parent[rb] = ra;
    else
        parent[ra] = rb;
}

// Might the closed segment ab touch triangle tr? Conservative (see components.py).
static inline bool segment_crosses(double ax, double ay, double az, double bx, double by, double bz, const double *tr) {
    double p0x = tr[0], p0y = tr[1], p0z = tr[2];
    double e1x = tr[3] - p0x, e1y = tr[4] - p0y, e1z = tr[5] - p0z;
    double e2x = tr[6] - p0x, e2y = tr[7] - p0y, e2z = tr[8] - p0z;
    double nx = e1y * e2z - e1z * e2y;
    double ny = e1z * e2x - e1x * e2z;
    double nz = e1x * e2y - e1y * e2x;
    double nl = std::sqrt(nx * nx + ny * ny + nz * nz);
    if (nl == 0.0) return false;  // zero area: nothing to separate
    double da = ((ax - p0x) * nx + (ay - p0y) * ny + (az - p0z) * nz) / nl;
    double db = ((bx - p0x) * nx + (by - p0y) * ny + (bz - p0z) * nz) / nl;
    const double tol = SEGMENT_TOL;
    if ((da > tol && db > tol) || (da < -tol && db < -tol)) return false;
    if (std::abs(da) <= tol && std::abs(db) <= tol) {
        double lx = pmin(pmin(p0x, tr[3]), tr[6]), hx = pmax(pmax(p0x, tr[3]), tr[6]);
        double ly = pmin(pmin(p0y, tr[4]), tr[7]), hy = pmax(pmax(p0y, tr[4]), tr[7]);
        double lz = pmin(pmin(p0z, tr[5]), tr[8]), hz = pmax(pmax(p0z, tr[5]), tr[8]);
        return !(pmax(ax, bx) < lx - tol || pmin(ax, bx) > hx + tol || pmax(ay, by) < ly - tol ||
                 pmin(ay, by) > hy + tol || pmax(az, bz) < lz - tol || pmin(az, bz) > hz + tol);
    }
    double w = da / (da - db);
    w = pmin(pmax(w, 0.0), 1.0);
    double xx = ax + w * (bx - ax), xy = ay + w * (by - ay), xz = az + w * (bz - az);
    nx /= nl;
    ny /= nl;
    nz /= nl;
    for (int e = 0; e < 3; ++e) {
        double ux = tr[3 * e], uy = tr[3 * e + 1], uz = tr[3 * e + 2];
        double vx = tr[(3 * e + 3) % 9], vy = tr[(3 * e + 4) % 9], vz = tr[(3 * e + 5) % 9];
        double ex = vx - ux, ey = vy - uy, ez = vz - uz;
        double el = std::sqrt(ex * ex + ey * ey + ez * ez);
        // Signed distance of x from the edge's line, within the plane, positive inside.
        double c = ((ey * (xz - uz) - ez * (xy - uy)) * nx + (ez * (xx - ux) - ex * (xz - uz)) * ny +
                    (ex * (xy - uy) - ey * (xx - ux)) * nz);
        if (c < -tol * el) return false;
    }
    return true;
}

// A box around each triangle that every point segment_crosses accepts lies in: the
// corners' box grown by 1e-5 voxel, which covers the tolerance band (SEGMENT_TOL from the
// plane and from each edge's line, which near a corner of angle theta reaches
// SEGMENT_TOL / sin(theta / 2) beyond it) for corners of sine >= 1e-3, plus the rounding
// of coordinates up to 1e7 voxels. Sharper triangles get an unbounded box (always tested).
// A triangle whose box misses a segment cannot touch it, so skipping it leaves
// segment_blocked's answer as it was; it only spares the exact test.
static std::vector<double> crossing_boxes(const double *tris, int64_t f) {
    std::vector<double> box(6 * f);
#pragma omp parallel for if(f > 4096) schedule(static)
    for (int64_t t = 0; t < f; ++t) {
        const double *tr = tris + 9 * t;
        double *b = box.data() + 6 * t;
        double e1x = tr[3] - tr[0], e1y = tr[4] - tr[1], e1z = tr[5] - tr[2];
        double e2x = tr[6] - tr[0], e2y = tr[7] - tr[1], e2z = tr[8] - tr[2];
        double e3x = tr[6] - tr[3], e3y = tr[7] - tr[4], e3z = tr[8] - tr[5];
        double nx = e1y * e2z - e1z * e2y, ny = e1z * e2x - e1x * e2z, nz = e1x * e2y - e1y * e2x;
        double nn = nx * nx + ny * ny + nz * nz;
        double l1 = e1x * e1x + e1y * e1y + e1z * e1z, l2 = e2x * e2x + e2y * e2y + e2z * e2z,
               l3 = e3x * e3x + e3y * e3y + e3z * e3z;
        double big = std::max(std::max(l1 * l2, l1 * l3), l2 * l3);
        bool ok = nn > 1e-6 * big;  // every corner's sine above 1e-3
        double m = 0.0;
        for (int c = 0; c < 9; ++c) m = std::max(m, std::abs(tr[c]));
        double eps = ok && std::isfinite(m) && m < 1e7 ? 1e-5 + 1e-12 * m : INF;
        for (int a = 0; a < 3; ++a) {
            b[a] = std::min(std::min(tr[a], tr[3 + a]), tr[6 + a]) - eps;
            b[3 + a] = std::max(std::max(tr[a], tr[3 + a]), tr[6 + a]) + eps;
        }
    }
    return box;
}

// Does any triangle touch the axis-aligned segment ab (a <= b)? BVH walk.
static inline bool segment_blocked(double ax, double ay, double az, double bx, double by, double bz, const double *tris,
                                   const double *boxes, const Tree &T, int64_t *stack) {
    const double lo[3] = {ax, ay, az}, hi[3] = {bx, by, bz};
    return box_walk(T, lo, hi, stack, false, [&](int64_t t, int64_t) {
        const double *bb = boxes + 6 * t;
        if (bb[0] > bx || bb[3] < ax || bb[1] > by || bb[4] < ay || bb[2] > bz || bb[5] < az) return false;
        return segment_crosses(ax, ay, az, bx, by, bz, tris + 9 * t);
    });
}

// The triangles segment_blocked can test for some segment inside the box q (lo[3], hi[3]),
// each with the box of its BVH leaf: segment_blocked tests triangle t for segment ab exactly
// when t's crossing box and every node box on the way to t's leaf meet ab's box, and each
// node box holds its children's, so exactly when t's crossing box and its leaf's box meet
// it. Collected by one walk with q; a segment inside q then needs only these.
struct Candidate {
    int64_t t;
    const double *leaf_lo, *leaf_hi;
};

static void segment_candidates(const double *q_lo, const double *q_hi, const double *boxes, const Tree &T,
                               int64_t *stack, std::vector<Candidate> &out) {
    out.clear();
    box_walk(T, q_lo, q_hi, stack, false, [&](int64_t t, int64_t n) {
        const double *bb = boxes + 6 * t;
        if (bb[0] > q_hi[0] || bb[3] < q_lo[0] || bb[1] > q_hi[1] || bb[4] < q_lo[1] || bb[2] > q_hi[2] ||
            bb[5] < q_lo[2])
            return false;
        out.push_back({t, T.lo + 3 * n, T.hi + 3 * n});
        return false;
    });
}

// segment_blocked's answer from the candidates of a box holding ab (the same triangles
// tested, each by the same exact test; the answer is whether any of them touches ab).
static inline bool segment_blocked_by(double ax, double ay, double az, double bx, double by, double bz,
                                      const double *tris, const double *boxes, const std::vector<Candidate> &cand) {
    for (const Candidate &c : cand) {
        const double *l = c.leaf_lo, *h = c.leaf_hi;
        if (l[0] > bx || h[0] < ax || l[1] > by || h[1] < ay || l[2] > bz || h[2] < az) continue;
        const double *bb = boxes + 6 * c.t;
        if (bb[0] > bx || bb[3] < ax || bb[1] > by || bb[4] < ay || bb[2] > bz || bb[5] < az) continue;
        if (segment_crosses(ax, ay, az, bx, by, bz, tris + 9 * c.t)) return true;
    }
    return false;
}

// Blocks with more candidates than this walk the hierarchy for each segment instead.
constexpr size_t MAX_CANDIDATES = 48;

static inline int64_t pack(int64_t cx, int64_t cy, int64_t cz, int64_t bias, int64_t bits) {
    return ((cx + bias) << (2 * bits)) | ((cy + bias) << bits) | (cz + bias);
}

static nb::ndarray<nb::numpy, uint8_t> open_edges(In<int64_t> block_origins, In<int64_t> keys, In<double> dist,
                                                  In<int32_t> nearest, In<int8_t> signs, bool trust_signs,
                                                  In<double> tris, In<double> node_lo, In<double> node_hi,
                                                  In<int32_t> child, In<int64_t> start, In<int64_t> count,
                                                  In<int32_t> order, int64_t key_bias, int64_t key_bits) {
    need(block_origins, "block_origins", {-1, 3});
    int64_t n = block_origins.shape(0);
    need(keys, "keys", {n});
    need(dist, "dist", {n, 512});
    need(nearest, "nearest", {n, 512});
    need(signs, "signs", {n, 512});
    need(tris, "tris", {-1, 9});
    need(node_lo, "node_lo", {-1, 3});
    int64_t m = node_lo.shape(0);
    if (m == 0) throw std::invalid_argument("node_lo: empty tree");
    need(node_hi, "node_hi", {m, 3});
    need(child, "child", {m});
    need(start, "start", {m});
    need(count, "count", {m});
    need(order, "order", {int64_t(tris.shape(0))});
    Tree T{node_lo.data(), node_hi.data(), child.data(), start.data(), count.data(), order.data()};
    auto out = new_array<uint8_t>({size_t(n), 512});
    const int64_t *BO = block_origins.data(), *K = keys.data();
    const double *D = dist.data(), *TR = tris.data();
    const int32_t *NR = nearest.data();
    const int8_t *S = signs.data();
    uint8_t *o = out.data();
    const double lim = 1.0 + SAFE_MARGIN;
    {
        nb::gil_scoped_release release;
        std::vector<double> boxes = crossing_boxes(TR, int64_t(tris.shape(0)));
        const double *BX = boxes.data();
#pragma omp parallel if(n > 1)
        {
        std::vector<Candidate> cand;
#pragma omp for schedule(dynamic, 1)
        for (int64_t b = 0; b < n; ++b) {
            int64_t stack[STACK];
            int64_t ox = BO[3 * b], oy = BO[3 * b + 1], oz = BO[3 * b + 2];
            int listed = 0;  // 0: not yet collected; 1: use cand; 2: too many, walk per segment
            int64_t nbs[3];
            for (int axis = 0; axis < 3; ++axis)
                nbs[axis] = search_key(K, n, pack((ox >> 3) + (axis == 0), (oy >> 3) + (axis == 1),
                                                  (oz >> 3) + (axis == 2), key_bias, key_bits));
            for (int off = 0; off < 512; ++off) {
                int x = off >> 6, y = (off >> 3) & 7, z = off & 7;
                double da = D[512 * b + off];
                if (da > lim) {
                    o[512 * b + off] = 7;  // da + db > lim for every neighbour: all three pairs open
                    continue;
                }
                int32_t ta = NR[512 * b + off];
                int mask = 0;
                for (int axis = 0; axis < 3; ++axis) {
                    int c = axis == 0 ? x : (axis == 1 ? y : z);
                    int step = axis == 0 ? 64 : (axis == 1 ? 8 : 1);
                    int64_t nbk, o2;
                    if (c < 7) {
                        nbk = b;
                        o2 = off + step;
                    } else {
                        nbk = nbs[axis];
                        o2 = off - 7 * step;
                    }
                    if (nbk < 0) {
                        mask |= 1 << axis;  // the neighbour lies beyond the band width
                        continue;
                    }
                    double db = D[512 * nbk + o2];
                    if (da + db > lim) {
                        mask |= 1 << axis;
                        continue;
                    }
                    // Exact signs that differ: the segment crosses the surface, so it is
                    // blocked whatever the nearest triangles' tests below would find.
                    if (trust_signs) {
                        int8_t sa = S[512 * b + off], sb = S[512 * nbk + o2];
                        if (sa != 0 && sb != 0 && sa != sb) continue;
                    }
                    int32_t tb = NR[512 * nbk + o2];
                    double ax = double(ox + x), ay = double(oy + y), az = double(oz + z);
                    double bx = ax + (axis == 0 ? 1.0 : 0.0), by = ay + (axis == 1 ? 1.0 : 0.0),
                           bz = az + (axis == 2 ? 1.0 : 0.0);
                    if (ta >= 0 && segment_crosses(ax, ay, az, bx, by, bz, TR + 9 * int64_t(ta))) continue;
                    if (tb >= 0 && tb != ta && segment_crosses(ax, ay, az, bx, by, bz, TR + 9 * int64_t(tb))) continue;
                    if (trust_signs) {
                        int8_t sa = S[512 * b + off], sb = S[512 * nbk + o2];
                        if (sa != 0 && sb != 0) {
                            if (sa == sb) mask |= 1 << axis;
                            continue;
                        }
                    }
                    if (listed == 0) {
                        // Every segment of this block lies in [o, o + 8]^3.
                        const double q_lo[3] = {double(ox), double(oy), double(oz)};
                        const double q_hi[3] = {double(ox + 8), double(oy + 8), double(oz + 8)};
                        segment_candidates(q_lo, q_hi, BX, T, stack, cand);
                        listed = cand.size() <= MAX_CANDIDATES ? 1 : 2;
                    }
                    bool blocked = listed == 1 ? segment_blocked_by(ax, ay, az, bx, by, bz, TR, BX, cand)
                                               : segment_blocked(ax, ay, az, bx, by, bz, TR, BX, T, stack);
                    if (!blocked) mask |= 1 << axis;
                }
                o[512 * b + off] = uint8_t(mask);
            }
        }
        }
    }
    return out;
}

// Distinct joins (root, root) across block b's faces, appended to `pairs` (see components.py).
static void block_face_pairs(const int64_t *BO, const int64_t *K, int64_t n, const int32_t *parent,
                             const uint8_t *opened, int64_t b, const int32_t *grid, const int64_t *gshape,
                             const int64_t *glo, int64_t nv, int64_t key_bias, int64_t key_bits,
                             std::vector<int64_t> &pairs) {
    size_t first = pairs.size();
    int64_t bx = BO[3 * b] >> 3, by = BO[3 * b + 1] >> 3, bz = BO[3 * b + 2] >> 3;
    for (int axis = 0; axis < 3; ++axis) {
        int stride = axis == 0 ? 64 : (axis == 1 ? 8 : 1);
        uint8_t bit = uint8_t(1 << axis);
        for (int sgn = 0; sgn < 2; ++sgn) {
            int64_t cx = bx + (axis == 0 ? 1 - 2 * sgn : 0);
            int64_t cy = by + (axis == 1 ? 1 - 2 * sgn : 0);
            int64_t cz = bz + (axis == 2 ? 1 - 2 * sgn : 0);
            int64_t nb = search_key(K, n, pack(cx, cy, cz, key_bias, key_bits));
            if (nb >= 0 && sgn == 1) continue;  // that block's own + face joins it
            int64_t lab = -1;
            if (nb < 0) {
                int64_t gx = cx - glo[0], gy = cy - glo[1], gz = cz - glo[2];
                if (0 <= gx && gx < gshape[0] && 0 <= gy && gy < gshape[1] && 0 <= gz && gz < gshape[2])
                    lab = grid[(gx * gshape[1] + gy) * gshape[2] + gz];
                if (lab < 0) continue;
            }
            for (int u = 0; u < 8; ++u)
                for (int v = 0; v < 8; ++v) {
                    int lo_off = axis == 0 ? ((u << 3) | v) : (axis == 1 ? ((u << 6) | v) : ((u << 6) | (v << 3)));
                    int hi_off = lo_off + 7 * stride;
                    int64_t ra, rb;
                    if (sgn == 0) {
                        if (!(opened[512 * b + hi_off] & bit)) continue;
                        ra = parent[b * 512 + hi_off];
                        rb = nb >= 0 ? int64_t(parent[nb * 512 + lo_off]) : nv + lab;
                    } else {
                        ra = parent[b * 512 + lo_off];
                        rb = nv + lab;
                    }
                    bool seen = false;
                    for (size_t q = pairs.size(); q > first; q -= 2)
                        if (pairs[q - 2] == ra && pairs[q - 1] == rb) {
                            seen = true;
                            break;
                        }
                    if (!seen) {
                        pairs.push_back(ra);
                        pairs.push_back(rb);
                    }
                }
        }
    }
}

static auto band_components(In<int64_t> block_origins, In<int64_t> keys, In<double> dist, In<uint8_t> opened,
                            In<int32_t> block_grid, In<int64_t> grid_lo, int64_t n_empty, int64_t key_bias,
                            int64_t key_bits) {
    need(block_origins, "block_origins", {-1, 3});
    int64_t n = block_origins.shape(0);
    need(keys, "keys", {n});
    need(dist, "dist", {n, 512});
    need(opened, "opened", {n, 512});
    need(block_grid, "block_grid", {-1, -1, -1});
    need(grid_lo, "grid_lo", {3});
    int64_t nv = n * 512, total = nv + n_empty;
    if (total >= (int64_t(1) << 31)) throw std::invalid_argument("band_components: over 2**31 nodes");
    const int64_t gshape[3] = {int64_t(block_grid.shape(0)), int64_t(block_grid.shape(1)),
                               int64_t(block_grid.shape(2))};
    // The union-find forest lives in the output array itself, and is turned into labels
    // in place: no second array of every node (tens of MB of fresh pages at 512 voxels).
    auto labels = new_array<int32_t>({size_t(total)});
    const int64_t *BO = block_origins.data(), *K = keys.data(), *GL = grid_lo.data();
    const uint8_t *OP = opened.data();
    const int32_t *G = block_grid.data();
    int32_t *parent = labels.data();
    int64_t k = 0;
    {
        nb::gil_scoped_release release;
        for (int64_t i = nv; i < total; ++i) parent[i] = int32_t(i);  // the empty regions
        // Steps inside a block, in parallel: a block's trees stay within its own 512 nodes;
        // then each voxel points straight at its in-block root.
#pragma omp parallel for if(n > 8) schedule(dynamic, 4)
        for (int64_t b = 0; b < n; ++b) {
            // Every step inside the block open (about half the blocks: those without
            // surface): one tree, whose root is its smallest node, as the unions give.
            bool all_open = true;
            for (int off = 0; off < 512 && all_open; ++off) {
                int x = off >> 6, y = (off >> 3) & 7, z = off & 7;
                int want = (x < 7 ? 1 : 0) | (y < 7 ? 2 : 0) | (z < 7 ? 4 : 0);
                all_open = (OP[512 * b + off] & want) == want;
            }
            if (all_open) {
                for (int off = 0; off < 512; ++off) parent[b * 512 + off] = int32_t(b * 512);
                continue;
            }
            for (int off = 0; off < 512; ++off) parent[b * 512 + off] = int32_t(b * 512 + off);
            for (int off = 0; off < 512; ++off) {
                int32_t a = int32_t(b * 512 + off);
                int x = off >> 6, y = (off >> 3) & 7, z = off & 7;
                uint8_t op = OP[512 * b + off];
                if (x < 7 && (op & 1)) uf_union(parent, a, a + 64);
                if (y < 7 && (op & 2)) uf_union(parent, a, a + 8);
                if (z < 7 && (op & 4)) uf_union(parent, a, a + 1);
            }
            for (int off = 0; off < 512; ++off)
                parent[b * 512 + off] = uf_find(parent, int32_t(b * 512 + off));
        }
        // Steps across block faces, as distinct pairs of in-block roots (parent only read).
        std::vector<std::vector<int64_t>> pairs(n);
#pragma omp parallel for if(n > 8) schedule(dynamic, 4)
        for (int64_t b = 0; b < n; ++b)
            block_face_pairs(BO, K, n, parent, OP, b, G, gshape, GL, nv, key_bias, key_bits, pairs[b]);
        for (int64_t b = 0; b < n; ++b)
            for (size_t q = 0; q < pairs[b].size(); q += 2)
                uf_union(parent, int32_t(pairs[b][q]), int32_t(pairs[b][q + 1]));
        // Every root is its tree's smallest node and stays fixed from here on. In chunks, in
        // parallel: each node points straight at its root (a concurrent reader sees either
        // the old pointer or the root, both on the way to the same root: relaxed atomics),
        // and the roots of each chunk are counted.
        const int64_t chunk = int64_t(1) << 16;
        int64_t nchunk = (total + chunk - 1) / chunk;
        std::vector<int64_t> base(nchunk + 1, 0);
#pragma omp parallel for if(nchunk > 1) schedule(static)
        for (int64_t c = 0; c < nchunk; ++c) {
            int64_t s = 0;
            for (int64_t i = c * chunk; i < std::min(total, (c + 1) * chunk); ++i) {
                int32_t x = __atomic_load_n(parent + i, __ATOMIC_RELAXED);
                if (x == i) {
                    ++s;
                    continue;
                }
                for (int32_t y; (y = __atomic_load_n(parent + x, __ATOMIC_RELAXED)) != x;) x = y;
                __atomic_store_n(parent + i, x, __ATOMIC_RELAXED);
            }
            base[c + 1] = s;
        }
        for (int64_t c = 0; c < nchunk; ++c) base[c + 1] += base[c];
        // Roots ranked in node order, stored complemented (negative: told apart from the
        // node indices still held by the other nodes); then each other node takes its
        // root's rank (roots only read), and last the roots' ranks are uncomplemented.
#pragma omp parallel for if(nchunk > 1) schedule(static)
        for (int64_t c = 0; c < nchunk; ++c) {
            int32_t r = int32_t(base[c]);
            for (int64_t i = c * chunk; i < std::min(total, (c + 1) * chunk); ++i)
                if (parent[i] == i) parent[i] = ~r++;
        }
#pragma omp parallel for if(nchunk > 1) schedule(static)
        for (int64_t c = 0; c < nchunk; ++c)
            for (int64_t i = c * chunk; i < std::min(total, (c + 1) * chunk); ++i)
                if (parent[i] >= 0) parent[i] = ~parent[parent[i]];
#pragma omp parallel for if(nchunk > 1) schedule(static)
        for (int64_t c = 0; c < nchunk; ++c)
            for (int64_t i = c * chunk; i < std::min(total, (c + 1) * chunk); ++i)
                if (parent[i] < 0) parent[i] = ~parent[i];
        k = base[nchunk];
    }
    return std::make_tuple(labels, k);
}

// splitmix64 finaliser: a fixed pseudo-random priority per node.
static inline uint64_t mix(uint64_t x) {
    uint64_t z = x + 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static void check_labels(const int32_t *L, int64_t n, int64_t k) {
    bool bad = false;
#pragma omp parallel for if(n > 65536) schedule(static) reduction(|| : bad)
    for (int64_t i = 0; i < n; ++i)
        if (L[i] < 0 || L[i] >= k) bad = true;
    if (bad) throw std::invalid_argument("labels: region out of range");
}

// Fold nodes [lo, hi) into per-region lists of the lowest (priority, node).
// Labels come in long runs (a region fills whole blocks), so a run's region keeps its
// count, farthest voxel and list threshold in registers; a node whose distance class
// alone puts it past the threshold needs no hash. The lists are those of one plain pass
// in node order (ties keep the earlier node).
static void sample_range(const int32_t *labels, int64_t nv, const double *dist, int64_t lo, int64_t hi,
                         int64_t *samples, uint64_t *prio, int64_t *far, double *fard, int64_t *size, int64_t per) {
    int64_t i = lo, vend = std::min(hi, nv);
    while (i < vend) {
        int64_t lab = labels[i], start = i;
        uint64_t *pl = prio + lab * per;
        int64_t *sl = samples + lab * (per + 1);
        uint64_t thr = pl[per - 1];
        double fd = fard[lab];
        int64_t fi = far[lab];
        for (; i < vend && labels[i] == lab; ++i) {
            double d = dist[i];
            bool fin = std::isfinite(d);
            if (fin && d > fd) {
                fd = d;
                fi = i;
            }
            // Far voxels first (top bits), then a fixed hash: h > (cls << 62).
            uint64_t cls = (!fin || d >= 2.0) ? 0 : (d >= 1.0 ? 1 : 2);
            if ((cls << 62) >= thr) continue;
            uint64_t h = (cls << 62) | (mix(uint64_t(i)) >> 2) | 1ull;
            if (h < thr) {
                int64_t j = per - 1;
                while (j > 0 && pl[j - 1] > h) {
                    pl[j] = pl[j - 1];
                    sl[j] = sl[j - 1];
                    --j;
                }
                pl[j] = h;
                sl[j] = i;
                thr = pl[per - 1];
            }
        }
        size[lab] += i - start;
        fard[lab] = fd;
        far[lab] = fi;
    }
    for (i = std::max(lo, nv); i < hi; ++i) {
        // Empty regions lie beyond the band: the most telling samples (priority 0).
        int64_t lab = labels[i];
        uint64_t *pl = prio + lab * per;
        if (pl[per - 1] == 0) continue;
        int64_t *sl = samples + lab * (per + 1);
        int64_t j = per - 1;
        while (j > 0 && pl[j - 1] > 0) {
            pl[j] = pl[j - 1];
            sl[j] = sl[j - 1];
            --j;
        }
        pl[j] = 0;
        sl[j] = i;
    }
}

static auto component_samples(In<int32_t> labels, int64_t k, In<double> dist, int64_t per_component,
                              int64_t parts) {
    need(labels, "labels", {-1});
    need(dist, "dist", {-1, 512});
    if (per_component < 1) throw std::invalid_argument("per_component: must be at least 1");
    int64_t nv = int64_t(dist.shape(0)) * 512, total = labels.shape(0);
    const int32_t *L = labels.data();
    check_labels(L, total, k);
    if (parts <= 0) parts = (k <= (int64_t(1) << 16) && total > (int64_t(1) << 20)) ? 2 : 1;
    int64_t pc = per_component;
    auto out = new_array<int64_t>({size_t(k), size_t(pc + 1)});
    auto size_out = new_array<int64_t>({size_t(k)});
    const double *D = dist.data();
    int64_t *O = out.data(), *SZ = size_out.data();
    {
        nb::gil_scoped_release release;
        std::vector<int64_t> samples(parts * k * (pc + 1), -1), far(parts * k, -1), size(parts * k, 0);
        std::vector<uint64_t> prio(parts * k * pc, ~uint64_t(0));
        std::vector<double> fard(parts * k, -1.0);
        int64_t cut = total / parts;
#pragma omp parallel for if(parts > 1) schedule(static, 1)
        for (int64_t p = 0; p < parts; ++p)
            sample_range(L, nv, D, p * cut, p == parts - 1 ? total : (p + 1) * cut, samples.data() + p * k * (pc + 1),
                         prio.data() + p * k * pc, far.data() + p * k, fard.data() + p * k, size.data() + p * k, pc);
        int64_t *s0 = samples.data();
        uint64_t *p0 = prio.data();
        std::vector<uint64_t> mp(pc);
        std::vector<int64_t> ms(pc);
        for (int64_t p = 1; p < parts; ++p) {
            // The later part's nodes are all later: on equal priority or distance the
            // earlier part's stay first, as in one serial pass.
            int64_t *sp = samples.data() + p * k * (pc + 1);
            uint64_t *pp = prio.data() + p * k * pc;
            for (int64_t lab = 0; lab < k; ++lab) {
                size[lab] += size[p * k + lab];
                if (fard[p * k + lab] > fard[lab]) {
                    fard[lab] = fard[p * k + lab];
                    far[lab] = far[p * k + lab];
                }
                if (pp[lab * pc] >= p0[lab * pc + pc - 1]) continue;
                int64_t a = 0, c = 0;
                for (int64_t j = 0; j < pc; ++j) {
                    if (c < pc && pp[lab * pc + c] < p0[lab * pc + a]) {
                        mp[j] = pp[lab * pc + c];
                        ms[j] = sp[lab * (pc + 1) + c];
                        ++c;
                    } else {
                        mp[j] = p0[lab * pc + a];
                        ms[j] = s0[lab * (pc + 1) + a];
                        ++a;
                    }
                }
                for (int64_t j = 0; j < pc; ++j) {
                    p0[lab * pc + j] = mp[j];
                    s0[lab * (pc + 1) + j] = ms[j];
                }
            }
        }
        for (int64_t lab = 0; lab < k; ++lab) s0[lab * (pc + 1) + pc] = far[lab];
        std::copy(s0, s0 + k * (pc + 1), O);
        std::copy(size.begin(), size.begin() + k, SZ);
    }
    return std::make_tuple(out, size_out);
}

static nb::ndarray<nb::numpy, int64_t> flat_nonzero(const std::vector<char> &flags) {
    int64_t c = 0;
    for (char f : flags) c += f != 0;
    auto out = new_array<int64_t>({size_t(c)});
    int64_t *o = out.data(), q = 0;
    for (size_t i = 0; i < flags.size(); ++i)
        if (flags[i]) o[q++] = int64_t(i);
    return out;
}

static nb::ndarray<nb::numpy, int64_t> gather_nodes(In<int32_t> labels, In<bool> selected, int64_t nv) {
    need(labels, "labels", {-1});
    need(selected, "selected", {-1});
    if (nv < 0 || nv > int64_t(labels.shape(0))) throw std::invalid_argument("nv: out of range");
    const int32_t *L = labels.data();
    const bool *S = selected.data();
    check_labels(L, nv, selected.shape(0));
    std::vector<char> flags(nv);
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(nv > 65536) schedule(static)
        for (int64_t i = 0; i < nv; ++i) flags[i] = S[L[i]];
    }
    return flat_nonzero(flags);
}

static nb::ndarray<nb::numpy, int64_t> selected_blocks(In<int32_t> labels, In<bool> selected, int64_t n_blocks) {
    need(labels, "labels", {-1});
    need(selected, "selected", {-1});
    if (n_blocks < 0 || 512 * n_blocks > int64_t(labels.shape(0))) throw std::invalid_argument("n_blocks: out of range");
    const int32_t *L = labels.data();
    const bool *S = selected.data();
    check_labels(L, 512 * n_blocks, selected.shape(0));
    std::vector<char> has(n_blocks, 0);
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n_blocks > 128) schedule(static)
        for (int64_t b = 0; b < n_blocks; ++b)
            for (int off = 0; off < 512; ++off)
                if (S[L[b * 512 + off]]) {
                    has[b] = 1;
                    break;
                }
    }
    return flat_nonzero(has);
}

static nb::ndarray<nb::numpy, int64_t> undecided_nodes(In<int64_t> blocks, In<int32_t> labels, In<bool> selected,
                                                       In<bool> done) {
    need(blocks, "blocks", {-1});
    need(labels, "labels", {-1});
    need(selected, "selected", {-1});
    need(done, "done", {-1});
    int64_t nb_ = blocks.shape(0);
    const int64_t *B = blocks.data();
    const int32_t *L = labels.data();
    const bool *S = selected.data(), *DN = done.data();
    int64_t nl = labels.shape(0), ks = selected.shape(0);
    for (int64_t i = 0; i < nb_; ++i)
        if (B[i] < 0 || 512 * (B[i] + 1) > nl || 512 * (B[i] + 1) > int64_t(done.shape(0)))
            throw std::invalid_argument("blocks: out of range");
    std::vector<int64_t> ptr(nb_ + 1, 0);
    {
        nb::gil_scoped_release release;
        bool bad = false;
#pragma omp parallel for if(nb_ > 64) schedule(static) reduction(|| : bad)
        for (int64_t i = 0; i < nb_; ++i) {
            int64_t node0 = B[i] * 512, c = 0;
            for (int off = 0; off < 512; ++off) {
                int32_t l = L[node0 + off];
                if (l < 0 || l >= ks) {
                    bad = true;
                    continue;
                }
                c += S[l] && !DN[node0 + off];
            }
            ptr[i + 1] = c;
        }
        if (bad) ptr.assign(1, -1);
    }
    if (ptr[0] < 0) throw std::invalid_argument("labels: region out of range");
    for (int64_t i = 0; i < nb_; ++i) ptr[i + 1] += ptr[i];
    auto out = new_array<int64_t>({size_t(ptr[nb_])});
    int64_t *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(nb_ > 64) schedule(static)
        for (int64_t i = 0; i < nb_; ++i) {
            int64_t node0 = B[i] * 512, q = ptr[i];
            for (int off = 0; off < 512; ++off)
                if (S[L[node0 + off]] && !DN[node0 + off]) o[q++] = node0 + off;
        }
    }
    return out;
}

static auto local_seeds(In<int64_t> blocks, In<int32_t> labels, In<bool> selected, In<uint8_t> opened,
                        In<double> dist, bool lattice, int64_t sub, bool walk) {
    need(blocks, "blocks", {-1});
    need(labels, "labels", {-1});
    need(selected, "selected", {-1});
    need(opened, "opened", {-1, 512});
    int64_t n = opened.shape(0);
    need(dist, "dist", {n, 512});
    if (sub != 8 && sub != 4 && sub != 2 && sub != 1) throw std::invalid_argument("sub: must divide 8");
    int64_t nb_ = blocks.shape(0);
    const int64_t *B = blocks.data();
    const int32_t *L = labels.data();
    const bool *S = selected.data();
    const uint8_t *OP = opened.data();
    const double *D = dist.data();
    for (int64_t i = 0; i < nb_; ++i)
        if (B[i] < 0 || B[i] >= n || 512 * (B[i] + 1) > int64_t(labels.shape(0)))
            throw std::invalid_argument("blocks: out of range");
    check_labels(L, 512 * n < int64_t(labels.shape(0)) ? 512 * n : labels.shape(0), selected.shape(0));
    auto seeds_a = new_array<int32_t>({size_t(nb_), 512});
    auto owner_a = new_array<int32_t>({size_t(nb_), 512});
    auto steps_a = new_array<int32_t>({size_t(nb_), 512});
    int32_t *SE = seeds_a.data(), *OW = owner_a.data(), *ST = steps_a.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(nb_ > 1) schedule(dynamic, 8)
        for (int64_t i = 0; i < nb_; ++i) {
            bool sel[512];
            int64_t parent[512], far[512], size[512], queue[512];
            double best[512];
            int64_t b = B[i];
            int32_t *seeds = SE + 512 * i, *owner = OW + 512 * i, *steps = ST + 512 * i;
            const uint8_t *op = OP + 512 * b;
            for (int v = 0; v < 512; ++v) {
                seeds[v] = -1;
                owner[v] = -1;
                steps[v] = 0;
                best[v] = -1.0;
                far[v] = -1;
                size[v] = 0;
                sel[v] = S[L[b * 512 + v]];
                parent[v] = v;
            }
            for (int off = 0; off < 512; ++off) {
                if (!sel[off]) continue;
                int x = off >> 6, y = (off >> 3) & 7, z = off & 7;
                for (int axis = 0; axis < 3; ++axis) {
                    int c = axis == 0 ? x : (axis == 1 ? y : z);
                    if (c % sub == sub - 1 || !((op[off] >> axis) & 1)) continue;
                    int o2 = off + (axis == 0 ? 64 : (axis == 1 ? 8 : 1));
                    if (sel[o2]) uf_union(parent, int64_t(off), int64_t(o2));
                }
            }
            // Each part's farthest voxel from the surface (lowest offset among equals).
            for (int off = 0; off < 512; ++off) {
                if (!sel[off]) continue;
                int64_t r = uf_find(parent, int64_t(off));
                parent[off] = r;
                size[r] += 1;
                double d = D[512 * b + off];
                double dd = !std::isfinite(d) ? 1e300 : d;
                if (dd > best[r]) {
                    best[r] = dd;
                    far[r] = off;
                }
            }
            // Seeds in offset order: each part's farthest voxel, then the lattice points.
            int ns = 0, tail = 0;
            for (int off = 0; off < 512; ++off) {
                if (!sel[off]) continue;
                bool grid = sub == 8
                                ? (lattice && ((off >> 6) & 3) == 2 && ((off >> 3) & 3) == 2 && (off & 3) == 2)
                                : (lattice && ((off >> 6) & 1) == 1 && ((off >> 3) & 1) == 1 && (off & 1) == 1);
                if (far[parent[off]] == off || grid) {
                    seeds[ns] = off;
                    owner[off] = ns;
                    ++ns;
                    queue[tail++] = off;
                }
            }
            if (!walk && !lattice) {
                for (int off = 0; off < 512; ++off)
                    if (sel[off] && owner[off] < 0) {
                        int64_t r = parent[off];
                        owner[off] = owner[far[r]];
                        steps[off] = int32_t(size[r] - 1);
                    }
                continue;
            }
            // Multi-source breadth-first walk: nearest seed in steps.
            int head = 0;
            while (head < tail) {
                int64_t u = queue[head++];
                int ux = int(u >> 6), uy = int((u >> 3) & 7), uz = int(u & 7);
                for (int axis = 0; axis < 3; ++axis) {
                    int c = axis == 0 ? ux : (axis == 1 ? uy : uz);
                    int step = axis == 0 ? 64 : (axis == 1 ? 8 : 1);
                    // +axis through this voxel's open bit, -axis through the neighbour's.
                    for (int sgn = 0; sgn < 2; ++sgn) {
                        int64_t v;
                        if (sgn == 0) {
                            if (c % sub == sub - 1 || !((op[u] >> axis) & 1)) continue;
                            v = u + step;
                        } else {
                            if (c % sub == 0) continue;
                            v = u - step;
                            if (!((op[v] >> axis) & 1)) continue;
                        }
                        if (sel[v] && owner[v] < 0) {
                            owner[v] = owner[u];
                            steps[v] = steps[u] + 1;
                            queue[tail++] = v;
                        }
                    }
                }
            }
        }
    }
    return std::make_tuple(seeds_a, owner_a, steps_a);
}

static auto seed_points(In<int64_t> blocks, In<int64_t> block_origins, In<int32_t> seeds) {
    need(blocks, "blocks", {-1});
    int64_t nb_ = blocks.shape(0);
    need(block_origins, "block_origins", {-1, 3});
    need(seeds, "seeds", {nb_, 512});
    const int64_t *B = blocks.data(), *BO = block_origins.data();
    const int32_t *SE = seeds.data();
    for (int64_t i = 0; i < nb_; ++i)
        if (B[i] < 0 || B[i] >= int64_t(block_origins.shape(0))) throw std::invalid_argument("blocks: out of range");
    auto ptr_a = new_array<int64_t>({size_t(nb_ + 1)});
    int64_t *ptr = ptr_a.data();
    ptr[0] = 0;
    for (int64_t i = 0; i < nb_; ++i) {
        int64_t k = 0;
        while (k < 512 && SE[512 * i + k] >= 0) ++k;
        ptr[i + 1] = ptr[i] + k;
    }
    auto pts_a = new_array<double>({size_t(ptr[nb_]), 3});
    double *pts = pts_a.data();
    for (int64_t i = 0; i < nb_; ++i) {
        int64_t b = B[i];
        for (int64_t k = 0; k < ptr[i + 1] - ptr[i]; ++k) {
            int64_t off = SE[512 * i + k], q = ptr[i] + k;
            pts[3 * q] = double(BO[3 * b] + (off >> 6));
            pts[3 * q + 1] = double(BO[3 * b + 1] + ((off >> 3) & 7));
            pts[3 * q + 2] = double(BO[3 * b + 2] + (off & 7));
        }
    }
    return std::make_tuple(pts_a, ptr_a);
}

static nb::ndarray<nb::numpy, bool> decide_by_seeds(In<int64_t> blocks, In<int32_t> owner, In<int32_t> steps,
                                                    In<double> w_seed, In<int64_t> ptr, In<double> grad, double error,
                                                    double ambiguity, Out<bool> inside, Out<bool> uncertain,
                                                    Out<bool> done, int64_t cell) {
    need(blocks, "blocks", {-1});
    int64_t nb_ = blocks.shape(0);
    need(owner, "owner", {nb_, 512});
    need(steps, "steps", {nb_, 512});
    need(ptr, "ptr", {nb_ + 1});
    need(w_seed, "w_seed", {-1});
    if (cell != 1 && cell != 2 && cell != 4 && cell != 8) throw std::invalid_argument("cell: must divide 8");
    int64_t m = 8 / cell;
    need(grad, "grad", {nb_, m * m * m});
    need(inside, "inside", {-1});
    int64_t nodes = inside.shape(0);
    need(uncertain, "uncertain", {nodes});
    need(done, "done", {nodes});
    const int64_t *B = blocks.data(), *P = ptr.data();
    const int32_t *OW = owner.data(), *STP = steps.data();
    const double *WS = w_seed.data(), *G = grad.data();
    for (int64_t i = 0; i < nb_; ++i)
        if (B[i] < 0 || 512 * (B[i] + 1) > nodes) throw std::invalid_argument("blocks: out of range");
    if (nb_ > 0 && (P[nb_] > int64_t(w_seed.shape(0)) || P[0] < 0)) throw std::invalid_argument("ptr: out of range");
    auto left_a = new_array<bool>({size_t(nb_)});
    bool *left = left_a.data(), *IN = inside.data(), *UN = uncertain.data(), *DN = done.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(nb_ > 16) schedule(static)
        for (int64_t i = 0; i < nb_; ++i) {
            int64_t node0 = B[i] * 512;
            left[i] = false;
            for (int off = 0; off < 512; ++off) {
                int32_t o = OW[512 * i + off];
                if (o < 0) continue;
                double ws = WS[P[i] + o];
                double margin = std::abs(ws - 0.5);
                double g = G[(m * m * m) * i + (((off >> 6) / cell) * m + ((off >> 3) & 7) / cell) * m + (off & 7) / cell];
                int32_t s = STP[512 * i + off];
                double reach = s == 0 ? 0.0 : g * double(s);
                if (margin > error && margin > reach + error) {
                    IN[node0 + off] = ws > 0.5;
                    UN[node0 + off] = margin < ambiguity;
                    DN[node0 + off] = true;
                } else
                    left[i] = true;
            }
        }
    }
    return left_a;
}

// Neighbour of cell u of an s^3 cube along direction a (+x -x +y -y +z -z), or -1.
static inline int64_t cube_neighbour(int64_t u, int a, int64_t s) {
    int64_t x = u / (s * s) + (a == 0 ? 1 : (a == 1 ? -1 : 0));
    int64_t y = (u / s) % s + (a == 2 ? 1 : (a == 3 ? -1 : 0));
    int64_t z = u % s + (a == 4 ? 1 : (a == 5 ? -1 : 0));
    if (x < 0 || y < 0 || z < 0 || x >= s || y >= s || z >= s) return -1;
    return (x * s + y) * s + z;
}

static auto coarse_seeds(In<bool> redo, int64_t s, In<int64_t> cells) {
    need(redo, "redo", {-1, -1, -1});
    need(cells, "cells", {-1, 3});
    if (s < 1 || s > 64) throw std::invalid_argument("s: must be 1..64");
    int64_t nc = cells.shape(0), n = s * s * s;
    int64_t X = redo.shape(0), Y = redo.shape(1), Z = redo.shape(2);
    auto seeds_a = new_array<int32_t>({size_t(nc), size_t(n)});
    auto owner_a = new_array<int32_t>({size_t(nc), size_t(n)});
    auto steps_a = new_array<int32_t>({size_t(nc), size_t(n)});
    const bool *R = redo.data();
    const int64_t *C = cells.data();
    int32_t *SE = seeds_a.data(), *OW = owner_a.data(), *ST = steps_a.data();
    const double mid = 0.5 * double(s - 1);
    {
        nb::gil_scoped_release release;
        std::fill(SE, SE + nc * n, -1);
        std::fill(OW, OW + nc * n, -1);
        std::fill(ST, ST + nc * n, 0);
#pragma omp parallel if(nc > 1)
        {
            std::vector<char> sel(n);
            std::vector<int64_t> queue(n), part;
#pragma omp for schedule(dynamic, 1)
            for (int64_t c = 0; c < nc; ++c) {
                int32_t *seeds = SE + n * c, *owner = OW + n * c, *steps = ST + n * c;
                for (int64_t q = 0; q < n; ++q) {
                    int64_t x = C[3 * c] * s + q / (s * s), y = C[3 * c + 1] * s + (q / s) % s,
                            z = C[3 * c + 2] * s + q % s;
                    sel[q] = x >= 0 && y >= 0 && z >= 0 && x < X && y < Y && z < Z && R[(x * Y + y) * Z + z];
                }
                int32_t ns = 0;
                for (int64_t start = 0; start < n; ++start) {
                    if (!sel[start] || owner[start] >= 0) continue;
                    // Flood this part once to find its block nearest the centre, then walk from it.
                    int64_t tail = 1, head = 0, best = start;
                    queue[0] = start;
                    owner[start] = ns;
                    double bd = 1e300;
                    while (head < tail) {
                        int64_t u = queue[head++];
                        double a0 = double(u / (s * s)) - mid, a1 = double((u / s) % s) - mid, a2 = double(u % s) - mid;
                        double d = a0 * a0 + a1 * a1 + a2 * a2;
                        if (d < bd) {
                            bd = d;
                            best = u;
                        }
                        for (int a = 0; a < 6; ++a) {
                            int64_t v = cube_neighbour(u, a, s);
                            if (v < 0) continue;
                            if (sel[v] && owner[v] < 0) {
                                owner[v] = ns;
                                queue[tail++] = v;
                            }
                        }
                    }
                    // Steps from the seed, over the same part.
                    part.assign(queue.begin(), queue.begin() + tail);
                    for (int64_t q : part) steps[q] = -1;
                    steps[best] = 0;
                    queue[0] = best;
                    head = 0;
                    tail = 1;
                    while (head < tail) {
                        int64_t u = queue[head++];
                        for (int a = 0; a < 6; ++a) {
                            int64_t v = cube_neighbour(u, a, s);
                            if (v < 0) continue;
                            if (owner[v] == ns && steps[v] < 0) {
                                steps[v] = steps[u] + 1;
                                queue[tail++] = v;
                            }
                        }
                    }
                    seeds[ns] = int32_t(best);
                    ++ns;
                }
            }
        }
    }
    return std::make_tuple(seeds_a, owner_a, steps_a);
}

static auto region_counts(In<int32_t> vox_labels, In<double> dist, In<int8_t> pn, int64_t k) {
    need(vox_labels, "vox_labels", {-1});
    int64_t m = vox_labels.shape(0);
    need(dist, "dist", {m});
    need(pn, "pn", {m});
    const int32_t *L = vox_labels.data();
    check_labels(L, m, k);
    auto off = new_array<int64_t>({size_t(k)});
    auto pin = new_array<int64_t>({size_t(k)});
    auto pout = new_array<int64_t>({size_t(k)});
    const double *D = dist.data();
    const int8_t *P = pn.data();
    int64_t *o = off.data(), *pi = pin.data(), *po = pout.data();
    {
        nb::gil_scoped_release release;
        std::fill(o, o + k, 0);
        std::fill(pi, pi + k, 0);
        std::fill(po, po + k, 0);
        // Counts are integers, so per-thread tables summed afterwards give exactly the
        // serial counts; with more regions than a table per thread is worth, one pass.
        int nt = m > 65536 && k <= m / 64 ? omp_get_max_threads() : 1;
        std::vector<int64_t> part(size_t(nt > 1 ? nt : 0) * 3 * size_t(k), 0);
#pragma omp parallel num_threads(nt) if(nt > 1)
        {
            int t = omp_get_thread_num();
            int64_t *to = nt > 1 ? part.data() + size_t(t) * 3 * k : o;
            int64_t *ti = nt > 1 ? to + k : pi, *tp = nt > 1 ? to + 2 * k : po;
            int nth = omp_get_num_threads();
            int64_t lo = m * t / nth, hi = m * (t + 1) / nth;
            for (int64_t i = lo; i < hi;) {
                // Runs of one region (whole blocks) count in registers.
                int32_t r = L[i];
                int64_t co = 0, ci = 0, cp = 0;
                for (; i < hi && L[i] == r; ++i) {
                    co += D[i] > 0.0;
                    ci += P[i] < 0;
                    cp += P[i] > 0;
                }
                to[r] += co;
                ti[r] += ci;
                tp[r] += cp;
            }
        }
        if (nt > 1)
            for (int t = 0; t < nt; ++t)
                for (int64_t r = 0; r < k; ++r) {
                    o[r] += part[size_t(t) * 3 * k + r];
                    pi[r] += part[size_t(t) * 3 * k + k + r];
                    po[r] += part[size_t(t) * 3 * k + 2 * k + r];
                }
    }
    return std::make_tuple(off, pin, pout);
}

// Each band voxel's region state: numpy's state[vox_labels], in parallel.
static nb::ndarray<nb::numpy, bool> region_state(In<int32_t> vox_labels, In<bool> state) {
    need(vox_labels, "vox_labels", {-1});
    int64_t m = vox_labels.shape(0);
    need(state, "state", {-1});
    const int32_t *L = vox_labels.data();
    check_labels(L, m, state.shape(0));
    const bool *S = state.data();
    auto out = new_array<bool>({size_t(m)});
    bool *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 65536) schedule(static)
        for (int64_t i = 0; i < m; ++i) o[i] = S[L[i]];
    }
    return out;
}

// The pseudonormal sign where there is one, else the region's; uncertain where the two
// disagree (one pass for numpy's where/compare/gather over every band voxel).
static auto pseudonormal_field(In<int8_t> pn, In<int32_t> vox_labels, In<bool> state) {
    need(pn, "pn", {-1});
    int64_t m = pn.shape(0);
    need(vox_labels, "vox_labels", {m});
    need(state, "state", {-1});
    const int32_t *L = vox_labels.data();
    check_labels(L, m, state.shape(0));
    const int8_t *P = pn.data();
    const bool *S = state.data();
    auto inside_a = new_array<bool>({size_t(m)});
    auto uncertain_a = new_array<bool>({size_t(m)});
    bool *ins = inside_a.data(), *unc = uncertain_a.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m > 65536) schedule(static)
        for (int64_t i = 0; i < m; ++i) {
            bool s = S[L[i]];
            ins[i] = P[i] != 0 ? P[i] < 0 : s;
            unc[i] = P[i] != 0 && (P[i] < 0) != s;
        }
    }
    return std::make_tuple(inside_a, uncertain_a);
}

// Connected components of the true voxels of a 3-D mask, 6-connected, numbered 1..n in
// the order of their first voxel in C (raster) order, as scipy.ndimage.label numbers them
// with its default structure; 0 elsewhere. The empty blocks around a band are labelled
// here: importing scipy.ndimage for it cost a quarter second of every mesh conversion.
static auto label_6(In<bool> mask) {
    need(mask, "mask", {-1, -1, -1});
    const int64_t nx = mask.shape(0), ny = mask.shape(1), nz = mask.shape(2);
    const int64_t n = nx * ny * nz;
    auto labels = new_array<int32_t>({size_t(nx), size_t(ny), size_t(nz)});
    const bool *M = mask.data();
    int32_t *L = labels.data();
    int64_t count = 0;
    {
        nb::gil_scoped_release release;
        std::fill(L, L + n, 0);
        std::vector<int64_t> queue;
        const int64_t sx = ny * nz, sy = nz;
        for (int64_t start = 0; start < n; ++start) {
            if (!M[start] || L[start] != 0) continue;
            const int32_t label = int32_t(++count);
            L[start] = label;
            queue.assign(1, start);
            for (size_t q = 0; q < queue.size(); ++q) {
                const int64_t v = queue[q];
                const int64_t i = v / sx, j = (v / sy) % ny, k = v % nz;
                const int64_t nb6[6] = {i > 0 ? v - sx : -1, i + 1 < nx ? v + sx : -1,
                                        j > 0 ? v - sy : -1, j + 1 < ny ? v + sy : -1,
                                        k > 0 ? v - 1 : -1,  k + 1 < nz ? v + 1 : -1};
                for (int64_t w : nb6) {
                    if (w >= 0 && M[w] && L[w] == 0) {
                        L[w] = label;
                        queue.push_back(w);
                    }
                }
            }
        }
    }
    return std::make_tuple(labels, count);
}

// Root (the smallest node) of each of n nodes after joining the edges a[i]-b[i]: the
// components of a graph given by its edge list (segment.py's interior components).
static nb::ndarray<nb::numpy, int64_t> union_roots(int64_t n, In<int64_t> a, In<int64_t> b) {
    need(a, "a", {-1});
    need(b, "b", {a.shape(0)});
    if (n < 0) throw std::invalid_argument("n must be >= 0");
    const int64_t m = a.shape(0);
    const int64_t *A = a.data(), *B = b.data();
    for (int64_t i = 0; i < m; ++i)
        if (A[i] < 0 || A[i] >= n || B[i] < 0 || B[i] >= n) throw std::invalid_argument("edge node out of range");
    auto out = new_array<int64_t>({size_t(n)});
    int64_t *P = out.data();
    {
        nb::gil_scoped_release release;
        for (int64_t i = 0; i < n; ++i) P[i] = i;
        for (int64_t i = 0; i < m; ++i) uf_union(P, A[i], B[i]);
        for (int64_t i = 0; i < n; ++i) P[i] = P[P[i]];  // roots are smaller: one pass flattens
    }
    return out;
}

void register_components(nb::module_ &m) {
    m.def("label_6", &label_6, nb::arg("mask"));
    m.def("union_roots", &union_roots, nb::arg("n"), nb::arg("a"), nb::arg("b"));
    m.def("open_edges", &open_edges, nb::arg("block_origins"), nb::arg("keys"), nb::arg("dist"), nb::arg("nearest"),
          nb::arg("signs"), nb::arg("trust_signs"), nb::arg("tris"), nb::arg("node_lo"), nb::arg("node_hi"),
          nb::arg("child"), nb::arg("start"), nb::arg("count"), nb::arg("order"), nb::arg("key_bias"),
          nb::arg("key_bits"));
    m.def("band_components", &band_components, nb::arg("block_origins"), nb::arg("keys"), nb::arg("dist"),
          nb::arg("opened"), nb::arg("block_grid"), nb::arg("grid_lo"), nb::arg("n_empty"), nb::arg("key_bias"),
          nb::arg("key_bits"));
    m.def("component_samples", &component_samples, nb::arg("labels"), nb::arg("k"), nb::arg("dist"),
          nb::arg("per_component"), nb::arg("parts") = 0);
    m.def("gather_nodes", &gather_nodes, nb::arg("labels"), nb::arg("selected"), nb::arg("nv"));
    m.def("selected_blocks", &selected_blocks, nb::arg("labels"), nb::arg("selected"), nb::arg("n_blocks"));
    m.def("undecided_nodes", &undecided_nodes, nb::arg("blocks"), nb::arg("labels"), nb::arg("selected"),
          nb::arg("done"));
    m.def("local_seeds", &local_seeds, nb::arg("blocks"), nb::arg("labels"), nb::arg("selected"), nb::arg("opened"),
          nb::arg("dist"), nb::arg("lattice"), nb::arg("sub") = 8, nb::arg("walk") = true);
    m.def("seed_points", &seed_points, nb::arg("blocks"), nb::arg("block_origins"), nb::arg("seeds"));
    m.def("decide_by_seeds", &decide_by_seeds, nb::arg("blocks"), nb::arg("owner"), nb::arg("steps"),
          nb::arg("w_seed"), nb::arg("ptr"), nb::arg("grad"), nb::arg("error"), nb::arg("ambiguity"),
          nb::arg("inside").noconvert(), nb::arg("uncertain").noconvert(), nb::arg("done").noconvert(),
          nb::arg("cell") = 4);
    m.def("coarse_seeds", &coarse_seeds, nb::arg("redo"), nb::arg("s"), nb::arg("cells"));
    m.def("region_counts", &region_counts, nb::arg("vox_labels"), nb::arg("dist"), nb::arg("pn"), nb::arg("k"));
    m.def("pseudonormal_field", &pseudonormal_field, nb::arg("pn"), nb::arg("vox_labels"), nb::arg("state"));
    m.def("region_state", &region_state, nb::arg("vox_labels"), nb::arg("state"));
}

}  // namespace distmap::mesh
