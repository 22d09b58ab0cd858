"""Density scans and segmentations to sub-voxel-accurate narrow-band signed distance.

A CT or MRI volume (or a label map) becomes a ``surface`` level set of the chosen
iso-surface in world millimetres, with the original intensities kept beside it as a
``density`` fog grid for the renderer's lookup tables (the patent's voxel of density
plus distance, EP 0915434 Fig. 6B).

Sign convention: **negative inside, where the density is greater than the
iso-value** (bone in CT, tissue in MRI, the labelled region of a segmentation);
distances are Euclidean in world units (millimetres) even for anisotropic or tilted
voxels; the band half-width is in output voxels.

Route (patent paragraph 0020), one :class:`Method` each:

* ``reinit`` (default): direct sub-voxel re-initialisation. The (pre-filtered)
  density is reconstructed by a tricubic B-spline and every output voxel near the
  iso-surface gets its exact distance to that smooth surface by Chopp's closest-point
  iteration (Chopp 2001); the band is filled by closest-point propagation. Binary
  segmentations are smoothed first and iso-surfaced at their midpoint, as the
  patent says.
* ``mc``: the patent's other route: a marching-cubes iso-surface of the
  (pre-filtered) density (Lorensen & Cline 1987, Lewiner et al. 2003, as
  ``skimage.measure.marching_cubes``), then the exact distance to its triangles by
  the mesh converter. Linear interpolation along cube edges puts the surface within
  a few hundredths of a voxel, but the distance field of flat facets has faceted
  normals (about a degree on a radius-16 sphere).
* ``edt``: the baseline: the Euclidean distance transform of the thresholded mask
  (Maurer, Qi & Raghavan 2003, as ``scipy.ndimage.distance_transform_edt``), about
  a voxel of error and faceted normals.

Pre-filter: a Gaussian of ``sigma`` input voxels per axis. Partial-volume edges
are about one voxel wide, narrower than any cubic can reconstruct without aliasing,
so ``reinit`` smooths with ``sigma = 1`` voxel, and removes the first-order shrinkage
that smoothing causes on curved step edges (``-1/2 tr(Sigma P H P)``, mean-curvature
motion) at each closest point. But a filter also moves the surface of real scans
(0.1-0.6 voxel median on CT and MRI) and erases vessels, branches and sheets
thinner than itself, so by default (``sigma=None`` on a density) the level set of
the raw density is computed beside the filtered one and taken wherever the filter
moved the surface by more than the noise does (:func:`_blend_fields`; thresholds
from a per-volume noise estimate, :func:`surface_noise`), recorded as
``smoothing = "raw-preserving"`` with ``noise``, ``noise_jitter_voxels``,
``blend_lo_voxels`` and ``blend_hi_voxels``. A given ``sigma`` (``0`` turns
smoothing off) filters everywhere. The sigma used is recorded in the grid metadata.
Binary volumes and label maps are always smoothed: their raw surface is a staircase.

Work and memory: before any filtering, each output 8^3 block is classified by the
raw values its footprint can see (per-input-block "above iso" / "at or below"
flags): only blocks that see both sides, and the band around them, reach the
filters and kernels; the others become inside tiles or stay empty. The rest is
processed in slabs along the first output axis (``slab_memory`` bytes of working
set each, default :data:`SLAB_BYTES`), with float32 working arrays and about 30
bytes of state per output voxel of the slab (56 for the raw-preserving default, whose
slabs are thinner to keep the target); nothing is copied to float64. On
``engine.nii.gz`` (256 x 256 x 128 uint8) the default makes two slabs and peaks at
about 120 MiB above the input; ``slab_memory=64 * 2**20`` halves that for about
20 % more CPU time (each slab recomputes its margin planes).

Slabs and boxes: every output value is a function of the input near its voxel
alone. The spline prefilter is the finite (truncated) form of the recursive one
(:data:`distmap.converters._kernels.scan.FIR_TAPS` taps a side), the shift
averages are fixed-order window sums, and a slab's array reaches
``ceil(half_width) + 4`` voxels beyond its blocks in every axis. So any slab
thickness gives the same grid bit for bit, and ``ijk_box=`` converts one
leaf-aligned output box from the input it needs (batch splits large scans that
way; :func:`index_box` is the box of the whole conversion). ``mc`` and ``edt``
work on the whole volume and refuse ``ijk_box`` (:func:`clip_refusal`).
"""

from __future__ import annotations

import logging
import math
from enum import StrEnum
from pathlib import Path

import numpy as np

from distmap.converters._band import check_ijk_box
from distmap.converters._density import DensityKind, DensityMapping, parse_density
from distmap.converters._kernels import scan as _k
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, Grid, GridClass, GridSet
from distmap.formats.transform import Transform, check_voxel_size
from distmap.formats.volumes import Volume, read_volume
from distmap.progress import staged

__all__ = ["Method", "scan_to_sdf", "convert_file", "otsu_threshold", "output_transform", "read_volume", "index_box",
           "clip_refusal", "bounds", "surface_noise"]

logger = logging.getLogger(__name__)

#: Working-set target of one slab, bytes (float32 arrays of the kernel and filters).
SLAB_BYTES = 192 * 2**20
#: Input voxels of a slab's region beyond the Gaussian radius and the finite prefilter's
#: taps: the cubic spline's support (2) and rounding, with room for Newton iterates
#: that step past the output array.
_SPLINE_MARGIN = 4
_DEFAULT_SIGMA = 1.0
#: The raw-preserving default (see :func:`_blend_fields`): the filtered surface is kept
#: where it lies within ``lo`` output voxels of the raw one, ``lo`` being this many
#: times the raw surface's noise jitter (:func:`surface_noise`), clamped to
#: [_BLEND_LO, _BLEND_LO_MAX]; the raw surface is taken from ``lo + _BLEND_RAMP`` on.
_BLEND_NOISE = 4.0
_BLEND_LO = 0.05
_BLEND_LO_MAX = 0.4
_BLEND_RAMP = 0.15


class Method(StrEnum):
    """How the signed distance is obtained from the density."""

    #: Closest point on the tricubic B-spline iso-surface by Newton projection
    #: (D. L. Chopp, SIAM J. Sci. Comput. 23(1), 2001; B-spline: M. Unser 1999).
    REINIT = "reinit"
    #: Baseline: EDT of the thresholded mask (Maurer, Qi & Raghavan, IEEE PAMI 25(2), 2003).
    EDT = "edt"
    #: Marching-cubes iso-surface (Lorensen & Cline, SIGGRAPH 1987; Lewiner et al.,
    #: J. Graphics Tools 8(2), 2003, as scikit-image) and the exact distance to its
    #: triangles (the mesh converter: Ericson 2005 closest points, pseudonormal sign,
    #: Baerentzen & Aanaes, IEEE TVCG 11(3), 2005). The patent's first route.
    MC = "mc"


def _coerce_method(method) -> Method:
    try:
        return Method(method)
    except ValueError as exc:
        valid = ", ".join(m.value for m in Method)
        raise InvalidInputError(f"method must be one of {valid}, got {method!r}") from exc


# ---------------------------------------------------------------------------------
# small public helpers
# ---------------------------------------------------------------------------------
def otsu_threshold(values, *, bins: int = 1024) -> float:
    """Otsu's threshold of an array (Otsu 1979), from a ``bins``-bin histogram.

    Integer volumes with fewer distinct levels than ``bins`` use one bin per level.

    Parameters
    ----------
    values : ndarray
    bins : int

    Returns
    -------
    float

    Raises
    ------
    InvalidInputError
        If the array is constant or not finite.
    """
    a = np.asarray(values)
    lo, hi = float(a.min()), float(a.max())
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InvalidInputError("otsu_threshold needs finite values")
    if hi <= lo:
        raise InvalidInputError(f"otsu_threshold needs at least two values, the array is constant ({lo})")
    if a.dtype.kind in "biu" and hi - lo + 1 <= bins:
        counts = np.bincount((a.ravel() - a.dtype.type(lo)).astype(np.int64) if a.dtype.kind != "b"
                             else a.ravel().astype(np.int64)).astype(np.float64)
        centers = lo + np.arange(counts.size, dtype=np.float64)
    else:
        counts, edges = np.histogram(a, bins=bins, range=(lo, hi))
        counts = counts.astype(np.float64)
        centers = 0.5 * (edges[:-1] + edges[1:])
    return float(_k.otsu_threshold_hist(counts, centers))


