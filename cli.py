"""The ``distmap`` command line: parses arguments, calls the library, prints, exits.

Exit codes: 0 success, 2 bad input (unreadable or invalid files, bad options,
requests over a resource limit), 1 any other failure.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time
from pathlib import Path

from distmap import __version__
from distmap.errors import DistmapError, InputError, InvalidInputError

UNITS = ("mm", "cm", "m", "in", "model")

CONVERT_EXAMPLES = """\
examples:
  distmap convert samples/scene.toml -o out/scene.vdb --voxel-size 0.01 --half-width 3
  distmap convert samples/bob_small.ply -o bob.vdb --voxel-size 0.005 --sign auto
  distmap convert samples/joint.obj -o joint.vdb --resolution 128 --scale 0.001 --unit m
  distmap convert samples/axom_tet.step -o tet.vdb --voxel-size 0.2mm          # CAD in mm (--unit)
  distmap convert samples/axom_tet.step -o tet.vdb --voxel-size 0.2mm --unit m # for Blender, Houdini
  distmap convert samples/axom_revolved_sphere.step -o sphere.vdb --voxel-size 0.5mm --normals exact
  distmap convert samples/phantom_ct.nii.gz -o head.vdb --iso 100 --density normalized
  distmap convert samples/phantom_ct.nii.gz -o head.vdb --iso 100 --density window=-200,1200 \\
      --density-on-surface --air-below -500                                   # for volume shaders
  distmap convert in.vdb -o out.npz            # copy through our reader and writer
  distmap convert samples/scene.toml -o out/scene.vdb --max-normal-error 0.05   # voxel size from the target
  distmap convert samples/bob_small.ply -o bob.vdb --json > bob.json            # what was written
"""

INFO_EXAMPLES = """\
examples:
  distmap info out/scene.vdb
  distmap info out/scene.vdb --json | jq '.grids[0].bbox_world'
"""

RENDER_EXAMPLES = """\
examples:
  distmap render out/scene.vdb -o scene.png --size 512
  distmap render out/scene.vdb -o scene.jpg --normals cd4
  distmap render head.vdb -o head.png --mode volume
  distmap render out/scene.vdb -o scene.exr --exr-type float
"""

EVALUATE_EXAMPLES = """\
examples:
  distmap evaluate out/scene.vdb --truth samples/scene.toml --json err.json
  distmap evaluate tet.vdb --truth samples/axom_tet.step --html tet.html
  distmap evaluate a.vdb --truth samples/scene.toml --compare b.vdb --html ab.html  # side by side
  distmap evaluate --phantom sphere --radius-voxels 16 --field distance
"""

VIEW_EXAMPLES = """\
examples:
  distmap view out/scene.vdb -o scene.html            # open in any browser: drag to orbit, R resets
  distmap view head.vdb -o head.html --mode volume --max-mb 20
  distmap evaluate out/scene.vdb --truth samples/scene.toml --html err.html   # the same viewer, by error
"""

SAMPLES_EXAMPLES = """\
examples:
  distmap samples samples -o out/samples       # the whole demo on the bundled samples
  ./run.sh samples out/samples                 # the same, from a checkout

samples/samples.toml lists the assets, one [[asset]] table each (keys as a batch manifest's):
  [[asset]]
  path = "bob_small.ply"       # relative to the manifest
  voxel_size = 0.01            # or resolution = 128; a length may carry a unit: "0.2mm"
  truth = "bob_small.ply"      # evaluate against this source (optional)
  options = { sign = "winding" }
"""

BATCH_EXAMPLES = """\
examples:
  distmap batch assets/ -o out/                      # every mesh, CAD part and scan, 256 voxels across
  distmap batch "meshes/**/*.obj" cad/ -o out/ --resolution 128 --format nvdb -j 4
  distmap batch library.csv -o out/ --timeout 600 --retry 1 --worker-memory 8GiB  # larger: split
  distmap batch library.toml -o /shared/out --scheduler tcp://10.0.0.5:8786
  distmap batch assets/ -o out/                      # again: only what changed is converted

scripts: a build123d .py script is code. It runs only when named on its own
  (distmap batch parts/hinge.py), in a manifest row with script = true (a
  'script' column with true in CSV), or with --allow-scripts; a script found by
  a folder walk or a glob is refused (listed with the reason in the summary),
  and the other assets are converted. A manifest's converter = module:function
  is code too: the same rule holds.
inputs: a manifest row's path and truth must resolve inside the manifest's
  folder, and a file found by a folder walk or a glob inside the folder walked
  (no symbolic link out); the others are refused unless --allow-outside.
outputs: a manifest's output must be a relative path that stays inside -o (no
  absolute path, no '..', no symbolic link out); a row that does not is refused.
exit code: 0 when every asset is converted or up to date; 1 when some failed or
  were refused (the rest are converted; see summary.csv); 2 for bad arguments or
  an unreadable manifest (nothing is run).

manifest.csv:  path,voxel_size,resolution,half_width,sign,format,name
               parts/bracket.step,0.2mm,,3,,nvdb,bracket
               scans/head.nii.gz,,192,,,,

manifest.toml (paths relative to it; [defaults] apply to every asset):
  [defaults]
  half_width = 3
  format = "vdb"

  [[asset]]
  path = "parts/bracket.step"
  voxel_size = "0.2mm"            # a number (mm for CAD, else model units) or with a unit
  name = "bracket"                # output base name
  truth = "parts/bracket.step"    # with --evaluate: evaluate against this
  options = { exact = true }      # converter options, by their library names

  [[asset]]
  path = "scans/head.nii.gz"
  resolution = 192
  iso = 300                       # a converter option given directly
  timeout = 600                   # seconds
