"""Benchmark: distmap's .vdb writer and reader against OpenVDB's, on the same grids.

Grids: exact narrow-band level sets (half-width 3 voxels) of a sphere (radius 1) and
a torus (radii 1 and 0.3) at voxel sizes 0.04, 0.02 and 0.01, built densely from the
analytic distance. For each grid and each compression case, the reference is the
OpenVDB writer that produces the same compression flags:

=============  =========================================  ===========================================
case           distmap                                    OpenVDB, same grid, same flags
=============  =========================================  ===========================================
blosc          write(compression="blosc")                 pyopenvdb.write (OpenVDB 10.0, blosc + active
                                                          values), timed inside the pyopenvdb process
zip            write(compression="zip")                   vdb_tool -write codec=zip (OpenVDB 10.0) on a
                                                          copy marked class "unknown": OpenVDB's writer
                                                          drops zip for level sets
active         write(compression="none")                  vdb_tool -write codec=active
none           write(compression="none",                  lagrange's bundled OpenVDB 13 (same process),
               active_mask=False)                         Grid.save(Compression.Uncompressed)
blosc_nomask   write(compression="blosc",                 lagrange Grid.save(Compression.Blosc)
               active_mask=False)
=============  =========================================  ===========================================

Every timing is in-process (``vdb_tool -verbose`` and the pyopenvdb helper time
themselves, so process start-up is never counted), best of ``--repeats`` rounds; each
round times distmap and then OpenVDB, so both see the same machine load. OpenVDB 10
reads run with ``OPENVDB_DISABLE_DELAYED_LOAD=1`` so they load every leaf, as
distmap's do. Results go to ``bench/results/vdb_io.json`` and a chart
``bench/results/vdb_io.png``; the ratios are printed (write time <= 2x and file size
<= 1.1x are issue 2's acceptance bounds).

Each row prints distmap's and OpenVDB's write and read times (ms), their ratios and the
file sizes. ``--grid FILE`` adds a level set read from a file (a mesh converted at 512
voxels across is the case issue 16 measures).

Run: ``.venv/bin/python bench/bench_vdb_io.py [--repeats 5] [--quick] [--grid bunny512.vdb]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from distmap.formats import vdb
from distmap.formats.grid import Grid, GridClass
from distmap.formats.transform import Transform

HERE = Path(__file__).resolve().parent

SYSTEM_PYTHON = "/usr/bin/python3"
RESULTS = HERE / "results"
# "... completed in 60.420 milliseconds" or "... completed in 2 seconds and 271.392 milliseconds (2271.392ms)"
VDB_TOOL_LINE = re.compile(r"(Reading|Writing) VDB grid\(s\) (?:from|to) file named .*? completed in (.*)")
VDB_TOOL_TOTAL_MS = re.compile(r"\(([0-9.]+)ms\)")
VDB_TOOL_SHORT = re.compile(r"^([0-9.]+) (milli|micro)?seconds")


def dense_level_set(kind: str, voxel_size: float, half_width: float = 3.0) -> Grid:
    """An exact narrow band of a sphere (r = 1) or a torus (R = 1, r = 0.3)."""
    h = voxel_size
    pad = half_width * h + 2 * h
    if kind == "sphere":
        ext = np.array([1.0, 1.0, 1.0]) + pad
    else:
        ext = np.array([1.3, 1.3, 0.3]) + pad
    lo = -np.ceil(ext / h).astype(int)
    n = 2 * (-lo) + 1
    x, y, z = [(np.arange(n[d]) + lo[d]) * h for d in range(3)]
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij", sparse=True)
    if kind == "sphere":
        d = np.sqrt(X * X + Y * Y + Z * Z) - 1.0
    else:
        q = np.sqrt(X * X + Y * Y) - 1.0
        d = np.sqrt(q * q + Z * Z) - 0.3
    return Grid.from_dense(d.astype(np.float32), transform=Transform.uniform(h), background=half_width * h,
                           ijk_min=lo, name="surface")


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def vdb_tool_times(src: Path, dst: Path | None, codec: str | None, repeats: int) -> dict:
    """Best in-process read (and write) times that ``vdb_tool -verbose`` reports."""
    env = dict(os.environ, OPENVDB_DISABLE_DELAYED_LOAD="1")
    reads, writes = [], []
    for _ in range(repeats):
        cmd = ["vdb_tool", "-verbose", "-read", str(src)]
        if dst is not None:
            cmd += ["-write", f"codec={codec}", str(dst)]
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
        out = res.stdout + res.stderr  # vdb_tool prints its timings on stderr
        for what, rest in VDB_TOOL_LINE.findall(out):
            total, short = VDB_TOOL_TOTAL_MS.search(rest), VDB_TOOL_SHORT.search(rest.strip())
            if total:
                t = float(total.group(1)) * 1e-3
            elif short:
                t = float(short.group(1)) * {"milli": 1e-3, "micro": 1e-6, None: 1.0}[short.group(2)]
            else:
                raise RuntimeError(f"cannot parse vdb_tool timing {rest!r}")
            (reads if what == "Reading" else writes).append(t)
    res = {"read_s": min(reads)}
    if writes:
        res["write_s"] = min(writes)
        res["size"] = dst.stat().st_size
    return res


def pyopenvdb_times(src: Path, dst: Path, repeats: int) -> dict:
    env = dict(os.environ, OPENVDB_DISABLE_DELAYED_LOAD="1")
    out = subprocess.run([SYSTEM_PYTHON, str(HERE / "_openvdb_io.py"), str(src), str(dst), str(repeats)],
                         capture_output=True, text=True, env=env, check=True).stdout
    return json.loads(out)


CASES = {
    "blosc": dict(compression="blosc", active_mask=True),
    "zip": dict(compression="zip", active_mask=True),
    "active": dict(compression="none", active_mask=True),
    "none": dict(compression="none", active_mask=False),
    "blosc_nomask": dict(compression="blosc", active_mask=False),
}


def reference_round(case: str, grid: Grid, ours: Path, theirs: Path, tmp: Path) -> dict:
    """One timed OpenVDB write (and reads) of the grid in ``ours`` with the case's flags."""
    if case == "blosc":
        o = pyopenvdb_times(ours, theirs, 1)
        return {"write_s": o["write_s"], "read_s": o["read_own_s"], "read_distmap_file_s": o["read_input_s"],
                "size": o["size"], "writer": "pyopenvdb.write (OpenVDB 10)"}
    if case in ("zip", "active"):
        src = ours
        if case == "zip":
            src = tmp / "distmap_zip_unknown_class.vdb"  # written by run_case for this grid
        o = vdb_tool_times(src, theirs, case, 1)
        own = vdb_tool_times(theirs, None, None, 1)
        return {"write_s": o["write_s"], "read_s": own["read_s"], "read_distmap_file_s": o["read_s"],
                "size": o["size"], "writer": f"vdb_tool codec={case} (OpenVDB 10)"}
    import lagrange

    comp = {"none": lagrange.volume.Compression.Uncompressed, "blosc_nomask": lagrange.volume.Compression.Blosc}[case]
    t = time.perf_counter()
    lg = lagrange.volume.Grid.load(ours)
    t_in = time.perf_counter() - t
    t = time.perf_counter()
    lg.save(theirs, comp)
    t_w = time.perf_counter() - t
    t = time.perf_counter()
    lagrange.volume.Grid.load(theirs)
    t_r = time.perf_counter() - t
    return {"write_s": t_w, "read_s": t_r, "read_distmap_file_s": t_in, "size": theirs.stat().st_size,
            "writer": f"lagrange Grid.save({comp.name}) (OpenVDB 13)"}


