"""Parametric CAD (STEP, IGES, BREP, build123d) to narrow-band signed distance grids.

The route:

1. **Read** (:func:`read_cad`): STEP/STP (AP203, AP214, AP242, with the assembly
   tree and part names, through OCCT's XCAF reader), IGES, OpenCASCADE ``.brep``,
   build123d scripts (run in a child interpreter; see :func:`read_cad`), or
   build123d/OCP shapes handed to the Python API (:func:`as_cad_model`). The
   length unit comes from the file (STEP/IGES), millimetres when it has none;
   it is recorded in the metadata and a bare voxel size is in that unit.
2. **Bodies**: solids; loose faces are sewn and closed shells become solids;
   what stays open is signed by generalized winding numbers (Jacobson et al.,
   ACM TOG 32(4), 2013) with a warning, or left unsigned on request.
   ``BRepCheck_Analyzer`` checks every body; invalid ones are refused unless
   ``allow_invalid`` (then reported in the metadata). Assemblies become one
   ``surface`` grid (their union) or, with ``assembly="separate"``, one grid per
   body named after its part (``nut_1``, ``nut_2``, ...).
3. **Tessellate** with an absolute chordal deflection tied to the voxel size
   (``deflection=0.05`` voxel by default): ``BRepMesh_IncrementalMesh`` on a copy,
   so an earlier triangulation never leaks in; the deflection reached is measured
   and stated (:mod:`distmap.converters._cad_mesh`).
4. **Distance**: the mesh converter, :func:`distmap.converters.mesh.mesh_to_sdf`
   (exact point-triangle distances in the band, Museth 2013 scan conversion).
5. **Exact mode** (``exact=True``): every active voxel's distance is recomputed
   from the B-rep itself (faces, edges and vertices with OCCT's extrema;
   the sign from the nearest face's normal, ``BRepClass3d_SolidClassifier`` at
   edges and vertices), spread over processes; the metadata says how far the
   tessellated route was (``cad_exact_max_difference``). About 0.2-3 ms per
   voxel per process: for small parts and validation (``exact_limit``).
6. **Exact normal channel** (``normals=True``, implies exact): grids
   ``normal_x/y/z`` hold the exact distance gradient at the active voxels;
   :func:`side_normals` reads them with a crease-aware blend, about ten times
   more accurate than central differences within two voxels of a crease.

Error budget (metadata, model units). At voxel centres the stored distance is the
exact distance to the tessellation, so it is within the **tessellation part**
(the achieved deflection, ``cad_error_tessellation``) plus the B-rep's own
tolerance (``cad_error_tolerance``: its vertices and edges may sit that far off
its surfaces) plus float32 rounding of the exact B-rep distance:
``cad_error_centres``. Between centres, trilinear interpolation is a convex
combination of corner values, so it keeps that error and adds the **voxel
part** of the exact field: for a C2 field at most ``h^2/8 (|f_xx| + |f_yy| +
|f_zz|)``, and a distance field's Hessian has the principal curvatures, grown
by ``1 / (1 - k d)`` off the surface, as eigenvalues, so ``cad_error_voxel =
h^2 / 8 * K / (1 - sqrt(3) h K)`` with ``K = max(|k1| + |k2|)`` sampled on the
faces (capped at the Lipschitz bound ``sqrt(3)/2 h``; sampling stops once ``K``
reaches the cap, so ``cad_curvature_max`` is then at least that value, not the
largest sample). It holds in cells that
touch smooth surface away from creases (farther than a voxel diagonal); near
creases the field is not C2 and ``bench/bench_cad.py`` reports the measured
error against distance to the nearest crease. ``cad_error_budget`` is the sum.
In exact mode only float32 rounding is left at the centres.

Reading and tessellation are :mod:`distmap.converters._cad_model`, the evaluator's
exact ground truth (:func:`cad_truth`, :func:`cad_distance`, :class:`CadSurface`)
:mod:`distmap.converters._cad_truth`; this module re-exports both.

Command line: ``distmap convert part.step -o part.vdb --voxel-size 0.2mm``
(``voxel_unit="mm"``; a bare number is in the model's unit) and ``--exact``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from types import MappingProxyType

import numpy as np

from distmap._threads import thread_map
from distmap.converters._band import check_resolution
from distmap.choices import coerce_choice
from distmap.converters._cad_model import CAD_SUFFIXES, CadModel, as_cad_model, read_cad, tessellate
from distmap.converters._cad_truth import CadSurface, CadTruth, cad_distance, cad_truth
from distmap.errors import FormatError, InvalidInputError, ResourceLimitError
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import check_voxel_size
from distmap.progress import staged
from distmap.units import to_model_units

__all__ = [
    "Assembly",
    "CadSign",
    "CadModel",
    "CadSDF",
    "CadTruth",
    "CadSurface",
    "read_cad",
    "as_cad_model",
    "tessellate",
    "cad_to_sdf",
    "cad_distance",
    "cad_truth",
    "side_normals",
    "convert_file",
    "bounds",
    "CAD_SUFFIXES",
    "DEFAULT_RESOLUTION",
    "voxel_size_for",
    "DEFAULT_DEFLECTION_VOXELS",
    "DEFAULT_EXACT_LIMIT",
]

logger = logging.getLogger(__name__)

#: Voxels across the largest extent when no voxel size is given (as the mesh converter).
DEFAULT_RESOLUTION = 256
#: Default chordal deflection, in voxels.
DEFAULT_DEFLECTION_VOXELS = 0.05
#: Most active voxels the exact pass takes on by default (about 0.2-3 ms each per process).
DEFAULT_EXACT_LIMIT = 1_000_000


class Assembly(StrEnum):
    """How the bodies of an assembly become grids."""

    UNION = "union"  #: one ``surface`` grid: the union of all bodies
    SEPARATE = "separate"  #: one grid per body, named after it


class CadSign(StrEnum):
    """How inside is decided.

    ``auto``: valid solids by the angle-weighted pseudonormal of their
    watertight, outward tessellations (Bærentzen & Aanæs 2005, exact there),
    several solids one by one and united by the voxelwise minimum; an invalid
    solid (when allowed) or any open body by generalized winding numbers
    (Jacobson et al. 2013), open bodies with a warning.
    ``winding``: generalized winding numbers for everything. ``unsigned``: no
    sign; the grid's class is ``unknown`` and its values are ``|d|``.
    """

    AUTO = "auto"
    WINDING = "winding"
    UNSIGNED = "unsigned"


# -- conversion -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CadSDF:
    """What :func:`cad_to_sdf` returns.

    Attributes
    ----------
    grids : GridSet
        ``surface`` (union) or one grid per body; metadata carries the budget.
    model : CadModel
    meshes : tuple of CadMesh
        The tessellation the distances came from (one per grid).
    budget : mapping
        ``tessellation``, ``voxel``, ``total`` (model units) and, in exact mode,
        ``exact_max_difference``/``exact_mean_difference`` (tessellated - exact,
        over active voxels).
    seconds : mapping
        Time per stage: ``read``, ``tessellate``, ``distance``, ``exact``.
    """

    grids: GridSet
    model: CadModel
    meshes: tuple
    budget: MappingProxyType
    seconds: MappingProxyType


def voxel_size_for(model: CadModel, resolution: int | None = None) -> float:
    """The largest extent of ``model``'s exact box over ``resolution`` (default 256), model units.

    Raises
    ------
    InvalidInputError
        If ``resolution`` is not a positive int, or the model has no extent.
    """
    res = DEFAULT_RESOLUTION if resolution is None else check_resolution(resolution)
    lo, hi = model.bounds()
    ext = float(np.max(hi - lo))
    if not ext > 0:
        raise InvalidInputError(f"{model.source}: the model has no extent, so no voxel size from a resolution")
    return ext / res


def _voxel_part(h: float, curvature: float) -> float:
    """Trilinear interpolation error of a distance field on a cell touching the surface.

    ``h^2/8 (|f_xx| + |f_yy| + |f_zz|)``; the Hessian's trace norm at distance
    ``d`` is at most ``K / (1 - K |d|)`` with ``K = max(|k1| + |k2|)``, and a cell
    touching the surface reaches ``|d| <= sqrt(3) h``. Capped by the Lipschitz
    bound ``sqrt(3)/2 h`` (a convex combination of 1-Lipschitz values).
    """
    cap = math.sqrt(3.0) / 2.0 * h
    reach = curvature * math.sqrt(3.0) * h
    if reach >= 1.0:
        return cap
    return min(h * h / 8.0 * curvature / (1.0 - reach), cap)


def _capped_curvature(h: float) -> float:
    """The curvature at and above which :func:`_voxel_part` is its cap: ``4 sqrt(3) / (13 h)``.

    ``h^2/8 K / (1 - sqrt(3) h K) = sqrt(3)/2 h`` solved for ``K``; a larger
    sampled curvature cannot change the budget, so the tessellation stops
    probing there.
    """
    return 4.0 * math.sqrt(3.0) / (13.0 * h) * (1.0 + 1e-9)  # a hair above: rounding must not leave it under


def _model_tolerance(model: CadModel) -> float:
    """Largest face, edge or vertex tolerance: how far the B-rep's own pieces may disagree."""
    from OCP.BRep import BRep_Tool
    from OCP.TopAbs import TopAbs_ShapeEnum

    kinds = (TopAbs_ShapeEnum.TopAbs_FACE, TopAbs_ShapeEnum.TopAbs_EDGE, TopAbs_ShapeEnum.TopAbs_VERTEX)
    # raw_shape: a reversal changes no tolerance, and asking for .shape could run the classifier.
    return max(BRep_Tool.MaxTolerance_s(b.raw_shape, k) for b in model.bodies for k in kinds)


