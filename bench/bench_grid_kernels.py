"""Implicit-scene and scan kernels, before and after the C++ port.

Two checkouts are compared, each with its own synced ``.venv``: ``--before`` (default
``/work/main``, the numba kernels) and ``--after`` (this repository). For each:

* in-process kernel time, warm (numba compiled and cached beforehand):
  ``implicit_to_sdf`` of ``samples/scene.toml`` at its own voxel size, and
  ``scan_to_sdf`` (default route) of ``engine.nii.gz`` at its Otsu threshold, beside
  ``edt.sdf`` of the same mask where the ``edt`` package is installed;
* whole process: ``distmap convert samples/scene.toml`` fresh (an empty numba cache,
  as on a new machine) and warm, and ``distmap convert engine.nii.gz``, warm.

The before side is only read: numba's cache and Python's bytecode go to a temporary
folder. Timings are medians of a few runs; the 1-minute load average is recorded
beside each one (the machine is shared).

Run: ``.venv/bin/python bench/bench_grid_kernels.py [--before /work/main] [--runs 3]``.
Writes ``bench/results/grid_kernels.json`` and ``grid_kernels.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"

_CHILD = r"""
import json, os, sys, time
import numpy as np
what, runs = sys.argv[1], int(sys.argv[2])
out = {}
if what == "implicit":
    from distmap.converters import implicit
    scene = implicit.read_scene("samples/scene.toml")
    shape = implicit.load_scene("samples/scene.toml")
    t = time.perf_counter()
    implicit.implicit_to_sdf(implicit.load_scene("samples/scene.toml"), voxel_size=0.1)  # compile / warm
    out["first_call_s"] = time.perf_counter() - t
    ts = []
    for _ in range(runs):
        s = implicit.load_scene("samples/scene.toml")  # a fresh shape: no cached compile
        t = time.perf_counter()
        g = implicit.implicit_to_sdf(s, voxel_size=scene.voxel_size, half_width=scene.half_width)
        ts.append(time.perf_counter() - t)
    out.update(times_s=ts, active=int(g.active_voxels), load=os.getloadavg()[0])
else:
    from distmap.converters import scan
    from distmap.formats.volumes import Volume, read_volume
    vol = read_volume(sys.argv[3])
    iso = scan.otsu_threshold(vol.data)
    t = time.perf_counter()
    scan.scan_to_sdf(Volume(np.asarray(vol.data[96:160, 96:160, 32:96]), vol.affine), iso=iso, keep_density=False)
    out["first_call_s"] = time.perf_counter() - t
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        g = scan.scan_to_sdf(vol, iso=iso, keep_density=False)["surface"]
        ts.append(time.perf_counter() - t)
    out.update(times_s=ts, active=int(g.active_voxels), iso=float(iso), load=os.getloadavg()[0])
    try:
        import edt
    except ImportError:
        edt = None
    if edt is not None:
        te = []
        for _ in range(runs):
            t = time.perf_counter()
            mask = np.asarray(vol.data) > iso
            edt.sdf(mask, anisotropy=tuple(float(x) for x in vol.spacing), parallel=2)
            te.append(time.perf_counter() - t)
        out["edt_sdf_times_s"] = te
