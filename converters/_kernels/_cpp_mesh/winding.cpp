// Generalized winding numbers, exact (Jacobson, Kavan & Sorkine-Hornung, ACM TOG 32(4), 2013)
// and fast (Barill, Dickson, Schmidt, Levin & Jacobson, Fast winding numbers for soups and
// clouds, ACM TOG 37(4), 2018), and the Biot-Savart bounds on their gradient.
// See converters/_kernels/winding.py.
#include <nanobind/stl/tuple.h>

#include <immintrin.h>

#include <numeric>
#include <vector>

#include "common.h"
#include "geometry.h"

namespace distmap::mesh {

static nb::ndarray<nb::numpy, double> exact_winding_numbers(In<double> points, In<double> tris) {
    need(points, "points", {-1, 3});
    need(tris, "tris", {-1, 9});
    int64_t m = points.shape(0), f = tris.shape(0);
    auto out = new_array<double>({size_t(m)});
    const double *P = points.data(), *T = tris.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m * f > 4096) schedule(dynamic, 16)
        for (int64_t p = 0; p < m; ++p) {
            double s = 0.0;
            for (int64_t t = 0; t < f; ++t) s += solid_angle(P[3 * p], P[3 * p + 1], P[3 * p + 2], T + 9 * t);
            o[p] = s * INV_4PI;
        }
    }
    return out;
}

static auto winding_moments(In<double> tris, In<double> node_lo, In<double> node_hi, In<int32_t> child,
                            In<int64_t> start, In<int64_t> count, In<int32_t> order) {
    need(tris, "tris", {-1, 9});
    need(node_lo, "node_lo", {-1, 3});
    int64_t m = node_lo.shape(0);
    need(node_hi, "node_hi", {m, 3});
    need(child, "child", {m});
    need(start, "start", {m});
    need(count, "count", {m});
    need(order, "order", {int64_t(tris.shape(0))});
    auto centre = new_array<double>({size_t(m), 3});
    auto radius = new_array<double>({size_t(m)});
    auto normal = new_array<double>({size_t(m), 3});
    auto moment = new_array<double>({size_t(m), 3, 3});
    const double *T = tris.data(), *NL = node_lo.data(), *NH = node_hi.data();
    const int32_t *CH = child.data(), *OR = order.data();
    const int64_t *ST = start.data(), *CT = count.data();
    double *oc = centre.data(), *orad = radius.data(), *on = normal.data(), *om = moment.data();
    {
        nb::gil_scoped_release release;
        std::vector<double> area(m, 0.0), wc(3 * m, 0.0), s(9 * m, 0.0);  // s: sum c_i (a_i n_i)^T
        std::fill(on, on + 3 * m, 0.0);
        for (int64_t n = m - 1; n >= 0; --n) {
            int64_t c = CH[n];
            if (c < 0) {
                for (int64_t q = ST[n]; q < ST[n] + CT[n]; ++q) {
                    const double *tr = T + 9 * int64_t(OR[q]);
                    double e1x = tr[3] - tr[0], e1y = tr[4] - tr[1], e1z = tr[5] - tr[2];
                    double e2x = tr[6] - tr[0], e2y = tr[7] - tr[1], e2z = tr[8] - tr[2];
                    double nx = 0.5 * (e1y * e2z - e1z * e2y);
                    double ny = 0.5 * (e1z * e2x - e1x * e2z);
                    double nz = 0.5 * (e1x * e2y - e1y * e2x);
                    double a = std::sqrt(nx * nx + ny * ny + nz * nz);
                    double cx = (tr[0] + tr[3] + tr[6]) / 3.0;
                    double cy = (tr[1] + tr[4] + tr[7]) / 3.0;
                    double cz = (tr[2] + tr[5] + tr[8]) / 3.0;
                    area[n] += a;
                    wc[3 * n] += a * cx;
                    wc[3 * n + 1] += a * cy;
                    wc[3 * n + 2] += a * cz;
                    on[3 * n] += nx;
                    on[3 * n + 1] += ny;
                    on[3 * n + 2] += nz;
                    const double cc[3] = {cx, cy, cz}, nn[3] = {nx, ny, nz};
                    for (int i = 0; i < 3; ++i)
                        for (int j = 0; j < 3; ++j) s[9 * n + 3 * i + j] += cc[i] * nn[j];
                }
            } else {
                for (int64_t d = c; d < c + 2; ++d) {
                    area[n] += area[d];
                    for (int i = 0; i < 3; ++i) {
                        wc[3 * n + i] += wc[3 * d + i];
                        on[3 * n + i] += on[3 * d + i];
                        for (int j = 0; j < 3; ++j) s[9 * n + 3 * i + j] += s[9 * d + 3 * i + j];
                    }
                }
            }
        }
        for (int64_t n = 0; n < m; ++n) {
            for (int i = 0; i < 3; ++i)
                oc[3 * n + i] = area[n] > 0.0 ? wc[3 * n + i] / area[n] : 0.5 * (NL[3 * n + i] + NH[3 * n + i]);
            double r2 = 0.0;
            for (int i = 0; i < 3; ++i) {
                double d = pmax(std::abs(NL[3 * n + i] - oc[3 * n + i]), std::abs(NH[3 * n + i] - oc[3 * n + i]));
                r2 += d * d;
            }
            orad[n] = std::sqrt(r2);
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) om[9 * n + 3 * i + j] = s[9 * n + 3 * i + j] - oc[3 * n + i] * on[3 * n + j];
        }
    }
    return std::make_tuple(centre, radius, normal, moment);
}

static auto pack_winding_tree(In<double> tris, In<int32_t> order, In<double> centre, In<double> radius,
                              In<double> normal, In<double> moment) {
    need(tris, "tris", {-1, 9});
    need(order, "order", {-1});
    need(centre, "centre", {-1, 3});
    int64_t m = centre.shape(0), f = order.shape(0);
    need(radius, "radius", {m});
    need(normal, "normal", {m, 3});
    need(moment, "moment", {m, 3, 3});
    auto node = new_array<double>({size_t(m), 16});
    auto leaf_tris = new_array<double>({size_t(f), 9});
    const double *T = tris.data(), *C = centre.data(), *R = radius.data(), *N = normal.data(), *M = moment.data();
    const int32_t *O = order.data();
    double *on = node.data(), *ol = leaf_tris.data();
    {
        nb::gil_scoped_release release;
        for (int64_t n = 0; n < m; ++n) {
            double *d = on + 16 * n;
            for (int i = 0; i < 3; ++i) {
                d[i] = C[3 * n + i];
                d[4 + i] = N[3 * n + i];
                for (int j = 0; j < 3; ++j) d[7 + 3 * i + j] = M[9 * n + 3 * i + j];
            }
            d[3] = R[n];
        }
        for (int64_t q = 0; q < f; ++q) std::copy(T + 9 * int64_t(O[q]), T + 9 * int64_t(O[q]) + 9, ol + 9 * q);
    }
    return std::make_tuple(leaf_tris, node);
}

// Points per parallel chunk of fast_winding_packed (one traversal stack each).
constexpr int64_t CHUNK = 256;

