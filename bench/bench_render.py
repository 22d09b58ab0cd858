"""Benchmark: distmap's reference renderer against OpenVDB's ``vdb_render`` on the same grid.

For each grid, both renderers get the same ``.vdb`` file, the same image size and the
same perspective camera (eye, look-at point, up vector and field of view from
:func:`distmap.render.camera.frame_bbox`):

* **vdb_render** (Debian's OpenVDB 10 tools), ``-shader diffuse`` (one headlight dot
  product per hit), ``-cpus`` set to the cores used by distmap. Its own ``-v`` line
  "ray-tracing surface ... completed in T sec" is the render time (file reading and
  PNG writing excluded); user + system CPU seconds of the whole process are recorded
  too.
* **distmap** ``render_grid(..., mode="surface", normals=...)``: sphere tracing,
  CD2 / CD4 / B-spline normals and two-light Blinn-Phong shading, after a warm-up
  render so loading the kernels is not counted. Wall time of the call and process CPU
  seconds.

Each round renders distmap and then vdb_render, so both see the same machine load;
the best of ``--repeats`` rounds is kept. The silhouettes are compared (intersection
over union of the hit masks) to check that both see the same picture. Results go to
``bench/results/render.json``, a bar chart ``bench/results/render.png`` and the two
images side by side ``bench/results/render_<grid>.png``; the ratios are printed (the
goal is a 512x512 Phong render no slower than vdb_render's diffuse render, ratio <= 1).

Run: ``.venv/bin/python bench/bench_render.py [--size 512] [--repeats 3] [--quick]``

**Whole process** (``--process``, issue 16's render rows): ``distmap render BUNNY.vdb -o
x.png --size N`` against ``vdb_render BUNNY.vdb v.png -res NxN -shader diffuse`` with the
camera ``distmap render`` picks (:func:`distmap.render.raycast.default_camera`), both
writing an 8-bit RGB PNG of the same size and framing, at 512², 1024² and 2048². The grid
is the Stanford bunny (shared/data) converted by this checkout at 256 voxels across. Each
command is started by this script and reaped with ``os.wait4``, so wall seconds and the
child's own user + system CPU seconds are measured from outside; the commands run in
turns (this, baseline, vdb_render, this, ...) after one warm-up each, and the medians and
the medians of the per-round ratios are kept. Each checkout's bytecode goes to a
``PYTHONPYCACHEPREFIX`` of its own in a temporary folder, written by the warm-up, so
neither pays compilation and the baseline tree is only read. In-process ``render_grid``
time (kernels loaded, best of 3) is measured beside it for each checkout. ``--baseline
DIR`` names another checkout with a synced ``.venv`` (main's code, for "before").
Writes ``bench/results/render_process.json`` (with ``uptime``) and
``render_process.png``.

Run: ``.venv/bin/python bench/bench_render.py --process --baseline /work/main [--runs 7]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from distmap._threads import get_num_threads, set_num_threads
from distmap.converters.implicit import Sphere, Torus, implicit_to_sdf, read_scene
from distmap.formats import vdb
from distmap.render.camera import frame_bbox
from distmap.render.png import write_png
from distmap.render.raycast import render_grid, trace_surface

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE))
import _process  # noqa: E402

TRACE_LINE = re.compile(r"ray-tracing surface.*?completed in ([0-9.]+) sec", re.S)


def grids(quick: bool):
    """(name, Grid) pairs: the sample CSG scene at two voxel sizes, a sphere, a torus."""
    scene = read_scene(REPO / "samples" / "scene.toml")
    out = [("scene_h0.02", implicit_to_sdf(scene.shape, voxel_size=0.02))]
    if not quick:
        out.append(("scene_h0.01", implicit_to_sdf(scene.shape, voxel_size=0.01)))
        out.append(("sphere_r128", implicit_to_sdf(Sphere(radius=1.0), voxel_size=1.0 / 128)))
        out.append(("torus_r40", implicit_to_sdf(Torus(major_radius=1.0, minor_radius=0.4), voxel_size=0.01)))
    return out


def run_vdb_render(path: Path, out: Path, cam, size: int, cpus: int) -> dict:
    args = [
        "vdb_render", str(path), str(out), "-res", f"{size}x{size}", "-shader", "diffuse", "-camera", "perspective",
        "-translate", ",".join(f"{v:.9g}" for v in cam.eye),
        "-lookat", ",".join(f"{v:.9g}" for v in cam.eye + cam.forward),
        "-up", ",".join(f"{v:.9g}" for v in cam.up), "-fov", f"{cam.fov_deg:.9g}", "-cpus", str(cpus), "-v",
    ]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    m = TRACE_LINE.search(r.stdout + r.stderr)
    if not m:
        raise RuntimeError(f"vdb_render printed no timing:\n{r.stdout}\n{r.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"render_s": float(m.group(1)), "process_wall_s": wall, "process_cpu_s": cpu}


def run_distmap(grid, cam, size: int, normals: str) -> tuple[dict, np.ndarray]:
    c0 = time.process_time()
    t0 = time.perf_counter()
    img = render_grid(grid, camera=cam, size=size, normals=normals, background=None)
    wall = time.perf_counter() - t0
    return {"render_s": wall, "cpu_s": time.process_time() - c0}, img


def silhouette_iou(ours: np.ndarray, theirs_png: Path) -> float:
    from PIL import Image

    a = ours[..., 3] > 0.5
    b = np.asarray(Image.open(theirs_png).convert("L")) > 0
    # vdb_render shades grazing hits black; compare only where its pixels are lit or ours miss.
    inter = (a & b).sum()
    union = (a | b).sum()
    return float(inter / union) if union else 1.0


# -- whole process ------------------------------------------------------------------
PROCESS_SIZES = (512, 1024, 2048)
BUNNY = REPO.parent / "shared" / "data" / "meshes" / "classic" / "stanford_bunny.obj"

IN_PROCESS = """
import json, sys, time
from distmap.formats import vdb
from distmap.render.raycast import render_grid
g = vdb.read(sys.argv[1]).grids[0]
render_grid(g, size=64)
out = {}
for size in map(int, sys.argv[2:]):
    best, cpu = 1e9, 0.0
    for _ in range(3):
        c = time.process_time(); t = time.perf_counter(); render_grid(g, size=size)
        w = time.perf_counter() - t
        if w < best:
            best, cpu = w, time.process_time() - c
    out[size] = {"wall_s": best, "cpu_s": cpu}
