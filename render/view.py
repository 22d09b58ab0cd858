"""A self-contained interactive viewer: a WebGL2 ray-marcher over a brick atlas of the band.

:func:`write_view_html` writes one HTML file that needs no network and no server: the
viewer's JavaScript and GLSL (package data in :mod:`distmap.render.viewer`, read with
:mod:`importlib.resources`) and the grid are inlined. The grid travels as a brick atlas
in the manner of NanoVDB (Museth, "NanoVDB: A GPU-friendly and portable VDB data
structure for real-time rendering and simulation", SIGGRAPH Talks 2021): every 8^3
leaf becomes a 9^3 brick (the leaf and a one-voxel apron from its neighbours, so the
GPU's trilinear filter never reads across bricks) in one 3D texture of half floats,
and a 3D index texture over the leaf cells holds each cell's brick, or, for a cell with
no leaf, its side of the surface and its chessboard distance in cells to the nearest
leaf (the proximity map of Cohen and Sheffer 1994, for skipping empty space).

The fragment shader sphere-traces level sets (Hart 1996) with the reference renderer's
camera (:func:`distmap.render.camera.frame_bbox`), lights
(:func:`distmap.render.raycast.default_lights`), material and Blinn-Phong shading, and
composites density grids through the patent's colour and opacity tables
(:func:`distmap.render.raycast.default_luts`; EP 0 915 434). Opened in a window of
W x H pixels, the canvas fills the window and starts from the camera
``distmap render GRID --size W`` uses when W = H.

:func:`error_viewer_html` adds layers of angular normal error per estimator (each atlas
voxel near the surface is projected onto the surface, and the estimated normal there is
compared with the truth's), the worst 1% of the evaluation's samples as pickable
points, and a comparison mode: two grids side by side with a shared camera and a
difference view.

Size: the HTML stays under ``size_limit_bytes`` (default :data:`SIZE_LIMIT_BYTES`,
50 MiB, which holds about 2 million active voxels at full resolution); a grid that does
not fit is downsampled by a power-of-two stride, and the voxel size shown is stated in
the viewer.
"""

from __future__ import annotations

import base64
import html
import importlib.resources
import json
import logging
import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.atomic import atomic_path
from distmap.formats.grid import Grid, GridClass, as_gridset
from distmap.render.camera import DEFAULT_VIEW
from distmap.render.raycast import Material, default_luts, density_from_level_set

__all__ = [
    "SIZE_LIMIT_BYTES",
    "ViewMode",
    "PackedField",
    "pack_field",
    "view_html",
    "write_view_html",
    "error_viewer_html",
    "write_error_viewer_html",
]

logger = logging.getLogger(__name__)

#: Default ceiling on the HTML file (bytes): 2 million active voxels fit at full resolution.
SIZE_LIMIT_BYTES = 50 * 2**20

#: Brick edge in the atlas: a leaf's 8 voxels plus the first voxel of the next leaf.
BRICK = 9

#: Estimators that get an error layer.
ERROR_ESTIMATORS = ("cd2", "cd4", "bspline")

#: Share of the evaluation's samples marked as the worst.
WORST_FRACTION = 0.01

#: Atlas voxels nearer the surface than this (voxels) get an error value; the 2x2x2
#: stencil of any surface point has its corners within sqrt(3) voxels of it.
_ERROR_BAND_VOXELS = 2.0

#: Reference renderer settings the viewer copies (``distmap render`` defaults).
_BACKGROUND = (0.11, 0.11, 0.13)
_FOV_DEG = 30.0
_MARGIN = 1.05

_JS_FILES = ("camera.js", "viewer.js")
_SHADERS = {"quad-vert": "quad.vert.glsl", "march-frag": "march.frag.glsl",
            "points-vert": "points.vert.glsl", "points-frag": "points.frag.glsl"}


class ViewMode(StrEnum):
    """What the viewer draws."""

    SURFACE = "surface"  #: the zero crossing of a level set (or the mid iso-surface of a density)
    VOLUME = "volume"  #: the patent's emission-absorption compositing with its lookup tables


