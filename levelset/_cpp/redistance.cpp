// distmap.levelset._native: exact signed distance to the zero set of trilinear fields.
//
// The field F is the trilinear interpolant of a sparse grid's voxel values: inside each
// cell (the box between eight voxel centres) it is the polynomial
//   P(s) = c0 + c1 x + c2 y + c3 z + c4 xy + c5 xz + c6 yz + c7 xyz,   s = (x, y, z) in [0, 1]^3.
// A multilinear function takes its extremes at the cell's corners, so only cells whose
// corners change sign hold a piece of the zero set Z ("crossing cells").
//
// The distance from a point x to Z is the minimum over crossing cells of the distance to
// Z restricted to the cell: min |p - x| subject to P(p) = 0 and p in the cell. Each cell's
// problem is solved by Newton's method on the Lagrangian (R. I. Saye, "High-order methods
// for computing distances to implicitly defined surfaces", Commun. Appl. Math. Comput.
// Sci. 9(1), 2014, section 3) with an active set for the cell's faces: a solution that
// leaves the cell is re-solved on the face it crossed (a bilinear curve) and then on the
// edge (a linear equation), so the points found always lie on Z inside their cell and
// every distance is an upper bound that is exact at the true closest point's cell.
//
// Which cells to try: voxels within one output voxel of a crossing cell's box try every
// such cell (exact by construction); further voxels take the cells of their 26
// neighbours' closest points (first the cell where the neighbour's point, moved by the
// tangential part of the step, is expected) and walk from cell to cell across the faces
// their solutions end on or lie next to (closest-point propagation: D. L. Chopp, "Some
// improvements of the fast marching method", SIAM J. Sci. Comput. 23(1), 2001, section 3,
// and OpenVDB's primitive-index propagation in mesh-to-volume). The band grows layer by
// layer until no voxel is nearer than the cut-off, so it is complete: every voxel within
// the half-width is reached. Then (one field) each voxel a walk set is checked against every
// crossing cell within its distance (check_cells), each cell's piece searched for its
// nearest point by branch and bound where its solution ends on the cell's boundary
// (solve_cell_all); what improves is grown and repaired around and checked again.
// A cell is skipped only where a lower bound on its distance already exceeds the best found:
// its bounding sphere, and on axis-aligned grids the nearest point q of its box with
// |P(q)| / max|grad P| (the gradient's bound from the corner values' edge differences), and
// the distance to the part of its box where the linear part of P is within the bound of the
// rest (slab_bound2), so pruning never changes a result. A seed looks only for points within
// the guard that keeps it.
//
// Two fields (CSG): the zero set of min(Fa, Fb), max(Fa, Fb) or max(Fa, -Fb) is the part
// of Za where Fb has the right sign, the part of Zb where Fa has, and their intersection
// curve. A cell's solution on Za that lands where Fb has the wrong sign is re-solved with
// Pb = 0 as a second constraint (a point of the curve: the seam), so seams are distances
// to the true crease, not the chamfer that the trilinear interpolant of min/max would give.
//
// Index conventions: input index u = Ainv_in (w - t_in); the metric G = A_in^T A_in turns
// index steps into world lengths, so anisotropic and rotated grids need nothing special.
#include "distmap_native.h"
#include "grid_search.h"

#include <nanobind/stl/tuple.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <unordered_map>
#include <vector>

namespace distmap::levelset {

namespace {

constexpr double INF = std::numeric_limits<double>::infinity();

using View = GridView<float>;

// ---------------------------------------------------------------------------------------
// the trilinear polynomial of one cell
// ---------------------------------------------------------------------------------------
struct Poly {
    double c[8];
    // Corner values v[a*4 + b*2 + c] at corner offset (a, b, c).
    void set(const double *v) {
        c[0] = v[0];
        c[1] = v[4] - v[0];
        c[2] = v[2] - v[0];
        c[3] = v[1] - v[0];
        c[4] = v[6] - v[4] - v[2] + v[0];
        c[5] = v[5] - v[4] - v[1] + v[0];
        c[6] = v[3] - v[2] - v[1] + v[0];
        c[7] = v[7] - v[6] - v[5] - v[3] + v[4] + v[2] + v[1] - v[0];
    }
    double val(const double *s) const {
        double x = s[0], y = s[1], z = s[2];
        return c[0] + c[1] * x + c[2] * y + c[3] * z + c[4] * x * y + c[5] * x * z + c[6] * y * z +
               c[7] * x * y * z;
    }
    void grad(const double *s, double *g) const {
        double x = s[0], y = s[1], z = s[2];
        g[0] = c[1] + c[4] * y + c[5] * z + c[7] * y * z;
        g[1] = c[2] + c[4] * x + c[6] * z + c[7] * x * z;
        g[2] = c[3] + c[5] * x + c[6] * y + c[7] * x * y;
    }
    // Hessian (zero diagonal): H[0][1], H[0][2], H[1][2].
    void hess(const double *s, double *h) const {
        h[0] = c[4] + c[7] * s[2];
        h[1] = c[5] + c[7] * s[1];
        h[2] = c[6] + c[7] * s[0];
    }
    double scale() const { return std::fabs(c[1]) + std::fabs(c[2]) + std::fabs(c[3]) + 1e-300; }
};

// Solve the n x n system K x = r in place (partial pivoting); false if singular.
bool gauss(double K[5][5], double *r, int n) {
    for (int col = 0; col < n; ++col) {
        int piv = col;
        double best = std::fabs(K[col][col]);
        for (int row = col + 1; row < n; ++row)
            if (std::fabs(K[row][col]) > best) {
                best = std::fabs(K[row][col]);
                piv = row;
            }
        if (!(best > 1e-300)) return false;
        if (piv != col) {
            for (int j = 0; j < n; ++j) std::swap(K[col][j], K[piv][j]);
            std::swap(r[col], r[piv]);
        }
        for (int row = col + 1; row < n; ++row) {
            double f = K[row][col] / K[col][col];
            if (f == 0.0) continue;
            for (int j = col; j < n; ++j) K[row][j] -= f * K[col][j];
            r[row] -= f * r[col];
        }
    }
    for (int row = n - 1; row >= 0; --row) {
        double acc = r[row];
        for (int j = row + 1; j < n; ++j) acc -= K[row][j] * r[j];
        r[row] = acc / K[row][row];
    }
    for (int i = 0; i < n; ++i)
        if (!std::isfinite(r[i])) return false;
    return true;
}

// The KKT system of one constraint in three free coordinates, [A g; g^T 0] x = r (K, r
// as gauss takes them), by its Schur complement: A^-1 by cofactors (A symmetric), then the
// multiplier step. False where A is near singular: gauss, which pivots, takes over.
bool kkt_one(const double K[5][5], double *r) {
    const double a = K[0][0], b = K[0][1], c = K[0][2], d = K[1][1], e = K[1][2], f = K[2][2];
    const double c00 = d * f - e * e, c01 = c * e - b * f, c02 = b * e - c * d;
    const double c11 = a * f - c * c, c12 = b * c - a * e, c22 = a * d - b * b;
    const double det = a * c00 + b * c01 + c * c02;
    double amax = 0.0;
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) amax = std::max(amax, std::fabs(K[i][j]));
    if (!(std::fabs(det) > 1e-8 * amax * amax * amax)) return false;
    const double g[3] = {K[0][3], K[1][3], K[2][3]}, v[3] = {r[0], r[1], r[2]};
    // y = A^-1 v, z = A^-1 g (times det)
    const double y[3] = {c00 * v[0] + c01 * v[1] + c02 * v[2], c01 * v[0] + c11 * v[1] + c12 * v[2],
                         c02 * v[0] + c12 * v[1] + c22 * v[2]};
    const double z[3] = {c00 * g[0] + c01 * g[1] + c02 * g[2], c01 * g[0] + c11 * g[1] + c12 * g[2],
                         c02 * g[0] + c12 * g[1] + c22 * g[2]};
    const double gz = g[0] * z[0] + g[1] * z[1] + g[2] * z[2], gy = g[0] * y[0] + g[1] * y[1] + g[2] * y[2];
    const double gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
    if (!(std::fabs(gz) > 1e-8 * gg * std::fabs(det) / (amax + 1e-300))) return false;
    // g.x = -P (r[3]):  g.(y - z l)/det = r[3]  ->  l = (gy - det r[3]) / gz
    const double l = (gy - det * r[3]) / gz;
    for (int i = 0; i < 3; ++i) r[i] = (y[i] - z[i] * l) / det;
    r[3] = l;
    for (int i = 0; i < 4; ++i)
        if (!std::isfinite(r[i])) return false;
    return true;
}

struct Metric {
    double G[9];
    double dist2(const double *a, const double *b) const {
        double d0 = a[0] - b[0], d1 = a[1] - b[1], d2 = a[2] - b[2];
        return G[0] * d0 * d0 + G[4] * d1 * d1 + G[8] * d2 * d2 + 2.0 * (G[1] * d0 * d1 + G[2] * d0 * d2 + G[5] * d1 * d2);
    }
};

// Newton on the Lagrangian of  min |s - xs|_G  s.t.  P_e(s) = 0 for the neq polynomials in
// eq, with the coordinates marked fixed held where they are. When as many free coordinates
// as constraints remain the problem is a root: plain Newton on the constraints.
enum Status { FAIL = 0, OK = 1, LEFT = 2 };

Status newton(const Poly *const *eq, int neq, const bool *fixed, double *s, const double *xs, const Metric &M) {
    int fi[3], nf = 0;
    for (int a = 0; a < 3; ++a)
        if (!fixed[a]) fi[nf++] = a;
    if (nf < neq || nf == 0) return FAIL;
    double lam[2] = {0.0, 0.0};
    bool have_lam = false, on_surface = false;
    int nudges = 0;
    const int maxit = 40;
    for (int it = 0; it < maxit; ++it) {
        double P[2], g[2][3];
        for (int k = 0; k < neq; ++k) {
            P[k] = eq[k]->val(s);
            eq[k]->grad(s, g[k]);
        }
        double ds[3] = {0, 0, 0}, dl[2] = {0, 0};
        // The first steps only move onto the constraints (minimum-norm Gauss-Newton), so
        // the Lagrangian iteration starts on the surface, where it converges quadratically.
        // A start already on the constraints (a neighbour's closest point) needs none.
        if (it == 0) {
            on_surface = true;
            for (int q = 0; q < neq; ++q) on_surface = on_surface && std::fabs(P[q]) <= 1e-7 * eq[q]->scale();
        }
        bool project_only = (nf == neq) || (it < 2 && !on_surface);
        if (project_only) {
            if (neq == 1) {
                double gg = 0.0;
                for (int i = 0; i < nf; ++i) gg += g[0][fi[i]] * g[0][fi[i]];
                double tiny = 1e-8 * eq[0]->scale();
                if (!(gg > tiny * tiny)) {
                    // A critical point of the polynomial (where two zero faces meet): step
                    // towards the cell's centre and try again.
                    if (++nudges > 3) return FAIL;
                    for (int i = 0; i < nf; ++i) s[fi[i]] = 0.8 * s[fi[i]] + 0.1;
                    --it;
                    continue;
                }
                for (int i = 0; i < nf; ++i) ds[i] = -P[0] * g[0][fi[i]] / gg;
            } else {
                // J (2 x nf); dx = -J^T (J J^T)^-1 P  (nf == 2: the square solve).
                double a = 0, b = 0, c = 0;
                for (int i = 0; i < nf; ++i) {
                    a += g[0][fi[i]] * g[0][fi[i]];
                    b += g[0][fi[i]] * g[1][fi[i]];
                    c += g[1][fi[i]] * g[1][fi[i]];
                }
                double det = a * c - b * b;
                if (!(std::fabs(det) > 1e-300 * (a * c + 1e-300)) || !(std::fabs(det) > 0.0)) return FAIL;
                double y0 = (c * P[0] - b * P[1]) / det, y1 = (a * P[1] - b * P[0]) / det;
                for (int i = 0; i < nf; ++i) ds[i] = -(g[0][fi[i]] * y0 + g[1][fi[i]] * y1);
            }
        } else {
            double r[3];
            double d[3] = {s[0] - xs[0], s[1] - xs[1], s[2] - xs[2]};
            for (int a = 0; a < 3; ++a) r[a] = M.G[a * 3 + 0] * d[0] + M.G[a * 3 + 1] * d[1] + M.G[a * 3 + 2] * d[2];
            if (!have_lam) {
                // Least-squares multipliers for the current point.
                if (neq == 1) {
                    double gg = 0.0, gr = 0.0;
                    for (int i = 0; i < nf; ++i) {
                        gg += g[0][fi[i]] * g[0][fi[i]];
                        gr += g[0][fi[i]] * r[fi[i]];
                    }
                    if (!(gg > 1e-300)) return FAIL;
                    lam[0] = -gr / gg;
                } else {
                    double a = 0, b = 0, c = 0, r0 = 0, r1 = 0;
                    for (int i = 0; i < nf; ++i) {
                        a += g[0][fi[i]] * g[0][fi[i]];
                        b += g[0][fi[i]] * g[1][fi[i]];
                        c += g[1][fi[i]] * g[1][fi[i]];
                        r0 += g[0][fi[i]] * r[fi[i]];
                        r1 += g[1][fi[i]] * r[fi[i]];
                    }
                    double det = a * c - b * b;
                    if (!(std::fabs(det) > 0.0)) return FAIL;
                    lam[0] = -(c * r0 - b * r1) / det;
                    lam[1] = -(a * r1 - b * r0) / det;
                }
                have_lam = true;
            }
            double h[2][3];
            for (int k = 0; k < neq; ++k) eq[k]->hess(s, h[k]);
            // the full (symmetric, zero-diagonal) Hessians, indexed without branches
            double H[2][3][3];
            for (int k = 0; k < neq; ++k) {
                H[k][0][0] = H[k][1][1] = H[k][2][2] = 0.0;
                H[k][0][1] = H[k][1][0] = h[k][0];
                H[k][0][2] = H[k][2][0] = h[k][1];
                H[k][1][2] = H[k][2][1] = h[k][2];
            }
            int n = nf + neq;
            // (only the n x n block is read: filled below, the multipliers' block zeroed, no
            // memset of the whole array at every iteration)
            double K[5][5], rhs[5];
            for (int k = 0; k < neq; ++k)
                for (int l = 0; l < neq; ++l) K[nf + k][nf + l] = 0.0;
            for (int i = 0; i < nf; ++i) {
                for (int j = 0; j < nf; ++j) {
                    double v = M.G[fi[i] * 3 + fi[j]];
                    for (int k = 0; k < neq; ++k) v += lam[k] * H[k][fi[i]][fi[j]];
                    K[i][j] = v;
                }
                for (int k = 0; k < neq; ++k) K[i][nf + k] = K[nf + k][i] = g[k][fi[i]];
                double v = r[fi[i]];
                for (int k = 0; k < neq; ++k) v += lam[k] * g[k][fi[i]];
                rhs[i] = -v;
            }
            for (int k = 0; k < neq; ++k) rhs[nf + k] = -P[k];
            if (!(nf == 3 && neq == 1 && kkt_one(K, rhs)) && !gauss(K, rhs, n)) return FAIL;
            for (int i = 0; i < nf; ++i) ds[i] = rhs[i];
            for (int k = 0; k < neq; ++k) dl[k] = rhs[nf + k];
        }
        double dn = 0.0;
        for (int i = 0; i < nf; ++i) dn = std::max(dn, std::fabs(ds[i]));
        if (!std::isfinite(dn)) return FAIL;
        // Keep the iteration local: a cell is one unit wide.
        double k = dn > 0.5 ? 0.5 / dn : 1.0;
        for (int i = 0; i < nf; ++i) s[fi[i]] += k * ds[i];
        for (int q = 0; q < neq; ++q) lam[q] += k * dl[q];
        // Well outside the cell the minimum over the cell lies on its boundary: hand the
        // point back so the caller holds the coordinate that left on its face.
        for (int i = 0; i < nf; ++i)
            if (s[fi[i]] < -0.5 || s[fi[i]] > 1.5) return LEFT;
        if (!project_only && dn < 1e-11) break;
        if (project_only && nf == neq && dn < 1e-12) break;
    }
    for (int k = 0; k < neq; ++k) {
        double g[3];
        eq[k]->grad(s, g);
        double gn = std::sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
        if (!(std::fabs(eq[k]->val(s)) <= 1e-9 * (gn + 1e-300))) return FAIL;
    }
    return OK;
}

// ---------------------------------------------------------------------------------------
// crossing cells and the problem constants
// ---------------------------------------------------------------------------------------
struct Cell {
    int64_t key;
    int32_t o[3];
    float v[2][8];
    uint8_t cross;  // bit k: field k changes sign over the corners; bit 2 + k: and has a zero corner
};

struct Result {
    double d2 = INF;
    double s[3] = {0, 0, 0};
    int32_t cell = -1;
    int faces = 0;
    uint8_t surf = 0;  // 0, 1: a point of field 0's or 1's zero set; 2: of their intersection
    bool exact = false;  // set by the CSG shortcut (csg_shortcut): no repair sweep revisits it
};

// What the bounds read of one field's piece in one cell, formed once per cell (the same
// arithmetic as forming it at each use): the polynomial, the squared bound on its
// gradient over the box (bound2) and its slab (slab_lb2), for the problem's metric.
struct Slab {
    double w[3], n[3], A, B;
};

struct FieldAux {
    Poly P;
    double L2;
    Slab S;
};

struct Problem {
    const std::vector<Cell> *cells;
    std::vector<FieldAux> aux;  // cell ci, field k: aux[ci * nfields + k]
    std::vector<int64_t> keys;  // sorted cell keys
    Metric M;
    double Lm[9], bm[3];  // output ijk -> input index: u = Lm ijk + bm
    int nfields, op;
    double sig[2];  // feasibility: a point on field k's zero set needs sig[k] * P_other >= 0
    double rcell;   // world radius of a cell around its centre
    // Squared distance (input index units) beyond which two neighbouring voxels' closest
    // points lie on different sheets of the surface: two output voxels, at least two cells.
    double sheet2;
    bool diagonal;  // the metric has no off-diagonal terms (axis-aligned input grid)
    double cutoff;  // world half-width of the output band