print(json.dumps(out))
"""


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall s, user + system CPU s) of one run of ``cmd``, measured from outside."""
    return _process.run_once(cmd, env=env)


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load average: " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def process_main(args) -> int:
    from bench_startup import vdb_render_args
    from PIL import Image

    from distmap.formats import vdb as vdb_io

    checkouts = _process.checkouts(REPO, args.baseline)
    cpus = len(os.sched_getaffinity(0))
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = {"benchmark": "render_process", "machine": platform.platform(), "cpus": cpus,
              "python": sys.version.split()[0], "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
              "uptime_before": uptime(), "runs": args.runs, "checkouts": {k: str(v) for k, v in checkouts.items()},
              "sizes": {}, "in_process": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        grid_path = tmp / "bunny.vdb"
        base_env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        base_env["PYTHONWARNINGS"] = "ignore"
        subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-m", "distmap", "convert", str(BUNNY), "-o",
                        str(grid_path), "--resolution", "256", "-q"], env=base_env, check=True)
        grid = vdb_io.read(grid_path).grids[0]
        report["grid"] = {"source": BUNNY.name, "resolution": 256, "active_voxels": grid.active_voxels,
                          "leaves": grid.leaf_count, "bytes": grid_path.stat().st_size}
        envs = {name: dict(base_env, PYTHONPYCACHEPREFIX=str(tmp / f"pyc-{name}")) for name in checkouts}
        for name, root in checkouts.items():
            py = str(root / ".venv" / "bin" / "python")
            r = subprocess.run([py, "-c", IN_PROCESS, str(grid_path), *map(str, args.sizes)], env=envs[name],
                               capture_output=True, text=True, check=True, cwd=tmp)
            report["in_process"][name] = json.loads(r.stdout.strip().splitlines()[-1])
            print(name, "in-process render_grid", report["in_process"][name], flush=True)
        for size in args.sizes:
            cmds = {name: ([str(root / ".venv" / "bin" / "python"), "-m", "distmap", "render", str(grid_path), "-o",
                            str(tmp / f"{name}.png"), "--size", str(size)], envs[name])
                    for name, root in checkouts.items()}
            cmds["vdb_render"] = (vdb_render_args(grid_path, tmp / "vdb.png", grid, size, cpus), base_env)
            for cmd, env in cmds.values():  # warm-up: caches, bytecode, page cache
                timed(cmd, env)
            runs = {k: [] for k in cmds}
            load0 = os.getloadavg()
            for _ in range(args.runs):
                for k, (cmd, env) in cmds.items():
                    runs[k].append(timed(cmd, env))
            cell = {"load_before": load0, "load_after": os.getloadavg()}
            for k, rs in runs.items():
                w = np.array([r[0] for r in rs])
                c = np.array([r[1] for r in rs])
                cell[k] = {"wall_s": float(np.median(w)), "wall_min_s": float(w.min()), "wall_max_s": float(w.max()),
                           "cpu_s": float(np.median(c))}
            vw = np.array([r[0] for r in runs["vdb_render"]])
            vc = np.array([r[1] for r in runs["vdb_render"]])
            for name in checkouts:
                w = np.array([r[0] for r in runs[name]])
                c = np.array([r[1] for r in runs[name]])
                cell[name]["ratio_wall_to_vdb_render"] = float(np.median(w / vw))
                cell[name]["ratio_cpu_to_vdb_render"] = float(np.median(c / vc))
            report["sizes"][str(size)] = cell
            print(f"{size}²: " + "  ".join(
                f"{k} {cell[k]['wall_s']:.3f} s wall {cell[k]['cpu_s']:.3f} s cpu"
                + (f" (x{cell[k]['ratio_wall_to_vdb_render']:.2f} wall, x{cell[k]['ratio_cpu_to_vdb_render']:.2f} cpu"
                   " of vdb_render)" if k in checkouts else "") for k in cmds), flush=True)
            # the images compared: same size, same silhouette
            # (distmap's background is a dark grey, vdb_render's black)
            ours = np.asarray(Image.open(tmp / "this.png").convert("L")) > 40
            theirs = np.asarray(Image.open(tmp / "vdb.png").convert("L")) > 0
            cell["silhouette_iou"] = float((ours & theirs).sum() / max(1, (ours | theirs).sum()))
    report["uptime_after"] = uptime()
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    (RESULTS / "render_process.json").write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n")
    process_chart(report, RESULTS / "render_process.png")
    print(f"uptime: {report['uptime_after']}")
    print(f"wrote {RESULTS / 'render_process.json'} and {RESULTS / 'render_process.png'}")
    return 0


