"""Sub-voxel re-initialisation: signed distances to the tricubic B-spline's iso-surface.

Each output voxel next to the iso-surface is projected onto the spline's iso-surface by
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
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _grid_native as _native

__all__ = ["project_point", "project_point_newton", "reinit_slab", "slab_signs", "reinit_from_signs"]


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
    return _native.project_point(coef, Ainv, off, iso, x0, x1, x2, s0, s1, s2, maxit, tol, maxstep)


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
    return _native.project_point_newton(coef, Ainv, off, iso, x0, x1, x2, s0, s1, s2, maxit, tol, maxstep)


def _average_shift_box(idx, st, corr, nx, ny, nz, radius):
    """Mean of the ring-1 shifts within ``radius`` voxels (Chebyshev) of each ring-1
    voxel, by separable box sums, in place in ``corr`` (0 elsewhere).

    The shift comes from second derivatives, which alias far more than values; it
    varies on the scale of the curvature radius, so a local mean removes the noise.
    Three passes instead of a ``(2 radius + 1)^3`` gather per voxel; ``corr`` must be
    0 off ring 1, as the near pass leaves it; the counts take one byte a voxel (two
    beyond radius 2). ``idx`` (the near voxels) is unused, kept for the signature.
    """
    c = np.empty(nx * ny * nz, dtype=np.uint8 if radius <= 2 else np.uint16)
    c[:] = st == 1
    s3 = corr.reshape((nx, ny, nz))
    c3 = c.reshape((nx, ny, nz))
    for axis in range(3):
        _native.box_sum_lines(s3, radius, axis)
        _native.box_sum_lines(c3, radius, axis)
    ring1 = st == 1
    np.divide(corr, c, out=corr, where=ring1)
    corr[~ring1] = 0.0
    return corr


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
    return _native.sign_and_valid(np.ascontiguousarray(dens), off, Ainv, Lout, tout, out_lo, nx, ny, nz, valid_lo, valid_hi, iso, on_nodes)


def reinit_from_signs(coef, inside, valid, off, Ainv, Sigma, Lout, tout, out_lo, iso, background, layers, maxit,
                      tol, maxstep, shift_radius=2, ring_maxit=4):
    """The rest of :func:`reinit_slab`, from :func:`slab_signs`' flags (``inside`` is
    updated in place by the projections)."""
    nx, ny, nz = inside.shape
    out_lo = np.ascontiguousarray(out_lo, dtype=np.int64)
    idx = np.flatnonzero(_native.near_mask(inside, valid))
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
    _native.project_near(coef, off, Ainv, Sigma, use_corr, Lout, tout, out_lo, ny, nz, idx, iso, maxit, tol, maxstep,
                  cp, dist, corr, st, ins)
    if use_corr and shift_radius > 0:
        corr = _average_shift_box(idx, st, corr, nx, ny, nz, int(shift_radius))
    cand = np.zeros(n, dtype=np.bool_)
    front = idx
    for ring in range(2, layers + 2):
        _native.mark_ring(front, st, dist, valid, ring, background, cand, ny, nz)
        cidx = np.flatnonzero(cand)
        if cidx.size == 0:
            break
        cand[cidx] = False
        _native.project_ring(coef, off, Ainv, Lout, tout, out_lo, nx, ny, nz, cidx, ring, iso, ring_maxit, tol, maxstep,
                      background, cp, dist, corr, st)
        front = cidx
    del cp, valid
    # The values overwrite the distances and the flags the candidate marks: no new
    # whole-slab arrays at the working set's peak.
    _native.final_values(st, dist, corr, ins, background, dist, cand)
    return dist.reshape((nx, ny, nz)), cand.reshape((nx, ny, nz))
