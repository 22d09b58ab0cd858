"""OpenVDB's side of bench_vdb_io.py: pyopenvdb times its own read and write in-process.

Runs under Debian's ``/usr/bin/python3`` (pyopenvdb needs its numpy 1.x), with
``OPENVDB_DISABLE_DELAYED_LOAD=1`` so reads load every leaf (OpenVDB 10 otherwise
maps the file and defers leaf buffers, which would time nothing). Usage::

    /usr/bin/python3 bench/_openvdb_io.py IN.vdb OUT.vdb REPEATS

Reads IN (best of REPEATS), writes its grids to OUT with ``pyopenvdb.write``
(OpenVDB's default blosc + active-mask compression), reads OUT back, and prints a
JSON object with the best times in seconds, OUT's size and the active voxel count.
"""

import json
import os
import sys
import time

import pyopenvdb as vdb


def best(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main(argv):
    src, dst, repeats = argv[1], argv[2], int(argv[3])
    t_read_in, (grids, meta) = best(lambda: vdb.readAll(src), repeats)
    t_write, _ = best(lambda: vdb.write(dst, grids=grids), repeats)
    t_read_own, (own, _) = best(lambda: vdb.readAll(dst), repeats)
    print(json.dumps({
        "read_input_s": t_read_in,
        "write_s": t_write,
        "read_own_s": t_read_own,
        "size": os.path.getsize(dst),
        "active_voxels": int(sum(g.activeVoxelCount() for g in own)),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
