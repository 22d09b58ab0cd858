"""Benchmark: the fixed cost of ``distmap info``, ``fog``, ``clip`` and ``segment``, whole
process, this checkout against a baseline checkout and OpenVDB's tools (issues 16 and 19).

Each round runs, one after the other, ``python -c "import numpy"`` (the floor any
Python + numpy command pays), the baseline checkout's command, this checkout's command
and the OpenVDB command (``vdb_print``, ``vdb_tool -ls2fog|-clip|-segment``) on the same
input, so all four see the same machine load; the medians over ``--runs`` rounds (after
one warm-up round) and the medians of the per-round ratios are kept. Each child is
reaped with ``os.wait4`` (``bench/_process.py``): wall seconds from a monotonic clock,
CPU seconds (user + system) from the kernel. Each checkout writes its bytecode to a
``PYTHONPYCACHEPREFIX`` of its own (filled by the warm-up), as an installed package
runs, so the baseline tree is only read.

Inputs (written once to ``--work``):

* ``two``: two spheres united by ``vdb_tool -union`` (radii 1 and 0.8, centres 0.9
  apart, voxel 0.02; 235k active voxels), issue 19's CSG case;
* ``bunny512``: the Stanford bunny by ``distmap convert --resolution 512 --half-width 3``
  (3.7M active voxels), written by this checkout.

``clip`` is the ``--cut openvdb`` form (what ``vdb_tool -clip`` does) on the lower half
of the grid's box. Writes ``bench/results/fixed_cost.json`` (with ``uptime`` before and
after) and ``bench/results/fixed_cost.png``.

Run: ``.venv/bin/python bench/bench_fixed_cost.py --baseline /work/main [--runs 7] [--cases two]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
BUNNY = REPO.parent / "shared" / "data" / "meshes" / "classic" / "stanford_bunny.obj"
sys.path.insert(0, str(HERE))
import _process  # noqa: E402


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _inputs(work: Path, cases) -> dict[str, Path]:
    work.mkdir(parents=True, exist_ok=True)
    out = {}
    if "two" in cases:
        p = work / "two.vdb"
        if not p.exists():
            subprocess.run(["vdb_tool", "-sphere", "voxel=0.02", "radius=1", "-sphere", "voxel=0.02", "radius=0.8",
                            "center=(0.9,0,0)", "-union", "-write", p.name], cwd=work, check=True,
                           capture_output=True)
        out["two"] = p
    if "bunny512" in cases:
        p = work / "bunny512.vdb"
        if not p.exists():
            subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-m", "distmap", "convert", str(BUNNY), "-o",
                            str(p), "--resolution", "512", "--half-width", "3", "-q"], check=True)
        out["bunny512"] = p
    return out


def _lower_half(path: Path) -> tuple[float, ...]:
    """A world box holding the lower half (in z) of the grid's active box (as bench_levelset_fog)."""
    from distmap.converters.dispatch import read_path

    lo, hi = read_path(path).grids[0].bbox_world
    mid = 0.5 * (lo[2] + hi[2])
    return (*(lo - 1.0), hi[0] + 1.0, hi[1] + 1.0, mid)


def _ops(src: Path, work: Path) -> dict[str, tuple[list[str], list[str]]]:
    """op -> (distmap arguments, OpenVDB command)."""
    box = _lower_half(src)
    vbox = "bbox=({},{},{}),({},{},{})".format(*box)
    return {
        "info": (["info", src.name], ["vdb_print", src.name]),
        "fog": (["fog", src.name, "-o", "d_fog.vdb", "--overwrite", "-q"],
                ["vdb_tool", "-read", src.name, "-ls2fog", "-write", "v_fog.vdb"]),
        "clip": (["clip", src.name, "--bbox", *map(str, box), "--cut", "openvdb", "-o", "d_clip.vdb", "--overwrite",
                  "-q"], ["vdb_tool", "-read", src.name, "-clip", vbox, "-write", "v_clip.vdb"]),
        "segment": (["segment", src.name, "-o", "d_seg.vdb", "--overwrite", "-q"],
                    ["vdb_tool", "-read", src.name, "-segment", "-write", "v_seg.vdb"]),
    }


def _stats(runs: list[tuple[float, float]]) -> dict:
    w = np.array([r[0] for r in runs])
    c = np.array([r[1] for r in runs])
    return {"wall_s": float(np.median(w)), "wall_min_s": float(w.min()), "wall_max_s": float(w.max()),
            "cpu_s": float(np.median(c))}


