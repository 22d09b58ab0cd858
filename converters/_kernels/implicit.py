"""Numba kernels for implicit shapes: primitive distances, the CSG bound, exact re-distancing.

A scene arrives *compiled* (see :mod:`distmap.converters.implicit`) as a tuple ``sc`` of
contiguous arrays, all in world units:

``ptype`` (P,) int64
    Primitive kind (``SPHERE`` ... ``HALF_SPACE``).
``pframe`` (P, 12) float64
    World-to-local rigid map: ``local = Rt @ (x - t) / s`` with ``Rt`` row-major in
    ``[0:9]`` and ``t`` in ``[9:12]``.
``pscale`` (P,) float64
    Uniform scale ``s``: ``sdf_world(x) = s * sdf_local(local)``.
``pparam`` (P, 4) float64
    Local parameters (half extents, radii; see ``_local_sdf``).
``prog`` (K, 2) int64
    The CSG tree in postfix: ``(OP_PRIM, j)`` pushes primitive ``j``'s distance,
    ``(OP_NEG, 0)`` negates the top (complement), ``(OP_MIN, n)`` / ``(OP_MAX, n)``
    replace the top ``n`` values by their min (union) / max (intersection).
``stype`` (S,) int64, ``sprim`` (S,) int64, ``stag`` (S,) int64, ``sparam`` (S, 12) float64
    The smooth *supporting surfaces* of the primitives (planes, spheres, infinite
    cylinders, tori) in world space: ``sparam = [c (3), a (3), major, radius,
    patch centre (3), patch radius]``; the patch sphere encloses the part of the
    surface that belongs to the primitive's boundary (infinite for a half-space), so
    ``max(|f_s(x)|, |x - centre| - radius)`` bounds the distance to any candidate on it.
    Two surfaces of one primitive meet in a real edge only when their tags differ
    (the faces of a box along different axes; a cylinder's side and its caps).

Exact re-distancing (``_exact_point``) finds the distance to the boundary of the CSG
solid ``S`` by enumerating the critical points of the distance on the strata of the
arrangement of supporting surfaces (the boundary of ``S`` is a union of pieces of
them): foot points on surfaces (faces), closest points on the intersection curves of
two surfaces (edges, by a tangent-step iteration with a secant curvature correction)
and intersection points of three surfaces (vertices, by Newton's method). A candidate
counts only if it lies on the boundary of ``S``: the CSG membership is evaluated at
points an ``eps`` either side of every surface through the candidate (dual-basis
offsets), and the candidate is on the boundary when those memberships differ. This
is the classical characterisation of the closest point on a piecewise-smooth surface
(the minimiser lies in the relative interior of one stratum, where it is a critical
point of the distance restricted to that stratum); see A. Requicha, "Representations
for rigid solids", ACM Computing Surveys 12(4), 1980, for the CSG boundary
classification, and M. W. Jones, J. A. Bærentzen, M. Sramek, "3D distance fields: a
survey of techniques and applications", IEEE TVCG 12(4), 2006, for why the min/max
CSG combination is only a bound.

Pure functions: arrays and scalars in, arrays out; no I/O, no Python objects. Small
helpers that take arrays are inlined at the numba IR level (``inline="always"``):
an ordinary call would touch the arrays' reference counts on every voxel, which
costs ten times the arithmetic once two threads share the scene.
"""

from __future__ import annotations

import math

import numpy as np

from distmap._jit import njit, prange

# Primitive kinds (local frames: axes of symmetry along +z, centred at the origin).
SPHERE = 0  # pparam: radius
BOX = 1  # pparam: half extents x, y, z
ROUNDED_BOX = 2  # pparam: half extents x, y, z, rounding radius
CYLINDER = 3  # pparam: radius, half height (capped, axis z)
CAPSULE = 4  # pparam: radius, half length of the core segment (axis z)
TORUS = 5  # pparam: major radius, minor radius (axis z)
HALF_SPACE = 6  # local z <= 0 is inside

# Supporting surface kinds.
S_PLANE = 0  # point c, unit normal a
S_SPHERE = 1  # centre c, radius
S_CYLINDER = 2  # point c on the axis, unit axis a, radius (infinite)
S_TORUS = 3  # centre c, unit axis a, major, radius (minor)

OP_PRIM = 0
OP_NEG = 1
OP_MIN = 2
OP_MAX = 3

_MAX_PROJECT_IT = 40
_GIVE_UP_IT = 10
_MAX_CURVE_IT = 80
_MAX_VERTEX_IT = 40


# --------------------------------------------------------------------------------------
# primitives in their local frames (Quilez's closed forms; each one an exact distance)
# --------------------------------------------------------------------------------------
@njit
def _local_sdf(kind, par0, par1, par2, par3, px, py, pz):
    if kind == SPHERE:
        return math.sqrt(px * px + py * py + pz * pz) - par0
    if kind == BOX or kind == ROUNDED_BOX:
        rr = par3 if kind == ROUNDED_BOX else 0.0
        qx = abs(px) - (par0 - rr)
        qy = abs(py) - (par1 - rr)
        qz = abs(pz) - (par2 - rr)
        ox = max(qx, 0.0)
        oy = max(qy, 0.0)
        oz = max(qz, 0.0)
        return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0) - rr
    if kind == CYLINDER:
        dr = math.sqrt(px * px + py * py) - par0
        dz = abs(pz) - par1
        ox = max(dr, 0.0)
        oz = max(dz, 0.0)
        return min(max(dr, dz), 0.0) + math.sqrt(ox * ox + oz * oz)
    if kind == CAPSULE:
        cz = min(max(pz, -par1), par1)
        dz = pz - cz
        return math.sqrt(px * px + py * py + dz * dz) - par0
    if kind == TORUS:
        qx = math.sqrt(px * px + py * py) - par0
        return math.sqrt(qx * qx + pz * pz) - par1
    # HALF_SPACE
    return pz


