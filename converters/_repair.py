"""Mesh repair, only when asked, always reported.

:func:`repair_mesh` runs, in order: merge vertices closer than a tolerance, drop
degenerate and duplicate faces, make each piece's orientation consistent and
outward, and close holes (MeshLab's ``meshing_close_holes`` through pymeshlab;
Cignoni et al., *MeshLab: an open-source mesh processing tool*, Eurographics
Italian Chapter 2008). Each step's effect is counted in a :class:`RepairReport`,
which the converter writes into the grid's metadata.

Orientation: faces that share a two-face edge must traverse it in opposite
directions; a breadth-first walk over those edges assigns each face a flip so
that they do (a 2-colouring; pieces where no assignment exists, like a Möbius
strip, are reported as non-orientable). A closed piece whose signed volume is
then negative is inside out and is flipped whole.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from distmap._deps import optional_import
from distmap.converters._topology import Topology

__all__ = ["RepairReport", "repair_mesh"]

logger = logging.getLogger(__name__)

#: Vertices closer than this fraction of the bounding-box diagonal are merged.
MERGE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class RepairReport:
    """What :func:`repair_mesh` changed.

    Attributes
    ----------
    merged_vertices : int
        Vertices merged into another within the tolerance.
    degenerate_faces, duplicate_faces : int
        Faces dropped.
    flipped_faces : int
        Faces reversed to make orientation consistent and outward.
    inside_out_pieces : int
        Closed pieces flipped whole because their volume was negative.
    nonorientable_pieces : int
        Pieces whose orientation cannot be made consistent (left as they are).
    holes_closed : int
        Boundary loops filled.
    added_faces : int
        Faces added by hole filling.
    notes : tuple of str
        Anything that did not work (a step skipped, and why).
    """

    merged_vertices: int = 0
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    flipped_faces: int = 0
    inside_out_pieces: int = 0
    nonorientable_pieces: int = 0
    holes_closed: int = 0
    added_faces: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)

    def summary(self) -> str:
        """One line for metadata and logs."""
        parts = [
            f"merged {self.merged_vertices} vertices",
            f"dropped {self.degenerate_faces} degenerate and {self.duplicate_faces} duplicate faces",
            f"flipped {self.flipped_faces} faces ({self.inside_out_pieces} inside-out pieces)",
            f"closed {self.holes_closed} holes with {self.added_faces} faces",
        ]
        if self.nonorientable_pieces:
            parts.append(f"{self.nonorientable_pieces} non-orientable pieces left as they are")
        return "; ".join(parts + list(self.notes))

    @property
    def changed(self) -> bool:
        return bool(self.merged_vertices or self.degenerate_faces or self.duplicate_faces
                    or self.flipped_faces or self.added_faces)


def _merge_vertices(v: np.ndarray, f: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Snap to a ``tol`` lattice and merge what lands together (first position kept)."""
    if tol > 0:
        q = np.round(v / tol).astype(np.int64)
    else:
        q = v.copy()
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    return v[first], inv[f], int(len(v) - len(first))


def _orient(f: np.ndarray, topo: Topology) -> tuple[np.ndarray, int, int]:
    """Consistent orientation per piece: returns (flip mask, pieces, non-orientable pieces)."""
    edge_of, counts, _ = topo.edges
    ids = topo.ids
    nf = len(f)
    # Faces on each two-face edge, and whether they run it the same way.
    flat_e = edge_of.reshape(-1)
    ok = flat_e >= 0
    fe = np.flatnonzero(ok)
    e = flat_e[ok]
    two = counts[e] == 2
    fe, e = fe[two], e[two]
    order = np.argsort(e, kind="stable")
    fe, e = fe[order], e[order]
    fa, fb = fe[0::2] // 3, fe[1::2] // 3
    ca, cb = fe[0::2] % 3, fe[1::2] % 3
    same = ids[fa, ca] == ids[fb, cb]  # same start vertex: same direction
    adj: list[list[tuple[int, bool]]] = [[] for _ in range(nf)]
    for a, b, s in zip(fa.tolist(), fb.tolist(), same.tolist()):
        adj[a].append((b, s))
        adj[b].append((a, s))
    flip = np.zeros(nf, bool)
    seen = np.zeros(nf, bool)
    pieces = 0
    bad = 0
    piece_of = np.full(nf, -1, np.int64)
    for s0 in range(nf):
        if seen[s0]:
            continue
        pieces += 1
        conflict = False
        seen[s0] = True
        piece_of[s0] = pieces - 1
        dq = deque([s0])
        while dq:
            a = dq.popleft()
            for b, same_dir in adj[a]:
                want = flip[a] ^ same_dir
                if not seen[b]:
                    seen[b] = True
                    flip[b] = want
                    piece_of[b] = pieces - 1
                    dq.append(b)
                elif flip[b] != want:
                    conflict = True
        bad += int(conflict)
    return flip, piece_of, bad


