"""The sparse narrow-band grid model: 8^3 leaf blocks, tiles, a transform, metadata.

A :class:`Grid` is what every converter produces and every codec reads and writes.
It mirrors an OpenVDB ``FloatGrid`` with the 5-4-3 tree, flattened:

* **leaves**: ``leaf_origins`` (N, 3) int32, the ``ijk`` of each 8^3 block's minimum
  corner (multiples of 8, sorted by block key); ``leaf_values`` (N, 8, 8, 8) float32
  (or float64) indexed ``[n, x, y, z]`` so that ``leaf_values.reshape(N, 512)`` is in
  OpenVDB's leaf order (offset ``x*64 + y*8 + z``); ``leaf_active`` (N, 8, 8, 8) bool.
* **tiles**: constant regions that have no leaf, at three levels as in OpenVDB's tree:
  level 1 spans 8^3 voxels (a slot of a lower internal node), level 2 spans 128^3
  voxels (a slot of an upper internal node), level 3 spans 4096^3 voxels (a root
  tile). ``tile_origins`` (T, 3) int32 aligned to their span, ``tile_levels`` (T,)
  uint8, ``tile_values`` (T,) float, ``tile_active`` (T,) bool. Tiles never overlap
  leaves or each other.
* everything else has the **background** value. For level sets the background is
  ``half_width * voxel_size`` and inactive space keeps its sign: inactive voxels
  and tiles inside the surface hold ``-background``, as OpenVDB level sets do.

Memory is proportional to the number of leaves and tiles, never to the bounding box.
Queries take world points (``xyz``) or index points (``ijk``); voxel centres sit at
integer ``ijk``; negative inside.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from enum import StrEnum
from functools import cached_property
from types import MappingProxyType

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats import _grid_kernels as _k
from distmap.formats.transform import Transform

__all__ = [
    "LEAF_DIM",
    "LEAF_OFFSETS",
    "TILE_SPANS",
    "GridClass",
    "Grid",
    "GridSet",
    "block_keys",
    "DEFAULT_DENSE_LIMIT_BYTES",
    "as_gridset",
]

LEAF_LOG2 = 3
LEAF_DIM = 1 << LEAF_LOG2
LEAF_VOXELS = LEAF_DIM**3
#: (512, 3) int64 ``ijk`` offset of each voxel of a leaf, in value order ``x*64 + y*8 + z``.
LEAF_OFFSETS = np.stack(np.meshgrid(*[np.arange(LEAF_DIM)] * 3, indexing="ij"), -1).reshape(LEAF_VOXELS, 3)
LEAF_OFFSETS.setflags(write=False)
#: Edge length in voxels of a tile at each level (OpenVDB 5-4-3 tree).
TILE_SPANS = {1: 8, 2: 128, 3: 4096}
_TILE_LOG2 = {1: 3, 2: 7, 3: 12}
DEFAULT_DENSE_LIMIT_BYTES = 2 * 1024**3
_COORD_LIMIT = (1 << (_k.KEY_BITS - 1)) * LEAF_DIM


class GridClass(StrEnum):
    """What the values of a grid mean (OpenVDB's ``class`` metadata)."""

    LEVEL_SET = "level_set"  #: signed distance, negative inside, world units
    FOG_VOLUME = "fog_volume"  #: density in [0, 1] (or any scalar), background 0
    UNKNOWN = "unknown"


def block_keys(block_ijk) -> np.ndarray:
    """Pack (M, 3) integer block coordinates into sortable int64 keys."""
    b = np.asarray(block_ijk, dtype=np.int64)
    bias = _k.KEY_BIAS
    return ((b[:, 0] + bias) << (2 * _k.KEY_BITS)) | ((b[:, 1] + bias) << _k.KEY_BITS) | (b[:, 2] + bias)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _as_points(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"{name} must be (M, 3) points, got shape {p.shape}")
    return np.ascontiguousarray(p)


class Grid:
    """A sparse narrow-band grid of scalars (see the module docstring for the layout).

    Parameters
    ----------
    leaf_origins : (N, 3) array_like of int
        ``ijk`` of each leaf's minimum corner; multiples of 8, unique.
    leaf_values : (N, 8, 8, 8) array_like of float32 or float64
        Values indexed ``[n, x, y, z]``.
    leaf_active : (N, 8, 8, 8) array_like of bool, optional
        Active masks; default all active.
    transform : Transform
        Index-to-world map.
    background : float
        Value of space with no leaf or tile; for level sets ``half_width * voxel_size``.
    grid_class : GridClass or str
        Meaning of the values.
    name : str
        Grid name (``"surface"`` by default, what Houdini and Blender expect for SDFs).
    tile_origins, tile_levels, tile_values, tile_active : array_like, optional
        Constant tiles, see the module docstring.
    metadata : mapping, optional
        Extra metadata: str keys, values of str, bool, int, float or 3-vectors.

    Raises
    ------
    InvalidInputError
        If shapes, dtypes, alignment or uniqueness are wrong.
    """

    def __init__(
        self,
        leaf_origins,
        leaf_values,
        leaf_active=None,
        *,
        transform: Transform,
        background: float,
        grid_class: GridClass | str = GridClass.LEVEL_SET,
        name: str = "surface",
        tile_origins=None,
        tile_levels=None,
        tile_values=None,
        tile_active=None,
        metadata: Mapping | None = None,
    ):
        if not isinstance(transform, Transform):
            raise InvalidInputError(f"transform must be a Transform, got {type(transform).__name__}")
        grid_class = coerce_choice(GridClass, grid_class, "grid_class")
        background = float(background)
        if not np.isfinite(background):
            raise InvalidInputError(f"background must be finite, got {background}")
        if not isinstance(name, str):
            raise InvalidInputError(f"name must be a str, got {type(name).__name__}")

        origins = np.asarray(leaf_origins, dtype=np.int64).reshape(-1, 3)
        values = np.asarray(leaf_values)
        if values.dtype not in (np.float32, np.float64):
            values = values.astype(np.float32)
        if values.shape != (origins.shape[0], LEAF_DIM, LEAF_DIM, LEAF_DIM):
            raise InvalidInputError(
                f"leaf_values must have shape ({origins.shape[0]}, 8, 8, 8), got {values.shape}"
            )
        if leaf_active is None:
            active = np.ones(values.shape, dtype=bool)
        else:
            active = np.asarray(leaf_active, dtype=bool)
            if active.shape != values.shape:
                raise InvalidInputError(
                    f"leaf_active must have shape {values.shape}, got {active.shape}"
                )
        if np.any(origins % LEAF_DIM):
            raise InvalidInputError("leaf_origins must be multiples of 8")
        if origins.size and np.abs(origins).max() >= _COORD_LIMIT:
            raise InvalidInputError(f"leaf_origins must lie within +-{_COORD_LIMIT} voxels")
        keys = block_keys(origins >> LEAF_LOG2)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        if keys.size > 1 and np.any(keys[1:] == keys[:-1]):
            raise InvalidInputError("leaf_origins must be unique")
        if not np.array_equal(order, np.arange(order.size)):
            origins, values, active = origins[order], values[order], active[order]

        self.transform = transform
        # The tree stores values in the grid's precision (as OpenVDB does), so the
        # background and tile values are rounded to it: lookups then agree bit for
        # bit whether they land in a leaf, a tile or empty space.
        self.background = float(values.dtype.type(background))
        self.grid_class = grid_class
        self.name = name
        self.leaf_origins = _readonly(np.ascontiguousarray(origins, dtype=np.int32))
        self.leaf_values = _readonly(np.ascontiguousarray(values))
        self.leaf_active = _readonly(np.ascontiguousarray(active))
        self._leaf_keys = _readonly(keys)
        self.metadata = MappingProxyType(dict(metadata or {}))
        self._set_tiles(tile_origins, tile_levels, tile_values, tile_active)

    def _set_tiles(self, origins, levels, values, active) -> None:
        if origins is None:
            origins = np.zeros((0, 3), np.int64)
        origins = np.asarray(origins, dtype=np.int64).reshape(-1, 3)
        t = origins.shape[0]
        levels = np.asarray(levels if levels is not None else np.ones(t), dtype=np.uint8).reshape(-1)
        values = np.asarray(
            values if values is not None else np.full(t, self.background), dtype=np.float64
        ).reshape(-1)
        values = values.astype(self.leaf_values.dtype).astype(np.float64)
        active = np.asarray(active if active is not None else np.zeros(t), dtype=bool).reshape(-1)
        if not (levels.shape[0] == values.shape[0] == active.shape[0] == t):
            raise InvalidInputError("tile_origins, tile_levels, tile_values, tile_active lengths differ")
        if t and not np.all((levels >= 1) & (levels <= 3)):
            raise InvalidInputError(f"tile_levels must be 1, 2 or 3, got {np.unique(levels)}")
        spans = np.array([0, 8, 128, 4096], dtype=np.int64)[levels]
        if t and np.any(origins % spans[:, None]):
            raise InvalidInputError("tile_origins must be aligned to their level's span")
        order = np.lexsort((origins[:, 2], origins[:, 1], origins[:, 0], levels))
        self.tile_origins = _readonly(np.ascontiguousarray(origins[order], dtype=np.int32))
        self.tile_levels = _readonly(levels[order])
        self.tile_values = _readonly(values[order])
        self.tile_active = _readonly(active[order])
        self._tile_tables = {}
        for lev, log2 in _TILE_LOG2.items():
            sel = self.tile_levels == lev
            k = block_keys(self.tile_origins[sel].astype(np.int64) >> log2)
            o = np.argsort(k, kind="stable")
            k = k[o]
            if k.size > 1 and np.any(k[1:] == k[:-1]):
                raise InvalidInputError(f"duplicate tiles at level {lev}")
            self._tile_tables[lev] = (
                _readonly(k),
                _readonly(np.ascontiguousarray(self.tile_values[sel][o])),
                _readonly(np.ascontiguousarray(self.tile_active[sel][o])),
            )
        if t:
            # A tile must not contain a leaf or a finer tile.
            for lev in (1, 2, 3):
                keys = self._tile_tables[lev][0]
                if not keys.size:
                    continue
                shift = _TILE_LOG2[lev]
                finer = [self.leaf_origins.astype(np.int64)]
                finer += [self.tile_origins[self.tile_levels == f].astype(np.int64) for f in (1, 2) if f < lev]
                f = np.concatenate(finer) if finer else np.zeros((0, 3), np.int64)
                # keys are sorted and unique: a binary search, not np.isin (whose np.unique
                # imports numpy.ma, a cost every read paid at start-up)
                q = block_keys(f >> shift)
                pos = np.minimum(np.searchsorted(keys, q), keys.size - 1)
                if f.size and np.any(keys[pos] == q):
                    raise InvalidInputError(f"a level-{lev} tile overlaps a leaf or a finer tile")

    # -- construction helpers -----------------------------------------------------
    @classmethod
    def from_dense(
        cls,
        array,
        *,
        transform: Transform | None = None,
        background: float | None = None,
        voxel_size: float | None = None,
        origin=None,
        half_width: float = 3.0,
        ijk_min=(0, 0, 0),
        active=None,
        grid_class: GridClass | str = GridClass.LEVEL_SET,
        name: str = "surface",
        metadata: Mapping | None = None,
    ) -> Grid:
        """Build a sparse grid from a dense (X, Y, Z) array placed at ``ijk_min``.

        Only blocks that hold an active voxel become leaves. For level sets, active
        defaults to ``|value| < background``; inactive voxels are set to
        ``+-background`` by their sign, and blocks with no active voxel that are
        entirely negative become inside tiles. For other classes, active defaults
        to ``value != background``.

        Parameters
        ----------
        array : (X, Y, Z) array_like of float
            Values, world units for a level set (negative inside).
        transform : Transform, optional
            Index to world. Or give ``voxel_size`` (and ``origin``) for a uniform one.
        background : float, optional
            Default for a level set ``half_width * voxel_size`` (as pyopenvdb's
            ``copyFromArray`` into a level set with a linear transform), else 0.
        voxel_size : float, optional
            Instead of ``transform``: voxel edge, world units.
        origin : (3,) float, optional
            With ``voxel_size``: the world position of ``array[0, 0, 0]`` (default the
            world origin).
        half_width : float
            Band half-width in voxels, for the default background (3, OpenVDB's).
        ijk_min : (3,) int
            Index of ``array[0, 0, 0]``.
        active : (X, Y, Z) array_like of bool, optional

        Examples
        --------
        >>> import numpy as np
        >>> from distmap.formats.grid import Grid
        >>> x = np.arange(-8, 8) * 0.25
        >>> phi = np.sqrt(x[:, None, None]**2 + x[None, :, None]**2 + x[None, None, :]**2) - 1.0
        >>> g = Grid.from_dense(phi, voxel_size=0.25, origin=(-2.0, -2.0, -2.0))
        >>> g.background, g.half_width
        (0.75, 3.0)
        >>> [float(c) for c in g.transform.index_to_world([0, 0, 0])]
        [-2.0, -2.0, -2.0]
        """
        grid_class = GridClass(grid_class)
        if transform is None:
            if voxel_size is None:
                raise InvalidInputError("give transform, or voxel_size (and origin)")
            # ``origin`` places array[0, 0, 0], which sits at index ijk_min.
            o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
            o = o - float(voxel_size) * np.asarray(ijk_min, dtype=np.float64).reshape(3)
            transform = Transform.uniform(voxel_size, origin=o)
        elif voxel_size is not None or origin is not None:
            raise InvalidInputError("give transform, or voxel_size and origin, not both")
        if background is None:
            background = float(half_width) * transform.voxel_size if grid_class is GridClass.LEVEL_SET else 0.0
        a = np.asarray(array)
        if a.ndim != 3:
            raise InvalidInputError(f"array must be 3-D, got shape {a.shape}")
        if a.dtype not in (np.float32, np.float64):
            a = a.astype(np.float32)
        lo = np.asarray(ijk_min, dtype=np.int64).reshape(3)
        if active is None:
            if grid_class is GridClass.LEVEL_SET:
                act = np.abs(a) < background
            else:
                act = a != background
        else:
            act = np.asarray(active, dtype=bool)
            if act.shape != a.shape:
                raise InvalidInputError(f"active must have shape {a.shape}, got {act.shape}")
        # Pad to whole blocks aligned on multiples of 8.
        b0 = lo >> LEAF_LOG2
        pad_lo = lo - (b0 << LEAF_LOG2)
        hi = lo + np.array(a.shape)
        b1 = -((-hi) >> LEAF_LOG2)
        nb = b1 - b0
        shape = tuple(int(x) for x in nb * LEAF_DIM)
        level_set = grid_class is GridClass.LEVEL_SET
        fill = background
        if level_set:
            # Padding outside the array is treated as exterior unless the array's
            # nearest edge is inside: take the sign of the nearest array value.
            pa = np.pad(a, [(int(pad_lo[d]), int(shape[d] - a.shape[d] - pad_lo[d])) for d in range(3)], mode="edge")
            pa = np.where(pa < 0, -abs(background), abs(background)).astype(a.dtype)
            sl = tuple(slice(int(pad_lo[d]), int(pad_lo[d] + a.shape[d])) for d in range(3))
            pa[sl] = a
        else:
            pa = np.full(shape, fill, dtype=a.dtype)
            sl = tuple(slice(int(pad_lo[d]), int(pad_lo[d] + a.shape[d])) for d in range(3))
            pa[sl] = a
        pact = np.zeros(shape, dtype=bool)
        pact[sl] = act
        blocks_v = pa.reshape(nb[0], 8, nb[1], 8, nb[2], 8).transpose(0, 2, 4, 1, 3, 5).reshape(-1, 8, 8, 8)
        blocks_a = pact.reshape(nb[0], 8, nb[1], 8, nb[2], 8).transpose(0, 2, 4, 1, 3, 5).reshape(-1, 8, 8, 8)
        bidx = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3) + b0
        has = blocks_a.reshape(len(blocks_a), -1).any(1)
        values = blocks_v[has].copy()
        actv = blocks_a[has]
        tiles = {}
        if level_set:
            values = np.where(actv, values, np.where(values < 0, -abs(background), abs(background))).astype(a.dtype)
            inside = (~has) & (blocks_v.reshape(len(blocks_v), -1) < 0).all(1)
            tiles = dict(
                tile_origins=bidx[inside] * LEAF_DIM,
                tile_levels=np.ones(int(inside.sum()), np.uint8),
                tile_values=np.full(int(inside.sum()), -abs(background)),
                tile_active=np.zeros(int(inside.sum()), bool),
            )
        return cls(
            bidx[has] * LEAF_DIM, values, actv, transform=transform, background=background,
            grid_class=grid_class, name=name, metadata=metadata, **tiles,
        )

    def replace(self, **changes) -> Grid:
        """A copy with some constructor arguments changed (arrays are shared)."""
        kw = dict(
            leaf_origins=self.leaf_origins, leaf_values=self.leaf_values, leaf_active=self.leaf_active,
            transform=self.transform, background=self.background, grid_class=self.grid_class,
            name=self.name, tile_origins=self.tile_origins, tile_levels=self.tile_levels,
            tile_values=self.tile_values, tile_active=self.tile_active, metadata=dict(self.metadata),
        )
        kw.update(changes)
        return Grid(kw.pop("leaf_origins"), kw.pop("leaf_values"), kw.pop("leaf_active"), **kw)

    # -- summary ------------------------------------------------------------------
    @property
    def leaf_count(self) -> int:
        return int(self.leaf_origins.shape[0])

    @property
    def tile_count(self) -> int:
        return int(self.tile_origins.shape[0])

    @property
    def dtype(self) -> np.dtype:
        return self.leaf_values.dtype

    @property
    def voxel_size(self) -> float:
        """Smallest voxel edge of the transform, world units."""
        return self.transform.voxel_size

    @property
    def half_width(self) -> float:
        """Level-set band half-width in voxels (``background / voxel_size``)."""
        return self.background / self.voxel_size

    @cached_property
    def active_voxels(self) -> int:
        """Number of active voxels (leaf voxels plus the voxels of active tiles)."""
        n = int(np.count_nonzero(self.leaf_active))
        spans = np.array([0, 8, 128, 4096], dtype=np.int64)[self.tile_levels]
        return n + int((spans[self.tile_active] ** 3).sum())

    @property
    def nbytes(self) -> int:
        """Bytes held by the leaf and tile arrays."""
        arrays = (self.leaf_origins, self.leaf_values, self.leaf_active, self._leaf_keys,
                  self.tile_origins, self.tile_levels, self.tile_values, self.tile_active)
        return int(sum(a.nbytes for a in arrays))

    @cached_property
    def bbox_index(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Inclusive ``(min_ijk, max_ijk)`` of active voxels as (3,) int64, or None if empty."""
        los, his = [], []
        if self.leaf_count:
            act = self.leaf_active
            has = act.reshape(self.leaf_count, -1).any(1)
            if has.any():
                o = self.leaf_origins.astype(np.int64)
                lo, hi = np.empty(3, np.int64), np.empty(3, np.int64)
                for axis in range(3):
                    # Only the leaves at the smallest (largest) origin along an axis can
                    # hold the first (last) active voxel: a leaf 8 voxels further starts
                    # beyond every voxel of one there. So look inside those alone.
                    other = tuple(d for d in (1, 2, 3) if d != axis + 1)
                    oa = o[has, axis]
                    m = oa.min()
                    line = act[has & (o[:, axis] == m)].any(axis=other)  # (k, 8)
                    lo[axis] = m + np.argmax(line, axis=1).min()
                    m = oa.max()
                    line = act[has & (o[:, axis] == m)].any(axis=other)
                    hi[axis] = m + (7 - np.argmax(line[:, ::-1], axis=1)).max()
                los, his = [lo], [hi]
        sel = self.tile_active
        if sel.any():
            spans = np.array([0, 8, 128, 4096], dtype=np.int64)[self.tile_levels[sel]]
            o = self.tile_origins[sel].astype(np.int64)
            los.append(o.min(0))
            his.append((o + spans[:, None] - 1).max(0))
        if not los:
            return None
        return np.min(los, axis=0), np.max(his, axis=0)

    @property
    def bbox_world(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Axis-aligned world ``(min_xyz, max_xyz)`` of active voxel centres, or None."""
        b = self.bbox_index
        if b is None:
            return None
        lo, hi = b
        corners = np.array([[(hi if (c >> d) & 1 else lo)[d] for d in range(3)] for c in range(8)], dtype=np.float64)
        w = self.transform.index_to_world(corners)
        return w.min(0), w.max(0)

    @cached_property
    def value_range(self) -> tuple[float, float] | None:
        """(min, max) of active leaf and tile values, or None if nothing is active."""
        parts = []
        if self.leaf_count and self.leaf_active.any():
            # Reductions over the active voxels in place (no copy of them gathered first).
            v, act = self.leaf_values, self.leaf_active
            parts += [v.min(where=act, initial=np.inf), v.max(where=act, initial=-np.inf)]
        if self.tile_active.any():
            v = self.tile_values[self.tile_active]
            parts += [v.min(), v.max()]
        if not parts:
            return None
        return float(min(parts)), float(max(parts))

    def active_ijk(self) -> tuple[np.ndarray, np.ndarray]:
        """Active leaf voxels as ``(ijk (A, 3) int32, values (A,))`` (active tiles excluded)."""
        n, x, y, z = np.nonzero(self.leaf_active)
        ijk = self.leaf_origins[n] + np.stack([x, y, z], 1).astype(np.int32)
        return ijk, self.leaf_values[n, x, y, z]

    def summary(self) -> dict:
        """JSON-friendly description (what ``distmap info --json`` prints per grid)."""
        bw = self.bbox_world
        bi = self.bbox_index
        vr = self.value_range
        return {
            "name": self.name,
            "class": self.grid_class.value,
            "dtype": str(self.dtype),
            "voxel_size": self.voxel_size,
            "voxel_sizes": self.transform.voxel_sizes.tolist(),
            "transform": self.transform.to_dict()["matrix"],
            "background": self.background,
            "half_width": self.half_width if self.grid_class is GridClass.LEVEL_SET else None,
            "active_voxels": self.active_voxels,
            "leaf_count": self.leaf_count,
            "tile_count": self.tile_count,
            "bbox_index": None if bi is None else [bi[0].tolist(), bi[1].tolist()],
            "bbox_world": None if bw is None else [bw[0].tolist(), bw[1].tolist()],
            "value_range": None if vr is None else list(vr),
            "memory_bytes": self.nbytes,
            "metadata": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.metadata.items()},
        }

    # -- queries ------------------------------------------------------------------
    def search_tables(self) -> tuple[np.ndarray, ...]:
        """The sorted block-key tables that the compiled voxel lookups search.

        What :meth:`values_at_ijk` and :meth:`sample_index` hand their kernels, in that
        argument order, for other kernels (the renderer's, the normal estimators') that
        look voxels up the same way.

        Returns
        -------
        (leaf_keys, leaf_values, t1_keys, t1_values, t2_keys, t2_values, t3_keys, t3_values)
            ``leaf_keys`` (N,) int64, the packed keys (:func:`block_keys`) of the leaves
            in ``leaf_origins`` order, sorted; ``leaf_values`` (N, 512), each leaf
            flattened in OpenVDB's order (offset ``x*64 + y*8 + z``); for tile levels 1,
            2 and 3, their sorted (T,) int64 keys and (T,) float64 values. Read-only.
        """
        t = self._tile_tables
        flat = self.leaf_values.reshape(self.leaf_count, LEAF_VOXELS)
        return (self._leaf_keys, flat, t[1][0], t[1][1], t[2][0], t[2][1], t[3][0], t[3][1])

    def tile_keys(self, level: int) -> np.ndarray:
        """(T,) int64 sorted packed keys of the tiles at ``level`` (1, 2 or 3), as in :meth:`search_tables`."""
        return self._tile_tables[level][0]

    def values_at_ijk(self, ijk) -> np.ndarray:
        """Values at integer voxels.

        Parameters
        ----------
        ijk : (M, 3) array_like of int

        Returns
        -------
        (M,) float64
        """
        p = np.ascontiguousarray(np.asarray(ijk, dtype=np.int64).reshape(-1, 3))
        return _k.lookup_ijk(p, *self.search_tables(), self.background)

    def is_active_ijk(self, ijk) -> np.ndarray:
        """(M,) bool active state at integer voxels."""
        p = np.ascontiguousarray(np.asarray(ijk, dtype=np.int64).reshape(-1, 3))
        t = self._tile_tables
        return _k.active_ijk_mask(
            p, self._leaf_keys, self.leaf_active.reshape(self.leaf_count, LEAF_VOXELS),
            t[1][0], t[1][2], t[2][0], t[2][2], t[3][0], t[3][2],
        )

    def sample_index(self, uvw) -> np.ndarray:
        """Trilinear samples at (M, 3) continuous index coordinates; (M,) float64."""
        p = _as_points(uvw, "uvw")
        return _k.trilinear(p, *self.search_tables(), self.background)

    def sample_nearest(self, xyz) -> np.ndarray:
        """Value of the nearest voxel centre at (M, 3) world points; (M,) float64."""
        uvw = self.transform.world_to_index(_as_points(xyz, "xyz"))
        return self.values_at_ijk(np.floor(uvw + 0.5).astype(np.int64))

    def sample_trilinear(self, xyz) -> np.ndarray:
        """Trilinear interpolation at (M, 3) world points; (M,) float64."""
        return self.sample_index(self.transform.world_to_index(_as_points(xyz, "xyz")))

    def gradient(self, xyz) -> np.ndarray:
        """World-space gradient at (M, 3) world points; (M, 3) float64.

        Central differences of trilinear samples one voxel either side along each
        index axis, as the patent's ``volRender.c`` does, mapped to world space by
        the chain rule (correct for anisotropic and tilted voxels).
        """
        uvw = self.transform.world_to_index(_as_points(xyz, "xyz"))
        g = np.empty_like(uvw)
        for axis in range(3):
            d = np.zeros(3)
            d[axis] = 1.0
            g[:, axis] = 0.5 * (self.sample_index(uvw + d) - self.sample_index(uvw - d))
        return self.transform.gradient_to_world(g)

    def normal(self, xyz) -> np.ndarray:
        """Unit normals (outward for level sets) at (M, 3) world points; (M, 3) float64.

        Where the gradient vanishes (outside the band) the normal is NaN.
        """
        g = self.gradient(xyz)
        n = np.linalg.norm(g, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, g / n, np.nan)

    def is_inside(self, xyz) -> np.ndarray:
        """(M,) bool: trilinear value is negative (level sets: inside the surface)."""
        return self.sample_trilinear(xyz) < 0.0

    # -- dense export -------------------------------------------------------------
    def to_dense(self, ijk_min, shape, *, limit_bytes: int = DEFAULT_DENSE_LIMIT_BYTES) -> np.ndarray:
        """Values on the dense index box ``ijk_min + [0, shape)``, as (X, Y, Z).

        Raises
        ------
        ResourceLimitError
            If the array would exceed ``limit_bytes``; the message gives its size.
        """
        shape = tuple(int(s) for s in shape)
        if len(shape) != 3 or min(shape) <= 0:
            raise InvalidInputError(f"shape must be three positive ints, got {shape}")
        need = int(np.prod(shape, dtype=np.int64)) * self.dtype.itemsize
        if need > limit_bytes:
            raise ResourceLimitError(
                f"a dense {shape[0]}x{shape[1]}x{shape[2]} array needs {need / 2**20:.1f} MiB, "
                f"over the limit of {limit_bytes / 2**20:.1f} MiB"
            )
        lo = np.asarray(ijk_min, dtype=np.int64).reshape(3)
        out = np.empty(shape, dtype=self.dtype)
        ii, jj = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        plane = np.stack([ii.ravel(), jj.ravel(), np.zeros(ii.size, np.int64)], 1) + lo
        for z in range(shape[2]):
            plane[:, 2] = lo[2] + z
            out[:, :, z] = self.values_at_ijk(plane).reshape(shape[0], shape[1])
        return out

    # -- comparison ---------------------------------------------------------------
    def equals(self, other: Grid) -> bool:
        """True when both grids hold identical leaves, tiles, transform and header."""
        return (
            isinstance(other, Grid)
            and self.name == other.name
            and self.grid_class == other.grid_class
            and self.background == other.background
            and self.transform == other.transform
            and np.array_equal(self.leaf_origins, other.leaf_origins)
            and self.dtype == other.dtype
            and np.array_equal(self.leaf_values, other.leaf_values)
            and np.array_equal(self.leaf_active, other.leaf_active)
            and np.array_equal(self.tile_origins, other.tile_origins)
            and np.array_equal(self.tile_levels, other.tile_levels)
            and np.array_equal(self.tile_values, other.tile_values)
            and np.array_equal(self.tile_active, other.tile_active)
        )

    def __repr__(self) -> str:
        return (
            f"Grid(name={self.name!r}, class={self.grid_class.value}, voxel_size={self.voxel_size:g}, "
            f"leaves={self.leaf_count}, tiles={self.tile_count}, active_voxels={self.active_voxels})"
        )


