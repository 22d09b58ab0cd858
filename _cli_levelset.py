"""The level-set commands of the ``distmap`` CLI (csg, offset, filter, resample, lod,
mesh, fog, segment, clip): argument parsing and calls into :mod:`distmap.levelset`.

:mod:`distmap.cli` calls :func:`add_commands` while building its parser and dispatches
through :data:`COMMANDS`; each command's arguments and handler sit together in one section
below, and the table at the end lists them with their help lines. Handlers get the parsed
``args`` and return the exit code, as ``cli``'s own do.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

__all__ = ["add_commands", "COMMANDS"]


def add_commands(sub, *, output_flags: Callable[[argparse.ArgumentParser], None],
                 only: str | None = None) -> None:
    """Add every level-set command to the subparsers ``sub``.

    ``output_flags`` is ``cli``'s helper that adds ``--parents`` and ``--overwrite``.
    ``only``: fill in that command's arguments alone (``cli.build_parser``'s ``command``);
    the others get their name and help line.
    """
    for name, (help_text, examples, fill) in _PARSERS.items():
        p = sub.add_parser(name, help=help_text, epilog=examples,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if only in (None, name):
            fill(p, output_flags)


def _report(args, summary: dict, text: str) -> int:
    """A command's result: ``summary`` as JSON with ``--json``, else ``text`` (not with
    ``-q``); exit code 0."""
    if args.json:
        import json

        print(json.dumps(summary, indent=2))
    elif args.verbosity > 0:
        print(text)
    return 0


# -- csg -------------------------------------------------------------------------------


CSG_EXAMPLES = """examples:
  distmap csg union a.vdb b.vdb -o ab.vdb
  distmap csg subtract part.vdb hole.vdb -o cut.vdb --grid surface --json
The result is on A's transform (B is re-distanced onto it when they differ) and its band
holds the exact signed distance to the new surface, seams included."""


def _add_csg(p: argparse.ArgumentParser, output_flags) -> None:
    p.add_argument("op", choices=["union", "intersect", "subtract"], help="subtract is A minus B")
    p.add_argument("a", type=Path, help="level-set grid file A (.vdb, .npz, .nvdb)")
    p.add_argument("b", type=Path, help="level-set grid file B")
    p.add_argument("-o", "--output", type=Path, required=True, help="output grid file")
    p.add_argument("--grid", help="grid to use in both files (default: surface, or the first level set)")
    p.add_argument("--half-width", type=float, help="result band half-width in voxels (default A's)")
    p.add_argument("--json", action="store_true", help="print what was done as JSON")
    output_flags(p)


def _cmd_csg(args) -> int:
    import json
    import time

    from distmap.converters.dispatch import OUTPUT_FORMATS, read_path
    from distmap.formats.atomic import check_output
    from distmap.levelset._io import naming, pick_level_set, write_result
    from distmap.levelset.csg import csg

    check_output(args.output, suffixes=OUTPUT_FORMATS, inputs=[args.a, args.b], overwrite=args.overwrite,
                 parents=args.parents)
    t0 = time.perf_counter()
    ga, gb = read_path(args.a), read_path(args.b)
    a = pick_level_set(ga, args.grid, what=str(args.a))
    b = pick_level_set(gb, args.grid, what=str(args.b))
    with naming(f"{args.a}, {args.b}"):
        out = csg(a, b, args.op, half_width=args.half_width)
    write_result(args.output, ga, [out], op="csg")
    summary = {"op": args.op, "a": str(args.a), "b": str(args.b), "output": str(args.output),
               "grid": out.name, "active_voxels": out.active_voxels, "leaves": out.leaf_count,
               "voxel_size": out.voxel_size, "half_width": round(out.half_width, 6),
               "seconds": round(time.perf_counter() - t0, 3)}
    return _report(args, summary, f"{args.op} of {args.a} and {args.b} -> {args.output}: "
                   f"{out.active_voxels:,} active voxels, exact distances to the new surface "
                   f"({summary['seconds']} s)")


# -- offset ----------------------------------------------------------------------------


OFFSET_EXAMPLES = """examples:
  distmap offset part.vdb --distance 0.5 -o thick.vdb     (grow by 0.5 world units)
  distmap offset part.vdb --distance -0.5 -o thin.vdb     (shrink)
  distmap offset scan.vdb --open 0.2 -o opened.vdb        (shrink then grow: drops thin parts)
  distmap offset scan.vdb --close 0.2 -o closed.vdb       (grow then shrink: fills thin gaps)
