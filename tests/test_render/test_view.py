"""The interactive viewer: its JavaScript's own tests, and the page in headless Chromium.

Chromium draws WebGL2 through SwiftShader (software), in a network namespace with no
network at all where ``unshare`` is allowed. The screenshot of the viewer must match
the reference renderer's image of the same grid from the same default camera.
"""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import TORUS_SCENE
from distmap.errors import InvalidInputError
from distmap.render.camera import frame_bbox
from distmap.render.evaluate import evaluate, make_phantom
from distmap.render.raycast import default_lights
from distmap.render.view import (
    SIZE_LIMIT_BYTES,
    error_viewer_html,
    pack_field,
    view_html,
    write_view_html,
)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NODE = shutil.which("node")
ROOT = Path(__file__).resolve().parents[2]
BACKGROUND = np.array([0.11, 0.11, 0.13]) * 255.0
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")


def _offline_prefix() -> list[str]:
    """``unshare -rn``: a user and network namespace with only a down loopback."""
    u = shutil.which("unshare")
    if u and subprocess.run([u, "-rn", "true"], capture_output=True).returncode == 0:
        return [u, "-rn"]
    return []


def _chromium(args, tmp_path, *, timeout=240):
    flags = ["--headless", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--hide-scrollbars",
             f"--user-data-dir={tmp_path / 'profile'}"]
    return subprocess.run([*_offline_prefix(), CHROMIUM, *flags, *args], capture_output=True, timeout=timeout,
                          text=True)


def _screenshot(page: Path, tmp_path, *, size=(512, 512), fragment="clean=1", name="shot.png") -> np.ndarray:
    shot = tmp_path / name
    r = _chromium([f"--screenshot={shot}", f"--window-size={size[0]},{size[1]}", "--virtual-time-budget=60000",
                   f"{page.as_uri()}#{fragment}"], tmp_path)
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    return np.asarray(Image.open(shot).convert("RGB"), dtype=float)


