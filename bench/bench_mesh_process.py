"""Mesh conversion as a user runs it: whole-process ``distmap convert`` against
``vdb_tool -mesh2ls``, at 256, 512 and 1024 voxels across, with the in-process time
beside it, for this checkout ("after") and another ("before").

Each cell (a mesh at a size) runs the commands in turns, ``--runs`` times after one
warm-up turn: distmap after, vdb_tool, distmap before, vdb_tool, ... so a drift in the
machine's speed hits both sides of each pair alike. Each run is timed from outside
(wall: a monotonic clock around the child; CPU: the child's user + system seconds from
``os.wait4``), and the medians of the runs and of the pair ratios are reported.

Equal work on both sides: half-width 3 voxels (both tools' default), blosc compression
with active-mask compression (OpenVDB's default file compression, and distmap's), the
same mesh file. ``vdb_tool``'s ``dim`` gives a voxel about 1% larger than distmap's
``--resolution`` (it counts the voxels across differently), so it has about 2% fewer
active voxels: both counts and both file sizes are recorded with each cell.

The in-process column is one ``load_mesh`` + ``convert_file`` + ``vdb.write`` in a
process that has imported distmap and done the same conversion once (so no start-up,
no import and no first-call cost): the kernel and Python work alone.

Meshes of 20k-100k triangles: the Stanford bunny (open: 5 holes, winding-number signs
by ``auto``), the armadillo and Nefertiti (watertight), the open face scan (winding
signs) from shared/data, and three written to ``--cache`` that are not in shared/data:
a trimesh icosphere of 81,920 triangles, a (3, 7) torus knot tube of 48,000, a
bumpy sphere (81,920 triangles, radial noise of low order), a bumpy sphere with five
round holes (open: winding signs with hole caps, 80,940 triangles) and three
interpenetrating icospheres in one mesh (self-intersecting: winding signs, 61,440).

Run (one command, from the repository root)::

    .venv/bin/python bench/bench_mesh_process.py --baseline /work/main/.venv/bin/python

``--sizes``, ``--meshes`` and ``--runs`` narrow or widen it (``--runs-at 1024=1`` sets the
runs of one size, ``--meshes-at 1024=bunny,torus_knot`` its meshes; ``--append`` adds rows
to an earlier run's file). Writes ``bench/results/mesh_process.json`` (after every cell) and
``bench/results/mesh_process.png``; the machine's ``uptime`` and load averages go with
every cell: quote them beside every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"
CLASSIC = DATA / "meshes" / "classic"

# The in-process run: warm (one conversion first), then one timed load + convert + write.
_INPROCESS = r"""
import json, sys, time
t0 = time.perf_counter()
from distmap.converters import mesh as M
from distmap.formats import vdb
t_import = time.perf_counter() - t0
path, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
def once():
    w, c = time.perf_counter(), time.process_time()
    gs = M.convert_file(path, resolution=n, half_width=3.0)
    vdb.write(out, gs)
    return time.perf_counter() - w, time.process_time() - c, gs
once()
wall, cpu, gs = once()
g = gs["surface"]
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "import_s": t_import, "active_voxels": int(g.active_voxels),
                  "sign_method": g.metadata.get("sign_method")}))
"""


def _bumpy_sphere(seed: int):
    """An icosphere (6 subdivisions): its unit vertices, the same with bumps, its faces, and
    the generator after the bumps."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=6)
    v = m.vertices
    rng = np.random.default_rng(seed)
    # A sum of a few low-order waves: bumps several voxels high at 512, no self-crossings.
    r = np.ones(len(v))
    for _ in range(6):
        k = rng.normal(size=3) * 4.0
        r += 0.03 * np.sin(v @ k + rng.uniform(0, 2 * np.pi))
    return v, v * r[:, None], m.faces, rng


def _bumpy(path: Path) -> None:
    import trimesh

    _, v, f, _ = _bumpy_sphere(7)
    trimesh.Trimesh(v, f, process=False).export(path)


