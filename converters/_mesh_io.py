"""Meshes from files: :func:`load_mesh` runs a format's reader and makes its raw record a :class:`Mesh`.

Each format is read in layers, as trimesh's ``exchange`` modules are: a header
parser and a payload reader (:mod:`distmap.converters._mesh_read`, one reader per
format) give a :class:`~distmap.converters._mesh_read.RawMesh`; the loader here
triangulates its polygons (quads along the diagonal that keeps both halves facing
the polygon's Newell normal, larger polygons by ear clipping, the count recorded in
:attr:`Mesh.notes`), checks indices and values, and returns a :class:`Mesh`; each
layer is testable alone. A partial mesh is never returned.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from distmap.converters._mesh_read import READERS, RawMesh, decode_tristrips
from distmap.errors import FormatError, InvalidInputError
from distmap.formats._safe_io import check_input_file
from distmap.progress import staged

__all__ = ["Mesh", "RawMesh", "load_mesh", "bounds", "MESH_SUFFIXES", "triangulate", "decode_tristrips"]

#: The suffixes the readers read (the mesh converter's record lists the same; a test checks).
MESH_SUFFIXES = tuple(READERS)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh as read from a file.

    Attributes
    ----------
    vertices : (V, 3) float64
        Positions, file units times ``scale``.
    faces : (F, 3) int64
        Triangles (polygons triangulated).
    path : Path or None
        Source file.
    format : str
        ``"stl"``, ``"obj"``, ``"ply"``, ``"off"``, ``"gltf"`` or ``"3mf"``.
    scale : float
        Factor applied to the file's coordinates.
    part_ids : (F,) int32
        Part of each triangle (glTF node, 3MF build item, OBJ object; 0 otherwise).
    part_names : tuple of str
        Unique part names.
    polygons : int
        Faces in the file before triangulation (strips count their triangles).
    notes : tuple of str
        What the reader did beyond copying (triangulated, decoded strips, units...).
    unit : str or None
        Length unit the file declares (a :data:`distmap.units.UNIT_MM` key: 3MF's
        ``unit`` attribute, metres for glTF), before ``scale``; None when the format
        has none (STL, OBJ, PLY, OFF).
    """

    vertices: np.ndarray
    faces: np.ndarray
    path: Path | None = None
    format: str = ""
    scale: float = 1.0
    part_ids: np.ndarray | None = None
    part_names: tuple[str, ...] = ("mesh",)
    polygons: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)
    unit: str | None = None

    def __post_init__(self):
        if self.part_ids is None:
            object.__setattr__(self, "part_ids", np.zeros(len(self.faces), np.int32))
        for a in (self.vertices, self.faces, self.part_ids):
            a.setflags(write=False)

    def part(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices, faces)`` of one part, with only the vertices it uses."""
        f = self.faces[self.part_ids == index]
        used, inv = np.unique(f, return_inverse=True)
        return self.vertices[used], inv.reshape(-1, 3).astype(np.int64)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(min_xyz, max_xyz)`` of the vertices used by faces."""
        p = self.vertices[np.unique(self.faces)]
        return p.min(0), p.max(0)


# -- polygons -----------------------------------------------------------------------------
def _newell(p: np.ndarray) -> np.ndarray:
    """Newell normal of (..., n, 3) polygons (not normalised)."""
    q = np.roll(p, -1, axis=-2)
    return np.stack([
        ((p[..., 1] - q[..., 1]) * (p[..., 2] + q[..., 2])).sum(-1),
        ((p[..., 2] - q[..., 2]) * (p[..., 0] + q[..., 0])).sum(-1),
        ((p[..., 0] - q[..., 0]) * (p[..., 1] + q[..., 1])).sum(-1),
    ], -1)