def output_transform(volume: Volume, voxel_size: float | None = None) -> Transform:
    """The output grid's transform: the input's rotation, cubic voxels of ``voxel_size``.

    The rotation is the orthogonal polar factor of the input's linear part (exactly
    its direction cosines when the index axes are orthogonal, a reflection included);
    index ``0`` sits on the centre of input voxel ``(0, 0, 0)``.

    Parameters
    ----------
    volume : Volume
    voxel_size : float, optional
        World units; default the finest input spacing.
    """
    a = volume.affine[:3, :3]
    u, _, vt = np.linalg.svd(a)
    rot = u @ vt
    h = float(volume.spacing.min()) if voxel_size is None else check_voxel_size(voxel_size)
    m = np.eye(4)
    m[:3, :3] = rot * h
    m[:3, 3] = volume.affine[:3, 3]
    return Transform(m)


# ---------------------------------------------------------------------------------
# leaf assembly
# ---------------------------------------------------------------------------------
def _blocks(values: np.ndarray, active: np.ndarray, ijk_lo, *, background: float, level_set: bool, keep=None):
    """Cut a block-aligned dense array into leaves (and inside tiles for level sets).

    Only the leaves kept are copied (6-D views pick them), never the whole array;
    ``keep`` (one flag a block) limits the leaves and tiles to the blocks flagged.
    """
    nb = np.array(values.shape) // LEAF_DIM
    v6 = values.reshape(nb[0], 8, nb[1], 8, nb[2], 8)
    a6 = active.reshape(nb[0], 8, nb[1], 8, nb[2], 8)
    has = a6.any(axis=(1, 3, 5))
    if keep is not None:
        has &= keep
    b0, b1, b2 = np.nonzero(has)
    lo = np.asarray(ijk_lo, dtype=np.int64)
    origins = np.stack([b0, b1, b2], 1).astype(np.int64) * LEAF_DIM + lo
    # Advanced indices split by slices put the leaf axis first: (K, 8, 8, 8) as [n, x, y, z].
    leaves = np.ascontiguousarray(v6[b0, :, b1, :, b2, :])
    masks = np.ascontiguousarray(a6[b0, :, b1, :, b2, :])
    tiles = np.zeros((0, 3), np.int64)
    if level_set:
        inside = ~has & (v6 < 0).all(axis=(1, 3, 5))
        if keep is not None:
            inside &= keep
        tiles = np.argwhere(inside).astype(np.int64) * LEAF_DIM + lo
    return origins, leaves, masks, tiles


def _assemble(parts, *, transform, background, grid_class, name, metadata) -> Grid:
    if parts:
        o = np.concatenate([p[0] for p in parts])
        v = np.concatenate([p[1] for p in parts])
        a = np.concatenate([p[2] for p in parts])
        t = np.concatenate([p[3] for p in parts])
    else:
        o = np.zeros((0, 3), np.int64)
        v = np.zeros((0, 8, 8, 8), np.float32)
        a = np.zeros((0, 8, 8, 8), bool)
        t = np.zeros((0, 3), np.int64)
    tiles = {}
    if grid_class is GridClass.LEVEL_SET and len(t):
        tiles = dict(tile_origins=t, tile_levels=np.ones(len(t), np.uint8),
                     tile_values=np.full(len(t), -abs(background)), tile_active=np.zeros(len(t), bool))
    return Grid(o, v, a, transform=transform, background=background, grid_class=grid_class,
                name=name, metadata=metadata, **tiles)


