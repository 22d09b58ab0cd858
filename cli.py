"""The ``distmap`` command line: parses arguments, calls the library, prints, exits.

Exit codes: 0 success, 2 bad input (unreadable or invalid files, bad options,
requests over a resource limit), 1 any other failure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from pathlib import Path

from distmap import __version__
from distmap.errors import DistmapError, InputError, InvalidInputError

EXAMPLES = """\
examples:
  distmap convert samples/scene.toml -o out/scene.vdb --voxel-size 0.01 --half-width 3
  distmap convert bunny.obj -o bunny.vdb --voxel-size 0.005 --sign auto
  distmap convert part.step -o part.vdb --voxel-size 0.2mm
  distmap convert assembly.step -o parts.vdb --voxel-size 0.5mm --assembly separate --normals exact
  distmap convert head.nii.gz -o head.vdb --iso 500
  distmap convert in.vdb -o out.npz            # copy through our reader and writer
  distmap convert samples/scene.toml -o out/scene.vdb --max-normal-error 0.05   # voxel size from the target
  distmap info out/scene.vdb --json
  distmap render out/scene.vdb -o scene.png --size 512
  distmap render out/scene.vdb -o scene.exr --exr-type float
  distmap evaluate out/scene.vdb --truth samples/scene.toml --json err.json
  distmap evaluate --phantom sphere --radius-voxels 16 --field distance
  distmap samples samples -o out/samples       # the whole demo on the bundled samples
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


def _size(text: str) -> int:
    from distmap.batch import parse_bytes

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


def _output_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--parents", action="store_true", help="create the output's missing folders")
    p.add_argument("--overwrite", action="store_true", help="allow the output to replace an input file")


