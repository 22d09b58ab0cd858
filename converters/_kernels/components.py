"""Regions of constant sign: union-find over band voxels and empty blocks.

Two neighbouring voxel centres ``a`` and ``b`` (one voxel apart) lie on the same
side of the surface when the segment between them touches no triangle. Two tests
decide it: ``d(a) + d(b) > 1`` suffices (the open balls of radius ``d(a)`` and
``d(b)`` hold no surface point and together cover the segment), and otherwise an
exact segment-triangle test over the hierarchy (:func:`open_edges`). Joining every
such pair (union-find with path halving; Tarjan, *Efficiency of a good but not
linear set union algorithm*, JACM 22(2), 1975) splits the band into regions that
each lie on one side, without any dense voxel array: blocks beyond the band enter
as whole components of a block-resolution grid. Walls thinner than a voxel
separate regions, because the pairs straddling them touch the wall.

The regions are then signed by evaluating the chosen sign method at a few sample
points each (:func:`component_samples`), which is what makes robust signs cheap.

The kernels are C++ (``_cpp_mesh/components.cpp``, module ``_mesh_native``); these are
their thin wrappers.
"""

from __future__ import annotations

import numpy as np

from distmap.converters._kernels import _mesh_native as _native

# Pairs whose distances sum to at most 1 + SAFE_MARGIN (voxels) are not joined.
SAFE_MARGIN = 1e-9


#: Plane and edge tolerance of the segment test, voxels: wider than float64 rounding
#: of index coordinates, so a segment through a shared edge never slips between the
#: two triangles (the test errs towards "crossed", which only splits regions).
SEGMENT_TOL = 1e-9


def label_6(mask):
    """Connected components of a 3-D mask, 6-connected (faces), as ``scipy.ndimage.label``.

    Parameters
    ----------
    mask : (X, Y, Z) bool

    Returns
    -------
    labels : (X, Y, Z) int32
        1..n on the components, numbered in the order of their first voxel in C order
        (scipy's numbering with its default structure), 0 elsewhere.
    n : int
    """
    labels, n = _native.label_6(np.ascontiguousarray(mask, dtype=bool))
    return labels, int(n)


def union_roots(n: int, a, b) -> np.ndarray:
    """Components of a graph from its edge list: the root of each node.

    Parameters
    ----------
    n : int
        Number of nodes, ``0..n-1``.
    a, b : (m,) int64
        Edge ends, each in ``0..n-1``.

    Returns
    -------
    (n,) int64
        The smallest node of each node's component.
    """
    return _native.union_roots(int(n), np.ascontiguousarray(a, np.int64), np.ascontiguousarray(b, np.int64))


def open_edges(block_origins, keys, dist, nearest, signs, trust_signs, tris, node_lo, node_hi, child,
               start, count, order, key_bias, key_bits):
    """Which +x/+y/+z neighbour pairs of each voxel cannot be separated by the surface.

    A pair is open when ``d(a) + d(b) > 1`` (the balls argument in the module
    docstring; a neighbour outside every band block is beyond the band width, so at
    least one voxel from the surface), or else when no triangle touches the segment
    between them (the nearest triangles of both ends are tried first, then the
    hierarchy). With ``trust_signs`` (a watertight, consistently oriented mesh, whose
    pseudonormal signs are exact), a segment that misses both nearest triangles is
    open when both ends have the same sign and closed when they differ, skipping the
    hierarchy; voxels on the surface (sign 0) still take the exact test.

    Parameters
    ----------
    block_origins : (N, 3) int64
    keys : (N,) int64
        Sorted packed block keys, in the order of ``block_origins``.
    dist : (N, 512) float64
    nearest : (N, 512) int32
    signs : (N, 512) int8
        Pseudonormal sign per voxel (0 where undecided).
    trust_signs : bool
    tris : (F, 9) float64
    node_lo, node_hi, child, start, count, order
        A :func:`~distmap.converters._kernels.bvh.build_bvh` hierarchy over ``tris``.
    key_bias, key_bits : int
        Block key packing.

    Returns
    -------
    (N, 512) uint8
        Bit ``axis`` set when the pair (voxel, voxel + e_axis) is open.
    """
    return _native.open_edges(block_origins, keys, dist, nearest, signs, trust_signs, tris, node_lo, node_hi,
                              child, start, count, order, key_bias, key_bits)