@staged("scan: density grid")
def density_grid(volume: Volume, *, name: str = "density", chunk: int = 64, leaves=None,
                 mapping: DensityMapping | str | None = None, air_below: float | None = None,
                 transform: Transform | None = None) -> Grid:
    """The volume's values as a fog grid, on the input transform or on ``transform``.

    Float32 leaves are built ``chunk`` planes at a time so no whole-volume float copy
    is made. ``leaves`` (one flag per 8^3 block of the volume) keeps only the blocks
    flagged, and reads only their planes (input transform only).

    Parameters
    ----------
    volume : Volume
    mapping : DensityMapping or str, optional
        ``raw`` (default: the scan's values), ``normalized`` (0-1 over the volume's
        range) or ``window=LO,HI`` (0-1 over the window, clipped); see
        :mod:`distmap.converters._density`. Recorded as metadata ``density_mapping``.
    air_below : float, optional
        Scan values below this (raw units, e.g. -500 HU) are air: inactive, holding
        the background (the mapped minimum of the volume), so whole blocks of air are
        no leaves at all. Without it, background 0 and every voxel not 0 is active.
    transform : Transform, optional
        Resample onto this transform (trilinear in the input's index space; the
        surface grid's, so both channels share one voxel lattice). Default: the
        input's own (the values as they are).

    Returns
    -------
    Grid
        Fog volume, float32.
    """
    m = parse_density("raw" if mapping is None else mapping)
    d = volume.data
    vmin = vmax = 0.0
    if m.kind is DensityKind.NORMALIZED or air_below is not None:
        vmin, vmax = float(np.min(d)), float(np.max(d))
    background = 0.0
    if air_below is not None:
        air_below = float(air_below)
        if not math.isfinite(air_below):
            raise InvalidInputError(f"{volume.source}: air_below must be a finite number, got {air_below!r}")
        background = float(m.apply(np.array([vmin]), vmin=vmin, vmax=vmax)[0])

    def blocks(raw, inside, lo, keep):
        vals = m.apply(raw, vmin=vmin, vmax=vmax)
        if air_below is None:
            act = inside & (vals != 0.0)
        else:
            act = inside & (raw >= air_below)
        vals = np.where(act, vals, np.float32(background)).astype(np.float32)
        return _blocks(vals, act, lo, background=background, level_set=False, keep=keep)

    parts = []
    chunk = max(8, chunk // 8 * 8)
    if transform is None:
        nx, ny, nz = d.shape
        py, pz = -ny % 8, -nz % 8
        for x0 in range(0, nx, chunk):
            x1 = min(nx, x0 + chunk)
            keep = None if leaves is None else leaves[x0 // 8:-(-x1 // 8)]
            if keep is not None and not keep.any():
                continue
            raw = np.zeros((-(-(x1 - x0) // 8) * 8, ny + py, nz + pz), np.float32)
            raw[: x1 - x0, :ny, :nz] = d[x0:x1]
            inside = np.zeros(raw.shape, bool)
            inside[: x1 - x0, :ny, :nz] = True
            parts.append(blocks(raw, inside, (x0, 0, 0), keep))
        out_transform = volume.transform
    else:
        if leaves is not None:
            raise InvalidInputError(f"{volume.source}: density leaves cannot be picked on another transform")
        parts = _resampled_density(volume, transform, 8, blocks)  # 8 planes: 24 bytes of coordinates a voxel
        out_transform = transform
    meta = {"source": volume.source, "source_format": volume.format,
            "space": str(volume.metadata.get("space", "unknown")),
            "units": "source intensity" if m.kind is DensityKind.RAW else "0-1",
            "density_mapping": m.label(), "density_transform": "input" if transform is None else "surface",
            "density_air_below": "none" if air_below is None else air_below}
    return _assemble(parts, transform=out_transform, background=background, grid_class=GridClass.FOG_VOLUME,
                     name=name, metadata=meta)


def _resampled_density(volume: Volume, tout: Transform, chunk: int, blocks) -> list:
    """Leaves of the volume resampled trilinearly at the voxel centres of ``tout``, ``chunk``
    output planes at a time (only the input planes each chunk reaches are read)."""
    from scipy import ndimage

    d = volume.data
    shape = np.array(d.shape)
    lo, hi = _box_to_output(volume, tout, np.zeros(3), shape - 1.0)
    lo = (lo // LEAF_DIM) * LEAF_DIM
    hi = -(-(hi + 1) // LEAF_DIM) * LEAF_DIM  # exclusive, block aligned
    ny, nz = int(hi[1] - lo[1]), int(hi[2] - lo[2])
    parts = []
    for x0 in range(int(lo[0]), int(hi[0]), chunk):
        x1 = min(int(hi[0]), x0 + chunk)
        ijk = np.stack(np.meshgrid(np.arange(x0, x1), np.arange(lo[1], hi[1]), np.arange(lo[2], hi[2]),
                                   indexing="ij"), -1).reshape(-1, 3)
        uvw = volume.transform.world_to_index(tout.index_to_world(ijk))
        inside = np.all((uvw >= -0.5) & (uvw <= shape - 0.5), axis=1)
        if not inside.any():
            continue
        a = np.maximum(np.floor(uvw[inside].min(0)).astype(np.int64), 0)
        b = np.minimum(np.ceil(uvw[inside].max(0)).astype(np.int64) + 1, shape)
        sub = np.asarray(d[a[0]:b[0], a[1]:b[1], a[2]:b[2]], dtype=np.float32)
        raw = ndimage.map_coordinates(sub, (uvw - a).T, order=1, mode="nearest").astype(np.float32)
        raw = raw.reshape(x1 - x0, ny, nz)
        parts.append(blocks(raw, inside.reshape(x1 - x0, ny, nz), (x0, int(lo[1]), int(lo[2])), None))
    return parts


# ---------------------------------------------------------------------------------
# the re-initialisation driver
# ---------------------------------------------------------------------------------
def _box_to_output(volume: Volume, tout: Transform, in_lo, in_hi):
    """Output index range [lo, hi] (inclusive) whose voxel centres may lie in the input box."""
    corners = np.array([[(in_hi if (c >> d) & 1 else in_lo)[d] for d in range(3)] for c in range(8)], float)
    world = volume.transform.index_to_world(corners)
    ijk = tout.world_to_index(world)
    return np.floor(ijk.min(0) + 1e-9).astype(np.int64), np.ceil(ijk.max(0) - 1e-9).astype(np.int64)


def _smooth(region: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Gaussian pre-filter of a float32 region; a working copy of its own (never the
    volume's read-only data) is reused by the passes."""
    if np.any(sigma > 0):
        own = bool(region.flags.writeable and region.flags.owndata)
        return _k.gaussian_filter3(region, sigma, truncate=4.0, overwrite_input=own)
    return region


def _block_classes(volume, prep, tout, in_lo, in_hi, iso, sigma, lo_b, hi_b):
    """Classify the output blocks in ``[lo_b, hi_b)`` by the input values they can see.

    Each output 8^3 block's footprint (the input index box of its voxel centres,
    widened by the Gaussian radius, one trilinear cell and one output voxel, for the
    6-neighbour sign test) is checked against per-input-block flags "holds a value
    above iso" / "holds one at or below": a smoothed value is a convex combination
    of the raw values within the filter radius, so a block whose footprint is on one
    side of ``iso`` cannot contain the surface. Only blocks seeing both sides go to
    the kernel (with the band around them); the rest are empty or inside tiles.

    Returns
    -------
    surface, inside : (B0, B1, B2) bool
        Footprint sees both sides / only values above ``iso``.
    """
    nb = hi_b // LEAF_DIM - lo_b // LEAF_DIM
    bidx = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    origins = bidx * LEAF_DIM + lo_b
    Ainv = np.linalg.inv(volume.affine[:3, :3])
    M = Ainv @ tout.linear  # output index -> input index, linear part
    u0 = volume.transform.world_to_index(tout.index_to_world(origins.astype(np.float64)))
    span = (LEAF_DIM - 1) * M
    reach = (np.floor(4.0 * sigma + 0.5) + 2.0 + np.abs(M).sum(1))[None, :]
    ulo = u0 + np.minimum(span, 0).sum(1)[None, :] - reach - in_lo
    uhi = u0 + np.maximum(span, 0).sum(1)[None, :] + reach - in_lo
    n_in = np.asarray(in_hi) - np.asarray(in_lo)
    blo = np.clip(np.floor(ulo), 0, n_in).astype(np.int64) // 8
    bhi = np.clip(np.ceil(uhi), 0, n_in).astype(np.int64) // 8 + 1
    # Only the input blocks (on the lattice of in_lo) that the footprints reach are read.
    b0, b1 = blo.min(0), bhi.max(0)
    r_lo = np.asarray(in_lo) + 8 * b0
    r_hi = np.minimum(np.asarray(in_lo) + 8 * b1, np.asarray(in_hi) + 1)
    raw = volume.data[r_lo[0]:r_hi[0], r_lo[1]:r_hi[1], r_lo[2]:r_hi[2]]
    above, below = _k.block_sign_flags(prep(raw), float(iso))
    blo, bhi = blo - b0, bhi - b0
    sat = []
    for f in (above, below):
        s = np.zeros(tuple(np.array(f.shape) + 1), np.int32)
        s[1:, 1:, 1:] = f.cumsum(0, dtype=np.int32).cumsum(1).cumsum(2)
        sat.append(s)
    counts = []
    for s in sat:
        c = np.zeros(len(origins), np.int64)
        for corner in range(8):
            pick = [bhi[:, d] if (corner >> d) & 1 else blo[:, d] for d in range(3)]
            sign = (-1) ** (3 - bin(corner).count("1"))
            c += sign * s[pick[0], pick[1], pick[2]]
        counts.append(c.reshape(tuple(nb)))
    return (counts[0] > 0) & (counts[1] > 0), (counts[0] > 0) & (counts[1] == 0)


def _reinit_level_set(volume, prep, *, in_lo, in_hi, iso, sigma, tout, half_width, name, metadata,
                      slab_bytes=None, ijk_box=None, blend=None):
    """Level set of ``{prep(volume.data) > iso}`` within the input index box [in_lo, in_hi].

    With ``ijk_box`` (inclusive, leaf-aligned) only the output blocks inside it are
    converted, from the input they can see. Every value is a function of the input
    near its voxel alone, never of where a slab or box starts: a slab's output array
    reaches :func:`_reinit_margin` voxels beyond its blocks in every axis (the rings,
    the averaged shift and the 6-neighbour sign test of the voxels the core depends
    on), its input region reaches the Gaussian radius plus the finite prefilter's
    taps plus the spline's support beyond that, and the prefilter and box sums are
    finite sums in a fixed order. So slabs of any thickness and boxes that tile the
    output give the grid of one conversion bit for bit.

    ``blend = (lo, hi)`` (output voxels) keeps the raw iso-surface: the level set of
    the unfiltered density is computed beside the filtered one and taken wherever
    the two differ (see :func:`_blend_fields`).
    """
    h = tout.voxel_size
    bg = half_width * h
    A = volume.affine[:3, :3]
    Ainv = np.ascontiguousarray(np.linalg.inv(A))
    Lout = np.ascontiguousarray(tout.linear)
    t_rel = np.zeros(3)  # both transforms put index 0 on the same world point
    Sigma = np.ascontiguousarray(A @ np.diag(sigma**2) @ A.T) if np.any(sigma > 0) else np.zeros((3, 3))
    shape_in = np.array(volume.shape)
    lo, hi = _box_to_output(volume, tout, in_lo, in_hi)
    lo_b = (lo // 8) * 8
    hi_b = -(-(hi + 1) // 8) * 8  # exclusive
    layers = int(math.ceil(half_width)) + 1
    # The blend's maximum reads the band's width beyond the voxels it decides.
    blend_reach = int(math.ceil(half_width))
    margin = _reinit_margin(half_width) + (blend_reach if blend is not None else 0)
    # The core: the output blocks this call converts.
    c_lo, c_hi = lo_b.copy(), hi_b.copy()
    if ijk_box is not None:
        c_lo = np.maximum(c_lo, np.asarray(ijk_box[0], np.int64))
        c_hi = np.minimum(c_hi, np.asarray(ijk_box[1], np.int64) + 1)
    if np.any(c_hi <= c_lo):
        return _assemble([], transform=tout, background=bg, grid_class=GridClass.LEVEL_SET, name=name,
                         metadata=metadata)
    # Blocks the band can reach: those seeing the surface, dilated by the rings. The
    # classification covers the core, its margin's blocks and their dilation reach.
    d = -(-(layers + 1) // LEAF_DIM)
    e = 8 * (d + -(-margin // LEAF_DIM))
    q_lo = np.maximum(lo_b, c_lo - e)
    q_hi = np.minimum(hi_b, c_hi + e)
    surf, inside_b = _block_classes(volume, prep, tout, in_lo, in_hi, iso, sigma, q_lo, q_hi)
    from scipy import ndimage

    work = ndimage.binary_dilation(surf, np.ones((2 * d + 1,) * 3, bool)) if surf.any() else surf
    cb_lo = (c_lo - q_lo) // 8
    cb_hi = (c_hi - q_lo) // 8
    core = tuple(slice(int(cb_lo[k]), int(cb_hi[k])) for k in range(3))
    w_core = work[core]
    if w_core.any():
        wy = np.flatnonzero(w_core.any((0, 2)))
        wz = np.flatnonzero(w_core.any((0, 1)))
        ext = np.array([c_hi[0] - c_lo[0], (wy[-1] + 1 - wy[0]) * 8 + 2 * margin,
                        (wz[-1] + 1 - wz[0]) * 8 + 2 * margin])
    else:
        ext = np.zeros(3, np.int64)
    # Slab thickness (output planes, multiple of 8) from the working-set target.
    # Bytes of kernel state per output voxel; the blend holds a second field and its
    # float32 weights beside it.
    plane_out = int(ext[1] * ext[2]) * (30 if blend is None else 56)
    ratio = np.abs(np.linalg.inv(A) @ Lout).sum(1)  # input voxels per output voxel, per axis
    in_plane = float((ratio[1] * ext[1] + 20) * (ratio[2] * ext[2] + 20)) * 12
    per_plane = plane_out + in_plane * ratio[0]
    limit = SLAB_BYTES if slab_bytes is None else slab_bytes
    thick = max(8, int(limit // max(per_plane, 1.0)) // 8 * 8)
    # As many slabs as the target needs, of even thickness (no thin last slab paying
    # the full margins).
    span = int(c_hi[0] - c_lo[0])
    thick = -(-span // -(-span // thick) // 8) * 8 if span > 0 else thick
    margin_in = int(math.ceil(4.0 * float(sigma.max()))) + _k.FIR_TAPS + _SPLINE_MARGIN
    # Output voxel centres off the input samples (tilted, anisotropic or resized voxels).
    resampled = not np.allclose(Ainv @ Lout, np.eye(3), atol=1e-9)
    parts = []
    tol = 1e-4 * h
    for c0 in range(int(c_lo[0]), int(c_hi[0]), thick) if w_core.any() else ():
        c1 = min(int(c_hi[0]), c0 + thick)
        k_lo = np.array([c0, c_lo[1], c_lo[2]], np.int64)
        k_hi = np.array([c1, c_hi[1], c_hi[2]], np.int64)
        kb = tuple(slice(int((k_lo[k] - q_lo[k]) // 8), int((k_hi[k] - q_lo[k]) // 8)) for k in range(3))
        if not work[kb].any():
            continue
        # The slab's blocks and ``margin`` voxels around them, cut to the box of the
        # work blocks there (nothing outside a work block holds or feeds a band voxel).
        r_lo = k_lo - margin
        r_hi = k_hi + margin
        rb_lo = np.maximum((r_lo - q_lo) // 8, 0)
        rb_hi = np.minimum(-(-(r_hi - q_lo) // 8), np.array(work.shape))
        wr = work[tuple(slice(int(rb_lo[k]), int(rb_hi[k])) for k in range(3))]
        bb_lo = np.array([np.flatnonzero(wr.any(tuple(x for x in range(3) if x != k)))[0] for k in range(3)])
        bb_hi = np.array([np.flatnonzero(wr.any(tuple(x for x in range(3) if x != k)))[-1] + 1 for k in range(3)])
        a_lo = np.maximum(r_lo, q_lo + 8 * (rb_lo + bb_lo)).astype(np.int64)
        a_hi = np.minimum(r_hi, q_lo + 8 * (rb_lo + bb_hi)).astype(np.int64)
        a_shape = a_hi - a_lo
        # Input region covering this output array plus the filter margins.
        corners = np.array([[(a_hi - 1 if (c >> dd) & 1 else a_lo)[dd] for dd in range(3)]
                            for c in range(8)], float)
        u = volume.transform.world_to_index(tout.index_to_world(corners))
        g_lo = np.maximum(np.floor(u.min(0)).astype(np.int64) - margin_in, np.asarray(in_lo) - margin_in)
        g_hi = np.minimum(np.ceil(u.max(0)).astype(np.int64) + margin_in, np.asarray(in_hi) + margin_in)
        g_lo = np.clip(g_lo, 0, shape_in - 1)
        g_hi = np.clip(g_hi, 0, shape_in - 1)
        if np.any(g_hi < g_lo):
            continue
        raw = volume.data[g_lo[0]:g_hi[0] + 1, g_lo[1]:g_hi[1] + 1, g_lo[2]:g_hi[2] + 1]
        off = g_lo.astype(np.float64)

        def field(dens, Sigma):
            coef = _k.bspline_prefilter3_fir(dens)
            inside, valid = _k.slab_signs(dens, off, Ainv, Lout, t_rel, a_lo, a_shape,
                                          np.asarray(in_lo, np.float64), np.asarray(in_hi, np.float64), float(iso))
            if resampled:
                _keep_slivers(dens, inside, valid, volume, tout, g_lo, a_lo, iso, in_lo, in_hi)
            del dens  # the signs are all the kernel needs of it
            return _k.reinit_from_signs(coef, inside, valid, off, Ainv, Sigma, Lout, t_rel, a_lo,
                                        float(iso), float(bg), layers, 12, tol, h)

        values, active = field(_smooth(np.ascontiguousarray(prep(raw), dtype=np.float32), sigma), Sigma)
        if blend is not None:
            v0, a0 = field(np.ascontiguousarray(prep(raw), dtype=np.float32), np.zeros((3, 3)))
            values, active = _blend_fields(v0, a0, values, active, h=h, background=bg, lo=blend[0], hi=blend[1],
                                           reach=blend_reach)
            del v0, a0
        # The slab's work blocks inside the array (block-aligned: the array's cut is).
        s_lo = np.maximum(k_lo, a_lo)
        s_hi = np.minimum(k_hi, a_hi)
        if np.any(s_hi <= s_lo):
            continue
        sub = tuple(slice(int(s_lo[k] - a_lo[k]), int(s_hi[k] - a_lo[k])) for k in range(3))
        keep = work[tuple(slice(int((s_lo[k] - q_lo[k]) // 8), int((s_hi[k] - q_lo[k]) // 8)) for k in range(3))]
        parts.append(_blocks(values[sub], active[sub], s_lo, background=bg, level_set=True, keep=keep))
    # Blocks outside the band's reach hold no band voxel: inside ones become tiles.
    rest = np.argwhere(inside_b[core] & ~w_core) * LEAF_DIM + c_lo
    if len(rest):
        parts.append((np.zeros((0, 3), np.int64), np.zeros((0, 8, 8, 8), np.float32),
                      np.zeros((0, 8, 8, 8), bool), rest.astype(np.int64)))
    return _assemble(parts, transform=tout, background=bg, grid_class=GridClass.LEVEL_SET, name=name,
                     metadata=metadata)


def _keep_slivers(dens, inside, valid, volume, tout, g_lo, a_lo, iso, in_lo, in_hi):
    """Give the nearest output voxel the side of every input sample by the iso-surface
    whose side no output voxel around it has (in place).

    The sign test samples the density at output voxel centres; where they do not
    fall on the input samples, a sheet or blob thinner than an output voxel (a
    sliver between two slices of an anisotropic scan) can lie between them and be
    missed, though its samples hold values above ``iso`` and the spline, which
    interpolates them, has its surface there. Marking one output voxel beside such
    a sample lets the closest-point projection find that surface; the same holds for
    a pocket below ``iso`` within the inside. Samples with an output voxel of their
    side among the 8 around them (every sample of a structure the output resolves)
    change nothing.
    """
    g_hi = g_lo + np.array(dens.shape) - 1
    lo = np.maximum(g_lo, in_lo)
    hi = np.minimum(g_hi, in_hi)
    sub = dens[tuple(slice(int(lo[k] - g_lo[k]), int(hi[k] - g_lo[k]) + 1) for k in range(3))]
    above = sub > iso
    # Only samples with a neighbour on the other side can hold a sliver's surface.
    from scipy import ndimage

    edge = above != ndimage.binary_erosion(above, border_value=1)
    edge |= ~above & ndimage.binary_dilation(above)
    hits = np.argwhere(edge)
    if not len(hits):
        return
    side = above[tuple(hits.T)]
    u = (hits + lo).astype(np.float64)
    q = tout.world_to_index(volume.transform.index_to_world(u)) - a_lo
    c = np.floor(q).astype(np.int64)
    shp = np.array(inside.shape)
    ok = np.all((c >= 0) & (c + 1 < shp), axis=1)
    c, q, side = c[ok], q[ok], side[ok]
    seen = np.zeros(len(c), bool)
    for corner in range(8):
        e = c + np.array([(corner >> k) & 1 for k in range(3)])
        seen |= inside[e[:, 0], e[:, 1], e[:, 2]] == side
    n = np.rint(q[~seen]).astype(np.int64)
    side = side[~seen]
    keep = valid[n[:, 0], n[:, 1], n[:, 2]]
    n, side = n[keep], side[keep]
    # A pocket of outside within the inside (a small hole) as well as a sliver of inside.
    inside[n[:, 0], n[:, 1], n[:, 2]] = side


def _blend_fields(v0, a0, vs, as_, *, h, background, lo, hi, reach):
    """The filtered level set where it agrees with the raw one, the raw one elsewhere.

    ``d`` is the largest ``|v0 - vs|`` (output voxels) at voxels within half a voxel
    of either surface, over the ``(2 reach + 1)^3`` neighbourhood of a voxel: where the pre-filter moved the surface by less than ``lo`` (the
    noise's own jitter of the raw surface) the filtered value is kept, where by more
    than ``hi`` (a thin vessel, branch or fold the filter thinned, moved or erased)
    the raw one, with a smoothstep between. Inactive values are ``+-background``, so
    a structure that vanished from the filtered field differs by up to the band
    width and keeps its raw surface; a surface only the filter made (two close
    sheets fused) lies far from any raw surface and is dropped the same way.

    Parameters
    ----------
    v0, vs : (X, Y, Z) float32
        Raw and filtered level sets, world units; ``+-background`` where inactive.
    a0, as_ : (X, Y, Z) bool
    h, background : float
    lo, hi : float
        Output voxels, ``0 <= lo < hi``.
    reach : int
        Output voxels (the band's half-width, rounded up).

    Returns
    -------
    values : (X, Y, Z) float32
    active : (X, Y, Z) bool
    """
    from scipy import ndimage

    inv_h = np.float32(1.0 / h)
    bgf = np.float32(background)
    # Where only one field is active the other is beyond the band: the difference is
    # at least the band left above the active value (small at the band's edge, large
    # at a structure the filter erased or made).
    d = np.where(a0 & as_, np.abs(v0 - vs), np.where(a0, bgf - np.abs(v0), np.where(as_, bgf - np.abs(vs), 0)))
    # Measured only next to either surface (deeper, the difference is the two
    # propagations' error, not a moved surface), then carried across the band.
    d[(np.abs(v0) >= 0.5 * h) & (np.abs(vs) >= 0.5 * h)] = 0
    d = ndimage.maximum_filter(d * inv_h, size=2 * reach + 1, mode="nearest")
    t = np.clip((d - np.float32(lo)) / np.float32(hi - lo), 0.0, 1.0)
    w = t * t * (3.0 - 2.0 * t)
    del d, t
    values = (vs + w * (v0 - vs)).astype(np.float32)
    # The raw field's own values where only it is active: exact distances to the raw
    # surface (a clamped filtered value would pull them towards the background).
    only0 = a0 & ~as_
    values[only0] = v0[only0]
    active = (a0 | as_) & (np.abs(values) < np.float32(background))
    values = np.where(active, values, np.where(values < 0, -np.float32(background),
                                               np.float32(background))).astype(np.float32)
    return values, active


def surface_noise(data: np.ndarray, iso: float) -> tuple[float, float]:
    """Noise of a density and how far it moves the iso-surface, in input voxels.

    The noise standard deviation is the median absolute response to the separable
    second difference ``[1, -2, 1]`` along all three axes (norm ``sqrt(216)``),
    scaled as a Gaussian's (1.4826 MAD), over the voxels whose 3^3 neighbourhood is
    not constant: a 3-D form of Immerkaer's estimator (Computer Vision and Image
    Understanding 64(2), 1996) that ignores flat padding. Linear ramps and steps
    along one axis give no response, so partial-volume edges barely count. The
    jitter of the raw iso-surface is that noise over the median gradient magnitude
    (central differences) at voxels next to an iso crossing.

    Parameters
    ----------
    data : (X, Y, Z) array
    iso : float

    Returns
    -------
    noise : float
        Standard deviation, the data's units.
    jitter : float
        ``noise / |grad|`` at the iso-surface, input voxels (``inf`` when the gradient
        there is zero).
    """
    from scipy import ndimage

    data = np.asarray(data)
    if min(data.shape) < 3:
        return 0.0, 0.0
    # Chunks of planes with a one-plane halo: every step is a 3^3 operation, so the
    # values equal those of the whole volume, at a few float32 planes of memory.
    step = 32
    resp, grads = [], []
    nx = data.shape[0]
    for x0 in range(0, nx, step):
        x1 = min(nx, x0 + step)
        h0, h1 = max(0, x0 - 1), min(nx, x1 + 1)
        a = np.asarray(data[h0:h1], dtype=np.float32)
        core = slice(x0 - h0, x0 - h0 + (x1 - x0))
        r = a
        for ax in range(3):
            r = ndimage.correlate1d(r, np.array([1.0, -2.0, 1.0], np.float32), axis=ax, mode="nearest")
        flat = ndimage.maximum_filter(a, size=3, mode="nearest") == ndimage.minimum_filter(a, size=3,
                                                                                             mode="nearest")
        resp.append(np.abs(r[core][~flat[core]]))
        del r, flat
        above = a > iso
        edge = (above & ~ndimage.binary_erosion(above, border_value=1)) | (~above & ndimage.binary_dilation(above))
        g = np.sqrt(sum(np.gradient(a, axis=ax) ** 2 for ax in range(3)))
        grads.append(g[core][edge[core]])
        del a, above, edge, g
    vals = np.concatenate(resp)
    noise = float(1.4826 * np.median(vals) / math.sqrt(216.0)) if vals.size else 0.0
    g = np.concatenate(grads)
    gm = float(np.median(g)) if g.size else 0.0
    return noise, (noise / gm if gm > 0 else (0.0 if noise == 0 else math.inf))


def _blend_thresholds(jitter: float, *, coarse: float = 1.0, mean: float = 1.0) -> tuple[float, float]:
    """(lo, hi) of :func:`_blend_fields`, output voxels, from the raw surface's jitter
    (input voxels); ``coarse`` and ``mean`` are output voxels per input voxel of the
    coarsest axis and of the geometric mean of the coarsest and finest."""
    lo = min(max(_BLEND_NOISE * jitter * coarse, _BLEND_LO * mean), _BLEND_LO_MAX * coarse)
    return lo, lo + _BLEND_RAMP * mean


def _reinit_margin(half_width: float) -> int:
    """Output voxels a slab's array reaches beyond the blocks it converts.

    A ring-``r`` voxel (``r <= layers + 1``) takes its closest point from a chain of
    neighbours back to a ring-1 voxel ``r - 1`` voxels away, whose shift is the mean
    over ring-1 voxels 2 further, whose ring-1 flag needs the sign of a neighbour one
    further: ``layers + 3``.
    """
    return int(math.ceil(half_width)) + 1 + 3


def _edt_level_set(volume, prep, *, in_lo, in_hi, iso, sigma, tout, half_width, name, metadata,
                   slab_bytes=None):
    """Baseline: EDT of the mask sampled at the output voxel centres, shifted half a voxel."""
    from scipy import ndimage

    h = tout.voxel_size
    bg = half_width * h
    lo, hi = _box_to_output(volume, tout, in_lo, in_hi)
    lo_b = (lo // 8) * 8
    hi_b = -(-(hi + 1) // 8) * 8
    ext = hi_b - lo_b
    raw = volume.data[in_lo[0]:in_hi[0] + 1, in_lo[1]:in_hi[1] + 1, in_lo[2]:in_hi[2] + 1]
    dens = _smooth(np.ascontiguousarray(prep(raw), dtype=np.float32), sigma)
    m = np.linalg.inv(volume.affine[:3, :3]) @ tout.linear
    if np.allclose(m, np.eye(3), atol=1e-9):
        # Output voxels are the input voxels: no resampling (the common case).
        o = np.asarray(in_lo) - lo_b
        mask = np.zeros(tuple(ext), bool)
        valid = np.zeros(tuple(ext), bool)
        sl = tuple(slice(int(o[d]), int(o[d]) + dens.shape[d]) for d in range(3))
        mask[sl] = dens > iso
        valid[sl] = True
    else:
        ijk = np.stack(np.meshgrid(*[np.arange(lo_b[d], hi_b[d]) for d in range(3)], indexing="ij"), -1)
        u = volume.transform.world_to_index(tout.index_to_world(ijk.reshape(-1, 3))) - np.asarray(in_lo)
        valid = np.all((u >= -1e-9) & (u <= np.array(dens.shape) - 1 + 1e-9), axis=1).reshape(tuple(ext))
        vals = ndimage.map_coordinates(dens, u.T, order=1, mode="nearest").reshape(tuple(ext))
        mask = vals > iso
        del u, ijk, vals
    d_out = ndimage.distance_transform_edt(~mask, sampling=h)
    d_in = ndimage.distance_transform_edt(mask, sampling=h)
    phi = np.where(mask, -(d_in - 0.5 * h), d_out - 0.5 * h).astype(np.float32)
    act = valid & (np.abs(phi) < bg)
    phi = np.where(act, phi, np.where(mask, -bg, bg)).astype(np.float32)
    parts = [_blocks(phi, act, lo_b, background=bg, level_set=True)]
    return _assemble(parts, transform=tout, background=bg, grid_class=GridClass.LEVEL_SET, name=name,
                     metadata=metadata)


def _mc_level_set(volume, prep, *, in_lo, in_hi, iso, sigma, tout, half_width, name, metadata,
                  slab_bytes=None):
    """Iso-surface by marching cubes, then exact distances to its triangles.

    The (pre-filtered) density of the box is padded by one voxel below ``iso`` so
    a surface cut by the volume's edge is closed there; the closed, consistently
    oriented Lewiner mesh is signed exactly by angle-weighted pseudonormals. The
    mesh goes to :func:`distmap.converters.mesh.mesh_to_sdf` in output index units
    (voxel size 1; the output transform is a similarity, so distances scale by the
    voxel size).
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as exc:
        raise InvalidInputError(f"{volume.source}: method 'mc' needs scikit-image "
                                "(pip install scikit-image)") from exc
    from distmap.converters.mesh import mesh_to_sdf

    h = tout.voxel_size
    bg = half_width * h
    raw = volume.data[in_lo[0]:in_hi[0] + 1, in_lo[1]:in_hi[1] + 1, in_lo[2]:in_hi[2] + 1]
    dens = _smooth(np.ascontiguousarray(prep(raw), dtype=np.float32), sigma)
    low = np.float32(min(float(dens.min()), iso) - 1.0)
    padded = np.pad(dens, 1, constant_values=low)
    del dens
    verts, faces, _, _ = marching_cubes(padded, level=float(iso), method="lewiner", allow_degenerate=False)
    del padded
    if len(faces) == 0:
        return _assemble([], transform=tout, background=bg, grid_class=GridClass.LEVEL_SET, name=name,
                         metadata=metadata)
    u = verts.astype(np.float64) - 1.0 + np.asarray(in_lo, np.float64)
    ijk = tout.world_to_index(volume.transform.index_to_world(u))
    # scikit-image's winding is clockwise seen from the low-density side; the mesh
    # converter's pseudonormals expect counter-clockwise from outside, so reverse it.
    res = mesh_to_sdf(ijk, np.ascontiguousarray(faces[:, ::-1]), voxel_size=1.0, half_width=half_width,
                      sign="pseudonormal", name=name)
    g = res.grid
    meta = dict(metadata, mc_vertices=int(len(verts)), mc_triangles=int(len(faces)))
    return Grid(g.leaf_origins, g.leaf_values * np.float32(h), g.leaf_active, transform=tout, background=bg,
                grid_class=GridClass.LEVEL_SET, name=name, metadata=meta,
                tile_origins=g.tile_origins, tile_levels=g.tile_levels,
                tile_values=np.asarray(g.tile_values) * h, tile_active=g.tile_active)


# ---------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------
def _check_sigma(sigma, default: float, source: str) -> np.ndarray:
    if sigma is None:
        return np.full(3, default)
    try:
        s = np.asarray(sigma, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{source}: sigma must be a number or 3 numbers (voxels), got {sigma!r}") from exc
    if s.size == 1:
        s = np.repeat(s, 3)
    if s.size != 3 or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InvalidInputError(f"{source}: sigma must be >= 0 voxels (one or three values), got {sigma!r}")
    return s


def _labels_to_do(volume: Volume, label) -> list[int]:
    d = volume.data
    if d.dtype.kind not in "biu":
        raise InvalidInputError(f"{volume.source}: label maps must hold integers, got {d.dtype}")
    present = np.unique(d)
    if isinstance(label, str):
        if label.strip().lower() != "all":
            try:
                label = int(label)
            except ValueError as exc:
                raise InvalidInputError(f"{volume.source}: label must be an int, a list of ints or 'all', "
                                        f"got {label!r}") from exc
        else:
            labs = [int(x) for x in present if x != 0]
            if not labs:
                raise InvalidInputError(f"{volume.source}: the label map holds no label other than 0")
            return labs
    labs = [label] if np.isscalar(label) else list(label)
    out = []
    for lab in labs:
        if isinstance(lab, bool) or not isinstance(lab, int | np.integer):
            raise InvalidInputError(f"{volume.source}: label must be an int, a list of ints or 'all', got {lab!r}")
        if int(lab) not in set(int(x) for x in present):
            raise InvalidInputError(f"{volume.source}: label {lab} is not in the volume; present: "
                                    f"{[int(x) for x in present][:40]}")
        out.append(int(lab))
    return out


@staged("scan: signed distances")
def scan_to_sdf(
    volume: Volume,
    *,
    iso=None,
    label=None,
    voxel_size: float | None = None,
    half_width: float = 3.0,
    method: Method | str = Method.REINIT,
    sigma=None,
    keep_density: bool = True,
    density: DensityMapping | str | None = None,
    density_on_surface: bool = False,
    air_below: float | None = None,
    slab_memory: int | None = None,
    ijk_box=None,
) -> GridSet:
    """Narrow-band signed distance to an iso-surface (or labels) of a scan.

    Parameters
    ----------
    volume : Volume
        From :func:`distmap.formats.volumes.read_volume`, or ``Volume(array, affine)``.
    iso : float or "auto", optional
        Iso-value in the volume's units. ``None``: the midpoint of a two-valued
        (binary) volume, else ``"auto"``: Otsu's threshold (recorded as
        ``iso_method = "otsu"``). Ignored with ``label``.
    label : int, list of int or "all", optional
        Treat the volume as a label map: one level set per label of the mask
        ``volume == label``, smoothed and iso-surfaced at 0.5. A single label gives
        the grid ``surface``; several give ``label_<n>``. With several, a label too
        small to survive the pre-filter is skipped with a logged warning and named
        in the set's ``metadata["skipped"]``.
    voxel_size : float, optional
        Output voxel edge, world units (default: the finest input spacing). The
        output keeps the input's rotation; voxels are cubic.
    half_width : float
        Band half-width in output voxels (background ``half_width * voxel_size``).
        Cost grows with it linearly.
    method : Method or str
        ``"reinit"`` (default), ``"mc"`` (marching cubes, then exact distances to
        the triangles; needs scikit-image) or ``"edt"`` (baseline).
    sigma : float or (3,) float, optional
        Gaussian pre-filter, input voxels per axis. Default for ``reinit`` on a
        density: 1, kept only where it moves the surface no more than the noise
        does, the unfiltered surface elsewhere (twice the kernel work; see the
        module docstring). 0 for ``mc`` and ``edt`` on densities (neither corrects
        the shrinkage smoothing causes), 1 for binary volumes and segmentations
        with any method. A value given filters everywhere.
    keep_density : bool
        Also return the intensities as a ``density`` fog grid on the input transform.
    density : DensityMapping or str, optional
        What the density grid holds: ``raw`` (default), ``normalized`` or
        ``window=LO,HI`` (see :func:`density_grid`).
    density_on_surface : bool
        Resample the density onto the surface grid's transform.
    air_below : float, optional
        Scan values below this are air: inactive background in the density grid.
    slab_memory : int, optional
        Working-memory target of ``reinit``, bytes (default :data:`SLAB_BYTES`):
        the band is computed in slabs of output planes (multiples of 8) sized to
        it, so a volume of any size fits; smaller slabs cost more margin work but
        give the same grid bit for bit. ``mc`` and ``edt`` work on the whole box
        at once.
    ijk_box : ((i, j, k), (i, j, k)), optional
        Convert only the output leaves in this inclusive index box (leaf-aligned:
        ``lo`` a multiple of 8, ``hi + 1`` one), reading only the input the box's
        blocks can see plus the filter and sign margins, with values bit for bit
        those of the whole conversion, so :func:`distmap.converters.split.stitch`
        of boxes that tile :func:`index_box` gives the whole grid. ``reinit``
        only (``mc`` and ``edt`` are whole-volume methods). The ``density`` grid
        (input index space) keeps the leaves whose centre falls in the box, clamped
        into :func:`index_box`. A box without surface gives an empty level set (the
        whole conversion would refuse it), and every label is kept, even one with
        no surface anywhere, which the whole conversion would skip.

    Returns
    -------
    GridSet
        ``surface`` (or ``label_<n>``) level sets, float32, negative where the
        density exceeds ``iso``; ``density`` if kept. Level-set metadata records
        ``iso``, ``iso_method``, ``sigma_voxels``, ``sigma_mm``, ``method``,
        ``source`` and ``space``, and for the raw-preserving default ``smoothing``,
        ``noise``, ``noise_jitter_voxels``, ``blend_lo_voxels``, ``blend_hi_voxels``.

    Raises
    ------
    InvalidInputError
        Bad options; a volume with nothing above (or nothing below) the iso-value;
        a label that is not present; an ``ijk_box`` off leaf boundaries or with a
        method other than ``reinit``. Messages name the source file.
    """
    if not isinstance(volume, Volume):
        raise InvalidInputError(f"volume must be a Volume (see read_volume), got {type(volume).__name__}")
    src = volume.source
    method = _coerce_method(method)
    dmap = parse_density("raw" if density is None else density)
    if not isinstance(density_on_surface, bool):
        raise InvalidInputError(f"{src}: density_on_surface must be a bool, got {density_on_surface!r}")
    if density_on_surface and ijk_box is not None:
        raise InvalidInputError(f"{src}: density_on_surface cannot be combined with an ijk_box (a split)")
    if ijk_box is not None:
        ijk_box = check_ijk_box(ijk_box)
        reason = clip_refusal(method=method)
        if reason:
            raise InvalidInputError(f"{src}: {reason}")
    try:
        hw = float(half_width)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{src}: half_width must be a number of voxels, got {half_width!r}") from exc
    if not math.isfinite(hw) or not 1.0 <= hw <= 100.0:
        raise InvalidInputError(f"{src}: half_width must be >= 1 voxel (and at most 100), got {half_width!r}")
    if voxel_size is not None:
        voxel_size = check_voxel_size(voxel_size)
    if slab_memory is not None:
        if isinstance(slab_memory, bool) or not isinstance(slab_memory, int | np.integer) or slab_memory <= 0:
            raise InvalidInputError(f"{src}: slab_memory must be a positive number of bytes, got {slab_memory!r}")
    tout = output_transform(volume, voxel_size)
    spacing = volume.spacing
    base_meta = {
        "source": src,
        "source_format": volume.format,
        "space": str(volume.metadata.get("space", "unknown")),
        "method": method.value,
        "sign": "negative where density > iso",
        "units": "mm",
        "unit": "mm",
    }
    d = volume.data
    shape = np.array(volume.shape)
    jobs = []  # (name, prep, iso, in_lo, in_hi, meta)
    blend = None

    if label is not None:
        labs = _labels_to_do(volume, label)
        sig = _check_sigma(sigma, _DEFAULT_SIGMA, src)
        from scipy import ndimage

        boxes = ndimage.find_objects(d) if d.dtype.kind in "iu" and d.min() >= 0 else None
        for lab in labs:
            if boxes is not None and lab >= 1 and lab - 1 < len(boxes) and boxes[lab - 1] is not None:
                b = boxes[lab - 1]
                in_lo = np.array([s.start for s in b])
                in_hi = np.array([s.stop - 1 for s in b])
            else:
                nz = np.nonzero(d == lab)
                in_lo = np.array([x.min() for x in nz])
                in_hi = np.array([x.max() for x in nz])
            pad = int(math.ceil(4 * sig.max())) + int(math.ceil(hw * tout.voxel_size / spacing.min())) + 3
            in_lo = np.maximum(in_lo - pad, 0)
            in_hi = np.minimum(in_hi + pad, shape - 1)
            name = "surface" if len(labs) == 1 else f"label_{lab}"
            meta = dict(base_meta, label=lab, iso=0.5, iso_method="label")
            jobs.append((name, (lambda r, lab=lab: (r == lab).astype(np.float32)), 0.5, in_lo, in_hi, sig, meta))
    else:
        lo_v, hi_v = float(d.min()), float(d.max())
        if not (math.isfinite(lo_v) and math.isfinite(hi_v)):
            raise InvalidInputError(f"{src}: the volume holds NaN or infinite values")
        binary = hi_v > lo_v and np.count_nonzero((d == d.dtype.type(lo_v)) | (d == d.dtype.type(hi_v))) == d.size
        if isinstance(iso, str):
            if iso.strip().lower() == "auto":
                iso = "auto"
            else:
                try:
                    iso = float(iso)
                except ValueError as exc:
                    raise InvalidInputError(f"{src}: iso must be a number or 'auto', got {iso!r}") from exc
        if iso is None and binary:
            iso_v, how = 0.5 * (lo_v + hi_v), "binary_midpoint"
        elif iso is None or iso == "auto":
            if hi_v <= lo_v:
                raise InvalidInputError(f"{src}: the volume is constant ({lo_v}); no iso-surface to find")
            iso_v, how = otsu_threshold(d), "otsu"
            logger.info("%s: Otsu iso-value %g", src, iso_v)
        else:
            try:
                iso_v = float(iso)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(f"{src}: iso must be a number or 'auto', got {iso!r}") from exc
            if not math.isfinite(iso_v):
                raise InvalidInputError(f"{src}: iso must be finite, got {iso!r}")
            how = "given"
        if not hi_v > iso_v:
            raise InvalidInputError(f"{src}: nothing above iso {iso_v:g} (values {lo_v:g} .. {hi_v:g})")
        if not lo_v < iso_v:
            raise InvalidInputError(f"{src}: nothing below iso {iso_v:g} (values {lo_v:g} .. {hi_v:g}); "
                                    "the whole volume is inside")
        default = _DEFAULT_SIGMA if (binary or method is Method.REINIT) else 0.0
        sig = _check_sigma(sigma, default, src)
        meta = dict(base_meta, iso=iso_v, iso_method=how, binary=bool(binary))
        if sigma is None and method is Method.REINIT and not binary:
            # The default keeps the data's iso-surface: filtered only where filtering
            # moves it no more than the noise does (a binary volume has no such
            # surface to keep; its staircase is what the filter is for).
            # The noise's jitter is in input voxels; the coarsest axis is where a
            # resampled raw surface moves most, so the jitter counts in its voxels,
            # the floor in the geometric mean of the coarsest and finest.
            noise, jitter = surface_noise(d, iso_v)
            blend = _blend_thresholds(jitter, coarse=float(spacing.max()) / tout.voxel_size,
                                      mean=math.sqrt(float(spacing.max() * spacing.min())) / tout.voxel_size)
            meta.update(smoothing="raw-preserving", noise=noise, noise_jitter_voxels=jitter,
                        blend_lo_voxels=blend[0], blend_hi_voxels=blend[1])
        jobs.append(("surface", (lambda r: r), iso_v, np.zeros(3, np.int64), shape - 1, sig, meta))

    grids = []
    skipped = []
    for name, prep, iso_v, in_lo, in_hi, sig, meta in jobs:
        meta = dict(meta, sigma_voxels=tuple(float(s) for s in sig),
                    sigma_mm=tuple(float(s) for s in sig * spacing), half_width=hw)
        run = {Method.REINIT: _reinit_level_set, Method.EDT: _edt_level_set, Method.MC: _mc_level_set}[method]
        kw = {} if ijk_box is None else {"ijk_box": ijk_box}
        if blend is not None:
            kw["blend"] = blend
        g = run(volume, prep, in_lo=np.asarray(in_lo, np.int64), in_hi=np.asarray(in_hi, np.int64), iso=iso_v,
                sigma=sig, tout=tout, half_width=hw, name=name, metadata=meta, slab_bytes=slab_memory, **kw)
        if g.active_voxels == 0 and ijk_box is None:
            if len(jobs) > 1:
                # One of many labels too small to survive the pre-filter: say so, go on.
                logger.warning("%s: %s has no surface after a %s-voxel pre-filter; skipped", src, name,
                               meta["sigma_voxels"][0])
                skipped.append(name)
                continue
            raise InvalidInputError(f"{src}: no iso-surface at {iso_v:g} inside the volume for {name}"
                                    + (" (too small for the pre-filter; try sigma=0)" if np.any(sig > 0) else ""))
        grids.append(g)
    if not grids:
        raise InvalidInputError(f"{src}: no label has a surface after the pre-filter; try sigma=0")
    if keep_density:
        pick = None if ijk_box is None else _density_leaves_in(volume, tout, ijk_box)
        grids.append(density_grid(volume, leaves=pick, mapping=dmap, air_below=air_below,
                                  transform=tout if density_on_surface else None))
    gmeta = {"source": src, "converter": "distmap.converters.scan"}
    if skipped:
        gmeta["skipped"] = ",".join(skipped)
    return GridSet(grids, metadata=gmeta)


def convert_file(path, *, voxel_size=None, half_width: float = 3.0, iso=None, label=None, sigma=None,
                 method=None, slab_memory=None, density=None, density_on_surface=None, air_below=None,
                 ijk_box=None) -> GridSet:
    """Read a scan (see :func:`read_volume`) and convert it with :func:`scan_to_sdf`.

    ``iso`` and ``label`` may be strings as a command line gives them
    (``"500"``, ``"auto"``, ``"3"``, ``"all"``). ``ijk_box`` and the method are
    checked before the volume is read.
    """
    if ijk_box is not None:
        check_ijk_box(ijk_box)
        reason = clip_refusal(method=method)
        if reason:
            raise InvalidInputError(f"{path}: {reason}")
    vol = read_volume(Path(path))
    if isinstance(label, str) and label.strip().lower() != "all":
        try:
            label = int(label)
        except ValueError as exc:
            raise InvalidInputError(f"{path}: label must be an int or 'all', got {label!r}") from exc
    return scan_to_sdf(vol, iso=iso, label=label, voxel_size=voxel_size, half_width=half_width,
                       method=Method.REINIT if method is None else method, sigma=sigma,
                       slab_memory=slab_memory, density=density, density_on_surface=bool(density_on_surface),
                       air_below=air_below, ijk_box=ijk_box)


def clip_refusal(*, method=None, **options) -> str | None:
    """Why a conversion with these options cannot convert one ``ijk_box``, or None.

    Only ``reinit`` works box by box; ``mc`` meshes and ``edt`` transforms the whole
    volume at once, so a box of it would not equal the whole conversion there.
    Other options do not matter.
    """
    m = Method.REINIT if method is None else _coerce_method(method)
    if m is Method.REINIT:
        return None
    return (f"method {m.value!r} works on the whole volume at once, so it cannot convert one index box "
            "(ijk_box); only method 'reinit' can")


def index_box(path, *, voxel_size=None, half_width: float = 3.0, volume: Volume | None = None):
    """The leaf-aligned output index box ``(lo, hi)`` (inclusive) of a whole conversion.

    Every leaf and tile of :func:`convert_file` with this voxel size (labels
    included, whose boxes lie inside) falls in it, so boxes that tile it split
    the conversion. The band half-width does not widen it: output voxels beyond
    the volume are never active.

    Parameters
    ----------
    path : path-like
        A scan (read with :func:`read_volume` unless ``volume`` is given).
    voxel_size : float, optional
        As :func:`scan_to_sdf`.
    half_width : float
        Accepted for a uniform signature; unused.
    volume : Volume, optional

    Returns
    -------
    lo, hi : (3,) int64
    """
    vol = read_volume(Path(path)) if volume is None else volume
    tout = output_transform(vol, None if voxel_size is None else check_voxel_size(voxel_size))
    lo, hi = _box_to_output(vol, tout, np.zeros(3, np.int64), np.array(vol.shape) - 1)
    return (lo // 8) * 8, -(-(hi + 1) // 8) * 8 - 1


def bounds(path) -> tuple[np.ndarray, np.ndarray]:
    """World bounds ``(lo, hi)`` of a scan: its volume's index box through its affine.

    What ``distmap batch`` divides by a resolution (the scan converter's record names it).
    """
    vol = read_volume(Path(path))
    n = np.array(vol.shape) - 1
    corners = np.array([[(n[d] if (c >> d) & 1 else 0) for d in range(3)] for c in range(8)], float)
    w = vol.transform.index_to_world(corners)
    return w.min(0), w.max(0)


def _density_leaves_in(volume: Volume, tout: Transform, ijk_box) -> np.ndarray:
    """Flags (one per density leaf, C order) of the leaves whose centre, in output
    index space and clamped into :func:`index_box`, lies in ``ijk_box``: boxes that
    tile the index box share the density leaves out, each to exactly one."""
    nb = -(-np.array(volume.shape) // LEAF_DIM)
    bidx = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    p = np.floor(tout.world_to_index(volume.transform.index_to_world(bidx * LEAF_DIM + 3.5)))
    w_lo, w_hi = index_box(None, volume=volume, voxel_size=tout.voxel_size)
    p = np.clip(p, w_lo, w_hi)
    lo, hi = ijk_box
    return np.all((p >= lo) & (p <= hi), axis=1).reshape(tuple(nb))
