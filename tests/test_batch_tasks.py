"""batch's Task and Record: typed plain data between the run and its workers."""

from __future__ import annotations

import json
import pickle

import pytest
from batch_fake_converter import TARGET

from distmap.batch import AssetSpec, Record, Task, TaskKind, run_batch


def test_a_task_is_picklable_typed_data_with_its_dict_spelling(tmp_path):
    spec = AssetSpec(path=tmp_path / "a.fake", name="a", converter=TARGET)
    task = Task("asset", spec.to_dict(), str(tmp_path), "k" * 32, timeout=5.0)
    assert task.kind is TaskKind.ASSET and task.name == "a" and task["timeout"] == 5.0
    again = pickle.loads(pickle.dumps(task.replace(attempt=2)))
    assert again == task.replace(attempt=2) and again.attempt == 2 and task.attempt == 1
    with pytest.raises(ValueError, match="'box' is not a valid TaskKind"):
        Task("box", spec.to_dict(), str(tmp_path), "k")


def test_records_are_read_only_mappings_that_write_the_sidecar_unchanged(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "ball.fake").write_text(json.dumps({"radius": 0.5}))
    r = run_batch([AssetSpec(path=src / "ball.fake", name="ball", converter=TARGET, resolution=12, format="npz")],
                  tmp_path / "out", jobs=0, thumbnails=False)
    rec = r.records[0]
    assert isinstance(rec, Record) and rec.status == rec["status"] == "converted" and not rec.failed
    sidecar = json.loads((tmp_path / "out" / "ball.distmap.json").read_text())
    assert list(rec) == list(sidecar) and dict(rec)["key"] == sidecar["key"]  # same keys, same order
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert list(summary["assets"][0]) == [k for k in sidecar if k != "traceback"]
    with pytest.raises(TypeError):
        rec["status"] = "failed"  # type: ignore[index]
    assert rec.updated(status="failed").failed and rec.status == "converted"
