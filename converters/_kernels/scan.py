"""Numba kernels behind :mod:`distmap.converters.scan`: sub-voxel re-initialisation.

The density is reconstructed by a tricubic B-spline (Unser, "Splines: a perfect fit
for signal and image processing", IEEE Signal Processing Magazine 16(6), 1999); the
caller supplies the spline coefficients (``scipy.ndimage.spline_filter``). Each
output voxel next to the iso-surface is projected onto the spline's iso-surface by
Chopp's Newton iteration (D. L. Chopp, "Some improvements of the fast marching
method", SIAM J. Sci. Comput. 23(1), 2001, section 3), which converges to the
closest point ``p`` of the reconstructed surface; its distance ``|x - p|`` is exact
for that surface, which is what makes the method second order (and better) near
the surface, rather than the first-order ``(f - iso) / |grad f|`` estimate. Voxels
further out take the closest point of their best 26-neighbour (closest-point
propagation, as OpenVDB's mesh-to-volume propagates primitive indices) and refine
it by the same iteration.

All geometry is done in world units: ``w`` is a world position relative to the
input voxel ``(0, 0, 0)``, input index ``u = Ainv @ w - off`` (``off``: the index
of the coefficient array's first voxel), world gradient ``Ainv.T @ grad_u``.

Pure functions of contiguous arrays and scalars; no I/O, no logging.
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange

__all__ = [
    "bspline_value_grad",
    "bspline_hessian",
    "project_point",
    "project_point_newton",
    "reinit_slab",
    "otsu_threshold_hist",
]

_TINY = 1e-30


@njit
def _weights(t):
    """Cubic B-spline weights and first and second derivatives at fraction ``t``."""
    s = 1.0 - t
    t2 = t * t
    t3 = t2 * t
    w = (s * s * s / 6.0, (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
         (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0, t3 / 6.0)
    d = (-0.5 * s * s, 1.5 * t2 - 2.0 * t, -1.5 * t2 + t + 0.5, 0.5 * t2)
    h = (s, 3.0 * t - 2.0, 1.0 - 3.0 * t, t)
    return w, d, h


@njit
def _clamp(i, n):
    if i < 0:
        return 0
    if i >= n:
        return n - 1
    return i


@njit
def bspline_value_grad(coef, u0, u1, u2):
    """Value and index-space gradient of the tricubic B-spline with coefficients ``coef``.

    Parameters
    ----------
    coef : (X, Y, Z) float32 or float64
        B-spline coefficients; indices outside the array are clamped to its edge.
    u0, u1, u2 : float
        Continuous index position (voxel centres at integers).

    Returns
    -------
    (f, g0, g1, g2) : floats
    """
    n0, n1, n2 = coef.shape
    f0 = np.floor(u0)
    f1 = np.floor(u1)
    f2 = np.floor(u2)
    i0 = np.int64(f0) - 1
    i1 = np.int64(f1) - 1
    i2 = np.int64(f2) - 1
    wa, da, _ = _weights(u0 - f0)
    wb, db, _ = _weights(u1 - f1)
    wc, dc, _ = _weights(u2 - f2)
    f = 0.0
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    inner = i0 >= 0 and i1 >= 0 and i2 >= 0 and i0 + 3 < n0 and i1 + 3 < n1 and i2 + 3 < n2
    for a in range(4):
        ia = i0 + a if inner else _clamp(i0 + a, n0)
        va = 0.0
        vb = 0.0
        vc = 0.0
        for b in range(4):
            ib = i1 + b if inner else _clamp(i1 + b, n1)
            if inner:
                x0 = np.float64(coef[ia, ib, i2])
                x1 = np.float64(coef[ia, ib, i2 + 1])
                x2 = np.float64(coef[ia, ib, i2 + 2])
                x3 = np.float64(coef[ia, ib, i2 + 3])
            else:
                x0 = np.float64(coef[ia, ib, _clamp(i2, n2)])
                x1 = np.float64(coef[ia, ib, _clamp(i2 + 1, n2)])
                x2 = np.float64(coef[ia, ib, _clamp(i2 + 2, n2)])
                x3 = np.float64(coef[ia, ib, _clamp(i2 + 3, n2)])
            s = wc[0] * x0 + wc[1] * x1 + wc[2] * x2 + wc[3] * x3
            sd = dc[0] * x0 + dc[1] * x1 + dc[2] * x2 + dc[3] * x3
            va += wb[b] * s
            vb += db[b] * s
            vc += wb[b] * sd
        f += wa[a] * va
        g0 += da[a] * va
        g1 += wa[a] * vb
        g2 += wa[a] * vc
    return f, g0, g1, g2


@njit
def _value_grad_hess(coef, u0, u1, u2):
    """Value, index gradient and Hessian ``(f, g0, g1, g2, h00, h11, h22, h01, h02, h12)``."""
    n0, n1, n2 = coef.shape
    f0 = np.floor(u0)
    f1 = np.floor(u1)
    f2 = np.floor(u2)
    i0 = np.int64(f0) - 1
    i1 = np.int64(f1) - 1
    i2 = np.int64(f2) - 1
    wa, da, ha = _weights(u0 - f0)
    wb, db, hb = _weights(u1 - f1)
    wc, dc, hc = _weights(u2 - f2)
    f = 0.0
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    h00 = 0.0
    h11 = 0.0
    h22 = 0.0
    h01 = 0.0
    h02 = 0.0
    h12 = 0.0
    # Clamp only stencils that touch the array's edge (the common case needs none).
    inner = i0 >= 0 and i1 >= 0 and i2 >= 0 and i0 + 3 < n0 and i1 + 3 < n1 and i2 + 3 < n2
    k0 = i2 if inner else _clamp(i2, n2)
    k1 = i2 + 1 if inner else _clamp(i2 + 1, n2)
    k2 = i2 + 2 if inner else _clamp(i2 + 2, n2)
    k3 = i2 + 3 if inner else _clamp(i2 + 3, n2)
    for a in range(4):
        ia = i0 + a if inner else _clamp(i0 + a, n0)
        aww = 0.0
        adw = 0.0
        ahw = 0.0
        awd = 0.0
        add = 0.0
        awh = 0.0
        for b in range(4):
            ib = i1 + b if inner else _clamp(i1 + b, n1)
            x0 = np.float64(coef[ia, ib, k0])
            x1 = np.float64(coef[ia, ib, k1])
            x2 = np.float64(coef[ia, ib, k2])
            x3 = np.float64(coef[ia, ib, k3])
            cw = wc[0] * x0 + wc[1] * x1 + wc[2] * x2 + wc[3] * x3
            cd = dc[0] * x0 + dc[1] * x1 + dc[2] * x2 + dc[3] * x3
            ch = hc[0] * x0 + hc[1] * x1 + hc[2] * x2 + hc[3] * x3
            aww += wb[b] * cw
            adw += db[b] * cw
            ahw += hb[b] * cw
            awd += wb[b] * cd
            add += db[b] * cd
            awh += wb[b] * ch
        f += wa[a] * aww
        g0 += da[a] * aww
        g1 += wa[a] * adw
        g2 += wa[a] * awd
        h00 += ha[a] * aww
        h11 += wa[a] * ahw
        h22 += wa[a] * awh
        h01 += da[a] * adw
        h02 += da[a] * awd
        h12 += wa[a] * add
    return f, g0, g1, g2, h00, h11, h22, h01, h02, h12


@njit
def bspline_hessian(coef, u0, u1, u2):
    """(3, 3) index-space Hessian of the tricubic B-spline at ``u``."""
    _, _, _, _, h00, h11, h22, h01, h02, h12 = _value_grad_hess(coef, u0, u1, u2)
    H = np.empty((3, 3))
    H[0, 0] = h00
    H[1, 1] = h11
    H[2, 2] = h22
    H[0, 1] = H[1, 0] = h01
    H[0, 2] = H[2, 0] = h02
    H[1, 2] = H[2, 1] = h12
    return H


@njit
def _world_fg(coef, Ainv, off, w0, w1, w2):
    """Spline value and world gradient at world-relative point ``w``."""
    u0 = Ainv[0, 0] * w0 + Ainv[0, 1] * w1 + Ainv[0, 2] * w2 - off[0]
    u1 = Ainv[1, 0] * w0 + Ainv[1, 1] * w1 + Ainv[1, 2] * w2 - off[1]
    u2 = Ainv[2, 0] * w0 + Ainv[2, 1] * w1 + Ainv[2, 2] * w2 - off[2]
    f, a, b, c = bspline_value_grad(coef, u0, u1, u2)
    # grad_w = Ainv^T grad_u
    g0 = Ainv[0, 0] * a + Ainv[1, 0] * b + Ainv[2, 0] * c
    g1 = Ainv[0, 1] * a + Ainv[1, 1] * b + Ainv[2, 1] * c
    g2 = Ainv[0, 2] * a + Ainv[1, 2] * b + Ainv[2, 2] * c
    return f, g0, g1, g2


@njit
def project_point(coef, Ainv, off, iso, x0, x1, x2, s0, s1, s2, maxit, tol, maxstep):
    """Closest point on ``{spline = iso}`` to ``x`` by Chopp's (2001) iteration.

    Starting at ``s``, each step moves onto the linearised surface
    (``-(f - iso) g / |g|^2``) and along it towards ``x`` (the part of ``x - p``
    normal to ``g``); at convergence ``x - p`` is parallel to the gradient, the
    first-order condition of the closest point.

    Parameters
    ----------
    coef : (X, Y, Z) float array
        Spline coefficients.
    Ainv : (3, 3) float64
        World-to-input-index linear map.
    off : (3,) float64
        Input index of ``coef[0, 0, 0]``.
    iso : float
    x0, x1, x2 : float
        The anchor point (world, relative to input voxel 0).
    s0, s1, s2 : float
        Start point.
    maxit : int
    tol : float
        World length; stop after a step shorter than this.
    maxstep : float
        World length; longer steps are cut to it (keeps the iteration local).

    Returns
    -------
    (p0, p1, p2, last_step, f_start) : the point, the length of the last step
    (``inf`` if the gradient vanished; below ``tol`` when converged) and the spline
    value at the start point.
    """
    p0 = s0
    p1 = s1
    p2 = s2
    f_start = 0.0
    dn = np.inf
    for it in range(maxit):
        f, g0, g1, g2 = _world_fg(coef, Ainv, off, p0, p1, p2)
        if it == 0:
            f_start = f
        gg = g0 * g0 + g1 * g1 + g2 * g2
        if not gg > _TINY:
            return p0, p1, p2, np.inf, f_start
        r = (f - iso) / gg
        v0 = x0 - p0
        v1 = x1 - p1
        v2 = x2 - p2
        vg = (v0 * g0 + v1 * g1 + v2 * g2) / gg
        d0 = -r * g0 + v0 - vg * g0
        d1 = -r * g1 + v1 - vg * g1
        d2 = -r * g2 + v2 - vg * g2
        dn = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if dn > maxstep:
            k = maxstep / dn
            d0 *= k
            d1 *= k
            d2 *= k
        p0 += d0
        p1 += d1
        p2 += d2
        if dn < tol:
            break
    return p0, p1, p2, dn, f_start


@njit
def _world_fgh(coef, Ainv, off, w0, w1, w2):
    """Spline value, world gradient and world Hessian at world point ``w``, as scalars.

    Returns ``(f, g0, g1, g2, H00, H11, H22, H01, H02, H12)``: ``g = Ainv^T grad_u``
    and ``H = Ainv^T H_u Ainv``. Scalars, not arrays: a small array allocated per
    call costs more than the spline evaluation in the parallel voxel loops.
    """
    u0 = Ainv[0, 0] * w0 + Ainv[0, 1] * w1 + Ainv[0, 2] * w2 - off[0]
    u1 = Ainv[1, 0] * w0 + Ainv[1, 1] * w1 + Ainv[1, 2] * w2 - off[1]
    u2 = Ainv[2, 0] * w0 + Ainv[2, 1] * w1 + Ainv[2, 2] * w2 - off[2]
    f, a, b, c, h00, h11, h22, h01, h02, h12 = _value_grad_hess(coef, u0, u1, u2)
    a00 = Ainv[0, 0]
    a01 = Ainv[0, 1]
    a02 = Ainv[0, 2]
    a10 = Ainv[1, 0]
    a11 = Ainv[1, 1]
    a12 = Ainv[1, 2]
    a20 = Ainv[2, 0]
    a21 = Ainv[2, 1]
    a22 = Ainv[2, 2]
    g0 = a00 * a + a10 * b + a20 * c
    g1 = a01 * a + a11 * b + a21 * c
    g2 = a02 * a + a12 * b + a22 * c
    # T = H_u Ainv, column j
    t00 = h00 * a00 + h01 * a10 + h02 * a20
    t10 = h01 * a00 + h11 * a10 + h12 * a20
    t20 = h02 * a00 + h12 * a10 + h22 * a20
    t01 = h00 * a01 + h01 * a11 + h02 * a21
    t11 = h01 * a01 + h11 * a11 + h12 * a21
    t21 = h02 * a01 + h12 * a11 + h22 * a21
    t02 = h00 * a02 + h01 * a12 + h02 * a22
    t12 = h01 * a02 + h11 * a12 + h12 * a22
    t22 = h02 * a02 + h12 * a12 + h22 * a22
    H00 = a00 * t00 + a10 * t10 + a20 * t20
    H11 = a01 * t01 + a11 * t11 + a21 * t21
    H22 = a02 * t02 + a12 * t12 + a22 * t22
    H01 = a00 * t01 + a10 * t11 + a20 * t21
    H02 = a00 * t02 + a10 * t12 + a20 * t22
    H12 = a01 * t02 + a11 * t12 + a21 * t22
    return f, g0, g1, g2, H00, H11, H22, H01, H02, H12


@njit
def project_point_newton(coef, Ainv, off, iso, x0, x1, x2, s0, s1, s2, maxit, tol, maxstep):
    """Closest point on ``{spline = iso}`` to ``x`` by Newton's method on the Lagrangian.

    Solves ``p - x + lam grad f(p) = 0``, ``f(p) = iso`` with the full Hessian
    (quadratic convergence; R. I. Saye, "High-order methods for computing distances
    to implicitly defined surfaces", Commun. Appl. Math. Comput. Sci. 9(1), 2014,
    section 3). Meant for starts on the surface near the answer (a neighbour's
    closest point), where Chopp's first-order tangential update converges only
    linearly, at a rate of about distance times curvature.

    Returns
    -------
    (p0, p1, p2, last_step) : as :func:`project_point`.
    """
    p0 = s0
    p1 = s1
    p2 = s2
    f, g0, g1, g2, H00, H11, H22, H01, H02, H12 = _world_fgh(coef, Ainv, off, p0, p1, p2)
    gg = g0 * g0 + g1 * g1 + g2 * g2
    if not gg > _TINY:
        return p0, p1, p2, np.inf
    lam = ((x0 - p0) * g0 + (x1 - p1) * g1 + (x2 - p2) * g2) / gg
    dn = np.inf
    for it in range(maxit):
        r0 = p0 - x0 + lam * g0
        r1 = p1 - x1 + lam * g1
        r2 = p2 - x2 + lam * g2
        rf = f - iso
        m00 = 1.0 + lam * H00
        m11 = 1.0 + lam * H11
        m22 = 1.0 + lam * H22
        m01 = lam * H01
        m02 = lam * H02
        m12 = lam * H12
        # inverse of the symmetric M by cofactors
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        det = m00 * c00 + m01 * c01 + m02 * c02
        if not abs(det) > 1e-12:
            return p0, p1, p2, np.inf
        a0 = (c00 * r0 + c01 * r1 + c02 * r2) / det
        a1 = (c01 * r0 + c11 * r1 + c12 * r2) / det
        a2 = (c02 * r0 + c12 * r1 + c22 * r2) / det
        b0 = (c00 * g0 + c01 * g1 + c02 * g2) / det
        b1 = (c01 * g0 + c11 * g1 + c12 * g2) / det
        b2 = (c02 * g0 + c12 * g1 + c22 * g2) / det
        gb = g0 * b0 + g1 * b1 + g2 * b2
        if not abs(gb) > _TINY:
            return p0, p1, p2, np.inf
        dl = (rf - (g0 * a0 + g1 * a1 + g2 * a2)) / gb
        d0 = -(a0 + b0 * dl)
        d1 = -(a1 + b1 * dl)
        d2 = -(a2 + b2 * dl)
        dn = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if dn > maxstep:
            k = maxstep / dn
            d0 *= k
            d1 *= k
            d2 *= k
            dl *= k
        p0 += d0
        p1 += d1
        p2 += d2
        lam += dl
        if dn < tol:
            break
        f, g0, g1, g2, H00, H11, H22, H01, H02, H12 = _world_fgh(coef, Ainv, off, p0, p1, p2)
    return p0, p1, p2, dn


@njit
def _curvature_shift(coef, Ainv, off, Sigma, p0, p1, p2):
    """First-order shift of the iso-surface caused by a Gaussian pre-filter.

    Smoothing with covariance ``Sigma`` moves a step edge's mid level by
    ``-1/2 tr(Sigma P Hphi P)`` along the normal (heat flow for time 1/2, i.e.
    mean-curvature motion; for a sphere of radius r and isotropic sigma the 0.5
    level shrinks by sigma^2 / r). With ``Hphi = -P Hf P / |g|`` this returns the
    amount to add to the smoothed signed distance.
    """
    f, g0, g1, g2, H00, H11, H22, H01, H02, H12 = _world_fgh(coef, Ainv, off, p0, p1, p2)
    return _shift_from_fgh(Sigma, g0, g1, g2, H00, H11, H22, H01, H02, H12)


@njit
def _shift_from_fgh(Sigma, g0, g1, g2, H00, H11, H22, H01, H02, H12):
    """:func:`_curvature_shift` from a world gradient and Hessian already at hand."""
    gg = g0 * g0 + g1 * g1 + g2 * g2
    if not gg > 1e-30:
        return 0.0
    gn = np.sqrt(gg)
    n0 = g0 / gn
    n1 = g1 / gn
    n2 = g2 / gn
    # tr(M H) with M = P Sigma P, P = I - n n^T: M_ij = S_ij - n_i s_j - s_i n_j + n_i n_j (n.s).
    s0 = Sigma[0, 0] * n0 + Sigma[0, 1] * n1 + Sigma[0, 2] * n2
    s1 = Sigma[1, 0] * n0 + Sigma[1, 1] * n1 + Sigma[1, 2] * n2
    s2 = Sigma[2, 0] * n0 + Sigma[2, 1] * n1 + Sigma[2, 2] * n2
    nsn = n0 * s0 + n1 * s1 + n2 * s2
    m00 = Sigma[0, 0] - 2.0 * n0 * s0 + n0 * n0 * nsn
    m11 = Sigma[1, 1] - 2.0 * n1 * s1 + n1 * n1 * nsn
    m22 = Sigma[2, 2] - 2.0 * n2 * s2 + n2 * n2 * nsn
    m01 = 0.5 * (Sigma[0, 1] + Sigma[1, 0]) - n0 * s1 - s0 * n1 + n0 * n1 * nsn
    m02 = 0.5 * (Sigma[0, 2] + Sigma[2, 0]) - n0 * s2 - s0 * n2 + n0 * n2 * nsn
    m12 = 0.5 * (Sigma[1, 2] + Sigma[2, 1]) - n1 * s2 - s1 * n2 + n1 * n2 * nsn
    tr = m00 * H00 + m11 * H11 + m22 * H22 + 2.0 * (m01 * H01 + m02 * H02 + m12 * H12)
    return 0.5 * tr / gn


@njit
def _trilinear_clamped(a, u0, u1, u2):
    n0, n1, n2 = a.shape
    if u0 < 0.0:
        u0 = 0.0
    if u1 < 0.0:
        u1 = 0.0
    if u2 < 0.0:
        u2 = 0.0
    if u0 > n0 - 1:
        u0 = n0 - 1.0
    if u1 > n1 - 1:
        u1 = n1 - 1.0
    if u2 > n2 - 1:
        u2 = n2 - 1.0
    f0 = np.floor(u0)
    f1 = np.floor(u1)
    f2 = np.floor(u2)
    i0 = np.int64(f0)
    i1 = np.int64(f1)
    i2 = np.int64(f2)
    t0 = u0 - f0
    t1 = u1 - f1
    t2 = u2 - f2
    acc = 0.0
    for a_ in range(2):
        wa = t0 if a_ == 1 else 1.0 - t0
        if wa == 0.0:
            continue
        ia = min(i0 + a_, n0 - 1)
        for b_ in range(2):
            wb = t1 if b_ == 1 else 1.0 - t1
            if wb == 0.0:
                continue
            ib = min(i1 + b_, n1 - 1)
            for c_ in range(2):
                wc = t2 if c_ == 1 else 1.0 - t2
                if wc == 0.0:
                    continue
                acc += wa * wb * wc * a[ia, ib, min(i2 + c_, n2 - 1)]
    return acc


@njit
def _out_world(Lout, tout, out_lo, i, j, k):
    a = out_lo[0] + i
    b = out_lo[1] + j
    c = out_lo[2] + k
    return (Lout[0, 0] * a + Lout[0, 1] * b + Lout[0, 2] * c + tout[0],
            Lout[1, 0] * a + Lout[1, 1] * b + Lout[1, 2] * c + tout[1],
            Lout[2, 0] * a + Lout[2, 1] * b + Lout[2, 2] * c + tout[2])


@njit(parallel=True)
def _sign_and_valid(dens, off, Ainv, Lout, tout, out_lo, nx, ny, nz, valid_lo, valid_hi, iso, on_nodes):
    """Inside flags (trilinear density > iso) and data-box flags of the slab's voxels."""
    inside = np.zeros((nx, ny, nz), dtype=np.bool_)
    valid = np.zeros((nx, ny, nz), dtype=np.bool_)
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                w0, w1, w2 = _out_world(Lout, tout, out_lo, i, j, k)
                u0 = Ainv[0, 0] * w0 + Ainv[0, 1] * w1 + Ainv[0, 2] * w2
                u1 = Ainv[1, 0] * w0 + Ainv[1, 1] * w1 + Ainv[1, 2] * w2
                u2 = Ainv[2, 0] * w0 + Ainv[2, 1] * w1 + Ainv[2, 2] * w2
                valid[i, j, k] = (valid_lo[0] <= u0 <= valid_hi[0] and valid_lo[1] <= u1 <= valid_hi[1]
                                  and valid_lo[2] <= u2 <= valid_hi[2])
                if on_nodes:
                    # Output centres on input nodes: no interpolation needed.
                    n0, n1, n2 = dens.shape
                    a = min(max(np.int64(np.floor(u0 - off[0] + 0.5)), 0), n0 - 1)
                    b = min(max(np.int64(np.floor(u1 - off[1] + 0.5)), 0), n1 - 1)
                    c = min(max(np.int64(np.floor(u2 - off[2] + 0.5)), 0), n2 - 1)
                    inside[i, j, k] = dens[a, b, c] > iso
                else:
                    inside[i, j, k] = _trilinear_clamped(dens, u0 - off[0], u1 - off[1], u2 - off[2]) > iso
    return inside, valid