@staged("CAD: exact B-rep distances")
def _exact_values(bodies, grid: Grid, *, ext_w: float, int_w: float, deflection: float, signed: bool,
                  workers: int | None, normals: bool = False, fill_interior: bool = False
                  ) -> tuple[Grid, dict, list]:
    """Replace a grid's active values by exact B-rep distances; re-derive activity.

    With ``normals``, also the three ``normal_*`` channel grids (see :func:`side_normals`).
    """
    from distmap.converters._cad_exact import exact_signed_distance

    h = grid.voxel_size
    ijk, old = grid.active_ijk()
    xyz = grid.transform.index_to_world(ijk.astype(np.float64))
    upper = np.abs(old) + 2.0 * deflection + 1e-9 * h
    d, _, _, grad = exact_signed_distance(bodies, xyz, upper=upper, workers=workers)
    if not signed:
        d = np.abs(d)
    elif any(b.kind.value == "open" for b in bodies):
        # Open bodies have no exact inside: keep the tessellated route's sign.
        d = np.where(old < 0, -np.abs(d), np.abs(d))
    diff = old - d
    background = ext_w * h
    active = (d < ext_w * h) & ((d > -int_w * h) | fill_interior)
    n = grid.leaf_count
    act = np.zeros(grid.leaf_active.shape, bool)
    # Inactive voxels keep their sign at the new background.
    values = np.where(np.asarray(grid.leaf_values) < 0, -background, background).astype(np.float32)
    leaf_of = np.searchsorted(_keys_of(grid.leaf_origins), _keys_of(ijk))
    local = ijk - grid.leaf_origins[leaf_of]
    new = np.where(active, d, np.where(d < 0, -background, background)).astype(np.float32)
    values[leaf_of, local[:, 0], local[:, 1], local[:, 2]] = new
    act[leaf_of, local[:, 0], local[:, 1], local[:, 2]] = active
    meta = dict(grid.metadata)
    stats = {"exact_max_difference": float(np.abs(diff).max()) if len(diff) else 0.0,
             "exact_mean_difference": float(np.abs(diff).mean()) if len(diff) else 0.0,
             "exact_voxels": int(len(d))}
    meta.update({f"cad_{k}": v for k, v in stats.items()})
    out = grid.replace(leaf_values=values.reshape(n, 8, 8, 8), leaf_active=act, background=background,
                       tile_values=np.full(grid.tile_count, -background), metadata=meta)
    channels = []
    if normals:
        if signed and any(b.kind.value == "open" for b in bodies):
            # Open bodies' exact gradients point away from the surface on both
            # sides; the signed field's gradient flips where the sign says inside.
            grad = grad * np.where(d < 0, -1.0, 1.0)[:, None]
        # No gradient on an edge or vertex itself: stored as 0, which side_normals skips.
        keep = leaf_of[active], local[active], np.nan_to_num(grad[active], nan=0.0)
        for axis, nm in enumerate("xyz"):
            v = np.zeros(grid.leaf_active.shape, np.float32)
            a = np.zeros(grid.leaf_active.shape, bool)
            v[keep[0], keep[1][:, 0], keep[1][:, 1], keep[1][:, 2]] = keep[2][:, axis]
            a[keep[0], keep[1][:, 0], keep[1][:, 1], keep[1][:, 2]] = True
            channels.append(Grid(grid.leaf_origins, v, a, transform=grid.transform, background=0.0,
                                 grid_class=GridClass.UNKNOWN, name=f"{grid.name}_normal_{nm}" if grid.name != "surface"
                                 else f"normal_{nm}",
                                 metadata={"description": f"{nm} of the unit gradient of the exact B-rep distance "
                                                          "at voxel centres (distmap.converters.cad.side_normals)"}))
    return out, stats, channels


