"""Convert, write, render and evaluate a list of assets: the README's main job.

``run_samples(folder, out)`` reads ``folder/samples.toml``, a list of assets with
their options::

    [[asset]]
    path = "scene.toml"        # relative to the folder
    voxel_size = 0.02          # model units (optional: the converter's default)
    half_width = 3             # voxels (optional)
    truth = "scene.toml"       # ground truth for the evaluator (optional)
    options = { sign = "winding" }   # converter options (optional)

For each asset it writes ``NAME.vdb``, ``NAME.png`` (reference renderer),
``NAME.json`` (settings, timings per stage, grid summaries, evaluator figures) and,
at the end, ``summary.json`` and ``summary.md``. One failing asset is recorded with
its error and the rest go on.
"""

from __future__ import annotations

import json
import logging
import time
import tomllib
import traceback
from pathlib import Path

from distmap.errors import DistmapError, FormatError, InvalidInputError
from distmap.formats._atomic import atomic_path

__all__ = ["run_asset", "run_samples", "load_manifest"]

logger = logging.getLogger(__name__)


def load_manifest(folder: Path) -> list[dict]:
    """Assets listed in ``folder/samples.toml`` (paths made absolute)."""
    path = Path(folder) / "samples.toml"
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{path}: no samples manifest") from exc
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(f"{path}: invalid TOML ({exc})") from exc
    assets = data.get("asset")
    if not isinstance(assets, list) or not assets:
        raise FormatError(f"{path}: expected one or more [[asset]] tables")
    out = []
    for n, a in enumerate(assets):
        if "path" not in a:
            raise FormatError(f"{path}: [[asset]] number {n + 1} has no 'path'")
        a = dict(a)
        a["path"] = (Path(folder) / a["path"]).resolve()
        if "truth" in a:
            a["truth"] = (Path(folder) / a["truth"]).resolve()
        out.append(a)
    return out


def _write_json(path: Path, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=str))


def run_asset(asset: dict, out: Path) -> dict:
    """Convert one asset and write its grid, render and sidecar; returns its record."""
    from distmap.converters.dispatch import convert_path, write_path

    src = Path(asset["path"])
    name = asset.get("name") or src.name.split(".")[0]
    rec: dict = {"source": str(src.name), "name": name, "ok": False, "stages": {}}
    try:
        t0 = time.perf_counter()
        grids = convert_path(src, voxel_size=asset.get("voxel_size"),
                             half_width=asset.get("half_width"), **asset.get("options", {}))
        rec["stages"]["convert_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        vdb = out / f"{name}.vdb"
        write_path(vdb, grids)
        rec["stages"]["write_s"] = time.perf_counter() - t1
        rec["output"] = vdb.name
        rec["grids"] = [g.summary() for g in grids.grids]
        surface = grids.surface
        rec["active_voxels"] = surface.active_voxels
        rec["voxel_size"] = surface.voxel_size

        from distmap.render import render_grid, write_png

        t2 = time.perf_counter()
        image = render_grid(grids, size=(asset.get("render_size", 384),) * 2)
        write_png(out / f"{name}.png", image)
        rec["stages"]["render_s"] = time.perf_counter() - t2
        rec["render"] = f"{name}.png"

        if asset.get("truth") is not None:
            from distmap.render import truth_from_source
            from distmap.render.evaluate import evaluate

            t3 = time.perf_counter()
            result = evaluate(surface, truth_from_source(asset["truth"]), samples=int(asset.get("samples", 5000)))
            rec["stages"]["evaluate_s"] = time.perf_counter() - t3
            rec["evaluation"] = result.to_dict()
            rec["normal_error_deg_mean"] = rec["evaluation"]["normal_error_deg"]["cd2"]["mean"]
            rec["position_error_voxels_mean"] = rec["evaluation"]["position_error_voxels"]["mean"]
        rec["seconds"] = sum(rec["stages"].values())
        rec["ok"] = True
    except (DistmapError, OSError, ValueError, RuntimeError, MemoryError) as exc:
        # One bad asset must not stop the others: record why and go on.
        rec["error"] = f"{type(exc).__name__}: {exc}"
        rec["traceback"] = traceback.format_exc()
        logger.warning("%s failed: %s", src, exc)
    _write_json(out / f"{name}.json", rec)
    return rec


def run_samples(folder, out) -> dict:
    """Run every asset of ``folder/samples.toml`` into ``out``; returns the summary."""
    folder, out = Path(folder), Path(out)
    assets = load_manifest(folder)
    out.mkdir(parents=True, exist_ok=True)
    records = [run_asset(a, out) for a in assets]
    summary = {"folder": str(folder), "assets": records}
    _write_json(out / "summary.json", summary)
    lines = ["| asset | ok | active voxels | voxel size | seconds | CD2 normal error (mean deg) | position error (mean voxels) | render |",
             "|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r["ok"]:
            ne = r.get("normal_error_deg_mean")
            pe = r.get("position_error_voxels_mean")
            lines.append(
                f"| {r['source']} | yes | {r['active_voxels']:,} | {r['voxel_size']:g} | {r['seconds']:.2f} | "
                f"{'' if ne is None else f'{ne:.4f}'} | {'' if pe is None else f'{pe:.4f}'} | ![]({r['render']}) |"
            )
        else:
            lines.append(f"| {r['source']} | **failed**: {r['error']} | | | | | | |")
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text("# distmap samples\n\n" + "\n".join(lines) + "\n")
    return summary
