// Generalized winding numbers, exact (Jacobson, Kavan & Sorkine-Hornung, ACM TOG 32(4), 2013)
// and fast (Barill, Dickson, Schmidt, Levin & Jacobson, Fast winding numbers for soups and
// clouds, ACM TOG 37(4), 2018), and the Biot-Savart bounds on their gradient.
// See converters/_kernels/winding.py.
#include <nanobind/stl/tuple.h>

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

static nb::ndarray<nb::numpy, uint8_t> cap_classes(In<int64_t> block_origins, In<int64_t> blocks, In<double> dist,
                                                   In<double> tris, In<int64_t> start, In<double> ball_centre,
                                                   In<double> ball_radius, In<double> area, double lo, double hi) {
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
                        double w = 0.0;
                        for (int64_t j = 0; j < nn; ++j) {
                            int64_t k = near[j];
                            for (int64_t t = ST[k]; t < ST[k + 1]; ++t) w += solid_angle(px, py, pz, T + 9 * t);
                        }
                        w = std::abs(w * INV_4PI + w0);
                        oi[(x0 << 6) | (y0 << 3) | z0] = uint8_t((w + r0 > lo ? 1 : 0) | (w + r0 >= hi ? 2 : 0));
                        continue;
                    }
                    bool has = false;
                    for (int64_t x = x0; x < x0 + size; ++x)
                        for (int64_t y = y0; y < y0 + size; ++y)
                            for (int64_t z = z0; z < z0 + size; ++z)
                                if (db[(x << 6) | (y << 3) | z] < INF) has = true;
                    double mm = 0.5 * double(size - 1);
                    Interval it = cap_interval(double(ox + x0) + mm, double(oy + y0) + mm, double(oz + z0) + mm,
                                               mm * std::sqrt(3.0), T, ST, near.data(), nn);
                    double w = std::abs(it.w + w0);
                    double r = it.r + r0;
                    int code = -1;
                    if (w + r < lo)
                        code = 0;
                    else if (w + r < hi && (w - r > lo || !has))
                        code = has ? 1 : 0;  // boxes without a band voxel need only the sign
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

void register_winding(nb::module_ &m) {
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
    m.def("cap_winding_bounds", &cap_winding_bounds, nb::arg("centres"), nb::arg("half"), nb::arg("ball_centre"),
          nb::arg("ball_radius"), nb::arg("area"));
    m.def("cap_classes", &cap_classes, nb::arg("block_origins"), nb::arg("blocks"), nb::arg("dist"), nb::arg("tris"),
          nb::arg("start"), nb::arg("ball_centre"), nb::arg("ball_radius"), nb::arg("area"), nb::arg("lo"),
          nb::arg("hi"));
}

}  // namespace distmap::mesh
