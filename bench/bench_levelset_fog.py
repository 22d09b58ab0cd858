"""Fog, segment and clip as a user runs them: whole-process ``distmap fog|segment|clip``
against ``vdb_tool -ls2fog|-segment|-clip`` on the same ``.vdb`` inputs, and how far
the results agree with OpenVDB's.

Cases (the issue's): two overlapping spheres (radii 1 and 0.8, centres 0.9 apart,
voxel 0.02, united by ``vdb_tool -union``), a sphere and a box (``-platonic faces=6``),
a classic mesh (the Stanford bunny, 256 voxels across, by ``distmap convert``: it has holes,
which ``vdb_tool -mesh2ls``'s flood fill leaks through) and a
CT scan (``CT_pitch.nii.gz`` converted by ``distmap convert``, its level set alone).
Every input is written once to ``--work``; both tools then read that same file.

Timing: each command is started as a process (``subprocess``; start-up, reading and
writing included; Python's bytecode cached, as for an installed distmap), A and B in
turns (A B A B ...), ``--runs`` pairs; wall seconds by a
monotonic clock around the child, CPU seconds (user + system) from ``os.wait4``. The
median of the pair ratios is reported. ``clip`` is timed both ways: ``--cut openvdb``
(what ``vdb_tool -clip`` does, the pair compared) and the default ``closed`` cut.

Agreement with OpenVDB, per operation:
* fog: max |distmap - OpenVDB| over every leaf voxel and tile, and the difference in
  active voxels (0 and 0 when bit for bit);
* segment: pieces found by each, and per piece (matched by size) the active voxel
  difference (distmap's pieces drop the band voxels OpenVDB copies from a neighbour
  piece's side);
* clip (openvdb cut): max |difference| over the input's whole box and the difference
  in active voxels.

Run: ``python bench/bench_levelset_fog.py [--runs 3]``; writes
``bench/results/levelset_fog.json`` and ``bench/results/levelset_fog.png``. The machine
load (``uptime``) is recorded before and after: on a shared machine quote it beside
every figure.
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

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"
DISTMAP = [sys.executable, "-m", "distmap"]


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _env(work: Path) -> dict:
    """The environment of the timed commands: Python may cache its bytecode (in
    ``work``, not the checkout), as it does for an installed distmap; a machine that
    sets PYTHONDONTWRITEBYTECODE would otherwise time the compiler on every run."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(work / "pycache")
    return env


