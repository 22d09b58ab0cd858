"""The samples job (``distmap samples``): the batch engine on a samples manifest."""

from __future__ import annotations

import json

import pytest

from distmap import batch
from distmap.cli import main
from distmap.samples_job import headline, run_samples

_SCENE = """
voxel_size = 0.05
[[shape]]
type = "sphere"
radius = 0.5
"""


@pytest.fixture(autouse=True)
def _quick_render(monkeypatch):
    """The renderer has its own tests; here only the job's wiring (a render per asset)."""
    def fake(grids, out, size):
        out.write_bytes(b"\x89PNG fake " + str(size).encode())
        return out.name

    monkeypatch.setattr(batch.asset, "_thumbnail", fake)


def _folder(tmp_path):
    src = tmp_path / "samples"
    src.mkdir()
    (src / "ball.toml").write_text(_SCENE)
    (src / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    (src / "samples.toml").write_text(
        '[[asset]]\npath = "ball.toml"\ntruth = "ball.toml"\n\n[[asset]]\npath = "broken.obj"\nvoxel_size = 0.1\n')
    return src


def test_samples_convert_render_evaluate_and_record_failures(tmp_path):
    out = tmp_path / "out"
    summary = run_samples(_folder(tmp_path), out, render_size=48)
    ball, broken = summary["assets"]
    assert ball["status"] == "converted" and broken["status"] == "failed"
    assert ball["voxel_size"] == 0.05  # the scene's own voxel size, not 256 voxels across
    assert ball["voxel_size_from"] == "the converter's default"
    assert {"ball.vdb", "ball.png", "ball.distmap.json", "summary.json", "summary.md"} <= {
        p.name for p in out.iterdir()}
    assert (out / "ball.png").read_bytes().endswith(b" 48")
    h = headline(ball)
    assert 0 <= h["normal_error_deg_mean"] < 2.0 and 0 <= h["position_error_voxels_mean"] < 0.05
    assert headline(broken) == {"normal_error_deg_mean": None, "position_error_voxels_mean": None}
    md = (out / "summary.md").read_text()
    assert "| ball.toml | yes |" in md and "![](ball.png)" in md and "| broken.obj | **failed**:" in md
    assert json.loads((out / "ball.distmap.json").read_text())["evaluation"] is not None


def test_samples_cli_exit_code_and_lines(tmp_path, capsys):
    assert main(["samples", str(_folder(tmp_path)), "-o", str(tmp_path / "out")]) == 1
    text = capsys.readouterr().out
    assert "ball.toml: ok " in text and "broken.obj: FAILED:" in text
    assert main(["samples", str(tmp_path / "nowhere"), "-o", str(tmp_path / "o2")]) == 2
    assert "no samples manifest" in capsys.readouterr().err
