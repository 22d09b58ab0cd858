"""Fidelity to the data's iso-surface against normal smoothness, per pre-filter.

For ``sigma`` 0, 0.5, 1 (fixed Gaussian pre-filters) and the default (raw-preserving:
filtered where the filter moves the surface no more than the noise does, the raw
surface elsewhere; :func:`distmap.converters._scan_levelset._blend_fields`):

* fidelity on the real CT and MRI volumes of ``shared/data/scans`` at their Otsu
  iso-values and on a generated volume of thin tubes and sheets (0.5-1.5 voxels, with
  5 % noise): ``|phi|`` (trilinear, output voxels) at the vertices of the raw volume's
  marching-cubes surface placed by the file's affine (median, p95, max) and that
  surface's components (larger than 2 voxels) that the zero set lost;
  (a setting that erases the whole surface loses every component);
* smoothness: mean normal error on the radius-16 sphere phantom without and with 5 %
  noise, and on the real scans the angular roughness, the median angle (degrees)
  between the grid's normals at the two ends of each raw marching-cubes edge.

Run: ``.venv/bin/python bench/bench_scan_fidelity.py`` (a few minutes). Writes
``bench/results/scan_fidelity.json`` and ``bench/results/scan_fidelity.png``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"
_spec = importlib.util.spec_from_file_location("scan_phantoms", REPO / "tests/test_converters/scan_phantoms.py")
ph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ph)

from distmap.converters import scan  # noqa: E402
from distmap.formats.volumes import Volume, read_volume  # noqa: E402

SETTINGS = {"sigma 0": 0.0, "sigma 0.5": 0.5, "sigma 1": 1.0, "default": None}
SCANS = {"HeadMRVolume (MR)": "HeadMRVolume/HeadMRVolume.mhd", "avg152T1 (MR)": "avg152T1_RL_nifti.nii.gz",
         "CT_pitch (CT)": "CT_pitch.nii.gz", "headsq quarter (CT)": "headsq_quarter/quarter.nhdr",
         "engine (CT)": "engine.nii.gz"}


def roughness(grid, volume, iso):
    from skimage.measure import marching_cubes

    v, f, _, _ = marching_cubes(np.asarray(volume.data, np.float32), level=float(iso), method="lewiner",
                                allow_degenerate=False)
    xyz = volume.transform.index_to_world(v.astype(np.float64))
    n = grid.normal(xyz)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    c = np.clip((n[e[:, 0]] * n[e[:, 1]]).sum(1), -1, 1)
    ok = np.isfinite(c)
    return float(np.median(np.degrees(np.arccos(c[ok]))))


def sphere(noise):
    c = np.array([24.3, 23.7, 24.1])
    f = ph.ellipsoid_density((48, 48, 48), np.eye(4), c, (16, 16, 16))
    if noise:
        f = f + np.random.default_rng(0).normal(0, noise, f.shape)
    return Volume(f, np.eye(4)), ph.ellipsoid_truth(c, (16, 16, 16), 3000)


def convert(vol, iso, sigma):
    try:
        return scan.scan_to_sdf(vol, iso=iso, sigma=sigma, keep_density=False)["surface"]
    except scan.InvalidInputError:  # the filter erased the whole surface
        return None


def main() -> int:
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for label, noise in (("sphere r16", 0.0), ("sphere r16 + 5% noise", 0.05)):
        vol, (p, n) = sphere(noise)
        for name, s in SETTINGS.items():
            g = convert(vol, 0.5, s)
            pos, ang = ph.surface_errors(g, p, n)
            rows.append(dict(case=label, kind="phantom", setting=name, normal_mean_deg=float(np.nanmean(ang)),
                             pos_mean_vox=float(pos.mean())))
            print(f"{label:24s} {name:10s} normal {np.nanmean(ang):.4f} deg  position {pos.mean():.4f} vox",
                  flush=True)
    thin = Volume(ph.thin_structures(noise=0.05, seed=3), np.eye(4))
    cases = [("thin tubes and sheets + 5% noise", thin, 0.5)]
    for label, rel in SCANS.items():
        path = DATA / "scans" / rel
        if path.exists():
            vol = read_volume(path)
            cases.append((label, vol, scan.otsu_threshold(vol.data)))
    for label, vol, iso in cases:
        for name, s in SETTINGS.items():
            g = convert(vol, iso, s)
            if g is None:  # nothing left: every raw component is lost
                _, _, size = ph.raw_surface(vol, iso)
                big = int((size > 2.0).sum())
                fid = dict(median=np.nan, p95=np.nan, max=np.nan, lost=big, components=big)
                rough = np.nan
            else:
                fid = ph.fidelity(g, vol, iso)
                rough = roughness(g, vol, iso)
            extra = {k: g.metadata[k] for k in ("blend_lo_voxels", "blend_hi_voxels", "noise",
                                                 "noise_jitter_voxels") if g is not None and k in g.metadata}
            rows.append(dict(case=label, kind="volume", setting=name, iso=float(iso), roughness_deg=rough,
                             **fid, **extra))
            print(f"{label:32s} {name:10s} median {fid['median']:.3f} p95 {fid['p95']:.3f} max {fid['max']:.2f} "
                  f"lost {fid['lost']}/{fid['components']} roughness {rough:.2f} deg", flush=True)
    result = dict(machine=dict(python=platform.python_version(), cpus=os.cpu_count(), load_avg=list(os.getloadavg())),
                  seconds=time.perf_counter() - t0, rows=rows)
    (RESULTS / "scan_fidelity.json").write_text(json.dumps(result, indent=2))
    chart(rows, RESULTS / "scan_fidelity.png")
    print(f"wrote {RESULTS / 'scan_fidelity.json'} and scan_fidelity.png")
    return 0


def chart(rows, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(SETTINGS, ("tab:red", "tab:orange", "tab:blue", "tab:green")))
    vols = [r for r in rows if r["kind"] == "volume"]
    cases = list(dict.fromkeys(r["case"] for r in vols))
    marks = dict(zip(cases, "osD^vP*X"))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    for r in vols:
        for ax, key in ((axes[0], "p95"), (axes[1], "median")):
            ax.scatter(r["roughness_deg"], r[key], color=colours[r["setting"]], marker=marks[r["case"]], s=40)
    for ax, key, goal in ((axes[0], "p95", 0.5), (axes[1], "median", 0.05)):
        ax.set_xlabel("angular roughness on the raw surface (deg, median over edges)")
        ax.set_ylabel(f"{key} |phi| at raw iso-surface (voxels)")
        ax.set_yscale("log")
        ax.axhline(goal, color="k", ls="--", lw=0.8)
    # Phantom normal error (smoothness) against components lost on the thin volume (fidelity).
    for name in SETTINGS:
        noisy = next(r for r in rows if r["case"] == "sphere r16 + 5% noise" and r["setting"] == name)
        clean = next(r for r in rows if r["case"] == "sphere r16" and r["setting"] == name)
        lost = sum(r["lost"] for r in vols if r["setting"] == name)
        axes[2].scatter(noisy["normal_mean_deg"], lost, color=colours[name], s=60, label=f"{name} (5% noise)")
        axes[2].scatter(clean["normal_mean_deg"], lost, color=colours[name], s=60, marker="x")
    axes[2].set_xlabel("mean normal error, sphere r16 (deg; x: no noise, o: 5% noise)")
    axes[2].set_ylabel("raw surface components lost (all volumes)")
    axes[2].axvline(0.3, color="k", ls=":", lw=0.8)
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=k) for k, c in colours.items()]
    handles += [plt.Line2D([], [], color="grey", marker=m, ls="", label=k) for k, m in marks.items()]
    axes[0].legend(handles=handles, fontsize=7)
    fig.suptitle("Scan pre-filter: fidelity to the raw iso-surface vs normal smoothness "
                 "(dashed: acceptance, median 0.05 / p95 0.5 voxel)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
