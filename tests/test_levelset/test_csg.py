"""CSG of level sets (levelset/csg.py): exact distances to the union, intersection and
difference surfaces of two overlapping spheres, seams included, against analytic truth."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from distmap.converters.implicit import Sphere, implicit_to_sdf
from distmap.errors import InvalidInputError
from distmap.formats.grid import GridClass
from distmap.formats.transform import Transform
from distmap.levelset._io import history_of
from distmap.levelset.csg import csg
from test_levelset.test_redistance import band_errors

H = 0.02
RA, RB = 1.0, 0.8
CB = np.array([0.9, 0.0, 0.0])


def two_spheres_truth(x, op):
    """Exact signed distance to the union, intersection or difference (A minus B) of the
    spheres |x| <= RA and |x - CB| <= RB.

    The result's boundary is a cap of each sphere and the seam circle where they meet. The
    nearest point of a sphere is its radial projection; of a cap, that projection when it
    lies on the cap, else a point of the cap's rim, the seam circle. So the distance is the
    least of: each projection that lies on its cap, and the distance to the circle."""
    x = np.asarray(x, float)
    # (a centre itself is no band voxel: keep its projection finite)
    ra = np.maximum(np.linalg.norm(x, axis=1), 1e-12)
    rb = np.maximum(np.linalg.norm(x - CB, axis=1), 1e-12)
    pa = x / ra[:, None] * RA
    pb = CB + (x - CB) / rb[:, None] * RB
    in_b_of_pa = np.linalg.norm(pa - CB, axis=1) < RB
    in_a_of_pb = np.linalg.norm(pb, axis=1) < RA
    cap_a = {"union": ~in_b_of_pa, "intersect": in_b_of_pa, "subtract": ~in_b_of_pa}[op]
    cap_b = {"union": ~in_a_of_pb, "intersect": in_a_of_pb, "subtract": in_a_of_pb}[op]
    d = CB[0]
    a = (d * d + RA * RA - RB * RB) / (2 * d)
    rho = np.sqrt(RA * RA - a * a)
    circle = np.hypot(x[:, 0] - a, np.hypot(x[:, 1], x[:, 2]) - rho)
    dist = np.minimum(circle, np.minimum(np.where(cap_a, np.abs(ra - RA), np.inf),
                                         np.where(cap_b, np.abs(rb - RB), np.inf)))
    ina, inb = ra < RA, rb < RB
    inside = {"union": ina | inb, "intersect": ina & inb, "subtract": ina & ~inb}[op]
    return np.where(inside, -dist, dist)


@pytest.fixture(scope="module")
def spheres():
    a = implicit_to_sdf(Sphere(RA), voxel_size=H)
    b = implicit_to_sdf(Sphere(RB, center=tuple(CB)), voxel_size=H, name="ball")
    return a, b


LO, HI = np.array([-1.1, -1.1, -1.1]), np.array([1.8, 1.1, 1.1])


@pytest.mark.parametrize("op", ["union", "intersect", "subtract"])
def test_two_spheres_exact_at_every_band_voxel(spheres, op):
    a, b = spheres
    out = csg(a, b, op)
    assert out.grid_class is GridClass.LEVEL_SET and out.transform == a.transform
    err, missing, extra = band_errors(out, lambda x: two_spheres_truth(x, op), lo=LO, hi=HI)
    assert err < 0.01
    assert missing == 0 and extra == 0
    assert history_of(out)[-1] == {"op": "csg", "csg": op, "other": "ball", "half_width": 3.0}


def test_seam_voxels_are_distances_to_the_crease(spheres):
    # The voxels whose closest point is on the seam circle: min/max gives a bound there.
    a, b = spheres
    out = csg(a, b, "union")
    ijk, v = out.active_ijk()
    x = out.transform.index_to_world(ijk)
    truth = two_spheres_truth(x, "union")
    minmax = np.minimum(a.sample_trilinear(x), b.sample_trilinear(x))
    seam = np.abs(minmax - truth) > 0.2 * H
    assert seam.sum() > 100
    assert np.abs(v[seam] - truth[seam]).max() < 0.01 * H


def test_other_transform_is_brought_to_a(spheres):
    a, _ = spheres
    b = implicit_to_sdf(Sphere(RB, center=tuple(CB)), voxel_size=H * 1.25)
    out = csg(a, b, "subtract")
    assert out.transform == a.transform
    err, missing, extra = band_errors(out, lambda x: two_spheres_truth(x, "subtract"), lo=LO, hi=HI, tol=0.02)
    # b's own trilinear zero set on its coarser grid lies 0.01 of a's voxels from the
    # sphere, and re-distancing onto a's grid adds a's interpolation.
    assert err < 0.02
    assert missing == 0 and extra == 0


def test_refuses_bad_input(spheres):
    a, b = spheres
    fog = b.replace(grid_class=GridClass.FOG_VOLUME)
    with pytest.raises(InvalidInputError, match="not a level set"):
        csg(a, fog, "union")
    with pytest.raises(InvalidInputError, match="op must be one of"):
        csg(a, b, "xor")
    far = implicit_to_sdf(Sphere(0.3, center=(3.0, 0.0, 0.0)), voxel_size=H)
    with pytest.raises(InvalidInputError, match="empty"):
        csg(a, far, "intersect")


@pytest.mark.openvdb
@pytest.mark.skipif(shutil.which("vdb_tool") is None or not Path("/usr/bin/python3").exists(),
                    reason="needs vdb_tool and Debian's pyopenvdb")
def test_openvdb_min_max_is_no_distance_at_the_seam(spheres, tmp_path):
    # The acceptance comparison: OpenVDB's csgUnion on the same grids is off by a good
    # part of a voxel at the seam, where ours is exact.
    from distmap.formats.grid import GridSet
    from distmap.formats.vdb import write

    a, b = spheres
    write(tmp_path / "a.vdb", GridSet([a]))
    write(tmp_path / "b.vdb", GridSet([b]))
    subprocess.run(["vdb_tool", "-read", str(tmp_path / "a.vdb"), "-read", str(tmp_path / "b.vdb"),
                    "-union", "-write", str(tmp_path / "c.vdb")], check=True, capture_output=True)
    # Read the active voxels with OpenVDB itself (an independent reader of its own output;
    # its inactive voxels hold values such as 1e24). The transform is a's (voxel 0.02, origin 0).
    dump = tmp_path / "c.npz"
    subprocess.run(["/usr/bin/python3", str(Path(__file__).parents[1] / "pyopenvdb_dump.py"),
                    str(tmp_path / "c.vdb"), str(dump)], check=True, capture_output=True)
    with np.load(dump) as z:
        ijk, v = z["g0_ijk"], z["g0_values"]
    x = ijk * H
    err_openvdb = np.abs(v - two_spheres_truth(x, "union")).max() / H
    ours = csg(a, b, "union")
    ijk, v = ours.active_ijk()
    err_ours = np.abs(v - two_spheres_truth(ours.transform.index_to_world(ijk), "union")).max() / H
    assert err_openvdb > 0.1
    assert err_ours < 0.01


# -- CLI ---------------------------------------------------------------------------------
def _small(tmp_path):
    from distmap.formats.grid import Grid, GridSet
    from distmap.formats.vdb import write

    a = implicit_to_sdf(Sphere(0.5), voxel_size=0.05)
    b = implicit_to_sdf(Sphere(0.4, center=(0.45, 0.0, 0.0)), voxel_size=0.05)
    dens = Grid.from_dense(np.ones((8, 8, 8), np.float32), voxel_size=0.05, grid_class="fog_volume",
                           name="density")
    write(tmp_path / "a.vdb", GridSet([a, dens], metadata={"project": "test"}))
    write(tmp_path / "b.vdb", GridSet([b]))
    write(tmp_path / "fog.vdb", GridSet([dens]))
    return a, b


def test_cli_csg_writes_exact_union_keeps_other_grids(tmp_path, capsys):
    import json

    from distmap.cli import main
    from distmap.converters.dispatch import read_path

    a, b = _small(tmp_path)
    out = tmp_path / "sub" / "ab.vdb"
    rc = main(["csg", "union", str(tmp_path / "a.vdb"), str(tmp_path / "b.vdb"), "-o", str(out), "--parents",
               "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    grids = read_path(out)
    assert set(grids) == {"surface", "density"} and grids.metadata["project"] == "test"
    g = grids["surface"]
    assert info["active_voxels"] == g.active_voxels and info["op"] == "union"
    assert history_of(g)[-1]["csg"] == "union"
    assert np.abs(g.values_at_ijk([[0, 0, 0]])[0] + g.background) < 1e-6  # inside tile


@pytest.mark.parametrize("second", ["fog.vdb", "missing.vdb"])
def test_cli_csg_bad_input_exit_2_no_output(tmp_path, capsys, second):
    from distmap.cli import main

    _small(tmp_path)
    out = tmp_path / "ab.vdb"
    rc = main(["csg", "union", str(tmp_path / "a.vdb"), str(tmp_path / second), "-o", str(out)])
    assert rc == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert second in err
    if second == "fog.vdb":
        assert "fog_volume" in err