def _run(cmd: list[str], cwd: Path) -> tuple[float, float]:
    """(wall s, cpu s) of one whole process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(cwd))
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{cmd} exited {p.returncode}")
    return wall, ru.ru_utime + ru.ru_stime


def _paired(a: list[str], b: list[str], cwd: Path, runs: int) -> dict:
    _run(a, cwd)  # warm-up: file cache, bytecode
    _run(b, cwd)
    wa, ca, wb, cb = [], [], [], []
    for _ in range(runs):
        w, c = _run(a, cwd)
        wa.append(w)
        ca.append(c)
        w, c = _run(b, cwd)
        wb.append(w)
        cb.append(c)
    wa, ca, wb, cb = map(np.array, (wa, ca, wb, cb))
    return {
        "distmap_wall_s": float(np.median(wa)), "vdb_tool_wall_s": float(np.median(wb)),
        "distmap_cpu_s": float(np.median(ca)), "vdb_tool_cpu_s": float(np.median(cb)),
        "wall_ratio": float(np.median(wa / wb)), "cpu_ratio": float(np.median(ca / cb)),
        "runs": runs,
    }


def _vdb_tool(*args, cwd: Path) -> None:
    subprocess.run(["vdb_tool", *args], cwd=cwd, check=True, capture_output=True, timeout=600)


def _inputs(work: Path) -> dict[str, Path]:
    from distmap.converters.dispatch import read_path, write_path
    from distmap.formats.grid import GridSet

    work.mkdir(parents=True, exist_ok=True)
    out = {}
    p = work / "two_spheres.vdb"
    if not p.exists():
        _vdb_tool("-sphere", "voxel=0.02", "radius=1", "-sphere", "voxel=0.02", "radius=0.8", "center=(0.9,0,0)",
                  "-union", "-write", p.name, cwd=work)
    out["two_spheres"] = p
    p = work / "sphere_box.vdb"
    if not p.exists():
        _vdb_tool("-sphere", "voxel=0.02", "radius=1", "-platonic", "faces=6", "voxel=0.02", "scale=1.2",
                  "center=(1,0,0)", "-union", "-write", p.name, cwd=work)
    out["sphere_box"] = p
    p = work / "bunny.vdb"
    if not p.exists():
        # distmap's robust sign: the bunny has holes, which OpenVDB's flood fill leaks
        # through (its -mesh2ls grid has hundreds of scattered "interiors").
        full = work / "bunny_full.vdb"
        subprocess.run([*DISTMAP, "convert", str(DATA / "meshes/classic/stanford_bunny.obj"), "-o", str(full),
                        "--resolution", "256", "-q"], check=True, timeout=1200)
        write_path(p, GridSet([read_path(full)["surface"]]))
    out["bunny"] = p
    p = work / "ct.vdb"
    if not p.exists():
        full = work / "ct_full.vdb"
        subprocess.run([*DISTMAP, "convert", str(DATA / "scans/CT_pitch.nii.gz"), "-o", str(full), "-q"],
                       check=True, timeout=1200)
        write_path(p, GridSet([read_path(full)["surface"]]))
    out["ct_scan"] = p
    return out


def _lower_half(path: Path) -> tuple[float, ...]:
    """A world box holding the lower half (in z) of the grid's active box."""
    from distmap.converters.dispatch import read_path

    lo, hi = read_path(path).grids[0].bbox_world
    mid = 0.5 * (lo[2] + hi[2])
    return (*(lo - 1.0), hi[0] + 1.0, hi[1] + 1.0, mid)


def _agree_fog(ours: Path, theirs: Path) -> dict:
    from distmap.converters.dispatch import read_path

    a, b = read_path(ours)["density"], read_path(theirs).grids[0]
    same_leaves = np.array_equal(a.leaf_origins, b.leaf_origins)
    diff = float(np.abs(a.leaf_values - b.leaf_values).max()) if same_leaves and a.leaf_count else None
    return {"max_abs_diff": diff, "same_leaves": bool(same_leaves),
            "same_tiles": bool(np.array_equal(a.tile_origins, b.tile_origins)),
            "active_voxel_diff": int(a.active_voxels - b.active_voxels)}


def _agree_segment(ours: Path, theirs: Path) -> dict:
    from distmap.converters.dispatch import read_path

    a = sorted((g.active_voxels for g in read_path(ours).grids), reverse=True)
    b = sorted((g.active_voxels for g in read_path(theirs).grids), reverse=True)
    n = min(len(a), len(b))
    return {"pieces": len(a), "openvdb_pieces": len(b),
            "active_voxel_diff": [int(x - y) for x, y in zip(a[:n], b[:n])],
            "active_voxels": a[:n], "openvdb_active_voxels": b[:n]}


def _agree_clip(ours: Path, theirs: Path, source: Path) -> dict:
    from distmap.converters.dispatch import read_path

    a, b = read_path(ours).grids[0], read_path(theirs).grids[0]
    src = read_path(source).grids[0]
    ijk = np.concatenate([src.active_ijk()[0], a.active_ijk()[0], b.active_ijk()[0]])
    return {"max_abs_diff": float(np.abs(a.values_at_ijk(ijk) - b.values_at_ijk(ijk)).max()),
            "active_voxel_diff": int(a.active_voxels - b.active_voxels),
            "active_state_mismatches": int(np.count_nonzero(a.is_active_ijk(ijk) != b.is_active_ijk(ijk)))}


