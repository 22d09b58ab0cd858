"""Polygon meshes to narrow-band signed distance grids.

``mesh_to_sdf(vertices, faces, voxel_size=h)`` computes, for every voxel within the
band, the exact Euclidean distance to the nearest triangle, and signs it by the
chosen method (:class:`~distmap.converters._sign.Sign`; ``auto`` inspects the
mesh). The distance pass follows OpenVDB's ``meshToVolume`` (Museth, *VDB*, ACM TOG
32(3), 2013): each triangle visits only the voxels of the 8^3 blocks within the
band around it, and each block is one unit of parallel work so its voxels' minima
need no locks. Ericson's closest-point test gives the exact distance (face, edge
and vertex regions; *Real-Time Collision Detection*, 2005, section 5.1.5).

Space outside the band keeps its sign, as OpenVDB level sets do: inactive voxels
hold ``+-background`` and whole blocks inside become tiles of ``-background`` (at
levels 1, 2 and 3), decided per region of constant sign, never from a dense
voxel array of the bounding box.

``load_mesh(path)`` reads STL, OBJ, PLY (with triangle strips), OFF, glTF/GLB
(node transforms applied) and 3MF; ``convert_file(path)`` is the converter entry
point the dispatcher calls.

Conventions: negative inside; distances in world units; band widths in voxels;
the grid's transform is ``Transform.uniform(voxel_size)`` with voxel centres at
integer multiples of the voxel size (as OpenVDB's ``createLinearTransform``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from distmap.converters._band import check_resolution
from distmap.converters._kernels import band as _kband
from distmap.converters._kernels import bvh as _bvh
from distmap.converters._kernels import components as _cc
from distmap.converters._kernels import pseudonormal as _pn
from distmap.converters._kernels import topology as _tk
from distmap.converters._mesh_band import (
    _BYTES_PER_BAND_VOXEL,
    _band,
    _block_grid,
    _enclosing_caps,
    _gib,
    _inside_tiles,
    _spatial_order,
)
from distmap.converters._mesh_io import Mesh, load_mesh
from distmap.converters._repair import RepairReport, repair_mesh
from distmap.converters._sign import Sign, SignContext, SignField, choose_sign, coerce_sign, sign_band, uncap
from distmap.converters._topology import HoleCaps, MeshDiagnostics, Topology
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats import _grid_kernels as _gk
from distmap.formats.grid import LEAF_DIM, LEAF_OFFSETS, Grid, GridClass, GridSet
from distmap.formats.transform import Transform, check_voxel_size
from distmap.progress import staged
from distmap.progress import step as _progress_step

__all__ = [
    "Sign",
    "Mesh",
    "MeshSDF",
    "MeshDiagnostics",
    "RepairReport",
    "DEFAULT_RESOLUTION",
    "DEFAULT_LIMIT_BYTES",
    "mesh_to_sdf",
    "load_mesh",
    "convert_file",
    "mesh_distance",
]

logger = logging.getLogger(__name__)

#: Voxels across the largest extent of the mesh when ``convert_file`` gets no voxel size.
DEFAULT_RESOLUTION = 256
#: Default ceiling on the working memory of one conversion.
DEFAULT_LIMIT_BYTES = 8 * 1024**3
#: Largest index coordinate the grid's block keys allow (with a margin for the band).
_COORD_LIMIT = (1 << (_gk.KEY_BITS - 1)) * LEAF_DIM - 4 * LEAF_DIM
#: Name of the optional sign-confidence grid.
MASK_NAME = "sign_uncertain"


@dataclass(frozen=True, eq=False)
class MeshSDF:
    """What :func:`mesh_to_sdf` returns.

    Attributes
    ----------
    grid : Grid
        The level set (``name="surface"``); its metadata carries the sign method,
        the mesh diagnostics, the repair summary and the sign confidence.
    mask : Grid or None
        With ``confidence_mask=True``: a grid named ``sign_uncertain`` whose active
        voxels (value 1.0) are the band voxels whose sign is uncertain.
    sign : Sign
        The method used (``auto`` resolved).
    sign_reason : str
        Why ``auto`` chose it (or ``"requested"``).
    diagnostics : MeshDiagnostics
        Defects of the mesh the distances were computed from (after repair).
    repair : RepairReport or None
        What repair changed, when it was asked for.
    uncertain_voxels : int
        Active voxels whose sign is uncertain (see :mod:`distmap.converters._sign`).
    seconds : float
        Wall time of the conversion.
    """

    grid: Grid
    mask: Grid | None
    sign: Sign
    sign_reason: str
    diagnostics: MeshDiagnostics
    repair: RepairReport | None
    uncertain_voxels: int
    seconds: float

    def grids(self) -> GridSet:
        """The level set and, if computed, the confidence mask, as one :class:`GridSet`."""
        return GridSet([self.grid] + ([self.mask] if self.mask is not None else []))


class _Stages:
    """Wall and CPU time per stage, for the debug log (``name=wall/cpu`` seconds)."""

    def __init__(self):
        self.last = (time.perf_counter(), time.process_time())
        self.times: dict[str, tuple[float, float]] = {}

    def mark(self, name: str) -> None:
        now = (time.perf_counter(), time.process_time())
        w, c = self.times.get(name, (0.0, 0.0))
        self.times[name] = (w + now[0] - self.last[0], c + now[1] - self.last[1])
        self.last = now
        _progress_step(name)

    def __str__(self) -> str:
        return " ".join(f"{k}={w:.3f}/{c:.3f}" for k, (w, c) in self.times.items())


# -- input checks -----------------------------------------------------------------------
def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InvalidInputError(f"vertices must be (V, 3), got shape {v.shape}")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise InvalidInputError(f"vertices must be numbers, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InvalidInputError(
            f"faces must be (F, 3) triangles, got shape {f.shape}; load_mesh triangulates polygons"
        )
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise InvalidInputError(f"faces must be integers, got dtype {f.dtype}")
    if len(v) == 0 or len(f) == 0:
        raise InvalidInputError(f"the mesh is empty ({len(v)} vertices, {len(f)} faces)")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise InvalidInputError(
            f"vertices must be finite; {len(rows)} hold NaN or inf (first: vertex {rows[0]})"
        )
    f = np.ascontiguousarray(f, dtype=np.int64)
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= len(v):
        raise InvalidInputError(f"face indices must lie in [0, {len(v) - 1}], got [{lo}, {hi}]")
    return v, f


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices, faces)`` of a mesh object given without ``faces``."""
    vertices, faces = getattr(mesh, "vertices", None), getattr(mesh, "faces", None)
    if vertices is None or faces is None:
        raise InvalidInputError(f"give vertices and faces, or a mesh with .vertices and .faces; got a "
                                f"{type(mesh).__name__} without faces")
    return np.asarray(vertices), np.asarray(faces)


