"""Mesh conversion as a user runs it: whole-process ``distmap convert`` against
``vdb_tool -mesh2ls``, at 256, 512 and 1024 voxels across.

Both tools are timed from outside by ``farm-bench`` (start-up, reading the mesh and
writing the ``.vdb`` included), in turns (A B A B ...), and the median of the pair
ratios is reported. ``--baseline PYTHON`` adds a third column: the same ``distmap
convert`` run by another checkout's interpreter (e.g. ``/work/main/.venv/bin/python``,
the numba kernels), paired against ``vdb_tool`` the same way, so before and after are
each measured against the same yardstick.

Meshes of 20k-100k triangles: the Stanford bunny (shared/data) and two meshes that
are not in shared/data, written here to ``--cache``: a trimesh icosphere of 81,920
triangles and a (3, 7) torus knot of 48,000 triangles. distmap uses its default sign
(``auto``); OpenVDB its flood fill, half-width 3 voxels each.

Run: ``python bench/bench_mesh_process.py [--sizes 256 512 1024] [--runs 3]``; writes
``bench/results/mesh_process.json`` and ``bench/results/mesh_process.png``. Machine
load (``os.getloadavg``) is recorded before and after each cell: on a shared machine
quote it beside every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"


def _meshes(cache: Path) -> dict[str, Path]:
    import trimesh

    cache.mkdir(parents=True, exist_ok=True)
    out = {"bunny": DATA / "meshes/classic/stanford_bunny.obj"}
    ico = cache / "icosphere6.obj"
    if not ico.exists():
        trimesh.creation.icosphere(subdivisions=6).export(ico)
    out["icosphere"] = ico
    knot = cache / "torus_knot.obj"
    if not knot.exists():
        t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
        p, q = 3, 7
        r = np.cos(q * t) + 2.0
        path = np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], 1)
        # A tube of 60 sides around the closed curve: 400 x 60 x 2 = 48,000 triangles.
        tan = np.roll(path, -1, 0) - np.roll(path, 1, 0)
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        nrm = np.cross(tan, [0.0, 0.0, 1.0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        bin_ = np.cross(tan, nrm)
        a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
        v = (path[:, None] + 0.4 * (np.cos(a)[None, :, None] * nrm[:, None] + np.sin(a)[None, :, None] * bin_[:, None]))
        i, j = np.meshgrid(np.arange(400), np.arange(60), indexing="ij")
        k00 = i * 60 + j
        k10 = ((i + 1) % 400) * 60 + j
        k01 = i * 60 + (j + 1) % 60
        k11 = ((i + 1) % 400) * 60 + (j + 1) % 60
        f = np.concatenate([np.stack([k00, k10, k11], -1).reshape(-1, 3), np.stack([k00, k11, k01], -1).reshape(-1, 3)])
        m = trimesh.Trimesh(v.reshape(-1, 3), f, process=False)
        if m.volume < 0:
            m.invert()
        m.export(knot)
    out["torus_knot"] = knot
    return out


def _farm(a: list[str], b: str, runs: int, timeout: int, warmup: int = 1) -> dict:
    cmd = ["farm-bench", "-n", str(runs), "--warmup", str(warmup), "--timeout", str(timeout), "--vs", b, "--", *a]
    text = subprocess.run(cmd, capture_output=True, text=True, check=False).stdout
    res = {"command": a, "vs": b, "report": text}
    # farm-bench prints min / median / max per figure; keep the medians we quote.
    for key, label in (("a_wall_median", "A wall s"), ("b_wall_median", "B wall s"), ("a_cpu_median", "A cpu s"),
                       ("ratio_median", "A/B wall")):
        m = re.search(rf"^{re.escape(label)}\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)", text, re.M)
        if m:
            res[key] = float(m.group(2))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--meshes", nargs="+", default=None)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--cells", nargs="+", default=None,
                    help="mesh:n pairs to run instead of every mesh at every size")
    ap.add_argument("--timeout", type=int, default=600)
    ap.add_argument("--baseline", default=None, help="another checkout's python (numba kernels)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/distmap_bench_cache"))
    ap.add_argument("--out", type=Path, default=RESULTS / "mesh_process.json")
    args = ap.parse_args()
    meshes = _meshes(args.cache)
    names = args.meshes or list(meshes)
    tmp = args.cache / "out"
    tmp.mkdir(parents=True, exist_ok=True)
    rows = []
    cells = [(c.split(":")[0], int(c.split(":")[1])) for c in args.cells] if args.cells else \
        [(name, n) for name in names for n in args.sizes]
    for name, n in cells:
        path = meshes[name]
        if True:
            vdb = f"sh -c 'exec vdb_tool -read {path} -mesh2ls dim={n} width=3 -write {tmp}/vdb_tool.vdb >/dev/null 2>&1'"
            row = {"mesh": name, "path": str(path), "n": n, "load_before": os.getloadavg()}
            for label, py in (("after", sys.executable), ("before", args.baseline)):
                if py is None:
                    continue
                a = [py, "-m", "distmap", "convert", str(path), "-o", f"{tmp}/{label}.vdb", "--resolution", str(n)]
                row[label] = _farm(a, vdb, args.runs, args.timeout, args.warmup)
                print(f"{name:10s} n={n:5d} {label:6s} distmap {row[label].get('a_wall_median')} s  "
                      f"vdb_tool {row[label].get('b_wall_median')} s  ratio {row[label].get('ratio_median')}  "
                      f"load {os.getloadavg()[0]:.1f}", flush=True)
            row["load_after"] = os.getloadavg()
            rows.append(row)
            _write(args, rows)  # after every cell: an interrupted run keeps what it measured
    _write(args, rows)
    _chart(args, rows, names)
    return 0


def _write(args, rows) -> None:
    doc = {"bench": "mesh_process", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "host": platform.node(), "cpus": os.cpu_count(), "python": sys.version.split()[0],
           "after_python": sys.executable, "before_python": args.baseline, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))


def _chart(args, rows, names) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for label, style in (("after", "-o"), ("before", "--s")):
            for name in names:
                pts = [(r["n"], r[label].get("ratio_median")) for r in rows if r["mesh"] == name and label in r]
                pts = [p for p in pts if p[1] is not None]
                if pts:
                    ax.plot(*zip(*pts), style, label=f"{name} ({label})")
        ax.axhline(0.8, color="k", lw=0.8, ls=":", label="acceptance 0.8x")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("voxels across")
        ax.set_ylabel("distmap / vdb_tool -mesh2ls, whole process (median of pairs)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.out.with_suffix(".png"), dpi=120)
    except ImportError:
        pass


if __name__ == "__main__":
    raise SystemExit(main())
