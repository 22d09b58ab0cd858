"""Mesh topology: welded vertex ids, edge tables, defects and pseudonormals.

Everything here works on *welded* ids: vertices at bit-identical positions share
an id, so an STL (which repeats every corner) has the same topology as the
indexed mesh it came from. Welding never moves a vertex; merging *nearby*
vertices is a repair (:mod:`distmap.converters._repair`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np

from distmap.converters._kernels import topology as _tk
from distmap.converters._kernels.pseudonormal import feature_normals

__all__ = ["Topology", "MeshDiagnostics", "HoleCaps"]


@dataclass(frozen=True)
class MeshDiagnostics:
    """What :meth:`Topology.diagnostics` found; every count is of the welded mesh.

    Attributes
    ----------
    triangles, vertices : int
        Triangle count and distinct vertex positions.
    degenerate_faces : int
        Faces with a repeated corner or zero area.
    duplicate_faces : int
        Faces whose corner set repeats an earlier face.
    boundary_edges, nonmanifold_edges : int
        Edges with one face, and with three or more.
    inconsistent_edges : int
        Two-face edges whose faces traverse them in the same direction.
    pieces : int
        Connected pieces (through shared vertices).
    self_intersecting_faces : int
        Faces crossing a non-neighbouring face; -1 when not computed.
    signed_volume : float
        Sum of signed tetrahedron volumes (world units cubed); the enclosed volume
        for a closed outward mesh, negative for an inside-out one.
    """

    triangles: int
    vertices: int
    degenerate_faces: int
    duplicate_faces: int
    boundary_edges: int
    nonmanifold_edges: int
    inconsistent_edges: int
    pieces: int
    self_intersecting_faces: int
    signed_volume: float

    @property
    def watertight(self) -> bool:
        """Every edge has exactly two faces."""
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0

    @property
    def oriented(self) -> bool:
        """Neighbouring faces agree on their orientation."""
        return self.inconsistent_edges == 0

    @property
    def clean(self) -> bool:
        """Watertight, oriented, outward, with no self-intersections or degenerate faces.

        The meshes for which the pseudonormal sign is exact (Bærentzen & Aanæs 2005).
        """
        return (self.watertight and self.oriented and self.self_intersecting_faces == 0
                and self.degenerate_faces == 0 and self.duplicate_faces == 0
                and self.signed_volume > 0.0)

    def defects(self) -> list[str]:
        """Short human-readable list of what is wrong (empty when clean)."""
        out = []
        for name in ("degenerate_faces", "duplicate_faces", "boundary_edges",
                     "nonmanifold_edges", "inconsistent_edges", "self_intersecting_faces"):
            v = getattr(self, name)
            if v > 0:
                out.append(f"{v} {name.replace('_', ' ')}")
        if self.watertight and self.oriented and self.signed_volume <= 0.0:
            out.append("inside out (negative volume)")
        return out

    def to_metadata(self, prefix: str = "mesh_") -> dict:
        """Flat metadata entries (str keys, int/float/bool values)."""
        d = {prefix + k: v for k, v in asdict(self).items()}
        d[prefix + "watertight"] = self.watertight
        d[prefix + "oriented"] = self.oriented
        return d


@dataclass(frozen=True, eq=False)
class HoleCaps:
    """Fans that close every boundary loop of a mesh (:meth:`Topology.hole_caps`).

    Attributes
    ----------
    vertices : (U + L, 3) float64
        The welded positions, then one centre (the mean of its loop's vertices) per loop.
    faces : (C, 3) int64
        Cap triangles into ``vertices``: for each boundary edge ``a -> b`` (as its face
        runs it), the triangle ``(b, a, centre)``, so the mesh with its caps runs every
        edge once each way.
    loop : (C,) int64
        Loop of each cap triangle.
    loops : int
    """

    vertices: np.ndarray
    faces: np.ndarray
    loop: np.ndarray
    loops: int


class Topology:
    """Welded connectivity of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = vertices
        self.faces = faces

    @cached_property
    def weld(self) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (F, 3) int64, positions (U, 3) float64)``: corners by welded id."""
        v = np.ascontiguousarray(self.vertices, np.float64)
        # Positions compared bit for bit (+0.0 and -0.0 made equal first).
        v = v + 0.0
        ids, first = _tk.weld(v.view(np.int64))
        return ids[self.faces], v[first]

    @property
    def ids(self) -> np.ndarray:
        return self.weld[0]

    @cached_property
    def face_geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """``(unit normals (F, 3), areas (F,))``; zero normal for zero-area faces."""
        unit, area, _ = self._faces
        return unit, area

    @cached_property
    def _faces(self):
        return _tk.face_geometry(np.ascontiguousarray(self.vertices, np.float64),
                                 np.ascontiguousarray(self.faces, np.int64))

    @cached_property
    def degenerate(self) -> np.ndarray:
        """(F,) bool: repeated welded corner or zero area."""
        i = self.ids
        return (i[:, 0] == i[:, 1]) | (i[:, 1] == i[:, 2]) | (i[:, 0] == i[:, 2]) | (self.face_geometry[1] == 0)

    @cached_property
    def edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Undirected edge table over non-degenerate faces.

        Returns
        -------
        edge_of : (F, 3) int64
            Edge index of edge ``e`` (ab, bc, ca) of each face; -1 for degenerate faces.
        counts : (E,) int64
            Faces per edge.
        same_dir : (E,) int64
            Number of extra faces that traverse the edge in an already-used direction.
        """
        edge_of, _, fwd, bwd = self._edge_table
        counts = fwd + bwd
        same_dir = np.maximum(fwd - 1, 0) + np.maximum(bwd - 1, 0)
        return edge_of, counts, same_dir

    @cached_property
    def _edge_table(self):
        return _tk.edge_table(np.ascontiguousarray(self.ids), np.ascontiguousarray(~self.degenerate))

    @cached_property
    def open_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Edges whose faces do not pair up, with their multiplicity.

        Returns
        -------
        segments : (E, 2, 3) float64
            End points (welded positions), in the direction the faces' loops (a -> b,
            b -> c, c -> a) run the edge more often.
        net : (E,) int64
            ``|uses in one direction - uses in the other|`` over non-degenerate faces:
            1 for a boundary edge, 2 for an edge two faces run the same way, and so on.
            Interior edges of a consistently oriented mesh have 0 and are left out.
        """
        _, pos = self.weld
        _, ends, fwd, bwd = self._edge_table
        net = fwd - bwd
        keep = net != 0
        # Orient each edge the way its faces' loops run it more often.
        e = np.where((net > 0)[:, None], ends, ends[:, ::-1])[keep]
        return pos[e], np.abs(net[keep])

    def hole_caps(self, *, max_loops: int = 1024) -> HoleCaps | None:
        """Fans closing the boundary loops, or None when the holes are not simple loops.

        Capping needs a mesh whose only open edges are boundary edges (no non-manifold
        or inconsistently oriented edge) that form vertex-disjoint loops: each boundary
        vertex starts exactly one boundary edge and ends exactly one. The faces and the
        caps together are then closed and consistently oriented, so their winding number
        is an integer off the surface (see :mod:`distmap.converters._sign`). Zero-area
        cap triangles (a loop whose centre lies on one of its edges' lines) would leave
        gaps in that surface, so such a mesh is not capped either.

        A mesh with more than ``max_loops`` loops is not capped (a soup's every
        triangle is a loop). Nor is one with a crack: a loop most of whose
        vertices lie on another loop (unwelded seams, as in an STL of a CAD part),
        within 1e-3 of its mean edge length; such loops separate nothing, so capping
        them costs and gains nothing.
        """
        d = self._diagnostics
        if d.boundary_edges == 0 or d.nonmanifold_edges or d.inconsistent_edges:
            return None
        _, pos = self.weld
        _, ends, fwd, bwd = self._edge_table
        one = (fwd + bwd) == 1
        # Each boundary edge as its face runs it.
        run = np.where((fwd[one] == 1)[:, None], ends[one], ends[one][:, ::-1]).astype(np.int64)
        n = len(pos)
        if (np.bincount(run[:, 0], minlength=n) > 1).any() or (np.bincount(run[:, 1], minlength=n) > 1).any():
            return None  # two loops touch at a vertex: the loops are not vertex-disjoint
        nxt = np.full(n, -1, np.int64)
        nxt[run[:, 0]] = run[:, 1]
        loop_of = np.full(n, -1, np.int64)
        loops = 0
        # With one edge in and one out at every boundary vertex, following the edges
        # from any of them comes back to it: each walk is one loop.
        for a in run[:, 0]:
            if loop_of[a] >= 0:
                continue
            x = a
            while loop_of[x] < 0:
                loop_of[x] = loops
                x = nxt[x]
            loops += 1
        if loops > max_loops:
            return None
        lp = loop_of[run[:, 0]]
        size = np.bincount(lp, minlength=loops)
        p = pos[run[:, 0]]
        if loops > 1:
            edge = np.bincount(lp, np.linalg.norm(pos[run[:, 1]] - p, axis=1), minlength=loops) / size
            # The welded boundary vertices are distinct points: a crack vertex's nearest
            # other vertex lies on another loop, within the tolerance (a grid search in
            # cells of the tolerance, not a k-d tree: scipy.spatial costs a third of a
            # second to import, more than the rest of a mesh's checks).
            q = _tk.nearest_within(np.ascontiguousarray(p), 1e-3 * edge[lp])
            crack = np.zeros(len(p), bool)
            found = q >= 0
            crack[found] = lp[q[found]] != lp[found]
            if (np.bincount(lp, crack, minlength=loops) > 0.5 * size).any():
                return None
        centres = np.zeros((loops, 3))
        np.add.at(centres, lp, p)
        centres /= size[:, None]
        capf = np.stack([run[:, 1], run[:, 0], n + lp], axis=1)
        verts = np.concatenate([pos, centres])
        c = verts[capf]
        area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
        if not (area > 0.0).all():
            return None
        return HoleCaps(vertices=verts, faces=capf, loop=lp, loops=loops)

    def diagnostics(self, *, self_intersections: np.ndarray | None = None) -> MeshDiagnostics:
        """Count the defects (see :class:`MeshDiagnostics`).

        Parameters
        ----------
        self_intersections : (F,) bool, optional
            Result of the self-intersection kernel, if computed.
        """
        import dataclasses

        base = self._diagnostics
        if self_intersections is None:
            return base
        return dataclasses.replace(base, self_intersecting_faces=int(np.count_nonzero(self_intersections)))

    @cached_property
    def _diagnostics(self) -> MeshDiagnostics:
        ids, pos = self.weld
        deg = self.degenerate
        _, counts, same_dir = self.edges
        duplicates = int(_tk.duplicate_faces(np.ascontiguousarray(ids), np.ascontiguousarray(~deg)))
        two = counts == 2
        vol = float(self._faces[2])
        return MeshDiagnostics(
            triangles=int(len(self.faces)),
            vertices=int(len(pos)),
            degenerate_faces=int(deg.sum()),
            duplicate_faces=duplicates,
            boundary_edges=int((counts == 1).sum()),
            nonmanifold_edges=int((counts > 2).sum()),
            inconsistent_edges=int((two & (same_dir > 0)).sum()),
            pieces=self.pieces,
            self_intersecting_faces=-1,
            signed_volume=vol,
        )

    @cached_property
    def pieces(self) -> int:
        """Connected pieces through shared (welded) vertices, over all faces."""
        ids, pos = self.weld
        if not len(ids):
            return 0
        return int(_tk.count_pieces(np.ascontiguousarray(ids), len(pos)))

    def pseudonormals(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Angle-weighted pseudonormals (Bærentzen & Aanæs 2005).

        Returns
        -------
        face_n : (F, 3) float64
            Unit face normals.
        edge_n : (F, 3, 3) float64
            For edge ``e`` (ab, bc, ca) of face ``f``: the sum of the unit normals of
            every face on that edge (all of them on a non-manifold edge).
        corner_n : (F, 3, 3) float64
            For corner ``c`` of face ``f``: the sum over faces around that (welded)
            vertex of the face's angle there times its unit normal.
        """
        ids, pos = self.weld
        edge_of, counts, _ = self.edges
        return feature_normals(np.ascontiguousarray(self.vertices), np.ascontiguousarray(self.faces),
                               np.ascontiguousarray(ids), np.ascontiguousarray(edge_of), len(counts), len(pos))