def _voxel_size_for(v: np.ndarray, voxel_size, resolution) -> float:
    """``voxel_size``, or the largest extent of ``v`` over ``resolution`` (default 256)."""
    if voxel_size is not None:
        if resolution is not None:
            raise InvalidInputError("give voxel_size or resolution, not both")
        return voxel_size
    res = DEFAULT_RESOLUTION if resolution is None else check_resolution(resolution)
    ext = float(np.max(v.max(0) - v.min(0)))
    if not ext > 0:
        raise InvalidInputError("the mesh has no extent, so no voxel size from a resolution")
    return ext / res


def _check_width(value, name: str) -> float:
    try:
        w = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number of voxels >= 1, got {value!r}") from exc
    if not (math.isfinite(w) and w >= 1.0):
        raise InvalidInputError(f"{name} must be a finite number of voxels >= 1, got {value!r}")
    return w


def _check_flag(value, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidInputError(f"{name} must be True or False, got {value!r}")
    return bool(value)



def mesh_distance(vertices, faces, points, *, signed: bool = False) -> np.ndarray:
    """Exact distance from points to a triangle mesh (a BVH query): unsigned unless ``signed``.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    points : (M, 3) float
        Query points, same units as ``vertices``.
    signed : bool
        Negative inside, by the generalized winding number (inside where ``|w| >= 1/2``;
        Jacobson, Kavan and Sorkine-Hornung, *Robust inside-outside segmentation using
        generalized winding numbers*, ACM TOG 32(4), 2013), summed exactly over every
        triangle: cost ``M x F``, for checks on small meshes, not for grids.

    Returns
    -------
    (M,) float64
        Euclidean distance to the nearest triangle (with ``signed``, negative inside).
    """
    v, f = _check_mesh(vertices, faces)
    signed = _check_flag(signed, "signed")
    p = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    tris = np.ascontiguousarray(v[f].reshape(-1, 9))
    tree = _bvh.triangle_bvh(tris)
    d2, _ = _bvh.nearest_triangles(p, tris, *tree, np.inf)
    d = np.sqrt(d2)
    if signed:
        from distmap.converters._kernels import winding as _wn

        d = np.where(np.abs(_wn.exact_winding_numbers(p, tris)) >= 0.5, -d, d)
    return d


# -- the stages of mesh_to_sdf, at the seams _Stages marks ----------------------------
@dataclass(frozen=True)
class _Options:
    """The checked options of one :func:`mesh_to_sdf` call."""

    h: float  #: voxel size, world units
    ext_w: float  #: exterior band width, voxels
    int_w: float  #: interior band width, voxels
    fill_interior: bool
    repair: bool
    confidence_mask: bool
    cap_holes: bool
    requested: Sign
    name: str
    limit: int  #: working-memory limit, bytes
    box: tuple | None  #: checked ijk_box, or None

    @property
    def width(self) -> float:
        return max(self.ext_w, self.int_w)


@dataclass
class _Surface:
    """The mesh as the band sees it: ordered, repaired, oriented, in index space."""

    v: np.ndarray  #: (V, 3) float64 vertices, world units
    f: np.ndarray  #: (F, 3) int64 faces, Morton order
    topo: Topology
    diag: MeshDiagnostics
    tris: np.ndarray  #: (F, 9) float64 corners in index space
    caps: HoleCaps | None  #: fans over the boundary loops
    mesh_tree: tuple | None  #: BVH of ``tris`` (with caps only)
    report: RepairReport | None
    reversed_faces: bool


@dataclass
class _BandField:
    """Exact unsigned distances on the band's blocks, and the surface that bounds regions."""

    sep_tris: np.ndarray  #: faces, then caps (indices from len(f))
    sep_topo: Topology
    sep_diag: MeshDiagnostics
    keys: np.ndarray
    origins: np.ndarray  #: (n, 3) int64 block origins
    dist: np.ndarray  #: (n, 512) float64 distances, voxels
    nearest: np.ndarray  #: (n, 512) int32 nearest triangle
    tree: tuple  #: BVH of the triangles' boxes


@dataclass
class _Regions:
    """Pseudonormal signs, open edges and the regions of constant sign."""

    diag: MeshDiagnostics  #: with self-intersections counted where looked for
    pseudonormals: tuple
    pn: np.ndarray
    opened: np.ndarray
    block_grid: np.ndarray
    glo: np.ndarray
    labels: np.ndarray
    regions: int


@dataclass
class _Signed:
    """The sign decision: the field, the context it came from, and why."""

    field: SignField
    ctx: SignContext
    method: Sign
    reason: str
    requested: Sign
    diag: MeshDiagnostics  #: as given (inside-out volume restored)
    dist: np.ndarray  #: the band's distances (those nearest a cap, to the faces)


def _options(v: np.ndarray, *, voxel_size, resolution, half_width, exterior_width, interior_width,
             fill_interior, sign, repair, confidence_mask, name, memory_limit, ijk_box, cap_holes) -> _Options:
    """Check every option of :func:`mesh_to_sdf` before any heavy work."""
    h = check_voxel_size(_voxel_size_for(v, voxel_size, resolution))
    hw = _check_width(half_width, "half_width")
    ext_w = hw if exterior_width is None else _check_width(exterior_width, "exterior_width")
    int_w = hw if interior_width is None else _check_width(interior_width, "interior_width")
    fill_interior = _check_flag(fill_interior, "fill_interior")
    repair = _check_flag(repair, "repair")
    confidence_mask = _check_flag(confidence_mask, "confidence_mask")
    cap_holes = _check_flag(cap_holes, "cap_holes")
    requested = coerce_sign(sign)
    if not isinstance(name, str) or not name:
        raise InvalidInputError(f"name must be a non-empty str, got {name!r}")
    try:
        limit = int(memory_limit)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"memory_limit must be a number of bytes, got {memory_limit!r}") from exc
    if limit <= 0:
        raise InvalidInputError(f"memory_limit must be positive, got {memory_limit!r}")
    box = None
    if ijk_box is not None:
        from distmap.converters._band import check_ijk_box

        box = check_ijk_box(ijk_box)
        if requested is Sign.FLOOD:
            raise InvalidInputError("sign='flood' cannot be clipped to an ijk_box: the flood fill needs the "
                                    "whole exterior; use winding or pseudonormal")
    extent = float(np.max(np.abs(v))) / h
    if extent >= _COORD_LIMIT:
        raise InvalidInputError(
            f"the mesh reaches {extent:.3g} voxels from the origin at voxel size {h:g}; "
            f"the grid allows {_COORD_LIMIT}; use a larger voxel size or move the mesh"
        )
    return _Options(h, ext_w, int_w, fill_interior, repair, confidence_mask, cap_holes, requested, name, limit, box)