@njit
def _radial(px, py):
    """Unit vector of (px, py, 0) and its length; (1, 0) on the axis."""
    r = math.sqrt(px * px + py * py)
    if r > 0.0:
        return px / r, py / r, r
    return 1.0, 0.0, 0.0


@njit
def _local_sdf_grad(kind, par0, par1, par2, par3, px, py, pz):
    """Exact distance and its unit gradient (outward normal of the nearest point)."""
    if kind == SPHERE:
        r = math.sqrt(px * px + py * py + pz * pz)
        if r > 0.0:
            return r - par0, px / r, py / r, pz / r
        return -par0, 1.0, 0.0, 0.0
    if kind == BOX or kind == ROUNDED_BOX:
        rr = par3 if kind == ROUNDED_BOX else 0.0
        sx = 1.0 if px >= 0.0 else -1.0
        sy = 1.0 if py >= 0.0 else -1.0
        sz = 1.0 if pz >= 0.0 else -1.0
        qx = abs(px) - (par0 - rr)
        qy = abs(py) - (par1 - rr)
        qz = abs(pz) - (par2 - rr)
        if qx > 0.0 or qy > 0.0 or qz > 0.0:
            ox = max(qx, 0.0)
            oy = max(qy, 0.0)
            oz = max(qz, 0.0)
            o = math.sqrt(ox * ox + oy * oy + oz * oz)
            return o - rr, sx * ox / o, sy * oy / o, sz * oz / o
        if qx >= qy and qx >= qz:
            return qx - rr, sx, 0.0, 0.0
        if qy >= qz:
            return qy - rr, 0.0, sy, 0.0
        return qz - rr, 0.0, 0.0, sz
    if kind == CYLINDER:
        ux, uy, rho = _radial(px, py)
        sz = 1.0 if pz >= 0.0 else -1.0
        dr = rho - par0
        dz = abs(pz) - par1
        if dr > 0.0 or dz > 0.0:
            ox = max(dr, 0.0)
            oz = max(dz, 0.0)
            o = math.sqrt(ox * ox + oz * oz)
            return o, ox * ux / o, ox * uy / o, oz * sz / o
        if dr >= dz:
            return dr, ux, uy, 0.0
        return dz, 0.0, 0.0, sz
    if kind == CAPSULE:
        cz = min(max(pz, -par1), par1)
        dz = pz - cz
        r = math.sqrt(px * px + py * py + dz * dz)
        if r > 0.0:
            return r - par0, px / r, py / r, dz / r
        return -par0, 1.0, 0.0, 0.0
    if kind == TORUS:
        ux, uy, rho = _radial(px, py)
        qx = rho - par0
        r = math.sqrt(qx * qx + pz * pz)
        if r > 0.0:
            return r - par1, qx * ux / r, qx * uy / r, pz / r
        return -par1, ux, uy, 0.0
    return pz, 0.0, 0.0, 1.0


@njit(inline="always")
def _prim_sdf(j, x, y, z, sc):
    # Index the 2-D arrays directly: a row view would touch the array's reference
    # count, which threads sharing the scene then fight over.
    ptype, f, pscale, pp = sc[0], sc[1], sc[2], sc[3]
    s = pscale[j]
    dx = x - f[j, 9]
    dy = y - f[j, 10]
    dz = z - f[j, 11]
    lx = (f[j, 0] * dx + f[j, 1] * dy + f[j, 2] * dz) / s
    ly = (f[j, 3] * dx + f[j, 4] * dy + f[j, 5] * dz) / s
    lz = (f[j, 6] * dx + f[j, 7] * dy + f[j, 8] * dz) / s
    return s * _local_sdf(ptype[j], pp[j, 0], pp[j, 1], pp[j, 2], pp[j, 3], lx, ly, lz)


@njit(inline="always")
def _prim_sdf_grad(j, x, y, z, sc):
    # Index the 2-D arrays directly: a row view would touch the array's reference
    # count, which threads sharing the scene then fight over.
    ptype, f, pscale, pp = sc[0], sc[1], sc[2], sc[3]
    s = pscale[j]
    dx = x - f[j, 9]
    dy = y - f[j, 10]
    dz = z - f[j, 11]
    lx = (f[j, 0] * dx + f[j, 1] * dy + f[j, 2] * dz) / s
    ly = (f[j, 3] * dx + f[j, 4] * dy + f[j, 5] * dz) / s
    lz = (f[j, 6] * dx + f[j, 7] * dy + f[j, 8] * dz) / s
    d, gx, gy, gz = _local_sdf_grad(ptype[j], pp[j, 0], pp[j, 1], pp[j, 2], pp[j, 3], lx, ly, lz)
    # world gradient = R @ g_local with R = Rt^T
    wx = f[j, 0] * gx + f[j, 3] * gy + f[j, 6] * gz
    wy = f[j, 1] * gx + f[j, 4] * gy + f[j, 7] * gz
    wz = f[j, 2] * gx + f[j, 5] * gy + f[j, 8] * gz
    return s * d, wx, wy, wz


