"""Benchmark: start-up and whole-process times of distmap's commands beside OpenVDB's tools.

Each figure is the median of whole-process runs (``bench/_process.py``: each
child reaped with ``os.wait4``), with the machine's load average beside it:

* **Start-up**, warm (caches filled by a warm-up run) and cold (each run with an empty
  bytecode cache, ``PYTHONPYCACHEPREFIX``, and an empty numba cache, ``NUMBA_CACHE_DIR``,
  so nothing compiled earlier is reused; the compiled kernels are part of the install):
  ``python -c "import numpy"``, ``distmap --help``, ``distmap info``, a small mesh
  conversion (a 320-triangle icosphere at 32 voxels across) and a small render (256²),
  beside ``vdb_print``, ``vdb_tool -read -mesh2ls -write`` and ``vdb_render`` on the
  same files.
* **Renders, whole process**: ``distmap render`` against ``vdb_render`` (``-shader diffuse``,
  the same camera) at 512², 1024² and 2048² of a sphere level set 256 voxels across, and
  in-process ``render_grid`` time (the kernel and its Python set-up, no start-up).

Each row is measured for this checkout (``.venv``, compiled kernels) and, with
``--baseline DIR``, for another checkout's venv (the numba code on main: its numba cache
goes to a temporary folder and it writes no bytecode, so that checkout is only read).
Results go to ``bench/results/startup.json`` and ``bench/results/startup.png``.

Run: ``.venv/bin/python bench/bench_startup.py [--runs 5] [--baseline /work/main] [--quick]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _process import load, time_process  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from mesh_shapes import icosphere  # noqa: E402  (the tests' analytic meshes)

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"


def timed(cmd: list[str], *, runs: int, warmup: int, env: dict | None = None, timeout: int = 900) -> dict:
    """Median whole-process wall and cpu seconds of ``cmd`` (a list, run without a shell)."""
    return time_process(cmd, runs=runs, warmup=warmup, env=env, timeout=timeout)


def cold(cmd: list[str], scratch: Path) -> list[str]:
    """``cmd`` with empty bytecode and numba caches on every run."""
    inner = (f'd=$(mktemp -d -p {shlex.quote(str(scratch))}); '
             f'PYTHONPYCACHEPREFIX=$d NUMBA_CACHE_DIR=$d exec {shlex.join(cmd)}')
    return ["sh", "-c", inner]


def icosphere_obj(path: Path, subdivisions: int = 2) -> int:
    """A unit icosphere (20 * 4**subdivisions triangles) as OBJ; returns the triangle count."""
    verts, f = icosphere(subdivisions)
    lines = [f"v {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for p in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return len(f)


def sphere_level_set(radius_voxels: float, *, half_width: float = 3.0):
    """A sphere level set of radius 1 built leaf by leaf with numpy (no converter)."""
    from distmap.formats.grid import Grid
    from distmap.formats.transform import Transform

    h = 1.0 / radius_voxels
    bg = half_width * h
    n = int(np.ceil(radius_voxels + half_width)) // 8 + 2
    c = np.arange(-n, n) * 8
    o = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)
    centre = (o + 3.5) * h
    keep = np.abs(np.linalg.norm(centre, axis=1) - 1.0) <= bg + 8 * h
    o = o[keep]
    x = np.arange(8)
    local = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(1, 512, 3)
    p = (o[:, None, :] + local) * h
    d = np.linalg.norm(p, axis=2) - 1.0
    active = np.abs(d) < bg
    vals = np.clip(d, -bg, bg).astype(np.float32)
    return Grid(o, vals.reshape(-1, 8, 8, 8), active.reshape(-1, 8, 8, 8), transform=Transform.uniform(h),
                background=bg, name="surface")


def vdb_render_args(path: Path, out: Path, grid, size: int, cpus: int) -> list[str]:
    """vdb_render with the camera that ``distmap render`` picks by default."""
    from distmap.render.raycast import default_camera

    cam = default_camera(grid, (size, size))
    return ["vdb_render", str(path), str(out), "-res", f"{size}x{size}", "-shader", "diffuse", "-camera",
            "perspective", "-translate", ",".join(f"{v:.9g}" for v in cam.eye),
            "-lookat", ",".join(f"{v:.9g}" for v in cam.eye + cam.forward),
            "-up", ",".join(f"{v:.9g}" for v in cam.up), "-fov", f"{cam.fov_deg:.9g}", "-cpus", str(cpus)]


IN_PROCESS = """
import sys, time, json
from distmap.formats import vdb
from distmap.render.raycast import render_grid
g = vdb.read(sys.argv[1]).grids[0]
render_grid(g, size=64)  # loads (or JIT-compiles) the kernels
out = {}
for size in map(int, sys.argv[2:]):
    best = 1e9
    for _ in range(3):
        t = time.perf_counter(); render_grid(g, size=size); best = min(best, time.perf_counter() - t)
    out[size] = best