static void fast_winding_loop(const double *P, int64_t m, const double *LT, const int32_t *CH, const int64_t *ST,
                              const int64_t *CT, const double *ND, double beta, double *o) {
    int64_t chunks = (m + CHUNK - 1) / CHUNK;
#pragma omp parallel for if(chunks > 1) schedule(dynamic, 1)
    for (int64_t chk = 0; chk < chunks; ++chk) {
        int64_t stack[STACK];
        int64_t end = std::min(m, (chk + 1) * CHUNK);
        for (int64_t p = chk * CHUNK; p < end; ++p) {
            double qx = P[3 * p], qy = P[3 * p + 1], qz = P[3 * p + 2];
            double acc = 0.0;
            int top = 1;
            stack[0] = 0;
            while (top > 0) {
                int64_t n = stack[--top];
                const double *d = ND + 16 * n;
                double rx = d[0] - qx, ry = d[1] - qy, rz = d[2] - qz;
                double r2 = rx * rx + ry * ry + rz * rz;
                double lim = beta * d[3];
                if (r2 > lim * lim) {
                    // Dipole term g(r).N plus the gradient term tr(J M), g(r) = r/|r|^3,
                    // J = I/|r|^3 - 3 r r^T/|r|^5: tr(J M) = tr(M)/|r|^3 - 3 r^T M r/|r|^5.
                    double rl = std::sqrt(r2);
                    double inv3 = 1.0 / (r2 * rl);
                    double dip = (rx * d[4] + ry * d[5] + rz * d[6]) * inv3;
                    double mx = d[7] * rx + d[8] * ry + d[9] * rz;
                    double my = d[10] * rx + d[11] * ry + d[12] * rz;
                    double mz = d[13] * rx + d[14] * ry + d[15] * rz;
                    acc += dip + (d[7] + d[11] + d[15]) * inv3 - 3.0 * inv3 / r2 * (rx * mx + ry * my + rz * mz);
                    continue;
                }
                int64_t c = CH[n];
                if (c < 0) {
                    for (int64_t q = ST[n]; q < ST[n] + CT[n]; ++q) acc += solid_angle(qx, qy, qz, LT + 9 * q);
                    continue;
                }
                stack[top] = c;
                stack[top + 1] = c + 1;
                top += 2;
            }
            o[p] = acc * INV_4PI;
        }
    }
}

static nb::ndarray<nb::numpy, double> fast_winding_packed(In<double> points, In<double> leaf_tris, In<int32_t> child,
                                                          In<int64_t> start, In<int64_t> count, In<double> node,
                                                          double beta) {
    need(points, "points", {-1, 3});
    need(leaf_tris, "leaf_tris", {-1, 9});
    need(node, "node", {-1, 16});
    int64_t mn = node.shape(0);
    if (mn == 0) throw std::invalid_argument("node: empty tree");
    need(child, "child", {mn});
    need(start, "start", {mn});
    need(count, "count", {mn});
    int64_t m = points.shape(0);
    auto out = new_array<double>({size_t(m)});
    const double *P = points.data(), *LT = leaf_tris.data(), *ND = node.data();
    const int32_t *CH = child.data();
    const int64_t *ST = start.data(), *CT = count.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
        fast_winding_loop(P, m, LT, CH, ST, CT, ND, beta, o);
    }
    return out;
}

struct EdgeField {
    double f, curv;
    bool close;
};

// (|field at c|, sum 3 net |e| / d^3, too close) for the oriented open edges e0..e1.
static inline EdgeField edge_field(double cx, double cy, double cz, double half, const double *segs, int64_t sstride,
                                   const double *weights, int64_t e0, int64_t e1) {
    double fx = 0.0, fy = 0.0, fz = 0.0, curv = 0.0;
    for (int64_t e = e0; e < e1; ++e) {
        const double *sg = segs + sstride * e;
        double ax = sg[0] - cx, ay = sg[1] - cy, az = sg[2] - cz;
        double bx = sg[3] - cx, by = sg[4] - cy, bz = sg[5] - cz;
        double ex = bx - ax, ey = by - ay, ez = bz - az;
        double el = std::sqrt(ex * ex + ey * ey + ez * ez);
        if (el == 0.0) continue;
        double t = -(ax * ex + ay * ey + az * ez) / (el * el);
        t = pmin(pmax(t, 0.0), 1.0);
        double px = ax + t * ex, py = ay + t * ey, pz = az + t * ez;
        double d = std::sqrt(px * px + py * py + pz * pz) - half;
        if (d < 1.0) return {0.0, 0.0, true};
        double we = weights ? weights[e] : 1.0;
        curv += we * 3.0 * el / (d * d * d);
        // Field of the straight segment at c: (u x r_a) / |u x r_a|^2 (u.r_b/|r_b| - u.r_a/|r_a|).
        double ux = ex / el, uy = ey / el, uz = ez / el;
        double kx = uy * az - uz * ay;
        double ky = uz * ax - ux * az;
        double kz = ux * ay - uy * ax;
        double kk = kx * kx + ky * ky + kz * kz;
        if (kk == 0.0) continue;  // c on the edge's line, outside the segment: no field
        double la = std::sqrt(ax * ax + ay * ay + az * az);
        double lb = std::sqrt(bx * bx + by * by + bz * bz);
        double f = we * ((ux * bx + uy * by + uz * bz) / lb - (ux * ax + uy * ay + uz * az) / la) / kk;
        fx += f * kx;
        fy += f * ky;
        fz += f * kz;
    }
    return {std::sqrt(fx * fx + fy * fy + fz * fz), curv, false};
}

static nb::ndarray<nb::numpy, double> block_gradient_bounds(In<int64_t> block_origins, In<double> segments,
                                                            In<double> weights, double enough) {
    need(block_origins, "block_origins", {-1, 3});
    need(segments, "segments", {-1, 6});
    int64_t ne = segments.shape(0);
    need(weights, "weights", {ne});
    int64_t n = block_origins.shape(0);
    auto out = new_array<double>({size_t(n)});
    const int64_t *BO = block_origins.data();
    const double *S = segments.data(), *W = weights.data();
    double *o = out.data();
    const double whole = 3.5 * std::sqrt(3.0);  // centre to corner of the 8^3 voxel centres
    const double half = 1.5 * std::sqrt(3.0);   // octant centre to corner of its 4^3 voxel centres
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n * ne > 1024) schedule(dynamic, 1)
        for (int64_t b = 0; b < n; ++b) {
            EdgeField r = edge_field(double(BO[3 * b]) + 3.5, double(BO[3 * b + 1]) + 3.5, double(BO[3 * b + 2]) + 3.5,
                                     whole, S, 6, W, 0, ne);
            double g = r.close ? INF : (r.f + whole * r.curv) / (4.0 * PI);
            if (g > enough) {
                double go = 0.0;
                for (int q = 0; q < 8; ++q) {
                    double cx = double(BO[3 * b]) + ((q & 4) == 0 ? 1.5 : 5.5);
                    double cy = double(BO[3 * b + 1]) + ((q & 2) == 0 ? 1.5 : 5.5);
                    double cz = double(BO[3 * b + 2]) + ((q & 1) == 0 ? 1.5 : 5.5);
                    EdgeField e = edge_field(cx, cy, cz, half, S, 6, W, 0, ne);
                    if (e.close) {
                        go = INF;
                        break;
                    }
                    go = pmax(go, (e.f + half * e.curv) / (4.0 * PI));
                }
                g = pmin(g, go);
            }
            o[b] = g;
        }
    }
    return out;
}

static nb::ndarray<nb::numpy, double> box_gradient_bounds(In<double> centres, double half, In<double> segments,
                                                          In<double> weights) {
    need(centres, "centres", {-1, 3});
    need(segments, "segments", {-1, 6});
    int64_t ne = segments.shape(0);
    need(weights, "weights", {ne});
    int64_t m = centres.shape(0);
    auto out = new_array<double>({size_t(m)});
    const double *C = centres.data(), *S = segments.data(), *W = weights.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m * ne > 4096) schedule(dynamic, 1)
        for (int64_t b = 0; b < m; ++b) {
            EdgeField r = edge_field(C[3 * b], C[3 * b + 1], C[3 * b + 2], half, S, 6, W, 0, ne);
            o[b] = r.close ? INF : (r.f + half * r.curv) / (4.0 * PI);
        }
    }
    return out;
}