def band_components(block_origins, keys, dist, opened, block_grid, grid_lo, n_empty, key_bias, key_bits):
    """Label regions of constant sign.

    Parameters
    ----------
    block_origins : (N, 3) int64
        ``ijk`` of each band block's minimum corner, in the order of ``keys``.
    keys : (N,) int64
        Sorted packed block keys.
    dist : (N, 512) float64
        Unsigned distance in voxels, ``inf`` where not computed (beyond the width).
    opened : (N, 512) uint8
        From :func:`open_edges`.
    block_grid : (X, Y, Z) int32
        Block-resolution grid around the band: the empty-region label (0 ..
        ``n_empty - 1``) of each block that is not a band block, -1 for band blocks.
        Unclipped, it has a margin of at least one empty block around the band; a
        neighbour beyond its edge (a clipped band) joins nothing.
    grid_lo : (3,) int64
        Block coordinates of ``block_grid[0, 0, 0]``.
    n_empty : int
        Number of empty-region labels.

    Returns
    -------
    labels : (N * 512 + n_empty,) int32
        Region of each band voxel (node ``n * 512 + offset``) then of each empty
        region (node ``N * 512 + label``), numbered 0 .. K - 1 in order of first node.
    k : int
        Number of regions.
    """
    return _native.band_components(block_origins, keys, dist, opened, block_grid, grid_lo, n_empty, key_bias,
                                   key_bits)


def component_samples(labels, k, dist, per_component, parts=0):
    """Up to ``per_component`` sample nodes per region, plus the region's farthest voxel.

    Empty-region nodes (``labels[N*512:]``, far from the surface) come first, then
    voxel nodes by a fixed hash priority, so the choice is deterministic: the lowest
    ``(priority, node)`` pairs, and the farthest voxel with the lowest node among
    equals. Two halves of the nodes are folded in parallel and merged when the
    regions are few enough for two sets of lists (``parts``: 0 chooses; 1 or more
    forces that many).

    Returns
    -------
    samples : (k, per_component + 1) int64
        Node indices, -1 padded.
    size : (k,) int64
        Number of voxel nodes per region.
    """
    return _native.component_samples(labels, k, dist, per_component, parts)


def gather_nodes(labels, selected, nv):
    """Voxel node indices whose region is flagged in ``selected`` (k,) bool, in order."""
    return _native.gather_nodes(labels, selected, nv)


def selected_blocks(labels, selected, n_blocks):
    """Band blocks (ascending) holding a voxel of a region flagged in ``selected`` (k,) bool."""
    return _native.selected_blocks(labels, selected, n_blocks)


def undecided_nodes(blocks, labels, selected, done):
    """Voxel nodes (ascending) of ``blocks`` in selected regions that ``done`` does not mark."""
    return _native.undecided_nodes(blocks, labels, selected, done)


def local_seeds(blocks, labels, selected, opened, dist, lattice, sub=8, walk=True):
    """Seed voxels for the selected regions' voxels of each block, and who is near which.

    Voxels are split into parts inside each ``sub^3`` cell of the block (joined by
    open edges, so by surface-free steps); each part gets a seed at its voxel
    farthest from the surface and, with ``lattice``, every voxel of the lattice
    ``{2, 6}^3`` (``sub = 8``) or ``{1, 3, 5, 7}^3`` (``sub = 4``) that belongs to a
    part is a seed too. A multi-source breadth-first walk inside each part then gives
    every voxel its nearest seed in steps.

    Parameters
    ----------
    blocks : (B,) int64
        Band blocks to process.
    labels : (N * 512 + n_empty,) int32
        Region per node.
    selected : (k,) bool
        Regions to split.
    opened : (N, 512) uint8
        Open-edge bits from :func:`open_edges`.
    dist : (N, 512) float64
    lattice : bool
    sub : int
        Cell edge in voxels, 8 (the block) or 4 (its octants: walks stay inside
        one octant, so an octant's gradient bound holds along them).
    walk : bool
        Without ``lattice``, ``False`` skips the walk: each voxel's owner is its part's
        seed and ``steps`` the part's size minus one, a bound on any shortest walk in
        it (a walk visits distinct voxels). Far from open edges that bound already
        decides, at half the cost.

    Returns
    -------
    seeds : (B, 512) int32
        Seed offsets per block, -1 past the last.
    owner : (B, 512) int32
        Per voxel, the index (into ``seeds[i]``) of its nearest seed; -1 for voxels of
        unselected regions.
    steps : (B, 512) int32
        Per voxel, the steps to that seed along open edges inside the block (with
        ``walk=False``, the bound above).
    """
    return _native.local_seeds(blocks, labels, selected, opened, dist, lattice, sub, walk)


