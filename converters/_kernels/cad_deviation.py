"""Kernel for the chordal deviation of cone and torus triangles (:mod:`distmap.converters._cad_measure`).

A thin wrapper of ``_cpp_mesh/cad_deviation.cpp`` (module ``_mesh_native``);
``_cad_measure._lattice_deviation`` builds the inputs from the faces and owns the API.
"""

from __future__ import annotations

from distmap.converters._kernels import _mesh_native as _native


def lattice_deviation(z, off, is_cone, p, q, weights):
    """Largest closed-form distance to a cone or torus over barycentric samples of each triangle.

    The height along the axis and the offset from it are linear in the
    barycentric weights, so they are blended from the corners per sample. In
    the ``(rho, z)`` half-plane a cone is two generator lines (through
    ``(q, 0)`` along ``(sin p, cos p)`` and its mirror image) and a torus two
    generator circles (radius ``q`` about ``(+-p, 0)``): the distance is the
    nearer of the two, as in ``_cad_measure.analytic_surface_distance``.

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
    return _native.lattice_deviation(z, off, is_cone, p, q, weights)


def bspline_points(poles, weights, u_knots, v_knots, p, q, u, v):
    """Points of a B-spline surface at many parameters.

    The span search and basis functions of Piegl & Tiller, *The NURBS Book*, 2nd ed.,
    Springer 1997 (A2.1, A2.2), the point from them (A3.5) and, for a rational surface,
    from its homogeneous form (A4.3). Parameters beyond the knot range take the end
    span's polynomial (OCCT's extrapolation of a non-periodic surface); periodic
    parameters are wrapped by the caller.

    Parameters
    ----------
    poles : (NU, NV, 3) float64
    weights : (NU, NV) float64, or (0, 0) for a polynomial surface
    u_knots, v_knots : (NU + p + 1,), (NV + q + 1,) float64
        Full, non-decreasing knot sequences (each knot repeated by its multiplicity).
    p, q : int
        Degrees, 1 to 25.
    u, v : (M,) float64

    Returns
    -------
    (M, 3) float64
        ``S(u[i], v[i])``, in the poles' units.
    """
    return _native.bspline_points(poles, weights, u_knots, v_knots, int(p), int(q), u, v)
