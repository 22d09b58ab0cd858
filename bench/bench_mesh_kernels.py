"""In-process time of the mesh kernels on the stages of a conversion, warm.

The kernels of :mod:`distmap.converters._kernels` (band pairs and distances, BVH build
and queries, fast and exact winding numbers, pseudonormal signs, topology tables) on
the inputs a conversion at ``--n`` voxels across gives them, each run once to warm up
(a numba checkout compiles then) and timed as the best of ``--repeat``. Run it with
this checkout's interpreter and, for the numba kernels before the port, with another
checkout's (``--label before``, e.g. ``/work/main/.venv/bin/python
bench/bench_mesh_kernels.py --label before``); each run merges its column into
``bench/results/mesh_kernels.json`` and redraws ``mesh_kernels.png`` (before / after
per kernel). Load average is recorded with each column.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _best(fn, *a, repeat):
    fn(*a)
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        r = fn(*a)
        best = min(best, time.perf_counter() - t)
    return r, best


def measure(path: Path, n: int, repeat: int) -> dict:
    from distmap.converters import mesh as M
    from distmap.converters._kernels import bvh as kb
    from distmap.converters._kernels import pseudonormal as kp
    from distmap.converters._kernels import topology as ktp
    from distmap.converters._kernels import triangle_distance as kt
    from distmap.converters._kernels import winding as kw
    from distmap.converters._topology import Topology
    from distmap.formats import _grid_kernels as gk

    mesh = M.load_mesh(path)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    h = float(np.max(v.max(0) - v.min(0))) / n
    times = {}
    tris, times["triangle_corners"] = _best(ktp.triangle_corners, v, f, h, repeat=repeat)
    width = 3.0
    t3 = tris.reshape(-1, 3, 3)
    lo, hi = np.ascontiguousarray(t3.min(1)), np.ascontiguousarray(t3.max(1))
    blo = np.ceil(lo - width).astype(np.int64) >> 3
    bhi = np.floor(hi + width).astype(np.int64) >> 3
    counts, times["count_block_pairs"] = _best(kt.count_block_pairs, blo, bhi, tris, width, repeat=repeat)
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    (keys, ptris), times["block_pairs"] = _best(kt.block_pairs, blo, bhi, offsets, gk.KEY_BIAS, gk.KEY_BITS, tris,
                                                width, repeat=repeat)
    (ukeys, starts, order), times["group_by_key"] = _best(ktp.group_by_key, keys, repeat=repeat)
    ptris = ptris[order]
    origins = M._block_origins(ukeys)
    planes = kt.triangle_planes(tris)
    (dist, nearest), times["band_distance"] = _best(kt.band_distance, tris, lo, hi, planes, origins, starts, ptris,
                                                    width, repeat=repeat)
    tree, times["build_bvh"] = _best(kb.build_bvh, lo, hi, 8, repeat=repeat)
    topo = Topology(v / h, f)
    fn, en, cn = topo.pseudonormals()
    _, times["pseudonormal_signs"] = _best(kp.pseudonormal_signs, origins, nearest, tris, fn, en, cn, repeat=repeat)
    mom, times["winding_moments"] = _best(kw.winding_moments, tris, *tree, repeat=repeat)
    leaf, node = kw.pack_winding_tree(tris, tree[5], *mom)
    centres = np.ascontiguousarray(origins + 3.5)
    _, times["fast_winding_packed"] = _best(kw.fast_winding_packed, centres, leaf, tree[2], tree[3], tree[4], node,
                                            2.0, repeat=repeat)
    _, times["nearest_triangles"] = _best(kb.nearest_triangles, centres, tris, *tree, np.inf, repeat=repeat)
    _, times["self_intersecting"] = _best(kb.self_intersecting, tris, np.ascontiguousarray(topo.ids), *tree,
                                          repeat=repeat)
    bits = np.ascontiguousarray(np.where(v == 0, 0.0, v)).view(np.int64)
    _, times["weld"] = _best(ktp.weld, bits, repeat=repeat)
    _, times["edge_table"] = _best(ktp.edge_table, np.ascontiguousarray(topo.ids), np.ones(len(f), bool),
                                   repeat=repeat)
    return {"mesh": path.name, "triangles": int(len(f)), "n": n, "blocks": int(len(origins)), "seconds": times}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--label", default="after")
    ap.add_argument("--meshes", nargs="+", default=["meshes/classic/stanford_bunny.obj", "meshes/classic/armadillo.obj"])
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS / "mesh_kernels.json")
    args = ap.parse_args()
    load0 = os.getloadavg()
    rows = [measure(DATA / m, args.n, args.repeat) for m in args.meshes]
    doc = json.loads(args.out.read_text()) if args.out.exists() else {"bench": "mesh_kernels", "columns": {}}
    doc["columns"][args.label] = {"date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                                  "load_before": load0, "load_after": os.getloadavg(), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    for r in rows:
        for k, s in r["seconds"].items():
            print(f"{args.label:7s} {r['mesh']:22s} {k:22s} {s * 1e3:9.2f} ms")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return 0
    cols = doc["columns"]
    fig, axes = plt.subplots(1, len(rows), figsize=(6 * len(rows), 4), squeeze=False)
    for ax, r in zip(axes[0], rows):
        names = list(r["seconds"])
        x = np.arange(len(names))
        for i, (label, col) in enumerate(sorted(cols.items())):
            row = next((q for q in col["rows"] if q["mesh"] == r["mesh"]), None)
            if row:
                ax.bar(x + 0.4 * i, [row["seconds"].get(k, np.nan) * 1e3 for k in names], 0.4,
                       label=f"{label} (load {col['load_before'][0]:.1f})")
        ax.set_xticks(x + 0.2, names, rotation=60, ha="right", fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("ms, best of repeats")
        ax.set_title(f"{r['mesh']} ({r['triangles']} triangles, n={r['n']})", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out.with_suffix(".png"), dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