Distances are world units; the result's band holds the exact distance to the new surface."""


def _add_offset(p: argparse.ArgumentParser, output_flags) -> None:
    p.add_argument("input", type=Path, help="level-set grid file (.vdb, .npz, .nvdb)")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--distance", type=float, help="world units: positive grows, negative shrinks")
    how.add_argument("--open", type=float, metavar="D", help="morphological opening by D world units")
    how.add_argument("--close", type=float, metavar="D", help="morphological closing by D world units")
    p.add_argument("-o", "--output", type=Path, required=True, help="output grid file")
    p.add_argument("--grid", help="grid to offset (default: surface, or the first level set)")
    p.add_argument("--json", action="store_true", help="print what was done as JSON")
    output_flags(p)


def _cmd_offset(args) -> int:
    import json
    import time

    from distmap.converters.dispatch import OUTPUT_FORMATS, read_path
    from distmap.formats.atomic import check_output
    from distmap.levelset._io import naming, pick_level_set, write_result
    from distmap.levelset.offset import close, offset, open_

    check_output(args.output, suffixes=OUTPUT_FORMATS, inputs=[args.input], overwrite=args.overwrite,
                 parents=args.parents)
    t0 = time.perf_counter()
    grids = read_path(args.input)
    g = pick_level_set(grids, args.grid, what=str(args.input))
    with naming(str(args.input)):
        if args.distance is not None:
            mode, d, out = "offset", args.distance, offset(g, args.distance)
        elif args.open is not None:
            mode, d, out = "open", args.open, open_(g, args.open)
        else:
            mode, d, out = "close", args.close, close(g, args.close)
    write_result(args.output, grids, [out], op=mode)
    summary = {"op": mode, "distance": d, "distance_voxels": round(d / g.voxel_size, 6),
               "input": str(args.input), "output": str(args.output), "grid": out.name,
               "active_voxels": out.active_voxels, "leaves": out.leaf_count,
               "seconds": round(time.perf_counter() - t0, 3)}
    return _report(args, summary, f"{mode} {args.input} by {d:g} ({summary['distance_voxels']:g} voxels) -> "
                   f"{args.output}: {out.active_voxels:,} active voxels ({summary['seconds']} s)")


# -- filter ----------------------------------------------------------------------------

FILTER_EXAMPLES = """examples:
  distmap filter scan.vdb --mode gaussian --width 1 --iterations 2 -o smooth.vdb
  distmap filter part.vdb --mode curvature --iterations 10 -o smooth.vdb --json
"""


def _add_filter(p: argparse.ArgumentParser, output_flags) -> None:
    p.add_argument("input", type=Path, help="a level set: .vdb, .npz or .nvdb")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .vdb, .npz, .nvdb, .nrrd, .nii[.gz]")
    p.add_argument("--mode", required=True, choices=("mean", "gaussian", "median", "curvature"),
                   help="mean: box mean; gaussian: four box means; median: window median; curvature: one "
                        "mean-curvature flow step per iteration (as OpenVDB's LevelSetFilter)")
    p.add_argument("--width", type=int, default=1, help="kernel radius in voxels (window 2W+1; default 1)")
    p.add_argument("--iterations", type=int, default=1, help="passes, each re-distanced (default 1)")
    _level_set_flags(p, output_flags)


def _level_set_flags(p: argparse.ArgumentParser, output_flags) -> None:
    p.add_argument("--grid", default=None, help="the level set to work on (default surface)")
    p.add_argument("--json", action="store_true", help="print what was done as JSON on stdout")
    output_flags(p)


def _read_level_set_input(args, *, also=()):
    """Check ``-o`` before any work (it may not be the input or a file in ``also``), then
    read the input and pick its level set."""
    from distmap.converters.dispatch import OUTPUT_FORMATS, read_path
    from distmap.formats.atomic import check_output
    from distmap.levelset._io import pick_level_set

    check_output(args.output, suffixes=OUTPUT_FORMATS, inputs=[args.input, *(a for a in also if a)],
                 overwrite=args.overwrite, parents=args.parents)
    grids = read_path(args.input)
    return grids, pick_level_set(grids, args.grid, what=str(args.input))


