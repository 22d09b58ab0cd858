"""Mesh extraction (adaptive dual contouring): topology, accuracy against analytic shapes
and brute-force counts, the distance reports, the CLI, and OpenVDB's ``vdb_tool -ls2mesh``
on the same grids (the acceptance of issue 19, point 6)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from distmap.cli import main
from distmap.converters.implicit import Box, Sphere, implicit_to_sdf
from distmap.errors import InvalidInputError
from distmap.formats import vdb
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import Transform
from distmap.levelset.mesh import extract_mesh, hausdorff, surface_samples, zero_set_distance

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "meshes" / "classic"
HAVE_VDB_TOOL = shutil.which("vdb_tool") is not None

H = 0.05  # voxel size of the analytic cases
SPHERE = Sphere(radius=1.0)
BOX = Box(size=(1.4, 1.0, 0.8))  # centred at the origin: half-extents 0.7, 0.5, 0.4
BOX_HALF = np.array([0.7, 0.5, 0.4])


def box_sdf(p):
    q = np.abs(p) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def sphere_sdf(p):
    return np.linalg.norm(p, axis=1) - 1.0


def sphere_points(n=200_000):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def box_points(step=H / 4):
    pts = []
    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        gu = np.arange(-BOX_HALF[u], BOX_HALF[u] + step / 2, step)
        gw = np.arange(-BOX_HALF[w], BOX_HALF[w] + step / 2, step)
        U, W = np.meshgrid(gu, gw, indexing="ij")
        for side in (-1, 1):
            p = np.zeros((U.size, 3))
            p[:, u], p[:, w], p[:, axis] = U.ravel(), W.ravel(), side * BOX_HALF[axis]
            pts.append(p)
    return np.concatenate(pts)


ANALYTIC = {"sphere": (SPHERE, sphere_sdf, sphere_points), "box": (BOX, box_sdf, box_points)}


def analytic_hausdorff(v, f, sdf, surface):
    """Symmetric Hausdorff distance of a mesh to an analytic surface: mesh samples by the
    exact SDF, dense surface samples by exact point-triangle distance to the mesh."""
    from distmap.levelset.mesh import _distance_to

    s = surface_samples(v, f, spacing=H / 4)
    return max(float(np.abs(sdf(s)).max()), float(_distance_to(surface(), v, f).max()))


@pytest.fixture(scope="module")
def grids():
    return {name: implicit_to_sdf(shape, voxel_size=H) for name, (shape, _, _) in ANALYTIC.items()}


def edge_use(faces):
    """Directed-edge counts: a closed, consistently oriented 2-manifold uses every
    undirected edge exactly twice, once in each direction."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    und, count = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    directed = np.unique(e, axis=0)
    return count, len(directed) == len(e)


def signed_volume(v, f):
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def vertex_manifold(faces, nv):
    """Every vertex's faces form one fan (a single cycle of its link)."""
    import collections

    links = collections.defaultdict(list)
    for a, b, c in faces:
        links[a].append((b, c))
        links[b].append((c, a))
        links[c].append((a, b))
    for edges in links.values():
        nxt = dict(edges)
        if len(nxt) != len(edges):
            return False
        start = edges[0][0]
        x, steps = nxt[start], 1
        while x != start and steps <= len(edges):
            x, steps = nxt.get(x), steps + 1
            if x is None:
                return False
        if steps != len(edges):
            return False
    return True


# -- topology and accuracy -----------------------------------------------------------------


@pytest.mark.parametrize("adaptivity", [0.0, 0.2, 0.5, 1.0], ids=lambda a: f"a{a}")
@pytest.mark.parametrize("name", list(ANALYTIC), ids=str)
def test_closed_oriented_manifold(grids, name, adaptivity):
    v, f = extract_mesh(grids[name], adaptivity=adaptivity)
    count, oriented = edge_use(f)
    assert np.all(count == 2), "every edge shared by exactly two triangles (watertight, manifold)"
    assert oriented, "no directed edge twice: the winding is consistent"
    assert vertex_manifold(f, len(v))
    exact = 4 / 3 * np.pi if name == "sphere" else float(np.prod(2 * BOX_HALF))
    # > 0: normals point out; merged nodes cut chords across the curved sphere
    assert signed_volume(v, f) == pytest.approx(exact, rel=0.01 if adaptivity == 0 or name == "box" else 0.04)


