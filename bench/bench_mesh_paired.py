"""distmap (winding signs) against OpenVDB's flood fill, timed in turns in one process.

``bench_mesh.py`` times each conversion once in its own process; on a shared 2-core
machine one run can drift by 10-20 %. Here both converters are warm in the same
process and run in turns (A B A B ...), so each pair sees the same machine, and the
median of the per-pair wall ratios is reported. OpenVDB is ``meshToLevelSet`` through
``adobe-lagrange`` (``Grid.from_mesh``, flood fill, 3 voxels each side), distmap is
``mesh_to_sdf(sign="winding")`` at the same voxel size.

Run: ``python bench/bench_mesh_paired.py [--meshes bunny] [--sizes 400 800] [--pairs 5]``;
results in ``bench/results/mesh_paired.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from bench_mesh import MESHES, RESULTS, _lagrange_mesh, load


def pairs(name: str, n: int, count: int) -> dict:
    """``count`` alternating (distmap, OpenVDB) runs of mesh ``name`` at ``n`` voxels across."""
    import lagrange.volume as lv

    from distmap.converters.mesh import mesh_to_sdf

    v, f = load(name)
    h = float(np.max(v.max(0) - v.min(0))) / n
    lm = _lagrange_mesh(v, f)
    # Warm both (JIT caches, thread pools, first-touch of the allocator).
    mesh_to_sdf(v, f, voxel_size=h * n / 24, sign="winding")
    lv.Grid.from_mesh(lm, voxel_size=h * n / 24, signing_method=lv.Sign.FloodFill)
    runs = []
    for _ in range(count):
        row = {}
        for tool in ("distmap winding", "openvdb flood"):
            t0, c0 = time.perf_counter(), time.process_time()
            if tool.startswith("distmap"):
                mesh_to_sdf(v, f, voxel_size=h, sign="winding")
            else:
                lv.Grid.from_mesh(lm, voxel_size=h, signing_method=lv.Sign.FloodFill, exterior_bandwidth=3.0,
                                  interior_bandwidth=3.0)
            row[tool] = {"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}
        row["ratio"] = row["distmap winding"]["seconds"] / row["openvdb flood"]["seconds"]
        runs.append(row)
    ratios = [r["ratio"] for r in runs]
    return {"mesh": name, "n": n, "voxel_size": h, "triangles": int(len(f)), "pairs": runs,
            "median_ratio": float(np.median(ratios)), "min_ratio": float(min(ratios)),
            "max_ratio": float(max(ratios))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["bunny"], choices=list(MESHES))
    ap.add_argument("--sizes", nargs="+", type=int, default=[400, 800])
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--out", type=Path, default=RESULTS / "mesh_paired.json")
    args = ap.parse_args()
    rows = []
    for name in args.meshes:
        for n in args.sizes:
            load_before = os.getloadavg()[0]
            rec = pairs(name, n, args.pairs)
            rec["load_average_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
            rows.append(rec)
            print(f"{name:10s} n={n:4d}: distmap winding / openvdb flood wall ratio median {rec['median_ratio']:.2f} "
                  f"(min {rec['min_ratio']:.2f}, max {rec['max_ratio']:.2f}, {args.pairs} pairs)", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                               "runs": rows}, indent=1))
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
