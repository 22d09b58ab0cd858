"""Scan to level set: accuracy on phantoms and speed on engine.nii.gz, against peers.

Methods compared in one run:

* ``distmap reinit`` -- :func:`distmap.converters.scan.scan_to_sdf` (default method)
* ``distmap mc`` -- ``method="mc"``: marching cubes, then exact distances to its
  triangles through the mesh converter (the patent's first route)
* ``distmap edt`` -- the same call with ``method="edt"`` (scipy EDT of the mask)
* ``edt.sdf`` -- seung-lab's ``edt`` package, signed EDT of the thresholded mask
* ``scikit-fmm`` -- ``skfmm.distance`` (second-order fast marching) of ``density - iso``

The last two are optional (``pip install edt scikit-fmm``); when missing the script
says so and records ``"missing"``. Every result is sampled through
:class:`distmap.formats.grid.Grid` the same way: position error ``|phi(p)|`` in
voxels and the angle of ``Grid.normal(p)`` (central differences of trilinear
samples) against the analytic normal, at 3000 random points ``p`` of the true
surface.

Run: ``.venv/bin/python bench/bench_scan.py`` (about a minute). Writes
``bench/results/bench_scan.json`` and ``bench/results/bench_scan.png``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DATA = REPO.parent / "shared" / "data"

_spec = importlib.util.spec_from_file_location("scan_phantoms", REPO / "tests/test_converters/scan_phantoms.py")
ph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ph)

from distmap.converters import scan  # noqa: E402
from distmap.formats.grid import Grid  # noqa: E402
from distmap.formats.transform import Transform  # noqa: E402
from distmap.formats.volumes import Volume, read_volume  # noqa: E402


def _optional(name):
    try:
        return __import__(name)
    except ImportError:
        return None


EDT = _optional("edt")
SKFMM = _optional("skfmm")


# -- peers, all returning a Grid on the volume's own (uniform) grid -----------------------------
def _dense_grid(phi, vol: Volume, hw=3.0):
    h = float(vol.spacing.min())
    return Grid.from_dense(phi.astype(np.float32), transform=Transform(vol.affine), background=hw * h)


def run_edt_sdf(vol, iso):
    mask = np.asarray(vol.data) > iso
    s = EDT.sdf(mask, anisotropy=tuple(float(x) for x in vol.spacing), parallel=2)
    half = 0.5 * float(vol.spacing.min())
    return -(s - np.sign(s) * half)  # edt.sdf is positive inside, 1 voxel at the boundary voxel


def run_skfmm(vol, iso, hw=3.0):
    phi0 = iso - np.asarray(vol.data, dtype=np.float64)  # negative inside
    h = float(vol.spacing.min())
    d = SKFMM.distance(phi0, dx=tuple(float(x) for x in vol.spacing), order=2, narrow=(hw + 1) * h)
    return np.ma.filled(d, np.where(phi0 < 0, -hw * h, hw * h)) if np.ma.isMaskedArray(d) else d


def methods():
    out = {
        "distmap reinit": lambda vol, iso: scan.scan_to_sdf(vol, iso=iso, keep_density=False)["surface"],
        "distmap mc": lambda vol, iso: scan.scan_to_sdf(vol, iso=iso, method="mc", keep_density=False)["surface"],
        "distmap edt": lambda vol, iso: scan.scan_to_sdf(vol, iso=iso, method="edt", keep_density=False)["surface"],
    }
    if EDT is not None:
        out["edt.sdf"] = lambda vol, iso: _dense_grid(run_edt_sdf(vol, iso), vol)
    if SKFMM is not None:
        out["scikit-fmm"] = lambda vol, iso: _dense_grid(run_skfmm(vol, iso), vol)
    return out


# -- phantoms ------------------------------------------------------------------------------------
def phantoms():
    rng = np.random.default_rng(0)
    eye = np.eye(4)
    c = np.array([24.3, 23.7, 24.1])
    sphere = ph.ellipsoid_density((48, 48, 48), eye, c, (16, 16, 16))
    yield "sphere r16", Volume(sphere, eye), ph.ellipsoid_truth(c, (16, 16, 16), 3000)
    noisy = sphere + rng.normal(0, 0.05, sphere.shape)
    yield "sphere r16 + 5% noise", Volume(noisy, eye), ph.ellipsoid_truth(c, (16, 16, 16), 3000)
    ce = np.array([24.1, 23.8, 20.2])
    ell = ph.ellipsoid_density((48, 48, 40), eye, ce, (18, 12, 9))
    yield "ellipsoid 18x12x9", Volume(ell, eye), ph.ellipsoid_truth(ce, (18, 12, 9), 3000)
    ct = (23.6, 23.4, 11.7)
    tor = ph.torus_density((48, 48, 24), eye, ct, 14.0, 6.0)
    yield "torus 14/6", Volume(tor, eye), ph.torus_truth(ct, 14.0, 6.0, 3000)
    an = eye.copy()
    an[:3, :3] = np.diag([1.0, 1.0, 2.0])
    ca = np.array([24.2, 23.9, 24.1])
    ani = ph.ellipsoid_density((48, 48, 26), an, ca, (16, 16, 16))
    yield "sphere r16, 1x1x2 mm voxels", Volume(ani, an), ph.ellipsoid_truth(ca, (16, 16, 16), 3000)


def accuracy():
    rows = []
    for name, vol, (pts, nrm) in phantoms():
        for mname, fn in methods().items():
            g = fn(vol, 0.5)
            pos, ang = ph.surface_errors(g, pts, nrm)
            rows.append(dict(phantom=name, method=mname, pos_mean_vox=float(pos.mean()),
                             pos_max_vox=float(pos.max()), normal_mean_deg=float(np.nanmean(ang)),
                             normal_max_deg=float(np.nanmax(ang))))
            print(f"  {name:30s} {mname:15s} position {pos.mean():.4f} (max {pos.max():.3f}) vox   "
                  f"normal {np.nanmean(ang):6.3f} (max {np.nanmax(ang):6.2f}) deg")
    return rows


# -- speed and memory on engine.nii.gz -----------------------------------------------------------
_CHILD = r"""
import json, os, sys, threading, time
import numpy as np
sys.path.insert(0, {bench!r})
import bench_scan as b
from distmap.formats.volumes import read_volume, Volume
t = time.perf_counter(); c = time.process_time()
vol = read_volume({path!r})
read_wall, read_cpu = time.perf_counter() - t, time.process_time() - c
iso = {iso!r}
fn = b.methods()[{name!r}]
fn(Volume(np.asarray(vol.data[96:160, 96:160, 32:96]), vol.affine), iso)  # compile / warm
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * page
peak = [rss()]
base = peak[0]
done = threading.Event()
def poll():
    while not done.is_set():
        peak[0] = max(peak[0], rss())
        time.sleep(0.002)
