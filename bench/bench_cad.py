"""Benchmark: CAD to narrow-band SDF, distmap's route against the STL route, with errors.

For each part of ``../shared/data/cad`` at two or three voxel sizes (the largest
extent over ``--resolutions``):

* **distmap** (:func:`distmap.converters.cad.cad_to_sdf`): read (XCAF reader,
  units, sewing, BRepCheck), tessellate (absolute deflection 0.05 voxel requested;
  what BRepMesh reaches is measured and stated; see ``tessellate_bodies`` for the
  second, coarser pass of a body over 1.5x),
  distance and sign (the mesh converter; one stage, it does not time them apart),
  other (the rest of ``cad_to_sdf``'s wall time: budget, metadata, assembly),
  write (``.vdb``).
* **STL route**, what a user does without distmap: OCCT reads the file, BRepMesh
  meshes it at the same absolute deflection, ``StlAPI_Writer`` writes a binary
  STL, lagrange loads it and OpenVDB's ``meshToLevelSet`` (``lagrange.volume.Grid
  .from_mesh``, flood-fill sign, winding numbers for open parts) makes the level
  set, written with ``Grid.save``. Same voxel size (in millimetres, OCCT's default
  unit), same band (3 voxels each side).

Both routes run one after the other in this process, so they see the same load,
``--repeat`` times each (default 3), alternating; the fastest run of each is kept,
and the median over the repeats of each pair's own ratio is recorded beside it.
The machine is shared: wall seconds follow the neighbours' load, so CPU seconds
(``time.process_time``, all threads of the process; the least of the runs) are
recorded beside them, with the load average, and both ratios are printed.

Errors against the exact B-rep distance (:func:`distmap.converters.cad.cad_distance`):
at a sample of active voxel centres of distmap's grid (both routes' values
there), and at points near the surface (exact surface samples moved along the
normal by up to half a voxel: trilinear interpolation), split into points
farther than a voxel diagonal from a crease and the rest. The stated budget is
checked: ``centres`` at voxel centres; ``total`` at surface points whose cell's
8 corners all have their nearest point on the point's own face (the field is C2
there: no crease and no medial axis in the cell), tested at the coarsest
resolution. Elsewhere the error is reported, not bounded.

Normals (the sharp-edge study): at exact surface samples
(:func:`distmap.converters.cad.cad_truth`), the angle between the exact normal and

* ``cd2``: central differences of the trilinear field (``Grid.normal``, distmap),
* ``stl_cd2``: the same estimator on the STL route's grid,
* ``side_nearest``, ``side_blend``, ``side_plane``, ``side_cone25``: the exact
  normal channel (``cad_to_sdf(..., normals=True)``: the exact distance gradient
  at voxel centres): the nearest centre's gradient; the trilinear blend of the 8
  corners' gradients; the gradient of the corner whose tangent plane best
  explains the point (``argmin |d_i + g_i . (p - c_i)|``); and
  :func:`distmap.converters.cad.side_normals`, the blend of the corners within
  25 degrees of that corner's gradient,

binned by distance to the nearest crease in voxels.

A deflection sweep (sphere and featuretype) charts normal error and time against
the tessellation's deflection, the basis of the 0.05-voxel default.

Results: ``bench/results/cad.json`` and ``bench/results/cad.png``; ratios printed
(goal: distmap at most 1.5x the STL route's time at equal voxel size).

Run: ``.venv/bin/python bench/bench_cad.py [--resolutions 64 128] [--parts NAME ...] [--quick]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
DATA = Path(os.environ.get("DISTMAP_SHARED", REPO.parent / "shared")) / "data" / "cad"
BINS = (0.0, 0.5, 1.0, 2.0, 4.0, np.inf)


def _angle(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(1), -1.0, 1.0)))


def _stats(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return None
    return {"n": int(len(x)), "mean": float(x.mean()), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _binned(err, edge_vox):
    out = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        sel = (edge_vox >= lo) & (edge_vox < hi)
        out.append({"lo": lo, "hi": None if np.isinf(hi) else hi, **(_stats(err[sel]) or {"n": 0})})
    return out


# -- the STL route ---------------------------------------------------------------------
def stl_route(path: Path, h_mm: float, deflection_mm: float, open_part: bool, tmp: Path) -> tuple[dict, object]:
    import lagrange
    import lagrange.volume as lv
    from OCP.BRep import BRep_Builder
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.IGESControl import IGESControl_Reader
    from OCP.StlAPI import StlAPI_Writer
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopoDS import TopoDS_Shape

    from distmap.converters._cad_occt import quiet

    t = {}
    c0 = time.process_time()
    t0 = time.perf_counter()
    with quiet():
        suffix = path.suffix.lower()
        if suffix in (".step", ".stp"):
            r = STEPControl_Reader()
            r.ReadFile(str(path))
            r.TransferRoots()
            shape = r.OneShape()
        elif suffix in (".iges", ".igs"):
            r = IGESControl_Reader()
            r.ReadFile(str(path))
            r.TransferRoots()
            shape = r.OneShape()
        else:
            shape = TopoDS_Shape()
            BRepTools.Read_s(shape, str(path), BRep_Builder())
    t["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    BRepMesh_IncrementalMesh(shape, deflection_mm, False, 0.5, True)
    t["tessellate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    stl = tmp / "part.stl"
    w = StlAPI_Writer()
    w.ASCIIMode = False
    w.Write(shape, str(stl))
    t["write_stl"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh = lagrange.io.load_mesh(stl, quiet=True)
    t["load_stl"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sign = lv.Sign.WindingNumber if open_part else lv.Sign.FloodFill
    grid = lv.Grid.from_mesh(mesh, voxel_size=h_mm, signing_method=sign, exterior_bandwidth=3.0,
                             interior_bandwidth=3.0)
    t["distance_sign"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    grid.save(tmp / "stl_route.vdb")
    t["write"] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    t["cpu"] = time.process_time() - c0
    return t, grid


# -- distmap --------------------------------------------------------------------------
def distmap_route(path: Path, h: float, tmp: Path):
    from distmap.converters.cad import cad_to_sdf, read_cad
    from distmap.formats import vdb

    t = {}
    c0 = time.process_time()
    t0 = time.perf_counter()
    model = read_cad(path)
    t["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = cad_to_sdf(model, voxel_size=h)
    convert = time.perf_counter() - t0
    t["tessellate"] = res.seconds["tessellate"]
    t["distance_sign"] = res.seconds["distance"]
    # The conversion's own wall time counts, not only its two timed stages: the
    # rest (budget, metadata, grid assembly) was 1-12 ms a run at 64 voxels.
    t["other"] = convert - t["tessellate"] - t["distance_sign"]
    t0 = time.perf_counter()
    vdb.write(tmp / "distmap.vdb", res.grids)
    t["write"] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    t["cpu"] = time.process_time() - c0
    return t, model, res


def _side_channel(query, grid, points, exact_normals):
    """Normal errors of side-channel estimators built on exact distances and gradients at voxel centres.

    Also returns the face of each of the 8 corners' nearest points, (M, 8), -1 on edges.
    """
    tr = grid.transform
    uvw = tr.world_to_index(points)
    base = np.floor(uvw).astype(np.int64)
    frac = uvw - base
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    ijk = (base[:, None, :] + corners[None]).reshape(-1, 3)
    uniq, inv = np.unique(ijk, axis=0, return_inverse=True)
    xyz = tr.index_to_world(uniq.astype(float))
    grads = np.empty_like(xyz)
    dist = np.empty(len(xyz))
    face = np.empty(len(xyz), np.int64)
    for i, c in enumerate(xyz):
        dist[i], face[i], _, grads[i] = query.signed(c)
    grads = np.nan_to_num(grads, nan=0.0)
    f8 = face[inv.reshape(-1)].reshape(len(points), 8)
    g8 = grads[inv.reshape(-1)].reshape(len(points), 8, 3)
    c8 = xyz[inv.reshape(-1)].reshape(len(points), 8, 3)
    d8 = dist[inv.reshape(-1)].reshape(len(points), 8)
    w = np.ones((len(points), 8))
    for n, (i, j, k) in enumerate(corners):
        w[:, n] = (frac[:, 0] if i else 1 - frac[:, 0]) * (frac[:, 1] if j else 1 - frac[:, 1]) * (
            frac[:, 2] if k else 1 - frac[:, 2])
    from distmap.converters.cad import _blend_side_normals

    nearest = g8[np.arange(len(points)), np.argmax(w, axis=1)]
    blend = (w[:, :, None] * g8).sum(1)
    resid = np.abs(d8 + ((points[:, None, :] - c8) * g8).sum(-1))
    plane = g8[np.arange(len(points)), np.argmin(resid, axis=1)]
    act = np.ones(w.shape, bool)
    cone = _blend_side_normals(points, c8, d8, g8, w, act, 25.0)
    errors = {"side_nearest": _angle(nearest, exact_normals), "side_blend": _angle(blend, exact_normals),
              "side_plane": _angle(plane, exact_normals), "side_cone25": _angle(cone, exact_normals)}
    return errors, f8


def _lagrange_normals(grid, points_mm, h_mm):
    g = np.zeros_like(points_mm)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h_mm
        g[:, k] = (np.asarray(grid.sample_trilinear_world_space(points_mm + e))
                   - np.asarray(grid.sample_trilinear_world_space(points_mm - e)))
    return g


def bench_part(path: Path, resolution: int, samples: int, side: int, rng, tmp: Path, stl: bool,
               repeat: int = 3) -> dict:
    from OCP.TopAbs import TopAbs_ShapeEnum

    from distmap.converters._cad_exact import BrepQuery
    from distmap.converters._cad_occt import indexed
    from distmap.converters.cad import cad_distance, cad_truth, read_cad
    from distmap.units import UNIT_MM

    model0 = read_cad(path)
    lo, hi = model0.bounds()
    h = float(np.max(hi - lo)) / resolution
    # Each route ``repeat`` times, alternating, and the fastest run of each kept: at
    # 64 voxels a run takes 0.2-2 s, and one neighbour's burst on this shared
    # machine doubled single runs.
    ours_runs, stl_runs, lg = [], [], None
    for _ in range(repeat):
        ours_runs.append(distmap_route(path, h, tmp))
        if stl:
            stl_runs.append(stl_route(path, h * UNIT_MM[ours_runs[-1][1].unit], 0.05 * h * UNIT_MM[ours_runs[-1][1].unit],
                                      ours_runs[-1][1].open_bodies > 0, tmp))
    ours_t, model, res = min(ours_runs, key=lambda r: r[0]["total"])
    ours_t = {**ours_t, "cpu": min(r[0]["cpu"] for r in ours_runs), "totals": [r[0]["total"] for r in ours_runs]}
    g = res.grids.surface
    scale = UNIT_MM[model.unit]  # mm per model unit
    rec = {"part": path.name, "resolution": resolution, "voxel_size": h, "unit": model.unit,
           "faces": sum(len(indexed(b.shape, TopAbs_ShapeEnum.TopAbs_FACE)) for b in model.bodies),
           "bodies": len(model.bodies), "open_bodies": model.open_bodies, "active_voxels": g.active_voxels,
           "triangles": g.metadata["cad_triangles"], "sign_method": g.metadata["cad_sign_method"],
           "budget": {k: v for k, v in res.budget.items()}, "distmap_s": ours_t}
    if stl:
        stl_t, lg = min(stl_runs, key=lambda r: r[0]["total"])
        stl_t = {**stl_t, "cpu": min(r[0]["cpu"] for r in stl_runs), "totals": [r[0]["total"] for r in stl_runs]}
        rec["stl_s"] = stl_t
        rec["repeats"] = len(stl_runs)
        rec["ratio"] = ours_t["total"] / stl_t["total"]
        # Each repeat's own pair (run one after the other): this host's speed
        # drifts by up to 2x within minutes, which a ratio of two minima taken
        # at different moments does not cancel; the median pair does.
        rec["ratio_paired"] = float(np.median([a[0]["total"] / b[0]["total"] for a, b in zip(ours_runs, stl_runs)]))
        # CPU seconds of all threads: on a shared machine wall time follows the
        # neighbours' load; both routes mesh with two threads (BRepMesh), and
        # lagrange's meshToLevelSet uses TBB.
        rec["ratio_cpu"] = ours_t["cpu"] / stl_t["cpu"]
        rec["load_avg"] = list(os.getloadavg())

    # Distance errors at voxel centres.
    ijk, vals = g.active_ijk()
    pick = rng.choice(len(vals), size=min(samples, len(vals)), replace=False)
    xyz = g.transform.index_to_world(ijk[pick].astype(float))
    upper = np.abs(vals[pick]) + 2 * res.budget["centres"] + 1e-9 * h
    t0 = time.perf_counter()
    exact = cad_distance(model, xyz, upper=upper)
    rec["exact_query_ms"] = 1e3 * (time.perf_counter() - t0) / len(xyz)
    open_part = model.open_bodies > 0
    # Open surfaces have no exact inside: compare magnitudes (the sign is the winding number's).
    err = np.abs(np.abs(vals[pick]) - np.abs(exact)) if open_part else np.abs(vals[pick] - exact)
    rec["centres"] = {"distmap_vox": _stats(err / h), "bound_vox": res.budget["centres"] / h,
                      "verified": bool(err.max() <= res.budget["centres"] * (1 + 1e-6))}
    if lg is not None:
        lv = np.asarray(lg.sample_trilinear_world_space(np.ascontiguousarray(xyz * scale))) / scale
        inband = np.abs(lv) < 0.999 * 3 * h
        e_stl = np.abs(np.abs(lv) - np.abs(exact)) if open_part else np.abs(lv - exact)
        rec["centres"]["stl_vox"] = _stats(e_stl[inband] / h)
        if not open_part:  # an open surface has no exact inside to compare signs with
            rec["centres"]["stl_sign_errors"] = int(np.sum((np.sign(lv) != np.sign(exact)) & (np.abs(exact) > 0.1 * h)))
    if not open_part:
        rec["centres"]["distmap_sign_errors"] = int(np.sum((np.sign(vals[pick]) != np.sign(exact))
                                                           & (np.abs(exact) > 0.1 * h)))

    # Truth samples: interpolated distance errors and normals.
    truth = cad_truth(model, samples=samples, seed=int(rng.integers(2**31)))
    edge_vox = truth.edge_distance / h
    off = rng.uniform(-0.5, 0.5, len(truth)) * h
    p = truth.points + off[:, None] * truth.normals
    exact_p = cad_distance(model, p, upper=np.abs(off) + 1e-9 * h)
    smooth = edge_vox > np.sqrt(3.0)
    e_ours = np.abs(g.sample_trilinear(p) - exact_p)
    if open_part:
        e_ours = np.abs(np.abs(g.sample_trilinear(p)) - np.abs(exact_p))
    rec["interpolated"] = {
        "smooth_vox": _stats(e_ours[smooth] / h), "crease_vox": _stats(e_ours[~smooth] / h),
        "bound_vox": res.budget["total"] / h,
        "verified_smooth": bool(e_ours[smooth].max() <= res.budget["total"] * (1 + 1e-6)) if smooth.any() else None,
    }
    if lg is not None:
        lv = np.asarray(lg.sample_trilinear_world_space(np.ascontiguousarray(p * scale))) / scale
        e_stl = np.abs(np.abs(lv) - np.abs(exact_p)) if open_part else np.abs(lv - exact_p)
        rec["interpolated"]["stl_smooth_vox"] = _stats(e_stl[smooth] / h)
        rec["interpolated"]["stl_crease_vox"] = _stats(e_stl[~smooth] / h)
    normals = {"cd2": _angle(g.normal(truth.points), truth.normals)}
    if lg is not None:
        normals["stl_cd2"] = _angle(_lagrange_normals(lg, np.ascontiguousarray(truth.points * scale), h * scale),
                                    truth.normals)
    sel = slice(0, min(side, len(truth)))
    if side and model.open_bodies == 0:
        q = BrepQuery(list(model.bodies))
        t0 = time.perf_counter()
        extra, f8 = _side_channel(q, g, truth.points[sel], truth.normals[sel])
        rec["side_channel_s"] = time.perf_counter() - t0
        for k, v in extra.items():
            full = np.full(len(truth), np.nan)
            full[sel] = v
            normals[k] = full
        # Cells whose 8 corners all see the sample's own face: there the field is
        # smooth (no crease, no medial axis) and the voxel bound must hold. The
        # corners' values are the grid's, interpolated at the truth point itself.
        clean = (f8 == truth.face_ids[sel][:, None]).all(1)
        e_clean = np.abs(g.sample_trilinear(truth.points[sel][clean]))
        rec["interpolated"]["clean_cells"] = int(clean.sum())
        rec["interpolated"]["clean_vox"] = _stats(e_clean / h)
        rec["interpolated"]["verified_clean"] = bool(e_clean.max() <= res.budget["total"] * (1 + 1e-6)) \
            if clean.any() else None
    rec["normals_deg"] = {k: {"all": _stats(v), "by_edge_voxels": _binned(v, edge_vox)} for k, v in normals.items()}
    return rec


def deflection_sweep(path: Path, resolution: int, samples: int, rng) -> list[dict]:
    from distmap.converters.cad import cad_to_sdf, cad_truth, read_cad

    model = read_cad(path)
    lo, hi = model.bounds()
    h = float(np.max(hi - lo)) / resolution
    truth = cad_truth(model, samples=samples, seed=int(rng.integers(2**31)))
    smooth = truth.edge_distance / h > 2.0
    out = []
    for dv in (0.2, 0.05, 0.01):
        t0 = time.perf_counter()
        res = cad_to_sdf(model, voxel_size=h, deflection=dv * h)
        dt = time.perf_counter() - t0
        g = res.grids.surface
        err = _angle(g.normal(truth.points), truth.normals)
        out.append({"part": path.name, "deflection_vox": dv, "seconds": dt, "triangles": g.metadata["cad_triangles"],
                    "achieved_vox": g.metadata["cad_deflection_achieved"] / h,
                    "normal_deg_smooth": _stats(err[smooth]), "normal_deg_all": _stats(err)})
    return out


def _warm_up() -> None:
    """Load OCP, lagrange and the numba kernels' caches before anything is timed."""
    import lagrange
    import lagrange.volume as lv

    from distmap.converters.mesh import mesh_to_sdf

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    mesh_to_sdf(v, f, voxel_size=0.1)
    # Open parts take the winding-number path: its kernels too, or the first open
    # part pays numba's compilation whenever their cache is stale (occt_bearing.iges
    # at 64 voxels: 22.9 s instead of about 2 s).
    mesh_to_sdf(v, f[:3], voxel_size=0.1, sign="winding")
    m = lagrange.SurfaceMesh()
    m.add_vertices(v)
    m.add_triangles(f.astype(np.uint32))
    lv.Grid.from_mesh(m, voxel_size=0.1)