@njit(parallel=True)
def _near_mask(inside, valid):
    """Valid voxels with a valid 6-neighbour of the other sign."""
    nx, ny, nz = inside.shape
    near = np.zeros((nx, ny, nz), dtype=np.bool_)
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                if not valid[i, j, k]:
                    continue
                s = inside[i, j, k]
                hit = False
                if i > 0 and valid[i - 1, j, k] and inside[i - 1, j, k] != s:
                    hit = True
                elif i < nx - 1 and valid[i + 1, j, k] and inside[i + 1, j, k] != s:
                    hit = True
                elif j > 0 and valid[i, j - 1, k] and inside[i, j - 1, k] != s:
                    hit = True
                elif j < ny - 1 and valid[i, j + 1, k] and inside[i, j + 1, k] != s:
                    hit = True
                elif k > 0 and valid[i, j, k - 1] and inside[i, j, k - 1] != s:
                    hit = True
                elif k < nz - 1 and valid[i, j, k + 1] and inside[i, j, k + 1] != s:
                    hit = True
                near[i, j, k] = hit
    return near


@njit(parallel=True)
def _project_near(coef, off, Ainv, Sigma, use_corr, Lout, tout, out_lo, ny, nz, idx, iso, maxit, tol, maxstep,
                  cp, dist, corr, st, ins):
    """Closest points of the near voxels, projected from their own centres (ring 1)."""
    for q in prange(idx.size):
        v = idx[q]
        i = v // (ny * nz)
        j = (v // nz) % ny
        k = v % nz
        x0, x1, x2 = _out_world(Lout, tout, out_lo, i, j, k)
        p0, p1, p2, step, fs = project_point(coef, Ainv, off, iso, x0, x1, x2, x0, x1, x2, maxit, tol, maxstep)
        if step < 10.0 * tol:
            ins[v] = fs > iso
            cp[v, 0] = p0
            cp[v, 1] = p1
            cp[v, 2] = p2
            dist[v] = np.sqrt((x0 - p0) ** 2 + (x1 - p1) ** 2 + (x2 - p2) ** 2)
            if use_corr:
                corr[v] = _curvature_shift(coef, Ainv, off, Sigma, p0, p1, p2)
            st[v] = 1


@njit(parallel=True)
def _average_shift(idx, near, st, corr, nx, ny, nz, radius):
    """Mean of the ring-1 shifts within ``radius`` voxels (Chebyshev) of each ring-1 voxel.

    The shift comes from second derivatives, which alias far more than values; it
    varies on the scale of the curvature radius, so a local mean removes the noise.
    """
    out = np.zeros_like(corr)
    for q in prange(idx.size):
        v = idx[q]
        if st[v] != 1:
            continue
        i = v // (ny * nz)
        j = (v // nz) % ny
        k = v % nz
        acc = 0.0
        cnt = 0
        for ii in range(max(i - radius, 0), min(i + radius + 1, nx)):
            for jj in range(max(j - radius, 0), min(j + radius + 1, ny)):
                for kk in range(max(k - radius, 0), min(k + radius + 1, nz)):
                    u = (ii * ny + jj) * nz + kk
                    if near[ii, jj, kk] and st[u] == 1:
                        acc += corr[u]
                        cnt += 1
        out[v] = acc / cnt
    return out


@njit(parallel=True)
def _box_sum_lines(a, r, axis):
    """In-place sum over a window of ``2 r + 1`` voxels along ``axis`` of a 3-D array (zero outside).

    Each sum is taken afresh in a fixed order (not as a running sum), so a voxel's
    result depends only on the values in its window, never on where the array
    starts: slabs and split boxes of one conversion agree bit for bit.
    """
    nx, ny, nz = a.shape
    if axis == 2:
        for i in prange(nx):
            buf = np.empty(nz, dtype=a.dtype)
            for j in range(ny):
                for k in range(nz):
                    buf[k] = a[i, j, k]
                for k in range(nz):
                    acc = 0.0
                    for t in range(max(k - r, 0), min(k + r + 1, nz)):
                        acc += buf[t]
                    a[i, j, k] = acc
    else:
        n = nx if axis == 0 else ny
        outer = ny if axis == 0 else nx
        for o in prange(outer):
            acc = np.zeros(nz, dtype=np.float64)
            buf = np.empty((n, nz), dtype=a.dtype)
            for t in range(n):
                for k in range(nz):
                    buf[t, k] = a[t, o, k] if axis == 0 else a[o, t, k]
            for t in range(n):
                for k in range(nz):
                    acc[k] = 0.0
                for q in range(max(t - r, 0), min(t + r + 1, n)):
                    for k in range(nz):
                        acc[k] += buf[q, k]
                for k in range(nz):
                    if axis == 0:
                        a[t, o, k] = acc[k]
                    else:
                        a[o, t, k] = acc[k]


@njit(parallel=True)
def _ring1_means(st, s, c):
    """``s / c`` at ring-1 voxels, 0 elsewhere, in place in ``s``."""
    for v in prange(st.size):
        if st[v] == 1:
            s[v] = s[v] / c[v]
        else:
            s[v] = 0.0


@njit(parallel=True)
def _ring1_counts(st, c):
    for v in prange(st.size):
        c[v] = 1 if st[v] == 1 else 0


def _average_shift_box(idx, st, corr, nx, ny, nz, radius):
    """:func:`_average_shift` by separable box sums, in place in ``corr`` (three
    passes instead of a ``(2 radius + 1)^3`` gather per voxel; the same mean up to
    rounding). ``corr`` must be 0 off ring 1, as :func:`_project_near` leaves it;
    the counts take one byte a voxel (two beyond radius 2)."""
    c = np.empty(nx * ny * nz, dtype=np.uint8 if radius <= 2 else np.uint16)
    _ring1_counts(st, c)
    s3 = corr.reshape((nx, ny, nz))
    c3 = c.reshape((nx, ny, nz))
    for axis in range(3):
        _box_sum_lines(s3, radius, axis)
        _box_sum_lines(c3, radius, axis)
    _ring1_means(st, corr, c)
    return corr


@njit(parallel=True)
def _mark_ring(front, st, dist, valid, ring, background, cand, ny, nz):
    """Flag the unassigned valid 26-neighbours of ring ``ring - 1`` voxels inside the band."""
    nx = valid.shape[0]
    for q in prange(front.size):
        v = front[q]
        if st[v] != ring - 1 or not dist[v] < background:
            continue
        i = v // (ny * nz)
        j = (v // nz) % ny
        k = v % nz
        for ii in range(max(i - 1, 0), min(i + 2, nx)):
            for jj in range(max(j - 1, 0), min(j + 2, ny)):
                for kk in range(max(k - 1, 0), min(k + 2, nz)):
                    u = (ii * ny + jj) * nz + kk
                    if st[u] == 0 and valid[ii, jj, kk]:
                        cand[u] = True  # idempotent write, no race on the value


@njit(parallel=True)
def _project_ring(coef, off, Ainv, Lout, tout, out_lo, nx, ny, nz, cidx, ring, iso, maxit, tol, maxstep,
                  background, cp, dist, corr, st):
    """Ring ``ring``: start from the best earlier neighbour's closest point and refine."""
    for q in prange(cidx.size):
        v = cidx[q]
        i = v // (ny * nz)
        j = (v // nz) % ny
        k = v % nz
        x0, x1, x2 = _out_world(Lout, tout, out_lo, i, j, k)
        best = np.inf
        bu = -1
        for ii in range(max(i - 1, 0), min(i + 2, nx)):
            for jj in range(max(j - 1, 0), min(j + 2, ny)):
                for kk in range(max(k - 1, 0), min(k + 2, nz)):
                    u = (ii * ny + jj) * nz + kk
                    s = st[u]
                    if s > 0 and s < ring:
                        d = (x0 - cp[u, 0]) ** 2 + (x1 - cp[u, 1]) ** 2 + (x2 - cp[u, 2]) ** 2
                        if d < best:
                            best = d
                            bu = u
        c0 = np.float64(cp[bu, 0])
        c1 = np.float64(cp[bu, 1])
        c2 = np.float64(cp[bu, 2])
        best = np.sqrt(best)
        corr[v] = corr[bu]
        st[v] = ring
        if best > background + maxstep:
            # Beyond the band even after refinement (which moves a neighbour's foot
            # by a fraction of a voxel): inactive, no need to be exact.
            cp[v, 0] = c0
            cp[v, 1] = c1
            cp[v, 2] = c2
            dist[v] = best
            continue
        # Newton converges quadratically: a last step under 100 tol leaves an error
        # of order step^2, far below tol, so it stops there rather than paying one
        # more spline evaluation to confirm it.
        p0, p1, p2, step = project_point_newton(coef, Ainv, off, iso, x0, x1, x2, c0, c1, c2, maxit,
                                                100.0 * tol, maxstep)
        dd = np.sqrt((x0 - p0) ** 2 + (x1 - p1) ** 2 + (x2 - p2) ** 2)
        if step < 100.0 * tol and dd <= best + tol:
            cp[v, 0] = p0
            cp[v, 1] = p1
            cp[v, 2] = p2
            dist[v] = dd
        else:
            cp[v, 0] = c0
            cp[v, 1] = c1
            cp[v, 2] = c2
            dist[v] = best


@njit(parallel=True)
def _final_values(st, dist, corr, ins, background, values, active):
    """Signed, shifted values and active flags into ``values`` and ``active`` (which
    may be ``dist`` itself: each voxel reads only its own entry)."""
    n = st.size
    for v in prange(n):
        active[v] = False
        sgn = -1.0 if ins[v] else 1.0
        if st[v] > 0:
            phi = sgn * dist[v] + corr[v]
            if abs(phi) < background:
                values[v] = phi
                active[v] = True
                continue
        values[v] = sgn * background


def reinit_slab(coef, dens, off, Ainv, Sigma, Lout, tout, out_lo, out_shape, valid_lo, valid_hi,
                iso, background, layers, maxit, tol, maxstep, shift_radius=2, ring_maxit=4):
    """Signed distance to the iso-surface for one dense slab of output voxels.

    Parameters
    ----------
    coef : (X, Y, Z) float32
        Tricubic B-spline coefficients of the (smoothed) density over an input
        region that covers the slab plus its margin.
    dens : (X, Y, Z) float32
        The (smoothed) density on the same region (for the sign far from the
        surface, by trilinear interpolation).
    off : (3,) float64
        Input index of ``coef[0, 0, 0]``.
    Ainv : (3, 3) float64
        World-to-input-index linear map.
    Sigma : (3, 3) float64
        World covariance of the Gaussian pre-filter (zeros: no shift correction).
    Lout : (3, 3) float64
        Output index-to-world linear map.
    tout : (3,) float64
        World position (relative to input voxel 0) of output ``ijk = 0``.
    out_lo : (3,) int64
        Output index of the slab's first voxel.
    out_shape : (3,) int64
    valid_lo, valid_hi : (3,) float64
        Input index box that holds data; output voxels outside it are never active.
    iso : float
    background : float
        World units; distances at or beyond it are inactive.
    layers : int
        Propagation rings beyond the voxels next to the surface.
    maxit, ring_maxit : int
        Newton iterations for the voxels next to the surface and for the rings
        (which start on the surface, near their answer).
    tol, maxstep : float
        World lengths for :func:`project_point`.
    shift_radius : int
        Voxels over which the pre-filter shift is averaged.

    Returns
    -------
    values : (X, Y, Z) float32
        Signed distance (negative where the density exceeds ``iso``), or
        ``+-background`` where inactive.
    active : (X, Y, Z) bool
    """
    inside, valid = slab_signs(dens, off, Ainv, Lout, tout, out_lo, out_shape, valid_lo, valid_hi, iso)
    return reinit_from_signs(coef, inside, valid, off, Ainv, Sigma, Lout, tout, out_lo, iso, background, layers,
                             maxit, tol, maxstep, shift_radius, ring_maxit)


def slab_signs(dens, off, Ainv, Lout, tout, out_lo, out_shape, valid_lo, valid_hi, iso):
    """The first phase of :func:`reinit_slab`: inside and data-box flags of the slab.

    Split out so the caller can free the density before the projections (it is
    needed for nothing else).

    Returns
    -------
    inside, valid : (X, Y, Z) bool
    """
    nx, ny, nz = (int(x) for x in out_shape)
    out_lo = np.ascontiguousarray(out_lo, dtype=np.int64)
    m = Ainv @ Lout
    on_nodes = bool(np.allclose(m, np.round(m), atol=1e-9) and np.allclose(tout, 0.0))
    return _sign_and_valid(dens, off, Ainv, Lout, tout, out_lo, nx, ny, nz, valid_lo, valid_hi, iso, on_nodes)


def reinit_from_signs(coef, inside, valid, off, Ainv, Sigma, Lout, tout, out_lo, iso, background, layers, maxit,
                      tol, maxstep, shift_radius=2, ring_maxit=4):
    """The rest of :func:`reinit_slab`, from :func:`slab_signs`' flags (``inside`` is
    updated in place by the projections)."""
    nx, ny, nz = inside.shape
    out_lo = np.ascontiguousarray(out_lo, dtype=np.int64)
    idx = np.flatnonzero(_near_mask(inside, valid))
    n = nx * ny * nz
    if layers + 1 > 127:
        raise ValueError("reinit_slab: at most 126 propagation layers")
    # Per-voxel state, 22 bytes a voxel: closest point, distance, shift, ring.
    cp = np.zeros((n, 3), dtype=np.float32)
    dist = np.full(n, np.inf, dtype=np.float32)
    corr = np.zeros(n, dtype=np.float32)
    st = np.zeros(n, dtype=np.int8)
    ins = inside.reshape(-1)
    use_corr = bool(np.any(Sigma != 0.0))
    _project_near(coef, off, Ainv, Sigma, use_corr, Lout, tout, out_lo, ny, nz, idx, iso, maxit, tol, maxstep,
                  cp, dist, corr, st, ins)
    if use_corr and shift_radius > 0:
        corr = _average_shift_box(idx, st, corr, nx, ny, nz, int(shift_radius))
    cand = np.zeros(n, dtype=np.bool_)
    front = idx
    for ring in range(2, layers + 2):
        _mark_ring(front, st, dist, valid, ring, background, cand, ny, nz)
        cidx = np.flatnonzero(cand)
        if cidx.size == 0:
            break
        cand[cidx] = False
        _project_ring(coef, off, Ainv, Lout, tout, out_lo, nx, ny, nz, cidx, ring, iso, ring_maxit, tol, maxstep,
                      background, cp, dist, corr, st)
        front = cidx
    del cp, valid
    # The values overwrite the distances and the flags the candidate marks: no new
    # whole-slab arrays at the working set's peak.
    _final_values(st, dist, corr, ins, background, dist, cand)
    return dist.reshape((nx, ny, nz)), cand.reshape((nx, ny, nz))


@njit(parallel=True)
def _correlate_axis(a, w, axis, out):
    """``out = a`` correlated with the odd kernel ``w`` along ``axis``, edges clamped
    (scipy.ndimage's ``mode="nearest"``). Inner loops run over the contiguous axis."""
    nx, ny, nz = a.shape
    r = (w.shape[0] - 1) // 2
    if axis == 0:
        for j in prange(ny):
            for i in range(nx):
                for k in range(nz):
                    out[i, j, k] = 0.0
                for t in range(-r, r + 1):
                    ii = min(max(i + t, 0), nx - 1)
                    wt = w[t + r]
                    for k in range(nz):
                        out[i, j, k] += wt * a[ii, j, k]
    elif axis == 1:
        for i in prange(nx):
            for j in range(ny):
                for k in range(nz):
                    out[i, j, k] = 0.0
                for t in range(-r, r + 1):
                    jj = min(max(j + t, 0), ny - 1)
                    wt = w[t + r]
                    for k in range(nz):
                        out[i, j, k] += wt * a[i, jj, k]
    else:
        for i in prange(nx):
            buf = np.empty(nz + 2 * r, dtype=np.float64)
            for j in range(ny):
                for k in range(nz + 2 * r):
                    buf[k] = a[i, j, min(max(k - r, 0), nz - 1)]
                for k in range(nz):
                    acc = 0.0
                    for t in range(2 * r + 1):
                        acc += w[t] * buf[k + t]
                    out[i, j, k] = acc


def gaussian_filter3(a, sigma, truncate=4.0, overwrite_input=False):
    """Separable Gaussian of ``sigma`` voxels per axis, edges clamped, float32 out.

    The kernel is scipy.ndimage's: radius ``int(truncate * sigma + 0.5)``, weights
    ``exp(-x^2 / (2 sigma^2))`` normalised; an axis with sigma 0 is copied.

    Parameters
    ----------
    a : (X, Y, Z) float32, C-contiguous
    sigma : (3,) float
    truncate : float
    overwrite_input : bool
        Let the passes reuse ``a``'s memory (two volume-sized arrays live instead
        of three); its contents are then undefined.

    Returns
    -------
    (X, Y, Z) float32
    """
    cur = np.ascontiguousarray(a, dtype=np.float32)
    owned = bool(overwrite_input) or (cur is not a and not np.shares_memory(cur, a))
    spare = None
    for axis in range(3):
        s = float(sigma[axis])
        if s <= 0.0:
            continue
        r = int(truncate * s + 0.5)
        x = np.arange(-r, r + 1, dtype=np.float64)
        w = np.exp(-0.5 * (x / s) ** 2)
        w /= w.sum()
        if spare is None:
            spare = np.empty_like(cur)
        _correlate_axis(cur, w, axis, spare)
        cur, spare = spare, cur
        if not owned:
            spare, owned = None, True  # never write into the caller's array
    return cur if owned else cur.copy()


_POLE = np.sqrt(3.0) - 2.0


@njit(parallel=True)
def _spline_axis(c, axis, horizon):
    """In-place cubic B-spline prefilter along ``axis`` (mirror boundaries).

    Causal and anti-causal first-order recursions with pole ``z = sqrt(3) - 2``
    and gain 6 (Unser, Aldroubi & Eden, IEEE Trans. Signal Process. 41(2), 1993;
    Unser 1999, Box 2); the causal start sums ``horizon`` terms of the mirrored
    signal.
    """
    z = np.sqrt(3.0) - 2.0
    nx, ny, nz = c.shape
    if axis == 2:
        for i in prange(nx):
            for j in range(ny):
                n = nz
                if n == 1:
                    continue
                acc = 0.0
                zk = 1.0
                for k in range(min(horizon, n)):
                    acc += zk * c[i, j, k]
                    zk *= z
                c[i, j, 0] = 6.0 * acc
                for k in range(1, n):
                    c[i, j, k] = 6.0 * c[i, j, k] + z * c[i, j, k - 1]
                c[i, j, n - 1] = (z / (z * z - 1.0)) * (c[i, j, n - 1] + z * c[i, j, n - 2])
                for k in range(n - 2, -1, -1):
                    c[i, j, k] = z * (c[i, j, k + 1] - c[i, j, k])
    else:
        outer = ny if axis == 0 else nx
        n = nx if axis == 0 else ny
        if n > 1:
            for o in prange(outer):
                zk = 1.0
                row = np.zeros(nz, dtype=np.float64)
                for t in range(min(horizon, n)):
                    for k in range(nz):
                        row[k] += zk * (c[t, o, k] if axis == 0 else c[o, t, k])
                    zk *= z
                for k in range(nz):
                    if axis == 0:
                        c[0, o, k] = 6.0 * row[k]
                    else:
                        c[o, 0, k] = 6.0 * row[k]
                for t in range(1, n):
                    for k in range(nz):
                        if axis == 0:
                            c[t, o, k] = 6.0 * c[t, o, k] + z * c[t - 1, o, k]
                        else:
                            c[o, t, k] = 6.0 * c[o, t, k] + z * c[o, t - 1, k]
                g = z / (z * z - 1.0)
                for k in range(nz):
                    if axis == 0:
                        c[n - 1, o, k] = g * (c[n - 1, o, k] + z * c[n - 2, o, k])
                    else:
                        c[o, n - 1, k] = g * (c[o, n - 1, k] + z * c[o, n - 2, k])
                for t in range(n - 2, -1, -1):
                    for k in range(nz):
                        if axis == 0:
                            c[t, o, k] = z * (c[t + 1, o, k] - c[t, o, k])
                        else:
                            c[o, t, k] = z * (c[o, t + 1, k] - c[o, t, k])


def bspline_prefilter3(a, horizon=16):
    """Cubic B-spline interpolation coefficients of a 3-D array (float32 copy).

    Parameters
    ----------
    a : (X, Y, Z) float array
    horizon : int
        Terms of the causal start sum (|z|^16 = 7e-10).

    Returns
    -------
    (X, Y, Z) float32, such that the tricubic B-spline through them interpolates ``a``.
    """
    c = np.array(a, dtype=np.float32, order="C", copy=True)
    for axis in range(3):
        _spline_axis(c, axis, int(horizon))
    return c


#: Half-length of the truncated cubic B-spline prefilter (:func:`bspline_prefilter3_fir`):
#: the weights beyond it sum to ``2 sqrt(3) |z|^13 / (1 - |z|) = 1.8e-7`` of the data.
FIR_TAPS = 12


@njit
def _mirror(j, n):
    """Whole-sample mirror of index ``j`` into ``[0, n)`` (``-1 -> 1``, ``n -> n - 2``)."""
    if n == 1:
        return 0
    p = 2 * (n - 1)
    j = j % p
    return p - j if j > n - 1 else j


@njit(parallel=True)
def _fir_axis(a, w, axis, out):
    """``out = a`` correlated with the symmetric odd kernel ``w`` along ``axis``, mirror
    boundaries at the array's ends; each output sums its taps in a fixed order
    (centre, then pairs outward) in float64."""
    nx, ny, nz = a.shape
    r = (w.shape[0] - 1) // 2
    if axis == 2:
        for i in prange(nx):
            buf = np.empty(nz + 2 * r, dtype=np.float64)
            for j in range(ny):
                for k in range(nz + 2 * r):
                    buf[k] = a[i, j, _mirror(k - r, nz)]
                for k in range(nz):
                    acc = w[r] * buf[k + r]
                    for q in range(1, r + 1):
                        acc += w[r + q] * (buf[k + r - q] + buf[k + r + q])
                    out[i, j, k] = acc
    elif axis == 1:
        for i in prange(nx):
            acc = np.empty(nz, dtype=np.float64)
            for t in range(ny):
                w0 = w[r]
                for k in range(nz):
                    acc[k] = w0 * a[i, t, k]
                for q in range(1, r + 1):
                    lo = _mirror(t - q, ny)
                    hi = _mirror(t + q, ny)
                    wt = w[r + q]
                    for k in range(nz):
                        acc[k] += wt * (np.float64(a[i, lo, k]) + np.float64(a[i, hi, k]))
                for k in range(nz):
                    out[i, t, k] = acc[k]
    else:
        for o in prange(ny):
            acc = np.empty(nz, dtype=np.float64)
            for t in range(nx):
                w0 = w[r]
                for k in range(nz):
                    acc[k] = w0 * a[t, o, k]
                for q in range(1, r + 1):
                    lo = _mirror(t - q, nx)
                    hi = _mirror(t + q, nx)
                    wt = w[r + q]
                    for k in range(nz):
                        acc[k] += wt * (np.float64(a[lo, o, k]) + np.float64(a[hi, o, k]))
                for k in range(nz):
                    out[t, o, k] = acc[k]


def bspline_prefilter3_fir(a, taps=FIR_TAPS):
    """Cubic B-spline interpolation coefficients by the truncated direct filter.

    The inverse of the cubic B-spline's sampled kernel ``(1, 4, 1) / 6`` has the
    impulse response ``sqrt(3) z^|k|``, ``z = sqrt(3) - 2`` (Unser, Aldroubi &
    Eden, IEEE Trans. Signal Process. 41(2), 1993); it is applied here as a
    finite filter of ``2 taps + 1`` weights per axis with mirror boundaries at
    the array's ends. Unlike the recursive filter (:func:`bspline_prefilter3`),
    a coefficient depends only on the data within ``taps`` samples per axis, so
    any two regions holding that neighbourhood give it bit for bit: slabs and
    split boxes of one conversion agree exactly.

    Parameters
    ----------
    a : (X, Y, Z) float array
    taps : int
        Half-length (default :data:`FIR_TAPS`).

    Returns
    -------
    (X, Y, Z) float32
    """
    k = np.arange(-int(taps), int(taps) + 1)
    w = np.sqrt(3.0) * _POLE ** np.abs(k).astype(np.float64)
    cur = np.ascontiguousarray(a, dtype=np.float32)
    spare = np.empty_like(cur)
    for axis in range(3):
        if cur.shape[axis] == 1:
            continue
        _fir_axis(cur, w, axis, spare)
        if cur is a or np.shares_memory(cur, a):
            cur, spare = spare, np.empty_like(spare)
        else:
            cur, spare = spare, cur
    return cur if not np.shares_memory(cur, a) else cur.copy()


@njit
def otsu_threshold_hist(counts, centers):
    """Otsu's threshold from a histogram (N. Otsu, "A threshold selection method from
    gray-level histograms", IEEE Trans. SMC 9(1), 1979): the bin boundary that
    maximises the between-class variance.

    Parameters
    ----------
    counts : (B,) float64
    centers : (B,) float64 bin centres

    Returns
    -------
    float : the centre of the last bin of the lower class (as scikit-image).
    """
    total = counts.sum()
    sum_all = (counts * centers).sum()
    w0 = 0.0
    s0 = 0.0
    best = -1.0
    arg = 0
    for b in range(counts.shape[0] - 1):
        w0 += counts[b]
        s0 += counts[b] * centers[b]
        w1 = total - w0
        if w0 <= 0.0 or w1 <= 0.0:
            continue
        m0 = s0 / w0
        m1 = (sum_all - s0) / w1
        var = w0 * w1 * (m0 - m1) ** 2
        if var > best:
            best = var
            arg = b
    return centers[arg]


@njit(parallel=True)
def block_sign_flags(data, iso):
    """Which 8^3 blocks of ``data`` hold a value above ``iso`` and which one at or below it.

    Parameters
    ----------
    data : (X, Y, Z) numeric array, any layout
    iso : float

    Returns
    -------
    above, below : (ceil(X/8), ceil(Y/8), ceil(Z/8)) bool
        A block holds at least one value ``> iso`` / ``<= iso``.
    """
    nx, ny, nz = data.shape
    bx = (nx + 7) // 8
    by = (ny + 7) // 8
    bz = (nz + 7) // 8
    above = np.zeros((bx, by, bz), dtype=np.bool_)
    below = np.zeros((bx, by, bz), dtype=np.bool_)
    for q in prange(bx * bz):
        # One (i-block, k-block) column per task, i innermost: the readers' arrays
        # are Fortran-ordered, so this walks memory in order.
        ib = q // bz
        kb = q % bz
        for jb in range(by):
            a = False
            b = False
            for k in range(kb * 8, min(kb * 8 + 8, nz)):
                for j in range(jb * 8, min(jb * 8 + 8, ny)):
                    for i in range(ib * 8, min(ib * 8 + 8, nx)):
                        if data[i, j, k] > iso:
                            a = True
                        else:
                            b = True
                if a and b:
                    break
            above[ib, jb, kb] = a
            below[ib, jb, kb] = b
    return above, below