def _keys_of(ijk: np.ndarray) -> np.ndarray:
    from distmap.formats.grid import block_keys

    return block_keys(ijk.astype(np.int64) >> 3)


def _unsigned(grid: Grid) -> Grid:
    """A level set's magnitude as an unsigned distance grid (class ``unknown``, no inside tiles)."""
    values = np.abs(np.asarray(grid.leaf_values))
    return Grid(grid.leaf_origins, values, grid.leaf_active, transform=grid.transform,
                background=grid.background, grid_class=GridClass.UNKNOWN, name=grid.name,
                metadata=dict(grid.metadata))


def _disjoint_groups(mesh, n_bodies: int) -> list[list[int]]:
    """Bodies in groups whose bounding boxes are pairwise disjoint (greedy, largest first)."""
    lo = np.full((n_bodies, 3), np.inf)
    hi = np.full((n_bodies, 3), -np.inf)
    for b in range(n_bodies):
        t = mesh.triangles[mesh.body_ids == b]
        if len(t):
            v = mesh.vertices[np.unique(t)]
            lo[b], hi[b] = v.min(0), v.max(0)
    size = (hi - lo).prod(1)
    groups: list[list[int]] = []
    for b in np.argsort(-size):
        for g in groups:
            if all(((lo[b] > hi[o]) | (hi[b] < lo[o])).any() for o in g):
                g.append(int(b))
                break
        else:
            groups.append([int(b)])
    return [sorted(g) for g in groups]