static nb::ndarray<nb::numpy, double> cell_gradient_bounds(In<int64_t> block_origins, In<double> segments,
                                                           In<double> weights, int64_t cell) {
    need(block_origins, "block_origins", {-1, 3});
    need(segments, "segments", {-1, 6});
    int64_t ne = segments.shape(0);
    need(weights, "weights", {ne});
    if (cell != 2 && cell != 4 && cell != 8 && cell != 1) throw std::invalid_argument("cell: must divide 8");
    int64_t n = block_origins.shape(0);
    int64_t m = 8 / cell;
    int64_t cells = m * m * m;
    auto out = new_array<double>({size_t(n), size_t(cells)});
    const int64_t *BO = block_origins.data();
    const double *S = segments.data(), *W = weights.data();
    double *o = out.data();
    double half = 0.5 * double(cell - 1) * std::sqrt(3.0);
    double mid = 0.5 * double(cell - 1);
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n * ne > 1024) schedule(dynamic, 1)
        for (int64_t b = 0; b < n; ++b)
            for (int64_t q = 0; q < cells; ++q) {
                double cx = double(BO[3 * b] + cell * (q / (m * m))) + mid;
                double cy = double(BO[3 * b + 1] + cell * ((q / m) % m)) + mid;
                double cz = double(BO[3 * b + 2] + cell * (q % m)) + mid;
                EdgeField r = edge_field(cx, cy, cz, half, S, 6, W, 0, ne);
                o[cells * b + q] = r.close ? INF : (r.f + half * r.curv) / (4.0 * PI);
            }
    }
    return out;
}

static nb::ndarray<nb::numpy, double> cap_winding_bounds(In<double> centres, double half, In<double> ball_centre,
                                                         In<double> ball_radius, In<double> area) {
    need(centres, "centres", {-1, 3});
    need(ball_centre, "ball_centre", {-1, 3});
    int64_t l = ball_centre.shape(0);
    need(ball_radius, "ball_radius", {l});
    need(area, "area", {l});
    int64_t m = centres.shape(0);
    auto out = new_array<double>({size_t(m)});
    const double *C = centres.data(), *BC = ball_centre.data(), *BR = ball_radius.data(), *A = area.data();
    double *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(m * l > 4096) schedule(dynamic, 64)
        for (int64_t p = 0; p < m; ++p) {
            double s = 0.0;
            for (int64_t k = 0; k < l; ++k) {
                double dx = C[3 * p] - BC[3 * k], dy = C[3 * p + 1] - BC[3 * k + 1], dz = C[3 * p + 2] - BC[3 * k + 2];
                double d = std::sqrt(dx * dx + dy * dy + dz * dz) - BR[k] - half;
                if (d <= 0.0) {
                    s = INF;
                    break;
                }
                s += A[k] / (d * d);
            }
            o[p] = s * INV_4PI;
        }
    }
    return out;
}

struct Interval {
    double w, r;
};

// (w at c, radius) of the near caps' summed w over the ball (c, half); radius inf where the
// ball meets a cap (w jumps by 1 across it) or comes within a voxel of a cap's boundary.
static inline Interval cap_interval(double cx, double cy, double cz, double half, const double *tris,
                                    const int64_t *start, const int64_t *near, int64_t nn) {
    double h2 = half * half;
    double w = 0.0, grad = 0.0;
    for (int64_t i = 0; i < nn; ++i) {
        int64_t k = near[i];
        for (int64_t t = start[k]; t < start[k + 1]; ++t) {
            const double *tr = tris + 9 * t;
            if (closest_point_triangle(cx, cy, cz, tr).d2 <= h2) return {0.0, INF};
            w += solid_angle(cx, cy, cz, tr);
        }
        // Corners 0 and 1 of each cap triangle are its boundary edge, weight 1.
        EdgeField e = edge_field(cx, cy, cz, half, tris, 9, nullptr, start[k], start[k + 1]);
        if (e.close) return {0.0, INF};
        grad += (e.f + half * e.curv) * INV_4PI;
    }
    return {w * INV_4PI, grad * half};
}


// -- cap_classes' fast path: the same decisions, from sums that are provably close enough --
//
// cap_classes compares sums of solid angles (S, radians) of the near caps' triangles with
// its thresholds. The fast path computes every term's det and den with the very same
// operations (no FMA, same order: bit for bit the scalar ones), 4 triangles at a time, and
// only replaces the C library's atan2 by Cephes' rational atan (Moshier, Methods and
// Programs for Mathematical Functions, 1989; about 2e-16 relative on the reduced range).
// So each term differs from the scalar one by at most 2 * ATAN2_GAP, and the sum by at
// most n * 2 * ATAN2_GAP plus the rounding of the two summation orders (gamma_n times the
// sum of |terms| each, Higham, Accuracy and Stability of Numerical Algorithms, 2002, 4.2).
// Every comparison cap_classes makes is monotone in S, so it is evaluated at both ends of
// S_fast +- that bound (with the same rounded operations as the scalar code: rounding is
// monotone too); where the two ends agree, the scalar code would have decided the same,
// and only where they differ is the exact sum taken, in the scalar code's order.

//: Bound on |atan2_fast(y, x) - atan2(y, x)| (C library), radians: both are within a few
//: units in the last place of pi (about 1e-15), so 1e-13 leaves a factor of 100.
constexpr double ATAN2_GAP = 1e-13;

// Cap triangles as structure of arrays (ax ay az bx by bz cx cy cz), each cap padded to a
// multiple of 4 with triangles at the origin, whose solid angle is exactly 0 from anywhere
// (det = 0, den >= 0: atan2(0, +x) = 0, and the scalar rule's 0 at den = 0).
struct CapSoA {
    std::vector<double> c[9];
    // Distance lower bound: unit normal and offset of the plane, then of the three edges'
    // outward half-spaces (normal n x e, in the plane) at 4 j .. 4 j + 3.
    std::vector<double> lb[16];
    std::vector<int64_t> ps;  // padded start of cap k
    double margin = 0.0;      // what the lower bound may exceed the true distance by
    // Caps that are fans (hole_caps' kind): triangle j is (V_j, V_{j+1}, C) of one loop
    // V_0 .. V_{L-1} (V_L = V_0) and one centre C, coordinates equal bit for bit. Their
    // corner lengths and products with C are then shared: solid_sum_4 forms them once
    // per loop vertex instead of once per corner.
    std::vector<char> fan;
    std::vector<int64_t> count;  // cap k's own triangles (before padding)
    std::vector<int64_t> tri;    // the triangle (row of T) in each lane, -1 for padding
    int64_t longest = 0;         // the most padded triangles of one cap
};