def repair_mesh(vertices, faces, *, merge_tolerance: float = MERGE_TOLERANCE, close_holes: bool = True):
    """Repair a triangle mesh; see the module docstring for the steps.

    Parameters
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    merge_tolerance : float
        Relative to the bounding-box diagonal.
    close_holes : bool
        Fill boundary loops with pymeshlab (needs the ``mesh`` extra).

    Returns
    -------
    vertices : (V', 3) float64
    faces : (F', 3) int64
    report : RepairReport
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    notes = []
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0
    v, f, merged = _merge_vertices(v, f, merge_tolerance * diag)

    topo = Topology(v, f)
    deg = topo.degenerate
    n_deg = int(deg.sum())
    f = f[~deg]
    s = np.sort(f, axis=1)
    _, first = np.unique(s, axis=0, return_index=True)
    keep = np.zeros(len(f), bool)
    keep[first] = True
    n_dup = int(len(f) - keep.sum())
    f = f[keep]

    flipped = inside_out = nonorientable = 0
    if len(f):
        topo = Topology(v, f)
        flip, piece_of, nonorientable = _orient(f, topo)
        f = np.where(flip[:, None], f[:, ::-1], f)
        flipped = int(flip.sum())
        # Inside-out closed pieces: negative signed volume.
        topo = Topology(v, f)
        edge_of, counts, _ = topo.edges
        p = v[f]
        vol = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])) / 6.0
        n_pieces = int(piece_of.max()) + 1
        piece_vol = np.bincount(piece_of, weights=vol, minlength=n_pieces)
        open_edge = np.zeros(n_pieces, bool)
        boundary = counts[np.maximum(edge_of, 0)] == 1
        boundary &= edge_of >= 0
        np.logical_or.at(open_edge, piece_of[boundary.any(axis=1)], True)
        flip_piece = (piece_vol < 0) & ~open_edge
        if flip_piece.any():
            fp = flip_piece[piece_of]
            f = np.where(fp[:, None], f[:, ::-1], f)
            flipped += int(fp.sum())
            inside_out = int(flip_piece.sum())

    holes = added = 0
    if close_holes and len(f):
        _, counts, _ = Topology(v, f).edges
        n_boundary = int((counts == 1).sum())
        if n_boundary:
            pymeshlab = optional_import("pymeshlab", extra="mesh")
            try:
                v, f, holes, added = _close_holes(pymeshlab, v, f, n_boundary)
            except pymeshlab.PyMeshLabException as exc:
                notes.append(f"hole closing failed ({exc})")
    report = RepairReport(merged, n_deg, n_dup, flipped, inside_out, nonorientable, holes, added, tuple(notes))
    logger.info("repair: %s", report.summary())
    return np.ascontiguousarray(v), np.ascontiguousarray(f, np.int64), report


def _close_holes(pymeshlab, v, f, n_boundary):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    before = ms.current_mesh().face_number()
    ms.meshing_close_holes(maxholesize=int(n_boundary) + 1, selfintersection=False)
    m = ms.current_mesh()
    nv = np.asarray(m.vertex_matrix(), np.float64)
    nf = np.asarray(m.face_matrix(), np.int64)
    added = int(m.face_number() - before)
    _, counts, _ = Topology(nv, nf).edges
    after = int((counts == 1).sum())
    # Holes closed: count boundary loops that disappeared (edges / loops is unknown,
    # so report loops as connected boundary components before minus after).
    holes = _boundary_loops(v, f) - _boundary_loops(nv, nf)
    logger.debug("close holes: %d -> %d boundary edges", n_boundary, after)
    return nv, nf, int(max(holes, 0)), added


def _boundary_loops(v, f) -> int:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    topo = Topology(v, f)
    edge_of, counts, _ = topo.edges
    ids = topo.ids
    b = np.flatnonzero((edge_of >= 0).reshape(-1) & (counts[np.maximum(edge_of, 0)].reshape(-1) == 1))
    if not len(b):
        return 0
    fi, ci = b // 3, b % 3
    a = ids[fi, ci]
    c = ids[fi, (ci + 1) % 3]
    n = int(max(a.max(), c.max()) + 1)
    g = coo_matrix((np.ones(len(a)), (a, c)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return int(len(np.unique(lab[np.concatenate([a, c])])))
