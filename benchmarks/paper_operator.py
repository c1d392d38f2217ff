"""Benchmark the wall operator of the paper's scene at the paper's resolution.

Prints mesh, Ewald set-up, assembly, factor and solve times, the factorisation rate beside
scipy.linalg.lu_factor on the same n in the same run (separate process), and peak memory
relative to one dense operator (8 n^2 bytes).

    .venv/bin/python benchmarks/paper_operator.py            # paper resolution (n ~ 18400)
    .venv/bin/python benchmarks/paper_operator.py --size 3    # quick
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def vm_hwm_bytes() -> int:
    """Return this process's peak resident memory in bytes (VmHWM)."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


SCIPY_CHILD = r"""
import sys, time, json
import numpy as np, scipy.linalg as sl
n = int(sys.argv[1])
a = np.asfortranarray(np.random.default_rng(0).random((n, n)) + n * np.eye(n))
t = time.perf_counter(); sl.lu_factor(a, overwrite_a=True, check_finite=False); dt = time.perf_counter() - t
hwm = [int(l.split()[1]) * 1024 for l in open('/proc/self/status') if l.startswith('VmHWM:')][0]
print(json.dumps({"n": n, "factor_s": dt, "gflops": 2 / 3 * n ** 3 / dt / 1e9, "peak_bytes": hwm}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=float, default=None, help="mesh.size (default: the paper's)")
    ap.add_argument("--tol", type=float, default=1e-6, help="ewald.tol")
    ap.add_argument("--skip-scipy", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args, petsc = ap.parse_known_args()

    from pbem.bem.petsc import init_petsc

    init_petsc(petsc)
    from pbem.bem.solver import solve_scene
    from pbem.presets import PAPER_MESH_SIZE
    from pbem.scene import parse_scene
    from pbem.presets import paper_bodies

    size = args.size or PAPER_MESH_SIZE
    scene = parse_scene({"domain": {"box": [175.0, 50.0, 50.0]}, "ewald": {"tol": args.tol},
                         "mesh": {"size": size}, "bodies": paper_bodies("staggered")})
    t0 = time.perf_counter()
    sol = solve_scene(scene, progress=lambda m: print("  " + m, file=sys.stderr))
    wall = time.perf_counter() - t0
    t = sol.info["timings"]
    n = sol.info["operator"]["n"]
    peak = vm_hwm_bytes()
    dense = 8.0 * n * n
    res = {"date": date.today().isoformat(), "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
           f"{__import__('os').cpu_count()} cores", "mesh_size": size, "ewald_tol": args.tol, "n": n,
           "nodes": sol.mesh.n_nodes, "elements": sol.mesh.n_elements, **t, "wall_s": wall,
           "factor_gflops": 2 / 3 * n ** 3 / t["factor_s"] / 1e9, "peak_bytes": peak,
           "peak_over_dense": peak / dense, "mat_type": sol.info["operator"]["mat_type"],
           "condition_estimate": sol.info["operator"]["condition_estimate"],
           "drag_row1_1": sol.forces[0].tolist()}
    if not args.skip_scipy:
        out = subprocess.run([sys.executable, "-c", SCIPY_CHILD, str(n)], capture_output=True,
                             text=True, check=True).stdout
        sc = json.loads(out)
        res["scipy_factor_s"] = sc["factor_s"]
        res["scipy_gflops"] = sc["gflops"]
        res["petsc_over_scipy_rate"] = res["factor_gflops"] / sc["gflops"]
    print(f"date {res['date']}, machine {res['machine']}")
    print(f"mesh.size {size}: {res['nodes']} nodes, {res['elements']} triangles, n = {n}")
    for k in ("mesh_s", "green_s", "assemble_s", "factor_s", "solve_s", "total_s"):
        print(f"  {k:<11} {t.get(k, float('nan')):9.2f} s")
    print(f"  factor rate {res['factor_gflops']:.1f} GF/s ({res['mat_type']})", end="")
    if "scipy_gflops" in res:
        print(f"; scipy.linalg.lu_factor same n: {res['scipy_factor_s']:.2f} s, "
              f"{res['scipy_gflops']:.1f} GF/s; ratio PETSc/scipy {res['petsc_over_scipy_rate']:.2f}")
    else:
        print()
    print(f"  assembly / factor time: {t['assemble_s'] / t['factor_s']:.2f}")
    print(f"  peak memory {peak / 1e9:.2f} GB = {res['peak_over_dense']:.2f} x one dense operator "
          f"({dense / 1e9:.2f} GB)")
    print(f"  condition estimate {res['condition_estimate']:.3g}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
