"""The level-set commands of the ``distmap`` CLI (csg, offset, filter, resample, lod,
mesh, fog, segment, clip): argument parsing and calls into :mod:`distmap.levelset`.

:mod:`distmap.cli` calls :func:`add_commands` while building its parser and dispatches
through :data:`COMMANDS`; each command's parser and handler sit together in one section
below. Handlers get the parsed ``args`` and return the exit code, as ``cli``'s own do.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["add_commands", "COMMANDS"]

#: command name -> handler(args) -> exit code; filled by each section's ``_add_*``.
COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def add_commands(sub, *, output_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add every level-set command to the subparsers ``sub``.

    ``output_flags`` is ``cli``'s helper that adds ``--parents`` and ``--overwrite``.
    """
    _add_csg(sub, output_flags)
    _add_offset(sub, output_flags)
    _add_filter(sub, output_flags)
    _add_resample(sub, output_flags)
    _add_lod(sub, output_flags)
    _add_mesh(sub, output_flags)
    _add_fog(sub, output_flags)
    _add_segment(sub, output_flags)
    _add_clip(sub, output_flags)


# -- csg -------------------------------------------------------------------------------


def _add_csg(sub, output_flags) -> None:
    pass


# -- offset ----------------------------------------------------------------------------


def _add_offset(sub, output_flags) -> None:
    pass


# -- filter ----------------------------------------------------------------------------


def _add_filter(sub, output_flags) -> None:
    pass


# -- resample --------------------------------------------------------------------------


def _add_resample(sub, output_flags) -> None:
    pass


# -- lod -------------------------------------------------------------------------------


def _add_lod(sub, output_flags) -> None:
    pass


# -- mesh ------------------------------------------------------------------------------


MESH_EXAMPLES = """examples:
  distmap mesh bunny.vdb -o bunny.obj
  distmap mesh part.vdb -o part.stl --adaptivity 0.5 --json
  distmap mesh scan.vdb -o scan.ply --grid surface --source scan_source.ply --json
"""


def _add_mesh(sub, output_flags) -> None:
    m = sub.add_parser("mesh", help="extract a triangle mesh from a level set (adaptive dual contouring)",
                       epilog=MESH_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    m.add_argument("input", help="a .vdb, .npz or .nvdb level set")
    m.add_argument("-o", "--output", required=True, help="output mesh: .obj, .ply (binary) or .stl (binary)")
    m.add_argument("--adaptivity", type=float, default=0.0,
                   help="0 (a vertex per crossed voxel) to 1 (merge up to 8^3 voxels where flat); "
                        "OpenVDB's volumeToMesh scale (default 0)")
    m.add_argument("--grid", help="the level set to mesh (default: 'surface' or the first level set)")
    m.add_argument("--source", help="the mesh the grid was converted from, for --json's distance to it "
                                    "(default: the grid's source_path metadata, when it names a mesh)")
    m.add_argument("--json", action="store_true",
                   help="print triangles, distance to the grid's zero set and, for a grid converted "
                        "from a mesh, the Hausdorff distance to that mesh")
    output_flags(m)
    COMMANDS["mesh"] = _cmd_mesh


def _cmd_mesh(args) -> int:
    import json
    import time
    from pathlib import Path

    from distmap.converters.dispatch import read_path
    from distmap.errors import InvalidInputError
    from distmap.formats._atomic import check_output
    from distmap.formats.mesh_out import MESH_OUT_SUFFIXES, write_mesh
    from distmap.levelset._io import pick_level_set

    out = Path(args.output)
    check_output(out, suffixes=MESH_OUT_SUFFIXES, inputs=[args.input], overwrite=args.overwrite,
                 parents=args.parents, what="-o")
    if not 0.0 <= args.adaptivity <= 1.0:
        raise InvalidInputError(f"--adaptivity must be in [0, 1], got {args.adaptivity}")
    if args.source is not None and not Path(args.source).is_file():
        raise InvalidInputError(f"--source {args.source}: no such file")
    from distmap.levelset.mesh import extract_mesh

    t0 = time.perf_counter()
    grid = pick_level_set(read_path(args.input), args.grid, what=str(args.input))
    t1 = time.perf_counter()
    mesh = extract_mesh(grid, adaptivity=args.adaptivity)
    if len(mesh.faces) == 0:
        raise InvalidInputError(f"{args.input}: grid {grid.name!r} has no zero crossing, so no surface to mesh")
    t2 = time.perf_counter()
    write_mesh(out, mesh.vertices, mesh.faces)
    t3 = time.perf_counter()
    if not args.json:
        if args.verbosity > 0:
            print(f"wrote {out}: {len(mesh.faces)} triangles, {len(mesh.vertices)} vertices")
        return 0
    from distmap.levelset.mesh import hausdorff, source_mesh_of, zero_set_distance

    h = grid.voxel_size
    z = zero_set_distance(grid, mesh.vertices, mesh.faces)
    report = {
        "input": str(args.input), "grid": grid.name, "output": str(out), "adaptivity": args.adaptivity,
        "triangles": int(len(mesh.faces)), "vertices": int(len(mesh.vertices)), "voxel_size": h,
        "zero_set_distance": {"max": z.max, "rms": z.rms, "max_voxels": z.max_voxels,
                              "rms_voxels": z.rms_voxels, "samples": z.samples},
        "seconds": {"read": t1 - t0, "mesh": t2 - t1, "write": t3 - t2},
    }
    src = source_mesh_of(grid, source=args.source)
    if src is not None:
        hd = hausdorff(mesh.vertices, mesh.faces, src.vertices, src.faces, spacing=h / 4)
        report["source_distance"] = {
            "source": str(src.path), "hausdorff": hd.hausdorff, "hausdorff_voxels": hd.hausdorff / h,
            "mesh_to_source_max": hd.a_to_b_max, "mesh_to_source_rms": hd.a_to_b_rms,
            "source_to_mesh_max": hd.b_to_a_max, "source_to_mesh_rms": hd.b_to_a_rms,
            "samples": [hd.samples_a, hd.samples_b],
        }
    print(json.dumps(report, indent=2))
    return 0


# -- fog -------------------------------------------------------------------------------


def _add_fog(sub, output_flags) -> None:
    pass


# -- segment ---------------------------------------------------------------------------


def _add_segment(sub, output_flags) -> None:
    pass


# -- clip ------------------------------------------------------------------------------


def _add_clip(sub, output_flags) -> None:
    pass
