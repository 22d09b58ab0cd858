"""Kernel for the chordal deviation of cone and torus triangles (:mod:`distmap.converters._cad_mesh`).

Pure numba over contiguous arrays; ``_cad_mesh._lattice_deviation`` builds the
inputs from the faces and owns the API.
"""

from __future__ import annotations

import numpy as np

from distmap._jit import njit, prange


@njit(parallel=True)
def lattice_deviation(z, off, is_cone, p, q, weights):
    """Largest closed-form distance to a cone or torus over barycentric samples of each triangle.

    The height along the axis and the offset from it are linear in the
    barycentric weights, so they are blended from the corners per sample. In
    the ``(rho, z)`` half-plane a cone is two generator lines (through
    ``(q, 0)`` along ``(sin p, cos p)`` and its mirror image) and a torus two
    generator circles (radius ``q`` about ``(+-p, 0)``): the distance is the
    nearer of the two, as in ``_cad_mesh.analytic_surface_distance``.

    Parameters
    ----------
    z : (T, 3) float64
        Heights of the corners along the axis, from the axis origin.
    off : (T, 3, 3) float64
        Offsets of the corners from the axis: triangle, corner, coordinate.
    is_cone : (T,) bool
    p, q : (T,) float64
        Cone: semi-angle (radians) and reference radius. Torus: major and minor radius.
    weights : (L, 3) float64
        Barycentric sample weights.

    Returns
    -------
    (T,) float64
        Each triangle's largest sample distance, model units.
    """
    n = z.shape[0]
    out = np.zeros(n)
    for i in prange(n):
        cone = is_cone[i]
        ca = np.cos(p[i])
        sa = np.sin(p[i])
        best = 0.0
        for s in range(weights.shape[0]):
            w0 = weights[s, 0]
            w1 = weights[s, 1]
            w2 = weights[s, 2]
            zz = z[i, 0] * w0 + z[i, 1] * w1 + z[i, 2] * w2
            rx = off[i, 0, 0] * w0 + off[i, 1, 0] * w1 + off[i, 2, 0] * w2
            ry = off[i, 0, 1] * w0 + off[i, 1, 1] * w1 + off[i, 2, 1] * w2
            rz = off[i, 0, 2] * w0 + off[i, 1, 2] * w1 + off[i, 2, 2] * w2
            rho = np.sqrt(rx * rx + ry * ry + rz * rz)
            if cone:
                d = min(abs((rho - q[i]) * ca - zz * sa), abs((rho + q[i]) * ca + zz * sa))
            else:
                d = min(abs(np.sqrt((rho - p[i]) ** 2 + zz * zz) - q[i]),
                        abs(np.sqrt((rho + p[i]) ** 2 + zz * zz) - q[i]))
            if d > best:
                best = d
        out[i] = best
    return out
