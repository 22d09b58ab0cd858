"""CAD tessellation (:mod:`distmap.converters._cad_mesh`): watertight, outward, within
its stated deflection; welding, instances, orientation, the OCCT printers.
"""

from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("OCP")

from cad_parts import CAD, needs_data  # noqa: E402
from cad_parts import sphere  # noqa: E402, F401 (fixtures)
from distmap.converters import cad  # noqa: E402


# -- tessellation ---------------------------------------------------------------------
@pytest.mark.parametrize("deflection", [0.1, 0.02], ids=["coarse", "fine"])
def test_tessellation_is_watertight_outward_and_within_its_stated_deflection(sphere, deflection):
    mesh = cad.tessellate(sphere, deflection=deflection)
    v, t = mesh.vertices, mesh.triangles
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # closed, manifold: the weld worked, poles included
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert 0.97 * 4 / 3 * np.pi * 125 < volume < 4 / 3 * np.pi * 125  # inscribed, outward
    probe = np.concatenate([(a + b + c) / 3, (a + b) / 2, (b + c) / 2, (c + a) / 2])
    deviation = np.abs(np.linalg.norm(probe, axis=1) - 5.0).max()
    assert deviation <= mesh.achieved_deflection * (1 + 1e-9)
    assert mesh.achieved_deflection <= 2.0 * deflection  # the re-mesh threshold
    assert mesh.curvature == pytest.approx(0.4)


@needs_data
def test_weld_is_topological_for_faces_with_locations():
    m = cad.read_cad(CAD / "occt_Motor-c.brep")
    mesh = cad.tessellate(cad.CadModel(m.source, m.format, m.unit, None, m.bodies[:3]), deflection=0.5)
    for b in range(3):
        t = mesh.triangles[mesh.body_ids == b]
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all()


@needs_data
@pytest.mark.parametrize("name", ["occt_Motor-c.brep", "occt_shell1_open.brep"])
def test_bulk_triangulation_read_is_node_by_node_bit_for_bit(name):
    """The BinTools stream gives OCP's own nodes, triangles and UV nodes, also for a triangulation listed twice."""
    from OCP.BRep import BRep_Tool
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm

    m = cad.read_cad(CAD / name)
    tris = []
    with cm._meshed_bodies(list(m.bodies), 0.5, 0.5) as shapes:
        for meshed in shapes:
            for face in cm.indexed(meshed, cm._FACE):
                tri = BRep_Tool.Triangulation_s(face, TopLoc_Location())
                if tri is not None:
                    tris.append(tri)
    tris = tris + tris[:3]  # the first three again: written once, read back for each
    got = cm._bulk_triangulations(tris)
    assert got is not None and len(got) == len(tris) > 50
    for tri, (v, t, uv) in zip(tris, got):
        n = tri.NbNodes()
        np.testing.assert_array_equal(v, [tri.Node(i).Coord() for i in range(1, n + 1)])
        np.testing.assert_array_equal(t, [tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)])
        assert (uv is None) == (not tri.HasUVNodes())
        if uv is not None:
            np.testing.assert_array_equal(uv, [tri.UVNode(i).Coord() for i in range(1, n + 1)])


def test_quiet_nests_and_restores_the_printers_once():
    from OCP.Message import Message

    from distmap.converters._cad_occt import quiet

    messenger = Message.DefaultMessenger_s()
    before = messenger.Printers().Length()
    assert before >= 1
    with quiet():
        assert messenger.Printers().Length() == 0
        with quiet():
            assert messenger.Printers().Length() == 0
        assert messenger.Printers().Length() == 0  # the inner block does not restore them early
        with pytest.raises(ValueError):
            with quiet():
                raise ValueError
        assert messenger.Printers().Length() == 0
    assert messenger.Printers().Length() == before
    with pytest.raises(ValueError):
        with quiet():
            raise ValueError
    assert messenger.Printers().Length() == before


def test_quiet_blocks_of_two_threads_overlap_and_restore_the_printers_once():
    """A opens, B opens, A closes (B still inside: still quiet), B closes: restored."""
    import threading

    from OCP.Message import Message

    from distmap.converters._cad_occt import quiet

    messenger = Message.DefaultMessenger_s()
    before = messenger.Printers().Length()
    a_in, b_in, a_out, b_go = (threading.Event() for _ in range(4))
    seen = {}

    def a():
        with quiet():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def b():
        a_in.wait(5)
        with quiet():
            b_in.set()
            a_out.wait(5)
            seen["after_a"] = messenger.Printers().Length()
            b_go.wait(5)

    threads = [threading.Thread(target=a), threading.Thread(target=b)]
    for th in threads:
        th.start()
    a_out.wait(5)
    b_go.set()
    for th in threads:
        th.join(5)
    assert seen["after_a"] == 0
    assert messenger.Printers().Length() == before
    with quiet():
        assert messenger.Printers().Length() == 0
    assert messenger.Printers().Length() == before


