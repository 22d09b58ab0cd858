"""Where each level-set command's whole-process time goes, beside vdb_tool's.

For each command of issue 19 (csg, offset, filter, resample, lod, fog, segment, clip) on the
inputs of the other ``bench_levelset_*`` scripts, three figures:

* ``distmap_wall_s`` and ``vdb_tool_wall_s``: whole processes, in turn (``bench/_process.py``
  ``paired``, medians), the way a user runs them (``python -m distmap ...``, bytecode
  cached: ``PYTHONDONTWRITEBYTECODE`` unset);
* ``numpy_floor_s``: ``python -c "import numpy"``, timed beside them: what no change inside
  distmap can go below;
* ``phases``: one run inside a probe process (this file with ``--probe``), which runs the
  command twice through ``distmap.cli.main``: the first run pays the imports, the second
  is timed phase by phase (reading, writing, the exact re-distancing kernel
  ``levelset._redistance._run``, the offset's closest-point extension kernel, the filter's
  zero-set movement report, and the rest). ``imports_s`` is the first run's time (from the
  probe's start, ``distmap.cli`` included) less the second's: the imports, and what a first
  call pays once (page faults of fresh allocations, OpenMP's thread start); ``interpreter_s``
  the whole-process wall less that first run (noisy: two different processes). The second
  run's phases are a warm process's, so they can fall below the first run's.

The phases are what the issue's speed criterion leaves to this branch: everything but the
re-distancing kernel. Run: ``.venv/bin/python bench/bench_levelset_breakdown.py [--runs N]
[--only SUBSTRING]``. Writes ``bench/results/levelset_breakdown.json`` and ``.png``; the
machine is shared, so the JSON records ``uptime`` before and after.
"""

from __future__ import annotations

import sys
import time

if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "--probe":
    # The probe: as little as possible before distmap's own imports.
    _T0 = time.perf_counter()
    _OUT, _ARGV = sys.argv[2], sys.argv[3:]
    import json as _json

    from distmap import cli as _cli

    def _once():
        t = time.perf_counter()
        rc = _cli.main(list(_ARGV))
        if rc != 0:
            raise SystemExit(f"exit {rc}: {_ARGV}")
        return time.perf_counter() - t

    _once()
    first = time.perf_counter() - _T0  # the cli import counts with the first run
    spent: dict[str, float] = {}

    def _wrap(mod, name, key):
        f = getattr(mod, name)

        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                spent[key] = spent.get(key, 0.0) + time.perf_counter() - t
        setattr(mod, name, timed)

    from distmap.converters import dispatch as _dispatch

    _wrap(_dispatch, "read_path", "read_s")
    _wrap(_dispatch, "write_path", "write_s")
    if "distmap.levelset._redistance" in sys.modules:
        _wrap(sys.modules["distmap.levelset._redistance"], "_run", "redistance_kernel_s")
    if "distmap.levelset._offset_native" in sys.modules:
        _wrap(sys.modules["distmap.levelset._offset_native"], "extend", "offset_extend_kernel_s")
    if "distmap.levelset.filter" in sys.modules:
        _wrap(sys.modules["distmap.levelset.filter"], "zero_set_movement", "filter_movement_report_s")
    second = _once()
    spent["rest_s"] = second - sum(spent.values())
    with open(_OUT, "w") as fh:
        _json.dump({"first_run_s": first, "second_run_s": second, "imports_s": first - second, **spent}, fh)
    raise SystemExit(0)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
RESULTS = HERE / "results"
DATA = REPO.parent / "shared" / "data"
PY = sys.executable
H = 0.02
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}

sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "tests"))
import _process  # noqa: E402


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _inputs(tmp: Path) -> None:
    """The inputs of bench_levelset_resample (sphere, CT head), _csg (spheres a, b, box,
    L-prism mesh grid) and _fog (two spheres united by vdb_tool)."""
    from conftest import dense_sphere_grid
    from test_levelset.test_offset import l_prism

    from distmap.converters.dispatch import read_path, write_path
    from distmap.converters.implicit import Box, Sphere, implicit_to_sdf
    from distmap.converters.mesh import mesh_to_sdf
    from distmap.formats.grid import GridSet

    write_path(tmp / "sphere.vdb", GridSet([dense_sphere_grid(radius=1.0, voxel_size=H, half_width=3.0)]))
    subprocess.run([PY, "-m", "distmap", "convert", str(DATA / "scans/headsq_quarter/quarter.nhdr"), "--iso", "500",
                    "-o", str(tmp / "ct.vdb"), "-q"], check=True, env=ENV)
    write_path(tmp / "ct.vdb", GridSet([read_path(tmp / "ct.vdb").surface]))
    write_path(tmp / "a.vdb", GridSet([implicit_to_sdf(Sphere(1.0), voxel_size=H)]))
    write_path(tmp / "b.vdb", GridSet([implicit_to_sdf(Sphere(0.8, center=(0.9, 0.0, 0.0)), voxel_size=H)]))
    write_path(tmp / "box.vdb", GridSet([implicit_to_sdf(Box(size=(1.2, 0.8, 0.6), center=(0.6, 0.3, 0.0)),
                                                         voxel_size=H)]))
    v, f = l_prism()
    write_path(tmp / "mesh.vdb", GridSet([mesh_to_sdf(v * 2.0, f, voxel_size=H).grid]))
    subprocess.run(["vdb_tool", "-quiet", "-sphere", "voxel=0.02", "radius=1", "-sphere", "voxel=0.02", "radius=0.8",
                    "center=(0.9,0,0)", "-union", "-write", "two_spheres.vdb"], cwd=tmp, check=True)


def _cases(tmp: Path) -> list[tuple[str, list[str], list[str]]]:
    """(name, distmap arguments, vdb_tool command), run in ``tmp``."""
    from distmap.converters.dispatch import read_path
    from distmap.formats.grid import Grid, GridSet
    from distmap.levelset.resample import scaled_transform

    import numpy as np

    from distmap.converters.dispatch import write_path

    out = []
    for op, vop in (("union", ["-union"]), ("intersect", ["-intersection"]), ("subtract", ["-difference", "vdb=1,0"])):
        out.append((f"csg {op} spheres", ["csg", op, "a.vdb", "b.vdb", "-o", "o.vdb"],
                    ["-read", "a.vdb", "-read", "b.vdb", *vop, "-write", "v.vdb"]))
    out.append(("csg union sphere box", ["csg", "union", "a.vdb", "box.vdb", "-o", "o.vdb"],
                ["-read", "a.vdb", "-read", "box.vdb", "-union", "-write", "v.vdb"]))
    for vox in (2, -2, 5, -5, 12, -12):
        out.append((f"offset {vox:+d} vox", ["offset", "mesh.vdb", "--distance", repr(vox * H), "-o", "o.vdb"],
                    ["-read", "mesh.vdb", "-dilate" if vox > 0 else "-erode", f"radius={abs(vox)}", "-write", "v.vdb"]))
    for src in ("sphere", "ct"):
        for mode, flag in (("mean", "-mean"), ("gaussian", "-gauss"), ("median", "-median")):
            out.append((f"filter {mode} {src}", ["filter", f"{src}.vdb", "--mode", mode, "--width", "1", "-o", "o.vdb"],
                        ["-read", f"{src}.vdb", flag, "size=1", "iter=1", "-write", "v.vdb"]))
        g = read_path(tmp / f"{src}.vdb").surface
        for fac in (0.5, 1.7, 3.0):
            if src == "ct" and fac == 0.5:
                continue  # 10+ s of kernel under load, nothing else in it
            t = scaled_transform(g.transform, g.voxel_size * fac)
            bg = g.half_width * g.voxel_size * fac
            target = f"{src}_target_{fac}.vdb"
            write_path(tmp / target, GridSet([Grid(np.zeros((1, 3), int), np.full((1, 8, 8, 8), bg, np.float32),
                                                   transform=t, background=bg, name="target")]))
            out.append((f"resample {fac} {src}",
                        ["resample", f"{src}.vdb", "--voxel-size", repr(g.voxel_size * fac), "-o", "o.vdb"],
                        ["-read", target, "-read", f"{src}.vdb", "-resample", "vdb=0,1", "-write", "v.vdb"]))
        out.append((f"lod 5 {src}", ["lod", f"{src}.vdb", "--levels", "5", "-o", "o.vdb"],
                    ["-read", f"{src}.vdb", "-multires", "levels=4", "-write", "v.vdb"]))
    out.append(("fog two spheres", ["fog", "two_spheres.vdb", "-o", "o.vdb"],
                ["-read", "two_spheres.vdb", "-ls2fog", "-write", "v.vdb"]))
    out.append(("segment two spheres", ["segment", "two_spheres.vdb", "-o", "o.vdb"],
                ["-read", "two_spheres.vdb", "-segment", "-write", "v.vdb"]))
    lo, hi = read_path(tmp / "two_spheres.vdb").grids[0].bbox_world
    box = (*(lo - 1.0), hi[0] + 1.0, hi[1] + 1.0, 0.5 * (lo[2] + hi[2]))  # bench_levelset_fog's lower half
    out.append(("clip two spheres", ["clip", "two_spheres.vdb", "--bbox", *map(str, box), "--cut", "openvdb",
                                     "-o", "o.vdb"],
                ["-read", "two_spheres.vdb", "-clip", "bbox=({},{},{}),({},{},{})".format(*box), "-write", "v.vdb"]))
    return out