def _group_grids(mesh, groups: list[list[int]], convert, h: float) -> list:
    """``[convert(g) for g in groups]``, on threads of their own when that is faster.

    Each group on its own thread with single-threaded kernels
    (:func:`distmap._threads.thread_map`) when the groups are small, where waking
    OpenMP threads for each parallel loop costs more than the loops, or
    balanced; a dominant group is faster with parallel kernels. Measured at 64
    / 256 voxels, one after the other against threads: ``occt_Motor-c.brep``
    (largest group 37% of the area) 0.135 / 0.83 s against 0.073 / 0.63 s;
    ``pythonocc_as1-oc-214.stp`` (54%) 0.100 / 0.90 s against 0.081 / 1.13 s.
    """
    from distmap.converters._kernels.topology import face_geometry

    tri_area = face_geometry(mesh.vertices, mesh.triangles)[1] / (h * h)
    body_area = np.bincount(mesh.body_ids, tri_area, minlength=max(max(g) for g in groups) + 1)
    area = np.array([body_area[g].sum() for g in groups])  # in voxel faces
    order = np.argsort(-area, kind="stable")  # largest first, so that the threads finish together
    if area.sum() < 30_000 or area.max() <= 0.45 * area.sum():
        grids = thread_map(convert, [groups[k] for k in order])
    else:
        grids = [convert(groups[k]) for k in order]
    out = [None] * len(groups)  # in group order, as the union expects
    for k, grid in zip(order, grids):
        out[k] = grid
    return out


def _tile_blocks(grid: Grid) -> np.ndarray:
    """Block coordinates (ijk >> 3) of every level-1 block a grid's inside tiles cover, (B, 3) int64."""
    from distmap.formats.grid import TILE_SPANS

    out = []
    for origin, level in zip(grid.tile_origins.astype(np.int64), grid.tile_levels):
        n = TILE_SPANS[int(level)] // 8
        if n == 1:
            out.append(origin[None] >> 3)
            continue
        r = np.arange(n)
        out.append(np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3) + (origin >> 3))
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _union_grids(grids: list[Grid], *, ext_w: float, int_w: float, fill_interior: bool, name: str) -> Grid:
    """CSG union of level sets on one transform: voxelwise minimum (Ricci 1973; OpenVDB ``csgUnion``).

    Each grid contributes its own leaves, matched to the union's by block key
    (no voxel lookups), and its inside tiles at the union's other leaves (one
    lookup per leaf: a tile covers whole leaves); elsewhere it is outside,
    ``+background``, which the minimum ignores. Inside tiles are the union of
    the inputs' inside blocks that no leaf covers, folded back into level-2/3
    tiles where complete.
    """
    from distmap.converters._band import merge_tiles
    from distmap.formats.grid import LEAF_DIM, block_keys

    h = grids[0].voxel_size
    background = ext_w * h
    every = np.concatenate([g.leaf_origins.astype(np.int64) for g in grids])
    # Keys order blocks as their rows sort (lexicographically), so this is np.unique(axis=0), faster.
    keys, first = np.unique(block_keys(every >> 3), return_index=True)
    origins = every[first]
    # float32 like the inputs: their minimum is exact, and the float64 background
    # it starts from is only kept where the result is inactive (reset below).
    values = np.full((len(origins), 512), background, np.float32)
    for g in grids:
        own = np.searchsorted(keys, block_keys(g.leaf_origins.astype(np.int64) >> 3))
        if len(own):
            values[own] = np.minimum(values[own], np.asarray(g.leaf_values, np.float32).reshape(-1, 512))
        if g.tile_count:
            rest = np.ones(len(origins), bool)
            rest[own] = False
            rest = np.flatnonzero(rest)
            tv = g.values_at_ijk(origins[rest])  # no leaf of g there: its tile's value, or background
            tiled = tv < 0
            sel = rest[tiled]
            values[sel] = np.minimum(values[sel], tv[tiled].astype(np.float32)[:, None])
    # Inputs store their background rounded to float32 (from a voxel size that may
    # differ from ours in the last bit): a value within 1e-6 of it is background.
    ext_bg = background * (1.0 - 1e-6)
    int_bg = int_w * h * (1.0 - 1e-6)
    if fill_interior:
        active = values < ext_bg
    else:
        active = (values < ext_bg) & (values > -int_bg)
    values[~active & (values < 0)] = -background
    values[~active & (values >= 0)] = background
    inside = np.concatenate([_tile_blocks(g) for g in grids])
    if len(inside):
        inside = np.unique(inside, axis=0)
        inside = inside[~np.isin(block_keys(inside), keys)]
    t_o, t_l = merge_tiles(inside * LEAF_DIM, np.ones(len(inside), np.uint8)) if len(inside) else (
        np.zeros((0, 3), np.int32), np.zeros(0, np.uint8))
    meta = dict(grids[0].metadata)
    meta["cad_union"] = f"voxelwise minimum of {len(grids)} per-body level sets"
    return Grid(origins, values.reshape(-1, 8, 8, 8), active.reshape(-1, 8, 8, 8), transform=grids[0].transform,
                background=background, grid_class=GridClass.LEVEL_SET, name=name, tile_origins=t_o,
                tile_levels=t_l, tile_values=np.full(len(t_o), -background), tile_active=np.zeros(len(t_o), bool),
                metadata=meta)