def _agree_closed(src: Path, box, work: Path) -> dict:
    """The closed cut against OpenVDB's clip: the cut faces' band it adds, and the
    voxels where its value is a lower bound (outside, near the rims)."""
    from distmap.converters.dispatch import read_path

    r = subprocess.run([*DISTMAP, "clip", src.name, "--bbox", *map(str, box), "-o", "d_clipc.vdb", "--overwrite",
                        "--json"], cwd=work, check=True, capture_output=True, text=True, timeout=600)
    summary = json.loads(r.stdout)
    ours = read_path(work / "d_clipc.vdb").grids[0]
    theirs = read_path(work / "v_clip.vdb").grids[0]
    return {"lower_bound_voxels": summary["lower_bound_voxels"], "active_voxels": ours.active_voxels,
            "openvdb_active_voxels": theirs.active_voxels,
            "active_voxel_diff": int(ours.active_voxels - theirs.active_voxels)}


def _chart(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['case']}\n{r['op']}" for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 0.9 * len(rows)), 4.2))
    for ax, key, title in ((axes[0], "wall_ratio", "wall"), (axes[1], "cpu_ratio", "CPU (user + system)")):
        ax.bar(x, [r[key] for r in rows], color=["#4477aa" if r[key] <= 1.5 else "#cc6677" for r in rows])
        ax.axhline(1.5, color="k", lw=0.8, ls="--")
        ax.axhline(1.0, color="grey", lw=0.5)
        ax.set_xticks(x, labels, fontsize=7, rotation=60, ha="right")
        ax.set_ylabel("distmap / vdb_tool, whole process")
        ax.set_title(title)
    fig.suptitle("distmap fog / segment / clip vs vdb_tool (median of paired runs; dashed: 1.5x)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/distmap_bench_levelset_fog"))
    ap.add_argument("--out", type=Path, default=RESULTS / "levelset_fog.json")
    ap.add_argument("--cases", nargs="*", default=None)
    args = ap.parse_args(argv)
    work = args.work
    inputs = _inputs(work)
    if args.cases:
        inputs = {k: v for k, v in inputs.items() if k in args.cases}
    up_before = _uptime()
    rows = []
    for case, src in inputs.items():
        from distmap.converters.dispatch import read_path

        g = read_path(src).grids[0]
        info = {"case": case, "input": src.name, "active_voxels": g.active_voxels, "voxel_size": g.voxel_size}
        box = _lower_half(src)
        vbox = "bbox=({},{},{}),({},{},{})".format(*box)
        ops = {
            "fog": ([*DISTMAP, "fog", src.name, "-o", "d_fog.vdb", "--overwrite", "-q"],
                    ["vdb_tool", "-read", src.name, "-ls2fog", "-write", "v_fog.vdb"],
                    lambda: _agree_fog(work / "d_fog.vdb", work / "v_fog.vdb")),
            "segment": ([*DISTMAP, "segment", src.name, "-o", "d_seg.vdb", "--overwrite", "-q"],
                        ["vdb_tool", "-read", src.name, "-segment", "-write", "v_seg.vdb"],
                        lambda: _agree_segment(work / "d_seg.vdb", work / "v_seg.vdb")),
            "clip_openvdb": ([*DISTMAP, "clip", src.name, "--bbox", *map(str, box), "--cut", "openvdb",
                              "-o", "d_clip.vdb", "--overwrite", "-q"],
                             ["vdb_tool", "-read", src.name, "-clip", vbox, "-write", "v_clip.vdb"],
                             lambda: _agree_clip(work / "d_clip.vdb", work / "v_clip.vdb", src)),
            "clip_closed": ([*DISTMAP, "clip", src.name, "--bbox", *map(str, box), "-o", "d_clipc.vdb",
                             "--overwrite", "-q"],
                            ["vdb_tool", "-read", src.name, "-clip", vbox, "-write", "v_clip.vdb"],
                            lambda: _agree_closed(src, box, work)),
        }
        for op, (a, b, agree) in ops.items():
            t = _paired(a, b, work, args.runs)
            row = {**info, "op": op, **t, "agreement": agree()}
            print(json.dumps(row), flush=True)
            rows.append(row)
    result = {
        "benchmark": "levelset_fog", "uptime_before": up_before, "uptime_after": _uptime(),
        "cpus": os.cpu_count(), "python": platform.python_version(),
        "vdb_tool": subprocess.run(["vdb_tool", "-version"], capture_output=True, text=True).stdout.strip(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    _chart(rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