def _prepare(v: np.ndarray, f: np.ndarray, opts: _Options) -> _Surface:
    """Order, repair and orient the mesh, estimate the band's memory, find hole caps."""
    h, limit, box, requested = opts.h, opts.limit, opts.box, opts.requested
    # Triangles in Morton order of their centroids: neighbours in space are neighbours
    # in memory, which every kernel below reads block by block or node by node.
    f = f[_spatial_order(v, f)]

    report = None
    if opts.repair:
        v, f, report = repair_mesh(v, f)
        if not len(f):
            raise InvalidInputError("repair removed every face: the mesh has no area")
    topo = Topology(v, f)
    if topo.degenerate.all():
        raise InvalidInputError(f"all {len(f)} faces have zero area: nothing to measure a distance to")
    # A closed, consistently oriented mesh wound inward (negative volume) is the
    # outward mesh with every face reversed: fix the orientation once, here, so that
    # the pseudonormal signs, the regions they trust and the confidence test all see
    # an outward surface. Signing from |w| alone would give the right signs but flag
    # nearly every voxel uncertain, since each pseudonormal disagrees with them.
    # A hollow shell (outward outer skin, inward cavity) has positive total volume
    # and is left as it is.
    reversed_faces = False
    first = topo.diagnostics()
    if first.watertight and first.oriented and first.signed_volume < 0.0:
        f = np.ascontiguousarray(f[:, ::-1])
        topo = Topology(v, f)
        reversed_faces = True

    # A first estimate from the area, before any per-triangle work.
    width = opts.width
    area = float(topo.face_geometry[1].sum()) / (h * h)
    est = area * 2.0 * width * _BYTES_PER_BAND_VOXEL
    if est > limit and box is None:  # a box's share is checked on its pairs in _band
        raise ResourceLimitError(
            f"the band needs about {_gib(est)} (surface area {area:.3g} voxels^2 x {2 * width:g} voxels "
            f"at voxel size {h:g}), over the limit of {_gib(limit)}; use a larger voxel size"
        )

    tris = _tk.triangle_corners(v, f, h)  # bit for bit (v / h)[f]
    diag = topo.diagnostics()
    # Holes closed by caps for the regions (a non-watertight mesh's auto sign is winding).
    caps = topo.hole_caps() if opts.cap_holes and requested in (Sign.AUTO, Sign.WINDING) else None
    mesh_tree = None
    if caps is not None:
        mesh_tree = _bvh.triangle_bvh(tris, 8)
        caps = _enclosing_caps(caps, tris, mesh_tree, h)
    return _Surface(v, f, topo, diag, tris, caps, mesh_tree, report, reversed_faces)


