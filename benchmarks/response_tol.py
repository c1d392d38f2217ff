"""Error against run time of quadrature.response_sum_tol (the walls' response to the cells).

Usage: .venv/bin/python benchmarks/response_tol.py [--variant full|coarse] [--cells 2000]
                                                   [--bonded 0.2] [--tols 1e-6,1e-5,1e-4,1e-3,1e-2]

One coupled stage (cells.flow.CoupledFlow.velocity: the bonded cells' Stokeslets at the wall
nodes, one LU solve, the wall flow at every mobile cell) on the dynamics_step.py layout
(100 wall cells, a fraction --bonded in streamers, the rest free), with bond forces of that
layout scaled to |F| ~ 10 (the paper run's bonded cells carry 1-30). For each tolerance of the
two response sums (cells -> nodes, and the response traction's far field at the cells) the
stage time and the velocity error against the smallest tolerance, in units of max|v| and of
max|v_c| (the part of v due to the cells' forces: v minus the same stage with no force). The
base flow keeps wall_sum_tol, the cell-cell sum ewald.tol. The LU solve is timed in the same
run (the machine is noisy: read the ratios).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="full", choices=["full", "coarse"])
    ap.add_argument("--cells", type=int, default=2000)
    ap.add_argument("--bonded", type=float, default=0.2)
    ap.add_argument("--tols", default="1e-6,1e-5,1e-4,1e-3,1e-2")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()

    from dynamics_step import paper_scene, place_cells

    from pbem.cells import model as C
    from pbem.bem.petsc import init_petsc
    from pbem.bem.pointsums import PointSums
    from pbem.cells.flow import build_flow

    init_petsc([])
    scene = paper_scene(args.variant, "resp")
    solver, flow = build_flow(scene, progress=lambda m: None)
    try:
        rng = np.random.default_rng(7)
        pos, states = place_cells(scene, args.cells, args.bonded, rng)
        carry = np.flatnonzero(states == C.BONDED)
        mob = np.flatnonzero(states != C.WALL)
        F = 10.0 * rng.standard_normal((len(carry), 3)) / np.sqrt(3)
        where = np.searchsorted(carry, mob)
        self_index = np.where((where < len(carry)) & (carry[np.minimum(where, len(carry) - 1)] == mob),
                              where, -1)
        tgt, src = pos[mob], pos[carry]
        lu = []
        for _ in range(5):
            ta = time.perf_counter()
            solver.solve(rng.standard_normal((solver.mesh.n_nodes, 3)))
            lu.append(time.perf_counter() - ta)
        t_lu = float(np.median(lu))
        wf = flow.wallflow
        n_q = wf.n_sources
        rows = []
        for tol in [float(v) for v in args.tols.split(",")]:
            wf.response_sum = PointSums(solver.green, tol)  # as build_flow: per size class
            flow.node_sums = PointSums(solver.green, tol)
            v0 = flow.velocity(tgt, src, 0.0 * F, self_index)
            ts = []
            for _ in range(args.reps + 1):  # the first is a warm-up
                ta = time.perf_counter()
                v = flow.velocity(tgt, src, F, self_index)
                ts.append(time.perf_counter() - ta)
            rows.append((tol, float(np.median(ts[1:])), v, v - v0))
        ref, ref_c = rows[0][2], rows[0][3]
        cpu = subprocess.run(["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"],
                             capture_output=True, text=True).stdout.strip()
        print(f"# response_tol.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  "
              f"{os.cpu_count()} cores  {cpu}")
        print(f"# paper scene, variant {args.variant}: {solver.mesh.n_nodes} nodes, {n_q} far-field "
              f"sources; {len(mob)} mobile cells, {len(carry)} carrying force (|F| ~ 10); "
              f"one LU solve {t_lu * 1e3:.1f} ms; max|v| {np.abs(ref).max():.3g}, "
              f"max|v_c| {np.abs(ref_c).max():.3g}; errors against tol {rows[0][0]:g}")
        print(f"{'tol':>8} {'stage ms':>9} {'stage/LU':>9} {'err/max|v|':>11} {'err/max|v_c|':>13}")
        for tol, t, v, _ in rows:
            e = np.abs(v - ref).max()
            print(f"{tol:8.0e} {t * 1e3:9.1f} {t / t_lu:9.2f} {e / np.abs(ref).max():11.2e} "
                  f"{e / np.abs(ref_c).max():13.2e}")
    finally:
        solver.destroy()


if __name__ == "__main__":
    main()