static CapSoA cap_soa(const double *T, const int64_t *ST, int64_t n_caps) {
    CapSoA s;
    s.ps.resize(size_t(n_caps + 1));
    int64_t n = 0;
    for (int64_t k = 0; k < n_caps; ++k) {
        s.ps[size_t(k)] = n;
        n += (ST[k + 1] - ST[k] + 3) / 4 * 4;
    }
    s.ps[size_t(n_caps)] = n;
    for (auto &v : s.c) v.assign(size_t(n), 0.0);
    for (auto &v : s.lb) v.assign(size_t(n), 0.0);
    s.tri.assign(size_t(n), -1);
    s.fan.assign(size_t(n_caps), 0);
    s.count.assign(size_t(n_caps), 0);
    // Each cap's triangles in its SoA: in loop order where the cap is a fan (triangle j
    // is (V_j, V_{j+1}, C), coordinates equal bit for bit), else as given. The fast sums
    // may take their terms in any order (their bounds cover it), and fast_meets maps
    // each lane back to its triangle (s.tri).
    std::vector<int64_t> order;
    for (int64_t k = 0; k < n_caps; ++k) {
        int64_t l = ST[k + 1] - ST[k];
        s.count[size_t(k)] = l;
        s.longest = std::max(s.longest, s.ps[size_t(k + 1)] - s.ps[size_t(k)]);
        order.resize(size_t(l));
        std::iota(order.begin(), order.end(), ST[k]);
        bool fan = l >= 3;
        if (fan) {
            // Corner a of each triangle, sorted, to find the triangle whose a is this one's b.
            std::vector<int64_t> by_a(order);
            auto less = [T](int64_t x, int64_t y) {
                return std::lexicographical_compare(T + 9 * x, T + 9 * x + 3, T + 9 * y, T + 9 * y + 3);
            };
            std::sort(by_a.begin(), by_a.end(), less);
            const double *c0 = T + 9 * ST[k] + 6;
            int64_t t = ST[k];
            for (int64_t j = 0; fan && j < l; ++j) {
                order[size_t(j)] = t;
                const double *tr = T + 9 * t;
                fan = tr[6] == c0[0] && tr[7] == c0[1] && tr[8] == c0[2];
                auto it = std::lower_bound(by_a.begin(), by_a.end(), int64_t(-1), [&](int64_t x, int64_t) {
                    return std::lexicographical_compare(T + 9 * x, T + 9 * x + 3, tr + 3, tr + 6);
                });
                if (!fan || it == by_a.end() || !std::equal(tr + 3, tr + 6, T + 9 * *it)) {
                    fan = false;
                    break;
                }
                t = *it;
            }
            fan = fan && t == ST[k];  // one cycle through every triangle
            if (fan) {
                std::vector<int64_t> seen(order);
                std::sort(seen.begin(), seen.end());
                fan = std::adjacent_find(seen.begin(), seen.end()) == seen.end();
            }
            if (!fan) std::iota(order.begin(), order.end(), ST[k]);
        }
        s.fan[size_t(k)] = fan;
        for (int64_t j = 0; j < l; ++j) s.tri[size_t(s.ps[size_t(k)] + j)] = order[size_t(j)];
    }
    double scale = 1.0;
    for (int64_t k = 0; k < n_caps; ++k)
        for (int64_t j = 0; j < ST[k + 1] - ST[k]; ++j) {
            size_t q = size_t(s.ps[size_t(k)] + j);
            const double *tr = T + 9 * s.tri[q];
            for (int j = 0; j < 9; ++j) {
                s.c[j][q] = tr[j];
                scale = pmax(scale, std::abs(tr[j]));
            }
            double e1[3] = {tr[3] - tr[0], tr[4] - tr[1], tr[5] - tr[2]};
            double e2[3] = {tr[6] - tr[0], tr[7] - tr[1], tr[8] - tr[2]};
            double nv[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
            double nl = std::sqrt(nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2]);
            double l1 = std::sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]);
            double l2 = std::sqrt(e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2]);
            // Nearly degenerate triangles (normal direction ill-conditioned) keep a bound
            // of 0: always tested exactly.
            if (!(nl > 1e-6 * l1 * l2)) continue;
            double nn[3] = {nv[0] / nl, nv[1] / nl, nv[2] / nl};
            for (int j = 0; j < 3; ++j) s.lb[j][q] = nn[j];
            s.lb[3][q] = nn[0] * tr[0] + nn[1] * tr[1] + nn[2] * tr[2];
            for (int e = 0; e < 3; ++e) {
                const double *p0 = tr + 3 * e, *p1 = tr + 3 * ((e + 1) % 3), *p2 = tr + 3 * ((e + 2) % 3);
                double d[3] = {p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]};
                double m[3] = {d[1] * nn[2] - d[2] * nn[1], d[2] * nn[0] - d[0] * nn[2], d[0] * nn[1] - d[1] * nn[0]};
                double ml = std::sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
                if (!(ml > 0.0)) continue;
                for (int j = 0; j < 3; ++j) m[j] /= ml;
                double off = m[0] * p0[0] + m[1] * p0[1] + m[2] * p0[2];
                if (m[0] * p2[0] + m[1] * p2[1] + m[2] * p2[2] > off)  // outward: away from the third corner
                    for (int j = 0; j < 3; ++j) m[j] = -m[j], off = -off;
                for (int j = 0; j < 3; ++j) s.lb[4 + 4 * e + j][q] = m[j];
                s.lb[7 + 4 * e][q] = off;
            }
        }
    // Padding lanes: a plane 1e300 away.
    for (int64_t k = 0; k < n_caps; ++k)
        for (int64_t q = s.ps[size_t(k)] + ST[k + 1] - ST[k]; q < s.ps[size_t(k + 1)]; ++q) s.lb[3][size_t(q)] = -1e300;
    // Rounding of the unit normals and of the dot products with points up to ~scale away.
    s.margin = 1e-6 + 1e-9 * scale;
    return s;
}

static const bool HAVE_AVX2 = __builtin_cpu_supports("avx2");

struct FastSum {
    double s, abs;  // sum of the terms, sum of their |.|
    int64_t n;      // terms (padding included: exact zeros)
};

// atan2(y, x) for 4 lanes (Cephes atan after reducing to min/max <= 1 and, above 0.66,
// to (t - 1) / (t + 1)); lanes with y = 0 and x <= 0 give 0, as solid_angle's rule.
__attribute__((target("avx2"))) static inline __m256d atan2_4(__m256d y, __m256d x) {
    const __m256d sign = _mm256_set1_pd(-0.0);
    __m256d ay = _mm256_andnot_pd(sign, y), ax = _mm256_andnot_pd(sign, x);
    __m256d mn = _mm256_min_pd(ay, ax), mx = _mm256_max_pd(ay, ax);
    __m256d big = _mm256_cmp_pd(mn, _mm256_mul_pd(_mm256_set1_pd(0.66), mx), _CMP_GT_OQ);
    __m256d num = _mm256_blendv_pd(mn, _mm256_sub_pd(mn, mx), big);
    __m256d den = _mm256_blendv_pd(mx, _mm256_add_pd(mn, mx), big);
    __m256d u = _mm256_div_pd(num, den);
    __m256d z = _mm256_mul_pd(u, u);
    __m256d p = _mm256_set1_pd(-8.750608600031904122785e-1);
    p = _mm256_add_pd(_mm256_mul_pd(p, z), _mm256_set1_pd(-1.615753718733365076637e1));
    p = _mm256_add_pd(_mm256_mul_pd(p, z), _mm256_set1_pd(-7.500855792314704667340e1));
    p = _mm256_add_pd(_mm256_mul_pd(p, z), _mm256_set1_pd(-1.228866684490136173410e2));
    p = _mm256_add_pd(_mm256_mul_pd(p, z), _mm256_set1_pd(-6.485021904942025371773e1));
    __m256d q = _mm256_add_pd(z, _mm256_set1_pd(2.485846490142306297962e1));
    q = _mm256_add_pd(_mm256_mul_pd(q, z), _mm256_set1_pd(1.650270098316988542046e2));
    q = _mm256_add_pd(_mm256_mul_pd(q, z), _mm256_set1_pd(4.328810604912902668951e2));
    q = _mm256_add_pd(_mm256_mul_pd(q, z), _mm256_set1_pd(4.853903996359136964868e2));
    q = _mm256_add_pd(_mm256_mul_pd(q, z), _mm256_set1_pd(1.945506571482613964425e2));
    __m256d r = _mm256_add_pd(_mm256_mul_pd(u, _mm256_div_pd(_mm256_mul_pd(z, p), q)), u);
    r = _mm256_blendv_pd(r, _mm256_add_pd(r, _mm256_set1_pd(0.25 * PI)), big);
    r = _mm256_blendv_pd(r, _mm256_sub_pd(_mm256_set1_pd(0.5 * PI), r), _mm256_cmp_pd(ay, ax, _CMP_GT_OQ));
    r = _mm256_blendv_pd(r, _mm256_sub_pd(_mm256_set1_pd(PI), r), _mm256_cmp_pd(x, _mm256_setzero_pd(), _CMP_LT_OQ));
    r = _mm256_or_pd(r, _mm256_and_pd(sign, y));  // r >= 0 here: take y's sign
    __m256d zero = _mm256_and_pd(_mm256_cmp_pd(y, _mm256_setzero_pd(), _CMP_EQ_OQ),
                                 _mm256_cmp_pd(x, _mm256_setzero_pd(), _CMP_LE_OQ));
    return _mm256_andnot_pd(zero, r);
}