def run_case(grid: Grid, case: str, tmp: Path, repeats: int) -> dict:
    opts = CASES[case]
    ours = tmp / f"distmap_{case}.vdb"
    theirs = tmp / f"openvdb_{case}.vdb"
    if case == "zip":  # OpenVDB zips only grids of class unknown: give it such a copy
        vdb.write(tmp / "distmap_zip_unknown_class.vdb", grid.replace(grid_class=GridClass.UNKNOWN), **opts)
    mine = {"write_s": [], "read_s": [], "read_openvdb_file_s": []}
    ref: dict[str, list] = {}
    for _ in range(repeats):  # interleaved rounds: both sides see the same load
        t = time.perf_counter()
        vdb.write(ours, grid, **opts)
        mine["write_s"].append(time.perf_counter() - t)
        t = time.perf_counter()
        vdb.read(ours)
        mine["read_s"].append(time.perf_counter() - t)
        o = reference_round(case, grid, ours, theirs, tmp)
        for k, v in o.items():
            ref.setdefault(k, []).append(v)
        t = time.perf_counter()
        vdb.read(theirs)
        mine["read_openvdb_file_s"].append(time.perf_counter() - t)
    back = vdb.read(ours)["surface"]
    d = {k: min(v) for k, v in mine.items()}
    d.update(size=ours.stat().st_size, roundtrip_equal=bool(back.equals(grid)),
             openvdb_file_equal=bool(vdb.read(theirs)["surface"].equals(grid)))
    o = {k: (min(v) if k.endswith("_s") else v[-1]) for k, v in ref.items()}
    return {
        "case": case,
        "distmap": d,
        "openvdb": o,
        "ratios": {"write_time": d["write_s"] / o["write_s"], "read_time": d["read_s"] / o["read_s"],
                   "file_size": d["size"] / o["size"]},
    }


def chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['shape']} {r['voxel_size']:g}\n{r['case']}" for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(3, 1, figsize=(max(8, 0.45 * len(rows)), 9), sharex=True)
    for ax, key, bound, title in (
        (axes[0], "write_time", 2.0, "write time, distmap / OpenVDB (bound 2)"),
        (axes[1], "read_time", None, "read time (own files), distmap / OpenVDB"),
        (axes[2], "file_size", 1.1, "file size, distmap / OpenVDB (bound 1.1)"),
    ):
        vals = [r["ratios"][key] for r in rows]
        ax.bar(x, vals, color=["C0" if (bound is None or v <= bound) else "C3" for v in vals])
        ax.axhline(1.0, color="k", lw=0.8)
        if bound:
            ax.axhline(bound, color="C3", lw=0.8, ls="--")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, max(2.2, max(vals) * 1.1))
    axes[2].set_xticks(x, labels, fontsize=7, rotation=90)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _surface(path: Path) -> Grid:
    """A file's level set, named as the cases expect."""
    gs = vdb.read(path)
    g = next((g for g in gs.grids if g.grid_class is GridClass.LEVEL_SET), gs.grids[0])
    return g.replace(name="surface")


def print_row(row: dict) -> None:
    r, d, o = row["ratios"], row["distmap"], row["openvdb"]
    print(f"{row['shape'][:14]:14s} h={row['voxel_size']:<8.3g} {row['case']:12s} leaves={row['leaves']:6d}  "
          f"write {d['write_s'] * 1e3:7.1f} ms vs {o['write_s'] * 1e3:7.1f} ms = {r['write_time']:4.2f}x   "
          f"read {d['read_s'] * 1e3:7.1f} ms vs {o['read_s'] * 1e3:7.1f} ms = {r['read_time']:4.2f}x   "
          f"size {d['size'] / 1e6:6.2f} MB vs {o['size'] / 1e6:6.2f} MB = {r['file_size']:5.3f}x", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="coarsest resolution only")
    ap.add_argument("--out", type=Path, default=RESULTS / "vdb_io.json")
    ap.add_argument("--grid", type=Path, action="append", default=[],
                    help="also a level set from this .vdb (e.g. a mesh converted at 512 voxels)")
    args = ap.parse_args(argv)
    if not (Path(SYSTEM_PYTHON).exists() and shutil.which("vdb_tool")):
        print("needs /usr/bin/python3 with pyopenvdb and vdb_tool (Debian libopenvdb-tools, python3-openvdb)")
        return 1
    try:
        import lagrange  # noqa: F401  (import before numba's TBB threading layer loads Debian's libtbb)
    except ImportError:
        print("needs adobe-lagrange (the test extra)")
        return 1
    sizes = [0.04] if args.quick else [0.04, 0.02, 0.01]
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        vdb.write(tmp / "warm.vdb", dense_level_set("sphere", 0.1))  # compile the kernels once
        vdb.read(tmp / "warm.vdb")
        jobs = [(shape, h, None) for shape in ("sphere", "torus") for h in sizes]
        jobs += [(p.stem, None, p) for p in args.grid]
        for shape, h, path in jobs:
            grid = dense_level_set(shape, h) if path is None else _surface(path)
            h = h if path is None else float(grid.voxel_size)
            for case in CASES:
                row = run_case(grid, case, tmp, args.repeats)
                row.update(shape=shape, voxel_size=h, leaves=grid.leaf_count,
                           active_voxels=grid.active_voxels)
                rows.append(row)
                print_row(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "repeats": args.repeats, "date": time.strftime("%Y-%m-%d %H:%M:%S"), "load": os.getloadavg()}
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    chart(rows, args.out.with_suffix(".png"))
    w = [r["ratios"]["write_time"] for r in rows]
    rd = [r["ratios"]["read_time"] for r in rows]
    s = [r["ratios"]["file_size"] for r in rows]
    print(f"write time ratio: max {max(w):.2f}x, median {np.median(w):.2f}x (bound 2x)")
    print(f"read time ratio:  max {max(rd):.2f}x, median {np.median(rd):.2f}x (own files, in process)")
    print(f"file size ratio:  max {max(s):.3f}x, median {np.median(s):.3f}x (bound 1.1x)")
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
