"""The batch acceptance run: every shared mesh, CAD part and scan plus corrupt files.

Through the command line, as a user would run it:

1. ``distmap batch meshes cad scans corrupt -o OUT -j 2 --resolution R`` into a fresh
   folder: it must finish, convert every good asset, record each failure with a
   readable reason and exit non-zero (the corrupt files fail);
2. the same command again: nothing converted (every asset up to date, the failures
   cached), and how long that takes;
3. the same batch on a 2-worker Dask ``LocalCluster`` (127.0.0.1) into another folder,
   and every grid of every converted asset compared with the local run's
   (:meth:`Grid.equals`: leaves, masks, tiles, values bit for bit).

Writes ``bench/results/batch_acceptance.json`` (counts, failures with their reasons,
wall times, the load average before and after each step, ``uptime`` at the start
and the end, the commit and the files that differed from it) after every step, so
a run stopped part way keeps what it measured, and prints a summary. It asserts
nothing: the numbers are for the record.

    nice -n 10 python bench/bench_batch_acceptance.py [--resolution 128] [--jobs 2] [--no-thumbnails]
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = REPO.parent / "shared" / "data"


def _corrupt(folder: Path) -> list[str]:
    """A few deliberately broken files, one per kind of damage."""
    folder.mkdir(parents=True, exist_ok=True)
    bunny = (DATA / "meshes" / "classic" / "bob_small.ply").read_bytes()
    files = {
        "bad_index.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",  # a face names a missing vertex
        "truncated.ply": bunny[: len(bunny) // 3],  # cut off mid-body
        "empty.stl": b"",
        "garbage.step": b"ISO-10303-21;\nHEADER;\nthis is not STEP\n",
        "not_gzip.nii.gz": b"\x00" * 512,
        "text.slc": gzip.compress(b"hello")[:8],
    }
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return sorted(files)


def _cli(args: list[str], log: Path) -> tuple[int, float, str]:
    t = time.perf_counter()
    with open(log, "w") as fh:
        rc = subprocess.run([sys.executable, "-m", "distmap.cli", "batch", *args], stdout=fh,
                            stderr=subprocess.STDOUT, cwd=REPO.parent, check=False).returncode
    return rc, time.perf_counter() - t, log.read_text()


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()


def _tree() -> dict:
    """The commit of the tree that runs and the files that differ from it."""
    def git(*a):
        return subprocess.run(["git", *a], capture_output=True, text=True, cwd=REPO, check=False).stdout.strip()

    return {"head": git("rev-parse", "HEAD"), "modified": git("status", "--short", "--untracked-files=no").splitlines()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per asset")
    ap.add_argument("--no-thumbnails", action="store_true", help="skip the thumbnails (a loaded machine)")
    ap.add_argument("--work", type=Path, default=None, help="folder for the outputs (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)

    work = args.work or Path(tempfile.mkdtemp(prefix="distmap-acceptance-"))
    corrupt = _corrupt(work / "corrupt")
    sources = [str(DATA / "meshes"), str(DATA / "cad"), str(DATA / "scans"), str(work / "corrupt")]
    common = ["--resolution", str(args.resolution), "--timeout", str(args.timeout), "-q"]
    common += ["--no-thumbnails"] if args.no_thumbnails else []
    res: dict = {"resolution": args.resolution, "jobs": args.jobs, "thumbnails": not args.no_thumbnails, "sources": sources, "corrupt_files": corrupt,
                 "cpus": os.cpu_count(), "work": str(work)}

    res["tree"] = _tree()
    res["uptime_start"] = _uptime()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "batch_acceptance.json"

    def save(step: str) -> None:
        res["steps_done"] = [*res.get("steps_done", []), step]
        res["uptime_end"] = _uptime()
        path.write_text(json.dumps(res, indent=2))

    local = work / "local"
    res["load_before_local"] = os.getloadavg()
    rc, dt, text = _cli([*sources, "-o", str(local), "-j", str(args.jobs), *common], work / "local.log")
    s = _summary(local)
    res["local"] = {"exit_code": rc, "wall_seconds": dt, "counts": s["counts"], "load_after": os.getloadavg(),
                    "converted": sorted(a["name"] for a in s["assets"] if a["status"] == "converted"),
                    "failures": {a["name"]: {"source": a["source"], "error": a.get("error")}
                                 for a in s["assets"] if a["status"] == "failed"},
                    "convert_seconds": {a["name"]: round((a.get("stages") or {}).get("convert_s", 0.0), 2)
                                        for a in s["assets"] if a["status"] == "converted"},
                    "last_line": text.strip().splitlines()[-2:]}
    print(f"local: exit {rc}, {dt:.0f} s, {s['counts']}", flush=True)
    save("local")

    rc2, dt2, text2 = _cli([*sources, "-o", str(local), "-j", str(args.jobs), *common], work / "rerun.log")
    s2 = _summary(local)
    res["rerun"] = {"exit_code": rc2, "wall_seconds": dt2, "counts": s2["counts"], "load_after": os.getloadavg(),
                    "converted": s2["counts"]["converted"],
                    "failed_cached": sum(1 for a in s2["assets"] if a["status"] == "failed" and a.get("cached")),
                    "failed_redone": sorted(a["name"] for a in s2["assets"]
                                            if a["status"] == "failed" and not a.get("cached"))}
    print(f"re-run: exit {rc2}, {dt2:.1f} s, {s2['counts']}", flush=True)
    save("rerun")

    from distributed import LocalCluster

    from distmap.converters.dispatch import read_path

    dask_out = work / "dask"
    with LocalCluster(n_workers=args.jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0", silence_logs=50) as cluster:
        rc3, dt3, _ = _cli([*sources, "-o", str(dask_out), "--scheduler", cluster.scheduler_address,
                            *common], work / "dask.log")
    s3 = _summary(dask_out)
    by = {a["name"]: a for a in s3["assets"]}
    same, differ, missing = [], [], []
    for a in s["assets"]:
        if a["status"] != "converted":
            continue
        b = by.get(a["name"])
        if b is None or b["status"] != "converted":
            missing.append(a["name"])
            continue
        ga, gb = read_path(local / a["output"]), read_path(dask_out / b["output"])
        ok = list(ga) == list(gb) and all(ga[n].equals(gb[n]) for n in ga)
        (same if ok else differ).append(a["name"])
    res["dask"] = {"exit_code": rc3, "wall_seconds": dt3, "counts": s3["counts"], "load_after": os.getloadavg(),
                   "identical_grids": len(same), "different_grids": differ, "not_converted_on_dask": missing,
                   "same_failures": sorted(n for n, a in by.items() if a["status"] == "failed")
                   == sorted(res["local"]["failures"])}
    print(f"dask: exit {rc3}, {dt3:.0f} s, {s3['counts']}; identical {len(same)}, different {differ}, "
          f"missing {missing}", flush=True)

    save("dask")
    print("failures:")
    for n, f in res["local"]["failures"].items():
        print(f"  {n}: {f['error']}")
    print(f"results: {path}")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
