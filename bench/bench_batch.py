"""Batch throughput: local pool with 1 and 2 workers against a Dask LocalCluster.

Runs, side by side in one process:

1. real assets (``../shared/data/meshes`` and ``../shared/data/cad`` by default) with
   ``jobs=1``, ``jobs=2`` and a 2-worker Dask ``LocalCluster`` (one thread each),
   each into a fresh folder, after a warm-up run that fills numba's disk cache;
2. the executors' own overhead: many tiny assets (the tests' fake converter) on the
   same three executors, so the per-asset cost of scheduling shows;
3. a no-op re-run of (1) with everything up to date;
4. one asset split across workers: a mesh converted whole on one worker, then with a
   per-worker memory limit that splits it into parts, on 2 local workers and on the
   Dask cluster, and the grids compared (:meth:`Grid.equals`).

Writes ``bench/results/bench_batch.json`` (and ``.png`` when matplotlib is there) and
prints assets per minute and the ratios. Times only: it asserts nothing.

    python bench/bench_batch.py [--resolution 64] [--tiny 24] [--split-asset MESH] [SOURCE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO / "tests"))  # the fake converter of the tests


def _run(specs, out, **kw) -> dict:
    from distmap.batch import run_batch

    load_before = os.getloadavg()
    t = time.perf_counter()
    r = run_batch(specs, out, thumbnails=False, **kw)
    dt = time.perf_counter() - t
    c = r.counts()
    # Work done: conversions and fresh failures (a failure cached from an earlier run is none).
    worked = c["converted"] + sum(1 for x in r.failed if not x.get("cached"))
    # The machine is shared: the load around each run says how far its time can be trusted.
    return {"seconds": dt, "counts": c, "assets": len(specs), "load_before": load_before,
            "load_after": os.getloadavg(),
            "assets_per_minute": (worked / dt * 60) if worked else None,
            "convert_seconds_sum": sum((x.get("stages") or {}).get("convert_s", 0.0) for x in r.records)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    data = REPO.parent / "shared" / "data"
    ap.add_argument("sources", nargs="*", default=[str(data / "meshes"), str(data / "cad")])
    ap.add_argument("--resolution", type=int, default=64, help="voxels across each asset (default 64)")
    ap.add_argument("--tiny", type=int, default=24, help="tiny fake assets for the overhead runs")
    ap.add_argument("--split-asset", type=Path, default=data / "meshes" / "classic" / "armadillo.obj")
    ap.add_argument("--split-resolution", type=int, default=256)
    ap.add_argument("--split-memory", default="96MiB", help="per-worker limit that splits the asset")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)

    from distributed import LocalCluster

    from batch_fake_converter import TARGET
    from distmap.batch import AssetSpec, collect_assets, parse_bytes
    from distmap.formats import npz

    specs = collect_assets(args.sources, overrides={"resolution": args.resolution})
    work = Path(tempfile.mkdtemp(prefix="distmap-bench-batch-"))
    results: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                 "load_average": os.getloadavg()},
                     "resolution": args.resolution, "assets": [str(s.path) for s in specs]}
    try:
        print(f"{len(specs)} assets at resolution {args.resolution}; warm-up (fills numba's cache)...", flush=True)
        _run(specs[:4], work / "warm", jobs=1, force=True)

        tiny_dir = work / "tiny_src"
        tiny_dir.mkdir()
        tiny = []
        for n in range(args.tiny):
            p = tiny_dir / f"t{n:03d}.fake"
            p.write_text(json.dumps({"radius": 0.3 + 0.01 * n}))
            tiny.append(AssetSpec(path=p, name=p.stem, converter=TARGET, format="npz", resolution=12))

        runs = {}
        runs["local_1"] = _run(specs, work / "local_1", jobs=1, force=True)
        print(f"local, 1 worker : {runs['local_1']['seconds']:8.1f} s", flush=True)
        runs["local_2"] = _run(specs, work / "local_2", jobs=2, force=True)
        print(f"local, 2 workers: {runs['local_2']['seconds']:8.1f} s", flush=True)
        runs["tiny_local_1"] = _run(tiny, work / "tiny_1", jobs=1, force=True)
        runs["tiny_local_2"] = _run(tiny, work / "tiny_2", jobs=2, force=True)
        # Winding signs for both: the sign a split uses, so the grids can be compared.
        split_spec = collect_assets([args.split_asset], overrides={
            "resolution": args.split_resolution, "format": "npz", "sign": "winding"})
        split_limit = parse_bytes(args.split_memory)
        runs["split_whole_1"] = _run(split_spec, work / "split_whole", jobs=1, force=True)
        runs["split_local_2"] = _run(split_spec, work / "split_local", jobs=2, force=True, memory_limit=split_limit)
        print(f"split asset: whole on 1 worker {runs['split_whole_1']['seconds']:.1f} s, split on 2 local "
              f"workers {runs['split_local_2']['seconds']:.1f} s", flush=True)
        t = time.perf_counter()
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=":0", silence_logs=50) as cluster:
            results["dask_cluster_start_seconds"] = time.perf_counter() - t
            runs["dask_2"] = _run(specs, work / "dask_2", scheduler=cluster.scheduler_address, force=True)
            print(f"dask, 2 workers : {runs['dask_2']['seconds']:8.1f} s", flush=True)
            runs["tiny_dask_2"] = _run(tiny, work / "tiny_dask", scheduler=cluster.scheduler_address, force=True)
            runs["split_dask_2"] = _run(split_spec, work / "split_dask", scheduler=cluster.scheduler_address,
                                        force=True, memory_limit=split_limit)
        runs["noop_rerun"] = _run(specs, work / "local_2", jobs=2)
        results["runs"] = runs
        name = split_spec[0].name
        whole = npz.read(work / "split_whole" / f"{name}.npz").surface
        sidecar = json.loads((work / "split_local" / f"{name}.distmap.json").read_text())
        results["split"] = {
            "asset": str(args.split_asset), "resolution": args.split_resolution, "memory_limit": args.split_memory,
            "estimate_bytes": sidecar.get("memory_estimate_bytes"), "parts": (sidecar.get("split") or {}).get("parts"),
            "leaves": whole.leaf_count, "tiles": whole.tile_count,
            "identical_local": whole.equals(npz.read(work / "split_local" / f"{name}.npz").surface),
            "identical_dask": whole.equals(npz.read(work / "split_dask" / f"{name}.npz").surface),
            "part_seconds": (sidecar.get("split") or {}).get("part_seconds"),
        }
        l1, l2, d2 = runs["local_1"]["seconds"], runs["local_2"]["seconds"], runs["dask_2"]["seconds"]
        n_tiny = len(tiny)
        results["ratios"] = {
            "speedup_2_workers_over_1": l1 / l2,
            "dask_over_local_2": d2 / l2,
            "tiny_dask_over_local_2": runs["tiny_dask_2"]["seconds"] / runs["tiny_local_2"]["seconds"],
            "split_local_2_over_whole_1": runs["split_local_2"]["seconds"] / runs["split_whole_1"]["seconds"],
            "split_dask_2_over_whole_1": runs["split_dask_2"]["seconds"] / runs["split_whole_1"]["seconds"],
            "tiny_overhead_seconds_per_asset": {
                k: runs[k]["seconds"] / n_tiny for k in ("tiny_local_1", "tiny_local_2", "tiny_dask_2")},
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "bench_batch.json"
    path.write_text(json.dumps(results, indent=2))
    r = results["ratios"]
    print()
    for k, v in results["runs"].items():
        apm = v["assets_per_minute"]
        print(f"{k:14s} {v['seconds']:8.2f} s  {v['counts']}  " + (f"{apm:7.1f} assets/min" if apm else "no work"))
    print(f"2 workers vs 1: {r['speedup_2_workers_over_1']:.2f}x faster")
    print(f"Dask vs local pool (2 workers): {r['dask_over_local_2']:.2f}x the time "
          f"(cluster start {results['dask_cluster_start_seconds']:.1f} s, not included)")
    print(f"tiny assets, Dask vs local: {r['tiny_dask_over_local_2']:.2f}x; seconds per asset: "
          + ", ".join(f"{k} {v:.3f}" for k, v in r["tiny_overhead_seconds_per_asset"].items()))
    print(f"no-op re-run: {results['runs']['noop_rerun']['seconds']:.2f} s for {len(results['assets'])} assets")
    sp = results["split"]
    print(f"split {Path(sp['asset']).name} at {sp['resolution']} ({sp['parts']} parts under {sp['memory_limit']}): "
          f"whole {results['runs']['split_whole_1']['seconds']:.1f} s on 1 worker, "
          f"{results['runs']['split_local_2']['seconds']:.1f} s on 2 local, "
          f"{results['runs']['split_dask_2']['seconds']:.1f} s on Dask; identical: local {sp['identical_local']}, "
          f"Dask {sp['identical_dask']}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        names = ["local_1", "local_2", "dask_2", "noop_rerun", "split_whole_1", "split_local_2", "split_dask_2"]
        fig, ax = plt.subplots(figsize=(8, 3))
        ax.bar(names, [results["runs"][n]["seconds"] for n in names])
        ax.tick_params(axis="x", rotation=25)
        ax.set_ylabel("seconds")
        ax.set_title(f"distmap batch, {len(results['assets'])} assets, resolution {args.resolution}")
        fig.tight_layout()
        fig.savefig(args.out / "bench_batch.png", dpi=100)
    except ImportError:
        pass
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