def _convert_bodies(bodies, *, name, h, ext_w, int_w, fill_interior, sign, deflection, angle, exact,
                    workers, timings, normals=False, exact_limit=DEFAULT_EXACT_LIMIT, box=None):
    from distmap.converters import mesh as _mesh
    from distmap.converters._cad_mesh import tessellate_bodies

    t0 = time.perf_counter()
    mesh = tessellate_bodies(bodies, deflection=deflection, angle=angle, curvature_enough=_capped_curvature(h))
    timings["tessellate"] += time.perf_counter() - t0
    if mesh.triangle_count == 0:
        raise InvalidInputError(f"body {name!r}: the tessellation has no triangle (faces of zero area?)")
    has_open = any(b.kind.value == "open" for b in bodies)
    all_valid = all(b.valid for b in bodies)
    margin = 2.0 * mesh.achieved_deflection / h + 0.01 if exact else 0.0
    widths = dict(voxel_size=h, half_width=max(ext_w, int_w), exterior_width=ext_w + margin,
                  interior_width=int_w + margin, fill_interior=fill_interior, ijk_box=box)
    t0 = time.perf_counter()
    if sign is CadSign.WINDING or has_open or not all_valid:
        # Open or invalid bodies: generalized winding numbers (Jacobson et al.
        # 2013) are robust to holes, flips and overlaps.
        res = _mesh.mesh_to_sdf(mesh.vertices, mesh.triangles, sign="winding", name=name, **widths)
        grid, method = res.grid, res.sign.value
    else:
        # Valid solids, each welded along its edges: closed and outward by
        # construction, so the angle-weighted pseudonormal sign is exact per body
        # (Baerentzen & Aanaes 2005) and needs no mesh diagnostics. It stays exact
        # for bodies with disjoint bounding boxes in one mesh (a point inside one
        # is nearer its boundary than any other body), so such bodies share a
        # call; groups are united by the voxelwise minimum, which keeps contact
        # faces between touching parts right (one mesh of all parts would need
        # winding numbers there, several times slower).
        def group_grid(group):
            t = mesh.triangles[np.isin(mesh.body_ids, group)]
            used, tri = np.unique(t, return_inverse=True)
            return _mesh.mesh_to_sdf(mesh.vertices[used], tri.reshape(-1, 3).astype(np.int32),
                                     sign="pseudonormal", name=name, **widths).grid

        groups = _disjoint_groups(mesh, len(bodies))
        per_group = [group_grid(groups[0])] if len(groups) == 1 else _group_grids(mesh, groups, group_grid, h)
        method = "pseudonormal"
        if len(per_group) == 1:
            grid = per_group[0]
        else:
            grid = _union_grids(per_group, ext_w=ext_w + margin, int_w=int_w + margin, fill_interior=fill_interior,
                                name=name)
            method = f"pseudonormal per group of disjoint bodies ({len(per_group)}), union by minimum"
    timings["distance"] += time.perf_counter() - t0
    stats = {}
    channels = []
    if exact:
        if grid.active_voxels > exact_limit:
            raise ResourceLimitError(
                f"the exact pass would query {grid.active_voxels:,} voxels (about 1 ms each per process), over "
                f"exact_limit={exact_limit:,}; use a larger voxel size, or raise exact_limit")
        t0 = time.perf_counter()
        grid, stats, channels = _exact_values(
            bodies, grid, ext_w=ext_w, int_w=int_w, deflection=mesh.achieved_deflection,
            signed=sign is not CadSign.UNSIGNED, workers=workers, normals=normals, fill_interior=fill_interior)
        timings["exact"] += time.perf_counter() - t0
    if sign is CadSign.UNSIGNED:
        grid = _unsigned(grid)
    return grid, mesh, method, stats, channels


