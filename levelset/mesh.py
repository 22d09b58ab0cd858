"""Triangle meshes from level sets: adaptive dual contouring, and how far a mesh lies
from the grid's zero set and from a source mesh.

:func:`extract_mesh` is dual contouring (Ju, Losasso, Schaefer & Warren, *Dual
contouring of Hermite data*, SIGGRAPH 2002) of the trilinear interpolant of the grid's
values: the Hermite data are the exact crossings of that field on the voxel edges and
its gradient there; each cell's vertex minimises the quadric error of those tangent
planes (kept inside the cell), so a crease or corner that the grid resolves comes out
sharp instead of cut, as a marching-cubes or averaged vertex would. A cell crossed by
several sheets gets one vertex per sheet (Schaefer, Ju & Warren, *Manifold dual
contouring*, TVCG 2007), which keeps the mesh manifold. ``adaptivity`` merges cells
inside each 8^3 leaf block, as OpenVDB's ``volumeToMesh`` does, into 2^3, 4^3 and 8^3
octree nodes wherever Ju et al.'s topological safety test passes, the merged vertex lies
within a bound that grows with ``adaptivity`` of every tangent plane it replaces, the
node is no corner or tip (its quadric not of full rank, and no voxel in it ends a spike
one voxel thin: one whose sign differs from five of its six neighbours) and a smooth
node's normals stay within a cone: flat regions become large triangles, straight creases
merge along their length, tips and tight bends keep their cells.

:func:`zero_set_distance` measures a mesh against the grid's own zero set (vertices and
face samples projected onto it by Newton steps on the trilinear field), and
:func:`hausdorff` two meshes against each other (dense samples of both, exact
point-triangle distances through distmap's BVH).

Kernels: :mod:`distmap.levelset._mesh_native` (C++, OpenMP, GIL released).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, block_keys
from distmap.levelset import _keys
from distmap.levelset._io import check_level_set

__all__ = [
    "TriangleMesh",
    "extract_mesh",
    "adaptivity_tolerance",
    "adaptivity_min_cos",
    "ZeroSetDistance",
    "zero_set_distance",
    "HausdorffDistance",
    "hausdorff",
    "surface_samples",
    "recorded_source",
    "source_mesh_of",
]

#: Eigenvalues of a quadric under this fraction of its largest are dropped (Ju et al.
#: 2002, sec. 2.3): a nearly flat cell's vertex stays at its crossings' mean instead of
#: sliding along the plane.
_QEF_RELATIVE_CUTOFF = 0.05

#: The 26 block neighbours (ghost blocks give cells at a leaf's border their corners).
_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) != (0, 0, 0)], dtype=np.int64)


class TriangleMesh(NamedTuple):
    """A triangle mesh in world units.

    Attributes
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
        Counter-clockwise seen from outside (normals point out of the negative inside).
    """

    vertices: np.ndarray
    faces: np.ndarray


def adaptivity_tolerance(adaptivity: float) -> float:
    """The error bound, in voxels, that ``adaptivity`` stands for:
    ``sqrt(adaptivity) (5.2 + 4 adaptivity) / 3`` (0.89 at 0.2, 1.70 at 0.5, 3.07 at 1).

    0 merges nothing. A merged node's vertex must lie within this distance of every
    tangent plane of the crossings it replaces. The scale was fitted so that at OpenVDB's
    settings 0.2 and 0.5 the meshes have fewer triangles than ``volumeToMesh``'s and a
    smaller Hausdorff distance to the source (see bench/bench_levelset_mesh.py). It was
    ``2 sqrt(adaptivity)`` until the ends of one-voxel spikes kept their cells (Bob's
    tuft, cut back 2.5 voxels by merged nodes): that costs triangles at tips, which a
    larger bound at 0.5 wins back on flat parts (Bob: 2448 triangles against OpenVDB's
    2454; 2 sqrt gave 2648), while at 0.2 the old bound keeps the bunny's ears and the
    knight within 1.1x OpenVDB's distance (2.4 sqrt gave the bunny 1.60 voxels against
    1.35; 3.4 adaptivity gave the knight 2.01 against 1.82 and the sphere more triangles).
    """
    a = float(adaptivity)
    return math.sqrt(a) * (5.2 + 4.0 * a) / 3.0


#: A quadric with three eigenvalues over this fraction of the largest is a corner or tip:
#: such a node is not merged and such a cell keeps its own vertex (``_KEEP_CORNERS``).
#: Measured at adaptivity 0.2 and 0.5 on fandisk, bunny, knight, joint, spot, armadillo:
#: 0.1 with kept corners gave fewer triangles and smaller distances than 0.05 without;
#: 0.02 and 0.01 kept more tips but cost 15-60 % more triangles.
_RANK_CUTOFF = 0.1
#: The normal cone applies to smooth (rank-1) nodes only: applied to creases too it cut
#: merging along them without helping at tips (measured on bob, knight, bunny).
_CONE_ALL = False
#: Cells holding a corner or tip keep their own vertex when their neighbours merge.
_KEEP_CORNERS = True


def adaptivity_min_cos(adaptivity: float) -> float:
    """Cosine of the widest angle a merged node's normals may make with their mean:
    ``200 adaptivity`` degrees (40 at 0.2, 100 at 0.5, no limit from 0.9).

    The plane-distance bound alone lets a node merge across a tip the grid barely
    resolves (its tangent planes all pass near one point); the cone keeps those cells.
    """
    return math.cos(math.radians(min(180.0, 200.0 * float(adaptivity))))


def _check_level_set(grid) -> Grid:
    check_level_set(grid, need_active=False)
    if grid.leaf_count == 0:
        raise InvalidInputError(f"grid {grid.name!r} has no leaves, so no surface to mesh")
    return grid


def _blocks(grid: Grid):
    """Leaf values (N, 512) and the origins of leaves then ghosts, with ghost values.

    A ghost is a block next to a leaf that has none: its value is constant (a tile or the
    signed background), so one number stands for its 512 voxels.
    """
    b = grid.leaf_origins.astype(np.int64) >> 3
    keys = block_keys(b)
    nb = (b[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)
    nkeys = block_keys(nb)
    nkeys, first = _keys.unique_first(nkeys)
    # (a Grid keeps its leaves sorted by block key)
    ghost = nb[first[~_keys.member(keys, nkeys)]]
    ghost_origins = ghost * 8
    ghost_values = np.ascontiguousarray(grid.values_at_ijk(ghost_origins), dtype=np.float64)
    origins = np.ascontiguousarray(np.concatenate([grid.leaf_origins.astype(np.int32),
                                                   ghost_origins.astype(np.int32)]))
    values = np.ascontiguousarray(grid.leaf_values.reshape(grid.leaf_count, 512))
    return origins, values, ghost_values


def _finite_scalar(x, name: str, lo: float | None = None, hi: float | None = None) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number, got {x!r}") from None
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f" in [{lo}, {hi}]" if lo is not None and hi is not None else ""
        raise InvalidInputError(f"{name} must be a finite number{rng}, got {x!r}")
    return v


def extract_mesh(grid: Grid, *, adaptivity: float = 0.0, level: float = 0.0) -> TriangleMesh:
    """The surface ``{F = level}`` of a level set as a triangle mesh (adaptive dual contouring).

    Parameters
    ----------
    grid : Grid
        A level set (negative inside). Its values are used whether active or not; space
        with no leaf counts with the tile's or the background's value and sign.
    adaptivity : float
        0 (one vertex per crossed cell) to 1 (merge up to whole 8^3 leaf blocks where the
        surface is flat); OpenVDB's ``volumeToMesh`` scale. Merging stops where the
        merged vertex would leave a tangent plane of the merged cells by more than
        :func:`adaptivity_tolerance` voxels, at corners and tips, and where a smooth
        patch's normals leave the cone of :func:`adaptivity_min_cos`.
    level : float
        Iso-value, world units (0 is the surface).

    Returns
    -------
    TriangleMesh
        ``vertices`` (V, 3) float64 world, ``faces`` (F, 3) int64 oriented outward. The
        mesh is closed where the band is, and manifold (one vertex per sheet of a cell).

    Raises
    ------
    InvalidInputError
        If ``grid`` is not a level set, has no leaves, or an option is out of range.
    """
    grid = _check_level_set(grid)
    adaptivity = _finite_scalar(adaptivity, "adaptivity", 0.0, 1.0)
    level = _finite_scalar(level, "level")
    from distmap.levelset import _mesh_native

    origins, values, ghost_values = _blocks(grid)
    tol = adaptivity_tolerance(adaptivity) if adaptivity > 0 else -1.0
    v_idx, faces = _mesh_native.dual_contour(origins, values, ghost_values, level, tol,
                                             _QEF_RELATIVE_CUTOFF, 8 if adaptivity > 0 else 1,
                                             float(grid.background), float(grid.voxel_size),
                                             adaptivity_min_cos(adaptivity), _RANK_CUTOFF, _CONE_ALL,
                                             _KEEP_CORNERS)
    faces = _clean_faces(faces)
    # The vertices the faces use, in index order, and the faces renumbered onto them
    # (np.unique's values and inverse, by a mask rather than a sort).
    mask = np.zeros(len(v_idx), bool)
    mask[faces.reshape(-1)] = True
    used = np.flatnonzero(mask)
    faces = (np.cumsum(mask, dtype=np.int64) - 1)[faces].reshape(-1, 3)
    vertices = grid.transform.index_to_world(v_idx[used]) if used.size else np.zeros((0, 3))
    if np.linalg.det(grid.transform.linear) < 0:  # a mirroring transform turns the winding
        faces = faces[:, ::-1].copy()
    return TriangleMesh(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces))


def _clean_faces(faces: np.ndarray) -> np.ndarray:
    """Drop repeated triangles (merged nodes can emit one twice); a pair of opposite
    copies is a fin of zero volume and goes entirely."""
    if len(faces) == 0:
        return faces.reshape(0, 3).astype(np.int64)
    s = np.sort(faces, axis=1)
    nv = int(s[:, 2].max()) + 1
    if nv < (1 << 21):  # one int64 key per triangle: a 1-D sort, not a row sort
        key = (s[:, 0] << 42) | (s[:, 1] << 21) | s[:, 2]
    else:
        key = np.unique(s, axis=0, return_inverse=True)[1].reshape(-1)
    ks = np.sort(key)
    if not np.any(ks[1:] == ks[:-1]):
        return faces
    _, first, inv, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    keep = np.zeros(len(faces), bool)
    keep[first] = True
    dup = counts[inv] > 1
    if dup.any():
        # a parity of the cyclic order: even permutations keep the orientation
        r = np.argmin(faces, axis=1)
        rolled = np.take_along_axis(faces, (r[:, None] + np.arange(3)) % 3, axis=1)
        odd = rolled[:, 1] > rolled[:, 2]
        groups = inv[dup]
        n_odd = np.bincount(groups, weights=odd[dup], minlength=len(counts))
        n_even = np.bincount(groups, weights=~odd[dup], minlength=len(counts))
        fin = (n_odd > 0) & (n_even > 0)
        keep &= ~fin[inv]
    return faces[keep]


# -- distance from a mesh to the grid's zero set ---------------------------------------------


class ZeroSetDistance(NamedTuple):
    """Distance from mesh samples to the grid's zero set.

    Attributes
    ----------
    max, rms : float
        World units.
    max_voxels, rms_voxels : float
        The same in voxels.
    samples : int
        Points measured (vertices and face samples).
    """

    max: float
    rms: float
    max_voxels: float
    rms_voxels: float
    samples: int


#: Barycentric face samples: the centroid and three points towards the corners.
_FACE_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])


def zero_set_distance(grid: Grid, vertices, faces, *, level: float = 0.0, iterations: int = 12) -> ZeroSetDistance:
    """How far a mesh lies from the zero set ``{F = level}`` of the grid's trilinear field.

    Each sample (every vertex, four points per face) starts at ``|F - level| / |grad F|``
    and is refined by Newton steps ``x <- x - (F - level) grad F / |grad F|^2`` (Chopp,
    *Some improvements of the fast marching method*, SIAM J. Sci. Comput. 2001) on the
    trilinear field in index space, each step at most one voxel; the distance is how
    far the sample moved, in world units.

    Parameters
    ----------
    grid : Grid
        The level set.
    vertices : (V, 3) array_like of float, world units
    faces : (F, 3) array_like of int
    level : float
        Iso-value, world units.
    iterations : int
        Newton steps.

    Returns
    -------
    ZeroSetDistance
    """
    grid = _check_level_set(grid)
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    from distmap.levelset import _mesh_native

    origins, values, ghost_values = _blocks(grid)
    pts = np.concatenate([v, np.einsum("sk,fkd->fsd", _FACE_BARY, v[f]).reshape(-1, 3)]) if len(f) else v
    if len(pts) == 0:
        return ZeroSetDistance(0.0, 0.0, 0.0, 0.0, 0)
    x0 = np.ascontiguousarray(grid.transform.world_to_index(pts))
    x = x0.copy()
    for _ in range(int(iterations)):
        val, g = _mesh_native.sample(origins, values, ghost_values, x, float(grid.background))
        g2 = np.einsum("ij,ij->i", g, g)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(g2[:, None] > 0, ((val - level) / g2)[:, None] * g, 0.0)
        n = np.linalg.norm(step, axis=1)
        step *= np.minimum(1.0, 1.0 / np.maximum(n, 1e-300))[:, None]
        x = np.ascontiguousarray(x - step)
    d = np.linalg.norm(grid.transform.index_to_world(x) - pts, axis=1)
    h = grid.voxel_size
    mx, rms = float(d.max()), float(np.sqrt(np.mean(d * d)))
    return ZeroSetDistance(mx, rms, mx / h, rms / h, int(len(pts)))


# -- Hausdorff distance between two meshes ------------------------------------------------


class HausdorffDistance(NamedTuple):
    """Symmetric Hausdorff distance between meshes A and B, from dense samples.

    Attributes
    ----------
    hausdorff : float
        ``max(a_to_b_max, b_to_a_max)``, world units.
    a_to_b_max, a_to_b_rms : float
        Distance from samples of A to the surface of B.
    b_to_a_max, b_to_a_rms : float
        Distance from samples of B to the surface of A.
    samples_a, samples_b : int
    """

    hausdorff: float
    a_to_b_max: float
    a_to_b_rms: float
    b_to_a_max: float
    b_to_a_rms: float
    samples_a: int
    samples_b: int


def surface_samples(vertices, faces, *, spacing: float) -> np.ndarray:
    """Points covering a mesh's surface no more than about ``spacing`` apart.

    Every vertex, then on each triangle a regular barycentric lattice of ``k`` steps per
    side, ``k = ceil(longest edge / spacing)`` (so a sliver still gets its length covered).

    Returns
    -------
    (S, 3) float64
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0:
        return v.copy()
    t = v[f]
    longest = np.max(np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2), axis=1)
    k = np.clip(np.ceil(longest / spacing), 1, 64).astype(np.int64)
    out = [v]
    for kk in np.unique(k):
        sel = t[k == kk]
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        ok = i + j <= kk
        a, b = i[ok] / kk, j[ok] / kk
        bary = np.stack([1 - a - b, a, b], 1)
        out.append(np.einsum("sk,fkd->fsd", bary, sel).reshape(-1, 3))
    return np.concatenate(out)