print(json.dumps(out))
"""


def _env(cache: Path) -> dict:
    env = dict(os.environ)
    env.update(NUMBA_CACHE_DIR=str(cache), PYTHONDONTWRITEBYTECODE="1", PYTHONPYCACHEPREFIX=str(cache / "pyc"))
    return env


def in_process(repo: Path, what: str, runs: int, cache: Path, engine: Path) -> dict:
    py = repo / ".venv" / "bin" / "python"
    r = subprocess.run([str(py), "-c", _CHILD, what, str(runs), str(engine)], cwd=repo, env=_env(cache),
                       capture_output=True, text=True)
    if r.returncode != 0:
        return dict(error=r.stderr[-1500:])
    d = json.loads(r.stdout.strip().splitlines()[-1])
    d["median_s"] = statistics.median(d["times_s"])
    if "edt_sdf_times_s" in d:
        d["edt_sdf_median_s"] = statistics.median(d["edt_sdf_times_s"])
    return d


def whole(repo: Path, argv: list[str], runs: int, cache: Path) -> dict:
    exe = repo / ".venv" / "bin" / "distmap"
    ts, loads = [], []
    for _ in range(runs):
        loads.append(os.getloadavg()[0])
        t = time.perf_counter()
        r = subprocess.run([str(exe), *argv], cwd=repo, env=_env(cache), capture_output=True, text=True)
        ts.append(time.perf_counter() - t)
        if r.returncode != 0:
            return dict(error=r.stderr[-1500:])
    return dict(times_s=ts, median_s=statistics.median(ts), load=loads)


def side(repo: Path, runs: int, engine: Path, out_dir: Path) -> dict:
    res = {}
    with tempfile.TemporaryDirectory(prefix="bench_grid_") as tmp:
        cache = Path(tmp)
        # Fresh: an empty numba cache (a new machine); then warm, the cache now filled.
        scene_out = str(out_dir / f"scene_{repo.name}.vdb")
        res["scene_cli_fresh"] = whole(repo, ["convert", "samples/scene.toml", "-o", scene_out], 1, cache)
        res["scene_cli_warm"] = whole(repo, ["convert", "samples/scene.toml", "-o", scene_out], runs, cache)
        res["implicit_in_process"] = in_process(repo, "implicit", runs, cache, engine)
        if engine.exists():
            scan_out = str(out_dir / f"engine_{repo.name}.vdb")
            res["scan_cli_first"] = whole(repo, ["convert", str(engine), "-o", scan_out], 1, cache)
            res["scan_cli_warm"] = whole(repo, ["convert", str(engine), "-o", scan_out], runs, cache)
            res["scan_in_process"] = in_process(repo, "scan", runs, cache, engine)
    return res


def chart(result: dict, out: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    keys = [("scene_cli_fresh", "scene CLI fresh"), ("scene_cli_warm", "scene CLI warm"),
            ("implicit_in_process", "scene kernel"), ("scan_cli_warm", "engine CLI warm"),
            ("scan_in_process", "engine kernel")]
    fig, ax = plt.subplots(figsize=(9, 4))
    for j, name in enumerate(("before", "after")):
        vals = [result[name].get(k, {}).get("median_s", float("nan")) for k, _ in keys]
        ax.bar([i + 0.4 * j for i in range(len(keys))], vals, 0.4, label=f"{name} ({result['repos'][name]})")
    ax.set_xticks([i + 0.2 for i in range(len(keys))])
    ax.set_xticklabels([lbl for _, lbl in keys], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("seconds (median, log)")
    ax.legend(fontsize=8)
    ax.set_title(f"implicit + scan kernels: numba vs C++ (2 shared cores, load {result['load_avg_end'][0]:.1f})")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, default=Path("/work/main"))
    ap.add_argument("--after", type=Path, default=REPO)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    found = sorted((DATA / "scans").glob("**/engine.nii.gz"))
    engine = found[0] if found else DATA / "scans/engine.nii.gz"
    result = dict(machine=dict(python=platform.python_version(), cpus=os.cpu_count()),
                  repos=dict(before=str(args.before), after=str(args.after)), load_avg_start=list(os.getloadavg()))
    with tempfile.TemporaryDirectory(prefix="bench_grid_out_") as out_dir:
        for name, repo in (("before", args.before), ("after", args.after)):
            result[name] = side(repo.resolve(), args.runs, engine, Path(out_dir))
            print(name, json.dumps(result[name], indent=1), flush=True)
    result["load_avg_end"] = list(os.getloadavg())
    (RESULTS / "grid_kernels.json").write_text(json.dumps(result, indent=2))
    chart(result, RESULTS / "grid_kernels.png")
    print(f"wrote {RESULTS / 'grid_kernels.json'} and grid_kernels.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
