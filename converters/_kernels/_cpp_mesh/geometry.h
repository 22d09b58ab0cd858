// Point-triangle, segment and ray-triangle primitives shared by the mesh kernels.
//
// Line for line the arithmetic of the numba kernels they replace (same operation order,
// float64 throughout, no contraction into FMA: the CMake target passes -ffp-contract=off),
// so distances, regions and winding numbers are bit for bit those of the Python reference.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

namespace distmap::mesh {

constexpr double INF = std::numeric_limits<double>::infinity();
constexpr double PI = 3.141592653589793;
constexpr double INV_4PI = 1.0 / (4.0 * PI);
constexpr int STACK = 256;  // traversal stack of a BVH of depth <= 60

// Feature of a triangle that holds the closest point (Ericson's Voronoi regions).
enum Region : int8_t {
    REGION_FACE = 0,
    REGION_VERTEX_A = 1,
    REGION_VERTEX_B = 2,
    REGION_VERTEX_C = 3,
    REGION_EDGE_AB = 4,
    REGION_EDGE_BC = 5,
    REGION_EDGE_CA = 6,
};

struct Closest {
    double d2;
    int region;
    double v, w;  // barycentric weights of b and c
};

// Closest point on segment ab to p: squared distance and t (point at a + t (b - a)).
inline double closest_point_segment(double px, double py, double pz, double ax, double ay, double az,
                                    double bx, double by, double bz, double &t) {
    double ex = bx - ax, ey = by - ay, ez = bz - az;
    double ee = ex * ex + ey * ey + ez * ez;
    t = 0.0;
    if (ee > 0.0) {
        t = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / ee;
        if (t < 0.0)
            t = 0.0;
        else if (t > 1.0)
            t = 1.0;
    }
    double qx = ax + t * ex - px, qy = ay + t * ey - py, qz = az + t * ez - pz;
    return qx * qx + qy * qy + qz * qz;
}

// Zero-area triangle: the best of its three edges (Ericson 2005, section 5.1.2).
inline Closest degenerate_closest(double px, double py, double pz, double ax, double ay, double az,
                                  double bx, double by, double bz, double cx, double cy, double cz) {
    double t_ab, t_bc, t_ca;
    double d_ab = closest_point_segment(px, py, pz, ax, ay, az, bx, by, bz, t_ab);
    double d_bc = closest_point_segment(px, py, pz, bx, by, bz, cx, cy, cz, t_bc);
    double d_ca = closest_point_segment(px, py, pz, cx, cy, cz, ax, ay, az, t_ca);
    Closest r;
    r.d2 = d_ab;
    r.v = t_ab;
    r.w = 0.0;
    r.region = (0.0 < t_ab && t_ab < 1.0) ? REGION_EDGE_AB : (t_ab <= 0.0 ? REGION_VERTEX_A : REGION_VERTEX_B);
    if (d_bc < r.d2) {
        r.d2 = d_bc;
        r.v = 1.0 - t_bc;
        r.w = t_bc;
        r.region = (0.0 < t_bc && t_bc < 1.0) ? REGION_EDGE_BC : (t_bc <= 0.0 ? REGION_VERTEX_B : REGION_VERTEX_C);
    }
    if (d_ca < r.d2) {
        r.d2 = d_ca;
        r.v = 0.0;
        r.w = 1.0 - t_ca;
        r.region = (0.0 < t_ca && t_ca < 1.0) ? REGION_EDGE_CA : (t_ca <= 0.0 ? REGION_VERTEX_C : REGION_VERTEX_A);
    }
    return r;
}

// Squared distance from p to triangle abc and the feature holding the closest point:
// Ericson's Voronoi regions (C. Ericson, Real-Time Collision Detection, 2005, 5.1.5).
inline Closest closest_point_triangle(double px, double py, double pz, double ax, double ay, double az,
                                      double bx, double by, double bz, double cx, double cy, double cz) {
    double abx = bx - ax, aby = by - ay, abz = bz - az;
    double acx = cx - ax, acy = cy - ay, acz = cz - az;
    // Zero-area triangles have no face region; Ericson's divisions would be 0/0.
    double nx = aby * acz - abz * acy;
    double ny = abz * acx - abx * acz;
    double nz = abx * acy - aby * acx;
    double nn = nx * nx + ny * ny + nz * nz;
    double scale = (abx * abx + aby * aby + abz * abz) * (acx * acx + acy * acy + acz * acz);
    // sin(angle at a) below 1e-8: the normal would be mostly rounding error.
    if (!(nn > 1e-16 * scale) || scale == 0.0)
        return degenerate_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz);

    double apx = px - ax, apy = py - ay, apz = pz - az;
    double d1 = abx * apx + aby * apy + abz * apz;
    double d2 = acx * apx + acy * apy + acz * apz;
    if (d1 <= 0.0 && d2 <= 0.0) return {apx * apx + apy * apy + apz * apz, REGION_VERTEX_A, 0.0, 0.0};