def chart(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(18, 5.5))
    runs = [r for r in results["runs"] if "stl_s" in r]
    finest = {}
    for r in runs:
        if r["part"] not in finest or r["resolution"] > finest[r["part"]]["resolution"]:
            finest[r["part"]] = r
    names = sorted(finest)
    x = np.arange(len(names))
    ax = axes[0]
    bottom = np.zeros(len(names))
    for stage, col in (("read", "C0"), ("tessellate", "C1"), ("distance_sign", "C2"), ("other", "C6"), ("write", "C3")):
        v = np.array([finest[n]["distmap_s"].get(stage, 0.0) for n in names])
        ax.bar(x - 0.2, v, 0.4, bottom=bottom, color=col, label=f"distmap {stage}")
        bottom += v
    bottom = np.zeros(len(names))
    for stage, col in (("read", "C0"), ("tessellate", "C1"), ("write_stl", "C4"), ("load_stl", "C5"),
                       ("distance_sign", "C2"), ("write", "C3")):
        v = np.array([finest[n]["stl_s"][stage] for n in names])
        ax.bar(x + 0.2, v, 0.4, bottom=bottom, color=col, hatch="//", alpha=0.7)
        bottom += v
    ax.set_xticks(x, [n.split(".")[0][:18] for n in names], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("seconds (left distmap, right STL route, hatched)")
    ax.set_title("time by stage, finest resolution")
    ax.legend(fontsize=6)
    ax = axes[1]
    centers = [0.25, 0.75, 1.5, 3.0, 6.0]
    for key, style in (("cd2", "-o"), ("stl_cd2", "--o"), ("side_nearest", ":s"), ("side_blend", ":^"),
                       ("side_plane", "-.s"), ("side_cone25", "-s")):
        means = []
        for b in range(len(centers)):
            vals = [r["normals_deg"][key]["by_edge_voxels"][b] for r in runs if key in r["normals_deg"]]
            n = sum(v["n"] for v in vals)
            means.append(sum(v.get("mean", 0) * v["n"] for v in vals) / n if n else np.nan)
        ax.plot(centers, means, style, label=key)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("distance to nearest crease (voxels, bin centres)")
    ax.set_ylabel("mean normal error (deg)")
    ax.set_title("normal error near creases (all parts)")
    ax.legend(fontsize=7)
    ax = axes[2]
    for key, m in (("distmap_vox", "o"), ("stl_vox", "x")):
        ax.scatter([r["voxel_size"] and r["resolution"] for r in runs],
                   [r["centres"][key]["max"] if r["centres"].get(key) else np.nan for r in runs], marker=m, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("resolution (voxels across)")
    ax.set_ylabel("max |d - exact| at voxel centres (voxels)")
    ax.set_title("distance error vs exact B-rep")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--parts", nargs="+", default=None, help="file names in the CAD data folder")
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--side", type=int, default=400, help="points for the side-channel normal study (0: skip)")
    ap.add_argument("--no-stl", action="store_true")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each route per part; the fastest is kept")
    ap.add_argument("--quick", action="store_true", help="a few small parts at one resolution")
    ap.add_argument("--out", type=Path, default=RESULTS / "cad.json")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"no CAD data at {DATA}", file=sys.stderr)
        return 2
    parts = sorted(p.name for p in DATA.iterdir())
    if args.quick:
        parts = ["axom_tet.step", "occt_screw.step", "trimesh_featuretype.step"]
        args.resolutions = [64]
    if args.parts:
        parts = args.parts
    _warm_up()
    rng = np.random.default_rng(20261213)
    results = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                           "load_avg": os.getloadavg()}, "runs": [], "sweep": []}
    with tempfile.TemporaryDirectory(prefix="bench-cad-") as tmp:
        for name in parts:
            for res in args.resolutions:
                side = args.side if res == min(args.resolutions) else 0
                try:
                    rec = bench_part(DATA / name, res, args.samples, side, rng, Path(tmp), not args.no_stl,
                                     repeat=max(1, args.repeat))
                except Exception as exc:  # one failing part is recorded, the rest go on
                    rec = {"part": name, "resolution": res, "error": f"{type(exc).__name__}: {exc}"}
                results["runs"].append(rec)
                _print_run(rec)
        if not args.quick:
            for name in ("axom_revolved_sphere.step", "trimesh_featuretype.step"):
                results["sweep"] += deflection_sweep(DATA / name, min(args.resolutions), args.samples, rng)
                for s in results["sweep"][-3:]:
                    print(f"  sweep {s['part']:<30} deflection {s['deflection_vox']:.2f} vox (achieved "
                          f"{s['achieved_vox']:.3f}): {s['triangles']:>7} triangles, {s['seconds']:.2f} s, normal "
                          f"error smooth mean {s['normal_deg_smooth']['mean']:.3f} p95 {s['normal_deg_smooth']['p95']:.3f} deg")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, default=float))
    chart(results, args.out.with_suffix(".png"))
    results["machine"]["load_avg_end"] = os.getloadavg()
    args.out.write_text(json.dumps(results, indent=1, default=float))
    for key, what in (("ratio", "wall"), ("ratio_paired", "wall, median pair"), ("ratio_cpu", "CPU")):
        ratios = [r[key] for r in results["runs"] if key in r]
        if ratios:
            print(f"{what} time ratio distmap / STL route: median {np.median(ratios):.2f}, max {max(ratios):.2f} "
                  f"(goal <= 1.5); {sum(r <= 1.5 for r in ratios)}/{len(ratios)} runs within")
    ver = [r["centres"]["verified"] for r in results["runs"] if "centres" in r]
    print(f"budget at voxel centres verified in {sum(ver)}/{len(ver)} runs; results in {args.out}")
    return 0


