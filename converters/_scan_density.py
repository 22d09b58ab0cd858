"""The ``density`` fog grid of a scan, and cutting dense output arrays into leaves.

:func:`density_grid` stores a scan's intensities as a fog volume beside its level set
(the patent's voxel of density plus distance, EP 0915434 Fig. 6B), on the scan's own
transform or resampled (trilinear) onto another; :func:`_blocks` and
:func:`_assemble` cut block-aligned dense arrays into the 8^3 leaves and inside tiles
every scan route returns.
"""


from __future__ import annotations

import math

import numpy as np

from distmap.converters._density import DensityKind, DensityMapping, parse_density
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, Grid, GridClass
from distmap.formats.transform import Transform
from distmap.formats.volumes import Volume
from distmap.progress import staged

__all__ = ["density_grid"]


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


def _box_to_output(volume: Volume, tout: Transform, in_lo, in_hi):
    """Output index range [lo, hi] (inclusive) whose voxel centres may lie in the input box."""
    corners = np.array([[(in_hi if (c >> d) & 1 else in_lo)[d] for d in range(3)] for c in range(8)], float)
    world = volume.transform.index_to_world(corners)
    ijk = tout.world_to_index(world)
    return np.floor(ijk.min(0) + 1e-9).astype(np.int64), np.ceil(ijk.max(0) - 1e-9).astype(np.int64)
