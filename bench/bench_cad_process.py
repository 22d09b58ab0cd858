"""CAD to a level set as a user runs it: whole-process ``distmap convert PART`` at N voxels
across against the STL route, two processes a user would run without distmap.

``distmap convert`` takes no ``--resolution`` for CAD input (the CAD record sizes from
bounds), so the bench gives ``--voxel-size H`` with ``H`` the model's largest extent in
millimetres (``distmap.converters.cad.bounds``, the unit the command line converts CAD
to) over N: the voxel ``--resolution N`` would give, and what the converter's own
default (256) is computed as.

The STL route, summed over its two processes:

1. ``python -c <_STL_SCRIPT> PART part.stl DEFLECTION``: OCCT reads the part (STEP, IGES
   or BREP reader), ``BRepMesh_IncrementalMesh`` meshes it at the same absolute chordal
   deflection distmap asks for (0.05 voxel, in millimetres, OCCT's unit) and
   ``StlAPI_Writer`` writes a binary STL: what ``bench_cad.stl_route`` does in process;
2. ``vdb_tool -read part.stl -mesh2ls voxel=H width=3 -write y.vdb`` at the same voxel
   size in millimetres (checked against distmap's own output grid, so both sides build
   the same lattice).

Each cell (a part at a resolution) runs, after one warm-up turn that is not counted:
distmap, STL script, vdb_tool, distmap, STL script, vdb_tool, ... (``--runs`` turns),
so a drift in the machine's speed hits both sides of each pair alike. The ratio of a
cell is the median over the turns of ``distmap / (stl + vdb_tool)`` (wall; CPU beside
it: user + system seconds of each child from ``os.wait4``). Every command runs without
``PYTHONDONTWRITEBYTECODE`` (as an installed package runs: no recompile at each start).

Run (from the repository root)::

    .venv/bin/python bench/bench_cad_process.py [--resolutions 64 256] [--parts NAME ...] [--runs 3]

Writes ``bench/results/cad_process.json`` (after every cell) and ``cad_process.png``;
``uptime`` goes with every cell: quote the load beside every figure. Goal (issue 16):
every part within 1.5x of the STL route at 64 and 256 voxels.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _process import run_once  # noqa: E402  (the bench folder's own helper)

REPO = HERE.parent
RESULTS = HERE / "results"
DATA = Path(os.environ.get("DISTMAP_SHARED", REPO.parent / "shared")) / "data" / "cad"
#: distmap's default chordal deflection, voxels (converters/cad.py DEFAULT_DEFLECTION_VOXELS).
DEFLECTION_VOXELS = 0.05

# The first process of the STL route: read with OCCT, mesh, write a binary STL.
_STL_SCRIPT = r"""
import sys
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.StlAPI import StlAPI_Writer
path, out, deflection = sys.argv[1], sys.argv[2], float(sys.argv[3])
suffix = path.rsplit(".", 1)[-1].lower()
if suffix in ("step", "stp"):
    from OCP.STEPControl import STEPControl_Reader
    r = STEPControl_Reader()
    r.ReadFile(path)
    r.TransferRoots()
    shape = r.OneShape()
elif suffix in ("iges", "igs"):
    from OCP.IGESControl import IGESControl_Reader
    r = IGESControl_Reader()
    r.ReadFile(path)
    r.TransferRoots()
    shape = r.OneShape()
else:
    from OCP.BRep import BRep_Builder
    from OCP.BRepTools import BRepTools
    from OCP.TopoDS import TopoDS_Shape
    shape = TopoDS_Shape()
    BRepTools.Read_s(shape, path, BRep_Builder())
BRepMesh_IncrementalMesh(shape, deflection, False, 0.5, True)
w = StlAPI_Writer()
w.ASCIIMode = False
if not w.Write(shape, out):
    sys.exit("StlAPI_Writer failed")