def _distance_to(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    from distmap.converters._kernels.bvh import nearest_triangles, triangle_bvh

    tris = np.ascontiguousarray(vertices[faces].reshape(-1, 9), dtype=np.float64)
    bvh = triangle_bvh(tris)
    d2, _ = nearest_triangles(np.ascontiguousarray(points, dtype=np.float64), tris, *bvh, np.inf)
    return np.sqrt(d2)


def hausdorff(vertices_a, faces_a, vertices_b, faces_b, *, spacing: float) -> HausdorffDistance:
    """Symmetric Hausdorff distance between two triangle meshes.

    Both surfaces are sampled by :func:`surface_samples` at ``spacing``; each sample's
    distance to the other mesh is exact (closest point on the nearest triangle, Ericson,
    *Real-Time Collision Detection* 5.1.5, found through distmap's triangle BVH).

    Parameters
    ----------
    vertices_a, vertices_b : (V, 3) array_like of float
    faces_a, faces_b : (F, 3) array_like of int
    spacing : float
        Sample spacing, world units (a quarter voxel measures a grid's mesh well).

    Returns
    -------
    HausdorffDistance
    """
    spacing = _finite_scalar(spacing, "spacing")
    if spacing <= 0:
        raise InvalidInputError(f"spacing must be positive, got {spacing}")
    va, fa = np.asarray(vertices_a, np.float64).reshape(-1, 3), np.asarray(faces_a, np.int64).reshape(-1, 3)
    vb, fb = np.asarray(vertices_b, np.float64).reshape(-1, 3), np.asarray(faces_b, np.int64).reshape(-1, 3)
    if len(fa) == 0 or len(fb) == 0:
        raise InvalidInputError("both meshes need faces for a Hausdorff distance")
    sa = surface_samples(va, fa, spacing=spacing)
    sb = surface_samples(vb, fb, spacing=spacing)
    dab = _distance_to(sa, vb, fb)
    dba = _distance_to(sb, va, fa)
    return HausdorffDistance(
        float(max(dab.max(), dba.max())), float(dab.max()), float(np.sqrt(np.mean(dab**2))),
        float(dba.max()), float(np.sqrt(np.mean(dba**2))), int(len(sa)), int(len(sb)),
    )


def recorded_source(grid: Grid) -> str | None:
    """The mesh path a grid's metadata records as its source (``source_path``, when it
    names a mesh file), or None. Only the string: the file is not looked at."""
    from distmap.converters._mesh_io import MESH_SUFFIXES

    path = grid.metadata.get("source_path")
    if path is None or Path(str(path)).suffix.lower() not in MESH_SUFFIXES:
        return None  # none, or converted from something else (CAD, a scan, a scene)
    return str(path)


def source_mesh_of(grid: Grid, source: str | Path):
    """The mesh ``source``, as the mesh ``grid`` was converted from, in the grid's world units.

    ``distmap convert`` of a mesh records ``source_scale`` and the file's and the grid's
    ``source_unit``/``unit``: the mesh is scaled as the conversion scaled it. The path the
    grid records (:func:`recorded_source`) is never opened here: a grid is an input like
    any other, and no input chooses the files distmap reads; the caller names the file.

    Parameters
    ----------
    grid : Grid
        The level set (its metadata says how its source was scaled).
    source : path-like
        The mesh file.

    Returns
    -------
    distmap.converters._mesh_io.Mesh

    Raises
    ------
    InvalidInputError, FormatError
        If the file is missing or cannot be read as a mesh, or the grid's ``source_scale``
        is no positive number.
    """
    from distmap.converters._mesh_io import load_mesh
    from distmap.units import UNIT_MM

    meta = grid.metadata
    raw = meta.get("source_scale", 1.0) or 1.0
    try:
        scale = float(raw)
    except (TypeError, ValueError):
        scale = math.nan
    if not (math.isfinite(scale) and scale > 0):
        raise InvalidInputError(f"grid {grid.name!r} records source_scale {raw!r}, not a positive number: "
                                f"cannot scale {source} as the conversion did")
    mesh = load_mesh(source, scale=scale)
    unit, src_unit = meta.get("unit"), meta.get("source_unit")
    if unit in UNIT_MM and src_unit in UNIT_MM and unit != src_unit and scale == 1.0:
        f = UNIT_MM[src_unit] / UNIT_MM[unit]
        import dataclasses

        mesh = dataclasses.replace(mesh, vertices=mesh.vertices * f, scale=f)
    return mesh
