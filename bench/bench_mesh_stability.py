"""Where sign methods fail: wrong-sign fraction per method per defect, broken meshes.

For every file in ``shared/data/meshes/broken`` (holes, soups, non-manifold edges,
Möbius strip, open scans, duplicate faces, self-intersections) and the open Stanford
bunny, at ``n`` voxels across the largest extent (default 64):

* distmap ``winding``, ``pseudonormal``, ``flood``, ``parity``
  (:func:`distmap.converters.mesh.mesh_to_sdf`)
* OpenVDB ``meshToLevelSet`` with flood fill and with winding numbers
  (``lagrange.volume.Grid.from_mesh``)

and watertight meshes with a few self-intersections made from the classic ones (two
overlapping copies concatenated; three vertices pushed through the body, also wound
inside out), where every active voxel within two voxels of the intersections is
checked too (``wrong_near_intersections`` of ``near_intersection_voxels``).

Truth is the exact generalized winding number (``igl.winding_number``; inside where
``|w| > 1/2``) at a seeded sample of each grid's active voxels, voxels on the surface
excepted. For distmap the fraction of voxels flagged uncertain is reported too, and
the fraction of wrong voxels that were *not* flagged (the silent errors).

Run: ``.venv/bin/python bench/bench_mesh_stability.py`` (a few minutes). Writes
``bench/results/mesh_stability.json`` and ``bench/results/mesh_stability.png`` and prints
the table.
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

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"
METHODS = ("distmap winding", "distmap pseudonormal", "distmap flood", "distmap parity",
           "openvdb flood", "openvdb winding")
SAMPLE = 1500


def files():
    out = sorted((DATA / "meshes/broken").iterdir())
    out.append(DATA / "meshes/classic/stanford_bunny.obj")  # 5 holes in the base
    return out


def _pushed_through(v, f, k, seed=0):
    """``k`` vertices moved through the body and out the other side (their fans cross
    the surface); the faces of those fans."""
    rng = np.random.default_rng(seed)
    c = v.mean(0)
    w = v.copy()
    moved = rng.choice(len(v), k, replace=False)
    w[moved] = c - 1.15 * (v[moved] - c)
    return w, f, np.isin(f, moved).any(1)


def self_intersecting_cases():
    """Watertight meshes with a few self-intersections (issue 17), each with the faces
    whose neighbourhood holds the intersections (two overlapping copies: both copies'
    faces, near both; pushed-through vertices: their fans)."""
    from distmap.converters.mesh import load_mesh

    out = []
    for base in ("spot.obj", "decimated_knight.off", "bob_small.ply"):
        m = load_mesh(DATA / "meshes/classic" / base)
        v, f = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
        stem = base.split(".")[0]
        v2 = np.concatenate([v, v + 0.31 * np.ptp(v, 0)])
        f2 = np.concatenate([f, f + len(v)])
        out.append((f"{stem}: two overlapping copies", v2, f2, (np.arange(len(f2)) < len(f), np.arange(len(f2)) >= len(f))))
        w, g, fan = _pushed_through(v, f, 3)
        out.append((f"{stem}: 3 vertices pushed through", w, g, (fan,)))
        out.append((f"{stem}: 3 pushed through, inside out", w, g[:, ::-1], (fan,)))
    return out


def near_intersections(igl, v, f, groups, xyz, h):
    """Voxels within 2 voxels of every face group (see :func:`self_intersecting_cases`)."""
    near = np.ones(len(xyz), bool)
    for g in groups:
        d2, _, _ = igl.point_mesh_squared_distance(xyz, v, f[g])
        near &= np.sqrt(d2) < 2 * h
    return near


def run(method: str, v, f, h):
    from distmap.converters.mesh import mesh_to_sdf

    t0 = time.perf_counter()
    if method.startswith("distmap"):
        r = mesh_to_sdf(v, f, voxel_size=h, sign=method.split()[1], confidence_mask=True)
        dt = time.perf_counter() - t0
        return dt, r.grid, r.mask
    import lagrange
    import lagrange.volume as lv

    from distmap.formats import vdb

    m = lagrange.SurfaceMesh()
    m.add_vertices(np.array(v, dtype=np.float64, order="C"))
    m.add_triangles(np.array(f, dtype=np.uint32, order="C"))
    sign = lv.Sign.FloodFill if method.endswith("flood") else lv.Sign.WindingNumber
    t0 = time.perf_counter()
    g = lv.Grid.from_mesh(m, voxel_size=h, signing_method=sign, exterior_bandwidth=3.0, interior_bandwidth=3.0)
    dt = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        g.save(str(Path(tmp) / "g.vdb"))
        return dt, vdb.read(Path(tmp) / "g.vdb").grids[0], None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="voxels across the largest extent")
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    args = ap.parse_args(argv)
    import igl

    from distmap.converters.mesh import load_mesh
    from distmap.errors import DistmapError

    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    # Warm the JIT caches so no conversion is charged its compilation.
    vw, fw = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    for s in ("winding", "pseudonormal", "flood", "parity"):
        run(f"distmap {s}", vw, fw, 0.1)
    cases = []
    for path in files():
        try:
            mesh = load_mesh(path)
        except DistmapError as exc:
            rows.append({"file": path.name, "error": str(exc)})
            continue
        cases.append((path.name, mesh.vertices, mesh.faces, None))
    cases += self_intersecting_cases()
    for name, v, f, groups in cases:
        v = np.ascontiguousarray(v, np.float64)
        f = np.ascontiguousarray(f, np.int64)
        h = float(np.max(v.max(0) - v.min(0))) / args.n
        for method in args.methods:
            rec = {"file": name, "method": method, "triangles": int(len(f))}
            try:
                dt, grid, mask = run(method, v, f, h)
            except DistmapError as exc:
                rec["error"] = f"{type(exc).__name__}: {exc}"
                rows.append(rec)
                print(f"{name:34s} {method:22s} refused: {exc}", flush=True)
                continue
            ijk, val = grid.active_ijk()
            sel = np.random.default_rng(0).choice(len(ijk), min(SAMPLE, len(ijk)), replace=False)
            xyz = grid.transform.index_to_world(ijk[sel])
            w = igl.winding_number(v, f, xyz)
            d2, _, _ = igl.point_mesh_squared_distance(xyz, v, f)
            keep = np.sqrt(d2) > 1e-9 * h
            wrong = ((np.abs(w) > 0.5) != (val[sel] < 0)) & keep
            rec.update(seconds=dt, active_voxels=int(len(ijk)), wrong_sign_fraction=float(wrong.sum() / keep.sum()))
            if groups is not None:
                # Every active voxel near the intersections against exact winding numbers.
                all_xyz = grid.transform.index_to_world(ijk)
                near = near_intersections(igl, v, f, groups, all_xyz, h)
                wn = igl.winding_number(v, f, all_xyz[near])
                dn, _, _ = igl.point_mesh_squared_distance(all_xyz[near], v, f)
                kn = np.sqrt(dn) > 1e-9 * h
                bad = ((np.abs(wn) > 0.5) != (val[near] < 0)) & kn
                rec.update(near_intersection_voxels=int(kn.sum()), wrong_near_intersections=int(bad.sum()))
                if mask is not None:
                    rec["uncertain_near_intersections"] = int((mask.is_active_ijk(ijk[near]) & kn).sum())
            if mask is not None:
                flagged = mask.is_active_ijk(ijk[sel])
                rec["uncertain_fraction"] = float(mask.active_voxels / max(grid.active_voxels, 1))
                rec["silent_wrong_fraction"] = float((wrong & ~flagged).sum() / keep.sum())
                rec["sign_method"] = grid.metadata["sign_method"]
            rows.append(rec)
            extra = (f"  uncertain {rec['uncertain_fraction']:.3f}  silent {rec['silent_wrong_fraction']:.4f}"
                     if mask is not None else "")
            if groups is not None:
                extra += f"  near intersections: {rec['wrong_near_intersections']} of {rec['near_intersection_voxels']} wrong"
            print(f"{name:34s} {method:22s} {dt:7.2f} s  wrong {rec['wrong_sign_fraction']:.4f}{extra}", flush=True)
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "n": args.n, "runs": rows}
    (RESULTS / "mesh_stability.json").write_text(json.dumps(out, indent=1))
    chart(rows, args.methods, RESULTS / "mesh_stability.png")
    # Summary: mean wrong-sign fraction per method, and how often each is worst.
    print("\nmean wrong-sign fraction over files:")
    for m in args.methods:
        vals = [r["wrong_sign_fraction"] for r in rows if r.get("method") == m and "wrong_sign_fraction" in r]
        silent = [r["silent_wrong_fraction"] for r in rows if r.get("method") == m and "silent_wrong_fraction" in r]
        s = f", silent {np.mean(silent):.4f}" if silent else ""
        print(f"  {m:22s} {np.mean(vals):.4f} over {len(vals)} files{s}")
    return 0


def chart(rows, methods, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["file"] for r in rows if "method" in r))
    grid = np.full((len(names), len(methods)), np.nan)
    for r in rows:
        if "wrong_sign_fraction" in r:
            grid[names.index(r["file"]), methods.index(r["method"])] = r["wrong_sign_fraction"]
    fig, ax = plt.subplots(figsize=(1.6 * len(methods) + 3, 0.35 * len(names) + 1.5))
    im = ax.imshow(grid, cmap="magma_r", vmin=0, vmax=0.5, aspect="auto")
    ax.set_xticks(range(len(methods)))
    ax.set_xticklabels(methods, rotation=30, ha="right")
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names)
    for i in range(len(names)):
        for j in range(len(methods)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if grid[i, j] > 0.25 else "black")
    fig.colorbar(im, ax=ax, label="wrong-sign fraction vs winding truth")
    ax.set_title("sign errors per defect (active voxels)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
