"""Kernels for implicit shapes: primitive distances, the CSG bound, exact re-distancing.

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

The kernels are compiled C++ (``_cpp_grid/implicit.cpp``, built at install time into
:mod:`distmap.converters._kernels._grid_native`), parallel over chunks of points or
leaves with OpenMP and the GIL released. This module keeps the constants the compiler
in :mod:`distmap.converters.implicit` uses and the kernels' Python signatures. Pure
functions: arrays and scalars in, arrays out; no I/O.
"""

from __future__ import annotations

from distmap.converters._kernels import _grid_native as _native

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


def bound_points(pts, sc, out):
    """CSG min/max bound at (M, 3) world points into ``out`` (M,) float64.

    Parameters
    ----------
    pts : (M, 3) float64, C-contiguous
        World points.
    sc : tuple of arrays
        The compiled scene (see the module docstring).
    out : (M,) float64, C-contiguous
        Output, world units, negative inside.
    """
    _native.bound_points(pts, *sc, out)


def exact_points(pts, reach, eps, tol, scale, sc, out_d, out_c, out_n):
    """Exact signed distance, closest boundary point and outward normal at (M, 3) points.

    Points with no boundary point closer than ``reach`` get ``+-reach`` and NaN points.

    Parameters
    ----------
    pts : (M, 3) float64
        World points.
    reach : float
        World units; may be ``inf``.
    eps, tol, scale : float
        Membership offset, convergence tolerance and the scene's length scale (world).
    sc : tuple of arrays
        The compiled scene.
    out_d : (M,) float64; out_c, out_n : (M, 3) float64
        Outputs: signed distance, closest point, outward unit normal.
    """
    _native.exact_points(pts, reach, eps, tol, scale, *sc, out_d, out_c, out_n)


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
    _native.eval_leaves(
        origins, h, ox, oy, oz, reach, background, bool(fill), bool(exact), eps, tol, scale, *sc, values, active, status
    )
