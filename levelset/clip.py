"""Keep the part of a level set inside a box or inside another grid.

Two ways to cut (:class:`Cut`):

* ``closed`` (default): the intersection of the level set with the region, a valid
  level set whose cut face is a surface with its own distance band. Values are
  ``max(phi, f)`` for the region's signed distance ``f`` (the box's exact one, or the
  ``like`` level set's trilinear samples): exact everywhere inside the result (the
  distance to the boundary of an intersection, from inside, is the smaller of the two
  distances) and outside wherever the nearest point of the result is not on the rim
  where the cut face meets the surface; near that rim, outside, ``max`` is only a
  lower bound (as OpenVDB's CSG). For a box those voxels (outside both the surface and
  the box) get the exact distance to the intersection: the nearest of its closest
  points on the surface inside the box, on a face inside the surface, and on the rims
  (a closest-point iteration in each face's plane). For a ``like`` grid they keep the
  bound; the summary counts them (``lower_bound_voxels``). The band is complete: every
  voxel within the half-width of the result's surface is active.
* ``openvdb``: OpenVDB's ``tools::clip`` (``tools/Clip.h``) as ``vdb_tool -clip`` runs it:
  the voxels inside the region keep their values and active states, everything else
  becomes exterior background. The world box is mapped to the index box
  ``[floor(min), floor(max)]`` of its corners, as OpenVDB does. The cut face is then a
  step from the interior to the background, not a distance band (OpenVDB warns that
  the result is "likely no longer a valid level set"); use it to match OpenVDB.

The region is a world box ``(x0, y0, z0, x1, y1, z1)``, or a grid ``like``: a level set
``like`` stands for its interior (what OpenVDB's docs advise for a level-set mask,
``sdfInteriorMask``), any other grid for the box of its active voxels.

Interior tiles are kept where the region holds them whole, dropped where it misses
them and split (down to voxels) where the cut crosses them, so no dense array of the
grid's box is built.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_OFFSETS, Grid, GridClass, GridSet
from distmap.levelset import _ops_native
from distmap.levelset._io import Outcome, history_metadata

__all__ = ["Cut", "clip", "clip_operation", "read_like", "box_sdf"]

_SPAN = {1: 8, 2: 128, 3: 4096}


class Cut(StrEnum):
    """How the cut face is made (see the module docstring)."""

    CLOSED = "closed"  #: intersection with the region's signed distance: a band across the cut
    OPENVDB = "openvdb"  #: OpenVDB's tools::clip: values kept inside, background outside


def box_sdf(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact signed distance (M,) from world points (M, 3) to the box ``[lo, hi]``."""
    c = 0.5 * (lo + hi)
    e = 0.5 * (hi - lo)
    q = np.abs(xyz - c) - e
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(1), 0.0)
    return outside + inside


def _check_bbox(bbox) -> np.ndarray:
    """``bbox`` as (6,) float64 ``x0 y0 z0 x1 y1 z1``, or InvalidInputError."""
    try:
        b = np.asarray(bbox, dtype=np.float64).reshape(6)
    except (TypeError, ValueError):
        raise InvalidInputError(f"bbox must be six numbers x0 y0 z0 x1 y1 z1, got {bbox!r}") from None
    if not np.all(np.isfinite(b)) or np.any(b[:3] > b[3:]):
        raise InvalidInputError(f"bbox must be six finite numbers with x0 <= x1, y0 <= y1, z0 <= z1, got "
                                f"{b.tolist()}")
    return b


