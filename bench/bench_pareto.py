"""Speed against accuracy: conversion time against normal error, across methods and voxel sizes.

Sources, each with its ground truth:

* meshes from the shared data (``bob_small.ply``, smooth and genus 1; ``fandisk.off``,
  sharp creases; ``spot.obj``) -- truth: the mesh itself (face normals), so the error
  is the voxelisation's, not the tessellation's;
* analytic shapes (a torus, and the sample CSG scene ``samples/scene.toml``) -- truth:
  the exact shape.

Methods: distmap's mesh converter with each sign method (``winding``,
``pseudonormal``, ``flood``), OpenVDB's ``meshToLevelSet`` through ``adobe-lagrange``
(flood-fill and winding-number signs, read back through distmap's ``.vdb`` reader),
and distmap's implicit converter for analytic shapes; each at voxel sizes of 1/64,
1/128 and 1/256 of the bounding-box diagonal (``--quick``: the first two). Every
grid is evaluated with the CD2, CD4 and cubic B-spline estimators (20 000 area-uniform
samples), so one conversion gives three points: time is the conversion's wall time
(best of ``--repeats``), error the mean and p99 angular error. Results go to
``bench/results/pareto.json`` and a chart ``bench/results/pareto.png`` (one panel per
source, log-log, the Pareto front of each panel drawn); ratios of each method's time
and error to distmap's winding-number CD2 at the same voxel size are printed.

Run: ``.venv/bin/python bench/bench_pareto.py [--quick] [--repeats 1]``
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

from distmap.converters.implicit import Torus, implicit_to_sdf, read_scene
from distmap.converters.mesh import load_mesh, mesh_to_sdf
from distmap.formats import vdb
from distmap.render.evaluate import evaluate
from distmap.render.truth import MeshTruth, truth_from_source

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
DATA = Path(os.environ.get("DISTMAP_SHARED", REPO.parent / "shared")) / "data"
ESTIMATORS = ("cd2", "cd4", "bspline")


def _time(fn, repeats):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def mesh_methods(path: Path, h: float, repeats: int, tmp: Path):
    m = load_mesh(path)
    v, f = m.vertices, m.faces
    for sign in ("winding", "pseudonormal", "flood"):
        t, res = _time(lambda s=sign: mesh_to_sdf(v, f, voxel_size=h, sign=s).grid, repeats)
        yield f"distmap {sign}", t, res
    try:
        import lagrange
        import lagrange.volume as lv
    except ImportError:
        return
    mesh = lagrange.io.load_mesh(str(path), quiet=True)
    for name, sign in (("flood", lv.Sign.FloodFill), ("winding", lv.Sign.WindingNumber)):
        t, lg = _time(lambda s=sign: lv.Grid.from_mesh(mesh, voxel_size=h, signing_method=s,
                                                        exterior_bandwidth=3.0, interior_bandwidth=3.0), repeats)
        out = tmp / f"lagrange_{name}.vdb"
        lg.save(str(out))
        yield f"openvdb {name}", t, vdb.read(out).grids[0]


def sources(quick: bool):
    out = [("bob_small", DATA / "meshes" / "classic" / "bob_small.ply"),
           ("fandisk", DATA / "meshes" / "classic" / "fandisk.off")]
    if not quick:
        out.append(("spot", DATA / "meshes" / "classic" / "spot.obj"))
    out.append(("torus", Torus(major_radius=1.0, minor_radius=0.3, axis=(0.3, 0.2, 1.0))))
    out.append(("scene", read_scene(REPO / "samples" / "scene.toml").shape))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    divisions = (64, 128) if args.quick else (64, 128, 256)
    rows = []
    # Warm the JIT caches so no conversion is charged its compilation.
    w = implicit_to_sdf(Torus(major_radius=1.0, minor_radius=0.3), voxel_size=0.1)
    evaluate(w, Torus(major_radius=1.0, minor_radius=0.3), samples=100)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, src in sources(args.quick):
            if isinstance(src, Path):
                if not src.exists():
                    print(f"{name}: {src} missing, skipped")
                    continue
                m = load_mesh(src)
                truth = MeshTruth(m.vertices, m.faces, name=src.name)
                mesh_to_sdf(m.vertices, m.faces, voxel_size=float(np.linalg.norm(np.ptp(m.vertices, 0))) / 16)
            else:
                truth = truth_from_source(src)
            lo, hi = truth.bounds()
            diag = float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
            for div in divisions:
                h = diag / div
                if isinstance(src, Path):
                    runs = mesh_methods(src, h, args.repeats, tmp)
                else:
                    t, g = _time(lambda s=src, hh=h: implicit_to_sdf(s, voxel_size=hh), args.repeats)
                    runs = [("distmap implicit", t, g)]
                for method, t, grid in runs:
                    res = evaluate(grid, truth, estimators=ESTIMATORS, samples=args.samples, seed=div)
                    d = res.to_dict()
                    for e in ESTIMATORS:
                        rows.append({"source": name, "method": method, "estimator": e, "divisions": div,
                                     "voxel_size": h, "seconds": t, "active_voxels": grid.active_voxels,
                                     "mean_deg": d["normal_error_deg"][e]["mean"],
                                     "p99_deg": d["normal_error_deg"][e]["p99"],
                                     "position_mean_voxels": d["position_error_voxels"]["mean"],
                                     "sign_errors": (d["sign_errors"] or {}).get("errors")})
                    print(f"{name:10s} 1/{div:<4d} {method:22s} {t:7.3f} s  cd2 {d['normal_error_deg']['cd2']['mean']:.4f}"
                          f" deg  bspline {d['normal_error_deg']['bspline']['mean']:.4f} deg", flush=True)
    out = {"benchmark": "pareto", "machine": platform.platform(), "cpus": os.cpu_count(),
           "loadavg": os.getloadavg(), "python": sys.version.split()[0], "results": rows}
    (RESULTS / "pareto.json").write_text(json.dumps(out, indent=2), encoding="utf-8")
    chart(rows, RESULTS / "pareto.png")
    print("\nratios to distmap winding/cd2 at the same voxel size (time, mean error):")
    for r in rows:
        if r["estimator"] != "cd2" or r["method"] in ("distmap winding", "distmap implicit"):
            continue
        base = next((b for b in rows if b["source"] == r["source"] and b["divisions"] == r["divisions"]
                     and b["method"] == "distmap winding" and b["estimator"] == "cd2"), None)
        if base:
            print(f"  {r['source']:10s} 1/{r['divisions']:<4d} {r['method']:22s} time {r['seconds'] / base['seconds']:5.2f}x"
                  f"  error {r['mean_deg'] / base['mean_deg']:5.2f}x")
    print(f"wrote {RESULTS / 'pareto.json'} and {RESULTS / 'pareto.png'}")
    return 0


def _front(pts):
    pts = sorted(pts)
    front, best = [], np.inf
    for t, e in pts:
        if e < best:
            front.append((t, e))
            best = e
    return front


def chart(rows, path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    srcs = list(dict.fromkeys(r["source"] for r in rows))
    fig, axes = plt.subplots(1, len(srcs), figsize=(4.2 * len(srcs), 4.2), squeeze=False)
    markers = {"cd2": "o", "cd4": "s", "bspline": "^"}
    for ax, s in zip(axes[0], srcs):
        sel = [r for r in rows if r["source"] == s]
        methods = list(dict.fromkeys(r["method"] for r in sel))
        for i, m in enumerate(methods):
            for e in ESTIMATORS:
                pts = [(r["seconds"], r["mean_deg"]) for r in sel if r["method"] == m and r["estimator"] == e]
                ax.loglog([p[0] for p in pts], [p[1] for p in pts], markers[e], color=f"C{i}", alpha=0.8,
                          label=f"{m} / {e}")
        f = _front([(r["seconds"], r["mean_deg"]) for r in sel])
        ax.loglog([p[0] for p in f], [p[1] for p in f], "k--", linewidth=1, label="Pareto front")
        ax.set_title(s)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("conversion time (s)")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("mean angular normal error (degrees)")
    seen = {}
    for ax in axes[0]:
        for hnd, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, hnd)
    fig.legend(list(seen.values()), list(seen), fontsize=7, loc="upper center", ncol=5, bbox_to_anchor=(0.5, -0.02))
    divs = sorted({r["divisions"] for r in rows})
    fig.suptitle("Conversion time against normal error (voxel sizes "
                 + ", ".join(f"1/{d}" for d in divs) + " of the bounding-box diagonal)")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
