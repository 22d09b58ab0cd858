"""Mesh extraction: ``distmap mesh`` against ``vdb_tool -ls2mesh`` on the same grids.

For each case (an analytic sphere and box, and meshes from ``../shared/data`` converted
with ``distmap convert``) and each adaptivity 0, 0.2 and 0.5, both tools mesh the same
``.vdb``; both meshes are measured with the same code
(:func:`distmap.levelset.mesh.hausdorff`: dense samples at a quarter voxel, exact
point-triangle distances) against the source: the analytic surface's own triangulation
at a tenth of a voxel for the sphere and box, the source mesh for the rest. Triangle
counts are after triangulation (OpenVDB's quads count two).

Whole-process time: each command (``python -m distmap mesh IN -o OUT.obj`` and
``vdb_tool -read IN -ls2mesh adapt=A -write OUT.obj``) is started ``--pairs`` times in
turns, A B A B, from this process; wall seconds and the child's user + system CPU seconds
(``os.wait4``) are recorded per run and the medians reported, with the per-pair wall ratio.
The machine is shared: ``uptime`` goes into the JSON beside the figures.

Writes ``bench/results/levelset_mesh.json`` and ``levelset_mesh.png``. Asserts nothing.

    python bench/bench_levelset_mesh.py [--resolution 128] [--pairs 5] [--meshes fandisk ...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
DATA = REPO.parent / "shared" / "data" / "meshes" / "classic"
MESHES = {
    "fandisk": DATA / "fandisk.off",
    "bunny": DATA / "bunny_libigl.off",
    "knight": DATA / "decimated_knight.off",
    "spot": DATA / "spot.obj",
    "armadillo": DATA / "armadillo.obj",
    "joint": REPO / "samples" / "joint.obj",
}
ADAPTIVITY = (0.0, 0.2, 0.5)


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _timed(cmd: list[str]) -> dict:
    """Wall and CPU (user + system, the child's own accounting) of one whole process."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd} exited {proc.returncode}")
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime}


def _analytic_cases(voxel: float):
    from distmap.converters.implicit import Box, Sphere, implicit_to_sdf

    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=6, radius=1.0)  # edges ~0.02: chord sag 5e-5
    box = trimesh.creation.box(extents=(1.4, 1.0, 0.8))
    return {
        "sphere": (implicit_to_sdf(Sphere(radius=1.0), voxel_size=voxel), sphere.vertices, sphere.faces),
        "box": (implicit_to_sdf(Box(size=(1.4, 1.0, 0.8)), voxel_size=voxel), box.vertices, box.faces),
    }


def _case(name, grid, src_v, src_f, work: Path, pairs: int) -> dict:
    from distmap.converters._mesh_io import load_mesh
    from distmap.formats import vdb
    from distmap.formats.grid import GridSet
    from distmap.levelset.mesh import extract_mesh, hausdorff

    path = work / f"{name}.vdb"
    vdb.write(path, GridSet([grid]))
    h = grid.voxel_size
    rows = []
    for a in ADAPTIVITY:
        ours_obj, theirs_obj = work / f"{name}_{a}_distmap.obj", work / f"{name}_{a}_openvdb.obj"
        ours_cmd = [sys.executable, "-m", "distmap", "mesh", str(path), "-o", str(ours_obj), "--adaptivity",
                    str(a), "-q"]
        theirs_cmd = ["vdb_tool", "-read", str(path), "-ls2mesh", f"adapt={a}", "-write", str(theirs_obj)]
        _timed(ours_cmd), _timed(theirs_cmd)  # warm the file cache and the interpreter's .pyc
        runs = []
        for _ in range(pairs):
            o, t = _timed(ours_cmd), _timed(theirs_cmd)
            runs.append({"distmap": o, "openvdb": t, "wall_ratio": o["wall"] / t["wall"]})
        v, f = extract_mesh(grid, adaptivity=a)
        theirs = load_mesh(theirs_obj)
        hd_o = hausdorff(v, f, src_v, src_f, spacing=h / 4)
        hd_t = hausdorff(theirs.vertices, theirs.faces, src_v, src_f, spacing=h / 4)
        med = lambda tool, key: float(np.median([r[tool][key] for r in runs]))  # noqa: E731
        row = {
            "adaptivity": a,
            "distmap": {"triangles": int(len(f)), "hausdorff_voxels": hd_o.hausdorff / h,
                        "mesh_to_source_rms_voxels": hd_o.a_to_b_rms / h,
                        "wall_s": med("distmap", "wall"), "cpu_s": med("distmap", "cpu")},
            "openvdb": {"triangles": int(len(theirs.faces)), "hausdorff_voxels": hd_t.hausdorff / h,
                        "mesh_to_source_rms_voxels": hd_t.a_to_b_rms / h,
                        "wall_s": med("openvdb", "wall"), "cpu_s": med("openvdb", "cpu")},
            "wall_ratio_median": float(np.median([r["wall_ratio"] for r in runs])),
            "runs": runs,
        }
        rows.append(row)
        d, o = row["distmap"], row["openvdb"]
        print(f"{name:9s} a={a:.1f}: triangles {d['triangles']:7d} vs {o['triangles']:7d}, Hausdorff "
              f"{d['hausdorff_voxels']:.3f} vs {o['hausdorff_voxels']:.3f} voxels, wall {d['wall_s']:.2f} vs "
              f"{o['wall_s']:.2f} s (ratio {row['wall_ratio_median']:.2f}), cpu {d['cpu_s']:.2f} vs "
              f"{o['cpu_s']:.2f} s", flush=True)
    return {"case": name, "voxel_size": h, "leaves": grid.leaf_count, "rows": rows}


