"""Smooth a level set: mean, Gaussian, median or mean-curvature flow, re-distanced each pass.

:func:`filter` runs ``iterations`` passes of one filter over the band of a level set and
re-distances the result after each pass (:func:`distmap.levelset._redistance.redistance`),
so what comes out is the exact signed distance to the filtered zero set, over a complete
band, however far the filter moved it. It reports how far the zero set moved: the distance
from points on the input's zero set to the output's, and back, as the maximum and the RMS,
in world units and in voxels (:class:`FilterResult`).

The filters follow OpenVDB's ``tools::LevelSetFilter`` so the two can be compared voxel for
voxel; ``width`` is the kernel's radius in voxels (a ``2 * width + 1`` wide window):

* ``mean``: the box mean, as three separable 1-D passes (x, z, y, as OpenVDB orders them);
* ``gaussian``: four box means in a row, which approximate a Gaussian of variance
  ``4 * width * (width + 1) / 3`` voxels squared (Wells, "Efficient synthesis of Gaussian
  filters by cascaded uniform filters", IEEE TPAMI 8(2), 1986);
* ``median``: the median of the ``(2 * width + 1)**3`` window (Tukey's running median);
* ``curvature``: one explicit step of mean-curvature flow ``phi_t = H |grad phi|`` with
  ``H`` the mean of the principal curvatures and the time step ``voxel_size**2 / 3``
  (Osher and Sethian, "Fronts propagating with curvature-dependent speed", J. Comput.
  Phys. 79, 1988), second-order central differences; ``width`` is not used.

Differences from OpenVDB: where OpenVDB renormalises the band with a PDE after each pass
(``LevelSetTracker::track``), the band here is rebuilt exactly from the zero set; and the
band is widened first when the kernel would otherwise read clamped band-edge values into
the zero set (four Gaussian passes of width 1 reach four voxels, further than a three-voxel
band), so clamping never moves the surface.

The work is sparse: each leaf block is filtered with a halo read from its 26 neighbour
blocks (a leaf, or a constant block standing in for a tile or the background), never a
dense array of the bounding box. The mean, Gaussian and median passes and the Newton
projections of the movement report are compiled (:mod:`distmap.levelset._filter_native`,
``levelset/_cpp/filter.cpp``): the passes with the arithmetic of the NumPy they replaced,
the same numbers to the last bit; the projections take the world step in index space, the
same points to rounding. The curvature step stays in NumPy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_DIM, LEAF_OFFSETS, Grid, GridClass, block_keys
from distmap.levelset._io import with_history

__all__ = ["FilterMode", "FilterResult", "filter", "zero_set_samples", "zero_set_movement", "MAX_WIDTH"]

#: Largest kernel radius accepted, voxels (a median window of 17**3 voxels).
MAX_WIDTH = 8
#: Leaves gathered at once (bounds the halo arrays to tens of MiB).
_CHUNK_LEAVES = 1024


class FilterMode(StrEnum):
    """Which filter :func:`filter` runs (see the module docstring for each one's paper)."""

    MEAN = "mean"  #: box mean of the (2w+1)^3 window, separable
    GAUSSIAN = "gaussian"  #: four box means (Wells 1986)
    MEDIAN = "median"  #: median of the (2w+1)^3 window
    CURVATURE = "curvature"  #: mean-curvature flow step (Osher and Sethian 1988)


@dataclass(frozen=True)
class FilterResult:
    """What :func:`filter` produced and how far it moved the surface.

    Attributes
    ----------
    grid : Grid
        The filtered level set (exact signed distance to its zero set, complete band).
    mode : FilterMode
    width : int
        Kernel radius, voxels.
    iterations : int
    moved_max, moved_rms : float
        Largest and RMS distance between the input's and the output's zero sets, world
        units, over ``samples`` points on each (both directions).
    voxel_size : float
        The grid's voxel size, world units (divide by it for voxels).
    samples : int
        Zero-set points measured.
    seconds : float
        Wall time of the filter passes and re-distancing.
    """

    grid: Grid = field(repr=False)
    mode: FilterMode
    width: int
    iterations: int
    moved_max: float
    moved_rms: float
    voxel_size: float
    samples: int
    seconds: float

    @property
    def moved_max_voxels(self) -> float:
        return self.moved_max / self.voxel_size

    @property
    def moved_rms_voxels(self) -> float:
        return self.moved_rms / self.voxel_size

    def to_dict(self) -> dict:
        """JSON-friendly summary (what ``distmap filter --json`` prints)."""
        return {
            "grid": self.grid.name, "mode": self.mode.value, "width": self.width,
            "iterations": self.iterations, "voxel_size": self.voxel_size,
            "active_voxels": self.grid.active_voxels,
            "zero_set_moved": {
                "max": self.moved_max, "rms": self.moved_rms,
                "max_voxels": self.moved_max_voxels, "rms_voxels": self.moved_rms_voxels,
                "samples": self.samples,
            },
            "seconds": self.seconds,
        }


def filter(grid: Grid, *, mode: FilterMode | str, width: int = 1, iterations: int = 1,
           samples: int = 20_000, seed: int = 0) -> FilterResult:  # noqa: A001 - the command's name
    """Filter a level set and re-distance it after each pass.

    Parameters
    ----------
    grid : Grid
        A non-empty level set (negative inside, world units).
    mode : FilterMode or str
        ``mean``, ``gaussian``, ``median`` or ``curvature``.
    width : int
        Kernel radius in voxels, 1 to :data:`MAX_WIDTH` (OpenVDB's ``width``); not used by
        ``curvature``. Cost grows with ``width`` (the median's with ``width**3``).
    iterations : int
        Passes, each followed by an exact re-distancing; at least 1.
    samples : int
        Zero-set points on each side for the movement report (fewer: faster, coarser).
    seed : int
        Seed of the choice of those points.

    Returns
    -------
    FilterResult

    Raises
    ------
    InvalidInputError
        For an unknown mode, a width or iteration count out of range, a grid that is not a
        non-empty level set, non-uniform voxels with ``curvature``, or a filter that
        removes the whole surface.
    """
    mode = coerce_choice(FilterMode, mode, "mode")
    width = _check_int(width, "width", 1, MAX_WIDTH)
    iterations = _check_int(iterations, "iterations", 1, 10_000)
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"grid {grid.name!r} is a {grid.grid_class.value}, not a level set")
    if grid.active_voxels == 0 or grid.leaf_count == 0:
        raise InvalidInputError(f"grid {grid.name!r} has no active voxels")
    if mode is FilterMode.CURVATURE and not grid.transform.is_uniform:
        raise InvalidInputError("curvature flow needs cubic voxels; resample the grid first")
    from distmap.levelset._redistance import redistance

    t0 = time.perf_counter()
    hw = grid.half_width
    # The band must reach past the kernel's support around the zero set, or band-edge
    # clamping leaks into the surface: widen it (exactly) while filtering.
    reach = {FilterMode.MEAN: width, FilterMode.GAUSSIAN: 4 * width, FilterMode.MEDIAN: width,
             FilterMode.CURVATURE: 1}[mode]
    # (half_width is background / voxel_size, which float32 rounding leaves a hair off 3.)
    widen = reach + 2.0 > hw + 1e-3
    work_hw = reach + 2.0 if widen else hw
    # (the input is a level set: where its band holds distances, checked voxel by voxel,
    # the widened band keeps them without a solve)
    work = redistance(grid, half_width=work_hw, name=grid.name, assume_distance=True) if widen else grid
    start = work
    for it in range(iterations):
        field_ = _PASSES[mode](work, width)
        last = it == iterations - 1
        if not _crosses_zero(field_):
            raise InvalidInputError(
                f"{mode.value} filter pass {it + 1} removed the whole surface of grid {grid.name!r}")
        work = redistance(field_, half_width=hw if last else work_hw, name=grid.name)
    seconds = time.perf_counter() - t0
    out = work.replace(metadata=dict(grid.metadata))
    moved_max, moved_rms, n = zero_set_movement(start, out, samples=samples, seed=seed)
    out = with_history(out, "filter", mode=mode.value, width=width, iterations=iterations,
                       zero_set_moved_max=moved_max, zero_set_moved_rms=moved_rms)
    return FilterResult(out, mode, width, iterations, moved_max, moved_rms, grid.voxel_size, n, seconds)