# --------------------------------------------------------------------------------------
# the CSG program
# --------------------------------------------------------------------------------------
@njit(inline="always")
def _run(prog, vals, stack):
    sp = 0
    for i in range(prog.shape[0]):
        op = prog[i, 0]
        arg = prog[i, 1]
        if op == OP_PRIM:
            stack[sp] = vals[arg]
            sp += 1
        elif op == OP_NEG:
            stack[sp - 1] = -stack[sp - 1]
        elif op == OP_MIN:
            m = stack[sp - arg]
            for q in range(sp - arg + 1, sp):
                m = min(m, stack[q])
            sp -= arg
            stack[sp] = m
            sp += 1
        else:
            m = stack[sp - arg]
            for q in range(sp - arg + 1, sp):
                m = max(m, stack[q])
            sp -= arg
            stack[sp] = m
            sp += 1
    return stack[0]


@njit(inline="always")
def _bound_at(x, y, z, sc, vals, stack):
    for j in range(vals.shape[0]):
        vals[j] = _prim_sdf(j, x, y, z, sc)
    return _run(sc[4], vals, stack)


@njit(inline="always")
def _inside_at(x, y, z, sc, vals, stack):
    return _bound_at(x, y, z, sc, vals, stack) < 0.0


@njit
def _inside(x, y, z, sc, vals, stack):
    """:func:`_inside_at` as an ordinary call (keeps rarely used sites small to compile)."""
    return _inside_at(x, y, z, sc, vals, stack)


@njit
def _prim_sdf_grad_call(j, x, y, z, sc):
    """:func:`_prim_sdf_grad` as an ordinary call."""
    return _prim_sdf_grad(j, x, y, z, sc)


@njit
def _sensitive(j, vals, tmp, stack, prog):
    """True if flipping primitive ``j``'s membership flips the CSG expression's."""
    for q in range(vals.shape[0]):
        tmp[q] = vals[q]
    tmp[j] = -1.0
    v_in = _run(prog, tmp, stack) < 0.0
    tmp[j] = 1.0
    return v_in != (_run(prog, tmp, stack) < 0.0)


# --------------------------------------------------------------------------------------
# supporting surfaces (each value an exact signed distance to the smooth surface)
# --------------------------------------------------------------------------------------
@njit
def _perp(ax, ay, az):
    if abs(ax) < 0.9:
        ex, ey, ez = 1.0, 0.0, 0.0
    else:
        ex, ey, ez = 0.0, 1.0, 0.0
    d = ex * ax + ey * ay + ez * az
    ux = ex - d * ax
    uy = ey - d * ay
    uz = ez - d * az
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    return ux / n, uy / n, uz / n


@njit
def _surf_eval(s, x, y, z, sc):
    """Signed distance to supporting surface ``s`` and its unit gradient."""
    kind = sc[5][s]
    sp = sc[8]
    if kind == S_PLANE:
        f = (x - sp[s, 0]) * sp[s, 3] + (y - sp[s, 1]) * sp[s, 4] + (z - sp[s, 2]) * sp[s, 5]
        return f, sp[s, 3], sp[s, 4], sp[s, 5]
    vx = x - sp[s, 0]
    vy = y - sp[s, 1]
    vz = z - sp[s, 2]
    if kind == S_SPHERE:
        r = math.sqrt(vx * vx + vy * vy + vz * vz)
        if r > 0.0:
            return r - sp[s, 7], vx / r, vy / r, vz / r
        return -sp[s, 7], 1.0, 0.0, 0.0
    va = vx * sp[s, 3] + vy * sp[s, 4] + vz * sp[s, 5]
    wx = vx - va * sp[s, 3]
    wy = vy - va * sp[s, 4]
    wz = vz - va * sp[s, 5]
    rho = math.sqrt(wx * wx + wy * wy + wz * wz)
    if rho > 0.0:
        ux = wx / rho
        uy = wy / rho
        uz = wz / rho
    else:
        ux, uy, uz = _perp(sp[s, 3], sp[s, 4], sp[s, 5])
    if kind == S_CYLINDER:
        return rho - sp[s, 7], ux, uy, uz
    # S_TORUS
    qx = rho - sp[s, 6]
    r = math.sqrt(qx * qx + va * va)
    if r > 0.0:
        return r - sp[s, 7], (qx * ux + va * sp[s, 3]) / r, (qx * uy + va * sp[s, 4]) / r, (qx * uz + va * sp[s, 5]) / r
    return -sp[s, 7], ux, uy, uz


@njit
def _patch_gap(s, x, y, z, sc):
    """Distance from the point to the sphere enclosing surface ``s``'s patch (or less)."""
    sp = sc[8]
    dx = x - sp[s, 8]
    dy = y - sp[s, 9]
    dz = z - sp[s, 10]
    return math.sqrt(dx * dx + dy * dy + dz * dz) - sp[s, 11]


@njit
def _project2(s, t, px, py, pz, tol, sc):
    """Newton (minimum-norm steps) onto the curve where surfaces ``s`` and ``t`` meet.

    From a seed near the curve it converges quadratically; surfaces that do not meet
    near the seed are given up after ``_GIVE_UP_IT`` steps without that.
    """
    res0 = 0.0
    for it in range(_MAX_PROJECT_IT):
        f, ax, ay, az = _surf_eval(s, px, py, pz, sc)
        g, bx, by, bz = _surf_eval(t, px, py, pz, sc)
        if abs(f) <= tol and abs(g) <= tol:
            return True, px, py, pz, ax, ay, az, bx, by, bz
        res = abs(f) + abs(g)
        if it == 0:
            res0 = res
        elif it >= _GIVE_UP_IT and res > 1e-6 * res0:
            break
        ab = ax * bx + ay * by + az * bz
        det = 1.0 - ab * ab
        if det < 1e-12:
            break
        al = (-f + g * ab) / det
        be = (-g + f * ab) / det
        px += al * ax + be * bx
        py += al * ay + be * by
        pz += al * az + be * bz
    return False, px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


