"""The run's summary: ``summary.json``, ``summary.csv`` (one row per asset) and ``summary.html``."""

from __future__ import annotations

import csv
import html
import io
from pathlib import Path
from typing import TYPE_CHECKING

from distmap import __version__
from distmap.batch.specs import _SUMMARY_FILES, REFUSED, Status, _write_json
from distmap.formats.atomic import atomic_path

if TYPE_CHECKING:  # the run imports this module
    from distmap.batch.asset import AssetRecord
    from distmap.batch.run import BatchResult

# -- summaries ------------------------------------------------------------------------
_CSV_COLUMNS = ("name", "status", "source", "kind", "output", "file_bytes", "voxel_size", "resolution",
                "active_voxels", "seconds", "bounds_s", "convert_s", "write_s", "thumbnail_s", "evaluate_s",
                "peak_rss_mib", "memory_estimate_bytes", "attempt", "warnings", "error")


def _row(r: AssetRecord) -> dict:
    row = {c: r.get(c) for c in _CSV_COLUMNS}
    for k, v in (r.get("stages") or {}).items():
        if k in row:
            row[k] = round(v, 4)
    row["warnings"] = len(r.get("warnings") or [])
    if r["status"] == Status.UP_TO_DATE.value:
        row["seconds"] = 0.0
    return row


def write_summary(result: BatchResult) -> list[Path]:
    """``summary.json``, ``summary.csv`` and ``summary.html`` of a run, in its output folder."""
    out = result.out_dir
    _write_json(out / "summary.json", {
        "distmap": __version__, "executor": result.executor, "seconds": result.seconds,
        "counts": result.counts(), "refused": len(result.refused), "swept_temporaries": list(result.swept),
        "assets": [{k: v for k, v in r.items() if k != "traceback"} for r in result.records],
    })
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in result.records:
        w.writerow(_row(r))
    with atomic_path(out / "summary.csv") as tmp:
        tmp.write_text(buf.getvalue())
    with atomic_path(out / "summary.html") as tmp:
        tmp.write_text(_html(result))
    return [out / n for n in _SUMMARY_FILES]


def _html(result: BatchResult) -> str:
    e = html.escape
    c = result.counts()
    rows = []
    for r in result.records:
        thumb = r.get("thumbnail")
        img = f'<img src="{e(thumb)}" width="96" height="96" alt="">' if thumb else ""
        status = "refused" if r.get("error_type") == REFUSED else r["status"]
        cls = {"failed": "bad", "refused": "bad", "converted": "ok", "up_to_date": "same"}.get(status, "")
        ev = r.get("evaluation") or {}
        ne = (ev.get("normal_error_deg") or {}).get("cd2", {}).get("mean") if isinstance(ev, dict) else None
        viewer = r.get("viewer")
        name = f'<a href="{e(viewer)}">{e(r["name"])}</a>' if viewer else e(r["name"])
        cells = [
            img, name, f'<span class="{cls}">{e(status)}</span>', e(Path(r.get("source", "")).name),
            e(r.get("output") or ""), f"{r.get('active_voxels') or '':,}" if r.get("active_voxels") else "",
            f"{r['voxel_size']:.4g}" if r.get("voxel_size") else "",
            f"{r.get('file_bytes', 0) / 2**20:.2f}" if r.get("file_bytes") else "",
            (f"{r.get('seconds') or 0:.2f}" if status == "converted"
             else f'<span class="same">{r["converted_seconds"]:.2f}</span>' if r.get("converted_seconds") else ""),
            "" if ne is None else f"{ne:.3f}",
            e(r.get("error") or "; ".join(r.get("warnings") or [])),
        ]
        rows.append("<tr>" + "".join(f"<td>{x}</td>" for x in cells[:-1]) + f'<td class="msg">{cells[-1]}</td></tr>')
    head = ["", "asset", "status", "source", "output", "active voxels", "voxel size", "MiB", "seconds",
            "normal error (deg)", "error / warnings"]
    return (
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>distmap batch</title>\n<style>"
        "body{font-family:sans-serif}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px;"
        "vertical-align:middle}td.msg{min-width:24em;max-width:48em;word-break:break-word;font-size:90%}"
        ".bad{color:#b00;font-weight:bold}.ok{color:#070}.same{color:#777}</style></head>\n"
        f"<body><h1>distmap batch</h1><p>{c['converted']} converted, {c['up_to_date']} up to date, "
        f"{c['failed']} failed ({len(result.refused)} refused), {result.seconds:.1f} s"
        + (f" on {e(result.executor)}" if result.executor != "none" else " (nothing to convert)")
        + "; grey seconds: the earlier run that converted it</p>\n<table><tr>"
        + "".join(f"<th>{h}</th>" for h in head) + "</tr>\n" + "\n".join(rows) + "\n</table></body></html>\n"
    )