def _resource(name: str) -> str:
    return importlib.resources.files("distmap.render.viewer").joinpath(name).read_text(encoding="utf-8")


# -- packing --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PackedField:
    """A grid as the viewer's brick atlas.

    Attributes
    ----------
    stride : int
        Original voxels per packed voxel along each axis (1: full resolution).
    matrix : (4, 4) float64
        Packed index to world.
    cell_lo : (3,) int64
        Leaf-cell coordinate of index texel (0, 0, 0).
    index : (Z, Y, X, 4) uint8
        Per leaf cell (x fastest, as WebGL uploads): brick coordinates in the atlas and
        a flag, 0 for a brick, else ``prox | 128 * inside`` with ``prox`` in 1..127 the
        chessboard distance in cells to the nearest brick.
    atlas : (AZ, AY, AX) float16
        Values divided by ``scale``.
    scale, outside, inside : float
        Stored value times ``scale`` is the field value; the values of empty cells.
    bricks : int
        Bricks in the atlas.
    ijk : (AZ, AY, AX, 3) int64, not serialised
        Original index of every atlas texel (for error layers).
    """

    stride: int
    matrix: np.ndarray
    cell_lo: np.ndarray
    index: np.ndarray
    atlas: np.ndarray
    scale: float
    outside: float
    inside: float
    bricks: int
    ijk: np.ndarray = field(repr=False)

    @property
    def nbytes(self) -> int:
        """Bytes of the textures (before base64)."""
        return int(self.index.nbytes + self.atlas.nbytes)


def _packed_cells(grid: Grid, stride: int) -> np.ndarray:
    """Unique leaf cells (K, 3) int64 of the packed lattice that hold original leaves."""
    o = grid.leaf_origins.astype(np.int64)
    return np.unique(np.floor_divide(np.floor_divide(o, stride), 8), axis=0)


def _atlas_layout(n: int) -> tuple[int, int, int]:
    """Bricks along x, y, z of an atlas of ``n`` bricks, near a cube (WebGL2 promises 3D
    textures of 256 texels per side: 28 bricks, 21952 in all; larger atlases need a
    GPU that allows them, which the viewer checks)."""
    bx = max(1, math.ceil(n ** (1.0 / 3.0)))
    by = max(1, math.ceil(math.sqrt(n / bx)))
    bz = max(1, math.ceil(n / (bx * by)))
    return bx, by, bz