    int64_t find(int64_t i, int64_t j, int64_t k) const {
        return search_key(keys.data(), (int64_t)keys.size(), pack_key(i, j, k));
    }
    // The same, searching outwards from index `from` (a nearby cell: the cells around it
    // lie a few entries away along k and j, so this takes a few probes, not log n).
    int64_t find_near(int64_t from, int64_t i, int64_t j, int64_t k) const {
        const int64_t key = pack_key(i, j, k), n = (int64_t)keys.size();
        const int64_t *K = keys.data();
        if (K[from] == key) return from;
        int64_t lo, hi;
        if (K[from] < key) {
            int64_t step = 1;
            lo = from + 1;
            hi = from + 1;
            while (hi < n && K[hi] < key) {
                lo = hi + 1;
                step <<= 1;
                hi = from + step;
            }
            hi = std::min(hi + 1, n);
        } else {
            int64_t step = 1;
            hi = from;
            lo = from - 1;
            while (lo >= 0 && K[lo] > key) {
                hi = lo;
                step <<= 1;
                lo = from - step;
            }
            lo = std::max(lo, (int64_t)0);
        }
        const int64_t *p = std::lower_bound(K + lo, K + hi, key);
        return (p < K + n && *p == key) ? (int64_t)(p - K) : -1;
    }
    void to_input(int64_t i, int64_t j, int64_t k, double *u) const {
        double a = (double)i, b = (double)j, c = (double)k;
        for (int r = 0; r < 3; ++r) u[r] = Lm[r * 3] * a + Lm[r * 3 + 1] * b + Lm[r * 3 + 2] * c + bm[r];
    }
};

// The closest point on the cell's piece of the result's zero set to xs (local coords).
bool solve_surface(const Problem &pb, const Cell &cell, const Poly *P, int k0, const double *start,
                   const double *xs, Result &out, bool curve = false, int face_axis = -1) {
    // curve: start on the intersection of both zero sets (the seam) rather than on one.
    // face_axis: start with that coordinate held where start has it (a face of the cell).
    const Poly *eq[2] = {&P[k0], curve ? &P[1 - k0] : nullptr};
    int neq = curve ? 2 : 1;
    bool fixed[3] = {face_axis == 0, face_axis == 1, face_axis == 2};
    double s[3];
    for (int a = 0; a < 3; ++a) s[a] = std::min(1.0, std::max(0.0, start[a]));
    for (int round = 0; round < 8; ++round) {
        Status st = newton(eq, neq, fixed, s, xs, pb.M);
        if (st == FAIL) return false;
        int worst = -1, nfree = 0;
        double wv = 1e-9;
        for (int a = 0; a < 3; ++a) {
            if (fixed[a]) continue;
            ++nfree;
            double v = s[a] < 0.0 ? -s[a] : (s[a] > 1.0 ? s[a] - 1.0 : 0.0);
            if (v > wv) {
                wv = v;
                worst = a;
            }
        }
        if (worst >= 0) {
            if (nfree - 1 < neq) return false;
            fixed[worst] = true;
            s[worst] = s[worst] < 0.0 ? 0.0 : 1.0;
            continue;
        }
        for (int a = 0; a < 3; ++a) s[a] = std::min(1.0, std::max(0.0, s[a]));
        if (pb.nfields == 2 && neq == 1) {
            int other = 1 - k0;
            if (pb.sig[k0] * P[other].val(s) < -1e-12 * P[other].scale()) {
                if (nfree < 2) return false;
                eq[1] = &P[other];
                neq = 2;
                continue;
            }
        }
        double d2 = pb.M.dist2(s, xs);
        if (d2 < out.d2) {
            out.d2 = d2;
            for (int a = 0; a < 3; ++a) out.s[a] = s[a];
            int f = 0;
            for (int a = 0; a < 3; ++a) {
                if (s[a] <= 1e-9) f |= 1 << (2 * a);
                if (s[a] >= 1.0 - 1e-9) f |= 2 << (2 * a);
            }
            out.faces = f;
            out.surf = (uint8_t)(neq == 2 ? 2 : k0);
        }
        return true;
    }
    return false;
}

// When the active-set chain finds nothing (the cell's piece is nearest at a corner of the
// piece), the piece's corners on the cell's edges still are points of the zero set: the
// nearest of them keeps the walk going towards the cell that holds the closest point.
bool edge_points(const Problem &pb, const Cell &cell, const Poly *P, int k0, const double *xs, Result &out) {
    bool any = false;
    // Faces whose four corners are zero lie wholly on the zero set (faces of boxes through
    // voxel centres): the projection onto the face, clamped to it, is exact.
    for (int axis = 0; axis < 3; ++axis)
        for (int side = 0; side < 2; ++side) {
            int a1 = (axis + 1) % 3, a2 = (axis + 2) % 3;
            bool zero = true;
            for (int q = 0; q < 4 && zero; ++q) {
                double c[3];
                c[axis] = side;
                c[a1] = q & 1;
                c[a2] = q >> 1;
                zero = P[k0].val(c) == 0.0;
            }
            if (!zero) continue;
            // Minimise |s - xs|_G over the face: a 2x2 solve, then clamp (exact for the
            // uniform and axis-aligned metrics; a close upper bound otherwise).
            double d[3] = {xs[0], xs[1], xs[2]};
            d[axis] = side;
            double g11 = pb.M.G[a1 * 3 + a1], g12 = pb.M.G[a1 * 3 + a2], g22 = pb.M.G[a2 * 3 + a2];
            double r1 = pb.M.G[a1 * 3 + axis] * (side - xs[axis]), r2 = pb.M.G[a2 * 3 + axis] * (side - xs[axis]);
            double det = g11 * g22 - g12 * g12;
            double s[3];
            s[axis] = side;
            s[a1] = xs[a1] - (g22 * r1 - g12 * r2) / det;
            s[a2] = xs[a2] - (g11 * r2 - g12 * r1) / det;
            s[a1] = std::min(1.0, std::max(0.0, s[a1]));
            s[a2] = std::min(1.0, std::max(0.0, s[a2]));
            if (pb.nfields == 2 && pb.sig[k0] * P[1 - k0].val(s) < 0.0) continue;
            double d2 = pb.M.dist2(s, xs);
            if (d2 < out.d2) {
                out.d2 = d2;
                for (int a = 0; a < 3; ++a) out.s[a] = s[a];
                int f = (side ? 2 : 1) << (2 * axis);
                for (int a : {a1, a2}) {
                    if (s[a] <= 1e-9) f |= 1 << (2 * a);
                    if (s[a] >= 1.0 - 1e-9) f |= 2 << (2 * a);
                }
                out.faces = f;
                out.surf = (uint8_t)k0;
                any = true;
            }
        }
    for (int axis = 0; axis < 3; ++axis) {
        int a1 = (axis + 1) % 3, a2 = (axis + 2) % 3;
        for (int q = 0; q < 4; ++q) {
            double s[3];
            s[axis] = 0.0;
            s[a1] = (double)(q & 1);
            s[a2] = (double)(q >> 1);
            double p0 = P[k0].val(s);
            s[axis] = 1.0;
            double p1 = P[k0].val(s);
            if (p0 == 0.0 && p1 == 0.0) {
                // The whole edge lies on the zero set: its nearest point.
                double e[3] = {0, 0, 0}, z[3] = {0, 0, 0};
                e[axis] = 1.0;
                double ee = pb.M.dist2(e, z), ex = 0.0;
                for (int a = 0; a < 3; ++a) {
                    double d = xs[a] - (a == axis ? 0.0 : s[a]);
                    ex += pb.M.G[axis * 3 + a] * d;
                }
                s[axis] = std::min(1.0, std::max(0.0, ex / ee));
            } else if (p0 == 0.0) {
                s[axis] = 0.0;
            } else if (p1 == 0.0) {
                s[axis] = 1.0;
            } else if ((p0 < 0.0) == (p1 < 0.0)) {
                continue;
            } else {
                s[axis] = p0 / (p0 - p1);
            }
            if (pb.nfields == 2 && pb.sig[k0] * P[1 - k0].val(s) < 0.0) continue;
            double d2 = pb.M.dist2(s, xs);
            if (d2 < out.d2) {
                out.d2 = d2;
                for (int a = 0; a < 3; ++a) out.s[a] = s[a];
                out.faces = (s[a1] > 0.5 ? 2 : 1) << (2 * a1) | (s[a2] > 0.5 ? 2 : 1) << (2 * a2);
                out.surf = (uint8_t)k0;
                any = true;
            }
        }
    }
    return any;
}

// A lower bound on the squared distance from xs (the cell's local coordinates) to the
// cell's piece of the zero set, for axis-aligned metrics (pb.diagonal).
double grad_bound2(const Problem &pb, const float *w) {
    double m[3] = {0, 0, 0};
    for (int e = 0; e < 4; ++e) {
        // corners a*4 + b*2 + c: the x-edges join e and e + 4, y-edges ey and ey + 2,
        // z-edges ez and ez + 1
        int ex = e, ey = (e & 1) | ((e & 2) << 1), ez = e << 1;
        m[0] = std::max(m[0], std::fabs((double)w[ex + 4] - w[ex]));
        m[1] = std::max(m[1], std::fabs((double)w[ey + 2] - w[ey]));
        m[2] = std::max(m[2], std::fabs((double)w[ez + 1] - w[ez]));
    }
    return m[0] * m[0] / pb.M.G[0] + m[1] * m[1] / pb.M.G[4] + m[2] * m[2] / pb.M.G[8];
}

double bound2(const Problem &pb, int32_t ci, const double *xs) {
    // A sharper bound (axis-aligned metrics): q, the nearest point of the cell's box,
    // is xs clamped, and every point p of the box has |xs - p|^2 >= |xs - q|^2 +
    // |q - p|^2 (projection onto a convex set); a zero p of P_k is at least
    // |P_k(q)| / L_k from q, L_k bounding |grad P_k| over the box (each partial
    // derivative is multilinear in the others, so its extremes are edge differences).
    double q[3], b2 = 0.0;
    for (int a = 0; a < 3; ++a) {
        q[a] = std::min(1.0, std::max(0.0, xs[a]));
        b2 += pb.M.G[a * 4] * (xs[a] - q[a]) * (xs[a] - q[a]);
    }
    double lb2 = INF;
    const Cell &c = (*pb.cells)[ci];
    for (int k = 0; k < pb.nfields; ++k) {
        if (!(c.cross & (1 << k))) continue;
        const FieldAux &X = pb.aux[(size_t)ci * pb.nfields + k];
        const double L2 = X.L2;
        double pq = X.P.val(q);
        lb2 = std::min(lb2, L2 > 0.0 ? pq * pq / L2 : 0.0);
    }
    // (a little slack for the rounding of the bound itself)
    return (b2 + lb2) * (1.0 - 1e-9);
}

// A sharper lower bound than bound2 (axis-aligned metrics), for cells that bound2 keeps:
// the piece of P_k = 0 in the cell lies in the slab where the linear part of P_k about the
// cell's centre m is within R of zero, R bounding the rest over the box (the bilinear and
// trilinear terms: P = P(m) + grad P(m).(s - m) + c4' ab + c5' ac + c6' bc + c7 abc with
// a, b, c = s - m in [-1/2, 1/2] and c4' = c4 + c7 / 2, ...). The distance from xs to the
// intersection of the box and the slab is a convex problem with one linear constraint: in
// coordinates where the metric is the identity its solution is clamp(xs - mu n) for the
// mu that puts it on the slab's near face (a piecewise linear equation in mu, solved
// across its breakpoints). Where the surface is nearly flat the slab is thin, so a cell
// beside the one holding the closest point is pruned by how far its box lies to the side,
// which bound2 (the box distance plus |P(q)| / max|grad P|) cannot see.
// The bound for one polynomial on the unit box, metric diag(Gd).
// What of it depends on the polynomial alone (the slab, in the scaled coordinates).
Slab slab_of(const double *Gd, const Poly &Pk) {
    Slab S;
    for (int a = 0; a < 3; ++a) S.w[a] = std::sqrt(Gd[a]);
    const double *cc = Pk.c;
    const double m[3] = {0.5, 0.5, 0.5};
    double g[3];
    Pk.grad(m, g);
    const double pm = Pk.val(m);
    double R = 0.25 * (std::fabs(cc[4] + 0.5 * cc[7]) + std::fabs(cc[5] + 0.5 * cc[7]) +
                       std::fabs(cc[6] + 0.5 * cc[7])) +
               0.125 * std::fabs(cc[7]);
    // Slack for rounding and for the solver's points, zeros only to 1e-9 |grad P|.
    R = R * (1.0 + 1e-9) + 1e-8 * (std::fabs(g[0]) + std::fabs(g[1]) + std::fabs(g[2]) + 4.0 * R + std::fabs(pm));
    // n.y in [A, B] in the scaled coordinates y = w s.
    double k0 = pm;
    for (int a = 0; a < 3; ++a) {
        S.n[a] = g[a] / S.w[a];
        k0 -= g[a] * 0.5;
    }
    S.A = -R - k0;
    S.B = R - k0;
    return S;
}

double slab_lb2(const Slab &S, const double *xs) {
    const double *w = S.w, *n = S.n;
    const double A = S.A, B = S.B;
    double y0[3];
    for (int a = 0; a < 3; ++a) y0[a] = w[a] * xs[a];
    {
        double q[3], phi0 = 0.0, b2 = 0.0;
        for (int a = 0; a < 3; ++a) {
            q[a] = std::min(w[a], std::max(0.0, y0[a]));
            phi0 += n[a] * q[a];
            b2 += (q[a] - y0[a]) * (q[a] - y0[a]);
        }
        if (phi0 >= A && phi0 <= B) return b2;
        // Move along v (-n above the slab, +n below) until n.clamp(y0 + lam v) reaches T.
        const bool above = phi0 > B;
        const double T = above ? B : A;
        double v[3];
        for (int a = 0; a < 3; ++a) v[a] = above ? -n[a] : n[a];
        double bp[7];
        int nb = 0;
        for (int a = 0; a < 3; ++a) {
            if (v[a] == 0.0) continue;
            const double l1 = -y0[a] / v[a], l2 = (w[a] - y0[a]) / v[a];
            if (l1 > 0.0 && std::isfinite(l1)) bp[nb++] = l1;
            if (l2 > 0.0 && std::isfinite(l2)) bp[nb++] = l2;
        }
        std::sort(bp, bp + nb);
        auto phi = [&](double lam) {
            double f = 0.0;
            for (int a = 0; a < 3; ++a) f += n[a] * std::min(w[a], std::max(0.0, y0[a] + lam * v[a]));
            return f;
        };
        double lp = 0.0, fp = phi0, lam = -1.0;
        for (int e = 0; e < nb; ++e) {
            const double fe = phi(bp[e]);
            if (above ? fe <= T : fe >= T) {
                lam = fe != fp ? lp + (T - fp) * (bp[e] - lp) / (fe - fp) : bp[e];
                lam = std::min(bp[e], std::max(lp, lam));
                break;
            }
            lp = bp[e];
            fp = fe;
        }
        // (no crossing: the slab misses the box, which a crossing cell's piece cannot, save
        // by rounding: fall back to the box distance)
        if (!(lam >= 0.0)) return b2;
        double d2 = 0.0;
        for (int a = 0; a < 3; ++a) {
            const double ya = std::min(w[a], std::max(0.0, y0[a] + lam * v[a]));
            d2 += (ya - y0[a]) * (ya - y0[a]);
        }
        return std::max(d2, b2);
    }
}

double slab_lb2(const double *Gd, const Poly &Pk, const double *xs) { return slab_lb2(slab_of(Gd, Pk), xs); }

double slab_bound2(const Problem &pb, int32_t ci, const double *xs) {
    const Cell &c = (*pb.cells)[ci];
    double lb = INF;
    for (int k = 0; k < pb.nfields; ++k) {
        if (!(c.cross & (1 << k))) continue;
        lb = std::min(lb, slab_lb2(pb.aux[(size_t)ci * pb.nfields + k].S, xs));
    }
    return lb * (1.0 - 1e-9);
}

// Best point of cell ci for input-index point u; updates best, returns whether it improved.
// Whether cell c's piece is provably no nearer to xs (its local coordinates) than d2 (the
// bounds above); sets P to the cell's polynomials when it is not.
bool pruned(const Problem &pb, int32_t ci, const double *xs, double d2, Poly *P) {
    // The cell's box is no nearer than its centre minus its radius.
    double ctr[3] = {0.5, 0.5, 0.5};
    double dc = std::sqrt(pb.M.dist2(ctr, xs)) - pb.rcell;
    if (dc > 0.0 && dc * dc >= d2) return true;
    for (int k = 0; k < pb.nfields; ++k) P[k] = pb.aux[(size_t)ci * pb.nfields + k].P;
    if (pb.diagonal && bound2(pb, ci, xs) >= d2) return true;
    if (pb.diagonal && d2 < INF && slab_bound2(pb, ci, xs) >= d2) return true;
    return false;
}

// A box of the branch and bound of solve_cell_all: a cube [lo, lo + w]^3 of the cell's
// local coordinates and its corner values (a child's are its parent's at the 27 points of
// the halving lattice, which for a multilinear polynomial are the means of the corner
// values of the edge, face or box they sit in the middle of).
struct SubBox {
    double lo[3], w;
    int depth;
    double v[8];
};

constexpr int SUB_DEPTH = 3;

// Whether the box can hold no point of the piece of P nearer to xs than sqrt(target): no
// sign change at its corners, or its box distance, its gradient bound or its slab (on the
// box's own polynomial) reaching the target. qp: the box's point nearest xs. `zeros`: a
// corner value of zero counts as a point of the piece (a box of the branch and bound after
// a solve may drop it: the solve and the box beside it find that point).
bool sub_box_pruned(const Problem &pb, const Poly &P, const SubBox &bx, const double *xs, double target,
                    double *qp, bool zeros = false) {
    const double *v = bx.v;
    for (int a = 0; a < 3; ++a) qp[a] = std::min(bx.lo[a] + bx.w, std::max(bx.lo[a], xs[a]));
    double b2 = 0.0;
    for (int a = 0; a < 3; ++a) b2 += pb.M.G[a * 4] * (xs[a] - qp[a]) * (xs[a] - qp[a]);
    // (the box no nearer than the bound to beat: the bounds below could not keep it)
    if (bx.depth > 0 && b2 * (1.0 - 1e-9) >= target) return true;
    bool neg = false, pos = false;
    for (int q = 0; q < 8; ++q) {
        neg = neg || v[q] < 0.0 || (zeros && v[q] == 0.0);
        pos = pos || v[q] > 0.0 || (zeros && v[q] == 0.0);
    }
    if (!(neg && pos)) return true;
    if (bx.depth == 0) return false;
    double xt[3], Gs[3];
    for (int a = 0; a < 3; ++a) {
        xt[a] = (xs[a] - bx.lo[a]) / bx.w;
        Gs[a] = pb.M.G[a * 4] * bx.w * bx.w;
    }
    // (the box's own polynomial, in its own unit coordinates)
    Poly Q;
    Q.set(v);
    double L2 = 0.0, m[3] = {0, 0, 0};
    for (int e = 0; e < 4; ++e) {
        const int ex = e, ey = (e & 1) | ((e & 2) << 1), ez = e << 1;
        m[0] = std::max(m[0], std::fabs(v[ex + 4] - v[ex]));
        m[1] = std::max(m[1], std::fabs(v[ey + 2] - v[ey]));
        m[2] = std::max(m[2], std::fabs(v[ez + 1] - v[ez]));
    }
    for (int a = 0; a < 3; ++a) L2 += m[a] * m[a] / Gs[a];
    const double pq = P.val(qp);
    // (the max of the two bounds, the slab's formed only where the other keeps it)
    if ((b2 + (L2 > 0.0 ? pq * pq / L2 : 0.0)) * (1.0 - 1e-9) >= target) return true;
    return slab_lb2(Gs, Q, xt) * (1.0 - 1e-9) >= target;
}

// The cell's whole box, with its corner values.
SubBox root_box(const Poly &P) {
    SubBox b{{0.0, 0.0, 0.0}, 1.0, 0, {}};
    for (int q = 0; q < 8; ++q) {
        const double p[3] = {(double)(q >> 2 & 1), (double)(q >> 1 & 1), (double)(q & 1)};
        b.v[q] = P.val(p);
    }
    return b;
}

// Push the box's eight children (halves along each axis) onto the stack.
void push_children(const SubBox &bx, SubBox *stack, int &ns) {
    const double *v = bx.v;
    const double h = 0.5 * bx.w;
    double L[3][3][3];
    for (int q = 0; q < 8; ++q) L[2 * (q >> 2 & 1)][2 * (q >> 1 & 1)][2 * (q & 1)] = v[q];
    for (int a = 0; a < 3; a += 2)
        for (int b = 0; b < 3; b += 2) {
            L[a][b][1] = 0.5 * (L[a][b][0] + L[a][b][2]);
            L[a][1][b] = 0.5 * (L[a][0][b] + L[a][2][b]);
            L[1][a][b] = 0.5 * (L[0][a][b] + L[2][a][b]);
        }
    for (int a = 0; a < 3; a += 2) {
        L[a][1][1] = 0.25 * (L[a][0][0] + L[a][0][2] + L[a][2][0] + L[a][2][2]);
        L[1][a][1] = 0.25 * (L[0][a][0] + L[0][a][2] + L[2][a][0] + L[2][a][2]);
        L[1][1][a] = 0.25 * (L[0][0][a] + L[0][2][a] + L[2][0][a] + L[2][2][a]);
    }
    L[1][1][1] = 0.125 * (v[0] + v[1] + v[2] + v[3] + v[4] + v[5] + v[6] + v[7]);
    for (int q = 0; q < 8; ++q) {
        const int qa = q >> 2 & 1, qb = q >> 1 & 1, qc = q & 1;
        SubBox &ch = stack[ns++];
        ch.lo[0] = bx.lo[0] + h * qa;
        ch.lo[1] = bx.lo[1] + h * qb;
        ch.lo[2] = bx.lo[2] + h * qc;
        ch.w = h;
        ch.depth = bx.depth + 1;
        for (int t = 0; t < 8; ++t) ch.v[t] = L[qa + (t >> 2 & 1)][qb + (t >> 1 & 1)][qc + (t & 1)];
    }
}

// Whether the bounds of the subdivision alone show that no point of the cell's piece lies
// nearer to xs than sqrt(d2): every box down to the deepest level pruned at d2 (a box
// budget caps the work; out of budget, or a deepest box kept, says no). Then no solve of
// the cell can return a point nearer than d2, the solve from the voxel nor those of the
// branch and bound, which look for points nearer still.
bool no_point_within(const Problem &pb, const Cell &c, const Poly *P, const double *xs, double d2) {
    constexpr int BUDGET = 96;
    int visited = 0;
    for (int k = 0; k < pb.nfields; ++k) {
        if (!(c.cross & (1 << k))) continue;
        SubBox stack[7 * SUB_DEPTH + 1];
        int ns = 0;
        push_children(root_box(P[k]), stack, ns);
        while (ns > 0) {
            const SubBox bx = stack[--ns];
            if (++visited > BUDGET) return false;
            double qp[3];
            if (sub_box_pruned(pb, P[k], bx, xs, d2, qp, true)) continue;
            if (bx.depth == SUB_DEPTH) return false;
            push_children(bx, stack, ns);
        }
    }
    return true;
}

// no_point_within where it applies: axis-aligned metrics, a finite distance to beat, and
// not one of a ten-thousandth of a cell, where the bounds' rounding slack is no longer small
// against it.
bool ruled_out(const Problem &pb, const Cell &c, const Poly *P, const double *xs, double d2) {
    return pb.diagonal && d2 < INF && d2 > 1e-8 * pb.rcell * pb.rcell && no_point_within(pb, c, P, xs, d2);
}

bool solve_cell(const Problem &pb, int32_t ci, const double *start, const double *u, Result &best) {
    const Cell &c = (*pb.cells)[ci];
    double xs[3] = {u[0] - c.o[0], u[1] - c.o[1], u[2] - c.o[2]};
    Poly P[2];
    if (pruned(pb, ci, xs, best.d2, P)) return false;
    Result r;
    r.d2 = best.d2;
    bool any = false;
    for (int k = 0; k < pb.nfields; ++k) {
        if (!(c.cross & (1 << k))) continue;
        Result t;
        t.d2 = r.d2;
        // A second start, the voxel itself (clamped to the cell), unless it was the first.
        bool same = true;
        for (int a = 0; a < 3; ++a)
            same = same && std::min(1.0, std::max(0.0, start[a])) == std::min(1.0, std::max(0.0, xs[a]));
        bool found = solve_surface(pb, c, P, k, start, xs, t) || (!same && solve_surface(pb, c, P, k, xs, xs, t));
        if ((c.cross >> 2) & (1 << k)) found = edge_points(pb, c, P, k, xs, t) || found;
        else if (!found) found = edge_points(pb, c, P, k, xs, t);
        if (found && t.d2 < r.d2) {
            r = t;
            any = true;
        }
    }
    if ((c.cross & 3) == 3) {
        // Both zero sets cross the cell: the seam's nearest point is a candidate of its own
        // (the active set above reaches it only when its first point is on the wrong side).
        Result t;
        t.d2 = r.d2;
        bool same = true;
        for (int a = 0; a < 3; ++a)
            same = same && std::min(1.0, std::max(0.0, start[a])) == std::min(1.0, std::max(0.0, xs[a]));
        bool found = solve_surface(pb, c, P, 0, start, xs, t, true) ||
                     (!same && solve_surface(pb, c, P, 0, xs, xs, t, true));
        if (found && t.d2 < r.d2) {
            r = t;
            any = true;
        }
    }
    if (any && r.d2 < best.d2) {
        best = r;
        best.cell = ci;
        return true;
    }
    return false;
}

// Walk from the start cells across the faces the solutions end on.
constexpr double NEAR_FACE = 0.05;
void walk(const Problem &pb, const int32_t *starts, const float (*start_s)[3], int nstart, const double *u,
          Result &best, double ring_d2 = -1.0) {
    constexpr int CAP = 64;
    int32_t visited[CAP];
    int nvis = 0;
    int32_t qc[CAP];
    double qs[CAP][3];
    int qh = 0, qt = 0;
    for (int i = 0; i < nstart && qt < CAP; ++i) {
        qc[qt] = starts[i];
        for (int a = 0; a < 3; ++a) qs[qt][a] = start_s[i][a];
        ++qt;
    }
    int rings = 0;
    int32_t ringed = -1;
    for (;;) {
        if (qh >= qt || nvis >= CAP) {
            // The queue ran dry on a point on a cell's boundary: a minimum inside a cell would
            // lie in its interior (save at a crease), so look at the whole ring of cells
            // around the best one before giving up (a greedy walk can stall on a corner).
            if (best.cell < 0 || !best.faces || best.cell == ringed || rings >= 3) break;
            // (a voxel the check will search needs only a near point from the walk)
            if (best.d2 <= ring_d2) break;
            ringed = best.cell;
            ++rings;
            qh = qt = 0;
            const Cell &c = (*pb.cells)[best.cell];
            for (int q = 0; q < 27; ++q) {
                if (q == 13) continue;
                int d[3] = {q / 9 - 1, (q / 3) % 3 - 1, q % 3 - 1};
                int64_t n = pb.find_near(best.cell, c.o[0] + d[0], c.o[1] + d[1], c.o[2] + d[2]);
                if (n < 0) continue;
                if (std::find(visited, visited + nvis, (int32_t)n) != visited + nvis) continue;
                qc[qt] = (int32_t)n;
                for (int a = 0; a < 3; ++a) qs[qt][a] = best.s[a] - d[a];
                ++qt;
            }
            if (qt == 0) break;
            nvis = std::min(nvis, CAP - 27);
        }
        int32_t ci = qc[qh];
        double s0[3] = {qs[qh][0], qs[qh][1], qs[qh][2]};
        ++qh;
        if (std::find(visited, visited + nvis, ci) != visited + nvis) continue;
        visited[nvis++] = ci;
        if (!solve_cell(pb, ci, s0, u, best)) continue;
        // Cross the faces the point lies on, and those it lies within NEAR_FACE of: where
        // a crease of the trilinear surface runs along a face, the pieces on either side
        // each have a local minimum next to it, and the nearer may be across the face.
        int f = best.faces;
        for (int a = 0; a < 3; ++a) {
            if (best.s[a] < NEAR_FACE) f |= 1 << (2 * a);
            if (best.s[a] > 1.0 - NEAR_FACE) f |= 2 << (2 * a);
        }
        if (!f) continue;
        const Cell &c = (*pb.cells)[ci];
        int dir[3];
        for (int a = 0; a < 3; ++a) dir[a] = (f >> (2 * a) & 1) ? -1 : ((f >> (2 * a) & 2) ? 1 : 0);
        for (int m = 1; m < 8; ++m) {
            int d[3];
            bool okm = true;
            for (int a = 0; a < 3; ++a) {
                d[a] = (m >> a & 1) ? dir[a] : 0;
                if ((m >> a & 1) && dir[a] == 0) okm = false;
            }
            if (!okm) continue;
            int64_t n = pb.find_near(ci, c.o[0] + d[0], c.o[1] + d[1], c.o[2] + d[2]);
            if (n < 0 || qt >= CAP) continue;
            qc[qt] = (int32_t)n;
            for (int a = 0; a < 3; ++a) qs[qt][a] = best.s[a] - d[a];
            ++qt;
        }
    }
}

// ---------------------------------------------------------------------------------------
// the final check of grown voxels: every cell that may hold a nearer point
// ---------------------------------------------------------------------------------------
// A grown voxel's closest point is the end of a walk from its neighbours' points: on a
// smooth surface the nearest, but on a crumpled one (a filtered scan) the walk can end on a
// local minimum while a nearer piece lies where no walk from the neighbours leads. So each
// grown voxel is checked against every crossing cell within its distance: the cells of the
// input columns (i, j) within reach, each pruned by the bounds of `pruned` and solved only
// where they cannot rule it out. Most cells fall to the bounds (the nearest piece of a
// smooth surface is the one already found), so the check costs bound evaluations, not solves.

inline int64_t unpack(int64_t key, int axis) {
    int shift = (2 - axis) * (int)KEY_BITS;
    return ((key >> shift) & KEY_MASK) - KEY_BIAS;
}

// The first index of the sorted keys[from, n) that is >= key, searching outwards from
// `from` (keys[from - 1] < key): consecutive columns of one block lie close together.
inline int64_t gallop(const int64_t *K, int64_t from, int64_t n, int64_t key) {
    int64_t lo = from, step = 1, hi = from;
    while (hi < n && K[hi] < key) {
        lo = hi + 1;
        hi = from + step;
        step <<= 1;
    }
    hi = std::min(hi, n);
    return (int64_t)(std::lower_bound(K + lo, K + hi, key) - K);
}

// The crossing cells that the voxels of one output block can reach within `reach` (world
// units), column by column: cells (i, j, k) with k in the block's reach are the keys
// [beg, end) of column (i - i0) * nj + (j - j0).
struct Columns {
    int64_t i0 = 0, j0 = 0, ni = 0, nj = 0;
    std::vector<int32_t> beg, end;
};

void block_columns(const Problem &pb, const double *ginv, int64_t bx, int64_t by, int64_t bz, double reach,
                   Columns &C) {
    double lo[3] = {INF, INF, INF}, hi[3] = {-INF, -INF, -INF};
    for (int q = 0; q < 8; ++q) {
        double u[3];
        pb.to_input(bx * 8 + 7 * (q >> 2), by * 8 + 7 * ((q >> 1) & 1), bz * 8 + 7 * (q & 1), u);
        for (int a = 0; a < 3; ++a) {
            lo[a] = std::min(lo[a], u[a]);
            hi[a] = std::max(hi[a], u[a]);
        }
    }
    int64_t c0[3], c1[3];
    for (int a = 0; a < 3; ++a) {
        // (a cell [o, o + 1] meets [lo - e, hi + e] where o >= ceil(lo - e) - 1, o <= floor(hi + e))
        const double e = reach * std::sqrt(ginv[a * 4]) * (1.0 + 1e-9) + 1e-9;
        c0[a] = (int64_t)std::ceil(lo[a] - e) - 1;
        c1[a] = (int64_t)std::floor(hi[a] + e);
    }
    C.i0 = c0[0];
    C.j0 = c0[1];
    C.ni = c1[0] - c0[0] + 1;
    C.nj = c1[1] - c0[1] + 1;
    // (one pass over the keys of each plane i within the columns' j range, rather than two
    // searches per column: on a coarse output the reach spans hundreds of columns a side,
    // most of them empty; a column's cells within the k range are consecutive keys)
    C.beg.assign((size_t)(C.ni * C.nj), 0);
    C.end.assign((size_t)(C.ni * C.nj), 0);
    const int64_t *K = pb.keys.data(), n = (int64_t)pb.keys.size();
    int64_t pos = std::lower_bound(K, K + n, pack_key(c0[0], c0[1], c0[2])) - K;
    for (int64_t i = 0; i < C.ni; ++i) {
        const int64_t b = gallop(K, pos, n, pack_key(c0[0] + i, c0[1], c0[2]));
        const int64_t e = gallop(K, b, n, pack_key(c0[0] + i, c1[1], c1[2] + 1));
        for (int64_t q = b; q < e; ++q) {
            const int64_t kk = unpack(K[q], 2);
            if (kk < c0[2] || kk > c1[2]) continue;
            const size_t col = (size_t)(i * C.nj + (unpack(K[q], 1) - c0[1]));
            if (C.end[col] == 0) C.beg[col] = (int32_t)q;
            C.end[col] = (int32_t)(q + 1);
        }
        pos = e;
    }
}

// The nearest point of cell ci's piece to u within `eps` (input index, world metric), not
// only a local one: a cell's piece of a crumpled surface can hold several local minima of
// the distance, and Newton's method with an active set finds the one its start leads to.
// After the solve from the voxel (solve_cell), a lower bound on the distance to the piece
// (bound2, slab_bound2) within eps of the point found settles the cell (most cells: a
// nearly flat piece lies in a thin slab); otherwise the cell is cut into octants, down to
// boxes an eighth of a cell wide, each box bounded the same way on its own polynomial (the
// restriction of a trilinear polynomial to a box is trilinear: the slab thins as the box
// shrinks) and dropped when it holds no sign change or cannot come within eps of the best,
// and each box left solved from its point nearest the voxel, on the cell's faces the box
// touches as well (the active set holds the first coordinate that leaves the cell, which
// need not be the nearest point's face, and never lets it go). Before any solve, a cell
// whose boxes the bounds all rule out at the best distance so far is passed over
// (no_point_within: what the solves would have found is no nearer). Axis-aligned metrics
// only; elsewhere the solve from the voxel is the cell's answer.
bool solve_cell_all(const Problem &pb, int32_t ci, const double *u, double eps, Result &best) {
    const Cell &c = (*pb.cells)[ci];
    const double xs[3] = {u[0] - c.o[0], u[1] - c.o[1], u[2] - c.o[2]};
    Poly P[2];
    if (pruned(pb, ci, xs, best.d2, P)) return false;
    if (ruled_out(pb, c, P, xs, best.d2)) return false;
    Result loc;
    const bool found = solve_cell(pb, ci, xs, u, loc);
    bool any = false;
    if (found && loc.d2 < best.d2) {
        best = loc;
        best.cell = ci;
        any = true;
    }
    // A point inside the cell (no face held) is a minimum of the distance on the piece's
    // smooth sheet, taken as the cell's answer; one on the cell's boundary may be where the
    // active set went astray.
    if (!pb.diagonal || (found && loc.faces == 0)) return any;
    auto beat2 = [&]() {
        const double t = std::sqrt(best.d2) - eps;
        return t > 0.0 ? t * t : 0.0;
    };
    if (std::max(bound2(pb, ci, xs), slab_bound2(pb, ci, xs)) >= beat2()) return any;
    for (int k = 0; k < pb.nfields; ++k) {
        if (!(c.cross & (1 << k))) continue;
        SubBox stack[7 * SUB_DEPTH + 1];
        int ns = 0;
        stack[ns++] = root_box(P[k]);
        while (ns > 0) {
            const SubBox bx = stack[--ns];
            const double *v = bx.v;
            double qp[3];
            if (sub_box_pruned(pb, P[k], bx, xs, beat2(), qp)) continue;
            if (bx.depth == SUB_DEPTH) {
                Result t;
                t.d2 = best.d2;
                bool got = solve_surface(pb, c, P, k, qp, xs, t);
                for (int a = 0; a < 3; ++a)
                    for (int side = 0; side < 2; ++side) {
                        const double f = (double)side;
                        if (bx.lo[a] + (side ? bx.w : 0.0) != f) continue;
                        bool fneg = false, fpos = false;
                        for (int q = 0; q < 8; ++q) {
                            if ((q >> (2 - a) & 1) != side) continue;
                            fneg = fneg || v[q] < 0.0;
                            fpos = fpos || v[q] > 0.0;
                        }
                        if (!(fneg && fpos)) continue;
                        double sf[3] = {qp[0], qp[1], qp[2]};
                        sf[a] = f;
                        got = solve_surface(pb, c, P, k, sf, xs, t, false, a) || got;
                    }
                // (only a point nearer by eps: the same point found again from another start
                // leaves the result as it was, to the last bit)
                if (got && t.d2 < beat2()) {
                    best = t;
                    best.cell = ci;
                    any = true;
                }
                continue;
            }
            push_children(bx, stack, ns);
        }
    }
    return any;
}

// Solve every cell of C that may hold a point nearer to u (input index) than best.d2;
// best is updated where one does. `own`: a cell to pass over (the voxel's own, where its
// point lies inside it: solving it again finds that point again).
void check_cells(const Problem &pb, const double *ginv, const Columns &C, const double *u, int32_t own,
                 double eps, Result &best) {
    if (!(best.d2 > 0.0)) return;
    double e[3];
    for (int a = 0; a < 3; ++a) e[a] = std::sqrt(best.d2 * ginv[a * 4]) * (1.0 + 1e-9) + 1e-9;
    const int64_t ia = std::max(C.i0, (int64_t)std::ceil(u[0] - e[0]) - 1),
                  ib = std::min(C.i0 + C.ni - 1, (int64_t)std::floor(u[0] + e[0]));
    const int64_t ja = std::max(C.j0, (int64_t)std::ceil(u[1] - e[1]) - 1),
                  jb = std::min(C.j0 + C.nj - 1, (int64_t)std::floor(u[1] + e[1]));
    // (the box distance of a cell, axis by axis, on axis-aligned metrics)
    auto gap2 = [&](int a, double o) {
        const double d = u[a] < o ? o - u[a] : (u[a] > o + 1.0 ? u[a] - o - 1.0 : 0.0);
        return pb.M.G[a * 4] * d * d;
    };
    // (the gaps along j, formed once for the voxel; the cells' k read from the keys, not
    // the cells, whose corner values are read only for the cells that pass)
    constexpr int64_t JTAB = 512;
    double gjt[JTAB];
    const bool tab = pb.diagonal && jb - ja + 1 <= JTAB;
    if (tab)
        for (int64_t j = ja; j <= jb; ++j) gjt[j - ja] = gap2(1, (double)j);
    const int64_t *K = pb.keys.data();
    for (int64_t i = ia; i <= ib; ++i) {
        const double gi = pb.diagonal ? gap2(0, (double)i) : 0.0;
        if (gi >= best.d2) continue;
        // (the columns j whose gap could be under the rest of the budget: a superset of
        // those the test below keeps, the budget only shrinking)
        int64_t j0 = ja, j1 = jb;
        if (pb.diagonal) {
            const double r = std::sqrt((best.d2 - gi) / pb.M.G[4]) * (1.0 + 1e-9) + 1e-9;
            j0 = std::max(ja, (int64_t)std::ceil(u[1] - r) - 1);
            j1 = std::min(jb, (int64_t)std::floor(u[1] + r));
        }
        const int64_t row = (i - C.i0) * C.nj - C.j0;
        for (int64_t j = j0; j <= j1; ++j) {
            const int64_t col = row + j;
            const int32_t cb = C.beg[col], ce = C.end[col];
            if (cb >= ce) continue;
            const double gj = gi + (pb.diagonal ? (tab ? gjt[j - ja] : gap2(1, (double)j)) : 0.0);
            if (gj >= best.d2) continue;
            for (int32_t ci = cb; ci < ce; ++ci) {
                if (ci == own) continue;
                if (pb.diagonal && gj + gap2(2, (double)unpack(K[ci], 2)) >= best.d2) continue;
                solve_cell_all(pb, ci, u, eps, best);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// the sparse output band
// ---------------------------------------------------------------------------------------
enum : uint8_t { UNKNOWN = 0, KEPT = 1, FAR = 2, PENDING = 3 };

struct Block {
    double d[512];
    int32_t cell[512];
    int32_t co[512][3];  // the origin of `cell` (so neighbours' points need no cell lookup)
    float s[512][3];
    uint8_t st[512];
    uint8_t surf[512];
    uint8_t exact[512];  // Result::exact of the stored solution
    uint8_t ver[512];    // the stored solution is the nearest over every cell within its distance
    int32_t nb[27];  // the 26 neighbouring blocks and itself (13), -1 where none yet
    // No zeroing: Band::get sets st, cell, exact and nb, and the rest is read only where st
    // says a solution was stored (20 KB a block; zeroing thousands of them was a serial cost).
    Block() {}
};

struct Band {
    std::unordered_map<int64_t, int32_t> index;
    std::vector<int64_t> keys;
    std::vector<Block> blocks;
    int32_t get(int64_t bx, int64_t by, int64_t bz, bool create) {
        int64_t key = pack_key(bx, by, bz);
        auto it = index.find(key);
        if (it != index.end()) return it->second;
        if (!create) return -1;
        int32_t id = (int32_t)blocks.size();
        blocks.emplace_back();
        Block &b = blocks.back();
        std::fill(b.st, b.st + 512, (uint8_t)UNKNOWN);
        std::fill(b.cell, b.cell + 512, -1);
        std::fill(b.exact, b.exact + 512, (uint8_t)0);
        std::fill(b.ver, b.ver + 512, (uint8_t)0);
        index.emplace(key, id);
        keys.push_back(key);
        // Link the neighbours both ways, so the sweeps find them without hashing.
        for (int q = 0; q < 27; ++q) {
            int32_t n = q == 13 ? id : find(bx + q / 9 - 1, by + (q / 3) % 3 - 1, bz + q % 3 - 1);
            blocks[id].nb[q] = n;
            if (n >= 0) blocks[n].nb[26 - q] = id;
        }
        return id;
    }
    int32_t find(int64_t bx, int64_t by, int64_t bz) const {
        auto it = index.find(pack_key(bx, by, bz));
        return it == index.end() ? -1 : it->second;
    }
    // The block of voxel (ni, nj, nk), a neighbour of voxel (i, j, k) of block bi.
    int32_t near(int32_t bi, int64_t i, int64_t j, int64_t k, int64_t ni, int64_t nj, int64_t nk) const {
        int q = (int)(((ni >> 3) - (i >> 3) + 1) * 9 + ((nj >> 3) - (j >> 3) + 1) * 3 + ((nk >> 3) - (k >> 3) + 1));
        return blocks[bi].nb[q];
    }
    // Set voxel off of block b from a solution.
    void store(int32_t b, int off, const Result &r, const std::vector<Cell> &cells) {
        Block &B = blocks[b];
        B.d[off] = std::sqrt(r.d2);
        B.cell[off] = r.cell;
        B.surf[off] = r.surf;
        B.exact[off] = r.exact ? 1 : 0;
        B.ver[off] = 0;
        for (int a = 0; a < 3; ++a) {
            B.s[off][a] = (float)r.s[a];
            B.co[off][a] = r.cell >= 0 ? cells[r.cell].o[a] : 0;
        }
    }
};

// The inverse of the row-major 3x3 matrix m (by cofactors); throws `what` if it is singular.
void invert3(const double *m, double *inv, const char *what) {
    double det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) +
                 m[2] * (m[3] * m[7] - m[4] * m[6]);
    if (!(std::fabs(det) > 0.0)) throw std::invalid_argument(what);
    inv[0] = (m[4] * m[8] - m[5] * m[7]) / det;
    inv[1] = (m[2] * m[7] - m[1] * m[8]) / det;
    inv[2] = (m[1] * m[5] - m[2] * m[4]) / det;
    inv[3] = (m[5] * m[6] - m[3] * m[8]) / det;
    inv[4] = (m[0] * m[8] - m[2] * m[6]) / det;
    inv[5] = (m[2] * m[3] - m[0] * m[5]) / det;
    inv[6] = (m[3] * m[7] - m[4] * m[6]) / det;
    inv[7] = (m[1] * m[6] - m[0] * m[7]) / det;
    inv[8] = (m[0] * m[4] - m[1] * m[3]) / det;
}


double sample(const View &g, const double *u) {
    double f0 = std::floor(u[0]), f1 = std::floor(u[1]), f2 = std::floor(u[2]);
    int64_t i = (int64_t)f0, j = (int64_t)f1, k = (int64_t)f2;
    double x = u[0] - f0, y = u[1] - f1, z = u[2] - f2;
    double v[8];
    for (int q = 0; q < 8; ++q) v[q] = g.value(i + (q >> 2 & 1), j + (q >> 1 & 1), k + (q & 1));
    double c00 = v[0] * (1 - z) + v[1] * z, c01 = v[2] * (1 - z) + v[3] * z;
    double c10 = v[4] * (1 - z) + v[5] * z, c11 = v[6] * (1 - z) + v[7] * z;
    double c0 = c00 * (1 - y) + c01 * y, c1 = c10 * (1 - y) + c11 * y;
    return c0 * (1 - x) + c1 * x;
}

// Values of the voxels [x0, x0 + n) x [y0, y0 + n) x [z0, z0 + n) of g into out (row-major, z
// fastest), each 8^3 block looked up once: the same values as g.value at each voxel.
void gather(const View &g, int64_t x0, int64_t y0, int64_t z0, int n, double *out) {
    for (int64_t bx = x0 >> 3; bx <= (x0 + n - 1) >> 3; ++bx)
        for (int64_t by = y0 >> 3; by <= (y0 + n - 1) >> 3; ++by)
            for (int64_t bz = z0 >> 3; bz <= (z0 + n - 1) >> 3; ++bz) {
                const int64_t code = g.block_code(bx, by, bz);
                const int64_t i0 = std::max(x0, bx * 8), i1 = std::min(x0 + n, bx * 8 + 8);
                const int64_t j0 = std::max(y0, by * 8), j1 = std::min(y0 + n, by * 8 + 8);
                const int64_t k0 = std::max(z0, bz * 8), k1 = std::min(z0 + n, bz * 8 + 8);
                // A block without a leaf is one value (its tile's, or the background).
                const double c = code >= 0 ? 0.0 : g.constant(code, bx * 8, by * 8, bz * 8);
                for (int64_t i = i0; i < i1; ++i)
                    for (int64_t j = j0; j < j1; ++j)
                        for (int64_t k = k0; k < k1; ++k)
                            out[((i - x0) * n + (j - y0)) * n + (k - z0)] = code >= 0 ? g.leaf(code, i, j, k) : c;
            }
}

// Voxel values of one grid around one place: the few 8^3 blocks a stencil touches are
// looked up once each (leaf index, or the constant of a block without one), the same
// values as View::value.
struct Blocks {
    const View *g;
    int n = 0;
    int64_t key[16];
    int64_t code[16];
    double cst[16];
    double value(int64_t i, int64_t j, int64_t k) {
        const int64_t bx = i >> 3, by = j >> 3, bz = k >> 3, kk = pack_key(bx, by, bz);
        int e = 0;
        while (e < n && key[e] != kk) ++e;
        if (e == n) {
            if (n == 16) e = n = 0;  // (a stencil touches 8 at most: never, in practice)
            key[e] = kk;
            code[e] = g->block_code(bx, by, bz);
            cst[e] = code[e] >= 0 ? 0.0 : g->constant(code[e], bx * 8, by * 8, bz * 8);
            ++n;
        }
        return code[e] >= 0 ? g->leaf(code[e], i, j, k) : cst[e];
    }
};

// The same for every voxel of one 8^3 output block: the 27 blocks around it, each looked up
// on first use (a stencil or closest point beyond them goes through View::value).
struct Around {
    const View *g;
    int64_t b0[3];
    int64_t code[27];
    double cst[27];
    bool have[27];
    void reset(const View *gv, int64_t bx, int64_t by, int64_t bz) {
        g = gv;
        b0[0] = bx - 1;
        b0[1] = by - 1;
        b0[2] = bz - 1;
        std::fill(have, have + 27, false);
    }
    double value(int64_t i, int64_t j, int64_t k) {
        const int64_t dx = (i >> 3) - b0[0], dy = (j >> 3) - b0[1], dz = (k >> 3) - b0[2];
        if (dx < 0 || dx > 2 || dy < 0 || dy > 2 || dz < 0 || dz > 2) return g->value(i, j, k);
        const int e = (int)((dx * 3 + dy) * 3 + dz);
        if (!have[e]) {
            const int64_t bx = b0[0] + dx, by = b0[1] + dy, bz = b0[2] + dz;
            code[e] = g->block_code(bx, by, bz);
            cst[e] = code[e] >= 0 ? 0.0 : g->constant(code[e], bx * 8, by * 8, bz * 8);
            have[e] = true;
        }
        return code[e] >= 0 ? g->leaf(code[e], i, j, k) : cst[e];
    }
};

// The trilinear value at index point u (the arithmetic of sample()).
template <typename Acc>
double sample_blocks(Acc &g, const double *u) {
    double f0 = std::floor(u[0]), f1 = std::floor(u[1]), f2 = std::floor(u[2]);
    const int64_t i = (int64_t)f0, j = (int64_t)f1, k = (int64_t)f2;
    double v[8];
    for (int q = 0; q < 8; ++q) v[q] = g.value(i + (q >> 2 & 1), j + (q >> 1 & 1), k + (q & 1));
    double x = u[0] - f0, y = u[1] - f1, z = u[2] - f2;
    double c00 = v[0] * (1 - z) + v[1] * z, c01 = v[2] * (1 - z) + v[3] * z;
    double c10 = v[4] * (1 - z) + v[5] * z, c11 = v[6] * (1 - z) + v[7] * z;
    double c0 = c00 * (1 - y) + c01 * y, c1 = c10 * (1 - y) + c11 * y;
    return c0 * (1 - x) + c1 * x;
}

// ---------------------------------------------------------------------------------------
// the CSG shortcut: voxels whose distance to the result is one input's own value
// ---------------------------------------------------------------------------------------
// Write the result as R = K_a ∩ K_b with K_k = {g_k <= 0}, g_k = role_k F_k: intersection
// (+, +), difference (+, -), and a union as the complement of the intersection of the
// complements (-, -): a boundary and its complement's are one set, so are the distances.
// Where F_k is a signed distance to K_k's boundary (what a level set's band holds) two set
// identities give the distance to the boundary of R without solving anything:
//  * x inside both (g_a, g_b < 0): the nearest point of R's complement, K_a^c ∪ K_b^c, is
//    the nearer of the two nearest points, so d = min(|g_a|, |g_b|) (a field clamped at
//    its background is no nearer than that background: the level-set contract);
//  * x outside K_k (g_k > 0): R ⊂ K_k, so d >= g_k; and d <= g_k where K_k's closest point
//    p = x - F_k grad F_k / |grad F_k| lies inside the other set K_j (g_j(p) < 0), where R
//    and K_k coincide near p: then d = g_k.
// The premise is checked at each voxel, never assumed: F_k's central-difference gradient
// has length 1 within `eik` (a filtered or scaled field fails it), F_k vanishes at p within
// `tau` (p is on the trilinear zero set the kernel measures to, within its interpolation
// error), and g_j(p) <= -margin, a voxel clear of the seam, which covers the error in p
// (|F_k| |grad error|, far below a voxel in a band); and no crossing cell within the band of
// the voxel has corner values that jump across the zero set by more than the edge's length
// (Shortcut::taint: a band cut off by the end of the data, where the trilinear zero set
// closes between inside values and the outside background, nearer than the values say).
// Voxels failing any check are solved. The output voxels may be coarser than the input's
// where each centre is an input voxel centre (Shortcut::m, b): the checks read the input.
// The values are the inputs' own, which are the distances to the surfaces they sample;
// the solver's distance to the trilinear zero set differs from them by that zero set's
// interpolation error (h^2 |kappa| / 8 and below). The closest point p (in the cell that
// holds it) seeds the propagation of the neighbouring solved voxels as a solution would.
// The identities: the distance to a union of closed sets is the least of the distances,
// and the nearest point of a set from outside lies on its boundary (e.g. H. Federer,
// "Curvature measures", Trans. AMS 93, 1959, section 4).
struct Shortcut {
    bool on = false;
    const View *F = nullptr;
    double role[2] = {1.0, 1.0};
    double bg[2] = {INF, INF};  // |F| at or beyond: clamped, only a lower bound
    double bg_hi[2] = {INF, INF};  // ... up to this (the background and its rounding)
    double Gi[3] = {1, 1, 1};   // the inverse metric (diagonal)
    double eik = 1e-3;
    double tau = 0.0, margin = 0.0;  // world units
    double level = 0.0;              // one field: the iso-value re-distanced to
    // Output voxel (i, j, k) is input voxel (m0 i + b0, m1 j + b1, m2 k + b2): the output is
    // the inputs' own index space (m = 1, b = 0) or a coarser one whose voxel centres are
    // input voxel centres (integer factors and offsets: every level of detail).
    int64_t m[3] = {1, 1, 1}, b[3] = {0, 0, 0};
    bool unit = true;  // m = 1, b = 0
    // Input 8^3 blocks (sorted keys) near a crossing cell whose values are no distance
    // across the crossing (see step 1): no voxel there takes the shortcut.
    std::vector<int64_t> taint;
};

// One field at voxel x = (i, j, k): 0 where it is clamped (|F| at its background: a lower
// bound only), 1 where it passes for a signed distance there, with p its closest point on
// {F = level}, -1 otherwise. v: F(x).
template <typename Acc>
int field_state(const Shortcut &sc, Acc &G, int f, int64_t i, int64_t j, int64_t k, double level, double &v,
                double *p) {
    v = G.value(i, j, k);
    // At the background: a level set's inactive value, at least that far from the surface
    // (OpenVDB's narrow-band contract); beyond it: no level set's value, so no bound either.
    if (std::fabs(v) >= sc.bg[f]) return std::fabs(v) <= sc.bg_hi[f] ? 0 : -1;
    // The gradient by central differences, or one-sided second-order ones where the band
    // ends on one side (both are exact for a linear field, O(h^2) otherwise).
    auto in = [&](double q) { return std::fabs(q) < sc.bg[f]; };
    double gr[3];
    for (int a = 0; a < 3; ++a) {
        const int64_t e[3] = {a == 0, a == 1, a == 2};
        const double p1 = G.value(i + e[0], j + e[1], k + e[2]), m1 = G.value(i - e[0], j - e[1], k - e[2]);
        const double p2 = G.value(i + 2 * e[0], j + 2 * e[1], k + 2 * e[2]),
                     m2 = G.value(i - 2 * e[0], j - 2 * e[1], k - 2 * e[2]);
        if (in(p1) && in(m1))
            gr[a] = 0.5 * (p1 - m1);
        else if (in(m1) && in(m2))
            gr[a] = 0.5 * (3.0 * v - 4.0 * m1 + m2);
        else if (in(p1) && in(p2))
            gr[a] = 0.5 * (4.0 * p1 - 3.0 * v - p2);
        else
            return -1;
    }
    const double n = std::sqrt(gr[0] * gr[0] * sc.Gi[0] + gr[1] * gr[1] * sc.Gi[1] + gr[2] * gr[2] * sc.Gi[2]);
    if (!(std::fabs(n - 1.0) <= sc.eik)) return -1;
    const double x[3] = {(double)i, (double)j, (double)k};
    for (int a = 0; a < 3; ++a) p[a] = x[a] - (v - level) * sc.Gi[a] * gr[a] / n;
    if (!(std::fabs(sample_blocks(G, p) - level) <= sc.tau)) return -1;
    return 1;
}

template <typename Acc>
bool finish_shortcut(const Problem &pb, const double *p, double d, int surf, Result &out) {
    const double c[3] = {std::floor(p[0]), std::floor(p[1]), std::floor(p[2])};
    const int64_t ci = pb.find((int64_t)c[0], (int64_t)c[1], (int64_t)c[2]);
    if (ci < 0) return false;
    out.d2 = d * d;
    for (int a = 0; a < 3; ++a) out.s[a] = std::min(1.0, std::max(0.0, p[a] - c[a]));
    out.cell = (int32_t)ci;
    out.faces = 0;
    out.surf = (uint8_t)surf;
    out.exact = true;
    return true;
}

// One field, re-distanced to its set {F = level} (an offset: Saye's and our kernel's
// problem with a shifted level). Where F is a signed distance, |F - level| is a lower bound
// on the distance to that set (F is 1-Lipschitz), and the point p = x - (F - level) grad F
// with F(p) = level (checked) is a point of the set at that distance: so d = |F - level|.
// This holds on both sides, the offset's creases included: there F(p) falls short of the
// level (the ray crosses the medial surface), the check fails, and the voxel is solved.
// A clamped voxel's |F| is at least the background, so d >= background - sign(F) level.
template <typename Acc>
bool level_shortcut(const Problem &pb, const Shortcut &sc, Acc *G, int64_t i, int64_t j, int64_t k, Result &out) {
    double v, p[3];
    const int st = field_state(sc, G[0], 0, i, j, k, sc.level, v, p);
    if (st == 0) {
        const double lb = sc.bg[0] - (v > 0.0 ? sc.level : -sc.level);
        if (!(lb >= pb.cutoff)) return false;
        out = Result();
        out.d2 = lb * lb;
        out.exact = true;
        return true;
    }
    if (st < 0) return false;
    return finish_shortcut<Acc>(pb, p, std::fabs(v - sc.level), 0, out);
}

template <typename Acc>
bool csg_shortcut(const Problem &pb, const Shortcut &sc, Acc *G, int64_t oi, int64_t oj, int64_t ok, Result &out) {
    // (the input voxel under the output voxel: the fields' values are read there)
    const int64_t i = sc.m[0] * oi + sc.b[0], j = sc.m[1] * oj + sc.b[1], k = sc.m[2] * ok + sc.b[2];
    if (!sc.taint.empty() && std::binary_search(sc.taint.begin(), sc.taint.end(), pack_key(i >> 3, j >> 3, k >> 3)))
        return false;
    if (pb.nfields == 1) return level_shortcut(pb, sc, G, i, j, k, out);
    double g[2], pnt[2][3];
    int state[2];  // 0: clamped (a lower bound); 1: a distance, with its closest point; -1: neither
    for (int f = 0; f < 2; ++f) {
        double v;
        state[f] = field_state(sc, G[f], f, i, j, k, 0.0, v, pnt[f]);
        g[f] = sc.role[f] * v;
    }
    // A lower bound on d that reaches the cut-off settles the voxel as outside the band:
    // inside both, the nearer of two lower bounds; outside K_k, g_k itself.
    double lb = -INF;
    if (g[0] < 0.0 && g[1] < 0.0) {
        if (state[0] >= 0 && state[1] >= 0) lb = std::min(-g[0], -g[1]);
    } else {
        for (int f = 0; f < 2; ++f)
            if (g[f] > 0.0 && state[f] >= 0) lb = std::max(lb, g[f]);
    }
    if (lb >= pb.cutoff) {
        out = Result();
        out.d2 = lb * lb;
        out.exact = true;
        return true;
    }
    int kb = -1;
    if (g[0] < 0.0 && g[1] < 0.0) {
        const int k0 = -g[0] <= -g[1] ? 0 : 1;
        if (state[k0] != 1 || state[1 - k0] < 0) return false;
        kb = k0;
    } else {
        for (int f = 0; f < 2; ++f) {
            if (!(g[f] > 0.0) || state[f] != 1) continue;
            if (!(sc.role[1 - f] * sample_blocks(G[1 - f], pnt[f]) <= -sc.margin)) continue;
            if (kb < 0 || g[f] > g[kb]) kb = f;
        }
        if (kb < 0) return false;
    }
    return finish_shortcut<Acc>(pb, pnt[kb], std::fabs(g[kb]), kb, out);
}

// One voxel on its own (a seed or a grown voxel).
bool csg_shortcut(const Problem &pb, const Shortcut &sc, int64_t i, int64_t j, int64_t k, Result &out) {
    Blocks G[2];
    G[0].g = &sc.F[0];
    G[1].g = &sc.F[1];
    return csg_shortcut(pb, sc, G, i, j, k, out);
}

// The crossing cells of one field and what the bounds read of them (step 1 below), kept
// by a call for the next on the same field and level (the levels of detail: the cells are
// the input's, whatever the output transform). `sig` guards against another field.
struct CellCache {
    std::vector<Cell> cells;
    std::vector<int64_t> keys, taint;
    std::vector<FieldAux> aux;
    std::vector<double> sig;
};

View make_view(const In<int64_t> &keys, const In<float> &values, const In<int64_t> &t1k, const In<double> &t1v,
               const In<int64_t> &t2k, const In<double> &t2v, const In<int64_t> &t3k, const In<double> &t3v,
               double bg) {
    if (values.size() != keys.size() * 512) throw std::invalid_argument("values must be (N, 512) for N keys");
    if (t1k.size() != t1v.size() || t2k.size() != t2v.size() || t3k.size() != t3v.size())
        throw std::invalid_argument("tile keys and values differ in length");
    return View{keys.data(), (int64_t)keys.size(), values.data(), t1k.data(), (int64_t)t1k.size(), t1v.data(),
                t2k.data(), (int64_t)t2k.size(), t2v.data(), t3k.data(), (int64_t)t3k.size(), t3v.data(), bg};
}

using OutTuple = std::tuple<nb::ndarray<nb::numpy, int32_t>, nb::ndarray<nb::numpy, float>,
                            nb::ndarray<nb::numpy, bool>, int64_t, int64_t, int64_t, nb::ndarray<nb::numpy, int32_t>,
                            nb::ndarray<nb::numpy, float>, nb::ndarray<nb::numpy, double>, nb::object>;

// The kernel. Fields share one input index space (Ain, tin); values are field - level for
// field 0 (level applied here), field 1 as stored. op: 0 one field, 1 union, 2 intersection,
// 3 difference (field 0 minus field 1).
OutTuple redistance(In<int64_t> ka, In<float> va, In<int64_t> a1k, In<double> a1v, In<int64_t> a2k,
                    In<double> a2v, In<int64_t> a3k, In<double> a3v, double bga, In<int64_t> kb, In<float> vb,
                    In<int64_t> b1k, In<double> b1v, In<int64_t> b2k, In<double> b2v, In<int64_t> b3k,
                    In<double> b3v, double bgb, int64_t op, double level, In<double> Ain_a, In<double> tin_a,
                    In<double> Aout_a, In<double> tout_a, double cutoff, double margin, bool shortcut,
                    In<int32_t> prior_ijk, In<int32_t> prior_co, In<float> prior_s, In<double> prior_d,
                    bool want_points, nb::object cells_in, bool want_cells) {
    if (op < 0 || op > 3) throw std::invalid_argument("op must be 0..3");
    const int64_t nprior = (int64_t)prior_d.size();
    if (prior_ijk.size() != (size_t)nprior * 3 || prior_co.size() != (size_t)nprior * 3 ||
        prior_s.size() != (size_t)nprior * 3)
        throw std::invalid_argument("prior_ijk, prior_co and prior_s must be (P, 3) for P distances");
    if (nprior > 0 && op != 0) throw std::invalid_argument("prior solutions are for one field");
    if (Ain_a.size() != 9 || tin_a.size() != 3 || Aout_a.size() != 9 || tout_a.size() != 3)
        throw std::invalid_argument("transforms must be 3x3 and 3");
    View F[2] = {make_view(ka, va, a1k, a1v, a2k, a2v, a3k, a3v, bga),
                 make_view(kb, vb, b1k, b1v, b2k, b2v, b3k, b3v, bgb)};
    const int nfields = op == 0 ? 1 : 2;
    const double lev[2] = {op == 0 ? level : 0.0, 0.0};
    const double snap[2] = {1e-9 * std::fabs(bga), 1e-9 * std::fabs(bgb)};

    Problem pb;
    pb.nfields = nfields;
    pb.op = (int)op;
    pb.sig[0] = op == 2 ? -1.0 : 1.0;  // on Za: union/difference need Fb >= 0, intersection Fb <= 0
    pb.sig[1] = op == 1 ? 1.0 : -1.0;  // on Zb: union needs Fa >= 0, intersection/difference Fa <= 0
    pb.cutoff = cutoff;
    const double *Ain = Ain_a.data(), *tin = tin_a.data(), *Aout = Aout_a.data(), *tout = tout_a.data();
    // Inverse of Ain.
    double inv[9];
    invert3(Ain, inv, "input transform is singular");
    for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) {
            pb.Lm[r * 3 + c] = inv[r * 3] * Aout[c] + inv[r * 3 + 1] * Aout[3 + c] + inv[r * 3 + 2] * Aout[6 + c];
            double g = 0.0;
            for (int q = 0; q < 3; ++q) g += Ain[q * 3 + r] * Ain[q * 3 + c];
            pb.M.G[r * 3 + c] = g;
        }
        double dt[3] = {tout[0] - tin[0], tout[1] - tin[1], tout[2] - tin[2]};
        pb.bm[r] = inv[r * 3] * dt[0] + inv[r * 3 + 1] * dt[1] + inv[r * 3 + 2] * dt[2];
    }
    {
        double rc = 0.0;
        for (int q = 0; q < 4; ++q) {
            double a[3] = {0.5, (q & 1) ? 0.5 : -0.5, (q & 2) ? 0.5 : -0.5}, z[3] = {0, 0, 0};
            rc = std::max(rc, std::sqrt(pb.M.dist2(a, z)));
        }
        pb.rcell = rc * (1.0 + 1e-12);
        // Neighbouring output voxels are one output step apart, so on one sheet their
        // closest points are too: on a coarser output that is several input cells.
        double step = 1.0;
        for (int c = 0; c < 3; ++c)
            step = std::max(step, std::sqrt(pb.Lm[c] * pb.Lm[c] + pb.Lm[3 + c] * pb.Lm[3 + c] + pb.Lm[6 + c] * pb.Lm[6 + c]));
        pb.sheet2 = 4.0 * step * step;
        pb.diagonal = pb.M.G[1] == 0.0 && pb.M.G[2] == 0.0 && pb.M.G[5] == 0.0 && pb.M.G[3] == 0.0 &&
                      pb.M.G[6] == 0.0 && pb.M.G[7] == 0.0;
    }
    // Output index -> world, and world -> output index (for the seeds' boxes).
    double oinv[9];
    invert3(Aout, oinv, "output transform is singular");
    // A seed voxel whose distance is at most `guard` is exact: its closest point's cell box,
    // widened by `margin` output voxels along each axis, holds it.
    double guard;
    {
        double rmax = 0.0;
        for (int r = 0; r < 3; ++r)
            rmax = std::max(rmax, std::sqrt(oinv[r * 3] * oinv[r * 3] + oinv[r * 3 + 1] * oinv[r * 3 + 1] +
                                            oinv[r * 3 + 2] * oinv[r * 3 + 2]));
        guard = margin / rmax;
    }
    // The CSG shortcut (csg_shortcut) reads the inputs at the output's voxels: only where
    // each output voxel centre is an input voxel centre on an axis-aligned grid (the input's
    // own index space, or one scaled by integers: u = m ijk + b, m >= 1 and b integers).
    Shortcut sc;
    {
        bool same = true;
        for (int r = 0; r < 3; ++r) {
            const double mr = std::nearbyint(pb.Lm[r * 4]), br = std::nearbyint(pb.bm[r]);
            for (int c = 0; c < 3; ++c)
                same = same && std::fabs(pb.Lm[r * 3 + c] - (r == c ? mr : 0.0)) < 1e-12 * std::max(1.0, mr);
            same = same && mr >= 1.0 && mr <= 4096.0 && std::fabs(pb.bm[r] - br) < 1e-9 * std::max(1.0, mr);
            if (same) {
                sc.m[r] = (int64_t)mr;
                sc.b[r] = (int64_t)br;
            }
        }
        sc.unit = same && sc.m[0] == 1 && sc.m[1] == 1 && sc.m[2] == 1 && sc.b[0] == 0 && sc.b[1] == 0 && sc.b[2] == 0;
        if (shortcut && pb.diagonal && same) {
            sc.on = true;
            sc.F = F;
            sc.role[0] = op == 1 ? -1.0 : 1.0;
            sc.role[1] = op == 2 ? 1.0 : -1.0;
            sc.bg[0] = std::fabs(bga) * (1.0 - 1e-6);
            sc.bg[1] = std::fabs(bgb) * (1.0 - 1e-6);
            sc.bg_hi[0] = std::fabs(bga) * (1.0 + 1e-6);
            sc.bg_hi[1] = std::fabs(bgb) * (1.0 + 1e-6);
            double g2 = INF;
            for (int a = 0; a < 3; ++a) {
                sc.Gi[a] = 1.0 / pb.M.G[a * 4];
                g2 = std::min(g2, pb.M.G[a * 4]);
            }
            const double hmin = std::sqrt(g2);
            sc.tau = 0.01 * hmin;
            sc.margin = hmin;
            sc.level = nfields == 1 ? level : 0.0;
        }
    }

    // (a cache of the same field: leaves, tiles, background, level, metric and taint rule)
    std::vector<double> sig = {(double)F[0].n_leaves, (double)F[0].n1, (double)F[0].n2, (double)F[0].n3, bga,
                               level, (double)nfields, sc.on ? 1.0 : 0.0};
    for (int q = 0; q < 9; ++q) sig.push_back(pb.M.G[q]);
    if (F[0].n_leaves > 0) {
        sig.push_back((double)F[0].keys[0]);
        sig.push_back((double)F[0].keys[F[0].n_leaves - 1]);
    }
    CellCache *cache = nullptr;
    if (!cells_in.is_none()) {
        cache = nb::cast<CellCache *>(cells_in);
        if (cache->sig != sig) cache = nullptr;
    }
    std::vector<Cell> own_cells;
    const std::vector<Cell> &cells = cache ? cache->cells : own_cells;
    Band band;
    int64_t layers = 0, repaired = 0, checked = 0;
    std::vector<std::vector<std::pair<int64_t, int32_t>>> per_thread;
    {
        nb::gil_scoped_release release;
        if (cache) {
            // (the cells of an earlier call on this field: the same as step 1 makes them)
            sc.taint = cache->taint;
            pb.cells = &cache->cells;
            pb.keys = cache->keys;
            pb.aux = cache->aux;
        } else {
        // 1. crossing cells: each leaf contributes the cells whose minimum corner lies in it
        //    or one voxel below it (cells straddling its lower faces).
        const int nthreads = omp_get_max_threads();
        std::vector<std::vector<Cell>> found(nthreads);
        // Crossing cells where a field is no distance across its own zero set: an edge whose
        // corners differ in sign by more than the edge's length (a 1-Lipschitz field cannot),
        // such as a band cut off by the end of the data (inside values next to the outside
        // background: the trilinear zero set closes there, nearer than the values say).
        std::vector<std::vector<int64_t>> suspect(nthreads);
        double edge_len[3];
        for (int a = 0; a < 3; ++a) edge_len[a] = std::sqrt(pb.M.G[a * 4]) * (1.0 + 1e-3);
        for (int f = 0; f < nfields; ++f) {
            const View &g = F[f];
#pragma omp parallel for schedule(dynamic, 4)
            for (int64_t n = 0; n < g.n_leaves; ++n) {
                auto &out = found[omp_get_thread_num()];
                int64_t key = g.keys[n];
                int64_t ox = unpack(key, 0) * 8, oy = unpack(key, 1) * 8, oz = unpack(key, 2) * 8;
                // The corner values of the leaf's cells (voxels ox-1 .. ox+8 of each field),
                // each 8^3 block looked up once, not each corner.
                double box[2][10][10][10];
                for (int ff = 0; ff < nfields; ++ff) {
                    gather(F[ff], ox - 1, oy - 1, oz - 1, 10, &box[ff][0][0][0]);
                    for (double *v = &box[ff][0][0][0]; v < &box[ff][0][0][0] + 1000; ++v) {
                        *v -= lev[ff];
                        // Round-off next to an exact zero (a face through voxel centres)
                        // would make a sliver of surface at a corner.
                        if (std::fabs(*v) < snap[ff]) *v = 0.0;
                    }
                }
                // A cell below the leaf is owned by this leaf only when its own minimum
                // corner has no leaf of this field (blocks -1 / 0 along each axis).
                bool owned[2][2][2];
                for (int q = 0; q < 8; ++q)
                    owned[q >> 2][(q >> 1) & 1][q & 1] =
                        q == 7 || search_key(g.keys, g.n_leaves,
                                             pack_key((ox >> 3) - 1 + (q >> 2), (oy >> 3) - 1 + ((q >> 1) & 1),
                                                      (oz >> 3) - 1 + (q & 1))) < 0;
                for (int a = 0; a < 9; ++a)
                    for (int b = 0; b < 9; ++b)
                        for (int d = 0; d < 9; ++d) {
                            if (!owned[a > 0][b > 0][d > 0]) continue;
                            {
                                // (most cells: field f does not cross; say so before the rest)
                                bool neg = false, pos = false;
                                for (int q = 0; q < 8; ++q) {
                                    const double v = box[f][a + (q >> 2 & 1)][b + (q >> 1 & 1)][d + (q & 1)];
                                    neg = neg || v < 0.0;
                                    pos = pos || !(v < 0.0);
                                }
                                if (!(neg && pos)) continue;
                                if (sc.on) {
                                    bool bad = false;
                                    for (int q = 0; q < 8 && !bad; ++q)
                                        for (int ax = 0; ax < 3 && !bad; ++ax) {
                                            if (q & (4 >> ax)) continue;
                                            const int q2 = q | (4 >> ax);
                                            const double v1 = box[f][a + (q >> 2 & 1)][b + (q >> 1 & 1)][d + (q & 1)];
                                            const double v2 = box[f][a + (q2 >> 2 & 1)][b + (q2 >> 1 & 1)][d + (q2 & 1)];
                                            bad = (v1 < 0.0) != (v2 < 0.0) && std::fabs(v1 - v2) > edge_len[ax];
                                        }
                                    if (bad) suspect[omp_get_thread_num()].push_back(pack_key(ox - 1 + a, oy - 1 + b, oz - 1 + d));
                                }
                            }
                            Cell c;
                            c.cross = 0;
                            for (int ff = 0; ff < nfields; ++ff) {
                                bool neg = false, pos = false, zeros = false;
                                for (int q = 0; q < 8; ++q) {
                                    double v = box[ff][a + (q >> 2 & 1)][b + (q >> 1 & 1)][d + (q & 1)];
                                    zeros = zeros || v == 0.0;
                                    c.v[ff][q] = (float)v;
                                    if (v < 0.0)
                                        neg = true;
                                    else
                                        pos = true;
                                }
                                if (neg && pos) c.cross |= (uint8_t)(1 << ff);
                                if (neg && zeros) c.cross |= (uint8_t)(4 << ff);
                            }
                            if (!(c.cross & (1 << f))) continue;
                            // A cell where one field crosses and the other lies strictly on
                            // the wrong side at all eight corners (inside b, for a union) holds
                            // no point of the result's zero set: the other field's polynomial
                            // takes its extremes at the corners, so every candidate there fails
                            // the side test (and the seam needs it to vanish). Dropping such
                            // cells changes no result; it spares the seeds around the buried
                            // parts of each surface. (The margin is twice the side test's.)
                            if (nfields == 2 && (c.cross & 3) != 3) {
                                const int k = (c.cross & 1) ? 0 : 1, j = 1 - k;
                                const float *w = c.v[j];
                                double worst = -INF;
                                for (int q = 0; q < 8; ++q) worst = std::max(worst, pb.sig[k] * (double)w[q]);
                                const double scale_j = std::fabs((double)w[4] - w[0]) + std::fabs((double)w[2] - w[0]) +
                                                  std::fabs((double)w[1] - w[0]) + 1e-300;
                                if (worst < 0.0 && worst < -2e-12 * scale_j) continue;
                            }
                            int64_t i = ox - 1 + a, j = oy - 1 + b, k = oz - 1 + d;
                            c.key = pack_key(i, j, k);
                            c.o[0] = (int32_t)i;
                            c.o[1] = (int32_t)j;
                            c.o[2] = (int32_t)k;
                            out.push_back(c);
                        }
            }
        }
        size_t total = 0;
        for (auto &v : found) total += v.size();
        own_cells.reserve(total);
        for (auto &v : found) {
            own_cells.insert(own_cells.end(), v.begin(), v.end());
            std::vector<Cell>().swap(v);
        }
        std::sort(own_cells.begin(), own_cells.end(), [](const Cell &a, const Cell &b) { return a.key < b.key; });
        own_cells.erase(std::unique(own_cells.begin(), own_cells.end(), [](const Cell &a, const Cell &b) { return a.key == b.key; }),
                    own_cells.end());
        if (sc.on) {
            // Every input block within the fields' band of a suspect cell: a voxel whose value
            // is below the background may be that near its zero set, not its value's distance.
            int64_t reach[3];
            const double bgmax = std::max(sc.bg_hi[0], nfields == 2 ? sc.bg_hi[1] : 0.0);
            for (int a = 0; a < 3; ++a) reach[a] = (int64_t)std::ceil(bgmax * std::sqrt(sc.Gi[a])) + 2;
            for (auto &v : suspect)
                for (const int64_t key : v) {
                    const int64_t ci = unpack(key, 0), cj = unpack(key, 1), ck = unpack(key, 2);
                    for (int64_t x = (ci - reach[0]) >> 3; x <= (ci + 1 + reach[0]) >> 3; ++x)
                        for (int64_t y = (cj - reach[1]) >> 3; y <= (cj + 1 + reach[1]) >> 3; ++y)
                            for (int64_t z = (ck - reach[2]) >> 3; z <= (ck + 1 + reach[2]) >> 3; ++z)
                                sc.taint.push_back(pack_key(x, y, z));
                }
            std::sort(sc.taint.begin(), sc.taint.end());
            sc.taint.erase(std::unique(sc.taint.begin(), sc.taint.end()), sc.taint.end());
        }
        pb.cells = &cells;
        pb.keys.resize(cells.size());
        for (size_t i = 0; i < cells.size(); ++i) pb.keys[i] = cells[i].key;
        pb.aux.resize(cells.size() * (size_t)nfields);
        {
            const double Gd[3] = {pb.M.G[0], pb.M.G[4], pb.M.G[8]};
            const int64_t nc = (int64_t)cells.size();
#pragma omp parallel for schedule(static)
            for (int64_t ci = 0; ci < nc; ++ci)
                for (int k = 0; k < nfields; ++k) {
                    FieldAux &X = pb.aux[(size_t)ci * nfields + k];
                    double v[8];
                    for (int q = 0; q < 8; ++q) v[q] = cells[ci].v[k][q];
                    X.P.set(v);
                    X.L2 = grad_bound2(pb, cells[ci].v[k]);
                    X.S = slab_of(Gd, X.P);
                }
        }
            }
    }
    const int64_t ncells = (int64_t)cells.size();
    if (ncells > 0) {
        nb::gil_scoped_release release;
        const int nthreads = omp_get_max_threads();
        std::vector<std::pair<int32_t, int32_t>> front;  // (block, offset)
        if (sc.on) {
            // 1b. the CSG shortcut over every voxel of the inputs' leaves at once (the band
            //     lies in them: a voxel within the half-width of the result is within it of
            //     one input's surface), a block per task; what it settles needs no seed and
            //     no growth, and its kept voxels next to unsettled ones start the growth.
            std::vector<int64_t> bk(F[0].keys, F[0].keys + F[0].n_leaves);
            if (nfields == 2) bk.insert(bk.end(), F[1].keys, F[1].keys + F[1].n_leaves);
            if (!sc.unit) {
                // On a scaled output: the output blocks holding the output voxels that lie on
                // the inputs' leaves' voxels (at most two along each axis per leaf).
                auto fdiv = [](int64_t a, int64_t d) { return a >= 0 ? a / d : -((-a + d - 1) / d); };
                std::vector<int64_t> ob;
                ob.reserve(bk.size() * 2);
                for (const int64_t key : bk) {
                    int64_t lo[3], hi[3];
                    bool any = true;
                    for (int a = 0; a < 3; ++a) {
                        const int64_t o = unpack(key, a) * 8 - sc.b[a];
                        lo[a] = -fdiv(-o, sc.m[a]);
                        hi[a] = fdiv(o + 7, sc.m[a]);
                        any = any && lo[a] <= hi[a];
                    }
                    if (!any) continue;
                    for (int64_t x = lo[0] >> 3; x <= hi[0] >> 3; ++x)
                        for (int64_t y = lo[1] >> 3; y <= hi[1] >> 3; ++y)
                            for (int64_t z = lo[2] >> 3; z <= hi[2] >> 3; ++z) ob.push_back(pack_key(x, y, z));
                }
                bk.swap(ob);
            }
            std::sort(bk.begin(), bk.end());
            bk.erase(std::unique(bk.begin(), bk.end()), bk.end());
            band.blocks.reserve(bk.size() + bk.size() / 4 + 64);
            std::vector<int32_t> ids(bk.size());
            for (size_t q = 0; q < bk.size(); ++q) ids[q] = band.get(unpack(bk[q], 0), unpack(bk[q], 1), unpack(bk[q], 2), true);
            const int64_t nbk = (int64_t)bk.size();
#pragma omp parallel for schedule(dynamic, 4)
            for (int64_t q = 0; q < nbk; ++q) {
                const int64_t bx = unpack(bk[q], 0), by = unpack(bk[q], 1), bz = unpack(bk[q], 2);
                // (the inputs' blocks around the one under the output block's middle)
                const int64_t ix = (sc.m[0] * (bx * 8 + 4) + sc.b[0]) >> 3, iy = (sc.m[1] * (by * 8 + 4) + sc.b[1]) >> 3,
                              iz = (sc.m[2] * (bz * 8 + 4) + sc.b[2]) >> 3;
                Around G[2];
                G[0].reset(&F[0], ix, iy, iz);
                G[1].reset(&F[1], ix, iy, iz);
                Block &B = band.blocks[ids[q]];
                for (int off = 0; off < 512; ++off) {
                    Result r;
                    if (!csg_shortcut(pb, sc, G, bx * 8 + (off >> 6), by * 8 + ((off >> 3) & 7), bz * 8 + (off & 7), r))
                        continue;
                    band.store(ids[q], off, r, cells);
                    B.st[off] = B.d[off] < cutoff ? KEPT : FAR;
                }
            }
            // (a block with no unsettled voxel in it or around it starts nothing)
            std::vector<uint8_t> open_blk(band.blocks.size(), 0);
            bool closed_outside = cutoff <= (nfields == 1 ? sc.bg[0] - std::fabs(sc.level) : std::min(sc.bg[0], sc.bg[1]));
            for (int f = 0; f < nfields; ++f) {
                // (tiles are +-background in a level set; any other value voids the argument)
                const View &g = F[f];
                for (int64_t t = 0; t < g.n1; ++t) closed_outside = closed_outside && std::fabs(g.t1v[t]) >= sc.bg[f];
                for (int64_t t = 0; t < g.n2; ++t) closed_outside = closed_outside && std::fabs(g.t2v[t]) >= sc.bg[f];
                for (int64_t t = 0; t < g.n3; ++t) closed_outside = closed_outside && std::fabs(g.t3v[t]) >= sc.bg[f];
                closed_outside = closed_outside && std::fabs(g.background) >= sc.bg[f];
            }
#pragma omp parallel for schedule(static)
            for (int64_t q = 0; q < nbk; ++q) {
                const Block &B = band.blocks[ids[q]];
                open_blk[ids[q]] = std::find(B.st, B.st + 512, (uint8_t)UNKNOWN) != B.st + 512;
            }
            per_thread.assign(nthreads, {});
#pragma omp parallel for schedule(dynamic, 8)
            for (int64_t q = 0; q < nbk; ++q) {
                auto &out = per_thread[omp_get_thread_num()];
                const int32_t b = ids[q];
                const Block &B = band.blocks[b];
                // Beyond both inputs' leaves both fields are clamped, so there the shortcut's
                // lower bound is a background: at least the cut-off when that is no wider than
                // the inputs' bands, and then nothing grows into a block that is not here.
                bool near_open = false;
                for (int t = 0; t < 27 && !near_open; ++t)
                    near_open = B.nb[t] < 0 ? !closed_outside : open_blk[B.nb[t]] != 0;
                if (!near_open) continue;
                const int64_t bx = unpack(bk[q], 0), by = unpack(bk[q], 1), bz = unpack(bk[q], 2);
                for (int off = 0; off < 512; ++off) {
                    if (B.st[off] != KEPT) continue;
                    const int64_t i = bx * 8 + (off >> 6), j = by * 8 + ((off >> 3) & 7), k = bz * 8 + (off & 7);
                    bool open = false;
                    for (int t = 0; t < 27 && !open; ++t) {
                        if (t == 13) continue;
                        const int64_t ni = i + t / 9 - 1, nj = j + (t / 3) % 3 - 1, nk = k + t % 3 - 1;
                        const int32_t nbi = band.near(b, i, j, k, ni, nj, nk);
                        open = nbi < 0 ? !closed_outside : band.blocks[nbi].st[leaf_offset(ni, nj, nk)] == UNKNOWN;
                    }
                    if (open) out.emplace_back((int64_t)b, off);
                }
            }
            for (auto &v : per_thread)
                for (auto &e : v) front.emplace_back((int32_t)e.first, e.second);
        }
        // 1c. prior solutions: output voxels whose closest point on this zero set an earlier
        //     call found (a finer level of detail, at the same world points): taken as they
        //     are and exact (that call's repairs are done), and those kept next to unsettled
        //     voxels start the growth. A point whose cell is no crossing cell here is dropped.
        if (nprior > 0) {
            const int32_t *pi = prior_ijk.data(), *pc = prior_co.data();
            const float *ps = prior_s.data();
            const double *pd = prior_d.data();
            std::vector<std::pair<int32_t, int32_t>> got;
            got.reserve((size_t)nprior);
            for (int64_t q = 0; q < nprior; ++q) {
                const int64_t ci = pb.find(pc[3 * q], pc[3 * q + 1], pc[3 * q + 2]);
                if (ci < 0 || !(pd[q] >= 0.0)) continue;
                const int64_t i = pi[3 * q], j = pi[3 * q + 1], k = pi[3 * q + 2];
                const int32_t b = band.get(i >> 3, j >> 3, k >> 3, true);
                const int off = (int)leaf_offset(i, j, k);
                if (band.blocks[b].st[off] != UNKNOWN) continue;
                Result r;
                r.d2 = pd[q] * pd[q];
                for (int a = 0; a < 3; ++a) r.s[a] = ps[3 * q + a];
                r.cell = (int32_t)ci;
                r.exact = true;
                band.store(b, off, r, cells);
                Block &B = band.blocks[b];
                B.st[off] = B.d[off] < cutoff ? KEPT : FAR;
                if (B.st[off] == KEPT) got.emplace_back(b, off);
            }
            for (auto &e : got) {
                const int64_t key = band.keys[e.first];
                const int64_t i = unpack(key, 0) * 8 + (e.second >> 6), j = unpack(key, 1) * 8 + ((e.second >> 3) & 7),
                              k = unpack(key, 2) * 8 + (e.second & 7);
                bool open = false;
                for (int t = 0; t < 27 && !open; ++t) {
                    if (t == 13) continue;
                    const int64_t ni = i + t / 9 - 1, nj = j + (t / 3) % 3 - 1, nk = k + t % 3 - 1;
                    const int32_t nbi = band.near(e.first, i, j, k, ni, nj, nk);
                    open = nbi < 0 || band.blocks[nbi].st[leaf_offset(ni, nj, nk)] == UNKNOWN;
                }
                if (open) front.push_back(e);
            }
        }
        // (the check of cells, solve_cell_all and check_cells, finds every point nearer by
        // more than a hundredth of the smallest input voxel edge)
        // On a coarser output (a level of detail, a resample to larger voxels) a hundredth
        // of the smallest output voxel edge instead: the accuracy asked of a result is in its
        // own voxels, and a looser eps lets the bounds settle the cells beside the nearest.
        double oh = INF;
        for (int c = 0; c < 3; ++c)
            oh = std::min(oh, std::sqrt(Aout[c] * Aout[c] + Aout[3 + c] * Aout[3 + c] + Aout[6 + c] * Aout[6 + c]));
        const double veps = 1e-2 * std::max(std::sqrt(std::min(pb.M.G[0], std::min(pb.M.G[4], pb.M.G[8]))), oh);
        // 2. seeds: every output voxel within `margin` output voxels of a crossing cell's box
        //    (and not settled above).
        per_thread.assign(nthreads, {});
#pragma omp parallel for schedule(dynamic, 64)
        for (int64_t ci = 0; ci < ncells; ++ci) {
            auto &out = per_thread[omp_get_thread_num()];
            const Cell &c = cells[ci];
            double lo[3] = {INF, INF, INF}, hi[3] = {-INF, -INF, -INF};
            for (int q = 0; q < 8; ++q) {
                double u[3] = {(double)c.o[0] + (q >> 2 & 1), (double)c.o[1] + (q >> 1 & 1), (double)c.o[2] + (q & 1)};
                double w[3];
                for (int r = 0; r < 3; ++r) w[r] = Ain[r * 3] * u[0] + Ain[r * 3 + 1] * u[1] + Ain[r * 3 + 2] * u[2] + tin[r] - tout[r];
                for (int r = 0; r < 3; ++r) {
                    double x = oinv[r * 3] * w[0] + oinv[r * 3 + 1] * w[1] + oinv[r * 3 + 2] * w[2];
                    lo[r] = std::min(lo[r], x);
                    hi[r] = std::max(hi[r], x);
                }
            }
            int64_t a0 = (int64_t)std::ceil(lo[0] - margin), a1 = (int64_t)std::floor(hi[0] + margin);
            int64_t b0 = (int64_t)std::ceil(lo[1] - margin), b1 = (int64_t)std::floor(hi[1] + margin);
            int64_t c0 = (int64_t)std::ceil(lo[2] - margin), c1 = (int64_t)std::floor(hi[2] + margin);
            for (int64_t i = a0; i <= a1; ++i)
                for (int64_t j = b0; j <= b1; ++j)
                    for (int64_t k = c0; k <= c1; ++k) {
                        if (sc.on || nprior > 0) {
                            const int32_t b = band.find(i >> 3, j >> 3, k >> 3);
                            if (b >= 0 && band.blocks[b].st[leaf_offset(i, j, k)] != UNKNOWN) continue;
                        }
                        out.emplace_back(pack_key(i, j, k), (int32_t)ci);
                    }
        }
        std::vector<std::pair<int64_t, int32_t>> pairs;
        {
            size_t total = 0;
            for (auto &v : per_thread) total += v.size();
            pairs.reserve(total);
            for (auto &v : per_thread) {
                pairs.insert(pairs.end(), v.begin(), v.end());
                std::vector<std::pair<int64_t, int32_t>>().swap(v);
            }
        }
        {
            // Sorted in parallel pieces, then merged (the pairs are distinct: one order).
            const int64_t np = (int64_t)pairs.size();
            const int pieces = np < 65536 ? 1 : std::min(nthreads, 16);
            std::vector<int64_t> cut(pieces + 1);
            for (int q = 0; q <= pieces; ++q) cut[q] = np * q / pieces;
#pragma omp parallel for schedule(static, 1)
            for (int q = 0; q < pieces; ++q) std::sort(pairs.begin() + cut[q], pairs.begin() + cut[q + 1]);
            for (int w = 1; w < pieces; w *= 2) {
#pragma omp parallel for schedule(static, 1)
                for (int q = 0; q < pieces; q += 2 * w) {
                    if (q + w >= pieces) continue;
                    const int64_t e = cut[std::min(pieces, q + 2 * w)];
                    std::inplace_merge(pairs.begin() + cut[q], pairs.begin() + cut[q + w], pairs.begin() + e);
                }
            }
        }
        std::vector<int64_t> starts;
        for (size_t i = 0; i < pairs.size(); ++i)
            if (i == 0 || pairs[i].first != pairs[i - 1].first) starts.push_back((int64_t)i);
        starts.push_back((int64_t)pairs.size());
        const int64_t nseed = (int64_t)starts.size() - 1;
        std::vector<Result> seed(nseed);
        std::vector<std::vector<std::pair<double, int32_t>>> orders(nthreads);
#pragma omp parallel for schedule(dynamic, 64)
        for (int64_t g = 0; g < nseed; ++g) {
            int64_t key = pairs[starts[g]].first;
            double u[3];
            pb.to_input(unpack(key, 0), unpack(key, 1), unpack(key, 2), u);
            // Only a seed within the guard is kept, so no cell needs solving that cannot
            // come nearer (the bounds prune those, and nothing farther is recorded).
            Result best;
            if (sc.on) {
                Result r;
                if (csg_shortcut(pb, sc, unpack(key, 0), unpack(key, 1), unpack(key, 2), r)) {
                    seed[g] = r;
                    continue;
                }
            }
            best.d2 = guard * guard;
            // Nearest cells first (by the lower bound where there is one), so the pruning
            // bites: the cell of the closest point usually comes first.
            int64_t n = starts[g + 1] - starts[g];
            auto &order = orders[omp_get_thread_num()];
            order.resize(n);
            for (int64_t q = 0; q < n; ++q) {
                const Cell &c = cells[pairs[starts[g] + q].second];
                double ctr[3] = {c.o[0] + 0.5, c.o[1] + 0.5, c.o[2] + 0.5};
                double key = pb.M.dist2(ctr, u);
                if (pb.diagonal) {
                    double xs[3] = {u[0] - c.o[0], u[1] - c.o[1], u[2] - c.o[2]};
                    key = bound2(pb, pairs[starts[g] + q].second, xs);
                }
                order[q] = {key, pairs[starts[g] + q].second};
            }
            std::sort(order.begin(), order.end());
            for (auto &oc : order) {
                // (sorted by the very bound solve_cell prunes with: the rest is pruned too)
                if (pb.diagonal && oc.first >= best.d2) break;
                // (each cell's nearest point, not only a local one: solve_cell_all)
                if (nfields == 1) {
                    solve_cell_all(pb, oc.second, u, veps, best);
                } else {
                    const Cell &c = cells[oc.second];
                    double st[3] = {u[0] - c.o[0], u[1] - c.o[1], u[2] - c.o[2]};
                    solve_cell(pb, oc.second, st, u, best);
                }
            }
            seed[g] = best;
        }
        // 3. keep the exact seeds.
        for (int64_t g = 0; g < nseed; ++g) {
            const Result &r = seed[g];
            int64_t key = pairs[starts[g]].first;
            int64_t i = unpack(key, 0), j = unpack(key, 1), k = unpack(key, 2);
            if (r.cell < 0 || !(r.d2 <= guard * guard)) continue;
            int32_t b = band.get(i >> 3, j >> 3, k >> 3, true);
            int off = (int)leaf_offset(i, j, k);
            band.store(b, off, r, cells);
            Block &B = band.blocks[b];
            // (a seed tried every cell whose box is within the guard, and its distance is)
            B.ver[off] = 1;
            double d = B.d[off];
            B.st[off] = d < cutoff ? KEPT : FAR;
            if (d < cutoff) front.emplace_back(b, off);
        }
        std::vector<std::pair<int64_t, int32_t>>().swap(pairs);
        // 4. grow the band a layer at a time from the kept voxels.
        std::vector<std::pair<int32_t, int32_t>> pending;
        std::vector<Result> res;
        // The closest point of a voxel from its neighbours' closest points (walks from each
        // of their cells). With `only_if_better`, nothing is done unless a neighbour's point
        // is nearer than the voxel's own (a repair sweep).
        const double vtol = 1e-6 * pb.rcell;
        // (one field only: the two-field results keep the walks' points, seams and all; the
        // check there is not measured yet and costs several times the rest)
        const bool check = nfields == 1;
        // (and only within six input voxels of the surface, where a crumpled surface's
        // pieces compete: a cell is checked for every voxel within this reach of it, so a
        // band of w voxels would cost w^2 cells a voxel; farther the walks' points stand)
        // (six output voxels on a coarser output: its whole band, as a level of detail's
        // voxels farther than six input voxels hold walks' points off by a tenth of a voxel)
        const double creach = std::min(cutoff, 6.0 * std::max(std::sqrt(std::min(pb.M.G[0], std::min(pb.M.G[4], pb.M.G[8]))), oh));
        // (the walks of voxels the check will search look no further than their first end;
        // axis-aligned inputs only, where the check searches each cell by branch and bound,
        // and outputs no finer than the input, whose values are asked to within a hundredth
        // of a voxel the check's eps may take twice; the repair sweeps still run after)
        const double hin = std::sqrt(std::min(pb.M.G[0], std::min(pb.M.G[4], pb.M.G[8])));
        const bool searched = check && pb.diagonal && oh >= hin * (1.0 - 1e-9);
        const double ring_d2 = !searched ? -1.0 : (creach >= cutoff ? INF : (creach + veps) * (creach + veps));
        auto compute = [&](int32_t bi, int off, bool only_if_better, Result &best) -> bool {
            int64_t key = band.keys[bi];
            int64_t i = unpack(key, 0) * 8 + (off >> 6), j = unpack(key, 1) * 8 + ((off >> 3) & 7),
                    k = unpack(key, 2) * 8 + (off & 7);
            if (!only_if_better && sc.on && csg_shortcut(pb, sc, i, j, k, best)) return true;
            // (what the shortcut set is exact: no repair sweep revisits it)
            if (only_if_better && band.blocks[bi].exact[off]) return false;
            double u[3];
            pb.to_input(i, j, k, u);
            int32_t scell[27];
            float ss[27][3];
            double sp[27][3];  // the points, input index space
            double sd[27];
            uint8_t su[27];
            uint8_t sq[27];  // which neighbour (13: the voxel itself)
            int ns = 0;
            double own = INF;
            const Block &self = band.blocks[bi];
            const double tol = 1e-6 * pb.rcell;
            if (only_if_better) {
                // A repair sweep first only asks whether any neighbour's point is nearer
                // than the voxel's own, lies on another piece of the surface (the far side
                // of a medial surface between the two fields), or far from its own.
                own = self.d[off];
                const bool has = self.cell[off] >= 0;
                double po[3] = {0, 0, 0};
                if (has)
                    for (int a = 0; a < 3; ++a) po[a] = self.co[off][a] + (double)self.s[off][a];
                bool better = false;
                const double lim = own - tol, lim2_lo = lim * lim * (1.0 - 1e-12), lim2_hi = lim * lim * (1.0 + 1e-12);
                for (int q = 0; q < 27 && !better; ++q) {
                    if (q == 13) continue;
                    int64_t ni = i + q / 9 - 1, nj = j + (q / 3) % 3 - 1, nk = k + q % 3 - 1;
                    int32_t b = band.near(bi, i, j, k, ni, nj, nk);
                    if (b < 0) continue;
                    int no = (int)leaf_offset(ni, nj, nk);
                    const Block &B = band.blocks[b];
                    if (!(B.st[no] == KEPT || B.st[no] == FAR) || B.cell[no] < 0) continue;
                    double pnt[3] = {B.co[no][0] + (double)B.s[no][0], B.co[no][1] + (double)B.s[no][1],
                                     B.co[no][2] + (double)B.s[no][2]};
                    if (B.surf[no] != self.surf[off]) better = true;
                    else if (lim > 0.0) {
                        // sqrt(d2) < lim, the square root taken only next to the limit
                        const double d2 = pb.M.dist2(pnt, u);
                        better = d2 < lim2_lo || (d2 <= lim2_hi && std::sqrt(d2) < lim);
                    }
                    if (has && !better) {
                        double dd = 0.0;
                        for (int a = 0; a < 3; ++a) dd += (pnt[a] - po[a]) * (pnt[a] - po[a]);
                        better = dd > pb.sheet2;
                    }
                }
                if (!better) return false;
                if (has) {
                    scell[0] = self.cell[off];
                    su[0] = self.surf[off];
                    for (int a = 0; a < 3; ++a) {
                        ss[0][a] = self.s[off][a];
                        sp[0][a] = po[a];
                    }
                    sd[0] = own * own;
                    sq[0] = 13;
                    ns = 1;
                }
            }
            for (int q = 0; q < 27; ++q) {
                if (q == 13) continue;
                int64_t ni = i + q / 9 - 1, nj = j + (q / 3) % 3 - 1, nk = k + q % 3 - 1;
                int32_t b = band.near(bi, i, j, k, ni, nj, nk);
                if (b < 0) continue;
                int no = (int)leaf_offset(ni, nj, nk);
                const Block &B = band.blocks[b];
                if (!(B.st[no] == KEPT || B.st[no] == FAR) || B.cell[no] < 0) continue;
                int32_t ci = B.cell[no];
                if (std::find(scell, scell + ns, ci) != scell + ns) continue;
                for (int a = 0; a < 3; ++a) sp[ns][a] = B.co[no][a] + (double)B.s[no][a];
                sd[ns] = pb.M.dist2(sp[ns], u);
                scell[ns] = ci;
                su[ns] = B.surf[no];
                sq[ns] = (uint8_t)q;
                for (int a = 0; a < 3; ++a) ss[ns][a] = B.s[no][a];
                ++ns;
            }
            // Nearest neighbour closest points first (an insertion sort of their indices,
            // stable like the swaps it replaces).
            uint8_t ord[27];
            for (int a = 0; a < ns; ++a) ord[a] = (uint8_t)a;
            for (int a = 1; a < ns; ++a)
                for (int b2 = a; b2 > 0 && sd[ord[b2]] < sd[ord[b2 - 1]]; --b2) std::swap(ord[b2], ord[b2 - 1]);
            // Walk from the nearest, and from others only where they lie on another sheet of
            // the surface (more than two cells from every start taken): neighbours on one
            // sheet lead to the same closest point, so one walk finds it.
            uint8_t tk[27];
            int nk = 0;
            for (int a = 0; a < ns; ++a) {
                const int e = ord[a];
                const double *pa = sp[e];
                bool near = false;
                for (int t = 0; t < nk && !near; ++t) {
                    const double *pt = sp[tk[t]];
                    double dd = 0.0;
                    for (int q = 0; q < 3; ++q) dd += (pa[q] - pt[q]) * (pa[q] - pt[q]);
                    near = dd < pb.sheet2 && su[tk[t]] == su[e];
                }
                if (near) continue;
                tk[nk++] = (uint8_t)e;
            }
            // (each start behind the predicted one: the walk from the neighbour's own cell is
            // kept, so no point the walk reached before is lost; the bounds prune it where
            // the predicted cell's point is nearer)
            int32_t wc[54];
            float ws[54][3];
            int nw = 0;
            for (int t0 = 0; t0 < nk; ++t0) {
                const int a = tk[t0];
                if (!only_if_better) {
                    // Start where the closest point is expected: the neighbour's point moved
                    // by the tangential part of the step from the neighbour to this voxel
                    // (on one sheet the closest point follows the voxel along the surface),
                    // so the walk's first cell usually holds it, not a cell beside it.
                    const int q = sq[a];
                    double xn[3];
                    pb.to_input(i + q / 9 - 1, j + (q / 3) % 3 - 1, k + q % 3 - 1, xn);
                    double nu[3], dl[3];
                    for (int t = 0; t < 3; ++t) {
                        nu[t] = xn[t] - sp[a][t];
                        dl[t] = u[t] - xn[t];
                    }
                    double Gnu[3];
                    for (int r = 0; r < 3; ++r) Gnu[r] = pb.M.G[r * 3] * nu[0] + pb.M.G[r * 3 + 1] * nu[1] + pb.M.G[r * 3 + 2] * nu[2];
                    const double nn = nu[0] * Gnu[0] + nu[1] * Gnu[1] + nu[2] * Gnu[2];
                    const double tdot = nn > 1e-12 ? (dl[0] * Gnu[0] + dl[1] * Gnu[1] + dl[2] * Gnu[2]) / nn : 0.0;
                    double pp[3];
                    int64_t o[3];
                    for (int t = 0; t < 3; ++t) {
                        pp[t] = sp[a][t] + dl[t] - tdot * nu[t];
                        o[t] = (int64_t)std::floor(pp[t]);
                    }
                    const Cell &c0 = cells[scell[a]];
                    const int64_t n = (!(nn > 1e-12) || (o[0] == c0.o[0] && o[1] == c0.o[1] && o[2] == c0.o[2]))
                                          ? -1
                                          : pb.find_near(scell[a], o[0], o[1], o[2]);
                    if (n >= 0) {
                        wc[nw] = (int32_t)n;
                        for (int t = 0; t < 3; ++t) ws[nw][t] = (float)(pp[t] - (double)o[t]);
                        ++nw;
                    }
                }
                wc[nw] = scell[a];
                for (int t = 0; t < 3; ++t) ws[nw][t] = ss[a][t];
                ++nw;
            }
            walk(pb, wc, ws, nw, u, best, ring_d2);
            return !only_if_better || std::sqrt(best.d2) < own - tol;
        };
        std::vector<std::pair<int32_t, int32_t>> touched;
        double ginv[9];
        invert3(pb.M.G, ginv, "input transform is singular");
        for (int pass = 0;; ++pass) {
        for (int sweep = pass == 0 ? 0 : 1;; ++sweep) {
        while (!front.empty()) {
            ++layers;
            pending.clear();
            for (auto &fv : front) {
                int64_t key = band.keys[fv.first];
                int64_t i = unpack(key, 0) * 8 + (fv.second >> 6), j = unpack(key, 1) * 8 + ((fv.second >> 3) & 7),
                        k = unpack(key, 2) * 8 + (fv.second & 7);
                for (int q = 0; q < 27; ++q) {
                    if (q == 13) continue;
                    int64_t ni = i + q / 9 - 1, nj = j + (q / 3) % 3 - 1, nk = k + q % 3 - 1;
                    int32_t b = band.near(fv.first, i, j, k, ni, nj, nk);
                    if (b < 0) b = band.get(ni >> 3, nj >> 3, nk >> 3, true);
                    int off = (int)leaf_offset(ni, nj, nk);
                    uint8_t &st = band.blocks[b].st[off];
                    if (st == UNKNOWN) {
                        st = PENDING;
                        pending.emplace_back(b, off);
                    }
                }
            }
            res.assign(pending.size(), Result());
            const int64_t np = (int64_t)pending.size();
#pragma omp parallel for schedule(dynamic, 64)
            for (int64_t p = 0; p < np; ++p) compute(pending[p].first, pending[p].second, false, res[p]);
            front.clear();
            for (int64_t p = 0; p < np; ++p) {
                int off = pending[p].second;
                band.store(pending[p].first, off, res[p], cells);
                Block &B = band.blocks[pending[p].first];
                double d = B.d[off];
                if (d < cutoff) {
                    B.st[off] = KEPT;
                    front.emplace_back(pending[p].first, off);
                } else {
                    B.st[off] = FAR;
                }
                if (sweep > 0) touched.emplace_back(pending[p].first, off);
            }
        }
        // Repair: a voxel reached first from one side of a medial surface (a crease, a
        // thin part) may have a neighbour whose closest point is nearer than its own; walk
        // from those, a Jacobi sweep at a time, and grow the band again where it widens.
        // (the repair sweeps run before the check as they did without it, so the check
        // only ever lowers a value: it keeps what the walks found wherever that is nearest)
        if (sweep >= 4) break;
        pending.clear();
        if (sweep == 0) {
            // (every voxel, the checked ones too: on a near-degenerate piece, an offset box's
            // faces two voxels in, where the values are zeros but for float rounding, the
            // check left voxels beside its edges 0.2-0.6 voxel too far when this sweep was
            // skipped for them)
            for (size_t b = 0; b < band.blocks.size(); ++b)
                for (int q = 0; q < 512; ++q)
                    if ((band.blocks[b].st[q] == KEPT || band.blocks[b].st[q] == FAR) && !band.blocks[b].exact[q])
                        pending.emplace_back((int32_t)b, q);
        } else {
            // Later sweeps look only around what the last one changed (and what grew).
            constexpr uint8_t QUEUED = 0x80;
            for (auto &tv : touched) {
                int64_t key = band.keys[tv.first];
                int64_t i = unpack(key, 0) * 8 + (tv.second >> 6), j = unpack(key, 1) * 8 + ((tv.second >> 3) & 7),
                        k = unpack(key, 2) * 8 + (tv.second & 7);
                for (int q = 0; q < 27; ++q) {
                    int64_t ni = i + q / 9 - 1, nj = j + (q / 3) % 3 - 1, nk = k + q % 3 - 1;
                    int32_t b = band.near(tv.first, i, j, k, ni, nj, nk);
                    if (b < 0) continue;
                    int off = (int)leaf_offset(ni, nj, nk);
                    uint8_t &st = band.blocks[b].st[off];
                    if (st == KEPT || st == FAR) {
                        st |= QUEUED;
                        pending.emplace_back(b, off);
                    }
                }
            }
            for (auto &pv : pending) band.blocks[pv.first].st[pv.second] &= (uint8_t)~QUEUED;
        }
        touched.clear();
        res.assign(pending.size(), Result());
        std::vector<uint8_t> changed(pending.size(), 0);
        const int64_t np = (int64_t)pending.size();
#pragma omp parallel for schedule(dynamic, 256)
        for (int64_t p = 0; p < np; ++p) changed[p] = compute(pending[p].first, pending[p].second, true, res[p]);
        int64_t nchanged = 0;
        for (int64_t p = 0; p < np; ++p) {
            if (!changed[p]) continue;
            ++nchanged;
            int off = pending[p].second;
            band.store(pending[p].first, off, res[p], cells);
            Block &B = band.blocks[pending[p].first];
            double d = B.d[off];
            if (d < cutoff && B.st[off] == FAR) front.emplace_back(pending[p].first, off);
            B.st[off] = d < cutoff ? KEPT : FAR;
            touched.emplace_back(pending[p].first, off);
        }
        repaired += nchanged;
        if (!nchanged) break;
        }
        // 4b. the check (check_cells) of every voxel whose value came from a walk and is not
        //     checked yet; what it improves is repaired and grown around as above, and
        //     checked again, until a check changes nothing.
        if (!check || pass >= 16) break;
        std::vector<int32_t> vblk;
        for (size_t b = 0; b < band.blocks.size(); ++b) {
            const Block &B = band.blocks[b];
            for (int q = 0; q < 512; ++q)
                if ((B.st[q] == KEPT || B.st[q] == FAR) && !B.exact[q] && !B.ver[q]) {
                    vblk.push_back((int32_t)b);
                    break;
                }
        }
        std::vector<std::vector<std::pair<std::pair<int32_t, int32_t>, Result>>> found(nthreads);
        const int64_t nvb = (int64_t)vblk.size();
#pragma omp parallel for schedule(dynamic, 1)
        for (int64_t q = 0; q < nvb; ++q) {
            const int32_t b = vblk[q];
            Block &B = band.blocks[b];
            const int64_t key = band.keys[b];
            const int64_t bx = unpack(key, 0), by = unpack(key, 1), bz = unpack(key, 2);
            Columns C;
            block_columns(pb, ginv, bx, by, bz, creach, C);
            auto &out = found[omp_get_thread_num()];
            for (int off = 0; off < 512; ++off) {
                if (!((B.st[off] == KEPT || B.st[off] == FAR) && !B.exact[off] && !B.ver[off])) continue;
                B.ver[off] = 1;
                const double own = B.cell[off] >= 0 ? B.d[off] : INF;
                // (only a point nearer by the check's eps is looked for: the bounds prune the
                // cells beside the one holding the point, whose pieces come that near)
                const double lim = std::min(own - std::max(vtol, veps), cutoff);
                if (!(lim > 0.0) || lim > creach) continue;
                double u[3];
                pb.to_input(bx * 8 + (off >> 6), by * 8 + ((off >> 3) & 7), bz * 8 + (off & 7), u);
                Result r;
                r.d2 = lim * lim;
                // (a stored point inside its cell, no face held: its cell's answer, as above)
                bool inner = B.cell[off] >= 0;
                for (int a = 0; a < 3; ++a) inner = inner && B.s[off][a] > 1e-6f && B.s[off][a] < 1.0f - 1e-6f;
                check_cells(pb, ginv, C, u, inner ? B.cell[off] : -1, veps, r);
                if (r.cell >= 0) out.push_back({{b, off}, r});
            }
        }
        touched.clear();
        for (auto &v : found)
            for (auto &e : v) {
                const int32_t b = e.first.first;
                const int off = e.first.second;
                band.store(b, off, e.second, cells);
                Block &B = band.blocks[b];
                B.ver[off] = 1;
                const double d = B.d[off];
                if (d < cutoff && B.st[off] == FAR) front.emplace_back(b, off);
                B.st[off] = d < cutoff ? KEPT : FAR;
                touched.emplace_back(b, off);
                ++checked;
            }
        if (touched.empty()) break;
        }
    }
    // 5. the leaves: signed distances where kept, +-cutoff elsewhere, signs from the result
    //    field at each voxel centre. Blocks with no kept voxel are dropped.
    std::vector<int32_t> keep;
    for (size_t b = 0; b < band.blocks.size(); ++b) {
        const Block &B = band.blocks[b];
        bool any = false;
        for (int q = 0; q < 512; ++q)
            if (B.st[q] == KEPT) {
                any = true;
                break;
            }
        if (any) keep.push_back((int32_t)b);
    }
    std::sort(keep.begin(), keep.end(), [&](int32_t a, int32_t b) { return band.keys[a] < band.keys[b]; });
    const size_t nl = keep.size();
    auto origins = new_array<int32_t>({nl, 3});
    auto values = new_array<float>({nl, 512});
    auto active = new_array<bool>({nl, 512});
    // (with want_points: each kept voxel's closest point, as its cell's origin and the local
    // coordinates in it, input index space, and its distance: what a later call takes as prior)
    const size_t np_out = want_points ? nl : 0;
    auto pco = new_array<int32_t>({np_out, 512, 3});
    auto ps_out = new_array<float>({np_out, 512, 3});
    auto pdist = new_array<double>({np_out, 512});
    {
        int32_t *oco = pco.data();
        float *os = ps_out.data();
        double *od = pdist.data();
        int32_t *po = origins.data();
        float *pv = values.data();
        bool *pa = active.data();
        nb::gil_scoped_release release;
        std::vector<double> local_vals[2];
#pragma omp parallel for schedule(dynamic, 4) firstprivate(local_vals)
        for (int64_t n = 0; n < (int64_t)nl; ++n) {
            const Block &B = band.blocks[keep[n]];
            int64_t key = band.keys[keep[n]];
            int64_t ox = unpack(key, 0) * 8, oy = unpack(key, 1) * 8, oz = unpack(key, 2) * 8;
            po[n * 3] = (int32_t)ox;
            po[n * 3 + 1] = (int32_t)oy;
            po[n * 3 + 2] = (int32_t)oz;
            // The input voxels under the block's voxel centres, fetched once per field (a
            // rotated or much coarser output may cover too many: then sample one by one).
            double lo[3] = {INF, INF, INF}, hi[3] = {-INF, -INF, -INF};
            for (int q = 0; q < 8; ++q) {
                double u[3];
                pb.to_input(ox + 7 * (q >> 2), oy + 7 * ((q >> 1) & 1), oz + 7 * (q & 1), u);
                for (int a = 0; a < 3; ++a) {
                    lo[a] = std::min(lo[a], u[a]);
                    hi[a] = std::max(hi[a], u[a]);
                }
            }
            int64_t b0[3];
            int64_t ext = 0;
            for (int a = 0; a < 3; ++a) {
                b0[a] = (int64_t)std::floor(lo[a]);
                ext = std::max(ext, (int64_t)std::floor(hi[a]) + 2 - b0[a]);
            }
            const bool local = ext <= 48;
            if (local)
                for (int f = 0; f < nfields; ++f) {
                    local_vals[f].resize((size_t)(ext * ext * ext));
                    gather(F[f], b0[0], b0[1], b0[2], (int)ext, local_vals[f].data());
                }
            auto field_at = [&](int f, const double *u) -> double {
                if (!local) return sample(F[f], u);
                double f0 = std::floor(u[0]), f1 = std::floor(u[1]), f2 = std::floor(u[2]);
                int64_t i = (int64_t)f0 - b0[0], j = (int64_t)f1 - b0[1], k = (int64_t)f2 - b0[2];
                double x = u[0] - f0, y = u[1] - f1, z = u[2] - f2;
                const double *L = local_vals[f].data();
                double v[8];
                for (int q = 0; q < 8; ++q) v[q] = L[((i + (q >> 2 & 1)) * ext + (j + (q >> 1 & 1))) * ext + k + (q & 1)];
                // The same arithmetic as sample(), so the signs agree to the last bit.
                double c00 = v[0] * (1 - z) + v[1] * z, c01 = v[2] * (1 - z) + v[3] * z;
                double c10 = v[4] * (1 - z) + v[5] * z, c11 = v[6] * (1 - z) + v[7] * z;
                double c0 = c00 * (1 - y) + c01 * y, c1 = c10 * (1 - y) + c11 * y;
                return c0 * (1 - x) + c1 * x;
            };
            for (int q = 0; q < 512; ++q) {
                double u[3];
                pb.to_input(ox + (q >> 6), oy + ((q >> 3) & 7), oz + (q & 7), u);
                double fa = field_at(0, u) - lev[0], r = fa;
                if (nfields == 2) {
                    double fb = field_at(1, u);
                    r = op == 1 ? std::min(fa, fb) : (op == 2 ? std::max(fa, fb) : std::max(fa, -fb));
                }
                double sgn = r < 0.0 ? -1.0 : 1.0;
                bool kept = B.st[q] == KEPT;
                pv[n * 512 + q] = (float)(sgn * (kept ? B.d[q] : cutoff));
                pa[n * 512 + q] = kept;
                if (want_points) {
                    for (int a = 0; a < 3; ++a) {
                        oco[(n * 512 + q) * 3 + a] = kept ? B.co[q][a] : 0;
                        os[(n * 512 + q) * 3 + a] = kept ? B.s[q][a] : 0.0f;
                    }
                    od[n * 512 + q] = kept ? B.d[q] : -1.0;
                }
            }
        }
    }
    nb::object cells_out = nb::none();
    if (want_cells && !cache) {
        auto *c = new CellCache;
        c->cells = std::move(own_cells);
        c->keys = std::move(pb.keys);
        c->taint = std::move(sc.taint);
        c->aux = std::move(pb.aux);
        c->sig = sig;
        cells_out = nb::cast(c, nb::rv_policy::take_ownership);
    } else if (want_cells) {
        cells_out = cells_in;
    }
    return {origins, values, active, ncells, (int64_t)nl, layers, pco, ps_out, pdist, cells_out};
}

}  // namespace

}  // namespace distmap::levelset

NB_MODULE(_native, m) {
    using namespace nanobind::literals;
    m.doc() = "Compiled kernels of distmap.levelset: exact re-distancing to trilinear zero sets.";
    nanobind::class_<distmap::levelset::CellCache>(m, "CellCache",
                                             "The crossing cells of one field, kept for another call on it.");
    m.def("redistance", &distmap::levelset::redistance, "ka"_a, "va"_a, "a1k"_a, "a1v"_a, "a2k"_a, "a2v"_a,
          "a3k"_a, "a3v"_a, "bga"_a, "kb"_a, "vb"_a, "b1k"_a, "b1v"_a, "b2k"_a, "b2v"_a, "b3k"_a, "b3v"_a,
          "bgb"_a, "op"_a, "level"_a, "Ain"_a, "tin"_a, "Aout"_a, "tout"_a, "cutoff"_a, "margin"_a, "shortcut"_a,
          "prior_ijk"_a, "prior_co"_a, "prior_s"_a, "prior_d"_a, "want_points"_a,
          "cells"_a.none(), "want_cells"_a);
}