def _chart(results: list[dict], out: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, res in enumerate(results):
        c = colours[i % len(colours)]
        for tool, mark, ls in (("distmap", "o", "-"), ("openvdb", "s", "--")):
            tri = [r[tool]["triangles"] for r in res["rows"]]
            err = [r[tool]["hausdorff_voxels"] for r in res["rows"]]
            axes[0].plot(tri, err, ls, marker=mark, color=c, label=f"{res['case']} {tool}")
        axes[1].plot(ADAPTIVITY, [r["wall_ratio_median"] for r in res["rows"]], "-o", color=c, label=res["case"])
        axes[2].plot(ADAPTIVITY, [r["distmap"]["cpu_s"] / r["openvdb"]["cpu_s"] for r in res["rows"]], "-o",
                     color=c, label=res["case"])
    axes[0].set(xscale="log", xlabel="triangles", ylabel="Hausdorff to source (voxels)",
                title="error vs size (o distmap, s OpenVDB; points: adaptivity 0, 0.2, 0.5)")
    axes[1].axhline(1.5, color="k", lw=0.8, ls=":")
    axes[1].set(xlabel="adaptivity", ylabel="distmap / vdb_tool", title="whole-process wall time (median pair)")
    axes[2].set(xlabel="adaptivity", ylabel="distmap / vdb_tool", title="whole-process CPU time (medians)")
    axes[0].legend(fontsize=6, ncol=2)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128, help="voxels across each converted mesh")
    ap.add_argument("--voxel", type=float, default=0.02, help="voxel size of the analytic sphere (r=1) and box")
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--meshes", nargs="*", default=["fandisk", "bunny", "knight", "joint"], choices=list(MESHES))
    ap.add_argument("--out", type=Path, default=RESULTS / "levelset_mesh.json")
    args = ap.parse_args(argv)
    from distmap.converters.mesh import convert_file
    from distmap.levelset.mesh import source_mesh_of

    up_before = _uptime()
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_mesh_") as tmp:
        work = Path(tmp)
        for name, (grid, sv, sf) in _analytic_cases(args.voxel).items():
            results.append(_case(name, grid, np.asarray(sv, float), np.asarray(sf, np.int64), work, args.pairs))
        for name in args.meshes:
            path = MESHES[name]
            if not path.is_file():
                print(f"skip {name}: {path} missing", flush=True)
                continue
            grid = convert_file(path, resolution=args.resolution).surface
            src = source_mesh_of(grid, path)
            results.append(_case(name, grid, src.vertices, src.faces, work, args.pairs))
    doc = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "uptime_before": up_before, "uptime_after": _uptime()},
        "resolution": args.resolution, "analytic_voxel": args.voxel, "pairs": args.pairs,
        "note": "Hausdorff in voxels of each grid, both meshes measured by the same code; triangle counts "
                "after triangulation; times are whole processes (medians), on a shared machine (see uptime)",
        "cases": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(args.out)
    _chart(results, args.out.with_suffix(".png"))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