def _run_case(name, ours, theirs, tmp: Path, runs: int) -> dict:
    dm = [PY, "-m", "distmap", *ours, "-q", "--overwrite"]
    vt = ["vdb_tool", "-quiet", *theirs]
    cwd = os.getcwd()
    os.chdir(tmp)
    try:
        r = _process.paired(dm, vt, runs=runs, warmup=1, env_a=ENV)
        floor = _process.time_process([PY, "-c", "import numpy"], runs=runs, warmup=0, env=ENV)
        probe = tmp / "probe.json"
        subprocess.run([PY, str(Path(__file__).resolve()), "--probe", str(probe), *ours, "-q", "--overwrite"],
                       check=True, env=ENV)
        phases = json.loads(probe.read_text())
    finally:
        os.chdir(cwd)
    phases["interpreter_s"] = r["a"]["wall_s"] - phases["first_run_s"]
    row = {"case": name, "distmap_wall_s": r["a"]["wall_s"], "vdb_tool_wall_s": r["b"]["wall_s"],
           "wall_ratio": r["wall_ratio"], "numpy_floor_s": floor["wall_s"], "phases": phases,
           "distmap": " ".join(dm[1:]), "vdb_tool": " ".join(vt), "load_before": r["load_before"],
           "load_after": r["load_after"]}
    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()
                      if k not in ("distmap", "vdb_tool", "phases")}),
          json.dumps({k: round(v, 3) for k, v in phases.items()}), flush=True)
    return row


PHASES = ["imports_s", "read_s", "write_s", "redistance_kernel_s", "offset_extend_kernel_s",
          "filter_movement_report_s", "rest_s"]


def _chart(report: dict, path: Path) -> None:
    """Each command in units of vdb_tool's whole-process wall time: the numpy floor, then the
    probe's phases stacked (imports and first-call costs, then the warm run's phases), and
    the whole-process ratio as a marker (the phases come from one run: under load they need
    not add up to it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = report["cases"]
    x = np.arange(len(rows))
    ref = np.array([r["vdb_tool_wall_s"] for r in rows])
    fig, ax = plt.subplots(figsize=(15, 5.5))
    bottom = np.array([r["numpy_floor_s"] for r in rows]) / ref
    ax.bar(x, bottom, 0.6, color="0.8", label='python -c "import numpy"')
    for ph in PHASES:
        v = np.array([max(r["phases"].get(ph, 0.0), 0.0) for r in rows]) / ref
        ax.bar(x, v, 0.6, bottom=bottom, label=ph.removesuffix("_s").replace("_", " "))
        bottom += v
    ax.scatter(x, [r["wall_ratio"] for r in rows], marker="D", color="k", zorder=3,
               label="whole process / vdb_tool (median of pairs)")
    ax.axhline(1.5, color="r", ls="--", lw=1, label="1.5x vdb_tool (issue 19)")
    ax.set_xticks(x, [r["case"] for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("seconds / vdb_tool's whole-process seconds")
    ax.set_title("distmap level-set commands by phase, in vdb_tool's time (load "
                 f"{report['uptime_before'].split('average:')[-1].strip()} -> "
                 f"{report['uptime_after'].split('average:')[-1].strip()})", fontsize=9)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--only", help="run the cases whose name contains this")
    args = ap.parse_args(argv)
    report = {"uptime_before": _uptime(), "cpus": os.cpu_count(), "runs": args.runs,
              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cases": []}
    with tempfile.TemporaryDirectory(prefix="bench_ls_breakdown_") as d:
        tmp = Path(d)
        _inputs(tmp)
        for name, ours, theirs in _cases(tmp):
            if args.only and args.only not in name:
                continue
            report["cases"].append(_run_case(name, ours, theirs, tmp, args.runs))
    report["uptime_after"] = _uptime()
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / ("levelset_breakdown.json" if not args.only else "levelset_breakdown_partial.json")
    out.write_text(json.dumps(report, indent=2))
    _chart(report, out.with_suffix(".png"))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