def _print_run(r: dict) -> None:
    if "error" in r:
        print(f"{r['part']:<36} R={r['resolution']:<4} FAILED {r['error']}")
        return
    d, s = r["distmap_s"], r.get("stl_s")
    line = (f"{r['part']:<36} R={r['resolution']:<4} {r['active_voxels']:>9,} vox  distmap {d['total']:.2f} s "
            f"(read {d['read']:.2f} tess {d['tessellate']:.2f} dist+sign {d['distance_sign']:.2f} "
            f"other {d.get('other', 0.0):.2f} write {d['write']:.2f})")
    if s:
        line += (f"  STL {s['total']:.2f} s  ratio {r['ratio']:.2f}, median pair {r['ratio_paired']:.2f} (CPU "
                 f"{d['cpu']:.2f} / {s['cpu']:.2f} s = {r['ratio_cpu']:.2f}, load {r['load_avg'][0]:.1f})")
    print(line)
    c = r["centres"]
    i = r["interpolated"]
    msg = (f"    centres: max err {c['distmap_vox']['max']:.4f} vox (bound {c['bound_vox']:.4f}, "
           f"{'ok' if c['verified'] else 'EXCEEDED'})")
    if c.get("stl_vox"):
        msg += f", STL route max {c['stl_vox']['max']:.4f} vox"
    if i["smooth_vox"]:
        msg += (f"; interpolated smooth max {i['smooth_vox']['max']:.4f} vox (bound {i['bound_vox']:.4f}, "
                f"{'within' if i['verified_smooth'] else 'above'} it: not a bound off clean cells)")
    if i["crease_vox"]:
        msg += f", near creases max {i['crease_vox']['max']:.4f} vox"
    if i.get("clean_vox"):
        msg += (f"; on {i['clean_cells']} smooth cells max {i['clean_vox']['max']:.4f} vox "
                f"({'ok' if i['verified_clean'] else 'EXCEEDED'})")
    print(msg)
    n = r["normals_deg"]
    print("    normals mean deg: " + ", ".join(f"{k} {v['all']['mean']:.3f}" for k, v in n.items() if v["all"]))


if __name__ == "__main__":
    sys.exit(main())
