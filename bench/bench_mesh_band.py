"""The mesh conversion's band stage (exact distances and nearest triangles per band voxel),
in process, against a baseline build of the kernel, and the whole face-scan conversion
against ``vdb_tool -mesh2ls``.

In process: for each mesh at ``--n`` voxels across, the inputs ``mesh_to_sdf`` gives the
band stage (its triangles in index space) are captured once, then the stage's steps are
timed in turns (A B A B ...) with this checkout's ``_mesh_native`` and with the module
given as ``--baseline`` (a copy of ``_mesh_native*.so`` from an earlier build, loaded by
path under another name): ``band_distance`` on the same pairs, wall and CPU, median of
``--repeat`` turns; the outputs of the two are compared bit for bit. Whole process
(``--process``): ``distmap convert`` of the face scan at 512 and ``vdb_tool -read ...
-mesh2ls dim=512 width=3``, in turns, ``--pairs`` of each, median wall ratio.

Timings on a shared machine: the load average is recorded beside each figure. Writes
``bench/results/mesh_band.json`` and ``mesh_band.png``.

Run: ``python bench/bench_mesh_band.py --baseline /path/to/old/_mesh_native.so [--process]``.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
DATA = ROOT.parent / "shared" / "data" / "meshes"
MESHES = ["broken/face_open_scan.obj", "classic/armadillo.obj", "classic/stanford_bunny.obj",
          "classic/nefertiti.obj", "classic/fertility.off"]


def _load_native(path: str):
    loader = importlib.machinery.ExtensionFileLoader("baseline._mesh_native", path)
    spec = importlib.util.spec_from_file_location("baseline._mesh_native", path, loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


class _Captured(Exception):
    pass


def _band_inputs(path: Path, n: int):
    """The triangles and width mesh_to_sdf hands its band stage, and the pairs it builds."""
    from distmap.converters import _mesh_band as mb
    from distmap.converters import mesh as m
    from distmap.converters._kernels import topology as tk
    from distmap.converters._kernels import triangle_distance as td
    from distmap.formats import _grid_kernels as gk

    got = {}
    real = m._band

    def grab(tris, width, h, limit, box=None):
        got.update(tris=tris, width=float(width))
        raise _Captured

    m._band = grab
    try:
        m.mesh_to_sdf(m.load_mesh(path), resolution=n, half_width=3.0)
    except _Captured:
        pass
    finally:
        m._band = real
    tris, width = got["tris"], got["width"]
    lo, hi, blo, bhi = td.triangle_boxes(tris, width)
    counts = td.count_block_pairs(blo, bhi, tris, width)
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    keys, ptris = td.block_pairs(blo, bhi, offsets, gk.KEY_BIAS, gk.KEY_BITS, tris, width)
    ukeys, starts, order = tk.group_by_key(keys)
    args = (tris, lo, hi, td.triangle_planes(tris), mb._block_origins(ukeys), starts, ptris[order], width)
    return args, len(tris), len(ukeys), len(keys)


def _turn(mod, args):
    t, c = time.perf_counter(), time.process_time()
    out = mod.band_distance(*args)
    return time.perf_counter() - t, time.process_time() - c, out


def in_process(baseline: str, n: int, repeat: int) -> list[dict]:
    from distmap.converters._kernels import _mesh_native as current

    base = _load_native(baseline)
    rows = []
    for rel in MESHES:
        args, n_tris, n_blocks, n_pairs = _band_inputs(DATA / rel, n)
        times = {"baseline": [], "current": []}
        _turn(base, args), _turn(current, args)  # warm
        same = True
        for _ in range(repeat):
            for label, mod in (("baseline", base), ("current", current)):
                w, c, out = _turn(mod, args)
                times[label].append((w, c))
                if label == "baseline":
                    ref = out
                else:
                    same &= ref[0].tobytes() == out[0].tobytes() and np.array_equal(ref[1], out[1])
        row = {"mesh": rel, "n": n, "triangles": n_tris, "blocks": n_blocks, "pairs": n_pairs,
               "bit_identical": bool(same), "load": os.getloadavg()[0]}
        for label, ts in times.items():
            row[f"{label}_wall_s"] = float(np.median([w for w, _ in ts]))
            row[f"{label}_cpu_s"] = float(np.median([c for _, c in ts]))
        row["wall_ratio"] = row["current_wall_s"] / row["baseline_wall_s"]
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def whole_process(pairs: int) -> dict:
    face = DATA / "broken" / "face_open_scan.obj"
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    tmp = Path(tempfile.mkdtemp())
    ours = [sys.executable, "-m", "distmap", "convert", str(face), "-o", str(tmp / "x.vdb"), "--resolution", "512",
            "--half-width", "3", "--overwrite", "-q"]
    theirs = [shutil.which("vdb_tool") or "vdb_tool", "-read", str(face), "-mesh2ls", "dim=512", "width=3",
              "-write", str(tmp / "v.vdb")]
    subprocess.run(ours, env=env, check=True, cwd=ROOT.parent)  # warm (bytecode, page cache)
    runs = []
    for _ in range(pairs):
        pair = {}
        for label, cmd in (("distmap", ours), ("vdb_tool", theirs)):
            t = time.perf_counter()
            subprocess.run(cmd, env=env, check=True, cwd=ROOT.parent, stdout=subprocess.DEVNULL)
            pair[label] = time.perf_counter() - t
        pair["ratio"] = pair["vdb_tool"] / pair["distmap"]
        pair["load"] = os.getloadavg()[0]
        print(json.dumps(pair), flush=True)
        runs.append(pair)
    shutil.rmtree(tmp, ignore_errors=True)
    return {"pairs": runs, "median_ratio_vdb_over_distmap": float(np.median([r["ratio"] for r in runs]))}


def chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [Path(r["mesh"]).stem for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.bar(x - 0.2, [1e3 * r["baseline_wall_s"] for r in rows], 0.4, label="baseline")
    ax.bar(x + 0.2, [1e3 * r["current_wall_s"] for r in rows], 0.4, label="current")
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("band_distance wall, ms (median)")
    load = np.mean([r["load"] for r in rows])
    ax.set_title(f"band stage at {rows[0]['n']} voxels across (load {load:.1f})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="path of an earlier build's _mesh_native*.so")
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--process", action="store_true", help="also the whole face-scan conversion against vdb_tool")
    ap.add_argument("--pairs", type=int, default=5)
    a = ap.parse_args()
    out = {"in_process": in_process(a.baseline, a.n, a.repeat)}
    if a.process:
        out["whole_process"] = whole_process(a.pairs)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "mesh_band.json").write_text(json.dumps(out, indent=1) + "\n")
    chart(out["in_process"], RESULTS / "mesh_band.png")


if __name__ == "__main__":
    main()
