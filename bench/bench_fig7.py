"""Fig. 7 of the patent in numbers: normal error of distance maps against sampled density.

Spheres of radius R = 4, 8, 16 and 32 voxels with random sub-voxel centres (``--seeds``
per radius) are sampled four ways (:func:`distmap.render.evaluate.make_phantom`):

* ``distance``: the exact signed distance, a 3-voxel narrow band (Fig. 7(d));
* ``binary``: 1 inside, 0 outside at voxel centres (Fig. 7(c));
* ``gaussian``: the binary field filtered with a Gaussian of sigma = 1 voxel (Wang and
  Kaufman's pre-filtering);
* ``density``: a smooth, band-limited density ``erfc(d / (sqrt 2 sigma)) / 2``.

Each is evaluated with every estimator (CD2 = the patent's central differences, CD4,
cubic B-spline derivative, Sobel, Gaussian derivative sigma = 1) at ``--samples``
area-uniform points on the true sphere. Results go to ``bench/results/fig7.json``
(means, p99 and max per radius, field and estimator, plus the log-log slope of mean
error against R) and a log-log chart ``bench/results/fig7.png``. The issue's numpy
figures are printed beside ours for comparison.

Run: ``.venv/bin/python bench/bench_fig7.py [--seeds 5] [--samples 20000]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from distmap.render.evaluate import evaluate, make_phantom

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
RADII = (4, 8, 16, 32)
FIELDS = ("distance", "binary", "gaussian", "density")
ESTIMATORS = ("cd2", "cd4", "bspline", "sobel", "gaussian")
#: The issue's numpy figures (mean degrees), for orientation.
ISSUE = {("distance", "cd2"): {4: 0.33, 8: 0.087, 16: 0.022, 32: 0.006},
         ("binary", "cd2"): "11-12 at every R", ("gaussian", "cd2"): "about 3"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for field in FIELDS:
        for r in RADII:
            per_seed = {e: [] for e in ESTIMATORS}
            for seed in range(args.seeds):
                grid, truth = make_phantom("sphere", radius_voxels=r, field=field, seed=seed)
                res = evaluate(grid, truth, estimators=ESTIMATORS, samples=args.samples, seed=seed,
                               eikonal_samples=1000, sign_samples=1000)
                for e in ESTIMATORS:
                    per_seed[e].append(res.normal_errors[e])
            for e in ESTIMATORS:
                v = np.concatenate(per_seed[e])
                v = v[np.isfinite(v)]
                rows.append({"field": field, "radius_voxels": r, "estimator": e, "samples": int(v.size),
                             "mean_deg": float(v.mean()), "p99_deg": float(np.percentile(v, 99)),
                             "max_deg": float(v.max()),
                             "seed_means_deg": [float(np.nanmean(x)) for x in per_seed[e]]})
        print(f"{field}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    slopes = {}
    for field in FIELDS:
        for e in ESTIMATORS:
            pts = [(r["radius_voxels"], r["mean_deg"]) for r in rows if r["field"] == field and r["estimator"] == e]
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            slopes[f"{field}/{e}"] = float(np.polyfit(x, y, 1)[0])
    out = {"benchmark": "fig7", "machine": platform.platform(), "cpus": os.cpu_count(),
           "python": sys.version.split()[0], "seeds": args.seeds, "samples_per_seed": args.samples,
           "results": rows, "loglog_slope_mean_vs_radius": slopes,
           "issue_numpy_figures": {f"{k[0]}/{k[1]}": v for k, v in ISSUE.items()}}
    (RESULTS / "fig7.json").write_text(json.dumps(out, indent=2), encoding="utf-8")
    chart(rows, RESULTS / "fig7.png")

    def mean(field, e, r):
        return next(x["mean_deg"] for x in rows if x["field"] == field and x["estimator"] == e
                    and x["radius_voxels"] == r)

    print("\nmean normal error (degrees)      R=" + "  ".join(f"{r:>8d}" for r in RADII) + "   slope")
    for field in FIELDS:
        for e in ESTIMATORS:
            print(f"  {field:9s} {e:8s}            " + "  ".join(f"{mean(field, e, r):8.4f}" for r in RADII)
                  + f"   {slopes[f'{field}/{e}']:+.2f}")
    want = ISSUE[("distance", "cd2")]
    print("\ndistance/cd2 against the issue's numpy figures (ours / issue):",
          ", ".join(f"R={r}: {mean('distance', 'cd2', r) / want[r]:.2f}" for r in RADII))
    print("binary/cd2 against 'distance/cd2' (how much worse the binary field is):",
          ", ".join(f"R={r}: {mean('binary', 'cd2', r) / mean('distance', 'cd2', r):.0f}x" for r in RADII))
    print(f"wrote {RESULTS / 'fig7.json'} and {RESULTS / 'fig7.png'}")
    return 0


def chart(rows, path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(FIELDS), figsize=(16, 4.2), sharey=True)
    for ax, field in zip(axes, FIELDS):
        for e in ESTIMATORS:
            pts = sorted((r["radius_voxels"], r["mean_deg"]) for r in rows if r["field"] == field and r["estimator"] == e)
            ax.loglog([p[0] for p in pts], [p[1] for p in pts], "o-", label=e)
        if field == "distance":
            rr = np.array(RADII, float)
            ax.loglog(rr, 0.33 * (4 / rr) ** 2, "k:", label="0.33 (4/R)^2")
        ax.set_title(f"{field} field")
        ax.set_xlabel("sphere radius (voxels)")
        ax.set_xticks(RADII, [str(r) for r in RADII])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("mean angular normal error (degrees)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 7 in numbers: distance maps against sampled binary and density fields")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