def process_chart(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(report["sizes"])
    names = [k for k in ("baseline", "this") if k in report["checkouts"]]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    x = np.arange(len(sizes))
    series = [(f"distmap render [{n}]", n) for n in names] + [("vdb_render", "vdb_render")]
    w = 0.8 / (len(series) + len(names))
    i = 0
    for label, key in series:
        for ax, fig_key in zip(axes, ("wall_s", "cpu_s")):
            ax.bar(x + (i - 1) * w, [report["sizes"][s][key][fig_key] for s in sizes], w, label=label)
        i += 1
    for n in names:
        for ax, fig_key in zip(axes, ("wall_s", "cpu_s")):
            vals = [report["in_process"][n][s][fig_key] for s in sizes]
            ax.bar(x + (i - 1) * w, vals, w, label=f"in-process render_grid [{n}]", hatch="//", alpha=0.6)
        i += 1
    for ax, what in zip(axes, ("wall s (median)", "user + system CPU s (median)")):
        ax.set_xticks(x, [f"{s}²" for s in sizes])
        ax.set_ylabel(what)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"whole-process render, {report['grid']['source']} at 256 voxels; {report['uptime_after']}",
                 fontsize=8)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--process", action="store_true",
                    help="whole-process distmap render against vdb_render on the bunny (issue 16)")
    ap.add_argument("--baseline", type=Path, default=None, help="with --process: another checkout with a .venv")
    ap.add_argument("--runs", type=int, default=7, help="with --process: timed rounds per size")
    ap.add_argument("--sizes", type=int, nargs="+", default=list(PROCESS_SIZES), help="with --process")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="cores for both renderers (default: all kernel threads)")
    ap.add_argument("--quick", action="store_true", help="one grid only")
    args = ap.parse_args(argv)
    if shutil.which("vdb_render") is None:
        print("vdb_render not found (apt-get install libopenvdb-tools)", file=sys.stderr)
        return 1
    if args.process:
        return process_main(args)
    threads = args.threads or get_num_threads()
    set_num_threads(threads)
    RESULTS.mkdir(parents=True, exist_ok=True)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, grid in grids(args.quick):
            path = tmp / f"{name}.vdb"
            vdb.write(path, grid)
            cam = frame_bbox(*grid.bbox_world, size=args.size, fov_deg=30.0)
            render_grid(grid, camera=cam, size=32)  # warm-up: kernels loaded, caches filled
            for est in ("cd4", "bspline"):
                render_grid(grid, camera=cam, size=8, normals=est)
            best = {}
            for _ in range(args.repeats):
                for est in ("cd2", "cd4", "bspline"):
                    d, img = run_distmap(grid, cam, args.size, est)
                    if est not in best or d["render_s"] < best[est][0]["render_s"]:
                        best[est] = (d, img)
                v = run_vdb_render(path, tmp / f"{name}.png", cam, args.size, threads)
                if "vdb" not in best or v["render_s"] < best["vdb"]["render_s"]:
                    best["vdb"] = v
            hits = trace_surface(grid, cam, args.size)
            iou = silhouette_iou(best["cd2"][1], tmp / f"{name}.png")
            from PIL import Image

            theirs = np.asarray(Image.open(tmp / f"{name}.png").convert("RGB"), dtype=np.float64) / 255.0
            ours = best["cd2"][1]
            ours_rgb = ours[..., :3] + (1 - ours[..., 3:4]) * 0.0
            write_png(RESULTS / f"render_{name}.png", np.concatenate([ours_rgb, theirs], axis=1))
            row = {
                "grid": name, "voxel_size": grid.voxel_size, "active_voxels": grid.active_voxels,
                "leaves": grid.leaf_count, "size": args.size, "threads": threads,
                "distmap": {k: v[0] for k, v in best.items() if k != "vdb"},
                "vdb_render_diffuse": best["vdb"],
                "samples_per_ray": float(hits.steps.mean()), "hit_fraction": float(hits.hit.mean()),
                "silhouette_iou": iou,
            }
            row["ratio_cd2_to_vdb_render"] = row["distmap"]["cd2"]["render_s"] / best["vdb"]["render_s"]
            results.append(row)
            print(f"{name:12s} {grid.active_voxels:9d} voxels  distmap cd2 {row['distmap']['cd2']['render_s']:.3f} s"
                  f"  cd4 {row['distmap']['cd4']['render_s']:.3f} s  bspline {row['distmap']['bspline']['render_s']:.3f} s"
                  f"  vdb_render {best['vdb']['render_s']:.3f} s  ratio cd2/vdb {row['ratio_cd2_to_vdb_render']:.2f}"
                  f"  IoU {iou:.3f}")
    load = os.getloadavg()
    out = {"benchmark": "render", "machine": platform.platform(), "cpus": os.cpu_count(), "loadavg": load,
           "python": sys.version.split()[0], "results": results}
    (RESULTS / "render.json").write_text(json.dumps(out, indent=2), encoding="utf-8")
    chart(results, RESULTS / "render.png")
    print(f"load average during the run: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cpus")
    print(f"wrote {RESULTS / 'render.json'} and {RESULTS / 'render.png'}")
    return 0


def chart(results, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["grid"] for r in results]
    x = np.arange(len(names))
    series = [("distmap cd2 (Phong)", lambda r: r["distmap"]["cd2"]["render_s"]),
              ("distmap cd4", lambda r: r["distmap"]["cd4"]["render_s"]),
              ("distmap bspline", lambda r: r["distmap"]["bspline"]["render_s"]),
              ("vdb_render diffuse", lambda r: r["vdb_render_diffuse"]["render_s"])]
    fig, ax = plt.subplots(figsize=(8, 4))
    w = 0.2
    for i, (label, f) in enumerate(series):
        ax.bar(x + (i - 1.5) * w, [f(r) for r in results], w, label=label)
    ax.set_xticks(x, names)
    ax.set_ylabel(f"render time (s), {results[0]['size']}x{results[0]['size']}")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
