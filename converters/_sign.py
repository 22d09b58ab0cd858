"""Inside or outside: the sign methods of the mesh converter.

The band's voxels and the empty blocks around it are first split into regions of
constant sign (:mod:`distmap.converters._kernels.components`); each method then
signs regions from a few samples. Inactive space keeps its sign the same way, so
interior tiles come from the chosen method at block centres, never from a dense
voxel array.

A region is *split* when its samples disagree or are ambiguous, or when the
pseudonormal signs of its voxels disagree (a hole lets inside and outside meet).
For the winding number a split region is decided from seeds: the gradient of the
winding number is the Biot-Savart field of the mesh's open edges (boundary,
inconsistent and non-manifold edges), so a bound on it per block says how far, in
surface-free steps, a seed's ``|w|`` still decides the side
(:func:`_split_by_parts`); only voxels close to open edges are evaluated one by one.

Methods (:class:`Sign`):

* ``winding`` — generalized winding number (Jacobson et al., ACM TOG 32(4), 2013),
  evaluated hierarchically (Barill et al., ACM TOG 37(4), 2018); inside where
  ``|w| > 1/2`` (orientation-agnostic, as libigl's ``signed_distance``), robust to
  holes, flipped faces, self-intersections and soups.
* ``pseudonormal`` — angle-weighted pseudonormal of the closest feature (Bærentzen
  & Aanæs, IEEE TVCG 11(3), 2005); exact for watertight, consistently oriented
  meshes, per voxel.
* ``flood`` — exterior flood fill: what the outside of the grid reaches without
  crossing the surface is outside, everything else inside (OpenVDB
  ``meshToVolume``'s default; leaks through holes wider than a voxel).
* ``parity`` — ray-crossing parity voted over five rays (Nooruddin & Turk,
  *Simplification and repair of polygonal models using volumetric techniques*,
  IEEE TVCG 9(2), 2003).
* ``auto`` — inspects the mesh: ``pseudonormal`` when it is watertight, oriented,
  outward and free of self-intersections, else ``winding``.

Holes: a mesh whose only defects are boundary loops (a scan's holes) is first
closed by fans over its loops (:meth:`~distmap.converters._topology.Topology.hole_caps`)
for the regions: the faces and caps together are closed and oriented, so their
winding number ``w'`` is an integer, constant on every region, and regions of
the capped band need no seeds. The mesh's own winding number is ``w = w' - w_C``
with ``w_C`` that of the caps, so wherever ``|w_C| < 1/2`` the sign of ``|w| >
1/2`` is that of ``|w'| > 1/2``; :func:`uncap` bounds ``|w_C|`` per block (cap area
over squared distance), computes it exactly near the caps, and evaluates the
mesh's own fast winding number only where ``|w_C| >= 1/2``.

Sign confidence: a voxel is *uncertain* when its winding number is near 1/2
(``0.25 < |w| < 0.75``), when its region's samples were ambiguous, or when the
pseudonormal sign disagrees with the chosen one.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property

import numpy as np

from distmap.choices import coerce_choice
from distmap.converters._kernels import bvh as _bvh
from distmap.converters._kernels import components as _cc
from distmap.converters._kernels import pseudonormal as _pn
from distmap.converters._kernels import winding as _wn
from distmap.converters._topology import MeshDiagnostics, Topology
from distmap.errors import InvalidInputError
from distmap.formats.grid import LEAF_OFFSETS, block_keys

__all__ = ["Sign", "SignField", "SignContext", "coerce_sign", "choose_sign", "sign_band", "uncap"]

logger = logging.getLogger(__name__)

#: Pseudonormal signs are taken reversed (an inside-out mesh) when this many times more
#: voxels disagree with the chosen signs than agree (see _pseudonormal_reversed).
ORIENTATION_MAJORITY = 3.0
#: Samples per region (plus its farthest voxel).
SAMPLES_PER_REGION = 16
#: ``|w|`` within this of 1/2 counts as ambiguous.
WINDING_AMBIGUITY = 0.25
#: Barnes-Hut accuracy of the fast winding number (Barill et al. recommend 2).
WINDING_BETA = 2.0
#: Largest error of the fast winding number at that accuracy (measured 0.06; see tests).
WINDING_ERROR = 0.1
#: Work limit (blocks x open edges) for the gradient bounds; beyond it, voxel by voxel.
GRADIENT_WORK_LIMIT = 3e8
#: A block whose gradient bound is below this lets a seed decide its neighbours.
USABLE_GRADIENT = 0.5 * (0.5 - WINDING_ERROR)
#: Blocks probed before bounding many (see SignContext.gradient_bounds).
_PROBE = 64
#: Five fixed ray directions for the parity vote, away from the axes and from each
#: other so that no two rays meet the same edge of an axis-aligned mesh.
PARITY_RAYS = np.array([
    [0.9238795, 0.3017291, 0.2355124],
    [-0.3328171, 0.8911208, -0.3083452],
    [0.2159033, -0.4125217, 0.8850921],
    [-0.7035817, -0.5124712, -0.4922413],
    [0.1573194, 0.7314286, -0.6636210],
])
_LEAF_SIZE = 8


class Sign(StrEnum):
    """How the converter decides inside from outside (see the module docstring)."""

    AUTO = "auto"  #: inspect the mesh and pick pseudonormal or winding
    WINDING = "winding"  #: generalized winding number — Jacobson et al. 2013, Barill et al. 2018
    PSEUDONORMAL = "pseudonormal"  #: angle-weighted pseudonormal — Bærentzen & Aanæs 2005
    FLOOD = "flood"  #: exterior flood fill — OpenVDB meshToVolume
    PARITY = "parity"  #: ray-crossing parity vote — Nooruddin & Turk 2003


def coerce_sign(sign) -> Sign:
    """``Sign(sign)`` with an error that lists the valid names."""
    return coerce_choice(Sign, sign, "sign")


def choose_sign(diag: MeshDiagnostics) -> tuple[Sign, str]:
    """The method ``auto`` picks for a mesh, and why (one line)."""
    if diag.clean:
        return Sign.PSEUDONORMAL, "watertight, oriented, outward, no self-intersections: pseudonormal is exact"
    found = ", ".join(diag.defects()) or "not clean"
    return Sign.WINDING, f"{found}: winding numbers are robust to these"


@dataclass(frozen=True)
class SignField:
    """Signs for the band and the blocks around it.

    Attributes
    ----------
    voxel_inside : (N, 512) bool
        Per band-block voxel.
    grid_inside : (X, Y, Z) bool
        Per block of the block grid (meaningful where the grid holds a region label).
    uncertain : (N, 512) bool
        Voxels whose sign is not confidently known (see the module docstring).
    regions : int
        Regions of constant sign found.
    split_regions : int
        Regions decided voxel by voxel because their samples disagreed.
    evaluations : int
        Points at which the method was evaluated.
    """

    voxel_inside: np.ndarray
    grid_inside: np.ndarray
    uncertain: np.ndarray
    regions: int
    split_regions: int
    evaluations: int


class SignContext:
    """The band and the mesh in index space, with lazily built search structures.

    Parameters
    ----------
    tris : (F, 9) float64
        Triangles in index space.
    topology : Topology
        Of the world-space mesh (normals do not change under uniform scaling).
    block_origins : (N, 3) int64
    dist : (N, 512) float64
        Unsigned distance in voxels, ``inf`` beyond the band.
    nearest : (N, 512) int32
    block_grid : (X, Y, Z) int32
        Empty-region label per block, -1 for band blocks.
    grid_lo : (3,) int64
        Block coordinates of ``block_grid[0, 0, 0]``.
    labels : (N * 512 + n_empty,) int32
        Region per node, from :func:`~distmap.converters._kernels.components.band_components`.
    regions : int
    opened : (N, 512) uint8, optional
        Open-edge bits; with them, split regions are decided per in-block part where the
        winding number provably stays on one side of 1/2.
    voxel_size : float
        World size of a voxel (the topology is in world units).
    constant_regions : bool
        The surface is closed and oriented and every pair was tested exactly (no
        pseudonormal shortcut), so the winding number is an integer constant on each
        region: pseudonormal disagreement (inexact near self-intersections, such as
        caps crossing faces) does not split a region.
    """

    def __init__(self, tris, topology: Topology, block_origins, dist, nearest, block_grid, grid_lo,
                 labels, regions: int, *, opened=None, voxel_size: float = 1.0, constant_regions: bool = False):
        self.tris = tris
        self.opened = opened
        self.voxel_size = voxel_size
        self.topology = topology
        self.block_origins = block_origins
        self.dist = dist
        self.nearest = nearest
        self.block_grid = block_grid
        self.grid_lo = np.asarray(grid_lo, np.int64)
        self.labels = labels
        self.regions = regions
        self.nv = dist.shape[0] * 512
        self.evaluations = 0
        self.constant_regions = constant_regions

    # -- lazily built structures ----------------------------------------------------
    @cached_property
    def bvh(self):
        return _bvh.triangle_bvh(self.tris, _LEAF_SIZE)

    @cached_property
    def moments(self):
        nl, nh, ch, st, ct, od = self.bvh
        return _wn.winding_moments(self.tris, nl, nh, ch, st, ct, od)

    @cached_property
    def packed_tree(self):
        """The hierarchy packed once for the many fast winding number calls."""
        return _wn.pack_winding_tree(self.tris, self.bvh[5], *self.moments)

    @cached_property
    def pseudonormals(self):
        return self.topology.pseudonormals()

    @cached_property
    def voxel_pseudonormal(self) -> np.ndarray:
        """(N, 512) int8 pseudonormal sign of each band voxel (0 beyond the band)."""
        fn, en, cn = self.pseudonormals
        return _pn.pseudonormal_signs(self.block_origins, self.nearest, self.tris, fn, en, cn)

    @cached_property
    def empty_blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """``(block coords (B, 3) int64, region label (B,))`` of every empty block of the grid."""
        idx = np.argwhere(self.block_grid >= 0)
        return idx + self.grid_lo, self.block_grid[tuple(idx.T)]

    @cached_property
    def empty_representatives(self) -> np.ndarray:
        """(n_empty, 3) float64 index-space centre of one block of each empty region."""
        coords, lab = self.empty_blocks
        n_empty = self.labels.shape[0] - self.nv
        rep = np.zeros((n_empty, 3))
        if n_empty:
            _, first = np.unique(lab, return_index=True)
            rep[:] = coords[first] * 8 + 3.5
        return rep

    # -- point evaluators (index-space points) --------------------------------------
    def winding_values(self, points: np.ndarray) -> np.ndarray:
        """``|w|`` by the fast winding number at (M, 3) index-space points."""
        self.evaluations += len(points)
        if not len(points):
            return np.zeros(0)
        _, _, ch, st, ct, _ = self.bvh
        leaf_tris, node = self.packed_tree
        return np.abs(_wn.fast_winding_packed(np.ascontiguousarray(points, np.float64), leaf_tris, ch, st, ct,
                                              node, WINDING_BETA))

    def winding(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside, ambiguous) by the fast winding number."""
        w = self.winding_values(points)
        return w > 0.5, np.abs(w - 0.5) < WINDING_AMBIGUITY

    @cached_property
    def open_segments(self) -> tuple[np.ndarray, np.ndarray]:
        """Open edges in index space, ``(segments (E, 6), weights (E,) float64)``: the
        sources of ``grad w`` (see the module docstring)."""
        seg, net = self.topology.open_edges
        return np.ascontiguousarray((seg / self.voxel_size).reshape(-1, 6)), net.astype(np.float64)

    def gradient_bounds(self, blocks: np.ndarray) -> np.ndarray:
        """(B,) bound on ``|grad w|`` per voxel step over the given band blocks (inf: unknown)."""
        s, weights = self.open_segments
        if not len(s):
            return np.zeros(len(blocks))
        if float(len(blocks)) * len(s) > GRADIENT_WORK_LIMIT:
            return np.full(len(blocks), np.inf)
        # Far from open edges one bound per block suffices: a seed's reach is at most
        # 21 steps in a block, so below this the farthest-voxel seed decides its part.
        enough = (0.5 - WINDING_ERROR) / 21.0
        origins = self.block_origins[blocks]
        if len(blocks) > 4 * _PROBE:
            # Open edges everywhere (a soup, internal faces) make every bound useless and
            # each one costly (eight octants scanned over all edges): a spread-out probe
            # of blocks says so first. No bound is safe; it only means evaluating.
            probe = np.linspace(0, len(blocks) - 1, _PROBE).astype(np.int64)
            g = _wn.block_gradient_bounds(origins[probe], s, weights, enough)
            if not (g < USABLE_GRADIENT).any():
                return np.full(len(blocks), np.inf)
        return _wn.block_gradient_bounds(origins, s, weights, enough)

    def cell_bounds(self, blocks: np.ndarray, cell: int) -> np.ndarray:
        """(B, (8 / cell)^3) bounds on ``|grad w|`` per voxel step over the ``cell^3`` cells
        of band blocks (inf: unknown); cell order as
        :func:`~distmap.converters._kernels.winding.cell_gradient_bounds`."""
        s, weights = self.open_segments
        m = (8 // cell) ** 3
        if not len(s):
            return np.zeros((len(blocks), m))
        if float(m) * len(blocks) * len(s) > GRADIENT_WORK_LIMIT:
            return np.full((len(blocks), m), np.inf)
        return _wn.cell_gradient_bounds(self.block_origins[blocks], s, weights, cell)

    def parity(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside, ambiguous) by the ray-parity vote (ambiguous: the rays disagree)."""
        self.evaluations += len(points)
        if not len(points):
            return np.zeros(0, bool), np.zeros(0, bool)
        votes = _bvh.ray_parity_votes(np.ascontiguousarray(points, np.float64), PARITY_RAYS, self.tris,
                                      *self.bvh)
        r = len(PARITY_RAYS)
        return 2 * votes > r, (votes > 0) & (votes < r)

    # -- node helpers ---------------------------------------------------------------
    def node_points(self, nodes: np.ndarray) -> np.ndarray:
        """(M, 3) index-space points of region nodes (voxels, or empty-region centres)."""
        nodes = np.asarray(nodes, np.int64)
        out = np.empty((len(nodes), 3))
        vox = nodes < self.nv
        b = nodes[vox] >> 9
        off = nodes[vox] & 511
        out[vox] = self.block_origins[b] + LEAF_OFFSETS[off]
        out[~vox] = self.empty_representatives[nodes[~vox] - self.nv]
        return out

    def exterior_region(self) -> int:
        """Region of the grid's corner block (the margin is always empty and outside)."""
        return int(self.labels[self.nv + self.block_grid[0, 0, 0]])


def _sign_by_samples(ctx: SignContext, evaluate) -> SignField:
    """Sign regions by sampling; decide voxel by voxel where samples disagree."""
    k = ctx.regions
    vox_labels = ctx.labels[:ctx.nv]
    # Voxel centres on the surface (distance 0) are regions of their own with no side;
    # they are left outside (their value is 0 either way) and not evaluated.
    pn = ctx.voxel_pseudonormal.reshape(-1)
    off_surface, pn_in, pn_out = _cc.region_counts(vox_labels, ctx.dist.reshape(-1), pn, k)
    off_surface[ctx.labels[ctx.nv:]] += 1
    on_surface = off_surface == 0
    samples, _ = _cc.component_samples(ctx.labels, k, ctx.dist, SAMPLES_PER_REGION)
    samples[on_surface] = -1
    valid = samples >= 0
    nodes = samples[valid]
    region = np.nonzero(valid)[0]
    inside, amb = evaluate(ctx.node_points(nodes))
    n_in = np.bincount(region[inside], minlength=k)
    n_out = np.bincount(region[~inside], minlength=k)
    n_amb = np.bincount(region[amb], minlength=k)
    # A region joins voxels that no surface separates, so its sign is one; when it is
    # not (a hole lets inside and outside meet), the samples may still all fall on the
    # larger side. The pseudonormal signs of its band voxels expose that: they disagree
    # within a region only through a hole, a flipped face or a self-intersection.
    split = ((n_in > 0) & (n_out > 0)) | (n_amb > 0) | (n_in + n_out == 0)
    if not ctx.constant_regions:
        split |= (pn_in > 0) & (pn_out > 0)
    split &= ~on_surface
    state = n_in > n_out

    voxel_inside = _cc.region_state(vox_labels, state)
    uncertain = np.zeros(ctx.nv, bool)
    if split.any():
        t0 = time.perf_counter()
        if evaluate == ctx.winding and ctx.opened is not None:
            sel = _split_by_parts(ctx, split, _cc.selected_blocks(ctx.labels, split, ctx.dist.shape[0]),
                                  voxel_inside, uncertain)
        else:
            sel = _cc.gather_nodes(ctx.labels, split, ctx.nv)
        t1 = time.perf_counter()
        ins, am = evaluate(ctx.node_points(sel))
        logger.debug("split regions: seeds %.3f s, %d voxels one by one %.3f s", t1 - t0, len(sel),
                     time.perf_counter() - t1)
        voxel_inside[sel] = ins
        uncertain[sel] = am
    grid_inside = np.zeros(ctx.block_grid.shape, bool)
    coords, lab = ctx.empty_blocks
    if len(lab):
        reg = ctx.labels[ctx.nv + lab]
        gi = state[reg]
        redo = split[reg]
        if redo.any():
            t0 = time.perf_counter()
            if evaluate == ctx.winding:
                gi[redo] = _empty_by_seeds(ctx, coords[redo])
            else:
                gi[redo] = evaluate(coords[redo] * 8 + 3.5)[0]
            logger.debug("split regions: %d empty blocks evaluated in %.3f s", int(redo.sum()),
                         time.perf_counter() - t0)
        grid_inside[tuple((coords - ctx.grid_lo).T)] = gi
    return SignField(voxel_inside.reshape(-1, 512), grid_inside, uncertain.reshape(-1, 512),
                     k, int(split.sum()), ctx.evaluations)


def _split_by_parts(ctx: SignContext, split, blocks, voxel_inside, uncertain) -> np.ndarray:
    """Decide split regions' voxels from nearby seeds where ``w`` cannot cross 1/2.

    Along a surface-free path of ``L`` voxel steps ``w`` changes by at most ``G * L``
    (``G``: the block's gradient bound from the open edges), so a voxel whose nearest
    seed (:func:`~distmap.converters._kernels.components.local_seeds`) has ``|w|``
    farther than that, plus the fast winding error, from 1/2 takes the seed's side.
    Voxels near open edges (where ``G`` is large) are left for voxel-by-voxel
    evaluation. ``blocks`` (ascending) hold the split regions' voxels. Sets
    ``voxel_inside`` and ``uncertain`` for decided voxels and returns the other voxel
    nodes of the split regions, ascending.
    """
    if not len(blocks):
        return np.zeros(0, np.int64)
    grad = ctx.gradient_bounds(blocks)
    usable = grad < USABLE_GRADIENT  # a seed can decide at least its neighbours
    done = np.zeros(ctx.nv, bool)
    n_seeds = 0

    def by_seeds(blocks, grad, lattice, sub, walk=True):
        nonlocal n_seeds
        seeds, owner, steps = _cc.local_seeds(blocks, ctx.labels, split, ctx.opened, ctx.dist, lattice, sub, walk)
        pts, ptr = _cc.seed_points(blocks, ctx.block_origins, seeds)
        n_seeds += len(pts)
        w_seed = ctx.winding_values(pts)
        return _cc.decide_by_seeds(blocks, owner, steps, w_seed, ptr, grad, WINDING_ERROR, WINDING_AMBIGUITY,
                                   voxel_inside, uncertain, done, min(sub, 4))

    # Seeds at each part's farthest voxel first, bounding every walk by the part's size
    # (no walk needed far from open edges), then with the walks; where that leaves
    # voxels undecided, a lattice of seeds in those blocks.
    rest = [blocks[~usable]]
    bl, g = blocks[usable], grad[usable]
    for lattice, walk in ((False, False), (False, True), (True, True)):
        if not len(bl):
            break
        left = by_seeds(bl, np.repeat(g[:, None], 8, 1), lattice, 8, walk)
        if lattice:
            rest.append(bl[left])
        bl, g = bl[left], g[left]
    # Near open edges the block's bound is too loose: octants have their own, and walks
    # inside an octant from a denser lattice (every other voxel) need fewer steps.
    # Closer still, 2^3 cells (one seed per part, walks of at most 3 steps) leave only
    # the voxels within about two voxels of an open edge to be evaluated one by one.
    rest = np.sort(np.concatenate(rest))
    if len(rest):
        g8 = ctx.cell_bounds(rest, 4)
        some = (g8 < 0.5 - WINDING_ERROR).any(axis=1)
        if some.any():
            left = by_seeds(rest[some], g8[some], True, 4)
            rest = np.sort(np.concatenate([rest[~some], rest[some][left]]))
    if len(rest):
        g64 = ctx.cell_bounds(rest, 2)
        some = (g64 < 0.5 - WINDING_ERROR).any(axis=1)
        if some.any():
            by_seeds(rest[some], g64[some], False, 2)
    sel = _cc.undecided_nodes(blocks, ctx.labels, split, done)
    logger.debug("split regions: %d of %d blocks by seeds, %d seeds, %d voxels left",
                 int(usable.sum()), len(usable), n_seeds, len(sel))
    return sel


def _empty_by_seeds(ctx: SignContext, coords: np.ndarray) -> np.ndarray:
    """Inside flags of empty blocks (block coordinates (B, 3)) from a few seeds.

    The argument of :func:`_split_by_parts` one level up: empty blocks hold no
    surface, so within a cube of ``s^3`` blocks the blocks joined through empty
    neighbours take their part's seed side wherever ``|w_seed - 1/2|`` exceeds the
    cube's gradient bound times the path (8 voxels a step) plus the fast winding
    error. Cubes of 8, 4 and 2 blocks are tried in turn on what is left, and only
    the remaining blocks are evaluated one by one (far from open edges almost none).
    """
    shape = ctx.block_grid.shape
    local = coords - ctx.grid_lo
    pending = np.zeros(shape, bool)
    pending[tuple(local.T)] = True
    inside = np.zeros(shape, bool)
    s_seg, weights = ctx.open_segments
    for s in (8, 4, 2):
        pad = [(0, -n % s) for n in shape]
        p = np.pad(pending, pad)
        cells = np.argwhere(p.reshape(p.shape[0] // s, s, p.shape[1] // s, s, p.shape[2] // s, s)
                            .any(axis=(1, 3, 5))).astype(np.int64)
        if not len(cells):
            break
        seeds, owner, steps = _cc.coarse_seeds(pending, s, cells)
        ci, si = np.nonzero(seeds >= 0)
        q = seeds[ci, si].astype(np.int64)
        blk = cells[ci] * s + np.stack([q // (s * s), (q // s) % s, q % s], 1)
        w = np.full(seeds.shape, 0.5)
        w[ci, si] = ctx.winding_values((blk + ctx.grid_lo) * 8 + 3.5)
        half = 0.5 * (8 * s - 1)
        if not len(s_seg):
            grad = np.zeros(len(cells))
        elif float(len(cells)) * len(s_seg) > GRADIENT_WORK_LIMIT:
            grad = np.full(len(cells), np.inf)
        else:
            centres = ((cells * s + ctx.grid_lo) * 8 + half).astype(np.float64)
            grad = _wn.box_gradient_bounds(centres, half * np.sqrt(3.0), s_seg, weights)
        c2, q2 = np.nonzero(owner >= 0)
        ws = w[c2, owner[c2, q2]]
        st = steps[c2, q2]
        with np.errstate(invalid="ignore"):  # inf * 0 steps: the seed itself needs no bound
            reach = np.where(st > 0, grad[c2] * 8.0 * st, 0.0)
        take = np.abs(ws - 0.5) > reach + WINDING_ERROR
        b = cells[c2[take]] * s + np.stack([q2[take] // (s * s), (q2[take] // s) % s, q2[take] % s], 1)
        b = tuple(b.T)
        inside[b] = ws[take] > 0.5
        pending[b] = False
    rest = np.argwhere(pending)
    if len(rest):
        inside[tuple(rest.T)] = ctx.winding((rest + ctx.grid_lo) * 8 + 3.5)[0]
    logger.debug("empty blocks: %d decided, %d evaluated one by one", len(coords), len(rest))
    return inside[tuple(local.T)]


def _sign_flood(ctx: SignContext) -> SignField:
    ext = ctx.exterior_region()
    state = np.ones(ctx.regions, bool)
    state[ext] = False
    voxel_inside = state[ctx.labels[:ctx.nv]].reshape(-1, 512)
    grid_inside = np.zeros(ctx.block_grid.shape, bool)
    coords, lab = ctx.empty_blocks
    if len(lab):
        grid_inside[tuple((coords - ctx.grid_lo).T)] = state[ctx.labels[ctx.nv + lab]]
    return SignField(voxel_inside, grid_inside, np.zeros(voxel_inside.shape, bool), ctx.regions, 0, 0)


def _sign_pseudonormal(ctx: SignContext) -> SignField:
    pn = ctx.voxel_pseudonormal.reshape(-1)
    vox_labels = ctx.labels[:ctx.nv]
    k = ctx.regions
    _, n_in, n_out = _cc.region_counts(vox_labels, ctx.dist.reshape(-1), pn, k)
    state = n_in > n_out
    # Regions with no band voxel of their own (rare: isolated empty pockets) ask the
    # winding number at their samples.
    orphan = (n_in + n_out) == 0
    if orphan.any():
        samples, _ = _cc.component_samples(ctx.labels, k, ctx.dist, 1)
        reg = np.flatnonzero(orphan)
        nodes = samples[reg, 0]
        nodes = np.where(nodes >= 0, nodes, samples[reg, 1])
        ok = nodes >= 0
        ins, _ = ctx.winding(ctx.node_points(nodes[ok]))
        state[reg[ok]] = ins
    # A region is sign-constant by construction; voxels outvoted in theirs are suspect.
    voxel_inside, uncertain = _cc.pseudonormal_field(pn, vox_labels, state)
    grid_inside = np.zeros(ctx.block_grid.shape, bool)
    coords, lab = ctx.empty_blocks
    if len(lab):
        grid_inside[tuple((coords - ctx.grid_lo).T)] = state[ctx.labels[ctx.nv + lab]]
    split = int(((n_in > 0) & (n_out > 0)).sum())
    return SignField(voxel_inside.reshape(-1, 512), grid_inside, uncertain.reshape(-1, 512),
                     k, split, ctx.evaluations)


def uncap(field: SignField, ctx: SignContext, mesh_winding, cap_tris: np.ndarray, cap_loop: np.ndarray,
          loops: int) -> SignField:
    """Winding signs of an open mesh from those of the mesh closed by its hole caps.

    Parameters
    ----------
    field : SignField
        Winding signs of the capped mesh on ``ctx``'s band.
    ctx : SignContext
        The capped mesh's context (its band blocks cover the caps).
    mesh_winding : callable
        ``(M, 3)`` index-space points to ``(inside, ambiguous)`` by the open mesh's
        own fast winding number.
    cap_tris : (C, 9) float64
        Cap triangles, index space.
    cap_loop : (C,) int64
        Loop of each cap triangle.
    loops : int

    ``ctx.dist`` must hold the distances to the open mesh's faces (``inf`` beyond its band).

    Returns
    -------
    SignField
        ``voxel_inside`` and ``grid_inside`` of ``|w| > 1/2`` for the open mesh. Voxels
        where ``|w_C| > 1/4`` are uncertain (``|w|`` may lie within 1/4 of 1/2 there), as
        are voxels whose sign differs from the capped mesh's.
    """
    order = np.argsort(cap_loop, kind="stable")
    tris = np.ascontiguousarray(cap_tris[order])
    loop = cap_loop[order]
    start = np.searchsorted(loop, np.arange(loops + 1)).astype(np.int64)
    c3 = tris.reshape(-1, 3, 3)
    centre = c3[start[:-1], 2]  # corner 2 of every cap triangle is its loop's centre
    radius = np.zeros(loops)
    np.maximum.at(radius, loop, np.linalg.norm(c3[:, :2] - centre[loop][:, None], axis=2).max(1))
    area = np.bincount(loop, 0.5 * np.linalg.norm(np.cross(c3[:, 1] - c3[:, 0], c3[:, 2] - c3[:, 0]), axis=1),
                       minlength=loops)
    inside = field.voxel_inside.copy()
    uncertain = field.uncertain.copy()
    evaluations = field.evaluations
    lo = 0.5 - WINDING_AMBIGUITY
    bound = _wn.cap_winding_bounds(ctx.block_origins + 3.5, 3.5 * np.sqrt(3.0), centre, radius, area)
    near = np.flatnonzero(bound > lo)
    # Blocks with no band voxel of the open mesh (the caps' own band) only become tiles,
    # by their majority; where the caps may flip a block's centre, the block takes the
    # open mesh's sign there, as an empty block of the open mesh would.
    quiet = ~np.isfinite(ctx.dist.min(axis=1)[near])  # no finite distance (distances are never NaN)
    if quiet.any():
        qb = near[quiet]
        c = (ctx.block_origins[qb] + 3.5).astype(np.float64)
        far = np.flatnonzero(_wn.winding_reaches(c, tris, 0.5))
        if len(far):
            inside[qb[far]] = mesh_winding(c[far])[0][:, None]
            evaluations += len(far)
        near = near[~quiet]
    if len(near):
        classes = _wn.cap_classes(ctx.block_origins, near, ctx.dist, tris, start, centre, radius, area, lo, 0.5)
        uncertain[near] |= (classes & 1) > 0
        far = np.flatnonzero(classes >= 2)  # bit 1 (classes are 0 to 3), row-major
        if len(far):
            # Only these voxels change: set them, and flag those whose sign moved (no
            # copies of the near blocks' signs).
            blk, off = near[far >> 9], far & 511
            now = mesh_winding((ctx.block_origins[blk] + LEAF_OFFSETS[off]).astype(np.float64))[0]
            moved = now != inside[blk, off]
            inside[blk, off] = now
            uncertain[blk[moved], off[moved]] = True
            evaluations += len(far)
    grid_inside = field.grid_inside.copy()
    coords, _ = ctx.empty_blocks
    if len(coords):
        c = (coords * 8 + 3.5).astype(np.float64)
        sel = np.flatnonzero(_wn.cap_winding_bounds(c, 0.0, centre, radius, area) >= 0.5)
        if len(sel):
            sel = _below_in_cubes(coords, sel, tris, start)
        if len(sel):
            far = sel[_wn.winding_reaches(np.ascontiguousarray(c[sel]), tris, 0.5)]
            if len(far):
                grid_inside[tuple((coords[far] - ctx.grid_lo).T)] = mesh_winding(c[far])[0]
                evaluations += len(far)
    logger.debug("caps: %d loops, %d blocks near them, %d evaluations of the open mesh", loops, len(near),
                 evaluations - field.evaluations)
    return SignField(inside, grid_inside, uncertain, field.regions, field.split_regions, evaluations)


#: Empty blocks per cube edge whose centres one cap interval may clear at once.
_CUBE_BLOCKS = 4
#: Margin on 1/2 for a cube's interval: far above the rounding of w and of the sums that
#: winding_reaches compares (about 1e-14), so a cleared centre is one it finds below 1/2.
_CLEAR_MARGIN = 1e-9


def _below_in_cubes(coords: np.ndarray, sel: np.ndarray, tris: np.ndarray, start: np.ndarray) -> np.ndarray:
    """``sel`` without the empty blocks whose centres provably have ``|w_C| < 1/2``.

    Blocks are grouped in cubes of ``_CUBE_BLOCKS^3``; where the caps' interval over the
    ball around a cube's centre that holds its block centres (``w`` there plus the
    Biot-Savart bound on ``|grad w|`` times the radius, as
    :func:`~distmap.converters._kernels.winding.cap_classes` decides
    boxes) stays below 1/2, none of its blocks reaches 1/2, so
    :func:`~distmap.converters._kernels.winding.winding_reaches` would say False for
    each: they are dropped before it, leaving its answer unchanged.
    """
    s = _CUBE_BLOCKS
    # (np.unique over rows sorts them as opaque records: packed keys sort 4x faster, in the
    # same order)
    c = coords[sel] // s
    _, first, inv = np.unique(block_keys(c), return_index=True, return_inverse=True)
    cube = c[first]
    centres = (cube * (8 * s) + (8 * (s - 1) / 2 + 3.5)).astype(np.float64)
    w, r = _wn.cap_intervals(centres, 8 * (s - 1) / 2 * np.sqrt(3.0), tris, start)
    clear = np.abs(w) + r < 0.5 - _CLEAR_MARGIN  # inf radius: not clear
    return sel[~clear[inv.reshape(-1)]]


def _pseudonormal_reversed(pn: np.ndarray, inside: np.ndarray) -> bool:
    """Whether the voxels' pseudonormal signs are to be read reversed, for a mesh oriented
    as its signs say (fixed once).

    ``|w| > 1/2`` (and parity) do not depend on the winding direction, the
    pseudonormal does: on a mesh wound inward every one of its signs is reversed.
    The orientation is the one a clear majority of voxels agrees with, so an
    inside-out mesh (closed or not) is compared with the signs of its reversed
    faces, and only voxels that
    disagree with the chosen sign beyond that (flipped faces, self-intersections,
    holes) are flagged.
    """
    agree, disagree = _pn.pseudonormal_agreement(pn, inside)
    # Only a clear majority fixes it: where the faces are wound every which way (a
    # soup, internal walls) neither orientation is the mesh's, and the disagreement
    # keeps flagging what a sign method may have got wrong.
    return bool(disagree > ORIENTATION_MAJORITY * agree)


def sign_band(method: Sign, ctx: SignContext) -> SignField:
    """Signs of the band voxels and empty blocks by ``method`` (not ``AUTO``).

    Voxels where the pseudonormal sign (where it exists, for the orientation most
    voxels agree with: see :func:`_pseudonormal_reversed`) disagrees with the chosen
    method are added to ``uncertain``.
    """
    method = coerce_sign(method)
    if method is Sign.AUTO:
        raise InvalidInputError("sign_band needs a concrete method; resolve auto with choose_sign first")
    if method is Sign.PSEUDONORMAL:
        field = _sign_pseudonormal(ctx)
    elif method is Sign.FLOOD:
        field = _sign_flood(ctx)
    elif method is Sign.WINDING:
        field = _sign_by_samples(ctx, ctx.winding)
    else:
        field = _sign_by_samples(ctx, ctx.parity)
    if method is not Sign.PSEUDONORMAL:
        uncertain = _pn.with_disagreement(ctx.voxel_pseudonormal, field.voxel_inside, field.uncertain,
                                          flip=_pseudonormal_reversed(ctx.voxel_pseudonormal, field.voxel_inside))
        field = SignField(field.voxel_inside, field.grid_inside, uncertain, field.regions,
                          field.split_regions, field.evaluations)
    logger.debug("sign %s: %d regions, %d split, %d evaluations", method.value, field.regions,
                 field.split_regions, field.evaluations)
    return field
