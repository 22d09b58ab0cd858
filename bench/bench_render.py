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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="cores for both renderers (default: all kernel threads)")
    ap.add_argument("--quick", action="store_true", help="one grid only")
    args = ap.parse_args(argv)
    if shutil.which("vdb_render") is None:
        print("vdb_render not found (apt-get install libopenvdb-tools)", file=sys.stderr)
        return 1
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