def _torus_knot(path: Path) -> None:
    import trimesh

    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    p, q = 3, 7
    r = np.cos(q * t) + 2.0
    curve = np.stack([r * np.cos(p * t), r * np.sin(p * t), -np.sin(q * t)], 1)
    # A tube of 60 sides around the closed curve: 400 x 60 x 2 = 48,000 triangles.
    tan = np.roll(curve, -1, 0) - np.roll(curve, 1, 0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    nrm = np.cross(tan, [0.0, 0.0, 1.0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    bin_ = np.cross(tan, nrm)
    a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    v = curve[:, None] + 0.4 * (np.cos(a)[None, :, None] * nrm[:, None] + np.sin(a)[None, :, None] * bin_[:, None])
    i, j = np.meshgrid(np.arange(400), np.arange(60), indexing="ij")
    k00 = i * 60 + j
    k10 = ((i + 1) % 400) * 60 + j
    k01 = i * 60 + (j + 1) % 60
    k11 = ((i + 1) % 400) * 60 + (j + 1) % 60
    f = np.concatenate([np.stack([k00, k10, k11], -1).reshape(-1, 3), np.stack([k00, k11, k01], -1).reshape(-1, 3)])
    m = trimesh.Trimesh(v.reshape(-1, 3), f, process=False)
    if m.volume < 0:
        m.invert()
    m.export(path)


def _holed_sphere(path: Path) -> None:
    """A bumpy sphere (another seed) with five round holes cut out: open, 80,940 triangles,
    winding-number signs with hole caps (as a scan with holes)."""
    import trimesh

    unit, v, f, rng = _bumpy_sphere(11)
    centres = rng.normal(size=(5, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    c = unit[f].mean(axis=1)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    # Holes of 8-20 degrees across (about 10-25 voxels at 512).
    keep = ((c @ centres.T) < np.cos(np.radians(rng.uniform(4, 10, 5)))[None]).all(axis=1)
    trimesh.Trimesh(v, f[keep], process=False).export(path)


def _overlapping_spheres(path: Path) -> None:
    """Three interpenetrating icospheres in one mesh: watertight and oriented, but
    self-intersecting (61,440 triangles), so ``auto`` signs it by winding numbers."""
    import trimesh

    parts = [trimesh.creation.icosphere(subdivisions=5, radius=rad).apply_translation(off)
             for rad, off in ((1.0, (0, 0, 0)), (0.8, (0.9, 0.2, 0.0)), (0.7, (0.1, 0.8, 0.5)))]
    trimesh.util.concatenate(parts).export(path)


def meshes(cache: Path) -> dict[str, Path]:
    """Name -> path of every bench mesh (the generated ones written to ``cache`` once)."""
    import trimesh

    cache.mkdir(parents=True, exist_ok=True)
    out = {
        "bunny": CLASSIC / "stanford_bunny.obj",
        "armadillo": CLASSIC / "armadillo.obj",
        "nefertiti": CLASSIC / "nefertiti.obj",
        "face_scan": DATA / "meshes" / "broken" / "face_open_scan.obj",
    }
    gen = {"icosphere": (cache / "icosphere6.obj", lambda p: trimesh.creation.icosphere(subdivisions=6).export(p)),
           "torus_knot": (cache / "torus_knot.obj", _torus_knot),
           "bumpy_sphere": (cache / "bumpy_sphere.obj", _bumpy),
           "holed_sphere": (cache / "holed_sphere.obj", _holed_sphere),
           "overlapping_spheres": (cache / "overlapping_spheres.obj", _overlapping_spheres)}
    for name, (p, make) in gen.items():
        if not p.exists():
            make(p)
        out[name] = p
    return out


def timed(cmd: list[str]) -> dict:
    """Wall seconds and the child's user + system CPU seconds of one run of ``cmd``."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            cwd="/tmp")
    err = proc.stderr.read()
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{shlex.join(cmd)} exited {proc.returncode}:\n{err.decode(errors='replace')[-2000:]}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_mib": ru.ru_maxrss / 1024}


def _median(xs):
    return float(statistics.median(xs)) if xs else None


def _summary(runs: list[dict], base: list[dict]) -> dict:
    return {"wall_s": _median([r["wall_s"] for r in runs]), "cpu_s": _median([r["cpu_s"] for r in runs]),
            "wall_ratio": _median([a["wall_s"] / b["wall_s"] for a, b in zip(runs, base)]),
            "cpu_ratio": _median([a["cpu_s"] / b["cpu_s"] for a, b in zip(runs, base)]),
            "wall_min_s": min(r["wall_s"] for r in runs), "wall_max_s": max(r["wall_s"] for r in runs),
            "runs": runs}


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def inprocess(python: str, path: Path, n: int, out: Path) -> dict:
    r = subprocess.run([python, "-c", _INPROCESS, str(path), str(n), str(out)], capture_output=True, text=True,
                       cwd="/tmp", check=False)
    if r.returncode != 0:
        raise RuntimeError(f"in-process run failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def cell(name: str, path: Path, n: int, runs: int, pythons: dict[str, str], tmp: Path) -> dict:
    vdb_out = tmp / f"vdb_tool_{n}.vdb"
    vdb_cmd = ["vdb_tool", "-read", str(path), "-mesh2ls", f"dim={n}", "width=3", "-write", str(vdb_out)]
    dm_cmd = {label: [py, "-m", "distmap", "convert", str(path), "-o", str(tmp / f"{label}_{n}.vdb"),
                      "--resolution", str(n), "--half-width", "3"] for label, py in pythons.items()}
    row = {"mesh": name, "path": str(path), "n": n, "uptime_before": _uptime(), "load_before": os.getloadavg(),
           "commands": {"vdb_tool": shlex.join(vdb_cmd), **{k: shlex.join(v) for k, v in dm_cmd.items()}}}
    times: dict[str, list] = {label: [] for label in pythons}
    base: dict[str, list] = {label: [] for label in pythons}
    for r in range(runs + 1):  # the first turn warms the file cache and is not counted
        for label in pythons:
            a = timed(dm_cmd[label])
            b = timed(vdb_cmd)
            if r:
                times[label].append(a)
                base[label].append(b)
    for label in pythons:
        row[label] = _summary(times[label], base[label])
        row[label]["vdb_tool"] = _summary(base[label], base[label])
        row[label]["inprocess"] = inprocess(pythons[label], path, n, tmp / f"{label}_{n}_inproc.vdb")
    # Equal work: active voxels and file sizes of both tools' outputs.
    from distmap.formats import vdb

    row["vdb_tool_active_voxels"] = int(next(iter(vdb.read(vdb_out).values())).active_voxels)
    row["file_bytes"] = {"vdb_tool": vdb_out.stat().st_size,
                         **{label: (tmp / f"{label}_{n}.vdb").stat().st_size for label in pythons}}
    row["uptime_after"] = _uptime()
    row["load_after"] = os.getloadavg()
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--meshes", nargs="+", default=None)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--runs-at", nargs="+", default=[], help="SIZE=RUNS overrides, e.g. 1024=1")
    ap.add_argument("--meshes-at", nargs="+", default=[],
                    help="SIZE=NAME,NAME overrides of the meshes of one size, e.g. 1024=bunny,torus_knot")
    ap.add_argument("--append", action="store_true", help="add the rows to those already in --out")
    ap.add_argument("--baseline", default=None, help="another checkout's python, e.g. /work/main/.venv/bin/python")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/distmap_bench_cache"))
    ap.add_argument("--out", type=Path, default=RESULTS / "mesh_process.json")
    ap.add_argument("--chart-only", action="store_true", help="redraw the chart of --out and stop")
    args = ap.parse_args()
    if args.chart_only:
        chart(json.loads(args.out.read_text()), args.out.with_suffix(".png"))
        return 0
    runs_at = {int(k): int(v) for k, v in (s.split("=") for s in args.runs_at)}
    meshes_at = {int(k): v.split(",") for k, v in (s.split("=") for s in args.meshes_at)}
    paths = meshes(args.cache)
    names = args.meshes or list(paths)
    tmp = args.cache / "out"
    tmp.mkdir(parents=True, exist_ok=True)
    pythons = {"after": sys.executable}
    if args.baseline:
        pythons["before"] = args.baseline
    doc = {"bench": "mesh_process", "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "host": platform.node(), "cpus": os.cpu_count(), "pythons": pythons,
           "commands": [shlex.join([sys.executable, *sys.argv])], "rows": []}
    if args.append and args.out.exists():
        old = json.loads(args.out.read_text())
        doc["started"], doc["rows"] = old["started"], old["rows"]
        doc["commands"] = old.get("commands", []) + doc["commands"]
    for n in args.sizes:
        for name in meshes_at.get(n, names):
            row = cell(name, paths[name], n, runs_at.get(n, args.runs), pythons, tmp)
            doc["rows"].append(row)
            doc["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(doc, indent=1))  # after every cell: an interrupted run keeps it
            print(f"{name:12s} n={n:5d} " + "  ".join(
                f"{label}: {row[label]['wall_s']:.2f} s / cpu {row[label]['cpu_s']:.2f} s, "
                f"x{row[label]['wall_ratio']:.2f} wall x{row[label]['cpu_ratio']:.2f} cpu of vdb_tool "
                f"({row[label]['vdb_tool']['wall_s']:.2f} s), in-process {row[label]['inprocess']['wall_s']:.2f} s"
                for label in pythons) + f"  [{row['uptime_after']}]", flush=True)
    chart(doc, args.out.with_suffix(".png"))
    return 0


def chart(doc: dict, png: Path) -> None:
    """Wall ratio to vdb_tool by size (left), then wall and CPU seconds at 512, before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["rows"]
    labels = [k for k in ("after", "before") if k in doc["pythons"]]
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(17, 4.8))
    names = list(dict.fromkeys(r["mesh"] for r in rows))
    colours = dict(zip(names, plt.cm.tab10.colors))
    for label, style in zip(labels, ("-o", "--s")):
        for name in names:
            pts = sorted((r["n"], r[label]["wall_ratio"]) for r in rows if r["mesh"] == name)
            if pts:
                ax.plot(*zip(*pts), style, color=colours[name], label=f"{name} ({label})", ms=4)
    ax.axhline(0.8, color="k", lw=0.8, ls=":", label="acceptance 0.8x")
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("voxels across")
    ax.set_ylabel("distmap / vdb_tool -mesh2ls, whole-process wall (median of pairs)")
    ax.legend(fontsize=6, ncol=2)
    at = [r for r in rows if r["n"] == 512] or rows
    x = np.arange(len(at))
    w = 0.8 / (2 * len(labels) + 1)
    for axis, key, what in ((bx, "wall_s", "wall"), (cx, "cpu_s", "CPU (user + system)")):
        k = 0
        for label in labels:
            axis.bar(x + k * w, [r[label][key] for r in at], w, label=f"distmap {label}, whole process")
            k += 1
            axis.bar(x + k * w, [r[label]["inprocess"][key] for r in at], w, label=f"distmap {label}, in-process")
            k += 1
        axis.bar(x + k * w, [r[labels[0]]["vdb_tool"][key] for r in at], w, color="k", label="vdb_tool -mesh2ls")
        axis.set_xticks(x + k * w / 2, [r["mesh"] for r in at], rotation=20, fontsize=7)
        axis.set_ylabel(f"{what} seconds at {at[0]['n']} voxels across (medians)")
        axis.legend(fontsize=6)
    fig.suptitle(f"{doc['host']}, {doc['cpus']} cores, {doc['started']} - {doc.get('finished', '')}; "
                 f"load {rows[0]['uptime_before'].split('load average:')[-1].strip()} at the start", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)


if __name__ == "__main__":
    raise SystemExit(main())