def _distances(surf: _Surface, opts: _Options, stages: _Stages) -> _BandField:
    """The band's exact distances to the faces and caps, and the hierarchy over them."""
    caps, tris, topo = surf.caps, surf.tris, surf.topo
    # The surface that separates regions: the faces, then the caps (indices from len(f)).
    sep_tris, sep_topo = tris, topo
    if caps is not None:
        sep_tris = np.concatenate([tris, caps.vertices[caps.faces].reshape(-1, 9) / opts.h])
        sep_topo = Topology(caps.vertices, np.concatenate([topo.ids, caps.faces]))
    keys, origins, dist, nearest, (tlo, thi) = _band(sep_tris, opts.width, opts.h, opts.limit, opts.box)
    stages.mark("band")
    tree = _bvh.build_bvh(tlo, thi, 8)
    stages.mark("bvh")
    sep_diag = surf.diag if caps is None else sep_topo.diagnostics()
    stages.mark("diagnostics")
    return _BandField(sep_tris, sep_topo, sep_diag, keys, origins, dist, nearest, tree)


def _regions(surf: _Surface, band: _BandField, opts: _Options, stages: _Stages) -> _Regions:
    """Pseudonormal signs, self-intersections, open edges and regions of constant sign."""
    diag, tris, topo = surf.diag, surf.tris, surf.topo
    origins, keys, dist, nearest, tree = band.origins, band.keys, band.dist, band.nearest, band.tree
    fn, en, cn = band.sep_topo.pseudonormals()
    pn = _pn.pseudonormal_signs(origins, nearest, band.sep_tris, fn, en, cn)
    stages.mark("pseudonormals")
    selfx = None
    if diag.watertight and diag.oriented:
        # Pseudonormal signs are exact only without self-intersections (Baerentzen &
        # Aanaes 2005): where two sheets cross, a voxel nearest to one may lie inside
        # the other, and trusting its sign joins regions across the other sheet.
        selfx = _bvh.self_intersecting(tris, topo.ids, *tree)
        diag = topo.diagnostics(self_intersections=selfx)
        stages.mark("self_intersections")
    # Exact pseudonormal signs (watertight, oriented, no self-intersections) spare most
    # segment searches. The pseudonormals are the separating surface's: with caps, the
    # mesh closed by them, whose signs are exact on the same terms, looked for on it (a
    # cap may cross the faces).
    trust = diag.watertight and diag.oriented and diag.self_intersecting_faces == 0
    if surf.caps is not None and band.sep_diag.watertight and band.sep_diag.oriented:
        trust = not _bvh.any_self_intersection(band.sep_tris, band.sep_topo.ids, *tree)
        stages.mark("self_intersections")
    opened = _cc.open_edges(origins, keys, dist, nearest, pn, trust, band.sep_tris, *tree, _gk.KEY_BIAS,
                            _gk.KEY_BITS)
    stages.mark("open_edges")
    block_grid, glo, n_empty = _block_grid(origins, opts.limit, opts.h, opts.box)
    labels, regions = _cc.band_components(origins, keys, dist, opened, block_grid, glo, n_empty,
                                          _gk.KEY_BIAS, _gk.KEY_BITS)
    stages.mark("regions")
    return _Regions(diag, (fn, en, cn), pn, opened, block_grid, glo, labels, regions)