print(json.dumps(out))
"""


#: Rows measured for the baseline checkout (its numba kernels compile into an empty
#: cache at the warm-up; the conversion and render kernels take many minutes to compile on
#: a loaded machine, so those rows are opt-in with --baseline-all).
BASELINE_ROWS = ("import numpy", "distmap --help", "distmap info")


def checkouts(baseline: Path | None, tmp: Path) -> dict[str, dict]:
    # This checkout runs warm as a user's install does (its own caches); the baseline's
    # bytecode (and a numba cache, for a checkout from before the C++ port) goes to a
    # scratch folder, so it too runs warm and that tree is only read.
    out = {"this": {"python": str(REPO / ".venv" / "bin" / "python"), "env": {}}}
    if baseline is not None:
        cache = tmp / "numba-baseline"
        cache.mkdir()
        out["baseline"] = {"python": str(baseline / ".venv" / "bin" / "python"),
                           "env": {"PYTHONPYCACHEPREFIX": str(tmp / "pyc-baseline"), "NUMBA_CACHE_DIR": str(cache)}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--cold-runs", type=int, default=2)
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout with a synced .venv (read only)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048])
    ap.add_argument("--baseline-all", action="store_true", help="every row for the baseline too")
    ap.add_argument("--baseline-cold", action="store_true", help="cold runs for the baseline too")
    ap.add_argument("--quick", action="store_true", help="no cold runs, one render size")
    args = ap.parse_args(argv)
    for tool in ("vdb_print", "vdb_tool", "vdb_render"):
        if shutil.which(tool) is None:
            print(f"{tool} not found", file=sys.stderr)
            return 1
    sizes = args.sizes[:1] if args.quick else args.sizes
    from distmap.formats import vdb

    RESULTS.mkdir(parents=True, exist_ok=True)
    cpus = len(os.sched_getaffinity(0))
    report = {"machine": {"platform": platform.platform(), "cpus": cpus, "python": sys.version.split()[0]},
              "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "startup": {}, "render": {},
              "render_in_process_s": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        obj = tmp / "ico.obj"
        tris = icosphere_obj(obj, 2)
        small = tmp / "small.vdb"
        vdb.write(small, sphere_level_set(16.0))
        big_grid = sphere_level_set(128.0)
        big = tmp / "sphere256.vdb"
        vdb.write(big, big_grid)
        report["files"] = {"mesh_triangles": tris, "small_vdb_bytes": small.stat().st_size,
                           "render_grid_active_voxels": big_grid.active_voxels}
        rows = {}
        for name, co in checkouts(args.baseline, tmp).items():
            env = dict(co["env"], PYTHONWARNINGS="ignore")
            full = name == "this" or args.baseline_all
            py = co["python"]
            dm = [py, "-m", "distmap"]
            cmds = {
                "import numpy": [py, "-c", "import numpy"],
                "distmap --help": [*dm, "--help"],
                "distmap info": [*dm, "info", str(small)],
                "distmap convert (320 tris, 32 vox)": [*dm, "convert", str(obj), "-o", str(tmp / f"c-{name}.vdb"),
                                                        "--resolution", "32"],
                "distmap render 256²": [*dm, "render", str(small), "-o", str(tmp / f"r-{name}.png"), "--size", "256"],
            }
            for label, cmd in cmds.items():
                if not full and label not in BASELINE_ROWS:
                    continue
                key = f"{label} [{name}]"
                rows[key] = {"warm": timed(cmd, runs=args.runs, warmup=1, env=env)}
                print(key, "warm", rows[key]["warm"]["wall_s"], "s, load", rows[key]["warm"]["load_before"], flush=True)
                if not args.quick and (name == "this" or args.baseline_cold):
                    cold_env = {k: v for k, v in env.items() if k != "NUMBA_CACHE_DIR"}
                    rows[key]["cold"] = timed(cold(cmd, tmp), runs=args.cold_runs, warmup=0, env=cold_env,
                                                   timeout=1800)
                    print(key, "cold", rows[key]["cold"]["wall_s"], "s", flush=True)
            if not full:
                continue
            # the in-process render time, kernels loaded
            r = subprocess.run([py, "-c", IN_PROCESS, str(big), *map(str, sizes)], capture_output=True, text=True,
                               env=dict(os.environ, **env), cwd=tmp, check=True)
            print(name, "in-process", r.stdout.strip().splitlines()[-1], flush=True)
            report["render_in_process_s"][name] = {"times": json.loads(r.stdout.strip().splitlines()[-1]),
                                                   "load": round(load(), 2)}
            for size in sizes:
                key = f"distmap render {size}² [{name}]"
                report["render"][key] = timed(
                    [*dm, "render", str(big), "-o", str(tmp / f"big-{name}.png"), "--size", str(size)],
                    runs=args.runs, warmup=1, env=env)
                print(key, report["render"][key]["wall_s"], "s", flush=True)
        tools = {
            "vdb_print": ["vdb_print", str(small)],
            "vdb_tool -mesh2ls (320 tris, 32 vox)": ["vdb_tool", "-read", str(obj), "-mesh2ls", "dim=32",
                                                     "-write", str(tmp / "vt.vdb")],
            "vdb_render 256²": vdb_render_args(small, tmp / "vr.png", vdb.read(small).grids[0], 256, cpus),
        }
        for label, cmd in tools.items():
            rows[label] = {"warm": timed(cmd, runs=args.runs, warmup=1)}
            print(label, rows[label]["warm"]["wall_s"], "s", flush=True)
        for size in sizes:
            key = f"vdb_render {size}²"
            report["render"][key] = timed(vdb_render_args(big, tmp / "vr.png", big_grid, size, cpus),
                                               runs=args.runs, warmup=1)
            print(key, report["render"][key]["wall_s"], "s", flush=True)
        report["startup"] = rows
    report["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    (RESULTS / "startup.json").write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n")
    chart(report, RESULTS / "startup.png")
    print(f"wrote {RESULTS / 'startup.json'}")
    return 0


def chart(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    rows = report["startup"]
    labels = list(rows)
    warm = [rows[k]["warm"]["wall_s"] for k in labels]
    coldv = [rows[k].get("cold", {}).get("wall_s", np.nan) for k in labels]
    y = np.arange(len(labels))
    axes[0].barh(y - 0.2, warm, 0.4, label="warm")
    axes[0].barh(y + 0.2, coldv, 0.4, label="cold (empty caches)")
    axes[0].set_yticks(y, labels, fontsize=7)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("whole-process wall s (median)")
    axes[0].legend()
    axes[0].invert_yaxis()
    r = report["render"]
    rl = list(r)
    axes[1].barh(np.arange(len(rl)), [r[k]["wall_s"] for k in rl])
    axes[1].set_yticks(np.arange(len(rl)), rl, fontsize=7)
    axes[1].set_xlabel("whole-process wall s (median)")
    axes[1].invert_yaxis()
    fig.suptitle(f"distmap start-up and renders ({report['started']}, {report['machine']['cpus']} cores; "
                 "load averages in startup.json)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
