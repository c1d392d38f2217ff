"""Parts of one coupled stage at the paper's resolution: where the cell-wall time goes.

Usage: .venv/bin/python benchmarks/stage_breakdown.py [--variant full|coarse] [--cells 2000]
                                                      [--bonded 479] [--reps 3]

Per stage with force-carrying cells (cells.flow.CoupledFlow.velocity): the bonded cells'
Stokeslets at the wall nodes (cells -> nodes), one LU solve, and the wall flow at every
mobile cell for the traction f0 + f_c (34 680 far-field sources at full resolution). Also
timed: the same wall flow split as the prepared base flow + the flow of f_c alone, and that
correction at wall_sum_tol 1e-4 instead of 1e-5, with its error against the 1e-5 result
(the lever for the per-step target of issue 3, docs/performance.md). Cells are uniform in
the fluid at least a from the pillars; forces are N(0, 10^2) per component.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    from pbem.scene import parse_scene
    from pbem.presets import paper_scene_toml
    from pbem.bem.pointsums import PointSums
    from pbem.cells.flow import build_flow
    from pbem.bem.wallflow import WallFlow
    from pbem.cells.walls import nearest_wall

    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="full", choices=["full", "coarse"])
    ap.add_argument("--cells", type=int, default=2000)
    ap.add_argument("--bonded", type=int, default=479)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    sc = parse_scene(tomllib.loads(paper_scene_toml(variant=args.variant, cells=False)))
    solver, flow = build_flow(sc, progress=lambda m: None)
    try:
        wf = flow.wallflow
        n_q = 3 * solver.mesh.n_elements
        loose = WallFlow(solver.mesh, solver.green, solver.quad, PointSums(solver.green, 1e-4)(n_q, 1000))
        rng = np.random.default_rng(0)
        pts = []
        while len(pts) < args.cells:
            p = rng.random(3) * np.array(sc.box)
            if nearest_wall(sc.bodies, p[None], sc.box)[0][0] >= 1.0:
                pts.append(p)
        P = np.array(pts)
        src, F = P[:args.bonded], 10.0 * rng.standard_normal((args.bonded, 3))
        rows = []
        for _ in range(args.reps + 1):  # the first is a warm-up
            t = [time.perf_counter()]
            vn = flow.sums(len(src), len(flow.nodes)).evaluate(src, F, flow.nodes) / (8 * np.pi)
            t.append(time.perf_counter())
            fc = solver.solve(vn)
            t.append(time.perf_counter())
            u = wf.velocity(P, solver.traction0 + fc)
            t.append(time.perf_counter())
            ub = wf.velocity_base(P)
            t.append(time.perf_counter())
            uc = wf.velocity(P, fc)
            t.append(time.perf_counter())
            ul = loose.velocity(P, fc)
            t.append(time.perf_counter())
            rows.append(np.diff(t) * 1e3)
        med = np.median(np.array(rows[1:]), axis=0)
        cpu = subprocess.run(["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"],
                             capture_output=True, text=True).stdout.strip()
        print(f"# stage_breakdown.py  {time.strftime('%Y-%m-%d %H:%M')}  {platform.node()}  "
              f"{os.cpu_count()} cores  {cpu}")
        print(f"# paper scene, variant {args.variant}: {solver.mesh.n_nodes} nodes, {n_q} far-field "
              f"sources; {args.cells} cells, {args.bonded} carrying force; median of {args.reps}, ms")
        names = ["cells->nodes", "LU solve", "wall flow f0+fc", "base (prepared)", "flow of fc (1e-5)",
                 "flow of fc (1e-4)"]
        for n, v in zip(names, med):
            print(f"{n:>20} {v:8.1f}   {v / med[1]:5.2f} x LU")
        scale = np.abs(u).max()
        print(f"# split base + fc vs f0 + fc: max diff {np.abs(ub + uc - u).max() / scale:.2e} of max|u| "
              f"= {scale:.3g}; fc at 1e-4 vs 1e-5: {np.abs(ul - uc).max() / scale:.2e} of max|u|")
    finally:
        solver.destroy()


if __name__ == "__main__":
    main()