def _write_level_set_output(args, grids, results, *, remove=(), report: dict) -> None:
    from distmap.levelset._io import write_result

    write_result(args.output, grids, results, op=args.command, remove=remove)
    if args.json:
        import json

        print(json.dumps({"input": str(args.input), "output": str(args.output), **report}, indent=2,
                         default=str))


def _cmd_filter(args) -> int:
    import time

    t0 = time.perf_counter()
    grids, grid = _read_level_set_input(args)
    from distmap.levelset._io import naming
    from distmap.levelset.filter import filter as filter_level_set

    with naming(str(args.input)):
        r = filter_level_set(grid, mode=args.mode, width=args.width, iterations=args.iterations)
    report = r.to_dict()
    report["seconds_total"] = time.perf_counter() - t0
    _write_level_set_output(args, grids, [r.grid], report=report)
    if not args.json and args.verbosity > 0:
        print(f"wrote {args.output}: {args.mode} x{args.iterations} (width {args.width}), zero set moved "
              f"max {r.moved_max:.6g} ({r.moved_max_voxels:.4f} voxels), rms {r.moved_rms:.6g} "
              f"({r.moved_rms_voxels:.4f} voxels)")
    return 0


# -- resample --------------------------------------------------------------------------

RESAMPLE_EXAMPLES = """examples:
  distmap resample part.vdb --voxel-size 0.5 -o part_coarse.vdb
  distmap resample part.vdb --like other.vdb -o matched.vdb --json
  distmap resample part.vdb --transform 0.5 0 0 0  0 0.5 0 0  0 0 0.5 0 -o half.vdb
--transform takes the 12 numbers of the index-to-world map row by row, [R|t] as
'distmap info' prints them: world = R @ ijk + t (any rotation, scale or shear).
"""


def _add_resample(p: argparse.ArgumentParser, output_flags) -> None:
    p.add_argument("input", type=Path, help="a level set: .vdb, .npz or .nvdb")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .vdb, .npz, .nvdb, .nrrd, .nii[.gz]")
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--voxel-size", type=float, default=None, help="output voxel edge, world units")
    target.add_argument("--like", type=Path, default=None,
                        help="a grid file whose transform (of its surface grid) the output takes")
    target.add_argument("--transform", type=float, nargs=12, default=None, metavar="M",
                        help="the output's index-to-world map: 12 numbers, the rows of [R|t]")
    p.add_argument("--half-width", type=float, default=None,
                   help="band half-width in output voxels (default the input's)")
    _level_set_flags(p, output_flags)


def _cmd_resample(args) -> int:
    import time

    transform = None
    if args.transform is not None:  # checked before any file is read
        from distmap.formats.transform import Transform
        from distmap.levelset._io import naming

        with naming("--transform"):
            transform = Transform.from_affine([args.transform[0:4], args.transform[4:8], args.transform[8:12]])
    t0 = time.perf_counter()
    grids, grid = _read_level_set_input(args, also=[args.like])
    like = None
    if args.like is not None:
        from distmap.converters.dispatch import read_path
        from distmap.errors import InvalidInputError

        like_grids = read_path(args.like)
        if not len(like_grids):
            raise InvalidInputError(f"{args.like}: holds no grid")
        try:
            like = like_grids.surface
        except KeyError:  # no level set: any grid's transform will do
            like = like_grids.grids[0]
    from distmap.levelset._io import naming
    from distmap.levelset.resample import resample

    with naming(str(args.input)):
        out = resample(grid, voxel_size=args.voxel_size, like=like, transform=transform,
                       half_width=args.half_width)
    report = {"grid": out.name, "voxel_size_from": grid.voxel_size, "voxel_size": out.voxel_size,
              "factor": out.voxel_size / grid.voxel_size, "half_width": out.half_width,
              "active_voxels": out.active_voxels, "seconds_total": time.perf_counter() - t0}
    _write_level_set_output(args, grids, [out], report=report)
    if not args.json and args.verbosity > 0:
        print(f"wrote {args.output}: voxel size {grid.voxel_size:.7g} -> {out.voxel_size:.7g}, "
              f"{out.active_voxels:,} active voxels")
    return 0


