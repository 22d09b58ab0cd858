// Sign by the angle-weighted pseudonormal of the closest feature (Bærentzen & Aanæs, Signed
// distance computation using the angle weighted pseudonormal, IEEE TVCG 11(3), 2005).
// See converters/_kernels/pseudonormal.py.
#include <nanobind/stl/tuple.h>

#include "common.h"
#include "geometry.h"

namespace distmap::mesh {

struct Normals {
    const double *tris, *face_n, *edge_n, *corner_n;
};

static inline int8_t sign_at(double px, double py, double pz, int64_t t, const Normals &N) {
    const double *tr = N.tris + 9 * t;
    Closest c = closest_point_triangle(px, py, pz, tr);
    if (c.d2 == 0.0) return 0;  // on the surface: no side
    double cx = tr[0] + c.v * (tr[3] - tr[0]) + c.w * (tr[6] - tr[0]);
    double cy = tr[1] + c.v * (tr[4] - tr[1]) + c.w * (tr[7] - tr[1]);
    double cz = tr[2] + c.v * (tr[5] - tr[2]) + c.w * (tr[8] - tr[2]);
    const double *n;
    if (c.region == REGION_FACE)
        n = N.face_n + 3 * t;
    else if (c.region <= REGION_VERTEX_C)
        n = N.corner_n + 9 * t + 3 * (c.region - REGION_VERTEX_A);
    else
        n = N.edge_n + 9 * t + 3 * (c.region - REGION_EDGE_AB);
    double s = (px - cx) * n[0] + (py - cy) * n[1] + (pz - cz) * n[2];
    if (s < 0.0) return -1;
    if (s > 0.0) return 1;
    return 0;
}

static Normals normals_of(In<double> &tris, In<double> &face_n, In<double> &edge_n, In<double> &corner_n) {
    need(tris, "tris", {-1, 9});
    int64_t f = tris.shape(0);
    need(face_n, "face_n", {f, 3});
    need(edge_n, "edge_n", {f, 3, 3});
    need(corner_n, "corner_n", {f, 3, 3});
    return {tris.data(), face_n.data(), edge_n.data(), corner_n.data()};
}

static nb::ndarray<nb::numpy, int8_t> pseudonormal_signs(In<int64_t> block_origins, In<int32_t> nearest,
                                                         In<double> tris, In<double> face_n, In<double> edge_n,
                                                         In<double> corner_n) {
    need(block_origins, "block_origins", {-1, 3});
    int64_t n = block_origins.shape(0);
    need(nearest, "nearest", {n, 512});
    Normals N = normals_of(tris, face_n, edge_n, corner_n);
    int64_t f = tris.shape(0);
    auto out = new_array<int8_t>({size_t(n), 512});
    const int64_t *BO = block_origins.data();
    const int32_t *NR = nearest.data();
    int8_t *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 2) schedule(dynamic, 4)
        for (int64_t b = 0; b < n; ++b)
            for (int off = 0; off < 512; ++off) {
                int64_t t = NR[512 * b + off];
                o[512 * b + off] = 0;
                if (t < 0 || t >= f) continue;
                double px = double(BO[3 * b] + (off >> 6));
                double py = double(BO[3 * b + 1] + ((off >> 3) & 7));
                double pz = double(BO[3 * b + 2] + (off & 7));
                o[512 * b + off] = sign_at(px, py, pz, t, N);
            }
    }
    return out;
}

