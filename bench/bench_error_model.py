"""Measure the normal-error model ``theta = c (h kappa)^2`` behind ``--max-normal-error``.

Phantoms (:func:`distmap.render.evaluate.make_phantom`): spheres and randomly rotated
tori (tube radius r, ring radius 2.5 r) with curvature radii of 4 to 24 voxels and
random sub-voxel centres, sampled as exact distance maps. For each estimator (CD2, CD4,
cubic B-spline) and statistic (mean, p99, max over 20 000 area-uniform samples) the
coefficient ``c = theta / (h kappa)^2`` is computed per phantom; the largest over
shapes and sizes is the model's constant (``distmap.render.error_model.ERROR_MODEL``
holds them rounded up). Results go to ``bench/results/error_model.json`` and a log-log
chart ``bench/results/error_model.png``; the printed table compares the measured
constants with the module's and with the issue's ``theta_max ~= 0.3 (h kappa)^2``.

Run: ``.venv/bin/python bench/bench_error_model.py [--seeds 2]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from distmap.render.error_model import ERROR_MODEL, Statistic
from distmap.render.evaluate import evaluate, make_phantom
from distmap.render.normals import Estimator

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
RADII = (4, 6, 8, 12, 16, 24)
ESTIMATORS = ("cd2", "cd4", "bspline")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    for kind in ("sphere", "torus"):
        for r in RADII:
            for seed in range(args.seeds):
                grid, truth = make_phantom(kind, radius_voxels=r, seed=seed)
                res = evaluate(grid, truth, estimators=ESTIMATORS, samples=args.samples, seed=seed,
                               eikonal_samples=100, sign_samples=100)
                hk = grid.voxel_size * truth.max_curvature
                for e in ESTIMATORS:
                    v = np.radians(res.normal_errors[e][np.isfinite(res.normal_errors[e])])
                    stats = {"mean": v.mean(), "p99": np.percentile(v, 99), "max": v.max()}
                    rows.append({"shape": kind, "radius_voxels": r, "seed": seed, "estimator": e, "h_kappa": hk,
                                 **{f"{k}_rad": float(x) for k, x in stats.items()},
                                 **{f"c_{k}": float(x / hk**2) for k, x in stats.items()}})
    measured = {e: {s: max(r[f"c_{s}"] for r in rows if r["estimator"] == e) for s in ("mean", "p99", "max")}
                for e in ESTIMATORS}
    out = {"benchmark": "error_model", "machine": platform.platform(), "cpus": os.cpu_count(),
           "python": sys.version.split()[0], "samples": args.samples, "seeds": args.seeds,
           "model": "theta = c (h kappa)^2 radians", "measured_c": measured,
           "module_c": {e.value: {s.value: c for s, c in d.items()} for e, d in ERROR_MODEL.items()},
           "issue_c_max_cd2": 0.3, "results": rows}
    (RESULTS / "error_model.json").write_text(json.dumps(out, indent=2), encoding="utf-8")
    chart(rows, RESULTS / "error_model.png")
    print("c in theta = c (h kappa)^2 (radians): measured max over shapes and sizes / module constant")
    for e in ESTIMATORS:
        cells = []
        for s in ("mean", "p99", "max"):
            mod = ERROR_MODEL[Estimator(e)][Statistic(s)]
            cells.append(f"{s} {measured[e][s]:.3f} / {mod:.3f} (ratio {measured[e][s] / mod:.2f})")
        print(f"  {e:8s} " + "   ".join(cells))
    print(f"  the issue's CD2 max: 0.3; measured {measured['cd2']['max']:.3f} "
          f"(ratio {measured['cd2']['max'] / 0.3:.2f})")
    print(f"wrote {RESULTS / 'error_model.json'} and {RESULTS / 'error_model.png'}")
    return 0


def chart(rows, path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ESTIMATORS), figsize=(14, 4.2), sharey=True)
    for ax, e in zip(axes, ESTIMATORS):
        for kind, mk in (("sphere", "o"), ("torus", "s")):
            sel = [r for r in rows if r["estimator"] == e and r["shape"] == kind]
            hk = np.array([r["h_kappa"] for r in sel])
            for s, col in (("mean", "C0"), ("max", "C3")):
                ax.loglog(hk, np.degrees([r[f"{s}_rad"] for r in sel]), mk, color=col, alpha=0.7,
                          label=f"{kind} {s}")
        x = np.geomspace(0.03, 0.3, 20)
        for s, col in (("mean", "C0"), ("max", "C3")):
            ax.loglog(x, np.degrees(ERROR_MODEL[Estimator(e)][Statistic(s)] * x**2), "-", color=col,
                      label=f"model {s}")
        ax.set_title(e)
        ax.set_xticks([0.05, 0.1, 0.2], ["0.05", "0.1", "0.2"])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("h kappa (voxel size x curvature)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("angular normal error (degrees)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Normal error of exact distance maps against h kappa, and the model theta = c (h kappa)^2")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