// The four lanes' dot product of vectors held as ax, ay, az and bx, by, bz (the sums in
// the order the scalar code takes them), and corner k's coordinate of the padded
// triangles q..q+3 relative to p: the two pieces every four-wide sum below starts from.
#define DOT(a, b) _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(a##x, b##x), _mm256_mul_pd(a##y, b##y)), _mm256_mul_pd(a##z, b##z))
__attribute__((target("avx2"))) static inline __m256d rel4(const CapSoA &s, int k, int64_t q, __m256d p) {
    return _mm256_sub_pd(_mm256_loadu_pd(&s.c[k][size_t(q)]), p);
}

// The corners of the padded triangles q..q+3 relative to p, four lanes each.
struct Corners4 {
    __m256d ax, ay, az, bx, by, bz, cx, cy, cz;
};

__attribute__((target("avx2"))) static inline Corners4 corners4(const CapSoA &s, int64_t q, __m256d qx, __m256d qy,
                                                                __m256d qz) {
    return {rel4(s, 0, q, qx), rel4(s, 1, q, qy), rel4(s, 2, q, qz), rel4(s, 3, q, qx), rel4(s, 4, q, qy),
            rel4(s, 5, q, qz), rel4(s, 6, q, qx), rel4(s, 7, q, qy), rel4(s, 8, q, qz)};
}

// Four triangles' solid angles 2 atan2(det, den), det and den exactly as solid_angle
// computes them, from their corners and den's pieces: the corners' lengths la, lb, lc and
// the products a.c, b.c (a.b is formed here), added to the running sums and their |.|.
__attribute__((target("avx2"))) static inline void add_terms4(const Corners4 &r, __m256d la, __m256d lb, __m256d lc,
                                                              __m256d ac, __m256d bc, __m256d &acc, __m256d &aabs) {
    const __m256d ax = r.ax, ay = r.ay, az = r.az, bx = r.bx, by = r.by, bz = r.bz, cx = r.cx, cy = r.cy, cz = r.cz;
    // ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
    __m256d det = _mm256_add_pd(
        _mm256_sub_pd(_mm256_mul_pd(ax, _mm256_sub_pd(_mm256_mul_pd(by, cz), _mm256_mul_pd(bz, cy))),
                      _mm256_mul_pd(ay, _mm256_sub_pd(_mm256_mul_pd(bx, cz), _mm256_mul_pd(bz, cx)))),
        _mm256_mul_pd(az, _mm256_sub_pd(_mm256_mul_pd(bx, cy), _mm256_mul_pd(by, cx))));
    // la * lb * lc + (a.b) * lc + (a.c) * lb + (b.c) * la
    __m256d den = _mm256_add_pd(
        _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(la, lb), lc), _mm256_mul_pd(DOT(a, b), lc)),
                      _mm256_mul_pd(ac, lb)),
        _mm256_mul_pd(bc, la));
    __m256d t = _mm256_mul_pd(_mm256_set1_pd(2.0), atan2_4(det, den));
    acc = _mm256_add_pd(acc, t);
    aabs = _mm256_add_pd(aabs, _mm256_andnot_pd(_mm256_set1_pd(-0.0), t));
}

// Sum of solid angles (radians) of the padded triangles q0..q1 seen from (px, py, pz).
__attribute__((target("avx2"))) static void solid_sum_4(double px, double py, double pz, const CapSoA &s, int64_t q0,
                                                        int64_t q1, __m256d &acc, __m256d &aabs) {
    const __m256d qx = _mm256_set1_pd(px), qy = _mm256_set1_pd(py), qz = _mm256_set1_pd(pz);
    for (int64_t q = q0; q < q1; q += 4) {
        const Corners4 r = corners4(s, q, qx, qy, qz);
        const __m256d ax = r.ax, ay = r.ay, az = r.az, bx = r.bx, by = r.by, bz = r.bz, cx = r.cx, cy = r.cy,
                      cz = r.cz;
        add_terms4(r, _mm256_sqrt_pd(DOT(a, a)), _mm256_sqrt_pd(DOT(b, b)), _mm256_sqrt_pd(DOT(c, c)), DOT(a, c),
                   DOT(b, c), acc, aabs);
    }
}

// solid_sum_4 of a fan cap k (CapSoA::fan): the same terms bit for bit, with each loop
// vertex's |V_j - p| and (V_j - p).(C - p) formed once into `lv` (two rows of
// longest + 4) and |C - p| once. Padding lanes (all three corners at the origin, read
// per lane as solid_sum_4 does) keep det exactly 0, so they still add exactly 0 whatever
// the shared rows hold there.
__attribute__((target("avx2"))) static void fan_sum_4(double px, double py, double pz, const CapSoA &s, int64_t k,
                                                      double *lv, __m256d &acc, __m256d &aabs) {
    const int64_t q0 = s.ps[size_t(k)], q1 = s.ps[size_t(k + 1)], l = s.count[size_t(k)];
    const __m256d qx = _mm256_set1_pd(px), qy = _mm256_set1_pd(py), qz = _mm256_set1_pd(pz);
    double *len = lv, *dotc = lv + (s.longest + 4);
    {
        // The centre relative to p in every lane (lane 0's triangle is a real one: l >= 3).
        const __m256d cx = _mm256_set1_pd(s.c[6][size_t(q0)] - px), cy = _mm256_set1_pd(s.c[7][size_t(q0)] - py),
                      cz = _mm256_set1_pd(s.c[8][size_t(q0)] - pz);
        for (int64_t q = q0; q < q1; q += 4) {
            __m256d ax = rel4(s, 0, q, qx), ay = rel4(s, 1, q, qy), az = rel4(s, 2, q, qz);
            _mm256_storeu_pd(len + (q - q0), _mm256_sqrt_pd(DOT(a, a)));
            _mm256_storeu_pd(dotc + (q - q0), DOT(a, c));
        }
    }
    // V_L = V_0: the last triangle's corner b is the first one's corner a.
    len[l] = len[0];
    dotc[l] = dotc[0];
    for (int64_t j = l + 1; j <= q1 - q0; ++j) len[j] = dotc[j] = 1.0;
    const double ccx = s.c[6][size_t(q0)] - px, ccy = s.c[7][size_t(q0)] - py, ccz = s.c[8][size_t(q0)] - pz;
    const __m256d lc = _mm256_set1_pd(std::sqrt(ccx * ccx + ccy * ccy + ccz * ccz));  // DOT's order
    for (int64_t q = q0; q < q1; q += 4)
        add_terms4(corners4(s, q, qx, qy, qz), _mm256_loadu_pd(len + (q - q0)), _mm256_loadu_pd(len + (q - q0) + 1), lc,
                   _mm256_loadu_pd(dotc + (q - q0)), _mm256_loadu_pd(dotc + (q - q0) + 1), acc, aabs);
}

__attribute__((target("avx2"))) static FastSum fast_solid_sum(double px, double py, double pz, const CapSoA &s,
                                                              const int64_t *near, int64_t nn) {
    __m256d acc = _mm256_setzero_pd(), aabs = _mm256_setzero_pd();
    int64_t n = 0;
    thread_local std::vector<double> lv;
    for (int64_t i = 0; i < nn; ++i) {
        int64_t k = near[i];
        if (s.fan[size_t(k)]) {
            lv.resize(size_t(2 * (s.longest + 4)));
            fan_sum_4(px, py, pz, s, k, lv.data(), acc, aabs);
        } else
            solid_sum_4(px, py, pz, s, s.ps[size_t(k)], s.ps[size_t(k + 1)], acc, aabs);
        n += s.ps[size_t(k + 1)] - s.ps[size_t(k)];
    }
    alignas(32) double a[4], b[4];
    _mm256_store_pd(a, acc);
    _mm256_store_pd(b, aabs);
    return {(a[0] + a[1]) + (a[2] + a[3]), (b[0] + b[1]) + (b[2] + b[3]), n};
}

