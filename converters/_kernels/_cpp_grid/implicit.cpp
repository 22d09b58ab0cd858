// Implicit CSG scenes: primitive distances, the CSG min/max bound, exact re-distancing.
//
// A port of the numba kernels that were converters/_kernels/implicit.py; the scene layout
// (the compiled arrays) and every algorithm are described in that module's docstring. The
// arithmetic is kept operation for operation (float64 throughout, outputs rounded to
// float32 only where the leaves store them), so results match the numba code's bit for bit.
//
// References: A. Requicha, "Representations for rigid solids", ACM Computing Surveys 12(4),
// 1980 (CSG boundary classification); M. W. Jones, J. A. Baerentzen, M. Sramek, "3D distance
// fields: a survey of techniques and applications", IEEE TVCG 12(4), 2006 (why min/max CSG is
// only a bound); I. Quilez's closed-form primitive distances.
#include "grid_native.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace distmap::implicit {

namespace {

constexpr int64_t SPHERE = 0, BOX = 1, ROUNDED_BOX = 2, CYLINDER = 3, CAPSULE = 4, TORUS = 5;
constexpr int64_t S_PLANE = 0, S_SPHERE = 1, S_CYLINDER = 2;
constexpr int64_t OP_PRIM = 0, OP_NEG = 1, OP_MIN = 2;
constexpr int MAX_PROJECT_IT = 40, GIVE_UP_IT = 10, MAX_CURVE_IT = 80, MAX_VERTEX_IT = 40;
constexpr int64_t CHUNK = 256;
// The smallest positive double: a bound of exactly 0 given the sign zero_sign found.
constexpr double TINY = 5e-324;
constexpr double NaN = std::numeric_limits<double>::quiet_NaN();
constexpr double INF = std::numeric_limits<double>::infinity();

// Python's min/max of two floats (the first on ties), as numba compiles them.
inline double pmin(double a, double b) { return b < a ? b : a; }
inline double pmax(double a, double b) { return b > a ? b : a; }
inline double sq(double a) { return a * a; }

struct Scene {
    const int64_t *ptype;
    const double *pframe;  // (P, 12)
    const double *pscale;
    const double *pparam;  // (P, 4)
    const int64_t *prog;   // (K, 2)
    int64_t nprog;
    const int64_t *stype, *sprim, *stag;
    const double *sparam;  // (S, 12)
    const int64_t *pstart;
    int64_t npr, nsurf;
    double f(int64_t j, int q) const { return pframe[j * 12 + q]; }
    double sp(int64_t s, int q) const { return sparam[s * 12 + q]; }
};

// Per-thread scratch (the numba code's small arrays).
struct Scratch {
    std::vector<double> vals, tmp, stack, relf, pts;
    std::vector<int64_t> order, rel;
    double nrm[6][3];
    explicit Scratch(const Scene &sc)
        : vals(sc.npr), tmp(sc.npr), stack(sc.nprog + 1), relf(sc.nsurf + 1), order(sc.npr), rel(sc.nsurf + 1) {}
};

struct DG {
    double d, gx, gy, gz;
};

// ---------------------------------------------------------------------------------------
// primitives in their local frames
// ---------------------------------------------------------------------------------------
inline double local_sdf(int64_t kind, double par0, double par1, double par2, double par3, double px, double py,
                        double pz) {
    if (kind == SPHERE) return std::sqrt(px * px + py * py + pz * pz) - par0;
    if (kind == BOX || kind == ROUNDED_BOX) {
        double rr = kind == ROUNDED_BOX ? par3 : 0.0;
        double qx = std::fabs(px) - (par0 - rr);
        double qy = std::fabs(py) - (par1 - rr);
        double qz = std::fabs(pz) - (par2 - rr);
        double ox = pmax(qx, 0.0), oy = pmax(qy, 0.0), oz = pmax(qz, 0.0);
        return std::sqrt(ox * ox + oy * oy + oz * oz) + pmin(pmax(qx, pmax(qy, qz)), 0.0) - rr;
    }
    if (kind == CYLINDER) {
        double dr = std::sqrt(px * px + py * py) - par0;
        double dz = std::fabs(pz) - par1;
        double ox = pmax(dr, 0.0), oz = pmax(dz, 0.0);
        return pmin(pmax(dr, dz), 0.0) + std::sqrt(ox * ox + oz * oz);
    }
    if (kind == CAPSULE) {
        double cz = pmin(pmax(pz, -par1), par1);
        double dz = pz - cz;
        return std::sqrt(px * px + py * py + dz * dz) - par0;
    }
    if (kind == TORUS) {
        double qx = std::sqrt(px * px + py * py) - par0;
        return std::sqrt(qx * qx + pz * pz) - par1;
    }
    return pz;  // HALF_SPACE
}

inline void radial(double px, double py, double &ux, double &uy, double &r) {
    r = std::sqrt(px * px + py * py);
    if (r > 0.0) {
        ux = px / r;
        uy = py / r;
    } else {
        ux = 1.0;
        uy = 0.0;
        r = 0.0;
    }
}

DG local_sdf_grad(int64_t kind, double par0, double par1, double par2, double par3, double px, double py,
                  double pz) {
    if (kind == SPHERE) {
        double r = std::sqrt(px * px + py * py + pz * pz);
        if (r > 0.0) return {r - par0, px / r, py / r, pz / r};
        return {-par0, 1.0, 0.0, 0.0};
    }
    if (kind == BOX || kind == ROUNDED_BOX) {
        double rr = kind == ROUNDED_BOX ? par3 : 0.0;
        double sx = px >= 0.0 ? 1.0 : -1.0;
        double sy = py >= 0.0 ? 1.0 : -1.0;
        double sz = pz >= 0.0 ? 1.0 : -1.0;
        double qx = std::fabs(px) - (par0 - rr);
        double qy = std::fabs(py) - (par1 - rr);
        double qz = std::fabs(pz) - (par2 - rr);
        if (qx > 0.0 || qy > 0.0 || qz > 0.0) {
            double ox = pmax(qx, 0.0), oy = pmax(qy, 0.0), oz = pmax(qz, 0.0);
            double o = std::sqrt(ox * ox + oy * oy + oz * oz);
            return {o - rr, sx * ox / o, sy * oy / o, sz * oz / o};
        }
        if (qx >= qy && qx >= qz) return {qx - rr, sx, 0.0, 0.0};
        if (qy >= qz) return {qy - rr, 0.0, sy, 0.0};
        return {qz - rr, 0.0, 0.0, sz};
    }
    if (kind == CYLINDER) {
        double ux, uy, rho;
        radial(px, py, ux, uy, rho);
        double sz = pz >= 0.0 ? 1.0 : -1.0;
        double dr = rho - par0;
        double dz = std::fabs(pz) - par1;
        if (dr > 0.0 || dz > 0.0) {
            double ox = pmax(dr, 0.0), oz = pmax(dz, 0.0);
            double o = std::sqrt(ox * ox + oz * oz);
            return {o, ox * ux / o, ox * uy / o, oz * sz / o};
        }
        if (dr >= dz) return {dr, ux, uy, 0.0};
        return {dz, 0.0, 0.0, sz};
    }
    if (kind == CAPSULE) {
        double cz = pmin(pmax(pz, -par1), par1);
        double dz = pz - cz;
        double r = std::sqrt(px * px + py * py + dz * dz);
        if (r > 0.0) return {r - par0, px / r, py / r, dz / r};
        return {-par0, 1.0, 0.0, 0.0};
    }
    if (kind == TORUS) {
        double ux, uy, rho;
        radial(px, py, ux, uy, rho);
        double qx = rho - par0;
        double r = std::sqrt(qx * qx + pz * pz);
        if (r > 0.0) return {r - par1, qx * ux / r, qx * uy / r, pz / r};
        return {-par1, ux, uy, 0.0};
    }
    return {pz, 0.0, 0.0, 1.0};
}

inline double prim_sdf(int64_t j, double x, double y, double z, const Scene &sc) {
    double s = sc.pscale[j];
    double dx = x - sc.f(j, 9), dy = y - sc.f(j, 10), dz = z - sc.f(j, 11);
    double lx = (sc.f(j, 0) * dx + sc.f(j, 1) * dy + sc.f(j, 2) * dz) / s;
    double ly = (sc.f(j, 3) * dx + sc.f(j, 4) * dy + sc.f(j, 5) * dz) / s;
    double lz = (sc.f(j, 6) * dx + sc.f(j, 7) * dy + sc.f(j, 8) * dz) / s;
    const double *pp = sc.pparam + j * 4;
    return s * local_sdf(sc.ptype[j], pp[0], pp[1], pp[2], pp[3], lx, ly, lz);
}

DG prim_sdf_grad(int64_t j, double x, double y, double z, const Scene &sc) {
    double s = sc.pscale[j];
    double dx = x - sc.f(j, 9), dy = y - sc.f(j, 10), dz = z - sc.f(j, 11);
    double lx = (sc.f(j, 0) * dx + sc.f(j, 1) * dy + sc.f(j, 2) * dz) / s;
    double ly = (sc.f(j, 3) * dx + sc.f(j, 4) * dy + sc.f(j, 5) * dz) / s;
    double lz = (sc.f(j, 6) * dx + sc.f(j, 7) * dy + sc.f(j, 8) * dz) / s;
    const double *pp = sc.pparam + j * 4;
    DG g = local_sdf_grad(sc.ptype[j], pp[0], pp[1], pp[2], pp[3], lx, ly, lz);
    // world gradient = R @ g_local with R = Rt^T
    double wx = sc.f(j, 0) * g.gx + sc.f(j, 3) * g.gy + sc.f(j, 6) * g.gz;
    double wy = sc.f(j, 1) * g.gx + sc.f(j, 4) * g.gy + sc.f(j, 7) * g.gz;
    double wz = sc.f(j, 2) * g.gx + sc.f(j, 5) * g.gy + sc.f(j, 8) * g.gz;
    return {s * g.d, wx, wy, wz};
}

// ---------------------------------------------------------------------------------------
// the CSG program
// ---------------------------------------------------------------------------------------
inline double run(const Scene &sc, const double *vals, double *stack) {
    int64_t sp = 0;
    for (int64_t i = 0; i < sc.nprog; ++i) {
        int64_t op = sc.prog[2 * i], arg = sc.prog[2 * i + 1];
        if (op == OP_PRIM) {
            stack[sp++] = vals[arg];
        } else if (op == OP_NEG) {
            stack[sp - 1] = -stack[sp - 1];
        } else if (op == OP_MIN) {
            double m = stack[sp - arg];
            for (int64_t q = sp - arg + 1; q < sp; ++q) m = pmin(m, stack[q]);
            sp -= arg;
            stack[sp++] = m;
        } else {
            double m = stack[sp - arg];
            for (int64_t q = sp - arg + 1; q < sp; ++q) m = pmax(m, stack[q]);
            sp -= arg;
            stack[sp++] = m;
        }
    }
    return stack[0];
}

inline double bound_at(double x, double y, double z, const Scene &sc, double *vals, double *stack) {
    for (int64_t j = 0; j < sc.npr; ++j) vals[j] = prim_sdf(j, x, y, z, sc);
    return run(sc, vals, stack);
}

inline bool inside_at(double x, double y, double z, const Scene &sc, double *vals, double *stack) {
    return bound_at(x, y, z, sc, vals, stack) < 0.0;
}

// True if flipping primitive j's membership flips the CSG expression's.
bool sensitive(int64_t j, const double *vals, double *tmp, double *stack, const Scene &sc) {
    for (int64_t q = 0; q < sc.npr; ++q) tmp[q] = vals[q];
    tmp[j] = -1.0;
    bool v_in = run(sc, tmp, stack) < 0.0;
    tmp[j] = 1.0;
    return v_in != (run(sc, tmp, stack) < 0.0);
}

// ---------------------------------------------------------------------------------------
// supporting surfaces
// ---------------------------------------------------------------------------------------
inline void perp(double ax, double ay, double az, double &ux, double &uy, double &uz) {
    double ex, ey, ez;
    if (std::fabs(ax) < 0.9) {
        ex = 1.0, ey = 0.0, ez = 0.0;
    } else {
        ex = 0.0, ey = 1.0, ez = 0.0;
    }
    double d = ex * ax + ey * ay + ez * az;
    ux = ex - d * ax;
    uy = ey - d * ay;
    uz = ez - d * az;
    double n = std::sqrt(ux * ux + uy * uy + uz * uz);
    ux = ux / n;
    uy = uy / n;
    uz = uz / n;
}

DG surf_eval(int64_t s, double x, double y, double z, const Scene &sc) {
    int64_t kind = sc.stype[s];
    if (kind == S_PLANE) {
        double f = (x - sc.sp(s, 0)) * sc.sp(s, 3) + (y - sc.sp(s, 1)) * sc.sp(s, 4) + (z - sc.sp(s, 2)) * sc.sp(s, 5);
        return {f, sc.sp(s, 3), sc.sp(s, 4), sc.sp(s, 5)};
    }
    double vx = x - sc.sp(s, 0), vy = y - sc.sp(s, 1), vz = z - sc.sp(s, 2);
    if (kind == S_SPHERE) {
        double r = std::sqrt(vx * vx + vy * vy + vz * vz);
        if (r > 0.0) return {r - sc.sp(s, 7), vx / r, vy / r, vz / r};
        return {-sc.sp(s, 7), 1.0, 0.0, 0.0};
    }
    double va = vx * sc.sp(s, 3) + vy * sc.sp(s, 4) + vz * sc.sp(s, 5);
    double wx = vx - va * sc.sp(s, 3), wy = vy - va * sc.sp(s, 4), wz = vz - va * sc.sp(s, 5);
    double rho = std::sqrt(wx * wx + wy * wy + wz * wz);
    double ux, uy, uz;
    if (rho > 0.0) {
        ux = wx / rho;
        uy = wy / rho;
        uz = wz / rho;
    } else {
        perp(sc.sp(s, 3), sc.sp(s, 4), sc.sp(s, 5), ux, uy, uz);
    }
    if (kind == S_CYLINDER) return {rho - sc.sp(s, 7), ux, uy, uz};
    // S_TORUS
    double qx = rho - sc.sp(s, 6);
    double r = std::sqrt(qx * qx + va * va);
    if (r > 0.0)
        return {r - sc.sp(s, 7), (qx * ux + va * sc.sp(s, 3)) / r, (qx * uy + va * sc.sp(s, 4)) / r,
                (qx * uz + va * sc.sp(s, 5)) / r};
    return {-sc.sp(s, 7), ux, uy, uz};
}

inline double patch_gap(int64_t s, double x, double y, double z, const Scene &sc) {
    double dx = x - sc.sp(s, 8), dy = y - sc.sp(s, 9), dz = z - sc.sp(s, 10);
    return std::sqrt(dx * dx + dy * dy + dz * dz) - sc.sp(s, 11);
}

// A point on two surfaces with their normals (the numba code's 10-tuple).
struct Curve {
    bool ok;
    double px, py, pz, ax, ay, az, bx, by, bz;
};

Curve project2(int64_t s, int64_t t, double px, double py, double pz, double tol, const Scene &sc) {
    double res0 = 0.0;
    for (int it = 0; it < MAX_PROJECT_IT; ++it) {
        DG a = surf_eval(s, px, py, pz, sc);
        DG b = surf_eval(t, px, py, pz, sc);
        double f = a.d, g = b.d;
        if (std::fabs(f) <= tol && std::fabs(g) <= tol) return {true, px, py, pz, a.gx, a.gy, a.gz, b.gx, b.gy, b.gz};
        double res = std::fabs(f) + std::fabs(g);
        if (it == 0)
            res0 = res;
        else if (it >= GIVE_UP_IT && res > 1e-6 * res0)
            break;
        double ab = a.gx * b.gx + a.gy * b.gy + a.gz * b.gz;
        double det = 1.0 - ab * ab;
        if (det < 1e-12) break;
        double al = (-f + g * ab) / det;
        double be = (-g + f * ab) / det;
        px += al * a.gx + be * b.gx;
        py += al * a.gy + be * b.gy;
        pz += al * a.gz + be * b.gz;
    }
    return {false, px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
}

Curve curve_closest(int64_t s, int64_t t, double x, double y, double z, double px, double py, double pz, double tol,
                    double scale, const Scene &sc) {
    bool have_prev = false, have_k = false;
    double kx = 0.0, ky = 0.0, kz = 0.0;
    double qx = 0.0, qy = 0.0, qz = 0.0;
    double sx = 0.0, sy = 0.0, sz = 0.0;
    for (int it = 0; it < MAX_CURVE_IT; ++it) {
        Curve c = project2(s, t, px, py, pz, tol, sc);
        px = c.px, py = c.py, pz = c.pz;
        if (!c.ok) return c;
        double tx = c.ay * c.bz - c.az * c.by;
        double ty = c.az * c.bx - c.ax * c.bz;
        double tz = c.ax * c.by - c.ay * c.bx;
        double tn = std::sqrt(tx * tx + ty * ty + tz * tz);
        if (tn < 1e-6) return {false, px, py, pz, c.ax, c.ay, c.az, c.bx, c.by, c.bz};
        tx /= tn;
        ty /= tn;
        tz /= tn;
        if (have_prev) {
            if (tx * sx + ty * sy + tz * sz < 0.0) {
                tx = -tx;
                ty = -ty;
                tz = -tz;
            }
            double sig = (px - qx) * tx + (py - qy) * ty + (pz - qz) * tz;
            if (std::fabs(sig) > 1e-7 * scale) {
                kx = (tx - sx) / sig;
                ky = (ty - sy) / sig;
                kz = (tz - sz) / sig;
                have_k = true;
            }
        }
        double rx = x - px, ry = y - py, rz = z - pz;
        double step = rx * tx + ry * ty + rz * tz;
        if (std::fabs(step) <= tol) return {true, px, py, pz, c.ax, c.ay, c.az, c.bx, c.by, c.bz};
        if (have_k) {
            double den = 1.0 - (rx * kx + ry * ky + rz * kz);
            if (den > 0.25) step /= den;
        }
        qx = px, qy = py, qz = pz;
        sx = tx, sy = ty, sz = tz;
        have_prev = true;
        px += step * tx;
        py += step * ty;
        pz += step * tz;
    }
    return {false, px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
}

struct Vertex {
    bool ok;
    double px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz;
};

Vertex vertex(int64_t s, int64_t t, int64_t u, double px, double py, double pz, double tol, const Scene &sc) {
    for (int it = 0; it < MAX_VERTEX_IT; ++it) {
        DG A = surf_eval(s, px, py, pz, sc);
        DG B = surf_eval(t, px, py, pz, sc);
        DG C = surf_eval(u, px, py, pz, sc);
        double f = A.d, g = B.d, h = C.d;
        double ax = A.gx, ay = A.gy, az = A.gz, bx = B.gx, by = B.gy, bz = B.gz, cx = C.gx, cy = C.gy, cz = C.gz;
        double bcx = by * cz - bz * cy;
        double bcy = bz * cx - bx * cz;
        double bcz = bx * cy - by * cx;
        double det = ax * bcx + ay * bcy + az * bcz;
        if (std::fabs(f) <= tol && std::fabs(g) <= tol && std::fabs(h) <= tol)
            return {std::fabs(det) > 1e-6, px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz};
        if (std::fabs(det) < 1e-6) break;
        double cax = cy * az - cz * ay;
        double cay = cz * ax - cx * az;
        double caz = cx * ay - cy * ax;
        double abx = ay * bz - az * by;
        double aby = az * bx - ax * bz;
        double abz = ax * by - ay * bx;
        px -= (f * bcx + g * cax + h * abx) / det;
        py -= (f * bcy + g * cay + h * aby) / det;
        pz -= (f * bcz + g * caz + h * abz) / det;
    }
    return {false, px, py, pz, 0, 0, 0, 0, 0, 0, 0, 0, 0};
}

// ---------------------------------------------------------------------------------------
// boundary classification
// ---------------------------------------------------------------------------------------
bool on_boundary(double cx, double cy, double cz, double (*nrm)[3], int m, double eps, const Scene &sc, double *vals,
                 double *stack) {
    if (m == 1) {
        for (int q = 0; q < 3; ++q) nrm[3][q] = nrm[0][q];
    } else if (m == 2) {
        double g01 = nrm[0][0] * nrm[1][0] + nrm[0][1] * nrm[1][1] + nrm[0][2] * nrm[1][2];
        double det = 1.0 - g01 * g01;
        if (det < 1e-12) return false;
        for (int q = 0; q < 3; ++q) {
            nrm[3][q] = (nrm[0][q] - g01 * nrm[1][q]) / det;
            nrm[4][q] = (nrm[1][q] - g01 * nrm[0][q]) / det;
        }
    } else {
        double a0 = nrm[0][0], a1 = nrm[0][1], a2 = nrm[0][2];
        double b0 = nrm[1][0], b1 = nrm[1][1], b2 = nrm[1][2];
        double c0 = nrm[2][0], c1 = nrm[2][1], c2 = nrm[2][2];
        double bc0 = b1 * c2 - b2 * c1;
        double bc1 = b2 * c0 - b0 * c2;
        double bc2 = b0 * c1 - b1 * c0;
        double det = a0 * bc0 + a1 * bc1 + a2 * bc2;
        if (std::fabs(det) < 1e-6) return false;
        nrm[3][0] = bc0 / det, nrm[3][1] = bc1 / det, nrm[3][2] = bc2 / det;
        nrm[4][0] = (c1 * a2 - c2 * a1) / det;
        nrm[4][1] = (c2 * a0 - c0 * a2) / det;
        nrm[4][2] = (c0 * a1 - c1 * a0) / det;
        nrm[5][0] = (a1 * b2 - a2 * b1) / det;
        nrm[5][1] = (a2 * b0 - a0 * b2) / det;
        nrm[5][2] = (a0 * b1 - a1 * b0) / det;
    }
    double wmax = 0.0;
    for (int k = 0; k < m; ++k) wmax = pmax(wmax, std::sqrt(sq(nrm[3 + k][0]) + sq(nrm[3 + k][1]) + sq(nrm[3 + k][2])));
    double e = eps / wmax;
    bool first = false;
    for (int pattern = 0; pattern < (1 << m); ++pattern) {
        double ox = 0.0, oy = 0.0, oz = 0.0;
        for (int k = 0; k < m; ++k) {
            double sgn = ((pattern >> k) & 1) ? e : -e;
            ox += sgn * nrm[3 + k][0];
            oy += sgn * nrm[3 + k][1];
            oz += sgn * nrm[3 + k][2];
        }
        bool ins = inside_at(cx + ox, cy + oy, cz + oz, sc, vals, stack);
        if (pattern == 0)
            first = ins;
        else if (ins != first)
            return true;
    }
    return false;
}

inline bool allowed(int64_t s, int64_t t, const Scene &sc) { return sc.sprim[s] != sc.sprim[t] || sc.stag[s] != sc.stag[t]; }

// ---------------------------------------------------------------------------------------
// exact distance at one point
// ---------------------------------------------------------------------------------------
// state: best distance, point (3), normal (3)
int64_t own_points(double x, double y, double z, double eps, const Scene &sc, Scratch &w, double *state) {
    const double *vals = w.vals.data();
    for (int64_t idx = 0; idx < sc.npr; ++idx) {
        int64_t j = w.order[idx];
        double a = std::fabs(vals[j]);
        if (a >= state[0]) return idx;
        DG g = prim_sdf_grad(j, x, y, z, sc);
        double cx = x - g.d * g.gx, cy = y - g.d * g.gy, cz = z - g.d * g.gz;
        bool on;
        if (idx == 0 && std::fabs(vals[w.order[1]]) > a + 4.0 * eps) {
            on = sensitive(j, vals, w.tmp.data(), w.stack.data(), sc);
        } else {
            w.nrm[0][0] = g.gx, w.nrm[0][1] = g.gy, w.nrm[0][2] = g.gz;
            on = on_boundary(cx, cy, cz, w.nrm, 1, eps, sc, w.tmp.data(), w.stack.data());
        }
        if (on) {
            state[0] = a;
            state[1] = cx, state[2] = cy, state[3] = cz;
            state[4] = g.gx, state[5] = g.gy, state[6] = g.gz;
            return idx;
        }
    }
    return sc.npr;
}

int64_t collect(double x, double y, double z, int64_t hit, const Scene &sc, Scratch &w, double best) {
    int64_t nrel = 0;
    for (int64_t idx = 0; idx < hit; ++idx) {
        int64_t j = w.order[idx];
        if (std::fabs(w.vals[j]) >= best) break;
        for (int64_t s = sc.pstart[j]; s < sc.pstart[j + 1]; ++s) {
            DG g = surf_eval(s, x, y, z, sc);
            double lb = pmax(pmax(std::fabs(g.d), std::fabs(w.vals[j])), patch_gap(s, x, y, z, sc));
            if (lb < best) {
                w.rel[nrel] = s;
                w.relf[nrel] = lb;
                ++nrel;
            }
        }
    }
    return nrel;
}

void faces(double x, double y, double z, int64_t nrel, double eps, const Scene &sc, Scratch &w, double *state) {
    for (int64_t r = 0; r < nrel; ++r) {
        if (w.relf[r] >= state[0]) continue;
        DG g = surf_eval(w.rel[r], x, y, z, sc);
        double cx = x - g.d * g.gx, cy = y - g.d * g.gy, cz = z - g.d * g.gz;
        w.nrm[0][0] = g.gx, w.nrm[0][1] = g.gy, w.nrm[0][2] = g.gz;
        if (on_boundary(cx, cy, cz, w.nrm, 1, eps, sc, w.tmp.data(), w.stack.data())) {
            state[0] = std::fabs(g.d);
            state[1] = cx, state[2] = cy, state[3] = cz;
            state[4] = g.gx, state[5] = g.gy, state[6] = g.gz;
        }
    }
}

void edges(double x, double y, double z, int64_t nrel, double eps, double tol, double scale, const Scene &sc,
           Scratch &w, double *state, double *pts) {
    for (int64_t r1 = 0; r1 < nrel; ++r1) {
        for (int64_t r2 = r1 + 1; r2 < nrel; ++r2) {
            int64_t s = w.rel[r1], t = w.rel[r2];
            if (!allowed(s, t, sc) || pmax(w.relf[r1], w.relf[r2]) >= state[0]) continue;
            Curve c{false, 0, 0, 0, 0, 0, 0, 0, 0, 0};
            for (int seed = 0; seed < 2; ++seed) {
                DG g = surf_eval(seed == 0 ? s : t, x, y, z, sc);
                c = curve_closest(s, t, x, y, z, x - g.d * g.gx, y - g.d * g.gy, z - g.d * g.gz, tol, scale, sc);
                if (c.ok) break;
            }
            if (!c.ok) continue;
            double *p = pts + (r1 * nrel + r2) * 3;
            p[0] = c.px, p[1] = c.py, p[2] = c.pz;
            double dd = std::sqrt(sq(x - c.px) + sq(y - c.py) + sq(z - c.pz));
            if (dd < state[0]) {
                w.nrm[0][0] = c.ax, w.nrm[0][1] = c.ay, w.nrm[0][2] = c.az;
                w.nrm[1][0] = c.bx, w.nrm[1][1] = c.by, w.nrm[1][2] = c.bz;
                if (on_boundary(c.px, c.py, c.pz, w.nrm, 2, eps, sc, w.tmp.data(), w.stack.data())) {
                    state[0] = dd;
                    state[1] = c.px, state[2] = c.py, state[3] = c.pz;
                    state[4] = c.ax + c.bx, state[5] = c.ay + c.by, state[6] = c.az + c.bz;
                }
            }
        }
    }
}

void vertices(double x, double y, double z, int64_t nrel, double eps, double tol, const Scene &sc, Scratch &w,
              double *state, const double *pts) {
    for (int64_t r1 = 0; r1 < nrel; ++r1)
        for (int64_t r2 = r1 + 1; r2 < nrel; ++r2)
            for (int64_t r3 = r2 + 1; r3 < nrel; ++r3) {
                int64_t s = w.rel[r1], t = w.rel[r2], u = w.rel[r3];
                if (pmax(w.relf[r1], pmax(w.relf[r2], w.relf[r3])) >= state[0]) continue;
                if (!(allowed(s, t, sc) && allowed(s, u, sc) && allowed(t, u, sc))) continue;
                for (int seed = 0; seed < 4; ++seed) {
                    double qx, qy, qz;
                    const double *p = nullptr;
                    if (seed == 0)
                        p = pts + (r1 * nrel + r2) * 3;
                    else if (seed == 1)
                        p = pts + (r1 * nrel + r3) * 3;
                    else if (seed == 2)
                        p = pts + (r2 * nrel + r3) * 3;
                    if (p) {
                        qx = p[0], qy = p[1], qz = p[2];
                    } else {
                        qx = x, qy = y, qz = z;
                    }
                    if (qx != qx) continue;
                    Vertex v = vertex(s, t, u, qx, qy, qz, tol, sc);
                    if (!v.ok) continue;
                    double dd = std::sqrt(sq(x - v.px) + sq(y - v.py) + sq(z - v.pz));
                    if (dd >= state[0]) continue;
                    w.nrm[0][0] = v.ax, w.nrm[0][1] = v.ay, w.nrm[0][2] = v.az;
                    w.nrm[1][0] = v.bx, w.nrm[1][1] = v.by, w.nrm[1][2] = v.bz;
                    w.nrm[2][0] = v.cx, w.nrm[2][1] = v.cy, w.nrm[2][2] = v.cz;
                    if (on_boundary(v.px, v.py, v.pz, w.nrm, 3, eps, sc, w.tmp.data(), w.stack.data())) {
                        state[0] = dd;
                        state[1] = v.px, state[2] = v.py, state[3] = v.pz;
                        state[4] = v.ax + v.bx + v.cx, state[5] = v.ay + v.by + v.cy, state[6] = v.az + v.bz + v.cz;
                    }
                }
            }
}

// (found / status, d, closest point, normal)
struct Result {
    int st;
    double d, cx, cy, cz, nx, ny, nz;
};

Result exact_point(double x, double y, double z, double b, double reach, double eps, double tol, double scale,
                   const Scene &sc, Scratch &w) {
    int64_t npr = sc.npr;
    double sign = b < 0.0 ? -1.0 : 1.0;
    if (npr == 1) {
        DG g = prim_sdf_grad(0, x, y, z, sc);
        if (std::fabs(g.d) >= reach) return {0, sign * reach, NaN, NaN, NaN, NaN, NaN, NaN};
        return {1, g.d, x - g.d * g.gx, y - g.d * g.gy, z - g.d * g.gz, g.gx, g.gy, g.gz};
    }
    // insertion sort of the primitives by |distance|
    for (int64_t idx = 0; idx < npr; ++idx) {
        int64_t j = idx;
        double a = std::fabs(w.vals[idx]);
        while (j > 0 && std::fabs(w.vals[w.order[j - 1]]) > a) {
            w.order[j] = w.order[j - 1];
            --j;
        }
        w.order[j] = idx;
    }
    double state[7];
    for (double &v : state) v = NaN;
    state[0] = reach;
    int64_t hit = own_points(x, y, z, eps, sc, w, state);
    if (hit > 0) {
        int64_t nrel = collect(x, y, z, hit, sc, w, state[0]);
        faces(x, y, z, nrel, eps, sc, w, state);
        if (nrel >= 2) {
            w.pts.assign(static_cast<size_t>(nrel * nrel * 3), NaN);
            edges(x, y, z, nrel, eps, tol, scale, sc, w, state, w.pts.data());
            if (nrel >= 3) vertices(x, y, z, nrel, eps, tol, sc, w, state, w.pts.data());
        }
    }
    double best = state[0];
    if (best >= reach) return {0, sign * reach, NaN, NaN, NaN, NaN, NaN, NaN};
    double bx = state[1], by = state[2], bz = state[3];
    double nx, ny, nz;
    if (best > 0.0) {
        nx = (x - bx) / (sign * best);
        ny = (y - by) / (sign * best);
        nz = (z - bz) / (sign * best);
    } else {
        double nn = std::sqrt(sq(state[4]) + sq(state[5]) + sq(state[6]));
        nx = state[4] / nn, ny = state[5] / nn, nz = state[6] / nn;
        if (inside_at(x + eps * nx, y + eps * ny, z + eps * nz, sc, w.tmp.data(), w.stack.data())) {
            nx = -nx, ny = -ny, nz = -nz;
        }
    }
    return {1, sign * best, bx, by, bz, nx, ny, nz};
}

double zero_sign(double x, double y, double z, double eps, const Scene &sc, double *tmp, double *stack) {
    for (int k = 0; k < 8; ++k) {
        double ox = ((k & 1) ? 0.5903 : -0.5903) * eps;
        double oy = ((k & 2) ? 0.7165 : -0.7165) * eps;
        double oz = ((k & 4) ? 0.3717 : -0.3717) * eps;
        if (!inside_at(x + ox, y + oy, z + oz, sc, tmp, stack)) return 1.0;
    }
    return -1.0;
}

// status 1: exact; 0: no boundary point within reach; -1: undecided (call exact_deep).
Result fast_point(double x, double y, double z, double b, double reach, double eps, const Scene &sc, Scratch &w) {
    int64_t npr = sc.npr;
    if (npr == 1) {
        DG g = prim_sdf_grad(0, x, y, z, sc);
        if (std::fabs(g.d) >= reach) return {0, g.d, NaN, NaN, NaN, NaN, NaN, NaN};
        return {1, g.d, x - g.d * g.gx, y - g.d * g.gy, z - g.d * g.gz, g.gx, g.gy, g.gz};
    }
    const double *vals = w.vals.data();
    int64_t i1 = 0;
    double a1 = INF, a2 = INF;
    for (int64_t j = 0; j < npr; ++j) {
        double a = std::fabs(vals[j]);
        if (a < a1) {
            a2 = a1;
            a1 = a;
            i1 = j;
        } else if (a < a2) {
            a2 = a;
        }
    }
    if (a1 >= reach) return {0, 0.0, NaN, NaN, NaN, NaN, NaN, NaN};
    if (a2 <= a1 + 4.0 * eps) return {-1, 0.0, NaN, NaN, NaN, NaN, NaN, NaN};
    if (!sensitive(i1, vals, w.tmp.data(), w.stack.data(), sc)) {
        if (a2 >= reach) return {0, 0.0, NaN, NaN, NaN, NaN, NaN, NaN};
        return {-1, 0.0, NaN, NaN, NaN, NaN, NaN, NaN};
    }
    DG g = prim_sdf_grad(i1, x, y, z, sc);
    w.tmp[i1] = -1.0;
    double orient = run(sc, w.tmp.data(), w.stack.data()) < 0.0 ? 1.0 : -1.0;
    double sign = b < 0.0 ? -1.0 : 1.0;
    return {1, sign * a1, x - g.d * g.gx, y - g.d * g.gy, z - g.d * g.gz, orient * g.gx, orient * g.gy, orient * g.gz};
}

Result exact_deep(double x, double y, double z, double b, double reach, double eps, double tol, double scale,
                  const Scene &sc, Scratch &w) {
    if (reach < INF) return exact_point(x, y, z, b, reach, eps, tol, scale, sc, w);
    double r = pmax(2.0 * std::fabs(b), 1e-6 * scale);
    while (true) {
        Result res = exact_point(x, y, z, b, r, eps, tol, scale, sc, w);
        if (res.st || r == INF) return res;
        r = r < 1e12 * scale ? 4.0 * r : INF;
    }
}

Scene make_scene(In<int64_t> ptype, In<double> pframe, In<double> pscale, In<double> pparam, In<int64_t> prog,
                 In<int64_t> stype, In<int64_t> sprim, In<int64_t> stag, In<double> sparam, In<int64_t> pstart) {
    Scene sc;
    sc.npr = static_cast<int64_t>(ptype.shape(0));
    sc.nsurf = static_cast<int64_t>(stype.shape(0));
    sc.nprog = static_cast<int64_t>(prog.shape(0));
    if (pframe.ndim() != 2 || pframe.shape(0) != ptype.shape(0) || pframe.shape(1) != 12 ||
        pscale.shape(0) != ptype.shape(0) || pparam.ndim() != 2 || pparam.shape(0) != ptype.shape(0) ||
        pparam.shape(1) != 4 || prog.ndim() != 2 || prog.shape(1) != 2 || sprim.shape(0) != stype.shape(0) ||
        stag.shape(0) != stype.shape(0) || sparam.ndim() != 2 || sparam.shape(0) != stype.shape(0) ||
        sparam.shape(1) != 12 || static_cast<int64_t>(pstart.shape(0)) != sc.npr + 1)
        throw std::invalid_argument("implicit kernels: inconsistent compiled scene arrays");
    sc.ptype = ptype.data();
    sc.pframe = pframe.data();
    sc.pscale = pscale.data();
    sc.pparam = pparam.data();
    sc.prog = prog.data();
    sc.stype = stype.data();
    sc.sprim = sprim.data();
    sc.stag = stag.data();
    sc.sparam = sparam.data();
    sc.pstart = pstart.data();
    return sc;
}

}  // namespace

#define SCENE_ARGS                                                                                              \
    In<int64_t> ptype, In<double> pframe, In<double> pscale, In<double> pparam, In<int64_t> prog,            \
        In<int64_t> stype, In<int64_t> sprim, In<int64_t> stag, In<double> sparam, In<int64_t> pstart
#define SCENE_PASS ptype, pframe, pscale, pparam, prog, stype, sprim, stag, sparam, pstart

void bound_points(In<double> pts, SCENE_ARGS, Out<double> out) {
    Scene sc = make_scene(SCENE_PASS);
    int64_t m = static_cast<int64_t>(pts.shape(0));
    if (pts.ndim() != 2 || pts.shape(1) != 3 || static_cast<int64_t>(out.size()) != m)
        throw std::invalid_argument("bound_points: pts must be (M, 3) and out (M,)");
    const double *p = pts.data();
    double *o = out.data();
    int64_t nchunk = (m + CHUNK - 1) / CHUNK;
    nb::gil_scoped_release release;
#pragma omp parallel
    {
        std::vector<double> vals(sc.npr), stack(sc.nprog + 1);
#pragma omp for schedule(dynamic)
        for (int64_t c = 0; c < nchunk; ++c)
            for (int64_t i = c * CHUNK; i < std::min(m, (c + 1) * CHUNK); ++i)
                o[i] = bound_at(p[3 * i], p[3 * i + 1], p[3 * i + 2], sc, vals.data(), stack.data());
    }
}

void exact_points(In<double> pts, double reach, double eps, double tol, double scale, SCENE_ARGS, Out<double> out_d,
                  Out<double> out_c, Out<double> out_n) {
    Scene sc = make_scene(SCENE_PASS);
    int64_t m = static_cast<int64_t>(pts.shape(0));
    if (pts.ndim() != 2 || pts.shape(1) != 3 || static_cast<int64_t>(out_d.size()) != m ||
        static_cast<int64_t>(out_c.size()) != 3 * m || static_cast<int64_t>(out_n.size()) != 3 * m)
        throw std::invalid_argument("exact_points: pts must be (M, 3), out_d (M,), out_c and out_n (M, 3)");
    const double *p = pts.data();
    double *od = out_d.data(), *oc = out_c.data(), *on = out_n.data();
    int64_t nchunk = (m + CHUNK - 1) / CHUNK;
    nb::gil_scoped_release release;
#pragma omp parallel
    {
        Scratch w(sc);
#pragma omp for schedule(dynamic)
        for (int64_t c = 0; c < nchunk; ++c)
            for (int64_t i = c * CHUNK; i < std::min(m, (c + 1) * CHUNK); ++i) {
                double x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
                double *vals = w.vals.data();
                for (int64_t j = 0; j < sc.npr; ++j) vals[j] = prim_sdf(j, x, y, z, sc);
                double b = run(sc, vals, w.stack.data());
                if (b == 0.0 && sc.npr > 1) b = zero_sign(x, y, z, eps, sc, w.tmp.data(), w.stack.data()) * TINY;
                Result r = fast_point(x, y, z, b, reach, eps, sc, w);
                if (r.st == 0)
                    r.d = b >= 0.0 ? reach : -reach;
                else if (r.st < 0)
                    r = exact_deep(x, y, z, b, reach, eps, tol, scale, sc, w);
                od[i] = r.d;
                oc[3 * i] = r.cx, oc[3 * i + 1] = r.cy, oc[3 * i + 2] = r.cz;
                on[3 * i] = r.nx, on[3 * i + 1] = r.ny, on[3 * i + 2] = r.nz;
            }
    }
}

namespace {
int8_t eval_leaf(int64_t leaf, const int32_t *origins, double h, double ox, double oy, double oz, double reach,
                 double background, bool fill, bool exact, double eps, double tol, double scale, const Scene &sc,
                 Scratch &w, float *values, bool *active) {
    int n_act = 0, n_in = 0;
    int64_t i0 = origins[3 * leaf], j0 = origins[3 * leaf + 1], k0 = origins[3 * leaf + 2];
    double *vals = w.vals.data();
    for (int a = 0; a < 8; ++a) {
        double x = ox + h * static_cast<double>(i0 + a);
        for (int b = 0; b < 8; ++b) {
            double y = oy + h * static_cast<double>(j0 + b);
            for (int c = 0; c < 8; ++c) {
                double z = oz + h * static_cast<double>(k0 + c);
                int64_t off = leaf * 512 + a * 64 + b * 8 + c;
                for (int64_t j = 0; j < sc.npr; ++j) vals[j] = prim_sdf(j, x, y, z, sc);
                double bnd = run(sc, vals, w.stack.data());
                if (bnd == 0.0 && sc.npr > 1) bnd = zero_sign(x, y, z, eps, sc, w.tmp.data(), w.stack.data()) * TINY;
                bool inside = bnd < 0.0;
                double r = (fill && inside) ? INF : reach;
                bool found = false;
                double d = 0.0;
                if (std::fabs(bnd) < r) {
                    if (exact) {
                        d = bnd;
                        found = true;
                    } else {
                        Result res = fast_point(x, y, z, bnd, r, eps, sc, w);
                        d = res.d;
                        if (res.st > 0) {
                            found = true;
                        } else if (res.st < 0) {
                            res = exact_deep(x, y, z, bnd, r, eps, tol, scale, sc, w);
                            found = res.st != 0;
                            d = res.d;
                        }
                    }
                }
                if (inside) ++n_in;
                if (found && std::fabs(d) < r) {
                    values[off] = static_cast<float>(d);
                    active[off] = true;
                    ++n_act;
                } else {
                    values[off] = static_cast<float>(inside ? -background : background);
                    active[off] = false;
                }
            }
        }
    }
    if (n_act > 0) return 1;
    if (n_in == 512) return 2;
    if (n_in == 0) return 0;
    return 3;
}
}  // namespace

void eval_leaves(In<int32_t> origins, double h, double ox, double oy, double oz, double reach, double background,
                 bool fill, bool exact, double eps, double tol, double scale, SCENE_ARGS, Out<float> values,
                 Out<bool> active, Out<int8_t> status) {
    Scene sc = make_scene(SCENE_PASS);
    int64_t n = static_cast<int64_t>(origins.shape(0));
    if (origins.ndim() != 2 || origins.shape(1) != 3 || static_cast<int64_t>(values.size()) != 512 * n ||
        static_cast<int64_t>(active.size()) != 512 * n || static_cast<int64_t>(status.size()) != n)
        throw std::invalid_argument("eval_leaves: origins (N, 3), values and active (N, 512), status (N,)");
    const int32_t *o = origins.data();
    float *v = values.data();
    bool *act = active.data();
    int8_t *st = status.data();
    nb::gil_scoped_release release;
#pragma omp parallel
    {
        Scratch w(sc);
#pragma omp for schedule(dynamic)
        for (int64_t leaf = 0; leaf < n; ++leaf)
            st[leaf] = eval_leaf(leaf, o, h, ox, oy, oz, reach, background, fill, exact, eps, tol, scale, sc, w, v,
                                 act);
    }
}

void bind(nb::module_ &m) {
    using namespace nb::literals;
    m.def("bound_points", &bound_points, "pts"_a, "ptype"_a, "pframe"_a, "pscale"_a, "pparam"_a, "prog"_a,
          "stype"_a, "sprim"_a, "stag"_a, "sparam"_a, "pstart"_a, "out"_a.noconvert(),
          "CSG min/max bound at (M, 3) world points into out (M,) float64.");
    m.def("exact_points", &exact_points, "pts"_a, "reach"_a, "eps"_a, "tol"_a, "scale"_a, "ptype"_a, "pframe"_a,
          "pscale"_a, "pparam"_a, "prog"_a, "stype"_a, "sprim"_a, "stag"_a, "sparam"_a, "pstart"_a,
          "out_d"_a.noconvert(), "out_c"_a.noconvert(), "out_n"_a.noconvert(),
          "Exact signed distance, closest boundary point and outward normal at (M, 3) points.");
    m.def("eval_leaves", &eval_leaves, "origins"_a, "h"_a, "ox"_a, "oy"_a, "oz"_a, "reach"_a, "background"_a,
          "fill"_a, "exact"_a, "eps"_a, "tol"_a, "scale"_a, "ptype"_a, "pframe"_a, "pscale"_a, "pparam"_a, "prog"_a,
          "stype"_a, "sprim"_a, "stag"_a, "sparam"_a, "pstart"_a, "values"_a.noconvert(), "active"_a.noconvert(),
          "status"_a.noconvert(), "Evaluate the voxels of 8^3 leaves (see implicit.eval_leaves).");
}

}  // namespace distmap::implicit