def pack_field(grid: Grid, *, stride: int = 1) -> PackedField:
    """Pack a grid's leaves into a brick atlas, optionally downsampled.

    Parameters
    ----------
    grid : Grid
        With at least one leaf.
    stride : int
        A power of two: the packed voxel ``q`` is the original voxel ``stride * q``
        (point sampling; a level set stays a distance field, in world units).

    Returns
    -------
    PackedField

    Raises
    ------
    InvalidInputError
        For a grid with no leaves or a stride that is not a power of two.
    """
    if not isinstance(grid, Grid):
        raise InvalidInputError(f"grid must be a Grid, got {type(grid).__name__}")
    if not grid.leaf_count:
        raise InvalidInputError(f"grid {grid.name!r} has no leaf voxels to view")
    stride = int(stride)
    if stride < 1 or stride & (stride - 1):
        raise InvalidInputError(f"stride must be a power of two, got {stride}")
    from scipy.ndimage import distance_transform_cdt

    level_set = grid.grid_class is GridClass.LEVEL_SET
    cells = _packed_cells(grid, stride)
    n = len(cells)
    bx, by, bz = _atlas_layout(n)
    # Index texture over the cells, with one empty cell of margin on every side.
    cell_lo = cells.min(0) - 1
    dims = cells.max(0) + 2 - cell_lo + 1
    occupied = np.zeros(tuple(int(d) for d in dims), dtype=bool)
    c = cells - cell_lo
    occupied[c[:, 0], c[:, 1], c[:, 2]] = True
    prox = np.clip(distance_transform_cdt(~occupied, metric="chessboard"), 1, 127).astype(np.uint8)
    # Side of every empty cell from the original value at its first voxel.
    allc = np.stack(np.meshgrid(*[np.arange(int(d)) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    first = (allc + cell_lo) * 8 * stride
    if level_set:
        scale = float(grid.background)
        outside, inside = float(grid.background), -float(grid.background)
        is_inside = grid.values_at_ijk(first) < 0.0
    else:
        vr = grid.value_range or (0.0, 1.0)
        scale = max(abs(vr[0]), abs(vr[1]), abs(float(grid.background)), 1e-30)
        outside = float(grid.background)
        tv = grid.tile_values[grid.tile_values != grid.background] if grid.tile_count else np.zeros(0)
        inside = float(np.median(tv)) if tv.size else float(vr[1])
        v = grid.values_at_ijk(first)
        is_inside = np.abs(v - inside) < np.abs(v - outside)
    index = np.zeros(tuple(int(d) for d in dims) + (4,), dtype=np.uint8)
    index[..., 3] = prox | (is_inside.reshape(occupied.shape).astype(np.uint8) << 7)
    slot = np.arange(n)
    sx, sy, sz = slot % bx, (slot // bx) % by, slot // (bx * by)
    index[c[:, 0], c[:, 1], c[:, 2], 0] = sx
    index[c[:, 0], c[:, 1], c[:, 2], 1] = sy
    index[c[:, 0], c[:, 1], c[:, 2], 2] = sz
    index[c[:, 0], c[:, 1], c[:, 2], 3] = 0
    # Atlas texels: brick b's texel (a, b, c) is packed voxel cell * 8 + (a, b, c).
    r = np.arange(BRICK)
    local = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(1, -1, 3)  # (1, 729, 3) as (i, j, k)
    q = cells[:, None, :] * 8 + local  # (n, 729, 3)
    ijk = q * stride
    vals = grid.values_at_ijk(ijk.reshape(-1, 3)).reshape(n, BRICK, BRICK, BRICK) / scale
    atlas = np.zeros((bz * BRICK, by * BRICK, bx * BRICK), dtype=np.float16)
    ijk_atlas = np.zeros(atlas.shape + (3,), dtype=np.int64)
    ijk = ijk.reshape(n, BRICK, BRICK, BRICK, 3)
    for b in range(n):
        z0, y0, x0 = sz[b] * BRICK, sy[b] * BRICK, sx[b] * BRICK
        # atlas is (z, y, x); the brick is (i, j, k) = (x, y, z): transpose.
        atlas[z0:z0 + BRICK, y0:y0 + BRICK, x0:x0 + BRICK] = vals[b].transpose(2, 1, 0)
        ijk_atlas[z0:z0 + BRICK, y0:y0 + BRICK, x0:x0 + BRICK] = ijk[b].transpose(2, 1, 0, 3)
    m = grid.transform.matrix @ np.diag([stride, stride, stride, 1.0])
    return PackedField(stride, m, cell_lo, np.ascontiguousarray(index.transpose(2, 1, 0, 3)), atlas, scale,
                       outside, inside, n, ijk_atlas)


#: Bytes kept for the page, its scripts and the scene description.
_OVERHEAD_BYTES = 256 * 1024


def _packed_bytes(grid: Grid, stride: int, bytes_per_texel: int) -> int:
    """Base64 bytes of the atlas (``bytes_per_texel`` per texel) and the index texture."""
    cells = _packed_cells(grid, stride)
    index = int(np.prod(cells.max(0) - cells.min(0) + 4)) * 4
    return (len(cells) * BRICK**3 * bytes_per_texel + index) * 4 // 3


def _choose_stride(grid: Grid, budget: int, bytes_per_texel: int) -> int:
    """Smallest power-of-two stride whose textures (base64) fit ``budget`` bytes."""
    stride = 1
    while True:
        if _packed_bytes(grid, stride, bytes_per_texel) <= budget:
            return stride
        if stride >= 64:
            raise ResourceLimitError(f"grid {grid.name!r} does not fit {budget} bytes even at stride {stride}")
        stride *= 2


# -- serialising ----------------------------------------------------------------------
class _Blobs:
    """Binary arrays as base64 ``<script>`` blocks, referred to by id."""

    def __init__(self):
        self.parts: list[str] = []

    def add(self, array: np.ndarray) -> dict:
        i = len(self.parts)
        a = np.ascontiguousarray(array)
        b64 = base64.b64encode(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()).decode("ascii")
        self.parts.append(f'<script type="application/octet-stream" id="distmap-blob-{i}">{b64}</script>')
        return {"blob": i, "dtype": a.dtype.name, "shape": list(a.shape)}


def _field_json(p: PackedField, blobs: _Blobs, *, grid: Grid, mode: ViewMode) -> dict:
    inv = np.linalg.inv(p.matrix)
    dims = np.array(p.index.shape[:3][::-1])  # (X, Y, Z) cells
    # The leaves' cells run from cell_lo + 1 to cell_lo + dims - 3 (margins of 1 and 2).
    box_lo = (p.cell_lo + 1) * 8 - 1.0
    box_hi = (p.cell_lo + dims - 2) * 8 + 1.0
    level_set = grid.grid_class is GridClass.LEVEL_SET
    d = {
        "index": blobs.add(p.index), "atlas": blobs.add(p.atlas.view(np.uint16)),
        "cells": dims.tolist(), "cell_lo": p.cell_lo.tolist(),
        "atlas_size": [p.atlas.shape[2], p.atlas.shape[1], p.atlas.shape[0]],
        "scale": p.scale, "outside": p.outside, "inside": p.inside,
        "world_to_index": inv[:3].tolist(), "index_to_world": p.matrix[:3].tolist(),
        "box_lo": box_lo.tolist(), "box_hi": box_hi.tolist(),
        "voxel_size": float(np.cbrt(abs(np.linalg.det(p.matrix[:3, :3])))),
        "original_voxel_size": float(grid.voxel_size), "stride": p.stride,
        "level_set": level_set, "sign": 1.0 if level_set else -1.0, "mode": mode.value,
        "iso": 0.0, "bricks": p.bricks, "active_voxels": int(grid.active_voxels), "name": grid.name,
    }
    if not level_set:
        vr = grid.value_range or (0.0, 1.0)
        d["iso"] = 0.5 * (vr[0] + vr[1])
        lo, hi = min(0.0, vr[0]), max(vr[1], min(0.0, vr[0]) + 1e-12)
        if vr[0] >= 0.0 and vr[1] <= 1.0:
            lo, hi = 0.0, 1.0
        color, opacity = default_luts()
        d["lut"] = np.concatenate([color, opacity[:, None]], 1).ravel().tolist()
        d["lut_lo"], d["lut_scale"] = lo, 1.0 / (hi - lo)
    return d


def _json_script(obj) -> str:
    text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    # Nothing in the data may close the script element.
    text = text.replace("<", "\\u003c")
    return f'<script type="application/json" id="distmap-scene">{text}</script>'


def _assemble(scene: dict, blobs: _Blobs, *, title: str) -> str:
    page = _resource("viewer.html")
    shaders = "".join(f'<script type="x-shader" id="{sid}">{_resource(name)}</script>'
                      for sid, name in _SHADERS.items())
    scripts = "".join(f"<script>{_resource(name)}</script>" for name in _JS_FILES)
    for token, value in (("<!--DISTMAP_TITLE-->", html.escape(title)),
                         ("<!--DISTMAP_DATA-->", _json_script(scene) + "".join(blobs.parts) + shaders),
                         ("<!--DISTMAP_SCRIPTS-->", scripts)):
        page = page.replace(token, value)
    return page


def _material_json() -> dict:
    m = Material()
    return {"color": list(m.color), "ka": m.ka, "kd": m.kd, "ks": m.ks, "shininess": m.shininess}


def _scene(panes: list[dict], frame_grid: Grid, *, layers: list[dict], colorbar: dict | None, notes: list[str]) -> dict:
    bw = frame_grid.bbox_world
    return {
        "version": 1, "panes": panes, "layers": layers, "colorbar": colorbar, "notes": notes,
        "camera": {"lo": np.asarray(bw[0]).tolist(), "hi": np.asarray(bw[1]).tolist(), "view": list(DEFAULT_VIEW),
                   "up": [0.0, 1.0, 0.0], "fov_deg": _FOV_DEG, "margin": _MARGIN},
        "material": _material_json(), "background": list(_BACKGROUND),
    }


def _pick_grid(grids_or_grid, mode) -> tuple[Grid, ViewMode]:
    if isinstance(grids_or_grid, Grid):
        g = grids_or_grid
    else:
        gs = as_gridset(grids_or_grid)
        if not len(gs):
            raise InvalidInputError("no grids to view")
        try:
            g = gs.surface
        except KeyError:
            g = gs["density"] if "density" in gs else next(
                (x for x in gs.grids if x.grid_class is GridClass.FOG_VOLUME), gs.grids[0])
    if mode is None:
        mode = ViewMode.SURFACE if g.grid_class is GridClass.LEVEL_SET else ViewMode.VOLUME
    mode = coerce_choice(ViewMode, mode, "mode")
    if g.bbox_world is None or not g.leaf_count:
        raise InvalidInputError(f"grid {g.name!r} has no active voxels to view")
    if mode is ViewMode.VOLUME and g.grid_class is GridClass.LEVEL_SET:
        g = density_from_level_set(g)
    return g, mode


def _check_limit(size_limit_bytes) -> int:
    try:
        lim = int(size_limit_bytes)
    except (TypeError, ValueError):
        raise InvalidInputError(f"size_limit_bytes must be an integer, got {size_limit_bytes!r}") from None
    if lim < 2**20:
        raise InvalidInputError(f"size_limit_bytes must be at least 1 MiB, got {lim}")
    return lim


def _stride_note(p: PackedField, grid: Grid, limit: int) -> list[str]:
    if p.stride == 1:
        return []
    return [f"Downsampled {p.stride}x to stay under {limit / 2**20:.0f} MiB: voxel size "
            f"{grid.voxel_size * p.stride:.6g} (the grid's is {grid.voxel_size:.6g})."]


def view_html(grids_or_grid, *, mode: ViewMode | str | None = None, title: str | None = None,
              size_limit_bytes: int = SIZE_LIMIT_BYTES) -> str:
    """The viewer of one grid as an HTML string (see :func:`write_view_html`)."""
    lim = _check_limit(size_limit_bytes)
    g, mode = _pick_grid(grids_or_grid, mode)
    stride = _choose_stride(g, lim - _OVERHEAD_BYTES, 2)
    if stride > 1:
        logger.info("viewer of %r downsampled %dx to fit %d bytes", g.name, stride, lim)
    p = pack_field(g, stride=stride)
    blobs = _Blobs()
    pane = {"title": g.name or "grid", "field": _field_json(p, blobs, grid=g, mode=mode), "layers": [], "points": None}
    scene = _scene([pane], g, layers=[{"name": "shaded", "kind": "shaded"}], colorbar=None,
                   notes=_stride_note(p, g, lim))
    text = _assemble(scene, blobs, title=title or f"distmap view: {g.name or 'grid'}")
    if len(text.encode("utf-8")) > lim:
        raise ResourceLimitError(f"the viewer of {g.name!r} would be {len(text)} bytes, over {lim}")
    return text


def write_view_html(grids_or_grid, path, *, mode: ViewMode | str | None = None, title: str | None = None,
                    size_limit_bytes: int = SIZE_LIMIT_BYTES) -> Path:
    """Write a self-contained interactive WebGL2 viewer of a grid.

    Parameters
    ----------
    grids_or_grid : Grid or GridSet
        A level set (sphere-traced) or a density (composited with the patent's tables);
        from a set, its surface, else its density.
    path : str or PathLike
        Output ``.html`` (written to a temporary file and renamed).
    mode : ViewMode or str, optional
        ``surface`` (default for level sets) or ``volume`` (default for densities; a
        level set is turned into a density by
        :func:`~distmap.render.raycast.density_from_level_set`).
    title : str, optional
    size_limit_bytes : int
        Ceiling on the file; the grid is downsampled by a power of two to fit.

    Returns
    -------
    Path
        The HTML file written.

    Raises
    ------
    InvalidInputError
        For a grid with no active voxels or a bad option.
    ResourceLimitError
        If the grid does not fit even downsampled 64 times.
    """
    text = view_html(grids_or_grid, mode=mode, title=title, size_limit_bytes=size_limit_bytes)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


# -- error layers -------------------------------------------------------------------------
def _colormap(name: str, n: int = 256) -> list[float]:
    from distmap._deps import optional_import

    mpl = optional_import("matplotlib", extra="render")
    return np.asarray(mpl.colormaps[name](np.linspace(0, 1, n))[:, :3], dtype=np.float64).round(5).ravel().tolist()


def _voxel_errors(grid: Grid, truth, p: PackedField, *, others: dict | None = None) -> tuple[dict, np.ndarray, dict]:
    """Angular error (degrees) per estimator at the surface point nearest every atlas
    texel within :data:`_ERROR_BAND_VOXELS` of the surface; NaN elsewhere.

    Returns ``(errors {est: (AZ, AY, AX)}, near mask, other_errors {est: ...})`` where
    ``other_errors`` are the errors of ``others["grid"]``'s estimates at the same points.
    """
    from distmap.render.evaluate import angle_deg
    from distmap.render.normals import estimate_normals

    ijk = p.ijk.reshape(-1, 3)
    uniq, inv = np.unique(ijk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    phi = grid.values_at_ijk(uniq)
    near = np.abs(phi) < _ERROR_BAND_VOXELS * grid.voxel_size * p.stride
    x = grid.transform.index_to_world(uniq[near])
    n0 = estimate_normals(grid, x, estimator="cd2")
    ok = np.all(np.isfinite(n0), axis=1)
    surf = np.where(ok[:, None], x - phi[near][:, None] * n0, x)
    nt = truth.normals_near(surf)
    out, other = {}, {}
    for est in ERROR_ESTIMATORS:
        e = np.full(len(uniq), np.nan)
        e[near] = angle_deg(estimate_normals(grid, surf, estimator=est), nt)
        out[est] = e[inv].reshape(p.ijk.shape[:3])
        if others is not None:
            eo = np.full(len(uniq), np.nan)
            eo[near] = angle_deg(estimate_normals(others["grid"], surf, estimator=est), nt)
            other[est] = eo[inv].reshape(p.ijk.shape[:3])
    return out, np.asarray(near[inv].reshape(p.ijk.shape[:3])), other


def _quantize(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """0..255 over [lo, hi], clipped; NaN (a vanished estimate) to 255, the worst colour."""
    u = np.clip((values - lo) / (hi - lo), 0.0, 1.0)
    return np.where(np.isfinite(values), np.rint(u * 255.0), 255.0).astype(np.uint8)


def _rgba(channels: list[np.ndarray], fill: int) -> np.ndarray:
    """(AZ, AY, AX, 4) uint8 from up to 4 channels (WebGL has no 3-channel 8-bit 3D filter path we rely on)."""
    out = np.full(channels[0].shape + (4,), fill, dtype=np.uint8)
    for i, c in enumerate(channels):
        out[..., i] = c
    return out


def _worst_points(result) -> dict:
    """The worst :data:`WORST_FRACTION` of the samples of every estimator."""
    names = [e for e in ERROR_ESTIMATORS if e in result.normal_errors] or list(result.normal_errors)
    n = result.samples
    k = max(1, math.ceil(WORST_FRACTION * n))
    sets = {}
    for est in names:
        e = result.normal_errors[est]
        order = np.argsort(np.where(np.isfinite(e), e, np.inf), kind="stable")[::-1][:k]
        sets[est] = order
    idx = np.unique(np.concatenate(list(sets.values())))
    pos = {int(i): j for j, i in enumerate(idx)}

    def num(v):
        return None if not np.isfinite(v) else float(v)

    ed = result.edge_distance_voxels
    return {
        "position": result.points[idx].round(7).ravel().tolist(),
        "errors": {est: [num(result.normal_errors[est][i]) for i in idx] for est in names},
        "edge_distance_voxels": None if ed is None else [num(ed[i]) for i in idx],
        "position_error_voxels": [num(result.position_error_voxels[i]) for i in idx],
        "worst": {est: [pos[int(i)] for i in sets[est]] for est in names},
        "fraction": WORST_FRACTION, "samples": n,
    }


def error_viewer_html(grid, truth, result, *, compare=None, compare_result=None, title: str | None = None,
                      max_error_deg: float | None = None, size_limit_bytes: int = SIZE_LIMIT_BYTES) -> str:
    """The viewer coloured by angular normal error, as an HTML string.

    Parameters
    ----------
    grid : Grid or GridSet
        The evaluated level set (its surface from a set).
    truth : Truth or source
        The ground truth the result was measured against.
    result : EvaluationResult
        Of ``grid`` against ``truth``: its worst samples are marked, and its 99th
        percentile over all estimators is the colour bar's default top.
    compare : Grid or GridSet, optional
        A second grid of the same source: shown beside the first with the same camera,
        and a third pane shows, on the first grid's surface, the first's error minus the
        second's at the same points (red: the first is worse).
    compare_result : EvaluationResult, optional
        Of ``compare``: its worst samples are marked on its pane.
    max_error_deg : float, optional
        Top of the colour bar; larger errors are clipped to its top colour.
    size_limit_bytes : int

    Returns
    -------
    str

    Raises
    ------
    InvalidInputError
        For a result that is not an EvaluationResult or a grid that is not a level set.
    MissingDependencyError
        Without matplotlib (the colour maps).
    """
    from distmap.render.evaluate import EvaluationResult
    from distmap.render.truth import truth_from_source

    if not isinstance(result, EvaluationResult):
        raise InvalidInputError(f"result must be an EvaluationResult, got {type(result).__name__}")
    if compare_result is not None and not isinstance(compare_result, EvaluationResult):
        raise InvalidInputError(f"compare_result must be an EvaluationResult, got {type(compare_result).__name__}")
    lim = _check_limit(size_limit_bytes)
    ga, _ = _pick_grid(grid, ViewMode.SURFACE)
    gb = None if compare is None else _pick_grid(compare, ViewMode.SURFACE)[0]
    for g in (ga, gb):
        if g is not None and g.grid_class is not GridClass.LEVEL_SET:
            raise InvalidInputError(f"error layers need a level set; grid {g.name!r} is {g.grid_class.value}")
    tr = truth_from_source(truth)
    if max_error_deg is None:
        vals = np.concatenate([v[np.isfinite(v)] for k, v in result.normal_errors.items() if k in ERROR_ESTIMATORS]
                              or [np.ones(1)])
        vmax = float(np.percentile(vals, 99)) if vals.size else 1.0
    else:
        vmax = float(max_error_deg)
    if not (np.isfinite(vmax) and vmax > 0):
        vmax = 1.0
    n_grids = 1 if gb is None else 2
    # Worst samples: about 200 bytes of JSON each.
    n_points = sum(math.ceil(WORST_FRACTION * r.samples) * len(ERROR_ESTIMATORS)
                   for r in (result, compare_result) if r is not None)
    per_grid = (lim - _OVERHEAD_BYTES - 200 * n_points) // n_grids
    blobs = _Blobs()
    panes = []
    notes = []
    # Grid A (with B's errors at A's points for the difference view).
    sa = _choose_stride(ga, per_grid, 2 + 4 + (4 if gb is not None else 0))
    pa = pack_field(ga, stride=sa)
    ea, near_a, eb_at_a = _voxel_errors(ga, tr, pa, others=None if gb is None else {"grid": gb})
    fa = _field_json(pa, blobs, grid=ga, mode=ViewMode.SURFACE)
    err_a = blobs.add(_rgba([np.where(near_a, _quantize(ea[e], 0.0, vmax), 0) for e in ERROR_ESTIMATORS], 0))
    notes += _stride_note(pa, ga, lim)
    panes.append({"title": ga.name or "grid", "field": fa, "errors": err_a, "palette": "error",
                  "points": _worst_points(result)})
    dmax = None
    if gb is not None:
        sb = _choose_stride(gb, per_grid, 2 + 4)
        pb = pack_field(gb, stride=sb)
        eb, near_b, _ = _voxel_errors(gb, tr, pb)
        fb = _field_json(pb, blobs, grid=gb, mode=ViewMode.SURFACE)
        notes += _stride_note(pb, gb, lim)
        panes.append({"title": gb.name or "compare", "field": fb,
                      "errors": blobs.add(_rgba([np.where(near_b, _quantize(eb[e], 0.0, vmax), 0) for e in ERROR_ESTIMATORS], 0)),
                      "palette": "error",
                      "points": None if compare_result is None else _worst_points(compare_result)})
        diffs = {e: ea[e] - eb_at_a[e] for e in ERROR_ESTIMATORS}
        allv = np.concatenate([np.abs(d[np.isfinite(d)]) for d in diffs.values()] or [np.ones(1)])
        dmax = float(np.percentile(allv, 99)) if allv.size else 1.0
        dmax = dmax if dmax > 0 else 1.0
        diff_q = _rgba([np.where(np.isfinite(diffs[e]), _quantize(diffs[e], -dmax, dmax), 128).astype(np.uint8)
                        for e in ERROR_ESTIMATORS], 128)
        panes.append({"title": f"{ga.name or 'A'} minus {gb.name or 'B'}", "field": dict(fa),
                      "errors": blobs.add(diff_q), "palette": "difference", "points": None})
    layers = [{"name": e, "kind": "error", "channel": i} for i, e in enumerate(ERROR_ESTIMATORS)]
    layers.append({"name": "shaded", "kind": "shaded"})
    colorbar = {"error": {"lo": 0.0, "hi": vmax, "unit": "degrees", "colors": _colormap("inferno"),
                          "label": "angular normal error",
                          "clip": f"errors above {vmax:.4g}° are clipped to the top colour; "
                                  "a vanished gradient shows as the top colour"}}
    if dmax is not None:
        colorbar["difference"] = {"lo": -dmax, "hi": dmax, "unit": "degrees", "colors": _colormap("coolwarm"),
                                  "label": "error of the first minus the second",
                                  "clip": f"differences beyond ±{dmax:.4g}° are clipped to the end colours"}
    scene = _scene(panes, ga, layers=layers, colorbar=colorbar, notes=notes)
    scene["worst_fraction"] = WORST_FRACTION
    name = ga.name or "grid"
    text = _assemble(scene, blobs, title=title or f"distmap normal error: {name}")
    if len(text.encode("utf-8")) > lim:
        raise ResourceLimitError(f"the error viewer of {name!r} would be {len(text)} bytes, over {lim}")
    return text


def write_error_viewer_html(grid, truth, result, path, **kwargs) -> Path:
    """Write :func:`error_viewer_html` to ``path`` (a temporary file, then renamed)."""
    text = error_viewer_html(grid, truth, result, **kwargs)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