@njit
def _curve_closest(s, t, x, y, z, px, py, pz, tol, scale, sc):
    """Closest point to ``(x, y, z)`` on the curve ``s = t = 0``, starting from ``p``.

    Alternates a Newton projection onto the curve with a step along its tangent; the
    step is divided by ``1 - (x - p) . k`` where ``k`` is the curvature vector estimated
    from successive tangents (a secant Newton step on ``(x - p(s)) . t(s) = 0``).
    """
    have_prev = False
    have_k = False
    kx = ky = kz = 0.0
    qx = qy = qz = 0.0
    sx = sy = sz = 0.0
    for _ in range(_MAX_CURVE_IT):
        ok, px, py, pz, ax, ay, az, bx, by, bz = _project2(s, t, px, py, pz, tol, sc)
        if not ok:
            return False, px, py, pz, ax, ay, az, bx, by, bz
        tx = ay * bz - az * by
        ty = az * bx - ax * bz
        tz = ax * by - ay * bx
        tn = math.sqrt(tx * tx + ty * ty + tz * tz)
        if tn < 1e-6:
            return False, px, py, pz, ax, ay, az, bx, by, bz
        tx /= tn
        ty /= tn
        tz /= tn
        if have_prev:
            if tx * sx + ty * sy + tz * sz < 0.0:
                tx = -tx
                ty = -ty
                tz = -tz
            sig = (px - qx) * tx + (py - qy) * ty + (pz - qz) * tz
            if abs(sig) > 1e-7 * scale:
                kx = (tx - sx) / sig
                ky = (ty - sy) / sig
                kz = (tz - sz) / sig
                have_k = True
        rx = x - px
        ry = y - py
        rz = z - pz
        step = rx * tx + ry * ty + rz * tz
        if abs(step) <= tol:
            return True, px, py, pz, ax, ay, az, bx, by, bz
        if have_k:
            den = 1.0 - (rx * kx + ry * ky + rz * kz)
            if den > 0.25:
                step /= den
        qx, qy, qz = px, py, pz
        sx, sy, sz = tx, ty, tz
        have_prev = True
        px += step * tx
        py += step * ty
        pz += step * tz
    return False, px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


@njit
def _vertex(s, t, u, px, py, pz, tol, sc):
    """Newton's method for a point on all three surfaces, from ``p``."""
    for _ in range(_MAX_VERTEX_IT):
        f, ax, ay, az = _surf_eval(s, px, py, pz, sc)
        g, bx, by, bz = _surf_eval(t, px, py, pz, sc)
        h, cx, cy, cz = _surf_eval(u, px, py, pz, sc)
        # rows a, b, c; cofactors b x c, c x a, a x b
        bcx = by * cz - bz * cy
        bcy = bz * cx - bx * cz
        bcz = bx * cy - by * cx
        det = ax * bcx + ay * bcy + az * bcz
        if abs(f) <= tol and abs(g) <= tol and abs(h) <= tol:
            return abs(det) > 1e-6, px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz
        if abs(det) < 1e-6:
            break
        cax = cy * az - cz * ay
        cay = cz * ax - cx * az
        caz = cx * ay - cy * ax
        abx = ay * bz - az * by
        aby = az * bx - ax * bz
        abz = ax * by - ay * bx
        px -= (f * bcx + g * cax + h * abx) / det
        py -= (f * bcy + g * cay + h * aby) / det
        pz -= (f * bcz + g * caz + h * abz) / det
    return False, px, py, pz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