class GridSet(Mapping):
    """Named grids that belong together (what one ``.vdb`` file holds).

    The patent's voxel carries both a distance and a density (Fig. 6B): a set holds
    a ``surface`` level set and optional channels such as ``density``.

    Parameters
    ----------
    grids : iterable of Grid
        Names must be unique.
    metadata : mapping, optional
        File-level metadata.
    """

    def __init__(self, grids: Iterable[Grid] = (), *, metadata: Mapping | None = None):
        self._grids: dict[str, Grid] = {}
        for g in grids:
            if not isinstance(g, Grid):
                raise InvalidInputError(f"GridSet holds Grid objects, got {type(g).__name__}")
            if g.name in self._grids:
                raise InvalidInputError(f"grid names must be unique, {g.name!r} appears twice")
            self._grids[g.name] = g
        self.metadata = MappingProxyType(dict(metadata or {}))

    def __getitem__(self, name: str) -> Grid:
        try:
            return self._grids[name]
        except KeyError:
            raise KeyError(f"no grid named {name!r}; have {list(self._grids)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._grids)

    def __len__(self) -> int:
        return len(self._grids)

    @property
    def grids(self) -> list[Grid]:
        return list(self._grids.values())

    @property
    def surface(self) -> Grid:
        """The ``surface`` grid, or else the first level set."""
        if "surface" in self._grids:
            return self._grids["surface"]
        for g in self._grids.values():
            if g.grid_class is GridClass.LEVEL_SET:
                return g
        raise KeyError(f"no level set in this grid set; have {list(self._grids)}")

    def __repr__(self) -> str:
        return f"GridSet({list(self._grids.values())!r})"


def as_gridset(grids) -> GridSet:
    """Coerce a Grid, an iterable of Grids, or a GridSet into a GridSet."""
    if isinstance(grids, GridSet):
        return grids
    if isinstance(grids, Grid):
        return GridSet([grids])
    try:
        items = list(grids)
    except TypeError as exc:
        raise InvalidInputError(
            f"grids must be a Grid, a GridSet or an iterable of Grids, got {type(grids).__name__}"
        ) from exc
    return GridSet(items)
