"""Error against run time of time.dt (fixed steps) and time.tol (adaptive rk2) on a dense cluster.

Usage: .venv/bin/python benchmarks/time_step.py [--cells 40] [--radius 1.5] [--k 100]
                                                [--t-end 2] [--dts 0.05,0.025,0.0125,0.00625]
                                                [--tols 0.5,0.2,0.1,0.05,0.02]
                                                [--cluster-radius 4]

The scene is presets.cluster_scene_raw: n free cells within --radius of a wall cell, unbounded,
uniform flow, every pair bonded (k* = --k, c* = 1000). Its collective mobility is ~n times a
cell's own, the stiff mode that made the paper run burst at t* ~ 537 with fixed dt = 0.05
(docs/dynamics.md, "Adaptive sub-steps"). Rows: fixed steps and adaptive sub-steps
(time.tol) of the plain multirate step, then fixed steps with the cluster gain
(time.cluster_radius = --cluster-radius). Each row runs to --t-end and reports the largest
position error against fixed steps of dt = 0.05 / 64 (plain), the flow evaluations (the cost that
matters in a run with walls: one LU solve each when cells carry force), the sub-steps taken
and rejected, and the wall-clock time as a ratio to the fixed dt = 0.05 row of the same run
(the machine is noisy: read the ratios).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def run(raw: dict):
    """Return (final positions (n, 3), flow evaluations, sub-steps, rejected, seconds)."""
    from pbem.bem.solver import build_green
    from pbem.cells.dynamics import Dynamics
    from pbem.cells.flow import CoupledFlow
    from pbem.cells.state import initial_state
    from pbem.scene import parse_scene
    from pbem.bem.pointsums import PointSums

    scene = parse_scene(raw)
    flow = CoupledFlow(scene, sums=PointSums(build_green(scene), 1e-8))
    dyn = Dynamics(scene, flow)
    st = initial_state(scene, None, dyn)
    t0 = time.perf_counter()
    for _ in range(scene.time.n_steps):
        dyn.integrator.advance(st)
        st.step += 1
        dyn.events(st)
    sec = time.perf_counter() - t0
    return (st.cells.pos.copy(), int(flow.counts["stages"]), int(dyn.integrator.counts["steps"]),
            int(dyn.integrator.counts.get("rejected", 0)), sec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=40)
    ap.add_argument("--radius", type=float, default=1.5)
    ap.add_argument("--k", type=float, default=100.0)
    ap.add_argument("--t-end", type=float, default=2.0)
    ap.add_argument("--dts", default="0.05,0.025,0.0125,0.00625")
    ap.add_argument("--tols", default="0.5,0.2,0.1,0.05,0.02")
    ap.add_argument("--cluster-radius", type=float, default=4.0)
    args = ap.parse_args()

    from pbem.presets import cluster_scene_raw

    def raw(dt, tol, rc=0.0):
        return cluster_scene_raw(n=args.cells, radius=args.radius, k=args.k, dt=dt, tol=tol,
                                 t_end=args.t_end, cluster_radius=rc)

    run(raw(0.05, 0.0, 4.0))  # warm-up: numba compiles
    ref = run(raw(0.05 / 64, 0.0))[0]
    print(f"dense cluster: {args.cells} cells within {args.radius:g}a, k* = {args.k:g}, "
          f"t_end = {args.t_end:g}; error = max |x - x_ref| (a), x_ref: fixed dt = 0.05/64")
    print(f"{'run':>26} {'error (a)':>10} {'flow evals':>10} {'sub-steps':>9} {'rejected':>8} "
          f"{'time / fixed 0.05':>17}")
    base = None
    rows = [(f"fixed dt = {dt:g}", dt, 0.0) for dt in map(float, args.dts.split(","))]
    rows += [(f"dt 0.05, tol = {tol:g}", 0.05, tol) for tol in map(float, args.tols.split(","))]
    rows = [(*r, 0.0) for r in rows]
    rows += [(f"gain, fixed dt = {dt:g}", dt, 0.0, args.cluster_radius)
             for dt in map(float, args.dts.split(","))]
    rows += [(f"gain, dt 0.05, tol = 0.2", 0.05, 0.2, args.cluster_radius)]
    for name, dt, tol, rc in rows:
        x, evals, steps, rej, sec = run(raw(dt, tol, rc))
        base = base or sec
        err = float(np.abs(x - ref).max())
        print(f"{name:>26} {err:10.3g} {evals:10d} {steps:9d} {rej:8d} {sec / base:17.2f}",
              flush=True)


if __name__ == "__main__":
    main()