def _chart(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    names = [n for n in ("baseline", "this") if n in report["checkouts"]]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(8, 1.0 * len(rows)), 4.4))
    w = 0.8 / (len(names) + 1)
    for i, n in enumerate(names):
        ax.bar(x + (i - len(names) / 2) * w, [r[n]["wall_ratio_to_openvdb"] for r in rows], w, label=n)
    ax.bar(x + (len(names) / 2) * w, [r["numpy"]["wall_s"] / r["openvdb"]["wall_s"] for r in rows], w,
           label='python -c "import numpy"', color="#bbbbbb")
    ax.axhline(1.5, color="k", lw=0.8, ls="--")
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_xticks(x, [f"{r['case']}\n{r['op']}" for r in rows], fontsize=8)
    ax.set_ylabel("wall time / OpenVDB tool's (median of rounds)")
    ax.legend(fontsize=8)
    ax.set_title(f"distmap fixed cost, whole process (dashed: 1.5x); {report['uptime_after']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout with a synced .venv (read only)")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--cases", nargs="+", default=["two", "bunny512"], choices=["two", "bunny512"])
    ap.add_argument("--ops", nargs="+", default=["info", "fog", "clip", "segment"],
                    choices=["info", "fog", "clip", "segment"])
    ap.add_argument("--work", type=Path, default=Path("/tmp/distmap_bench_fixed_cost"))
    ap.add_argument("--out", type=Path, default=RESULTS / "fixed_cost.json")
    args = ap.parse_args(argv)
    checkouts = _process.checkouts(REPO, args.baseline)
    inputs = _inputs(args.work, args.cases)
    base_env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    base_env["PYTHONWARNINGS"] = "ignore"
    envs = {n: dict(base_env, PYTHONPYCACHEPREFIX=str(args.work / f"pyc-{n}")) for n in checkouts}
    report = {"benchmark": "fixed_cost", "machine": platform.platform(), "cpus": len(os.sched_getaffinity(0)),
              "python": sys.version.split()[0], "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
              "uptime_before": _uptime(), "runs": args.runs, "checkouts": {k: str(v) for k, v in checkouts.items()},
              "rows": []}
    for case, src in inputs.items():
        from distmap.converters.dispatch import read_path

        g = read_path(src).grids[0]
        for op, (dm, ref) in _ops(src, args.work).items():
            if op not in args.ops:
                continue
            cmds = {"numpy": ([str(REPO / ".venv" / "bin" / "python"), "-c", "import numpy"], envs["this"])}
            for name, root in checkouts.items():
                cmds[name] = ([str(root / ".venv" / "bin" / "python"), "-m", "distmap", *dm], envs[name])
            cmds["openvdb"] = (ref, base_env)
            for cmd, env in cmds.values():  # warm-up: bytecode, page cache
                _process.run_once(cmd, env=env, cwd=args.work)
            runs = {k: [] for k in cmds}
            load0 = os.getloadavg()[0]
            for _ in range(args.runs):
                for k, (cmd, env) in cmds.items():
                    runs[k].append(_process.run_once(cmd, env=env, cwd=args.work))
            row = {"case": case, "op": op, "active_voxels": g.active_voxels, "load_before": load0,
                   "load_after": os.getloadavg()[0], "distmap_args": dm, "openvdb_command": ref}
            for k, rs in runs.items():
                row[k] = _stats(rs)
            ref_w = np.array([r[0] for r in runs["openvdb"]])
            np_w = np.array([r[0] for r in runs["numpy"]])
            for name in checkouts:
                w = np.array([r[0] for r in runs[name]])
                row[name]["wall_ratio_to_openvdb"] = float(np.median(w / ref_w))
                row[name]["wall_over_numpy_s"] = float(np.median(w - np_w))
            if "baseline" in checkouts:
                w = np.array([r[0] for r in runs["this"]])
                b = np.array([r[0] for r in runs["baseline"]])
                row["this_to_baseline_wall_ratio"] = float(np.median(w / b))
            row["numpy_ratio_to_openvdb"] = float(np.median(np_w / ref_w))
            report["rows"].append(row)
            print(f"{case} {op}: " + "  ".join(f"{k} {row[k]['wall_s']:.3f} s" for k in cmds)
                  + "  |  " + "  ".join(f"{n} x{row[n]['wall_ratio_to_openvdb']:.2f}" for n in checkouts)
                  + f"  numpy x{row['numpy_ratio_to_openvdb']:.2f} of OpenVDB (load {load0:.1f})", flush=True)
    report["uptime_after"] = _uptime()
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    _chart(report, args.out.with_suffix(".png"))
    print(f"uptime: {report['uptime_after']}")
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
