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


def _add_mesh(sub, output_flags) -> None:
    pass


# -- fog -------------------------------------------------------------------------------


def _distance_arg(text: str) -> float:
    """A finite positive number (a world distance, in the grid's units)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}")
    return v


def _run_op(path, output, operation, *, op: str, grid=None) -> dict:
    """:func:`distmap.levelset._io.run_operation`, imported when a command runs."""
    from distmap.levelset._io import run_operation

    return run_operation(path, output, operation, op=op, grid=grid)


FOG_EXAMPLES = """examples:
  distmap fog bunny.vdb -o bunny_fog.vdb                # grid 'density', class fog_volume
  distmap fog bunny.vdb -o both.vdb --keep              # density beside the level set
  distmap fog scan.vdb -o scan_fog.vdb --cutoff 0.5     # ramp 0 -> 1 over 0.5 units inside
  distmap render bunny_fog.vdb --mode volume -o fog.png
"""

#: Output suffixes of the grid-writing level-set commands (every format distmap writes).
GRID_OUTPUT_SUFFIXES = (".vdb", ".nvdb", ".npz", ".nrrd", ".nii", ".nii.gz")


def _grid_flags(p, output_flags,
                *, grid_help="the level set to work on (default: 'surface', else the first level set)"):
    """Flags every grid-to-grid level-set command takes: -o, --grid, --json, --parents/--overwrite."""
    from pathlib import Path

    p.add_argument("-o", "--output", type=Path, required=True, help="output .vdb, .nvdb, .npz, .nrrd, .nii[.gz]")
    p.add_argument("--grid", default=None, metavar="NAME", help=grid_help)
    p.add_argument("--json", action="store_true", help="print what was done (grids, voxels, times) as JSON")
    output_flags(p)


def _check_grid_output(args, *inputs) -> None:
    from distmap.formats.atomic import check_output

    check_output(args.output, suffixes=GRID_OUTPUT_SUFFIXES, inputs=[args.input, *inputs],
                 overwrite=args.overwrite, parents=args.parents, what="-o")


def _report_op(args, summary: dict, line: str) -> int:
    """Print the summary (``--json``) or a line and the time; exit code 0."""
    import json

    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    elif args.verbosity > 0:
        print(line)
        print(f"wrote {args.output} in {summary['time_s']['total']:.2f} s")
    return 0


def _add_fog(sub, output_flags) -> None:
    from pathlib import Path

    p = sub.add_parser("fog", help="level set to fog volume (OpenVDB's sdfToFogVolume): grid 'density'",
                       epilog=FOG_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, help="a .vdb, .nvdb or .npz holding a level set")
    _grid_flags(p, output_flags)
    p.add_argument("--cutoff", type=_distance_arg, default=None, metavar="D",
                   help="world distance inside the surface where the density reaches 1 "
                        "(default and at most: the interior band width)")
    p.add_argument("--keep", action="store_true", help="keep the level set beside the density grid")
    p.add_argument("--name", default="density", metavar="NAME",
                   help="name of the fog grid (default 'density', what Houdini and Blender read)")
    COMMANDS["fog"] = _cmd_fog


def _cmd_fog(args) -> int:
    from distmap.levelset.fog import fog_operation

    _check_grid_output(args)
    step = fog_operation(cutoff=args.cutoff, keep=args.keep, name=args.name)
    summary = _run_op(args.input, args.output, step, op="fog", grid=args.grid)
    g = summary["grids"][0]
    return _report_op(args, summary, f"{args.name}: fog volume, {g['active_voxels']:,} active voxels "
                                  f"(ramp over {summary['cutoff']:g} inside)")


# -- segment ---------------------------------------------------------------------------


SEGMENT_EXAMPLES = """examples:
  distmap segment parts.vdb -o pieces.vdb         # surface_0 (largest), surface_1, ...
  distmap segment parts.vdb -o pieces.vdb --json  # piece sizes, re-valued voxels
"""


def _add_segment(sub, output_flags) -> None:
    from pathlib import Path

    p = sub.add_parser("segment", help="one level set per connected piece of the interior, largest first",
                       epilog=SEGMENT_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, help="a .vdb, .nvdb or .npz holding a level set")
    _grid_flags(p, output_flags)
    COMMANDS["segment"] = _cmd_segment


def _cmd_segment(args) -> int:
    from distmap.levelset.segment import segment_operation

    _check_grid_output(args)
    summary = _run_op(args.input, args.output, segment_operation(), op="segment", grid=args.grid)
    names = ", ".join(g["name"] for g in summary["grids"][:5]) + (", ..." if summary["pieces"] > 5 else "")
    return _report_op(args, summary, f"{summary['pieces']} piece(s): {names}")


# -- clip ------------------------------------------------------------------------------


CLIP_EXAMPLES = """examples:
  distmap clip bunny.vdb --bbox -1 -1 0 1 1 2 -o top.vdb           # closed cut face (default)
  distmap clip bunny.vdb --bbox -1 -1 0 1 1 2 --cut openvdb -o t.vdb  # as vdb_tool -clip
  distmap clip bunny.vdb --like mask.vdb -o inside.vdb             # inside another level set
"""


def _add_clip(sub, output_flags) -> None:
    from pathlib import Path

    p = sub.add_parser("clip", help="keep the part of a level set inside a box or another grid",
                       epilog=CLIP_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, help="a .vdb, .nvdb or .npz holding a level set")
    region = p.add_mutually_exclusive_group(required=True)
    region.add_argument("--bbox", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                        help="world box to keep")
    region.add_argument("--like", type=Path, metavar="GRID",
                        help="a grid file: keep the inside of its level set, or else its active bounding box")
    p.add_argument("--like-grid", default=None, metavar="NAME",
                   help="the grid of --like to use (default its level set, else its first grid)")
    p.add_argument("--cut", default="closed", metavar="MODE",
                   help="closed (default: the cut face is a surface with a distance band, a valid level set) "
                        "or openvdb (values kept inside, background outside, as vdb_tool -clip)")
    _grid_flags(p, output_flags)
    COMMANDS["clip"] = _cmd_clip


def _cmd_clip(args) -> int:
    from distmap.choices import coerce_choice
    from distmap.levelset.clip import Cut, clip_operation, read_like

    cut = coerce_choice(Cut, args.cut, "--cut")  # options first, before any file is read
    clip_operation(bbox=args.bbox, cut=cut)
    _check_grid_output(args, *([args.like] if args.like is not None else []))
    like = None if args.like is None else read_like(args.like, grid=args.like_grid)
    summary = _run_op(args.input, args.output, clip_operation(bbox=args.bbox, like=like, cut=cut),
                      op="clip", grid=args.grid)
    g = summary["grids"][0]
    return _report_op(args, summary,
                      f"{g['name']}: clipped ({summary['cut']} cut), {g['active_voxels']:,} active voxels")