class _Region:
    """A clip region: per-voxel values and a whole-tile classification."""

    def __init__(self, grid: Grid, *, bbox=None, like: Grid | None = None, cut: Cut):
        self.grid = grid
        self.cut = cut
        self.like = None
        self.index_box = None
        self.world_box: tuple[np.ndarray, np.ndarray] | None = None
        if like is not None and like.grid_class is GridClass.LEVEL_SET:
            self.like = like
            b = like.bbox_index
            if b is None:
                raise InvalidInputError(f"--like grid {like.name!r} has no active voxels")
            # World box of the like's band, one like voxel wider: beyond it its values
            # are its background, inside or outside as their sign says.
            lo, hi = b[0] - 1.0, b[1] + 1.0
            corners = np.array([[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)])
            w = like.transform.index_to_world(corners)
            self.like_box = (w.min(0), w.max(0))
            return
        if like is not None:
            b = like.bbox_index
            if b is None:
                raise InvalidInputError(f"--like grid {like.name!r} has no active voxels")
            lo, hi = b[0] - 0.5, b[1] + 0.5
            corners = np.array([[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)])
            w = like.transform.index_to_world(corners)
            bbox = (*w.min(0), *w.max(0))
        lo = np.asarray(bbox[:3], np.float64)
        hi = np.asarray(bbox[3:], np.float64)
        if cut is Cut.OPENVDB:
            # OpenVDB's tools::clip(grid, BBoxd): the index bounds of the box's corners,
            # floored at both ends (math::calculateBounds, CoordBBox(floor, floor)).
            corners = np.array([[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)])
            idx = grid.transform.world_to_index(corners)
            self.index_box = (np.floor(idx.min(0)).astype(np.int64), np.floor(idx.max(0)).astype(np.int64))
        else:
            self.world_box = (lo, hi)

    # -- per voxel -------------------------------------------------------------------
    def sdf(self, ijk: np.ndarray) -> np.ndarray:
        """Region signed distance at voxels (``closed``); beyond a ``like``'s band +-inf."""
        xyz = self.grid.transform.index_to_world(ijk)
        if self.like is not None:
            f = self.like.sample_trilinear(xyz)
            far = np.abs(f) >= self.like.background
            return np.where(far, np.copysign(np.inf, f), f)
        assert self.world_box is not None  # set whenever there is no like (see __init__)
        return box_sdf(xyz, *self.world_box)

    def sdf_leaves(self, origins: np.ndarray) -> np.ndarray:
        """:meth:`sdf` at every voxel of the leaves at ``origins``, (n * 512,) in leaf
        order; for a box, one compiled pass (no point list; on axis-aligned voxels the
        arithmetic of :func:`box_sdf` axis by axis)."""
        t = self.grid.transform
        if self.like is not None:
            return self.sdf((origins[:, None, :] + LEAF_OFFSETS[None]).reshape(-1, 3))
        assert self.world_box is not None
        lo, hi = self.world_box
        return _ops_native.box_sdf_leaves(np.ascontiguousarray(origins, np.int64), np.ascontiguousarray(t.linear),
                                          np.ascontiguousarray(t.translation), lo, hi)

    def member(self, ijk: np.ndarray) -> np.ndarray:
        """Voxels inside the region (``openvdb``)."""
        if self.index_box is not None:
            a, b = self.index_box
            return np.all((ijk >= a) & (ijk <= b), axis=1)
        return self.sdf(ijk) < 0

    def member_leaves(self, origins: np.ndarray) -> np.ndarray:
        """:meth:`member` at every voxel of the leaves at ``origins``, (n, 8, 8, 8); for an
        index box, axis by axis (no point list)."""
        if self.index_box is None:
            ijk = (origins[:, None, :] + LEAF_OFFSETS[None]).reshape(-1, 3)
            return self.member(ijk).reshape(-1, 8, 8, 8)
        a, b = self.index_box
        k = np.arange(8)
        m = [(origins[:, d, None] + k >= a[d]) & (origins[:, d, None] + k <= b[d]) for d in range(3)]
        return m[0][:, :, None, None] & m[1][:, None, :, None] & m[2][:, None, None, :]

    # -- whole tiles -----------------------------------------------------------------
    def classify(self, origins: np.ndarray, span: int) -> np.ndarray:
        """Per tile: -1 the region holds it whole (for ``closed``: at least a band deep),
        +1 it misses it (``closed``: by at least a band), 0 the cut crosses it."""
        lo = origins.astype(np.int64)
        hi = lo + span - 1
        if self.index_box is not None:
            a, b = self.index_box
            whole = np.all((lo >= a) & (hi <= b), axis=1)
            miss = np.any((hi < a) | (lo > b), axis=1)
            return np.where(whole, -1, np.where(miss, 1, 0))
        t = self.grid.transform
        half = 0.5 * (span - 1)
        centre = t.index_to_world(lo + half)
        radius = float(np.abs(t.linear).sum(1).max()) * half * np.sqrt(3.0)
        if self.like is not None:
            wlo = t.index_to_world(lo)
            whi = t.index_to_world(hi)
            tlo, thi = np.minimum(wlo, whi), np.maximum(wlo, whi)
            blo, bhi = self.like_box
            apart = np.any((thi < blo) | (tlo > bhi), axis=1)
            inside = self.like.sample_trilinear(centre) < 0
            return np.where(apart, np.where(inside, -1, 1), 0)
        assert self.world_box is not None
        f = box_sdf(centre, *self.world_box)
        band = self.grid.background if self.cut is Cut.CLOSED else 0.0
        return np.where(f + radius <= -band, -1, np.where(f - radius >= band, 1, 0))


