"""CSG and offsets as a user runs them: whole-process ``distmap csg`` / ``distmap offset``
against ``vdb_tool -union/-intersection/-difference`` and ``-dilate/-erode``, on the same
input grids, with each result's distance error against truth.

Cases (voxel 0.02, half-width 3):
* two overlapping spheres (radii 1 and 0.8, centres 0.9 apart): union, intersection,
  difference; truth analytic, seams included (tests/test_levelset/test_csg.py);
* a sphere and a box (union): truth ``min(sphere, box)`` where it is exact, outside both;
* a mesh grid (an L-shaped prism 1.8 x 1.8 x 0.9 with a concave edge, band 3): offsets
  of +-2, +-5, +-12 voxels; truth: brute-force point-triangle distance minus the offset,
  on the far side of the new surface where that is exact.

Each command runs ``--runs`` times in turns (ours, theirs, ours, ...); wall and CPU
(user + system of the child, ``os.wait4``) medians are kept, and the median of the pair
ratios. Run: ``python bench/bench_levelset_csg.py [--runs 3]``; writes
``bench/results/levelset_csg.json`` and ``levelset_csg.png``, with ``uptime`` before and
after: on a shared machine quote the load beside every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
sys.path.insert(0, str(REPO / "tests"))

H = 0.02


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _run(cmd: list[str]) -> tuple[float, float]:
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{cmd} failed: {err[-2000:]}")
    return wall, ru.ru_utime + ru.ru_stime


def _paired(ours: list[str], theirs: list[str], runs: int) -> dict:
    rows = []
    for _ in range(runs):
        a = _run(ours)
        b = _run(theirs)
        rows.append((a, b))
    wa = [r[0][0] for r in rows]
    ca = [r[0][1] for r in rows]
    wb = [r[1][0] for r in rows]
    cb = [r[1][1] for r in rows]
    return {"ours_wall_s": float(np.median(wa)), "ours_cpu_s": float(np.median(ca)),
            "vdb_tool_wall_s": float(np.median(wb)), "vdb_tool_cpu_s": float(np.median(cb)),
            "wall_ratio_median": float(np.median([x / y for x, y in zip(wa, wb)])),
            "cpu_ratio_median": float(np.median([x / y for x, y in zip(ca, cb)]))}


def _error(path: Path, truth, where=None, *, openvdb_like=None) -> float:
    """Max |value - truth| over the result's active voxels, in voxels. ``openvdb_like``: a
    grid whose transform the file shares; the file is then read by OpenVDB itself (Debian's
    pyopenvdb in a subprocess), an independent reader of vdb_tool's output."""
    from distmap.converters.dispatch import read_path

    if openvdb_like is None:
        g = read_path(path).surface
        ijk, v = g.active_ijk()
        transform, h = g.transform, g.voxel_size
    else:
        dump = path.with_suffix(".npz")
        subprocess.run(["/usr/bin/python3", str(REPO / "tests" / "pyopenvdb_dump.py"), str(path), str(dump)],
                       check=True, capture_output=True)
        with np.load(dump) as z:
            ijk, v = z["g0_ijk"], z["g0_values"]
        transform, h = openvdb_like.transform, openvdb_like.voxel_size
    x = transform.index_to_world(ijk)
    t = truth(x)
    sel = np.ones(len(v), bool) if where is None else where(x, t)
    return float(np.abs(v[sel] - t[sel]).max() / h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args(argv)
    from distmap.converters.implicit import Box, Sphere, implicit_to_sdf
    from distmap.converters.mesh import mesh_to_sdf
    from distmap.formats.grid import GridSet
    from distmap.formats.vdb import write
    from test_levelset.test_csg import two_spheres_truth
    from test_levelset.test_offset import l_prism, mesh_sd

    if shutil.which("vdb_tool") is None:
        print("needs vdb_tool on PATH", file=sys.stderr)
        return 2
    py = [sys.executable, "-m", "distmap"]
    out = {"uptime_before": _uptime(), "runs": args.runs, "voxel_size": H, "cases": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        a = implicit_to_sdf(Sphere(1.0), voxel_size=H)
        b = implicit_to_sdf(Sphere(0.8, center=(0.9, 0.0, 0.0)), voxel_size=H)
        box = implicit_to_sdf(Box(size=(1.2, 0.8, 0.6), center=(0.6, 0.3, 0.0)), voxel_size=H)
        for name, g in (("a", a), ("b", b), ("box", box)):
            write(tmp / f"{name}.vdb", GridSet([g]))
        v, f = l_prism()
        v = v * 2.0  # 0.9 thick: a shrink by 12 voxels leaves something
        mesh_grid = mesh_to_sdf(v, f, voxel_size=H).grid
        write(tmp / "mesh.vdb", GridSet([mesh_grid]))

        def box_sd(x):
            q = np.abs(x - np.array([0.6, 0.3, 0.0])) - np.array([0.6, 0.4, 0.3])
            return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0)

        # vdb_tool's "vdb=0,1" default takes the most recent grid first: b - a; ask for a - b.
        csg_cases = [("two spheres", "a", "b", op, vop, lambda x, op=op: two_spheres_truth(x, op), None)
                     for op, vop in (("union", "-union"), ("intersect", "-intersection"),
                                     ("subtract", "-difference"))]
        csg_cases.append(("sphere and box", "a", "box", "union", "-union",
                          lambda x: np.minimum(np.linalg.norm(x, axis=1) - 1.0, box_sd(x)),
                          lambda x, t: t > 0))
        for case, na, nb, op, vop, truth, where in csg_cases:
            ours, theirs = tmp / "ours.vdb", tmp / "theirs.vdb"
            t = _paired(py + ["csg", op, str(tmp / f"{na}.vdb"), str(tmp / f"{nb}.vdb"), "-o", str(ours),
                              "--overwrite"],
                        ["vdb_tool", "-read", str(tmp / f"{na}.vdb"), "-read", str(tmp / f"{nb}.vdb"), vop]
                        + (["vdb=1,0"] if vop == "-difference" else []) + ["-write", str(theirs)], args.runs)
            row = {"case": case, "op": f"csg {op}", **t, "ours_max_error_voxels": _error(ours, truth, where),
                   "vdb_tool_max_error_voxels": _error(theirs, truth, where, openvdb_like=a),
                   "error_where": "every band voxel" if where is None else "outside both (exact truth)"}
            out["cases"].append(row)
            print(json.dumps(row))

        def mesh_truth(d):
            def truth(x):
                from distmap.converters.dispatch import read_path

                g = read_path(tmp / "mesh.vdb").surface
                s = np.where(g.sample_trilinear(x) < 0, -1.0, 1.0)
                return s * mesh_sd(x, v, f) - d
            return truth

        for voxels in (2, -2, 5, -5, 12, -12):
            d = voxels * H
            ours, theirs = tmp / "ours.vdb", tmp / "theirs.vdb"
            vflag = "-dilate" if d > 0 else "-erode"
            t = _paired(py + ["offset", str(tmp / "mesh.vdb"), "--distance", repr(d), "-o", str(ours),
                              "--overwrite"],
                        ["vdb_tool", "-read", str(tmp / "mesh.vdb"), vflag, f"radius={abs(voxels)}", "-write",
                         str(theirs)], args.runs)
            far = (lambda x, t: t > 0) if d > 0 else (lambda x, t: t < 0)
            row = {"case": "L-prism mesh grid", "op": f"offset {voxels:+d} voxels", **t,
                   "ours_max_error_voxels": _error(ours, mesh_truth(d), far),
                   "vdb_tool_max_error_voxels": _error(theirs, mesh_truth(d), far, openvdb_like=mesh_grid),
                   "error_where": "far side of the new surface (exact truth)"}
            out["cases"].append(row)
            print(json.dumps(row))
    out["uptime_after"] = _uptime()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "levelset_csg.json").write_text(json.dumps(out, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return 0
    labels = [f"{c['case']}\n{c['op']}" for c in out["cases"]]
    xs = np.arange(len(labels))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(12, 8))
    ax1.bar(xs - 0.2, [c["ours_wall_s"] for c in out["cases"]], 0.4, label="distmap (whole process)")
    ax1.bar(xs + 0.2, [c["vdb_tool_wall_s"] for c in out["cases"]], 0.4, label="vdb_tool (whole process)")
    ax1.set_ylabel("wall s (median)")
    ax1.set_xticks(xs, labels, fontsize=7)
    ax1.legend()
    ax1.set_title(f"level-set CSG and offsets; load: {out['uptime_before'].split('load average:')[-1]}")
    ax2.bar(xs - 0.2, [c["ours_max_error_voxels"] for c in out["cases"]], 0.4, label="distmap")
    ax2.bar(xs + 0.2, [c["vdb_tool_max_error_voxels"] for c in out["cases"]], 0.4, label="vdb_tool")
    ax2.set_yscale("log")
    ax2.set_ylabel("max |error| vs truth, voxels")
    ax2.set_xticks(xs, labels, fontsize=7)
    ax2.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "levelset_csg.png", dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
