"""A self-contained HTML report of an evaluation: tables and embedded PNG plots.

Everything is inline (``data:image/png;base64`` images, a ``<style>`` block, no
scripts), so the file opens with no network. The report shows where the error is
large, not only its mean: error histograms on a log axis, error against distance to
sharp edges, the error-view render and the worst samples.
"""

from __future__ import annotations

import base64
import html
import io
import logging
from pathlib import Path

import numpy as np

from distmap._deps import optional_import
from distmap.errors import InvalidInputError
from distmap.formats.atomic import atomic_path
from distmap.render.evaluate import EDGE_BINS_VOXELS, EvaluationResult, error_view
from distmap.render.png import encode_png

__all__ = ["write_report_html", "report_html"]

logger = logging.getLogger(__name__)

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f0f0f0; } td.l, th.l { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { color: #555; font-size: 0.9em; }
"""


def _pyplot():
    mpl = optional_import("matplotlib", extra="render")
    mpl.use("Agg", force=False)
    return optional_import("matplotlib.pyplot", extra="render")


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    _pyplot().close(fig)
    return buf.getvalue()


def _img_tag(png: bytes, alt: str) -> str:
    b64 = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if v == 0:
        return "0"
    if abs(v) >= 100:
        return f"{v:.1f}"
    if abs(v) >= 0.01:
        return f"{v:.4f}"
    return f"{v:.3e}"


def _stats_table(rows: dict, *, label: str) -> str:
    keys = ("mean", "rms", "median", "p95", "p99", "max", "count", "invalid")
    head = "".join(f"<th>{k}</th>" for k in keys)
    body = []
    for name, s in rows.items():
        cells = "".join(f"<td>{_fmt(s.get(k))}</td>" for k in keys)
        body.append(f'<tr><td class="l">{html.escape(str(name))}</td>{cells}</tr>')
    return f'<table><tr><th class="l">{html.escape(label)}</th>{head}</tr>{"".join(body)}</table>'


def _histogram(result: EvaluationResult) -> bytes:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    allv = np.concatenate([v[np.isfinite(v)] for v in result.normal_errors.values()] or [np.zeros(1)])
    pos = allv[allv > 0]
    lo = max(float(pos.min()) if pos.size else 1e-4, 1e-6)
    hi = max(float(pos.max()) if pos.size else 1.0, lo * 10)
    bins = np.logspace(np.log10(lo), np.log10(hi), 60)
    for name, v in result.normal_errors.items():
        f = v[np.isfinite(v) & (v > 0)]
        ax.hist(f, bins=bins, histtype="step", linewidth=1.5, label=f"{name} (mean {np.mean(f):.3g}°)" if f.size else name)
    ax.set_xscale("log")
    ax.set_xlabel("angular normal error (degrees)")
    ax.set_ylabel("samples")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _fig_png(fig)


def _position_hist(result: EvaluationResult) -> bytes:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 3.0))
    v = result.position_error_voxels
    v = v[np.isfinite(v)]
    ax.hist(v, bins=60, color="#4477aa")
    ax.set_xlabel("zero-set position error |phi| (voxels)")
    ax.set_ylabel("samples")
    ax.grid(alpha=0.3)
    return _fig_png(fig)


def _edge_plot(result: EvaluationResult) -> bytes | None:
    d = result.edge_distance_voxels
    if d is None or not np.isfinite(d).any():
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    finite = np.isfinite(d)
    top = max(float(np.percentile(d[finite], 99)), 1.0)
    edges = np.linspace(0, top, 25)
    mids = 0.5 * (edges[1:] + edges[:-1])
    for name, v in result.normal_errors.items():
        ax.scatter(np.minimum(d, top * 1.02), v, s=2, alpha=0.15)
        means = [np.nanmean(v[(d >= a) & (d < b)]) if np.any((d >= a) & (d < b)) else np.nan
                 for a, b in zip(edges[:-1], edges[1:])]
        ax.plot(mids, means, linewidth=2, label=f"{name} (bin mean)")
    ax.set_yscale("log")
    ax.set_xlabel("distance to nearest sharp edge (voxels)")
    ax.set_ylabel("normal error (degrees)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _fig_png(fig)


def _error_view_png(image: np.ndarray, vmax: float, cmap: str) -> bytes:
    plt = _pyplot()
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(6.0, 6.0 * h / w + 0.6))
    ax.imshow(np.clip(image, 0, 1), interpolation="nearest")
    ax.set_axis_off()
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, fraction=0.046, pad=0.02, label="normal error (degrees)")
    return _fig_png(fig)


def report_html(result: EvaluationResult, *, title: str | None = None, grid=None, truth=None,
                estimator: str = "cd2", view_size=(384, 384), error_image=None, render=None,
                cmap: str = "inferno", viewer_html: str | None = None) -> str:
    """The report as an HTML string (see :func:`write_report_html`)."""
    if not isinstance(result, EvaluationResult):
        raise InvalidInputError(f"result must be an EvaluationResult, got {type(result).__name__}")
    d = result.to_dict()
    title = title or f"Normal accuracy: {d['grid'].get('name', 'grid')} against {d['truth'].get('kind', 'truth')}"
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    g = d["grid"]
    parts.append(
        f"<p class='note'>Grid <b>{html.escape(str(g.get('name')))}</b> ({html.escape(str(g.get('class')))}), "
        f"voxel size {_fmt(g.get('voxel_size'))}, {_fmt(g.get('active_voxels'))} active voxels; "
        f"{d['samples']} area-uniform samples on the true surface (seed {d['params'].get('seed')}).</p>"
    )
    parts.append("<h2>Summary</h2>")
    parts.append(_stats_table(d["normal_error_deg"], label="normal error (deg)"))
    parts.append(_stats_table({"|phi| at true surface": d["position_error_voxels"]}, label="position (voxels)"))
    if d["eikonal_residual"] is not None:
        parts.append(_stats_table({"| |grad phi| - 1 |": d["eikonal_residual"]}, label="eikonal residual"))
    if d["sign_errors"] is not None:
        s = d["sign_errors"]
        parts.append(f"<p>Sign errors: <b>{s['errors']}</b> of {s['checked']} band voxels "
                     f"({100 * s['fraction']:.3f}%) whose true distance exceeds {s['tolerance_voxels']} voxels.</p>")
    if d["faceting_error_deg"] is not None:
        parts.append("<h2>Faceting against voxel error</h2>")
        parts.append(_stats_table({"mesh against shape": d["faceting_error_deg"]}, label="faceting (deg)"))
        parts.append(_stats_table(d["normal_error_vs_reference_deg"], label="estimate against shape (deg)"))

    parts.append("<h2>Error distribution</h2>")
    parts.append(_img_tag(_histogram(result), "histogram of normal errors"))
    parts.append(_img_tag(_position_hist(result), "histogram of position errors"))

    edge_png = _edge_plot(result)
    if edge_png is not None:
        parts.append("<h2>Error against distance to sharp edges</h2>")
        parts.append(f"<p class='note'>Edges with a dihedral angle above {d['params'].get('edge_angle_deg')}°. "
                     "Normals within a voxel or two of a crease blend both sides.</p>")
        parts.append(_img_tag(edge_png, "normal error against distance to sharp edges"))
        rows = []
        for name, bins in d["edge_bins"].items():
            for b in bins:
                hi = "∞" if b["hi_voxels"] is None else _fmt(b["hi_voxels"])
                rows.append(f"<tr><td class='l'>{html.escape(name)}</td><td>{_fmt(b['lo_voxels'])}–{hi}</td>"
                            f"<td>{b['count']}</td><td>{_fmt(b['mean'])}</td><td>{_fmt(b['p95'])}</td>"
                            f"<td>{_fmt(b['max'])}</td></tr>")
        parts.append("<table><tr><th class='l'>estimator</th><th>distance (voxels)</th><th>count</th>"
                     f"<th>mean</th><th>p95</th><th>max</th></tr>{''.join(rows)}</table>")
    elif result.edge_distance_voxels is not None:
        parts.append("<p class='note'>The true surface has no sharp edges.</p>")

    st = d["stability"]
    if st["regions"] or st["thickness_bins"] is not None:
        parts.append("<h2>Stability: where the error is large</h2>")
        parts.append("<p class='note'>Error in fragile regions against the rest of the surface "
                     f"({html.escape(str(st['estimator']))}): near sharp edges, across walls thinner than two "
                     "voxels (local thickness along the inward normal), at features below a voxel. "
                     "</p>")
        present = ", ".join(html.escape(f) for f in st["present"]) or "none"
        flagged = ", ".join(html.escape(f) for f in st["flagged"]) or "none"
        parts.append(f"<p>Regions with at least 1% of the samples: {present}. <b>Flagged</b> (twice the rest's "
                     f"mean normal or position error): {flagged}.</p>")
        rows = []
        for r in st["regions"]:
            rows.append(f"<tr><td class='l'>{html.escape(r['region'])}</td><td>{r['count']}</td>"
                        f"<td>{100 * r['fraction']:.2f}%</td><td>{_fmt(r['mean_deg'])}</td>"
                        f"<td>{_fmt(r['p95_deg'])}</td>"
                        f"<td>{_fmt(r['max_deg'])}</td><td>{_fmt(r['rest_mean_deg'])}</td><td>{_fmt(r['ratio'])}</td>"
                        f"<td>{_fmt(r['position_mean_voxels'])}</td><td>{_fmt(r['position_ratio'])}</td></tr>")
        if rows:
            parts.append("<table><tr><th class='l'>region</th><th>samples</th><th>share</th><th>mean (deg)</th>"
                         "<th>p95</th><th>max</th><th>rest mean</th><th>ratio</th><th>|phi| mean (voxels)</th>"
                         "<th>ratio</th></tr>" + "".join(rows) + "</table>")
        if st["thickness_bins"] is not None:
            rows = []
            pos = st["position_by_thickness"]
            for name, bins in st["thickness_bins"].items():
                for b, pb in zip(bins, pos):
                    hi = "∞" if b["hi_voxels"] is None else _fmt(b["hi_voxels"])
                    rows.append(f"<tr><td class='l'>{html.escape(name)}</td><td>{_fmt(b['lo_voxels'])}–{hi}</td>"
                                f"<td>{b['count']}</td><td>{_fmt(b['mean'])}</td><td>{_fmt(b['p95'])}</td>"
                                f"<td>{_fmt(b['max'])}</td><td>{_fmt(pb['mean'])}</td></tr>")
            parts.append("<table><tr><th class='l'>estimator</th><th>thickness (voxels)</th><th>count</th>"
                         "<th>mean (deg)</th><th>p95</th><th>max</th><th>|phi| mean (voxels)</th></tr>"
                         + "".join(rows) + "</table>")

    if viewer_html is not None:
        # The viewer is a page of its own in a frame: its scripts stay out of this page,
        # which keeps working (and printing) without them.
        parts.append("<h2>Interactive view</h2><p class='note'>Drag to orbit, wheel to zoom, shift-drag to pan, "
                     "R to reset; the layer menu switches estimator; click a marked sample (worst 1%) for its "
                     "error. Needs WebGL2; the static images below need nothing.</p>")
        parts.append(f'<iframe title="interactive normal-error view" style="width:100%;height:640px;border:1px '
                     f'solid #ccc" srcdoc="{html.escape(viewer_html, quote=True)}"></iframe>')
    if error_image is None and grid is not None and truth is not None:
        img, _, vmax = error_view(grid, truth, estimator=estimator, size=view_size, cmap=cmap)
        error_image = (img, vmax)
    if error_image is not None:
        img, vmax = error_image
        parts.append(f"<h2>Error view ({html.escape(str(estimator))})</h2>")
        parts.append(_img_tag(_error_view_png(np.asarray(img), float(vmax), cmap), "error view render"))
    if render is not None:
        parts.append("<h2>Render</h2>")
        parts.append(_img_tag(encode_png(np.asarray(render)), "render"))

    est0 = next(iter(result.normal_errors))
    parts.append(f"<h2>Worst samples ({html.escape(est0)})</h2>")
    rows = []
    for w in result.worst(est0, 10):
        rows.append(f"<tr><td>{_fmt(w['error_deg'])}</td><td class='l'>"
                    f"{', '.join(f'{x:.5g}' for x in w['point'])}</td>"
                    f"<td>{_fmt(w['edge_distance_voxels'])}</td><td>{_fmt(w['position_error_voxels'])}</td></tr>")
    parts.append("<table><tr><th>error (deg)</th><th class='l'>point (world)</th>"
                 f"<th>edge distance (voxels)</th><th>|phi| (voxels)</th></tr>{''.join(rows)}</table>")
    parts.append(f"<p class='note'>Edge bins (voxels): {', '.join(_fmt(e) for e in EDGE_BINS_VOXELS[:-1])}, ∞. "
                 "Angles by atan2(|a×b|, a·b).</p></body></html>")
    return "".join(parts)


def write_report_html(result: EvaluationResult, path, *, title: str | None = None, grid=None, truth=None,
                      estimator: str = "cd2", view_size=(384, 384), error_image=None, render=None,
                      cmap: str = "inferno", viewer_html: str | None = None) -> None:
    """Write a self-contained HTML report of an evaluation.

    Parameters
    ----------
    result : EvaluationResult
    path : str or PathLike
        Output file (written to a temporary file and renamed).
    title : str, optional
    grid, truth : optional
        When both are given, the report includes an error-view render
        (:func:`distmap.render.evaluate.error_view`) with ``estimator`` at ``view_size``.
    error_image : (image (H, W, 3), vmax) tuple, optional
        A precomputed error view instead.
    render : (H, W, 3|4) array, optional
        A shaded render to include.
    cmap : str
        Colour map of the error view.
    viewer_html : str, optional
        An interactive viewer page (:func:`distmap.render.view.error_viewer_html`),
        embedded in a frame.

    Raises
    ------
    InvalidInputError
        If ``result`` is not an EvaluationResult.
    MissingDependencyError
        If matplotlib is not installed (``pip install 'distmap[render]'``).
    """
    text = report_html(result, title=title, grid=grid, truth=truth, estimator=estimator, view_size=view_size,
                       error_image=error_image, render=render, cmap=cmap, viewer_html=viewer_html)
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(text, encoding="utf-8")
