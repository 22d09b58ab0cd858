"""Compiled kernels of the renderer and the normal estimators.

Pure functions of contiguous arrays and scalars (rule 6 of the house style): a grid
is passed as its dense block table (:func:`distmap.render.normals.block_table`, or an
empty one), its sorted packed leaf keys, its (N, 512) leaf values and its three tile
tables, exactly what :mod:`distmap.formats._grid_kernels` looks values up in; a world
point goes to index space through a (3, 4) world-to-index affine. No Python objects,
no logging, no I/O. The Python wrappers in :mod:`distmap.render.normals` and
:mod:`distmap.render.raycast` check every input before calling in here.

The C++ is ``render/_cpp/render.cpp``: OpenMP over rays (surface images row by row,
dynamically scheduled), no allocation per pixel, the GIL released, every operation in
the order the numba kernels used so images are unchanged.

Estimator codes (see :class:`distmap.render.normals.Estimator` for the papers):
``0`` CD2, ``1`` CD4, ``2`` cubic B-spline derivative, ``3`` Sobel, ``4`` Gaussian
derivative. Every gradient is with respect to index coordinates; the wrappers map
it to world space by the chain rule.

Functions
---------
trilinear_points(uvw, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    Trilinear samples at (M, 3) float64 index points; (M,) float64.
gradient_points(uvw, est, sigma, bidx, blo, keys, vals, t1k, t1v, t2k, t2v, t3k, t3v, bg)
    Index-space gradients at (M, 3) float64 index points; (M, 3) float64.
shade_phong(normals, view, colors, light_dirs, light_cols, ka, kd, ks, shininess)
    Blinn-Phong colours of M samples; (M, 3) float64.
trace_surface(origins, dirs, inv, lo, hi, <grid>, iso, distance_step, step_scale, relax,
              min_step, fixed_step, max_steps, refine_iters, tol, prox, plo, cell)
    First crossing of ``value = iso`` along each ray by sphere tracing (Hart, "Sphere
    tracing", The Visual Computer 12 (1996); over-relaxed as Keinert, Schaefer,
    Korndoerfer, Ganse and Stamminger, "Enhanced sphere tracing", STAG 2014), empty
    cells crossed in one step from a chessboard proximity map (Cohen and Sheffer,
    "Proximity clouds", The Visual Computer 11 (1994)), the bracket refined by Illinois
    regula falsi. Returns ``t`` (M,) float64 world distance (NaN on a miss) and
    ``steps`` (M,) int32 samples taken.
render_surface(eye, fwd, right, up, perspective, tan_half, half_height, w, h, rows,
               <trace arguments>, est, sigma, sign, color, light_dirs, light_cols, ka, kd, ks, shininess,
               background)
    A whole surface image: camera ray, trace, normal and Blinn-Phong shading per pixel;
    (h, w, 4) float32 RGB and coverage, or with a (3,) ``background`` (h, w, 3) float32
    RGB composited over it in float64.
quantize(image, bits)
    The PNG writer's quantising (``render/_cpp/png.cpp``): float samples to 8- or 16-bit
    integers as ``np.rint(np.clip(np.nan_to_num(x), 0, 1) * (2**bits - 1))``.
composite_volume(origins, dirs, t_near, t_far, dinv, <density grid>, sinv, <distance grid>,
                 has_distance, lut_lo, lut_scale, color_lut, opacity_lut, preclassify, step,
                 step_voxels, max_opacity, est, sigma, light_dirs, light_cols, ka, kd, ks,
                 shininess, surface_width, interior_only, prox, plo, cell)
    Front-to-back emission-absorption compositing along each ray (the patent's
    ``VisProject``, its bugs fixed); (M, 4) float64 premultiplied RGB and opacity.
chessboard_distance(occupied)
    Chessboard distance (X, Y, Z) int32, in cells, from every cell of the (X, Y, Z) bool
    ``occupied`` to the nearest occupied one (two chamfer passes, exact for this metric;
    what ``scipy.ndimage.distance_transform_cdt(~occupied, metric="chessboard")`` gives,
    without importing ``scipy.ndimage`` into every render).
_classify(v, lut_lo, lut_scale, color_lut, opacity_lut)
    Colour and opacity ``(r, g, b, a)`` of one value through the lookup tables.
"""

from __future__ import annotations

from distmap.render._native import (
    EST_BSPLINE,
    EST_CD2,
    EST_CD4,
    EST_GAUSSIAN,
    EST_SOBEL,
    chessboard_distance,
    composite_volume,
    gradient_points,
    render_surface,
    shade_phong,
    trace_surface,
    trilinear_points,
)
from distmap.render._native import classify as _classify

__all__ = ["EST_BSPLINE", "EST_CD2", "EST_CD4", "EST_GAUSSIAN", "EST_SOBEL", "chessboard_distance", "composite_volume", "gradient_points",
           "render_surface", "shade_phong", "trace_surface", "trilinear_points"]
