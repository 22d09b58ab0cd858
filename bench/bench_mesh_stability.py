"""Where sign methods fail: wrong-sign fraction per method per defect, broken meshes.

For every file in ``shared/data/meshes/broken`` (holes, soups, non-manifold edges,
Möbius strip, open scans, duplicate faces, self-intersections) and the open Stanford
bunny, at ``n`` voxels across the largest extent (default 64):

* distmap ``winding``, ``pseudonormal``, ``flood``, ``parity``
  (:func:`distmap.converters.mesh.mesh_to_sdf`)
* OpenVDB ``meshToLevelSet`` with flood fill and with winding numbers
  (``lagrange.volume.Grid.from_mesh``)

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
    for path in files():
        name = path.name
        try:
            mesh = load_mesh(path)
        except DistmapError as exc:
            rows.append({"file": name, "error": str(exc)})
            continue
        v, f = mesh.vertices, mesh.faces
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
            if mask is not None:
                flagged = mask.is_active_ijk(ijk[sel])
                rec["uncertain_fraction"] = float(mask.active_voxels / max(grid.active_voxels, 1))
                rec["silent_wrong_fraction"] = float((wrong & ~flagged).sum() / keep.sum())
                rec["sign_method"] = grid.metadata["sign_method"]
            rows.append(rec)
            extra = (f"  uncertain {rec['uncertain_fraction']:.3f}  silent {rec['silent_wrong_fraction']:.4f}"
                     if mask is not None else "")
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
