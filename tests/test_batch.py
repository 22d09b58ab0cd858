"""Batch conversion: sources and manifests, keys and resumption, isolation, executors, CLI.

Engine tests use the tiny ``batch_fake_converter`` (a JSON file describing a sphere,
named per asset through the spec's ``converter`` field, so real worker processes and
Dask workers import it too); the end-to-end tests use the real converters and turn on
by themselves once those modules exist.
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from batch_fake_converter import TARGET

from distmap import batch
from distmap.batch import AssetSpec, OutputFormat, Status, collect_assets, run_batch
from distmap.cli import main
from distmap.errors import FormatError, InvalidInputError
from distmap.formats import npz


def _fake(folder: Path, name: str, **fields) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{name}.fake"
    p.write_text(json.dumps({"radius": 0.5, **fields}))
    return p


def _specs(paths, **kw) -> list[AssetSpec]:
    kw.setdefault("format", "npz")
    kw.setdefault("resolution", 24)
    return [AssetSpec(path=p, name=p.stem, converter=TARGET, **kw) for p in paths]


def _sidecar(out: Path, name: str) -> dict:
    return json.loads((out / f"{name}.distmap.json").read_text())


def _by_name(result) -> dict:
    return {r["name"]: r for r in result.records}


# -- sources and manifests --------------------------------------------------------------
def _touch(p: Path, text: str = "x") -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def test_folder_walk_finds_assets_series_and_skips_the_rest(tmp_path):
    lib = tmp_path / "lib"
    _touch(lib / "a.obj")
    _touch(lib / "sub" / "a.stl")
    _touch(lib / "sub" / "part.step")
    _touch(lib / "head" / "head.mhd")
    _touch(lib / "head" / "head.raw")  # data of the header beside it
    _touch(lib / "series" / "1.dcm")
    _touch(lib / "series" / "2.dcm")
    _touch(lib / ".hidden.obj")
    _touch(lib / "notes.txt")
    _touch(lib / "batch.toml", '[[asset]]\npath = "a.obj"\n')  # a manifest, not a scene
    _touch(lib / "out" / "old.vdb")  # the output folder of an earlier run
    specs = collect_assets([lib], exclude=[lib / "out"])
    got = {s.name: s.path.relative_to(lib.resolve()).as_posix() for s in specs}
    assert got == {"a_obj": "a.obj", "a_stl": "sub/a.stl", "part": "sub/part.step", "head": "head/head.mhd",
                   "series": "series"}
    assert all(s.resolution is None and s.voxel_size is None and s.format is OutputFormat.VDB for s in specs)


def test_globs_overrides_and_missing_sources(tmp_path):
    for n in ("x", "y", "z"):
        _touch(tmp_path / "m" / f"{n}.ply")
    specs = collect_assets([str(tmp_path / "m" / "*.ply")], overrides={"resolution": 64, "format": "nvdb"})
    assert [(s.name, s.resolution, s.format.value) for s in specs] == [("x", 64, "nvdb"), ("y", 64, "nvdb"),
                                                                      ("z", 64, "nvdb")]
    with pytest.raises(InvalidInputError, match="matches nothing"):
        collect_assets([str(tmp_path / "m" / "*.stl")])
    with pytest.raises(InvalidInputError, match="no such file or folder"):
        collect_assets([tmp_path / "nope"])
    with pytest.raises(InvalidInputError, match="no assets found"):
        collect_assets([_touch(tmp_path / "empty" / "readme.txt").parent])


def test_toml_manifest_defaults_rows_and_overrides(tmp_path):
    _touch(tmp_path / "parts" / "bracket.step")
    _touch(tmp_path / "bunny.obj")
    config = _touch(tmp_path / "config.toml", "[defaults]\nresolution = 100\nhalf_width = 4\n")
    manifest = _touch(tmp_path / "lib.toml", """
[defaults]
format = "nvdb"
sign = "winding"

[[asset]]
path = "parts/bracket.step"
voxel_size = "0.2mm"
name = "bracket"
exact = true

