"""``distmap convert`` on meshes: values against exact distances, and every kind of bad input.

Each bad file must give exit code 2, a message naming the file and what is wrong, and
no output file (nothing half-written).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO

from distmap.cli import main
from distmap.formats import vdb

CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
CUBE_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [3, 0, 4], [3, 4, 7]])


def _obj(path, v, f):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(v, float).tolist()]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in f]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_convert_cube_gives_exact_distances_and_records_the_sign_choice(tmp_path, capsys):
    src = _obj(tmp_path / "cube.obj", CUBE_V, CUBE_F)
    out = tmp_path / "cube.vdb"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.05", "--half-width", "2"]) == 0
    g = vdb.read(out)["surface"]
    ijk, val = g.active_ijk()
    p = g.transform.index_to_world(ijk)
    # Exact signed distance to the unit cube.
    q = np.abs(p - 0.5) - 0.5
    truth = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    assert len(val) > 2000
    assert np.max(np.abs(val - truth)) < 1e-6
    assert g.metadata["sign_method"] == "pseudonormal" and g.metadata["mesh_watertight"]
    assert g.background == pytest.approx(0.1, rel=1e-6)


@pytest.mark.parametrize(
    "name, content, argv, match",
    [
        ("empty.obj", "# nothing\n", [], "empty"),
        ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", [], "NaN"),
        ("range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", [], "range"),
        ("flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", [], "zero area"),
        ("garbage.stl", "this is not a mesh at all\n", [], "garbage.stl"),
        ("cube.obj", None, ["--voxel-size", "1e-6"], "use a larger voxel size"),
    ],
    ids=["empty", "nan", "index-range", "zero-area", "not-a-mesh", "band-too-big"],
)
def test_bad_mesh_exit_2_names_the_file_and_writes_nothing(tmp_path, capsys, name, content, argv, match):
    src = tmp_path / name
    if content is None:
        _obj(src, CUBE_V, CUBE_F)
    else:
        src.write_text(content)
    out = tmp_path / "out.vdb"
    before = set(tmp_path.iterdir())
    assert main(["convert", str(src), "-o", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert match.lower() in err.lower() and name in err
    assert set(tmp_path.iterdir()) == before


def test_winding_sign_of_the_open_sample_mesh_is_recorded(tmp_path, capsys):
    src = REPO / "samples" / "joint.obj"
    out = tmp_path / "joint.vdb"
    assert main(["convert", str(src), "-o", str(out), "--resolution", "64", "--sign", "winding"]) == 0
    g = vdb.read(out)["surface"]
    assert g.metadata["sign_method"] == "winding" and g.metadata["sign_requested"] == "winding"
    assert g.active_voxels > 1000


def test_band_widths_confidence_mask_and_parts_through_the_cli(tmp_path, capsys):
    # Two objects in one OBJ: the unit cube and the same cube moved by 3 along x.
    lines = ["o left"] + [f"v {x} {y} {z}" for x, y, z in CUBE_V]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in CUBE_F]
    lines += ["o right"] + [f"v {x + 3} {y} {z}" for x, y, z in CUBE_V]
    lines += ["f " + " ".join(str(i + 9) for i in face) for face in CUBE_F]
    src = tmp_path / "two.obj"
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "two.vdb"
    assert main(["convert", str(src), "-o", str(out), "--voxel-size", "0.05", "--exterior-width", "2",
                 "--interior-width", "5", "--split-parts"]) == 0
    gs = vdb.read(out)
    assert set(gs) == {"left", "right"}
    for name, dx in (("left", 0.0), ("right", 3.0)):
        g = gs[name]
        ijk, val = g.active_ijk()
        p = g.transform.index_to_world(ijk) - [dx, 0, 0]
        q = np.abs(p - 0.5) - 0.5
        truth = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        assert np.max(np.abs(val - truth)) < 1e-6
        assert val.min() == pytest.approx(-0.2) and val.max() < 0.1  # active: 5 voxels in (0.25 is not < 5), 2 out
        assert g.background == pytest.approx(0.1, rel=1e-6)
    # A mesh with a hole: the uncertain voxels come out as a second grid.
    holed = tmp_path / "holed.obj"
    _obj(holed, CUBE_V, CUBE_F[2:])  # the bottom face removed
    out2 = tmp_path / "holed.vdb"
    assert main(["convert", str(holed), "-o", str(out2), "--voxel-size", "0.05", "--sign", "winding",
                 "--confidence-mask"]) == 0
    gs2 = vdb.read(out2)
    assert set(gs2) == {"surface", "sign_uncertain"}
    assert gs2["sign_uncertain"].active_voxels == gs2["surface"].metadata["sign_uncertain_voxels"] > 0