def _signs(surf: _Surface, band: _BandField, reg: _Regions, opts: _Options) -> _Signed:
    """Choose the sign method (``auto`` from the diagnostics) and sign the band."""
    diag, h, requested = reg.diag, opts.h, opts.requested
    caps, tris, f = surf.caps, surf.tris, surf.f
    origins, dist, nearest = band.origins, band.dist, band.nearest
    if surf.reversed_faces:
        # Diagnostics describe the mesh as given: inside out, so auto signs it by |w|.
        diag = replace(diag, signed_volume=-diag.signed_volume)
    if requested is Sign.AUTO:
        method, reason = choose_sign(diag)
    else:
        method, reason = requested, "requested"
    if surf.reversed_faces:
        reason = f"{reason}; every face reversed once for the pseudonormal signs"

    # Closed and oriented with every pair tested exactly (caps, or self-intersections: no
    # pseudonormal shortcut in open_edges), w is an integer constant on each region.
    constant = band.sep_diag.watertight and band.sep_diag.oriented and (
        caps is not None or reg.diag.self_intersecting_faces > 0)
    ctx = SignContext(band.sep_tris, band.sep_topo, origins, dist, nearest, reg.block_grid, reg.glo, reg.labels,
                      reg.regions, opened=reg.opened, voxel_size=h, constant_regions=constant)
    ctx.bvh = band.tree  # one hierarchy for segments, winding numbers and nearest queries
    ctx.pseudonormals = reg.pseudonormals
    ctx.voxel_pseudonormal = reg.pn
    field = sign_band(method, ctx)
    if caps is not None:
        mesh_ctx = SignContext(tris, surf.topo, origins, dist, nearest, reg.block_grid, reg.glo, reg.labels,
                               reg.regions, voxel_size=h)
        mesh_ctx.bvh = surf.mesh_tree
        # Voxels nearest to a cap: their distance to the faces (bit for bit the band's:
        # the same exact test, ties to the lowest index, nothing at or beyond the width).
        _bvh.renearest_band(dist, nearest, origins, len(f), tris, *mesh_ctx.bvh, float(opts.width))
        field = uncap(field, ctx, mesh_ctx.winding, band.sep_tris[len(f):], caps.loop, caps.loops)
        ctx = mesh_ctx
    return _Signed(field, ctx, method, reason, requested, diag, dist)