def test_counts_match_a_brute_force_count_of_crossed_edges():
    """At adaptivity 0 each sign-changing voxel edge gives one quad (two triangles) and
    each crossed cell one vertex (a sphere crosses no cell twice): counted densely."""
    from conftest import dense_sphere_grid

    g = dense_sphere_grid(radius=0.73, voxel_size=0.1, half_width=3.0)
    v, f = extract_mesh(g)
    lo, hi = g.bbox_index
    lo, hi = lo - 2, hi + 2
    d = g.to_dense(lo, hi - lo + 1).astype(np.float64) < 0
    edges = sum(int(np.count_nonzero(np.diff(d, axis=a))) for a in range(3))
    corners = [d[i:d.shape[0] - 1 + i, j:d.shape[1] - 1 + j, k:d.shape[2] - 1 + k]
               for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    stack = np.stack(corners)
    cells = int(np.count_nonzero(stack.any(0) & ~stack.all(0)))
    assert len(f) == 2 * edges
    assert len(v) == cells


def test_sphere_vertices_on_the_surface(grids):
    v, f = extract_mesh(grids["sphere"])
    assert np.abs(sphere_sdf(v)).max() < 0.03 * H
    z = zero_set_distance(grids["sphere"], v, f)
    assert z.max_voxels < 0.05 and z.rms_voxels < 0.02
    assert z.samples == len(v) + 4 * len(f)


def test_box_keeps_its_sharp_corners_and_edges(grids):
    """Dual contouring puts a vertex on every corner of the box (the QEF of three face
    planes), and with adaptivity each face collapses to a few large triangles."""
    g = grids["box"]
    v, f = extract_mesh(g)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * BOX_HALF
    nearest = np.min(np.linalg.norm(v[None] - corners[:, None], axis=2), axis=1)
    assert nearest.max() < 1e-3 * H
    assert np.abs(box_sdf(v)).max() < 1e-3 * H
    va, fa = extract_mesh(g, adaptivity=0.5)
    assert len(fa) < len(f) / 20
    assert analytic_hausdorff(va, fa, box_sdf, box_points) < 0.01 * H


def test_adaptivity_lowers_the_count_and_bounds_the_error(grids):
    g = grids["sphere"]
    counts, errors = [], []
    for a in (0.0, 0.2, 0.5, 1.0):
        v, f = extract_mesh(g, adaptivity=a)
        counts.append(len(f))
        errors.append(analytic_hausdorff(v, f, sphere_sdf, sphere_points) / H)
    assert counts == sorted(counts, reverse=True) and counts[-1] < counts[0] / 4
    assert errors[0] < 0.05 and max(errors) < 1.0


def test_level_and_float64_and_mirrored_transform():
    g = implicit_to_sdf(SPHERE, voxel_size=0.1)
    v, f = extract_mesh(g, level=0.1)
    assert np.abs(np.linalg.norm(v, axis=1) - 1.1).max() < 0.01
    g64 = g.replace(leaf_values=g.leaf_values.astype(np.float64))
    v64, f64 = extract_mesh(g64)
    v32, f32 = extract_mesh(g)
    assert np.array_equal(f64, f32) and np.allclose(v64, v32, atol=1e-6)
    mirror = Transform.from_affine(np.diag([-0.1, 0.1, 0.1, 1.0]))
    gm = g.replace(transform=mirror)
    vm, fm = extract_mesh(gm)
    assert signed_volume(vm, fm) == pytest.approx(signed_volume(v32, f32), rel=1e-9)


def test_refuses_fog_and_empty_grids(grids):
    fog = grids["sphere"].replace(grid_class=GridClass.FOG_VOLUME, background=0.0)
    with pytest.raises(InvalidInputError, match="not a level set"):
        extract_mesh(fog)
    empty = Grid(np.zeros((0, 3)), np.zeros((0, 8, 8, 8), np.float32), transform=Transform.uniform(0.1),
                 background=0.3)
    with pytest.raises(InvalidInputError, match="no leaves"):
        extract_mesh(empty)
    with pytest.raises(InvalidInputError, match="adaptivity"):
        extract_mesh(grids["sphere"], adaptivity=1.5)


# -- the distance reports ----------------------------------------------------------------------


def test_zero_set_distance_sees_a_displaced_mesh(grids):
    g = grids["sphere"]
    v, f = extract_mesh(g)
    moved = v * (1.0 + 0.3 * H)  # 0.3 voxel outward
    z = zero_set_distance(g, moved, f)
    assert z.max_voxels == pytest.approx(0.3, abs=0.04)
    assert z.rms_voxels == pytest.approx(0.3, abs=0.03)


def test_hausdorff_of_parallel_squares():
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    hd = hausdorff(sq, f, sq + [0, 0, 0.3], f, spacing=0.05)
    assert hd.hausdorff == pytest.approx(0.3, abs=1e-12)
    shifted = hausdorff(sq, f, sq + [0.5, 0, 0], f, spacing=0.01)
    assert shifted.hausdorff == pytest.approx(0.5, abs=1e-12)  # the far strip lies 0.5 away
    assert shifted.a_to_b_rms < shifted.hausdorff


# -- the CLI -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_vdb(tmp_path_factory, grids):
    p = tmp_path_factory.mktemp("mesh") / "sphere.vdb"
    vdb.write(p, GridSet([grids["sphere"]]))
    return p


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"], ids=lambda s: s[1:])
def test_cli_writes_the_mesh(tmp_path, sphere_vdb, suffix, capsys):
    from distmap.converters._mesh_io import load_mesh

    out = tmp_path / f"s{suffix}"
    assert main(["mesh", str(sphere_vdb), "-o", str(out), "--adaptivity", "0.2", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    m = load_mesh(out)
    assert rep["triangles"] == len(m.faces)
    assert rep["zero_set_distance"]["max_voxels"] < 1.0  # adaptivity 0.2 bounds planes by 0.9 voxel
    assert "source_distance" not in rep  # an analytic grid names no source mesh
    assert signed_volume(m.vertices, m.faces) == pytest.approx(4 / 3 * np.pi, rel=0.04)


def test_cli_reports_the_distance_to_the_source_mesh(tmp_path, capsys):
    src = ROOT / "samples" / "bob_small.ply"
    grid = tmp_path / "bob.vdb"
    assert main(["convert", str(src), "-o", str(grid), "--resolution", "64", "-q"]) == 0
    capsys.readouterr()
    # the path the grid records is reported, not opened (a grid's metadata is no user's word)
    assert main(["mesh", str(grid), "-o", str(tmp_path / "bob0.obj"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert Path(rep["source_recorded"]).name == "bob_small.ply" and "source_distance" not in rep
    assert main(["mesh", str(grid), "-o", str(tmp_path / "bob.obj"), "--json", "--source", rep["source_recorded"]]) == 0
    rep = json.loads(capsys.readouterr().out)
    sd = rep["source_distance"]
    assert Path(sd["source"]).name == "bob_small.ply"
    assert 0 < sd["hausdorff_voxels"] < 1.5
    assert sd["hausdorff"] == pytest.approx(max(sd["mesh_to_source_max"], sd["source_to_mesh_max"]))
    # --source names the file explicitly (here a copy, as if the original had moved)
    moved = tmp_path / "moved.ply"
    moved.write_bytes(src.read_bytes())
    assert main(["mesh", str(grid), "-o", str(tmp_path / "bob2.obj"), "--json", "--source", str(moved)]) == 0
    rep2 = json.loads(capsys.readouterr().out)
    assert rep2["source_distance"]["source"] == str(moved)
    assert rep2["source_distance"]["hausdorff"] == pytest.approx(sd["hausdorff"], rel=1e-9)


def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, grids, capsys):
    fog = tmp_path / "fog.vdb"
    vdb.write(fog, GridSet([grids["sphere"].replace(grid_class=GridClass.FOG_VOLUME, background=0.0,
                                                     name="density")]))
    good = tmp_path / "good.vdb"
    vdb.write(good, GridSet([grids["sphere"]]))
    far = Grid(np.array([[0, 0, 0]]), np.full((1, 8, 8, 8), 0.3, np.float32), transform=Transform.uniform(0.1),
               background=0.3)  # leaves but no zero crossing
    empty = tmp_path / "empty.vdb"
    vdb.write(empty, GridSet([far]))
    cases = [
        ([str(fog), "-o", str(tmp_path / "a.obj")], "not a level set|no level set"),
        ([str(empty), "-o", str(tmp_path / "b.obj")], "no zero crossing"),
        ([str(good), "-o", str(tmp_path / "c.off")], "suffix"),
        ([str(good), "-o", str(tmp_path / "d.obj"), "--adaptivity", "2"], "adaptivity"),
        ([str(good), "-o", str(tmp_path / "e.obj"), "--grid", "nope"], "no grid named"),
        ([str(good), "-o", str(tmp_path / "f.obj"), "--source", str(tmp_path / "missing.ply"), "--json"],
         "no such file"),
    ]
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv, msg in cases:
        assert main(["mesh", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert __import__("re").search(msg, err), (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# -- against OpenVDB -------------------------------------------------------------------------


def vdb_tool_mesh(grid_path: Path, adaptivity: float, out: Path):
    from distmap.converters._mesh_io import load_mesh

    subprocess.run(["vdb_tool", "-read", str(grid_path), "-ls2mesh", f"adapt={adaptivity}", "-write", str(out)],
                   check=True, capture_output=True, timeout=300)
    m = load_mesh(out)
    return m.vertices, m.faces


def _compare(tmp_path, grid: Grid, distance):
    """(ours, openvdb) as (triangles, Hausdorff in voxels) at adaptivity 0, 0.2 and 0.5."""
    p = tmp_path / "g.vdb"
    vdb.write(p, GridSet([grid]))
    h = grid.voxel_size
    rows = {}
    for a in (0.0, 0.2, 0.5):
        v, f = extract_mesh(grid, adaptivity=a)
        count, oriented = edge_use(f)
        assert np.all(count == 2) and oriented, f"adaptivity {a}: not a closed oriented manifold"
        ov, of = vdb_tool_mesh(p, a, tmp_path / f"o{a}.obj")
        rows[a] = ((len(f), distance(v, f) / h), (len(of), distance(ov, of) / h))
    return rows


def _check_acceptance(rows):
    (n0, e0), (m0, o0) = rows[0.0]
    assert e0 <= o0, f"adaptivity 0: Hausdorff {e0:.3f} voxels, OpenVDB's {o0:.3f}"
    for a in (0.2, 0.5):
        (n, e), (m, o) = rows[a]
        assert n <= m, f"adaptivity {a}: {n} triangles, OpenVDB's {m}"
        assert e <= 1.1 * o, f"adaptivity {a}: Hausdorff {e:.3f} voxels, OpenVDB's {o:.3f}"


@pytest.mark.openvdb
@pytest.mark.skipif(not HAVE_VDB_TOOL, reason="vdb_tool (libopenvdb-tools) not installed")
@pytest.mark.parametrize("name", list(ANALYTIC), ids=str)
def test_against_vdb_tool_on_analytic_shapes(tmp_path, grids, name):
    _, sdf, surface = ANALYTIC[name]
    rows = _compare(tmp_path, grids[name], lambda v, f: analytic_hausdorff(v, f, sdf, surface))
    _check_acceptance(rows)


@pytest.mark.openvdb
@pytest.mark.skipif(not HAVE_VDB_TOOL, reason="vdb_tool (libopenvdb-tools) not installed")
@pytest.mark.parametrize("path,resolution", [
    (ROOT / "samples" / "joint.obj", 96),
    # Bob's tuft ends in a spike one voxel thin, whose tip merged nodes used to cut back by
    # 2.5 voxels (1.12x OpenVDB's Hausdorff distance at adaptivity 0.2 and 0.5).
    (ROOT / "samples" / "bob_small.ply", 96),
    (DATA / "decimated_knight.off", 128),
    (DATA / "fandisk.off", 128),
], ids=lambda x: Path(x).stem if isinstance(x, Path) else str(x))
def test_against_vdb_tool_on_converted_meshes(tmp_path, path, resolution):
    if not path.is_file():
        pytest.skip(f"{path} not present")
    from distmap.converters.mesh import convert_file
    from distmap.levelset.mesh import source_mesh_of

    grid = convert_file(path, resolution=resolution).surface
    src = source_mesh_of(grid, path)
    h = grid.voxel_size
    rows = _compare(tmp_path, grid, lambda v, f: hausdorff(v, f, src.vertices, src.faces, spacing=h / 4).hausdorff)
    _check_acceptance(rows)


def test_output_does_not_depend_on_the_thread_count():
    """Triangles are joined in block order, not in the order threads finish."""
    from distmap._threads import get_num_threads, set_num_threads

    g = implicit_to_sdf(SPHERE, voxel_size=0.03)
    before = get_num_threads()
    try:
        set_num_threads(1)
        one = extract_mesh(g, adaptivity=0.3)
        set_num_threads(4)
        four = extract_mesh(g, adaptivity=0.3)
    finally:
        set_num_threads(before)
    assert np.array_equal(one.faces, four.faces) and np.array_equal(one.vertices, four.vertices)
