"""Fuzz summary: mutated real files through every reader, outcomes and peak memory.

Makes ``--cases`` seeded cases (``tests/fuzz_readers.py``: truncations, header and
payload byte flips, huge header claims) over every reader, runs them in a worker under
a 3 GiB address-space limit, and writes ``bench/results/fuzz.json`` (every case) and
``bench/results/fuzz.md`` (per reader and mutation: cases, successes, refusals
(exit 2), findings, peak added resident memory, slowest case) and a chart
``bench/results/fuzz.png``.

Run: ``.venv/bin/python bench/bench_fuzz.py [--cases 400] [--seed 18]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import fuzz_readers as F  # noqa: E402


def _suffix(path: str) -> str:
    name = Path(path).name.lower()
    if Path(path).is_dir() or "." not in name:
        return "dicom folder"
    return ".nii.gz" if name.endswith(".nii.gz") else Path(name).suffix


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=400)
    ap.add_argument("--seed", type=int, default=18)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="distmap-fuzz-"))
    try:
        cases = F.make_cases(args.seed, args.cases, work)
        results = F.run_cases(cases)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for r in results:
        r["format"] = _suffix(r["source"])
    bad = F.findings(results)
    rows = defaultdict(lambda: {"cases": 0, "ok": 0, "refused": 0, "findings": 0, "peak_mib": 0.0, "max_s": 0.0})
    for r in results:
        for key in (r["format"], f"mutation: {r['mutation']}", "all"):
            row = rows[key]
            row["cases"] += 1
            row["ok"] += r["outcome"] == "ok"
            row["refused"] += r["outcome"] == "refused"
            row["findings"] += r in bad
            row["peak_mib"] = max(row["peak_mib"], (r.get("peak_rss_added") or 0) / 2**20)
            row["max_s"] = max(row["max_s"], r.get("seconds") or 0.0)
    load = os.getloadavg()
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"seed": args.seed, "cases": len(results), "findings": len(bad), "load_avg": load,
               "rss_limit_bytes": F.RSS_LIMIT, "address_space_limit_bytes": F.AS_LIMIT, "table": rows,
               "results": results}
    (args.out / "fuzz.json").write_text(json.dumps(summary, indent=1, default=str))
    lines = [f"# Reader fuzzing (seed {args.seed}, {len(results)} mutated files)", "",
             f"Load average while running: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 shared cores). "
             f"Worker address space capped at {F.AS_LIMIT >> 30} GiB; a finding is a traceback, exit 1, hang, "
             f"crash or more than {F.RSS_LIMIT >> 30} GiB of added resident memory.", "",
             "| input / mutation | cases | read ok | refused (exit 2) | findings | peak added RSS (MiB) | slowest (s) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for key in sorted(rows, key=lambda k: (k == "all", k.startswith("mutation"), k)):
        r = rows[key]
        lines.append(f"| {key} | {r['cases']} | {r['ok']} | {r['refused']} | {r['findings']} | "
                     f"{r['peak_mib']:.1f} | {r['max_s']:.2f} |")
    if bad:
        lines += ["", "## Findings", ""] + [f"- case {r['id']} ({r['mutation']}, {r['file']}): {r['outcome']}"
                                            for r in bad]
    (args.out / "fuzz.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        keys = sorted(k for k in rows if not k.startswith("mutation") and k != "all")
        fig, ax = plt.subplots(figsize=(9, 4))
        ok = [rows[k]["ok"] for k in keys]
        ref = [rows[k]["refused"] for k in keys]
        fnd = [rows[k]["findings"] for k in keys]
        ax.bar(keys, ok, label="read ok")
        ax.bar(keys, ref, bottom=ok, label="refused (exit 2)")
        ax.bar(keys, fnd, bottom=[a + b for a, b in zip(ok, ref)], label="findings", color="red")
        ax.set_ylabel("mutated files")
        ax.set_title(f"reader fuzzing, seed {args.seed}: {len(results)} files, {len(bad)} findings")
        ax.legend()
        plt.setp(ax.get_xticklabels(), rotation=45, ha="right")
        fig.tight_layout()
        fig.savefig(args.out / "fuzz.png", dpi=100)
    except ImportError:
        pass
    print((args.out / "fuzz.md").read_text())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
