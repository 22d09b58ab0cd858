"""The CLI as a user runs it: exit codes, messages, outputs, nothing half-written."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import dense_sphere_grid

from distmap.cli import main
from distmap.formats import npz


@pytest.fixture()
def sphere_npz(tmp_path):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    path = tmp_path / "sphere.npz"
    npz.write(path, g)
    return path, g


def test_info_json_contract(sphere_npz, capsys):
    path, g = sphere_npz
    assert main(["info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (s,) = out["grids"]
    assert s["name"] == "surface" and s["class"] == "level_set"
    assert s["voxel_size"] == pytest.approx(0.1)
    assert s["background"] == pytest.approx(0.3, rel=1e-6)
    assert s["active_voxels"] == g.active_voxels
    lo, hi = s["bbox_world"]
    assert np.allclose(lo, -1.2, atol=0.11) and np.allclose(hi, 1.2, atol=0.11)


def test_info_text(sphere_npz, capsys):
    path, g = sphere_npz
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "level_set" in text and f"{g.active_voxels:,}" in text


def test_convert_copies_grids_between_formats(sphere_npz, tmp_path, capsys):
    path, g = sphere_npz
    out = tmp_path / "copy.npz"
    assert main(["convert", str(path), "-o", str(out)]) == 0
    assert npz.read(out)["surface"].equals(g)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["convert", "{tmp}/missing.toml", "-o", "{tmp}/o.vdb"], "no such file"),
        (["convert", "{src}", "-o", "{tmp}/o.xyz"], "unknown output suffix"),
        (["convert", "{tmp}/in.abc", "-o", "{tmp}/o.vdb"], "unknown input suffix"),
        (["convert", "{src}", "-o", "{tmp}/o.npz", "--sign", "winding"], "do not apply to a grid file"),
        (["convert", "{src}", "-o", "{tmp}/o.npz", "--compression", "zip"], "do not apply to .npz output"),
        (["info", "{tmp}/bad.npz"], "bad.npz: corrupt or truncated"),
        (["evaluate", "--phantom", "sphere", "--truth", "{src}"], "--phantom takes no GRID"),
    ],
    ids=["missing", "out-suffix", "in-suffix", "option-grid", "option-npz", "corrupt", "evaluate-usage"],
)
def test_bad_input_exit_2_and_no_output(argv, match, sphere_npz, tmp_path, capsys):
    src, _ = sphere_npz
    (tmp_path / "in.abc").write_text("x")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04garbage")
    before = set(tmp_path.iterdir())
    argv = [a.format(tmp=tmp_path, src=src) for a in argv]
    assert main(argv) == 2
    assert match in capsys.readouterr().err
    assert set(tmp_path.iterdir()) == before


@pytest.mark.parametrize("value", ["-0.1", "0", "nan", "abc", "1furlong"], ids=["neg", "zero", "nan", "word", "unit"])
def test_bad_voxel_size_is_refused_by_the_parser(value, sphere_npz, tmp_path, capsys):
    src, _ = sphere_npz
    with pytest.raises(SystemExit) as exc:
        main(["convert", str(src), "-o", str(tmp_path / "o.vdb"), f"--voxel-size={value}"])
    assert exc.value.code == 2
    assert "--voxel-size" in capsys.readouterr().err
    assert not (tmp_path / "o.vdb").exists()


def test_module_entry_point_help():
    r = subprocess.run([sys.executable, "-m", "distmap", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "distmap convert" in r.stdout


def test_module_entry_point_ends_with_every_output_complete(sphere_npz, tmp_path, capsys):
    """``python -m distmap`` skips the interpreter's teardown (``cli.run``): what the command
    printed to a pipe, the files it wrote and its exit code are all there, as from ``main``."""
    import os

    path, g = sphere_npz
    assert main(["info", str(path), "--json"]) == 0
    expect = json.loads(capsys.readouterr().out)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout buffered, as in a pipe
    r = subprocess.run([sys.executable, "-m", "distmap", "info", str(path), "--json"], capture_output=True, text=True,
                       env=env)
    assert r.returncode == 0 and json.loads(r.stdout) == expect
    out = tmp_path / "copy.vdb"
    r = subprocess.run([sys.executable, "-m", "distmap", "convert", str(path), "-o", str(out)], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0 and f"wrote {out}" in r.stdout + r.stderr
    from distmap.formats import vdb

    back = vdb.read(out)["surface"]
    assert back.active_voxels == g.active_voxels
    before = set(tmp_path.iterdir())
    r = subprocess.run([sys.executable, "-m", "distmap", "convert", str(tmp_path / "missing.toml"), "-o",
                        str(tmp_path / "o.vdb")], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "no such file" in r.stderr
    assert set(tmp_path.iterdir()) == before
