"""Memory scaling of implicit-shape conversion, distmap beside OpenVDB.

A sphere of radius 1 is converted at voxel size 1/N for N = 125, 250, 500, 1000 (add
2000 with ``--max 2000``): N = 1000 is a bounding box of about 2000^3 voxels, which
must convert within 4 GB peak RSS. A narrow band grows with the surface, so each
doubling of N should multiply active voxels and peak memory by about 4, not 8.

Each conversion runs in its own subprocess so its peak RSS (``ru_maxrss``) is its
own; the parent also reads ``RUSAGE_CHILDREN`` as a cross-check. The peer is
OpenVDB's ``createLevelSetSphere`` through Debian's pyopenvdb (``/usr/bin/python3``),
when present. Wall and CPU seconds are both recorded: on a shared machine the CPU
time is the steadier of the two. "Net" memory subtracts the peak of a tiny run of the same tool (the
interpreter, numpy, numba's compiled kernels).

Run::

    .venv/bin/python bench/bench_memory.py            # N = 125 .. 1000
    .venv/bin/python bench/bench_memory.py --max 2000

Writes ``bench/results/memory.json`` and ``bench/results/memory.png``; prints ratios.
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

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
SYSTEM_PYTHON = "/usr/bin/python3"
LIMIT_BYTES = 4 * 10**9

DISTMAP_CHILD = r"""
import json, resource, sys, time
n = int(sys.argv[1])
from distmap.converters.implicit import Sphere, implicit_to_sdf
implicit_to_sdf(Sphere(1.0), voxel_size=0.25)  # load numba's cached kernels first
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
t, c = time.perf_counter(), cpu()
g = implicit_to_sdf(Sphere(1.0), voxel_size=1.0 / n, half_width=3.0)
dt, dc = time.perf_counter() - t, cpu() - c
print(json.dumps(dict(
    n=n, active_voxels=int(g.active_voxels), leaves=g.leaf_count, tiles=g.tile_count,
    grid_bytes=g.nbytes, seconds=dt, cpu_seconds=dc,
    peak_rss_kb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
)))
"""

OPENVDB_CHILD = r"""
import json, resource, sys, time
n = int(sys.argv[1])
import pyopenvdb as vdb
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
t, c = time.perf_counter(), cpu()
g = vdb.createLevelSetSphere(radius=1.0, center=(0.0, 0.0, 0.0), voxelSize=1.0 / n, halfWidth=3.0)
dt, dc = time.perf_counter() - t, cpu() - c
print(json.dumps(dict(
    n=n, active_voxels=int(g.activeVoxelCount()), leaves=int(g.leafCount()), grid_bytes=int(g.memUsage()),
    seconds=dt, cpu_seconds=dc, peak_rss_kb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
)))
"""


def run_child(python: str, code: str, n: int, env=None) -> dict:
    """Run one conversion in a fresh process; its JSON line plus the parent's view."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    out = subprocess.run([python, "-c", code, str(n)], capture_output=True, text=True, env=env, cwd=REPO)
    wall = time.perf_counter() - t
    if out.returncode != 0:
        raise RuntimeError(f"{python} n={n} failed:\n{out.stderr[-2000:]}")
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["wall_seconds"] = wall
    # RUSAGE_CHILDREN is the maximum over all children so far: a lower bound here.
    rec["children_max_rss_kb"] = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    return rec


def have_pyopenvdb() -> bool:
    if not Path(SYSTEM_PYTHON).exists():
        return False
    return subprocess.run([SYSTEM_PYTHON, "-c", "import pyopenvdb"], capture_output=True).returncode == 0


def ratios(runs: list[dict], key: str) -> list[float]:
    return [b[key] / a[key] if a[key] else float("nan") for a, b in zip(runs, runs[1:], strict=False)]