def seed_points(blocks, block_origins, seeds):
    """Index-space points of the seeds from :func:`local_seeds`, block by block.

    Returns
    -------
    points : (S, 3) float64
    ptr : (B + 1,) int64
        Block ``i``'s seeds are ``points[ptr[i]:ptr[i + 1]]``, in ``seeds[i]`` order.
    """
    return _native.seed_points(blocks, block_origins, seeds)


def decide_by_seeds(blocks, owner, steps, w_seed, ptr, grad, error, ambiguity, inside, uncertain, done,
                    cell=4):
    """Give each voxel its seed's side where ``w`` provably stays on it.

    A voxel ``L`` steps from its seed (``owner``, ``steps`` from :func:`local_seeds`)
    takes the seed's side when ``| |w_seed| - 1/2 | > grad * L + error`` (``grad``
    (B, (8 / cell)^3): the bound on ``|grad w|`` per step over the walk's cell, cell
    ``(x // cell * m + y // cell) * m + z // cell`` with ``m = 8 // cell``; with
    ``cell = 4`` and all eight equal for walks over the whole block). Writes
    ``inside``, ``uncertain`` (the seed's margin below ``ambiguity``) and ``done`` at
    node ``block * 512 + offset``.

    Returns
    -------
    (B,) bool
        Blocks that kept an undecided voxel.
    """
    return _native.decide_by_seeds(blocks, owner, steps, w_seed, ptr, grad, error, ambiguity, inside, uncertain,
                                   done, cell)


def coarse_seeds(redo, s, cells):
    """Seeds for the empty blocks to decide, super-block by super-block.

    The block grid is cut into cubes of ``s^3`` blocks. Inside each cube the blocks
    to decide are split into 6-connected parts (empty blocks hold no surface, so
    moving between neighbours crosses none); each part gets one seed, its block
    nearest the cube's centre, and a breadth-first walk gives every block its steps
    (of 8 voxels) to that seed.

    Parameters
    ----------
    redo : (X, Y, Z) bool
        Empty blocks whose side is to be decided.
    s : int
        Cube edge in blocks.
    cells : (C, 3) int64
        Cube coordinates to process (block ``cells * s + (i, j, k)``).

    Returns
    -------
    seeds : (C, s^3) int32
        Local index ``(i * s + j) * s + k`` of each part's seed, -1 past the last.
    owner : (C, s^3) int32
        Per local block, the part (index into ``seeds[c]``), -1 where not to decide.
    steps : (C, s^3) int32
        Block steps to the seed.
    """
    return _native.coarse_seeds(redo, s, cells)


def region_counts(vox_labels, dist, pn, k):
    """Per region: voxels off the surface, and voxels the pseudonormal puts inside / outside.

    Parameters
    ----------
    vox_labels : (M,) int32
        Region of each band voxel.
    dist : (M,) float64
    pn : (M,) int8
        Pseudonormal sign (-1 inside, +1 outside, 0 undecided).
    k : int

    Returns
    -------
    off_surface, pn_in, pn_out : (k,) int64
    """
    return _native.region_counts(vox_labels, dist, pn, k)


def pseudonormal_field(pn, vox_labels, state):
    """Voxel signs from their pseudonormal where it has one, else from their region.

    Parameters
    ----------
    pn : (M,) int8
        Pseudonormal sign (-1 inside, +1 outside, 0 undecided).
    vox_labels : (M,) int32
        Region of each band voxel.
    state : (k,) bool
        Inside state of each region.

    Returns
    -------
    inside : (M,) bool
        ``pn < 0`` where ``pn != 0``, else ``state[vox_labels]``.
    uncertain : (M,) bool
        ``pn != 0`` and ``(pn < 0) != state[vox_labels]``.
    """
    return _native.pseudonormal_field(pn, vox_labels, state)


def region_state(vox_labels, state):
    """``state[vox_labels]``: (M,) bool, each band voxel's region state, in parallel.

    ``vox_labels`` (M,) int32 regions, ``state`` (k,) bool.
    """
    return _native.region_state(vox_labels, state)