# -- lod -------------------------------------------------------------------------------

LOD_EXAMPLES = """examples:
  distmap lod part.vdb --levels 4 -o part_lod.vdb
  distmap lod part.vdb --levels 5 --max-normal-error 2 --truth part.stl -o part_lod.vdb --json
"""


def _add_lod(p: argparse.ArgumentParser, output_flags) -> None:
    p.add_argument("input", type=Path, help="a level set: .vdb, .npz or .nvdb")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .vdb, .npz or .nvdb")
    p.add_argument("--levels", type=int, required=True, help="number of levels, the finest included")
    p.add_argument("--max-normal-error", type=float, default=None, metavar="DEG",
                   help="keep levels up to the coarsest whose normal error (CD2 mean, degrees, as "
                        "'distmap evaluate' reports it) meets this target")
    p.add_argument("--truth", type=Path, default=None,
                   help="with --max-normal-error: the ground truth (as 'distmap evaluate' takes it); "
                        "default the finest level's own surface")
    p.add_argument("--samples", type=int, default=20000, help="with --max-normal-error: surface samples")
    _level_set_flags(p, output_flags)


def _cmd_lod(args) -> int:
    import time

    from distmap.errors import InvalidInputError

    if args.truth is not None and args.max_normal_error is None:
        raise InvalidInputError("--truth is used only with --max-normal-error")
    if args.max_normal_error is not None and not args.max_normal_error > 0:
        raise InvalidInputError(f"--max-normal-error must be a positive angle, got {args.max_normal_error}")
    if args.truth is not None and not args.truth.exists():
        raise InvalidInputError(f"{args.truth}: no such file")
    from distmap.levelset._io import check_one_grid_output

    check_one_grid_output(args.output, args.levels, op=f"lod --levels {args.levels}")  # before any work
    t0 = time.perf_counter()
    grids, grid = _read_level_set_input(args, also=[args.truth])
    from distmap.levelset._io import naming
    from distmap.levelset.lod import levels_of_detail, lod

    with naming(str(args.input)):
        levels = lod(grid, levels=args.levels)
    old = [g.name for g in levels_of_detail(grids, grid.name) if g.name not in {x.name for x in levels}]
    report = {"levels": [{"name": g.name, "level": int(g.metadata["lod_level"]), "voxel_size": g.voxel_size,
                          "active_voxels": g.active_voxels} for g in levels]}
    if args.max_normal_error is not None:
        from distmap.render.evaluate import pick_level

        truth = args.truth
        if truth is not None:
            from distmap.render.truth import truth_from_source

            truth = truth_from_source(truth, unit=grid.metadata.get("unit"))
        pick = pick_level(levels, max_normal_error=args.max_normal_error, truth=truth, samples=args.samples)
        for row, err in zip(report["levels"], pick.errors):
            row["normal_error_deg"] = err
        report["max_normal_error"] = args.max_normal_error
        report["picked"] = levels[pick.level].name
        report["truth"] = str(args.truth) if args.truth is not None else f"finest level {grid.name!r}"
        old += [g.name for g in levels[pick.level + 1:]]
        levels = levels[:pick.level + 1]
    report["seconds_total"] = time.perf_counter() - t0
    _write_level_set_output(args, grids, levels, remove=old, report=report)
    if not args.json and args.verbosity > 0:
        text = ", ".join(f"{g.name} ({g.voxel_size:.7g})" for g in levels)
        print(f"wrote {args.output}: levels of detail {text}")
        if "picked" in report:
            errs = ", ".join(f"{r['name']} {r['normal_error_deg']:.4g}" for r in report["levels"])
            print(f"  normal error (deg, cd2 mean): {errs}; picked {report['picked']}")
    return 0


# -- mesh ------------------------------------------------------------------------------


MESH_EXAMPLES = """examples:
  distmap mesh bunny.vdb -o bunny.obj
  distmap mesh part.vdb -o part.stl --adaptivity 0.5 --json
  distmap mesh scan.vdb -o scan.ply --grid surface --source scan_source.ply --json
"""


