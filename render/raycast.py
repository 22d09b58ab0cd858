"""The reference renderer: sphere-traced level sets and the patent's volume ray caster.

Two modes, both with Blinn-Phong shading from any of the normal estimators of
:mod:`distmap.render.normals`:

* ``surface``: each ray finds the first zero crossing of the level set by sphere
  tracing, the distance being a safe step (Hart 1996; the distance-map acceleration
  of Zuiderveld and Sramek that the patent cites), refined by regula falsi inside the
  bracket. Empty space is crossed in one step from a proximity map of occupied cells
  (Cohen and Sheffer 1994).
* ``volume``: the patent's ``volRender.c`` (EP 0 915 434, S. Gibson 1997): colour and
  opacity from lookup tables on a density channel, shading from the gradient of the
  distance channel, the normal's magnitude from the distance, front-to-back
  compositing with early termination; with the listing's bugs fixed (opacity
  accumulates, ``1 - T``, where the listing adds transparencies; colours are weighted
  by opacity; the second trilinear weight uses ``dy``; ``mag = f() >= 0`` precedence;
  the transparency table, not the colour table; per-step opacity correction).

The kernels are in :mod:`distmap.render._kernels`; this module checks inputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from distmap._threads import get_num_threads
from distmap.errors import InvalidInputError
from distmap.formats.grid import TILE_SPANS, Grid, GridClass, as_gridset
from distmap.progress import stage
from distmap.render import _kernels as _k
from distmap.render.camera import Camera, Projection, frame_bbox, image_size
from distmap.render.normals import Estimator, _check_sigma, estimator_code, field_sign, grid_arrays

__all__ = [
    "Mode",
    "Classification",
    "Light",
    "Material",
    "SurfaceHits",
    "default_lights",
    "default_camera",
    "trace_surface",
    "render_grid",
    "render_turntable",
    "phong",
    "density_from_level_set",
    "default_luts",
]

#: Most cells a proximity map may have; coarser cells are used beyond it.
_MAX_PROX_CELLS = 1 << 22


def _coerce(enum, value, name):
    try:
        return enum(value)
    except ValueError:
        valid = ", ".join(e.value for e in enum)
        raise InvalidInputError(f"{name} must be one of {valid}, got {value!r}") from None


class Classification(StrEnum):
    """Where the volume ray caster applies its lookup tables."""

    #: interpolate the density, then look it up (Levoy's post-classification ordering is
    #: compared in Hege, Hoellerer and Stalling, "Volume rendering: mathematical models
    #: and algorithmic aspects", ZIB TR 93-07, 1993)
    POST = "post"
    #: look up the 8 neighbours, then interpolate colour and opacity (the listing)
    PRE = "pre"


class Mode(StrEnum):
    """Rendering mode."""

    SURFACE = "surface"  #: first zero crossing of a level set (or iso-surface of a density)
    VOLUME = "volume"  #: the patent's emission-absorption ray caster on a density channel


@dataclass(frozen=True)
class Light:
    """A directional light.

    Parameters
    ----------
    direction : (3,) float
        World vector pointing towards the light (normalised here).
    color : (3,) float
        RGB intensity.
    """

    direction: tuple = (0.0, 0.0, 1.0)
    color: tuple = (1.0, 1.0, 1.0)

    def __post_init__(self):
        d = np.asarray(self.direction, dtype=np.float64).reshape(-1)
        c = np.asarray(self.color, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.linalg.norm(d) > 0 or not np.all(np.isfinite(d)):
            raise InvalidInputError(f"light direction must be a non-zero 3-vector, got {self.direction!r}")
        if c.shape != (3,) or not np.all(np.isfinite(c)) or np.any(c < 0):
            raise InvalidInputError(f"light color must be 3 non-negative numbers, got {self.color!r}")
        object.__setattr__(self, "direction", tuple((d / np.linalg.norm(d)).tolist()))
        object.__setattr__(self, "color", tuple(c.tolist()))


@dataclass(frozen=True)
class Material:
    """Blinn-Phong material: ``ka c + sum_i L_i (kd (n.l_i) c + ks (n.h_i)^shininess)``.

    Parameters
    ----------
    color : (3,) float
        Base colour in [0, 1] (surface mode; in volume mode the colour table gives it).
    ka, kd, ks : float
        Ambient, diffuse and specular coefficients, >= 0.
    shininess : float
        Specular exponent, > 0.
    """

    color: tuple = (0.78, 0.80, 0.84)
    ka: float = 0.12
    kd: float = 0.75
    ks: float = 0.25
    shininess: float = 40.0

    def __post_init__(self):
        c = np.asarray(self.color, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)) or np.any(c < 0):
            raise InvalidInputError(f"material color must be 3 non-negative numbers, got {self.color!r}")
        object.__setattr__(self, "color", tuple(c.tolist()))
        for name in ("ka", "kd", "ks"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise InvalidInputError(f"{name} must be a non-negative number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        s = float(self.shininess)
        if not (np.isfinite(s) and s > 0):
            raise InvalidInputError(f"shininess must be positive, got {self.shininess!r}")
        object.__setattr__(self, "shininess", s)


def default_lights(camera: Camera) -> tuple[Light, ...]:
    """A key light above-left of the camera and a weaker fill light from just right of
    it, so every face turned towards the eye gets some diffuse light."""
    r, u, b = camera.right, camera.up, -camera.forward
    key = -0.45 * r + 0.55 * u + 1.0 * b
    fill = 0.25 * r - 0.1 * u + 1.0 * b
    return (Light(tuple(key), (0.8, 0.8, 0.8)), Light(tuple(fill), (0.35, 0.35, 0.37)))


def _light_arrays(lights) -> tuple[np.ndarray, np.ndarray]:
    lights = tuple(lights)
    for lt in lights:
        if not isinstance(lt, Light):
            raise InvalidInputError(f"lights must be Light objects, got {type(lt).__name__}")
    if not lights:
        return np.zeros((0, 3)), np.zeros((0, 3))
    d = np.ascontiguousarray([lt.direction for lt in lights], dtype=np.float64)
    c = np.ascontiguousarray([lt.color for lt in lights], dtype=np.float64)
    return d, c


def phong(normals, view, colors, *, lights, material: Material = Material()) -> np.ndarray:
    """Blinn-Phong colours (the patent's ``VisGetShadedColor`` plus an ambient term).

    Parameters
    ----------
    normals, view : (M, 3) array_like of float
        Unit normals and unit vectors towards the eye.
    colors : (M, 3) or (3,) array_like of float
        Base colours.
    lights : sequence of Light
    material : Material
        Coefficients (its colour is ignored here).

    Returns
    -------
    (M, 3) float64
        ``ka c + sum_i L_i (kd max(0, n.l_i) c + ks max(0, n.h_i)^s)``, the specular
        term only where ``n.l_i > 0``; ``h_i`` is the unit halfway vector
        (Blinn, "Models of light reflection for computer synthesized pictures",
        SIGGRAPH 1977).
    """
    n = np.ascontiguousarray(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    v = np.ascontiguousarray(np.broadcast_to(np.asarray(view, dtype=np.float64), n.shape))
    c = np.ascontiguousarray(np.broadcast_to(np.asarray(colors, dtype=np.float64), n.shape))
    ld, lc = _light_arrays(lights)
    return _k.shade_phong(n, v, c, ld, lc, material.ka, material.kd, material.ks, material.shininess)


# -- grid selection and set-up ----------------------------------------------------------
def _pick(grids_or_grid, density) -> tuple[Grid | None, Grid | None]:
    """(level set, density) from a Grid or GridSet."""
    if isinstance(grids_or_grid, Grid):
        g = grids_or_grid
        if density is not None and not isinstance(density, Grid):
            raise InvalidInputError("density must be a Grid when a single grid is given")
        if g.grid_class is GridClass.LEVEL_SET:
            return g, density
        return None, g if density is None else density
    gs = as_gridset(grids_or_grid)
    if not len(gs):
        raise InvalidInputError("no grids to render")
    surface = None
    try:
        surface = gs.surface
    except KeyError:
        surface = None
    if isinstance(density, Grid):
        dens = density
    elif density is not None:
        if density not in gs:
            raise InvalidInputError(f"no grid named {density!r} for the density; have {list(gs)}")
        dens = gs[density]
    elif "density" in gs:
        dens = gs["density"]
    else:
        dens = next((g for g in gs.grids if g.grid_class is GridClass.FOG_VOLUME), None)
        if dens is None and surface is None:
            dens = gs.grids[0]
    return surface, dens


def _content_box(grid: Grid, *, tiles: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """Index box (lo, hi) holding every leaf voxel (and non-background tile), or None."""
    los, his = [], []
    if grid.leaf_count:
        o = grid.leaf_origins.astype(np.int64)
        los.append(o.min(0))
        his.append(o.max(0) + 7)
    if tiles and grid.tile_count:
        sel = grid.tile_values != grid.background
        if sel.any():
            span = np.array([0, 8, 128, 4096], np.int64)[grid.tile_levels[sel]]
            o = grid.tile_origins[sel].astype(np.int64)
            los.append(o.min(0))
            his.append((o + span[:, None] - 1).max(0))
    if not los:
        return None
    return np.min(los, 0), np.max(his, 0)


#: Most blocks :func:`_crossing_blocks` examines; beyond it every leaf counts as occupied.
_MAX_SIGN_BLOCKS = 1 << 23

_OFFSETS = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]


def _crossing_blocks(grid: Grid, iso: float) -> np.ndarray | None:
    """Block coordinates (K, 3) int64 of every 8^3 block where ``value = iso`` may be
    crossed by a trilinear sample, or None if the grid is too large to examine.

    A block qualifies when its voxels take both sides of ``iso`` (a leaf with mixed
    signs) or when its side differs from that of any of its 26 neighbours (the
    crossing lies between them; a sign flip between two tiles is caught too). Every
    other block holds one side only and borders only blocks on the same side, and the
    2x2x2 stencil of a trilinear sample spans mutually adjacent blocks, so no sample
    whose stencil avoids the qualifying blocks can change side: they are what the
    proximity map must keep, and leaves that merely lie in the band are not.
    """
    if not grid.leaf_count:
        return np.zeros((0, 3), np.int64)
    b = grid.leaf_origins.astype(np.int64) >> 3
    lo = b.min(0) - 1
    ext = b.max(0) + 2 - lo
    if int(np.prod(ext)) > _MAX_SIGN_BLOCKS:
        return None
    v = grid.leaf_values.reshape(grid.leaf_count, -1)
    neg = v < iso
    any_neg = neg.any(1)
    all_neg = neg.all(1)
    mixed = any_neg & ~all_neg
    # Side of every block in the padded box: leaves by their values, other blocks by
    # their constant tile or background value (read at the block's first voxel).
    idx = np.stack(np.meshgrid(*[np.arange(int(e)) for e in ext], indexing="ij"), -1).reshape(-1, 3) + lo
    side = (grid.values_at_ijk(idx * 8) < iso).reshape(tuple(int(e) for e in ext))
    c = b - lo
    side[c[:, 0], c[:, 1], c[:, 2]] = all_neg
    occ = np.zeros(side.shape, dtype=bool)
    occ[c[:, 0], c[:, 1], c[:, 2]] = mixed
    pad = np.pad(side, 1, mode="edge")
    X, Y, Z = side.shape
    for a, bb, cc in _OFFSETS:
        occ |= pad[1 + a:1 + a + X, 1 + bb:1 + bb + Y, 1 + cc:1 + cc + Z] != side
    return np.argwhere(occ) + lo


def _proximity(grid: Grid, box, *, tiles: bool, crossing_iso: float | None = None):
    """Chessboard distance, in cells, from every cell to the nearest occupied one.

    A cell is occupied when it holds a leaf (or, with ``tiles``, part of a tile whose
    value is not the background); with ``crossing_iso``, only when it holds a block
    where that level may be crossed (:func:`_crossing_blocks`). Returns
    ``(prox (X, Y, Z) int32, lo (3,) float64, cell float)``.
    """
    lo, hi = box
    cell = 8
    while True:
        plo = (lo // cell) * cell - cell
        shape = (hi - plo) // cell + 2
        if int(np.prod(shape)) <= _MAX_PROX_CELLS:
            break
        cell *= 2
    mask = np.zeros(tuple(int(s) for s in shape), dtype=bool)
    blocks = None if crossing_iso is None else _crossing_blocks(grid, crossing_iso)
    if blocks is not None:
        c = (blocks * 8 - plo) // cell
        ok = np.all((c >= 0) & (c < shape), axis=1)
        c = c[ok]
        mask[c[:, 0], c[:, 1], c[:, 2]] = True
    elif grid.leaf_count:
        c = (grid.leaf_origins.astype(np.int64) - plo) // cell
        mask[c[:, 0], c[:, 1], c[:, 2]] = True
    if tiles and grid.tile_count and blocks is None:
        sel = grid.tile_values != grid.background
        for lev in (1, 2, 3):
            s = sel & (grid.tile_levels == lev)
            if not s.any():
                continue
            o = grid.tile_origins[s].astype(np.int64)
            span = TILE_SPANS[lev]
            if span <= cell:
                c = (o - plo) // cell
                mask[c[:, 0], c[:, 1], c[:, 2]] = True
            else:
                for a in o:
                    c0 = np.maximum((a - plo) // cell, 0)
                    c1 = np.minimum((a + span - 1 - plo) // cell + 1, shape)
                    mask[c0[0]:c1[0], c0[1]:c1[1], c0[2]:c1[2]] = True
    if not mask.any():
        # Nothing to find: one big skip everywhere.
        return np.full(mask.shape, np.iinfo(np.int32).max // (2 * cell), np.int32), plo.astype(np.float64), float(cell)
    prox = _k.chessboard_distance(mask)
    return np.ascontiguousarray(prox), plo.astype(np.float64), float(cell)


def _interleave(h: int, w: int) -> np.ndarray:
    """Ray order that deals image rows round-robin to the threads: the parallel loop
    splits its range into equal contiguous chunks, and objects fill the middle rows."""
    n = max(1, get_num_threads())
    rows = np.concatenate([np.arange(i, h, n) for i in range(n)])
    return (rows[:, None] * w + np.arange(w)[None, :]).reshape(-1)


def default_camera(grid: Grid, size=(512, 512), **kwargs) -> Camera:
    """A camera framing the grid's active bounding box (see :func:`frame_bbox`)."""
    bw = grid.bbox_world
    if bw is None:
        raise InvalidInputError(f"grid {grid.name!r} has no active voxels to frame")
    return frame_bbox(bw[0], bw[1], size=size, **kwargs)


@dataclass(frozen=True, eq=False)
class SurfaceHits:
    """Where the rays of an image meet a surface.

    Attributes
    ----------
    t : (H, W) float64
        World distance from the ray origin; NaN where the ray misses.
    points : (H, W, 3) float64
        World hit points (NaN for misses).
    normals : (H, W, 3) float64
        Unit outward normals by the chosen estimator (NaN for misses).
    view : (H, W, 3) float64
        Unit vectors from the hit towards the eye.
    steps : (H, W) int32
        Field samples taken per ray (a cost measure).
    """

    t: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    view: np.ndarray
    steps: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool."""
        return np.isfinite(self.t)


def _check_positive(value, name, *, upper=None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a positive number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0) or (upper is not None and v > upper):
        rng = f"(0, {upper}]" if upper is not None else "positive"
        raise InvalidInputError(f"{name} must be {rng}, got {value!r}")
    return v


def trace_surface(grid: Grid, camera: Camera, size=(512, 512), *, normals: Estimator | str = Estimator.CD2,
                  sigma: float = 1.0, isovalue: float | None = None, step_scale: float = 0.9,
                  relax: float = 1.6, min_step_voxels: float = 0.05, max_steps: int = 4096,
                  refine_iters: int = 12) -> SurfaceHits:
    """Cast one ray per pixel and find the first crossing of ``isovalue``.

    Parameters
    ----------
    grid : Grid
        A level set (distances in world units, negative inside) or another field; for
        other fields the step is fixed at ``min(0.5, ...)`` voxels since values are
        not distances.
    camera : Camera
    size : int or (width, height)
    normals : Estimator or str
        Estimator for the hit normals.
    sigma : float
        Width of the ``gaussian`` estimator, voxels.
    isovalue : float, optional
        Level to find; 0 for level sets, the middle of the value range otherwise.
    step_scale : float
        Fraction of the distance taken as a step, in (0, 1]; trilinear interpolation of
        a distance map can be slightly steeper than 1, so 0.9 by default.
    relax : float
        Over-relaxation of the sphere-tracing steps, in [1, 2); a relaxed step is kept
        only when the distance spheres at its two ends overlap (Keinert et al.,
        "Enhanced sphere tracing", 2014), so it never steps over a surface. 1 turns it
        off.
    min_step_voxels : float
        Smallest step, voxels (bounds the cost of grazing rays).
    max_steps : int
        Samples per ray before giving up (a miss).
    refine_iters : int
        Regula falsi iterations inside the bracket.

    Returns
    -------
    SurfaceHits

    Raises
    ------
    InvalidInputError
        For a wrong grid, camera or option.
    """
    if not isinstance(camera, Camera):
        raise InvalidInputError(f"camera must be a Camera, got {type(camera).__name__}")
    w, h = image_size(size)
    setup = _SurfaceSetup.make(grid, normals=normals, sigma=sigma, isovalue=isovalue, step_scale=step_scale,
                               relax=relax, min_step_voxels=min_step_voxels, max_steps=max_steps,
                               refine_iters=refine_iters)
    origins, dirs = camera.rays((w, h))
    m = origins.shape[0]
    t = np.full(m, np.nan)
    steps = np.zeros(m, np.int32)
    if setup.box is not None:
        order = _interleave(h, w)
        t_o, steps_o = _k.trace_surface(origins[order], dirs[order], *setup.trace_args())
        t[order] = t_o
        steps[order] = steps_o
    hit = np.isfinite(t)
    pts = np.full((m, 3), np.nan)
    pts[hit] = origins[hit] + t[hit, None] * dirs[hit]
    nrm = np.full((m, 3), np.nan)
    if hit.any():
        uvw = np.ascontiguousarray(grid.transform.world_to_index(pts[hit]))
        g = _k.gradient_points(uvw, setup.est, setup.sigma, *setup.arrays)
        g = grid.transform.gradient_to_world(g) * field_sign(grid)
        gn = np.linalg.norm(g, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm[hit] = np.where(gn > 0, g / gn, np.nan)
    view = -dirs
    return SurfaceHits(
        t.reshape(h, w), pts.reshape(h, w, 3), nrm.reshape(h, w, 3), view.reshape(h, w, 3),
        steps.reshape(h, w),
    )


@dataclass(frozen=True, eq=False)
class _SurfaceSetup:
    """Checked options and prepared arrays of a surface trace of one grid."""

    grid: Grid
    est: int
    sigma: float
    iso: float
    level_set: bool
    step_scale: float
    relax: float
    min_step: float
    max_steps: int
    refine_iters: int
    box: tuple | None
    arrays: tuple
    lo: np.ndarray
    hi: np.ndarray
    prox: np.ndarray
    plo: np.ndarray
    cell: float

    @classmethod
    def make(cls, grid, *, normals, sigma, isovalue, step_scale, relax, min_step_voxels, max_steps, refine_iters):
        if not isinstance(grid, Grid):
            raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
        est = estimator_code(normals)
        sigma = _check_sigma(sigma)
        step_scale = _check_positive(step_scale, "step_scale", upper=1.0)
        relax = float(relax) if isinstance(relax, (int, float)) else relax
        if not (isinstance(relax, float) and 1.0 <= relax < 2.0):
            raise InvalidInputError(f"relax must be in [1, 2), got {relax!r}")
        min_step = _check_positive(min_step_voxels, "min_step_voxels", upper=8.0)
        max_steps = int(max_steps)
        refine_iters = int(refine_iters)
        if max_steps < 1 or refine_iters < 0:
            raise InvalidInputError(f"max_steps must be >= 1 and refine_iters >= 0, got {max_steps}, {refine_iters}")
        level_set = grid.grid_class is GridClass.LEVEL_SET
        if isovalue is None:
            if level_set:
                iso = 0.0
            else:
                vr = grid.value_range
                iso = 0.5 * (vr[0] + vr[1]) if vr is not None else 0.5
        else:
            iso = float(isovalue)
            if not np.isfinite(iso):
                raise InvalidInputError(f"isovalue must be finite, got {isovalue!r}")
        box = _content_box(grid, tiles=not level_set)
        if box is None:
            arrays = grid_arrays(grid)
            lo = hi = plo = np.zeros(3)
            prox, cell = np.zeros((0, 0, 0), np.int32), 8.0
        else:
            arrays = grid_arrays(grid, table=True)
            lo = box[0].astype(np.float64) - 1.0
            hi = box[1].astype(np.float64) + 1.0
            prox, plo, cell = _proximity(grid, box, tiles=not level_set, crossing_iso=iso)
        return cls(grid, est, sigma, iso, level_set, step_scale, relax, min_step * grid.voxel_size, max_steps,
                   refine_iters, box, arrays, lo, hi, prox, plo, cell)

    def trace_args(self) -> tuple:
        """Arguments of the trace kernels after the rays."""
        vox = self.grid.voxel_size
        inv = np.ascontiguousarray(self.grid.transform.inverse_matrix[:3])
        return (inv, self.lo, self.hi, *self.arrays, self.iso, self.level_set, self.step_scale, self.relax,
                self.min_step, 0.5 * vox, self.max_steps, self.refine_iters, 1e-4 * vox,
                self.prox, self.plo, self.cell)


def _render_surface(grid, camera: Camera, w: int, h: int, *, normals, sigma, isovalue, lights, material,
                    background) -> np.ndarray:
    """Surface render in one fused kernel (rays, trace, normals and shading per pixel):
    the same result as :func:`trace_surface` followed by :func:`phong`; the finished
    (h, w, 3) float32 image over ``background`` ((3,) float64), or (h, w, 4) RGBA when it
    is None."""
    setup = _SurfaceSetup.make(grid, normals=normals, sigma=sigma, isovalue=isovalue, step_scale=0.9,
                               relax=1.6, min_step_voxels=0.05, max_steps=4096, refine_iters=12)
    if setup.box is None:
        if background is None:
            return np.zeros((h, w, 4), np.float32)
        return np.broadcast_to(background.astype(np.float32), (h, w, 3)).copy()
    ld, lc = _light_arrays(lights)
    persp = camera.projection is Projection.PERSPECTIVE
    out = _k.render_surface(
        camera.eye, camera.forward, camera.right, camera.up, persp, np.tan(np.radians(camera.fov_deg) / 2.0),
        camera.height / 2.0, w, h, _interleave(h, 1),
        *setup.trace_args(), setup.est, setup.sigma, field_sign(grid),
        np.ascontiguousarray(np.asarray(material.color, dtype=np.float64)), ld, lc,
        material.ka, material.kd, material.ks, material.shininess,
        np.zeros(0) if background is None else np.ascontiguousarray(background, dtype=np.float64),
    )
    return out


# -- volume mode helpers ----------------------------------------------------------------
def density_from_level_set(grid: Grid, *, name: str = "density") -> Grid:
    """A density in [0, 1] from a level set: ``clip(0.5 - phi / (2 background), 0, 1)``.

    0.5 on the surface, 1 deep inside, 0 outside the band, as the patent's Fig. 7(b)
    distance map (0.5 on the edge, 0 to 1 across it).
    """
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"grid {grid.name!r} is not a level set")
    bg = grid.background

    def f(v):
        return np.clip(0.5 - np.asarray(v, dtype=np.float64) / (2.0 * bg), 0.0, 1.0)

    return Grid(
        grid.leaf_origins, f(grid.leaf_values).astype(grid.dtype), grid.leaf_active,
        transform=grid.transform, background=0.0, grid_class=GridClass.FOG_VOLUME, name=name,
        tile_origins=grid.tile_origins, tile_levels=grid.tile_levels, tile_values=f(grid.tile_values),
        tile_active=grid.tile_active,
    )


def default_luts(n: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Colour (n, 3) and opacity (n,) tables over the normalised density [0, 1].

    Transparent below 0.4, nearly opaque within a voxel above 0.55 (opacity per voxel
    length), ivory that warms towards low densities.
    """
    u = np.linspace(0.0, 1.0, n)
    color = np.stack([0.93 + 0.0 * u, 0.80 + 0.08 * u, 0.66 + 0.16 * u], 1)
    opacity = np.clip((u - 0.4) / 0.15, 0.0, 1.0) * 0.95
    return np.ascontiguousarray(color), np.ascontiguousarray(opacity)


def _check_luts(color_lut, opacity_lut):
    if color_lut is None and opacity_lut is None:
        return default_luts()
    dc, do = default_luts()
    c = dc if color_lut is None else np.asarray(color_lut, dtype=np.float64)
    o = do if opacity_lut is None else np.asarray(opacity_lut, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 2:
        raise InvalidInputError(f"color_lut must be (n, 3) with n >= 2, got shape {c.shape}")
    if o.ndim != 1 or o.shape[0] != c.shape[0]:
        raise InvalidInputError(f"opacity_lut must be ({c.shape[0]},), got shape {o.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(o))) or o.min() < 0 or o.max() > 1:
        raise InvalidInputError("lookup tables must be finite and opacities in [0, 1]")
    return np.ascontiguousarray(c), np.ascontiguousarray(o)


def _render_volume(surface, dens, camera, w, h, *, est, sigma, lights, material, color_lut, opacity_lut,
                   lut_range, classification, step_voxels, max_opacity, surface_width_voxels, interior_only):
    if dens is None:
        dens = density_from_level_set(surface)
    clut, olut = _check_luts(color_lut, opacity_lut)
    if lut_range is None:
        vr = dens.value_range or (0.0, 1.0)
        lut_lo, lut_hi = min(0.0, vr[0]), max(vr[1], min(0.0, vr[0]) + 1e-12)
        if dens.grid_class is GridClass.FOG_VOLUME and vr[1] <= 1.0 and vr[0] >= 0.0:
            lut_lo, lut_hi = 0.0, 1.0
    else:
        lut_lo, lut_hi = (float(v) for v in lut_range)
        if not (np.isfinite(lut_lo) and np.isfinite(lut_hi) and lut_hi > lut_lo):
            raise InvalidInputError(f"lut_range must be (lo, hi) with hi > lo, got {lut_range!r}")
    step_voxels = _check_positive(step_voxels, "step_voxels", upper=8.0)
    max_opacity = _check_positive(max_opacity, "max_opacity", upper=1.0)
    sw = _check_positive(surface_width_voxels, "surface_width_voxels")
    origins, dirs = camera.rays((w, h))
    m = origins.shape[0]
    box = _content_box(dens, tiles=True)
    if box is None:
        return np.zeros((m, 4))
    # Ray interval against the density's index box, in world t.
    inv = np.ascontiguousarray(dens.transform.inverse_matrix[:3])
    oi = origins @ inv[:, :3].T + inv[:, 3]
    di = dirs @ inv[:, :3].T
    lo = box[0] - 1.0
    hi = box[1] + 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo - oi) / di
        tb = (hi - oi) / di
    tmin = np.where(di == 0, np.where((oi >= lo) & (oi <= hi), -np.inf, np.inf), np.minimum(ta, tb))
    tmax = np.where(di == 0, np.where((oi >= lo) & (oi <= hi), np.inf, -np.inf), np.maximum(ta, tb))
    t_near = np.maximum(tmin.max(1), 0.0)
    t_far = tmax.min(1)
    vox = dens.voxel_size
    step = step_voxels * vox
    lut_scale = 1.0 / (lut_hi - lut_lo)
    # Skip empty space only where the background is transparent.
    _, _, _, bg_alpha = _k._classify(dens.background, lut_lo, lut_scale, clut, olut)
    if bg_alpha <= 0.0:
        prox, plo, cell = _proximity(dens, box, tiles=True)
    else:
        prox, plo, cell = np.zeros((0, 0, 0), np.int32), np.zeros(3), 8.0
    has_distance = surface is not None
    sgrid = surface if has_distance else dens
    sinv = np.ascontiguousarray(sgrid.transform.inverse_matrix[:3])
    ld, lc = _light_arrays(lights)
    sw_world = sw * sgrid.voxel_size
    return _k.composite_volume(
        origins, dirs, t_near, t_far, inv, *grid_arrays(dens, table=True), sinv,
        *grid_arrays(sgrid, table=True), has_distance,
        float(lut_lo), float(lut_scale), clut, olut, classification is Classification.PRE, step, step_voxels, max_opacity, est, sigma, ld, lc,
        material.ka, material.kd, material.ks, material.shininess, sw_world, bool(interior_only and has_distance),
        prox, plo, cell,
    )


def _coerce_mode(mode) -> Mode:
    try:
        return Mode(mode)
    except ValueError:
        valid = ", ".join(m.value for m in Mode)
        raise InvalidInputError(f"mode must be one of {valid}, got {mode!r}") from None


def render_grid(grids_or_grid, *, size=(512, 512), mode: Mode | str | None = None,
                normals: Estimator | str = Estimator.CD2, camera: Camera | None = None,
                lights=None, material: Material | None = None, background=(0.11, 0.11, 0.13),
                projection: Projection | str = Projection.PERSPECTIVE, sigma: float = 1.0,
                isovalue: float | None = None, density=None, color_lut=None, opacity_lut=None,
                lut_range=None, classification: Classification | str = Classification.POST, step_voxels: float = 0.5, max_opacity: float = 0.999,
                surface_width_voxels: float = 2.0, interior_only: bool = True) -> np.ndarray:
    """Render a grid (or a set of grids) to an image.

    Parameters
    ----------
    grids_or_grid : Grid or GridSet
        A level set, a density, or a set holding a ``surface`` level set and
        optionally a ``density`` channel (the patent's two-field voxel, Fig. 6B).
    size : int or (width, height)
        Image size in pixels.
    mode : Mode or str, optional
        ``surface`` (default when there is a level set) or ``volume`` (default for a
        density alone).
    normals : Estimator or str
        ``cd2`` (the patent), ``cd4``, ``bspline``, ``sobel`` or ``gaussian``.
    camera : Camera, optional
        Default: :func:`default_camera` framing the rendered grid's active box.
    lights : sequence of Light, optional
        Default: :func:`default_lights` of the camera. An empty sequence gives
        unshaded colours (volume) or ambient only (surface).
    material : Material, optional
    background : (3,) float or None
        Colour behind the object; None returns RGBA with the coverage in alpha.
    projection : Projection or str
        Used only for the default camera.
    sigma : float
        Width of the ``gaussian`` estimator, voxels.
    isovalue : float, optional
        Surface mode: the level to render (0 for level sets).
    density : str or Grid, optional
        Volume mode: the density channel (by name in a set); default the grid named
        ``density``, else the first fog volume, else one derived from the level set by
        :func:`density_from_level_set`.
    color_lut, opacity_lut : array_like, optional
        Volume mode: (n, 3) colours and (n,) opacities per voxel length over
        ``lut_range``; default :func:`default_luts`.
    lut_range : (2,) float, optional
        Density values mapped to the first and last table entries (default [0, 1] for
        densities in it, else the value range).
    classification : Classification or str
        Volume mode: ``post`` (interpolate, then look up; default) or ``pre`` (look up
        the 8 neighbours, then interpolate, as the patent's listing does).
    step_voxels : float
        Volume mode sample spacing, voxels. Cost is proportional to 1 / step.
    max_opacity : float
        Volume mode early termination threshold (the listing's 0.999).
    surface_width_voxels : float
        Volume mode: distance over which the normal's magnitude falls from 1 to 0.
    interior_only : bool
        Volume mode with a level set: composite only samples inside (``phi <= 0``), as
        the listing does.

    Returns
    -------
    (H, W, 3) or (H, W, 4) float32
        Colours in [0, 1] (unclipped above 1 where lights add up); RGBA with
        premultiplied colour when ``background`` is None.

    Raises
    ------
    InvalidInputError
        For invalid grids or options.
    """
    w, h = image_size(size)
    est = estimator_code(normals)
    sigma = _check_sigma(sigma)
    material = Material() if material is None else material
    if not isinstance(material, Material):
        raise InvalidInputError(f"material must be a Material, got {type(material).__name__}")
    bgc = None
    if background is not None:
        bgc = np.asarray(background, dtype=np.float64).reshape(-1)
        if bgc.shape != (3,) or not np.all(np.isfinite(bgc)):
            raise InvalidInputError(f"background must be 3 numbers or None, got {background!r}")
    surface, dens = _pick(grids_or_grid, density)
    if mode is None:
        mode = Mode.SURFACE if surface is not None else Mode.VOLUME
    mode = _coerce_mode(mode)
    target = surface if mode is Mode.SURFACE else (dens if dens is not None else surface)
    if target is None:
        target = dens if mode is Mode.SURFACE else surface
    if camera is None:
        camera = default_camera(target, (w, h), projection=projection)
    elif not isinstance(camera, Camera):
        raise InvalidInputError(f"camera must be a Camera, got {type(camera).__name__}")
    lights = default_lights(camera) if lights is None else tuple(lights)
    _light_arrays(lights)

    with stage(f"render: {mode.value}, {w}x{h} pixels"):
        if mode is Mode.SURFACE:
            # composited over the background in the kernel, as below
            return _render_surface(target, camera, w, h, normals=normals, sigma=sigma, isovalue=isovalue,
                                   lights=lights, material=material, background=bgc)
        else:
            rgba = _render_volume(
                surface, dens, camera, w, h, est=est, sigma=sigma, lights=lights, material=material,
                color_lut=color_lut, opacity_lut=opacity_lut, lut_range=lut_range,
                classification=_coerce(Classification, classification, "classification"),
                step_voxels=step_voxels, max_opacity=max_opacity, surface_width_voxels=surface_width_voxels,
                interior_only=interior_only,
            )
    rgba = rgba.reshape(h, w, 4)
    if bgc is None:
        return rgba.astype(np.float32)
    out = rgba[..., :3] + (1.0 - rgba[..., 3:4]) * bgc
    return out.astype(np.float32)


def render_turntable(grids_or_grid, frames: int = 12, *, size=(512, 512), elevation_deg: float = 20.0,
                     up=(0.0, 1.0, 0.0), projection: Projection | str = Projection.PERSPECTIVE,
                     **kwargs) -> list[np.ndarray]:
    """Images of the grid from ``frames`` cameras circling it about ``up``.

    The cameras frame the rendered grid's active box (:func:`turntable`); other keyword
    arguments go to :func:`render_grid` (the default lights follow each camera).

    Returns
    -------
    list of (H, W, 3|4) float32
    """
    from distmap.render.camera import turntable

    if "camera" in kwargs:
        raise InvalidInputError("render_turntable places its own cameras; do not pass camera")
    surface, dens = _pick(grids_or_grid, kwargs.get("density"))
    mode = _coerce_mode(kwargs.get("mode") or (Mode.SURFACE if surface is not None else Mode.VOLUME))
    target = surface if (mode is Mode.SURFACE and surface is not None) else (dens if dens is not None else surface)
    bw = target.bbox_world
    if bw is None:
        raise InvalidInputError(f"grid {target.name!r} has no active voxels to frame")
    cams = turntable(bw[0], bw[1], frames, size=size, elevation_deg=elevation_deg, up=up, projection=projection)
    return [render_grid(grids_or_grid, size=size, camera=c, **kwargs) for c in cams]