"""

EXAMPLES = """\
examples:
  distmap convert samples/scene.toml -o out/scene.vdb --voxel-size 0.01
  distmap info out/scene.vdb
  distmap render out/scene.vdb -o scene.png
  distmap evaluate out/scene.vdb --truth samples/scene.toml
  distmap samples samples -o out/samples
  distmap batch samples/ -o out/batch
Each command has its own examples: distmap COMMAND --help.
"""


def _length(text: str):
    from distmap.units import parse_length

    try:
        return parse_length(text, name="--voxel-size")
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _iso(text: str):
    if text == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--iso takes a number or 'auto', got {text!r}") from None


def _density(text: str):
    from distmap.converters._density import parse_density

    try:
        return parse_density(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _size(text: str) -> int:
    from distmap.units import parse_bytes

    try:
        return parse_bytes(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _label(text: str):
    if text == "all":
        return "all"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--label takes an integer or 'all', got {text!r}") from None


def _output_flags(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    p.add_argument("--parents", action="store_true", help="create the output's missing folders")
    p.add_argument("--overwrite", action="store_true", help="allow the output to replace an input file")


def _check_output(path: Path | None, args, *, suffixes, inputs=()) -> None:
    """Refuse a bad output before any work: suffix, folder, writability, an input."""
    if path is None:
        return
    from distmap.formats.atomic import check_output

    check_output(path, suffixes=suffixes, inputs=[i for i in inputs if i is not None],
                 overwrite=args.overwrite, parents=args.parents)


class _Parser(argparse.ArgumentParser):
    """argparse's parser, reading a negative number in exponent form (``--distance -5e-5``,
    a clip box's ``-1.5E+2``) as a value, as it reads ``-5`` and ``-0.5``: its own pattern
    for numbers stops at the decimal point and takes ``-5e-5`` for an option. The
    subcommands' parsers are of this class too (``add_subparsers`` makes its own kind)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        import re

        self._negative_number_matcher = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``distmap`` argument parser.

    Parameters
    ----------
    command : str, optional
        Add the arguments of this command only: the others keep their name and help, all
        that ``distmap --help`` and a mistyped command show. Adding every command's
        options costs more than the run of a small command needs (argparse sizes its
        help formatter for each one), and a run parses one. None: every command's
        arguments (tests, documentation).
    """
    p = _Parser(
        prog="distmap",
        description="Narrow-band signed distance grids from implicit scenes, meshes, CAD and scans.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"distmap {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str) -> None:
        help_text, examples, fill = _COMMAND_PARSERS[name]
        c = sub.add_parser(name, help=help_text, epilog=examples,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if command in (None, name):
            fill(c)

    for name in ("convert", "info", "render", "view", "evaluate", "samples"):
        add(name)
    from distmap._cli_levelset import add_commands

    add_commands(sub, output_flags=_output_flags, only=command)
    add("batch")
    for name, parser in sub.choices.items():
        if command in (None, name):
            _add_common_options(parser)
    return p


def _command_word(argv) -> str | None:
    """The command ``argv`` names: its first word that is not an option (the top-level
    parser's options, ``-h`` and ``--version``, take no value), or None."""
    return next((a for a in argv if not a.startswith("-")), None)


def _convert_options(c: argparse.ArgumentParser) -> None:
    """The options of ``distmap convert``."""
    c.add_argument("input", type=Path, help="scene .toml, mesh, CAD file, scan, or a .vdb/.npz grid")
    gsize = c.add_argument_group("voxels", "voxel size, band and unit (every input kind)")
    csize = gsize.add_mutually_exclusive_group()
    csize.add_argument("--voxel-size", type=_length, default=None,
                       help="voxel edge length; a bare number is in the output unit (--unit), or give one: 0.2mm")
    csize.add_argument("--resolution", type=int, default=None,
                       help="mesh: voxels across the largest extent when no --voxel-size is given (256)")
    gsize.add_argument("--max-normal-error", type=_positive, default=None, metavar="DEG",
                       help="choose the voxel size from this normal-error target in degrees (CD2 mean on smooth "
                            "parts, from the curvature and the measured error model), then check it; "
                            "instead of --voxel-size / --resolution")
    gsize.add_argument("--half-width", type=_positive, default=None,
                       help="band half-width in voxels (default 3, or the scene file's)")
    gsize.add_argument("--interior", choices=("band", "fill"), default=None,
                       help="fill: store distances through the whole interior")
    gsize.add_argument("--unit", choices=UNITS, default=None,
                       help="length unit of the grid: CAD geometry is converted to it (default mm; 'model' keeps "
                            "the file's own); a mesh, which carries no unit, is declared in it (after --scale); "
                            "always recorded as metadata 'unit'")
    gmesh = c.add_argument_group("mesh", "mesh input (STL OBJ PLY OFF glTF 3MF)")
    gmesh.add_argument("--scale", type=_positive, default=None,
                       help="mesh: multiply coordinates (a unit change; say the unit it gives with --unit)")
    gmesh.add_argument("--sign", default=None, help="mesh sign method: auto, winding, pseudonormal, flood, parity")
    gmesh.add_argument("--repair", action="store_true", default=None, help="repair the mesh first (reported)")
    gmesh.add_argument("--exterior-width", type=_positive, default=None,
                       help="mesh: band width outside the surface, voxels (default --half-width)")
    gmesh.add_argument("--interior-width", type=_positive, default=None,
                       help="mesh: band width inside the surface, voxels (default --half-width)")
    gmesh.add_argument("--confidence-mask", action="store_true", default=None,
                       help="mesh: also write grid 'sign_uncertain', the band voxels whose sign is uncertain")
    gmesh.add_argument("--split-parts", action="store_true", default=None,
                       help="mesh: one grid per part (glTF mesh node, 3MF object, OBJ object), named after it")
    gcad = c.add_argument_group("CAD", "CAD input (STEP IGES BREP build123d .py)")
    gcad.add_argument("--exact", action="store_true", default=None, help="CAD: exact B-rep distances")
    gcad.add_argument("--assembly", choices=("union", "separate"), default=None,
                      help="CAD: one 'surface' grid for the union of all solids (default), or one grid per solid "
                           "named after its STEP product or label (solid_0, solid_1... when unnamed)")
    gcad.add_argument("--normals", choices=("none", "exact"), default=None,
                      help="CAD: 'exact' also stores grids normal_x/y/z, the exact B-rep normal at each active voxel "
                           "(a side channel for sharp creases; implies --exact and its cost)")
    gscan = c.add_argument_group("scan", "scan input (NIfTI NRRD DICOM MHD TIFF SLC raw)")
    gscan.add_argument("--iso", type=_iso, default=None, help="scan iso-value, or 'auto' (Otsu)")
    gscan.add_argument("--label", type=_label, default=None, help="label map: one label, or 'all'")
    gscan.add_argument("--sigma", type=float, default=None,
                       help="scan Gaussian pre-filter sigma in voxels (0 turns it off)")
    gscan.add_argument("--method", default=None,
                       help="scan route: reinit (default, sub-voxel), mc (marching cubes, then exact distances "
                            "to its triangles) or edt (baseline)")
    gscan.add_argument("--slab-memory", type=_size, default=None,
                       help="scan: working memory per slab, e.g. 64MiB (a larger volume is done in more slabs; "
                            "the same grid)")
    gscan.add_argument("--density", type=_density, default=None, metavar="raw|normalized|window=LO,HI",
                       help="scan: values of the 'density' grid: raw intensities (default, HU for CT), normalized "
                            "to 0-1 over the volume's range, or window=LO,HI mapped to 0-1 and clipped (what "
                            "Blender and Houdini volume shaders expect); recorded as metadata 'density_mapping'")
    gscan.add_argument("--density-on-surface", action="store_true", default=None,
                       help="scan: resample the density onto the surface grid's transform (one voxel grid for both)")
    gscan.add_argument("--air-below", type=float, default=None, metavar="VALUE",
                       help="scan: density below VALUE (raw units) is air: stored as inactive background tiles, "
                            "not active voxels")
    gout = c.add_argument_group("output", "output file")
    gout.add_argument("-o", "--output", type=Path, required=True, help="output .vdb, .npz, .nrrd, .nii[.gz], .nvdb")
    gout.add_argument("--compression", choices=("blosc", "zip", "none"), default=None, help=".vdb compression")
    gout.add_argument("--half", action="store_true", default=None, help=".vdb: store values as half floats")
    gout.add_argument("--grid", default=None, help="dense export: which grid (default surface)")
    gout.add_argument("--json", action="store_true", help="print what was written (grids, timings) as JSON on stdout")
    _output_flags(gout)


def _info_options(i: argparse.ArgumentParser) -> None:
    """The options of ``distmap info``."""
    i.add_argument("file", type=Path)
    i.add_argument("--json", action="store_true", help="print a JSON object for scripts")


def _render_options(r: argparse.ArgumentParser) -> None:
    """The options of ``distmap render``."""
    r.add_argument("grid", type=Path)
    r.add_argument("-o", "--output", type=Path, required=True, help="output .png, .jpg/.jpeg or .exr")
    r.add_argument("--size", type=int, default=512, help="image width and height in pixels")
    r.add_argument("--mode", choices=("surface", "volume"), default="surface",
                   help="surface: sphere-trace the zero level set and shade it (Phong); volume: the patent's "
                        "ray caster, compositing the 'density' grid (or one made from the level set) front to "
                        "back through a colour and opacity table")
    r.add_argument("--normals", choices=("cd2", "cd4", "bspline"), default="cd2",
                   help="how shading normals are estimated from the grid: cd2 central differences one "
                        "voxel either side (the patent's), cd4 fourth-order central differences (more accurate "
                        "on smooth surfaces, twice the samples), bspline the derivative of the approximating "
                        "cubic B-spline over 4x4x4 voxels (smoothest, slowest)")
    r.add_argument("--bits", type=int, choices=(8, 16), default=8, help="PNG bits per channel")
    r.add_argument("--exr-type", choices=("half", "float"), default="half",
                   help="an .exr output (linear, unclipped, uncompressed): half or float samples")
    _output_flags(r)


def _view_options(v: argparse.ArgumentParser) -> None:
    """The options of ``distmap view``."""
    v.add_argument("grid", type=Path)
    v.add_argument("-o", "--output", type=Path, required=True)
    v.add_argument("--mode", choices=("surface", "volume"), default=None,
                   help="surface (default for level sets) or volume (default for densities)")
    v.add_argument("--max-mb", type=_positive, default=50.0,
                   help="size limit of the HTML in MiB; larger grids are downsampled (default 50)")
    _output_flags(v)


def _evaluate_options(e: argparse.ArgumentParser) -> None:
    """The options of ``distmap evaluate``."""
    e.add_argument("grid", type=Path, nargs="?")
    e.add_argument("--truth", type=Path, default=None, help="mesh, CAD file (STEP, IGES, BREP or a build123d .py script) or scene .toml")
    e.add_argument("--phantom", choices=("sphere",), default=None)
    e.add_argument("--radius-voxels", type=_positive, default=16.0)
    e.add_argument("--field", choices=("distance", "binary", "gaussian"), default="distance")
    e.add_argument("--samples", type=int, default=20000)
    e.add_argument("--json", type=Path, default=None, dest="json_out")
    e.add_argument("--html", type=Path, default=None)
    e.add_argument("--compare", type=Path, default=None,
                   help="a second grid of the same source: evaluated too, shown beside GRID in the --html viewer")
    _output_flags(e)


def _samples_options(s: argparse.ArgumentParser) -> None:
    """The options of ``distmap samples``."""
    s.add_argument("folder", type=Path, nargs="?", default=Path("samples"))
    s.add_argument("-o", "--output", type=Path, default=Path("out/samples"))


def _batch_options(b: argparse.ArgumentParser) -> None:
    """The options of ``distmap batch``."""
    b.add_argument("sources", nargs="+", help="folders, globs, files, or manifests (.toml with [[asset]], .csv)")
    b.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    b.add_argument("--config", type=Path, default=None, help="TOML file whose [defaults] apply to every asset")
    size = b.add_mutually_exclusive_group()
    size.add_argument("--voxel-size", type=_length, default=None, help="voxel edge for every asset (0.2mm)")
    size.add_argument("--resolution", type=int, default=None,
                      help="voxels across each asset's largest extent for every asset (default 256)")
    b.add_argument("--half-width", type=_positive, default=None, help="band half-width in voxels (default 3)")
    b.add_argument("--format", choices=("vdb", "nvdb", "npz", "nrrd"), default=None, help="output format (vdb)")
    b.add_argument("--sign", default=None, help="mesh sign method for every mesh")
    b.add_argument("--compression", choices=("blosc", "zip", "none"), default=None, help="codec compression")
    b.add_argument("--half", action="store_true", default=None, help=".vdb: half floats")
    b.add_argument("-j", "--jobs", type=int, default=None, help="local worker processes (default: cores)")
    b.add_argument("--scheduler", default=None, help="run on a Dask cluster: tcp://HOST:PORT")
    b.add_argument("--force", action="store_true", help="redo assets that are up to date")
    b.add_argument("--retry", type=int, default=0, help="retries of a failure that may be transient")
    b.add_argument("--timeout", type=_positive, default=None, help="seconds per asset")
    b.add_argument("--worker-memory", "--memory-limit", dest="memory_limit", default=None, metavar="SIZE",
                   help="memory one worker may use, e.g. 4GiB (default: memory / jobs, or the Dask workers' "
                        "limit); an asset estimated over it is split into parts across workers")
    b.add_argument("--no-split", action="store_true", help="refuse assets over --worker-memory instead of splitting")
    b.add_argument("--allow-scripts", action="store_true",
                   help="run every build123d .py script found (they are code: without this, only scripts named "
                        "on their own or in a manifest row with script = true run; the others are refused)")
    b.add_argument("--allow-outside", action="store_true",
                   help="read files outside the folder that lists or holds them (a manifest row's absolute or "
                        "'..' path, a symbolic link out of a walked folder); without this they are refused")
    b.add_argument("--evaluate", action="store_true", help="evaluate each surface against its source")
    b.add_argument("--no-thumbnails", action="store_true", help="skip the thumbnails of the HTML summary")


#: command -> (help line, examples, function adding its arguments); the level-set commands
#: are :mod:`distmap._cli_levelset`'s.
_COMMAND_PARSERS = {
    "convert": ("convert a source into a grid file",
               CONVERT_EXAMPLES, _convert_options),
    "info": ("describe the grids in a .vdb or .npz file",
            INFO_EXAMPLES, _info_options),
    "render": ("render a grid to PNG, JPEG or EXR with the reference renderer",
              RENDER_EXAMPLES, _render_options),
    "view": ("write a self-contained interactive WebGL2 viewer (HTML) of a grid",
            VIEW_EXAMPLES, _view_options),
    "evaluate": ("normal and position error of a grid against ground truth",
                EVALUATE_EXAMPLES, _evaluate_options),
    "samples": ("convert, render and evaluate every bundled sample",
               SAMPLES_EXAMPLES, _samples_options),
    "batch": ("convert folders, globs or manifests of assets (resumable, parallel)",
             BATCH_EXAMPLES, _batch_options),
}


def _add_common_options(parser: argparse.ArgumentParser) -> None:
    """The options every command takes (added in one place, so a new command gets them too)."""
    loud = parser.add_mutually_exclusive_group()
    loud.add_argument("-q", "--quiet", action="store_const", const=0, dest="verbosity", default=1,
                      help="print nothing but warnings, errors and the command's own results")
    loud.add_argument("-v", "--verbose", action="store_const", const=2, dest="verbosity",
                      help="also every stage and the time each step took")


def _say(args, text: str = "") -> None:
    """An informational line on stdout, silenced by ``-q``."""
    if args.verbosity > 0:
        print(text, flush=True)


def _warn(text: str) -> None:
    from distmap._console import warn

    warn(text)


#: Share of a level set's active voxels of uncertain sign above which convert warns.
UNCERTAIN_WARN_SHARE = 0.01
#: Overall normal error over the target by more than this factor is warned about.
OVERALL_WARN_FACTOR = 2.0


def _unit_of(g) -> str:
    unit = g.metadata.get("unit")
    return "" if unit in (None, "", "model", "unknown") else f" {unit}"


def _convert_warnings(grids) -> list[str]:
    """What a user should hear about before trusting ``grids``."""
    out = []
    for g in grids.grids:
        n = g.metadata.get("sign_uncertain_voxels")
        if isinstance(n, (int, float)) and not isinstance(n, bool) and g.active_voxels:
            share = float(n) / g.active_voxels
            if share > UNCERTAIN_WARN_SHARE:
                out.append(f"{g.name}: {100 * share:.1f}% of the band voxels ({int(n):,} of {g.active_voxels:,}) "
                           "have an uncertain sign (the mesh has holes or overlaps); try --repair, or "
                           "--confidence-mask to store them as grid 'sign_uncertain'")
    return out


def _cmd_convert(args) -> int:
    from distmap.converters.dispatch import OUTPUT_FORMATS
    from distmap.progress import stage

    _check_output(args.output, args, suffixes=OUTPUT_FORMATS, inputs=[args.input])
    voxel_size = voxel_unit = None
    if args.voxel_size is not None:
        voxel_size, voxel_unit = args.voxel_size
    with stage(f"convert {args.input}") as top:
        from distmap.converters.dispatch import convert_path, input_kind, write_path

        kind = input_kind(args.input) if args.input.exists() else None
        options = dict(
            interior=args.interior, sign=args.sign, repair=args.repair, iso=args.iso, label=args.label,
            exterior_width=args.exterior_width, interior_width=args.interior_width,
            confidence_mask=args.confidence_mask, split_parts=args.split_parts,
            resolution=args.resolution, scale=args.scale, sigma=args.sigma, method=args.method, exact=args.exact,
            voxel_unit=voxel_unit, slab_memory=args.slab_memory,
            assembly=args.assembly, normals=None if args.normals in (None, "none") else True,
            density=args.density, density_on_surface=args.density_on_surface, air_below=args.air_below,
        )
        # CAD comes out in millimetres unless asked otherwise, as OCCT, build123d and FreeCAD read it.
        unit = args.unit if args.unit is not None else ("mm" if kind == "cad" else None)
        options["unit"] = unit
        t0 = time.perf_counter()
        planned = None
        timings = {}
        if args.max_normal_error is not None:
            if args.voxel_size is not None or args.resolution is not None:
                raise InvalidInputError("--max-normal-error chooses the voxel size: give it without --voxel-size "
                                        "and --resolution")
            from distmap.render.error_model import convert_for_normal_error

            options.pop("resolution")
            options.pop("voxel_unit")
            planned = convert_for_normal_error(args.input, args.max_normal_error, half_width=args.half_width,
                                               **options)
            grids = planned.grids
        else:
            grids = convert_path(args.input, voxel_size=voxel_size, half_width=args.half_width, **options)
        timings["convert_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        with stage(f"writing {args.output}"):
            write_path(args.output, grids, compression=args.compression, half=args.half, grid=args.grid)
        timings["write_s"] = time.perf_counter() - t1
    timings["total_s"] = top.elapsed
    for w in _convert_warnings(grids):
        _warn(w)
    if planned is not None:
        p, chk = planned.plan, planned.check

        def deg(v):
            return "n/a" if v is None else f"{v:.4g} deg"

        lines = [f"model: voxel size {p.voxel_size:.6g} for {p.target_deg:g} deg {p.estimator} {p.statistic} "
                 f"(curvature {p.curvature:.4g}), predicted {deg(p.predicted_deg)}"]
        for a in planned.attempts:
            lines.append(f"  voxel size {a['voxel_size']:.6g}: measured {deg(a['measured_smooth_deg'])} on smooth "
                         f"parts, the figure the target applies to; {deg(a['measured_deg'])} overall, sharp edges "
                         "included" + ("" if a["meets_target"] else "; above the target"))
        if chk is not None and not chk["meets_target"]:
            lines.append(f"target {p.target_deg:g} deg NOT met at voxel size {planned.voxel_size:.6g}")
        if not args.json:
            for line in lines:
                _say(args, line)
        last = planned.attempts[-1] if planned.attempts else None
        overall = None if last is None else last.get("measured_deg")
        if overall is not None and overall > OVERALL_WARN_FACTOR * p.target_deg:
            _warn(f"the overall normal error {overall:.4g} deg, sharp edges included, is {overall / p.target_deg:.0f}x "
                  f"the {p.target_deg:g} deg target, which applies away from sharp edges only; use "
                  "'--normals exact' (CAD) or a smaller voxel size where edges matter")
    if args.json:
        import json

        out = {"input": str(args.input), "output": str(args.output),
               "bytes": args.output.stat().st_size if args.output.is_file() else None,
               "grids": [g.summary() for g in grids.grids], "timings": timings,
               "warnings": _convert_warnings(grids)}
        if planned is not None:
            out["normal_error_plan"] = {"voxel_size": planned.voxel_size, "attempts": planned.attempts}
        print(json.dumps(out, indent=2, default=str))
        return 0
    for g in grids.grids:
        _say(args, f"{g.name}: {g.grid_class.value}, voxel {g.voxel_size:g}{_unit_of(g)}, "
                   f"{g.active_voxels:,} active voxels")
    _say(args, f"wrote {args.output} in {timings['total_s']:.2f} s")
    return 0


def _meta_text(key: str, value) -> str:
    """A metadata value for people: -1 counts as 'not checked', float32 noise rounded."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int) and value == -1 and key.startswith(("mesh_", "sign_", "cad_")):
        return "not checked"
    if isinstance(value, float):
        return f"{value:.7g}"  # float32 holds about 7 significant digits
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_meta_text(key, v) for v in value) + "]"
    return str(value)


def _cmd_info(args) -> int:
    from distmap.converters.dispatch import read_path

    grids = read_path(args.file)
    summary = {"file": str(args.file), "bytes": args.file.stat().st_size,
               "metadata": {k: v for k, v in grids.metadata.items()},
               "grids": [g.summary() for g in grids.grids]}
    if args.json:
        import json

        print(json.dumps(summary, indent=2, default=str))
        return 0
    print(f"{args.file} ({summary['bytes']:,} bytes), {len(grids)} grid(s)")
    for s in summary["grids"]:
        unit = s["metadata"].get("unit")
        unit = "" if unit in (None, "", "model", "unknown") else f" {unit}"
        print(f"  {s['name'] or '(unnamed)'}: {s['class']}, {s['dtype']}")
        print(f"    voxel size {s['voxel_size']:.7g}{unit}  background {s['background']:.7g}"
              + (f"  half-width {s['half_width']:.7g} voxels" if s["half_width"] is not None else ""))
        print(f"    active voxels {s['active_voxels']:,} in {s['leaf_count']:,} leaves, {s['tile_count']:,} tiles")
        if s["bbox_world"] is not None:
            lo, hi = s["bbox_world"]
            print("    bbox world  [" + ", ".join(f"{v:.7g}" for v in lo) + "] -> ["
                  + ", ".join(f"{v:.7g}" for v in hi) + "]" + unit)
        if s["value_range"] is not None:
            print(f"    values      {s['value_range'][0]:.7g} .. {s['value_range'][1]:.7g}")
        print(f"    memory      {s['memory_bytes'] / 2**20:.2f} MiB")
        m = s["transform"]
        print("    transform   index to world, rows of [R|t]: "
              + "; ".join(" ".join(f"{v:.7g}" for v in row) for row in m[:3]))
        for k, v in s["metadata"].items():
            print(f"    {k}: {_meta_text(k, v)}")
    for levels in _lod_sequences(summary["grids"]).values():
        print("  levels of detail: "
              + ", ".join(f"{g['name']} ({g['voxel_size']:.7g})" for g in levels))
    return 0


def _lod_sequences(summaries) -> dict[str, list[dict]]:
    """Grid summaries grouped by their ``lod_of`` metadata, each finest first (only
    sequences of two or more levels). The keys are :mod:`distmap.levelset.lod`'s; read
    here from the metadata so ``info`` imports no level-set code."""
    seqs: dict[str, list[dict]] = {}
    for g in summaries:
        m = g["metadata"]
        if "lod_of" in m and "lod_level" in m:
            seqs.setdefault(str(m["lod_of"]), []).append(g)
    return {k: sorted(v, key=lambda g: int(g["metadata"]["lod_level"])) for k, v in seqs.items() if len(v) > 1}


def _cmd_render(args) -> int:
    from distmap.progress import stage

    # The image suffixes are render/image.py's to know (check_image_path, below).
    _check_output(args.output, args, suffixes=None, inputs=[args.grid])
    with stage(f"render {args.grid}"):
        from distmap.converters.dispatch import read_path
        from distmap.render.image import check_image_path, write_image

        check_image_path(args.output)  # before any work: a suffix we cannot write is refused
        with stage(f"reading {args.grid}"):
            grids = read_path(args.grid)
        from distmap.render import render_grid

        image = render_grid(grids, size=(args.size, args.size), mode=args.mode, normals=args.normals)
        with stage(f"writing {args.output}"):
            write_image(args.output, image, bits=args.bits, exr_type=args.exr_type)
    _say(args, f"wrote {args.output}")
    return 0


def _cmd_view(args) -> int:
    from distmap.converters.dispatch import read_path
    from distmap.render.view import write_view_html

    _check_output(args.output, args, suffixes=(".html", ".htm"), inputs=[args.grid])
    from distmap.progress import stage

    with stage(f"view {args.grid}"):
        with stage(f"reading {args.grid}"):
            grids = read_path(args.grid)
        with stage(f"packing {args.output}"):
            write_view_html(grids, args.output, mode=args.mode, size_limit_bytes=int(args.max_mb * 2**20))
    _say(args, f"wrote {args.output} ({args.output.stat().st_size / 2**20:.2f} MiB)")
    return 0


def _cmd_evaluate(args) -> int:
    if args.phantom is not None and (args.grid is not None or args.truth is not None):
        raise _usage("--phantom takes no GRID and no --truth")
    if args.compare is not None and (args.phantom is not None or args.html is None):
        raise _usage("--compare needs GRID, --truth and --html")
    if args.phantom is None and (args.grid is None or args.truth is None):
        raise _usage("give GRID and --truth SOURCE, or --phantom")
    from distmap.progress import stage

    _check_output(args.json_out, args, suffixes=(".json",), inputs=[args.grid, args.truth, args.compare])
    _check_output(args.html, args, suffixes=(".html", ".htm"), inputs=[args.grid, args.truth, args.compare])
    with stage(f"evaluate {args.grid if args.phantom is None else args.phantom + ' phantom'}"):
        from distmap.render import evaluate_phantom, truth_from_source, write_report_html
        from distmap.render.evaluate import evaluate

        grid = truth = None
        if args.phantom is not None:
            result = evaluate_phantom(args.phantom, radius_voxels=args.radius_voxels, field=args.field)
            if args.html is not None:
                from distmap.render.evaluate import make_phantom

                # The same phantom again (same seed), for the report's error view and render.
                grid, truth = make_phantom(args.phantom, radius_voxels=args.radius_voxels, field=args.field)
        else:
            from distmap.converters.dispatch import read_path

            with stage(f"reading {args.grid}"):
                grid_set = read_path(args.grid)
                grid = grid_set.surface
                other = None if args.compare is None else read_path(args.compare).surface
            with stage(f"ground truth from {args.truth}"):
                # A CAD file is read in the grid's unit (convert writes CAD in mm unless --unit).
                truth = truth_from_source(args.truth, unit=grid.metadata.get("unit"))
            result = evaluate(grid, truth, samples=args.samples)
        d = result.to_dict()
        if args.phantom is None and "lod_of" in grid.metadata:
            from distmap.levelset.lod import levels_of_detail
            from distmap.render.evaluate import evaluate_levels

            levels = levels_of_detail(grid_set, str(grid.metadata["lod_of"]))
            if len(levels) > 1:
                with stage(f"{len(levels)} levels of detail"):
                    level_results = evaluate_levels(levels, truth, samples=args.samples)
                d["levels"] = [{"name": g.name, "level": int(g.metadata["lod_level"]), "voxel_size": g.voxel_size,
                                "normal_error_deg": r.normal_error_stats,
                                "position_error_voxels": r.to_dict()["position_error_voxels"]}
                               for g, r in zip(levels, level_results)]
        if args.json_out is not None:
            import json

            from distmap.formats.atomic import atomic_path

            with atomic_path(args.json_out) as tmp:
                tmp.write_text(json.dumps(d, indent=2, default=str))
        if args.html is not None:
            from distmap.formats.grid import GridClass
            from distmap.render.raycast import render_grid
            from distmap.render.view import error_viewer_html

            with stage(f"report {args.html}"):
                # The error layers live on a level set's surface; a phantom's binary or
                # Gaussian field keeps the static report only.
                viewer = None
                if grid.grid_class is GridClass.LEVEL_SET:
                    other_result = None if args.compare is None else evaluate(other, truth, samples=args.samples)
                    viewer = error_viewer_html(grid, truth, result, compare=other if args.compare else None,
                                               compare_result=other_result)
                write_report_html(result, args.html, grid=grid, truth=truth, render=render_grid(grid, size=384),
                                  viewer_html=viewer)
    print(f"samples: {d['samples']}")
    for est, st in d["normal_error_deg"].items():
        print(f"  normal error {est:>8}: mean {st['mean']:.4f} deg  p95 {st['p95']:.4f}  max {st['max']:.4f}")
    pe = d.get("position_error_voxels")
    if pe:
        print(f"  position error: mean {pe['mean']:.4f} voxels  max {pe['max']:.4f}")
    for r in d["stability"]["regions"]:
        if r["region"] not in d["stability"]["present"]:
            continue
        mark = "  FLAGGED" if r["region"] in d["stability"]["flagged"] else ""
        rest = "n/a" if r["rest_mean_deg"] is None else f"{r['rest_mean_deg']:.4f}"
        print(f"  {r['region']}: {100 * r['fraction']:.1f}% of samples, mean {r['mean_deg']:.4f} deg "
              f"(rest {rest}), |phi| mean {r['position_mean_voxels']:.4f} voxels{mark}")
    for lev in d.get("levels", ()):
        st = lev["normal_error_deg"]["cd2"]
        print(f"  level {lev['level']} {lev['name']} (voxel {lev['voxel_size']:.7g}): normal error cd2 mean "
              f"{st['mean']:.4f} deg  p95 {st['p95']:.4f}  max {st['max']:.4f}")
    return 0


def _cmd_samples(args) -> int:
    from distmap.formats.atomic import check_output_folder
    from distmap.samples_job import headline, run_samples

    check_output_folder(args.output)
    summary = run_samples(args.folder, args.output)  # a stage per asset, which the reporter shows
    ok = [rec["status"] == "converted" for rec in summary["assets"]]
    for rec, good in zip(summary["assets"], ok):
        status = "ok" if good else f"FAILED: {rec['error']}"
        extra = ""
        if good:
            extra = f"{rec['active_voxels']:,} active voxels, {rec['seconds']:.2f} s"
            ne = headline(rec)["normal_error_deg_mean"]
            if ne is not None:
                extra += f", normal error {ne:.3f} deg mean"
        print(f"{Path(rec['source']).name}: {status} {extra}")
    print(f"results in {args.output} (summary.json, summary.md)")
    return 0 if all(ok) else 1


def _batch_line(n: int, total: int, rec: dict) -> str:
    name, status = rec["name"], rec["status"]
    if status == "failed" and rec.get("error_type") == "Refused":
        return f"[{n}/{total}] {name}: REFUSED: {rec.get('error', '').removeprefix('Refused: ')}"
    if status == "failed":
        return f"[{n}/{total}] {name}: FAILED: {rec.get('error')}"
    if status == "up_to_date":
        return f"[{n}/{total}] {name}: up to date ({rec.get('output')})"
    return (f"[{n}/{total}] {name}: converted in {rec.get('seconds', 0):.2f} s, "
            f"{rec.get('active_voxels', 0):,} active voxels -> {rec.get('output')}")


@contextlib.contextmanager
def _sigterm_exits():
    """A plain ``kill`` ends a batch as Ctrl-C does: workers stopped, summary written."""
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _cmd_batch(args) -> int:
    from distmap.batch import collect_assets, load_config, parse_bytes, run_batch

    defaults = load_config(args.config) if args.config is not None else {}
    overrides = {"half_width": args.half_width, "format": args.format, "sign": args.sign,
                 "compression": args.compression, "half": args.half, "resolution": args.resolution}
    if args.voxel_size is not None:
        value, unit = args.voxel_size
        overrides["voxel_size"] = value if unit is None else f"{value}{unit}"
    specs = collect_assets(args.sources, defaults=defaults, overrides=overrides, exclude=[args.output],
                           allow_scripts=args.allow_scripts, allow_outside=args.allow_outside)
    limit = parse_bytes(args.memory_limit) if args.memory_limit is not None else None
    use_bar = sys.stderr.isatty() and args.verbosity > 0
    state = {"n": 0, "total": len(specs), "t0": time.perf_counter()}
    bar = None

    def on_start(total, up_to_date):
        state["total"] = total
        if not use_bar and args.verbosity > 0:
            print(f"{total} assets, {up_to_date} up to date", flush=True)

    def on_record(rec):
        state["n"] += 1
        line = _batch_line(state["n"], state["total"], rec)
        if bar is not None:
            progress, task = bar
            progress.console.print(line, highlight=False, markup=False)
            elapsed = time.perf_counter() - state["t0"]
            progress.update(task, advance=1, rate=f"{state['n'] / elapsed * 60:.1f} assets/min" if elapsed else "")
        elif args.verbosity > 0 or rec["status"] == "failed":
            print(line, flush=True)

    kwargs = dict(jobs=args.jobs, scheduler=args.scheduler, force=args.force, retry=args.retry,
                  timeout=args.timeout, memory_limit=limit, split=not args.no_split, evaluate=args.evaluate,
                  thumbnails=not args.no_thumbnails, on_start=on_start, on_record=on_record)
    with _sigterm_exits():
        if use_bar:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            columns = (TextColumn("batch"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
                       TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())
            with Progress(*columns, transient=False) as progress:
                bar = (progress, progress.add_task("batch", total=len(specs), rate=""))
                result = run_batch(specs, args.output, **kwargs)
        else:
            result = run_batch(specs, args.output, **kwargs)
    c = result.counts()
    worked = sum(1 for r in result.records if not r.get("cached") and r["status"] != "up_to_date")
    rate = f", {worked / result.seconds * 60:.1f} assets/min on {result.executor}" if worked else ""
    refused = f" ({len(result.refused)} refused)" if result.refused else ""
    print(f"{c['converted']} converted, {c['up_to_date']} up to date, {c['failed']} failed{refused} in "
          f"{result.seconds:.1f} s{rate}")
    for rec in result.failed:
        if rec.get("error_type") == "Refused":
            print(f"  refused: {rec['name']}: {rec.get('error', '').removeprefix('Refused: ')}")
        else:
            print(f"  failed: {rec['name']} ({rec['source']}): {rec.get('error')}")
    print(f"summary: {args.output / 'summary.html'} and summary.csv")
    return 0 if result.ok else 1


class _UsageError(InputError):
    pass


def _usage(msg: str) -> _UsageError:
    return _UsageError(msg)


COMMANDS = {
    "convert": _cmd_convert,
    "info": _cmd_info,
    "render": _cmd_render,
    "view": _cmd_view,
    "evaluate": _cmd_evaluate,
    "samples": _cmd_samples,
    "batch": _cmd_batch,
}


def _command(name: str):
    if name in COMMANDS:
        return COMMANDS[name]
    from distmap._cli_levelset import COMMANDS as LEVELSET_COMMANDS

    return LEVELSET_COMMANDS[name]


def _parse(parser: argparse.ArgumentParser, argv) -> argparse.Namespace:
    """Parse ``argv``; an unknown option is reported under its own command's usage, with the
    options it was probably meant to be."""
    args, extra = parser.parse_known_args(argv)
    if not extra:
        return args
    import difflib

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    command = sub.choices[args.command]
    known = [o for a in command._actions for o in a.option_strings if o.startswith("--")]
    hints = []
    for word in extra:
        if word.startswith("-"):
            near = difflib.get_close_matches(word.split("=", 1)[0], known, n=3, cutoff=0.6)
            if near:
                hints.append(f"{word}: did you mean {' or '.join(near)}?")
    command.error(f"unrecognized arguments: {' '.join(extra)}" + "".join(f"\n  {h}" for h in hints))
    raise AssertionError("unreachable: error() exits")


def main(argv=None) -> int:
    """Entry point; returns the exit code."""
    # numpy's OpenBLAS starts a thread per core when numpy loads, and idle BLAS threads
    # spin for a while: on a small machine they take the cores from the kernels' own
    # OpenMP threads (a 512x512 render took 0.1 s longer on 2 cores, numpy's import alone
    # 0.05 s). The commands make no large BLAS calls, so a command runs BLAS on one thread
    # unless told otherwise. Set before any command imports numpy.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_word(argv))
    args = _parse(parser, argv)
    try:
        from distmap._console import make_reporter
        from distmap.progress import reporting

        # batch draws its own progress (assets, not stages) and says so per asset.
        with reporting(make_reporter(args.verbosity) if args.command != "batch" else None):
            code = _command(args.command)(args)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at interpreter exit
        return code
    except BrokenPipeError:
        # The reader went away (``distmap info x.vdb | head``): stop quietly, as a Unix tool does.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except InputError as exc:
        print(f"distmap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except DistmapError as exc:
        print(f"distmap {args.command}: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("distmap: interrupted", file=sys.stderr)
        return 130


#: Commands that end through the interpreter's own exit: they may leave worker processes,
#: a Dask client or pools whose exit handlers shut them down.
_FULL_EXIT = frozenset({"batch", "samples"})


def run() -> None:
    """The ``distmap`` command (console script and ``python -m distmap``): :func:`main`, then exit.

    After a command, the interpreter's teardown frees every object and module one by
    one, each extension's types and bindings too: 0.3 s for OCP's alone, so a CAD
    conversion paid it after its work was done, and 0.03-0.1 s after a large mesh
    conversion or a small command (more than ``vdb_tool``'s whole run on a small grid).
    Every file a command writes is complete, closed and renamed into place before
    :func:`main` returns, so once the standard streams and the log handlers are
    flushed the process ends at once (``os._exit``) and the kernel frees its memory.
    ``batch`` and ``samples`` exit as usual, for the exit handlers of their pools.
    """
    command = _command_word(sys.argv[1:])
    if command == "convert":
        # One conversion, then the process ends: no memory to give back in between.
        from distmap.converters.dispatch import keep_freed_memory

        keep_freed_memory()
    code = main()
    if command in _FULL_EXIT:
        sys.exit(code)
    import logging

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()