def _dump_dom(page: Path, tmp_path, *, fragment="") -> str:
    r = _chromium(["--window-size=512,655", "--virtual-time-budget=60000", "--dump-dom",
                   f"{page.as_uri()}#{fragment}"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def _object(img: np.ndarray) -> np.ndarray:
    return np.abs(img - BACKGROUND).sum(-1) > 6.0


def _compare(view: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """(silhouette IoU, Pearson r of the grey level on pixels both cover, mean absolute
    difference there in 8-bit levels)."""
    a, b = _object(view), _object(ref)
    iou = float((a & b).sum() / max((a | b).sum(), 1))
    both = a & b
    r = float(np.corrcoef(view[both].mean(1), ref[both].mean(1))[0, 1])
    return iou, r, float(np.abs(view[both] - ref[both]).mean())


# -- the JavaScript's own tests ---------------------------------------------------------
@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_viewer_javascript_unit_tests_pass():
    r = subprocess.run([NODE, "--test", str(ROOT / "tests" / "test_render" / "viewer_js")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert re.search(r"# pass [1-9]", r.stdout) and "# fail 0" in r.stdout


@pytest.mark.skipif(NODE is None, reason="node is not installed")
@pytest.mark.parametrize("size", [(512, 512), (800, 450)], ids=["square", "wide"])
def test_javascript_camera_is_the_python_camera(size):
    """frameBox, ray directions and default lights against frame_bbox, Camera.rays and
    default_lights of the reference renderer."""
    lo, hi = [-1.0, -0.4, -0.6], [1.2, 0.5, 0.7]
    w, h = size
    pix = [[0, 0], [w - 1, h - 1], [w // 3, h // 2]]
    script = (f"const C = require({json.dumps(str(ROOT / 'render' / 'viewer' / 'camera.js'))});"
              f"const c = C.frameBox({lo}, {hi}, {w}, {h});"
              f"console.log(JSON.stringify({{eye: c.eye, forward: c.forward, up: c.up, "
              f"rays: {pix}.map(([x, y]) => C.rayDir(c, x, y, {w}, {h})), lights: C.defaultLights(c)}}));")
    r = subprocess.run([NODE, "-e", script], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    js = json.loads(r.stdout)
    cam = frame_bbox(lo, hi, size=size)
    np.testing.assert_allclose(js["eye"], cam.eye, atol=1e-12)
    np.testing.assert_allclose(js["forward"], cam.forward, atol=1e-12)
    np.testing.assert_allclose(js["up"], cam.up, atol=1e-12)
    _, dirs = cam.rays(size)
    for (x, y), d in zip(pix, js["rays"]):
        np.testing.assert_allclose(d, dirs[y * w + x], atol=1e-12)
    for light, ref in zip(js["lights"], default_lights(cam)):
        np.testing.assert_allclose(light["direction"], ref.direction, atol=1e-12)
        np.testing.assert_allclose(light["color"], ref.color, atol=0)


# -- packing ------------------------------------------------------------------------------
def test_packed_atlas_holds_the_grid_values_and_flags_empty_cells():
    grid, _ = make_phantom("sphere", radius_voxels=24, seed=3)
    p = pack_field(grid)
    assert p.bricks == len({tuple(o) for o in (grid.leaf_origins // 8).tolist()})
    # Every brick's texels are the grid's values at the leaf's voxels and the first voxel
    # of the next leaves, to half-float precision (x fastest in the atlas, as WebGL has it).
    cells = np.argwhere(p.index[..., 3] == 0)  # (z, y, x) of the cells
    for z, y, x in cells[:: max(1, len(cells) // 40)]:
        bx, by, bz = p.index[z, y, x, :3].astype(int)
        brick = p.atlas[bz * 9:bz * 9 + 9, by * 9:by * 9 + 9, bx * 9:bx * 9 + 9].astype(np.float64)
        o = (np.array([x, y, z]) + p.cell_lo) * 8
        r = np.arange(9)
        kk, jj, ii = np.meshgrid(r, r, r, indexing="ij")
        ijk = np.stack([ii, jj, kk], -1).reshape(-1, 3) + o
        np.testing.assert_allclose(brick.reshape(-1), grid.values_at_ijk(ijk) / p.scale, atol=1e-3)
    # Index: brick cells have flag 0; empty cells a proximity >= 1 and their side of the
    # surface; the cells at the centre of the sphere (no leaves there) are inside.
    flags = p.index[..., 3]
    assert (flags == 0).sum() == p.bricks
    empty = np.argwhere(flags != 0)
    assert np.all((flags[flags != 0] & 127) >= 1)
    first = (empty[:, ::-1] + p.cell_lo) * 8
    inside = flags[flags != 0] >= 128
    np.testing.assert_array_equal(inside, grid.values_at_ijk(first) < 0)
    assert inside.sum() >= 1 and (~inside).sum() >= 1


def test_large_grid_is_downsampled_to_stay_under_the_limit():
    grid, _ = make_phantom("sphere", radius_voxels=40, seed=1)
    full = len(view_html(grid).encode())
    limit = 2**20
    assert full > limit  # the test needs a grid that does not fit
    text = view_html(grid, size_limit_bytes=limit)
    assert len(text.encode()) <= limit
    scene = json.loads(re.search(r'id="distmap-scene">(.*?)</script>', text).group(1))
    f = scene["panes"][0]["field"]
    assert f["stride"] >= 2 and f["voxel_size"] == pytest.approx(grid.voxel_size * f["stride"])
    assert "Downsampled" in " ".join(scene["notes"])


def test_view_refuses_bad_input(tmp_path):
    grid, _ = make_phantom("sphere", radius_voxels=4)
    with pytest.raises(InvalidInputError, match="mode must be one of surface, volume"):
        write_view_html(grid, tmp_path / "v.html", mode="xray")
    with pytest.raises(InvalidInputError, match="size_limit_bytes must be at least 1 MiB"):
        write_view_html(grid, tmp_path / "v.html", size_limit_bytes=1000)
    assert not (tmp_path / "v.html").exists()


def test_page_is_self_contained():
    grid, _ = make_phantom("sphere", radius_voxels=6)
    text = view_html(grid)
    # No address to fetch: no URL scheme, no src or href attribute, a policy that forbids
    # every fetch, the viewer's sources inlined.
    assert not re.search(r"https?:|//[a-z]", text.split('id="distmap-blob-')[0])
    assert not re.search(r"\s(src|href)=", text)
    assert "default-src 'none'" in text
    assert "DistmapCamera" in text and "sphere tracing" in text.lower()


# -- in the browser ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def torus(tmp_path_factory):
    """A torus level set written by ``distmap convert``, its viewer by ``distmap view`` and
    its image by ``distmap render --size 512``."""
    from distmap.cli import main

    d = tmp_path_factory.mktemp("view")
    (d / "torus.toml").write_text(TORUS_SCENE, encoding="utf-8")
    assert main(["convert", str(d / "torus.toml"), "-o", str(d / "torus.vdb"), "--voxel-size", "0.05"]) == 0
    assert main(["view", str(d / "torus.vdb"), "-o", str(d / "view.html")]) == 0
    assert main(["render", str(d / "torus.vdb"), "-o", str(d / "ref.png"), "--size", "512"]) == 0
    return d


@needs_chromium
def test_view_matches_the_reference_render(torus, tmp_path):
    view = _screenshot(torus / "view.html", tmp_path)
    ref = np.asarray(Image.open(torus / "ref.png").convert("RGB"), dtype=float)
    assert view.shape == ref.shape == (512, 512, 3)
    iou, r, mad = _compare(view, ref)
    assert 0.05 < _object(ref).mean() < 0.6
    assert iou >= 0.98, iou
    assert r >= 0.95, r
    # Tighter than the issue asks: a 5% wider field of view still gives IoU 0.99 and r
    # 0.9996, but 0.73 levels apart (measured: IoU 1.0, r 0.99999, 0.004 levels).
    assert mad < 0.25, mad
    assert (torus / "view.html").stat().st_size < SIZE_LIMIT_BYTES


@needs_chromium
def test_view_canvas_fills_a_wide_window(torus, tmp_path):
    """In an 800 x 450 window the object is framed as ``frame_bbox`` frames it for that
    size: centred, and the canvas covers the whole window."""
    view = _screenshot(torus / "view.html", tmp_path, size=(800, 450))
    assert view.shape == (450, 800, 3)
    obj = _object(view)
    rows, cols = np.nonzero(obj)
    from distmap.converters.dispatch import read_path

    g = read_path(torus / "torus.vdb").surface
    lo, hi = g.bbox_world
    cam = frame_bbox(lo, hi, size=(800, 450))
    centre, _ = cam.project(0.5 * (lo + hi), (800, 450))
    assert abs(0.5 * (cols.min() + cols.max()) - centre[0, 0]) < 40
    assert abs(0.5 * (rows.min() + rows.max()) - centre[0, 1]) < 40


@pytest.fixture(scope="module")
def box_viewer(tmp_path_factory):
    grid, truth = make_phantom("box", radius_voxels=10, seed=5)
    res = evaluate(grid, truth, samples=4000)
    d = tmp_path_factory.mktemp("errview")
    (d / "errors.html").write_text(error_viewer_html(grid, truth, res), encoding="utf-8")
    return d / "errors.html", res, grid


@needs_chromium
def test_error_viewer_shows_the_layers_and_switching_changes_the_colouring(box_viewer, tmp_path):
    page, res, _ = box_viewer
    dom = _dump_dom(page, tmp_path, fragment="layer=cd4")
    assert 'data-ready="1"' in dom and 'data-layer="cd4"' in dom, dom[-2000:]
    for est in ("cd2", "cd4", "bspline"):
        assert f">{est} error</option>" in dom
    # The colour bar states its range: 0 to the 99th percentile of all estimators' errors.
    allv = np.concatenate([v[np.isfinite(v)] for v in res.normal_errors.values()])
    m = re.search(r'class="colorbar-range" data-lo="([^"]+)" data-hi="([^"]+)"', dom)
    assert m and float(m.group(1)) == 0.0 and float(m.group(2)) == pytest.approx(np.percentile(allv, 99))
    assert "clipped to the top colour" in dom
    shots = {est: _screenshot(page, tmp_path, fragment=f"clean=1&layer={est}", name=f"{est}.png")
             for est in ("cd2", "bspline", "shaded")}
    obj = _object(shots["cd2"]) & _object(shots["bspline"])
    assert obj.mean() > 0.05
    # The box's faces are flat, where every estimator is exact (black); near the edges
    # cd2 and the B-spline differ, and so do the two layers' colours.
    diff = np.abs(shots["cd2"] - shots["bspline"]).sum(-1)[obj]
    assert (diff > 30).mean() > 0.02, (diff > 30).mean()
    # The error layer is not the grey shaded surface (light faces; the error map is dark
    # where the error is near zero).
    assert np.abs(shots["cd2"] - shots["shaded"]).sum(-1)[obj].mean() > 100


@needs_chromium
def test_picking_the_worst_sample_shows_the_json_report_error(box_viewer, tmp_path):
    page, res, _ = box_viewer
    d = res.to_dict()
    worst = res.worst("cd2", 1)[0]
    assert worst["error_deg"] == pytest.approx(d["normal_error_deg"]["cd2"]["max"])
    # A click on the sample's pixel, as the viewer's own camera projects it.
    probe = page.with_name("probe.html")
    probe.write_text(page.read_text(encoding="utf-8").replace("</body>", (
        "<script>addEventListener('load', () => { const v = globalThis.distmapViewer;"
        " v.setLayer('cd2'); const c = document.getElementById('view');"
        f" const q = DistmapCamera.project(v.camera, {json.dumps(worst['point'])}, c.width, c.height);"
        " const dpr = devicePixelRatio || 1; const o = {clientX: q.col / dpr, clientY: q.row / dpr, bubbles: true};"
        " c.dispatchEvent(new MouseEvent('mousedown', o)); window.dispatchEvent(new MouseEvent('mouseup', o));"
        " });</script></body>")), encoding="utf-8")
    dom = _dump_dom(probe, tmp_path)
    m = re.search(r'id="pick"[^>]*data-error-deg="([^"]+)"[^>]*data-edge-voxels="([^"]+)"', dom)
    assert m, dom[-3000:]
    assert float(m.group(1)) == pytest.approx(d["normal_error_deg"]["cd2"]["max"], rel=1e-9)
    assert float(m.group(2)) == pytest.approx(worst["edge_distance_voxels"], rel=1e-9)
    text = re.search(r'id="pick"[^>]*>([^<]*)<', dom).group(1)
    shown = re.search(r"cd2 error ([-+.0-9e]+)", html.unescape(text))
    assert shown and float(shown.group(1)) == pytest.approx(d["normal_error_deg"]["cd2"]["max"], rel=1e-5)
    assert "distance to nearest sharp edge" in text and "position" in text


def test_error_viewer_marks_the_worst_percent(box_viewer):
    page, res, _ = box_viewer
    text = page.read_text(encoding="utf-8")
    scene = json.loads(re.search(r'id="distmap-scene">(.*?)</script>', text).group(1))
    pts = scene["panes"][0]["points"]
    for est, idx in pts["worst"].items():
        assert len(idx) == int(np.ceil(0.01 * res.samples))
        marked = sorted(pts["errors"][est][i] for i in idx)
        e = np.sort(res.normal_errors[est][np.isfinite(res.normal_errors[est])])[::-1][:len(idx)]
        np.testing.assert_allclose(sorted(e), marked, rtol=1e-12)


@needs_chromium
def test_cli_evaluate_html_embeds_the_viewer_and_compares_two_grids(tmp_path):
    from distmap.cli import main

    (tmp_path / "torus.toml").write_text(TORUS_SCENE, encoding="utf-8")
    for name, vs in (("fine", "0.06"), ("coarse", "0.09")):
        assert main(["convert", str(tmp_path / "torus.toml"), "-o", str(tmp_path / f"{name}.vdb"),
                     "--voxel-size", vs]) == 0
    report = tmp_path / "report.html"
    assert main(["evaluate", str(tmp_path / "fine.vdb"), "--truth", str(tmp_path / "torus.toml"), "--samples", "2000",
                 "--compare", str(tmp_path / "coarse.vdb"), "--html", str(report)]) == 0
    text = report.read_text(encoding="utf-8")
    # The static images stay; the viewer is a frame of its own.
    assert 'alt="error view render"' in text and "<script" not in text
    m = re.search(r'<iframe title="interactive normal-error view"[^>]* srcdoc="([^"]*)"', text)
    assert m
    viewer = tmp_path / "viewer.html"
    viewer.write_text(html.unescape(m.group(1)), encoding="utf-8")
    shot = _screenshot(viewer, tmp_path, size=(900, 300), fragment="clean=1&layer=cd2")
    # Three panes (first grid, second grid, difference), each with the torus in it.
    thirds = [_object(shot[:, i * 300:(i + 1) * 300]).mean() for i in range(3)]
    assert all(t > 0.05 for t in thirds), thirds
    # Side by side with one camera: the two grids of one torus have the same silhouette.
    a, b = _object(shot[:, :300]), _object(shot[:, 300:600])
    assert (a & b).sum() / (a | b).sum() > 0.95
    # The difference pane is coloured by the diverging map, not the error map.
    scene = json.loads(re.search(r'id="distmap-scene">(.*?)</script>', viewer.read_text(encoding="utf-8")).group(1))
    assert [p["palette"] for p in scene["panes"]] == ["error", "error", "difference"]
    assert scene["colorbar"]["difference"]["lo"] == -scene["colorbar"]["difference"]["hi"]


def test_batch_summary_links_each_assets_viewer(tmp_path):
    from distmap.batch import collect_assets, run_batch

    src = tmp_path / "src"
    src.mkdir()
    (src / "torus.toml").write_text(TORUS_SCENE, encoding="utf-8")
    specs = collect_assets([src], overrides={"resolution": 32})
    r = run_batch(specs, tmp_path / "out", jobs=0, evaluate=True, thumbnails=False)
    rec = r.records[0]
    assert rec["status"] == "converted", rec.get("error")
    assert rec["viewer"] == "torus.view.html"
    page = (tmp_path / "out" / "summary.html").read_text(encoding="utf-8")
    assert '<a href="torus.view.html">torus</a>' in page
    viewer = (tmp_path / "out" / "torus.view.html").read_text(encoding="utf-8")
    scene = json.loads(re.search(r'id="distmap-scene">(.*?)</script>', viewer).group(1))
    assert [layer["name"] for layer in scene["layers"]] == ["cd2", "cd4", "bspline", "shaded"]


@needs_chromium
def test_density_grid_is_composited_like_the_reference_volume_render(data_dir, tmp_path):
    """A fog volume goes through the patent's colour and opacity tables, as
    ``render_grid(mode="volume")`` does."""
    from distmap.converters.dispatch import read_path
    from distmap.render.raycast import render_grid

    gs = read_path(data_dir / "vdb" / "arnoldusd_torus01_fog.vdb")
    page = write_view_html(gs, tmp_path / "fog.html")
    scene = json.loads(re.search(r'id="distmap-scene">(.*?)</script>', page.read_text(encoding="utf-8")).group(1))
    assert scene["panes"][0]["field"]["mode"] == "volume"
    view = _screenshot(page, tmp_path)
    ref = np.clip(render_grid(gs, size=512, mode="volume"), 0, 1) * 255.0
    iou, r, _ = _compare(view, np.rint(ref))
    assert _object(ref).mean() > 0.05
    assert iou >= 0.98, iou
    assert r >= 0.95, r


@needs_chromium
@pytest.mark.slow
def test_acceptance_a_mesh_grid_of_650k_voxels_matches_the_reference(data_dir, tmp_path):
    """The issue's acceptance: ``distmap view`` of a mesh grid of about 650k active voxels
    renders like ``distmap render`` from the same camera, and the file stays under 50 MiB."""
    from distmap.cli import main
    from distmap.converters.dispatch import read_path

    vdb = tmp_path / "bunny.vdb"
    assert main(["convert", str(data_dir / "meshes" / "classic" / "bunny_libigl.off"), "-o", str(vdb),
                 "--resolution", "213"]) == 0
    assert 600_000 < read_path(vdb).surface.active_voxels < 700_000
    assert main(["view", str(vdb), "-o", str(tmp_path / "view.html")]) == 0
    assert main(["render", str(vdb), "-o", str(tmp_path / "ref.png"), "--size", "512"]) == 0
    assert (tmp_path / "view.html").stat().st_size < SIZE_LIMIT_BYTES
    view = _screenshot(tmp_path / "view.html", tmp_path)
    ref = np.asarray(Image.open(tmp_path / "ref.png").convert("RGB"), dtype=float)
    iou, r, mad = _compare(view, ref)
    assert iou >= 0.98, iou
    assert r >= 0.95, r
    assert mad < 0.25, mad


@pytest.mark.parametrize(("extra", "match"), [
    (["--max-mb", "0.5"], "size_limit_bytes must be at least 1 MiB"),
    (["--mode", "xray"], None),
], ids=["tiny-limit", "bad-mode"])
def test_cli_view_refuses_bad_input_with_exit_2_and_no_output(extra, match, tmp_path, capsys):
    from distmap.cli import main
    from distmap.formats import npz

    grid, _ = make_phantom("sphere", radius_voxels=5)
    src = tmp_path / "s.npz"
    npz.write(src, grid)
    out = tmp_path / "v.html"
    if match is None:  # argparse refuses the choice
        with pytest.raises(SystemExit) as e:
            main(["view", str(src), "-o", str(out), *extra])
        assert e.value.code == 2
    else:
        assert main(["view", str(src), "-o", str(out), *extra]) == 2
        assert match in capsys.readouterr().err
    assert not out.exists()


def test_cli_compare_needs_html(tmp_path, capsys):
    from distmap.cli import main

    assert main(["evaluate", str(tmp_path / "a.vdb"), "--truth", str(tmp_path / "s.toml"),
                 "--compare", str(tmp_path / "b.vdb")]) == 2
    assert "--compare needs GRID, --truth and --html" in capsys.readouterr().err