[[asset]]
path = "bunny.obj"
compression = "zip"
options = { repair = true }
""")
    specs = collect_assets([manifest], defaults=batch.load_config(config))
    b, u = specs
    assert (b.name, b.voxel_size, b.resolution, b.half_width, b.format.value) == ("bracket", 0.2, None, 4.0, "nvdb")
    assert dict(b.options) == {"sign": "winding", "voxel_unit": "mm", "exact": True}
    assert (u.name, u.resolution, dict(u.options), dict(u.export)) == ("bunny", 100, {"sign": "winding",
                                                                                      "repair": True},
                                                                       {"compression": "zip"})
    # The command line overrides the whole run, manifest rows included.
    b2, u2 = collect_assets([manifest], overrides={"resolution": 32, "format": "vdb"})
    assert (b2.voxel_size, b2.resolution, b2.format.value, u2.resolution) == (None, 32, "vdb", 32)


def test_csv_manifest_cells(tmp_path):
    _touch(tmp_path / "a.stl")
    _touch(tmp_path / "scans" / "head.nii.gz")
    m = _touch(tmp_path / "lib.csv", "path,voxel_size,resolution,half_width,sign,format,name,repair\n"
                                     "a.stl,0.5,,2,pseudonormal,npz,part_a,true\n"
                                     "scans/head.nii.gz,,192,,,,,\n")
    a, h = collect_assets([m])
    assert (a.name, a.voxel_size, a.half_width, a.format.value, dict(a.options)) == (
        "part_a", 0.5, 2.0, "npz", {"sign": "pseudonormal", "repair": True})
    assert (h.name, h.resolution, h.voxel_size, h.format.value) == ("head", 192, None, "vdb")


@pytest.mark.parametrize(("text", "suffix", "error", "match"), [
    ("[[asset]]\nname = 'x'\n", ".toml", FormatError, "has no 'path'"),
    ("[defaults]\nvoxel_size = 'big'\n[[asset]]\npath = 'a.obj'\n", ".toml", InvalidInputError,
     "voxel_size must be a number with an optional unit"),
    ("[[asset]]\npath = 'a.obj'\nformat = 'usd'\n", ".toml", InvalidInputError, "format must be one of vdb, nvdb"),
    ("[[asset]]\npath = 'a.obj'\nvoxel_size = 0.1\nresolution = 8\n", ".toml", InvalidInputError,
     "voxel_size or resolution, not both"),
    ("[[asset]]\npath = 'missing.obj'\n", ".toml", InvalidInputError, "listed in a manifest"),
    ("name,voxel_size\nx,1\n", ".csv", FormatError, "header row with a 'path' column"),
    ("path\na.obj,extra\n", ".csv", FormatError, "more cells than the header"),
    ("path,resolution\na.obj,many\n", ".csv", InvalidInputError, "resolution must be a number"),
    ("path,name\na.obj,x\nb.obj,x\n", ".csv", InvalidInputError, "both named 'x'"),
], ids=["no-path", "bad-voxel-size", "bad-format", "both-sizes", "missing-file", "csv-no-path", "csv-extra-cell",
        "csv-bad-number", "csv-same-name"])
def test_manifest_errors(tmp_path, text, suffix, error, match):
    _touch(tmp_path / "a.obj")
    _touch(tmp_path / "b.obj")
    m = _touch(tmp_path / f"lib{suffix}", text)
    with pytest.raises(error, match=match):
        collect_assets([m])


@pytest.mark.parametrize(("kw", "match"), [
    ({"name": "a b"}, "name must be letters"),
    ({"resolution": 0}, "resolution must be a whole number"),
    ({"voxel_size": -1.0}, "voxel_size must be a positive number"),
    ({"half_width": 0}, "half_width must be a positive number"),
    ({"export": {"level": 9}}, "unknown export options"),
    ({"timeout": 0}, "timeout must be positive"),
], ids=["name", "resolution", "voxel-size", "half-width", "export", "timeout"])
def test_spec_checks_its_settings(tmp_path, kw, match):
    kw = {"name": "a", **kw}
    with pytest.raises(InvalidInputError, match=match):
        AssetSpec(path=tmp_path / "a.obj", **kw)


@pytest.mark.parametrize(("text", "value"), [("4GiB", 4 * 2**30), ("512MB", 512_000_000), ("1.5k", 1500),
                                             ("123", 123), (2e9, 2_000_000_000)],
                         ids=["GiB", "MB", "k", "bytes", "float"])
def test_parse_bytes(text, value):
    assert batch.parse_bytes(text) == value


def test_parse_bytes_refuses_garbage():
    with pytest.raises(InvalidInputError, match="expected a size"):
        batch.parse_bytes("lots")


# -- keys -------------------------------------------------------------------------------
def test_digest_follows_content_and_detached_data(tmp_path):
    hdr = _touch(tmp_path / "v" / "vol.mhd", "ElementDataFile = vol.raw\n")
    raw = _touch(tmp_path / "v" / "vol.raw", "abc")
    d0 = batch.file_digest(hdr)
    raw.write_text("abd")
    assert batch.file_digest(hdr) != d0
    spec = AssetSpec(path=hdr, name="vol")
    k = batch.asset_key(spec)
    assert batch.asset_key(batch.replace_spec(spec, resolution=64)) != k
    assert batch.asset_key(spec, evaluate=True) != k
    assert batch.asset_key(batch.replace_spec(spec, timeout=5.0)) == k  # a limit, not a setting


def test_code_fingerprint_follows_the_converter_source_only(tmp_path):
    import shutil

    root = Path(batch.__file__).resolve().parents[1]  # distmap/, above the batch package
    copy = tmp_path / "distmap"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns(".venv", ".git", "__pycache__", "*.egg-info", "bench",
                                                              "samples", "render", "tests"))
    shutil.copytree(root / "tests", copy / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    assert batch.source_fingerprint(copy) == batch.code_fingerprint()
    test_file = copy / "tests" / "test_batch.py"
    test_file.write_text(test_file.read_text() + "\n# a test edit\n")
    assert batch.source_fingerprint(copy) == batch.code_fingerprint()  # tests are not converter code
    scan = copy / "converters" / "scan.py"
    scan.write_text(scan.read_text() + "\n# a converter edit\n")
    changed = batch.source_fingerprint(copy)
    assert changed != batch.code_fingerprint()
    (copy / "formats" / "new_codec.py").write_text("X = 1\n")
    assert batch.source_fingerprint(copy) not in (changed, batch.code_fingerprint())


def test_changed_converter_code_redoes_and_unchanged_code_skips(tmp_path, monkeypatch):
    src, out = tmp_path / "src", tmp_path / "out"
    specs = _specs([_fake(src, "s1"), _fake(src, "s2", radius=0.3)])
    first = run_batch(specs, out, jobs=0, thumbnails=False)
    assert first.counts()["converted"] == 2
    assert _sidecar(out, "s1")["code"] == batch.code_fingerprint()
    assert [r["status"] for r in run_batch(specs, out, jobs=0, thumbnails=False).records] == ["up_to_date"] * 2
    key = batch.asset_key(specs[0])
    monkeypatch.setattr(batch.keys, "code_fingerprint", lambda: "0" * 64)
    assert batch.asset_key(specs[0]) != key
    redone = run_batch(specs, out, jobs=0, thumbnails=False)
    assert [r["status"] for r in redone.records] == ["converted"] * 2
    assert _sidecar(out, "s1")["code"] == "0" * 64
    assert [r["status"] for r in run_batch(specs, out, jobs=0, thumbnails=False).records] == ["up_to_date"] * 2


# -- one run, in this process -------------------------------------------------------------
def test_inline_run_writes_everything_then_resumes(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    good = [_fake(src, "s1", radius=0.4), _fake(src, "s2", radius=0.6, warn="thin wall")]
    bad = _touch(src / "bad.fake", "{not json")
    specs = _specs(good + [bad])
    first = run_batch(specs, out, jobs=0, thumbnails=False)
    recs = _by_name(first)
    assert first.counts() == {"converted": 2, "up_to_date": 0, "failed": 1}
    assert recs["bad"]["error"].startswith("FormatError: ") and recs["bad"]["deterministic"] is True
    s2 = _sidecar(out, "s2")
    assert s2["status"] == "converted" and s2["key"] == batch.asset_key(specs[1])
    assert set(s2["stages"]) >= {"bounds_s", "convert_s", "write_s"}
    assert s2["file_bytes"] == (out / "s2.npz").stat().st_size
    assert s2["active_voxels"] == npz.read(out / "s2.npz").surface.active_voxels > 0
    assert s2["diagnostics"]["surface"]["fake_radius"] == 0.6
    assert s2["warnings"] == ["distmap.tests.fake: thin wall"]
    assert s2["voxel_size"] == pytest.approx(1.2 / 24)
    rows = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [(r["name"], r["status"]) for r in rows] == [("s1", "converted"), ("s2", "converted"), ("bad", "failed")]
    page = (out / "summary.html").read_text()
    assert "not a fake asset" in page and "2 converted, 0 up to date, 1 failed" in page
    assert json.loads((out / "summary.json").read_text())["counts"]["failed"] == 1

    # A second run does no work: the good ones are up to date, the bad one fails from its record.
    stamps = {n: _sidecar(out, n)["finished"] for n in ("s1", "s2", "bad")}
    again = run_batch(specs, out, jobs=0, thumbnails=False)
    assert [r["status"] for r in again.records] == ["up_to_date", "up_to_date", "failed"]
    assert _by_name(again)["bad"]["cached"] is True
    assert {n: _sidecar(out, n)["finished"] for n in stamps} == stamps

    # A changed input redoes only that asset; a changed setting or --force redoes all.
    good[0].write_text(json.dumps({"radius": 0.45}))
    third = run_batch(specs, out, jobs=0, thumbnails=False)
    assert [r["status"] for r in third.records] == ["converted", "up_to_date", "failed"]
    assert _sidecar(out, "s1")["diagnostics"]["surface"]["fake_radius"] == 0.45
    fourth = run_batch(_specs(good + [bad], resolution=20), out, jobs=0, thumbnails=False)
    assert [r["status"] for r in fourth.records] == ["converted", "converted", "failed"]
    assert "cached" not in _by_name(fourth)["bad"]
    forced = run_batch(_specs(good, resolution=20), out, jobs=0, thumbnails=False, force=True)
    assert [r["status"] for r in forced.records] == ["converted", "converted"]


def test_deleted_or_changed_output_is_redone(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    specs = _specs([_fake(src, "a"), _fake(src, "b")])
    run_batch(specs, out, jobs=0, thumbnails=False)
    (out / "a.npz").unlink()
    (out / "b.npz").write_bytes(b"truncated")
    again = run_batch(specs, out, jobs=0, thumbnails=False)
    assert [r["status"] for r in again.records] == ["converted", "converted"]


def test_resolution_default_and_explicit_voxel_size(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    p = _fake(src, "ball", radius=1.0)
    spec = AssetSpec(path=p, name="ball", converter=TARGET, format="npz")
    assert batch.resolve_voxel_size(spec, "custom")[0] == pytest.approx(2.0 / batch.DEFAULT_RESOLUTION)
    assert batch.resolve_voxel_size(batch.replace_spec(spec, resolution=40), "custom")[0] == pytest.approx(0.05)
    assert batch.resolve_voxel_size(batch.replace_spec(spec, voxel_size=0.3), "custom") == (0.3, {
        "voxel_size_from": "given"})
    r = run_batch([batch.replace_spec(spec, resolution=16)], out, jobs=0, thumbnails=False)
    g = npz.read(out / "ball.npz").surface
    assert r.records[0]["voxel_size"] == g.voxel_size == pytest.approx(2.0 / 16)


def test_memory_estimate_over_the_limit_is_refused_before_converting(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    specs = _specs([_fake(src, "big", radius=1.0, sleep=30)], resolution=512)
    t = time.perf_counter()
    r = run_batch(specs, out, jobs=0, thumbnails=False, memory_limit=64 * 2**20)
    assert time.perf_counter() - t < 20  # the 30 s converter never ran
    rec = r.records[0]
    assert rec["error_type"] == "ResourceLimitError" and "over the limit of 64 MiB" in rec["error"]
    assert rec["deterministic"] is False and not (out / "big.npz").exists()
    assert rec["memory_estimate_bytes"] > 64 * 2**20


def test_retry_recovers_a_transient_failure(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    flaky = _fake(src, "flaky", flaky=str(tmp_path / "marker"))
    once = run_batch(_specs([flaky]), out, jobs=0, thumbnails=False)
    assert once.records[0]["error"] == f"ConversionError: {flaky}: flaky first try"
    (tmp_path / "marker").unlink()
    twice = run_batch(_specs([flaky]), out, jobs=0, thumbnails=False, retry=1)
    assert (twice.records[0]["status"], twice.records[0]["attempt"]) == ("converted", 2)


@pytest.mark.parametrize("fmt", ["npz", "nvdb", "nrrd", "vdb"], ids=["npz", "nvdb", "nrrd", "vdb"])
def test_output_formats(tmp_path, fmt):
    src, out = tmp_path / "src", tmp_path / "out"
    r = run_batch(_specs([_fake(src, "ball")], format=fmt, resolution=16), out, jobs=0, thumbnails=False)
    rec = r.records[0]
    assert rec["status"] == "converted", rec.get("error")
    path = out / f"ball.{fmt}"
    if fmt == "nvdb":
        from distmap.formats import nvdb

        assert nvdb.read(path).surface.active_voxels == rec["active_voxels"]
    elif fmt == "nrrd":
        assert path.read_bytes().startswith(b"NRRD000")
    else:
        from distmap.converters.dispatch import read_path

        g = read_path(path).surface
        assert (g.name, g.grid_class.value, g.active_voxels) == ("surface", "level_set", rec["active_voxels"])
        assert g.background == pytest.approx(3 * g.voxel_size)


def test_thumbnail_and_html(tmp_path):
    pytest.importorskip("distmap.render.raycast")
    src, out = tmp_path / "src", tmp_path / "out"
    r = run_batch(_specs([_fake(src, "ball")], resolution=16), out, jobs=0, thumbnails=True)
    assert r.records[0]["thumbnail"] == "ball.png"
    assert (out / "ball.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert '<img src="ball.png"' in (out / "summary.html").read_text()


# -- bounds of real files -----------------------------------------------------------------
@pytest.mark.parametrize(("rel", "kind", "extent"), [
    ("cad/axom_tet.step", "cad", 2.0),  # the converter's unit, the file's own (cm): 20 mm
    ("scans/neghip.slc", "scan", None),
    ("meshes/classic/bob_small.ply", "mesh", None),
], ids=["step", "slc", "ply"])
def test_probe_bounds_of_real_files(data_dir, rel, kind, extent):
    if kind == "cad":
        pytest.importorskip("OCP")
    lo, hi = batch.probe_bounds(data_dir / rel, kind)
    size = hi - lo
    assert np.all(size > 0)
    if extent is not None:
        assert size.max() == pytest.approx(extent, rel=1e-3)
    if kind == "scan":
        from distmap.formats.volumes import read_volume

        vol = read_volume(data_dir / rel)
        assert size == pytest.approx((np.array(vol.shape) - 1) * vol.spacing)


# -- worker processes -----------------------------------------------------------------------
def test_local_pool_isolates_crash_timeout_and_bad_input(tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    good = [_fake(src, "s1", radius=0.4), _fake(src, "s2", radius=0.55)]
    crash = _fake(src, "crash", crash=True)
    slow = _fake(src, "slow", sleep=120)
    bad = _touch(src / "bad.fake", "[]")
    specs = _specs(good + [crash, bad])
    specs.append(AssetSpec(path=slow, name="slow", converter=TARGET, format="npz", resolution=24, timeout=4))
    t = time.perf_counter()
    r = run_batch(specs, out, jobs=2, thumbnails=False)
    assert time.perf_counter() - t < 100
    recs = _by_name(r)
    assert [recs[n]["status"] for n in ("s1", "s2")] == ["converted", "converted"]
    assert recs["crash"]["error"] == "WorkerDied: the worker process died (signal 9)"
    assert recs["slow"]["error"] == "Timeout: did not finish in 4 s"
    assert recs["bad"]["error"].startswith("FormatError:")
    assert _sidecar(out, "crash")["error_type"] == "WorkerDied"  # the parent writes it
    assert r.counts() == {"converted": 2, "up_to_date": 0, "failed": 3} and not r.ok
    # Same grids as in this process.
    ref = run_batch(_specs(good), tmp_path / "ref", jobs=0, thumbnails=False)
    assert ref.ok
    for n in ("s1", "s2"):
        assert npz.read(out / f"{n}.npz").surface.equals(npz.read(tmp_path / "ref" / f"{n}.npz").surface)
    assert recs["s1"]["worker"].split(":")[1] != str(os.getpid())


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=":0", silence_logs=50) as cluster:
        yield cluster


def test_dask_local_cluster_gives_identical_grids(tmp_path, dask_cluster):
    src = tmp_path / "src"
    paths = [_fake(src, "s1", radius=0.4), _fake(src, "s2", radius=0.55, center=[0.1, 0.0, -0.2]),
             _touch(src / "bad.fake", "{")]
    specs = _specs(paths)
    on_dask = run_batch(specs, tmp_path / "dask", scheduler=dask_cluster.scheduler_address, thumbnails=False)
    inline = run_batch(specs, tmp_path / "inline", jobs=0, thumbnails=False)
    assert on_dask.executor == "dask"
    assert [r["status"] for r in on_dask.records] == [r["status"] for r in inline.records] == [
        "converted", "converted", "failed"]
    assert _by_name(on_dask)["bad"]["error_type"] == "FormatError"
    for n in ("s1", "s2"):
        a = npz.read(tmp_path / "dask" / f"{n}.npz").surface
        b = npz.read(tmp_path / "inline" / f"{n}.npz").surface
        assert a.equals(b)
        assert _sidecar(tmp_path / "dask", n)["key"] == _sidecar(tmp_path / "inline", n)["key"]
    again = run_batch(specs, tmp_path / "dask", scheduler=dask_cluster.scheduler_address, thumbnails=False)
    assert [r["status"] for r in again.records] == ["up_to_date", "up_to_date", "failed"]


@pytest.mark.slow
def test_dask_timeout_ends_the_task_and_the_rest_go_on(tmp_path, dask_cluster):
    src = tmp_path / "src"
    specs = _specs([_fake(src, "s1"), _fake(src, "s2", radius=0.3)])
    specs.append(AssetSpec(path=_fake(src, "slow", sleep=300), name="slow", converter=TARGET, format="npz",
                           resolution=24, timeout=6))
    t = time.perf_counter()
    r = run_batch(specs, tmp_path / "out", scheduler=dask_cluster.scheduler_address, thumbnails=False)
    assert time.perf_counter() - t < 200
    recs = _by_name(r)
    assert recs["slow"]["error"] == "Timeout: did not finish in 6 s"
    assert [recs[n]["status"] for n in ("s1", "s2")] == ["converted", "converted"]


# -- split assets ---------------------------------------------------------------------------
_SCENE = """
[[shape]]
type = "union"
children = [
  { type = "sphere", radius = 0.8 },
  { type = "box", size = [1.6, 0.5, 0.5], translate = [0.6, 0.0, 0.3] },
]
"""


def _scene_spec(tmp_path) -> list[AssetSpec]:
    p = _touch(tmp_path / "src" / "blob.toml", _SCENE)
    return collect_assets([p], overrides={"resolution": 64, "format": "npz"})


def _assert_split_matches(whole: Path, split: Path, result) -> dict:
    rec = result.records[0]
    assert rec["status"] == "converted", rec.get("error")
    a, b = npz.read(whole / "blob.npz"), npz.read(split / "blob.npz")
    # Same leaves, masks, tiles and header; values bit for bit (each leaf is
    # computed by one part exactly as by the whole conversion).
    assert a.surface.equals(b.surface)
    assert dict(a.surface.metadata) == dict(b.surface.metadata)
    assert a.surface.tile_count > 0 and a.surface.leaf_count > 100
    assert not (split / batch.PARTS_DIR).exists()  # the parts are removed once stitched
    return rec


def test_split_asset_is_identical_to_the_whole_on_the_local_pool(tmp_path):
    specs = _scene_spec(tmp_path)
    whole = run_batch(specs, tmp_path / "whole", jobs=0, thumbnails=False)
    assert whole.ok and "split" not in whole.records[0]
    r = run_batch(specs, tmp_path / "split", jobs=2, thumbnails=False, memory_limit=8 * 2**20)
    rec = _assert_split_matches(tmp_path / "whole", tmp_path / "split", r)
    sp = rec["split"]
    assert sp["parts"] == len(sp["boxes"]) >= 4 and sp["part_estimate_bytes"] <= 8 * 2**20
    assert rec["memory_estimate_bytes"] > 8 * 2**20 and "exact" in sp["sign"]
    # Each part is its own task in the pool's worker processes (which of the two takes
    # which is the scheduler's business: one fast worker may take them all).
    pids = {int(w.rsplit(":", 1)[1]) for w in sp["part_workers"]}
    assert len(sp["part_workers"]) == sp["parts"] and 1 <= len(pids) <= 2 and os.getpid() not in pids
    again = run_batch(specs, tmp_path / "split", jobs=2, thumbnails=False, memory_limit=8 * 2**20)
    assert again.records[0]["status"] == "up_to_date"


def test_split_asset_is_identical_to_the_whole_on_dask(tmp_path, dask_cluster):
    specs = _scene_spec(tmp_path)
    run_batch(specs, tmp_path / "whole", jobs=0, thumbnails=False)
    r = run_batch(specs, tmp_path / "split", scheduler=dask_cluster.scheduler_address, thumbnails=False,
                  memory_limit=8 * 2**20)
    assert r.executor == "dask"
    assert _assert_split_matches(tmp_path / "whole", tmp_path / "split", r)["split"]["parts"] >= 4


def _mesh_specs(data_dir, **over) -> list[AssetSpec]:
    from distmap.converters import mesh
    from distmap.converters.split import splittable

    if not splittable(mesh.convert_file):
        pytest.skip("the mesh converter takes no ijk_box yet")
    return collect_assets([data_dir / "meshes/classic/spot.obj"], overrides={"resolution": 72, "format": "npz",
                                                                             **over})


@pytest.mark.parametrize("executor", ["local", "dask"])
def test_split_mesh_is_identical_to_the_whole(tmp_path, data_dir, executor, request):
    specs = _mesh_specs(data_dir, sign="winding")
    whole = run_batch(specs, tmp_path / "whole", jobs=0, thumbnails=False)
    run = ({"scheduler": request.getfixturevalue("dask_cluster").scheduler_address} if executor == "dask"
           else {"jobs": 2})
    r = run_batch(specs, tmp_path / "split", thumbnails=False, memory_limit=8 * 2**20, **run)
    rec = r.records[0]
    assert rec["status"] == "converted", rec.get("error")
    assert rec["split"]["parts"] >= 4 and rec["split"]["sign"] == "winding (requested)"
    a, b = npz.read(tmp_path / "whole" / "spot.npz").surface, npz.read(tmp_path / "split" / "spot.npz").surface
    assert a.equals(b) and a.tile_count > 0  # leaves, masks, inside tiles, values bit for bit
    assert whole.records[0]["diagnostics"]["surface"]["sign_method"] == "winding"


def test_split_mesh_sign_auto_becomes_winding_and_flood_is_refused(tmp_path, data_dir):
    auto = run_batch(_mesh_specs(data_dir), tmp_path / "auto", jobs=0, thumbnails=False, memory_limit=8 * 2**20)
    rec = auto.records[0]
    assert rec["split"]["sign"].startswith("winding (auto becomes winding")
    assert rec["diagnostics"]["surface"]["sign_method"] == "winding"
    flood = run_batch(_mesh_specs(data_dir, sign="flood"), tmp_path / "flood", jobs=0, thumbnails=False,
                      memory_limit=8 * 2**20)
    assert flood.records[0]["error_type"] == "ResourceLimitError" and "sign 'flood'" in flood.records[0]["error"]


def _scan_nii(tmp_path) -> Path:
    """A tilted, anisotropic partial-volume ellipsoid (0..1000) as a NIfTI file."""
    import importlib.util

    nib = pytest.importorskip("nibabel")
    spec = importlib.util.spec_from_file_location(
        "scan_phantoms", Path(__file__).parent / "test_converters" / "scan_phantoms.py")
    ph = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ph)
    th = 0.3
    A = np.eye(4)
    A[:3, :3] = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]]) @ np.diag([0.8, 1, 1.5])
    A[:3, 3] = [3, -2, 5]
    centre = A[:3, :3] @ np.array([22, 20, 12]) + A[:3, 3]
    f = ph.ellipsoid_density((44, 40, 26), A, centre, (12, 9, 10), k=4) * 1000
    path = tmp_path / "src" / "blob.nii.gz"
    path.parent.mkdir(parents=True, exist_ok=True)
    nib.save(nib.Nifti1Image(f.astype(np.int16), A), str(path))
    return path


@pytest.mark.parametrize("executor", ["local", "dask"])
def test_split_scan_is_identical_to_the_whole(tmp_path, executor, request):
    specs = collect_assets([_scan_nii(tmp_path)], overrides={"resolution": 64, "format": "npz", "iso": 500})
    whole = run_batch(specs, tmp_path / "whole", jobs=0, thumbnails=False)
    rec0 = whole.records[0]
    assert whole.ok and "split" not in rec0 and rec0["kind"] == "scan"
    limit = rec0["memory_estimate_bytes"] // 4
    run = ({"scheduler": request.getfixturevalue("dask_cluster").scheduler_address} if executor == "dask"
           else {"jobs": 2})
    r = run_batch(specs, tmp_path / "split", thumbnails=False, memory_limit=limit, **run)
    rec = r.records[0]
    assert rec["status"] == "converted", rec.get("error")
    assert rec["split"]["parts"] >= 4 and rec["split"]["sign"].startswith("reinit")
    a, b = npz.read(tmp_path / "whole" / "blob.npz"), npz.read(tmp_path / "split" / "blob.npz")
    assert list(a) == list(b) == ["surface", "density"]
    for name in a:  # leaves, masks, tiles, values bit for bit; the density shared out among the parts
        assert a[name].equals(b[name]), name
    assert a.surface.leaf_count > 50 and dict(a.surface.metadata) == dict(b.surface.metadata)


def test_split_scan_with_a_whole_volume_method_is_refused(tmp_path):
    specs = collect_assets([_scan_nii(tmp_path)], overrides={"resolution": 64, "format": "npz", "iso": 500,
                                                              "method": "mc"})
    r = run_batch(specs, tmp_path / "out", jobs=0, thumbnails=False, memory_limit=2**20)
    rec = r.records[0]
    assert rec["error_type"] == "ResourceLimitError"
    assert "method 'mc' works on the whole volume at once" in rec["error"] and "cannot be split" in rec["error"]


def test_split_cad_part_in_exact_mode_is_refused_at_planning(tmp_path, data_dir):
    pytest.importorskip("OCP")
    specs = collect_assets([data_dir / "cad/occt_bottle.brep"],
                           overrides={"resolution": 48, "format": "npz", "exact": True})
    r = run_batch(specs, tmp_path / "out", jobs=0, thumbnails=False, memory_limit=2**20)
    rec = r.records[0]
    assert rec["error_type"] == "ResourceLimitError"
    assert "exact=True queries the B-rep" in rec["error"] and "cannot be split" in rec["error"]
    assert "split" not in rec or not rec["split"]  # refused before any part ran
    assert not (tmp_path / "out" / ".distmap-parts").exists() or not any((tmp_path / "out" / ".distmap-parts").iterdir())


def test_split_cad_part_is_identical_to_the_whole(tmp_path, data_dir):
    from distmap.converters import cad
    from distmap.converters.split import splittable

    if not splittable(cad.convert_file):
        pytest.skip("the CAD converter takes no ijk_box yet")
    pytest.importorskip("OCP")
    specs = collect_assets([data_dir / "cad/occt_bottle.brep"], overrides={"resolution": 48, "format": "npz"})
    whole = run_batch(specs, tmp_path / "whole", jobs=0, thumbnails=False)
    rec0 = whole.records[0]
    assert whole.ok, rec0.get("error")
    r = run_batch(specs, tmp_path / "split", jobs=2, thumbnails=False,
                  memory_limit=rec0["memory_estimate_bytes"] // 4)
    rec = r.records[0]
    assert rec["status"] == "converted", rec.get("error")
    assert rec["split"]["parts"] >= 4
    # The CAD converter keeps its own sign choice when split (no winding override for CAD).
    assert rec["split"]["sign"].startswith("auto (the CAD converter")
    a = npz.read(tmp_path / "whole" / "occt_bottle.npz").surface
    b = npz.read(tmp_path / "split" / "occt_bottle.npz").surface
    assert a.equals(b) and a.leaf_count > 50


def test_split_refused_when_off_or_when_the_converter_cannot_clip(tmp_path):
    off = run_batch(_scene_spec(tmp_path), tmp_path / "off", jobs=0, thumbnails=False, memory_limit=8 * 2**20,
                    split=False)
    assert off.records[0]["error_type"] == "ResourceLimitError" and "splitting is off" in off.records[0]["error"]
    fake = run_batch(_specs([_fake(tmp_path / "src", "big", radius=1.0)], resolution=512), tmp_path / "fake",
                     jobs=0, thumbnails=False, memory_limit=64 * 2**20)
    assert "takes no ijk_box" in fake.records[0]["error"]


def test_a_failing_part_fails_its_asset_with_the_box(tmp_path, monkeypatch):
    specs = _scene_spec(tmp_path)
    real = batch.asset._run_part
    ran = []

    def flaky(task):
        ran.append(task["part"])
        return {**real(task), "status": "failed", "error": "ConversionError: boom", "error_type": "ConversionError",
                "deterministic": False} if task["part"] == 1 else real(task)

    monkeypatch.setattr(batch.asset, "_run_part", flaky)
    r = run_batch(specs, tmp_path / "out", jobs=0, thumbnails=False, memory_limit=8 * 2**20)
    rec = r.records[0]
    assert rec["status"] == "failed" and rec["error_type"] == "ConversionError"
    assert rec["error"].startswith("ConversionError: part 2 of ") and "boom" in rec["error"]
    assert not (tmp_path / "out" / "blob.npz").exists()
    assert ran == [0, 1]  # the parts after the failed one were dropped, not converted


# -- command line -----------------------------------------------------------------------------
def test_cli_batch_exit_codes_and_lines(tmp_path, capsys):
    src, out = tmp_path / "src", tmp_path / "out"
    _fake(src, "s1")
    _fake(src, "s2", radius=0.3)
    _touch(src / "bad.fake", "nope")
    manifest = _touch(tmp_path / "lib.csv", "path,converter\n" + "".join(
        f"src/{n}.fake,{TARGET}\n" for n in ("s1", "s2", "bad")))
    argv = ["batch", str(manifest), "-o", str(out), "-j", "0", "--resolution", "16", "--format", "npz",
            "--no-thumbnails", "--allow-scripts"]  # the manifest's converter column is code
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "[1/3] s1: converted in" in text and "[3/3] bad: FAILED: FormatError:" in text
    assert "2 converted, 0 up to date, 1 failed" in text
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "[1/3] s1: up to date (s1.npz)" in text and "0 converted, 2 up to date, 1 failed" in text
    (src / "bad.fake").write_text(json.dumps({"radius": 0.2}))
    assert main(argv) == 0
    assert "1 converted, 2 up to date, 0 failed" in capsys.readouterr().out


def test_cli_batch_bad_input_is_exit_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["batch", str(tmp_path / "missing"), "-o", str(out)]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    assert not out.exists()


# -- end to end with the real converters ---------------------------------------------------------
@pytest.mark.slow
def test_real_converters_with_corrupt_files(tmp_path, data_dir):
    pytest.importorskip("distmap.converters.mesh")
    pytest.importorskip("distmap.converters.scan")
    lib = tmp_path / "lib"
    lib.mkdir()
    for rel in ("meshes/classic/bob_small.ply", "meshes/classic/joint.obj", "scans/neghip.slc"):
        (lib / Path(rel).name).write_bytes((data_dir / rel).read_bytes())
    (lib / "corrupt.obj").write_text("v 0 0 0\nf 1 2 9\n")
    (lib / "truncated.ply").write_bytes((data_dir / "meshes/classic/bob_small.ply").read_bytes()[:300])
    (lib / "garbage.slc").write_bytes(b"\x00" * 64)
    out = tmp_path / "out"
    specs = collect_assets([lib], overrides={"resolution": 40})
    r = run_batch(specs, out, jobs=2, thumbnails=False, timeout=600)
    recs = _by_name(r)
    for n in ("bob_small", "joint", "neghip"):
        assert recs[n]["status"] == "converted", recs[n].get("error")
        assert recs[n]["active_voxels"] > 1000
    for n in ("corrupt", "truncated", "garbage"):
        assert recs[n]["status"] == "failed" and recs[n]["error_type"] in ("FormatError", "InvalidInputError")
    again = run_batch(specs, out, jobs=2, thumbnails=False)
    assert all(x["status"] in ("up_to_date", "failed") and x.get("cached", x["status"] != "failed")
               for x in again.records)


_PEAK_AFTER_A_BIG_ONE = """
import json, sys
from pathlib import Path
import numpy as np
from distmap import batch
from distmap.batch import AssetSpec, Status
big = np.ones(600 * 2**20 // 8)  # an earlier job's 600 MiB, written (resident), then freed
del big
spec = AssetSpec(path=Path(sys.argv[1]), name="ball", converter=sys.argv[3], resolution=12, format="npz")
rec = batch.run_asset(spec, Path(sys.argv[2]), key="k", thumbnails=False)
print(json.dumps([rec["status"], rec["peak_rss_mib"]]))
"""


def test_an_assets_peak_memory_is_its_own(tmp_path):
    # A worker converts asset after asset: each record's peak_rss_mib is the peak while
    # that asset ran, not the worker's (or its forking parent's) earlier high-water mark.
    import subprocess
    import sys

    src = tmp_path / "ball.fake"
    src.write_text(json.dumps({"radius": 0.5}))
    tests = str(Path(__file__).resolve().parent)
    r = subprocess.run([sys.executable, "-c", _PEAK_AFTER_A_BIG_ONE, str(src), str(tmp_path / "out"), TARGET],
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": tests})
    assert r.returncode == 0, r.stderr
    status, peak = json.loads(r.stdout.strip().splitlines()[-1])
    assert status == Status.CONVERTED.value
    assert 10 < peak < 400, peak  # the interpreter, numpy and a 12-voxel ball: not the 600 MiB before
