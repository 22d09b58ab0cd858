"""What a user meets first: progress on long steps, -q and -v, --json, warnings before
surprises, units, and the help and errors of each command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import REPO, dense_sphere_grid

from distmap.cli import main
from distmap.formats import npz, vdb

CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
CUBE_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [3, 0, 4], [3, 4, 7]])


def _obj(path, v, f):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(v, float).tolist()]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in f]
    path.write_text("\n".join(lines) + "\n")
    return path


def _timed_run(argv, cwd=REPO):
    """Run ``distmap ARGV`` with stderr to a pipe; (seconds to each stderr line, total seconds, rc, stdout)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "distmap", *argv], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "COLUMNS": "200"})
    lines = []

    def read():
        for line in proc.stderr:
            lines.append((time.perf_counter() - t0, line.rstrip("\n")))

    reader = threading.Thread(target=read)
    reader.start()
    out = proc.stdout.read()
    rc = proc.wait()
    reader.join()
    return lines, time.perf_counter() - t0, rc, out


@pytest.fixture(scope="module")
def sphere_vdb(tmp_path_factory):
    path = tmp_path_factory.mktemp("grid") / "sphere.vdb"
    vdb.write(path, dense_sphere_grid(radius=1.0, voxel_size=0.05))
    return path


# -- progress on every long step ----------------------------------------------------------
def test_mesh_conversion_to_a_pipe_reports_early_and_says_what_completed(tmp_path):
    out = tmp_path / "bob.vdb"
    lines, total, rc, stdout = _timed_run(["convert", "samples/bob_small.ply", "-o", str(out),
                                           "--voxel-size", "0.002"])
    assert rc == 0, lines
    assert total > 2.0  # a conversion long enough to need progress
    first = lines[0][0]
    assert first < 0.25 * total, (first, total, lines)
    text = "\n".join(t for _, t in lines)
    # Plain timestamped lines (no terminal): what started and what completed, in ms.
    assert lines[0][1][:2].isdigit() and lines[0][1][2] == ":"
    assert "mesh: signed distances completed in" in text and " ms" in text
    assert "wrote" in stdout


def test_render_and_evaluate_report_early(sphere_vdb, tmp_path):
    for argv in (["render", str(sphere_vdb), "-o", str(tmp_path / "s.png"), "--size", "800"],
                 ["evaluate", "--phantom", "sphere", "--radius-voxels", "24"]):
        lines, total, rc, _ = _timed_run(argv)
        assert rc == 0, lines
        assert lines and lines[0][0] < 0.25 * total, (argv[0], lines, total)
        text = "\n".join(t for _, t in lines)
        assert ("render: surface, 800x800 pixels completed in" in text if argv[0] == "render"
                else "evaluate: normal and position error completed in" in text)


def test_quiet_silences_and_verbose_adds_step_timings(tmp_path, capsys):
    src = _obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    out = tmp_path / "cube.vdb"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.1", "-q"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.1"]) == 0
    normal = capsys.readouterr().err
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.1", "-v"]) == 0
    verbose = capsys.readouterr().err
    # -v: each step of the mesh conversion with its time; not without it.
    assert "  band completed in" in verbose and "  signs completed in" in verbose
    assert "band completed in" not in normal and "convert " in normal
    for argv in (["info", str(out), "-q"], ["render", str(out), "-o", str(tmp_path / "c.png"), "-q"]):
        assert main(argv) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "wrote" not in cap.out


def test_every_command_takes_quiet_and_verbose():
    from distmap.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, command in sub.choices.items():
        options = {o for a in command._actions for o in a.option_strings}
        assert {"-q", "--quiet", "-v", "--verbose"} <= options, name


def test_convert_json_says_what_was_written(tmp_path, capsys):
    src = _obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    out = tmp_path / "cube.npz"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.1", "--json", "-q"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["output"] == str(out) and d["bytes"] == out.stat().st_size
    (g,) = d["grids"]
    assert g["name"] == "surface" and g["active_voxels"] == npz.read(out).surface.active_voxels
    assert set(d["timings"]) == {"convert_s", "write_s", "total_s"} and d["timings"]["total_s"] > 0
    assert d["warnings"] == []


