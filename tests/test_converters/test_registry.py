"""The converter registry: records say what converters can do; a new format is a record plus its reader."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import toy_format

from distmap.converters import registry
from distmap.converters.registry import ConverterRecord, Sizing, SplitPolicy
from distmap.errors import InvalidInputError, UnsupportedFormatError
from distmap.formats import vdb
from distmap.formats.volumes import VOLUME_SUFFIXES
from distmap.formats.writers import WRITERS


@pytest.fixture
def toy():
    """The ``.ball`` format registered for one test (a plug-in registers it the same way)."""
    registry.register(toy_format.RECORD)
    yield toy_format.RECORD
    registry.unregister(toy_format.RECORD)


def _ball(path, radius=0.5, center=(0.25, -0.5, 1.0)):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{radius} {center[0]} {center[1]} {center[2]}\n")
    return path


def _check_sphere(grid, radius=0.5, center=(0.25, -0.5, 1.0)):
    ijk = grid.leaf_origins.astype(np.float64)[:, None, :] + np.stack(
        np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
    active = grid.leaf_active.reshape(len(grid.leaf_origins), -1)
    xyz = grid.transform.index_to_world(ijk[active])
    truth = np.linalg.norm(xyz - np.asarray(center), axis=1) - radius
    values = grid.leaf_values.reshape(len(grid.leaf_origins), -1)[active]
    assert len(values) > 1000
    np.testing.assert_allclose(values, truth, atol=1e-5)


def test_a_toy_format_converts_through_the_cli_by_its_record_alone(tmp_path, toy):
    from distmap.cli import main

    src = _ball(tmp_path / "b.ball")
    assert registry.record_for(src) is toy
    assert main(["convert", str(src), "-o", str(tmp_path / "b.vdb"), "--voxel-size", "0.05"]) == 0
    g = vdb.read(tmp_path / "b.vdb").surface
    assert g.voxel_size == pytest.approx(0.05)
    _check_sphere(g)
    # Its options are its record's: one it does not take is refused, naming it.
    assert main(["convert", str(src), "-o", str(tmp_path / "c.vdb"), "--sign", "winding"]) == 2
    assert not (tmp_path / "c.vdb").exists()


def test_a_toy_format_converts_through_batch_by_its_record_alone(tmp_path, toy):
    from distmap.batch import collect_assets, run_batch

    _ball(tmp_path / "lib" / "b.ball")
    specs = collect_assets([tmp_path / "lib"], overrides={"resolution": 40})  # the folder walk finds it
    assert [s.name for s in specs] == ["b"]
    r = run_batch(specs, tmp_path / "out", jobs=0, thumbnails=False)
    rec = r.records[0]
    assert r.ok, rec.get("error")
    assert rec["kind"] == "ball" and rec["voxel_size"] == pytest.approx(1.0 / 40)  # its bounds over 40
    _check_sphere(vdb.read(tmp_path / "out" / "b.vdb").surface)
    # Over the memory limit it is split by its record's policy, and the parts stitch to the whole.
    split = run_batch(specs, tmp_path / "split", jobs=0, thumbnails=False,
                      memory_limit=rec["memory_estimate_bytes"] // 4)
    assert split.records[0]["split"]["parts"] >= 4
    assert vdb.read(tmp_path / "split" / "b.vdb").surface.equals(vdb.read(tmp_path / "out" / "b.vdb").surface)


def test_unregistered_suffix_is_refused_and_a_taken_one_cannot_be_registered(tmp_path):
    with pytest.raises(UnsupportedFormatError, match="unknown input suffix"):
        registry.record_for(tmp_path / "b.ball")
    with pytest.raises(InvalidInputError, match=r"suffixes \['.stl'\] are already read by the mesh converter"):
        registry.register(ConverterRecord("other", (".stl",), "m:f"))
    with pytest.raises(InvalidInputError, match="convert must be 'module:function'"):
        ConverterRecord("other", (".x",), "no_colon")


@pytest.mark.parametrize("name, kind", [("a.STL", "mesh"), ("a.nii.gz", "scan"), ("a.nii", "scan"),
                                        ("a.step", "cad"), ("a.py", "cad"), ("a.toml", "implicit"),
                                        ("a.nvdb", "grid"), ("a.npz", "grid")])
def test_record_for_picks_the_longest_suffix(name, kind):
    assert registry.record_for(name).kind == kind


def test_records_agree_with_their_readers_and_converters():
    from distmap.converters import _mesh_io, cad

    assert registry.suffixes("mesh") == _mesh_io.MESH_SUFFIXES
    assert registry.suffixes("cad") == tuple(cad.CAD_SUFFIXES)
    assert sorted(registry.suffixes("scan")) == sorted(VOLUME_SUFFIXES)
    for rec in registry.RECORDS:
        params = registry.keyword_parameters(rec.load("convert"))
        if rec.sizing is Sizing.FILE:
            continue
        assert rec.options == params - {"path", "voxel_size", "half_width"}, rec.kind
        assert (rec.split is not None) == ("ijk_box" in params), rec.kind
        # A converter that sizes its own voxels takes a resolution; CAD also takes one (for
        # convert and the API) but batch sizes it from its probed bounds, to plan memory first.
        if rec.sizing is Sizing.CONVERTER:
            assert "resolution" in params, rec.kind
        assert ("resolution" in params) == (rec.kind in ("implicit", "mesh", "cad")), rec.kind
        for name in ("bounds", "index_box", "clip_refusal"):
            if getattr(rec, name) is not None:
                assert callable(rec.load(name))
    for w in WRITERS:
        sig = inspect.signature(registry.load_target(w.target)).parameters
        assert w.options == frozenset(sig) - {"path", "grids"}, w.suffix


def test_a_custom_converter_is_read_from_its_signature_once():
    rec = registry.custom_record("batch_fake_converter:convert_file")
    assert rec.kind == "custom" and rec.options == {"scale"} and rec.split is None
    assert rec.bounds == "batch_fake_converter:bounds" and rec.index_box is None
    with pytest.raises(InvalidInputError, match=r"options \['sign'\] do not apply to this converter"):
        rec.check_options("x.fake", {"sign": "winding", "scale": None})


@pytest.mark.parametrize("policy, options, sign, note, refused", [
    (SplitPolicy(signs=True, auto_sign="winding", auto_note="w"), {}, "winding", "w", False),
    (SplitPolicy(signs=True, auto_note="kept"), {"sign": "AUTO"}, "AUTO", "kept", False),
    (SplitPolicy(signs=True), {"sign": "flood"}, "flood", "", True),
    (SplitPolicy(signs=True), {"sign": "winding"}, "winding", "winding (requested)", False),
    (SplitPolicy(note="exact"), {"sign": "flood"}, "flood", "exact", False),
], ids=["auto-becomes-winding", "auto-kept", "flood-refused", "requested", "no-signs"])
def test_split_policy_decides_signs_for_parts(policy, options, sign, note, refused):
    opts, got_note, refusal = policy.for_parts(options)
    assert opts.get("sign") == sign
    assert got_note == note and (refusal is not None) == refused


def test_a_bad_interior_is_refused_before_the_mesh_is_read(tmp_path):
    from distmap.converters.dispatch import convert_path

    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"not an stl file")
    with pytest.raises(InvalidInputError, match="broken.stl: interior must be 'band' or 'fill'"):
        convert_path(bad, voxel_size=0.1, interior="solid")


def test_series_folders_are_declared_by_the_scan_record():
    # Found in a walk: two DICOM slices make a series beside other files, a TIFF stack only alone.
    assert registry.is_series_folder(["1.dcm", "2.DCM", "DICOMDIR"], given=False)
    assert not registry.is_series_folder(["1.dcm", "notes.txt"], given=False)
    assert registry.is_series_folder(["a.tif", "b.tiff"], given=False)
    assert not registry.is_series_folder(["a.tif", "b.tif", "notes.txt"], given=False)
    # Named by the user: every file a slice of one kind.
    assert registry.is_series_folder(["only.tif"], given=True)
    assert not registry.is_series_folder(["1.dcm", "a.tif"], given=True)
    assert not registry.is_series_folder([], given=True)
    assert registry.record_of_kind("scan").series


def test_a_registered_format_converts_on_the_local_pool_and_when_split(tmp_path, toy):
    """Workers are fresh interpreters: the caller's registered records travel with each task."""
    from distmap.batch import collect_assets, run_batch

    _ball(tmp_path / "lib" / "b.ball")
    specs = collect_assets([tmp_path / "lib"], overrides={"resolution": 40})
    r = run_batch(specs, tmp_path / "out", jobs=2, thumbnails=False)
    rec = r.records[0]
    assert r.executor == "local" and r.ok, rec.get("error")
    _check_sphere(vdb.read(tmp_path / "out" / "b.vdb").surface)
    split = run_batch(specs, tmp_path / "split", jobs=2, thumbnails=False,
                      memory_limit=rec["memory_estimate_bytes"] // 4)
    assert split.ok and split.records[0]["split"]["parts"] >= 4, split.records[0].get("error")
    assert vdb.read(tmp_path / "split" / "b.vdb").surface.equals(vdb.read(tmp_path / "out" / "b.vdb").surface)


def test_adopt_registers_what_is_missing_once():
    assert registry.added() == ()
    registry.adopt((toy_format.RECORD,))
    try:
        registry.adopt((toy_format.RECORD,))  # already there: nothing changes, nothing is refused
        assert registry.added() == (toy_format.RECORD,)
        assert registry.record_for("x.ball") == toy_format.RECORD
    finally:
        registry.unregister(toy_format.RECORD)
