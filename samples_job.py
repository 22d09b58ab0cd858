"""The samples job behind ``./run.sh samples``: the batch engine on ``samples.toml``.

``run_samples(folder, out)`` reads ``folder/samples.toml``, a batch manifest
(:func:`distmap.batch.load_manifest`) listing assets with their options::

    [[asset]]
    path = "scene.toml"        # relative to the folder
    voxel_size = 0.02          # model units (optional: the converter's default)
    half_width = 3             # voxels (optional)
    truth = "scene.toml"       # ground truth for the evaluator (optional)
    options = { sign = "winding" }   # converter options (optional)
    script = true              # only for a build123d .py script: lets it run (it is code)

Each asset goes through :func:`distmap.batch.run_asset`, the function every batch
worker runs, in this process: ``NAME.vdb``, ``NAME.png`` (the reference renderer,
384 pixels), ``NAME.distmap.json`` (the batch sidecar: settings, timings per stage,
grid summaries, evaluator figures) and, at the end, ``summary.json`` and
``summary.md``. Two differences from ``distmap batch``, both for a demo: an asset
without a voxel size keeps its converter's default (a scene's own, a scan's
spacing) instead of 256 voxels across, and only assets with a ``truth`` are
evaluated. One failing asset is recorded with its error and the rest go on; a
script row without ``script = true`` is refused, as in ``distmap batch``.
"""

from __future__ import annotations

import json
from pathlib import Path

from distmap.batch import Status, asset_key, collect_assets, run_asset
from distmap.errors import InvalidInputError
from distmap.formats.atomic import atomic_path
from distmap.progress import stage

__all__ = ["RENDER_SIZE", "run_samples", "headline"]

#: Pixels across each sample's render.
RENDER_SIZE = 384


def headline(rec: dict) -> dict:
    """The figures a person reads first from a sidecar: CD2 normal and position errors (means).

    Returns
    -------
    dict
        ``normal_error_deg_mean`` and ``position_error_voxels_mean``, None where the
        asset was not evaluated.
    """
    ev = rec.get("evaluation") or {}
    return {"normal_error_deg_mean": ((ev.get("normal_error_deg") or {}).get("cd2") or {}).get("mean"),
            "position_error_voxels_mean": (ev.get("position_error_voxels") or {}).get("mean")}


def run_samples(folder, out, *, render_size: int = RENDER_SIZE) -> dict:
    """Run every asset of ``folder/samples.toml`` into ``out``; returns the summary.

    Returns
    -------
    dict
        ``folder`` and ``assets``: the sidecars (see :func:`distmap.batch.run_asset`),
        in manifest order.

    Raises
    ------
    InvalidInputError
        If there is no ``samples.toml`` in ``folder``.
    FormatError
        If it cannot be parsed.
    """
    folder, out = Path(folder), Path(out)
    manifest = folder / "samples.toml"
    if not manifest.is_file():
        raise InvalidInputError(f"{manifest}: no samples manifest")
    specs = collect_assets([manifest])
    out.mkdir(parents=True, exist_ok=True)
    records = []
    with stage("samples", total=len(specs)) as all_assets:
        for n, spec in enumerate(specs, 1):
            evaluate = spec.truth is not None
            # One stage per asset: its start and its end are what a user watching a log sees.
            with stage(f"[{n}/{len(specs)}] {spec.path.name}", announce=True):
                records.append(run_asset(spec, out, key=asset_key(spec, evaluate=evaluate), evaluate=evaluate,
                                         thumbnail_size=render_size, default_resolution=None))
            all_assets.advance()
    summary = {"folder": str(folder), "assets": [dict(r) for r in records]}
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str))
    lines = ["| asset | ok | active voxels | voxel size | seconds | CD2 normal error (mean deg) | "
             "position error (mean voxels) | render |", "|---|---|---|---|---|---|---|---|"]
    for r in records:
        source = Path(r["source"]).name
        if r["status"] == Status.CONVERTED.value:
            h = headline(r)
            ne, pe = h["normal_error_deg_mean"], h["position_error_voxels_mean"]
            lines.append(
                f"| {source} | yes | {r['active_voxels']:,} | {r['voxel_size']:g} | {r['seconds']:.2f} | "
                f"{'' if ne is None else f'{ne:.4f}'} | {'' if pe is None else f'{pe:.4f}'} | "
                f"![]({r.get('thumbnail') or ''}) |"
            )
        else:
            lines.append(f"| {source} | **failed**: {r['error']} | | | | | | |")
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text("# distmap samples\n\n" + "\n".join(lines) + "\n")
    return summary