@pytest.mark.parametrize("n, edges", [(1, 0), (50, 30), (2000, 1500), (400, 2000)], ids=["one", "sparse", "weld", "dense"])
def test_weld_components_match_scipy_connected_components(n, edges):
    """Lowest member and component of every node, as scipy's labelling orders them (increasing lowest member)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from distmap.converters._cad_mesh import _weld_components

    rng = np.random.default_rng(n + edges)
    a, b = rng.integers(0, n, edges), rng.integers(0, n, edges)
    # Long chains as well, the worst case for label propagation.
    chain = rng.permutation(n)
    a, b = np.concatenate([a, chain[:-1][: n // 3]]), np.concatenate([b, chain[1:][: n // 3]])
    _, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    first = np.full(label.max() + 1, n)
    np.minimum.at(first, label, np.arange(n))
    got_first, got_label = _weld_components(n, a, b)
    np.testing.assert_array_equal(got_first, first)
    np.testing.assert_array_equal(got_label, label)


def _signed_volume(v, t):
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def test_instances_of_one_part_are_meshed_once_and_placed():
    """A rigidly placed instance is its part's mesh moved; reversed ones face inward; a mirror is its own part."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm
    from distmap.converters._cad_topology import BodyKind, CadBody

    r, height = 3.0, 8.0
    part = BRepPrimAPI_MakeCylinder(r, height).Shape()
    rot = gp_Trsf()
    rot.SetRotation(gp_Ax1(gp_Pnt(1.0, 2.0, 3.0), gp_Dir(1.0, 1.0, 0.5)), 0.7)
    move = gp_Trsf()
    move.SetTranslation(gp_Vec(20.0, -5.0, 2.0))
    rigid = move.Multiplied(rot)
    mirror = gp_Trsf()
    mirror.SetMirror(gp_Ax2(gp_Pnt(-10.0, 0.0, 0.0), gp_Dir(1.0, 0.0, 0.0)))
    shapes = [part, part.Moved(TopLoc_Location(rigid)), part.Reversed(), part.Moved(TopLoc_Location(mirror))]
    bodies = [CadBody(name=f"b{i}", path=f"b{i}", raw_shape=s, kind=BodyKind.SOLID) for i, s in enumerate(shapes)]
    bases, placed = cm._instances(bodies)
    assert len(bases) == 2 and [p[0] for p in placed] == [0, 0, 0, 1] and [p[2] for p in placed] == [0, 0, 1, 0]

    mesh = cm.tessellate_bodies(bodies, deflection=0.02)
    per = []
    for b in range(4):
        t = mesh.triangles[mesh.body_ids == b]
        used = np.unique(t)
        per.append((mesh.vertices[used], np.searchsorted(used, t)))
    # The moved instance: the part's nodes under the placement, the same triangles.
    m = np.array([[rigid.Value(i, j) for j in range(1, 5)] for i in range(1, 4)])
    np.testing.assert_allclose(per[1][0], per[0][0] @ m[:, :3].T + m[:, 3], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(per[1][1], per[0][1])
    # Ground truth: the nodes of the moved instance lie on the moved cylinder.
    axis_o, axis_d = np.array(rigid.TranslationPart().Coord()), m[:, :3] @ [0.0, 0.0, 1.0]
    rel = per[1][0] - axis_o
    z = rel @ axis_d
    rho = np.linalg.norm(rel - z[:, None] * axis_d, axis=1)
    on_side = np.abs(rho - r) < 1e-9
    on_caps = (np.abs(z) < 1e-9) | (np.abs(z - height) < 1e-9)
    assert (on_side | (on_caps & (rho <= r + 1e-9))).all()
    full = np.pi * r * r * height
    vols = [_signed_volume(v, t) for v, t in per]
    assert 0.99 * full < vols[0] < full and vols[1] == pytest.approx(vols[0], rel=1e-12)
    assert vols[2] == pytest.approx(-vols[0], rel=1e-12)  # reversed: the same surface facing inward
    assert 0.99 * full < abs(vols[3]) < full  # the mirror image, meshed on its own


def _counting_classifier(monkeypatch):
    from distmap.converters import _cad_topology as ct

    calls = []
    real = ct._inside_out

    def counted(shape):
        calls.append(1)
        return real(shape)

    monkeypatch.setattr(ct, "_inside_out", counted)
    return calls


def test_an_inside_out_solid_is_turned_by_its_mesh_volume_without_the_classifier(monkeypatch):
    """A reversed box converts to the box's own grid; the tessellation's signed volume says which way it faces."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    from distmap.converters._cad_topology import _inside_out

    box = BRepPrimAPI_MakeBox(gp_Pnt(-1, -1.5, -2), 2.0, 3.0, 4.0).Solid()
    calls = _counting_classifier(monkeypatch)
    models = [cad.as_cad_model(s) for s in (box, box.Reversed())]
    assert calls == [] and not any(m.bodies[0].orientation_known for m in models)
    for m in models:  # a box does not depend on which way the faces point
        np.testing.assert_array_equal(np.round(m.bounds(), 6), [[-1.0, -1.5, -2.0], [1.0, 1.5, 2.0]])
    assert calls == []
    grids = [cad.cad_to_sdf(m, voxel_size=0.25).grids.surface for m in models]
    assert calls == []  # settled by the meshes' volumes
    assert grids[1].equals(grids[0])
    assert grids[0].sample_trilinear([[0.8, 0.0, 0.0], [1.3, 0.0, 0.0]]) == pytest.approx([-0.2, 0.3], abs=1e-6)
    flipped = models[1].bodies[0]
    assert flipped.shape is not flipped.raw_shape and not _inside_out(flipped.shape) and _inside_out(flipped.raw_shape)
    assert models[0].bodies[0].shape is models[0].bodies[0].raw_shape


def test_orientation_unknown_to_the_mesh_is_asked_of_the_classifier(monkeypatch):
    """Exact queries before any tessellation, and a mesh that is not closed, fall back to the classifier."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    from distmap.converters import _cad_mesh as cm

    box = BRepPrimAPI_MakeBox(gp_Pnt(0, 0, 0), 2.0, 2.0, 2.0).Solid().Reversed()
    calls = _counting_classifier(monkeypatch)
    model = cad.as_cad_model(box)
    assert cad.cad_distance(model, [[1.0, 1.0, 0.5], [1.0, 1.0, -0.5]], workers=1) == pytest.approx([-0.5, 0.5])
    assert calls == [1]
    body = cad.as_cad_model(box).bodies[0]
    with cm._meshed([body.raw_shape], 0.01, 0.5) as meshed:
        v, t, f, reached, kappa = cm._extract_all(meshed, 0.01)[0]
    assert _signed_volume(v, t) == pytest.approx(-8.0)
    open_t = np.ascontiguousarray(t[1:], dtype=np.int32)  # one triangle short: the volume is not trusted
    out = cm._outward([body], v, open_t, np.zeros(len(open_t), np.int32), [reached])
    assert calls == [1, 1] and body.orientation_known
    assert _signed_volume(v, out) > 0


@needs_data
def test_assembly_instances_share_checks_and_meshes(monkeypatch):
    """as1 places 5 parts 18 times: BRepCheck runs once per part, the tessellation orients every body, meshes stay per body."""
    from distmap.converters import _cad_topology as ct

    calls = {"check": 0, "inside_out": 0}
    check, inside_out = ct.check_shape, ct._inside_out

    def counted(name, f):
        def g(*a, **k):
            calls[name] += 1
            return f(*a, **k)
        return g

    monkeypatch.setattr(ct, "check_shape", counted("check", check))
    monkeypatch.setattr(ct, "_inside_out", counted("inside_out", inside_out))
    m = cad.read_cad(CAD / "pythonocc_as1-oc-214.stp")
    assert len(m.bodies) == 18 and all(b.valid for b in m.bodies)
    assert calls == {"check": 5, "inside_out": 0}
    assert not any(b.orientation_known for b in m.bodies)
    mesh = cad.tessellate(m, deflection=0.2)
    assert calls == {"check": 5, "inside_out": 0} and all(b.orientation_known for b in m.bodies)
    vols = {}
    for b, body in enumerate(m.bodies):
        t = mesh.triangles[mesh.body_ids == b]
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all()  # each instance closed
        vols.setdefault(body.name.rstrip("_0123456789"), []).append(_signed_volume(mesh.vertices, t))
    for name, v in vols.items():
        assert min(v) > 0 and max(v) == pytest.approx(min(v), rel=1e-9), name  # outward; instances alike


@needs_data


def test_location_matrices_are_cached_per_equal_location():
    from OCP.gp import gp_Ax1, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
    from OCP.TopLoc import TopLoc_Location

    from distmap.converters import _cad_mesh as cm

    move, turn = gp_Trsf(), gp_Trsf()
    move.SetTranslation(gp_Vec(1.0, -2.0, 3.0))
    turn.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1)), 0.5)
    a, b = TopLoc_Location(move), TopLoc_Location(turn)
    cache: dict = {}
    ma, mb = cm._location_matrix(a, cache), cm._location_matrix(b, cache)
    assert cm._location_matrix(TopLoc_Location(a), cache) is ma  # an equal location: the cached matrix
    np.testing.assert_array_equal(ma, [[1, 0, 0, 1], [0, 1, 0, -2], [0, 0, 1, 3]])
    c, s_ = np.cos(0.5), np.sin(0.5)
    np.testing.assert_allclose(mb, [[c, -s_, 0, 0], [s_, c, 0, 0], [0, 0, 1, 0]], atol=1e-15)
    assert sum(len(v) for v in cache.values()) == 2