def _assemble(surf: _Surface, band: _BandField, reg: _Regions, signed: _Signed, opts: _Options):
    """Active voxels, values, inside tiles and metadata: the level set and its mask.

    Returns ``(grid, mask or None, uncertain voxel count)``.
    """
    h, int_w, ext_w, limit, fill_interior = opts.h, opts.int_w, opts.ext_w, opts.limit, opts.fill_interior
    field, ctx, tris, origins = signed.field, signed.ctx, surf.tris, band.origins
    block_grid, glo, dist = reg.block_grid, reg.glo, signed.dist
    inside = field.voxel_inside

    # Active voxels: within the width of their side.
    background = ext_w * h
    if fill_interior:
        active = _kband.signed_band(inside, dist, float(int_w), float(ext_w))
        need_fill = inside & ~active
        if need_fill.any():
            pts = ctx.node_points(np.flatnonzero(need_fill.reshape(-1)))
            d2, _ = _bvh.nearest_triangles(pts, tris, *ctx.bvh, np.inf)
            dist = dist.copy()
            dist.reshape(-1)[np.flatnonzero(need_fill.reshape(-1))] = np.sqrt(d2)
            active = active | need_fill
        values, keep, n_inside = _kband.signed_values(inside, dist, active, float(h), float(background))
        leaf_values, leaf_active, uncertain = _kband.kept_leaves(keep, values, active, field.uncertain, dist)
    else:
        # One kernel: no values or masks of the blocks that are dropped.
        keep, n_inside, leaf_values, leaf_active, uncertain = _kband.band_leaves(
            inside, dist, field.uncertain, int_w, ext_w, h, background)

    # Inside blocks without active voxels become tiles (or, filled, leaves).
    quiet_inside = (~keep) & (n_inside > 256)
    coords_empty = np.argwhere((block_grid >= 0) & field.grid_inside) + glo
    tile_blocks = np.concatenate([origins[quiet_inside] >> 3, coords_empty])
    leaf_origins = origins[keep]
    if fill_interior and len(tile_blocks):
        nfill = len(tile_blocks)
        if nfill * 512 * 16 > limit:
            raise ResourceLimitError(
                f"filling the interior needs about {_gib(nfill * 512 * 16)} ({nfill} blocks at voxel size "
                f"{h:g}), over the limit of {_gib(limit)}; use a larger voxel size or fill_interior=False"
            )
        fo = tile_blocks * LEAF_DIM
        pts = (fo[:, None, :] + LEAF_OFFSETS[None]).reshape(-1, 3).astype(np.float64)
        d2, _ = _bvh.nearest_triangles(pts, tris, *ctx.bvh, np.inf)
        fv = (-np.sqrt(d2) * h).astype(np.float32).reshape(-1, 512)
        leaf_origins = np.concatenate([leaf_origins, fo])
        leaf_values = np.concatenate([leaf_values, fv])
        leaf_active = np.concatenate([leaf_active, np.ones((nfill, 512), bool)])
        uncertain = np.concatenate([uncertain, np.zeros((nfill, 512), bool)])
        tile_blocks = np.zeros((0, 3), np.int64)
    t_o, t_l = _inside_tiles(tile_blocks)
    n_uncertain = int(np.count_nonzero(uncertain))

    caps, report, method = surf.caps, surf.report, signed.method
    meta = {
        "converter": "distmap.converters.mesh",
        "sign_method": method.value,
        "sign_requested": signed.requested.value,
        "sign_reason": signed.reason,
        "sign_uncertain_voxels": n_uncertain,
        "sign_regions": int(field.regions),
        "sign_split_regions": int(field.split_regions),
        "sign_evaluations": int(field.evaluations),
        "sign_hole_caps": 0 if caps is None else int(caps.loops),
        "mesh_faces_reversed": surf.reversed_faces,
        "exterior_band_width": float(ext_w),
        "interior_band_width": float(int_w),
        "fill_interior": fill_interior,
        "repair": report.summary() if report is not None else "not requested",
        **signed.diag.to_metadata(),
    }
    grid = Grid(
        leaf_origins, leaf_values.reshape(-1, 8, 8, 8), leaf_active.reshape(-1, 8, 8, 8),
        transform=Transform.uniform(h), background=background, grid_class=GridClass.LEVEL_SET,
        name=opts.name, tile_origins=t_o, tile_levels=t_l, tile_values=np.full(len(t_o), -background),
        tile_active=np.zeros(len(t_o), bool), metadata=meta,
    )
    mask = None
    if opts.confidence_mask:
        has = uncertain.any(axis=1)
        mask = Grid(
            leaf_origins[has], uncertain[has].astype(np.float32).reshape(-1, 8, 8, 8),
            uncertain[has].reshape(-1, 8, 8, 8), transform=grid.transform, background=0.0,
            grid_class=GridClass.FOG_VOLUME, name=MASK_NAME,
            metadata={"description": "band voxels whose sign is uncertain", "sign_method": method.value},
        )
    return grid, mask, n_uncertain


