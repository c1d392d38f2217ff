"""Dense LU of the wall operator: PETSc (WallOperator) against scipy.linalg.lu_factor.

Usage: .venv/bin/python benchmarks/factor.py [--n 18396] [--skip scipy,assemble]

Each measurement runs in its own subprocess so that peak memory (VmHWM) is its own:
  assemble  WallOperator.assemble() with a cheap synthetic fill_rows
  petsc     assemble + factor (PETSc dense LU, in place) + one solve, checked against x_true
  scipy     the same matrix filled in Fortran order, lu_factor(overwrite_a) + lu_solve
Rates use 2/3 n^3 flops. Memory is reported against one dense operator, 8 n^2 bytes.
Targets (issue): PETSc factor time within 10% of LAPACK's; peak < 1.5x one operator.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CHUNK_ROWS = 1024  # rows per fill call in the scipy worker and the rhs pass


def vm(key: str) -> float:
    """Return a /proc/self/status memory field in bytes (VmHWM: peak resident set)."""
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return float(line.split()[1]) * 1024.0
    return float("nan")


def threads() -> int:
    """Return the number of threads of this process (OpenBLAS adds its pool)."""
    for line in open("/proc/self/status"):
        if line.startswith("Threads:"):
            return int(line.split()[1])
    return -1


def cheap_rows(n: int):
    """Return fill(r0, r1, out) writing rows r0..r1-1 of A_ij = 1/(1 + 50|p_i - p_j|) + n delta_ij."""
    p = np.linspace(0.0, 1.0, n)

    def fill(r0: int, r1: int, out: np.ndarray) -> None:
        np.subtract.outer(p[r0:r1], p, out=out)
        np.abs(out, out=out)
        out *= 50.0
        out += 1.0
        np.reciprocal(out, out=out)
        out[np.arange(r1 - r0), np.arange(r0, r1)] += n  # diagonally dominant: tame pivots

    return fill


def rhs_for(n: int, fill, x_true: np.ndarray) -> np.ndarray:
    """Return A x_true (n,) computed chunk by chunk (no second operator in memory)."""
    b = np.empty(n)
    buf = np.empty((CHUNK_ROWS, n))
    for r0 in range(0, n, CHUNK_ROWS):
        r1 = min(r0 + CHUNK_ROWS, n)
        fill(r0, r1, buf[:r1 - r0])
        b[r0:r1] = buf[:r1 - r0] @ x_true
    return b


def worker(kind: str, n: int) -> dict:
    """Run one measurement in this process; return its numbers."""
    assert n % 3 == 0, "n = 3 N_nodes"
    op_bytes = 8.0 * n * n
    fill = cheap_rows(n)
    x_true = np.sin(np.arange(n) * 0.01)
    out: dict = {"kind": kind, "n": n}
    if kind in ("assemble", "petsc"):
        from pbem.bem.petsc import WallOperator, petsc_module

        petsc_module()  # load and initialise PETSc (and MPI) before taking the baseline
        out["openblas_coretype"] = os.environ.get("OPENBLAS_CORETYPE", "auto")
        b = rhs_for(n, fill, x_true) if kind == "petsc" else None
        base = vm("VmRSS")
        op = WallOperator(n // 3, lambda i0, i1, o: fill(3 * i0, 3 * i1, o))
        try:
            op.assemble()
            out["assemble_s"] = op.timings["assemble_s"]
            out["peak_after_assemble_x"] = vm("VmHWM") / op_bytes
            out["mat_type"] = op.mat_type
            if kind == "petsc":
                op.factor()
                out["factor_s"] = op.timings["factor_s"]
                out["solver"] = op.ksp.getPC().getFactorSolverType()
                x = op.solve(b)
                out["solve_s"] = op.timings["solve_s"]
                out["rel_err"] = float(np.linalg.norm(x - x_true) / np.linalg.norm(x_true))
                t0 = time.perf_counter()
                op.solve(b)
                out["solve2_s"] = time.perf_counter() - t0
            out["threads"] = threads()
        finally:
            op.destroy()
    elif kind == "scipy":
        import scipy
        import scipy.linalg as sl

        b = rhs_for(n, fill, x_true)
        base = vm("VmRSS")
        t0 = time.perf_counter()
        a = np.empty((n, n), order="F")  # LAPACK's layout: lu_factor works in place
        for r0 in range(0, n, CHUNK_ROWS):
            r1 = min(r0 + CHUNK_ROWS, n)
            fill(r0, r1, a[r0:r1])
        out["assemble_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        lu, piv = sl.lu_factor(a, overwrite_a=True, check_finite=False)
        out["factor_s"] = time.perf_counter() - t0
        out["overwrote"] = bool(np.shares_memory(lu, a))
        t0 = time.perf_counter()
        x = sl.lu_solve((lu, piv), b, check_finite=False)
        out["solve_s"] = time.perf_counter() - t0
        out["rel_err"] = float(np.linalg.norm(x - x_true) / np.linalg.norm(x_true))
        out["threads"] = threads()
        out["scipy"] = scipy.__version__
    else:
        raise ValueError(kind)
    out["peak_x"] = vm("VmHWM") / op_bytes
    out["peak_above_start_x"] = (vm("VmHWM") - base) / op_bytes
    if "factor_s" in out:
        out["gflops"] = 2.0 / 3.0 * n**3 / out["factor_s"] / 1e9
    return out


def blas_report() -> list[str]:
    """Return lines on which BLAS/LAPACK PETSc and scipy use, and thread settings."""
    lines = []
    libs = sorted(Path("/usr/lib/x86_64-linux-gnu").glob("libpetsc_real.so.3*"))
    lib = libs[-1] if libs else None
    if lib is not None:
        ldd = subprocess.run(["ldd", str(lib)], capture_output=True, text=True).stdout
        for ln in ldd.splitlines():
            if any(k in ln for k in ("blas", "lapack", "scalapack")):
                name, _, path = ln.strip().partition(" => ")
                real = os.path.realpath(path.split(" (")[0]) if path else ""
                lines.append(f"  petsc links {name} -> {real}")
    for alt in ("libblas.so.3-x86_64-linux-gnu", "liblapack.so.3-x86_64-linux-gnu"):
        q = subprocess.run(["update-alternatives", "--query", alt], capture_output=True, text=True)
        val = [ln.split(": ", 1)[1] for ln in q.stdout.splitlines() if ln.startswith("Value:")]
        lines.append(f"  update-alternatives {alt}: {val[0] if val else '?'}")
    try:
        import scipy

        cfg = scipy.show_config(mode="dicts")["Build Dependencies"]["lapack"]
        lines.append(f"  scipy {scipy.__version__} lapack: {cfg.get('name')} {cfg.get('version')}")
    except Exception as err:  # show_config layout differs across scipy versions
        lines.append(f"  scipy lapack: unknown ({err})")
    lines.append(f"  cores {os.cpu_count()}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
                 f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load {os.getloadavg()[0]:.2f}")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=18396, help="matrix size (3 x nodes; paper: 3*6132)")
    ap.add_argument("--skip", default="", help="comma list of measurements to skip")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.n)))
        return 0
    n = args.n
    print(f"dense LU benchmark, n = {n}: one operator = {8 * n * n / 1e9:.2f} GB, "
          f"2/3 n^3 = {2 / 3 * n**3 / 1e9:.0f} GF")
    print("\n".join(blas_report()))
    results = {}
    for kind in ("assemble", "petsc", "scipy"):
        if kind in args.skip.split(","):
            continue
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
        proc = subprocess.run([sys.executable, __file__, "--worker", kind, "--n", str(n)],
                              capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            print(f"{kind}: FAILED\n{proc.stderr}")
            continue
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        results[kind] = res
        keys = [k for k in res if k not in ("kind", "n")]
        print(f"{kind:9s} " + "  ".join(
            f"{k}={res[k]:.4g}" if isinstance(res[k], float) else f"{k}={res[k]}" for k in keys))
    if "petsc" in results and "scipy" in results:
        ratio = results["petsc"]["factor_s"] / results["scipy"]["factor_s"]
        print(f"PETSc/scipy factor time {ratio:.3f} (target <= 1.10): "
              f"{'OK' if ratio <= 1.10 else 'MISSED'}")
    for kind in ("assemble", "petsc"):
        if kind in results:
            pk = results[kind]["peak_x"]
            print(f"{kind} peak {pk:.3f}x one operator (target < 1.5): {'OK' if pk < 1.5 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