// Whether the ball (c, half) meets a near cap (closest_point_triangle's d2 <= half^2 for
// one of its triangles), as cap_interval decides it: the exact test only for triangles whose
// distance lower bound (plane and edge half-spaces, the triangle's convex hull: each at most
// the true distance, up to soa.margin) does not already clear the ball.
__attribute__((target("avx2"))) static bool fast_meets(double px, double py, double pz, double half,
                                                       const CapSoA &s, const double *T, const int64_t *ST,
                                                       const int64_t *near, int64_t nn) {
    const __m256d qx = _mm256_set1_pd(px), qy = _mm256_set1_pd(py), qz = _mm256_set1_pd(pz);
    const __m256d clear = _mm256_set1_pd(half + s.margin), sign = _mm256_set1_pd(-0.0);
    double h2 = half * half;
    for (int64_t i = 0; i < nn; ++i) {
        int64_t k = near[i];
        for (int64_t q = s.ps[size_t(k)]; q < s.ps[size_t(k + 1)]; q += 4) {
#define PLANE(j)                                                                                                   \
    _mm256_sub_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_loadu_pd(&s.lb[j][size_t(q)]), qx),            \
                                              _mm256_mul_pd(_mm256_loadu_pd(&s.lb[j + 1][size_t(q)]), qy)),       \
                                _mm256_mul_pd(_mm256_loadu_pd(&s.lb[j + 2][size_t(q)]), qz)),                     \
                  _mm256_loadu_pd(&s.lb[j + 3][size_t(q)]))
            __m256d d = _mm256_andnot_pd(sign, PLANE(0));
            d = _mm256_max_pd(d, PLANE(4));
            d = _mm256_max_pd(d, PLANE(8));
            d = _mm256_max_pd(d, PLANE(12));
#undef PLANE
            int m = _mm256_movemask_pd(_mm256_cmp_pd(d, clear, _CMP_GT_OQ));
            if (m == 15) continue;
            for (int l = 0; l < 4; ++l) {
                int64_t t = s.tri[size_t(q + l)];
                if ((m >> l) & 1 || t < 0) continue;
                if (closest_point_triangle(px, py, pz, T + 9 * t).d2 <= h2) return true;
            }
        }
    }
    return false;
}

// edge_field over cap k's boundary edges (corners 0 and 1), 4 at a time with the same
// operations per edge; sums in 4 lanes, with the sums of |terms| that bound the reordering.
struct FastEdge {
    double f[3], fabs[3], curv;
    int64_t n;
    bool close;
};

__attribute__((target("avx2"))) static FastEdge fast_edge_field(double px, double py, double pz, double half,
                                                                const CapSoA &s, int64_t q0, int64_t q1) {
    const __m256d cx = _mm256_set1_pd(px), cy = _mm256_set1_pd(py), cz = _mm256_set1_pd(pz);
    const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0), three = _mm256_set1_pd(3.0);
    const __m256d vhalf = _mm256_set1_pd(half), sign = _mm256_set1_pd(-0.0);
    __m256d fx = zero, fy = zero, fz = zero, ax_ = zero, ay_ = zero, az_ = zero, cv = zero;
    int closem = 0;
    for (int64_t q = q0; q < q1; q += 4) {
        __m256d ax = rel4(s, 0, q, cx);
        __m256d ay = rel4(s, 1, q, cy);
        __m256d az = rel4(s, 2, q, cz);
        __m256d bx = rel4(s, 3, q, cx);
        __m256d by = rel4(s, 4, q, cy);
        __m256d bz = rel4(s, 5, q, cz);
        __m256d ex = _mm256_sub_pd(bx, ax), ey = _mm256_sub_pd(by, ay), ez = _mm256_sub_pd(bz, az);
        __m256d el = _mm256_sqrt_pd(DOT(e, e));
        __m256d live = _mm256_cmp_pd(el, zero, _CMP_NEQ_UQ);  // el == 0: skipped
        __m256d t = _mm256_div_pd(_mm256_xor_pd(sign, DOT(a, e)), _mm256_mul_pd(el, el));
        t = _mm256_blendv_pd(t, zero, _mm256_cmp_pd(zero, t, _CMP_GT_OQ));  // pmax(t, 0)
        t = _mm256_blendv_pd(t, one, _mm256_cmp_pd(one, t, _CMP_LT_OQ));   // pmin(t, 1)
        __m256d qx = _mm256_add_pd(ax, _mm256_mul_pd(t, ex)), qy = _mm256_add_pd(ay, _mm256_mul_pd(t, ey)),
                qz = _mm256_add_pd(az, _mm256_mul_pd(t, ez));
        __m256d d = _mm256_sub_pd(_mm256_sqrt_pd(DOT(q, q)), vhalf);
        closem |= _mm256_movemask_pd(_mm256_and_pd(live, _mm256_cmp_pd(d, one, _CMP_LT_OQ)));
        __m256d c = _mm256_div_pd(_mm256_mul_pd(three, el), _mm256_mul_pd(_mm256_mul_pd(d, d), d));
        cv = _mm256_add_pd(cv, _mm256_and_pd(live, c));
        __m256d ux = _mm256_div_pd(ex, el), uy = _mm256_div_pd(ey, el), uz = _mm256_div_pd(ez, el);
        __m256d kx = _mm256_sub_pd(_mm256_mul_pd(uy, az), _mm256_mul_pd(uz, ay));
        __m256d ky = _mm256_sub_pd(_mm256_mul_pd(uz, ax), _mm256_mul_pd(ux, az));
        __m256d kz = _mm256_sub_pd(_mm256_mul_pd(ux, ay), _mm256_mul_pd(uy, ax));
        __m256d kk = DOT(k, k);
        __m256d use = _mm256_and_pd(live, _mm256_cmp_pd(kk, zero, _CMP_NEQ_UQ));
        __m256d la = _mm256_sqrt_pd(DOT(a, a)), lb = _mm256_sqrt_pd(DOT(b, b));
        __m256d f = _mm256_div_pd(_mm256_sub_pd(_mm256_div_pd(DOT(u, b), lb), _mm256_div_pd(DOT(u, a), la)), kk);
        __m256d tx = _mm256_and_pd(use, _mm256_mul_pd(f, kx)), ty = _mm256_and_pd(use, _mm256_mul_pd(f, ky)),
                tz = _mm256_and_pd(use, _mm256_mul_pd(f, kz));
        fx = _mm256_add_pd(fx, tx);
        fy = _mm256_add_pd(fy, ty);
        fz = _mm256_add_pd(fz, tz);
        ax_ = _mm256_add_pd(ax_, _mm256_andnot_pd(sign, tx));
        ay_ = _mm256_add_pd(ay_, _mm256_andnot_pd(sign, ty));
        az_ = _mm256_add_pd(az_, _mm256_andnot_pd(sign, tz));
    }
    alignas(32) double v[7][4];
    _mm256_store_pd(v[0], fx);
    _mm256_store_pd(v[1], fy);
    _mm256_store_pd(v[2], fz);
    _mm256_store_pd(v[3], ax_);
    _mm256_store_pd(v[4], ay_);
    _mm256_store_pd(v[5], az_);
    _mm256_store_pd(v[6], cv);
    double h[7];
    for (int i = 0; i < 7; ++i) h[i] = (v[i][0] + v[i][1]) + (v[i][2] + v[i][3]);
    return {{h[0], h[1], h[2]}, {h[3], h[4], h[5]}, h[6], q1 - q0, closem != 0};
}
#undef DOT

struct RRange {
    double lo, hi;
    bool inf;
};