def _add_mesh(m: argparse.ArgumentParser, output_flags) -> None:
    m.add_argument("input", help="a .vdb, .npz or .nvdb level set")
    m.add_argument("-o", "--output", required=True, help="output mesh: .obj, .ply (binary) or .stl (binary)")
    m.add_argument("--adaptivity", type=float, default=0.0,
                   help="0 (a vertex per crossed voxel) to 1 (merge up to 8^3 voxels where flat); "
                        "OpenVDB's volumeToMesh scale (default 0)")
    m.add_argument("--grid", help="the level set to mesh (default: 'surface' or the first level set)")
    m.add_argument("--source", help="the mesh the grid was converted from, for --json's distance to it "
                                    "(the path the grid records is reported, never opened: name it here)")
    m.add_argument("--json", action="store_true",
                   help="print triangles, distance to the grid's zero set and, for a grid converted "
                        "from a mesh, the Hausdorff distance to that mesh")
    output_flags(m)


def _cmd_mesh(args) -> int:
    import json
    import time
    from pathlib import Path

    from distmap.converters.dispatch import read_path
    from distmap.errors import InvalidInputError
    from distmap.formats.atomic import check_output
    from distmap.formats.mesh_out import MESH_OUT_SUFFIXES, write_mesh
    from distmap.levelset._io import naming, pick_level_set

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
    src = None
    if args.json and args.source is not None:
        from distmap.levelset.mesh import source_mesh_of

        src = source_mesh_of(grid, args.source)  # read before any output is written
    t1 = time.perf_counter()
    with naming(str(args.input)):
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
    from distmap.levelset.mesh import hausdorff, zero_set_distance

    h = grid.voxel_size
    z = zero_set_distance(grid, mesh.vertices, mesh.faces)
    report = {
        "input": str(args.input), "grid": grid.name, "output": str(out), "adaptivity": args.adaptivity,
        "triangles": int(len(mesh.faces)), "vertices": int(len(mesh.vertices)), "voxel_size": h,
        "zero_set_distance": {"max": z.max, "rms": z.rms, "max_voxels": z.max_voxels,
                              "rms_voxels": z.rms_voxels, "samples": z.samples},
        "seconds": {"read": t1 - t0, "mesh": t2 - t1, "write": t3 - t2},
    }
    from distmap.levelset.mesh import recorded_source

    recorded = recorded_source(grid)
    if src is None and recorded is not None:
        # (a path the file names is the file's word, not the user's: shown, not opened)
        report["source_recorded"] = recorded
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


def _distance_arg(text: str) -> float:
    """A finite positive number (a world distance, in the grid's units)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite positive number, got {text!r}")
    return v


def _run_op(path, output, operation, *, op: str, grid=None, details: bool = True) -> dict:
    """:func:`distmap.levelset._io.run_operation`, imported when a command runs;
    ``details``: whole grid summaries (for ``--json``; a pass over every leaf)."""
    from distmap.levelset._io import run_operation

    return run_operation(path, output, operation, op=op, grid=grid, details=details)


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


def _add_fog(p: argparse.ArgumentParser, output_flags) -> None:
    from pathlib import Path

    p.add_argument("input", type=Path, help="a .vdb, .nvdb or .npz holding a level set")
    _grid_flags(p, output_flags)
    p.add_argument("--cutoff", type=_distance_arg, default=None, metavar="D",
                   help="world distance inside the surface where the density reaches 1 "
                        "(default and at most: the interior band width)")
    p.add_argument("--keep", action="store_true", help="keep the level set beside the density grid")
    p.add_argument("--name", default="density", metavar="NAME",
                   help="name of the fog grid (default 'density', what Houdini and Blender read)")


def _cmd_fog(args) -> int:
    from distmap.levelset.fog import fog_operation

    _check_grid_output(args)
    step = fog_operation(cutoff=args.cutoff, keep=args.keep, name=args.name)
    summary = _run_op(args.input, args.output, step, op="fog", grid=args.grid, details=args.json)
    g = summary["grids"][0]
    return _report_op(args, summary, f"{args.name}: fog volume, {g['active_voxels']:,} active voxels "
                                  f"(ramp over {summary['cutoff']:g} inside)")


# -- segment ---------------------------------------------------------------------------


SEGMENT_EXAMPLES = """examples:
  distmap segment parts.vdb -o pieces.vdb         # surface_0 (largest), surface_1, ...
  distmap segment parts.vdb -o pieces.vdb --json  # piece sizes, re-valued voxels