def chart(result: dict, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for tool, style in (("distmap", "o-"), ("openvdb", "s--")):
        runs = result["tools"].get(tool)
        if not runs:
            continue
        ns = [r["n"] for r in runs]
        axes[0].loglog(ns, [r["active_voxels"] for r in runs], style, label=tool)
        axes[1].loglog(ns, [r["peak_mb"] for r in runs], style, label=f"{tool} peak")
        axes[1].loglog(ns, [max(r["net_peak_mb"], 1e-3) for r in runs], style, alpha=0.4, label=f"{tool} net")
    ns = [r["n"] for r in result["tools"]["distmap"]]
    a0 = result["tools"]["distmap"][0]
    axes[0].loglog(ns, [a0["active_voxels"] * (n / ns[0]) ** 2 for n in ns], ":", color="grey", label="slope 2")
    axes[0].loglog(ns, [a0["active_voxels"] * (n / ns[0]) ** 3 for n in ns], ":", color="red", label="slope 3")
    axes[1].axhline(LIMIT_BYTES / 1e6, color="red", lw=0.8, label="4 GB")
    axes[0].set(xlabel="N (voxel size = radius / N)", ylabel="active voxels", title="Active voxels")
    axes[1].set(xlabel="N (voxel size = radius / N)", ylabel="MB", title="Peak RSS (net: minus a tiny run)")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--max", type=int, default=1000, help="largest N (powers of two times 125)")
    ap.add_argument("--no-openvdb", action="store_true", help="skip the OpenVDB peer")
    args = ap.parse_args(argv)
    ns = [125]
    while ns[-1] * 2 <= args.max:
        ns.append(ns[-1] * 2)
    venv_python = sys.executable
    env = dict(os.environ)
    tools = {"distmap": (venv_python, DISTMAP_CHILD)}
    if not args.no_openvdb and have_pyopenvdb():
        tools["openvdb"] = (SYSTEM_PYTHON, OPENVDB_CHILD)
    result = {
        "benchmark": "memory scaling of a sphere level set, radius 1, voxel size 1/N, half width 3",
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "limit_bytes": LIMIT_BYTES,
        "tools": {},
        "ratios": {},
    }
    for tool, (python, code) in tools.items():
        # A tiny run first: warms numba's cache and gives the fixed cost to subtract.
        run_child(python, code, 16, env)
        base = run_child(python, code, 16, env)
        runs = []
        for n in ns:
            rec = run_child(python, code, n, env)
            rec["net_peak_mb"] = (rec["peak_rss_kb"] - base["peak_rss_kb"]) / 1024
            rec["peak_mb"] = rec["peak_rss_kb"] / 1024
            runs.append(rec)
            print(
                f"{tool:8s} N={n:5d}  active {rec['active_voxels']:>11,d}  leaves {rec['leaves']:>9,d}  "
                f"peak {rec['peak_mb']:8.1f} MB (net {rec['net_peak_mb']:8.1f})  {rec['seconds']:7.2f} s "
                f"({rec['cpu_seconds']:.2f} s CPU)",
                flush=True,
            )
        result["tools"][tool] = runs
        result["tools"][tool + "_baseline"] = base
        result["ratios"][tool] = {
            "active_voxels_per_doubling": ratios(runs, "active_voxels"),
            "net_peak_per_doubling": ratios(runs, "net_peak_mb"),
            "seconds_per_doubling": ratios(runs, "seconds"),
            "cpu_seconds_per_doubling": ratios(runs, "cpu_seconds"),
        }
    d = result["tools"]["distmap"]
    biggest = max(d, key=lambda r: r["n"])
    result["within_limit"] = {"n": biggest["n"], "peak_bytes": biggest["peak_rss_kb"] * 1024,
                              "ok": biggest["peak_rss_kb"] * 1024 <= LIMIT_BYTES}
    if "openvdb" in result["tools"]:
        o = {r["n"]: r for r in result["tools"]["openvdb"]}
        result["ratios"]["distmap_over_openvdb"] = {
            str(r["n"]): {
                "active_voxels": r["active_voxels"] / o[r["n"]]["active_voxels"],
                "net_peak": r["net_peak_mb"] / max(o[r["n"]]["net_peak_mb"], 1e-9),
                "seconds": r["seconds"] / max(o[r["n"]]["seconds"], 1e-9),
                "cpu_seconds": r["cpu_seconds"] / max(o[r["n"]]["cpu_seconds"], 1e-9),
            }
            for r in d if r["n"] in o
        }
    RESULTS.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS / "memory.json.tmp"
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, RESULTS / "memory.json")
    drew = chart(result, RESULTS / "memory.png")
    print()
    for tool, r in result["ratios"].items():
        if tool == "distmap_over_openvdb":
            continue
        fmt = lambda xs: ", ".join(f"{x:.2f}" for x in xs)  # noqa: E731
        print(f"{tool}: per doubling of N, active voxels x[{fmt(r['active_voxels_per_doubling'])}], "
              f"net peak x[{fmt(r['net_peak_per_doubling'])}], time x[{fmt(r['seconds_per_doubling'])}]")
    for n, r in result.get("ratios", {}).get("distmap_over_openvdb", {}).items():
        print(f"N={n}: distmap/OpenVDB active voxels {r['active_voxels']:.4f}, net peak {r['net_peak']:.2f}, "
              f"time {r['seconds']:.2f} (CPU {r['cpu_seconds']:.2f}; distmap uses both cores, OpenVDB's sphere one)")
    w = result["within_limit"]
    print(f"N={w['n']}: peak {w['peak_bytes'] / 1e9:.2f} GB, {'within' if w['ok'] else 'OVER'} the 4 GB limit")
    print(f"wrote {RESULTS / 'memory.json'}" + (f" and {RESULTS / 'memory.png'}" if drew else " (no matplotlib: no chart)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