# -- passes ------------------------------------------------------------------------------
class _Neighbours:
    """Each leaf's 27 neighbour blocks (itself included), for gathering halos.

    A block with no leaf is constant (a tile, or background with its sign): it is stood in
    for by a constant block of that value, so a halo is assembled from whole 8^3 blocks by
    one fancy index, with no per-voxel tree lookups.
    """

    def __init__(self, grid: Grid):
        o = grid.leaf_origins.astype(np.int64) >> 3
        off = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(27, 3)
        nb = (o[:, None, :] + off[None]).reshape(-1, 3)
        keys = block_keys(o)
        want = block_keys(nb)
        pos = np.searchsorted(keys, want).clip(0, max(len(keys) - 1, 0))
        found = keys[pos] == want
        idx = np.where(found, pos, -1)
        missing = ~found
        fill = grid.values_at_ijk(nb[missing] * LEAF_DIM)
        uniq, inv = np.unique(fill, return_inverse=True)
        idx[missing] = len(keys) + inv.reshape(-1)
        self.index = idx.reshape(-1, 3, 3, 3)
        #: (N + U, 8, 8, 8): the leaves' values, then one constant block per fill value;
        #: writable, so separable passes update the leaves in place.
        self.values = np.concatenate(
            [grid.leaf_values, np.broadcast_to(uniq[:, None, None, None], (len(uniq), 8, 8, 8))
             .astype(grid.dtype)])

    def tables(self, grid: Grid):
        """The compiled passes' arguments: the block table (N + U, 512), the neighbour
        blocks (N, 27) int64 and the active voxels (N, 512) uint8, C-contiguous."""
        n = self.index.shape[0]
        return (np.ascontiguousarray(self.values.reshape(-1, LEAF_DIM ** 3)),
                np.ascontiguousarray(self.index.reshape(n, 27), dtype=np.int64),
                np.ascontiguousarray(grid.leaf_active.reshape(n, LEAF_DIM ** 3)).view(np.uint8))

    def gather(self, sub: slice, lo, hi) -> np.ndarray:
        """Leaves ``sub``'s values with a halo of ``lo``/``hi`` voxels (at most 8) below and
        above along each axis: (n, 8 + lo[0] + hi[0], ...) float64."""
        sl = [slice(0 if lo[d] else 1, 3 if hi[d] else 2) for d in range(3)]
        idx = self.index[sub][:, sl[0], sl[1], sl[2]]
        n, a, b, c = idx.shape
        blocks = self.values[idx.reshape(-1)].reshape(n, a, b, c, 8, 8, 8)
        big = blocks.transpose(0, 1, 4, 2, 5, 3, 6).reshape(n, a * 8, b * 8, c * 8)
        cut = [slice((8 - lo[d]) if lo[d] else 0, (8 if lo[d] else 0) + 8 + hi[d]) for d in range(3)]
        return big[:, cut[0], cut[1], cut[2]].astype(np.float64)


