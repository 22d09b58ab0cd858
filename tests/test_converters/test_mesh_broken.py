"""Every mesh in shared/data/meshes/broken converts or fails clearly; behaviour pinned per file.

Truth is the exact generalized winding number (inside where |w| > 1/2). For broken
meshes the winding sign is the reference the issue asks for; where it is near 1/2 the
converter must say so (the voxel is flagged uncertain), never silently guess.
"""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters._kernels import winding as kw
from distmap.converters._repair import repair_mesh
from distmap.converters.mesh import convert_file, load_mesh, mesh_to_sdf
from distmap.errors import InvalidInputError

RESOLUTION = 24

#: file -> expected auto method and welded defect counts, or the error it must raise.
EXPECT = {
    "beetle_sutherland.obj": dict(auto="winding", boundary_edges=296, nonmanifold_edges=47),
    "cgal_all_degen.off": "all 7 faces have zero area",
    "cgal_overlapping_triangles.off": dict(auto="winding", boundary_edges=4),
    "cube_40k_grid_internal_faces.obj": dict(auto="winding", duplicate_faces=8000, nonmanifold_edges=55580),
    "face_open_scan.obj": dict(auto="winding", boundary_edges=96),
    "hourglass_ico.obj": dict(auto="pseudonormal", boundary_edges=0),  # the shared vertex is not an edge defect
    "joined_tetrahedra.obj": dict(auto="winding", duplicate_faces=1, nonmanifold_edges=3),
    "moebius.obj": dict(auto="winding", boundary_edges=112),
    "multibody_bad_winding.stl": dict(auto="winding", boundary_edges=0, inconsistent_edges=12),
    "planexy.off": dict(auto="winding", boundary_edges=16),
    "soup.stl": dict(auto="winding", boundary_edges=300),
    "suzanne.obj": dict(auto="winding", boundary_edges=42, nonmanifold_edges=1, duplicate_faces=1),
    "teapot_trimesh.stl": dict(auto="winding", boundary_edges=64),
    "triple_vierbein.obj": dict(auto="winding", boundary_edges=60, nonmanifold_edges=20),
    "truck_shrec.obj": dict(auto="winding", boundary_edges=1388, nonmanifold_edges=54),
    "two_cubes_shared_edge.stl": dict(auto="winding", nonmanifold_edges=1),
    "wallhole.obj": dict(auto="winding", boundary_edges=15, degenerate_faces=5),
}


def test_every_broken_file_is_pinned(data_dir):
    assert sorted(p.name for p in (data_dir / "meshes/broken").iterdir()) == sorted(EXPECT)


SLOW = {"cube_40k_grid_internal_faces.obj"}  # 96,000 triangles, nearly all of them near every voxel


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in sorted(EXPECT)],
                         ids=str)
def test_broken_mesh_converts_or_fails_clearly(data_dir, name):
    path = data_dir / "meshes/broken" / name
    want = EXPECT[name]
    if isinstance(want, str):
        with pytest.raises(InvalidInputError, match=f"{name}: {want}"):
            convert_file(path, resolution=RESOLUTION)
        return
    gs = convert_file(path, resolution=RESOLUTION, confidence_mask=True)
    g, mask = gs["surface"], gs["sign_uncertain"]
    meta = g.metadata
    assert meta["sign_method"] == want["auto"] and meta["sign_requested"] == "auto"
    for key, value in want.items():
        if key != "auto":
            assert meta[f"mesh_{key}"] == value, key
    assert g.active_voxels > 0 and meta["sign_uncertain_voxels"] == mask.active_voxels
    # Signs: against exact winding truth on a sample, wrong only where flagged uncertain.
    mesh = load_mesh(path)
    ijk, val = g.active_ijk()
    sel = np.random.default_rng(0).choice(len(ijk), min(600, len(ijk)), replace=False)
    ijk, val = ijk[sel], val[sel]
    w = kw.exact_winding_numbers(g.transform.index_to_world(ijk),
                                 np.ascontiguousarray(mesh.vertices[mesh.faces].reshape(-1, 9)))
    wrong = ((np.abs(w) > 0.5) != (val < 0)) & (val != 0)
    unflagged = wrong & ~mask.is_active_ijk(ijk)
    limit = 0.005 if name.startswith("cube_40k") else 0.0  # duplicated walls: |w| jumps by 1
    assert unflagged.mean() <= limit, (wrong.sum(), unflagged.sum())


def test_flood_fill_leaks_through_holes_where_winding_does_not(data_dir):
    mesh = load_mesh(data_dir / "meshes/broken/face_open_scan.obj")
    h = float(np.max(np.ptp(mesh.vertices, axis=0))) / RESOLUTION
    t9 = np.ascontiguousarray(mesh.vertices[mesh.faces].reshape(-1, 9))
    frac = {}
    for method in ("flood", "winding"):
        g = mesh_to_sdf(mesh.vertices, mesh.faces, voxel_size=h, sign=method).grid
        ijk, val = g.active_ijk()
        sel = np.random.default_rng(1).choice(len(ijk), 600, replace=False)
        w = kw.exact_winding_numbers(g.transform.index_to_world(ijk[sel]), t9)
        frac[method] = float(np.mean((np.abs(w) > 0.5) != (val[sel] < 0)))
    assert frac["flood"] > 0.1 and frac["winding"] < 0.01, frac


def test_inside_out_body_needs_winding_not_pseudonormal(data_dir):
    mesh = load_mesh(data_dir / "meshes/broken/multibody_bad_winding.stl")
    h = float(np.max(np.ptp(mesh.vertices, axis=0))) / RESOLUTION
    t9 = np.ascontiguousarray(mesh.vertices[mesh.faces].reshape(-1, 9))
    res = {}
    for method in ("pseudonormal", "winding"):
        r = mesh_to_sdf(mesh.vertices, mesh.faces, voxel_size=h, sign=method)
        ijk, val = r.grid.active_ijk()
        w = kw.exact_winding_numbers(r.grid.transform.index_to_world(ijk), t9)
        res[method] = float(np.mean((np.abs(w) > 0.5) != (val < 0)))
    assert res["pseudonormal"] > 0.5 and res["winding"] == 0.0, res
    # Repair makes the bodies consistent and outward, after which the pseudonormal is right.
    # Truth is now the repaired mesh's: the original's winding is near 1/2 where its faces disagree.
    r = mesh_to_sdf(mesh.vertices, mesh.faces, voxel_size=h, sign="pseudonormal", repair=True)
    assert r.repair.flipped_faces > 0 and r.repair.inside_out_pieces == 2
    assert "flipped" in r.grid.metadata["repair"] and r.diagnostics.oriented
    v2, f2, _ = repair_mesh(mesh.vertices, mesh.faces)
    ijk, val = r.grid.active_ijk()
    w = kw.exact_winding_numbers(r.grid.transform.index_to_world(ijk), np.ascontiguousarray(v2[f2].reshape(-1, 9)))
    assert np.array_equal(w > 0.5, val < 0)
