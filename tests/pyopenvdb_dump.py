"""Dump what real OpenVDB sees in a .vdb file, for the codec tests.

Runs under Debian's ``/usr/bin/python3`` (``pyopenvdb`` needs its numpy 1.x); never
import it in the venv. Usage::

    /usr/bin/python3 tests/pyopenvdb_dump.py IN.vdb OUT.npz [--probe PROBE.npy]
        [--no-voxels] [--dense I0,J0,K0,NI,NJ,NK]

For every float grid (in OpenVDB's order, by name) it stores, with prefix ``g<k>_``:
``ijk`` (A, 3) int32 and ``values`` (A,) float64 of the active leaf voxels,
``tile_min``, ``tile_max`` (T, 3) and ``tile_values`` (T,) of active tiles (skipped
with ``--no-voxels``: iterating a million voxels in Python takes seconds);
``probe_values`` and ``probe_active`` from a value accessor at the (M, 3) voxels
of PROBE.npy; ``dense`` (NI, NJ, NK) float32 from ``copyToArray`` of that box.
``info`` is a JSON string: per grid name, class, background, activeVoxelCount,
leafCount, value type, the index-to-world images of the origin and the three unit
vectors, and metadata; plus the file metadata.
"""

import argparse
import json
import sys

import numpy as np
import pyopenvdb as vdb


def _jsonable(v):
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    return str(v)


def main(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("src")
    ap.add_argument("out")
    ap.add_argument("--probe")
    ap.add_argument("--no-voxels", action="store_true")
    ap.add_argument("--dense")
    args = ap.parse_args(argv[1:])
    src, out = args.src, args.out
    probe = np.load(args.probe).astype(np.int64) if args.probe else None
    box = [int(x) for x in args.dense.split(",")] if args.dense else None
    grids, file_meta = vdb.readAll(src)
    arrays = {}
    info = {"file_metadata": {k: _jsonable(v) for k, v in file_meta.items()}, "grids": []}
    k = 0
    for g in grids:
        if g.valueTypeName not in ("float", "double"):
            info["grids"].append({"name": g.name, "value_type": g.valueTypeName, "skipped": True})
            continue
        ijk, vals, tmin, tmax, tval = [], [], [], [], []
        for item in ([] if args.no_voxels else g.citerOnValues()):
            if item.count == 1:
                ijk.append(item.min)
                vals.append(item.value)
            else:
                tmin.append(item.min)
                tmax.append(item.max)
                tval.append(item.value)
        p = f"g{k}_"
        arrays[p + "ijk"] = np.array(ijk, dtype=np.int32).reshape(-1, 3)
        arrays[p + "values"] = np.array(vals, dtype=np.float64)
        arrays[p + "tile_min"] = np.array(tmin, dtype=np.int32).reshape(-1, 3)
        arrays[p + "tile_max"] = np.array(tmax, dtype=np.int32).reshape(-1, 3)
        arrays[p + "tile_values"] = np.array(tval, dtype=np.float64)
        if probe is not None:
            acc = g.getConstAccessor()
            pv = np.empty(len(probe))
            pa = np.empty(len(probe), dtype=bool)
            for n, c in enumerate(probe.tolist()):
                c = tuple(c)
                pv[n] = acc.getValue(c)
                pa[n] = acc.isValueOn(c)
            arrays[p + "probe_values"] = pv
            arrays[p + "probe_active"] = pa
        if box is not None:
            dense = np.zeros(box[3:], dtype=np.float32)
            g.copyToArray(dense, ijk=tuple(box[:3]))
            arrays[p + "dense"] = dense
        t = g.transform
        frame = [list(t.indexToWorld(c)) for c in ((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1))]
        info["grids"].append({
            "name": g.name,
            "class": str(g.gridClass),
            "background": float(g.background),
            "active_voxels": int(g.activeVoxelCount()),
            "leaf_count": int(g.leafCount()),
            "value_type": g.valueTypeName,
            "save_float_as_half": bool(g.saveFloatAsHalf),
            "frame": frame,
            "metadata": {key: _jsonable(g[key]) for key in g.metadata.keys()},
        })
        k += 1
    arrays["info"] = np.frombuffer(json.dumps(info).encode("utf-8"), dtype=np.uint8)
    np.savez(out, **arrays)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
