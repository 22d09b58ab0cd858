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
    lines = []
    with subprocess.Popen([sys.executable, "-m", "distmap", *argv], cwd=cwd, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True) as proc:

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
                                           "--voxel-size", "0.0015"])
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
    # Runs long enough to need progress (the compiled kernels make small ones sub-second).
    ball = tmp_path / "ball.toml"
    ball.write_text('voxel_size = 0.05\n[[shape]]\ntype = "sphere"\nradius = 1.0\n')
    for argv in (["render", str(sphere_vdb), "-o", str(tmp_path / "s.png"), "--size", "4096"],
                 ["evaluate", str(sphere_vdb), "--truth", str(ball), "--samples", "150000"]):
        lines, total, rc, _ = _timed_run(argv)
        assert rc == 0, lines
        assert total > 2.0, (argv[0], total)
        assert lines and lines[0][0] < 0.25 * total, (argv[0], lines, total)
        text = "\n".join(t for _, t in lines)
        assert ("render: surface, 4096x4096 pixels completed in" in text if argv[0] == "render"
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


INCH_BOX = """\
from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
from OCP.IFSelect import IFSelect_RetDone
from OCP.Interface import Interface_Static
from OCP.STEPControl import STEPControl_AsIs, STEPControl_Controller, STEPControl_Writer

STEPControl_Controller.Init_s()
Interface_Static.SetCVal_s("write.step.unit", "INCH")  # before the writer reads it
w = STEPControl_Writer()
assert w.Transfer(BRepPrimAPI_MakeBox(25.4, 50.8, 76.2).Shape(), STEPControl_AsIs) == IFSelect_RetDone
assert w.Write({path!r}) == IFSelect_RetDone
"""


@pytest.fixture(scope="module")
def inch_step(tmp_path_factory):
    """A 1 x 2 x 3 inch box written by OCCT's STEP writer in inches (its own process: the unit is global)."""
    pytest.importorskip("OCP")
    path = tmp_path_factory.mktemp("cad") / "box_in.step"
    subprocess.run([sys.executable, "-c", INCH_BOX.format(path=str(path))], check=True, capture_output=True)
    text = path.read_text()
    assert "INCH" in text and "(0.,0.,3.)" in text  # really inches in the file
    return path


def _face_centres(lo, hi):
    """The centres of the six faces of the box [lo, hi], (6, 3)."""
    c = (np.asarray(lo) + hi) / 2
    out = []
    for axis in range(3):
        for end in (lo, hi):
            p = c.copy()
            p[axis] = end[axis]
            out.append(p)
    return np.array(out)


def test_cad_in_inches_comes_out_in_millimetres(inch_step, tmp_path, capsys):
    from distmap.converters.cad import read_cad

    out = tmp_path / "box.vdb"
    assert main(["convert", str(inch_step), "-o", str(out), "--voxel-size", "1mm"]) == 0
    assert "surface: level_set, voxel 1 mm," in capsys.readouterr().out
    g = vdb.read(out).surface
    assert g.metadata["unit"] == "mm" and g.voxel_size == pytest.approx(1.0)
    # OCCT's own bounding box of the part, in millimetres: the inside voxels fill it to a voxel.
    lo, hi = read_cad(inch_step, unit="mm").bounds()
    np.testing.assert_allclose(lo, [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(hi, [25.4, 50.8, 76.2], atol=1e-6)
    # The zero level set passes through the centres of the six faces of that box (to a
    # hundredth of a voxel: a box's faces are exact in any tessellation), in millimetres.
    np.testing.assert_allclose(g.sample_trilinear(_face_centres(lo, hi)), 0.0, atol=0.01)
    assert g.sample_trilinear([(lo + hi) / 2])[0] < -2.0  # and it is inside
    assert main(["info", str(out)]) == 0
    assert "    unit: mm\n" in capsys.readouterr().out
    # --unit model keeps the file's inches; --unit m gives metres.
    for unit, h, scale in (("model", 1 / 25.4, 1 / 25.4), ("m", 0.001, 0.001)):
        assert main(["convert", str(inch_step), "-o", str(out), "--voxel-size", "1mm", "--unit", unit, "-q"]) == 0
        g = vdb.read(out).surface
        assert g.metadata["unit"] == ("in" if unit == "model" else unit)
        assert g.voxel_size == pytest.approx(h)
        np.testing.assert_allclose(g.sample_trilinear(_face_centres(lo * scale, hi * scale)), 0.0,
                                   atol=0.01 * scale)


# -- scans for renderers --------------------------------------------------------------------
def _ramp_volume(tmp_path):
    """A CT-like volume (1 x 1 x 1.5 mm): air -1000 HU around a ball of 1000 HU, plus a linear
    ramp along x, so trilinear resampling has an exact answer."""
    from distmap.formats.volumes import Volume

    shape = (40, 40, 28)
    ijk = np.indices(shape).astype(np.float64)
    xyz = np.stack([ijk[0] * 1.0, ijk[1] * 1.0, ijk[2] * 1.5])
    r = np.linalg.norm(xyz - np.array([20.0, 20.0, 20.25])[:, None, None, None], axis=0)
    data = np.where(r < 12.0, 1000.0, -1000.0) + 5.0 * ijk[0]
    return Volume(data.astype(np.float32), np.diag([1.0, 1.0, 1.5, 1.0]), source=str(tmp_path / "ramp"))


def test_density_mappings_are_exact_and_recorded(tmp_path):
    from distmap.converters.scan import scan_to_sdf

    vol = _ramp_volume(tmp_path)
    d = np.asarray(vol.data)
    raw = scan_to_sdf(vol, iso=0.0)["density"]
    assert raw.metadata["density_mapping"] == "raw" and raw.active_voxels == d.size  # the whole box today
    ijk, val = raw.active_ijk()
    np.testing.assert_array_equal(val, d[tuple(ijk.T)])
    norm = scan_to_sdf(vol, iso=0.0, density="normalized")["density"]
    ijk, val = norm.active_ijk()
    np.testing.assert_allclose(val, (d[tuple(ijk.T)] - d.min()) / (d.max() - d.min()), atol=1e-6)
    win = scan_to_sdf(vol, iso=0.0, density="window=-200,1200", air_below=-500.0)["density"]
    assert win.metadata["density_mapping"] == "window=-200,1200" and win.metadata["density_air_below"] == -500.0
    ijk, val = win.active_ijk()
    assert win.active_voxels == int(np.count_nonzero(d >= -500.0))  # air is not active
    np.testing.assert_allclose(val, np.clip((d[tuple(ijk.T)] + 200) / 1400, 0, 1), atol=1e-6)
    assert win.leaf_count < raw.leaf_count // 2  # whole blocks of air are no leaves
    assert win.background == 0.0 and win.sample_nearest([[1.0, 1.0, 1.5]])[0] == 0.0


def test_density_on_the_surface_transform(tmp_path):
    from distmap.converters.scan import scan_to_sdf

    vol = _ramp_volume(tmp_path)
    gs = scan_to_sdf(vol, iso=0.0, density_on_surface=True)
    s, dens = gs["surface"], gs["density"]
    np.testing.assert_array_equal(dens.transform.matrix, s.transform.matrix)
    assert dens.metadata["density_transform"] == "surface"
    ijk, val = dens.active_ijk()
    uvw = vol.transform.world_to_index(dens.transform.index_to_world(ijk))
    # Inside the ball, away from its edge, the values are the linear ramp: trilinear is exact there.
    deep = np.linalg.norm(dens.transform.index_to_world(ijk) - [20.0, 20.0, 20.25], axis=1) < 10.0
    deep &= np.all((uvw >= 0) & (uvw <= np.array(vol.shape) - 1), axis=1)
    assert deep.sum() > 1000
    np.testing.assert_allclose(val[deep], 1000.0 + 5.0 * uvw[deep, 0], rtol=1e-6)


def test_cli_density_options(tmp_path, capsys):
    out = tmp_path / "ct.vdb"
    with pytest.raises(SystemExit):
        main(["convert", "samples/phantom_ct.nii.gz", "-o", str(out), "--density", "window=5,1"])
    assert "HI > LO" in capsys.readouterr().err


# -- help -----------------------------------------------------------------------------------
def test_each_command_has_its_own_examples_and_render_explains_its_choices(capsys):
    from distmap.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    epilogs = {name: command.epilog for name, command in sub.choices.items()}
    assert all(epilogs.values()) and len(set(epilogs.values())) == len(epilogs)  # none repeats another
    for name, text in epilogs.items():
        assert f"distmap {name} " in text or f"./run.sh {name}" in text, name
    with pytest.raises(SystemExit):
        main(["render", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "sphere-trace the zero level set" in text and "central differences" in text and "B-spline" in text


def test_the_manifest_formats_in_batch_help_parse(tmp_path):
    import tomllib

    from distmap.batch import load_manifest
    from distmap.cli import BATCH_EXAMPLES

    toml_text = BATCH_EXAMPLES.split("manifest.toml", 1)[1].split("\n", 1)[1]
    (tmp_path / "parts").mkdir()
    (tmp_path / "scans").mkdir()
    (tmp_path / "parts" / "bracket.step").write_text("x")
    (tmp_path / "scans" / "head.nii.gz").write_text("x")
    manifest = tmp_path / "library.toml"
    manifest.write_text("\n".join(line[2:] for line in toml_text.splitlines()))
    tomllib.loads(manifest.read_text())
    defaults, rows = load_manifest(manifest)
    assert defaults["half_width"] == 3 and [r["path"].name for r in rows] == ["bracket.step", "head.nii.gz"]
    csv_text = BATCH_EXAMPLES.split("manifest.csv:", 1)[1].split("\n\n", 1)[0]
    csv = tmp_path / "library.csv"
    csv.write_text("\n".join(line.strip() for line in csv_text.splitlines()) + "\n")
    _, rows = load_manifest(csv)
    assert [r["path"].name for r in rows] == ["bracket.step", "head.nii.gz"]


def test_batch_converts_cad_in_millimetres_too(inch_step, tmp_path):
    # A batch of files in mixed units comes out at one scale: the inch box and the same
    # box in millimetres give the same grid, sized by resolution from bounds probed in mm;
    # `unit = "model"` keeps the file's inches. A split conversion keeps the unit as well.
    from distmap.batch import AssetSpec, run_batch
    from distmap.converters.cad import read_cad

    mm_step = tmp_path / "box_mm.step"
    subprocess.run([sys.executable, "-c", INCH_BOX.format(path=str(mm_step)).replace('"INCH"', '"MM"')],
                   check=True, capture_output=True)
    lo, hi = read_cad(inch_step, unit="mm").bounds()
    specs = [AssetSpec(path=inch_step, name="inch", resolution=32, format="vdb"),
             AssetSpec(path=mm_step, name="mm", resolution=32, format="vdb"),
             AssetSpec(path=inch_step, name="model", resolution=32, format="vdb", options={"unit": "model"})]
    out = tmp_path / "out"
    r = run_batch(specs, out, jobs=0, thumbnails=False)
    assert [rec["status"] for rec in r.records] == ["converted"] * 3, [rec.get("error") for rec in r.records]
    inch, mm, model = (vdb.read(out / f"{n}.vdb").surface for n in ("inch", "mm", "model"))
    assert inch.metadata["unit"] == mm.metadata["unit"] == "mm" and model.metadata["unit"] == "in"
    assert inch.voxel_size == pytest.approx(76.2 / 32) and mm.voxel_size == pytest.approx(inch.voxel_size)
    assert model.voxel_size == pytest.approx(3.0 / 32)
    np.testing.assert_allclose(inch.sample_trilinear(_face_centres(lo, hi)), 0.0, atol=0.01 * inch.voxel_size)
    np.testing.assert_allclose(mm.sample_trilinear(_face_centres(lo, hi)), 0.0, atol=0.01 * mm.voxel_size)
    # Split across parts (a tiny memory limit per worker): the same grid as the whole.
    limit = r.records[0]["memory_estimate_bytes"] // 4
    split = run_batch([AssetSpec(path=inch_step, name="split", resolution=32, format="vdb")], tmp_path / "split",
                      jobs=0, thumbnails=False, memory_limit=limit)
    [rec] = split.records
    assert rec["status"] == "converted" and rec["split"]["parts"] >= 2, rec.get("error")
    assert vdb.read(tmp_path / "split" / "split.vdb").surface.equals(inch)


@pytest.mark.parametrize("text, value", [("-5e-5", -5e-5), ("-1.5E+2", -150.0), ("-2", -2.0), ("-.25", -0.25)])
def test_negative_numbers_in_any_notation_are_values(text, value):
    # argparse's own pattern takes "-5e-5" for an option ("expected one argument")
    from distmap.cli import build_parser

    a = build_parser("offset").parse_args(["offset", "in.vdb", "--distance", text, "-o", "out.vdb"])
    assert a.distance == value
    b = build_parser("clip").parse_args(["clip", "in.vdb", "--bbox", text, text, text, "1", "2", "3", "-o", "o.vdb"])
    assert b.bbox[:3] == [value] * 3
