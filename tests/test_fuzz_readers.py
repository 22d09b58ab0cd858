"""Seeded fuzzing of every reader: mutated real files end in success or exit 2.

Each case is a real input (shared data, samples, or a glTF/3MF/TIFF/NRRD/grid made
from them) truncated at a random offset, with bytes flipped in its header or payload,
or with a header claiming a huge count (see ``tests/fuzz_readers.py``). A finding is a
traceback, an exit-1 error, a hang, a crashed worker or a case that adds more than
1 GiB of resident memory. Replay one: ``make_cases(SEED, N, folder)`` makes the same
files. The default run is small; ``-m slow`` runs 400 cases.
"""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

import fuzz_readers as F

pytestmark = pytest.mark.skipif(not F.DATA.is_dir(), reason=f"shared data not found at {F.DATA}")


def _report(results):
    bad = F.findings(results)
    lines = [f"{r['id']} {r['mutation']} {r['file']}: {r['outcome']} {r.get('error', '')[-400:]}" for r in bad]
    return bad, "\n".join(lines)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return F.seed_inputs(tmp_path_factory.mktemp("fuzz_inputs"))


def test_every_reader_is_among_the_inputs(inputs):
    names = {p.name.lower() for _, p in inputs}
    for suffix in (".obj", ".ply", ".off", ".stl", ".glb", ".gltf", ".3mf", ".nii", ".nii.gz", ".nrrd",
                   ".nhdr", ".mhd", ".slc", ".tif", ".vdb", ".nvdb", ".npz"):
        assert any(n.endswith(suffix) for n in names), suffix
    assert any(p.is_dir() for _, p in inputs)  # the DICOM series


@pytest.mark.parametrize("seed", [18], ids=lambda s: f"seed{s}")
def test_fuzz_readers_small(tmp_path, inputs, seed):
    cases = F.make_cases(seed, 2 * len(inputs), tmp_path, inputs=inputs)
    results = F.run_cases(cases)
    bad, text = _report(results)
    assert not bad, text
    assert Counter(r["outcome"] for r in results)["refused"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2], ids=lambda s: f"seed{s}")
def test_fuzz_readers_large(tmp_path, inputs, seed):
    results = F.run_cases(F.make_cases(seed, 200, tmp_path, inputs=inputs))
    bad, text = _report(results)
    assert not bad, text


def test_fuzzed_files_through_the_real_cli(tmp_path, inputs):
    """A few cases as a user runs them: a subprocess, exit 0 or 2, no traceback."""
    made = F.make_cases(5, len(inputs), tmp_path, inputs=inputs)
    cases = [next(c for c in made if c["reader"] == kind) for kind in ("mesh", "scan", "grid")]
    for c in cases:
        out = tmp_path / f"o{c['id']}.npz"
        argv = ["info", c["path"]] if c["reader"] == "grid" else ["convert", c["path"], "-o", str(out),
                                                                  "--resolution", "12"] \
            if c["reader"] == "mesh" else ["convert", c["path"], "-o", str(out), "--voxel-size", "8"]
        r = subprocess.run([sys.executable, "-m", "distmap", *argv], capture_output=True, text=True, timeout=300,
                           cwd=Path(F.REPO).parent)
        assert r.returncode in (0, 2), (c, r.stderr[-2000:])
        assert "Traceback" not in r.stderr, (c, r.stderr[-2000:])