# --------------------------------------------------------------------------------------
# boundary classification
# --------------------------------------------------------------------------------------
@njit
def _on_boundary(cx, cy, cz, nrm, m, eps, sc, vals, stack):
    """True if the point lies on the boundary of the CSG solid.

    ``nrm[:m]`` are the unit normals of the ``m`` (1..3) surfaces through the point
    (``nrm`` is a (6, 3) scratch array; rows 3..5 receive the dual basis). Membership is sampled at ``c + eps * sum(sigma_k w_k)`` for all sign patterns
    ``sigma``, with ``w`` the dual basis (``n_j . w_k = delta_jk``), so each sample
    lies on a definite side of every surface; the point is on the boundary when the
    samples disagree.
    """
    if m == 1:
        for q in range(3):
            nrm[3, q] = nrm[0, q]
    elif m == 2:
        g01 = nrm[0, 0] * nrm[1, 0] + nrm[0, 1] * nrm[1, 1] + nrm[0, 2] * nrm[1, 2]
        det = 1.0 - g01 * g01
        if det < 1e-12:
            return False
        for q in range(3):
            nrm[3, q] = (nrm[0, q] - g01 * nrm[1, q]) / det
            nrm[4, q] = (nrm[1, q] - g01 * nrm[0, q]) / det
    else:
        a0, a1, a2 = nrm[0, 0], nrm[0, 1], nrm[0, 2]
        b0, b1, b2 = nrm[1, 0], nrm[1, 1], nrm[1, 2]
        c0, c1, c2 = nrm[2, 0], nrm[2, 1], nrm[2, 2]
        bc0 = b1 * c2 - b2 * c1
        bc1 = b2 * c0 - b0 * c2
        bc2 = b0 * c1 - b1 * c0
        det = a0 * bc0 + a1 * bc1 + a2 * bc2
        if abs(det) < 1e-6:
            return False
        nrm[3, 0], nrm[3, 1], nrm[3, 2] = bc0 / det, bc1 / det, bc2 / det
        nrm[4, 0] = (c1 * a2 - c2 * a1) / det
        nrm[4, 1] = (c2 * a0 - c0 * a2) / det
        nrm[4, 2] = (c0 * a1 - c1 * a0) / det
        nrm[5, 0] = (a1 * b2 - a2 * b1) / det
        nrm[5, 1] = (a2 * b0 - a0 * b2) / det
        nrm[5, 2] = (a0 * b1 - a1 * b0) / det
    wmax = 0.0
    for k in range(m):
        wmax = max(wmax, math.sqrt(nrm[3 + k, 0] ** 2 + nrm[3 + k, 1] ** 2 + nrm[3 + k, 2] ** 2))
    e = eps / wmax
    first = False
    for pattern in range(1 << m):
        ox = oy = oz = 0.0
        for k in range(m):
            sgn = e if (pattern >> k) & 1 else -e
            ox += sgn * nrm[3 + k, 0]
            oy += sgn * nrm[3 + k, 1]
            oz += sgn * nrm[3 + k, 2]
        ins = _inside_at(cx + ox, cy + oy, cz + oz, sc, vals, stack)
        if pattern == 0:
            first = ins
        elif ins != first:
            return True
    return False


@njit
def _allowed(s, t, sc):
    return sc[6][s] != sc[6][t] or sc[7][s] != sc[7][t]


# --------------------------------------------------------------------------------------
# exact distance at one point
# --------------------------------------------------------------------------------------
@njit
def _own_points(x, y, z, eps, sc, vals, tmp, stack, order, nrm, state):
    """Step 1: each primitive's own closest point, nearest primitive first.

    The first one on the boundary is optimal among all points of primitives at least
    as far, so the scan stops there. Updates ``state`` (best distance, point, normal)
    and returns how many primitives came before the stop (those nearer).
    """
    npr = vals.shape[0]
    for idx in range(npr):
        j = order[idx]
        a = abs(vals[j])
        if a >= state[0]:
            return idx
        d, gx, gy, gz = _prim_sdf_grad_call(j, x, y, z, sc)
        cx = x - d * gx
        cy = y - d * gy
        cz = z - d * gz
        if idx == 0 and abs(vals[order[1]]) > a + 4.0 * eps:
            # No other primitive's surface comes within |d| + eps of the point (only
            # the nearest can be so isolated), so their memberships at the closest
            # point are those at the point: flip primitive j in the CSG expression.
            on = _sensitive(j, vals, tmp, stack, sc[4])
        else:
            nrm[0, 0], nrm[0, 1], nrm[0, 2] = gx, gy, gz
            on = _on_boundary(cx, cy, cz, nrm, 1, eps, sc, tmp, stack)
        if on:
            state[0] = a
            state[1], state[2], state[3] = cx, cy, cz
            state[4], state[5], state[6] = gx, gy, gz
            return idx
    return npr


@njit
def _collect(x, y, z, hit, sc, vals, order, rel, relf, best):
    """Supporting surfaces of the primitives before ``hit`` that could hold a nearer
    boundary point: ``rel[:n]`` with lower bounds ``relf[:n]`` on their distance."""
    pstart = sc[9]
    nrel = 0
    for idx in range(hit):
        j = order[idx]
        if abs(vals[j]) >= best:
            break
        for s in range(pstart[j], pstart[j + 1]):
            f, gx, gy, gz = _surf_eval(s, x, y, z, sc)
            # no point of the primitive's boundary is nearer than |vals[j]|
            lb = max(max(abs(f), abs(vals[j])), _patch_gap(s, x, y, z, sc))
            if lb < best:
                rel[nrel] = s
                relf[nrel] = lb
                nrel += 1
    return nrel


@njit
def _faces(x, y, z, nrel, eps, sc, tmp, stack, nrm, rel, relf, state):
    """Step 2a: the foot point on each surface (its unique nearest point)."""
    for r in range(nrel):
        if relf[r] >= state[0]:
            continue
        f, gx, gy, gz = _surf_eval(rel[r], x, y, z, sc)
        cx = x - f * gx
        cy = y - f * gy
        cz = z - f * gz
        nrm[0, 0], nrm[0, 1], nrm[0, 2] = gx, gy, gz
        if _on_boundary(cx, cy, cz, nrm, 1, eps, sc, tmp, stack):
            state[0] = abs(f)
            state[1], state[2], state[3] = cx, cy, cz
            state[4], state[5], state[6] = gx, gy, gz