def _check_output(path: Path | None, args, *, suffixes, inputs=()) -> None:
    """Refuse a bad output before any work: suffix, folder, writability, an input."""
    if path is None:
        return
    from distmap.formats._atomic import check_output

    check_output(path, suffixes=suffixes, inputs=[i for i in inputs if i is not None],
                 overwrite=args.overwrite, parents=args.parents)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="distmap",
        description="Narrow-band signed distance grids from implicit scenes, meshes, CAD and scans.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"distmap {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    c = sub.add_parser("convert", help="convert a source into a grid file", epilog=EXAMPLES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("input", type=Path, help="scene .toml, mesh, CAD file, scan, or a .vdb/.npz grid")
    c.add_argument("-o", "--output", type=Path, required=True, help="output .vdb, .npz, .nrrd, .nii[.gz], .nvdb")
    c.add_argument("--voxel-size", type=_length, default=None,
                   help="voxel edge length; a bare number is in the model's units, or give one: 0.2mm")
    c.add_argument("--max-normal-error", type=_positive, default=None, metavar="DEG",
                   help="choose the voxel size from this normal-error target in degrees (CD2 mean on smooth "
                        "parts, from the curvature and the measured error model), then check it; "
                        "instead of --voxel-size / --resolution")
    c.add_argument("--half-width", type=_positive, default=None,
                   help="band half-width in voxels (default 3, or the scene file's)")
    c.add_argument("--interior", choices=("band", "fill"), default=None,
                   help="fill: store distances through the whole interior")
    c.add_argument("--resolution", type=int, default=None,
                   help="mesh: voxels across the largest extent when no --voxel-size is given (256)")
    c.add_argument("--scale", type=_positive, default=None, help="mesh: multiply coordinates (unit change)")
    c.add_argument("--sign", default=None, help="mesh sign method: auto, winding, pseudonormal, flood, parity")
    c.add_argument("--repair", action="store_true", default=None, help="repair the mesh first (reported)")
    c.add_argument("--exterior-width", type=_positive, default=None,
                   help="mesh: band width outside the surface, voxels (default --half-width)")
    c.add_argument("--interior-width", type=_positive, default=None,
                   help="mesh: band width inside the surface, voxels (default --half-width)")
    c.add_argument("--confidence-mask", action="store_true", default=None,
                   help="mesh: also write grid 'sign_uncertain', the band voxels whose sign is uncertain")
    c.add_argument("--split-parts", action="store_true", default=None,
                   help="mesh: one grid per part (glTF mesh node, 3MF object, OBJ object), named after it")
    c.add_argument("--iso", type=_iso, default=None, help="scan iso-value, or 'auto' (Otsu)")
    c.add_argument("--label", type=_label, default=None, help="label map: one label, or 'all'")
    c.add_argument("--sigma", type=float, default=None,
                   help="scan Gaussian pre-filter sigma in voxels (0 turns it off)")
    c.add_argument("--method", default=None,
                   help="scan route: reinit (default, sub-voxel), mc (marching cubes, then exact distances "
                        "to its triangles) or edt (baseline)")
    c.add_argument("--slab-memory", type=_size, default=None,
                   help="scan: working memory per slab, e.g. 64MiB (a larger volume is done in more slabs; "
                        "the same grid)")
    c.add_argument("--exact", action="store_true", default=None, help="CAD: exact B-rep distances")
    c.add_argument("--assembly", choices=("union", "separate"), default=None,
                   help="CAD: one 'surface' grid for the union of all solids (default), or one grid per solid "
                        "named after its STEP product or label (solid_0, solid_1... when unnamed)")
    c.add_argument("--normals", choices=("none", "exact"), default=None,
                   help="CAD: 'exact' also stores grids normal_x/y/z, the exact B-rep normal at each active voxel "
                        "(a side channel for sharp creases; implies --exact and its cost)")
    c.add_argument("--compression", choices=("blosc", "zip", "none"), default=None, help=".vdb compression")
    c.add_argument("--half", action="store_true", default=None, help=".vdb: store values as half floats")
    c.add_argument("--grid", default=None, help="dense export: which grid (default surface)")
    _output_flags(c)

    i = sub.add_parser("info", help="describe the grids in a .vdb or .npz file")
    i.add_argument("file", type=Path)
    i.add_argument("--json", action="store_true", help="print a JSON object for scripts")

    r = sub.add_parser("render", help="render a grid to PNG with the reference renderer")
    r.add_argument("grid", type=Path)
    r.add_argument("-o", "--output", type=Path, required=True)
    r.add_argument("--size", type=int, default=512)
    r.add_argument("--mode", choices=("surface", "volume"), default="surface")
    r.add_argument("--normals", choices=("cd2", "cd4", "bspline"), default="cd2")
    r.add_argument("--bits", type=int, choices=(8, 16), default=8, help="PNG bits per channel")
    r.add_argument("--exr-type", choices=("half", "float"), default="half",
                   help="an .exr output (linear, unclipped, uncompressed): half or float samples")
    _output_flags(r)

    v = sub.add_parser("view", help="write a self-contained interactive WebGL2 viewer (HTML) of a grid")
    v.add_argument("grid", type=Path)
    v.add_argument("-o", "--output", type=Path, required=True)
    v.add_argument("--mode", choices=("surface", "volume"), default=None,
                   help="surface (default for level sets) or volume (default for densities)")
    v.add_argument("--max-mb", type=_positive, default=50.0,
                   help="size limit of the HTML in MiB; larger grids are downsampled (default 50)")
    _output_flags(v)

    e = sub.add_parser("evaluate", help="normal and position error of a grid against ground truth")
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

    s = sub.add_parser("samples", help="convert, render and evaluate every bundled sample")
    s.add_argument("folder", type=Path, nargs="?", default=Path("samples"))
    s.add_argument("-o", "--output", type=Path, default=Path("out/samples"))

    b = sub.add_parser("batch", help="convert folders, globs or manifests of assets (resumable, parallel)",
                       epilog=BATCH_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    b.add_argument("--evaluate", action="store_true", help="evaluate each surface against its source")
    b.add_argument("--no-thumbnails", action="store_true", help="skip the thumbnails of the HTML summary")
    b.add_argument("-q", "--quiet", action="store_true", help="plain log lines, no progress bar")
    return p


@contextlib.contextmanager
def _status(message: str):
    """A spinner with elapsed time on a terminal; nothing otherwise."""
    if sys.stderr.isatty():
        try:
            from rich.console import Console
        except ImportError:
            Console = None
        if Console is not None:
            with Console(stderr=True).status(message):
                yield
            return
    yield


def _cmd_convert(args) -> int:
    from distmap.converters.dispatch import OUTPUT_FORMATS, convert_path, write_path

    _check_output(args.output, args, suffixes=OUTPUT_FORMATS, inputs=[args.input])
    voxel_size = voxel_unit = None
    if args.voxel_size is not None:
        voxel_size, voxel_unit = args.voxel_size
    options = dict(
        interior=args.interior, sign=args.sign, repair=args.repair, iso=args.iso, label=args.label,
        exterior_width=args.exterior_width, interior_width=args.interior_width,
        confidence_mask=args.confidence_mask, split_parts=args.split_parts,
        resolution=args.resolution, scale=args.scale, sigma=args.sigma, method=args.method, exact=args.exact, voxel_unit=voxel_unit,
        slab_memory=args.slab_memory,
        assembly=args.assembly, normals=None if args.normals in (None, "none") else True,
    )
    t0 = time.perf_counter()
    planned = None
    if args.max_normal_error is not None:
        if args.voxel_size is not None or args.resolution is not None:
            raise InvalidInputError("--max-normal-error chooses the voxel size: give it without --voxel-size "
                                    "and --resolution")
        from distmap.render.error_model import convert_for_normal_error

        options.pop("resolution")
        options.pop("voxel_unit")
        with _status(f"converting {args.input} for {args.max_normal_error:g} deg"):
            planned = convert_for_normal_error(args.input, args.max_normal_error, half_width=args.half_width,
                                               **options)
            grids = planned.grids
            write_path(args.output, grids, compression=args.compression, half=args.half, grid=args.grid)
    else:
        with _status(f"converting {args.input}"):
            grids = convert_path(args.input, voxel_size=voxel_size, half_width=args.half_width, **options)
            write_path(args.output, grids, compression=args.compression, half=args.half, grid=args.grid)
    dt = time.perf_counter() - t0
    if planned is not None:
        p, chk = planned.plan, planned.check

        def deg(v):
            return "n/a" if v is None else f"{v:.4g} deg"

        print(f"model: voxel size {p.voxel_size:.6g} for {p.target_deg:g} deg {p.estimator} {p.statistic} "
              f"(curvature {p.curvature:.4g}), predicted {deg(p.predicted_deg)}")
        for a in planned.attempts:
            print(f"  voxel size {a['voxel_size']:.6g}: measured {deg(a['measured_smooth_deg'])} away from sharp "
                  f"edges ({deg(a['measured_deg'])} overall)" + ("" if a["meets_target"] else ", above the target"))
        if chk is not None and not chk["meets_target"]:
            print(f"target {p.target_deg:g} deg NOT met at voxel size {planned.voxel_size:.6g}")
    for g in grids.grids:
        print(f"{g.name}: {g.grid_class.value}, voxel {g.voxel_size:g}, {g.active_voxels:,} active voxels")
    print(f"wrote {args.output} in {dt:.2f} s")
    return 0


def _cmd_info(args) -> int:
    from distmap.converters.dispatch import read_path

    grids = read_path(args.file)
    summary = {"file": str(args.file), "bytes": args.file.stat().st_size,
               "metadata": {k: v for k, v in grids.metadata.items()},
               "grids": [g.summary() for g in grids.grids]}
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    print(f"{args.file} ({summary['bytes']:,} bytes), {len(grids)} grid(s)")
    for s in summary["grids"]:
        print(f"  {s['name'] or '(unnamed)'}: {s['class']}, {s['dtype']}")
        print(f"    voxel size {s['voxel_size']:g}  background {s['background']:g}"
              + (f"  half-width {s['half_width']:g} voxels" if s["half_width"] is not None else ""))
        print(f"    active voxels {s['active_voxels']:,} in {s['leaf_count']:,} leaves, {s['tile_count']:,} tiles")
        if s["bbox_world"] is not None:
            lo, hi = s["bbox_world"]
            print("    bbox world  [" + ", ".join(f"{v:g}" for v in lo) + "] -> [" + ", ".join(f"{v:g}" for v in hi) + "]")
        if s["value_range"] is not None:
            print(f"    values      {s['value_range'][0]:g} .. {s['value_range'][1]:g}")
        print(f"    memory      {s['memory_bytes'] / 2**20:.2f} MiB")
        m = s["transform"]
        print("    transform   " + "; ".join(" ".join(f"{v:g}" for v in row) for row in m[:3]))
        for k, v in s["metadata"].items():
            print(f"    {k}: {v}")
    return 0


def _cmd_render(args) -> int:
    from distmap.converters.dispatch import read_path
    from distmap.render import render_grid, write_png

    _check_output(args.output, args, suffixes=(".png", ".exr"), inputs=[args.grid])
    grids = read_path(args.grid)
    with _status(f"rendering {args.grid}"):
        image = render_grid(grids, size=(args.size, args.size), mode=args.mode, normals=args.normals)
        if args.output.suffix.lower() == ".exr":
            from distmap.render.exr import write_exr

            write_exr(args.output, image, pixel_type=args.exr_type)
        else:
            write_png(args.output, image, bits=args.bits)
    print(f"wrote {args.output}")
    return 0


def _cmd_view(args) -> int:
    from distmap.converters.dispatch import read_path
    from distmap.render.view import write_view_html

    _check_output(args.output, args, suffixes=(".html", ".htm"), inputs=[args.grid])
    grids = read_path(args.grid)
    with _status(f"packing {args.grid}"):
        write_view_html(grids, args.output, mode=args.mode, size_limit_bytes=int(args.max_mb * 2**20))
    print(f"wrote {args.output} ({args.output.stat().st_size / 2**20:.2f} MiB)")
    return 0


def _cmd_evaluate(args) -> int:
    if args.phantom is not None and (args.grid is not None or args.truth is not None):
        raise _usage("--phantom takes no GRID and no --truth")
    if args.compare is not None and (args.phantom is not None or args.html is None):
        raise _usage("--compare needs GRID, --truth and --html")
    if args.phantom is None and (args.grid is None or args.truth is None):
        raise _usage("give GRID and --truth SOURCE, or --phantom")
    from distmap.render import evaluate_phantom, truth_from_source, write_report_html
    from distmap.render.evaluate import evaluate

    _check_output(args.json_out, args, suffixes=(".json",), inputs=[args.grid, args.truth, args.compare])
    _check_output(args.html, args, suffixes=(".html", ".htm"), inputs=[args.grid, args.truth, args.compare])
    grid = truth = None
    if args.phantom is not None:
        result = evaluate_phantom(args.phantom, radius_voxels=args.radius_voxels, field=args.field)
        if args.html is not None:
            from distmap.render.evaluate import make_phantom

            # The same phantom again (same seed), for the report's error view and render.
            grid, truth = make_phantom(args.phantom, radius_voxels=args.radius_voxels, field=args.field)
    else:
        from distmap.converters.dispatch import read_path

        grid, truth = read_path(args.grid).surface, truth_from_source(args.truth)
        other = None if args.compare is None else read_path(args.compare).surface
        result = evaluate(grid, truth, samples=args.samples)
    d = result.to_dict()
    if args.json_out is not None:
        from distmap.formats._atomic import atomic_path

        with atomic_path(args.json_out) as tmp:
            tmp.write_text(json.dumps(d, indent=2, default=str))
    if args.html is not None:
        from distmap.formats.grid import GridClass
        from distmap.render.raycast import render_grid
        from distmap.render.view import error_viewer_html

        # The error layers live on a level set's surface; a phantom's binary or Gaussian
        # field keeps the static report only.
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
    return 0


def _cmd_samples(args) -> int:
    from distmap.formats._atomic import check_output_folder
    from distmap.pipeline import headline, run_samples

    check_output_folder(args.output)
    summary = run_samples(args.folder, args.output)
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


BATCH_EXAMPLES = """\
examples:
  distmap batch assets/ -o out/                      # every mesh, CAD part and scan, 256 voxels across
  distmap batch "meshes/**/*.obj" cad/ -o out/ --resolution 128 --format nvdb -j 4
  distmap batch library.csv -o out/ --timeout 600 --retry 1 --worker-memory 8GiB  # larger: split
  distmap batch library.toml -o /shared/out --scheduler tcp://10.0.0.5:8786
  distmap batch assets/ -o out/                      # again: only what changed is converted

manifest.csv:  path,voxel_size,resolution,half_width,sign,format,name,script
               parts/bracket.step,0.2mm,,3,,nvdb,bracket,
               parts/hinge.py,0.5mm,,,,,,true
               scans/head.nii.gz,,192,,,,,

scripts: a build123d .py script is code. It runs only when named on its own
  (distmap batch parts/hinge.py), in a manifest row with script = true, or with
  --allow-scripts; a script found by a folder walk or a glob is refused (listed
  with the reason in the summary), and the other assets are converted.
outputs: a manifest's output must be a relative path that stays inside -o (no
  absolute path, no '..', no symbolic link out); a row that does not is refused.
exit code: 0 when every asset is converted or up to date; 1 when some failed or
  were refused (the rest are converted; see summary.csv); 2 for bad arguments or
  an unreadable manifest (nothing is run).
"""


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
                           allow_scripts=args.allow_scripts)
    limit = parse_bytes(args.memory_limit) if args.memory_limit is not None else None
    use_bar = sys.stderr.isatty() and not args.quiet
    state = {"n": 0, "total": len(specs), "t0": time.perf_counter()}
    bar = None

    def on_start(total, up_to_date):
        state["total"] = total
        if not use_bar:
            print(f"{total} assets, {up_to_date} up to date", flush=True)

    def on_record(rec):
        state["n"] += 1
        line = _batch_line(state["n"], state["total"], rec)
        if bar is not None:
            progress, task = bar
            progress.console.print(line, highlight=False, markup=False)
            elapsed = time.perf_counter() - state["t0"]
            progress.update(task, advance=1, rate=f"{state['n'] / elapsed * 60:.1f} assets/min" if elapsed else "")
        else:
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


def main(argv=None) -> int:
    """Entry point; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except InputError as exc:
        print(f"distmap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except DistmapError as exc:
        print(f"distmap {args.command}: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("distmap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