@staged("mesh: signed distances", total=10)  # the steps _Stages marks, about
def mesh_to_sdf(
    vertices,
    faces=None,
    *,
    voxel_size: float | None = None,
    resolution: int | None = None,
    half_width: float = 3.0,
    exterior_width: float | None = None,
    interior_width: float | None = None,
    fill_interior: bool = False,
    sign: Sign | str = Sign.AUTO,
    repair: bool = False,
    confidence_mask: bool = False,
    name: str = "surface",
    memory_limit: int = DEFAULT_LIMIT_BYTES,
    ijk_box=None,
    cap_holes: bool = True,
) -> MeshSDF:
    """Narrow-band signed distance grid of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) array_like of float, or a mesh
        Vertex positions, world units; or, with ``faces`` left out, a mesh object
        with ``.vertices`` and ``.faces`` (a ``trimesh.Trimesh``, a :class:`Mesh`).
    faces : (F, 3) array_like of int
        Triangles as vertex indices (any orientation; see ``sign``).
    voxel_size : float, optional
        Voxel edge length, world units. Cost grows as ``1 / voxel_size**2``.
    resolution : int, optional
        Instead of ``voxel_size``: voxels across the largest extent of the mesh
        (default :data:`DEFAULT_RESOLUTION`, 256, when neither is given).
    half_width : float
        Band half-width in voxels (default 3, OpenVDB's), used for both sides
        unless ``exterior_width``/``interior_width`` are given; >= 1.
    exterior_width, interior_width : float, optional
        Band width outside and inside the surface, voxels (>= 1). The background is
        ``exterior_width * voxel_size``.
    fill_interior : bool
        Make every inside voxel active with its exact distance (OpenVDB's infinite
        interior band). Memory grows with the enclosed volume.
    sign : Sign or str
        ``auto`` (default), ``winding``, ``pseudonormal``, ``flood`` or ``parity``;
        see :mod:`distmap.converters._sign`.
    repair : bool
        Merge near vertices, drop duplicate and degenerate faces, fix orientation and
        close holes before converting (:func:`~distmap.converters._repair.repair_mesh`);
        what changed is reported in ``repair`` and the grid's metadata.
    confidence_mask : bool
        Also return the ``sign_uncertain`` mask grid.
    name : str
        Name of the level-set grid.
    memory_limit : int
        Bytes of working memory allowed; the need is estimated before allocating.
    ijk_box : ((i0, j0, k0), (i1, j1, k1)), optional
        Convert only the leaves inside this inclusive index box (on 8^3 leaf
        boundaries; :func:`~distmap.converters._band.check_ijk_box`), for splitting
        one large asset across workers. Distances and signs are those of the whole
        conversion (pointwise against the whole mesh), so the parts of boxes that
        tile space stitch into it; only the region counts in the metadata are the
        part's. ``sign="flood"`` cannot be clipped (it needs the whole exterior).
    cap_holes : bool
        With winding signs, close a mesh whose only defects are holes (simple boundary
        loops) by fans over the loops to find its regions of constant sign, and correct
        near the caps by their own winding number (:func:`~distmap.converters._sign.uncap`).
        Distances, and signs wherever ``|w|`` is not within the fast winding error of
        1/2, are those without capping; it is much faster on a scan with holes.

    Returns
    -------
    MeshSDF
        ``.grid`` is the level set: float32 values, negative inside, world units;
        active where ``-interior_width < d / voxel_size < exterior_width``.

    Raises
    ------
    InvalidInputError
        Empty mesh, NaN or infinite vertices, face indices out of range, only
        zero-area faces, a bad option value, or coordinates beyond the grid's range.
    ResourceLimitError
        If the band would need more than ``memory_limit`` bytes (the message gives
        the estimate).
    """
    t_start = time.perf_counter()
    stages = _Stages()
    if faces is None:
        vertices, faces = _mesh_arrays(vertices)
    v, f = _check_mesh(vertices, faces)
    opts = _options(v, voxel_size=voxel_size, resolution=resolution, half_width=half_width,
                    exterior_width=exterior_width, interior_width=interior_width, fill_interior=fill_interior,
                    sign=sign, repair=repair, confidence_mask=confidence_mask, name=name,
                    memory_limit=memory_limit, ijk_box=ijk_box, cap_holes=cap_holes)
    with _kband.freed_memory_kept():  # each stage's temporaries reuse the last one's pages
        surf = _prepare(v, f, opts)
        stages.mark("checks")
        band = _distances(surf, opts, stages)
        regions = _regions(surf, band, opts, stages)
        signed = _signs(surf, band, regions, opts)
        stages.mark("signs")
        grid, mask, n_uncertain = _assemble(surf, band, regions, signed, opts)
        n_faces, method, reason, diag, report = len(surf.f), signed.method, signed.reason, signed.diag, surf.report
        del surf, band, regions, signed  # the band's arrays freed before the memory goes back
        stages.mark("assembly")
    seconds = time.perf_counter() - t_start
    logger.debug("mesh_to_sdf: %d triangles, %d leaves, %d tiles, %.3f s (%s)", n_faces, grid.leaf_count,
                 grid.tile_count, seconds, stages)
    return MeshSDF(grid, mask, method, reason, diag, report, n_uncertain, seconds)


