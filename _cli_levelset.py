"""The level-set commands of the ``distmap`` CLI (csg, offset, filter, resample, lod,
mesh, fog, segment, clip): argument parsing and calls into :mod:`distmap.levelset`.

:mod:`distmap.cli` calls :func:`add_commands` while building its parser and dispatches
through :data:`COMMANDS`; each command's parser and handler sit together in one section
below. Handlers get the parsed ``args`` and return the exit code, as ``cli``'s own do.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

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


CSG_EXAMPLES = """examples:
  distmap csg union a.vdb b.vdb -o ab.vdb
  distmap csg subtract part.vdb hole.vdb -o cut.vdb --grid surface --json
The result is on A's transform (B is re-distanced onto it when they differ) and its band
holds the exact signed distance to the new surface, seams included."""


def _add_csg(sub, output_flags) -> None:
    p = sub.add_parser("csg", help="union, intersection or difference of two level sets (exact distances)",
                       epilog=CSG_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("op", choices=["union", "intersect", "subtract"], help="subtract is A minus B")
    p.add_argument("a", type=Path, help="level-set grid file A (.vdb, .npz, .nvdb)")
    p.add_argument("b", type=Path, help="level-set grid file B")
    p.add_argument("-o", "--output", type=Path, required=True, help="output grid file")
    p.add_argument("--grid", help="grid to use in both files (default: surface, or the first level set)")
    p.add_argument("--half-width", type=float, help="result band half-width in voxels (default A's)")
    p.add_argument("--json", action="store_true", help="print what was done as JSON")
    output_flags(p)
    COMMANDS["csg"] = _cmd_csg


def _cmd_csg(args) -> int:
    import json
    import time

    from distmap.converters.dispatch import OUTPUT_FORMATS, read_path, write_path
    from distmap.formats._atomic import check_output
    from distmap.levelset._io import pick_level_set, replace_grids
    from distmap.levelset.csg import csg

    check_output(args.output, suffixes=OUTPUT_FORMATS, inputs=[args.a, args.b], overwrite=args.overwrite,
                 parents=args.parents)
    t0 = time.perf_counter()
    ga, gb = read_path(args.a), read_path(args.b)
    a = pick_level_set(ga, args.grid, what=str(args.a))
    b = pick_level_set(gb, args.grid, what=str(args.b))
    out = csg(a, b, args.op, half_width=args.half_width)
    write_path(args.output, replace_grids(ga, [out]))
    summary = {"op": args.op, "a": str(args.a), "b": str(args.b), "output": str(args.output),
               "grid": out.name, "active_voxels": out.active_voxels, "leaves": out.leaf_count,
               "voxel_size": out.voxel_size, "half_width": round(out.half_width, 6),
               "seconds": round(time.perf_counter() - t0, 3)}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{args.op} of {args.a} and {args.b} -> {args.output}: {out.active_voxels:,} active voxels, "
              f"exact distances to the new surface ({summary['seconds']} s)")
    return 0


# -- offset ----------------------------------------------------------------------------


OFFSET_EXAMPLES = """examples:
  distmap offset part.vdb --distance 0.5 -o thick.vdb     (grow by 0.5 world units)
  distmap offset part.vdb --distance -0.5 -o thin.vdb     (shrink)
  distmap offset scan.vdb --open 0.2 -o opened.vdb        (shrink then grow: drops thin parts)
  distmap offset scan.vdb --close 0.2 -o closed.vdb       (grow then shrink: fills thin gaps)
Distances are world units; the result's band holds the exact distance to the new surface."""


def _add_offset(sub, output_flags) -> None:
    p = sub.add_parser("offset", help="grow or shrink a level set, or open/close it (exact distances)",
                       epilog=OFFSET_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, help="level-set grid file (.vdb, .npz, .nvdb)")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--distance", type=float, help="world units: positive grows, negative shrinks")
    how.add_argument("--open", type=float, metavar="D", help="morphological opening by D world units")
    how.add_argument("--close", type=float, metavar="D", help="morphological closing by D world units")
    p.add_argument("-o", "--output", type=Path, required=True, help="output grid file")
    p.add_argument("--grid", help="grid to offset (default: surface, or the first level set)")
    p.add_argument("--json", action="store_true", help="print what was done as JSON")
    output_flags(p)
    COMMANDS["offset"] = _cmd_offset


def _cmd_offset(args) -> int:
    import json
    import time

    from distmap.converters.dispatch import OUTPUT_FORMATS, read_path, write_path
    from distmap.formats._atomic import check_output
    from distmap.levelset._io import pick_level_set, replace_grids
    from distmap.levelset.offset import close, offset, open_

    check_output(args.output, suffixes=OUTPUT_FORMATS, inputs=[args.input], overwrite=args.overwrite,
                 parents=args.parents)
    t0 = time.perf_counter()
    grids = read_path(args.input)
    g = pick_level_set(grids, args.grid, what=str(args.input))
    if args.distance is not None:
        mode, d, out = "offset", args.distance, offset(g, args.distance)
    elif args.open is not None:
        mode, d, out = "open", args.open, open_(g, args.open)
    else:
        mode, d, out = "close", args.close, close(g, args.close)
    write_path(args.output, replace_grids(grids, [out]))
    summary = {"op": mode, "distance": d, "distance_voxels": round(d / g.voxel_size, 6),
               "input": str(args.input), "output": str(args.output), "grid": out.name,
               "active_voxels": out.active_voxels, "leaves": out.leaf_count,
               "seconds": round(time.perf_counter() - t0, 3)}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{mode} {args.input} by {d:g} ({summary['distance_voxels']:g} voxels) -> {args.output}: "
              f"{out.active_voxels:,} active voxels ({summary['seconds']} s)")
    return 0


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


def _add_mesh(sub, output_flags) -> None:
    pass


# -- fog -------------------------------------------------------------------------------


def _add_fog(sub, output_flags) -> None:
    pass


# -- segment ---------------------------------------------------------------------------


def _add_segment(sub, output_flags) -> None:
    pass


# -- clip ------------------------------------------------------------------------------


def _add_clip(sub, output_flags) -> None:
    pass