#: Iterations of the closest-point search on a box face's rim (each moves at most half
#: a voxel, from the face point nearest the voxel).
_RIM_ITERATIONS = 24


def _outside_box_cut(grid: Grid, ijk: np.ndarray, phi: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (M,) from voxels outside both the level set's interior A and the box B
    to ``A & B``: the nearest of its closest-point candidates, each kept only where it
    lies on the solid. On the surface inside the box (``phi``, when the surface point
    nearest the voxel, ``x - phi n``, is in the box), on a box face inside the surface
    (the box distance, when the box point nearest the voxel is inside), or on the rim
    where a face cuts the surface: Chopp's closest-point iteration restricted to each
    face's plane (SIAM J. Sci. Comput. 23(1), 2001). Returns the distances and where a
    candidate was found; elsewhere ``phi`` (a lower bound)."""
    t = grid.transform
    x = t.index_to_world(ijk)
    # Each voxel's candidates in one compiled pass, in the float64 operations of Grid's
    # queries (normal, sample_trilinear, gradient) and the same order.
    best, todo = _ops_native.box_cut_distance(
        np.ascontiguousarray(ijk, np.int64), np.ascontiguousarray(phi, np.float64), *grid.search_tables(),
        grid.background, np.ascontiguousarray(t.linear), np.ascontiguousarray(t.translation),
        np.ascontiguousarray(t.inverse_matrix), np.ascontiguousarray(lo, np.float64),
        np.ascontiguousarray(hi, np.float64), grid.voxel_size, _RIM_ITERATIONS)
    # Where the rims meet the box's edges (a rim search stops at a face's border).
    v = _edge_crossings(grid, lo, hi)
    rest = np.flatnonzero(todo)
    for i in range(0, rest.size if len(v) else 0, 2048):
        r = rest[i:i + 2048]
        best[r] = np.minimum(best[r], np.linalg.norm(x[r, None, :] - v[None], axis=2).min(1))
    found = np.isfinite(best)
    return np.where(found, best, phi), found


def _edge_crossings(grid: Grid, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(K, 3) world points where the box's 12 edges cross the level set's zero set:
    sign changes of trilinear samples every half voxel, refined by bisection."""
    h = grid.voxel_size
    b = grid.bbox_world
    if b is None:
        return np.zeros((0, 3))
    glo, ghi = b[0] - h, b[1] + h
    out = []
    for axis in range(3):
        other = [d for d in range(3) if d != axis]
        a0, a1 = max(lo[axis], glo[axis]), min(hi[axis], ghi[axis])
        if a1 <= a0:
            continue
        t = np.linspace(a0, a1, max(2, int(np.ceil((a1 - a0) / (0.5 * h))) + 1))
        for u in (lo[other[0]], hi[other[0]]):
            for w in (lo[other[1]], hi[other[1]]):
                p = np.empty((len(t), 3))
                p[:, axis], p[:, other[0]], p[:, other[1]] = t, u, w
                f = grid.sample_trilinear(p)
                k = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)
                if not k.size:
                    continue
                ta, tb = t[k], t[k + 1]
                fa = f[k]
                for _ in range(40):
                    tm = 0.5 * (ta + tb)
                    q = np.empty((len(tm), 3))
                    q[:, axis], q[:, other[0]], q[:, other[1]] = tm, u, w
                    fm = grid.sample_trilinear(q)
                    left = np.sign(fm) == np.sign(fa)
                    ta, fa = np.where(left, tm, ta), np.where(left, fm, fa)
                    tb = np.where(left, tb, tm)
                q = np.empty((len(ta), 3))
                q[:, axis], q[:, other[0]], q[:, other[1]] = 0.5 * (ta + tb), u, w
                out.append(q)
    return np.concatenate(out) if out else np.zeros((0, 3))


def _split(origins: np.ndarray, level: int) -> np.ndarray:
    """The children (one level down) of tiles at ``level``."""
    child = _SPAN[level - 1]
    r = np.arange(0, _SPAN[level], child, dtype=np.int64)
    offs = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    return (origins.astype(np.int64)[:, None, :] + offs[None]).reshape(-1, 3)