static auto feature_normals(In<double> vertices, In<int64_t> faces, In<int64_t> ids, In<int64_t> edge_of,
                            int64_t n_edges, int64_t n_ids) {
    need(vertices, "vertices", {-1, 3});
    need(faces, "faces", {-1, 3});
    int64_t f = faces.shape(0), nv = vertices.shape(0);
    need(ids, "ids", {f, 3});
    need(edge_of, "edge_of", {f, 3});
    auto face_n = new_array<double>({size_t(f), 3});
    auto edge_n = new_array<double>({size_t(f), 3, 3});
    auto corner_n = new_array<double>({size_t(f), 3, 3});
    const double *V = vertices.data();
    const int64_t *F = faces.data(), *ID = ids.data(), *EO = edge_of.data();
    double *fn = face_n.data(), *en = edge_n.data(), *cn = corner_n.data();
    bool bad = false;
    {
        nb::gil_scoped_release release;
        for (int64_t i = 0; i < 3 * f && !bad; ++i)
            bad = F[i] < 0 || F[i] >= nv || ID[i] < 0 || ID[i] >= n_ids || EO[i] >= n_edges;
        if (!bad) {
            std::fill(fn, fn + 3 * f, 0.0);
            std::vector<double> edge_sum(3 * n_edges, 0.0), vert_sum(3 * n_ids, 0.0);
            for (int64_t t = 0; t < f; ++t) {
                const double *a = V + 3 * F[3 * t], *b = V + 3 * F[3 * t + 1], *c = V + 3 * F[3 * t + 2];
                double e1x = b[0] - a[0], e1y = b[1] - a[1], e1z = b[2] - a[2];
                double e2x = c[0] - a[0], e2y = c[1] - a[1], e2z = c[2] - a[2];
                double nx = e1y * e2z - e1z * e2y;
                double ny = e1z * e2x - e1x * e2z;
                double nz = e1x * e2y - e1y * e2x;
                double ln = std::sqrt(nx * nx + ny * ny + nz * nz);
                if (!(ln > 0.0)) continue;
                nx /= ln;
                ny /= ln;
                nz /= ln;
                fn[3 * t] = nx;
                fn[3 * t + 1] = ny;
                fn[3 * t + 2] = nz;
                for (int e = 0; e < 3; ++e) {
                    int64_t k = EO[3 * t + e];
                    if (k >= 0) {
                        edge_sum[3 * k] += nx;
                        edge_sum[3 * k + 1] += ny;
                        edge_sum[3 * k + 2] += nz;
                    }
                }
                for (int q = 0; q < 3; ++q) {
                    const double *p0 = V + 3 * F[3 * t + q], *p1 = V + 3 * F[3 * t + (q + 1) % 3],
                                 *p2 = V + 3 * F[3 * t + (q + 2) % 3];
                    double ux = p1[0] - p0[0], uy = p1[1] - p0[1], uz = p1[2] - p0[2];
                    double vx = p2[0] - p0[0], vy = p2[1] - p0[1], vz = p2[2] - p0[2];
                    double cx = uy * vz - uz * vy;
                    double cy = uz * vx - ux * vz;
                    double cz = ux * vy - uy * vx;
                    double ang = std::atan2(std::sqrt(cx * cx + cy * cy + cz * cz), ux * vx + uy * vy + uz * vz);
                    int64_t i = ID[3 * t + q];
                    vert_sum[3 * i] += ang * nx;
                    vert_sum[3 * i + 1] += ang * ny;
                    vert_sum[3 * i + 2] += ang * nz;
                }
            }
            for (int64_t t = 0; t < f; ++t)
                for (int e = 0; e < 3; ++e) {
                    int64_t k = EO[3 * t + e];
                    for (int d = 0; d < 3; ++d) en[9 * t + 3 * e + d] = k >= 0 ? edge_sum[3 * k + d] : 0.0;
                    int64_t i = ID[3 * t + e];
                    for (int d = 0; d < 3; ++d) cn[9 * t + 3 * e + d] = vert_sum[3 * i + d];
                }
        }
    }
    if (bad) throw std::invalid_argument("feature_normals: a face, id or edge index is out of range");
    return std::make_tuple(face_n, edge_n, corner_n);
}

static nb::ndarray<nb::numpy, bool> with_disagreement(In<int8_t> pn, In<bool> inside, In<bool> uncertain,
                                                      bool flip) {
    need(pn, "pn", {-1, 512});
    int64_t n = pn.shape(0);
    need(inside, "inside", {n, 512});
    need(uncertain, "uncertain", {n, 512});
    auto out = new_array<bool>({size_t(n), 512});
    const int8_t *P = pn.data();
    const bool *I = inside.data(), *U = uncertain.data();
    bool *o = out.data();
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 16) schedule(static)
        for (int64_t i = 0; i < 512 * n; ++i) {
            int8_t s = flip ? int8_t(-P[i]) : P[i];
            o[i] = U[i] || (s != 0 && (s < 0) != I[i]);
        }
    }
    return out;
}

// Voxels whose pseudonormal sign agrees and disagrees with ``inside`` (those with one).
static auto pseudonormal_agreement(In<int8_t> pn, In<bool> inside) {
    need(pn, "pn", {-1, 512});
    int64_t n = pn.shape(0);
    need(inside, "inside", {n, 512});
    const int8_t *P = pn.data();
    const bool *I = inside.data();
    int64_t agree = 0, disagree = 0;
    {
        nb::gil_scoped_release release;
#pragma omp parallel for if(n > 16) schedule(static) reduction(+ : agree, disagree)
        for (int64_t i = 0; i < 512 * n; ++i) {
            if (P[i] == 0) continue;
            if ((P[i] < 0) != I[i])
                ++disagree;
            else
                ++agree;
        }
    }
    return std::make_tuple(agree, disagree);
}

void register_pseudonormal(nb::module_ &m) {
    m.def("pseudonormal_signs", &pseudonormal_signs, nb::arg("block_origins"), nb::arg("nearest"), nb::arg("tris"),
          nb::arg("face_n"), nb::arg("edge_n"), nb::arg("corner_n"));
    m.def("feature_normals", &feature_normals, nb::arg("vertices"), nb::arg("faces"), nb::arg("ids"),
          nb::arg("edge_of"), nb::arg("n_edges"), nb::arg("n_ids"));
    m.def("with_disagreement", &with_disagreement, nb::arg("pn"), nb::arg("inside"), nb::arg("uncertain"),
          nb::arg("flip") = false);
    m.def("pseudonormal_agreement", &pseudonormal_agreement, nb::arg("pn"), nb::arg("inside"));
}

}  // namespace distmap::mesh
