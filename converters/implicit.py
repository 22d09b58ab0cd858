"""Implicit shapes and scene files to narrow-band level sets: the patent's first source.

The shapes are :mod:`distmap.converters.implicit_shapes` (exact signed distances,
rigid motions, CSG), the TOML scene format is :mod:`distmap.converters.implicit_scene`;
both are re-exported here, so ``from distmap.converters.implicit import Sphere`` works.

Conversion
----------
:func:`implicit_to_sdf` visits nodes top-down from OpenVDB's root nodes (4096^3
voxels) by octree bisection, cull by the bound (:mod:`distmap.converters._band`),
and evaluates only the 8^3 leaves that straddle the band, in parallel (compiled
C++ with OpenMP, :mod:`distmap.converters._kernels.implicit`):
the cost grows with the surface area, not the volume. Band voxels
(``|d| < background``) are active and hold the exact distance (float32); inactive
voxels in leaves hold ``+-background`` by sign; constant inside regions become
inactive tiles of ``-background`` at levels 1, 2 and 3.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from distmap.converters import _band
from distmap.converters._kernels import implicit as _k
# The shapes and the scene reader are re-exported: this module is their public home.
from distmap.converters.implicit_scene import Scene, load_scene, read_scene
from distmap.converters.implicit_shapes import _EPS_REL, _TOL_REL, Box, Capsule, Cylinder, Difference, HalfSpace
from distmap.converters.implicit_shapes import Interior, Intersection, RoundedBox, Shape, Sphere, Torus, Transformed
from distmap.converters.implicit_shapes import Union, _positive, rotation_matrix
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, Grid, GridClass, GridSet
from distmap.formats.transform import Transform, check_voxel_size

__all__ = [
    "Interior", "Shape", "Sphere", "Box", "RoundedBox", "Cylinder", "Capsule", "Torus", "HalfSpace", "Transformed",
    "Union", "Intersection", "Difference", "rotation_matrix", "implicit_to_sdf", "Scene", "read_scene", "load_scene",
    "bounds", "convert_file",
]

logger = logging.getLogger(__name__)


def implicit_to_sdf(
    shape: Shape,
    *,
    voxel_size: float,
    half_width: float = 3.0,
    interior: Interior | str = Interior.BAND,
    name: str = "surface",
    limit_bytes: int = _band.DEFAULT_LIMIT_BYTES,
    ijk_box=None,
) -> Grid:
    """Convert a shape into a narrow-band level set with exact distances.

    Parameters
    ----------
    shape : Shape
        A bounded shape (a half-space must be intersected with something bounded).
    voxel_size : float
        Voxel edge, world units; voxel centres sit at ``voxel_size * ijk``.
    half_width : float
        Band half-width in voxels (OpenVDB's default 3); background is
        ``half_width * voxel_size``.
    interior : Interior or str
        ``"band"`` (inside tiles of ``-background``) or ``"fill"`` (every inside voxel
        active with its exact distance; memory grows with the volume).
    name : str
        Grid name.
    limit_bytes : int
        Refuse conversions whose leaves would need more memory than this.
    ijk_box : ((3,) int, (3,) int), optional
        Convert only the inclusive index box ``(lo, hi)``, on 8^3 leaf boundaries
        (``lo`` a multiple of 8, ``hi + 1`` too): the leaves and inside tiles of the
        whole conversion that lie in the box, bit for bit, so boxes that partition
        space convert in separate processes and stitch into the whole (the batch
        engine does this for assets too large for one worker). Every voxel's value
        and sign come from the shape at that voxel alone, so tiles always agree.

    Returns
    -------
    Grid
        A level set: float32 leaves, active exactly where ``|d| < background`` (and,
        for ``"fill"``, everywhere inside), exact distances at active voxels (see
        :mod:`distmap.converters.implicit_shapes` for CSG), ``+-background`` at inactive voxels by sign,
        inactive inside tiles at levels 1, 2 and 3.

    Raises
    ------
    InvalidInputError
        Bad arguments, or an unbounded shape.
    ResourceLimitError
        If the band would exceed ``limit_bytes``; raised before the leaves are
        allocated.
    """
    if not isinstance(shape, Shape):
        raise InvalidInputError(f"shape must be a Shape, got {type(shape).__name__}")
    h = check_voxel_size(voxel_size)
    hw = _positive(half_width, "half_width")
    try:
        interior = Interior(interior)
    except ValueError as exc:
        valid = ", ".join(repr(m.value) for m in Interior)
        raise InvalidInputError(f"interior must be one of {valid}, got {interior!r}") from exc
    try:
        limit_bytes = int(limit_bytes)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"limit_bytes must be an integer, got {limit_bytes!r}") from exc
    box = shape.bounds()
    if box is None:
        raise InvalidInputError("shape is unbounded (a half-space, or a union with one); intersect it with a bounded shape")
    # The grid stores its background in the leaves' precision (float32); activity is
    # decided against that same value, so |d| < grid.background holds exactly.
    bg = float(np.float32(hw * h))
    transform = Transform.uniform(h)
    meta = {"distmap_source": "implicit", "distmap_interior": interior.value}
    empty = dict(transform=transform, background=bg, grid_class=GridClass.LEVEL_SET, name=name, metadata=meta)
    if np.any(box[0] > box[1]):
        return Grid(np.zeros((0, 3), np.int32), np.zeros((0, 8, 8, 8), np.float32), **empty)
    limit = (1 << 20) * LEAF_DIM - 4096
    # The index range in float first: a huge shape at a tiny voxel overflows int64
    # (and warns) if cast before it is checked. Overflow to inf is what is checked for.
    with np.errstate(over="ignore", invalid="ignore"):
        span = np.concatenate([(np.asarray(box[0], np.float64) - bg) / h, (np.asarray(box[1], np.float64) + bg) / h])
    if not np.all(np.isfinite(span)) or np.abs(span).max() >= limit:
        lo_s = ", ".join(f"{v:.3g}" for v in span[:3])
        hi_s = ", ".join(f"{v:.3g}" for v in span[3:])
        raise InvalidInputError(
            f"the shape spans index [{lo_s}]..[{hi_s}] at voxel size {h:g}, beyond the grid's "
            f"+-{limit} voxels; use a larger voxel size"
        )
    lo, hi = _band.index_box(box[0], box[1], voxel_size=h, pad=bg)
    comp = shape._compiled
    # The tolerances scale with the whole box, clipped or not, so a clipped leaf is
    # evaluated exactly as in the whole conversion.
    scale = max(comp.scale, float(np.abs(np.concatenate([lo, hi])).max()) * h)
    clip = None
    if ijk_box is not None:
        clip = _band.check_ijk_box(ijk_box)
        lo, hi = np.maximum(lo, clip[0]), np.minimum(hi, clip[1])
        if np.any(lo > hi):
            return Grid(np.zeros((0, 3), np.int32), np.zeros((0, 8, 8, 8), np.float32), **empty)
    t0 = time.perf_counter()
    plan = _band.plan_band(
        shape.bound, transform=transform, index_lo=lo, index_hi=hi, reach=bg,
        tile_inside=interior is Interior.BAND, limit_bytes=limit_bytes,
    )
    plan_tiles = (plan.tile_origins, plan.tile_levels)
    if clip is not None:  # root and upper nodes reach past the box: keep their part in it
        plan_tiles = _band.clip_tiles(*plan_tiles, *clip)
    t1 = time.perf_counter()
    n = len(plan.leaf_origins)
    values = np.empty((n, 8, 8, 8), np.float32)
    active = np.empty((n, 8, 8, 8), bool)
    status = np.empty(n, np.int8)
    _k.eval_leaves(
        plan.leaf_origins, h, 0.0, 0.0, 0.0, bg, bg, interior is Interior.FILL, shape.is_exact,
        _EPS_REL * scale, _TOL_REL * scale, scale, comp.arrays,
        values.reshape(n, 512), active.reshape(n, 512), status,
    )
    t2 = time.perf_counter()
    keep = (status == 1) | (status == 3)
    inside_leaves = plan.leaf_origins[status == 2]
    origins = plan.leaf_origins[keep]
    count = _band.compact_leaves(values, active, keep) if n else 0  # a clipped box may hold no leaf
    values = values[:count]
    active = active[:count]
    t_o, t_l = _band.merge_tiles(
        np.concatenate([plan_tiles[0], inside_leaves]),
        np.concatenate([plan_tiles[1], np.ones(len(inside_leaves), np.uint8)]),
    )
    logger.debug(
        "implicit_to_sdf: %d nodes tested in %.3fs, %d leaves evaluated in %.3fs, %d kept, %d tiles",
        plan.nodes_tested, t1 - t0, n, t2 - t1, count, len(t_o),
    )
    return Grid(
        origins, values, active, **empty,
        tile_origins=t_o, tile_levels=t_l, tile_values=np.full(len(t_o), -bg),
        tile_active=np.zeros(len(t_o), bool),
    )



def bounds(path) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box ``(lo, hi)`` of a scene file's shape (what ``resolution`` divides).

    Raises
    ------
    InvalidInputError
        If the shape is unbounded or empty.
    """
    box = read_scene(path).shape.bounds()
    if box is None or np.any(box[0] > box[1]):
        raise InvalidInputError(f"{path}: the scene's shape is unbounded or empty")
    return box[0], box[1]


def convert_file(path, *, voxel_size=None, half_width=None, interior=None, resolution=None,
                 ijk_box=None) -> GridSet:
    """Convert a TOML scene file into a grid set with one ``surface`` level set.

    Parameters
    ----------
    path : str or os.PathLike
    voxel_size : float, optional
        Voxel edge, world units. Precedence: this, else ``resolution``, else the
        scene's ``voxel_size``; one of them is required.
    half_width : float, optional
        Band half-width in voxels; overrides the scene's (default 3).
    interior : Interior or str, optional
        Overrides the scene's (default ``"band"``).
    resolution : int, optional
        Voxels across the largest extent of the shape's bounding box, when no
        ``voxel_size`` is given.
    ijk_box : ((3,) int, (3,) int), optional
        Convert only this leaf-aligned index box (see :func:`implicit_to_sdf`).

    Raises
    ------
    InvalidInputError, FormatError
        Bad arguments or a bad scene (the message names the file).
    ResourceLimitError
        If the band would not fit the memory limit.
    """
    scene = read_scene(path)
    vs = voxel_size
    if vs is None and resolution is not None:
        resolution = _band.check_resolution(resolution)
        box = scene.shape.bounds()
        if box is None or np.any(box[0] > box[1]):
            raise InvalidInputError(f"{path}: resolution needs a bounded, non-empty shape; give a voxel size")
        vs = float(np.max(box[1] - box[0])) / int(resolution)
    if vs is None:
        vs = scene.voxel_size
    if vs is None:
        raise InvalidInputError(f"{path}: no voxel size; pass one (--voxel-size) or set voxel_size in the scene")
    hw = half_width if half_width is not None else (scene.half_width or 3.0)
    inter = interior if interior is not None else (scene.interior or Interior.BAND)
    grid = implicit_to_sdf(scene.shape, voxel_size=vs, half_width=hw, interior=inter, ijk_box=ijk_box)
    meta = {"source": Path(path).name}
    if scene.description:
        meta["description"] = scene.description
    return GridSet([grid], metadata=meta)