def _with_values(grid: Grid, values: np.ndarray) -> Grid:
    """``grid`` with new values at its active voxels (inactive voxels keep theirs)."""
    v = np.where(grid.leaf_active, values, grid.leaf_values).astype(grid.dtype)
    return grid.replace(leaf_values=v)


def _box(grid: Grid, width: int, passes: int = 1) -> Grid:
    # Separable, in OpenVDB's order x, z, y; each 1-D pass reads the previous pass's values
    # in the neighbouring leaves (compiled: levelset/_cpp/filter.cpp).
    from distmap.levelset import _filter_native

    nb = _Neighbours(grid)
    new = _filter_native.box(*nb.tables(grid), int(width), int(passes))
    return grid.replace(leaf_values=new.reshape(grid.leaf_values.shape))


def _mean(grid: Grid, width: int) -> Grid:
    return _box(grid, width)


def _gaussian(grid: Grid, width: int) -> Grid:
    return _box(grid, width, passes=4)


def _median(grid: Grid, width: int) -> Grid:
    from distmap.levelset import _filter_native

    nb = _Neighbours(grid)
    new = _filter_native.median(*nb.tables(grid), int(width))
    return grid.replace(leaf_values=new.reshape(grid.leaf_values.shape))


def _curvature(grid: Grid, width: int) -> Grid:
    del width  # one explicit step, as OpenVDB's meanCurvature
    out = np.array(grid.leaf_values, dtype=np.float64)
    nb = _Neighbours(grid)
    for s in range(0, grid.leaf_count, _CHUNK_LEAVES):
        sub = slice(s, s + _CHUNK_LEAVES)
        p = nb.gather(sub, [1] * 3, [1] * 3)
        c = slice(1, -1)
        m = slice(0, -2)
        q = slice(2, None)

        def at(i, j, k):
            return p[:, i, j, k]

        f = at(c, c, c)
        # index-space central differences (values are world units)
        dx = 0.5 * (at(q, c, c) - at(m, c, c))
        dy = 0.5 * (at(c, q, c) - at(c, m, c))
        dz = 0.5 * (at(c, c, q) - at(c, c, m))
        dxx = at(q, c, c) - 2 * f + at(m, c, c)
        dyy = at(c, q, c) - 2 * f + at(c, m, c)
        dzz = at(c, c, q) - 2 * f + at(c, c, m)
        dxy = 0.25 * (at(q, q, c) - at(q, m, c) - at(m, q, c) + at(m, m, c))
        dxz = 0.25 * (at(q, c, q) - at(q, c, m) - at(m, c, q) + at(m, c, m))
        dyz = 0.25 * (at(c, q, q) - at(c, q, m) - at(c, m, q) + at(c, m, m))
        g2 = dx * dx + dy * dy + dz * dz
        alpha = (dx * dx * (dyy + dzz) + dy * dy * (dxx + dzz) + dz * dz * (dxx + dyy)
                 - 2.0 * (dx * dy * dxy + dx * dz * dxz + dy * dz * dyz))
        # H |grad phi| = alpha / (2 |grad phi|^2) in world units is alpha_i / (2 g2_i h^2)
        # with index-space differences; times dt = h^2 / 3 the step is alpha_i / (6 g2_i).
        with np.errstate(invalid="ignore", divide="ignore"):
            step_ = np.where(g2 > 0, alpha / (6.0 * g2), 0.0)
        o = out[sub]
        act = grid.leaf_active[sub]
        o[act] = (f + step_)[act]
        out[sub] = o
    return _with_values(grid, out)