// cap_interval's radius (grad * half) over the near caps, as an interval that holds the
// scalar code's value: each sum within 2 gamma_n of its |terms| of the scalar one, and
// every later operation monotone (evaluated at both ends); inf as cap_interval's.
static RRange fast_radius(double px, double py, double pz, double half, const CapSoA &s, const int64_t *near,
                          int64_t nn) {
    double glo = 0.0, ghi = 0.0;
    for (int64_t i = 0; i < nn; ++i) {
        int64_t k = near[i];
        FastEdge e = fast_edge_field(px, py, pz, half, s, s.ps[size_t(k)], s.ps[size_t(k + 1)]);
        if (e.close) return {0.0, 0.0, true};
        double n = double(e.n) + 4.0;
        double g2 = 4.0 * n * 0x1p-53 / (1.0 - n * 0x1p-53);
        double m[2][3];
        for (int j = 0; j < 3; ++j) {
            double a = std::abs(e.f[j]), gap = g2 * e.fabs[j] + 1e-300;
            m[0][j] = pmax(a - gap, 0.0);
            m[1][j] = a + gap;
        }
        double flo = std::sqrt(m[0][0] * m[0][0] + m[0][1] * m[0][1] + m[0][2] * m[0][2]);
        double fhi = std::sqrt(m[1][0] * m[1][0] + m[1][1] * m[1][1] + m[1][2] * m[1][2]);
        double cgap = g2 * e.curv + 1e-300;
        glo += (flo + half * pmax(e.curv - cgap, 0.0)) * INV_4PI;
        ghi += (fhi + half * (e.curv + cgap)) * INV_4PI;
    }
    return {glo * half, ghi * half, false};
}

// Bound on |S_scalar - S_fast| (see above), inflated fourfold to cover the rounding of
// S_fast +- it and of the bound itself.
static inline double fast_sum_gap(const FastSum &f) {
    double n = double(f.n) + 4.0;
    double gamma = n * 0x1p-53 / (1.0 - n * 0x1p-53);
    double spread = 2.0 * ATAN2_GAP * n;
    return 4.0 * (spread + 2.0 * gamma * (f.abs + spread)) + 1e-300;
}

// The scalar code's u = S * INV_4PI + w0 (before |.|) at both ends of S_fast +- gap, and
// the interval of |u| over them.
struct WRange {
    double lo, hi;
};

static inline WRange w_range(const FastSum &f, double w0) {
    double g = fast_sum_gap(f);
    double u0 = (f.s - g) * INV_4PI + w0, u1 = (f.s + g) * INV_4PI + w0;
    if (u0 <= 0.0 && u1 >= 0.0) return {0.0, pmax(-u0, u1)};
    return {pmin(std::abs(u0), std::abs(u1)), pmax(std::abs(u0), std::abs(u1))};
}

// The near caps' solid angles summed in cap_interval's (and the voxels') order.
static inline double exact_solid_sum(double px, double py, double pz, const double *tris, const int64_t *start,
                                     const int64_t *near, int64_t nn) {
    double w = 0.0;
    for (int64_t j = 0; j < nn; ++j) {
        int64_t k = near[j];
        for (int64_t t = start[k]; t < start[k + 1]; ++t) w += solid_angle(px, py, pz, tris + 9 * t);
    }
    return w;
}

// A box's class from |w| and its radius r: 0 or 1 decided, else split: -1 where w + r < hi
// (w - r too low), -2 where not. Each value holds on one interval of w (its comparisons
// are monotone in w), so equal values at both ends of an interval hold all over it.
static inline int box_code(double w, double r, bool has, double lo, double hi) {
    if (w + r < lo) return 0;
    if (!(w + r < hi)) return -2;
    if (w - r > lo || !has) return has ? 1 : 0;  // boxes without a band voxel need only the sign
    return -1;
}

// A voxel's bits: |w| may exceed lo (bit 0), may reach hi (bit 1).
static inline int voxel_code(double w, double r0, double lo, double hi) {
    return (w + r0 > lo ? 1 : 0) | (w + r0 >= hi ? 2 : 0);
}

static nb::ndarray<nb::numpy, uint8_t> cap_classes(In<int64_t> block_origins, In<int64_t> blocks, In<double> dist,
                                                   In<double> tris, In<int64_t> start, In<double> ball_centre,
                                                   In<double> ball_radius, In<double> area, double lo, double hi,
                                                   bool exact) {
    need(block_origins, "block_origins", {-1, 3});
    int64_t nblk = block_origins.shape(0);
    need(blocks, "blocks", {-1});
    need(dist, "dist", {nblk, 512});
    need(tris, "tris", {-1, 9});
    need(ball_centre, "ball_centre", {-1, 3});
    int64_t n_caps = ball_centre.shape(0);
    need(start, "start", {n_caps + 1});
    need(ball_radius, "ball_radius", {n_caps});
    need(area, "area", {n_caps});
    int64_t nb_ = blocks.shape(0);
    auto out = new_array<uint8_t>({size_t(nb_), 512});
    const int64_t *BO = block_origins.data(), *BL = blocks.data(), *ST = start.data();
    const double *D = dist.data(), *T = tris.data(), *BC = ball_centre.data(), *BR = ball_radius.data(),
                 *A = area.data();
    uint8_t *o = out.data();
    const double big = 3.5 * std::sqrt(3.0);
    {
        nb::gil_scoped_release release;
        const bool fast = !exact && HAVE_AVX2;
        const CapSoA soa = fast ? cap_soa(T, ST, n_caps) : CapSoA{};
        std::fill(o, o + 512 * nb_, uint8_t(0));
#pragma omp parallel if(nb_ > 1)
        {
            std::vector<int64_t> near(n_caps);
#pragma omp for schedule(dynamic, 1)
            for (int64_t i = 0; i < nb_; ++i) {
                int64_t b = BL[i];
                int64_t ox = BO[3 * b], oy = BO[3 * b + 1], oz = BO[3 * b + 2];
                const double *db = D + 512 * b;
                uint8_t *oi = o + 512 * i;
                int64_t nn = 0;
                // The block's fixed part: w0 +- r0 from far and smooth caps.
                double w0 = 0.0, r0 = 0.0;
                double bcx = double(ox) + 3.5, bcy = double(oy) + 3.5, bcz = double(oz) + 3.5;
                for (int64_t k = 0; k < n_caps; ++k) {
                    double dx = bcx - BC[3 * k], dy = bcy - BC[3 * k + 1], dz = bcz - BC[3 * k + 2];
                    double d = std::sqrt(dx * dx + dy * dy + dz * dz) - BR[k] - big;
                    double bound = d <= 0.0 ? INF : A[k] * INV_4PI / (d * d);
                    if (bound <= 1e-4) {
                        r0 += bound;
                        continue;
                    }
                    int64_t one = k;
                    Interval it = cap_interval(bcx, bcy, bcz, big, T, ST, &one, 1);
                    if (it.r < 0.01) {
                        w0 += it.w;
                        r0 += it.r;
                    } else
                        near[nn++] = k;
                }
                // Boxes (x0, y0, z0, size) still to classify: a stack, 7 per level at most.
                int64_t stack[32][4];
                int top = 0;
                if (nn > 0) {
                    stack[0][0] = stack[0][1] = stack[0][2] = 0;
                    stack[0][3] = 8;
                    top = 1;
                } else {
                    // Every cap is far or smooth over the block: one interval decides, or
                    // else both bits are set (a threshold falls within 0.01 per cap of w0).
                    double w = std::abs(w0);
                    uint8_t code = w + r0 < lo ? 0 : (w + r0 < hi ? 1 : 3);
                    for (int v = 0; v < 512; ++v) oi[v] = db[v] < INF ? code : uint8_t(code & 2);
                }
                while (top > 0) {
                    --top;
                    int64_t x0 = stack[top][0], y0 = stack[top][1], z0 = stack[top][2], size = stack[top][3];
                    if (size == 1) {
                        double px = double(ox + x0), py = double(oy + y0), pz = double(oz + z0);
                        int code = -1;
                        if (fast) {
                            WRange wr = w_range(fast_solid_sum(px, py, pz, soa, near.data(), nn), w0);
                            int c0 = voxel_code(wr.lo, r0, lo, hi), c1 = voxel_code(wr.hi, r0, lo, hi);
                            if (c0 == c1) code = c0;
                        }
                        if (code < 0)
                            code = voxel_code(std::abs(exact_solid_sum(px, py, pz, T, ST, near.data(), nn) * INV_4PI + w0),
                                              r0, lo, hi);
                        oi[(x0 << 6) | (y0 << 3) | z0] = uint8_t(code);
                        continue;
                    }
                    bool has = false;
                    for (int64_t x = x0; x < x0 + size; ++x)
                        for (int64_t y = y0; y < y0 + size; ++y)
                            for (int64_t z = z0; z < z0 + size; ++z)
                                if (db[(x << 6) | (y << 3) | z] < INF) has = true;
                    double mm = 0.5 * double(size - 1);
                    double cx = double(ox + x0) + mm, cy = double(oy + y0) + mm, cz = double(oz + z0) + mm;
                    int code = -1;
                    if (!fast) {
                        Interval it = cap_interval(cx, cy, cz, mm * std::sqrt(3.0), T, ST, near.data(), nn);
                        code = box_code(std::abs(it.w + w0), it.r + r0, has, lo, hi);
                    } else {
                        double hb = mm * std::sqrt(3.0);
                        RRange rr = fast_radius(cx, cy, cz, hb, soa, near.data(), nn);
                        if (!rr.inf && !fast_meets(cx, cy, cz, hb, soa, T, ST, near.data(), nn)) {
                            double rl = rr.lo + r0, rh = rr.hi + r0;
                            WRange wr = w_range(fast_solid_sum(cx, cy, cz, soa, near.data(), nn), w0);
                            // Every zone of box_code is monotone in w and r: equal at the four
                            // corners of the interval, it holds over all of it.
                            int c0 = box_code(wr.lo, rl, has, lo, hi);
                            if (c0 != box_code(wr.hi, rh, has, lo, hi) || c0 != box_code(wr.lo, rh, has, lo, hi) ||
                                c0 != box_code(wr.hi, rl, has, lo, hi)) {
                                Interval it = cap_interval(cx, cy, cz, hb, T, ST, near.data(), nn);
                                code = box_code(std::abs(it.w + w0), it.r + r0, has, lo, hi);
                            } else
                                code = c0;
                        }
                    }
                    code = code < 0 ? -1 : code;
                    if (code >= 0) {
                        for (int64_t x = x0; x < x0 + size; ++x)
                            for (int64_t y = y0; y < y0 + size; ++y)
                                for (int64_t z = z0; z < z0 + size; ++z) oi[(x << 6) | (y << 3) | z] = uint8_t(code);
                        continue;
                    }
                    int64_t half = size / 2;
                    for (int q = 0; q < 8; ++q) {
                        stack[top][0] = x0 + half * (q >> 2);
                        stack[top][1] = y0 + half * ((q >> 1) & 1);
                        stack[top][2] = z0 + half * (q & 1);
                        stack[top][3] = half;
                        ++top;
                    }
                }
            }
        }
    }
    return out;
}

