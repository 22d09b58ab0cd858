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

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    grid, truth = make_phantom("box", radius_voxels=6, seed=5)
    res = evaluate(grid, truth, estimators=("cd2", "bspline"), samples=3000)
    path = tmp_path_factory.mktemp("report") / "report.html"
    write_report_html(res, path, grid=grid, truth=truth, view_size=96, render=render_grid(grid, size=96))
    return path, res


def _images(text):
    return re.findall(r'<img alt="([^"]*)" src="data:image/png;base64,([^"]+)"', text)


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
def test_report_renders_in_headless_chromium_with_its_images(report, tmp_path):
    path, _ = report
    n_img = len(_images(path.read_text(encoding="utf-8")))
    # A copy with a probe that records how many images decoded, read back from the DOM.
    probe = tmp_path / "probe.html"
    probe.write_text(path.read_text(encoding="utf-8").replace(
        "</body>",
        "<script>window.addEventListener('load', () => { const ok = [...document.images].filter("
        "i => i.complete && i.naturalWidth > 0).length; document.body.setAttribute('data-loaded', "
        "ok + '/' + document.images.length); });</script></body>"), encoding="utf-8")
    r = _chromium(["--virtual-time-budget=10000", "--dump-dom", probe.as_uri()], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'data-loaded="(\d+)/(\d+)"', r.stdout)
    assert m, r.stdout[:500]
    assert int(m.group(1)) == int(m.group(2)) == n_img
    # And a screenshot of the report itself is not blank.
    shot = tmp_path / "shot.png"
    r = _chromium([f"--screenshot={shot}", "--window-size=1100,1600", path.as_uri()], tmp_path)
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    px = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert px.std() > 20 and (px < 128).mean() > 0.005