"""


def _add_segment(p: argparse.ArgumentParser, output_flags) -> None:
    from pathlib import Path

    p.add_argument("input", type=Path, help="a .vdb, .nvdb or .npz holding a level set")
    _grid_flags(p, output_flags)


def _cmd_segment(args) -> int:
    from distmap.levelset.segment import segment_operation

    _check_grid_output(args)
    summary = _run_op(args.input, args.output, segment_operation(), op="segment", grid=args.grid,
                      details=args.json)
    names = ", ".join(g["name"] for g in summary["grids"][:5]) + (", ..." if summary["pieces"] > 5 else "")
    return _report_op(args, summary, f"{summary['pieces']} piece(s): {names}")


# -- clip ------------------------------------------------------------------------------


CLIP_EXAMPLES = """examples:
  distmap clip bunny.vdb --bbox -1 -1 0 1 1 2 -o top.vdb           # closed cut face (default)
  distmap clip bunny.vdb --bbox -1 -1 0 1 1 2 --cut openvdb -o t.vdb  # as vdb_tool -clip
  distmap clip bunny.vdb --like mask.vdb -o inside.vdb             # inside another level set
"""


def _add_clip(p: argparse.ArgumentParser, output_flags) -> None:
    from pathlib import Path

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


def _cmd_clip(args) -> int:
    from distmap.choices import coerce_choice
    from distmap.levelset.clip import Cut, clip_operation, read_like

    cut = coerce_choice(Cut, args.cut, "--cut")  # options first, before any file is read
    clip_operation(bbox=args.bbox, cut=cut)
    _check_grid_output(args, *([args.like] if args.like is not None else []))
    like = None if args.like is None else read_like(args.like, grid=args.like_grid)
    summary = _run_op(args.input, args.output, clip_operation(bbox=args.bbox, like=like, cut=cut),
                      op="clip", grid=args.grid, details=args.json)
    g = summary["grids"][0]
    return _report_op(args, summary,
                      f"{g['name']}: clipped ({summary['cut']} cut), {g['active_voxels']:,} active voxels")


# -- the table ----------------------------------------------------------------------

#: command -> (help line, examples, function adding its arguments), in ``--help``'s order.
_PARSERS = {
    "csg": ("union, intersection or difference of two level sets (exact distances)",
           CSG_EXAMPLES, _add_csg),
    "offset": ("grow or shrink a level set, or open/close it (exact distances)",
              OFFSET_EXAMPLES, _add_offset),
    "filter": ("smooth a level set (mean, gaussian, median, curvature), re-distanced",
              FILTER_EXAMPLES, _add_filter),
    "resample": ("put a level set on a new voxel size or another grid's transform, re-distanced",
                RESAMPLE_EXAMPLES, _add_resample),
    "lod": ("levels of detail: the level set at 1, 2, 4... times the voxel size",
           LOD_EXAMPLES, _add_lod),
    "mesh": ("extract a triangle mesh from a level set (adaptive dual contouring)",
            MESH_EXAMPLES, _add_mesh),
    "fog": ("level set to fog volume (OpenVDB's sdfToFogVolume): grid 'density'",
           FOG_EXAMPLES, _add_fog),
    "segment": ("one level set per connected piece of the interior, largest first",
               SEGMENT_EXAMPLES, _add_segment),
    "clip": ("keep the part of a level set inside a box or another grid",
            CLIP_EXAMPLES, _add_clip),
}

#: command name -> handler(args) -> exit code.
COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "csg": _cmd_csg,
    "offset": _cmd_offset,
    "filter": _cmd_filter,
    "resample": _cmd_resample,
    "lod": _cmd_lod,
    "mesh": _cmd_mesh,
    "fog": _cmd_fog,
    "segment": _cmd_segment,
    "clip": _cmd_clip,
}
