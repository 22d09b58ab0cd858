"""The HTML report: self-contained, every image a valid PNG, and it renders in Chromium."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from distmap.errors import InvalidInputError
from distmap.render.evaluate import evaluate, make_phantom
from distmap.render.raycast import render_grid
from distmap.render.report import write_report_html
from conftest import TORUS_SCENE

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    grid, truth = make_phantom("box", radius_voxels=6, seed=5)
    res = evaluate(grid, truth, estimators=("cd2", "bspline"), samples=3000)
    path = tmp_path_factory.mktemp("report") / "report.html"
    write_report_html(res, path, grid=grid, truth=truth, view_size=96, render=render_grid(grid, size=96))
    return path, res


@pytest.fixture(scope="module")
def cli_report(tmp_path_factory):
    """The report that ``distmap evaluate GRID --truth SOURCE --html`` writes."""
    from distmap.cli import main

    d = tmp_path_factory.mktemp("cli_report")
    (d / "torus.toml").write_text(TORUS_SCENE, encoding="utf-8")
    assert main(["convert", str(d / "torus.toml"), "-o", str(d / "torus.vdb"), "--voxel-size", "0.06"]) == 0
    path = d / "report.html"
    assert main(["evaluate", str(d / "torus.vdb"), "--truth", str(d / "torus.toml"), "--samples", "3000",
                 "--html", str(path)]) == 0
    return path, None


def _images(text):
    return re.findall(r'<img alt="([^"]*)" src="data:image/png;base64,([^"]+)"', text)


def _error_view(text) -> np.ndarray:
    """The decoded error-view image of a report (RGB float in [0, 255])."""
    views = [b64 for alt, b64 in _images(text) if alt == "error view render"]
    assert len(views) == 1, "the report has no error view"
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(views[0]))).convert("RGB"), dtype=float)


def _assert_not_blank(img: np.ndarray) -> None:
    # The view is a picture of the object in colour-mapped errors on a flat background
    # (plus a colour bar): many distinct colours, and a good part of it away from the
    # background colour of its corner.
    flat = img.reshape(-1, 3)
    assert len(np.unique(flat.round(), axis=0)) > 30
    away = np.abs(flat - img[2, 2]).sum(1) > 30
    assert 0.05 < away.mean() < 0.95


def test_cli_report_includes_the_error_view(cli_report):
    path, _ = cli_report
    text = path.read_text(encoding="utf-8")
    alts = {a for a, _ in _images(text)}
    assert {"error view render", "render", "histogram of normal errors"} <= alts
    _assert_not_blank(_error_view(text))


def test_report_is_self_contained_with_valid_images(report):
    path, res = report
    text = path.read_text(encoding="utf-8")
    assert "<script" not in text and "http://" not in text and "https://" not in text
    imgs = _images(text)
    alts = [a for a, _ in imgs]
    assert {"histogram of normal errors", "normal error against distance to sharp edges", "error view render",
            "render"} <= set(alts)
    for _, b64 in imgs:
        im = Image.open(io.BytesIO(base64.b64decode(b64)))
        im.load()
        assert im.size[0] > 50 and im.size[1] > 50
    # The summary table carries the numbers of the result.
    mean = res.to_dict()["normal_error_deg"]["cd2"]["mean"]
    assert f"{mean:.4f}" in text


def test_report_refuses_other_results(tmp_path):
    with pytest.raises(InvalidInputError, match="result must be an EvaluationResult"):
        write_report_html({"normal_error_deg": {}}, tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()


def _chromium(args, tmp_path, timeout=120):
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}"]
    return subprocess.run([CHROMIUM, *flags, *args], capture_output=True, timeout=timeout, text=True)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")
@pytest.mark.parametrize("which", ["library", "cli"], ids=["library", "cli"])
def test_report_renders_in_headless_chromium_with_its_images(which, request, tmp_path):
    path, _ = request.getfixturevalue({"library": "report", "cli": "cli_report"}[which])
    text = path.read_text(encoding="utf-8")
    n_img = len(_images(text))
    # The error view is there and shows something.
    _assert_not_blank(_error_view(text))
    # A copy with a probe that records how many images decoded, and the decoded size of
    # the error view, read back from the DOM.
    probe = tmp_path / "probe.html"
    probe.write_text(text.replace(
        "</body>",
        "<script>window.addEventListener('load', () => { const ok = [...document.images].filter("
        "i => i.complete && i.naturalWidth > 0).length; document.body.setAttribute('data-loaded', "
        "ok + '/' + document.images.length); const ev = [...document.images].find("
        "i => i.alt === 'error view render'); document.body.setAttribute('data-error-view', "
        "ev ? ev.naturalWidth + 'x' + ev.naturalHeight : 'none'); });</script></body>"), encoding="utf-8")
    r = _chromium(["--virtual-time-budget=10000", "--dump-dom", probe.as_uri()], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'data-loaded="(\d+)/(\d+)"', r.stdout)
    assert m, r.stdout[:500]
    assert int(m.group(1)) == int(m.group(2)) == n_img
    ev = re.search(r'data-error-view="(\d+)x(\d+)"', r.stdout)
    assert ev and int(ev.group(1)) > 50 and int(ev.group(2)) > 50, r.stdout[:500]
    # And a screenshot of the report itself is not blank.
    shot = tmp_path / "shot.png"
    r = _chromium([f"--screenshot={shot}", "--window-size=1100,1600", path.as_uri()], tmp_path)
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    px = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert px.std() > 20 and (px < 128).mean() > 0.005