def _ear_clip(poly: list[int], v: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear clipping in the plane of the polygon's Newell normal (Eberly, *Triangulation by ear clipping*, 2002)."""
    p = v[poly]
    n = _newell(p)
    axis = int(np.argmax(np.abs(n)))
    keep = [a for a in range(3) if a != axis]
    xy = p[:, keep]
    if n[axis] < 0:
        xy = xy[:, ::-1]
    idx = list(range(len(poly)))
    out = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3 and guard < 10 * len(poly) ** 2:
        guard += 1
        m = len(idx)
        for t in range(m):
            i0, i1, i2 = idx[(t - 1) % m], idx[t], idx[(t + 1) % m]
            a, b, c = xy[i0], xy[i1], xy[i2]
            if cross(a, b, c) <= 0:
                continue  # reflex or flat corner
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = xy[j]
                if cross(a, b, q) >= 0 and cross(b, c, q) >= 0 and cross(c, a, q) >= 0:
                    inside = True
                    break
            if not inside:
                out.append((poly[i0], poly[i1], poly[i2]))
                del idx[t]
                break
        else:
            break  # no ear (degenerate polygon): fan the rest
    for t in range(1, len(idx) - 1):
        out.append((poly[idx[0]], poly[idx[t]], poly[idx[t + 1]]))
    return out


def triangulate(flat: np.ndarray, sizes: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Triangulate polygons given as concatenated corner indices and corner counts.

    Parameters
    ----------
    flat : (sum(sizes),) int64
    sizes : (P,) int64, each >= 3
    vertices : (V, 3) float64

    Returns
    -------
    faces : (F, 3) int64
    source : (F,) int64
        Polygon each triangle came from, in order.
    split : int
        Polygons with more than three corners.
    """
    flat = np.asarray(flat, np.int64)
    sizes = np.asarray(sizes, np.int64)
    start = np.zeros(len(sizes) + 1, np.int64)
    np.cumsum(sizes, out=start[1:])
    faces, source = [], []
    tri = np.flatnonzero(sizes == 3)
    if len(tri):
        faces.append(flat[start[tri][:, None] + np.arange(3)])
        source.append(tri)
    quad = np.flatnonzero(sizes == 4)
    if len(quad):
        q = flat[start[quad][:, None] + np.arange(4)]
        p = vertices[q]
        nrm = _newell(p)
        # Diagonal 0-2 unless one of its halves faces against the quad's normal.
        t1 = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        t2 = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])
        alt = (np.einsum("ij,ij->i", t1, nrm) < 0) | (np.einsum("ij,ij->i", t2, nrm) < 0)
        faces += [np.where(alt[:, None], q[:, [0, 1, 3]], q[:, [0, 1, 2]]),
                  np.where(alt[:, None], q[:, [1, 2, 3]], q[:, [0, 2, 3]])]
        source += [quad, quad]
    for i in np.flatnonzero(sizes > 4):
        t = _ear_clip(flat[start[i]:start[i + 1]].tolist(), vertices)
        faces.append(np.asarray(t, np.int64).reshape(-1, 3))
        source.append(np.full(len(t), i, np.int64))
    if not faces:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64), 0
    f = np.concatenate(faces)
    src = np.concatenate(source)
    order = np.argsort(src, kind="stable")
    return f[order], src[order], int((sizes > 3).sum())


# -- the loader ---------------------------------------------------------------------------
def _unique_names(names: list[str]) -> tuple[str, ...]:
    out, seen = [], {}
    for n in names:
        base = n or "part"
        k = seen.get(base, 0)
        seen[base] = k + 1
        out.append(base if k == 0 else f"{base}.{k}")
    return tuple(out)


@staged("mesh: reading")
def load_mesh(path, *, scale: float = 1.0) -> Mesh:
    """Read a triangle mesh from a file, completely or not at all.

    Parameters
    ----------
    path : str or Path
        ``.stl``, ``.obj``, ``.ply``, ``.off``, ``.glb``, ``.gltf`` or ``.3mf``.
    scale : float
        Multiply coordinates by this (a unit change; 3MF files state their unit in
        :attr:`Mesh.notes`, glTF files are in metres).

    Returns
    -------
    Mesh

    Raises
    ------
    InvalidInputError
        If the path does not exist, the suffix is unknown or ``scale`` is bad.
    FormatError
        If the file is truncated, corrupt, not what its suffix says, or holds no faces.
    UnsupportedFormatError
        If the file is valid but uses something the reader cannot represent.
    """
    p = Path(path)
    try:
        s = float(scale)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"scale must be a positive number, got {scale!r}") from exc
    if not (np.isfinite(s) and s > 0):
        raise InvalidInputError(f"scale must be a finite positive number, got {scale!r}")
    check_input_file(p)
    suffix = p.suffix.lower()
    if suffix not in READERS:
        raise InvalidInputError(f"{p}: unknown mesh suffix {suffix!r}; known: {', '.join(MESH_SUFFIXES)}")
    fmt, reader = READERS[suffix]
    raw = reader(p)
    v = np.asarray(raw.vertices, np.float64).reshape(-1, 3)
    notes = list(raw.notes)
    names = list(raw.part_names or ["mesh"])
    if raw.triangles is not None:
        f = np.asarray(raw.triangles, np.int64).reshape(-1, 3)
        part_ids = np.asarray(raw.part_ids if raw.part_ids is not None else np.zeros(len(f)), np.int64)
        polygons = len(f) if raw.polygons is None else raw.polygons
    else:
        flat, sizes = raw.flat, raw.sizes
        if len(flat) and (flat.min() < 0 or flat.max() >= len(v)):
            raise FormatError(f"{p}: face indices out of range [0, {len(v) - 1}]")
        f, src, split = triangulate(flat, sizes, v)
        polygons = len(sizes)
        if split:
            notes.append(f"triangulated {split} polygons with more than 3 corners")
        part_of = raw.part_ids
        part_ids = part_of[src] if part_of is not None and len(part_of) else np.zeros(len(f), np.int64)
        extra = raw.extra_triangles
        if extra is not None and len(extra):
            f = np.concatenate([f.reshape(-1, 3), extra])
            part_ids = np.concatenate([part_ids, np.zeros(len(extra), np.int64)])
            polygons += len(extra)
    f = np.asarray(f, np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise FormatError(f"{p}: no faces were found (a point cloud, or faces in an unsupported element?)")
    if f.min() < 0 or f.max() >= len(v):
        raise FormatError(f"{p}: face indices out of range [0, {len(v) - 1}]")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise FormatError(f"{p}: {int(bad.sum())} vertices are NaN or infinite (first: {int(np.flatnonzero(bad)[0])})")
    # Drop part names that ended up with no triangles, keeping ids dense.
    # (Asking for the counts keeps np.unique from importing numpy.ma, 20 ms of start-up.)
    used = np.unique(part_ids, return_counts=True)[0]
    remap = np.full(max(len(names), int(part_ids.max()) + 1 if len(part_ids) else 1), -1, np.int64)
    remap[used] = np.arange(len(used))
    part_ids = remap[part_ids]
    names = [names[i] if i < len(names) else f"part{i}" for i in used]
    if s != 1.0:
        v = v * s
        notes.append(f"scaled by {s:g}")
    return Mesh(np.ascontiguousarray(v), np.ascontiguousarray(f), p, fmt, s,
                part_ids.astype(np.int32), _unique_names(names), int(polygons), tuple(notes), raw.unit)


def bounds(path) -> tuple[np.ndarray, np.ndarray]:
    """World bounds ``(lo, hi)`` of a mesh file's vertices, as :func:`load_mesh` reads it.

    What ``distmap batch`` divides by a resolution and plans splits with (the mesh
    converter's record names it).

    Raises
    ------
    FormatError
        If the file holds no vertices (and as :func:`load_mesh`).
    """
    v = np.asarray(load_mesh(path).vertices, float)
    v = v[np.isfinite(v).all(1)] if v.size else v
    if not len(v):
        raise FormatError(f"{path}: the mesh has no vertices")
    return v.min(0), v.max(0)