@njit
def _edges(x, y, z, nrel, eps, tol, scale, sc, tmp, stack, nrm, rel, relf, state, pts):
    """Step 2b: the nearest point on the curve where two surfaces meet.

    Seeded at either surface's foot point; converged points go to ``pts[r1, r2]`` as
    seeds for the vertices.
    """
    for r1 in range(nrel):
        for r2 in range(r1 + 1, nrel):
            s = rel[r1]
            t = rel[r2]
            if not _allowed(s, t, sc) or max(relf[r1], relf[r2]) >= state[0]:
                continue
            ok = False
            for seed in range(2):
                f, gx, gy, gz = _surf_eval(s if seed == 0 else t, x, y, z, sc)
                ok, px, py, pz, ax, ay, az, bx, by, bz = _curve_closest(
                    s, t, x, y, z, x - f * gx, y - f * gy, z - f * gz, tol, scale, sc
                )
                if ok:
                    break
            if not ok:
                continue
            pts[r1, r2, 0], pts[r1, r2, 1], pts[r1, r2, 2] = px, py, pz
            dd = math.sqrt((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2)
            if dd < state[0]:
                nrm[0, 0], nrm[0, 1], nrm[0, 2] = ax, ay, az
                nrm[1, 0], nrm[1, 1], nrm[1, 2] = bx, by, bz
                if _on_boundary(px, py, pz, nrm, 2, eps, sc, tmp, stack):
                    state[0] = dd
                    state[1], state[2], state[3] = px, py, pz
                    state[4], state[5], state[6] = ax + bx, ay + by, az + bz


@njit
def _vertices(x, y, z, nrel, eps, tol, sc, tmp, stack, nrm, rel, relf, state, pts):
    """Step 2c: points where three surfaces meet, by Newton from the edge points."""
    for r1 in range(nrel):
        for r2 in range(r1 + 1, nrel):
            for r3 in range(r2 + 1, nrel):
                s = rel[r1]
                t = rel[r2]
                u = rel[r3]
                if max(relf[r1], max(relf[r2], relf[r3])) >= state[0]:
                    continue
                if not (_allowed(s, t, sc) and _allowed(s, u, sc) and _allowed(t, u, sc)):
                    continue
                for seed in range(4):
                    if seed == 0:
                        qx, qy, qz = pts[r1, r2, 0], pts[r1, r2, 1], pts[r1, r2, 2]
                    elif seed == 1:
                        qx, qy, qz = pts[r1, r3, 0], pts[r1, r3, 1], pts[r1, r3, 2]
                    elif seed == 2:
                        qx, qy, qz = pts[r2, r3, 0], pts[r2, r3, 1], pts[r2, r3, 2]
                    else:
                        qx, qy, qz = x, y, z
                    if qx != qx:
                        continue
                    ok, px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz = _vertex(s, t, u, qx, qy, qz, tol, sc)
                    if not ok:
                        continue
                    dd = math.sqrt((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2)
                    if dd >= state[0]:
                        continue
                    nrm[0, 0], nrm[0, 1], nrm[0, 2] = ax, ay, az
                    nrm[1, 0], nrm[1, 1], nrm[1, 2] = bx, by, bz
                    nrm[2, 0], nrm[2, 1], nrm[2, 2] = cx, cy, cz
                    if _on_boundary(px, py, pz, nrm, 3, eps, sc, tmp, stack):
                        state[0] = dd
                        state[1], state[2], state[3] = px, py, pz
                        state[4], state[5], state[6] = ax + bx + cx, ay + by + cy, az + bz + cz


@njit
def _exact_point(x, y, z, b, reach, eps, tol, scale, sc, vals, tmp, stack, order, nrm, rel, relf):
    """Signed distance to the CSG boundary if it is below ``reach``.

    Returns ``(found, d, cx, cy, cz, nx, ny, nz)``: ``d`` is the signed distance
    (negative inside), ``c`` the closest boundary point, ``n`` the outward normal
    (the unit gradient of the distance). ``found`` is False when no boundary point is
    closer than ``reach``; then ``d`` is ``+-reach`` by the sign of the bound.

    The caller has filled ``vals`` with the primitives' distances at the point and
    passes their CSG bound ``b``; ``tmp``, ``stack``, ``order``, ``nrm``, ``rel`` and
    ``relf`` are scratch arrays. The steps live in separate functions: numba's
    compile time grows steeply with the size of one function.
    """
    npr = vals.shape[0]
    sign = -1.0 if b < 0.0 else 1.0
    nan = np.nan
    if npr == 1:
        d, gx, gy, gz = _prim_sdf_grad_call(0, x, y, z, sc)
        if abs(d) >= reach:
            return False, sign * reach, nan, nan, nan, nan, nan, nan
        return True, d, x - d * gx, y - d * gy, z - d * gz, gx, gy, gz
    # insertion sort of the primitives by |distance| (P is small; no allocation)
    for idx in range(npr):
        j = idx
        a = abs(vals[idx])
        while j > 0 and abs(vals[order[j - 1]]) > a:
            order[j] = order[j - 1]
            j -= 1
        order[j] = idx
    state = np.full(7, nan)
    state[0] = reach
    hit = _own_points(x, y, z, eps, sc, vals, tmp, stack, order, nrm, state)
    if hit > 0:
        # nearer primitives whose own closest point is hidden: faces, edges and
        # vertices of their supporting surfaces
        nrel = _collect(x, y, z, hit, sc, vals, order, rel, relf, state[0])
        _faces(x, y, z, nrel, eps, sc, tmp, stack, nrm, rel, relf, state)
        if nrel >= 2:
            pts = np.full((nrel, nrel, 3), nan)
            _edges(x, y, z, nrel, eps, tol, scale, sc, tmp, stack, nrm, rel, relf, state, pts)
            if nrel >= 3:
                _vertices(x, y, z, nrel, eps, tol, sc, tmp, stack, nrm, rel, relf, state, pts)
    best = state[0]
    if best >= reach:
        return False, sign * reach, nan, nan, nan, nan, nan, nan
    bx, by, bz = state[1], state[2], state[3]
    if best > 0.0:
        nx = (x - bx) / (sign * best)
        ny = (y - by) / (sign * best)
        nz = (z - bz) / (sign * best)
    else:
        # On the boundary: the candidate's surface normal, turned outward.
        nn = math.sqrt(state[4] ** 2 + state[5] ** 2 + state[6] ** 2)
        nx, ny, nz = state[4] / nn, state[5] / nn, state[6] / nn
        if _inside(x + eps * nx, y + eps * ny, z + eps * nz, sc, tmp, stack):
            nx, ny, nz = -nx, -ny, -nz
    return True, sign * best, bx, by, bz, nx, ny, nz


@njit
def _zero_sign(x, y, z, eps, sc, tmp, stack):
    """Side of a point where the bound is exactly 0 (it lies on a primitive's surface).

    Lattice-aligned scenes put voxel centres on faces that two primitives share (two
    boxes side by side): the bound says 0 there whether the point is inside the
    solid or on its boundary. Membership ``eps`` away along eight skew directions
    (none in an axis-aligned or diagonal plane, so the samples leave the shared
    face) decides: -1 if all are inside, else +1 (on the boundary the distance
    then comes out 0 anyway).
    """
    for k in range(8):
        ox = (0.5903 if k & 1 else -0.5903) * eps
        oy = (0.7165 if k & 2 else -0.7165) * eps
        oz = (0.3717 if k & 4 else -0.3717) * eps
        if not _inside(x + ox, y + oy, z + oz, sc, tmp, stack):
            return 1.0
    return -1.0


@njit(inline="always")
def _fast_point(x, y, z, b, reach, eps, sc, vals, tmp, stack):
    """The common case, decided without re-distancing.

    Returns ``(status, d, cx, cy, cz, nx, ny, nz)`` with status 1: exact (a single
    primitive, or the nearest primitive is the only one within ``|d| + 4 eps`` and the
    CSG expression is sensitive to it, so its own closest point is on the boundary and
    no boundary point can be nearer); 0: no boundary point within ``reach``; -1:
    undecided (call :func:`_exact_deep`). ``vals`` holds the primitives' distances.
    """
    npr = vals.shape[0]
    nan = np.nan
    if npr == 1:
        d, gx, gy, gz = _prim_sdf_grad_call(0, x, y, z, sc)
        if abs(d) >= reach:
            return 0, d, nan, nan, nan, nan, nan, nan
        return 1, d, x - d * gx, y - d * gy, z - d * gz, gx, gy, gz
    i1 = 0
    a1 = np.inf
    a2 = np.inf
    for j in range(npr):
        a = abs(vals[j])
        if a < a1:
            a2 = a1
            a1 = a
            i1 = j
        elif a < a2:
            a2 = a
    if a1 >= reach:
        return 0, 0.0, nan, nan, nan, nan, nan, nan
    if a2 <= a1 + 4.0 * eps:
        return -1, 0.0, nan, nan, nan, nan, nan, nan
    if not _sensitive(i1, vals, tmp, stack, sc[4]):
        if a2 >= reach:
            return 0, 0.0, nan, nan, nan, nan, nan, nan
        return -1, 0.0, nan, nan, nan, nan, nan, nan
    d, gx, gy, gz = _prim_sdf_grad_call(i1, x, y, z, sc)
    tmp[i1] = -1.0
    orient = 1.0 if _run(sc[4], tmp, stack) < 0.0 else -1.0
    sign = -1.0 if b < 0.0 else 1.0
    return 1, sign * a1, x - d * gx, y - d * gy, z - d * gz, orient * gx, orient * gy, orient * gz


@njit
def _exact_deep(x, y, z, b, reach, eps, tol, scale, sc, vals, tmp, stack, order, nrm, rel, relf):
    """:func:`_exact_point`, by iterative deepening when ``reach`` is infinite.

    The true distance is at least ``|b|``; trying reaches ``2|b|``, ``8|b|``, ...
    prunes every surface farther than the reach, and a reach that finds a boundary
    point finds the nearest one.
    """
    if reach < np.inf:
        return _exact_point(x, y, z, b, reach, eps, tol, scale, sc, vals, tmp, stack, order, nrm, rel, relf)
    r = max(2.0 * abs(b), 1e-6 * scale)
    while True:
        res = _exact_point(x, y, z, b, r, eps, tol, scale, sc, vals, tmp, stack, order, nrm, rel, relf)
        if res[0] or r == np.inf:
            return res
        r = 4.0 * r if r < 1e12 * scale else np.inf


_CHUNK = 256
# The smallest positive float: a bound of exactly 0 given the sign _zero_sign found.
_TINY = 5e-324


@njit(parallel=True)
def bound_points(pts, sc, out):
    """CSG min/max bound at (M, 3) world points into ``out`` (M,) float64."""
    m = pts.shape[0]
    nchunk = (m + _CHUNK - 1) // _CHUNK
    npr = sc[0].shape[0]
    nst = sc[4].shape[0] + 1
    for c in prange(nchunk):
        vals = np.empty(npr)
        stack = np.empty(nst)
        for i in range(c * _CHUNK, min(m, (c + 1) * _CHUNK)):
            out[i] = _bound_at(pts[i, 0], pts[i, 1], pts[i, 2], sc, vals, stack)


@njit
def _exact_chunk(lo, hi, pts, reach, eps, tol, scale, sc, out_d, out_c, out_n):
    npr = sc[0].shape[0]
    prog = sc[4]
    vals = np.empty(npr)
    tmp = np.empty(npr)
    order = np.empty(npr, np.int64)
    stack = np.empty(sc[4].shape[0] + 1)
    nrm = np.empty((6, 3))
    rel = np.empty(sc[5].shape[0] + 1, np.int64)
    relf = np.empty(sc[5].shape[0] + 1)
    for i in range(lo, hi):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        # written out rather than through _bound_at: numba inlines one level of
        # inline="always" cheaply, but a nested one costs ten times the arithmetic
        for j in range(npr):
            vals[j] = _prim_sdf(j, x, y, z, sc)
        b = _run(prog, vals, stack)
        if b == 0.0 and npr > 1:
            b = _zero_sign(x, y, z, eps, sc, tmp, stack) * _TINY
        st, d, cx, cy, cz, nx, ny, nz = _fast_point(x, y, z, b, reach, eps, sc, vals, tmp, stack)
        if st == 0:
            d = reach if b >= 0.0 else -reach
        elif st < 0:
            ok, d, cx, cy, cz, nx, ny, nz = _exact_deep(
                x, y, z, b, reach, eps, tol, scale, sc, vals, tmp, stack, order, nrm, rel, relf
            )
        out_d[i] = d
        out_c[i, 0], out_c[i, 1], out_c[i, 2] = cx, cy, cz
        out_n[i, 0], out_n[i, 1], out_n[i, 2] = nx, ny, nz


@njit(parallel=True)
def exact_points(pts, reach, eps, tol, scale, sc, out_d, out_c, out_n):
    """Exact signed distance, closest boundary point and outward normal at (M, 3) points.

    Points with no boundary point closer than ``reach`` get ``+-reach`` and NaN points.
    The parallel loop only hands out chunks: the work is in a serial function, which
    numba compiles much faster than the body of a parallel loop.
    """
    m = pts.shape[0]
    nchunk = (m + _CHUNK - 1) // _CHUNK
    for c in prange(nchunk):
        _exact_chunk(c * _CHUNK, min(m, (c + 1) * _CHUNK), pts, reach, eps, tol, scale, sc, out_d, out_c, out_n)


@njit
def _eval_leaf(leaf, origins, h, ox, oy, oz, reach, background, fill, exact, eps, tol, scale, sc, values, active):
    npr = sc[0].shape[0]
    prog = sc[4]
    vals = np.empty(npr)
    tmp = np.empty(npr)
    order = np.empty(npr, np.int64)
    stack = np.empty(sc[4].shape[0] + 1)
    nrm = np.empty((6, 3))
    rel = np.empty(sc[5].shape[0] + 1, np.int64)
    relf = np.empty(sc[5].shape[0] + 1)
    inf = np.inf
    n_act = 0
    n_in = 0
    i0 = origins[leaf, 0]
    j0 = origins[leaf, 1]
    k0 = origins[leaf, 2]
    for a in range(8):
        x = ox + h * (i0 + a)
        for b in range(8):
            y = oy + h * (j0 + b)
            for c in range(8):
                z = oz + h * (k0 + c)
                off = a * 64 + b * 8 + c
                for j in range(npr):  # _bound_at, written out (see _exact_chunk)
                    vals[j] = _prim_sdf(j, x, y, z, sc)
                bnd = _run(prog, vals, stack)
                if bnd == 0.0 and npr > 1:
                    bnd = _zero_sign(x, y, z, eps, sc, tmp, stack) * _TINY
                inside = bnd < 0.0
                r = inf if (fill and inside) else reach
                found = False
                d = 0.0
                if abs(bnd) < r:
                    if exact:
                        d = bnd
                        found = True
                    else:
                        st, d, cx, cy, cz, nx, ny, nz = _fast_point(x, y, z, bnd, r, eps, sc, vals, tmp, stack)
                        if st > 0:
                            found = True
                        elif st < 0:
                            found, d, cx, cy, cz, nx, ny, nz = _exact_deep(
                                x, y, z, bnd, r, eps, tol, scale, sc, vals, tmp, stack, order, nrm, rel, relf
                            )
                if inside:
                    n_in += 1
                if found and abs(d) < r:
                    values[leaf, off] = d
                    active[leaf, off] = True
                    n_act += 1
                else:
                    values[leaf, off] = -background if inside else background
                    active[leaf, off] = False
    if n_act > 0:
        return 1
    if n_in == 512:
        return 2
    if n_in == 0:
        return 0
    return 3


@njit(parallel=True)
def eval_leaves(origins, h, ox, oy, oz, reach, background, fill, exact, eps, tol, scale, sc, values, active, status):
    """Evaluate the voxels of 8^3 leaves.

    Parameters
    ----------
    origins : (N, 3) int32
        Leaf minimum corners, index space; world ``xyz = o + h * ijk``.
    reach : float
        Band half-width, world units (the background).
    fill : bool
        Inside voxels are active with their exact distance at any depth.
    exact : bool
        The bound is already the exact distance (a single primitive).
    values : (N, 512) float32, active : (N, 512) bool
        Outputs in OpenVDB leaf order (offset ``x*64 + y*8 + z``).
    status : (N,) int8
        Output: 1 some voxel active; 2 none active, all inside; 0 none active, all
        outside; 3 none active, mixed signs.
    """
    for leaf in prange(origins.shape[0]):
        status[leaf] = _eval_leaf(
            leaf, origins, h, ox, oy, oz, reach, background, fill, exact, eps, tol, scale, sc, values, active
        )