@staged("CAD: signed distances")
def cad_to_sdf(
    source,
    *,
    voxel_size: float,
    half_width: float = 3.0,
    exterior_width: float | None = None,
    interior_width: float | None = None,
    fill_interior: bool = False,
    exact: bool = False,
    assembly: Assembly | str = Assembly.UNION,
    sign: CadSign | str = CadSign.AUTO,
    deflection: float | None = None,
    angle: float = 0.5,
    allow_invalid: bool = False,
    normals: bool = False,
    workers: int | None = None,
    exact_limit: int = DEFAULT_EXACT_LIMIT,
    unit: str = "mm",
    ijk_box=None,
) -> CadSDF:
    """Narrow-band signed distance grid of a CAD model, with its error budget.

    Parameters
    ----------
    source : CadModel, path-like, build123d object or OCP shape
        See :func:`as_cad_model`.
    voxel_size : float
        Voxel edge, model units. Cost grows as ``1 / voxel_size**2`` (and, in
        exact mode, about 0.1-2 ms per active voxel per process).
    half_width, exterior_width, interior_width, fill_interior
        Band widths in voxels and interior fill, as :func:`~distmap.converters.mesh.mesh_to_sdf`.
    exact : bool
        Recompute active voxels from the B-rep (slow; for small parts and validation).
    assembly : Assembly or str
        ``union`` (one ``surface`` grid) or ``separate`` (one grid per body).
    sign : CadSign or str
        ``auto``, ``winding`` or ``unsigned``.
    deflection : float, optional
        Chordal deflection, model units; default 0.05 voxel.
    angle : float
        Angular deflection of the tessellation, radians.
    allow_invalid : bool
        Convert bodies that fail BRepCheck (reported in the metadata) instead of refusing.
    normals : bool
        Also store the exact normal channel: grids ``normal_x``, ``normal_y``,
        ``normal_z`` (class ``unknown``, the surface's active voxels) holding the
        unit gradient of the exact B-rep distance at each voxel centre, for
        :func:`side_normals`. Needs the exact pass, so it implies ``exact=True``
        (its cost). Near creases it cuts the mean normal error about tenfold
        against central differences (``bench/bench_cad.py``).
    workers : int, optional
        Processes for exact mode (default: all CPUs for large jobs).
    exact_limit : int
        Most active voxels the exact pass may query.
    unit : str
        Unit of in-memory shapes (see :func:`as_cad_model`).
    ijk_box : ((i0, j0, k0), (i1, j1, k1)), optional
        Convert only the leaves inside this inclusive index box (on 8^3 leaf
        boundaries; :func:`~distmap.converters._band.check_ijk_box`), for splitting
        one large part across workers (:mod:`distmap.converters.split`). The whole
        model is tessellated in every part (the tessellation depends on the voxel
        size and the shape, not on the box) and the mesh converter clips its band
        to the box; its distances and signs (pseudonormal, winding) are decided
        voxel by voxel, so the parts of boxes that tile space stitch into the
        whole conversion bit for bit. Not with ``exact`` or ``normals``: the exact
        pass is for small parts (``exact_limit``), and the split is for large ones.

    Returns
    -------
    CadSDF

    Raises
    ------
    InvalidInputError
        Bad options (an ``ijk_box`` off leaf boundaries, or with ``exact`` or
        ``normals``), an empty model, invalid bodies (unless ``allow_invalid``).
    ResourceLimitError
        From the mesh converter when the band is too large; in exact mode when
        the band has more than ``exact_limit`` active voxels.
    """
    box = None
    if ijk_box is not None:
        from distmap.converters._band import check_ijk_box

        box = check_ijk_box(ijk_box)
        if exact is True or normals is True:
            raise InvalidInputError(
                "ijk_box cannot be combined with exact=True or normals=True: the exact pass queries the B-rep at "
                "every active voxel and is meant for small parts (exact_limit), a split for large ones; convert "
                "the whole part in exact mode, or split the tessellated route")
    t_read = time.perf_counter()
    model = as_cad_model(source, unit=unit)
    t_read = time.perf_counter() - t_read
    h = check_voxel_size(voxel_size)
    assembly = coerce_choice(Assembly, assembly, "assembly")
    sign = coerce_choice(CadSign, sign, "sign")
    for flag, nm in ((exact, "exact"), (fill_interior, "fill_interior"), (allow_invalid, "allow_invalid"),
                     (normals, "normals")):
        if not isinstance(flag, (bool, np.bool_)):
            raise InvalidInputError(f"{nm} must be True or False, got {flag!r}")
    hw = float(half_width)
    ext_w = hw if exterior_width is None else float(exterior_width)
    int_w = hw if interior_width is None else float(interior_width)
    for w, nm in ((hw, "half_width"), (ext_w, "exterior_width"), (int_w, "interior_width")):
        if not (math.isfinite(w) and w >= 1.0):
            raise InvalidInputError(f"{nm} must be at least 1 voxel, got {w!r}")
    defl = DEFAULT_DEFLECTION_VOXELS * h if deflection is None else check_voxel_size(deflection, name="deflection")
    angle = check_voxel_size(angle, name="angle")
    invalid = [b for b in model.bodies if not b.valid]
    if invalid and not allow_invalid:
        b = invalid[0]
        faces = f"; failing faces {list(b.invalid_faces)[:10]}" if b.invalid_faces else ""
        raise InvalidInputError(
            f"{model.source}: {len(invalid)} of {len(model.bodies)} bodies fail BRepCheck (first: {b.name!r}{faces}); "
            "pass allow_invalid=True to convert anyway")
    for note in model.warnings:
        logger.warning("%s: %s", model.source, note)
    if model.open_bodies and sign is CadSign.AUTO:
        logger.warning("%s: %d open bodies: signs from generalized winding numbers", model.source, model.open_bodies)

    timings = {"read": t_read, "tessellate": 0.0, "distance": 0.0, "exact": 0.0}
    groups = [(b.name, [b]) for b in model.bodies] if assembly is Assembly.SEPARATE else [("surface", list(model.bodies))]
    exact = bool(exact) or bool(normals)
    grids, meshes, all_stats, methods, extra = [], [], [], [], []
    for gname, bodies in groups:
        grid, mesh, method, stats, channels = _convert_bodies(
            bodies, name=gname, h=h, ext_w=ext_w, int_w=int_w, fill_interior=bool(fill_interior), sign=sign,
            deflection=defl, angle=angle, exact=exact, workers=workers, timings=timings, normals=bool(normals),
            exact_limit=int(exact_limit), box=box)
        extra += channels
        grids.append(grid)
        meshes.append(mesh)
        all_stats.append(stats)
        methods.append(method)
    tess = max(m.achieved_deflection for m in meshes)
    curvature = max(m.curvature for m in meshes)
    # float32 storage: half an ulp of the largest stored magnitude.
    rounding = float(np.spacing(np.float32(max(ext_w, int_w) * h)))
    vox = _voxel_part(h, curvature)
    tol = _model_tolerance(model)
    centre = rounding if exact else tess + tol + rounding
    budget = {"tessellation": 0.0 if exact else tess, "tolerance": 0.0 if exact else tol, "voxel": vox,
              "centres": centre, "total": centre + vox}
    if exact:
        budget["exact_max_difference"] = max(s["exact_max_difference"] for s in all_stats)
        budget["exact_mean_difference"] = float(np.mean([s["exact_mean_difference"] for s in all_stats]))
    meta = {
        "converter": "distmap.converters.cad",
        "source_path": model.source,
        "source_format": model.format,
        "unit": model.unit,
        "source_unit": model.source_unit or "",
        "cad_bodies": len(model.bodies),
        "cad_solids": model.solids,
        "cad_open_bodies": model.open_bodies,
        "cad_invalid_bodies": len(invalid),
        "cad_exact": bool(exact),
        "cad_sign": sign.value,
        "cad_sign_method": methods[0] if sign is not CadSign.UNSIGNED else "unsigned",
        "cad_deflection_requested": float(defl),
        "cad_deflection_achieved": float(tess),
        "cad_angle": float(angle),
        "cad_triangles": int(sum(m.triangle_count for m in meshes)),
        "cad_curvature_max": float(curvature),
        "cad_error_tessellation": budget["tessellation"],
        "cad_error_tolerance": budget["tolerance"],
        "cad_error_voxel": budget["voxel"],
        "cad_error_centres": budget["centres"],
        "cad_error_budget": budget["total"],
        "cad_warnings": "; ".join(model.warnings),
    }
    out = []
    for g, stats in zip(grids, all_stats):
        m = dict(g.metadata)
        m.update(meta)
        m.update({f"cad_{k}": v for k, v in stats.items()})
        out.append(g.replace(metadata=m))
    return CadSDF(grids=GridSet(out + extra, metadata=meta), model=model, meshes=tuple(meshes),
                  budget=MappingProxyType(budget), seconds=MappingProxyType(timings))