// cap_interval of all caps over balls (c, half): (w at c, radius), radius inf where a ball
// meets a cap or comes within a voxel of a cap's boundary.
static auto cap_intervals(In<double> centres, double half, In<double> tris, In<int64_t> start) {
    need(centres, "centres", {-1, 3});
    need(tris, "tris", {-1, 9});
    need(start, "start", {-1});
    int64_t n_caps = int64_t(start.shape(0)) - 1;
    if (n_caps < 0) throw std::invalid_argument("start: empty");
    const int64_t *ST = start.data();
    if (ST[0] < 0 || ST[n_caps] > int64_t(tris.shape(0))) throw std::invalid_argument("start: out of range");
    for (int64_t k = 0; k < n_caps; ++k)
        if (ST[k + 1] < ST[k]) throw std::invalid_argument("start: not ascending");
    int64_t m = centres.shape(0);
    auto w_out = new_array<double>({size_t(m)});
    auto r_out = new_array<double>({size_t(m)});
    const double *C = centres.data(), *T = tris.data();
    double *W = w_out.data(), *R = r_out.data();
    {
        nb::gil_scoped_release release;
        std::vector<int64_t> all(static_cast<size_t>(n_caps));
        std::iota(all.begin(), all.end(), int64_t(0));
#pragma omp parallel for if(m * (ST[n_caps] - ST[0]) > 4096) schedule(dynamic, 16)
        for (int64_t p = 0; p < m; ++p) {
            Interval it = cap_interval(C[3 * p], C[3 * p + 1], C[3 * p + 2], half, T, ST, all.data(), n_caps);
            W[p] = it.w;
            R[p] = it.r;
        }
    }
    return std::make_tuple(w_out, r_out);
}

static nb::ndarray<nb::numpy, bool> winding_reaches(In<double> points, In<double> tris, double level) {
    need(points, "points", {-1, 3});
    need(tris, "tris", {-1, 9});
    int64_t m = points.shape(0), f = tris.shape(0);
    auto out = new_array<bool>({size_t(m)});
    const double *P = points.data(), *T = tris.data();
    bool *o = out.data();
    {
        nb::gil_scoped_release release;
        const int64_t st[2] = {0, f}, one = 0;
        const bool fast = HAVE_AVX2;
        const CapSoA soa = fast ? cap_soa(T, st, 1) : CapSoA{};
#pragma omp parallel for if(m * f > 4096) schedule(dynamic, 16)
        for (int64_t p = 0; p < m; ++p) {
            double qx = P[3 * p], qy = P[3 * p + 1], qz = P[3 * p + 2];
            if (fast) {
                // exact_winding_numbers' value is s * INV_4PI + 0 at the ends of the interval.
                WRange wr = w_range(fast_solid_sum(qx, qy, qz, soa, &one, 1), 0.0);
                if ((wr.lo >= level) == (wr.hi >= level)) {
                    o[p] = wr.lo >= level;
                    continue;
                }
            }
            double s = 0.0;
            for (int64_t t = 0; t < f; ++t) s += solid_angle(qx, qy, qz, T + 9 * t);
            o[p] = std::abs(s * INV_4PI) >= level;
        }
    }
    return out;
}

void register_winding(nb::module_ &m) {
    m.def("winding_reaches", &winding_reaches, nb::arg("points"), nb::arg("tris"), nb::arg("level"));
    m.def("exact_winding_numbers", &exact_winding_numbers, nb::arg("points"), nb::arg("tris"));
    m.def("winding_moments", &winding_moments, nb::arg("tris"), nb::arg("node_lo"), nb::arg("node_hi"),
          nb::arg("child"), nb::arg("start"), nb::arg("count"), nb::arg("order"));
    m.def("pack_winding_tree", &pack_winding_tree, nb::arg("tris"), nb::arg("order"), nb::arg("centre"),
          nb::arg("radius"), nb::arg("normal"), nb::arg("moment"));
    m.def("fast_winding_packed", &fast_winding_packed, nb::arg("points"), nb::arg("leaf_tris"), nb::arg("child"),
          nb::arg("start"), nb::arg("count"), nb::arg("node"), nb::arg("beta"));
    m.def("block_gradient_bounds", &block_gradient_bounds, nb::arg("block_origins"), nb::arg("segments"),
          nb::arg("weights"), nb::arg("enough"));
    m.def("box_gradient_bounds", &box_gradient_bounds, nb::arg("centres"), nb::arg("half"), nb::arg("segments"),
          nb::arg("weights"));
    m.def("cell_gradient_bounds", &cell_gradient_bounds, nb::arg("block_origins"), nb::arg("segments"),
          nb::arg("weights"), nb::arg("cell"));
    m.def("cap_intervals", &cap_intervals, nb::arg("centres"), nb::arg("half"), nb::arg("tris"), nb::arg("start"));
    m.def("cap_winding_bounds", &cap_winding_bounds, nb::arg("centres"), nb::arg("half"), nb::arg("ball_centre"),
          nb::arg("ball_radius"), nb::arg("area"));
    m.def("cap_classes", &cap_classes, nb::arg("block_origins"), nb::arg("blocks"), nb::arg("dist"), nb::arg("tris"),
          nb::arg("start"), nb::arg("ball_centre"), nb::arg("ball_radius"), nb::arg("area"), nb::arg("lo"),
          nb::arg("hi"), nb::arg("exact") = false);
}

}  // namespace distmap::mesh