def test_samples_job_reports_each_asset_as_it_starts_and_ends(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    _obj(folder / "cube.obj", CUBE_V, CUBE_F)
    (folder / "scene.toml").write_text('voxel_size = 0.1\n[[shape]]\ntype = "sphere"\nradius = 0.5\n')
    (folder / "samples.toml").write_text('[[asset]]\npath = "cube.obj"\nvoxel_size = 0.1\n'
                                         '[[asset]]\npath = "scene.toml"\n')
    lines, _, rc, _ = _timed_run(["samples", str(folder), "-o", str(tmp_path / "out")])
    assert rc == 0, lines
    text = [t.split(" ", 1)[1].strip() for _, t in lines]
    order = [t for t in text if t.startswith("[")]
    assert order[0] == "[1/2] cube.obj ..." and order[1].startswith("[1/2] cube.obj completed in")
    assert order[2] == "[2/2] scene.toml ..." and order[3].startswith("[2/2] scene.toml completed in")


# -- warnings before surprises --------------------------------------------------------------
def test_uncertain_sign_share_is_warned_about(tmp_path, capsys):
    holed = _obj(tmp_path / "holed.obj", CUBE_V, CUBE_F[2:])  # the bottom face removed
    out = tmp_path / "holed.vdb"
    # -q: warnings are still said.
    assert main(["convert", str(holed), "-o", str(out), "--voxel-size", "0.05", "--sign", "winding", "-q"]) == 0
    err = capsys.readouterr().err
    g = vdb.read(out).surface
    share = g.metadata["sign_uncertain_voxels"] / g.active_voxels
    assert share > 0.01
    assert f"{100 * share:.1f}% of the band voxels" in err and "--repair" in err and "--confidence-mask" in err
    # A clean cube: no warning.
    src = _obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    assert main(["convert", str(src), "-o", str(tmp_path / "cube.vdb"), "--voxel-size", "0.05"]) == 0
    assert "uncertain sign" not in capsys.readouterr().err


def test_voxel_size_with_resolution_is_refused(tmp_path, capsys):
    src = _obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    with pytest.raises(SystemExit) as exc:
        main(["convert", str(src), "-o", str(tmp_path / "o.vdb"), "--voxel-size", "0.1", "--resolution", "64"])
    assert exc.value.code == 2
    assert "--resolution: not allowed with argument --voxel-size" in capsys.readouterr().err
    assert not (tmp_path / "o.vdb").exists()


def test_render_writes_a_real_jpeg_or_refuses_the_suffix(sphere_vdb, tmp_path, capsys):
    from PIL import Image

    jpg = tmp_path / "s.jpg"
    assert main(["render", str(sphere_vdb), "-o", str(jpg), "--size", "64"]) == 0
    assert jpg.read_bytes()[:3] == b"\xff\xd8\xff"  # the JPEG SOI marker, not PNG's signature
    with Image.open(jpg) as im:
        assert im.format == "JPEG" and im.size == (64, 64)
        # The sphere in the middle, the background at the corner.
        assert max(im.getpixel((32, 32))) > 60 and max(im.getpixel((0, 0))) < 45
    capsys.readouterr()
    gif = tmp_path / "s.gif"
    assert main(["render", str(sphere_vdb), "-o", str(gif)]) == 2
    assert "cannot write images of suffix '.gif'" in capsys.readouterr().err and not gif.exists()
    assert main(["render", str(sphere_vdb), "-o", str(jpg), "--bits", "16"]) == 2
    assert "JPEG holds 8 bits" in capsys.readouterr().err


BOX_SCENE = """\
voxel_size = 0.05
[[shape]]
type = "box"
size = [1.0, 0.6, 0.8]
[[shape]]
type = "sphere"
radius = 0.45
center = [0.5, 0.0, 0.0]
"""


def test_max_normal_error_says_which_figure_and_warns_when_overall_is_far_above(tmp_path, capsys):
    scene = tmp_path / "boxball.toml"
    scene.write_text(BOX_SCENE)
    assert main(["convert", str(scene), "-o", str(tmp_path / "b.vdb"), "--max-normal-error", "0.1"]) == 0
    cap = capsys.readouterr()
    assert "on smooth parts, the figure the target applies to" in cap.out and "overall, sharp edges" in cap.out
    assert "warning: the overall normal error" in cap.err and "applies away from sharp edges only" in cap.err, (
        cap.out, cap.err)


def test_info_into_a_closed_pipe_ends_quietly(sphere_vdb):
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first byte, as after `head` has read its lines
    proc = subprocess.run([sys.executable, "-m", "distmap", "info", str(sphere_vdb)], stdout=w,
                          stderr=subprocess.PIPE, text=True, cwd=REPO)
    os.close(w)
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    assert proc.returncode == 141  # 128 + SIGPIPE, as a Unix tool killed by it


def test_misspelt_option_gets_did_you_mean_under_its_own_usage(sphere_vdb, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["render", str(sphere_vdb), "-o", str(tmp_path / "x.png"), "--nromals", "cd4"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: distmap render" in err and "--nromals: did you mean --normals?" in err
    with pytest.raises(SystemExit):
        main(["convert", str(sphere_vdb), "-o", str(tmp_path / "x.vdb"), "--voxel-sise=0.1"])
    err = capsys.readouterr().err
    assert "usage: distmap convert" in err and "did you mean --voxel-size?" in err


def test_info_prints_metadata_for_people(tmp_path, capsys):
    g = dense_sphere_grid(radius=1.0, voxel_size=0.1)
    g = g.replace(metadata={**g.metadata, "mesh_self_intersecting_faces": -1, "mesh_open_edges": 0,
                            "exterior_band_width": float(np.float32(2.9999999329)), "unit": "mm"})
    path = tmp_path / "meta.vdb"
    vdb.write(path, g)
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "mesh_self_intersecting_faces: not checked" in text and "mesh_open_edges: 0" in text
    assert "exterior_band_width: 3\n" in text and "2.99999" not in text
    assert "transform   index to world, rows of [R|t]: 0.1 0 0" in text
    assert "voxel size 0.1 mm" in text


# -- units ----------------------------------------------------------------------------------
def test_mesh_takes_unit_with_scale(tmp_path, capsys):
    src = _obj(tmp_path / "cube.obj", CUBE_V * 1000.0, CUBE_F)  # a 1 m cube in millimetres
    out = tmp_path / "cube.vdb"
    assert main(["convert", str(src), "-o", str(out), "--scale", "0.001", "--unit", "m",
                 "--voxel-size", "50mm"]) == 0
    assert "voxel 0.05 m," in capsys.readouterr().out
    g = vdb.read(out).surface
    assert g.metadata["unit"] == "m" and g.voxel_size == pytest.approx(0.05)
    assert g.sample_nearest([[0.5, 0.5, 0.5]])[0] == pytest.approx(-0.15, rel=1e-6)  # background, inside
    # Without --unit a mesh's unit is unknown, and the metadata says so.
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "100", "-q"]) == 0
    assert vdb.read(out).surface.metadata["unit"] == "model"