def convert_file(
    path,
    *,
    voxel_size: float | None = None,
    half_width: float = 3.0,
    sign: Sign | str | None = None,
    repair: bool | None = None,
    scale: float | None = None,
    exterior_width: float | None = None,
    interior_width: float | None = None,
    fill_interior: bool | None = None,
    interior: str | None = None,
    confidence_mask: bool | None = None,
    split_parts: bool | None = None,
    resolution: int | None = None,
    voxel_unit: str | None = None,
    unit: str | None = None,
    ijk_box=None,
) -> GridSet:
    """Read a mesh file and convert it (the dispatcher's entry point).

    Parameters
    ----------
    path : str or Path
        ``.stl``, ``.obj``, ``.ply``, ``.off``, ``.glb``, ``.gltf`` or ``.3mf``.
    voxel_size : float, optional
        In the file's units times ``scale`` (or in ``voxel_unit``). Default: the
        largest extent of the mesh over ``resolution`` (256 voxels across).
    half_width, exterior_width, interior_width, fill_interior, sign, repair, confidence_mask
        As :func:`mesh_to_sdf` (``None`` means its default).
    interior : {"band", "fill"}, optional
        The CLI's (and the other converters') spelling of ``fill_interior``; translated
        here only.
    scale : float, optional
        Multiply coordinates by this (a unit change, e.g. 0.001 for mm to m).
    split_parts : bool, optional
        One grid per part (glTF mesh node, 3MF object, OBJ object) instead of one
        for the merged mesh; grids are named after the parts.
    resolution : int, optional
        Voxels across the largest extent when ``voxel_size`` is not given.
    voxel_unit : str, optional
        Unit of ``voxel_size`` (``mm``, ``m``...); only for files that declare their
        unit (3MF, glTF), or with ``unit``.
    unit : str, optional
        Length unit of the grid (``mm``, ``cm``, ``m``, ``in``...; ``model`` or None:
        the file's, if it declares one). A file that declares its unit (3MF, glTF) is
        converted to it when no ``scale`` is given; otherwise the coordinates (times
        ``scale``) are taken to be in it. Recorded as metadata ``unit``.
    ijk_box : optional
        As :func:`mesh_to_sdf`: only the leaves of this index box.

    Returns
    -------
    GridSet
        ``surface`` (or one grid per part) and, with ``confidence_mask``, the mask.

    Raises
    ------
    FormatError, UnsupportedFormatError
        If the file cannot be read completely.
    InvalidInputError, ResourceLimitError
        As :func:`mesh_to_sdf`, and for a ``voxel_unit`` the file gives no unit for.
    """
    from distmap.units import UNIT_MM, check_unit, to_model_units

    out_unit = None if unit in (None, "model") else str(unit).lower()
    if out_unit is not None and out_unit not in UNIT_MM:
        raise InvalidInputError(f"unit must be model or one of {', '.join(UNIT_MM)}, got {unit!r}")
    # Checked before the file is read (the dispatcher used to; it is translated here only).
    if interior is not None:
        if interior not in ("band", "fill"):
            raise InvalidInputError(f"{path}: interior must be 'band' or 'fill', got {interior!r}")
        if fill_interior is not None and fill_interior != (interior == "fill"):
            raise InvalidInputError("interior and fill_interior disagree")
        fill_interior = interior == "fill"
    mesh = load_mesh(path, scale=1.0 if scale is None else scale)
    source_unit = mesh.unit
    if out_unit is not None:
        if mesh.unit is not None and scale is None:
            factor = UNIT_MM[mesh.unit] / UNIT_MM[out_unit]
            mesh = dataclasses.replace(mesh, vertices=mesh.vertices * factor, scale=factor)
        # The coordinates are now in out_unit: voxel sizes in other units convert from it.
        mesh = dataclasses.replace(mesh, unit=out_unit, scale=1.0)
    resolution = DEFAULT_RESOLUTION if resolution is None else check_resolution(resolution)
    if voxel_unit is not None and voxel_size is not None:
        vu = check_unit(voxel_unit, name="voxel_unit")
        if mesh.unit is None:
            raise InvalidInputError(
                f"{mesh.path}: {mesh.format.upper()} files declare no unit; give the voxel size as a bare "
                "number in the file's units (and --scale to change units)"
            )
        voxel_size = to_model_units(voxel_size, vu, mesh.unit) * mesh.scale
    if voxel_size is None:
        ext = float(np.max(mesh.vertices.max(0) - mesh.vertices.min(0)))
        if not ext > 0:
            raise InvalidInputError(f"{mesh.path}: the mesh has no extent, so no default voxel size")
        voxel_size = ext / int(resolution)
    opts = dict(
        voxel_size=voxel_size, half_width=half_width, exterior_width=exterior_width,
        interior_width=interior_width, fill_interior=bool(fill_interior) if fill_interior is not None else False,
        sign=Sign.AUTO if sign is None else sign, repair=bool(repair) if repair is not None else False,
        confidence_mask=bool(confidence_mask) if confidence_mask is not None else False,
        ijk_box=ijk_box,
    )
    file_meta = {"source_path": str(mesh.path), "source_format": mesh.format,
                 "source_triangles": int(len(mesh.faces)), "source_scale": float(scale or 1.0),
                 "source_unit": source_unit or "unknown",
                 "unit": out_unit or (source_unit if mesh.scale == 1.0 and source_unit else "model")}
    parts = [(None, mesh.vertices, mesh.faces)]
    if split_parts:
        parts = [(name, *mesh.part(i)) for i, name in enumerate(mesh.part_names)]
    grids = []
    for part_name, pv, pf in parts:
        gname = "surface" if part_name is None else part_name
        try:
            res = mesh_to_sdf(pv, pf, name=gname, **opts)
        except InvalidInputError as exc:
            raise type(exc)(f"{mesh.path}: {exc}") from exc
        except ResourceLimitError as exc:
            raise ResourceLimitError(f"{mesh.path}: {exc}") from exc
        g = res.grid.replace(metadata={**res.grid.metadata, **file_meta})
        grids.append(g)
        if res.mask is not None:
            grids.append(res.mask.replace(name=res.mask.name if part_name is None else f"{gname}_{MASK_NAME}"))
    return GridSet(grids, metadata=file_meta)