def side_normals(grids: GridSet, xyz, *, surface: str = "surface", cone_deg: float = 25.0) -> np.ndarray:
    """Normals at world points from the exact normal channel (``cad_to_sdf(..., normals=True)``).

    For each point, the 8 voxel centres around it each carry the exact distance
    ``d_i`` and the unit gradient ``g_i`` of the B-rep distance. The corner whose
    tangent plane best explains the point, ``argmin |d_i + g_i . (p - c_i)|``,
    names the face the point is on; the normal is the trilinear blend of the
    corners whose gradient lies within ``cone_deg`` of that corner's, normalised.
    On smooth surface every corner agrees and the blend is a trilinear
    interpolation of exact normals; at a crease, corners that see the other face
    are left out, so the normal does not smear across the edge as central
    differences do. Measured on the shared CAD parts at 64 voxels across
    (``bench/bench_cad.py``): mean error 0.6 deg against 5.5 deg for CD2 on
    ``occt_screw.step``, 0.9 against 8.8 deg on ``trimesh_featuretype.step``,
    0.002 against 0.06 deg on the sphere.

    Parameters
    ----------
    grids : GridSet
        With ``surface`` (or ``surface``-named level set) and ``normal_x/y/z``
        (``<surface>_normal_x`` ... for a separate body's grid).
    xyz : (M, 3) array_like of float
        World points, normally on or near the surface.
    surface : str
        Name of the level set.
    cone_deg : float
        Gradients within this angle of the chosen corner's are blended.

    Returns
    -------
    (M, 3) float64
        Unit normals; NaN where no corner is active.
    """
    g = grids[surface]
    prefix = "normal_" if surface == "surface" else f"{surface}_normal_"
    try:
        comp = [grids[prefix + a] for a in "xyz"]
    except KeyError as exc:
        raise InvalidInputError(f"no exact normal channel {prefix}x/y/z in the grid set; convert with normals=True") from exc
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    uvw = g.transform.world_to_index(p)
    base = np.floor(uvw).astype(np.int64)
    frac = uvw - base
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    ijk = (base[:, None, :] + corners[None]).reshape(-1, 3)
    d8 = g.values_at_ijk(ijk).reshape(-1, 8)
    g8 = np.nan_to_num(np.stack([c.values_at_ijk(ijk) for c in comp], -1).reshape(-1, 8, 3), nan=0.0)
    act = g.is_active_ijk(ijk).reshape(-1, 8) & (np.einsum("mki,mki->mk", g8, g8) > 0.5)
    c8 = g.transform.index_to_world(ijk.astype(np.float64)).reshape(-1, 8, 3)
    w = np.ones((len(p), 8))
    for n, (i, j, k) in enumerate(corners):
        w[:, n] = ((frac[:, 0] if i else 1 - frac[:, 0]) * (frac[:, 1] if j else 1 - frac[:, 1])
                   * (frac[:, 2] if k else 1 - frac[:, 2]))
    return _blend_side_normals(p, c8, d8, g8, w, act, cone_deg)


