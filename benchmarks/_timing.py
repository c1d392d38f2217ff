"""Timing helpers shared by the benchmark scripts (run as scripts: this folder is on sys.path)."""

from __future__ import annotations

import time


def best_time(fun, repeat: int = 3) -> float:
    """Return the best wall time (s) of repeat calls of fun()."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fun()
        best = min(best, time.perf_counter() - t0)
    return best


def median_ms(fun, reps: int) -> tuple[float, object]:
    """Return (median wall time in ms of reps calls of fun() after one warm-up call, the last result)."""
    import statistics

    out = fun()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fun()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts), out


def machine_line(script: str) -> str:
    """Return the results header '# SCRIPT  date  node  cores  cpu model' for a benchmark's output."""
    import os
    import platform

    cpu = ""
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"# {script}  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  {os.cpu_count()} cores  {cpu}"