def clip(grid: Grid, *, bbox=None, like: Grid | None = None, cut: Cut | str = Cut.CLOSED) -> Grid:
    """The part of a level set inside a world box or inside another grid.

    Parameters
    ----------
    grid : Grid
        A level set.
    bbox : sequence of 6 float, optional
        World box ``(x0, y0, z0, x1, y1, z1)`` to keep, ``x0 <= x1`` and so on.
    like : Grid, optional
        Instead of ``bbox``: keep the inside of this level set, or the box of this
        grid's active voxels when it is not a level set. Any transform.
    cut : Cut or str
        ``closed`` (a valid level set, the cut face with a band) or ``openvdb`` (as
        ``vdb_tool -clip``); see the module docstring.

    Returns
    -------
    Grid
        Same name, transform, background, dtype and metadata, plus its history.

    Raises
    ------
    InvalidInputError
        If ``grid`` is not a level set, neither or both of ``bbox`` and ``like`` are
        given, the box is not six finite numbers with min <= max, or nothing of the
        grid lies inside the region.
    """
    return _clip(grid, bbox=bbox, like=like, cut=cut)[0]


def _clip(grid: Grid, *, bbox, like, cut) -> tuple[Grid, int]:
    """:func:`clip`, and the number of voxels where ``closed`` gives a lower bound."""
    cut = coerce_choice(Cut, cut, "cut")
    if grid.grid_class is not GridClass.LEVEL_SET:
        raise InvalidInputError(f"grid {grid.name!r} is a {grid.grid_class.value}, not a level set")
    if (bbox is None) == (like is None):
        raise InvalidInputError("give a box (bbox) or a grid (like) to clip against, one of them")
    if bbox is not None:
        bbox = _check_bbox(bbox)
    elif not isinstance(like, Grid):
        raise InvalidInputError(f"like must be a Grid, got {type(like).__name__}")
    region = _Region(grid, bbox=bbox, like=like, cut=cut)
    bg = grid.background

    # Tiles: keep the whole, drop the missed, split the crossed down to leaves.
    keep_tiles = []
    new_leaves = []  # (origins (n, 3), values (n, 8, 8, 8), active (n, 8, 8, 8))
    for lev in (3, 2, 1):
        sel = grid.tile_levels == lev
        if not sel.any():
            continue
        work = [(grid.tile_origins[sel].astype(np.int64), grid.tile_values[sel], grid.tile_active[sel], lev)]
        while work:
            o, val, act, lv = work.pop()
            # Exterior tiles stay exterior inside any region: drop them (background).
            inner = val < 0
            o, val, act = o[inner], val[inner], act[inner]
            if not len(o):
                continue
            c = region.classify(o, _SPAN[lv])
            whole = c < 0
            if whole.any():
                keep_tiles.append((o[whole], np.full(int(whole.sum()), lv, np.uint8), val[whole], act[whole]))
            x = c == 0
            if not x.any():
                continue
            if lv > 1:
                n_child = (_SPAN[lv] // _SPAN[lv - 1]) ** 3
                work.append((_split(o[x], lv), np.repeat(val[x], n_child), np.repeat(act[x], n_child), lv - 1))
            else:
                m = int(x.sum())
                new_leaves.append((o[x], np.broadcast_to(val[x].astype(grid.dtype)[:, None, None, None],
                                                         (m, 8, 8, 8)).copy(),
                                   np.broadcast_to(act[x][:, None, None, None], (m, 8, 8, 8)).copy()))
    origins = np.concatenate([grid.leaf_origins.astype(np.int64)] + [n[0] for n in new_leaves])
    # New arrays (concatenate copies), so worked on in place: the leaves the cut crosses
    # are read below before they are written, and only the others are written first.
    out_v = np.concatenate([grid.leaf_values] + [n[1] for n in new_leaves])
    act = np.concatenate([grid.leaf_active] + [n[2] for n in new_leaves])
    # Leaves the region holds whole keep their values and states; leaves it misses go;
    # only the leaves the cut crosses are worked voxel by voxel.
    c = region.classify(origins, 8)
    part = np.flatnonzero(c == 0)
    out_v[c > 0] = bg
    act[c > 0] = False
    bound = 0
    if cut is Cut.CLOSED and region.world_box is not None:
        # One compiled pass: max(phi, f), the band's values and states, and the wedge
        # outside both the surface and the box, whose values get the exact distance to
        # their intersection (max is only a lower bound near the rim).
        t = grid.transform
        vals, a, wedge, vw, uw = _ops_native.closed_cut_leaves(
            out_v[part].reshape(-1), np.ascontiguousarray(origins[part], np.int64), np.ascontiguousarray(t.linear),
            np.ascontiguousarray(t.translation), *region.world_box, float(bg))
        if wedge.size:
            ijk = origins[part[wedge // 512]] + LEAF_OFFSETS[wedge % 512]
            exact, found = _outside_box_cut(grid, ijk, vw, *region.world_box)
            uw = np.maximum(uw, exact)
            bound = int(np.count_nonzero(~found))
            aw = np.abs(uw) < bg
            vals[wedge] = np.where(aw, uw, np.copysign(bg, uw)).astype(grid.dtype)
            a[wedge] = aw
        out_v[part] = vals.reshape(-1, 8, 8, 8)
        act[part] = a.reshape(-1, 8, 8, 8)
    elif cut is Cut.CLOSED:
        v = out_v[part].reshape(-1).astype(np.float64)
        f = region.sdf_leaves(origins[part])
        u = np.maximum(v, f)
        wedge = np.flatnonzero((v > 0) & (f > 0) & (u < bg))
        if region.world_box is not None and wedge.size:
            # Outside both the surface and the box: the exact distance to their
            # intersection (max is only a lower bound near the rim).
            ijk = origins[part[wedge // 512]] + LEAF_OFFSETS[wedge % 512]
            exact, found = _outside_box_cut(grid, ijk, v[wedge], *region.world_box)
            u[wedge] = np.maximum(u[wedge], exact)
            bound = int(np.count_nonzero(~found))
        else:
            bound = int(wedge.size)
        a = np.abs(u) < bg
        out_v[part] = np.where(a, u, np.copysign(bg, u)).astype(grid.dtype).reshape(-1, 8, 8, 8)
        act[part] = a.reshape(-1, 8, 8, 8)
    else:
        # In the grid's own precision: a float32 value, and the background, are exact
        # as float64 and back, so this is where(inside, v, bg) computed in float64.
        inside = region.member_leaves(origins[part])
        act[part] = inside & act[part]
        out_v[part] = np.where(inside, out_v[part], grid.dtype.type(bg))
    # A leaf with nothing active and nothing inside is background: drop it.
    keep = act.reshape(len(origins), 512).any(1) | (out_v.reshape(len(origins), 512) < 0).any(1)
    if keep.all():
        keep = slice(None)  # a view, not a copy of every leaf
    if keep_tiles:
        to, tl, tv, ta = (np.concatenate(z) for z in zip(*keep_tiles))
    else:
        to, tl, tv, ta = np.zeros((0, 3), np.int64), np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, bool)
    # Nothing of the interior left (at most some exterior band): an empty level set.
    if not (out_v[keep] < 0).any() and not (tv < 0).any():
        raise InvalidInputError(f"grid {grid.name!r} has nothing inside the clip region: the result would be empty")
    params = {"cut": cut.value}
    if bbox is not None:
        params["bbox"] = [float(x) for x in bbox]
    else:
        params["like"] = like.name
    out = Grid(origins[keep], out_v[keep], act[keep], transform=grid.transform, background=bg,
               grid_class=GridClass.LEVEL_SET, name=grid.name, tile_origins=to, tile_levels=tl,
               tile_values=tv, tile_active=ta, metadata=history_metadata(grid.metadata, "clip", **params))
    return out, bound


def read_like(path, *, grid: str | None = None) -> Grid:
    """The grid of a ``--like`` file: the named one, else its level set, else its first.

    Raises
    ------
    InputError
        If the file cannot be read or holds no such grid (the message names it).
    """
    from distmap.converters.dispatch import read_path

    grids = read_path(path)
    if grid is not None:
        if grid not in grids:
            raise InvalidInputError(f"{path}: no grid named {grid!r}; have {list(grids)}")
        return grids[grid]
    if not len(grids):
        raise InvalidInputError(f"{path}: holds no grid")
    try:
        return grids.surface
    except KeyError:
        return grids.grids[0]


def clip_operation(*, bbox=None, like: Grid | None = None, cut: Cut | str = Cut.CLOSED):
    """The ``distmap clip`` step for :func:`~distmap.levelset._io.run_operation` (its
    options checked now, before any grid is read)."""
    cut = coerce_choice(Cut, cut, "--cut")
    if bbox is not None:
        bbox = _check_bbox(bbox)

    def run(grid: Grid, grids: GridSet) -> Outcome:
        out, bound = _clip(grid, bbox=bbox, like=like, cut=cut)
        return Outcome([out], info={"cut": cut.value, "lower_bound_voxels": bound})

    return run