def _blend_side_normals(p, c8, d8, g8, w, act, cone_deg: float) -> np.ndarray:
    """The :func:`side_normals` rule on (M, 8) corner arrays: plane-chosen corner, cone-limited blend."""
    resid = np.abs(d8 + np.einsum("mki,mki->mk", p[:, None, :] - c8, g8))
    resid = np.where(act, resid, np.inf)
    best = g8[np.arange(len(p)), np.argmin(resid, axis=1)]
    agree = act & (np.einsum("mki,mi->mk", g8, best) >= math.cos(math.radians(float(cone_deg))))
    n = np.einsum("mk,mki->mi", w * agree + 1e-12 * agree, g8)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0, n / norm, np.nan)


def convert_file(
    path,
    *,
    voxel_size: float | None = None,
    half_width: float = 3.0,
    voxel_unit: str | None = None,
    resolution: int | None = None,
    exact: bool | None = None,
    sign: str | None = None,
    interior: str | None = None,
    assembly: str | None = None,
    unit: str | None = None,
    deflection: float | None = None,
    allow_invalid: bool | None = None,
    normals: bool | None = None,
    workers: int | None = None,
    ijk_box=None,
) -> GridSet:
    """Read a CAD file and convert it (the dispatcher's entry point).

    Parameters
    ----------
    path : path-like
        ``.step``, ``.stp``, ``.iges``, ``.igs``, ``.brep``, ``.brp`` or a build123d ``.py``.
    voxel_size : float, optional
        In ``voxel_unit`` if given, else in the model's unit (the file's, or mm).
        Default: the largest extent of the model's exact bounding box over ``resolution``.
    voxel_unit : str, optional
        Unit of ``voxel_size`` (``mm``, ``cm``, ``m``, ``in``, ``ft``, ``um``).
    resolution : int, optional
        Voxels across the largest extent when no ``voxel_size`` is given (default 256);
        the box is the one ``distmap batch`` sizes CAD from (:func:`bounds`).
    interior : str, optional
        ``band`` (default) or ``fill``.
    exact, sign, assembly, deflection, allow_invalid, normals, workers
        As :func:`cad_to_sdf`; ``deflection`` in model units.
    unit : str, optional
        Convert the geometry to this unit (see :func:`read_cad`); None or ``model``
        keep the file's own (the command line's default is ``mm``).
    ijk_box : optional
        As :func:`cad_to_sdf`: only the leaves of this index box (for a split
        conversion; the voxel size must then be the same in every part).

    Raises
    ------
    InvalidInputError, FormatError
        Naming the file.
    """
    p = Path(path)
    if resolution is not None:
        if voxel_size is not None:
            raise InvalidInputError(f"{p}: give voxel_size or resolution, not both")
        check_resolution(resolution)  # before reading the file
    if ijk_box is not None:
        from distmap.converters._band import check_ijk_box

        check_ijk_box(ijk_box)  # before reading the file
        if exact or normals:
            raise InvalidInputError(f"{p}: ijk_box cannot be combined with exact or normals (see cad_to_sdf)")
    try:
        model = read_cad(p, unit=None if unit == "model" else unit)
    except (InvalidInputError, FormatError) as exc:
        if str(p) in str(exc):
            raise
        raise type(exc)(f"{p}: {exc}") from exc
    if interior not in (None, "band", "fill"):
        raise InvalidInputError(f"interior must be 'band' or 'fill', got {interior!r}")
    if voxel_size is None:
        h = voxel_size_for(model, resolution)
    else:
        h = check_voxel_size(voxel_size)
        if voxel_unit is not None:
            h = to_model_units(h, voxel_unit, model.unit)
    try:
        res = cad_to_sdf(
            model, voxel_size=h, half_width=half_width, fill_interior=interior == "fill", exact=bool(exact),
            assembly=assembly or Assembly.UNION, sign=sign or CadSign.AUTO, deflection=deflection,
            allow_invalid=bool(allow_invalid), normals=bool(normals), workers=workers, ijk_box=ijk_box)
    except InvalidInputError as exc:
        if str(p) in str(exc):
            raise
        raise type(exc)(f"{p}: {exc}") from exc
    return res.grids


def clip_refusal(*, exact=False, normals=False, **options) -> str | None:
    """Why a conversion with these options cannot convert one ``ijk_box``, or None.

    The tessellated route clips exactly; ``exact`` and ``normals`` query the B-rep at
    every active voxel and refuse a box (:func:`cad_to_sdf`), so batch refuses to split
    them at planning rather than fail every part. Other options do not matter.
    """
    on = [name for name, value in (("exact", exact), ("normals", normals)) if value is True]
    if not on:
        return None
    return (f"{' and '.join(on)}=True queries the B-rep at every active voxel and cannot convert one index box "
            "(ijk_box); only the tessellated route can")


def bounds(path, *, unit: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World bounds of a CAD file in the unit :func:`convert_file` converts it in.

    What ``distmap batch`` probes to plan a split (:mod:`distmap.converters.split`):
    the model's exact bounding box (:meth:`CadModel.bounds`), in the file's own unit
    (or ``unit``), so a bare voxel size and these bounds agree with the converter's.
    Reads the whole file (and runs a script).

    Returns
    -------
    lo, hi : (3,) float64

    Raises
    ------
    InvalidInputError, FormatError
        As :func:`read_cad`.
    """
    return read_cad(path, unit=unit).bounds()