th = threading.Thread(target=poll, daemon=True)
th.start()
t = time.perf_counter(); c = time.process_time()
g = fn(vol, iso)
wall = time.perf_counter() - t; cpu = time.process_time() - c
done.set(); th.join()
print(json.dumps(dict(wall_s=wall, cpu_s=cpu, extra_peak_mib=(max(peak[0], rss()) - base) / 2**20,
                      active=int(g.active_voxels), read_wall_s=read_wall, read_cpu_s=read_cpu,
                      load_avg_1min=os.getloadavg()[0])))
"""


def speed(path: Path, iso: float):
    vol = read_volume(path)
    rows = []
    for name in methods():
        code = _CHILD.format(bench=str(REPO / "bench"), path=str(path), iso=iso, name=name)
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
        if r.returncode != 0:
            print(f"  {name}: failed\n{r.stderr[-2000:]}")
            rows.append(dict(method=name, error=r.stderr[-500:]))
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        d.update(method=name, input_mib=vol.data.nbytes / 2**20)
        rows.append(d)
        print(f"  {name:15s} wall {d['wall_s']:6.2f} s  cpu {d['cpu_s']:6.2f} s  extra peak "
              f"{d['extra_peak_mib']:7.1f} MiB ({d['extra_peak_mib'] / d['input_mib']:.1f}x input)  "
              f"active {d['active']}  (read {d['read_wall_s']:.2f} s; load {d['load_avg_1min']:.1f})")
    return rows


def chart(rows, out: Path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: no chart")
        return
    phs = list(dict.fromkeys(r["phantom"] for r in rows))
    ms = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    w = 0.8 / len(ms)
    for k, key, label in ((0, "normal_mean_deg", "mean normal error (deg, log)"),
                          (1, "pos_mean_vox", "mean zero-set position error (voxels, log)")):
        ax = axes[k]
        for j, m in enumerate(ms):
            vals = [next((r[key] for r in rows if r["phantom"] == p and r["method"] == m), np.nan) for p in phs]
            ax.bar(np.arange(len(phs)) + j * w, vals, w, label=m)
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(phs)) + 0.4 - w / 2)
        ax.set_xticklabels(phs, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.axhline(0.3 if k == 0 else 0.1, color="k", ls="--", lw=0.8)
    axes[0].legend(fontsize=8)
    fig.suptitle("Partial-volume phantoms: level-set accuracy (dashed: goals 0.3 deg, 0.1 voxel)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> int:
    RESULTS.mkdir(parents=True, exist_ok=True)
    for name, mod in (("edt", EDT), ("scikit-fmm", SKFMM)):
        if mod is None:
            print(f"NOTE: {name} is not installed; its rows are missing (pip install {name})")
    print("accuracy (noiseless phantoms unless stated, iso 0.5):")
    acc = accuracy()
    found = sorted((DATA / "scans").glob("**/engine.nii.gz"))
    engine = found[0] if found else DATA / "scans/engine.nii.gz"
    spd = []
    load_before = list(os.getloadavg())
    if engine.exists():
        iso = scan.otsu_threshold(read_volume(engine).data)
        print(f"speed on {engine.name} (iso {iso:g}, Otsu), 2 cores, numba compiled beforehand:")
        spd = speed(engine, iso)
        ours = next((r for r in spd if r["method"] == "distmap reinit" and "wall_s" in r), None)
        if ours:
            for r in spd:
                if "wall_s" in r and r is not ours:
                    print(f"  ratio distmap reinit / {r['method']}: {ours['wall_s'] / r['wall_s']:.2f}x wall")
    else:
        print(f"{engine} not found: no speed run")
    ref = {r["method"]: r for r in acc if r["phantom"] == "sphere r16"}
    if "distmap reinit" in ref:
        for m, r in ref.items():
            if m != "distmap reinit":
                print(f"  sphere r16 normal error {m} / distmap reinit: "
                      f"{r['normal_mean_deg'] / ref['distmap reinit']['normal_mean_deg']:.1f}x")
    result = dict(
        machine=dict(python=platform.python_version(), cpus=os.cpu_count(),
                     numba_threads=int(os.environ.get("NUMBA_NUM_THREADS", os.cpu_count())),
                     load_avg_before_speed=load_before, load_avg=list(os.getloadavg())),
        peers=dict(edt="installed" if EDT else "missing", scikit_fmm="installed" if SKFMM else "missing"),
        accuracy=acc, speed=spd,
    )
    (RESULTS / "bench_scan.json").write_text(json.dumps(result, indent=2))
    chart(acc, RESULTS / "bench_scan.png")
    print(f"wrote {RESULTS / 'bench_scan.json'} and bench_scan.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