"""


def _env() -> dict:
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _uptime() -> str:
    import subprocess

    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _timed(cmd: list[str], env: dict) -> dict:
    wall, cpu = run_once(cmd, env=env, cwd="/tmp")
    return {"wall_s": wall, "cpu_s": cpu}


def _voxel_mm(vdb_path: Path) -> tuple[float, int]:
    """Voxel size (mm: distmap's default unit) and active voxels of distmap's output."""
    from distmap.formats import vdb

    g = next(iter(vdb.read(vdb_path).values()))
    unit = g.metadata.get("unit", "mm")
    if unit != "mm":
        raise RuntimeError(f"{vdb_path}: expected a grid in mm, got unit {unit!r}")
    return float(g.transform.voxel_size), int(g.active_voxels)


def cell(part: Path, n: int, runs: int, tmp: Path) -> dict:
    env = _env()
    py = sys.executable
    dm_out = tmp / f"distmap_{n}.vdb"
    stl = tmp / "part.stl"
    vt_out = tmp / f"vdb_tool_{n}.vdb"
    from distmap.converters.cad import bounds

    lo, hi = bounds(part, unit="mm")
    h = float(np.max(hi - lo)) / n
    dm_cmd = [py, "-m", "distmap", "convert", str(part), "--voxel-size", repr(h), "-o", str(dm_out), "--overwrite",
              "-q"]
    row = {"part": part.name, "n": n, "uptime_before": _uptime(), "load_before": os.getloadavg()}
    first = _timed(dm_cmd, env)
    h_mm, active = _voxel_mm(dm_out)
    if abs(h_mm - h) > 1e-9 * h:
        raise RuntimeError(f"{part}: distmap's grid has voxel {h_mm!r} mm, asked for {h!r}")
    defl = DEFLECTION_VOXELS * h_mm
    stl_cmd = [py, "-c", _STL_SCRIPT, str(part), str(stl), repr(defl)]
    vt_cmd = ["vdb_tool", "-read", str(stl), "-mesh2ls", f"voxel={h_mm!r}", "width=3", "-write", str(vt_out)]
    row.update(voxel_mm=h_mm, deflection_mm=defl, distmap_active_voxels=active,
               commands={"distmap": shlex.join(dm_cmd), "stl": shlex.join(stl_cmd[:2] + ["<_STL_SCRIPT>"] + stl_cmd[3:]),
                         "vdb_tool": shlex.join(vt_cmd)}, warmup={"distmap": first})
    row["warmup"]["stl"] = _timed(stl_cmd, env)
    row["warmup"]["vdb_tool"] = _timed(vt_cmd, env)
    turns = []
    for _ in range(runs):
        d = _timed(dm_cmd, env)
        s = _timed(stl_cmd, env)
        v = _timed(vt_cmd, env)
        turns.append({"distmap": d, "stl": s, "vdb_tool": v})
    for key in ("wall_s", "cpu_s"):
        row[f"distmap_{key}"] = statistics.median(t["distmap"][key] for t in turns)
        row[f"stl_{key}"] = statistics.median(t["stl"][key] for t in turns)
        row[f"vdb_tool_{key}"] = statistics.median(t["vdb_tool"][key] for t in turns)
        row[f"route_{key}"] = statistics.median(t["stl"][key] + t["vdb_tool"][key] for t in turns)
        row[f"ratio_{key.split('_')[0]}"] = statistics.median(
            t["distmap"][key] / (t["stl"][key] + t["vdb_tool"][key]) for t in turns)
    row["turns"] = turns
    row["stl_bytes"] = stl.stat().st_size
    row["stl_triangles"] = (stl.stat().st_size - 84) // 50
    from distmap.formats import vdb

    row["vdb_tool_active_voxels"] = int(next(iter(vdb.read(vt_out).values())).active_voxels)
    row["uptime_after"] = _uptime()
    row["load_after"] = os.getloadavg()
    return row


def chart(doc: dict, png: Path) -> None:
    """Whole-process ratio per part and resolution (left), seconds stacked by process (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in doc["rows"] if "error" not in r]
    sizes = sorted({r["n"] for r in rows})
    parts = sorted({r["part"] for r in rows})
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(16, 5.5))
    x = np.arange(len(parts))
    w = 0.8 / max(1, len(sizes))
    for i, n in enumerate(sizes):
        by = {r["part"]: r for r in rows if r["n"] == n}
        ax.bar(x + i * w, [by[p]["ratio_wall"] if p in by else np.nan for p in parts], w, label=f"{n} voxels, wall")
        ax.plot(x + i * w, [by[p]["ratio_cpu"] if p in by else np.nan for p in parts], "k_", ms=10)
    ax.axhline(1.5, color="r", lw=0.8, ls=":", label="goal 1.5x")
    ax.axhline(1.0, color="grey", lw=0.5)
    ax.set_xticks(x + w * (len(sizes) - 1) / 2, [p.split(".")[0][:22] for p in parts], rotation=50, ha="right",
                  fontsize=7)
    ax.set_ylabel("distmap / (STL script + vdb_tool), median of turns (bars wall, ticks CPU)")
    ax.legend(fontsize=7)
    big = max(sizes)
    by = {r["part"]: r for r in rows if r["n"] == big}
    ps = [p for p in parts if p in by]
    xx = np.arange(len(ps))
    bx.bar(xx - 0.2, [by[p]["distmap_wall_s"] for p in ps], 0.4, label="distmap convert")
    bx.bar(xx + 0.2, [by[p]["stl_wall_s"] for p in ps], 0.4, label="OCCT -> STL (python)")
    bx.bar(xx + 0.2, [by[p]["vdb_tool_wall_s"] for p in ps], 0.4, bottom=[by[p]["stl_wall_s"] for p in ps],
           label="vdb_tool -mesh2ls")
    bx.set_xticks(xx, [p.split(".")[0][:22] for p in ps], rotation=50, ha="right", fontsize=7)
    bx.set_ylabel(f"wall seconds at {big} voxels (medians)")
    bx.legend(fontsize=7)
    fig.suptitle(f"{doc['host']}, {doc['cpus']} cores, {doc['started']} - {doc.get('finished', '')}; "
                 f"load {rows[0]['uptime_before'].split('load average:')[-1].strip() if rows else '?'} at the start",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--parts", nargs="+", default=None, help="file names in the CAD data folder")
    ap.add_argument("--runs", type=int, default=3, help="counted turns per cell (after one warm-up turn)")
    ap.add_argument("--tmp", type=Path, default=Path("/tmp/distmap_bench_cad_process"))
    ap.add_argument("--out", type=Path, default=RESULTS / "cad_process.json")
    ap.add_argument("--append", action="store_true", help="add the rows to those already in --out")
    ap.add_argument("--chart-only", action="store_true")
    args = ap.parse_args(argv)
    if args.chart_only:
        chart(json.loads(args.out.read_text()), args.out.with_suffix(".png"))
        return 0
    if not DATA.is_dir():
        print(f"no CAD data at {DATA}", file=sys.stderr)
        return 2
    parts = args.parts or sorted(p.name for p in DATA.iterdir())
    args.tmp.mkdir(parents=True, exist_ok=True)
    doc = {"bench": "cad_process", "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "host": platform.node(), "cpus": os.cpu_count(), "python": sys.executable,
           "command": shlex.join([sys.executable, *sys.argv]), "rows": []}
    if args.append and args.out.exists():
        old = json.loads(args.out.read_text())
        doc["started"], doc["rows"] = old["started"], old["rows"]
    for n in args.resolutions:
        for name in parts:
            try:
                row = cell(DATA / name, n, args.runs, args.tmp)
            except RuntimeError as exc:  # one failing part is recorded, the rest go on
                row = {"part": name, "n": n, "error": str(exc)[-2000:]}
                print(f"{name:36s} n={n:4d} FAILED {str(exc)[-300:]}", flush=True)
            else:
                print(f"{name:36s} n={n:4d} distmap {row['distmap_wall_s']:.2f} s, STL {row['stl_wall_s']:.2f} + "
                      f"vdb_tool {row['vdb_tool_wall_s']:.2f} s: x{row['ratio_wall']:.2f} wall, "
                      f"x{row['ratio_cpu']:.2f} CPU  [{row['uptime_after']}]", flush=True)
            doc["rows"].append(row)
            doc["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(doc, indent=1))
    chart(doc, args.out.with_suffix(".png"))
    ok = [r for r in doc["rows"] if "error" not in r]
    if ok:
        worst = max(ok, key=lambda r: r["ratio_wall"])
        print(f"{sum(r['ratio_wall'] <= 1.5 for r in ok)}/{len(ok)} cells within 1.5x (wall); worst "
              f"{worst['part']} at {worst['n']}: x{worst['ratio_wall']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
