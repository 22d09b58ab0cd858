"""Resample, levels of detail and filters: distmap against vdb_tool, whole process and error.

Two inputs: an exact sphere (radius 1, voxel 0.02, the analytic truth known) and a CT head
(``scans/headsq_quarter``, converted by ``distmap convert --iso 500``, the skin surface).
For each operation both tools run on the same ``.vdb`` file, timed as whole processes
(``bench/_process.py``) in pairs (distmap, vdb_tool, distmap, ...; medians), then both outputs are
read back and measured the same way:

* ``resample`` by factors 0.5, 1.7 and 3 (vdb_tool ``-resample`` onto a target grid of the
  new transform): sphere, ``|value - analytic distance|`` over the active voxels in output
  voxels (max, RMS); both inputs, the distance from the output's zero set to the input's
  (``|phi_in|`` at output zero-set points), in output voxels;
* ``lod`` with 4 levels (vdb_tool ``-multires levels=4``, whose levels are 1..4 of a 2x
  sequence: compared level by level at the same voxel size): the same errors per level;
* ``filter`` mean, gaussian, median (width 1, one pass; vdb_tool ``-mean -gauss -median
  size=1``): how far the zero set moved (max, RMS, voxels), both tools, and how far apart
  the two results' zero sets are.

Run: ``.venv/bin/python bench/bench_levelset_resample.py [--runs N]``. The machine is
shared: the JSON records ``uptime`` before and after, and CPU time beside wall time.
Writes ``bench/results/levelset_resample.json`` and ``levelset_resample.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
DATA = REPO.parent / "shared" / "data"
PY = sys.executable

sys.path.insert(0, str(HERE))
import _process  # noqa: E402
from distmap.converters.dispatch import read_path, write_path  # noqa: E402
from distmap.formats.grid import Grid, GridSet  # noqa: E402
from distmap.levelset.filter import zero_set_samples  # noqa: E402
from distmap.levelset.resample import scaled_transform  # noqa: E402

def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def paired(ours: list[str], theirs: list[str], *, runs: int) -> dict:
    """Median whole-process wall and cpu seconds of both commands, run in turn."""
    r = _process.paired(ours, theirs, runs=runs, warmup=1)
    return {"distmap_wall_s": r["a"]["wall_s"], "distmap_cpu_s": r["a"]["cpu_s"],
            "vdb_tool_wall_s": r["b"]["wall_s"], "vdb_tool_cpu_s": r["b"]["cpu_s"],
            "wall_ratio": r["wall_ratio"], "distmap": shlex.join(ours), "vdb_tool": shlex.join(theirs)}


def stats(d: np.ndarray) -> dict:
    d = np.abs(np.asarray(d, dtype=np.float64))
    return {"max": float(d.max()), "rms": float(np.sqrt(np.mean(d * d)))} if d.size else {"max": None, "rms": None}


def sphere_error(g: Grid) -> dict:
    ijk, v = g.active_ijk()
    r = np.linalg.norm(g.transform.index_to_world(ijk.astype(np.float64)), axis=1)
    return stats((v - (r - 1.0)) / g.voxel_size)


def surface_distance(g: Grid, ref: Grid) -> dict:
    """|phi_ref| at points of g's zero set, in g's voxels (ref holds distances near its surface)."""
    p = zero_set_samples(g, samples=50_000)
    return stats(ref.sample_trilinear(p) / g.voxel_size)


def errors(g: Grid, src: Grid, analytic: bool) -> dict:
    e = {"to_input_zero_set_voxels": surface_distance(g, src), "active_voxels": g.active_voxels}
    if analytic:
        e["to_analytic_voxels"] = sphere_error(g)
    return e


def distmap(*args) -> list[str]:
    return [PY, "-m", "distmap", *map(str, args), "-q", "--overwrite"]


def make_inputs(tmp: Path) -> dict[str, Path]:
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import dense_sphere_grid

    sphere = tmp / "sphere.vdb"
    write_path(sphere, GridSet([dense_sphere_grid(radius=1.0, voxel_size=0.02, half_width=3.0)]))
    ct = tmp / "ct.vdb"
    subprocess.run([PY, "-m", "distmap", "convert", str(DATA / "scans/headsq_quarter/quarter.nhdr"),
                    "--iso", "500", "-o", str(ct), "-q"], check=True)
    # vdb_tool reads one grid: keep the surface only.
    write_path(ct, GridSet([read_path(ct).surface]))
    return {"sphere": sphere, "ct_head": ct}


def bench_case(name: str, path: Path, tmp: Path, runs: int) -> dict:
    src = read_path(path).surface
    analytic = name == "sphere"
    h = src.voxel_size
    out: dict = {"input": {"voxel_size": h, "active_voxels": src.active_voxels, "file": path.name}}
    rows = out["resample"] = {}
    for f in (0.5, 1.7, 3.0):
        tgt = tmp / f"{name}_target_{f}.vdb"
        t = scaled_transform(src.transform, h * f)
        bg = src.half_width * h * f  # the target's background sets vdb_tool's band: the same 3 voxels
        write_path(tgt, GridSet([Grid(np.zeros((1, 3), int), np.full((1, 8, 8, 8), bg, np.float32), transform=t,
                                      background=bg, name="target")]))
        ours, theirs = tmp / f"{name}_rs_{f}.vdb", tmp / f"{name}_rs_{f}_vdb.vdb"
        row = paired(distmap("resample", path, "--voxel-size", repr(h * f), "-o", ours),
                     ["vdb_tool", "-quiet", "-read", str(tgt), "-read", str(path), "-resample", "vdb=0,1",
                      "-write", str(theirs)], runs=runs)
        row["distmap_error"] = errors(read_path(ours).surface, src, analytic)
        row["vdb_tool_error"] = errors(read_path(theirs).grids[-1], src, analytic)
        rows[str(f)] = row
        print(name, "resample", f, json.dumps({k: row[k] for k in ("distmap_wall_s", "vdb_tool_wall_s")}), flush=True)

    ours, theirs = tmp / f"{name}_lod.vdb", tmp / f"{name}_lod_vdb.vdb"
    row = paired(distmap("lod", path, "--levels", 5, "-o", ours),
                 ["vdb_tool", "-quiet", "-read", str(path), "-multires", "levels=4", "-write", str(theirs)],
                 runs=runs)
    mine = read_path(ours)
    theirs_g = {round(g.voxel_size / h): g for g in read_path(theirs).grids}
    row["levels"] = []
    for k in range(1, 5):
        g = mine[f"surface_lod{k}"]
        lvl = {"level": k, "voxel_size": g.voxel_size, "distmap_error": errors(g, src, analytic)}
        if 2**k in theirs_g:
            lvl["vdb_tool_error"] = errors(theirs_g[2**k], src, analytic)
        row["levels"].append(lvl)
    row["note"] = "distmap builds 5 levels (0..4), vdb_tool -multires levels=4 the 4 coarse ones"
    out["lod"] = row
    print(name, "lod", json.dumps({k: row[k] for k in ("distmap_wall_s", "vdb_tool_wall_s")}), flush=True)

    rows = out["filter"] = {}
    for mode, flag in (("mean", "-mean"), ("gaussian", "-gauss"), ("median", "-median")):
        ours, theirs = tmp / f"{name}_{mode}.vdb", tmp / f"{name}_{mode}_vdb.vdb"
        row = paired(distmap("filter", path, "--mode", mode, "--width", 1, "--iterations", 1, "-o", ours),
                     ["vdb_tool", "-quiet", "-read", str(path), flag, "size=1", "iter=1", "-write", str(theirs)],
                     runs=runs)
        a, b = read_path(ours).surface, read_path(theirs).grids[-1]
        row["distmap_moved_voxels"] = surface_distance(src, a)
        row["vdb_tool_moved_voxels"] = surface_distance(src, b)
        row["distmap_vs_vdb_tool_voxels"] = surface_distance(b, a)
        rows[mode] = row
        print(name, "filter", mode, json.dumps({k: row[k] for k in ("distmap_wall_s", "vdb_tool_wall_s")}),
              flush=True)
    return out


def chart(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    labels, ours, theirs = [], [], []
    for case, r in report["cases"].items():
        for f, row in r["resample"].items():
            labels.append(f"{case}\nresample {f}")
            ours.append(row["distmap_wall_s"])
            theirs.append(row["vdb_tool_wall_s"])
        labels.append(f"{case}\nlod")
        ours.append(r["lod"]["distmap_wall_s"])
        theirs.append(r["lod"]["vdb_tool_wall_s"])
        for m, row in r["filter"].items():
            labels.append(f"{case}\n{m}")
            ours.append(row["distmap_wall_s"])
            theirs.append(row["vdb_tool_wall_s"])
    x = np.arange(len(labels))
    axes[0].bar(x - 0.2, ours, 0.4, label="distmap")
    axes[0].bar(x + 0.2, theirs, 0.4, label="vdb_tool")
    axes[0].set_xticks(x, labels, fontsize=6, rotation=60)
    axes[0].set_ylabel("whole-process wall s (median)")
    axes[0].set_title(f"time (load: {report['uptime_before'].split('load average:')[-1].strip()})", fontsize=9)
    axes[0].legend()
    sph = report["cases"]["sphere"]
    lab, a, b = [], [], []
    for f, row in sph["resample"].items():
        lab.append(f"resample {f}")
        a.append(row["distmap_error"]["to_analytic_voxels"]["max"])
        b.append(row["vdb_tool_error"]["to_analytic_voxels"]["max"])
    for lvl in sph["lod"]["levels"]:
        lab.append(f"lod {lvl['level']}")
        a.append(lvl["distmap_error"]["to_analytic_voxels"]["max"])
        b.append(lvl.get("vdb_tool_error", {}).get("to_analytic_voxels", {}).get("max") or np.nan)
    x = np.arange(len(lab))
    axes[1].bar(x - 0.2, a, 0.4, label="distmap")
    axes[1].bar(x + 0.2, b, 0.4, label="vdb_tool")
    axes[1].set_yscale("log")
    axes[1].set_xticks(x, lab, fontsize=7, rotation=45)
    axes[1].set_ylabel("max |value - analytic distance|, output voxels")
    axes[1].set_title("sphere r=1, voxel 0.02: band error", fontsize=9)
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args(argv)
    report = {"uptime_before": uptime(), "cpus": os.cpu_count(), "runs": args.runs,
              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cases": {}}
    with tempfile.TemporaryDirectory(prefix="bench_ls_resample_") as d:
        tmp = Path(d)
        for name, path in make_inputs(tmp).items():
            report["cases"][name] = bench_case(name, path, tmp, args.runs)
    report["uptime_after"] = uptime()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "levelset_resample.json").write_text(json.dumps(report, indent=2))
    chart(report, RESULTS / "levelset_resample.png")
    print(f"wrote {RESULTS / 'levelset_resample.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
