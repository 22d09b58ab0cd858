"""Level sets of a scan's iso-surface: sub-voxel re-initialisation, and the EDT and marching-cubes routes.

The default route (:func:`_reinit_level_set`) reconstructs the (pre-filtered) density
by a tricubic B-spline and gives every output voxel near the iso-surface its exact
distance to that surface by Chopp's closest-point iteration (Chopp 2001), in slabs,
keeping the raw surface where the filter moved it by more than the noise does
(:func:`_blend_fields`, :func:`surface_noise`). :func:`_edt_level_set` and
:func:`_mc_level_set` are the baselines. :func:`distmap.converters.scan.scan_to_sdf`
checks the inputs and calls these; its docstring describes the routes.
"""


from __future__ import annotations

import math

import numpy as np

from distmap.converters._kernels import scan as _k
from distmap.converters._scan_density import _assemble, _blocks, _box_to_output
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, Grid, GridClass

__all__ = ["surface_noise"]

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
                      slab_bytes, ijk_box=None, blend=None):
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
    limit = slab_bytes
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
