"""Whole-process timing for the bench scripts: wall and CPU seconds of a child process.

Each run starts the command (no shell) and reaps it with ``os.wait4``, so the CPU
seconds are the kernel's own accounting of the child and everything it waited for
(user + system); wall seconds are a monotonic clock read around it. Figures are the
median of the counted runs, after warm-up runs that are not counted; ``paired`` runs
two commands in turn (A B A B ...) and takes the ratio pair by pair, so a comparison
holds when the machine's speed drifts.
"""

from __future__ import annotations

import os
import shlex
import statistics
import subprocess
import time


def load() -> float:
    """The one-minute load average (a figure taken at load 10 on 2 cores is not a quiet one)."""
    return os.getloadavg()[0]


def run_once(cmd: list[str], *, env: dict | None = None, cwd=None, timeout: float = 900) -> tuple[float, float]:
    """(wall_s, cpu_s) of one run of ``cmd``; raises if it fails or runs past ``timeout``."""
    full_env = None if env is None else {**os.environ, **env}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=full_env, cwd=cwd, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = t0 + timeout
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() > deadline:
            proc.kill()
            os.wait4(proc.pid, 0)
            raise RuntimeError(f"timed out after {timeout} s: {shlex.join(cmd)}")
        time.sleep(0.002)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"exit {proc.returncode}: {shlex.join(cmd)}\n{err[-2000:]}")
    return wall, ru.ru_utime + ru.ru_stime


def time_process(cmd: list[str], *, runs: int = 5, warmup: int = 1, env: dict | None = None, cwd=None,
                 timeout: float = 900) -> dict:
    """Median, min and max whole-process seconds of ``cmd`` over ``runs`` counted runs."""
    l0 = load()
    for _ in range(warmup):
        run_once(cmd, env=env, cwd=cwd, timeout=timeout)
    walls, cpus = zip(*(run_once(cmd, env=env, cwd=cwd, timeout=timeout) for _ in range(runs)))
    return {"wall_s": statistics.median(walls), "wall_min_s": min(walls), "wall_max_s": max(walls),
            "cpu_s": statistics.median(cpus), "runs": runs, "load_before": round(l0, 2),
            "load_after": round(load(), 2), "command": shlex.join(cmd)}


def paired(a: list[str], b: list[str], *, runs: int = 5, warmup: int = 1, env_a: dict | None = None,
           env_b: dict | None = None, timeout: float = 900) -> dict:
    """``a`` and ``b`` in turn; medians of each and of the pair-by-pair ratios a/b."""
    l0 = load()
    for _ in range(warmup):
        run_once(a, env=env_a, timeout=timeout)
        run_once(b, env=env_b, timeout=timeout)
    ra, rb = [], []
    for _ in range(runs):
        ra.append(run_once(a, env=env_a, timeout=timeout))
        rb.append(run_once(b, env=env_b, timeout=timeout))
    med = statistics.median
    return {
        "a": {"wall_s": med(w for w, _ in ra), "cpu_s": med(c for _, c in ra), "command": shlex.join(a)},
        "b": {"wall_s": med(w for w, _ in rb), "cpu_s": med(c for _, c in rb), "command": shlex.join(b)},
        "wall_ratio": med(x[0] / y[0] for x, y in zip(ra, rb)),
        "cpu_ratio": med(x[1] / y[1] for x, y in zip(ra, rb)),
        "runs": runs, "load_before": round(l0, 2), "load_after": round(load(), 2),
    }


def checkouts(repo, baseline=None) -> dict:
    """``{"this": repo, "baseline": baseline}`` (the latter only when given, resolved), the
    checkouts a bench times side by side; raises SystemExit naming one without a
    ``.venv/bin/python``."""
    from pathlib import Path

    out = {"this": Path(repo)}
    if baseline is not None:
        out["baseline"] = Path(baseline).resolve()
    for root in out.values():
        if not (root / ".venv" / "bin" / "python").exists():
            raise SystemExit(f"{root}: no .venv/bin/python")
    return out
