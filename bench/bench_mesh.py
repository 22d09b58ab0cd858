"""Mesh to narrow-band SDF: distmap against OpenVDB and libigl, side by side.

Peers, each on the same mesh and voxel size (``h = largest extent / n``, n = 200, 400,
800 voxels across), half-width 3 voxels:

* ``distmap winding`` / ``distmap pseudonormal`` -- :func:`distmap.converters.mesh.mesh_to_sdf`
* ``openvdb flood`` / ``openvdb winding`` -- OpenVDB's ``meshToLevelSet`` through
  ``lagrange.volume.Grid.from_mesh`` (``Sign.FloodFill`` / ``Sign.WindingNumber``)
* ``libigl`` -- ``igl.signed_distance`` (fast winding-number signs) evaluated on the
  active voxel centres of distmap's grid (only the distance query is timed)

Meshes: the classic set (stanford bunny, armadillo, nefertiti, igea, fandisk) and a
1.3-million-triangle icosphere (trimesh, 8 subdivisions).

Every run is its own subprocess, so ``peak_rss_mb`` is the high-water mark of that
conversion (``ru_maxrss`` after minus before, the mesh already loaded and the JIT
warm). Accuracy on a seeded sample of each grid's active voxels: the largest
distance error against libigl's exact ``point_mesh_squared_distance`` (in voxels), and
the wrong-sign fraction against winding-number truth (exact ``igl.winding_number``,
or ``igl.fast_winding_number`` above 200k triangles), voxels on the surface excepted.

Run: ``.venv/bin/python bench/bench_mesh.py`` (full matrix, long) or ``--quick``
(n = 200 and 400, no libigl beyond 200). Writes ``bench/results/mesh.json`` and
``bench/results/mesh.png`` and prints the ratios distmap / OpenVDB flood fill.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"
CACHE = Path(os.environ.get("DISTMAP_BENCH_CACHE", "/tmp/distmap_bench_cache"))  # the 1.3M-triangle sphere

MESHES = {
    "bunny": DATA / "meshes/classic/stanford_bunny.obj",
    "armadillo": DATA / "meshes/classic/armadillo.obj",
    "nefertiti": DATA / "meshes/classic/nefertiti.obj",
    "igea": DATA / "meshes/classic/igea_tristrips.ply",
    "fandisk": DATA / "meshes/classic/fandisk.off",
    "icosphere": "icosphere",
}
METHODS = ("distmap winding", "distmap pseudonormal", "openvdb flood", "openvdb winding", "libigl")
SAMPLE = 2000


# -- worker -------------------------------------------------------------------------------
def load(name: str):
    from distmap.converters.mesh import load_mesh

    if name == "icosphere":
        CACHE.mkdir(parents=True, exist_ok=True)
        path = CACHE / "icosphere8.npz"
        if not path.exists():
            import trimesh

            m = trimesh.creation.icosphere(subdivisions=8, radius=1.0)
            np.savez(path, v=np.asarray(m.vertices, np.float64), f=np.asarray(m.faces, np.int64))
        d = np.load(path)
        return d["v"], d["f"]
    m = load_mesh(MESHES[name])
    return m.vertices, m.faces


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _lagrange_mesh(v, f):
    import lagrange

    m = lagrange.SurfaceMesh()
    m.add_vertices(np.array(v, dtype=np.float64, order="C"))  # a writable copy: lagrange refuses read-only views
    m.add_triangles(np.array(f, dtype=np.uint32, order="C"))
    return m


def _truth(v, f, xyz):
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(xyz, v, f)
    if len(f) > 200_000:
        w = igl.fast_winding_number(v, f, xyz)
    else:
        w = igl.winding_number(v, f, xyz)
    return np.sqrt(d2), np.abs(w) > 0.5


def worker(spec: dict) -> dict:
    """One conversion in this process; returns timings, memory and accuracy."""
    from distmap.converters.mesh import mesh_to_sdf

    v, f = load(spec["mesh"])
    h = float(np.max(v.max(0) - v.min(0))) / spec["n"]
    method = spec["method"]
    # Warm the JIT caches (and lagrange) on a small copy so nothing timed compiles.
    small = mesh_to_sdf(v, f, voxel_size=h * spec["n"] / 24, sign="winding")
    del small
    rec = {"mesh": spec["mesh"], "n": spec["n"], "method": method, "voxel_size": h, "triangles": int(len(f))}
    if method.startswith("openvdb"):
        import lagrange.volume as lv

        lm = _lagrange_mesh(v, f)
        sign = lv.Sign.FloodFill if method.endswith("flood") else lv.Sign.WindingNumber
        lv.Grid.from_mesh(_lagrange_mesh(v[:4], np.array([[0, 1, 2]])), voxel_size=h * 50, signing_method=sign)
    base = _rss_mb()
    t0, c0 = time.perf_counter(), time.process_time()
    if method.startswith("distmap"):
        r = mesh_to_sdf(v, f, voxel_size=h, sign=method.split()[1])
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        peak = _rss_mb()
        grid = r.grid
        ijk, val = grid.active_ijk()
        xyz = grid.transform.index_to_world(ijk)
        rec.update(sign_uncertain_voxels=r.uncertain_voxels, watertight=r.diagnostics.watertight,
                   sign_regions=int(grid.metadata["sign_regions"]))
    elif method.startswith("openvdb"):
        g = lv.Grid.from_mesh(lm, voxel_size=h, signing_method=sign, exterior_bandwidth=3.0, interior_bandwidth=3.0)
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        peak = _rss_mb()
        import tempfile

        from distmap.formats import vdb

        with tempfile.TemporaryDirectory() as tmp:
            g.save(str(Path(tmp) / "g.vdb"))
            grid = vdb.read(Path(tmp) / "g.vdb").grids[0]
        ijk, val = grid.active_ijk()
        xyz = grid.transform.index_to_world(ijk)
    else:  # libigl on distmap's voxel centres
        import igl

        g = mesh_to_sdf(v, f, voxel_size=h, sign="winding").grid
        ijk, _ = g.active_ijk()
        xyz = g.transform.index_to_world(ijk)
        base = _rss_mb()
        t0, c0 = time.perf_counter(), time.process_time()
        s, _, _, _ = igl.signed_distance(xyz, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        peak = _rss_mb()
        val = s
    sel = np.random.default_rng(0).choice(len(xyz), min(SAMPLE, len(xyz)), replace=False)
    d, inside = _truth(v, f, xyz[sel])
    got = np.asarray(val, np.float64)[sel]
    on = d < 1e-9 * h
    rec.update(
        seconds=elapsed, cpu_seconds=cpu, peak_rss_mb=peak - base, rss_mb=peak,
        active_voxels=int(len(xyz)),
        max_dist_error_voxels=float(np.max(np.abs(np.abs(got) - d)) / h),
        wrong_sign_fraction=float(np.mean(((got < 0) != inside)[~on])),
        sample=int(len(sel)),
    )
    return rec


# -- driver -------------------------------------------------------------------------------
def run_one(spec: dict, timeout: float) -> dict:
    env = dict(os.environ)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env)
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timeout after {timeout:.0f} s"}
    if out.returncode != 0:
        return {**spec, "error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def plan(quick: bool, meshes, sizes):
    for mesh in meshes:
        for n in sizes:
            for method in METHODS:
                if method == "libigl" and (n > 200 if quick else n > 400):
                    continue  # hours at 800 across; recorded as skipped
                if mesh == "icosphere" and method == "openvdb winding" and n > 400:
                    continue
                yield {"mesh": mesh, "n": n, "method": method}


def chart(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if "seconds" in r]
    sizes = sorted({r["n"] for r in ok})
    meshes = list(dict.fromkeys(r["mesh"] for r in ok))
    fig, axes = plt.subplots(1, len(sizes), figsize=(5 * len(sizes), 4), squeeze=False)
    for ax, n in zip(axes[0], sizes):
        width = 0.8 / len(METHODS)
        for k, m in enumerate(METHODS):
            ys = [next((r["seconds"] for r in ok if r["n"] == n and r["mesh"] == me and r["method"] == m), np.nan)
                  for me in meshes]
            ax.bar(np.arange(len(meshes)) + k * width, ys, width, label=m)
        ax.set_xticks(np.arange(len(meshes)) + 0.4 - width / 2)
        ax.set_xticklabels(meshes, rotation=30)
        ax.set_yscale("log")
        ax.set_ylabel("wall seconds (2 cores)")
        ax.set_title(f"{n} voxels across")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="n = 200 and 400; libigl only at 200")
    ap.add_argument("--meshes", nargs="*", default=list(MESHES), choices=list(MESHES))
    ap.add_argument("--sizes", nargs="*", type=int, default=None)
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--redo", action="store_true", help="rerun cases already in the results file")
    ap.add_argument("--out", default=str(RESULTS / "mesh.json"))
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    sizes = args.sizes or ((200, 400) if args.quick else (200, 400, 800))
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = Path(args.out)
    rows = json.loads(out.read_text())["runs"] if out.exists() else []
    done = set() if args.redo else {(r["mesh"], r["n"], r["method"]) for r in rows if "seconds" in r}
    for spec in plan(args.quick, args.meshes, sizes):
        key = (spec["mesh"], spec["n"], spec["method"])
        if key in done or spec["method"] not in args.methods:
            continue
        load_before = os.getloadavg()[0]
        rec = run_one(spec, args.timeout)
        rec["load_average_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]  # before, after
        rows = [r for r in rows if (r["mesh"], r["n"], r["method"]) != key] + [rec]
        msg = (f"{rec['mesh']:10s} n={rec['n']:4d} {rec['method']:22s} "
               + (f"{rec['seconds']:7.2f} s  cpu {rec['cpu_seconds']:7.2f}  +{rec['peak_rss_mb']:7.0f} MB  "
                  f"act {rec['active_voxels']:9d}  err {rec['max_dist_error_voxels']:.1e} vox  "
                  f"wrong {rec['wrong_sign_fraction']:.4f}" if "seconds" in rec else rec["error"]))
        print(msg, flush=True)
        out.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                                   "runs": rows}, indent=1))
    # Ratios: distmap against OpenVDB flood fill on the same mesh and size.
    print("\nratio wall time / openvdb flood (lower is faster):")
    for mesh in args.meshes:
        for n in sizes:
            ref = next((r for r in rows if r["mesh"] == mesh and r["n"] == n and r["method"] == "openvdb flood"
                        and "seconds" in r), None)
            if ref is None:
                continue
            parts = []
            for m in METHODS:
                r = next((r for r in rows if r["mesh"] == mesh and r["n"] == n and r["method"] == m
                          and "seconds" in r), None)
                if r is not None and m != "openvdb flood":
                    parts.append(f"{m} {r['seconds'] / ref['seconds']:.2f} (cpu {r['cpu_seconds'] / ref['cpu_seconds']:.2f})")
            print(f"  {mesh:10s} n={n:4d}: " + ", ".join(parts))
    chart(rows, RESULTS / "mesh.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