_PASSES = {FilterMode.MEAN: _mean, FilterMode.GAUSSIAN: _gaussian, FilterMode.MEDIAN: _median,
           FilterMode.CURVATURE: _curvature}


def _crosses_zero(grid: Grid) -> bool:
    v = grid.leaf_values[grid.leaf_active]
    return bool(v.size) and bool((v < 0).any()) and bool((v > 0).any())


# -- zero-set movement -------------------------------------------------------------------
def zero_set_samples(grid: Grid, *, samples: int = 20_000, seed: int = 0) -> np.ndarray:
    """Points on a level set's trilinear zero set: (M, 3) float64 world points.

    Voxel centres within a voxel of the surface, projected onto it by Newton steps along
    the gradient (Chopp 2001); points that do not converge to a hundredth of a voxel are
    dropped. At most ``samples`` points, chosen with ``seed``.
    """
    h = grid.voxel_size
    # The active voxels within a voxel of the surface, in :meth:`Grid.active_ijk`'s order
    # (so the same ones are drawn), as flat indices: only the drawn ones become ijk.
    near = np.flatnonzero(grid.leaf_active.reshape(-1) & (np.abs(grid.leaf_values.reshape(-1)) < h))
    if len(near) > samples:
        near = near[np.random.default_rng(seed).choice(len(near), int(samples), replace=False)]
    leaf, off = np.divmod(near, LEAF_DIM ** 3)
    ijk = grid.leaf_origins[leaf] + LEAF_OFFSETS[off]
    from distmap.levelset import _filter_native

    # The world step p <- p - phi grad / |grad|^2 taken in index space, where it is
    # u <- u - phi W g / (g^T W g) with W = A^-1 A^-T (A the linear part): six of them per
    # point in one compiled pass (levelset/_cpp/filter.cpp ``project``).
    inv = grid.transform.inverse_matrix[:3, :3]
    w = np.ascontiguousarray(inv @ inv.T)
    uvw = _filter_native.project(ijk.astype(np.float64), w, 6, *grid.search_tables(), float(grid.background))
    p = grid.transform.index_to_world(uvw)
    ok = np.abs(grid.sample_trilinear(p)) < 0.01 * h
    return p[ok]


def zero_set_movement(before: Grid, after: Grid, *, samples: int = 20_000, seed: int = 0):
    """How far the zero set moved between two level sets.

    Both grids must hold distances near their zero sets (``after`` exactly, as
    :func:`filter` makes it): the distance from a point on one zero set to the other is
    read as ``|phi|`` of the other, trilinearly.

    Returns
    -------
    (max, rms, count) : (float, float, int)
        World units, over the points of both zero sets.
    """
    a = zero_set_samples(before, samples=samples, seed=seed)
    b = zero_set_samples(after, samples=samples, seed=seed)
    d = np.concatenate([np.abs(after.sample_trilinear(a)), np.abs(before.sample_trilinear(b))])
    if not d.size:
        return 0.0, 0.0, 0
    return float(d.max()), float(np.sqrt(np.mean(d * d))), int(d.size)


def _check_int(value, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidInputError(f"{name} must be an integer from {lo} to {hi}, got {value!r}")
    if not lo <= int(value) <= hi:
        raise InvalidInputError(f"{name} must be from {lo} to {hi}, got {value}")
    return int(value)