    double bpx = px - bx, bpy = py - by, bpz = pz - bz;
    double d3 = abx * bpx + aby * bpy + abz * bpz;
    double d4 = acx * bpx + acy * bpy + acz * bpz;
    if (d3 >= 0.0 && d4 <= d3) return {bpx * bpx + bpy * bpy + bpz * bpz, REGION_VERTEX_B, 1.0, 0.0};

    double vc = d1 * d4 - d3 * d2;
    if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {
        double v = d1 / (d1 - d3);
        double qx = ax + v * abx - px, qy = ay + v * aby - py, qz = az + v * abz - pz;
        return {qx * qx + qy * qy + qz * qz, REGION_EDGE_AB, v, 0.0};
    }

    double cpx = px - cx, cpy = py - cy, cpz = pz - cz;
    double d5 = abx * cpx + aby * cpy + abz * cpz;
    double d6 = acx * cpx + acy * cpy + acz * cpz;
    if (d6 >= 0.0 && d5 <= d6) return {cpx * cpx + cpy * cpy + cpz * cpz, REGION_VERTEX_C, 0.0, 1.0};

    double vb = d5 * d2 - d1 * d6;
    if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {
        double w = d2 / (d2 - d6);
        double qx = ax + w * acx - px, qy = ay + w * acy - py, qz = az + w * acz - pz;
        return {qx * qx + qy * qy + qz * qz, REGION_EDGE_CA, 0.0, w};
    }

    double va = d3 * d6 - d5 * d4;
    if (va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0) {
        double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        double qx = bx + w * (cx - bx) - px, qy = by + w * (cy - by) - py, qz = bz + w * (cz - bz) - pz;
        return {qx * qx + qy * qy + qz * qz, REGION_EDGE_BC, 1.0 - w, w};
    }

    double denom = 1.0 / (va + vb + vc);
    double v = vb * denom;
    double w = vc * denom;
    // Inside the face region the distance is the distance to the plane: exact to
    // rounding even for needle triangles.
    double s = (apx * nx + apy * ny + apz * nz);
    return {s * s / nn, REGION_FACE, v, w};
}

inline Closest closest_point_triangle(double px, double py, double pz, const double *tr) {
    return closest_point_triangle(px, py, pz, tr[0], tr[1], tr[2], tr[3], tr[4], tr[5], tr[6], tr[7], tr[8]);
}

// Signed solid angle of triangle tr seen from q, in [-2 pi, 2 pi]
// (Van Oosterom & Strackee, The solid angle of a plane triangle, IEEE TBME 30(2), 1983).
inline double solid_angle(double qx, double qy, double qz, const double *tr) {
    double ax = tr[0] - qx, ay = tr[1] - qy, az = tr[2] - qz;
    double bx = tr[3] - qx, by = tr[4] - qy, bz = tr[5] - qz;
    double cx = tr[6] - qx, cy = tr[7] - qy, cz = tr[8] - qz;
    double la = std::sqrt(ax * ax + ay * ay + az * az);
    double lb = std::sqrt(bx * bx + by * by + bz * bz);
    double lc = std::sqrt(cx * cx + cy * cy + cz * cz);
    double det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx);
    double den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb +
                  (bx * cx + by * cy + bz * cz) * la);
    if (det == 0.0 && den <= 0.0) return 0.0;  // q on the plane, outside or on it: no signed area
    return 2.0 * std::atan2(det, den);
}

// Möller-Trumbore: parameter s where the line o + s d crosses triangle tr; -inf when it
// misses the closed triangle or runs parallel to its plane (Möller & Trumbore, JGT 2(1), 1997).
inline double crossing(double ox, double oy, double oz, double dx, double dy, double dz, const double *tr) {
    double e1x = tr[3] - tr[0], e1y = tr[4] - tr[1], e1z = tr[5] - tr[2];
    double e2x = tr[6] - tr[0], e2y = tr[7] - tr[1], e2z = tr[8] - tr[2];
    double px = dy * e2z - dz * e2y;
    double py = dz * e2x - dx * e2z;
    double pz = dx * e2y - dy * e2x;
    double det = e1x * px + e1y * py + e1z * pz;
    if (det == 0.0) return -INF;
    double inv = 1.0 / det;
    double tx = ox - tr[0], ty = oy - tr[1], tz = oz - tr[2];
    double u = (tx * px + ty * py + tz * pz) * inv;
    if (u < 0.0 || u > 1.0) return -INF;
    double qx = ty * e1z - tz * e1y;
    double qy = tz * e1x - tx * e1z;
    double qz = tx * e1y - ty * e1x;
    double v = (dx * qx + dy * qy + dz * qz) * inv;
    if (v < 0.0 || u + v > 1.0) return -INF;
    return (e2x * qx + e2y * qy + e2z * qz) * inv;
}

// Python's min/max of two floats (the first argument unless the second is strictly better).
inline double pmin(double a, double b) { return b < a ? b : a; }
inline double pmax(double a, double b) { return b > a ? b : a; }

}  // namespace distmap::mesh
